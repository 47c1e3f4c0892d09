"""Which posed pattern belongs to which given box, by dimensions alone (SPEC §12, cue 1).

Pure: detections (each with the boxes it may be the up face of, `Detection.fits`) and the boxes in the
field go in, one decision per box comes out, in the boxes' order. The rules of one still image:

- a box is `ok` when exactly one pattern fits its dimensions, that pattern fits no box of other
  dimensions, and it is the only box of those dimensions;
- otherwise, when patterns fit it, it is `ambiguous` with every such pattern as a candidate (boxes of
  equal dimensions get the same candidates): never a guess;
- a box no pattern fits is `not_in_view` (patterns were read, none of its size) or `no_pattern`
  (no pattern was read at all).

The service's shelf policy may resolve what is ambiguous here with its weaker cues (continuity,
arrival, antenna zones); this module is the first step it shares with `rfid-pose detect`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime

from app.models import Pose
from app.pose.dims import Dims
from app.pose.estimate import Detection, Fit


@dataclass(frozen=True)
class Choice:
    """One pattern that may be the box's: the detection and the fit that puts this box there."""

    detection: Detection
    fit: Fit


@dataclass
class Assignment:
    """The decision for one box."""

    status: str  # "ok", "ambiguous", "not_in_view" or "no_pattern"
    choice: Choice | None = None  # status ok
    candidates: list[Choice] = field(default_factory=list)  # status ambiguous
    detail: str | None = None


def group_of(dims_list: Sequence[Dims]) -> list[int]:
    """For each box, the index of the first box with the same dimensions."""
    return [next(j for j in range(i + 1) if dims_list[j] == dims_list[i]) for i in range(len(dims_list))]


def assign_by_dimensions(detections: Sequence[Detection], dims_list: Sequence[Dims]) -> list[Assignment]:
    """One `Assignment` per box of `dims_list`, in order (see the module docstring). The detections'
    `fits` must index into `dims_list` (as `analyse_frame(image, calibration, dims_list)` makes them)."""
    groups = group_of(dims_list)
    members: dict[int, int] = {}
    for g in groups:
        members[g] = members.get(g, 0) + 1
    # For each group, the patterns that fit it, with that fit; for each pattern, the groups it fits.
    fitting: dict[int, list[Choice]] = {g: [] for g in members}
    fits_groups: list[set[int]] = []
    for det in detections:
        seen: set[int] = set()
        for fit in det.fits:
            if not 0 <= fit.dims_index < len(groups):
                continue
            g = groups[fit.dims_index]
            if g in seen:
                continue
            seen.add(g)
            fitting[g].append(Choice(det, fit))
        fits_groups.append(seen)
    index_of = {id(det): k for k, det in enumerate(detections)}
    out: list[Assignment] = []
    for i, dims in enumerate(dims_list):
        g = groups[i]
        choices = fitting[g]
        size = f"{dims.length:g} x {dims.width:g} x {dims.height:g}"
        if not choices:
            if detections:
                out.append(
                    Assignment(
                        "not_in_view",
                        detail=f"{len(detections)} pattern(s) read, none of a {size} box's size "
                        "(occluded, outside the view, or its up face has no pattern)",
                    )
                )
            else:
                out.append(
                    Assignment("no_pattern", detail=f"no pattern read in the image (looked for a {size} box)")
                )
            continue
        if len(choices) == 1 and members[g] == 1 and fits_groups[index_of[id(choices[0].detection)]] == {g}:
            out.append(Assignment("ok", choice=choices[0]))
            continue
        reasons = []
        if members[g] > 1:
            reasons.append(f"{members[g]} boxes of {size} given")
        if len(choices) > 1:
            reasons.append(f"{len(choices)} patterns fit {size}")
        others = {h for c in choices for h in fits_groups[index_of[id(c.detection)]]} - {g}
        if others:
            reasons.append("a pattern fits other given boxes' dimensions too")
        out.append(
            Assignment(
                "ambiguous",
                candidates=list(choices),
                detail="; ".join(reasons) + ": dimensions alone cannot tell which is which",
            )
        )
    return out


def as_detection(choice: Choice, dims: Dims) -> Detection:
    """The choice's detection with the fields of its chosen fit (the box's position, rotation, read
    direction and support): what `detection_to_pose` turns into a Pose."""
    from dataclasses import replace

    from app.pose.estimate import split_direction

    det, fit = choice.detection, choice.fit
    theta, delta = split_direction(fit.phi_deg)
    quality = dict(det.quality)
    quality.update(fit.quality())
    assert fit.P is not None and fit.R is not None
    return replace(
        det,
        P=fit.P,
        R=fit.R,
        theta_deg=theta,
        delta_deg=delta,
        phi_deg=fit.phi_deg,
        dims=dims,
        dims_index=fit.dims_index,
        quality=quality,
        # the fit's own bounds where the pose core gave each fit its own (the pinhole method)
        uncertainty=fit.uncertainty if fit.uncertainty is not None else det.uncertainty,
        evidence=fit.evidence if fit.evidence is not None else det.evidence,
    )


def box_poses(
    detections: Sequence[Detection],
    boxes: Sequence[tuple[str | None, Dims]],
    *,
    units: str,
    captured_at: datetime | None,
    frame: int | None,
    present: bool = True,
    method: str | None = None,
    urn_of: Callable[[str], str | None] | None = None,
) -> list[Pose]:
    """One Pose per box (EPC or None, dimensions), in order, from the assignment by dimensions."""
    from app.pose.estimate import candidate_of, detection_to_pose, unposed

    dims_list = [d for _, d in boxes]
    out: list[Pose] = []
    for (epc, dims), a in zip(boxes, assign_by_dimensions(detections, dims_list), strict=True):
        urn = urn_of(epc) if (epc and urn_of) else None
        if a.status == "ok" and a.choice is not None:
            out.append(
                detection_to_pose(
                    as_detection(a.choice, dims),
                    epc=epc,
                    units=units,
                    captured_at=captured_at,
                    frame=frame,
                    present=present,
                    urn=urn,
                )
            )
            continue
        cands = [candidate_of(as_detection(c, dims)) for c in a.candidates] if a.candidates else None
        out.append(
            unposed(
                a.status,
                epc=epc,
                dims=dims,
                units=units,
                detail=a.detail,
                captured_at=captured_at,
                frame=frame,
                present=present,
                method=method,
                candidates=cands,
                urn=urn,
            )
        )
    return out

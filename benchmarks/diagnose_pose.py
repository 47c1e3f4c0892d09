"""Why the pose core misses a pattern: each fully visible up face that was not posed, classified by the
stage that lost it, on the shelf renders of tests/shelf_render.py (the harsh set by default).

For every pass the shelf path can make (the frame's Otsu threshold, the local-contrast binaries of
`app.pose.isolate` at each window scale, the paper-or-ink binary of `app.pose.blurred` with its
ink-share test; every pass here, whether or not the shelf path would have stopped before it), the
component that covers most of the pattern's true outline (projected from the scene's truth) is
followed through the stages:

- `broken`: no component covers half of the outline's area (the frame is broken or swallowed);
- `merged`: the component spills well outside the outline (fused with cardboard, a label, glare);
- `stats: <check>`: rejected on its statistics before tracing (area, extent, border, fill, ink share);
- `trace: <check>`: rejected by the traced shape (holes, aspect, rectangularity, area);
- `pose: <reason>`: traced, but the pose was rejected (no edge, cells unreadable, size fits no box...);
- `posed elsewhere`: posed by this pass but not matched to the truth (centre off, wrong side).

A pattern's stage is the furthest any pass took it (pose > trace > stats > merged > broken). Posed
patterns are checked for their height: `support` kind and z error against the truth.

    python benchmarks/diagnose_pose.py [--frames 20] [--seed 1] [--set harsh|shelf|shelf1080] [-v]
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from app.pose.blurred import MAX_INK, MIN_INK, _paper_and_ink
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import (
    Detection,
    Refusal,
    _cell_sizes,
    _pose_pinhole,
    _supports_cached,
    analyse_frame,
)
from app.pose.isolate import _MIN_HOLE_FRACTION, LOCAL_RECTANGULARITY, local_binary
from app.pose.outline import Window
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS
from app.pose.vision import Candidate, VisionOptions, binarize, otsu_threshold, to_grey

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import shelf_render

STAGES = ("broken", "merged", "stats", "trace", "pose", "posed elsewhere")


def outline_quad(scene: shelf_render.Scene, i: int) -> np.ndarray:
    """The pattern's outer corners in the image, from the truth."""
    box = scene.boxes[i]
    c = shelf_render.cell(box.dims, box.side_up)
    na, sign, la, sa = shelf_render.SIDE_AXES[box.side_up]
    r = box.R
    top = box.P + r[:, na] * sign * shelf_render.up_height(box.dims, box.side_up) / 2
    pts = [
        top + r[:, la] * a * PATTERN_LONG_CELLS / 2 * c + r[:, sa] * b * PATTERN_SHORT_CELLS / 2 * c
        for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    return scene.camera.project(np.array(pts))


def stats_check(stat: np.ndarray, shape: tuple[int, int], cell_px, options: VisionOptions) -> str | None:
    """The first statistics check of `find_candidates_bounded` a component fails, or None."""
    x, y, bw, bh, area = (int(v) for v in stat)
    c_lo, c_hi = cell_px
    min_extent = max(options.min_short_px, 0.6 * PATTERN_SHORT_CELLS * c_lo)
    max_extent = 1.6 * math.hypot(PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS) * c_hi
    min_area = max(options.min_area_px / 2, 0.3 * 3.25 * c_lo * c_lo)
    extent = max(bw, bh)
    b = options.border_px
    if area < min_area:
        return "area"
    if extent < min_extent:
        return "extent small"
    if extent > max_extent:
        return "extent large"
    if min(bw, bh) < options.min_short_px:
        return "short"
    if x < b or y < b or x + bw > shape[1] - b or y + bh > shape[0] - b:
        return "border"
    if area < 0.06 * bw * bh:
        return "fill"
    return None


def trace_check(
    labels, lab, stat, options: VisionOptions, min_holes: int = 1
) -> tuple[str | None, Candidate | None]:
    """`isolate._trace` with the reason of its rejection."""
    x, y, w, h, _ = (int(v) for v in stat)
    x0, y0 = max(x - 1, 0), max(y - 1, 0)
    x1, y1 = min(x + w + 1, labels.shape[1]), min(y + h + 1, labels.shape[0])
    mask = (labels[y0:y1, x0:x1] == lab).view(np.uint8)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    hier = hierarchy[0]
    top = max((i for i in range(len(contours)) if hier[i][3] == -1), key=lambda i: len(contours[i]))
    contour = contours[top]
    mom = cv2.moments(contour)
    farea = mom["m00"] + 0.5 * cv2.arcLength(contour, True)
    if mom["m00"] <= 0 or farea < options.min_area_px:
        return "area", None
    holes = 0
    child = int(hier[top][2])
    while child != -1:
        if cv2.contourArea(contours[child]) >= _MIN_HOLE_FRACTION * farea:
            holes += 1
        child = int(hier[child][0])
    if holes < min_holes:
        return "no hole", None
    if holes > options.max_holes:
        return f"holes {holes}", None
    (_, _), (rw, rh), _ = cv2.minAreaRect(contour)
    long_px, short_px = max(rw, rh) + 1.0, min(rw, rh) + 1.0
    if short_px < options.min_short_px:
        return "short", None
    aspect = long_px / short_px
    if not options.aspect_range[0] <= aspect <= options.aspect_range[1]:
        return f"aspect {aspect:.1f}", None
    if farea / (long_px * short_px) < LOCAL_RECTANGULARITY * options.min_rectangularity:
        return "rectangularity", None
    cx, cy = mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0
    theta = 0.5 * math.atan2(2.0 * mom["mu11"], mom["mu20"] - mom["mu02"])
    outline = contour.reshape(-1, 2) + np.array([x0, y0], np.int32)
    return None, Candidate((x, y, w, h), outline, farea, holes, (cx, cy), theta, long_px, short_px)


def follow(
    binary, min_holes, shares, quad, grey, cal, fit_dims, supports, cell_px, threshold, options, box, uv
):
    """(stage, detail) of the pattern at `quad` in one binary image."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8, ltype=cv2.CV_32S)
    qmask = np.zeros(binary.shape, np.uint8)
    cv2.fillConvexPoly(qmask, np.round(quad * 16).astype(np.int32), 1, shift=4)
    q_area = int(qmask.sum())
    inside = labels[qmask > 0]
    inside = inside[inside > 0]
    if inside.size == 0:
        return "broken", "no white inside"
    lab = int(np.bincount(inside).argmax())
    # The component filled: its own pixels plus the holes it encloses inside the outline.
    comp = (labels == lab).astype(np.uint8)
    cnts, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(comp)
    cv2.drawContours(filled, [max(cnts, key=len)], -1, 1, -1)
    cover = float((filled & qmask).sum()) / max(q_area, 1)
    spill = float((filled & (1 - qmask)).sum()) / max(q_area, 1)
    if cover < 0.5:
        return "broken", f"covers {cover:.0%}"
    if spill > 0.6:
        return "merged", f"spills {spill:.0%}"
    why = stats_check(stats[lab], binary.shape, cell_px, options)
    if why:
        return "stats", why
    if shares is not None:  # the paper-or-ink pass: a pattern's share of ink (`blurred_candidates`)
        x, y, w, h = (int(v) for v in stats[lab][:4])
        p, k = (int(m[y : y + h, x : x + w].sum()) for m in shares)
        if not (p and k and MIN_INK <= k / (p + k) <= MAX_INK):
            return "stats", "ink share"
    why, cand = trace_check(labels, lab, stats[lab], options, min_holes)
    if why or cand is None:
        return "trace", why or "?"
    window = Window.around(grey, cand.bbox, margin=4)
    res = _pose_pinhole(window, cand, cal, fit_dims, threshold, supports)
    if isinstance(res, Refusal):
        return "pose", res.reason
    if res.side != box.side_up:
        return "posed elsewhere", f"side {res.side}, truth {box.side_up}"
    return "posed elsewhere", f"{math.dist(res.image_px, uv):.1f} px off"


def heavy(reason: str) -> str:
    """A rejection reason without its numbers, for counting."""
    if reason.startswith(("spills", "covers")):
        return reason.split()[0]
    for key in ("cells unreadable", "shape off", "sides ", "size fits none", "no edge", "outline not"):
        if key in reason:
            return key.strip()
    return reason


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", default="harsh", choices=("harsh", "shelf", "shelf1080"))
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per missed pattern")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    size = (1920, 1080) if args.set == "shelf1080" else (640, 480)
    options = VisionOptions()
    stages: collections.Counter[str] = collections.Counter()
    details: collections.Counter[str] = collections.Counter()
    heights: collections.Counter[str] = collections.Counter()
    z_err: list[tuple] = []
    visible = posed = 0
    for k in range(args.frames):
        seed = 50_000 + 1000 * args.seed + k
        scene = shelf_render.shelf_scene(seed, size, harsh=args.set == "harsh")
        image = shelf_render.render(scene)
        cal = calibration_from_dict(scene.camera.calibration_doc())
        dims = [Dims(*b.dims) for b in scene.boxes]
        analysis = analyse_frame(image, cal, dims)
        grey = to_grey(image)
        unique = [i for i, d in enumerate(dims) if d not in dims[:i]]
        fit_dims = [dims[i] for i in unique]
        supports = [_supports_cached(tuple(dims), i) for i in unique]
        cell_px, on_surface = _cell_sizes(cal, tuple(fit_dims), supports)
        threshold = otsu_threshold(grey)
        scales = [math.sqrt(on_surface[0] * on_surface[1])]
        if on_surface[0] < 0.7 * scales[0]:
            scales.append(on_surface[0])
        passes = [("otsu", binarize(grey, threshold), 1, threshold)]
        passes += [(f"local {s:.1f}", local_binary(grey, s), 1, -1.0) for s in scales]
        paper_ink, paper, ink = _paper_and_ink(grey, scales[0])
        passes.append(("paper/ink", paper_ink, 0, -1.0))
        for i, box in enumerate(scene.boxes):
            if not shelf_render.fully_visible(scene, i):
                continue
            visible += 1
            top = box.P + np.array([0.0, 0.0, box.h / 2])
            uv = scene.camera.project(top[None])[0]
            near: list[Detection] = [
                d
                for d in analysis.detections
                if math.dist(d.image_px, uv) < 0.02 * size[0] and d.side == box.side_up
            ]
            if near:
                posed += 1
                fit = next((f for f in near[0].fits if dims[f.dims_index] == dims[i]), None)
                if fit is not None and fit.P is not None:
                    kind = fit.support_kind
                    dz = float(fit.P[2] - box.P[2])
                    heights[kind] += 1
                    if abs(dz) > 3.0:
                        heights[f"{kind}, |z err| > 3 mm"] += 1
                        z_err.append(
                            (dz, kind, seed, i, box.support, fit.support, fit.z_measured, fit.z_sigma, box.h)
                        )
                continue
            quad = outline_quad(scene, i)
            best = ("broken", "", "")
            seen = []
            for name, binary, min_holes, thr in passes:
                stage, detail = follow(
                    binary,
                    min_holes,
                    (paper, ink) if name == "paper/ink" else None,
                    quad,
                    grey,
                    cal,
                    fit_dims,
                    supports,
                    cell_px,
                    thr,
                    options,
                    box,
                    uv,
                )
                seen.append(f"{name}: {stage} ({detail})")
                if STAGES.index(stage) >= STAGES.index(best[0]):
                    best = (stage, detail, name)
            stages[best[0]] += 1
            details[f"{best[0]}: {heavy(best[1])} ({best[2].split()[0]})"] += 1
            if args.verbose:
                c = shelf_render.cell(box.dims, box.side_up)
                px = math.dist(quad[0], quad[1]) / PATTERN_LONG_CELLS
                print(
                    f"seed {seed} box {i} side {box.side_up} shade {box.shade:.0f} cell {c:.1f} mm "
                    f"{px:.1f} px blur {scene.look.blur:.2f} gain {scene.look.gain:.2f}: "
                    f"{best[0]} ({best[1]}) in {best[2]}"
                )
                print("    " + "; ".join(seen))
    print(f"# diagnose_pose: set {args.set}, {args.frames} frames, seed {args.seed}")
    print(f"posed {posed} of {visible} fully visible ({100 * posed / max(visible, 1):.1f} %)")
    print("missed, by the furthest stage any pass reached:")
    for stage in STAGES:
        if stages[stage]:
            print(f"  {stage}: {stages[stage]}")
    for d, c in details.most_common():
        print(f"    {c:3d}  {d}")
    print("posed heights:", dict(heights))
    for dz, kind, seed, i, true_support, support, z_meas, z_sigma, h in sorted(
        z_err, key=lambda t: -abs(t[0])
    ):
        print(
            f"  seed {seed} box {i}: {kind} z err {dz:+.1f} mm "
            f"(support {support:.1f}, truth {true_support:.1f}; "
            f"up face measured {z_meas:.1f} ± {z_sigma:.1f}, truth {true_support + h:.1f})"
        )


if __name__ == "__main__":
    main()

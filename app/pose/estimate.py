"""From an image to box poses: the two pose methods and the combination of SPEC §5.

- `pinhole` (default): exact under the pinhole model. The pattern's outer edge is located to sub-pixel
  precision on profiles across each side (`app.pose.outline`), those points are back-projected onto a
  plane parallel to the surface, with lens distortion removed, and one rectangle is fitted to them
  there, where the pattern is an exact rectangle; the cells are read through that rectangle, and the
  rectangle is moved to the plane Z = h of the box's up face: the centre and the read direction are
  measured on the surface itself, so perspective neither moves the centre nor bends the angle.
- `thesis`: chapters 9-10 as written: centre of area and second-moment angle of the filled blob in the
  image, cells placed from the blob's extent, the centre and the axis then mapped to the surface.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime

import cv2
import numpy as np

from app.models import DimsModel, Pose, PoseQuality, PoseUncertainty
from app.pose.calibration import Calibration, CalibrationError
from app.pose.dims import Dims
from app.pose.outline import (
    EdgePoints,
    Rectangle,
    Window,
    edge_points,
    fit_rectangle,
    initial_quad,
)
from app.pose.pattern import (
    CELL_OFFSETS,
    PATTERN_LONG_CELLS,
    PATTERN_SHORT_CELLS,
    cell_size,
    side_from_bits,
    up_height,
)
from app.pose.rotation import euler_xyz, euler_zyz, quaternion, rotation_for
from app.pose.uncertainty import pinhole_evidence, pinhole_uncertainty, thesis_uncertainty
from app.pose.vision import (
    Candidate,
    CellRead,
    VisionOptions,
    binarize,
    find_candidates,
    find_candidates_fast,
    frame_threshold,
    local_levels,
    thesis_read,
    to_grey,
)

METHODS = ("pinhole", "thesis")

# A pattern whose size on its supposed plane differs from the standard by more than this is not the up
# face of that box: usually another face's pattern seen at a slant, or a box of other dimensions.
MAX_SIZE_ERROR = 0.2


@dataclass
class Detection:
    side: int
    P: np.ndarray
    R: np.ndarray
    theta_deg: float
    delta_deg: float
    phi_deg: float
    image_px: tuple[float, float]
    dims: Dims
    dims_index: int
    method: str
    quality: dict[str, object] = field(default_factory=dict)
    uncertainty: PoseUncertainty | None = None  # 95 % bounds (app.pose.uncertainty)
    evidence: object | None = None  # what the bounds were computed from, for benchmarks and logs


@dataclass
class Rejection:
    """A candidate blob that was not posed, and why (for logs and the debug overlay)."""

    centre: tuple[float, float]
    reason: str


@dataclass
class FrameAnalysis:
    detections: list[Detection]
    rejections: list[Rejection]
    threshold: float
    candidates: int


def split_direction(phi: float) -> tuple[float, float]:
    """(θ in [-90, 90), δ in {0, 180}) with θ + δ ≡ φ (degrees): the pattern's axis and the offset
    that the white end adds to it (9.8)."""
    phi = phi % 360.0
    if phi < 90.0:
        return phi, 0.0
    if phi >= 270.0:
        return phi - 360.0, 0.0
    return phi - 180.0, 180.0


def size_error(length: float, width: float, c: float) -> float:
    """How far a pattern measured length x width on its plane is from the standard's 5.5c x 1.5c, as
    the larger of the two relative errors."""
    return max(abs(length / (PATTERN_LONG_CELLS * c) - 1), abs(width / (PATTERN_SHORT_CELLS * c) - 1))


def _combine(
    side: int, phi_deg: float, centre_xy: Sequence[float], h: float
) -> tuple[np.ndarray, np.ndarray]:
    r = rotation_for(side, math.radians(phi_deg))
    return np.array([centre_xy[0], centre_xy[1], h / 2.0]), r


# --- pinhole (exact) method -------------------------------------------------------------------------

# The plane the outline is first fitted on. Any plane parallel to the surface will do: the pattern is a
# rectangle on all of them, and under a pinhole camera they differ only by a scaling (see
# `Calibration.plane_scaling`), so the box's height is applied once the side is known.
_FIT_PLANE_Z = 0.0


def classify_cells(vals: np.ndarray, level: float, contrast: float) -> CellRead:
    """Rows of samples, one row per cell: all above the level -> 1, all below -> 0, else mixed (9.8)."""
    # A cell is all white when its darkest sample is above the level, all black when its brightest is
    # below; its margin is how far the nearer of the two sits from the level.
    lows = vals.min(axis=1).tolist()
    highs = vals.max(axis=1).tolist()
    scale = 1.0 / max(contrast, 1e-6)
    bits: list[int | None] = []
    margins: list[float] = []
    for lo, hi in zip(lows, highs, strict=True):
        if lo > level:
            bits.append(1)
            margins.append((lo - level) * scale)
        elif hi <= level:
            bits.append(0)
            margins.append((level - hi) * scale)
        else:
            bits.append(None)
            margins.append(0.0)
    return CellRead(tuple(bits), tuple(margins))


_CELL_CENTRES = np.stack([CELL_OFFSETS, np.zeros(5)], 1)[:, None, :]
_NEIGHBOURS = np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)], float)[None, :, :]
_SAMPLE_CACHE: dict[float, np.ndarray] = {}
_CELL_SAMPLES = 45  # 5 cells x 9 samples


def _cell_sample_points(spread: float) -> np.ndarray:
    """The 5 x 9 sample points in pattern coordinates (cells), then the pattern's centre, for a
    neighbour spacing; cached by spacing rounded to 1/64 of a cell."""
    key = round(spread * 64) / 64
    pts = _SAMPLE_CACHE.get(key)
    if pts is None:
        cells = (_CELL_CENTRES + key * _NEIGHBOURS).reshape(-1, 2)
        pts = np.concatenate([cells, [[0.0, 0.0]]]).reshape(-1, 1, 2)
        if len(_SAMPLE_CACHE) < 64:
            _SAMPLE_CACHE[key] = pts
    return pts


def read_cells(
    window: Window,
    rect: Rectangle,
    calibration: Calibration,
    z: float,
    level: float,
    contrast: float,
    cell_px: float,
) -> tuple[CellRead, tuple[float, float]]:
    """Read the cells of the pattern that is `rect` on the plane Z = z: each cell at its place in the
    standard, sampled at its centre and its 8 neighbours (9.8), a quarter of a cell away, or one pixel
    away when a cell is under 4 pixels wide, so that the samples stay clear of the blurred cell
    borders. Also returns where the pattern's centre is in the raw image."""
    spread = min(0.25, 1.0 / max(cell_px, 1e-6))
    model = rect.model_to_plane(PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS)
    raw = calibration.plane_to_raw(_cell_sample_points(spread), z, pre=model)
    at = (raw[:_CELL_SAMPLES] - (window.x0, window.y0)).astype(np.float32).reshape(1, -1, 2)
    vals = cv2.remap(window.image, at, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    cx, cy = raw[_CELL_SAMPLES].tolist()
    return classify_cells(vals.reshape(5, -1), level, contrast), (cx, cy)


def _rectangle_at(
    z: float, rect: Rectangle, edges: EdgePoints, calibration: Calibration, roll: int, pattern_px: float
) -> Rectangle | None:
    """The fitted rectangle moved to the plane Z = z: scaled when the camera model says how, else
    fitted again to the same points back-projected onto that plane."""
    scaling = calibration.plane_scaling(_FIT_PLANE_Z, z)
    if scaling is not None:
        fx, fy, s = scaling
        cx, cy = rect.centre
        return Rectangle(
            (fx + s * (cx - fx), fy + s * (cy - fy)), rect.u, s * rect.length, s * rect.width, rect.kept
        )
    plane = calibration.raw_to_plane(edges.points.reshape(-1, 2), z).reshape(edges.points.shape)
    return fit_rectangle(plane, rect.kept, roll, pattern_px, trim=False)


def _pose_pinhole(
    window: Window,
    cand: Candidate,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    threshold: float,
) -> Detection | str:
    quad, slack = initial_quad(cand)
    edges = edge_points(window, quad, slack)
    if edges is None:
        return "no edge around the blob"
    e = edges.side_px
    roll = 1 if e[1] + e[3] > e[0] + e[2] else 0  # which sides are the long ones
    pattern_px = (e[roll] + e[roll + 2]) / 2
    try:
        plane = calibration.raw_to_plane(edges.points.reshape(-1, 2), _FIT_PLANE_Z).reshape(
            edges.points.shape
        )
    except CalibrationError as exc:
        return str(exc)
    rect = fit_rectangle(plane, edges.valid, roll, pattern_px)
    if rect is None:
        return "outline not found to sub-pixel"
    black, white = edges.black, edges.white
    read, centre_px = read_cells(
        window,
        rect,
        calibration,
        _FIT_PLANE_Z,
        (black + white) / 2,
        white - black,
        pattern_px / PATTERN_LONG_CELLS,
    )
    oriented = read.oriented()
    side = side_from_bits(oriented[0]) if oriented else None
    if oriented is None or side is None:
        return f"cells unreadable {read.bits}"
    _, reversed_, margins = oriented
    # The box whose up face this is: the one whose pattern, on the plane of its up face, has the
    # standard's size. Another face's pattern seen at a slant fails this for every box.
    best: tuple[float, int, Rectangle] | None = None
    for i, dims in enumerate(dims_list):
        try:
            at_h = _rectangle_at(up_height(dims, side), rect, edges, calibration, roll, pattern_px)
        except CalibrationError as exc:
            return str(exc)
        if at_h is None:
            continue
        err = size_error(at_h.length, at_h.width, cell_size(dims, side))
        if best is None or err < best[0]:
            best = (err, i, at_h)
    if best is None:
        return "outline not found to sub-pixel"
    size_err, idx, at_h = best
    if size_err > MAX_SIZE_ERROR:
        return f"side {side}: size off by {size_err:.0%} (not this box's up face)"
    dims = dims_list[idx]
    ux, uy = at_h.u
    if reversed_:
        ux, uy = -ux, -uy
    phi = math.degrees(math.atan2(uy, ux)) % 360.0
    theta, delta = split_direction(phi)
    p, r = _combine(side, phi, at_h.centre, up_height(dims, side))
    evidence = pinhole_evidence(
        plane,
        at_h.kept,
        at_h.u,
        roll,
        e,
        at_h.length / max(rect.length, 1e-12),
        edges.spread_px,
        pattern_px,
        at_h.length,
    )
    return Detection(
        side,
        p,
        r,
        theta,
        delta,
        phi,
        centre_px,
        dims,
        idx,
        "pinhole",
        {
            "pattern_px": pattern_px,
            "pattern_area_px": cand.area,
            "cell_margins": list(margins),
            "size_error": size_err,
            "threshold": threshold,
        },
        pinhole_uncertainty(evidence, calibration),
        evidence,
    )


# --- thesis method ----------------------------------------------------------------------------------


def _pose_thesis(
    window: Window,
    cand: Candidate,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    threshold: float,
) -> Detection | str:
    black, white = local_levels(window.grey, threshold)
    read = thesis_read(window.image, cand.shifted(-window.x0, -window.y0), threshold, white - black)
    oriented = read.oriented()
    side = read.side()
    if oriented is None or side is None:
        return f"cells unreadable {read.bits}"
    _, reversed_, margins = oriented
    u = np.array([math.cos(cand.theta), math.sin(cand.theta)])
    v = np.array([-u[1], u[0]])
    c0 = np.array(cand.centre)
    raw = np.array(
        [
            c0,
            c0 - u * cand.long_px / 2,
            c0 + u * cand.long_px / 2,
            c0 - v * cand.short_px / 2,
            c0 + v * cand.short_px / 2,
        ]
    )
    ideal = calibration.undistort_px(raw)
    best: tuple[int, float, np.ndarray] | None = None
    for i, dims in enumerate(dims_list):
        try:
            pl = calibration.ideal_to_plane(ideal, up_height(dims, side))
        except CalibrationError as exc:
            return str(exc)
        err = size_error(
            float(np.linalg.norm(pl[2] - pl[1])), float(np.linalg.norm(pl[4] - pl[3])), cell_size(dims, side)
        )
        if best is None or err < best[1]:
            best = (i, float(err), pl)
    assert best is not None
    idx, size_err, pl = best
    if size_err > MAX_SIZE_ERROR * 1.5:
        return f"side {side}: size off by {size_err:.0%} (not this box's up face)"
    dims = dims_list[idx]
    axis = pl[2] - pl[1]
    if reversed_:
        axis = -axis
    phi = math.degrees(math.atan2(axis[1], axis[0])) % 360.0
    theta, delta = split_direction(phi)
    h = up_height(dims, side)
    p, r = _combine(side, phi, pl[0], h)
    unc, evidence = thesis_uncertainty(pl, cand.long_px, calibration, h)
    return Detection(
        side,
        p,
        r,
        theta,
        delta,
        phi,
        (float(c0[0]), float(c0[1])),
        dims,
        idx,
        "thesis",
        {
            "pattern_px": cand.long_px,
            "pattern_area_px": cand.area,
            "cell_margins": list(margins),
            "size_error": size_err,
            "threshold": threshold,
        },
        unc,
        evidence,
    )


# --- entry points -----------------------------------------------------------------------------------


def analyse_frame(
    image: np.ndarray,
    calibration: Calibration,
    dims: Dims | Sequence[Dims],
    *,
    method: str = "pinhole",
    options: VisionOptions = VisionOptions(),
) -> FrameAnalysis:
    """Every pattern in the frame that is the up face of one of the given boxes, and why each other
    candidate blob was rejected. Raises CalibrationError when the image does not fit the calibration."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (use one of {', '.join(METHODS)})")
    dims_list = [dims] if isinstance(dims, Dims) else list(dims)
    if not dims_list:
        raise ValueError("at least one box's dimensions are needed")
    calibration.check_image(image)
    grey = to_grey(image)
    threshold = frame_threshold(grey, options.threshold)
    binary = binarize(grey, threshold)
    if method == "pinhole":
        candidates = find_candidates_fast(binary, options)
        pose_fn = _pose_pinhole
    else:
        candidates = find_candidates(binary, options)
        pose_fn = _pose_thesis
    detections, rejections = [], []
    for cand in candidates:
        window = Window.around(grey, cand.bbox, margin=4)
        result = pose_fn(window, cand, calibration, dims_list, threshold)
        if isinstance(result, Detection):
            detections.append(result)
        else:
            rejections.append(Rejection(cand.centre, result))
    return FrameAnalysis(detections, rejections, threshold, len(candidates))


def estimate_poses(
    image: np.ndarray,
    calibration: Calibration,
    dims: Dims | Sequence[Dims],
    *,
    method: str = "pinhole",
    options: VisionOptions = VisionOptions(),
) -> list[Detection]:
    """Every pattern in the frame posed as the up face of one of the given boxes (pure, CPU-bound)."""
    return analyse_frame(image, calibration, dims, method=method, options=options).detections


def detection_to_pose(
    det: Detection,
    *,
    epc: str | None,
    units: str,
    captured_at: datetime | None,
    frame: int | None,
    present: bool = True,
    antenna: int | None = None,
    urn: str | None = None,
) -> Pose:
    r = det.R
    return Pose(
        epc=epc,
        P=[float(x) for x in det.P],
        R=[[float(x) for x in row] for row in r],
        units=units,
        side=det.side,
        theta_deg=det.theta_deg,
        delta_deg=det.delta_deg,
        phi_deg=det.phi_deg,
        euler_xyz_deg=[math.degrees(a) for a in euler_xyz(r)],
        euler_zyz_deg=[math.degrees(a) for a in euler_zyz(r)],
        quaternion=list(quaternion(r)),
        image_px=[det.image_px[0], det.image_px[1]],
        dims=DimsModel(**det.dims.as_dict()),
        captured_at=captured_at,
        frame=frame,
        present=present,
        method=det.method,
        quality=PoseQuality.model_validate(det.quality),
        uncertainty=det.uncertainty,
        antenna=antenna,
        urn=urn,
    )

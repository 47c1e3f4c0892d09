"""From an image to box poses: the two pose methods and the combination of SPEC §5.

- `pinhole` (default): exact under the pinhole model. The pattern's outline is located to sub-pixel
  precision (grey-level edge crossings along each side, lens distortion removed, a line fitted to each
  side, corners where they meet), the cells are read through the homography of those corners, and the
  corners are back-projected onto the plane Z = h: the centre and the read direction are then measured
  on the surface itself, so perspective neither moves the centre nor bends the angle.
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

from app.models import DimsModel, Pose, PoseQuality
from app.pose.calibration import Calibration, CalibrationError
from app.pose.dims import Dims
from app.pose.pattern import (
    CELL_OFFSETS,
    PATTERN_LONG_CELLS,
    PATTERN_SHORT_CELLS,
    cell_size,
    up_height,
)
from app.pose.rotation import euler_xyz, euler_zyz, quaternion, rotation_for
from app.pose.vision import (
    Candidate,
    CellRead,
    VisionOptions,
    classify_samples,
    class_levels,
    find_candidates,
    find_candidates_fast,
    frame_threshold,
    grey_histogram,
    sample_bilinear,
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


@dataclass
class _Roi:
    """A float copy of the image around one candidate: sub-pixel sampling needs floats, and converting
    only this window instead of the frame keeps the cost in the candidate's size."""

    image: np.ndarray
    x0: int
    y0: int

    @classmethod
    def around(cls, grey: np.ndarray, bbox: tuple[int, int, int, int], margin: int) -> _Roi:
        x, y, w, h = bbox
        x0, y0 = max(x - margin, 0), max(y - margin, 0)
        x1, y1 = min(x + w + margin, grey.shape[1]), min(y + h + margin, grey.shape[0])
        return cls(grey[y0:y1, x0:x1].astype(np.float32), x0, y0)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Bilinear grey values at image points (N x 2); outside the window reads as 0."""
        return sample_bilinear(self.image, np.asarray(points, float) - (self.x0, self.y0))


def _wrap_axis(phi: float) -> tuple[float, float]:
    """(θ in [-90, 90), δ in {0, 180}) with θ + δ ≡ φ (degrees)."""
    phi = phi % 360.0
    if -90.0 <= ((phi + 90.0) % 360.0) - 90.0 < 90.0 and (phi < 90.0 or phi >= 270.0):
        theta = phi if phi < 90.0 else phi - 360.0
        return theta, 0.0
    return phi - 180.0, 180.0


def _combine(side: int, phi_deg: float, centre_xy: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    r = rotation_for(side, math.radians(phi_deg))
    return np.array([centre_xy[0], centre_xy[1], h / 2.0]), r


# --- pinhole (exact) method -------------------------------------------------------------------------


def _initial_quad(cand: Candidate) -> np.ndarray:
    """Four corners (image pixels, in outline order) of the filled blob's outline."""
    hull = cv2.convexHull(cand.outline.astype(np.float32))
    perimeter = cv2.arcLength(hull, True)
    for frac in (0.02, 0.03, 0.045, 0.06, 0.08, 0.1):
        approx = cv2.approxPolyDP(hull, frac * perimeter, True)
        if len(approx) == 4:
            return approx.reshape(4, 2).astype(np.float64)
    return cv2.boxPoints(cv2.minAreaRect(cand.outline.astype(np.float32))).astype(np.float64)


_EDGE_STEP = 0.25  # pixels between samples of an edge profile
_EDGE_REACH = 2.0  # search half-width around the pixel outline, pixels
_EDGE_SS = np.arange(-_EDGE_REACH, _EDGE_REACH + 1e-9, _EDGE_STEP)
_EDGE_SPAN = (0.15, 0.85)  # the part of each side that is sampled: corners are rounded by blur


def edge_points(
    roi: _Roi, corners: np.ndarray, black: float, white: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel points (raw pixels) where the grey level crosses half-way between black and white on
    the way in from outside, along the middle of each side of the quad; returns (points N x 2, side
    index of each point).

    Where the white frame is thinner than the blur (small patterns at 320x240, next to a black cell) a
    profile may never reach the level: it gives no point."""
    p0 = corners
    p1 = np.roll(corners, -1, axis=0)
    d = p1 - p0
    length = np.hypot(d[:, 0], d[:, 1])
    if np.any(length < 2):
        return np.empty((0, 2)), np.empty(0, int)
    d = d / length[:, None]
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    outward = np.einsum("ij,ij->i", n, (p0 + p1) / 2 - corners.mean(axis=0))
    n = np.where(outward[:, None] < 0, -n, n)
    counts = np.clip(length, 6, 60).astype(int)
    side_of = np.repeat(np.arange(4), counts)
    # Position along each side: evenly spread over the sampled span.
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = np.arange(side_of.size) - starts[side_of]
    frac = _EDGE_SPAN[0] + (_EDGE_SPAN[1] - _EDGE_SPAN[0]) * k / np.maximum(counts[side_of] - 1, 1)
    base = p0[side_of] + (frac * length[side_of])[:, None] * d[side_of]
    normal = n[side_of]
    ss = _EDGE_SS
    pts = base[:, None, :] + ss[None, :, None] * normal[:, None, :]
    vals = roi.sample(pts.reshape(-1, 2)).reshape(len(base), len(ss))
    level = (black + white) / 2
    above = vals >= level
    m = len(ss)
    # The outermost sample at or above the level in each profile; the crossing lies between it and the
    # next sample out.
    last = m - 1 - np.argmax(above[:, ::-1], axis=1)
    rows = np.nonzero(above.any(axis=1) & (last < m - 1))[0]
    j = last[rows]
    g0, g1 = vals[rows, j], vals[rows, j + 1]
    step = np.divide(g0 - level, g0 - g1, out=np.zeros_like(g0), where=g0 != g1)
    s_cross = ss[j] + step * _EDGE_STEP
    return base[rows] + s_cross[:, None] * normal[rows], side_of[rows]


def fit_lines(points: np.ndarray, side_of: np.ndarray, sides: int = 4) -> np.ndarray | None:
    """Total-least-squares line through each side's points: rows (x̄, ȳ, cos α, sin α)."""
    counts = np.bincount(side_of, minlength=sides).astype(float)
    if np.any(counts < 3):
        return None
    mx = np.bincount(side_of, points[:, 0], sides) / counts
    my = np.bincount(side_of, points[:, 1], sides) / counts
    dx, dy = points[:, 0] - mx[side_of], points[:, 1] - my[side_of]
    sxx = np.bincount(side_of, dx * dx, sides)
    syy = np.bincount(side_of, dy * dy, sides)
    sxy = np.bincount(side_of, dx * dy, sides)
    alpha = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    return np.stack([mx, my, np.cos(alpha), np.sin(alpha)], axis=1)


def _robust_lines(points: np.ndarray, side_of: np.ndarray) -> np.ndarray | None:
    """Lines fitted twice: the second time without the points more than 3 robust sigmas off the
    first line (a speck touching the edge, a profile that crossed at the frame's inner edge)."""
    lines = fit_lines(points, side_of)
    if lines is None:
        return None
    l = lines[side_of]
    resid = np.abs((points[:, 0] - l[:, 0]) * l[:, 3] - (points[:, 1] - l[:, 1]) * l[:, 2])
    mad = np.median(resid) * 1.4826 + 1e-3
    keep = resid < 3 * mad + 0.05
    if keep.all():
        return lines
    refit = fit_lines(points[keep], side_of[keep])
    return lines if refit is None else refit


def intersect_consecutive(lines: np.ndarray) -> np.ndarray | None:
    """Corner i where side i-1 meets side i, for lines given as (x0, y0, cos, sin)."""
    a, b = np.roll(lines, 1, axis=0), lines
    det = a[:, 2] * b[:, 3] - a[:, 3] * b[:, 2]
    if np.any(np.abs(det) < 1e-9):
        return None
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    t = (dx * b[:, 3] - dy * b[:, 2]) / det
    return np.stack([a[:, 0] + t * a[:, 2], a[:, 1] + t * a[:, 3]], axis=1)


def refine_quad(
    roi: _Roi, quad: np.ndarray, calibration: Calibration, black: float, white: float
) -> np.ndarray | None:
    """Ideal-pixel corners of the pattern outline: a line fitted to each side's sub-pixel edge points
    after removing lens distortion (a straight edge is straight only in the ideal image)."""
    points, side_of = edge_points(roi, quad, black, white)
    if len(points) < 16:
        return None
    lines = _robust_lines(calibration.undistort_px(points), side_of)
    return None if lines is None else intersect_consecutive(lines)


def _model_homography(ideal_quad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners reordered so that 0-1 and 3-2 are the long sides, and the homography from pattern
    coordinates (in cells, centre 0, long axis u from corner 0 toward corner 1) to ideal pixels."""
    q = ideal_quad
    e = [np.linalg.norm(q[(i + 1) % 4] - q[i]) for i in range(4)]
    if e[1] + e[3] > e[0] + e[2]:
        q = np.roll(q, -1, axis=0)
    hu, hv = PATTERN_LONG_CELLS / 2, PATTERN_SHORT_CELLS / 2
    model = np.array([[-hu, -hv], [hu, -hv], [hu, hv], [-hu, hv]], np.float32)
    return q, cv2.getPerspectiveTransform(model, q.astype(np.float32))


def pinhole_read(
    roi: _Roi, hom: np.ndarray, calibration: Calibration, level: float, contrast: float
) -> CellRead:
    """Read the cells through the outline's homography: each cell at its place in the standard,
    sampled at its centre and 8 neighbours a third of a cell away."""
    model_pts = (_CELL_SAMPLES[None, :, :] + np.stack([CELL_OFFSETS, np.zeros(5)], 1)[:, None, :]).reshape(-1, 1, 2)
    ideal = cv2.perspectiveTransform(model_pts, hom).reshape(-1, 2)
    vals = roi.sample(calibration.distort_px(ideal)).reshape(5, -1)
    bits, margins = [], []
    for k in range(5):
        bit, margin = classify_samples(vals[k], level, contrast)
        bits.append(bit)
        margins.append(margin)
    return CellRead(tuple(bits), tuple(margins))


# A cell's centre and 8 neighbours a quarter of a cell away: far enough to see a misplaced read, close
# enough to stay inside the cell under blur at 320x240.
_CELL_SAMPLES = np.array([(a, b) for a in (-0.25, 0, 0.25) for b in (-0.25, 0, 0.25)])


def _match_dims(
    plane_quads: dict[int, np.ndarray], side: int, dims_list: Sequence[Dims]
) -> tuple[int, float] | None:
    best: tuple[int, float] | None = None
    for i, dims in enumerate(dims_list):
        q = plane_quads[i]
        c = cell_size(dims, side)
        long = (np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3])) / 2 / PATTERN_LONG_CELLS
        short = (np.linalg.norm(q[3] - q[0]) + np.linalg.norm(q[2] - q[1])) / 2 / PATTERN_SHORT_CELLS
        err = max(abs(long / c - 1), abs(short / c - 1))
        if best is None or err < best[1]:
            best = (i, float(err))
    return best


def _pose_pinhole(
    roi: _Roi, cand: Candidate, calibration: Calibration, dims_list: Sequence[Dims],
    threshold: float, black: float, white: float,
) -> Detection | str:
    quad = _initial_quad(cand)
    level = (black + white) / 2
    ideal_quad = refine_quad(roi, quad, calibration, black, white)
    if ideal_quad is None:
        return "outline not found to sub-pixel"
    q, hom = _model_homography(ideal_quad)
    read = pinhole_read(roi, hom, calibration, level, white - black)
    oriented = read.oriented()
    side = read.side()
    if oriented is None or side is None:
        return f"cells unreadable {read.bits}"
    bits, reversed_, margins = oriented
    plane_quads = {}
    for i, dims in enumerate(dims_list):
        try:
            plane_quads[i] = calibration.ideal_to_plane(q, up_height(dims, side))
        except CalibrationError as exc:
            return str(exc)
    match = _match_dims(plane_quads, side, dims_list)
    if match is None or match[1] > MAX_SIZE_ERROR:
        return f"side {side}: size off by {match[1] if match else float('nan'):.0%} (not this box's up face)"
    idx, size_err = match
    dims = dims_list[idx]
    h = up_height(dims, side)
    pq = plane_quads[idx]
    centre = pq.mean(axis=0)
    axis = (pq[1] + pq[2] - pq[0] - pq[3]) / 2  # from the u = -2.75 end to the u = +2.75 end
    if reversed_:
        axis = -axis
    phi = math.degrees(math.atan2(axis[1], axis[0])) % 360.0
    theta, delta = _wrap_axis(phi)
    p, r = _combine(side, phi, centre, h)
    centre_px = calibration.distort_px(calibration.plane_to_ideal(centre[None, :], h))[0]
    long_px = float((np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3])) / 2)
    return Detection(
        side, p, r, theta, delta, phi, (float(centre_px[0]), float(centre_px[1])), dims, idx, "pinhole",
        {"pattern_px": long_px, "pattern_area_px": cand.area, "cell_margins": list(margins),
         "size_error": size_err, "threshold": threshold},
    )


# --- thesis method ----------------------------------------------------------------------------------


def _pose_thesis(
    roi: _Roi, cand: Candidate, calibration: Calibration, dims_list: Sequence[Dims],
    threshold: float, black: float, white: float,
) -> Detection | str:
    read = thesis_read(roi.image, cand.shifted(-roi.x0, -roi.y0), threshold, white - black)
    oriented = read.oriented()
    side = read.side()
    if oriented is None or side is None:
        return f"cells unreadable {read.bits}"
    _, reversed_, margins = oriented
    u = np.array([math.cos(cand.theta), math.sin(cand.theta)])
    v = np.array([-u[1], u[0]])
    c0 = np.array(cand.centre)
    raw = np.array([c0, c0 - u * cand.long_px / 2, c0 + u * cand.long_px / 2,
                    c0 - v * cand.short_px / 2, c0 + v * cand.short_px / 2])
    ideal = calibration.undistort_px(raw)
    best: tuple[int, float, np.ndarray] | None = None
    for i, dims in enumerate(dims_list):
        try:
            pl = calibration.ideal_to_plane(ideal, up_height(dims, side))
        except CalibrationError as exc:
            return str(exc)
        c = cell_size(dims, side)
        long = np.linalg.norm(pl[2] - pl[1]) / PATTERN_LONG_CELLS
        short = np.linalg.norm(pl[4] - pl[3]) / PATTERN_SHORT_CELLS
        err = max(abs(long / c - 1), abs(short / c - 1))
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
    theta, delta = _wrap_axis(phi)
    p, r = _combine(side, phi, pl[0], up_height(dims, side))
    return Detection(
        side, p, r, theta, delta, phi, (float(c0[0]), float(c0[1])), dims, idx, "thesis",
        {"pattern_px": cand.long_px, "pattern_area_px": cand.area, "cell_margins": list(margins),
         "size_error": size_err, "threshold": threshold},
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
    hist = grey_histogram(grey)
    threshold = frame_threshold(grey, options.threshold, hist)
    black, white = class_levels(hist, threshold)
    if method == "pinhole":
        candidates = find_candidates_fast(grey, threshold, options)
        pose_fn = _pose_pinhole
    else:
        candidates = find_candidates(grey, threshold, options)
        pose_fn = _pose_thesis
    detections, rejections = [], []
    for cand in candidates:
        roi = _Roi.around(grey, cand.bbox, margin=4)
        result = pose_fn(roi, cand, calibration, dims_list, threshold, black, white)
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
        antenna=antenna,
        urn=urn,
    )

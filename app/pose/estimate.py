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
    side_from_bits,
    up_height,
)
from app.pose.rotation import euler_xyz, euler_zyz, quaternion, rotation_for
from app.pose.vision import (
    Candidate,
    CellRead,
    VisionOptions,
    binarize,
    find_candidates,
    find_candidates_fast,
    frame_threshold,
    local_levels,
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
    grey: np.ndarray  # the same window, uint8

    @classmethod
    def around(cls, grey: np.ndarray, bbox: tuple[int, int, int, int], margin: int) -> _Roi:
        x, y, w, h = bbox
        x0, y0 = max(x - margin, 0), max(y - margin, 0)
        x1, y1 = min(x + w + margin, grey.shape[1]), min(y + h + margin, grey.shape[0])
        window = grey[y0:y1, x0:x1]
        return cls(window.astype(np.float32), x0, y0, window)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Bilinear grey values at image points (N x 2); outside the window reads as 0."""
        return sample_bilinear(self.image, np.asarray(points, float) - (self.x0, self.y0))


def split_direction(phi: float) -> tuple[float, float]:
    """(θ in [-90, 90), δ in {0, 180}) with θ + δ ≡ φ (degrees): the pattern's axis and the offset
    that the white end adds to it (9.8)."""
    phi = phi % 360.0
    if phi < 90.0:
        return phi, 0.0
    if phi >= 270.0:
        return phi - 360.0, 0.0
    return phi - 180.0, 180.0


def _combine(side: int, phi_deg: float, centre_xy: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    r = rotation_for(side, math.radians(phi_deg))
    return np.array([centre_xy[0], centre_xy[1], h / 2.0]), r


# --- pinhole (exact) method -------------------------------------------------------------------------


def _initial_quad(cand: Candidate) -> tuple[np.ndarray, float]:
    """Four corners (image pixels, in outline order) of the smallest quadrilateral around the blob's
    convex hull (OpenCV's approxPolyN: area-minimal, so each side hugs the outline), and how far
    (pixels) the hull strays inside it: the edge search must reach that far, which grows where lens
    distortion bows the long sides of a large pattern."""
    hull = cv2.convexHull(cand.outline.astype(np.float32))
    try:
        quad = cv2.approxPolyN(hull, 4).reshape(4, 2).astype(np.float64)
    except cv2.error:
        quad = cv2.boxPoints(cv2.minAreaRect(hull)).astype(np.float64)
    if cv2.arcLength(hull, True) < _SMALL_OUTLINE_PX:
        return quad, 0.5  # too small for lens distortion to bow its sides: the pixel staircase only
    pts = hull.reshape(-1, 2).astype(np.float64)
    d = np.roll(quad, -1, axis=0) - quad
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.hypot(d[:, 0], d[:, 1])[:, None]
    # Distance of every hull point to every side's line; a point's own side is the nearest.
    dist = np.abs(np.einsum("pkj,kj->pk", pts[:, None, :] - quad[None, :, :], n))
    return quad, float(dist.min(axis=1).max())


_SMALL_OUTLINE_PX = 200.0  # outline length below which the hull's slack is not worth measuring


_EDGE_STEP = 0.25  # pixels between samples of an edge profile
_EDGE_REACH = 2.0  # search half-width around a side that fits the outline to a pixel
_PROFILE_OFFSETS: dict[int, np.ndarray] = {}


def _profile_offsets(reach: float) -> np.ndarray:
    """Sample offsets along a profile, -reach .. +reach, cached per whole number of steps."""
    n = math.ceil(reach / _EDGE_STEP)
    if n not in _PROFILE_OFFSETS:
        _PROFILE_OFFSETS[n] = (np.arange(-n, n + 1) * _EDGE_STEP).astype(np.float32)
    return _PROFILE_OFFSETS[n]


_EDGE_SPAN = (0.15, 0.85)  # the part of each side that is sampled: corners are rounded by blur
_EDGE_MAX_SAMPLES = 40  # profiles per side; more adds time, not accuracy
_FRACTIONS = {
    n: np.linspace(_EDGE_SPAN[0], _EDGE_SPAN[1], n, dtype=np.float32)[:, None]
    for n in range(6, _EDGE_MAX_SAMPLES + 1)
}


def edge_points(
    roi: _Roi, corners: np.ndarray, reach: float = _EDGE_REACH
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Sub-pixel points (raw pixels) where the grey level crosses half-way between black and white on
    the way in from outside, along the middle of each side of the quad; returns (points N x 2, number
    of points of each side in side order, black, white).

    The two levels come from the profiles themselves: black is the median of their outer ends, white
    a high quantile of their peaks (some peaks are a thin frame's, lowered by blur). Measured right at
    the pattern, they follow uneven light and vignetting across the shelf.

    A profile that never reaches the level (a white frame thinner than the blur, next to a black cell,
    in small patterns at 320x240) gives no point. The per-side geometry is done in Python floats:
    for four sides that is several times cheaper than numpy's per-call overhead."""
    pts = corners.tolist()
    cx = (pts[0][0] + pts[1][0] + pts[2][0] + pts[3][0]) / 4
    cy = (pts[0][1] + pts[1][1] + pts[2][1] + pts[3][1]) / 4
    geometry, counts = [], []
    offsets = _profile_offsets(reach)
    for i in range(4):
        (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % 4]
        dx, dy = x1 - x0, y1 - y0
        length = math.hypot(dx, dy)
        if length < 2:
            return np.empty((0, 2)), np.zeros(4, int), 0.0, 0.0
        nx, ny = -dy / length, dx / length
        if nx * ((x0 + x1) / 2 - cx) + ny * ((y0 + y1) / 2 - cy) < 0:
            nx, ny = -nx, -ny  # outward
        geometry.append((dx, dy, x0 - roi.x0, y0 - roi.y0, nx, ny))
        counts.append(min(max(int(length), 6), _EDGE_MAX_SAMPLES))
    per_profile = np.array(geometry, np.float32)[np.repeat(np.arange(4), counts)]
    fractions = np.concatenate([_FRACTIONS[c] for c in counts])
    base_all = fractions * per_profile[:, 0:2] + per_profile[:, 2:4]
    normal_all = per_profile[:, 4:6]
    # One two-channel float map: remap reads it without the copies that split x / y maps would need.
    grid = base_all[:, None, :] + offsets[None, :, None] * normal_all[:, None, :]
    vals = cv2.remap(roi.image, grid, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    outer = vals[:, -1]
    peaks = vals.max(axis=1)
    k_black, k_white = outer.size // 2, int(peaks.size * 0.9)
    black = float(np.partition(outer, k_black)[k_black])
    white = float(np.partition(peaks, k_white)[k_white])
    if white - black < 8:
        return np.empty((0, 2)), np.zeros(4, int), black, white  # no edge to speak of
    # Half-way between the plateaus; a profile whose peak falls short of that (a white frame thinner than
    # the blur, beside a black cell: small patterns at 320x240) is taken half-way up to its own peak,
    # about a quarter pixel outward there, rather than losing that stretch of the side.
    mid = (black + white) / 2
    level = np.where(
        peaks >= mid, mid, np.where(peaks - black > 0.3 * (white - black), (black + peaks) / 2, np.inf)
    )
    level = level[:, None]
    above = vals >= level
    m = len(offsets)
    # The outermost sample at or above the level in each profile; the crossing lies between it and the
    # next sample out.
    last = m - 1 - np.argmax(above[:, ::-1], axis=1)
    good = last < m - 1  # a row with no sample above the level has argmax 0, so last = m - 1 too
    rows = np.flatnonzero(good)
    j = last[rows]
    g0, g1 = vals[rows, j], vals[rows, j + 1]  # g0 >= level > g1, so g0 - g1 > 0
    s_cross = offsets[j] + (g0 - level[rows, 0]) / (g0 - g1) * _EDGE_STEP
    points = (base_all[rows] + s_cross[:, None] * normal_all[rows]).astype(np.float64)
    points += (roi.x0, roi.y0)
    per_side = np.add.reduceat(good, np.cumsum([0, *counts[:-1]])).astype(int)
    return points, per_side, black, white


def fit_side_lines(
    points: np.ndarray, per_side: np.ndarray
) -> list[tuple[float, float, float, float]] | None:
    """A total-least-squares line (x0, y0, cos, sin) through each side's points, fitted again without
    the points more than 3 robust sigmas off it (a speck touching the side, a profile that crossed at
    the frame's inner edge). Least squares plus one trimmed refit costs a tenth of an M-estimator
    (cv2.DIST_HUBER iterates), and gives the same lines on these points."""
    if per_side.min() < 3:
        return None
    pts32 = points.astype(np.float32)
    bounds = np.cumsum([0, *per_side.tolist()]).tolist()
    fits = [
        cv2.fitLine(pts32[bounds[i] : bounds[i + 1]], cv2.DIST_L2, 0, 0.01, 0.01).ravel() for i in range(4)
    ]
    lines = np.array(fits)[np.repeat(np.arange(4), per_side)]  # (vx, vy, x0, y0) per point
    resid = np.abs((pts32[:, 0] - lines[:, 2]) * lines[:, 1] - (pts32[:, 1] - lines[:, 3]) * lines[:, 0])
    k = resid.size // 2
    cut = 3 * 1.4826 * float(np.partition(resid, k)[k]) + 0.05
    out = []
    for i in range(4):
        vx, vy, x0, y0 = fits[i].tolist()
        keep = resid[bounds[i] : bounds[i + 1]] < cut
        if not keep.all() and keep.sum() >= 3:
            vx, vy, x0, y0 = (
                cv2.fitLine(pts32[bounds[i] : bounds[i + 1]][keep], cv2.DIST_L2, 0, 0.01, 0.01)
                .ravel()
                .tolist()
            )
        out.append((x0, y0, vx, vy))
    return out


def intersect_consecutive(lines: list[tuple[float, float, float, float]]) -> np.ndarray | None:
    """Corner i where side i-1 meets side i, for lines given as (x0, y0, cos, sin)."""
    out = []
    for i in range(4):
        ax, ay, au, av = lines[i - 1]
        bx, by, bu, bv = lines[i]
        det = au * bv - av * bu
        if abs(det) < 1e-9:
            return None
        t = ((bx - ax) * bv - (by - ay) * bu) / det
        out.append((ax + t * au, ay + t * av))
    return np.array(out)


@dataclass
class Outline:
    """A pattern's outline in ideal pixels: its corners, the sub-pixel edge points they came from
    (with the side, 0-3, each lies on) and the grey levels on either side of the edge."""

    corners: np.ndarray
    points: np.ndarray
    side_of: np.ndarray
    black: float
    white: float


def refine_quad(roi: _Roi, quad: np.ndarray, calibration: Calibration, slack: float = 1.0) -> Outline | None:
    """The outline to sub-pixel precision: a line fitted to each side's edge points after removing lens
    distortion (a straight edge is straight only in the ideal image), corners where they meet. `slack`
    is how far the pixel outline may stray from the quad's sides."""
    points, per_side, black, white = edge_points(roi, quad, max(_EDGE_REACH, slack + 1.5))
    if len(points) < 16:
        return None
    ideal = calibration.undistort_px(points)
    lines = fit_side_lines(ideal, per_side)
    corners = None if lines is None else intersect_consecutive(lines)
    if corners is None:
        return None
    return Outline(corners, ideal, np.repeat(np.arange(4), per_side), black, white)


def parallel_pair_corners(outline: Outline) -> np.ndarray | None:
    """Corners from lines fitted with one direction per pair of opposite sides. Not exact under
    perspective (opposite sides meet at a vanishing point), but steady when one short side has only a
    few noisy points: used to re-read cells that the free fit left unreadable."""
    lines = []
    dirs = []
    for pair in ((0, 2), (1, 3)):
        centred = []
        for k in pair:
            pts = outline.points[outline.side_of == k]
            if len(pts) < 2:
                return None
            centred.append(pts - pts.mean(axis=0))
        c = np.concatenate(centred)
        sxx, syy, sxy = float(c[:, 0] @ c[:, 0]), float(c[:, 1] @ c[:, 1]), float(c[:, 0] @ c[:, 1])
        a = 0.5 * math.atan2(2 * sxy, sxx - syy)
        dirs.append((math.cos(a), math.sin(a)))
    for k in range(4):
        mx, my = outline.points[outline.side_of == k].mean(axis=0).tolist()
        lines.append((mx, my, *dirs[k % 2]))
    return intersect_consecutive(lines)


def fit_rectangle_on_plane(
    plane_pts: np.ndarray, side_of: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The rectangle through edge points on the surface plane, where the pattern is an exact rectangle:
    one direction u shared by the four sides (the short sides' points turned a quarter turn), each
    side's offset the mean of its points. Sides 0 and 2 are the long ones, 1 is at the +u end.
    Returns (centre, u, length, width)."""
    counts = np.bincount(side_of, minlength=4)
    means = np.stack(
        [
            np.bincount(side_of, plane_pts[:, 0], 4) / counts,
            np.bincount(side_of, plane_pts[:, 1], 4) / counts,
        ],
        axis=1,
    )
    centred = plane_pts - means[side_of]
    turned = np.where((side_of % 2 == 1)[:, None], np.stack([-centred[:, 1], centred[:, 0]], axis=1), centred)
    sxx, syy = float(turned[:, 0] @ turned[:, 0]), float(turned[:, 1] @ turned[:, 1])
    sxy = float(turned[:, 0] @ turned[:, 1])
    a = 0.5 * math.atan2(2 * sxy, sxx - syy)
    u = np.array([math.cos(a), math.sin(a)])
    if float(u @ (means[1] - means[3])) < 0:
        u = -u
    n = np.array([-u[1], u[0]])
    along = 0.5 * float(u @ (means[1] + means[3]))
    across = 0.5 * float(n @ (means[0] + means[2]))
    length = abs(float(u @ (means[1] - means[3])))
    width = abs(float(n @ (means[0] - means[2])))
    return along * u + across * n, u, length, width


_MODEL_CORNERS = np.array(
    [
        [-PATTERN_LONG_CELLS / 2, -PATTERN_SHORT_CELLS / 2],
        [PATTERN_LONG_CELLS / 2, -PATTERN_SHORT_CELLS / 2],
        [PATTERN_LONG_CELLS / 2, PATTERN_SHORT_CELLS / 2],
        [-PATTERN_LONG_CELLS / 2, PATTERN_SHORT_CELLS / 2],
    ],
    np.float32,
)


def _side_lengths(q: np.ndarray) -> list[float]:
    pts = q.tolist()
    return [math.dist(pts[i], pts[(i + 1) % 4]) for i in range(4)]


def _model_homography(ideal_quad: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Corners reordered so that 0-1 and 3-2 are the long sides, the homography from pattern
    coordinates (in cells, centre 0, long axis u from corner 0 toward corner 1) to ideal pixels, and
    by how many places the corners were turned (0 or 1)."""
    e = _side_lengths(ideal_quad)
    roll = 1 if e[1] + e[3] > e[0] + e[2] else 0
    q = ideal_quad[[1, 2, 3, 0]] if roll else ideal_quad
    return q, cv2.getPerspectiveTransform(_MODEL_CORNERS, q.astype(np.float32)), roll


def pinhole_read(
    roi: _Roi,
    hom: np.ndarray,
    calibration: Calibration,
    level: float,
    contrast: float,
    extra: np.ndarray | None = None,
    cell_px: float = 100.0,
) -> tuple[CellRead, np.ndarray]:
    """Read the cells through the outline's homography: each cell at its place in the standard,
    sampled at its centre and its 8 neighbours (9.8): a quarter of a cell away, or one pixel away when
    a cell is under 4 pixels wide, so that the samples stay clear of the blurred cell borders."""
    spread = min(0.25, 1.0 / max(cell_px, 1e-6))
    ideal = cv2.perspectiveTransform(_cell_sample_points(spread), hom).reshape(-1, 2)
    n = len(ideal)
    if extra is not None:
        # Points the caller also needs in raw pixels ride along: one distortion call instead of two.
        ideal = np.concatenate([ideal, extra])
    raw = calibration.distort_px(ideal)
    vals = roi.sample(raw[:n]).reshape(5, -1)
    return classify_cells(vals, level, contrast), raw[n:]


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


def _cell_sample_points(spread: float) -> np.ndarray:
    """The 5 x 9 sample points in pattern coordinates (cells) for a neighbour spacing, cached by
    spacing rounded to 1/64 of a cell."""
    key = round(spread * 64) / 64
    pts = _SAMPLE_CACHE.get(key)
    if pts is None:
        pts = (_CELL_CENTRES + key * _NEIGHBOURS).reshape(-1, 1, 2)
        if len(_SAMPLE_CACHE) < 64:
            _SAMPLE_CACHE[key] = pts
    return pts


def _size_error(plane_quad: np.ndarray, c: float) -> float:
    """How far a quad on the surface is from the standard's 5.5c x 1.5c, as a fraction of c."""
    e = _side_lengths(plane_quad)
    long = (e[0] + e[2]) / 2 / PATTERN_LONG_CELLS
    short = (e[1] + e[3]) / 2 / PATTERN_SHORT_CELLS
    return max(abs(long / c - 1), abs(short / c - 1))


def _pose_pinhole(
    roi: _Roi,
    cand: Candidate,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    threshold: float,
) -> Detection | str:
    quad, slack = _initial_quad(cand)
    outline = refine_quad(roi, quad, calibration, slack)
    if outline is None:
        return "outline not found to sub-pixel"
    black, white = outline.black, outline.white
    q, hom, roll = _model_homography(outline.corners)
    e = _side_lengths(q)
    cell_px = (e[0] + e[2]) / 2 / PATTERN_LONG_CELLS
    # The image of the pattern's centre is where the homography puts (0, 0): where the diagonals meet,
    # a projective invariant, so exact under perspective.
    centre_ideal = cv2.perspectiveTransform(np.zeros((1, 1, 2)), hom).reshape(1, 2)
    read, centre_raw = pinhole_read(
        roi, hom, calibration, (black + white) / 2, white - black, centre_ideal, cell_px
    )
    if read.side() is None:
        steadier = parallel_pair_corners(outline)
        if steadier is not None:
            q, hom, roll = _model_homography(steadier)
            centre_ideal = cv2.perspectiveTransform(np.zeros((1, 1, 2)), hom).reshape(1, 2)
            read, centre_raw = pinhole_read(
                roi, hom, calibration, (black + white) / 2, white - black, centre_ideal, cell_px
            )
    oriented = read.oriented()
    side = side_from_bits(oriented[0]) if oriented else None
    if oriented is None or side is None:
        return f"cells unreadable {read.bits}"
    _, reversed_, margins = oriented
    side_of = (outline.side_of - roll) % 4  # in the reordered corners' numbering: 0, 2 long; 1 at +u
    # The box whose up face this is: the one whose pattern, back-projected onto the plane of its up
    # face, has the standard's size. Another face's pattern seen at a slant fails this for every box.
    best: tuple[float, int, tuple[np.ndarray, np.ndarray, float, float]] | None = None
    for i, dims in enumerate(dims_list):
        h_i = up_height(dims, side)
        try:
            fit = fit_rectangle_on_plane(calibration.ideal_to_plane(outline.points, h_i), side_of)
        except CalibrationError as exc:
            return str(exc)
        c = cell_size(dims, side)
        err = max(abs(fit[2] / (PATTERN_LONG_CELLS * c) - 1), abs(fit[3] / (PATTERN_SHORT_CELLS * c) - 1))
        if best is None or err < best[0]:
            best = (err, i, fit)
    assert best is not None
    size_err, idx, (centre, u, _, _) = best
    if size_err > MAX_SIZE_ERROR:
        return f"side {side}: size off by {size_err:.0%} (not this box's up face)"
    dims = dims_list[idx]
    h = up_height(dims, side)
    ux, uy = (-u if reversed_ else u).tolist()
    phi = math.degrees(math.atan2(uy, ux)) % 360.0
    theta, delta = split_direction(phi)
    p, r = _combine(side, phi, centre, h)
    centre_px = centre_raw[0].tolist()
    return Detection(
        side,
        p,
        r,
        theta,
        delta,
        phi,
        (centre_px[0], centre_px[1]),
        dims,
        idx,
        "pinhole",
        {
            "pattern_px": (e[0] + e[2]) / 2,
            "pattern_area_px": cand.area,
            "cell_margins": list(margins),
            "size_error": size_err,
            "threshold": threshold,
        },
    )


# --- thesis method ----------------------------------------------------------------------------------


def _pose_thesis(
    roi: _Roi,
    cand: Candidate,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    threshold: float,
) -> Detection | str:
    black, white = local_levels(roi.grey, threshold)
    read = thesis_read(roi.image, cand.shifted(-roi.x0, -roi.y0), threshold, white - black)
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
    theta, delta = split_direction(phi)
    p, r = _combine(side, phi, pl[0], up_height(dims, side))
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
    if options.threshold == "otsu":
        # One pass gives both the threshold and the binary image.
        thr, binary = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        threshold = float(thr)
    else:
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
        roi = _Roi.around(grey, cand.bbox, margin=4)
        result = pose_fn(roi, cand, calibration, dims_list, threshold)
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

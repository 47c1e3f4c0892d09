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

import enum
import functools
import itertools
import math
import operator
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime

import cv2
import numpy as np

from app.models import DimsModel, Pose, PoseCandidate, PoseQuality, PoseUncertainty
from app.pose.blurred import InferredRectangle, blurred_candidates, fit_rectangle_one_short_side
from app.pose.calibration import Calibration, CalibrationError
from app.pose.cell_pitch import CellPitch, cell_pitch
from app.pose.dims import Dims
from app.pose.isolate import (
    WINDOW_CELLS,
    block_means,
    expected_cell_px,
    few_edges,
    find_candidates_bounded,
    is_noise,
    local_binary,
    noise_mask,
)
from app.pose.labelled import (
    WidthInferredRectangle,
    fit_rectangle_one_long_side,
    fit_rectangle_past_a_step,
)
from app.pose.outline import (
    EdgePoints,
    Rectangle,
    Window,
    edge_points,
    fit_rectangle,
    grid_cycles,
    initial_quad,
    thin_frame_bias,
)
from app.pose.pattern import (
    CELL_OFFSETS,
    PATTERN_LONG_CELLS,
    PATTERN_SHORT_CELLS,
    SAMPLE_STEPS,
    cell_size,
    sample_spread,
    side_from_bits,
    up_height,
)
from app.pose.read_checks import (
    BLURRED_FRAME_FROM_PX,
    grey_marks,
    ink_lighter_than_surround,
    read_mixed_cells,
    refuted_by_the_model,
    side_without_paper,
)
from app.pose.rotation import euler_xyz, euler_zyz, quaternion, rotation_for
from app.pose.stacks import feasible_supports
from app.pose.uncertainty import (
    NOT_GIVEN_SIGMAS,
    SupportList,
    cells_weight,
    pinhole_evidence,
    pinhole_uncertainty,
    snapped_height_95,
    support_arrays,
    thesis_uncertainty,
)
from app.pose.vision import (
    Candidate,
    CellRead,
    VisionOptions,
    binarize,
    find_candidates,
    find_candidates_fast,
    frame_threshold,
    local_levels,
    otsu_threshold,
    thesis_read,
    to_grey,
)

METHODS = ("pinhole", "thesis")

# A pattern whose size on its supposed plane differs from the standard by more than this is not the up
# face of that box: usually another face's pattern seen at a slant, or a box of other dimensions.
MAX_SIZE_ERROR = 0.2
# An outline longer than the standard's shape by more than this share, read by the level, is read again
# on the rectangle of the standard's length for its width set against either end (`_read_at_each_end`):
# a blob run past one end stretches the read's cells over the pattern, and on a square shelf (seed
# 67462) an outline 18 % long read side 4 where side 6 is up, the end against the pattern's own frame
# reading 6; on another (61446) a shipping label's barcode 12 % long read side 4, neither end's cells
# all decided. So one end at least must read the outline's side, and neither another. Longer than the
# standard only: a label against a long side widens an outline, and the length its width gives is
# then no pattern's (`app.pose.labelled` takes those).
ENDS_AGREE_FROM = 0.08
# The same at the height a fit puts the face (snapped, or measured with its sigma): a size known so
# loosely that a support 3 sigmas off still explains it (a blob a few pixels wide whose length is
# inferred from its width) says nothing of which box it is, yet would fit every one on the surface.
MAX_SNAPPED_SIZE_ERROR = 1.5 * MAX_SIZE_ERROR
# A rectangle inferred from its width (`app.pose.blurred`) is too long, never too short: the thin
# frame's blur widens the width it is inferred from. So its cells' pitch puts the pattern shorter
# (harsh shelves, bench_uncertainty seeds 800000-802999 and 200000-200749: -17 % to +1.3 % on 1,235
# right poses); a pitch longer by this much means the steps between the cells are not where the read
# puts them: a blob holding part of its pattern's ink, read a cell off (+10.7 % at seed 200377, side
# 6 read as 4).
MAX_PITCH_OVER_INFERRED = 0.05
# Opposite sides of a pattern on a level face are parallel on its plane to a fraction of a degree;
# a vertical face's pattern back-projected onto a level plane converges toward the camera's foot point.
MAX_SKEW_DEG = 7.0
# ... and its vertical edges point at the camera's foot, to this many degrees beside their own error.
FOOT_TOLERANCE_DEG = 5.0
# A face seen at a slant whose long sides stay parallel (a vertical face's pattern lying along it) is a
# parallelogram on the fit plane: both short sides turn one way from square (`Rectangle.shear_deg`).
# On 16,386 right poses of sweeps of the shelf sets (clean, square, raised, harsh: seeds 53000-53299,
# 54000-54299, 60000-60999, 61000-61999, 62000-62299, 66000-67999) at most 7.7° (harsh), 5.8° on
# sharp shelves; a vertical face's pattern posed as box 2's up face on square shelf 54147, 44°.
MAX_SHEAR_DEG = 20.0
# A pattern's edge points lie on its rectangle's sides to within a fraction of the edges' fall spread:
# on 62,000 right poses of bench_uncertainty's sets (training, held-out and sweep seeds) their RMS
# distance was at most 3.95 spreads (a label touching the frame), 1.5 at the 99.9th percentile. A
# blob of a face and its pattern, of a box's edge seen at a slant, of several things, lies further
# off (10 px at a spread of 0.6 px: a 1920x1080 shelf's vertical face read as a side, seed 600312).
MAX_EDGE_RMS_SPREADS = 6.0
MIN_EDGE_SPREAD_PX = 0.5  # ... of a spread no narrower than this (a sharp edge's is not measured finer)
# Above this fall spread (pixels) the outline's blur bias is no longer negligible; its uncertainty
# grows by BLUR_BIAS_PER_PX pixels per pixel of spread beyond it (see `_blur_bias_px`).
BLUR_BIAS_FROM_PX = 0.85
BLUR_BIAS_PER_PX = 3.0
BLUR_BIAS_MAX_PX = 0.5
# The outline's mean outward shift per side (pixels) at a fall spread: (spread, shift) knots, linear
# between them and flat beyond. Measured on training shelves (seeds 1900000-1900599 harsh, 1900000-
# 1900299 at 640x480: the size against the truth's, per visible up face): nil on a sharp image,
# 0.21-0.23 px from a spread of 0.88 to 1.12, then less (the thin frame's correction, sized from the
# same spread, takes more off), -0.33 px at 1.46. A rectangle whose length was inferred from its
# width (the frame at the black end blurred away) sits 0.51-0.63 px outward at every spread it
# occurs at (0.9-1.25).
BLUR_SHIFT_KNOTS = ((0.84, 0.0), (0.88, 0.21), (1.12, 0.20), (1.46, -0.33))
INFERRED_BLUR_SHIFT_PX = 0.57
# A stack whose score is within this of another support's is not told apart from it (see _fits_by_size).
SUPPORT_MARGIN = 1.0
SUPPORT_SIGMAS = 3.0  # a feasible support this many standard uncertainties from the measured one snaps
# Per side, pixels: what no averaging of edge points removes. EDGE_BIAS_PX sets the margin of the
# decisions on the size (the snap to a support, the assignment's costs): the thin frame's blur bias, a
# glare spot or JPEG move a side by up to that much. EDGE_NOISE_PX and STRETCH_DOUBT set the height's
# own sigma (`Fit.height_sigma`: `quality.height_sigma`, and `z_95` where the height is measured), now
# that `thin_frame_bias` takes the thin frame's bias off: on shelf renders (seeds 1950000-1950119, the
# up faces' own fits) the heights' errors were 0.35-0.39 of the 0.3 px sigma at the 95th percentile
# (z_95 15 mm for a 1 mm error). On a sharp image the rest is mostly the stretch of a label or tape
# touching the frame, corrected by STRETCH_PER_ASPECT on average only: on training shelves (seeds
# 1900000.., 400 on untagged trays, 200 at 640x480, 100 at 1920x1080) the share of errors inside
# 1.96 sigmas, and the median bound over the median error, were 94.0 % (4.28), 94.1 % (4.32) and
# 93.0 % (6.32) with a floor of 0.05 px alone, 95.2 % (3.52), 95.6 % (3.74) and 99.3 % (3.74) with
# 0.02 px and 0.28 of the aspect error. The decisions keep the wider margin: at 0.05 px a glare spot
# put one test face's height 3.9 sigmas off, measured instead of snapped to the surface it stood on.
EDGE_BIAS_PX = 0.3
EDGE_NOISE_PX = 0.02
STRETCH_DOUBT = 0.28  # the size's relative sigma per unit of aspect error, on a sharp image
# On a sharp image a label or tape touching the white frame extends the outline on one side: the
# pattern's size (length plus width) then reads larger by about this share of its aspect error, and
# its face that much nearer the camera. Measured on training shelves (seeds 1900000-1900299, 640x480,
# 993 visible up faces): the height's error over aspect error x distance has a median of 0.32-0.34 at
# aspect errors of 0.5-6 % (quartiles 0.22-0.44), where a side stretched alone would give 0.21 (the
# width) to 0.79 (the length). Under heavy blur the size's error does not follow the aspect (its own
# blur bias dominates, `_blur_bias_px`), so it is not applied there.
STRETCH_PER_ASPECT = 0.3
DEPTH_PENALTY = 2.0  # a fit's score: its distance in standard uncertainties, plus this per box under it
FIT_MARGIN = 1.0  # fits scoring more than this above the best one are listed as `unlikely`
# A height above the surface (a stack snap, or a height neither the surface nor a stack explains,
# reported as measured) is taken from a clean outline only: a label, tape or glare merged into a
# blurred frame stretches one side (aspect error) or tilts one (skew), and the size then puts the
# pattern on a stack of the wrong height, or gives it to another box, with all its cells read right.
MEASURED_MAX_ASPECT_ERROR = 0.06
MEASURED_MAX_SKEW_DEG = 3.0
# The candidate search runs on the frame at half size when it is at least this wide and every cell the
# given boxes can show is at least this many pixels: 5 px at half size, a white frame of 1.25 px,
# larger than the cells of 320x240 frames that the search finds at full size (3-4 px). On
# bench_pose's 1920x1080 shelves a frame then costs 11-13 ms instead of 21-24.
HALF_SIZE_MIN_WIDTH = 1280
HALF_SIZE_MIN_CELL_PX = 10.0


@dataclass
class Fit:
    """One box a pattern may be the up face of: where that box would be (SPEC §12)."""

    dims_index: int
    support: float  # Z of the face the box rests on
    support_kind: str  # "surface", "stack" or "measured"
    size_error: float
    P: np.ndarray | None
    R: np.ndarray | None
    phi_deg: float = 0.0
    score: float = 0.0  # lower is likelier
    z_measured: float | None = None  # the up face's Z from the pattern's size
    z_sigma: float | None = None  # the decisions' (EDGE_BIAS_PX)
    height_sigma: float | None = None  # the measurement's own (EDGE_NOISE_PX): its bounds
    snap_95: float = 0.0  # a snapped support: how far (95 %) the true one may be (uncertainty.py)
    widened: bool = False  # listed only because the outline is distorted (_distorted_size_fits)
    # Scored more than FIT_MARGIN above the best fit (another box fits better, or only on a stack):
    # not enough to call the pattern that box's, but the evidence does not rule it out either.
    unlikely: bool = False
    uncertainty: PoseUncertainty | None = None  # this fit's 95 % bounds (pinhole method)
    evidence: object | None = None  # what they were computed from

    def quality(self) -> dict[str, object]:
        return {
            "size_error": self.size_error,
            "support": self.support_kind,
            "support_z": self.support,
            "height_measured": self.z_measured,
            "height_sigma": self.height_sigma,
        }


@dataclass
class Detection:
    """A posed pattern: the fields describe its likeliest box (`dims_index`); `fits` lists every given
    box it may belong to, likeliest first (the assignment by dimensions reads them)."""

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
    fits: list[Fit] = field(default_factory=list)
    uncertainty: PoseUncertainty | None = None  # 95 % bounds (app.pose.uncertainty)
    evidence: object | None = None  # what the bounds were computed from, for benchmarks and logs
    # Short sides tilted past MAX_SKEW_DEG, not as a face seen at a slant (`_seen_at_a_slant`): blur
    # or a label at an end. Another pass's blob of the same pattern, whole, is posed instead.
    tilted_ends: bool = False
    # The blob's quadrilateral that the outline's edges were found along (4 x 2 raw image pixels),
    # where the method has one: what `_distinct` tells overlapping detections apart by.
    outline_px: np.ndarray | None = None


class Unposed(enum.Enum):
    """Which check kept a candidate blob from being posed: what the passes act on (`_merged`) and
    diagnostics count; the reason's text gives the particulars."""

    NO_OUTLINE = "no outline"  # no edge around the blob, or no rectangle through its edge points
    CALIBRATION = "calibration"  # the calibration cannot place the blob (CalibrationError)
    LONG_BLOB = "long blob"  # a rectangle inferred from three sides whose blob is longer than a pattern's
    CELLS = "cells"  # unreadable, or read by the level and refuted by the blurred model
    SHAPE = "shape"  # the outline's length-to-width off the standard's
    SLANT = "slant"  # opposite sides not parallel on the plane
    EDGES = "edges"  # edge points off a rectangle's sides, or a side with no paper inside it
    SIZE = "size"  # the size fits none of the boxes at a feasible height
    NOISE = "noise"  # the frame, or part of it, not searched


@dataclass(frozen=True)
class Refusal:
    """Why `_pose_pinhole` or `_pose_thesis` did not pose a candidate."""

    kind: Unposed
    reason: str


@dataclass
class Rejection:
    """A candidate blob that was not posed, and why (for logs and the debug overlay)."""

    centre: tuple[float, float]
    reason: str
    kind: Unposed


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
    return CellRead(
        tuple(bits),
        tuple(margins),
        tuple(lo if b != 0 else hi for lo, hi, b in zip(lows, highs, bits, strict=True)),
    )


_CELL_CENTRES = np.stack([CELL_OFFSETS, np.zeros(5)], 1)[:, None, :]
_NEIGHBOURS = np.array([(a, b) for a in SAMPLE_STEPS for b in SAMPLE_STEPS], float)[None, :, :]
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
) -> tuple[CellRead, tuple[float, float], np.ndarray]:
    """Read the cells of the pattern that is `rect` on the plane Z = z: each cell at its place in the
    standard, sampled at its centre and its 8 neighbours (9.8), a quarter of a cell away, or one pixel
    away when a cell is under 4 pixels wide, so that the samples stay clear of the blurred cell
    borders. Also returns where the pattern's centre is in the raw image, and the samples (5 x 9, a
    row per cell) for `app.pose.cell_model`."""
    spread = sample_spread(cell_px)
    model = rect.model_to_plane(PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS)
    raw = calibration.plane_to_raw(_cell_sample_points(spread), z, pre=model)
    window = window.covering(raw[:_CELL_SAMPLES])
    at = (raw[:_CELL_SAMPLES] - (window.x0, window.y0)).astype(np.float32).reshape(1, -1, 2)
    # A sample off the frame is unknown (NaN: its cell is neither all white nor all black), not black.
    vals = cv2.remap(
        window.image, at, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=math.nan
    )
    cx, cy = raw[_CELL_SAMPLES].tolist()
    samples = vals.reshape(5, -1)
    return classify_cells(samples, level, contrast), (cx, cy), samples


def _read_between_edges(
    window: Window, rect: Rectangle, calibration: Calibration, edges: EdgePoints, cell_px: float
) -> tuple[CellRead, tuple[float, float], np.ndarray]:
    """`read_cells` on the fit plane at the level half-way between the grey levels either side of
    the outline's edges, with their difference as the contrast."""
    level = (edges.black + edges.white) / 2
    return read_cells(window, rect, calibration, _FIT_PLANE_Z, level, edges.rise, cell_px)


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
    supports: Sequence[Sequence[tuple[float, int]]] | None = None,
) -> Detection | Refusal:
    quad, slack = initial_quad(cand)
    edges = edge_points(window, quad, slack)
    if edges is not None and cand.shrunk > 1:
        # A blob found at half size hugs its outline to a small pixel only: profiles placed from it
        # put the yaw's median error at 0.0051 degrees and the position's p95 at 0.0079 mm where the
        # full frame's blob gives 0.0038 and 0.0065 (one box at 1920x1080, 100 frames); placed again
        # from the lines through their own edge points, 0.0042 and 0.0069, and on bench_pose's 300
        # frames of seeds 100000.. the same as the full frame's (0.0042 / 0.0041, 0.0059 / 0.0060).
        refined = _quad_through(edges)
        if refined is not None:
            again = edge_points(window, refined, slack)
            if again is not None:
                edges, quad = again, refined
    if edges is None:
        return Refusal(Unposed.NO_OUTLINE, "no edge around the blob")
    e = edges.side_px
    roll = 1 if e[1] + e[3] > e[0] + e[2] else 0  # which sides are the long ones
    pattern_px = (e[roll] + e[roll + 2]) / 2
    try:
        plane = calibration.raw_to_plane(edges.points.reshape(-1, 2), _FIT_PLANE_Z).reshape(
            edges.points.shape
        )
    except CalibrationError as exc:
        return Refusal(Unposed.CALIBRATION, str(exc))
    rect = fit_rectangle(plane, edges.valid, roll, pattern_px)
    if rect is None and edges.blur_px > BLUR_BIAS_FROM_PX:
        # Heavy blur: the frame at the black end may show no edge at all (`app.pose.blurred`). On a
        # sharp image a side without edge points is a broken blob, which another pass may find whole.
        rect = fit_rectangle_one_short_side(plane, edges.valid, roll)
        if rect is not None:
            try:
                blob = _blob_aspect(calibration.raw_to_plane(quad, _FIT_PLANE_Z), roll)
            except CalibrationError as exc:
                return Refusal(Unposed.CALIBRATION, str(exc))
            if _off_the_standard(blob) > MAX_SIZE_ERROR:
                # The length inferred from the width hides the shape's error, which the blob still
                # shows: a blob longer than a whole pattern of its width is no pattern with a blurred
                # end (2,050 harsh shelves: a vertical face's pattern at a slant, 4.9 times its width,
                # read as side 6; the blobs of 821 right ones 3.59 times at most).
                why = f"blob {blob:.1f} times as long as wide (a longer shape than a pattern's)"
                return Refusal(Unposed.LONG_BLOB, why)
    if rect is None:
        return Refusal(Unposed.NO_OUTLINE, "outline not found to sub-pixel")
    cell_px = pattern_px / PATTERN_LONG_CELLS
    read, centre_px, samples = _read_between_edges(window, rect, calibration, edges, cell_px)
    oriented = read.oriented()
    side = side_from_bits(oriented[0]) if oriented else None
    by_level = side is not None  # every cell decided by the level, not by the model below
    if (oriented is None or side is None) and isinstance(rect, InferredRectangle):
        # Blur may have mixed a cell that the blurred model of the standard still reads; only where the
        # frame was blurred past its pattern's frame (the rectangle inferred from its long sides). On
        # harsh renders every such read that was right was one of these, and a mixed cell of an outline
        # found whole was as often a label's text or a face at a slant.
        modelled = read_mixed_cells(read, samples, edges, cell_px)
        if modelled is not None:
            read = modelled
            oriented = read.oriented()
            side = side_from_bits(oriented[0]) if oriented else None
    if oriented is None or side is None:
        return Refusal(Unposed.CELLS, f"cells unreadable {read.bits}")
    inferred = isinstance(rect, InferredRectangle)
    lighter = ink_lighter_than_surround(read, samples, edges)
    if lighter is not None:
        why = f"side {side}: a black cell {lighter:.0%} of the paper's rise above the surround (no ink)"
        return Refusal(Unposed.CELLS, why)
    bare = side_without_paper(edges) if edges.blur_px <= BLUR_BIAS_FROM_PX else None
    if bare is not None:
        why = f"side {side}: no paper inside edge {bare[0]} (it rises {bare[1]:.0%} of the frame's white)"
        return Refusal(Unposed.EDGES, why)
    if by_level and (edges.blur_px > BLURRED_FRAME_FROM_PX or inferred):
        refuted = refuted_by_the_model(read, samples, edges, cell_px, inferred)
        if refuted is not None:
            return Refusal(Unposed.CELLS, f"side {side} by the level, but {refuted}")
    elif by_level:
        apart = grey_marks(read, samples, edges)
        if apart is not None:
            why = f"side {side}: its cells {apart:.0%} of the paper's rise apart (a label's grey, not ink)"
            return Refusal(Unposed.CELLS, why)
    bits, reversed_, margins = oriented
    rect = _without_thin_frame_bias(rect, plane, edges, read, bits, reversed_, roll, pattern_px)
    off_shape = _off_the_standard(rect.length / rect.width)
    aspect_err = abs(off_shape)
    if by_level and not inferred and ENDS_AGREE_FROM < off_shape <= MAX_SIZE_ERROR:
        at_ends = _read_at_each_end(window, rect, calibration, edges, cell_px)
        if side not in at_ends or any(s not in (None, side) for s in at_ends):
            read_at = " and ".join("-" if s is None else str(s) for s in at_ends)
            why = f"side {side} on an outline {off_shape:.0%} long, {read_at} from its ends (not sure)"
            return Refusal(Unposed.CELLS, why)
    # Where a label against the frame may be told from the outline: a sharp image read by the level,
    # the outline found whole at full size.
    may_be_labelled = by_level and edges.blur_px <= BLUR_BIAS_FROM_PX and not inferred and cand.shrunk <= 1
    read_on = functools.partial(
        _read_beside_a_label, window, edges=edges, calibration=calibration, cell_px=cell_px, side=side
    )
    if aspect_err > MAX_SIZE_ERROR:
        # Too wide for its length, read by the level: a label against one long side may have widened
        # it. On a sharp image only: under blur a label a pixel away merges too, and the short sides
        # that place the inferred rectangle blur into it. Not for a blob found at half size: the full
        # frame's own pass, where a label a pixel away is apart, is the better way to its pattern
        # (`_again_at_full_size`).
        too_wide = off_shape < 0
        beside = (
            read_on(fit_rectangle_one_long_side(plane, edges.valid, rect, roll))
            if too_wide and may_be_labelled
            else None
        )
        if beside is None:
            why = f"side {side}: shape off by {aspect_err:.0%} (not a pattern on a level face)"
            return Refusal(Unposed.SHAPE, why)
        # The width is the standard's for the length (`app.pose.labelled`): the shape says no more.
        # Its centre in the image is that rectangle's, not the outline's round the label too.
        rect, (bits, reversed_, margins), centre_px = beside
        aspect_err = 0.0
    px_per_unit = pattern_px / rect.length
    skew_deg = rect.skew_deg  # the outline's, for `quality`
    # The camera's foot (None without a camera centre): where a vertical face's edges point, and the
    # centre of the heights' lever below.
    scaling = calibration.plane_scaling(_FIT_PLANE_Z, _FIT_PLANE_Z)
    tilted_ends = skew_deg > MAX_SKEW_DEG
    if tilted_ends and _seen_at_a_slant(rect, scaling):
        # Or a label against part of one long side, which bent it into a step (`app.pose.labelled`).
        stepped = (
            read_on(fit_rectangle_past_a_step(plane, edges.valid, rect, roll))
            if may_be_labelled and not isinstance(rect, WidthInferredRectangle)
            else None
        )
        if stepped is not None:
            rect, (bits, reversed_, margins), centre_px = stepped
            aspect_err = 0.0
            px_per_unit = pattern_px / rect.length
            tilted_ends = rect.skew_deg > MAX_SKEW_DEG
        if stepped is None or (tilted_ends and _seen_at_a_slant(rect, scaling)):
            why = f"side {side}: sides {skew_deg:.1f}° from parallel (a face seen at a slant)"
            return Refusal(Unposed.SLANT, why)
        skew_deg = rect.skew_deg
    if tilted_ends:
        # The fit's direction is the long sides' (the short ones span too little to steer it), and
        # so is the skew that the bounds, the measured height and the distorted fits weigh: with
        # the short sides' tilt weighed as well, harsh shelves' `ok` boxes fell from 832 to 766 of
        # 3,454 (bench_uncertainty seeds 300000-300999) instead of rising to 860, for a distortion
        # that does not move the pose.
        rect = replace(rect, skew_deg=rect.long_skew_deg)
    if rect.shear_deg > MAX_SHEAR_DEG:
        why = f"side {side}: corners {rect.shear_deg:.0f}° from square (a face seen at a slant)"
        return Refusal(Unposed.SLANT, why)
    rms_px = rect.rms * px_per_unit
    if rms_px > MAX_EDGE_RMS_SPREADS * max(edges.blur_px, MIN_EDGE_SPREAD_PX):
        why = f"side {side}: edges {rms_px:.1f} px off a rectangle's sides (not one outline on a level face)"
        return Refusal(Unposed.EDGES, why)
    kept = [int(v) for v in rect.kept.sum(axis=1).tolist()]
    quality: dict[str, object] = {
        "pattern_px": pattern_px,
        "pattern_area_px": cand.area,
        "cell_margins": list(margins),
        "threshold": threshold,
        "edge_rms_px": rms_px,
        "edge_points": kept,
        "aspect_error": aspect_err,
        "skew_deg": skew_deg,
        "tilted_ends": tilted_ends,
    }
    if isinstance(rect, WidthInferredRectangle):
        quality["width_inferred"] = True  # from the length: a label against one long side
    cam_z = _camera_height(calibration)
    pitch = None
    if cam_z is not None and supports is not None and edges.blur_px > BLUR_BIAS_FROM_PX:
        # The outline's size is biased by the blur (`_blur_bias_px`); the cells' pitch is not.
        pitch = cell_pitch(
            window, rect, calibration, _FIT_PLANE_Z, bits, reversed_, edges.blur_px, pattern_px
        )
        if pitch is not None and inferred and pitch.length > (1 + MAX_PITCH_OVER_INFERRED) * rect.length:
            why = (
                f"side {side}: its cells' pitch {pitch.length / rect.length - 1:+.0%} on a length inferred"
                " from the width (its cells are not where the read puts them)"
            )
            return Refusal(Unposed.CELLS, why)
    fits: list[Fit] | str
    if cam_z is None or supports is None:
        fits = _fits_on_surface(rect, edges, calibration, dims_list, side, roll, pattern_px)
    else:
        fits = _fits_by_size(
            rect,
            calibration,
            dims_list,
            side,
            cam_z,
            supports,
            px_per_unit,
            kept,
            aspect_err,
            quality,
            spread_px=edges.blur_px,
            pitch=pitch,
        )
    if isinstance(fits, str):
        return Refusal(Unposed.CALIBRATION, fits)
    if not fits:
        why = f"side {side}: size fits none of the boxes at a feasible height (not a box's up face)"
        return Refusal(Unposed.SIZE, why)
    out: list[Fit] = []
    off_size: list[float] = []
    cycles = grid_cycles(edges.points, rect.kept)
    for fit in fits:
        dims = dims_list[fit.dims_index]
        h = up_height(dims, side)
        try:
            at_h = _rectangle_at(fit.support + h, rect, edges, calibration, roll, pattern_px)
        except CalibrationError as exc:
            return Refusal(Unposed.CALIBRATION, str(exc))
        if at_h is None:
            continue
        ux, uy = at_h.u
        if reversed_:
            ux, uy = -ux, -uy
        phi = math.degrees(math.atan2(uy, ux)) % 360.0
        fit.phi_deg = phi
        fit.size_error = size_error(at_h.length, at_h.width, cell_size(dims, side))
        if fit.size_error > MAX_SNAPPED_SIZE_ERROR:
            off_size.append(fit.size_error)
            continue
        centre = at_h.centre
        to_face = at_h.length / max(rect.length, 1e-12)  # fit-plane units to the up face's
        if isinstance(rect, InferredRectangle):
            # The inferred length is the width's 5.5 / 1.5: under the blur that wiped out one end the
            # thin frame biases the width by up to a tenth (on harsh shelves), which put the centre
            # 3-7 mm off along the pattern. Half the fit's box's own pattern length from the seen
            # short side instead.
            length = PATTERN_LONG_CELLS * cell_size(dims, side)
            centre = _along(at_h, at_h.centre, rect.seen_end * (at_h.length - length) / 2)
        elif isinstance(rect, WidthInferredRectangle):
            # Likewise across: half the fit's box's own pattern width from the seen long side.
            width = PATTERN_SHORT_CELLS * cell_size(dims, side)
            centre = _across(at_h, at_h.centre, rect.seen_side * (at_h.width - width) / 2)
        fit.R = rotation_for(side, math.radians(phi))
        lever = 0.0
        if cam_z is not None and scaling is not None:
            # P's x, y per unit of height error: a plane scales about the camera's foot point.
            lever = math.dist(centre, scaling[:2]) / max(cam_z - (fit.support + h), 1e-9)
        # Each fit's own bounds: another box's fit puts the face at another height (another scale,
        # another height error), and the service may report it once continuity picks it.
        fit.evidence = pinhole_evidence(
            plane,
            at_h.kept,
            at_h.u,
            roll,
            e,
            to_face,
            edges.blur_px,
            pattern_px,
            at_h.length,
            size_error=fit.size_error,
            skew_rad=math.radians(rect.skew_deg),
            lever=lever,
            cells_sigma=pitch.centre_sigma * to_face if pitch is not None else 0.0,
            tilted_ends=tilted_ends,
            grid_cycles=cycles,
        )
        if pitch is not None:
            # Under blur the outline's centre is pulled toward the black end (its thin frame's bias,
            # corrected on average); the cells' steps are not (`app.pose.cell_pitch`). The centre
            # along the pattern is the two places weighted by their variances.
            cells_at = _along(at_h, at_h.centre, pitch.centre_shift * to_face)
            k = cells_weight(fit.evidence)
            centre = (centre[0] + k * (cells_at[0] - centre[0]), centre[1] + k * (cells_at[1] - centre[1]))
        fit.P = np.array([centre[0], centre[1], fit.support + h / 2.0])
        # A height snapped to a feasible support is taken as known; one reported as measured has its sigma.
        h_sigma = (fit.height_sigma or 0.0) if fit.support_kind == "measured" else 0.0
        fit.uncertainty = pinhole_uncertainty(fit.evidence, calibration, h_sigma, fit.snap_95)
        out.append(fit)
    if out and all(f.widened for f in out):
        # The widened fits make the pattern ambiguous between the boxes its size fitted and the
        # boxes a distorted outline may also be; those gone (at their own height the size past the
        # snapped limit, or no outline), they would name a box by the distortion alone: on a harsh
        # training shelf (bench_uncertainty seed 900295) a box's pattern 31 % off at its own place
        # was reported as another box on a 405 mm stack, 451 mm from it.
        return Refusal(
            Unposed.SIZE,
            f"side {side}: outline distorted ({aspect_err:.0%} off in shape) and its likeliest fits "
            "fail at their own height (not posed)",
        )
    if not out and off_size:
        why = f"side {side}: size off by {min(off_size):.0%} at every fitting height (not a box's up face)"
        return Refusal(Unposed.SIZE, why)
    if not out:
        return Refusal(Unposed.NO_OUTLINE, "outline not found to sub-pixel")
    best = out[0]
    assert best.P is not None and best.R is not None
    if cam_z is not None and supports is not None:
        # The pattern's centre in the image is where the pose puts it: the cells were read on the
        # outline as first fitted, before its thin frame's bias, the label beside it or the cells'
        # pitch moved it (on harsh shelves up to 3.8 px from the truth, 2.0 px at the 95th percentile).
        top = best.support + up_height(dims_list[best.dims_index], side)
        centre_px = tuple(calibration.plane_to_raw(np.array([best.P[:2]]), top)[0].tolist())
    theta, delta = split_direction(best.phi_deg)
    quality.update(best.quality())
    uncertainty, evidence = best.uncertainty, best.evidence
    return Detection(
        side,
        best.P,
        best.R,
        theta,
        delta,
        best.phi_deg,
        centre_px,
        dims_list[best.dims_index],
        best.dims_index,
        "pinhole",
        quality,
        out,
        uncertainty,
        evidence,
        tilted_ends,
        quad,
    )


def _read_beside_a_label(
    window: Window,
    labelled: WidthInferredRectangle | None,
    edges: EdgePoints,
    calibration: Calibration,
    cell_px: float,
    side: int,
) -> (
    tuple[WidthInferredRectangle, tuple[tuple[int, ...], bool, tuple[float, ...]], tuple[float, float]] | None
):
    """The rectangle of a pattern whose outline a label against one long side widened, or against
    part of it bent (`app.pose.labelled`), with its cells read on it and its centre in the raw image:
    None without that rectangle, or unless the cells read the same side, every cell decided by its
    level."""
    if labelled is None:
        return None
    read, centre_px, _ = _read_between_edges(window, labelled, calibration, edges, cell_px)
    oriented = read.oriented()
    if oriented is None or side_from_bits(oriented[0]) != side:
        return None
    return labelled, oriented, centre_px


def _read_at_each_end(
    window: Window, rect: Rectangle, calibration: Calibration, edges: EdgePoints, cell_px: float
) -> tuple[int | None, int | None]:
    """The side read on the rectangle of the standard's length for the outline's width, set against
    each of its short sides in turn (None where its cells are not all decided)."""
    length = rect.width * PATTERN_LONG_CELLS / PATTERN_SHORT_CELLS
    sides = []
    for end in (1.0, -1.0):
        centre = _along(rect, rect.centre, end * (rect.length - length) / 2)
        at_end = replace(rect, centre=centre, length=length)
        sides.append(_read_between_edges(window, at_end, calibration, edges, cell_px)[0].side())
    return sides[0], sides[1]


def _along(rect: Rectangle, point: tuple[float, float], shift: float) -> tuple[float, float]:
    """`point` moved `shift` along the rectangle's u."""
    return point[0] + shift * rect.u[0], point[1] + shift * rect.u[1]


def _across(rect: Rectangle, point: tuple[float, float], shift: float) -> tuple[float, float]:
    """`point` moved `shift` across the rectangle, along its normal (-u_y, u_x)."""
    return point[0] - shift * rect.u[1], point[1] + shift * rect.u[0]


def _seen_at_a_slant(rect: Rectangle, foot: tuple[float, float, float] | None) -> bool:
    """Whether a rectangle whose sides are not parallel on the plane is a face seen at a slant. A
    vertical face's pattern, back-projected onto a level plane, has its vertical edges on lines
    through the camera's foot; its horizontal ones stay parallel. So long sides that converge, or
    short sides that both point at the foot (within FOOT_TOLERANCE_DEG and 3 of their own errors),
    are a slant. Short sides skewed any other way are a level pattern's: a short side spans a cell
    and a half, and blur, glare or a label beside it tilts it (harsh shelves of seeds 1300000-1300999:
    of the 284 blobs rejected for their skew at patterns posed by no pass, 228 had long sides
    parallel to 7°).
    `foot` is the camera's foot on the fit plane as `Calibration.plane_scaling` gives it. Without a
    camera centre (fov models: None), or with the short sides unmeasured, any skew is a slant."""
    if rect.long_skew_deg > MAX_SKEW_DEG or not rect.short_lines or foot is None:
        return True
    fx, fy, _ = foot
    for mx, my, angle, sigma in rect.short_lines:
        vx, vy = fx - mx, fy - my
        off = abs(math.cos(angle) * vy - math.sin(angle) * vx) / max(math.hypot(vx, vy), 1e-12)
        if math.degrees(math.asin(min(off, 1.0))) > FOOT_TOLERANCE_DEG + 3.0 * math.degrees(sigma):
            return False
    return True


def _without_thin_frame_bias(
    rect: Rectangle,
    plane: np.ndarray,
    edges: EdgePoints,
    read: CellRead,
    bits: tuple[int, ...],
    reversed_: bool,
    roll: int,
    pattern_px: float,
) -> Rectangle:
    """The rectangle fitted again with the edge points that lie along a black cell moved back inward
    by the thin frame's bias (`thin_frame_bias`, for the blur the profiles show): a white frame
    thinner than about twice the blur puts its edge outward there, and only there (next to a white
    cell the white is wide), which would make the pattern look larger (a wrong height) and move its
    centre toward the black end."""
    cell_px = pattern_px / PATTERN_LONG_CELLS
    black_levels = [lv for lv, b in zip(read.levels, read.bits, strict=True) if b == 0] if read.levels else []
    ink = min(black_levels) if black_levels else edges.black - 0.5 * edges.rise
    bias_px = thin_frame_bias(edges.blur_px, cell_px / 4, edges.black, edges.white, ink)
    if bias_px < 0.02:
        return rect
    bias = bias_px * rect.length / pattern_px  # plane units
    ux, uy = rect.u
    nx, ny = -uy, ux
    rel = plane - np.array(rect.centre)
    # Whole arrays (4 sides x K points), not side by side: a handful of numpy calls per pattern.
    proj = rel @ np.array([[ux, nx], [uy, ny]])  # along u, across u
    t = proj[..., 0] / (rect.length / PATTERN_LONG_CELLS)  # cells along u
    r = -t if reversed_ else t  # cells along the read direction
    k = np.floor(r + 2.5)
    np.maximum(k, 0, out=k)
    np.minimum(k, 4, out=k)
    black = _BLACK_CELLS[bits][k.astype(np.intp)]
    long_side = _LONG_SIDES[roll]
    # A long side is biased along its black cells; the short side at the end of bit 4 (always black)
    # all along.
    shift = np.where(long_side, black, (r.sum(axis=1) > 0)[:, None]) * bias
    # Inward: toward the centre, across u on the long sides, along u on the short ones.
    sign = np.sign(proj)
    step = np.where(long_side, sign[..., 1], sign[..., 0]) * shift
    inward = np.array([(-nx, -ny), (-ux, -uy)] * 3)[roll : roll + 4, None, :]  # per side, 4 x 1 x 2
    moved = plane + step[..., None] * inward
    refit = fit_rectangle(moved, edges.valid, roll, pattern_px)
    return rect if refit is None else refit


# Per pattern's bits (bit 0 to 4), which of its cells are black.
_BLACK_CELLS = {bits: np.array(bits) == 0 for bits in itertools.product((0, 1), repeat=5)}
# Per roll (which sides are the long ones), 4 x 1: the long sides.
_LONG_SIDES = (
    np.array([[True], [False], [True], [False]]),
    np.array([[False], [True], [False], [True]]),
)


def _camera_height_or_inf(calibration: Calibration) -> float:
    z = _camera_height(calibration)
    return math.inf if z is None else z


def _camera_height(calibration: Calibration) -> float | None:
    """The camera centre's Z where the model has one (pinhole), else None."""
    if calibration.plane_scaling(_FIT_PLANE_Z, _FIT_PLANE_Z) is None:
        return None
    centre = getattr(calibration, "camera_centre", None)
    return None if centre is None else float(centre[2])


def _fits_on_surface(
    rect: Rectangle,
    edges: EdgePoints,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    side: int,
    roll: int,
    pattern_px: float,
) -> list[Fit] | str:
    """Models without a camera centre (fov): every box on the surface, the size checked there."""
    fits = []
    for i, dims in enumerate(dims_list):
        try:
            at_h = _rectangle_at(up_height(dims, side), rect, edges, calibration, roll, pattern_px)
        except CalibrationError as exc:
            return str(exc)
        if at_h is None:
            continue
        err = size_error(at_h.length, at_h.width, cell_size(dims, side))
        if err <= MAX_SIZE_ERROR:
            fits.append(Fit(i, 0.0, "surface", err, None, None))
    fits.sort(key=lambda f: f.size_error)
    return fits


def _outline_size(
    rect: Rectangle, kept: list[int], px_per_unit: float, aspect_err: float, spread_px: float, bias_px: float
) -> tuple[float, float, float]:
    """The pattern's length plus width on the outline's plane, its biases taken off, and that size's
    relative sigma from the outline alone: for the decisions (each side known no better than
    EDGE_BIAS_PX), and the measurement's own (EDGE_NOISE_PX, and on a sharp image the stretch's
    correction to within STRETCH_DOUBT of the aspect error)."""
    # Each side's offset is known to rms / sqrt(points); the length plus the width has four.
    rms_px = rect.rms * px_per_unit
    scatter = rms_px * rms_px / max(min(kept), 1)
    sum_px = (rect.length + rect.width) * px_per_unit
    # Each side's sigma for the decisions, then the measurement's own.
    sides = (
        math.sqrt(scatter + EDGE_BIAS_PX * EDGE_BIAS_PX),
        math.sqrt(scatter + EDGE_NOISE_PX * EDGE_NOISE_PX),
    )
    # Under heavy blur the thin frame's bias is only partly corrected, and what is left moves every
    # side alike: four offsets that add up, not average out (`_blur_bias_px`). Its mean
    # (`_blur_shift_px`) is taken off the size, so that a stack above the truth does not win by it.
    if isinstance(rect, InferredRectangle | WidthInferredRectangle):
        # One pair of sides measured, the other placed from it at the standard's 5.5 : 1.5: the size
        # rests on that pair alone. The short sides where a label took a long side (the width is
        # the length's 1.5 / 5.5), the long sides where blur hid a short one (the length is the
        # width's 5.5 / 1.5).
        inferred = isinstance(rect, InferredRectangle)
        pair_px = (rect.width if inferred else rect.length) * px_per_unit
        rel = [math.hypot(math.sqrt(2.0) * side, 2.0 * bias_px) / pair_px for side in sides]
        shrink = 1.0 - 2.0 * _blur_shift_px(spread_px, inferred=inferred) / pair_px
    elif bias_px > 0:
        rel = [math.hypot(2.0 * side, 4.0 * bias_px) / sum_px for side in sides]
        shrink = 1.0 - 4.0 * _blur_shift_px(spread_px) / sum_px
    else:
        doubts = (0.0, STRETCH_DOUBT * aspect_err)
        rel = [math.hypot(2.0 * side / sum_px, d) for side, d in zip(sides, doubts, strict=True)]
        shrink = 1.0 / (1.0 + STRETCH_PER_ASPECT * aspect_err)
    return (rect.length + rect.width) * shrink, rel[0], rel[1]


def _fits_by_size(
    rect: Rectangle,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    side: int,
    cam_z: float,
    supports: Sequence[Sequence[tuple[float, int]]],
    px_per_unit: float,
    kept: list[int],
    aspect_err: float,
    quality: dict[str, object],
    spread_px: float = 0.0,
    pitch: CellPitch | None = None,
) -> list[Fit]:
    """The up face's height from the pattern's size (its physical size follows from each box's
    dimensions, its size on the plane Z = 0 scales with the distance to the camera), snapped to the
    nearest feasible support within the measurement's uncertainty (SPEC §12)."""
    bias_px = _blur_bias_px(spread_px)
    if pitch is not None:
        # The cells' pitch under blur (`app.pose.cell_pitch`): no frame bias, and the length alone.
        size_on_plane = pitch.length * (PATTERN_LONG_CELLS + PATTERN_SHORT_CELLS) / PATTERN_LONG_CELLS
        rel_sigma = rel_noise = pitch.rel_sigma
    else:
        size_on_plane, rel_sigma, rel_noise = _outline_size(
            rect, kept, px_per_unit, aspect_err, spread_px, bias_px
        )
    fits: list[Fit] = []
    measured: list[Fit] = []
    # An unknown support (a pallet, a box not given) is believed up to the height of a pile of every
    # given box on its longest edge: any pattern's size is explained by *some* height, the wrong
    # box's pattern included.
    max_support = sum(d.length for d in dims_list)
    clean = aspect_err <= MEASURED_MAX_ASPECT_ERROR and rect.skew_deg <= MEASURED_MAX_SKEW_DEG
    for i, dims in enumerate(dims_list):
        c = cell_size(dims, side)
        h = up_height(dims, side)
        scale = (PATTERN_LONG_CELLS + PATTERN_SHORT_CELLS) * c / size_on_plane
        z_meas = cam_z * (1.0 - scale)
        z_sigma = max((cam_z - z_meas) * rel_sigma, 1e-9)
        h_sigma = max((cam_z - z_meas) * rel_noise, 1e-9)
        tol = SUPPORT_SIGMAS * z_sigma
        support_meas = z_meas - h
        near = _supports_within(supports[i], support_meas, z_sigma, tol)
        best = near[0] if near else None
        plausible = tol < support_meas <= max_support + tol and clean and z_meas < cam_z
        if best is not None and plausible and abs(support_meas - best[1]) > NOT_GIVEN_SIGMAS * h_sigma:
            # Within the decisions' margin, yet further than a clean outline's own noise explains:
            # what a box on an untagged tray shows when the tray is about as tall as some stack of
            # given boxes (bench_uncertainty's shelf-raised set, training seeds 900000..: 147 stack
            # snaps 8.7 mm off at the median, z_95 0). The height is measured instead. On the SPEC's
            # shelves (the same seeds) 19 boxes went from ambiguous to `ok` at their own pattern (the
            # other box's fit to it was such a snap) and one right stack snap of 226 was undone
            # (measured 1.1 mm off).
            best = None
        if bias_px > 0 and best is not None and len(near) > 1 and near[1][0] < best[0] + SUPPORT_MARGIN:
            # Two supports about as likely and the size blurred (its bias only roughly known):
            # snapping to either would be a guess; the height is reported as measured, with its
            # uncertainty. The surface first is no exception: its prior (no box under it) is what
            # made it first (on harsh training shelves, seeds 1900000-1900599, 8 of the 10 snaps to
            # the surface with a stack within a sigma of it were wrong, by 101-159 mm).
            fit = Fit(i, support_meas, "measured", 0.0, None, None)
            fit.score, fit.z_measured, fit.z_sigma, fit.height_sigma = best[0], z_meas, z_sigma, h_sigma
            fits.append(fit)
        elif best is not None:
            fit = Fit(i, best[1], "surface" if best[2] == 0 else "stack", 0.0, None, None)
            fit.score, fit.z_measured, fit.z_sigma, fit.height_sigma = best[0], z_meas, z_sigma, h_sigma
            fit.snap_95 = snapped_height_95(
                support_meas, z_sigma, best[1], supports[i], DEPTH_PENALTY, h_sigma
            )
            fits.append(fit)
        elif plausible:
            fit = Fit(i, support_meas, "measured", 0.0, None, None)
            fit.score, fit.z_measured, fit.z_sigma, fit.height_sigma = 1e6, z_meas, z_sigma, h_sigma
            measured.append(fit)
    fits.sort(key=lambda f: f.score)
    # Stack heights lie close together when many boxes are given, so a pattern may fit other boxes on
    # some stack by chance; yet a fit within the size's uncertainty is not ruled out by a better one
    # (the base of a stack, its top covered, fits the top box's pattern on the surface as well as the
    # top box does on it, less a box's DEPTH_PENALTY). Fits well above the best stay, marked: the
    # assignment weighs them against the frame's other patterns (`app.pose.assign`).
    for f in fits:
        f.unlikely = f.score > fits[0].score + FIT_MARGIN
    # The fits at a measured height come last. Where no feasible support explains the size for any
    # box, each box it fits so may own it alike (the first is the headline). Otherwise they are
    # unlikely, yet listed: a box on something not given (an untagged tray or pallet) fits its own
    # pattern only at a measured height, while another box may fit it on the surface or a stack by
    # chance, and the assignment must weigh both so as not to give that other box this pattern
    # (bench_uncertainty's shelf-raised set, seeds 200000-200749: 104 boxes `ok` at another box's
    # pattern when they were dropped; on 150 frames of each other shelf set, seeds 300000.., the same
    # poses and one `ok` fewer, of 122 on the harsh shelf).
    for f in measured:
        f.unlikely = bool(fits)
    fits = fits + measured
    if fits and not clean:
        # A box the distorted outline may be is listed widened, as likely as the best fit, in place of
        # its unlikely fit.
        likely = [f for f in fits if not f.unlikely]
        widened = _distorted_size_fits(likely, dims_list, side, cam_z, supports, rect, aspect_err, rel_sigma)
        wide = {f.dims_index for f in widened}
        fits = likely + widened + [f for f in fits if f.unlikely and f.dims_index not in wide]
    if not fits:
        quality["height_sigma"] = None
    return fits


_FEW_SUPPORTS = 8  # below this many, a loop over Python floats beats numpy's per-call cost


def _supports_within(
    supports: Sequence[tuple[float, int]], support_meas: float, z_sigma: float, tol: float
) -> list[tuple[float, float, int]]:
    """(score, Z, boxes under) of the feasible supports within `tol` of the measured one, likeliest
    first: the distance in sigmas plus DEPTH_PENALTY per box under it (fewer boxes: likelier). A
    stack of a few boxes has dozens of supports, picked out on their arrays; a handful (one box
    given: the surface alone) costs less in Python floats, with the same arithmetic."""
    if len(supports) <= _FEW_SUPPORTS:
        return sorted(
            (abs(support_meas - z) / z_sigma + DEPTH_PENALTY * depth, z, depth)
            for z, depth in supports
            if abs(support_meas - z) <= tol
        )
    gap = np.abs(support_meas - support_arrays(supports)[0])
    return sorted(
        (float(gap[j]) / z_sigma + DEPTH_PENALTY * supports[j][1], supports[j][0], supports[j][1])
        for j in np.flatnonzero(gap <= tol).tolist()
    )


def _distorted_size_fits(
    fits: list[Fit],
    dims_list: Sequence[Dims],
    side: int,
    cam_z: float,
    supports: Sequence[Sequence[tuple[float, int]]],
    rect: Rectangle,
    aspect_err: float,
    rel_sigma: float,
) -> list[Fit]:
    """The other boxes a distorted outline (aspect error or skew past the clean limits) may be the
    up face of, listed after its fits, so that the assignment calls it ambiguous rather than some
    box's. A label, tape or glare merged into a blurred frame stretches one side or tilts one, and the
    size (length plus width) is then off by up to 0.8 times the aspect error, and by 5-9 % (90th
    percentile) at 3-7° of skew (the harsh shelves): beyond the size's own sigma, so that the pattern
    fitted another box and not its own, and that box was reported at this pattern's place. Their
    sigma takes half of each (3 sigma: 1.5 times the aspect error, 13 % at 5°). The height stays the
    best fit's (snapped as before)."""
    wide = math.hypot(rel_sigma, 0.5 * aspect_err, 0.5 * math.tan(math.radians(rect.skew_deg)))
    have = {f.dims_index for f in fits}
    score = fits[0].score + FIT_MARGIN
    more: list[Fit] = []
    for i, dims in enumerate(dims_list):
        if i in have:
            continue
        c = cell_size(dims, side)
        scale = (PATTERN_LONG_CELLS + PATTERN_SHORT_CELLS) * c / (rect.length + rect.width)
        z_meas = cam_z * (1.0 - scale)
        z_sigma = max((cam_z - z_meas) * wide, 1e-9)
        support_meas = z_meas - up_height(dims, side)
        near = _supports_within(supports[i], support_meas, z_sigma, SUPPORT_SIGMAS * z_sigma)
        if near:
            _, z, depth = near[0]
            fit = Fit(i, z, "surface" if depth == 0 else "stack", 0.0, None, None)
            fit.score, fit.z_measured, fit.z_sigma, fit.height_sigma = score, z_meas, z_sigma, z_sigma
            fit.snap_95 = snapped_height_95(support_meas, z_sigma, z, supports[i], DEPTH_PENALTY)
            fit.widened = True
            more.append(fit)
    return more


def _blur_shift_px(spread_px: float, inferred: bool = False) -> float:
    """The outline's mean outward shift per side (pixels) under blur (BLUR_SHIFT_KNOTS): nil up to
    BLUR_BIAS_FROM_PX, where `_blur_bias_px` is nil too."""
    if spread_px <= BLUR_BIAS_FROM_PX:
        return 0.0
    if inferred:
        return INFERRED_BLUR_SHIFT_PX
    knots = BLUR_SHIFT_KNOTS
    if spread_px >= knots[-1][0]:
        return knots[-1][1]
    for (x0, y0), (x1, y1) in itertools.pairwise(knots):
        if spread_px < x1:
            return y0 + (y1 - y0) * max(0.0, spread_px - x0) / (x1 - x0)
    return knots[-1][1]


def _blur_bias_px(spread_px: float) -> float:
    """The standard uncertainty (pixels, alike on every side) of the outline's residual blur bias,
    for the fall spread `edge_points` measured: nil up to BLUR_BIAS_FROM_PX (the shelf sets' blur
    measures 0.6-0.8 px there, and their sizes are right to 0.1 px), then growing with the spread
    (on the harsh set, at 0.9-1.5 px, the sides sit 0.3 px outward on average, up to 1 px, the more
    the thinner the frame), to BLUR_BIAS_MAX_PX."""
    return min(BLUR_BIAS_MAX_PX, BLUR_BIAS_PER_PX * max(0.0, spread_px - BLUR_BIAS_FROM_PX))


# --- thesis method ----------------------------------------------------------------------------------


def _pose_thesis(
    window: Window,
    cand: Candidate,
    calibration: Calibration,
    dims_list: Sequence[Dims],
    threshold: float,
) -> Detection | Refusal:
    black, white = local_levels(window.grey, threshold)
    read = thesis_read(window.image, cand.shifted(-window.x0, -window.y0), threshold, white - black)
    oriented = read.oriented()
    side = read.side()
    if oriented is None or side is None:
        return Refusal(Unposed.CELLS, f"cells unreadable {read.bits}")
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
            return Refusal(Unposed.CALIBRATION, str(exc))
        err = size_error(
            float(np.linalg.norm(pl[2] - pl[1])), float(np.linalg.norm(pl[4] - pl[3])), cell_size(dims, side)
        )
        if best is None or err < best[1]:
            best = (i, float(err), pl)
    assert best is not None
    idx, size_err, pl = best
    if size_err > MAX_SNAPPED_SIZE_ERROR:
        return Refusal(Unposed.SIZE, f"side {side}: size off by {size_err:.0%} (not this box's up face)")
    dims = dims_list[idx]
    axis = pl[2] - pl[1]
    if reversed_:
        axis = -axis
    phi = math.degrees(math.atan2(axis[1], axis[0])) % 360.0
    theta, delta = split_direction(phi)
    h = up_height(dims, side)
    p, r = _combine(side, phi, pl[0], h)
    unc, evidence = thesis_uncertainty(pl, cand.long_px, calibration, h, contrast=white - black)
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
            "support": "surface",
            "support_z": 0.0,
        },
        [Fit(idx, 0.0, "surface", size_err, p, r, phi)],
        unc,
        evidence,
    )


# --- entry points -----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=256)
def _supports_cached(dims_list: tuple[Dims, ...], index: int) -> SupportList:
    # The same boxes are in the field frame after frame.
    return SupportList(feasible_supports(dims_list, index))


def analyse_frame(
    image: np.ndarray,
    calibration: Calibration,
    dims: Dims | Sequence[Dims],
    *,
    method: str = "pinhole",
    options: VisionOptions = VisionOptions(),
) -> FrameAnalysis:
    """Every pattern in the frame that is the up face of one of the given boxes, and why each other
    candidate blob was rejected. Raises CalibrationError when the image does not fit the calibration.

    `dims` lists the boxes in the field (repeats allowed: boxes of one SKU). With the pinhole method and
    a pinhole calibration, each pattern's height is measured from its size and snapped to a feasible
    support: the surface or the top of a stack of the other given boxes (`Detection.fits`,
    `quality.support`); each detection's `dims_index` is the first index of its likeliest box's
    dimensions. Cost is bounded by the image size on any content (`app.pose.isolate`)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (use one of {', '.join(METHODS)})")
    dims_list = [dims] if isinstance(dims, Dims) else list(dims)
    if not dims_list:
        raise ValueError("at least one box's dimensions are needed")
    calibration.check_image(image)
    grey = to_grey(image)
    if method == "pinhole" and options.threshold == "local":
        return _analyse_shelf(grey, calibration, dims_list, options)
    threshold = frame_threshold(grey, "otsu" if options.threshold == "local" else options.threshold)
    binary = binarize(grey, threshold)
    pose_fn: Callable[[Window, Candidate, Calibration, Sequence[Dims], float], Detection | Refusal]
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
            rejections.append(Rejection(cand.centre, result.reason, result.kind))
    return FrameAnalysis(detections, rejections, threshold, len(candidates))


def _analyse_shelf(
    grey: np.ndarray, calibration: Calibration, dims_list: list[Dims], options: VisionOptions
) -> FrameAnalysis:
    """The pinhole method on a real shelf. First the frame's own threshold (Otsu) and one pass of
    border following: on a dark surround, or whenever every given box is found that way, that is all
    (the thesis bench's cost). Otherwise the local-contrast isolation of `app.pose.isolate` looks
    again for the patterns the global threshold merged with their cardboard. On a large frame whose
    cells are all large, the passes look on the frame at half size (HALF_SIZE_MIN_CELL_PX)."""
    # Fit each distinct box once; a repeated box still counts in the others' stacks.
    unique = [i for i, d in enumerate(dims_list) if d not in dims_list[:i]]
    fit_dims = [dims_list[i] for i in unique]
    supports = [_supports_cached(tuple(dims_list), i) for i in unique]
    # The expected cell sizes cost a few back-projections when the calibration is new to their cache;
    # a frame narrower than HALF_SIZE_MIN_WIDTH whose boxes the global pass finds on a clean binary
    # never needs them (a partial, not a functools.cache: wrapping a function costs a one-box frame
    # more than the cache lookups it saves); a wider one asks at once, to choose the search's size.
    full_sizes: CellSizes = functools.partial(_cell_sizes, calibration, tuple(fit_dims), supports)
    k, search, sizes, search_options = _search_frame(grey, full_sizes, options)
    again = _again_at_full_size(grey, full_sizes, options) if k > 1 else None
    options = search_options
    threshold = otsu_threshold(search)
    # Both passes judge components on their statistics before tracing any (linear in the pixels on
    # any content): a frame-wide contour hierarchy costs seconds on a noise frame.
    binary = binarize(search, threshold)
    # Noise (high gain at night, a hostile upload) is blanked before any contour work, in this pass
    # and the local ones: what is left costs what a clean frame does.
    clean = few_edges(binary)
    keep = None if clean else noise_mask(binary)
    if keep is not None:
        binary = cv2.bitwise_and(binary, keep)
        blanked = 1.0 - cv2.countNonZero(keep) / keep.size
        rejections_noise = [
            Rejection((0.0, 0.0), f"noise: {blanked:.0%} of the frame not searched", Unposed.NOISE)
        ]
    else:
        rejections_noise = []
    counts: list[int] = []
    if clean or (keep is not None and few_edges(binary)):
        # A clean binary image (few edges) has few contours: one pass of border following is the
        # cheapest way to all of them, and its hierarchy stays small.
        candidates = find_candidates_fast(binary, options)
        counts.append(0)
    else:
        candidates = find_candidates_bounded(binary, sizes()[0], options, counts=counts)
    candidates = [c.enlarged(k) for c in candidates]
    detections, rejections = _pose_all(
        grey, candidates, calibration, fit_dims, unique, supports, threshold, again
    )
    rejections = rejections_noise + rejections
    traced = len(candidates)
    wanted = {i: dims_list.count(dims_list[i]) for i in unique}
    # Local windows for the typical cell on the surface, then, where boxes of very different sizes
    # are given, for the smallest (a small pattern's dark ring is too thin for a wide window). Last,
    # paper or ink against the cardboard, one solid blob per pattern (no holes to count; the pose
    # judges it, `app.pose.blurred`): for frames blurred past their patterns' frames, and for sharp
    # ones whose light cardboard the local window merged with a pattern's white. Once it ran only
    # where the patterns posed so far were blurred: on 2x clean shelves (seeds 52000-52299,
    # 60000-60999, square 61000-61999) 70 of 7,958 visible patterns were missed, most on light
    # cardboard; run whenever a box has no pattern yet, 25 are, for 13-17 % more time per clean shelf
    # frame (none on harsh shelves, where it ran already).
    for stage in ("local", "local, smallest cell", "blurred"):
        # A pattern counts for one box only, the one its likeliest fit is: a blurred or distorted
        # size fits several boxes, and a box that another box's pattern merely fits has not been
        # found; the passes go on looking for its own pattern.
        if _each_box_has_its_own(detections, unique, wanted):
            break
        cell_px, on_surface = sizes()
        scale = _typical_cell(on_surface)
        if stage == "local, smallest cell":
            if on_surface[0] >= 0.7 * scale:
                continue  # boxes of similar sizes: the first window suits them all
            scale = on_surface[0]
        if is_noise(binary, counts[-1]):
            rejections.append(
                Rejection((0.0, 0.0), f"noise: {counts[-1]} blobs, not searched further", Unposed.NOISE)
            )
            break
        if keep is not None and cv2.countNonZero(keep) == 0:
            break  # all noise: nothing left to look at
        run_pass = blurred_candidates if stage == "blurred" else _local_pass
        binary, local = run_pass(search, scale, cell_px, options, counts, keep)
        # A pattern already posed is not posed again from this pass's blob of it (but for one posed
        # with tilted ends, which a whole blob of it replaces: `_distinct`).
        whole = [d for d in detections if not d.tilted_ends]
        local = [
            c
            for c in (c.enlarged(k) for c in local)
            if all(math.dist(c.centre, d.image_px) > 0.25 * _pattern_px(d) for d in whole)
        ]
        more, why = _pose_all(grey, local, calibration, fit_dims, unique, supports, -1.0, again)
        detections += more
        rejections += why
        traced += len(local)
    return FrameAnalysis(_distinct(detections), rejections, threshold, traced)


CellSizes = Callable[[], tuple[tuple[float, float], tuple[float, float]]]


def _search_frame(
    grey: np.ndarray, sizes: CellSizes, options: VisionOptions
) -> tuple[int, np.ndarray, CellSizes, VisionOptions]:
    """Where the candidate passes look, as (times shrunk, image, its cell sizes, its options): the
    frame, or the frame at half size where it is large and every cell the given boxes can show spans
    HALF_SIZE_MIN_CELL_PX or more (a quarter of the pixels for each pass; the pose reads the frame)."""
    if grey.shape[1] < HALF_SIZE_MIN_WIDTH or sizes()[0][0] < HALF_SIZE_MIN_CELL_PX:
        return 1, grey, sizes, options

    def halved() -> tuple[tuple[float, float], tuple[float, float]]:
        (a, b), (c, d) = sizes()
        return (a / 2, b / 2), (c / 2, d / 2)

    small = replace(options, min_area_px=options.min_area_px / 4, min_short_px=options.min_short_px / 2)
    return 2, block_means(grey, 2), halved, small


def _off_the_standard(aspect: float) -> float:
    """How much longer (+) or shorter (-) for its width a shape of this length-to-width ratio is than
    the standard's 5.5c x 1.5c, relative to it: what MAX_SIZE_ERROR bounds."""
    return aspect / (PATTERN_LONG_CELLS / PATTERN_SHORT_CELLS) - 1


def _blob_aspect(quad: np.ndarray, roll: int) -> float:
    """The quadrilateral's long sides (roll and roll + 2) over its short ones, on its plane."""
    sides = np.hypot(*(np.roll(quad, -1, axis=0) - quad).T)
    long, short = sides[roll % 4] + sides[(roll + 2) % 4], sides[(roll + 1) % 4] + sides[(roll + 3) % 4]
    return float(long / max(short, 1e-12))


def _quad_through(edges: EdgePoints) -> np.ndarray | None:
    """The quadrilateral whose sides are the lines through each side's edge points (total least
    squares), or None where a side has too few of them."""
    lines = []
    for pts, ok in zip(edges.points, edges.valid, strict=True):
        good = pts[ok]
        if len(good) < 3:
            return None
        vx, vy, x0, y0 = cv2.fitLine(good.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        lines.append((float(vx), float(vy), float(x0), float(y0)))
    quad = np.empty((4, 2))
    for i in range(4):  # corner i joins side i - 1 and side i
        (ax, ay, ax0, ay0), (bx, by, bx0, by0) = lines[i - 1], lines[i]
        det = ax * by - ay * bx
        if abs(det) < 1e-6:
            return None
        t = ((bx0 - ax0) * by - (by0 - ay0) * bx) / det
        quad[i] = (ax0 + t * ax, ay0 + t * ay)
    return quad


def _each_box_has_its_own(detections: list[Detection], unique: list[int], wanted: dict[int, int]) -> bool:
    """Whether each given box (`wanted[i]` of box `i`'s dimensions) has a posed pattern of its own,
    each pattern counted for the box its likeliest fit is and no other (one that fits three boxes by
    its blurred size is one box's, not three)."""
    best = Counter(d.fits[0].dims_index for d in _distinct(detections) if d.fits and not d.tilted_ends)
    return all(best[i] >= wanted[i] for i in unique)


def _local_pass(
    grey: np.ndarray,
    scale: float,
    cell_px: tuple[float, float],
    options: VisionOptions,
    counts: list[int],
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, list[Candidate]]:
    binary = local_binary(grey, scale)
    if keep is not None:  # the noise tiles of the frame-wide pass stay blanked
        binary = cv2.bitwise_and(binary, keep)
    return binary, find_candidates_bounded(binary, cell_px, options, counts=counts)


def _cell_sizes(
    calibration: Calibration, fit_dims: tuple[Dims, ...], supports: Sequence[Sequence[tuple[float, int]]]
) -> tuple[tuple[float, float], tuple[float, float]]:
    """(cell px range over every feasible height, the range on the surface): the local window suits
    boxes on the surface, the usual case; higher faces show larger cells, which it still spans."""
    # By identity: the supports are `_supports_cached`'s lists, the same frame after frame, and with
    # dozens of boxes in the field thousands of heights each, whose tuples cost a frame 0.1 s to hash.
    key = (id(calibration), fit_dims, tuple(map(id, supports)))
    hit = _CELL_CACHE.get(key)
    if hit is not None and hit[0] is calibration and all(map(operator.is_, hit[1], supports)):
        return hit[2]
    top = _camera_height_or_inf(calibration)
    heights = sorted({z for sup in supports for z, _ in sup if z < top})
    sizes = (
        expected_cell_px(calibration, fit_dims, heights),
        expected_cell_px(calibration, fit_dims, (0.0,)),
    )
    if len(_CELL_CACHE) > 64:
        _CELL_CACHE.clear()
    _CELL_CACHE[key] = (calibration, tuple(supports), sizes)
    return sizes


_CellRanges = tuple[tuple[float, float], tuple[float, float]]
_CELL_CACHE: dict[tuple, tuple[Calibration, tuple[Sequence[tuple[float, int]], ...], _CellRanges]] = {}


def _pose_all(
    grey: np.ndarray,
    candidates: list[Candidate],
    calibration: Calibration,
    fit_dims: list[Dims],
    unique: list[int],
    supports: Sequence[Sequence[tuple[float, int]]],
    threshold: float,
    again: Callable[[Candidate], list[Candidate]] | None = None,
) -> tuple[list[Detection], list[Rejection]]:
    """Each candidate posed or rejected. `again`, where given, looks once more at full size inside
    the box of a blob found at reduced size and rejected or posed as merged (`_merged`)."""
    detections, rejections = [], []
    for cand in candidates:
        window = Window.around(grey, cand.bbox, margin=4)
        result = _pose_pinhole(window, cand, calibration, fit_dims, threshold, supports)
        if again is not None and cand.shrunk > 1 and _merged(result):
            more, _ = _pose_all(grey, again(cand), calibration, fit_dims, unique, supports, threshold)
            if more:
                detections += more
                continue
        if isinstance(result, Detection):
            for fit in result.fits:
                fit.dims_index = unique[fit.dims_index]
            result.dims_index = unique[result.dims_index]
            detections.append(result)
        else:
            rejections.append(Rejection(cand.centre, result.reason, result.kind))
    return detections, rejections


def _merged(result: Detection | Refusal) -> bool:
    """Whether a pose or a rejection is what a pattern merged with a label or tape beside it gets:
    its outline off the pattern's shape or its sides not parallel, or posed with tilted ends."""
    if isinstance(result, Detection):
        return result.tilted_ends
    return result.kind in (Unposed.SHAPE, Unposed.SLANT)


def _typical_cell(on_surface: tuple[float, float]) -> float:
    """The local pass's cell size from the range the given boxes' cells span on the surface."""
    return math.sqrt(on_surface[0] * on_surface[1])


def _again_at_full_size(
    grey: np.ndarray, sizes: CellSizes, options: VisionOptions
) -> Callable[[Candidate], list[Candidate]]:
    """The local pass at full size inside a blob's box and its margin (the local window's reach):
    at half size a label or tape a pixel from a pattern's frame merges with it."""

    def again(cand: Candidate) -> list[Candidate]:
        cell_px, on_surface = sizes()
        scale = _typical_cell(on_surface)
        x, y, w, h = cand.bbox
        m = math.ceil(WINDOW_CELLS * scale) + 4
        x0, y0 = max(0, x - m), max(0, y - m)
        _, found = _local_pass(grey[y0 : y + h + m, x0 : x + w + m], scale, cell_px, options, [])
        return [c.shifted(x0, y0) for c in found]

    return again


def _weakest_margin(det: Detection) -> float:
    margins = det.quality.get("cell_margins")
    return min(margins) if isinstance(margins, list) and margins else 0.0


def _pattern_px(det: Detection) -> float:
    value = det.quality.get("pattern_px")
    return float(value) if isinstance(value, int | float) else 0.0


def _distinct(detections: list[Detection]) -> list[Detection]:
    """One detection per pattern: two blobs posed within a cell of each other are one pattern (a
    frame split by a glint, say), and so are two whose outlines overlap, the centre of one inside the
    other's outline, for two patterns never do: each lies on its own box's up face, and a box on
    another hides the face below. Of those, the one whose ends are not tilted
    (`Detection.tilted_ends`), then the one read with the larger cell margins, stays."""
    out: list[Detection] = []
    for det in sorted(detections, key=lambda d: (not d.tilted_ends, _weakest_margin(d)), reverse=True):
        if not any(_one_pattern(det, o) for o in out):
            out.append(det)
    return out


def _one_pattern(a: Detection, b: Detection) -> bool:
    """`_distinct`'s rule: the centres within half a cell of `b`'s, or either inside the other's outline."""
    if math.dist(a.image_px, b.image_px) <= _pattern_px(b) / PATTERN_LONG_CELLS / 2:
        return True
    return _inside(a.image_px, b.outline_px) or _inside(b.image_px, a.outline_px)


def _inside(point: tuple[float, float], outline: np.ndarray | None) -> bool:
    if outline is None:
        return False
    contour = outline.astype(np.float32).reshape(-1, 1, 2)
    return cv2.pointPolygonTest(contour, (float(point[0]), float(point[1])), False) >= 0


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


def candidate_of(det: Detection) -> PoseCandidate:
    """Where a box would be if this pattern were its (an entry of an ambiguous pose's `candidates`)."""
    r = det.R
    return PoseCandidate(
        P=[float(x) for x in det.P],
        R=[[float(x) for x in row] for row in r],
        side=det.side,
        phi_deg=det.phi_deg,
        quaternion=list(quaternion(r)),
        image_px=[det.image_px[0], det.image_px[1]],
        support=det.quality.get("support"),  # type: ignore[arg-type]
    )


def unposed(
    status: str,
    *,
    epc: str | None,
    dims: Dims,
    units: str,
    detail: str | None,
    captured_at: datetime | None,
    frame: int | None,
    present: bool = True,
    method: str | None = None,
    candidates: list[PoseCandidate] | None = None,
    urn: str | None = None,
) -> Pose:
    """A box's Pose without a position: `ambiguous` (with candidates), `not_in_view` or `no_pattern`."""
    return Pose(
        epc=epc,
        status=status,  # type: ignore[arg-type]
        detail=detail,
        P=None,
        R=None,
        units=units,
        side=None,
        theta_deg=None,
        delta_deg=None,
        euler_xyz_deg=None,
        euler_zyz_deg=None,
        quaternion=None,
        image_px=None,
        dims=DimsModel(**dims.as_dict()),
        captured_at=captured_at,
        frame=frame,
        present=present,
        method=method,
        candidates=candidates,
        urn=urn,
    )

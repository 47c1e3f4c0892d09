"""95 % bounds of a pose, from the measurement that made it (SPEC §11 `uncertainty`).

The error sources, each a one-sigma figure per axis on the plane of the up face, added in quadrature:

- **the edge fit**: the sub-pixel edge points scatter about the fitted rectangle's sides; a side's
  offset is known to its scatter over the square root of its points. Neighbouring profiles see the
  same blurred pixels, so a side has only as many independent points as blur widths fit along it
  (`EdgeEvidence.effective_points`). The centre is the mean of two opposite sides, the direction a
  line through all four: this gives the centre's sigma along and across the pattern and the yaw's.
- **the edge bias**: the centre of a blurred fall sits a little outside a white frame thinner than
  about twice the blur (the frame next to the always-black cell of small patterns, README "one known
  bias"). It does not scatter, so no residual shows it; it grows with the blur relative to the
  frame's width and is counted in pixels on the plane.
- **the outline's shape** (issue 11's shelves): a label, tape or glare merged into a blurred frame
  bends or stretches a side in a way the residuals do not show, but the pattern's size error at its
  height and the skew of its opposite sides do; they widen the centre's and the yaw's sigmas.
- **the height**: a face whose height was measured, or snapped to a support that may be another,
  has its x, y moved too (a plane scales about the camera's foot point), by `EdgeEvidence.lever` per
  unit of height error; `xy_95` adds it.
- **the calibration**: the calibration's re-projection RMS and, where the file has them, the
  standard deviations of the principal point (pixels), turned into plane units by the pixel's size on
  the plane at the pattern. The synthetic camera's exact calibration contributes nothing.

The thesis method has no sub-pixel edges: its centre of area and second-moment axis are biased by
perspective and lens distortion, which is measured here by imaging its own rectangle back into the
image (the centre of area of that quadrilateral against the image of its centre).

The constants (`PINHOLE`, `THESIS`) were fitted on rendered frames of one seed range and are checked
on another (benchmarks/bench_uncertainty.py). All functions are pure.

The edge fit's scale (1.5) says that the profiles' points are not independent: neighbouring
profiles sample the same few pixels, and at 320x240 a short side is only a few pixels long. (Fitted
on the pose core before issue 11's thin-frame bias correction it was 3.6, with a large edge bias; the
corrected core leaves a small bias and a smaller scale.)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from app.models import PoseUncertainty
from app.pose.outline import MIN_SIDE_POINTS, _side_sums
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS

# Quantiles of a normal distribution: two-sided 95 % for one axis.
Z95 = 1.959964
# A snapped height's measurement this many of its own sigmas from the support it snapped to puts the
# box on something not given (`snapped_height_95`). On training shelves (bench_uncertainty, seeds
# 900000.., 300 frames a set) 1.2 %, 0 % and 0.2 % of the right snaps at 640x480, harsh and
# 1920x1080 lie beyond 3 sigmas, and 66 % of the wrong ones on untagged trays (shelf-raised).
NOT_GIVEN_SIGMAS = 3.0


@dataclass(frozen=True)
class CalibrationQuality:
    """What a calibration file says about its own error (pixels); zeros for an exact calibration."""

    rms_px: float = 0.0  # re-projection RMS of the calibration's corners
    principal_std_px: float = 0.0  # one sigma of the principal point, as sqrt(std_cx² + std_cy²)

    @property
    def sigma_px(self) -> float:
        """One sigma, per image axis, of where the calibration puts a point: the corners' residual RMS
        shared between the two axes, and the principal point's own uncertainty likewise."""
        return math.sqrt((self.rms_px**2 + self.principal_std_px**2) / 2.0)


def calibration_quality(calibration: object) -> CalibrationQuality:
    """The error figures a calibration carries (a pinhole file's `rms`, `intrinsics_rms` and
    `std_dev_intrinsics`); zeros when it carries none (the synthetic camera's exact one, an fov file).
    Of the two RMS figures the larger counts: both measure how far the model misses real corners."""
    rms = max(getattr(calibration, "rms", None) or 0.0, getattr(calibration, "intrinsics_rms", None) or 0.0)
    std = getattr(calibration, "std_dev_intrinsics", None) or []
    pp = math.hypot(float(std[2]), float(std[3])) if len(std) >= 4 else 0.0
    return CalibrationQuality(float(rms), pp)


@dataclass(frozen=True)
class EdgeEvidence:
    """The pinhole method's rectangle fit, summarised for the bound (plane units of the up face)."""

    resid_sigma: tuple[float, float, float, float]  # per side: RMS distance of its points to its line
    points: tuple[int, int, int, int]  # per side: points kept
    span_var: tuple[float, float, float, float]  # per side: variance of its points' positions along it
    side_px: tuple[float, float, float, float]  # per side: length in image pixels
    roll: int  # sides roll and roll + 2 are the long ones
    length: float  # the rectangle's long side
    unit_px: float  # plane units per image pixel at the pattern
    spread_px: float  # blur across the edge (one sigma, pixels)
    pattern_px: float  # the pattern's long side in pixels
    # per side: the slope of its own line through its points against the shared direction (radians);
    # the four are independent readings of the yaw, so their disagreement shows what the residuals'
    # RMS misses (a bent or shifted stretch of a side, a speck the trim kept)
    slopes: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    # the outline against the standard (issue 11's shelves): its size's relative error at the height
    # it was put at, and the skew of its opposite sides (radians). Near 0 on a clean outline; a label,
    # tape or glare in a blurred frame bends a side, which the residuals do not show but these do.
    size_error: float = 0.0
    skew_rad: float = 0.0
    # how far P's x, y moves per unit of error of the up face's height: its distance from the camera's
    # foot point over the camera's height above the face (a plane scales about that point)
    lever: float = 0.0
    # under heavy blur, the sigma of the centre along the pattern as the cells' steps place it
    # (`app.pose.cell_pitch`), plane units of the up face; 0 where only the outline placed it
    cells_sigma: float = 0.0
    # short sides tilted by a blurred end or a label (`estimate.Detection.tilted_ends`)
    tilted_ends: bool = False
    # per side: the pixels its edge points cross across the pixel grid (`outline.grid_cycles`); empty
    # where not measured (no term)
    grid_cycles: tuple[float, ...] = ()

    def effective_points(self, profiles_per_side: int, span: float) -> np.ndarray:
        """Independent points per side: one per correlation length (a blur width or a pixel, whichever
        is longer) along the profiled part of the side, never more than the points there are."""
        corr = PINHOLE.corr_blurs * max(self.spread_px, PINHOLE.min_spread_px)
        step = np.array(self.side_px) * span / max(profiles_per_side - 1, 1)
        return np.maximum(np.array(self.points) * np.minimum(1.0, step / corr), 2.0)


@dataclass(frozen=True)
class PinholeConstants:
    """The model's constants. The defaults are fitted on the pose core with issue 11's thin-frame bias
    correction (Nelder-Mead in log space, minimising per set and per bound (xy, yaw) the squared gap
    between a smoothed coverage and 0.95, weighted 1.6 where the coverage is short of 0.95, plus
    0.002 x log(sharpness)², from several starts) to
    bench_uncertainty's training records of seeds 900000..900299 (320x240, 640x480, 1920x1080, harsh,
    square) and 900000..900149 (the five shelf sets; shelf-harsh also 900300..901199), on the pose
    core of 2026-12-22 whose blurred patterns are centred along their length by their cells too
    (`cells_weight`), refitted on 2026-12-25 with the terms of a side square to the pixel grid
    (`grid_xy`); its README figures are from the held-out seeds 200000 and on."""

    corr_blurs: float = 0.005116  # a correlation length along a side, in blur sigmas (fit: ~none)
    min_spread_px: float = 0.5
    stat_scale: float = 1.327  # the edge-fit sigma's scale: neighbouring profiles share pixels
    bias_px: float = 0.05746  # the edge bias, pixels, at a blur as wide as the frame
    bias_power: float = 0.7582  # how fast it grows with blur / frame width
    floor_px: float = 0.003558  # what the edges do not show at all, pixels
    angle_scale: float = 0.5827
    angle_bias: float = 0.0  # the edge bias's effect on the yaw, per (bias / pattern length) (fit: none)
    angle_floor_px: float = 0.01618  # what the edges do not show of the yaw: pixels at the pattern's ends
    size_xy: float = 0.00171  # the centre's sigma along the pattern per size error, in pattern lengths
    size_across: float = 0.03588  # and across it
    # Both, where the cells placed the centre (heavy blur): there the size's error is mostly the thin
    # frame's blur bias, alike on every side, which moves the centre little.
    size_cells: float = 0.8487
    skew_angle: float = 0.06506  # the yaw's sigma per radian of skew
    size_angle: float = 0.105  # the yaw's sigma (radians) per size error: a stretched side tilts its line
    # The yaw's sigma is this much wider where the blur hid one short side and the rectangle was
    # inferred from three (`app.pose.blurred.fit_rectangle_one_short_side`): the long sides' ends
    # at the hidden one bend into the blur, which their residuals underrate. Fitted alone, after
    # the rest (fit_uncertainty.py's `fit_apart`), on the 397 inferred rectangles of the training
    # shelf-harsh records, seeds 900000..901199: their yaw coverage 87.7 % -> 95.0 %; again with the
    # grid terms (2026-12-25), on the 352 of those records: 94.9 %.
    one_end_angle: float = 1.8
    # And the centre's sigmas (along and across) this much, likewise fitted apart, on the 741 such
    # rectangles of the training shelf records (seeds 900000.., 600 frames a shelf set, and 910000..,
    # 1,500 harsh): their xy coverage 91.0 % -> 95 % (held out, seeds 200000..: 89.5 % before).
    one_end_xy: float = 1.254
    # The same where the short sides were tilted past MAX_SKEW_DEG by a blurred end or a label
    # (`EdgeEvidence.tilted_ends`): what tilted them bends the long sides' ends too. Fitted alone
    # (fit_uncertainty.py's `fit_apart`) on the 222 such rectangles of the training shelf-harsh
    # records, seeds 900000..901199: their yaw coverage 89.2 % -> 94.6 %; again with the grid terms
    # (2026-12-25), on the 214 of those records: 94.9 %.
    tilted_end_angle: float = 1.338
    # Where a label against one long side widened the outline and the width was inferred from the
    # length (`app.pose.labelled`), the centre's sigmas (along and across) and the yaw's are this much
    # wider: the short sides that place the pattern run into the label's end, which their residuals
    # underrate. Fitted alone (fit_uncertainty.py's `fit_apart`) on the 37 such rectangles of the
    # training shelf records (bench_uncertainty --seed 900000, 600 frames a shelf set): their xy
    # coverage 89 % -> 95 %, yaw 73 % -> 95 %.
    one_long_xy: float = 2.26
    one_long_angle: float = 2.312
    cells_along: float = 0.861  # the cells' centre's sigma (`EdgeEvidence.cells_sigma`), its scale
    # A side square to the pixel grid: its profiles share one sub-pixel phase (and JPEG's block grid),
    # so their errors do not average out along it: the centre of fall's phase-dependent error is one
    # offset for the whole side, and a tilt where the phase drifts a little along it. Its points'
    # errors are correlated, grid_xy · w, which widens the side offset's variance 1 + (n - 1) times
    # that (n its independent points); the yaw's sigma is 1 + grid_angle · w times wider (w the long
    # sides' mean); w = exp(-(cycles / grid_cycles)²) of a side (`EdgeEvidence.grid_cycles`: the
    # pixels its points cross across the grid; a Gaussian, which gave the shelves tighter bounds at
    # the same coverage than 1 / (1 + (cycles / grid_cycles)²) did in training). Fitted with the rest
    # (2026-12-25) to the training records with bench_uncertainty's `square` and `shelf-square` sets
    # (boxes square to the camera within 3°; random angles put few boxes there, and those sets' xy
    # coverage was 80.7 % and 85.4 % without these terms).
    grid_xy: float = 0.886
    grid_angle: float = 2.818
    grid_cycles: float = 0.5884


@dataclass(frozen=True)
class ThesisConstants:
    """Fitted like `PinholeConstants`, on the one-box sets' training seeds 900000..901799 (1,800
    frames per set, 90 cameras: with 15 the thesis yaw's coverage at 1920x1080 was 95 % in training
    and 90 % held-out), by `fit_uncertainty.py --methods thesis` (2026-12-22, with the centre's
    offset model and the blob's contrast)."""

    # The centre's error is mostly the perspective bias itself, measured per pose (`perspective_bias`):
    # an offset of known size (its direction is not known: the rectangle is the method's estimate), to
    # within a share of it, plus the blob's pixel staircase about it (`thesis_sigmas`).
    perspective_scale: float = 0.9622  # the offset, per unit of measured bias
    perspective_rel: float = 0.04178  # the offset's own sigma, per unit of measured bias
    pixel_scale: float = 0.06596  # the staircase's sigma per axis, pixels, at a 100-pixel pattern
    pixel_power: float = 0.3898  # how it falls with the pattern's size in pixels
    contrast_power: float = 0.6477  # and with the blob's contrast (grey levels, against CONTRAST_REF)
    angle_scale: float = 0.1929  # the yaw's sigma per unit of measured bias, at the pattern's ends
    angle_pixel: float = 0.0367  # pixels at the pattern's ends, at a 100-pixel pattern
    angle_power: float = 0.8841
    angle_floor: float = 0.0009359  # radians: what the method's yaw misses whatever the pixels
    # A blob square to the pixel grid (`ThesisEvidence.grid_cycles`): its staircase's sigma 1 + grid_xy
    # · w times wider, its ends' 1 + grid_angle · w, w = exp(-(cycles / grid_cycles)²). Fitted
    # alone like `PinholeConstants.grid_xy` (fit_uncertainty.py --grid-only --methods thesis), on the
    # one-box training sets with `square`, whose xy coverage was 79.9 % without them: 2026-12-25.
    grid_xy: float = 2.778
    grid_angle: float = 4.129
    grid_cycles: float = 2.538


PINHOLE = PinholeConstants()
# The outline's own sigma along the pattern, as fitted when the outline alone placed the centre (the
# constants of 2026-12-21, training seeds 900000..): what `cells_weight` weighs the cells' centre
# against, at the pitch's own sigma. Kept apart from PINHOLE, which is fitted to poses placed with
# these weights: a weight that moved with that fit would move the very poses it is fitted to.
OUTLINE_ALONG = PinholeConstants(
    stat_scale=1.054,
    bias_px=0.05076,
    bias_power=0.812,
    floor_px=0.004496,
    size_xy=0.1175,
    cells_along=1.0,
    one_end_xy=1.0,  # the widenings and terms fitted since (to the bounds, not the poses) left out
    one_long_xy=1.0,
    grid_xy=0.0,
)
THESIS = ThesisConstants()

# The 95 % radius of a 2-D normal with sigmas (1, q), q = 0..1 in steps of 0.1: between 1.96 (one axis
# dominates) and 2.448 (a circle). Computed once by numerical integration of the Hoyt distribution.
_R95 = np.array([1.9600, 1.9625, 1.9704, 1.9842, 2.0051, 2.0359, 2.0813, 2.1460, 2.2303, 2.3318, 2.4477])


def radius_95(sigma_a: float, sigma_b: float) -> float:
    """The radius within which a 2-D normal with independent per-axis sigmas falls 95 % of the time."""
    hi, lo = max(sigma_a, sigma_b), min(sigma_a, sigma_b)
    if hi <= 0:
        return 0.0
    x = (lo / hi) * (len(_R95) - 1)
    i = min(int(x), len(_R95) - 2)
    return hi * float(_R95[i] + (x - i) * (_R95[i + 1] - _R95[i]))


def _offset_table(top: float = 12.0, step: float = 0.125) -> tuple[np.ndarray, np.ndarray]:
    """The 95 % radius of a 2-D normal with unit sigma per axis about a point at distance k from the
    origin (the Rice distribution's quantile), for k = 0, step, ..., top: by numerical integration of
    its density x·exp(-(x² + k²) / 2)·I0(x·k), once at import (a few ms)."""
    ks = np.arange(0.0, top + step / 2, step)
    radii = []
    for k in ks:
        x = np.linspace(0.0, k + 9.0, 4000)
        density = x * np.exp(-((x - k) ** 2) / 2) * np.i0(x * k) * np.exp(-x * k)  # I0 scaled: no overflow
        cdf = np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2 * np.diff(x))])
        radii.append(float(np.interp(0.95, cdf / cdf[-1], x)))
    return ks, np.array(radii)


_OFFSET_K, _OFFSET_R95 = _offset_table()


def offset_radius_95(offset: float, sigma: float) -> float:
    """The radius within which a 2-D normal with `sigma` per axis about a point `offset` from the
    truth (in an unknown direction) falls 95 % of the time: 2.448 sigma at no offset, offset + 1.645
    sigma far out (where the table ends, it goes on along that line)."""
    if sigma <= 0:
        return max(offset, 0.0)
    k = offset / sigma
    if k >= _OFFSET_K[-1]:
        return sigma * (k + float(_OFFSET_R95[-1] - _OFFSET_K[-1]))
    return sigma * float(np.interp(k, _OFFSET_K, _OFFSET_R95))


def pinhole_evidence(
    points: np.ndarray,
    kept: np.ndarray,
    u: tuple[float, float],
    roll: int,
    side_px: list[float],
    scale: float,
    spread_px: float | None,
    pattern_px: float,
    length: float,
    *,
    size_error: float = 0.0,
    skew_rad: float = 0.0,
    lever: float = 0.0,
    cells_sigma: float = 0.0,
    tilted_ends: bool = False,
    grid_cycles: tuple[float, ...] = (),
) -> EdgeEvidence:
    """The fit's residuals per side from the edge points on the fit plane (4 x K x 2), the points it
    kept (4 x K), its direction u and which sides are long; `scale` takes fit-plane units to the up
    face's plane, `length` is the rectangle's long side there; the outline's shape and the height's
    lever and the cells' centre's sigma as `EdgeEvidence` has them."""
    ux, uy = u
    across, along = (-uy, ux), (ux, uy)
    # Per side, from its weighted sums (a line fit's four numpy calls): the scatter of its points
    # about their mean, across its line (the residuals) and along it (the span). Long sides' residuals
    # are across u, short sides' along it; a side's points run the other way.
    n_raw, first, second = _side_sums(points, kept.astype(np.float64))
    resid_l, span_l, slope_l = [], [], []
    for i in range(4):
        nx, ny = across if (i - roll) % 2 == 0 else along
        rx, ry = along if (i - roll) % 2 == 0 else across
        n = max(n_raw[i], 1.0)
        mx, my = first[i][0] / n, first[i][1] / n
        cxx = second[i][0][0] - n_raw[i] * mx * mx
        cyy = second[i][1][1] - n_raw[i] * my * my
        cxy = second[i][0][1] - n_raw[i] * mx * my
        resid_l.append(max(nx * nx * cxx + ny * ny * cyy + 2 * nx * ny * cxy, 0.0) / max(n - 1, 1.0))
        span_l.append(max(rx * rx * cxx + ry * ry * cyy + 2 * rx * ry * cxy, 0.0) / n)
        cross = nx * rx * cxx + ny * ry * cyy + (nx * ry + ny * rx) * cxy  # across x along
        slope_l.append(cross / max(span_l[-1] * n, 1e-30))  # the side's own tilt against its line
    s = float(scale)
    return EdgeEvidence(
        tuple(math.sqrt(v) * s for v in resid_l),  # type: ignore[arg-type]
        tuple(int(v) for v in n_raw),  # type: ignore[arg-type]
        tuple(v * s * s for v in span_l),  # type: ignore[arg-type]
        tuple(float(v) for v in side_px),  # type: ignore[arg-type]
        roll,
        float(length),
        float(length) / max(pattern_px, 1e-9),
        float(spread_px) if spread_px is not None else PINHOLE.min_spread_px,
        float(pattern_px),
        tuple(float(v) for v in slope_l),  # type: ignore[arg-type]
        size_error,
        skew_rad,
        lever,
        cells_sigma,
        tilted_ends,
        tuple(float(v) for v in grid_cycles),
    )


def grid_coherence(cycles: float, scale: float) -> float:
    """w = exp(-(cycles / scale)²): how far a side (or blob) whose points cross `cycles` pixels of the
    grid keeps one sub-pixel phase along it, 1 square to the grid, 0 across many
    (`PinholeConstants.grid_xy`)."""
    return math.exp(-((cycles / scale) ** 2))


def pinhole_sigmas(
    ev: EdgeEvidence, profiles_per_side: int = 24, span: float = 0.7, c: PinholeConstants = PINHOLE
) -> tuple[float, float, float]:
    """(sigma along the pattern, sigma across it, in plane units; sigma of the yaw, radians) of the
    vision alone."""
    # Four sides: Python floats, the same arithmetic as `effective_points` on arrays, for a fraction
    # of the numpy calls' cost.
    corr = c.corr_blurs * max(ev.spread_px, c.min_spread_px)
    steps = max(profiles_per_side - 1, 1)
    n_eff = [
        max(p * min(1.0, px * span / steps / corr), 2.0) for p, px in zip(ev.points, ev.side_px, strict=True)
    ]
    scaled = [(c.stat_scale * v) * (c.stat_scale * v) for v in ev.resid_sigma]
    var_off = [v / n for v, n in zip(scaled, n_eff, strict=True)]  # each side's offset
    r = ev.roll
    grid = [grid_coherence(v, c.grid_cycles) for v in ev.grid_cycles]
    if grid:
        # a side square to the pixel grid: its points' errors are correlated, they do not average out
        var_off = [
            v * (1.0 + c.grid_xy * w * (n - 1.0)) for v, w, n in zip(var_off, grid, n_eff, strict=True)
        ]
    short = (ev.points[(r + 1) % 4], ev.points[(r + 3) % 4])
    one_end = min(short) < MIN_SIDE_POINTS
    if one_end:
        # Inferred from three sides: the centre is the seen short side's offset plus half the box's
        # pattern length (`estimate._pose_pinhole`), so that side's offset error is the centre's.
        var_along = var_off[(r + 1) % 4] if short[0] >= MIN_SIDE_POINTS else var_off[(r + 3) % 4]
    else:
        var_along = (var_off[(r + 1) % 4] + var_off[(r + 3) % 4]) / 4.0
    long_points = (ev.points[r % 4], ev.points[(r + 2) % 4])
    one_long = min(long_points) < MIN_SIDE_POINTS
    if one_long:
        # One long side seen, the width the standard's for the length (a label against the other,
        # `app.pose.labelled`): the centre is that side's offset plus half the width, whose error is
        # the length's (the short sides' offsets) times 1.5 / 5.5.
        seen = r % 4 if long_points[0] >= MIN_SIDE_POINTS else (r + 2) % 4
        half = 0.5 * PATTERN_SHORT_CELLS / PATTERN_LONG_CELLS
        var_across = var_off[seen] + half * half * (var_off[(r + 1) % 4] + var_off[(r + 3) % 4])
    else:
        var_across = (var_off[r % 4] + var_off[(r + 2) % 4]) / 4.0
    info = sum(n * sv / max(v, 1e-30) for n, sv, v in zip(n_eff, ev.span_var, scaled, strict=True))
    var_angle = 1.0 / max(info, 1e-30)
    frame_px = ev.pattern_px / 22.0  # the white frame is c/4 of a 5.5c pattern
    # The thin frame is at the always-black end only (bit 4): the bias moves the centre along the
    # pattern, not across it. What the edges cannot show at all (the floor) goes both ways.
    bias = c.bias_px * (ev.spread_px / max(frame_px, 1e-6)) ** c.bias_power * ev.unit_px
    floor = c.floor_px * ev.unit_px
    # a side bent or stretched (issue 11's shelves)
    blurred = c.size_cells if ev.cells_sigma > 0 else 1.0
    shape, shape_across = (k * blurred * ev.size_error * ev.length for k in (c.size_xy, c.size_across))
    var_along += bias**2 + floor**2 + shape**2
    var_across += floor**2 + shape_across**2
    if ev.cells_sigma > 0:
        # Two independent places along the pattern, the outline's and the cells' (`cells_weight`).
        var_cells = (c.cells_along * ev.cells_sigma) ** 2
        var_along = var_along * var_cells / (var_along + var_cells)
    length = max(ev.length, 1e-9)
    var_angle = (
        c.angle_scale**2 * var_angle
        + (c.angle_bias * math.hypot(bias, floor) / length) ** 2
        + (c.angle_floor_px * ev.unit_px / length) ** 2
        + (c.skew_angle * ev.skew_rad) ** 2
        + (c.size_angle * ev.size_error) ** 2
    )
    if grid:
        var_angle *= (1.0 + c.grid_angle * (grid[r % 4] + grid[(r + 2) % 4]) / 2) ** 2
    if one_end:
        var_angle *= c.one_end_angle * c.one_end_angle
        var_along *= c.one_end_xy * c.one_end_xy
        var_across *= c.one_end_xy * c.one_end_xy
    if ev.tilted_ends:
        var_angle *= c.tilted_end_angle * c.tilted_end_angle
    if one_long:
        var_along *= c.one_long_xy * c.one_long_xy
        var_across *= c.one_long_xy * c.one_long_xy
        var_angle *= c.one_long_angle * c.one_long_angle
    return math.sqrt(var_along), math.sqrt(var_across), math.sqrt(var_angle)


def cells_weight(ev: EdgeEvidence, c: PinholeConstants = OUTLINE_ALONG) -> float:
    """The weight of the cells' centre along the pattern against the outline's, by their variances:
    the outline's from its edges (`pinhole_sigmas` without the cells), the cells' from their steps'
    fit. 0 without the cells' centre."""
    if ev.cells_sigma <= 0:
        return 0.0
    var_outline = pinhole_sigmas(replace(ev, cells_sigma=0.0), c=c)[0] ** 2
    var_cells = (c.cells_along * ev.cells_sigma) ** 2
    return var_outline / (var_outline + var_cells)


# The grey-level contrast (white - black around the blob) and the blob's length in pixels that the
# thesis constants are relative to.
CONTRAST_REF = 100.0
PATTERN_REF_PX = 100.0


def thesis_sigmas(ev: ThesisEvidence, c: ThesisConstants = THESIS) -> tuple[float, float, float]:
    """The thesis method's (centre offset, sigma per axis about it, plane units; yaw sigma, radians).
    The offset is its perspective bias (measured per pose, `perspective_bias`); the sigmas are its
    blob's pixel staircase, finer on a larger and a more contrasted blob, and for the centre the
    bias's own error; the yaw's from the same at the pattern's ends."""
    size = PATTERN_REF_PX / max(ev.pattern_px, 1e-9)
    contrast = (CONTRAST_REF / ev.contrast) ** c.contrast_power if ev.contrast > 0 else 1.0
    staircase = c.pixel_scale * size**c.pixel_power * contrast * ev.unit_px
    half = max(ev.length / 2, 1e-9)
    ends = c.angle_pixel * size**c.angle_power * contrast * ev.unit_px
    if ev.grid_cycles is not None:
        # a blob square to the pixel grid: its staircase's steps line up and do not average out
        w = grid_coherence(ev.grid_cycles, c.grid_cycles)
        staircase *= 1.0 + c.grid_xy * w
        ends *= 1.0 + c.grid_angle * w
    sigma = math.hypot(staircase, c.perspective_rel * ev.perspective_bias)
    angle = math.hypot(math.hypot(ends, c.angle_scale * ev.perspective_bias) / half, c.angle_floor)
    return c.perspective_scale * ev.perspective_bias, sigma, angle


def bounds(
    sigma_along: float,
    sigma_across: float,
    sigma_angle_rad: float,
    *,
    unit_px: float,
    pattern_px: float,
    calibration: CalibrationQuality,
    height_sigma: float = 0.0,
    height_95: float = 0.0,
    lever: float = 0.0,
    offset: float = 0.0,
) -> PoseUncertainty:
    """The 95 % bounds from the vision's sigmas, the calibration's error at this pixel size and, for a
    face whose height was measured rather than known, that height's sigma (plane units); for one
    snapped to a support, the snap's own 95 % bound `height_95` (`snapped_height_95`). A height's
    error also moves P's x, y, by `lever` per unit (`EdgeEvidence.lever`), which `xy_95` adds.
    `offset` is a centre error of known size and unknown direction (the thesis method's perspective
    bias): the sigmas then scatter about it."""
    cal = calibration.sigma_px * unit_px
    a = math.hypot(sigma_along, cal)
    b = math.hypot(sigma_across, cal)
    # The calibration moves the pattern's two ends independently by `cal`: a turn of cal·√2 / length.
    angle = math.hypot(sigma_angle_rad, calibration.sigma_px * math.sqrt(2) / max(pattern_px, 1e-9))
    z = math.hypot(cal, height_sigma)
    vision = radius_95(a, b) if offset <= 0 else offset_radius_95(offset, math.sqrt(a * b))
    xy = math.hypot(vision, lever * math.hypot(Z95 * height_sigma, height_95))
    return PoseUncertainty(
        xy_95=xy, z_95=math.hypot(Z95 * z, height_95), angle_95_deg=math.degrees(Z95 * angle)
    )


class SupportList(list[tuple[float, int]]):
    """Feasible supports (Z, boxes under it), with their heights and depths also as arrays, made once:
    a frame asks for them for every pattern and box, and stacks of a few boxes give dozens of them.
    Not to be changed once made (the arrays would not follow)."""

    def __init__(self, supports: Iterable[tuple[float, int]] = ()) -> None:
        super().__init__(supports)
        self.z = np.array([z for z, _ in self], float)
        self.depth = np.array([d for _, d in self], float)


def support_arrays(supports: Sequence[tuple[float, int]]) -> tuple[np.ndarray, np.ndarray]:
    """(Z, boxes under) of the supports as two float arrays."""
    if isinstance(supports, SupportList):
        return supports.z, supports.depth
    return np.array([z for z, _ in supports], float), np.array([d for _, d in supports], float)


def snapped_height_95(
    measured: float,
    sigma: float,
    chosen: float,
    supports: Sequence[tuple[float, int]],
    depth_penalty: float,
    own_sigma: float = 0.0,
) -> float:
    """How far (95 %) the true support may be from the one a measured height was snapped to.

    The measured support is normal about the true one with `sigma`; the true one is one of the
    feasible `supports` (Z, boxes under it), each a priori as likely as the snap's score makes it
    (e^-depth_penalty per box under it, as `_fits_by_size` ranks them). The bound is the smallest
    distance from `chosen` within which the supports hold 95 % of the posterior: 0 when the snap is
    sure (stack heights far apart against the measurement), a stack level when another one is about
    as likely. Stacks of many similar boxes put feasible heights millimetres apart: there a snap
    is a guess and this says so.

    `sigma` is the decisions' (wide enough for a glare spot's or a label's bias); `own_sigma`, where
    given, the measurement's own. A measured support more than NOT_GIVEN_SIGMAS of its own sigmas
    from the chosen one is what a box on something not given (an untagged tray or pallet) shows:
    the bound then reaches the measured support and its own 95 % beyond."""
    wide = 0.0
    gap = abs(measured - chosen)
    if own_sigma > 0 and gap > NOT_GIVEN_SIGMAS * own_sigma:
        wide = gap + Z95 * own_sigma
    return max(wide, _supports_95(measured, sigma, chosen, supports, depth_penalty))


def _supports_95(
    measured: float, sigma: float, chosen: float, supports: Sequence[tuple[float, int]], depth_penalty: float
) -> float:
    """The part of `snapped_height_95` that the feasible supports' posterior gives."""
    if sigma <= 0 or not supports:
        return 0.0
    if len(supports) == 1:
        # One box given, nothing to stack on: the surface holds all of the posterior. The arrays'
        # dozen numpy calls cost a one-box frame 14 µs per pattern for this same figure.
        return abs(supports[0][0] - chosen)
    z, depth = support_arrays(supports)
    log_w = -0.5 * ((measured - z) / sigma) ** 2 - depth_penalty * depth
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    dist = np.abs(z - chosen)
    first = int(dist.argmin())
    if w[first] >= 0.95 - 1e-12:
        return float(dist[first])  # the usual case: the chosen support alone holds 95 %
    order = np.argsort(dist, kind="stable")
    held = np.cumsum(w[order])
    k = int(np.searchsorted(held, 0.95 - 1e-12))
    return float(dist[order][min(k, len(order) - 1)])


def perspective_bias(quad_raw: np.ndarray, centre_raw: np.ndarray, unit_px: float) -> float:
    """How far (plane units) the centre of area of the imaged rectangle `quad_raw` (4 x 2 raw pixels,
    in order) is from the image of its centre `centre_raw`: the thesis method's centre error that
    perspective and lens distortion make, the pixel's size on the plane `unit_px` converting it."""
    q = np.asarray(quad_raw, float)
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2.0
    if abs(area) < 1e-9:
        return 0.0
    cx = ((x + xn) * cross).sum() / (6 * area)
    cy = ((y + yn) * cross).sum() / (6 * area)
    return math.hypot(cx - centre_raw[0], cy - centre_raw[1]) * unit_px


def pinhole_uncertainty(
    ev: EdgeEvidence, calibration: object, height_sigma: float = 0.0, height_95: float = 0.0
) -> PoseUncertainty:
    """The pinhole method's bounds from its edge fit and the calibration's own error."""
    a, b, angle = pinhole_sigmas(ev)
    return bounds(
        a,
        b,
        angle,
        unit_px=ev.unit_px,
        pattern_px=ev.pattern_px,
        calibration=calibration_quality(calibration),
        height_sigma=height_sigma,
        height_95=height_95,
        lever=ev.lever,
    )


@dataclass(frozen=True)
class ThesisEvidence:
    perspective_bias: float  # plane units
    unit_px: float
    length: float  # the pattern's long side on the plane
    pattern_px: float
    contrast: float = 0.0  # grey levels, white - black around the blob (0: not known)
    # the pixels its rectangle's long sides cross across the pixel grid, their mean (None: not known)
    grid_cycles: float | None = None


def thesis_uncertainty(
    plane_points: np.ndarray,
    long_px: float,
    calibration: Any,
    z: float,
    height_sigma: float = 0.0,
    contrast: float = 0.0,
) -> tuple[PoseUncertainty, ThesisEvidence]:
    """The thesis method's bounds. `plane_points` are its centre and the two ends of each axis on the
    plane Z = z (5 x 2, as `_pose_thesis` maps them), `long_px` the blob's length in pixels,
    `contrast` its white - black in grey levels."""
    pl = np.asarray(plane_points, float)
    half_u = (pl[2] - pl[1]) / 2
    half_v = (pl[4] - pl[3]) / 2
    length = float(np.linalg.norm(pl[2] - pl[1]))
    unit_px = length / max(long_px, 1e-9)
    corners = np.array(
        [pl[0] - half_u - half_v, pl[0] + half_u - half_v, pl[0] + half_u + half_v, pl[0] - half_u + half_v]
    )
    raw = calibration.plane_to_raw(np.vstack([corners, pl[:1]]), z)
    # corners 0 -> 1 and 3 -> 2 run along the pattern
    crossing = np.abs(raw[[1, 2]] - raw[[0, 3]]).min(axis=1).mean()
    ev = ThesisEvidence(
        perspective_bias(raw[:4], raw[4], unit_px), unit_px, length, long_px, contrast, float(crossing)
    )
    offset, sigma, angle = thesis_sigmas(ev)
    unc = bounds(
        sigma,
        sigma,
        angle,
        offset=offset,
        unit_px=unit_px,
        pattern_px=long_px,
        calibration=calibration_quality(calibration),
        height_sigma=height_sigma,
    )
    return unc, ev

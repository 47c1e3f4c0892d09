"""A pattern's outline to sub-pixel precision, and the rectangle it is on the surface.

The pinhole method's geometry, in three steps:
- `initial_quad`: the smallest quadrilateral around the blob's pixel outline, good to a pixel or two;
- `edge_points`: grey-level profiles across each side of that quad, one image resampling for all of
  them, and on each profile the centre of the fall from the white frame to the black surface;
- `fit_rectangle`: those points, once back-projected onto a plane parallel to the surface (where the
  pattern is an exact rectangle), fitted with one rectangle: a direction shared by all four sides,
  each side's offset its points' mean, points far off their side dropped and the fit made again.

Every step works on whole arrays (4 sides x K profiles) rather than side by side: at 320x240 a
pattern's pixels are few and the time goes to the number of numpy calls, not to their size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.pose.vision import Candidate

PROFILES_PER_SIDE = 24  # more adds time, not accuracy: the line through them is already steady
EDGE_STEP = 0.25  # pixels between samples along a profile
# How far a profile reaches inside the quad's side when the quad fits the outline to a pixel. The quad
# encloses the outline, so the edge lies inside its side where approxPolyN's greedy corners leave it
# off the outline, or up to about half a pixel outside it (the quad runs through pixel centres).
_EDGE_REACH = 2.5
_EDGE_REACH_BEYOND_SLACK = 2.0  # where the outline strays further inside the quad: that far past it
_EDGE_REACH_OUT = 2.5  # how far outside: that half pixel, plus the blurred fall to the black plateau
_EDGE_SPAN = (0.15, 0.85)  # the part of each side that is profiled: blur rounds the corners
# A fall between two samples counts only above this fraction of the pattern's contrast: without it,
# noise on the plateaus would pull every profile's centre of fall toward the middle of the profile.
_NOISE_FLOOR = 0.015
MIN_SIDE_POINTS = 3  # edge points a side needs for its line: fewer and the side is not seen
_MIN_FALL = 0.25  # a profile whose total fall is below this fraction of the contrast crosses no edge
_MIN_CONTRAST = 8.0  # grey levels between the surface and the white frame, below which there is no edge
_SMALL_OUTLINE_PX = 200.0  # outline length below which the hull's slack is not worth measuring


@dataclass
class Window:
    """A float copy of the image around one candidate: sub-pixel sampling needs floats, and converting
    only this window instead of the frame keeps the cost in the candidate's size."""

    image: np.ndarray
    x0: int
    y0: int
    grey: np.ndarray  # the same window, uint8
    frame: np.ndarray | None = None  # the whole frame (uint8) it was cut from, to grow it

    @classmethod
    def around(cls, grey: np.ndarray, bbox: tuple[int, int, int, int], margin: int) -> Window:
        x, y, w, h = bbox
        x0, y0 = max(x - margin, 0), max(y - margin, 0)
        x1, y1 = min(x + w + margin, grey.shape[1]), min(y + h + margin, grey.shape[0])
        window = grey[y0:y1, x0:x1]
        return cls(window.astype(np.float32), x0, y0, window, grey)

    def covering(self, points: np.ndarray, margin: int = 2) -> Window:
        """This window, or one grown within the frame to hold `points` (raw pixels, N x 2): a
        rectangle inferred from its long sides (`app.pose.blurred`) or fitted beyond a blob that held
        part of its pattern reaches past the blob's window, and a sample there must read the frame,
        not the window's border."""
        lo = points.min(axis=0).tolist()
        hi = points.max(axis=0).tolist()
        h, w = self.image.shape
        if self.frame is None or not np.isfinite(lo + hi).all() or (
            lo[0] >= self.x0 and lo[1] >= self.y0 and hi[0] <= self.x0 + w - 2 and hi[1] <= self.y0 + h - 2
        ):
            return self
        x0, y0 = min(self.x0, math.floor(lo[0])), min(self.y0, math.floor(lo[1]))
        x1, y1 = max(self.x0 + w, math.ceil(hi[0]) + 1), max(self.y0 + h, math.ceil(hi[1]) + 1)
        return Window.around(self.frame, (x0, y0, x1 - x0, y1 - y0), margin)


def initial_quad(cand: Candidate) -> tuple[np.ndarray, float]:
    """Four corners (image pixels, in outline order) of the smallest quadrilateral around the blob's
    convex hull (OpenCV's approxPolyN: area-minimal, so each side hugs the outline), and how far
    (pixels) the hull strays inside it: the edge search must reach that far, which grows where lens
    distortion bows the long sides of a large pattern."""
    outline = (
        cand.outline if cand.outline.dtype in (np.int32, np.float32) else cand.outline.astype(np.float32)
    )
    hull = cv2.convexHull(outline).astype(np.float32)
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


@dataclass
class EdgePoints:
    """Where each profile crosses the pattern's outer edge."""

    points: np.ndarray  # 4 x K x 2 raw image pixels, side i running from quad corner i to i + 1
    valid: np.ndarray  # 4 x K: the profile crossed an edge
    black: float  # grey level of the surface just outside the pattern
    white: float  # grey level of the white frame
    side_px: list[float]  # the quad's side lengths, pixels
    blur_px: float = 0.0  # median spread (standard deviation) of the profiles' falls: the edge's blur
    peaks: np.ndarray | None = None  # 4 x K: each profile's brightest sample (the frame's paper, inside)

    @property
    def rise(self) -> float:
        """The frame's white above the surround (kept above zero, a divisor)."""
        return max(self.white - self.black, 1e-6)


_FEET = np.stack(
    [
        np.ones(PROFILES_PER_SIDE),
        np.linspace(_EDGE_SPAN[0], _EDGE_SPAN[1], PROFILES_PER_SIDE),
        np.zeros(PROFILES_PER_SIDE),
    ],
    axis=1,
).astype(np.float32)  # rows (1, f, 0): times a side's (origin, direction, normal), its profiles' feet
_OFFSETS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _profile_offsets(reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample positions along a profile, from `reach` inside the quad's side to `_EDGE_REACH_OUT`
    outside (m x 1 x 1, to broadcast over profiles and x, y), the m - 1 positions between
    consecutive samples and their squares; cached per whole number of steps."""
    n = math.ceil(reach / EDGE_STEP)
    hit = _OFFSETS.get(n)
    if hit is None:
        offsets = np.arange(-n, round(_EDGE_REACH_OUT / EDGE_STEP) + 1) * EDGE_STEP
        between = (offsets[:-1] + offsets[1:]) / 2
        between32 = between.astype(np.float32)
        hit = (offsets.astype(np.float32)[:, None, None], between32, between32 * between32)
        _OFFSETS[n] = hit
    return hit


def edge_points(window: Window, quad: np.ndarray, slack: float = 0.5) -> EdgePoints | None:
    """Sub-pixel points of the pattern's outer edge along the middle of each side of the quad, whose
    sides the outline strays up to `slack` pixels inside (as `initial_quad` measures it).

    Each profile runs from inside the pattern outward; its edge is the centre of the fall (the mean
    position of the drops between consecutive samples, drops under the noise floor left out). For a
    blur that is the same either way across the edge that is where the grey level is half-way between
    the plateaus, without choosing the level: a white frame thinner than the blur, whose peak never
    reaches the white level (small patterns at 320x240), still gives its edge. The rise from a black
    cell into the frame is a climb, not a fall, and does not count.

    The two levels come from the profiles themselves: black is the median of their outer ends, white
    a high quantile of their peaks. Measured at the pattern, they follow uneven light across the shelf.
    None when the quad is degenerate or there is no edge to speak of."""
    pts = quad.tolist()
    cx = (pts[0][0] + pts[1][0] + pts[2][0] + pts[3][0]) / 4
    cy = (pts[0][1] + pts[1][1] + pts[2][1] + pts[3][1]) / 4
    sides, lengths = [], []
    for i in range(4):  # four sides: Python floats cost less than numpy calls here
        (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % 4]
        dx, dy = x1 - x0, y1 - y0
        length = math.hypot(dx, dy)
        if length < 2:
            return None
        nx, ny = -dy / length, dx / length
        if nx * ((x0 + x1) / 2 - cx) + ny * ((y0 + y1) / 2 - cy) < 0:
            nx, ny = -nx, -ny  # outward
        sides.append(((x0 - window.x0, y0 - window.y0), (dx, dy), (nx, ny)))
        lengths.append(length)
    k = PROFILES_PER_SIDE
    frames = np.array(sides, np.float32)  # per side: origin, direction and outward normal, as rows
    feet = _FEET @ frames  # 4 x k x 2
    normals = frames[:, 2:3]  # 4 x 1 x 2, for every profile of the side
    offsets, between, between_sq = _profile_offsets(max(_EDGE_REACH, slack + _EDGE_REACH_BEYOND_SLACK))
    # Samples x profiles: numpy reduces along the first axis of a C-ordered array several times faster
    # than along the last, and every reduction below runs across the samples of each profile. The x
    # and y maps are made apart (remap takes them so, with the same result): broadcast with x, y as
    # the last axis, numpy's inner loop would run over two numbers at a time, which made the grid a
    # third of this function's time at 320x240.
    shape = (len(offsets), 4 * k)
    grid_x = (feet[..., 0] + offsets * normals[..., 0]).reshape(shape)
    grid_y = (feet[..., 1] + offsets * normals[..., 1]).reshape(shape)
    vals = cv2.remap(window.image, grid_x, grid_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    k_black, k_white = 2 * k, int(4 * k * 0.9)
    black = float(np.partition(vals[-1], k_black)[k_black])
    peaks = vals.max(axis=0)
    white = float(np.partition(peaks, k_white)[k_white])
    contrast = white - black
    if contrast < _MIN_CONTRAST:
        return None
    fall = vals[:-1] - vals[1:]
    fall -= _NOISE_FLOOR * contrast
    np.maximum(fall, 0.0, out=fall)
    total = fall.sum(axis=0)
    valid = total > _MIN_FALL * contrast
    weight = np.maximum(total, 1e-6)
    s = (between @ fall) / weight  # invalid profiles get a finite s of no weight
    points = feet + s.reshape(4, k, 1) * normals
    points += (window.x0, window.y0)
    spread = between_sq @ fall / weight - s * s
    sv = spread[valid]
    blur = math.sqrt(max(float(np.partition(sv, sv.size // 2)[sv.size // 2]), 0.0)) if sv.size else 0.0
    return EdgePoints(points, valid.reshape(4, k), black, white, lengths, blur, peaks.reshape(4, k))


def grid_cycles(points: np.ndarray, kept: np.ndarray) -> tuple[float, float, float, float]:
    """Per side, how many pixels its kept edge points (raw image pixels, 4 x K x 2) cross across the
    nearer of the pixel grid's axes from the first to the last: the cycles of sub-pixel phase its
    profiles run through. A side square to the grid runs through few, so the centre of fall's
    phase-dependent error (a few hundredths of a pixel on a sharp edge) is the same on all its
    profiles and does not average out along it (`uncertainty.PinholeConstants.grid_xy`). 0 for a
    side with fewer than two points."""
    # Whole arrays, not a loop over the sides: every posed pattern asks, and at 320x240 the time goes
    # to the number of numpy calls.
    first = kept.argmax(axis=1)
    last = (kept.shape[1] - 1) - kept[:, ::-1].argmax(axis=1)
    crossed = np.abs(points[_SIDES, last] - points[_SIDES, first]).min(axis=1)
    c = np.where(kept[_SIDES, first] & (last > first), crossed, 0.0).tolist()
    return c[0], c[1], c[2], c[3]


_SIDES = np.arange(4)
_BIAS_CACHE: dict[tuple[int, int, int], float] = {}


def _measured_spread(sigma: float) -> float:
    """The fall spread `edge_points` measures on a plain step edge blurred by `sigma`: the noise floor
    cuts the fall's tails, so it is narrower than the blur."""
    x = np.arange(-_EDGE_REACH - 1, _EDGE_REACH_OUT + 0.001, EDGE_STEP)
    vals = 0.5 * (1 - np.array([math.erf(v / sigma / math.sqrt(2)) for v in x]))
    between = (x[:-1] + x[1:]) / 2
    fall = np.maximum(vals[:-1] - vals[1:] - _NOISE_FLOOR, 0.0)
    s = between @ fall / fall.sum()
    return math.sqrt(max(float((between * between) @ fall / fall.sum()) - s * s, 0.0))


_SPREAD_SIGMAS = np.arange(0.2, 3.01, 0.05)
_SPREADS = np.array([_measured_spread(v) for v in _SPREAD_SIGMAS])


def blur_from_spread(spread: float) -> float:
    """The blur whose plain step edge `edge_points` would measure with this fall spread."""
    return float(np.interp(spread, _SPREADS, _SPREAD_SIGMAS))


def thin_frame_bias(blur_px: float, frame_px: float, black: float, white: float, ink: float) -> float:
    """How far outward (pixels) `edge_points` puts the outer edge of a white frame `frame_px` wide with
    a dark cell (grey `ink`) inside it and the surface (`black`) outside, under a Gaussian blur of
    `blur_px`: where the blur is wider than the frame, the cell's rise into the frame eats the inner
    part of the frame's fall and its centre moves out. Computed from the same profile, sampling and
    noise floor as `edge_points`, for the blur measured from the profiles' own spread; cached."""
    contrast = white - black
    if contrast <= 0 or blur_px <= 0.05:
        return 0.0
    key = (round(blur_from_spread(blur_px) * 20), round(frame_px * 10), round(10 * (white - ink) / contrast))
    hit = _BIAS_CACHE.get(key)
    if hit is not None:
        return hit
    sigma, f = key[0] / 20, key[1] / 10
    x = np.arange(-max(_EDGE_REACH, f + 3 * sigma) - 1, _EDGE_REACH_OUT + 0.001, EDGE_STEP)
    z_out = x / sigma / math.sqrt(2)
    z_in = (x + f) / sigma / math.sqrt(2)

    def erf(z: np.ndarray) -> np.ndarray:  # math.erf over a few dozen samples: np.vectorize costs more
        return np.array([math.erf(v) for v in z.tolist()])

    # Outward along x: inside the cell (ink) up to -f, the frame (white) to 0, then the surface.
    ink_level = white - key[2] / 10 * contrast
    vals = black + (white - black) * 0.5 * (1 - erf(z_out)) - (white - ink_level) * 0.5 * (1 - erf(z_in))
    between = (x[:-1] + x[1:]) / 2
    keep = between > -f / 2 - _EDGE_REACH  # the profile starts about _EDGE_REACH inside the edge
    fall = np.maximum(vals[:-1] - vals[1:] - _NOISE_FLOOR * contrast, 0.0) * keep
    bias = float(between @ fall / max(float(fall.sum()), 1e-9))
    if len(_BIAS_CACHE) < 4096:
        _BIAS_CACHE[key] = bias
    return bias


@dataclass
class Rectangle:
    """A rectangle on a plane: centre, unit direction u of its long sides (toward side 1 of the
    numbering the fit was given), the lengths along and across u, and which points it was fitted to."""

    centre: tuple[float, float]
    u: tuple[float, float]
    length: float
    width: float
    kept: np.ndarray  # 4 x K
    # How well the points fit: the largest side's RMS distance of its points to its line (plane units)
    # and the largest angle between opposite sides' own directions (degrees). A rectangle on this plane
    # has parallel sides; another face's pattern, seen at a slant and back-projected here, does not.
    rms: float = 0.0
    skew_deg: float = 0.0
    # The long sides' part of skew_deg, and each short side's own line: (mean x, mean y, direction,
    # the direction's standard error), radians. A short side spans a cell and a half, so blur or a
    # label beside it tilts it far more than a long side; a vertical face's short sides point at
    # the camera's foot (`estimate._seen_at_a_slant`). Empty where the fit does not measure them.
    long_skew_deg: float = 0.0
    short_lines: tuple[tuple[float, float, float, float], ...] = ()

    @property
    def shear_deg(self) -> float:
        """How far both short sides turn one way from square to u, degrees: the lesser of the two
        turns; 0 where they turn opposite ways or are not measured. A level pattern's corners are
        square on its plane, and blur or a label beside one end turns that short side alone; a face
        seen at a slant whose long sides stay parallel is a parallelogram here."""
        if len(self.short_lines) != 2:
            return 0.0
        across = math.atan2(self.u[1], self.u[0]) + math.pi / 2
        turns = [(line[2] - across + math.pi / 2) % math.pi - math.pi / 2 for line in self.short_lines]
        if turns[0] * turns[1] <= 0:
            return 0.0
        return math.degrees(min(abs(t) for t in turns))

    def model_to_plane(self, long_units: float, short_units: float) -> np.ndarray:
        """3x3 affine map from pattern coordinates (long_units along u end to end, short_units across,
        centre 0) to the plane."""
        ux, uy = self.u
        a, b = self.length / long_units, self.width / short_units
        return np.array(
            [[ux * a, -uy * b, self.centre[0]], [uy * a, ux * b, self.centre[1]], [0.0, 0.0, 1.0]]
        )


_TRIM_SIGMAS = 3.0
_TRIM_FLOOR_PX = 0.05  # residuals under this many pixels are never trimmed (clean, noise-free edges)
# Trimming is skipped when every side's points scatter less than this (pixels, RMS about the side):
# one point holding all of that scatter would then be off by at most sqrt(K) times as much, and would
# move its side by a thirtieth of a pixel. Clean edges at 320x240 scatter about 0.08 px.
_TRIM_SKIP_RMS_PX = 0.15


def _side_sums(
    points: np.ndarray, w: np.ndarray
) -> tuple[list[float], list[list[float]], list[list[list[float]]]]:
    """Per side: the weight, the weighted sums of x and y, and of the products x·x, x·y, y·y: all a
    line fit needs, in four numpy calls."""
    first = (w[:, None, :] @ points)[:, 0, :]
    second = (points * w[:, :, None]).transpose(0, 2, 1) @ points
    return w.sum(axis=1).tolist(), first.tolist(), second.tolist()


def _own_directions(scatters: list[tuple[float, float, float]], n: list[float]) -> list[tuple[float, float]]:
    """Each side's principal direction (radians) and its standard error, from its scatter (xx, yy,
    xy) about its mean over n points: the scatter across the line over the spread along it."""
    out = []
    for (cxx, cyy, cxy), n_i in zip(scatters, n, strict=True):
        half, mean = math.hypot(0.5 * (cxx - cyy), cxy), 0.5 * (cxx + cyy)
        across = max(mean - half, 0.0) / max(n_i - 2.0, 1.0)
        out.append((0.5 * math.atan2(2 * cxy, cxx - cyy), math.sqrt(across / max(mean + half, 1e-300))))
    return out


def skew_deg(a: float, b: float) -> float:
    """The angle between two lines of directions `a` and `b` (radians, a half turn apart the same
    line), degrees."""
    d = abs(a - b) % math.pi
    return math.degrees(min(d, math.pi - d))


def _pair_skews_deg(angles: list[float]) -> tuple[float, float]:
    """The angles between opposite sides' directions (sides 0 and 2, sides 1 and 3), degrees."""
    return skew_deg(angles[0], angles[2]), skew_deg(angles[1], angles[3])


def shared_direction(
    points: np.ndarray, use: np.ndarray, sides: tuple[int, ...], across: tuple[int, ...]
) -> tuple[float, dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The direction (radians) shared by some `sides` of edge points (4 x K x 2; `use`, 4 x K, the
    points that count): total least squares on each side's scatter about its own mean, those of the
    sides in `across` (which run across that direction) turned a quarter turn (x, y -> -y, x) first.
    With each side's mean and its own scatter matrix (in the points' dtype), for `worst_side_rms`
    and the sides' own directions.
    For rectangles fitted to fewer than four sides (`app.pose.blurred`, `app.pose.labelled`);
    `fit_rectangle` takes all four from their sums."""
    means: dict[int, np.ndarray] = {}
    own: dict[int, np.ndarray] = {}
    scatter = np.zeros((2, 2))
    for i in sides:
        p = points[i][use[i]]
        means[i] = p.mean(axis=0)
        d = p - means[i]
        c = own[i] = d.T @ d
        if i in across:
            c = np.array([[c[1, 1], -c[0, 1]], [-c[0, 1], c[0, 0]]])
        scatter += c
    return 0.5 * math.atan2(2 * scatter[0, 1], scatter[0, 0] - scatter[1, 1]), means, own


def worst_side_rms(
    points: np.ndarray,
    use: np.ndarray,
    means: dict[int, np.ndarray],
    sides: tuple[int, ...],
    across: tuple[int, ...],
    u: np.ndarray,
) -> float:
    """The largest RMS distance of a side's points (`shared_direction`'s) to its line through its
    mean: along `u` for the sides in `across`, across `u` for the others."""
    normal = np.array([-u[1], u[0]])
    return max(
        float(np.sqrt(np.mean(((points[i][use[i]] - means[i]) @ (u if i in across else normal)) ** 2)))
        for i in sides
    )


def _rectangle_from_sums(
    n: list[float], first: list[list[float]], second: list[list[list[float]]], roll: int
) -> tuple[list[tuple[float, float]], float, float, float, list[tuple[float, float]]]:
    """Side means, the shared direction (cos, sin), the largest side's RMS distance of its points
    to its line and each side's own direction with its error (`_own_directions`), from per-side sums
    (Python floats: a handful of numbers). Each side's scatter about its own mean, the short sides'
    turned a quarter turn (x, y -> -y, x swaps xx and yy and negates xy), summed: the direction is
    its principal axis."""
    means, scatters, own = [], [], []
    sxx = syy = sxy = 0.0
    for i in range(4):
        mx, my = first[i][0] / n[i], first[i][1] / n[i]
        cxx = second[i][0][0] - n[i] * mx * mx
        cyy = second[i][1][1] - n[i] * my * my
        cxy = second[i][0][1] - n[i] * mx * my
        own.append((cxx, cyy, cxy))
        if (i - roll) % 2:
            cxx, cyy, cxy = cyy, cxx, -cxy
        sxx, syy, sxy = sxx + cxx, syy + cyy, sxy + cxy
        means.append((mx, my))
        scatters.append((cxx, cyy, cxy))
    a = 0.5 * math.atan2(2 * sxy, sxx - syy)
    ux, uy = math.cos(a), math.sin(a)
    # Every side, turned, runs along u: its residuals are across u, the scatter's n·C·n with n = (-uy, ux).
    worst = max(
        (uy * uy * cxx + ux * ux * cyy - 2 * ux * uy * cxy) / n_i
        for (cxx, cyy, cxy), n_i in zip(scatters, n, strict=True)
    )
    return means, ux, uy, math.sqrt(max(worst, 0.0)), _own_directions(own, n)


def fit_rectangle(
    points: np.ndarray, valid: np.ndarray, roll: int, pattern_px: float, trim: bool = True
) -> Rectangle | None:
    """The rectangle through edge points (4 x K x 2) on a plane where the pattern is an exact
    rectangle. Sides roll and roll + 2 are the long ones; u points toward side roll + 1. One direction
    shared by the four sides (total least squares on the short sides' points turned a quarter turn),
    each side's offset the mean of its points; then, with `trim`, the points more than 3 robust sigmas
    off their side (a speck touching the side, a profile that caught another edge) are dropped and the
    rectangle fitted again. `pattern_px`, the pattern's length in pixels, turns the 0.05 px floor of
    that cut into plane units. None with fewer than 3 points on a side."""
    w = valid.astype(np.float64)
    n, first, second = _side_sums(points, w)
    if min(n) < MIN_SIDE_POINTS:
        return None
    means, ux, uy, worst_rms, own = _rectangle_from_sums(n, first, second, roll)
    kept = valid
    px = math.dist(means[(1 + roll) % 4], means[(3 + roll) % 4]) / pattern_px  # plane units per pixel
    if trim and worst_rms > _TRIM_SKIP_RMS_PX * px:
        # Each point's distance to its side's line: across u on the long sides, along u on the short.
        coef = []
        for i, (mx, my) in enumerate(means):
            ax, ay = (ux, uy) if (i - roll) % 2 else (-uy, ux)
            coef.append((ax, ay, -(ax * mx + ay * my)))
        c = np.array(coef)
        signed = (points @ c[:, :2, None])[..., 0] + c[:, 2:]
        # Measured from each side's median offset, not its mean: a speck that drags a side's mean would
        # otherwise put that side's good points off the line as well.
        ranked = np.sort(np.where(valid, signed, np.inf), axis=1)  # each side's valid points first
        middle = ranked[np.arange(4), [int(c - 1) // 2 for c in n]]
        resid = np.abs(signed - middle[:, None])
        inliers = resid[valid]
        k = inliers.size // 2
        cut = _TRIM_SIGMAS * 1.4826 * float(np.partition(inliers, k)[k])
        keep = valid & (resid < cut + _TRIM_FLOOR_PX * px)
        if int(keep.sum()) < inliers.size:
            n, first, second = _side_sums(points, keep.astype(np.float64))
            if min(n) < MIN_SIDE_POINTS:
                return None
            means, ux, uy, worst_rms, own = _rectangle_from_sums(n, first, second, roll)
            kept = keep
    s0, s1, s2, s3 = (means[(roll + i) % 4] for i in range(4))
    if ux * (s1[0] - s3[0]) + uy * (s1[1] - s3[1]) < 0:
        ux, uy = -ux, -uy
    nx, ny = -uy, ux
    along = 0.5 * (ux * (s1[0] + s3[0]) + uy * (s1[1] + s3[1]))
    across = 0.5 * (nx * (s0[0] + s2[0]) + ny * (s0[1] + s2[1]))
    length = abs(ux * (s1[0] - s3[0]) + uy * (s1[1] - s3[1]))
    width = abs(nx * (s0[0] - s2[0]) + ny * (s0[1] - s2[1]))
    centre = (along * ux + across * nx, along * uy + across * ny)
    skews = _pair_skews_deg([a for a, _ in own])
    short = tuple((*means[i], *own[i]) for i in ((roll + 1) % 4, (roll + 3) % 4))
    return Rectangle(centre, (ux, uy), length, width, kept, worst_rms, max(skews), skews[roll % 2], short)

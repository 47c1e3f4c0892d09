"""Isolating the patterns on a real shelf (SPEC §3, §4.2-4.3, §12): local contrast, bounded cost.

A pattern is white paper with dark cells against *any* surround darker than the paper: kraft
cardboard at grey 100-170 on a shelf that may be darker or about as bright. One threshold for the whole
frame falls between the cardboard and the shelf, not between the paper and the cardboard, so the
pinhole method thresholds each pixel against its neighbourhood instead:

    white  <=>  g > mean + max(floor, BETA · (max - mean))

with `g` the lightly smoothed grey, and `mean` / `max` the local mean and maximum over a window of a
few cells (the expected cell size in pixels follows from the calibration and the boxes' dimensions).
Near a pattern the local maximum is the paper, so the cardboard around it falls below the level and the
white frame stands alone, whatever the shelf does further out; a black cell, darker than its
surroundings, is a hole in it. Because the level is a fraction of the local range, it follows
vignetting, light gradients, a glare spot, gain, offset and white-balance drift. The floor keeps
sensor noise on flat cardboard black.

Cost is bounded by the image size on any content: the local statistics are computed on an image
downsampled to about a third of a cell per pixel; noise (tiles whose pixels change both along the rows
and along the columns, `noise_mask`) is blanked before any contour work; a binary image with few edges
(a scene) gives its components' borders in one frame-wide pass of border following, any other in one
linear-time labelling pass; every component is judged first on its statistics (area, extent, fill),
and only the few of plausible size are traced, at most `max_traced` of them. A noise frame therefore
costs no more than a clean one does (the unbounded contour hierarchy of a noise frame grows much faster
than its pixel count).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from app.pose.calibration import Calibration, CalibrationError
from app.pose.dims import Dims
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS, cell_size, up_height
from app.pose.vision import Candidate, VisionOptions

BETA = 0.3  # fraction of the local range (mean to max) a white pixel must rise above the local mean
FLOOR = 10.0  # ... and at least this many grey levels: flat cardboard with sensor noise stays black
WINDOW_CELLS = 2.5  # the local window, in expected cells: a cell's centre sees the frame and bit 0
_CLOSE_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
LOCAL_RECTANGULARITY = 0.75  # times VisionOptions.min_rectangularity
MAX_TRACED = 200  # components traced per pass at most; the rest, by plausibility, are dropped
# A binary image with more components than one per this many pixels is noise (a camera at night on
# high gain, a hostile upload): the caller stops looking further in that frame.
NOISE_PIXELS_PER_COMPONENT = 64
# Noise tiles (see `without_noise`): this many pixels square, where this share of adjacent pixel pairs
# differs both ways (uniform noise: about half).
NOISE_TILE_PX = 16
NOISE_EDGE_SHARE = 0.42
NOISE_STRIDES = (1, 4, 8)  # ... on every pixel, and on every 4th and 8th (noise of blocks up to ~10 px)
_TILE_KERNEL = np.ones((3, 3), np.uint8)
_MIN_HOLE_FRACTION = 0.02  # holes smaller than this share of the filled area are specks, not cells


def expected_cell_px(
    calibration: Calibration, dims_list: Sequence[Dims], supports: Sequence[float] = (0.0,)
) -> tuple[float, float]:
    """The smallest and largest cell size in pixels any given box's up face can show, at the image
    centre: the smallest cell on the lowest face, the largest on the highest face above any of the
    feasible supports."""
    cells = [cell_size(d, s) for d in dims_list for s in range(1, 7)]
    heights = [up_height(d, s) for d in dims_list for s in range(1, 7)]
    z_lo = min(supports) + min(heights)
    z_hi = max(supports) + max(heights)
    lo = min(cells) * _pixels_per_unit(calibration, z_lo)
    try:
        hi = max(cells) * _pixels_per_unit(calibration, z_hi)
    except CalibrationError:
        hi = max(cells) * _pixels_per_unit(calibration, max(supports[:1]) + max(heights))
    return lo, hi


def _pixels_per_unit(calibration: Calibration, z: float) -> float:
    w, h = calibration.image_size
    centre = np.array([[(w - 1) / 2, (h - 1) / 2]], float)
    xy = calibration.raw_to_plane(centre, z)[0]
    pts = calibration.plane_to_raw(np.array([xy, xy + np.array([1.0, 0.0]), xy + np.array([0.0, 1.0])]), z)
    return 0.5 * (math.dist(pts[0], pts[1]) + math.dist(pts[0], pts[2]))


def block_means(image: np.ndarray, down: int) -> np.ndarray:
    """The image shrunk `down` times, each pixel the mean of a whole down x down block (a last partial
    row or column of blocks dropped); the image itself for 1."""
    if down <= 1:
        return image
    h, w = image.shape[:2]
    # On the image cut to a multiple of the block, INTER_AREA takes its integer-factor path, several
    # times faster than its general one.
    hc, wc = h - h % down, w - w % down
    return cv2.resize(image[:hc, :wc], (wc // down, hc // down), interpolation=cv2.INTER_AREA)


def local_binary(grey: np.ndarray, cell_px: float) -> np.ndarray:
    """1 where a pixel is white against its neighbourhood (see the module docstring), else 0; uint8."""
    # Smoothing takes the edge off sensor noise, but would wipe out the frame of patterns whose cells
    # are only a few pixels (a frame of a pixel or two).
    smooth = cv2.GaussianBlur(grey, (3, 3), 0.8) if cell_px >= 8 else grey
    h, w = grey.shape[:2]
    down = max(1, min(int(cell_px / 3), w, h))
    hc, wc = h - h % down, w - w % down
    small = block_means(smooth, down)
    k = max(3, round(WINDOW_CELLS * cell_px / down) | 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    local_max = cv2.dilate(small, kernel).astype(np.float32)
    local_mean = cv2.blur(small.astype(np.float32), (k, k), borderType=cv2.BORDER_REFLECT)
    level = local_mean + np.maximum(FLOOR, BETA * (local_max - local_mean))
    if down > 1:
        full = np.empty((h, w), np.float32)
        cv2.resize(level, (wc, hc), dst=full[:hc, :wc], interpolation=cv2.INTER_LINEAR)
        # The last partial block takes its neighbour's level.
        if wc < w:
            full[:hc, wc:] = full[:hc, wc - 1 : wc]
        if hc < h:
            full[hc:] = full[hc - 1 : hc]
        level = full
    binary = np.greater(smooth, level).view(np.uint8)
    if cell_px >= 6:
        # A white frame thinner than the blur dips under the level where it runs between a black cell
        # and bright cardboard; closing bridges such a gap of a pixel or two, and fills no cell (cells
        # are several pixels wide at this size).
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, _CLOSE_KERNEL)
    return binary


def is_noise(binary: np.ndarray, components: int) -> bool:
    """Whether a binary image with this many components is noise rather than a scene."""
    return components * NOISE_PIXELS_PER_COMPONENT > binary.size


def find_candidates_bounded(
    binary: np.ndarray,
    cell_px: tuple[float, float],
    options: VisionOptions = VisionOptions(),
    max_traced: int = MAX_TRACED,
    min_holes: int = 1,
    counts: list[int] | None = None,
) -> list[Candidate]:
    """The pattern-like white blobs of a binary image, in time bounded by its size: components are
    labelled in one linear pass and judged on their statistics before any is traced. `counts`, when
    given, gets the number of components appended (see `is_noise`)."""
    if few_edges(binary):
        return _candidates_from_contours(binary, cell_px, options, max_traced, min_holes, counts)
    return _candidates_from_labels(binary, cell_px, options, max_traced, min_holes, counts)


def _candidates_from_labels(
    binary: np.ndarray,
    cell_px: tuple[float, float],
    options: VisionOptions,
    max_traced: int,
    min_holes: int,
    counts: list[int] | None,
) -> list[Candidate]:
    """`find_candidates_bounded` on any binary image: one labelling pass with statistics, linear on
    any content, then only the plausible components traced, each in its own window."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8, ltype=cv2.CV_32S)
    if counts is not None:
        counts.append(n - 1)
    if n <= 1:
        return []
    st = stats[1:]
    idx = _plausible(
        st[:, 0], st[:, 1], st[:, 2], st[:, 3], st[:, 4], binary.shape, cell_px, options, max_traced
    )
    out: list[Candidate] = []
    for i in idx.tolist():
        cand = _trace(labels, i + 1, stats[i + 1], options, min_holes)
        if cand is not None:
            out.append(cand)
    return out


def few_edges(binary: np.ndarray) -> bool:
    """Whether under 2 % of horizontally adjacent pixel pairs differ (one linear pass over every
    fourth row): a scene, whose contours are few and short, not noise."""
    rows = binary[::4]
    # OpenCV's compare and count: numpy's != and count_nonzero cost 3 times as much (160 µs at
    # 1920x1080), and every frame of the shelf path asks.
    differ = cv2.countNonZero(cv2.compare(rows[:, 1:], rows[:, :-1], cv2.CMP_NE))
    return differ < 0.02 * rows.size


def noise_mask(
    binary: np.ndarray, tile: int = NOISE_TILE_PX, limit: float = NOISE_EDGE_SHARE
) -> np.ndarray | None:
    """255 outside and 0 on the noise of a frame's binary image (at one threshold for the frame), or
    None when it has none: the tiles where more than `limit` of the adjacent pixel pairs differ along
    the rows and along the columns both. Sensor noise at high gain (a camera at night, a hostile
    upload) is that (about half of them); a scene is not: a pattern with 3 px cells changes every 3 px
    along its length and far less across it, a barcode along one direction only (renders of shelves
    reach 0.35). Noise of blocks (what JPEG at low quality makes of it) is the same test on every
    `NOISE_STRIDES`-th pixel, with tiles as many times larger: blocks of up to about that stride look
    like pixel noise there. A few linear passes; the binary images of the frame with the mask
    applied have few edges where there was noise, so their contours cost what a clean frame's do."""
    h, w = binary.shape[:2]
    noisy = np.zeros((h, w), np.uint8)
    found = False
    for stride in NOISE_STRIDES:
        sampled = binary[::stride, ::stride] if stride > 1 else binary
        tiles = _noise_tiles(sampled, tile, limit)
        if tiles is None:
            continue
        found = True
        size = tile * stride  # pixels of the frame per tile
        th, tw = tiles.shape
        up = cv2.resize(tiles, (tw * size, th * size), interpolation=cv2.INTER_NEAREST)
        # The strips past the last whole tile take their neighbouring tile's verdict.
        pad_h, pad_w = max(0, h - th * size), max(0, w - tw * size)
        up = cv2.copyMakeBorder(up, 0, pad_h, 0, pad_w, cv2.BORDER_REPLICATE)[:h, :w]
        np.maximum(noisy, up, out=noisy)
    if not found:
        return None
    return np.where(noisy > 0, 0, 255).astype(np.uint8)


def _noise_tiles(binary: np.ndarray, tile: int, limit: float) -> np.ndarray | None:
    """1 on the tiles of `tile` x `tile` pixels that `noise_mask` calls noise, closed in (uint8, one
    element a whole tile), or None where no tile is."""
    h, w = binary.shape[:2]
    th, tw = (h - 1) // tile, (w - 1) // tile
    if th == 0 or tw == 0:
        return None
    hc, wc = th * tile, tw * tile
    # 255 where a pixel differs from its right (lower) neighbour; block means give each tile's share.
    along = cv2.compare(binary[:hc, 1 : wc + 1], binary[:hc, :wc], cv2.CMP_NE)
    across = cv2.compare(binary[1 : hc + 1, :wc], binary[:hc, :wc], cv2.CMP_NE)
    share_along = cv2.resize(along, (tw, th), interpolation=cv2.INTER_AREA)
    share_across = cv2.resize(across, (tw, th), interpolation=cv2.INTER_AREA)
    is_noise_tile = (share_along > 255 * limit) & (share_across > 255 * limit)
    if not is_noise_tile.any():
        return None
    # A tile of noise that passed the test by chance (a few in a hundred do) is closed in by its
    # neighbours; the edge of the noise stays where it is.
    return cv2.morphologyEx(
        is_noise_tile.view(np.uint8), cv2.MORPH_CLOSE, _TILE_KERNEL, borderType=cv2.BORDER_REPLICATE
    )


def _candidates_from_contours(
    binary: np.ndarray,
    cell_px: tuple[float, float],
    options: VisionOptions,
    max_traced: int,
    min_holes: int,
    counts: list[int] | None,
) -> list[Candidate]:
    """`find_candidates_bounded` on a binary image with few edges: one frame-wide pass of border
    following (linear there, and several times cheaper than labelling with statistics) gives every
    component's outer border and holes, judged by the same statistics and the same shape tests."""
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        if counts is not None:
            counts.append(0)
        return []
    hier = hierarchy[0]
    tops = np.nonzero(hier[:, 3] == -1)[0]
    if counts is not None:
        counts.append(int(tops.size))
    # A border of fewer points than a pattern's smallest plausible outline is no pattern; dropping it
    # here spares the statistics of the specks and texture that make up most of the borders.
    min_len = 2 * (max(options.min_short_px, 0.6 * PATTERN_SHORT_CELLS * cell_px[0]) - 1)
    # Most of the rest have no hole at all (texture, specks, tape): they go before any statistics.
    outer = [i for i in tops.tolist() if len(contours[i]) >= min_len and (min_holes == 0 or hier[i][2] != -1)]
    if not outer:
        return []
    rects = [cv2.boundingRect(contours[i]) for i in outer]
    boxes = np.array(rects, np.int64).reshape(-1, 4)
    # The white pixel count of a component: its outer border's polygon encloses it to half a pixel all
    # round; each hole's border runs on the white pixels around the hole, half a pixel inside it.
    area = np.empty(len(outer))
    for k, i in enumerate(outer):
        c = contours[i]
        a = cv2.contourArea(c) + 0.5 * len(c) + 1.0
        child = int(hier[i][2])
        while child != -1:
            hole = contours[child]
            a -= max(cv2.contourArea(hole) - 0.5 * len(hole) + 1.0, 0.0)
            child = int(hier[child][0])
        area[k] = a
    idx = _plausible(
        boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3], area, binary.shape, cell_px, options, max_traced
    )
    out: list[Candidate] = []
    for k in idx.tolist():
        i = outer[k]
        holes = []
        child = int(hier[i][2])
        while child != -1:
            holes.append(contours[child])
            child = int(hier[child][0])
        cand = _judge(contours[i], holes, rects[k], (0, 0), options, min_holes)
        if cand is not None:
            out.append(cand)
    return out


def _plausible(
    x: np.ndarray,
    y: np.ndarray,
    bw: np.ndarray,
    bh: np.ndarray,
    area: np.ndarray,
    shape: tuple[int, ...],
    cell_px: tuple[float, float],
    options: VisionOptions,
    max_traced: int,
) -> np.ndarray:
    """Indices of the components whose statistics (bounding box, white pixel count) may be a
    pattern's, the most pattern-like `max_traced` of them at most."""
    h_img, w_img = shape[:2]
    b = options.border_px
    c_lo, c_hi = cell_px
    # The white part of a pattern (frame and white cells) is at least 3.25 of its 8.25 cells²; its
    # extent lies between its short side (seen end on) and its diagonal, with blur and a slanted
    # view allowing a factor of about 1.6 either way.
    min_extent = max(options.min_short_px, 0.6 * PATTERN_SHORT_CELLS * c_lo)
    max_extent = 1.6 * math.hypot(PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS) * c_hi
    min_area = max(options.min_area_px / 2, 0.3 * 3.25 * c_lo * c_lo)
    extent = np.maximum(bw, bh)
    ok = (
        (area >= min_area)
        & (extent >= min_extent)
        & (extent <= max_extent)
        & (np.minimum(bw, bh) >= options.min_short_px)
        & (x >= b)
        & (y >= b)
        & (x + bw <= w_img - b)
        & (y + bh <= h_img - b)
        & (area >= 0.06 * bw * bh)  # a frame at 45° fills 3.25 / 24.5 of its box; lacy noise much less
    )
    idx = np.nonzero(ok)[0]
    if idx.size > max_traced:
        # The most pattern-like first: the extent nearest the expected length of a pattern.
        expect = PATTERN_LONG_CELLS * math.sqrt(c_lo * c_hi)
        order = np.argsort(np.abs(np.log(extent[idx] / expect)))
        idx = idx[order[:max_traced]]
    return idx


def _trace(
    labels: np.ndarray, lab: int, stat: np.ndarray, options: VisionOptions, min_holes: int = 1
) -> Candidate | None:
    """One component's outline and holes, traced in its own window; None when its shape is not a
    pattern's (holes, area, aspect, rectangularity as `find_candidates_fast` judges them)."""
    x, y, w, h, _ = (int(v) for v in stat)
    h_img, w_img = labels.shape[:2]
    x0, y0 = max(x - 1, 0), max(y - 1, 0)
    x1, y1 = min(x + w + 1, w_img), min(y + h + 1, h_img)
    mask = (labels[y0:y1, x0:x1] == lab).view(np.uint8)
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return None
    hier = hierarchy[0]
    outer = [i for i in range(len(contours)) if hier[i][3] == -1]
    if not outer:
        return None
    top = max(outer, key=lambda i: len(contours[i]))
    holes = []
    child = int(hier[top][2])
    while child != -1:
        holes.append(contours[child])
        child = int(hier[child][0])
    return _judge(contours[top], holes, (x, y, w, h), (x0, y0), options, min_holes)


def _judge(
    contour: np.ndarray,
    hole_borders: list[np.ndarray],
    bbox: tuple[int, int, int, int],
    origin: tuple[int, int],
    options: VisionOptions,
    min_holes: int,
) -> Candidate | None:
    """A component, from its outer border and its holes' borders (in coordinates whose origin is at
    `origin` in the image), as a candidate; None when its shape is not a pattern's."""
    x0, y0 = origin
    if len(hole_borders) < min_holes:
        return None  # the cheapest test first: most specks and texture have no hole at all
    inside = cv2.contourArea(contour)  # the moments' m00, for a fraction of their cost
    if inside <= 0:
        return None
    farea = inside + 0.5 * cv2.arcLength(contour, True)
    if farea < options.min_area_px:
        return None
    holes = sum(cv2.contourArea(h) >= _MIN_HOLE_FRACTION * farea for h in hole_borders)
    if not min_holes <= holes <= options.max_holes:
        return None
    (_, _), (rw, rh), _ = cv2.minAreaRect(contour)
    long_px, short_px = max(rw, rh) + 1.0, min(rw, rh) + 1.0
    if short_px < options.min_short_px:
        return None
    if not options.aspect_range[0] <= long_px / short_px <= options.aspect_range[1]:
        return None
    # Looser than on a clean binary: bright cardboard beside a black cell may cling to the frame's
    # corner here; the sub-pixel fit trims what does not lie on the outline.
    if farea / (long_px * short_px) < LOCAL_RECTANGULARITY * options.min_rectangularity:
        return None
    mom = cv2.moments(contour)
    cx, cy = mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0
    theta = 0.5 * math.atan2(2.0 * mom["mu11"], mom["mu20"] - mom["mu02"])
    outline = contour.reshape(-1, 2)
    if x0 or y0:
        outline = outline + np.array([x0, y0], np.int32)
    return Candidate(bbox, outline, farea, holes, (cx, cy), theta, long_px, short_px)

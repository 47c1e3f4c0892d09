"""Image -> pattern observations (thesis ch. 9, SPEC §4). Pure functions on numpy arrays; no I/O.

Each step of the thesis is a function that can be tested alone: grey, threshold, labeling, hole
filling, centre of area, second-moment angle and the cell read. `find_candidates` isolates the white
blobs that may be patterns; the pose methods (`app.pose.estimate`) read and locate them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.pose.pattern import CELL_OFFSETS, PATTERN_LONG_CELLS, side_from_bits


def to_grey(image: np.ndarray) -> np.ndarray:
    """NTSC luma Y = 0.299 R + 0.587 G + 0.114 B of a BGR image (9.4); a grey image passes through."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"expected a grey, BGR or BGRA image, got shape {image.shape}")


def otsu_threshold(grey: np.ndarray) -> float:
    """The grey level between the histogram's two classes that maximises their separation (Otsu).
    Computed per frame, so it follows auto-gain and white-balance changes (11.3).

    The histogram is taken over every fourth row (in images under 240 rows, every second or third, so
    that at least 60 rows count): a quarter of the pixels has the same two peaks, and the histogram is
    most of a threshold's time. Otsu's criterion is flat
    across the valley, so the level may move by a few grey levels; anywhere in the valley separates the
    patterns from the surface alike."""
    step = max(1, min(4, grey.shape[0] // 60))
    thr, _ = cv2.threshold(grey[::step], 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    return float(thr)


def valley_threshold(grey: np.ndarray, smooth: int = 5) -> float:
    """The thesis' threshold (9.4): the lowest point of the smoothed histogram between its two peaks.

    The peaks are the highest bin and the highest bin far enough from it weighted by distance (so
    that a shoulder of the first peak is not taken for the second). Falls back to Otsu when the
    histogram has a single mode.
    """
    hist = np.bincount(grey.ravel(), minlength=256).astype(float)
    kernel = np.ones(smooth) / smooth
    h = np.convolve(hist, kernel, mode="same")
    p1 = int(np.argmax(h))
    idx = np.arange(256)
    p2 = int(np.argmax(h * (idx - p1) ** 2))
    lo, hi = sorted((p1, p2))
    if hi - lo < 2:
        return otsu_threshold(grey)
    return float(lo + int(np.argmin(h[lo : hi + 1])))


def binarize(grey: np.ndarray, threshold: float) -> np.ndarray:
    """1 where the pixel is brighter than the threshold (white), 0 elsewhere; uint8."""
    # OpenCV floors the level for 8-bit images: grey > floor(t) is grey > t for whole grey levels.
    return cv2.threshold(grey, threshold, 1, cv2.THRESH_BINARY)[1]


def label_components(binary: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """8-connected components of white pixels in linear time (OpenCV's block-based union-find).

    Returns (count including the background label 0, labels int32 image, stats [x, y, w, h, area]).
    The thesis' pairwise grouping was O(n²) in the number of white pixels (11.4).
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8, ltype=cv2.CV_32S)
    return n, labels, stats


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every black region that does not reach the border filled (9.6): the pattern's black
    cells become part of the rectangle. Black regions are 4-connected, the dual of 8-connected white."""
    m = (mask > 0).astype(np.uint8)
    padded = np.pad(m, 1, constant_values=0)
    _n, lab = cv2.connectedComponents(1 - padded, connectivity=4)
    outside = lab[0, 0]
    filled = (lab != outside).astype(np.uint8)
    return filled[1:-1, 1:-1]


def count_holes(mask: np.ndarray) -> int:
    m = (mask > 0).astype(np.uint8)
    padded = np.pad(m, 1, constant_values=0)
    n, _ = cv2.connectedComponents(1 - padded, connectivity=4)
    return int(n) - 2  # minus the white label and the outside


def centre_of_area(mask: np.ndarray) -> tuple[float, float, float]:
    """(x̄, ȳ, A) with A = Σp, x̄ = Σx·p/A, ȳ = Σy·p/A over a binary mask (9.6)."""
    mom = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    area = mom["m00"]
    if area == 0:
        raise ValueError("empty mask has no centre")
    return mom["m10"] / area, mom["m01"] / area, area


def axis_angle(mask: np.ndarray) -> float:
    """θ of the axis of least second moment (9.7): ½·atan2(b, a − c), in radians, image coordinates
    (x right, y down). Ambiguous by 180°; in (-90°, 90°]."""
    mom = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    return 0.5 * math.atan2(2.0 * mom["mu11"], mom["mu20"] - mom["mu02"])


@dataclass(frozen=True)
class CellRead:
    """The five cells read along a direction: bits in reading order (cell at -2c first)."""

    bits: tuple[int | None, ...]  # None for a mixed (invalid) cell
    margins: tuple[float, ...]  # per cell: min |sample - threshold| / contrast, 0..1
    levels: tuple[float, ...] = ()  # per cell, where known: a black cell's brightest sample, else darkest

    @property
    def valid(self) -> bool:
        return all(b is not None for b in self.bits) and self.bits[0] != self.bits[4]

    def oriented(self) -> tuple[tuple[int, ...], bool, tuple[float, ...]] | None:
        """(bits from bit 0 to bit 4, reversed?, margins in that order), or None when not readable."""
        if not self.valid:
            return None
        bits = tuple(int(b) for b in self.bits if b is not None)
        if bits[0] == 1:
            return bits, False, self.margins
        return bits[::-1], True, self.margins[::-1]

    def side(self) -> int | None:
        o = self.oriented()
        return side_from_bits(o[0]) if o else None


def classify_samples(values: np.ndarray, threshold: float, contrast: float) -> tuple[int | None, float]:
    """All samples white -> 1, all black -> 0, mixed -> None (9.8), with the margin of the weakest."""
    above = values > threshold
    margin = float(np.min(np.abs(values - threshold))) / max(contrast, 1e-6)
    if np.all(above):
        return 1, margin
    if not np.any(above):
        return 0, margin
    return None, 0.0


def read_cells_along_axis(
    grey: np.ndarray,
    centre: tuple[float, float],
    theta: float,
    cell_px: float,
    threshold: float,
    contrast: float,
) -> CellRead:
    """The thesis' read (9.8): cell centres at k·c from the centre along θ (k = -2..2), each sampled with
    its 8 neighbours a quarter of a cell away."""
    ux, uy = math.cos(theta), math.sin(theta)
    vx, vy = -uy, ux
    d = cell_px / 4.0
    offsets = [(a, b) for a in (-d, 0.0, d) for b in (-d, 0.0, d)]
    bits, margins = [], []
    for k in CELL_OFFSETS:
        cx, cy = centre[0] + k * cell_px * ux, centre[1] + k * cell_px * uy
        pts = np.array([[cx + a * ux + b * vx, cy + a * uy + b * vy] for a, b in offsets])
        vals = sample_bilinear(grey, pts)
        bit, margin = classify_samples(vals, threshold, contrast)
        bits.append(bit)
        margins.append(margin)
    return CellRead(tuple(bits), tuple(margins))


def sample_bilinear(grey: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Grey values at sub-pixel points (N x 2, x then y); outside the image reads as 0."""
    pts = np.asarray(points, np.float32).reshape(1, -1, 2)
    src = grey if grey.dtype == np.float32 else grey.astype(np.float32)
    out = cv2.remap(src, pts, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return out.ravel().astype(np.float64)


@dataclass
class Candidate:
    """A white blob that passed the shape tests: maybe a pattern."""

    bbox: tuple[int, int, int, int]  # x, y, w, h in the image
    outline: np.ndarray  # the filled blob's outer boundary, N x 2 image pixels (int32 or float)
    area: float  # filled area, pixels
    holes: int
    centre: tuple[float, float]  # centre of area of the filled blob, image pixels
    theta: float  # second-moment axis, image radians
    long_px: float  # extent along the axis
    short_px: float  # extent across it
    shrunk: int = 1  # found on the frame shrunk this many times (its outline that much coarser)

    def shifted(self, dx: float, dy: float) -> Candidate:
        """The same candidate in the coordinates of a window whose origin is at (-dx, -dy)."""
        x, y, w, h = self.bbox
        return Candidate(
            (int(x + dx), int(y + dy), w, h),
            self.outline + np.array((dx, dy)),
            self.area,
            self.holes,
            (self.centre[0] + dx, self.centre[1] + dy),
            self.theta,
            self.long_px,
            self.short_px,
            self.shrunk,
        )

    def enlarged(self, k: int) -> Candidate:
        """A blob found on the frame shrunk `k` times, in the full frame's pixels (a small pixel's
        centre is the centre of its k x k block)."""
        if k == 1:
            return self
        x, y, w, h = self.bbox
        half = (k - 1) / 2
        return Candidate(
            (x * k, y * k, w * k, h * k),
            self.outline.astype(np.float32) * k + half,
            self.area * k * k,
            self.holes,
            (self.centre[0] * k + half, self.centre[1] * k + half),
            self.theta,
            self.long_px * k,
            self.short_px * k,
            self.shrunk * k,
        )


@dataclass(frozen=True)
class VisionOptions:
    """Tunable limits of pattern isolation; the defaults suit 320x240 up to 1920x1080."""

    # "local": the pinhole method's per-pixel level against its neighbourhood (app.pose.isolate), the
    # thesis method's Otsu; "otsu" or "valley" (the thesis' histogram valley): one level per frame.
    threshold: str = "local"
    min_area_px: float = 40.0
    min_short_px: float = 3.0
    # Filled area / area of the minimum bounding rectangle: blur rounds the corners of small patterns
    # and perspective makes them trapezoids, so this only weeds out shapes far from a rectangle.
    min_rectangularity: float = 0.65
    aspect_range: tuple[float, float] = (1.8, 7.0)  # long / short extent; the standard is 5.5/1.5 = 3.67
    max_holes: int = 4
    border_px: int = 1  # blobs touching the image border are cut off: not read


def frame_threshold(grey: np.ndarray, method: str = "otsu") -> float:
    if method == "otsu":
        return otsu_threshold(grey)
    if method == "valley":
        return valley_threshold(grey)
    raise ValueError(f"unknown threshold method {method!r} (otsu or valley)")


def find_candidates(binary: np.ndarray, options: VisionOptions = VisionOptions()) -> list[Candidate]:
    """Isolate the pattern-like blobs (9.5): 8-connected white components, rejecting specks, blobs
    without black cells, non-rectangles (box edges, glints) and patterns of other faces seen so
    obliquely that their shape is no longer that of the standard."""
    n, labels, stats = label_components(binary)
    h_img, w_img = binary.shape[:2]
    out: list[Candidate] = []
    for lab in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[lab])
        if area < options.min_area_px / 2:
            continue
        b = options.border_px
        if x < b or y < b or x + w > w_img - b or y + h > h_img - b:
            continue
        m = 2
        x0, y0 = max(x - m, 0), max(y - m, 0)
        x1, y1 = min(x + w + m, w_img), min(y + h + m, h_img)
        mask = (labels[y0:y1, x0:x1] == lab).astype(np.uint8)
        filled = fill_holes(mask)
        holes = count_holes(mask)
        if not 1 <= holes <= options.max_holes:
            continue
        cx, cy, farea = centre_of_area(filled)
        if farea < options.min_area_px:
            continue
        theta = axis_angle(filled)
        ys, xs = np.nonzero(filled)
        u = (xs - cx) * math.cos(theta) + (ys - cy) * math.sin(theta)
        v = -(xs - cx) * math.sin(theta) + (ys - cy) * math.cos(theta)
        long_px = float(u.max() - u.min() + 1.0)
        short_px = float(v.max() - v.min() + 1.0)
        if short_px < options.min_short_px:
            continue
        aspect = long_px / short_px
        if not options.aspect_range[0] <= aspect <= options.aspect_range[1]:
            continue
        (_, _), (rw, rh), _ = cv2.minAreaRect(np.column_stack([xs, ys]).astype(np.float32))
        rect_area = (rw + 1.0) * (rh + 1.0)
        if farea / rect_area < options.min_rectangularity:
            continue
        contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outline = max(contours, key=len).reshape(-1, 2).astype(np.float64) + np.array([x0, y0], float)
        out.append(
            Candidate((x, y, w, h), outline, farea, holes, (cx + x0, cy + y0), theta, long_px, short_px)
        )
    return out


def find_candidates_fast(binary: np.ndarray, options: VisionOptions = VisionOptions()) -> list[Candidate]:
    """The same isolation as `find_candidates` from one pass of border following (Suzuki-Abe, linear
    in the pixel count) over the binary image: each 8-connected white component's outer border and its
    holes come out of the contour hierarchy, and the filled blob's moments are the outer border's
    polygon moments, so no per-component masks are built. This is the fast path of the pinhole method."""
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return []
    # Outer borders with at least one hole, picked out on the whole hierarchy at once: on a textured
    # shelf most borders are holes' or hole-less specks'.
    outer = np.flatnonzero((hierarchy[0, :, 3] == -1) & (hierarchy[0, :, 2] != -1)).tolist()
    hier = hierarchy[0].tolist()  # Python lists: the loop indexes it a few times per contour
    h_img, w_img = binary.shape[:2]
    b = options.border_px
    # A blob whose outline is too short to enclose the smallest pattern is skipped first (the outline is
    # about 2 (5.5 + 1.5) / sqrt(5.5 * 1.5) ~ 4.9 times the square root of the area).
    min_outline = 4.0 * math.sqrt(options.min_area_px)
    out: list[Candidate] = []
    for i in outer:
        contour = contours[i]
        child = hier[i][2]
        if len(contour) < min_outline:
            continue  # too small
        holes = 0
        while child != -1:
            holes += 1
            child = hier[child][0]
        if not 1 <= holes <= options.max_holes:
            continue
        x, y, w, h = cv2.boundingRect(contour)
        if x < b or y < b or x + w > w_img - b or y + h > h_img - b:
            continue
        mom = cv2.moments(contour)
        # Polygon area through the pixel centres is half a pixel short all round of the pixel count.
        farea = mom["m00"] + 0.5 * cv2.arcLength(contour, True)
        if farea < options.min_area_px:
            continue
        (_, _), (rw, rh), _ = cv2.minAreaRect(contour)
        long_px, short_px = max(rw, rh) + 1.0, min(rw, rh) + 1.0
        if short_px < options.min_short_px:
            continue
        if not options.aspect_range[0] <= long_px / short_px <= options.aspect_range[1]:
            continue
        if farea / (long_px * short_px) < options.min_rectangularity:
            continue
        cx, cy = mom["m10"] / mom["m00"], mom["m01"] / mom["m00"]
        theta = 0.5 * math.atan2(2.0 * mom["mu11"], mom["mu20"] - mom["mu02"])
        outline = contour.reshape(-1, 2)  # int32: the hull and the quad take it as it is
        out.append(Candidate((x, y, w, h), outline, farea, holes, (cx, cy), theta, long_px, short_px))
    return out


def local_levels(window: np.ndarray, threshold: float) -> tuple[float, float]:
    """(black, white) around one blob: the median grey of the window's pixels on each side of the
    threshold. Local, so that vignetting and uneven light across the shelf do not move the edges."""
    above = window > threshold
    whites = window[above]
    blacks = window[~above]
    white = fast_median(whites) if whites.size else threshold + 1
    black = fast_median(blacks) if blacks.size else threshold - 1
    return black, white


def fast_median(values: np.ndarray) -> float:
    """The (upper) median by partial sort: np.median costs ~25 µs of overhead on small arrays, which
    matters at the few hundred microseconds a pattern takes."""
    k = values.size // 2
    return float(np.partition(values.ravel(), k)[k])


def thesis_read(grey: np.ndarray, cand: Candidate, threshold: float, contrast: float) -> CellRead:
    """Read a candidate the thesis' way: cells placed from the blob's extent along its moment axis."""
    cell_px = cand.long_px / PATTERN_LONG_CELLS
    return read_cells_along_axis(grey, cand.centre, cand.theta, cell_px, threshold, contrast)

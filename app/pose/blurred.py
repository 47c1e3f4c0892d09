"""Patterns whose white frame the blur has wiped out (SPEC §12: heavy blur, low contrast).

The frame is a quarter of a cell wide: at 10 px cells, 2.5 px. Blurred by a Gaussian of 2 px between a
black cell and the cardboard, its peak no longer rises above the cardboard, so the local-contrast
binary of `app.pose.isolate` breaks the frame at every black cell: the white cells and the white end
come out as separate blobs without holes, none shaped like a pattern. By eye the pattern is still
plain: a bright bar with dark blots in it, both far from the cardboard's grey.

So this pass looks for *paper or ink*: pixels well above or well below the local cardboard level (the
median over a window of several cells, which a pattern of 5.5 x 1.5 cells cannot dominate), each side
by at least a fraction of its local range. The white parts and the black cells of one pattern are then
one solid blob (no holes: the cells are part of it). Where the ink's blur meets the frame's, a
narrow neck of pixels is neither: it is filled where it lies within 0.3 cells of both paper and ink
(`NECK_CELLS`). Not by a closing of paper and ink, which also bridged paper to paper: a label placed
a few millimetres beside the pattern, or tape, merged with it into one blob of no pattern's shape (7
of the 22 up faces missed on 60 harsh shelves, `benchmarks/diagnose_pose.py`). The blob only
proposes a candidate: the grey-level edge fit, the cell read (bit 0 white, bit 4 black, a valid
side) and the size on the plane judge it as they judge every other candidate, so a label or a shadow
it proposes is rejected there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.pose.isolate import find_candidates_bounded
from app.pose.outline import (
    MIN_SIDE_POINTS,
    Rectangle,
    shared_direction,
    skew_deg,
    worst_side_rms,
)
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS
from app.pose.vision import Candidate, VisionOptions

BETA = 0.3  # fraction of the local range (median to max, or median to min) a pixel must clear
FLOOR = 10.0  # ... and at least this many grey levels: noisy flat cardboard stays background
WINDOW_CELLS = 5.0  # the window of the cardboard's level: the pattern covers a third of it at most
# A pixel within half this many cells of both paper and ink is the neck between them, and filled: a
# gap up to 0.3 cells wide between the two is filled whole.
NECK_CELLS = 0.6
# A pattern's ink share (black cells over paper and ink) lies between 1 and 4 of 8.25 cells; blur and
# the bounding box's cardboard widen that a little either way.
MIN_INK = 0.08
MAX_INK = 0.6
MAX_DILATE_PX = 15  # dilations wider than this run on a shrunk image (`dilate_bounded`)
_MAX_MEDIAN_KERNEL = 255  # OpenCV's limit for an 8-bit median filter


def paper_or_ink(grey: np.ndarray, cell_px: float) -> np.ndarray:
    """1 where a pixel is paper (well above the local cardboard level) or ink (well below it), the
    necks between the two filled (`NECK_CELLS`); uint8, the size of `grey`. Local statistics on an
    image downsampled to about a third of a cell per pixel, as in `app.pose.isolate.local_binary`, so
    the cost stays linear in the pixels."""
    return _paper_and_ink(grey, cell_px)[0]


def blurred_candidates(
    grey: np.ndarray,
    cell_px: float,
    cell_range: tuple[float, float],
    options: VisionOptions,
    counts: list[int] | None = None,
    keep: np.ndarray | None = None,
) -> tuple[np.ndarray, list[Candidate]]:
    """The paper-or-ink binary and its pattern-like blobs (no holes required) that hold both paper
    and ink as a pattern does: its black cells (bit 4 and up to three more) are 12-48 % of its area.
    Tape, glare and the white of a label are paper alone, shadows and the shelf beside a box ink
    alone: they are dropped here, before the pose's costlier tests."""
    binary, paper, ink = _paper_and_ink(grey, cell_px)
    if keep is not None:  # noise tiles (`app.pose.isolate.noise_mask`) stay blanked
        binary = cv2.bitwise_and(binary, keep)
    cands = find_candidates_bounded(binary, cell_range, options, min_holes=0, counts=counts)
    if not cands:
        return binary, []
    out = []
    for cand in cands:
        # Counted in each candidate's box: a few boxes cost less than two frame-sized integral images.
        x, y, w, h = cand.bbox
        p = cv2.countNonZero(paper[y : y + h, x : x + w])
        k = cv2.countNonZero(ink[y : y + h, x : x + w])
        if p > 0 and k > 0 and MIN_INK <= k / (p + k) <= MAX_INK:
            out.append(cand)
    return binary, out


def _paper_and_ink(grey: np.ndarray, cell_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(paper or ink, necks filled; paper; ink), uint8 0/1 each."""
    h, w = grey.shape[:2]
    down = max(1, int(cell_px / 3))
    small = (
        cv2.resize(grey, (max(1, w // down), max(1, h // down)), interpolation=cv2.INTER_AREA)
        if down > 1
        else grey
    )
    k = max(3, round(WINDOW_CELLS * cell_px / down) | 1)
    level = cv2.medianBlur(small, min(k, _MAX_MEDIAN_KERNEL)).astype(np.float32)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    brightest = cv2.dilate(small, kernel).astype(np.float32)
    darkest = cv2.erode(small, kernel).astype(np.float32)
    above = level + np.maximum(FLOOR, BETA * (brightest - level))
    below = level - np.maximum(FLOOR, BETA * (level - darkest))
    if down > 1:
        above = cv2.resize(above, (w, h), interpolation=cv2.INTER_LINEAR)
        below = cv2.resize(below, (w, h), interpolation=cv2.INTER_LINEAR)
    g = cv2.GaussianBlur(grey, (3, 3), 0.8).astype(np.float32)
    paper = (g > above).view(np.uint8)
    ink = (g < below).view(np.uint8)
    size = max(3, round(NECK_CELLS * cell_px) | 1)
    neck = cv2.bitwise_and(dilate_bounded(paper, size), dilate_bounded(ink, size))
    return paper | ink | neck, paper, ink


def dilate_bounded(binary: np.ndarray, size: int) -> np.ndarray:
    """A dilation of a 0/1 image by a disc `size` px across, at a cost linear in its pixels whatever
    the size: an elliptical kernel costs about size² per pixel (seconds on a 16 Mpx frame whose cells
    are 100 px), so past MAX_DILATE_PX it runs on the image shrunk by a whole factor (a block set where
    any of its pixels is) and is brought back to full size. Its outline is then a block coarser than
    the exact dilation's, a few hundredths of a cell: the blob only proposes a candidate, whose edges
    the grey-level fit measures."""
    if size <= MAX_DILATE_PX:
        return cv2.dilate(binary, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    h, w = binary.shape[:2]
    f = math.ceil(size / MAX_DILATE_PX)
    # Whole blocks (the frame padded with background to a multiple of f), so the shrunk image's
    # pixels lie exactly on blocks of the frame's and come back to them.
    hp, wp = -(-h // f) * f, -(-w // f) * f
    padded = cv2.copyMakeBorder(binary, 0, hp - h, 0, wp - w, cv2.BORDER_CONSTANT, value=0)
    small = np.ascontiguousarray(padded.reshape(hp // f, f, wp // f, f).max(axis=(1, 3)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (max(3, round(size / f) | 1),) * 2)
    grown = cv2.dilate(small, kernel)
    return np.ascontiguousarray(cv2.resize(grown, (wp, hp), interpolation=cv2.INTER_NEAREST)[:h, :w])


@dataclass
class InferredRectangle(Rectangle):
    """A rectangle one of whose short sides was not seen: placed from the other short side at the
    standard's length for the measured width (5.5 / 1.5 of it). Its length is no measurement, so the
    pattern's size (its height) rests on the width alone. `seen_end` is the side of the centre (+1 or
    -1 along u) where the seen short side lies."""

    seen_end: float = 1.0


def fit_rectangle_one_short_side(
    points: np.ndarray, valid: np.ndarray, roll: int
) -> InferredRectangle | None:
    """The rectangle through edge points (4 x K x 2, sides roll and roll + 2 the long ones, as
    `app.pose.outline.fit_rectangle` takes them) when both long sides and one short side have edge
    points but the other short side has none: under heavy blur the frame at the end of bit 4 (always
    black) shows no fall to the cardboard. The direction comes from the long sides (each side's
    points about their own mean), the width from their offsets, the seen short side's offset from its
    points; u points toward side roll + 1 as in `fit_rectangle`. None unless exactly that side is
    missing (fewer than 3 points)."""
    n = valid.sum(axis=1)
    long_sides = (roll % 4, (roll + 2) % 4)
    short_sides = ((roll + 1) % 4, (roll + 3) % 4)
    if min(n[i] for i in long_sides) < MIN_SIDE_POINTS:
        return None
    seen = [i for i in short_sides if n[i] >= MIN_SIDE_POINTS]
    if len(seen) != 1:
        return None
    good = seen[0]
    sides = (*long_sides, good)
    # a short side runs across u: its scatter turned a quarter turn
    a, means, own = shared_direction(points, valid, sides, (good,))
    u = np.array([math.cos(a), math.sin(a)])
    nrm = np.array([-u[1], u[0]])
    width = abs(float(nrm @ (means[long_sides[0]] - means[long_sides[1]])))
    length = width * PATTERN_LONG_CELLS / PATTERN_SHORT_CELLS
    across = 0.5 * float(nrm @ (means[long_sides[0]] + means[long_sides[1]]))
    # The long sides' points lie between the two short sides: the missing one is on their far side.
    mid_long = 0.5 * float(u @ (means[long_sides[0]] + means[long_sides[1]]))
    at_good = float(u @ means[good])
    toward = 1.0 if mid_long > at_good else -1.0
    along = at_good + toward * length / 2
    # u toward side roll + 1: from the centre that is the good side when good == roll + 1.
    if (good == short_sides[0]) != (toward < 0):
        u, nrm = -u, -nrm
        along, across = -along, -across
    centre = along * u + across * nrm
    # the long sides' own directions (from their scatters in the points' dtype): their skew
    d0, d1 = (0.5 * math.atan2(2 * c[0, 1], c[0, 0] - c[1, 1]) for c in (own[i] for i in long_sides))
    skew = skew_deg(d0, d1)
    kept = valid.copy()
    seen_end = 1.0 if float(u @ means[good]) > along else -1.0
    return InferredRectangle(
        (float(centre[0]), float(centre[1])),
        (float(u[0]), float(u[1])),
        length,
        width,
        kept,
        worst_side_rms(points, valid, means, sides, (good,), u),
        skew_deg=skew,
        long_skew_deg=skew,  # the long sides' alone: one short side is not seen
        seen_end=seen_end,
    )

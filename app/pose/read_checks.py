"""What a pattern's cell read and its outline's edge profiles say against its being a pattern.

A read that gives a valid side (bit 0 white, bit 4 black, a side 1-6) may still be something else:
a label's grey text or barcode, cardboard or the shelf called ink, a box's edge or a label's called
the frame. These are physical facts of the standard's pattern (SPEC §3), checked on the samples the
read already took (`app.pose.estimate.read_cells`: 9 per cell) and on the edge profiles of its
outline (`app.pose.outline.EdgePoints`), each limit set from the right poses' distribution on sweeps
of every shelf set. `app.pose.estimate` asks them in turn and turns a failed one into a refusal.
"""

from __future__ import annotations

import numpy as np

from app.pose.cell_model import MIN_CONTRAST, read_blurred, reading_fits
from app.pose.outline import EdgePoints, blur_from_spread
from app.pose.pattern import sample_spread
from app.pose.vision import CellRead

# A black cell whose darkest sample is lighter than the surround by this share of the paper's rise
# above it is no ink (`ink_lighter_than_surround`). Harsh shelf 70082: a whole light face on a dark
# shelf read as side 6 by its pattern's ink and a band of cardboard, 0.47; of 13,175 patterns posed
# at a box's own pattern on sweeps of every shelf set (2x, every box given: clean 69000-69999 and
# 72000-72499, square 66000-66999, raised 62000-62299, square 1920x1080 63000-63149, harsh
# 53000-53299, 70000-70299 and 71000-71299) at most 0.23 (harsh, blurred ink beside the paper), 0.12
# on sharp ones.
MAX_INK_OVER_SURROUND = 0.4
# On a sharp image (blur up to `app.pose.estimate.BLUR_BIAS_FROM_PX`) every side of an outline has
# the frame's paper inside it, its profiles' peaks this share of the way from the surround to the
# white or more (`side_without_paper`). Clean shelf 69383: the edges of a box and of a label
# outlined together, read as side 6 by the label's paper and the cardboard, 0.11 inside the box's
# edge. On sweeps of clean, square, raised and harsh shelves (2x, every box given: seeds
# 62000-62299, 66000-66999, 69000-69999, 70000-70299, 71000-71299) the 7,994 patterns posed on sharp
# images at a box's own pattern reach 0.34 at least, the one-box sets' black boxes 0.55 (240, seeds
# 100000-100099).
MIN_SIDE_PAPER = 0.2
# Edges that spread wider than this (pixels) are blurred past the pattern's thin frame: at a render
# blur of 0.9 px (a spread of 0.78) a 2 px frame beside a black cell already breaks, and a read by
# the level there is checked against the blurred model of the standard (`refuted_by_the_model`).
BLURRED_FRAME_FROM_PX = 0.75
# A level read under blur of an outline found whole (`refuted_by_the_model`) whose read's own layout
# fits its ink at less than this share of the edges' paper-to-surround contrast is a label's: the
# standard's ink is black, as dark as the darkest surround (a black box: 0.95-1.03 on the one-box sets
# of bench_uncertainty, 901 reads at 320x240-1920x1080 and harsh) and darker than cardboard (1.29 and
# more, 10,586 reads of boxes' own patterns on 4,050 harsh shelves, seeds 200000-200749,
# 500000-500999, 700000-701999, 900000-900299), where a shipping label's barcode read as side 6 fitted
# 0.67 (sweep seed 700853). An inferred rectangle is held to MIN_CONTRAST: its outline is no evidence.
MIN_OUTLINED_CONTRAST = 0.85
# A sharp read (edges spread up to BLURRED_FRAME_FROM_PX, where the blurred model is not asked) whose
# white and black cells lie less than this share of the paper's rise above the surround apart is a
# label's grey marks (`grey_marks`). Clean shelf 73030: a small label's barcode and a box's corner
# outlined together read as side 6, 0.36. On 2x sweeps of every shelf set (every box given: seeds
# 53000-53299, 62000-62299, 63000-63149, 66000-66999, 69000-69999, 70000-71299, 72000-72499) and the
# one-box sets (100000-100099), the 7,601 patterns posed on such images at a box's own pattern lie
# 0.90 apart at least (the one-box sets' black boxes), 1.95 the median.
MIN_SHARP_CELLS_APART = 0.5


def read_mixed_cells(
    read: CellRead, samples: np.ndarray, edges: EdgePoints, cell_px: float
) -> CellRead | None:
    """The mixed cells of a read whose end cells are decided (and differ) as `app.pose.cell_model`
    reads them from the same samples; None when it cannot, or when its reading contradicts any cell
    the samples decided. The decided cells still say which pattern this is and which way it reads:
    a label's text or a face seen at a slant, which the model may fit as well, leaves its end cells
    mixed or the model's reading at odds with them. A cell decided by the model has a margin of 0
    (`quality.cell_margins`)."""
    first, last = read.bits[0], read.bits[-1]
    if first is None or last is None or first == last:
        return None
    got = read_blurred(samples, *_model_view(edges, cell_px))
    if got is None or any(b is not None and b != g for b, g in zip(read.bits, got.bits, strict=True)):
        return None
    lows, highs = samples.min(axis=1).tolist(), samples.max(axis=1).tolist()
    margins = tuple(m if b == g else 0.0 for m, b, g in zip(read.margins, read.bits, got.bits, strict=True))
    levels = tuple(lo if g != 0 else hi for lo, hi, g in zip(lows, highs, got.bits, strict=True))
    return CellRead(got.bits, margins, levels)


def ink_lighter_than_surround(read: CellRead, samples: np.ndarray, edges: EdgePoints) -> float | None:
    """How far above the surround's level a black cell's darkest sample lies, for the lightest black
    cell, in units of the paper's rise above the surround, where that is past MAX_INK_OVER_SURROUND;
    else None. Ink is the darkest thing on a box: as dark as a black box around the paper, darker
    than cardboard, and blur that greys a cell's edge leaves its darkest sample at the ink. An outline
    round a whole light face on a dark shelf has the shelf for its surround, and the cardboard, a
    label or tape inside it may pass for black cells."""
    lows = samples.min(axis=1).tolist()
    darkest = max((lo for b, lo in zip(read.bits, lows, strict=True) if b == 0), default=None)
    if darkest is None:
        return None
    over = (darkest - edges.black) / edges.rise
    return over if over > MAX_INK_OVER_SURROUND else None


def side_without_paper(edges: EdgePoints) -> tuple[int, float] | None:
    """A side of the outline (and its share) along which the profiles' peaks, at the 80th percentile
    of its edge points', rise less than MIN_SIDE_PAPER of the way from the surround to the frame's
    white; None where each side has paper inside it (or the peaks are not known). Every edge of a
    pattern is the edge of its paper frame, a quarter of a cell wide, which a sharp image shows near
    the paper's level even beside a black cell; an outline whose side is a box's edge or a shelf's
    runs along cardboard."""
    if edges.peaks is None:
        return None
    level = edges.black + MIN_SIDE_PAPER * edges.rise
    # The side's k-th lowest peak (k = 80 % of the way through its edge points) is under the level
    # when more than k of them are: counted for the four sides at once, as every sharp read asks.
    seen = edges.valid.sum(axis=1)
    below = (edges.valid & (edges.peaks < level)).sum(axis=1)
    bare = (seen > 0) & (below > (0.8 * (seen - 1)).astype(int))
    if not bare.any():
        return None
    i = int(bare.argmax())
    side = edges.peaks[i][edges.valid[i]]
    k = int(0.8 * (side.size - 1))
    return i, (float(np.partition(side, k)[k]) - edges.black) / edges.rise


def cells_apart(read: CellRead, samples: np.ndarray, edges: EdgePoints) -> float:
    """How far the darkest white cell lies above the lightest black one (their median samples), in
    units of the paper's rise above the surround: the paper-to-ink step, which on a sharp image is
    the whole rise or more (ink as dark as a black box, darker than cardboard)."""
    _, medians = _ordered_cells(samples)
    white = min(m for b, m in zip(read.bits, medians, strict=True) if b == 1)
    black = max(m for b, m in zip(read.bits, medians, strict=True) if b == 0)
    return (white - black) / edges.rise


def grey_marks(read: CellRead, samples: np.ndarray, edges: EdgePoints) -> float | None:
    """How far apart a sharp read's white and black cells lie (`cells_apart`), where that is under
    MIN_SHARP_CELLS_APART: a label's grey marks, not ink on paper; else None."""
    apart = cells_apart(read, samples, edges)
    return apart if apart < MIN_SHARP_CELLS_APART else None


def off_own_levels(read: CellRead, samples: np.ndarray) -> bool:
    """Whether a cell the level called black is lighter at all nine samples than half-way between
    the pattern's darkest and brightest cells (their medians), or one called white darker. The level
    lies half-way from the surround to the paper; on light cardboard a cell at the cardboard's grey,
    neither ink nor paper (a white cell that blur pulled down between black ones, the samples slid off
    a black end blurred into the cardboard), passes for black."""
    ordered, medians = _ordered_cells(samples)
    mid = 0.5 * (min(medians) + max(medians))
    lows, highs = ordered[:, 0].tolist(), ordered[:, -1].tolist()
    return any(
        (bit == 0 and lo > mid) or (bit == 1 and hi <= mid)
        for bit, lo, hi in zip(read.bits, lows, highs, strict=True)
    )


def refuted_by_the_model(
    read: CellRead, samples: np.ndarray, edges: EdgePoints, cell_px: float, inferred: bool
) -> str | None:
    """Why a read whose every cell the level decided is not taken, or None; the model's fits
    (`app.pose.cell_model.reading_fits`) made once for its checks. Blur can decide every cell, and
    wrongly: a white cell pulled under the level at all its samples, or the samples slid off a black
    end blurred into the cardboard. And a label's grey text or barcode may read as cells, its ink far
    fainter against the paper than the standard's black cells; the more so in a rectangle inferred
    from three sides, which has the standard's length whatever it outlines."""
    blurred = edges.blur_px > BLURRED_FRAME_FROM_PX
    if blurred and off_own_levels(read, samples):
        return "a cell lies across its own ink-to-paper mid-level"
    bits = tuple(b for b in read.bits if b is not None)
    fits = reading_fits(samples, bits, *_model_view(edges, cell_px))
    if fits is None:
        return None
    other = fits.better() if blurred else None
    if other is not None:
        return f"side {other.side} fits the blurred samples far better"
    # MIN_CONTRAST, as the model's own reads are held to it. On harsh shelves (bench_uncertainty
    # seeds 200000-200749, 500000-500999, 900000-900299) the 10 patterns posed where no box's pattern
    # was were all inferred rectangles (labels, tape, a blob over a label and a pattern), 8 of them
    # under it (0.58-1.32 where measured); of 371 level-read inferred rectangles at a box's own
    # pattern one was (0.80), and none of the 6,185 patterns posed there was lost. Under a blur past
    # a third of a cell the fit can trade contrast for blur and a pattern's own reading fall under it
    # (tests/test_pose_cell_model.py): such a pattern is not posed, as the model's own reads are not;
    # those shelves' inferred rectangles measure 0.21 cells at most.
    if fits.contrast_share() < (MIN_CONTRAST if inferred else MIN_OUTLINED_CONTRAST):
        return "its ink is as faint as a label's text" + (" (length inferred)" if inferred else "")
    return None


def _ordered_cells(samples: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """Each cell's samples in order (a row per cell), and each cell's median."""
    ordered = np.sort(samples, axis=1)  # nine a row: np.median costs eight times as much here
    return ordered, ordered[:, ordered.shape[1] // 2].tolist()


def _model_view(edges: EdgePoints, cell_px: float) -> tuple[float, float, float, float, float]:
    """What `app.pose.cell_model` needs besides the samples: the blur, the cell size, the samples'
    spacing, and the surround's level and the paper's rise above it, as the edge profiles measured
    them."""
    return (
        blur_from_spread(edges.blur_px),
        cell_px,
        sample_spread(cell_px),
        edges.black,
        edges.rise,
    )

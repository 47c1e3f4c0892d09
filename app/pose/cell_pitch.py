"""The pattern's length from the pitch of its cells: where the outline's size cannot be trusted.

Under heavy blur the pattern's outline is biased outward by its thin white frame (c/4 wide), by an
amount that depends on the blur, the ink's and the cardboard's grey and the frame's width in pixels;
corrected on average, it still leaves the size off by a few tenths of a pixel a side, all four alike,
and the height from the size off by tens of millimetres. Inside the pattern nothing is thin: the cells
are c wide, several blur widths at any blur that still lets them be read, so the steps between a
white and a black cell sit where the standard puts them, and so does the outer end beside bit 0
(always white: the frame and a whole cell of paper). Their spacing measures the cell, c, on the
outline's plane without the frame's bias.

Along the pattern's middle (three lines a quarter of a cell apart, averaged) each of these steps is
found as the centre of the grey level's rise or fall near where the outline puts it; the positions
against the standard's (in cells) give, by weighted least squares, the cell's length on the plane and
its standard uncertainty (STEP_SIGMA_PX a step, OUTER_END_SIGMA_PX at the outer end, both growing with
the blur). Measured on harsh training shelves (seeds 1900000-1900299, 881 visible up faces): the
heights from the pitch are off by 2.3 mm median and 6.8 mm at the 90th percentile, where those from
the outline were off by 5.3 and 23.5 mm.

The same fit places the pattern's centre along its length (the standard's centre, midway between
the outer ends, lies at the intercept): on those faces 0.06 mm off median and 0.25 mm at the 95th
percentile (on the plane Z = 0), where the outline's centre, pulled toward the black end by the thin
frame there, was off by 0.27 and 0.80 mm (by 3.2 mm median where the black end was not seen at all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.pose.calibration import Calibration
from app.pose.outline import Rectangle, Window
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS

# A step's position: standard uncertainty in pixels per pixel of fall spread, between two cells and at
# the outer end (whose surround, cardboard with its shading, labels or tape near it, is not the
# standard's). Measured on harsh training shelves (seeds 1900000-1900299, 846 faces, against the
# true pitch): 0.08 and 0.16 robust, 0.10 and 0.20 with the tails.
STEP_SIGMA_PX = 0.1
OUTER_END_SIGMA_PX = 0.2
# The errors' tails are longer than a normal's: on a fresh harsh sweep (seeds 1300000-1300999) the
# heights reported as measured were inside their 95 % bound 91.5 % of the time with the sigma above,
# and a box's own fit fell beyond the 3-sigma snap tolerance often enough (12 of 3,001 faces) that
# a hidden box of the right size took its pattern once. Scaled by this they are inside 97.9 %, and
# no box was lost that way. A pattern with two steps (sides 4 and 6: one change between cells) has
# no scatter to judge them by; the measured tail there is longer again (99th percentile 3.6 sigma,
# against 3.0 with four steps).
TAIL_SCALE = 1.3
TWO_STEPS_SCALE = 1.2
ACROSS_CELLS = (-0.25, 0.0, 0.25)  # the lines sampled, across the cells' middle
SEARCH_CELLS = 0.6  # how far from where the outline puts a step it is looked for
STEP_PX = 1.0  # sampling step along the pattern, pixels (at most a tenth of a cell)
# A step's change of grey, as a share of the profile's range (ink to paper): between cells, and at the
# outer end, where the cardboard beside it may be nearly as light as the paper.
MIN_STEP = 0.3
MIN_OUTER_STEP = 0.1
_FLOOR = 0.1  # share of a step's largest rise left out of its centre (noise between the steps)
_ROUNDS = 3  # the search window follows the step's centre this many times

_OUTER_END = -PATTERN_LONG_CELLS / 2  # the outer end beside bit 0, cells along the reading direction


@dataclass(frozen=True)
class CellPitch:
    """The pattern's length on the outline's plane from its cells' pitch, and that length's relative
    standard uncertainty; where the cells put the pattern's centre, as a shift along the outline's u
    from the outline's centre (plane units), and that shift's standard uncertainty."""

    length: float
    rel_sigma: float
    steps: int
    centre_shift: float = 0.0
    centre_sigma: float = 0.0


def _steps(bits: tuple[int, ...]) -> list[tuple[float, float]]:
    """(position along the reading direction in cells from the pattern's centre, +1 for a rise or -1
    for a fall along it) of the outer end beside bit 0 and of each change between cells."""
    steps = [(_OUTER_END, 1.0)]
    first = -(len(bits) / 2)  # bit 0's near border
    for k in range(1, len(bits)):
        if bits[k] != bits[k - 1]:
            steps.append((first + k, 1.0 if bits[k] == 1 else -1.0))
    return steps


def cell_pitch(
    window: Window,
    rect: Rectangle,
    calibration: Calibration,
    z: float,
    bits: tuple[int, ...],
    reversed_: bool,
    spread_px: float,
    pattern_px: float,
) -> CellPitch | None:
    """The pitch of the cells of the pattern read as `bits` (bit 0 first) on `rect`, a rectangle on
    the plane Z = z whose u runs from bit 4 to bit 0 when `reversed_`, about `pattern_px` pixels
    long; None when a step shows no rise or fall where it should."""
    steps = _steps(bits)
    cell_px = pattern_px / PATTERN_LONG_CELLS
    if cell_px < 2.0:
        return None
    step = min(STEP_PX / cell_px, 0.1)
    r = np.arange(steps[0][0] - SEARCH_CELLS - 0.2, steps[-1][0] + SEARCH_CELLS + 0.2 + step / 2, step)
    pts = np.empty((len(ACROSS_CELLS), len(r), 2))
    pts[..., 0] = -r if reversed_ else r
    pts[..., 1] = np.array(ACROSS_CELLS)[:, None]
    model = rect.model_to_plane(PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS)
    raw = calibration.plane_to_raw(pts.reshape(-1, 2), z, pre=model)
    if window.frame is not None:
        # The samples reach past the blob's window (the outer end's surround): read the frame itself,
        # whose 8-bit levels the three lines' mean smooths, rather than copy a larger window to floats.
        image, at = window.frame, raw.astype(np.float32).reshape(1, -1, 2)
    else:
        image, at = window.image, (raw - (window.x0, window.y0)).astype(np.float32).reshape(1, -1, 2)
    vals = cv2.remap(image, at, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    profile = vals.reshape(len(ACROSS_CELLS), -1).mean(axis=0, dtype=np.float64)
    mid = (r[:-1] + r[1:]) / 2
    # Every step at once, a row each: its rise or fall along the reading direction, sign-corrected.
    q = np.array([s for s, _ in steps])
    signed = np.array([sign for _, sign in steps])[:, None] * np.diff(profile)[None, :]
    c = q.copy()
    for _ in range(_ROUNDS):  # the window follows each step's centre
        near = np.where(np.abs(mid[None, :] - c[:, None]) <= SEARCH_CELLS, signed, 0.0)
        g = np.maximum(near - _FLOOR * near.max(axis=1, keepdims=True), 0.0)
        total = g.sum(axis=1)
        if not (total > 0).all():
            return None
        c = (g @ mid) / total
    span = float(profile.max() - profile.min())
    least = np.full(len(steps), MIN_STEP * span)
    least[0] = MIN_OUTER_STEP * span
    if (near.sum(axis=1) < least).any():
        return None  # no change of grey there worth the name: not this pattern's cells
    # Weighted least squares of the found positions (outline cells) on the standard's: p = a + s q.
    p = c
    per_px = max(spread_px, 0.5) / cell_px  # a pixel per pixel of spread, in outline cells
    sigma = np.full(len(steps), STEP_SIGMA_PX * per_px)
    sigma[0] = OUTER_END_SIGMA_PX * per_px
    w = 1.0 / (sigma * sigma)
    qc = q - float(w @ q) / float(w.sum())
    sqq = float(w @ (qc * qc))
    scale = float(w @ (qc * p)) / sqq  # outline cells per standard cell
    if not 0.5 < scale < 1.5:
        return None
    w_sum = float(w.sum())
    q_mean = float(w @ q) / w_sum
    a = float(w @ p) / w_sum - scale * q_mean  # where the standard's centre (q = 0) lies
    # The intercept's variance: the weighted mean's, plus the slope's carried from the steps' mean to
    # q = 0 (cells of the outline).
    var_a = 1.0 / w_sum + q_mean * q_mean / sqq
    widen = TAIL_SCALE
    if len(steps) > 2:
        # Steps that disagree with one pitch more than their sigmas allow (a label's edge, tape, JPEG
        # blocks) widen it by their scatter (the Birge ratio).
        res = p - (a + scale * q)
        widen *= max(1.0, math.sqrt(float(w @ (res * res)) / (len(steps) - 2)))
    else:
        widen *= TWO_STEPS_SCALE
    cell = rect.length / PATTERN_LONG_CELLS  # an outline cell in plane units
    return CellPitch(
        rect.length * scale,
        widen / math.sqrt(sqq) / scale,
        len(steps),
        (-a if reversed_ else a) * cell,
        widen * math.sqrt(var_a) * cell,
    )

"""Reading a pattern's cells when blur has mixed them: the samples against a blurred model of each side.

The thesis' reading (SPEC §4 step 6, `app.pose.estimate.classify_cells`) calls a cell 1 when all
nine of its samples are above the level, 0 when all are below, else invalid. Under heavy blur (harsh
light, a soft lens) a white cell between two black ones never rises above the level at the samples
next to its neighbours, and a frame that is plainly readable by eye is dropped as unreadable.

Here the same 45 samples are compared with what each of the twelve readings (six sides, two
directions) would give them: the standard's layout (SPEC §3: paper 5.5c x 1.5c, black cells of c,
cardboard around) blurred by the edges' measured Gaussian blur, with the paper and ink levels fitted by
least squares and the cardboard at the level the edge profiles measured outside the frame. The best
reading is taken only when it fits the samples closely and every other reading fits them clearly
worse (`MIN_MARGIN`, in units of the best fit's own residual variance); otherwise the pattern stays
unreadable. The thresholds were set on harsh renders so that no reading there was wrong, and checked
on others (README "Cells that blur mixes"). Pure: arrays in, a reading or None out.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from app.pose.pattern import (
    CELL_OFFSETS,
    FRAME_CELLS,
    PATTERN_LONG_CELLS,
    PATTERN_SHORT_CELLS,
    SAMPLE_STEPS,
    side_bits,
)

# Another reading must leave at least this many times the best fit's residual variance of squared
# residual more, and the best fit must be this close. The variance includes the model's own misfit
# (perspective, JPEG, the outline's error), so the margin is set on renders, not from a chi-square
# table: on harsh shelves (tests/shelf_render.py, seeds 50000-50099, 52000-52299, 53000-53299) the
# 119 right readings had margins of 31, 98 and 135 up to 5,000 and a residual RMS of at most 0.073
# of the contrast; the four wrong ones margins of 0.3-10 or an RMS of 0.14-0.22.
MIN_MARGIN = 50.0
MAX_RMS = 0.08  # the best fit's residual RMS, as a share of its paper-to-ink contrast
# The fitted paper-to-ink contrast, at least this share of the edges' paper-to-surround one (right
# readings: 1.7 and more; a label's grey text, 0.1-0.7).
MIN_CONTRAST = 1.5
# A reading whose every cell the level decided is rejected when another fits the samples better by
# this many of the best fit's residual variances (`ReadingFits.better`). Set on harsh shelves' training
# seeds (900000-900599, 910000-911499): the four such misreads there exceeded it by 55-207, and none
# of the 5,853 right readings there (nor of 994 on clean shelves) had a close-fitting other reading
# better by even 10.
MIN_EXCESS = 20.0
# The twelve readings, as the cells' colours along the pattern's fitted direction u (cell at -2c
# first): each side forward (bit 0 first) and reversed.
READINGS: tuple[tuple[int, tuple[int, ...], bool], ...] = tuple(
    (side, bits if not rev else bits[::-1], rev)
    for side in range(1, 7)
    for bits in [side_bits(side)]
    for rev in (False, True)
)
# Nuisances, over which each reading takes its best fit: where the samples sit along the pattern
# (the outline is read before its thin frame's blur bias is known, `app.pose.estimate`, and at the
# black end that bias moves it by up to a quarter of a cell), how wide the blur is (the fall spread
# gives it to about a fifth), and how long the pattern is (a blurred-away end leaves its length
# inferred from its width, `app.pose.blurred`).
SHIFTS = tuple(np.round(np.arange(-0.4, 0.401, 0.05), 3).tolist())  # cells, along u
BLUR_FACTORS = (0.8, 1.0, 1.25, 1.5)
SCALES = (0.92, 1.0, 1.08)


@dataclass(frozen=True)
class ModelRead:
    """The reading the samples fit best: cells' colours along u, its side, whether it runs against u,
    how much worse the next best fits (squared residual over the best fit's residual variance), and
    the best fit's residual RMS as a share of its contrast, and that paper-to-ink contrast as a share
    of the edges' paper-to-surround one."""

    bits: tuple[int, ...]
    side: int
    reversed: bool
    margin: float
    rms: float
    contrast: float


def _erf(z: np.ndarray) -> np.ndarray:
    """The error function to 1.5e-7 (Abramowitz and Stegun 7.1.26), on whole arrays."""
    a = np.abs(z)
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    return np.sign(z) * (1.0 - poly * np.exp(-a * a))


def _interval(x: np.ndarray, lo: float, hi: float, sigma: np.ndarray) -> np.ndarray:
    """How much of [lo, hi] a Gaussian of `sigma` about each x covers."""
    s = sigma * math.sqrt(2.0)
    return 0.5 * (_erf((hi - x) / s) - _erf((lo - x) / s))


@dataclass(frozen=True)
class _Design:
    """The model's layout for one blur and sample spacing, over every nuisance n: each sample's share
    of the paper (frame and cells alike) and of each cell (`basis`, N x 6 x 45). A reading's ink is
    the sum of its black cells' shares and its paper the rest, so that every least-squares fit of the
    twelve readings follows from these six rows (N x R arrays below: per nuisance and reading)."""

    basis: np.ndarray  # N x 6 x 45
    inverse: tuple[np.ndarray, np.ndarray, np.ndarray]  # the normal equations' inverse (ii, ip, pp)
    singular: np.ndarray  # layouts that cannot tell ink from paper
    ink_card: np.ndarray  # each reading's ink against the cardboard's share
    paper_card: np.ndarray  # ... its paper against it
    card_card: np.ndarray  # N: the cardboard's share against itself


_BLACK = np.array([[bit == 0 for bit in bits] for _, bits, _ in READINGS], float).T  # 5 x R
_CACHE: OrderedDict[tuple[float, float], _Design] = OrderedDict()
_CACHE_SIZE = 32  # layouts kept, the least recently used dropped: about 0.5 MB each
_CACHE_LOCK = threading.Lock()


def _design(sigma_cells: float, spread: float) -> _Design:
    """The model's layout for a blur of `sigma_cells` and the samples `spread` cells about each
    cell's centre, over every nuisance; cached by both rounded (a blur to 1/32 of a cell): the
    patterns of one camera share a few."""
    key = (round(sigma_cells * 32) / 32, round(spread * 64) / 64)
    with _CACHE_LOCK:  # the service's pose and upload workers are threads
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
    sigma0, step = max(key[0], 1e-3), key[1]
    half_l, half_s = PATTERN_LONG_CELLS / 2, PATTERN_SHORT_CELLS / 2
    inner = half_s - FRAME_CELLS
    shift, factor, scale = (
        np.array(v, float).ravel() for v in np.meshgrid(SHIFTS, BLUR_FACTORS, SCALES, indexing="ij")
    )
    sigma = (sigma0 * factor)[:, None]  # N x 1
    # The layout is a product of a profile along the pattern and one across it, and the samples a
    # grid of 15 places along by 3 across (`SAMPLE_STEPS`, along-major as the cells are sampled): each
    # profile is evaluated on its own axis only.
    along = np.array([c + a * step for c in CELL_OFFSETS for a in SAMPLE_STEPS])[None, :] / scale[:, None]
    x = along + shift[:, None]  # N x 15
    y = np.array([b * step for b in SAMPLE_STEPS])[None, :]  # 1 x 3

    def grid(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:  # N x 15, N x 3 -> N x 45, as sampled
        return (xs[:, :, None] * ys[:, None, :]).reshape(len(xs), -1)

    paper_all = grid(_interval(x, -half_l, half_l, sigma), _interval(y, -half_s, half_s, sigma))
    across = _interval(y, -inner, inner, sigma)
    cells = [grid(_interval(x, c - 0.5, c + 0.5, sigma), across) for c in CELL_OFFSETS]
    basis = np.stack([paper_all, *cells], axis=1)
    card = 1.0 - paper_all
    gram = basis @ basis.transpose(0, 2, 1)  # N x 6 x 6
    n = len(basis)
    # Per reading, ink·ink = B'·G_cells·B, ink·paper_all = B'·g, with B its black cells.
    ink_ink = gram[:, 1:, 1:].reshape(n, 25) @ np.einsum("kr,lr->klr", _BLACK, _BLACK).reshape(25, -1)
    ink_all = gram[:, 0, 1:] @ _BLACK
    ink_paper = ink_all - ink_ink
    paper_paper = gram[:, 0, 0][:, None] - 2.0 * ink_all + ink_ink
    det = ink_ink * paper_paper - ink_paper * ink_paper
    singular = np.abs(det) <= 1e-12
    det = np.where(singular, 1.0, det)
    by_card = (basis @ card[:, :, None])[:, :, 0]  # N x 6
    ink_card = by_card[:, 1:] @ _BLACK
    hit = _Design(
        basis,
        (paper_paper / det, -ink_paper / det, ink_ink / det),
        singular,
        ink_card,
        by_card[:, :1] - ink_card,
        (card * card).sum(axis=1),
    )
    with _CACHE_LOCK:
        _CACHE[key] = hit
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return hit


def _fit_readings(
    v: np.ndarray, blur_px: float, cell_px: float, spread: float, surround: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each reading's best squared residual over the nuisances and its fitted paper-to-ink contrast
    there (two arrays of R), for 45 finite samples `v`."""
    d = _design(blur_px / cell_px, spread)
    k = float(surround)
    # Per nuisance and reading, least squares of (ink, paper) on the samples less the cardboard's
    # part: X'y from the six basis rows' products with the samples, the residual y'y - b'X'y.
    by = d.basis @ v  # N x 6
    ink_v = by[:, 1:] @ _BLACK
    x_ink = ink_v - k * d.ink_card
    x_paper = by[:, :1] - ink_v - k * d.paper_card
    inv_ii, inv_ip, inv_pp = d.inverse
    ink = inv_ii * x_ink + inv_ip * x_paper
    paper = inv_ip * x_ink + inv_pp * x_paper
    card_v = float(v.sum()) - by[:, 0]  # the cardboard's share is 1 less the paper's
    yy = (float(v @ v) - 2.0 * k * card_v + k * k * d.card_card)[:, None]
    rss_all = np.maximum(yy - ink * x_ink - paper * x_paper, 0.0)  # N x R
    rss_all[d.singular] = np.inf
    at = rss_all.argmin(axis=0)
    columns = np.arange(len(READINGS))
    return rss_all[at, columns], paper[at, columns] - ink[at, columns]


def _samples(samples: np.ndarray, blur_px: float, cell_px: float) -> np.ndarray | None:
    v = np.asarray(samples, float).reshape(-1)  # 45
    # A sample off the frame (NaN) would make every fit's residual NaN, and NaN fails no threshold.
    if cell_px <= 0 or blur_px <= 0 or not np.isfinite(v).all():
        return None
    return v


_SAMPLES = 45  # 5 cells x 9


def _variance(rss: float, contrast: float) -> float:
    """The best fit's residual variance per sample, floored at 1 % of its contrast (an exact fit)."""
    return max(rss / (_SAMPLES - 2), (0.01 * contrast) ** 2)


def _close_fit(rss: float, contrast: float, edge_contrast: float) -> tuple[float, float] | None:
    """(residual RMS as a share of the fit's paper-to-ink contrast, that contrast as a share of the
    edges' one) for a fit close enough to take (`MAX_RMS`, `MIN_CONTRAST`); else None."""
    share = contrast / max(edge_contrast, 1e-6)
    if contrast <= 1e-6 or share < MIN_CONTRAST:
        return None
    rms = math.sqrt(rss / (_SAMPLES - 2)) / contrast
    return None if rms > MAX_RMS else (rms, share)


def _taken(
    rss: np.ndarray, contrasts: np.ndarray, best: int, rival: int, edge_contrast: float, minimum: float
) -> ModelRead | None:
    """Reading `best` (of `_fit_readings`' arrays) when it fits closely (`_close_fit`) and better
    than reading `rival` by at least `minimum` of its residual variance (its `margin`); else None."""
    contrast = float(contrasts[best])
    close = _close_fit(float(rss[best]), contrast, edge_contrast)
    if close is None:
        return None
    margin = (float(rss[rival]) - float(rss[best])) / _variance(float(rss[best]), contrast)
    if margin < minimum:
        return None
    side, bits, rev = READINGS[best]
    return ModelRead(bits, side, rev, margin, *close)


def read_blurred(
    samples: np.ndarray, blur_px: float, cell_px: float, spread: float, surround: float, edge_contrast: float
) -> ModelRead | None:
    """The reading of a pattern's 45 cell samples (5 cells x 9, as `app.pose.estimate.read_cells`
    takes them, `spread` cells apart) under a Gaussian blur of `blur_px` pixels with cells of
    `cell_px`; `surround` is the level outside the frame and `edge_contrast` the paper's rise above
    it, as the edge profiles measured them. None unless one reading fits clearly best."""
    v = _samples(samples, blur_px, cell_px)
    if v is None:
        return None
    rss, contrasts = _fit_readings(v, blur_px, cell_px, spread, surround)
    order = np.argsort(rss)
    return _taken(rss, contrasts, int(order[0]), int(order[1]), edge_contrast, MIN_MARGIN)


@dataclass(frozen=True)
class ReadingFits:
    """Every reading's best fit to one pattern's samples (`_fit_readings`), which of them its cells
    read (`own`), and the edges' paper-to-surround contrast the fits are judged against: fitted once
    for the checks of a read whose every cell the level decided."""

    rss: np.ndarray
    contrasts: np.ndarray
    own: int
    edge_contrast: float

    def better(self) -> ModelRead | None:
        """Another reading that fits the samples closely (`MAX_RMS`, `MIN_CONTRAST`, as `read_blurred`
        asks) and better than the cells' own by at least `MIN_EXCESS` of its residual variance; None
        when there is none. Blur can pull a white cell between two black ones under the level at all
        nine of its samples, so that the thesis' rule decides every cell and reads another side (on
        harsh shelves: the top, 1 1 0 1 0, as the left, 1 1 0 0 0); the blurred layout of the true
        side still fits those samples far better. The returned reading's `margin` is that excess."""
        best = int(np.argmin(self.rss))
        if best == self.own:
            return None
        return _taken(self.rss, self.contrasts, best, self.own, self.edge_contrast, MIN_EXCESS)

    def contrast_share(self) -> float:
        """The paper-to-ink contrast the cells' own reading fits, as a share of the edges'
        paper-to-surround one (what `MIN_CONTRAST` bounds)."""
        return float(self.contrasts[self.own]) / max(self.edge_contrast, 1e-6)


def reading_fits(
    samples: np.ndarray,
    bits: tuple[int, ...],
    blur_px: float,
    cell_px: float,
    spread: float,
    surround: float,
    edge_contrast: float,
) -> ReadingFits | None:
    """Every reading fitted to a pattern's 45 cell samples as `read_blurred` fits them, `bits` (the
    cells' colours along u, every cell decided) its own; None where a sample is off the frame or
    `bits` are no side's."""
    v = _samples(samples, blur_px, cell_px)
    own = next((i for i, (_, b, _) in enumerate(READINGS) if b == tuple(bits)), None)
    if v is None or own is None:
        return None
    rss, contrasts = _fit_readings(v, blur_px, cell_px, spread, surround)
    return ReadingFits(rss, contrasts, own, edge_contrast)

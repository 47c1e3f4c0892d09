"""The blurred-cell reader (app.pose.cell_model): samples of patterns drawn here from SPEC §3's literal
geometry (5 cells of c, a frame of c/4, bit 0 white at -2c, bit 4 black at +2c), blurred by OpenCV,
then sampled where app.pose.estimate samples the cells; and one harsh shelf render where the thesis'
reading leaves a cell mixed."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.pose.calibration import calibration_from_dict
from app.pose.cell_model import MIN_CONTRAST, read_blurred, reading_fits
from app.pose.dims import Dims
from app.pose.estimate import analyse_frame, classify_cells
from app.pose.outline import EdgePoints, Window
from app.pose.read_checks import off_own_levels, read_mixed_cells
from app.pose.rotation import rotation_angle_deg
from app.pose.vision import CellRead

sys.path.insert(0, str(Path(__file__).parent))
import shelf_render

PX = 40  # raster pixels per cell
MARGIN_CELLS = 2  # cardboard around the pattern, in cells


def side_bits(side: int) -> tuple[int, ...]:
    return (1, (side >> 2) & 1, (side >> 1) & 1, side & 1, 0)  # SPEC §3, eq. 7.1


def raster(side: int, reversed_: bool, paper: float, ink: float, card: float) -> np.ndarray:
    """The pattern along +x (bit 0 at the left unless reversed), cardboard around it."""
    w, h = int((5.5 + 2 * MARGIN_CELLS) * PX), int((1.5 + 2 * MARGIN_CELLS) * PX)
    img = np.full((h, w), card, np.float32)
    x0, y0 = MARGIN_CELLS * PX, MARGIN_CELLS * PX
    img[y0 : y0 + int(1.5 * PX), x0 : x0 + int(5.5 * PX)] = paper
    bits = side_bits(side)[::-1] if reversed_ else side_bits(side)
    for k, bit in enumerate(bits):
        if bit == 0:
            cx = x0 + PX // 4 + k * PX
            img[y0 + PX // 4 : y0 + PX // 4 + PX, cx : cx + PX] = ink
    return img


def samples(img: np.ndarray, spread: float, shift: float = 0.0) -> np.ndarray:
    """The 5 x 9 samples at each cell's centre and its 8 neighbours `spread` cells away (along x
    first, as app.pose.estimate takes them), the whole grid moved `shift` cells along x."""
    h, w = img.shape
    cx, cy = (w - 1) / 2, (h - 1) / 2
    pts = [
        (cx + ((k - 2) + a * spread + shift) * PX, cy + b * spread * PX)
        for k in range(5)
        for a in (-1, 0, 1)
        for b in (-1, 0, 1)
    ]
    xy = np.array(pts, np.float32).reshape(1, -1, 2)
    return cv2.remap(img, xy, None, cv2.INTER_LINEAR).reshape(5, 9).astype(float)


def blurred(img: np.ndarray, sigma_cells: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), sigma_cells * PX)


@pytest.mark.parametrize("side", range(1, 7))
@pytest.mark.parametrize("reversed_", [False, True])
def test_reads_every_side_both_ways_under_heavy_blur(side: int, reversed_: bool) -> None:
    img = blurred(raster(side, reversed_, paper=200, ink=40, card=120), 0.3)
    got = read_blurred(samples(img, 0.15, shift=0.2), 0.3 * 8.0, 8.0, 0.15, 120, 80)
    assert got is not None
    assert (got.side, got.reversed) == (side, reversed_)


def test_the_blur_it_reads_through_mixes_cells_for_the_thesis_rule() -> None:
    """The regime of the test above: at a blur of 0.3 cells, shifted by 0.2, the all-or-nothing rule
    at the pipeline's level (half-way from the surround to the paper, `_pose_pinhole`) leaves a cell
    of most sides mixed or misread."""
    mixed = 0
    for side in range(1, 7):
        s = samples(blurred(raster(side, False, 200, 40, 120), 0.3), 0.15, shift=0.2)
        read = classify_cells(s, 160.0, 80.0)
        mixed += read.bits != side_bits(side)
    assert mixed >= 4


@dataclass(frozen=True)
class Render:
    """One pattern drawn, blurred (`sigma` cells), sampled `shift` cells off and made noisy."""

    side: int
    reversed_: bool
    sigma: float
    shift: float
    paper: float
    ink: float
    card_share: float  # the cardboard's grey, as a share of the way from the ink to the paper
    noise: float
    seed: int

    @property
    def card(self) -> float:
        return self.ink + self.card_share * (self.paper - self.ink)

    def samples(self) -> np.ndarray:
        img = raster(self.side, self.reversed_, self.paper, self.ink, self.card)
        s = samples(blurred(img, self.sigma), 0.15, self.shift)
        return s + np.random.default_rng(self.seed).normal(0.0, self.noise, s.shape)


def renders(
    max_sigma: float, card_share: tuple[float, float], noise: st.SearchStrategy[float]
) -> st.SearchStrategy[Render]:
    """Renders of any side either way, any shift within 0.3 cells, paper at 120-240 and ink at 5-80."""
    return st.builds(
        Render,
        side=st.integers(1, 6),
        reversed_=st.booleans(),
        sigma=st.floats(0.05, max_sigma),
        shift=st.floats(-0.3, 0.3),
        paper=st.floats(120, 240),
        ink=st.floats(5, 80),
        card_share=st.floats(*card_share),
        noise=noise,
        seed=st.integers(0, 2**31 - 1),
    )


# Blur up to 0.6 cells, noise up to 20 grey levels.
RENDERS = renders(0.6, (0.2, 0.8), st.floats(0.0, 20.0))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(r=RENDERS)
def test_never_a_wrong_reading(r: Render) -> None:
    """Whatever the render: the right side and direction, or nothing."""
    got = read_blurred(r.samples(), r.sigma * 8.0, 8.0, 0.15, r.card, r.paper - r.card)
    if got is not None:
        assert (got.side, got.reversed) == (r.side, r.reversed_)


def test_no_pattern_no_reading() -> None:
    rng = np.random.default_rng(3)
    assert read_blurred(np.full((5, 9), 150.0), 1.5, 8.0, 0.15, 100, 60) is None  # flat paper
    assert read_blurred(rng.uniform(40, 200, (5, 9)), 1.5, 8.0, 0.15, 100, 60) is None  # noise
    # A label's grey text: stripes of a tenth of the paper-to-surround contrast.
    text = 200.0 - 10.0 * (np.arange(45).reshape(5, 9) % 2)
    assert read_blurred(text, 1.5, 8.0, 0.15, 100, 100) is None


# Ink well below kraft cardboard, blur up to 0.3 cells, noise up to 0.15 of the paper's rise above
# the cardboard.
CLEAR_RENDERS = st.tuples(renders(0.3, (0.5, 0.8), st.just(0.0)), st.floats(0.0, 0.15)).map(
    lambda t: replace(t[0], noise=t[1] * (t[0].paper - t[0].card))
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(r=CLEAR_RENDERS)
def test_a_pattern_s_own_reading_has_the_standard_s_contrast(r: Render) -> None:
    """Ink well below kraft cardboard (here at least half of the way from the ink to the paper): its
    own reading fits a paper-to-ink contrast near 1 / (1 - card_share) of the edges' one (2 and more),
    above MIN_CONTRAST whatever the shift, under a blur of up to 0.3 cells (the
    harsh shelves' rectangles inferred from three sides measure 0.21 at most) and noise of up to 0.15
    of the paper's rise above the cardboard (1.67 at least on 15,000 such renders). Past a third of a
    cell the fit can trade contrast for blur and fall under it (1.22 at 0.55 cells); so can noise:
    with the cardboard 45 % of the way up and noise at 0.2 of that rise (12 grey levels on 61), 1.4988.
    Such a pattern is not posed: a miss, never a wrong side."""
    bits = side_bits(r.side)[::-1] if r.reversed_ else side_bits(r.side)
    fits = reading_fits(r.samples(), bits, r.sigma * 8.0, 8.0, 0.15, r.card, r.paper - r.card)
    assert fits is not None and fits.contrast_share() >= MIN_CONTRAST


@pytest.mark.parametrize("side", [1, 3, 6])
def test_a_label_s_grey_marks_are_fainter_than_the_standard_s_ink(side: int) -> None:
    """The standard's layout in grey (a label's text or barcode, lighter than the cardboard): its
    reading fits, but with a contrast under MIN_CONTRAST; the same layout in ink passes."""
    paper, card = 210.0, 130.0
    for ink, faint in ((paper - 0.7 * (paper - card), True), (30.0, False)):
        s = samples(blurred(raster(side, False, paper, ink, card), 0.4), 0.15)
        fits = reading_fits(s, side_bits(side), 0.4 * 8.0, 8.0, 0.15, card, paper - card)
        assert fits is not None
        share = fits.contrast_share()
        assert (share < MIN_CONTRAST) == faint, (ink, share)
    assert reading_fits(np.full((5, 9), math.nan), side_bits(side), 3.2, 8.0, 0.15, card, 80.0) is None


def _edges(black: float, white: float, blur_px: float) -> EdgePoints:
    return EdgePoints(np.zeros((4, 2, 2)), np.ones((4, 2), bool), black, white, [1.0] * 4, blur_px)


def test_only_mixed_cells_between_decided_ends_are_resolved() -> None:
    """Side 5 forward, (1, 1, 0, 1, 0) along u, with bit 1 mixed: resolved. The end cells undecided,
    or a decided cell the model reads otherwise: nothing (a label's text or a face at a slant leaves
    its ends mixed or its decided cells at odds with any pattern)."""
    img = blurred(raster(5, False, 200, 40, 120), 0.3)
    s = samples(img, 0.15, shift=0.2)
    # spread 1.1 px measures a blur of about 0.3 cells of 8 px (outline.blur_from_spread)
    edges = _edges(120.0, 200.0, 1.7)
    one_mixed = CellRead((1, None, 0, 1, 0), (0.3, 0.0, 0.3, 0.3, 0.3), ())
    got = read_mixed_cells(one_mixed, s, edges, 8.0)
    assert got is not None and got.bits == (1, 1, 0, 1, 0)
    assert got.margins[1] == 0.0 and got.margins[0] == 0.3
    assert read_mixed_cells(CellRead((None, None, 0, 1, 0), (0.0,) * 5, ()), s, edges, 8.0) is None
    assert read_mixed_cells(CellRead((1, None, 1, 1, 0), (0.0,) * 5, ()), s, edges, 8.0) is None
    assert read_mixed_cells(CellRead((1, None, 0, 1, 1), (0.0,) * 5, ()), s, edges, 8.0) is None


def test_a_harsh_shelf_pattern_the_thesis_rule_leaves_mixed_is_posed() -> None:
    """tests/shelf_render seed 51000 (harsh): box 3's pattern (side 5), blurred past its frame, reads
    (0, None, 0, 1, 1) by the all-or-nothing rule; the model resolves the isolated white cell."""
    scene = shelf_render.shelf_scene(51000, (640, 480), harsh=True)
    image = shelf_render.render(scene)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    dims = [Dims(*b.dims) for b in scene.boxes]
    analysis = analyse_frame(image, cal, dims)
    box = scene.boxes[3]
    assert box.side_up == 5 and shelf_render.fully_visible(scene, 3)
    near = [d for d in analysis.detections if shelf_render.at_own_pattern(scene, 3, d.image_px, 10.0)]
    assert [d.side for d in near] == [5]
    det = near[0]
    assert 0.0 in det.quality["cell_margins"]  # one cell decided by the model
    fit = next(f for f in det.fits if dims[f.dims_index] == dims[3])
    assert float(np.linalg.norm(fit.P - box.P)) < 3.0
    assert rotation_angle_deg(fit.R, box.R) < 2.0


def test_a_white_cell_blurred_under_the_level_is_caught() -> None:
    """Side 5 (1 1 0 1 0) at a blur of half a cell: all nine samples of bit 3, the white cell between
    two black ones, fall under the pipeline's level, every cell is decided and the rule reads side 4
    (1 1 0 0 0); the blurred layout of side 5 fits the same samples far better."""
    s = samples(blurred(raster(5, False, 200, 40, 120), 0.5), 0.15)
    read = classify_cells(s, 160.0, 80.0)
    assert read.bits == (1, 1, 0, 0, 0)
    fits = reading_fits(s, read.bits, 0.5 * 8.0, 8.0, 0.15, 120, 80)
    got = fits.better() if fits is not None else None
    assert got is not None and (got.side, got.reversed) == (5, False)
    # A sample off the frame (NaN) gives no verdict at all.
    s[0, 0] = math.nan
    assert reading_fits(s, read.bits, 0.5 * 8.0, 8.0, 0.15, 120, 80) is None
    assert read_blurred(s, 0.5 * 8.0, 8.0, 0.15, 120, 80) is None


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(r=RENDERS)
def test_a_right_reading_is_never_overruled(r: Render) -> None:
    """The check only ever rejects: given the true cells, no other reading fits better enough."""
    bits = side_bits(r.side)[::-1] if r.reversed_ else side_bits(r.side)
    fits = reading_fits(r.samples(), bits, r.sigma * 8.0, 8.0, 0.15, r.card, r.paper - r.card)
    assert fits is not None and fits.better() is None


def _near(scene: shelf_render.Scene, index: int, detections: list) -> list:
    return [d for d in detections if shelf_render.at_own_pattern(scene, index, d.image_px, 0.02 * 640)]


@pytest.mark.parametrize(("seed", "index"), [(1_300_011, 1), (1_301_844, 2)])
def test_harsh_shelf_misreads_of_the_top_as_the_left_are_rejected(seed: int, index: int) -> None:
    """Harsh shelves (sweep seeds of bench_uncertainty, 1x supersampling) where every cell of a top
    face's pattern (side 5) is decided and read as side 4: not posed from that blob, and said why.
    (The first seeds, 1_910_337, 1_911_321 and 1_900_561, no longer make such a blob since the
    paper-or-ink pass stopped closing paper to paper: test_pose_shelf keeps them for the outcome.)"""
    scene = shelf_render.shelf_scene(seed, (640, 480), harsh=True)
    analysis = analyse_frame(
        shelf_render.render(scene, supersample=1),
        calibration_from_dict(scene.camera.calibration_doc()),
        [Dims(*b.dims) for b in scene.boxes],
    )
    assert scene.boxes[index].side_up == 5
    assert all(d.side == 5 for d in _near(scene, index, analysis.detections))
    assert any("fits the blurred samples far better" in r.reason for r in analysis.rejections)


def test_a_cell_at_the_cardboard_s_grey_is_neither_ink_nor_paper() -> None:
    """The level lies half-way from the surround to the paper: on light cardboard (150) a cell at
    cardboard grey reads black at the level (175) though it is far lighter than the ink (40)."""
    paper, ink, card = 200.0, 40.0, 150.0
    s = np.array([[paper] * 9, [paper] * 9, [ink] * 9, [paper] * 9, [ink] * 9])
    read = classify_cells(s, (card + paper) / 2, paper - card)
    assert read.bits == (1, 1, 0, 1, 0) and not off_own_levels(read, s)
    s[3] = card + 5.0  # the white cell between the two black ones, blurred down to the cardboard
    read = classify_cells(s, (card + paper) / 2, paper - card)
    assert read.bits == (1, 1, 0, 0, 0) and off_own_levels(read, s)
    s[3] = (ink + paper) / 2 - 10.0  # darker than half-way to the ink: black, as far as it can tell
    assert not off_own_levels(classify_cells(s, (card + paper) / 2, paper - card), s)


@pytest.mark.parametrize(("seed", "index"), [(1_301_800, 1), (1_301_567, 2)])
def test_harsh_shelf_cells_across_their_own_mid_level_are_rejected(seed: int, index: int) -> None:
    """Harsh shelves (bench_uncertainty's sweep seeds 300000.., 1x) where the level decides every cell
    and misreads one, at the cardboard's grey: side 3 as 2, side 6 as 4. Not posed from that blob,
    and said why. (The first seeds, 1_300_395 and 1_301_961, test_pose_shelf keeps for the outcome.)"""
    scene = shelf_render.shelf_scene(seed, (640, 480), harsh=True)
    analysis = analyse_frame(
        shelf_render.render(scene, supersample=1),
        calibration_from_dict(scene.camera.calibration_doc()),
        [Dims(*b.dims) for b in scene.boxes],
    )
    side = scene.boxes[index].side_up
    assert all(d.side == side for d in _near(scene, index, analysis.detections))
    assert any("its own ink-to-paper mid-level" in r.reason for r in analysis.rejections)


def test_cells_past_the_blob_are_read_from_the_frame() -> None:
    """A harsh shelf (seed 1_910_728, 1x) whose blob held only the black half of a top face's
    pattern: the rectangle inferred from its long sides reaches past the blob's window, whose border
    read as black, and made the pattern side 4. The cells are sampled from the frame now: side 5."""
    scene = shelf_render.shelf_scene(1_910_728, (640, 480), harsh=True)
    dims = [Dims(*b.dims) for b in scene.boxes]
    analysis = analyse_frame(
        shelf_render.render(scene, supersample=1), calibration_from_dict(scene.camera.calibration_doc()), dims
    )
    near = _near(scene, 1, analysis.detections)
    assert [d.side for d in near] == [5]
    fit = next(f for f in near[0].fits if dims[f.dims_index] == dims[1])
    assert float(np.linalg.norm(fit.P - scene.boxes[1].P)) < 3.0


def test_a_window_grows_within_its_frame() -> None:
    frame = np.arange(100 * 80, dtype=np.uint8).reshape(80, 100)
    w = Window.around(frame, (40, 30, 10, 10), margin=2)
    assert w.covering(np.array([[40.0, 31.0], [48.0, 38.0]])) is w
    assert w.covering(np.array([[math.nan, 31.0], [48.0, 1e12]])) is w  # no point to hold
    pts = np.array([[20.5, 31.0], [48.0, 79.5]])
    grown = w.covering(pts)
    h, wd = grown.image.shape
    assert grown.x0 <= min(w.x0, 20) and grown.y0 <= w.y0
    assert grown.x0 + wd >= w.x0 + w.image.shape[1] and grown.y0 + h == 80  # clipped to the frame
    assert np.array_equal(grown.grey, frame[grown.y0 : grown.y0 + h, grown.x0 : grown.x0 + wd])
    # Every point but the one on the frame's last row can be interpolated inside the grown window.
    assert grown.covering(pts[:1]) is grown


def test_the_layout_cache_stays_bounded_under_threads() -> None:
    """The service's pose and upload workers are threads: many blurs and sample spacings at once
    (88 layouts) leave at most `_CACHE_SIZE` of them, and no reading is wrong."""
    import threading

    from app.pose import cell_model

    img = blurred(raster(3, True, 200, 40, 120), 0.25)
    spreads = [0.1 + 0.02 * i for i in range(8)]
    by_spread = {sp: samples(img, sp, shift=0.1) for sp in spreads}
    errors: list[BaseException] = []
    read = [0]

    def work(k: int) -> None:
        try:
            for j in range(88):
                m = (k * 7 + j) % 88
                sp, sigma = spreads[m % 8], 0.15 + (m // 8) / 32  # 8 spacings x 11 blurs
                got = read_blurred(by_spread[sp], sigma * 8.0, 8.0, sp, 120, 80)
                if got is not None:
                    assert (got.side, got.reversed) == (3, True)
                    read[0] += 1
        except BaseException as exc:  # the main thread asserts on it
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert read[0] > 0
    assert len(cell_model._CACHE) <= cell_model._CACHE_SIZE < 88

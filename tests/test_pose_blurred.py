"""The pose core under heavy blur and low contrast (issue 11, the harsh set): one test per cause that
`benchmarks/diagnose_pose.py` found losing patterns or heights there. Scenes come from
tests/shelf_render.py, the independent renderer."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shelf_render import Box, Look, Scene, fully_visible, shelf_scene
from test_pose_shelf import VGA, _own_or_not_ok, analyse, analyse_at_1x, camera, matches

from app.pose.assign import assign_by_dimensions
from app.pose.blurred import (
    MAX_DILATE_PX,
    InferredRectangle,
    dilate_bounded,
    fit_rectangle_one_short_side,
    paper_or_ink,
)
from app.pose.dims import Dims
from app.pose.estimate import (
    BLUR_BIAS_FROM_PX,
    BLUR_SHIFT_KNOTS,
    INFERRED_BLUR_SHIFT_PX,
    _blur_bias_px,
    _blur_shift_px,
    _cell_sizes,
    _supports_cached,
)
from app.pose.isolate import find_candidates_bounded, local_binary
from app.pose.outline import fit_rectangle
from app.pose.rotation import rotation_angle_deg
from app.pose.vision import VisionOptions, to_grey

pytestmark = pytest.mark.timeout(120)

BOXES = [
    Box((240.0, 180.0, 120.0), 2, 300.0, 250.0, 220.0, shade=150.0),
    Box((200.0, 150.0, 100.0), 4, 75.0, 640.0, 230.0, shade=120.0),
    Box((220.0, 160.0, 90.0), 6, 160.0, 450.0, 470.0, shade=160.0),
]


def harsh_look(blur: float) -> Look:
    return Look(blur=blur, gain=0.55, offset=30.0, noise=5.0, jpeg=60)


def truth_px(scene: Scene, i: int) -> np.ndarray:
    box = scene.boxes[i]
    return scene.camera.project((box.P + np.array([0.0, 0.0, box.h / 2]))[None])[0]


def fit_of(det, dims: list[Dims], i: int):
    return next(f for f in det.fits if dims[f.dims_index] == dims[i])


def _harsh_shelf_box(seed: int, box: int):
    """A harsh shelf of bench_uncertainty's (rendered at 1x, as there): its boxes' dimensions, box
    `box`'s truth and the one detection at its up face."""
    scene, dims, analysis = analyse_at_1x(shelf_scene(seed, (640, 480), harsh=True))
    (det,) = matches(scene, analysis, box, tol_px=12.8)
    return dims, scene.boxes[box], det


def test_a_frame_the_blur_wiped_out_is_found_as_paper_and_ink():
    scene = Scene(camera(), BOXES, harsh_look(1.8), seed=5)
    image, cal, analysis = analyse(scene)
    dims = [Dims(*b.dims) for b in BOXES]
    # The cause: the local-contrast binary breaks the frame at every black cell, so no blob with
    # holes is left where boxes 1 and 2's patterns are ...
    grey = to_grey(image)
    supports = [_supports_cached(tuple(dims), i) for i in range(3)]
    cell_px, on_surface = _cell_sizes(cal, tuple(dims), supports)
    scale = math.sqrt(on_surface[0] * on_surface[1])
    holed = find_candidates_bounded(local_binary(grey, scale), cell_px, VisionOptions())
    solid = find_candidates_bounded(paper_or_ink(grey, scale), cell_px, VisionOptions(), min_holes=0)
    for i in (1, 2):
        assert not [c for c in holed if math.dist(c.centre, truth_px(scene, i)) < 10]
        # ... while paper or ink makes one solid blob of each.
        assert [c for c in solid if math.dist(c.centre, truth_px(scene, i)) < 10]
    for i, box in enumerate(BOXES):
        (det,) = matches(scene, analysis, i)
        assert det.side == box.side_up
        fit = fit_of(det, dims, i)
        assert fit.support_kind == "surface"
        assert np.linalg.norm(fit.P - box.P) < 2.0
        assert rotation_angle_deg(fit.R, box.R) < 1.5
    assert len(analysis.detections) == 3


def test_a_label_beside_a_blurred_pattern_stays_apart_and_the_pattern_is_posed():
    # Each box's label a few millimetres beyond its pattern's end (shelf_render's corner label): under
    # this blur the paper-or-ink blob of box 1's pattern took its label in too, when necks were
    # filled by a closing, and no pass posed it.
    boxes = [replace(b, label=True) for b in BOXES]
    scene = Scene(camera(), boxes, harsh_look(2.0), seed=1)
    _, _, analysis = analyse(scene)
    dims = [Dims(*b.dims) for b in boxes]
    for i, box in enumerate(boxes):
        (det,) = matches(scene, analysis, i)
        assert det.side == box.side_up
        fit = fit_of(det, dims, i)
        assert np.linalg.norm(fit.P - box.P) < 3.0
        assert rotation_angle_deg(fit.R, box.R) < 1.5
    assert len(analysis.detections) == 3


def test_a_read_whose_cells_pitch_outruns_its_inferred_length_is_refused():
    # A held-out harsh shelf of bench_uncertainty (seed 200377, 1x): box 2's side-6 pattern, its
    # paper-or-ink blob holding the white cells and part of the ink, fitted a rectangle from its seen
    # short side, the length inferred from the width, and the level read it a cell off, as side 4:
    # box 2 was `ok` there, 32 mm off. The thin frame's blur only ever makes an inferred length too
    # long; the cells' pitch put this pattern 11 % longer.
    scene, dims, analysis = analyse_at_1x(shelf_scene(1_200_377, VGA, harsh=True))
    assert scene.boxes[2].side_up == 6
    assert all(d.side == 6 for d in matches(scene, analysis, 2, tol_px=12.8))
    assert any("cells' pitch +11%" in r.reason for r in analysis.rejections)
    _own_or_not_ok(scene, assign_by_dimensions(analysis.detections, dims), VGA)


def test_a_black_end_without_an_edge_is_placed_from_the_other_short_side():
    scene = Scene(camera(), BOXES, harsh_look(2.0), seed=5)
    _, _, analysis = analyse(scene)
    dims = [Dims(*b.dims) for b in BOXES]
    (det,) = matches(scene, analysis, 2)
    assert 0 in det.quality["edge_points"]  # one side gave no edge point at all
    assert det.side == BOXES[2].side_up
    fit = fit_of(det, dims, 2)
    assert np.linalg.norm(fit.P - BOXES[2].P) < 3.0
    assert rotation_angle_deg(fit.R, BOXES[2].R) < 1.5


def _rectangle_points(centre, angle, cell, rng, noise=0.01, k=24):
    """4 x k edge points of a 5.5 x 1.5 cell rectangle; side 0 is a long side, side 1 the short side
    that u points to (the numbering `fit_rectangle` takes with roll 0)."""
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    half_l, half_w = 2.75 * cell, 0.75 * cell
    t = np.linspace(-0.7, 0.7, k)[:, None]
    sides = [
        centre + half_w * n + t * half_l * u,
        centre + half_l * u + t * half_w * n,
        centre - half_w * n + t * half_l * u,
        centre - half_l * u + t * half_w * n,
    ]
    pts = np.stack(sides) + rng.normal(0, noise, (4, k, 2))
    return pts, u


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-100, 100),
    st.floats(-100, 100),
    st.floats(-math.pi, math.pi),
    st.floats(3.0, 40.0),
    st.sampled_from([0, 1]),
    st.sampled_from([0, 1]),
    st.integers(0, 2**32 - 1),
)
def test_rectangle_from_one_short_side_matches_the_full_fit(cx, cy, angle, cell, roll, missing, seed):
    rng = np.random.default_rng(seed)
    pts, _ = _rectangle_points(np.array([cx, cy]), angle, cell, rng)
    pts = np.roll(pts, roll, axis=0)  # with roll 1, sides 1 and 3 are the long ones
    valid = np.ones((4, pts.shape[1]), bool)
    full = fit_rectangle(pts, valid, roll, 5.5 * cell)
    assert full is not None
    gone = (roll + 1 + 2 * missing) % 4
    valid[gone] = False
    rect = fit_rectangle_one_short_side(pts, valid, roll)
    assert isinstance(rect, InferredRectangle)
    assert rect.u[0] * full.u[0] + rect.u[1] * full.u[1] > 0.999  # same direction, same sense
    assert rect.width == pytest.approx(full.width, abs=0.02)
    assert rect.length == pytest.approx(full.length, abs=0.1)
    assert math.dist(rect.centre, full.centre) < 0.1
    assert rect.skew_deg < 1.0
    # The seen short side lies half the length from the centre at its `seen_end` along u.
    seen = pts[(gone + 2) % 4].mean(axis=0)
    end = np.array(rect.centre) + rect.seen_end * (rect.length / 2) * np.array(rect.u)
    assert math.dist(seen, end) < 0.1
    # Both short sides missing, or a long side: not this function's case.
    valid[(gone + 2) % 4] = False
    assert fit_rectangle_one_short_side(pts, valid, roll) is None
    valid[:] = True
    valid[roll] = False
    assert fit_rectangle_one_short_side(pts, valid, roll) is None


# Harsh shelves of the benchmark's seeds with a posed stacked box (several stacks close in height).
@pytest.mark.parametrize("seed", [51002, 51007, 51009, 51013, 51014])
def test_a_blurred_height_never_snaps_to_the_wrong_support(seed):
    scene = shelf_scene(seed, (640, 480), harsh=True)
    _, _, analysis = analyse(scene)
    dims = [Dims(*b.dims) for b in scene.boxes]
    stacked = 0
    for i, box in enumerate(scene.boxes):
        if not fully_visible(scene, i):
            continue
        for det in matches(scene, analysis, i, tol_px=12.8):
            assert det.side == box.side_up
            fit = next((f for f in det.fits if dims[f.dims_index] == dims[i]), None)
            if fit is None:
                continue
            stacked += box.support > 0
            if fit.support_kind == "measured":
                # Its bound must cover the truth: the height's sigma is its error's.
                assert abs(fit.P[2] - box.P[2]) < 3.0 * fit.z_sigma, (i, fit.P[2], box.P[2], fit.z_sigma)
            else:
                assert fit.support == pytest.approx(box.support, abs=1e-6), (i, fit.support_kind)
    assert stacked >= 1  # each of these seeds has a stacked box posed (it was snapped wrong before)


def test_the_blurred_outline_s_mean_shift_follows_its_knots():
    assert _blur_shift_px(BLUR_BIAS_FROM_PX) == _blur_bias_px(BLUR_BIAS_FROM_PX) == 0.0  # sharp: none
    assert _blur_shift_px(0.5, inferred=True) == 0.0
    for x, y in BLUR_SHIFT_KNOTS:
        if x > BLUR_BIAS_FROM_PX:
            assert _blur_shift_px(x) == pytest.approx(y)
    (x0, y0), (x1, y1) = BLUR_SHIFT_KNOTS[-2:]
    assert _blur_shift_px((x0 + x1) / 2) == pytest.approx((y0 + y1) / 2)
    assert _blur_shift_px(3.0) == BLUR_SHIFT_KNOTS[-1][1]  # flat beyond the last knot
    assert _blur_shift_px(1.1, inferred=True) == _blur_shift_px(2.0, inferred=True) == INFERRED_BLUR_SHIFT_PX


# Fresh harsh sweep (seeds 1_300_000..): stacked boxes whose height from the outline's size was
# 42, 72 and 78 mm off (the blur's bias on the thin frame, corrected only on average), reported as
# measured or snapped to another stack. The cells' pitch (app.pose.cell_pitch) has no such bias.
@pytest.mark.parametrize(("seed", "box"), [(1_300_042, 2), (1_300_050, 4), (1_300_182, 3)])
def test_a_blurred_stack_top_s_height_comes_from_its_cells_pitch(seed, box):
    dims, truth, det = _harsh_shelf_box(seed, box)
    assert det.side == truth.side_up and truth.support > 0
    assert det.evidence.spread_px > BLUR_BIAS_FROM_PX
    fit = fit_of(det, dims, box)
    face = float(truth.P[2] + truth.h / 2)
    assert fit.z_measured is not None and abs(fit.z_measured - face) < 5.0
    assert fit.support_kind == "stack" and fit.support == pytest.approx(truth.support, abs=1e-6)


# Fresh harsh sweep (seeds 1_300_000..): the length inferred from the width (5.5 / 1.5 of it) is
# off with the width, which the thin frame biases by up to a tenth under this blur, and the centre
# went with it, 6-7 mm along the pattern, on the right support. It is now half the box's own
# pattern length from the seen short side.
@pytest.mark.parametrize(("seed", "box"), [(1_300_348, 2), (1_302_825, 2), (1_300_870, 3), (1_300_374, 0)])
def test_a_pattern_whose_black_end_the_blur_hid_is_centred_from_its_box_s_length(seed, box):
    dims, truth, det = _harsh_shelf_box(seed, box)
    assert det.side == truth.side_up and truth.support == 0
    assert det.quality["aspect_error"] < 1e-9  # the rectangle was inferred from one short side
    fit = fit_of(det, dims, box)
    assert fit.support_kind == "surface"
    assert math.dist(fit.P[:2], truth.P[:2]) < 1.5


# Training shelves of bench_uncertainty (harsh, 1x): the outline's centre, its thin frame's bias
# taken off on average, was 0.7-1.2 mm off along the pattern (toward or away from the black end, as
# the bias left over went); the cells' steps have no frame beside them and place it within 0.1 mm,
# and the two places weighed by their variances within 0.2 mm.
@pytest.mark.parametrize(("seed", "box"), [(1_900_003, 1), (1_900_009, 3), (1_900_020, 1), (1_900_006, 3)])
def test_a_blurred_pattern_is_centred_along_its_length_by_its_cells(seed, box):
    dims, truth, det = _harsh_shelf_box(seed, box)
    assert det.side == truth.side_up and det.evidence.spread_px > BLUR_BIAS_FROM_PX
    fit = fit_of(det, dims, box)
    assert fit.support == pytest.approx(truth.support, abs=1e-6)
    phi = math.radians(det.phi_deg)
    along = (fit.P[0] - truth.P[0]) * math.cos(phi) + (fit.P[1] - truth.P[1]) * math.sin(phi)
    assert abs(along) < 0.2
    assert 0 < fit.evidence.cells_sigma < 0.5  # the cells' centre's sigma (plane units of the face)


# Training shelves of bench_uncertainty (harsh, 1x). Each is the top of a stack whose frame at the
# black end the blur wiped out (its length inferred from its width), its sides 0.5-0.6 px outward,
# twice the 0.3 px then taken off: its face measured 34-49 mm high, and with a sigma of some
# 80 mm the surface (no box under it) scored best, so the box was snapped there, 101-117 mm below
# its place. Now its height is measured within a few mm and, the surface and its own stack within a
# sigma of each other, reported as measured. (The first of them was 1_900_059 box 4, whose black end
# shows 3 edge points since the paper-or-ink pass no longer closes paper to paper: not inferred.)
@pytest.mark.parametrize(("seed", "box"), [(1_900_242, 5), (1_900_584, 4), (1_900_254, 5)])
def test_a_stack_top_whose_length_the_blur_hid_is_not_dropped_to_the_surface(seed, box):
    dims, truth, det = _harsh_shelf_box(seed, box)
    assert det.side == truth.side_up and truth.support > 0
    assert min(det.quality["edge_points"]) < 3  # a short side unseen: the rectangle was inferred
    (fit,) = [f for f in det.fits if dims[f.dims_index] == dims[box]][:1]
    face = float(truth.P[2] + truth.h / 2)
    assert fit.z_measured is not None and abs(fit.z_measured - face) < 10.0
    assert fit.support_kind == "measured" or fit.support == pytest.approx(truth.support, abs=1e-6)


@pytest.mark.parametrize(("seed", "box"), [(51022, 4), (51039, 3)])
def test_the_passes_go_on_while_a_box_has_no_pattern_of_its_own(seed, box):
    # bench_pose's harsh shelves: the global pass posed a pattern whose blurred size fits three of
    # the boxes, and the passes stopped, each box counted as found by some pattern that fits it;
    # this box's own pattern, which only the local pass finds, was never looked for. A pattern now
    # counts for the box its likeliest fit is, one box each.
    scene = shelf_scene(seed, (640, 480), harsh=True)
    _, _, analysis = analyse(scene)
    truth = scene.boxes[box]
    (det,) = matches(scene, analysis, box, tol_px=12.8)
    assert det.side == truth.side_up
    dims = [Dims(*b.dims) for b in scene.boxes]
    assert any(dims[f.dims_index] == dims[box] for f in det.fits)


def test_labels_and_tape_alone_under_heavy_blur_are_not_patterns():
    boxes = [
        Box((300.0, 220.0, 150.0), 1, 20.0, 250.0, 220.0, label=True, tape=True, pattern=False),
        Box((260.0, 200.0, 120.0), 1, 120.0, 640.0, 240.0, label=True, tape=True, pattern=False),
        Box((280.0, 200.0, 100.0), 5, 70.0, 450.0, 470.0, label=True, tape=True, pattern=False),
    ]
    for blur in (1.4, 2.0):
        scene = Scene(camera(), boxes, harsh_look(blur), seed=8)
        _, _, analysis = analyse(scene)
        assert analysis.detections == []


def _blots(shape: tuple[int, int], cell: int, seed: int) -> np.ndarray:
    """Pattern-like 0/1 blobs: paper bars with ink cells cut out and narrow gaps between them."""
    rng = np.random.default_rng(seed)
    img = np.zeros(shape, np.uint8)
    h, w = shape
    for _ in range(12):
        x, y = int(rng.integers(0, w - 6 * cell)), int(rng.integers(0, h - 2 * cell))
        img[y : y + int(1.5 * cell), x : x + int(5.5 * cell)] = 1
        for k in range(4):
            if rng.random() < 0.6:  # an ink cell with a thin gap of background around it
                x0 = x + int((0.25 + 1.25 * k) * cell)
                img[y + cell // 4 : y + cell + cell // 4, x0 : x0 + cell] = 0
    return img


def _exact_dilate(binary: np.ndarray, size: int) -> np.ndarray:
    size = max(3, size | 1)
    return cv2.dilate(binary, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))


@pytest.mark.parametrize("cell", [8, 20])
def test_a_narrow_dilation_is_the_exact_elliptical_dilation(cell):
    binary = _blots((300, 400), cell, seed=cell)
    size = max(3, round(0.6 * cell) | 1)
    assert size <= MAX_DILATE_PX
    np.testing.assert_array_equal(dilate_bounded(binary, size), _exact_dilate(binary, size))


@pytest.mark.parametrize("cell,shape", [(60, (700, 1100)), (130, (1301, 1999)), (200, (2000, 2600))])
def test_a_wide_dilation_runs_shrunk_and_lies_between_the_exact_ones_a_block_either_side(cell, shape):
    # Big cells (a 16 Mpx frame of the thesis bench): the exact dilation would cost size^2 a pixel.
    binary = _blots(shape, cell, seed=cell)
    size = round(0.6 * cell) | 1
    assert size > MAX_DILATE_PX
    block = math.ceil(size / MAX_DILATE_PX)
    got = dilate_bounded(binary, size)
    assert got.shape == binary.shape and got.dtype == np.uint8
    assert np.all(got >= binary)  # a dilation only adds
    # Within two blocks of the asked diameter either way: all that the narrower exact dilation
    # sets, nothing beyond the wider one.
    assert np.all(got >= _exact_dilate(binary, size - 4 * block))
    assert np.all(got <= _exact_dilate(binary, size + 4 * block))
    # ... and no exact dilation of some other size either: it does reach where this one reaches.
    grown = (_exact_dilate(binary, size) == 1) & (binary == 0)
    assert got[grown].mean() > 0.9


def test_the_neck_between_paper_and_ink_is_filled_and_a_gap_between_two_papers_is_not():
    # A blurred pattern's paper and ink with a gap of grey between them, a label's paper beyond a
    # gap as wide: only the first is the pattern's own neck (a closing bridged both).
    cell = 10
    grey = np.full((200, 300), 120, np.uint8)
    grey[100:115, 40:80] = 245  # the pattern's white part
    grey[100:115, 83:120] = 25  # its ink, 3 px (0.3 cell) along from the paper
    grey[92:97, 40:75] = 245  # a label's edge 3 px beside the paper
    _, labels = cv2.connectedComponents(paper_or_ink(grey, cell))
    pattern, ink, label = labels[107, 60], labels[107, 100], labels[94, 60]
    assert pattern == ink != 0  # one blob across the neck
    assert label not in (0, pattern)  # the label stays apart

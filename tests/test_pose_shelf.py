"""The pose core on a real shelf (SPEC §3, §12): cardboard, labels, tape, slanted faces, stacks, equal
boxes, poor light. Scenes come from tests/shelf_render.py, which draws the pattern from SPEC §3's
literal geometry, not through the pose core's own pattern code."""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from shelf_render import Box, Camera, Look, Scene, at_own_pattern, fully_visible, plinth, render, shelf_scene

from app.pose import estimate, labelled, read_checks
from app.pose.assign import assign_by_dimensions
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import Detection, Fit, Unposed, _blob_aspect, analyse_frame
from app.pose.isolate import MAX_TRACED
from app.pose.rotation import rotation_angle_deg
from app.shelf_policy import ShelfPolicy
from app.shelf_round import shelf_round, shelf_search

pytestmark = pytest.mark.timeout(120)

SHELF = (900.0, 640.0)
VGA = (640, 480)


def camera(size=VGA, tilt=6.0, tilt_dir=30.0, height=1100.0) -> Camera:
    return Camera.above(
        (SHELF[0] / 2, SHELF[1] / 2),
        height,
        size,
        view_width=SHELF[0] * 1.15,
        tilt_deg=tilt,
        tilt_dir_deg=tilt_dir,
    )


def analyse(scene: Scene, dims: list[Dims] | None = None):
    image = render(scene)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    dims = dims if dims is not None else [Dims(*b.dims) for b in scene.boxes]
    return image, cal, analyse_frame(image, cal, dims)


def analyse_at_1x(scene: Scene, dims: list[Dims] | None = None):
    """A shelf as bench_uncertainty renders and poses it (1x supersampling): the scene with the boxes
    a reader gives (the trays of a `raised` shelf carry no tag), the dimensions the frame is analysed
    for (`dims`, else those boxes'), the analysis."""
    image = render(scene, supersample=1)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    tagged = replace(scene, boxes=[b for b in scene.boxes if b.pattern])
    dims = dims if dims is not None else [Dims(*b.dims) for b in tagged.boxes]
    return tagged, dims, analyse_frame(image, cal, dims)


def is_own(scene: Scene, det: Detection | None, box_index: int, tol_px: float = 8.0) -> bool:
    """Whether the pattern is the box's own: its centre within `tol_px` of the box's up face's."""
    return det is not None and at_own_pattern(scene, box_index, det.image_px, tol_px)


def matches(scene: Scene, analysis, box_index: int, tol_px: float = 8.0) -> list[Detection]:
    return [d for d in analysis.detections if is_own(scene, d, box_index, tol_px)]


def without_paper_or_ink(monkeypatch) -> None:
    """The shelf path without its last pass (`app.pose.blurred`): the local passes alone."""
    monkeypatch.setattr(estimate, "blurred_candidates", lambda grey, *a, **k: (np.zeros_like(grey), []))


def every_box_present(scene: Scene) -> ShelfPolicy:
    """A shelf policy with every box of the scene present as E<i> on antenna 1, its dimensions known."""
    policy = ShelfPolicy()
    for i, box in enumerate(scene.boxes):
        policy.arrived(f"E{i}", 1)
        policy.set_dims(f"E{i}", Dims(*box.dims))
    return policy


def assert_posed(scene: Scene, analysis, pos_mm: float = 0.5, rot_deg: float = 0.5) -> None:
    """Every fully visible pattern posed once, on its side, at its pose; nothing else reported."""
    wanted = 0
    dims = [Dims(*b.dims) for b in scene.boxes]
    for i, box in enumerate(scene.boxes):
        if not fully_visible(scene, i):
            continue
        wanted += 1
        found = matches(scene, analysis, i)
        assert len(found) == 1, (i, [r.reason for r in analysis.rejections])
        det = found[0]
        assert det.side == box.side_up
        fit = next(f for f in det.fits if dims[f.dims_index] == dims[i])
        assert np.linalg.norm(fit.P - box.P) < pos_mm, (fit.P, box.P)
        assert rotation_angle_deg(fit.R, box.R) < rot_deg
    assert len(analysis.detections) == wanted, [(d.side, d.image_px) for d in analysis.detections]


def posed_at_own(scene: Scene, analysis, box: int, pos_mm: float, rot_deg: float) -> tuple[Detection, Fit]:
    """The box's one pose, on its side, at its own pattern in the image (within a pixel) and at its
    pose; with its fit for its own dimensions."""
    (det,) = matches(scene, analysis, box)
    own = scene.boxes[box]
    assert det.side == own.side_up and is_own(scene, det, box, tol_px=1.0)
    dims = [Dims(*b.dims) for b in scene.boxes]  # as `analyse` poses them
    fit = next(f for f in det.fits if dims[f.dims_index] == dims[box])
    assert np.linalg.norm(fit.P - own.P) < pos_mm and rotation_angle_deg(fit.R, own.R) < rot_deg
    return det, fit


def off_every_pattern(scene: Scene, det: Detection) -> bool:
    """Whether a detection lies at no box's own pattern (12.8 px: 2 % of a VGA frame's width)."""
    return not any(is_own(scene, det, i, 12.8) for i in range(len(scene.boxes)))


# --- appearance ------------------------------------------------------------------------------------


@pytest.mark.parametrize("shade", [100.0, 135.0, 170.0])
@pytest.mark.parametrize("shelf", ["metal", "wood"])
def test_cardboard_shades_on_metal_and_wood(shade, shelf):
    boxes = [
        Box((240.0, 180.0, 120.0), 1, 30.0, 250.0, 220.0, shade=shade),
        Box((200.0, 150.0, 100.0), 3, 200.0, 640.0, 230.0, shade=shade),
        Box((180.0, 160.0, 90.0), 5, 110.0, 450.0, 470.0, shade=shade),
    ]
    scene = Scene(camera(), boxes, Look(shelf=shelf, shelf_grey=70.0 if shelf == "metal" else 95.0), seed=3)
    assert_posed(scene, analyse(scene)[2])


@pytest.mark.parametrize(
    "look",
    [
        Look(vignetting=0.45, gradient=0.3, gradient_dir=20.0),
        Look(glare=70.0, glare_at=(0.3, 0.45), glare_radius=0.1),
        Look(blur=0.7, noise=4.0),
        # A 2 px frame between a black cell and bright (160) cardboard, blurred by 0.9 px, breaks:
        # found by the paper-or-ink pass (app.pose.blurred).
        Look(blur=0.9, noise=4.0),
        Look(jpeg=60, noise=3.0),
        Look(gain=0.6, offset=35.0, noise=5.0),
        Look(wb=(0.8, 1.0, 1.2), gain=0.9),
    ],
    ids=["vignetting+gradient", "glare", "blur", "heavier-blur", "jpeg", "low-contrast", "white-balance"],
)
def test_poor_light_and_camera_artefacts(look):
    boxes = [
        Box((240.0, 180.0, 120.0), 2, 300.0, 250.0, 220.0, shade=150.0),
        Box((200.0, 150.0, 100.0), 4, 75.0, 640.0, 230.0, shade=120.0),
        Box((220.0, 160.0, 90.0), 6, 160.0, 450.0, 470.0, shade=160.0),
    ]
    scene = Scene(camera(), boxes, look, seed=5)
    # A weaker image measures less exactly: the pose must still be right to a couple of millimetres.
    assert_posed(scene, analyse(scene)[2], pos_mm=2.0, rot_deg=1.5)


def test_full_hd_shelf():
    scene = shelf_scene(21, (1920, 1080), n_boxes=4, same_sku=False, stack=False)
    assert_posed(scene, analyse(scene)[2], pos_mm=0.5, rot_deg=0.5)


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_a_full_hd_shelf_is_searched_at_half_size_and_posed_as_at_full_size(seed, monkeypatch):
    # The blobs are looked for on the frame at half size (every cell >= 10 px); the pose reads the
    # full frame from a quad refitted through its edge points there. Against the search at full size
    # on the same frame: the same patterns, on the same sides, fitting the same boxes, the same
    # assignment (two fits within a sigma of each other may swap places: seed 22's pattern on a
    # stack, which boxes 3 and 5 fit alike), and each box's own pose no further from the truth.
    from app.pose import estimate

    scene = shelf_scene(seed, (1920, 1080))
    image = render(scene)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    dims = [Dims(*b.dims) for b in scene.boxes]
    shrunk, real = [], estimate.block_means
    monkeypatch.setattr(estimate, "block_means", lambda g, down: shrunk.append(g.shape) or real(g, down))
    half = analyse_frame(image, cal, dims)
    assert shrunk == [(1080, 1920)]
    monkeypatch.setattr(estimate, "HALF_SIZE_MIN_WIDTH", 10**9)
    full = analyse_frame(image, cal, dims)
    assert shrunk == [(1080, 1920)]  # not shrunk this time
    assert len(half.detections) == len(full.detections) >= 2
    for d in full.detections:
        (twin,) = [h for h in half.detections if np.hypot(*np.subtract(h.image_px, d.image_px)) < 3.0]
        assert twin.side == d.side
        assert sorted(f.dims_index for f in twin.fits) == sorted(f.dims_index for f in d.fits)
    statuses = [[a.status for a in assign_by_dimensions(x.detections, dims)] for x in (half, full)]
    assert statuses[0] == statuses[1]
    assert_posed(scene, half, pos_mm=0.5, rot_deg=0.5)
    for i, box in enumerate(scene.boxes):
        if not fully_visible(scene, i):
            continue
        err = []
        for analysis in (half, full):
            (det,) = matches(scene, analysis, i)
            fit = next(f for f in det.fits if dims[f.dims_index] == dims[i])
            err.append(float(np.linalg.norm(fit.P - box.P)))
        assert err[0] <= err[1] + 0.05, err


@pytest.mark.parametrize(("seed", "box"), [(1_200_187, 2), (1_200_195, 0), (1_200_216, 4)])
def test_a_pattern_merged_with_a_label_at_half_size_is_found_again_at_full_size(seed, box, monkeypatch):
    # Held-out shelves of bench_uncertainty's shelf-1920x1080 set (1x): at half size a label or tape a
    # pixel from the pattern's frame merged with it, and the blob was rejected (shape off, sides not
    # parallel); the local pass at full size inside that blob's box finds the pattern alone.
    from app.pose import estimate

    scene = shelf_scene(seed, (1920, 1080))
    tagged, dims, analysis = analyse_at_1x(scene)
    own = scene.boxes[box]
    k = next(i for i, b in enumerate(tagged.boxes) if b is own)
    (det,) = matches(tagged, analysis, k)
    assert det.side == own.side_up
    fit = next(f for f in det.fits if dims[f.dims_index] == dims[k])
    assert np.linalg.norm(fit.P - own.P) < 0.5 and rotation_angle_deg(fit.R, own.R) < 0.5
    monkeypatch.setattr(estimate, "_again_at_full_size", lambda *a: lambda cand: [])
    # Without it, the half-size local passes alone; the paper-or-ink pass, which runs while a box has
    # no pattern, finds the third one's pattern too (as a blob of paper and ink beside the label).
    without_paper_or_ink(monkeypatch)
    assert not matches(tagged, analyse_at_1x(scene)[2], k)  # what the half-size search alone gave


@pytest.mark.parametrize(("seed", "box"), [(51_086, 1), (51_095, 1), (51_293, 0)])
def test_a_pattern_with_a_label_against_a_long_side_is_posed(seed, box, monkeypatch):
    # Clean shelves (1x) where a shipping label lies against the pattern's frame along one long side:
    # the outline runs round both, 33-35 % too wide for its length, and was rejected as "shape off"
    # (benchmarks/diagnose_pose.py). The width is now the standard's for the length, against the
    # long side away from the label (`app.pose.labelled`); the cells are read on that rectangle.
    scene = shelf_scene(seed, VGA)
    tagged, dims, analysis = analyse_at_1x(scene)
    own = scene.boxes[box]
    (det,) = matches(tagged, analysis, box)
    assert det.side == own.side_up
    # Its place in the image is the pattern's, not the outline's round the label as well (9 px off
    # on shelf 4000852 before 2026-12-25, where benchmarks/bench_policy.py took it for another box's).
    assert is_own(tagged, det, box, tol_px=1.0)
    fit = next(f for f in det.fits if dims[f.dims_index] == dims[box])
    assert fit.support_kind == "surface"
    assert np.linalg.norm(fit.P - own.P) < 0.1 and rotation_angle_deg(fit.R, own.R) < 0.1
    assert fit.uncertainty is not None and np.linalg.norm(fit.P[:2] - own.P[:2]) < fit.uncertainty.xy_95
    monkeypatch.setattr(estimate, "fit_rectangle_one_long_side", lambda *a: None)
    assert not matches(tagged, analyse_at_1x(scene)[2], box)  # rejected before


@pytest.mark.parametrize(("seed", "box"), [(52_009, 1), (52_072, 0), (52_206, 2), (52_215, 3)])
def test_a_pattern_with_a_label_against_part_of_a_long_side_is_posed(seed, box, monkeypatch):
    # Clean shelves (2x, as rendered by benchmarks/diagnose_pose.py) where a label or tape lies against
    # part of one long side, or tilted against it: that side's edge points step out to the label's
    # edge, the line through them tilts, and the long sides converged 9-12 degrees, rejected as a face
    # seen at a slant (12 of 4,495 visible patterns on the shelves of seeds 52000-52299 and
    # 60000-60999). The straight long side is the frame's own
    # (`app.pose.labelled.fit_rectangle_past_a_step`).
    scene = shelf_scene(seed, VGA)
    det, fit = posed_at_own(scene, analyse(scene)[2], box, 0.3, 0.3)
    assert det.quality.get("width_inferred") is True
    err = np.linalg.norm(fit.P[:2] - scene.boxes[box].P[:2])
    assert fit.uncertainty is not None and err < fit.uncertainty.xy_95
    monkeypatch.setattr(estimate, "fit_rectangle_past_a_step", lambda *a: None)
    # The local passes alone (the paper-or-ink pass, which runs while a box has no pattern, finds two
    # of these as a blob of paper and ink apart from the label).
    without_paper_or_ink(monkeypatch)
    assert not matches(scene, analyse(scene)[2], box)  # rejected before


@pytest.mark.parametrize(("seed", "box"), [(60_218, 0), (60_665, 1), (60_836, 4)])
def test_a_sharp_pattern_on_light_cardboard_is_found_by_paper_or_ink(seed, box, monkeypatch):
    # Clean shelves (2x), sharp (render blur 0.52-0.57 px), the box's cardboard at grey 155-166: the
    # local window took the cardboard for paper and merged the pattern's white with it, broke it into
    # a blob of no pattern's shape, or left its cells unreadable. The paper-or-ink pass finds it, and
    # runs whenever a given box has no pattern yet, not only on blurred frames.
    scene = shelf_scene(seed, VGA)
    posed_at_own(scene, analyse(scene)[2], box, 0.5, 0.5)
    without_paper_or_ink(monkeypatch)
    assert not matches(scene, analyse(scene)[2], box)  # no other pass finds it


def test_a_bent_long_side_is_never_the_frame_s_own(monkeypatch):
    # A square shelf (seed 67343, 2x): a label lies against part of box 1's pattern, its end in line
    # with the pattern's, so the short sides' edge points ran past the pattern's other long side and
    # chose the label's edge as the frame's own; the rectangle placed from it read side 6 where side 3
    # is up, 24 px off the pattern. A long side bent into a step is never the frame's own: the
    # pattern is posed by a pass where the label stands apart, and nothing is posed off it.
    scene = shelf_scene(67_343, VGA, square=True)
    _, _, analysis = analyse(scene)
    (det,) = matches(scene, analysis, 1)
    assert det.side == scene.boxes[1].side_up == 3 and is_own(scene, det, 1, tol_px=1.0)

    assert not any(off_every_pattern(scene, d) for d in analysis.detections)
    monkeypatch.setattr(labelled, "BENT_VETO_RATIO", math.inf)
    # That rectangle's black cells fall on cardboard, 0.45 of the paper's rise above its surround, and
    # lie 0.47 of it from its white ones: no ink, and no ink on paper
    # (`read_checks.ink_lighter_than_surround`, `read_checks.grey_marks`), each of which refuses it too.
    for guard, off in (("MAX_INK_OVER_SURROUND", math.inf), ("MIN_SHARP_CELLS_APART", -math.inf)):
        with monkeypatch.context() as only_this_one:
            only_this_one.setattr(read_checks, guard, off)
            assert not any(off_every_pattern(scene, d) for d in analyse(scene)[2].detections), guard
    monkeypatch.setattr(read_checks, "MAX_INK_OVER_SURROUND", math.inf)
    monkeypatch.setattr(read_checks, "MIN_SHARP_CELLS_APART", -math.inf)
    assert any(d.side == 6 and off_every_pattern(scene, d) for d in analyse(scene)[2].detections)  # before


@pytest.mark.parametrize(
    ("seed", "guard", "side_before"),
    [
        # Part of a shipping label's barcode, an outline 12 % longer than the standard's shape, read
        # side 4 and was posed as box 0 on a stack. On the standard's length from either end its
        # cells are not all decided: not a pattern read for sure.
        pytest.param(61_446, "ENDS_AGREE_FROM", 4, id="61446-barcode-ends"),
        # A pattern along a box's vertical face, its long sides level and so parallel on the fit
        # plane, was posed as box 2's up face (side 2, 17 % off in size). Both its short sides turn
        # 44-47° one way from square: a parallelogram.
        pytest.param(54_147, "MAX_SHEAR_DEG", 2, id="54147-vertical-face-shear"),
    ],
)
def test_a_square_shelf_s_read_at_no_box_s_pattern_is_refused(seed, guard, side_before, monkeypatch):
    # Square shelves (2x) where a detection lay at no box's own pattern; the guard refuses it, and
    # every visible pattern is posed at its pose and nothing else.
    scene = shelf_scene(seed, VGA, square=True)
    _, _, analysis = analyse(scene)
    assert not any(off_every_pattern(scene, d) for d in analysis.detections)
    assert_posed(scene, analysis)
    monkeypatch.setattr(estimate, guard, math.inf)
    before = analyse(scene)[2].detections
    assert [d.side for d in before if off_every_pattern(scene, d)] == [side_before]


@pytest.mark.parametrize(
    ("seed", "look", "box", "tol_px", "owner", "guard", "side_before"),
    [
        # A square shelf: box 1's blob runs past its pattern's black end, 18 % longer than the
        # standard's shape for its width; the cells read on it were stretched over the pattern and
        # read side 4 where side 6 is up (the one wrong side on 2,000 square shelves). Read on the
        # standard's length from the end against the pattern's own frame, it is 6: the outline is
        # not read for sure, and another pass poses the pattern.
        pytest.param(67_462, {"square": True}, 1, 1.0, estimate, "ENDS_AGREE_FROM", 4, id="67462-ends"),
        # A harsh shelf: box 0's whole up face, light cardboard on a dark shelf, was one outline 12 %
        # wider than the standard's shape; its cells fell on the cardboard, the pattern's paper, its
        # ink and a greyer band of cardboard, and read side 6 where side 3 is up. That band, called
        # black, lies 0.47 of the paper's rise above the surround (the shelf): no ink. The outline
        # refused, a later pass poses the pattern itself.
        pytest.param(
            70_082, {"harsh": True}, 0, 3.0, read_checks, "MAX_INK_OVER_SURROUND", 6, id="70082-no-ink"
        ),
    ],
)
def test_a_wrong_side_at_a_box_s_own_pattern_is_refused(
    seed, look, box, tol_px, owner, guard, side_before, monkeypatch
):
    # Shelves (2x) where a box's own pattern was read as another side; the guard refuses that read
    # and the box is posed on its side, at its pattern.
    scene = shelf_scene(seed, VGA, **look)
    _, _, analysis = analyse(scene)
    (det,) = matches(scene, analysis, box)
    assert det.side == scene.boxes[box].side_up and is_own(scene, det, box, tol_px=tol_px)
    monkeypatch.setattr(owner, guard, math.inf)
    assert [d.side for d in matches(scene, analyse(scene)[2], box)] == [side_before]  # before


@pytest.mark.parametrize(
    ("seed", "guard"),
    [
        # A label's edge, the edge of box 1's up face against the shelf and the box's vertical edge
        # outlined one rectangle, read as side 6 by the label's paper and the cardboard, and posed as
        # box 1 on a stack. Inside the box's edge the profiles rise 0.11 of the way from the
        # surround to the paper: cardboard, no frame.
        pytest.param(69_383, "MIN_SIDE_PAPER", id="69383-no-paper-inside"),
        # A small label's barcode and the corner of box 0's up face outlined together read as side
        # 6, every cell within 0.21 of the level, and were posed as box 0 on a stack. Its white and
        # black cells lie 0.36 of the paper's rise above the surround apart, where paper and ink lie
        # a whole rise apart or more; too sharp an image for the blurred model, which holds such
        # reads to a contrast, to be asked.
        pytest.param(73_030, "MIN_SHARP_CELLS_APART", id="73030-grey-marks"),
    ],
)
def test_a_clean_shelf_s_read_at_no_box_s_pattern_is_refused(seed, guard, monkeypatch):
    # Clean shelves (2x) where a side 6 read lay at no box's own pattern; the guard refuses it, and
    # the two visible patterns keep their sides (69383's box 0, beside a label, is 1.9 mm off).
    scene = shelf_scene(seed, VGA)
    _, _, analysis = analyse(scene)
    assert not any(off_every_pattern(scene, d) for d in analysis.detections)
    for box in (0, 1):
        assert [d.side for d in matches(scene, analysis, box)] == [scene.boxes[box].side_up]
    monkeypatch.setattr(read_checks, guard, -math.inf)
    assert any(d.side == 6 and off_every_pattern(scene, d) for d in analyse(scene)[2].detections)  # before


@pytest.mark.parametrize(
    ("seed", "box", "side_before"),
    [
        # Box 2's pattern is posed whole as side 3; a blob of its black end with the cardboard past
        # it, a rectangle inferred from its long sides, read side 4 and was posed too, 23 px away:
        # further than half a cell, so not the same pattern by distance. Each outline holds the
        # other's centre; the better read (0.70 against 0.17 of the weakest cell's margin) stays.
        pytest.param(82_060, 2, 4, id="82060-black-end-and-cardboard"),
        # A blob 84 px from box 2's pattern (side 4), inferred under a blur of 1.26 px, read side 4
        # at no box's pattern; its outline holds box 2's centre (margins 0.49 against 0.13).
        pytest.param(71_193, 2, 4, id="71193-inferred-round-a-pattern"),
    ],
)
def test_a_read_overlapping_a_posed_pattern_is_that_pattern_not_another(seed, box, side_before, monkeypatch):
    # Harsh shelves (2x): two patterns never overlap in the image, so of two posed outlines, either
    # holding the other's centre, one is not a pattern.
    scene = shelf_scene(seed, VGA, harsh=True)
    _, _, analysis = analyse(scene)
    (det,) = matches(scene, analysis, box, tol_px=12.8)
    assert det.side == scene.boxes[box].side_up and is_own(scene, det, box, tol_px=1.0)
    assert not any(off_every_pattern(scene, d) for d in analysis.detections)
    monkeypatch.setattr(estimate, "_inside", lambda point, outline: False)
    before = analyse(scene)[2].detections
    assert [d.side for d in before if off_every_pattern(scene, d)] == [side_before]


def _posed_at(x: float, y: float, margin: float, outline: list[tuple[float, float]] | None) -> Detection:
    quad = None if outline is None else np.array(outline, float)
    return Detection(
        6, np.zeros(3), np.eye(3), 0.0, 0.0, 0.0, (x, y), Dims(3.0, 2.0, 1.0), 0, "pinhole",
        quality={"pattern_px": 55.0, "cell_margins": [margin] * 5}, outline_px=quad,
    )  # fmt: skip


def test_detections_whose_outlines_overlap_are_one_pattern_the_better_read_kept():
    # 55 px patterns: half a cell is 5 px, so centres 10 px apart are two patterns by distance.
    long_one = [(0.0, -7.0), (60.0, -7.0), (60.0, 7.0), (0.0, 7.0)]  # holds (20, 0), not (70, 0)
    better, worse = _posed_at(30.0, 0.0, 0.7, long_one), _posed_at(20.0, 0.0, 0.2, None)
    assert estimate._distinct([worse, better]) == [better]
    # Either outline holding the other's centre is enough, whichever read is the better.
    held, holder = _posed_at(20.0, 0.0, 0.7, None), _posed_at(30.0, 0.0, 0.2, long_one)
    assert estimate._distinct([holder, held]) == [held]
    apart = _posed_at(70.0, 0.0, 0.2, [(60.5, -7.0), (80.0, -7.0), (80.0, 7.0), (60.5, 7.0)])
    assert estimate._distinct([apart, better]) == [better, apart]
    # Without outlines (the thesis method's), the distance alone.
    near, far = _posed_at(30.0, 0.0, 0.7, None), _posed_at(40.0, 0.0, 0.2, None)
    assert estimate._distinct([far, near]) == [near, far]
    assert estimate._distinct([_posed_at(34.0, 0.0, 0.2, None), near]) == [near]


@pytest.mark.parametrize(("seed", "box"), [(51_023, 1), (51_033, 5), (51_018, 5)])
def test_a_blurred_pattern_s_centre_in_the_image_is_where_its_pose_puts_it(seed, box):
    # Harsh shelves (1x): `image_px` was the centre of the outline as first fitted, on which the cells
    # are read; the thin frame's bias and the cells' pitch then moved the pose's centre, and the image
    # centre stayed 3.8, 3.5 and 3.1 px from the truth (2.0 px at the 95th percentile on 60 shelves).
    scene, _, analysis = analyse_at_1x(shelf_scene(seed, VGA, harsh=True))
    (det,) = matches(scene, analysis, box)
    assert np.linalg.norm(det.P - scene.boxes[box].P) < 0.5
    assert is_own(scene, det, box, tol_px=0.75)


def test_only_a_shape_a_slant_or_tilted_ends_send_a_half_size_blob_back_to_the_full_frame():
    # What a pattern merged at half size with a label or tape beside it is rejected or posed with; a
    # blob longer than a pattern's, or edge points off a rectangle, are no pattern at any size.
    merged = {k for k in Unposed if estimate._merged(estimate.Refusal(k, ""))}
    assert merged == {Unposed.SHAPE, Unposed.SLANT}
    posed = Detection(6, np.zeros(3), np.eye(3), 0.0, 0.0, 0.0, (0.0, 0.0), Dims(3.0, 2.0, 1.0), 0, "pinhole")
    assert not estimate._merged(posed) and estimate._merged(replace(posed, tilted_ends=True))


# --- rejections ------------------------------------------------------------------------------------


def test_labels_barcodes_and_tape_alone_are_not_patterns():
    boxes = [
        Box((300.0, 220.0, 150.0), 1, 20.0, 250.0, 220.0, label=True, tape=True, pattern=False),
        Box((260.0, 200.0, 120.0), 1, 120.0, 640.0, 240.0, label=True, tape=True, pattern=False),
        Box((280.0, 200.0, 100.0), 5, 70.0, 450.0, 470.0, label=True, tape=True, pattern=False),
    ]
    scene = Scene(camera(), boxes, Look(), seed=8)
    _, _, analysis = analyse(scene)
    assert analysis.detections == []
    assert analysis.candidates + len(analysis.rejections) >= 1  # the labels were seen and turned down


def test_labels_and_tape_beside_patterns_are_rejected_and_the_patterns_posed():
    boxes = [
        Box((300.0, 220.0, 150.0), 1, 20.0, 250.0, 220.0, label=True, tape=True),
        Box((280.0, 240.0, 120.0), 2, 120.0, 640.0, 240.0, label=True, tape=True),
        Box((280.0, 200.0, 100.0), 5, 70.0, 450.0, 470.0, label=True, tape=True),
    ]
    scene = Scene(camera(), boxes, Look(), seed=9)
    assert_posed(scene, analyse(scene)[2])


def test_other_faces_at_a_slant_are_never_reported():
    # Tall boxes near the edges of a tilted view: their side faces (with patterns) face the camera.
    boxes = [
        Box((300.0, 160.0, 150.0), 5, 0.0, 90.0, 110.0),
        Box((300.0, 160.0, 150.0), 6, 90.0, 820.0, 120.0),
        Box((280.0, 170.0, 140.0), 5, 45.0, 800.0, 530.0),
        Box((260.0, 150.0, 120.0), 6, 135.0, 110.0, 520.0),
    ]
    for tilt_dir in (0.0, 120.0, 240.0):
        scene = Scene(camera(tilt=12.0, tilt_dir=tilt_dir, height=1000.0), boxes, Look(), seed=11)
        _, _, analysis = analyse(scene)
        for det in analysis.detections:
            owner = [i for i in range(len(boxes)) if det in matches(scene, analysis, i)]
            assert owner, f"a pattern posed where no up face is: side {det.side} at {det.image_px}"
            assert det.side == boxes[owner[0]].side_up
        assert_posed(scene, analysis)


@pytest.mark.parametrize(("seed", "box"), [(1_300_007, 2), (1_300_289, 1), (1_300_022, 1)])
def test_a_level_pattern_whose_short_sides_blur_tilts_is_posed(seed, box):
    # Harsh shelves of bench_uncertainty (seeds 300007, 300289, 300022, 1x): a short side, a cell and
    # a half long, tilted past MAX_SKEW_DEG under heavy blur while the long sides stayed parallel, and
    # the pattern was rejected as a face at a slant. Its short sides do not point at the camera's foot.
    # (300440, the third at first, is posed whole since necks are no longer closed paper to paper.)
    scene = shelf_scene(seed, VGA, harsh=True)
    tagged, dims, analysis = analyse_at_1x(scene)
    (det,) = matches(tagged, analysis, box)
    own = tagged.boxes[box]
    assert det.side == own.side_up and det.tilted_ends
    assert det.quality["tilted_ends"] is True and float(det.quality["skew_deg"]) > estimate.MAX_SKEW_DEG
    assert det.evidence.tilted_ends and det.evidence.skew_rad <= math.radians(estimate.MAX_SKEW_DEG)
    decided = assign_by_dimensions(analysis.detections, dims)
    assert decided[box].status == "ok" and decided[box].choice.detection is det
    fit = decided[box].choice.fit
    assert np.linalg.norm(fit.P - own.P) < 1.0 and rotation_angle_deg(fit.R, own.R) < 2.0
    _every_pattern_a_box_s_own(tagged, analysis, VGA)
    _own_or_not_ok(tagged, decided, VGA)


def _face_outline(corners: np.ndarray, k: int = 12) -> np.ndarray:
    """k points along each side of a quadrilateral (4 x 3 corners, in order): 4 x k x 3."""
    t = (np.arange(k) + 0.5) / k
    return np.stack([corners[i] + t[:, None] * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])


def _plane_rectangle(cal, outline: np.ndarray):
    """The rectangle fitted to an outline seen by the camera and back-projected onto Z = 0, as the
    pose core fits a pattern's edge points (the long sides first)."""
    from app.pose.outline import fit_rectangle

    raw = cal.project(outline.reshape(-1, 3))
    plane = cal.raw_to_plane(raw, 0.0).reshape(4, -1, 2)
    long_px = float(np.linalg.norm(raw[outline.shape[1] - 1] - raw[0]))
    return fit_rectangle(plane, np.ones(plane.shape[:2], bool), 0, long_px, trim=False)


def test_a_vertical_face_s_pattern_is_a_slant_and_a_level_one_with_tilted_ends_is_not():
    cam = camera(tilt=12.0, tilt_dir=0.0, height=1000.0)
    cal = calibration_from_dict(cam.calibration_doc())
    foot = cal.plane_scaling(0.0, 0.0)
    # A pattern 110 x 30 mm on a vertical face 250 mm from the camera's foot, its long sides level:
    # they stay parallel on the plane, the vertical short ones point at the foot.
    x0, y0, z0 = foot[0] + 250.0, foot[1] - 55.0, 60.0
    face = np.array([[x0, y0, z0], [x0, y0 + 110.0, z0], [x0, y0 + 110.0, z0 + 30.0], [x0, y0, z0 + 30.0]])
    rect = _plane_rectangle(cal, _face_outline(face))
    assert rect.skew_deg > estimate.MAX_SKEW_DEG and rect.long_skew_deg < 1.0
    assert estimate._seen_at_a_slant(rect, foot)
    # A level pattern there whose short sides a blurred end tilts 12 degrees each way (away from the
    # foot: tilted toward it, they would point at it as a vertical face's do): not a slant.
    level = np.array([[x0, y0, 0.0], [x0, y0 + 110.0, 0.0], [x0 + 30, y0 + 110.0, 0.0], [x0 + 30, y0, 0.0]])
    outline = _face_outline(level)
    for side, turn in ((1, -12.0), (3, 12.0)):
        mid = outline[side].mean(axis=0)
        c, s_ = math.cos(math.radians(turn)), math.sin(math.radians(turn))
        rel = outline[side] - mid
        outline[side] = mid + rel @ np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
    tilted = _plane_rectangle(cal, outline)
    assert tilted.skew_deg > estimate.MAX_SKEW_DEG and tilted.long_skew_deg < 1.0
    assert not estimate._seen_at_a_slant(tilted, foot)
    # Long sides that converge are a slant whatever the short ones do; so is any skew without a
    # camera centre to point at, or without short sides measured.
    assert estimate._seen_at_a_slant(replace(tilted, long_skew_deg=8.0), foot)
    assert estimate._seen_at_a_slant(replace(tilted, short_lines=()), foot)
    assert estimate._seen_at_a_slant(tilted, None)


def test_the_renderer_leaves_no_pixel_undefined():
    # bench_uncertainty's clean sweep seed 301503: a face seen almost edge-on mapped one pixel of its
    # bounding box beyond its horizon; the warp gave NaN there, which the mask's zero kept (NaN x 0),
    # and the cast to uint8 left undefined.
    scene = shelf_scene(1_301_503, VGA)
    with np.errstate(invalid="raise"):
        image = render(scene, supersample=1)
    assert image.dtype == np.uint8 and image.shape == (480, 640, 3)


@pytest.mark.parametrize("shelf", ["metal", "wood"])
def test_shelf_texture_alone_gives_nothing(shelf):
    scene = Scene(camera(), [], Look(shelf=shelf, noise=4.0, jpeg=70), seed=2)
    image = render(scene)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    assert analyse_frame(image, cal, [Dims(200.0, 150.0, 100.0)]).detections == []


def test_a_noise_frame_traces_a_bounded_number_of_blobs():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    cal = calibration_from_dict(camera((1920, 1080)).calibration_doc())
    analysis = analyse_frame(noise, cal, [Dims(200.0, 150.0, 100.0), Dims(300.0, 200.0, 100.0)])
    assert analysis.candidates <= MAX_TRACED
    assert analysis.detections == []


def test_random_shelves_never_give_a_wrong_side():
    wrong = posed = visible = 0
    for seed in range(6):
        scene = shelf_scene(100 + seed, VGA)
        _, _, analysis = analyse(scene)
        for i, box in enumerate(scene.boxes):
            found = matches(scene, analysis, i)
            wrong += sum(d.side != box.side_up for d in found)
            if fully_visible(scene, i):
                visible += 1
                posed += bool(found)
    assert wrong == 0
    assert posed >= 0.9 * visible


@pytest.mark.parametrize("seed", [1_200_139, 1_200_176, 1_200_240])
def test_a_harsh_shelf_never_gives_a_box_another_box_s_pattern(seed):
    # Held-out harsh shelves of bench_uncertainty (rendered as it renders them, at 1x): a label or
    # tape merged into the blurred frame stretched one pattern's outline (aspect error 6-10 %, or a
    # skew of 5.7°), its size then fitted another box on a stack or at a measured height and not its
    # own box, and that other box was reported `ok` at this pattern's place. Such an outline now
    # snaps to no stack and its size's uncertainty includes its distortion.
    scene, dims, analysis = analyse_at_1x(shelf_scene(seed, VGA, harsh=True))
    decided = assign_by_dimensions(analysis.detections, dims)
    for i, (box, a) in enumerate(zip(scene.boxes, decided, strict=True)):
        if a.status != "ok":
            continue
        assert a.choice is not None
        det = a.choice.detection
        assert is_own(scene, det, i, 0.02 * VGA[0]), f"box {i}: another box's pattern"
        assert det.side == box.side_up, f"box {i}: wrong side"
    # Not by refusing the patterns: each visible one is still posed (ambiguous where sizes tell
    # boxes apart no longer).
    visible = [i for i in range(len(scene.boxes)) if fully_visible(scene, i)]
    posed = [i for i in visible if any(d.side == scene.boxes[i].side_up for d in matches(scene, analysis, i))]
    assert len(posed) >= len(visible) - 1


def _own_or_not_ok(scene: Scene, decided, size: tuple[int, int]) -> None:
    """No box `ok` at another box's pattern or on another side."""
    for i, (box, a) in enumerate(zip(scene.boxes, decided, strict=True)):
        if a.status != "ok":
            continue
        det = a.choice.detection
        assert is_own(scene, det, i, 0.02 * size[0]), f"box {i}: another box's pattern"
        assert det.side == box.side_up, f"box {i}: wrong side"


@pytest.mark.parametrize(
    ("seed", "box", "owner"), [(1_200_239, 1, 2), (1_200_016, 4, 5), (1_200_540, 2, 4), (1_301_032, 1, 2)]
)
def test_a_box_whose_pattern_is_not_seen_does_not_take_another_s(seed, box, owner):
    # Held-out shelves of bench_uncertainty (rendered as it renders them, at 1x). 1_200_239 and
    # 1_200_016: the base of a stack, its top covered, fitted the top box's pattern on the surface
    # (0.6 and 0.8 sigmas) better than the top box on it (0.3 and 0.2 sigmas, plus a box under it),
    # the top box's fit was dropped and the base reported `ok` there. 1_200_540: box 2's pattern is
    # not posed and box 4's fits box 2 at 0.01 sigmas, box 4 itself at 1.1: box 2 was `ok` at box 4's
    # place. 1_301_032 (bench_uncertainty's clean sweep): box 1, its top covered by box 2, fits box
    # 2's pattern on the surface; box 2's likeliest support was a stack of box 0 (which shows its
    # own pattern), 1.3 mm from box 1's top, so no reading put box 2 there and box 1 was `ok`. Now
    # each such pattern is a candidate of both boxes.
    scene, dims, analysis = analyse_at_1x(shelf_scene(seed, VGA))
    decided = assign_by_dimensions(analysis.detections, dims)
    _own_or_not_ok(scene, decided, VGA)
    (theirs,) = matches(scene, analysis, owner)
    assert decided[box].status == decided[owner].status == "ambiguous"
    assert [c.detection for c in decided[box].candidates] == [theirs]
    assert any(c.detection is theirs for c in decided[owner].candidates)


def test_a_blob_whose_size_says_nothing_is_no_box_s_pattern():
    # bench_uncertainty's harsh sweep seed 300847 (1x): a blob 16 px long beside box 0's pattern read
    # as side 4, its length inferred from a width of a few pixels; its size put it 1.3 m below the
    # floor, give or take 0.6 m, and so fitted box 0 on the surface within 3 sigmas: box 0 was `ok`
    # there, 58 mm from its place, on the wrong side. A fit 54 % off the standard's size at its height
    # is no fit (or, its size taken smaller by the blurred outline's mean shift, no fit at all).
    # That blob no longer forms since necks are not closed paper to paper (the seed is kept below for
    # the outcome); on seed 500334 a blob at box 0's pattern is 32 % off at every fitting height.
    scene, dims, analysis = analyse_at_1x(shelf_scene(1_500_334, VGA, harsh=True))
    _own_or_not_ok(scene, assign_by_dimensions(analysis.detections, dims), VGA)
    assert any("size off by" in r.reason or "size fits none" in r.reason for r in analysis.rejections)
    assert all(f.size_error <= 0.3 for d in analysis.detections for f in d.fits)


def test_a_distorted_outline_whose_own_fit_fails_names_no_box():
    # bench_uncertainty's harsh training shelf seed 900295 (1x): box 0's pattern, its outline 18 %
    # off in shape, fitted box 0 on the surface by its (corrected) size and was listed widened for
    # boxes 1 and 2; at box 0's own height its size was 31 % off, past the snapped limit, so box 0's
    # fit went and box 1's widened fit, on a 405 mm stack, was the only one left: box 1 was `ok`
    # there, 451 mm from its place. Widened fits alone name no box; the pattern is found again, less
    # distorted, by another pass, a candidate of all three.
    scene, dims, analysis = analyse_at_1x(shelf_scene(1_900_295, VGA, harsh=True))
    decided = assign_by_dimensions(analysis.detections, dims)
    _own_or_not_ok(scene, decided, VGA)
    assert any("outline distorted" in r.reason for r in analysis.rejections)
    assert all(not f.widened for d in analysis.detections for f in d.fits[:1])
    (own,) = matches(scene, analysis, 0)
    assert own.side == scene.boxes[0].side_up and own.fits[0].dims_index == 0


@pytest.mark.parametrize("seed", [1_300_218, 1_500_391, 1_200_002, 1_200_103])
def test_a_label_read_through_an_inferred_rectangle_is_no_pattern(seed):
    # Harsh shelves of bench_uncertainty (sweep seeds 300000.., 500000.. and held-out 200000.., 1x):
    # blobs on a shipping label, or over a label and a pattern whose own cells were unreadable, fitted a
    # rectangle from three sides (its length the standard's) and their samples were read as a side
    # by the level, weakly: posed where no box's pattern is, a candidate of ambiguous boxes, and at
    # 500206 box 1 `ok` there (64 mm off, side 1 for side 4; that blob no longer forms since necks are
    # not closed paper to paper, and the seed is kept below for the outcome). The read's own layout
    # fits those samples with ink as faint as a label's (0.8-1.3 of the edges' contrast; patterns 1.45
    # and more).
    scene, dims, analysis = analyse_at_1x(shelf_scene(seed, VGA, harsh=True))
    _own_or_not_ok(scene, assign_by_dimensions(analysis.detections, dims), VGA)
    assert any("as faint as a label" in r.reason for r in analysis.rejections)
    _every_pattern_a_box_s_own(scene, analysis, VGA)


def test_a_label_s_barcode_inside_a_whole_outline_is_no_pattern():
    # A harsh shelf of a sweep (seed 700853, 1x): a shipping label's outline, found whole, its barcode
    # read as side 6 by the level under blur; the read's own layout fits its ink at 0.67 of the edges'
    # paper-to-cardboard contrast, lighter than the cardboard (the standard's black ink: 0.95 and
    # more on black boxes, 1.29 and more on cardboard). It fitted box 2 on the surface, 500 px from
    # box 2's own pattern. That outline no longer forms whole since necks are not closed paper to
    # paper (the seed is kept below for the outcome); seed 300096 has one, read as side 4.
    scene, dims, analysis = analyse_at_1x(shelf_scene(1_300_096, VGA, harsh=True))
    assert any(r.reason.endswith("as faint as a label's text") for r in analysis.rejections)
    _every_pattern_a_box_s_own(scene, analysis, VGA)
    _own_or_not_ok(scene, assign_by_dimensions(analysis.detections, dims), VGA)


# Harsh shelves (1x) whose blobs the tests above were first written on: a misread top (1910337,
# 1911321, 1900561), a cell across its own mid-level (1300395, 1301961), a blob whose size says
# nothing (1300847), a label through an inferred rectangle (1500206) or found whole (1700853), a
# level pattern's short sides tilted (1300440). Since the paper-or-ink pass no longer closes paper to
# paper those blobs do not form; every pattern posed is still a box's own, and no box is `ok` at
# another's pattern.
@pytest.mark.parametrize(
    "seed",
    [1_910_337, 1_911_321, 1_900_561, 1_300_395, 1_301_961, 1_300_847, 1_500_206, 1_700_853, 1_300_440],
)
def test_harsh_shelves_of_the_first_misreads_pose_only_their_boxes_own_patterns(seed):
    scene, dims, analysis = analyse_at_1x(shelf_scene(seed, VGA, harsh=True))
    # At a box whose up face is in view, on its side (a stack's lower boxes project near its top too).
    shown = [i for i in range(len(scene.boxes)) if fully_visible(scene, i)]
    for det in analysis.detections:
        owners = [i for i in shown if any(d is det for d in matches(scene, analysis, i, 0.02 * VGA[0]))]
        assert owners and all(scene.boxes[i].side_up == det.side for i in owners), det.image_px
    _own_or_not_ok(scene, assign_by_dimensions(analysis.detections, dims), VGA)


def _every_pattern_a_box_s_own(scene: Scene, analysis, size: tuple[int, int]) -> None:
    """Every pattern posed lies at some box's up face, on that box's side."""
    near = [matches(scene, analysis, i, tol_px=0.02 * size[0]) for i in range(len(scene.boxes))]
    for d in analysis.detections:
        mine = [i for i, found in enumerate(near) if any(f is d for f in found)]
        assert mine and all(scene.boxes[i].side_up == d.side for i in mine), d.image_px


def test_a_box_s_whole_face_is_no_pattern_of_another_box_on_a_pile_of_one_box_twice():
    # A harsh shelf (seed 700723, 1x): box 0's whole up face, light cardboard on the dark shelf,
    # outlined as a pattern, its own pattern's cells and the shaded cardboard read as side 6; its size
    # put it 542 mm up as box 1's face, on box 0 stood on its end twice, where one box 0 is given.
    # Box 0's own pattern inside it went unposed, and box 0 had that misread as its candidate.
    scene, _, analysis = analyse_at_1x(shelf_scene(700_723, VGA, harsh=True))
    _every_pattern_a_box_s_own(scene, analysis, VGA)
    assert [d.side for d in matches(scene, analysis, 0, 0.02 * VGA[0])] == [scene.boxes[0].side_up]


@pytest.mark.parametrize("shear_test", [True, False])
def test_edge_points_far_off_their_rectangle_are_no_pattern(monkeypatch, shear_test):
    # A 1920x1080 shelf of bench_uncertainty's sweep (seed 600312, 1x): a blob on a tall box's faces
    # was read as side 4 and fitted box 1 on the surface with its edge points 9.9 px RMS off the
    # rectangle's sides at a fall spread of 0.6 px (right poses: 3.95 spreads at most); box 1, its
    # own pattern posed, was `ambiguous` between the two. Its corners are 58° from square as well,
    # which turns it down first (`MAX_SHEAR_DEG`); without that test its edges' distance does.
    if not shear_test:
        monkeypatch.setattr(estimate, "MAX_SHEAR_DEG", math.inf)
    scene, dims, analysis = analyse_at_1x(shelf_scene(1_600_312, (1920, 1080)))
    decided = assign_by_dimensions(analysis.detections, dims)
    kind, why = (Unposed.SLANT, "from square") if shear_test else (Unposed.EDGES, "off a rectangle's sides")
    assert any(r.kind is kind and why in r.reason for r in analysis.rejections)
    _every_pattern_a_box_s_own(scene, analysis, (1920, 1080))
    assert decided[1].status == "ok"
    assert all(float(d.quality["edge_rms_px"]) < 1.0 for d in analysis.detections)


def test_a_blob_longer_than_a_pattern_of_its_width_is_no_pattern_with_a_blurred_end():
    # A harsh shelf of bench_uncertainty (held-out seed 200552, 1x): the pattern of a box's vertical
    # face, seen at a slant, blurred past its frame at one end; the rectangle inferred from three sides
    # has the standard's length for its width, which hid a blob 4.9 times as long as wide. Read as
    # side 6, it fitted box 5 on its stack, where no box's pattern is.
    scene, dims, analysis = analyse_at_1x(shelf_scene(1_200_552, VGA, harsh=True))
    long_blobs = [r for r in analysis.rejections if r.kind is Unposed.LONG_BLOB]
    assert any("times as long as wide" in r.reason for r in long_blobs)
    _every_pattern_a_box_s_own(scene, analysis, VGA)
    _own_or_not_ok(scene, assign_by_dimensions(analysis.detections, dims), VGA)


def test_the_blob_aspect_is_long_sides_over_short_ones_on_the_plane():
    quad = np.array([[0.0, 0.0], [0.0, 30.0], [110.0, 30.0], [110.0, 0.0]])
    assert _blob_aspect(quad, 1) == pytest.approx(110.0 / 30.0)
    assert _blob_aspect(quad, 0) == pytest.approx(30.0 / 110.0)
    assert _blob_aspect(np.roll(quad, 1, axis=0), 0) == pytest.approx(110.0 / 30.0)


def hidden_base_scene() -> Scene:
    """A base whose up face the box on it covers, and a box apart. The top box's pattern, at 150 +
    100 mm, has the size the base's own side-1 pattern would have on the surface (27.3 mm cells 950 mm
    from the camera, 24.4 mm cells 850 mm from it): by its size it is either box's."""
    base = Box((300.0, 220.0, 150.0), 1, 20.0, 450.0, 320.0)
    top = Box((268.4, 180.0, 100.0), 1, 60.0, 452.0, 322.0, support=150.0)
    other = Box((220.0, 170.0, 90.0), 5, 40.0, 160.0, 180.0)
    return Scene(camera(), [base, top, other], Look(), seed=21)


def test_the_hidden_base_of_a_stack_is_not_given_the_top_box_s_pattern():
    # Only one of the base and the top box shows a pattern (hidden_base_scene).
    scene = hidden_base_scene()
    top = scene.boxes[1]
    assert not fully_visible(scene, 0) and fully_visible(scene, 1)
    _, _, analysis = analyse(scene)
    dims = [Dims(*b.dims) for b in scene.boxes]
    (det,) = matches(scene, analysis, 1)
    decided = assign_by_dimensions(analysis.detections, dims)
    _own_or_not_ok(scene, decided, VGA)
    assert decided[0].status == decided[1].status == "ambiguous"
    assert [c.detection for c in decided[0].candidates] == [det]
    assert [c.detection for c in decided[1].candidates] == [det]
    on_base = decided[1].candidates[0].fit
    assert on_base.support_kind == "stack" and on_base.support == pytest.approx(150.0)
    assert np.linalg.norm(on_base.P - top.P) < 1.0
    assert decided[2].status == "ok"


def test_the_shelf_policy_does_not_give_a_hidden_base_its_top_box_s_pattern():
    # The scene of the test above, as the service sees it: three tagged boxes present, their sizes
    # (ShelfPolicy.dims_list) and how many of each, the frame analysed for each box, the sizes each
    # pattern may be by the frame's readings, then ShelfPolicy.decide. The base's up face is
    # covered, so no pattern is its own.
    scene = hidden_base_scene()
    epcs = ("BASE", "TOP", "OTHER")

    def present() -> ShelfPolicy:
        policy = ShelfPolicy()
        for epc, box in zip(epcs, scene.boxes, strict=True):
            policy.arrived(epc, 1)
            policy.set_dims(epc, Dims(*box.dims))
        return policy

    policy = present()
    search = shelf_search(policy)
    _, _, analysis = analyse(scene, search.boxes)
    sizes = search.possible_sizes(analysis.detections)
    decisions = policy.decide(search.dims_list, analysis.detections, sizes)
    # The top box's pattern may be either box's: a candidate of both, posed for neither.
    (det,) = matches(scene, analysis, 1)
    k = analysis.detections.index(det)
    assert [decisions[e].kind for e in epcs] == ["ambiguous", "ambiguous", "pose"]
    assert decisions["BASE"].candidates == decisions["TOP"].candidates == (k,)
    assert "another present size" in (decisions["BASE"].detail or "")
    # Without the readings (each pattern its likeliest box alone), the base took it.
    assert present().decide(search.dims_list, analysis.detections)["BASE"].kind == "pose"


def test_the_shelf_policy_has_both_patterns_of_two_boxes_of_one_size_posed():
    # A clean shelf of two boxes of one SKU (seed 51190, 1x). The service analysed its frames for one
    # entry per size, so the pose core looked for one pattern of that size: the first pass posed one
    # and the search stopped, and both EPCs were `ambiguous` with that one pattern as their only
    # candidate (on 300 shelves of seeds 51000.., 1,014 of 1,021 own patterns posed that way, 965 of
    # 983 harsh). The frame is analysed for each box now (boxes_of_sizes).
    scene = shelf_scene(51_190, VGA)
    policy = every_box_present(scene)
    search = shelf_search(policy)
    assert len(search.dims_list) == 1
    assert search.boxes == search.dims_list * 2 and search.size_of_box == [0, 0]
    _, _, analysis = analyse_at_1x(scene, search.boxes)
    for i in range(2):
        assert [d.side for d in matches(scene, analysis, i)] == [scene.boxes[i].side_up]
    sizes = search.possible_sizes(analysis.detections)
    decisions = policy.decide(search.dims_list, analysis.detections, sizes)
    assert {(d.kind, d.candidates) for d in decisions.values()} == {("ambiguous", (0, 1))}


def test_a_box_whose_tag_went_silent_is_searched_for_and_keeps_its_pattern():
    # The same-SKU pair of seed 51190, each box in its own antenna's zone: both posed (zones), then
    # one tag goes silent while its box is still in view (being carried off): a ghost. The frame must
    # be searched for the ghost's box too. Searched for the present box alone, the pose core stops at
    # the first pattern of the size; where that was the ghost's (the box that goes silent here), the
    # dimensions rule gave it to the present EPC: the robot would have picked the box going away.
    scene = shelf_scene(51_190, VGA)
    dims = Dims(*scene.boxes[0].dims)
    image = render(scene, supersample=1)  # as analyse_at_1x, analysed here once per round
    cal = calibration_from_dict(scene.camera.calibration_doc())
    (first,) = analyse_frame(image, cal, [dims]).detections
    gone = next(i for i in range(2) if is_own(scene, first, i))
    stays = 1 - gone
    zones = {
        i + 1: [[(b.P[0] + dx, b.P[1] + dy) for dx, dy in ((-60, -60), (60, -60), (60, 60), (-60, 60))]]
        for i, b in enumerate(scene.boxes)
    }
    policy = ShelfPolicy(zones=zones)

    def round_() -> dict[str, tuple[str, Detection | None]]:
        _, found, decisions = shelf_round(policy, lambda boxes: analyse_frame(image, cal, boxes).detections)
        return {e: (d.kind, None if d.pattern is None else found[d.pattern]) for e, d in decisions.items()}

    for i in range(2):
        policy.arrived(f"E{i}", i + 1)
        policy.set_dims(f"E{i}", dims)
    both = round_()
    assert all(both[f"E{i}"][0] == "pose" and is_own(scene, both[f"E{i}"][1], i) for i in range(2))
    policy.departed(f"E{gone}")
    assert policy.size_counts(policy.dims_list()) == [2]  # the present box and the ghost
    kind, pattern = round_()[f"E{stays}"]
    assert kind == "pose" and is_own(scene, pattern, stays)


def test_the_service_reports_a_box_at_the_fit_of_its_own_size():
    # Clean shelf 4000270 (bench_policy, 1x): box 4's pattern fits another size best, the readings give
    # it to box 4's size (the other size's own pattern is in view and fits it clearly better), and the
    # policy poses box 4 at it. The detection's headline fit put box 4 37 mm from where it stands;
    # the service now reports the fit of its own size (`ShelfSearch.detection_for`).
    scene = shelf_scene(4_000_270, VGA)
    image = render(scene, supersample=1)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    policy = every_box_present(scene)
    search, found, decisions = shelf_round(policy, lambda boxes: analyse_frame(image, cal, boxes).detections)
    d = decisions["E4"]
    assert d.kind == "pose" and d.pattern is not None
    own = scene.boxes[4]
    headline = found[d.pattern]
    assert np.linalg.norm(headline.P - own.P) > 30.0  # the other size's fit
    reported = search.detection_for(headline, Dims(*own.dims))
    assert reported.dims == Dims(*own.dims)
    assert np.linalg.norm(reported.P - own.P) < 0.5 and rotation_angle_deg(reported.R, own.R) < 0.5
    assert reported.uncertainty is not None
    assert np.linalg.norm(reported.P[:2] - own.P[:2]) < reported.uncertainty.xy_95


def test_a_field_of_boxes_out_of_view_is_weighed_to_the_end():
    # A clean shelf of six boxes (seed 52015, 1x) with six more sizes in the reader's field, out of
    # the camera's view. Each stack fit of a pattern is an option once per pile of the boxes within
    # its height's tolerance, and walked an option at a time the readings passed MAX_STEPS: every box
    # was `ambiguous` ("too many patterns and boxes to weigh every reading"). Walked a fit at a time,
    # the piles chosen at each reading's end, they are weighed to the end, and the three boxes whose
    # patterns only they fit are `ok`.
    scene = shelf_scene(52_015, VGA)
    rng = random.Random(52_015)
    out_of_view = [
        Dims.sorted(rng.uniform(150, 300), rng.uniform(100, 250), rng.uniform(60, 180)) for _ in range(6)
    ]
    _, dims, analysis = analyse_at_1x(scene, [Dims(*b.dims) for b in scene.boxes] + out_of_view)
    decided = assign_by_dimensions(analysis.detections, dims)
    assert not any("too many" in (a.detail or "") for a in decided)
    assert [i for i, a in enumerate(decided) if a.status == "ok"] == [1, 3, 5]
    _own_or_not_ok(scene, decided[: len(scene.boxes)], VGA)


# --- stacks ----------------------------------------------------------------------------------------


def test_stacked_box_height_snaps_to_the_top_of_the_box_under_it():
    base = Box((300.0, 240.0, 160.0), 1, 10.0, 450.0, 320.0)  # side 1 up: its top at H = 160
    top = Box((200.0, 150.0, 100.0), 2, 80.0, 455.0, 318.0, support=160.0)
    other = Box((220.0, 170.0, 90.0), 5, 40.0, 160.0, 180.0)
    scene = Scene(camera(), [base, top, other], Look(), seed=4)
    _, _, analysis = analyse(scene)
    (det,) = matches(scene, analysis, 1)
    assert det.quality["support"] == "stack" and det.quality["support_z"] == pytest.approx(160.0)
    assert det.P[2] == pytest.approx(160.0 + 50.0)
    assert abs(float(det.quality["height_measured"]) - 260.0) < 3 * float(det.quality["height_sigma"])
    (flat,) = matches(scene, analysis, 2)
    assert flat.quality["support"] == "surface" and flat.P[2] == pytest.approx(110.0)


@pytest.mark.parametrize("seed", [1_200_071, 1_200_121])
def test_a_stack_that_a_tray_s_height_explains_hides_no_box_from_the_passes(seed):
    # bench_uncertainty's shelf-raised (1x, the tagged boxes given): a box on an untagged tray about
    # as tall as a stack of given boxes snaps to that stack, whose boxes stand elsewhere in view. The
    # passes go on until each given box has a pattern of its own, not until the boxes a stack snap
    # would put under a pattern are counted as well (tried: on these shelves it lost a visible box's
    # pattern each; 25 of the 2,553 visible up faces of the set's 750 frames).
    scene, _, analysis = analyse_at_1x(shelf_scene(seed, VGA, raised=True))
    visible = [i for i in range(len(scene.boxes)) if fully_visible(scene, i)]
    assert visible
    for i in visible:
        (det,) = matches(scene, analysis, i, tol_px=12.8)
        assert det.side == scene.boxes[i].side_up


@pytest.mark.parametrize(("seed", "box"), [(1_900_122, 5), (1_900_138, 3), (1_900_285, 2)])
def test_a_stretched_outline_does_not_lift_a_stacked_box_onto_a_higher_stack(seed, box):
    # Training shelves of bench_uncertainty (1x): a label or tape touching the white frame stretched
    # the outline (aspect error 3.8-4.2 %), its size read about 1 % large, and the face 11-14 mm
    # higher than it is; the box snapped to a stack 5-14 mm above its own. The size is now taken
    # smaller by STRETCH_PER_ASPECT of the aspect error on a sharp image.
    scene, dims, analysis = analyse_at_1x(shelf_scene(seed, VGA))
    truth = scene.boxes[box]
    (det,) = matches(scene, analysis, box)
    assert det.side == truth.side_up and float(det.quality["aspect_error"]) > 0.03
    (fit,) = [f for f in det.fits if dims[f.dims_index] == dims[box]][:1]
    face = float(truth.P[2] + truth.h / 2)
    assert fit.support_kind == "stack" and fit.support == pytest.approx(face - truth.h, abs=1e-3)
    assert fit.z_measured is not None and abs(fit.z_measured - face) < 4.0


def test_a_box_on_something_unknown_is_reported_at_its_measured_height():
    # On a 70 mm pallet that is not one of the given boxes: neither the surface nor a stack.
    box = Box((240.0, 180.0, 120.0), 1, 30.0, 450.0, 320.0, support=70.0)
    scene = Scene(camera(), [box], Look(), seed=6)
    _, _, analysis = analyse(scene)
    (det,) = matches(scene, analysis, 0)
    assert det.quality["support"] == "measured"
    assert abs(det.P[2] - box.P[2]) < 3 * float(det.quality["height_sigma"]) + 0.5


@pytest.mark.parametrize("size", [VGA, (1920, 1080)], ids=["640x480", "1920x1080"])
@pytest.mark.parametrize(
    ("tray", "side", "dims"),
    [(28.0, 1, (240.0, 180.0, 120.0)), (45.0, 4, (200.0, 150.0, 100.0)), (62.0, 6, (220.0, 160.0, 90.0))],
)
def test_a_height_measured_on_an_untagged_tray_is_bounded_by_its_own_sigma(tray, side, dims, size):
    # An untagged flat box under the box, drawn: the height is measured, and z_95 is the measurement's
    # (EDGE_NOISE_PX, STRETCH_DOUBT), not the decisions' margin: 0.85-2.5 mm at 640x480 (it was
    # 11-13 mm, for errors of 0.1-0.6 mm; the widest where the outline is stretched and the error
    # largest), 0.28 mm at 1920x1080.
    box = Box(dims, side, 30.0, 450.0, 320.0, support=tray)
    under = plinth(box, np.random.default_rng(1))
    under.dims = (under.dims[0], under.dims[1], tray)
    scene = Scene(camera(size), [box, under], Look(), seed=6)
    _, _, analysis = analyse(scene, [Dims(*dims)])
    (det,) = matches(scene, analysis, 0)
    assert det.quality["support"] == "measured" and det.uncertainty is not None
    err = abs(float(det.P[2] - box.P[2]))
    assert err <= det.uncertainty.z_95 <= (3.0 if size == VGA else 0.5)
    assert float(det.quality["height_sigma"]) < det.fits[0].z_sigma / 3  # the snap kept its margin
    assert float(np.hypot(*(det.P[:2] - box.P[:2]))) <= det.uncertainty.xy_95


@pytest.mark.parametrize("seed", [1_200_024, 1_200_075, 1_200_088])
def test_a_box_on_an_untagged_tray_does_not_lose_its_pattern_to_another_box(seed):
    # Held-out shelves of bench_uncertainty's shelf-raised set (1x): every box on an untagged tray
    # 20-65 mm tall. A box's own pattern, at its measured height, also fitted another box on the
    # surface or a stack, and the measured fit was dropped whenever any box snapped: that other box
    # was `ok` at this pattern (104 of 2,553 visible up faces). The measured fits are now kept,
    # `unlikely`, so the readings weigh them.
    scene = shelf_scene(seed, VGA, raised=True)
    tagged, dims, analysis = analyse_at_1x(scene)
    decided = assign_by_dimensions(analysis.detections, dims)
    assert len(dims) < len(scene.boxes)  # the trays are drawn, not given
    _own_or_not_ok(tagged, decided, VGA)


@pytest.mark.parametrize(
    ("seed", "box", "support"),
    [
        (1_200_002, 0, "measured"),
        (1_200_005, 0, "measured"),
        (1_200_009, 0, "surface"),
        (1_200_016, 0, "surface"),
    ],
)
def test_a_box_on_an_untagged_tray_is_measured_or_its_snap_bounded(seed, box, support):
    # Held-out shelves of bench_uncertainty's shelf-raised set (1x). The tray put the face within the
    # decisions' 0.3 px margin of a stack of given boxes (the first two) or of the surface (the last
    # two), and it snapped there: 15-24 mm off in z, 2.4-8.9 mm in x, y, with z_95 0 and xy_95
    # 0.12-0.24 mm. The measurement's own sigma puts that support 3 sigmas away or more: a stack far
    # above the measured height is not taken (the face is measured), and a snap to the surface kept
    # (nearer than the decisions' margin: a measured height there is not believed) is bounded to
    # reach the measured one.
    scene = shelf_scene(seed, VGA, raised=True)
    tagged, _, analysis = analyse_at_1x(scene)
    own = scene.boxes[box]
    k = next(i for i, b in enumerate(tagged.boxes) if b is own)
    (det,) = matches(tagged, analysis, k)
    (fit,) = [f for f in det.fits if f.dims_index == k]
    assert fit.support_kind == support and fit.P is not None and fit.uncertainty is not None
    assert abs(float(fit.P[2] - own.P[2])) <= fit.uncertainty.z_95
    assert float(np.hypot(*(fit.P[:2] - own.P[:2]))) <= fit.uncertainty.xy_95
    if support == "measured":
        assert abs(float(fit.P[2] - own.P[2])) < 2.0 and fit.uncertainty.z_95 < 10.0


# --- assignment by dimensions ----------------------------------------------------------------------


def test_equal_boxes_are_ambiguous_with_the_same_candidates_never_a_guess():
    sku = (220.0, 160.0, 110.0)
    boxes = [
        Box(sku, 1, 30.0, 250.0, 220.0),
        Box(sku, 2, 200.0, 640.0, 240.0),
        Box((300.0, 200.0, 120.0), 5, 70.0, 450.0, 480.0),
    ]
    scene = Scene(camera(), boxes, Look(), seed=12)
    _, _, analysis = analyse(scene)
    dims = [Dims(*b.dims) for b in boxes]
    first, second, third = assign_by_dimensions(analysis.detections, dims)
    assert first.status == second.status == "ambiguous"
    assert [c.detection for c in first.candidates] == [c.detection for c in second.candidates]
    truths = sorted(tuple(np.round(b.P[:2])) for b in boxes[:2])
    assert sorted(tuple(np.round(c.fit.P[:2])) for c in first.candidates) == truths
    assert third.status == "ok" and np.linalg.norm(third.choice.fit.P - boxes[2].P) < 0.5
    # One of the pair given, both patterns visible: still ambiguous (either pattern may be it).
    (alone,) = assign_by_dimensions(analysis.detections, dims[:1])
    assert alone.status == "ambiguous" and len(alone.candidates) == 2


def test_one_box_of_a_pair_visible_and_both_given_is_ambiguous():
    sku = (220.0, 160.0, 110.0)
    scene = Scene(camera(), [Box(sku, 1, 30.0, 250.0, 220.0)], Look(), seed=13)
    _, _, analysis = analyse(scene)
    a, b = assign_by_dimensions(analysis.detections, [Dims(*sku), Dims(*sku)])
    assert a.status == b.status == "ambiguous" and len(a.candidates) == len(b.candidates) == 1
    (only,) = assign_by_dimensions(analysis.detections, [Dims(*sku)])
    assert only.status == "ok"
    missing = assign_by_dimensions(analysis.detections, [Dims(*sku), Dims(400.0, 300.0, 250.0)])[1]
    assert missing.status == "not_in_view" and "none of a 400 x 300 x 250" in missing.detail
    assert assign_by_dimensions([], [Dims(*sku)])[0].status == "no_pattern"


def _det(fits: list[int]) -> Detection:
    return Detection(
        5,
        np.zeros(3),
        np.eye(3),
        0.0,
        0.0,
        0.0,
        (1.0, 2.0),
        Dims(3.0, 2.0, 1.0),
        fits[0],
        "pinhole",
        {"pattern_px": 50.0},
        [Fit(i, 0.0, "surface", 0.0, np.zeros(3), np.eye(3)) for i in fits],
    )


def test_assignment_rules_on_plain_detections():
    a, b = Dims(3.0, 2.0, 1.0), Dims(4.0, 2.0, 1.0)
    # A pattern fitting two different boxes is a candidate of both, not an assignment.
    x, y = assign_by_dimensions([_det([0, 1])], [a, b])
    assert x.status == y.status == "ambiguous"
    # With a second pattern that fits only b, a keeps the shared one as its only candidate.
    x, y = assign_by_dimensions([_det([0, 1]), _det([1])], [a, b])
    assert x.status == "ambiguous" and len(x.candidates) == 1 and len(y.candidates) == 2
    (z,) = assign_by_dimensions([_det([0])], [a])
    assert z.status == "ok"


# --- the CLI contract (SPEC §12) -------------------------------------------------------------------


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=90)


def test_cli_box_gives_one_entry_per_box_in_order(tmp_path: Path):
    sku = (220.0, 160.0, 110.0)
    boxes = [
        Box(sku, 1, 30.0, 250.0, 220.0),
        Box(sku, 2, 200.0, 640.0, 240.0),
        Box((300.0, 200.0, 120.0), 5, 70.0, 450.0, 480.0),
    ]
    scene = Scene(camera(), boxes, Look(), seed=12)
    img = tmp_path / "shelf.png"
    cv2.imwrite(str(img), render(scene))
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(scene.camera.calibration_doc()))
    epc = "354A57182C246FFFFFFFFFFF"
    r = cli(
        "detect",
        str(img),
        "--calibration",
        str(cal),
        "--box",
        "400,300,250",
        "--box",
        f"{epc.lower()}=120,300,200",
        "--box",
        "220,160,110",
        "--box",
        "160,110,220",
    )
    assert r.returncode == 0, r.stderr
    (line,) = [json.loads(s) for s in r.stdout.splitlines()]
    assert line["error"] is None and line["image"] == str(img)
    missing, ok, amb1, amb2 = line["poses"]
    assert missing["status"] == "not_in_view" and missing["P"] is None and missing["detail"]
    assert ok["status"] == "ok" and ok["epc"] == epc and ok["side"] == 5
    assert np.linalg.norm(np.array(ok["P"]) - boxes[2].P) < 0.5 and ok["quality"]["support"] == "surface"
    assert "urn" in ok and ok["dims"] == {"length": 300.0, "width": 200.0, "height": 120.0}
    for amb in (amb1, amb2):
        assert amb["status"] == "ambiguous" and amb["P"] is None and amb["R"] is None
        assert len(amb["candidates"]) == 2
        for c in amb["candidates"]:
            assert set(c) >= {"P", "R", "side", "phi_deg", "quaternion", "image_px"}
    assert amb1["candidates"] == amb2["candidates"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--box", "1,2"], "three comma-separated"),
        (["--box", "a,b,c"], "numbers"),
        (["--box", "0,1,2"], "positive"),
        (["--box", "XYZ=1,2,3"], "XYZ"),
        (["--box", "1,2,3", "--dims", "1", "2", "3"], "exclusive"),
        (["--box", "1,2,3", "--epc", "354A57182C246FFFFFFFFFFF"], "exclusive"),
        ([], "--box"),
    ],
)
def test_cli_bad_box_is_one_line_and_exit_2(tmp_path: Path, args, needle):
    img = tmp_path / "i.png"
    cv2.imwrite(str(img), np.zeros((480, 640, 3), np.uint8))
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(camera().calibration_doc()))
    r = cli("detect", str(img), "--calibration", str(cal), *args)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr

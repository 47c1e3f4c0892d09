"""The pose core under heavy blur and low contrast (issue 11, the harsh set): one test per cause that
`benchmarks/diagnose_pose.py` found losing patterns or heights there. Scenes come from
tests/shelf_render.py, the independent renderer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shelf_render import Box, Look, Scene, fully_visible, shelf_scene
from test_pose_shelf import analyse, camera, matches

from app.pose.blurred import InferredRectangle, fit_rectangle_one_short_side, paper_or_ink
from app.pose.dims import Dims
from app.pose.estimate import _cell_sizes, _supports_cached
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

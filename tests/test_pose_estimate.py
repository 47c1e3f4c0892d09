"""The pose methods on rendered frames with known truth (thesis ch. 9-10, SPEC §4-§5)."""

import dataclasses
import math

import numpy as np
import pytest

from app.pose.calibration import CalibrationError
from app.pose.dims import Dims
from app.pose.estimate import analyse_frame, detection_to_pose, estimate_poses, split_direction
from app.pose.rotation import from_quaternion, rotation_angle_deg
from app.sim.render import BoxPlacement, CameraModel, Photometry, render
from app.sim.scenes import random_scene

DIMS = Dims(140.0, 90.0, 55.0)
CAM = CameraModel.thesis_bench(640, 480, tilt_deg=12, tilt_dir_deg=40, dist_coeffs=(-0.18, 0.05, 0.001, 0, 0))


def errors(det, truth):
    return float(np.linalg.norm(det.P - truth.P)), rotation_angle_deg(det.R, truth.R)


@pytest.mark.parametrize("side", range(1, 7))
@pytest.mark.parametrize("phi", [0.0, 71.0, 190.0, 300.0])
def test_every_side_and_direction_pinhole(side, phi):
    box = BoxPlacement(DIMS, side, phi, 210, 150)
    res = render([box], CAM, seed=side)
    dets = estimate_poses(res.image, CAM.to_calibration(), DIMS)
    assert len(dets) == 1
    d, t = dets[0], res.truths[0]
    assert d.side == side
    pos, rot = errors(d, t)
    assert pos < 0.25 and rot < 0.3
    assert d.P[2] == pytest.approx(t.P[2])
    assert abs((d.theta_deg + d.delta_deg - phi + 180) % 360 - 180) < 0.3


@pytest.mark.parametrize("side", range(1, 7))
def test_every_side_thesis_method(side):
    box = BoxPlacement(DIMS, side, 123.0, 200, 160)
    res = render([box], CAM, seed=side)
    dets = estimate_poses(res.image, CAM.to_calibration(), DIMS, method="thesis")
    assert len(dets) == 1 and dets[0].side == side and dets[0].method == "thesis"
    pos, rot = errors(dets[0], res.truths[0])
    assert pos < 3.0 and rot < 2.0


def test_random_scenes_320x240_no_wrong_side_and_sub_millimetre():
    posed = 0
    for seed in range(40):
        sc = random_scene(seed, 320, 240)
        res = render(sc.boxes, sc.camera, photometry=sc.photometry, specks=sc.specks, seed=seed)
        dets = estimate_poses(res.image, sc.camera.to_calibration(), [b.dims for b in sc.boxes])
        assert len(dets) <= 1
        if dets:
            posed += 1
            assert dets[0].side == res.truths[0].side
            pos, rot = errors(dets[0], res.truths[0])
            assert pos < 1.5 and rot < 2.0
    assert posed >= 38


@pytest.mark.parametrize("seed", [36, 78, 118, 133, 144])
def test_blurred_patterns_on_black_boxes_are_not_taken_for_a_label_s_faint_ink(seed):
    # On a black box the surround is as dark as the ink: the read's own layout fits the ink at about
    # the edges' contrast (0.95-1.03 on bench_uncertainty's one-box sets), where a label's barcode on
    # cardboard fits 0.67 (read_checks.MIN_OUTLINED_CONTRAST). Random scenes whose reads fit just under
    # 1.0, which a floor of 1.0 rejected.
    sc = random_scene(seed, 640, 480)
    res = render(sc.boxes, sc.camera, photometry=sc.photometry, specks=sc.specks, seed=seed)
    analysis = analyse_frame(res.image, sc.camera.to_calibration(), [b.dims for b in sc.boxes])
    assert [d.side for d in analysis.detections] == [res.truths[0].side], analysis.rejections


def test_every_pattern_in_the_frame_is_reported_and_matched_by_size():
    small = Dims(100.0, 70.0, 40.0)
    boxes = [BoxPlacement(DIMS, 5, 30, 120, 100, "A"), BoxPlacement(small, 1, 200, 300, 210, "B")]
    res = render(boxes, CAM, seed=3)
    dets = estimate_poses(res.image, CAM.to_calibration(), [DIMS, small])
    assert sorted((d.side, d.dims_index) for d in dets) == [(1, 1), (5, 0)]
    for d in dets:
        truth = res.truths[d.dims_index]
        assert errors(d, truth)[0] < 0.3


def test_slanted_side_patterns_are_not_poses():
    # Tilted camera, tall box: its side faces and their patterns are in view at a slant.
    cam = CameraModel.thesis_bench(640, 480, tilt_deg=15, tilt_dir_deg=0)
    tall = Dims(150.0, 150.0, 150.0)
    res = render([BoxPlacement(tall, 5, 10, 110, 150)], cam, seed=1)
    analysis = analyse_frame(res.image, cam.to_calibration(), tall)
    assert [d.side for d in analysis.detections] == [5]


def test_gain_and_white_balance_changes_do_not_matter():
    box = BoxPlacement(DIMS, 3, 45, 200, 150)
    cal = CAM.to_calibration()
    for ph in (
        Photometry(black=5, white=120),
        Photometry(black=60, white=250, tint=(0.8, 1.0, 1.2)),
        Photometry(black=30, white=170, noise_sigma=5, blur_sigma=1.0),
    ):
        res = render([box], CAM, photometry=ph, seed=2)
        dets = estimate_poses(res.image, cal, DIMS)
        assert len(dets) == 1 and dets[0].side == 3
        assert errors(dets[0], res.truths[0])[0] < 0.5


def test_nothing_in_view_and_wrong_box():
    cal = CAM.to_calibration()
    empty = render([], CAM, specks=10, seed=1).image
    assert estimate_poses(empty, cal, DIMS) == []
    res = render([BoxPlacement(DIMS, 5, 0, 200, 150)], CAM, seed=1)
    other = Dims(60.0, 50.0, 30.0)  # PML of another box: the pattern's size does not fit
    analysis = analyse_frame(res.image, cal, other)
    # Too large for this box's pattern at any feasible height: dropped before it is traced, or traced,
    # read and turned down by the size test.
    assert analysis.detections == []
    assert all("size" in r.reason for r in analysis.rejections if r.reason.startswith("side 5"))
    # A box whose pattern is near the size is traced, read, and turned down by the size test.
    near = Dims(DIMS.length * 1.3, DIMS.width * 1.3, DIMS.height * 1.3)
    analysis = analyse_frame(res.image, cal, near)
    assert analysis.detections == [] and any("side 5: size" in r.reason for r in analysis.rejections)


def test_image_that_does_not_fit_the_calibration():
    with pytest.raises(CalibrationError, match="image_size"):
        estimate_poses(np.zeros((240, 320, 3), np.uint8), CAM.to_calibration(), DIMS)
    with pytest.raises(ValueError, match="unknown method"):
        estimate_poses(np.zeros((480, 640, 3), np.uint8), CAM.to_calibration(), DIMS, method="magic")


def test_pose_json_contract():
    res = render([BoxPlacement(DIMS, 2, 250, 200, 150)], CAM, seed=1)
    det = estimate_poses(res.image, CAM.to_calibration(), DIMS)[0]
    pose = detection_to_pose(det, epc="3034257BF7194E4000003039", units="mm", captured_at=None, frame=7)
    doc = pose.model_dump()
    for key in (
        "epc",
        "P",
        "R",
        "units",
        "side",
        "theta_deg",
        "delta_deg",
        "euler_xyz_deg",
        "euler_zyz_deg",
        "quaternion",
        "image_px",
        "dims",
        "captured_at",
        "frame",
        "present",
        "method",
        "quality",
    ):
        assert key in doc
    assert doc["delta_deg"] in (0.0, 180.0) and -90 <= doc["theta_deg"] < 90
    assert rotation_angle_deg(from_quaternion(doc["quaternion"]), np.array(doc["R"])) < 1e-6
    assert len(doc["quality"]["cell_margins"]) == 5 and doc["quality"]["pattern_px"] > 10
    assert np.allclose(doc["image_px"], res.truths[0].image_px, atol=0.3)


@pytest.mark.parametrize("phi", [0.0, 89.9, 90.0, 180.0, 269.9, 270.0, 359.9, -30.0, 725.0])
def test_split_direction(phi):
    theta, delta = split_direction(phi)
    assert -90 <= theta < 90 and delta in (0.0, 180.0)
    assert math.isclose((theta + delta - phi) % 360, 0, abs_tol=1e-9) or math.isclose(
        (theta + delta - phi) % 360, 360, abs_tol=1e-9
    )


def test_thesis_and_pinhole_agree_on_the_fov_model():
    """The fov calibration of a straight-down camera gives the same poses as its pinhole model."""
    from test_pose_calibration import fov_for_straight_down

    cam = CameraModel.looking_at((200, 150), 600, (640, 480), view_width=410)
    res = render([BoxPlacement(DIMS, 4, 80, 180, 140)], cam, seed=4)
    for method in ("pinhole", "thesis"):
        a = estimate_poses(res.image, cam.to_calibration(), DIMS, method=method)[0]
        b = estimate_poses(res.image, fov_for_straight_down(cam), DIMS, method=method)[0]
        assert np.allclose(a.P, b.P, atol=1e-6) and rotation_angle_deg(a.R, b.R) < 1e-6


def test_boxes_with_a_dims_tie():
    cube = Dims(100.0, 100.0, 100.0)
    res = render([dataclasses.replace(BoxPlacement(cube, 6, 10, 200, 150))], CAM, seed=1)
    dets = estimate_poses(res.image, CAM.to_calibration(), cube)
    assert [d.side for d in dets] == [6]


def test_a_blob_found_at_half_size_maps_to_the_full_frame_s_pixels():
    from app.pose.vision import Candidate

    small = Candidate((10, 20, 30, 8), np.array([[10, 20], [39, 20], [39, 27], [10, 27]], np.int32), 240.0,
                      2, (24.5, 23.5), 0.1, 29.0, 7.0)
    big = small.enlarged(2)
    assert big.bbox == (20, 40, 60, 16) and big.area == 960.0 and big.holes == 2 and big.shrunk == 2
    # A small pixel's centre is its 2 x 2 block's: pixel 10 covers full pixels 20 and 21.
    assert big.outline[0].tolist() == [20.5, 40.5] and big.centre == (49.5, 47.5)
    assert (big.theta, big.long_px, big.short_px) == (0.1, 58.0, 14.0)
    assert small.enlarged(1) is small


def test_the_quad_through_edge_points_is_the_rectangle_they_lie_on():
    from app.pose.estimate import _quad_through
    from app.pose.outline import EdgePoints

    corners = np.array([[100.0, 50.0], [300.0, 60.0], [296.0, 140.0], [96.0, 130.0]])
    t = np.linspace(0.15, 0.85, 24)
    sides = np.stack([corners[i] + t[:, None] * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
    valid = np.ones((4, 24), bool)
    valid[2, :22] = False  # two points left on one side: too few for a line
    edges = EdgePoints(sides, np.ones((4, 24), bool), 40.0, 200.0, [200.0, 80.0, 200.0, 80.0], 0.6)
    assert np.allclose(_quad_through(edges), corners, atol=1e-3)
    assert _quad_through(EdgePoints(sides, valid, 40.0, 200.0, [200.0, 80.0, 200.0, 80.0], 0.6)) is None


def test_a_side_without_paper_inside_it_is_named():
    from app.pose.outline import EdgePoints
    from app.pose.read_checks import MIN_SIDE_PAPER, side_without_paper

    surround, paper = 60.0, 220.0
    peaks = np.full((4, 24), paper)
    peaks[1, ::3] = 120.0  # beside a black cell a thin frame peaks lower on some profiles: still paper

    def edges(peaks: np.ndarray | None, valid: np.ndarray | None = None) -> EdgePoints:
        ok = np.ones((4, 24), bool) if valid is None else valid
        return EdgePoints(np.zeros((4, 24, 2)), ok, surround, paper, [200.0, 60.0] * 2, 0.5, peaks)

    assert side_without_paper(edges(peaks)) is None
    assert side_without_paper(edges(None)) is None  # not measured: nothing to say
    along_cardboard = peaks.copy()
    along_cardboard[3] = surround + 0.1 * (paper - surround)  # a box's edge: cardboard inside
    side, share = side_without_paper(edges(along_cardboard))
    assert side == 3 and share == pytest.approx(0.1) and share < MIN_SIDE_PAPER
    # Only the profiles that crossed an edge count.
    valid = np.ones((4, 24), bool)
    valid[3, :20] = False
    along_cardboard[3, 20:] = paper
    assert side_without_paper(edges(along_cardboard, valid)) is None


def _side_3_on_cardboard():
    """A read of side 3 (1, 0, 1, 1, 0) on cardboard at 100 around paper at 200 (a rise of 100 grey
    levels), and its nine samples a cell: paper, and ink far darker than the cardboard."""
    from app.pose.outline import EdgePoints
    from app.pose.vision import CellRead

    edges = EdgePoints(np.zeros((4, 24, 2)), np.ones((4, 24), bool), 100.0, 200.0, [1.0] * 4, 0.5)
    read = CellRead((1, 0, 1, 1, 0), (0.5,) * 5)
    return edges, read, np.array([[200.0] * 9, [30.0] * 9, [210.0] * 9, [205.0] * 9, [40.0] * 9])


def test_a_black_cell_lighter_than_the_surround_is_no_ink():
    from app.pose.read_checks import MAX_INK_OVER_SURROUND, ink_lighter_than_surround
    from app.pose.vision import CellRead

    edges, read, ink = _side_3_on_cardboard()
    assert ink_lighter_than_surround(read, ink, edges) is None  # ink far darker than cardboard
    black_box = ink.copy()
    black_box[[1, 4]] = 100.0  # ink as dark as a black box around the paper
    assert ink_lighter_than_surround(read, black_box, edges) is None
    band = ink.copy()
    band[4] = 150.0  # a greyer band of cardboard called black: half the rise above the surround
    band[4, 3] = 148.0  # its darkest sample counts
    over = ink_lighter_than_surround(read, band, edges)
    assert over == pytest.approx(0.48) and over > MAX_INK_OVER_SURROUND
    all_white = CellRead((1, 1, 1, 1, 1), (0.5,) * 5)  # no black cell: nothing to say
    assert ink_lighter_than_surround(all_white, band, edges) is None


def test_cells_apart_measures_the_paper_to_ink_step_in_the_edges_rise():
    from app.pose.read_checks import cells_apart, grey_marks

    edges, read, ink_on_paper = _side_3_on_cardboard()
    assert cells_apart(read, ink_on_paper, edges) == pytest.approx((200 - 40) / 100)
    assert grey_marks(read, ink_on_paper, edges) is None
    barcode = ink_on_paper.copy()
    barcode[[1, 4]] = 160.0  # a barcode's bars blurred to grey
    barcode[1, 0] = 20.0  # one dark sample does not move a cell's median
    assert cells_apart(read, barcode, edges) == pytest.approx(0.4)
    assert grey_marks(read, barcode, edges) == pytest.approx(0.4)

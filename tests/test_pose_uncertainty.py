"""The 95 % bounds (app/pose/uncertainty.py): they follow the measurement, and the `uncertain` gate."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.models import Pose, PoseUncertainty
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import detection_to_pose, estimate_poses
from app.pose.uncertainty import (
    CONTRAST_REF,
    PINHOLE,
    THESIS,
    CalibrationQuality,
    EdgeEvidence,
    ThesisEvidence,
    bounds,
    calibration_quality,
    cells_weight,
    offset_radius_95,
    pinhole_evidence,
    pinhole_sigmas,
    radius_95,
    snapped_height_95,
    thesis_sigmas,
)
from app.sim.render import BoxPlacement, CameraModel, Photometry, render
from app.trust import gate

pytestmark = pytest.mark.timeout(120)

CAM = CameraModel.thesis_bench(
    640, 480, tilt_deg=8, tilt_dir_deg=30, dist_coeffs=(-0.15, 0.04, 0.0, 0.0, 0.0)
)
DIMS = Dims(140.0, 90.0, 55.0)
SEEDS = range(8)


def _bounds(dims: Dims, photometry: Photometry, calibration=None, method: str = "pinhole") -> np.ndarray:
    """xy_95 and angle_95_deg of one box at a few places and angles, one row per frame."""
    cal = calibration or CAM.to_calibration()
    out = []
    for seed in SEEDS:
        box = BoxPlacement(dims, 1 + seed % 6, 37.0 * seed, 150.0 + 12 * seed, 110.0 + 9 * seed)
        res = render([box], CAM, photometry=photometry, seed=seed)
        dets = estimate_poses(res.image, cal, dims, method=method)
        assert len(dets) == 1, seed
        u = dets[0].uncertainty
        assert u is not None
        out.append((u.xy_95, u.angle_95_deg))
    return np.array(out)


def test_wider_with_more_blur_and_noise():
    clean = _bounds(DIMS, Photometry(blur_sigma=0.5, noise_sigma=1.0))
    rough = _bounds(DIMS, Photometry(blur_sigma=1.8, noise_sigma=8.0))
    assert np.median(rough[:, 0]) > 2 * np.median(clean[:, 0])
    assert np.median(rough[:, 1]) > 2 * np.median(clean[:, 1])
    assert np.mean(rough[:, 0] > clean[:, 0]) >= 0.75  # frame by frame too, not only on average


def test_wider_with_a_smaller_pattern():
    big = _bounds(DIMS, Photometry())
    small = _bounds(Dims(70.0, 45.0, 30.0), Photometry())
    assert np.median(small[:, 0]) > 1.5 * np.median(big[:, 0])
    assert np.median(small[:, 1]) > 1.5 * np.median(big[:, 1])


def _with_errors(rms: float | None, std: list[float] | None = None):
    doc = CAM.to_calibration().to_file()
    if rms is not None:
        doc["rms"] = rms
    if std is not None:
        doc["std_dev_intrinsics"] = std
    return calibration_from_dict(doc)


def test_wider_with_a_worse_calibration():
    exact = _bounds(DIMS, Photometry(), _with_errors(None))
    good = _bounds(DIMS, Photometry(), _with_errors(0.1))
    poor = _bounds(DIMS, Photometry(), _with_errors(1.0))
    assert np.all(good[:, 0] > exact[:, 0]) and np.all(poor[:, 0] > good[:, 0])
    assert np.all(poor[:, 1] > good[:, 1])
    # The principal point's own sigma counts as well.
    shaky = _bounds(DIMS, Photometry(), _with_errors(0.1, [1.0, 1.0, 2.0, 2.0, 0.01, 0.01, 0.0, 0.0, 0.0]))
    assert np.all(shaky[:, 0] > good[:, 0])


def test_calibration_file_carries_its_errors_and_round_trips():
    cal = _with_errors(0.2, [1.0, 1.1, 0.5, 0.4, 0.001, 0.002, 0.0001, 0.0001, 0.003])
    doc = cal.to_file()
    assert doc["rms"] == 0.2 and doc["std_dev_intrinsics"][2] == 0.5
    again = calibration_from_dict(doc)
    q = calibration_quality(again)
    assert q.rms_px == 0.2 and q.principal_std_px == pytest.approx(np.hypot(0.5, 0.4))
    assert calibration_quality(CAM.to_calibration()) == CalibrationQuality()


def test_exact_calibration_and_known_height_give_no_z_bound_but_a_measured_height_does():
    u = bounds(0.01, 0.02, 1e-4, unit_px=0.5, pattern_px=100, calibration=CalibrationQuality())
    assert u.z_95 == 0.0
    assert bounds(
        0.01, 0.02, 1e-4, unit_px=0.5, pattern_px=100, calibration=CalibrationQuality(), height_sigma=1.0
    ).z_95 == pytest.approx(1.96, abs=0.01)


def test_a_sure_snap_adds_nothing_to_z_and_a_doubtful_one_its_alternative():
    supports = [(0.0, 0), (100.0, 1), (104.0, 2), (300.0, 1)]
    # The measurement at 1 mm sigma, 0.3 mm off the surface: the next support is 100 sigmas away.
    assert snapped_height_95(0.3, 1.0, 0.0, supports, 2.0) == 0.0
    # Between two stack levels 4 mm apart with a 3 mm sigma: either may be true, the bound says so.
    assert snapped_height_95(101.0, 3.0, 100.0, supports, 2.0) == pytest.approx(4.0)
    # A sharper measurement settles it again.
    assert snapped_height_95(100.2, 0.5, 100.0, supports, 2.0) == 0.0
    # A measurement of its own sigma 0.5 mm, 10 mm from the support it snapped to (the decisions'
    # 3 mm sigma kept it): the box may rest on something not given, and the bound reaches the
    # measured support and 1.96 of its sigmas beyond; within 3 own sigmas it adds nothing.
    assert snapped_height_95(10.0, 3.0, 0.0, supports, 2.0, own_sigma=0.5) == pytest.approx(10.98, abs=0.01)
    assert snapped_height_95(1.4, 3.0, 0.0, supports, 2.0, own_sigma=0.5) == 0.0
    # ... and the snap's bound enters z_95 beside the calibration's share.
    u = bounds(0.01, 0.02, 1e-4, unit_px=0.5, pattern_px=100, calibration=CalibrationQuality(), height_95=4.0)
    assert u.z_95 == pytest.approx(4.0)


def test_a_height_error_widens_xy_by_its_lever():
    # A face 400 mm from the camera's foot, 800 mm under the camera: 0.5 mm of x, y per mm of height.
    base = dict(unit_px=0.5, pattern_px=100, calibration=CalibrationQuality())
    known = bounds(0.01, 0.01, 1e-4, **base, lever=0.5)
    assert known.xy_95 == pytest.approx(bounds(0.01, 0.01, 1e-4, **base).xy_95)  # no height error: none
    measured = bounds(0.01, 0.01, 1e-4, **base, height_sigma=2.0, lever=0.5)
    assert measured.xy_95 == pytest.approx(np.hypot(known.xy_95, 0.5 * 1.96 * 2.0), rel=1e-4)
    snapped = bounds(0.01, 0.01, 1e-4, **base, height_95=30.0, lever=0.5)  # a doubtful snap: 30 mm
    assert snapped.xy_95 > 15.0
    assert bounds(0.01, 0.01, 1e-4, **base, height_95=30.0, lever=0.0).xy_95 == pytest.approx(known.xy_95)


def test_a_distorted_outline_widens_xy_and_yaw():
    ev = EdgeEvidence(
        (0.05,) * 4, (20,) * 4, (100.0, 10.0, 100.0, 10.0), (80.0, 22.0, 80.0, 22.0), 0, 60.0, 0.7, 0.6, 85.0
    )
    a, b, angle = pinhole_sigmas(ev)
    a2, b2, angle2 = pinhole_sigmas(replace(ev, size_error=0.05))
    assert a2 > a and b2 > b and angle2 > angle  # a stretched side tilts the fitted line too
    a3, b3, angle3 = pinhole_sigmas(replace(ev, skew_rad=np.radians(5.0)))
    assert angle3 > 1.5 * angle and (a3, b3) == (a, b)


def test_a_rectangle_inferred_from_three_sides_widens_the_yaw_alone():
    seen = EdgeEvidence(
        (0.05,) * 4, (20,) * 4, (100.0, 10.0, 100.0, 10.0), (80.0, 22.0, 80.0, 22.0), 0, 60.0, 0.7, 1.6, 85.0
    )
    # side 3 (a short one: roll 0) without points, the blur having hidden the frame at bit 4's end
    inferred = replace(seen, points=(20, 20, 20, 0), span_var=(100.0, 10.0, 100.0, 0.0))
    a, b, angle = pinhole_sigmas(inferred)
    a1, b1, angle1 = pinhole_sigmas(inferred, c=replace(PINHOLE, one_end_angle=1.0))
    assert (a, b) == (a1, b1)
    assert angle == pytest.approx(PINHOLE.one_end_angle * angle1) and PINHOLE.one_end_angle > 1.2
    # a rectangle with every side seen keeps its yaw
    assert pinhole_sigmas(seen)[2] == pinhole_sigmas(seen, c=replace(PINHOLE, one_end_angle=1.0))[2]


def test_tilted_short_sides_widen_the_yaw_alone():
    whole = EdgeEvidence(
        (0.05,) * 4, (20,) * 4, (100.0, 10.0, 100.0, 10.0), (80.0, 22.0, 80.0, 22.0), 0, 60.0, 0.7, 1.6, 85.0
    )
    tilted = replace(whole, tilted_ends=True)
    a, b, angle = pinhole_sigmas(tilted)
    assert (a, b) == pinhole_sigmas(whole)[:2]
    assert angle == pytest.approx(PINHOLE.tilted_end_angle * pinhole_sigmas(whole)[2])
    assert PINHOLE.tilted_end_angle > 1.1
    # and the evidence carries the flag from the fit to the bound
    pts = np.zeros((4, 24, 2))
    for i, (x0, y0, x1, y1) in enumerate(((0, 0, 55, 0), (55, 0, 55, 15), (55, 15, 0, 15), (0, 15, 0, 0))):
        pts[i, :, 0], pts[i, :, 1] = np.linspace(x0, x1, 24), np.linspace(y0, y1, 24)
    args = (pts, np.ones((4, 24), bool), (1.0, 0.0), 0, [55.0, 15.0, 55.0, 15.0], 1.0, 0.6, 55.0, 55.0)
    assert pinhole_evidence(*args, tilted_ends=True).tilted_ends and not pinhole_evidence(*args).tilted_ends


def test_a_rectangle_inferred_from_three_sides_is_placed_by_its_seen_short_side_alone():
    # Centred half the box's pattern length from the seen short side: that side's offset error is the
    # centre's, where a rectangle with both short sides seen averages the two (half the sigma).
    ev = EdgeEvidence(
        (0.05,) * 4, (20,) * 4, (100.0, 10.0, 100.0, 10.0), (80.0, 22.0, 80.0, 22.0), 0, 60.0, 0.7, 0.6, 85.0
    )
    no_floor = replace(PINHOLE, floor_px=0.0, bias_px=0.0, one_end_xy=1.0)
    a_seen, b_seen, _ = pinhole_sigmas(ev, c=no_floor)
    for missing in (1, 3):
        points = tuple(0 if i == missing else 20 for i in range(4))
        a, b, _ = pinhole_sigmas(replace(ev, points=points), c=no_floor)
        assert a == pytest.approx(math.sqrt(2.0) * a_seen) and b == pytest.approx(b_seen)
        # and the fitted widening of such rectangles' centre, both ways
        widened = replace(no_floor, one_end_xy=PINHOLE.one_end_xy)
        a_w, b_w, _ = pinhole_sigmas(replace(ev, points=points), c=widened)
        assert a_w == pytest.approx(PINHOLE.one_end_xy * a) and b_w == pytest.approx(PINHOLE.one_end_xy * b)


def test_the_cells_centre_narrows_the_sigma_along_the_pattern_alone():
    # Under blur the cells' steps place the centre along the pattern too (app.pose.cell_pitch): two
    # independent places, weighed by their variances.
    ev = EdgeEvidence(
        (0.2,) * 4, (20,) * 4, (100.0, 10.0, 100.0, 10.0), (80.0, 22.0, 80.0, 22.0), 0, 60.0, 0.7, 1.4, 85.0
    )
    a, b, angle = pinhole_sigmas(ev)
    a2, b2, angle2 = pinhole_sigmas(replace(ev, cells_sigma=a / PINHOLE.cells_along))
    assert a2 == pytest.approx(a / math.sqrt(2.0)) and (b2, angle2) == (b, angle)
    assert cells_weight(ev) == 0.0
    # Under that blur a size error is mostly the thin frame's bias, alike on every side: its term is
    # scaled by size_cells where the cells placed the centre.
    stretched = replace(ev, size_error=0.05)
    b_outline = pinhole_sigmas(stretched)[1]
    b_cells = pinhole_sigmas(replace(stretched, cells_sigma=0.05))[1]
    b_unscaled = pinhole_sigmas(replace(stretched, cells_sigma=0.05), c=replace(PINHOLE, size_cells=1.0))[1]
    assert b_unscaled == pytest.approx(b_outline) and (b_cells < b_outline) == (PINHOLE.size_cells < 1.0)
    weights = [cells_weight(replace(ev, cells_sigma=s)) for s in (1e-4, 0.05, 0.5, 50.0)]
    assert weights[0] > 0.99 and weights[-1] < 0.01 and weights == sorted(weights, reverse=True)


def test_radius_95_between_one_axis_and_a_circle():
    assert radius_95(1.0, 0.0) == pytest.approx(1.96, abs=1e-3)
    assert radius_95(1.0, 1.0) == pytest.approx(2.4477, abs=1e-3)
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(200_000, 2)) * [1.0, 0.5]
    assert np.quantile(np.hypot(*xy.T), 0.95) == pytest.approx(radius_95(1.0, 0.5), rel=0.01)


@pytest.mark.parametrize("offset", [0.0, 0.4, 1.0, 2.5, 6.0, 11.9, 30.0])
def test_offset_radius_95_is_the_quantile_of_a_normal_about_an_offset(offset):
    rng = np.random.default_rng(1)
    xy = rng.normal(size=(400_000, 2)) * 0.7 + [offset * 0.7, 0.0]
    assert np.quantile(np.hypot(*xy.T), 0.95) == pytest.approx(offset_radius_95(offset * 0.7, 0.7), rel=0.005)
    assert offset_radius_95(0.0, 1.0) == pytest.approx(radius_95(1.0, 1.0), rel=1e-3)
    assert offset_radius_95(3.0, 0.0) == 3.0


def _thesis_bounds(ev: ThesisEvidence) -> PoseUncertainty:
    offset, sigma, angle = thesis_sigmas(ev)
    return bounds(
        sigma,
        sigma,
        angle,
        unit_px=ev.unit_px,
        pattern_px=ev.pattern_px,
        calibration=CalibrationQuality(),
        offset=offset,
    )


def test_thesis_bound_is_its_measured_perspective_bias_and_the_blob_s_staircase():
    ev = ThesisEvidence(perspective_bias=0.3, unit_px=0.5, length=55.0, pattern_px=110.0, contrast=120.0)
    assert thesis_sigmas(ev)[0] == pytest.approx(THESIS.perspective_scale * 0.3)
    base = _thesis_bounds(ev)
    assert base.xy_95 > THESIS.perspective_scale * 0.3  # never inside the bias
    # wider with a larger bias, a coarser pixel on a smaller blob, a fainter blob
    for worse in (
        replace(ev, perspective_bias=0.6),
        replace(ev, unit_px=1.0, pattern_px=55.0),
        replace(ev, contrast=40.0),
    ):
        assert _thesis_bounds(worse).xy_95 > base.xy_95, worse
        assert _thesis_bounds(worse).angle_95_deg >= base.angle_95_deg, worse
    # records made before the contrast was kept: the staircase at the reference contrast
    assert thesis_sigmas(replace(ev, contrast=0.0)) == thesis_sigmas(replace(ev, contrast=CONTRAST_REF))


def test_a_thesis_blob_square_to_the_pixel_grid_widens_its_staircase():
    # its staircase's steps line up along the side instead of averaging out (`ThesisConstants.grid_xy`)
    ev = ThesisEvidence(perspective_bias=0.05, unit_px=0.5, length=55.0, pattern_px=110.0, contrast=120.0)
    assert THESIS.grid_xy > 0 and THESIS.grid_angle > 0
    unknown = thesis_sigmas(ev)
    square = thesis_sigmas(replace(ev, grid_cycles=0.1))
    slanted = thesis_sigmas(replace(ev, grid_cycles=60.0))
    assert square[1] > 1.3 * unknown[1] and square[2] > 1.3 * unknown[2]
    assert slanted == pytest.approx(unknown, rel=0.02)
    assert square[0] == unknown[0]  # the perspective bias is the rectangle's, whatever the grid


def test_thesis_method_bounds_wider_than_pinhole():
    pin = _bounds(DIMS, Photometry())
    thesis = _bounds(DIMS, Photometry(), method="thesis")
    assert np.median(thesis[:, 0]) > 3 * np.median(pin[:, 0])


def test_pose_json_carries_the_bounds():
    box = BoxPlacement(DIMS, 2, 80.0, 200.0, 150.0)
    res = render([box], CAM, seed=1)
    det = estimate_poses(res.image, CAM.to_calibration(), DIMS)[0]
    pose = detection_to_pose(det, epc=None, units="mm", captured_at=None, frame=None)
    doc = pose.model_dump(mode="json")
    assert set(doc["uncertainty"]) == {"xy_95", "z_95", "angle_95_deg"}
    assert 0 < doc["uncertainty"]["xy_95"] < 1.0  # a good view: well under a millimetre
    assert doc["quality"]["pattern_px"] > 0  # the raw figures stay


def _pose(xy_95: float) -> Pose:
    return Pose(
        epc="3034257BF7194E4000003039",
        P=[1.0, 2.0, 3.0],
        R=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        units="mm",
        side=5,
        theta_deg=0.0,
        delta_deg=0.0,
        euler_xyz_deg=[0, 0, 0],
        euler_zyz_deg=[0, 0, 0],
        quaternion=[1, 0, 0, 0],
        image_px=[1, 2],
        dims=None,
        captured_at=None,
        frame=1,
        method="pinhole",
        uncertainty=PoseUncertainty(xy_95=xy_95, z_95=0.0, angle_95_deg=0.1),
    )


def test_gate_raises_and_clears_uncertain():
    limit = 0.5
    sequence = [gate(_pose(x), limit) for x in (0.1, 0.8, 0.4)]
    assert [p.status for p in sequence] == ["ok", "uncertain", "ok"]
    raised = sequence[1]
    assert raised.P == [1.0, 2.0, 3.0] and raised.R is not None  # still given
    assert "xy_95 0.8 mm exceeds the limit of 0.5 mm" in (raised.detail or "")
    assert gate(_pose(0.8), None).status == "ok"  # unset = off
    assert gate(_pose(0.8).model_copy(update={"status": "ambiguous"}), limit).status == "ambiguous"


def test_a_side_square_to_the_pixel_grid_widens_xy_and_yaw():
    # Its profiles share one sub-pixel phase, so their errors are correlated and do not average out
    # along it (`PinholeConstants.grid_xy`, `grid_angle`, `grid_cycles`).
    ev = EdgeEvidence(
        (0.05,) * 4, (20,) * 4, (100.0, 10.0, 100.0, 10.0), (80.0, 22.0, 80.0, 22.0), 0, 60.0, 0.7, 0.6, 85.0
    )
    assert PINHOLE.grid_xy > 0 and PINHOLE.grid_angle > 0
    a, b, angle = pinhole_sigmas(ev)
    square = pinhole_sigmas(replace(ev, grid_cycles=(0.1, 0.05, 0.1, 0.05)))
    slanted = pinhole_sigmas(replace(ev, grid_cycles=(40.0, 11.0, 40.0, 11.0)))
    assert square[0] > 1.5 * a and square[1] > 1.5 * b and square[2] > 1.5 * angle
    assert slanted == pytest.approx((a, b, angle), rel=0.02)  # many cycles: the errors average out
    # the yaw: 1 + grid_angle times the long sides' mean coherence
    w = math.exp(-((0.1 / PINHOLE.grid_cycles) ** 2))
    assert square[2] == pytest.approx(angle * (1 + PINHOLE.grid_angle * w))
    # the long sides' crossing sets the yaw's term and the centre's across them; the short sides'
    # the centre's along the pattern
    long_square = pinhole_sigmas(replace(ev, grid_cycles=(0.1, 40.0, 0.1, 40.0)))
    assert long_square[2] == pytest.approx(square[2])
    assert long_square[1] == pytest.approx(square[1]) and long_square[0] == pytest.approx(a, rel=1e-3)


def test_grid_cycles_count_the_pixels_a_side_crosses_across_the_grid():
    from app.pose.outline import grid_cycles

    pts = np.zeros((4, 24, 2))
    ends = ((0, 0, 60, 0.4), (60, 0.4, 60, 16.4), (60, 16.4, 0, 16), (10, 10, 30, 30))
    for i, (x0, y0, x1, y1) in enumerate(ends):
        pts[i, :, 0], pts[i, :, 1] = np.linspace(x0, x1, 24), np.linspace(y0, y1, 24)
    kept = np.ones((4, 24), bool)
    kept[2, 18:] = False  # the last points of side 2 trimmed: its kept span ends earlier
    cycles = grid_cycles(pts, kept)
    assert cycles[0] == pytest.approx(0.4) and cycles[1] == pytest.approx(0.0)
    assert cycles[2] == pytest.approx(0.4 * 17 / 23) and cycles[3] == pytest.approx(20.0)
    kept[3, 1:] = False
    assert grid_cycles(pts, kept)[3] == 0.0  # a side with one point crosses nothing


def test_a_box_square_to_the_camera_gets_the_grid_terms_and_one_at_an_angle_does_not():
    cam = CameraModel.thesis_bench(640, 480)
    cycles, widened = {}, {}
    for phi in (0.6, 30.0):
        box = BoxPlacement(DIMS, 1, phi, 200.0, 150.0)
        res = render([box], cam, photometry=Photometry(blur_sigma=0.5, noise_sigma=1.0), seed=3)
        (det,) = estimate_poses(res.image, cam.to_calibration(), DIMS)
        ev = det.evidence
        assert isinstance(ev, EdgeEvidence)
        cycles[phi] = [ev.grid_cycles[(ev.roll + k) % 4] for k in (0, 2)]
        # and the bound the pose carries follows: wider for the square box than without the terms
        with_terms, without = pinhole_sigmas(ev), pinhole_sigmas(replace(ev, grid_cycles=()))
        widened[phi] = (with_terms[1] / without[1], with_terms[2] / without[2])  # across, yaw
    assert max(cycles[0.6]) < 1.5 and min(cycles[30.0]) > 20.0
    assert min(widened[0.6]) > 1.15 and widened[30.0] == pytest.approx((1.0, 1.0), abs=1e-6)

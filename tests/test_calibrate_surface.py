"""The surface frame from the board lying on the shelf, and boxes posed through the recovered file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.calibrate.board import BoardDetector, BoardSpec
from app.calibrate.intrinsics import calibrate_views
from app.calibrate.surface import SurfaceError, board_to_env, surface_calibration, tilt_deg
from app.calibrate.synthetic import Intrinsics, render_views, shelf_board_quad, view_poses
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import estimate_poses
from app.pose.rotation import rotation_angle_deg
from app.sim.render import BoxPlacement, CameraModel, render, render_quads

SPEC = BoardSpec(squares_x=7, squares_y=5, square_mm=30, marker_mm=22)
A3 = BoardSpec(squares_x=9, squares_y=7, square_mm=40, marker_mm=30)  # covers most of the bench's view


@pytest.mark.parametrize("rotate", [0, 90, 180, 270])
def test_board_to_env_frame(rotate):
    w, h = SPEC.size_mm
    a, b = board_to_env(SPEC, (40.0, 25.0), rotate, 3.0)
    env = lambda p: a @ np.asarray(p, float) + b  # noqa: E731
    # The print's bottom-left corner is the origin (raised by the board's thickness).
    assert np.allclose(env([0, h, 0]), [40, 25, 3])
    c, s = np.cos(np.radians(rotate)), np.sin(np.radians(rotate))
    # Along the rows (board X) is the surface's X turned by `rotate`; up the print is Y turned likewise.
    assert np.allclose(env([w, h, 0]) - env([0, h, 0]), w * np.array([c, s, 0]), atol=1e-9)
    assert np.allclose(env([0, 0, 0]) - env([0, h, 0]), h * np.array([-s, c, 0]), atol=1e-9)
    # OpenCV's board Z points into the board: a point in front of the print is above the shelf.
    assert env([0, h, -10])[2] == pytest.approx(13.0)
    assert np.isclose(np.linalg.det(a), 1.0)  # a rotation: the environment stays right-handed
    with pytest.raises(ValueError, match="rotate"):
        board_to_env(SPEC, (0, 0), 45, 0)


def _bench(tilt, tilt_dir, dist=(-0.15, 0.05, 0.001, -0.001, 0.0)):
    return CameraModel.thesis_bench(640, 480, tilt_deg=tilt, tilt_dir_deg=tilt_dir, dist_coeffs=dist)


def _shelf_detection(cam, origin, rotate, thickness=0.0, seed=0, spec=SPEC):
    quad = shelf_board_quad(spec, origin=origin, rotate_deg=rotate, thickness=thickness)
    img = render_quads([quad], cam, rng=np.random.default_rng(seed))
    return img, BoardDetector(spec).detect(img)


def _plane_px_error(a, b, image_size, pixels=None):
    """Largest pixel distance between where two calibrations image the same shelf points: those seen by
    `b` at `pixels`, or at a 7x5 grid over the image."""
    if pixels is None:
        w, h = image_size
        pixels = np.array([[x, y] for x in np.linspace(20, w - 20, 7) for y in np.linspace(20, h - 20, 5)])
    xy = b.ideal_to_plane(b.undistort_px(np.asarray(pixels, float)), 0.0)
    pts = np.c_[xy, np.zeros(len(xy))]
    return float(np.max(np.linalg.norm(a.project(pts) - b.project(pts), axis=1)))


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("tilt", "origin", "rotate"),
    [(0.0, (100.0, 80.0), 0), (12.0, (300.0, 50.0), 90), (8.0, (330.0, 260.0), 180)],
)
def test_surface_pose_recovered_with_true_intrinsics(tilt, origin, rotate):
    cam = _bench(tilt, 35.0)
    _, det = _shelf_detection(cam, origin, rotate)
    assert det.count >= 20
    res = surface_calibration(
        det, SPEC, cam.camera_matrix, cam.dist_coeffs, cam.image_size, origin=origin, rotate_deg=rotate
    )
    true = cam.to_calibration()
    rec = res.calibration
    assert res.rms < 0.3
    # One A4 board seen nearly face-on leaves tilt and sideways shift trading off (~0.2° for 0.06 px of
    # corner noise); what the file must get right is where the shelf is imaged.
    assert rotation_angle_deg(rec.rotation, true.rotation) < 0.35
    assert np.linalg.norm(rec.camera_centre - true.camera_centre) < 5.0
    # Where the board lies the shelf is imaged within a few tenths of a pixel; out at the image's corners
    # the small board's frame is extrapolated.
    assert _plane_px_error(rec, true, cam.image_size, det.image_points) < 0.3
    assert _plane_px_error(rec, true, cam.image_size) < 1.0
    assert tilt_deg(rec) == pytest.approx(tilt, abs=0.35)
    # The file it writes is a valid SPEC §6 pinhole file with the same numbers.
    back = calibration_from_dict(json.loads(json.dumps(rec.to_file())))
    assert np.allclose(back.tvec, rec.tvec) and back.rms == pytest.approx(res.rms, abs=1e-4)


@pytest.mark.timeout(60)
def test_surface_in_inches_and_thick_board():
    cam = _bench(6.0, 200.0)
    _, det = _shelf_detection(cam, (120.0, 90.0), 270, thickness=6.35)
    res_mm = surface_calibration(
        det,
        SPEC,
        cam.camera_matrix,
        cam.dist_coeffs,
        cam.image_size,
        origin=(120.0, 90.0),
        rotate_deg=270,
        thickness=6.35,
    )
    res_in = surface_calibration(
        det,
        SPEC,
        cam.camera_matrix,
        cam.dist_coeffs,
        cam.image_size,
        units="in",
        origin=(120.0 / 25.4, 90.0 / 25.4),
        rotate_deg=270,
        thickness=0.25,
    )
    true = cam.to_calibration()
    assert np.linalg.norm(res_mm.calibration.camera_centre - true.camera_centre) < 5.0
    assert res_in.calibration.units == "in"
    assert np.allclose(res_in.calibration.tvec * 25.4, res_mm.calibration.tvec, atol=1e-6)
    assert np.allclose(res_in.calibration.rvec, res_mm.calibration.rvec)
    assert res_in.rms == pytest.approx(res_mm.rms, abs=1e-6)
    # Ignoring the thickness puts the shelf 6.35 mm too high: the camera comes out that much lower.
    res_thin = surface_calibration(
        det, SPEC, cam.camera_matrix, cam.dist_coeffs, cam.image_size, origin=(120.0, 90.0), rotate_deg=270
    )
    drop = true.camera_centre[2] - res_thin.calibration.camera_centre[2]
    assert drop == pytest.approx(6.35, abs=1.0)


def test_too_few_corners_is_an_error():
    cam = _bench(0.0, 0.0)
    _, det = _shelf_detection(cam, (100.0, 80.0), 0)
    few = type(det)(det.image_points[:4], det.ids[:4], det.object_points[:4], det.markers)
    with pytest.raises(SurfaceError, match="only 4 board corners"):
        surface_calibration(few, SPEC, cam.camera_matrix, cam.dist_coeffs, cam.image_size)


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("seed", "tilt"), [(0, 0.0), (1, 10.0)])
def test_box_posed_with_recovered_calibration_matches_true_one(seed, tilt):
    """The whole job: intrinsics from 12 views of the A4 board, the surface from an A3 board on the shelf
    (docs/calibration.md: the A4 board alone, face-on, gives up to ~0.6 mm), then boxes posed with that
    file land within 0.5 mm and 0.2° of the poses computed with the true camera."""
    rng = np.random.default_rng(seed)
    cam = _bench(tilt, 140.0 * seed + 20.0, dist=(-0.18, 0.06, 0.0008, -0.0012, 0.0))
    intr = Intrinsics(cam.camera_matrix, cam.dist_coeffs, cam.image_size)
    detector = BoardDetector(SPEC)
    images = render_views(intr, SPEC, view_poses(intr, SPEC, 12, rng), seed=seed)
    res = calibrate_views(
        detector, [(f"v{i}", detector.detect(im), None) for i, im in enumerate(images)], cam.image_size
    )
    origin = (float(rng.uniform(15, 30)), float(rng.uniform(5, 15)))
    _, det = _shelf_detection(cam, origin, 0, seed=seed, spec=A3)
    assert det.count >= 40
    surf = surface_calibration(det, A3, res.camera_matrix, res.dist_coeffs, cam.image_size, origin=origin)
    recovered, true = surf.calibration, cam.to_calibration()
    posed = 0
    for i in range(3):
        dims = Dims.sorted(*rng.uniform([100, 70, 40], [150, 100, 70]))
        box = BoxPlacement(
            dims,
            int(rng.integers(1, 7)),
            float(rng.uniform(0, 360)),
            float(rng.uniform(120, 290)),
            float(rng.uniform(90, 215)),
        )
        scene = render([box], cam, seed=seed * 10 + i)
        with_true = estimate_poses(scene.image, true, dims)
        with_rec = estimate_poses(scene.image, recovered, dims)
        assert len(with_true) == 1 and len(with_rec) == 1, f"box {i}: pattern not found"
        assert np.linalg.norm(with_rec[0].P - with_true[0].P) < 0.5
        assert rotation_angle_deg(with_rec[0].R, with_true[0].R) < 0.2
        posed += 1
    assert posed == 3

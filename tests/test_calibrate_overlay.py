"""The check overlay: grid, axes and zones drawn where the calibration says the camera sees them."""

from __future__ import annotations

import numpy as np
import pytest

from app.calibrate.fov import build_fov
from app.calibrate.overlay import draw_check, project
from app.pose.calibration import CalibrationError
from app.sim.render import CameraModel


def _cam(dist=(-0.3, 0.08, 0.0, 0.0, 0.0), tilt=8.0):
    """A camera 600 mm up over (120, 90), seeing about 414 x 310 mm: the origin well inside the image."""
    return CameraModel.looking_at(
        (120.0, 90.0), 600.0, (640, 480), view_width=414.0, tilt_deg=tilt, tilt_dir_deg=30.0, dist_coeffs=dist
    )


def _px(img, p):
    x, y = round(p[0]), round(p[1])
    return img[y - 1 : y + 2, x - 1 : x + 2].reshape(-1, 3).max(axis=0).astype(int)  # B, G, R near p


def test_project_matches_opencv_and_refuses_what_the_camera_cannot_see():
    calib = _cam().to_calibration()
    pts = np.array([[100.0, 100.0, 0.0], [250.0, 40.0, 0.0], [200.0, 150.0, 80.0]])
    raw, valid = project(calib, pts)
    assert valid.all()
    assert np.allclose(raw, calib.project(pts), atol=1e-3)
    # Far off the view the polynomial distortion folds back into the image; such points are not drawn.
    far = np.array([[2000.0, 150.0, 0.0], [-900.0, -900.0, 0.0], [200.0, 150.0, 5000.0]])
    assert not project(calib, far)[1].any()


@pytest.mark.timeout(30)
def test_grid_axes_and_zone_land_where_the_camera_images_them():
    calib = _cam().to_calibration()
    img = np.full((480, 640, 3), 18, np.uint8)
    rep = draw_check(img, calib, grid=50.0, zones=[(150.0, 100.0, 250.0, 200.0)])
    out = rep.image
    assert rep.grid == 50.0 and rep.origin_visible
    assert out.shape == img.shape and not np.shares_memory(out, img)
    # Grid lines: on intersections and halfway along a line (curved by the lens), not in the cells.
    on = np.array([[100.0, 100.0, 0], [250.0, 210.0, 0], [-50.0, -25.0, 0], [0.0, 175.0, 0]])
    for p in calib.project(on):
        b, g, r = _px(out, p)
        assert b > 150 and g > 150, p
    cells = np.array([[125.0, 75.0, 0], [275.0, 225.0, 0], [-75.0, 25.0, 0]])
    for p in calib.project(cells):
        assert _px(out, p).max() < 60, p
    # The zone is tinted yellow inside, and left alone outside.
    b, g, r = out[tuple(np.round(calib.project(np.array([[175.0, 125.0, 0]]))[0][::-1]).astype(int))]
    assert g > 60 and r > 60 and b < 40
    # Axes: X red, Y green, Z blue (Z at a height: it leaves the surface).
    b, g, r = _px(out, calib.project(np.array([[70.0, 0.0, 0.0]]))[0])
    assert r > 200 and g < 120
    b, g, r = _px(out, calib.project(np.array([[0.0, 70.0, 0.0]]))[0])
    assert g > 200 and r < 120
    b, g, r = _px(out, calib.project(np.array([[0.0, 0.0, 60.0]]))[0])
    assert b > 200 and r < 120


def test_lines_follow_the_lens_not_the_chord():
    cam = CameraModel.thesis_bench(640, 480, dist_coeffs=(-0.35, 0.1, 0.0, 0.0, 0.0))
    calib = cam.to_calibration()
    out = draw_check(np.zeros((480, 640, 3), np.uint8), calib, grid=50.0, axis_length=1.0).image
    # The line Y = 0 along the image's bottom edge bows under barrel distortion: its middle is drawn
    # where the lens puts it, pixels off the straight chord between its ends.
    ends = calib.project(np.array([[45.0, 0.0, 0.0], [405.0, 0.0, 0.0]]))
    mid = calib.project(np.array([[225.0, 0.0, 0.0]]))[0]
    chord_y = ends[:, 1].mean()
    assert abs(mid[1] - chord_y) > 5
    assert _px(out, mid)[:2].min() > 150
    assert _px(out, np.array([mid[0], chord_y])).max() < 60


def test_fov_overlay():
    check = build_fov(
        units="in",
        image_size=(320, 240),
        l_fov=16.0,
        w_fov=12.0,
        x_fov=-2.0,
        y_fov=-1.0,
        alpha1_deg=90.0,
        alpha2_deg=90.0,
        beta1_deg=90.0,
        beta2_deg=90.0,
    )
    calib = check.calibration
    rep = draw_check(np.zeros((240, 320, 3), np.uint8), calib, grid=2.0, zones=[(4.0, 3.0, 8.0, 6.0)])
    assert rep.visible_bounds == pytest.approx((-2.0, -1.0, 14.0, 11.0), abs=0.05)

    def px(x, y):  # SPEC §5: X along columns from the left edge, Y up from the bottom edge
        return np.array([(x + 2.0) / 16.0 * 320 - 0.5, 240 - 0.5 - (y + 1.0) / 12.0 * 240])

    for x, y in ((2.0, 2.0), (6.0, 8.0), (10.0, 4.0)):
        b, g, r = _px(rep.image, px(x, y))
        assert b > 150 and g > 150
    b, g, r = rep.image[tuple(np.round(px(5.0, 4.5)[::-1]).astype(int))]
    assert g > 60 and r > 60
    b, g, r = _px(rep.image, px(3.0, 0.0))
    assert r > 200


def test_wrong_image_size_and_bad_grid():
    calib = _cam().to_calibration()
    with pytest.raises(CalibrationError, match="640x480"):
        draw_check(np.zeros((240, 320, 3), np.uint8), calib, grid=50.0)
    with pytest.raises(ValueError, match="grid"):
        draw_check(np.zeros((480, 640, 3), np.uint8), calib, grid=0.0)
    # A grid too fine to draw is coarsened, and says so.
    rep = draw_check(np.zeros((480, 640, 3), np.uint8), calib, grid=0.5)
    assert rep.grid > 0.5

"""SPEC §6 calibration files and models."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.pose.calibration import (
    CalibrationError,
    FovCalibration,
    FovFile,
    calibration_from_dict,
    load_calibration,
)
from app.pose.distortion import thesis_correct_image, thesis_distort, thesis_undistort
from app.sim.render import CameraModel

PINHOLE = {
    "model": "pinhole",
    "units": "mm",
    "image_size": [640, 480],
    "camera_matrix": [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]],
    "dist_coeffs": [-0.1, 0.01, 0, 0, 0],
    "rvec": [math.pi, 0, 0],
    "tvec": [-200, 150, 600],
}
FOV = {
    "model": "fov",
    "units": "in",
    "image_size": [320, 240],
    "k": -1.0e-6,
    "x_fov": 0.0,
    "y_fov": 0.0,
    "l_fov": 16.0,
    "w_fov": 12.0,
    "alpha1_deg": 70.0,
    "alpha2_deg": 80.0,
    "beta1_deg": 75.0,
    "beta2_deg": 75.0,
}


def test_valid_files_load(tmp_path):
    for doc in (PINHOLE, FOV):
        p = tmp_path / "c.json"
        p.write_text(json.dumps(doc))
        cal = load_calibration(p)
        assert cal.units == doc["units"] and tuple(cal.image_size) == tuple(doc["image_size"])
        assert calibration_from_dict(cal.to_file()).to_file() == cal.to_file()


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"extra": 1}, "extra"),
        ({"rvec": None}, "rvec"),
        ({"tvec": [0, 0]}, "tvec"),
        ({"dist_coeffs": [0, 0, 0]}, "dist_coeffs"),
        ({"camera_matrix": [[0, 0, 1], [0, 600, 1], [0, 0, 1]]}, "camera_matrix"),
        ({"units": "furlong"}, "units"),
        ({"model": "fisheye"}, "model"),
        ({"tvec": [0, 0, float("nan")]}, "tvec"),
        ({"tvec": [0, 0, -600]}, "rvec/tvec"),  # camera below the surface
        ({"rvec": [0, 0, 0]}, "rvec/tvec"),  # camera looking up
    ],
)
def test_bad_pinhole_files_name_the_field(tmp_path, change, field):
    doc = {**PINHOLE, **change}
    if change.get("rvec", 1) is None:
        del doc["rvec"]
    p = tmp_path / "c.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError) as exc:
        load_calibration(p)
    assert field in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(("key", "value"), [("alpha1_deg", 0), ("beta2_deg", 95), ("l_fov", -1), ("k", "x")])
def test_bad_fov_files_name_the_field(key, value):
    with pytest.raises(CalibrationError, match=key):
        calibration_from_dict({**FOV, key: value})


def test_not_json_and_missing_file(tmp_path):
    p = tmp_path / "c.json"
    p.write_text("{nope")
    with pytest.raises(CalibrationError, match="not JSON"):
        load_calibration(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.json")


def test_image_size_mismatch_is_named():
    cal = calibration_from_dict(PINHOLE)
    with pytest.raises(CalibrationError, match="image_size"):
        cal.check_image(np.zeros((240, 320, 3), np.uint8))


def fov_for_straight_down(cam: CameraModel) -> FovCalibration:
    """The fov model of a camera that looks straight down with its principal point at the centre."""
    w, h = cam.image_size
    f = cam.camera_matrix[0, 0]
    c = cam.centre
    l_fov, w_fov = w * c[2] / f, h * c[2] / f
    beta = math.degrees(math.atan2(c[2], l_fov / 2))
    alpha = math.degrees(math.atan2(c[2], w_fov / 2))
    spec = FovFile(
        model="fov",
        units="mm",
        image_size=(w, h),
        k=0.0,
        x_fov=c[0] - l_fov / 2,
        y_fov=c[1] - w_fov / 2,
        l_fov=l_fov,
        w_fov=w_fov,
        alpha1_deg=alpha,
        alpha2_deg=alpha,
        beta1_deg=beta,
        beta2_deg=beta,
    )
    return FovCalibration(spec)


@settings(max_examples=40, deadline=None)
@given(
    st.floats(50, 350),
    st.floats(50, 250),
    st.floats(300, 1200),
    st.floats(0, 150),
    st.floats(0, 1),
    st.floats(0, 1),
)
def test_fov_agrees_with_pinhole_for_a_camera_looking_straight_down(cx, cy, height, z, u, v):
    cam = CameraModel.looking_at((cx, cy), height, (640, 480), view_width=400.0)
    pin = cam.to_calibration()
    fov = fov_for_straight_down(cam)
    z = min(z, 0.8 * height)
    ideal = np.array([[u * 639, v * 479]])
    assert np.allclose(pin.ideal_to_plane(ideal, z), fov.ideal_to_plane(ideal, z), atol=1e-6 * height)


def test_plane_above_the_camera_is_refused():
    cal = calibration_from_dict(PINHOLE)
    with pytest.raises(CalibrationError, match="not below the camera"):
        cal.plane_homography(700.0)
    fov = calibration_from_dict(FOV)
    with pytest.raises(CalibrationError, match="above the camera"):
        fov.plane_homography(100.0)


@given(st.floats(-3e-6, 3e-6), st.floats(0, 319), st.floats(0, 239))
def test_thesis_distortion_inverse(k, x, y):
    p = np.array([[x, y]])
    assert np.allclose(thesis_distort(thesis_undistort(p, k, (320, 240)), k, (320, 240)), p, atol=1e-6)


def test_thesis_image_correction_moves_pixels_like_the_point_model():
    k = -2e-6
    img = np.zeros((240, 320), np.float32)
    corrected_pt = np.array([[300.0, 220.0]])
    dx, dy = thesis_distort(corrected_pt, k, (320, 240))[0]
    img[round(dy), round(dx)] = 1.0
    out = thesis_correct_image(img, k)
    yy, xx = np.unravel_index(np.argmax(out), out.shape)
    assert abs(xx - 300) <= 1 and abs(yy - 220) <= 1


def test_pinhole_distortion_round_trip():
    cal = calibration_from_dict(PINHOLE)
    pts = np.random.default_rng(1).uniform([0, 0], [639, 479], (100, 2))
    # Undistortion iterates until a point re-projects within 1e-5 px (UNDISTORT_CRITERIA).
    assert np.allclose(cal.distort_px(cal.undistort_px(pts)), pts, atol=2e-5)


def _generic_raw_to_plane(cal, raw, z):
    return cal.ideal_to_plane(cal.undistort_px(raw), z)


@settings(max_examples=30, deadline=None)
@given(st.floats(0, 639), st.floats(0, 479), st.floats(0, 150), st.integers(0, 2**31 - 1))
def test_pinhole_fused_plane_maps_agree_with_the_two_step_ones(u, v, z, seed):
    """raw_to_plane / plane_to_raw (one OpenCV call each) are the generic undistort + homography."""
    cal = calibration_from_dict(PINHOLE)
    raw = np.array([[u, v]])
    on_plane = cal.raw_to_plane(raw, z)
    assert np.allclose(on_plane, _generic_raw_to_plane(cal, raw, z), atol=1e-4)
    assert np.allclose(cal.plane_to_raw(on_plane, z), raw, atol=1e-4)
    # `pre` maps the points before projection: a pattern-to-plane affine, say.
    rng = np.random.default_rng(seed)
    a = rng.uniform(-2, 2)
    pre = np.array(
        [
            [math.cos(a) * 3, -math.sin(a) * 3, on_plane[0, 0]],
            [math.sin(a) * 3, math.cos(a) * 3, on_plane[0, 1]],
            [0, 0, 1],
        ]
    )
    model = rng.uniform(-5, 5, (4, 2))
    expected = cal.plane_to_raw(model @ pre[:2, :2].T + pre[:2, 2], z)
    assert np.allclose(cal.plane_to_raw(model, z, pre=pre), expected, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.floats(0, 639), st.floats(0, 479), st.floats(0, 150), st.floats(0, 150))
def test_pinhole_planes_are_a_scaling_of_each_other(u, v, z_from, z_to):
    """What a pixel sees on one horizontal plane and on another lie on one ray from the camera centre:
    plane_scaling's homothety maps the one onto the other."""
    cal = calibration_from_dict(PINHOLE)
    raw = np.array([[u, v]])
    cx, cy, s = cal.plane_scaling(z_from, z_to)
    a, b = cal.raw_to_plane(raw, z_from)[0], cal.raw_to_plane(raw, z_to)[0]
    assert np.allclose([cx + s * (a[0] - cx), cy + s * (a[1] - cy)], b, atol=1e-6 * 600)


def test_plane_maps_refuse_planes_above_the_camera_and_fov_has_no_scaling():
    cal = calibration_from_dict(PINHOLE)
    for call in (
        lambda: cal.raw_to_plane(np.zeros((1, 2)), 700.0),
        lambda: cal.plane_to_raw(np.zeros((1, 2)), 700.0),
        lambda: cal.plane_scaling(0.0, 700.0),
    ):
        with pytest.raises(CalibrationError, match="not below the camera"):
            call()
    fov = calibration_from_dict(FOV)
    assert fov.plane_scaling(0.0, 2.0) is None
    raw = np.array([[100.0, 80.0]])
    assert np.allclose(fov.plane_to_raw(fov.raw_to_plane(raw, 2.0), 2.0), raw, atol=1e-6)

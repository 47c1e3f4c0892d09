"""The thesis' tape-measure fov file: validated as a view that can exist."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.calibrate.fov import build_fov
from app.pose.calibration import CalibrationError, calibration_from_dict

BENCH = dict(units="in", image_size=(320, 240), l_fov=16.0, w_fov=12.0, x_fov=0.0, y_fov=0.0)


def _consistent_angles(height, l_fov, w_fov, front=70.0, left=75.0):
    """Back and right angles that close the view at `height`, given the front and left ones."""
    back = math.degrees(math.atan2(height, w_fov - height / math.tan(math.radians(front))))
    right = math.degrees(math.atan2(height, l_fov - height / math.tan(math.radians(left))))
    return back, right


def test_consistent_view_is_written_and_loads():
    back, right = _consistent_angles(24.0, 16.0, 12.0)
    check = build_fov(**BENCH, alpha1_deg=70.0, alpha2_deg=back, beta1_deg=75.0, beta2_deg=right, k=-1e-6)
    assert check.height_front_back == pytest.approx(24.0)
    assert check.height_left_right == pytest.approx(24.0)
    assert check.warnings == []
    doc = check.calibration.to_file()
    assert doc["model"] == "fov" and doc["image_size"] == [320, 240] and doc["k"] == -1e-6
    again = calibration_from_dict(doc)
    assert again.camera_height() == pytest.approx(24.0)


def test_disagreeing_angles_name_the_angles():
    with pytest.raises(CalibrationError, match=r"alpha1/alpha2 .* beta1/beta2 .* apart, more than 10 %"):
        build_fov(**BENCH, alpha1_deg=60.0, alpha2_deg=60.0, beta1_deg=85.0, beta2_deg=85.0)
    # The same angles pass with a looser tolerance.
    back, right = _consistent_angles(24.0, 16.0, 12.0)
    build_fov(**BENCH, alpha1_deg=70.0, alpha2_deg=back, beta1_deg=75.0, beta2_deg=right + 3, tolerance=0.5)
    with pytest.raises(CalibrationError, match="tolerance"):
        build_fov(**BENCH, alpha1_deg=70.0, alpha2_deg=back, beta1_deg=75.0, beta2_deg=right, tolerance=2.0)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"l_fov": 0.0}, "l_fov"),
        ({"w_fov": -3.0}, "w_fov"),
        ({"alpha1_deg": 0.0}, "alpha1_deg"),
        ({"beta2_deg": 95.0}, "beta2_deg"),
        ({"image_size": (0, 240)}, "image_size"),
        ({"units": "cm"}, "units"),
        ({"k": math.nan}, "k"),
    ],
)
def test_out_of_range_values_name_the_field(change, field):
    back, right = _consistent_angles(24.0, 16.0, 12.0)
    args = {**BENCH, "alpha1_deg": 70.0, "alpha2_deg": back, "beta1_deg": 75.0, "beta2_deg": right, **change}
    with pytest.raises(CalibrationError, match=field):
        build_fov(**args)


def test_telecentric_and_half_telecentric():
    # All four at 90°: boundaries parallel, a camera infinitely far; consistent.
    check = build_fov(**BENCH, alpha1_deg=90.0, alpha2_deg=90.0, beta1_deg=90.0, beta2_deg=90.0)
    assert math.isinf(check.height_front_back) and math.isinf(check.height_left_right)
    with pytest.raises(CalibrationError, match="infinitely far"):
        build_fov(**BENCH, alpha1_deg=90.0, alpha2_deg=90.0, beta1_deg=75.0, beta2_deg=75.0)


def test_distortion_that_folds_the_image_is_refused():
    back, right = _consistent_angles(24.0, 16.0, 12.0)
    args = {**BENCH, "alpha1_deg": 70.0, "alpha2_deg": back, "beta1_deg": 75.0, "beta2_deg": right}
    r2 = 159.5**2 + 119.5**2
    build_fov(**args, k=-0.9 / (3 * r2))
    with pytest.raises(CalibrationError, match="folds the image"):
        build_fov(**args, k=-1.1 / (3 * r2))


def test_swapped_lengths_warn():
    back, right = _consistent_angles(24.0, 12.0, 16.0)
    check = build_fov(
        **{**BENCH, "l_fov": 12.0, "w_fov": 16.0},
        alpha1_deg=70.0,
        alpha2_deg=back,
        beta1_deg=75.0,
        beta2_deg=right,
    )
    assert any("far from square" in w for w in check.warnings)
    assert np.isfinite(check.calibration.camera_height())

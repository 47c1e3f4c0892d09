"""SPEC §5 rotations: Table 10.1 with R's columns the object axes, Euler angles and quaternions."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.pose.rotation import (
    euler_xyz,
    euler_zyz,
    from_euler_xyz,
    from_euler_zyz,
    from_quaternion,
    quaternion,
    rotation_angle_deg,
    rotation_for,
)

angles = st.floats(min_value=-4 * math.pi, max_value=4 * math.pi, allow_nan=False)
sides = st.integers(min_value=1, max_value=6)


@given(sides, angles)
def test_rotation_is_proper_orthonormal(side, phi):
    r = rotation_for(side, phi)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    ("side", "x", "y", "z"),
    [
        (1, (0, 0, 1), ("s", "-c", 0), ("c", "s", 0)),
        (2, (0, 0, -1), ("-s", "c", 0), ("c", "s", 0)),
        (3, ("-s", "c", 0), (0, 0, 1), ("c", "s", 0)),
        (4, ("s", "-c", 0), (0, 0, -1), ("c", "s", 0)),
        (5, ("s", "-c", 0), ("c", "s", 0), (0, 0, 1)),
        (6, ("-s", "c", 0), ("c", "s", 0), (0, 0, -1)),
    ],
)
def test_table_10_1_columns_are_object_axes(side, x, y, z):
    phi = math.radians(33.0)
    c, s = math.cos(phi), math.sin(phi)
    val = {"c": c, "s": s, "-c": -c, "-s": -s, 0: 0.0, 1: 1.0, -1: -1.0}
    r = rotation_for(side, phi)
    for col, axis in enumerate((x, y, z)):
        assert np.allclose(r[:, col], [val[a] for a in axis])


@given(sides, angles)
def test_up_face_normal_points_up_and_reads_along_phi(side, phi):
    r = rotation_for(side, phi)
    normal_axis, sign = {1: (0, 1), 2: (0, -1), 3: (1, 1), 4: (1, -1), 5: (2, 1), 6: (2, -1)}[side]
    assert np.allclose(sign * r[:, normal_axis], [0, 0, 1])
    read_axis = 1 if side in (5, 6) else 2
    assert np.allclose(r[:, read_axis], [math.cos(phi), math.sin(phi), 0])


@given(sides, angles)
def test_euler_angles_round_trip_including_gimbal_lock(side, phi):
    # Every resting pose is gimbal-locked in one of the two conventions: sides 1-4 in X-Y-Z (β = ±90°),
    # sides 5-6 in Z-Y-Z (β = 0 or 180°). Both must still rebuild R.
    r = rotation_for(side, phi)
    assert np.allclose(from_euler_xyz(*euler_xyz(r)), r, atol=1e-9)
    assert np.allclose(from_euler_zyz(*euler_zyz(r)), r, atol=1e-9)


quats = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: sum(v * v for v in q) > 1e-3)


@given(quats)
def test_quaternion_round_trip_random_rotations(q):
    q = np.array(q) / np.linalg.norm(q)
    r = from_quaternion(q)
    back = quaternion(r)
    assert back[0] >= 0
    assert np.allclose(from_quaternion(back), r, atol=1e-9)
    assert np.allclose(from_euler_xyz(*euler_xyz(r)), r, atol=1e-7)
    assert np.allclose(from_euler_zyz(*euler_zyz(r)), r, atol=1e-7)


@settings(max_examples=50)
@given(sides, angles)
def test_quaternion_of_resting_pose(side, phi):
    r = rotation_for(side, phi)
    q = quaternion(r)
    assert math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-12)
    assert rotation_angle_deg(from_quaternion(q), r) < 1e-6


def test_degenerate_branches_set_the_free_angle_to_zero():
    _gamma, beta, alpha = euler_xyz(rotation_for(1, math.radians(30)))
    assert math.degrees(beta) == pytest.approx(-90.0)
    assert alpha == 0.0
    a, b, g = euler_zyz(rotation_for(5, math.radians(30)))
    assert (a, math.degrees(b), math.degrees(g)) == pytest.approx((0.0, 0.0, -60.0))  # x axis at φ - 90°
    a, b, g = euler_zyz(rotation_for(6, math.radians(30)))
    assert math.degrees(b) == pytest.approx(180.0)
    assert a == 0.0


def test_unknown_side_is_an_error():
    with pytest.raises(ValueError, match=r"side must be 1\.\.6"):
        rotation_for(7, 0.0)

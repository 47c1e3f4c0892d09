"""Rotation matrices of SPEC §5: R from (side up, read direction φ), Euler angles and quaternions.

R's columns are the object's axes expressed in the environment frame, so a point p of the object is
at P + R·p.
"""

from __future__ import annotations

import math

import numpy as np

# Below this |cos β| (or |sin β|) an Euler decomposition is treated as gimbal-locked: one angle is then
# free and is set to 0, so that the decomposition stays continuous and round-trips.
_GIMBAL_EPS = 1e-9


def rotation_for(side: int, phi_rad: float) -> np.ndarray:
    """Table 10.1 as SPEC §5 states it: the object's axes for a given side up and read direction φ."""
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    up, down = (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)
    read = (c, s, 0.0)
    table = {
        1: (up, (s, -c, 0.0), read),
        2: (down, (-s, c, 0.0), read),
        3: ((-s, c, 0.0), up, read),
        4: ((s, -c, 0.0), down, read),
        5: ((s, -c, 0.0), read, up),
        6: ((-s, c, 0.0), read, down),
    }
    if side not in table:
        raise ValueError(f"side must be 1..6, got {side}")
    return np.array(table[side], dtype=float).T


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def euler_xyz(r: np.ndarray) -> tuple[float, float, float]:
    """X-Y-Z fixed angles (γ, β, α) in radians with R = Rz(α)·Ry(β)·Rx(γ) (Craig, 2.3.2)."""
    cb = math.hypot(r[0, 0], r[1, 0])
    beta = math.atan2(-r[2, 0], cb)
    if cb > _GIMBAL_EPS:
        alpha = math.atan2(r[1, 0], r[0, 0])
        gamma = math.atan2(r[2, 1], r[2, 2])
    elif beta > 0:  # β = +90°: only α - γ is defined
        alpha, gamma = 0.0, math.atan2(r[0, 1], r[1, 1])
    else:  # β = -90°: only α + γ is defined
        alpha, gamma = 0.0, -math.atan2(r[0, 1], r[1, 1])
    return gamma, beta, alpha


def euler_zyz(r: np.ndarray) -> tuple[float, float, float]:
    """Z-Y-Z Euler angles (α, β, γ) in radians with R = Rz(α)·Ry(β)·Rz(γ)."""
    sb = math.hypot(r[2, 0], r[2, 1])
    beta = math.atan2(sb, r[2, 2])
    if sb > _GIMBAL_EPS:
        alpha = math.atan2(r[1, 2], r[0, 2])
        gamma = math.atan2(r[2, 1], -r[2, 0])
    elif r[2, 2] > 0:  # β = 0: only α + γ is defined
        alpha, gamma = 0.0, math.atan2(-r[0, 1], r[0, 0])
    else:  # β = 180°: only γ - α is defined
        alpha, gamma = 0.0, math.atan2(r[0, 1], -r[0, 0])
    return alpha, beta, gamma


def from_euler_xyz(gamma: float, beta: float, alpha: float) -> np.ndarray:
    return rot_z(alpha) @ rot_y(beta) @ rot_x(gamma)


def from_euler_zyz(alpha: float, beta: float, gamma: float) -> np.ndarray:
    return rot_z(alpha) @ rot_y(beta) @ rot_z(gamma)


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion [w, x, y, z] with w >= 0 (Shepperd's method: stable for every R)."""
    m = r
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([w, x, y, z])
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def from_quaternion(q: tuple[float, float, float, float] | list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """The angle of the rotation that takes r_a to r_b (geodesic distance on SO(3)).

    From ‖Ra − Rb‖_F = 2√2·sin(θ/2) rather than from the trace: acos near 1 loses half the digits,
    which matters when the errors measured are thousandths of a degree."""
    chord = float(np.linalg.norm(np.asarray(r_a) - np.asarray(r_b))) / (2.0 * math.sqrt(2.0))
    return math.degrees(2.0 * math.asin(min(1.0, chord)))

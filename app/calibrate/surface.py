"""The environment frame from one view of the board lying flat on the shelf -> a complete pinhole file.

OpenCV's board frame has Y down the print and Z into the board (`app.calibrate.board`). The shelf's
frame has Z up, out of the board towards the camera. With the board face up, the environment frame
before any option is: origin at the board's **bottom-left corner** as the print is read (the outer
corner of the bottom-left square, label side), X along the rows of squares (the board's X), Y up the
print, Z up:

    X_env = (x_b, H - y_b, -z_b)            (H = board height in mm)

`--rotate` turns that frame about Z and `--origin-offset` says where that corner is on the surface:
X_env = Rz(rotate)·(x_b, H - y_b, -z_b) + (ox, oy, thickness). The board plane is Z = thickness (a
board glued on card is not at the shelf's height; Z = 0 stays the shelf).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from app.calibrate.board import BoardDetection, BoardSpec
from app.pose.calibration import PinholeCalibration
from app.units import convert_length

ROTATIONS = (0, 90, 180, 270)
MIN_SURFACE_CORNERS = 6
SMALL_BOARD_FRACTION = 0.3


class SurfaceError(ValueError):
    """The board view cannot give the surface frame (too few corners, no pose, camera not above)."""


def board_to_env(
    spec: BoardSpec, origin_mm: tuple[float, float], rotate_deg: int, thickness_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) with X_env = A·X_board + b, both frames in mm."""
    if rotate_deg not in ROTATIONS:
        raise ValueError(f"rotate must be one of {ROTATIONS}, got {rotate_deg}")
    flip = np.diag([1.0, -1.0, -1.0])
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][ROTATIONS.index(rotate_deg)]  # exact, no cos(90°) = 6e-17
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    a = rz @ flip
    b = rz @ np.array([0.0, spec.size_mm[1], 0.0]) + np.array([origin_mm[0], origin_mm[1], thickness_mm])
    return a, b


@dataclass(frozen=True)
class SurfaceResult:
    calibration: PinholeCalibration
    rms: float  # re-projection RMS of the board corners through the final file, pixels
    corners: int
    board_rvec: np.ndarray  # board -> camera, mm (for the report and the overlay)
    board_tvec: np.ndarray
    image_fraction: float  # area of the corners' convex hull / image area

    def warnings(self, corner_total: int) -> list[str]:
        out = []
        if self.corners < corner_total // 2:
            out.append(f"only {self.corners} of {corner_total} corners seen; the frame is less certain")
        if self.image_fraction < SMALL_BOARD_FRACTION:
            out.append(
                f"the board's corners span {100 * self.image_fraction:.0f} % of the image; a small board "
                "leaves the camera's tilt uncertain: use one covering most of the view (e.g. A3, 9x7 "
                "squares of 40 mm)"
            )
        if self.rms > 1.0:
            out.append(
                f"RMS {self.rms:.2f} px is high: wrong intrinsics for this camera, or the board is not flat"
            )
        return out


def _rms(
    obj: np.ndarray, img: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, k: np.ndarray, dist: np.ndarray
) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def board_pose(
    det: BoardDetection, camera_matrix: np.ndarray, dist_coeffs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Board -> camera (rvec, tvec in mm, RMS px) by IPPE (both planar solutions; the better one) refined by
    Levenberg-Marquardt on all corners."""
    if det.count < MIN_SURFACE_CORNERS:
        raise SurfaceError(f"only {det.count} board corners found, at least {MIN_SURFACE_CORNERS} are needed")
    obj = det.object_points.astype(np.float64)
    img = det.image_points.astype(np.float64)
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, camera_matrix, dist_coeffs, flags=cv2.SOLVEPNP_IPPE)
    if n == 0:
        raise SurfaceError("solvePnP found no pose for the board")
    best = int(np.argmin(np.asarray(errs).ravel()))
    rvec, tvec = cv2.solvePnPRefineLM(
        obj, img, camera_matrix, dist_coeffs, rvecs[best].copy(), tvecs[best].copy()
    )
    rvec, tvec = rvec.ravel(), tvec.ravel()
    return rvec, tvec, _rms(obj, img, rvec, tvec, camera_matrix, dist_coeffs)


def surface_calibration(
    det: BoardDetection,
    spec: BoardSpec,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray,
    image_size: tuple[int, int],
    *,
    units: str = "mm",
    origin: tuple[float, float] = (0.0, 0.0),
    rotate_deg: int = 0,
    thickness: float = 0.0,
    intrinsics_rms: float | None = None,
    std_dev_intrinsics: list[float] | None = None,
) -> SurfaceResult:
    """The pinhole calibration whose environment frame is the board's (see the module docstring), with
    `origin` and `thickness` in `units`; the lens fit's RMS and standard deviations, where known, go
    into the file for the pose bounds (app.pose.uncertainty). Raises SurfaceError, or CalibrationError
    when the resulting camera does not look down at the surface over the whole image."""
    k = np.asarray(camera_matrix, float).reshape(3, 3)
    dist = np.asarray(dist_coeffs, float).ravel()
    rvec_b, tvec_b, _ = board_pose(det, k, dist)
    r_cb = cv2.Rodrigues(rvec_b)[0]
    to_mm = convert_length(1.0, units, "mm")
    a, b = board_to_env(spec, (origin[0] * to_mm, origin[1] * to_mm), rotate_deg, thickness * to_mm)
    # X_cam = R_cb·X_b + t_cb and X_b = Aᵀ(X_env - b)  =>  R = R_cb·Aᵀ, t = t_cb - R·b.
    r_env = r_cb @ a.T
    t_env_mm = tvec_b - r_env @ b
    rvec = cv2.Rodrigues(r_env)[0].ravel()
    tvec = t_env_mm / to_mm
    # The RMS through the final file (environment points in file units): the same number as the board fit,
    # recomputed so that the file's own numbers are what is checked.
    env_pts = ((a @ det.object_points.T).T + b) / to_mm
    rms = _rms(env_pts, det.image_points, rvec, tvec, k, dist)
    calib = PinholeCalibration(
        k, dist, rvec, tvec, image_size, units, round(rms, 4), intrinsics_rms, std_dev_intrinsics
    )
    hull = cv2.convexHull(det.image_points.astype(np.float32))
    fraction = float(cv2.contourArea(hull)) / float(image_size[0] * image_size[1])
    return SurfaceResult(calib, rms, det.count, rvec_b, tvec_b, fraction)


def tilt_deg(calib: PinholeCalibration) -> float:
    """Angle between the optical axis and straight down, degrees (for the report)."""
    optical = calib.rotation.T @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.acos(max(-1.0, min(1.0, -optical[2]))))

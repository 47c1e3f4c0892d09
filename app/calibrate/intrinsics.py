"""Camera matrix and lens distortion from several views of the ChArUco board.

The corners come from `cv2.aruco.CharucoDetector`, the fit is `cv2.calibrateCameraExtended` (Zhang's
method, then Levenberg-Marquardt on all views), OpenCV's 5-coefficient model by default. Besides the
numbers, what a person needs to know is whether the views were good enough: the per-view RMS (a bad
view, e.g. a bent board or motion blur, stands out), how many views there are, whether the corners
cover the whole image (the distortion is only known where corners were seen), and whether the board
was ever tilted (face-on views alone leave the focal length badly determined).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from app.calibrate.board import BoardDetection, BoardDetector

MIN_VIEW_CORNERS = 6  # fewer, or all on one line, and a view says nothing about the camera
MIN_VIEWS_WARN = 8
MIN_TILT_WARN_DEG = 15.0
COVERAGE_GRID = 3

DIST_MODELS = {
    "5": 0,  # k1 k2 p1 p2 k3
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p": cv2.CALIB_FIX_K3,  # k1 k2 p1 p2
    "rational": cv2.CALIB_RATIONAL_MODEL,  # 8 coefficients
}


@dataclass(frozen=True)
class ViewResult:
    name: str
    corners: int
    markers: int
    rms: float | None = None  # per-view RMS after the fit, pixels; None when the view was not used
    skipped: str | None = None  # why the view was not used
    tilt_deg: float | None = None  # angle between the board's normal and the optical axis


@dataclass
class IntrinsicsResult:
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    image_size: tuple[int, int]
    rms: float
    std_dev: dict[str, float]  # one standard deviation of fx, fy, cx, cy (OpenCV's estimate), pixels
    views: list[ViewResult]
    empty_cells: list[tuple[int, int]]  # (column, row) of the 3x3 cells of the image without a corner
    warnings: list[str] = field(default_factory=list)
    # OpenCV's stdDeviationsIntrinsics for the fitted parameters: fx, fy, cx, cy, then the distortion
    # coefficients (as many as `dist_coeffs`), pixels and unitless.
    std_dev_intrinsics: list[float] = field(default_factory=list)

    @property
    def used(self) -> int:
        return sum(1 for v in self.views if v.skipped is None)


class IntrinsicsError(ValueError):
    """No calibration possible (no usable view); the message says why, `views` why each view failed."""

    def __init__(self, message: str, views: list[ViewResult]) -> None:
        super().__init__(message)
        self.views = views


def usable(detector: BoardDetector, det: BoardDetection) -> str | None:
    """None when the detection can be used for calibration, else why not."""
    if det.count < MIN_VIEW_CORNERS:
        return f"only {det.count} corners ({det.markers} markers), at least {MIN_VIEW_CORNERS} needed"
    if detector.collinear(det):
        return f"the {det.count} corners lie on one line of the board"
    return None


def coverage(points: list[np.ndarray], image_size: tuple[int, int], grid: int = COVERAGE_GRID) -> np.ndarray:
    """Corner count in each cell of a grid x grid split of the image: counts[row, column]."""
    w, h = image_size
    counts = np.zeros((grid, grid), int)
    for pts in points:
        col = np.clip((pts[:, 0] + 0.5) * grid // w, 0, grid - 1).astype(int)
        row = np.clip((pts[:, 1] + 0.5) * grid // h, 0, grid - 1).astype(int)
        np.add.at(counts, (row, col), 1)
    return counts


def calibrate_views(
    detector: BoardDetector,
    views: list[tuple[str, BoardDetection | None, str | None]],
    image_size: tuple[int, int],
    *,
    dist_model: str = "5",
) -> IntrinsicsResult:
    """Calibrate from (name, detection or None, why skipped or None) per image; unusable views are kept
    in the report with the reason. Raises IntrinsicsError when no view is usable."""
    if dist_model not in DIST_MODELS:
        raise ValueError(f"unknown distortion model {dist_model!r} (use one of {', '.join(DIST_MODELS)})")
    report: list[ViewResult] = []
    obj: list[np.ndarray] = []
    img: list[np.ndarray] = []
    used_idx: list[int] = []
    for name, det, why in views:
        if det is None:
            report.append(ViewResult(name, 0, 0, skipped=why or "not read"))
            continue
        reason = why or usable(detector, det)
        if reason is not None:
            report.append(ViewResult(name, det.count, det.markers, skipped=reason))
            continue
        used_idx.append(len(report))
        report.append(ViewResult(name, det.count, det.markers))
        obj.append(det.object_points.astype(np.float32).reshape(-1, 1, 3))
        img.append(det.image_points.astype(np.float32).reshape(-1, 1, 2))
    if not obj:
        raise IntrinsicsError(
            f"no usable view among {len(views)} image(s): the board was not found well enough", report
        )
    flags = DIST_MODELS[dist_model]
    if len(obj) < 3:
        # Two views or one cannot fix everything; assume square pixels rather than fail or give nonsense.
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    k0 = np.eye(3)
    d0 = np.zeros(8 if flags & cv2.CALIB_RATIONAL_MODEL else 5)
    rms, k, dist, rvecs, _tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj, img, image_size, k0, d0, flags=flags, criteria=criteria
    )
    dist = np.asarray(dist, float).ravel()
    n_coeffs = len(d0)
    if len(dist) > n_coeffs and not np.any(dist[n_coeffs:]):
        dist = dist[:n_coeffs]  # OpenCV hands back 14 slots for the rational model; the rest are not fitted
    per_view = np.asarray(per_view).ravel()
    std = np.asarray(std_in).ravel()
    for n, (i, rvec) in enumerate(zip(used_idx, rvecs, strict=True)):
        normal = cv2.Rodrigues(rvec)[0][:, 2]
        tilt = math.degrees(math.acos(min(1.0, abs(float(normal[2])))))
        v = report[i]
        report[i] = ViewResult(v.name, v.corners, v.markers, float(per_view[n]), None, tilt)
    counts = coverage([p.reshape(-1, 2) for p in img], image_size)
    empty = [(c, r) for r in range(COVERAGE_GRID) for c in range(COVERAGE_GRID) if counts[r, c] == 0]
    result = IntrinsicsResult(
        k,
        dist,
        image_size,
        float(rms),
        {"fx": float(std[0]), "fy": float(std[1]), "cx": float(std[2]), "cy": float(std[3])},
        report,
        empty,
    )
    result.std_dev_intrinsics = [float(v) for v in std[: 4 + len(dist)]]
    result.warnings = _warnings(result)
    return result


_CELL_NAMES = {0: ("top", "left"), 1: ("middle", "centre"), 2: ("bottom", "right")}


def cell_name(col: int, row: int) -> str:
    if (col, row) == (1, 1):
        return "centre"
    return f"{_CELL_NAMES[row][0]}-{_CELL_NAMES[col][1]}"


def _warnings(res: IntrinsicsResult) -> list[str]:
    out = []
    if res.used < MIN_VIEWS_WARN:
        out.append(
            f"only {res.used} usable view(s); take at least {MIN_VIEWS_WARN} (12-20 is better), "
            "the board at different places, distances and tilts"
        )
    if res.empty_cells:
        names = ", ".join(cell_name(c, r) for c, r in res.empty_cells)
        out.append(
            f"no corner in the {names} of the image ({len(res.empty_cells)} of 9 cells): the lens "
            "distortion is not known there; add views with the board in those parts"
        )
    tilts = [v.tilt_deg for v in res.views if v.tilt_deg is not None]
    if tilts and max(tilts) < MIN_TILT_WARN_DEG:
        out.append(
            f"the board is never tilted more than {max(tilts):.0f}° from face-on; tilt it 20-45° in "
            "some views, or the focal length is poorly determined"
        )
    rms_values = [v.rms for v in res.views if v.rms is not None]
    if len(rms_values) >= 3:
        med = float(np.median(rms_values))
        limit = max(3.0 * med, 1.0)
        for v in res.views:
            if v.rms is not None and v.rms > limit:
                out.append(
                    f"{v.name}: RMS {v.rms:.2f} px, far above the median {med:.2f} px "
                    "(blur, a bent board or a wrong board size?); consider dropping it"
                )
    if res.rms > 1.0:
        out.append(f"overall RMS {res.rms:.2f} px is high (a good calibration is well under 1 px)")
    return out

"""The check overlay: the surface grid, the axes and the antenna zones drawn through a calibration over
the camera's own image, so that a person sees at a glance whether the file fits the camera.

Everything is drawn as the calibration says the camera sees it: lines straight on the surface are
sampled densely, mapped to ideal pixels by the plane homography (`Calibration.plane_homography`, the
same map the pose methods use, for both models) and pushed through the lens model (`distort_px`), so
they come out curved as the lens curves them. A sample is drawn only if it is in front of the camera,
inside the image, and the lens model maps it back to where it came from (far outside the image the
polynomial distortion folds over and would draw phantom lines).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from app.pose.calibration import Calibration, FovCalibration, PinholeCalibration

GRID_BGR = (255, 255, 0)
ZONE_BGR = (0, 255, 255)
AXIS_BGR = {"X": (0, 0, 255), "Y": (0, 255, 0), "Z": (255, 0, 0)}
MAX_GRID_LINES = 200  # per direction; a finer grid is coarsened (and the legend says so)
ROUND_TRIP_PX = 0.05
MAX_STEP_PX = 2.0


@dataclass(frozen=True)
class OverlayReport:
    image: np.ndarray
    grid: float  # the spacing drawn (may be coarser than asked)
    origin_visible: bool
    visible_bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 of the surface seen (Z = 0)


def camera_height(calib: Calibration) -> float:
    """The height above which planes are not seen (the camera centre, or where the fov view closes)."""
    if isinstance(calib, PinholeCalibration):
        return float(calib.camera_centre[2])
    if isinstance(calib, FovCalibration):
        return calib.camera_height()
    raise TypeError(f"unknown calibration model {calib.model!r}")


def project(calib: Calibration, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Environment points (N x 3) -> (raw pixels N x 2, valid N): by plane homographies and the lens model."""
    pts = np.asarray(points, float).reshape(-1, 3)
    ideal = np.full((len(pts), 2), np.nan)
    ok = np.zeros(len(pts), bool)
    top = camera_height(calib)
    for z in np.unique(pts[:, 2]):
        if z >= top:
            continue  # at or above the camera: not in view
        sel = pts[:, 2] == z
        hom = calib.plane_homography(float(z))
        xyw = np.c_[pts[sel, :2], np.ones(int(sel.sum()))] @ hom.T
        front = xyw[:, 2] > 1e-12  # for pinhole the third coordinate is the depth in front of the camera
        safe = np.where(front, xyw[:, 2], 1.0)
        ideal[sel] = xyw[:, :2] / safe[:, None]
        ok[sel] = front
    raw = np.full_like(ideal, np.nan)
    w, h = calib.image_size
    # Bound ideal pixels before the lens model: numbers far off the image only overflow the polynomial.
    pad = 0.5 * max(w, h)
    near = (
        ok & (ideal[:, 0] > -pad) & (ideal[:, 0] < w + pad) & (ideal[:, 1] > -pad) & (ideal[:, 1] < h + pad)
    )
    if near.any():
        raw[near] = calib.distort_px(ideal[near])
        back = calib.undistort_px(raw[near])
        inside = (
            (raw[near, 0] >= -0.5)
            & (raw[near, 0] <= w - 0.5)
            & (raw[near, 1] >= -0.5)
            & (raw[near, 1] <= h - 0.5)
        )
        roundtrip = np.linalg.norm(back - ideal[near], axis=1) < ROUND_TRIP_PX
        valid = near.copy()
        valid[near] = inside & roundtrip
    else:
        valid = near
    return raw, valid


def visible_surface(calib: Calibration, z: float = 0.0, step_px: float = 4.0) -> np.ndarray:
    """The outline of the plane Z = z seen by the image (polygon, environment X, Y), from its border."""
    w, h = calib.image_size
    xs = np.linspace(-0.5, w - 0.5, max(2, int(w / step_px)))
    ys = np.linspace(-0.5, h - 0.5, max(2, int(h / step_px)))
    border = np.concatenate(
        [
            np.c_[xs, np.full_like(xs, -0.5)],
            np.c_[np.full_like(ys, w - 0.5), ys],
            np.c_[xs[::-1], np.full_like(xs, h - 0.5)],
            np.c_[np.full_like(ys, -0.5), ys[::-1]],
        ]
    )
    return calib.ideal_to_plane(calib.undistort_px(border), z)


def _sample_line(calib: Calibration, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the segment a-b (3D) close enough that the drawn polyline follows the lens's curve."""
    n = 65
    for _ in range(6):
        t = np.linspace(0.0, 1.0, n)[:, None]
        raw, valid = project(calib, a + t * (b - a))
        both = valid[1:] & valid[:-1]
        step = float(np.max(np.linalg.norm(np.diff(raw, axis=0)[both], axis=1), initial=0.0))
        if step <= MAX_STEP_PX or n > 20000:
            break
        n = int(n * min(8.0, math.ceil(step / MAX_STEP_PX))) + 1
    return raw, valid


def _polyline(
    img: np.ndarray, raw: np.ndarray, valid: np.ndarray, colour: tuple[int, int, int], thickness: int
) -> bool:
    """Draw the runs of valid consecutive samples; True if anything was drawn."""
    drawn = False
    runs: list[np.ndarray] = []
    start = None
    for i, v in enumerate([*valid.tolist(), False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start >= 2:
                runs.append(raw[start:i])
            start = None
    for run in runs:
        pts = np.round(run * 16).astype(np.int32).reshape(-1, 1, 2)  # 4 fractional bits: sub-pixel lines
        cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA, shift=4)
        drawn = True
    return drawn


def _plane_map(calib: Calibration, z: float = 0.0) -> np.ndarray:
    """Environment (X, Y) on the plane Z = z seen by every pixel: H x W x 2."""
    w, h = calib.image_size
    ys, xs = np.mgrid[0:h, 0:w]
    px = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
    return calib.ideal_to_plane(calib.undistort_px(px), z).reshape(h, w, 2)


def draw_check(
    image: np.ndarray,
    calib: Calibration,
    *,
    grid: float,
    zones: Sequence[tuple[float, float, float, float]] = (),
    axis_length: float | None = None,
    legend: str | None = None,
) -> OverlayReport:
    """The image with the Z = 0 grid every `grid` units, the axes (X red, Y green, Z blue, `axis_length`
    long, default two grid cells) and the zones (X0, Y0, X1, Y1 rectangles on the surface, filled
    translucent). Raises CalibrationError when the image size is not the calibration's."""
    if not grid > 0:
        raise ValueError(f"grid must be positive, got {grid}")
    calib.check_image(image)
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    h_img, w_img = out.shape[:2]
    thick = max(1, round(min(w_img, h_img) / 480))
    outline = visible_surface(calib)
    x0, y0 = outline.min(axis=0)
    x1, y1 = outline.max(axis=0)
    spacing = grid
    while (x1 - x0) / spacing > MAX_GRID_LINES or (y1 - y0) / spacing > MAX_GRID_LINES:
        spacing *= 2
    if zones:
        plane = _plane_map(calib)
        mask = np.zeros((h_img, w_img), bool)
        for zx0, zy0, zx1, zy1 in zones:
            lo_x, hi_x = sorted((zx0, zx1))
            lo_y, hi_y = sorted((zy0, zy1))
            mask |= (
                (plane[..., 0] >= lo_x)
                & (plane[..., 0] <= hi_x)
                & (plane[..., 1] >= lo_y)
                & (plane[..., 1] <= hi_y)
            )
        tint = np.zeros_like(out)
        tint[:] = ZONE_BGR
        out[mask] = cv2.addWeighted(out, 0.7, tint, 0.3, 0.0)[mask]
    for gx in np.arange(math.floor(x0 / spacing), math.ceil(x1 / spacing) + 1) * spacing:
        _polyline(
            out, *_sample_line(calib, np.array([gx, y0, 0.0]), np.array([gx, y1, 0.0])), GRID_BGR, thick
        )
    for gy in np.arange(math.floor(y0 / spacing), math.ceil(y1 / spacing) + 1) * spacing:
        _polyline(
            out, *_sample_line(calib, np.array([x0, gy, 0.0]), np.array([x1, gy, 0.0])), GRID_BGR, thick
        )
    for zx0, zy0, zx1, zy1 in zones:
        corners = [np.array(p, float) for p in ((zx0, zy0, 0), (zx1, zy0, 0), (zx1, zy1, 0), (zx0, zy1, 0))]
        for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
            _polyline(out, *_sample_line(calib, a, b), ZONE_BGR, thick + 1)
    length = 2 * grid if axis_length is None else axis_length
    z_len = min(length, 0.5 * camera_height(calib))
    origin = np.zeros(3)
    ends = {"X": np.array([length, 0, 0.0]), "Y": np.array([0, length, 0.0]), "Z": np.array([0, 0, z_len])}
    for name, end in ends.items():
        if name == "Z":
            # Each sample on its own plane Z = z: the line leaves the surface.
            zs = np.linspace(0.0, z_len, 129)
            raw, valid = project(calib, np.c_[np.zeros_like(zs), np.zeros_like(zs), zs])
        else:
            raw, valid = _sample_line(calib, origin, end)
        _polyline(out, raw, valid, AXIS_BGR[name], thick + 1)
        if valid[-1]:
            tip = raw[-1] + np.array([4.0, -4.0]) * thick
            cv2.putText(
                out,
                name,
                (int(tip[0]), int(tip[1])),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * thick,
                AXIS_BGR[name],
                thick,
                cv2.LINE_AA,
            )
    o_raw, o_valid = project(calib, origin[None, :])
    if o_valid[0]:
        cv2.circle(
            out, (round(o_raw[0, 0]), round(o_raw[0, 1])), 3 * thick, (255, 255, 255), thick, cv2.LINE_AA
        )
    text = legend or f"{calib.model} calibration"
    text += f"; grid {spacing:g} {calib.units}" + ("" if spacing == grid else f" (asked {grid:g})")
    if not o_valid[0]:
        text += "; origin outside the image"
    _legend(out, text, thick)
    return OverlayReport(out, spacing, bool(o_valid[0]), (float(x0), float(y0), float(x1), float(y1)))


def _legend(img: np.ndarray, text: str, thick: int) -> None:
    scale = 0.4 * thick
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    cv2.rectangle(img, (0, 0), (tw + 8, th + base + 8), (0, 0, 0), -1)
    cv2.putText(img, text, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)

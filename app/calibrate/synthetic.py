"""The board rendered through known cameras (the foundation's renderer, a board texture): views for
intrinsic calibration and the board lying on the shelf, for tests and the benchmark.

Poses here are board -> camera (`R_cb`, `t_cb`: X_cam = R_cb·X_board + t_cb, board frame of
`app.calibrate.board`, mm). Intrinsics views render with the camera at the environment origin
(environment = camera frame), so a board pose is simply where the board's corners go.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from app.calibrate.board import BoardSpec, board_texture
from app.calibrate.surface import board_to_env
from app.sim.render import CameraModel, Photometry, TexturedQuad, render_quads

MARGIN_SQUARES = 0.5  # white paper around the printed squares


@dataclass(frozen=True)
class Intrinsics:
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    image_size: tuple[int, int]

    def camera(self) -> CameraModel:
        """The camera at the origin of its own frame: for views where only board -> camera matters."""
        return CameraModel(self.camera_matrix, self.dist_coeffs, np.zeros(3), np.zeros(3), self.image_size)


def board_quad(
    spec: BoardSpec, rotation: np.ndarray, translation: np.ndarray, texels_per_square: int = 96
) -> TexturedQuad:
    """The board (with its paper margin) placed by X = rotation·X_board + translation."""
    m = MARGIN_SQUARES * spec.square_mm
    w, h = spec.size_mm
    corners_b = np.array([[-m, -m, 0.0], [w + m, -m, 0.0], [w + m, h + m, 0.0], [-m, h + m, 0.0]])
    corners = (np.asarray(rotation, float) @ corners_b.T).T + np.asarray(translation, float)
    return TexturedQuad(corners, board_texture(spec, texels_per_square, MARGIN_SQUARES))


def random_intrinsics(
    rng: np.random.Generator,
    image_size: tuple[int, int] = (640, 480),
    *,
    hfov_deg: tuple[float, float] = (45.0, 70.0),
    max_offset_px: float = 25.0,
    k1: tuple[float, float] = (-0.3, 0.1),
) -> Intrinsics:
    """A random camera: horizontal field of view, principal point offset, radial and tangential
    distortion of the sizes seen in webcams and machine-vision lenses (fx = fy: square pixels)."""
    w, h = image_size
    f = (w / 2) / math.tan(math.radians(float(rng.uniform(*hfov_deg))) / 2)
    cx = (w - 1) / 2 + float(rng.uniform(-max_offset_px, max_offset_px))
    cy = (h - 1) / 2 + float(rng.uniform(-max_offset_px, max_offset_px))
    kk1 = float(rng.uniform(*k1))
    kk2 = float(rng.uniform(-0.05, 0.12))
    p1, p2 = (float(v) for v in rng.uniform(-0.002, 0.002, 2))
    k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return Intrinsics(k, np.array([kk1, kk2, p1, p2, 0.0]), (w, h))


def _rot(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle_rad)[0]


def view_poses(
    intr: Intrinsics,
    spec: BoardSpec,
    n: int,
    rng: np.random.Generator,
    *,
    max_tilt_deg: float = 45.0,
    fill: tuple[float, float] = (0.45, 0.8),
    min_visible: float = 0.85,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` board poses that a careful person would take: the board filling 45-80 % of the image width,
    tilted up to `max_tilt_deg` about a random axis, turned in its plane, its centre spread over the
    image on a jittered grid (so every part of the image gets corners), at least `min_visible` of its
    corners inside the image."""
    w, h = intr.image_size
    k = intr.camera_matrix
    bw, bh = spec.size_mm
    corners_b = np.array([[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]], float)
    inner = np.array(spec.cv_board().getChessboardCorners(), float).reshape(-1, 3)
    # Spread the centres: a grid of cells visited in random order, a random point in each.
    cols = max(1, round(math.sqrt(n * w / h)))
    rows = max(1, math.ceil(n / cols))
    cells = [(i, j) for j in range(rows) for i in range(cols)]
    order = rng.permutation(len(cells))
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    attempts = 0
    skip = 0  # cells given up on (a corner cell may not fit a big tilted board): take the next one
    while len(poses) < n:
        attempts += 1
        if attempts > 200 * n:
            raise RuntimeError("could not place the board in view; image or board too small")
        if attempts % 50 == 0:
            skip += 1
        ci, cj = cells[order[(len(poses) + skip) % len(cells)]]
        u = (ci + rng.uniform(0.15, 0.85)) / cols * w
        v = (cj + rng.uniform(0.15, 0.85)) / rows * h
        tilt = math.radians(float(rng.uniform(min(20.0, max_tilt_deg), max_tilt_deg)))
        # Tilt directions spread around the circle: the principal point is fixed by views tilted
        # every way, not by many tilted the same way.
        tilt_dir = 2 * math.pi * (len(poses) + float(rng.uniform(-0.3, 0.3))) / n
        roll = math.radians(float(rng.uniform(-30, 30)) + 180.0 * int(rng.integers(0, 2)))
        r = _rot(np.array([math.cos(tilt_dir), math.sin(tilt_dir), 0.0]), tilt) @ _rot(
            np.array([0, 0, 1.0]), roll
        )
        width_px = float(rng.uniform(*fill)) * w
        depth = k[0, 0] * max(bw, bh) / width_px
        ray = np.linalg.solve(k, np.array([u, v, 1.0]))
        t = depth * ray - r @ np.array([bw / 2, bh / 2, 0.0])
        cam = (r @ corners_b.T).T + t
        if np.any(cam[:, 2] < 0.2 * depth):
            continue
        pts, _ = cv2.projectPoints(inner, cv2.Rodrigues(r)[0], t, k, intr.dist_coeffs)
        pts = pts.reshape(-1, 2)
        inside = (pts[:, 0] > 8) & (pts[:, 0] < w - 9) & (pts[:, 1] > 8) & (pts[:, 1] < h - 9)
        if inside.mean() < min_visible:
            continue
        poses.append((r, t))
    return poses


def render_board_view(
    intr: Intrinsics,
    spec: BoardSpec,
    rotation: np.ndarray,
    translation: np.ndarray,
    *,
    photometry: Photometry = Photometry(),
    rng: np.random.Generator | None = None,
    supersample: int = 4,
    texels_per_square: int = 96,
) -> np.ndarray:
    """The board at board -> camera pose (rotation, translation) through `intr`, BGR uint8."""
    quad = board_quad(spec, rotation, translation, texels_per_square)
    return render_quads([quad], intr.camera(), photometry=photometry, supersample=supersample, rng=rng)


def render_views(
    intr: Intrinsics,
    spec: BoardSpec,
    poses: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    seed: int = 0,
    photometry: Photometry = Photometry(),
) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [render_board_view(intr, spec, r, t, photometry=photometry, rng=rng) for r, t in poses]


def shelf_board_quad(
    spec: BoardSpec,
    *,
    origin: tuple[float, float] = (0.0, 0.0),
    rotate_deg: int = 0,
    thickness: float = 0.0,
    texels_per_square: int = 96,
) -> TexturedQuad:
    """The board lying face up on the shelf, its face at Z = `thickness`, its origin corner at `origin`
    (mm), turned `rotate_deg` about Z: the placement `calibrate surface --origin-offset --rotate
    --board-thickness` describes."""
    a, b = board_to_env(spec, origin, rotate_deg, thickness)
    return board_quad(spec, a, b, texels_per_square)

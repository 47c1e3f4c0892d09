"""Lens distortion: the thesis' one-parameter radial model (9.3) and OpenCV's model.

Thesis model: a corrected pixel (i_c, j_c), measured from the image centre, is imaged at
(i_c, j_c)·(1 + k·r²) with r² = i_c² + j_c² (r in pixels, so k is per pixel²).
"""

from __future__ import annotations

import cv2
import numpy as np

# OpenCV's default undistortPoints stops after 5 iterations, which leaves ~0.1 px of error in the
# corners of a strongly distorted image. With EPS, OpenCV iterates until the point re-projects within
# epsilon pixels of the raw one: 1e-5 px is far below any edge's precision, and converging to 1e-12
# cost twice the time.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5)


def image_centre(image_size: tuple[int, int]) -> np.ndarray:
    """Centre of an image of (width, height) pixels, with pixel (0, 0) the centre of the top-left pixel."""
    w, h = image_size
    return np.array([(w - 1) / 2.0, (h - 1) / 2.0])


def thesis_distort(points: np.ndarray, k: float, image_size: tuple[int, int]) -> np.ndarray:
    """Corrected (ideal) pixels -> pixels where the lens puts them."""
    centre = image_centre(image_size)
    rel = np.asarray(points, float).reshape(-1, 2) - centre
    r2 = np.sum(rel * rel, axis=1, keepdims=True)
    return centre + rel * (1.0 + k * r2)


def thesis_undistort(points: np.ndarray, k: float, image_size: tuple[int, int]) -> np.ndarray:
    """Distorted pixels -> corrected pixels: the inverse of `thesis_distort`, by fixed-point iteration."""
    centre = image_centre(image_size)
    rel_d = np.asarray(points, float).reshape(-1, 2) - centre
    rel = rel_d.copy()
    for _ in range(50):
        r2 = np.sum(rel * rel, axis=1, keepdims=True)
        nxt = rel_d / (1.0 + k * r2)
        if np.max(np.abs(nxt - rel), initial=0.0) < 1e-10:
            rel = nxt
            break
        rel = nxt
    return centre + rel


def thesis_correct_image(image: np.ndarray, k: float) -> np.ndarray:
    """The whole image corrected as in the thesis: each corrected pixel reads the distorted image
    at its distorted position, with bilinear interpolation."""
    h, w = image.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
    src = thesis_distort(grid, k, (w, h)).astype(np.float32)
    map_x = src[:, 0].reshape(h, w)
    map_y = src[:, 1].reshape(h, w)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def opencv_undistort(points: np.ndarray, camera_matrix: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Distorted pixels -> ideal pixels of the same camera matrix (iterated to convergence)."""
    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    out = cv2.undistortPoints(pts, camera_matrix, dist, None, camera_matrix, criteria=UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)

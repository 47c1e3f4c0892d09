"""Drawing detections over a camera frame: the pattern's outline, its axis and read direction."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from app.pose.calibration import Calibration
from app.pose.estimate import Detection, Rejection
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS, cell_size, up_height

GREEN = (80, 220, 80)
YELLOW = (0, 220, 255)
RED = (60, 60, 255)


def _project(calibration: Calibration, xy: np.ndarray, z: float) -> np.ndarray:
    return calibration.distort_px(calibration.plane_to_ideal(xy, z))


def annotate(
    image: np.ndarray,
    calibration: Calibration,
    detections: Sequence[Detection],
    rejections: Sequence[Rejection] = (),
    labels: Sequence[str | None] | None = None,
) -> np.ndarray:
    """A copy of the frame with each pose's pattern outline (green), axis (yellow), read direction
    (arrow from the white end) and label, and each rejected blob marked in red with its reason."""
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    scale = max(1.0, out.shape[1] / 640)
    thick = max(1, round(scale))
    for i, det in enumerate(detections):
        h = up_height(det.dims, det.side)
        c = cell_size(det.dims, det.side)
        phi = math.radians(det.phi_deg)
        u = np.array([math.cos(phi), math.sin(phi)])
        v = np.array([-u[1], u[0]])
        centre = det.P[:2]
        hu, hv = PATTERN_LONG_CELLS * c / 2, PATTERN_SHORT_CELLS * c / 2
        # Sample the outline densely so that it bends with the lens like the pattern does.
        t = np.linspace(-1, 1, 24)[:, None]
        sides = [centre + hu * u * t - hv * v, centre + hu * u + hv * v * t,
                 centre - hu * u * t + hv * v, centre - hu * u - hv * v * t]
        poly = _project(calibration, np.vstack(sides), h)
        cv2.polylines(out, [np.round(poly).astype(np.int32)], True, GREEN, thick, cv2.LINE_AA)
        axis = _project(calibration, np.array([centre - 1.6 * hu * u, centre + 1.6 * hu * u]), h)
        p0, p1 = (tuple(int(round(x)) for x in p) for p in axis)
        cv2.line(out, p0, p1, YELLOW, thick, cv2.LINE_AA)
        tip = _project(calibration, np.array([centre, centre + 1.2 * hu * u]), h)
        a0, a1 = (tuple(int(round(x)) for x in p) for p in tip)
        cv2.arrowedLine(out, a0, a1, YELLOW, thick + 1, cv2.LINE_AA, tipLength=0.25)
        text = labels[i] if labels and i < len(labels) and labels[i] else f"side {det.side}"
        text = f"{text}  {det.phi_deg:.1f} deg"
        org = (int(det.image_px[0] + 12 * scale), int(det.image_px[1] - 12 * scale))
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, GREEN, thick, cv2.LINE_AA)
    for rej in rejections:
        x, y = (int(round(v)) for v in rej.centre)
        cv2.drawMarker(out, (x, y), RED, cv2.MARKER_TILTED_CROSS, int(10 * scale), thick, cv2.LINE_AA)
        cv2.putText(out, rej.reason[:40], (x + 8, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale, RED, 1,
                    cv2.LINE_AA)
    return out

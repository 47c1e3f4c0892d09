"""The thesis' tape-measure calibration (SPEC §5 `fov`, §6 file), checked as a view that can exist.

The four boundary angles describe one camera: seen from the side, the front and back boundaries of
the view (elevation angles α1, α2 from the surface) meet at the camera, so the view w_fov wide closes
at the height h_w = w_fov / (cot α1 + cot α2); the left and right boundaries (β1, β2) close at
h_l = l_fov / (cot β1 + cot β2). A real camera is one point: h_w and h_l must agree. Tape-measured
angles never agree exactly; they must agree within a tolerance (10 % by default), or the file would
describe a view no camera has and every box's position would be off in one direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import ValidationError

from app.pose.calibration import CalibrationError, FovCalibration, FovFile


@dataclass(frozen=True)
class FovCheck:
    calibration: FovCalibration
    height_front_back: float  # h_w, from α1, α2 (inf when both are 90°)
    height_left_right: float  # h_l, from β1, β2
    warnings: list[str]


def _closing_height(span: float, a_deg: float, b_deg: float) -> float:
    cot = 1 / math.tan(math.radians(a_deg)) + 1 / math.tan(math.radians(b_deg))
    # Both angles 90° (to rounding): the boundaries are parallel, a camera infinitely far (telecentric).
    return math.inf if cot < 1e-12 else span / cot


def build_fov(
    *,
    units: str,
    image_size: tuple[int, int],
    l_fov: float,
    w_fov: float,
    x_fov: float,
    y_fov: float,
    alpha1_deg: float,
    alpha2_deg: float,
    beta1_deg: float,
    beta2_deg: float,
    k: float = 0.0,
    tolerance: float = 0.10,
) -> FovCheck:
    """A validated FovCalibration; CalibrationError names the field or the angles that disagree."""
    if not (0 < tolerance < 1):
        raise CalibrationError(f"tolerance: must be between 0 and 1 (a fraction), got {tolerance:g}")
    doc = {
        "model": "fov",
        "units": units,
        "image_size": list(image_size),
        "k": k,
        "x_fov": x_fov,
        "y_fov": y_fov,
        "l_fov": l_fov,
        "w_fov": w_fov,
        "alpha1_deg": alpha1_deg,
        "alpha2_deg": alpha2_deg,
        "beta1_deg": beta1_deg,
        "beta2_deg": beta2_deg,
    }
    try:
        spec = FovFile.model_validate(doc)
    except ValidationError as exc:
        raise CalibrationError(
            "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        ) from None
    h_w = _closing_height(w_fov, alpha1_deg, alpha2_deg)
    h_l = _closing_height(l_fov, beta1_deg, beta2_deg)
    if math.isinf(h_w) != math.isinf(h_l):
        which = "alpha1/alpha2 (front/back)" if math.isinf(h_w) else "beta1/beta2 (left/right)"
        raise CalibrationError(
            f"{which} are both 90° (a camera infinitely far) but the other pair is not: "
            "no camera has that view"
        )
    if not math.isinf(h_w):
        diff = abs(h_w - h_l) / max(h_w, h_l)
        if diff > tolerance:
            raise CalibrationError(
                f"alpha1/alpha2 (front/back: {alpha1_deg:g}°, {alpha2_deg:g}°) put the camera "
                f"{h_w:.4g} {units} up, beta1/beta2 (left/right: {beta1_deg:g}°, {beta2_deg:g}°) put it "
                f"{h_l:.4g} {units} up: {100 * diff:.0f} % apart, more than {100 * tolerance:g} %; "
                "re-measure the angles or the view"
            )
    cols, rows = image_size
    if k < 0:
        # r·(1 + k r²) must grow with r out to the image corners, or the lens model folds the image
        # back on itself: d/dr = 1 + 3 k r² > 0.
        r2 = ((cols - 1) / 2) ** 2 + ((rows - 1) / 2) ** 2
        if 1 + 3 * k * r2 <= 0:
            raise CalibrationError(
                f"k: {k:g} per pixel² folds the image over before its corners "
                f"(needs k > {-1 / (3 * r2):.3g} for {cols}x{rows})"
            )
    warnings = []
    # Square pixels looking straight down see l_fov / w_fov = cols / rows; a large difference usually
    # means the two lengths or the image size were swapped.
    aspect = (l_fov / cols) / (w_fov / rows)
    if abs(aspect - 1) > max(tolerance, 0.1):
        warnings.append(
            f"l_fov/w_fov = {l_fov / w_fov:.3g} but the image is {cols}x{rows} ({cols / rows:.3g}): "
            "pixels would be far from square; l_fov runs along image columns (X), w_fov up the image (Y)"
        )
    return FovCheck(FovCalibration(spec), h_w, h_l, warnings)

"""The intrinsics file of `rfid-pose calibrate intrinsics`: the camera alone, no surface yet.

```json
{"model": "intrinsics", "image_size": [640, 480],
 "camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
 "dist_coeffs": [k1, k2, p1, p2, k3], "rms": 0.12, "views": 14,
 "board": {"squares_x": 7, "squares_y": 5, "square_mm": 30, "marker_mm": 22, "dictionary": "DICT_4X4_50",
           "legacy_pattern": false}}
```

It has no units: the camera matrix and the distortion are in pixels and unitless. `rms` is OpenCV's
re-projection RMS over all views (pixels), `views` how many images went into it, `board` (optional)
the board they showed, a default for `calibrate surface`. Unknown keys are an error, as in SPEC §6.
`calibrate surface` also takes a SPEC §6 pinhole file as its intrinsics (its rvec/tvec are ignored).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError

from app.calibrate.board import BoardSpec
from app.pose.calibration import CalibrationError, CameraModelFields, Finite, PinholeFile, load_json_file


class IntrinsicsFile(CameraModelFields):
    model: Literal["intrinsics"]
    image_size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]
    dist_coeffs: list[Finite]
    rms: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    views: Annotated[int, Field(ge=1)]
    board: BoardSpec | None = None
    # One standard deviation of each intrinsic, OpenCV's stdDeviationsIntrinsics order (fx, fy, cx, cy,
    # then the distortion coefficients); optional: files written before it was recorded have none.
    std_dev_intrinsics: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] | None = None


@dataclass(frozen=True)
class CameraIntrinsics:
    """What `calibrate surface` needs from an intrinsics (or pinhole) file."""

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    image_size: tuple[int, int]
    rms: float | None
    board: BoardSpec | None
    std_dev_intrinsics: list[float] | None = None


def _errors(exc: ValidationError) -> str:
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'file'}: {e['msg']}" for e in exc.errors())


def intrinsics_document(
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray,
    image_size: tuple[int, int],
    rms: float,
    views: int,
    board: BoardSpec | None,
    std_dev_intrinsics: list[float] | None = None,
) -> dict[str, Any]:
    """The JSON document, validated by the schema before it is returned."""
    doc: dict[str, Any] = {
        "model": "intrinsics",
        "image_size": [int(image_size[0]), int(image_size[1])],
        "camera_matrix": np.asarray(camera_matrix, float).reshape(3, 3).tolist(),
        "dist_coeffs": np.asarray(dist_coeffs, float).ravel().tolist(),
        "rms": float(rms),
        "views": int(views),
    }
    if board is not None:
        doc["board"] = board.model_dump()
    if std_dev_intrinsics is not None:
        doc["std_dev_intrinsics"] = [float(v) for v in std_dev_intrinsics]
    try:
        IntrinsicsFile.model_validate(doc)
    except ValidationError as exc:
        raise CalibrationError(_errors(exc)) from None
    return doc


def intrinsics_from_dict(doc: Any) -> CameraIntrinsics:
    if not isinstance(doc, dict):
        raise CalibrationError("file: must be a JSON object")
    model = doc.get("model")
    try:
        if model == "intrinsics":
            f = IntrinsicsFile.model_validate(doc)
            return CameraIntrinsics(
                np.array(f.camera_matrix, float),
                np.array(f.dist_coeffs, float),
                (int(f.image_size[0]), int(f.image_size[1])),
                f.rms,
                f.board,
                f.std_dev_intrinsics,
            )
        if model == "pinhole":
            p = PinholeFile.model_validate(doc)
            return CameraIntrinsics(
                np.array(p.camera_matrix, float),
                np.array(p.dist_coeffs, float),
                (int(p.image_size[0]), int(p.image_size[1])),
                p.intrinsics_rms if p.intrinsics_rms is not None else p.rms,
                None,
                p.std_dev_intrinsics,
            )
    except ValidationError as exc:
        raise CalibrationError(_errors(exc)) from None
    raise CalibrationError(f"model: must be 'intrinsics' (or a 'pinhole' file), got {model!r}")


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read and validate an intrinsics file; CalibrationError names the file and the field."""
    return load_json_file(path, "intrinsics", intrinsics_from_dict)

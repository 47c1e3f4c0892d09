"""Calibration models (SPEC §6): how image pixels map to the surface planes Z = h.

Both models reduce to the same two operations, which is all the pose methods need:
- `undistort_px` / `distort_px`: raw pixels <-> ideal (distortion-free) pixels;
- `plane_homography(z)`: environment (X, Y) on the plane Z = z -> ideal pixels, a 3x3 homography.
For `pinhole` that homography is exact projective geometry; for `fov` (the thesis' tape-measure model)
it is the affine map of eq. 10.3-10.8, exact for a camera looking straight down.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from app.pose.distortion import (
    UNDISTORT_CRITERIA,
    opencv_undistort,
    thesis_distort,
    thesis_undistort,
)

Finite = Annotated[float, Field(allow_inf_nan=False)]
T = TypeVar("T")


_ZERO3 = np.zeros(3)


def invert_3x3(m: np.ndarray) -> np.ndarray:
    """A 3x3 inverse by OpenCV's LU. Not numpy.linalg: that goes through OpenBLAS, whose threads, asleep
    between frames, take tens of microseconds to wake (measured with benchmarks/bench_pose.py)."""
    return cv2.invert(np.asarray(m, float), flags=cv2.DECOMP_LU)[1]


class CalibrationError(ValueError):
    """A calibration file or model that cannot be used; the message names the field."""


class _FileBase(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    units: Literal["mm", "in"]
    image_size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]


Row3 = tuple[Finite, Finite, Finite]
CameraMatrix = tuple[Row3, Row3, Row3]


class CameraModelFields(BaseModel):
    """K and the distortion coefficients, validated alike wherever a file carries them (pinhole
    calibrations, intrinsics files), so that any intrinsics that load make a pinhole file that loads."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    camera_matrix: CameraMatrix
    dist_coeffs: list[Finite] = Field(default_factory=lambda: [0.0] * 5)

    @field_validator("dist_coeffs")
    @classmethod
    def _dist_len(cls, v: list[float]) -> list[float]:
        if len(v) not in (4, 5, 8, 12, 14):
            raise ValueError(f"must have 4, 5, 8, 12 or 14 numbers (OpenCV's models), got {len(v)}")
        return v

    @field_validator("camera_matrix")
    @classmethod
    def _camera_matrix(cls, m: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        if m[0][0] <= 0 or m[1][1] <= 0:
            raise ValueError("focal lengths fx = [0][0] and fy = [1][1] must be positive")
        if m[0][1] != 0 or m[1][0] != 0 or m[2][0] != 0 or m[2][1] != 0 or m[2][2] != 1:
            raise ValueError("must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew, as OpenCV calibrates)")
        return m


class PinholeFile(_FileBase, CameraModelFields):
    model: Literal["pinhole"]
    rvec: tuple[Finite, Finite, Finite]
    tvec: tuple[Finite, Finite, Finite]
    rms: Finite | None = Field(default=None, description="re-projection RMS of the calibration, pixels")
    # Optional, from `calibrate intrinsics` (OpenCV's calibrateCameraExtended): the lens fit's own RMS and
    # one standard deviation of each intrinsic (fx, fy, cx, cy, then the distortion coefficients).
    intrinsics_rms: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    std_dev_intrinsics: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] | None = None


class FovFile(_FileBase):
    model: Literal["fov"]
    k: Finite = 0.0
    x_fov: Finite
    y_fov: Finite
    l_fov: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    w_fov: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    alpha1_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)]
    alpha2_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)]
    beta1_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)]
    beta2_deg: Annotated[float, Field(gt=0, le=90, allow_inf_nan=False)]


class Calibration(ABC):
    model: str
    units: str
    image_size: tuple[int, int]

    @abstractmethod
    def undistort_px(self, points: np.ndarray) -> np.ndarray:
        """Raw image pixels (N x 2) -> ideal pixels."""

    @abstractmethod
    def distort_px(self, points: np.ndarray) -> np.ndarray:
        """Ideal pixels (N x 2) -> raw image pixels."""

    @abstractmethod
    def plane_homography(self, z: float) -> np.ndarray:
        """3x3 H with ideal_px ~ H·[X, Y, 1] for points on the plane Z = z; raises CalibrationError when
        that plane is not in front of the camera."""

    @abstractmethod
    def to_file(self) -> dict[str, Any]:
        """The SPEC §6 JSON document for this calibration."""

    def plane_to_ideal(self, xy: np.ndarray, z: float) -> np.ndarray:
        pts = np.asarray(xy, float).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(pts, self.plane_homography(z)).reshape(-1, 2)

    def ideal_to_plane(self, ideal: np.ndarray, z: float) -> np.ndarray:
        pts = np.asarray(ideal, float).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(pts, invert_3x3(self.plane_homography(z))).reshape(-1, 2)

    def raw_to_plane(self, raw: np.ndarray, z: float) -> np.ndarray:
        """Raw image pixels (N x 2) -> (X, Y) on the plane Z = z."""
        return self.ideal_to_plane(self.undistort_px(raw), z)

    def plane_to_raw(self, xy: np.ndarray, z: float, pre: np.ndarray | None = None) -> np.ndarray:
        """(X, Y) on the plane Z = z (N x 2) -> raw image pixels; `pre`, a 3x3 planar map, is applied
        to the points first (pattern coordinates -> plane, say)."""
        pts = np.asarray(xy, float).reshape(-1, 1, 2)
        if pre is not None:
            pts = cv2.perspectiveTransform(pts, np.asarray(pre, float))
        return self.distort_px(self.plane_to_ideal(pts, z))

    def plane_scaling(self, z_from: float, z_to: float) -> tuple[float, float, float] | None:
        """(cx, cy, s) when whatever the camera sees on the plane Z = z_from, back-projected onto the
        plane Z = z_to instead, is scaled by s about (cx, cy); None when the model has no such
        relation (then the caller back-projects onto each plane itself)."""
        return None

    def check_image(self, image: np.ndarray) -> None:
        h, w = image.shape[:2]
        if (w, h) != tuple(self.image_size):
            raise CalibrationError(
                f"image_size: the calibration is for {self.image_size[0]}x{self.image_size[1]} images, "
                f"this image is {w}x{h}"
            )


class PinholeCalibration(Calibration):
    """OpenCV's camera: X_cam = Rodrigues(rvec)·X_env + tvec, then K and the distortion coefficients."""

    model = "pinhole"

    def __init__(
        self,
        camera_matrix: np.ndarray,
        dist_coeffs: np.ndarray,
        rvec: np.ndarray,
        tvec: np.ndarray,
        image_size: tuple[int, int],
        units: str = "mm",
        rms: float | None = None,
        intrinsics_rms: float | None = None,
        std_dev_intrinsics: list[float] | None = None,
    ) -> None:
        self.camera_matrix = np.asarray(camera_matrix, float).reshape(3, 3)
        if self.camera_matrix[0, 1] != 0:
            raise CalibrationError("camera_matrix: skew [0][1] must be 0 (OpenCV's camera model)")
        self.dist_coeffs = np.asarray(dist_coeffs, float).ravel()
        self.rvec = np.asarray(rvec, float).ravel()
        self.tvec = np.asarray(tvec, float).ravel()
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.units = units
        self.rms = rms
        self.intrinsics_rms = intrinsics_rms
        self.std_dev_intrinsics = (
            None if std_dev_intrinsics is None else [float(v) for v in std_dev_intrinsics]
        )
        self.rotation = cv2.Rodrigues(self.rvec)[0]
        self._k_inv = invert_3x3(self.camera_matrix)
        self._focal = np.array([self.camera_matrix[0, 0], self.camera_matrix[1, 1]])
        self._principal = self.camera_matrix[:2, 2].copy()
        self._has_distortion = bool(np.any(self.dist_coeffs))
        self._plane_cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.camera_centre = -self.rotation.T @ self.tvec
        self._camera_z = float(self.camera_centre[2])
        self._validate_view()
        # The surface plane's matrices, which the pinhole method fits every pattern on, are made when
        # the calibration is, not in the first frame that needs them.
        self._plane(0.0)

    def _validate_view(self) -> None:
        if self.camera_centre[2] <= 0:
            raise CalibrationError(
                f"rvec/tvec: the camera centre is at Z = {self.camera_centre[2]:.4g} {self.units}, "
                "not above the surface (Z up)"
            )
        # Every corner of the image must see the surface in front of the camera, or part of the image
        # would be sky and back-projection onto the shelf would be meaningless there.
        w, h = self.image_size
        corners = np.array(
            [[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [(w - 1) / 2, (h - 1) / 2]], float
        )
        rays = self._rays(self.undistort_px(corners))
        if np.any(rays[:, 2] >= 0):
            raise CalibrationError(
                "rvec/tvec: the camera does not look down at the surface over the whole image"
            )

    def _rays(self, ideal: np.ndarray) -> np.ndarray:
        homog = np.c_[ideal, np.ones(len(ideal))]
        return (self.rotation.T @ self._k_inv @ homog.T).T

    def undistort_px(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, float).reshape(-1, 2)
        if len(pts) == 0 or not self._has_distortion:
            return pts.copy()
        return opencv_undistort(pts, self.camera_matrix, self.dist_coeffs)

    def distort_px(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, float).reshape(-1, 2)
        if len(pts) == 0 or not self._has_distortion:
            return pts.copy()
        # Back to normalised coordinates (K has no skew here: validated), then OpenCV's own model.
        homog = np.ones((len(pts), 3))
        homog[:, :2] = (pts - self._principal) / self._focal
        out, _ = cv2.projectPoints(homog, _ZERO3, _ZERO3, self.camera_matrix, self.dist_coeffs)
        return out.reshape(-1, 2)

    def _check_plane(self, z: float) -> None:
        if z >= self._camera_z:
            raise CalibrationError(
                f"the plane Z = {z:.4g} {self.units} is not below the camera (Z = {self._camera_z:.4g})"
            )

    def plane_homography(self, z: float) -> np.ndarray:
        self._check_plane(z)
        return self._plane(z)[0]

    def _plane(self, z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(H, H⁻¹, G, G⁻¹) of the plane Z = z, with G the plane -> normalised camera coordinates
        (H = K·G); cached: a box's few heights are asked for every frame."""
        hit = self._plane_cache.get(z)
        if hit is None:
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.rotation.tolist()
            t0, t1, t2 = self.tvec.tolist()
            to_camera = np.array(
                [[r00, r01, z * r02 + t0], [r10, r11, z * r12 + t1], [r20, r21, z * r22 + t2]]
            )
            from_camera = invert_3x3(to_camera)
            hit = (self.camera_matrix @ to_camera, from_camera @ self._k_inv, to_camera, from_camera)
            if len(self._plane_cache) > 64:
                self._plane_cache.clear()
            self._plane_cache[z] = hit
        return hit

    def ideal_to_plane(self, ideal: np.ndarray, z: float) -> np.ndarray:
        self._check_plane(z)
        pts = np.asarray(ideal, float).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(pts, self._plane(z)[1]).reshape(-1, 2)

    def plane_to_ideal(self, xy: np.ndarray, z: float) -> np.ndarray:
        pts = np.asarray(xy, float).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(pts, self.plane_homography(z)).reshape(-1, 2)

    def raw_to_plane(self, raw: np.ndarray, z: float) -> np.ndarray:
        # One OpenCV call: undistortPoints applies R, here the plane's inverse homography in normalised
        # coordinates, with the perspective division, after removing the distortion.
        self._check_plane(z)
        pts = np.asarray(raw).reshape(-1, 1, 2)
        if pts.dtype not in (np.float32, np.float64):
            pts = pts.astype(np.float64)
        out = cv2.undistortPoints(
            pts,
            self.camera_matrix,
            self.dist_coeffs,
            R=self._plane(z)[3],
            P=None,
            criteria=UNDISTORT_CRITERIA,
        )
        return out.reshape(-1, 2)

    def plane_to_raw(self, xy: np.ndarray, z: float, pre: np.ndarray | None = None) -> np.ndarray:
        # Plane -> camera coordinates by one 3x3 product (projectPoints divides by depth itself), then
        # OpenCV's distortion and K.
        self._check_plane(z)
        to_camera = self._plane(z)[2] if pre is None else self._plane(z)[2] @ pre
        cam = cv2.transform(np.asarray(xy, float).reshape(-1, 1, 2), to_camera)
        out, _ = cv2.projectPoints(cam, _ZERO3, _ZERO3, self.camera_matrix, self.dist_coeffs)
        return out.reshape(-1, 2)

    def plane_scaling(self, z_from: float, z_to: float) -> tuple[float, float, float] | None:
        # Back-projection through the camera centre from one horizontal plane to another is a
        # homothety about the centre's foot point.
        self._check_plane(z_from)
        self._check_plane(z_to)
        cx, cy, cz = self.camera_centre.tolist()
        return cx, cy, (cz - z_to) / (cz - z_from)

    def project(self, points_env: np.ndarray) -> np.ndarray:
        """Environment points (N x 3) -> raw pixels, with distortion."""
        pts = np.asarray(points_env, float).reshape(-1, 3)
        out, _ = cv2.projectPoints(pts, self.rvec, self.tvec, self.camera_matrix, self.dist_coeffs)
        return out.reshape(-1, 2)

    def to_file(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "model": "pinhole",
            "units": self.units,
            "image_size": list(self.image_size),
            "camera_matrix": self.camera_matrix.tolist(),
            "dist_coeffs": self.dist_coeffs.tolist(),
            "rvec": self.rvec.tolist(),
            "tvec": self.tvec.tolist(),
        }
        if self.rms is not None:
            doc["rms"] = self.rms
        if self.intrinsics_rms is not None:
            doc["intrinsics_rms"] = self.intrinsics_rms
        if self.std_dev_intrinsics is not None:
            doc["std_dev_intrinsics"] = list(self.std_dev_intrinsics)
        return doc


class FovCalibration(Calibration):
    """The thesis' field-of-view model (10.8, eq. 10.3-10.8), made right-handed as SPEC §5 states."""

    model = "fov"

    def __init__(self, spec: FovFile) -> None:
        self.spec = spec
        self.units = spec.units
        self.image_size = (int(spec.image_size[0]), int(spec.image_size[1]))
        self.k = spec.k
        self._cot = {
            name: 1.0 / math.tan(math.radians(getattr(spec, name)))
            for name in ("alpha1_deg", "alpha2_deg", "beta1_deg", "beta2_deg")
        }

    def camera_height(self) -> float:
        """The height at which the view shrinks to nothing: no box face can be at or above it."""
        c = self._cot
        return min(
            self.spec.l_fov / (c["beta1_deg"] + c["beta2_deg"]),
            self.spec.w_fov / (c["alpha1_deg"] + c["alpha2_deg"]),
        )

    def undistort_px(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, float).reshape(-1, 2)
        return thesis_undistort(pts, self.k, self.image_size) if self.k else pts.copy()

    def distort_px(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, float).reshape(-1, 2)
        return thesis_distort(pts, self.k, self.image_size) if self.k else pts.copy()

    def plane_homography(self, z: float) -> np.ndarray:
        s, c = self.spec, self._cot
        l_h = s.l_fov - z * c["beta1_deg"] - z * c["beta2_deg"]
        w_h = s.w_fov - z * c["alpha1_deg"] - z * c["alpha2_deg"]
        if l_h <= 0 or w_h <= 0:
            raise CalibrationError(
                f"the plane Z = {z:.4g} {self.units} is above the camera's view (l_h or w_h <= 0)"
            )
        cols, rows = self.image_size
        # ideal pixel (u, v) -> (X, Y): x' = u + 0.5 columns from the left edge, y' = rows - 0.5 - v up
        # from the bottom edge (SPEC §5).
        a = np.array(
            [
                [l_h / cols, 0.0, s.x_fov + z * c["beta1_deg"] + 0.5 * l_h / cols],
                [0.0, -w_h / rows, s.y_fov + z * c["alpha1_deg"] + w_h * (rows - 0.5) / rows],
                [0.0, 0.0, 1.0],
            ]
        )
        return invert_3x3(a)

    def to_file(self) -> dict[str, Any]:
        doc = self.spec.model_dump()
        doc["image_size"] = list(doc["image_size"])
        return doc


def _format_validation(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith(("PinholeFile", "FovFile")))
        parts.append(f"{loc or 'file'}: {err['msg']}")
    return "; ".join(parts)


def calibration_from_dict(doc: Any) -> Calibration:
    """A validated Calibration from a parsed JSON document; CalibrationError names the bad field."""
    if not isinstance(doc, dict):
        raise CalibrationError("file: a calibration must be a JSON object")
    model = doc.get("model")
    try:
        if model == "pinhole":
            f = PinholeFile.model_validate(doc)
            return PinholeCalibration(
                np.array(f.camera_matrix),
                np.array(f.dist_coeffs),
                np.array(f.rvec),
                np.array(f.tvec),
                f.image_size,
                f.units,
                f.rms,
                f.intrinsics_rms,
                f.std_dev_intrinsics,
            )
        if model == "fov":
            return FovCalibration(FovFile.model_validate(doc))
    except ValidationError as exc:
        raise CalibrationError(_format_validation(exc)) from None
    raise CalibrationError(f"model: must be 'pinhole' or 'fov', got {model!r}")


def load_json_file(path: str | Path, what: str, parse: Callable[[Any], T]) -> T:
    """Read a JSON file and hand it to `parse`; every failure is a one-line CalibrationError that
    names the file (and, from `parse`, the field)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"cannot read {what} {p}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{p}: not JSON ({exc.msg} at line {exc.lineno})") from None
    try:
        return parse(doc)
    except CalibrationError as exc:
        raise CalibrationError(f"{p}: {exc}") from None


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a SPEC §6 calibration file."""
    return load_json_file(path, "calibration", calibration_from_dict)

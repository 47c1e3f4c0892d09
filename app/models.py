"""The JSON contracts other programs rely on (SPEC §11). Field names are fixed: add, never rename."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

PoseStatus = Literal[
    "ok",
    "no_pattern",
    "ambiguous",
    "pml_error",
    "camera_error",
    "reader_error",
    "pending",
    "not_in_view",
    "uncertain",
]


class DimsModel(BaseModel):
    model_config = ConfigDict(extra="forbid")

    length: float = Field(gt=0)
    width: float = Field(gt=0)
    height: float = Field(gt=0)


class PoseQuality(BaseModel):
    """How much the pose can be trusted; at least the pattern's size and the cell-read margins."""

    model_config = ConfigDict(extra="forbid")

    pattern_px: float = Field(description="pattern's long side in image pixels")
    pattern_area_px: float = Field(description="area of the filled pattern blob in pixels")
    cell_margins: list[float] = Field(
        description=(
            "per cell (bit 0..4), how far its samples sit from the threshold, 0..1 of the contrast; 0 for"
            " a cell whose samples blur mixed, read from a blurred model of the pattern"
        )
    )
    size_error: float | None = Field(
        default=None, description="relative difference between the measured and the expected pattern size"
    )
    threshold: float | None = Field(default=None, description="grey level that split white from black")
    support: Literal["surface", "stack", "measured"] | None = Field(
        default=None,
        description="what the box stands on: the surface, a stack of the given boxes (the measured height "
        "snapped to it), or neither (the height as measured)",
    )
    support_z: float | None = Field(default=None, description="Z of the face the box rests on, in `units`")
    height_measured: float | None = Field(
        default=None, description="the up face's Z measured from the pattern's size in the image"
    )
    height_sigma: float | None = Field(default=None, description="standard uncertainty of height_measured")
    edge_rms_px: float | None = Field(
        default=None, description="largest side's RMS distance of the outline's edge points to its fit, px"
    )
    edge_points: list[int] | None = Field(
        default=None, description="edge points kept per side of the outline fit (4 sides)"
    )
    edge_px_per_unit: float | None = Field(
        default=None, description="pixels per `units` on the up face's plane at the pattern"
    )
    aspect_error: float | None = Field(
        default=None, description="relative difference of the pattern's length / width from 5.5 / 1.5"
    )
    skew_deg: float | None = Field(
        default=None, description="largest angle between opposite sides of the fitted outline on its plane"
    )
    tilted_ends: bool | None = Field(
        default=None,
        description=(
            "the short sides were tilted past 7° by a blurred end, glare or a label, not as a face seen at a "
            "slant (their lines miss the camera's foot): posed from the long sides, its yaw bound widened"
        ),
    )


class PoseCandidate(BaseModel):
    """One pattern that may be an ambiguous box's (SPEC §12): where that box would be if it were."""

    model_config = ConfigDict(extra="forbid")

    P: list[float]
    R: list[list[float]]
    side: int = Field(ge=1, le=6)
    phi_deg: float
    quaternion: list[float]
    image_px: list[float]
    support: Literal["surface", "stack", "measured"] | None = None


class PoseUncertainty(BaseModel):
    """95 % bounds of the pose, computed per pose from the measurement (SPEC §11): on honest data 95 %
    of true errors fall inside them."""

    model_config = ConfigDict(extra="forbid")

    xy_95: float = Field(ge=0, description="radius on the surface plane, in `units`, around P's (x, y)")
    z_95: float = Field(ge=0, description="bound of P's z, in `units`")
    angle_95_deg: float = Field(ge=0, description="bound of the yaw phi, degrees")


class Pose(BaseModel):
    """One box's pose: P and R in the environment frame (SPEC §5), with how it was found."""

    model_config = ConfigDict(extra="forbid")

    epc: str | None = Field(description="24 hex digits, upper case; null when the detection has no EPC")
    status: PoseStatus = "ok"
    detail: str | None = Field(default=None, description="why the pose is not ok, when it is not")
    P: list[float] | None = Field(description="position of the box centre [x, y, z] in `units`")
    R: list[list[float]] | None = Field(description="3x3 rotation, rows of the matrix; columns = object axes")
    units: str
    side: int | None = Field(ge=1, le=6, description="number of the side facing up (1-6)")
    theta_deg: float | None = Field(description="pattern axis angle about Z, CCW from +X, in [-90, 90)")
    delta_deg: float | None = Field(description="0 or 180: offset from the axis to the read direction")
    phi_deg: float | None = Field(default=None, description="read direction theta + delta, in [0, 360)")
    euler_xyz_deg: list[float] | None = Field(
        description="[gamma, beta, alpha]: R = Rz(alpha) Ry(beta) Rx(gamma)"
    )
    euler_zyz_deg: list[float] | None = Field(
        description="[alpha, beta, gamma]: R = Rz(alpha) Ry(beta) Rz(gamma)"
    )
    quaternion: list[float] | None = Field(description="[w, x, y, z], w >= 0")
    image_px: list[float] | None = Field(
        description="pattern centre in the image [x, y], pixel (0,0) = centre of top-left"
    )
    dims: DimsModel | None
    captured_at: datetime | None = Field(description="RFC 3339 UTC time of the frame")
    frame: int | None = Field(description="frame counter of the camera")
    present: bool = True
    method: str | None = Field(description="pose method: pinhole (exact) or thesis")
    quality: PoseQuality | None = None
    uncertainty: PoseUncertainty | None = Field(
        default=None, description="95 % bounds of P and the yaw, from the measurement itself"
    )
    antenna: int | None = None
    urn: str | None = Field(default=None, description="GS1 pure-identity URN of the EPC, where it decodes")
    candidates: list[PoseCandidate] | None = Field(
        default=None,
        description="status ambiguous: every pattern that may be this box's (SPEC §12), never a guess",
    )
    assigned_by: str | None = Field(
        default=None,
        description="shelf policy: the rule that matched the pattern to this EPC (dimensions, continuity, "
        "arrival, moved, zone)",
    )
    station: str | None = Field(
        default=None,
        description="station that posed it (MQTT and the fleet view, SPEC §14); null on a station's own API",
    )


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None

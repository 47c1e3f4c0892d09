"""Response bodies of the service's own routes (the Pose contract itself lives in app.models)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from app.models import Pose


class TagView(BaseModel):
    model_config = ConfigDict(extra="forbid")

    epc: str = Field(description="24 hex digits, upper case")
    urn: str | None = Field(default=None, description="GS1 pure-identity URN, where the EPC decodes")
    antenna: int = Field(description="antenna of the newest read (1-based)")
    rssi_dbm: float | None = Field(
        description="signal strength of the newest read, where the protocol reports it"
    )
    last_seen_s: float = Field(description="seconds since the newest read")
    reads: int = Field(description="reads counted since the service first saw the tag")
    present: bool = Field(description="present by the presence rule (N reads within T s, not lost)")


class ComponentHealth(BaseModel):
    model_config = ConfigDict(extra="forbid")

    ok: bool
    detail: str
    since_s: float = Field(description="seconds in this state")
    info: dict[str, Any] = Field(default_factory=dict)


class Readiness(BaseModel):
    model_config = ConfigDict(extra="forbid")

    ready: bool
    components: dict[str, ComponentHealth]


class Liveness(BaseModel):
    model_config = ConfigDict(extra="forbid")

    status: str = "ok"
    version: str


class DetectResult(BaseModel):
    """Like one line of `rfid-pose detect`: the poses found, or why none was."""

    model_config = ConfigDict(extra="forbid")

    poses: list[Pose]
    error: str | None = Field(description="why no pose was found, when none was")
    elapsed_ms: float = Field(description="time spent in the pose core")
    image_size: list[int] = Field(description="[width, height] of the uploaded image")


EXAMPLE_POSE: dict[str, Any] = {
    "epc": "354A57182C246FFFFFFFFFFF",
    "status": "ok",
    "detail": None,
    "P": [203.1, 152.4, 25.0],
    "R": [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
    "units": "mm",
    "side": 1,
    "theta_deg": 90.0,
    "delta_deg": 0.0,
    "phi_deg": 90.0,
    "euler_xyz_deg": [-90.0, -90.0, 0.0],
    "euler_zyz_deg": [90.0, 90.0, 180.0],
    "quaternion": [0.5, -0.5, -0.5, -0.5],
    "image_px": [319.5, 239.5],
    "dims": {"length": 254.0, "width": 127.0, "height": 50.0},
    "captured_at": "2024-05-01T12:00:00.250000Z",
    "frame": 1234,
    "present": True,
    "method": "pinhole",
    "quality": {
        "pattern_px": 180.0,
        "pattern_area_px": 5800.0,
        "cell_margins": [0.9, 0.8, 0.85, 0.9, 0.88],
        "size_error": 0.01,
        "threshold": 121.0,
    },
    "uncertainty": {"xy_95": 0.04, "z_95": 0.0, "angle_95_deg": 0.05},
    "antenna": 1,
    "urn": None,
}

EXAMPLE_AMBIGUOUS: dict[str, Any] = {
    **{k: None for k in EXAMPLE_POSE},
    "epc": "354A57182C246FFFFFFFFFFF",
    "status": "ambiguous",
    "detail": "2 EPCs in the field; a pose needs exactly one (thesis 10.4)",
    "units": "mm",
    "present": True,
    "antenna": 1,
}

EXAMPLE_AMBIGUOUS_SHELF: dict[str, Any] = {
    **{k: None for k in EXAMPLE_POSE},
    "epc": "3034257BF7194E400000303A",
    "status": "ambiguous",
    "detail": (
        "2 EPC(s) of these dimensions and 2 pattern(s) that may be this one's; no cue (continuity, "
        "arrival, zone) decides"
    ),
    "units": "mm",
    "dims": {"length": 120.0, "width": 80.0, "height": 60.0},
    "present": True,
    "antenna": 3,
    "candidates": [
        {
            "P": [80.0, 70.0, 30.0],
            "R": [[0.0, 0.173648, 0.984808], [0.0, -0.984808, 0.173648], [1.0, 0.0, 0.0]],
            "side": 1,
            "phi_deg": 10.0,
            "quaternion": [0.061628, -0.704416, -0.061628, -0.704416],
            "image_px": [200.5, 330.1],
        },
        {
            "P": [210.0, 120.0, 30.0],
            "R": [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
            "side": 1,
            "phi_deg": 90.0,
            "quaternion": [0.5, -0.5, -0.5, -0.5],
            "image_px": [318.8, 268.4],
        },
    ],
}

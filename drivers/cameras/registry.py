"""Camera sources by name: `opencv:<index|path|url>`, `file:<path>`, `synthetic[:<scene.json>]`.

`parse_camera_source` is pure and cheap (settings validation uses it); `create_camera` imports the
implementation only when it is asked for. The `synthetic` kind renders the simulated shelf, which
needs the pose core, so it lives above the drivers (`app.sim.camera`); `app.cameras.create_camera`
is the factory that knows every kind.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from drivers.cameras.base import Camera

FORMS = "opencv:<index|path|url>, file:<image path>, synthetic or synthetic:<scene.json>"


@dataclass(frozen=True, slots=True)
class CameraSource:
    kind: Literal["opencv", "file", "synthetic"]
    target: int | str | None  # device index, path or URL; scene file for synthetic (None = the given world)


def parse_camera_source(source: str) -> CameraSource:
    """Split a source string; raises ValueError naming the accepted forms."""
    text = source.strip()
    kind, sep, rest = text.partition(":")
    kind = kind.lower()
    if kind == "synthetic":
        return CameraSource("synthetic", rest.strip() or None)
    if not sep or not rest.strip():
        raise ValueError(f"camera source {source!r} is not one of: {FORMS}")
    rest = rest.strip()
    if kind == "opencv":
        return CameraSource("opencv", int(rest) if rest.isdigit() else rest)
    if kind == "file":
        return CameraSource("file", rest)
    raise ValueError(f"unknown camera kind {kind!r} in {source!r}; use one of: {FORMS}")


def create_camera(
    source: str, *, width: int | None = None, height: int | None = None, **options: Any
) -> Camera:
    """A hardware or still-image camera, not yet started; `synthetic` is refused here (see above)."""
    parsed = parse_camera_source(source)
    if parsed.kind == "opencv":
        from drivers.cameras.opencv_camera import OpenCVCamera

        assert parsed.target is not None
        return OpenCVCamera(parsed.target, source=source, width=width, height=height, **options)
    if parsed.kind == "file":
        from drivers.cameras.still import StillCamera

        return StillCamera(Path(str(parsed.target)), source=source)
    raise ValueError("synthetic cameras are made by app.cameras.create_camera, not by the drivers")

"""Camera sources by name: `opencv:<index|path|url>`, `file:<path>`, `synthetic[:<scene.json>]`.

`parse_camera_source` is pure and cheap (settings validation uses it); `create_camera` imports the
implementation only when it is asked for.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from drivers.cameras.base import Camera

if TYPE_CHECKING:
    from drivers.cameras.synthetic import CameraModel
    from drivers.world import World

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
    source: str,
    *,
    world: World | None = None,
    camera_model: CameraModel | None = None,
    width: int | None = None,
    height: int | None = None,
    **options: Any,
) -> Camera:
    """A camera, not yet started. `synthetic` renders `world` (or the scene file it names)."""
    parsed = parse_camera_source(source)
    if parsed.kind == "opencv":
        from drivers.cameras.opencv_camera import OpenCVCamera

        assert parsed.target is not None
        return OpenCVCamera(parsed.target, source=source, width=width, height=height, **options)
    if parsed.kind == "file":
        from drivers.cameras.still import StillCamera

        return StillCamera(Path(str(parsed.target)), source=source)
    from drivers.cameras.synthetic_camera import SyntheticCamera

    if parsed.target is not None:
        from drivers.world import World

        if world is not None:
            raise ValueError("give either a scene file in the source or a world, not both")
        world = World.from_scene_file(Path(str(parsed.target)))
    return SyntheticCamera(
        world, camera_model=camera_model, width=width, height=height, source=source, **options
    )

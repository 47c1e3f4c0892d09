"""Every camera kind by its source string: the drivers' (`opencv:`, `file:`) and the simulated
shelf's (`synthetic[:<scene.json>]`), which needs the pose core and so cannot live in `drivers/`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.cameras import registry
from drivers.cameras.base import Camera

if TYPE_CHECKING:
    from app.sim.render import CameraModel
    from app.sim.world import World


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
    parsed = registry.parse_camera_source(source)
    if parsed.kind != "synthetic":
        return registry.create_camera(source, width=width, height=height, **options)
    from app.sim.camera import SyntheticCamera

    if parsed.target is not None:
        from app.sim.world import SceneFileWorld

        if world is not None:
            raise ValueError("give either a scene file in the source or a world, not both")
        world = SceneFileWorld(Path(str(parsed.target)))  # follows the file as it changes
    return SyntheticCamera(
        world, camera_model=camera_model, width=width, height=height, source=source, **options
    )

"""Random scenes of the thesis bench for tests and benchmarks: one box, random everything."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.pose.dims import Dims
from app.sim.render import SURFACE_MM, BoxPlacement, CameraModel, Photometry


@dataclass(frozen=True)
class Scene:
    camera: CameraModel
    boxes: tuple[BoxPlacement, ...]
    photometry: Photometry
    specks: int
    seed: int


def random_box(rng: np.random.Generator, *, epc: str | None = None, margin: float = 0.25) -> BoxPlacement:
    """A box under 152 mm (the thesis' boxes) somewhere in the middle of the shelf."""
    length = float(rng.uniform(90.0, 152.0))
    width = float(rng.uniform(60.0, length))
    height = float(rng.uniform(35.0, width))
    dims = Dims(length, width, height)
    x = float(rng.uniform(margin, 1 - margin) * SURFACE_MM[0])
    y = float(rng.uniform(margin, 1 - margin) * SURFACE_MM[1])
    return BoxPlacement(dims, int(rng.integers(1, 7)), float(rng.uniform(0, 360)), x, y, epc)


def random_camera(
    rng: np.random.Generator, width: int, height: int, *, max_tilt_deg: float = 15.0
) -> CameraModel:
    k1 = float(rng.uniform(-0.25, 0.05))
    k2 = float(rng.uniform(-0.05, 0.1))
    p1, p2 = (float(v) for v in rng.uniform(-0.002, 0.002, 2))
    return CameraModel.thesis_bench(
        width,
        height,
        tilt_deg=float(rng.uniform(0, max_tilt_deg)),
        tilt_dir_deg=float(rng.uniform(0, 360)),
        dist_coeffs=(k1, k2, p1, p2, 0.0),
        camera_height=float(rng.uniform(560, 640)),
    )


def random_photometry(rng: np.random.Generator) -> Photometry:
    black = float(rng.uniform(5, 50))
    white = float(rng.uniform(max(black + 90, 150), 250))
    tint = tuple(float(v) for v in rng.uniform(0.85, 1.15, 3))
    return Photometry(
        black, white, (tint[0], tint[1], tint[2]), float(rng.uniform(0.3, 0.9)), float(rng.uniform(0.5, 4.0))
    )


def random_scene(seed: int, width: int = 320, height: int = 240) -> Scene:
    rng = np.random.default_rng(seed)
    return Scene(
        random_camera(rng, width, height),
        (random_box(rng),),
        random_photometry(rng),
        int(rng.integers(0, 6)),
        seed,
    )

"""The pattern standard (SPEC §3) and the side table (SPEC §2).

A pattern is five square cells of side c in a row along the face's long axis, inside a white frame of
width c/4: outer size 5.5c x 1.5c. Cell k (k = 0..4) is centred at (k - 2)·c along the read direction;
white = 1. Bit 0 is always 1 and bit 4 always 0, so the white end says which way the pattern reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.pose.dims import Dims

PATTERN_LONG_CELLS = 5.5  # outer long side, in cells
PATTERN_SHORT_CELLS = 1.5  # outer short side, in cells
FRAME_CELLS = 0.25  # frame width, in cells
CELL_OFFSETS = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])  # cell centres along the read direction, in cells
# A cell is read at its centre and its 8 neighbours (9.8): these steps (of the sample spacing) along
# the pattern and across it, along-major: the order app.pose.estimate samples them in.
SAMPLE_STEPS = (-1.0, 0.0, 1.0)


def sample_spread(cell_px: float) -> float:
    """How far (cells) a cell's 8 neighbour samples sit from its centre: a quarter of a cell, or one
    pixel when a cell is under 4 pixels wide."""
    return min(0.25, 1.0 / max(cell_px, 1e-6))


@dataclass(frozen=True, slots=True)
class SideGeometry:
    """Where a side sits on the box, in object coordinates (x ∥ H, y ∥ W, z ∥ L)."""

    side: int
    name: str
    normal_axis: int  # 0 = x, 1 = y, 2 = z
    normal_sign: int
    long_axis: int  # read direction = +long_axis
    short_axis: int


SIDES: dict[int, SideGeometry] = {
    1: SideGeometry(1, "front", 0, +1, 2, 1),
    2: SideGeometry(2, "back", 0, -1, 2, 1),
    3: SideGeometry(3, "right", 1, +1, 2, 0),
    4: SideGeometry(4, "left", 1, -1, 2, 0),
    5: SideGeometry(5, "top", 2, +1, 1, 0),
    6: SideGeometry(6, "bottom", 2, -1, 1, 0),
}


def half_extents(dims: Dims) -> np.ndarray:
    """Half the box's extent along its object axes x, y, z (= H/2, W/2, L/2)."""
    return np.array([dims.height, dims.width, dims.length]) / 2.0


def _extent(dims: Dims, axis: int) -> float:
    # Plain floats: these run for every pattern of every frame, where numpy's call overhead shows.
    return (dims.height, dims.width, dims.length)[axis]


def face_size(dims: Dims, side: int) -> tuple[float, float]:
    """(long, short) edge lengths of a face."""
    g = SIDES[side]
    return _extent(dims, g.long_axis), _extent(dims, g.short_axis)


def up_height(dims: Dims, side: int) -> float:
    """Height h of the face above the surface when this side faces up (the box's extent along the normal)."""
    return _extent(dims, SIDES[side].normal_axis)


def cell_size(dims: Dims, side: int) -> float:
    """c for this face: the pattern covers at most half the face in either direction."""
    long, short = face_size(dims, side)
    return min(0.5 * long / PATTERN_LONG_CELLS, 0.5 * short / PATTERN_SHORT_CELLS)


def side_bits(side: int) -> tuple[int, int, int, int, int]:
    """Bits 0..4 of a side's pattern: 1, b1, b2, b3, 0 with side = 4·b1 + 2·b2 + b3 (eq. 7.1)."""
    if side not in SIDES:
        raise ValueError(f"side must be 1..6, got {side}")
    return (1, (side >> 2) & 1, (side >> 1) & 1, side & 1, 0)


def side_from_bits(bits: tuple[int, ...] | list[int]) -> int | None:
    """The side a read of bits 0..4 encodes, or None when it breaks the standard."""
    if len(bits) != 5 or bits[0] != 1 or bits[4] != 0:
        return None
    side = 4 * bits[1] + 2 * bits[2] + bits[3]
    return side if 1 <= side <= 6 else None


def pattern_cells_mask(side: int, texels_per_cell: int) -> np.ndarray:
    """The pattern as a float image (1 white, 0 black), long axis along columns, bit 0 at column 0."""
    t = texels_per_cell
    frame = t // 4 if t % 4 == 0 else None
    if frame is None:
        raise ValueError("texels_per_cell must be a multiple of 4 so that the frame is whole texels")
    height, width = int(1.5 * t), int(5.5 * t)
    img = np.ones((height, width), np.float32)
    for k, bit in enumerate(side_bits(side)):
        if bit == 0:
            x0 = frame + k * t
            img[frame : frame + t, x0 : x0 + t] = 0.0
    return img

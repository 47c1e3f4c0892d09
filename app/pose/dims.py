"""Box dimensions, always sorted so that length >= width >= height > 0 (SPEC §2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from app.units import convert_length


@dataclass(frozen=True, slots=True)
class Dims:
    length: float
    width: float
    height: float

    def __post_init__(self) -> None:
        values = (self.length, self.width, self.height)
        if not all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"dimensions must be finite positive numbers, got {values}")
        if not self.length >= self.width >= self.height:
            raise ValueError(
                f"dimensions must satisfy length >= width >= height, got {values}; use Dims.sorted"
            )

    @classmethod
    def sorted(cls, a: float, b: float, c: float) -> Dims:
        """Any three edge lengths, in any order."""
        values = [float(a), float(b), float(c)]
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"dimensions must be finite positive numbers, got {tuple(values)}")
        length, width, height = sorted(values, reverse=True)
        return cls(length, width, height)

    def converted(self, from_unit: str, to_unit: str) -> Dims:
        return Dims(*(convert_length(v, from_unit, to_unit) for v in (self.length, self.width, self.height)))

    def as_dict(self) -> dict[str, float]:
        return {"length": self.length, "width": self.width, "height": self.height}

"""Length units used by PML files (mm, cm, m, in) and calibration files (mm, in)."""

from __future__ import annotations

from typing import Literal

LengthUnit = Literal["mm", "cm", "m", "in"]
CalibrationUnit = Literal["mm", "in"]

MM_PER_UNIT: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}


def convert_length(value: float, from_unit: str, to_unit: str) -> float:
    """`value` in `from_unit` expressed in `to_unit`; raises ValueError for an unknown unit."""
    try:
        return value * MM_PER_UNIT[from_unit] / MM_PER_UNIT[to_unit]
    except KeyError as exc:
        raise ValueError(
            f"unknown length unit {exc.args[0]!r} (use one of {', '.join(MM_PER_UNIT)})"
        ) from None

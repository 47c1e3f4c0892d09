"""Printable patterns (SPEC §3) for the six faces of a box, at true scale, as SVG and PNG.

Each sheet is one face: the face at its real size in black with the white pattern centred on it, a
white margin with a cut line, and labels saying which side it is, which edge is which and which way
the pattern reads, so the print can be glued on the right face the right way round.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from app.png import write_png
from app.pose.dims import Dims
from app.pose.pattern import (
    FRAME_CELLS,
    PATTERN_LONG_CELLS,
    PATTERN_SHORT_CELLS,
    SIDES,
    cell_size,
    face_size,
    side_bits,
)
from app.units import convert_length

MARGIN_MM = 12.0
_AXIS_NAME = {0: "x (height H)", 1: "y (width W)", 2: "z (length L)"}


@dataclass(frozen=True)
class FaceSheet:
    side: int
    svg: Path
    png: Path
    face_mm: tuple[float, float]  # (long, short)
    cell_mm: float


def _labels(side: int, dims_mm: Dims, units: str) -> tuple[str, str, str]:
    g = SIDES[side]
    long_mm, short_mm = face_size(dims_mm, side)
    scale = convert_length(1.0, "mm", units)
    title = f"side {side} ({g.name}, outward normal {'+-'[g.normal_sign < 0]}{'xyz'[g.normal_axis]})"
    edges = (
        f"long edge {long_mm * scale:.4g} {units} = object {_AXIS_NAME[g.long_axis]};  "
        f"short edge {short_mm * scale:.4g} {units} = object {_AXIS_NAME[g.short_axis]}"
    )
    read = f"pattern reads bit 0 (white end) -> bit 4 (black end) along +{'xyz'[g.long_axis]}"
    return title, edges, read


def face_svg(side: int, dims_mm: Dims, units: str) -> str:
    """The sheet for one face as SVG, sized in millimetres."""
    long_mm, short_mm = face_size(dims_mm, side)
    c = cell_size(dims_mm, side)
    m = MARGIN_MM
    w, h = long_mm + 2 * m, short_mm + 2 * m
    px, py = m + long_mm / 2 - PATTERN_LONG_CELLS * c / 2, m + short_mm / 2 - PATTERN_SHORT_CELLS * c / 2
    f = FRAME_CELLS * c
    title, edges, read = _labels(side, dims_mm, units)
    cell_u = c * convert_length(1, "mm", units)
    long_axis = "xyz"[SIDES[side].long_axis]
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w:.3f}mm" height="{h:.3f}mm" '
        f'viewBox="0 0 {w:.3f} {h:.3f}">',
        f'<rect x="0" y="0" width="{w:.3f}" height="{h:.3f}" fill="white"/>',
        f'<rect x="{m:.3f}" y="{m:.3f}" width="{long_mm:.3f}" height="{short_mm:.3f}" fill="black" '
        'stroke="#888" stroke-width="0.2" stroke-dasharray="2,1"/>',
        f'<rect x="{px:.4f}" y="{py:.4f}" width="{PATTERN_LONG_CELLS * c:.4f}" '
        f'height="{PATTERN_SHORT_CELLS * c:.4f}" fill="white"/>',
    ]
    for k, bit in enumerate(side_bits(side)):
        if bit == 0:
            parts.append(
                f'<rect x="{px + f + k * c:.4f}" y="{py + f:.4f}" width="{c:.4f}" height="{c:.4f}" '
                'fill="black"/>'
            )
    font = 'font-family="sans-serif" font-size="3" fill="black"'
    parts += [
        f'<text x="{m:.3f}" y="{m - 6:.3f}" {font}>{title}</text>',
        f'<text x="{m:.3f}" y="{m - 2:.3f}" {font}>{edges}</text>',
        f'<text x="{m:.3f}" y="{m + short_mm + 5:.3f}" {font}>{read}; cell {cell_u:.4g} {units}. '
        f"Check: the black face is {long_mm:.1f} x {short_mm:.1f} mm.</text>",
        f'<text x="{m + long_mm + 1:.3f}" y="{m + short_mm / 2:.3f}" {font}>+{long_axis} →</text>',
        "</svg>",
    ]
    return "\n".join(parts) + "\n"


def face_image(
    side: int, dims_mm: Dims, dpi: float, *, margin_mm: float = MARGIN_MM, labels: bool = True
) -> np.ndarray:
    """The sheet for one face as a BGR image at `dpi`; the pattern's edges fall on exact pixel edges
    of the printed cells as closely as the resolution allows."""
    px_per_mm = dpi / 25.4
    long_mm, short_mm = face_size(dims_mm, side)
    c = cell_size(dims_mm, side)
    w = round((long_mm + 2 * margin_mm) * px_per_mm)
    h = round((short_mm + 2 * margin_mm) * px_per_mm)
    img = np.full((h, w, 3), 255, np.uint8)

    def rect(x0_mm: float, y0_mm: float, w_mm: float, h_mm: float, colour: int) -> None:
        x0, y0 = round(x0_mm * px_per_mm), round(y0_mm * px_per_mm)
        x1, y1 = round((x0_mm + w_mm) * px_per_mm), round((y0_mm + h_mm) * px_per_mm)
        img[y0:y1, x0:x1] = colour

    m = margin_mm
    rect(m, m, long_mm, short_mm, 0)
    px, py = m + long_mm / 2 - PATTERN_LONG_CELLS * c / 2, m + short_mm / 2 - PATTERN_SHORT_CELLS * c / 2
    rect(px, py, PATTERN_LONG_CELLS * c, PATTERN_SHORT_CELLS * c, 255)
    f = FRAME_CELLS * c
    for k, bit in enumerate(side_bits(side)):
        if bit == 0:
            rect(px + f + k * c, py + f, c, c, 0)
    if labels and margin_mm >= 8:
        title, edges, read = _labels(side, dims_mm, "mm")
        scale = max(0.3, px_per_mm * 0.12)
        thick = max(1, int(px_per_mm * 0.15))
        for text, y_mm in ((title, m - 6), (edges, m - 2), (read, m + short_mm + 5)):
            cv2.putText(
                img,
                text,
                (int(m * px_per_mm), int(y_mm * px_per_mm)),
                cv2.FONT_HERSHEY_SIMPLEX,
                scale,
                (0, 0, 0),
                thick,
                cv2.LINE_AA,
            )
    return img


def write_face_sheets(dims: Dims, units: str, out_dir: Path, dpi: float = 300.0) -> list[FaceSheet]:
    """All six faces of a box (dims in `units`) as SVG and PNG files in `out_dir`."""
    dims_mm = dims.converted(units, "mm")
    out_dir.mkdir(parents=True, exist_ok=True)
    sheets = []
    for side in SIDES:
        stem = out_dir / f"side{side}_{SIDES[side].name}"
        svg, png = stem.with_suffix(".svg"), stem.with_suffix(".png")
        svg.write_text(face_svg(side, dims_mm, units), encoding="utf-8")
        write_png(png, face_image(side, dims_mm, dpi), dpi)
        sheets.append(FaceSheet(side, svg, png, face_size(dims_mm, side), cell_size(dims_mm, side)))
    return sheets

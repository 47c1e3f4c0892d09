"""PNG files that carry their print resolution, so a pattern or a board prints at true scale."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np


def png_with_dpi(image: np.ndarray, dpi: float) -> bytes:
    """The image encoded as PNG with a pHYs chunk (pixels per metre) right after IHDR.

    OpenCV writes no pHYs, and without it printing software assumes 72 or 96 DPI and scales the print.
    """
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("the image could not be encoded as PNG")
    data = buf.tobytes()
    if data[12:16] != b"IHDR":
        raise ValueError("unexpected PNG layout from the encoder (no IHDR first)")
    ppm = round(dpi / 0.0254)
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    ihdr_end = 8 + 4 + 4 + 13 + 4  # signature, then IHDR: length, type, 13 bytes of data, CRC
    return data[:ihdr_end] + chunk + data[ihdr_end:]


def png_dpi(data: bytes) -> float | None:
    """The resolution in a PNG's pHYs chunk (dots per inch), or None when it has none in metres."""
    pos = 8
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if kind == b"pHYs":
            ppm_x, _, unit = struct.unpack(">IIB", data[pos + 8 : pos + 17])
            return ppm_x * 0.0254 if unit == 1 else None
        if kind == b"IDAT":
            return None  # pHYs must come before the image data
        pos += 12 + length
    return None


def write_png(path: str | Path, image: np.ndarray, dpi: float) -> None:
    Path(path).write_bytes(png_with_dpi(image, dpi))


def read_png_dpi(path: str | Path) -> float | None:
    return png_dpi(Path(path).read_bytes())

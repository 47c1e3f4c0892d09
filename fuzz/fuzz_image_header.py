"""Fuzz the image-header check of POST /detect (`check_image_bytes` in app/service/routes/detect.py).

Properties, for any bytes: it returns or raises ProblemError (413/415/422), nothing else; when it
lets an image through and OpenCV decodes it, the decoded size is the one the header check read, so
the pixel limit it enforces is the real one (a header it misreads would let a decompression bomb
past it).
"""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np
from _common import instrumented, main

with instrumented(__name__ == "__main__"):
    from app.service.problems import ProblemError
    from app.service.routes import detect

DECODE = os.environ.get("FUZZ_DECODE", "1") != "0"


def test_one_input(data: bytes) -> None:
    try:
        detect.check_image_bytes(data)
    except ProblemError as exc:
        assert exc.status in (413, 415, 422), exc.status
        return
    if not DECODE:
        return
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        return
    h, w = image.shape[:2]
    claimed = _claimed(data)
    # sorted: OpenCV turns a JPEG as its EXIF orientation says
    assert claimed is not None and sorted(claimed) == sorted((w, h)), (claimed, (w, h))


def _claimed(data: bytes) -> tuple[int, int] | None:
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return detect._png_size(data)
    if data.startswith(b"\xff\xd8"):
        return detect._jpeg_size(data)
    return detect._bmp_size(data)


if __name__ == "__main__":
    main(test_one_input)
    sys.exit(0)

"""The image-header check of POST /detect (`check_image_bytes`) reads the size OpenCV will decode.

Regression of what fuzzing the check led to (fuzz/fuzz_image_header.py's property: the size the
check reads is the size OpenCV decodes): a 0xFF fill byte before a JPEG marker, which libjpeg skips,
made the marker walk take the next two bytes for a length and jump into a comment segment holding
a fake 10x10 SOF, so a 6000x7000 image passed the 40-Mpx limit.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.service.problems import ProblemError
from app.service.routes import detect

FAKE_SOF = b"\xff\xc0\x00\x11\x08\x00\x0a\x00\x0a\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"


def _with_fake_sof_behind_a_fill_byte(real: bytes) -> bytes:
    com_length = 0xFFF0
    # SOI, one fill byte, then a COM segment; read as marker 0xFF, "FF FE" + length's first byte
    # would be a length of 0xFEFF and the walk would land inside the comment's payload.
    land = 2 + 2 + struct.unpack(">H", bytes([0xFE, com_length >> 8]))[0]
    payload = bytearray(com_length - 2)
    payload[land - 7 : land - 7 + len(FAKE_SOF)] = FAKE_SOF
    return b"\xff\xd8\xff\xff\xfe" + struct.pack(">H", com_length) + bytes(payload) + real[2:]


def _jpeg(w: int, h: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 128, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 10])
    assert ok
    return buf.tobytes()


def test_fill_byte_does_not_hide_the_real_sof():
    data = _with_fake_sof_behind_a_fill_byte(_jpeg(64, 48))
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (48, 64)
    assert detect._jpeg_size(data) == (64, 48)


def test_bomb_behind_a_fill_byte_is_refused():
    data = _with_fake_sof_behind_a_fill_byte(_jpeg(6000, 7000))  # 42 Mpx in about 720 kB
    with pytest.raises(ProblemError) as caught:
        detect.check_image_bytes(data)
    assert caught.value.status == 413


def test_fill_bytes_before_every_marker_are_read_through():
    real = _jpeg(40, 30)
    sos = real.find(b"\xff\xda")
    padded = real[:2] + real[2:sos].replace(b"\xff", b"\xff\xff\xff") + real[sos:]
    assert cv2.imdecode(np.frombuffer(padded, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (30, 40)
    assert detect._jpeg_size(padded) == (40, 30)


def test_a_side_longer_than_opencv_decodes_is_refused_not_a_500():
    # Found by fuzz/fuzz_image_header.py: 2,000,000 x 1 is under the pixel limit, but cv2.imdecode
    # raises cv2.error above 2**20 pixels a side, which nothing in POST /detect caught (a 500).
    data = (Path(__file__).resolve().parent.parent / "fuzz" / "regressions" / "image"
            / "bmp-wider-than-opencv-decodes.bmp").read_bytes()
    with pytest.raises(ProblemError) as caught:
        detect.check_image_bytes(data)
    assert caught.value.status == 413
    assert detect._decode(data) is None


def test_a_png_chunk_longer_than_the_upload_is_refused():
    # Found by fuzz/fuzz_image_header.py: a 95-byte 8x6 PNG whose IEND chunk declares 4 GB made
    # cv2.imdecode allocate 4 GB before failing.
    data = (Path(__file__).resolve().parent.parent / "fuzz" / "regressions" / "image"
            / "png-chunk-length-4gb.png").read_bytes()
    with pytest.raises(ProblemError) as caught:
        detect.check_image_bytes(data)
    assert caught.value.status == 422
    real = cv2.imencode(".png", np.zeros((6, 8, 3), np.uint8))[1].tobytes()
    detect.check_image_bytes(real)  # a real PNG still passes
    detect.check_image_bytes(real + b"trailing bytes after IEND")

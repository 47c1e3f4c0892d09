"""`POST /detect`: pose an uploaded image with given dimensions (integration and testing; no reader).

Uploads are bounded three ways before OpenCV sees them: the request body (`http.max_upload_bytes`,
enforced by the service middleware even without Content-Length), the format (PNG, JPEG or BMP by
their magic bytes; TIFF and friends are refused), and the pixel count read from the PNG/JPEG/BMP
header (`http.max_upload_pixels`), so a small compressed file cannot expand into gigabytes (a
decompression bomb). The header check is bounded (at most `MAX_JPEG_SEGMENTS` JPEG segments are
walked, microseconds on the event loop) and runs only after the request is admitted to the upload
pool (`app.service.uploads`), where decoding and posing run, each within the request's deadline.
"""

from __future__ import annotations

import json
import re
import struct
import time
from datetime import UTC, datetime
from typing import Annotated, Literal

import cv2
import numpy as np
from fastapi import APIRouter, File, Form, Request, Response, UploadFile

from app.epc import epc_to_urn
from app.pose.assign import box_poses
from app.pose.box_spec import parse_box
from app.pose.calibration import CalibrationError, calibration_from_dict
from app.pose.dims import Dims
from app.service.problems import ProblemError, problem_responses
from app.service.routes.common import parse_epc, service_of
from app.service.schemas import EXAMPLE_POSE, DetectResult
from app.service.uploads import ClientGone

router = APIRouter(tags=["detect"])

_EXAMPLE_CANDIDATE = {
    "P": [120.0, 80.0, 50.0],
    "R": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
    "side": 5,
    "phi_deg": 90.0,
    "quaternion": [0.7071, 0.0, 0.0, 0.7071],
    "image_px": [301.5, 222.0],
    "support": "surface",
}
EXAMPLE_AMBIGUOUS_BOX = {
    **{k: None for k in EXAMPLE_POSE},
    "epc": None,
    "status": "ambiguous",
    "detail": "2 boxes of 200 x 150 x 100 given; 2 patterns fit 200 x 150 x 100: dimensions alone cannot "
    "tell which is which",
    "units": "mm",
    "dims": {"length": 200.0, "width": 150.0, "height": 100.0},
    "present": False,
    "method": "pinhole",
    "candidates": [
        _EXAMPLE_CANDIDATE,
        {**_EXAMPLE_CANDIDATE, "P": [300.0, 90.0, 50.0], "image_px": [480.2, 230.0]},
    ],
}
EXAMPLE_NOT_IN_VIEW = {
    **EXAMPLE_AMBIGUOUS_BOX,
    "status": "not_in_view",
    "detail": "2 pattern(s) read, none of a 300 x 200 x 100 box's size (occluded, outside the view, "
    "or its up face has no pattern)",
    "dims": {"length": 300.0, "width": 200.0, "height": 100.0},
    "candidates": None,
}

MAX_PIXELS = 24_000_000  # the default of RFID_POSE_HTTP__MAX_UPLOAD_PIXELS
MAX_SIDE = 1 << 20  # OpenCV's CV_IO_MAX_IMAGE_WIDTH / _HEIGHT: imdecode raises above it
# Real JPEGs have a handful of segments before the frame header (APPn, DQT, DHT); a crafted one of
# millions of tiny segments took seconds to walk on the event loop.
MAX_JPEG_SEGMENTS = 256
MAX_CALIBRATION_BYTES = 64_000
# OpenCV reads every PNG chunk and allocates its declared length first: one lying length made a
# 95-byte upload cost 4 GB (found by fuzz/fuzz_image_header.py). Real PNGs have at most a few
# thousand chunks (IDATs of 8-64 kB); the walk over them is bounded by this.
MAX_PNG_CHUNKS = 65_536
_NOT_FF = re.compile(rb"[^\xff]")


def _png_chunks_fit(data: bytes) -> bool:
    """Whether every chunk's declared length fits in the bytes that follow it, up to IEND."""
    i, n = 8, len(data)
    for _ in range(MAX_PNG_CHUNKS):
        if i == n:
            return True  # truncated at a chunk boundary: OpenCV will say it cannot decode it
        if i + 8 > n:
            return False
        (length,) = struct.unpack_from(">I", data, i)
        if length > n - i - 12:
            return False
        if data[i + 4 : i + 8] == b"IEND":
            return True
        i += 12 + length
    return False


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """Width and height from the first SOF marker; None when the stream ends before one.

    0xFF fill bytes before a marker are skipped as libjpeg skips them (ITU T.81 B.1.1.2): read as a
    marker, the next two bytes would be taken for a length and the walk would jump over the real
    SOF to a fake one (a decompression bomb's way past MAX_PIXELS; found while fuzzing the header check)."""
    i = 2
    n = len(data)
    for _ in range(MAX_JPEG_SEGMENTS):
        if i + 4 > n:
            return None
        if data[i] != 0xFF:
            return None
        fill = _NOT_FF.search(data, i + 1)  # C speed: a run of fill bytes costs no Python loop
        i = (fill.start() if fill else n) - 1
        if i + 4 > n:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(w), int(h)
        i += 2 + length
    return None


def _bmp_size(data: bytes) -> tuple[int, int] | None:
    if len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(int(w)), abs(int(h))
    return None


def check_image_bytes(data: bytes, max_pixels: int = MAX_PIXELS) -> None:
    """Refuse formats we do not take and images too large to decode; ProblemError (415/413/422)."""
    if not data:
        raise ProblemError(422, "Empty image", "the image part is empty", kind="bad-image")
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        size = _png_size(data) if _png_chunks_fit(data) else None
    elif data.startswith(b"\xff\xd8"):
        size = _jpeg_size(data)
    elif data.startswith(b"BM"):
        size = _bmp_size(data)
    else:
        raise ProblemError(
            415, "Unsupported image", "send a PNG, JPEG or BMP image", kind="unsupported-image"
        )
    if size is None:
        raise ProblemError(422, "Bad image", "the image header is truncated or corrupt", kind="bad-image")
    if max(size) > MAX_SIDE:
        raise ProblemError(
            413,
            "Image too large",
            f"{size[0]}x{size[1]} pixels; OpenCV decodes at most {MAX_SIDE} pixels a side",
            kind="too-large",
        )
    if size[0] * size[1] > max_pixels or size[0] <= 0 or size[1] <= 0:
        raise ProblemError(
            413,
            "Image too large",
            f"{size[0]}x{size[1]} pixels; the limit is {max_pixels} pixels "
            "(RFID_POSE_HTTP__MAX_UPLOAD_PIXELS)",
            kind="too-large",
        )


def _parse_boxes(
    box: list[str] | None,
    edges: tuple[float | None, float | None, float | None],
    epc: str | None,
    unit: str | None,
    calib_units: str,
) -> list[tuple[str | None, Dims]] | None:
    """The `box` fields as (EPC, dims in the calibration's units), or None when the one-box fields are
    used; ProblemError 422 when neither or both are given, or a box is malformed."""
    given = [e is not None for e in edges]
    if not box:
        if not all(given):
            raise ProblemError(
                422,
                "Invalid request",
                "give length, width and height, or one `box` field per box",
                kind="invalid-request",
            )
        return None
    if any(given) or epc is not None:
        raise ProblemError(
            422, "Bad dimensions", "`box` is exclusive with length/width/height/epc", kind="bad-dimensions"
        )
    out = []
    for text in box:
        try:
            e, d = parse_box(text)
            if unit is not None and unit != calib_units:
                d = d.converted(unit, calib_units)
        except ValueError as exc:
            raise ProblemError(422, "Bad box", str(exc), kind="bad-dimensions") from None
        out.append((e, d))
    return out


def _decode(data: bytes) -> np.ndarray | None:
    """The image, or None when OpenCV cannot decode it (it raises for some bad headers)."""
    try:
        image: np.ndarray | None = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    return image


@router.post(
    "/detect",
    response_model=DetectResult,
    summary="Pose an uploaded image",
    description=(
        "Finds every pattern in the uploaded image that is the up face of a box of the given dimensions and "
        "returns their poses, using the service's calibration unless a calibration file (SPEC §6) is "
        "uploaded too. Nothing is stored. No pattern found is **200** with `poses: []` and `error` "
        "saying why. Several boxes: instead of length/width/height/epc send one `box` field "
        "`[EPC=]L,W,H` per box; `poses` then has one entry per box in order, `ok`, `ambiguous` (P and R "
        "null, `candidates`: every pattern that may be this box's) or `not_in_view`/`no_pattern` "
        "(with `detail`), assigned by dimensions (SPEC §12)."
    ),
    responses={
        200: {
            "content": {
                "application/json": {
                    "examples": {
                        "one box": {
                            "value": {
                                "poses": [EXAMPLE_POSE],
                                "error": None,
                                "elapsed_ms": 12.5,
                                "image_size": [640, 480],
                            }
                        },
                        "several boxes (box=...=200,150,100, box=200,150,100, box=300,200,100)": {
                            "value": {
                                "poses": [EXAMPLE_AMBIGUOUS_BOX, EXAMPLE_AMBIGUOUS_BOX, EXAMPLE_NOT_IN_VIEW],
                                "error": "no box posed: see each entry's status and detail",
                                "elapsed_ms": 20.1,
                                "image_size": [640, 480],
                            }
                        },
                    }
                }
            }
        },
        **problem_responses(400, 413, 415, 422, 503, 504),
    },
)
async def detect(
    request: Request,
    image: Annotated[UploadFile, File(description="PNG, JPEG or BMP")],
    length: Annotated[float | None, Form(gt=0, description="one edge of the box")] = None,
    width: Annotated[
        float | None, Form(gt=0, description="another edge (any order: they are sorted)")
    ] = None,
    height: Annotated[float | None, Form(gt=0, description="the third edge")] = None,
    box: Annotated[
        list[str] | None,
        Form(
            description="several boxes instead of length/width/height: one `[EPC=]L,W,H` per box in the "
            "field, repeated; `poses` then has one entry per box, in order (SPEC §12)",
            examples=[["354A57182C246FFFFFFFFFFF=200,150,100", "200,150,100"]],
        ),
    ] = None,
    unit: Annotated[
        Literal["mm", "cm", "m", "in"] | None,
        Form(description="unit of the edges; default: the calibration's"),
    ] = None,
    epc: Annotated[str | None, Form(description="EPC to put in the poses")] = None,
    method: Annotated[
        Literal["pinhole", "thesis"] | None, Form(description="pose method; default: the service's")
    ] = None,
    calibration: Annotated[
        UploadFile | None, File(description="calibration JSON (SPEC §6) to use instead")
    ] = None,
) -> DetectResult | Response:
    svc = service_of(request)
    orch = svc.require_orchestrator()
    key = parse_epc(epc) if epc else None
    calib = orch.calibration
    if calibration is not None:
        raw = await calibration.read(MAX_CALIBRATION_BYTES + 1)
        if len(raw) > MAX_CALIBRATION_BYTES:
            raise ProblemError(
                413, "Calibration too large", f"the limit is {MAX_CALIBRATION_BYTES} bytes", kind="too-large"
            )
        try:
            calib = calibration_from_dict(json.loads(raw))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ProblemError(422, "Bad calibration", f"not JSON: {exc}", kind="bad-calibration") from None
        except CalibrationError as exc:
            raise ProblemError(422, "Bad calibration", str(exc), kind="bad-calibration") from None
    boxes = _parse_boxes(box, (length, width, height), epc, unit, calib.units)
    try:
        dims = Dims.sorted(length, width, height) if boxes is None else boxes[0][1]  # type: ignore[arg-type]
        if boxes is None and unit is not None and unit != calib.units:
            dims = dims.converted(unit, calib.units)
    except ValueError as exc:
        raise ProblemError(422, "Bad dimensions", str(exc), kind="bad-dimensions") from None
    uploads = svc.uploads
    if uploads is None:
        raise ProblemError(503, "Service starting", "the service is not running yet", kind="not-ready")
    # Admission (503 busy) comes first; only then is the image read and its header looked at.
    try:
        async with uploads.job(request.is_disconnected) as job:
            data = await image.read()
            check_image_bytes(data, svc.settings.http.max_upload_pixels)
            decoded = await job.run(_decode, data)
            if decoded is None:
                raise ProblemError(422, "Bad image", "OpenCV could not decode the image", kind="bad-image")
            started = time.perf_counter()
            try:
                if boxes is not None:
                    analysis = await orch.analyse_upload(
                        decoded, [d for _, d in boxes], calibration=calib, method=method, run=job.run
                    )
                    poses = box_poses(
                        analysis.detections,
                        boxes,
                        units=calib.units,
                        captured_at=datetime.now(UTC),
                        frame=None,
                        present=False,
                        method=method or orch.method,
                        urn_of=epc_to_urn,
                    )
                else:
                    poses = await orch.detect(
                        decoded, dims, epc=key, calibration=calib, method=method, run=job.run
                    )
            except ValueError as exc:  # CalibrationError: the image does not fit the calibration
                raise ProblemError(
                    422, "Image does not fit the calibration", str(exc), kind="calibration-mismatch"
                ) from None
            elapsed_ms = (time.perf_counter() - started) * 1000
    except ClientGone:
        return Response(status_code=499)  # nginx's "client closed request": nobody reads it
    error = (
        None
        if poses and (boxes is None or any(p.status == "ok" for p in poses))
        else "no box posed: see each entry's status and detail"
        if boxes is not None
        else f"no pattern of a {dims.length:g} x {dims.width:g} x {dims.height:g} {calib.units} box found"
    )
    return DetectResult(
        poses=poses,
        error=error,
        elapsed_ms=round(elapsed_ms, 3),
        image_size=[int(decoded.shape[1]), int(decoded.shape[0])],
    )

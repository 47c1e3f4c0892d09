"""`GET /frame.jpg`: the latest camera frame, with what the pose core found drawn over it (the dashboard).

Which frame: the newest one the orchestrator posed (`Orchestrator.last_frame`: the frame, its
analysis and the EPC it was taken for), so the overlay shows exactly what that pose was computed from.
When nothing has been posed for `STALE_S` (empty shelf, re-posing off, several EPCs present) the
route takes a frame itself, at most once per `OWN_INTERVAL_S` however many dashboards poll, so the
picture stays live; such a frame has no analysis, and the present boxes' stored poses are drawn on it
in another colour ("last pose") instead.

The overlay is computed from each pose (P, side, φ, dimensions) through the calibration, not from
pixels the detector kept: the pattern's outline (5.5c x 1.5c, SPEC §3), the face it sits on, its axis
(the line θ, ambiguous by 180°) and its read direction (φ = θ + δ, bit 0 towards bit 4). If the
calibration is right, the drawing lies on the pattern; where it does not, the calibration or the
pose is wrong, which is the point of showing it. Rejected candidate blobs get a small cross.

Drawing and JPEG encoding run in a worker thread. The response carries the frame's index, time, age
and origin in `X-Frame-*` headers and a strong ETag, so a poller sends `If-None-Match` and gets a
304 while the frame has not changed.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import cv2
import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from app.pose.dims import Dims
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS, cell_size, face_size, up_height
from app.service.problems import ProblemError, problem_responses
from app.service.routes.common import service_of
from drivers.cameras.base import CameraError, Frame

router = APIRouter(tags=["dashboard"])

STALE_S = 2.0  # a posed frame older than this is replaced by one the route takes itself
OWN_INTERVAL_S = 1.0  # at most one own capture per this interval, shared by all clients

# BGR colours of the overlay.
PATTERN_BGR = (60, 220, 60)
FACE_BGR = (200, 200, 200)
AXIS_BGR = (0, 215, 255)
READ_BGR = (40, 60, 255)
LAST_BGR = (230, 200, 40)
REJECT_BGR = (0, 140, 255)


@dataclass(frozen=True, slots=True)
class Mark:
    """One box to draw: enough of a pose to place its up face and pattern."""

    P: tuple[float, float, float]
    side: int
    phi_deg: float
    dims: Dims
    image_px: tuple[float, float] | None
    label: str
    last: bool = False  # a stored pose over a newer frame, not a detection in this one


@dataclass(frozen=True, slots=True)
class Picked:
    frame: Frame
    analysis: Any | None
    epc: str | None
    origin: str  # "pose" (the frame the orchestrator posed) or "dashboard" (taken by this route)
    error: str | None = None  # why a newer frame could not be had, when serving an older one


class FrameSource:
    """Per app: the single-flight own capture and the last encoded JPEG."""

    def __init__(self) -> None:
        self.lock = asyncio.Lock()
        self.own: Frame | None = None
        self.own_tried_at = -math.inf
        self.own_error: str | None = None
        self.encoded: tuple[tuple[int, float, bool, int, tuple[Any, ...]], bytes] | None = None

    async def pick(self, orch: Any, capture_timeout_s: float) -> Picked:
        posed = orch.last_frame
        now = time.monotonic()
        if posed is not None and now - posed[0].monotonic <= STALE_S:
            return Picked(posed[0], posed[1], posed[2], "pose")
        async with self.lock:
            now = time.monotonic()
            if now - self.own_tried_at >= OWN_INTERVAL_S:
                self.own_tried_at = now
                try:
                    self.own = await orch.camera.capture(timeout_s=capture_timeout_s)
                    self.own_error = None
                except CameraError as exc:
                    self.own_error = str(exc) or "camera error"
        posed = orch.last_frame  # a pose may have landed while we captured
        candidates = [(posed[0], posed[1], posed[2], "pose")] if posed is not None else []
        if self.own is not None:
            candidates.append((self.own, None, None, "dashboard"))
        if not candidates:
            raise ProblemError(
                503,
                "No frame yet",
                f"the camera has delivered no frame: {self.own_error}" if self.own_error else "no frame yet",
                kind="no-frame",
            )
        frame, analysis, epc, origin = max(candidates, key=lambda c: c[0].monotonic)
        return Picked(frame, analysis, epc, origin, self.own_error)


def _source(request: Request) -> FrameSource:
    state = request.app.state
    src = getattr(state, "dashboard_frames", None)
    if src is None:
        src = state.dashboard_frames = FrameSource()
    return src


def short_epc(epc: str | None) -> str:
    """`3034..003039`: enough to tell boxes apart on a picture (the full EPC is in the table)."""
    if not epc:
        return "?"
    return f"{epc[:4]}..{epc[-6:]}" if len(epc) > 12 else epc  # ASCII: cv2's fonts have no ellipsis


def _project(calibration: Any, xy: np.ndarray, z: float) -> np.ndarray:
    """Environment points (X, Y) on the plane Z = z -> raw image pixels."""
    return calibration.distort_px(calibration.plane_to_ideal(np.asarray(xy, float), z))


def _px(p: np.ndarray, scale: int = 16) -> tuple[int, int]:
    return round(float(p[0]) * scale), round(float(p[1]) * scale)  # cv2 draws sub-pixel with shift=4


def _poly(img: np.ndarray, pts: np.ndarray, colour: tuple[int, int, int], thick: int) -> None:
    if np.all(np.isfinite(pts)):
        cv2.polylines(img, [np.round(pts * 16).astype(np.int32)], True, colour, thick, cv2.LINE_AA, shift=4)


def _text(
    img: np.ndarray, text: str, org: tuple[int, int], colour: tuple[int, int, int], scale: float
) -> None:
    # A dark outline first: readable on the black shelf and on the white pattern alike.
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def draw_mark(img: np.ndarray, calibration: Any, mark: Mark, unit: float) -> None:
    """The up face, the pattern, its axis and its read direction of one box, through the calibration."""
    h = up_height(mark.dims, mark.side)
    c = cell_size(mark.dims, mark.side)
    long, short = face_size(mark.dims, mark.side)
    phi = math.radians(mark.phi_deg)
    u = np.array([math.cos(phi), math.sin(phi)])  # read direction on the surface
    v = np.array([-u[1], u[0]])
    centre = np.array(mark.P[:2], float)

    def rect(a: float, b: float) -> np.ndarray:
        return np.array([centre + sa * a * u + sb * b * v for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])

    thick = max(1, round(unit))
    try:
        face = _project(calibration, rect(long / 2, short / 2), h)
        pattern = _project(calibration, rect(PATTERN_LONG_CELLS * c / 2, PATTERN_SHORT_CELLS * c / 2), h)
        axis = _project(calibration, np.array([centre - u * long / 2, centre + u * long / 2]), h)
        read = _project(calibration, np.array([centre, centre + u * (PATTERN_LONG_CELLS * c / 2 + c)]), h)
    except ValueError:  # CalibrationError: the plane is not below the camera; nothing sensible to draw
        return
    if mark.last:
        _poly(img, pattern, LAST_BGR, thick)
        _poly(img, face, LAST_BGR, 1)
    else:
        _poly(img, face, FACE_BGR, 1)
        _poly(img, pattern, PATTERN_BGR, thick + 1)
        if np.all(np.isfinite(axis)):
            cv2.line(img, _px(axis[0]), _px(axis[1]), AXIS_BGR, thick, cv2.LINE_AA, shift=4)
        if np.all(np.isfinite(read)):
            tip = float(np.hypot(*(read[1] - read[0])))
            cv2.arrowedLine(
                img, _px(read[0]), _px(read[1]), READ_BGR, thick + 1, cv2.LINE_AA, shift=4,
                tipLength=min(0.4, 12 * unit / max(tip, 1.0)),
            )
        if mark.image_px is not None:
            dot = _px(np.array(mark.image_px))
            cv2.circle(img, dot, int(3 * unit * 16), PATTERN_BGR, -1, cv2.LINE_AA, shift=4)
    if np.all(np.isfinite(face)):
        # Under the face, clear of the arrow: the face's lowest corner in the image.
        low = face[int(np.argmax(face[:, 1]))]
        x = max(0, int(min(face[:, 0].min(), img.shape[1] - 200 * unit)))
        y = min(int(low[1] + 16 * unit), img.shape[0] - int(6 * unit))
        org = (x, y)
        _text(img, mark.label, org, LAST_BGR if mark.last else (255, 255, 255), 0.42 * unit)


def render_frame(
    image: np.ndarray,
    calibration: Any,
    marks: Sequence[Mark],
    rejections: Sequence[tuple[float, float]],
    caption: str,
    quality: int,
) -> bytes:
    """The annotated JPEG (or the plain one when `marks`, `rejections` and `caption` are empty)."""
    img = np.ascontiguousarray(image).copy()  # frames may share read-only pixels (synthetic camera)
    unit = max(1.0, img.shape[1] / 640)
    for x, y in rejections:
        r = 4 * unit
        cv2.line(img, (int(x - r), int(y - r)), (int(x + r), int(y + r)), REJECT_BGR, 1, cv2.LINE_AA)
        cv2.line(img, (int(x - r), int(y + r)), (int(x + r), int(y - r)), REJECT_BGR, 1, cv2.LINE_AA)
    for mark in marks:
        draw_mark(img, calibration, mark, unit)
    if caption:
        bar = int(20 * unit)
        img[:bar] = (img[:bar] * 0.35).astype(img.dtype)
        _text(img, caption, (int(6 * unit), int(14 * unit)), (255, 255, 255), 0.45 * unit)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _marks_of(picked: Picked, store: Any) -> tuple[list[Mark], list[tuple[float, float]]]:
    marks: list[Mark] = []
    rejections: list[tuple[float, float]] = []
    if picked.analysis is not None:
        dets = picked.analysis.detections
        # The shelf policy names each pattern it assigned: the stored pose from this frame at its pixel.
        owners = {
            (round(e.pose.image_px[0], 3), round(e.pose.image_px[1], 3)): e.pose.epc
            for e in store.all()
            if e.pose.status == "ok" and e.pose.frame == picked.frame.index and e.pose.image_px
        }
        for det in dets:
            epc = picked.epc if len(dets) == 1 else None  # several matches: none of them is known to be it
            epc = epc or owners.get((round(float(det.image_px[0]), 3), round(float(det.image_px[1]), 3)))
            marks.append(
                Mark(
                    (float(det.P[0]), float(det.P[1]), float(det.P[2])),
                    det.side,
                    float(det.phi_deg),
                    det.dims,
                    (float(det.image_px[0]), float(det.image_px[1])),
                    f"{short_epc(epc)} side {det.side} {det.phi_deg % 360:.1f} deg",
                )
            )
        rejections = [(float(r.centre[0]), float(r.centre[1])) for r in picked.analysis.rejections]
        return marks, rejections
    for entry in store.all():
        pose = entry.pose
        if not pose.present or pose.P is None or pose.side is None or pose.dims is None:
            continue
        phi = pose.phi_deg if pose.phi_deg is not None else (pose.theta_deg or 0.0) + (pose.delta_deg or 0.0)
        d = pose.dims
        marks.append(
            Mark(
                (pose.P[0], pose.P[1], pose.P[2]), pose.side, float(phi), Dims(d.length, d.width, d.height),
                None, f"{short_epc(pose.epc)} last pose (frame {pose.frame})", last=True,
            )
        )
    return marks, rejections


def _caption(picked: Picked, n_marks: int, age_s: float) -> str:
    f = picked.frame
    when = f.captured_at.strftime("%H:%M:%S")
    if picked.origin == "pose" and picked.epc is None:  # a shelf round: posed for every EPC present
        found = f"{n_marks} pattern(s)" if n_marks else "no pattern"
    elif picked.origin == "pose":
        who = short_epc(picked.epc)
        found = f"{n_marks} pattern(s) for {who}" if n_marks else f"no pattern for {who}"
    else:
        found = "live view, not posed"
    text = f"frame {f.index}  {when}Z  {found}"
    if picked.error:
        text += "  camera: " + picked.error
    elif age_s > 5:
        text += f"  ({age_s:.0f} s old)"
    return text


def _header_safe(text: str) -> str:
    return text.encode("latin-1", "replace").decode("latin-1").replace("\r", " ").replace("\n", " ")[:300]


@router.get(
    "/frame.jpg",
    summary="Latest camera frame, annotated",
    description=(
        "The newest frame the service posed (or, when none was posed lately, one taken for this request, at "
        "most once a second), as JPEG. With `annotate` (default) each detected pattern is outlined with its "
        "face, its axis (θ) and its read direction (φ) drawn through the calibration; rejected candidate "
        "blobs are crossed. `X-Frame-Index`, `X-Frame-Captured-At`, `X-Frame-Age-S`, `X-Frame-Origin` "
        "(`pose` | `dashboard`) and `X-Frame-Detections` describe it; the ETag changes with the frame."
    ),
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "the frame"},
        304: {"description": "unchanged since the ETag in If-None-Match"},
        **problem_responses(503),
    },
)
async def frame_jpg(
    request: Request,
    annotate: Annotated[bool, Query(description="draw patterns, axes and read directions")] = True,
    quality: Annotated[int, Query(ge=30, le=95, description="JPEG quality")] = 80,
) -> Response:
    svc = service_of(request)
    orch = svc.require_orchestrator()
    src = _source(request)
    picked = await src.pick(orch, svc.settings.camera.capture_timeout_s)
    frame = picked.frame
    age = max(0.0, time.monotonic() - frame.monotonic)
    marks, rejections = _marks_of(picked, svc.store) if annotate else ([], [])
    etag = f'"f{frame.index}-{int(frame.monotonic * 1000)}-{int(annotate)}-{quality}"'
    headers = {
        "ETag": etag,
        "Cache-Control": "no-cache",
        "X-Frame-Index": str(frame.index),
        "X-Frame-Captured-At": frame.captured_at.isoformat().replace("+00:00", "Z"),
        "X-Frame-Age-S": f"{age:.3f}",
        "X-Frame-Origin": picked.origin,
        "X-Frame-Detections": str(sum(not m.last for m in marks)),
    }
    if picked.epc:
        headers["X-Frame-Epc"] = picked.epc
    if picked.error:
        headers["X-Frame-Error"] = _header_safe(picked.error)
    if etag in request.headers.get("if-none-match", ""):
        return Response(status_code=304, headers=headers)
    key = (frame.index, frame.monotonic, annotate, quality, tuple(marks))
    cached = src.encoded
    if cached is not None and cached[0] == key:
        body = cached[1]
    else:
        caption = _caption(picked, len(marks), age) if annotate else ""
        body = await asyncio.to_thread(
            render_frame, frame.image, orch.calibration, marks, rejections, caption, quality
        )
        src.encoded = (key, body)
    return Response(body, media_type="image/jpeg", headers=headers)

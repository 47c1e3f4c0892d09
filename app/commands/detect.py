"""`rfid-pose detect`: find patterns in image files and print one JSON line per image (SPEC §11, §12).

Two ways to say what is in the field: `--dims L W H [--epc EPC]` (one box; every pattern of its size
is listed), or `--box [EPC=]L,W,H` repeated, one per box (SPEC §12): each line's `poses` then has one
entry per `--box`, in the order given, `ok`, `ambiguous` (with `candidates`) or `not_in_view` /
`no_pattern` (with `detail`), assigned by dimensions (`app.pose.assign`).

Exit status 0 even when an image has no pose (its line says why); 2 for bad arguments, a bad
calibration, or an image that cannot be read (its line is still printed, with the reason).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from app.cli import CliError
from app.commands import add_dims_argument
from app.epc import InvalidEpc, epc_to_urn, normalize_epc
from app.pose.assign import box_poses
from app.pose.box_spec import Box, parse_box
from app.pose.calibration import Calibration, CalibrationError, load_calibration
from app.pose.dims import Dims
from app.pose.estimate import METHODS, analyse_frame, detection_to_pose
from app.pose.heap import keep_frame_buffers


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="image files (PNG, JPEG, ...)")
    parser.add_argument("--calibration", required=True, type=Path, help="SPEC §6 calibration JSON")
    add_dims_argument(parser, "the box's edge lengths in the calibration's units (any order)", required=False)
    parser.add_argument("--epc", help="the box's EPC (24 hex digits or a GS1 URN); with --dims")
    parser.add_argument(
        "--box",
        action="append",
        metavar="[EPC=]L,W,H",
        help="a box in the field, its edges in the calibration's units (any order), optionally its EPC; "
        "repeat once per box; exclusive with --dims/--epc (SPEC §12)",
    )
    parser.add_argument("--method", choices=METHODS, default="pinhole", help="pose method (default pinhole)")


def _read_image(path: str) -> np.ndarray | None:
    data = np.fromfile(path, dtype=np.uint8) if Path(path).is_file() else None
    if data is None or data.size == 0:
        return None
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


def _captured_at(path: str) -> datetime:
    return datetime.fromtimestamp(Path(path).stat().st_mtime, tz=UTC)


def detect_one(
    path: str,
    index: int,
    calibration: Calibration,
    dims: Dims,
    epc: str | None,
    method: str,
    boxes: list[Box] | None = None,
) -> tuple[dict[str, Any], bool]:
    """(the JSON line for one image, whether it was a hard failure)."""
    line: dict[str, Any] = {"image": path, "poses": [], "error": None, "elapsed_ms": 0.0}
    try:
        image = _read_image(path)
    except OSError as exc:
        image = None
        line["error"] = f"cannot read image: {exc.strerror or exc}"
    if image is None:
        line["error"] = (
            line["error"] or "cannot read image (missing, empty or not an image format OpenCV reads)"
        )
        return line, True
    t0 = time.perf_counter()
    try:
        analysis = analyse_frame(image, calibration, [d for _, d in boxes] if boxes else dims, method=method)
    except CalibrationError as exc:
        line["elapsed_ms"] = (time.perf_counter() - t0) * 1000
        line["error"] = str(exc)
        return line, True
    line["elapsed_ms"] = round((time.perf_counter() - t0) * 1000, 3)
    dets = analysis.detections
    if boxes:
        poses = box_poses(
            dets,
            boxes,
            units=calibration.units,
            captured_at=_captured_at(path),
            frame=index,
            method=method,
            urn_of=epc_to_urn,
        )
        line["poses"] = [json.loads(p.model_dump_json()) for p in poses]
        return line, False
    pose_epc = epc if len(dets) == 1 else None
    captured = _captured_at(path)
    urn = epc_to_urn(pose_epc) if pose_epc else None
    line["poses"] = [
        json.loads(
            detection_to_pose(
                d, epc=pose_epc, units=calibration.units, captured_at=captured, frame=index, urn=urn
            ).model_dump_json()
        )
        for d in dets
    ]
    if not dets:
        why = "; ".join(sorted({r.reason for r in analysis.rejections}))
        line["error"] = "no pattern found" + (
            f" ({why})"
            if why
            else f" (no white blob shaped like a pattern; threshold {analysis.threshold:g})"
        )
    elif epc and len(dets) > 1:
        line["error"] = f"{len(dets)} patterns fit these dimensions: EPC not assigned (ambiguous)"
    return line, False


def run(args: argparse.Namespace) -> int:
    boxes: list[Box] | None = None
    if args.box:
        if args.dims is not None or args.epc is not None:
            raise CliError("--box is exclusive with --dims/--epc (give every box as --box [EPC=]L,W,H)")
        try:
            boxes = [parse_box(b) for b in args.box]
        except ValueError as exc:
            raise CliError(f"--box {exc}") from None
        dims = boxes[0][1]
    elif args.dims is None:
        raise CliError("give the box as --dims L W H [--epc EPC], or each box as --box [EPC=]L,W,H")
    else:
        try:
            dims = Dims.sorted(*args.dims)
        except ValueError as exc:
            raise CliError(f"--dims: {exc}") from None
    epc = None
    if args.epc is not None:
        try:
            epc = normalize_epc(args.epc)
        except InvalidEpc as exc:
            raise CliError(f"--epc: {exc}") from None
    try:
        calibration = load_calibration(args.calibration)
    except CalibrationError as exc:
        raise CliError(str(exc)) from None
    failures = []
    keep_frame_buffers()  # several frames: the heap keeps their buffers (app.pose.heap)
    for i, path in enumerate(args.images):
        line, failed = detect_one(path, i, calibration, dims, epc, args.method, boxes)
        print(json.dumps(line), flush=True)
        if failed:
            failures.append(f"{path}: {line['error']}")
    if failures:
        extra = f" (and {len(failures) - 1} more)" if len(failures) > 1 else ""
        print(f"rfid-pose detect: error: {failures[0]}{extra}", file=sys.stderr)
        return 2
    return 0

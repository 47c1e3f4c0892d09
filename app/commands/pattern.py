"""`rfid-pose pattern`: printable patterns for all six faces of a box, at true scale."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from app.cli import CliError
from app.commands import add_dims_argument
from app.pose.dims import Dims
from app.printing import write_face_sheets

log = logging.getLogger("rfid_pose.pattern")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dims_argument(parser, "the box's edge lengths (any order)")
    parser.add_argument("--units", choices=("mm", "in"), default="mm", help="units of --dims (default mm)")
    parser.add_argument("--out", type=Path, required=True, help="directory for side<N>_<name>.svg/.png")
    parser.add_argument("--dpi", type=float, default=300.0, help="PNG resolution (default 300)")


def run(args: argparse.Namespace) -> int:
    try:
        dims = Dims.sorted(*args.dims)
    except ValueError as exc:
        raise CliError(f"--dims: {exc}") from None
    if not 30 <= args.dpi <= 2400:
        raise CliError(f"--dpi must be between 30 and 2400, got {args.dpi:g}")
    try:
        sheets = write_face_sheets(dims, args.units, args.out, args.dpi)
    except OSError as exc:
        raise CliError(f"cannot write to {args.out}: {exc.strerror or exc}") from None
    for s in sheets:
        log.info(
            "side %d: face %.1f x %.1f mm, cell %.2f mm -> %s, %s",
            s.side,
            *s.face_mm,
            s.cell_mm,
            s.svg,
            s.png.name,
        )
    print(f"wrote {len(sheets)} faces ({len(sheets) * 2} files) to {args.out}")
    return 0

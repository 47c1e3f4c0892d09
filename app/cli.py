"""The `rfid-pose` console script.

Each subcommand lives in its own module under `app.commands`, imported only when it is the one asked
for, so that `rfid-pose reader-sim` does not pay for importing OpenCV and `--help` stays instant.
A subcommand module provides `add_arguments(parser)` and `run(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from app import __version__

# name -> (module, one-line help). Order is the order shown by --help.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "app.commands.demo",
        "run the whole system on simulated hardware (service on 127.0.0.1, port 8000 or --port)",
    ),
    "serve": ("app.commands.serve", "run the service as configured by environment / config file"),
    "detect": ("app.commands.detect", "find patterns in image files and print one JSON pose line each"),
    "pattern": ("app.commands.pattern", "write printable patterns (SVG and PNG) for the six faces of a box"),
    "reader-sim": ("app.commands.reader_sim", "simulate an RFID reader on a pseudo-terminal or TCP port"),
    "pml-store": ("app.commands.pml_store", "serve a directory of PML files over HTTP (ONS stand-in)"),
    "calibrate": ("app.commands.calibrate", "make and check camera calibration files"),
    "fleet": ("app.commands.fleet", "the view of every station on an MQTT broker (warehouse controller)"),
}


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rfid-pose",
        description="Pose recognition of RFID-tagged boxes (RFID + PML + machine vision).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n" + "\n".join(f"  {n:<12} {h}" for n, (_, h) in COMMANDS.items()),
    )
    parser.add_argument("--version", action="version", version=f"rfid-pose {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("command", nargs="?", choices=list(COMMANDS), metavar="COMMAND")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    # Split at the first non-option word: that is the subcommand, the rest are its arguments.
    split = next((i for i, a in enumerate(argv) if not a.startswith("-")), len(argv))
    ns = top.parse_args(argv[: split + 1])
    if ns.command is None:
        top.print_help()
        return 2
    logging.basicConfig(
        level=logging.DEBUG if ns.verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    module_name, help_text = COMMANDS[ns.command]
    module = importlib.import_module(module_name)
    sub = argparse.ArgumentParser(prog=f"rfid-pose {ns.command}", description=help_text)
    module.add_arguments(sub)
    args = sub.parse_args(argv[split + 1 :])
    try:
        return int(module.run(args) or 0)
    except CliError as exc:
        print(f"rfid-pose {ns.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130

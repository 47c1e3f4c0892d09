"""One module per `rfid-pose` subcommand (see `app.cli.COMMANDS`)."""

from __future__ import annotations

import argparse


def add_dims_argument(parser: argparse.ArgumentParser, help_text: str, required: bool = True) -> None:
    """`--dims L W H`, the box's three edge lengths in any order (sorted later by `Dims.sorted`)."""
    parser.add_argument(
        "--dims", nargs=3, type=float, required=required, metavar=("L", "W", "H"), help=help_text
    )

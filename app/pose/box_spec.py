"""`[EPC=]L,W,H`: one box in the field as the CLI's `--box` and POST /detect's `box` field give it
(SPEC §12)."""

from __future__ import annotations

from app.epc import InvalidEpc, normalize_epc
from app.pose.dims import Dims

Box = tuple[str | None, Dims]


def parse_box(text: str) -> Box:
    """`[EPC=]L,W,H` -> (EPC or None, Dims); ValueError with a one-line reason."""
    epc_text, eq, dims_text = text.rpartition("=")
    epc = None
    if eq:
        if not epc_text.strip():
            raise ValueError(f"{text!r}: empty EPC before '='")
        try:
            epc = normalize_epc(epc_text.strip())
        except InvalidEpc as exc:
            raise ValueError(f"{text!r}: {exc}") from None
    parts = dims_text.split(",")
    if len(parts) != 3:
        raise ValueError(f"{text!r}: expected [EPC=]L,W,H (three comma-separated edge lengths)")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{text!r}: edge lengths must be numbers") from None
    try:
        return epc, Dims.sorted(*values)
    except ValueError as exc:
        raise ValueError(f"{text!r}: {exc}") from None

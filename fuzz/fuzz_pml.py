"""Fuzz the PML parser (app/pml/parser.py).

Properties, for any bytes: `parse_pml` returns a PmlObject or raises PmlError, nothing else (its
documented contract), with a one-line message; a document it accepts has positive, finite, sorted
dimensions, and `format_pml` of the result parses back to the same dimensions.
"""

from __future__ import annotations

import math
import sys

from _common import instrumented, main

with instrumented(__name__ == "__main__"):
    from app.pml.errors import PmlError
    from app.pml.parser import format_pml, parse_pml


def test_one_input(data: bytes) -> None:
    try:
        obj = parse_pml(data)
    except PmlError as exc:
        assert "\n" not in str(exc) and exc.kind, exc
        return
    dims = (obj.dims.length, obj.dims.width, obj.dims.height)
    assert all(math.isfinite(d) and d > 0 for d in dims), dims
    assert dims[0] >= dims[1] >= dims[2], dims
    again = parse_pml(format_pml(obj.epc, *dims, unit=obj.unit))
    back = (again.dims.length, again.dims.width, again.dims.height)
    assert all(math.isclose(a, b, rel_tol=1e-9) for a, b in zip(dims, back, strict=True)), (dims, back)


if __name__ == "__main__":
    main(test_one_input)
    sys.exit(0)

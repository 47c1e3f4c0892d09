"""PML documents (SPEC §7, thesis 10.5): bytes in, a validated `PmlObject` or a `PmlError` out.

Only the thesis' flat format is read: a `<PML>` root whose direct children are one or more `<EPC>`
and any number of `<VAL LABEL=... [M=...] [ACC=...] [UNIT=...]>number</VAL>`. Element and attribute
names and labels are matched case-insensitively and namespaces are ignored, because hand-written
files vary; anything else in the document is ignored. XML is parsed by defusedxml with entity
declarations and external references forbidden (a DTD without entities is allowed, since the
thesis' own files carry one); the size limit is checked before the parser sees a byte.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from xml.etree.ElementTree import Element, ParseError
from xml.sax.saxutils import escape, quoteattr

import defusedxml
import defusedxml.ElementTree as SafeET

from app.epc import InvalidEpc, normalize_epc
from app.pml.errors import PmlError, one_line
from app.pose.dims import Dims
from app.units import MM_PER_UNIT, convert_length

__all__ = ["DIMENSION_LABELS", "PmlObject", "format_pml", "parse_pml"]

DIMENSION_LABELS = ("LENGTH", "WIDTH", "HEIGHT")
# A plain decimal number. float() alone would also take "nan", "inf", "1_000" and non-ASCII digits.
_NUMBER_RE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)


@dataclass(frozen=True)
class PmlObject:
    """What a PML file says about one object.

    `dims` are sorted (L >= W >= H) and expressed in `unit`, which is the unit of the first
    dimension VAL in the file (its UNIT attribute, or the default unit when it has none).
    `accuracy` maps "length"/"width"/"height" (after sorting, so it follows the dims) to the stated
    ACC in `unit`, for the dims that state one; None when none does. `raw_labels` holds every VAL
    with a numeric value, label upper-cased, value times M, in that VAL's own unit.
    """

    epc: str
    dims: Dims
    unit: str
    accuracy: dict[str, float] | None
    raw_labels: dict[str, float]


def _local(tag: object) -> str:
    """Element name without namespace, upper-cased; comments and PIs (non-str tags) give ''."""
    if not isinstance(tag, str):
        return ""
    return tag.rsplit("}", 1)[-1].upper()


def _attr(elem: Element, name: str) -> str | None:
    for key, value in elem.attrib.items():
        if key.rsplit("}", 1)[-1].upper() == name:
            return value.strip()
    return None


def _number(text: str | None) -> float | None:
    """The finite float in `text`, or None if it is not a plain decimal number."""
    if text is None:
        return None
    s = text.strip()
    if not _NUMBER_RE.fullmatch(s):
        return None
    value = float(s)
    return value if math.isfinite(value) else None


def _shown(text: str | None) -> str:
    return repr(one_line(text or "", 30))


def _parse_xml(data: bytes) -> Element:
    try:
        root: Element = SafeET.fromstring(data, forbid_dtd=False, forbid_entities=True, forbid_external=True)
    except defusedxml.EntitiesForbidden as exc:
        raise PmlError(
            "unsafe", f"PML declares an entity ({exc.name!r}); entities are refused (XXE, entity expansion)"
        ) from exc
    except defusedxml.ExternalReferenceForbidden as exc:
        raise PmlError("unsafe", f"PML references an external resource ({exc.sysid!r}); refused") from exc
    except defusedxml.DefusedXmlException as exc:
        raise PmlError("unsafe", f"PML uses a refused XML feature: {exc}") from exc
    except ParseError as exc:
        raise PmlError("malformed", f"PML is not well-formed XML: {exc}") from exc
    except (LookupError, UnicodeError, ValueError) as exc:
        # Expat hands unknown declared encodings to Python codecs, which raise these.
        raise PmlError("malformed", f"PML cannot be decoded: {exc}") from exc
    return root


def parse_pml(
    data: bytes,
    *,
    expected_epc: str | None = None,
    default_unit: str = "mm",
    max_bytes: int = 64_000,
) -> PmlObject:
    """Parse and validate one PML document; raises PmlError (never anything else for any bytes).

    `expected_epc` (any spelling `normalize_epc` takes) must be among the document's EPCs, else
    `epc_mismatch`; without it the first EPC is the object's. `default_unit` applies to VALs without
    a UNIT attribute. Raises ValueError for a bad `default_unit` and InvalidEpc for a bad
    `expected_epc`: those are the caller's mistakes, not the document's.
    """
    if default_unit not in MM_PER_UNIT:
        raise ValueError(f"unknown default unit {default_unit!r} (use one of {', '.join(MM_PER_UNIT)})")
    expected = normalize_epc(expected_epc) if expected_epc is not None else None
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"PML must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > max_bytes:
        raise PmlError("too_large", f"PML is {len(data)} bytes, more than the limit of {max_bytes}")
    if not data.strip():
        raise PmlError("malformed", "PML document is empty")

    root = _parse_xml(data)
    if _local(root.tag) != "PML":
        raise PmlError("malformed", f"root element is <{one_line(root.tag, 40)}>, expected <PML>")

    epcs: list[str] = []
    vals: list[Element] = []
    for child in root:
        name = _local(child.tag)
        if name == "EPC":
            text = "".join(child.itertext()).strip()
            try:
                epcs.append(normalize_epc(text))
            except InvalidEpc as exc:
                raise PmlError("malformed", f"<EPC> does not hold an EPC: {exc}") from exc
        elif name == "VAL":
            vals.append(child)
    if not epcs:
        raise PmlError("malformed", "PML has no <EPC> element")
    if expected is not None and expected not in epcs:
        raise PmlError("epc_mismatch", f"PML is for EPC {', '.join(epcs[:3])}, not {expected}", epc=expected)
    epc = expected or epcs[0]

    raw_labels: dict[str, float] = {}
    dims: dict[str, tuple[float, str, float | None]] = {}  # label -> (value x M, unit, ACC x M)
    order: list[str] = []
    for val in vals:
        label = (_attr(val, "LABEL") or "").upper()
        if not label:
            continue  # a VAL without a label says nothing we could use
        text = "".join(val.itertext())
        m_text = _attr(val, "M")
        if label in DIMENSION_LABELS:
            if label in dims:
                raise PmlError("bad_dimensions", f"PML gives {label} more than once")
            dims[label] = _dimension(label, text, m_text, _attr(val, "ACC"), _attr(val, "UNIT"), default_unit)
            order.append(label)
            raw_labels[label] = dims[label][0]
        else:
            value, m = _number(text), 1.0 if m_text is None else _number(m_text)
            if value is not None and m is not None and math.isfinite(value * m):
                raw_labels.setdefault(label, value * m)

    missing = [label for label in DIMENSION_LABELS if label not in dims]
    if missing:
        raise PmlError("bad_dimensions", f"PML has no {', '.join(missing)} value")
    unit = dims[order[0]][1]
    converted: list[tuple[float, float | None]] = []
    for label in DIMENSION_LABELS:
        value, value_unit, acc = dims[label]
        # Same unit: no round trip through mm, so values come back exactly as written.
        v = value if value_unit == unit else convert_length(value, value_unit, unit)
        a = acc if acc is None or value_unit == unit else convert_length(acc, value_unit, unit)
        if not (math.isfinite(v) and v > 0):
            raise PmlError("bad_dimensions", f"{label} {value:g} {value_unit} is out of range in {unit}")
        converted.append((v, a))
    # Stable sort: tied dims keep file order, so their accuracies stay with them.
    converted.sort(key=lambda pair: -pair[0])
    result_dims = Dims(converted[0][0], converted[1][0], converted[2][0])
    accuracy = {
        name: acc
        for name, (_, acc) in zip(("length", "width", "height"), converted, strict=True)
        if acc is not None
    }
    return PmlObject(epc=epc, dims=result_dims, unit=unit, accuracy=accuracy or None, raw_labels=raw_labels)


def _dimension(
    label: str, text: str, m_text: str | None, acc_text: str | None, unit_text: str | None, default_unit: str
) -> tuple[float, str, float | None]:
    value = _number(text)
    if value is None:
        if not text.strip():
            raise PmlError("bad_dimensions", f"{label} is empty")
        raise PmlError("bad_dimensions", f"{label} is not a number: {_shown(text)}")
    m = 1.0 if m_text is None else _number(m_text)
    if m is None:
        raise PmlError("bad_dimensions", f"multiplier M of {label} is not a number: {_shown(m_text)}")
    product = value * m
    if not math.isfinite(product):
        raise PmlError("bad_dimensions", f"{label} {value:g} x M {m:g} is out of range")
    if product <= 0:
        shown = f"{value:g}" if m == 1.0 else f"{value:g} x M {m:g} = {product:g}"
        raise PmlError("bad_dimensions", f"{label} must be positive, got {shown}")
    unit = default_unit if unit_text is None else unit_text.lower()
    if unit not in MM_PER_UNIT:
        raise PmlError(
            "bad_dimensions", f"UNIT of {label} is {_shown(unit_text)}; use one of {', '.join(MM_PER_UNIT)}"
        )
    acc: float | None = None
    if acc_text is not None:
        acc_value = _number(acc_text)
        if acc_value is None or acc_value < 0 or not math.isfinite(acc_value * m):
            raise PmlError(
                "bad_dimensions", f"ACC of {label} is not a non-negative number: {_shown(acc_text)}"
            )
        acc = acc_value * m
    return product, unit, acc


def format_pml(
    epc: str,
    length: float,
    width: float,
    height: float,
    *,
    unit: str | None = None,
    accuracy: float | None = None,
    multiplier: float | None = None,
) -> bytes:
    """A PML document in the thesis' format (UTF-8, declaration included) that `parse_pml` reads back.

    `unit` adds our UNIT attribute; `multiplier` writes M and divides the values by it, so the
    document still means the same sizes; values are written with repr() so they round-trip exactly
    when no multiplier is used.
    """
    epc = normalize_epc(epc)
    if unit is not None and unit not in MM_PER_UNIT:
        raise ValueError(f"unknown unit {unit!r}")
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", "<PML>", f"  <EPC>{escape(epc)}</EPC>"]
    for label, value in zip(DIMENSION_LABELS, (length, width, height), strict=True):
        attrs = f" LABEL={quoteattr(label)}"
        shown = float(value)
        if multiplier is not None:
            attrs += f" M={quoteattr(repr(float(multiplier)))}"
            shown = shown / multiplier
        if accuracy is not None:
            acc = accuracy / multiplier if multiplier is not None else accuracy
            attrs += f" ACC={quoteattr(repr(float(acc)))}"
        if unit is not None:
            attrs += f" UNIT={quoteattr(unit)}"
        lines.append(f"  <VAL{attrs}>{_plain(shown)}</VAL>")
    lines.append("</PML>")
    return ("\n".join(lines) + "\n").encode("utf-8")


def _plain(value: float) -> str:
    """Integral floats without '.0' (the thesis writes `10`, not `10.0`); others exactly via repr."""
    return str(int(value)) if value.is_integer() and abs(value) < 1e15 else repr(value)

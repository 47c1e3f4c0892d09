"""EPC handling (SPEC §8): validate, normalise to 24 upper-case hex digits, decode for display.

Everything that names a tag goes through `normalize_epc` before it is used, so nothing that fails
validation can reach a URL, a file name or a log line unquoted. The accepted spellings are:

- 24 hexadecimal digits, either case (surrounding white space is ignored);
- pure identity URNs `urn:epc:id:sgtin:C.I.S` and `urn:epc:id:sscc:C.S` (encoded as SGTIN-96 /
  SSCC-96 with pyepc's default filter value: 1 "point of sale item" for SGTIN, 0 for SSCC, which is
  what makes `urn:epc:id:sgtin:0614141.812345.12345` become `3034257BF7194E4000003039`);
- tag URNs `urn:epc:tag:sgtin-96:F.C.I.S` and `urn:epc:tag:sscc-96:F.C.S` (filter F given);
- raw URNs `urn:epc:raw:96.x<24 hex>` and `urn:epc:raw:96.<decimal>`.

The URN forms are exactly the schemes pyepc can encode into 96 bits; SGTIN-198 is refused because it
does not fit a 96-bit EPC. Decoding for display (`epc_to_urn`) is best effort: headers pyepc does not
know (GID-96 `35...`, like the thesis' own example) are valid EPCs that simply have no URN.
"""

from __future__ import annotations

import functools
import re

import pyepc
from pyepc.exceptions import EPCException

__all__ = ["EPC_HEX_DIGITS", "InvalidEpc", "epc_to_tag_urn", "epc_to_urn", "is_epc", "normalize_epc"]

EPC_HEX_DIGITS = 24
_HEX_RE = re.compile(r"[0-9A-Fa-f]{24}")
_CANONICAL_RE = re.compile(r"[0-9A-F]{24}")
_SGTIN96_MAX_SERIAL = 2**38 - 1
# Echo at most this much of a rejected input, so that error messages stay one short line.
_ECHO_CHARS = 40


class InvalidEpc(ValueError):
    """The text is not an EPC this project accepts; the message says what is wrong, in one line."""


def _echo(text: str) -> str:
    shown = text if len(text) <= _ECHO_CHARS else text[:_ECHO_CHARS] + "…"
    return repr(shown)


def is_epc(text: str) -> bool:
    """True when `text` is already in canonical form (24 upper-case hex digits), nothing else."""
    return isinstance(text, str) and _CANONICAL_RE.fullmatch(text) is not None


def normalize_epc(text: str) -> str:
    """The EPC as 24 upper-case hex digits, from any accepted spelling (see the module docstring).

    Raises InvalidEpc (a ValueError) with a one-line reason for anything else.
    """
    if not isinstance(text, str):
        raise InvalidEpc(f"EPC must be a string, got {type(text).__name__}")
    s = text.strip()
    if not s:
        raise InvalidEpc("EPC is empty")
    if s[:8].lower() == "urn:epc:":
        return _from_urn(s)
    if len(s) != EPC_HEX_DIGITS:
        raise InvalidEpc(
            f"EPC must be {EPC_HEX_DIGITS} hexadecimal digits, got {len(s)} characters: {_echo(s)}"
        )
    if not _HEX_RE.fullmatch(s):
        bad = next(c for c in s if c not in "0123456789abcdefABCDEF")
        raise InvalidEpc(f"EPC must be hexadecimal digits only, found {bad!r} in {_echo(s)}")
    return s.upper()


def _digits(value: str, what: str, *, length: int | None = None, lo: int = 1, hi: int = 99) -> str:
    if not value.isascii() or not value.isdigit():
        raise InvalidEpc(f"{what} must be decimal digits, got {_echo(value)}")
    if length is not None and len(value) != length:
        raise InvalidEpc(f"{what} must have {length} digits, got {len(value)}")
    if not lo <= len(value) <= hi:
        raise InvalidEpc(f"{what} must have {lo} to {hi} digits, got {len(value)}")
    return value


def _filter(value: str) -> str:
    if value not in {"0", "1", "2", "3", "4", "5", "6", "7"}:
        raise InvalidEpc(f"filter value must be a digit 0-7, got {_echo(value)}")
    return value


def _sgtin_hex(fields: list[str], filter_value: str, urn: str) -> str:
    if len(fields) != 3:
        raise InvalidEpc(f"SGTIN needs company prefix, item reference and serial: {_echo(urn)}")
    company, item, serial = fields
    _digits(company, "GS1 company prefix", lo=6, hi=12)
    _digits(item, "indicator and item reference", length=13 - len(company))
    _digits(serial, "SGTIN-96 serial number", lo=1, hi=12)
    if len(serial) > 1 and serial.startswith("0"):
        raise InvalidEpc(f"SGTIN-96 serial numbers have no leading zeros, got {_echo(serial)}")
    if int(serial) > _SGTIN96_MAX_SERIAL:
        raise InvalidEpc(f"SGTIN-96 serial number must be at most {_SGTIN96_MAX_SERIAL}, got {serial}")
    try:
        sgtin = pyepc.SGTIN(company, item[0], item[1:], serial)
        encoded: str = sgtin.encode(
            pyepc.SGTIN.BinarySchemes.SGTIN_96, pyepc.SGTIN.FilterValues(filter_value)
        )
    except (EPCException, ValueError) as exc:  # the checks above should leave pyepc nothing to refuse
        raise InvalidEpc(f"cannot encode {_echo(urn)} as SGTIN-96: {exc}") from exc
    return encoded


def _sscc_hex(fields: list[str], filter_value: str, urn: str) -> str:
    if len(fields) != 2:
        raise InvalidEpc(f"SSCC needs company prefix and serial reference: {_echo(urn)}")
    company, serial_ref = fields
    _digits(company, "GS1 company prefix", lo=6, hi=12)
    _digits(serial_ref, "extension digit and serial reference", length=17 - len(company))
    try:
        sscc = pyepc.SSCC(company, serial_ref[0], serial_ref[1:])
        encoded: str = sscc.encode(pyepc.SSCC.BinarySchemes.SSCC_96, pyepc.SSCC.FilterValues(filter_value))
    except (EPCException, ValueError) as exc:
        raise InvalidEpc(f"cannot encode {_echo(urn)} as SSCC-96: {exc}") from exc
    return encoded


def _from_urn(urn: str) -> str:
    parts = urn.split(":")
    if len(parts) == 4 and parts[2].lower() == "raw":
        return _from_raw(parts[3], urn)
    if len(parts) != 5:
        raise InvalidEpc(f"EPC URN must look like urn:epc:id:sgtin:C.I.S, got {_echo(urn)}")
    kind, scheme, body = parts[2].lower(), parts[3].lower(), parts[4]
    fields = body.split(".")
    if kind == "id" and scheme == "sgtin":
        return _sgtin_hex(fields, pyepc.SGTIN.FilterValues.POS_ITEM.value, urn)
    if kind == "id" and scheme == "sscc":
        return _sscc_hex(fields, pyepc.SSCC.FilterValues.ALL_OTHERS.value, urn)
    if kind == "tag" and scheme == "sgtin-96":
        return _sgtin_hex(fields[1:], _filter(fields[0]), urn)
    if kind == "tag" and scheme == "sscc-96":
        return _sscc_hex(fields[1:], _filter(fields[0]), urn)
    if kind == "tag" and scheme == "sgtin-198":
        raise InvalidEpc("SGTIN-198 does not fit a 96-bit EPC; use sgtin-96")
    accepted = "id:sgtin, id:sscc, tag:sgtin-96, tag:sscc-96, raw:96"
    raise InvalidEpc(f"unsupported EPC URN scheme {_echo(kind + ':' + scheme)} (accepted: {accepted})")


def _from_raw(body: str, urn: str) -> str:
    length, _, value = body.partition(".")
    if length != "96":
        raise InvalidEpc(f"raw EPC URN must be 96 bits (urn:epc:raw:96.x<hex>), got {_echo(urn)}")
    if value[:1] in ("x", "X"):
        digits = value[1:]
        if not _HEX_RE.fullmatch(digits):
            raise InvalidEpc(
                f"raw EPC URN needs {EPC_HEX_DIGITS} hex digits after '96.x', got {_echo(digits)}"
            )
        return digits.upper()
    # Decimal form; the length cap keeps int() away from huge inputs (2**96 has 29 digits).
    if not (value.isascii() and value.isdigit() and len(value) <= 29) or int(value) >= 2**96:
        raise InvalidEpc(f"raw EPC URN value must be hex (x...) or a decimal below 2**96, got {_echo(value)}")
    return f"{int(value):024X}"


def _decode(epc: str) -> tuple[str, str] | None:
    """(pure identity URN, tag URN) for a canonical EPC, or None where it does not decode exactly.

    "Exactly" means the tag URN, read back by our own strict URN parser, gives the same 24 digits.
    pyepc alone is not enough: it does not check that fields fit their digit counts (partition 0
    can carry a 2-digit item reference, a company prefix field can hold too many digits) nor that
    SSCC-96's reserved bits are zero. Such EPCs are not valid GS1 encodings; a URN would mislead.
    """
    try:
        obj = pyepc.decode(epc)
    except (EPCException, ValueError):
        # Unknown header (e.g. GID-96 '35'), a 198-bit header in 96 bits, a bad partition, or a
        # company prefix that decodes to an impossible length: no GS1 URN, still a valid EPC.
        return None
    if isinstance(obj, pyepc.SGTIN):
        scheme = "sgtin-96"
    elif isinstance(obj, pyepc.SSCC):
        scheme = "sscc-96"
    else:  # pragma: no cover - pyepc 0.5 knows only these two 96-bit schemes
        return None
    filter_value = str(int(epc[2], 16) >> 1)  # bits 8-10: the filter, after the 8-bit header
    body = ".".join([filter_value, *obj.get_uri_body_parts()])
    tag = f"urn:epc:tag:{scheme}:{body}"
    try:
        if normalize_epc(tag) != epc:
            return None
    except InvalidEpc:
        return None
    pure: str = obj.pure_identity_uri
    return pure, tag


@functools.lru_cache(maxsize=4096)
def epc_to_urn(epc: str) -> str | None:
    """GS1 pure identity URN for display (`urn:epc:id:sgtin:...`), or None where pyepc cannot decode.

    Accepts any spelling `normalize_epc` accepts (so it raises InvalidEpc only for non-EPCs); for a
    valid hex EPC it never raises. Cached (bounded) because dashboards call it for every pose.
    """
    decoded = _decode(normalize_epc(epc))
    return None if decoded is None else decoded[0]


def epc_to_tag_urn(epc: str) -> str | None:
    """GS1 tag URN (`urn:epc:tag:sgtin-96:F.C.I.S`), which keeps the filter value; None like epc_to_urn.

    Unlike the pure identity URN it round-trips: `normalize_epc(epc_to_tag_urn(e)) == e`.
    """
    decoded = _decode(normalize_epc(epc))
    return None if decoded is None else decoded[1]

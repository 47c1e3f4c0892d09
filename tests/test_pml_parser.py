"""The PML parser (SPEC §7): the thesis format, our UNIT extension, and every way a file can be refused."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.epc import InvalidEpc
from app.pml.errors import KINDS, PmlError
from app.pml.parser import PmlObject, format_pml, parse_pml
from app.units import convert_length

THESIS_EPC = "354A57182C246FFFFFFFFFFF"
THESIS = b"""<PML>
  <EPC>354A57182C246FFFFFFFFFFF</EPC>
  <VAL LABEL="LENGTH" M="1">10</VAL>
  <VAL LABEL="WIDTH" M="1">5</VAL>
  <VAL LABEL="HEIGHT" M="1">2</VAL>
</PML>"""
SGTIN = "3034257BF7194E4000003039"


def doc(*vals: str, epc: str = SGTIN, head: str = "") -> bytes:
    body = "\n".join(f"  {v}" for v in vals)
    return f"{head}<PML>\n  <EPC>{epc}</EPC>\n{body}\n</PML>".encode()


def dims(o: PmlObject) -> tuple[float, float, float]:
    return (o.dims.length, o.dims.width, o.dims.height)


def refused(data: bytes, kind: str, fragment: str, **kw: object) -> PmlError:
    with pytest.raises(PmlError) as info:
        parse_pml(data, **kw)  # type: ignore[arg-type]
    err = info.value
    assert err.kind == kind, err
    assert fragment in str(err)
    assert "\n" not in str(err) and len(str(err)) <= 300
    return err


def test_thesis_example() -> None:
    o = parse_pml(THESIS, default_unit="in")
    assert o.epc == THESIS_EPC
    assert dims(o) == (10, 5, 2) and o.unit == "in"
    assert o.accuracy is None
    assert o.raw_labels == {"LENGTH": 10, "WIDTH": 5, "HEIGHT": 2}
    assert parse_pml(THESIS, expected_epc=THESIS_EPC.lower()).epc == THESIS_EPC


def test_default_unit_applies_without_unit_attribute() -> None:
    assert parse_pml(THESIS).unit == "mm"
    assert parse_pml(THESIS, default_unit="cm").unit == "cm"
    with pytest.raises(ValueError, match="unknown default unit"):
        parse_pml(THESIS, default_unit="ft")


def test_dims_are_sorted_and_labels_case_insensitive() -> None:
    o = parse_pml(
        doc('<val label="height">40</val>', '<Val Label="Length">90</Val>', '<VAL LABEL="wIdTh">60</VAL>')
    )
    assert dims(o) == (90, 60, 40)


def test_ties_are_allowed() -> None:
    o = parse_pml(
        doc('<VAL LABEL="LENGTH">5</VAL>', '<VAL LABEL="WIDTH">5</VAL>', '<VAL LABEL="HEIGHT">5</VAL>')
    )
    assert dims(o) == (5, 5, 5)


def test_multiplier_and_accuracy_follow_the_sorted_dims() -> None:
    o = parse_pml(
        doc(
            '<VAL LABEL="LENGTH" M="10" ACC="0.1">4</VAL>',  # 40, the smallest: becomes height
            '<VAL LABEL="WIDTH" M="10">9</VAL>',
            '<VAL LABEL="HEIGHT" M="10" ACC="0.2">6</VAL>',
        )
    )
    assert dims(o) == (90, 60, 40)
    assert o.accuracy == pytest.approx({"height": 1.0, "width": 2.0})
    assert o.raw_labels == {"LENGTH": 40, "WIDTH": 90, "HEIGHT": 60}


def test_units_are_converted_to_the_first_dimension_unit() -> None:
    o = parse_pml(
        doc(
            '<VAL LABEL="LENGTH" UNIT="cm">15</VAL>',
            '<VAL LABEL="WIDTH" UNIT="mm">100</VAL>',
            '<VAL LABEL="HEIGHT" UNIT="IN">2</VAL>',
        )
    )
    assert o.unit == "cm"
    assert dims(o) == pytest.approx((15, 10, 5.08))
    # The first VAL has no UNIT, so it is in the default unit, and so is the result.
    o = parse_pml(
        doc(
            '<VAL LABEL="LENGTH">150</VAL>',
            '<VAL LABEL="WIDTH" UNIT="m">0.1</VAL>',
            '<VAL LABEL="HEIGHT" UNIT="cm">5</VAL>',
        )
    )
    assert o.unit == "mm" and dims(o) == pytest.approx((150, 100, 50))


def test_extra_vals_several_epcs_namespaces_and_other_elements_are_fine() -> None:
    data = b"""<?xml version="1.0" encoding="ISO-8859-1"?>
<!-- a comment --><?pi data?>
<p:PML xmlns:p="urn:example:pml">
  <p:EPC>3034257BF7194E4000003039</p:EPC>
  <p:EPC> 354a57182c246fffffffffff </p:EPC>
  <p:NOTE>caf\xe9</p:NOTE>
  <p:VAL LABEL="WEIGHT" M="2">0.5</p:VAL>
  <p:VAL LABEL="COLOUR">blue</p:VAL>
  <p:VAL>7</p:VAL>
  <p:VAL LABEL="LENGTH">3</p:VAL><p:VAL LABEL="WIDTH">2</p:VAL><p:VAL LABEL="HEIGHT">1</p:VAL>
</p:PML>"""
    o = parse_pml(data, expected_epc=THESIS_EPC)
    assert o.epc == THESIS_EPC
    assert o.raw_labels == {"WEIGHT": 1.0, "LENGTH": 3, "WIDTH": 2, "HEIGHT": 1}
    assert parse_pml(data).epc == SGTIN  # without an expected EPC, the first one


def test_a_dtd_without_entities_is_accepted() -> None:
    head = (
        '<?xml version="1.0"?>\n'
        "<!DOCTYPE PML [<!ELEMENT PML (EPC+, VAL*)> <!ATTLIST VAL LABEL CDATA #REQUIRED>]>\n"
    )
    o = parse_pml(
        doc(
            '<VAL LABEL="LENGTH">3</VAL>',
            '<VAL LABEL="WIDTH">2</VAL>',
            '<VAL LABEL="HEIGHT">1</VAL>',
            head=head,
        )
    )
    assert dims(o) == (3, 2, 1)


def test_number_formats() -> None:
    o = parse_pml(
        doc(
            '<VAL LABEL="LENGTH"> +1.5e2 </VAL>',
            '<VAL LABEL="WIDTH">.5</VAL>',
            '<VAL LABEL="HEIGHT">3.</VAL>',
        )
    )
    assert dims(o) == (150, 3, 0.5)


# ------------------------------------------------------------------------------------------ refusals


@pytest.mark.parametrize(
    ("height", "fragment"),
    [
        ("0", "HEIGHT must be positive, got 0"),
        ("-2", "HEIGHT must be positive, got -2"),
        ("0.0", "must be positive"),
        ("abc", "HEIGHT is not a number: 'abc'"),
        ("", "HEIGHT is empty"),
        ("nan", "not a number"),
        ("inf", "not a number"),
        ("1e999", "not a number"),
        ("1_000", "not a number"),
        ("١٢", "not a number"),  # Arabic-Indic digits: float() would take them
        ("2 mm", "not a number"),
        ("0x10", "not a number"),
    ],
)
def test_bad_dimension_values(height: str, fragment: str) -> None:
    data = doc(
        '<VAL LABEL="LENGTH">10</VAL>', '<VAL LABEL="WIDTH">5</VAL>', f'<VAL LABEL="HEIGHT">{height}</VAL>'
    )
    refused(data, "bad_dimensions", fragment)


@pytest.mark.parametrize(
    ("attrs", "fragment"),
    [
        ('M="0"', "must be positive, got 2 x M 0 = 0"),
        ('M="-1"', "must be positive"),
        ('M="ten"', "multiplier M of HEIGHT is not a number"),
        ('M="1e308" ACC="1"', "HEIGHT 2 x M 1e+308 is out of range"),
        ('ACC="-1"', "ACC of HEIGHT is not a non-negative number"),
        ('ACC="lots"', "ACC of HEIGHT"),
        ('UNIT="ft"', "UNIT of HEIGHT is 'ft'; use one of mm, cm, m, in"),
    ],
)
def test_bad_attributes(attrs: str, fragment: str) -> None:
    data = doc(
        '<VAL LABEL="LENGTH">10</VAL>', '<VAL LABEL="WIDTH">5</VAL>', f'<VAL LABEL="HEIGHT" {attrs}>2</VAL>'
    )
    refused(data, "bad_dimensions", fragment)


def test_out_of_range_after_conversion() -> None:
    data = doc(
        '<VAL LABEL="LENGTH" UNIT="mm">1</VAL>',
        '<VAL LABEL="WIDTH" UNIT="m">1e306</VAL>',
        '<VAL LABEL="HEIGHT">1</VAL>',
    )
    refused(data, "bad_dimensions", "out of range in mm")


def test_missing_and_duplicate_dimensions() -> None:
    refused(doc('<VAL LABEL="LENGTH">10</VAL>'), "bad_dimensions", "PML has no WIDTH, HEIGHT value")
    refused(
        THESIS.replace(b"<EPC>", b'<VAL LABEL="length">3</VAL><EPC>'),
        "bad_dimensions",
        "LENGTH more than once",
    )
    refused(doc(), "bad_dimensions", "no LENGTH, WIDTH, HEIGHT")


def test_epc_mismatch() -> None:
    err = refused(THESIS, "epc_mismatch", f"PML is for EPC {THESIS_EPC}, not {SGTIN}", expected_epc=SGTIN)
    assert err.epc == SGTIN


def test_bad_expected_epc_is_the_callers_error() -> None:
    with pytest.raises(InvalidEpc):
        parse_pml(THESIS, expected_epc="nope")


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        (b"", "empty"),
        (b"  \n ", "empty"),
        (b"<PML>", "not well-formed XML: no element found"),
        (b"<PML><EPC>1</PML>", "not well-formed"),
        (b"not xml at all", "not well-formed"),
        (b"<PML/><PML/>", "not well-formed"),
        (b"\xff\xfe\x00garbage", "not well-formed"),
        (b"<html><body>502 Bad Gateway</body></html>", "root element is <html>, expected <PML>"),
        (b"<PML><VAL LABEL='LENGTH'>1</VAL></PML>", "no <EPC> element"),
        (b"<PML><EPC>1234</EPC></PML>", "<EPC> does not hold an EPC: EPC must be 24 hexadecimal digits"),
        (b"<PML><EPC></EPC></PML>", "EPC is empty"),
        (b'<?xml version="1.0" encoding="bogus-8"?><PML/>', "cannot be decoded"),
        (b'<?xml version="1.0" encoding="utf-32"?><PML/>', "cannot be decoded"),
    ],
)
def test_malformed(data: bytes, fragment: str) -> None:
    refused(data, "malformed", fragment)


XXE_FILE = b"""<?xml version="1.0"?>
<!DOCTYPE PML [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>
<PML><EPC>&xxe;</EPC></PML>"""
BILLION_LAUGHS = b"""<?xml version="1.0"?>
<!DOCTYPE lolz [
 <!ENTITY lol "lol">
 <!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
 <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
 <!ENTITY lol9 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">
]>
<PML><EPC>&lol9;</EPC></PML>"""
QUADRATIC = (
    b'<?xml version="1.0"?><!DOCTYPE PML [<!ENTITY a "'
    + b"A" * 5000
    + b'">]><PML>'
    + b"&a;" * 100
    + b"</PML>"
)
PARAMETER_ENTITY = b"""<?xml version="1.0"?>
<!DOCTYPE PML [<!ENTITY % remote SYSTEM "http://127.0.0.1:9/evil.dtd"> %remote;]>
<PML/>"""
UNPARSED_ENTITY = b"""<?xml version="1.0"?>
<!DOCTYPE PML [<!NOTATION gif SYSTEM "image/gif"><!ENTITY pic SYSTEM "pic.gif" NDATA gif>]>
<PML/>"""


@pytest.mark.parametrize("data", [XXE_FILE, BILLION_LAUGHS, QUADRATIC, PARAMETER_ENTITY, UNPARSED_ENTITY])
def test_entities_are_unsafe(data: bytes) -> None:
    err = refused(data, "unsafe", "entit")
    assert "root:" not in str(err)  # nothing of /etc/passwd leaks into the message


def test_too_large_is_checked_before_parsing() -> None:
    refused(b"<PML>" + b" " * 70_000 + b"</PML>", "too_large", "70011 bytes, more than the limit of 64000")
    refused(THESIS, "too_large", "limit of 100", max_bytes=100)
    # The same document passes under a larger limit.
    assert parse_pml(THESIS, max_bytes=len(THESIS)).epc == THESIS_EPC


def test_deep_nesting_is_bounded_by_the_size_limit() -> None:
    data = b"<PML>" + b"<a>" * 10_000 + b"</a>" * 10_000 + b"</PML>"
    refused(data, "malformed", "no <EPC>", max_bytes=len(data))


def test_non_bytes_input_is_a_type_error() -> None:
    with pytest.raises(TypeError):
        parse_pml(THESIS.decode())  # type: ignore[arg-type]
    assert parse_pml(bytearray(THESIS)).epc == THESIS_EPC


def test_error_kinds_are_known_and_titled() -> None:
    for kind in KINDS:
        err = PmlError(kind, "line one\nline two")  # type: ignore[arg-type]
        assert str(err) == "line one line two"
        assert err.title and err.http_status in (404, 502, 503, 504)
    with pytest.raises(ValueError):
        PmlError("nonsense", "x")  # type: ignore[arg-type]


# -------------------------------------------------------------------------------------- properties

positive = st.floats(min_value=1e-3, max_value=1e5, allow_nan=False, allow_infinity=False)
units = st.sampled_from(["mm", "cm", "m", "in"])
epcs = st.text(alphabet="0123456789ABCDEF", min_size=24, max_size=24)


@settings(max_examples=200)
@given(epcs, positive, positive, positive, st.one_of(st.none(), units))
def test_round_trip(epc: str, a: float, b: float, c: float, unit: str | None) -> None:
    o = parse_pml(format_pml(epc, a, b, c, unit=unit), expected_epc=epc)
    assert o.epc == epc
    assert o.unit == (unit or "mm")
    assert dims(o) == tuple(sorted((a, b, c), reverse=True))


@settings(max_examples=100)
@given(epcs, positive, positive, positive, units, st.sampled_from([0.1, 2.0, 10.0, 25.4]), positive)
def test_round_trip_with_multiplier_and_accuracy(
    epc: str, a: float, b: float, c: float, unit: str, m: float, acc: float
) -> None:
    o = parse_pml(format_pml(epc, a, b, c, unit=unit, multiplier=m, accuracy=acc))
    assert dims(o) == pytest.approx(tuple(sorted((a, b, c), reverse=True)), rel=1e-9)
    assert o.accuracy == pytest.approx({"length": acc, "width": acc, "height": acc}, rel=1e-9)


@settings(max_examples=100)
@given(positive, positive, positive, units, units)
def test_mixed_units_convert_to_the_first(a: float, b: float, c: float, u1: str, u2: str) -> None:
    data = doc(
        f'<VAL LABEL="LENGTH" UNIT="{u1}">{a!r}</VAL>',
        f'<VAL LABEL="WIDTH" UNIT="{u2}">{b!r}</VAL>',
        f'<VAL LABEL="HEIGHT">{c!r}</VAL>',
    )
    o = parse_pml(data, default_unit="cm")
    expected = sorted((a, convert_length(b, u2, u1), convert_length(c, "cm", u1)), reverse=True)
    assert o.unit == u1
    assert dims(o) == pytest.approx(tuple(expected), rel=1e-12)
    assert o.dims.length >= o.dims.width >= o.dims.height > 0


def _check_only_pml_errors(data: bytes) -> None:
    try:
        o = parse_pml(data)
    except PmlError as err:
        assert err.kind in KINDS
        assert "\n" not in str(err)
        return
    assert o.dims.length >= o.dims.width >= o.dims.height > 0
    assert all(math.isfinite(v) for v in dims(o))


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_pml_error(data: bytes) -> None:
    _check_only_pml_errors(data)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_documents_raise_only_pml_error(data: st.DataObject) -> None:
    base = bytearray(format_pml(SGTIN, 10, 5, 2, unit="cm", accuracy=0.1, multiplier=2.0))
    for _ in range(data.draw(st.integers(1, 8))):
        op = data.draw(st.sampled_from(["flip", "delete", "insert"]))
        i = data.draw(st.integers(0, len(base) - 1))
        if op == "flip":
            base[i] = data.draw(st.integers(0, 255))
        elif op == "delete":
            del base[i]
        else:
            base[i:i] = data.draw(
                st.sampled_from([b"<", b">", b"&", b"<!ENTITY x 'y'>", b"\x00", b"-", b"e9", b'"'])
            )
    _check_only_pml_errors(bytes(base))


xml_text = st.text(
    alphabet=st.characters(blacklist_categories=["Cs"], blacklist_characters="\x00"), max_size=20
)


@settings(max_examples=300)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["LENGTH", "WIDTH", "HEIGHT", "length", "X"]),
            xml_text,
            xml_text,
            st.one_of(st.none(), xml_text),
        ),
        max_size=5,
    )
)
def test_random_vals_raise_only_pml_error(vals: list[tuple[str, str, str, str | None]]) -> None:
    from xml.sax.saxutils import escape, quoteattr

    parts = []
    for label, value, m, unit in vals:
        attrs = f"LABEL={quoteattr(label)} M={quoteattr(m)}" + (
            "" if unit is None else f" UNIT={quoteattr(unit)}"
        )
        parts.append(f"<VAL {attrs}>{escape(value)}</VAL>")
    _check_only_pml_errors(doc(*parts))

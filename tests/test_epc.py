"""EPC validation, normalisation and display decoding (SPEC §8)."""

from __future__ import annotations

import pyepc
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.epc import InvalidEpc, epc_to_tag_urn, epc_to_urn, is_epc, normalize_epc

SGTIN_HEX = "3034257BF7194E4000003039"
SGTIN_URN = "urn:epc:id:sgtin:0614141.812345.12345"
SSCC_HEX = "3114257BF4499602D2000000"
THESIS = "354A57182C246FFFFFFFFFFF"

hex24 = st.text(alphabet="0123456789abcdefABCDEF", min_size=24, max_size=24)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (SGTIN_HEX, SGTIN_HEX),
        (SGTIN_HEX.lower(), SGTIN_HEX),
        ("  3034257bf7194E4000003039\n", SGTIN_HEX),
        (THESIS, THESIS),
        (SGTIN_URN, SGTIN_HEX),
        ("URN:EPC:ID:SGTIN:0614141.812345.12345", SGTIN_HEX),
        ("urn:epc:tag:sgtin-96:1.0614141.812345.12345", SGTIN_HEX),
        ("urn:epc:tag:sgtin-96:3.0614141.812345.12345", "3074257BF7194E4000003039"),
        ("urn:epc:id:sscc:0614141.1234567890", SSCC_HEX),
        ("urn:epc:tag:sscc-96:0.0614141.1234567890", SSCC_HEX),
        ("urn:epc:raw:96.x" + SGTIN_HEX.lower(), SGTIN_HEX),
        ("urn:epc:raw:96.12345", "000000000000000000003039"),
        ("urn:epc:id:sgtin:061414112345.8.0", pyepc.SGTIN("061414112345", "8", "", "0").encode()),
    ],
)
def test_normalize_accepts(text: str, expected: str) -> None:
    assert normalize_epc(text) == expected
    assert is_epc(expected)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "empty"),
        ("   ", "empty"),
        ("3034257BF7194E400000303", "24 hexadecimal digits, got 23"),
        ("3034257BF7194E40000030390", "got 25"),
        ("3034257BF7194E400000303G", "'G'"),
        ("0x3034257BF7194E40000030", "'x'"),
        ("3034 257BF7194E4000003039", "got 25"),
        ("３０34257BF7194E4000003039", "hexadecimal digits only"),
        ("../../etc/passwd", "24 hexadecimal digits"),
        ("urn:epc:id:sgtin:0614141.812345.012345", "leading zeros"),
        ("urn:epc:id:sgtin:0614141.812345.274877906944", "at most 274877906943"),
        ("urn:epc:id:sgtin:0614141.812345.abc", "decimal digits"),
        ("urn:epc:id:sgtin:0614141.81234.1", "must have 6 digits"),
        ("urn:epc:id:sgtin:06141.8123456.1", "6 to 12 digits"),
        ("urn:epc:id:sgtin:0614141.812345", "company prefix, item reference and serial"),
        ("urn:epc:tag:sgtin-96:8.0614141.812345.1", "filter value"),
        ("urn:epc:tag:sgtin-198:1.0614141.812345.A1", "SGTIN-198"),
        ("urn:epc:id:gid:95100000.12345.400", "unsupported EPC URN scheme 'id:gid'"),
        ("urn:epc:id:sscc:0614141.123456789", "must have 10 digits"),
        ("urn:epc:raw:64.x3034257BF7194E40", "96 bits"),
        ("urn:epc:raw:96.x3034", "24 hex digits"),
        ("urn:epc:raw:96." + str(2**96), "below 2**96"),
        ("urn:epc:id", "must look like"),
        ("urn:epc:id:sgtin:0614141.812345.1:extra", "must look like"),
    ],
)
def test_normalize_refuses_with_reason(text: str, reason: str) -> None:
    with pytest.raises(InvalidEpc) as info:
        normalize_epc(text)
    message = str(info.value)
    assert reason in message
    assert "\n" not in message and len(message) < 200


def test_invalid_epc_is_a_value_error_and_non_strings_are_refused() -> None:
    assert issubclass(InvalidEpc, ValueError)
    with pytest.raises(InvalidEpc, match="must be a string"):
        normalize_epc(12345)  # type: ignore[arg-type]


def test_long_junk_is_echoed_short() -> None:
    with pytest.raises(InvalidEpc) as info:
        normalize_epc("A" * 10_000)
    assert len(str(info.value)) < 150


def test_decode_for_display() -> None:
    assert epc_to_urn(SGTIN_HEX) == SGTIN_URN
    assert epc_to_urn(SGTIN_HEX.lower()) == SGTIN_URN
    assert epc_to_urn(SSCC_HEX) == "urn:epc:id:sscc:0614141.1234567890"
    assert epc_to_tag_urn(SGTIN_HEX) == "urn:epc:tag:sgtin-96:1.0614141.812345.12345"
    assert epc_to_tag_urn("3074257BF7194E4000003039") == "urn:epc:tag:sgtin-96:3.0614141.812345.12345"


@pytest.mark.parametrize(
    "epc",
    [
        THESIS,  # GID-96: pyepc does not know header 35
        "000000000000000000000000",
        "FFFFFFFFFFFFFFFFFFFFFFFF",
        "36D4257BF7194E58B266D1A8",  # SGTIN-198 header in 96 bits
        "303C000000000000000000FF",  # SGTIN-96 with partition 7, which does not exist
        "3114257BF4499602D2000001",  # SSCC-96 with its reserved bits set
        "3000FFFFFFFFFFFFFFFFFFFF",  # partition 0, company prefix field beyond 12 digits
    ],
)
def test_undecodable_valid_epcs_have_no_urn(epc: str) -> None:
    assert normalize_epc(epc) == epc
    assert epc_to_urn(epc) is None
    assert epc_to_tag_urn(epc) is None


def test_decode_raises_only_for_non_epcs() -> None:
    with pytest.raises(InvalidEpc):
        epc_to_urn("not an epc")


@settings(max_examples=300)
@given(hex24)
def test_any_hex_normalises_to_upper_and_decoding_never_raises(text: str) -> None:
    epc = normalize_epc(text)
    assert epc == text.upper() and is_epc(epc)
    urn = epc_to_urn(epc)
    tag = epc_to_tag_urn(epc)
    assert (urn is None) == (tag is None)
    if tag is not None:
        assert urn is not None and urn.startswith("urn:epc:id:")
        # The tag URN keeps the filter value, so it comes back to the same 24 digits.
        assert normalize_epc(tag) == epc


@settings(max_examples=300)
@given(
    st.sampled_from(["30", "31", "35", "36"]), st.text(alphabet="0123456789ABCDEF", min_size=22, max_size=22)
)
def test_decodable_headers_round_trip(header: str, rest: str) -> None:
    epc = header + rest
    tag = epc_to_tag_urn(epc)
    if tag is not None:
        assert normalize_epc(tag) == epc
        assert epc_to_urn(epc) == pyepc.decode(epc).pure_identity_uri


@settings(max_examples=200)
@given(
    company_digits=st.integers(6, 12),
    data=st.data(),
    serial=st.integers(0, 2**38 - 1),
    filter_value=st.integers(0, 7),
)
def test_sgtin_urns_round_trip(
    company_digits: int, data: st.DataObject, serial: int, filter_value: int
) -> None:
    company = data.draw(st.text(alphabet="0123456789", min_size=company_digits, max_size=company_digits))
    item = data.draw(
        st.text(alphabet="0123456789", min_size=13 - company_digits, max_size=13 - company_digits)
    )
    pure = f"urn:epc:id:sgtin:{company}.{item}.{serial}"
    epc = normalize_epc(pure)
    assert epc_to_urn(epc) == pure
    tag = f"urn:epc:tag:sgtin-96:{filter_value}.{company}.{item}.{serial}"
    assert epc_to_tag_urn(normalize_epc(tag)) == tag


@settings(max_examples=100)
@given(company_digits=st.integers(6, 12), data=st.data())
def test_sscc_urns_round_trip(company_digits: int, data: st.DataObject) -> None:
    company = data.draw(st.text(alphabet="0123456789", min_size=company_digits, max_size=company_digits))
    ref = data.draw(
        st.text(alphabet="0123456789", min_size=17 - company_digits, max_size=17 - company_digits)
    )
    pure = f"urn:epc:id:sscc:{company}.{ref}"
    assert epc_to_urn(normalize_epc(pure)) == pure


@settings(max_examples=500)
@given(
    st.one_of(
        st.text(),
        st.text(alphabet="0123456789abcdefABCDEFxX:.urnepcidtagsgtinsscc-96 ", max_size=60),
        st.builds(lambda s: "urn:epc:" + s, st.text(max_size=60)),
        st.builds(lambda s: "urn:epc:id:sgtin:" + s, st.text(alphabet="0123456789.", max_size=30)),
        st.builds(lambda s: "urn:epc:tag:sscc-96:" + s, st.text(alphabet="0123456789.", max_size=30)),
        st.builds(lambda s: "urn:epc:raw:96." + s, st.text(alphabet="0123456789abcdefx", max_size=40)),
    )
)
def test_junk_raises_only_invalid_epc(text: str) -> None:
    try:
        epc = normalize_epc(text)
    except InvalidEpc as exc:
        assert "\n" not in str(exc)
        return
    # Whatever got through is a canonical EPC, safe for a URL or a file name.
    assert is_epc(epc)
    epc_to_urn(epc)

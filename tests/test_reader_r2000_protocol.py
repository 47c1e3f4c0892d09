"""R2000 sans-I/O parser and frame builders: SPEC §9 vectors, resync, random splits and garbage."""

from __future__ import annotations

import itertools

from hypothesis import example, given, settings
from hypothesis import strategies as st

from drivers.readers.r2000 import protocol as p

SPEC_INVENTORY = bytes.fromhex("A0 04 01 89 01 D1")
SPEC_TAG = bytes.fromhex("A0 13 01 89 1C 30 00 30 34 25 7B F7 19 4E 40 00 00 30 39 55 17")
SPEC_EPC = "3034257BF7194E4000003039"


def test_spec_inventory_command():
    assert p.inventory_command(1, 1) == SPEC_INVENTORY
    assert sum(SPEC_INVENTORY) % 256 == 0


def test_spec_tag_frame_decodes():
    frames = p.R2000Parser().feed(SPEC_TAG)
    assert len(frames) == 1
    tag = p.decode(frames[0])
    assert isinstance(tag, p.TagFrame)
    assert tag.epc == SPEC_EPC
    assert tag.antenna == 0
    assert tag.rssi_dbm == -44
    assert ((tag.pc >> 11) & 0x1F) * 2 == 12


def test_tag_frame_builder_reproduces_spec_vector():
    assert p.tag_frame(1, SPEC_EPC, 0, -44, freq=7) == SPEC_TAG


def test_round_end_and_error_frames():
    end = p.round_end_frame(1, 2, read_rate=30, total_reads=3)
    assert end[1] == p.ROUND_END_LEN and len(end) == p.ROUND_END_LEN + 2
    (frame,) = p.R2000Parser().feed(end)
    assert p.decode(frame) == p.RoundEnd(antenna=2, read_rate=30, total_reads=3)
    for code in (p.SUCCESS, p.FAIL, p.ANTENNA_MISSING, p.INVENTORY_ERROR, p.NO_TAG):
        raw = p.error_frame(1, p.CMD_INVENTORY, code)
        assert raw[1] == p.ERROR_LEN
        (frame,) = p.R2000Parser().feed(raw)
        reply = p.decode(frame)
        assert isinstance(reply, p.ErrorCode) and reply.code == code
    assert p.ErrorCode(0x89, 0x22).name == "antenna missing"


def test_antenna_bits_and_other_epc_lengths():
    raw = p.tag_frame(1, "E28011606000020A" * 2, 3, -70)  # 128-bit: not 96, still a tag frame
    tag = p.decode(p.R2000Parser().feed(raw)[0])
    assert isinstance(tag, p.TagFrame) and tag.epc == "E28011606000020A" * 2 and tag.antenna == 3


def test_byte_at_a_time():
    parser = p.R2000Parser()
    stream = SPEC_TAG + p.round_end_frame(1, 0, 10, 1)
    out = []
    for b in stream:
        out += parser.feed(bytes([b]))
    assert [f.to_bytes() for f in out] == [SPEC_TAG, p.round_end_frame(1, 0, 10, 1)]
    assert parser.pending == 0
    assert parser.checksum_errors == 0 and parser.garbage_runs == 0


def test_bad_checksum_is_dropped_and_counted_and_next_frame_found():
    bad = bytearray(SPEC_TAG)
    bad[-1] ^= 0xFF
    parser = p.R2000Parser()
    frames = parser.feed(bytes(bad) + SPEC_TAG)
    assert [f.to_bytes() for f in frames] == [SPEC_TAG]
    assert parser.checksum_errors == 1
    assert parser.garbage_runs == 0  # the bad frame's bytes are not also counted as garbage


def test_garbage_between_frames_counted_as_runs():
    parser = p.R2000Parser()
    frames = parser.feed(b"\x01\x02\x03" + SPEC_TAG + b"\xff\xfe" + SPEC_TAG)
    assert len(frames) == 2
    assert parser.garbage_runs == 2 and parser.garbage_bytes == 5
    # one run split across two feeds is still one run
    parser = p.R2000Parser()
    parser.feed(b"\x01\x02")
    parser.feed(b"\x03" + SPEC_TAG)
    assert parser.garbage_runs == 1 and parser.garbage_bytes == 3


def test_frame_starting_inside_a_bad_frame_is_found():
    # A head byte with a length that swallows the real frame: the checksum fails, and the real
    # frame, which starts inside the bad one, is still parsed.
    parser = p.R2000Parser()
    frames = parser.feed(b"\xa0\x10\x01" + SPEC_TAG + bytes(20))
    assert [f.to_bytes() for f in frames] == [SPEC_TAG]


def test_short_length_byte_is_garbage():
    parser = p.R2000Parser()
    frames = parser.feed(b"\xa0\x01" + SPEC_TAG)
    assert [f.to_bytes() for f in frames] == [SPEC_TAG]
    assert parser.garbage_runs == 1


def test_resync_releases_frames_held_behind_a_false_head():
    parser = p.R2000Parser()
    end = p.round_end_frame(1, 0, 10, 1)
    # 0xA0 0xF0 announces a 242-byte frame: the real frames wait behind it
    assert parser.feed(b"\xa0\xf0" + SPEC_TAG + end) == []
    frames = parser.resync()
    assert [f.to_bytes() for f in frames] == [SPEC_TAG, end]
    assert parser.pending == 0


def test_resync_keeps_a_genuinely_partial_frame():
    parser = p.R2000Parser()
    assert parser.feed(SPEC_TAG[:10]) == []
    assert parser.resync() == []
    assert [f.to_bytes() for f in parser.feed(SPEC_TAG[10:])] == [SPEC_TAG]


def test_buffer_is_bounded_under_noise():
    parser = p.R2000Parser()
    noise = bytes((i * 7919) & 0xFF for i in range(100_000))
    parser.feed(noise)
    assert parser.pending <= 256


# Property tests ------------------------------------------------------------------------------------

epcs = st.binary(min_size=12, max_size=12).map(lambda b: b.hex().upper())
tag_frames = st.builds(
    p.tag_frame,
    address=st.integers(0, 255),
    epc=epcs,
    antenna0=st.integers(0, 3),
    rssi_dbm=st.integers(-128, -2),
    freq=st.integers(0, 63),
)
any_frames = st.one_of(
    tag_frames,
    st.builds(
        p.round_end_frame,
        st.integers(0, 255),
        st.integers(0, 3),
        st.integers(0, 0xFFFF),
        st.integers(0, 2**32 - 1),
    ),
    st.builds(p.error_frame, st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
    st.builds(
        p.build_frame,
        st.integers(0, 255),
        st.integers(0, 255),
        st.binary(max_size=p.MIN_LEN + 0xFF - 2 * p.MIN_LEN),
    ),
)
# Garbage without a head byte: every frame must come out exactly. (Noise holding 0xA0 can form a
# false frame that passes the 8-bit checksum one time in 256; that case is tested for safety only.)
plain_garbage = st.binary(max_size=40).map(lambda b: b.replace(b"\xa0", b"\x55"))


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges)]


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(any_frames, max_size=12), cuts=st.lists(st.integers(0, 10_000), max_size=30))
def test_roundtrip_with_random_splits(frames, cuts):
    stream = b"".join(frames)
    parser = p.R2000Parser()
    out = []
    for chunk in _chunks(stream, cuts):
        out += parser.feed(chunk)
    assert [f.to_bytes() for f in out] == frames
    assert parser.checksum_errors == 0 and parser.garbage_bytes == 0 and parser.pending == 0


@settings(max_examples=300, deadline=None)
@given(
    items=st.lists(st.tuples(plain_garbage, tag_frames), max_size=10),
    cuts=st.lists(st.integers(0, 10_000), max_size=30),
)
def test_roundtrip_with_garbage_between_frames(items, cuts):
    stream = b"".join(g + f for g, f in items)
    parser = p.R2000Parser()
    out = []
    for chunk in _chunks(stream, cuts):
        out += parser.feed(chunk)
    assert [f.to_bytes() for f in out] == [f for _, f in items]
    assert parser.garbage_bytes == sum(len(g) for g, _ in items)


def _corrupt_check(frame: bytes, delta: int) -> bytes:
    return frame[:-1] + bytes(((frame[-1] + delta) & 0xFF,))


def _head_free(frame: bytes) -> bytes:
    """`frame` with 0xA0 kept out of Addr..Data (check byte recomputed)."""
    body = frame[:2] + frame[2:-1].replace(b"\xa0", b"\x55")
    return body + bytes((p.checksum(body),))


# The flaky example from issue 15: a check byte of 0x9F corrupted by +1 reads 0xA0, a head byte
# whose Len is the next frame's head (0xA0: a 162-byte frame). The parser used to count that
# probe as a second bad frame (and, when its 162 bytes happened to sum to 0, returned it as a
# frame that swallowed the eight real ones after it).
_F1 = bytes.fromhex("a01301891c30000000000000000000000000894f9f")
_FOLLOWING = [p.tag_frame(1, f"{k:024X}", 0, -50) for k in range(1, 9)]


def test_corrupted_check_byte_equal_to_head_is_one_bad_frame():
    stream = _corrupt_check(_F1, 1) + b"".join(_FOLLOWING)
    assert stream[20] == p.HEAD and sum(stream[20:182]) % 256  # the probe fails its checksum
    parser = p.R2000Parser()
    assert [f.to_bytes() for f in parser.feed(stream)] == _FOLLOWING
    assert parser.checksum_errors == 1 and parser.garbage_bytes == 0 and parser.pending == 0


def test_corrupted_check_byte_equal_to_head_does_not_invent_a_frame():
    following = [*_FOLLOWING[:7], p.tag_frame(1, "D7" + "0" * 22, 0, -50)]
    stream = _corrupt_check(_F1, 1) + b"".join(following)
    assert sum(stream[20:182]) % 256 == 0  # the probe would pass the 8-bit checksum
    parser = p.R2000Parser()
    out = []
    for b in stream:  # byte at a time: the probe is judged before the frame after it is complete
        out += parser.feed(bytes([b]))
    assert [f.to_bytes() for f in out] == following
    assert parser.checksum_errors == 1


def test_two_corrupted_frames_in_a_row_are_two_bad_frames():
    second = _corrupt_check(_FOLLOWING[0], 5)
    parser = p.R2000Parser()
    frames = parser.feed(_corrupt_check(_F1, 1) + second + b"".join(_FOLLOWING[1:]))
    assert [f.to_bytes() for f in frames] == _FOLLOWING[1:]
    assert parser.checksum_errors == 2


@settings(max_examples=200, deadline=None)
@given(
    items=st.lists(st.tuples(tag_frames, st.sampled_from([0, 0, 1, 0x55, "head"])), max_size=10),
    cuts=st.lists(st.integers(0, 10_000), max_size=20),
)
@example(items=[(_F1, 1), *((f, 0) for f in _FOLLOWING)], cuts=[])
@example(items=[(_F1, 1), (_FOLLOWING[0], 5), *((f, 0) for f in _FOLLOWING[1:])], cuts=[7, 30])
def test_corrupted_frames_are_dropped_the_rest_recovered(items, cuts):
    # Corrupt the check byte of some frames (0: intact; "head": the check byte becomes 0xA0, the
    # case of issue 15). Head bytes stay out of Addr..Data: a head byte inside a dropped frame's
    # payload can, one time in 256, assemble a false frame that passes the 8-bit checksum; that is
    # the protocol's limit and is tested for safety only (plain_garbage).
    stream = b""
    good = []
    for frame, corruption in items:
        frame = _head_free(frame)
        if corruption == "head":
            stream += frame[:-1] + b"\xa0" if frame[-1] != p.HEAD else _corrupt_check(frame, 1)
        elif corruption:
            stream += _corrupt_check(frame, corruption)
        else:
            stream += frame
            good.append(frame)
    parser = p.R2000Parser()
    out = []
    for chunk in _chunks(stream, cuts):
        out += parser.feed(chunk)
    # The driver calls resync() when the line goes quiet; here nothing is held behind a false head.
    assert parser.resync() == []
    assert [f.to_bytes() for f in out] == good
    # Each bad frame is counted exactly once: a head byte met inside it is a probe, not a frame.
    assert parser.checksum_errors == sum(1 for _, c in items if c)
    assert parser.garbage_bytes == 0


@settings(max_examples=200, deadline=None)
@given(noise=st.binary(max_size=2000), cuts=st.lists(st.integers(0, 10_000), max_size=30))
def test_arbitrary_noise_never_breaks_the_parser(noise, cuts):
    parser = p.R2000Parser()
    for chunk in _chunks(noise + SPEC_TAG * 2, cuts):
        for frame in parser.feed(chunk):
            assert sum(frame.to_bytes()) % 256 == 0
        assert parser.pending <= 257
    parser.resync()
    assert parser.pending <= 257

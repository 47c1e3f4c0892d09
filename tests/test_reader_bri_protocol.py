"""BRI sans-I/O parser: SPEC §9 lines, prompts, noise, splits, bounded lines."""

from __future__ import annotations

import itertools

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.readers.bri import protocol as p

EPC = "3034257BF7194E4000003039"


def test_spec_read_reply():
    events = p.BriParser().feed(b"H3034257BF7194E4000003039 1\r\nH3034257BF7194E4000003040 2\r\nOK>\r\n")
    assert events == [
        p.TagLine(EPC, 1),
        p.TagLine("3034257BF7194E4000003040", 2),
        p.Prompt(),
    ]


def test_notag_then_prompt():
    assert p.BriParser().feed(b"NOTAG\r\nOK>\r\n") == [p.NoTag(), p.Prompt()]


def test_prompt_without_line_end_is_recognised_at_once():
    parser = p.BriParser()
    assert parser.feed(b"NOTAG\r\nOK>") == [p.NoTag(), p.Prompt()]
    assert parser.feed(b"\r\n") == []  # the line end that may follow is not a second prompt
    assert parser.feed(b"OK") == []
    assert parser.feed(b">") == [p.Prompt()]


def test_error_lines_and_events():
    events = p.BriParser().feed(
        b"ERR unknown command\r\nRDERR\r\nCKERR\r\n"
        b"EVT:TAG H3034257BF7194E4000003039 1\r\nEVT:ANTENNA FAULT 2\r\n"
    )
    assert events == [
        p.ErrorLine("ERR unknown command"),
        p.ErrorLine("RDERR"),
        p.ErrorLine("CKERR"),
        p.TagLine(EPC, 1, event=True),
        p.EventLine("ANTENNA FAULT 2"),
    ]
    assert [e.code for e in events[:3] if isinstance(e, p.ErrorLine)] == ["ERR", "RDERR", "CKERR"]


def test_lower_case_hex_is_upper_cased_and_lf_cr_crlf_all_end_lines():
    parser = p.BriParser()
    assert parser.feed(b"h3034257bf7194e4000003039 1\n") == [p.OtherLine("h3034257bf7194e4000003039 1")]
    assert parser.feed(b"H3034257bf7194e4000003039 1\rNOTAG\nOK>\r\n") == [
        p.TagLine(EPC, 1),
        p.NoTag(),
        p.Prompt(),
    ]


def test_tag_without_antenna_and_odd_hex():
    assert p.classify("H3034257BF7194E4000003039") == p.TagLine(EPC, None)
    assert p.classify("H123 1") == p.OtherLine("H123 1")


def test_noise_between_lines_is_dropped_and_counted():
    parser = p.BriParser()
    events = parser.feed(b"\x00\xffH3034257BF7194E4000003039 1\r\n\x1bOK>\x07\r\n")
    assert events == [p.TagLine(EPC, 1), p.Prompt()]
    assert parser.garbage_runs == 3 and parser.garbage_bytes == 4
    assert parser.noisy_lines == 0


def test_a_line_with_noise_inside_is_dropped_not_spliced():
    # Noise may have replaced characters: "…4E40\x80\x8000003039" spliced would be a 22-digit EPC
    # the reader never sent. Found by fuzz/fuzz_bri.py; the line used to come out as a tag.
    parser = p.BriParser()
    events = parser.feed(
        b"H3034257BF7194E40\x80\x8000003039 1\r\nH3034257BF7194E4000003039 1\r\nO\x00K>\r\nOK>"
    )
    assert events == [p.TagLine(EPC, 1), p.Prompt()]
    assert parser.noisy_lines == 2 and parser.garbage_runs == 2 and parser.garbage_bytes == 3


def test_over_long_line_is_dropped_and_buffer_bounded():
    parser = p.BriParser()
    for _ in range(100):
        assert parser.feed(b"X" * 100) == []
        assert parser.pending <= p.MAX_LINE
    assert parser.feed(b"tail of the long line\r\nNOTAG\r\nOK>\r\n") == [p.NoTag(), p.Prompt()]
    assert parser.long_lines >= 1


def test_command_parser():
    cp = p.BriCommandParser()
    assert cp.feed(b"ATTRIB ANTS=1,2\r") == ["ATTRIB ANTS=1,2"]
    assert cp.feed(b"\nREAD TAG") == []
    assert cp.feed(b"ID ANTENNA\r\n") == ["READ TAGID ANTENNA"]


def test_builders():
    assert p.tag_line(EPC.lower(), 2) == b"H3034257BF7194E4000003039 2\r\n"
    assert p.reply(["NOTAG"]) == b"NOTAG\r\nOK>\r\n"
    assert p.command(p.READ_COMMAND) == b"READ TAGID ANTENNA\r\n"


# Property tests ------------------------------------------------------------------------------------

hex_epcs = st.binary(min_size=12, max_size=12).map(lambda b: b.hex().upper())
reply_events = st.lists(
    st.one_of(
        st.builds(p.TagLine, hex_epcs, st.integers(1, 4)),
        st.just(p.NoTag()),
        st.sampled_from([p.ErrorLine("ERR"), p.ErrorLine("RDERR x"), p.ErrorLine("CKERR")]),
        st.builds(lambda a: p.EventLine(f"ANTENNA FAULT {a}"), st.integers(1, 4)),
    ),
    max_size=10,
)
noise = st.binary(max_size=12).map(lambda b: bytes(c for c in b if c >= 0x80 or c in b"\x00\x01\x07\x1b"))
line_ends = st.sampled_from([b"\r\n", b"\n", b"\r"])


def render(ev) -> bytes:
    if isinstance(ev, p.TagLine):
        return f"H{ev.epc} {ev.antenna}".encode()
    if isinstance(ev, p.NoTag):
        return b"NOTAG"
    if isinstance(ev, p.ErrorLine):
        return ev.text.encode()
    return f"EVT:{ev.text}".encode()


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges)]


@settings(max_examples=300, deadline=None)
@given(
    replies=st.lists(reply_events, max_size=5),
    ends=st.lists(line_ends, min_size=1, max_size=3),
    noises=st.lists(noise, min_size=1, max_size=5),
    cuts=st.lists(st.integers(0, 10_000), max_size=30),
)
def test_roundtrip_with_random_splits_and_noise(replies, ends, noises, cuts):
    stream = b""
    expected: list[p.BriEvent] = []
    k = 0
    for reply in replies:
        for ev in [*reply, p.Prompt()]:
            raw = render(ev) if not isinstance(ev, p.Prompt) else b"OK>"
            # noise may fall anywhere: between lines it is dropped, inside one it drops the line
            # (after a complete prompt it is between lines)
            cut = k % (len(raw) + 1)
            junk = noises[k % len(noises)]
            stream += raw[:cut] + junk + raw[cut:] + ends[k % len(ends)]
            if not junk or cut == 0 or (isinstance(ev, p.Prompt) and cut == len(raw)):
                expected.append(ev)
            k += 1
    parser = p.BriParser()
    out: list[p.BriEvent] = []
    for chunk in _chunks(stream, cuts):
        out += parser.feed(chunk)
    assert out == expected
    assert parser.pending == 0


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 10_000), max_size=30))
def test_arbitrary_bytes_never_break_the_parser(data, cuts):
    parser = p.BriParser()
    for chunk in _chunks(data, cuts):
        parser.feed(chunk)
        assert parser.pending <= p.MAX_LINE

"""PresenceTracker on a fake clock (SPEC §10): N reads within T, lost timeout, no flapping."""

from __future__ import annotations

import random

import pytest

from app.presence import PresenceEvent, PresenceTracker
from drivers.readers.base import TagRead

A = "3034257BF7194E4000003039"
B = "3034257BF7194E4000003040"


class Clock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def read(epc: str, t: float, antenna: int = 1, rssi: float | None = -50.0) -> TagRead:
    return TagRead(epc, antenna, rssi, t)


def kinds(events: list[PresenceEvent]) -> list[tuple[str, str, int]]:
    return [(e.kind, e.epc, e.antenna) for e in events]


def test_arrives_after_n_reads_within_the_window():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=3, window_s=1.0, lost_timeout_s=2.0, clock=clock)
    assert tr.update([read(A, 100.0)]) == []
    clock.t = 100.4
    assert tr.update([read(A, 100.4)]) == []
    clock.t = 100.9
    events = tr.update([read(A, 100.9, rssi=-41.0)])
    assert events == [PresenceEvent("arrived", A, 1, 100.9)]
    (p,) = tr.present()
    assert (p.epc, p.antenna, p.since, p.last_rssi_dbm, p.reads) == (A, 1, 100.9, -41.0, 3)
    assert tr.is_present(A) and tr.is_present(A, 1) and not tr.is_present(A, 2)


def test_reads_spread_wider_than_the_window_do_not_arrive():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=2, window_s=0.5, lost_timeout_s=2.0, clock=clock)
    for i in range(5):
        clock.t = 100.0 + i * 0.6
        assert tr.update([read(A, clock.t)]) == []
    assert tr.present() == []
    clock.t += 0.3
    assert kinds(tr.update([read(A, clock.t)])) == [("arrived", A, 1)]


def test_single_read_arrives_when_n_is_one_and_several_reads_in_one_round_count():
    clock = Clock()
    assert kinds(PresenceTracker(reads_to_arrive=1, clock=clock).update([read(A, 100.0)])) == [
        ("arrived", A, 1)
    ]
    tr = PresenceTracker(reads_to_arrive=2, clock=clock)
    assert kinds(tr.update([read(A, 100.0), read(A, 100.0)])) == [("arrived", A, 1)]


def test_departs_after_the_lost_timeout_not_before():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=2, window_s=1.0, lost_timeout_s=2.0, clock=clock)
    tr.update([read(A, 100.0), read(A, 100.1)])
    clock.t = 102.0
    assert tr.expire() == []
    clock.t = 102.1
    assert tr.expire() == [PresenceEvent("departed", A, 1, 102.1)]
    assert tr.present() == []
    assert tr.expire() == []  # once


def test_update_also_reports_due_departures():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=1, lost_timeout_s=1.0, clock=clock)
    tr.update([read(A, 100.0)])
    clock.t = 101.5
    assert kinds(tr.update([read(B, 101.5)])) == [("arrived", B, 1), ("departed", A, 1)]


def test_per_antenna_presence():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=1, lost_timeout_s=1.0, clock=clock)
    assert kinds(tr.update([read(A, 100.0, 1), read(A, 100.0, 2)])) == [("arrived", A, 1), ("arrived", A, 2)]
    clock.t = 100.8
    tr.update([read(A, 100.8, 2)])
    clock.t = 101.2
    assert kinds(tr.expire()) == [("departed", A, 1)]
    assert [(p.epc, p.antenna) for p in tr.present()] == [(A, 2)]


def test_flaky_tag_never_departs_and_rearrives():
    """A tag missed on 40 % of rounds (never more than 4 in a row: gaps < lost timeout) stays present."""
    clock = Clock()
    poll = 0.1
    tr = PresenceTracker(reads_to_arrive=2, window_s=1.0, lost_timeout_s=0.6, clock=clock)
    rng = random.Random(3)
    events: list[PresenceEvent] = []
    misses_in_row = 0
    for _ in range(2000):
        clock.t += poll
        missed = rng.random() < 0.4 and misses_in_row < 4
        misses_in_row = misses_in_row + 1 if missed else 0
        events += tr.update([] if missed else [read(A, clock.t)])
    assert kinds(events) == [("arrived", A, 1)]


def test_departed_tag_must_earn_its_arrival_again():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=2, window_s=1.0, lost_timeout_s=1.0, clock=clock)
    tr.update([read(A, 100.0), read(A, 100.1)])
    clock.t = 101.2
    assert kinds(tr.expire()) == [("departed", A, 1)]
    assert tr.update([read(A, 101.2)]) == []  # one read is not enough after a departure
    clock.t = 101.3
    assert kinds(tr.update([read(A, 101.3)])) == [("arrived", A, 1)]


def test_late_reads_are_ignored_and_candidates_forgotten():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=3, window_s=0.5, lost_timeout_s=1.0, clock=clock)
    tr.update([read(A, 100.0), read(A, 100.2)])
    assert tr.update([read(A, 99.0)]) == []  # older than the newest: neither counts nor refreshes
    clock.t = 101.0
    assert tr.expire() == []
    assert tr._tracks == {}  # the candidate whose reads left the window is gone: bounded memory


def test_reads_without_rssi_keep_the_last_known():
    clock = Clock()
    tr = PresenceTracker(reads_to_arrive=1, clock=clock)
    tr.update([read(A, 100.0, rssi=-40.0)])
    tr.update([read(A, 100.1, rssi=None)])
    assert tr.present()[0].last_rssi_dbm == -40.0
    assert tr.present()[0].reads == 2


def test_bad_settings():
    with pytest.raises(ValueError):
        PresenceTracker(reads_to_arrive=0)
    with pytest.raises(ValueError):
        PresenceTracker(lost_timeout_s=0)

"""The simulated RF field: which tags a simulated reader sees, on which antenna, how well.

Antennas are 1-based, as everywhere in `drivers.readers`. A tag can sit on several antennas at
once (one entry per (EPC, antenna)). Each inventory round a tag is missed with its own
probability, so tests and the demo can model flaky reads. Safe to change from other threads
while a simulator runs (the demo's control code, a test).
"""

from __future__ import annotations

import random
import re
import threading
from collections.abc import Iterable
from dataclasses import dataclass

_HEX = re.compile(r"(?:[0-9A-Fa-f]{4}){1,31}")  # whole 16-bit words, as the PC word counts them


@dataclass(frozen=True, slots=True)
class SimTag:
    epc: str  # upper-case hex
    antenna: int  # 1-based
    rssi_dbm: float = -50.0
    miss_probability: float = 0.0


class TagField:
    def __init__(self, seed: int | None = None) -> None:
        self._tags: dict[tuple[str, int], SimTag] = {}
        self._lock = threading.Lock()
        self._rng = random.Random(seed)
        self.version = 0  # bumped on every change, for observers that poll

    def put(
        self, epc: str, antenna: int = 1, rssi_dbm: float = -50.0, miss_probability: float = 0.0
    ) -> SimTag:
        """Place (or update) a tag on an antenna. EPCs are hex of whole words (96-bit: 24 digits)."""
        if not _HEX.fullmatch(epc):
            raise ValueError(f"EPC must be hex digits in groups of 4 (a 96-bit EPC is 24), got {epc!r}")
        if not 1 <= antenna <= 255:
            raise ValueError(f"antenna is 1-based, got {antenna}")
        if not 0.0 <= miss_probability <= 1.0:
            raise ValueError(f"miss probability must be within 0..1, got {miss_probability}")
        if not -128.0 <= rssi_dbm <= 0.0:
            raise ValueError(f"RSSI must be within -128..0 dBm, got {rssi_dbm}")
        tag = SimTag(epc.upper(), antenna, float(rssi_dbm), float(miss_probability))
        with self._lock:
            self._tags[(tag.epc, antenna)] = tag
            self.version += 1
        return tag

    def remove(self, epc: str, antenna: int | None = None) -> int:
        """Take a tag off one antenna, or off all of them; returns how many entries went."""
        epc = epc.upper()
        with self._lock:
            keys = [k for k in self._tags if k[0] == epc and (antenna is None or k[1] == antenna)]
            for k in keys:
                del self._tags[k]
            if keys:
                self.version += 1
        return len(keys)

    def clear(self) -> None:
        with self._lock:
            self._tags.clear()
            self.version += 1

    def tags(self) -> list[SimTag]:
        with self._lock:
            return list(self._tags.values())

    def sample(self, antennas: Iterable[int]) -> list[SimTag]:
        """One inventory round on `antennas`: the tags there, less this round's misses."""
        wanted = set(antennas)
        with self._lock:
            return [
                t
                for t in self._tags.values()
                if t.antenna in wanted
                and not (t.miss_probability and self._rng.random() < t.miss_probability)
            ]

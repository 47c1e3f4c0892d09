"""Which pattern in a frame is which EPC's box, on a shelf of many boxes (SPEC §12): a pure decision.

Fed with presence events (`arrived`, `departed`, per antenna), each EPC's dimensions (from its PML)
and, once per decision round, the patterns the pose core found in one frame (each with the index of
the box dimensions it fits); returns one decision per present EPC: `pose` (this pattern), `ambiguous`
(these candidate patterns, no guess) or `not_in_view` (no pattern of its dimensions is free for it).

The rules, strongest cue first, applied per *size group* (the present EPCs of equal dimensions and
the patterns that may be a box of those dimensions: the sizes the frame's readings allow each
pattern, `app.pose.assign.possible_sizes`, or its likeliest size alone). A pattern that two present
sizes may own (the covered base of a stack fits its top box's pattern too) is a candidate in both
groups and no rule gives it away; while one is in a group, only continuity decides there:

1. **dimensions**: one EPC of a size and one pattern of that size belong together.
2. **continuity**: a pattern where an EPC's last pose was (same side up, within `continuity_distance`
   and `continuity_deg`) keeps that EPC, when no other track claims it. A departed EPC's track stays
   as a *ghost* while its pattern is still seen there (a box carried off after its tag went silent):
   the ghost claims that pattern, so it is given to nobody else.
3. **arrival / move** (elimination): after continuity, one EPC left and one pattern left belong
   together: a new EPC and a new pattern (arrival), or an EPC whose box is no longer where it was and
   one pattern nobody claims (a move).
4. **antenna zones**: an EPC read only on antennas with zones can only be a pattern inside one of
   those zones (polygons on the surface); an EPC with a single such candidate, which is no other
   EPC's candidate, takes it. Repeated until nothing changes.

Whatever is left: no pattern left for the EPC → `not_in_view`; else `ambiguous` with every pattern
that is still possible for it. A later round decides it when the situation changes (a departure
leaves one box of the size, a box moves into a zone, a pattern disappears).

Limits (docs/service.md has the table): two boxes of one size that arrive together on antennas
without zones stay ambiguous until one leaves; a box hidden while another of its size is put where
it was is taken for it (continuity cannot tell them apart); an untagged box of a present size
takes part in the elimination as if it were the tagged one's candidate (it makes a lone EPC
ambiguous, never wrongly posed, unless the tagged box itself is hidden).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from app.pose.dims import Dims

Point = tuple[float, float]
Polygon = Sequence[Point]
DecisionKind = Literal["pose", "ambiguous", "not_in_view"]
Rule = Literal["dimensions", "continuity", "arrival", "moved", "zone"]


class _Coordinates(Protocol):
    """x, y (and z) by index: a sequence of floats or a numpy vector."""

    def __getitem__(self, index: int, /) -> Any: ...


class PatternLike(Protocol):
    """What the policy reads of one pose-core detection (`app.pose.estimate.Detection`)."""

    side: int
    dims_index: int
    phi_deg: float

    @property
    def P(self) -> _Coordinates: ...


# Pattern i of a frame as a box of these dimensions would be reported (see `ShelfPolicy.decide`).
View = Callable[[int, Dims], PatternLike]


@dataclass(frozen=True)
class Track:
    """Where an EPC's box was last posed: centre on the surface, side up, read direction."""

    x: float
    y: float
    side: int
    phi_deg: float
    size: tuple[float, float, float]  # size_key of the box's dimensions


@dataclass(frozen=True)
class Decision:
    epc: str
    kind: DecisionKind
    pattern: int | None = None  # index into the round's patterns, for `pose`
    candidates: tuple[int, ...] = ()  # indices, for `ambiguous`
    rule: Rule | None = None  # what decided a `pose`
    detail: str = ""


def size_key(dims: Dims) -> tuple[float, float, float]:
    """Dimensions as a hashable key; equal to 1/1000 of a unit counts as one size (one SKU)."""
    return (round(dims.length, 3), round(dims.width, 3), round(dims.height, 3))


def point_in_polygon(x: float, y: float, polygon: Polygon) -> bool:
    """Even-odd rule; a point on an edge may fall either way (zones should not be drawn edge to edge
    through a box's centre)."""
    inside = False
    n = len(polygon)
    for i in range(n):
        x1, y1 = polygon[i]
        x2, y2 = polygon[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < xc:
                inside = not inside
    return inside


def _angle_between(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@dataclass
class _Epc:
    antennas: set[int] = field(default_factory=set)
    dims: Dims | None = None


class ShelfPolicy:
    """The state of the shelf as far as assignment needs it; see the module's docstring."""

    def __init__(
        self,
        *,
        continuity_distance: float = 5.0,
        continuity_deg: float = 5.0,
        zones: Mapping[int, Sequence[Polygon]] | None = None,
    ) -> None:
        if continuity_distance <= 0 or continuity_deg <= 0:
            raise ValueError("continuity tolerances must be > 0")
        self.continuity_distance = continuity_distance
        self.continuity_deg = continuity_deg
        self.zones: dict[int, list[list[Point]]] = {}
        for antenna, polygons in (zones or {}).items():
            checked = [[(float(x), float(y)) for x, y in poly] for poly in polygons]
            if any(len(p) < 3 for p in checked):
                raise ValueError(f"antenna {antenna}: a zone needs at least 3 corners")
            self.zones[int(antenna)] = checked
        self._epcs: dict[str, _Epc] = {}
        self.tracks: dict[str, Track] = {}
        self.ghosts: dict[str, Track] = {}  # departed EPCs whose box may still be in view
        self.max_ghosts = 256

    # -- events ---------------------------------------------------------------------------------------

    def arrived(self, epc: str, antenna: int) -> None:
        """A presence arrival of `epc` on `antenna` (again on another antenna: only adds the antenna)."""
        state = self._epcs.get(epc)
        if state is None:
            state = self._epcs[epc] = _Epc()
            ghost = self.ghosts.pop(epc, None)
            if ghost is not None:  # back before its box was gone: it is where it was
                self.tracks[epc] = ghost
        state.antennas.add(antenna)

    def departed(self, epc: str, antenna: int | None = None) -> bool:
        """A departure from one antenna (None: from all); True when the EPC has left the field."""
        state = self._epcs.get(epc)
        if state is None:
            return False
        if antenna is not None:
            state.antennas.discard(antenna)
            if state.antennas:
                return False
        del self._epcs[epc]
        track = self.tracks.pop(epc, None)
        if track is not None:
            self.ghosts[epc] = track  # it takes its track with it; the ghost keeps its pattern claimed
            while len(self.ghosts) > self.max_ghosts:
                del self.ghosts[next(iter(self.ghosts))]
        return True

    def set_dims(self, epc: str, dims: Dims) -> None:
        state = self._epcs.get(epc)
        if state is not None:
            state.dims = dims

    # -- views ----------------------------------------------------------------------------------------

    def present(self) -> list[str]:
        return list(self._epcs)

    def needs_dims(self) -> list[str]:
        return [e for e, s in self._epcs.items() if s.dims is None]

    def dims(self, epc: str) -> Dims | None:
        state = self._epcs.get(epc)
        return state.dims if state is not None else None

    def antennas(self, epc: str) -> set[int]:
        state = self._epcs.get(epc)
        return set(state.antennas) if state is not None else set()

    def dims_list(self) -> list[Dims]:
        """One entry per size among the present EPCs whose dimensions are known, for the pose core."""
        out: dict[tuple[float, float, float], Dims] = {}
        for state in self._epcs.values():
            if state.dims is not None:
                out.setdefault(size_key(state.dims), state.dims)
        return list(out.values())

    # -- the decision ---------------------------------------------------------------------------------

    def size_counts(self, dims_list: Sequence[Dims]) -> list[int]:
        """Boxes of each size of `dims_list` that may be in view, for `app.pose.assign.boxes_of_sizes`:
        the present EPCs and the ghosts. A ghost's box is often still there (its tag went silent as it
        was picked up): the pose core, which stops searching once each box it was given has a
        pattern, must look for it too, or the first pattern it finds may be the ghost's, and the
        dimensions rule would give it to the present EPC of its size."""
        keys = [size_key(d) for d in dims_list]
        sizes = [size_key(s.dims) for s in self._epcs.values() if s.dims is not None]
        sizes += [t.size for t in self.ghosts.values()]
        return [sizes.count(k) for k in keys]

    def decide(
        self,
        dims_list: Sequence[Dims],
        patterns: Sequence[PatternLike],
        sizes: Sequence[set[int]] | None = None,
        view: View | None = None,
    ) -> dict[str, Decision]:
        """One decision per present EPC whose size is in `dims_list` (one entry per size, as
        `dims_list()` gives them). `sizes`, per pattern, the sizes (indices into `dims_list`) the
        frame's readings allow it to be (`app.pose.assign.possible_sizes`, of a frame analysed for
        each box: `app.pose.assign.boxes_of_sizes`; default: its `dims_index` alone, where the frame
        was analysed for `dims_list` itself): a pattern of two present sizes is a candidate of both and
        no rule gives it to either (the covered base of a stack fits its top box's pattern too).
        `view(i, dims)`: pattern `i` as a box of `dims` (its fit of that size, whose height puts it at
        another x, y where that is not its likeliest fit: `app.shelf_round.ShelfSearch.detection_for`),
        where the zones and tracks of the EPCs of that size look; default: the pattern as given.
        Updates the tracks of the EPCs posed."""
        keys = [size_key(d) for d in dims_list]
        wanted = set(keys)
        groups: dict[tuple[float, float, float], tuple[list[str], list[int]]] = {}
        for epc, state in self._epcs.items():
            if state.dims is not None and size_key(state.dims) in wanted:
                groups.setdefault(size_key(state.dims), ([], []))[0].append(epc)
        shared: set[int] = set()
        for i, pat in enumerate(patterns):
            of = sizes[i] if sizes is not None else {pat.dims_index}
            mine = {keys[j] for j in of if 0 <= j < len(keys) and keys[j] in groups}
            for key in mine:
                groups[key][1].append(i)
            if len(mine) > 1:
                shared.add(i)
        decisions: dict[str, Decision] = {}
        seen_ghosts: set[str] = set()
        by_key = {size_key(d): d for d in dims_list}
        seen: dict[tuple[float, float, float], dict[int, PatternLike]] = {}  # per size, its patterns
        for size, (epcs, pats) in groups.items():
            seen[size] = {i: patterns[i] if view is None else view(i, by_key[size]) for i in pats}
            decisions.update(self._decide_group(size, epcs, pats, seen[size], seen_ghosts, shared))
        # A ghost whose pattern is no longer where it was (in a frame searched for its size): the box
        # is gone, and so is its claim. Ghosts of sizes not searched for wait (bounded in number).
        for epc in [g for g, t in self.ghosts.items() if t.size in groups and g not in seen_ghosts]:
            del self.ghosts[epc]
        for d in decisions.values():
            if d.kind == "pose" and d.pattern is not None:
                dims = self._epcs[d.epc].dims
                assert dims is not None
                pat = seen[size_key(dims)][d.pattern]  # a pattern of its group, as a box of its size
                self.tracks[d.epc] = Track(
                    float(pat.P[0]), float(pat.P[1]), pat.side, float(pat.phi_deg), size_key(dims)
                )
        return decisions

    def _matches(self, track: Track, pat: PatternLike) -> bool:
        return (
            pat.side == track.side
            and math.hypot(float(pat.P[0]) - track.x, float(pat.P[1]) - track.y) <= self.continuity_distance
            and _angle_between(float(pat.phi_deg), track.phi_deg) <= self.continuity_deg
        )

    def _in_zones(self, epc: str, pat: PatternLike) -> bool | None:
        """Whether the pattern lies in one of the EPC's antennas' zones; None when one of its antennas
        has no zone (it may read anywhere)."""
        antennas = self._epcs[epc].antennas
        if not antennas or any(a not in self.zones for a in antennas):
            return None
        x, y = float(pat.P[0]), float(pat.P[1])
        return any(point_in_polygon(x, y, poly) for a in antennas for poly in self.zones[a])

    @staticmethod
    def _shared(i: int, epc: str, possible: Mapping[str, list[int]]) -> bool:
        return any(i in cands for other, cands in possible.items() if other != epc)

    def _decide_group(
        self,
        size: tuple[float, float, float],
        epcs: list[str],
        pats: list[int],
        patterns: Mapping[int, PatternLike],  # the group's patterns, as boxes of its size
        seen_ghosts: set[str],
        shared: set[int],
    ) -> dict[str, Decision]:
        out: dict[str, Decision] = {}
        # A pattern another present size may own too is only ever a candidate: no rule below may give
        # it away, and while one is in the group neither the dimensions nor the elimination rule is
        # sound (the box of this size may be the one it belongs to, or hidden).
        held = [i for i in pats if i in shared]
        pats = [i for i in pats if i not in shared]
        if len(epcs) == 1 and len(pats) == 1 and not held:
            out[epcs[0]] = Decision(epcs[0], "pose", pats[0], rule="dimensions")
            # A ghost of this size still sitting on that pattern would have claimed it; one box and
            # one pattern is the strongest cue, so the ghost is dropped rather than the box left out.
            return out
        left = list(epcs)
        free = list(pats)
        # 2. continuity: a pattern matched by exactly one track, that track matching only it.
        claims: dict[int, list[str]] = {i: [] for i in free}
        for epc in left:
            track = self.tracks.get(epc)
            if track is None:
                continue
            hits = [i for i in free if self._matches(track, patterns[i])]
            if len(hits) == 1:
                claims[hits[0]].append(epc)
        for i, owners in claims.items():
            if len(owners) == 1:
                out[owners[0]] = Decision(owners[0], "pose", i, rule="continuity")
                left.remove(owners[0])
                free.remove(i)
        # Ghosts keep the patterns of boxes whose tags have left.
        for ghost, track in self.ghosts.items():
            if track.size != size:
                continue
            hits = [i for i in free if self._matches(track, patterns[i])]
            if len(hits) == 1:
                free.remove(hits[0])
                seen_ghosts.add(ghost)
        # 3. elimination: one EPC and one pattern left.
        if len(left) == 1 and len(free) == 1 and not held:
            epc = left[0]
            rule: Rule = "arrival" if epc not in self.tracks else "moved"
            out[epc] = Decision(epc, "pose", free[0], rule=rule)
            return out
        # 4. zones, propagated. Sound steps only: an EPC whose one possible pattern nobody else may
        # have takes it; with as many EPCs as patterns left (each box in view, each pattern a box's),
        # an EPC with one possible pattern, or a pattern possible for one EPC, is forced too.
        possible: dict[str, list[int]] = {}
        zoned: set[str] = set()
        for epc in left:
            possible[epc] = [i for i in free if self._in_zones(epc, patterns[i]) is not False]
            if len(possible[epc]) < len(free):
                zoned.add(epc)

        def take(epc: str, i: int) -> None:
            rule: Rule = "zone" if epc in zoned else ("arrival" if epc not in self.tracks else "moved")
            out[epc] = Decision(epc, "pose", i, rule=rule)
            del possible[epc]
            free.remove(i)
            for o in possible:
                if i in possible[o]:
                    possible[o].remove(i)

        changed = not held
        while changed and possible:
            changed = False
            equal = len(possible) == len(free)
            for epc in list(possible):
                cands = possible.get(epc, [])
                if len(cands) == 1 and (equal or not self._shared(cands[0], epc, possible)):
                    take(epc, cands[0])
                    changed = True
                    break
            if changed or len(free) > len(possible):
                continue
            for i in list(free):
                owners = [e for e in possible if i in possible[e]]
                if len(owners) == 1:
                    take(owners[0], i)
                    changed = True
                    break
        for epc in possible:
            possible[epc] = sorted(possible[epc] + held)
        for epc, cands in possible.items():
            if not cands:
                why = (
                    "no pattern of its dimensions is in view"
                    if not pats
                    else f"{len(pats)} pattern(s) of its dimensions in view, none free for it"
                )
                out[epc] = Decision(epc, "not_in_view", detail=why)
            else:
                n = len([e for e in possible if possible[e]])
                out[epc] = Decision(
                    epc,
                    "ambiguous",
                    candidates=tuple(cands),
                    detail=(
                        f"{n} EPC(s) of these dimensions and {len(cands)} pattern(s) that may be this "
                        "one's; no cue (continuity, arrival, zone) decides"
                        + (
                            f"; {len(held)} of them may be a box of another present size (one hidden, "
                            "under a stack or out of sight)"
                            if held
                            else ""
                        )
                    ),
                )
        return out

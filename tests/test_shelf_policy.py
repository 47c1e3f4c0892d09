"""The shelf policy alone (no service): events in, decisions out, rule by rule and as sequences."""

from __future__ import annotations

import random
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.pose.dims import Dims
from app.shelf_policy import ShelfPolicy, point_in_polygon

A = Dims(120.0, 80.0, 60.0)
B = Dims(90.0, 60.0, 40.0)


@dataclass(frozen=True)
class Pat:
    x: float
    y: float
    dims_index: int = 0
    side: int = 1
    phi_deg: float = 0.0

    @property
    def P(self) -> tuple[float, float, float]:
        return (self.x, self.y, 30.0)


def policy(**kw) -> ShelfPolicy:
    return ShelfPolicy(**kw)


def arrive(p: ShelfPolicy, epc: str, dims: Dims, antenna: int = 1) -> None:
    p.arrived(epc, antenna)
    p.set_dims(epc, dims)


def kinds(decisions) -> dict[str, str]:
    return {e: d.kind for e, d in decisions.items()}


def test_one_epc_one_pattern_is_decided_by_dimensions():
    p = policy()
    arrive(p, "A1", A)
    d = p.decide([A], [Pat(100, 100)])
    assert d["A1"].kind == "pose" and d["A1"].pattern == 0 and d["A1"].rule == "dimensions"


def test_dimensions_tell_two_skus_apart():
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "B1", B)
    d = p.decide([A, B], [Pat(300, 100, dims_index=1), Pat(100, 100, dims_index=0)])
    assert (d["A1"].pattern, d["B1"].pattern) == (1, 0)
    assert d["A1"].rule == d["B1"].rule == "dimensions"


def test_no_pattern_of_its_size_is_not_in_view():
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "B1", B)
    d = p.decide([A, B], [Pat(100, 100, dims_index=1)])
    assert d["A1"].kind == "not_in_view" and d["B1"].kind == "pose"


def test_a_second_box_of_the_same_size_leaves_the_first_its_pattern():
    p = policy()
    arrive(p, "A1", A)
    p.decide([A], [Pat(100, 100, phi_deg=30)])
    arrive(p, "A2", A)
    d = p.decide([A], [Pat(300, 150), Pat(100.8, 99.5, phi_deg=31)])
    assert d["A1"].pattern == 1 and d["A1"].rule == "continuity"
    assert d["A2"].pattern == 0 and d["A2"].rule == "arrival"


def test_two_of_one_size_arriving_together_are_ambiguous_until_one_leaves():
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "A2", A)
    d = p.decide([A], [Pat(100, 100), Pat(300, 150)])
    assert kinds(d) == {"A1": "ambiguous", "A2": "ambiguous"}
    assert d["A1"].candidates == d["A2"].candidates == (0, 1)
    # Nothing changes: still ambiguous, never a guess.
    assert kinds(p.decide([A], [Pat(100, 100), Pat(300, 150)])) == {"A1": "ambiguous", "A2": "ambiguous"}
    assert p.departed("A1", 1) is True
    d = p.decide([A], [Pat(300, 150)])  # A1's box is gone with its tag
    assert d["A2"].kind == "pose" and d["A2"].pattern == 0 and "A1" not in d


def test_a_departed_box_still_in_view_keeps_its_pattern_from_the_others():
    p = policy()
    arrive(p, "A1", A)
    p.decide([A], [Pat(100, 100)])
    arrive(p, "A2", A)
    p.decide([A], [Pat(100, 100), Pat(300, 150)])
    p.departed("A1", 1)  # tag silent, box still there for a while
    d = p.decide([A], [Pat(100, 100), Pat(300, 150)])
    assert d["A2"].pattern == 1 and "A1" in p.ghosts
    arrive(p, "A3", A)  # a third box arrives while the departed one is still in view
    d = p.decide([A], [Pat(100, 100), Pat(300, 150), Pat(200, 250)])
    assert d["A2"].pattern == 1 and d["A3"].pattern == 2 and d["A3"].rule == "arrival"
    p.decide([A], [Pat(300, 150), Pat(200, 250)])  # the departed box is gone: so is its ghost
    assert "A1" not in p.ghosts


def test_a_box_moved_while_present_keeps_its_epc():
    # Make both known first: A1 alone, then A2 arrives beside it.
    q = policy()
    arrive(q, "A1", A)
    q.decide([A], [Pat(100, 100)])
    arrive(q, "A2", A)
    q.decide([A], [Pat(100, 100), Pat(300, 150)])
    d = q.decide([A], [Pat(180, 60, phi_deg=90, side=2), Pat(300.4, 150.2)])  # A1 moved and flipped
    assert d["A1"].pattern == 0 and d["A1"].rule == "moved"
    assert d["A2"].pattern == 1 and d["A2"].rule == "continuity"


def test_a_small_shift_is_continuity_a_turn_beyond_tolerance_is_not():
    p = policy(continuity_distance=5.0, continuity_deg=5.0)
    arrive(p, "A1", A)
    arrive(p, "A2", A)
    p.decide([A], [Pat(100, 100), Pat(300, 100)])  # ambiguous, no tracks yet
    assert not p.tracks
    p.departed("A2")
    p.decide([A], [Pat(100, 100)])
    arrive(p, "A2", A)
    d = p.decide([A], [Pat(103, 102), Pat(300, 100, phi_deg=40)])
    assert d["A1"].rule == "continuity" and d["A2"].rule == "arrival"
    # Both turn by 20 degrees at once: continuity holds for neither, nothing else decides.
    d = p.decide([A], [Pat(103, 102, phi_deg=20), Pat(300, 100, phi_deg=60)])
    assert kinds(d) == {"A1": "ambiguous", "A2": "ambiguous"}


def test_a_box_hidden_under_a_stack_is_not_in_view_and_comes_back_by_continuity():
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "B1", B)
    p.decide([A, B], [Pat(100, 100, 0), Pat(300, 100, 1)])
    d = p.decide([A, B], [Pat(101, 99, 1, side=5)])  # B1 stacked onto A1: A1's pattern is covered
    assert d["A1"].kind == "not_in_view" and d["B1"].pattern == 0 and d["B1"].rule == "dimensions"
    d = p.decide([A, B], [Pat(100, 100, 0), Pat(250, 200, 1)])  # B1 taken off again
    assert d["A1"].pattern == 0 and d["B1"].pattern == 1


def test_two_hidden_boxes_of_one_size_and_one_pattern_are_both_ambiguous():
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "A2", A)
    d = p.decide([A], [Pat(100, 100)])
    assert d["A1"].kind == d["A2"].kind == "ambiguous" and d["A1"].candidates == (0,)


LEFT = [(0.0, 0.0), (200.0, 0.0), (200.0, 305.0), (0.0, 305.0)]
RIGHT = [(200.0, 0.0), (406.0, 0.0), (406.0, 305.0), (200.0, 305.0)]


def test_zones_decide_between_equal_boxes_on_two_antennas():
    p = policy(zones={1: [LEFT], 2: [RIGHT]})
    arrive(p, "A1", A, antenna=2)
    arrive(p, "A2", A, antenna=1)
    d = p.decide([A], [Pat(300, 150), Pat(100, 150)])
    assert d["A1"].pattern == 0 and d["A1"].rule == "zone"
    assert d["A2"].pattern == 1 and d["A2"].rule == "zone"


def test_zones_and_tracks_see_each_pattern_where_it_would_be_reported_for_the_size():
    # Pattern 0's likeliest fit is another size's, at another height: given as at x = 150 (the left
    # zone), it lies at x = 300 as a box of A's size (the right zone). The zones decide by the latter,
    # and the track keeps it, so that the next round's continuity finds it there.
    p = policy(zones={1: [LEFT], 2: [RIGHT]})
    arrive(p, "A1", A, antenna=2)
    arrive(p, "A2", A, antenna=1)
    pats = [Pat(150, 150), Pat(100, 200)]
    as_a = {0: Pat(300, 150), 1: Pat(100, 200)}
    d = p.decide([A], pats, view=lambda i, dims: as_a[i] if dims == A else pats[i])
    assert (d["A1"].pattern, d["A1"].rule) == (0, "zone") and (d["A2"].pattern, d["A2"].rule) == (1, "zone")
    assert (p.tracks["A1"].x, p.tracks["A1"].y) == (300.0, 150.0)
    # As given, both patterns lie in the left zone: neither EPC is decided by it.
    q = policy(zones={1: [LEFT], 2: [RIGHT]})
    arrive(q, "A1", A, antenna=2)
    arrive(q, "A2", A, antenna=1)
    assert q.decide([A], pats)["A1"].kind == "not_in_view"


def test_an_antenna_without_a_zone_restricts_nothing():
    p = policy(zones={1: [LEFT]})
    arrive(p, "A1", A, antenna=1)
    arrive(p, "A2", A, antenna=3)  # antenna 3 has no zone: A2 may be anywhere
    d = p.decide([A], [Pat(300, 150), Pat(100, 150)])
    # A1 can only be the left one; then A2 is the one left over.
    assert d["A1"].pattern == 1 and d["A1"].rule == "zone"
    assert d["A2"].pattern == 0 and d["A2"].rule == "arrival"


def test_both_in_one_zone_stays_ambiguous():
    p = policy(zones={1: [LEFT], 2: [RIGHT]})
    arrive(p, "A1", A, antenna=1)
    arrive(p, "A2", A, antenna=1)
    d = p.decide([A], [Pat(50, 150), Pat(150, 150), Pat(300, 150)])
    assert kinds(d) == {"A1": "ambiguous", "A2": "ambiguous"} and d["A1"].candidates == (0, 1)


def test_departure_from_one_antenna_keeps_the_epc():
    p = policy()
    p.arrived("A1", 1)
    p.arrived("A1", 2)
    assert p.departed("A1", 1) is False and p.present() == ["A1"] and p.antennas("A1") == {2}
    assert p.departed("A1", 2) is True and p.present() == []


def test_an_epc_without_dimensions_is_left_out():
    p = policy()
    p.arrived("A1", 1)
    assert p.needs_dims() == ["A1"] and p.dims_list() == []
    assert p.decide([], []) == {}


def test_bad_zones_and_tolerances_are_refused():
    with pytest.raises(ValueError, match="3 corners"):
        ShelfPolicy(zones={1: [[(0, 0), (1, 1)]]})
    with pytest.raises(ValueError, match="> 0"):
        ShelfPolicy(continuity_distance=0)


def test_point_in_polygon():
    assert point_in_polygon(100, 100, LEFT) and not point_in_polygon(300, 100, LEFT)
    tri = [(0.0, 0.0), (10.0, 0.0), (0.0, 10.0)]
    assert point_in_polygon(2, 2, tri) and not point_in_polygon(8, 8, tri)


# --- properties ---------------------------------------------------------------------------------------


@st.composite
def shelves(draw):
    """A few boxes of two sizes at distinct places (> 50 mm apart), some of them hidden."""
    n = draw(st.integers(1, 6))
    rng = random.Random(draw(st.integers(0, 10_000)))
    spots = []
    while len(spots) < n:
        x, y = rng.uniform(0, 400), rng.uniform(0, 300)
        if all((x - a) ** 2 + (y - b) ** 2 > 50**2 for a, b in spots):
            spots.append((x, y))
    sizes = [draw(st.integers(0, 1)) for _ in range(n)]
    visible = [draw(st.booleans()) for _ in range(n)]
    return spots, sizes, visible


@given(shelves(), st.permutations(range(6)))
@settings(max_examples=200, deadline=None)
def test_never_a_wrong_pose_and_every_epc_gets_a_decision(shelf, order):
    """Boxes arrive one per round (each visible one in view from its arrival on); then the patterns are
    shown in a shuffled order. Whatever is decided `pose` is the right box's pattern."""
    spots, sizes, visible = shelf
    dims = [A, B]
    p = policy()
    truth: dict[str, tuple[float, float]] = {}
    for i, (spot, size) in enumerate(zip(spots, sizes, strict=True)):
        epc = f"E{i}"
        arrive(p, epc, dims[size])
        truth[epc] = spot
        shown = [j for j in order if j <= i and j < len(spots) and visible[j]]
        pats = [Pat(*spots[j], dims_index=sizes[j]) for j in shown]
        d = p.decide(dims, pats)
        assert set(d) == set(truth)
        for e, dec in d.items():
            k = int(e[1:])
            if dec.kind == "pose":
                assert dec.pattern is not None and shown[dec.pattern] == k, (e, dec)
            elif dec.kind == "ambiguous":
                assert dec.candidates and all(sizes[shown[c]] == sizes[k] for c in dec.candidates)
                if visible[k]:
                    assert shown.index(k) in dec.candidates
            else:  # not_in_view: only when every pattern of its size is someone else's
                assert all(sizes[j] != sizes[k] or d[f"E{j}"].kind == "pose" for j in shown if f"E{j}" in d)
        # A visible box arriving alone in its round is posed (arrival or dimensions decide) unless a
        # hidden box of its size, never posed, is in the field too (then both are ambiguous).
        if visible[i] and all(visible[j] for j in range(i) if sizes[j] == sizes[i]):
            assert d[f"E{i}"].kind == "pose"


@st.composite
def zoned_shelves(draw):
    """Boxes of two sizes arriving all in one round, each read on antenna 1 (left zone), 2 (right zone)
    or 3 (no zone) and standing where its antenna can read it; some hidden."""
    n = draw(st.integers(1, 7))
    rng = random.Random(draw(st.integers(0, 10_000)))
    out = []
    spots: list[tuple[float, float]] = []
    for _ in range(n):
        antenna = draw(st.sampled_from([1, 2, 3]))
        lo, hi = {1: (5, 195), 2: (210, 400), 3: (5, 400)}[antenna]
        for _ in range(100):
            x, y = rng.uniform(lo, hi), rng.uniform(5, 300)
            if all((x - a) ** 2 + (y - b) ** 2 > 40**2 for a, b in spots):
                break
        spots.append((x, y))
        out.append((antenna, (x, y), draw(st.integers(0, 1)), draw(st.booleans())))
    return out


@given(zoned_shelves(), st.randoms(use_true_random=False))
@settings(max_examples=200, deadline=None)
def test_zones_never_give_a_wrong_pose(shelf, rnd):
    dims = [A, B]
    p = policy(zones={1: [LEFT], 2: [RIGHT]})
    for i, (antenna, _, size, _) in enumerate(shelf):
        arrive(p, f"E{i}", dims[size], antenna=antenna)
    shown = [i for i, (_, _, _, visible) in enumerate(shelf) if visible]
    rnd.shuffle(shown)
    pats = [Pat(*shelf[i][1], dims_index=shelf[i][2]) for i in shown]
    d = p.decide(dims, pats)
    assert set(d) == {f"E{i}" for i in range(len(shelf))}
    for e, dec in d.items():
        k = int(e[1:])
        if dec.kind == "pose":
            assert dec.pattern is not None and shown[dec.pattern] == k, (shelf, e, dec)
        elif dec.kind == "ambiguous" and shelf[k][3]:
            assert shown.index(k) in dec.candidates
    # One box per size in each zone, all in view, none on the unzoned antenna: zones decide them all.
    keys = [(a, s) for a, _, s, _ in shelf]
    if all(v for *_, v in shelf) and all(a != 3 for a, *_ in shelf) and len(set(keys)) == len(keys):
        assert all(dec.kind == "pose" for dec in d.values())


def test_a_pattern_two_present_sizes_may_own_is_a_candidate_of_both_and_posed_for_neither():
    # A box of size B on a box of size A covers it; the one pattern in view may be either's.
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "B1", B)
    d = p.decide([A, B], [Pat(100, 100)], sizes=[{0, 1}])
    assert kinds(d) == {"A1": "ambiguous", "B1": "ambiguous"}
    assert d["A1"].candidates == d["B1"].candidates == (0,)
    # Without the readings' verdict the pattern is its likeliest size's, and that box takes it.
    p2 = policy()
    arrive(p2, "A1", A)
    arrive(p2, "B1", B)
    assert p2.decide([A, B], [Pat(100, 100)])["A1"].kind == "pose"


def test_continuity_still_decides_beside_a_shared_pattern_and_never_gives_the_shared_one():
    p = policy()
    arrive(p, "A1", A)
    arrive(p, "B1", B)
    own = Pat(300, 100)
    # A1 posed at its own pattern first (alone of its size then), then a second box of A arrives.
    assert p.decide([A, B], [own, Pat(500, 300, dims_index=1)], sizes=[{0}, {1}])["A1"].kind == "pose"
    arrive(p, "A2", A)
    d = p.decide([A, B], [own, Pat(100, 100)], sizes=[{0}, {0, 1}])
    assert d["A1"].kind == "pose" and d["A1"].rule == "continuity" and d["A1"].pattern == 0
    assert d["A2"].kind == "ambiguous" and d["A2"].candidates == (1,)
    assert d["B1"].kind == "ambiguous" and d["B1"].candidates == (1,)

"""The assignment by dimensions on plain detections (SPEC §12): a pattern that the evidence cannot give
to one box alone is a candidate of each box it may be, never one box's `ok`."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.pose import assign
from app.pose.assign import assign_by_dimensions, possible_sizes
from app.pose.dims import Dims
from app.pose.estimate import DEPTH_PENALTY, FIT_MARGIN, Detection, Fit
from app.pose.pattern import up_height

SIDE = 1  # every pattern here is a side-1 face: its box's up face is at support + H
SIGMA = 5.0  # the measured height's standard uncertainty (mm)
BASE = Dims(320.0, 200.0, 150.0)
TOP = Dims(200.0, 150.0, 100.0)
OTHER = Dims(260.0, 180.0, 120.0)


def fit(dims_list: list[Dims], i: int, gap: float, support: float = 0.0) -> Fit:
    """Box i's fit, its face measured `gap` sigmas above support + its height, scored as the pose core
    scores it (the gap plus DEPTH_PENALTY per box under it)."""
    kind = "surface" if support == 0.0 else "stack"
    f = Fit(i, support, kind, 0.0, np.zeros(3), np.eye(3))
    f.z_measured = support + up_height(dims_list[i], SIDE) + gap * SIGMA
    f.z_sigma = SIGMA
    f.score = abs(gap) + (0.0 if support == 0.0 else DEPTH_PENALTY)
    return f


def det(*fits: Fit, at: float = 0.0) -> Detection:
    ordered = sorted(fits, key=lambda f: f.score)
    for f in ordered:
        f.unlikely = f.score > ordered[0].score + FIT_MARGIN
    best = ordered[0]
    return Detection(
        SIDE, np.zeros(3), np.eye(3), 0.0, 0.0, 0.0, (at, 0.0), Dims(3.0, 2.0, 1.0), best.dims_index,
        "pinhole", {}, ordered,
    )  # fmt: skip


def statuses(decided: list[assign.Assignment]) -> list[str]:
    return [a.status for a in decided]


def test_the_base_of_a_stack_does_not_take_the_top_box_s_pattern():
    # The top box's pattern at 250 mm: as the base's up face on the surface (its height 150 mm plus
    # 0.2 sigma) it fits better than as the top box on the base (0.3 sigma, plus a box under it), and
    # the pose core lists the stack as unlikely. Only one of them shows a pattern, which it is the
    # size cannot tell: a candidate of each, not the base's.
    boxes = [BASE, TOP]
    p = det(fit(boxes, 0, 0.2), fit(boxes, 1, 0.3, BASE.height))
    assert p.fits[1].unlikely
    base, top = assign_by_dimensions([p], boxes)
    assert statuses([base, top]) == ["ambiguous", "ambiguous"]
    assert [c.detection for c in base.candidates] == [c.detection for c in top.candidates] == [p]
    assert top.candidates[0].fit.support == BASE.height
    assert "under a stack" in (base.detail or "")


def test_a_top_box_seen_elsewhere_leaves_the_pattern_to_the_base():
    # The same pattern, and the top box's own pattern elsewhere (it fits only the top box): it cannot
    # stand on the base at the first pattern's place as well, so the first is the base's.
    boxes = [BASE, TOP]
    p = det(fit(boxes, 0, 0.2), fit(boxes, 1, 0.3, BASE.height))
    q = det(fit(boxes, 1, 0.1), at=100.0)
    base, top = assign_by_dimensions([p, q], boxes)
    assert base.status == "ok" and base.choice is not None and base.choice.detection is p
    assert top.status == "ok" and top.choice is not None and top.choice.detection is q


def test_a_stack_needs_its_boxes_under_it_free_of_patterns():
    # p fits OTHER on the surface, and TOP on the base only if the base shows no pattern: it does (r).
    boxes = [OTHER, BASE, TOP]
    p = det(fit(boxes, 0, 0.1), fit(boxes, 2, 0.0, BASE.height))
    r = det(fit(boxes, 1, 0.0), at=200.0)
    other, base, top = assign_by_dimensions([p, r], boxes)
    assert other.status == "ok" and other.choice is not None and other.choice.detection is p
    assert base.status == "ok" and top.status == "not_in_view"
    # Without r the base may be under TOP, and p is either box's.
    other, base, top = assign_by_dimensions([p], boxes)
    assert statuses([other, base, top]) == ["ambiguous", "not_in_view", "ambiguous"]


def test_a_visible_box_s_pattern_fitting_an_unseen_box_about_as_well_is_ambiguous():
    # Both on the surface, at 0.0 and 1.1 sigmas: the pose core lists the second as unlikely (its
    # FIT_MARGIN), yet a normal error makes it only 1.8 times less likely, and that box shows nothing.
    boxes = [BASE, OTHER]
    p = det(fit(boxes, 0, 0.0), fit(boxes, 1, 1.1))
    assert p.fits[1].unlikely
    a, b = assign_by_dimensions([p], boxes)
    assert statuses([a, b]) == ["ambiguous", "ambiguous"]
    assert a.candidates[0].fit.dims_index == 0 and b.candidates[0].fit.dims_index == 1


@pytest.mark.parametrize(("share", "expected"), [(0.9, "ambiguous"), (1.1, "ok")])
def test_how_much_better_a_fit_must_be_to_stand_alone(share, expected):
    # Box 0 fits at 0 sigmas, box 1 (seen nowhere else) at `gap`: under a normal error that reading
    # is e^(gap^2 / 2) times less likely, allowed within READING_MARGIN (1.73 sigmas at 1.5).
    gap = share * math.sqrt(2.0 * assign.READING_MARGIN)
    boxes = [BASE, OTHER]
    p = det(fit(boxes, 0, 0.0), fit(boxes, 1, gap))
    assert p.fits[1].unlikely
    a, b = assign_by_dimensions([p], boxes)
    assert a.status == expected
    assert b.status == ("ambiguous" if expected == "ambiguous" else "not_in_view")


def measured_on_base(boxes, above: float, score: float):
    """The top box's fit at a measured height `above` mm over the base's top."""
    on_top = fit(boxes, 1, 0.0, BASE.height + above)
    on_top.support_kind, on_top.score = "measured", score
    return on_top


def test_a_top_box_at_its_measured_height_still_makes_the_base_ambiguous():
    # Under heavy blur the top box's height may miss the base's top by more than its tolerance: the
    # pose core reports it measured (here 25 mm above it), the base on the surface at 1.5 sigmas.
    boxes = [BASE, TOP]
    p = det(fit(boxes, 0, 1.5), measured_on_base(boxes, 25.0, 1e6))
    base, top = assign_by_dimensions([p], boxes)
    assert statuses([base, top]) == ["ambiguous", "ambiguous"]
    assert top.candidates[0].fit.support_kind == "measured"


def test_a_measured_height_near_a_stack_hides_the_boxes_of_that_stack():
    # 8 mm (1.6 sigmas) above the base's top: within the tolerance, but the pose core reported it
    # measured (two supports tied under blur, say). Standing on the base it hides the base, so that
    # reading is as likely as the base's own on the surface, where the top box is nowhere.
    boxes = [BASE, TOP]
    on_top = measured_on_base(boxes, 8.0, 3.6)
    p = det(fit(boxes, 0, 0.0), on_top)
    base, top = assign_by_dimensions([p], boxes)
    assert statuses([base, top]) == ["ambiguous", "ambiguous"]
    # 20 mm above it, beyond the tolerance: on something not given, and the base on the surface is
    # likelier by more than READING_MARGIN.
    on_top.support = BASE.height + 20.0
    on_top.z_measured = on_top.support + up_height(TOP, SIDE)
    base, top = assign_by_dimensions([p], boxes)
    assert statuses([base, top]) == ["ok", "not_in_view"]


def test_a_support_only_one_box_stacked_on_itself_would_make_is_no_reading():
    # TOP at twice the base's height, as a fit made by hand (the pose core lists no such support:
    # app.pose.stacks): there is one base; with two bases it is a reading.
    boxes = [BASE, TOP]
    p = det(fit(boxes, 0, 0.0), fit(boxes, 1, 0.0, 2 * BASE.height))
    base, top = assign_by_dimensions([p], boxes)
    assert base.status == "ok" and top.status == "not_in_view"


def test_equal_boxes_stay_ambiguous_with_the_same_candidates():
    boxes = [BASE, BASE, TOP]
    p, q = det(fit(boxes, 0, 0.1)), det(fit(boxes, 0, -0.2), at=50.0)
    first, second, top = assign_by_dimensions([p, q], boxes)
    assert first.status == second.status == "ambiguous"
    assert [c.detection for c in first.candidates] == [c.detection for c in second.candidates] == [p, q]
    assert top.status == "not_in_view"


def test_too_many_readings_to_weigh_are_ambiguous_never_a_guess(monkeypatch):
    boxes = [BASE, OTHER]
    p = det(fit(boxes, 0, 0.0))
    assert statuses(assign_by_dimensions([p], boxes)) == ["ok", "not_in_view"]
    monkeypatch.setattr(assign, "MAX_STEPS", 1)
    a, b = assign_by_dimensions([p], boxes)
    assert a.status == "ambiguous" and "too many" in (a.detail or "") and b.status == "not_in_view"


def test_a_stack_whose_likeliest_pile_shows_a_pattern_stands_on_another_pile():
    # TOP's pattern 0.1 sigma above the base's top, where a box X 5 mm taller than the base would
    # put it 0.9 sigma lower; the base shows its own pattern on the surface, so it is not under TOP:
    # the reading stands TOP on X (the piles are chosen at each reading's end, the boxes already
    # showing patterns counted), and both boxes are `ok` at their own patterns.
    x = Dims(300.0, 190.0, BASE.height + 5.0)
    boxes = [BASE, TOP, x]
    on_base = det(fit(boxes, 1, 0.1, BASE.height), at=1.0)
    own = det(fit(boxes, 0, 0.0), at=2.0)
    base, top, under = assign_by_dimensions([on_base, own], boxes)
    assert (base.status, top.status) == ("ok", "ok")
    assert base.choice.detection is own and top.choice.detection is on_base
    assert under.status == "not_in_view"


# possible_sizes: the sizes the service's shelf policy may give each pattern to (one size per box here).


def test_a_pattern_another_size_could_be_only_if_its_own_pattern_were_nobody_s_is_one_size_s():
    # As in the shelf demo's "A2 slides to the back": p fits BASE and, about as well, OTHER (there the
    # tray on an A box); OTHER's own pattern q is in view and fits it alone. `detect` keeps p a
    # candidate of both (it may be an untagged box's); for the policy, which takes every pattern in
    # view for a present box's, p is BASE's only.
    boxes = [BASE, OTHER]
    p = det(fit(boxes, 0, 0.1), fit(boxes, 1, 0.5))
    assert not p.fits[1].unlikely
    q = det(fit(boxes, 1, 0.0), at=100.0)
    base, other = assign_by_dimensions([p, q], boxes)
    assert base.status == "ambiguous" and len(other.candidates) == 2
    assert possible_sizes([p, q], boxes, [0, 1]) == [{0}, {1}]
    # Without q, p may be either box's.
    assert possible_sizes([p], boxes, [0, 1]) == [{0, 1}]
    # A q that fits OTHER about as well as p does (within RIVAL_MARGIN: a false pattern, a label read
    # as one, on a harsh shelf) leaves p to both.
    rival = det(fit(boxes, 1, 0.5 - 0.9 * assign.RIVAL_MARGIN), at=100.0)
    assert possible_sizes([p, rival], boxes, [0, 1]) == [{0, 1}, {1}]
    # Nor is a fit at a measured height ruled out: it has no score to compare.
    p.fits[1].support_kind, p.fits[1].score = "measured", 1e6
    assert possible_sizes([p, q], boxes, [0, 1]) == [{0, 1}, {1}]
    # The base of a stack, its top covered, stays both boxes' too.
    stacked = det(fit([BASE, TOP], 0, 0.2), fit([BASE, TOP], 1, 0.3, BASE.height))
    assert possible_sizes([stacked], [BASE, TOP], [0, 1]) == [{0, 1}]


def test_a_pattern_keeps_its_likely_sizes_where_only_an_unlikely_fit_would_be_left():
    # p fits BASE (likely) and OTHER (unlikely); q fits BASE alone. Both given boxes showing a
    # pattern needs p to be OTHER's at its unlikely fit: no ground to rule BASE out for p (on raised
    # shelves a box's true fit is often the unlikely one).
    boxes = [BASE, OTHER]
    p = det(fit(boxes, 0, 0.0), fit(boxes, 1, 1.6))
    assert p.fits[1].unlikely
    q = det(fit(boxes, 0, 0.2), at=100.0)
    assert possible_sizes([p, q], boxes, [0, 1]) == [{0, 1}, {0}]


def test_boxes_of_one_size_count_as_one_size():
    boxes = [BASE, BASE, TOP]
    p, q = det(fit(boxes, 0, 0.1)), det(fit(boxes, 0, -0.2), at=50.0)
    assert possible_sizes([p, q], boxes, [0, 0, 1]) == [{0}, {0}]


def _brute_most(edges: list[set[int]], capacity: dict[int, int]) -> int:
    best = 0

    def walk(k: int, left: dict[int, int], n: int) -> None:
        nonlocal best
        if k == len(edges):
            best = max(best, n)
            return
        walk(k + 1, left, n)
        for g in edges[k]:
            if left.get(g, 0) > 0:
                left[g] -= 1
                walk(k + 1, left, n + 1)
                left[g] += 1

    walk(0, dict(capacity), 0)
    return best


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.sets(st.integers(0, 3), max_size=4), max_size=7),
    st.lists(st.integers(0, 3), min_size=4, max_size=4),
)
def test_the_most_patterns_given_at_once_is_a_maximum_matching(edges, caps):
    capacity = dict(enumerate(caps))
    assert assign._most_matched(edges, capacity) == _brute_most(edges, capacity)

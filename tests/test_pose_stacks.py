"""The stacks a box may stand on (app.pose.stacks, SPEC §12): piles of one or two of the other given
boxes, each box at most once."""

from __future__ import annotations

import itertools

from hypothesis import given
from hypothesis import strategies as st

from app.pose.dims import Dims
from app.pose.stacks import feasible_supports, stack_tops


def stacks(boxes: list[Dims], box: int) -> list[tuple[float, dict[int, int]]]:
    """(Z of the top, boxes under by group) of every stack box `box` may stand on."""
    return list(stack_tops(tuple(boxes), box).entries)


def stacks_under(boxes: list[Dims], box: int, support: float) -> list[dict[int, int]]:
    """Each way the other boxes may stand under box `box` resting at Z = `support`."""
    return stack_tops(tuple(boxes), box).at(support)


def test_feasible_supports_are_stacks_of_the_other_boxes():
    a, b = Dims(300.0, 200.0, 100.0), Dims(150.0, 120.0, 80.0)
    sup = dict(feasible_supports([a, b, b], 0))
    assert sup[0.0] == 0 and sup[80.0] == 1 and sup[160.0] == 2 and sup[150.0 + 120.0] == 2
    assert 100.0 not in sup  # a box is not its own support
    assert dict(feasible_supports([a], 0)) == {0.0: 0}
    assert 2 * 150.0 not in dict(feasible_supports([a, b], 0))  # one b: not two of it
    assert 2 * 300.0 not in dict(feasible_supports([a, b, b], 1))  # one a: not two of it


def test_stacks_lists_every_pile_of_one_or_two_other_boxes():
    a, b = Dims(300.0, 200.0, 100.0), Dims(150.0, 120.0, 80.0)
    piles = stacks([a, b, b], 0)
    assert (80.0, {1: 1}) in piles and (160.0, {1: 2}) in piles and (270.0, {1: 2}) in piles
    assert all(under.get(0, 0) == 0 for _, under in piles)  # not on itself
    assert len(piles) == 3 + 6  # one b on any of 3 faces; two b's: 6 pairs of faces
    assert stacks([a], 0) == []


def test_stacks_under_lists_each_way_the_other_boxes_make_a_support():
    a, b, c = Dims(300.0, 200.0, 100.0), Dims(150.0, 120.0, 80.0), Dims(180.0, 120.0, 70.0)
    boxes = [a, b, c]
    assert stacks_under(boxes, 0, 120.0) == [{1: 1}, {2: 1}]  # b or c on its 120 mm edge
    assert stacks_under(boxes, 0, 150.0) == [{1: 1}, {1: 1, 2: 1}]  # b on its end, or b (80) + c (70)
    assert stacks_under(boxes, 1, 170.0) == [{0: 1, 2: 1}]  # a (100) under c (70)
    assert stacks_under(boxes, 0, 99.0) == []
    assert stacks_under(boxes, 0, 0.0) == []
    assert stacks_under([a, b], 1, 2 * 300.0) == []  # one a: not twice in one pile
    assert stacks_under([a, a, b], 2, 2 * 300.0) == [{0: 2}]  # two a's given


_SIZES = st.sampled_from([50.0, 80.0, 120.0, 150.0, 200.0, 275.5])
_DIMS = st.tuples(_SIZES, _SIZES, _SIZES).map(lambda t: Dims.sorted(*t))


@given(st.lists(_DIMS, min_size=1, max_size=5), st.data())
def test_every_support_is_a_pile_of_distinct_other_boxes_and_every_pile_is_a_support(boxes, data):
    index = data.draw(st.integers(0, len(boxes) - 1))
    others = [d for j, d in enumerate(boxes) if j != index]
    # Every pile of up to two distinct entries, each on any face, by brute force.
    piles: dict[float, int] = {0.0: 0}
    for depth in (1, 2):
        for pile in itertools.combinations(others, depth):
            for faces in itertools.product(*((d.length, d.width, d.height) for d in pile)):
                z = round(sum(faces), 6)
                piles[z] = min(piles.get(z, depth), depth)
    assert dict(feasible_supports(boxes, index)) == piles
    tops = stacks(boxes, index)
    assert {z for z, _ in tops} | {0.0} == set(piles)
    assert all(sum(under.values()) <= 2 for _, under in tops)

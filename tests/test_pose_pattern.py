"""SPEC §3: the pattern standard and the side table."""

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.pose.dims import Dims
from app.pose.pattern import (
    PATTERN_LONG_CELLS,
    PATTERN_SHORT_CELLS,
    cell_size,
    face_size,
    pattern_cells_mask,
    side_bits,
    side_from_bits,
    up_height,
)


@pytest.mark.parametrize("side", range(1, 7))
def test_bits_round_trip(side):
    bits = side_bits(side)
    assert bits[0] == 1 and bits[4] == 0
    assert side_from_bits(bits) == side


def test_only_sides_1_to_6_are_valid():
    valid = {side_from_bits((1, a, b, c, 0)) for a, b, c in itertools.product((0, 1), repeat=3)}
    assert valid == {None, 1, 2, 3, 4, 5, 6}
    assert side_from_bits((1, 0, 0, 0, 0)) is None  # side 0
    assert side_from_bits((1, 1, 1, 1, 0)) is None  # side 7
    assert side_from_bits((0, 0, 1, 0, 1)) is None  # read backwards: ends swapped
    assert side_from_bits((1, 0, 1)) is None


def test_side_table_faces_and_heights():
    d = Dims(10, 5, 2)
    assert [face_size(d, s) for s in range(1, 7)] == [(10, 5), (10, 5), (10, 2), (10, 2), (5, 2), (5, 2)]
    assert [up_height(d, s) for s in range(1, 7)] == [2, 2, 5, 5, 10, 10]


dims = st.tuples(*[st.floats(1, 1000, allow_nan=False)] * 3).map(lambda t: Dims.sorted(*t))


@given(dims, st.integers(1, 6))
def test_pattern_never_covers_more_than_half_the_face(d, side):
    long, short = face_size(d, side)
    c = cell_size(d, side)
    assert PATTERN_LONG_CELLS * c <= 0.5 * long * (1 + 1e-12)
    assert PATTERN_SHORT_CELLS * c <= 0.5 * short * (1 + 1e-12)
    assert PATTERN_LONG_CELLS * c == pytest.approx(0.5 * long) or PATTERN_SHORT_CELLS * c == pytest.approx(
        0.5 * short
    )


@pytest.mark.parametrize("side", range(1, 7))
def test_pattern_mask_geometry(side):
    m = pattern_cells_mask(side, 8)
    assert m.shape == (12, 44)  # 1.5 c x 5.5 c
    assert m[:2].all() and m[-2:].all() and m[:, :2].all() and m[:, -2:].all()  # frame c/4
    for k, bit in enumerate(side_bits(side)):
        cell = m[2:10, 2 + 8 * k : 10 + 8 * k]
        assert (cell == bit).all()


def test_dims_sorting_and_validation():
    assert Dims.sorted(2, 10, 5) == Dims(10, 5, 2)
    with pytest.raises(ValueError):
        Dims.sorted(1, 0, 2)
    with pytest.raises(ValueError):
        Dims.sorted(1, float("nan"), 2)
    with pytest.raises(ValueError):
        Dims(1, 2, 3)

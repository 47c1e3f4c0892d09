"""The rectangle of a pattern whose outline a label against one long side widened
(`app.pose.labelled`), on edge points drawn from a known rectangle."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from app.pose.labelled import WidthInferredRectangle, fit_rectangle_one_long_side, fit_rectangle_past_a_step
from app.pose.outline import fit_rectangle
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS
from app.pose.uncertainty import PINHOLE, EdgeEvidence, pinhole_sigmas

K = 24  # profiles per side, as `app.pose.outline.edge_points` places them
ASPECT = PATTERN_SHORT_CELLS / PATTERN_LONG_CELLS


def outline(
    length: float,
    angle: float,
    centre: tuple[float, float],
    label: float,
    label_side: int,
    noise: float,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Edge points (4 x K x 2, sides 0 and 2 the long ones, side 1 at +length / 2 along u) of a
    pattern with a label `label` pattern widths wide against long side `label_side` (0 or 2): that
    side's points lie on the label's far edge, and the short sides' profiles that cross the label
    find no edge (its ends are elsewhere)."""
    rng = np.random.default_rng(seed)
    width = length * ASPECT
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    off = {0: width / 2, 2: -width / 2}
    out = label * width * (1 if label_side == 0 else -1)
    merged_lo, merged_hi = (-width / 2, width / 2 + out) if out > 0 else (-width / 2 + out, width / 2)
    points = np.zeros((4, K, 2))
    valid = np.ones((4, K), bool)
    t = np.linspace(-0.35, 0.35, K)
    for i in (0, 2):
        across = off[i] + (out if i == label_side else 0.0)
        points[i] = t[:, None] * length * u + across * n
    for i, end in ((1, length / 2), (3, -length / 2)):
        across = merged_lo + (t + 0.5) * (merged_hi - merged_lo)  # profiles over the merged outline's width
        points[i] = end * u + across[:, None] * n
        valid[i] = np.abs(across) <= width / 2  # beyond the pattern's own side: the label, no end here
    points += rng.normal(0.0, noise, points.shape) + np.array(centre)
    return points, valid


@settings(max_examples=200, deadline=None)
@given(
    st.floats(40.0, 200.0),
    st.floats(-math.pi, math.pi),
    st.tuples(st.floats(-300.0, 300.0), st.floats(-300.0, 300.0)),
    st.floats(0.4, 0.9),  # labels up to 0.9 widths: the short sides keep over half their profiles
    st.sampled_from([0, 2]),
    st.integers(0, 2**31),
)
def test_the_pattern_is_found_against_the_long_side_away_from_the_label(
    length, angle, centre, label, side, seed
):
    points, valid = outline(length, angle, centre, label, side, 0.02, seed)
    merged = fit_rectangle(points, valid, 0, length)
    assert merged is not None and merged.length / merged.width < 0.8 / ASPECT  # too wide: rejected before
    rect = fit_rectangle_one_long_side(points, valid, merged, 0)
    assert isinstance(rect, WidthInferredRectangle)
    assert math.dist(rect.centre, centre) < 0.01 * length
    assert rect.length == pytest.approx(length, rel=2e-3)
    assert rect.width == pytest.approx(rect.length * ASPECT)
    turn = abs(math.atan2(rect.u[1], rect.u[0]) - angle) % math.pi
    assert min(turn, math.pi - turn) < 0.2 / length  # radians: a tenth of the noise's over the span
    assert not rect.kept[side].any()  # the label's edge is no part of it


def test_a_rectangle_as_wide_as_its_short_sides_is_not_one_beside_a_label():
    # No label: the short sides' points span the whole width, so neither long side's span leaves
    # them inside: nothing to infer (it stays "shape off").
    points, valid = outline(100.0, 0.3, (0.0, 0.0), 0.8, 0, 0.02, 1)
    valid[1] = valid[3] = True
    merged = fit_rectangle(points, valid, 0, 100.0)
    assert merged is not None
    assert fit_rectangle_one_long_side(points, valid, merged, 0) is None


def test_one_long_side_widens_the_centre_across_the_pattern():
    # The same evidence with both long sides, then with the second long side's points gone: the
    # centre across rests on one side's offset and half the inferred width.
    both = EdgeEvidence(
        resid_sigma=(0.05, 0.05, 0.05, 0.05),
        points=(24, 24, 24, 24),
        span_var=(200.0, 15.0, 200.0, 15.0),
        side_px=(55.0, 15.0, 55.0, 15.0),
        roll=0,
        length=55.0,
        unit_px=1.0,
        spread_px=0.6,
        pattern_px=55.0,
    )
    one = EdgeEvidence(
        **{
            **both.__dict__,
            "resid_sigma": (0.05, 0.05, 0.0, 0.05),
            "points": (24, 24, 0, 24),
            "span_var": (200.0, 15.0, 0.0, 15.0),  # as `pinhole_evidence` gives a side without points
        }
    )
    plain = replace(PINHOLE, one_long_xy=1.0, one_long_angle=1.0)  # without the fitted widening
    along_b, across_b, angle_b = pinhole_sigmas(both, c=plain)
    along_o, across_o, angle_o = pinhole_sigmas(one, c=plain)
    assert along_o == pytest.approx(along_b)
    assert across_o > 1.3 * across_b
    assert angle_o >= angle_b
    # with it (the short sides run into the label's end: fitted on training shelves)
    along_w, across_w, angle_w = pinhole_sigmas(one)
    assert along_w == pytest.approx(PINHOLE.one_long_xy * along_o)
    assert across_w == pytest.approx(PINHOLE.one_long_xy * across_o)
    assert angle_w == pytest.approx(PINHOLE.one_long_angle * angle_o)
    assert pinhole_sigmas(both) == pinhole_sigmas(both, c=plain)  # both long sides: no widening


def stepped_outline(
    length: float,
    angle: float,
    centre: tuple[float, float],
    start: float,
    step: float,
    tilt_deg: float,
    noise: float,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Edge points as `outline`'s, a label against long side 0 from `start` (a share of the length
    from the pattern's centre, -0.5 to 0.5) to the end at side 1: there that side's points step out
    by `step` pattern widths and then run out along the label's edge, tilted `tilt_deg` from the
    pattern's (a label stuck on askew). The label ends in line with side 1, whose profiles over the
    merged outline's width find its end; side 3 is the pattern's own."""
    rng = np.random.default_rng(seed)
    width = length * ASPECT
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    t = np.linspace(-0.35, 0.35, K)
    rise = np.where(t >= start, step * width + (t - start) * length * math.tan(math.radians(tilt_deg)), 0.0)
    points = np.zeros((4, K, 2))
    points[0] = t[:, None] * length * u + (width / 2 + rise)[:, None] * n
    points[2] = t[:, None] * length * u - width / 2 * n
    points[1] = length / 2 * u + (-width / 2 + (t + 0.5) * (width + rise[-1]))[:, None] * n
    points[3] = -length / 2 * u + (t * width)[:, None] * n
    points += rng.normal(0.0, noise, points.shape) + np.array(centre)
    return points, np.ones((4, K), bool)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(40.0, 200.0),
    st.floats(-math.pi, math.pi),
    st.tuples(st.floats(-300.0, 300.0), st.floats(-300.0, 300.0)),
    st.floats(-0.2, 0.15),  # where the label starts: the frame's own edge keeps 3 points or more
    st.floats(0.0, 0.4),
    st.floats(5.0, 20.0),
    st.integers(0, 2**31),
)
def test_the_pattern_is_found_past_a_label_against_part_of_a_long_side(
    length, angle, centre, start, step, tilt, seed
):
    points, valid = stepped_outline(length, angle, centre, start, step, tilt, 0.02, seed)
    merged = fit_rectangle(points, valid, 0, length)
    assume(merged is not None and merged.long_skew_deg > 7.0)  # what the pose rejected as a slant
    rect = fit_rectangle_past_a_step(points, valid, merged, 0)
    assert isinstance(rect, WidthInferredRectangle)
    assert math.dist(rect.centre, centre) < 0.01 * length
    assert rect.length == pytest.approx(length, rel=2e-3)
    turn = abs(math.atan2(rect.u[1], rect.u[0]) - angle) % math.pi
    assert min(turn, math.pi - turn) < 0.2 / length
    assert not rect.kept[0].any()  # the bent side is no part of it


def test_long_sides_that_converge_straight_are_a_slant_not_a_step():
    # A vertical face's pattern back-projected onto a level plane: both long sides straight lines,
    # 10 degrees apart. Neither is bent: no label to see past, and the slant stays rejected.
    points, valid = stepped_outline(100.0, 0.4, (5.0, -3.0), -0.5, 0.0, 10.0, 0.02, 3)
    merged = fit_rectangle(points, valid, 0, 100.0)
    assert merged is not None and merged.long_skew_deg > 7.0
    assert fit_rectangle_past_a_step(points, valid, merged, 0) is None


def test_a_long_side_bent_inward_is_no_label_s_step():
    # A label only widens the outline: a side with points inside the pattern's width (a frame broken
    # there, another pattern's blob) is not seen past.
    outward, valid = stepped_outline(100.0, -0.2, (0.0, 0.0), -0.1, 0.3, 10.0, 0.02, 4)
    merged = fit_rectangle(outward, valid, 0, 100.0)
    assert merged is not None and merged.long_skew_deg > 7.0
    assert fit_rectangle_past_a_step(outward, valid, merged, 0) is not None
    # The same bend inward (side 1 as much shorter as it was longer).
    inward, valid = stepped_outline(100.0, -0.2, (0.0, 0.0), -0.1, -0.3, -10.0, 0.02, 4)
    merged = fit_rectangle(inward, valid, 0, 100.0)
    assert merged is not None and merged.long_skew_deg > 7.0
    assert fit_rectangle_past_a_step(inward, valid, merged, 0) is None

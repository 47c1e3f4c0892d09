"""The pattern's length and centre from its cells' pitch (app.pose.cell_pitch): blurred patterns drawn
here from SPEC §3's literal geometry (a 5.5c x 1.5c white frame, cells of c at c/4 from its ends),
measured from an outline made too long and off centre as the blur's bias makes it."""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from app.pose.cell_pitch import cell_pitch
from app.pose.outline import Rectangle, Window
from app.sim.render import CameraModel

pytestmark = pytest.mark.timeout(60)

# Bits 0..4 per side: 1, b1, b2, b3, 0 with side = 4 b1 + 2 b2 + b3 (SPEC §3).
SIDE_BITS = {s: (1, (s >> 2) & 1, (s >> 1) & 1, s & 1, 0) for s in range(1, 7)}
CAMERA = CameraModel.thesis_bench(640, 480)
CAL = CAMERA.to_calibration()
SUPER = 8  # drawn this many times finer, then averaged down: the cells' borders fall between pixels


def drawn(bits, centre, angle, c, blur, reversed_=False, paper=225.0, ink=40.0, board=120.0, noise=0.0):
    """A grey frame with one pattern on the plane Z = 0: bit 0 at the -u end (the +u end when
    `reversed_`), u at `angle`."""
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    along = -u if reversed_ else u

    def poly(x0, x1, y0, y1):
        pts = np.array([centre + x * along + y * n for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))])
        # Pixel k of the frame is the mean of fine pixels 8k..8k+7, centred at 8k + 3.5.
        raw = (CAL.plane_to_raw(pts, 0.0) + 0.5) * SUPER - 0.5
        return np.round(raw).astype(np.int32)

    w, h = CAL.image_size
    big = np.full((h * SUPER, w * SUPER), board, np.float32)
    cv2.fillPoly(big, [poly(-2.75 * c, 2.75 * c, -0.75 * c, 0.75 * c)], paper)
    for k, bit in enumerate(bits):
        if bit == 0:
            cv2.fillPoly(big, [poly((-2.5 + k) * c, (-1.5 + k) * c, -0.5 * c, 0.5 * c)], ink)
    grey = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    grey = cv2.GaussianBlur(grey, (0, 0), blur)
    grey += np.random.default_rng(7).normal(0.0, noise, grey.shape).astype(np.float32)
    return np.clip(np.round(grey), 0, 255).astype(np.uint8)


def outline(centre, angle, c, too_long):
    u = (math.cos(angle), math.sin(angle))
    kept = np.ones((4, 24), bool)
    return Rectangle((float(centre[0]), float(centre[1])), u, 5.5 * c * too_long, 1.5 * c * too_long, kept)


def pattern_px(centre, angle, c):
    u = np.array([math.cos(angle), math.sin(angle)])
    ends = CAL.plane_to_raw(np.array([centre - 2.75 * c * u, centre + 2.75 * c * u]), 0.0)
    return float(np.hypot(*(ends[1] - ends[0])))


def window_around(grey, centre, c):
    raw = CAL.plane_to_raw(np.array([centre]), 0.0)[0]
    half = int(4 * c / 0.65) + 8
    x, y = int(raw[0]) - half, int(raw[1]) - half
    return Window.around(grey, (x, y, 2 * half, 2 * half), margin=0)


def pitch_of(grey, centre, angle, c, bits, *, too_long=1.0, off=0.0, reversed_=False, spread=1.0):
    """cell_pitch of the pattern drawn at `centre`, from an outline `too_long` and `off` mm along u."""
    shifted = centre + off * np.array([math.cos(angle), math.sin(angle)])
    rect = outline(shifted, angle, c, too_long)
    px = pattern_px(centre, angle, c) * too_long
    return cell_pitch(window_around(grey, centre, c), rect, CAL, 0.0, bits, reversed_, spread, px)


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(sorted(SIDE_BITS)),
    st.floats(-math.pi, math.pi),
    st.floats(6.0, 11.0),  # c, mm: cells of 9-17 px
    st.floats(0.8, 2.2),  # blur, px
    st.floats(0.97, 1.04),  # how much longer the outline is than the pattern
    st.booleans(),
    st.floats(-2.0, 2.0),  # the outline's centre off along u, mm
)
@example(4, 0.0, 6.28125, 0.8125, 1.0, False, 0.0)  # found by a fresh CI run (see the centre's check)
def test_the_pitch_gives_the_pattern_s_length_whatever_the_outline_s_bias(
    side, angle, c, blur, too_long, reversed_, off
):
    centre = np.array([205.0, 150.0])
    grey = drawn(SIDE_BITS[side], centre, angle, c, blur, reversed_)
    got = pitch_of(
        grey, centre, angle, c, SIDE_BITS[side], too_long=too_long, off=off, reversed_=reversed_, spread=blur
    )
    assert got is not None
    # Under 1 % where the outline was off by up to 4 %: a fraction of a pixel over the pattern's 50-95
    # px (cells of 9 px under a blur of 2.2 px, a quarter of a cell, are the worst: 0.8 %).
    assert got.length == pytest.approx(5.5 * c, rel=0.01)
    bits = SIDE_BITS[side]
    assert got.steps == 1 + sum(a != b for a, b in itertools.pairwise(bits))
    assert 0 < got.rel_sigma < 0.05
    # The cells' centre, wherever the outline's is: the shift takes the outline's centre back to it,
    # within twice its own sigma and a quarter of a pixel (0.15 mm on this plane); its sigma, a tenth
    # of a mm to a few. Side 4 (one step between cells) on an axis-aligned pattern is the worst case:
    # 0.11-0.12 mm off at a sigma of 0.11 (c 6.3 or 11 mm, blur 0.8 px), where 0.1 had been asserted
    # and a fresh CI run's hypothesis found it; on 2,520 other cases at most 1.12 sigmas.
    assert abs(got.centre_shift + off) <= min(2.0 * got.centre_sigma, 0.15)
    assert 0 < got.centre_sigma < 0.4


def test_its_sigma_grows_with_the_blur_and_shrinks_with_the_cell():
    centre = np.array([205.0, 150.0])

    def sigma(c, blur):
        got = pitch_of(drawn(SIDE_BITS[5], centre, 0.3, c, blur), centre, 0.3, c, SIDE_BITS[5], spread=blur)
        assert got is not None
        return got.rel_sigma

    assert sigma(8.0, 1.0) < sigma(8.0, 2.0)
    assert sigma(10.0, 1.5) < sigma(6.0, 1.5)


def test_two_steps_count_for_less_than_four():
    # Sides 4 and 6 change only once between cells: the outer end and one step, no scatter to check.
    centre = np.array([205.0, 150.0])
    got = {}
    for side in (4, 5):
        got[side] = pitch_of(drawn(SIDE_BITS[side], centre, 0.3, 8.0, 1.5), centre, 0.3, 8.0, SIDE_BITS[side])
    assert got[4] is not None and got[5] is not None
    assert (got[4].steps, got[5].steps) == (2, 4)
    assert got[4].rel_sigma > got[5].rel_sigma


def test_no_step_where_the_cells_should_change_is_no_pitch():
    # A white bar black at its end only (tape over a pattern, a label's edge) taken for side 4: no fall
    # where bit 2 turns black, only the sensor's noise.
    centre = np.array([205.0, 150.0])
    grey = drawn((1, 1, 1, 1, 0), centre, 0.3, 8.0, 1.5, noise=3.0)
    assert pitch_of(grey, centre, 0.3, 8.0, SIDE_BITS[4]) is None

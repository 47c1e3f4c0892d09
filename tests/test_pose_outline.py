"""The pinhole method's outline: sub-pixel edge points and the rectangle fitted to them."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.pose.outline import Window, edge_points, fit_rectangle, initial_quad
from app.pose.vision import VisionOptions, binarize, find_candidates_fast, otsu_threshold, to_grey
from app.sim.render import render
from app.sim.scenes import random_scene

SUPER = 16  # supersampling of the test renders: edges placed to 1/16 px before the area average


def _corners(cx, cy, angle, length, width):
    u = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-u[1], u[0]])
    c = np.array([cx, cy])
    return np.array(
        [
            c - u * length / 2 - n * width / 2,
            c + u * length / 2 - n * width / 2,
            c + u * length / 2 + n * width / 2,
            c - u * length / 2 + n * width / 2,
        ]
    )


def _render(polys, size=(160, 120), blur=0.8, black=40.0, white=170.0, noise=0.0, seed=0):
    """Polygons (pixel coordinates, pixel centres at integers) filled alternately white, black, ...,
    anti-aliased by area, then blurred: a camera's view of a printed pattern."""
    w, h = size
    hi = np.zeros((h * SUPER, w * SUPER), np.uint8)
    for i, poly in enumerate(polys):
        pts = np.round(((np.asarray(poly) + 0.5) * SUPER - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(hi, [pts], 255 if i % 2 == 0 else 0, lineType=cv2.LINE_8, shift=4)
    lo = cv2.resize(hi.astype(np.float32) / 255, (w, h), interpolation=cv2.INTER_AREA)
    lo = cv2.GaussianBlur(lo, (0, 0), blur) if blur else lo
    img = black + (white - black) * lo
    img += np.random.default_rng(seed).normal(0, noise, img.shape) if noise else 0
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _line_distance(points, corners):
    """Each point's distance to the nearest side line of the quad."""
    d = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        d.append(np.abs((points[:, 0] - a[0]) * t[1] - (points[:, 1] - a[1]) * t[0]))
    return np.min(d, axis=0)


def _edges_of(grey):
    binary = binarize(grey, otsu_threshold(grey))
    (cand,) = find_candidates_fast(binary, VisionOptions())
    window = Window.around(grey, cand.bbox, margin=4)
    quad, slack = initial_quad(cand)
    return edge_points(window, quad, slack)


@pytest.mark.parametrize("angle", [0.0, 0.3, 1.1, 2.0])
def test_edge_points_lie_on_the_true_edges_to_a_few_hundredths_of_a_pixel(angle):
    # fillPoly's boundary pixels make the render itself about 1/32 px larger than the polygon.
    outer = _corners(80.3, 60.7, angle, 66.0, 18.0)
    hole = _corners(80.3 + 14 * math.cos(angle), 60.7 + 14 * math.sin(angle), angle, 10.0, 10.0)
    edges = _edges_of(_render([outer, hole], noise=1.0))
    assert edges is not None
    assert edges.valid.mean() > 0.9
    dist = _line_distance(edges.points[edges.valid], outer)
    assert np.median(dist) < 0.06
    assert np.percentile(dist, 95) < 0.12
    assert 30 < edges.black < 50 and 150 < edges.white < 180


@pytest.mark.parametrize(("frame", "blur", "outward"), [(3.0, 0.9, 0.25), (2.0, 0.6, 0.25), (2.0, 0.9, 0.5)])
def test_a_frame_about_as_thin_as_the_blur_still_gives_its_edge(frame, blur, outward):
    """A black cell a frame's width inside the edge (small patterns at 320x240): the frame's peak falls
    short of white, but its fall to the surface is still found; the climb from the cell takes the inner
    half of that fall, so the edge comes out a little outward (measured: 0.16, 0.18 and 0.39 px)."""
    outer = _corners(80.0, 60.0, 0.4, 60.0, 16.0)
    cell = _corners(80.0, 60.0, 0.4, 60.0 - 2 * frame, 16.0 - 2 * frame)
    edges = _edges_of(_render([outer, cell], blur=blur))
    assert edges is not None
    assert edges.valid.mean() > 0.9
    dist = _line_distance(edges.points[edges.valid], outer)
    assert np.median(dist) < outward


def test_no_edge_when_there_is_no_contrast():
    grey = np.full((60, 80), 100, np.uint8)
    window = Window(grey.astype(np.float32), 0, 0, grey)
    quad = _corners(40, 30, 0.2, 40, 12)
    assert edge_points(window, quad) is None


def _side_points(corners, k, noise, rng):
    f = np.linspace(0.15, 0.85, k)
    pts = np.stack([corners[i] + f[:, None] * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
    return pts + rng.normal(0, noise, pts.shape) if noise else pts


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-200, 200),
    st.floats(-200, 200),
    st.floats(-math.pi, math.pi),
    st.floats(20, 150),
    st.floats(0.15, 0.5),
    st.integers(0, 1),
    st.integers(0, 2**31 - 1),
)
def test_fit_rectangle_recovers_the_rectangle(cx, cy, angle, length, aspect, roll, seed):
    width = aspect * length
    corners = _corners(cx, cy, angle, length, width)
    if roll:
        corners = corners[[3, 0, 1, 2]]  # sides 1 and 3 long, u toward side 2
    rng = np.random.default_rng(seed)
    pts = _side_points(corners, 24, 0.0, rng)
    rect = fit_rectangle(pts, np.ones((4, 24), bool), roll, pattern_px=length)
    assert rect is not None
    assert np.allclose(rect.centre, (cx, cy), atol=1e-6 * length)
    assert math.isclose(rect.length, length, rel_tol=1e-9) and math.isclose(rect.width, width, rel_tol=1e-9)
    assert np.allclose(rect.u, (math.cos(angle), math.sin(angle)), atol=1e-9)


@pytest.mark.parametrize("roll", [0, 1])
def test_the_short_sides_lines_and_their_errors_are_what_their_points_scatter(roll):
    # 400 rectangles 100 x 27 with edge noise 0.05: each short side's direction scatters about its
    # true one by the standard error the fit gives it, several times as far as the long sides'.
    corners = _corners(10.0, -5.0, 0.7, 100.0, 27.0)
    if roll:
        corners = corners[[3, 0, 1, 2]]
    rng = np.random.default_rng(5)
    errors, sigmas, long_skews, short_skews = [], [], [], []
    valid = np.ones((4, 24), bool)
    for _ in range(400):
        rect = fit_rectangle(_side_points(corners, 24, 0.05, rng), valid, roll, 100.0, trim=False)
        assert rect is not None and len(rect.short_lines) == 2
        pair = []
        for mx, my, angle, sigma in rect.short_lines:
            d = (angle - (0.7 + math.pi / 2) + math.pi / 2) % math.pi - math.pi / 2
            errors.append(d)
            pair.append(d)
            sigmas.append(sigma)
            assert math.dist((mx, my), (10.0, -5.0)) == pytest.approx(50.0, abs=0.1)
        short_skews.append(math.degrees(abs(pair[0] - pair[1])))
        long_skews.append(rect.long_skew_deg)
        assert rect.skew_deg == pytest.approx(max(rect.long_skew_deg, short_skews[-1]), abs=1e-9)
    assert float(np.std(errors)) == pytest.approx(float(np.median(sigmas)), rel=0.15)
    assert 3 * float(np.median(long_skews)) < float(np.median(short_skews))


@settings(max_examples=80, deadline=None)
@given(
    st.floats(-math.pi, math.pi),
    st.floats(-40.0, 40.0),
    st.floats(-30.0, 30.0),
    st.integers(0, 1),
)
def test_shear_is_both_short_sides_turned_one_way(angle, shear, tilt, roll):
    # A parallelogram (a face seen at a slant) shears both short sides by one angle; a label beside
    # one end tilts that side alone, which is no shear.
    length, width = 100.0, 27.0
    corners = _corners(0.0, 0.0, angle, length, width)
    u = np.array([math.cos(angle), math.sin(angle)])
    sheared = corners + np.outer([-1.0, -1.0, 1.0, 1.0], u) * width / 2 * math.tan(math.radians(shear))
    tilted = corners.copy()
    tilted[[1, 2]] += np.outer([-1.0, 1.0], u) * width / 2 * math.tan(math.radians(tilt))
    for quad, expected in ((sheared, abs(shear)), (tilted, 0.0)):
        if roll:
            quad = quad[[3, 0, 1, 2]]
        points = _side_points(quad, 24, 0.0, None)
        rect = fit_rectangle(points, np.ones((4, 24), bool), roll, length, trim=False)
        assert rect is not None
        # The shared direction leans a little toward the short sides' own (7 % of a shear).
        assert rect.shear_deg == pytest.approx(expected, abs=0.1 * abs(shear) + 1e-6)


def test_fit_rectangle_drops_points_far_off_their_side():
    corners = _corners(10.0, -5.0, 0.7, 100.0, 27.0)
    rng = np.random.default_rng(3)
    pts = _side_points(corners, 24, 0.05, rng)
    n = np.array([-math.sin(0.7), math.cos(0.7)])
    pts[0, 5:9] += 3.0 * n  # a speck on one long side pulls four of its profiles outward
    valid = np.ones((4, 24), bool)
    trimmed = fit_rectangle(pts, valid, 0, pattern_px=100.0)
    untrimmed = fit_rectangle(pts, valid, 0, pattern_px=100.0, trim=False)
    assert trimmed is not None and untrimmed is not None
    assert not trimmed.kept[0, 5:9].any() and trimmed.kept.sum() >= 4 * 24 - 6
    assert np.hypot(*np.subtract(trimmed.centre, (10.0, -5.0))) < 0.02
    assert np.hypot(*np.subtract(untrimmed.centre, (10.0, -5.0))) > 0.1


def test_fit_rectangle_needs_three_points_a_side():
    corners = _corners(0, 0, 0.0, 50.0, 14.0)
    valid = np.ones((4, 24), bool)
    valid[1, 2:] = False
    assert fit_rectangle(_side_points(corners, 24, 0.0, None), valid, 0, pattern_px=50.0) is None


def test_otsu_from_every_fourth_row_separates_like_the_full_histogram():
    for i in range(20):
        scene = random_scene(500 + i, 320, 240)
        grey = to_grey(render(scene.boxes, scene.camera, photometry=scene.photometry, seed=i).image)
        full, _ = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        t = otsu_threshold(grey)
        assert abs(t - full) <= 12
        assert scene.photometry.black + 10 < t < scene.photometry.white - 10

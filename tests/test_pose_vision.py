"""SPEC §4 image-processing steps, each on its own."""

import math
from collections import deque

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from app.pose import vision as V
from app.pose.pattern import pattern_cells_mask


def reference_labels(binary: np.ndarray) -> np.ndarray:
    """8-connected labeling by breadth-first search: slow, obviously right."""
    h, w = binary.shape
    labels = np.zeros((h, w), int)
    n = 0
    for y in range(h):
        for x in range(w):
            if binary[y, x] and not labels[y, x]:
                n += 1
                labels[y, x] = n
                q = deque([(y, x)])
                while q:
                    cy, cx = q.popleft()
                    for dy in (-1, 0, 1):
                        for dx in (-1, 0, 1):
                            ny, nx = cy + dy, cx + dx
                            if 0 <= ny < h and 0 <= nx < w and binary[ny, nx] and not labels[ny, nx]:
                                labels[ny, nx] = n
                                q.append((ny, nx))
    return labels


@settings(max_examples=60, deadline=None)
@given(arrays(np.uint8, st.tuples(st.integers(1, 24), st.integers(1, 24)), elements=st.integers(0, 1)))
def test_labeling_matches_8_connected_reference(binary):
    n, labels, stats = V.label_components(binary)
    ref = reference_labels(binary)
    assert n - 1 == ref.max()
    # Same partition: a bijection between label sets.
    pairs = {(a, b) for a, b in zip(labels.ravel(), ref.ravel(), strict=True)}
    assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs})
    assert stats[1:, cv2.CC_STAT_AREA].sum() == binary.sum()


def test_diagonal_neighbours_are_connected():
    b = np.eye(5, dtype=np.uint8)
    n, _, _ = V.label_components(b)
    assert n == 2


def test_grey_is_ntsc_luma():
    img = np.zeros((1, 3, 3), np.uint8)
    img[0, 0] = (0, 0, 255)  # red, BGR
    img[0, 1] = (0, 255, 0)
    img[0, 2] = (255, 0, 0)
    assert V.to_grey(img).ravel().tolist() == [round(0.299 * 255), round(0.587 * 255), round(0.114 * 255)]


def bimodal(rng, black, white, n=4000):
    vals = np.concatenate([rng.normal(black, 6, n), rng.normal(white, 6, n // 4)])
    return np.clip(vals, 0, 255).astype(np.uint8).reshape(1, -1)


@settings(max_examples=40, deadline=None)
@given(st.integers(10, 90), st.integers(140, 245), st.integers(0, 2**31 - 1))
def test_thresholds_split_two_peaks_and_follow_gain(black, white, seed):
    img = bimodal(np.random.default_rng(seed), black, white)
    otsu = V.otsu_threshold(img)
    assert black < otsu < white
    valley = V.valley_threshold(img)
    assert black + 10 < valley < white - 10
    # A darker frame (auto gain) moves the threshold with it.
    darker = (img.astype(float) * 0.6).astype(np.uint8)
    assert V.otsu_threshold(darker) < otsu


def test_fill_holes_centre_and_holes():
    mask = np.zeros((20, 40), np.uint8)
    mask[5:15, 5:35] = 1
    mask[8:12, 10:14] = 0
    mask[8:12, 20:24] = 0
    assert V.count_holes(mask) == 2
    filled = V.fill_holes(mask)
    assert filled[5:15, 5:35].all() and filled.sum() == 300
    cx, cy, area = V.centre_of_area(filled)
    assert (cx, cy, area) == pytest.approx((19.5, 9.5, 300))


def test_hole_open_to_the_border_is_not_a_hole():
    mask = np.ones((10, 10), np.uint8)
    mask[3:6, 0:5] = 0
    assert V.count_holes(mask) == 0
    assert V.fill_holes(mask).sum() == mask.sum()


@pytest.mark.parametrize("deg", [-80, -45, -10, 0, 20, 60, 89])
def test_axis_of_least_second_moment(deg):
    img = np.zeros((200, 200), np.uint8)
    box = cv2.boxPoints(((100, 100), (120, 30), deg)).astype(np.int32)
    cv2.fillConvexPoly(img, box, 1)
    theta = math.degrees(V.axis_angle(img))
    diff = (theta - deg + 90) % 180 - 90
    assert abs(diff) < 1.0


def pattern_image(side: int, angle_deg: float, cell_px: int = 16, size=(240, 320)) -> np.ndarray:
    tex = pattern_cells_mask(side, cell_px)
    h, w = size
    m = cv2.getRotationMatrix2D((tex.shape[1] / 2, tex.shape[0] / 2), angle_deg, 1.0)
    m[:, 2] += (w / 2 - tex.shape[1] / 2, h / 2 - tex.shape[0] / 2)
    warped = cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_LINEAR)
    return (20 + warped * 200).astype(np.uint8)


@pytest.mark.parametrize("side", range(1, 7))
@pytest.mark.parametrize("angle", [0, 37, 145, 260])
def test_thesis_read_gives_side_and_offset(side, angle):
    grey = pattern_image(side, angle)
    thr = V.otsu_threshold(grey)
    cands = V.find_candidates(V.binarize(grey, thr))
    assert len(cands) == 1
    read = V.thesis_read(grey.astype(np.float32), cands[0], thr, 200)
    assert read.side() == side
    _, reversed_, _ = read.oriented()
    # Image y is down, so an image rotation of +angle (counter-clockwise on screen) reads at -angle.
    read_dir = math.degrees(cands[0].theta) + (180 if reversed_ else 0)
    assert abs((read_dir + angle + 180) % 360 - 180) < 2.0


def test_fast_and_labeling_isolation_agree():
    grey = pattern_image(3, 20)
    thr = V.otsu_threshold(grey)
    b = V.binarize(grey, thr)
    slow, fast = V.find_candidates(b), V.find_candidates_fast(b * 255)
    assert len(slow) == len(fast) == 1
    assert slow[0].centre == pytest.approx(fast[0].centre, abs=0.6)
    assert slow[0].holes == fast[0].holes == 2


def test_isolation_rejects_specks_holeless_blobs_and_border_blobs():
    img = np.zeros((120, 200), np.uint8)
    cv2.circle(img, (20, 20), 2, 1, -1)  # speck
    img[50:70, 30:100] = 1  # a white rectangle without cells: a label, a glint
    img[0:20, 150:199] = 1  # touches the border
    img[5:15, 160:170] = 0
    img[90:100, 110:195] = 1  # long thin bar with a hole: aspect far from 3.67 -> not a pattern
    img[93:97, 150:152] = 0
    for find in (V.find_candidates, V.find_candidates_fast):
        assert find(img * 255) == []


def test_classify_samples_mixed_is_invalid():
    assert V.classify_samples(np.array([200.0, 210.0]), 100, 180)[0] == 1
    assert V.classify_samples(np.array([20.0, 30.0]), 100, 180)[0] == 0
    assert V.classify_samples(np.array([20.0, 200.0]), 100, 180)[0] is None


def test_cell_read_validity():
    assert not V.CellRead((1, 0, 1, 1, 1), (0.5,) * 5).valid  # both ends white
    r = V.CellRead((0, 1, 1, 0, 1), (0.5,) * 5)  # reversed read of side 3
    assert r.valid and r.side() == 3 and r.oriented()[1] is True

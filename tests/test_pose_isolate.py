"""The bounded-cost isolation of app.pose.isolate: the two ways to the same candidates, and noise
blanked before any contour work. Scenes from tests/shelf_render.py (SPEC §3's literal geometry)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from shelf_render import fully_visible, render, shelf_scene

from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import Unposed, _cell_sizes, _supports_cached, analyse_frame
from app.pose.isolate import (
    _candidates_from_contours,
    _candidates_from_labels,
    few_edges,
    local_binary,
    noise_mask,
)
from app.pose.vision import VisionOptions, binarize, otsu_threshold, to_grey

pytestmark = pytest.mark.timeout(120)


def _local(seed: int):
    scene = shelf_scene(seed, (640, 480))
    grey = to_grey(render(scene))
    cal = calibration_from_dict(scene.camera.calibration_doc())
    dims = tuple(Dims(*b.dims) for b in scene.boxes)
    supports = [_supports_cached(dims, i) for i in range(len(dims))]
    cell_px, on_surface = _cell_sizes(cal, dims, supports)
    return local_binary(grey, math.sqrt(on_surface[0] * on_surface[1])), cell_px


@pytest.mark.parametrize("seed", [51001, 51003, 51009])
def test_contours_and_labels_give_the_same_candidates(seed):
    binary, cell_px = _local(seed)
    assert few_edges(binary)  # the shelf's local binary image takes the contour way
    by_contours = _candidates_from_contours(binary, cell_px, VisionOptions(), 200, 1, counts := [])
    by_labels = _candidates_from_labels(binary, cell_px, VisionOptions(), 200, 1, counts)
    assert counts[0] == counts[1] > 0  # the same components counted
    assert by_contours, "the scene has patterns"

    def key(c):
        return (c.bbox, c.holes, round(c.area, 6), round(c.centre[0], 6), round(c.centre[1], 6))

    assert sorted(map(key, by_contours)) == sorted(map(key, by_labels))


def test_noise_mask_blanks_uniform_noise_and_nothing_of_a_scene():
    rng = np.random.default_rng(3)
    grey = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    keep = noise_mask(binarize(grey, otsu_threshold(grey)))
    assert keep is not None and int(keep.max()) == 0  # every tile, the last partial ones too
    for seed in range(51000, 51006):
        grey = to_grey(render(shelf_scene(seed, (640, 480))))
        assert noise_mask(binarize(grey, otsu_threshold(grey))) is None


@pytest.mark.parametrize("block", [2, 3, 4, 6, 9])
def test_noise_mask_blanks_noise_of_blocks_up_to_9_px(block):
    # What JPEG at low quality makes of sensor noise: each pass would find pattern-sized blobs in it.
    rng = np.random.default_rng(block)
    small = rng.integers(0, 2, (800 // block + 1, 1280 // block + 1), dtype=np.uint8)
    binary = cv2.resize(small, (1280, 800), interpolation=cv2.INTER_NEAREST)
    keep = noise_mask(binary)
    assert keep is not None and keep.shape == binary.shape
    assert cv2.countNonZero(keep) == 0


@pytest.mark.parametrize("size,harsh", [((1920, 1080), False), ((640, 480), True)])
def test_the_noise_test_costs_no_pattern_of_a_shelf_scene(size, harsh, monkeypatch):
    # A flat face whose grey sits at the frame's threshold binarizes to noise in a tile or two (seed
    # 52007 at 1080p): blanked, it must not cut into a pattern.
    import app.pose.estimate as estimate

    for seed in range(52000, 52012):
        scene = shelf_scene(seed, size, harsh=harsh)
        image = render(scene)
        cal = calibration_from_dict(scene.camera.calibration_doc())
        dims = [Dims(*b.dims) for b in scene.boxes]
        with monkeypatch.context() as m:
            m.setattr(estimate, "noise_mask", lambda binary: None)
            unmasked = analyse_frame(image, cal, dims)
        analysis = analyse_frame(image, cal, dims)
        noise = [r.reason for r in analysis.rejections if r.reason.startswith("noise")]
        assert noise in ([], ["noise: 0% of the frame not searched"]), (seed, noise)
        assert [(d.image_px, d.side) for d in analysis.detections] == [
            (d.image_px, d.side) for d in unmasked.detections
        ], seed


def test_noise_mask_spares_stripes_that_change_one_way_only():
    stripes = np.zeros((240, 320), np.uint8)
    stripes[:, ::2] = 1  # a barcode of 1 px bars: every pair differs along the rows, none across
    assert noise_mask(stripes) is None


def test_patterns_beside_a_noise_patch_are_still_posed():
    scene = shelf_scene(51004, (640, 480))
    image = render(scene)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    dims = [Dims(*b.dims) for b in scene.boxes]
    clean = analyse_frame(image, cal, dims)
    # Noise over the left quarter, where no posed pattern is; the rest of the frame unchanged.
    left = [d for d in clean.detections if d.image_px[0] < 200]
    rest = [d for d in clean.detections if d.image_px[0] >= 200]
    assert rest and not left, "pick a scene with patterns right of the patch only"
    noisy = image.copy()
    noisy[:, :160] = np.random.default_rng(5).integers(0, 256, (480, 160, 3), dtype=np.uint8)
    analysis = analyse_frame(noisy, cal, dims)
    assert sorted(round(d.image_px[0], 1) for d in analysis.detections) == sorted(
        round(d.image_px[0], 1) for d in rest
    )
    assert any(r.reason.startswith("noise:") for r in analysis.rejections)
    assert any(fully_visible(scene, i) for i in range(len(scene.boxes)))


def test_a_noise_frame_is_not_searched():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (800, 1280, 3), dtype=np.uint8)
    scene = shelf_scene(7, (1280, 800), n_boxes=3, same_sku=False, stack=False)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    analysis = analyse_frame(noise, cal, [Dims(240.0, 180.0, 120.0), Dims(200.0, 150.0, 100.0)])
    assert analysis.detections == []
    assert analysis.candidates == 0
    assert [r.reason for r in analysis.rejections] == ["noise: 100% of the frame not searched"]
    assert [r.kind for r in analysis.rejections] == [Unposed.NOISE]

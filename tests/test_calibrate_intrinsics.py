"""Intrinsic calibration on synthetic renders of the board through known cameras; the intrinsics file."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from app.calibrate.board import BoardDetector, BoardSpec
from app.calibrate.intrinsics import (
    IntrinsicsError,
    calibrate_views,
    cell_name,
    coverage,
)
from app.calibrate.schema import intrinsics_document, intrinsics_from_dict, load_intrinsics
from app.calibrate.surface import board_pose
from app.calibrate.synthetic import Intrinsics, random_intrinsics, render_views, view_poses
from app.pose.calibration import CalibrationError

SPEC = BoardSpec(squares_x=7, squares_y=5, square_mm=30, marker_mm=22)


@pytest.fixture(scope="module")
def detector() -> BoardDetector:
    return BoardDetector(SPEC)


def _views(detector, intr, n, seed):
    rng = np.random.default_rng(seed)
    images = render_views(intr, SPEC, view_poses(intr, SPEC, n, rng), seed=seed)
    return [(f"view{i:02d}.png", detector.detect(img), None) for i, img in enumerate(images)]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", [3, 11])
def test_recovers_a_random_camera_from_15_views(detector, seed):
    intr = random_intrinsics(np.random.default_rng(seed))
    res = calibrate_views(detector, _views(detector, intr, 15, seed), intr.image_size)
    k, kt = res.camera_matrix, intr.camera_matrix
    assert res.used == 15
    assert res.rms < 0.3
    assert abs(k[0, 0] / kt[0, 0] - 1) < 0.005 and abs(k[1, 1] / kt[1, 1] - 1) < 0.005
    assert abs(k[0, 2] - kt[0, 2]) < 2.0 and abs(k[1, 2] - kt[1, 2]) < 2.0
    # OpenCV's own uncertainty is honest: the error is within 4 of its standard deviations.
    assert abs(k[0, 2] - kt[0, 2]) < 4 * res.std_dev["cx"] and abs(k[1, 2] - kt[1, 2]) < 4 * res.std_dev["cy"]
    # The distortion is checked where it matters, by what it predicts: a new view of the board (corners
    # near the image's edge), posed with the recovered camera, must fit its corners as well as the true one.
    rng = np.random.default_rng(seed + 100)
    held_out = render_views(intr, SPEC, view_poses(intr, SPEC, 3, rng, fill=(0.6, 0.9)), seed=seed + 100)
    for img in held_out:
        det = detector.detect(img)
        _, _, rms_rec = board_pose(det, k, res.dist_coeffs)
        _, _, rms_true = board_pose(det, kt, intr.dist_coeffs)
        assert rms_rec < 0.3 and rms_rec < rms_true + 0.1
    assert res.warnings == []
    assert all(v.rms is not None and v.rms < 0.3 for v in res.views)


@pytest.mark.timeout(60)
def test_warns_for_few_views_and_uncovered_image(detector):
    k = np.array([[700.0, 0, 319.5], [0, 700.0, 239.5], [0, 0, 1]])
    intr = Intrinsics(k, np.array([-0.1, 0.02, 0, 0, 0]), (640, 480))
    # Five small views of the board, all in the top-left of the image.
    poses = []
    for i in range(5):
        r = cv2.Rodrigues(np.array([0.35 * (-1) ** i, 0.3, 0.05 * i]))[0]
        t = np.array([-300.0 + 10 * i, -230.0 + 5 * i, 900.0 + 30 * i])
        poses.append((r, t))
    images = render_views(intr, SPEC, poses, seed=1)
    views = [(f"v{i}", detector.detect(im), None) for i, im in enumerate(images)]
    res = calibrate_views(detector, views, intr.image_size)
    assert res.used == 5
    text = " | ".join(res.warnings)
    assert "only 5 usable view(s)" in text
    assert "bottom-right" in text and "no corner in the" in text
    assert (0, 0) not in res.empty_cells and (2, 2) in res.empty_cells


def test_unusable_views_are_reported_not_fatal(detector):
    intr = random_intrinsics(np.random.default_rng(2))
    views = _views(detector, intr, 6, 2)
    blank = detector.detect(np.zeros((480, 640, 3), np.uint8))
    views += [("blank.png", blank, None), ("missing.png", None, "cannot read: no such file")]
    res = calibrate_views(detector, views, intr.image_size)
    skipped = {v.name: v.skipped for v in res.views if v.skipped}
    assert skipped["missing.png"] == "cannot read: no such file"
    assert "only 0 corners" in skipped["blank.png"]
    assert res.used == 6
    with pytest.raises(IntrinsicsError, match="no usable view among 2") as info:
        calibrate_views(detector, views[-2:], intr.image_size)
    assert [v.name for v in info.value.views] == ["blank.png", "missing.png"]


def test_coverage_counts_cells():
    pts = np.array([[0.0, 0.0], [639.0, 479.0], [320.0, 240.0], [330.0, 250.0]])
    counts = coverage([pts], (640, 480))
    assert counts[0, 0] == 1 and counts[2, 2] == 1 and counts[1, 1] == 2 and counts.sum() == 4
    assert cell_name(0, 0) == "top-left" and cell_name(1, 1) == "centre" and cell_name(2, 1) == "middle-right"


def test_intrinsics_file_schema(tmp_path):
    k = np.array([[700.0, 0, 320], [0, 701.0, 240], [0, 0, 1]])
    doc = intrinsics_document(k, np.array([-0.1, 0.01, 0, 0, 0]), (640, 480), 0.12, 14, SPEC)
    path = tmp_path / "intr.json"
    path.write_text(json.dumps(doc))
    back = load_intrinsics(path)
    assert np.allclose(back.camera_matrix, k) and back.image_size == (640, 480) and back.board == SPEC
    with pytest.raises(CalibrationError, match="tvec"):
        intrinsics_from_dict({**doc, "tvec": [0, 0, 1]})  # extra keys are an error
    with pytest.raises(CalibrationError, match="dist_coeffs"):
        intrinsics_from_dict({**doc, "dist_coeffs": [0.1, 0.2, 0.3]})
    with pytest.raises(CalibrationError, match="model"):
        intrinsics_from_dict({**doc, "model": "fov"})
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="not JSON"):
        load_intrinsics(path)
    # A pinhole file serves as intrinsics too.
    pin = {
        "model": "pinhole",
        "units": "mm",
        "image_size": [640, 480],
        "camera_matrix": k.tolist(),
        "dist_coeffs": [0, 0, 0, 0, 0],
        "rvec": [3.14, 0, 0],
        "tvec": [0, 0, 600],
    }
    assert intrinsics_from_dict(pin).board is None


@pytest.mark.timeout(60)
def test_rational_model_gives_8_coefficients(detector):
    intr = random_intrinsics(np.random.default_rng(4))
    res = calibrate_views(detector, _views(detector, intr, 10, 4), intr.image_size, dist_model="rational")
    assert res.dist_coeffs.shape == (8,)
    assert res.rms < 0.3

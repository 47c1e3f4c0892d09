"""`rfid-pose detect` and `rfid-pose pattern` as a user runs them: real processes, real files."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.png import read_png_dpi
from app.pose.dims import Dims
from app.pose.estimate import estimate_poses
from app.pose.pattern import face_size
from app.pose.rotation import rotation_angle_deg
from app.printing import MARGIN_MM
from app.sim.render import BoxPlacement, CameraModel, TexturedQuad, face_quads, render

SAMPLES = Path(__file__).resolve().parents[1] / "app" / "samples"


def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=timeout
    )


def test_detect_on_the_bundled_sample():
    truth = json.loads((SAMPLES / "shelf_truth.json").read_text())
    r = cli(
        "detect",
        str(SAMPLES / "shelf.png"),
        "--calibration",
        str(SAMPLES / "shelf_calibration.json"),
        "--dims",
        *map(str, truth["dims"]),
        "--epc",
        truth["epc"].lower(),
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    line = json.loads(lines[0])
    assert set(line) == {"image", "poses", "error", "elapsed_ms"}
    assert line["error"] is None and line["elapsed_ms"] > 0
    (pose,) = line["poses"]
    assert pose["epc"] == truth["epc"] and pose["side"] == truth["side"] and pose["units"] == "mm"
    assert np.linalg.norm(np.array(pose["P"]) - truth["P"]) < 0.25
    assert rotation_angle_deg(np.array(pose["R"]), np.array(truth["R"])) < 0.3
    assert pose["urn"] == "urn:epc:id:sgtin:0614141.812345.12345"
    assert pose["captured_at"].endswith("Z") or pose["captured_at"].endswith("+00:00")


def test_detect_lines_in_input_order_and_no_pose_is_not_an_error(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((480, 640, 3), np.uint8))
    sample = str(SAMPLES / "shelf.png")
    r = cli(
        "detect",
        str(blank),
        sample,
        "--calibration",
        str(SAMPLES / "shelf_calibration.json"),
        "--dims",
        "152",
        "101.6",
        "50.8",
        "--method",
        "thesis",
    )
    assert r.returncode == 0, r.stderr
    first, second = (json.loads(x) for x in r.stdout.splitlines())
    assert first["image"] == str(blank) and first["poses"] == [] and "no pattern" in first["error"]
    assert second["image"] == sample and second["poses"][0]["method"] == "thesis"


@pytest.mark.parametrize(
    "args",
    [
        ["--dims", "1", "0", "2"],
        ["--dims", "1", "2"],
        ["--dims", "152", "101.6", "50.8", "--epc", "not-an-epc"],
        ["--dims", "152", "101.6", "50.8", "--method", "magic"],
        ["--dims", "152", "101.6", "50.8", "--calibration", "/nonexistent.json"],
    ],
)
def test_detect_bad_arguments_are_one_line_errors(args):
    base = ["detect", str(SAMPLES / "shelf.png")]
    if "--calibration" not in args:
        base += ["--calibration", str(SAMPLES / "shelf_calibration.json")]
    r = cli(*base, *args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert (
        r.stderr.strip().splitlines()[-1].startswith(("rfid-pose detect: error:", "usage:"))
        or "error:" in r.stderr
    )


def test_detect_unreadable_file_and_bad_calibration(tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    r = cli(
        "detect", str(junk), "--calibration", str(SAMPLES / "shelf_calibration.json"), "--dims", "1", "2", "3"
    )
    assert r.returncode == 2 and "cannot read image" in r.stderr and "Traceback" not in r.stderr
    assert json.loads(r.stdout)["error"].startswith("cannot read image")
    bad = tmp_path / "cal.json"
    bad.write_text(json.dumps({"model": "pinhole", "units": "mm"}))
    r = cli("detect", str(SAMPLES / "shelf.png"), "--calibration", str(bad), "--dims", "1", "2", "3")
    assert r.returncode == 2 and "image_size" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_pattern_writes_six_faces_at_true_scale(tmp_path):
    r = cli("pattern", "--dims", "4", "6", "2", "--units", "in", "--out", str(tmp_path), "--dpi", "200")
    assert r.returncode == 0, r.stderr
    pngs = sorted(tmp_path.glob("*.png"))
    svgs = sorted(tmp_path.glob("*.svg"))
    assert len(pngs) == len(svgs) == 6
    dims_mm = Dims.sorted(4 * 25.4, 6 * 25.4, 2 * 25.4)
    for png in pngs:
        side = int(png.name[4])
        assert read_png_dpi(png) == pytest.approx(200, abs=0.01)
        img = cv2.imread(str(png))
        long_mm, short_mm = face_size(dims_mm, side)
        assert img.shape[1] == pytest.approx((long_mm + 2 * MARGIN_MM) * 200 / 25.4, abs=1)
        assert img.shape[0] == pytest.approx((short_mm + 2 * MARGIN_MM) * 200 / 25.4, abs=1)
    svg = (tmp_path / "side3_right.svg").read_text()
    assert 'width="176.400mm"' in svg and "side 3" in svg  # 6 in + 2 x 12 mm margin


def test_pattern_bad_dims():
    r = cli("pattern", "--dims", "1", "-2", "3", "--out", "/tmp/x")
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.parametrize("side", [2, 3, 5])
def test_printed_pattern_rendered_through_the_camera_reads_back(tmp_path, side):
    dims = Dims(150.0, 100.0, 60.0)
    r = cli("pattern", "--dims", "150", "100", "60", "--out", str(tmp_path), "--dpi", "100")
    assert r.returncode == 0
    png = next(tmp_path.glob(f"side{side}_*.png"))
    sheet = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255
    m = round(MARGIN_MM * 100 / 25.4)
    face = sheet[m:-m, m:-m]  # the printed face, cut along the cut line
    box = BoxPlacement(dims, side, 40.0, 200, 150)
    quads = []
    for s, q in face_quads(box):
        quads.append(TexturedQuad(q.corners, face, q.normal) if s == side else q)
    cam = CameraModel.thesis_bench(640, 480, tilt_deg=8)
    image = render([], cam, extra_quads=quads, seed=1).image
    dets = estimate_poses(image, cam.to_calibration(), dims)
    assert [d.side for d in dets] == [side]
    assert abs((dets[0].phi_deg - 40.0 + 180) % 360 - 180) < 1.0

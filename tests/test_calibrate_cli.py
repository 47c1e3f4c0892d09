"""`rfid-pose calibrate …` end to end: files written, reports printed, one-line errors with exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from app.calibrate.board import BoardSpec
from app.calibrate.synthetic import Intrinsics, render_views, shelf_board_quad, view_poses
from app.cli import main
from app.png import png_dpi
from app.pose.calibration import load_calibration
from app.pose.rotation import rotation_angle_deg
from app.sim.render import CameraModel, render_quads

SPEC = BoardSpec(squares_x=7, squares_y=5, square_mm=30, marker_mm=22)
BOARD_ARGS = ["--squares", "7x5", "--square-mm", "30", "--marker-mm", "22"]
FOV_OK = [
    "--units",
    "in",
    "--image-size",
    "320",
    "240",
    "--l-fov",
    "16",
    "--w-fov",
    "12",
    "--alpha1",
    "70",
    "--alpha2",
    "80",
    "--beta1",
    "75",
    "--beta2",
    "75",
]


def _run(capsys, *argv):
    code = main(["calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def _cli(*argv, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "app", "calibrate", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cwd,
    )


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Views of the board and one of it on the shelf, through a known camera, as PNG files."""
    d = tmp_path_factory.mktemp("views")
    cam = CameraModel.thesis_bench(
        640, 480, tilt_deg=9.0, tilt_dir_deg=70.0, dist_coeffs=(-0.2, 0.05, 0.001, -0.001, 0.0)
    )
    intr = Intrinsics(cam.camera_matrix, cam.dist_coeffs, cam.image_size)
    rng = np.random.default_rng(7)
    for i, img in enumerate(render_views(intr, SPEC, view_poses(intr, SPEC, 10, rng), seed=7)):
        cv2.imwrite(str(d / f"view{i:02d}.png"), img)
    shelf = render_quads([shelf_board_quad(SPEC, origin=(250.0, 60.0), rotate_deg=90)], cam, rng=rng)
    cv2.imwrite(str(d / "shelf.png"), shelf)
    return d, cam


@pytest.mark.timeout(60)
def test_board_writes_svg_png_and_board_json(tmp_path, capsys):
    code, out, err = _run(capsys, "board", "--out", tmp_path / "b", "--dpi", "150")
    assert code == 0, err
    files = sorted(p.name for p in (tmp_path / "b").iterdir())
    assert files == [
        "board.json",
        "charuco_7x5_30mm_22mm_DICT_4X4_50.png",
        "charuco_7x5_30mm_22mm_DICT_4X4_50.svg",
    ]
    assert png_dpi((tmp_path / "b" / files[1]).read_bytes()) == pytest.approx(150, abs=0.03)
    assert BoardSpec.model_validate_json((tmp_path / "b" / "board.json").read_text()) == SPEC
    assert "210 x 150 mm" in out


@pytest.mark.timeout(90)
def test_intrinsics_surface_check_round(scene, tmp_path, capsys):
    d, cam = scene
    (d / "broken.png").write_bytes(b"not a png")
    intr_file = tmp_path / "intr.json"
    images = [*sorted(str(p) for p in d.glob("view*.png")), str(d / "broken.png")]
    code, out, err = _run(capsys, "intrinsics", *images, *BOARD_ARGS, "--out", intr_file)
    assert code == 0, err
    lines = out.splitlines()
    assert sum("corners" in line and "RMS" in line for line in lines) == 10  # one line per used image
    assert any("broken.png" in line and "skipped: cannot read" in line for line in lines)
    assert "fx " in out and "dist " in out
    doc = json.loads(intr_file.read_text())
    assert doc["model"] == "intrinsics" and doc["views"] == 10 and doc["rms"] < 0.3
    assert abs(doc["camera_matrix"][0][0] / cam.camera_matrix[0, 0] - 1) < 0.005
    # The board comes from the intrinsics file; the frame from the options.
    cal_file = tmp_path / "cal.json"
    code, out, err = _run(
        capsys,
        "surface",
        d / "shelf.png",
        "--intrinsics",
        intr_file,
        "--origin-offset",
        "250",
        "60",
        "--rotate",
        "90",
        "--out",
        cal_file,
    )
    assert code == 0, err
    cal = load_calibration(cal_file)
    true = cam.to_calibration()
    assert rotation_angle_deg(cal.rotation, true.rotation) < 0.5
    assert np.linalg.norm(cal.camera_centre - true.camera_centre) < 8.0
    assert "RMS" in out and "tilted" in out
    code, out, err = _run(
        capsys, "check", d / "shelf.png", "--calibration", cal_file, "--zone", "50", "50", "200", "150"
    )
    assert code == 0, err
    overlay = cv2.imread(str(d / "shelf_check.png"))
    assert overlay is not None and overlay.shape == (480, 640, 3)
    assert "surface seen" in out


def test_intrinsics_with_no_usable_view_exits_2(tmp_path, capsys):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((480, 640, 3), np.uint8))
    code, out, err = _run(
        capsys, "intrinsics", blank, tmp_path / "missing.png", *BOARD_ARGS, "--out", tmp_path / "i.json"
    )
    assert code == 2
    assert (
        "blank.png: skipped: only 0 corners" in out
        and "missing.png: skipped: cannot read: no such file" in out
    )
    assert err.strip().count("\n") == 0 and "no usable view" in err
    assert not (tmp_path / "i.json").exists()


def test_board_options_must_be_complete(tmp_path, capsys):
    code, _, err = _run(
        capsys, "intrinsics", tmp_path / "x.png", "--squares", "7x5", "--out", tmp_path / "i.json"
    )
    assert code == 2 and "--square-mm, --marker-mm" in err
    code, _, err = _run(
        capsys,
        "intrinsics",
        tmp_path / "x.png",
        *BOARD_ARGS,
        "--marker-mm",
        "40",
        "--out",
        tmp_path / "i.json",
    )
    assert code == 2 and "marker_mm (40) must be smaller than square_mm (30)" in err


def test_fov_writes_a_loadable_file(tmp_path, capsys):
    out_file = tmp_path / "fov.json"
    back = np.degrees(np.arctan2(24.0, 12.0 - 24.0 / np.tan(np.radians(70))))
    right = np.degrees(np.arctan2(24.0, 16.0 - 24.0 / np.tan(np.radians(75))))
    args = [a if a not in ("80",) else f"{back:.4f}" for a in FOV_OK]
    args[args.index("--beta2") + 1] = f"{right:.4f}"
    code, out, err = _run(capsys, "fov", *args, "--k=-1e-6", "--out", out_file)
    assert code == 0, err
    cal = load_calibration(out_file)
    assert cal.model == "fov" and cal.units == "in"
    assert "24" in out


@pytest.mark.timeout(60)
def test_subprocess_one_line_errors(tmp_path):
    # Angles that describe no camera.
    r = _cli("fov", *FOV_OK[:-2], "--beta2", "40", "--out", tmp_path / "f.json")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("rfid-pose calibrate: error: alpha1/alpha2")
    assert not (tmp_path / "f.json").exists()
    # An image that does not exist, for a surface.
    intr = tmp_path / "intr.json"
    intr.write_text(
        json.dumps(
            {
                "model": "intrinsics",
                "image_size": [640, 480],
                "camera_matrix": [[900, 0, 320], [0, 900, 240], [0, 0, 1]],
                "dist_coeffs": [0, 0, 0, 0, 0],
                "rms": 0.1,
                "views": 10,
            }
        )
    )
    r = _cli(
        "surface", tmp_path / "nope.png", "--intrinsics", intr, *BOARD_ARGS, "--out", tmp_path / "c.json"
    )
    assert r.returncode == 2
    assert r.stderr.strip() == f"rfid-pose calibrate: error: {tmp_path / 'nope.png'}: no such file"
    # A black image: no board.
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.zeros((480, 640, 3), np.uint8))
    r = _cli("surface", black, "--intrinsics", intr, *BOARD_ARGS, "--out", tmp_path / "c.json")
    assert r.returncode == 2 and "board not found" in r.stderr and r.stderr.count("\n") == 1
    # A calibration file with a bad field, for a check.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"model": "pinhole", "units": "mm"}))
    r = _cli("check", black, "--calibration", bad)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "camera_matrix" in r.stderr

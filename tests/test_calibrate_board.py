"""The ChArUco board: definition, print (SVG / PNG at true scale), detection in prints and renders."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from app.calibrate.board import (
    BoardDetector,
    BoardSpec,
    PrintLayout,
    board_raster,
    board_svg,
)
from app.calibrate.synthetic import Intrinsics, render_board_view
from app.png import png_dpi, png_with_dpi

SPEC = BoardSpec(squares_x=7, squares_y=5, square_mm=30, marker_mm=22)


def test_spec_validation_names_the_problem():
    with pytest.raises(ValidationError, match="marker_mm"):
        BoardSpec(squares_x=7, squares_y=5, square_mm=20, marker_mm=22)
    with pytest.raises(ValidationError, match="unknown ArUco dictionary"):
        BoardSpec(squares_x=7, squares_y=5, square_mm=30, marker_mm=22, dictionary="DICT_9X9_1")
    with pytest.raises(ValidationError, match="needs 60 markers"):
        BoardSpec(squares_x=12, squares_y=10, square_mm=30, marker_mm=22, dictionary="DICT_4X4_50")
    with pytest.raises(ValidationError, match="extra"):
        BoardSpec.model_validate({**SPEC.model_dump(), "colour": "red"})
    assert SPEC.size_mm == (210.0, 150.0)
    assert SPEC.corner_count == 24


def test_squares_match_opencv_layout():
    # 17 white squares carry markers, 18 are black, in a checkerboard (top-left black for 7x5).
    sq = SPEC.squares()
    assert sum(m for *_, m in sq) == 17
    for c, r, has_marker in sq:
        assert has_marker == ((c + r) % 2 == 1)


def _svg_rects(svg: str) -> tuple[ET.Element, list[tuple[float, float, float, float]]]:
    root = ET.fromstring(svg)
    ns = "{http://www.w3.org/2000/svg}"
    rects = []
    for g in root.iter(f"{ns}g"):
        if g.get("fill") == "#000":
            for r in g.iter(f"{ns}rect"):
                x, y, w, h = (float(r.get(k)) for k in ("x", "y", "width", "height"))
                rects.append((x, y, x + w, y + h))
    return root, rects


def _rasterise(rects, page_mm, px_per_mm):
    w, h = round(page_mm[0] * px_per_mm), round(page_mm[1] * px_per_mm)
    img = np.full((h * 4, w * 4), 255, np.uint8)
    s = 4 * px_per_mm
    for x0, y0, x1, y1 in rects:
        pts = np.round(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) * s * 16 - 8).astype(np.int32)
        cv2.fillPoly(img, [pts], 0, cv2.LINE_8, shift=4)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


@pytest.mark.timeout(30)
def test_svg_is_true_scale_and_detects_as_the_board():
    svg = board_svg(SPEC, margin_mm=10)
    root, rects = _svg_rects(svg)
    pw, ph = PrintLayout(SPEC, 10).page_mm
    assert root.get("width") == f"{pw:g}mm" and root.get("height") == f"{ph:g}mm"
    assert root.get("viewBox") == f"0 0 {pw:g} {ph:g}"
    assert "30 mm" in svg and "22 mm" in svg and "DICT_4X4_50" in svg  # the label for a ruler check
    # Drawn from its own rectangles, the SVG is the board OpenCV knows: every corner found where it must be.
    img = _rasterise(rects, (pw, ph), 4.0)
    det = BoardDetector(SPEC).detect(img)
    assert det.count == SPEC.corner_count
    expected = (det.object_points[:, :2] + 10.0) * 4.0 - 0.5
    assert np.max(np.abs(det.image_points - expected)) < 0.2


@pytest.mark.timeout(30)
@pytest.mark.parametrize("legacy", [False, True])
def test_png_raster_even_rows_both_layouts(legacy):
    spec = BoardSpec(
        squares_x=6, squares_y=4, square_mm=25, marker_mm=18, dictionary="DICT_5X5_50", legacy_pattern=legacy
    )
    img = board_raster(spec, dpi=120, margin_mm=8)
    px = 120 / 25.4
    det = BoardDetector(spec).detect(img)
    assert det.count == spec.corner_count
    expected = (det.object_points[:, :2] + 8.0) * px - 0.5
    assert np.max(np.abs(det.image_points - expected)) < 0.25
    # The other layout does not read this print (OpenCV's silent mismatch, which the option is for).
    other = BoardSpec.model_validate({**spec.model_dump(), "legacy_pattern": not legacy})
    assert BoardDetector(other).detect(img).count == 0


def test_png_carries_its_dpi():
    img = board_raster(SPEC, dpi=150, margin_mm=5)
    data = png_with_dpi(img, 150)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert png_dpi(data) == pytest.approx(150, abs=0.0254)  # pHYs holds whole pixels per metre
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)  # CRC and layout valid
    assert np.array_equal(decoded, img)
    pw, ph = PrintLayout(SPEC, 5).page_mm
    assert img.shape == (round(ph * 150 / 25.4), round(pw * 150 / 25.4))
    assert png_dpi(cv2.imencode(".png", img)[1].tobytes()) is None


@pytest.mark.timeout(30)
def test_rendered_board_corners_where_the_camera_puts_them():
    k = np.array([[600.0, 0, 322.0], [0, 600.0, 236.0], [0, 0, 1]])
    intr = Intrinsics(k, np.array([-0.2, 0.05, 0.001, -0.0005, 0.0]), (640, 480))
    tilt = cv2.Rodrigues(np.array([math.radians(30), 0, 0]))[0]
    t = np.array([-105.0, -60.0, 420.0])
    img = render_board_view(intr, SPEC, tilt, t, rng=np.random.default_rng(0))
    det = BoardDetector(SPEC).detect(img)
    assert det.count >= 20
    true, _ = cv2.projectPoints(det.object_points, cv2.Rodrigues(tilt)[0], t, k, intr.dist_coeffs)
    err = np.linalg.norm(true.reshape(-1, 2) - det.image_points, axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.15
    assert err.max() < 0.4


def test_collinear_and_empty_detections():
    detector = BoardDetector(SPEC)
    empty = detector.detect(np.zeros((120, 160, 3), np.uint8))
    assert empty.count == 0 and detector.collinear(empty)

"""POST /detect: real pixels through the real pose core, and every kind of bad upload."""

from __future__ import annotations

import json
import struct
import zlib

import cv2
import numpy as np
import pytest
from service_doubles import THESIS_EPC, build_test_app, running, service_settings

from app.pose.dims import Dims
from app.sim.render import BoxPlacement, CameraModel, render

pytestmark = pytest.mark.timeout(60)

CAM = CameraModel.thesis_bench(640, 480)
DIMS = Dims.sorted(254.0, 127.0, 50.8)


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _scene(phi: float = 40.0, side: int = 2) -> tuple[bytes, object]:
    result = render([BoxPlacement(DIMS, side, phi, 210.0, 160.0, THESIS_EPC)], CAM, seed=3)
    return _png(result.image), result.truths[0]


def _form(**fields: object) -> dict[str, str]:
    base = {"length": "254", "width": "127", "height": "50.8"}
    base.update({k: str(v) for k, v in fields.items()})
    return base


async def test_detect_poses_an_uploaded_image():
    png, truth = _scene()
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.post(
            "/detect", files={"image": ("shelf.png", png, "image/png")}, data=_form(epc=THESIS_EPC.lower())
        )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["error"] is None and body["image_size"] == [640, 480] and body["elapsed_ms"] > 0
    (pose,) = body["poses"]
    assert pose["epc"] == THESIS_EPC and pose["side"] == 2
    assert np.linalg.norm(np.array(pose["P"]) - truth.P) < 1.0
    assert np.allclose(np.array(pose["R"]), truth.R, atol=0.01)


async def test_detect_with_other_units_and_an_uploaded_calibration():
    png, truth = _scene(phi=200.0, side=1)
    calib = json.dumps(CAM.to_calibration().to_file()).encode()
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.post(
            "/detect",
            files={"image": ("s.png", png), "calibration": ("c.json", calib, "application/json")},
            data={"length": "10", "width": "5", "height": "2", "unit": "in", "method": "thesis"},
        )
    assert r.status_code == 200, r.text
    (pose,) = r.json()["poses"]
    assert pose["method"] == "thesis" and pose["epc"] is None and pose["units"] == "mm"
    assert np.linalg.norm(np.array(pose["P"][:2]) - truth.P[:2]) < 5.0  # the thesis method is approximate


async def test_no_pattern_is_200_with_the_reason():
    empty = _png(render([], CAM, seed=1).image)
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.post("/detect", files={"image": ("e.png", empty)}, data=_form())
    assert r.status_code == 200 and r.json()["poses"] == [] and "no pattern" in r.json()["error"]


def _huge_png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))


@pytest.mark.parametrize(
    ("files", "data", "status", "kind"),
    [
        ({"image": ("a.txt", b"hello, not an image")}, _form(), 415, "unsupported-image"),
        ({"image": ("a.tif", b"II*\x00" + b"\x00" * 100)}, _form(), 415, "unsupported-image"),
        ({"image": ("a.png", b"")}, _form(), 422, "bad-image"),
        ({"image": ("a.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 4)}, _form(), 422, "bad-image"),
        ({"image": ("a.png", _huge_png_header(100_000, 100_000))}, _form(), 413, "too-large"),
        ({"image": ("a.png", _huge_png_header(64, 64) + b"garbage")}, _form(), 422, "bad-image"),
        ({"image": ("a.jpg", b"\xff\xd8\xff\xe0\x00\x10JFIF")}, _form(), 422, "bad-image"),
        ({}, _form(), 422, "invalid-request"),
        ({"image": ("a.png", b"x")}, {"length": "254", "width": "127"}, 422, "invalid-request"),
        ({"image": ("a.png", b"x")}, _form(height="-1"), 422, "invalid-request"),
        ({"image": ("a.png", b"x")}, _form(height="abc"), 422, "invalid-request"),
        ({"image": ("a.png", b"x")}, _form(height="nan"), 422, None),
        ({"image": ("a.png", b"x")}, _form(unit="furlong"), 422, "invalid-request"),
        ({"image": ("a.png", b"x")}, _form(epc="not-an-epc"), 422, "invalid-epc"),
        (
            {"image": ("a.png", b"x"), "calibration": ("c.json", b"{not json")},
            _form(),
            422,
            "bad-calibration",
        ),
        (
            {"image": ("a.png", b"x"), "calibration": ("c.json", b'{"model": "pinhole"}')},
            _form(),
            422,
            "bad-calibration",
        ),
    ],
)
async def test_bad_uploads_are_problems(files, data, status, kind):
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.post("/detect", files=files or None, data=data)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    if kind:
        assert r.json()["type"] == f"urn:rfid-pose:problem:{kind}"


async def test_an_image_that_does_not_fit_the_calibration_is_422():
    small = _png(np.zeros((100, 120, 3), np.uint8))
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.post("/detect", files={"image": ("s.png", small)}, data=_form())
    assert r.status_code == 422 and r.json()["type"].endswith("calibration-mismatch")
    assert "640x480" in r.json()["detail"]


async def test_oversized_uploads_are_413_with_and_without_content_length():
    app, _, _ = build_test_app(service_settings(http={"max_upload_bytes": 10_000}))
    big = b"\x89PNG" + b"\x00" * 200_000
    async with running(app) as client:
        r = await client.post("/detect", files={"image": ("big.png", big)}, data=_form())
        assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"

        async def chunks():
            boundary = b"--xyz"
            yield boundary + b'\r\nContent-Disposition: form-data; name="image"; filename="b.png"\r\n\r\n'
            for _ in range(50):
                yield b"\x00" * 10_000
            yield b"\r\n" + boundary + b"--\r\n"

        r = await client.post(
            "/detect", content=chunks(), headers={"content-type": "multipart/form-data; boundary=xyz"}
        )
        assert r.status_code == 413, r.text
        assert r.json()["type"] == "urn:rfid-pose:problem:too-large"


async def test_too_many_waiting_detects_are_503_busy():
    png, _ = _scene()
    app, _, _ = build_test_app()
    async with running(app) as client:
        pool = app.state.service.uploads
        pool.waiting = pool.workers + pool.max_waiting  # as if that many uploads were queued already
        r = await client.post("/detect", files={"image": ("s.png", png)}, data=_form())
        assert r.status_code == 503 and r.json()["type"].endswith("busy") and r.headers["retry-after"] == "1"
        pool.waiting = 0
        r = await client.post("/detect", files={"image": ("s.png", png)}, data=_form())
        assert r.status_code == 200 and pool.waiting == 0 and pool.taken == 0


async def test_detect_with_several_boxes_gives_one_entry_per_box():
    from shelf_render import Box, Camera, Look, Scene
    from shelf_render import render as render_shelf

    cam = Camera.above((450.0, 320.0), 1100.0, (640, 480), view_width=1035.0, tilt_deg=5.0)
    sku = (220.0, 160.0, 110.0)
    boxes = [Box(sku, 1, 30.0, 250.0, 220.0), Box((300.0, 200.0, 120.0), 5, 70.0, 450.0, 480.0)]
    png = _png(render_shelf(Scene(cam, boxes, Look(), seed=3)))
    calib = json.dumps(cam.calibration_doc()).encode()
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.post(
            "/detect",
            files={"image": ("s.png", png), "calibration": ("c.json", calib, "application/json")},
            # Not 50 x 40 x 30: the 300 x 200 x 120 box on its 200 mm side on that box on its 40 mm side
            # is 240 mm high, where the pair's box would show the big box's pattern at exactly its size
            # (460 mm up): by dimensions alone two boxes unseen, or those two under a stack, tie.
            data={"box": [f"{THESIS_EPC}=300,120,200", "110,160,220", "220,160,110", "50,30,20"]},
        )
        bad = await client.post(
            "/detect", files={"image": ("s.png", png)}, data={"box": "1,2", "length": "3"}
        )
        malformed = await client.post("/detect", files={"image": ("s.png", png)}, data={"box": "1,2"})
        spec = (await client.get("/openapi.json")).json()
    assert r.status_code == 200, r.text
    ok, amb1, amb2, missing = r.json()["poses"]
    assert ok["status"] == "ok" and ok["epc"] == THESIS_EPC and ok["side"] == 5
    assert np.linalg.norm(np.array(ok["P"]) - boxes[1].P) < 0.5
    assert amb1["status"] == amb2["status"] == "ambiguous" and amb1["P"] is None
    assert amb1["candidates"] == amb2["candidates"] and len(amb1["candidates"]) == 1
    assert np.linalg.norm(np.array(amb1["candidates"][0]["P"]) - boxes[0].P) < 0.5
    assert missing["status"] == "not_in_view" and missing["detail"]
    assert bad.status_code == 422 and "exclusive" in bad.json()["detail"]
    assert malformed.status_code == 422 and "three" in malformed.json()["detail"]
    body = spec["paths"]["/detect"]["post"]
    form = spec["components"]["schemas"]["Body_detect_detect_post"]["properties"]
    assert "box" in form and "several boxes" in json.dumps(body["responses"]["200"])

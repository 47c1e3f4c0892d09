"""Cameras: OpenCV on a real video file (real decoding, real pixels), OpenCV on a double of a USB
device that fails (the only mock: no camera on this machine), still images, the synthetic camera,
and the source registry."""

from __future__ import annotations

import asyncio
import re
import time

import cv2
import numpy as np
import pytest

from app.cameras import create_camera
from app.pose.dims import Dims
from app.sim.camera import SyntheticCamera
from app.sim.world import World, WorldBox
from drivers.cameras.base import CameraError
from drivers.cameras.opencv_camera import OpenCVCamera
from drivers.cameras.registry import CameraSource, parse_camera_source
from drivers.cameras.still import StillCamera

pytestmark = pytest.mark.timeout(60)


def _video(path, frames: int = 30, fps: float = 30.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 120))
    assert writer.isOpened()
    for i in range(frames):
        img = np.zeros((120, 160, 3), np.uint8)
        cv2.putText(img, str(i), (10, 80), cv2.FONT_HERSHEY_SIMPLEX, 2, (255, 255, 255), 3)
        writer.write(img)
    writer.release()


async def test_opencv_file_frames_are_taken_after_the_request_and_loop(tmp_path):
    path = tmp_path / "clip.avi"
    _video(path, frames=10, fps=50.0)
    cam = OpenCVCamera(str(path), reconnect_delay_s=0.01)
    await cam.start()
    try:
        indices = []
        for _ in range(25):  # more frames than the file has: it must re-open at the end
            asked = time.monotonic()
            frame = await cam.capture(timeout_s=10)
            assert frame.monotonic >= asked  # never a frame grabbed before the request
            assert frame.image.shape == (120, 160, 3) and frame.image.dtype == np.uint8
            indices.append(frame.index)
            await asyncio.sleep(0.03)  # let frames go by unasked, to be counted as dropped
        assert indices == sorted(indices) and len(set(indices)) == len(indices)
        st = cam.status()
        # The 10-frame file ends every 0.2 s and is re-opened: a status read inside that window says
        # disconnected (seen under load), so "connected" is asked of the next moments, not one instant.
        for _ in range(100):
            if st.connected:
                break
            await asyncio.sleep(0.02)
            st = cam.status()
        assert st.connected and st.frames >= 25 and st.dropped > 0
        assert st.reconnects >= 1 and st.errors.get("end_of_file", 0) >= 1
    finally:
        await cam.close()
    assert not cam.status().connected


class _FlakyUsb:
    """Double of cv2.VideoCapture for a USB camera: n good frames, then read() fails (cable pulled)."""

    opened = 0

    def __init__(self, target, good: int = 5) -> None:
        _FlakyUsb.opened += 1
        self.left = good

    def isOpened(self) -> bool:
        return True

    def set(self, *args) -> bool:
        return True

    def get(self, *args) -> float:
        return 0.0

    def read(self):
        time.sleep(0.005)
        if self.left <= 0:
            return False, None
        self.left -= 1
        return True, np.full((48, 64, 3), 128, np.uint8)

    def release(self) -> None:
        pass


async def test_opencv_device_that_fails_is_reopened_and_counted():
    _FlakyUsb.opened = 0
    cam = OpenCVCamera(0, reconnect_delay_s=0.01, capture_factory=_FlakyUsb)
    await cam.start()
    try:
        for _ in range(20):
            frame = await cam.capture(timeout_s=10)
            assert frame.image.shape == (48, 64, 3)
        st = cam.status()
        assert st.reconnects >= 2 and st.errors["read_failed"] >= 2 and _FlakyUsb.opened >= 3
    finally:
        await cam.close()


async def test_opencv_device_that_never_opens_times_out_with_the_reason():
    class Absent(_FlakyUsb):
        def isOpened(self) -> bool:
            return False

    cam = OpenCVCamera("/dev/video9", reconnect_delay_s=0.01, capture_factory=Absent)
    await cam.start()
    try:
        with pytest.raises(CameraError, match="cannot open opencv:/dev/video9"):
            await cam.capture(timeout_s=0.3)
        st = cam.status()
        assert not st.connected and st.errors["open_failed"] >= 1 and st.errors["timeout"] == 1
    finally:
        await cam.close()


async def test_still_camera_rereads_the_file_each_capture(tmp_path):
    path = tmp_path / "shot.png"
    cv2.imwrite(str(path), np.zeros((10, 20, 3), np.uint8))
    cam = StillCamera(path)
    await cam.start()
    a = await cam.capture()
    cv2.imwrite(str(path), np.full((10, 20, 3), 255, np.uint8))
    b = await cam.capture()
    assert a.image.max() == 0 and b.image.min() == 255 and b.index == a.index + 1
    path.unlink()
    with pytest.raises(CameraError, match="cannot read"):
        await cam.capture()
    path.write_bytes(b"not an image")
    with pytest.raises(CameraError, match="not an image"):
        await cam.capture()
    st = cam.status()
    assert not st.connected and st.errors == {"unreadable": 1, "undecodable": 1}
    await cam.close()


async def test_synthetic_camera_renders_the_world_with_its_truth():
    world = World()
    box = WorldBox(
        "354A57182C246FFFFFFFFFFF", Dims.sorted(254, 127, 50.8), side_up=3, phi_deg=15, x=200, y=150
    )
    cam = SyntheticCamera(world, seed=1)
    await cam.start()
    empty = await cam.capture()
    assert empty.truth == [] and empty.image.shape == (480, 640, 3)
    world.put(box)
    f1 = await cam.capture()
    f2 = await cam.capture()
    (truth,) = f1.truth
    assert truth.epc == box.epc and truth.side == 3 and np.allclose(truth.P[:2], [200, 150])
    assert f2.index == f1.index + 1 and f2.image is f1.image  # unchanged world: same pixels, new frame
    world.move(box.epc, x=210.0)
    f3 = await cam.capture()
    assert f3.image is not f1.image and np.allclose(f3.truth[0].P[:2], [210, 150])
    assert not f3.image.flags.writeable
    await cam.close()


def test_source_strings():
    assert parse_camera_source("opencv:0") == CameraSource("opencv", 0)
    assert parse_camera_source("opencv:/dev/video2") == CameraSource("opencv", "/dev/video2")
    assert parse_camera_source("opencv:rtsp://cam/stream") == CameraSource("opencv", "rtsp://cam/stream")
    assert parse_camera_source("file:/x/y.png") == CameraSource("file", "/x/y.png")
    assert parse_camera_source("synthetic") == CameraSource("synthetic", None)
    assert parse_camera_source("synthetic:scene.json") == CameraSource("synthetic", "scene.json")
    for bad in ("", "usb:0", "opencv:", "file:", "0"):
        with pytest.raises(ValueError, match=re.escape("opencv:<index|path|url>")):
            parse_camera_source(bad)
    assert isinstance(create_camera("file:/nowhere.png"), StillCamera)
    assert isinstance(create_camera("opencv:3"), OpenCVCamera)
    assert isinstance(create_camera("synthetic"), SyntheticCamera)


def test_scene_files(tmp_path):
    from app.sim.world import load_scene, save_scene

    box = WorldBox("3034257BF7194E4000003039", Dims.sorted(152, 102, 76), side_up=5, phi_deg=90, x=100, y=120)
    save_scene(tmp_path / "s.json", [box])
    assert load_scene(tmp_path / "s.json") == [box]
    cam = create_camera(f"synthetic:{tmp_path / 's.json'}")
    assert isinstance(cam, SyntheticCamera) and cam.world.boxes() == [box]
    (tmp_path / "bad.json").write_text('{"boxes": [{"epc": "xyz", "length": 1, "width": 1, "height": 1}]}')
    with pytest.raises(ValueError, match=r"bad\.json"):
        load_scene(tmp_path / "bad.json")
    (tmp_path / "bad2.json").write_text('{"boxes": [{"epc": "3034257BF7194E4000003039", "length": 1}]}')
    with pytest.raises(ValueError, match="missing 'width'"):
        load_scene(tmp_path / "bad2.json")

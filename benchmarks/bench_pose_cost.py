"""Where the pose core's time goes, per frame and per stage, beside ArUco on the same scenes.

bench_pose.py times each method once per frame in batches; on a loaded shared machine one frame's
time then carries whatever else ran meanwhile. Here each frame is timed several times in turn with
`detectMarkers` on its marker twin, and the best of each is kept (the least disturbed run), so the
ratio compares like with like. Then one more pass with per-stage timers:

- `global`: grey, Otsu threshold, binary image, the noise test, its candidates (border following);
- `local`: the local-contrast pass (app.pose.isolate.local_binary) and the bounded candidate search
  (`find_candidates_bounded`: the local pass's, and the global pass's on a binary with many edges);
- `posing`: the per-pattern work of `_pose_pinhole` (sub-pixel edges, fit, read, thin-frame bias
  refit, height and support, uncertainty), over every candidate, posed or rejected.

Sets: one box (bench_pose's random thesis-bench scenes) at 320x240, 640x480, 1920x1080; the shelf sets
of tests/shelf_render.py (shelf 640x480, 1920x1080, harsh 640x480), with ArUco markers in place of
the patterns for the ArUco column; bench_shelf's 20-box frame (no ArUco twin); uniform noise at 1, 2,
4 Mpx against a clean shelf of three boxes of the same size. Single thread (`cv2.setNumThreads(1)`).

    python benchmarks/bench_pose_cost.py [--frames 20] [--repeat 3] [--sets one320,shelf640,...]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import platform
import random
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from app.pose import estimate
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.heap import keep_frame_buffers
from app.sim.render import render
from app.sim.scenes import random_scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import shelf_render

SETS = "one320,one640,one1080,shelf640,shelf1080,harsh640,shelf20box,noise1,noise2,noise4"

Frame = tuple[np.ndarray, np.ndarray | None, object, list[Dims]]  # image, ArUco twin, calibration, boxes


def one_box(size: tuple[int, int], frames: int) -> list[Frame]:
    out: list[Frame] = []
    for i in range(frames):
        scene = random_scene(100_000 + i, *size)
        kw = dict(photometry=scene.photometry, specks=scene.specks, seed=i)
        pattern = render(scene.boxes, scene.camera, **kw)  # type: ignore[arg-type]
        marked = [dataclasses.replace(b, marker_id=(100_000 + i) % 50) for b in scene.boxes]
        marker = render(marked, scene.camera, **kw)  # type: ignore[arg-type]
        cal = scene.camera.to_calibration()
        out.append((pattern.image, marker.image, cal, [b.dims for b in scene.boxes]))
    return out


def shelf(size: tuple[int, int], frames: int, harsh: bool) -> list[Frame]:
    out: list[Frame] = []
    for k in range(frames):
        scene = shelf_render.shelf_scene(51_000 + k, size, harsh=harsh)
        image = shelf_render.render(scene)
        scene.markers = True
        marked = shelf_render.render(scene)
        cal = calibration_from_dict(scene.camera.calibration_doc())
        out.append((image, marked, cal, [Dims(*b.dims) for b in scene.boxes]))
    return out


def shelf_20_boxes() -> list[Frame]:
    from bench_shelf import DIMS, slot_box

    from app.sim.render import CameraModel

    rng = random.Random(11)
    boxes = [slot_box(i, rng) for i in range(20)]
    cam = CameraModel.thesis_bench(640, 480)
    image = render([b.placement() for b in boxes], cam, seed=1).image
    return [(image, None, cam.to_calibration(), [Dims.sorted(*DIMS)])]


def noise(mpx: int) -> list[Frame]:
    w, h = {1: (1280, 800), 2: (1920, 1080), 4: (2560, 1600)}[mpx]
    scene = shelf_render.shelf_scene(7, (w, h), n_boxes=3, same_sku=False, stack=False)
    cal = calibration_from_dict(scene.camera.calibration_doc())
    dims = [Dims(240.0, 180.0, 120.0), Dims(200.0, 150.0, 100.0), Dims(300.0, 200.0, 150.0)]
    clean = shelf_render.render(scene, supersample=1)
    rand = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    # The clean shelf stands where the ArUco twin would: the ratio column is noise ÷ clean.
    return [(rand, clean, cal, dims)]


def build(name: str, frames: int) -> list[Frame]:
    if name.startswith("one"):
        return one_box({"320": (320, 240), "640": (640, 480), "1080": (1920, 1080)}[name[3:]], frames)
    if name == "shelf640":
        return shelf((640, 480), frames, False)
    if name == "shelf1080":
        return shelf((1920, 1080), frames, False)
    if name == "harsh640":
        return shelf((640, 480), frames, True)
    if name == "shelf20box":
        return shelf_20_boxes()
    if name.startswith("noise"):
        return noise(int(name[5:]))
    raise SystemExit(f"unknown set {name!r} (one of {SETS})")


def best_of(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


STAGES = {"local": ("local_binary", "find_candidates_bounded"), "posing": ("_pose_pinhole",)}


class StageTimers:
    """Wall time spent in a few of app.pose.estimate's callees while installed (not re-entrant)."""

    def __init__(self) -> None:
        self.spent: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._saved: dict[str, Callable[..., object]] = {}

    def __enter__(self) -> StageTimers:
        for stage, names in STAGES.items():
            for name in names:
                fn = getattr(estimate, name)
                self._saved[name] = fn
                setattr(estimate, name, self._timed(stage, name, fn))
        return self

    def __exit__(self, *exc: object) -> None:
        for name, fn in self._saved.items():
            setattr(estimate, name, fn)

    def _timed(self, stage: str, name: str, fn: Callable[..., object]) -> Callable[..., object]:
        @functools.wraps(fn)
        def timed(*args: object, **kwargs: object) -> object:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.spent[stage] += time.perf_counter() - t0
                self.calls[name] += 1

        return timed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20, help="frames per one-box and shelf set")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per frame; the best counts")
    ap.add_argument("--sets", default=SETS)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    kept = keep_frame_buffers()  # as the service and `rfid-pose detect` run the pose core (app.pose.heap)
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    print(
        f"# bench_pose_cost: best of {args.repeat} per frame, OpenCV {cv2.__version__}, "
        f"numpy {np.__version__}, {platform.processor() or platform.machine()}, cv2 threads 1, "
        f"C heap keeps frame buffers: {kept}"
    )
    print()
    print(
        "| set | frames | patterns posed / frame | ms / frame | ArUco detect ms (noise: clean shelf) "
        "| ÷ ArUco (noise: ÷ clean) | global ms | local ms | posing ms | candidates posed / frame |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.sets.split(","):
        frames = build(name, args.frames)
        ours, theirs, posed = [], [], 0
        for image, twin, cal, dims in frames:
            estimate.analyse_frame(image, cal, dims)  # warm: caches of this calibration and these boxes
            ours.append(best_of(lambda: estimate.analyse_frame(image, cal, dims), args.repeat))  # noqa: B023
            if twin is not None:
                if name.startswith("noise"):
                    theirs.append(best_of(lambda: estimate.analyse_frame(twin, cal, dims), args.repeat))  # noqa: B023
                else:
                    theirs.append(best_of(lambda: detector.detectMarkers(twin), args.repeat))  # noqa: B023
        with StageTimers() as timers:
            t0 = time.perf_counter()
            for image, _, cal, dims in frames:
                posed += len(estimate.analyse_frame(image, cal, dims).detections)
            total = time.perf_counter() - t0
        n = len(frames)
        ms = 1000 * float(np.mean(ours))
        aruco = 1000 * float(np.mean(theirs)) if theirs else float("nan")
        local, posing = timers.spent["local"], timers.spent["posing"]
        print(
            f"| {name} | {n} | {posed / n:.1f} | {ms:.2f} | {aruco:.2f} | {ms / aruco:.2f} "
            f"| {1000 * (total - local - posing) / n:.2f} | {1000 * local / n:.2f} | {1000 * posing / n:.2f} "
            f"| {timers.calls['_pose_pinhole'] / n:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()

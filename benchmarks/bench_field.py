"""The pose core and the assignment with more boxes in the reader's field than in the camera's view.

A reader's antennas cover a bay; the camera often sees part of it, so the boxes given to the pose core
(every present EPC with its dimensions) include many whose patterns cannot be in the frame. Each of
them adds feasible supports (piles of it and the others) to every box's, and ways to the readings of
the assignment. This renders the clean shelves of tests/shelf_render.py (2-5 boxes in view, 640x480,
1x) and poses each with N more boxes of random sizes out of view, as a stable field is posed frame
after frame: each frame once to fill the caches, then timed; single thread.

    python benchmarks/bench_field.py [--frames 20] [--repeat 3] [--out-of-view 0,5,15,30]
"""

from __future__ import annotations

import argparse
import platform
import random
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from app.pose.assign import assign_by_dimensions
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import analyse_frame

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import shelf_render


def _random_box(rng: random.Random) -> Dims:
    return Dims.sorted(rng.uniform(150, 300), rng.uniform(100, 250), rng.uniform(60, 180))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20, help="shelves (seeds 51000..)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per frame; the mean counts")
    ap.add_argument("--out-of-view", default="0,5,15,30", help="boxes out of view, comma-separated")
    args = ap.parse_args()
    try:
        counts = [int(v) for v in args.out_of_view.split(",")]
    except ValueError:
        raise SystemExit(f"--out-of-view: comma-separated counts, got {args.out_of_view!r}") from None
    if args.frames < 1 or args.repeat < 1 or any(n < 0 for n in counts):
        raise SystemExit("--frames and --repeat must be at least 1, --out-of-view counts at least 0")
    cv2.setNumThreads(1)
    shelves = []
    for seed in range(51_000, 51_000 + args.frames):
        scene = shelf_render.shelf_scene(seed, (640, 480))
        cal = calibration_from_dict(scene.camera.calibration_doc())
        shelves.append((shelf_render.render(scene, supersample=1), cal, [Dims(*b.dims) for b in scene.boxes]))
    print(
        f"# bench_field: {args.frames} clean shelves at 640x480, mean of {args.repeat} per frame after one "
        f"to fill the caches, OpenCV {cv2.__version__}, numpy {np.__version__}, "
        f"{platform.processor() or platform.machine()}, cv2 threads 1"
    )
    print()
    print("| boxes out of view | boxes given (mean) | analyse_frame ms / frame | assign_by_dimensions ms |")
    print("|---|---|---|---|")
    for n in counts:
        rng = random.Random(5)
        extra = [_random_box(rng) for _ in range(n)]
        posing = assigning = 0.0
        given = 0
        for image, cal, in_view in shelves:
            dims = in_view + extra
            given += len(dims)
            assign_by_dimensions(analyse_frame(image, cal, dims).detections, dims)
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                detections = analyse_frame(image, cal, dims).detections
                t1 = time.perf_counter()
                assign_by_dimensions(detections, dims)
                posing += t1 - t0
                assigning += time.perf_counter() - t1
        runs = args.repeat * len(shelves)
        ms = 1000 / runs
        print(f"| {n} | {given / len(shelves):.1f} | {ms * posing:.2f} | {ms * assigning:.2f} |", flush=True)


if __name__ == "__main__":
    main()

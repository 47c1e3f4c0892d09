"""The shelf policy's decisions on random shelves against the truth: how many boxes it poses, and at
whose pattern.

Each shelf of tests/shelf_render.py (640x480, 1x: 2-5 boxes, same-SKU pairs, stacks, labels, tape) is
decided as the service's shelf round decides it (`app.shelf_round`): every tagged box is
present on one antenna (no zones) with its dimensions, the frame is analysed for each box
(`boxes_of_sizes`), the readings give each pattern its possible sizes (`possible_sizes`), and the
policy decides; then a second round on the same frame, with the first round's tracks (continuity).
Sets: `clean`, `harsh` (heavy blur, low contrast, glare, JPEG) and `raised` (every box on an
untagged tray or plinth: SPEC §12's supports do not hold, the hardest case for any reading).

Per set and round: boxes posed at their own pattern (`right`; `off` counts those of them whose
reported P, the fit of the box's own size as the service gives it, lies over 5 mm from the box),
posed at another box's or a false pattern (`wrong`: the robot would pick the wrong box),
`ambiguous`, `not_in_view`, and the fully visible boxes. A pose is at a box's own pattern when the
pattern's centre in the image lies within 8 px of the box's up face's centre. The seeds of wrong
and off poses are printed.

    python benchmarks/bench_policy.py [--frames 1000] [--seed 4000000] [--sets clean,harsh,raised]
"""

from __future__ import annotations

import argparse
import multiprocessing
import platform
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import Detection, analyse_frame
from app.shelf_policy import ShelfPolicy
from app.shelf_round import shelf_round

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import shelf_render

SETS = ("clean", "harsh", "raised")
ROUNDS = 2
KINDS = ("right", "off", "wrong", "ambiguous", "not_in_view", "visible")
OFF_MM = 5.0  # a pose at the box's own pattern this far (3-D) from the box is counted `off` as well


def shelf(job: tuple[str, int]) -> tuple[str, int, Counter[tuple[int, str]]]:
    """One shelf, decided for `ROUNDS` rounds: counts per (round, kind)."""
    name, seed = job
    scene = shelf_render.shelf_scene(seed, (640, 480), harsh=name == "harsh", raised=name == "raised")
    image = shelf_render.render(scene, supersample=1)
    calibration = calibration_from_dict(scene.camera.calibration_doc())
    tagged = [i for i, b in enumerate(scene.boxes) if b.pattern]  # the trays of `raised` carry no tag
    policy = ShelfPolicy()
    for i in tagged:
        policy.arrived(f"E{i}", 1)
        policy.set_dims(f"E{i}", Dims(*scene.boxes[i].dims))
    analysed: dict[tuple[Dims, ...], Sequence[Detection]] = {}

    def analyse(boxes: list[Dims]) -> Sequence[Detection]:
        # the rounds search the same frame for the same boxes: it is posed once
        if tuple(boxes) not in analysed:
            analysed[tuple(boxes)] = analyse_frame(image, calibration, boxes).detections
        return analysed[tuple(boxes)]

    out: Counter[tuple[int, str]] = Counter()
    for r in range(1, ROUNDS + 1):
        search, detections, decisions = shelf_round(policy, analyse)
        for epc, d in decisions.items():
            i = int(epc[1:])
            box = scene.boxes[i]
            if d.kind == "pose":
                assert d.pattern is not None
                right = shelf_render.at_own_pattern(scene, i, detections[d.pattern].image_px)
                out[(r, "right" if right else "wrong")] += 1
                # as the service reports it (the fit of the EPC's size)
                reported = search.detection_for(detections[d.pattern], Dims(*box.dims))
                if right and np.linalg.norm(reported.P - box.P) > OFF_MM:
                    out[(r, "off")] += 1
            else:
                out[(r, d.kind)] += 1
            if shelf_render.fully_visible(scene, i):
                out[(r, "visible")] += 1
    return name, seed, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1000, help="shelves per set")
    ap.add_argument("--seed", type=int, default=4_000_000, help="set k's shelves are seed + 10000 k ..")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    sets = [s for s in args.sets.split(",") if s]
    unknown = [s for s in sets if s not in SETS]
    if unknown:
        ap.error(f"unknown set(s) {', '.join(unknown)}; known: {', '.join(SETS)}")
    print(
        f"# bench_policy: {args.frames} shelves per set, seeds {args.seed}.., OpenCV {cv2.__version__}, "
        f"numpy {np.__version__}, {platform.machine()}, {args.workers} workers",
        flush=True,
    )
    jobs = [(name, args.seed + 10_000 * SETS.index(name) + i) for name in sets for i in range(args.frames)]
    totals = {name: Counter[tuple[int, str]]() for name in sets}
    wrong: list[tuple[str, int]] = []
    off: list[tuple[str, int]] = []
    t0 = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(
        args.workers, initializer=cv2.setNumThreads, initargs=(1,)
    ) as pool:
        for k, (name, seed, counts) in enumerate(pool.imap(shelf, jobs, chunksize=4), 1):
            totals[name].update(counts)
            if counts[(1, "wrong")] or counts[(ROUNDS, "wrong")]:
                wrong.append((name, seed))
            if counts[(1, "off")] or counts[(ROUNDS, "off")]:
                off.append((name, seed))
            if k % 500 == 0:
                print(f"  {k}/{len(jobs)} shelves, {time.perf_counter() - t0:.0f} s", flush=True)
    print()
    print("| set | round | " + " | ".join(KINDS) + " |")
    print("|---|---|" + "---|" * len(KINDS))
    for name in sets:
        for r in range(1, ROUNDS + 1):
            print(f"| {name} | {r} | " + " | ".join(str(totals[name][(r, k)]) for k in KINDS) + " |")
    print(f"\nshelves with a wrong pose: {len(wrong)}: " + ", ".join(f"{n} {s}" for n, s in wrong))
    print(f"shelves with a pose off: {len(off)}: " + ", ".join(f"{n} {s}" for n, s in off))
    print(f"<!-- {time.perf_counter() - t0:.0f} s -->")


if __name__ == "__main__":
    main()

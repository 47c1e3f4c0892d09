"""Accuracy and speed of the pose methods on synthetic frames, beside ArUco on the same scenes.

For each resolution, N random scenes of the thesis bench (one box under 152 mm, random side, angle,
position, camera tilt up to 15°, lens distortion, blur, noise, gain and tint) are rendered twice: with
the pattern standard on the up face, and with an ArUco DICT_4X4_50 marker in its place. Our methods
pose the first; `ArucoDetector.detectMarkers` + `solvePnP(SOLVEPNP_IPPE_SQUARE)` the second. Times are
single-threaded (`cv2.setNumThreads(1)`), in the same run on the same frames: each method over a
batch of 25 frames in turn (as a service runs one method frame after frame; which method goes first
after rendering rotates from batch to batch), and, in a last column, interleaved (every method on one
frame before the next: colder caches for all).

Then the shelf sets (SPEC §12): renders of 2-5 kraft cardboard boxes (same-SKU pairs, stacks, labels,
tape, shadows, vignetting, glare, JPEG) at 640x480 and 1920x1080, and a harsh set at 640x480 (blur
1.2-2.2 px, gain 0.45-0.7 plus an offset, noise 4-9, strong glare, JPEG 50-70), and the 640x480
shelves with every box square to the shelf within 3° (as on a real shelf, where the patterns lie
near the pixel grid), drawn by the independent renderer of tests/shelf_render.py; the same scenes
with ArUco DICT_4X4_50 markers of the same size in place of the patterns (id = 6 x box + side - 1)
go to `detectMarkers` + IPPE_SQUARE.
Last, the cost of noise frames (random pixels, 6 px random blocks) against a clean one at 1 to 16 Mpx
(and, for comparison, the frame-wide contour hierarchy of the single-threshold path, which grows much
faster on noise).

    python benchmarks/bench_pose.py [--frames 300] [--res 320x240,640x480,1920x1080] [--memory-frames 1000]
        [--shelf-frames 40] [--noise]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import platform
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from app.pose.assign import assign_by_dimensions
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import analyse_frame
from app.pose.heap import keep_frame_buffers
from app.pose.rotation import rotation_angle_deg
from app.sim.render import render
from app.sim.scenes import random_scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import shelf_render


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def aruco_pose(detector, image, calib, truth):
    t0 = time.perf_counter()
    corners, ids, _ = detector.detectMarkers(image)
    dt = time.perf_counter() - t0
    if ids is None or len(ids) == 0:
        return dt, None
    s = truth.marker_side
    obj = np.array(
        [[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]], np.float64
    )
    ok, rvec, tvec = cv2.solvePnP(
        obj,
        corners[0].reshape(4, 2).astype(np.float64),
        calib.camera_matrix,
        calib.dist_coeffs,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    if not ok:
        return dt, None
    r_cm = cv2.Rodrigues(rvec)[0]
    r_env = calib.rotation.T @ r_cm  # marker axes in the environment
    t_env = calib.rotation.T @ (tvec.ravel() - calib.tvec)
    return dt, (t_env, r_env)


def time_ours(method: str, rendered: list, stats: dict) -> None:
    for calib, pattern, _, dims in rendered:
        t0 = time.perf_counter()
        analysis = analyse_frame(pattern.image, calib, dims, method=method)
        stats[method]["time"].append(time.perf_counter() - t0)
        truth = pattern.truths[0]
        dets = analysis.detections
        stats[method]["posed"].append(1.0 if dets else 0.0)
        if dets:
            d = dets[0]
            if d.side != truth.side:
                stats[method]["wrong"].append(1.0)
                continue
            stats[method]["pos"].append(float(np.linalg.norm(d.P - truth.P)))
            stats[method]["rot"].append(rotation_angle_deg(d.R, truth.R))


def time_aruco(detector, rendered: list, stats: dict) -> None:
    a = stats["aruco"]
    for calib, _, marker, _ in rendered:
        dt, est = aruco_pose(detector, marker.image, calib, marker.truths[0])
        a["time"].append(dt)
        a["posed"].append(1.0 if est else 0.0)
        if est:
            mt = marker.truths[0]
            a["pos"].append(float(np.linalg.norm(est[0] - mt.marker_t)))
            a["pos_xy"].append(float(np.linalg.norm(est[0][:2] - mt.marker_t[:2])))
            a["rot"].append(rotation_angle_deg(est[1], mt.marker_R))


def run_resolution(width: int, height: int, frames: int, seed0: int) -> dict[str, dict[str, float]]:
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    stats: dict[str, dict[str, list[float]]] = {
        m: {"pos": [], "rot": [], "time": [], "time_interleaved": [], "posed": [], "wrong": []}
        for m in ("pinhole", "thesis", "aruco")
    }
    stats["aruco"]["pos_xy"] = []
    batch = 25  # frames are rendered a batch at a time, then timed, so rendering does not sit between them
    for b0 in range(0, frames, batch):
        rendered = []
        for i in range(b0, min(b0 + batch, frames)):
            scene = random_scene(seed0 + i, width, height)
            calib = scene.camera.to_calibration()
            pattern = render(
                scene.boxes, scene.camera, photometry=scene.photometry, specks=scene.specks, seed=i
            )
            marked = [dataclasses.replace(b, marker_id=(seed0 + i) % 50) for b in scene.boxes]
            marker = render(marked, scene.camera, photometry=scene.photometry, specks=scene.specks, seed=i)
            rendered.append((calib, pattern, marker, [b.dims for b in scene.boxes]))
        # Each method runs over the whole batch in turn, as a service runs one method frame after
        # frame; which one goes first, right after rendering has filled the caches with other data,
        # rotates from batch to batch so that no method always pays for it. The other order (every
        # method on one frame, then the next) is timed too, to show how much warm caches matter to each.
        runs = [
            functools.partial(time_ours, "pinhole", rendered, stats),
            functools.partial(time_ours, "thesis", rendered, stats),
            functools.partial(time_aruco, detector, rendered, stats),
        ]
        first = (b0 // batch) % len(runs)
        for run in runs[first:] + runs[:first]:
            run()
        for j, (calib, pattern, marker, dims) in enumerate(rendered):
            order = ["pinhole", "thesis", "aruco"]
            for method in order[j % 3 :] + order[: j % 3]:  # the order rotates from frame to frame too
                t0 = time.perf_counter()
                if method == "aruco":
                    detector.detectMarkers(marker.image)
                else:
                    analyse_frame(pattern.image, calib, dims, method=method)
                stats[method]["time_interleaved"].append(time.perf_counter() - t0)
    out = {}
    aruco_ms = 1000 * float(np.mean(stats["aruco"]["time"]))
    aruco_il = 1000 * float(np.mean(stats["aruco"]["time_interleaved"]))
    for m, s in stats.items():
        ms = 1000 * float(np.mean(s["time"]))
        ms_il = 1000 * float(np.mean(s["time_interleaved"]))
        out[m] = {
            "posed": 100 * float(np.mean(s["posed"])),
            "wrong": float(len(s["wrong"])),
            "pos_med": pct(s["pos"], 50),
            "pos_p95": pct(s["pos"], 95),
            "rot_med": pct(s["rot"], 50),
            "rot_p95": pct(s["rot"], 95),
            "ms": ms,
            "ratio": ms / aruco_ms,
            "ratio_interleaved": ms_il / aruco_il,
        }
        if m == "aruco":
            out[m]["xy_med"] = pct(s["pos_xy"], 50)
    return out


def memory_run(frames: int) -> tuple[float, float, float]:
    """RSS after a warm-up, after `frames` frames of the default method, and its growth."""
    scenes = [random_scene(10_000 + i, 320, 240) for i in range(50)]
    images = [
        (
            render(s.boxes, s.camera, photometry=s.photometry, seed=j).image,
            s.camera.to_calibration(),
            [b.dims for b in s.boxes],
        )
        for j, s in enumerate(scenes)
    ]
    for img, cal, dims in images:
        analyse_frame(img, cal, dims)
    gc.collect()
    before = rss_mb()
    for k in range(frames):
        img, cal, dims = images[k % len(images)]
        analyse_frame(img, cal, dims)
    gc.collect()
    after = rss_mb()
    return before, after, after - before


def shelf_set(
    size: tuple[int, int], frames: int, seed0: int, harsh: bool, detector, square: bool = False
) -> dict[str, float]:
    """Ours and ArUco on the same random shelves (`square`: every box square to the shelf within 3°, as
    on a real shelf); shares over fully visible up faces."""
    st: dict[str, list[float]] = {k: [] for k in ("t", "ta", "pos", "rot", "apos", "arot")}
    n = dict(visible=0, posed=0, wrong=0, guess=0, ambiguous=0, aruco=0, aruco_wrong=0, stacked=0)
    for k in range(frames):
        scene = shelf_render.shelf_scene(seed0 + k, size, harsh=harsh, square=square)
        image = shelf_render.render(scene)
        scene.markers = True
        marked = shelf_render.render(scene)
        scene.markers = False
        cal = calibration_from_dict(scene.camera.calibration_doc())
        dims = [Dims(*b.dims) for b in scene.boxes]
        t0 = time.perf_counter()
        analysis = analyse_frame(image, cal, dims)
        st["t"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        corners, ids, _ = detector.detectMarkers(marked)
        st["ta"].append(time.perf_counter() - t0)
        decided = assign_by_dimensions(analysis.detections, dims)
        found_ids = {} if ids is None else {int(i): c for i, c in zip(ids.ravel(), corners, strict=True)}
        for i, box in enumerate(scene.boxes):
            same = [j for j, d in enumerate(dims) if d == dims[i]]
            a = decided[i]
            if a.status == "ok" and len(same) > 1:
                n["guess"] += 1
            if a.status == "ambiguous":
                n["ambiguous"] += 1
            if not shelf_render.fully_visible(scene, i):
                continue
            n["visible"] += 1
            n["stacked"] += box.support > 0
            tol = 0.02 * size[0]
            near = [d for d in analysis.detections if shelf_render.at_own_pattern(scene, i, d.image_px, tol)]
            n["wrong"] += sum(d.side != box.side_up for d in near)
            good = [d for d in near if d.side == box.side_up]
            if good:
                n["posed"] += 1
                fit = next((f for f in good[0].fits if dims[f.dims_index] == dims[i]), None)
                if fit is not None:
                    st["pos"].append(float(np.linalg.norm(fit.P - box.P)))
                    st["rot"].append(rotation_angle_deg(fit.R, box.R))
            mid = 6 * i + box.side_up - 1
            if mid in found_ids:
                n["aruco"] += 1
                centre, r_true = shelf_render.up_marker_frame(box)
                side = shelf_render.marker_side(box.dims, box.side_up)
                obj = np.array(
                    [
                        [-side / 2, side / 2, 0],
                        [side / 2, side / 2, 0],
                        [side / 2, -side / 2, 0],
                        [-side / 2, -side / 2, 0],
                    ],
                    np.float64,
                )
                ok, rvec, tvec = cv2.solvePnP(
                    obj,
                    found_ids[mid].reshape(4, 2).astype(np.float64),
                    cal.camera_matrix,
                    cal.dist_coeffs,
                    flags=cv2.SOLVEPNP_IPPE_SQUARE,
                )
                if ok:
                    r_env = cal.rotation.T @ cv2.Rodrigues(rvec)[0]
                    t_env = cal.rotation.T @ (tvec.ravel() - cal.tvec)
                    st["apos"].append(float(np.linalg.norm(t_env - centre)))
                    st["arot"].append(rotation_angle_deg(r_env, r_true))
        # A marker of some face decoded where that face is not up is ArUco's wrong side.
        for mid in found_ids:
            b, side = divmod(mid, 6)
            if b < len(scene.boxes) and scene.boxes[b].side_up != side + 1:
                n["aruco_wrong"] += 1
    vis = max(n["visible"], 1)
    return {
        "visible": n["visible"],
        "stacked": n["stacked"],
        "posed": 100 * n["posed"] / vis,
        "wrong": n["wrong"],
        "guess": n["guess"],
        "ambiguous": n["ambiguous"],
        "pos_med": pct(st["pos"], 50),
        "pos_p95": pct(st["pos"], 95),
        "rot_med": pct(st["rot"], 50),
        "rot_p95": pct(st["rot"], 95),
        "ms": 1000 * float(np.mean(st["t"])),
        "aruco_ms": 1000 * float(np.mean(st["ta"])),
        "aruco": 100 * n["aruco"] / vis,
        "aruco_wrong": n["aruco_wrong"],
        "apos_med": pct(st["apos"], 50),
        "apos_p95": pct(st["apos"], 95),
        "arot_med": pct(st["arot"], 50),
        "arot_p95": pct(st["arot"], 95),
    }


def block_noise(w: int, h: int, rng: np.random.Generator, block: int = 6) -> np.ndarray:
    """Random black and white blocks of `block` px: what JPEG at low quality can make of a noisy
    frame, and many pattern-sized blobs in every pass (pixel noise is blanked before those)."""
    small = rng.integers(0, 2, (h // block + 1, w // block + 1), dtype=np.uint8) * 255
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def noise_costs() -> None:
    """Seconds per frame, clean shelf against uniform noise and 6 px random blocks, at 1-16 Mpx."""
    print()
    print(
        "| frame | clean shelf (s) | noise (s) | noise ÷ clean | 6 px blocks (s) | blocks ÷ clean "
        "| single threshold + frame-wide contours on noise (s) |"
    )
    print("|---|---|---|---|---|---|---|")
    dims = [Dims(240.0, 180.0, 120.0), Dims(200.0, 150.0, 100.0), Dims(300.0, 200.0, 150.0)]
    rng = np.random.default_rng(0)
    for w, h in ((1280, 800), (1920, 1080), (2560, 1600), (5120, 3200)):
        scene = shelf_render.shelf_scene(7, (w, h), n_boxes=3, same_sku=False, stack=False)
        clean = shelf_render.render(scene, supersample=1)
        cal = calibration_from_dict(scene.camera.calibration_doc())
        noise = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        blocks = block_noise(w, h, rng)

        runs = 3 if w * h < 8e6 else 1

        def best(img, cal=cal, runs=runs):
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                analyse_frame(img, cal, dims)
                times.append(time.perf_counter() - t0)
            return min(times)

        c, nz, bl = best(clean), best(noise), best(blocks)
        old = "-"  # at 16 Mpx the frame-wide hierarchy takes minutes
        if w * h < 8e6:
            t0 = time.perf_counter()
            grey = cv2.cvtColor(noise, cv2.COLOR_BGR2GRAY)
            _, binary = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
            old = f"{time.perf_counter() - t0:.3f}"
        print(
            f"| {w}x{h} ({w * h / 1e6:.1f} Mpx) | {c:.3f} | {nz:.3f} | {nz / c:.2f} "
            f"| {bl:.3f} | {bl / c:.2f} | {old} |",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--res", default="320x240,640x480,1920x1080")
    ap.add_argument("--memory-frames", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--shelf-frames", type=int, default=40, help="frames per shelf set (0: skip)")
    ap.add_argument("--noise", action="store_true", help="also time noise frames at 1 to 16 Mpx")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    kept = keep_frame_buffers()  # as the service and `rfid-pose detect` run the pose core (app.pose.heap)
    print(
        f"# bench_pose: {args.frames} frames per resolution, seed {args.seed}, OpenCV {cv2.__version__}, "
        f"numpy {np.__version__}, {platform.processor() or platform.machine()}, cv2 threads 1, "
        f"C heap keeps frame buffers: {kept}"
    )
    print()
    print(
        "| res | method | posed % | wrong sides | pos err med / p95 (mm) | rot err med / p95 (°) "
        "| ms / frame | ÷ ArUco detect | (interleaved) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for res in args.res.split(","):
        w, h = (int(v) for v in res.lower().split("x"))
        t0 = time.perf_counter()
        out = run_resolution(w, h, args.frames, args.seed * 100_000)
        for m, r in out.items():
            extra = f" (XY {r['xy_med']:.2f})" if "xy_med" in r else ""
            label = {"pinhole": "pinhole (default)", "thesis": "thesis", "aruco": "ArUco 4x4 + IPPE_SQUARE"}[
                m
            ]
            print(
                f"| {w}x{h} | {label} | {r['posed']:.1f} | {int(r['wrong'])} | {r['pos_med']:.3f} / "
                f"{r['pos_p95']:.3f}{extra} | {r['rot_med']:.3f} / {r['rot_p95']:.3f} | {r['ms']:.2f} | "
                f"{r['ratio']:.2f} | {r['ratio_interleaved']:.2f} |",
                flush=True,
            )
        print(f"<!-- {res}: {time.perf_counter() - t0:.0f} s including rendering -->", flush=True)
    if args.shelf_frames:
        detector = cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
        )
        print()
        print(
            "| set | up faces fully visible (stacked) | posed % | wrong sides | guesses between equal boxes "
            "| pos err med / p95 (mm) | rot err med / p95 (°) | ms / frame | ArUco decoded % "
            "| ArUco wrong sides "
            "| ArUco pos med / p95 (mm) | ArUco rot med / p95 (°) | ArUco detect ms | ÷ ArUco |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        sets = [
            ("shelf 640x480", (640, 480), False, False),
            ("shelf 1920x1080", (1920, 1080), False, False),
            ("harsh 640x480", (640, 480), True, False),
            ("square shelf 640x480", (640, 480), False, True),
        ]
        for name, size, harsh, square in sets:
            r = shelf_set(size, args.shelf_frames, 50_000 + 1000 * args.seed, harsh, detector, square)
            print(
                f"| {name} | {r['visible']} ({r['stacked']}) | {r['posed']:.1f} | {r['wrong']} "
                f"| {r['guess']} | {r['pos_med']:.3f} / {r['pos_p95']:.3f} "
                f"| {r['rot_med']:.3f} / {r['rot_p95']:.3f} | {r['ms']:.2f} "
                f"| {r['aruco']:.1f} | {r['aruco_wrong']} | {r['apos_med']:.2f} / {r['apos_p95']:.2f} "
                f"| {r['arot_med']:.2f} / {r['arot_p95']:.2f} | {r['aruco_ms']:.2f} "
                f"| {r['ms'] / r['aruco_ms']:.2f} |",
                flush=True,
            )
    if args.noise:
        noise_costs()
    if args.memory_frames:
        before, after, growth = memory_run(args.memory_frames)
        print()
        print(
            f"memory: RSS {before:.1f} MB after warm-up, {after:.1f} MB after {args.memory_frames} frames "
            f"(growth {growth:+.2f} MB)"
        )


if __name__ == "__main__":
    main()

"""Accuracy of `rfid-pose calibrate` on synthetic views: intrinsics, surface frame, and box poses.

1. Intrinsics: for each of N random cameras (horizontal field of view 45-70°, principal point up to
   25 px off centre, k1 -0.3..0.1, k2, p1, p2), V views of the 7x5 / 30 mm board are rendered
   (the foundation's renderer: exact homography warp, anti-aliasing, OpenCV distortion, blur 0.6 px,
   noise 2 grey levels), detected with OpenCV's CharucoDetector and calibrated with
   calibrateCameraExtended. Reported: re-projection RMS, focal length error (%), principal point
   error (px), each as median / worst over the cameras, against the targets of issue 7.
2. Surface and boxes: on the thesis bench (640x480, 600 mm up, tilt 0-12°), intrinsics from 12 views,
   then the board lying on the shelf (the A4 7x5 / 30 mm board, and an A3 9x7 / 40 mm one), then
   boxes posed with the recovered file and with the true camera: |ΔP| (mm) and ΔR (°).

    python benchmarks/bench_calibration.py [--cameras 20] [--views 15] [--benches 8] [--seed 0]
"""

from __future__ import annotations

import argparse
import platform
import time

import cv2
import numpy as np

from app.calibrate.board import BoardDetector, BoardSpec
from app.calibrate.intrinsics import calibrate_views
from app.calibrate.surface import surface_calibration
from app.calibrate.synthetic import Intrinsics, random_intrinsics, render_views, shelf_board_quad, view_poses
from app.pose.dims import Dims
from app.pose.estimate import estimate_poses
from app.pose.rotation import rotation_angle_deg
from app.sim.render import BoxPlacement, CameraModel, render, render_quads

A4 = BoardSpec(squares_x=7, squares_y=5, square_mm=30, marker_mm=22)
A3 = BoardSpec(squares_x=9, squares_y=7, square_mm=40, marker_mm=30)
TARGETS = {"rms_px": 0.3, "focal_pct": 0.5, "pp_px": 2.0}


def calibrate(
    detector: BoardDetector,
    intr: Intrinsics,
    views: int,
    rng: np.random.Generator,
    seed: int,
    peer: bool = False,
):
    """`calibrate intrinsics` on rendered views; with `peer`, also the camera matrix of a plain
    OpenCV pipeline on the same images (CharucoDetector's corners, cv2.calibrateCamera, defaults)."""
    images = render_views(intr, A4, view_poses(intr, A4, views, rng), seed=seed)
    dets = [(f"v{i}", detector.detect(img), None) for i, img in enumerate(images)]
    res = calibrate_views(detector, dets, intr.image_size)
    if not peer:
        return res
    plain = BoardDetector(A4, refine=False)
    raw = [plain.detect(img) for img in images]
    raw = [d for d in raw if d.count >= 4]
    k = cv2.calibrateCamera(
        [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in raw],
        [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in raw],
        intr.image_size,
        None,
        None,
    )[1]
    return res, k


def med_max(values: list[float]) -> str:
    return f"{np.median(values):7.3f} / {np.max(values):7.3f}"


def bench_intrinsics(cameras: int, views: int, seed: int, size: tuple[int, int]) -> bool:
    detector = BoardDetector(A4)
    rms, focal, pp, secs, peer_focal, peer_pp = [], [], [], [], [], []
    for c in range(cameras):
        rng = np.random.default_rng(seed + c)
        intr = random_intrinsics(rng, size)
        t0 = time.perf_counter()
        res, k_peer = calibrate(detector, intr, views, rng, seed + c, peer=True)
        secs.append(time.perf_counter() - t0)
        k, kt = res.camera_matrix, intr.camera_matrix
        rms.append(res.rms)
        for kk, f_list, p_list in ((k, focal, pp), (k_peer, peer_focal, peer_pp)):
            f_list.append(100 * max(abs(kk[0, 0] / kt[0, 0] - 1), abs(kk[1, 1] / kt[1, 1] - 1)))
            p_list.append(float(np.hypot(kk[0, 2] - kt[0, 2], kk[1, 2] - kt[1, 2])))
    print(
        f"\n1. intrinsics: {cameras} random cameras, {views} views each, {size[0]}x{size[1]}, board 7x5/30 mm"
    )
    print(f"   {'':24} {'median / worst':>17}   target   met")
    rows = [
        ("re-projection RMS, px", rms, "rms_px"),
        ("focal length error, %", focal, "focal_pct"),
        ("principal point error, px", pp, "pp_px"),
    ]
    ok = True
    for name, values, key in rows:
        met = max(values) <= TARGETS[key]
        ok &= met
        print(f"   {name:<26} {med_max(values)}   {TARGETS[key]:>5}   {'yes' if met else 'NO'}")
    print(
        f"   plain cv2.calibrateCamera, same images (CharucoDetector corners): focal "
        f"{med_max(peer_focal)} %, principal point {med_max(peer_pp)} px; mean focal "
        f"{np.mean(focal):.4f} vs {np.mean(peer_focal):.4f} %, "
        f"mean pp {np.mean(pp):.3f} vs {np.mean(peer_pp):.3f} px"
    )
    print(f"   time per camera (render + detect + calibrate x2): median {np.median(secs):.2f} s")
    return ok


def bench_surface(benches: int, seed: int) -> None:
    detector = BoardDetector(A4)
    print(
        f"\n2. surface + boxes: {benches} thesis benches (640x480, 600 mm up), intrinsics from 12 views, "
        "3 boxes each"
    )
    heads = ("frame rot err °", "box |dP| mm", "box dR °")
    print(f"   {'surface board':<22} {'tilt':>5}  " + "  ".join(f"{h:>17}" for h in heads))
    print(f"   {'':<22} {'':>5}  " + "  ".join(f"{'median / worst':>17}" for _ in heads))
    for spec, origin, label in ((A4, (100.0, 80.0), "A4 7x5 / 30 mm"), (A3, (20.0, 10.0), "A3 9x7 / 40 mm")):
        surf_detector = BoardDetector(spec)
        for tilt in (0.0, 6.0, 12.0):
            rot, dps, drs = [], [], []
            for b in range(benches):
                rng = np.random.default_rng(seed + 1000 + b)
                dist = (
                    float(rng.uniform(-0.25, 0.05)),
                    float(rng.uniform(-0.05, 0.1)),
                    *(float(v) for v in rng.uniform(-0.002, 0.002, 2)),
                    0.0,
                )
                cam = CameraModel.thesis_bench(
                    640,
                    480,
                    tilt_deg=tilt,
                    tilt_dir_deg=float(rng.uniform(0, 360)),
                    dist_coeffs=dist,
                    camera_height=float(rng.uniform(560, 640)),
                )
                intr = Intrinsics(cam.camera_matrix, cam.dist_coeffs, cam.image_size)
                res = calibrate(detector, intr, 12, rng, seed + b)
                shelf = render_quads([shelf_board_quad(spec, origin=origin)], cam, rng=rng)
                det = surf_detector.detect(shelf)
                surf = surface_calibration(
                    det, spec, res.camera_matrix, res.dist_coeffs, cam.image_size, origin=origin
                )
                true, rec = cam.to_calibration(), surf.calibration
                rot.append(rotation_angle_deg(rec.rotation, true.rotation))
                for i in range(3):
                    dims = Dims.sorted(*rng.uniform([90, 60, 35], [152, 110, 80]))
                    box = BoxPlacement(
                        dims,
                        int(rng.integers(1, 7)),
                        float(rng.uniform(0, 360)),
                        float(rng.uniform(110, 300)),
                        float(rng.uniform(85, 220)),
                    )
                    scene = render([box], cam, seed=seed + 100 * b + i)
                    a = estimate_poses(scene.image, true, dims)
                    r = estimate_poses(scene.image, rec, dims)
                    if len(a) == 1 and len(r) == 1:
                        dps.append(float(np.linalg.norm(a[0].P - r[0].P)))
                        drs.append(rotation_angle_deg(a[0].R, r[0].R))
            print(
                f"   {label:<22} {tilt:>4.0f}°  {med_max(rot)}  {med_max(dps)}  {med_max(drs)}"
                f"   ({len(dps)} boxes)"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cameras", type=int, default=20)
    ap.add_argument("--views", type=int, default=15)
    ap.add_argument("--benches", type=int, default=8)
    ap.add_argument("--res", default="640x480,1280x960")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(
        f"bench_calibration: OpenCV {cv2.__version__}, numpy {np.__version__}, {platform.machine()}, "
        f"Python {platform.python_version()}; seed {args.seed}"
    )
    t0 = time.perf_counter()
    ok = True
    for res in args.res.split(","):
        w, h = (int(v) for v in res.split("x"))
        ok &= bench_intrinsics(args.cameras, args.views, args.seed, (w, h))
    if args.benches > 0:
        bench_surface(args.benches, args.seed)
    print(
        f"\nintrinsics targets {'all met' if ok else 'NOT all met'}; total {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()

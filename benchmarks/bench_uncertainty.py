"""Do the 95 % bounds hold? Coverage and sharpness of `uncertainty` on renders with known truth.

Sets (one box per frame, the scenes of bench_pose: random box, side, angle, position, camera tilt up to
15°, lens distortion, gain, tint, specks; 20 consecutive frames share one random camera):

- `320x240`, `640x480`, `1920x1080`: the scenes' own photometry (blur 0.3-0.9 px, noise 0.5-4 grey levels);
- `harsh` (640x480): heavy blur sigma 1.2-2.2 px, contrast times 0.45-0.7, noise sigma 4-9, JPEG
  quality 50-70;
- `square` (640x480): the `640x480` scenes with the box turned square to the camera, within 3°,
  as boxes stand on a shelf that the camera looks at square (the other sets' random angles put
  one box in twenty that near the pixel grid, whose edges' sub-pixel errors do not average out);
- `shelf-640x480`, `shelf-1920x1080`, `shelf-harsh` (640x480): the shelf issue's scenes
  (tests/shelf_render.py, as bench_pose's shelf sets: 2-5 cardboard boxes, same-SKU pairs, stacks,
  labels, tape, vignetting, light gradient, glare; harsh: heavy blur, low contrast, JPEG), posed as the
  service does (shelf core, then the assignment by dimensions), one row per box whose up face is fully
  visible (`--shelf-frames` frames: about 3.3 such boxes a frame): posed where the box is `ok`, or
  `ambiguous` with its own pattern among the candidates (`posed` counts both, `ok` the first);
- `shelf-raised` (640x480): those shelves with every box standing on an untagged flat box or tray
  20-65 mm tall (`shelf_render.plinth`), lower than any given box, so that no stack of them explains
  it: the up faces' heights are measured (`quality.support` = `measured`), where `z_95` is checked;
- `shelf-square` (640x480): the `shelf-640x480` shelves with every box square to the shelf, within
  3°, as on a real shelf (`square` above says why).

Per set and method: posed frames, coverage (the share of poses whose true error lies inside the bound:
target 95 % ± 3 %) of `xy_95` (|ΔP| on the plane), `angle_95_deg` (the yaw φ) and `z_95` where the
height is measured, and sharpness (median bound ÷ median true error: target ≤ 3). Poses with the wrong
side (on a shelf: or another box's pattern) are counted apart (their error is not a measurement
error; on a shelf also a box whose up face is hidden and that is `ok` all the same: "+ N hidden").
`z_95` is checked where the height is measured (`quality.support` = `measured`) and, apart, where
it was snapped to a stack of the given boxes (exact when the snap is right: no error to bound, but a
wrong snap must fall inside `z_95`); heights snapped to the surface are the PML's. A reliability
diagram (PNG): poses binned by their predicted bound, each bin's observed 95 % error quantile against
its median bound.

The model's constants (app/pose/uncertainty.py) were fitted on `--seed 900000`; the figures in the
README are from the held-out `--seed 200000` (a different seed range: other scenes, other noise).

    python benchmarks/bench_uncertainty.py [--frames 2000] [--shelf-frames 600]
        [--sets 320x240,640x480,1920x1080,harsh,square,shelf-640x480,shelf-1920x1080,shelf-harsh,
                shelf-raised,shelf-square]
        [--seed 200000] [--workers 2] [--per-camera 20] [--png docs/img/uncertainty_reliability.png]
        [--records FILE.jsonl] [--from-records FILE.jsonl,…]

Frames are rendered with 2x2 supersampling (bench_pose: 4x4) except at 320x240, to keep 8,000 frames
within minutes on two shared cores; shelves with 1x1 (`shelf_frame` says why). The constants are refitted from
records by benchmarks/fit_uncertainty.py (its docstring has the commands).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np

from app.pose.assign import Choice, as_detection, assign_by_dimensions
from app.pose.calibration import calibration_from_dict
from app.pose.dims import Dims
from app.pose.estimate import analyse_frame
from app.pose.uncertainty import (
    Z95,
    CalibrationQuality,
    EdgeEvidence,
    ThesisEvidence,
    bounds,
    pinhole_sigmas,
    thesis_sigmas,
)
from app.sim.render import Photometry, render
from app.sim.scenes import Scene, random_box, random_camera, random_photometry

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import shelf_render

SETS = (
    "320x240",
    "640x480",
    "1920x1080",
    "harsh",
    "square",
    "shelf-640x480",
    "shelf-1920x1080",
    "shelf-harsh",
    "shelf-raised",
    "shelf-square",
)
# bench_pose's shelf seeds start at 50_000 + 1000 x its --seed; these sets add their own seed to this.
SHELF_SEED0 = 1_000_000
# The pose's raw figures kept in the records beside the evidence (for fitting and for looking into misses).
QUALITY_KEPT = ("size_error", "aspect_error", "skew_deg", "height_measured", "support_z", "edge_rms_px")
METHODS = ("pinhole", "thesis")
FIELDS = ("xy", "angle", "z")


def harsh(ph: Photometry, rng: np.random.Generator) -> tuple[Photometry, int]:
    gain = float(rng.uniform(0.45, 0.7))
    white = ph.black + gain * (ph.white - ph.black)
    return (
        replace(
            ph, white=white, blur_sigma=float(rng.uniform(1.2, 2.2)), noise_sigma=float(rng.uniform(4, 9))
        ),
        int(rng.integers(50, 71)),
    )


def scene_for(seed: int, width: int, height: int, per_camera: int) -> Scene:
    """bench_pose's random scene, except that `per_camera` consecutive seeds share one random camera
    (its lens-distortion map is the renderer's main cost at 1920x1080, and it is cached per camera)."""
    camera = random_camera(np.random.default_rng(seed - seed % per_camera), width, height)
    rng = np.random.default_rng([seed, 1])
    return Scene(camera, (random_box(rng),), random_photometry(rng), int(rng.integers(0, 6)), seed)


def squared(scene: Scene, rng: np.random.Generator) -> Scene:
    """The scene with its box square to the camera (`shelf_render.squared_phi`)."""
    box = scene.boxes[0]
    return replace(scene, boxes=(replace(box, phi_deg=shelf_render.squared_phi(box.phi_deg, rng)),))


def frame(args: tuple[str, int, int]) -> list[dict[str, object]]:
    """Render one frame of a set and pose it with both methods: truth, estimate, bounds, evidence."""
    name, seed, per_camera = args
    if name.startswith("shelf-"):
        return shelf_frame(name, seed)
    w, h = (640, 480) if name in ("harsh", "square") else (int(v) for v in name.split("x"))
    scene = scene_for(seed, w, h, per_camera)
    if name == "square":
        scene = squared(scene, np.random.default_rng([seed, 3]))
    ph, quality = scene.photometry, None
    if name == "harsh":
        ph, quality = harsh(ph, np.random.default_rng(seed + 7))
    supersample = 4 if w <= 320 else 2  # time: 2x2 is plenty where a pattern spans tens of pixels
    out = render(
        scene.boxes, scene.camera, photometry=ph, specks=scene.specks, seed=seed, supersample=supersample
    )
    image = out.image
    if quality is not None:
        _, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    calib = scene.camera.to_calibration()
    truth = out.truths[0]
    rows: list[dict[str, object]] = []
    for method in METHODS:
        dets = analyse_frame(image, calib, [b.dims for b in scene.boxes], method=method).detections
        row: dict[str, object] = {"set": name, "seed": seed, "method": method, "posed": bool(dets)}
        if dets:
            d = dets[0]
            dphi = (d.phi_deg - truth.phi_deg + 180.0) % 360.0 - 180.0
            assert d.uncertainty is not None
            row.update(
                wrong_side=d.side != truth.side,
                xy=float(np.hypot(*(d.P[:2] - truth.P[:2]))),
                angle=abs(dphi),
                z=abs(float(d.P[2] - truth.P[2])),
                xy_95=d.uncertainty.xy_95,
                angle_95=d.uncertainty.angle_95_deg,
                z_95=d.uncertainty.z_95,
                support=d.quality.get("support"),
                height_sigma=d.quality.get("height_sigma"),
                snap_95=d.fits[0].snap_95 if d.fits else 0.0,
                quality={k: d.quality.get(k) for k in QUALITY_KEPT},
                evidence=asdict(d.evidence)
                if isinstance(d.evidence, EdgeEvidence | ThesisEvidence)
                else None,
            )
        rows.append(row)
    return rows


def shelf_frame(name: str, seed: int) -> list[dict[str, object]]:
    """One random shelf of tests/shelf_render.py (2-5 boxes, same-SKU pairs, stacks, labels, tape;
    `shelf-harsh`: heavy blur, low contrast, glare, JPEG), posed as the service poses it: the shelf
    core, then the assignment by dimensions. One row per box whose up face is fully visible: the pose
    of its own pattern where the box is `ok`, or `ambiguous` with its own pattern among the
    candidates (the pose the service gives once its weaker cues, continuity or arrival, pick it;
    `assigned` says which): its truth, bounds and evidence. A box given another box's pattern or the
    wrong side counts apart, like a wrong side of the one-box sets; so does a box whose up face is
    not visible (under a stack, outside the view) and is `ok` all the same (a row with `visible`
    false). Rendered at 1x supersampling: at 2x (the renderer's default, bench_pose's) the frames cost
    twice as much and the share of patterns posed is the same (135 of 138 fully visible at either on
    seeds 200000-200039 at 640x480); the yaw's median error is 0.028° at 2x against 0.037° at 1x,
    so 1x errs on the side of wider misses."""
    at_640 = ("shelf-harsh", "shelf-raised", "shelf-square")
    res = "640x480" if name in at_640 else name.removeprefix("shelf-")
    w, h = (int(v) for v in res.split("x"))
    scene = shelf_render.shelf_scene(
        SHELF_SEED0 + seed,
        (w, h),
        harsh=name == "shelf-harsh",
        raised=name == "shelf-raised",
        square=name == "shelf-square",
    )
    image = shelf_render.render(scene, supersample=1)
    calib = calibration_from_dict(scene.camera.calibration_doc())
    # The tagged boxes, as the reader would give them: the plinths of `shelf-raised` carry no tag.
    tagged = [i for i, b in enumerate(scene.boxes) if b.pattern]
    dims = [Dims(*scene.boxes[i].dims) for i in tagged]
    detections = analyse_frame(image, calib, dims).detections
    decided = assign_by_dimensions(detections, dims)
    rows: list[dict[str, object]] = []
    for k, i in enumerate(tagged):
        box, a = scene.boxes[i], decided[k]

        def own(c: Choice, i: int = i) -> bool:
            # the box's own pattern, not another's
            return shelf_render.at_own_pattern(scene, i, c.detection.image_px, 0.02 * w)

        choice: Choice | None = None
        if a.status == "ok" and a.choice is not None:
            choice = a.choice
        elif a.status == "ambiguous":
            choice = next((c for c in a.candidates if own(c)), None)
        visible = shelf_render.fully_visible(scene, i)
        if not visible and not (a.status == "ok" and choice is not None and not own(choice)):
            continue  # only a hidden box reported `ok` at another's pattern has a row
        row: dict[str, object] = {
            "set": name,
            "seed": seed,
            "box": i,
            "method": "pinhole",
            "posed": choice is not None,
            "assigned": a.status,
            "visible": visible,
            "stacked": box.support > 0,
        }
        if choice is not None:
            d = as_detection(choice, dims[k])
            dphi = (d.phi_deg - box.phi_deg + 180.0) % 360.0 - 180.0
            assert d.uncertainty is not None
            row.update(
                wrong_side=d.side != box.side_up or not own(choice),
                xy=float(np.hypot(*(d.P[:2] - box.P[:2]))),
                angle=abs(dphi),
                z=abs(float(d.P[2] - box.P[2])),
                xy_95=d.uncertainty.xy_95,
                angle_95=d.uncertainty.angle_95_deg,
                z_95=d.uncertainty.z_95,
                support=d.quality.get("support"),
                height_sigma=d.quality.get("height_sigma"),
                snap_95=choice.fit.snap_95,  # as_detection gives the chosen fit's own uncertainty
                P_z=float(d.P[2]),
                support_true=float(box.support),
                best_fit=choice.fit is d.fits[0],
                quality={k: d.quality.get(k) for k in QUALITY_KEPT},
                evidence=asdict(d.evidence) if isinstance(d.evidence, EdgeEvidence) else None,
            )
        rows.append(row)
    return rows


def rebound(row: dict[str, object]) -> dict[str, object]:
    """The row's bounds computed again from its stored evidence with the model's current constants
    (the renders' calibration is exact: no calibration term). The constants change only the bounds,
    never P or R, so this is what a new run would print, without rendering again."""
    ev = row.get("evidence")
    if not row["posed"] or not isinstance(ev, dict):
        return row
    if row["method"] == "pinhole":
        e = EdgeEvidence(**{k: tuple(v) if isinstance(v, list) else v for k, v in ev.items()})
        a, b, angle = pinhole_sigmas(e)
        unit_px, pattern_px, lever, offset = e.unit_px, e.pattern_px, e.lever, 0.0
    else:
        t = ThesisEvidence(**ev)
        offset, a, angle = thesis_sigmas(t)
        b = a
        unit_px, pattern_px, lever = t.unit_px, t.pattern_px, 0.0
    # A height measured rather than snapped to a support carries its sigma into z_95 (as the pose core).
    h_sigma = float(row.get("height_sigma") or 0.0) if row.get("support") == "measured" else 0.0  # type: ignore[arg-type]
    u = bounds(
        a,
        b,
        angle,
        unit_px=unit_px,
        pattern_px=pattern_px,
        calibration=CalibrationQuality(),
        height_sigma=h_sigma,
        height_95=float(row.get("snap_95") or 0.0),  # type: ignore[arg-type]
        lever=lever,
        offset=offset,
    )
    return {**row, "xy_95": u.xy_95, "angle_95": u.angle_95_deg, "z_95": u.z_95}


def collect(
    sets: list[str],
    frames: int,
    seed: int,
    workers: int,
    per_camera: int,
    records: str | None,
    shelf_frames: int = 600,
) -> list[dict[str, object]]:
    """Every frame of every set, with `workers` processes; each frame's rows also appended to the JSON
    lines file `records` as they come (a long run that is stopped keeps what it did)."""
    # The sets take turns, a camera's block of frames at a time: a run stopped early has some of each.
    count = {name: shelf_frames if name.startswith("shelf-") else frames for name in sets}
    jobs = [
        (name, seed + i, per_camera)
        for block in range(0, max(count.values(), default=0), per_camera)
        for name in sets
        for i in range(block, min(block + per_camera, count[name]))
    ]
    rows: list[dict[str, object]] = []
    t0 = time.perf_counter()
    sink = open(records, "a", encoding="utf-8") if records else None  # noqa: SIM115 - closed below
    try:
        with multiprocessing.get_context("fork").Pool(
            workers, initializer=cv2.setNumThreads, initargs=(1,)
        ) as pool:
            for k, r in enumerate(pool.imap_unordered(frame, jobs, chunksize=per_camera), 1):
                rows.extend(r)
                if sink is not None:
                    sink.writelines(json.dumps(row) + "\n" for row in r)
                    sink.flush()
                if k % 500 == 0:
                    print(f"  {k}/{len(jobs)} frames, {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        if sink is not None:
            sink.close()
    return rows


def gaussian_floor(bounds: np.ndarray, draws: int = 64) -> float:
    """The sharpness (median bound ÷ median error) that these yaw bounds would have if each were exactly
    right: every pose's error drawn from a normal whose 95 % bound it is (sigma = bound / 1.96). For
    a one-axis error that is 1.96 / 0.674 = 2.91 when all bounds are equal and more the more they
    differ (3.06 when their log has a standard deviation of 0.5): what no calibrated bound can beat."""
    rng = np.random.default_rng(0)
    errors = np.abs(rng.standard_normal((draws, len(bounds)))) * (bounds / Z95)
    return float(np.median(bounds) / np.median(errors))


def summarise(rows: list[dict[str, object]], sets: list[str]) -> list[str]:
    lines = [
        "| set | method | posed | wrong side | xy coverage | xy_95 med / err med (×) | angle coverage "
        "| angle_95 med / err med (×; floor) | z measured: poses: coverage | z_95 med / err med (×) "
        "| z snapped to a stack: poses: coverage | z_95 med / err med (×) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in sets:
        for method in METHODS:
            every = [r for r in rows if r["set"] == name and r["method"] == method]
            sel = [r for r in every if r.get("visible", True)]
            good = [r for r in sel if r["posed"] and not r["wrong_side"]]
            if not sel:
                continue
            wrong = sum(1 for r in sel if r["posed"] and r["wrong_side"])
            hidden = len(every) - len(sel)  # hidden boxes reported `ok` at another box's pattern
            posed = f"{len(good) + wrong}/{len(sel)}"
            if name.startswith("shelf-"):
                posed += f" (ok {sum(1 for r in sel if r['posed'] and r.get('assigned') == 'ok')})"
            cells = [name, method, posed, f"{wrong} + {hidden} hidden" if hidden else str(wrong)]
            for f in ("xy", "angle"):
                err = np.array([r[f] for r in good], float)
                bound = np.array([r[f"{f}_95"] for r in good], float)
                if len(err) == 0:
                    cells += ["-", "-"]
                    continue
                cov = 100 * float(np.mean(err <= bound))
                unit = "mm" if f == "xy" else "°"
                med_b, med_e = float(np.median(bound)), float(np.median(err))
                floor = f"; {gaussian_floor(bound):.2f}" if f == "angle" else ""
                cells += [
                    f"{cov:.1f} %",
                    f"{med_b:.4f} / {med_e:.4f} {unit} ({med_b / max(med_e, 1e-12):.2f}{floor})",
                ]
            snapped = [r for r in good if r.get("support") == "stack"]
            measured = [r for r in good if r.get("support") == "measured"]
            for kind in (measured, snapped):
                if not kind:
                    cells += ["0", "-"]
                    continue
                z_err = np.array([r["z"] for r in kind], float)
                z_b = np.array([r["z_95"] for r in kind], float)
                # A height snapped to a stack is exact when the snap is right (z_95 = the calibration's
                # share, 0 here): 1e-6 absorbs the sum of box heights' rounding, nothing else.
                cov = f"{100 * float(np.mean(z_err <= z_b + 1e-6)):.1f} %"
                cells.append(f"{len(kind)}: {cov}")
                med_b, med_e = float(np.median(z_b)), float(np.median(z_err))
                cells.append(
                    f"{med_b:.3f} / {med_e:.3f} mm ({med_b / med_e:.2f})"
                    if med_e > 1e-6
                    else f"{med_b:.3f} / {med_e:.3f} mm (most snaps right: error 0)"
                )
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def reliability_png(rows: list[dict[str, object]], sets: list[str], path: str) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    for ax, f, unit in ((axes[0], "xy", "mm"), (axes[1], "angle", "°")):
        lo, hi = np.inf, 0.0
        for name in sets:
            good = [r for r in rows if r["set"] == name and r["method"] == "pinhole" and r["posed"]]
            good = [r for r in good if not r["wrong_side"] and r.get("visible", True)]
            if len(good) < 50:
                continue
            err = np.array([r[f] for r in good], float)
            bound = np.array([r[f"{f}_95"] for r in good], float)
            order = np.argsort(bound)
            xs, ys = [], []
            for chunk in np.array_split(order, 10):
                xs.append(float(np.median(bound[chunk])))
                ys.append(float(np.quantile(err[chunk], 0.95)))
            ax.plot(xs, ys, "o-", label=name, ms=4)
            lo, hi = min(lo, min(xs), min(ys)), max(hi, max(xs), max(ys))
        if hi > 0:
            ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="ideal")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(f"predicted {f}_95 ({unit}), bin median")
        ax.set_ylabel(f"observed 95 % quantile of the true error ({unit})")
        ax.set_title(f"{f}: pinhole method, 10 bins per set")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument(
        "--shelf-frames", type=int, default=600, help="frames per shelf set (2-5 boxes each: ~2,000 poses)"
    )
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--seed", type=int, default=200_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--per-camera", type=int, default=20, help="frames per random camera")
    ap.add_argument("--png", default="docs/img/uncertainty_reliability.png")
    ap.add_argument(
        "--records",
        default=None,
        help="append every pose's truth, bounds and evidence to this JSON lines file",
    )
    ap.add_argument(
        "--from-records",
        default=None,
        help="no rendering: the poses of a saved run, their bounds recomputed with the current constants",
    )
    args = ap.parse_args()
    sets = args.sets.split(",")
    t0 = time.perf_counter()
    if args.from_records:
        rows = [
            rebound(json.loads(line))
            for path in args.from_records.split(",")
            for line in open(path, encoding="utf-8")  # noqa: SIM115 - read to the end at once
        ]
        seeds = sorted({int(r["seed"]) for r in rows})
        print(
            f"# from {args.from_records}: {len(rows)} rows, seeds {seeds[0]}..{seeds[-1]}, bounds recomputed"
        )
        sets = [s for s in sets if any(r["set"] == s for r in rows)]
    else:
        print(
            f"# bench_uncertainty: {args.frames} frames per one-box set, {args.shelf_frames} per shelf set, "
            f"seeds {args.seed}.. (shelves: shelf_scene seeds {SHELF_SEED0 + args.seed}..), "
            f"{args.per_camera} frames per random camera, OpenCV {cv2.__version__}, numpy {np.__version__}, "
            f"{platform.machine()}, {args.workers} workers"
        )
        rows = collect(
            sets, args.frames, args.seed, args.workers, args.per_camera, args.records, args.shelf_frames
        )
    print()
    print("\n".join(summarise(rows, sets)))
    print(f"\n<!-- {time.perf_counter() - t0:.0f} s -->")
    if args.png:
        reliability_png(rows, sets, args.png)
        print(f"reliability diagram: {args.png}")


if __name__ == "__main__":
    main()

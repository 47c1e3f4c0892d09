"""Fit the constants of the 95 % bounds (app/pose/uncertainty.py) to training records.

The records are bench_uncertainty's `--records` files (truth, bounds and evidence per pose). The model
is evaluated here in a vectorised copy (thousands of evaluations per fit); before anything is printed
or written, the copy is checked against the module's own `pinhole_sigmas` / `thesis_sigmas` on every
record, so a change of the model that is not made here too stops the fit instead of fitting something
else.

Objective, per set and per bound (xy, yaw), summed: w · (smoothed coverage - 0.95)² + λ · log(sharpness)²,
w = `--under` (1.6) where the coverage is below 95 % and 1 above
(coverage smoothed by a logistic of log(bound / error), width 0.08, 0.02 for the thesis method's xy
(`THESIS_TAU`), so that Nelder-Mead sees a slope);
Nelder-Mead in log space from several starts, the best kept. Constants the fit drives to nothing stay
at their floor. Then the widenings of `PINHOLE_APART` alone (`fit_apart`): the yaw's and the centre's
where the rectangle was inferred from three sides, the yaw's where its short sides were tilted, and
both where its width was inferred beside a label. `--write` puts the
fitted values into the dataclass defaults of app/pose/uncertainty.py (the one place they live) and
prints the diff's lines.

`--apart` names the widenings to fit apart again (the others keep the values their own, larger
fits gave); `--grid-only` fits the grid terms alone (`GRID_FITTED`: a side square to the pixel grid),
every other constant as it is.

The refit of 2026-12-25, on one command per step (the training seeds 900000.. are never the held-out
seeds 200000.. of the README's table; the second command adds 900 harsh shelves, a set whose
bounds vary most):

    python benchmarks/bench_uncertainty.py --frames 300 --shelf-frames 150 --seed 900000 \\
        --records train.jsonl --png /tmp/train.png
    python benchmarks/bench_uncertainty.py --sets shelf-harsh --shelf-frames 900 --seed 900300 \\
        --records train.jsonl --png /tmp/train_h.png
    python benchmarks/fit_uncertainty.py train.jsonl --methods pinhole \\
        --apart one_end_angle,tilted_end_angle --write
    python benchmarks/fit_uncertainty.py train.jsonl --methods thesis --grid-only --write

then the held-out check (README "How far a pose can be trusted").
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from app.pose import uncertainty as U
from app.pose.pattern import PATTERN_LONG_CELLS, PATTERN_SHORT_CELLS

PINHOLE_FITTED = (
    "stat_scale",
    "bias_px",
    "bias_power",
    "floor_px",
    "angle_scale",
    "angle_floor_px",
    "size_xy",
    "size_across",
    "size_cells",
    "skew_angle",
    "size_angle",
    "cells_along",
)
# The widenings fitted apart (`fit_apart`), each with the poses it applies to (the attribute of
# `Pinhole` that marks them), their label in the report, and the bound it widens (xy or the yaw's).
PINHOLE_APART = {
    "one_end_angle": ("one_end", "(three sides)", "angle"),  # rectangles inferred from three sides
    "one_end_xy": ("one_end", "(three sides)", "xy"),
    "tilted_end_angle": ("tilted", "(tilted ends)", "angle"),  # short sides tilted by blur or a label
    "one_long_xy": ("one_long", "(one long side)", "xy"),  # widths inferred beside a label
    "one_long_angle": ("one_long", "(one long side)", "angle"),
}
# The terms of a side square to the pixel grid. Random angles put a few per cent of a set near the
# grid, which the per-set objective would not see: bench_uncertainty's `square` set is those boxes,
# and the report shows the poses of every set whose long sides' points cross fewer pixels of the
# grid than GRID_SQUARE_PX (`Pinhole.square`).
GRID_FITTED = ("grid_xy", "grid_angle", "grid_cycles")
GRID_SQUARE_PX = 4.0
THESIS_FITTED = (
    "perspective_scale",
    "perspective_rel",
    "pixel_scale",
    "pixel_power",
    "contrast_power",
    "angle_scale",
    "angle_pixel",
    "angle_power",
    "angle_floor",
)
MODULE = Path(U.__file__)


def radius95(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    hi, lo = np.maximum(a, b), np.minimum(a, b)
    q = np.where(hi > 0, lo / np.maximum(hi, 1e-300), 0.0)
    return hi * np.interp(q * (len(U._R95) - 1), np.arange(len(U._R95)), U._R95)


def offset_radius95(offset: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    k = offset / np.maximum(sigma, 1e-300)
    top, tail = U._OFFSET_K[-1], U._OFFSET_R95[-1] - U._OFFSET_K[-1]
    return np.where(
        sigma > 0, sigma * np.where(k >= top, k + tail, np.interp(k, U._OFFSET_K, U._OFFSET_R95)), offset
    )


def usable(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["posed"] and not r.get("wrong_side") and isinstance(r.get("evidence"), dict)]


class Pinhole:
    """The pinhole rows' evidence as arrays, and the model's bounds for given constants."""

    def __init__(self, rows: list[dict]) -> None:
        self.rows = [r for r in rows if r["method"] == "pinhole"]
        ev = [r["evidence"] for r in self.rows]

        def g(k: str) -> np.ndarray:
            return np.array([e.get(k, 0.0) for e in ev], float)  # records older than a figure: 0

        self.set = np.array([r["set"] for r in self.rows])
        self.xy = np.array([r["xy"] for r in self.rows])
        self.angle = np.array([r["angle"] for r in self.rows])
        self.sig, self.pts, self.span, self.side = g("resid_sigma"), g("points"), g("span_var"), g("side_px")
        roll = np.array([e["roll"] for e in ev])
        self.length, self.unit, self.spread, self.ppx = (
            g("length"),
            g("unit_px"),
            g("spread_px"),
            g("pattern_px"),
        )
        self.long = (np.arange(4)[None, :] - roll[:, None]) % 2 == 0
        # a rectangle inferred from three sides: one short side without its points
        self.one_end = np.where(self.long, np.inf, self.pts).min(1) < U.MIN_SIDE_POINTS
        # a rectangle whose width was inferred from its length: one long side without its points
        self.one_long = np.where(self.long, self.pts, np.inf).min(1) < U.MIN_SIDE_POINTS
        self.tilted = np.array([bool(e.get("tilted_ends", False)) for e in ev])  # short sides tilted
        self.size_error, self.skew, self.lever = g("size_error"), g("skew_rad"), g("lever")
        self.cells_sigma = g("cells_sigma")
        # per side, the pixels its points cross across the pixel grid; unmeasured: no term (inf)
        self.grid = np.array([e.get("grid_cycles") or (math.inf,) * 4 for e in ev], float).reshape(-1, 4)
        # the poses whose long sides are square to the pixel grid (reported apart)
        self.square = (np.where(self.long, self.grid, np.inf).min(1) < GRID_SQUARE_PX)
        # A height's error moves P's x, y (`bounds`' lever term): its sigma where it was measured,
        # the snap's 95 % bound where it was snapped.
        self.h_sigma = np.array(
            [
                float(r.get("height_sigma") or 0.0) if r.get("support") == "measured" else 0.0
                for r in self.rows
            ]
        )
        self.h_95 = np.array([float(r.get("snap_95") or 0.0) for r in self.rows])

    def bounds(
        self, c: U.PinholeConstants, profiles: int = 24, span: float = 0.7
    ) -> tuple[np.ndarray, np.ndarray]:
        corr = c.corr_blurs * np.maximum(self.spread, c.min_spread_px)
        step = self.side * span / max(profiles - 1, 1)
        n_eff = np.maximum(self.pts * np.minimum(1.0, step / corr[:, None]), 2.0)
        s2 = (c.stat_scale * self.sig) ** 2
        grid = np.exp(-((self.grid / c.grid_cycles) ** 2))
        var_off = s2 / n_eff * (1.0 + c.grid_xy * grid * (n_eff - 1.0))
        var_along = np.where(
            self.one_end,  # the seen short side's offset alone (`pinhole_sigmas`)
            (np.where(self.pts >= U.MIN_SIDE_POINTS, var_off, 0.0) * ~self.long).sum(1),
            (var_off * ~self.long).sum(1) / 4,
        )
        half = 0.5 * PATTERN_SHORT_CELLS / PATTERN_LONG_CELLS
        var_across = np.where(
            self.one_long,  # the seen long side's offset and the inferred width's half (`pinhole_sigmas`)
            (np.where(self.pts >= U.MIN_SIDE_POINTS, var_off, 0.0) * self.long).sum(1)
            + half * half * (var_off * ~self.long).sum(1),
            (var_off * self.long).sum(1) / 4,
        )
        info = (n_eff * self.span / np.maximum(s2, 1e-30)).sum(1)
        var_angle = 1 / np.maximum(info, 1e-30)
        bias = c.bias_px * (self.spread / np.maximum(self.ppx / 22.0, 1e-6)) ** c.bias_power * self.unit
        floor = c.floor_px * self.unit
        blurred = np.where(self.cells_sigma > 0, c.size_cells, 1.0)
        shape = c.size_xy * blurred * self.size_error * self.length
        shape_across = c.size_across * blurred * self.size_error * self.length
        var_along = var_along + bias**2 + floor**2 + shape**2
        # the cells' centre, where there is one, weighed with the outline's (`pinhole_sigmas`)
        var_cells = (c.cells_along * self.cells_sigma) ** 2
        var_along = np.where(
            self.cells_sigma > 0, var_along * var_cells / np.maximum(var_along + var_cells, 1e-300), var_along
        )
        var_across = var_across + floor**2 + shape_across**2
        length = np.maximum(self.length, 1e-9)
        var_angle = (
            c.angle_scale**2 * var_angle
            + (c.angle_bias * np.hypot(bias, floor) / length) ** 2
            + (c.angle_floor_px * self.unit / length) ** 2
            + (c.skew_angle * self.skew) ** 2
            + (c.size_angle * self.size_error) ** 2
        )
        var_angle = var_angle * (1.0 + c.grid_angle * (grid * self.long).sum(1) / 2) ** 2
        var_angle = var_angle * np.where(self.one_end, c.one_end_angle**2, 1.0)
        var_angle = var_angle * np.where(self.tilted, c.tilted_end_angle**2, 1.0)
        var_angle = var_angle * np.where(self.one_long, c.one_long_angle**2, 1.0)
        var_along = var_along * np.where(self.one_end, c.one_end_xy**2, 1.0)
        var_across = var_across * np.where(self.one_end, c.one_end_xy**2, 1.0)
        var_along = var_along * np.where(self.one_long, c.one_long_xy**2, 1.0)
        var_across = var_across * np.where(self.one_long, c.one_long_xy**2, 1.0)
        xy = np.hypot(
            radius95(np.sqrt(var_along), np.sqrt(var_across)),
            self.lever * np.hypot(U.Z95 * self.h_sigma, self.h_95),
        )
        return xy, np.degrees(U.Z95 * np.sqrt(var_angle))

    def module_bounds(self, c: U.PinholeConstants) -> tuple[np.ndarray, np.ndarray]:
        xy, ang = [], []
        for r in self.rows:
            e = U.EdgeEvidence(
                **{k: tuple(v) if isinstance(v, list) else v for k, v in r["evidence"].items()}
            )
            a, b, angle = U.pinhole_sigmas(e, c=c)
            hs = float(r.get("height_sigma") or 0.0) if r.get("support") == "measured" else 0.0
            u = U.bounds(
                a,
                b,
                angle,
                unit_px=e.unit_px,
                pattern_px=e.pattern_px,
                calibration=U.CalibrationQuality(),
                height_sigma=hs,
                height_95=float(r.get("snap_95") or 0.0),
                lever=e.lever,
            )
            xy.append(u.xy_95)
            ang.append(math.degrees(U.Z95 * angle))
        return np.array(xy), np.array(ang)


class Thesis:
    def __init__(self, rows: list[dict]) -> None:
        self.rows = [r for r in rows if r["method"] == "thesis"]
        self.ev = [U.ThesisEvidence(**r["evidence"]) for r in self.rows]
        self.set = np.array([r["set"] for r in self.rows])
        self.xy = np.array([r["xy"] for r in self.rows])
        self.angle = np.array([r["angle"] for r in self.rows])

        def g(k: str) -> np.ndarray:
            return np.array([getattr(e, k) for e in self.ev], float)

        self.pb, self.unit, self.length = g("perspective_bias"), g("unit_px"), g("length")
        # The ratios the constants' powers act on (`thesis_sigmas`), once: the fit evaluates thousands
        # of constants on the same records. An unknown contrast (0) counts as the reference.
        self.size = U.PATTERN_REF_PX / np.maximum(g("pattern_px"), 1e-9)
        contrast = g("contrast")
        known = contrast > 0
        self.contrast = np.where(known, U.CONTRAST_REF / np.where(known, contrast, 1.0), 1.0)
        self.half = np.maximum(self.length / 2, 1e-9)
        self.grid = np.array([np.inf if e.grid_cycles is None else e.grid_cycles for e in self.ev])

    def bounds(self, c: U.ThesisConstants) -> tuple[np.ndarray, np.ndarray]:
        contrast = self.contrast**c.contrast_power
        grid = np.exp(-((self.grid / c.grid_cycles) ** 2))
        staircase = c.pixel_scale * self.size**c.pixel_power * contrast * self.unit * (1 + c.grid_xy * grid)
        sigma = np.hypot(staircase, c.perspective_rel * self.pb)
        ends = c.angle_pixel * self.size**c.angle_power * contrast * self.unit * (1 + c.grid_angle * grid)
        ang = np.hypot(np.hypot(ends, c.angle_scale * self.pb) / self.half, c.angle_floor)
        return offset_radius95(c.perspective_scale * self.pb, sigma), np.degrees(U.Z95 * ang)

    def module_bounds(self, c: U.ThesisConstants) -> tuple[np.ndarray, np.ndarray]:
        xy, ang = [], []
        for ev in self.ev:
            offset, sigma, angle = U.thesis_sigmas(ev, c=c)
            xy.append(U.offset_radius_95(offset, sigma))
            ang.append(math.degrees(U.Z95 * angle))
        return np.array(xy), np.array(ang)


# The width of the coverage's smoothing, for (xy, yaw). The thesis method's centre errors sit close
# to their bound (an offset of known size, `thesis_sigmas`), where a smoothing as wide as the
# pinhole's counts half of them out: on the training records of 2026-12-22 a fit at 0.08 left the
# 1920x1080 xy coverage at 99.4 % (hard count), at 0.02 at 97.9 %. Its yaw keeps 0.08: at 0.02 the
# yaw's training coverage came out at 93.7-94.5 % and its held-out at 91.6-93.8 %.
TAU = (0.08, 0.08)
THESIS_TAU = (0.02, 0.08)


def objective(model, make, lam: float, under: float, tau: tuple[float, float] = TAU):
    sets = sorted(set(model.set))

    def f(x: np.ndarray) -> float:
        xb, ab = model.bounds(make(x))
        loss = 0.0
        for s in sets:
            k = model.set == s
            for err, b, width in ((model.xy[k], xb[k], tau[0]), (model.angle[k], ab[k], tau[1])):
                b = np.maximum(b, 1e-12)
                cov = np.mean(1 / (1 + np.exp(-np.log(b / np.maximum(err, 1e-12)) / width)))
                weight = under if cov < 0.95 else 1.0
                sharp = np.median(b) / max(np.median(err), 1e-12)
                loss += weight * (cov - 0.95) ** 2 + lam * math.log(sharp) ** 2
        return float(loss)

    return f


def fit(
    model,
    base,
    names: tuple[str, ...],
    lam: float,
    under: float,
    starts: int,
    seed: int,
    tau: tuple[float, float] = TAU,
):
    def make(x: np.ndarray):
        return replace(base, **{n: float(np.exp(v)) for n, v in zip(names, x, strict=True)})

    f = objective(model, make, lam, under, tau)
    # A constant at 0 starts at 0.1: from 1e-3 the simplex's first steps (a few per cent in log space)
    # never reach a value that changes a bound, so the fit would leave it at nothing.
    x0 = np.log([getattr(base, n) if getattr(base, n) > 1e-3 else 0.1 for n in names])
    rng = np.random.default_rng(seed)
    best = None
    for k in range(starts):
        start = x0 + (rng.normal(0.0, 0.7, len(x0)) if k else 0.0)
        r = minimize(f, start, method="Nelder-Mead", options={"maxiter": 4000, "xatol": 1e-5, "fatol": 1e-10})
        r = minimize(f, r.x, method="Nelder-Mead", options={"maxiter": 4000, "xatol": 1e-5, "fatol": 1e-10})
        if best is None or r.fun < best.fun:
            best = r
    assert best is not None
    return make(best.x)


def fit_apart(model: Pinhole, c: U.PinholeConstants, name: str) -> float:
    """The widening `name` (`PINHOLE_APART`) of the yaw's or the centre's sigmas for the poses it
    applies to: the factor that puts 95 % of their errors inside their bound (the 95th percentile of
    error / bound among them, the other constants as fitted), never below 1. Fitted apart: they are
    a few per cent of a set, which the per-set objective cannot see."""
    attr, _, bound = PINHOLE_APART[name]
    k = getattr(model, attr)
    if k.sum() < 20:
        return float(getattr(c, name))
    xb, ab = model.bounds(replace(c, **{name: 1.0}))
    if bound == "xy":
        # the vision's radius scales with it; the height's lever, which it does not widen, is small
        # on these (most snap to the surface)
        return max(1.0, float(np.quantile(model.xy[k] / xb[k], 0.95)))
    return max(1.0, float(np.quantile(model.angle[k] / ab[k], 0.95)))


def report(model, c, label: str) -> None:
    xb, ab = model.bounds(c)
    for s in sorted(set(model.set)):
        k = model.set == s
        print(
            f"  {label} {s:16s} n={int(k.sum()):5d}  xy cov {100 * np.mean(model.xy[k] <= xb[k]):5.1f} % "
            f"sharp {np.median(xb[k]) / np.median(model.xy[k]):5.2f}  |  angle cov "
            f"{100 * np.mean(model.angle[k] <= ab[k]):5.1f} % "
            f"sharp {np.median(ab[k]) / np.median(model.angle[k]):5.2f}"
        )
    widened = dict.fromkeys((a, w) for a, w, _ in PINHOLE_APART.values())
    for attr, what in {**widened, ("square", "(square to grid)"): None}:  # the poses fitted apart
        k = getattr(model, attr, None)
        if k is not None and k.any():
            print(
                f"  {label} {what:16s} n={int(k.sum()):5d}  "
                f"xy cov {100 * np.mean(model.xy[k] <= xb[k]):5.1f} % "
                f"|  angle cov {100 * np.mean(model.angle[k] <= ab[k]):5.1f} % sharp "
                f"{np.median(ab[k]) / np.median(model.angle[k]):5.2f}  (every set's)"
            )


def check_copy(model, c) -> None:
    """The vectorised copy must give the module's bounds, to rounding."""
    if not model.rows:
        return
    xb, ab = model.bounds(c)
    mx, ma = model.module_bounds(c)
    worst = max(
        float(np.max(np.abs(xb - mx) / np.maximum(mx, 1e-12))),
        float(np.max(np.abs(ab - ma) / np.maximum(ma, 1e-12))),
    )
    if worst > 1e-6:
        raise SystemExit(
            f"the fit's copy of the model differs from app/pose/uncertainty.py by {worst:.2e}: update it"
        )


def write_constants(cls_name: str, values: dict[str, float]) -> None:
    """Replace `name: float = value` defaults inside dataclass `cls_name` of the module."""
    text = MODULE.read_text(encoding="utf-8")
    start = text.index(f"class {cls_name}")
    end = text.index("\n\n\n", start)
    body = text[start:end]
    for name, value in values.items():
        body, n = re.subn(rf"(\n    {name}: float = )[-0-9.e+]+", rf"\g<1>{value:.4g}", body)
        if n != 1:
            raise SystemExit(f"{cls_name}.{name} not found once in {MODULE}")
    MODULE.write_text(text[:start] + body + text[end:], encoding="utf-8")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("records", help="bench_uncertainty --records files, comma-separated")
    ap.add_argument("--lam", type=float, default=0.002, help="weight of log(sharpness)² against coverage")
    ap.add_argument(
        "--under",
        type=float,
        default=1.6,
        help="weight of a coverage below 95 %% against one above: a bound too tight misleads a robot more",
    )
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0, help="of the random starts")
    ap.add_argument("--write", action="store_true", help="write the fitted constants into the module")
    ap.add_argument(
        "--apart",
        default=",".join(PINHOLE_APART),
        help="the widenings to fit apart again (default: all); the others keep their values, which "
        "were fitted on more records of their kind than a refit may have",
    )
    ap.add_argument(
        "--grid-only",
        action="store_true",
        help="fit only the grid terms (GRID_FITTED) of --methods, every other constant as it is",
    )
    ap.add_argument(
        "--methods",
        default="pinhole,thesis",
        help="which methods' constants to fit (the thesis method's bounds move no pose of the pinhole's)",
    )
    args = ap.parse_args()
    methods = set(args.methods.split(","))
    if not methods <= {"pinhole", "thesis"}:
        raise SystemExit(f"--methods: pinhole and/or thesis, not {args.methods!r}")
    apart = [] if args.grid_only else [name for name in args.apart.split(",") if name]
    unknown = [name for name in apart if name not in PINHOLE_APART]
    if unknown:
        raise SystemExit(f"--apart: each one of {', '.join(PINHOLE_APART)}, not {', '.join(unknown)}")
    rows = usable(
        [json.loads(line) for p in args.records.split(",") for line in open(p, encoding="utf-8")]  # noqa: SIM115
    )
    pin, the = Pinhole(rows), Thesis(rows)
    check_copy(pin, U.PINHOLE)
    check_copy(the, U.THESIS)
    print(f"# {len(pin.rows)} pinhole and {len(the.rows)} thesis poses from {args.records}")
    print("current constants:")
    report(pin, U.PINHOLE, "pinhole")
    if the.rows:
        report(the, U.THESIS, "thesis ")
    print("fitted:")
    # --grid-only: the grid terms alone; else every constant, then the widenings of --apart apart
    pnames = GRID_FITTED if args.grid_only else (*PINHOLE_FITTED, *GRID_FITTED)
    tnames = GRID_FITTED if args.grid_only else (*THESIS_FITTED, *GRID_FITTED)
    values: dict[str, float] = {}
    tvalues: dict[str, float] = {}
    if "pinhole" in methods and pin.rows:
        cp = fit(pin, U.PINHOLE, pnames, args.lam, args.under, args.starts, args.seed)
        for name in apart:
            cp = replace(cp, **{name: fit_apart(pin, cp, name)})
        report(pin, cp, "pinhole")
        values = {name: getattr(cp, name) for name in (*pnames, *apart)}
        print("  PinholeConstants:", {k: round(v, 5) for k, v in values.items()})
    if "thesis" in methods and the.rows:
        ct = fit(the, U.THESIS, tnames, args.lam, args.under, args.starts, args.seed, THESIS_TAU)
        report(the, ct, "thesis ")
        tvalues = {name: getattr(ct, name) for name in tnames}
        print("  ThesisConstants:", {k: round(v, 5) for k, v in tvalues.items()})
    if args.write:
        if values:
            write_constants("PinholeConstants", values)
        if tvalues:
            write_constants("ThesisConstants", tvalues)
        print(f"written to {MODULE}")


if __name__ == "__main__":
    main()

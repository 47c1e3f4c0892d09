"""`rfid-pose calibrate`: make and check camera calibration files (SPEC §6) with a ChArUco board.

    rfid-pose calibrate board --out DIR                        printable board (SVG, PNG, board.json)
    rfid-pose calibrate intrinsics IMAGE... --board DIR/board.json --out intrinsics.json
    rfid-pose calibrate surface IMAGE --intrinsics intrinsics.json --out calibration.json
    rfid-pose calibrate fov --l-fov 16 --w-fov 12 ... --image-size 320 240 --units in --out fov.json
    rfid-pose calibrate check IMAGE --calibration calibration.json [--zone X0 Y0 X1 Y1]

The board is given either by its parameters (--squares 7x5 --square-mm 30 --marker-mm 22 [--dict …])
or by the board.json that `calibrate board` writes (--board FILE); `surface` falls back to the board
recorded in the intrinsics file. Reports go to stdout, warnings to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from pydantic import ValidationError

from app.cli import CliError

T = TypeVar("T")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}


def _squares(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected COLUMNSxROWS such as 7x5, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _board_options(p: argparse.ArgumentParser, *, defaults: bool) -> None:
    g = p.add_argument_group("board (parameters, or --board FILE from `calibrate board`)")
    g.add_argument("--board", metavar="FILE", help="board.json written by `calibrate board`")
    g.add_argument(
        "--squares",
        type=_squares,
        metavar="CxR",
        default=(7, 5) if defaults else None,
        help="squares, columns x rows" + (" (default 7x5)" if defaults else ", e.g. 7x5"),
    )
    g.add_argument(
        "--square-mm",
        type=_positive,
        metavar="MM",
        default=30.0 if defaults else None,
        help="side of a square as printed, mm" + (" (default 30)" if defaults else ""),
    )
    g.add_argument(
        "--marker-mm",
        type=_positive,
        metavar="MM",
        default=22.0 if defaults else None,
        help="side of a marker (black border included), mm" + (" (default 22)" if defaults else ""),
    )
    g.add_argument(
        "--dict",
        dest="dictionary",
        metavar="DICT",
        default=None,
        help="ArUco dictionary (default DICT_4X4_50)",
    )
    g.add_argument(
        "--legacy-pattern",
        action="store_true",
        default=None,
        help="OpenCV's pre-4.6 layout (even row counts; calib.io boards)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (__doc__ or "").split("\n\n", 1)[1]
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    p = sub.add_parser("board", help="write a printable ChArUco board: SVG and PNG at true scale, board.json")
    _board_options(p, defaults=True)
    p.add_argument("--dpi", type=_positive, default=300.0, help="PNG resolution, written into the file (300)")
    p.add_argument("--margin-mm", type=_positive, default=10.0, help="white paper around the board, mm (10)")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the files (created)")

    p = sub.add_parser("intrinsics", help="camera matrix and distortion from views of the board")
    p.add_argument(
        "images", nargs="+", metavar="IMAGE", help="images of the board (a directory: all its images)"
    )
    _board_options(p, defaults=False)
    p.add_argument(
        "--dist-model",
        choices=("5", "k1k2", "k1k2p", "rational"),
        default="5",
        help="distortion coefficients to fit: 5 = k1 k2 p1 p2 k3 (default), k1k2, k1k2p, rational (8)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="intrinsics JSON to write")

    p = sub.add_parser(
        "surface", help="the shelf's frame from one image of the board lying on it -> pinhole file"
    )
    p.add_argument("image", metavar="IMAGE")
    p.add_argument(
        "--intrinsics", required=True, metavar="FILE", help="from `calibrate intrinsics` (or a pinhole file)"
    )
    _board_options(p, defaults=False)
    p.add_argument("--units", choices=("mm", "in"), default="mm", help="units of the file written (mm)")
    p.add_argument(
        "--origin-offset",
        type=_finite,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("X", "Y"),
        help="where the board's origin corner is on the surface, in --units (0 0)",
    )
    p.add_argument(
        "--rotate",
        type=int,
        choices=(0, 90, 180, 270),
        default=0,
        help="turn the board's axes about Z by this many degrees to give the surface's (0)",
    )
    p.add_argument(
        "--board-thickness",
        type=_finite,
        default=0.0,
        metavar="T",
        help="height of the board's face above the shelf, in --units (0)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="pinhole calibration JSON to write")

    p = sub.add_parser("fov", help="the thesis' tape-measure fov file, checked as a view that can exist")
    p.add_argument(
        "--units", choices=("mm", "in"), default="mm", help="units of the lengths and the file (mm)"
    )
    p.add_argument(
        "--image-size", type=int, nargs=2, required=True, metavar=("W", "H"), help="image in pixels"
    )
    p.add_argument("--l-fov", type=float, required=True, help="view on the surface along X (image columns)")
    p.add_argument("--w-fov", type=float, required=True, help="view on the surface along Y (up the image)")
    p.add_argument("--x-fov", type=_finite, default=0.0, help="X of the view's bottom-left image corner (0)")
    p.add_argument("--y-fov", type=_finite, default=0.0, help="Y of the view's bottom-left image corner (0)")
    p.add_argument(
        "--alpha1", type=float, required=True, help="elevation of the front (image bottom) boundary, °"
    )
    p.add_argument(
        "--alpha2", type=float, required=True, help="elevation of the back (image top) boundary, °"
    )
    p.add_argument("--beta1", type=float, required=True, help="elevation of the left boundary, °")
    p.add_argument("--beta2", type=float, required=True, help="elevation of the right boundary, °")
    p.add_argument(
        "--k",
        type=_finite,
        default=0.0,
        help="thesis radial distortion, per pixel² (0); write a negative one as --k=-1e-6",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.10,
        help="largest disagreement of the camera heights from the two angle pairs (0.10)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="fov calibration JSON to write")

    p = sub.add_parser("check", help="draw the surface grid, axes and antenna zones over an image")
    p.add_argument("image", metavar="IMAGE")
    p.add_argument("--calibration", required=True, metavar="FILE", help="pinhole or fov calibration file")
    p.add_argument("--grid", type=_positive, help="grid spacing in the file's units (50 mm / 2 in)")
    p.add_argument("--axis-length", type=_positive, help="length of the drawn axes (two grid cells)")
    p.add_argument(
        "--zone",
        type=_finite,
        nargs=4,
        action="append",
        default=[],
        metavar=("X0", "Y0", "X1", "Y1"),
        help="an antenna zone on the surface, in the file's units (repeatable)",
    )
    p.add_argument("--out", metavar="PNG", help="image to write (default: IMAGE_check.png beside IMAGE)")


def run(args: argparse.Namespace) -> int:
    handler = {
        "board": _run_board,
        "intrinsics": _run_intrinsics,
        "surface": _run_surface,
        "fov": _run_fov,
        "check": _run_check,
    }[args.action]
    return handler(args)


# --- helpers --------------------------------------------------------------------------------------------


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def _write_text(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None


def _write_bytes(path: Path, data: bytes) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    # One key a line, each value compact: a camera matrix stays readable as one line. "model" first.
    items = sorted(doc.items(), key=lambda kv: kv[0] != "model")
    body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in items)
    _write_text(path, "{\n" + body + "\n}\n")


def _write_and_read_back(path: Path, doc: dict[str, Any], load: Callable[[Path], T]) -> T:
    """Write the JSON document, then load it with the loader its users will use: a file this command
    writes must load, and a one-line error says so when it does not."""
    from app.pose.calibration import CalibrationError

    _write_json(path, doc)
    try:
        return load(path)
    except CalibrationError as exc:
        raise CliError(f"the file written does not load back: {exc}") from None


def _read_image(path: Path) -> np.ndarray | str:
    """The image (BGR), or why it cannot be read."""
    import cv2

    if not path.is_file():
        return "no such file" if not path.exists() else "not a file"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return "not an image OpenCV can read"
    return img


def _board_from_args(args: argparse.Namespace, fallback: Any = None, *, defaults: bool = False) -> Any:
    """The BoardSpec from --board FILE, the parameter options, or `fallback`; CliError when none or bad.
    With `defaults` (the parameters have default values, as for `calibrate board`), --board FILE wins."""
    from app.calibrate.board import DEFAULT_DICTIONARY, BoardSpec

    params = {"squares": args.squares, "square_mm": args.square_mm, "marker_mm": args.marker_mm}
    if args.board:
        if not defaults and any(v is not None for v in params.values()):
            raise CliError(
                "give the board either as --board FILE or as --squares/--square-mm/--marker-mm, not both"
            )
        path = Path(args.board)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            return BoardSpec.model_validate(doc)
        except OSError as exc:
            raise CliError(f"cannot read board {path}: {exc.strerror or exc}") from None
        except json.JSONDecodeError as exc:
            raise CliError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
        except ValidationError as exc:
            raise CliError(f"{path}: {_validation(exc)}") from None
    missing = [f"--{k.replace('_', '-')}" for k, v in params.items() if v is None]
    if len(missing) == len(params) and fallback is not None:
        return fallback
    if missing:
        raise CliError(f"the board needs {', '.join(missing)} (or --board FILE from `calibrate board`)")
    try:
        return BoardSpec(
            squares_x=args.squares[0],
            squares_y=args.squares[1],
            square_mm=args.square_mm,
            marker_mm=args.marker_mm,
            dictionary=args.dictionary or DEFAULT_DICTIONARY,
            legacy_pattern=bool(args.legacy_pattern),
        )
    except ValidationError as exc:
        raise CliError(f"board: {_validation(exc)}") from None


def _validation(exc: ValidationError) -> str:
    return "; ".join(
        (f"{'.'.join(str(p) for p in e['loc'])}: " if e["loc"] else "")
        + str(e["msg"]).removeprefix("Value error, ")
        for e in exc.errors()
    )


# --- board ---------------------------------------------------------------------------------------------


def _run_board(args: argparse.Namespace) -> int:
    from app.calibrate.board import board_raster, board_svg
    from app.png import png_with_dpi

    spec = _board_from_args(args, defaults=True)
    out = Path(args.out)
    stem = (
        f"charuco_{spec.squares_x}x{spec.squares_y}_{spec.square_mm:g}mm_{spec.marker_mm:g}mm_"
        f"{spec.dictionary}"
    )
    svg_path, png_path, json_path = out / f"{stem}.svg", out / f"{stem}.png", out / "board.json"
    _write_text(svg_path, board_svg(spec, args.margin_mm))
    raster = board_raster(spec, args.dpi, args.margin_mm)
    _write_bytes(png_path, png_with_dpi(raster, args.dpi))
    _write_json(json_path, spec.model_dump())
    from app.calibrate.board import PrintLayout

    pw, ph = PrintLayout(spec, args.margin_mm).page_mm
    print(spec.label())
    print(f"page {pw:g} x {ph:g} mm; PNG {raster.shape[1]}x{raster.shape[0]} px at {args.dpi:g} dpi")
    print(f"wrote {svg_path}\nwrote {png_path}\nwrote {json_path}")
    print(
        "print at 100 % (no fit-to-page), glue it flat, and measure a square: "
        "use the measured size as --square-mm"
    )
    if not ((pw <= 210 and ph <= 297) or (pw <= 297 and ph <= 210)):
        _warn(f"the page ({pw:g} x {ph:g} mm) is larger than A4; print it on a larger sheet, not scaled down")
    return 0


# --- intrinsics ----------------------------------------------------------------------------------------


def _expand_images(paths: list[str]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                _warn(f"{p}: a directory with no images")
            out.extend(found)
        else:
            out.append(p)
    return out


def _run_intrinsics(args: argparse.Namespace) -> int:
    from app.calibrate.board import BoardDetection, BoardDetector
    from app.calibrate.intrinsics import IntrinsicsError, calibrate_views
    from app.calibrate.schema import intrinsics_document, load_intrinsics

    spec = _board_from_args(args)
    detector = BoardDetector(spec)
    images = _expand_images(args.images)
    if not images:
        raise CliError("no images given")
    size: tuple[int, int] | None = None
    views: list[tuple[str, BoardDetection | None, str | None]] = []
    for path in images:
        img = _read_image(path)
        if isinstance(img, str):
            views.append((str(path), None, f"cannot read: {img}"))
            continue
        this = (img.shape[1], img.shape[0])
        if size is None:
            size = this
        elif this != size:
            views.append(
                (str(path), None, f"{this[0]}x{this[1]}, not {size[0]}x{size[1]} like the first image")
            )
            continue
        views.append((str(path), detector.detect(img), None))
    if size is None:
        for name, _, why in views:
            print(f"{name}: skipped: {why}")
        raise CliError(f"none of the {len(images)} image(s) could be read")
    try:
        res = calibrate_views(detector, views, size, dist_model=args.dist_model)
    except IntrinsicsError as exc:
        for v in exc.views:
            print(f"{v.name}: skipped: {v.skipped}")
        raise CliError(str(exc)) from None
    width = max(len(v.name) for v in res.views)
    for v in res.views:
        if v.skipped is not None:
            print(f"{v.name:<{width}}  skipped: {v.skipped}")
        else:
            print(
                f"{v.name:<{width}}  {v.corners:3d}/{spec.corner_count} corners  {v.markers:3d} markers  "
                f"RMS {v.rms:.3f} px  tilt {v.tilt_deg:.0f}°"
            )
    k, d, s = res.camera_matrix, res.dist_coeffs, res.std_dev
    print(f"views used: {res.used} of {len(res.views)}; image {size[0]}x{size[1]}")
    print(f"RMS {res.rms:.3f} px")
    print(
        f"fx {k[0, 0]:.2f} ± {s['fx']:.2f}  fy {k[1, 1]:.2f} ± {s['fy']:.2f}  "
        f"cx {k[0, 2]:.2f} ± {s['cx']:.2f}  cy {k[1, 2]:.2f} ± {s['cy']:.2f}  (px, ± 1 sigma)"
    )
    print("dist " + " ".join(f"{v:.5g}" for v in d))
    doc = intrinsics_document(k, d, size, round(res.rms, 5), res.used, spec, res.std_dev_intrinsics)
    out = Path(args.out)
    _write_and_read_back(out, doc, load_intrinsics)
    print(f"wrote {out}")
    for w in res.warnings:
        _warn(w)
    return 0


# --- surface -------------------------------------------------------------------------------------------


def _run_surface(args: argparse.Namespace) -> int:
    from app.calibrate.board import BoardDetector
    from app.calibrate.schema import load_intrinsics
    from app.calibrate.surface import SurfaceError, surface_calibration, tilt_deg
    from app.pose.calibration import CalibrationError, load_calibration

    try:
        intr = load_intrinsics(args.intrinsics)
    except CalibrationError as exc:
        raise CliError(str(exc)) from None
    given = args.board or any(v is not None for v in (args.squares, args.square_mm, args.marker_mm))
    if not given and intr.board is None:
        raise CliError(
            "the board needs --board FILE or --squares/--square-mm/--marker-mm "
            "(the intrinsics file records none)"
        )
    spec = _board_from_args(args, fallback=intr.board)
    path = Path(args.image)
    img = _read_image(path)
    if isinstance(img, str):
        raise CliError(f"{path}: {img}")
    size = (img.shape[1], img.shape[0])
    if size != intr.image_size:
        raise CliError(
            f"{path} is {size[0]}x{size[1]}, the intrinsics are for "
            f"{intr.image_size[0]}x{intr.image_size[1]} images"
        )
    detector = BoardDetector(spec)
    det = detector.detect(img)
    if det.count == 0:
        raise CliError(
            f"{path}: board not found ({det.markers} markers, no corners; right board and --dict?)"
        )
    if detector.collinear(det):
        raise CliError(f"{path}: the {det.count} corners found lie on one line; show more of the board")
    try:
        res = surface_calibration(
            det,
            spec,
            intr.camera_matrix,
            intr.dist_coeffs,
            size,
            units=args.units,
            origin=tuple(args.origin_offset),
            rotate_deg=args.rotate,
            thickness=args.board_thickness,
            intrinsics_rms=intr.rms,
            std_dev_intrinsics=intr.std_dev_intrinsics,
        )
    except (SurfaceError, CalibrationError) as exc:
        raise CliError(f"{path}: {exc}") from None
    out = Path(args.out)
    back = _write_and_read_back(out, res.calibration.to_file(), load_calibration)
    centre = getattr(back, "camera_centre", np.zeros(3))
    print(f"{path}: {res.corners}/{spec.corner_count} corners, {det.markers} markers, RMS {res.rms:.3f} px")
    print(
        f"camera at X {centre[0]:.1f} Y {centre[1]:.1f} Z {centre[2]:.1f} {args.units}, "
        f"tilted {tilt_deg(res.calibration):.1f}° from straight down"
    )
    print(f"wrote {out}")
    for w in res.warnings(spec.corner_count):
        _warn(w)
    print(f"check it: rfid-pose calibrate check {path} --calibration {out}")
    return 0


# --- fov -----------------------------------------------------------------------------------------------


def _run_fov(args: argparse.Namespace) -> int:
    from app.calibrate.fov import build_fov
    from app.pose.calibration import CalibrationError, load_calibration

    try:
        check = build_fov(
            units=args.units,
            image_size=tuple(args.image_size),
            l_fov=args.l_fov,
            w_fov=args.w_fov,
            x_fov=args.x_fov,
            y_fov=args.y_fov,
            alpha1_deg=args.alpha1,
            alpha2_deg=args.alpha2,
            beta1_deg=args.beta1,
            beta2_deg=args.beta2,
            k=args.k,
            tolerance=args.tolerance,
        )
    except CalibrationError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    _write_and_read_back(out, check.calibration.to_file(), load_calibration)
    print(
        f"camera height from alpha1/alpha2 {check.height_front_back:.4g} {args.units}, "
        f"from beta1/beta2 {check.height_left_right:.4g} {args.units}"
    )
    print(f"wrote {out}")
    for w in check.warnings:
        _warn(w)
    return 0


# --- check ---------------------------------------------------------------------------------------------


def _run_check(args: argparse.Namespace) -> int:
    import cv2

    from app.calibrate.overlay import draw_check
    from app.pose.calibration import CalibrationError, load_calibration

    try:
        calib = load_calibration(args.calibration)
    except CalibrationError as exc:
        raise CliError(str(exc)) from None
    path = Path(args.image)
    img = _read_image(path)
    if isinstance(img, str):
        raise CliError(f"{path}: {img}")
    grid = args.grid if args.grid is not None else (50.0 if calib.units == "mm" else 2.0)
    rms = getattr(calib, "rms", None)
    legend = f"{Path(args.calibration).name}: {calib.model}, {calib.units}" + (
        f", rms {rms:.2f} px" if rms is not None else ""
    )
    try:
        rep = draw_check(
            img,
            calib,
            grid=grid,
            zones=[tuple(z) for z in args.zone],
            axis_length=args.axis_length,
            legend=legend,
        )
    except CalibrationError as exc:
        raise CliError(f"{path}: {exc}") from None
    out = Path(args.out) if args.out else path.with_name(f"{path.stem}_check.png")
    ok, buf = cv2.imencode(".png", rep.image)
    if not ok:
        raise CliError("PNG encoding failed")
    _write_bytes(out, buf.tobytes())
    x0, y0, x1, y1 = rep.visible_bounds
    print(
        f"surface seen: X {x0:.1f} .. {x1:.1f}, Y {y0:.1f} .. {y1:.1f} {calib.units}; "
        f"grid {rep.grid:g} {calib.units}"
        + ("" if rep.origin_visible else "; the origin is outside the image")
    )
    print(f"wrote {out}")
    return 0

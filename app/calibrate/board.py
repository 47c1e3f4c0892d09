"""The ChArUco board: its definition, its detection in an image, and its print at true scale.

Board frame (OpenCV's, since 4.6): origin at the top-left corner of the printed board (the outer edge
of the top-left square, as the print is read), X to the right along the rows of squares, Y *down* the
print, so Z = X × Y points *into* the board, away from a viewer looking at the print. The environment
frame of a board lying on the shelf turns this over (`app.calibrate.surface`).

The print is drawn from the board's own geometry (squares and marker modules as axis-aligned
rectangles), the same primitives for the SVG and the PNG, so the two can only differ by rasterisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Annotated

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

DEFAULT_DICTIONARY = "DICT_4X4_50"
REFINE_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
MM_PER_INCH = 25.4
ORIGIN_NOTE = "Surface origin: bottom-left corner of the squares, X along the rows, Y up."


def dictionary_names() -> list[str]:
    """The predefined ArUco dictionaries this OpenCV build knows (upper-case spellings only)."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n == n.upper())


class BoardSpec(BaseModel):
    """A ChArUco board: `squares_x` × `squares_y` squares of `square_mm`, markers of `marker_mm` in the
    white squares, from `dictionary`. `legacy_pattern` selects OpenCV's pre-4.6 layout for boards with
    an even number of rows (calib.io and old OpenCV prints); a mismatch finds markers but no corners."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    squares_x: Annotated[int, Field(ge=3, le=100)]
    squares_y: Annotated[int, Field(ge=3, le=100)]
    square_mm: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    marker_mm: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    dictionary: str = DEFAULT_DICTIONARY
    legacy_pattern: bool = False

    @model_validator(mode="after")
    def _check(self) -> BoardSpec:
        if self.marker_mm >= self.square_mm:
            raise ValueError(
                f"marker_mm ({self.marker_mm:g}) must be smaller than square_mm ({self.square_mm:g})"
            )
        if self.dictionary not in dictionary_names():
            raise ValueError(
                f"dictionary: unknown ArUco dictionary {self.dictionary!r} (e.g. {DEFAULT_DICTIONARY})"
            )
        size = _dictionary(self.dictionary).bytesList.shape[0]
        needed = (self.squares_x * self.squares_y) // 2
        if needed > size:
            raise ValueError(
                f"a {self.squares_x}x{self.squares_y} board needs {needed} markers, "
                f"{self.dictionary} has {size}"
            )
        return self

    @property
    def size_mm(self) -> tuple[float, float]:
        """Width and height of the board itself (the squares), without the paper margin."""
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    @property
    def corner_count(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def label(self) -> str:
        w, h = self.size_mm
        legacy = ", legacy layout" if self.legacy_pattern else ""
        return (
            f"ChArUco {self.squares_x}x{self.squares_y} squares of {self.square_mm:g} mm, "
            f"markers {self.marker_mm:g} mm, "
            f"{self.dictionary}{legacy}; board {w:g} x {h:g} mm"
        )

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """OpenCV's board, in millimetres (so object points, and a surface tvec, come out in mm)."""
        return _cv_board(self)

    def squares(self) -> list[tuple[int, int, bool]]:
        """(column, row, has_marker) of every square; squares without a marker are the black ones."""
        board = self.cv_board()
        with_marker = set()
        for pts in board.getObjPoints():
            x0, y0 = np.min(np.asarray(pts).reshape(-1, 3)[:, :2], axis=0)
            with_marker.add((int(x0 // self.square_mm), int(y0 // self.square_mm)))
        return [(c, r, (c, r) in with_marker) for r in range(self.squares_y) for c in range(self.squares_x)]


def _dictionary(name: str) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


_BOARDS: dict[BoardSpec, cv2.aruco.CharucoBoard] = {}


def _cv_board(spec: BoardSpec) -> cv2.aruco.CharucoBoard:
    board = _BOARDS.get(spec)
    if board is None:
        board = cv2.aruco.CharucoBoard(
            (spec.squares_x, spec.squares_y), spec.square_mm, spec.marker_mm, _dictionary(spec.dictionary)
        )
        board.setLegacyPattern(spec.legacy_pattern)
        _BOARDS[spec] = board
    return board


# --- detection ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoardDetection:
    """The ChArUco corners found in one image: pixels (N x 2), ids (N), board points in mm (N x 3)."""

    image_points: np.ndarray
    ids: np.ndarray
    object_points: np.ndarray
    markers: int  # ArUco markers found (corners are interpolated from them)

    @property
    def count(self) -> int:
        return len(self.ids)


class BoardDetector:
    """`cv2.aruco.CharucoDetector` for one board, reused across images (it is not cheap to build)."""

    def __init__(self, spec: BoardSpec, *, refine: bool = True) -> None:
        self.spec = spec
        self.refine = refine
        self.board = spec.cv_board()
        params = cv2.aruco.CharucoParameters()
        # Markers missed by the first pass are searched for again where the board says they must be.
        params.tryRefineMarkers = True
        self._detector = cv2.aruco.CharucoDetector(self.board, params)
        self._corners = np.asarray(self.board.getChessboardCorners(), np.float64).reshape(-1, 3)

    def detect(self, image: np.ndarray) -> BoardDetection:
        """Every ChArUco corner visible in `image` (BGR or grey); none found is an empty detection."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        ch_corners, ch_ids, _marker_corners, marker_ids = self._detector.detectBoard(grey)
        markers = 0 if marker_ids is None else len(marker_ids)
        if ch_ids is None or len(ch_ids) == 0:
            return BoardDetection(np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 3)), markers)
        ids = np.asarray(ch_ids, int).ravel()
        pts = np.asarray(ch_corners, np.float64).reshape(-1, 2)
        if self.refine and len(pts) >= 2:
            pts = self._refine(grey, pts)
        return BoardDetection(pts, ids, self._corners[ids], markers)

    def _refine(self, grey: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """cornerSubPix again, to convergence, in a window that stays inside each corner's four squares.

        The detector stops refining at 0.1 px (its default accuracy) and sizes its window without regard
        to the markers' edges nearby; on synthetic views this pass takes the corner error from 0.078 px
        RMS (0.43 max) to 0.061 (0.22 max). The window's half-size is half the diagonal gap between the
        corner and the nearest marker corner, from the local square size (distance to the nearest corner).
        """
        dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
        np.fill_diagonal(dist, np.inf)
        square_px = dist.min(axis=1)
        gap_fraction = (self.spec.square_mm - self.spec.marker_mm) / 2 / self.spec.square_mm
        gap_px = gap_fraction * square_px * math.sqrt(2)
        win = np.clip(np.floor(0.5 * gap_px), 2, 8).astype(int)
        out = pts.copy()
        for w in np.unique(win):
            sel = win == w
            start = pts[sel].reshape(-1, 1, 2).astype(np.float32)
            moved = cv2.cornerSubPix(grey, start.copy(), (int(w), int(w)), (-1, -1), REFINE_CRITERIA)
            moved = moved.reshape(-1, 2).astype(np.float64)
            # A corner that wanders off by more than half its window has locked onto something else.
            ok = np.linalg.norm(moved - pts[sel], axis=1) <= 0.5 * w
            out[np.flatnonzero(sel)[ok]] = moved[ok]
        return out

    def collinear(self, det: BoardDetection) -> bool:
        """True when the corners lie on one row or column of the board: no pose or calibration from them."""
        if det.count < 3:
            return True
        return bool(self.board.checkCharucoCornersCollinear(det.ids.reshape(-1, 1).astype(np.int32)))


# --- printing -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PrintLayout:
    """Where things go on the printed page, in mm from its top-left corner."""

    spec: BoardSpec
    margin_mm: float = 10.0

    @property
    def label_mm(self) -> float:
        return 18.0  # strip under the board: two label lines and a 100 mm ruler

    @property
    def page_mm(self) -> tuple[float, float]:
        w, h = self.spec.size_mm
        return w + 2 * self.margin_mm, h + 2 * self.margin_mm + self.label_mm

    @cached_property
    def rects(self) -> list[tuple[float, float, float, float]]:
        """Black rectangles (x0, y0, x1, y1), disjoint: the black squares and the markers' black modules."""
        spec, m = self.spec, self.margin_mm
        s = spec.square_mm
        out: list[tuple[float, float, float, float]] = []
        for c, r, has_marker in spec.squares():
            if not has_marker:
                out.append((m + c * s, m + r * s, m + (c + 1) * s, m + (r + 1) * s))
        board = spec.cv_board()
        dictionary = board.getDictionary()
        bits = dictionary.markerSize + 2  # one module of black border each side
        module = spec.marker_mm / bits
        for marker_id, pts in zip(np.asarray(board.getIds()).ravel(), board.getObjPoints(), strict=True):
            x0, y0 = np.min(np.asarray(pts).reshape(-1, 3)[:, :2], axis=0)
            cells = cv2.aruco.generateImageMarker(dictionary, int(marker_id), bits, borderBits=1)
            for row in range(bits):
                col = 0
                while col < bits:
                    if cells[row, col] == 0:
                        start = col
                        while col < bits and cells[row, col] == 0:
                            col += 1
                        out.append(
                            (
                                m + x0 + start * module,
                                m + y0 + row * module,
                                m + x0 + col * module,
                                m + y0 + (row + 1) * module,
                            )
                        )
                    else:
                        col += 1
        return out

    def ruler(self) -> tuple[float, float, float]:
        """(x0, x1, y) of the scale bar: 100 mm, or the board width if the board is narrower."""
        length = min(100.0, self.spec.size_mm[0])
        y = self.margin_mm + self.spec.size_mm[1] + 15.0
        return self.margin_mm, self.margin_mm + length, y

    def text_lines(self) -> list[tuple[str, float]]:
        """(text, baseline y) of the label lines under the board."""
        y = self.margin_mm + self.spec.size_mm[1]
        return [(f"{self.spec.label()}; print at 100 %, check with a ruler", y + 5.0), (ORIGIN_NOTE, y + 9.5)]


def board_svg(spec: BoardSpec, margin_mm: float = 10.0) -> str:
    """The board as SVG: width / height in mm and a viewBox in mm, so it prints at true scale."""
    lay = PrintLayout(spec, margin_mm)
    pw, ph = lay.page_mm
    parts = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{pw:g}mm" height="{ph:g}mm" '
        f'viewBox="0 0 {pw:g} {ph:g}">',
        f"<title>{_xml(spec.label())}</title>",
        f'<rect x="0" y="0" width="{pw:g}" height="{ph:g}" fill="#fff"/>',
        '<g fill="#000" shape-rendering="crispEdges">',
    ]
    parts += [
        f'<rect x="{x0:.4f}" y="{y0:.4f}" width="{x1 - x0:.4f}" height="{y1 - y0:.4f}"/>'
        for x0, y0, x1, y1 in lay.rects
    ]
    parts.append("</g>")
    rx0, rx1, ry = lay.ruler()
    lines = lay.text_lines()
    # Sans-serif glyphs average about 0.55 em: keep the longest line within the board's width.
    font = min(3.0, spec.size_mm[0] / (0.55 * max(len(t) for t, _ in lines)))
    ticks = "".join(
        f'<line x1="{rx0 + t:g}" y1="{ry}" x2="{rx0 + t:g}" y2="{ry - (2.0 if t % 50 == 0 else 1.0)}"/>'
        for t in range(0, int(rx1 - rx0) + 1, 10)
    )
    parts += [
        f'<g stroke="#000" stroke-width="0.3">'
        f'<line x1="{rx0:g}" y1="{ry}" x2="{rx1:g}" y2="{ry}"/>{ticks}</g>',
        f'<text x="{rx1 + 2:g}" y="{ry}" font-family="sans-serif" font-size="3">{rx1 - rx0:g} mm</text>',
    ]
    parts += [
        f'<text x="{lay.margin_mm:g}" y="{y:g}" font-family="sans-serif" '
        f'font-size="{font:.3g}">{_xml(text)}</text>'
        for text, y in lines
    ]
    parts += [
        "</svg>",
    ]
    return "\n".join(parts) + "\n"


def _xml(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _coverage(lo: float, hi: float, n: int) -> tuple[int, np.ndarray]:
    """(first pixel, fractions) of the pixels [i, i+1) covered by the interval [lo, hi) (pixel units)."""
    i0 = max(math.floor(lo), 0)
    i1 = min(math.ceil(hi), n)
    idx = np.arange(i0, i1, dtype=np.float64)
    return i0, np.clip(np.minimum(idx + 1, hi) - np.maximum(idx, lo), 0.0, 1.0)


def board_raster(spec: BoardSpec, dpi: float = 300.0, margin_mm: float = 10.0) -> np.ndarray:
    """The page as a grey uint8 image at `dpi`, anti-aliased by exact area coverage (the rectangles are
    disjoint and axis-aligned, so a pixel's ink is the sum of separable overlaps)."""
    lay = PrintLayout(spec, margin_mm)
    px = dpi / MM_PER_INCH
    pw, ph = lay.page_mm
    width, height = round(pw * px), round(ph * px)
    ink = np.zeros((height, width), np.float64)
    for x0, y0, x1, y1 in lay.rects:
        cx, fx = _coverage(x0 * px, x1 * px, width)
        cy, fy = _coverage(y0 * px, y1 * px, height)
        ink[cy : cy + len(fy), cx : cx + len(fx)] += np.outer(fy, fx)
    img = np.clip(255.0 * (1.0 - ink) + 0.5, 0, 255).astype(np.uint8)
    # The label and ruler are for people: plain Hershey text is enough.
    rx0, rx1, ry = lay.ruler()
    thick = max(1, round(0.3 * px))
    cv2.line(img, (int(rx0 * px), int(ry * px)), (int(rx1 * px), int(ry * px)), 0, thick)
    for t in range(0, int(rx1 - rx0) + 1, 10):
        tick = 2.0 if t % 50 == 0 else 1.0
        x = round((rx0 + t) * px)
        cv2.line(img, (x, int(ry * px)), (x, int((ry - tick) * px)), 0, thick)
    scale = 3.0 * px / 22.0  # Hershey simplex capitals are about 22 units tall at scale 1
    cv2.putText(
        img,
        f"{rx1 - rx0:g} mm",
        (int((rx1 + 2) * px), int(ry * px)),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        0,
        thick,
        cv2.LINE_AA,
    )
    lines = lay.text_lines()
    # One size for all lines, shrunk so that the longest does not run past the board's width.
    widest = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] for t, _ in lines)
    fit = min(scale, scale * spec.size_mm[0] * px / max(widest, 1))
    for text, y in lines:
        cv2.putText(
            img,
            text,
            (int(margin_mm * px), int(y * px)),
            cv2.FONT_HERSHEY_SIMPLEX,
            fit,
            0,
            thick,
            cv2.LINE_AA,
        )
    return img


def board_texture(spec: BoardSpec, texels_per_square: int = 96, margin_squares: float = 0.5) -> np.ndarray:
    """The board as a float32 texture (0 black .. 1 white) with a white paper margin of `margin_squares`
    squares on each side, for the synthetic renderer. OpenCV draws it, so it is the board it detects."""
    board = spec.cv_board()
    w = spec.squares_x * texels_per_square
    h = spec.squares_y * texels_per_square
    img = board.generateImage((w, h), marginSize=0, borderBits=1)
    pad = round(margin_squares * texels_per_square)
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return img.astype(np.float32) / 255.0

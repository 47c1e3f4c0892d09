"""A synthetic camera: boxes carrying the pattern standard on a black shelf, through a pinhole camera
with OpenCV lens distortion, and the ground truth of every box.

Rendering is exact for the model it draws: each planar face is warped into a supersampled, distortion-
free image by its true homography (a plane maps to the image by a homography), box-filtered down to the
output resolution (anti-aliasing), then pushed through the lens distortion by a remap with the inverse
map computed once per camera, then blurred, tinted, gain-shifted and given sensor noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from app.pose.calibration import PinholeCalibration
from app.pose.dims import Dims
from app.pose.distortion import opencv_undistort
from app.pose.pattern import SIDES, cell_size, face_size, half_extents, pattern_cells_mask, up_height
from app.pose.rotation import rotation_for

SURFACE_MM = (406.0, 305.0)  # the thesis bench: about 16 x 12 inches


@dataclass(frozen=True)
class CameraModel:
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    image_size: tuple[int, int]  # (width, height)

    @classmethod
    def looking_at(
        cls,
        target: tuple[float, float],
        height: float,
        image_size: tuple[int, int],
        *,
        view_width: float,
        tilt_deg: float = 0.0,
        tilt_dir_deg: float = 0.0,
        roll_deg: float = 0.0,
        dist_coeffs: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0),
        principal_offset: tuple[float, float] = (0.0, 0.0),
    ) -> CameraModel:
        """A camera `height` above the surface whose optical axis meets it at `target`, tilted from
        straight down by `tilt_deg` towards the direction `tilt_dir_deg` (about Z, from +X), its
        image columns running along +X and rows along -Y before the roll. `view_width` is the width of
        the surface seen across the image at `target` when the camera looks straight down."""
        w, h = image_size
        f = w * height / view_width
        k = np.array(
            [[f, 0, (w - 1) / 2 + principal_offset[0]], [0, f, (h - 1) / 2 + principal_offset[1]], [0, 0, 1]]
        )
        # Camera axes (columns) in the environment when looking straight down: x -> +X, y -> -Y, z -> -Z.
        axes = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T
        roll = _rot_axis(np.array([0, 0, 1.0]), math.radians(roll_deg))
        d = math.radians(tilt_dir_deg)
        tilt_axis = np.array([-math.sin(d), math.cos(d), 0.0])  # tilting about it moves the view toward d
        tilt = _rot_axis(tilt_axis, -math.radians(tilt_deg))
        axes = tilt @ roll @ axes
        optical = axes[:, 2]
        dist_along = height / -optical[2]
        centre = np.array([target[0], target[1], 0.0]) - dist_along * optical
        r_wc = axes.T  # environment -> camera
        rvec = cv2.Rodrigues(r_wc)[0].ravel()
        tvec = -r_wc @ centre
        return cls(k, np.asarray(dist_coeffs, float), rvec, tvec, (w, h))

    @classmethod
    def thesis_bench(
        cls,
        width: int = 320,
        height: int = 240,
        *,
        tilt_deg: float = 0.0,
        tilt_dir_deg: float = 0.0,
        dist_coeffs: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0),
        camera_height: float = 600.0,
    ) -> CameraModel:
        """The thesis bench: about 406 x 305 mm of shelf under a camera about 600 mm up, the whole shelf in
        view whatever the image's aspect (a 16:9 sensor sees more than the shelf's width)."""
        return cls.looking_at(
            (SURFACE_MM[0] / 2, SURFACE_MM[1] / 2),
            camera_height,
            (width, height),
            view_width=max(SURFACE_MM[0], SURFACE_MM[1] * width / height) * 1.02,
            tilt_deg=tilt_deg,
            tilt_dir_deg=tilt_dir_deg,
            dist_coeffs=dist_coeffs,
        )

    def to_calibration(self, units: str = "mm") -> PinholeCalibration:
        return PinholeCalibration(
            self.camera_matrix, self.dist_coeffs, self.rvec, self.tvec, self.image_size, units
        )

    @property
    def rotation(self) -> np.ndarray:
        return cv2.Rodrigues(np.asarray(self.rvec, float))[0]

    @property
    def centre(self) -> np.ndarray:
        return -self.rotation.T @ np.asarray(self.tvec, float)


def _rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)[0]


@dataclass(frozen=True)
class BoxPlacement:
    """A box resting on the shelf with `side_up` facing the camera, reading toward φ, centred at (x, y)."""

    dims: Dims
    side_up: int
    phi_deg: float
    x: float
    y: float
    epc: str | None = None
    marker_id: int | None = None  # draw this ArUco DICT_4X4_50 marker on the up face instead of the pattern
    support: float = 0.0  # Z of the face it rests on: 0 on the shelf, the top of the box below in a stack
    cardboard: float | None = None  # kraft faces of this grey (0..1 of black..white) with tape and a label


@dataclass(frozen=True)
class BoxTruth:
    epc: str | None
    dims: Dims
    side: int
    phi_deg: float
    P: np.ndarray
    R: np.ndarray
    image_px: np.ndarray  # where the up pattern's centre is imaged (raw pixels)
    cell_px: float  # the up pattern's cell size in pixels near its centre
    marker_side: float | None = None  # side of the ArUco marker (black border included), when drawn
    marker_R: np.ndarray | None = None  # marker frame in the environment: x right, y up, z out of the face
    marker_t: np.ndarray | None = None  # marker centre in the environment


@dataclass(frozen=True)
class Photometry:
    black: float = 18.0  # grey level of the shelf and the boxes
    white: float = 225.0  # grey level of the pattern's white
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # B, G, R gains (white balance)
    blur_sigma: float = 0.6  # optical blur, output pixels
    noise_sigma: float = 2.0  # sensor noise, grey levels


@dataclass
class RenderResult:
    image: np.ndarray
    truths: list[BoxTruth] = field(default_factory=list)


@dataclass(frozen=True)
class TexturedQuad:
    """A planar rectangle in the environment with a texture (float, 0..1) mapped onto it.

    `corners` are the environment points of the texture's top-left, top-right, bottom-right and bottom-
    left texel *edges*; the texture is drawn by its true homography. Calibration boards use this too.
    """

    corners: np.ndarray  # 4 x 3
    texture: np.ndarray  # H x W float32 in [0, 1]
    normal: np.ndarray | None = None  # outward normal; when given, the quad is not drawn seen from behind


def box_pose(box: BoxPlacement) -> tuple[np.ndarray, np.ndarray]:
    """P and R of a resting box: P = (x, y, support + h/2), R from SPEC §5."""
    r = rotation_for(box.side_up, math.radians(box.phi_deg))
    p = np.array([box.x, box.y, box.support + up_height(box.dims, box.side_up) / 2.0])
    return p, r


@lru_cache(maxsize=256)
def _face_texture(dims: Dims, side: int, texels_per_cell: int) -> np.ndarray:
    """The whole face (black) with its pattern centred, long axis along columns, bit 0 at the left."""
    c = cell_size(dims, side)
    long, short = face_size(dims, side)
    texel = c / texels_per_cell
    pat = pattern_cells_mask(side, texels_per_cell)
    # The face texture is an odd/even number of texels so that the pattern is exactly centred.
    pad_x = round((long / texel - pat.shape[1]) / 2)
    pad_y = round((short / texel - pat.shape[0]) / 2)
    pad_x, pad_y = max(pad_x, 1), max(pad_y, 1)
    tex = np.zeros((pat.shape[0] + 2 * pad_y, pat.shape[1] + 2 * pad_x), np.float32)
    tex[pad_y : pad_y + pat.shape[0], pad_x : pad_x + pat.shape[1]] = pat
    return tex


def _seed_of(epc: str | None) -> int:
    return int(epc[-6:], 16) if epc and len(epc) >= 6 else 0


@lru_cache(maxsize=256)
def _cardboard_face_texture(
    dims: Dims, side: int, texels_per_cell: int, level: float, seed: int
) -> np.ndarray:
    """The face in kraft cardboard: `level` grey with fibres, a strip of lighter tape along the long
    axis on the large faces (the flaps' seam), a shipping label with a barcode and text lines in one
    corner (the pattern covers at most the middle half of the face, the corners are free), and the
    pattern printed on white paper in the centre."""
    tex = _face_texture(dims, side, texels_per_cell).copy()
    h, w = tex.shape
    rng = np.random.default_rng(seed * 8 + side)
    paper = tex > 0.5
    card = np.full((h, w), level, np.float32)
    card += rng.normal(0.0, 0.02, (h, w)).astype(np.float32)  # fibres
    if side in (1, 2):
        half = max(1, round(h * 0.14))
        card[h // 2 - half : h // 2 + half, :] = min(level + 0.1, 0.85)  # tape, still darker than paper
    # The label: white, with a margin around a barcode (black bars, so white gaps read as holes) and text.
    lw, lh = max(8, round(w * 0.2)), max(6, round(h * 0.22))
    corner = int(rng.integers(0, 4))
    x0 = round(w * 0.03) if corner % 2 == 0 else w - lw - round(w * 0.03)
    y0 = round(h * 0.03) if corner < 2 else h - lh - round(h * 0.03)
    label = np.ones((lh, lw), np.float32)
    m = max(1, lw // 10)
    bar_top, bar_bottom = m, max(m + 2, lh // 2)
    x = m
    while x < lw - m:
        bw = int(rng.integers(1, 3))
        label[bar_top:bar_bottom, x : min(x + bw, lw - m)] = 0.05
        x += bw + int(rng.integers(1, 3))
    for row in range(bar_bottom + 2, lh - m, 3):  # text lines
        label[row, m : m + int(rng.integers(lw // 3, lw - 2 * m + 1))] = 0.15
    card[y0 : y0 + lh, x0 : x0 + lw] = label
    out: np.ndarray = np.where(paper, tex, np.where(tex < 0.5, card, tex)).astype(np.float32)
    # The pattern's black cells stay black ink on its paper: only the face around the paper changes.
    inside = _pattern_box(tex)
    out[inside] = tex[inside]
    return np.clip(out, 0.0, 1.0)


def _pattern_box(tex: np.ndarray) -> tuple[slice, slice]:
    """Rows and columns of the pattern's paper in a face texture (the bounding box of its white)."""
    rows = np.flatnonzero(tex.max(axis=1) > 0.5)
    cols = np.flatnonzero(tex.max(axis=0) > 0.5)
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def marker_side(dims: Dims, side: int) -> float:
    """ArUco marker side (black border included) when a marker replaces the pattern: inside a white
    square of half the face's short side, with one module of white quiet zone (6 + 2 modules)."""
    return 0.5 * face_size(dims, side)[1] * 6.0 / 8.0


@lru_cache(maxsize=64)
def _marker_face_texture(dims: Dims, side: int, marker_id: int, texels_per_module: int = 12) -> np.ndarray:
    long, short = face_size(dims, side)
    module = marker_side(dims, side) / 6.0
    texel = module / texels_per_module
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    marker = (
        cv2.aruco.generateImageMarker(dictionary, marker_id, 6 * texels_per_module).astype(np.float32) / 255
    )
    white = np.ones((8 * texels_per_module, 8 * texels_per_module), np.float32)
    white[texels_per_module:-texels_per_module, texels_per_module:-texels_per_module] = marker
    pad_x = max(round((long / texel - white.shape[1]) / 2), 1)
    pad_y = max(round((short / texel - white.shape[0]) / 2), 1)
    tex = np.zeros((white.shape[0] + 2 * pad_y, white.shape[1] + 2 * pad_x), np.float32)
    tex[pad_y : pad_y + white.shape[0], pad_x : pad_x + white.shape[1]] = white
    return tex


def face_quads(box: BoxPlacement, texels_per_cell: int = 16) -> list[tuple[int, TexturedQuad]]:
    """Every face of the box as a textured quad, in environment coordinates."""
    p, r = box_pose(box)
    half = half_extents(box.dims)
    out = []
    for side, g in SIDES.items():
        if box.marker_id is not None and side == box.side_up:
            tex = _marker_face_texture(box.dims, side, box.marker_id)
            texel = marker_side(box.dims, side) / 6.0 / 12
        else:
            if box.cardboard is None:
                tex = _face_texture(box.dims, side, texels_per_cell)
            else:
                seed = _seed_of(box.epc)
                tex = _cardboard_face_texture(box.dims, side, texels_per_cell, box.cardboard, seed)
            texel = cell_size(box.dims, side) / texels_per_cell
        half_long = tex.shape[1] * texel / 2
        half_short = tex.shape[0] * texel / 2
        u, v = face_axes(side)
        n = np.zeros(3)
        n[g.normal_axis] = g.normal_sign * half[g.normal_axis]
        corners_obj = [
            n - half_long * u - half_short * v,
            n + half_long * u - half_short * v,
            n + half_long * u + half_short * v,
            n - half_long * u + half_short * v,
        ]
        corners = np.array([p + r @ q for q in corners_obj])
        out.append((side, TexturedQuad(corners, tex, r @ (n / np.linalg.norm(n)))))
    return out


def face_axes(side: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v): the texture's column and row directions on a face, in object coordinates. u is the read
    direction; v is chosen so that u x v points into the box, so that a texture seen from outside is
    not mirrored (it matters for ArUco markers and printed labels, not for the symmetric pattern)."""
    g = SIDES[side]
    u = np.zeros(3)
    u[g.long_axis] = 1.0
    v = np.zeros(3)
    v[g.short_axis] = 1.0
    n = np.zeros(3)
    n[g.normal_axis] = g.normal_sign
    if np.dot(np.cross(u, v), n) > 0:
        v = -v
    return u, v


@lru_cache(maxsize=8)
def _distortion_maps(camera_key: tuple) -> tuple[np.ndarray, np.ndarray]:
    k = np.array(camera_key[0]).reshape(3, 3)
    dist = np.array(camera_key[1])
    w, h = camera_key[2]
    ys, xs = np.mgrid[0:h, 0:w]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    ideal = opencv_undistort(grid, k, dist).astype(np.float32)
    return ideal[:, 0].reshape(h, w), ideal[:, 1].reshape(h, w)


def _camera_key(cam: CameraModel) -> tuple:
    return (tuple(np.ravel(cam.camera_matrix)), tuple(np.ravel(cam.dist_coeffs)), tuple(cam.image_size))


def render_quads(
    quads: Sequence[TexturedQuad],
    camera: CameraModel,
    *,
    photometry: Photometry = Photometry(),
    supersample: int = 4,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Draw textured quads, far to near, over a black shelf; returns a BGR uint8 image."""
    w, h = camera.image_size
    s = supersample
    k_ss = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]]) @ camera.camera_matrix
    r = camera.rotation
    t = np.asarray(camera.tvec, float)
    centre = camera.centre
    canvas: np.ndarray = np.zeros((h, w), np.float32)
    order = sorted(quads, key=lambda q: -float(np.linalg.norm(q.corners.mean(axis=0) - centre)))
    margin = 8  # output pixels: room for the lens distortion to move content in from outside the frame
    for quad in order:
        cam_pts = (r @ quad.corners.T).T + t
        if np.any(cam_pts[:, 2] <= 1e-6):
            continue
        if quad.normal is not None and np.dot(quad.normal, centre - quad.corners.mean(axis=0)) <= 0:
            continue  # seen from behind
        img_ss = (k_ss @ cam_pts.T).T
        img_ss = img_ss[:, :2] / img_ss[:, 2:3]
        x0 = math.floor(img_ss[:, 0].min() / s) - 1
        y0 = math.floor(img_ss[:, 1].min() / s) - 1
        x1 = math.ceil(img_ss[:, 0].max() / s) + 2
        y1 = math.ceil(img_ss[:, 1].max() / s) + 2
        x0, y0 = max(x0, -margin), max(y0, -margin)
        x1, y1 = min(x1, w + margin), min(y1, h + margin)
        if x1 <= x0 or y1 <= y0:
            continue
        th, tw = quad.texture.shape
        # Texel edge corners (-0.5 .. W-0.5) in OpenCV's pixel-centre convention.
        src = np.array([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]], np.float64)
        hom = cv2.getPerspectiveTransform(src.astype(np.float32), img_ss.astype(np.float32))
        shift = np.array([[1, 0, -x0 * s], [0, 1, -y0 * s], [0, 0, 1]], float)
        hom = shift @ hom
        size = ((x1 - x0) * s, (y1 - y0) * s)
        col = cv2.warpPerspective(
            quad.texture, hom, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        ones = np.ones_like(quad.texture)
        alpha = cv2.warpPerspective(ones, hom, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        col = cv2.resize(col, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        alpha = cv2.resize(alpha, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        # Clip the ROI to the canvas (content outside is only needed for the distortion border).
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if cx1 <= cx0 or cy1 <= cy0:
            continue
        sub = (slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0))
        region = canvas[cy0:cy1, cx0:cx1]
        canvas[cy0:cy1, cx0:cx1] = region * (1.0 - alpha[sub]) + col[sub]
    if np.any(camera.dist_coeffs):
        map_x, map_y = _distortion_maps(_camera_key(camera))
        canvas = cv2.remap(canvas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return _photometry(canvas, photometry, rng or np.random.default_rng())


def _photometry(canvas: np.ndarray, ph: Photometry, rng: np.random.Generator) -> np.ndarray:
    grey: np.ndarray = ph.black + canvas * (ph.white - ph.black)
    if ph.blur_sigma > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), ph.blur_sigma)
    bgr = np.stack([grey * ph.tint[0], grey * ph.tint[1], grey * ph.tint[2]], axis=2)
    if ph.noise_sigma > 0:
        bgr = bgr + rng.normal(0.0, ph.noise_sigma, bgr.shape).astype(np.float32)
    return np.clip(bgr + 0.5, 0, 255).astype(np.uint8)


def render(
    boxes: Sequence[BoxPlacement],
    camera: CameraModel,
    *,
    photometry: Photometry = Photometry(),
    extra_quads: Sequence[TexturedQuad] = (),
    specks: int = 0,
    seed: int | None = None,
    supersample: int = 4,
) -> RenderResult:
    """Render boxes (every face, so other faces' patterns appear at a slant) and return their truth."""
    rng = np.random.default_rng(seed)
    quads: list[TexturedQuad] = list(extra_quads)
    for box in boxes:
        quads.extend(q for _, q in face_quads(box))
    image = render_quads(quads, camera, photometry=photometry, supersample=supersample, rng=rng)
    if specks:
        _add_specks(image, specks, rng, photometry)
    calib = camera.to_calibration()
    truths = []
    for box in boxes:
        p, r = box_pose(box)
        h = box.support + up_height(box.dims, box.side_up)
        centre_px = calib.project(np.array([[p[0], p[1], h]]))[0]
        c = cell_size(box.dims, box.side_up)
        edge_px = calib.project(np.array([[p[0] + c, p[1], h]]))[0]
        m_side = m_r = m_t = None
        if box.marker_id is not None:
            u, v = face_axes(box.side_up)
            g = SIDES[box.side_up]
            n = np.zeros(3)
            n[g.normal_axis] = g.normal_sign
            m_side = marker_side(box.dims, box.side_up)
            m_r = np.column_stack([r @ u, -(r @ v), r @ n])
            m_t = np.array([p[0], p[1], h])
        truths.append(
            BoxTruth(
                box.epc,
                box.dims,
                box.side_up,
                box.phi_deg % 360.0,
                p,
                r,
                centre_px,
                float(np.linalg.norm(edge_px - centre_px)),
                m_side,
                m_r,
                m_t,
            )
        )
    return RenderResult(image, truths)


def _add_specks(image: np.ndarray, count: int, rng: np.random.Generator, ph: Photometry) -> None:
    """Small bright reflections and dust: white blobs of a few pixels that are not patterns."""
    h, w = image.shape[:2]
    for _ in range(count):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        radius = int(rng.integers(1, 3))
        level = int(ph.white * float(rng.uniform(0.7, 1.0)))
        cv2.circle(image, (x, y), radius, (level, level, level), -1, lineType=cv2.LINE_AA)

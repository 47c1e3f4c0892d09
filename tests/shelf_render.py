"""An independent renderer of a warehouse shelf for the pose core's tests and benchmark.

Everything about the pattern is drawn here from the literal text of SPEC §3 (five cells of side c along
the face's long axis, centres at -2c..+2c, a white frame of c/4, outer 5.5c x 1.5c, bit 0 at -2c white,
bit 4 at +2c black, side = 4·b1 + 2·b2 + b3, c = min(0.5·long/5.5, 0.5·short/1.5)) and the side table of
SPEC §2 / §5, without importing the pose core's pattern, rotation or renderer code, so that one
misunderstanding of the standard cannot pass on both sides.

A scene is kraft cardboard boxes (grey 100-170, tinted) on a metal or wood shelf, each face carrying
its pattern (or an ArUco DICT_4X4_50 marker, for the comparison), optional shipping labels with
barcodes and text, tape, shadows; then the camera: vignetting, a light gradient, a glare spot,
white-balance drift, gain and offset, blur, noise and JPEG. Faces are planar textures warped by their
exact homography at 2x supersampling, painted far to near.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# SPEC §2: side -> (normal axis, sign, long axis, short axis); axes 0 = x ∥ H, 1 = y ∥ W, 2 = z ∥ L.
SIDE_AXES = {
    1: (0, 1, 2, 1),
    2: (0, -1, 2, 1),
    3: (1, 1, 2, 0),
    4: (1, -1, 2, 0),
    5: (2, 1, 1, 0),
    6: (2, -1, 1, 0),
}


def extents(dims: tuple[float, float, float]) -> tuple[float, float, float]:
    """(extent along x, y, z) = (H, W, L) for dims (L, W, H) with L >= W >= H."""
    length, width, height = dims
    return (height, width, length)


def up_height(dims: tuple[float, float, float], side: int) -> float:
    return extents(dims)[SIDE_AXES[side][0]]


def face_long_short(dims: tuple[float, float, float], side: int) -> tuple[float, float]:
    e = extents(dims)
    _, _, la, sa = SIDE_AXES[side]
    return e[la], e[sa]


def cell(dims: tuple[float, float, float], side: int) -> float:
    long_, short = face_long_short(dims, side)
    return min(0.5 * long_ / 5.5, 0.5 * short / 1.5)


def bits(side: int) -> tuple[int, int, int, int, int]:
    return (1, (side >> 2) & 1, (side >> 1) & 1, side & 1, 0)


def rotation(side: int, phi_deg: float) -> np.ndarray:
    """SPEC §5 Table 10.1, literally: the object's axes (columns of R) for a side up and a read
    direction φ."""
    c, s = math.cos(math.radians(phi_deg)), math.sin(math.radians(phi_deg))
    table = {
        1: ((0, 0, 1), (s, -c, 0), (c, s, 0)),
        2: ((0, 0, -1), (-s, c, 0), (c, s, 0)),
        3: ((-s, c, 0), (0, 0, 1), (c, s, 0)),
        4: ((s, -c, 0), (0, 0, -1), (c, s, 0)),
        5: ((s, -c, 0), (c, s, 0), (0, 0, 1)),
        6: ((-s, c, 0), (c, s, 0), (0, 0, -1)),
    }
    return np.array(table[side], float).T


@dataclass
class Box:
    dims: tuple[float, float, float]  # L >= W >= H
    side_up: int
    phi_deg: float
    x: float
    y: float
    support: float = 0.0  # Z of the face it rests on
    label: bool = False
    tape: bool = False
    shade: float = 140.0  # cardboard grey
    epc: str | None = None
    pattern: bool = True  # False: a plain box (labels and tape only), for the rejection tests

    @property
    def h(self) -> float:
        return up_height(self.dims, self.side_up)

    @property
    def P(self) -> np.ndarray:
        return np.array([self.x, self.y, self.support + self.h / 2])

    @property
    def R(self) -> np.ndarray:
        return rotation(self.side_up, self.phi_deg)

    def footprint(self) -> np.ndarray:
        """The four bottom corners in the environment (x, y)."""
        e = np.array(extents(self.dims)) / 2
        r = self.R
        pts = []
        for sx, sy, sz in [
            (-1, -1, -1),
            (1, -1, -1),
            (1, 1, -1),
            (-1, 1, -1),
            (-1, -1, 1),
            (1, -1, 1),
            (1, 1, 1),
            (-1, 1, 1),
        ]:
            pts.append(self.P + r @ (e * (sx, sy, sz)))
        p = np.array(pts)
        low = p[np.argsort(p[:, 2])[:4], :2]
        c = low.mean(axis=0)
        order = np.argsort(np.arctan2(low[:, 1] - c[1], low[:, 0] - c[0]))
        return low[order]


@dataclass
class Look:
    """The camera's and the light's imperfections."""

    blur: float = 0.7  # Gaussian sigma, output pixels
    noise: float = 2.0
    gain: float = 1.0
    offset: float = 0.0
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0)  # B, G, R
    vignetting: float = 0.0  # brightness falls by this fraction at the image corners
    gradient: float = 0.0  # brightness changes by +-this fraction across the image
    gradient_dir: float = 0.0
    glare: float = 0.0  # peak grey levels added by a glare spot
    glare_at: tuple[float, float] = (0.5, 0.5)  # in image fractions
    glare_radius: float = 0.12  # in image widths
    jpeg: int | None = None
    shadows: bool = True
    shelf: str = "metal"  # or "wood"
    shelf_grey: float = 80.0


@dataclass
class Camera:
    K: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    size: tuple[int, int]

    @classmethod
    def above(
        cls,
        target: tuple[float, float],
        height: float,
        size: tuple[int, int],
        view_width: float,
        tilt_deg: float = 0.0,
        tilt_dir_deg: float = 0.0,
    ) -> Camera:
        w, h = size
        f = w * height / view_width
        k = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        # Looking straight down: camera x -> +X, y -> -Y, z -> -Z; then tilted about a horizontal axis.
        base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T  # camera axes as columns
        d = math.radians(tilt_dir_deg)
        axis = np.array([-math.sin(d), math.cos(d), 0.0]) * -math.radians(tilt_deg)
        tilt = cv2.Rodrigues(axis)[0]
        axes = tilt @ base
        optical = axes[:, 2]
        centre = np.array([target[0], target[1], 0.0]) - (height / -optical[2]) * optical
        r_wc = axes.T
        return cls(k, cv2.Rodrigues(r_wc)[0].ravel(), -r_wc @ centre, size)

    @property
    def r_wc(self) -> np.ndarray:
        return cv2.Rodrigues(self.rvec)[0]

    @property
    def centre(self) -> np.ndarray:
        return -self.r_wc.T @ self.tvec

    def calibration_doc(self) -> dict:
        return {
            "model": "pinhole",
            "units": "mm",
            "image_size": list(self.size),
            "camera_matrix": self.K.tolist(),
            "dist_coeffs": [0.0, 0.0, 0.0, 0.0, 0.0],
            "rvec": self.rvec.tolist(),
            "tvec": self.tvec.tolist(),
        }

    def project(self, pts: np.ndarray) -> np.ndarray:
        cam = (self.r_wc @ np.asarray(pts, float).T).T + self.tvec
        uv = (self.K @ cam.T).T
        return uv[:, :2] / uv[:, 2:]


@dataclass
class Scene:
    camera: Camera
    boxes: list[Box]
    look: Look = field(default_factory=Look)
    seed: int = 0
    markers: bool = False  # ArUco markers in place of the patterns (id = 6 * box index + side - 1)


@dataclass
class Face:
    origin: np.ndarray  # environment point of texel (0, 0)'s corner
    eu: np.ndarray  # environment vector per texel along texture columns
    ev: np.ndarray  # ... along texture rows
    texture: np.ndarray  # H x W x 3 float32
    depth: float


_ARUCO = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def marker_side(dims: tuple[float, float, float], side: int) -> float:
    """Black-bordered marker side: 6 of 8 modules of a white square of half the face's short side."""
    return 0.5 * face_long_short(dims, side)[1] * 6.0 / 8.0


def _cardboard(rng: np.random.Generator, shape: tuple[int, int], shade: float) -> np.ndarray:
    h, w = shape
    low = rng.normal(0, 1, (max(2, h // 24), max(2, w // 24))).astype(np.float32)
    tex = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC) * 5.0
    fibres = rng.normal(0, 1, (h, max(2, w // 6))).astype(np.float32)
    tex += cv2.resize(fibres, (w, h), interpolation=cv2.INTER_LINEAR) * 3.0
    grey = shade + tex
    tint = np.array([0.78, 0.97, 1.12], np.float32)  # kraft: less blue, more red (B, G, R)
    return np.clip(grey[..., None] * tint, 0, 255).astype(np.float32)


def _paint_rect(tex: np.ndarray, texel: float, u0: float, v0: float, u1: float, v1: float, value) -> None:
    """Fill the face rectangle [u0, u1] x [v0, v1] (mm from the texture's corner), with partial
    coverage of border texels (antialiased)."""
    h, w = tex.shape[:2]
    cols = np.arange(w)
    rows = np.arange(h)
    cu = np.clip(np.minimum(cols + 1, u1 / texel) - np.maximum(cols, u0 / texel), 0, 1)
    cv = np.clip(np.minimum(rows + 1, v1 / texel) - np.maximum(rows, v0 / texel), 0, 1)
    iu, iv = np.nonzero(cu)[0], np.nonzero(cv)[0]
    if iu.size == 0 or iv.size == 0:
        return
    a = (cv[iv[0] : iv[-1] + 1, None] * cu[None, iu[0] : iu[-1] + 1])[..., None]
    sl = tex[iv[0] : iv[-1] + 1, iu[0] : iu[-1] + 1]
    sl[...] = sl * (1 - a) + np.asarray(value, np.float32) * a


def _pattern(
    tex: np.ndarray, texel: float, long_: float, short: float, c: float, side: int, paper: float, ink: float
) -> None:
    """SPEC §3 on a face texture whose columns run along the face's long axis (+) from u = 0."""
    cu, cv = long_ / 2, short / 2
    _paint_rect(
        tex,
        texel,
        cu - 2.75 * c,
        cv - 0.75 * c,
        cu + 2.75 * c,
        cv + 0.75 * c,
        (paper * 0.97, paper, paper * 0.99),
    )
    for k, b in enumerate(bits(side)):
        if b == 0:
            x0 = cu + (k - 2) * c - c / 2
            _paint_rect(tex, texel, x0, cv - c / 2, x0 + c, cv + c / 2, (ink, ink, ink))


def _marker(
    tex: np.ndarray,
    texel: float,
    long_: float,
    short: float,
    dims,
    side: int,
    marker_id: int,
    paper: float,
    ink: float,
) -> None:
    s = marker_side(dims, side)
    module = s / 6.0
    cu, cv = long_ / 2, short / 2
    _paint_rect(tex, texel, cu - 4 * module, cv - 4 * module, cu + 4 * module, cv + 4 * module, (paper,) * 3)
    bmp = cv2.aruco.generateImageMarker(_ARUCO, marker_id, 6)  # 6 x 6 modules, 1 px each
    for r in range(6):
        for q in range(6):
            if bmp[r, q] < 128:
                u0, v0 = cu - 3 * module + q * module, cv - 3 * module + r * module
                _paint_rect(tex, texel, u0, v0, u0 + module, v0 + module, (ink,) * 3)


def _label(
    tex: np.ndarray, texel: float, rng: np.random.Generator, u0: float, v0: float, lw: float, lh: float
) -> None:
    """A shipping label: white paper, a barcode, lines of text and a box or two."""
    _paint_rect(tex, texel, u0, v0, u0 + lw, v0 + lh, (238, 240, 236))
    ink = (25, 25, 25)
    # barcode across the lower part
    x = u0 + 0.08 * lw
    while x < u0 + 0.9 * lw:
        bw = float(rng.choice([0.35, 0.7, 1.05])) * max(lw / 90, texel)
        _paint_rect(tex, texel, x, v0 + 0.55 * lh, x + bw, v0 + 0.9 * lh, ink)
        x += bw + float(rng.choice([0.35, 0.7, 1.05])) * max(lw / 90, texel)
    # text lines: runs of small dark blocks
    for line in range(3):
        y = v0 + (0.1 + 0.13 * line) * lh
        x = u0 + 0.08 * lw
        while x < u0 + 0.85 * lw:
            cw = float(rng.uniform(0.6, 1.4)) * lw / 40
            _paint_rect(tex, texel, x, y, x + cw, y + 0.07 * lh, ink)
            x += cw * 1.5
    # a framed box (like a routing code) with a letter-like block inside
    _paint_rect(tex, texel, u0 + 0.7 * lw, v0 + 0.08 * lh, u0 + 0.92 * lw, v0 + 0.45 * lh, ink)
    _paint_rect(tex, texel, u0 + 0.73 * lw, v0 + 0.12 * lh, u0 + 0.89 * lw, v0 + 0.41 * lh, (238, 240, 236))
    _paint_rect(tex, texel, u0 + 0.78 * lw, v0 + 0.18 * lh, u0 + 0.84 * lw, v0 + 0.35 * lh, ink)


def _face(scene: Scene, box_index: int, side: int, rng: np.random.Generator, texel: float) -> Face:
    box = scene.boxes[box_index]
    na, sign, la, sa = SIDE_AXES[side]
    e = np.array(extents(box.dims))
    long_, short = e[la], e[sa]
    r = box.R
    normal = r[:, na] * sign
    e_long = r[:, la]
    e_short = r[:, sa]
    # Columns along +long; rows chosen so that the face is seen unmirrored from outside: u x v = -n.
    if np.dot(np.cross(e_long, e_short), normal) > 0:
        e_short = -e_short
    centre = box.P + normal * e[na] / 2
    origin = centre - e_long * long_ / 2 - e_short * short / 2
    w, h = max(2, math.ceil(long_ / texel)), max(2, math.ceil(short / texel))
    tex = _cardboard(rng, (h, w), box.shade * (0.93 if side != box.side_up else 1.0))
    paper = float(rng.uniform(235, 250))
    ink = float(rng.uniform(18, 40))
    if not box.pattern:
        pass
    elif scene.markers:
        _marker(tex, texel, long_, short, box.dims, side, 6 * box_index + side - 1, paper, ink)
    else:
        _pattern(tex, texel, long_, short, cell(box.dims, side), side, paper, ink)
    c = cell(box.dims, side)
    if box.label and side == box.side_up:
        # In a corner, clear of the pattern (which covers at most the middle half of the face).
        lw, lh = min(0.4 * long_, 100.0), min(0.22 * short, 60.0)
        end = long_ / 2 + 2.75 * c + 0.04 * long_
        if end + lw < long_:
            _label(tex, texel, rng, end, 0.05 * short, lw, lh)
        else:
            _label(
                tex,
                texel,
                rng,
                0.5 * long_ - lw / 2,
                0.02 * short,
                lw,
                min(lh, long_ / 2 - 0.75 * c - 0.04 * short),
            )
    if box.tape and side == box.side_up:
        # Tape across the face at one end, from edge to edge, clear of the pattern.
        t0 = long_ / 2 + 2.75 * c + 0.06 * long_
        t1 = min(long_ - 0.02 * long_, t0 + 48.0)
        if t1 > t0 + 5:
            a = 0.55
            region = np.zeros_like(tex)
            _paint_rect(region, texel, t0, 0, t1, short, (1, 1, 1))
            tape = tex * 1.12 + 18.0
            tex[...] = tex * (1 - a * region) + tape * (a * region)
    cam_c = scene.camera.centre
    return Face(origin, e_long * texel, e_short * texel, tex, float(np.linalg.norm(centre - cam_c)))


def _faces_camera(scene: Scene, box_index: int, side: int) -> bool:
    box = scene.boxes[box_index]
    na, sign, _, _ = SIDE_AXES[side]
    normal = box.R[:, na] * sign
    centre = box.P + normal * extents(box.dims)[na] / 2
    return float(np.dot(normal, scene.camera.centre - centre)) > 0


def _shelf(scene: Scene, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    look = scene.look
    if look.shelf == "wood":
        grain = rng.normal(0, 1, (h, max(2, w // 40))).astype(np.float32)
        tex = cv2.resize(grain, (w, h), interpolation=cv2.INTER_CUBIC) * 10 + look.shelf_grey
        tint = np.array([0.7, 0.9, 1.15], np.float32)
    else:
        brushed = rng.normal(0, 1, (h, max(2, w // 80))).astype(np.float32)
        tex = cv2.resize(brushed, (w, h), interpolation=cv2.INTER_LINEAR) * 6 + look.shelf_grey
        tint = np.array([1.02, 1.0, 0.98], np.float32)
    return np.clip(tex[..., None] * tint, 0, 255)


def render(scene: Scene, supersample: int = 2) -> np.ndarray:
    """The scene's BGR uint8 image as the camera sees it."""
    rng = np.random.default_rng(scene.seed)
    cam = scene.camera
    w, h = cam.size
    ss = supersample
    big = (h * ss, w * ss)
    k_ss = cam.K.copy()
    k_ss[:2] *= ss
    k_ss[0, 2] = ss * (cam.K[0, 2] + 0.5) - 0.5
    k_ss[1, 2] = ss * (cam.K[1, 2] + 0.5) - 0.5
    img = _shelf(scene, big, rng)
    r_wc = cam.r_wc
    cam_c = cam.centre
    # Shadows: each box darkens the shelf (and lower boxes) around its footprint, offset and soft.
    if scene.look.shadows:
        shade = np.ones(big, np.float32)
        for box in scene.boxes:
            fp = np.c_[box.footprint() + np.array([6.0, -8.0]), np.full(4, box.support)]
            fp_big = np.c_[box.footprint() * 1.0, np.full(4, box.support)]
            ctr = fp[:, :2].mean(axis=0)
            grown = np.c_[ctr + (fp[:, :2] - ctr) * 1.08, fp[:, 2]]
            for poly, val in ((grown, 0.72),):
                uv = _project(k_ss, r_wc, cam.tvec, poly)
                cv2.fillConvexPoly(shade, np.round(uv * 16).astype(np.int32), val, cv2.LINE_AA, 4)
            del fp_big
        shade = cv2.GaussianBlur(shade, (0, 0), 6 * ss)
        img *= shade[..., None]
    texel_mm = _texel_mm(cam, ss)
    faces: list[Face] = []
    order = sorted(range(len(scene.boxes)), key=lambda i: -np.linalg.norm(scene.boxes[i].P - cam_c))
    for i in order:
        box_faces = [_face(scene, i, s, rng, texel_mm) for s in range(1, 7) if _faces_camera(scene, i, s)]
        box_faces.sort(key=lambda f: -f.depth)
        faces.extend(box_faces)
    for f in faces:
        _warp_face(img, f, k_ss, r_wc, cam.tvec)
    small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return _camera_effects(small, scene.look, rng)


def _texel_mm(cam: Camera, ss: int) -> float:
    """A texel of about half a supersampled pixel on the nearest plane a face may be on."""
    height = float(cam.centre[2])
    return (height * 0.6) / (cam.K[0, 0] * ss)


def _project(k: np.ndarray, r_wc: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    cam = (r_wc @ np.asarray(pts, float).T).T + t
    uv = (k @ cam.T).T
    return uv[:, :2] / uv[:, 2:]


def _warp_face(img: np.ndarray, f: Face, k: np.ndarray, r_wc: np.ndarray, t: np.ndarray) -> None:
    th, tw = f.texture.shape[:2]
    # Texel (i, j) corner -> env: origin + i·eu + j·ev; OpenCV's pixel centres are at integers, so the
    # texel centre (i, j) is at origin + (i + 0.5)·eu + (j + 0.5)·ev.
    m = np.c_[f.eu, f.ev, f.origin + 0.5 * f.eu + 0.5 * f.ev]
    hmat = k @ (r_wc @ m + np.c_[np.zeros((3, 2)), t])
    corners = np.array([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]])
    proj = cv2.perspectiveTransform(corners.reshape(-1, 1, 2), hmat).reshape(-1, 2)
    x0, y0 = np.floor(proj.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(proj.max(axis=0)).astype(int) + 2
    hh, ww = img.shape[:2]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, ww), min(y1, hh)
    if x1 <= x0 or y1 <= y0:
        return
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    hs = shift @ hmat
    size = (x1 - x0, y1 - y0)
    warped = cv2.warpPerspective(f.texture, hs, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # A face seen almost edge-on maps a pixel of its bounding box beyond its horizon, where the warp
    # has no value (NaN); outside the face's mask, where that pixel lies, it must leave the image as is.
    np.nan_to_num(warped, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    mask = np.zeros((size[1], size[0]), np.float32)
    cv2.fillConvexPoly(mask, np.round((proj - (x0, y0)) * 16).astype(np.int32), 1.0, cv2.LINE_AA, 4)
    region = img[y0:y1, x0:x1]
    region[...] = region * (1 - mask[..., None]) + warped * mask[..., None]


def _camera_effects(img: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    nx, ny = (xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)
    light = np.ones((h, w), np.float32)
    if look.vignetting:
        light *= 1 - look.vignetting * (nx**2 + ny**2) / 2
    if look.gradient:
        d = math.radians(look.gradient_dir)
        light *= 1 + look.gradient * (math.cos(d) * nx + math.sin(d) * ny)
    img = img * light[..., None]
    if look.glare:
        gx, gy = look.glare_at[0] * w, look.glare_at[1] * h
        r = look.glare_radius * w
        img = img + (look.glare * np.exp(-((xx - gx) ** 2 + (yy - gy) ** 2) / (2 * r * r)))[..., None]
    img = img * np.array(look.wb, np.float32)
    img = img * look.gain + look.offset
    if look.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), look.blur)
    if look.noise > 0:
        img = img + rng.normal(0, look.noise, img.shape).astype(np.float32)
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    if look.jpeg is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(look.jpeg)])
        assert ok
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


# --- scene makers shared by the tests and the benchmark ------------------------------------------------


def random_dims(rng: np.random.Generator) -> tuple[float, float, float]:
    length = float(rng.uniform(150, 300))
    width = float(rng.uniform(100, length))
    height = float(rng.uniform(70, width))
    return (length, width, height)


def squared_phi(phi_deg: float, rng: np.random.Generator, within_deg: float = 3.0) -> float:
    """The angle turned to the nearest quarter turn, then up to `within_deg` off it (one draw of
    `rng`): a box standing square to the shelf, the camera looking at it square."""
    return (90.0 * round(phi_deg / 90.0) + float(rng.uniform(-within_deg, within_deg))) % 360.0


def shelf_scene(
    seed: int,
    size: tuple[int, int] = (640, 480),
    *,
    n_boxes: int | None = None,
    same_sku: bool | None = None,
    stack: bool | None = None,
    harsh: bool = False,
    markers: bool = False,
    raised: bool = False,
    square: bool = False,
) -> Scene:
    """A random shelf: 2-5 cardboard boxes (a same-SKU pair, a stack, labels and tape at random),
    camera about 1.1 m up, tilted up to 12°; `harsh` adds heavy blur, low contrast, strong glare and
    JPEG 50-70. `raised` stands each box on an untagged flat box or tray (`plinth`), lower than any
    box `random_dims` makes, so that no stack of the given boxes can be under it: its height can only
    be measured. `square` turns every box square to the shelf, within 3° (as boxes stand on a real
    shelf), the rest of the scene the same."""
    rng = np.random.default_rng(seed)
    turn = np.random.default_rng([seed, 7])

    def phi(drawn: float) -> float:
        return squared_phi(drawn, turn) if square else drawn

    n = int(n_boxes if n_boxes is not None else rng.integers(2, 6))
    same = bool(rng.random() < 0.5) if same_sku is None else same_sku
    stacked = bool(rng.random() < 0.4) if stack is None else stack
    dims_pool = [random_dims(rng) for _ in range(n)]
    if same and n >= 2:
        dims_pool[1] = dims_pool[0]
    boxes: list[Box] = []
    shelf_w, shelf_d = 900.0, 640.0
    # Place boxes on a grid of slots so footprints do not overlap.
    cols = 3 if n > 2 else 2
    rows = math.ceil(n / cols)
    slots = [(c, r) for r in range(rows) for c in range(cols)]
    rng.shuffle(slots)
    for i in range(n):
        dims = dims_pool[i]
        side = int(rng.integers(1, 7))
        cs, rs = slots[i]
        sw, sd = shelf_w / cols, shelf_d / max(rows, 2)
        x = (cs + 0.5) * sw + float(rng.uniform(-0.08, 0.08)) * sw
        y = (rs + 0.5) * sd + float(rng.uniform(-0.08, 0.08)) * sd + (shelf_d - rows * sd) / 2
        # Keep the box within its slot: the face's footprint diagonal must fit.
        e = extents(dims)
        na = SIDE_AXES[side][0]
        foot = [e[a] for a in range(3) if a != na]
        if math.hypot(*foot) > min(sw, sd) * 0.98:
            side = 5 if rng.random() < 0.5 else 6  # the smallest footprint (W x H)
        boxes.append(
            Box(
                dims,
                side,
                phi(float(rng.uniform(0, 360))),
                x,
                y,
                0.0,
                label=bool(rng.random() < 0.6),
                tape=bool(rng.random() < 0.5),
                shade=float(rng.uniform(100, 170)),
            )
        )
    plinths: list[Box] = []
    if raised:
        for box in boxes:
            plinths.append(plinth(box, rng))
            box.support = plinths[-1].h
    if stacked and n >= 2:
        base = boxes[-1]
        top_dims = random_dims(rng)
        top_dims = (
            min(top_dims[0], 0.8 * base.dims[0]),
            min(top_dims[1], 0.8 * base.dims[1]),
            min(top_dims[2], 0.8 * base.dims[2]),
        )
        top_dims = tuple(sorted(top_dims, reverse=True))  # type: ignore[assignment]
        # the top box lies flat-ish (largest face down) so that it is stable, centred on the base
        top_side = int(rng.choice([1, 2]))
        base_top = base.support + base.h
        boxes.append(
            Box(
                top_dims,
                top_side,
                phi(float(rng.uniform(0, 360))),
                base.x + float(rng.uniform(-10, 10)),
                base.y + float(rng.uniform(-10, 10)),
                base_top,
                label=bool(rng.random() < 0.5),
                tape=bool(rng.random() < 0.5),
                shade=float(rng.uniform(100, 170)),
            )
        )
    look = Look(
        blur=float(rng.uniform(0.5, 1.0)),
        noise=float(rng.uniform(1, 4)),
        gain=float(rng.uniform(0.85, 1.05)),
        offset=float(rng.uniform(-5, 5)),
        wb=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),  # type: ignore[arg-type]
        vignetting=float(rng.uniform(0, 0.35)),
        gradient=float(rng.uniform(0, 0.2)),
        gradient_dir=float(rng.uniform(0, 360)),
        glare=float(rng.uniform(0, 40)) if rng.random() < 0.4 else 0.0,
        glare_at=(float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.2, 0.8))),
        jpeg=int(rng.integers(75, 96)) if rng.random() < 0.6 else None,
        shelf="wood" if rng.random() < 0.4 else "metal",
        shelf_grey=float(rng.uniform(40, 110)),
    )
    if harsh:
        look.blur = float(rng.uniform(1.2, 2.2)) * size[0] / 640
        look.gain = float(rng.uniform(0.45, 0.7))
        look.offset = float(rng.uniform(10, 50))
        look.noise = float(rng.uniform(4, 9))
        look.glare = float(rng.uniform(40, 90))
        look.jpeg = int(rng.integers(50, 71))
    cam = Camera.above(
        (shelf_w / 2, shelf_d / 2),
        float(rng.uniform(1050, 1200)),
        size,
        view_width=shelf_w * 1.15 * max(1.0, (shelf_d / shelf_w) / (size[1] / size[0])),
        tilt_deg=float(rng.uniform(0, 12)),
        tilt_dir_deg=float(rng.uniform(0, 360)),
    )
    return Scene(cam, boxes + plinths, look, seed, markers)


def plinth(box: Box, rng: np.random.Generator) -> Box:
    """A plain cardboard box (no pattern, label or tape) under `box`, 20-65 mm tall (below the 70 mm
    that `random_dims` starts at), its top 8-25 mm wider than the box's footprint on every side and
    turned with it (its long side up, along φ)."""
    fp = box.footprint()
    along, across = sorted([fp[1] - fp[0], fp[2] - fp[1]], key=lambda e: -float(np.hypot(*e)))
    long_, short = float(np.hypot(*along)), float(np.hypot(*across))
    grow = float(rng.uniform(16, 50))
    length, width = long_ + grow, short + grow
    height = float(rng.uniform(20, 65))
    return Box(
        (length, width, height),
        1,  # the L x W face up, its long axis along φ (SPEC §5: side 1's z = (cos φ, sin φ, 0))
        math.degrees(math.atan2(along[1], along[0])),
        box.x,
        box.y,
        0.0,
        shade=float(rng.uniform(100, 170)),
        pattern=False,
    )


def at_own_pattern(scene: Scene, box_index: int, image_px: tuple[float, float], tol_px: float = 8.0) -> bool:
    """Whether a pattern found at `image_px` is box `box_index`'s own: within `tol_px` of its up face's
    centre in the image."""
    box = scene.boxes[box_index]
    uv = scene.camera.project((box.P + np.array([0.0, 0.0, box.h / 2]))[None])[0]
    return bool(math.hypot(image_px[0] - uv[0], image_px[1] - uv[1]) < tol_px)


def fully_visible(scene: Scene, box_index: int, margin_px: float = 3.0) -> bool:
    """The up face's pattern is inside the image and not covered by a box stacked on it."""
    box = scene.boxes[box_index]
    for j, other in enumerate(scene.boxes):
        if j != box_index and abs(other.support - (box.support + box.h)) < 1e-6:
            d = np.hypot(other.x - box.x, other.y - box.y)
            if d < max(other.dims[:2]):
                return False
    c = cell(box.dims, box.side_up)
    na, sign, la, sa = SIDE_AXES[box.side_up]
    r = box.R
    top = box.P + r[:, na] * sign * up_height(box.dims, box.side_up) / 2
    pts = [top + r[:, la] * a * 2.75 * c + r[:, sa] * b * 0.75 * c for a in (-1, 1) for b in (-1, 1)]
    uv = scene.camera.project(np.array(pts))
    w, h = scene.camera.size
    return bool(
        np.all(uv >= margin_px) and np.all(uv[:, 0] < w - margin_px) and np.all(uv[:, 1] < h - margin_px)
    )


def up_marker_frame(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """(centre, R) of the ArUco marker on the box's up face as `render` draws it: marker x along the
    texture's columns (the face's +long axis), y against its rows, z out of the face."""
    na, sign, la, sa = SIDE_AXES[box.side_up]
    r = box.R
    normal = r[:, na] * sign
    e_long, e_short = r[:, la], r[:, sa]
    if np.dot(np.cross(e_long, e_short), normal) > 0:
        e_short = -e_short
    centre = box.P + normal * extents(box.dims)[na] / 2
    return centre, np.c_[e_long, -e_short, np.cross(e_long, -e_short)]

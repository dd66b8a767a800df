"""Procedural backgrounds like the surroundings of a phantom eye on an ArUco board.

Real training photos show a white/pink phantom eye (sclera with veins, a dark iris) lying on or
beside a printed ArUco board, on paper, drapes or a table, under a warm spotlight.  Making such a
texture costs tens of milliseconds, so each worker builds a small pool once (seeded by the
dataset seed only, hence identical in every worker) and each image takes one pool texture through
a random affine warp (one ``cv2.warpAffine``) and gets an eye sprite pasted where its trocars sit.

All images here are uint8 RGB; float work is float32 at low resolution.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import TrocarposeError



# --------------------------------------------------------------------------------------------
# Noise primitives
# --------------------------------------------------------------------------------------------
def fbm(rng: np.random.Generator, h: int, w: int, octaves: int = 5, base: int = 4, gain: float = 0.55) -> np.ndarray:
    """Fractal (value) noise (h,w) float32 in about [-1, 1]: random grids upsampled bicubically.

    ``base`` = cells along the short side of the coarsest octave; each octave doubles it.
    """
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        n = base * 2**k
        gh, gw = max(2, int(round(n * h / min(h, w)))), max(2, int(round(n * w / min(h, w))))
        grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= gain
    return out / total


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(x, 0, 255).astype(np.uint8)


def _rgb(base, var: np.ndarray, amount) -> np.ndarray:
    """base colour (3,) 0..255 modulated by a (h,w) field times amount (3,) -> uint8 (h,w,3)."""
    base = np.asarray(base, np.float32).reshape(1, 1, 3)
    amount = np.asarray(amount, np.float32).reshape(1, 1, 3)
    return _u8(base + var[..., None] * amount)


# --------------------------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------------------------
def paper(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Off-white/grey/beige paper with blotches, fibres and grain."""
    base = rng.uniform(170, 245) * np.array([1.0, rng.uniform(0.94, 1.0), rng.uniform(0.82, 1.0)])
    low = fbm(rng, h // 4, w // 4, octaves=4, base=3)
    low = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
    img = _rgb(base, low, rng.uniform(5, 25) * np.ones(3))
    _scratches(rng, img, n=int(rng.integers(0, 8)), dark=True)
    return img


def drape(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Blue/green surgical drape or a dark table: a coloured cloth with folds and weave."""
    kind = rng.integers(3)
    if kind == 0:
        base = np.array([40, 110, 150]) * rng.uniform(0.6, 1.2)  # blue drape
    elif kind == 1:
        base = np.array([50, 120, 90]) * rng.uniform(0.6, 1.2)  # green drape
    else:
        base = np.full(3, rng.uniform(15, 90)) * np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 1.0)])
    folds = fbm(rng, h // 8, w // 8, octaves=3, base=2)
    folds = cv2.resize(folds, (w, h), interpolation=cv2.INTER_LINEAR)
    img = _rgb(base, folds, base * rng.uniform(0.2, 0.5))
    period = int(rng.integers(3, 7))
    yy = (np.arange(h) % period < period // 2).astype(np.int16)[:, None]
    xx = (np.arange(w) % period < period // 2).astype(np.int16)[None, :]
    weave = ((yy ^ xx) * 2 - 1) * int(rng.integers(2, 8))
    return _u8(img.astype(np.int16) + weave[..., None])


def tissue(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Pink/white blobs with veins: conjunctiva-like close-ups."""
    field_ = fbm(rng, h // 4, w // 4, octaves=4, base=3)
    field_ = cv2.resize(field_, (w, h), interpolation=cv2.INTER_LINEAR)
    white = np.array([235, 220, 215]) * rng.uniform(0.85, 1.05)
    pink = np.array([220, 140, 140]) * rng.uniform(0.8, 1.1)
    t = np.clip(field_ * rng.uniform(1.0, 2.5) + 0.5, 0, 1)[..., None]
    img = _u8(white * (1 - t) + pink * t)
    draw_veins(rng, img, n=int(rng.integers(3, 12)), scale=max(h, w))
    return img


def aruco_board(rng: np.random.Generator, h: int, w: int, background: np.ndarray | None = None) -> np.ndarray:
    """A printed ArUco board in perspective on paper: the public dataset's 8x8 DICT_7X7_1000 grid
    (markers 9.62 mm, gaps 2.03 mm, centre 4x4 not printed) or a random grid of another dictionary.
    """
    img = paper(rng, h, w) if background is None else background.copy()
    dict_id = cv2.aruco.DICT_7X7_1000 if rng.random() < 0.7 else int(
        rng.choice([cv2.aruco.DICT_4X4_50, cv2.aruco.DICT_5X5_100, cv2.aruco.DICT_6X6_250]))
    d = cv2.aruco.getPredefinedDictionary(dict_id)
    nx = 8 if dict_id == cv2.aruco.DICT_7X7_1000 else int(rng.integers(3, 9))
    marker_px = 100  # drawing resolution; the perspective warp below sets the size in the image
    gap_px = max(2, int(marker_px * rng.uniform(0.15, 0.35)))
    size = nx * marker_px + (nx - 1) * gap_px
    margin = int(gap_px * 2)
    first = int(rng.integers(0, max(1, 1000 // 2)))
    board = cv2.aruco.GridBoard((nx, nx), float(marker_px), float(gap_px), d, np.arange(first, first + nx * nx) % len(d.bytesList))
    art = board.generateImage((size + 2 * margin, size + 2 * margin), marginSize=margin, borderBits=1)
    if nx == 8 and dict_id == cv2.aruco.DICT_7X7_1000:  # the centre 4x4 markers are not printed (eye goes there)
        a = margin + 2 * (marker_px + gap_px) - gap_px // 2
        b = margin + 6 * (marker_px + gap_px) - gap_px // 2
        art[a:b, a:b] = 255
    # Perspective: the board's corners anywhere around the image, tilted up to ~45 deg.
    s = art.shape[0]
    src = np.float32([[0, 0], [s, 0], [s, s], [0, s]])
    # 9.62 mm markers at 100-250 mm with f ~ 1075 px: 40-105 px
    scale = rng.uniform(40, 105) * max(w, 640) / 1280 / marker_px
    c = np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h])
    ang = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    dst = (src - s / 2) @ rot.T * scale + c
    dst += rng.normal(0, 0.08 * s * scale, (4, 2))
    H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
    ink = cv2.warpPerspective(255 - art, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    ink_col = np.array([rng.uniform(10, 50)] * 3) * np.array([1.0, 1.0, rng.uniform(0.9, 1.2)])
    a = ink.astype(np.float32)[..., None] / 255.0
    return _u8(img * (1 - a) + ink_col * a)


def markers_scatter(rng: np.random.Generator, img: np.ndarray, n: int, size_px: tuple[int, int] = (12, 60)) -> None:
    """Paste n small black/white ArUco markers (e.g. the 3 mm DICT_4X4_50 ones beside trocars)
    at random positions, sizes and in-plane rotations, in place."""
    h, w = img.shape[:2]
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    for _ in range(n):
        s = int(rng.integers(*size_px))
        m = cv2.aruco.generateImageMarker(d, int(rng.integers(50)), 64, borderBits=1)
        m = cv2.copyMakeBorder(m, 10, 10, 10, 10, cv2.BORDER_CONSTANT, value=255)
        ang = rng.uniform(0, 360)
        k = s / 64.0
        M = cv2.getRotationMatrix2D((42, 42), ang, k)
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        M[:, 2] += [x - 42, y - 42]
        white = cv2.warpAffine(np.full_like(m, 255), M, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        mm = cv2.warpAffine(m, M, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        a = white.astype(np.float32)[..., None] / 255.0
        col = mm.astype(np.float32)[..., None] * 0.9 + 15
        img[:] = _u8(img * (1 - a) + col * a)


def _scratches(rng, img: np.ndarray, n: int, dark: bool) -> None:
    h, w = img.shape[:2]
    for _ in range(n):
        p0 = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        L = rng.uniform(10, 0.3 * max(h, w))
        a = rng.uniform(0, 2 * np.pi)
        p1 = (int(p0[0] + L * np.cos(a)), int(p0[1] + L * np.sin(a)))
        v = int(rng.uniform(-25, -5) if dark else rng.uniform(5, 25))
        col = tuple(int(np.clip(int(c) + v, 0, 255)) for c in img[p0[1] % h, p0[0] % w])
        cv2.line(img, p0, p1, col, 1, cv2.LINE_AA)


def draw_veins(rng: np.random.Generator, img: np.ndarray, n: int, scale: float, mask: np.ndarray | None = None) -> None:
    """Branching red random-walk vessels (anti-aliased), in place."""
    h, w = img.shape[:2]
    layer = np.zeros((h, w), np.uint8)
    for _ in range(n):
        stack = [(rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0, 2 * np.pi), rng.uniform(1.0, 3.0), 0)]
        while stack:
            x, y, a, th, depth = stack.pop()
            pts = [(x, y)]
            steps = int(rng.integers(8, 30))
            step = scale * rng.uniform(0.006, 0.02)
            for _ in range(steps):
                a += rng.normal(0, 0.35)
                x, y = x + step * np.cos(a), y + step * np.sin(a)
                pts.append((x, y))
                if depth < 3 and rng.random() < 0.08:
                    stack.append((x, y, a + rng.choice([-1, 1]) * rng.uniform(0.4, 1.0), th * 0.7, depth + 1))
            p = np.round(np.array(pts) * 4).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(layer, [p], False, int(rng.uniform(120, 255)), max(1, int(round(th))), cv2.LINE_AA, shift=2)
    layer = cv2.GaussianBlur(layer, (0, 0), 0.7)
    if mask is not None:
        layer = cv2.multiply(layer, mask, scale=1 / 255.0)
    a = layer.astype(np.float32)[..., None] / 255.0 * rng.uniform(0.4, 0.9)
    vein = np.array([rng.uniform(150, 200), rng.uniform(30, 70), rng.uniform(40, 80)], np.float32)
    img[:] = _u8(img * (1 - a) + vein * a)


def load_user_backgrounds(folder: str | os.PathLike) -> list[Path]:
    """Image files of a user background folder (sorted, so the pool is deterministic)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TrocarposeError(f"{folder}: backgrounds folder not found")
    from ..io.frames import image_files

    files = image_files(folder, recursive=True)
    if not files:
        raise TrocarposeError(f"{folder}: no images (.png/.jpg/...) in the backgrounds folder")
    from ..io.images import file_encoding_problem, read_image_file

    for p in files:  # up front: a cut photo would otherwise stop a worker halfway through the set
        if not p.exists():
            raise TrocarposeError(f"{p}: cannot use this background (a broken link); remove or replace it")
        problem = file_encoding_problem(p)
        if problem and problem.startswith("truncated JPEG"):  # or bytes after its end (a motion photo): decode it
            problem = read_image_file(p)[1]
        if problem:
            raise TrocarposeError(f"{p}: cannot use this background ({problem}); remove or replace it")
    return files


def user_background(path: Path, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    from ..io.frames import read_bgr8

    img = cv2.cvtColor(read_bgr8(path, "background image"), cv2.COLOR_BGR2RGB)
    ih, iw = img.shape[:2]
    s = max(w / iw, h / ih) * rng.uniform(1.0, 1.3)  # cover the frame, random crop
    img = cv2.resize(img, (max(w, int(round(iw * s))), max(h, int(round(ih * s)))), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    y0 = int(rng.integers(0, img.shape[0] - h + 1))
    x0 = int(rng.integers(0, img.shape[1] - w + 1))
    return np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w])


# --------------------------------------------------------------------------------------------
# Eye sprites
# --------------------------------------------------------------------------------------------
@dataclass
class EyeSprite:
    """A square sclera texture (S,S,3) uint8 with veins, to be drawn as a shaded ball."""

    texture: np.ndarray


def make_eye_sprite(rng: np.random.Generator, size: int = 512) -> EyeSprite:
    base = np.array([240, 232, 226]) * np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.85, 1.0)]) * rng.uniform(0.85, 1.02)
    f = fbm(rng, size // 2, size // 2, octaves=4, base=3)
    f = cv2.resize(f, (size, size), interpolation=cv2.INTER_LINEAR)
    pink = np.array([0, 35, 30]) * rng.uniform(0.3, 1.5)
    img = _u8(base - np.clip(f, 0, None)[..., None] * pink * 2 - 6 * f[..., None])
    draw_veins(rng, img, n=int(rng.integers(4, 14)), scale=size)
    return EyeSprite(img)


_SPHERE_CACHE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _sphere_normals(n: int = 256):
    if n not in _SPHERE_CACHE:
        c = (np.arange(n, dtype=np.float32) + 0.5) / n * 2 - 1
        x, y = np.meshgrid(c, c)
        r2 = x * x + y * y
        z = np.sqrt(np.clip(1 - r2, 0, 1))
        _SPHERE_CACHE[n] = (x, y, z)
    return _SPHERE_CACHE[n]


def draw_eye(img: np.ndarray, sprite: EyeSprite, rng: np.random.Generator, center: tuple[float, float],
             radius: float, pupil_dir_img: tuple[float, float, float], light_dir: np.ndarray) -> None:
    """Paste a shaded eyeball of ``radius`` px centred at ``center`` (u, v) into img, in place.

    pupil_dir_img: the pupil axis in the camera frame (x, y, z); its iris is drawn where the
    axis meets the ball (skipped when it faces away). light_dir: (3,) camera frame, towards the light.
    """
    h, w = img.shape[:2]
    r = float(radius)
    x0, y0 = int(np.floor(center[0] - r)) - 2, int(np.floor(center[1] - r)) - 2
    S = int(np.ceil(2 * r)) + 5
    x1, y1 = x0 + S, y0 + S
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx1 <= cx0 or cy1 <= cy0 or r < 4:
        return
    # Shading of a matte ball lit by the spotlight, at low resolution, then scaled to the ROI.
    n = 128
    x, y, z = _sphere_normals(n)
    ld = np.asarray(light_dir, np.float32)
    ld = ld / (np.linalg.norm(ld) + 1e-9)
    # normals face the camera: (x, y, -z) in the camera frame
    lam = np.clip(x * ld[0] + y * ld[1] - z * ld[2], 0, 1)
    shade = 0.35 + 0.75 * lam + 0.25 * lam**24  # ambient + diffuse + soft sheen
    tex = cv2.resize(sprite.texture, (n, n), interpolation=cv2.INTER_AREA) if S < n else sprite.texture
    tex_f = cv2.resize(tex, (S, S), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    shade_f = cv2.resize(shade.astype(np.float32), (S, S), interpolation=cv2.INTER_LINEAR)
    ball = tex_f * shade_f[..., None]
    # Iris/cornea: an ellipse where the pupil axis pierces the ball (a flat disk seen obliquely).
    p = np.asarray(pupil_dir_img, float)
    p = p / (np.linalg.norm(p) + 1e-12)
    if p[2] < -0.15:
        cu, cv_ = (center[0] - x0) + r * p[0] * 0.98, (center[1] - y0) + r * p[1] * 0.98
        ir = r * rng.uniform(0.40, 0.50)
        minor = ir * abs(p[2])
        ang = np.degrees(np.arctan2(p[1], p[0]))
        col = [(60, 40, 25), (40, 60, 90), (20, 20, 20), (90, 70, 40)][int(rng.integers(4))]
        col = tuple(float(c * rng.uniform(0.7, 1.3)) for c in col)
        cv2.ellipse(ball, ((cu, cv_), (2 * minor, 2 * ir), ang), col, -1, cv2.LINE_AA)
        cv2.ellipse(ball, ((cu, cv_), (2 * minor * 0.45, 2 * ir * 0.45), ang), (8, 8, 8), -1, cv2.LINE_AA)
        if rng.random() < 0.7:  # the cornea's reflection of the lamp
            hl = (cu + ir * 0.35 * ld[0], cv_ + ir * 0.35 * ld[1])
            cv2.circle(ball, (int(round(hl[0] * 4)), int(round(hl[1] * 4))), max(4, int(4 * ir * rng.uniform(0.05, 0.15))),
                       (235, 235, 230), -1, cv2.LINE_AA, shift=2)
    alpha = np.zeros((S, S), np.uint8)
    cv2.circle(alpha, (int(round((center[0] - x0) * 4)), int(round((center[1] - y0) * 4))), int(round(r * 4)), 255, -1, cv2.LINE_AA, shift=2)
    a = alpha[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0].astype(np.float32)[..., None] / 255.0
    roi = img[cy0:cy1, cx0:cx1]
    b = ball[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    roi[:] = _u8(roi * (1 - a) + b * a)


# --------------------------------------------------------------------------------------------
# The pool
# --------------------------------------------------------------------------------------------
class BackgroundPool:
    """Background textures and eye sprites for one output size.

    Texture i and eye sprite i depend only on (seed, i), never on the order they are needed in,
    so every worker sees the same pool; each is made the first time an image needs it (a short
    run does not pay for the whole pool).  ``size`` procedural textures plus, with ``user_files``
    (the --backgrounds images), up to ``max_user`` of those photos (a seeded choice), used for
    half of the images.
    """

    KINDS = ("paper", "board", "board", "drape", "tissue", "board_on_drape")

    def __init__(self, seed: int, width: int, height: int, size: int = 12, n_eyes: int = 6,
                 user_files: list[Path] | None = None, max_user: int = 32):
        self.seed = int(seed)
        self.width, self.height = int(width), int(height)
        self.size, self.n_eyes = int(size), int(n_eyes)
        files = list(user_files or [])
        order = np.random.default_rng([self.seed, 0x757372]).permutation(len(files)) if files else []
        self.user_files = [files[int(k)] for k in order[:max_user]]
        self._textures: dict[int, tuple[str, np.ndarray]] = {}
        self._eyes: dict[int, EyeSprite] = {}

    def texture(self, i: int) -> tuple[str, np.ndarray]:
        """(kind, (H,W,3) uint8) of texture i: procedural for i < size, else user photo i - size."""
        if i not in self._textures:
            r = np.random.default_rng([self.seed, 0x6B67, i])
            h, w = self.height, self.width
            if i >= self.size:
                tex, kind = user_background(self.user_files[i - self.size], r, h, w), "user"
            else:
                kind = self.KINDS[int(r.integers(len(self.KINDS)))]
                if kind == "paper":
                    tex = paper(r, h, w)
                elif kind == "drape":
                    tex = drape(r, h, w)
                elif kind == "tissue":
                    tex = tissue(r, h, w)
                elif kind == "board_on_drape":
                    tex = aruco_board(r, h, w, background=drape(r, h, w))
                else:
                    tex = aruco_board(r, h, w)
                if r.random() < 0.3:
                    markers_scatter(r, tex, int(r.integers(1, 6)))
            tex.setflags(write=False)
            self._textures[i] = (kind, tex)
        return self._textures[i]

    def eye(self, i: int) -> EyeSprite:
        if i not in self._eyes:
            self._eyes[i] = make_eye_sprite(np.random.default_rng([self.seed, 0x657965, i]))
        return self._eyes[i]

    def random_eye(self, rng: np.random.Generator) -> EyeSprite:
        return self.eye(int(rng.integers(self.n_eyes)))

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """A full-frame background (H,W,3) uint8: a pool texture, randomly zoomed, shifted and
        mirrored (crop + resize, ~3 ms), a third of the time also rotated (warpAffine, ~9 ms)."""
        if self.user_files and rng.random() < 0.5:
            i = self.size + int(rng.integers(len(self.user_files)))
        else:
            i = int(rng.integers(self.size))
        _, tex = self.texture(i)
        h, w = self.height, self.width
        zoom = rng.uniform(1.0, 1.5)
        if rng.random() < 0.33:
            ang = rng.uniform(-180, 180)
            M = cv2.getRotationMatrix2D((w / 2, h / 2), ang, zoom)
            M[:, 2] += rng.uniform(-0.5, 0.5, 2) * np.array([w, h]) * (zoom - 0.9)
            out = cv2.warpAffine(tex, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        else:
            cw, ch = max(2, int(round(w / zoom))), max(2, int(round(h / zoom)))
            x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
            out = cv2.resize(tex[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
        flip = int(rng.integers(4))  # none, vertical, horizontal, both
        if flip:
            out = cv2.flip(out, {1: 0, 2: 1, 3: -1}[flip])
        return out

"""Square crops around a detection, and SC6D's positional-encoding map.

A crop is (centre (cu, cv) [full-image px], side S [full-image px], size N [crop px]).  Pixel
centres follow OpenCV: a crop pixel u_c covers the full-image interval whose centre is
u = cu - S/2 + (u_c + 0.5) S / N (so the crop's centre lies at cu), the convention of
:meth:`trocarpose.camera.Camera.cropped` with x0 = cu - S/2 + 0.5 and scale = N / S.

The positional encoding (Cai et al., "SC6D: Symmetry-agnostic and Correspondence-free 6D Object
Pose Estimation", 3DV 2022, §3.1) gives every crop pixel its normalised camera coordinates
((u - cx)/fx, (v - cy)/fy) in the *full* image, so the network knows where in the field of view,
and at what zoom, the crop was taken.

Lens distortion: the network was trained on pinhole images, and a trocar's apparent size is its
depth cue (1 % of size is 1 % of depth, 1.5 mm at 150 mm).  Radial distortion of k1 = -0.2
shrinks the image 5-10 % half-way to the corner, so a crop cut straight from a distorted image
reads 5-10 % too far.  With a distorted camera the crops are therefore *rectified*
(:func:`rectified_crop`): each crop pixel samples the raw image where the lens puts the ray of
that pixel of the ideal (undistorted) camera, so the crop is an exact pinhole view and the
decoded translation, positional encoding and silhouettes all use ``camera.undistorted()``.
Boxes and centres move between the two with :func:`ideal_bbox` and
:meth:`Camera.ideal_pixels` / :meth:`Camera.raw_pixels`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera


@dataclass(frozen=True)
class CropBox:
    """A square crop: centre (cu, cv) and side [full-image px]; ``size`` [crop px] after resizing."""

    cu: float
    cv: float
    side: float
    size: int

    @property
    def scale(self) -> float:
        """Crop pixels per full-image pixel."""
        return self.size / self.side

    @property
    def x0(self) -> float:
        return self.cu - self.side / 2.0 + 0.5

    @property
    def y0(self) -> float:
        return self.cv - self.side / 2.0 + 0.5

    def affine(self) -> np.ndarray:
        """2x3 matrix A with [u_c, v_c] = A @ [u, v, 1] (full-image px -> crop px)."""
        s = self.scale
        return np.array([[s, 0.0, -s * (self.x0 - 0.5) - 0.5], [0.0, s, -s * (self.y0 - 0.5) - 0.5]])

    def to_full(self, uv_crop: np.ndarray) -> np.ndarray:
        """Crop pixels (...,2) -> full-image pixels (...,2)."""
        uv_crop = np.asarray(uv_crop, dtype=float)
        return np.stack([self.x0 + (uv_crop[..., 0] + 0.5) / self.scale - 0.5,
                         self.y0 + (uv_crop[..., 1] + 0.5) / self.scale - 0.5], axis=-1)

    def camera(self, camera: Camera) -> Camera:
        """The pinhole camera of this crop (distortion dropped: crops are small)."""
        return camera.cropped(self.x0, self.y0, self.scale, self.size)


def crop_box_from_bbox(bbox: np.ndarray, size: int, context: float = 2.0, min_side: float = 24.0,
                       center: np.ndarray | None = None) -> CropBox:
    """The crop for a detection box (x, y, w, h) [px]: side = max(context * long side, min_side).

    ``center`` (u, v) overrides the box centre (e.g. a detector's sub-pixel centre estimate).
    """
    x, y, w, h = (float(v) for v in np.asarray(bbox, dtype=float).reshape(4))
    if center is None:
        cu, cv = x + w / 2.0, y + h / 2.0  # BOP/Detection boxes: w = x_max - x_min over pixel indices
    else:
        cu, cv = (float(v) for v in np.asarray(center, dtype=float).reshape(2))
    return CropBox(cu, cv, max(context * max(w, h), min_side), int(size))


def warp_crop(image: np.ndarray, box: CropBox, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Cut and resize the crop (size x size) from an image (H,W[,C]); outside pixels replicate the border.

    Downsampling by more than ~1.4x pre-blurs so small trocars do not alias.
    """
    src = image
    if box.scale < 0.7 and interpolation != cv2.INTER_NEAREST:
        sigma = 0.45 / box.scale
        # Blur only the region the crop needs: a full 1280x960 blur costs ~5 ms.
        r = int(box.side / 2 + 4 * sigma + 2)
        x0, x1 = max(int(box.cu) - r, 0), min(int(box.cu) + r + 1, image.shape[1])
        y0, y1 = max(int(box.cv) - r, 0), min(int(box.cv) + r + 1, image.shape[0])
        if x1 > x0 and y1 > y0:
            sub = cv2.GaussianBlur(image[y0:y1, x0:x1], (0, 0), sigma)
            A = box.affine().copy()
            A[:, 2] += A[:, :2] @ np.array([x0, y0], dtype=float)
            return cv2.warpAffine(sub, A, (box.size, box.size), flags=interpolation,
                                  borderMode=cv2.BORDER_REPLICATE)
    return cv2.warpAffine(src, box.affine(), (box.size, box.size), flags=interpolation,
                          borderMode=cv2.BORDER_REPLICATE)


def ideal_bbox(camera: Camera, bbox: np.ndarray, n_per_side: int = 5) -> np.ndarray:
    """A raw-image box (x, y, w, h) [px] -> the box (x, y, w, h) of its outline in
    ``camera.undistorted()``'s pixels: the extent of ``n_per_side`` points along each edge
    (distortion bends straight edges, so corners alone can miss the extent)."""
    x, y, w, h = (float(v) for v in np.asarray(bbox, dtype=float).reshape(4))
    if not camera.has_distortion:
        return np.array([x, y, w, h])
    s = np.linspace(0.0, 1.0, int(n_per_side))
    edge = np.concatenate([np.stack([x + w * s, np.full_like(s, y)], 1), np.stack([x + w * s, np.full_like(s, y + h)], 1),
                           np.stack([np.full_like(s, x), y + h * s], 1), np.stack([np.full_like(s, x + w), y + h * s], 1)])
    q = camera.ideal_pixels(edge)
    lo, hi = q.min(axis=0), q.max(axis=0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])


def rectified_crop(image: np.ndarray, camera: Camera, box: CropBox, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """The crop (size x size) of ``box`` — given in ``camera.undistorted()``'s pixels — as the
    ideal pinhole camera would see it, sampled from the raw (distorted) image with ``cv2.remap``.

    Equal to :func:`warp_crop` for a camera without distortion.  Downsampling pre-blurs as there.
    """
    if not camera.has_distortion:
        return warp_crop(image, box, interpolation)
    g = np.arange(box.size, dtype=float)
    uu, vv = np.meshgrid(g, g)
    raw = camera.raw_pixels(box.to_full(np.stack([uu, vv], axis=-1))).astype(np.float32)
    src, off = image, np.zeros(2, np.float32)
    if box.scale < 0.7 and interpolation != cv2.INTER_NEAREST:
        # the lens changes the scale by a few % only, so the pinhole crop's blur is the right one
        sigma = 0.45 / box.scale
        lo = np.floor(raw.reshape(-1, 2).min(axis=0) - 4 * sigma - 2).astype(int)
        hi = np.ceil(raw.reshape(-1, 2).max(axis=0) + 4 * sigma + 2).astype(int)
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0] + 1, image.shape[1]), min(hi[1] + 1, image.shape[0])
        if x1 > x0 and y1 > y0:
            src = cv2.GaussianBlur(image[y0:y1, x0:x1], (0, 0), sigma)
            off = np.array([x0, y0], np.float32)
    return cv2.remap(src, raw[..., 0] - off[0], raw[..., 1] - off[1], interpolation, borderMode=cv2.BORDER_REPLICATE)


def normalized_coords(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates (x/z, y/z) (...,2) of full-image pixels (...,2)."""
    uv = np.asarray(uv, dtype=float)
    shp = uv.shape
    xy = camera.unproject(uv.reshape(-1, 2), 1.0)[:, :2]
    return xy.reshape(shp)


def positional_encoding(camera: Camera, box: CropBox) -> np.ndarray:
    """SC6D positional encoding (2, N, N) float32: normalised camera coordinates of each crop pixel."""
    n = box.size
    g = np.arange(n, dtype=float)
    uu, vv = np.meshgrid(g, g)
    full = box.to_full(np.stack([uu, vv], axis=-1))
    if camera.has_distortion:
        xy = normalized_coords(camera, full)
    else:  # separable, no per-pixel solve needed
        y = (full[..., 1] - camera.cy) / camera.fy
        x = (full[..., 0] - camera.cx - camera.K[0, 1] * y) / camera.fx
        xy = np.stack([x, y], axis=-1)
    return np.ascontiguousarray(xy.transpose(2, 0, 1), dtype=np.float32)


def ray_direction(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Unit viewing ray (...,3) through full-image pixels (...,2) (lens distortion removed)."""
    xy = normalized_coords(camera, np.asarray(uv, dtype=float))
    d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)

"""Pinhole camera with OpenCV distortion: intrinsics K, distortion coefficients, image size."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import TrocarposeError

# cv2.undistortPoints: iterate until converged (its default stops after 5 fixed-point steps)
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def undistort_points(uv: np.ndarray, K: np.ndarray, dist: np.ndarray, P: np.ndarray | None = None) -> np.ndarray:
    """Undistorted points (N,2) of pixels uv (N,2), iterated to convergence (UNDISTORT_CRITERIA):
    normalised coordinates, or pixels of the camera P (3,3) when given.

    OpenCV 4 names the variant with a stopping criterion ``undistortPointsIter``; OpenCV 5 folds it
    into ``undistortPoints`` (Bradski, "The OpenCV Library", the calib3d reference).
    """
    pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    it = getattr(cv2, "undistortPointsIter", None)
    if it is not None:
        out = it(pts, K, dist, None, P, UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(pts, K, dist, None, None, P, UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)

# Lengths of an OpenCV distortion vector (none; k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]).
DIST_SIZES = (0, 4, 5, 8, 12, 14)


@dataclass
class Camera:
    """A calibrated camera.

    K: (3,3) intrinsics [px]; dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]);
    width, height: the image size [px] these intrinsics belong to.
    """

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        if K.size != 9:
            raise TrocarposeError(f"camera matrix K must be 3x3, got shape {K.shape}")
        self.K = K.reshape(3, 3)
        self.dist = np.asarray(self.dist if self.dist is not None else np.zeros(5), dtype=float).ravel()
        self.width, self.height = int(self.width), int(self.height)
        if not np.all(np.isfinite(self.K)) or not np.all(np.isfinite(self.dist)):
            raise TrocarposeError("camera intrinsics contain NaN or inf")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise TrocarposeError(f"camera focal lengths must be positive, got fx={self.K[0, 0]}, fy={self.K[1, 1]}")
        # Any other layout (a transposed K, a homogeneous scale, a stray K[1][0]) would be used as if
        # it were this one and give silently wrong rays.
        if abs(self.K[1, 0]) > 1e-6 * self.K[1, 1] or np.abs(self.K[2] - [0.0, 0.0, 1.0]).max() > 1e-6:
            raise TrocarposeError("camera matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got "
                                  f"{np.round(self.K, 6).tolist()}")
        if self.width <= 0 or self.height <= 0:
            raise TrocarposeError(f"camera image size must be positive, got {self.width}x{self.height}")
        if self.dist.size not in DIST_SIZES:
            raise TrocarposeError(f"'distortion' has {self.dist.size} coefficients (OpenCV's model takes "
                                  f"{', '.join(map(str, DIST_SIZES[1:-1]))} or {DIST_SIZES[-1]})")

    # -- convenience -----------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(np.abs(self.dist) > 0))

    @classmethod
    def default(cls, width: int = 1280, height: int = 960, f: float = 1075.0) -> "Camera":
        """A camera like the public Colibri5 dataset's: 1280x960, f ≈ 1075 px, centred principal point."""
        s = width / 1280.0
        K = np.array([[f * s, 0.0, (width - 1) / 2.0], [0.0, f * s, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, width=width, height=height)

    def check_image(self, image: np.ndarray, name: str = "image") -> None:
        """Raise a clear error when an image's size differs from the calibrated size, or when the
        intrinsics were edited to non-finite values after the camera was made (a dataclass can
        be; the constructor's checks would not see it, and every ray would be NaN)."""
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.dist))):
            raise TrocarposeError(f"{name}: the camera's intrinsics contain NaN or inf")
        h, w = image.shape[:2]
        if (w, h) != (self.width, self.height):
            raise TrocarposeError(
                f"{name}: image is {w}x{h} but the camera was calibrated for {self.width}x{self.height}"
            )

    # -- geometry --------------------------------------------------------------------------
    def project(self, points_cam: np.ndarray, distort: bool = True) -> np.ndarray:
        """Project camera-frame points (N,3) [mm] to pixels (N,2).

        A point with z <= 0 (on or behind the camera's plane) has no pixel: its row is NaN.  The
        pinhole formula would put it at the mirrored pixel, a plausible and wrong answer."""
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        behind = ~(p[:, 2] > 0)
        if distort and self.has_distortion:
            # cv2.projectPoints reads fx, fy, cx, cy only: the skew is added by hand, as the pinhole
            # branch does (u = fx x_d + s y_d + cx).
            uv, _ = cv2.projectPoints(np.where(behind[:, None], [0.0, 0.0, 1.0], p), np.zeros(3), np.zeros(3),
                                      self._K_no_skew(), self.dist)
            uv = uv.reshape(-1, 2)
            uv[:, 0] += self.K[0, 1] * (uv[:, 1] - self.cy) / self.fy
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (p[:, :2] / p[:, 2:3]) @ self.K[:2, :2].T + self.K[:2, 2]
        uv[behind] = np.nan
        return uv

    def unproject(self, uv: np.ndarray, depth: np.ndarray | float = 1.0, undistort: bool = True) -> np.ndarray:
        """Back-project pixels (N,2) at depth z [mm] (scalar or (N,)) to camera-frame points (N,3)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        if undistort and self.has_distortion:
            # OpenCV's default 5 fixed-point iterations leave pixels of error on strong lenses
            # (k1 = -0.2, k2 = 0: up to 5 px in the corners), so iterate to convergence
            # cv2.undistortPoints ignores the skew too: taken out of the pixels first
            u0 = uv[:, 0] - self.K[0, 1] * (uv[:, 1] - self.cy) / self.fy
            xy = undistort_points(np.column_stack([u0, uv[:, 1]]), self._K_no_skew(), self.dist)
        else:
            xy = (uv - self.K[:2, 2]) / np.array([self.fx, self.fy])
            xy[:, 0] -= self.K[0, 1] * xy[:, 1] / self.fx
        z = np.broadcast_to(np.asarray(depth, dtype=float), (len(uv),))
        return np.column_stack([xy * z[:, None], z])

    def _K_no_skew(self) -> np.ndarray:
        K = self.K.copy()
        K[0, 1] = 0.0
        return K

    def intrinsics_problem(self) -> str | None:
        """Why K cannot be a calibration of this image size, or None (a check on files: crop cameras
        made in code may have a principal point outside)."""
        # A calibrated principal point off the image means intrinsics of another resolution (or a
        # typo): poses would come out silently skewed.
        if not (0.0 <= self.cx <= self.width and 0.0 <= self.cy <= self.height):
            return (f"principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                    f"{self.width}x{self.height} image (intrinsics of another resolution?)")
        # Focal lengths far outside any lens on this sensor (a value in mm or m, a digit lost) or
        # pixels 50x taller than wide would give poses that look fine and are not.
        side = max(self.width, self.height)
        if not (0.05 * side <= min(self.fx, self.fy) and max(self.fx, self.fy) <= 1000.0 * side):
            return (f"focal lengths fx={self.fx:g}, fy={self.fy:g} px are implausible for a "
                    f"{self.width}x{self.height} image (expected {0.05 * side:g}-{1000 * side:g} px; in mm?)")
        if not 1.0 / 3.0 <= self.fx / self.fy <= 3.0:
            return (f"fx={self.fx:g} and fy={self.fy:g} px differ {self.fx / self.fy:.3g}x; pixels "
                    "are not that far from square (a swapped or mistyped entry?)")
        if abs(self.K[0, 1]) > 0.05 * self.fx:  # calibrations give 0 or a fraction of a pixel
            return f"skew K[0][1] = {self.K[0, 1]:g} px is implausible (fx = {self.fx:g}); expected about 0"
        return None

    def _border_pixels(self) -> np.ndarray:
        """(36,2) pixels along the image border, 9 per side, where a lens model is checked."""
        t = np.linspace(0.0, 1.0, 9)
        w, h = self.width - 1.0, self.height - 1.0
        return np.concatenate([np.c_[t * w, 0 * t], np.c_[t * w, 0 * t + h], np.c_[0 * t, t * h], np.c_[0 * t + w, t * h]])

    def distortion_problem(self) -> str | None:
        """Why the distortion coefficients cannot be a lens of this image, or None.

        Checked on the border pixels: undistorting them must converge (project them back to within
        0.5 px), and their undistorted distance from the principal point must lie within 1/3-3x of
        the distorted one.  Real lenses of the OpenCV model (not fisheye) stay well inside; a
        coefficient typed in the wrong unit or slot does not."""
        if not self.has_distortion:
            return None
        uv = self._border_pixels()
        xy = undistort_points(uv, self.K, self.dist)
        back, _ = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), self.K, self.dist)
        if not np.all(np.isfinite(back)) or np.abs(back.reshape(-1, 2) - uv).max() > 0.5:
            return "undistorting the image border does not converge"
        r_d = np.hypot((uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy)
        r_u = np.hypot(*xy.T)
        ok = r_d > 0.05
        ratio = r_u[ok] / r_d[ok]
        if ratio.size and (ratio.min() < 1.0 / 3.0 or ratio.max() > 3.0):
            return (f"it would move the image border by a factor {ratio.min():.3g}-{ratio.max():.3g} "
                    "from the principal point")
        return None

    def intrinsics_notes(self) -> list[str]:
        """Doubts about a calibration that :meth:`intrinsics_problem` and :meth:`distortion_problem`
        let pass, one line each: a principal point far from the image centre (real calibrations
        put it within a few per cent; intrinsics of another resolution with the size edited put it
        at a quarter), and a lens model that squeezes the image border (the radial derivative of
        the distortion there, dr_d/dr_u, below 0.4: rectification stretches each pixel there more
        than 2.5x, and poses of trocars near the corners come out tens of mm off; a near-limit fit
        of k1 alone gives 0.19, a strong real barrel lens 0.6)."""
        notes = []
        ox, oy = (self.cx - self.width / 2.0) / self.width, (self.cy - self.height / 2.0) / self.height
        if max(abs(ox), abs(oy)) > 0.15:
            notes.append(f"the principal point ({self.cx:g}, {self.cy:g}) is {100 * ox:+.0f} % / {100 * oy:+.0f} % "
                         f"of the {self.width}x{self.height} image from its centre: intrinsics of another "
                         "resolution? (fine for a cropped sensor window)")
        if self.has_distortion and self.distortion_problem() is None:
            xy = undistort_points(self._border_pixels(), self.K, self.dist)
            r = np.hypot(*xy.T)
            ok = r > 0.05
            if np.any(ok):
                eps = 1e-4
                pts = np.c_[xy[ok], np.ones(int(ok.sum()))]
                a, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
                b, _ = cv2.projectPoints(pts * [1 + eps, 1 + eps, 1], np.zeros(3), np.zeros(3), self.K, self.dist)
                step = np.hypot(*((b - a).reshape(-1, 2) / [self.fx, self.fy]).T)
                gain = float((step / (eps * r[ok])).min())
                if gain < 0.4:
                    notes.append(f"the lens model squeezes the image border {1 / max(gain, 1e-9):.1f}x (radial "
                                 f"derivative {gain:.2f}): it is near the model's limit there, and poses of "
                                 "trocars near the corners are unreliable (recalibrate with views that fill the corners?)")
        return notes

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """Remove lens distortion; the result uses the same K with zero distortion."""
        if not self.has_distortion:
            return image
        return cv2.undistort(image, self.K, self.dist)

    def undistorted(self) -> "Camera":
        """This camera without distortion (the model that :meth:`undistort_image` produces)."""
        return Camera(K=self.K.copy(), width=self.width, height=self.height, dist=np.zeros(5))

    def ideal_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (...,2) of the image as captured -> pixels (...,2) of :meth:`undistorted`:
        K [x, y, 1]^T, (x, y) the undistorted normalised coordinates (``cv2.undistortPoints``
        with P = K).  The identity without distortion."""
        uv = np.asarray(uv, dtype=float)
        if not self.has_distortion:
            return uv
        xy = self.unproject(uv.reshape(-1, 2), 1.0)[:, :2]
        return (xy @ self.K[:2, :2].T + self.K[:2, 2]).reshape(uv.shape)

    def raw_pixels(self, uv_ideal: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`ideal_pixels`: pixels (...,2) of :meth:`undistorted` -> pixels (...,2)
        of the image as captured (OpenCV's distortion model, ``cv2.projectPoints``)."""
        uv = np.asarray(uv_ideal, dtype=float)
        if not self.has_distortion:
            return uv
        return self.project(self.undistorted().unproject(uv.reshape(-1, 2), 1.0)).reshape(uv.shape)

    def lens_canvas(self, margin: int = 2) -> tuple[np.ndarray, tuple[int, int, int, int], np.ndarray]:
        """A pinhole canvas that covers everything this camera's lens sees, and the lens map onto it.

        A barrel lens sees past the frame of the undistorted camera (tens of pixels at the
        corners), so a pinhole render of only that frame leaves the captured image's border empty.
        Returns (K_canvas (3,3): K shifted by the left/top pad, pad (left, top, right, bottom) [px]
        around this camera's frame, map (H,W,2) float32: for each captured pixel, the canvas pixel
        it shows, for ``cv2.remap(canvas, map[..., 0], map[..., 1], ...)``).  Without distortion:
        (K, no pad, the identity map).
        """
        uu, vv = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        src = self.ideal_pixels(np.stack([uu, vv], axis=-1))
        if not self.has_distortion:
            return self.K.copy(), (0, 0, 0, 0), src.astype(np.float32)
        lo, hi = src.reshape(-1, 2).min(axis=0), src.reshape(-1, 2).max(axis=0)
        left, top = (max(0, int(np.ceil(-v)) + margin) for v in lo)
        right = max(0, int(np.ceil(hi[0] - (self.width - 1))) + margin)
        bottom = max(0, int(np.ceil(hi[1] - (self.height - 1))) + margin)
        K = self.K.copy()
        K[0, 2] += left
        K[1, 2] += top
        return K, (left, top, right, bottom), (src + np.array([left, top])).astype(np.float32)

    def scaled(self, width: int, height: int) -> "Camera":
        """Intrinsics for the same camera with images resized to width x height.

        Uses the pixel-centre convention: u' + 0.5 = s (u + 0.5).
        """
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Camera(K=K, width=width, height=height, dist=self.dist.copy())

    def cropped(self, x0: float, y0: float, scale: float, size: int) -> "Camera":
        """The pinhole camera of a square crop: pixels (x0, y0) .. resized by ``scale`` to size x size.

        A crop pixel u_c relates to the full image by u = x0 + (u_c + 0.5) / scale - 0.5.
        """
        K = self.K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[0, 1] *= scale
        K[0, 2] = (K[0, 2] - x0 + 0.5) * scale - 0.5
        K[1, 2] = (K[1, 2] - y0 + 0.5) * scale - 0.5
        return Camera(K=K, width=size, height=size, dist=np.zeros(5))

"""Test doubles for the *models* (not for the tracker under test): a blob detector that really
looks at the image, and a pose estimator that back-projects the blob centre at a fixed depth.

The tracker, SORT, Kalman filter, ROI search, JSON stream and CLI code stay the real thing.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from trocarpose.camera import Camera
from trocarpose.types import Detection, TrocarPose

W, H = 320, 240


def small_camera() -> Camera:
    return Camera(K=np.array([[300.0, 0, (W - 1) / 2], [0, 300.0, (H - 1) / 2], [0, 0, 1]]), width=W, height=H)


def draw_frame(centers, radius=8, rng=None) -> np.ndarray:
    """A bright textured frame with a dark disc ("trocar") at each centre (u, v).  The background
    is a faint ramp (195-204), so that a frame without discs is a picture, not a blank frame."""
    img = np.repeat((195 + np.arange(W) * 10 // W).astype(np.uint8)[None, :, None], 3, axis=2).repeat(H, axis=0)
    if rng is not None:
        img = np.clip(img.astype(int) + rng.integers(-10, 11, img.shape), 0, 255).astype(np.uint8)
    for c in centers:
        cv2.circle(img, (int(round(c[0])), int(round(c[1]))), radius, (40, 50, 60), -1, cv2.LINE_AA)
    return img


class BlobDetector:
    """Dark blobs -> detections; records the size of every image it was given."""

    config = {"input_scale": 0.5, "input_multiple": 16}

    def __init__(self):
        self.calls = []

    def detect(self, image, threshold=None):
        self.calls.append(image.shape[:2])
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        n, _, stats, cents = cv2.connectedComponentsWithStats((gray < 120).astype(np.uint8))
        dets = []
        for i in range(1, n):
            x, y, w, h, area = stats[i]
            if area >= 20:
                dets.append(Detection(bbox=[x, y, w, h], score=0.9, center_px=cents[i]))
        return dets


@dataclass
class Call:
    n: int
    prior_axes: list | None
    knn: int | None


class DepthPose:
    """Position = blob centre back-projected at ``depth`` mm; axis = ``axis`` (+ optional noise).
    ``override`` maps a call number to (score, position offset) to fake low confidence or jumps."""

    def __init__(self, depth=100.0, axis=(0.0, -0.5, -1.0), noise_deg=0.0, seed=0):
        self.depth, self.axis, self.noise = depth, np.asarray(axis, float) / np.linalg.norm(axis), noise_deg
        self.rng = np.random.default_rng(seed)
        self.calls: list[Call] = []
        self.override: dict = {}
        # a full search (no prior) may find another mode: axis_full with codebook similarity sim_full
        self.axis_full, self.sim_full, self.sim_knn = None, 0.9, 0.9

    def estimate(self, image, camera, detections, prior_axes=None, knn=None, refine=True, prior_sigma_deg=None):
        self.calls.append(Call(len(detections), None if prior_axes is None else list(prior_axes), knn))
        score, offset = self.override.get(len(self.calls) - 1, (0.9, np.zeros(3)))
        out = []
        for i, d in enumerate(detections):
            p = camera.unproject(d.center_px[None], self.depth)[0] + offset
            full = prior_axes is None or prior_axes[i] is None
            a = self.axis_full if full and self.axis_full is not None else self.axis
            a = a + self.rng.normal(0, np.radians(self.noise), 3)
            out.append(TrocarPose(position_mm=p, axis=a, score=score, axis_uncertainty_deg=2.0, detection=d,
                                  extras={"similarity": self.sim_full if full else self.sim_knn}))
        return out


def test_doubles_see_the_discs():
    img = draw_frame([(100, 100), (200, 150)])
    dets = BlobDetector().detect(img)
    assert len(dets) == 2
    poses = DepthPose().estimate(img, small_camera(), dets)
    assert all(abs(p.position_mm[2] - 100.0) < 1e-9 for p in poses)

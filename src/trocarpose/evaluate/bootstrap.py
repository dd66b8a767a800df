"""Confidence intervals for evaluation figures: a bootstrap over images.

An axis-error mean over a few hundred trocars moves by tenths of a degree when a handful of
ambiguous trocars flip to their mirrored tilt, so a figure without its interval invites choosing
models on noise.  Trocars in one image share its background, lighting and camera distance, so the
resampling unit is the image (the cluster bootstrap), not the trocar.

Every figure reported here is a ratio of per-image sums, sum_i num_i / sum_i den_i (a mean over
the matched trocars: num = the image's error sum, den = its matched count; a recall: num = its true
positives, den = its counted ground truth), so one resampling scheme serves all of them: draw the
images with replacement (multinomial weights) and take the percentile interval of the ratio
(Efron & Tibshirani, "An Introduction to the Bootstrap", 1993, ch. 13).
"""

from __future__ import annotations

import numpy as np

from .metrics import finite_pose_rows

N_RESAMPLES = 2000
LEVEL = 0.95


def resample_weights(n_images: int, n_resamples: int = N_RESAMPLES, seed: int = 0) -> np.ndarray:
    """Bootstrap multiplicities (n_resamples, n_images), float: how often each image is drawn when
    n_images images are drawn with replacement (each row sums to n_images).  Deterministic in ``seed``;
    float so that every figure's matrix product uses them as they are."""
    if n_images < 1:
        return np.zeros((n_resamples, 0))
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_images, np.full(n_images, 1.0 / n_images), size=n_resamples).astype(float)


def ratio_ci(num: np.ndarray, den: np.ndarray, weights: np.ndarray, level: float = LEVEL) -> list[float] | None:
    """Percentile interval [lo, hi] of sum(w num) / sum(w den) over the bootstrap weights.

    num, den: (N,) per-image sums; weights: (B, N) from :func:`resample_weights`.  Resamples whose
    denominator is 0 (no matched trocar drawn) are left out; None when fewer than half remain or
    the data are empty.
    """
    num = np.asarray(num, float).reshape(-1)
    den = np.asarray(den, float).reshape(-1)
    if num.size == 0 or den.sum() <= 0:
        return None
    w = np.asarray(weights)
    d = w @ den
    ok = d > 0
    if ok.sum() < 0.5 * len(d):
        return None
    r = (w[ok] @ num) / d[ok]
    a = 0.5 * (1.0 - level)
    lo, hi = np.quantile(r, [a, 1.0 - a])
    return [float(lo), float(hi)]


def per_image_sums(image_index: np.ndarray, values: np.ndarray, n_images: int) -> np.ndarray:
    """Sum of per-trocar ``values`` (M,) within each image: (n_images,); image_index (M,) int in [0, n_images)."""
    return np.bincount(np.asarray(image_index, int), weights=np.asarray(values, float), minlength=n_images)


def pose_figure_values(axis_deg: np.ndarray, t_signed: np.ndarray) -> dict[str, np.ndarray]:
    """The per-trocar quantities whose means are the reported pose figures (M,) each: axis error [deg],
    the < 5° / < 10° indicators, |x|, |y|, |z| [mm] and the Euclidean error [mm]."""
    a = np.asarray(axis_deg, float).reshape(-1)
    t = np.asarray(t_signed, float).reshape(-1, 3)
    return {"axis_mean_deg": a, "acc_lt_5deg": (a < 5.0).astype(float), "acc_lt_10deg": (a < 10.0).astype(float),
            "x_abs_mean_mm": np.abs(t[:, 0]), "y_abs_mean_mm": np.abs(t[:, 1]), "z_abs_mean_mm": np.abs(t[:, 2]),
            "euclid_mean_mm": np.linalg.norm(t, axis=1)}


def evaluation_cis(n_images: int, gt_per_image: np.ndarray, pred_per_image: np.ndarray, tp_per_image: np.ndarray,
                   image_of_match: np.ndarray, axis_deg: np.ndarray | None, t_signed: np.ndarray | None,
                   n_resamples: int = N_RESAMPLES, level: float = LEVEL, seed: int = 0) -> dict:
    """95 % intervals (image bootstrap) of an evaluation's figures.

    gt/pred/tp_per_image: (n_images,) counted ground truth, predictions, true positives;
    image_of_match (M,): the image of each matched trocar, with its axis error (M,) [deg] and
    signed translation error (M,3) [mm] (None: detection only).  Returns {"level", "n_resamples",
    "unit": "image", "detection_recall": [lo, hi], "detection_precision": ..., and per pose figure}.
    """
    w = resample_weights(n_images, n_resamples, seed)
    out: dict = {"level": level, "n_resamples": n_resamples, "unit": "image",
                 "detection_recall": ratio_ci(tp_per_image, gt_per_image, w, level),
                 "detection_precision": ratio_ci(tp_per_image, pred_per_image, w, level)}
    if axis_deg is not None and t_signed is not None:
        a = np.asarray(axis_deg, float).reshape(-1)
        t = np.asarray(t_signed, float).reshape(-1, 3)
        ok = finite_pose_rows(a, t)  # the rows compute_metrics uses
        img = np.asarray(image_of_match, int).reshape(-1)[ok]
        den = per_image_sums(img, np.ones(len(img)), n_images)
        for k, v in pose_figure_values(a[ok], t[ok]).items():
            out[k] = ratio_ci(per_image_sums(img, v, n_images), den, w, level)
    return out

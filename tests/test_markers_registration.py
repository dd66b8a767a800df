"""Horn's absolute orientation against scipy/Kabsch, MAD outlier rejection, fiducial registration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose.errors import TrocarposeError
from trocarpose.markers.horn import horn_absolute_orientation, mad_inliers, register_fiducials


def _kabsch(A, B):
    """Independent reference: SVD solution (Arun, Huang & Blostein 1987 / Umeyama 1991)."""
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


@pytest.mark.parametrize("seed", range(5))
def test_horn_matches_scipy_and_kabsch_on_noiseless_data(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(0, 20, (9, 3))
    R_true = Rotation.random(random_state=seed).as_matrix()
    t_true = rng.uniform(-100, 100, 3)
    B = A @ R_true.T + t_true
    R, t, s = horn_absolute_orientation(A, B)
    R_scipy, _ = Rotation.align_vectors(B - B.mean(0), A - A.mean(0))
    np.testing.assert_allclose(R, R_scipy.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(R, _kabsch(A, B), atol=1e-9)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    assert s == 1.0


def test_horn_scale_and_noisy_agreement():
    rng = np.random.default_rng(7)
    A = rng.normal(0, 15, (12, 3))
    R_true = Rotation.from_euler("xyz", [30, -50, 120], degrees=True).as_matrix()
    B = 1.7 * A @ R_true.T + [5, -3, 40]
    R, t, s = horn_absolute_orientation(A, B, with_scale=True)
    np.testing.assert_allclose(s, 1.7, rtol=1e-12)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, [5, -3, 40], atol=1e-9)
    # With noise the least-squares rotation is still the SVD one.
    Bn = A @ R_true.T + rng.normal(0, 0.3, A.shape)
    R, _, _ = horn_absolute_orientation(A, Bn)
    np.testing.assert_allclose(R, _kabsch(A, Bn), atol=1e-9)


def test_horn_rejects_degenerate_input():
    with pytest.raises(TrocarposeError, match="at least 3"):
        horn_absolute_orientation(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(TrocarposeError, match="collinear"):
        horn_absolute_orientation(line, line)


def test_mad_rejects_gross_outliers_and_threshold_matters():
    rng = np.random.default_rng(1)
    P = rng.normal([10, 20, 30], 0.1, (20, 3))
    P[3] += [5, 0, 0]
    P[11] += [0, -2, 1]
    m = mad_inliers(P, 3.5)
    assert not m[3] and not m[11]
    assert m.sum() >= 16
    # A point 3σ out is kept at 3.5, rejected at 2.5 (the paper's camera threshold).
    Q = np.vstack([rng.normal(0, 1, (200, 3)), [[3.0, 0, 0]]])
    assert mad_inliers(Q, 3.5)[-1] and not mad_inliers(Q, 2.5)[-1]


def test_register_fiducials_with_outliers_and_handedness():
    rng = np.random.default_rng(2)
    F = rng.uniform(-15, 15, (9, 3)) + [0, 0, 30]
    R_true = Rotation.random(random_state=3).as_matrix()
    t_true = np.array([100.0, -40.0, 250.0])
    src, tgt = {}, {}
    for k, p in enumerate(F):
        rows_s = p + rng.normal(0, 0.1, (7, 3))
        rows_t = p @ R_true.T + t_true + rng.normal(0, 0.1, (7, 3))
        rows_s[0] += [8, -4, 3]  # gross outliers, one per id in each frame
        rows_t[1] += [0, 12, 0]
        src[k], tgt[k] = rows_s, rows_t
    reg = register_fiducials(src, tgt)
    assert reg.outliers >= 18 and reg.inliers >= 9 * 12 - 10
    mapped = reg.apply(F)
    assert np.max(np.linalg.norm(mapped - (F @ R_true.T + t_true), axis=1)) < 0.2
    assert reg.fre_mm < 0.2
    d = reg.to_dict()
    assert set(d) >= {"T", "scale", "fre_mm", "inliers", "outliers"}
    # A left-handed source (z flipped) registers once flipped back; T includes the reflection.
    flipped = {k: v * [1, 1, -1] for k, v in src.items()}
    reg2 = register_fiducials(flipped, tgt, flip_source_z=True)
    np.testing.assert_allclose(reg2.apply(F * [1, 1, -1]), F @ R_true.T + t_true, atol=0.2)
    assert np.linalg.det(reg2.T[:3, :3]) < 0


def test_register_needs_three_common_ids():
    a = {0: np.zeros((1, 3)), 1: np.ones((1, 3)), 5: np.eye(3)[:1]}
    b = {0: np.zeros((1, 3)), 1: np.ones((1, 3)), 7: np.eye(3)[:1]}
    with pytest.raises(TrocarposeError, match="at least 3 fiducial ids"):
        register_fiducials(a, b)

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


def _fiducial_rows(seed, k, off_mm=0.0, rows=7):
    """k fiducials measured ``rows`` times in a camera and a tracker frame, as `markers simulate`
    makes them (camera noise 0.08/0.08/0.2 mm, pointer 0.15 mm, ~10 % gross outliers of 3-15 mm),
    fiducial 0's tracker rows all moved ``off_mm`` in a random direction (a mis-touched point)."""
    rng = np.random.default_rng(seed)
    F = np.column_stack([rng.uniform(-12, 12, k), rng.uniform(-9, 9, k), rng.uniform(22, 45, k)])
    R, t = Rotation.random(random_state=seed).as_matrix(), rng.uniform(-150, 150, 3)
    v = rng.normal(size=3)
    src, tgt = {}, {}
    for i, p in enumerate(F):
        for out, q, noise in ((src, p, np.array([0.08, 0.08, 0.2])), (tgt, R @ p + t, np.full(3, 0.15))):
            X = q + rng.normal(0, 1, (rows, 3)) * noise
            n_out = min(rng.binomial(rows, 0.1), (rows - 1) // 2)
            d = rng.normal(size=(n_out, 3))
            X[:n_out] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(3, 15, (n_out, 1))
            out[i] = X
    tgt[0] = tgt[0] + off_mm * v / np.linalg.norm(v)
    return src, tgt


def test_one_bad_fiducial_among_few_is_found_by_the_fit_without_it():
    """One fiducial 10 mm off among 6 is in every other leave-one-out fit: its own leave-one-out
    error did not stand out (under 4x the median), so it went unwarned with an FRE of 3 mm.  The
    fit without it falls to the noise while leaving out any other keeps it at ~3 mm."""
    reg = register_fiducials(*_fiducial_rows(5, 6, off_mm=10.0))
    assert reg.fre_mm > 2.0
    assert reg.loo_mm[0] < 4 * np.median(reg.loo_mm)  # why the old test missed it
    assert reg.loo_fre_mm[0] < 0.3 and np.all(reg.loo_fre_mm[1:] > 2.0)
    assert reg.suspect_fiducials() == [0]
    d = reg.to_dict()
    assert len(d["leave_one_out_fre_mm"]) == 6 and d["leave_one_out_fre_mm"][0] < 0.3


@pytest.mark.parametrize("k", range(4, 13))
def test_clean_fiducials_raise_no_suspect_and_a_bad_one_is_named(k):
    """Simulator noise (outliers included, as MAD leaves them) on 10 seeds: never a false
    suspect; one fiducial 10 mm or 3 mm off is found from 5 fiducials on, and with 4 (whose
    leave-one-out fits keep 3 degrees of freedom for the noise) a 10-mm one mostly; never a
    wrong one."""
    for seed in range(10):
        assert register_fiducials(*_fiducial_rows(seed, k)).suspect_fiducials() == [], seed
    found = {off: [register_fiducials(*_fiducial_rows(seed, k, off)).suspect_fiducials() for seed in range(10)]
             for off in (10.0, 3.0)}
    for off, lists in found.items():
        assert all(s in ([], [0]) for s in lists), (off, lists)  # never the wrong fiducial
    hits = {off: sum(s == [0] for s in lists) for off, lists in found.items()}
    assert hits[10.0] >= (8 if k == 4 else 10), hits
    if k >= 5:
        assert hits[3.0] >= 9, hits


def test_three_fiducials_single_out_none_and_say_so():
    """With 3 fiducials the other 2 fix no rotation: no per-fiducial check, though the FRE of the
    three side lengths still shows a bad one; `register` says how little it can tell."""
    from trocarpose.markers.cli import suspect_lines

    reg = register_fiducials(*_fiducial_rows(1, 3, off_mm=10.0))
    assert reg.loo_mm is None and reg.loo_fre_mm is None and reg.suspect_fiducials() == []
    assert reg.fre_mm > 1.0  # a rigid 3-point fit is not exact: the side lengths disagree
    assert suspect_lines(reg) == ["note: with 3 fiducials a wrong one cannot be singled out (only the FRE shows "
                                  "that one is off); measure 5 or more"]
    four = register_fiducials(*_fiducial_rows(1, 4))
    assert suspect_lines(four)[0].startswith("note: with 4 fiducials only a grossly wrong one")
    assert suspect_lines(register_fiducials(*_fiducial_rows(1, 9))) == []

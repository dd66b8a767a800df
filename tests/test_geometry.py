"""Geometry core against independent implementations (scipy, OpenCV)."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose import geometry as g

RNG = np.random.default_rng(0)


def random_R(n):
    return Rotation.random(n, random_state=1).as_matrix()


def test_rvec_roundtrip_matches_opencv():
    rv = RNG.normal(size=(50, 3)) * RNG.uniform(0, 3, size=(50, 1))
    rv[0] = 0.0
    rv[1] = [np.pi, 0, 0]  # exactly pi: the hard case for the inverse
    R = g.rvec_to_R(rv)
    for i in range(len(rv)):
        R_cv, _ = cv2.Rodrigues(rv[i])
        np.testing.assert_allclose(R[i], R_cv, atol=1e-12)
        back = g.R_to_rvec(R[i])
        np.testing.assert_allclose(g.rvec_to_R(back), R[i], atol=1e-12)
        rv_cv, _ = cv2.Rodrigues(R[i])
        np.testing.assert_allclose(g.rvec_to_R(rv_cv.ravel()), R[i], atol=1e-9)


def test_quaternion_matches_scipy():
    R = random_R(100)
    q = g.R_to_quat(R)
    q_sp = Rotation.from_matrix(R).as_quat()
    q_sp[q_sp[:, 3] < 0] *= -1
    np.testing.assert_allclose(q, q_sp, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_R(q), R, atol=1e-12)


def test_transform_compose_invert_batch():
    R = random_R(10)
    t = RNG.normal(size=(10, 3)) * 100
    T = g.Rt_to_T(R, t)
    I = g.compose(T, g.invert(T))
    np.testing.assert_allclose(I, np.broadcast_to(np.eye(4), I.shape), atol=1e-12)
    R2, t2 = g.T_to_Rt(T)
    np.testing.assert_allclose(R2, R)
    np.testing.assert_allclose(t2, t)
    p = RNG.normal(size=(7, 3))
    np.testing.assert_allclose(g.transform_points(T[0], p), Rotation.from_matrix(R[0]).apply(p) + t[0], atol=1e-12)


def test_project_to_so3():
    R = random_R(5)
    noisy = R + RNG.normal(scale=1e-3, size=R.shape)
    P = g.project_to_SO3(noisy)
    np.testing.assert_allclose(P @ np.swapaxes(P, -1, -2), np.broadcast_to(np.eye(3), P.shape), atol=1e-12)
    assert np.all(np.linalg.det(P) > 0)
    assert np.abs(P - R).max() < 5e-3


def test_axis_roundtrip_and_canonical_rotation():
    axes = g.fibonacci_sphere(500)
    axes = np.vstack([axes, [[0, 0, 1.0], [0, 0, -1.0], [1e-9, 0, -1.0]]])
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    R = g.R_from_axis(axes)
    np.testing.assert_allclose(g.axis_from_R(R), axes, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # Minimal rotation: angle equals the angle between e_z and the axis (scipy as oracle).
    ang = np.degrees(Rotation.from_matrix(R[:-3]).magnitude())
    np.testing.assert_allclose(ang, g.angle_between_deg(axes[:-3], [0, 0, 1]), atol=1e-6)
    pose = g.Pose5D.from_Rt(random_R(1)[0], [1, 2, 3])
    R5, t5 = pose.to_Rt()
    np.testing.assert_allclose(R5[:, 2], pose.axis, atol=1e-12)
    np.testing.assert_allclose(t5, [1, 2, 3])


def test_errors_symmetry_aware_and_stable():
    R = random_R(50)
    spin = Rotation.from_rotvec(np.outer(RNG.uniform(-np.pi, np.pi, 50), [0, 0, 1])).as_matrix()
    # Rotating about the model z-axis is unobservable: zero axis error.
    np.testing.assert_allclose(g.axis_error_deg(R, R @ spin), 0.0, atol=1e-6)
    # Against scipy's rotation magnitude for a small tilt about x.
    for deg in [1e-6, 1e-3, 0.5, 3.0, 90.0, 179.0]:
        tilt = Rotation.from_euler("x", deg, degrees=True).as_matrix()
        np.testing.assert_allclose(g.axis_error_deg(R, R @ tilt), deg, rtol=1e-6, atol=1e-9)
    D = Rotation.from_rotvec(RNG.normal(size=(50, 3))).as_matrix()
    np.testing.assert_allclose(
        g.rotation_error_deg(R, R @ D), np.degrees(Rotation.from_matrix(D).magnitude()), atol=1e-6
    )
    t1, t2 = RNG.normal(size=(20, 3)), RNG.normal(size=(20, 3))
    np.testing.assert_allclose(g.translation_abs_error(t1, t2), np.abs(t2 - t1))
    np.testing.assert_allclose(g.translation_error_euclid(t1, t2), np.linalg.norm(t2 - t1, axis=1))


def test_roll_error_is_the_swing_twist_twist_about_z():
    rng = np.random.default_rng(3)
    for _ in range(200):
        R_true = Rotation.random(random_state=rng).as_matrix()
        theta = rng.uniform(-179.0, 179.0)
        # a swing about a horizontal axis (up to 170°), then the twist about the model z
        h = np.r_[rng.normal(size=2), 0.0]
        swing = Rotation.from_rotvec(h / np.linalg.norm(h) * np.radians(rng.uniform(0.0, 170.0))).as_matrix()
        R_est = R_true @ swing @ Rotation.from_euler("z", theta, degrees=True).as_matrix()
        assert g.roll_error_deg(R_true, R_est) == pytest.approx(abs(theta), abs=1e-7)
        # the same from scipy's quaternion of D (scalar last): twist = 2 atan2(q_z, q_w)
        q = Rotation.from_matrix(R_true.T @ R_est).as_quat()
        ref = np.degrees(2.0 * np.arctan2(q[2], q[3]))
        ref = abs((ref + 180.0) % 360.0 - 180.0)
        assert g.roll_error_deg(R_true, R_est) == pytest.approx(ref, abs=1e-7)
    # batched, and a pure swing has no roll
    R = Rotation.random(5, random_state=1).as_matrix()
    S = Rotation.from_rotvec([[0.3, -0.2, 0.0]] * 5).as_matrix()
    np.testing.assert_allclose(g.roll_error_deg(R, R @ S), 0.0, atol=1e-9)


def test_rotation_between_is_minimal():
    rng = np.random.default_rng(4)
    for _ in range(100):
        a, b = rng.normal(size=3), rng.normal(size=3)
        M = g.rotation_between(a, b)
        np.testing.assert_allclose(M @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
        # minimal: its angle is the angle between a and b (scipy's rotation vector of M)
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(M).as_rotvec())) == pytest.approx(
            float(g.angle_between_deg(a, b)), abs=1e-7)
    for eps in (1e-11, 1e-9, 2e-6, 1e-4):  # just short of antiparallel: a rotation to machine precision
        for a in (np.array([0.0, 0.0, 1.0]), g.normalize(rng.normal(size=3)), g.normalize(rng.normal(size=3))):
            p = g.normalize(np.cross(a, rng.normal(size=3)))
            b = -np.cos(eps) * a + np.sin(eps) * p
            M = g.rotation_between(a, b)
            np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-14)
            np.testing.assert_allclose(M @ a, b, atol=1e-14)
    for a in ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.3, -0.4, 0.5]):
        a = np.asarray(a)
        M = g.rotation_between(a, -a)
        np.testing.assert_allclose(M @ a, -a, atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(M), 1.0, atol=1e-12)
        np.testing.assert_allclose(g.rotation_between(a, a), np.eye(3), atol=1e-12)


def test_fibonacci_sphere_uniform_and_spacing():
    p = g.fibonacci_sphere(4000)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-12)
    mean, mx = g.spacing_stats_deg(p)
    assert 3.0 < mean < 3.2 and mx < 3.3  # documented figures: 3.11° mean, 3.20° max
    assert np.abs(p.mean(axis=0)).max() < 1e-3  # no bias towards any direction
    cap = g.fibonacci_sphere(1000, min_z=0.0)
    assert cap[:, 2].min() >= 0.0
    with pytest.raises(ValueError):
        g.fibonacci_sphere(0)


def test_super_fibonacci_so3_is_uniform():
    R = g.super_fibonacci_so3(4096)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # Haar-uniform rotations have E[R] = 0 and the trace's distribution centred at 0.
    assert np.abs(R.mean(axis=0)).max() < 0.02
    # Compare the rotation angle histogram with uniform random rotations (scipy).
    ang = Rotation.from_matrix(R).magnitude()
    ref = Rotation.random(200000, random_state=0).magnitude()
    h1, e = np.histogram(ang, bins=10, range=(0, np.pi), density=True)
    h2, _ = np.histogram(ref, bins=e, density=True)
    assert np.abs(h1 - h2).max() < 0.05


def test_knn_matches_brute_force():
    grid = g.fibonacci_sphere(2000)
    knn = g.SphereKNN(grid)
    q = g.normalize(RNG.normal(size=(30, 3)))
    ang, idx = knn.query(q, k=5)
    brute = np.degrees(np.arccos(np.clip(q @ grid.T, -1, 1)))
    order = np.argsort(brute, axis=1)[:, :5]
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_allclose(ang, np.take_along_axis(brute, order, axis=1), atol=1e-5)
    inside = knn.within(q[0], 10.0)
    np.testing.assert_array_equal(np.sort(inside), np.flatnonzero(brute[0] <= 10.0))
    Rg = g.super_fibonacci_so3(500)
    a, i = g.so3_knn(Rg, Rg[17], k=3)
    assert i[0] == 17 and a[0] < 1e-5


def test_degenerate_vectors_and_quaternions_are_not_silently_scored():
    # A zero axis has no direction: NaN, not the perfect 0° that atan2(0, 0) gives.
    ang = g.angle_between_deg([[0.0, 0, 0], [0, 0, 1.0]], [[0, 0, 1.0], [0, 0, 0]])
    assert np.all(np.isnan(ang))
    assert g.angle_between_deg([0, 0, 2.0], [0, 1.0, 0]) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="zero-length"):
        g.quat_to_R([0.0, 0, 0, 0])
    with pytest.raises(ValueError, match="4 components"):
        g.quat_to_R([0.0, 0, 1])
    np.testing.assert_allclose(g.quat_to_R([0, 0, 0, 2.0]), np.eye(3))  # normalised, as scipy does


def test_the_4x4_roll_turns_smoothly_for_every_axis_facing_the_camera():
    """A trocar seen end-on points along -z: R_from_axis (minimal from +z) is singular there, and a
    0.8° axis change turned the 4x4 pose 180°.  R_facing_axis's z column is the axis, it is a
    rotation, and a small axis change is a small rotation for every axis within 120° of -z."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    a = rng.normal(size=(2000, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    a = a[a[:, 2] < -0.5]  # within 120° of -z: every axis a hub is seen along
    for v in a[:200]:
        R = g.R_facing_axis(v)
        np.testing.assert_allclose(R[:, 2], v, atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        w = v + rng.normal(scale=0.01, size=3)
        w /= np.linalg.norm(w)
        step = Rotation.from_matrix(R.T @ g.R_facing_axis(w)).magnitude()
        assert np.degrees(step) < 3 * g.angle_between_deg(v, w) + 1e-9
    T = [g.Pose5D(np.zeros(3), np.array(x)).to_T() for x in ([0.01, 0, -1], [0, 0.01, -1])]
    assert np.degrees(Rotation.from_matrix(T[0][:3, :3].T @ T[1][:3, :3]).magnitude()) < 2.0

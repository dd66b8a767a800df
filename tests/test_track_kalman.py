"""Kalman box filter: predict/update against a hand computation of the per-coordinate 2-state filter."""

import numpy as np
import pytest

from trocarpose.track.kalman_box import KalmanBox, KalmanBoxParams, process_noise, transition, xywh_to_z, z_to_xywh


def _scalar_predict(x, v, p11, p12, p22, q, dt):
    # x' = x + dt v;  P' = F P Fᵀ + q [[dt⁴/4, dt³/2], [dt³/2, dt²]]
    return (x + dt * v, v,
            p11 + 2 * dt * p12 + dt * dt * p22 + q * dt**4 / 4,
            p12 + dt * p22 + q * dt**3 / 2,
            p22 + q * dt**2)


def _scalar_update(x, v, p11, p12, p22, z, r):
    s = p11 + r
    k1, k2 = p11 / s, p12 / s
    y = z - x
    return x + k1 * y, v + k2 * y, (1 - k1) * p11, (1 - k1) * p12, p22 - k2 * p12


def test_box_conversions_roundtrip():
    b = np.array([[10.0, 20.0, 30.0, 40.0], [0.5, 1.5, 2.0, 3.0]])
    np.testing.assert_allclose(xywh_to_z(b)[0], [25, 40, 30, 40])
    np.testing.assert_allclose(z_to_xywh(xywh_to_z(b)), b)


def test_matrices():
    F = transition(2.0)
    assert F[0, 4] == 2.0 and F[3, 7] == 2.0 and F[0, 0] == 1.0 and F[4, 0] == 0.0
    Q = process_noise(2.0, np.array([1.0, 2.0, 3.0, 4.0]))
    assert Q[1, 1] == pytest.approx(4 * 16 / 4) and Q[1, 5] == pytest.approx(4 * 8 / 2) and Q[5, 5] == pytest.approx(4 * 4)
    np.testing.assert_allclose(Q, Q.T)


@pytest.mark.parametrize("dt", [1.0, 2.0])
def test_predict_update_match_hand_computation(dt):
    p = KalmanBoxParams()
    kf = KalmanBox(np.array([90.0, 190.0, 20.0, 20.0]), p)
    kf.x[4:] = [2.0, -1.0, 0.5, 0.0]  # give it a velocity so the prediction moves
    # hand values: size 20 -> centre meas σ = 0.7 + 0.05*20 = 1.7, size meas σ = 1 + 0.1*20 = 3,
    # centre acc σ = 3 + 0.1*20 = 5, size acc σ = 0.3 + 0.02*20 = 0.7, initial vel σ 15 / 1
    init = {0: (100.0, 2.0, 1.7**2, 15.0**2, 5.0**2), 1: (200.0, -1.0, 1.7**2, 15.0**2, 5.0**2),
            2: (20.0, 0.5, 3.0**2, 1.0, 0.7**2), 3: (20.0, 0.0, 3.0**2, 1.0, 0.7**2)}
    kf.predict(dt)
    pred = {}
    for i, (x, v, p11, p22, q) in init.items():
        pred[i] = _scalar_predict(x, v, p11, 0.0, p22, q, dt)
        assert kf.x[i] == pytest.approx(pred[i][0]) and kf.x[i + 4] == pytest.approx(pred[i][1])
        assert kf.P[i, i] == pytest.approx(pred[i][2])
        assert kf.P[i, i + 4] == pytest.approx(pred[i][3])
        assert kf.P[i + 4, i + 4] == pytest.approx(pred[i][4])
    z = np.array([105.0, 197.0, 22.0, 21.0])  # (u, v, w, h) measurement
    kf.update(z_to_xywh(z))
    s = max(z[2], z[3])  # measurement noise follows the measured box size
    r = {0: (0.7 + 0.05 * s) ** 2, 1: (0.7 + 0.05 * s) ** 2, 2: (1 + 0.1 * s) ** 2, 3: (1 + 0.1 * s) ** 2}
    for i in range(4):
        x, v, p11, p12, p22 = _scalar_update(*pred[i][:2], *pred[i][2:], z[i], r[i])
        assert kf.x[i] == pytest.approx(x, rel=1e-9) and kf.x[i + 4] == pytest.approx(v, rel=1e-9)
        assert kf.P[i, i] == pytest.approx(p11, rel=1e-9)
        assert kf.P[i, i + 4] == pytest.approx(p12, rel=1e-9)
        assert kf.P[i + 4, i + 4] == pytest.approx(p22, rel=1e-9)
    # coordinates are independent: no cross-covariance between u and v
    assert abs(kf.P[0, 1]) < 1e-12


def test_constant_velocity_is_learned_and_size_stays_positive():
    kf = KalmanBox(np.array([0.0, 0.0, 20.0, 20.0]))
    for k in range(1, 30):
        kf.predict()
        kf.update(np.array([7.0 * k, 3.0 * k, 20.0, 20.0]))
    np.testing.assert_allclose(kf.velocity, [7.0, 3.0], atol=0.2)
    kf.x[6] = -50.0  # a collapsing width
    kf.predict()
    assert kf.box[2] >= kf.params.min_size_px


def test_invalid_box_rejected():
    with pytest.raises(ValueError):
        KalmanBox(np.array([0.0, 0.0, 0.0, 10.0]))

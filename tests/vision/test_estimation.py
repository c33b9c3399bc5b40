"""Alpha-beta estimation: Kalata gains, unwrapping, predict-only steps, lost tracks."""

import numpy as np
import pytest

from vision.estimation import EstimatorConfig, PoseEstimator, kalata_gains


def test_kalata_gains_match_the_closed_form():
    a, b = kalata_gains(30.0, 0.5, 0.05)  # lambda = 0.15
    lam = 0.15
    r = (4 + lam - np.sqrt(8 * lam + lam * lam)) / 4
    assert a == pytest.approx(1 - r * r)
    assert b == pytest.approx(2 * (2 - a) - 4 * np.sqrt(1 - a))
    assert 0 < b < a < 1
    hi, _ = kalata_gains(3000.0, 0.5, 0.05)
    assert hi > a  # a larger tracking index trusts the measurement more


def test_constant_velocity_and_turn_rate_through_the_wrap():
    est = PoseEstimator(1, EstimatorConfig(dt=0.05))
    rng = np.random.default_rng(3)
    vel, omega = [], []
    for k in range(200):
        t = k * 0.05
        pos = np.array([[100 + 10 * t, 200 - 5 * t]]) + rng.normal(0, 0.5, (1, 2))
        phi = np.angle(np.exp(1j * (3.0 + 0.8 * t)))  # wraps through ±pi several times
        est.update(t, np.array([True]), pos, np.array([phi]))
        if k >= 100:
            vel.append(est.vel[0].copy())
            omega.append(est.omega[0])
    np.testing.assert_allclose(np.mean(vel, axis=0), [10, -5], atol=0.3)
    assert np.std(np.array(vel)[:, 0]) < 2.0  # 0.5 px noise -> about 1 px/s on the rate
    assert np.mean(omega) == pytest.approx(0.8, abs=0.01)
    assert not est.lost[0]


def test_missed_detections_predict_then_lose_the_track():
    est = PoseEstimator(2, EstimatorConfig(dt=0.05, lost_after_s=0.5))
    for k in range(40):
        est.update(
            k * 0.05, np.array([True, True]), np.array([[10.0 * k * 0.05, 0], [0, 0]]), np.zeros(2)
        )
    x_before = est.pos[0, 0]
    for k in range(40, 46):  # robot 0 missing for 0.3 s: predicted forward
        est.update(
            k * 0.05, np.array([False, True]), np.array([[np.nan, np.nan], [0, 0]]), np.zeros(2)
        )
    assert est.pos[0, 0] > x_before + 2.0 and not est.lost[0] and not est.fresh[0]
    for k in range(46, 60):
        est.update(k * 0.05, np.array([False, True]), np.full((2, 2), np.nan), np.full(2, np.nan))
    assert est.lost[0] and est.lost[1]  # NaN measurements are not detections
    est.update(3.0, np.array([True, False]), np.array([[500.0, 80.0], [0, 0]]), np.array([1.0, 0]))
    assert not est.lost[0]  # reacquired: restarted at the measurement
    np.testing.assert_allclose(est.pos[0], [500, 80])


def test_shape_is_smoothed_like_size_and_kept_while_unseen():
    est = PoseEstimator(2, EstimatorConfig(dt=0.05))
    pos, phi = np.array([[10.0, 10.0], [50.0, 50.0]]), np.zeros(2)
    first = np.array([[100.0, 0.0, 25.0], [np.nan, np.nan, np.nan]])  # robot 1: no shape
    est.update(0.0, np.array([True, True]), pos, phi, np.array([10.0, 12.0]), first)
    np.testing.assert_array_equal(est.shape[0], first[0])  # the first measurement as is
    assert np.isnan(est.shape[1]).all()
    est.update(0.05, np.array([True, False]), pos, phi, np.array([10.0, 12.0]),
               np.array([[200.0, 10.0, 50.0], [400.0, 0.0, 400.0]]))  # fmt: skip
    np.testing.assert_allclose(est.shape[0], [120.0, 2.0, 30.0])  # 0.8 old + 0.2 new
    assert np.isnan(est.shape[1]).all()  # a shape without a detection is not a measurement
    est.update(0.1, np.array([True, True]), pos, phi)  # a detector without shapes
    np.testing.assert_allclose(est.shape[0], [120.0, 2.0, 30.0])


def test_predicted_turn_is_numpys_complex_exponential():
    """``_predict``'s cos, sin of the measured heading's turn are ``np.exp(1j * d)``'s
    parts to the bit (the unwrapping's arctan2 sees what it saw), -0.0 and NaN included."""
    from vision.estimation import _predict

    rng = np.random.default_rng(11)
    n = 64
    phi, heading = rng.normal(0, 3, n), rng.normal(0, 3, n)
    heading[:4] = phi[:4]  # zero turns: 0.0 - 0.0 and -0.0
    phi[1], heading[1] = -0.0, 0.0
    phi[4], phi[5] = np.nan, np.inf
    _, pred = _predict(np.ones(n, bool), rng.normal(0, 100, (n, 2)), phi, np.ones(n, bool),
                        np.zeros(n), np.zeros((n, 2)), np.zeros((n, 2)), heading, np.zeros(n),
                        0.0)  # fmt: skip
    with np.errstate(invalid="ignore"):  # inf's turn: NaN
        turn = np.exp(1j * (phi - pred[3]))
    assert [v.hex() for v in pred[4]] == [v.hex() for v in turn.real]
    assert [v.hex() for v in pred[5]] == [v.hex() for v in turn.imag]

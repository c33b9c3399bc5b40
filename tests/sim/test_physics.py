"""Physics: the compiled step is the vectorised numpy form it replaced."""

import math

import numpy as np
import pytest

from sim.physics import RobotDynamics, RobotPhysics, hold_commands


def _numpy_step(p: RobotPhysics, u_left, u_right, dt: float, substeps: int) -> None:
    """The oracle: numpy's command clipping, noise and lag targets, then the substeps'
    arithmetic robot by robot in Python."""
    d = p.dyn
    u = np.array((u_left, u_right), float)
    u = np.minimum(np.maximum(np.where(np.isnan(u), 0.0, u), -1.0), 1.0)
    ul, ur = u[0], u[1]
    if d.actuator_noise > 0.0:
        ul = ul + p.rng.normal(0.0, d.actuator_noise, ul.shape)
        ur = ur + p.rng.normal(0.0, d.actuator_noise, ur.shape)
    target = np.stack([d.K_v * (ur + ul), d.K_w * (ur - ul)])
    h = dt / substeps
    gain_v, gain_w = 1.0 - np.exp(-h / d.T_v), 1.0 - np.exp(-h / d.T_w)
    w_lim, half = d.wheel_max / d.half_track, d.half_track
    for i in range(p.n):
        v, w, th = p.vw[0, i], p.vw[1, i], p.theta[i]
        for _ in range(substeps):
            v += gain_v * (target[0, i] - v)
            w += gain_w * (target[1, i] - w)
            w = min(max(w, -w_lim), w_lim)
            v_lim = d.wheel_max - abs(w) * half
            v = min(max(v, -v_lim), v_lim)
            hd = w * h * 0.5
            sinc = 1.0 if abs(w) * abs(h) < 1e-9 else math.sin(hd) / hd
            p.x[i] += v * h * sinc * math.cos(th + hd)
            p.y[i] += v * h * sinc * math.sin(th + hd)
            th += w * h
        p.vw[0, i], p.vw[1, i], p.theta[i] = v, w, th


@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_compiled_step_is_the_numpy_form(noise):
    rng = np.random.default_rng(3)
    n = 7
    poses = rng.uniform(-1, 1, (n, 3))
    dyn = RobotDynamics(actuator_noise=noise)
    fast = RobotPhysics(poses, dyn, np.random.default_rng(5))
    slow = RobotPhysics(poses, dyn, np.random.default_rng(5))
    for k in range(40):
        u = rng.uniform(-1.5, 1.5, (2, n))
        u[0, k % n], u[1, (k + 1) % n], u[0, (k + 2) % n] = np.nan, np.inf, -np.inf
        fast.step(u[0], u[1], 0.05, 4)
        _numpy_step(slow, u[0], u[1], 0.05, 4)
        for a, b in ((fast.x, slow.x), (fast.y, slow.y), (fast.theta, slow.theta),
                     (fast.vw, slow.vw)):  # fmt: skip
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


def test_held_commands_are_the_numpy_form():
    """Within ±1, non-finite values a stop, the last of a robot's commands wins."""
    rng = np.random.default_rng(4)
    u = np.zeros((5, 2))
    rows = np.column_stack([rng.integers(0, 5, 12), rng.uniform(-2, 2, (12, 2))])
    rows[[1, 4, 7], [1, 2, 1]] = np.nan, np.inf, -np.inf
    hold_commands(u, rows)
    want = np.zeros((5, 2))
    for i, *pair in rows:
        pair = np.array(pair)
        want[int(i)] = np.where(np.isfinite(pair), np.minimum(np.maximum(pair, -1.0), 1.0), 0.0)
    np.testing.assert_array_equal(u, want)

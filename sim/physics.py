"""Workplane physics of differential-drive robots: kinematics (2.1), first-order dynamics (2.2).

Commands are normalised wheel voltages in [-1, 1] (clipped: voltage saturation); the robot's
common and differential voltages drive first-order lags towards ``K_v u_+`` and
``K_w u_-``; wheel speeds are limited as real motors are. Integration uses substeps with the
exact lag and an exact arc for the pose, so accuracy does not depend on the camera rate.
Vectorised over robots; time is an argument, randomness is a seeded Generator.
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np
from numba import njit

Pos = Annotated[float, msgspec.Meta(gt=0.0, le=1e3)]


class RobotDynamics(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """True (unknown to the controller) robot constants."""

    K_v: Pos = 0.15  # m/s per unit of u_+
    K_w: Pos = 1.5  # rad/s per unit of u_-
    T_v: Pos = 0.3  # s
    T_w: Pos = 0.2  # s
    wheel_max: Pos = 0.32  # m/s, wheel speed limit
    half_track: Pos = 0.04  # m, D of (2.1)
    body_radius: Pos = 0.05  # m, for collisions
    actuator_noise: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0  # std, command units


class RobotPhysics:
    """Ground-truth state of N robots on the floor."""

    def __init__(
        self,
        poses: np.ndarray,
        dynamics: RobotDynamics | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        poses = np.asarray(poses, float).reshape(-1, 3)
        self.dyn = dynamics or RobotDynamics()
        self.rng = rng or np.random.default_rng(0)
        self.x = poses[:, 0].copy()
        self.y = poses[:, 1].copy()
        self.theta = poses[:, 2].copy()
        # Speed and turn rate in one (2, N) array (``v``, ``w`` are its rows): one numpy call
        # updates both lags.
        self.vw = np.zeros((2, len(poses)))
        self._gains = (math.nan, 0.0, 0.0)  # the lags' gains of substeps of h s: (h, v, w)
        warm_up()  # the integrator's machine code loaded now, not in the first step

    @property
    def v(self) -> np.ndarray:
        """Speeds (N,), m/s: a view of ``vw``."""
        return self.vw[0]

    @v.setter
    def v(self, value: np.ndarray) -> None:
        self.vw[0] = value

    @property
    def w(self) -> np.ndarray:
        """Turn rates (N,), rad/s: a view of ``vw``."""
        return self.vw[1]

    @w.setter
    def w(self, value: np.ndarray) -> None:
        self.vw[1] = value

    @property
    def n(self) -> int:
        return len(self.x)

    def step(self, u_left: np.ndarray, u_right: np.ndarray, dt: float, substeps: int = 4) -> None:
        """Advances by ``dt`` with the wheel commands held (zero-order hold)."""
        d = self.dyn
        u = np.array((u_left, u_right), float)
        noise = _NO_NOISE
        if d.actuator_noise > 0.0:  # the left wheels' draws, then the right's
            left = self.rng.normal(0.0, d.actuator_noise, self.n)
            noise = np.array((left, self.rng.normal(0.0, d.actuator_noise, self.n)))
        h = dt / substeps
        if self._gains[0] != h:
            self._gains = (h, 1.0 - np.exp(-h / d.T_v), 1.0 - np.exp(-h / d.T_w))
        _, gain_v, gain_w = self._gains
        _substeps(self.x, self.y, self.theta, self.vw, u, noise, d.K_v, d.K_w, gain_v, gain_w,
                  h, substeps, d.wheel_max / d.half_track, d.wheel_max, d.half_track)  # fmt: skip

    def poses(self) -> np.ndarray:
        """(N, 3) x, y, theta (a copy)."""
        out = np.empty((self.n, 3))
        out[:, 0], out[:, 1], out[:, 2] = self.x, self.y, self.theta
        return out


_NO_NOISE = np.zeros((2, 0))


@njit(cache=True)
def _substeps(x, y, theta, vw, u, noise, k_v, k_w, gain_v, gain_w, h, substeps, w_lim,
              wheel_max, half):  # fmt: skip
    """``substeps`` steps of ``h`` s of every robot, in place, under wheel commands ``u``
    (2, N) (NaN: 0, then within ±1; plus ``noise`` (2, N) unless it is empty): the lags
    towards ``k_v u_+``, ``k_w u_-``, the wheel speed limit (v ± w D within ±wheel_max,
    turning kept first), then the exact arc. The arithmetic of the vectorised form it
    replaced, robot by robot (the same values: a lockstep run takes thousands of steps,
    where numpy's per-call cost was what the physics cost)."""
    noisy = noise.shape[1] > 0
    for i in range(x.shape[0]):
        ul = _clip(0.0 if u[0, i] != u[0, i] else u[0, i], -1.0, 1.0)
        ur = _clip(0.0 if u[1, i] != u[1, i] else u[1, i], -1.0, 1.0)
        if noisy:
            ul, ur = ul + noise[0, i], ur + noise[1, i]
        tv, tw = k_v * (ur + ul), k_w * (ur - ul)
        v, w = vw[0, i], vw[1, i]
        xi, yi, th = x[i], y[i], theta[i]
        for _ in range(substeps):
            v += gain_v * (tv - v)
            w += gain_w * (tw - w)
            w = _clip(w, -w_lim, w_lim)
            turn = abs(w)
            v_lim = wheel_max - turn * half
            v = _clip(v, -v_lim, v_lim)
            dth = w * h
            hd = dth * 0.5
            sinc = 1.0 if turn * abs(h) < 1e-9 else math.sin(hd) / hd  # |dth| tiny: 1
            step = v * h * sinc
            mid = th + hd
            xi += step * math.cos(mid)
            yi += step * math.sin(mid)
            th += dth
        vw[0, i], vw[1, i], x[i], y[i], theta[i] = v, w, xi, yi, th


@njit(cache=True)
def hold_commands(u, rows):
    """Writes commands ``rows`` (K, 3) ``slot, u_left, u_right`` into the held commands
    ``u`` (N, 2) in order (a slot listed twice: the last wins): within ±1, non-finite
    values 0 (a stop)."""
    for j in range(rows.shape[0]):
        i = int(rows[j, 0])
        for c in range(2):
            a = rows[j, 1 + c]
            u[i, c] = _clip(a, -1.0, 1.0) if abs(a) < math.inf else 0.0


@njit(cache=True, inline="always")
def _clip(a, lo, hi):
    """``np.minimum(np.maximum(a, lo), hi)`` of one float (NaN propagates, as numpy's)."""
    if a != a:
        return a
    a = a if a >= lo else lo
    return a if a <= hi else hi


_warm = False


def warm_up() -> None:
    """Loads (the first time on a machine: compiles) the integrator and the commands' writer,
    once per process."""
    global _warm
    if not _warm:
        one, two = np.zeros(1), np.zeros((2, 1))
        _substeps(one.copy(), one.copy(), one.copy(), two.copy(), two, _NO_NOISE, 0.15, 1.5,
                  0.5, 0.5, 0.01, 1, 8.0, 0.32, 0.04)  # fmt: skip
        hold_commands(np.zeros((1, 2)), np.zeros((1, 3)))
        _warm = True

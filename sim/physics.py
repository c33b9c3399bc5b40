"""Workplane physics of differential-drive robots: kinematics (2.1), first-order dynamics (2.2).

Commands are normalised wheel voltages in [-1, 1] (clipped: voltage saturation); the robot's
common and differential voltages drive first-order lags towards ``K_v u_+`` and
``K_w u_-``; wheel speeds are limited as real motors are. Integration uses substeps with the
exact lag and an exact arc for the pose, so accuracy does not depend on the camera rate.
Vectorised over robots; time is an argument, randomness is a seeded Generator.
"""

from __future__ import annotations

from typing import Annotated

import msgspec
import numpy as np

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
        # NaN -> 0, then within ±1 (±inf to ±1): clip(nan_to_num(u)) without nan_to_num's cost
        u = np.array((u_left, u_right), float)
        u = np.minimum(np.maximum(np.where(np.isnan(u), 0.0, u), -1.0), 1.0)
        ul, ur = u[0], u[1]
        if d.actuator_noise > 0.0:
            ul = ul + self.rng.normal(0.0, d.actuator_noise, ul.shape)
            ur = ur + self.rng.normal(0.0, d.actuator_noise, ur.shape)
        target = np.stack([d.K_v * (ur + ul), d.K_w * (ur - ul)])  # (2, N): v, w
        h = dt / substeps
        gain = np.array([[1.0 - np.exp(-h / d.T_v)], [1.0 - np.exp(-h / d.T_w)]])
        # Wheel speed limit: v ± w D within ±wheel_max, turning kept first.
        w_lim = d.wheel_max / d.half_track
        # The same arithmetic as the textbook form, with in-place updates and minimum/maximum
        # for clip: a lockstep run takes thousands of steps of a few dozen robots, where
        # numpy's per-call cost, not the arithmetic, is what the physics costs.
        vw, x, y, theta = self.vw, self.x, self.y, self.theta
        v, w = vw[0], vw[1]
        for _ in range(substeps):
            vw += gain * (target - vw)
            np.minimum(np.maximum(w, -w_lim, out=w), w_lim, out=w)
            turn = np.abs(w)
            v_lim = d.wheel_max - turn * d.half_track
            np.minimum(np.maximum(v, -v_lim, out=v), v_lim, out=v)
            # Exact arc over the substep.
            dth = w * h
            half = dth * 0.5
            small = turn * abs(h) < 1e-9  # |dth|, exactly
            if small.any():
                sinc = np.where(small, 1.0, np.sin(half) / np.where(small, 0.5, half))
            else:  # every robot turning: no guard needed
                sinc = np.sin(half) / half
            step = v * h * sinc
            mid = theta + half
            x += step * np.cos(mid)
            y += step * np.sin(mid)
            theta += dth

    def poses(self) -> np.ndarray:
        """(N, 3) x, y, theta (a copy)."""
        out = np.empty((self.n, 3))
        out[:, 0], out[:, 1], out[:, 2] = self.x, self.y, self.theta
        return out

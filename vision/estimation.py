"""Alpha-beta estimation of image-plane pose and rates (paper §4, DESIGN.md §5).

Gains come from Kalata's tracking index ``lambda = sigma_w T² / sigma_n`` (process noise in
px/s² or rad/s², measurement noise in px or rad), which gives the steady-state Kalman gains
of a constant-velocity model. Headings are unwrapped so the filter never sees a 2π jump. A
missed detection is a predict-only step; after ``lost_after_s`` without a detection the track
is ``lost`` and its controller must stop. Vectorised over robots; time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np
from numba import njit


def kalata_gains(sigma_w: float, sigma_n: float, dt: float) -> tuple[float, float]:
    """(alpha, beta) of the steady-state alpha-beta filter for tracking index lambda."""
    lam = sigma_w * dt * dt / sigma_n
    r = (4.0 + lam - np.sqrt(8.0 * lam + lam * lam)) / 4.0
    alpha = 1.0 - r * r
    beta = 2.0 * (2.0 - alpha) - 4.0 * np.sqrt(1.0 - alpha)
    return float(alpha), float(beta)


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    dt: float = 0.05  # nominal frame period, s (gains are computed for it)
    pos_noise_px: float = 0.5
    pos_accel_px_s2: float = 30.0
    heading_noise_rad: float = 0.02
    heading_accel_rad_s2: float = 6.0
    lost_after_s: float = 0.5

    def gains(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """((alpha, beta) of position, (alpha, beta) of heading) — also what the Jacobian
        estimator must match (``FleetController.match_measurement_filter``)."""
        return (
            kalata_gains(self.pos_accel_px_s2, self.pos_noise_px, self.dt),
            kalata_gains(self.heading_accel_rad_s2, self.heading_noise_rad, self.dt),
        )


_Pos = Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]


class Tracking(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The filters' settings as a scenario or a fleet config gives them (``[tracking]``):
    the one place their defaults live. The noise defaults are the real detector's."""

    pos_accel_px_s2: _Pos = 30.0
    heading_accel_rad_s2: _Pos = 6.0
    lost_after_s: _Pos = 0.5
    pos_noise_px: _Pos = 0.3  # detector position noise, 1 sigma
    heading_noise_deg: _Pos = 1.0  # detector heading noise, 1 sigma

    def config(
        self,
        dt: float,
        *,
        pos_noise_px: float | None = None,
        heading_noise_rad: float | None = None,
    ) -> EstimatorConfig:
        """Filters for frames every ``dt`` s; a known noise (a simulated camera's) overrides."""
        return EstimatorConfig(
            dt=dt,
            pos_noise_px=self.pos_noise_px if pos_noise_px is None else pos_noise_px,
            pos_accel_px_s2=self.pos_accel_px_s2,
            heading_noise_rad=(
                np.radians(self.heading_noise_deg)
                if heading_noise_rad is None
                else heading_noise_rad
            ),
            heading_accel_rad_s2=self.heading_accel_rad_s2,
            lost_after_s=self.lost_after_s,
        )


class PoseEstimator:
    """Alpha-beta filters on x, y and unwrapped phi for N robots."""

    def __init__(self, n: int, cfg: EstimatorConfig | None = None, *, warm: bool = True) -> None:
        if warm:
            warm_up()  # the filters' machine code loaded now, not in the first frame
        self.cfg = c = cfg or EstimatorConfig()
        (self.a_p, self.b_p), (self.a_h, self.b_h) = c.gains()
        self.pos = np.zeros((n, 2))
        self.vel = np.zeros((n, 2))
        self.phi = np.zeros(n)  # unwrapped
        self.omega = np.zeros(n)
        self.size = np.zeros(n)
        self.shape = np.full((n, 3), np.nan)  # sxx, sxy, syy px² (NaN: never measured)
        self.t_seen = np.full(n, -np.inf)
        self.t = np.full(n, np.nan)  # time of the state
        self.initialised = np.zeros(n, bool)
        self.fresh = np.zeros(n, bool)
        self.measured = np.zeros(n, bool)  # last update: the robots it took a measurement of

    @property
    def lost(self) -> np.ndarray:
        """Tracks without a detection for too long (or never seen): ``track_lost``."""
        return _lost_tracks(self.initialised, self.t, self.t_seen, self.cfg.lost_after_s)

    @property
    def phi_wrapped(self) -> np.ndarray:
        """Headings within (-π, π]: ``wrap_angle``."""
        return _wrapped(self.phi)

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Predicted positions and headings at ``t`` (without changing the state)."""
        dt = self._elapsed(t)
        return self.pos + self.vel * dt[:, None], self.phi + self.omega * dt

    def _elapsed(self, t: float) -> np.ndarray:
        """Time from the state to ``t`` per robot, 0 where never initialised or the state has
        no time (as ``t - nan_to_num(self.t, nan=t)``, without nan_to_num's cost: this runs
        every frame)."""
        known = self.initialised & (self.t == self.t)
        return np.where(known, t - self.t, 0.0)

    def update(
        self,
        t: float,
        detected: np.ndarray,
        pos: np.ndarray,
        phi: np.ndarray,
        size: np.ndarray | None = None,
        shape: np.ndarray | None = None,
    ) -> None:
        """One frame at time ``t``: ``detected`` (N,) marks the robots with a measurement.
        ``size`` (N,) and ``shape`` (N, 3) are smoothed like each other (0.8 old, 0.2 new): a
        marker's apparent size changes slowly, its measurement jitters."""
        n = len(self.t)
        pos, phi = _f64(pos).reshape(n, 2), _f64(phi).reshape(n)
        no_size, no_shape = size is None, shape is None
        size = _NONE1 if no_size else _f64(size).reshape(n)
        shape = _NONE3 if no_shape else _f64(shape).reshape(n, 3)
        detected, pred = _predict(
            np.ascontiguousarray(detected, np.bool_), pos, phi, self.initialised, self.t,
            self.pos, self.vel, self.phi, self.omega, float(t),
        )  # fmt: skip
        # Measurement heading unwrapped next to the prediction (numpy's arctan2: the
        # compiled one differs from it in the last bits)
        z_phi = pred[3] + np.arctan2(pred[5], pred[4])
        self.measured = detected
        motion, rest, self.shape, flags = _correct(
            detected, pred, z_phi, pos, phi, size, no_size, shape, no_shape, self.vel,
            self.omega, self.size, self.shape, self.initialised, self.t, self.t_seen, float(t),
            self.a_p, self.b_p, self.a_h, self.b_h, self.cfg.lost_after_s,
        )  # fmt: skip
        self.pos, self.vel = motion[0], motion[1]
        self.phi, self.omega, self.size, self.t_seen, self.t = rest
        self.initialised, self.fresh = flags[0], flags[1]


_NONE1, _NONE3 = np.zeros(0), np.zeros((0, 3))


@njit(cache=True, inline="always")
def track_lost(initialised, t, t_seen, lost_after):
    """A track is lost when never seen, or not seen for more than ``lost_after`` s at the
    time of its state (the one rule: the properties and the publishing kernel call it)."""
    return not initialised or (t - t_seen) > lost_after


@njit(cache=True, inline="always")
def wrap_angle(phi):
    """An unwrapped heading within (-π, π], as ``np.pi - np.mod(np.pi - phi, 2 np.pi)``
    (numba's mod is numpy's)."""
    return np.pi - np.mod(np.pi - phi, 2.0 * np.pi)


@njit(cache=True)
def _lost_tracks(initialised, t, t_seen, lost_after):
    out = np.empty(t.shape[0], np.bool_)
    for i in range(t.shape[0]):
        out[i] = track_lost(initialised[i], t[i], t_seen[i], lost_after)
    return out


@njit(cache=True)
def _wrapped(phi):
    out = np.empty(phi.shape[0])
    for i in range(phi.shape[0]):
        out[i] = wrap_angle(phi[i])
    return out


def _f64(x) -> np.ndarray:
    """C-contiguous float64 (the one layout the kernels are compiled for)."""
    return np.ascontiguousarray(x, np.float64)


@njit(cache=True)
def _predict(detected, pos, phi, initialised, t_state, x, vel, heading, omega, t):
    """The usable detections (finite position and heading), and (6, N) rows: the time
    since each filter's state (1 us at least; 0 where never initialised or without a
    time), the predictions there, x, y and heading, and the measured heading's turn from
    the predicted one as cos, sin (``np.exp(1j * (phi - pred))``'s parts to the bit: its
    imaginary part is ``0.0 + d``, so -0.0 turns 0.0). (Few arrays out: numba boxes each
    one it returns at a cost.)"""
    n = len(t_state)
    ok, pred = np.empty(n, np.bool_), np.empty((6, n))
    for i in range(n):
        finite = abs(pos[i, 0]) < math.inf and abs(pos[i, 1]) < math.inf
        ok[i] = detected[i] and finite and abs(phi[i]) < math.inf
        known = initialised[i] and t_state[i] == t_state[i]
        d = t - t_state[i] if known else 0.0
        d = d if d >= 1e-6 or d != d else 1e-6  # np.maximum(d, 1e-6)
        pred[0, i] = d
        pred[1, i] = x[i, 0] + vel[i, 0] * d
        pred[2, i] = x[i, 1] + vel[i, 1] * d
        pred[3, i] = heading[i] + omega[i] * d
        turn = 0.0 + (phi[i] - pred[3, i])
        pred[4, i], pred[5, i] = math.cos(turn), math.sin(turn)
    return ok, pred


@njit(cache=True)
def _correct(detected, pred, z_phi, pos, phi, size, no_size, shape, no_shape, vel, omega,
             size_old, shape_old, initialised, t_state, t_seen, t, a_p, b_p, a_h, b_h,
             lost_after):  # fmt: skip
    """The alpha-beta correction of every filter with its prediction (``PoseEstimator``:
    a first detection, or a lost track's, restarts it at the measurement), the size and
    shape smoothing and the bookkeeping, as new arrays: ``(pos, vel)`` (2, N, 2), ``(phi,
    omega, size, t_seen, t)`` (5, N), the shapes (N, 3), ``(initialised, fresh)`` (2, N)."""
    n = len(t_state)
    motion, rest = np.empty((2, n, 2)), np.empty((5, n))
    o_pos, o_vel = motion[0], motion[1]
    o_phi, o_omega, o_size, o_seen, o_t = rest[0], rest[1], rest[2], rest[3], rest[4]
    o_shape, flags = shape_old.copy(), np.empty((2, n), np.bool_)
    for i in range(n):
        det, init, dt = detected[i], initialised[i], pred[0, i]
        lost = (not init) or (t_state[i] - t_seen[i]) > lost_after
        if det and init:  # corrected
            for c in range(2):
                r = pos[i, c] - pred[1 + c, i]
                o_pos[i, c] = pred[1 + c, i] + a_p * r
                o_vel[i, c] = vel[i, c] + (b_p / dt) * r
            r_phi = z_phi[i] - pred[3, i]
            o_phi[i] = pred[3, i] + a_h * r_phi
            o_omega[i] = omega[i] + b_h / dt * r_phi
        else:  # predicted
            o_pos[i, 0], o_pos[i, 1] = pred[1, i], pred[2, i]
            o_vel[i, 0], o_vel[i, 1] = vel[i, 0], vel[i, 1]
            o_phi[i], o_omega[i] = pred[3, i], omega[i]
        restart = det and ((not init) or lost)
        if restart:
            o_pos[i, 0], o_pos[i, 1] = pos[i, 0], pos[i, 1]
            o_vel[i, 0], o_vel[i, 1] = 0.0, 0.0
            o_phi[i], o_omega[i] = phi[i], 0.0
        o_size[i] = size_old[i]
        if not no_size and det and abs(size[i]) < math.inf:
            o_size[i] = 0.8 * size_old[i] + 0.2 * size[i] if size_old[i] > 0 else size[i]
        if not no_shape and det:
            new_ok = True
            old_ok = True
            for c in range(3):
                new_ok = new_ok and abs(shape[i, c]) < math.inf
                old_ok = old_ok and abs(shape_old[i, c]) < math.inf
            if new_ok:
                for c in range(3):
                    s_new = shape[i, c]
                    o_shape[i, c] = 0.8 * shape_old[i, c] + 0.2 * s_new if old_ok else s_new
        o_seen[i] = t if det else t_seen[i]
        o_t[i] = t
        flags[0, i] = init or det
        flags[1, i] = det and not restart
    return motion, rest, o_shape, flags


_warm = False


def warm_up() -> None:
    """Loads (the first time on a machine: compiles) the filter kernels, once per process."""
    global _warm
    if not _warm:
        est = PoseEstimator(1, warm=False)
        est.update(
            0.0, np.ones(1, bool), np.zeros((1, 2)), np.zeros(1), np.ones(1), np.ones((1, 3))
        )
        est.update(0.05, np.ones(1, bool), np.zeros((1, 2)), np.zeros(1))
        _lost_tracks(est.initialised, est.t, est.t_seen, 0.5), _wrapped(est.phi)
        _warm = True

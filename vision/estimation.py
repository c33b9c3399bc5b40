"""Alpha-beta estimation of image-plane pose and rates (paper §4, DESIGN.md §5).

Gains come from Kalata's tracking index ``lambda = sigma_w T² / sigma_n`` (process noise in
px/s² or rad/s², measurement noise in px or rad), which gives the steady-state Kalman gains
of a constant-velocity model. Headings are unwrapped so the filter never sees a 2π jump. A
missed detection is a predict-only step; after ``lost_after_s`` without a detection the track
is ``lost`` and its controller must stop. Vectorised over robots; time is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np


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

    def __init__(self, n: int, cfg: EstimatorConfig | None = None) -> None:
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
        """Tracks without a detection for too long (or never seen)."""
        return ~self.initialised | ((self.t - self.t_seen) > self.cfg.lost_after_s)

    @property
    def phi_wrapped(self) -> np.ndarray:
        return np.pi - np.mod(np.pi - self.phi, 2.0 * np.pi)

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
        detected = detected & np.isfinite(pos).all(axis=1) & np.isfinite(phi)
        self.measured = detected
        dt = np.maximum(self._elapsed(t), 1e-6)
        pred_pos = self.pos + self.vel * dt[:, None]
        pred_phi = self.phi + self.omega * dt
        # Measurement heading unwrapped next to the prediction.
        turn = np.exp(1j * (phi - pred_phi))
        z_phi = pred_phi + np.arctan2(turn.imag, turn.real)  # np.angle, without its wrapper
        r_pos = pos - pred_pos
        r_phi = z_phi - pred_phi
        upd = detected & self.initialised
        new = detected & ~self.initialised
        pos_c, vel_c = pred_pos + self.a_p * r_pos, self.vel + (self.b_p / dt)[:, None] * r_pos
        phi_c, omega_c = pred_phi + self.a_h * r_phi, self.omega + self.b_h / dt * r_phi
        if upd.all():  # the usual frame: every robot corrected, no selection needed
            self.pos, self.vel, self.phi, self.omega = pos_c, vel_c, phi_c, omega_c
        else:
            self.pos = np.where(upd[:, None], pos_c, pred_pos)
            self.vel = np.where(upd[:, None], vel_c, self.vel)
            self.phi = np.where(upd, phi_c, pred_phi)
            self.omega = np.where(upd, omega_c, self.omega)
        # A first detection (or a reacquired lost track) restarts the filter at the measurement.
        restart = new | (detected & self.lost)
        if restart.any():  # rare: skip four array passes on the usual frame
            self.pos = np.where(restart[:, None], pos, self.pos)
            self.vel = np.where(restart[:, None], 0.0, self.vel)
            self.phi = np.where(restart, phi, self.phi)
            self.omega = np.where(restart, 0.0, self.omega)
        if size is not None:
            ok = detected & np.isfinite(size)
            self.size = np.where(
                ok, np.where(self.size > 0, 0.8 * self.size + 0.2 * size, size), self.size
            )
        if shape is not None:
            shape = np.asarray(shape, float).reshape(-1, 3)
            ok = (detected & np.isfinite(shape).all(axis=1))[:, None]
            known = np.isfinite(self.shape).all(axis=1)[:, None]
            smoothed = np.where(known, 0.8 * self.shape + 0.2 * shape, shape)
            self.shape = np.where(ok, smoothed, self.shape)
        self.initialised |= detected
        self.t_seen = np.where(detected, t, self.t_seen)
        self.t = np.full(len(self.t), t, dtype=float)
        self.fresh = detected & ~restart

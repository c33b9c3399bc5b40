"""The paper's tracking controller for a whole fleet in one vectorised step.

Per robot: the kinematic law (3.1–3.2) gives the reference velocity ``x_cr'`` from the
reference point and the measured position; its heading and module are the references of the
inverse-dynamics heading law (3.18, with the ``phi_r''`` feed-forward of 3.3/3.4) and speed
law (3.25), which use the online Jacobian estimates. The model observer (2.2) is driven by the
commands actually sent, after saturation. Obstacle avoidance rotates the desired velocity
(3.37) before any of this.

Time is an argument; nothing here does I/O. All arrays are indexed by robot slot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control import kernels
from control.angles import heading_vector
from control.avoidance import ImpedanceAvoidance
from control.observer import MatchedRate, VelocityObserver
from control.params import ControllerParams, Gains
from control.safety import Bodies, SafetyLayer


@dataclass(slots=True)
class Measurement:
    """Filtered image-plane state of every robot (from the alpha-beta filters)."""

    pos: np.ndarray  # (N, 2) px
    vel: np.ndarray  # (N, 2) px/s
    phi: np.ndarray  # (N,) rad, coherent
    omega: np.ndarray  # (N,) rad/s
    size: np.ndarray  # (N,) px, apparent marker side
    fresh: np.ndarray  # (N,) bool, a detection updated the filter this step
    lost: np.ndarray  # (N,) bool, no usable pose: command stop
    shape: np.ndarray | None = None  # (N, 3) px², apparent marker shapes (safety.extent)


@dataclass(slots=True)
class Targets:
    """Reference of every robot: position, velocity, acceleration; inactive robots stop."""

    p: np.ndarray  # (N, 2)
    v: np.ndarray  # (N, 2)
    a: np.ndarray  # (N, 2)
    active: np.ndarray  # (N,) bool


@dataclass(slots=True)
class Command:
    u_left: np.ndarray
    u_right: np.ndarray
    err_px: np.ndarray  # measured tracking error |x_d - x_c|, px
    avoiding: np.ndarray  # bool


class FleetController:
    """State and step of the controller for N robots."""

    def __init__(self, n: int, params: ControllerParams | None = None) -> None:
        self.n = n
        self.params = p = params or ControllerParams()
        self.gains = np.tile(_gain_row(p.gains), (n, 1))  # k1 k2 k3 k a
        self.adapt = np.full(n, p.gains.adapt)
        self.observer = VelocityObserver(n, p.model.T_v, p.model.T_w)
        self.matched: MatchedRate | None = None  # rows: linear, angular
        self.jv = np.full(n, p.model.jv0)
        self.jw = np.full(n, p.model.jw0)
        est = p.estimator  # update_jacobian's constants as (2, 1) columns: rows v, omega
        self._estimator_rows = (
            _column(est.alpha_v, est.alpha_w), _column(est.eps_v, est.eps_w),
            _column(est.excite_v, est.excite_w),
            (_column(est.jv_min, est.jw_min), _column(est.jv_max, est.jw_max)),
        )  # fmt: skip
        self.avoid = ImpedanceAvoidance(n, p.avoidance)
        self.safety = SafetyLayer(n, p.safety)
        self._no_bodies = Bodies.none()  # others, when there are none (not rebuilt per step)
        self.detour = np.zeros(n)  # rad, right turn added while the barrier holds a robot
        sp = self.params.safety  # the right turns tried, 30° apart up to detour_max
        self._turns = np.radians(np.arange(30.0, np.degrees(sp.detour_max) + 1.0, 30.0))
        self.phi_r = np.full(n, np.nan)
        self.phi_r_rate_lp = np.zeros(n)
        self.phi_r_acc = np.zeros(n)
        self._primed = np.zeros(n, bool)
        self.u_plus = np.zeros(n)
        self.u_minus = np.zeros(n)
        self._law_prm: np.ndarray | None = None  # _law's constants, as the kernel takes them
        self._est_prm: np.ndarray | None = None  # and _estimate's
        self._no_matched = np.zeros((2, n))  # (no matched filter: the kernel's unused state)
        self._no_matched_gains = self._matched_gains = np.ones((2, 2))

    def set_gains(self, slot: int, gains: Gains) -> None:
        self.gains[slot] = _gain_row(gains)
        self.adapt[slot] = gains.adapt

    def set_jacobians(self, slot: int, jv: float, jw: float) -> None:
        self.jv[slot] = jv
        self.jw[slot] = jw

    def match_measurement_filter(
        self, pos_gains: tuple[float, float], heading_gains: tuple[float, float]
    ) -> None:
        """Tells the estimator which alpha-beta gains filtered the measured rates."""
        (a_v, b_v), (a_w, b_w) = pos_gains, heading_gains
        self.matched = MatchedRate((2, self.n), _column(a_v, a_w), _column(b_v, b_w))
        self._matched_gains = np.hstack([_column(a_v, a_w), _column(b_v, b_w)])

    def step(
        self,
        meas: Measurement,
        ref: Targets,
        obstacles: np.ndarray,
        dt: float,
        others: Bodies | None = None,
        avoid_ignore: np.ndarray | None = None,
    ) -> Command:
        """One step for every robot; ``others``: robots this controller does not drive;
        ``avoid_ignore`` (N, N + M): robot-robot and robot-obstacle pairs the impedance leaves
        out (never the safety layer)."""
        usable = ~meas.lost
        go = usable & ref.active
        heading = heading_vector(meas.phi)
        vel = meas.vel  # signed along the heading (einsum's floats, by components)
        v_meas = vel[:, 0] * heading[:, 0] + vel[:, 1] * heading[:, 1]

        # Jacobian estimation (3.15, 3.17): image velocities vs the model's, fresh data only.
        learn = self.adapt & usable & meas.fresh
        self.jv, self.jw = self._estimate(v_meas, meas.omega, learn, dt)

        # The barrier's constraints first: its distances serve the impedance too.
        self.safety.prepare(meas.pos, meas.size, meas.vel, usable, go,
                            others or self._no_bodies, obstacles, meas.shape)  # fmt: skip
        # Avoidance (3.34–3.38): a rotated desired velocity, integrated into an offset.
        offset, offset_rate = self.avoid.step(
            meas.pos, meas.phi, meas.size, ref.v, go, obstacles, dt, meas.vel, avoid_ignore,
            heading, self.safety.near,
        )  # fmt: skip
        # Kinematic law (3.1–3.2) and its exact time derivative, towards the shifted reference.
        f64 = kernels.f64
        v_cr, a_cr = kernels.reference_velocity(
            f64(ref.p), f64(ref.v), f64(ref.a), f64(offset), f64(offset_rate), f64(meas.pos),
            f64(meas.vel), f64(self.gains),
        )  # fmt: skip
        # Where the barrier would hold a robot back along the way it wants to go, it takes
        # the first way to its right that is open: one passing side for everyone, so a jam
        # unwinds as a roundabout instead of a standstill.
        speed, probes = self._detour_probes(v_cr)
        self.safety.judge(heading, probes)
        self.detour = self._detour(speed, self.safety.probed, go, dt)
        # rotate_image(v_cr, -detour) and the same of a_cr: one rotation, by components
        vx, vy, ax, ay, v_r = kernels.turn_right(v_cr, a_cr, f64(self.detour))
        phi_new = np.arctan2(-vy, vx)
        # phi_r'' needs a third derivative of the pose: a filtered derivative of phi_r'.
        # Heading law (3.18) and speed law (3.25), inverse dynamics with Ĵ (K = 1).
        phi_r, self.phi_r_rate_lp, self.phi_r_acc, u_plus, u_minus = self._law(
            vx, vy, ax, ay, v_r, phi_new, meas, v_meas, dt)  # fmt: skip
        # The safety layer bounds the speed along the heading; turning stays free.
        u_plus = np.where(go, self.safety.apply(u_plus * self.jv) / self.jv, 0.0)
        u_plus, u_minus, u_left, u_right = self._mix(u_plus, u_minus, go)
        self.u_plus, self.u_minus = u_plus, u_minus
        self.observer.advance(u_plus, u_minus, dt)
        self.phi_r = np.where(usable, phi_r, self.phi_r)
        self._primed = go.copy()  # a robot that stops restarts its filtered derivative
        err = np.hypot(*(ref.p - meas.pos).T)
        off = np.sqrt(offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1])  # |offset|
        avoiding = (np.abs(self.avoid.psi) > 1e-3) | (off > 1.0)
        return Command(u_left, u_right, err, avoiding & go)

    def _estimate(self, v_meas: np.ndarray, omega: np.ndarray, learn: np.ndarray, dt: float):
        """The new ``(jv, jw)``: both estimates in one update (``jacobian.update_jacobian``,
        rows v and omega, each with its own constants), the observer's rates seen through
        the measurement's filter first where it is known (``observer.MatchedRate``)."""
        f64, m = kernels.f64, self.matched
        if self._est_prm is None:
            alpha, eps, excite, (lo, hi) = self._estimator_rows
            self._est_prm = np.hstack([alpha, eps, excite, lo, hi]).astype(float)
        if m is None:
            state = (False, *(self._no_matched,) * 4, self._no_matched_gains)
        else:  # the kernel updates the filter's arrays in place
            state = (True, *m.arrays(), self._matched_gains)
        return kernels.jacobian_update(
            f64(self.jv), f64(self.jw), f64(v_meas), f64(omega), f64(self.observer.v_w),
            f64(self.observer.w_w), kernels.flags(learn), self._est_prm, *state, float(dt),
        )  # fmt: skip

    def _law(self, vx, vy, ax, ay, v_r, phi_new, meas: Measurement, v_meas, dt: float):
        """``(phi_r, phi_r_rate_lp, phi_r_acc, u_plus, u_minus)``: the reference heading
        (held while the reference velocity is below ``v_r_min``), its rate's filtered
        derivative (restarted for a robot that was stopped) and the inverse-dynamics
        heading and speed laws (3.18, 3.25) with the estimated Jacobians, unsaturated."""
        p = self.params
        if self._law_prm is None:
            m = p.model
            self._law_prm = np.array([p.v_r_min, p.phi_r_rate_max, p.phi_dd_tau, m.T_w, m.T_v])
        f64 = kernels.f64
        return kernels.heading_speed_law(
            f64(vx), f64(vy), f64(ax), f64(ay), f64(v_r), f64(phi_new), f64(self.phi_r),
            f64(meas.phi), f64(meas.omega), f64(v_meas), kernels.flags(self._primed),
            f64(self.phi_r_rate_lp), f64(self.jv), f64(self.jw), f64(self.gains),
            self._law_prm, float(dt),
        )  # fmt: skip

    def _mix(self, u_plus: np.ndarray, u_minus: np.ndarray, go: np.ndarray):
        """``(u_plus, u_minus, u_left, u_right)``: saturated with heading priority
        (``control.mixing.saturate``, ``u_minus`` zero where the robot does not go) and
        mixed to the wheels (``to_wheels``)."""
        return kernels.wheel_commands(
            kernels.f64(u_plus), kernels.f64(u_minus), kernels.flags(go), self.params.model.u_max
        )

    def _detour_probes(self, v_cr: np.ndarray):
        """``(speed, probes)`` of the desired velocities: the directions the detour
        asks the barrier about (N, K + 2, 2): straight on, each right turn of ``_turns``,
        and the turn now taken; judged in the safety layer's own pass over its pairs."""
        return kernels.detour_probes(kernels.f64(v_cr), self._turns, self.detour)

    def _detour(self, speed: np.ndarray, allowed: np.ndarray, go: np.ndarray, dt: float):
        """Right turn (rad) of each robot's desired velocity: the smallest of 0, 30°, 60°, …
        ``detour_max`` along which the barrier allows a useful speed (the widest when none
        does). A turn that still works is kept, relaxing towards the first open one at
        ``detour_decay``, so the choice does not chatter from frame to frame. ``allowed``
        (N, K + 2): the barrier's highest speeds along the probes of ``_detour_probes``."""
        sp = self.params.safety
        return kernels.detour_choice(
            speed, kernels.f64(allowed), kernels.flags(go), self.detour, self._turns,
            sp.detour_min_ratio, sp.detour_min_speed, sp.detour_decay, float(dt),
        )  # fmt: skip


def _column(v: float, w: float) -> np.ndarray:
    """A (2, 1) column of a linear and an angular constant (broadcasts over rows v, omega)."""
    return np.array([[v], [w]], float)


def _gain_row(g: Gains) -> np.ndarray:
    return np.array([g.k1, g.k2, g.k3, g.k, g.a], float)

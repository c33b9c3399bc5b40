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
from control.avoidance import ImpedanceAvoidance
from control.observer import MatchedRate, VelocityObserver
from control.params import ControllerParams, Gains
from control.safety import Bodies, SafetyLayer

_NO_SHAPE = np.zeros((0, 3))  # no marker shapes given: isotropic ones (safety.isotropic)
_NO_IGNORE = np.zeros((0, 0), bool)  # no pairs left out of the impedance
_I64 = np.dtype(np.int64)  # the safety layer's groups, as the kernel takes them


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
        self._no_others = _bodies(Bodies.none())  # others, when there are none (built once)
        self.detour = np.zeros(n)  # rad, right turn added while the barrier holds a robot
        sp = self.params.safety  # the right turns tried, 30° apart up to detour_max
        self._turns = np.radians(np.arange(30.0, np.degrees(sp.detour_max) + 1.0, 30.0))
        self.phi_r = np.full(n, np.nan)
        self.phi_r_rate_lp = np.zeros(n)
        self.phi_r_acc = np.zeros(n)
        self._primed = np.zeros(n, bool)
        self.u_plus = np.zeros(n)
        self.u_minus = np.zeros(n)
        # the constants of the laws, the estimator and the detour, as the kernels take them
        self._law_prm, self._est_prm, self._detour_prm = self._constants()
        self._no_matched = np.zeros((2, n))  # (no matched filter: the kernel's unused state)
        self._matched_gains = np.ones((2, 2))  # (and its unused gains)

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
        out (never the safety layer).

        The whole step is two compiled calls (``kernels.control_plan``, then
        ``kernels.control_command``) around numpy's arctan2 of the reference velocity
        (numba's atan2 differs from numpy's vectorised one in the last bit now and then; in
        the kernel's object mode it costs more than the second call). In this order:

        - Jacobian estimation (3.15, 3.17): image velocities vs the model's, fresh data only;
          both estimates in one update (``jacobian.update_jacobian``, rows v and omega, each
          with its own constants), the observer's rates seen through the measurement's
          filter first where it is known (``observer.MatchedRate``).
        - The barrier's constraints (``SafetyLayer``): its distances serve the impedance too.
        - Avoidance (3.34–3.38, ``ImpedanceAvoidance``): a rotated desired velocity,
          integrated into an offset of the reference.
        - The kinematic law (3.1–3.2) and its exact time derivative, towards the shifted
          reference.
        - The detour: where the barrier would hold a robot back along the way it wants to
          go, it takes the first way to its right that is open: one passing side for
          everyone, so a jam unwinds as a roundabout instead of a standstill. The barrier
          is asked about straight on, each right turn of ``_turns`` (30°, 60°, …
          ``detour_max``) and the turn now taken; the smallest turn along which it allows
          a useful speed is taken (the widest when none does). A turn that still works is
          kept, relaxing towards the first open one at ``detour_decay``, so the choice does
          not chatter from frame to frame.
        - The heading law (3.18) and the speed law (3.25), inverse dynamics with Ĵ (K = 1):
          the reference heading is held while the reference velocity is below ``v_r_min``;
          ``phi_r''`` needs a third derivative of the pose: a filtered derivative of
          ``phi_r'``, restarted for a robot that was stopped.
        - The safety layer bounds the speed along the heading; turning stays free.
        - Saturation with heading priority (``control.mixing.saturate``, ``u_minus`` zero
          where the robot does not go), the wheels (``to_wheels``), and the observer driven
          by what was sent.
        """
        asc, f8, b1 = np.ascontiguousarray, kernels.F64, kernels.BOOL  # kernels.f64, flags
        n = len(meas.pos)
        sf, av, ob, m = self.safety, self.avoid, self.observer, self.matched
        safety_on = sf.p.enabled and n > 0
        obstacles = asc(obstacles, f8).reshape(-1, 3)
        state = (False, *(self._no_matched,) * 4) if m is None else (True, *m.arrays())
        dt = float(dt)
        pos, phi, omega = asc(meas.pos, f8), asc(meas.phi, f8), asc(meas.omega, f8)
        gains = asc(self.gains, f8)
        # (the state only the kernels write goes in as it is: their own float64 arrays)
        plan, near, probed, starts, nrm, rhs, bits = kernels.control_plan(
            pos, asc(meas.vel, f8), phi, omega, asc(meas.size, f8), asc(meas.fresh, b1),
            asc(meas.lost, b1), _NO_SHAPE if meas.shape is None else asc(meas.shape, f8),
            meas.shape is not None, asc(ref.p, f8), asc(ref.v, f8), asc(ref.a, f8),
            asc(ref.active, b1), obstacles, dt,
            *(self._no_others if others is None else _bodies(others)),
            _NO_IGNORE if avoid_ignore is None else asc(avoid_ignore, b1),
            avoid_ignore is not None, asc(self.jv, f8), asc(self.jw, f8), ob.v_w, ob.w_w,
            asc(self.adapt, b1), self._est_prm, *state, self._matched_gains, gains, safety_on,
            asc(sf.rank, f8), asc(sf.group, _I64), sf.constants(), av.x_a, av.x_a_dot,
            av.psi, av.offset, av.constants(), self.detour, self._turns, self._detour_prm,
        )  # fmt: skip
        phi_new = np.arctan2(plan[kernels.PLAN_NEG_VY], plan[kernels.PLAN_VX])
        kernels.control_command(
            plan, bits, phi_new, phi, omega, self._primed, self.phi_r, self.phi_r_rate_lp,
            gains, self._law_prm, dt, self.params.model.u_max, ob.v_w, ob.w_w, *ob.gains(dt),
        )  # fmt: skip
        (self.jv, self.jw, x_a, x_a_dot, psi, force, clearance, min_gap, lo, hi, self.detour,
         err, self.phi_r, self.phi_r_rate_lp, self.phi_r_acc, self.u_plus, self.u_minus, u_left,
         u_right) = plan[: kernels.STEP_KEPT]  # the rows of kernels.PLAN_*, CMD_*
        # the flags PLAN_GO (primed: a robot that stops restarts its filtered derivative),
        # PLAN_AVOIDING and CMD_BINDING
        self._primed, avoiding, binding = bits[kernels.PLAN_GO :]
        av.keep(x_a, x_a_dot, psi, force, clearance)
        sf.keep(n, near if safety_on else None, starts, nrm, rhs, min_gap, lo, hi, probed,
                binding)  # fmt: skip
        return Command(u_left, u_right, err, avoiding)

    def _constants(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The constants of the laws (v_r_min, phi_r_rate_max, phi_dd_tau, T_w, T_v), of the
        estimator (rows v, omega: alpha, eps, excite, bounds) and of the detour (min_ratio,
        min_speed, decay), as the kernels take them."""
        p = self.params
        m, sp = p.model, p.safety
        alpha, eps, excite, (lo, hi) = self._estimator_rows
        return (np.array([p.v_r_min, p.phi_r_rate_max, p.phi_dd_tau, m.T_w, m.T_v]),
                np.hstack([alpha, eps, excite, lo, hi]).astype(float),
                np.array([sp.detour_min_ratio, sp.detour_min_speed, sp.detour_decay]))  # fmt: skip


def _bodies(b: Bodies) -> tuple:
    """``b`` as ``kernels.control_plan`` takes other robots: pos, vel, size, shape, whether
    the shape is given, rank, yields."""
    f64 = kernels.f64
    shape = _NO_SHAPE if b.shape is None else f64(b.shape)
    return (f64(b.pos), f64(b.vel), f64(b.size), shape, b.shape is not None, f64(b.rank),
            kernels.flags(b.yields))  # fmt: skip


def _column(v: float, w: float) -> np.ndarray:
    """A (2, 1) column of a linear and an angular constant (broadcasts over rows v, omega)."""
    return np.array([[v], [w]], float)


def _gain_row(g: Gains) -> np.ndarray:
    return np.array([g.k1, g.k2, g.k3, g.k, g.a], float)

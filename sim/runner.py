"""Lockstep scenario runner: camera -> estimation -> controller -> physics, deterministic.

The same cores the realtime service runs, wired directly: one step per camera frame, no
clocks, no threads, seeded noise. It records what the paper's figures show and the metrics of
``report.json`` (DESIGN.md §6).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from control.controller import FleetController, Measurement, Targets
from control.params import ControllerParams, Gains
from control.plan import build_references
from control.specs import Mission
from control.trajectory import Reference
from sim.camera import PinholeCamera
from sim.physics import RobotPhysics
from sim.scenario import Scenario
from sim.world import floor_pose_of
from vision.estimation import EstimatorConfig, PoseEstimator


@dataclass
class History:
    """Per-step records, shape (T, N) or (T, N, 2)."""

    t: list[float] = field(default_factory=list)
    true_pos: list[np.ndarray] = field(default_factory=list)
    ref_pos: list[np.ndarray] = field(default_factory=list)
    meas_pos: list[np.ndarray] = field(default_factory=list)
    v_img: list[np.ndarray] = field(default_factory=list)
    w_img: list[np.ndarray] = field(default_factory=list)
    jv: list[np.ndarray] = field(default_factory=list)
    jw: list[np.ndarray] = field(default_factory=list)
    jv_true: list[np.ndarray] = field(default_factory=list)
    jw_true: list[np.ndarray] = field(default_factory=list)
    psi: list[np.ndarray] = field(default_factory=list)
    force: list[np.ndarray] = field(default_factory=list)
    active: list[np.ndarray] = field(default_factory=list)
    floor_xy: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


@dataclass
class RunResult:
    scenario: Scenario
    history: dict[str, np.ndarray]
    report: dict
    ids: list[int]
    obstacles: np.ndarray
    wall_s: float


class _RobotPlan:
    """A robot's missions in order; the active one gives its reference."""

    def __init__(self, missions: list[Mission]) -> None:
        self.queue = list(missions)
        self.mission: Mission | None = None
        self.ref: Reference | None = None
        self.t0 = 0.0
        self.done: list[tuple[Mission, float]] = []


def controller_params(scn: Scenario) -> ControllerParams:
    c = scn.controller
    gains = Gains(k1=c.k1, k2=c.k2, k3=c.k3, k=c.k, a=c.a, adapt=c.adapt)
    return ControllerParams(
        gains=gains, model=scn.model, estimator=scn.estimator, avoidance=scn.avoidance
    )


def run_scenario(
    scn: Scenario,
    progress: Callable[[float, float], None] | None = None,
    observe: Callable | None = None,
) -> RunResult:
    """Runs ``scn`` in lockstep. ``progress(t, duration)`` is called every few steps.

    ``observe(physics, t, predicted_px) -> (detected, pos, phi, size)`` replaces the ideal
    camera; ``vision = "pixels"`` plugs in the renderer, the detector and the ROI tracker.
    """
    wall0 = time.perf_counter()
    rng = np.random.default_rng(scn.seed)
    geom = scn.camera.geometry()
    cam = PinholeCamera(geom, plane_z=scn.camera.marker_height_m)
    ids = [r.id for r in scn.robots]
    slot = {rid: i for i, rid in enumerate(ids)}
    n = len(ids)
    poses = np.array([floor_pose_of(r, cam) for r in scn.robots], float)
    physics = RobotPhysics(poses, scn.dynamics, np.random.default_rng(rng.integers(2**63)))
    params = controller_params(scn)
    ctrl = FleetController(n, params)
    for i, r in enumerate(scn.robots):
        ctrl.set_jacobians(i, r.jv0 or params.model.jv0, r.jw0 or params.model.jw0)
    tr = scn.tracking
    est = PoseEstimator(
        n,
        EstimatorConfig(
            dt=scn.dt, pos_noise_px=max(scn.camera.noise_px, 0.05),
            pos_accel_px_s2=tr.pos_accel_px_s2,
            heading_noise_rad=max(np.radians(scn.camera.heading_noise_deg), 1e-3),
            heading_accel_rad_s2=tr.heading_accel_rad_s2, lost_after_s=tr.lost_after_s,
        ),
    )  # fmt: skip
    ctrl.match_measurement_filter(*est.cfg.gains())
    obstacles = np.array([[*o.center, o.radius] for o in scn.obstacles], float).reshape(-1, 3)
    if observe is None and scn.vision == "pixels":
        from sim.pixels import PixelCamera

        observe = PixelCamera(
            scn, geom, [r.marker_id if r.marker_id is not None else r.id for r in scn.robots]
        )
    plans = [_RobotPlan([m for m in scn.missions if rid in m.robots]) for rid in ids]
    hist = History()
    steps = round(scn.duration / scn.dt)
    noise_px = scn.camera.noise_px
    noise_h = np.radians(scn.camera.heading_noise_deg)
    marker = scn.camera.marker_side_m
    ref_p = np.zeros((n, 2))
    ref_v = np.zeros((n, 2))
    ref_a = np.zeros((n, 2))
    active = np.zeros(n, bool)
    for k in range(steps + 1):
        t = k * scn.dt
        u_true, v_true, phi_true, jv_true, jw_true = cam.project_pose(
            physics.x, physics.y, physics.theta
        )
        true_pos = np.column_stack([u_true, v_true])
        # --- camera + vision -------------------------------------------------------------
        if observe is None:
            detected = (rng.random(n) >= scn.camera.drop_rate) & cam.in_view(true_pos)
            pos = true_pos + rng.normal(0.0, noise_px, (n, 2))
            phi = phi_true + rng.normal(0.0, noise_h, n)
            size = jv_true * marker
        else:
            detected, pos, phi, size = observe(physics, t, est.predict(t)[0])
        est.update(t, detected, pos, phi, size)
        lost = est.lost
        # --- missions -> references ------------------------------------------------------
        for i, plan in enumerate(plans):
            _advance_plan(plan, t, est.pos, slot, scn, i, ids[i])
            if plan.ref is None:
                active[i] = False
                continue
            s = plan.ref.sample(t - plan.t0)
            ref_p[i], ref_v[i], ref_a[i] = s.p, s.v, s.a
            active[i] = True
        meas = Measurement(
            pos=est.pos, vel=est.vel, phi=est.phi_wrapped, omega=est.omega,
            size=np.maximum(est.size, 1.0), fresh=est.fresh, lost=lost,
        )  # fmt: skip
        cmd = ctrl.step(meas, Targets(ref_p, ref_v, ref_a, active), obstacles, scn.dt)
        # --- record ----------------------------------------------------------------------
        hist.t.append(t)
        hist.true_pos.append(true_pos)
        hist.ref_pos.append(np.where(active[:, None], ref_p, np.nan))
        hist.meas_pos.append(est.pos.copy())
        hist.v_img.append(physics.v * jv_true)
        hist.w_img.append(physics.w * jw_true)
        hist.jv.append(ctrl.jv.copy())
        hist.jw.append(ctrl.jw.copy())
        hist.jv_true.append(jv_true * scn.dynamics.K_v)
        hist.jw_true.append(jw_true * scn.dynamics.K_w)
        hist.psi.append(ctrl.avoid.psi.copy())
        hist.force.append(ctrl.avoid.force.copy())
        hist.active.append(active.copy())
        hist.floor_xy.append(np.column_stack([physics.x, physics.y]))
        hist.u.append(np.column_stack([cmd.u_left, cmd.u_right]))
        if progress is not None and k % 20 == 0:
            progress(t, scn.duration)
        if k < steps:
            physics.step(cmd.u_left, cmd.u_right, scn.dt, scn.substeps)
    if progress is not None:
        progress(scn.duration, scn.duration)
    wall = time.perf_counter() - wall0
    arrays = hist.arrays()
    from sim.report import build_report

    report = build_report(scn, arrays, ids, obstacles, plans, wall)
    return RunResult(scn, arrays, report, ids, obstacles, wall)


def _advance_plan(
    plan: _RobotPlan, t: float, est_pos, slot, scn: Scenario, i: int, rid: int
) -> None:
    """Finishes the active mission when due and starts the next one whose start has come."""
    if plan.mission is not None:
        m = plan.mission
        elapsed = t - plan.t0
        over = m.duration is not None and elapsed >= m.duration
        if not over and plan.ref is not None and plan.ref.finished(elapsed):
            end = plan.ref.sample(elapsed).p
            over = bool(np.hypot(*(end - est_pos[i])) <= scn.arrive_tol_px)
        if over:
            plan.done.append((m, t))
            plan.mission, plan.ref = None, None
    if plan.mission is None and plan.queue:
        m = plan.queue[0]
        start = m.start or 0.0
        if t >= start:
            plan.queue.pop(0)
            positions = {rid: tuple(est_pos[slot[rid]]) for rid in m.robots}
            refs = build_references(m, positions)
            # A multi-robot mission starts for every robot at once: the runner treats each
            # robot's copy independently, they share t0 because they share start times.
            plan.mission, plan.ref, plan.t0 = m, refs[rid], max(t, start)

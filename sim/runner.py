"""Lockstep scenario runner: world -> vision -> missions -> fleet core -> physics.

The same pieces the realtime service runs, called directly: the simulated world of
``SimWorld.from_scenario``, vision's one per-frame step (``VisionStep``: ideal detections
with noise, or rendered frames through the detector and ROI tracker), the pure
``MissionManager`` (one queueing rule, one meaning of ``start``, one completion rule) and the
pure ``FleetCore`` (the controller component's step). Only the clock differs: simulated
seconds from 0, one step per camera frame, no threads, seeded noise. It records what the
paper's figures show and the metrics of ``report.json``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.errors import BadInput
from control.fleet_core import FleetCore, ReceivedPose
from control.messages import MissionState
from control.missions import MissionManager
from sim.camera import ideal_sightings
from sim.scenario import Scenario
from sim.world import SimWorld
from vision.pipeline import Sightings, VisionStep, tracker_for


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
    floor_xy: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)
    # The robot states the core reported (the report's blocked robots and times to goal); a
    # robot without a state this step keeps its last mode. Python rows while running (a
    # list's copy is cheaper than an array's), arrays of str and bool in ``arrays``.
    mode: list[list[str]] = field(default_factory=list)
    mission_id: list[list[str]] = field(default_factory=list)  # "" without a mission
    mission_done: list[list[bool]] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The records as arrays, and ``active`` (T, N): the robots with a reference."""
        kinds = {"mode": str, "mission_id": str, "mission_done": bool}
        out = {k: np.asarray(v, kinds.get(k)) for k, v in self.__dict__.items()}
        out["active"] = np.isfinite(out["ref_pos"][..., 0])
        return out


@dataclass
class RunResult:
    scenario: Scenario
    history: dict[str, np.ndarray]
    report: dict
    ids: list[int]
    obstacles: np.ndarray
    wall_s: float
    missions: dict[str, MissionState] = field(default_factory=dict)


def obstacle_array(scn: Scenario) -> np.ndarray:
    """The scenario's static obstacles as rows (x, y, radius), px."""
    return np.array([[*o.center, o.radius] for o in scn.obstacles], float).reshape(-1, 3)


def run_scenario(
    scn: Scenario, progress: Callable[[float, float], None] | None = None
) -> RunResult:
    """Runs ``scn`` in lockstep. ``progress(t, duration)`` is called every few steps."""
    wall0 = time.perf_counter()
    rng = np.random.default_rng((scn.seed, 1))  # camera noise: not the physics' stream
    pixels = scn.vision == "pixels"
    world = SimWorld.from_scenario(scn, render=pixels)
    ids = world.ids
    n = len(ids)
    shape = (scn.camera.height, scn.camera.width)
    tracker = tracker_for(scn.detector, world.marker_ids, frame_shape=shape) if pixels else None
    vision = VisionStep(ids, scn.estimator_config(), markers=world.marker_ids, tracker=tracker)
    core = FleetCore(scn.robot_setups(), scn.controller_params(),
                     measurement_gains=vision.measurement_gains, settings=scn.core_settings())  # fmt: skip
    obstacles = obstacle_array(scn)
    core.set_obstacles(obstacles)
    manager = MissionManager(ids, scn.cameras)
    for m in scn.mission_list():
        state = manager.submit(m, 0.0)
        if state.status == "rejected":  # parse_scenario checks first; code-built ones too
            raise BadInput(f"{scn.name}: mission {m.id}: {state.detail}")
    missions: dict[str, MissionState] = {}
    latest: dict[int, ReceivedPose] = {}
    hist = History()
    steps = round(scn.duration / scn.dt)
    noise_px = scn.camera.noise_px
    noise_h = np.radians(scn.camera.heading_noise_deg)
    marker_side = scn.camera.marker_side_m
    k_v = scn.dynamics.K_v
    drop_rate = scn.camera.drop_rate
    width, height = float(world.geometry.width), float(world.geometry.height)  # in_view's
    slot = {rid: i for i, rid in enumerate(ids)}
    mode, mission_id = ["idle"] * n, [""] * n
    for k in range(steps + 1):
        t = k * scn.dt
        truth = world.truth(t, None if pixels else marker_side)
        # --- camera + vision: the driver's one difference is where sightings come from ----
        if pixels:
            true_pos = np.column_stack([truth.u, truth.v])
            sightings = vision.track(world.frame(t), t)  # None: unusable, skipped as live
        else:
            draw, pos_noise = rng.random(n), rng.normal(0.0, noise_px, (n, 2))
            seen, true_pos, pos, phi, size, shape = ideal_sightings(
                truth.u, truth.v, truth.phi, truth.jv, truth.shape, draw, drop_rate, pos_noise,
                rng.normal(0.0, noise_h, n), width, height, k_v, marker_side,
            )  # fmt: skip
            sightings = Sightings(seen, pos, phi, size, shape=shape)
        for pose in vision.observe(t, sightings, k) if sightings is not None else ():
            latest[pose.rid] = ReceivedPose(pose, t)
        # --- missions -> assignments, then the fleet step -----------------------------
        _apply(manager.tick(t), core, missions)
        out = core.update(latest, k, t)
        guard = core.watchdog(latest, t)
        done = [False] * n
        states = (*out.states, *guard.states)
        manager.on_robot_states(states, t)
        for state in states:
            j = slot[state.rid]
            mode[j], mission_id[j] = state.mode, state.mission_id or ""
            done[j] = done[j] or bool(state.mission_done)
        world.command_many([(c.rid, c.u_left, c.u_right) for c in (*out.commands, *guard.commands)])
        # --- record --------------------------------------------------------------------
        rec = out.record
        hist.t.append(t)
        hist.true_pos.append(true_pos)
        hist.ref_pos.append(rec.ref_p)
        hist.meas_pos.append(vision.est.pos.copy())
        hist.v_img.append(truth.v_img)
        hist.w_img.append(truth.w_img)
        hist.jv.append(rec.jv)
        hist.jw.append(rec.jw)
        hist.jv_true.append(truth.jv)
        hist.jw_true.append(truth.jw)
        hist.psi.append(rec.psi)
        hist.force.append(rec.force)
        hist.floor_xy.append(truth.floor[:, :2].copy())
        hist.u.append(world.u.copy())
        hist.mode.append(mode.copy())
        hist.mission_id.append(mission_id.copy())
        hist.mission_done.append(done)
        if progress is not None and k % 20 == 0:
            progress(t, scn.duration)
        if k < steps:
            world.advance(scn.dt, scn.substeps)
    _apply(manager.tick(steps * scn.dt), core, missions)
    if progress is not None:
        progress(scn.duration, scn.duration)
    wall = time.perf_counter() - wall0
    arrays = hist.arrays()
    from sim.report import build_report

    report = build_report(scn, arrays, ids, obstacles, missions, wall)
    return RunResult(scn, arrays, report, ids, obstacles, wall, missions)


def _apply(outbox, core: FleetCore, missions: dict[str, MissionState]) -> None:
    """The mission manager's changes: assignments to the core, states to the record."""
    for rid, assignment in outbox.assignments.items():
        core.set_assignment(rid, assignment)
    for state in outbox.missions:
        missions[state.id] = state

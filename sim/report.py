"""Metrics of a lockstep run -> ``report.json`` (docs/SCENARIOS.md, contract).

Errors are image-plane distances between the reference and the TRUE robot position (not the
measured one), over ``t >= settle`` while the robot has a mission. Collisions are judged on
the floor from the simulator's ground truth: robot bodies against each other, and against the
static obstacles back-projected onto the floor with the scenario's camera (an obstacle is an
image circle; its floor footprint is the region that circle covers).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from control.messages import MissionState
from control.missions import is_finite
from sim.camera import PinholeCamera
from sim.scenario import Scenario

RIM_POINTS = 96  # an obstacle's rim on the floor: a polygon of this many back-projected points


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def build_report(
    scn: Scenario,
    h: dict[str, np.ndarray],
    ids,
    obstacles,
    missions: Mapping[str, MissionState],
    wall_s: float,
    t0: float = 0.0,
) -> dict:
    """``missions``: the mission manager's last state of each mission (by id); ``t0``: the
    clock of the run's origin (0 in lockstep, the UNIX time of the start in real time)."""
    t = h["t"]
    err = np.linalg.norm(h["ref_pos"] - h["true_pos"], axis=2)  # (T, N), NaN when idle
    settled = t >= scn.settle
    robots: dict[str, dict] = {}
    arrivals: list[float] = []
    finite_missions = 0
    for i, rid in enumerate(ids):
        e = err[settled, i]
        e = e[np.isfinite(e)]
        clearance = None
        if len(obstacles):
            d = np.linalg.norm(h["true_pos"][:, i, None, :] - obstacles[None, :, :2], axis=2)
            clearance = _num((d - obstacles[None, :, 2]).min())
        mine = [m for m in scn.mission_list() if rid in m.robots]
        arrived, arrival_s = _arrival(mine, missions, t0)
        time_to_goal = _time_to_goal(h, i, mine, missions, t0)
        if arrived is not None:
            finite_missions += 1
            if arrived:
                arrivals.append(arrival_s)
        robots[str(rid)] = {
            "rms_err_px": _num(np.sqrt(np.mean(e * e))) if len(e) else None,
            "max_err_px": _num(e.max()) if len(e) else None,
            "final_err_px": _num(e[-1]) if len(e) else None,
            "jv": _num(h["jv"][-1, i]),
            "jw": _num(h["jw"][-1, i]),
            "jv_true": _num(h["jv_true"][-1, i]),
            "jw_true": _num(h["jw_true"][-1, i]),
            "min_obstacle_clearance_px": clearance,
            "recovery_s": _recovery(t, err[:, i], h["ref_pos"][:, i], obstacles, scn),
            "arrived": arrived,
            "arrival_s": arrival_s,
            "time_to_goal_s": time_to_goal,
        }
    fleet = _fleet(h, scn, obstacles)
    fleet["blocked"] = _blocked(h, ids, missions, t0)
    fleet["all_arrived"] = (len(arrivals) == finite_missions) if finite_missions else None
    fleet["makespan_s"] = _num(max(arrivals)) if arrivals else None
    return {
        "name": scn.name,
        "duration": scn.duration,
        "wall_s": round(wall_s, 4),
        "realtime_factor": round(scn.duration / max(wall_s, 1e-9), 2),
        "robots": robots,
        "fleet": fleet,
    }


def _arrival(mine, states: Mapping[str, MissionState], t0: float):
    """Finite missions without a duration (polynomial, non-looping waypoints, goto) arrive
    when the mission manager completed them; others don't arrive at all."""
    finite = [m for m in mine if m.duration is None and is_finite(m)]
    if not finite:
        return None, None
    times = []
    for m in finite:
        st = states.get(m.id)
        if st is None or st.status != "completed" or st.t_end is None:
            return False, None
        times.append(st.t_end - t0)
    return True, round(max(times), 3)


def _time_to_goal(h, i: int, mine, states: Mapping[str, MissionState], t0: float):
    """Seconds from the start of the robot's last finite mission to the first step its state
    reported ``mission_done`` for it; None without one, before it, or without recorded states
    (a realtime history)."""
    finite = [m for m in mine if m.duration is None and is_finite(m)]
    if not finite or "mission_done" not in h:
        return None
    m = finite[-1]
    st = states.get(m.id)
    if st is None or st.t_start is None:
        return None
    done = np.flatnonzero(h["mission_done"][:, i] & (h["mission_id"][:, i] == m.id))
    if not len(done):
        return None
    return round(float(h["t"][done[0]] - (st.t_start - t0)), 3)


def _blocked(h, ids, states: Mapping[str, MissionState], t0: float) -> list[int] | None:
    """Robots whose controller reported ``blocked`` at the end, or at any time during a mission
    of theirs that failed; None when the history has no robot states (a realtime one)."""
    if "mode" not in h:
        return None
    mode, t = h["mode"], h["t"]
    out = set()
    for i, rid in enumerate(ids):
        if len(t) and mode[-1, i] == "blocked":
            out.add(rid)
    for st in states.values():
        if st.status != "failed" or st.t_start is None:
            continue
        end = math.inf if st.t_end is None else st.t_end - t0
        during = (t >= st.t_start - t0) & (t <= end)
        for rid in st.robots:
            if rid in ids and (mode[during, ids.index(rid)] == "blocked").any():
                out.add(rid)
    return sorted(out)


def _recovery(t, err, ref, obstacles, scn: Scenario) -> float | None:
    """Seconds from the moment the reference leaves an obstacle's repulsive zone until the
    error is under 3 px for good; None when the reference never came near an obstacle."""
    if not len(obstacles):
        return None
    d = np.linalg.norm(ref[:, None, :] - obstacles[None, :, :2], axis=2) - obstacles[None, :, 2]
    near = np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1) < scn.avoidance.d_max
    if not near.any():
        return None
    k_pass = int(np.nonzero(near)[0][-1]) + 1
    if k_pass >= len(t):
        return None
    bad = np.nonzero(~(err[k_pass:] < 3.0))[0]
    if not len(bad):
        return 0.0
    if bad[-1] == len(err) - k_pass - 1:
        return _num(math.inf)
    return round(float(t[k_pass + bad[-1] + 1] - t[k_pass]), 3)


def _onsets(touching: np.ndarray) -> int:
    """Contact onsets along axis 0: a contact at the first step counts, then each new one."""
    if not len(touching):
        return 0
    return int(touching[0].sum() + (touching[1:] & ~touching[:-1]).sum())


def obstacle_clearance_m(scn: Scenario, floor_xy: np.ndarray, obstacles) -> np.ndarray:
    """Floor distance (m) from each robot body's edge to each obstacle's footprint, shape
    (T, N, O); negative: they overlap. The footprint is the obstacle's image circle
    back-projected onto the floor (a polygon of ``RIM_POINTS``), ground truth from the
    scenario's camera; the controller never sees it."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 3)
    T, N = floor_xy.shape[:2]
    out = np.full((T, N, len(obstacles)), np.inf)
    if not len(obstacles) or not T:
        return out
    cam = PinholeCamera(scn.camera.geometry())  # the floor plane, z = 0
    ang = np.linspace(0.0, 2.0 * np.pi, RIM_POINTS, endpoint=False)
    uv = cam.project(floor_xy.reshape(-1, 2))
    g = scn.camera
    w_floor = cam.H_inv[2] @ (g.width / 2.0, g.height / 2.0, 1.0)  # the image centre: floor
    p = floor_xy.reshape(-1, 2)
    for j, (cx, cy, r) in enumerate(obstacles):
        rim_px = np.column_stack([cx + r * np.cos(ang), cy + r * np.sin(ang)])
        w = rim_px @ cam.H_inv[2, :2] + cam.H_inv[2, 2]
        if not (w * w_floor > 0).all():  # the circle reaches above the horizon: no footprint
            continue
        a = cam.back_project(rim_px)
        b = np.roll(a, -1, axis=0)
        ab = b - a
        ap = p[:, None, :] - a[None]
        s = np.clip((ap * ab).sum(2) / np.maximum((ab * ab).sum(1), 1e-18), 0.0, 1.0)
        d = np.linalg.norm(ap - s[..., None] * ab, axis=2).min(axis=1)
        # The camera maps the floor one-to-one onto the picture below the horizon: a centre
        # is inside the footprint exactly when its image is inside the circle.
        inside = np.hypot(uv[:, 0] - cx, uv[:, 1] - cy) < r
        out[:, :, j] = (np.where(inside, -d, d) - scn.dynamics.body_radius).reshape(T, N)
    return out


def _fleet(h, scn: Scenario, obstacles=()) -> dict:
    """Body contacts (robot-robot pairs and robot-obstacle pairs, counted at their onsets) and
    the closest approaches, from the floor ground truth."""
    xy = h["floor_xy"]
    px = h["true_pos"]
    n = xy.shape[1]
    out: dict = {"collisions": 0, "robot_collisions": 0, "obstacle_collisions": 0,
                 "min_pair_distance_m": None, "min_pair_distance_px": None,
                 "min_obstacle_clearance_m": None}  # fmt: skip
    if n >= 2:
        i, j = np.triu_indices(n, 1)  # each pair once: no (T, N, N) matrices to halve
        dm = np.linalg.norm(xy[:, i] - xy[:, j], axis=2)
        dp = np.linalg.norm(px[:, i] - px[:, j], axis=2)
        out["robot_collisions"] = _onsets(dm < 2.0 * scn.dynamics.body_radius)
        out["min_pair_distance_m"] = round(float(dm.min()), 4)
        out["min_pair_distance_px"] = round(float(dp.min()), 2)
    if len(obstacles):
        clear = obstacle_clearance_m(scn, xy, obstacles)
        out["obstacle_collisions"] = _onsets(clear < 0.0)
        finite = clear[np.isfinite(clear)]
        out["min_obstacle_clearance_m"] = round(float(finite.min()), 4) if len(finite) else None
    out["collisions"] = out["robot_collisions"] + out["obstacle_collisions"]
    return out

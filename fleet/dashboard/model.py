"""What the dashboard page shows, as plain JSON-ready values: no zenoh, no web server.

The server hands this module the latest bus values (poses, robot states, assignments,
mission states, obstacles, camera and radio states) and sends the page what it returns.
Everything is in image pixels, as the controller sees it, so the page draws it straight
on the camera picture.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from control.messages import Assignment, MissionState, Obstacle, Pose, RadioState, RobotState
from control.plan import build_references

PATH_POINTS = 240  # samples of a planned path sent to the page
PATH_HORIZON_S = 120.0  # how much of a path that never ends is drawn


def _num(x: float | None, digits: int = 2) -> float | None:
    """A finite number rounded for the page; None for missing or non-finite values."""
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def planned_path(
    assignment: Assignment,
    positions: Mapping[int, tuple[float, float]],
    obstacles: np.ndarray | None = None,
) -> list[list[float]]:
    """The path robot ``assignment.rid`` is asked to follow, sampled in px: its reference
    from the mission start to its end (or one period of a circle, at most
    PATH_HORIZON_S). A goto or swap is planned from ``positions``, where the robots are
    seen as the dashboard first meets the mission, so it can differ from the controller's
    plan by the distance the robots moved before that."""
    refs = build_references(assignment.mission, dict(positions), obstacles)
    ref = refs.get(assignment.rid)
    if ref is None:
        return []
    horizon = ref.end_time if ref.end_time is not None else PATH_HORIZON_S
    traj = assignment.mission.trajectory
    omega = getattr(traj, "omega", None)
    if ref.end_time is None and omega:
        horizon = min(horizon, 2.0 * math.pi / abs(omega))
    if assignment.mission.duration is not None:
        horizon = min(horizon, assignment.mission.duration)
    pts = [ref.sample(float(t)).p for t in np.linspace(0.0, max(horizon, 0.0), PATH_POINTS)]
    return [[round(float(p[0]), 1), round(float(p[1]), 1)] for p in pts]


def link_of(rid: int, radios: Iterable[RadioState], now: float, stale_s: float) -> str:
    """The radio link a robot's commands go out on, in a few words: ``radio0 driving``,
    ``radio0 down``, ``radio0 silent`` (its state is stale) or ``–`` (no radio carries it,
    e.g. commands straight to a simulated world)."""
    for r in radios:
        robot = (r.stats.get("per_robot") or {}).get(str(rid))
        if robot is None:
            continue
        if now - r.t > stale_s:
            return f"{r.radio} silent"
        if not r.connected:
            return f"{r.radio} down"
        return f"{r.radio} {robot.get('state', '?')}"
    return "–"


def robot_row(
    rid: int,
    pose: Pose | None,
    state: RobotState | None,
    link: str,
    now: float,
) -> dict:
    """One robot for the page: where it is (pose), what it does (state) and its link."""
    row: dict = {"rid": rid, "link": link}
    if pose is not None:
        row |= {
            "x": _num(pose.x, 1), "y": _num(pose.y, 1), "phi": _num(pose.phi, 3),
            "size": _num(pose.size, 1), "pose_age_ms": _num((now - pose.t) * 1e3, 0),
        }  # fmt: skip
    if state is not None:
        row |= {
            "mode": state.mode, "mission": state.mission_id, "err": _num(state.err_px, 1),
            "jv": _num(state.jv, 2), "jw": _num(state.jw, 3), "x_d": _num(state.x_d, 1),
            "y_d": _num(state.y_d, 1), "u_left": _num(state.u_left, 2),
            "u_right": _num(state.u_right, 2), "detail": state.detail,
        }  # fmt: skip
        if pose is None and state.x is not None:
            row |= {"x": _num(state.x, 1), "y": _num(state.y, 1)}
    return row


def mission_row(m: MissionState) -> dict:
    return {
        "id": m.id, "status": m.status, "robots": list(m.robots), "detail": m.detail,
        "errors": [{"field": e.field, "code": e.code, "detail": e.detail} for e in m.errors],
        "t_start": m.t_start, "t_end": m.t_end, "t_submit": m.t_submit,
    }  # fmt: skip


def obstacle_row(o: Obstacle) -> dict:
    return {"oid": o.oid, "x": _num(o.x, 1), "y": _num(o.y, 1), "r": _num(o.radius, 1)}


def mission_order(m: MissionState) -> tuple[int, float]:
    """Open missions first, then the rest newest first."""
    open_ = 0 if m.status in ("queued", "underway") else 1
    return open_, -(m.t_submit or m.t_start or 0.0)

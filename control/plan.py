"""From a mission to one reference per robot (trajectory, formation, goto, swap, convoy).

Shared by the lockstep runner and the controller service, so a mission means the same thing
in simulation and on the real fleet.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from control.passage import Gate, gate_points
from control.route import file_delays, plan_way, way_blocked
from control.specs import Mission, WaypointsSpec, swap_shift
from control.trajectory import (
    DelayedRef,
    FormationRef,
    LaterRef,
    Reference,
    make_reference,
    path_speed,
)


def assign_goals(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Goal index for each robot minimising the summed squared distance (Hungarian)."""
    cost = ((positions[:, None, :] - goals[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(positions), int)
    out[rows] = cols
    return out


BULGE = 0.2  # sagitta of a goal path, as a fraction of its length, to its right ...
BULGE_MAX_PX = 40.0  # ... and at most this: enough to pass on the right, not a detour
ARC_POINTS = 12
LANE_WIDEN = 0.12  # a swap's lane swells by this part of its radius midway: room to pass


def _straight(start: np.ndarray, goal: np.ndarray, speed: float) -> Reference:
    """Start to goal at ``speed`` along ``_arc`` (a robot already there gets a 1e-3 px step
    that ends)."""
    if np.hypot(*(goal - start)) < 1e-6:
        return make_reference(WaypointsSpec(points=[tuple(start), tuple(goal + 1e-3)], speed=speed))
    return _waypoints(_arc(start, goal), speed)


def _arc(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Points of a shallow arc from start to goal that bulges to the robot's right as the
    picture is seen: two robots going opposite ways pass each other on the right by plan, and
    many meeting at one point turn it into a roundabout instead of a knot."""
    d = np.hypot(*(goal - start))
    u = (goal - start) / max(d, 1e-9)
    right = np.array([-u[1], u[0]])  # image y is down: (-hy, hx) is to the right
    sag = min(BULGE * d, BULGE_MAX_PX)
    s = np.linspace(0.0, 1.0, ARC_POINTS + 1)
    # a parabola through start and goal with the given sagitta (close to an arc when shallow)
    return start[None, :] + np.outer(s, goal - start) + np.outer(4.0 * sag * s * (1.0 - s), right)


def _waypoints(points: np.ndarray, speed: float) -> Reference:
    return make_reference(WaypointsSpec(points=[tuple(p) for p in points], speed=speed))


def _around(
    start: np.ndarray, goal: np.ndarray, centre: np.ndarray, speed: float, sense: float
) -> Reference:
    """Start to goal around ``centre`` in the rotational ``sense`` (+1: counter-clockwise as
    the picture is seen), angle and radius interpolated together, the lane widened midway by
    ``LANE_WIDEN``. Every robot of a swap circles the same centre the same way, so no two
    paths meet head-on, and robots on a ring turn together as one wheel."""
    a, b = start - centre, goal - centre
    ra, rb = np.hypot(*a), np.hypot(*b)
    if min(ra, rb) < 1e-6:
        return _straight(start, goal, speed)
    sweep = _sweep(a, b, sense)
    k = max(2, int(np.ceil(sweep / (np.pi / 16))))
    s = np.linspace(0.0, 1.0, k + 1)
    r = ra + (rb - ra) * s + LANE_WIDEN * 0.5 * (ra + rb) * np.sin(np.pi * s)
    t = np.arctan2(a[1], a[0]) - sense * sweep * s  # image y is down: counter-clockwise is -
    pts = centre[None, :] + np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
    pts[-1] = goal
    return make_reference(WaypointsSpec(points=[tuple(p) for p in pts], speed=speed))


def _sweep(a: np.ndarray, b: np.ndarray, sense: float) -> float:
    """Angle (rad, in [0, 2 pi)) from ``a`` to ``b`` turning in ``sense`` as seen."""
    ta, tb = np.arctan2(a[1], a[0]), np.arctan2(b[1], b[0])
    return float((sense * (ta - tb)) % (2.0 * np.pi))


def _swap_sense(moves: list[tuple[np.ndarray, np.ndarray]], centre: np.ndarray) -> float:
    """The one rotational sense of a swap: the way its robots turn least in all, counter-
    clockwise as seen on a tie (the antipodal swap), the way keeping others on the right."""
    ccw = sum(_sweep(a - centre, b - centre, 1.0) for a, b in moves)
    cw = sum(_sweep(a - centre, b - centre, -1.0) for a, b in moves)
    return 1.0 if ccw <= cw + 1e-6 else -1.0


def build_references(
    mission: Mission,
    positions: dict[int, tuple[float, float]],
    obstacles: np.ndarray | None = None,
    gates: Sequence[Gate] = (),
) -> dict[int, Reference]:
    """References of the mission's robots; ``positions`` (px, where the robots are as the
    mission starts) are used by ``goto`` and ``swap``; goto paths that would run into the
    static ``obstacles`` (M, 3: cx, cy, r px) are planned around them, or through the lanes
    of a narrow ``gates`` (control.passage)."""
    obstacles = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, float)
    robots = mission.robots
    if mission.trajectory is not None:
        ref = make_reference(mission.trajectory)
        return {rid: ref for rid in robots}
    if mission.formation is not None:
        leader = make_reference(mission.formation.leader)
        return {
            rid: FormationRef(leader, off)
            for rid, off in zip(robots, mission.formation.offsets, strict=True)
        }
    if mission.convoy is not None:
        leader = make_reference(mission.convoy.leader)
        step_s = mission.convoy.gap_px / path_speed(mission.convoy.leader)  # speed > 0: spec
        return {rid: DelayedRef(leader, k * step_s, lead_in=True) for k, rid in enumerate(robots)}
    if mission.swap is not None:
        # Robot i goes to where robot i + shift starts. A robot without a position counts
        # as already at its goal; the robot sent to its start then stays where it is.
        n, shift = len(robots), swap_shift(mission.swap, len(robots))
        known = [positions.get(r) for r in robots]
        moves: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for i, rid in enumerate(robots):
            start, goal = known[i], known[(i + shift) % n]
            if start is None and goal is None:
                continue  # nothing to go by: the robot gets no reference (it stays idle)
            a = np.array(start if start is not None else goal, float)
            b = np.array(goal if goal is not None else start, float)
            moves[rid] = (a, b)
        if not moves:
            return {}
        centre = np.mean([a for a, _ in moves.values()], axis=0)
        sense = _swap_sense(list(moves.values()), centre)
        return {rid: _around(a, b, centre, mission.swap.speed, sense) for rid, (a, b) in moves.items()}
    if mission.goto is None:  # Mission.__post_init__ guarantees one kind
        raise ValueError("mission: one of trajectory, formation, goto, swap, convoy is required")
    goals = np.array(mission.goto.goals, float)
    here = np.array([positions.get(r, goals[i]) for i, r in enumerate(robots)], float)
    order = assign_goals(here, goals) if mission.goto.assign else np.arange(len(goals))
    speed = mission.goto.speed
    # Each robot's way: the arc, or where that runs into an obstacle, a planned way through
    # the field in its right-hand lane; ways through one passage leave one after the other.
    ways, still, gated = {}, set(), set()
    for i, rid in enumerate(robots):
        start, goal = here[i], goals[order[i]]
        if np.hypot(*(goal - start)) < 1e-6:
            still.add(rid)
            continue
        via = gate_points(start, goal, list(gates))
        if via:  # through a narrow gate: its lanes, and its queue sets the order
            ways[rid] = np.array([start, *via, goal])
            gated.add(rid)
            continue
        arc = _arc(start, goal)
        planned = plan_way(start, goal, obstacles) if way_blocked(arc, obstacles) else None
        ways[rid] = arc if planned is None else planned
    moving = [rid for rid in robots if rid not in still and rid not in gated]
    delays = dict(zip(moving, file_delays([ways[r] for r in moving], obstacles, speed), strict=True))
    refs: dict[int, Reference] = {}
    for i, rid in enumerate(robots):
        if rid in still:
            refs[rid] = _straight(here[i], goals[order[i]], speed)
            continue
        ref = _waypoints(ways[rid], speed)
        later = delays.get(rid, 0.0)
        refs[rid] = LaterRef(ref, later) if later > 0.0 else ref
    return refs

"""From a mission to one reference per robot (trajectory, formation, goto, swap, convoy).

Shared by the lockstep runner and the controller service, so a mission means the same thing
in simulation and on the real fleet.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from control.passage import Gate, gate_points
from control.specs import Mission, WaypointsSpec, swap_shift
from control.trajectory import (
    DelayedRef,
    FormationRef,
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


BULGE = 0.2  # sagitta of a goal path, as a fraction of its length, to its right
ARC_POINTS = 12


def _straight(
    start: np.ndarray, goal: np.ndarray, speed: float, gates: Sequence[Gate] = ()
) -> Reference:
    """Start to goal at ``speed`` along a shallow arc that bulges to the robot's right as the
    picture is seen: two robots going opposite ways pass each other on the right by plan, and
    many meeting at one point turn it into a roundabout instead of a knot. Where the straight
    line runs between the two obstacles of a gate, it takes the gate's lanes instead, on
    straight legs (``control.passage``). (A robot already there gets a 1e-3 px step that
    ends.)"""
    d = np.hypot(*(goal - start))
    if d < 1e-6:
        return make_reference(WaypointsSpec(points=[tuple(start), tuple(goal + 1e-3)], speed=speed))
    u = (goal - start) / d
    right = np.array([-u[1], u[0]])  # image y is down: (-hy, hx) is to the right
    via = gate_points(start, goal, list(gates))
    if via:
        pts = [start, *via, goal]
        return make_reference(WaypointsSpec(points=[tuple(p) for p in pts], speed=speed))
    sag = BULGE * d
    s = np.linspace(0.0, 1.0, ARC_POINTS + 1)
    # a parabola through start and goal with the given sagitta (close to an arc when shallow)
    pts = start[None, :] + np.outer(s, goal - start) + np.outer(4.0 * sag * s * (1.0 - s), right)
    return make_reference(WaypointsSpec(points=[tuple(p) for p in pts], speed=speed))


def build_references(
    mission: Mission, positions: dict[int, tuple[float, float]], gates: Sequence[Gate] = ()
) -> dict[int, Reference]:
    """References of the mission's robots; ``positions`` (px, where the robots are as the
    mission starts) are used by ``goto`` and ``swap``, ``gates`` by their paths."""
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
        refs: dict[int, Reference] = {}
        for i, rid in enumerate(robots):
            start, goal = known[i], known[(i + shift) % n]
            if start is None and goal is None:
                continue  # nothing to go by: the robot gets no reference (it stays idle)
            a = np.array(start if start is not None else goal, float)
            b = np.array(goal if goal is not None else start, float)
            refs[rid] = _straight(a, b, mission.swap.speed, gates)
        return refs
    if mission.goto is None:  # Mission.__post_init__ guarantees one kind
        raise ValueError("mission: one of trajectory, formation, goto, swap, convoy is required")
    goals = np.array(mission.goto.goals, float)
    here = np.array([positions.get(r, goals[i]) for i, r in enumerate(robots)], float)
    order = assign_goals(here, goals) if mission.goto.assign else np.arange(len(goals))
    return {
        rid: _straight(here[i], goals[order[i]], mission.goto.speed, gates)
        for i, rid in enumerate(robots)
    }

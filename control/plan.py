"""From a mission to one reference per robot (trajectory, formation, goto).

Shared by the lockstep runner and the controller service, so a mission means the same thing
in simulation and on the real fleet.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from control.specs import Mission, WaypointsSpec
from control.trajectory import OffsetRef, Reference, make_reference


def assign_goals(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Goal index for each robot minimising the summed squared distance (Hungarian)."""
    cost = ((positions[:, None, :] - goals[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(positions), int)
    out[rows] = cols
    return out


def build_references(
    mission: Mission, positions: dict[int, tuple[float, float]]
) -> dict[int, Reference]:
    """References of the mission's robots; ``positions`` (px) are used by ``goto``."""
    if mission.trajectory is not None:
        ref = make_reference(mission.trajectory)
        return {rid: ref for rid in mission.robots}
    if mission.formation is not None:
        leader = make_reference(mission.formation.leader)
        return {
            rid: OffsetRef(leader, off)
            for rid, off in zip(mission.robots, mission.formation.offsets, strict=True)
        }
    if mission.goto is None:  # Mission.__post_init__ guarantees one of the three
        raise ValueError("mission: one of trajectory, formation, goto is required")
    goals = np.array(mission.goto.goals, float)
    here = np.array([positions.get(r, goals[i]) for i, r in enumerate(mission.robots)], float)
    order = assign_goals(here, goals) if mission.goto.assign else np.arange(len(goals))
    refs: dict[int, Reference] = {}
    for i, rid in enumerate(mission.robots):
        start, goal = here[i], goals[order[i]]
        if np.hypot(*(goal - start)) < 1e-6:
            goal = goal + 1e-3
        spec = WaypointsSpec(points=[tuple(start), tuple(goal)], speed=mission.goto.speed)
        refs[rid] = make_reference(spec)
    return refs

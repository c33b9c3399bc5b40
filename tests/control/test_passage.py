"""Narrow passages (control/passage.py): which gaps are gates, the lanes goal paths take
through them, and the one-way rule with its queues."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.passage import OneWayGates, find_gates, gate_points
from control.plan import build_references
from control.specs import GotoSpec, Mission

OBSTACLES = np.array([[640.0, 220.0, 90.0], [640.0, 500.0, 90.0]])  # a 100 px gap, y 310..410
REACH = 70.0  # the avoidance's d_max
SIZE = 20.0


def test_a_gap_both_repulsive_zones_cover_is_a_gate_with_its_depth():
    (g,) = find_gates(OBSTACLES, REACH)
    assert g.width == pytest.approx(100.0) and g.pair == (0, 1)
    np.testing.assert_allclose(g.mid, (640.0, 360.0))
    # a point on the axis this far out is REACH clear of both rims
    assert math.hypot(g.depth, 140.0) - 90.0 == pytest.approx(REACH)
    wide = OBSTACLES + np.array([[0.0, -30.0, 0.0], [0.0, 30.0, 0.0]])  # 160 px: one side
    assert find_gates(wide, REACH) == []


def test_goal_paths_take_the_lane_on_their_right_through_the_gate():
    gates = find_gates(OBSTACLES, REACH)
    g = gates[0]
    east = gate_points(np.array([200.0, 360.0]), np.array([1080.0, 360.0]), gates)
    west = gate_points(np.array([1080.0, 330.0]), np.array([200.0, 330.0]), gates)
    # going +x its right is +y (image down): in at the lower half, through the middle, out low
    np.testing.assert_allclose(
        east, [(640.0 - g.depth, 385.0), (640.0, 360.0), (640.0 + g.depth, 385.0)]
    )
    np.testing.assert_allclose(
        west, [(640.0 + g.depth, 335.0), (640.0, 360.0), (640.0 - g.depth, 335.0)]
    )
    # a straight line that passes outside the pair (beyond an obstacle's centre) keeps its arc
    assert gate_points(np.array([200.0, 560.0]), np.array([1080.0, 560.0]), gates) == []
    m = Mission(robots=[1], goto=GotoSpec(goals=[(1080.0, 360.0)], assign=False))
    ref = build_references(m, {1: (200.0, 360.0)}, gates=gates)[1]
    pts = np.array([ref.sample(t).p for t in np.linspace(0.0, ref.end_time, 400)])
    assert np.abs(pts[:, 0] - 640.0).min() < 2.0  # it crosses the gate line ...
    assert abs(pts[np.abs(pts[:, 0] - 640.0).argmin(), 1] - 360.0) < 2.0  # ... at its middle


def _run(starts_goals, steps=4000, dt=0.05):
    """Robots that follow their references exactly through the gate under ``OneWayGates``:
    positions, progress and holds per step."""
    gates = find_gates(OBSTACLES, REACH)
    rule = OneWayGates()
    rule.set_gates(gates)
    refs = []
    for i, (a, b) in enumerate(starts_goals):
        m = Mission(robots=[1], goto=GotoSpec(goals=[b], assign=False))
        refs.append(build_references(m, {1: a}, gates=gates)[1])
        rule.plan(i, refs[-1])
    n = len(refs)
    tau = np.zeros(n)
    rank = np.arange(1.0, n + 1.0)
    out = []
    for k in range(steps):
        pos = np.array([r.sample(x).p for r, x in zip(refs, tau, strict=True)])
        hold = rule.step(tau, pos, np.full(n, SIZE), np.ones(n, bool), rank, k * dt)
        out.append((pos, hold.copy()))
        tau = np.where(hold, tau, tau + dt)
    return gates[0], refs, tau, out


def test_the_gate_serves_one_direction_at_a_time_and_each_side_queues():
    east = [((300.0 - 60.0 * k, 385.0), (980.0 - 60.0 * k, 385.0)) for k in range(3)]
    west = [((980.0 + 60.0 * k, 335.0), (300.0 + 60.0 * k, 335.0)) for k in range(3)]
    g, refs, tau, out = _run(east + west)
    assert all(r.finished(x) for r, x in zip(refs, tau, strict=True))  # everyone got through
    held = np.array([h for _, h in out])
    for pos, _ in out:
        inside = np.abs(pos[:, 0] - g.mid[0]) < 0.9 * g.depth  # a waiting head stands at depth
        assert not (inside[:3].any() and inside[3:].any())  # never both ways in the gate
        p = pos[inside]  # one file: never closer than the safety layer's two robot sizes
        d = np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(len(p), 1)]
        assert (d > 2.0 * SIZE).all()
    # both heads came at the same time: the lower ids went first, the west group waited
    assert held[:, 3:].any() and not held[:, 0].any()


def test_robots_abreast_for_the_same_gate_fall_into_line():
    # two robots side by side, equally far from the gate: the higher id waits a headway
    g, refs, tau, out = _run([((300.0, 360.0), (980.0, 360.0)), ((300.0, 410.0), (980.0, 410.0))])
    assert all(r.finished(x) for r, x in zip(refs, tau, strict=True))
    first = [next(k for k, (p, _) in enumerate(out) if p[i, 0] >= g.mid[0]) for i in range(2)]
    assert first[1] - first[0] >= 2.5 * SIZE / 20.0 / 0.05 - 2  # a headway at 20 px/s

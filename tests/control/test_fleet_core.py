"""The pure fleet step shared by the lockstep runner and the controller component."""

from __future__ import annotations

import math

import msgspec
import numpy as np
from scenario_helpers import shipped

from control.fleet_core import CoreSettings, FleetCore, ReceivedPose, RobotSetup
from control.messages import Assignment, Pose
from control.specs import CircleSpec, GainOverrides, GotoSpec, HoldSpec, Mission, WaypointsSpec
from sim.runner import run_scenario


def pose(rid: int, seq: int, t: float, x: float, y: float, **kw) -> Pose:
    return Pose(rid=rid, cam="cam0", seq=seq, t=t, x=x, y=y, phi=kw.pop("phi", 0.0), size=14.0,
                **kw)  # fmt: skip


def assign(mission: Mission, t_start: float = 0.0) -> dict[int, Assignment]:
    return {r: Assignment(rid=r, mission=mission, t_start=t_start) for r in mission.robots}


def test_stale_pose_stops_the_robot_repeats_the_stop_and_reports_lost():
    core = FleetCore([RobotSetup(1), RobotSetup(2)])
    m = Mission(id="c", robots=[1, 2], trajectory=CircleSpec(center=(300.0, 300.0), radius=50.0,
                                                             omega=0.2))  # fmt: skip
    for rid, a in assign(m).items():
        core.set_assignment(rid, a)
    poses = {r: ReceivedPose(pose(r, 1, 0.0, 350.0, 300.0 + r), 0.0) for r in (1, 2)}
    out = core.update(poses, 1, 0.0)
    assert [c.rid for c in out.commands] == [1, 2]
    assert core.watchdog(poses, 0.2).commands == []  # fresh enough
    poses[2] = ReceivedPose(pose(2, 2, 0.3, 350.0, 302.0), 0.3)  # robot 1 goes silent
    guard = core.watchdog(poses, 0.3)
    assert [(c.rid, c.u_left, c.u_right) for c in guard.commands] == [(1, 0.0, 0.0)]
    assert [s.mode for s in guard.states] == ["lost"]
    assert core.watchdog(poses, 0.35).commands == []  # repeated every stop_resend_s only
    assert [c.rid for c in core.watchdog(poses, 0.41).commands] == [1]
    frame = core.update(poses, 2, 0.41)
    assert [c.rid for c in frame.commands] == [2]  # the stale robot gets no drive command


def test_full_velocity_is_used_when_given_and_the_heading_velocity_otherwise():
    def first_command(**kw):
        core = FleetCore([RobotSetup(1)])
        m = Mission(id="h", robots=[1], trajectory=HoldSpec(point=(400.0, 300.0)))
        core.set_assignment(1, assign(m)[1])
        p = pose(1, 1, 0.0, 380.0, 300.0, v=10.0, **kw)
        return core.update({1: ReceivedPose(p, 0.0)}, 1, 0.0).commands[0]

    along = first_command()
    same = first_command(vx=10.0, vy=0.0)  # the same velocity, given in full
    sideways = first_command(vx=0.0, vy=10.0)
    assert (along.u_left, along.u_right) == (same.u_left, same.u_right)
    assert (along.u_left, along.u_right) != (sideways.u_left, sideways.u_right)


def test_goto_goals_are_assigned_once_for_all_its_robots():
    core = FleetCore([RobotSetup(1), RobotSetup(2)], settings=CoreSettings(arrive_tol_px=3.0))
    m = Mission(id="g", robots=[1, 2], goto=GotoSpec(goals=[(100.0, 100.0), (500.0, 100.0)]))
    a = assign(m)
    core.set_assignment(1, a[1])
    # robot 1 alone first: robot 2's assignment arrives a frame later, robots far apart
    poses = {1: ReceivedPose(pose(1, 1, 0.0, 490.0, 110.0), 0.0),
             2: ReceivedPose(pose(2, 1, 0.0, 110.0, 110.0), 0.0)}  # fmt: skip
    core.update(poses, 1, 0.0)
    core.set_assignment(2, a[2])
    out = core.update(poses, 2, 0.05)
    ends = {s.rid: (s.x_d, s.y_d) for s in out.states}
    # each robot heads for the goal near it (one Hungarian assignment for both)
    assert ends[1][0] > 300 and ends[2][0] < 300


def test_lockstep_applies_a_missions_gain_overrides():
    scn = shipped("circle")
    soft = GainOverrides(k=5.0, a=200.0)
    m = msgspec.structs.replace(scn.missions[0], gains=soft)
    base = run_scenario(scn).report["robots"]["1"]["rms_err_px"]
    tuned = run_scenario(msgspec.structs.replace(scn, missions=[m])).report["robots"]["1"]
    assert tuned["rms_err_px"] > 2.0 * base  # a weak position gain tracks visibly worse


def test_lockstep_missions_queue_per_robot_and_start_counts_from_the_run_origin():
    scn = shipped("circle")
    p0 = (715.0, 360.0)
    first = Mission(id="a", robots=[1], trajectory=WaypointsSpec(points=[p0, (745.0, 360.0)],
                                                                  speed=15.0))  # fmt: skip
    later = Mission(id="b", robots=[1], trajectory=HoldSpec(point=(745.0, 380.0)), start=8.0)
    scn = msgspec.structs.replace(scn, missions=[first, later], duration=14.0, settle=0.0)
    res = run_scenario(scn)
    a, b = res.missions["a"], res.missions["b"]
    assert a.status == "completed" and 1.5 < a.t_end < 6.0
    assert b.status == "underway" and b.t_start == 8.0
    t = res.history["t"]
    ref = res.history["ref_pos"][:, 0]
    idle = (t > a.t_end + 0.1) & (t < 7.9)
    assert np.isnan(ref[idle]).all()  # between the two: no reference, the robot stops
    assert np.allclose(ref[t >= 8.0], (745.0, 380.0))
    assert math.isfinite(res.report["robots"]["1"]["arrival_s"] or math.nan)


def test_a_robot_another_controller_drives_is_kept_clear_of():
    """Two cores, one robot each, heading at each other: each sees the other's pose only
    (as in two controller processes) and brakes before the gap closes."""
    m1 = Mission(id="a", robots=[1], trajectory=HoldSpec(point=(500.0, 300.0)))
    free = FleetCore([RobotSetup(1)])
    free.set_assignment(1, assign(m1)[1])
    core = FleetCore([RobotSetup(1)])
    core.set_assignment(1, assign(m1)[1])
    mine = ReceivedPose(pose(1, 1, 0.0, 430.0, 300.0, phi=0.0, vx=20.0, vy=0.0), 0.0)
    theirs = ReceivedPose(pose(2, 1, 0.0, 462.0, 300.0, phi=math.pi, vx=-20.0, vy=0.0), 0.0)
    alone = free.update({1: mine}, 1, 0.0).commands[0]
    beside = core.update({1: mine, 2: theirs}, 1, 0.0).commands[0]
    assert alone.u_left + alone.u_right > 0.1  # alone, it drives on towards its point
    assert beside.u_left + beside.u_right < 0.5 * (alone.u_left + alone.u_right)
    assert [c.rid for c in core.update({1: mine, 2: theirs}, 2, 0.05).commands] == [1]


def test_a_stop_all_stops_every_robot_until_a_mission_that_starts_after_it():
    core = FleetCore([RobotSetup(1), RobotSetup(2)])
    m = Mission(id="c", robots=[1, 2], trajectory=CircleSpec(center=(300.0, 300.0), radius=50.0,
                                                             omega=0.2))  # fmt: skip
    before = assign(m, t_start=0.0)
    for rid, a in before.items():
        core.set_assignment(rid, a)

    def frame(seq: int, t: float):
        poses = {r: ReceivedPose(pose(r, seq, t, 350.0, 300.0 + 20 * r), t) for r in (1, 2)}
        return core.update(poses, seq, t)

    moving = frame(1, 0.0)
    assert any(abs(c.u_left) + abs(c.u_right) > 0 for c in moving.commands)
    halt = core.halt(1.0)
    assert {(c.rid, c.u_left, c.u_right) for c in halt.commands} == {(1, 0.0, 0.0), (2, 0.0, 0.0)}
    assert [s.mode for s in halt.states] == ["stopped", "stopped"]
    # the mission's latched assignment, from before the stop, is still there: ignored
    for rid, a in before.items():
        assert not core.set_assignment(rid, a)
    after = frame(2, 1.05)
    assert [s.mode for s in after.states] == ["stopped", "stopped"]
    assert all(c.u_left == c.u_right == 0.0 for c in after.commands)
    # a mission that starts after the stop drives robot 1 again; robot 2 stays stopped
    again = Mission(id="c2", robots=[1], trajectory=HoldSpec(point=(400.0, 300.0)))
    assert core.set_assignment(1, assign(again, t_start=1.1)[1])
    resumed = frame(3, 1.2)
    assert [s.mode for s in resumed.states] == ["holding", "stopped"]
    assert abs(resumed.commands[0].u_left) + abs(resumed.commands[0].u_right) > 0

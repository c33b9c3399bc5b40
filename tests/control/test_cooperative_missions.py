"""Cooperative missions: swap, formation (slots in the leader's frame) and convoy references,
their validation (each error names its field) and their lifecycle (start, end, fail as one)."""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np
import pytest
from reference_helpers import FD_STEP_S, probe_times

from control import plan
from control.fleet_core import FleetCore, ReceivedPose, RobotSetup
from control.messages import Assignment, Pose, RobotState, decode
from control.missions import MissionManager, check_mission, is_finite
from control.plan import build_references
from control.specs import (
    CircleSpec,
    ConvoySpec,
    FormationSpec,
    GotoSpec,
    HoldSpec,
    LineSpec,
    Mission,
    PolynomialSpec,
    SwapSpec,
    WaypointsSpec,
)
from control.trajectory import DelayedRef, FormationRef, make_reference
from sim.scenario import parse_scenario

W, H = 1280, 720
CAMS = {"cam0": (W, H)}
RING = {
    rid: (640.0 + 200.0 * math.cos(a), 360.0 + 200.0 * math.sin(a))
    for rid, a in zip(range(1, 7), np.linspace(0.0, 2 * math.pi, 6, endpoint=False), strict=True)
}
POLY = PolynomialSpec(
    coeffs=[-1376.296296, 8.638888889, -0.0138888889, 7.233796e-06],
    x_start=400.0,
    x_end=880.0,
    speed=12.0,
)
LEADERS = [
    LineSpec(start=(100.0, 600.0), velocity=(13.0, -16.0)),
    CircleSpec(center=(640.0, 360.0), radius=120.0, omega=0.2, phase=0.3),
    CircleSpec(center=(640.0, 360.0), radius=150.0, omega=-0.15),
    POLY,
    PolynomialSpec(coeffs=[300.0, 0.2, 0.001], x_start=900.0, x_end=300.0, speed=20.0),
    WaypointsSpec(points=[(100.0, 100.0), (400.0, 100.0), (400.0, 400.0)], speed=15.0),
]


def body(**kw) -> dict:
    return {"id": "x", "robots": [1, 2, 3], **kw}


def mission(**kw) -> Mission:
    return msgspec.convert(body(**kw), Mission)


# ------------------------------------------------------------------------ references


def test_swap_goals_are_the_shifted_robots_starts():
    robots = list(RING)
    for shift, expect in ((None, 3), (1, 1), (-1, 5), (8, 2)):
        m = Mission(robots=robots, swap=SwapSpec(speed=25.0, shift=shift))
        refs = build_references(m, RING)
        for i, rid in enumerate(robots):
            ref = refs[rid]
            np.testing.assert_allclose(ref.sample(0.0).p, RING[rid])
            goal = RING[robots[(i + expect) % len(robots)]]
            np.testing.assert_allclose(ref.sample(1e6).p, goal)
            # the path goes round the ring's centre, the short way for the whole swap (on a
            # tie, the antipodal swap, counter-clockwise as seen), on a lane widened midway
            turn = (2 * math.pi / 6) * min(expect, 6 - expect)
            arc = 200.0 * turn / 25.0
            assert ref.waits and arc <= ref.end_time <= 1.15 * arc
            assert np.hypot(*ref.sample(1.0).v) == pytest.approx(25.0)
            angles = np.unwrap([math.atan2(ref.sample(t).p[1] - 360.0, ref.sample(t).p[0] - 640.0)
                                for t in np.linspace(0.0, ref.end_time, 40)])  # fmt: skip
            # image y is down: a growing angle turns clockwise as seen, the short way to a
            # goal 1 or 2 places on; 3 (a tie) and 5 places on turn counter-clockwise
            grows = 1.0 if expect < 3 else -1.0
            assert np.all(grows * np.diff(angles) >= -1e-9), (shift, rid)


def test_goal_paths_bulge_to_the_right_so_opposite_robots_pass_right():
    a, b = np.array([100.0, 300.0]), np.array([500.0, 300.0])
    m = Mission(robots=[1, 2], goto=GotoSpec(goals=[tuple(b), tuple(a)], assign=False))
    refs = build_references(m, {1: tuple(a), 2: tuple(b)})
    mid1 = refs[1].sample(refs[1].end_time / 2).p  # going +x: its right is +y (image down)
    mid2 = refs[2].sample(refs[2].end_time / 2).p  # going -x: its right is -y
    sag = min(plan.BULGE * 400.0, plan.BULGE_MAX_PX)  # a pass on the right, not a detour
    assert mid1[1] > 300.0 + 0.9 * sag and mid2[1] < 300.0 - 0.9 * sag
    assert abs(mid1[1] - mid2[1]) == pytest.approx(2 * sag, rel=0.05)


def test_goal_paths_through_a_gap_keep_to_their_right_hand_lane_and_leave_in_file():
    """Two robots each way through a 100 px gap between two obstacles: the planned ways run
    through the gap (not around the field), eastbound south of its middle and westbound
    north of it, clear of both obstacles; robots of one stream reach the gap one after the
    other (start delays), never two at once."""
    obstacles = np.array([[640.0, 220.0, 90.0], [640.0, 500.0, 90.0]])
    pos = {1: (220.0, 340.0), 2: (220.0, 380.0), 3: (1060.0, 340.0), 4: (1060.0, 380.0)}
    east = Mission(robots=[1, 2], goto=GotoSpec(goals=[(1060.0, 340.0), (1060.0, 380.0)],
                                                 assign=False))  # fmt: skip
    west = Mission(robots=[3, 4], goto=GotoSpec(goals=[(220.0, 340.0), (220.0, 380.0)],
                                                 assign=False))  # fmt: skip
    refs = {**build_references(east, pos, obstacles), **build_references(west, pos, obstacles)}
    for rid, ref in refs.items():
        ts = np.linspace(0.0, ref.end_time, 400)
        pts = np.array([ref.sample(t).p for t in ts])
        edge = np.hypot(pts[:, None, 0] - obstacles[None, :, 0],
                        pts[:, None, 1] - obstacles[None, :, 1]) - obstacles[None, :, 2]  # fmt: skip
        assert edge.min() > 15.0, rid  # clear of both obstacles all the way
        at_gap = pts[np.argmin(np.abs(pts[:, 0] - 640.0)), 1]
        assert 310.0 < at_gap < 410.0, rid  # through the gap
        if rid in (1, 2):
            assert at_gap > 360.0, rid  # eastbound: its right is south (image y down)
        else:
            assert at_gap < 360.0, rid
    delays = sorted(getattr(refs[r], "delay_s", 0.0) for r in (1, 2))
    assert delays[0] == 0.0 and delays[1] > 1.0  # one goes first, the other follows


def test_swap_without_a_robots_position_counts_it_at_its_goal():
    robots = [1, 2, 3, 4]  # robot i goes to robot i + 2's start
    refs = build_references(Mission(robots=robots, swap=SwapSpec()), {1: RING[1]})
    np.testing.assert_allclose(refs[1].sample(1e6).p, RING[1], atol=1e-2)  # 3's start unknown
    np.testing.assert_allclose(refs[3].sample(0.0).p, RING[1])  # 3 goes to 1's start
    assert 2 not in refs and 4 not in refs  # neither their starts nor their goals are known


def test_formation_slots_turn_with_the_leader():
    # leader going right: dx ahead, dy to its left = up on the picture (image y is down)
    right = FormationRef(
        make_reference(LineSpec(start=(100.0, 300.0), velocity=(10.0, 0.0))), (20.0, 30.0)
    )
    np.testing.assert_allclose(right.sample(2.0).p, (120.0 + 20.0, 300.0 - 30.0))
    # leader going down the picture: its left is +x as seen
    down = FormationRef(
        make_reference(LineSpec(start=(100.0, 300.0), velocity=(0.0, 10.0))), (20.0, 30.0)
    )
    np.testing.assert_allclose(down.sample(2.0).p, (100.0 + 30.0, 320.0 + 20.0))
    # on a circle the slot keeps its place relative to the leader's velocity
    circle = make_reference(LEADERS[1])
    slot = FormationRef(circle, (-40.0, 25.0))
    for t in np.linspace(0.5, 25.0, 9):
        r = circle.sample(t)
        h = r.v / np.hypot(*r.v)
        rel = slot.sample(t).p - r.p
        assert rel @ h == pytest.approx(-40.0)
        assert rel @ np.array([h[1], -h[0]]) == pytest.approx(25.0)


def test_formation_on_a_straight_leader_moves_rigidly_with_it():
    leader = make_reference(LineSpec(start=(100.0, 300.0), velocity=(6.0, 8.0)))
    slot = FormationRef(leader, (-30.0, 50.0))
    s = slot.sample(3.0)
    np.testing.assert_allclose(s.v, (6.0, 8.0))
    np.testing.assert_allclose(s.a, (0.0, 0.0), atol=1e-12)


@pytest.mark.parametrize("spec", LEADERS, ids=lambda s: type(s).__name__)
def test_formation_derivatives_match_finite_differences(spec):
    slot = FormationRef(make_reference(spec), (-45.0, 35.0))
    h = FD_STEP_S
    corners = {0.0, 300.0 / 15.0}  # the waypoints' corner: the heading turns at once there
    for t in probe_times(slot, 31):
        if any(abs(t - c) < 2 * h for c in corners):
            continue
        s, before, after = slot.sample(t), slot.sample(t - h), slot.sample(t + h)
        v_num = (after.p - before.p) / (2 * h)
        a_num = (after.v - before.v) / (2 * h)
        np.testing.assert_allclose(s.v, v_num, atol=1e-3 * (1 + np.abs(v_num).max()))
        np.testing.assert_allclose(s.a, a_num, atol=5e-3 * (1 + np.abs(a_num).max()))


@pytest.mark.parametrize("spec", LEADERS[1:5], ids=lambda s: type(s).__name__)
def test_jerk_matches_finite_differences_of_the_acceleration(spec):
    ref = make_reference(spec)
    h = FD_STEP_S
    for t in probe_times(ref, 17):
        j_num = (ref.sample(t + h).a - ref.sample(t - h).a) / (2 * h)
        np.testing.assert_allclose(ref.jerk(t), j_num, atol=5e-3 * (1 + np.abs(j_num).max()))


def test_formation_holds_the_heading_where_the_leader_stands():
    leader = make_reference(WaypointsSpec(points=[(100.0, 100.0), (100.0, 200.0)], speed=10.0))
    slot = FormationRef(leader, (0.0, 20.0))  # heading down the picture: left is +x
    for t in (-5.0, 0.0):  # before the start: its first heading
        np.testing.assert_allclose(slot.sample(t).p, (120.0, 100.0))
        np.testing.assert_allclose(slot.sample(t).v, (0.0, 0.0))
    for t in (10.0, 50.0):  # after the end: its last one
        np.testing.assert_allclose(slot.sample(t).p, (120.0, 200.0))
        np.testing.assert_allclose(slot.sample(t).v, (0.0, 0.0))
    still = FormationRef(make_reference(HoldSpec(point=(300.0, 300.0))), (10.0, 20.0))
    np.testing.assert_allclose(still.sample(3.0).p, (310.0, 280.0))  # a hold faces +x


def test_formation_references_follow_the_mission_offsets():
    m = Mission(
        robots=[4, 5],
        formation=FormationSpec(leader=LEADERS[1], offsets=[(0.0, 0.0), (-40.0, 30.0)]),
    )
    refs = build_references(m, {})
    assert [type(r) for r in refs.values()] == [FormationRef, FormationRef]
    assert refs[5].offset == (-40.0, 30.0)


def test_convoy_member_k_is_the_leader_delayed_by_k_gaps():
    m = Mission(robots=[1, 2, 3, 4], convoy=ConvoySpec(leader=POLY, gap_px=45.0))
    refs = build_references(m, {})
    leader = make_reference(POLY)
    for k, rid in enumerate(m.robots):
        ref = refs[rid]
        assert isinstance(ref, DelayedRef) and ref.waits
        delay = k * 45.0 / 12.0
        assert ref.delay_s == pytest.approx(delay)
        assert ref.end_time == pytest.approx(leader.end_time)  # stops when the leader does
        stop = ref.sample(leader.end_time + 100.0)  # ... k gaps behind it on the path
        np.testing.assert_allclose(stop.p, leader.sample(leader.end_time - delay).p)
        assert not stop.v.any()
        for t in (delay + 0.5, delay + 10.0, delay + 30.0):
            a, b = ref.sample(t), leader.sample(t - delay)
            np.testing.assert_allclose(a.p, b.p)
            np.testing.assert_allclose(a.v, b.v)
            np.testing.assert_allclose(a.a, b.a)


def test_convoy_gap_along_a_straight_path_is_gap_px_from_the_start():
    line = LineSpec(start=(200.0, 400.0), velocity=(9.0, -12.0))  # 15 px/s
    m = Mission(robots=[1, 2, 3], convoy=ConvoySpec(leader=line, gap_px=50.0))
    refs = [build_references(m, {})[r] for r in m.robots]
    for t in (0.0, 1.0, 3.3, 7.0, 20.0):  # before and after the members reach the path
        p = [r.sample(t).p for r in refs]
        assert math.dist(p[0], p[1]) == pytest.approx(50.0)
        assert math.dist(p[1], p[2]) == pytest.approx(50.0)
    # before it reaches the path, a member runs up to the start along its tangent
    np.testing.assert_allclose(
        refs[2].sample(0.0).p, (200.0 - 9.0 * 100 / 15, 400.0 + 12.0 * 100 / 15)
    )
    np.testing.assert_allclose(refs[2].sample(1.0).v, (9.0, -12.0))


def test_delayed_ref_holds_the_path_start_until_its_time():
    base = make_reference(CircleSpec(center=(300.0, 300.0), radius=50.0, omega=0.5))
    ref = DelayedRef(base, 4.0)
    for t in (-1.0, 0.0, 2.0, 4.0):
        s = ref.sample(t)
        np.testing.assert_allclose(s.p, (350.0, 300.0))
        np.testing.assert_allclose(s.v, (0.0, 0.0))
    np.testing.assert_allclose(ref.sample(6.0).p, base.sample(2.0).p)
    assert ref.end_time is None and ref.waits
    with pytest.raises(ValueError):
        DelayedRef(base, -1.0)


def test_waits_flags():
    waits = {
        "hold": make_reference(HoldSpec(point=(1.0, 2.0))),
        "polynomial": make_reference(POLY),
        "waypoints": make_reference(LEADERS[5]),
        "formation": FormationRef(make_reference(LEADERS[1]), (1.0, 2.0)),
        "convoy": DelayedRef(make_reference(LEADERS[1]), 1.0),
    }
    timed = {
        "line": make_reference(LEADERS[0]),
        "circle": make_reference(LEADERS[1]),
        "loop": make_reference(
            WaypointsSpec(points=[(1.0, 1.0), (50.0, 1.0)], speed=5.0, loop=True)
        ),
    }
    assert {k: r.waits for k, r in waits.items()} == dict.fromkeys(waits, True)
    assert {k: r.waits for k, r in timed.items()} == dict.fromkeys(timed, False)
    goto = Mission(robots=[1, 2], goto=GotoSpec(goals=[(100.0, 100.0), (300.0, 100.0)]))
    swap = Mission(robots=[1, 2], swap=SwapSpec())
    for m in (goto, swap):
        assert all(
            r.waits for r in build_references(m, {1: (10.0, 10.0), 2: (90.0, 50.0)}).values()
        )


def test_finite_kinds():
    assert is_finite(mission(swap={}))
    assert is_finite(mission(convoy={"leader": json.loads(msgspec.json.encode(POLY))}))
    circle = {"kind": "circle", "center": [640, 360], "radius": 100, "omega": 0.2}
    assert not is_finite(mission(convoy={"leader": circle}))
    assert not is_finite(mission(formation={"leader": circle, "offsets": [[0, 0]] * 3}))


# ------------------------------------------------------------------------ validation

CIRCLE = {"kind": "circle", "center": [640, 360], "radius": 100, "omega": 0.2}
EAST = {"kind": "line", "start": [100, 360], "velocity": [10, 0]}


def submit(payload: dict, **kw):
    """The manager's answer to ``payload`` as a bus submission."""
    m = MissionManager([1, 2, 3, 4], CAMS, **kw)
    return m.submit(json.dumps(payload).encode(), 1.0, key_id="x")


@pytest.mark.parametrize(
    ("fields", "field", "code"),
    [
        ({"swap": {"shift": 3}}, "swap.shift", "invalid"),
        ({"swap": {"shift": 0}}, "swap.shift", "invalid"),
        ({"swap": {"shift": 1.5}}, "swap.shift", "invalid"),
        ({"swap": {"speed": 0}}, "swap.speed", "invalid"),
        ({"swap": {}, "robots": [1]}, "swap.shift", "invalid"),  # n // 2 = 0
        ({"convoy": {"leader": CIRCLE, "gap_px": 0}}, "convoy.gap_px", "invalid"),
        ({"convoy": {"leader": CIRCLE, "gap_px": -5}}, "convoy.gap_px", "invalid"),
        ({"convoy": {"leader": {"kind": "hold", "point": [5, 5]}}}, "convoy.leader", "invalid"),
        ({"convoy": {"leader": CIRCLE, "bogus": 1}}, "convoy.bogus", "invalid"),
        (
            {"formation": {"leader": CIRCLE, "offsets": [[0, 0], [50, 0]]}},
            "formation.offsets",
            "invalid",
        ),
        ({"swap": {}, "goto": {"goals": [[1, 1]] * 3}}, "trajectory", "invalid"),
    ],
)
def test_malformed_cooperative_missions_are_rejected_naming_the_field(fields, field, code):
    state = submit(body(**fields))
    assert state.status == "rejected"
    assert [(e.field, e.code) for e in state.errors] == [(field, code)], state.errors


def test_goals_closer_than_two_robot_sizes_are_rejected():
    goals = [[100, 100], [130, 100], [300, 300]]
    errors = check_mission(mission(goto={"goals": goals}), [1, 2, 3], CAMS)
    assert [(e.code, e.field) for e in errors] == [("too_close", "goto.goals[1]")]
    assert "goto.goals[0]" in errors[0].detail and "40 px" in errors[0].detail
    assert (
        check_mission(mission(goto={"goals": goals}), [1, 2, 3], CAMS, min_goal_spacing_px=25.0)
        == []
    )
    exactly = [[100, 100], [140, 100], [180, 100]]  # 40 px apart is allowed
    assert check_mission(mission(goto={"goals": exactly}), [1, 2, 3], CAMS) == []


def test_formation_slots_and_convoy_gaps_need_two_robot_sizes():
    tight = {"leader": CIRCLE, "offsets": [[0, 0], [-20, 10], [-80, 0]]}
    errors = check_mission(mission(formation=tight), [1, 2, 3], CAMS)
    assert [(e.code, e.field) for e in errors] == [("too_close", "formation.offsets[1]")]
    errors = check_mission(mission(convoy={"leader": CIRCLE, "gap_px": 30}), [1, 2, 3], CAMS)
    assert [(e.code, e.field) for e in errors] == [("too_close", "convoy.gap_px")]


def test_goals_inside_a_static_obstacle_are_rejected():
    goals = [[100, 100], [300, 300], [500, 300]]
    obstacles = [(310.0, 290.0, 30.0), (900.0, 100.0, 10.0)]
    errors = check_mission(mission(goto={"goals": goals}), [1, 2, 3], CAMS, obstacles=obstacles)
    assert [(e.code, e.field) for e in errors] == [("in_obstacle", "goto.goals[1]")]
    assert "obstacle 0" in errors[0].detail
    hold = mission(trajectory={"kind": "hold", "point": [905, 100]})
    errors = check_mission(hold, [1, 2, 3], CAMS, obstacles=obstacles)
    assert [(e.code, e.field) for e in errors] == [("in_obstacle", "trajectory.point")]
    assert check_mission(mission(goto={"goals": goals}), [1, 2, 3], CAMS) == []  # no obstacles


def test_formation_slots_out_of_the_image_are_rejected_where_they_turn():
    # Going east, a slot 300 px to the right is below the leader: y = 360 + 300, inside.
    east = {"leader": EAST, "offsets": [[0, 0], [0, -300], [0, 100]]}
    assert check_mission(mission(formation=east, duration=60), [1, 2, 3], CAMS) == []
    # On a counter-clockwise circle the right is outwards: that slot runs on a circle of
    # 400 px round the centre and leaves the picture; the one 100 px to the left stays on
    # the centre.
    ring = {"leader": CIRCLE, "offsets": [[0, 0], [0, -300], [0, 100]]}
    errors = check_mission(mission(formation=ring), [1, 2, 3], CAMS)
    assert {(e.code, e.field) for e in errors} == {("out_of_image", "formation.offsets[1]")}
    # a leader out of the image is named as such
    off = {"leader": {**CIRCLE, "center": [1250, 360]}, "offsets": [[0, 0], [-50, 0], [-100, 0]]}
    fields = {e.field for e in check_mission(mission(formation=off), [1, 2, 3], CAMS)}
    assert "formation.leader.radius" in fields


def test_convoy_leader_and_run_up_out_of_the_image_are_rejected():
    out = {"leader": {**CIRCLE, "center": [1250, 360]}}
    fields = {e.field for e in check_mission(mission(convoy=out), [1, 2, 3], CAMS)}
    assert "convoy.leader.radius" in fields
    # the last of 3 members runs up 2 * 60 px behind the start: x = 100 - 120 < 0
    errors = check_mission(mission(convoy={"leader": EAST, "gap_px": 60}), [1, 2, 3], CAMS)
    assert [(e.code, e.field) for e in errors] == [("out_of_image", "convoy.gap_px")]
    ok = {"leader": {**EAST, "start": [200, 360]}, "gap_px": 60}
    assert check_mission(mission(convoy=ok), [1, 2, 3], CAMS) == []


def test_swap_needs_no_goals_and_is_valid_for_any_nonzero_shift():
    assert check_mission(mission(swap={"shift": 1}), [1, 2, 3], CAMS) == []
    assert check_mission(mission(swap={"shift": -4}), [1, 2, 3], CAMS) == []


def test_scenarios_check_goals_against_their_obstacles():
    toml = """
name = "t"
[[robots]]
id = 1
image_pose = [100.0, 100.0, 0.0]
[[obstacles]]
center = [400.0, 300.0]
radius = 40.0
[[missions]]
robots = [1]
goto = { goals = [[410.0, 310.0]] }
"""
    with pytest.raises(Exception, match=r"missions\[0\]\.goto\.goals\[0\]: .*inside obstacle"):
        parse_scenario(toml)
    with pytest.raises(Exception, match=r"missions\[0\]: swap\.shift must not be 0"):
        parse_scenario(toml.replace("goto = { goals = [[410.0, 310.0]] }", "swap = {}"))


def test_cooperative_missions_decode_from_json_and_toml_alike():
    text = json.dumps(body(convoy={"leader": CIRCLE, "gap_px": 45.0}))
    m = decode(Mission, text)
    assert isinstance(m, Mission) and m.convoy == ConvoySpec(
        leader=CircleSpec(center=(640.0, 360.0), radius=100.0, omega=0.2), gap_px=45.0
    )
    assert decode(Mission, json.dumps(body(swap={}))).swap == SwapSpec(speed=20.0, shift=None)


# ------------------------------------------------------------------------ lifecycle


def robot_state(
    rid: int, t: float, mode: str = "tracking", mission_id: str | None = "x", **kw
) -> RobotState:
    return RobotState(rid=rid, t=t, mode=mode, mission_id=mission_id, **kw)


def underway(payload: dict, **kw) -> MissionManager:
    m = MissionManager([1, 2, 3, 4], CAMS, **kw)
    state = m.submit(json.dumps(payload).encode(), 0.0, key_id="x")
    assert state.status == "underway", state.errors
    m.tick(0.0)
    return m


def test_a_blocked_member_fails_the_mission_at_once_naming_the_robot():
    m = underway(body(swap={}))
    for t in (0.5, 1.0):
        for rid in (1, 2, 3):
            m.on_robot_state(robot_state(rid, t), t)
        m.tick(t)
    assert m.state("x").status == "underway"
    m.on_robot_state(
        robot_state(2, 1.1, "blocked", detail="no progress for 8 s: robot 3 in the way"), 1.1
    )
    out = m.tick(1.1)
    state = m.state("x")
    assert state.status == "failed"
    assert [(e.code, e.field) for e in state.errors] == [("robot_blocked", "robots[1]")]
    assert "robot 2" in state.errors[0].detail and "robot 3 in the way" in state.errors[0].detail
    assert "robot 3 in the way" in state.detail
    assert out.assignments == {1: None, 2: None, 3: None}  # every member stops


def test_a_blocked_state_of_another_mission_does_not_fail_this_one():
    m = underway(body(swap={}))
    m.on_robot_state(robot_state(2, 0.5, "blocked", mission_id="earlier", detail="jam"), 0.5)
    m.tick(0.5)
    assert m.state("x").status == "underway"


def test_a_lost_member_fails_the_whole_mission_and_unassigns_every_member():
    m = underway(
        body(formation={"leader": CIRCLE, "offsets": [[0, 0], [-50, 40], [-50, -40]]}),
        fail_after_s=5.0,
    )
    m.submit(
        json.dumps({"id": "other", "robots": [4], "trajectory": CIRCLE}).encode(),
        0.0,
        key_id="other",
    )
    m.tick(0.0)
    for t in np.arange(0.5, 5.6, 0.5):
        m.on_robot_state(robot_state(1, t), t)
        m.on_robot_state(robot_state(2, t), t)
        m.on_robot_state(robot_state(3, t, "lost"), t)
        m.on_robot_state(robot_state(4, t, mission_id="other"), t)
        out = m.tick(t)
        if m.state("x").status != "underway":
            break
    state = m.state("x")
    assert state.status == "failed" and t == pytest.approx(5.5)
    assert [(e.code, e.field) for e in state.errors] == [("robot_lost", "robots[2]")]
    assert out.assignments == {1: None, 2: None, 3: None}
    assert m.state("other").status == "underway"  # another mission's robot keeps going
    # ...and a controller given those assignments stops every member
    core = FleetCore([RobotSetup(r) for r in (1, 2, 3)])
    mission_x = msgspec.convert(
        body(formation={"leader": CIRCLE, "offsets": [[0, 0], [-50, 40], [-50, -40]]}), Mission
    )
    for rid in (1, 2, 3):
        core.set_assignment(rid, Assignment(rid=rid, mission=mission_x, t_start=0.0))
    poses = {
        r: ReceivedPose(
            Pose(rid=r, cam="cam0", seq=1, t=1.0, x=600.0 + 40 * r, y=300.0, phi=0.0, size=14.0),
            1.0,
        )
        for r in (1, 2, 3)
    }
    moving = core.update(poses, 1, 1.0)
    assert any(c.u_left or c.u_right for c in moving.commands)
    for rid, a in out.assignments.items():
        core.set_assignment(rid, a)
    poses = {
        r: ReceivedPose(msgspec.structs.replace(p.pose, seq=2, t=1.1), 1.1)
        for r, p in poses.items()
    }
    stopped = core.update(poses, 2, 1.1)
    assert [(c.rid, c.u_left, c.u_right) for c in stopped.commands] == [
        (1, 0.0, 0.0),
        (2, 0.0, 0.0),
        (3, 0.0, 0.0),
    ]
    assert {s.mode for s in stopped.states} == {"idle"}


def test_a_cooperative_mission_waits_for_all_its_robots_and_completes_when_all_are_done():
    m = MissionManager([1, 2, 3, 4], CAMS)
    m.submit(
        json.dumps({"id": "busy", "robots": [3], "trajectory": CIRCLE}).encode(), 0.0, key_id="busy"
    )
    state = m.submit(json.dumps(body(swap={"shift": 1})).encode(), 0.0, key_id="x")
    assert state.status == "queued"  # robot 3 is busy: nobody starts
    out = m.tick(0.0)
    assert set(out.assignments) == {3}
    m.cancel("busy", 1.0)
    out = m.tick(1.0)
    assert m.state("x").status == "underway" and set(out.assignments) == {1, 2, 3}
    for rid in (1, 2):
        m.on_robot_state(robot_state(rid, 2.0, "holding", mission_done=True), 2.0)
    m.on_robot_state(robot_state(3, 2.0), 2.0)
    m.tick(2.0)
    assert m.state("x").status == "underway"
    m.on_robot_state(robot_state(3, 3.0, "holding", mission_done=True), 3.0)
    out = m.tick(3.0)
    assert m.state("x").status == "completed" and out.assignments == {1: None, 2: None, 3: None}

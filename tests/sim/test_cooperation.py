"""Cooperation in lockstep: antipodal swaps, two groups crossing through a gap, random fleets
among obstacles, a formation through an obstacle field. Collisions are body contacts on the
floor from ground truth (robots and static obstacles, ``fleet.collisions``)."""

import math
from importlib import resources

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from scenario_helpers import shipped

from control.missions import DEFAULT_MIN_GOAL_SPACING_PX
from control.specs import GotoSpec, Mission
from sim.camera import PinholeCamera
from sim.fleet_scenarios import swap_scenario, swap_toml
from sim.plots import robot_colors, write_plots
from sim.runner import run_scenario
from sim.scenario import CameraSection, ObstacleSection, RobotSection, Scenario
from sim.world import SimWorld

SWAP_S = 60.0  # simulated seconds of a swap run: the makespan bound is well inside


def start_gaps_m(scn: Scenario) -> np.ndarray:
    """Floor distances between every two robots' centres at the start."""
    xy = SimWorld.from_scenario(scn).physics.poses()[:, :2]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    return d[np.triu_indices(len(xy), 1)]


def summary(name: str, rep: dict) -> str:
    f = rep["fleet"]
    return (f"{name}: collisions {f['collisions']} (robots {f['robot_collisions']}, obstacles "
            f"{f['obstacle_collisions']}), closest {f['min_pair_distance_m']} m / "
            f"{f['min_pair_distance_px']} px, obstacle clearance {f['min_obstacle_clearance_m']} m, "
            f"arrived {sum(bool(r['arrived']) for r in rep['robots'].values())}/{len(rep['robots'])} "
            f"(at their goals {sum(r['time_to_goal_s'] is not None for r in rep['robots'].values())}), "
            f"makespan {f['makespan_s']} s, blocked {f['blocked']}")  # fmt: skip


# --- the shipped files ---------------------------------------------------------------------


@pytest.mark.parametrize("n", [8, 16, 32])
def test_shipped_swaps_are_the_builders(n):
    text = (resources.files("sim.scenarios") / f"swap{n}.toml").read_text()
    assert text == swap_toml(n), f"regenerate sim/scenarios/swap{n}.toml with swap_toml({n})"
    scn, built = shipped(f"swap{n}"), swap_scenario(n, duration=SWAP_S)
    assert scn.robots == built.robots and scn.missions == built.missions
    assert scn.camera == built.camera


@pytest.mark.parametrize("name", ["swap8", "swap16", "swap32", "crossing", "formation", "convoy"])
def test_shipped_fleets_do_not_start_in_contact(name):
    scn = shipped(name)
    assert start_gaps_m(scn).min() > 2.0 * scn.dynamics.body_radius


# --- swaps ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lone_s() -> float:
    """Seconds one robot alone needs for the swap's diameter (440 px straight at 20 px/s)."""
    scn = swap_scenario(2, duration=SWAP_S)
    lone = msgspec.structs.replace(
        scn, name="lone", robots=scn.robots[:1],
        missions=[Mission(id="lone", robots=[1],
                          goto=GotoSpec(goals=[(420.0, 360.0)], assign=False, speed=20.0))],
    )  # fmt: skip
    rep = run_scenario(lone).report
    assert rep["robots"]["1"]["arrived"], rep["robots"]["1"]
    return rep["robots"]["1"]["arrival_s"]


SWAPS = [
    pytest.param(n, noise, seed, id=f"{n}-{'symmetric' if noise == 0 else f'noise-seed{seed}'}",
                 marks=[pytest.mark.slow] if n == 32 else [])
    for n in (8, 16, 32)
    for noise, seed in [(0.0, 1), *((0.5, s) for s in range(1, 6))]
]  # fmt: skip


@pytest.mark.parametrize(("n", "noise", "seed"), SWAPS)
def test_antipodal_swap(n, noise, seed, lone_s):
    """One swap mission: no collision, every robot arrives, within 2x a lone robot's time."""
    rep = run_scenario(swap_scenario(n, noise_px=noise, seed=seed, duration=SWAP_S)).report
    fleet = rep["fleet"]
    print(summary(f"swap{n} noise {noise} seed {seed}", rep), f"(lone {lone_s} s)")
    assert fleet["collisions"] == 0
    assert fleet["all_arrived"] is True
    assert fleet["makespan_s"] <= 2.0 * lone_s


@pytest.mark.parametrize(("n", "noise", "seed"), [(8, 0.0, 1), (8, 0.5, 2), (16, 0.0, 1), (16, 0.5, 2)])
def test_antipodal_swap_by_goto(n, noise, seed, lone_s):
    """The same exchange as a goto of the opposite points: each robot plans its own path
    (bulging right), and up to 16 they get through the centre as a roundabout."""
    scn = swap_scenario(n, noise_px=noise, seed=seed, duration=SWAP_S, kind="goto")
    rep = run_scenario(scn).report
    fleet = rep["fleet"]
    print(summary(f"goto swap{n} noise {noise} seed {seed}", rep), f"(lone {lone_s} s)")
    assert fleet["collisions"] == 0
    assert fleet["all_arrived"] is True
    assert fleet["makespan_s"] <= 2.0 * lone_s


# --- two groups through one gap ------------------------------------------------------------


def test_two_groups_cross_through_a_gap():
    """The gap is one lane: it serves one direction at a time, a queue on each side
    (control/passage.py); every robot gets through and parks, and nothing touches."""
    rep = run_scenario(shipped("crossing")).report
    fleet = rep["fleet"]
    print(summary("crossing", rep))
    assert fleet["robot_collisions"] == 0
    assert fleet["obstacle_collisions"] == 0
    assert fleet["all_arrived"] is True


# --- random fleets -------------------------------------------------------------------------

MARGIN_PX = 60.0  # goals and starts this far inside the image
MIN_PX = 1.5 * DEFAULT_MIN_GOAL_SPACING_PX  # 3 robot sizes of ~20 px
SPEED = 20.0


def _spread(rng, cam, k: int, obstacles, min_m: float, tries: int = 4000) -> list | None:
    """``k`` image points inside the margin, pairwise >= ``min_m`` apart on the floor and
    >= 3 apparent robot sizes on the picture (1.5 x the validator's two), clear of the
    obstacles (30 px past the edge, more than the avoidance margin)."""
    pts: list[np.ndarray] = []
    floor: list[np.ndarray] = []
    for _ in range(tries):
        if len(pts) == k:
            break
        p = rng.uniform([MARGIN_PX, MARGIN_PX], [1280 - MARGIN_PX, 720 - MARGIN_PX])
        if any(math.hypot(p[0] - cx, p[1] - cy) < r + 30.0 for cx, cy, r in obstacles):
            continue
        f = cam.back_project(p[None])[0]
        if all(np.hypot(*(f - q)) >= min_m and np.hypot(*(p - q_px)) >= MIN_PX
               for q, q_px in zip(floor, pts, strict=True)):  # fmt: skip
            pts.append(p)
            floor.append(f)
    return pts if len(pts) == k else None


def random_fleet(n: int, n_obstacles: int, tilt: float, seed: int) -> Scenario | None:
    """``n`` robots, each with its own goto mission to a random goal; goals (and starts)
    pairwise >= 3 robot sizes apart on the floor, none near an obstacle."""
    rng = np.random.default_rng(seed)
    camera = CameraSection(tilt_deg=tilt, noise_px=0.5)
    cam = PinholeCamera(camera.geometry())
    obstacles = [(float(rng.uniform(340, 940)), float(rng.uniform(220, 500)),
                  float(rng.uniform(20, 45))) for _ in range(n_obstacles)]  # fmt: skip
    size_m = 2.0 * 0.05  # body diameter (RobotDynamics default)
    starts = _spread(rng, cam, n, obstacles, 3.0 * size_m)
    goals = _spread(rng, cam, n, obstacles, 3.0 * size_m)
    if starts is None or goals is None:
        return None
    far = max(math.hypot(*(g - s)) for s, g in zip(starts, goals, strict=True))
    robots = [RobotSection(id=i + 1, image_pose=(float(s[0]), float(s[1]), float(rng.uniform(-np.pi, np.pi))))
              for i, s in enumerate(starts)]  # fmt: skip
    missions = [Mission(id=f"go-{i + 1}", robots=[i + 1],
                        goto=GotoSpec(goals=[(float(g[0]), float(g[1]))], assign=False, speed=SPEED))
                for i, g in enumerate(goals)]  # fmt: skip
    return Scenario(
        name=f"random-{n}-{n_obstacles}-{tilt:.0f}", robots=robots, missions=missions,
        duration=min(150.0, 2.0 * far / SPEED + 30.0), seed=seed, settle=0.0, camera=camera,
        obstacles=[ObstacleSection(center=(cx, cy), radius=r) for cx, cy, r in obstacles],
    )  # fmt: skip


@pytest.mark.slow
@settings(max_examples=15, deadline=None, derandomize=True, database=None,
          phases=[Phase.explicit, Phase.generate],  # no shrinking: each run takes seconds
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(
    n=st.integers(2, 24),
    n_obstacles=st.integers(0, 3),
    tilt=st.floats(0.0, 55.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_random_fleets_never_collide_and_arrive_or_report_blocked(n, n_obstacles, tilt, seed):
    scn = random_fleet(n, n_obstacles, tilt, seed)
    if scn is None:  # no feasible layout drawn: nothing to test
        return
    res = run_scenario(scn)
    rep = res.report
    print(summary(f"{scn.name} seed {seed}", rep))
    assert rep["fleet"]["collisions"] == 0
    # every robot arrives, or reports blocked: its mission failed on it, with the reason
    blocked = set(rep["fleet"]["blocked"])
    neither = [rid for rid, r in rep["robots"].items() if not r["arrived"] and int(rid) not in blocked]
    assert not neither, f"neither arrived nor blocked: {neither}"
    for rid in blocked:
        st = res.missions[f"go-{rid}"]
        assert st.status == "failed" and any(e.code == "robot_blocked" for e in st.errors), st


# --- formation -----------------------------------------------------------------------------


def leader_heading(points: np.ndarray, speed: float, t: np.ndarray) -> np.ndarray:
    """The waypoints leader's heading (counter-clockwise as the picture is seen) at ``t``
    seconds into its mission: the direction of the segment it is on."""
    seg = np.diff(points, axis=0)
    ends = np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))
    k = np.minimum(np.searchsorted(ends, speed * t), len(seg) - 1)
    return np.arctan2(-seg[k, 1], seg[k, 0])


def shape_error_px(true_pos: np.ndarray, offsets: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """RMS over the members, per step, of each one's distance to where its offset from the
    leader says it should be. Offsets are in the leader's frame (dx along its heading, dy to
    its left as seen); the leader's position is the one that fits the members best (their
    mean), so this is the error of the shape, not of tracking the path."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    dx, dy = offsets[None, :, 0], offsets[None, :, 1]
    # image (x right, y down): along = (cos φ, -sin φ), left = (-sin φ, -cos φ)
    slot = np.stack([dx * c - dy * s, -dx * s - dy * c], axis=2)  # (T, N, 2)
    leader = (true_pos - slot).mean(axis=1, keepdims=True)
    e = np.linalg.norm(true_pos - (leader + slot), axis=2)
    return np.sqrt((e * e).mean(axis=1))


def test_formation_holds_its_shape_on_open_ground_and_never_collides():
    scn = shipped("formation")
    res = run_scenario(scn)
    h = res.history
    (m,) = scn.mission_list()
    leader = m.formation.leader
    pts = np.array(leader.points, float)
    t0 = res.missions[m.id].t_start
    t = h["t"] - t0
    err = shape_error_px(h["true_pos"], np.array(m.formation.offsets, float),
                         leader_heading(pts, leader.speed, np.maximum(t, 0.0)))  # fmt: skip
    # the field: any robot within the repulsive zone of an obstacle
    obs = res.obstacles
    d = np.linalg.norm(h["true_pos"][:, :, None] - obs[None, None, :, :2], axis=3) - obs[:, 2]
    near = (d < scn.avoidance.d_max).any(axis=(1, 2))
    t_in, t_out = t[near][0], t[near][-1]
    open_ground = (t >= 5.0) & (t < t_in)
    after = t >= t_out + 5.0  # to the end of the run: moving on, then holding the last slots
    rms_open = float(np.sqrt(np.mean(err[open_ground] ** 2)))
    print(f"formation: shape error RMS {rms_open:.2f} px on open ground (t 5..{t_in:.1f} s), "
          f"max {err[after].max() if after.any() else math.nan:.2f} px from 5 s after the field "
          f"(left it at t {t_out:.1f} s), max {err.max():.2f} px overall; "
          f"{summary('formation', res.report)}")  # fmt: skip
    assert open_ground.sum() > 40, f"no open ground before the field (reached at {t_in:.1f} s)"
    assert rms_open <= 5.0
    assert res.report["fleet"]["collisions"] == 0
    assert res.report["fleet"]["all_arrived"] is True
    assert after.any(), f"the run ends before 5 s after the field (left it at {t_out:.1f} s)"
    assert err[after].max() <= 5.0  # back in shape within 5 s of leaving the field


def test_plots_of_a_large_fleet(tmp_path):
    """32 robots: one colour each, ids at the starts instead of a legend, and distance.png."""
    scn = shipped("swap32")
    res = run_scenario(msgspec.structs.replace(scn, duration=5.0))
    names = {p.name for p in write_plots(res, tmp_path)}
    assert {"path.png", "error.png", "distance.png"} <= names
    assert len(set(robot_colors(32))) == 32
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- convoy --------------------------------------------------------------------------------


def test_convoy_keeps_its_gaps_on_the_polynomial():
    """Once every robot is on the path (the last one starts (n-1)·gap/speed after the leader,
    plus 5 s), until the leader's end: each robot's straight-line distance to its predecessor
    within ±20% of gap_px (the chord of a 45 px arc of this curve is within 1% of it)."""
    scn = shipped("convoy")
    res = run_scenario(scn)
    h = res.history
    (m,) = scn.mission_list()
    spec = m.convoy
    lead = spec.leader
    xs = np.linspace(lead.x_start, lead.x_end, 4001)
    ys = np.polynomial.polynomial.polyval(xs, lead.coeffs)
    length = float(np.hypot(np.diff(xs), np.diff(ys)).sum())
    t = h["t"] - res.missions[m.id].t_start
    n = len(m.robots)
    window = (t >= (n - 1) * spec.gap_px / lead.speed + 5.0) & (t <= length / lead.speed)
    p = h["true_pos"][:, [res.ids.index(r) for r in m.robots]]
    ratio = np.linalg.norm(np.diff(p, axis=1), axis=2)[window] / spec.gap_px  # (T', n-1)
    print(f"convoy: gap / gap_px {ratio.min():.3f}..{ratio.max():.3f} over "
          f"t {t[window][0]:.1f}..{t[window][-1]:.1f} s; {summary('convoy', res.report)}")  # fmt: skip
    assert window.sum() > 100
    assert ratio.min() >= 0.8 and ratio.max() <= 1.2
    assert res.report["fleet"]["all_arrived"] is True
    assert res.report["fleet"]["collisions"] == 0

"""The safety layer on its own: directional sizes, the margin that never closes, the share
split, and the follow credit among robots that move together."""

import numpy as np
import pytest

from control.avoidance import ImpedanceAvoidance
from control.params import Avoidance, Safety
from control.safety import Bodies, SafetyLayer, extent, isotropic, widest

EAST, WEST = np.array([1.0, 0.0]), np.array([-1.0, 0.0])


def squashed(wide: float, tall: float) -> np.ndarray:
    """The shape of a marker ``wide`` px across and ``tall`` px high on the picture."""
    return np.array([wide * wide, 0.0, tall * tall])


def two_robots(layer: SafetyLayer, gap_px: float, heading_a=EAST, vel_b=(0.0, 0.0),
               shape=None, size=10.0, moving=(True, True)):  # fmt: skip
    """Robot 0 at the origin heading ``heading_a``; robot 1 ``gap_px`` to its east, facing west."""
    pos = np.array([[0.0, 0.0], [gap_px, 0.0]])
    heading = np.stack([heading_a, WEST])
    vel = np.array([[0.0, 0.0], vel_b])
    return layer.bounds(pos, heading, np.full(2, size), vel, np.ones(2, bool),
                        np.array(moving), Bodies.none(), np.zeros((0, 3)), shape)  # fmt: skip


def test_extent_follows_the_foreshortening():
    s = squashed(16.0, 5.0)[None]
    assert extent(s, EAST[None])[0] == pytest.approx(16.0)
    assert extent(s, np.array([[0.0, 1.0]]))[0] == pytest.approx(5.0)
    assert widest(s)[0] == pytest.approx(16.0)
    # a rotated shape: its widest way is along the rotation
    a = np.radians(30.0)
    j = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.diag([16.0, 5.0])
    m = j @ j.T
    rot = np.array([[m[0, 0], m[0, 1], m[1, 1]]])
    assert extent(rot, np.array([[np.cos(a), np.sin(a)]]))[0] == pytest.approx(16.0)
    assert widest(rot)[0] == pytest.approx(16.0)
    assert np.allclose(isotropic(np.array([9.0])), [[81.0, 0.0, 81.0]])


def test_a_foreshortened_pair_is_held_apart_along_its_wide_axis():
    """Two markers 16 px wide and 5 px tall (sqrt(area) ~ 9 px) side by side, 24 px apart:
    judged by the scalar size they are 2.7 sizes apart and may close; along the line
    between them they are 1.5 sizes apart, inside the margin, and may not."""
    p = Safety()
    iso = SafetyLayer(2, p)
    lo, hi = two_robots(iso, 24.0, size=np.sqrt(16.0 * 5.0))
    assert hi[0] > 1.0
    shaped = SafetyLayer(2, p)
    shape = np.stack([squashed(16.0, 5.0)] * 2)
    lo, hi = two_robots(shaped, 24.0, shape=shape, size=np.sqrt(16.0 * 5.0))
    assert hi[0] <= 1e-9  # no closing at all
    assert lo[0] <= 0.0  # backing away stays allowed
    # the same pair one above the other is far apart in its short sizes: free to close
    pos = np.array([[0.0, 0.0], [0.0, 24.0]])
    heading = np.array([[0.0, 1.0], [0.0, -1.0]])
    lo, hi = shaped.bounds(pos, heading, np.full(2, 9.0), np.zeros((2, 2)), np.ones(2, bool),
                           np.ones(2, bool), Bodies.none(), np.zeros((0, 3)), shape)  # fmt: skip
    assert hi[0] > 1.0


def test_inside_the_margin_the_gap_is_held_and_stopping_is_allowed():
    layer = SafetyLayer(2, Safety())
    lo, hi = two_robots(layer, 15.0)  # 1.5 sizes: inside the 1.7 sizes of the gap
    assert hi[0] == pytest.approx(0.0, abs=1e-9)
    assert lo[0] <= 0.0 <= hi[0]
    # facing away, it may leave at any speed
    lo, hi = two_robots(layer, 15.0, heading_a=WEST)
    assert lo[0] <= 0.0 and hi[0] == np.inf


def test_the_closing_share_is_split_by_priority_and_taken_whole_against_a_parked_robot():
    p = Safety(lead_s=0.0)
    layer = SafetyLayer(2, p)
    gap = 40.0
    h = gap - p.robot_gap * 10.0
    _, hi = two_robots(layer, gap)
    # robot 0 has the lower id: it goes first, taking the smaller share of the closing
    assert hi[0] == pytest.approx((0.5 - p.priority_split) * p.gamma * h)
    _, hi = two_robots(layer, gap, moving=(True, False))
    assert hi[0] == pytest.approx(p.gamma * h)


def test_a_robot_follows_a_leaving_mate_but_not_a_stranger():
    """Inside the margin behind a robot that drives away at 10 px/s: a robot of the same
    moving-together mission may follow at ``follow_credit`` of that speed; any other robot
    may not close at all (it cannot know the one ahead will keep going)."""
    p = Safety()
    layer = SafetyLayer(2, p)
    _, hi = two_robots(layer, 15.0, vel_b=(10.0, 0.0))
    assert hi[0] == pytest.approx(0.0, abs=1e-9)
    layer.group = np.array([0, 0])
    _, hi = two_robots(layer, 15.0, vel_b=(10.0, 0.0))
    assert hi[0] == pytest.approx(p.follow_credit * 10.0)
    layer.group = np.array([0, 1])
    _, hi = two_robots(layer, 15.0, vel_b=(10.0, 0.0))
    assert hi[0] == pytest.approx(0.0, abs=1e-9)


def test_two_robots_driven_at_each_other_never_close_the_gap():
    """Kinematic loop: both want 30 px/s head-on; with their speeds clipped into the bounds
    every step the centre distance never drops below the gap it started outside of."""
    p = Safety(lead_s=0.0)
    layer = SafetyLayer(2, p)
    pos = np.array([[0.0, 0.0], [100.0, 0.0]])
    heading = np.stack([EAST, WEST])
    size = np.full(2, 10.0)
    dt, closest = 0.02, np.inf
    vel = np.zeros((2, 2))
    for _ in range(500):
        layer.bounds(pos, heading, size, vel, np.ones(2, bool), np.ones(2, bool),
                     Bodies.none(), np.zeros((0, 3)))  # fmt: skip
        speed = layer.apply(np.full(2, 30.0))
        vel = heading * speed[:, None]
        pos = pos + vel * dt
        closest = min(closest, float(np.hypot(*(pos[1] - pos[0]))))
    assert closest >= p.robot_gap * 10.0 - 1e-6
    assert closest < p.robot_gap * 10.0 + 5.0  # they did close in, as far as allowed


def test_the_picture_edges_hold_a_robot_inside():
    """A robot near the right edge heading out slows to a stop before the margin (beyond,
    it would be lost to the camera); heading back in it is free; without the picture's
    size there is no wall."""
    p = Safety()
    layer = SafetyLayer(1, p)
    layer.image = (1280.0, 720.0)
    args = (np.full(1, 10.0), np.zeros((1, 2)), np.ones(1, bool), np.ones(1, bool),
            Bodies.none(), np.zeros((0, 3)))  # fmt: skip
    # 20 px from the edge: its centre must stay half a size + 4 px inside, so 11 px of gap
    # are left, closed at most at gamma * 11 px/s
    pos = np.array([[1260.0, 360.0]])
    _, hi = layer.bounds(pos, EAST[None], *args)
    assert hi[0] == pytest.approx(p.gamma * (20.0 - p.edge_sizes * 10.0 - p.obstacle_margin_px))
    _, hi = layer.bounds(np.array([[1275.0, 360.0]]), EAST[None], *args)
    assert hi[0] <= 1e-9  # inside the edge's margin already: no further out
    _, hi = layer.bounds(pos, WEST[None], *args)
    assert hi[0] == np.inf
    layer.image = None
    _, hi = layer.bounds(pos, EAST[None], *args)
    assert hi[0] == np.inf
    # far from every edge the wall does not bind
    layer.image = (1280.0, 720.0)
    _, hi = layer.bounds(np.array([[640.0, 360.0]]), EAST[None], *args)
    assert hi[0] == np.inf


def crowd(n: int = 24, seed: int = 3):
    """A crowded field: ``n`` robots moving every way, two other controllers' robots (one
    stale), two obstacles, the picture's edges; robot 0 without a pose."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform([0.0, 0.0], [400.0, 300.0], (n, 2))
    vel = rng.normal(0.0, 20.0, (n, 2))
    present = np.ones(n, bool)
    present[0] = False
    others = Bodies(rng.uniform([0.0, 0.0], [400.0, 300.0], (2, 2)), rng.normal(0.0, 10.0, (2, 2)),
                    np.full(2, 14.0), np.array([True, False]), np.array([100.0, 101.0]))  # fmt: skip
    obstacles = np.array([[200.0, 150.0, 25.0], [90.0, 220.0, 20.0]])
    return pos, vel, present, others, obstacles, rng


def test_probed_directions_are_what_limit_along_gives_for_them():
    """The detour's probes judged in the same pass as the heading (``probed``) are the
    speeds limit_along allows along them afterwards, and the heading's bounds do not
    depend on whether probes came along."""
    pos, vel, present, others, obstacles, rng = crowd()
    n = len(pos)
    a = rng.uniform(-np.pi, np.pi, (n, 5))
    probes = np.stack([np.cos(a), np.sin(a)], axis=-1)  # (N, K, 2)
    heading = probes[:, 0]
    layer = SafetyLayer(n, Safety())
    layer.image = (400.0, 300.0)
    args = (pos, heading, np.full(n, 14.0), vel, present, present, others, obstacles)
    lo, hi = layer.bounds(*args)
    lo_p, hi_p = layer.bounds(*args, probes=probes)
    assert np.array_equal(lo, lo_p) and np.array_equal(hi, hi_p)
    assert layer.probed.shape == (n, 5)
    assert np.array_equal(layer.probed, layer.limit_along(probes.transpose(1, 0, 2)).T)
    assert np.array_equal(layer.probed[:, 0], layer.limit_along(heading))
    assert np.isfinite(layer.probed).any() and np.isinf(layer.probed[0]).all()  # 0 has no pose


def test_the_impedance_reuses_the_safety_layers_distances_to_the_same_result():
    pos, vel, present, others, obstacles, rng = crowd()
    n = len(pos)
    layer = SafetyLayer(n, Safety())
    layer.prepare(pos, np.full(n, 14.0), vel, present, present, others, obstacles)
    v_d = rng.normal(0.0, 15.0, (n, 2))
    phi = rng.uniform(-np.pi, np.pi, n)
    own, shared = ImpedanceAvoidance(n, Avoidance()), ImpedanceAvoidance(n, Avoidance())
    for _ in range(5):
        a = own.step(pos, phi, np.full(n, 14.0), v_d, present, obstacles, 0.05, vel)
        b = shared.step(pos, phi, np.full(n, 14.0), v_d, present, obstacles, 0.05, vel,
                        near=layer.near)  # fmt: skip
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.array_equal(own.force, shared.force) and np.array_equal(own.psi, shared.psi)
    assert (own.force > 0).any()  # the crowd pushes: the comparison is not of zeros

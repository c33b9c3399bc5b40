"""Reference trajectories: analytic derivatives agree with finite differences."""

import numpy as np
import pytest
from reference_helpers import FD_STEP_S, probe_times

from control.specs import CircleSpec, HoldSpec, LineSpec, PolynomialSpec, WaypointsSpec
from control.trajectory import BatchSampler, CircleRef, make_reference

SPECS = [
    LineSpec(start=(100.0, 600.0), velocity=(13.0, -16.05)),
    CircleSpec(center=(640.0, 360.0), radius=75.0, omega=0.18, phase=0.3),
    CircleSpec(center=(640.0, 360.0), radius=40.0, omega=-0.5),
    PolynomialSpec(coeffs=[-1376.3, 8.6389, -0.013889, 7.2338e-06], x_start=400, x_end=880, speed=12),
    PolynomialSpec(coeffs=[300.0, 0.2, 0.001], x_start=900, x_end=300, speed=20),
    WaypointsSpec(points=[(100.0, 100.0), (300.0, 100.0), (300.0, 300.0)], speed=15, loop=True),
]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: type(s).__name__)
def test_derivatives_match_finite_differences(spec):
    ref = make_reference(spec)
    h = FD_STEP_S
    for t in probe_times(ref, 23):
        s = ref.sample(t)
        before, after = ref.sample(t - h), ref.sample(t + h)
        v_num = (after.p - before.p) / (2 * h)
        a_num = (after.v - before.v) / (2 * h)
        np.testing.assert_allclose(s.v, v_num, atol=1e-3 * (1 + np.abs(v_num).max()))
        if not isinstance(spec, WaypointsSpec):  # corners aside, segments have a = 0
            np.testing.assert_allclose(s.a, a_num, atol=5e-3 * (1 + np.abs(a_num).max()))


def test_circle_is_counter_clockwise_as_seen_and_has_its_radius():
    ref = make_reference(CircleSpec(center=(640.0, 360.0), radius=75.0, omega=0.18))
    ts = np.linspace(0, 30, 200)
    pts = np.array([ref.sample(t).p for t in ts])
    np.testing.assert_allclose(np.linalg.norm(pts - [640, 360], axis=1), 75.0)
    # counter-clockwise as the picture is seen: the angle atan2(-dy, dx) increases
    ang = np.unwrap(np.arctan2(-(pts[:, 1] - 360), pts[:, 0] - 640))
    assert np.all(np.diff(ang) > 0)


def test_polynomial_runs_at_its_tangential_speed_and_ends():
    spec = PolynomialSpec(coeffs=[-1376.3, 8.6389, -0.013889, 7.2338e-06], x_start=400, x_end=880, speed=12)
    ref = make_reference(spec)
    speeds = [np.linalg.norm(ref.sample(t).v) for t in np.linspace(0.1, ref.end_time - 0.1, 50)]
    np.testing.assert_allclose(speeds, 12.0, rtol=1e-9)
    end = ref.sample(ref.end_time + 5)
    assert end.p[0] == pytest.approx(880.0)
    assert np.all(end.v == 0) and ref.finished(ref.end_time + 0.01)
    # the points lie on the polynomial
    p = ref.sample(17.0).p
    assert p[1] == pytest.approx(np.polynomial.polynomial.polyval(p[0], spec.coeffs))


def test_waypoints_and_hold():
    wp = make_reference(WaypointsSpec(points=[(0.0, 0.0), (30.0, 40.0)], speed=10))
    assert wp.end_time == pytest.approx(5.0)
    np.testing.assert_allclose(wp.sample(2.5).p, [15, 20])
    np.testing.assert_allclose(wp.sample(99).p, [30, 40])
    hold = make_reference(HoldSpec(point=(5.0, 6.0)))
    assert hold.end_time is None and np.all(hold.sample(3).v == 0)
    np.testing.assert_allclose(hold.sample(3).p, [5, 6])


def test_a_batch_samples_each_reference_as_it_samples_itself():
    """BatchSampler (the fleet core's one call per frame): every reference, the circles
    among them sampled together, gives the floats its own sample() gives, before its start
    (t <= 0) too; for a mixed set, only circles, and only other references."""
    rng = np.random.default_rng(4)
    mixed = [make_reference(SPECS[i % len(SPECS)]) for i in range(14)]
    circles = [make_reference(CircleSpec(center=(10.0 * i, 20.0), radius=5.0 + i, omega=1.0))
               for i in range(5)]  # fmt: skip
    others = [r for r in mixed if not isinstance(r, CircleRef)]
    assert 0 < len(others) < len(mixed)
    for refs in (mixed, circles, others):
        sampler = BatchSampler(refs)
        for _ in range(3):
            t = rng.uniform(-2.0, 40.0, len(refs))
            t[:2] = 0.0, -0.0
            p, v, a = sampler.sample(t)
            for k, ref in enumerate(refs):
                s = ref.sample(t[k])
                for got, want in ((p[k], s.p), (v[k], s.v), (a[k], s.a)):
                    np.testing.assert_array_equal(got, want)

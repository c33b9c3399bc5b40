"""The compiled kernels (control.kernels) against the vectorised numpy they replaced
(numpy_oracle.py, the test oracle): the same bounds, forces and commands up to rounding, on
random crowds with other controllers' robots, stale ones, obstacles, the picture's edges,
robots without a pose, parked ones, mission groups and narrow-gate ignores."""

from __future__ import annotations

import msgspec
import numpy as np
import numpy_oracle
import pytest
from numpy_oracle import NumpyImpedance, NumpySafetyLayer

from control import kernels
from control.angles import heading_vector
from control.avoidance import ImpedanceAvoidance
from control.controller import Command, FleetController, Measurement, Targets
from control.jacobian import update_jacobian
from control.observer import MatchedRate
from control.params import Avoidance, ControllerParams, Safety
from control.safety import Bodies, SafetyLayer

RTOL = 1e-9


def close(a, b, atol=1e-9) -> None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert np.array_equal(np.isinf(a) & (a > 0), np.isinf(b) & (b > 0))
    assert np.array_equal(np.isinf(a) & (a < 0), np.isinf(b) & (b < 0))
    fin = np.isfinite(a) & np.isfinite(b)
    np.testing.assert_allclose(a[fin], b[fin], rtol=RTOL, atol=atol)


def shapes(rng, n: int, size: np.ndarray) -> np.ndarray:
    """Random apparent marker shapes J Jᵀ (a foreshortened, rotated square)."""
    ang = rng.uniform(0, np.pi, n)
    squash = rng.uniform(0.6, 1.0, n)
    c, s = np.cos(ang), np.sin(ang)
    a, b = size, size * squash
    return np.stack([a * a * c * c + b * b * s * s, (a * a - b * b) * c * s,
                     a * a * s * s + b * b * c * c], axis=1)  # fmt: skip


def crowd(rng, n: int, k: int, m: int):
    size = rng.uniform(12.0, 18.0, n)
    pos = rng.uniform([20.0, 20.0], [420.0, 320.0], (n, 2))
    vel = rng.normal(0.0, 30.0, (n, 2))
    present = rng.random(n) > 0.1
    moving = present & (rng.random(n) > 0.2)
    if k:
        osize = rng.uniform(12.0, 18.0, k)
        yields = rng.random(k) > 0.4
        others = Bodies(rng.uniform([20.0, 20.0], [420.0, 320.0], (k, 2)),
                        np.where(yields[:, None], rng.normal(0, 20, (k, 2)), 0.0), osize,
                        yields, rng.permutation(k) + 100.0, shapes(rng, k, osize))  # fmt: skip
    else:
        others = Bodies.none()
    obstacles = np.column_stack([rng.uniform([50, 50], [400, 300], (m, 2)),
                                 rng.uniform(10, 40, m)])  # fmt: skip
    shape = shapes(rng, n, size) if rng.random() < 0.7 else None
    return size, pos, vel, present, moving, others, obstacles, shape


@pytest.mark.parametrize("seed", range(12))
def test_the_safety_kernels_give_the_numpy_bounds(seed):
    rng = np.random.default_rng(seed)
    n, k, m = int(rng.integers(1, 70)), int(rng.integers(0, 5)), int(rng.integers(0, 4))
    size, pos, vel, present, moving, others, obstacles, shape = crowd(rng, n, k, m)
    layers = [SafetyLayer(n, Safety()), NumpySafetyLayer(n, Safety())]
    group = np.where(rng.random(n) < 0.5, rng.integers(0, 3, n), -1)
    rank = rng.permutation(n).astype(float)
    image = (440.0, 340.0) if seed % 3 else None
    heading = rng.normal(size=(n, 2))
    heading /= np.linalg.norm(heading, axis=1)[:, None]
    probes = rng.normal(size=(n, 6, 2))
    probes /= np.linalg.norm(probes, axis=2)[..., None]
    speed = rng.normal(0, 50, n)
    out = []
    for layer in layers:
        layer.group, layer.rank, layer.image = group, rank, image
        lo, hi = layer.bounds(pos, heading, size, vel, present, moving, others, obstacles,
                              shape, probes)  # fmt: skip
        out.append((lo, hi, layer.probed, layer.min_gap, *layer.near,
                    layer.limit_along(heading), layer.limit_along(probes.transpose(1, 0, 2)),
                    layer.apply(speed), layer.binding))  # fmt: skip
    for a, b in zip(*out, strict=True):
        close(a, b)
    assert np.isfinite(out[0][1]).any()  # the crowd is dense enough to bind somewhere


@pytest.mark.parametrize("seed", range(12))
def test_the_impedance_kernel_gives_the_numpy_impedance(seed):
    rng = np.random.default_rng(100 + seed)
    n, m = int(rng.integers(1, 70)), int(rng.integers(0, 4))
    size, pos, vel, _, moving, _, obstacles, _ = crowd(rng, n, 0, m)
    imps = [ImpedanceAvoidance(n, Avoidance()), NumpyImpedance(n, Avoidance())]
    ignore = rng.random((n, n + m)) < 0.1 if seed % 2 else None
    phi = rng.uniform(-np.pi, np.pi, n)
    for step in range(40):
        v_d = rng.normal(0.0, 30.0, (n, 2))
        v_d[rng.random(n) < 0.1] = 0.0  # standing references travel along the heading
        p = pos + step * 0.5 * vel * 0.05
        res = [imp.step(p, phi, size, v_d, moving, obstacles, 0.05,
                        vel if seed % 3 else None, ignore) for imp in imps]  # fmt: skip
        for a, b in zip(*res, strict=True):
            close(a, b)
        for name in ("x_a", "x_a_dot", "psi", "force", "clearance"):
            close(getattr(imps[0], name), getattr(imps[1], name))
    assert (imps[0].x_a > 0).any() or n == 1  # some robot was pushed


# -- the controller's step as its parts, one call each (as it was before kernels.control_plan
# and kernels.control_command did it whole): on the kernels, or on the numpy oracle


def kernel_estimate(ctrl, v_meas, omega, learn, dt):
    """The new ``(jv, jw)`` of ``kernels.jacobian_update`` (matched filter in place)."""
    f64, m = kernels.f64, ctrl.matched
    state = (False, *(ctrl._no_matched,) * 4) if m is None else (True, *m.arrays())
    return kernels.jacobian_update(
        f64(ctrl.jv), f64(ctrl.jw), f64(v_meas), f64(omega), f64(ctrl.observer.v_w),
        f64(ctrl.observer.w_w), kernels.flags(learn), ctrl._est_prm, *state,
        ctrl._matched_gains, float(dt),
    )  # fmt: skip


def numpy_estimate(ctrl, v_meas, omega, learn, dt):
    """``kernel_estimate`` as numpy: ``MatchedRate.update``, then ``update_jacobian``."""
    model = np.stack([ctrl.observer.v_w, ctrl.observer.w_w])
    if ctrl.matched is not None:
        model = ctrl.matched.update(model, dt)
    j = update_jacobian(np.stack([ctrl.jv, ctrl.jw]), np.stack([v_meas, omega]), model,
                        *ctrl._estimator_rows, learn)  # fmt: skip
    return j[0], j[1]


def kernel_law(ctrl, vx, vy, ax, ay, v_r, phi_new, meas, v_meas, dt):
    f64 = kernels.f64
    return kernels.heading_speed_law(
        f64(vx), f64(vy), f64(ax), f64(ay), f64(v_r), f64(phi_new), f64(ctrl.phi_r),
        f64(meas.phi), f64(meas.omega), f64(v_meas), kernels.flags(ctrl._primed),
        f64(ctrl.phi_r_rate_lp), f64(ctrl.jv), f64(ctrl.jw), f64(ctrl.gains), ctrl._law_prm,
        float(dt),
    )  # fmt: skip


def kernel_mix(ctrl, u_plus, u_minus, go):
    f64 = kernels.f64
    return kernels.wheel_commands(f64(u_plus), f64(u_minus), kernels.flags(go),
                                  ctrl.params.model.u_max)  # fmt: skip


def kernel_probes(ctrl, v_cr):
    return kernels.detour_probes(kernels.f64(v_cr), ctrl._turns, ctrl.detour)


def kernel_detour(ctrl, speed, allowed, go, dt):
    sp = ctrl.params.safety
    return kernels.detour_choice(
        speed, kernels.f64(allowed), kernels.flags(go), ctrl.detour, ctrl._turns,
        sp.detour_min_ratio, sp.detour_min_speed, sp.detour_decay, float(dt),
    )  # fmt: skip


KERNEL_PARTS = (kernel_estimate, kernels.reference_velocity, kernel_probes, kernel_detour,
                kernels.turn_right, kernel_law, kernel_mix)  # fmt: skip
NUMPY_PARTS = (numpy_estimate, numpy_oracle.reference_velocity, numpy_oracle.detour_probes,
               numpy_oracle.detour, numpy_oracle.turn_right, numpy_oracle.law,
               numpy_oracle.mix)  # fmt: skip


def separate_step(ctrl, parts, meas, ref, obstacles, dt, others=None, avoid_ignore=None):
    """``FleetController.step`` of ``ctrl`` as its parts (``KERNEL_PARTS`` or
    ``NUMPY_PARTS``), with ``ctrl.safety`` and ``ctrl.avoid`` (the classes or the oracle's):
    the step as it was before it was one kernel, state and all."""
    estimate, reference_velocity, probes_of, detour, turn_right, law, mix = parts
    f64 = kernels.f64
    usable = ~meas.lost
    go = usable & ref.active
    heading = heading_vector(meas.phi)
    vel = meas.vel
    v_meas = vel[:, 0] * heading[:, 0] + vel[:, 1] * heading[:, 1]
    learn = ctrl.adapt & usable & meas.fresh
    ctrl.jv, ctrl.jw = estimate(ctrl, v_meas, meas.omega, learn, dt)
    ctrl.safety.prepare(meas.pos, meas.size, meas.vel, usable, go,
                        others or Bodies.none(), obstacles, meas.shape)  # fmt: skip
    offset, offset_rate = ctrl.avoid.step(
        meas.pos, meas.phi, meas.size, ref.v, go, obstacles, dt, meas.vel, avoid_ignore,
        heading, ctrl.safety.near,
    )  # fmt: skip
    v_cr, a_cr = reference_velocity(
        f64(ref.p), f64(ref.v), f64(ref.a), f64(offset), f64(offset_rate), f64(meas.pos),
        f64(meas.vel), f64(ctrl.gains),
    )  # fmt: skip
    speed, probes = probes_of(ctrl, v_cr)
    ctrl.safety.judge(heading, probes)
    ctrl.detour = detour(ctrl, speed, ctrl.safety.probed, go, dt)
    vx, vy, ax, ay, v_r = turn_right(v_cr, a_cr, f64(ctrl.detour))
    phi_new = np.arctan2(-vy, vx)
    phi_r, ctrl.phi_r_rate_lp, ctrl.phi_r_acc, u_plus, u_minus = law(
        ctrl, vx, vy, ax, ay, v_r, phi_new, meas, v_meas, dt)  # fmt: skip
    u_plus = np.where(go, ctrl.safety.apply(u_plus * ctrl.jv) / ctrl.jv, 0.0)
    u_plus, u_minus, u_left, u_right = mix(ctrl, u_plus, u_minus, go)
    ctrl.u_plus, ctrl.u_minus = u_plus, u_minus
    ctrl.observer.advance(u_plus, u_minus, dt)
    ctrl.phi_r = np.where(usable, phi_r, ctrl.phi_r)
    ctrl._primed = go.copy()
    err = np.hypot(*(ref.p - meas.pos).T)
    off = np.sqrt(offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1])
    avoiding = (np.abs(ctrl.avoid.psi) > 1e-3) | (off > 1.0)
    return Command(u_left, u_right, err, avoiding & go)


@pytest.mark.parametrize("seed", range(6))
def test_a_controller_on_the_kernels_commands_what_the_numpy_one_does(seed):
    """Whole control steps on a random crowd closing in on itself: the commands agree to
    1e-9 relative over many steps (the state, Jacobians and detours included)."""
    rng = np.random.default_rng(200 + seed)
    n = 48
    size, pos, vel, present, moving, others, obstacles, shape = crowd(rng, n, 3, 3)
    ctrls = [FleetController(n, ControllerParams()), FleetController(n, ControllerParams())]
    ref_ctrl = ctrls[1]
    ref_ctrl.avoid = NumpyImpedance(n, ref_ctrl.params.avoidance)
    ref_ctrl.safety = NumpySafetyLayer(n, ref_ctrl.params.safety)
    for c in ctrls:
        c.safety.image = (440.0, 340.0)
    goal = rng.uniform([20.0, 20.0], [420.0, 320.0], (n, 2))
    phi = rng.uniform(-np.pi, np.pi, n)
    for step in range(60):
        p = pos + (goal - pos) * min(step / 60.0, 1.0)
        meas = Measurement(p, vel, phi + 0.01 * step, rng.normal(0, 0.2, n), size,
                           np.ones(n, bool), ~present, shape)  # fmt: skip
        ref = Targets(goal, (goal - p) * 0.2, np.zeros((n, 2)), moving)
        cmds = [ctrls[0].step(meas, ref, obstacles, 0.05, others),
                separate_step(ref_ctrl, NUMPY_PARTS, meas, ref, obstacles, 0.05, others)]
        close(cmds[0].u_left, cmds[1].u_left, atol=1e-12)
        close(cmds[0].u_right, cmds[1].u_right, atol=1e-12)
        assert np.array_equal(cmds[0].avoiding, cmds[1].avoiding)
        close(ctrls[0].detour, ctrls[1].detour, atol=1e-12)
    assert ctrls[0].safety.binding.any() and (ctrls[0].detour > 0).any()


STATE = ("jv", "jw", "detour", "phi_r", "phi_r_rate_lp", "phi_r_acc", "u_plus", "u_minus",
         "_primed")  # fmt: skip
AVOID_STATE = ("x_a", "x_a_dot", "psi", "force", "clearance", "offset")
SAFETY_STATE = ("lo", "hi", "binding", "min_gap", "probed")


@pytest.mark.parametrize(("seed", "safety_on"), [(0, True), (1, True), (2, True), (3, False)])
def test_the_fused_step_is_its_parts_to_the_last_bit(seed, safety_on):
    """``FleetController.step`` (kernels.control_plan and control_command) against the
    same step made of its separate kernels (``separate_step``): the same floats in every
    command and every piece of state, over hundreds of steps of a crowd that closes in on
    itself and on obstacles, with other controllers' robots, robots that lose their pose
    and come back, inactive ones, a matched measurement filter, narrow-gate ignores,
    marker shapes, mission groups, the picture's edges and a frame time that varies."""
    rng = np.random.default_rng(300 + seed)
    n = 24
    size, pos, vel, _, _, others, obstacles, shape = crowd(rng, n, 3, 2)
    params = ControllerParams()
    if not safety_on:
        off = msgspec.structs.replace(params.safety, enabled=False)
        params = msgspec.structs.replace(params, safety=off)
    fused, parts = FleetController(n, params), FleetController(n, params)
    group = np.where(rng.random(n) < 0.4, rng.integers(0, 2, n), -1)
    for c in (fused, parts):
        c.match_measurement_filter((0.5, 0.2), (0.6, 0.3))
        c.safety.image, c.safety.group = (440.0, 340.0), group
    goal = rng.uniform([20.0, 20.0], [420.0, 320.0], (n, 2))
    phi = rng.uniform(-np.pi, np.pi, n)
    p = pos.copy()
    for step in range(300):
        lost = rng.random(n) < 0.08
        active = rng.random(n) > 0.15
        ref = Targets(goal, (goal - p) * 0.3, rng.normal(0, 1, (n, 2)), active)
        fresh = rng.random(n) < 0.9
        meas = Measurement(p + rng.normal(0, 0.3, (n, 2)), vel, phi, rng.normal(0, 0.3, n),
                           size, fresh, lost, shape if step % 3 else None)  # fmt: skip
        dt = 0.05 if step % 7 else 0.04
        oth = others if step % 4 else None
        ignore = rng.random((n, n + len(obstacles))) < 0.05 if step % 5 == 0 else None
        got = fused.step(meas, ref, obstacles, dt, oth, ignore)
        want = separate_step(parts, KERNEL_PARTS, meas, ref, obstacles, dt, oth, ignore)
        for name in ("u_left", "u_right", "err_px", "avoiding"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        for obj, names in ((fused, STATE), (fused.avoid, AVOID_STATE),
                           (fused.safety, SAFETY_STATE)):  # fmt: skip
            other = parts if obj is fused else getattr(parts, "avoid" if obj is fused.avoid
                                                       else "safety")  # fmt: skip
            for name in names:
                np.testing.assert_array_equal(getattr(obj, name), getattr(other, name), name)
        pairs = zip(fused.matched.arrays(), parts.matched.arrays(), strict=True)
        for a, b in ((fused.observer.v_w, parts.observer.v_w),
                     (fused.observer.w_w, parts.observer.w_w), *pairs):  # fmt: skip
            np.testing.assert_array_equal(a, b)
        if safety_on:
            for a, b in zip(fused.safety.near, parts.safety.near, strict=True):
                np.testing.assert_array_equal(a, b)
            probes = rng.normal(size=(2, n, 2))
            np.testing.assert_array_equal(fused.safety.limit_along(probes),
                                          parts.safety.limit_along(probes))  # fmt: skip
        else:
            assert fused.safety.near is None and parts.safety.near is None
            assert np.isinf(fused.safety.limit_along(np.ones((n, 2)))).all()
        # the robots move along what they were told, roughly
        speed = 0.5 * (got.u_left + got.u_right)[:, None] * 40.0
        phi = phi + 0.05 * (got.u_right - got.u_left) * 2.0
        p = np.where(lost[:, None], p, p + speed * heading_vector(phi) * dt)
        vel = speed * heading_vector(phi)
    assert fused.avoid.x_a.any()  # the impedance pushed, and with it on the barrier held
    assert fused.safety.binding.any() == safety_on and (fused.detour > 0).any() == safety_on


def test_a_fleet_of_none_steps():
    ctrl = FleetController(0)
    z2, z1, zb = np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool)
    cmd = ctrl.step(Measurement(z2, z2, z1, z1, z1, zb, zb), Targets(z2, z2, z2, zb),
                    np.zeros((0, 3)), 0.05)  # fmt: skip
    assert cmd.u_left.shape == (0,) and ctrl.safety.near is None


def test_after_warm_up_no_step_compiles_anything():
    """warm_up compiles (or loads) every kernel for the one layout and dtype the callers
    give it, whatever arrays come in (slices of other controllers' rows, integer
    obstacles, masks): a step never compiles in the middle of a run."""
    kernels.warm_up()
    before = {name: k.signatures for name, k in _dispatchers()}
    rng = np.random.default_rng(7)
    n = 12
    size, pos, vel, present, moving, _, _, _ = crowd(rng, n, 0, 0)
    rows = np.column_stack([rng.uniform(20, 400, (3, 2)), np.zeros((3, 2)), np.full(3, 15.0),
                            np.ones(3), np.arange(3) + 50.0, np.ones((3, 3))])  # fmt: skip
    others = Bodies(rows[:, 0:2], rows[:, 2:4], rows[:, 4], rows[:, 5] > 0.5, rows[:, 6],
                    rows[:, 7:10])  # as control.fleet_core builds them: slices of rows
    ctrl = FleetController(n)
    ctrl.safety.image = (440, 340)
    ctrl.safety.group = np.zeros(n, np.int32)
    meas = Measurement(pos, vel, rng.uniform(-3, 3, n), np.zeros(n), size, np.ones(n, bool),
                       ~present)  # fmt: skip
    ref = Targets(pos + 5.0, vel[:, ::-1], np.zeros((n, 2)), moving)
    ignore = np.zeros((n, n + 1), np.int8)
    ctrl.step(meas, ref, np.array([[200, 150, 20]]), 1, others, ignore)
    ctrl.step(meas, ref, np.zeros((0, 3)), 0.05)
    ImpedanceAvoidance(n, Avoidance()).step(pos[:, ::-1], meas.phi, size, vel.T.T, moving,
                                            [[100.0, 100.0, 10.0]], 0.05)  # fmt: skip
    assert {name: k.signatures for name, k in _dispatchers()} == before


def _dispatchers():
    names = ("safety_pairs", "judge", "bounds_along", "impedance", "extents", "forces",
             "detour_probes", "detour_choice", "heading_speed_law", "wheel_commands",
             "circle_samples", "jacobian_update", "reference_velocity", "turn_right",
             "control_plan", "control_command")
    return [(name, getattr(kernels, name)) for name in names]


def test_the_heading_and_speed_laws_and_the_mixing_give_numpys_floats_exactly():
    """The law and mixing kernels do numpy's arithmetic in numpy's order (cos and the
    angle wrap included): the same floats, not only close ones, also for a held or NaN
    reference heading, robots that restart their filter, and commands beyond the limits."""
    rng = np.random.default_rng(11)
    n = 400
    ctrl = FleetController(n, ControllerParams())
    ctrl.gains = ctrl.gains * rng.uniform(0.5, 2.0, (n, 5))
    ctrl.jv, ctrl.jw = rng.uniform(50, 500, n), rng.uniform(0.5, 2.0, n)
    ctrl.phi_r = np.where(rng.random(n) < 0.2, np.nan, rng.uniform(-40, 40, n))
    ctrl.phi_r_rate_lp = rng.normal(0, 1, n)
    ctrl._primed = rng.random(n) < 0.7
    vx, vy, ax, ay = (rng.normal(0, s, n) for s in (30, 30, 5, 5))
    vx[rng.random(n) < 0.1] = 0.0
    v_r, phi_new = np.hypot(vx, vy), np.arctan2(-vy, vx)
    meas = Measurement(rng.normal(0, 100, (n, 2)), rng.normal(0, 10, (n, 2)),
                       rng.uniform(-40, 40, n), rng.normal(0, 1, n), np.full(n, 15.0),
                       np.ones(n, bool), np.zeros(n, bool))  # fmt: skip
    v_meas = rng.normal(0, 20, n)
    got = kernel_law(ctrl, vx, vy, ax, ay, v_r, phi_new, meas, v_meas, 0.05)
    want = numpy_oracle.law(ctrl, vx, vy, ax, ay, v_r, phi_new, meas, v_meas, 0.05)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    go = rng.random(n) < 0.8
    u_plus, u_minus = rng.normal(0, 2, n), rng.normal(0, 2, n)
    u_plus[:3], u_minus[3:6] = (np.nan, np.inf, -np.inf), (np.nan, np.inf, -np.inf)
    mixed = kernel_mix(ctrl, u_plus, u_minus, go)
    for a, b in zip(mixed, numpy_oracle.mix(ctrl, u_plus, u_minus, go), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("matched", [False, True])
def test_the_jacobian_kernel_gives_the_numpy_estimates_exactly(matched):
    """kernels.jacobian_update: MatchedRate.update then update_jacobian of both rows, the
    same floats over many steps (learning gated by freshness, excitation and finite
    measurements; estimates projected onto their bounds)."""
    rng = np.random.default_rng(21)
    n = 300
    ctrl = FleetController(n, ControllerParams())
    if matched:
        ctrl.match_measurement_filter((0.5, 0.2), (0.6, 0.3))
    ref = MatchedRate((2, n), ctrl.matched.alpha, ctrl.matched.beta) if matched else None
    j = np.stack([ctrl.jv, ctrl.jw])
    for _ in range(30):
        ctrl.observer.v_w, ctrl.observer.w_w = rng.normal(0, 0.5, n), rng.normal(0, 0.5, n)
        v_meas, omega = rng.normal(0, 60, n), rng.normal(0, 1, n)
        v_meas[rng.random(n) < 0.05] = np.nan
        learn = rng.random(n) < 0.8
        dt = float(rng.choice([0.05, 0.1]))
        model = np.stack([ctrl.observer.v_w, ctrl.observer.w_w])
        if matched:
            model = ref.update(model, dt)
        j = update_jacobian(j, np.stack([v_meas, omega]), model, *ctrl._estimator_rows, learn)
        ctrl.jv, ctrl.jw = kernel_estimate(ctrl, v_meas, omega, learn, dt)
        np.testing.assert_array_equal(ctrl.jv, j[0])
        np.testing.assert_array_equal(ctrl.jw, j[1])
    m = ctrl.params.model
    assert (j[0] != m.jv0).any() and (j[1] != m.jw0).any()  # they learned


def test_the_kinematic_law_and_the_detour_turn_give_numpys_floats_exactly():
    rng = np.random.default_rng(31)
    n = 500
    args = [rng.normal(0, s, (n, 2)) for s in (300, 20, 3, 10, 5, 300, 20)]
    args.append(rng.uniform(0.5, 30.0, (n, 5)))
    got, want = kernels.reference_velocity(*args), numpy_oracle.reference_velocity(*args)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    detour = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, 2, n))
    got, want = kernels.turn_right(*want, detour), numpy_oracle.turn_right(*want, detour)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)

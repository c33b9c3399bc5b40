"""The control step's hot loops over robots and pairs, compiled with numba.

One job: the loops that would otherwise be hundreds of small numpy calls per frame (the
safety layer's pairs and its judgement of directions, the impedance's forces and update,
the controller's detour probes and choice, its laws). The controller's whole step is two
kernels (``control_plan``, ``control_command``) that call the others: a call from compiled
code costs nothing, one from Python a few microseconds.
The laws, their meaning and their documentation live with their classes
(``control.safety``, ``control.avoidance``, ``control.controller``); these kernels only do the arithmetic, in the
same order of operations as the vectorised form they replaced (sums may run in another
order, so results agree to rounding).

Compiled once per machine (``cache=True``: numba keeps the machine code next to this file,
or in its user cache where that is read-only) and loaded at the first call of a process;
:func:`warm_up` makes that call on tiny inputs, so no frame pays for it. Pure: arrays in,
arrays out, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

EPS_SIDE_ON = 1e-3  # |n . e| below which a constraint is met side-on (the speed cannot help)

# indices into the safety layer's parameter vector (``safety_params``)
_GAP, _STALE_M, _OBS_M, _OBS_S, _HORIZON, _LEAD, _SPLIT, _GAMMA, _FOLLOW, _EDGE, _W, _H = (
    range(12))  # fmt: skip
# indices into the impedance's parameter vector (``impedance_params``)
(_ENABLED, _DMIN, _DMAX, _N, _A, _INERTIA, _DAMP, _STIFF, _PSI_MAX, _RET_RATE, _RET_RATIO,
 _RET_CLEAR, _RDMIN, _RDMAX) = range(14)  # fmt: skip


def safety_params(p, image: tuple[float, float] | None) -> np.ndarray:
    """The constants of ``control.params.Safety`` the pair kernel needs, as one vector
    (``image``: the picture's size, its edges are walls; None: no edges)."""
    w, h = (0.0, 0.0) if image is None else image
    return np.array([p.robot_gap, p.stale_margin, p.obstacle_margin_px, p.obstacle_sizes,
                     p.horizon, p.lead_s, p.priority_split, p.gamma, p.follow_credit,
                     p.edge_sizes, w, h], float)  # fmt: skip


def impedance_params(p) -> np.ndarray:
    """The constants of ``control.params.Avoidance``, as one vector."""
    return np.array([float(p.enabled), p.d_min, p.d_max, p.n, p.force_a, p.inertia,
                     p.damping, p.stiffness, p.psi_max, p.return_rate, p.return_speed_ratio,
                     p.return_speed_clear, p.robot_d_min, p.robot_d_max], float)  # fmt: skip


F64, BOOL = np.dtype(np.float64), np.dtype(np.bool_)  # (dtype objects: the fastest to pass)


def f64(x) -> np.ndarray:
    """``x`` as the kernels take arrays: C-contiguous float64 (the same array where it
    already is). One layout and dtype per argument, so warm_up's compile serves every call;
    another one would compile anew in the middle of a run. (A caller on the hot path may
    call ``np.ascontiguousarray(x, F64)`` itself: the same, without this call's cost.)"""
    return np.ascontiguousarray(x, F64)


def flags(x) -> np.ndarray:
    """``x`` as a C-contiguous bool array (see :func:`f64`)."""
    return np.ascontiguousarray(x, BOOL)


# -- scalar helpers: numpy's semantics (NaN propagates through minimum and maximum) ----------


@njit(cache=True, inline="always")
def _max(a, b):
    if a != a:
        return a
    return a if a >= b else b


@njit(cache=True, inline="always")
def _min(a, b):
    if a != a:
        return a
    return a if a <= b else b


@njit(cache=True)
def extent1(s0, s1, s2, nx, ny):
    """``control.safety.extent`` of one shape along one unit direction."""
    q = s0 * nx**2 + 2.0 * s1 * nx * ny + s2 * ny**2
    return math.sqrt(_max(q, 1.0))


@njit(cache=True)
def extents(shape, n):
    out = np.empty(len(shape))
    for i in range(len(shape)):
        out[i] = extent1(shape[i, 0], shape[i, 1], shape[i, 2], n[i, 0], n[i, 1])
    return out


@njit(cache=True)
def force1(d, d_min, d_max, a, n):
    """``control.avoidance.force_law`` at one distance."""
    b = a / (d_max - d_min) ** n
    f = a - b * _max(d - d_min, 0.0) ** n
    return _min(_max(f, 0.0), a) if d < d_max else 0.0


@njit(cache=True)
def forces(d, d_min, d_max, a, n):
    out = np.empty(len(d))
    for i in range(len(d)):
        out[i] = force1(d[i], d_min[i], d_max[i], a, n)
    return out


# -- the safety layer ---------------------------------------------------------------------


@njit(cache=True)
def safety_pairs(pos, vel, shape, wide, rank, moving, group, present,
                 opos, ovel, oshape, owide, orank, oyields, obstacles, prm):  # fmt: skip
    """Every constraint of the fleet's robots (``SafetyLayer.prepare``).

    Bodies are the fleet (``pos``… ``present``, N), other robots (``opos``… ``oyields``, K)
    and obstacles (M, 3), in that order. Returns ``near``: dx, dy, d2 (3, N, N + K + M),
    robot minus body, and the kept constraints sorted by robot (its pairs in body order, then the
    picture's edges left, right, top, bottom): ``starts`` (N + 1) the segment of each robot,
    ``nrm`` (P, 2) and ``rhs`` (P,); and ``min_gap`` (N,), each robot's smallest gap ``h``."""
    n, k, m = len(pos), len(opos), len(obstacles)
    nb = n + k + m
    gap_half = 0.5 * prm[_GAP]
    lead = prm[_LEAD]
    horizon = prm[_HORIZON]
    own_reach = max(gap_half, prm[_OBS_S]) + horizon
    # every body's properties, as columns (rows of two tables: one allocation each)
    table = np.empty((14, nb))
    bx, by, bvx, bvy = table[0], table[1], table[2], table[3]
    s0, s1, s2 = table[4], table[5], table[6]
    bwide, brank, bgroup, radius = table[7], table[8], table[9], table[10]
    bgap, reach, speed = table[11], table[12], table[13]
    bvx[:], bvy[:], s0[:], s1[:], s2[:] = 0.0, 0.0, 1.0, 1.0, 1.0
    bwide[:], brank[:], bgroup[:], radius[:] = 0.0, -np.inf, -1.0, 0.0
    marks = np.empty((3, nb), np.bool_)
    yields, robot, valid = marks[0], marks[1], marks[2]
    yields[:], robot[:], valid[:] = False, False, True
    for j in range(n):
        bx[j], by[j], bvx[j], bvy[j] = pos[j, 0], pos[j, 1], vel[j, 0], vel[j, 1]
        s0[j], s1[j], s2[j] = shape[j, 0], shape[j, 1], shape[j, 2]
        bwide[j], brank[j], yields[j], bgroup[j] = wide[j], rank[j], moving[j], group[j]
        robot[j], valid[j] = True, present[j]
        bgap[j] = gap_half
    for q in range(k):
        j = n + q
        bx[j], by[j], bvx[j], bvy[j] = opos[q, 0], opos[q, 1], ovel[q, 0], ovel[q, 1]
        s0[j], s1[j], s2[j] = oshape[q, 0], oshape[q, 1], oshape[q, 2]
        bwide[j], brank[j], yields[j] = owide[q], orank[q], oyields[q]
        robot[j] = True
        bgap[j] = gap_half + (0.0 if oyields[q] else 1.0) * prm[_STALE_M]
    for q in range(m):
        j = n + k + q
        bx[j], by[j] = obstacles[q, 0], obstacles[q, 1]
        radius[j] = obstacles[q, 2] + prm[_OBS_M]
        bgap[j] = gap_half
    for j in range(nb):
        speed[j] = math.sqrt(bvx[j] * bvx[j] + bvy[j] * bvy[j])
        reach[j] = bgap[j] * bwide[j] if robot[j] else radius[j]
    near = np.empty((3, n, nb))
    dxs, dys, d2s = near[0], near[1], near[2]
    cap = 8 * n + 16
    nrm = np.empty((cap, 2))
    rhs = np.empty(cap)
    starts = np.zeros(n + 1, np.int64)
    min_gap = np.full(n, np.inf)
    split, gamma, follow = prm[_SPLIT], prm[_GAMMA], prm[_FOLLOW]
    edges = prm[_W] > 0.0
    p = 0
    for i in range(n):
        starts[i] = p
        xi, yi, wi = pos[i, 0], pos[i, 1], wide[i]
        ti = own_reach * wi + lead * speed[i] + 1.0
        for j in range(nb):
            dx, dy = xi - bx[j], yi - by[j]
            d2 = dx * dx + dy * dy
            dxs[i, j], dys[i, j], d2s[i, j] = dx, dy, d2
            # broad phase: within both reaches plus what both speeds close in lead_s
            tight = ti + (reach[j] + lead * speed[j])
            if not (d2 < tight * tight) or j == i or not (present[i] and valid[j]):
                continue
            dist = math.sqrt(d2)
            length = max(dist, 1e-9)
            nx, ny = dx / length, dy / length
            if robot[j]:
                r_i = gap_half * extent1(shape[i, 0], shape[i, 1], shape[i, 2], nx, ny)
                r_j = bgap[j] * extent1(s0[j], s1[j], s2[j], nx, ny)
            else:
                r_i = prm[_OBS_S] * wi
                r_j = radius[j]
            h = dist - r_i - r_j
            closing = nx * (vel[i, 0] - bvx[j]) + ny * (vel[i, 1] - bvy[j])
            h = h + lead * _min(closing, 0.0)
            far = reach[j] + own_reach * wi + lead * 200.0  # the outer limit: 200 px/s
            if not (h < horizon * wi and d2 < far * far):
                continue
            mine = 0.5 - split if rank[i] < brank[j] else 0.5 + split
            share = mine if yields[j] else 1.0
            j_towards = nx * bvx[j] + ny * bvy[j]
            mates = group[i] >= 0 and group[i] == bgroup[j]
            credit_follow = follow * _min(j_towards, 0.0) if mates else 0.0
            credit = j_towards if share >= 1.0 else credit_follow
            if p == cap:
                cap, nrm, rhs = _grow(cap, p, nrm, rhs)
            nrm[p, 0], nrm[p, 1] = nx, ny
            rhs[p] = -share * gamma * _max(h, 0.0) + credit
            min_gap[i] = _min(min_gap[i], h)
            p += 1
        if edges and present[i]:  # the picture's edges, as walls nobody yields
            keep_in = prm[_EDGE] * wi + prm[_OBS_M]
            for e in range(4):
                if e == 0:
                    g, ex, ey = xi, 1.0, 0.0
                elif e == 1:
                    g, ex, ey = prm[_W] - xi, -1.0, 0.0
                elif e == 2:
                    g, ex, ey = yi, 0.0, 1.0
                else:
                    g, ex, ey = prm[_H] - yi, 0.0, -1.0
                g = g - keep_in
                if not (g < horizon * wi):
                    continue
                he = g + lead * _min(ex * vel[i, 0] + ey * vel[i, 1], 0.0)
                if p == cap:
                    cap, nrm, rhs = _grow(cap, p, nrm, rhs)
                nrm[p, 0], nrm[p, 1] = ex, ey
                rhs[p] = -gamma * _max(he, 0.0)
                min_gap[i] = _min(min_gap[i], he)
                p += 1
    starts[n] = p
    return near, starts, nrm[:p].copy(), rhs[:p].copy(), min_gap


@njit(cache=True)
def _grow(cap, p, nrm, rhs):
    cap2 = 2 * cap
    nrm2, rhs2 = np.empty((cap2, 2)), np.empty(cap2)
    nrm2[:p] = nrm[:p]
    rhs2[:p] = rhs[:p]
    return cap2, nrm2, rhs2


@njit(cache=True)
def bounds_along(starts, nrm, rhs, dirs, lower):
    """Speed bounds of every robot along R directions each (``dirs`` (N, R, 2)) under the
    constraints of ``safety_pairs``: ``c s >= rhs`` with ``c = n . d`` gives ``s <= rhs / c``
    for ``c < 0`` and ``s >= rhs / c`` for ``c > 0``. Returns ``hi`` (N, R), and (with
    ``lower``) ``lo`` and ``side_on`` (N,) of the first direction: a closing gap met
    side-on (``|c|`` at most ``EPS_SIDE_ON``) that the speed cannot help."""
    n, r = dirs.shape[0], dirs.shape[1]
    eps = EPS_SIDE_ON
    hi = np.full((n, r), np.inf)
    lo = np.full(n, -np.inf)
    side_on = np.zeros(n, np.bool_)
    for i in range(n):
        for q in range(starts[i], starts[i + 1]):
            nx, ny, b = nrm[q, 0], nrm[q, 1], rhs[q]
            for d in range(r):
                c = nx * dirs[i, d, 0] + ny * dirs[i, d, 1]
                if c < -eps:
                    hi[i, d] = _min(hi[i, d], b / c)
                elif lower and d == 0:
                    if c > eps:
                        lo[i] = _max(lo[i], b / c)
                    elif abs(c) <= eps and b > 0.0:
                        side_on[i] = True
    return hi, lo, side_on


@njit(cache=True)
def judge(starts, nrm, rhs, dirs):
    """``(lo, hi)`` along each robot's first direction (its heading), both 0 where the
    interval is empty or a side-on constraint blocks it, and ``hi`` (N, R - 1) along the
    others (``SafetyLayer.judge``)."""
    hi, lo, side_on = bounds_along(starts, nrm, rhs, dirs, True)
    n = len(lo)
    hi0 = np.empty(n)
    for i in range(n):
        h0 = hi[i, 0]
        if side_on[i] or lo[i] > h0:
            lo[i], h0 = 0.0, 0.0
        hi0[i] = h0
    return lo, hi0, hi[:, 1:].copy()


# -- the controller's detour -----------------------------------------------------------


@njit(cache=True)
def detour_probes(v_cr, turns, detour):
    """``(speed, probes)``: each robot's desired speed and the directions (N, K + 2, 2) the
    detour asks the barrier about: straight on, each right turn of ``turns`` (K,), and the
    turn ``detour`` (N,) now taken (the detour of ``FleetController.step``)."""
    n, k = len(v_cr), len(turns)
    speed = np.empty(n)
    probes = np.empty((n, k + 2, 2))
    cos_t, sin_t = np.empty(k + 1), np.empty(k + 1)  # rotate_image's rotations
    for q in range(k):  # (the turns are the same for every robot)
        cos_t[q], sin_t[q] = math.cos(-turns[q]), math.sin(-turns[q])
    for i in range(n):
        s = math.hypot(v_cr[i, 0], v_cr[i, 1])
        speed[i] = s
        ls = max(s, 1e-9)
        x, y = v_cr[i, 0] / ls, v_cr[i, 1] / ls
        probes[i, 0, 0], probes[i, 0, 1] = x, y
        cos_t[k], sin_t[k] = math.cos(-detour[i]), math.sin(-detour[i])
        for q in range(k + 1):
            c, sn = cos_t[q], sin_t[q]
            probes[i, q + 1, 0] = c * x + sn * y
            probes[i, q + 1, 1] = -sn * x + c * y
    return speed, probes


@njit(cache=True)
def detour_choice(speed, allowed, go, cur, turns, min_ratio, min_speed, decay, dt):
    """Each robot's right turn (the detour of ``FleetController.step``): 0 where the way ahead is
    open, else the first open one of ``turns`` (the widest when none is), the current one
    kept while it still works, relaxing towards the first open one at ``decay``."""
    n, k = len(speed), len(turns)
    out = np.zeros(n)
    for i in range(n):
        want = _max(min_ratio * speed[i], min_speed)
        first = 0.0
        if k and not allowed[i, 0] >= want:
            first = turns[k - 1]
            for q in range(k):
                if allowed[i, q + 1] >= want:
                    first = turns[q]
                    break
        target = first
        if allowed[i, k + 1] >= want and cur[i] > 0.0:
            target = _max(cur[i] - decay * dt, first)
        if go[i] and speed[i] > 1e-6:
            out[i] = target
    return out


# -- references ---------------------------------------------------------------------------


@njit(cache=True)
def circle_samples(centre, radius, omega, phase, t):
    """``(p, v, a)`` (3, K, 2) of K circles at their times ``t`` (``trajectory.CircleBatch``:
    ``CircleRef.sample``'s arithmetic, circle by circle)."""
    k = len(t)
    out = np.empty((3, k, 2))  # one array: numba boxes each array it returns at a cost
    p, v, a = out[0], out[1], out[2]
    for i in range(k):
        w = omega[i] if t[i] > 0.0 else 0.0
        th = phase[i] + omega[i] * _max(t[i], 0.0)
        c, s = math.cos(th), math.sin(th)
        r = radius[i]
        rw = r * w
        rww = rw * w
        p[i, 0], p[i, 1] = centre[i, 0] + r * c, centre[i, 1] + r * -s
        v[i, 0], v[i, 1] = rw * -s, rw * -c
        a[i, 0], a[i, 1] = rww * -c, rww * s
    return out


# -- Jacobian estimation -----------------------------------------------------------------


@njit(cache=True)
def jacobian_update(jv, jw, v_meas, omega, v_w, w_w, learn, est, matched, integral, last,
                    level, rate, m_gains, dt):  # fmt: skip
    """Both Jacobian estimates of every robot (``FleetController.step``): the model's
    rates ``(v_w, w_w)`` through ``observer.MatchedRate.update`` when ``matched`` (its
    arrays (2, N) updated in place), then ``jacobian.update_jacobian``; rows (v, omega) of
    ``est`` (2, 5): alpha, eps, excite, lower and upper bound, of ``m_gains`` (2, 2): the
    filter's alpha and beta. Returns the new ``(jv, jw)`` as the rows of one array."""
    n = len(jv)
    out = np.empty((2, n))
    for r in range(2):
        alpha, eps, excite, lo, hi = est[r, 0], est[r, 1], est[r, 2], est[r, 3], est[r, 4]
        for i in range(n):
            model = v_w[i] if r == 0 else w_w[i]
            if matched:
                integral[r, i] += 0.5 * (model + last[r, i]) * dt
                last[r, i] = model
                pred = level[r, i] + rate[r, i] * dt
                resid = integral[r, i] - pred
                level[r, i] = pred + m_gains[r, 0] * resid
                rate[r, i] = rate[r, i] + (m_gains[r, 1] / dt) * resid
                model = rate[r, i]
            j = jv[i] if r == 0 else jw[i]
            meas = v_meas[i] if r == 0 else omega[i]
            if learn[i] and abs(model) > excite and abs(meas) < math.inf:
                j = j + alpha * model * (meas - model * j) / (eps + model * model)
            out[r, i] = _min(_max(j, lo), hi)
    return out


# -- the tracking law --------------------------------------------------------------------


@njit(cache=True)
def reference_velocity(ref_p, ref_v, ref_a, offset, offset_rate, pos, vel, gains):
    """The kinematic law (3.1–3.2) and its exact time derivative for every robot
    (``FleetController.step``): the desired velocity ``v_cr`` and its rate ``a_cr`` (N, 2)
    towards the reference shifted by the avoidance's offset (one (2, N, 2) array);
    ``gains`` (N, 5): k1 k2 k3 k a."""
    n = len(pos)
    out = np.empty((2, n, 2))
    v_cr, a_cr = out[0], out[1]
    for i in range(n):
        k, a = gains[i, 3], gains[i, 4]
        for c in range(2):
            v_ref = ref_v[i, c] + offset_rate[i, c]
            x_err = ref_p[i, c] + offset[i, c] - pos[i, c]
            denom = a + abs(x_err)
            v_cr[i, c] = v_ref + k * x_err / denom
            a_cr[i, c] = ref_a[i, c] + (k * a) * (v_ref - vel[i, c]) / (denom * denom)
    return out


@njit(cache=True)
def turn_right(v_cr, a_cr, detour):
    """``rotate_image(v_cr, -detour)`` and the same of ``a_cr`` by components, and the
    rotated velocity's module: ``(vx, vy, ax, ay, v_r)``, the rows of one array."""
    n = len(detour)
    out = np.empty((5, n))
    vx, vy, ax, ay, v_r = out[0], out[1], out[2], out[3], out[4]
    for i in range(n):
        c, s = math.cos(-detour[i]), math.sin(-detour[i])
        x, y = v_cr[i, 0], v_cr[i, 1]
        vx[i], vy[i] = c * x + s * y, -s * x + c * y
        x, y = a_cr[i, 0], a_cr[i, 1]
        ax[i], ay[i] = c * x + s * y, -s * x + c * y
        v_r[i] = math.hypot(vx[i], vy[i])
    return out


@njit(cache=True)
def heading_speed_law(vx, vy, ax, ay, v_r, phi_new, phi_r, phi, omega, v_meas, primed,
                      rate_lp, jv, jw, gains, prm, dt):  # fmt: skip
    """The heading law (3.18) and speed law (3.25) of ``FleetController.step`` for every
    robot, from the (detoured) reference velocity ``(vx, vy)``, its acceleration, its
    module ``v_r`` and heading ``phi_new`` (numpy's arctan2, worked out by the caller).
    ``gains`` (N, 5): k1 k2 k3 k a; ``prm``: v_r_min, phi_r_rate_max, phi_dd_tau, T_w, T_v.
    Returns the reference heading, the filtered rate's new state and derivative, and the
    unsaturated ``(u_plus, u_minus)``: the rows of one array."""
    n = len(vx)
    v_r_min, rate_max, tau, t_w, t_v = prm[0], prm[1], prm[2], prm[3], prm[4]
    out = np.empty((5, n))
    out_phi, out_lp, out_acc, u_plus, u_minus = out[0], out[1], out[2], out[3], out[4]
    for i in range(n):
        moving = v_r[i] > v_r_min
        ref = phi_new[i] if moving or phi_r[i] != phi_r[i] else phi_r[i]
        ref = phi[i] if ref != ref else ref
        v2 = _max(v_r[i] * v_r[i], 1e-9)
        rate = (vy[i] * ax[i] - vx[i] * ay[i]) / v2 if moving else 0.0
        rate = _min(_max(rate, -rate_max), rate_max)
        v_r_rate = (vx[i] * ax[i] + vy[i] * ay[i]) / _max(v_r[i], 1e-9) if moving else 0.0
        lp = rate if not primed[i] else rate_lp[i]
        acc = (rate - lp) / tau
        out_phi[i], out_lp[i], out_acc[i] = ref, lp + acc * dt, acc
        phi_err = math.pi - ((math.pi - (ref - phi[i])) % (2.0 * math.pi))  # wrap
        k1, k2, k3 = gains[i, 0], gains[i, 1], gains[i, 2]
        u_minus[i] = (t_w * (acc + k2 * (rate - omega[i]) + k3 * phi_err) + omega[i]) / jw[i]
        v_err = v_r[i] - v_meas[i]
        u_plus[i] = (t_v * (v_r_rate + k1 * v_err * math.cos(phi_err)) + v_meas[i]) / jv[i]
    return out


@njit(cache=True)
def wheel_commands(u_plus, u_minus, go, u_max):
    """``mixing.saturate`` then ``mixing.to_wheels`` of every robot (``u_minus`` zero where
    it does not ``go``): ``(u_plus, u_minus, u_left, u_right)``, the rows of one array."""
    n = len(u_plus)
    out = np.empty((4, n))
    up, um, left, right = out[0], out[1], out[2], out[3]
    lim = 2.0 * u_max
    for i in range(n):
        p = u_plus[i]
        m = u_minus[i] if go[i] else 0.0
        p = p if abs(p) < math.inf else 0.0  # non-finite: zero (never sent)
        m = m if abs(m) < math.inf else 0.0
        m = _min(_max(m, -lim), lim)
        room = lim - abs(m)
        p = _min(_max(p, -room), room)
        up[i], um[i] = p, m
        left[i], right[i] = 0.5 * (p - m), 0.5 * (p + m)
    return out


# -- the impedance ------------------------------------------------------------------------


@njit(cache=True)
def impedance(pos, heading, size, v_d, active, obstacles, dt, vel, has_vel, ignore,
              has_ignore, near_d2, has_near, x_a, x_a_dot, psi, offset, prm):  # fmt: skip
    """One step of ``ImpedanceAvoidance`` for N robots: forces from the obstacles (M, 3) and
    the other robots, the impedance driven by them, the rotation and the offset's rate.
    ``offset`` is advanced in place; returns ``(x_a, x_a_dot, psi, force, clearance,
    rate)``, new arrays. ``near_d2`` (N, >= N): squared distances to the fleet's robots
    where ``has_near`` (else worked out here, the same numbers)."""
    n, m = len(pos), len(obstacles)
    enabled = prm[_ENABLED] > 0.5
    fa, fn = prm[_A], prm[_N]
    d_max = prm[_DMAX]
    work = np.empty((6, n))  # the robots' columns (one allocation)
    speed, tx, ty, total_t, total_r, static_t = work[0], work[1], work[2], work[3], work[4], work[5]
    out = np.empty((5, n))
    new_xa, new_xd, new_psi, force, clearance = out[0], out[1], out[2], out[3], out[4]
    for i in range(n):
        vx, vy = v_d[i, 0], v_d[i, 1]
        s = math.sqrt(vx * vx + vy * vy)
        speed[i] = s
        if s > 1e-6:
            ls = max(s, 1e-9)
            tx[i], ty[i] = vx / ls, vy / ls
        else:
            tx[i], ty[i] = heading[i, 0], heading[i, 1]
    total_t[:], total_r[:], clearance[:] = 0.0, 0.0, np.inf
    if enabled and m:
        dist = np.empty((n, m))
        pushed = False  # beyond d_max every force is 0: nothing to add
        for i in range(n):
            cl = np.inf
            for j in range(m):
                rx, ry = obstacles[j, 0] - pos[i, 0], obstacles[j, 1] - pos[i, 1]
                d = math.sqrt(rx * rx + ry * ry) - obstacles[j, 2]
                dist[i, j] = d
                cl = d if j == 0 else _min(cl, d)
                pushed |= d < d_max
            clearance[i] = cl
        for i in range(n if pushed else 0):
            ft, fr = 0.0, 0.0
            for j in range(m):
                rx, ry = obstacles[j, 0] - pos[i, 0], obstacles[j, 1] - pos[i, 1]
                centre = math.sqrt(rx * rx + ry * ry)
                f = force1(dist[i, j], prm[_DMIN], d_max, fa, fn)
                if has_ignore and ignore[i, n + j]:
                    f = 0.0
                norm = _max(centre, 1e-9)
                ux, uy = rx / norm, ry / norm
                cos_b = tx[i] * ux + ty[i] * uy
                sin_b = ty[i] * ux - tx[i] * uy  # counter-clockwise as seen (image y is down)
                ft += f * _max(cos_b, 0.0)
                fr += f * sin_b * (1.0 if cos_b > 0.0 else 0.0)
            total_t[i], total_r[i] = ft, fr
    static_t[:] = total_t
    if enabled and n > 1:
        rdmax = prm[_RDMAX]
        for i in range(n):
            if not active[i]:
                continue
            scale = max(size[i], 1.0)
            reach = rdmax * scale
            acc = 0.0
            for j in range(n):
                if j == i or not active[j] or (has_ignore and ignore[i, j]):
                    continue
                ux, uy = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1]
                d2 = near_d2[i, j] if has_near else ux * ux + uy * uy
                if not (d2 < reach * reach):
                    continue
                dist = max(math.sqrt(ux * ux + uy * uy), 1e-9)
                f = force1(dist, prm[_RDMIN] * scale, rdmax * scale, fa, fn)
                rel_x = v_d[i, 0] - (vel[j, 0] if has_vel else 0.0)
                rel_y = v_d[i, 1] - (vel[j, 1] if has_vel else 0.0)
                closing = (rel_x * ux + rel_y * uy) / dist
                acc += f * _min(_max(closing / max(speed[i], 1e-6), 0.0), 1.0)
            total_t[i] = total_t[i] + acc
    rate = np.zeros((n, 2))
    for i in range(n):
        t_i = total_t[i] if active[i] else 0.0
        acc = (t_i - prm[_DAMP] * x_a_dot[i] - prm[_STIFF] * x_a[i]) / prm[_INERTIA]
        xd = x_a_dot[i] + acc * dt
        xa = x_a[i] + xd * dt
        xa = _min(_max(xa, 0.0), prm[_PSI_MAX])
        if xa <= 0.0:
            xd = _max(xd, 0.0)
        side = -1.0 if total_r[i] < 0.0 else 1.0  # sign(f_r) with sign(0) = +1
        if xa > 1e-3 and psi[i] != 0.0 and total_r[i] == 0.0:
            side = -np.sign(psi[i])
        ps = -xa * side
        new_xa[i], new_xd[i], new_psi[i], force[i] = xa, xd, ps, t_i
        if not active[i]:
            continue
        c, s = math.cos(ps), math.sin(ps)
        vx, vy = v_d[i, 0], v_d[i, 1]
        rot_x, rot_y = c * vx + s * vy, -s * vx + c * vy
        ox, oy = offset[i, 0], offset[i, 1]
        mag = math.sqrt(ox * ox + oy * oy)
        cap = prm[_RET_RATIO] * speed[i] + 2.0
        if clearance[i] > d_max:
            cap = _max(cap, prm[_RET_CLEAR])
        back = _min(prm[_RET_RATE] * mag, cap)
        k = back / max(mag, 1e-9)
        bx, by = (-ox * k, -oy * k) if static_t[i] <= 0.0 else (0.0, 0.0)
        rx, ry = rot_x - vx + bx, rot_y - vy + by
        rate[i, 0], rate[i, 1] = rx, ry
        offset[i, 0] = ox + rx * dt
        offset[i, 1] = oy + ry * dt
    return new_xa, new_xd, new_psi, force, clearance, rate


# -- the whole control step ---------------------------------------------------------------

# rows of the step's float output (N,) each (``control_plan`` fills the PLAN_ ones,
# ``control_command`` the CMD_ ones; ``FleetController.step`` unpacks the first STEP_KEPT in
# this order, the rest only pass from one kernel to the other), and of its flags
(PLAN_JV, PLAN_JW, PLAN_X_A, PLAN_X_A_DOT, PLAN_PSI, PLAN_FORCE, PLAN_CLEARANCE, PLAN_MIN_GAP,
 PLAN_LO, PLAN_HI, PLAN_DETOUR, PLAN_ERR, CMD_PHI_R, CMD_RATE_LP, CMD_ACC, CMD_U_PLUS,
 CMD_U_MINUS, CMD_LEFT, CMD_RIGHT, PLAN_V_MEAS, PLAN_VX, PLAN_NEG_VY, PLAN_VY, PLAN_AX,
 PLAN_AY, PLAN_V_R) = range(26)  # fmt: skip
STEP_ROWS, STEP_KEPT = 26, 19
PLAN_USABLE, PLAN_GO, PLAN_AVOIDING, CMD_BINDING = range(4)


@njit(cache=True)
def _isotropic(size):
    """``control.safety.isotropic``."""
    out = np.zeros((len(size), 3))
    for i in range(len(size)):
        s = _max(size[i], 1.0)
        out[i, 0] = out[i, 2] = s * s
    return out


@njit(cache=True)
def _widest(shape):
    """``control.safety.widest``."""
    out = np.empty(len(shape))
    for i in range(len(shape)):
        mid = 0.5 * (shape[i, 0] + shape[i, 2])
        half = math.hypot(0.5 * (shape[i, 0] - shape[i, 2]), shape[i, 1])
        out[i] = math.sqrt(_max(mid + half, 1.0))
    return out


@njit(cache=True)
def control_plan(pos, vel, phi, omega, size, fresh, lost, shape, has_shape, ref_p, ref_v,
                 ref_a, active, obstacles, dt, opos, ovel, osize, oshape, has_oshape, orank,
                 oyields, ignore, has_ignore, jv, jw, v_w, w_w, adapt, est, matched,
                 integral, last, level, rate, m_gains, gains, safety_on, rank, group, s_prm,
                 x_a, x_a_dot, psi, offset, i_prm, detour, turns, d_prm):  # fmt: skip
    """The first part of ``FleetController.step``, up to the detoured reference velocity:
    the Jacobians (``jacobian_update``, the matched filter's arrays stepped in place), the
    barrier's constraints (``safety_pairs``, when ``safety_on``), the impedance
    (``impedance``, ``offset`` advanced in place), the kinematic law
    (``reference_velocity``), the detour (``detour_probes``, ``judge``, ``detour_choice``;
    ``d_prm``: min_ratio, min_speed, decay), the turn (``turn_right``) and the tracking
    error. Returns the rows (STEP_ROWS, N) with ``PLAN_*`` filled, ``near`` (3, N, N + K +
    M), ``probed`` (N, K + 2), the constraints ``starts``, ``nrm``, ``rhs`` and the flags
    (4, N) with ``PLAN_*`` filled."""
    n, k = len(pos), len(opos)
    out = np.empty((STEP_ROWS, n))
    bits = np.empty((4, n), np.bool_)
    usable, go = bits[PLAN_USABLE], bits[PLAN_GO]
    heading = np.empty((n, 2))
    v_meas, learn = out[PLAN_V_MEAS], np.empty(n, np.bool_)
    for i in range(n):
        usable[i] = not lost[i]
        go[i] = usable[i] and active[i]
        heading[i, 0], heading[i, 1] = math.cos(phi[i]), -math.sin(phi[i])
        v_meas[i] = vel[i, 0] * heading[i, 0] + vel[i, 1] * heading[i, 1]
        learn[i] = adapt[i] and usable[i] and fresh[i]
    out[PLAN_JV:PLAN_JW + 1] = jacobian_update(jv, jw, v_meas, omega, v_w, w_w, learn, est,
                                               matched, integral, last, level, rate, m_gains,
                                               dt)  # fmt: skip
    if safety_on:
        own = shape if has_shape else _isotropic(size)
        if k:
            o_shape = oshape if has_oshape else _isotropic(osize)
            o_wide = _widest(o_shape)
        else:
            o_shape, o_wide = np.zeros((0, 3)), np.zeros(0)
        near, starts, nrm, rhs, min_gap = safety_pairs(
            pos, vel, own, _widest(own), rank, go, group, usable, opos, ovel, o_shape, o_wide,
            orank, oyields, obstacles, s_prm)  # fmt: skip
    else:
        near, min_gap = np.empty((3, 0, 0)), np.full(n, np.inf)
        starts, nrm, rhs = np.zeros(n + 1, np.int64), np.empty((0, 2)), np.empty(0)
    x_a, x_a_dot, psi, force, clearance, offset_rate = impedance(
        pos, heading, size, ref_v, go, obstacles, dt, vel, True, ignore, has_ignore,
        near[2], safety_on, x_a, x_a_dot, psi, offset, i_prm)  # fmt: skip
    out[PLAN_X_A], out[PLAN_X_A_DOT], out[PLAN_PSI] = x_a, x_a_dot, psi
    out[PLAN_FORCE], out[PLAN_CLEARANCE], out[PLAN_MIN_GAP] = force, clearance, min_gap
    v_cr, a_cr = reference_velocity(ref_p, ref_v, ref_a, offset, offset_rate, pos, vel, gains)
    speed, probes = detour_probes(v_cr, turns, detour)
    r = probes.shape[1]
    if safety_on:
        dirs = np.empty((n, r + 1, 2))
        dirs[:, 0] = heading
        dirs[:, 1:] = probes
        out[PLAN_LO], out[PLAN_HI], probed = judge(starts, nrm, rhs, dirs)
    else:
        out[PLAN_LO], out[PLAN_HI], probed = -np.inf, np.inf, np.full((n, r), np.inf)
    out[PLAN_DETOUR] = detour_choice(speed, probed, go, detour, turns, d_prm[0], d_prm[1],
                                     d_prm[2], dt)  # fmt: skip
    turned = turn_right(v_cr, a_cr, out[PLAN_DETOUR])
    out[PLAN_VX], out[PLAN_VY] = turned[0], turned[1]
    out[PLAN_AX], out[PLAN_AY], out[PLAN_V_R] = turned[2], turned[3], turned[4]
    out[PLAN_NEG_VY] = -turned[1]
    for i in range(n):
        out[PLAN_ERR, i] = math.hypot(ref_p[i, 0] - pos[i, 0], ref_p[i, 1] - pos[i, 1])
        ox, oy = offset[i, 0], offset[i, 1]
        off = math.sqrt(ox * ox + oy * oy)
        bits[PLAN_AVOIDING, i] = (abs(psi[i]) > 1e-3 or off > 1.0) and go[i]
    return out, near, probed, starts, nrm, rhs, bits


@njit(cache=True)
def control_command(out, bits, phi_new, phi, omega, primed, phi_r, rate_lp, gains, l_prm, dt,
                    u_max, v_w, w_w, v_gain, w_gain):  # fmt: skip
    """The second part of ``FleetController.step``, from ``control_plan``'s rows and flags
    and the reference heading ``phi_new`` (numpy's arctan2 of its velocity): the heading
    and speed laws (``heading_speed_law``), the barrier's clip of the speed along the
    heading (``SafetyLayer.apply``), the saturation and the wheels (``wheel_commands``) and
    the observer's update by ``v_gain``, ``w_gain`` (``VelocityObserver.advance``, in
    place). Fills the rows ``CMD_*`` of ``out`` and the flag ``CMD_BINDING`` of ``bits``."""
    n = len(phi)
    usable, go = bits[PLAN_USABLE], bits[PLAN_GO]
    jv, jw, lo, hi = out[PLAN_JV], out[PLAN_JW], out[PLAN_LO], out[PLAN_HI]
    law = heading_speed_law(out[PLAN_VX], out[PLAN_VY], out[PLAN_AX], out[PLAN_AY],
                            out[PLAN_V_R], phi_new, phi_r, phi, omega, out[PLAN_V_MEAS],
                            primed, rate_lp, jv, jw, gains, l_prm, dt)  # fmt: skip
    u_plus = np.empty(n)
    for i in range(n):
        speed = law[3, i] * jv[i]
        safe = _min(_max(speed, lo[i]), hi[i])
        bits[CMD_BINDING, i] = abs(safe - speed) > 1e-6
        u_plus[i] = safe / jv[i] if go[i] else 0.0
    out[CMD_U_PLUS:CMD_RIGHT + 1] = wheel_commands(u_plus, law[4], go, u_max)
    for i in range(n):
        v_w[i] += v_gain * (out[CMD_U_PLUS, i] - v_w[i])
        w_w[i] += w_gain * (out[CMD_U_MINUS, i] - w_w[i])
        out[CMD_PHI_R, i] = law[0, i] if usable[i] else phi_r[i]
    out[CMD_RATE_LP], out[CMD_ACC] = law[1], law[2]

_warm = False


def warm_up() -> None:
    """Calls every kernel once on tiny inputs (loading, or the first time compiling, their
    machine code), so that no control step pays for it; once per process."""
    global _warm
    if _warm:
        return
    from control.params import Avoidance, Safety

    z2, z1 = np.zeros((1, 2)), np.zeros(1)
    one = np.ones(1, np.bool_)
    sh = np.ones((1, 3))
    out = safety_pairs(z2, z2, sh, z1 + 1.0, z1, one, np.full(1, -1, np.int64), one,
                       z2[:0], z2[:0], sh[:0], z1[:0], z1[:0], one[:0],
                       np.array([[1.0, 1.0, 1.0]]), safety_params(Safety(), (10.0, 10.0)))
    starts, nrm, rhs = out[1], out[2], out[3]
    judge(starts, nrm, rhs, np.zeros((1, 3, 2)))
    bounds_along(starts, nrm, rhs, np.zeros((1, 2, 2)), False)
    impedance(z2, z2, z1, z2, one, np.array([[1.0, 1.0, 1.0]]), 0.05, z2, True,
              np.zeros((1, 2), np.bool_), True, np.zeros((1, 1)), True, z1, z1.copy(),
              z1.copy(), z2.copy(), impedance_params(Avoidance()))
    extents(sh, z2)
    speed = detour_probes(z2, z1 + 0.5, z1)[0]
    detour_choice(speed, np.zeros((1, 3)), one, z1, z1 + 0.5, 0.3, 3.0, 0.5, 0.05)
    forces(z1, z1, z1 + 1.0, 1.0, 2.0)
    heading_speed_law(z1, z1, z1, z1, z1, z1, z1, z1, z1, z1, one, z1, z1 + 1.0, z1 + 1.0,
                      np.ones((1, 5)), np.ones(5), 0.05)  # fmt: skip
    wheel_commands(z1, z1, one, 1.0)
    circle_samples(z2, z1, z1, z1, z1)
    v_cr, a_cr = reference_velocity(z2, z2, z2, z2, z2, z2, z2, np.ones((1, 5)))
    turn_right(v_cr, a_cr, z1)
    m2 = np.zeros((2, 1))
    jacobian_update(z1, z1, z1, z1, z1, z1, one, np.ones((2, 5)), True, m2, m2.copy(),
                    m2.copy(), m2.copy(), np.ones((2, 2)), 0.05)  # fmt: skip
    for on in (True, False):  # the whole step, with the safety layer and without
        plan, _, _, _, _, _, bits = control_plan(
            z2, z2, z1, z1, z1 + 15.0, one, ~one, sh, True, z2, z2, z2, one,
            np.array([[1.0, 1.0, 1.0]]), 0.05, z2, z2, z1 + 15.0, sh, True, z1 + 1.0, one,
            np.zeros((1, 2), np.bool_), True, z1 + 1.0, z1 + 1.0, z1.copy(), z1.copy(), one,
            np.ones((2, 5)), True, m2, m2.copy(), m2.copy(), m2.copy(), np.ones((2, 2)),
            np.ones((1, 5)), on, z1, np.full(1, -1, np.int64),
            safety_params(Safety(), (10.0, 10.0)), z1, z1, z1, z2.copy(),
            impedance_params(Avoidance()), z1, z1 + 0.5, np.ones(3))  # fmt: skip
        control_command(plan, bits, z1, z1, z1, one, z1, z1, np.ones((1, 5)), np.ones(5),
                        0.05, 1.0, z1.copy(), z1.copy(), 0.5, 0.5)  # fmt: skip
    _warm = True

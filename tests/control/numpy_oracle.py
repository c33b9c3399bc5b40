"""The test oracle: the safety layer, the impedance, the controller's detour and its
heading and speed laws as vectorised numpy, as they were before their loops were compiled
(control.kernels). Kept here only, to check the kernels against on random crowds
(test_kernels.py); not used by the code."""

from __future__ import annotations

import numpy as np

from control.angles import heading_vector, rotate_image, wrap
from control.mixing import saturate, to_wheels
from control.params import Avoidance, Safety
from control.safety import Bodies, isotropic, widest

# Columns of the body table ``SafetyLayer.bounds`` works on: one row per body (the fleet's
# robots, other controllers' robots, static obstacles), so that one gather per side of the
# candidate pairs gives every property at once.
_X, _Y, _VX, _VY, _S0, _S1, _S2, _WIDE, _RANK, _YIELDS, _GROUP = range(11)
_STALE, _RADIUS, _ROBOT, _VALID, _GAP, _SPEED, _REACH = range(11, 18)
_COLS = 18
# an obstacle's row from _VX up to _RADIUS: standing, unit shape, no width, the lowest
# rank, does not yield, no group, not stale
_OBSTACLE_ROW = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.0, -np.inf, 0.0, -1.0, 0.0])
_NORMALS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # edges, inwards


def extent(shape: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Apparent size (px) along unit image directions ``n`` (M, 2) of markers whose shape is
    ``S = J Jᵀ`` (M, 3: sxx, sxy, syy; J maps a marker side to the picture): sqrt(nᵀ S n).
    A tilted camera foreshortens one way, so a margin in sizes must be taken along the line
    between two bodies, not as one number."""
    q = shape[:, 0] * n[:, 0] ** 2 + 2.0 * shape[:, 1] * n[:, 0] * n[:, 1] + shape[:, 2] * n[:, 1] ** 2
    return np.sqrt(np.maximum(q, 1.0))


class NumpySafetyLayer:
    """Speed bounds for N robots; ``binding`` says which robots it held back last step."""

    def __init__(self, n: int, params: Safety) -> None:
        self.p = params
        self.rank = np.arange(n, dtype=float)  # priorities of the fleet's own robots
        self.group = np.full(n, -1)  # robots of one mission moving together share a number
        self.image: tuple[float, float] | None = None  # px: the picture's edges are walls
        self.lo = np.full(n, -np.inf)
        self.hi = np.full(n, np.inf)
        self.binding = np.zeros(n, bool)
        self.min_gap = np.full(n, np.inf)  # px, smallest h of each robot this step
        self.probed: np.ndarray | None = None  # (N, K) highest speeds along the last probes
        self.near: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # see prepare
        self._off = True

    def bounds(
        self,
        pos: np.ndarray,
        heading: np.ndarray,
        size: np.ndarray,
        vel: np.ndarray,
        present: np.ndarray,
        moving: np.ndarray,
        others: Bodies,
        obstacles: np.ndarray,
        shape: np.ndarray | None = None,
        probes: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` speed bounds (px/s along the heading) for every robot.

        ``size`` (N,) apparent marker sides; ``shape`` (N, 3) their apparent shapes where
        known (``extent``; absent: isotropic ``size``).

        ``present``: the robot's pose is usable (it is an obstacle to the others);
        ``moving``: it has a reference and is driven (it takes its share). A robot that is
        present but not moving does not yield: the moving ones take all of it.

        ``probes`` (N, K, 2): K other unit directions of each robot to judge in the same
        pass; the highest speed each allows is left in ``probed`` (N, K), what
        :meth:`limit_along` would give for them (the controller's detour search asks for
        several at every step).
        """
        self.prepare(pos, size, vel, present, moving, others, obstacles, shape)
        return self.judge(heading, probes)

    def prepare(
        self,
        pos: np.ndarray,
        size: np.ndarray,
        vel: np.ndarray,
        present: np.ndarray,
        moving: np.ndarray,
        others: Bodies,
        obstacles: np.ndarray,
        shape: np.ndarray | None = None,
    ) -> None:
        """The first half of :meth:`bounds`: every constraint, before any direction is
        judged (:meth:`judge`). Leaves ``near``: ``(dx, dy, d2)`` (N, N + K + M) from each
        robot to every body (the fleet, then ``others``, then ``obstacles``), or None, for
        the impedance to reuse instead of working the same distances out again."""
        p = self.p
        n = len(pos)
        self._n = n
        self.near = None
        self._off = not p.enabled or n == 0
        if self._off:
            return
        own_shape = isotropic(size) if shape is None else shape
        sz = widest(own_shape)  # the widest way: what pairs may be near enough to matter
        # -- every body as one row of a table: the fleet itself, other robots, static
        # obstacles; one gather per pair side then gives every column at once --
        k_oth, k_obs = len(others.pos), len(obstacles)
        b = np.empty((n + k_oth + k_obs, _COLS))
        b[:n, _X:_Y + 1] = pos
        b[:n, _VX:_VY + 1] = vel
        b[:n, _S0:_S2 + 1] = own_shape
        b[:n, _WIDE] = sz
        b[:n, _RANK] = self.rank
        # The share of a closing gap robot i takes against body j: all of it when j does
        # not yield (parked, stale, an obstacle); against another moving robot it is split
        # by priority, so the lower-ranked robot yields more and symmetry cannot stall both.
        b[:n, _YIELDS] = moving
        b[:n, _GROUP] = self.group
        b[:n, _STALE:_ROBOT + 1] = (0.0, 0.0, 1.0)  # not stale, no radius, a robot
        b[:n, _VALID] = present
        if k_oth:
            o_shape = isotropic(others.size) if others.shape is None else others.shape
            o = b[n:n + k_oth]
            o[:, _X:_Y + 1] = others.pos
            o[:, _VX:_VY + 1] = others.vel
            o[:, _S0:_S2 + 1] = o_shape
            o[:, _WIDE] = widest(o_shape)
            o[:, _RANK] = others.rank
            o[:, _YIELDS] = others.yields
            o[:, _GROUP] = -1.0
            o[:, _STALE] = ~others.yields
            o[:, _RADIUS:_VALID + 1] = (0.0, 1.0, 1.0)
        if k_obs:
            o = b[n + k_oth:]
            o[:, _X:_Y + 1] = obstacles[:, :2]
            o[:, _VX:_RADIUS] = _OBSTACLE_ROW
            o[:, _RADIUS] = obstacles[:, 2] + p.obstacle_margin_px
            o[:, _ROBOT:_VALID + 1] = (0.0, 1.0)
        b[:, _GAP] = 0.5 * p.robot_gap + b[:, _STALE] * p.stale_margin
        bvx, bvy = b[:, _VX], b[:, _VY]
        b[:, _SPEED] = np.sqrt(bvx * bvx + bvy * bvy)
        robot_body = b[:, _ROBOT] > 0.5
        # Candidate pairs: centre distance within the horizon, judged by the widest sizes
        # (cheap, all pairs), then the rest of the work on those pairs only, so the cost
        # follows the crowding, not N*K.
        dx = pos[:, None, 0] - b[None, :, _X]
        dy = pos[:, None, 1] - b[None, :, _Y]
        d2 = dx * dx + dy * dy
        self.near = (dx, dy, d2)
        wide_j = b[:, _REACH] = np.where(robot_body, b[:, _GAP] * b[:, _WIDE], b[:, _RADIUS])
        own_reach = max(0.5 * p.robot_gap, p.obstacle_sizes) + p.horizon
        # The gap is judged ``lead_s`` ahead at the closing rate, which is at most the two
        # speeds together: a pair further apart than its two reaches plus that can never
        # pass the horizon test below (1 px spare for rounding), so it is not worked on.
        # (The horizon at a closing rate of 200 px/s stays the outer limit: tested on the
        # pairs left, below.)
        tight = (own_reach * sz + p.lead_s * b[:n, _SPEED] + 1.0)[:, None] + (
            wide_j + p.lead_s * b[:, _SPEED])[None, :]  # fmt: skip
        cand = d2 < tight * tight
        if not present.all():  # a robot without a pose is neither judged nor in the way
            cand &= (b[:, _VALID] > 0.5)[None, :] & present[:, None]
        cand.reshape(-1)[:: len(b) + 1] = False  # not oneself (the first n columns)
        ii, jj = np.divmod(np.flatnonzero(cand), len(b))  # np.nonzero, faster: rows in order
        a, bj = b.take(ii, axis=0), b.take(jj, axis=0)
        dx = a[:, _X] - bj[:, _X]
        dy = a[:, _Y] - bj[:, _Y]
        dist = np.sqrt(dx * dx + dy * dy)
        pair = np.empty((len(ii), 4))  # nrm (2), h, rhs: one boolean index keeps them all
        nrm = pair[:, 0:2]
        length = np.maximum(dist, 1e-9)
        np.divide(dx, length, out=pair[:, 0])
        np.divide(dy, length, out=pair[:, 1])
        # Where the bodies would touch, plus the margin, along the line between them: each
        # robot's apparent size that way (foreshortening differs by direction).
        ext_i = extent(a[:, _S0:_S2 + 1], nrm)
        ext_j = extent(bj[:, _S0:_S2 + 1], nrm)
        # An obstacle stands on the floor, while a marker is seen above it: across a tilt
        # the marker is shifted off its footprint along the foreshortened way, so against
        # obstacles the robot's widest size counts (two markers shift alike: not between
        # robots).
        robot_j = bj[:, _ROBOT] > 0.5
        reach_i = np.where(robot_j, 0.5 * p.robot_gap * ext_i, p.obstacle_sizes * a[:, _WIDE])
        reach_j = np.where(robot_j, bj[:, _GAP] * ext_j, bj[:, _RADIUS])
        h = dist - reach_i - reach_j
        # The robots answer a command with a lag: judge the gap where the present closing
        # rate takes it within ``lead_s``, so braking starts early enough.
        dv = a[:, _VX:_VY + 1] - bj[:, _VX:_VY + 1]
        closing = nrm[:, 0] * dv[:, 0] + nrm[:, 1] * dv[:, 1]
        h = h + p.lead_s * np.minimum(closing, 0.0)
        keep = h < p.horizon * a[:, _WIDE]
        far = bj[:, _REACH] + own_reach * a[:, _WIDE] + p.lead_s * 200.0  # the outer limit
        keep &= dx * dx + dy * dy < far * far
        lead = p.priority_split
        mine = np.where(a[:, _RANK] < bj[:, _RANK], 0.5 - lead, 0.5 + lead)
        share_p = np.where(bj[:, _YIELDS] > 0.5, mine, 1.0)
        # what body j's own motion does to the gap, when j does not take a share itself
        j_towards = nrm[:, 0] * bj[:, _VX] + nrm[:, 1] * bj[:, _VY]
        # Inside the margin (h < 0, e.g. robots that start close) the gap must not close any
        # further, rather than open at once: parting is not always possible, holding is.
        # Against a body that does not yield, robot i answers for j's motion too; against a
        # cooperating robot that is moving away (j_towards < 0), i may follow it at a part of
        # that speed: j's own constraint never slows its leaving, so the gap still holds.
        # Only within a mission whose robots share one progress (a convoy, a formation, a
        # swap): their references move together, so the one ahead does not stop unannounced.
        mates = (a[:, _GROUP] >= 0.0) & (a[:, _GROUP] == bj[:, _GROUP])
        follow = np.where(mates, p.follow_credit * np.minimum(j_towards, 0.0), 0.0)
        credit = np.where(share_p >= 1.0, j_towards, follow)
        pair[:, 2] = h
        pair[:, 3] = -share_p * p.gamma * np.maximum(h, 0.0) + credit
        # every pair was worked on (fewer, larger calls); those beyond the horizon drop now
        ii, pair = ii[keep], pair[keep]
        if self.image is not None:  # the picture's four edges, as walls nobody yields
            ii, pair = self._with_edges(pos, vel, sz, present, ii, pair)
        nrm, h, rhs = pair[:, 0:2], pair[:, 2], pair[:, 3]
        self._ii, self._nrm, self._rhs, self._h = ii, nrm, rhs, h
        # ii is sorted (flatnonzero walks rows in order): each robot's pairs are one segment
        first = np.ones(len(ii), bool)
        np.not_equal(ii[1:], ii[:-1], out=first[1:])
        self._starts = np.flatnonzero(first)
        self._rows = ii[self._starts]

    def judge(self, heading: np.ndarray, probes: np.ndarray | None = None):
        """The second half of :meth:`bounds` (its ``heading`` and ``probes``): ``(lo, hi)``
        under the constraints :meth:`prepare` found."""
        n = self._n
        if self._off:
            lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
            self.lo, self.hi, self.min_gap = lo, hi, np.full(n, np.inf)
            self.binding = np.zeros(n, bool)
            self.probed = None if probes is None else np.full(probes.shape[:-1], np.inf)
            return lo, hi
        # the heading and every probe direction in one pass over the pairs
        dirs = heading if probes is None else np.concatenate([heading[:, None], probes], axis=1)
        hi, lo, side_on = self._bounds_along(dirs)
        if probes is not None:
            hi, self.probed = hi[:, 0], hi[:, 1:]
        stuck = side_on | (lo > hi)
        lo = np.where(stuck, 0.0, lo)
        hi = np.where(stuck, 0.0, hi)
        self.min_gap = np.full(n, np.inf)
        np.minimum.at(self.min_gap, self._ii, self._h)
        self.lo, self.hi = lo, hi
        return lo, hi

    def _with_edges(self, pos, vel, sz, present, ii, pair):
        """Pairs plus one row per robot and edge of the picture near it: a robot that leaves
        the picture is lost to the camera, so the edges hold it like a wall: its centre at
        least ``edge_sizes`` (half a marker: all of it in view) plus ``obstacle_margin_px``
        inside. ``pair`` (P, 4): nrm, h, rhs of each row; rows stay sorted by robot."""
        p = self.p
        w, hgt = self.image
        keep = p.edge_sizes * sz + p.obstacle_margin_px
        gaps = np.empty((len(pos), 4))  # to the left, right, top and bottom edge
        gaps[:, 0] = pos[:, 0]
        gaps[:, 1] = w - pos[:, 0]
        gaps[:, 2] = pos[:, 1]
        gaps[:, 3] = hgt - pos[:, 1]
        gaps -= keep[:, None]
        near = gaps < p.horizon * sz[:, None]
        if not present.all():
            near &= present[:, None]
        flat = np.flatnonzero(near)
        if not len(flat):
            return ii, pair
        ri, ei = np.divmod(flat, 4)
        edge = np.empty((len(flat), 4))
        ne = edge[:, 0:2]
        ne[:] = _NORMALS.take(ei, axis=0)
        # judged ahead at the present rate towards the edge, as the pairs are
        he = gaps.take(flat) + p.lead_s * np.minimum((ne * vel.take(ri, axis=0)).sum(axis=1), 0.0)
        edge[:, 2] = he
        edge[:, 3] = -p.gamma * np.maximum(he, 0.0)
        ii = np.concatenate([ii, ri])
        order = np.argsort(ii, kind="stable")
        return ii.take(order), np.concatenate([pair, edge]).take(order, axis=0)

    def _bounds_along(self, direction: np.ndarray, lower: bool = True):
        """(hi, lo, side_on) of the constraints for motion along ``direction`` (N, 2), or for
        R directions of each robot at once (N, R, 2, robot first: one row gather per pair)
        giving hi (N, R): ``c s >= rhs`` gives ``s <= rhs / c`` for ``c < 0`` and
        ``s >= rhs / c`` for ``c > 0``; a closing gap met side-on (``c ~ 0``) cannot be
        helped by the speed at all. ``lo`` and ``side_on`` (N,) are of the first direction
        only, and only with ``lower`` (else None): the heading's, the one the speed is
        clipped along. The pairs are sorted by robot, so each robot's bound is one segment
        reduction."""
        ii, nrm, rhs, n = self._ii, self._nrm, self._rhs, self._n
        rows, starts = self._rows, self._starts
        d = direction.take(ii, axis=0)
        many = d.ndim == 3
        nx, ny, r = (nrm[:, 0, None], nrm[:, 1, None], rhs[:, None]) if many else (
            nrm[:, 0], nrm[:, 1], rhs)  # fmt: skip
        c = nx * d[..., 0] + ny * d[..., 1]
        eps = 1e-3
        bound = r / np.where(np.abs(c) > eps, c, 1.0)  # used only where |c| > eps
        hi = np.full(direction.shape[:-1], np.inf)
        if len(ii):
            hi[rows] = np.minimum.reduceat(np.where(c < -eps, bound, np.inf), starts, axis=0)
        if not lower:
            return hi, None, None
        c0, bound0 = (c[:, 0], bound[:, 0]) if many else (c, bound)
        lo = np.full(n, -np.inf)
        side_on = np.zeros(n, bool)
        if len(ii):
            lo[rows] = np.maximum.reduceat(np.where(c0 > eps, bound0, -np.inf), starts)
            blocked = (np.abs(c0) <= eps) & (rhs > 0.0)
            side_on[rows] = np.logical_or.reduceat(blocked, starts)
        return hi, lo, side_on

    def limit_along(self, direction: np.ndarray) -> np.ndarray:
        """The highest speed each robot could take along ``direction`` ((N, 2), or (K, N, 2)
        for K candidates at once) under the last step's constraints (what a heading would
        allow, before turning to it)."""
        if self._off:  # disabled, or no step with robots yet
            return np.full(direction.shape[:-1], np.inf)
        if direction.ndim == 3:
            return self._bounds_along(direction.transpose(1, 0, 2), lower=False)[0].T
        return self._bounds_along(direction, lower=False)[0]

    def apply(self, speed: np.ndarray) -> np.ndarray:
        """The commanded speeds clipped into the last bounds (``binding`` where changed)."""
        safe = np.minimum(np.maximum(speed, self.lo), self.hi)  # np.clip, without its overhead
        self.binding = np.abs(safe - speed) > 1e-6
        return safe


def force_law(d: np.ndarray, d_min: np.ndarray, d_max: np.ndarray, a: float, n: float):
    """(3.35) with (3.36): ``a`` at ``d_min`` and closer, 0 from ``d_max`` on."""
    b = a / np.power(d_max - d_min, n)
    inside = np.maximum(d - d_min, 0.0)  # np.clip's bounds, without its per-call overhead
    f = a - b * np.power(inside, n)
    return np.where(d < d_max, np.minimum(np.maximum(f, 0.0), a), 0.0)


class NumpyImpedance:
    """State of the avoidance impedance for N robots."""

    def __init__(self, n: int, params: Avoidance) -> None:
        self.p = params
        self.x_a = np.zeros(n)
        self.x_a_dot = np.zeros(n)
        self.offset = np.zeros((n, 2))
        self.psi = np.zeros(n)
        self.force = np.zeros(n)
        self.clearance = np.full(n, np.inf)  # px, nearest static obstacle edge

    def step(
        self,
        pos: np.ndarray,
        phi: np.ndarray,
        size: np.ndarray,
        v_d: np.ndarray,
        active: np.ndarray,
        obstacles: np.ndarray,
        dt: float,
        vel: np.ndarray | None = None,
        ignore: np.ndarray | None = None,
        heading: np.ndarray | None = None,
        near: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Returns the reference offset (N, 2) and its rate (N, 2) for this step.

        ``pos`` (N, 2) measured positions, ``phi`` headings, ``size`` apparent robot sizes
        (px), ``v_d`` desired velocities (N, 2), ``active`` robots present in the picture,
        ``obstacles`` (M, 3) static circles ``(cx, cy, r)``, ``vel`` (N, 2) the robots'
        measured velocities (the others' motion: without it they count as standing);
        ``ignore`` (N, N + M): pairs left out of the impedance, the other robots' columns
        first, then the obstacles' (at a narrow gate, control.passage); the safety layer
        still keeps them apart. ``heading``: ``heading_vector(phi)`` where the caller has it.
        ``near``: ``(dx, dy, d2)`` (N, N + K + M), robot minus body, to the fleet's robots
        first and to ``obstacles`` last (``SafetyLayer.prepare`` works them out anyway).
        """
        p = self.p
        n = len(pos)
        vx, vy = v_d[:, 0], v_d[:, 1]
        speed = np.sqrt(vx * vx + vy * vy)  # |v_d| (np.linalg.norm's sum, without its overhead)
        travel = np.where(
            (speed > 1e-6)[:, None], v_d / np.maximum(speed, 1e-9)[:, None],
            heading_vector(phi) if heading is None else heading,
        )  # fmt: skip
        total_t = np.zeros(n)
        total_r = np.zeros(n)
        self.clearance = np.full(n, np.inf)
        if p.enabled and len(obstacles):
            m = len(obstacles)
            if near is None:
                rx = obstacles[None, :, 0] - pos[:, None, 0]  # (N, M) from robot to obstacle
                ry = obstacles[None, :, 1] - pos[:, None, 1]
                centre = np.sqrt(rx * rx + ry * ry)
            else:  # the same numbers: -(p - o) is o - p, and (p - o)² is (o - p)²
                rx, ry, centre = -near[0][:, -m:], -near[1][:, -m:], np.sqrt(near[2][:, -m:])
            dist = centre - obstacles[None, :, 2]
            self.clearance = dist.min(axis=1)
            if (dist < p.d_max).any():  # beyond d_max every force is 0: nothing to add
                f = force_law(dist, np.float64(p.d_min), np.float64(p.d_max), p.force_a, p.n)
                if ignore is not None:
                    f = np.where(ignore[:, n:], 0.0, f)
                ft, fr = self._components(f, rx, ry, centre, travel)
                total_t += ft
                total_r += fr
        static_t = total_t
        if p.enabled and n > 1:
            # pairs within the repulsive zone only: the cost follows the crowding
            scale = np.maximum(size, 1.0)
            reach = p.robot_d_max * scale[:, None]
            if near is None:
                dx = pos[None, :, 0] - pos[:, None, 0]  # from robot i to robot j
                dy = pos[None, :, 1] - pos[:, None, 1]
                cand = dx * dx + dy * dy < reach * reach
            else:
                cand = near[2][:, :n] < reach * reach
            if not active.all():  # (all present is the common case: two passes saved)
                cand &= active[:, None] & active[None, :]
            cand.reshape(-1)[:: n + 1] = False  # not oneself
            if ignore is not None:
                cand &= ~ignore[:, :n]
            ii, jj = np.divmod(np.flatnonzero(cand), n)  # np.nonzero, faster: rows in order
            if len(ii):
                px, py = pos[:, 0], pos[:, 1]
                ux, uy = px.take(jj) - px.take(ii), py.take(jj) - py.take(ii)  # i to j
                dist = np.maximum(np.sqrt(ux * ux + uy * uy), 1e-9)
                f = force_law(dist, p.robot_d_min * scale[ii], p.robot_d_max * scale[ii],
                              p.force_a, p.n)  # fmt: skip
                # What pushes is how fast i closes on j, against i's own speed: a robot
                # ahead going the same way at the same speed does not push at all, a
                # standing one pushes as the paper's static obstacle does (cos of bearing).
                rel_x = v_d[ii, 0] - (0.0 if vel is None else vel[jj, 0])
                rel_y = v_d[ii, 1] - (0.0 if vel is None else vel[jj, 1])
                closing = (rel_x * ux + rel_y * uy) / dist
                weight = np.minimum(np.maximum(closing / np.maximum(speed[ii], 1e-6), 0.0), 1.0)
                # other robots are always passed on the right: no lateral side to pick
                total_t = total_t + np.bincount(ii, f * weight, minlength=n)
        total_t = np.where(active, total_t, 0.0)
        # Impedance (3.34) driven by the approaching component, semi-implicit Euler.
        acc = (total_t - p.damping * self.x_a_dot - p.stiffness * self.x_a) / p.inertia
        self.x_a_dot += acc * dt
        self.x_a += self.x_a_dot * dt
        self.x_a = np.minimum(np.maximum(self.x_a, 0.0), p.psi_max)
        self.x_a_dot = np.where(self.x_a <= 0.0, np.maximum(self.x_a_dot, 0.0), self.x_a_dot)
        side = np.where(total_r < 0.0, -1.0, 1.0)  # sign(f_r) with sign(0) = +1
        # Hold the side while the rotation lasts, so noise cannot flip it mid-manoeuvre.
        keep = (self.x_a > 1e-3) & (self.psi != 0.0)  # sign(psi) != 0
        side = np.where(keep & (total_r == 0.0), -np.sign(self.psi), side)
        self.psi = -self.x_a * side
        self.force = total_t
        rotated = rotate_image(v_d, self.psi)
        # Once no static obstacle is ahead, the offset decays back to the trajectory, at a
        # lateral speed capped below the travel speed so the robot never cuts back into what
        # it passed. Other robots move on and the safety layer keeps the gaps, so an offset
        # they caused never holds a robot away from its path for good.
        clear = static_t <= 0.0
        ox, oy = self.offset[:, 0], self.offset[:, 1]
        mag = np.sqrt(ox * ox + oy * oy)
        cap = p.return_speed_ratio * speed + 2.0
        # Out of every static obstacle's repulsive zone there is nothing to cut back into:
        # the offset may go at ``return_speed_clear`` however slowly the reference moves.
        cap = np.where(self.clearance > p.d_max, np.maximum(cap, p.return_speed_clear), cap)
        back = np.minimum(p.return_rate * mag, cap)
        back_vel = -self.offset * (back / np.maximum(mag, 1e-9))[:, None]
        rate = rotated - v_d + np.where(clear[:, None], back_vel, 0.0)
        rate = np.where(active[:, None], rate, 0.0)
        self.offset += rate * dt
        return self.offset, rate

    @staticmethod
    def _components(f: np.ndarray, rx: np.ndarray, ry: np.ndarray, centre: np.ndarray,
                    travel: np.ndarray):  # fmt: skip
        """Tangential (approaching) and lateral parts of forces (N, M) on each robot. The
        lateral part, which picks the side, counts the obstacles ahead only, the ones that
        drive the turn: one being passed must not send the robot round the next one on its
        own side (in a field that leads into the pocket between two obstacles). ``rx, ry``
        (N, M): robot to obstacle centre, ``centre`` its length."""
        norm = np.maximum(centre, 1e-9)
        ux, uy = rx / norm, ry / norm
        hx, hy = travel[:, None, 0], travel[:, None, 1]
        cos_b = hx * ux + hy * uy
        sin_b = hy * ux - hx * uy  # counter-clockwise as seen (image y is down)
        ft = (f * np.maximum(cos_b, 0.0)).sum(axis=1)
        fr = (f * sin_b * (cos_b > 0.0)).sum(axis=1)
        return ft, fr


def detour_probes(ctrl, v_cr: np.ndarray):
    """``kernels.detour_probes`` of controller ``ctrl``'s state, as numpy."""
    speed = np.hypot(v_cr[:, 0], v_cr[:, 1])
    unit = v_cr / np.maximum(speed, 1e-9)[:, None]
    k = len(ctrl._turns)
    probes = np.empty((len(v_cr), k + 2, 2))
    probes[:, 0] = unit
    psi = np.empty((len(v_cr), k + 1))
    psi[:, :k] = -ctrl._turns
    psi[:, k] = -ctrl.detour
    c, s = np.cos(psi), np.sin(psi)  # rotate_image's rotation, into the buffer
    x, y = unit[:, 0, None], unit[:, 1, None]
    probes[:, 1:, 0] = c * x + s * y
    probes[:, 1:, 1] = -s * x + c * y
    return speed, probes


def detour(ctrl, speed: np.ndarray, allowed: np.ndarray, go: np.ndarray, dt: float):
    """``kernels.detour_choice`` of controller ``ctrl``'s state, as numpy."""
    sp = ctrl.params.safety
    want = np.maximum(sp.detour_min_ratio * speed, sp.detour_min_speed)
    cur = ctrl.detour
    steps = ctrl._turns
    ok = allowed >= want[:, None]
    open_ahead = ok[:, 0]
    first = np.zeros(len(speed))
    if len(steps):  # the first open turn, for the robots held back straight on
        turn_ok = ok[:, 1:-1]
        turn_ok[open_ahead] = False
        any_ok = turn_ok.any(axis=1)
        first = np.where(open_ahead, 0.0,
                         np.where(any_ok, steps[turn_ok.argmax(axis=1)], steps[-1]))  # fmt: skip
    turning = cur > 0.0
    cur_ok = ok[:, -1]
    target = np.where(cur_ok & turning, np.maximum(cur - sp.detour_decay * dt, first), first)
    return np.where(go & (speed > 1e-6), target, 0.0)


def law(ctrl, vx, vy, ax, ay, v_r, phi_new, meas, v_meas, dt: float):
    """``kernels.heading_speed_law`` of controller ``ctrl``'s state, as numpy (the
    vectorised heading and speed laws the kernel replaced)."""
    p, m = ctrl.params, ctrl.params.model
    k1, k2, k3 = ctrl.gains[:, 0], ctrl.gains[:, 1], ctrl.gains[:, 2]
    moving = v_r > p.v_r_min
    phi_r = np.where(moving | np.isnan(ctrl.phi_r), phi_new, ctrl.phi_r)
    phi_r = np.where(np.isnan(phi_r), meas.phi, phi_r)
    v2 = np.maximum(v_r * v_r, 1e-9)
    phi_r_rate = np.where(moving, (vy * ax - vx * ay) / v2, 0.0)
    phi_r_rate = np.minimum(np.maximum(phi_r_rate, -p.phi_r_rate_max), p.phi_r_rate_max)
    v_r_rate = np.where(moving, (vx * ax + vy * ay) / np.maximum(v_r, 1e-9), 0.0)
    rate_lp = np.where(~ctrl._primed, phi_r_rate, ctrl.phi_r_rate_lp)
    acc = (phi_r_rate - rate_lp) / p.phi_dd_tau
    phi_err = wrap(phi_r - meas.phi)
    u_minus = (m.T_w * (acc + k2 * (phi_r_rate - meas.omega) + k3 * phi_err) + meas.omega) / ctrl.jw
    v_err = v_r - v_meas
    u_plus = (m.T_v * (v_r_rate + k1 * v_err * np.cos(phi_err)) + v_meas) / ctrl.jv
    return phi_r, rate_lp + acc * dt, acc, u_plus, u_minus


def mix(ctrl, u_plus: np.ndarray, u_minus: np.ndarray, go: np.ndarray):
    """``kernels.wheel_commands`` with controller ``ctrl``'s limit, as numpy."""
    u_plus, u_minus = saturate(u_plus, np.where(go, u_minus, 0.0), ctrl.params.model.u_max)
    return (u_plus, u_minus, *to_wheels(u_plus, u_minus))


def reference_velocity(ref_p, ref_v, ref_a, offset, offset_rate, pos, vel, gains):
    """``kernels.reference_velocity``, as numpy (the kinematic law 3.1–3.2)."""
    k, a = gains[:, 3], gains[:, 4]
    v_ref = ref_v + offset_rate
    x_err = ref_p + offset - pos
    denom = a[:, None] + np.abs(x_err)
    v_cr = v_ref + k[:, None] * x_err / denom
    a_cr = ref_a + (k * a)[:, None] * (v_ref - vel) / (denom * denom)
    return v_cr, a_cr


def turn_right(v_cr, a_cr, detour):
    """``kernels.turn_right``, as numpy."""
    c, s = np.cos(-detour), np.sin(-detour)
    vx, vy, ax, ay = v_cr[:, 0], v_cr[:, 1], a_cr[:, 0], a_cr[:, 1]
    vx, vy = c * vx + s * vy, -s * vx + c * vy
    ax, ay = c * ax + s * ay, -s * ax + c * ay
    return vx, vy, ax, ay, np.hypot(vx, vy)

"""The safety layer under every command: a barrier on the image plane that no pair of robots,
and no robot and obstacle, can cross, whatever the impedance did.

For each robot ``i`` and each body ``j`` near it (another robot of the fleet, a robot another
controller drives, a robot whose pose is stale, a static obstacle) the gap
``h = |p_i - p_j| - D_ij`` must stay positive: ``D_ij`` is the centre-to-centre distance at
which the bodies would touch plus a margin, in apparent robot sizes so it stays the same
physical distance across a tilted picture. The barrier condition ``h' >= -gamma h`` bounds
how fast the gap may close; a robot of the fleet takes its share of it (half against another
cooperating robot, all of it against anything that does not yield). A differential-drive
robot moves along its heading ``e_i`` at speed ``s_i``, so each constraint is one bound on
``s_i`` in closed form::

    (n_ij . e_i) s_i >= -share gamma h + (n_ij . v_j, what j does not take)

with ``n_ij`` the unit vector from ``j`` to ``i``. Intersecting the bounds of all ``j`` gives
an interval ``[lo_i, hi_i]`` around 0 while every gap is positive, so stopping is always
safe; the commanded speed is clipped into it, and a robot whose interval is empty brakes.
Turning in place never changes a gap, so the heading law keeps steering: that is what lets
the impedance's right-hand rotation lead a blocked robot around.

The loops over robots and bodies are compiled (``control.kernels``); time is an argument;
no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control import kernels
from control.params import Safety

_NO_SHAPE, _NO_SIZE = np.zeros((0, 3)), np.zeros(0)  # no other robots


@dataclass(slots=True)
class Bodies:
    """What the fleet's robots must not touch besides each other: robots of other
    controllers (their published poses) and robots whose pose is stale."""

    pos: np.ndarray  # (K, 2) px
    vel: np.ndarray  # (K, 2) px/s (zero for stale ones)
    size: np.ndarray  # (K,) px, apparent marker side
    yields: np.ndarray  # (K,) bool: runs this safety layer too (takes its share)
    rank: np.ndarray  # (K,) priority: the smaller goes first (the robot id)
    shape: np.ndarray | None = None  # (K, 3) px², apparent marker shape (see ``extent``)

    @classmethod
    def none(cls) -> Bodies:
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool),
                   np.zeros(0), np.zeros((0, 3)))  # fmt: skip


def isotropic(size: np.ndarray) -> np.ndarray:
    """The shape (sxx, sxy, syy) of a marker that looks ``size`` px across in every way."""
    out = np.zeros((len(size), 3))
    out[:, 0] = np.maximum(size, 1.0) ** 2
    out[:, 2] = out[:, 0]
    return out


def extent(shape: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Apparent size (px) along unit image directions ``n`` (M, 2) of markers whose shape is
    ``S = J Jᵀ`` (M, 3: sxx, sxy, syy; J maps a marker side to the picture): sqrt(nᵀ S n).
    A tilted camera foreshortens one way, so a margin in sizes must be taken along the line
    between two bodies, not as one number."""
    return kernels.extents(np.ascontiguousarray(shape, float), np.ascontiguousarray(n, float))


def widest(shape: np.ndarray) -> np.ndarray:
    """The largest apparent size (px) of each shape (M, 3), whichever way."""
    mid = 0.5 * (shape[:, 0] + shape[:, 2])
    half = np.hypot(0.5 * (shape[:, 0] - shape[:, 2]), shape[:, 1])
    return np.sqrt(np.maximum(mid + half, 1.0))


class SafetyLayer:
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
        self._prm: np.ndarray | None = None  # the constants, as the pair kernel takes them
        self._prm_image: tuple[float, float] | None = None
        kernels.warm_up()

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
        f64, flags = kernels.f64, kernels.flags
        own_shape = f64(isotropic(size) if shape is None else shape)
        if len(others.pos):
            o_shape = f64(isotropic(others.size) if others.shape is None else others.shape)
            o_wide = widest(o_shape)
        else:  # (the common case: its few numpy calls saved)
            o_shape, o_wide = _NO_SHAPE, _NO_SIZE
        # Every body in one table: the fleet itself, other robots, static obstacles. The
        # share of a closing gap robot i takes against body j: all of it when j does not
        # yield (parked, stale, an obstacle); against another moving robot it is split by
        # priority, so the lower-ranked robot yields more and symmetry cannot stall both.
        # Candidate pairs: centre distance within the horizon, judged by the widest sizes
        # and what both speeds close within ``lead_s`` (cheap, all pairs), then the rest of
        # the work on those pairs only, so the cost follows the crowding, not N*K. Where
        # the bodies would touch, plus the margin, is taken along the line between them:
        # each robot's apparent size that way (foreshortening differs by direction). An
        # obstacle stands on the floor, while a marker is seen above it: across a tilt the
        # marker is shifted off its footprint along the foreshortened way, so against
        # obstacles the robot's widest size counts (two markers shift alike: not between
        # robots). The robots answer a command with a lag: the gap is judged where the
        # present closing rate takes it within ``lead_s``, so braking starts early enough.
        # Inside the margin (h < 0, e.g. robots that start close) the gap must not close any
        # further, rather than open at once: parting is not always possible, holding is.
        # Against a body that does not yield, robot i answers for j's motion too; against a
        # cooperating robot that is moving away, i may follow it at ``follow_credit`` of
        # that speed (j's own constraint never slows its leaving, so the gap still holds),
        # only within a mission whose robots share one progress (a convoy, a formation, a
        # swap): their references move together, so the one ahead does not stop unannounced.
        # The picture's edges, when known (``image``), are walls nobody yields: a robot that
        # leaves the picture is lost to the camera, so its centre keeps at least
        # ``edge_sizes`` (half a marker: all of it in view) plus ``obstacle_margin_px`` inside.
        near, starts, nrm, rhs, min_gap = kernels.safety_pairs(
            f64(pos), f64(vel), own_shape, widest(own_shape), f64(self.rank),
            flags(moving), np.ascontiguousarray(self.group, np.int64), flags(present),
            f64(others.pos), f64(others.vel), o_shape, o_wide, f64(others.rank),
            flags(others.yields), f64(obstacles).reshape(-1, 3), self.constants(),
        )  # fmt: skip
        self.near = (near[0], near[1], near[2])
        self._starts, self._nrm, self._rhs, self._min_gap = starts, nrm, rhs, min_gap

    def constants(self) -> np.ndarray:
        """The parameters and the picture's size as the pair kernel takes them (built again
        only when ``image`` changes)."""
        if self._prm is None or self._prm_image != self.image:
            self._prm, self._prm_image = kernels.safety_params(self.p, self.image), self.image
        return self._prm

    def keep(
        self,
        n: int,
        near: np.ndarray | None,
        starts: np.ndarray,
        nrm: np.ndarray,
        rhs: np.ndarray,
        min_gap: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        probed: np.ndarray,
        binding: np.ndarray,
    ) -> None:
        """The state :meth:`prepare`, :meth:`judge` and :meth:`apply` leave, from a step
        worked out in one kernel (``FleetController.step``, ``kernels.control_plan``):
        ``near`` (3, N, N + K + M) or None where the layer is off."""
        self._n, self._off = n, near is None
        self.near = None if near is None else (near[0], near[1], near[2])
        self._starts, self._nrm, self._rhs, self._min_gap = starts, nrm, rhs, min_gap
        self.min_gap, self.lo, self.hi = min_gap, lo, hi
        self.probed, self.binding = probed, binding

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
        if probes is None:
            dirs = heading[:, None]
        else:
            dirs = np.empty((n, probes.shape[1] + 1, 2))
            dirs[:, 0] = heading
            dirs[:, 1:] = probes
        lo, hi, probed = kernels.judge(self._starts, self._nrm, self._rhs, kernels.f64(dirs))
        self.probed = None if probes is None else probed
        self.min_gap = self._min_gap
        self.lo, self.hi = lo, hi
        return lo, hi

    def limit_along(self, direction: np.ndarray) -> np.ndarray:
        """The highest speed each robot could take along ``direction`` ((N, 2), or (K, N, 2)
        for K candidates at once) under the last step's constraints (what a heading would
        allow, before turning to it). Each constraint ``c s >= rhs`` along a direction
        with ``c = n . d < 0`` gives ``s <= rhs / c`` (the judgement of :meth:`judge`)."""
        if self._off:  # disabled, or no step with robots yet
            return np.full(direction.shape[:-1], np.inf)
        many = direction.ndim == 3
        dirs = kernels.f64(direction.transpose(1, 0, 2) if many else direction[:, None])
        hi = kernels.bounds_along(self._starts, self._nrm, self._rhs, dirs, False)[0]
        return hi.T if many else hi[:, 0]

    def apply(self, speed: np.ndarray) -> np.ndarray:
        """The commanded speeds clipped into the last bounds (``binding`` where changed)."""
        safe = np.minimum(np.maximum(speed, self.lo), self.hi)  # np.clip, without its overhead
        self.binding = np.abs(safe - speed) > 1e-6
        return safe

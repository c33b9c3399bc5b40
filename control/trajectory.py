"""Reference trajectories on the image plane with exact first and second derivatives.

The heading feed-forward of the control law needs the reference's velocity and acceleration;
finite differences of a reference would add noise and lag for nothing, so every kind gives
them analytically (the polynomial's arc-length parameter is tabulated once, then its
derivatives are analytic in x). Pixels and seconds; image y points down; ``t`` is time since
the mission started (negative times hold the start point).

References are pure functions of ``t``. ``waits`` tells the fleet core whether ``t`` may be
a progress variable that waits for a robot that falls behind (goals, finite paths,
formations, convoys, holds) or must be the clock (circle, line, looping waypoints: a timed
reference, e.g. a rendezvous at a time).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from control import kernels
from control.specs import (
    CircleSpec,
    HoldSpec,
    LineSpec,
    PolynomialSpec,
    TrajectorySpec,
    WaypointsSpec,
)


@dataclass(frozen=True, slots=True)
class RefSample:
    """Reference position, velocity and acceleration (px, px/s, px/s²) at one time."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray


_ZERO = np.zeros(2)


class Reference:
    """Base: ``sample(t)``; ``end_time`` is None for a reference that never ends; ``waits``:
    its progress may wait for the robot (False: it is timed)."""

    end_time: float | None = None
    waits: bool = False

    def sample(self, t: float) -> RefSample:  # pragma: no cover - abstract
        raise NotImplementedError

    def jerk(self, t: float) -> np.ndarray:
        """Third derivative of the position (px/s³): a formation's slots turn with the
        leader, and their acceleration needs the leader's heading acceleration. Zero for
        straight motion at a constant speed."""
        return _ZERO

    def finished(self, t: float) -> bool:
        return self.end_time is not None and t >= self.end_time


class HoldRef(Reference):
    waits = True

    def __init__(self, spec: HoldSpec) -> None:
        self._p = np.array(spec.point, float)

    def sample(self, t: float) -> RefSample:
        return RefSample(self._p, _ZERO, _ZERO)


class LineRef(Reference):
    def __init__(self, spec: LineSpec) -> None:
        self._p0 = np.array(spec.start, float)
        self._v = np.array(spec.velocity, float)

    def sample(self, t: float) -> RefSample:
        if t <= 0.0:
            return RefSample(self._p0, _ZERO, _ZERO)
        return RefSample(self._p0 + self._v * t, self._v, _ZERO)


class CircleRef(Reference):
    """Counter-clockwise as the picture is seen for ``omega > 0`` (image y is down)."""

    def __init__(self, spec: CircleSpec) -> None:
        self._c = np.array(spec.center, float)
        self._r = spec.radius
        self._w = spec.omega
        self._phase = spec.phase

    def sample(self, t: float) -> RefSample:
        w = self._w if t > 0.0 else 0.0
        th = self._phase + self._w * max(t, 0.0)
        c, s = np.cos(th), np.sin(th)
        r = self._r
        p = self._c + r * np.array([c, -s])
        v = r * w * np.array([-s, -c])
        a = r * w * w * np.array([-c, s])
        return RefSample(p, v, a)

    def jerk(self, t: float) -> np.ndarray:
        if t <= 0.0:
            return _ZERO
        th = self._phase + self._w * t
        return self._r * self._w**3 * np.array([np.sin(th), np.cos(th)])


class CircleBatch:
    """Several circles sampled in one pass (``kernels.circle_samples``), circle by circle
    the arithmetic of :meth:`CircleRef.sample` (the same values): a fleet's circles cost
    one call, not three small arrays and two scalar trigonometric calls per robot and
    frame."""

    def __init__(self, refs: Sequence[CircleRef]) -> None:
        self.refs = list(refs)
        self._c = np.array([r._c for r in refs], float).reshape(-1, 2)
        self._r = np.array([r._r for r in refs], float)
        self._w = np.array([r._w for r in refs], float)
        self._phase = np.array([r._phase for r in refs], float)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and accelerations (K, 2) of circle ``k`` at ``t[k]``."""
        return kernels.circle_samples(self._c, self._r, self._w, self._phase, kernels.f64(t))


class BatchSampler:
    """Samples a fixed set of references at once: the plain circles among them in one
    :class:`CircleBatch`, every other reference on its own. Built once for a set (the fleet
    core keeps one while its robots run the same references), so a frame only samples."""

    def __init__(self, refs: Sequence[Reference]) -> None:
        self.refs = tuple(refs)
        self._ring = [j for j, r in enumerate(self.refs) if type(r) is CircleRef]
        self._others = [j for j, r in enumerate(self.refs) if type(r) is not CircleRef]
        self._circles = CircleBatch([self.refs[j] for j in self._ring]) if self._ring else None

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(p, v, a)`` (K, 2) of ``refs[k]`` sampled at ``t[k]``."""
        if self._circles is not None and not self._others:  # only circles (the demo, the bench)
            return self._circles.sample(t)
        k = len(self.refs)
        p, v, a = np.empty((k, 2)), np.empty((k, 2)), np.empty((k, 2))
        ring = self._ring
        if ring:
            p[ring], v[ring], a[ring] = self._circles.sample(t[ring])
        for j in self._others:
            smp = self.refs[j].sample(t[j])
            p[j], v[j], a[j] = smp.p, smp.v, smp.a
        return p, v, a


class PolynomialRef(Reference):
    """``y = Σ cᵢ xⁱ`` between ``x_start`` and ``x_end`` at a constant tangential speed."""

    waits = True

    def __init__(self, spec: PolynomialSpec, table_points: int = 4097) -> None:
        self._c = np.array(spec.coeffs, float)
        self._dc = np.polynomial.polynomial.polyder(self._c)
        self._ddc = np.polynomial.polynomial.polyder(self._dc)
        self._dddc = np.polynomial.polynomial.polyder(self._ddc)
        self._speed = spec.speed
        self._dir = 1.0 if spec.x_end > spec.x_start else -1.0
        xs = np.linspace(spec.x_start, spec.x_end, table_points)
        slope = np.polynomial.polynomial.polyval(xs, self._dc)
        ds = np.sqrt(1.0 + slope * slope)
        # Cumulative arc length (Simpson-accurate enough at this density).
        seg = 0.5 * (ds[1:] + ds[:-1]) * np.abs(np.diff(xs))
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        self._xs = xs
        self.length = float(self._s[-1])
        self.end_time = self.length / self._speed

    def _x_at(self, s: float) -> float:
        return float(np.interp(s, self._s, self._xs))

    def sample(self, t: float) -> RefSample:
        s = min(max(t, 0.0) * self._speed, self.length)
        x = self._x_at(s)
        y = float(np.polynomial.polynomial.polyval(x, self._c))
        p = np.array([x, y])
        if t <= 0.0 or s >= self.length:
            return RefSample(p, _ZERO, _ZERO)
        slope = float(np.polynomial.polynomial.polyval(x, self._dc))
        curv = float(np.polynomial.polynomial.polyval(x, self._ddc))
        q = 1.0 + slope * slope
        xd = self._dir * self._speed / np.sqrt(q)
        xdd = -(self._speed**2) * slope * curv / (q * q)
        yd = slope * xd
        ydd = curv * xd * xd + slope * xdd
        return RefSample(p, np.array([xd, yd]), np.array([xdd, ydd]))

    def jerk(self, t: float) -> np.ndarray:
        s = min(max(t, 0.0) * self._speed, self.length)
        if t <= 0.0 or s >= self.length:
            return _ZERO
        x = self._x_at(s)
        m = float(np.polynomial.polynomial.polyval(x, self._dc))
        c = float(np.polynomial.polynomial.polyval(x, self._ddc))
        c3 = float(np.polynomial.polynomial.polyval(x, self._dddc))
        q = 1.0 + m * m
        xd = self._dir * self._speed / np.sqrt(q)
        xdd = -(self._speed**2) * m * c / (q * q)
        xddd = -(self._speed**2) * xd * ((c * c + m * c3) / (q * q) - 4.0 * m * m * c * c / q**3)
        yddd = c3 * xd**3 + 3.0 * c * xd * xdd + m * xddd
        return np.array([xddd, yddd])


class WaypointsRef(Reference):
    """Straight segments at a constant speed; ``loop`` closes the polygon and repeats."""

    def __init__(self, spec: WaypointsSpec) -> None:
        pts = np.array(spec.points, float)
        if spec.loop:
            pts = np.vstack([pts, pts[:1]])
        self._pts = pts
        seg = np.diff(pts, axis=0)
        self._len = np.linalg.norm(seg, axis=1)
        self._dir = seg / self._len[:, None]
        self._cum = np.concatenate([[0.0], np.cumsum(self._len)])
        self._speed = spec.speed
        self._loop = spec.loop
        self.waits = not spec.loop
        self.length = float(self._cum[-1])
        self.end_time = None if spec.loop else self.length / spec.speed

    def sample(self, t: float) -> RefSample:
        s = max(t, 0.0) * self._speed
        if self._loop:
            s = s % self.length
        elif s >= self.length:
            return RefSample(self._pts[-1], _ZERO, _ZERO)
        i = int(np.searchsorted(self._cum, s, side="right") - 1)
        i = min(max(i, 0), len(self._len) - 1)
        p = self._pts[i] + self._dir[i] * (s - self._cum[i])
        v = self._dir[i] * self._speed if t > 0.0 else _ZERO
        return RefSample(p, v, _ZERO)


def make_reference(spec: TrajectorySpec) -> Reference:
    """The reference for a trajectory table (docs/SCENARIOS.md)."""
    match spec:
        case LineSpec():
            return LineRef(spec)
        case CircleSpec():
            return CircleRef(spec)
        case PolynomialSpec():
            return PolynomialRef(spec)
        case WaypointsSpec():
            return WaypointsRef(spec)
        case HoldSpec():
            return HoldRef(spec)
    raise TypeError(f"unknown trajectory kind: {spec!r}")


def path_speed(spec: TrajectorySpec) -> float:
    """The constant speed (px/s) at which a trajectory runs along its path (0 for a hold)."""
    match spec:
        case LineSpec():
            return float(np.hypot(*spec.velocity))
        case CircleSpec():
            return spec.radius * abs(spec.omega)
        case PolynomialSpec() | WaypointsSpec():
            return spec.speed
    return 0.0


_STILL = 1e-6  # px/s: slower than this, a leader has no heading of its own


def _heading(v: np.ndarray) -> np.ndarray | None:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > _STILL else None


class FormationRef(Reference):
    """A slot ``(dx, dy)`` in a leader's frame: dx along the leader's heading (the direction
    of its velocity on the picture), dy to its left as the picture is seen (image y is down,
    so the left of a heading ``(hx, hy)`` is ``(hy, -hx)``).

    With ``o = dx h + dy l`` and ``o⊥ = dy h - dx l`` (``h' = -θ' l``, ``l' = θ' h``, θ the
    heading angle): ``p = P + o``, ``v = V + θ' o⊥``, ``a = A + θ'' o⊥ - θ'² o``, where
    ``θ' = (V × A) / |V|²`` and ``θ'' = (V × J) / |V|² - 2 θ' (V · A) / |V|²``: exact
    wherever the leader's derivatives are. Where the leader stands still (before its start,
    after its end) the slot keeps the nearest heading it had: its first before the start,
    its last after the end; a leader that never moves (a hold) faces +x on the picture.
    At a waypoint corner the heading turns at once, so slots off the path jump there."""

    waits = True

    def __init__(self, leader: Reference, offset: tuple[float, float]) -> None:
        self._leader = leader
        self.offset = (float(offset[0]), float(offset[1]))
        self.end_time = leader.end_time
        first = _heading(leader.sample(1e-6).v)
        self._h_first = first if first is not None else np.array([1.0, 0.0])
        last = None
        if leader.end_time is not None and leader.end_time > 0.0:
            last = _heading(leader.sample(max(leader.end_time - 1e-6, 0.5 * leader.end_time)).v)
        self._h_last = last if last is not None else self._h_first

    def heading(self, t: float) -> np.ndarray:
        """The unit heading the slot is placed by at ``t`` (held where the leader stands)."""
        return self._heading_of(self._leader.sample(t).v, t)

    def _heading_of(self, v: np.ndarray, t: float) -> np.ndarray:
        h = _heading(v)
        if h is not None:
            return h
        done = self.end_time is not None and t >= self.end_time
        return self._h_last if done else self._h_first

    def sample(self, t: float) -> RefSample:
        r = self._leader.sample(t)
        dx, dy = self.offset
        h = self._heading_of(r.v, t)
        left = np.array([h[1], -h[0]])
        o = dx * h + dy * left
        v2 = float(r.v @ r.v)
        if v2 <= _STILL * _STILL:  # standing still: the held heading, no turning
            return RefSample(r.p + o, r.v, r.a)
        o_perp = dy * h - dx * left
        rate = float(r.v[0] * r.a[1] - r.v[1] * r.a[0]) / v2
        j = self._leader.jerk(t)
        rate_dot = float(r.v[0] * j[1] - r.v[1] * j[0]) / v2 - 2.0 * rate * float(r.v @ r.a) / v2
        return RefSample(r.p + o, r.v + rate * o_perp, r.a + rate_dot * o_perp - rate * rate * o)


class DelayedRef(Reference):
    """``ref`` delayed by ``delay_s`` (a convoy member ``k * gap_px / speed`` behind its
    leader). Before its time it holds the path's start; with ``lead_in`` it runs up to the
    start instead, along the start's tangent at the path's starting velocity, so it is
    ``delay_s`` behind along the same straight line from t = 0 on. Why: members that wait
    on one point would pile up on it, and a progress variable shared by the convoy could
    not advance while the last one is far from that point."""

    waits = True

    def __init__(self, ref: Reference, delay_s: float, *, lead_in: bool = False) -> None:
        if not (delay_s >= 0.0 and np.isfinite(delay_s)):
            raise ValueError("delay_s must be a finite number of seconds >= 0")
        self._ref = ref
        self.delay_s = float(delay_s)
        # A convoy stops when its leader does: member k then stays k gaps behind on the path
        # (delaying the end too would pile every member onto the leader's end point).
        self.end_time = ref.end_time
        self._start = ref.sample(0.0)
        self._v0 = ref.sample(1e-9).v if lead_in else _ZERO

    def sample(self, t: float) -> RefSample:
        if self.end_time is not None and t >= self.end_time:
            return RefSample(self._ref.sample(self.end_time - self.delay_s).p, _ZERO, _ZERO)
        if t >= self.delay_s:
            return self._ref.sample(t - self.delay_s)
        t = max(t, 0.0)
        v = self._v0 if t > 0.0 else _ZERO
        return RefSample(self._start.p + self._v0 * (t - self.delay_s), v, _ZERO)

    def jerk(self, t: float) -> np.ndarray:
        if self.end_time is not None and t >= self.end_time:
            return _ZERO
        return self._ref.jerk(t - self.delay_s) if t > self.delay_s else _ZERO


class LaterRef(Reference):
    """``ref`` started ``delay_s`` later: it holds the path's start until then. Robots of one
    mission whose ways funnel through the same passage leave one after the other, so they
    reach it in file instead of all at once."""

    def __init__(self, ref: Reference, delay_s: float) -> None:
        if not (delay_s >= 0.0 and np.isfinite(delay_s)):
            raise ValueError("delay_s must be a finite number of seconds >= 0")
        self._ref = ref
        self.delay_s = float(delay_s)
        self.waits = ref.waits
        self.end_time = None if ref.end_time is None else ref.end_time + self.delay_s

    def sample(self, t: float) -> RefSample:
        return self._ref.sample(max(t - self.delay_s, 0.0))

    def jerk(self, t: float) -> np.ndarray:
        return self._ref.jerk(t - self.delay_s) if t > self.delay_s else _ZERO

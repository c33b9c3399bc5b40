"""Narrow passages between two static obstacles: lanes through them, one way at a time, and
a queue on each side.

A *gate* is a gap between two static obstacles narrower than twice the avoidance's ``d_max``:
the two repulsive zones cover all of it and push any robot to its middle, so it is one lane
whatever its width in robot sizes (and two abreast would need the safety layer's gaps to
each rim and to each other at once). Its *depth* is how far out along its axis a point is
still within ``d_max`` of a rim. Four rules make it a passage instead of a knot:

- **Lanes, keep right.** A goal path (goto, swap) whose straight line runs between the two
  obstacles (across the segment joining their centres) goes through the gate on straight
  legs: to an entry point ``depth`` before it, a quarter of its width right of the axis (the
  middle of the right half as the picture is seen), through the gate's middle, and out to
  the exit point mirrored beyond it. The two directions approach and leave in the two
  halves, so a robot coming out passes the robot waiting to go in.
- **One way at a time.** The gate serves one direction; once every robot it let in is
  ``depth`` past it, it turns to the direction whose first robot has waited longest at its
  entry (ties: the lowest robot id). A direction keeps it while its robots come a headway
  apart, until the other's first has waited ``patience_s``.
- **A queue.** The robots bound through a gate one way form a line, ordered by how far their
  references are from it along their paths (ties: the lowest id). Each reference waits a
  headway (``headway_sizes`` robot sizes) behind the one ahead in the line, and the first
  not let in waits at the entry: a file forms in depth, from the start, instead of a knot at
  the entry. Waiting there is the rule's doing, not a blocked robot: its blocked clock stops.
- **The impedance stands aside** (the safety layer never does). A robot in a line does not
  pass the robots ahead of it on the right: it follows them. A robot let into the gate does
  not feel its two rims between the entry and the exit: its path runs through the middle,
  where the two pushes only flip it from side to side.

Pure geometry and bookkeeping on the image plane; time is an argument; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.trajectory import Reference


@dataclass(frozen=True, slots=True)
class Gate:
    """The gap between two obstacles' rims from ``a`` to ``b`` (centres ``c_a``, ``c_b``);
    ``depth`` px along its normal on either side is the narrow part."""

    c_a: np.ndarray
    c_b: np.ndarray
    a: np.ndarray
    b: np.ndarray
    depth: float
    pair: tuple[int, int] = (0, 0)  # the two obstacles' rows

    @property
    def width(self) -> float:
        return float(np.hypot(*(self.b - self.a)))

    @property
    def mid(self) -> np.ndarray:
        return 0.5 * (self.a + self.b)

    @property
    def along(self) -> np.ndarray:
        return (self.b - self.a) / max(self.width, 1e-9)

    @property
    def normal(self) -> np.ndarray:
        t = self.along
        return np.array([-t[1], t[0]])

    def key(self) -> tuple[float, ...]:
        return (*self.a, *self.b, *self.c_a, *self.c_b)


def find_gates(obstacles: np.ndarray, reach_px: float) -> list[Gate]:
    """Every pair of static obstacles (rows ``cx, cy, r``) with a gap under ``2 reach_px``
    between their rims; the depth is where a point on the gate's axis is ``reach_px`` clear
    of both rims."""
    obs = np.asarray(obstacles, float).reshape(-1, 3)
    out = []
    for i in range(len(obs)):
        for j in range(i + 1, len(obs)):
            ci, cj = obs[i, :2], obs[j, :2]
            d = float(np.hypot(*(cj - ci)))
            width = d - obs[i, 2] - obs[j, 2]
            if not 0.0 < width < 2.0 * reach_px:
                continue
            u = (cj - ci) / d
            a, b = ci + obs[i, 2] * u, cj - obs[j, 2] * u
            mid = 0.5 * (a + b)
            depth = max(
                np.sqrt(max((r + reach_px) ** 2 - float((c - mid) @ u) ** 2, 0.0))
                for c, r in ((ci, obs[i, 2]), (cj, obs[j, 2]))
            )
            out.append(Gate(ci, cj, a, b, float(depth), (i, j)))
    return out


def _crossing(p: np.ndarray, q: np.ndarray, gate: Gate) -> float | None:
    """Fraction along ``p -> q`` where it crosses the segment between the gate's obstacles'
    centres (None: it does not)."""
    d, e = q - p, gate.c_b - gate.c_a
    den = d[0] * e[1] - d[1] * e[0]
    if abs(den) < 1e-12:
        return None
    w = gate.c_a - p
    s = (w[0] * e[1] - w[1] * e[0]) / den
    k = (w[0] * d[1] - w[1] * d[0]) / den
    return s if 0.0 < s < 1.0 and 0.0 <= k <= 1.0 else None


def gate_points(start: np.ndarray, goal: np.ndarray, gates: list[Gate]) -> list[np.ndarray]:
    """The points a goal path from ``start`` to ``goal`` passes through the first gate its
    straight line runs through (entry, middle, exit; an entry or exit the start or goal is
    already inside of is left out); none when it runs through no gate."""
    hits = [(s, g) for g in gates if (s := _crossing(start, goal, g)) is not None]
    if not hits:
        return []
    _, g = min(hits, key=lambda h: h[0])
    n = g.normal if (goal - start) @ g.normal >= 0.0 else -g.normal  # the way through
    right = np.array([-n[1], n[0]])  # image y is down: (-hy, hx) is to the right
    lane = 0.25 * g.width * right
    out = []
    if (start - g.mid) @ n < -g.depth:
        out.append(g.mid - g.depth * n + lane)
    out.append(g.mid.copy())
    if (goal - g.mid) @ n > g.depth:
        out.append(g.mid + g.depth * n + lane)
    return out


@dataclass(slots=True)
class _Crossing:
    """One robot's way through one gate."""

    gate: int
    sign: float  # +1: along the gate's normal
    taus: np.ndarray  # progress samples of the reference ...
    arc: np.ndarray  # ... and the path length at each
    arc_cross: float
    tau_cross: float
    admitted: bool = False
    passed: bool = False
    t_wait: float = np.inf

    def left(self, tau: float) -> float:
        """Path length from the reference at ``tau`` to the gate."""
        return self.arc_cross - float(np.interp(tau, self.taus, self.arc))


@dataclass(slots=True)
class OneWayGates:
    """Which direction each gate serves, its queues, and whose references wait."""

    headway_sizes: float = 2.5  # robot sizes between robots let into a gate one after another
    patience_s: float = 30.0  # a stream lets no more in once the other way waited this long
    step_s: float = 0.1  # progress resolution of a reference's crossings
    gates: list[Gate] = field(default_factory=list)
    owner: np.ndarray = field(default_factory=lambda: np.zeros(0))  # +-1, 0: free
    _cross: dict[int, list[_Crossing]] = field(default_factory=dict)
    _line: dict[int, list[tuple[int, float, bool]]] = field(default_factory=dict)  # in order
    _size: float = 1.0

    def set_gates(self, gates: list[Gate]) -> bool:
        """New gates (True), or the same ones again (False: the state is kept)."""
        if [g.key() for g in gates] == [g.key() for g in self.gates]:
            return False
        self.gates = gates
        self.owner = np.zeros(len(gates))
        self._cross.clear()
        return True

    def forget(self, i: int) -> None:
        self._cross.pop(i, None)

    def unfelt(self, n: int, m: int) -> np.ndarray | None:
        """(n, n + m) pairs the impedance leaves out, other robots' columns first, then the
        obstacles': the robots ahead in one's line, and a gate's two rims while one is let
        through it (the safety layer keeps every gap). None when no robot is at a gate."""
        out = None
        for k, g in enumerate(self.gates):
            ahead: dict[float, list[int]] = {-1.0: [], 1.0: []}
            for i, sign, narrow in self._line.get(k, []):
                out = np.zeros((n, n + m), bool) if out is None else out
                out[i, ahead[sign]] = True
                ahead[sign].append(i)
                if narrow:
                    out[i, [n + g.pair[0], n + g.pair[1]]] = True
        return out

    def plan(self, i: int, ref: Reference) -> None:
        """Where robot ``i``'s reference crosses the gates (sampled along its progress)."""
        out: list[_Crossing] = []
        end = ref.end_time
        if self.gates and end is not None:
            taus = np.arange(0.0, end + self.step_s, self.step_s)
            pts = np.array([ref.sample(float(x)).p for x in taus])
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
            for k, g in enumerate(self.gates):
                side = (pts - g.mid) @ g.normal
                inside = np.abs((pts - g.mid) @ g.along) <= 0.5 * g.width
                flip = np.flatnonzero((np.sign(side[:-1]) != np.sign(side[1:])) & inside[1:])
                if len(flip):
                    m = int(flip[0]) + 1
                    out.append(_Crossing(k, float(np.sign(side[m])), taus, arc, float(arc[m]),
                                         float(taus[m])))  # fmt: skip
        self._cross[i] = out

    def step(self, tau: np.ndarray, pos: np.ndarray, size: np.ndarray, present: np.ndarray,
             rank: np.ndarray, t: float) -> np.ndarray:  # fmt: skip
        """Robots whose reference must not advance this step: they wait their turn at a
        gate, or a headway behind the robot ahead of them in its line."""
        n = len(tau)
        hold = np.zeros(n, bool)
        if not self.gates:
            return hold
        if present.any():  # the largest size seen: a headway that does not flicker with noise
            self._size = max(self._size, float(np.median(size[present])))
        headway = self.headway_sizes * self._size
        for k, g in enumerate(self.gates):
            mine = []
            for i, crossings in self._cross.items():
                c = next((c for c in crossings if c.gate == k and not c.passed), None)
                if c is None:
                    continue
                beyond = c.sign * float((pos[i] - g.mid) @ g.normal)
                if present[i] and tau[i] >= c.tau_cross and beyond >= g.depth:
                    c.passed = True
                else:
                    mine.append((i, c))
            mine.sort(key=lambda ic: (ic[1].left(tau[ic[0]]), rank[ic[0]]))
            line = {d: [(i, c) for i, c in mine if c.sign == d] for d in (-1.0, 1.0)}
            head = {
                d: next(((i, c) for i, c in q if not c.admitted), None) for d, q in line.items()
            }
            for h in head.values():  # when each direction's first robot came to wait at its line
                if h is not None and h[1].left(tau[h[0]]) <= g.depth + 1.0:
                    h[1].t_wait = min(h[1].t_wait, t)
            if self.owner[k] and not any(c.admitted for _, c in line[self.owner[k]]):
                self.owner[k] = 0.0
            if not self.owner[k]:
                waiting = [
                    (h[1].t_wait, float(rank[h[0]]), d)
                    for d, h in head.items()
                    if h is not None and np.isfinite(h[1].t_wait)
                ]
                if waiting:
                    self.owner[k] = min(waiting)[2]
            d = self.owner[k]
            if d and (h := head[d]) is not None:  # a stream goes on while no one waits too long
                other = head[-d]
                patient = other is None or t - other[1].t_wait < self.patience_s
                h[1].admitted |= patient and h[1].left(tau[h[0]]) <= g.depth + 2.0 * headway
            self._line[k] = []
            for q in line.values():
                for j, (i, c) in enumerate(q):
                    left = c.left(tau[i])
                    stop = q[j - 1][1].left(tau[q[j - 1][0]]) + headway if j else -np.inf
                    hold[i] |= left <= (stop if c.admitted else max(stop, g.depth))
                    narrow = c.admitted and abs(float((pos[i] - g.mid) @ g.normal)) < g.depth
                    self._line[k].append((i, c.sign, narrow))
        return hold

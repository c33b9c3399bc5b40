"""Goal paths through a field of static obstacles, in their own lane.

A straight goal path that runs into an obstacle is planned instead as the cheapest way over
a grid of the picture, where a cell costs more the nearer it is to an obstacle: the way runs
down the middle of a passage rather than along its edge. It is then moved sideways by one
lane to the robot's right, as the picture is seen. Two streams meeting in a gap between two
obstacles thus take its two halves, each on its right, instead of pressing into one line.

Dijkstra's search is scipy's (``scipy.sparse.csgraph``); everything else is numpy. Pure: no
I/O, no clock.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

CELL_PX = 8.0  # grid pitch
CLEAR_PX = 30.0  # a way keeps at least this far from an obstacle's edge where it can ...
COMFORT_PX = 60.0  # ... and costs more the nearer it is to one within this
CROWD_COST = 0.6  # how much more a cell at the edge of CLEAR_PX costs than open ground
LANE_PX = 16.0  # the lane: a planned way is moved this far to the robot's right
PAD_PX = 120.0  # the grid spans the start, the goal and the obstacles, this much beyond
SPACING_PX = 24.0  # points of the planned way, about this far apart
FILE_PX = 45.0  # robots funnelling through one passage reach it this far apart in time


def blocked(start: np.ndarray, goal: np.ndarray, obstacles: np.ndarray, clear: float) -> bool:
    """Does the segment from ``start`` to ``goal`` pass within ``clear`` of an obstacle?"""
    if not len(obstacles):
        return False
    d = goal - start
    length2 = float(d @ d)
    rel = obstacles[:, :2] - start
    s = np.clip(rel @ d / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(obstacles))
    near = start + s[:, None] * d
    gap = np.hypot(*(obstacles[:, :2] - near).T) - obstacles[:, 2]
    return bool((gap < clear).any())


def way_blocked(points: np.ndarray, obstacles: np.ndarray, clear: float = CLEAR_PX) -> bool:
    """Does the polyline ``points`` (K, 2) pass within ``clear`` of an obstacle?"""
    obstacles = np.asarray(obstacles, float).reshape(-1, 3)
    return any(blocked(a, b, obstacles, clear) for a, b in pairwise(points))


def plan_way(start: np.ndarray, goal: np.ndarray, obstacles: np.ndarray) -> np.ndarray | None:
    """Points (K, 2) from ``start`` to ``goal`` around ``obstacles`` (M, 3: cx, cy, r), one
    lane to the right; None when no way exists."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 3)
    if not len(obstacles):
        return None
    lo = np.minimum(np.minimum(start, goal), (obstacles[:, :2] - obstacles[:, 2:3]).min(axis=0))
    hi = np.maximum(np.maximum(start, goal), (obstacles[:, :2] + obstacles[:, 2:3]).max(axis=0))
    lo = np.maximum(lo - PAD_PX, 0.0)
    hi = hi + PAD_PX
    nx, ny = (np.ceil((hi - lo) / CELL_PX).astype(int) + 1).tolist()
    xs, ys = lo[0] + CELL_PX * np.arange(nx), lo[1] + CELL_PX * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cells = np.column_stack([gx.ravel(), gy.ravel()])
    edge = _edge(cells, obstacles)
    free = edge > 0.5 * CLEAR_PX  # narrower passages than CLEAR_PX stay open, at a cost
    cost = 1.0 + CROWD_COST * np.clip((COMFORT_PX - edge) / (COMFORT_PX - CLEAR_PX), 0.0, None)
    index = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = index[max(0, -dx): nx - max(0, dx), max(0, -dy): ny - max(0, dy)].ravel()
        b = index[max(0, dx): nx - max(0, -dx) or None, max(0, dy): ny - max(0, -dy) or None].ravel()
        ok = free[a] & free[b]
        w = CELL_PX * np.hypot(dx, dy) * 0.5 * (cost[a] + cost[b])
        rows.append(a[ok])
        cols.append(b[ok])
        weights.append(w[ok])
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    graph = coo_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(nx * ny,) * 2).tocsr()
    src = _nearest_free(cells, free, start)
    dst = _nearest_free(cells, free, goal)
    if src is None or dst is None:
        return None
    _, pred = dijkstra(graph, indices=src, return_predecessors=True)
    if pred[dst] < 0 and src != dst:
        return None
    chain = [dst]
    while chain[-1] != src:
        chain.append(int(pred[chain[-1]]))
    pts = np.vstack([start, cells[chain[::-1]], goal])
    return _in_lane(_resample(_smooth(pts), SPACING_PX), LANE_PX)


def _edge(points: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Distance (px) from each point (K, 2) to the nearest obstacle's rim."""
    d = np.hypot(points[:, None, 0] - obstacles[None, :, 0], points[:, None, 1] - obstacles[None, :, 1])
    return (d - obstacles[None, :, 2]).min(axis=1)


def _nearest_free(cells: np.ndarray, free: np.ndarray, p: np.ndarray) -> int | None:
    idx = np.flatnonzero(free)
    if not len(idx):
        return None
    return int(idx[np.argmin(np.hypot(*(cells[idx] - p).T))])


def _smooth(pts: np.ndarray, passes: int = 3) -> np.ndarray:
    """Grid corners rounded off (ends kept): a moving average of three, a few times."""
    out = pts.copy()
    for _ in range(passes):
        out[1:-1] = 0.25 * out[:-2] + 0.5 * out[1:-1] + 0.25 * out[2:]
    return out


def _resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Points about ``step`` apart along the polyline, its ends kept."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.r_[0.0, np.cumsum(seg)]
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])])


def _in_lane(pts: np.ndarray, lane: float) -> np.ndarray:
    """The inner points moved ``lane`` px to the right of the way (image y down: the right
    of direction (dx, dy) is (-dy, dx)); the lane is eased in and out over the first and last
    points so the way still starts and ends where asked."""
    if len(pts) < 3:
        return pts
    d = np.gradient(pts, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    right = np.column_stack([-d[:, 1], d[:, 0]])
    ramp = np.minimum(1.0, np.minimum(np.arange(len(pts)), np.arange(len(pts))[::-1]) / 2.0)
    return pts + lane * ramp[:, None] * right


def narrowest(way: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, float]:
    """The point of ``way`` nearest to an obstacle's edge, and how far along the way it is."""
    k = int(np.argmin(_edge(way, obstacles)))
    return way[k], float(np.hypot(*np.diff(way[: k + 1], axis=0).T).sum())


def file_delays(ways: list[np.ndarray], obstacles: np.ndarray, speed: float) -> list[float]:
    """Start delays (s) so that ways through the same passage (narrowest points within two
    lanes of each other) reach it ``FILE_PX`` apart at ``speed``, first come first served."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 3)
    if not ways or not len(obstacles):
        return [0.0] * len(ways)
    marks = [narrowest(w, obstacles) for w in ways]
    delays = [0.0] * len(ways)
    done = [False] * len(ways)
    for i in range(len(ways)):
        if done[i]:
            continue
        group = [j for j in range(len(ways))
                 if not done[j] and np.hypot(*(marks[j][0] - marks[i][0])) < 4.0 * LANE_PX]  # fmt: skip
        t_next = -np.inf
        for j in sorted(group, key=lambda j: marks[j][1]):
            arrive = max(marks[j][1] / speed, t_next)
            delays[j] = arrive - marks[j][1] / speed
            t_next = arrive + FILE_PX / speed
            done[j] = True
    return delays

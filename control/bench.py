"""One fleet control step (estimation excluded, avoidance included) for N robots."""

from __future__ import annotations

import time

import numpy as np

from control.controller import FleetController, Measurement, Targets


def run(args) -> dict:
    n = args.robots
    rng = np.random.default_rng(0)
    ctrl = FleetController(n)
    pos = rng.uniform([100, 100], [1180, 620], (n, 2))
    meas = Measurement(
        pos=pos, vel=rng.normal(0, 10, (n, 2)), phi=rng.uniform(-np.pi, np.pi, n),
        omega=rng.normal(0, 0.2, n), size=np.full(n, 15.0), fresh=np.ones(n, bool),
        lost=np.zeros(n, bool),
    )  # fmt: skip
    ref = Targets(pos + 5.0, rng.normal(0, 10, (n, 2)), np.zeros((n, 2)), np.ones(n, bool))
    obstacles = np.array([[640.0, 360.0, 30.0], [300.0, 200.0, 25.0]])
    steps = 2000 if args.duration is None else int(args.duration * 1000)
    times = np.empty(steps)
    for i in range(steps):
        t0 = time.perf_counter()
        ctrl.step(meas, ref, obstacles, 0.05)
        times[i] = time.perf_counter() - t0
    ms = times * 1e3
    return {
        "robots": n,
        "step_ms_median": round(float(np.median(ms)), 4),
        "step_ms_p99": round(float(np.percentile(ms, 99)), 4),
    }

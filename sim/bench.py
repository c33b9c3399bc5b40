"""Lockstep simulation speed: N robots tracking circles, ``realtime_factor`` = sim s / wall s.

The control kernels, the camera's projection, the physics' integrator, the vision filters'
and publishing kernels are loaded first (``warm_up``, once per process, a compile only on
a machine's first run): the figure is the lockstep loop's speed."""

from __future__ import annotations

from sim.fleet_scenarios import circles_scenario
from sim.runner import run_scenario


def run(args) -> dict:
    from control.kernels import warm_up
    from sim.camera import warm_up as warm_up_camera
    from sim.physics import warm_up as warm_up_physics
    from vision.estimation import warm_up as warm_up_filters
    from vision.pipeline import warm_up as warm_up_publishing

    warm_up()
    warm_up_camera()
    warm_up_physics()
    warm_up_filters()
    warm_up_publishing()
    duration = args.duration or 60.0
    result = run_scenario(circles_scenario(args.robots, duration=duration))
    return {
        "robots": args.robots,
        "sim_s": duration,
        "wall_s": round(result.wall_s, 4),
        "realtime_factor": round(duration / result.wall_s, 1),
        "rms_err_px_max": max(r["rms_err_px"] for r in result.report["robots"].values()),
    }

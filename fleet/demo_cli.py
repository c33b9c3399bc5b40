"""``cellfleet demo``: the whole fleet in simulation.

Until the fleet service lands this runs the lockstep fleet scenario (N robots on circles)
and writes its report and plots.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser("demo", help="the whole fleet in simulation", description=__doc__)
    demo.add_argument("--robots", type=int, default=4, help="number of robots (default 4)")
    demo.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    demo.add_argument("--headless", action="store_true", help="no live terminal display")
    demo.add_argument("--out", type=Path, default=Path("demo-report"), help="report folder")
    demo.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from fleet.errors import BadInput
    from sim.cli import _summary, _with_progress
    from sim.fleet_scenarios import circles_scenario
    from sim.plots import write_plots
    from sim.runner import run_scenario

    if not 1 <= args.robots <= 64:
        raise BadInput("--robots: must be between 1 and 64")
    if not args.duration > 0:
        raise BadInput("--duration: must be positive")
    scn = circles_scenario(args.robots, duration=args.duration)
    result = _with_progress(run_scenario, scn, args.headless)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(result.report, indent=2) + "\n")
    write_plots(result, args.out)
    _summary(result.report, args.out)
    return 0

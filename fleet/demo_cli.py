"""``cellfleet demo``: the whole fleet in simulation on an embedded zenoh session.

Simulated world (robots + camera rendering real frames), vision (ArUco, ROI tracker,
alpha-beta filters), the controller, the mission manager — each a component on the bus, in
one process, nothing else to start. Missions are submitted as an operator would (a put on
``P/mission/<mid>``). Other machines may connect with ``--listen`` and watch
(``cellfleet status --connect ...``). At the end: ``report.json`` and paper-style plots.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import textwrap
import time
from pathlib import Path


def demo_title(
    elapsed_s: float, duration_s: float, stopped: bool, p50_ms: float | None,
    frames: dict[str, int] | None = None,
) -> str:  # fmt: skip
    """The summary's title: the time the demo really ran (``elapsed_s``, measured), saying
    so if it was stopped (Ctrl-C) before its ``--duration``; with ``frames`` (the report's),
    the camera's real rate and the frames vision or the controller let go."""
    if stopped and elapsed_s < duration_s:
        head = f"demo: stopped after {elapsed_s:.0f} s of {duration_s:.0f} s, in real time"
    else:
        head = f"demo: {elapsed_s:.0f} s in real time"
    if frames is not None and elapsed_s > 0:
        head += f", camera {frames['camera'] / elapsed_s:.1f} fps"
        lost = frames["dropped_by_vision"] + frames["dropped_by_control"]
        plural = "" if lost == 1 else "s"
        head += f" ({lost} frame{plural} not stepped)" if lost else " (every frame stepped)"
    p50 = "–" if p50_ms is None else f"{p50_ms:.1f}"
    return f"{head}, capture → command p50 {p50} ms"


def _epilog() -> str:
    from fleet.status_view import LEGEND

    return (
        "The live table, one row per robot:\n"
        + textwrap.indent(LEGEND, "  ")
        + "\n\n"
        + textwrap.fill(
            "The summary at the end: rms err px and max err px count only after the settle "
            "window (the first 20 s, or half of --duration if shorter), once the robots have "
            "caught their references; a demo stopped before it shows –.",
            88,
        )
    )


def register(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser(
        "demo", help="the whole fleet in simulation (embedded zenoh)", description=__doc__,
        epilog=_epilog(), formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    demo.add_argument(
        "--robots", type=int, default=4,
        help="number of robots (default 4; up to 64, 16 to a simulated radio)",
    )  # fmt: skip
    demo.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    demo.add_argument("--headless", action="store_true", help="no live table, log lines only")
    demo.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="zenoh endpoint to listen on (default tcp/127.0.0.1:7447, where the operator "
        "commands look; a free loopback port if that one is taken)",
    )  # fmt: skip
    demo.add_argument("--site", default="lab", help="site name (key prefix cellfleet/<site>)")
    demo.add_argument(
        "--fps", type=float, default=20.0, help="camera rate (default 20, as the paper)"
    )
    demo.add_argument(
        "--no-radio", action="store_true",
        help="commands straight to the simulated robots (default: through the radio bytes)",
    )  # fmt: skip
    demo.add_argument("--out", type=Path, default=Path("demo-report"), help="report folder")
    demo.add_argument(
        "--dashboard-port", type=int, default=8080, metavar="N",
        help="the web dashboard's port on 127.0.0.1 (default 8080; a free one if taken)",
    )  # fmt: skip
    demo.add_argument("--no-dashboard", action="store_true", help="no web dashboard")
    from fleet.dashboard_cli import add_allow_host_arg

    add_allow_host_arg(demo)
    demo.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from common.errors import BadInput
    from fleet.session import ZenohSettings
    from sim.fleet_scenarios import DEMO_MAX

    if not 1 <= args.robots <= DEMO_MAX:
        raise BadInput(f"--robots: must be between 1 and {DEMO_MAX}")
    if not args.duration > 0:
        raise BadInput("--duration: must be positive")
    if not 1.0 <= args.fps <= 60.0:
        raise BadInput("--fps: must be between 1 and 60")
    if not 0 <= args.dashboard_port <= 65535:
        raise BadInput("--dashboard-port: must be 0..65535")
    from fleet.dashboard.server import served_hosts

    served_hosts("127.0.0.1", args.allow_host)  # a bad --allow-host before the fleet starts
    listen = tuple(args.listen) or (_default_listen(),)
    settings = ZenohSettings(mode="peer", listen=listen, site=args.site)
    return asyncio.run(_demo(args, settings))


def _default_listen() -> str:
    """tcp/127.0.0.1:7447 if free (``cellfleet status`` finds the demo there), else any port."""
    return f"tcp/127.0.0.1:{_free_port(7447, 'listening on tcp/127.0.0.1:')}"


def _free_port(port: int, what: str = "the dashboard is on ") -> int:
    """``port`` on 127.0.0.1 if it is free, else one the system picks (said on stderr)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
            return s.getsockname()[1]
        except OSError:
            s.bind(("127.0.0.1", 0))
            free = s.getsockname()[1]
    print(f"cellfleet demo: port {port} is taken, {what}{free}", file=sys.stderr)
    return free


def write_demo_keys(out: Path, sealer) -> Path:
    """This run's public keys in ``out`` (mode 0600; a previous run's file is replaced), so
    client commands can verify what the demo says (``--keys``)."""
    from fleet.seal import PUBLIC_KEYS_FILE, public_keys_text, write_private

    out.mkdir(parents=True, exist_ok=True)
    path = (out / PUBLIC_KEYS_FILE).resolve()
    path.unlink(missing_ok=True)
    write_private(path, public_keys_text(sealer))
    return path


async def _demo(args, settings) -> int:
    from fleet.bus import Bus
    from fleet.lifecycle import Service
    from fleet.realtime import MissionSubmitter, build_fleet, realtime_report
    from fleet.seal import Sealer
    from fleet.session import session
    from fleet.status_view import StatusView
    from sim.fleet_scenarios import demo_scenario

    scn = demo_scenario(args.robots, args.duration)
    wall0 = time.perf_counter()
    with session(settings) as s:
        sealer = Sealer.random()  # only this process holds the private keys
        bus = Bus(s, settings.site, sealer=sealer)
        keys_file = write_demo_keys(args.out, sealer)
        print(f"cellfleet demo: its public keys are in {keys_file}; for the client commands "
              f"of another terminal:\n  export CELLFLEET_KEYS={keys_file}", file=sys.stderr)
        fleet = build_fleet(bus, scn, fps=args.fps, radio=not args.no_radio)
        submitter = MissionSubmitter(bus, fleet, scn)
        extra = []
        title = f"cellfleet demo — listening on {', '.join(settings.listen)}"
        if not args.no_dashboard:
            from fleet.dashboard.server import Dashboard

            port = _free_port(args.dashboard_port)
            extra.append(Dashboard(bus, port=port, params=scn.controller_params(),
                                   allow_hosts=args.allow_host))
            title += f" — dashboard http://127.0.0.1:{port}/"
        view = StatusView(bus, [r.id for r in scn.robots], headless=args.headless, title=title)
        service = Service(
            [*fleet.components, submitter, *extra, view], bus=bus, session=s,
            duration=args.duration, name="demo", settle_heap=True,
        )  # fmt: skip
        service.install_signal_handlers()
        try:
            code = await service.serve()
        finally:
            service.remove_signal_handlers()
            fleet.close()
    if not submitter.started.is_set():
        print("cellfleet: error: the fleet never started its missions", file=sys.stderr)
        return 1
    states = {st.id: st for st in fleet.missions.manager.states()}
    report, _ = realtime_report(scn, fleet, states, time.perf_counter() - wall0)
    elapsed = service.run_s if service.run_s is not None else 0.0
    report["elapsed_s"] = round(elapsed, 3)  # ``duration`` is the one asked for
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    import numpy as np

    from sim.cli import print_summary
    from sim.plots import write_plots
    from sim.runner import RunResult

    obstacles = np.array([[*o.center, o.radius] for o in scn.obstacles], float).reshape(-1, 3)
    h = fleet.recorder.history()
    write_plots(
        RunResult(scn, h, report, fleet.recorder.ids, obstacles, report["wall_s"]), args.out
    )
    lat = report.get("latency_ms") or {}
    title = demo_title(
        elapsed, args.duration, service.should_exit.is_set(), lat.get("p50"), report["frames"]
    )
    print_summary(report, args.out, title=title, settle_s=scn.settle)
    return code

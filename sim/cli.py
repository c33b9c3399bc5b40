"""``cellfleet sim run FILE --out DIR``: a scenario in lockstep -> report.json + PNG plots."""

from __future__ import annotations

import argparse
import json
import time
from importlib import resources
from pathlib import Path

from common.errors import BadInput


def register(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="lockstep simulation of a scenario file")
    simsub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", required=True)
    run = simsub.add_parser(
        "run",
        help="run a scenario in lockstep, write DIR/report.json and paper-style plots",
        description="Runs FILE (TOML, docs/SCENARIOS.md) deterministically, many times faster than "
        "real time. FILE may also name a shipped scenario: " + ", ".join(shipped_scenarios()),
    )
    run.add_argument("file", metavar="FILE", help="scenario TOML (or a shipped scenario name)")
    run.add_argument("--out", metavar="DIR", required=True, type=Path, help="output folder")
    run.add_argument("--no-plots", action="store_true", help="write report.json only")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    run.set_defaults(func=_run)
    lst = simsub.add_parser("list", help="list the shipped scenarios")
    lst.set_defaults(func=lambda a: print("\n".join(shipped_scenarios())) or 0)


def shipped_scenarios() -> list[str]:
    files = resources.files("sim.scenarios").iterdir()
    return sorted(p.name.removesuffix(".toml") for p in files if p.name.endswith(".toml"))


def resolve_scenario(name: str) -> Path | resources.abc.Traversable:
    """A scenario file, or a shipped scenario's; BadInput (one line) for anything else."""
    path = Path(name)
    if path.is_dir():
        raise BadInput(f"{name}: is a directory, not a scenario file (TOML)")
    if path.exists():
        return path
    shipped = resources.files("sim.scenarios") / f"{name.removesuffix('.toml')}.toml"
    if shipped.is_file():
        return shipped
    raise BadInput(f"{name}: no such scenario file (shipped: {', '.join(shipped_scenarios())})")


def run_file(file: str, out: Path, plots: bool = True, quiet: bool = False) -> dict:
    from sim.runner import run_scenario
    from sim.scenario import parse_scenario

    src = resolve_scenario(file)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out: {out} exists and is not a directory")
    try:
        data = src.read_bytes()
    except OSError as exc:  # unreadable, or gone since it was found
        raise BadInput(f"{file}: cannot read it: {exc.strerror or exc}") from exc
    scn = parse_scenario(data, str(file))
    result = _with_progress(run_scenario, scn, quiet)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"--out: cannot create {out}: {exc.strerror or exc}") from exc
    (out / "report.json").write_text(json.dumps(result.report, indent=2) + "\n")
    if plots:
        from sim.plots import write_plots

        write_plots(result, out)
    if not quiet:
        print_summary(result.report, out, settle_s=scn.settle)
    return result.report


def _run(args: argparse.Namespace) -> int:
    run_file(args.file, args.out, plots=not args.no_plots, quiet=args.quiet)
    return 0


def _with_progress(run, scn, quiet: bool):
    """Shows a progress bar only once a run has taken longer than a second."""
    if quiet:
        return run(scn)
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    start = time.perf_counter()
    state: dict = {}

    def progress(t: float, total: float) -> None:
        if "bar" not in state:
            if time.perf_counter() - start < 1.0:
                return
            bar = Progress(
                TextColumn(f"[bold]{scn.name}"), BarColumn(),
                TextColumn("{task.completed:.0f}/{task.total:.0f} s sim"), TimeRemainingColumn(),
                transient=True,
            )  # fmt: skip
            bar.start()
            state["bar"], state["task"] = bar, bar.add_task("sim", total=total)
        state["bar"].update(state["task"], completed=t)

    try:
        return run(scn, progress=progress)
    finally:
        if "bar" in state:
            state["bar"].stop()


def summary_legend(settle_s: float | None) -> list[str]:
    """What the summary table's columns mean; ``settle_s``: the scenario's settle window."""
    after = f"after the first {settle_s:g} s (settle)" if settle_s else "over the whole run"
    return [
        f"rms err px, max err px: distance between each robot's reference and its true "
        f"position, image pixels, {after}, while it has a mission (–: no such sample)",
        "Ĵ_v, Ĵ_ω: the image-Jacobian estimates at the end · clearance px: the closest the "
        "robot came to an obstacle's edge · arrived: its finite mission completed (–: it has "
        "none)",
    ]


def print_summary(
    report: dict, out: Path, title: str | None = None, settle_s: float | None = None
) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=title
        or f"{report['name']}: {report['duration']:.0f} s simulated in "
        f"{report['wall_s']:.2f} s ({report['realtime_factor']:.0f}× real time)"
    )
    for col in ("robot", "rms err px", "max err px", "Ĵ_v", "Ĵ_ω", "clearance px", "arrived"):
        table.add_column(col, justify="right")

    def f(x, fmt="{:.2f}"):
        return "–" if x is None else fmt.format(x)

    for rid, r in report["robots"].items():
        table.add_row(
            rid, f(r["rms_err_px"]), f(r["max_err_px"]), f(r["jv"]), f(r["jw"], "{:.3f}"),
            f(r["min_obstacle_clearance_px"], "{:.1f}"), "–" if r["arrived"] is None else str(r["arrived"]),
        )  # fmt: skip
    console = Console(stderr=True)
    console.print(table)
    for line in summary_legend(settle_s):
        console.print(line, highlight=False)
    console.print(f"report and plots in {out}/")

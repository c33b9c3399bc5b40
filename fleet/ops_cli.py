"""Operator commands over zenoh (README): ``router``, ``mission submit|cancel|list``, ``stop``,
``status``.

They are plain zenoh clients of the running fleet: the mission manager answers
``P/missions`` queries and keeps every state latched, so each command is one session, one or
two queries, and an exit code — 0 done, 2 bad input (a rejected mission, an unknown id),
1 runtime failure (nobody answered, the session could not open). Operator commands default to
client mode on ``tcp/127.0.0.1:7447`` (the demo's and a local router's endpoint).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import queue
import socket
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from common.errors import BadInput
from common.keys import Keys, check_chunk
from control.messages import FleetState, MissionState, encode
from fleet.session import (
    DEFAULT_PORT,
    LOCAL_ENDPOINT,
    SessionError,
    ZenohSettings,
    add_zenoh_args,
    client_trust,
    session,
    settings_from_args,
)

if TYPE_CHECKING:
    from fleet.bus import Received

Handler = Callable[[argparse.Namespace], int]
# Loopback unless told otherwise: a router without --zenoh-config has no authentication,
# so reaching it from the network is a choice made with --listen (docs/SECURITY.md).
ROUTER_LISTEN = f"tcp/127.0.0.1:{DEFAULT_PORT}"


def _runtime_errors(fn: Handler) -> Handler:
    """Maps a session that cannot open to exit code 1 with one line."""

    def wrapped(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except SessionError as exc:
            print(f"cellfleet: error: {exc}", file=sys.stderr)
            return 1

    wrapped.__name__ = fn.__name__
    wrapped.__doc__ = fn.__doc__
    return wrapped


MAX_WAIT_S = 24 * 3600.0


def _seconds(value: float, flag: str) -> float:
    """A wait the user gave: positive and finite, else BadInput (one line, exit 2) — zenoh
    raises on a negative timeout, and NaN or inf would never end."""
    if not (0.0 < value <= MAX_WAIT_S) or not math.isfinite(value):
        raise BadInput(f"{flag}: {value:g} is not a number of seconds in (0, {MAX_WAIT_S:g}]")
    return value


def _operator_settings(args: argparse.Namespace) -> ZenohSettings:
    _seconds(args.timeout, "--timeout")  # before anything opens
    return settings_from_args(args, default_connect=(LOCAL_ENDPOINT,))


def _fail(message: str) -> int:
    print(f"cellfleet: error: {message}", file=sys.stderr)
    return 1


def _verified(trust: Any) -> str:
    """The word its messages put before what it found none of, when it checks seals."""
    return "verified " if trust.sealer is not None else ""


def _unbelieved(trust: Any) -> str:
    """What was not believed, for a message saying nothing (believable) came: empty when
    nothing was refused."""
    n = sum(trust.refused.values())
    if not n:
        return ""
    reasons = ", ".join(f"{why} {k}" for why, k in sorted(trust.refused.items()))
    hint = ("; is --keys this site's file? a demo's keys are new each run"
            if {"bad_seal", "unknown_role"} & trust.refused.keys() else "")  # fmt: skip
    return f" ({n} answer{'s' if n != 1 else ''} not believed: {reasons}{hint})"


# ----------------------------------------------------------------------------------- router


class RouterComponent:
    """The router process's only component: a liveliness token and a line on stdout."""

    name = "router"

    def __init__(self, bus: Any, settings: ZenohSettings) -> None:
        self.bus, self.settings = bus, settings

    async def startup(self) -> None:
        host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname())
        self.bus.token("router", host or "router")
        where = ", ".join(self.settings.listen) or f"the endpoints of {self.settings.config_file}"
        print(f"cellfleet router: listening on {where} (site {self.settings.site})", flush=True)

    async def run(self) -> None:
        await asyncio.Event().wait()  # until the lifecycle cancels it

    async def shutdown(self) -> None:
        print("cellfleet router: stopped", flush=True)


@_runtime_errors
def cmd_router(args: argparse.Namespace) -> int:
    """A zenoh router (router mode, no plugins) until SIGINT/SIGTERM."""
    from fleet.lifecycle import run_components

    settings = settings_from_args(args)
    if not settings.listen and not settings.config_file:
        settings = settings.with_(listen=(ROUTER_LISTEN,))
    settings = settings.with_(mode="router")
    return run_components(
        settings, lambda bus: [RouterComponent(bus, settings)], grace_s=1.0, name="router"
    )


# ---------------------------------------------------------------------------------- helpers


def _load_file(path: str) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise BadInput(f"FILE: cannot read {path}: {exc.strerror}") from exc
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(text.decode("utf-8"))
        else:
            data = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadInput(
            f"FILE: {path} is not valid {p.suffix.lstrip('.') or 'JSON'}: {exc}"
        ) from exc
    if not isinstance(data, dict):
        raise BadInput(f"FILE: {path} must hold one mission table / object")
    return data


def _robots(text: str) -> list[int]:
    try:
        robots = [int(r) for r in text.replace(" ", "").split(",") if r]
    except ValueError as exc:
        raise BadInput(f"--robots: {text!r} is not a comma-separated list of robot ids") from exc
    if not robots:
        raise BadInput("--robots: give at least one robot id")
    return robots


def mission_body(args: argparse.Namespace) -> dict[str, Any]:
    """The mission JSON object from FILE and/or the flags (flags override the file)."""
    body: dict[str, Any] = _load_file(args.file) if args.file else {}
    if args.circle is not None:
        cx, cy, r, omega = args.circle
        body["trajectory"] = {"kind": "circle", "center": [cx, cy], "radius": r, "omega": omega}
    elif args.line is not None:
        x, y, vx, vy = args.line
        body["trajectory"] = {"kind": "line", "start": [x, y], "velocity": [vx, vy]}
    if args.robots is not None:
        body["robots"] = _robots(args.robots)
    elif "robots" not in body:
        raise BadInput("--robots: which robots? (e.g. --robot 1 or --robots 1,2)")
    if args.id is not None:
        try:
            body["id"] = check_chunk(args.id, "--id")
        except ValueError as exc:
            raise BadInput(str(exc)) from exc
    if args.duration is not None:
        body["duration"] = args.duration
    if args.cam is not None:
        body["cam"] = args.cam
    return body


def _state_line(s: MissionState) -> str:
    robots = ",".join(map(str, s.robots)) or "-"
    text = f"mission {s.id}: {s.status} (robots {robots})"
    return f"{text} — {s.detail}" if s.detail and s.status != "rejected" else text


def _print_state(s: MissionState, as_json: bool) -> None:
    if as_json:
        print(encode(s).decode())
        return
    print(_state_line(s))
    for e in s.errors:
        print(f"  {e.field}: {e.detail} [{e.code}]")


def _one_state(z: zenoh.Session, key: str, timeout: float, trust: Any) -> MissionState | None:
    from fleet.bus import get_sync

    for r in get_sync(z, key, MissionState, timeout=timeout, trust=trust):
        if r.ok and isinstance(r.value, MissionState):
            return r.value
    return None


# ---------------------------------------------------------------------------------- mission


@_runtime_errors
def cmd_submit(args: argparse.Namespace) -> int:
    """Submits a mission with a query on P/missions and prints the resulting state."""
    from fleet.bus import get_sync

    body = mission_body(args)
    settings = _operator_settings(args)
    keys = Keys(settings.site)
    trust = client_trust(args, settings.site)
    with session(settings) as z:
        replies = get_sync(
            z,
            keys.missions(),
            MissionState,
            payload=json.dumps(body).encode(),
            timeout=args.timeout,
            trust=trust,
        )
    # with --keys only the manager's own (sealed) answer is left; a reply error carries no
    # seal, so it never outranks that answer
    state = next((r.value for r in replies if r.ok and isinstance(r.value, MissionState)), None)
    if state is None and trust.sealer is None:
        if replies:
            return _fail(f"bad answer from the mission manager: {replies[0].error}")
        return _fail(
            f"no mission manager answered on {keys.missions()} within "
            f"{args.timeout:g} s (is it running? --connect?)"
        )
    if state is None:
        errors = [r.error for r in replies if r.error is not None]
        told = f"; an unverified reply error: {errors[0]}" if errors else ""
        return _fail(
            f"no verified answer on {keys.missions()} within {args.timeout:g} s"
            f"{_unbelieved(trust)}{told} (is the mission manager running? --connect?)"
        )
    _print_state(state, args.json)
    if state.status == "rejected":
        first = state.errors[0] if state.errors else None
        where = f"{first.field}: {first.detail}" if first else state.detail
        print(f"cellfleet: error: mission rejected: {where}", file=sys.stderr)
        return 2
    return 0


@_runtime_errors
def cmd_cancel(args: argparse.Namespace) -> int:
    """DELETE on P/mission/<id>, then waits for the manager to confirm."""
    from fleet.bus import screened

    try:
        mid = check_chunk(args.id, "ID")
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    settings = _operator_settings(args)
    keys = Keys(settings.site)
    trust = client_trust(args, settings.site)
    with session(settings) as z:
        current = _one_state(z, keys.mission_state(mid), args.timeout, trust)
        if current is None:
            raise BadInput(f"ID: no mission {mid!r} on site {settings.site!r}"
                           f"{_unbelieved(trust)}")  # fmt: skip
        if current.terminal:
            _print_state(current, args.json)
            return 0
        seen: queue.Queue[MissionState] = queue.Queue()

        def on_state(item: Received[Any]) -> None:
            if isinstance(item.value, MissionState):
                seen.put(item.value)

        sub = z.declare_subscriber(keys.mission_state(mid), screened(trust, MissionState, on_state))
        try:
            z.delete(keys.mission(mid))
            deadline = time.monotonic() + args.timeout
            state = None
            while (left := deadline - time.monotonic()) > 0:
                try:
                    state = seen.get(timeout=left)
                except queue.Empty:
                    break
                if state.terminal:
                    break
            if state is None or not state.terminal:  # a missed sample: ask the latched value
                state = _one_state(z, keys.mission_state(mid), 1.0, trust)
        finally:
            sub.undeclare()
    if state is None or not state.terminal:
        return _fail(f"mission {mid}: cancel not confirmed within {args.timeout:g} s")
    _print_state(state, args.json)
    return 0


@_runtime_errors
def cmd_stop(args: argparse.Namespace) -> int:
    """PUT on P/fleet/stop, then waits until no robot on the site is moving under a
    mission (every state ``stopped``, ``idle`` or ``lost``)."""
    from control.messages import FleetStop, RobotState
    from fleet.bus import get_sync

    settings = _operator_settings(args)
    keys = Keys(settings.site)
    trust = client_trust(args, settings.site)
    stop = FleetStop(t=time.time(), reason=args.reason, by=socket.gethostname()[:64])
    with session(settings) as z:
        z.put(keys.fleet_stop(), encode(stop))
        deadline = time.monotonic() + args.timeout
        moving: list[int] = []
        while time.monotonic() < deadline:
            replies = get_sync(z, keys.robot_state("*"), RobotState, timeout=0.5, trust=trust)
            states = [r.value for r in replies if r.ok and isinstance(r.value, RobotState)]
            moving = sorted(s.rid for s in states if s.mode not in ("stopped", "idle", "lost"))
            if states and not moving:
                print(f"stop-all: {len(states)} robots stopped on site {settings.site!r}")
                return 0
            time.sleep(0.1)
    if moving:
        return _fail(f"stop-all sent, but robots {moving} still report moving")
    return _fail(f"stop-all sent; no controller's {_verified(trust)}state within "
                 f"{args.timeout:g} s{_unbelieved(trust)}")  # fmt: skip


@_runtime_errors
def cmd_list(args: argparse.Namespace) -> int:
    """Every mission whose state the manager keeps (a get on P/mission/*/state)."""
    from fleet.bus import get_sync

    settings = _operator_settings(args)
    keys = Keys(settings.site)
    trust = client_trust(args, settings.site)
    with session(settings) as z:
        replies = get_sync(z, keys.mission_state("*"), MissionState, timeout=args.timeout,
                           trust=trust)  # fmt: skip
    states = sorted(
        (r.value for r in replies if r.ok and isinstance(r.value, MissionState)),
        key=lambda s: (s.t_submit or 0.0, s.id),
    )
    if args.json:
        print(encode(states).decode())
        return 0
    if not states:
        print(f"no missions on site {settings.site!r}")
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"missions — site {settings.site}")
    for col in ("id", "status", "robots", "started", "ended", "detail"):
        table.add_column(col)
    for s in states:
        table.add_row(
            s.id,
            s.status,
            ",".join(map(str, s.robots)),
            _clock(s.t_start),
            _clock(s.t_end),
            s.detail,
        )
    Console(width=max(100, _term_width())).print(table)
    return 0


def _clock(t: float | None) -> str:
    return "-" if t is None else time.strftime("%H:%M:%S", time.localtime(t))


def _term_width() -> int:
    import shutil

    return shutil.get_terminal_size((120, 24)).columns


# ----------------------------------------------------------------------------------- status


def _fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def fleet_table(fs: FleetState, site: str) -> Any:
    """A rich table of one FleetState (also used by --watch)."""
    from rich.table import Table

    table = Table(title=f"fleet — site {site}", caption=_missions_caption(fs))
    for col in (
        "robot",
        "mode",
        "mission",
        "err px",
        "x_d",
        "y_d",
        "Ĵv",
        "Ĵw",
        "uL",
        "uR",
        "pose age ms",
        "latency ms",
    ):
        table.add_column(col, justify="right" if col not in ("mode", "mission") else "left")
    for rid, s in sorted(fs.robots.items()):
        mode = f"{s.mode} (stale)" if rid in fs.stale else s.mode
        done = " ✓" if s.mission_done else ""
        table.add_row(
            str(rid),
            mode,
            (s.mission_id or "-") + done,
            _fmt(s.err_px),
            _fmt(s.x_d),
            _fmt(s.y_d),
            _fmt(s.jv, ".2f"),
            _fmt(s.jw, ".2f"),
            _fmt(s.u_left, ".2f"),
            _fmt(s.u_right, ".2f"),
            _fmt(s.pose_age_ms, ".0f"),
            _fmt(s.latency_ms, ".0f"),
        )
    for rid in fs.stale:
        if rid not in fs.robots:
            table.add_row(str(rid), "no state", *["-"] * 10)
    return table


def _missions_caption(fs: FleetState) -> str:
    if not fs.missions:
        return "no open missions"
    return "open missions: " + ", ".join(f"{m.id} {m.status}" for m in fs.missions)


@_runtime_errors
def cmd_status(args: argparse.Namespace) -> int:
    """The fleet state (latched P/fleet/state) as a table; --watch follows it."""
    from rich.console import Console

    from fleet.bus import get_sync, screened

    settings = _operator_settings(args)
    if args.duration is not None:
        _seconds(args.duration, "--duration")
    keys = Keys(settings.site)
    trust = client_trust(args, settings.site)
    console = Console(width=max(110, _term_width()))
    with session(settings) as z:
        answers = get_sync(z, keys.fleet_state(), FleetState, timeout=args.timeout, trust=trust)
        replies = [r for r in answers if r.ok]
        if not args.watch:
            if not replies:
                return _fail(
                    f"no {_verified(trust)}fleet state on {keys.fleet_state()}"
                    f"{_unbelieved(trust)} (is the mission manager running? --connect?)"
                )
            fs = replies[0].value
            if args.json:
                print(encode(fs).decode())
            else:
                console.print(fleet_table(fs, settings.site))
            return 0
        from rich.live import Live

        updates: queue.Queue[FleetState] = queue.Queue(maxsize=16)
        for r in replies:
            updates.put(r.value)

        def on_sample(item: Received[Any]) -> None:
            if isinstance(item.value, FleetState):
                with contextlib.suppress(queue.Full):  # display behind: a newer one follows
                    updates.put_nowait(item.value)

        sub = z.declare_subscriber(keys.fleet_state(), screened(trust, FleetState, on_sample))
        end = None if args.duration is None else time.monotonic() + args.duration
        shown = 0
        try:
            with Live(console=console, auto_refresh=False) as live:
                while end is None or time.monotonic() < end:
                    left = 0.5 if end is None else max(0.0, min(0.5, end - time.monotonic()))
                    try:
                        fs = updates.get(timeout=left)
                    except queue.Empty:
                        continue
                    while not updates.empty():  # latest wins
                        fs = updates.get_nowait()
                    live.update(fleet_table(fs, settings.site), refresh=True)
                    shown += 1
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
        if shown == 0:
            return _fail(f"no {_verified(trust)}fleet state on {keys.fleet_state()}"
                         f"{_unbelieved(trust)}")  # fmt: skip
        return 0


# --------------------------------------------------------------------------------- register


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``router``, ``mission`` and ``status`` to the ``cellfleet`` parser."""
    p = subparsers.add_parser(
        "router",
        help="run a zenoh router for multi-host labs",
        description="Run a zenoh router (router mode, no plugins) until SIGINT/SIGTERM. "
        f"Listens on {ROUTER_LISTEN} unless --listen or --zenoh-config says otherwise.",
    )
    add_zenoh_args(p, mode="router")
    p.set_defaults(func=cmd_router)

    m = subparsers.add_parser(
        "mission",
        help="submit, cancel and list missions",
        description="Operator commands for missions, over zenoh.",
    )
    actions = m.add_subparsers(dest="mission_action", metavar="ACTION", required=True)

    s = actions.add_parser(
        "submit",
        help="submit a mission and print its state",
        description="Submit a mission (a JSON or TOML file, or --circle / --line) with a "
        "query on cellfleet/<site>/missions; prints the resulting state. Exit 2 if rejected.",
    )
    what = s.add_mutually_exclusive_group(required=True)
    what.add_argument("file", nargs="?", metavar="FILE", help="mission file (.json or .toml)")
    what.add_argument(
        "--circle",
        nargs=4,
        type=float,
        metavar=("CX", "CY", "R", "OMEGA"),
        help="circle trajectory: centre px, radius px, rad/s",
    )
    what.add_argument(
        "--line",
        nargs=4,
        type=float,
        metavar=("X", "Y", "VX", "VY"),
        help="line trajectory: start px, velocity px/s",
    )
    s.add_argument(
        "--robot",
        "--robots",
        dest="robots",
        metavar="IDS",
        help="robot id(s), e.g. 1 or 1,2 (overrides the file)",
    )
    s.add_argument("--id", help="mission id (default: the file's, or one chosen by the manager)")
    s.add_argument("--duration", type=float, metavar="S", help="complete after S seconds")
    s.add_argument("--cam", help="camera whose pixels the mission is in (default cam0)")
    _common(s)
    s.set_defaults(func=cmd_submit)

    c = actions.add_parser(
        "cancel",
        help="cancel a mission",
        description="Cancel a queued or underway mission (DELETE on "
        "cellfleet/<site>/mission/ID) and wait for the confirmation.",
    )
    c.add_argument("id", metavar="ID")
    _common(c)
    c.set_defaults(func=cmd_cancel)

    ls = actions.add_parser(
        "list",
        help="list missions",
        description="List every mission the manager keeps a state for.",
    )
    _common(ls)
    ls.set_defaults(func=cmd_list)

    sp = subparsers.add_parser(
        "stop",
        help="stop every robot (stop-all)",
        description="Stop the whole fleet: a PUT on cellfleet/<site>/fleet/stop. Every open "
        "mission is canceled, every controller stops its robots (they stay stopped until a "
        "new mission) and every radio puts stop-all on the air. Waits until no robot reports "
        "moving; exit 1 if that is not confirmed within --timeout.",
    )
    sp.add_argument("--reason", default="", help="why (shown in the canceled missions)")
    _common(sp)
    sp.set_defaults(func=cmd_stop)

    st = subparsers.add_parser(
        "status",
        help="show the fleet state",
        description="Show every robot's state (cellfleet/<site>/fleet/"
        "state) as a table; --watch follows it until Ctrl-C.",
    )
    st.add_argument("--watch", action="store_true", help="refresh on every update")
    st.add_argument("--duration", type=float, metavar="S", help="with --watch: stop after S s")
    _common(st)
    st.set_defaults(func=cmd_status)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="how long to wait for answers (default 3 s)",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    add_zenoh_args(p, mode="client", keys=True)

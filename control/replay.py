"""A controller's inputs and outputs as a log, and the replay that checks it.

Every call into :class:`~control.fleet_core.FleetCore` a driver makes (assignments,
obstacles, frame steps, watchdog checks, stop-all) is one event, with the outputs the core
gave. Fed back through a fresh core, the same events must give the same commands: the way
openpilot's process replay keeps its daemons honest. Events are msgspec structs, so a log is
JSON lines that any tool can read; writing them to a file is the driver's business.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import asdict

import msgspec

from control.fleet_core import CoreSettings, FleetCore, Output, ReceivedPose, RobotSetup
from control.messages import Assignment, Obstacle, Pose, RobotState, WheelCommand
from control.params import ControllerParams

Gains2 = tuple[tuple[float, float], tuple[float, float]]


class _Event(msgspec.Struct, tag_field="kind", forbid_unknown_fields=True, frozen=True):
    pass


class Setup(_Event, tag="setup"):
    """How the core was built: enough to build it again."""

    robots: list[tuple[int, float | None, float | None]]  # rid, jv0, jw0
    params: ControllerParams
    settings: dict[str, float]
    measurement_gains: Gains2 | None = None


class Assign(_Event, tag="assign"):
    rid: int
    assignment: Assignment | None


class Obstacles(_Event, tag="obstacles"):
    obstacles: list[Obstacle]


class LoggedPose(msgspec.Struct, array_like=True, frozen=True):
    pose: Pose
    t_recv: float


class Step(_Event, tag="step"):
    """A frame step (``update``), a ``watchdog`` check, a ``stop_all`` or an operator's
    ``halt``, with its outputs."""

    call: str  # "update" | "watchdog" | "stop_all" | "halt"
    now: float
    seq: int = 0
    poses: list[LoggedPose] = []
    commands: list[WheelCommand] = []
    states: list[RobotState] = []


Event = Setup | Assign | Obstacles | Step
_encoder = msgspec.json.Encoder()
_decoder = msgspec.json.Decoder(Event)


def setup_event(
    robots: Iterable[RobotSetup],
    params: ControllerParams,
    settings: CoreSettings,
    measurement_gains: Gains2 | None,
) -> Setup:
    return Setup(
        robots=[(r.rid, r.jv0, r.jw0) for r in robots],
        params=params,
        settings=asdict(settings),
        measurement_gains=measurement_gains,
    )


def step_event(call: str, now: float, out: Output, poses=None, seq: int = 0) -> Step:
    logged = [LoggedPose(rp.pose, rp.t_recv) for rp in (poses or {}).values()]
    return Step(call, now, seq, logged, out.commands, out.states)


def encode_event(event: Event) -> bytes:
    """One JSON line (floats round-trip exactly)."""
    return _encoder.encode(event) + b"\n"


def read_events(lines: Iterable[bytes | str]) -> Iterator[Event]:
    for line in lines:
        if line.strip():
            yield _decoder.decode(line)


def build_core(setup: Setup) -> FleetCore:
    robots = [RobotSetup(rid, jv0, jw0) for rid, jv0, jw0 in setup.robots]
    return FleetCore(
        robots,
        setup.params,
        measurement_gains=setup.measurement_gains,
        settings=CoreSettings(**setup.settings),
    )


def replay(events: Iterable[Event]) -> Iterator[tuple[Step, Output]]:
    """Feeds a log through a fresh core; yields each logged step with what the core gives now."""
    core: FleetCore | None = None
    for ev in events:
        match ev:
            case Setup():
                core = build_core(ev)
            case Assign() if core is not None:
                core.set_assignment(ev.rid, ev.assignment)
            case Obstacles() if core is not None:
                core.set_obstacles(ev.obstacles)
            case Step() if core is not None:
                poses = {lp.pose.rid: ReceivedPose(lp.pose, lp.t_recv) for lp in ev.poses}
                if ev.call == "update":
                    out = core.update(poses, ev.seq, ev.now)
                elif ev.call == "watchdog":
                    out = core.watchdog(poses, ev.now)
                elif ev.call == "halt":
                    out = core.halt(ev.now)
                else:
                    out = core.stop_all(ev.now)
                yield ev, out
            case _:
                raise ValueError("replay: the log does not start with a setup event")


def command_difference(logged: Iterable[WheelCommand], replayed: Iterable[WheelCommand]) -> float:
    """Largest wheel difference between two command lists (inf if they differ in robots)."""
    a, b = list(logged), list(replayed)
    if [c.rid for c in a] != [c.rid for c in b]:
        return float("inf")
    return max(
        (
            max(abs(x.u_left - y.u_left), abs(x.u_right - y.u_right))
            for x, y in zip(a, b, strict=True)
        ),
        default=0.0,
    )

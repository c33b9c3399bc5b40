"""Which frame goes on the radio next, a pure core (no I/O, no clock: ``now`` is an argument).

Why this shape: one serial radio is shared by up to 16 robots, so the link is the scarce
resource. Every configured robot gets exactly one frame per period (its latest command, or a
``stop``), in round-robin slots spread evenly over the period: the load is constant, known at
start (and checked against the baud rate then), and no robot can starve another. Safety is
decided here too: a command older than its ttl, a non-finite or malformed command, an unknown
state, all become ``stop`` on the wire.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import msgspec

from common.errors import BadInput
from radio.codec import (
    MAX_ADDRESS,
    PWM_MAX,
    DownFrame,
    Fleet,
    FrameError,
    FrameType,
    Stop,
    StopAll,
    Wheels,
    pwm_from_u,
    wire_size,
)

BITS_PER_BYTE = 10
"""8N1 serial: a start bit, 8 data bits, a stop bit per byte."""

ADDRESSES_PER_RADIO = MAX_ADDRESS + 1


class ConfigError(BadInput):
    """A radio configuration that cannot work; ``field`` names the setting to change."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class CapacityError(ConfigError):
    """The baud rate cannot carry robots x rate x frame size."""


class CommandError(ValueError):
    """A wheel command that cannot be used; ``field`` names the offending field."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True, slots=True)
class LinkBudget:
    """The load a configuration puts on the radio, in bits per second of 8N1 serial."""

    robots: int
    rate_hz: float
    baud: int
    frame_bytes: int
    bits_per_s: float
    utilisation: float
    step_bytes: int = 0  # bytes of one control step: one fleet frame, or one wheels per robot
    wire_floor_s: float = 0.0  # the time those bytes need at this baud


def step_bytes(robots: int, *, fleet_frames: bool) -> int:
    """Bytes on the wire for one command to each of ``robots`` robots: one ``fleet`` frame
    (a batch of one is a plain ``wheels``), or one ``wheels`` frame per robot."""
    if fleet_frames and robots >= 2:
        return wire_size(FrameType.FLEET, robots)
    return robots * wire_size(FrameType.WHEELS)


def link_budget(
    robots: int,
    rate_hz: float,
    baud: int,
    *,
    reply_every: int = 0,
    half_duplex: bool = False,
    fleet_frames: bool = False,
) -> LinkBudget:
    """Downlink load of ``robots`` wheel frames at ``rate_hz`` each (plus replies if the radio
    is half duplex and robots are polled every ``reply_every`` frames).

    The same bound holds with fleet frames: a robot's frame credit pays for its slot, so it
    still gets at most ``rate_hz`` frames per second on average, and a fleet frame of k >= 2 slots
    (11 + 4k B) is never longer than the k wheels frames it replaces (11k B)."""
    frame = wire_size(FrameType.WHEELS)
    bits = robots * rate_hz * frame * BITS_PER_BYTE
    if half_duplex and reply_every > 0:
        bits += robots * rate_hz / reply_every * wire_size(FrameType.TELEMETRY) * BITS_PER_BYTE
    step = step_bytes(robots, fleet_frames=fleet_frames)
    floor = step * BITS_PER_BYTE / baud
    return LinkBudget(robots, rate_hz, baud, frame, bits, bits / baud, step, floor)


def check_capacity(
    robots: int,
    rate_hz: float,
    baud: int,
    *,
    max_utilisation: float = 0.9,
    reply_every: int = 0,
    half_duplex: bool = False,
    fleet_frames: bool = False,
) -> LinkBudget:
    """The budget of a valid configuration; raises ConfigError / CapacityError naming the field.

    ``max_utilisation`` keeps headroom for stop-all bursts, resync bytes and clock drift of
    cheap UARTs; 16 robots x 50 Hz x 11 B x 10 bit = 88 kbit/s is 76 % of 115200 baud.
    """
    if not isinstance(baud, int) or isinstance(baud, bool) or baud <= 0:
        raise ConfigError("baud", f"must be a positive integer, got {baud!r}")
    if not _is_number(rate_hz) or not math.isfinite(rate_hz) or rate_hz <= 0:
        raise ConfigError("rate_hz", f"must be a positive finite number, got {rate_hz!r}")
    if not 1 <= robots <= ADDRESSES_PER_RADIO:
        raise ConfigError("addresses", f"{robots} robots; a radio serves 1..16")
    if not _is_number(max_utilisation) or not 0 < max_utilisation <= 1:
        raise ConfigError("max_utilisation", f"must be in (0, 1], got {max_utilisation!r}")
    if not isinstance(reply_every, int) or reply_every < 0:
        raise ConfigError("reply_every", f"must be an integer >= 0, got {reply_every!r}")
    budget = link_budget(
        robots, rate_hz, baud, reply_every=reply_every, half_duplex=half_duplex,
        fleet_frames=fleet_frames,
    )  # fmt: skip
    if budget.utilisation > max_utilisation:
        fit = max_utilisation * baud / (budget.bits_per_s / rate_hz)
        raise CapacityError(
            "baud",
            f"{baud} baud cannot carry {robots} robots x {rate_hz:g} Hz x {budget.frame_bytes} B"
            f" ({budget.bits_per_s:.0f} bit/s = {budget.utilisation:.0%} of the link, limit"
            f" {max_utilisation:.0%}); lower rate_hz to {fit:.1f} or raise baud",
        )
    return budget


def validate_addresses(addresses: Mapping[int, int]) -> dict[int, int]:
    """rid -> 4-bit radio address, checked: at most 16 robots, addresses 0..15, no sharing."""
    if not isinstance(addresses, Mapping) or not addresses:
        raise ConfigError("addresses", "must map at least one robot id to a radio address")
    out: dict[int, int] = {}
    seen: dict[int, int] = {}
    for rid, addr in addresses.items():
        if not isinstance(rid, int) or isinstance(rid, bool):
            raise ConfigError("addresses", f"robot id {rid!r} is not an integer")
        if not isinstance(addr, int) or isinstance(addr, bool) or not 0 <= addr <= MAX_ADDRESS:
            raise ConfigError(f"addresses.{rid}", f"address {addr!r} is not 0..{MAX_ADDRESS}")
        if addr in seen:
            raise ConfigError(f"addresses.{rid}", f"address {addr} already used by {seen[addr]}")
        seen[addr] = rid
        out[rid] = addr
    return out


def assign_addresses(
    rids: Iterable[int], per_radio: int = ADDRESSES_PER_RADIO
) -> list[dict[int, int]]:
    """Splits a fleet over radios: sorted rids, 16 per radio, addresses 0.. on each radio.

    A fleet larger than 16 runs one gateway per radio, each with one of these maps.
    """
    if not 1 <= per_radio <= ADDRESSES_PER_RADIO:
        raise ConfigError("per_radio", f"must be 1..{ADDRESSES_PER_RADIO}, got {per_radio}")
    ordered = sorted(set(rids))
    return [
        {rid: i for i, rid in enumerate(ordered[k : k + per_radio])}
        for k in range(0, len(ordered), per_radio)
    ]


def _is_number(value: Any) -> bool:
    kind = type(value)  # the common cases first: a plain float or int
    return kind is float or kind is int or (isinstance(value, int | float) and kind is not bool)


class Command(msgspec.Struct, frozen=True, gc=False):
    """A validated wheel command (docs/ZENOH_API.md WheelCommand), u already finite and in
    [-1, 1]. A frozen struct, not a frozen dataclass: built for every command a radio
    takes, and a frozen dataclass's __init__ costs ~1 us against ~0.1."""

    rid: int
    seq: int
    t: float
    t_frame: float
    u_left: float
    u_right: float
    ttl_ms: float


_FIELDS = ("rid", "seq", "t", "t_frame", "u_left", "u_right", "ttl_ms")
_ATTRIBUTES = operator.attrgetter(*_FIELDS)


def _get(obj: Any, name: str) -> Any:
    if isinstance(obj, Mapping):
        if name not in obj:
            raise CommandError(name, "missing")
        return obj[name]
    try:
        return getattr(obj, name)
    except AttributeError:
        raise CommandError(name, "missing") from None


def _values(obj: Any) -> tuple[Any, ...]:
    """The command's fields in ``_FIELDS`` order (one C-level getter for an object)."""
    if isinstance(obj, Mapping):
        return tuple(_get(obj, name) for name in _FIELDS)
    try:
        return _ATTRIBUTES(obj)
    except AttributeError:
        for name in _FIELDS:  # which one: CommandError names the first missing field
            _get(obj, name)
        raise


def command_rid(obj: Any) -> int | None:
    """The robot id of a command if it has a usable one (to stop that robot on bad input)."""
    try:
        rid = _get(obj, "rid")
    except CommandError:
        return None
    return rid if isinstance(rid, int) and not isinstance(rid, bool) else None


def parse_command(obj: Any) -> tuple[Command, bool]:
    """Any object with the WheelCommand attributes, or a dict -> (Command, u_was_finite).

    Raises CommandError naming the field for a missing or mistyped field. A non-finite u is
    not an error of the message shape: it comes back as u = 0 with ``False``, so the caller
    stops the robot and counts it, and the number never reaches the wire.
    """
    values = _values(obj)
    rid, seq, t, t_frame, u_left, u_right, ttl_ms = values
    if not (type(rid) is int and type(seq) is int and seq >= 0 and type(t) is float
            and type(t_frame) is float and type(u_left) is float and type(u_right) is float
            and type(ttl_ms) is float):  # fmt: skip
        t, t_frame, u_left, u_right, ttl_ms = _checked_numbers(values)  # (raises on bad ones)
    if not -math.inf < t < math.inf:
        raise CommandError("t", f"not finite ({t!r})")
    if not 0.0 < ttl_ms < math.inf:
        raise CommandError("ttl_ms", f"must be a positive finite number, got {ttl_ms!r}")
    finite = -math.inf < u_left < math.inf and -math.inf < u_right < math.inf
    if not finite:
        u_left = u_right = 0.0
    command = Command(
        rid,
        seq,
        t,
        t_frame,
        max(-1.0, min(1.0, u_left)),
        max(-1.0, min(1.0, u_right)),
        ttl_ms,
    )
    return command, finite


def _checked_numbers(values: tuple[Any, ...]) -> tuple[float, float, float, float, float]:
    """``parse_command``'s slow path (a field not a plain int or float): every field's type
    checked, CommandError naming the first wrong one; the numbers as floats."""
    rid, seq, *numbers = values
    if not isinstance(rid, int) or isinstance(rid, bool):
        raise CommandError("rid", f"must be an integer, got {rid!r}")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise CommandError("seq", f"must be an integer >= 0, got {seq!r}")
    for name, value in zip(_FIELDS[2:], numbers, strict=True):
        if not _is_number(value):
            raise CommandError(name, f"must be a number, got {value!r}")
    t, t_frame, u_left, u_right, ttl_ms = map(float, numbers)
    return t, t_frame, u_left, u_right, ttl_ms


@dataclass(slots=True)
class _Robot:
    rid: int
    addr: int
    command: Command | None = None  # None: stopped (never commanded, or told to stop)
    received: float = -math.inf
    last_key: tuple[float, int] | None = None  # (t, seq) of the newest command seen
    driving: bool = False  # the last frame sent was wheels
    seq: int = 0  # link sequence of the next frame to this address
    frames: int = 0
    wheels_frames: int = 0
    stop_frames: int = 0
    ttl_stops: int = 0
    last_stop_reason: str = "idle"  # why the robot is being sent stop
    fresh: bool = False  # a command arrived that no frame has carried yet
    last_sent: float = -math.inf
    credit: float = 1.0  # frames this robot may send now (token bucket)
    credit_t: float | None = None
    early_frames: int = 0  # frames sent on arrival, ahead of the robot's slot
    fleet_frames: int = 0  # slots this robot had in fleet frames
    fresh_at: float = -math.inf  # arrival of the command no frame has carried yet
    left_out: bool = False  # its step went without it (no credit): it goes alone, at credit


class Scheduler:
    """Latest command per robot, one frame per robot per period, round robin, ttl -> stop.

    ``submit(cmd, now)`` stores a robot's command; ``due(now)`` returns the frames whose slots
    have come; ``next_due()`` is when to call again. Slot k of a period goes to robot k of the
    rid-sorted list, so the order is stable and every robot waits the same time.

    A fresh command does not wait for its robot's slot: it goes out at once, provided the
    robot has frame credit: a token bucket filled at ``rate_hz`` and holding at most
    ``burst`` frames, so a frame that went out late does not delay the next one, and no robot
    ever gets more than ``rate_hz`` frames per second on average. A slot is used only by
    a robot that has had no frame for ``keepalive_periods``: with commands at the configured
    rate every frame is a fresh command sent on arrival; without, each robot hears its last
    command (or stop) every other period. ``rate_hz`` is thus the most frames per robot per
    second, the figure the capacity check uses. Each robot still gets about one frame
    per period (the load the capacity check assumed), but a command that answers a camera
    frame reaches the air with no scheduling delay.

    With ``batch_s`` (fleet frames) the wheel commands of one control step — the same
    ``t_frame`` — go out together as one ``fleet`` frame: as soon as every robot that is being
    driven has its command for that frame, or ``batch_s`` after the first of them arrived,
    whichever comes first (a batch of one goes as ``wheels``). Keying on ``t_frame`` works
    whether a controller publishes the fleet's commands together or one by one. Stops and
    stop-all stay per-robot frames, and so does a keep-alive, unless several fall due in one
    call (after a stall): those go as one fleet frame rather than a burst of wheels frames
    queued ahead of the next step.
    """

    burst = 2.0  # frames of credit a robot may save up (token bucket depth)
    # A robot silent this many periods gets a keep-alive (its latest command again, or stop)
    # at its slot; more than one, so a keep-alive never races a command that is just due.
    keepalive_periods = 1.5

    def __init__(
        self,
        addresses: Mapping[int, int],
        rate_hz: float,
        *,
        max_ttl_ms: float = 1000.0,
        reply_every: int = 0,
        batch_s: float | None = None,
    ) -> None:
        self.addresses = validate_addresses(addresses)
        if batch_s is not None and (not _is_number(batch_s) or not 0 <= batch_s <= 0.05):
            raise ConfigError("batch_ms", f"must be 0..50 ms, got {batch_s!r} s")
        self.batch_s = batch_s
        # Credit a fresh command needs. With fleet frames it may borrow one frame, as a
        # keep-alive may: a keep-alive sent during a stall must not hold the step that ends
        # the stall for a credit period. The average stays rate_hz frames per robot.
        self._need = 1.0 if batch_s is None else 0.0
        if not _is_number(rate_hz) or not math.isfinite(rate_hz) or rate_hz <= 0:
            raise ConfigError("rate_hz", f"must be a positive finite number, got {rate_hz!r}")
        if not _is_number(max_ttl_ms) or not math.isfinite(max_ttl_ms) or max_ttl_ms <= 0:
            raise ConfigError("max_ttl_ms", f"must be a positive number, got {max_ttl_ms!r}")
        if not isinstance(reply_every, int) or reply_every < 0:
            raise ConfigError("reply_every", f"must be an integer >= 0, got {reply_every!r}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.max_ttl_ms = float(max_ttl_ms)
        self.reply_every = reply_every
        self._robots = {rid: _Robot(rid, addr) for rid, addr in sorted(self.addresses.items())}
        self._order = list(self._robots.values())
        self.slot = self.period / len(self._order)
        self._cursor = 0
        self._next: float | None = None
        self._broadcast_seq = 0
        # Counters (the gateway publishes them on P/radio/<radio>/state).
        self.accepted = 0
        self.nonfinite = 0
        self.rejected = 0
        self.unknown_rid = 0
        self.out_of_order = 0
        self.ttl_clamped = 0
        self.slots_skipped = 0
        self.last_reject: str | None = None
        # Capture times (t_frame) of the commands that went out on arrival since the caller
        # last cleared this list: the gateway turns them into capture -> bytes latencies.
        self.fresh_t_frames: list[float] = []
        # (index in the list due() returned, rid, command, its arrival) of each command that
        # went out, since the caller last cleared it: the gateway stamps its time on the air.
        self.fresh_sent: list[tuple[int, int, Command, float]] = []
        self.fleet_frames = 0
        self.fleet_slots = 0
        self.steps_complete = 0  # batches sent because every driven robot's command was in
        self.steps_timed_out = 0  # batches sent after waiting batch_s
        self.keepalive_fleet_frames = 0  # keep-alives due together, sent as one fleet frame

    # -- input --------------------------------------------------------------------------
    def submit(self, obj: Any, now: float) -> str:
        """Stores a command; returns what happened: accepted | nonfinite | rejected | unknown |
        out_of_order. Never raises: bad input is counted, and doubt stops the robot."""
        try:
            command, finite = parse_command(obj)
        except CommandError as exc:
            self.rejected += 1
            self.last_reject = str(exc)
            rid = command_rid(obj)
            if rid in self._robots:
                self._stop(self._robots[rid], now, f"rejected: {exc}")
            return "rejected"
        robot = self._robots.get(command.rid)
        if robot is None:
            self.unknown_rid += 1
            self.last_reject = f"rid: {command.rid} is not on this radio"
            return "unknown"
        key = (command.t, command.seq)
        if robot.last_key is not None and key <= robot.last_key:
            self.out_of_order += 1
            return "out_of_order"
        robot.last_key = key
        if not finite:
            self.nonfinite += 1
            self.last_reject = f"u: non-finite command for robot {command.rid}"
            self._stop(robot, now, "nonfinite")
            return "nonfinite"
        if command.ttl_ms > self.max_ttl_ms:
            self.ttl_clamped += 1
        robot.command = command
        robot.received = now
        robot.fresh = True
        robot.fresh_at = now
        robot.left_out = False
        self.accepted += 1
        return "accepted"

    def stop_all(self, repeats: int = 1) -> list[StopAll]:
        """Forgets every command (each robot gets ``stop`` from now on) and returns ``repeats``
        stop-all frames to send at once, ahead of the round robin."""
        for robot in self._order:
            self._stop(robot, -math.inf, "stop-all")
        frames = []
        for _ in range(max(1, repeats)):
            frames.append(StopAll(self._broadcast_seq))
            self._broadcast_seq = (self._broadcast_seq + 1) & 0xFF
        return frames

    def _stop(self, robot: _Robot, now: float, reason: str) -> None:
        robot.command = None
        robot.received = now
        robot.last_stop_reason = reason
        robot.fresh = reason != "stop-all"  # a stop goes out at once; stop-all already did
        robot.fresh_at = now

    # -- output -------------------------------------------------------------------------
    def next_due(self) -> float:
        """Time of the next frame to send: an early frame, or the next slot whose robot still
        needs its keep-alive (slots already served by early frames are not woken for);
        ``-inf`` before the first ``due``."""
        if self._next is None:
            return -math.inf
        when = self._next
        k = self._cursor
        for _ in range(len(self._order)):
            if when - self._order[k].last_sent >= self.keepalive_periods * self.period:
                break
            when += self.slot
            k = (k + 1) % len(self._order)
        early = [self._fresh_time(r) for r in self._order if r.fresh]
        expiry = [r.received + self._ttl_s(r.command) for r in self._order if r.command]
        return min([when, *early, *expiry])

    def due(self, now: float) -> list[DownFrame]:
        """Frames of fresh commands, then of the slots that have come by ``now``, at most one
        round: after a stall the schedule restarts from ``now`` instead of bursting old slots
        (counted as skipped)."""
        if self._next is None:
            self._next = now
        keep = self.keepalive_periods * self.period  # a keep-alive only for silent robots
        frames: list[DownFrame] = []
        for robot in self._order:
            if robot.command is not None and self._stale(robot, robot.command, now):
                robot.ttl_stops += 1
                self._stop(robot, now, "ttl")  # a stale command: stop goes out at once
            if robot.fresh and self._refill(robot, now) >= self._need - 1e-9:
                if self._batched(robot):
                    continue  # goes in a fleet frame, below
                robot.early_frames += 1
                if robot.command is not None:
                    self.fresh_t_frames.append(robot.command.t_frame)
                    self.fresh_sent.append((len(frames), robot.rid, robot.command, robot.received))
                frames.append(self._frame_for(robot, now))
        if self.batch_s is not None:
            self._flush_batches(now, frames)
        budget = len(self._order)
        keepalive: list[tuple[_Robot, Command]] = []  # driven robots, with fleet frames
        while self._next <= now and budget > 0:
            budget -= 1
            robot = self._order[self._cursor]
            self._cursor = (self._cursor + 1) % len(self._order)
            self._next += self.slot
            if now - robot.last_sent < keep or (robot.fresh and self._batched(robot)):
                continue  # an early frame already served this period, or a batch will
            command = robot.command
            live = command is not None and not self._stale(robot, command, now)
            if self.batch_s is not None and live:
                keepalive.append((robot, command))  # type: ignore[arg-type]
                continue
            frames.append(self._frame_for(robot, now))
        if len(keepalive) == 1:
            frames.append(self._frame_for(keepalive[0][0], now))
        elif keepalive:  # after a stall: one frame, not a burst of wheels ahead of the next step
            self.keepalive_fleet_frames += 1
            frames.append(self._fleet_frame(keepalive, now, len(frames), fresh=False))
        if self._next <= now:
            self.slots_skipped += math.floor((now - self._next) / self.slot) + 1
            self._next = now + self.slot
        return frames

    # -- fleet frames -------------------------------------------------------------------
    def _batched(self, robot: _Robot) -> bool:
        """A fresh wheel command that waits for the rest of its control step."""
        return self.batch_s is not None and robot.command is not None and not robot.left_out

    def pending(self) -> bool:
        """Commands are waiting for the rest of their control step (the caller should wake
        up at ``next_due()``)."""
        return any(r.fresh and self._batched(r) for r in self._order)

    def batch_deadline(self) -> float | None:
        """When the earliest waiting command must go (its batch bound, or its credit if
        later); None when no command waits for its step."""
        times = [self._fresh_time(r) for r in self._order if r.fresh and self._batched(r)]
        return min(times) if times else None

    def _flush_batches(self, now: float, frames: list[DownFrame]) -> None:
        """Groups the fresh wheel commands by ``t_frame``; sends a group that is complete
        (every robot being driven has its command for that frame, sent or waiting) or whose
        first command has waited ``batch_s``. Built per call: nothing is kept between calls."""
        groups: dict[float, list[tuple[_Robot, Command]]] = {}
        for robot in self._order:
            if robot.fresh and robot.command is not None and not robot.left_out:
                groups.setdefault(robot.command.t_frame, []).append((robot, robot.command))
        if not groups:
            return
        driving = 0
        step: dict[float, int] = {}  # t_frame -> robots whose current command answers it
        for robot in self._order:
            if robot.command is not None:
                driving += 1
                step[robot.command.t_frame] = step.get(robot.command.t_frame, 0) + 1
        window = self.batch_s or 0.0
        for t_frame, members in groups.items():
            complete = step[t_frame] == driving
            waited = now - min(r.fresh_at for r, _ in members) >= window - 1e-9
            if not (complete or waited):
                continue
            ready = [(r, c) for r, c in members if self._refill(r, now) >= self._need - 1e-9]
            for robot, _ in members:
                robot.left_out = True  # those without credit: alone, when it comes
            if not ready:
                continue
            if complete:
                self.steps_complete += 1
            else:
                self.steps_timed_out += 1
            if len(ready) == 1:
                robot, command = ready[0]
                robot.early_frames += 1
                self.fresh_t_frames.append(command.t_frame)
                self.fresh_sent.append((len(frames), robot.rid, command, robot.received))
                frames.append(self._frame_for(robot, now))
            elif ready:
                frames.append(self._fleet_frame(ready, now, len(frames)))

    def _fleet_frame(
        self, ready: list[tuple[_Robot, Command]], now: float, index: int, *, fresh: bool = True
    ) -> Fleet:
        """One fleet frame for ``ready``; each robot's slot is paid with its frame credit
        (a keep-alive, ``fresh=False``, may borrow). Its ttl is the shortest time any of the
        commands has left."""
        ttl_ms = math.inf
        wheels = []
        max_ttl_ms = self.max_ttl_ms
        for robot, command in ready:
            # _ttl_s(command), and pwm_from_u of a u that parse_command made finite and
            # within [-1, 1], written out: this runs for every robot of every step
            left_s = min(command.ttl_ms, max_ttl_ms) / 1000.0 - (now - robot.received)
            ttl_ms = min(ttl_ms, left_s * 1000.0)
            wheels.append((robot.addr, round(command.u_left * PWM_MAX),
                           round(command.u_right * PWM_MAX)))  # fmt: skip
            self._refill(robot, now)
            robot.credit -= 1.0
            robot.fresh = False
            robot.last_sent = now
            robot.driving = True
            robot.frames += 1
            robot.wheels_frames += 1
            robot.fleet_frames += 1
            if fresh:
                robot.early_frames += 1
                self.fresh_t_frames.append(command.t_frame)
                self.fresh_sent.append((index, robot.rid, command, robot.received))
        seq = self._broadcast_seq
        self._broadcast_seq = (seq + 1) & 0xFF
        self.fleet_frames += 1
        self.fleet_slots += len(wheels)
        ttl = int(max(1.0, min(65535.0, math.floor(ttl_ms))))
        return Fleet(seq, ttl, tuple(sorted(wheels)))

    def _fresh_time(self, robot: _Robot) -> float:
        """When a fresh command may go: credit permitting, and for a batched one when its
        batch times out (a complete batch went out in ``due`` already)."""
        when = self._credit_time(robot)
        if self._batched(robot):
            when = max(when, robot.fresh_at + self.batch_s)  # type: ignore[operator]
        return when

    def _refill(self, robot: _Robot, now: float) -> float:
        if robot.credit_t is not None:
            robot.credit = min(self.burst, robot.credit + (now - robot.credit_t) * self.rate_hz)
        robot.credit_t = now
        return robot.credit

    def _credit_time(self, robot: _Robot) -> float:
        """When the robot will have credit for one frame."""
        if robot.credit >= self._need - 1e-9 or robot.credit_t is None:
            return -math.inf
        return robot.credit_t + (self._need - robot.credit) / self.rate_hz

    def _frame_for(self, robot: _Robot, now: float) -> DownFrame:
        self._refill(robot, now)
        robot.credit -= 1.0  # a keep-alive may borrow: it is rare and keeps the robot safe
        robot.fresh = False
        robot.last_sent = now
        seq = robot.seq
        robot.seq = (seq + 1) & 0xFF
        robot.frames += 1
        reply = self.reply_every > 0 and robot.frames % self.reply_every == 0
        command = robot.command
        if command is not None and self._stale(robot, command, now):
            robot.ttl_stops += 1
            self._stop(robot, now, "ttl")
            command = None
        if command is None:
            robot.driving = False
            robot.stop_frames += 1
            return Stop(robot.addr, seq, reply)
        robot.driving = True
        robot.wheels_frames += 1
        try:
            left, right = pwm_from_u(command.u_left), pwm_from_u(command.u_right)
        except FrameError:  # pragma: no cover - parse_command already made u finite
            robot.stop_frames += 1
            return Stop(robot.addr, seq, reply)
        return Wheels(robot.addr, seq, left, right, reply)

    def _ttl_s(self, command: Command) -> float:
        return min(command.ttl_ms, self.max_ttl_ms) / 1000.0

    def _stale(self, robot: _Robot, command: Command, now: float) -> bool:
        return now - robot.received > self._ttl_s(command)

    # -- introspection ------------------------------------------------------------------
    def robot_for_address(self, addr: int) -> int | None:
        for robot in self._order:
            if robot.addr == addr:
                return robot.rid
        return None

    def robot_states(self, now: float) -> dict[int, dict[str, Any]]:
        """Per robot: address, what it is being sent, command age, frame counts."""
        out: dict[int, dict[str, Any]] = {}
        for robot in self._order:
            command = robot.command
            fresh = command is not None and not self._stale(robot, command, now)
            out[robot.rid] = {
                "addr": robot.addr,
                "state": "driving" if fresh else "stopped",
                "u_left": command.u_left if fresh and command else 0.0,
                "u_right": command.u_right if fresh and command else 0.0,
                "age_ms": (now - robot.received) * 1000.0 if command is not None else None,
                "frames": robot.frames,
                "wheels_frames": robot.wheels_frames,
                "stop_frames": robot.stop_frames,
                "fleet_frames": robot.fleet_frames,
                "ttl_stops": robot.ttl_stops,
                "stop_reason": None if fresh else robot.last_stop_reason,
            }
        return out

    def counters(self) -> dict[str, int | str | None]:
        return {
            "accepted": self.accepted,
            "nonfinite": self.nonfinite,
            "rejected": self.rejected,
            "unknown_rid": self.unknown_rid,
            "out_of_order": self.out_of_order,
            "ttl_clamped": self.ttl_clamped,
            "slots_skipped": self.slots_skipped,
            "fleet_frames": self.fleet_frames,
            "fleet_slots": self.fleet_slots,
            "steps_complete": self.steps_complete,
            "steps_timed_out": self.steps_timed_out,
            "keepalive_fleet_frames": self.keepalive_fleet_frames,
            "last_reject": self.last_reject,
        }

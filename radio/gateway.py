"""The radio gateway: controllers' wheel commands in, frames on one serial radio out.

Why this shape: an asyncio shell around two cores. The pure ``Scheduler`` decides what goes on
the air (latest command per robot, round robin, ttl -> stop), the pure codec turns it into
bytes, and ``SerialLink`` owns the port (reader/writer threads, reopen with backoff). The
shell only keeps time, hands bytes over, and turns every lifecycle edge into safety: the
capacity is checked when the gateway is built (a radio that cannot carry the fleet is refused
before any robot moves), a lost zenoh session and a shutdown both put ``stop-all`` on the
wire, and ``run`` returns only after that stop-all was handed to the OS.

Commands come from any thread (zenoh callbacks included): the scheduler sits behind a lock,
and ``stop-all`` replaces whatever was queued so no stale wheel frame can follow it.
One gateway serves one radio (16 addresses); a larger fleet runs one gateway per radio
(``radio.scheduler.assign_addresses``).
"""

from __future__ import annotations

import asyncio
import collections
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from radio.codec import (
    Ack,
    DownFrame,
    Frame,
    FrameDecoder,
    StopAll,
    Telemetry,
    encode,
    u_from_pwm,
)
from radio.scheduler import ConfigError, LinkBudget, Scheduler, check_capacity, validate_addresses
from radio.serial_link import SerialLink
from radio.uart import UartModel

OnStats = Callable[[dict[str, Any]], None]


class RadioGateway:
    """Schedules wheel commands for the robots of one radio onto its serial port.

    ``addresses`` maps robot id -> 4-bit radio address. Call ``submit(cmd)`` for every
    WheelCommand (any object with its attributes, or a dict), ``await run(stop_event)`` to
    drive the link, ``on_session_lost()`` when the zenoh session dies, and publish
    ``stats()`` on ``P/radio/<name>/state`` (or pass ``on_stats``, called every
    ``stats_period_s`` from the run loop).
    """

    def __init__(
        self,
        name: str,
        url: str,
        addresses: Mapping[int, int],
        *,
        baud: int = 115200,
        rate_hz: float = 50.0,
        max_utilisation: float = 0.9,
        reply_every: int = 0,
        half_duplex: bool = False,
        max_ttl_ms: float = 1000.0,
        fleet_frames: bool = False,
        batch_ms: float = 2.0,
        stop_all_repeats: int = 3,
        shutdown_timeout_s: float = 1.0,
        tick_s: float = 0.002,
        stats_period_s: float = 1.0,
        on_stats: OnStats | None = None,
        clock: Callable[[], float] = time.monotonic,
        link_options: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(name, str) or not name or "/" in name:
            raise ConfigError("name", f"radio name must be a non-empty key chunk, got {name!r}")
        if not isinstance(url, str) or not url:
            raise ConfigError("url", f"must be a serial URL or device path, got {url!r}")
        if not isinstance(stop_all_repeats, int) or not 1 <= stop_all_repeats <= 8:
            raise ConfigError("stop_all_repeats", f"must be 1..8, got {stop_all_repeats!r}")
        self.name = name
        self.url = url
        self.addresses = validate_addresses(addresses)
        self.budget: LinkBudget = check_capacity(
            len(self.addresses),
            rate_hz,
            baud,
            max_utilisation=max_utilisation,
            reply_every=reply_every,
            half_duplex=half_duplex,
            fleet_frames=fleet_frames,
        )
        if not isinstance(batch_ms, int | float) or not 0 <= batch_ms <= 50:
            raise ConfigError("batch_ms", f"must be 0..50 ms, got {batch_ms!r}")
        self.scheduler = Scheduler(
            self.addresses,
            rate_hz,
            max_ttl_ms=max_ttl_ms,
            reply_every=reply_every,
            batch_s=batch_ms / 1000.0 if fleet_frames else None,
        )
        self.fleet_frames = fleet_frames
        # When each frame's last byte leaves the wire (the gateway's own UART, modelled).
        self.uart = UartModel(baud)
        self._stop_all_repeats = stop_all_repeats
        self._shutdown_timeout_s = shutdown_timeout_s
        self._tick_s = tick_s
        self._stats_period_s = stats_period_s
        self._on_stats = on_stats
        self._clock = clock
        self._lock = threading.Lock()  # scheduler + counters (loop thread and zenoh threads)
        self._rx_lock = threading.Lock()  # decoder + reply table (reader thread)
        self._decoder = FrameDecoder()
        self._replies: dict[int, dict[str, Any]] = {}
        self._rx_unexpected = 0
        self._frames_sent = 0
        self._frames_dropped = 0
        self._bytes_queued = 0
        self._stop_all_frames = 0
        self._operator_stops = 0
        self._frames_superseded = 0
        self._superseded: dict[int, int] = {}  # per address
        self._session_losses = 0
        self._shutdown_written: bool | None = None
        self._stats_errors = 0
        self._last_stats_error: str | None = None
        self._samples: collections.deque[tuple[float, int]] = collections.deque()
        self._wake: tuple[asyncio.AbstractEventLoop, asyncio.Event] | None = None
        self._flush_wake = threading.Event()  # a command arrived: look at the batch bound
        self._flush_stop = threading.Event()
        # capture -> bytes handed to the port, ms, of commands sent on arrival (bench latency)
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=4096)
        self._latency_new: list[float] = []  # since the last stats(), for P/radio/<name>/state
        # capture -> last byte on the air, ms, of every command carried (the UART model)
        self.air_ms: collections.deque[float] = collections.deque(maxlen=4096)
        # since the last stats(): (t_frame, capture -> air ms, arrival here -> air ms)
        self._air_new: list[tuple[float, float, float]] = []
        self._started = self._clock()
        self.link = SerialLink(
            url,
            baud,
            on_bytes=self._on_bytes,
            on_open=self._on_open,
            clock=clock,
            name=f"radio-{name}",
            **dict(link_options or {}),
        )

    # -- input (any thread) --------------------------------------------------------------
    def submit(self, cmd: Any) -> str:
        """Takes one WheelCommand; returns accepted | nonfinite | rejected | unknown |
        out_of_order. Never raises; thread-safe."""
        with self._lock:
            result = self.scheduler.submit(cmd, self._clock())
        if result == "accepted" and self._wake is not None:
            self._send_on_arrival()
        return result

    def submit_many(self, cmds: list[Any]) -> list[str]:
        """Several WheelCommands at once (a controller's step): one lock, one hand-over to
        the link. What :meth:`submit` returns, per command."""
        with self._lock:
            now = self._clock()
            results = [self.scheduler.submit(cmd, now) for cmd in cmds]
        if "accepted" in results and self._wake is not None:
            self._send_on_arrival()
        return results

    def _send_on_arrival(self) -> None:
        """Sends what is due from this thread, now: no hop through the loop, whose turn may
        be taken by the very controller step that produced the command. A step still
        incomplete goes at its bound, so only then is the batch thread woken (a complete
        step, the common case, costs no thread switch): see :meth:`_flush_loop`."""
        self._tick()
        if self.fleet_frames:
            with self._lock:
                waiting = self.scheduler.batch_deadline() is not None
            if waiting:
                self._flush_wake.set()

    def on_session_lost(self) -> None:
        """The zenoh session is gone, so no fresh command can arrive: stop-all now, and
        ``stop`` for every robot until new commands come. Thread-safe, returns at once."""
        with self._lock:
            self._session_losses += 1
            self._send_stop_all()

    def on_operator_stop(self) -> None:
        """An operator's stop-all (``P/fleet/stop``): stop-all on the air now, ahead of
        anything queued. Thread-safe, returns at once."""
        with self._lock:
            self._operator_stops += 1
            self._send_stop_all()

    def _send_stop_all(self) -> bool:
        """Caller holds _lock. Stop-all frames replace anything still queued for the port."""
        frames = self.scheduler.stop_all(self._stop_all_repeats)
        data = b"".join(encode(f) for f in frames)
        dropped = self.link.replace(data)
        if dropped is None:
            self._frames_dropped += len(frames)
            return False
        self._stop_all_frames += len(frames)
        self._bytes_queued += len(data)
        now = self._clock()
        self.uart.unsend(sum(len(chunk) for chunk in dropped), now)
        self.uart.send(len(data), now)
        for chunk in dropped:  # frames the stop-all overtook never reach the air: count them
            self._bytes_queued -= len(chunk)
            for frame in FrameDecoder().feed(chunk):
                self._frames_superseded += 1
                if isinstance(frame, StopAll):  # an earlier stop-all still queued
                    self._stop_all_frames -= 1
                else:
                    self._frames_sent -= 1
                    self._superseded[frame.addr] = self._superseded.get(frame.addr, 0) + 1
        return True

    # -- the loop ----------------------------------------------------------------------
    async def run(self, stop_event: asyncio.Event) -> None:
        """Drives the link until ``stop_event`` is set (or the task is cancelled), then writes
        stop-all and closes the port. Returns only after the stop-all was handed to the OS
        (or the port was down, which ``stats()['shutdown_stop_all_written']`` reports)."""
        self.link.start()
        flusher = threading.Thread(target=self._flush_loop, name=f"radio-{self.name}-batch")
        flusher.daemon = True
        self._flush_stop.clear()
        if self.fleet_frames:
            flusher.start()
        stop_wait = asyncio.ensure_future(stop_event.wait())
        woke = asyncio.Event()
        self._wake = (asyncio.get_running_loop(), woke)
        next_stats = self._clock()
        try:
            while not stop_event.is_set():
                woke.clear()
                now = self._tick()
                if self._on_stats is not None and now >= next_stats:
                    next_stats = now + self._stats_period_s
                    self._publish_stats()
                wake = min(self.scheduler.next_due(), next_stats if self._on_stats else math.inf)
                delay = max(self._tick_s, wake - self._clock())
                if not self.link.connected:  # nothing to schedule: look again in 20 ms
                    delay = max(delay, 0.02)
                woken = asyncio.ensure_future(woke.wait())
                await asyncio.wait(
                    {stop_wait, woken}, timeout=delay, return_when=asyncio.FIRST_COMPLETED
                )
                woken.cancel()
        finally:
            self._wake = None
            stop_wait.cancel()
            self._flush_stop.set()
            self._flush_wake.set()
            if flusher.is_alive():
                flusher.join(1.0)
            self.shutdown()

    def _flush_loop(self) -> None:
        """Sends a control step whose batch timed out (a robot's command late or missing)
        at its bound, from this thread: the asyncio loop may be busy with the very
        controller step that is publishing the rest."""
        while not self._flush_stop.is_set():
            with self._lock:
                deadline = self.scheduler.batch_deadline()
            if deadline is None:
                self._flush_wake.wait()
            elif (delay := deadline - self._clock()) > 0:
                self._flush_wake.wait(delay)
            else:
                self._tick()
                with self._lock:
                    again = self.scheduler.batch_deadline()
                if again is None or again > self._clock():
                    continue
                # it could not go (the port is down): look again later, never spin
                self._flush_stop.wait(self._tick_s if self.link.connected else 0.02)
            self._flush_wake.clear()

    def shutdown(self) -> bool:
        """Stop-all, wait for it to be written (bounded), close the port. Idempotent; blocks
        for at most ``shutdown_timeout_s``. True when the stop-all reached the OS."""
        if self._shutdown_written is not None:
            return self._shutdown_written
        with self._lock:
            queued = self._send_stop_all()
        written = queued and self.link.flush(self._shutdown_timeout_s)
        self._shutdown_written = written
        self.link.close()
        if self._on_stats is not None:
            self._publish_stats()
        return written

    def _tick(self) -> float:
        """Hands the due frames to the link. While the port is down nothing is scheduled:
        frames that cannot leave are not "lost on air", and the per-robot seq the firmware
        checks keeps counting only frames that were really sent."""
        with self._lock:
            now = self._clock()
            if not self.link.connected:
                self._sample(now)
                return now
            frames: list[DownFrame] = self.scheduler.due(now)
            if frames:
                wires = [encode(f) for f in frames]
                data = b"".join(wires)
                if self.link.send(data):
                    self._frames_sent += len(frames)
                    self._bytes_queued += len(data)
                    wall = time.time()
                    lat = [(wall - t) * 1e3 for t in self.scheduler.fresh_t_frames]
                    self.latency_ms.extend(lat)
                    self._latency_new.extend(lat)
                    del self._latency_new[:-10_000]  # bounded if nobody reads stats
                    self._stamp_air(self.uart.send_frames(map(len, wires), now), now, wall)
                else:
                    self._frames_dropped += len(frames)
                self.scheduler.fresh_t_frames.clear()
                self.scheduler.fresh_sent.clear()
        self._sample(now)
        return now

    def _stamp_air(self, ends: list[float], now: float, wall: float) -> None:
        """Caller holds _lock. Each command carried: capture -> its frame's last byte on the
        air (the UART model's ``ends``, monotonic, moved onto the commands' wall clock), and
        arrival here -> on the air (the gateway's own part, on its own clock)."""
        air_ms, air_new = self.air_ms.append, self._air_new.append
        for index, _rid, command, received in self.scheduler.fresh_sent:
            end = ends[index]
            air = (wall + (end - now) - command.t_frame) * 1e3
            air_ms(air)
            air_new((command.t_frame, air, (end - received) * 1e3))
        del self._air_new[:-10_000]  # bounded if nobody reads stats

    def _sample(self, now: float) -> None:
        """Keeps ~2 s of (time, bytes written) to report the measured link utilisation."""
        if self._samples and now - self._samples[-1][0] < 0.1:
            return
        self._samples.append((now, self.link.stats()["bytes_written"]))
        while len(self._samples) > 2 and now - self._samples[1][0] >= 2.0:
            self._samples.popleft()

    def _publish_stats(self) -> None:
        try:
            self._on_stats(self.stats())  # type: ignore[misc]
        except Exception as exc:  # a failing publisher must not stop the radio
            self._stats_errors += 1
            self._last_stats_error = f"{type(exc).__name__}: {exc}"

    # -- replies from robots (reader thread) ------------------------------------------------
    def _on_open(self) -> None:
        with self._rx_lock:
            self._decoder.reset()
        with self._lock:  # a fresh port: nothing of the old queue is on its wire
            self.uart.restart(self._clock())

    def _on_bytes(self, data: bytes, now: float) -> None:
        with self._rx_lock:
            for frame in self._decoder.feed(data):
                self._on_reply(frame, now)

    def _on_reply(self, frame: Frame, now: float) -> None:
        if not isinstance(frame, Ack | Telemetry):
            self._rx_unexpected += 1  # a down frame coming up: echo or a second master
            return
        entry = self._replies.setdefault(frame.addr, {"replies": 0})
        entry["replies"] += 1
        entry["t"] = now
        entry["status"] = frame.status
        if isinstance(frame, Telemetry):
            entry["u_left"] = u_from_pwm(frame.left)
            entry["u_right"] = u_from_pwm(frame.right)
            entry["battery_mv"] = frame.battery_mv

    # -- statistics ------------------------------------------------------------------------
    def measured_utilisation(self) -> float | None:
        """Bytes actually written over the last ~2 s, as a fraction of the baud rate."""
        if len(self._samples) < 2:
            return None
        (t0, b0), (t1, b1) = self._samples[0], self._samples[-1]
        if t1 - t0 <= 0:
            return None
        return (b1 - b0) * 10.0 / (t1 - t0) / self.budget.baud

    def stats(self) -> dict[str, Any]:
        """Link statistics for ``P/radio/<name>/state`` (JSON-ready, plain types)."""
        link = self.link.stats()
        now = self._clock()
        with self._lock:
            robots = self.scheduler.robot_states(now)
            for robot in robots.values():
                robot["superseded"] = self._superseded.get(robot["addr"], 0)
            counters = self.scheduler.counters()
            out: dict[str, Any] = {
                "radio": self.name,
                "t": time.time(),
                "url": self.url,
                "baud": self.budget.baud,
                "robots": len(self.addresses),
                "rate_hz_per_robot": self.budget.rate_hz,
                "frame_bytes": self.budget.frame_bytes,
                "fleet_frames": self.fleet_frames,
                "step_bytes": self.budget.step_bytes,
                "wire_floor_ms": round(self.budget.wire_floor_s * 1e3, 3),
                "uart_queued_ms": round(self.uart.queued_s(now) * 1e3, 3),
                "link_utilisation": self.budget.utilisation,
                "measured_utilisation": self.measured_utilisation(),
                "connected": link["connected"],
                "frames_sent": self._frames_sent,
                "frames_dropped": self._frames_dropped,
                "bytes_queued": self._bytes_queued,
                "stop_all_frames": self._stop_all_frames,
                "operator_stops": self._operator_stops,
                "frames_superseded": self._frames_superseded,
                "session_losses": self._session_losses,
                "shutdown_stop_all_written": self._shutdown_written,
                "uptime_s": now - self._started,
                "stats_errors": self._stats_errors,
                "last_stats_error": self._last_stats_error,
                "commands": counters,
                "link": link,
            }
            # capture -> bytes handed to the port of the commands sent since the last call
            fresh, self._latency_new = self._latency_new, []
            out["latency_ms"] = {
                "n": len(fresh),
                "p50": _percentile(fresh, 50),
                "p99": _percentile(fresh, 99),
                "recent": [round(x, 3) for x in fresh],
            }
            # capture -> on the air (UART model) of the commands carried since the last call:
            # recent = [t_frame, capture -> air ms, arrival at the gateway -> air ms] each
            air, self._air_new = self._air_new, []
            air_ms = [a for _, a, _ in air]
            out["air_ms"] = {
                "n": len(air),
                "p50": _percentile(air_ms, 50),
                "p99": _percentile(air_ms, 99),
                "recent": [[t, round(a, 3), round(i, 3)] for t, a, i in air],
            }
        with self._rx_lock:
            out["rx"] = self._decoder.stats.as_dict() | {"unexpected": self._rx_unexpected}
            replies = {addr: dict(entry) for addr, entry in self._replies.items()}
        for robot in robots.values():
            reply = replies.get(robot["addr"])
            if reply is not None:
                reply["age_ms"] = (now - reply.pop("t")) * 1000.0
            robot["reply"] = reply
        out["per_robot"] = {str(rid): robot for rid, robot in robots.items()}
        return out

    async def wait_connected(self, timeout: float) -> bool:
        """Waits (in a worker thread) until the port is open."""
        return await asyncio.to_thread(self.link.wait_connected, timeout)


def _percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q / 100.0 * len(ordered)))], 3)

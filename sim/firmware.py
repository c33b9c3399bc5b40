"""Simulated robot firmware on the far side of a serial radio, and a virtual radio to reach it.

Why: the gateway must be tested against the same bytes a real robot would receive, through a
real serial port, and the robots' own safety net (stop when no valid frame for 500 ms) must
exist somewhere testable. Three pieces:

- ``FirmwareCore``: pure logic of the robots' CPU boards (what deploy/firmware/ runs on the
  MCU), for up to 16 addresses at once, time injected: decode, apply, time out, reply.
- ``SimFirmware``: the I/O shell. It opens a serial URL with pyserial (the robot end of a
  ``PtyRadio``, a ``socket://``, a real port), feeds the bytes to the core on the reader
  thread, and ticks the timeout on its own thread, so a robot stops even when the link is
  silent or gone.
- ``PtyRadio``: two ptys joined like a pair of serial radios at a finite baud rate, with an
  optional symlink for the host end that ``unplug()`` / ``replug()`` remove and bring back,
  as a USB dongle does. The gateway and the firmware each open a tty path; nothing is mocked.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from radio.codec import (
    MAX_ADDRESS,
    Ack,
    Fleet,
    Frame,
    FrameDecoder,
    Status,
    Stop,
    StopAll,
    Telemetry,
    UpFrame,
    Wheels,
    encode,
    u_from_pwm,
)
from radio.serial_link import SerialLink

FIRMWARE_TIMEOUT_S = 0.5
"""A robot that received no valid frame for this long stops by itself (as real firmware)."""

N_ADDR = MAX_ADDRESS + 1
EVENTS_KEPT = 100_000  # firmware events kept for tests and logs (about an hour of 16 robots)

OnWheels = Callable[[int, float, float, float], None]
"""(address, u_left, u_right, time): called whenever a robot applies wheel values."""


@dataclass(frozen=True, slots=True)
class FirmwareEvent:
    """One thing a robot did, for tests and logs: wheels | stop | stop_all | fleet | timeout."""

    t: float
    addr: int
    kind: str
    seq: int | None = None


class FirmwareCore:
    """The robots' decoding logic and PWM state, as arrays over the 16 addresses.

    ``handle(frame, now)`` applies one decoded frame and returns the reply to send (or None);
    ``tick(now)`` applies the 500 ms timeout (shorter after a ``fleet`` frame: its ttl). Only ``addresses`` exist (robots present on the
    radio); frames to other addresses are ignored, as no robot would hear them.
    """

    def __init__(
        self,
        addresses: Iterable[int] = range(N_ADDR),
        *,
        timeout_s: float = FIRMWARE_TIMEOUT_S,
        reply: str | None = None,
        battery_mv: int = 7400,
        log_events: bool = True,
    ) -> None:
        if reply not in (None, "ack", "telemetry"):
            raise ValueError(f"reply: must be None, 'ack' or 'telemetry', got {reply!r}")
        self.present = np.zeros(N_ADDR, dtype=bool)
        for addr in addresses:
            if not 0 <= addr <= MAX_ADDRESS:
                raise ValueError(f"addresses: {addr} is not 0..{MAX_ADDRESS}")
            self.present[addr] = True
        self.timeout_s = timeout_s
        self.reply = reply
        self.battery_mv = battery_mv
        self.pwm = np.zeros((N_ADDR, 2), dtype=np.int32)
        self.wheels = np.zeros((N_ADDR, 2), dtype=np.float64)  # applied u, -1..1
        self.last_valid = np.full(N_ADDR, -np.inf)
        self.deadline = np.full(N_ADDR, -np.inf)  # stop when no valid frame by then
        self.timed_out = self.present.copy()  # at power-up nothing was received: stopped
        self.frames = np.zeros(N_ADDR, dtype=np.int64)  # valid unicast frames per address
        self.wheels_frames = np.zeros(N_ADDR, dtype=np.int64)
        self.stop_frames = np.zeros(N_ADDR, dtype=np.int64)
        self.lost = np.zeros(N_ADDR, dtype=np.int64)  # gaps in the per-address seq
        self.timeouts = np.zeros(N_ADDR, dtype=np.int64)
        self.stop_alls = 0
        self.fleet_frames = np.zeros(N_ADDR, dtype=np.int64)  # fleet frames with a slot here
        self.broadcast_lost = 0  # gaps in the broadcast seq (stop-all and fleet frames)
        self._last_bseq = -1
        self._unreported_timeout = np.zeros(N_ADDR, dtype=bool)  # TIMED_OUT for the next reply
        self._last_seq = np.full(N_ADDR, -1, dtype=np.int64)
        self._reply_seq = np.zeros(N_ADDR, dtype=np.int64)
        self.log_events = log_events
        # the latest EVENTS_KEPT only: a firmware that runs for hours must not grow
        self.events: deque[FirmwareEvent] = deque(maxlen=EVENTS_KEPT)

    def handle(self, frame: Frame, now: float) -> UpFrame | None:
        if isinstance(frame, StopAll | Fleet):
            if self._last_bseq >= 0:
                self.broadcast_lost += (frame.seq - self._last_bseq - 1) & 0xFF
            self._last_bseq = frame.seq
        if isinstance(frame, StopAll):
            self.stop_alls += 1
            hit = self.present
            self.pwm[hit] = 0
            self.wheels[hit] = 0.0
            self.last_valid[hit] = now
            self.deadline[hit] = now + self.timeout_s
            self.timed_out[hit] = False
            self._log(now, -1, "stop_all", frame.seq)
            return None  # nobody answers a broadcast: the replies would collide
        if isinstance(frame, Fleet):
            hold = min(frame.ttl_ms / 1000.0, self.timeout_s)
            for addr, left, right in frame.wheels:
                if not self.present[addr]:
                    continue
                self.fleet_frames[addr] += 1
                self.pwm[addr] = (left, right)
                self.wheels[addr] = (u_from_pwm(left), u_from_pwm(right))
                self.last_valid[addr] = now
                self.deadline[addr] = now + hold
                self.timed_out[addr] = False
                self._log(now, addr, "fleet", frame.seq)
            return None  # a broadcast: nobody answers
        if not isinstance(frame, Wheels | Stop) or not self.present[frame.addr]:
            return None
        addr = frame.addr
        if self._last_seq[addr] >= 0:
            self.lost[addr] += (frame.seq - self._last_seq[addr] - 1) & 0xFF
        self._last_seq[addr] = frame.seq
        self.frames[addr] += 1
        self.last_valid[addr] = now
        self.deadline[addr] = now + self.timeout_s
        self.timed_out[addr] = False
        if isinstance(frame, Wheels):
            self.wheels_frames[addr] += 1
            self.pwm[addr] = (frame.left, frame.right)
            self.wheels[addr] = (u_from_pwm(frame.left), u_from_pwm(frame.right))
            self._log(now, addr, "wheels", frame.seq)
        else:
            self.stop_frames[addr] += 1
            self.pwm[addr] = 0
            self.wheels[addr] = 0.0
            self._log(now, addr, "stop", frame.seq)
        if not frame.reply or self.reply is None:
            return None
        return self._reply(addr, frame.seq)

    def _reply(self, addr: int, acked_seq: int) -> UpFrame:
        seq = int(self._reply_seq[addr])
        self._reply_seq[addr] = (seq + 1) & 0xFF
        status = int(Status.TIMED_OUT) if self._unreported_timeout[addr] else 0
        self._unreported_timeout[addr] = False
        if self.reply == "ack":
            return Ack(addr, seq, acked_seq, status)
        left, right = (int(v) for v in self.pwm[addr])
        return Telemetry(addr, seq, left, right, self.battery_mv, status)

    def tick(self, now: float) -> list[int]:
        """Stops every present robot whose last valid frame is older than the timeout (or the
        ttl of the fleet frame that drove it); returns the addresses that timed out just now."""
        expired = self.present & ~self.timed_out & (now > self.deadline)
        addrs = [int(a) for a in np.flatnonzero(expired)]
        if addrs:
            self.pwm[expired] = 0
            self.wheels[expired] = 0.0
            self.timed_out[expired] = True
            self._unreported_timeout[expired] = True
            self.timeouts[expired] += 1
            for addr in addrs:
                self._log(now, addr, "timeout")
        return addrs

    def _log(self, now: float, addr: int, kind: str, seq: int | None = None) -> None:
        if self.log_events:
            self.events.append(FirmwareEvent(now, addr, kind, seq))


class SimFirmware:
    """Firmware core behind a real serial port (opened by URL, reopened if it goes away).

    The reader thread decodes and applies frames; a ticker thread applies the timeout every
    ``tick_s`` even when nothing arrives. ``on_wheels`` is called (on those threads) with the
    values applied; ``core`` arrays are read under ``lock`` (or use ``snapshot``).
    """

    def __init__(
        self,
        url: str,
        *,
        addresses: Iterable[int] = range(N_ADDR),
        baud: int = 115200,
        timeout_s: float = FIRMWARE_TIMEOUT_S,
        reply: str | None = None,
        on_wheels: OnWheels | None = None,
        tick_s: float = 0.02,
        clock: Callable[[], float] = time.monotonic,
        log_events: bool = True,
    ) -> None:
        self.core = FirmwareCore(addresses, timeout_s=timeout_s, reply=reply, log_events=log_events)
        self.decoder = FrameDecoder()
        self.lock = threading.Condition()
        self._on_wheels = on_wheels
        self._tick_s = tick_s
        self._clock = clock
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        self.link = SerialLink(
            url,
            baud,
            on_bytes=self._on_bytes,
            on_open=self._on_open,
            backoff_max=0.2,
            clock=clock,
            name="sim-firmware",
        )

    def start(self) -> SimFirmware:
        self.link.start()
        self._ticker = threading.Thread(target=self._tick_loop, name="sim-firmware-tick")
        self._ticker.daemon = True
        self._ticker.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(1.0)
        self.link.close()

    def __enter__(self) -> SimFirmware:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_open(self) -> None:
        with self.lock:
            self.decoder.reset()

    def _on_bytes(self, data: bytes, now: float) -> None:
        replies = []
        with self.lock:
            for frame in self.decoder.feed(data):
                reply = self.core.handle(frame, now)
                if reply is not None:
                    replies.append(reply)
                self._notify_wheels(frame, now)
            self.lock.notify_all()
        for reply in replies:
            self.link.send(encode(reply))

    def _notify_wheels(self, frame: Frame, now: float) -> None:
        if self._on_wheels is None:
            return
        if isinstance(frame, StopAll):
            targets = [int(a) for a in np.flatnonzero(self.core.present)]
        elif isinstance(frame, Fleet):
            targets = [a for a, _, _ in frame.wheels if self.core.present[a]]
        elif isinstance(frame, Wheels | Stop) and self.core.present[frame.addr]:
            targets = [frame.addr]
        else:
            return
        for addr in targets:
            left, right = self.core.wheels[addr]
            self._on_wheels(addr, float(left), float(right), now)

    def _tick_loop(self) -> None:
        while not self._stop.wait(self._tick_s):
            now = self._clock()
            with self.lock:
                expired = self.core.tick(now)
                if expired:
                    self.lock.notify_all()
            if self._on_wheels is not None:
                for addr in expired:
                    self._on_wheels(addr, 0.0, 0.0, now)

    def wait_until(self, predicate: Callable[[FirmwareCore], bool], timeout: float) -> bool:
        """Blocks until ``predicate(core)`` holds (checked after every frame and timeout)."""
        with self.lock:
            return self.lock.wait_for(lambda: predicate(self.core), timeout)

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            core = self.core
            return {
                "wheels": core.wheels.copy(),
                "pwm": core.pwm.copy(),
                "frames": core.frames.copy(),
                "lost": core.lost.copy(),
                "timed_out": core.timed_out.copy(),
                "timeouts": core.timeouts.copy(),
                "stop_alls": core.stop_alls,
                "fleet_frames": core.fleet_frames.copy(),
                "broadcast_lost": core.broadcast_lost,
                "decoder": self.decoder.stats.as_dict(),
            }


class _Pty:
    """One pty kept in raw mode; we hold the slave open so the master never reads EIO
    while the user's side is closed or reopening."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class PtyRadio:
    """A pair of serial radios as two ptys joined by a relay thread, at ``baud`` (8N1).

    ``host_port`` is what the gateway opens (the symlink ``link_dir/name`` if ``link_dir`` is
    given), ``robot_port`` what the firmware opens. Throughput is limited to baud / 10 bytes/s
    per direction; bytes a full receiver cannot take are dropped and counted, as on air.
    ``noise`` is a per-byte probability of a random bit flip (seeded ``rng``).
    """

    CHUNK = 32  # bytes relayed at a time: ~2.8 ms of air time at 115200 baud

    def __init__(
        self,
        baud: int = 115200,
        *,
        link_dir: str | os.PathLike[str] | None = None,
        name: str = "radio0",
        noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.bytes_per_s = baud / 10.0
        self._link = os.path.join(os.fspath(link_dir), name) if link_dir is not None else None
        self._noise = noise
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._lock = threading.Lock()
        self._host: _Pty | None = _Pty()
        self._robot = _Pty()
        self._busy = {"down": 0.0, "up": 0.0}
        self.stats = {"down_bytes": 0, "up_bytes": 0, "dropped": 0, "flipped": 0, "plugs": 1}
        self._wake_r, self._wake_w = os.pipe()
        self._running = True
        self._publish_link()
        self._thread = threading.Thread(target=self._relay, name="pty-radio", daemon=True)
        self._thread.start()

    @property
    def host_port(self) -> str:
        if self._link is not None:
            return self._link
        with self._lock:
            if self._host is None:
                raise RuntimeError("host end is unplugged")
            return self._host.path

    @property
    def robot_port(self) -> str:
        return self._robot.path

    def _publish_link(self) -> None:
        if self._link is None or self._host is None:
            return
        tmp = f"{self._link}.tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self._host.path, tmp)
        os.replace(tmp, self._link)  # atomic: an opener never sees a half-made link

    def unplug(self) -> None:
        """The host end vanishes: its pty closes under whoever has it open, the symlink goes."""
        with self._lock:
            host, self._host = self._host, None
            if self._link is not None:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self._link)
        self._wake()
        if host is not None:
            host.close()

    def replug(self) -> None:
        """A new host pty appears at the same symlink path (a dongle plugged back in)."""
        with self._lock:
            if self._host is not None:
                return
            self._host = _Pty()
            self._busy["down"] = self._busy["up"] = 0.0
            self.stats["plugs"] += 1
            self._publish_link()
        self._wake()

    def close(self) -> None:
        self._running = False
        self._wake()
        self._thread.join(1.0)
        with self._lock:
            for pty in (self._host, self._robot):
                if pty is not None:
                    pty.close()
            self._host = None
            if self._link is not None:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self._link)
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyRadio:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _relay(self) -> None:
        while self._running:
            with self._lock:
                host = self._host
                ends = [("down", host, self._robot), ("up", self._robot, host)]
            now = time.monotonic()
            readable: dict[int, tuple[str, _Pty | None]] = {}
            timeout: float | None = None
            for direction, src, dst in ends:
                if src is None:
                    continue
                wait = self._busy[direction] - now
                if wait > 0:  # still "on air": read more only once the radio is free
                    timeout = wait if timeout is None else min(timeout, wait)
                else:
                    readable[src.master] = (direction, dst)
            try:
                ready, _, _ = select.select([self._wake_r, *readable], [], [], timeout)
            except (OSError, ValueError):
                continue  # an fd closed under us by unplug(): rebuild the sets
            if self._wake_r in ready:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 64)
            for fd in ready:
                if fd == self._wake_r:
                    continue
                direction, dst = readable[fd]
                try:
                    data = os.read(fd, self.CHUNK)
                except BlockingIOError:
                    continue
                except OSError:
                    continue  # unplugged or no reader yet; the loop re-reads the state
                if not data:
                    continue
                self._busy[direction] = (
                    max(self._busy[direction], time.monotonic()) + len(data) / self.bytes_per_s
                )
                self.stats[f"{direction}_bytes"] += len(data)
                self._deliver(self._corrupt(data), dst)

    def _corrupt(self, data: bytes) -> bytes:
        if self._noise <= 0:
            return data
        buf = bytearray(data)
        hits = np.flatnonzero(self._rng.random(len(buf)) < self._noise)
        for i in hits:
            buf[i] ^= 1 << int(self._rng.integers(8))
        self.stats["flipped"] += len(hits)
        return bytes(buf)

    def _deliver(self, data: bytes, dst: _Pty | None) -> None:
        if dst is None:
            self.stats["dropped"] += len(data)  # nobody listening: lost on air
            return
        try:
            written = os.write(dst.master, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            if exc.errno not in (errno.EIO, errno.EBADF):
                raise
            written = 0
        self.stats["dropped"] += len(data) - written

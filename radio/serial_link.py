"""One serial port, opened by pyserial URL, kept open: the I/O shell under the radio gateway.

Why threads: pyserial's I/O is blocking, and blocking in ``select`` inside a thread is the
cheapest way not to poll. A supervisor thread opens the port (``serial.serial_for_url``: a
device path, ``socket://``, ``hwgrep://``, ``spy://``, ...), reads it while it stays up and
reopens it with exponential backoff when it disappears (a USB dongle pulled out, a socket
dropped) or never opens; each outage is logged once when it starts (with the url, the reason
and the retry period), again every ``LOG_EVERY_S`` while it lasts, and when it ends. A writer
thread drains a bounded queue, so the asyncio loop never blocks on a full UART buffer; bytes
sent while the port is idle go to the OS at once from the sender's thread (a non-blocking
write on a device port), what it does not take goes to the writer. Nothing is queued while
the port is down: a wheel command that could not be sent is stale by the time the port is
back, so it is dropped and counted.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import serial

try:  # pyserial's port class for device paths on this platform (None elsewhere)
    from serial.serialposix import Serial as _POSIX_SERIAL
except ImportError:  # pragma: no cover - not a posix system
    _POSIX_SERIAL = None

OnBytes = Callable[[bytes, float], None]
"""Reader callback: (bytes just read, monotonic time); runs on the reader thread."""

OnOpen = Callable[[], None]
"""Called on the supervisor thread each time the port (re)opens, before any byte is read."""

RESYNC = b"\x00"
"""Written first after every open: ends whatever partial frame the receiver holds."""

LOG_EVERY_S = 30.0
"""A port that stays down is reported again this often (a journal line, not a flood)."""

log = logging.getLogger("cellfleet.radio.link")


class SerialLink:
    """A self-healing serial port: ``start()``, ``send(bytes)``, ``flush()``, ``close()``."""

    def __init__(
        self,
        url: str,
        baud: int,
        *,
        on_bytes: OnBytes | None = None,
        on_open: OnOpen | None = None,
        read_timeout: float = 0.05,
        write_timeout: float = 0.25,
        backoff_initial: float = 0.05,
        backoff_max: float = 2.0,
        queue_limit: int = 64,
        clock: Callable[[], float] = time.monotonic,
        name: str = "serial",
    ) -> None:
        self.url = url
        self.baud = baud
        self.name = name
        self._on_bytes = on_bytes
        self._on_open = on_open
        self._read_timeout = read_timeout
        self._write_timeout = write_timeout
        self._backoff_initial = backoff_initial
        self._backoff_max = backoff_max
        self._queue_limit = queue_limit
        self._clock = clock
        self._cond = threading.Condition()
        self._queue: collections.deque[bytes] = collections.deque()
        self._port: Any = None  # serial.SerialBase while open
        self._writing = False
        self._closing = False
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # Statistics, guarded by _cond.
        self._stats: dict[str, Any] = {
            "opens": 0,
            "open_failures": 0,
            "disconnects": 0,
            "bytes_written": 0,
            "writes": 0,
            "write_errors": 0,
            "write_timeouts": 0,
            "bytes_read": 0,
            "dropped_offline": 0,
            "dropped_overflow": 0,
            "dropped_superseded": 0,
            "callback_errors": 0,
            "last_error": None,
        }
        self._connected_since: float | None = None
        self._down_since: float | None = None  # the outage being retried (None: up)
        self._retry_s = backoff_initial  # the wait before the next open attempt
        self._logged_at = -float("inf")

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Starts the supervisor (open, read, reopen) and writer threads; returns at once."""
        if self._threads:
            return
        for target, role in ((self._supervise, "io"), (self._write_loop, "writer")):
            thread = threading.Thread(target=target, name=f"{self.name}-{role}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self, timeout: float = 1.0) -> None:
        """Stops the threads and closes the port; queued bytes not yet written are dropped
        (call ``flush`` first to get them out)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout)
        with self._cond:
            port, self._port = self._port, None
        if port is not None:
            _close_quietly(port)

    def __enter__(self) -> SerialLink:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state --------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        with self._cond:
            return self._port is not None

    def wait_connected(self, timeout: float) -> bool:
        """Blocks until the port is open (True) or ``timeout`` passes (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._port is not None, timeout)

    def stats(self) -> dict[str, Any]:
        with self._cond:
            out = dict(self._stats)
            out["url"] = self.url
            out["baud"] = self.baud
            out["connected"] = self._port is not None
            out["queued"] = len(self._queue)
            out["reconnects"] = max(0, out["opens"] - 1)
            out["state"] = "up" if self._port is not None else "down"
            down = self._down_since
            out["down_s"] = None if down is None else round(self._clock() - down, 3)
            out["retry_s"] = None if self._port is not None else self._retry_s
            out["retry_max_s"] = self._backoff_max
        return out

    # -- writing ------------------------------------------------------------------------
    def send(self, data: bytes) -> bool:
        """Queues ``data`` for the writer. Returns False (and counts it) when the port is
        down or the queue is full: the bytes are then lost, as on a radio out of range."""
        with self._cond:
            if self._port is None or self._closing:
                self._stats["dropped_offline"] += 1
                return False
            if len(self._queue) >= self._queue_limit:
                self._stats["dropped_overflow"] += 1
                return False
            if not self._queue and not self._writing:
                data = self._write_now(data)
                if not data:
                    return True
            self._queue.append(data)
            self._cond.notify_all()
            return True

    def _write_now(self, data: bytes) -> bytes:
        """Caller holds _cond and the port is idle: hands ``data`` to the OS from this
        thread, without waking the writer (a thread switch, which waits for the GIL, per
        control step). Only for a plain posix port, whose descriptor pyserial opens
        non-blocking, so this never waits: what the OS does not take at once (a full UART
        buffer, an error) is returned for the writer thread, which meets the error itself."""
        port = self._port
        if type(port) is not _POSIX_SERIAL:
            return data
        try:
            written = os.write(port.fd, data)
        except OSError:
            return data
        self._stats["writes"] += 1
        self._stats["bytes_written"] += written
        return data[written:]

    def replace(self, data: bytes) -> list[bytes] | None:
        """Drops everything still queued and queues ``data`` (a stop-all must go first, and
        no wheel frame queued before it may follow it). Returns the dropped chunks so the
        caller can account for them, or None if the port is down (nothing queued)."""
        with self._cond:
            if self._port is None or self._closing:
                self._stats["dropped_offline"] += 1
                return None
            dropped = [chunk for chunk in self._queue if chunk != RESYNC]
            self._stats["dropped_superseded"] += len(dropped)
            self._queue.clear()
            self._queue.append(data)
            self._cond.notify_all()
            return dropped

    def flush(self, timeout: float) -> bool:
        """Waits until every queued byte was handed to the OS; False on timeout or if the
        port went down with bytes still queued."""
        with self._cond:
            self._cond.wait_for(
                lambda: (not self._queue and not self._writing) or self._port is None,
                timeout,
            )
            return self._port is not None and not self._queue and not self._writing

    def _write_loop(self) -> None:
        consecutive_timeouts = 0
        while True:
            with self._cond:
                self._cond.wait_for(
                    lambda: self._closing or (self._queue and self._port is not None)
                )
                if self._closing:
                    return
                port = self._port
                data = self._queue.popleft()
                self._writing = True
            error: BaseException | None = None
            written = 0
            try:
                written = port.write(data) or 0
                consecutive_timeouts = 0
            except serial.SerialTimeoutException as exc:
                consecutive_timeouts += 1
                error = exc
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                error = exc
            with self._cond:
                self._writing = False
                if error is None:
                    self._stats["writes"] += 1
                    self._stats["bytes_written"] += written
                elif isinstance(error, serial.SerialTimeoutException):
                    self._stats["write_timeouts"] += 1
                    self._stats["last_error"] = f"write: {error}"
                else:
                    self._stats["write_errors"] += 1
                self._cond.notify_all()
            if error is not None and (
                not isinstance(error, serial.SerialTimeoutException) or consecutive_timeouts >= 3
            ):
                # A port that errors, or stays blocked for three writes, is gone: reopen it.
                self._drop(port, f"write: {error}")
                consecutive_timeouts = 0

    # -- opening and reading --------------------------------------------------------------
    def _supervise(self) -> None:
        backoff = self._backoff_initial
        while not self._stop.is_set():
            try:
                port = serial.serial_for_url(
                    self.url,
                    baudrate=self.baud,
                    timeout=self._read_timeout,
                    write_timeout=self._write_timeout,
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                with self._cond:
                    self._stats["open_failures"] += 1
                    self._stats["last_error"] = f"open: {exc}"
                    self._retry_s = backoff
                self._log_down(f"cannot open {self.url}: {exc}")
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self._backoff_max)
                continue
            if self._on_open is not None:
                self._guarded(self._on_open)
            with self._cond:
                if self._closing:
                    _close_quietly(port)
                    return
                self._port = port
                self._queue.clear()
                self._queue.append(RESYNC)
                self._stats["opens"] += 1
                self._connected_since = self._clock()
                down, self._down_since = self._down_since, None
                failures = self._stats["open_failures"]
                self._cond.notify_all()
            if down is not None:
                log.warning("%s: %s open again after %.1f s down (%d failed opens so far)",
                            self.name, self.url, self._clock() - down, failures)  # fmt: skip
            self._logged_at = -float("inf")
            opened = self._clock()
            self._read_loop(port)
            if self._clock() - opened >= 1.0:
                backoff = self._backoff_initial  # it worked for a while: retry at once
            else:  # a port that opens and fails at once must not spin: keep backing off
                with self._cond:
                    self._retry_s = backoff
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self._backoff_max)

    def _log_down(self, reason: str) -> None:
        """The start of an outage, then every LOG_EVERY_S: what, why, how often we retry."""
        now = self._clock()
        with self._cond:
            if self._down_since is None:
                self._down_since = now
            down_s = now - self._down_since
            attempts = self._stats["open_failures"]
        if now - self._logged_at < LOG_EVERY_S:
            return
        self._logged_at = now
        log.warning(
            "%s: %s (down %.0f s, %d attempts); nothing is sent to the robots meanwhile, "
            "retrying every %.1f s at most",
            self.name, reason, down_s, attempts, self._backoff_max,
        )  # fmt: skip

    def _read_loop(self, port: Any) -> None:
        while not self._stop.is_set():
            with self._cond:
                if self._port is not port:
                    return  # the writer dropped it
            try:
                data = port.read(port.in_waiting or 1)
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                self._drop(port, f"read: {exc}")
                return
            if not data:
                continue
            now = self._clock()
            with self._cond:
                self._stats["bytes_read"] += len(data)
            if self._on_bytes is not None:
                self._guarded(self._on_bytes, data, now)

    def _drop(self, port: Any, reason: str) -> None:
        """Forgets a failed port once (reader and writer may both notice) and clears the
        queue; the supervisor then reopens with backoff."""
        with self._cond:
            if self._port is not port:
                return
            self._port = None
            self._stats["disconnects"] += 1
            self._stats["last_error"] = reason
            self._stats["dropped_offline"] += len(self._queue)
            self._queue.clear()
            self._connected_since = None
            self._down_since = self._clock()
            self._cond.notify_all()
        _close_quietly(port)
        log.warning("%s: %s lost (%s); reopening", self.name, self.url, reason)

    def _guarded(self, fn: Callable[..., None], *args: Any) -> None:
        """The user's callback failing is not an I/O error: count it, keep the port."""
        try:
            fn(*args)
        except Exception as exc:
            with self._cond:
                self._stats["callback_errors"] += 1
                self._stats["last_error"] = f"callback: {type(exc).__name__}: {exc}"


def _close_quietly(port: Any) -> None:
    # pyserial 3.5's socket:// close() skips socket.close() when shutdown() fails (the peer
    # already hung up) and leaks the socket: close it ourselves as well.
    # spy:// never closes the log file it opened: close it too (not stderr/stdout).
    sock = getattr(port, "_socket", None)
    log = getattr(getattr(port, "formatter", None), "output", None)
    with contextlib.suppress(serial.SerialException, OSError, ValueError):
        port.close()
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.close()
    if log is not None and log not in (sys.stderr, sys.stdout, sys.__stderr__, sys.__stdout__):
        with contextlib.suppress(OSError, ValueError):
            log.close()

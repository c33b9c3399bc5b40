"""The systemd watchdog: ``WATCHDOG=1`` on a real ``$NOTIFY_SOCKET`` (an AF_UNIX datagram
socket this test binds) at half of ``$WATCHDOG_USEC``, only while the loop turns and the
service is healthy."""

from __future__ import annotations

import asyncio
import itertools
import os
import socket
import threading
import time
from pathlib import Path

import pytest

from fleet.lifecycle import Service, watchdog_interval_s

WATCHDOG_USEC = 200_000  # pings every 0.1 s


class NotifySocket:
    """What systemd listens on: every datagram, with the time it arrived."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, state: str) -> list[float]:
        return [t for t, m in list(self.messages) if m == state]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


@pytest.fixture
def notify(tmp_path, monkeypatch):
    sock = NotifySocket(tmp_path / "notify")
    monkeypatch.setenv("NOTIFY_SOCKET", sock.path)
    monkeypatch.setenv("WATCHDOG_USEC", str(WATCHDOG_USEC))
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    try:
        yield sock
    finally:
        sock.close()


class Blocker:
    """A component whose run blocks the event loop for ``block_s`` once ``go`` is set."""

    name = "blocker"

    def __init__(self, block_s: float) -> None:
        self.block_s = block_s
        self.go = asyncio.Event()
        self.blocked: tuple[float, float] | None = None

    async def startup(self) -> None:
        pass

    async def run(self) -> None:
        await self.go.wait()
        t0 = time.monotonic()
        time.sleep(self.block_s)  # the bug a watchdog is for: nothing else runs meanwhile
        self.blocked = (t0, time.monotonic())
        await asyncio.Event().wait()

    async def shutdown(self) -> None:
        pass


class Failing:
    name = "failing"

    def __init__(self) -> None:
        self.go = asyncio.Event()

    async def startup(self) -> None:
        pass

    async def run(self) -> None:
        await self.go.wait()
        raise RuntimeError("broken")

    async def shutdown(self) -> None:
        pass


def gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in itertools.pairwise(times)]


async def test_pings_at_half_the_interval_stop_while_the_loop_is_blocked_and_at_stop(notify):
    blocker = Blocker(1.0)
    service = Service([blocker], grace_s=1.0)
    task = asyncio.ensure_future(service.serve())
    await asyncio.sleep(0.55)
    ready = notify.times("READY=1")
    assert len(ready) == 1
    before = notify.times("WATCHDOG=1")
    assert len(before) >= 3, notify.messages  # every 0.1 s: 5 or 6 in 0.55 s
    assert all(0.07 < g < 0.3 for g in gaps(before)), gaps(before)  # 0.1 s, a loaded CI

    blocker.go.set()
    await asyncio.sleep(1.4)  # the 1 s block, then 0.4 s of pings again
    assert blocker.blocked is not None
    t0, t1 = blocker.blocked
    assert t1 - t0 >= 1.0
    during = [t for t in notify.times("WATCHDOG=1") if t0 < t < t1]
    assert during == [], during  # the loop is stuck: systemd hears nothing
    after = [t for t in notify.times("WATCHDOG=1") if t >= t1]
    assert len(after) >= 2, after  # it turns again: the pings resume

    service.handle_exit()
    assert await asyncio.wait_for(task, 5.0) == 0
    await asyncio.sleep(0.3)
    (stopping,) = notify.times("STOPPING=1")
    assert not [t for t in notify.times("WATCHDOG=1") if t > stopping]
    assert service.watchdog_pings == len(notify.times("WATCHDOG=1"))
    longest = max(gaps(notify.times("WATCHDOG=1")))
    assert longest >= 1.0
    print(
        f"\nwatchdog: longest gap {longest:.2f} s; median gap {sorted(gaps(before))[len(before) // 2 - 1]:.3f} s, "
        f"{len(before)} pings in 0.55 s, none in the {t1 - t0:.2f} s block, "
        f"{len(after)} after it, none after STOPPING=1"
    )


async def test_no_pings_once_a_component_failed(notify):
    failing = Failing()
    service = Service([failing], grace_s=1.0)
    task = asyncio.ensure_future(service.serve())
    await asyncio.sleep(0.3)
    assert len(notify.times("WATCHDOG=1")) >= 2
    failing.go.set()
    assert await asyncio.wait_for(task, 5.0) == 1
    pings = service.watchdog_pings
    await asyncio.sleep(0.3)
    # Counted, not timed: the socket's reader stamps a ping when it reads it, which on a
    # loaded machine can be after the failure although it was sent before.
    assert service.watchdog_pings == pings  # none sent after the failure
    assert len(notify.times("WATCHDOG=1")) == pings  # and none reached the socket


async def test_no_watchdog_without_watchdog_usec(notify, monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC")
    service = Service([Blocker(0.0)], grace_s=1.0)
    task = asyncio.ensure_future(service.serve())
    await asyncio.sleep(0.3)
    service.handle_exit()
    assert await asyncio.wait_for(task, 5.0) == 0
    await asyncio.sleep(0.1)
    assert [m for _, m in notify.messages] == ["READY=1", "STOPPING=1"]


@pytest.mark.parametrize(
    ("usec", "pid", "expected"),
    [
        ("200000", None, 0.1),
        ("10000000", "self", 5.0),
        (None, None, None),
        ("", None, None),
        ("ten", None, None),
        ("0", None, None),
        ("-5", None, None),
        ("200000", "1", None),  # meant for another process
    ],
)
def test_watchdog_interval_from_the_environment(monkeypatch, usec, pid, expected):
    for name, value in (("WATCHDOG_USEC", usec), ("WATCHDOG_PID", pid)):
        if value is None:
            monkeypatch.delenv(name, raising=False)
        else:
            monkeypatch.setenv(name, str(os.getpid()) if value == "self" else value)
    assert watchdog_interval_s() == expected

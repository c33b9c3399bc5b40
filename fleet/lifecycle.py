"""startup -> main_loop -> shutdown for a set of asyncio components (uvicorn's shape).

A signal handler only sets an event. The first SIGINT/SIGTERM asks for a graceful stop: the
components' ``run`` tasks are cancelled, then each component's ``shutdown()`` runs, newest
first, within one bounded grace period (the controller commands its robots to stop there),
then the bus and the session are closed. A second signal gives up on the grace period and a
watchdog thread guarantees the process is gone shortly after, whatever is stuck. Tests drive
the same hooks directly (``handle_exit()``), without real signals.

Exit codes (deploy/INSTALL.md): 0 after a requested stop, ``duration`` or every component
finishing; 2 if a component's startup refused its configuration (``BadInput``: logged on one
line; systemd does not restart it); 1 if a component failed otherwise in startup or run;
130 when forced by a second signal.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import signal
import socket
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol, cast, runtime_checkable

import zenoh

from common.errors import BadInput
from fleet.bus import Bus
from fleet.seal import Sealer
from fleet.session import ZenohSettings, close, session

log = logging.getLogger("cellfleet.lifecycle")

FORCED_EXIT_CODE = 130
FORCE_KILL_AFTER_S = 2.0  # after a second signal, the watchdog ends the process this late


@runtime_checkable
class Component(Protocol):
    """What the lifecycle drives. ``run`` returning means "done"; raising means "failed"."""

    name: str

    async def startup(self) -> None: ...

    async def run(self) -> None: ...

    async def shutdown(self) -> None: ...


def sd_notify(state: str) -> bool:
    """Tells systemd (``Type=notify`` units) about ``READY=1`` / ``STOPPING=1`` /
    ``WATCHDOG=1``; no-op elsewhere."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(address)
            s.sendall(state.encode())
        return True
    except OSError as exc:
        log.warning("sd_notify(%s) failed: %s", state, exc)
        return False


def watchdog_interval_s() -> float | None:
    """Seconds between ``WATCHDOG=1`` pings: half of ``$WATCHDOG_USEC`` (set by systemd from
    ``WatchdogSec=``), or None (no watchdog) if it is absent, not a positive integer, or meant
    for another process (``$WATCHDOG_PID``)."""
    usec = os.environ.get("WATCHDOG_USEC", "").strip()
    pid = os.environ.get("WATCHDOG_PID", "").strip()
    if pid and pid != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        if usec:
            log.warning("WATCHDOG_USEC=%r is not an integer: no watchdog", usec)
        return None
    if value <= 0:
        return None
    return value / 2e6


def settle_heap() -> None:
    """Collects the start-up's garbage, then moves every object left (modules, numba's
    compiler, zenoh, the components) out of the collector's reach. Why: a full collection
    walks every tracked object while every thread waits, and the start-up's are most of
    them: 59 ms median, 95 ms at worst in a 64-robot demo (measured), during which no pose,
    command or step moves. Once per process, after its components started."""
    gc.collect()
    gc.freeze()


class Service:
    """Runs ``components`` on the current loop with a bounded, signal-driven shutdown."""

    def __init__(
        self,
        components: Sequence[Component],
        *,
        bus: Bus | None = None,
        session: zenoh.Session | None = None,
        grace_s: float = 3.0,
        duration: float | None = None,
        name: str = "cellfleet",
        settle_heap: bool = False,
    ) -> None:
        self.components = list(components)
        self.bus, self.session = bus, session
        self.grace_s, self.duration, self.name = grace_s, duration, name
        self.settle_heap = settle_heap  # a process's one service: see settle_heap()
        self.should_exit = asyncio.Event()
        self.force_exit = False
        self.exit_code = 0
        self.started: list[Component] = []
        self._force = asyncio.Event()
        self._watchdog: threading.Timer | None = None
        self._signals: list[int] = []
        self._run_tasks: list[asyncio.Future[None]] = []
        self._pinger: asyncio.Task[None] | None = None
        self.run_s: float | None = None  # how long main_loop ran (the run, startup excluded)
        self.watchdog_pings = 0
        self.ready = threading.Event()  # set once startup succeeded (readable from any thread)
        self.settled = threading.Event()  # set once startup ended, successfully or not

    # -- signals ------------------------------------------------------------------------

    def handle_exit(self, sig: int | None = None) -> None:
        """First call: graceful stop. Second call: force (skip grace, watchdog armed)."""
        if self.should_exit.is_set():
            self.force_exit = True
            self.exit_code = FORCED_EXIT_CODE
            self._force.set()
            if self._watchdog is None and sig is not None:  # real signal: guarantee the exit
                self._watchdog = threading.Timer(FORCE_KILL_AFTER_S, os._exit, (FORCED_EXIT_CODE,))
                self._watchdog.daemon = True
                self._watchdog.start()
            log.warning("%s: forced exit", self.name)
        else:
            log.info(
                "%s: stopping (%s)",
                self.name,
                signal.Signals(sig).name if sig is not None else "requested",
            )
            self.should_exit.set()

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.handle_exit, sig)
                self._signals.append(sig)
            except (NotImplementedError, RuntimeError):  # not the main thread
                pass

    def remove_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in self._signals:
            loop.remove_signal_handler(sig)
        self._signals.clear()

    # -- systemd watchdog ---------------------------------------------------------------

    def healthy(self) -> bool:
        """Running as it should: no stop asked for and no component failed."""
        return not self.should_exit.is_set() and self.exit_code == 0

    async def _ping_watchdog(self, interval: float) -> None:
        """``WATCHDOG=1`` every ``interval`` s from the loop itself: a blocked loop, a stop
        or a failure ends the pings, and systemd restarts a unit whose pings stop."""
        while self.healthy():
            if sd_notify("WATCHDOG=1"):
                self.watchdog_pings += 1
            await asyncio.sleep(interval)

    def _start_watchdog(self) -> None:
        interval = watchdog_interval_s()
        if interval is not None and self._pinger is None:
            log.debug("%s: WATCHDOG=1 every %.3f s", self.name, interval)
            self._pinger = asyncio.ensure_future(self._ping_watchdog(interval))

    async def _stop_watchdog(self) -> None:
        if self._pinger is not None:
            self._pinger.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._pinger
            self._pinger = None

    # -- phases -------------------------------------------------------------------------

    async def startup(self) -> bool:
        """Starts the components in order; False (and exit code 1) if one fails or a stop
        is requested meanwhile. Components started so far are shut down by ``shutdown``."""
        try:
            return await self._startup()
        finally:
            self.settled.set()

    async def _startup(self) -> bool:
        for comp in self.components:
            task = asyncio.ensure_future(comp.startup())
            stop = asyncio.ensure_future(self.should_exit.wait())
            try:
                await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                stop.cancel()
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
                self.started.append(comp)  # it may hold half its resources: shut it down
                return False
            exc = task.exception()
            if exc is not None:
                if isinstance(exc, BadInput):  # the user's to fix: one line, exit code 2
                    log.error("%s: %s", comp.name, exc)
                    self.exit_code = 2
                else:
                    log.error(
                        "%s: startup of %s failed: %s", self.name, comp.name, exc, exc_info=exc
                    )
                    self.exit_code = 1
                self.started.append(comp)
                return False
            self.started.append(comp)
        self.ready.set()
        sd_notify("READY=1")
        return True

    async def main_loop(self) -> None:
        """Runs every component's ``run`` until a stop, the duration, a failure, or all done."""
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        tasks = {asyncio.ensure_future(c.run()): c for c in self.started}
        stop = asyncio.ensure_future(self.should_exit.wait())
        timer = asyncio.ensure_future(asyncio.sleep(self.duration)) if self.duration else None
        waiting: set[asyncio.Future[object]] = {stop, *tasks}
        if timer is not None:
            waiting.add(timer)
        try:
            while True:
                done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
                if stop in done or (timer is not None and timer in done):
                    break
                failed = [t for t in done if t in tasks and not t.cancelled() and t.exception()]
                if failed:
                    for t in failed:
                        log.error(
                            "%s: %s failed: %s",
                            self.name,
                            tasks[t].name,
                            t.exception(),
                            exc_info=t.exception(),
                        )
                    self.exit_code = 1
                    break
                waiting -= done
                if tasks and not any(t in waiting for t in tasks):
                    break  # every component finished its work (none: wait for a stop)
        finally:
            self.run_s = loop.time() - t0
            stop.cancel()
            if timer is not None:
                timer.cancel()
            self._run_tasks = list(tasks)

    async def _bounded(self, aw: asyncio.Future[object], budget: float) -> bool:
        """Awaits ``aw`` for at most ``budget`` s, or until forced; True if it finished."""
        force = asyncio.ensure_future(self._force.wait())
        try:
            done, _ = await asyncio.wait(
                {aw, force}, timeout=max(budget, 0.0), return_when=asyncio.FIRST_COMPLETED
            )
        finally:
            force.cancel()
        return aw in done

    async def shutdown(self) -> None:
        """Cancels the run tasks, then ``shutdown()`` newest first, all within ``grace_s``."""
        await self._stop_watchdog()
        sd_notify("STOPPING=1")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.grace_s
        run_tasks = self._run_tasks
        for t in run_tasks:
            t.cancel()
        if run_tasks:
            gathered = asyncio.ensure_future(asyncio.gather(*run_tasks, return_exceptions=True))
            if not await self._bounded(gathered, deadline - loop.time()):
                log.warning("%s: run tasks still busy at shutdown", self.name)
        for comp in reversed(self.started):
            if self.force_exit:
                break
            task = asyncio.ensure_future(comp.shutdown())
            if not await self._bounded(task, deadline - loop.time()):
                task.cancel()
                log.warning(
                    "%s: shutdown of %s cut short (grace %.1f s)",
                    self.name,
                    comp.name,
                    self.grace_s,
                )
            elif task.exception() is not None:
                log.error("%s: shutdown of %s failed: %s", self.name, comp.name, task.exception())
        if self.bus is not None:
            self.bus.close()
        if self.session is not None:
            close(self.session)

    async def serve(self) -> int:
        """startup -> main_loop -> shutdown; returns the exit code."""
        self._start_watchdog()  # startup counts too: a hung startup is restarted as well
        try:
            if await self.startup() and not self.should_exit.is_set():
                if self.settle_heap:
                    settle_heap()
                await self.main_loop()
        finally:
            await self.shutdown()
        return self.exit_code


def run_components(
    settings: ZenohSettings,
    build: Callable[[Bus], Sequence[Component]],
    *,
    grace_s: float = 3.0,
    duration: float | None = None,
    name: str = "cellfleet",
    sealer: Sealer | None = None,
) -> int:
    """Opens the session, builds the components on a :class:`Bus`, serves them; exit code.

    This is the whole ``main`` of a service process; signals are handled here. ``sealer``:
    the site key the components seal and check their messages with (``fleet.seal``).
    """

    async def main() -> int:
        with session(settings) as s:
            bus = Bus(s, settings.site, sealer=sealer)
            service = Service(
                build(bus), bus=bus, session=s, grace_s=grace_s, duration=duration, name=name,
                settle_heap=True,
            )  # fmt: skip
            service.install_signal_handlers()
            try:
                return await service.serve()
            finally:
                service.remove_signal_handlers()

    return asyncio.run(main())


@contextlib.contextmanager
def background(
    settings: ZenohSettings,
    build: Callable[[Bus], Sequence[Component]],
    *,
    grace_s: float = 2.0,
    ready_timeout: float = 10.0,
) -> Iterator[Service]:
    """Runs components on their own loop, session and thread while the block runs.

    For tests and scripts that drive a service from synchronous code (CLI handlers, plain
    zenoh clients): the block starts once startup succeeded, and leaving it stops the
    service the way a signal would, within the grace period.
    """
    box: dict[str, object] = {}
    started = threading.Event()

    def target() -> None:
        async def main() -> int:
            with session(settings) as s:
                bus = Bus(s, settings.site)
                service = Service(
                    build(bus), bus=bus, session=s, grace_s=grace_s, name="background"
                )
                box["service"], box["loop"] = service, asyncio.get_running_loop()
                started.set()
                return await service.serve()

        try:
            box["rc"] = asyncio.run(main())
        except BaseException as exc:  # reported to the caller, not lost in the thread
            box["error"] = exc
        finally:
            started.set()

    thread = threading.Thread(target=target, name="cellfleet-background", daemon=True)
    thread.start()
    started.wait(ready_timeout)
    service = box.get("service")
    if not isinstance(service, Service):
        thread.join(ready_timeout)
        raise RuntimeError(f"background service did not start: {box.get('error')!r}")
    try:
        service.settled.wait(ready_timeout)
        if not service.ready.is_set():
            raise RuntimeError("background service startup failed or timed out")
        yield service
    finally:
        loop = cast(asyncio.AbstractEventLoop, box["loop"])
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(service.handle_exit)
        thread.join(grace_s + 5.0)
        if thread.is_alive():
            raise RuntimeError("background service did not stop")

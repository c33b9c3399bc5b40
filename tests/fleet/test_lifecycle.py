"""startup -> main_loop -> shutdown: hooks driven directly, and real processes with signals."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from control.messages import MissionState, WheelCommand
from fleet.bus import Bus
from fleet.lifecycle import FORCED_EXIT_CODE, Component, Service
from fleet.session import free_tcp_endpoint, loopback, open_session, session

ROOT = Path(__file__).resolve().parents[2]
SITE = "life"


class Recorder:
    """A component that logs its phases; options make it fail or hang."""

    def __init__(
        self,
        name: str,
        log: list[str],
        *,
        fail_startup=False,
        fail_run=False,
        finish=False,
        hang_shutdown=False,
    ) -> None:
        self.name, self.log = name, log
        self.fail_startup, self.fail_run, self.finish = fail_startup, fail_run, finish
        self.hang_shutdown = hang_shutdown

    async def startup(self) -> None:
        self.log.append(f"start {self.name}")
        if self.fail_startup:
            raise RuntimeError("cannot start")

    async def run(self) -> None:
        self.log.append(f"run {self.name}")
        if self.fail_run:
            raise RuntimeError("broken")
        if self.finish:
            return
        await asyncio.Event().wait()

    async def shutdown(self) -> None:
        self.log.append(f"stop {self.name}")
        if self.hang_shutdown:
            await asyncio.sleep(3600)


def test_recorder_is_a_component():
    assert isinstance(Recorder("x", []), Component)


async def started(service: Service) -> asyncio.Future[int]:
    task = asyncio.ensure_future(service.serve())
    await asyncio.to_thread(service.settled.wait, 5.0)
    return task


async def test_stop_request_shuts_down_in_reverse_order_and_exits_0():
    log: list[str] = []
    service = Service([Recorder("a", log), Recorder("b", log)], grace_s=1.0)
    task = await started(service)
    assert service.ready.is_set()
    await asyncio.sleep(0)
    service.handle_exit()
    assert await asyncio.wait_for(task, 2.0) == 0
    assert log == ["start a", "start b", "run a", "run b", "stop b", "stop a"]


async def test_a_failing_run_stops_everything_with_exit_1():
    log: list[str] = []
    service = Service([Recorder("a", log), Recorder("b", log, fail_run=True)], grace_s=1.0)
    assert await asyncio.wait_for(service.serve(), 2.0) == 1
    assert log[-2:] == ["stop b", "stop a"]


async def test_a_failing_startup_shuts_down_what_started_and_skips_the_rest():
    log: list[str] = []
    service = Service(
        [Recorder("a", log), Recorder("b", log, fail_startup=True), Recorder("c", log)], grace_s=1.0
    )
    assert await asyncio.wait_for(service.serve(), 2.0) == 1
    assert log == ["start a", "start b", "stop b", "stop a"]
    assert service.settled.is_set() and not service.ready.is_set()


async def test_components_that_finish_end_the_service_and_duration_bounds_it():
    log: list[str] = []
    assert await asyncio.wait_for(Service([Recorder("a", log, finish=True)]).serve(), 2.0) == 0
    t0 = time.monotonic()
    assert await asyncio.wait_for(Service([Recorder("b", log)], duration=0.2).serve(), 2.0) == 0
    assert 0.15 < time.monotonic() - t0 < 1.5


async def test_no_components_waits_for_a_stop_like_a_router():
    t0 = time.monotonic()
    assert await asyncio.wait_for(Service([], duration=0.2).serve(), 2.0) == 0
    assert time.monotonic() - t0 >= 0.15


async def test_a_hanging_shutdown_is_cut_at_the_grace_period():
    log: list[str] = []
    service = Service([Recorder("a", log), Recorder("b", log, hang_shutdown=True)], grace_s=0.3)
    task = await started(service)
    t0 = time.monotonic()
    service.handle_exit()
    assert await asyncio.wait_for(task, 2.0) == 0
    assert 0.25 < time.monotonic() - t0 < 1.5
    assert log[-2:] == ["stop b", "stop a"] or log[-1] == "stop b"


async def test_second_exit_request_forces_without_waiting_for_grace():
    log: list[str] = []
    service = Service([Recorder("a", log, hang_shutdown=True)], grace_s=30.0)
    task = await started(service)
    service.handle_exit()
    await asyncio.sleep(0.05)
    t0 = time.monotonic()
    service.handle_exit()  # "second Ctrl-C"
    assert await asyncio.wait_for(task, 2.0) == FORCED_EXIT_CODE
    assert time.monotonic() - t0 < 1.0 and service.force_exit


async def test_shutdown_publishes_before_the_session_closes():
    """What a controller does: command stop in shutdown(); the command reaches the bus."""
    ep = free_tcp_endpoint()
    with session(loopback(ep, listen=True, site=SITE)) as s_obs:
        obs = Bus(s_obs, SITE)
        cmds = obs.inbox(obs.keys.robot_cmd(5), WheelCommand)
        obs.token("test", "observer")
        s_ctl = open_session(loopback(ep, listen=False, site=SITE))  # the Service closes it
        bus = Bus(s_ctl, SITE)

        class StopOnExit:
            name = "controller"

            async def startup(self) -> None:
                self.pub = bus.publisher(bus.keys.robot_cmd(5), WheelCommand)
                await bus.wait_alive("test", "observer")

            async def run(self) -> None:
                await asyncio.Event().wait()

            async def shutdown(self) -> None:
                self.pub.put(WheelCommand.stop(5, seq=99, t=1.0))

        service = Service([StopOnExit()], bus=bus, session=s_ctl, grace_s=1.0)
        task = await started(service)
        service.handle_exit()
        assert await asyncio.wait_for(task, 2.0) == 0
        assert s_ctl.is_closed()
        await cmds.wait_for(lambda: len(cmds) == 1, 5.0, "the stop command")
        stop = cmds.get_nowait().value
        assert (stop.seq, stop.u_left, stop.u_right) == (99, 0.0, 0.0)
        obs.close()


# ---------------------------------------------------------------------- real processes


@contextlib.contextmanager
def spawned(*args: str) -> Iterator[subprocess.Popen[str]]:
    """A Python subprocess with piped output; killed (if still there) and reaped on exit."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    ) as proc:
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=5.0)


async def test_mission_service_process_exits_0_quickly_on_sigterm_and_cancels_missions():
    ep = free_tcp_endpoint()
    with session(loopback(ep, listen=True, site=SITE)) as s:
        bus = Bus(s, SITE)
        alive = bus.alive("missions", "*")
        states = bus.latest(bus.keys.mission_state("*"), MissionState)
        args = ("-m", "fleet.mission_service", "--robots", "1", "--site", SITE, "--connect", ep)
        with spawned(*args) as proc:
            await alive.wait_present("missions", "0", timeout=15.0)
            hold = {"kind": "hold", "point": [10, 10]}
            mission = {"id": "p1", "robots": [1], "trajectory": hold}
            (reply,) = await bus.get(
                bus.keys.missions(), MissionState, payload=json.dumps(mission).encode()
            )
            assert reply.value.status == "underway"
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)

            def canceled() -> bool:
                state = states.get(bus.keys.mission_state("p1"))
                return state is not None and state.status == "canceled"

            await states.wait_for(canceled, 5.0, "p1 canceled at shutdown")
            await alive.wait_absent("missions", "0", timeout=5.0)
            rc = await asyncio.to_thread(proc.wait, 5.0)
            assert rc == 0
            assert time.monotonic() - t0 < 3.0
        bus.close()


SCRIPT = textwrap.dedent("""
    import asyncio, sys
    from fleet.lifecycle import run_components
    from fleet.session import loopback

    class Stuck:
        name = "stuck"
        async def startup(self):
            print("ready", flush=True)
        async def run(self):
            await asyncio.Event().wait()
        async def shutdown(self):
            print("shutting down", flush=True)
            await asyncio.sleep(3600)

    sys.exit(run_components(loopback(sys.argv[1], listen=True), lambda bus: [Stuck()],
                            grace_s=60.0))
""")


def test_second_sigint_forces_a_stuck_process_out():
    with spawned("-c", SCRIPT, free_tcp_endpoint()) as proc:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGINT)
        assert proc.stdout.readline().strip() == "shutting down"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5.0) == FORCED_EXIT_CODE
        assert time.monotonic() - t0 < 3.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_idle_process_exits_0_on_one_signal(sig):
    script = SCRIPT.replace("await asyncio.sleep(3600)", "pass")
    with spawned("-c", script, free_tcp_endpoint()) as proc:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(sig)
        assert proc.wait(5.0) == 0


def test_a_settled_heap_is_frozen_before_the_components_run_and_keeps_no_garbage():
    """``settle_heap``: the start-up's garbage is collected, the survivors are frozen (full
    collections later walk only what the run makes), and it happens before ``run``."""
    code = textwrap.dedent(
        """
        import asyncio, gc, json, weakref
        from fleet.lifecycle import Service

        class Cycle:
            pass

        class Probe:
            name = "probe"
            async def startup(self):
                junk = Cycle(); junk.me = junk  # start-up garbage: a cycle only gc frees
                self.junk = weakref.ref(junk)
            async def run(self):
                self.seen = (gc.get_freeze_count(), self.junk() is None)
            async def shutdown(self):
                pass

        probe = Probe()
        asyncio.run(Service([probe], duration=0.2, settle_heap=True).serve())
        plain = Probe()
        gc.unfreeze()
        asyncio.run(Service([plain], duration=0.2).serve())
        print(json.dumps({"settled": probe.seen, "plain": plain.seen}))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True)  # fmt: skip
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    frozen, collected = seen["settled"]
    assert frozen > 10_000 and collected  # modules and all: frozen; the cycle: freed first
    assert seen["plain"][0] == 0  # without it nothing is frozen

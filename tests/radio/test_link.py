"""The radio gateway over real serial ports: ptys joined by a throttled relay (``PtyRadio``),
raw ptys, and ``socket://``; the simulated firmware reads the bytes on the far side.

Timing assertions here are safety bounds the issue states (stop within ttl + one period,
stop-all within 500 ms), each with the slack of one relay hop named where it is added.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import threading
import time
import tty
from pathlib import Path

import msgspec
import pytest

from radio.codec import FrameDecoder, Stop, StopAll, Wheels, encode, pwm_from_u
from radio.gateway import RadioGateway
from radio.scheduler import CapacityError, ConfigError, assign_addresses
from sim.firmware import PtyRadio, SimFirmware

HOP_SLACK_S = 0.03  # relay thread + reader thread wake-ups between the gateway and firmware


async def eventually(predicate, timeout: float, step: float = 0.005) -> bool:
    """Waits (bounded) for a condition owned by another thread."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        await asyncio.sleep(step)
    return predicate()


def command(rid, seq, u_left, u_right, ttl_ms=300.0):
    now = time.time()
    return {
        "rid": rid,
        "seq": seq,
        "t": now,
        "t_frame": now - 0.02,
        "u_left": u_left,
        "u_right": u_right,
        "ttl_ms": ttl_ms,
    }


def u_of(rid):
    return (rid % 17) / 20.0, -(rid % 13) / 20.0


async def drive(gateways, rids, rate_hz: float, stop: asyncio.Event, ttl_ms=300.0):
    """A stand-in for the controllers: fresh commands for every robot at rate_hz."""
    seq = 0
    while not stop.is_set():
        for rid in rids:
            left, right = u_of(rid)
            for gw in gateways:
                if rid in gw.addresses:
                    gw.submit(command(rid, seq, left, right, ttl_ms))
        seq += 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), 1.0 / rate_hz)


@contextlib.asynccontextmanager
async def running(gw: RadioGateway):
    stop = asyncio.Event()
    task = asyncio.create_task(gw.run(stop))
    try:
        assert await gw.wait_connected(3.0), gw.stats()["link"]
        yield stop
    finally:
        stop.set()
        await asyncio.wait_for(task, 3.0)


@pytest.fixture
def radio(tmp_path):
    with PtyRadio(115200, link_dir=tmp_path, name="radio0") as r:
        yield r


async def test_16_robots_50hz_115200_no_frame_lost(radio):
    addresses = {rid: rid - 1 for rid in range(1, 17)}
    published = []
    gw = RadioGateway(
        "radio0",
        radio.host_port,
        addresses,
        baud=115200,
        rate_hz=50.0,
        on_stats=published.append,
        stats_period_s=0.25,
    )
    with SimFirmware(radio.robot_port, baud=115200, log_events=False) as fw:
        async with running(gw) as _:
            stop_driver = asyncio.Event()
            driver = asyncio.create_task(drive([gw], list(addresses), 50.0, stop_driver))
            expected = {addr: u_of(rid) for rid, addr in addresses.items()}

            def all_driven(core):
                return all(
                    tuple(core.pwm[a]) == (pwm_from_u(l_), pwm_from_u(r_))
                    for a, (l_, r_) in expected.items()
                )

            assert await asyncio.to_thread(fw.wait_until, all_driven, 2.0)
            await asyncio.sleep(1.5)  # run at full load for a while before measuring
            stats = gw.stats()
            stop_driver.set()
            await driver
        # run() has returned: stop-all written; wait for the firmware to see it
        assert await asyncio.to_thread(fw.wait_until, lambda c: c.stop_alls >= 3, 2.0)
        snap = fw.snapshot()
        final = gw.stats()
    per_robot = final["per_robot"]
    for rid, addr in addresses.items():
        robot = per_robot[str(rid)]  # frames a stop-all overtook never left: not lost
        assert snap["frames"][addr] == robot["frames"] - robot["superseded"], (rid, robot)
        # ~80 frames in ~1.6 s at 50 Hz; a loaded machine sends fewer, none may be lost
        assert per_robot[str(rid)]["frames"] >= 40
    assert snap["lost"].sum() == 0
    assert snap["decoder"]["crc_errors"] == snap["decoder"]["cobs_errors"] == 0
    assert snap["decoder"]["malformed"] == snap["decoder"]["overflows"] == 0
    assert final["frames_dropped"] == 0 and final["link"]["dropped_overflow"] == 0
    assert snap["wheels"].max() == 0.0 and snap["timeouts"].sum() == 0
    assert stats["link_utilisation"] == pytest.approx(16 * 50 * 11 * 10 / 115200)
    # what went on the wire: never more than the schedule, and the link was really loaded
    # (a loaded machine drives fewer steps a second: CI read 0.67 of 0.76 on a slow VM)
    assert 0.25 <= stats["measured_utilisation"] <= stats["link_utilisation"] + 0.08
    assert final["shutdown_stop_all_written"] is True
    assert published and msgspec.json.decode(msgspec.json.encode(published[-1]))["robots"] == 16
    print(
        f"\n16 robots x 50 Hz @115200: utilisation configured {stats['link_utilisation']:.3f},"
        f" measured {stats['measured_utilisation']:.3f}, frames {final['frames_sent']}"
    )


async def test_stale_command_stop_within_ttl_plus_one_period(radio):
    rate_hz, ttl_ms = 20.0, 150.0
    gw = RadioGateway("radio0", radio.host_port, {1: 4, 2: 5}, rate_hz=rate_hz)
    with SimFirmware(radio.robot_port) as fw:
        async with running(gw):
            t_submit = time.monotonic()
            assert gw.submit(command(1, 1, 0.4, 0.4, ttl_ms=ttl_ms)) == "accepted"

            def stopped_after_driving(core):
                kinds = [e.kind for e in core.events if e.addr == 4]
                return "wheels" in kinds and kinds[-1] == "stop"

            assert await asyncio.to_thread(fw.wait_until, stopped_after_driving, 2.0)
            with fw.lock:
                events = [e for e in fw.core.events if e.addr == 4]
    last_wheels = max(e.t for e in events if e.kind == "wheels")
    first_stop = min(e.t for e in events if e.kind == "stop" and e.t > last_wheels)
    delay = first_stop - t_submit
    assert ttl_ms / 1000 <= delay <= ttl_ms / 1000 + 1 / rate_hz + HOP_SLACK_S, delay
    assert gw.stats()["per_robot"]["1"]["ttl_stops"] == 1
    print(f"\nstale -> stop on the wire after {delay * 1000:.1f} ms (ttl 150 + period 50)")


async def test_session_lost_stop_all_within_500ms(radio):
    addresses = {10: 0, 11: 1, 12: 2, 13: 3}
    gw = RadioGateway("radio0", radio.host_port, addresses, rate_hz=50.0)
    with SimFirmware(radio.robot_port) as fw:
        async with running(gw):
            for rid in addresses:
                gw.submit(command(rid, 1, 0.5, 0.5, ttl_ms=1000.0))
            assert await asyncio.to_thread(
                fw.wait_until, lambda c: bool((c.pwm[:4] == pwm_from_u(0.5)).all()), 2.0
            )
            # zenoh reports the loss on its own thread
            t_lost = time.monotonic()
            caller = threading.Thread(target=gw.on_session_lost)
            caller.start()
            caller.join()
            assert await asyncio.to_thread(fw.wait_until, lambda c: c.stop_alls >= 1, 1.0)
            await asyncio.sleep(0.2)  # commands (ttl 1 s) are still "fresh": must not resume
            with fw.lock:
                events = list(fw.core.events)
                wheels = fw.core.wheels.copy()
    t_stop_all = min(e.t for e in events if e.kind == "stop_all")
    assert t_stop_all - t_lost < 0.5
    after = [e for e in events if e.t > t_stop_all and e.addr >= 0]
    assert after and all(e.kind == "stop" for e in after)
    assert not wheels.any()
    assert gw.stats()["session_losses"] == 1
    print(f"\nsession lost -> stop-all on the wire after {(t_stop_all - t_lost) * 1000:.1f} ms")


@pytest.fixture
def raw_pty():
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        with contextlib.suppress(OSError):
            os.close(fd)


def read_all(master: int) -> bytes:
    out = b""
    while True:
        try:
            data = os.read(master, 65536)
        except BlockingIOError:
            return out
        if not data:
            return out
        out += data


@pytest.mark.parametrize("how", ["stop_event", "cancel"])
async def test_shutdown_writes_stop_all_before_returning(raw_pty, how):
    master, path = raw_pty
    gw = RadioGateway("radio0", path, {1: 0, 2: 1}, rate_hz=50.0)
    stop = asyncio.Event()
    task = asyncio.create_task(gw.run(stop))
    assert await gw.wait_connected(3.0)
    gw.submit(command(1, 1, 0.3, -0.3, ttl_ms=1000.0))
    gw.submit(command(2, 1, -1.0, 1.0, ttl_ms=1000.0))
    await eventually(lambda: gw.stats()["frames_sent"] >= 10, 2.0)
    if how == "cancel":
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    else:
        stop.set()
        await task
    frames = FrameDecoder().feed(read_all(master))  # bytes already in the pty when run ends
    assert any(isinstance(f, Wheels) for f in frames)
    assert frames[-3:] == [StopAll(0), StopAll(1), StopAll(2)]
    assert gw.stats()["shutdown_stop_all_written"] is True


async def test_non_finite_command_never_reaches_the_wire(raw_pty):
    master, path = raw_pty
    gw = RadioGateway("radio0", path, {7: 3}, rate_hz=50.0)
    async with running(gw):
        gw.submit(command(7, 1, 0.2, 0.2))
        assert await eventually(lambda: gw.stats()["per_robot"]["7"]["wheels_frames"] >= 2, 2)
        stops_before = gw.stats()["per_robot"]["7"]["stop_frames"]  # before the first command
        gw.submit(command(7, 2, math.nan, 0.2))
        gw.submit(command(7, 3, 0.1, math.inf))
        assert await eventually(
            lambda: gw.stats()["per_robot"]["7"]["stop_frames"] >= stops_before + 3, 2.0
        )
        stats = gw.stats()
    frames = FrameDecoder().feed(read_all(master))
    unicast = [f for f in frames if not isinstance(f, StopAll)][stops_before:]
    assert isinstance(unicast[0], Wheels)
    first_stop = next(i for i, f in enumerate(unicast) if isinstance(f, Stop))
    assert all(isinstance(f, Wheels) and f.left == pwm_from_u(0.2) for f in unicast[:first_stop])
    assert all(isinstance(f, Stop) for f in unicast[first_stop:])
    assert stats["commands"]["nonfinite"] == 2


async def test_reconnects_after_the_port_vanishes_and_robots_resume(radio):
    addresses = {1: 0, 2: 1, 3: 2}
    gw = RadioGateway(
        "radio0",
        radio.host_port,
        addresses,
        rate_hz=50.0,
        link_options={"backoff_initial": 0.02, "backoff_max": 0.2},
    )
    expected = {addr: u_of(rid) for rid, addr in addresses.items()}

    def driven(core):
        return all(
            tuple(core.pwm[a]) == (pwm_from_u(l_), pwm_from_u(r_)) and not core.timed_out[a]
            for a, (l_, r_) in expected.items()
        )

    with SimFirmware(radio.robot_port) as fw:
        async with running(gw):
            stop_driver = asyncio.Event()
            driver = asyncio.create_task(drive([gw], list(addresses), 25.0, stop_driver))
            try:
                assert await asyncio.to_thread(fw.wait_until, driven, 2.0)
                radio.unplug()  # the dongle is pulled out under the gateway
                assert await eventually(lambda: not gw.link.connected, 2.0)
                # the robots stop by themselves: no valid frame for 500 ms
                assert await asyncio.to_thread(
                    fw.wait_until, lambda c: bool(c.timed_out[:3].all()), 2.0
                )
                await eventually(lambda: gw.stats()["link"]["open_failures"] >= 2, 2.0)
                radio.replug()
                assert await gw.wait_connected(3.0)
                assert await asyncio.to_thread(fw.wait_until, driven, 2.0)
            finally:
                stop_driver.set()
                await driver
            link = gw.stats()["link"]
        with fw.lock:
            events = list(fw.core.events)
    assert link["reconnects"] >= 1 and link["disconnects"] >= 1 and link["open_failures"] >= 1
    for addr in range(3):
        mine = [e for e in events if e.addr == addr]
        k = next(i for i, e in enumerate(mine) if e.kind == "timeout")
        silent = mine[k].t - mine[k - 1].t  # from the last frame before the outage
        assert 0.5 <= silent <= 0.5 + 0.02 + HOP_SLACK_S, silent  # + one ticker period
        assert any(e.kind == "wheels" for e in mine[k + 1 :])  # resumed


async def test_socket_port_that_never_opens_then_appears():
    with socket.socket() as probe:  # a free port with nobody listening (yet)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    gw = RadioGateway(
        "radio0",
        f"socket://127.0.0.1:{port}",
        {5: 5},
        rate_hz=50.0,
        link_options={"backoff_initial": 0.02, "backoff_max": 0.1},
    )
    stop = asyncio.Event()
    task = asyncio.create_task(gw.run(stop))
    try:
        assert await eventually(lambda: gw.stats()["link"]["open_failures"] >= 3, 3.0)
        stats = gw.stats()
        assert stats["connected"] is False and "open" in stats["link"]["last_error"]
        gw.submit(command(5, 1, 0.25, 0.5, ttl_ms=5000.0))
        with socket.create_server(("127.0.0.1", port)) as server:
            server.settimeout(3.0)
            for _connection in range(2):  # connect, drop the radio server side, reconnect
                conn, _ = await asyncio.to_thread(server.accept)
                with conn:
                    conn.settimeout(2.0)
                    decoder, frames = FrameDecoder(), []
                    while len([f for f in frames if isinstance(f, Wheels)]) < 5:
                        frames += decoder.feed(await asyncio.to_thread(conn.recv, 4096))
                assert Wheels(5, frames[-1].seq, pwm_from_u(0.25), pwm_from_u(0.5)) in frames
            assert await eventually(lambda: gw.stats()["link"]["reconnects"] >= 1, 2.0)
    finally:
        stop.set()
        await asyncio.wait_for(task, 3.0)


async def test_spy_url_logs_the_traffic(raw_pty, tmp_path):
    master, path = raw_pty
    log = tmp_path / "spy.txt"
    gw = RadioGateway("radio0", f"spy://{path}?file={log}", {1: 0}, rate_hz=50.0)
    async with running(gw):
        gw.submit(command(1, 1, 0.5, 0.5))
        assert await eventually(lambda: gw.stats()["frames_sent"] >= 3, 2.0)
    frames = FrameDecoder().feed(read_all(master))
    wheels = Wheels(0, 1, 16384, 16384)
    assert wheels in frames
    text = log.read_text()  # pyserial's hexdump of every write: 8 bytes per group
    first_group = " ".join(f"{b:02X}" for b in encode(wheels)[:8])
    assert any(" TX " in line and first_group in line for line in text.splitlines()), text


async def test_fleet_larger_than_16_over_two_radios(tmp_path):
    rids = list(range(101, 121))  # 20 robots
    maps = assign_addresses(rids)
    assert [len(m) for m in maps] == [16, 4]
    with contextlib.ExitStack() as stack:
        radios = [
            stack.enter_context(PtyRadio(115200, link_dir=tmp_path, name=f"radio{k}"))
            for k in range(2)
        ]
        firmwares = [
            stack.enter_context(SimFirmware(r.robot_port, reply="telemetry", log_events=False))
            for r in radios
        ]
        gws = [
            RadioGateway(f"radio{k}", radios[k].host_port, maps[k], rate_hz=50.0, reply_every=5)
            for k in range(2)
        ]
        async with running(gws[0]), running(gws[1]):
            stop_driver = asyncio.Event()
            driver = asyncio.create_task(drive(gws, rids, 25.0, stop_driver))
            try:
                for gw, fw in zip(gws, firmwares, strict=True):
                    want = {a: u_of(rid) for rid, a in gw.addresses.items()}
                    assert await asyncio.to_thread(
                        fw.wait_until,
                        lambda c, want=want: all(
                            tuple(c.pwm[a]) == (pwm_from_u(x), pwm_from_u(y))
                            for a, (x, y) in want.items()
                        ),
                        2.0,
                    )
                    # robots not on this radio never get a frame on it
                    assert not fw.snapshot()["frames"][len(want) :].any()
                assert await eventually(
                    lambda: all(
                        (r := gws[0].stats()["per_robot"][str(rid)]["reply"]) is not None
                        and r["u_left"] == pytest.approx(u_of(rid)[0], abs=1e-4)
                        for rid in maps[0]
                    ),
                    2.0,
                )
            finally:
                stop_driver.set()
                await driver
        assert gws[1].stats()["commands"]["unknown_rid"] == 0


def test_capacity_refused_at_start(tmp_path):
    port = str(tmp_path / "no-such-port")
    with pytest.raises(CapacityError) as info:
        RadioGateway("radio0", port, {r: r for r in range(16)}, baud=57600, rate_hz=50.0)
    assert info.value.field == "baud"
    with pytest.raises(ConfigError) as info:
        RadioGateway("radio/0", port, {1: 0})
    assert info.value.field == "name"
    with pytest.raises(ConfigError) as info:
        RadioGateway("radio0", port, {1: 0, 2: 0})
    assert info.value.field == "addresses.2"
    assert not os.path.exists(port)


GATEWAY_PROCESS = """
import asyncio, signal, sys, time
from radio.gateway import RadioGateway

async def main():
    gw = RadioGateway("radio0", sys.argv[1], {1: 0, 2: 1}, rate_hz=50.0)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    task = asyncio.create_task(gw.run(stop))
    await gw.wait_connected(3.0)
    now = time.time()
    for rid in (1, 2):
        gw.submit({"rid": rid, "seq": 1, "t": now, "t_frame": now, "u_left": 0.7,
                   "u_right": 0.7, "ttl_ms": 60000.0})
    print("ready", flush=True)
    await task

asyncio.run(main())
"""


async def test_process_exit_on_sigterm_leaves_stop_all_on_the_wire(raw_pty):
    """The whole process: SIGTERM -> stop event -> stop-all written -> exit 0."""
    import signal
    import sys

    master, path = raw_pty
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-c",
        GATEWAY_PROCESS,
        path,
        stdout=asyncio.subprocess.PIPE,
        cwd=Path(__file__).resolve().parents[2],  # the repository root: radio is importable
    )
    try:
        line = await asyncio.wait_for(proc.stdout.readline(), 10.0)
        assert line.strip() == b"ready"
        decoder, frames = FrameDecoder(), []
        while sum(isinstance(f, Wheels) for f in frames) < 4:  # the robots are driven
            assert await eventually(lambda: bool(select_readable(master)), 2.0)
            frames += decoder.feed(read_all(master))
        proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(proc.wait(), 5.0) == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    frames += decoder.feed(read_all(master))  # what the process left in the pty
    assert frames[-3:] == [StopAll(0), StopAll(1), StopAll(2)]
    assert {f.addr for f in frames if isinstance(f, Wheels) and f.left == pwm_from_u(0.7)} == {0, 1}


def select_readable(fd: int) -> bool:
    import select

    return bool(select.select([fd], [], [], 0)[0])


def test_a_missing_device_is_logged_with_its_path_retried_and_reported_down(tmp_path, caplog):
    """The dongle not plugged in: one warning (path, reason, retry period), stats say down
    and count the attempts; plugged in, the link opens by itself and says so."""
    from radio.serial_link import SerialLink

    device = tmp_path / "ttyCELLFLEET-missing"
    caplog.set_level("WARNING", logger="cellfleet.radio.link")
    link = SerialLink(str(device), 115200, backoff_initial=0.02, backoff_max=0.1, name="r0")
    link.start()
    pty = None
    try:
        deadline = time.monotonic() + 3.0
        while link.stats()["open_failures"] < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        stats = link.stats()
        assert stats["state"] == "down" and not stats["connected"] and stats["open_failures"] >= 5
        assert stats["retry_s"] == 0.1 and stats["down_s"] > 0 and "open:" in stats["last_error"]
        assert not link.send(b"\x01") and link.stats()["dropped_offline"] == 1  # nothing queued
        down = [r.getMessage() for r in caplog.records]
        assert len(down) == 1, down  # once per outage, not once per attempt
        assert f"cannot open {device}" in down[0] and "retrying every 0.1 s" in down[0]
        pty = PtyRadio(115200, link_dir=tmp_path, name=device.name)
        assert link.wait_connected(3.0)
        stats = link.stats()
        assert stats["state"] == "up" and stats["retry_s"] is None and stats["down_s"] is None
        deadline = time.monotonic() + 1.0  # logged just after the port is handed over
        while "open again" not in caplog.records[-1].getMessage() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "open again" in caplog.records[-1].getMessage()
    finally:
        link.close()
        if pty is not None:
            pty.close()


def test_bytes_the_os_cannot_take_at_once_go_through_the_writer_in_order(raw_pty):
    """Sent while the port is idle, bytes go to the OS from the sender's thread; once the
    pty's buffer is full (nobody reads the far end) the rest queues for the writer thread.
    Either way every byte arrives, in order, once the far end reads."""
    from radio.serial_link import SerialLink

    master, path = raw_pty
    link = SerialLink(path, 115200, queue_limit=10_000)
    with link:
        assert link.wait_connected(3.0)
        time.sleep(0.05)
        read_all(master)  # the resync byte written on open
        chunks = [bytes([k % 251]) * 97 for k in range(400)]  # ~39 KB: far past the buffer
        assert all(link.send(c) for c in chunks)
        assert link.stats()["queued"] > 0  # the OS stopped taking them: the writer holds some
        got = b""
        deadline = time.monotonic() + 10.0
        while len(got) < sum(map(len, chunks)) and time.monotonic() < deadline:
            got += read_all(master)
            time.sleep(0.002)
        assert got == b"".join(chunks)
        assert link.flush(2.0)
        stats = link.stats()
    assert stats["bytes_written"] == 1 + len(got) and stats["write_errors"] == 0  # + resync

"""Simulated robot firmware: the pure core with injected time, then the I/O shell reading real
serial ports (a raw pty written by the test, ``socket://``, a noisy ``PtyRadio``)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import threading
import time
import tty

import numpy as np
import pytest

from radio.codec import (
    Ack,
    Fleet,
    FrameDecoder,
    Status,
    Stop,
    StopAll,
    Telemetry,
    Wheels,
    encode,
    pwm_from_u,
)
from radio.gateway import RadioGateway
from sim.firmware import FIRMWARE_TIMEOUT_S, FirmwareCore, PtyRadio, SimFirmware


# -- pure core ------------------------------------------------------------------------------
def test_applies_only_its_addresses():
    core = FirmwareCore(addresses=[2, 3])
    core.handle(Wheels(2, 0, 16384, -32767), now=1.0)
    core.handle(Wheels(5, 0, 32767, 32767), now=1.0)  # no robot 5 on this radio
    assert core.wheels[2] == pytest.approx([0.5, -1.0], abs=1e-4)
    assert not core.wheels[[0, 1, 3, 5]].any()
    assert core.frames[2] == 1 and core.frames[5] == 0
    core.handle(Stop(2, 1), now=1.1)
    assert not core.wheels[2].any() and core.stop_frames[2] == 1


def test_timeout_stops_after_500ms_without_valid_frame():
    core = FirmwareCore(addresses=[0, 1])
    assert core.timed_out[[0, 1]].all()  # stopped at power-up
    core.handle(Wheels(0, 0, 1000, 1000), now=10.0)
    core.handle(Wheels(1, 0, 2000, 2000), now=10.3)
    assert core.tick(10.0 + FIRMWARE_TIMEOUT_S - 1e-6) == []
    assert core.tick(10.0 + FIRMWARE_TIMEOUT_S + 1e-6) == [0]
    assert core.pwm[0].tolist() == [0, 0] and core.pwm[1].tolist() == [2000, 2000]
    assert core.tick(10.6) == []  # once
    assert core.tick(10.81) == [1]
    assert core.timeouts.tolist()[:2] == [1, 1]
    core.handle(Wheels(0, 1, 500, 500), now=11.0)  # resumes on the next valid frame
    assert not core.timed_out[0] and core.pwm[0].tolist() == [500, 500]


def test_frames_for_other_robots_do_not_feed_the_watchdog():
    core = FirmwareCore(addresses=[0, 1])
    core.handle(Wheels(0, 0, 1000, 1000), now=0.0)
    for k in range(10):
        core.handle(Wheels(1, k, 1, 1), now=0.1 * k)
    assert core.tick(0.95) == [0]


def test_stop_all_stops_everyone_and_counts_as_valid():
    core = FirmwareCore()
    for a in range(16):
        core.handle(Wheels(a, 0, 100 * (a + 1), 100), now=0.0)
    assert core.handle(StopAll(0), now=0.4) is None  # nobody answers a broadcast
    assert not core.pwm.any() and core.stop_alls == 1
    assert core.tick(0.8) == []  # the stop-all reset the timers
    assert len(core.tick(0.91)) == 16


def test_fleet_frame_each_robot_takes_its_slot():
    core = FirmwareCore(addresses=[1, 2, 7])
    frame = Fleet(0, 400, ((1, 16384, -16384), (2, 32767, 0), (9, 5, 5)))  # 9: not here
    assert core.handle(frame, now=1.0) is None  # a broadcast: nobody answers
    assert core.wheels[1] == pytest.approx([0.5, -0.5], abs=1e-4)
    assert core.pwm[2].tolist() == [32767, 0] and core.pwm[9].tolist() == [0, 0]
    assert core.fleet_frames[[1, 2, 7, 9]].tolist() == [1, 1, 0, 0]
    assert core.timed_out[7]  # no slot for 7: the frame is not for it
    assert core.frames[1] == 0  # unicast counters (and their seq) untouched


def test_fleet_ttl_stops_a_robot_before_the_500ms_timeout():
    core = FirmwareCore(addresses=[0, 1])
    core.handle(Fleet(0, 100, ((0, 1000, 1000), (1, 2000, 2000))), now=5.0)
    core.handle(Wheels(1, 0, 3000, 3000), now=5.05)  # a unicast frame: the 500 ms again
    assert core.tick(5.099) == []
    assert core.tick(5.101) == [0]  # the fleet frame's ttl, not 500 ms
    assert core.pwm[1].tolist() == [3000, 3000]
    assert core.tick(5.05 + FIRMWARE_TIMEOUT_S + 1e-6) == [1]
    core.handle(Fleet(1, 60000, ((0, 7, 7),)), now=6.0)  # a long ttl: capped at 500 ms
    assert core.tick(6.0 + FIRMWARE_TIMEOUT_S - 1e-6) == []
    assert core.tick(6.0 + FIRMWARE_TIMEOUT_S + 1e-6) == [0]


def test_broadcast_seq_gaps_are_counted():
    core = FirmwareCore(addresses=[3])
    for seq in [10, 11, 13]:
        core.handle(Fleet(seq, 100, ((3, 1, 1),)), now=0.0)
    core.handle(StopAll(14), now=0.0)
    assert core.broadcast_lost == 1


def test_seq_gaps_count_lost_frames_with_wraparound():
    core = FirmwareCore(addresses=[4])
    for seq in [250, 251, 252, 255, 0, 1, 5]:
        core.handle(Stop(4, seq), now=0.0)
    assert core.lost[4] == 2 + 3  # 253, 254 and 2, 3, 4


def test_replies_only_when_asked():
    core = FirmwareCore(addresses=[7], reply="telemetry", battery_mv=7200)
    assert core.handle(Wheels(7, 0, 300, -300), now=0.0) is None
    reply = core.handle(Wheels(7, 1, 300, -300, reply=True), now=0.01)
    assert reply == Telemetry(7, 0, 300, -300, 7200, 0)
    core.tick(1.0)  # times out: reported once in the next reply
    assert core.handle(Stop(7, 2, reply=True), now=1.1) == Telemetry(
        7, 1, 0, 0, 7200, int(Status.TIMED_OUT)
    )
    assert core.handle(Stop(7, 3, reply=True), now=1.2).status == 0
    acker = FirmwareCore(addresses=[7], reply="ack")
    assert acker.handle(Stop(7, 9, reply=True), now=0.0) == Ack(7, 0, 9, 0)
    silent = FirmwareCore(addresses=[7])
    assert silent.handle(Stop(7, 9, reply=True), now=0.0) is None


def test_up_frames_from_other_robots_ignored():
    core = FirmwareCore()
    assert core.handle(Telemetry(3, 0, 32767, 32767, 7000, 0), now=0.0) is None
    assert core.handle(Ack(3, 0, 0, 0), now=0.0) is None
    assert not core.pwm.any() and not core.frames.any()


def test_bad_configuration_named():
    with pytest.raises(ValueError, match="reply"):
        FirmwareCore(reply="yes")
    with pytest.raises(ValueError, match="addresses"):
        FirmwareCore(addresses=[16])


# -- shell over real ports --------------------------------------------------------------------
@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        with contextlib.suppress(OSError):
            os.close(fd)


def test_firmware_over_pty_applies_frames_and_times_out_by_itself(pty_pair):
    master, path = pty_pair
    applied = []
    with SimFirmware(path, addresses=[1, 2], on_wheels=lambda *a: applied.append(a)) as fw:
        assert fw.link.wait_connected(2.0)
        os.write(master, b"\x07garbage\x00" + encode(Wheels(1, 0, 32767, -16384)))
        assert fw.wait_until(lambda c: c.pwm[1].tolist() == [32767, -16384], 2.0)
        # the link goes silent: the robot must stop on its own
        assert fw.wait_until(lambda c: bool(c.timed_out[1]), 2.0)
        snap = fw.snapshot()
        events = list(fw.core.events)
    assert [e.kind for e in events] == ["wheels", "timeout"]
    silent = events[1].t - events[0].t
    assert FIRMWARE_TIMEOUT_S <= silent <= FIRMWARE_TIMEOUT_S + 0.02 + 0.03  # + one tick
    assert not snap["wheels"].any() and snap["timeouts"][1] == 1
    decoder = snap["decoder"]
    assert decoder["frames"] == 1
    assert decoder["crc_errors"] + decoder["cobs_errors"] + decoder["malformed"] == 1
    addrs = [a[0] for a in applied]
    assert addrs == [1, 1]  # the wheels, then the timeout's zero
    assert applied[0][1:3] == pytest.approx((1.0, -0.5), abs=1e-4)
    assert applied[1][1:3] == (0.0, 0.0)


def test_firmware_replies_over_pty(pty_pair):
    master, path = pty_pair
    os.set_blocking(master, False)
    with SimFirmware(path, addresses=[3], reply="telemetry") as fw:
        assert fw.link.wait_connected(2.0)
        os.write(master, b"\x00" + encode(Wheels(3, 0, 100, 200, reply=True)))
        assert fw.wait_until(lambda c: c.frames[3] == 1, 2.0)
        assert fw.link.flush(1.0)
        frames = []
        deadline = time.monotonic() + 2.0
        while not frames and time.monotonic() < deadline:
            with contextlib.suppress(BlockingIOError):
                frames = FrameDecoder().feed(os.read(master, 1024))
            if not frames:
                threading.Event().wait(0.01)
    assert frames == [Telemetry(3, 0, 100, 200, 7400, 0)]


def test_firmware_over_socket_url():
    with socket.create_server(("127.0.0.1", 0)) as server:
        port = server.getsockname()[1]
        server.settimeout(3.0)
        with SimFirmware(f"socket://127.0.0.1:{port}", addresses=[0]) as fw:
            conn, _ = server.accept()
            with conn:
                # pyserial's socket open discards what already arrived: send once it is up
                assert fw.link.wait_connected(2.0)
                conn.sendall(b"\x00" + encode(Wheels(0, 0, -1000, 1000)))
                assert fw.wait_until(lambda c: c.pwm[0].tolist() == [-1000, 1000], 2.0)


async def test_noisy_radio_never_applies_a_value_that_was_not_sent(tmp_path):
    """Bit errors on the air (seeded): frames with errors are dropped, never applied."""
    commanded = {rid: (0.1 * rid, -0.05 * rid) for rid in range(1, 7)}
    allowed = {
        rid - 1: {(pwm_from_u(l_), pwm_from_u(r_)), (0, 0)} for rid, (l_, r_) in commanded.items()
    }
    applied: list[tuple[int, int, int]] = []

    def record(addr, u_left, u_right, now):
        applied.append((addr, round(u_left * 32767), round(u_right * 32767)))

    rng = np.random.default_rng(7)
    with (
        PtyRadio(115200, link_dir=tmp_path, noise=0.02, rng=rng) as radio,
        SimFirmware(radio.robot_port, on_wheels=record, log_events=False) as fw,
    ):
        gw = RadioGateway("radio0", radio.host_port, {r: r - 1 for r in commanded}, rate_hz=50.0)
        stop = asyncio.Event()
        task = asyncio.create_task(gw.run(stop))
        try:
            assert await gw.wait_connected(3.0)
            for seq in range(40):
                for rid, (u_l, u_r) in commanded.items():
                    now = time.time()
                    gw.submit(
                        {
                            "rid": rid,
                            "seq": seq,
                            "t": now,
                            "t_frame": now,
                            "u_left": u_l,
                            "u_right": u_r,
                            "ttl_ms": 300.0,
                        }
                    )
                await asyncio.sleep(0.02)
        finally:
            stop.set()
            await task
        snap = fw.snapshot()
    print(f"\nnoisy radio: {radio.stats}, decoder {snap['decoder']}, lost {snap['lost'].sum()}")
    assert radio.stats["flipped"] > 20
    errors = snap["decoder"]
    assert errors["crc_errors"] + errors["cobs_errors"] + errors["overflows"] > 10
    assert snap["lost"].sum() > 0  # the dropped frames show up as seq gaps
    # the stop-all at shutdown zeroes all 16 addresses; nothing else may ever be applied
    assert applied and all((l_, r_) in allowed.get(a, {(0, 0)}) for a, l_, r_ in applied)
    driven = {a for a, l_, r_ in applied if (l_, r_) != (0, 0)}
    assert driven == set(allowed)


def test_the_event_log_is_bounded_so_a_long_run_does_not_grow():
    from sim.firmware import EVENTS_KEPT, FirmwareCore

    core = FirmwareCore([1])
    for k in range(EVENTS_KEPT + 500):
        core._log(float(k), 1, "wheels", k)
    assert len(core.events) == EVENTS_KEPT and core.events[-1].seq == EVENTS_KEPT + 499

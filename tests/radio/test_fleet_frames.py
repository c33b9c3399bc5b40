"""One radio frame per fleet: the scheduler's batching of a control step (pure, time
injected), the UART model that says when bytes are on the air, and the gateway sending fleet
frames over a real pty pair to the simulated firmware."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from radio.codec import Fleet, FrameType, Stop, Wheels, encode, pwm_from_u, wire_size
from radio.gateway import RadioGateway
from radio.scheduler import ConfigError, Scheduler, check_capacity, step_bytes
from radio.uart import UartModel
from sim.firmware import PtyRadio, SimFirmware

BATCH = 0.002


def cmd(rid, seq, t_frame, u=0.5, ttl_ms=200.0, t=None):
    return {
        "rid": rid,
        "seq": seq,
        "t": t_frame + 0.005 if t is None else t,
        "t_frame": t_frame,
        "u_left": u,
        "u_right": -u,
        "ttl_ms": ttl_ms,
    }


def fleet_scheduler(n=16, rate_hz=37.5):
    return Scheduler({rid: rid for rid in range(n)}, rate_hz, batch_s=BATCH)


# -- batching a control step ----------------------------------------------------------------
def test_a_complete_step_is_one_fleet_frame():
    sched = fleet_scheduler()
    for rid in range(16):
        sched.submit(cmd(rid, 1, 10.0, u=rid / 20), now=0.0)
    (frame,) = sched.due(0.0)
    assert isinstance(frame, Fleet) and len(frame.wheels) == 16
    assert frame.wheels == tuple((a, pwm_from_u(a / 20), pwm_from_u(-a / 20)) for a in range(16))
    assert [i for i, _, _, _ in sched.fresh_sent] == [0] * 16
    assert len(encode(frame)) == wire_size(FrameType.FLEET) == 75
    assert not sched.pending() and sched.counters()["fleet_frames"] == 1


def test_the_step_goes_when_its_last_command_arrives_not_before():
    sched = fleet_scheduler(4)
    for rid in range(4):  # step 1: each is alone on the step when it arrives: at once
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
        assert sched.due(0.0)
    for k, rid in enumerate(range(4)):  # step 2, one camera period later: all four at once
        sched.submit(cmd(rid, 2, 1.033), now=0.033 + k * 1e-4)
        frames = sched.due(0.033 + k * 1e-4)
        assert (frames == []) == (rid < 3)
    assert isinstance(frames[0], Fleet) and len(frames[0].wheels) == 4


def test_an_incomplete_step_goes_after_the_batch_bound():
    sched = fleet_scheduler(4)
    for rid in range(4):
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
    sched.due(0.0)
    for rid in range(3):  # robot 3's controller is late this step
        sched.submit(cmd(rid, 2, 1.033), now=0.033)
    assert sched.due(0.033) == [] and sched.pending()
    assert sched.next_due() == pytest.approx(0.033 + BATCH)
    assert sched.due(0.0345) == []
    (frame,) = sched.due(0.033 + BATCH)
    assert isinstance(frame, Fleet) and [a for a, _, _ in frame.wheels] == [0, 1, 2]
    sched.submit(cmd(3, 2, 1.033), now=0.036)  # its command, late: the step is complete
    assert isinstance(sched.due(0.036)[0], Wheels)


def test_robots_not_driven_do_not_hold_the_step():
    sched = fleet_scheduler(16)
    for rid in (2, 9):  # only two of the sixteen are driven; the others get stop keep-alives
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
    sched.due(0.0)
    sched.submit(cmd(2, 2, 1.033), now=0.033)
    assert [f for f in sched.due(0.033) if not isinstance(f, Stop)] == []
    sched.submit(cmd(9, 2, 1.033), now=0.0331)
    (frame,) = [f for f in sched.due(0.0331) if not isinstance(f, Stop)]
    assert isinstance(frame, Fleet) and [a for a, _, _ in frame.wheels] == [2, 9]


def test_stops_stay_per_robot_frames_and_go_at_once():
    sched = fleet_scheduler(3)
    for rid in range(3):
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
    assert isinstance(sched.due(0.0)[0], Fleet)
    sched.submit(cmd(1, 2, 1.033, u=math.nan), now=0.033)  # non-finite: stop robot 1
    sched.submit(cmd(0, 2, 1.033), now=0.033)
    frames = sched.due(0.033)
    assert frames == [Stop(1, 0)]  # the stop at once, robot 0 waits for robot 2
    sched.submit(cmd(2, 2, 1.033), now=0.0331)
    (frame,) = sched.due(0.0331)  # robot 1 is stopped: the step is complete without it
    assert isinstance(frame, Fleet) and [a for a, _, _ in frame.wheels] == [0, 2]


def test_a_keepalive_never_takes_a_command_out_of_its_batch():
    sched = fleet_scheduler(2)
    for rid in range(2):
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
    sched.due(0.0)
    sched.submit(cmd(0, 2, 1.05), now=0.0399)  # a late camera frame: keep-alives are due
    assert [f.addr for f in sched.due(0.0401)] == [1]  # robot 1's keep-alive; 0 still waits
    (frame,) = sched.due(0.0399 + BATCH)
    assert isinstance(frame, Wheels) and frame.addr == 0


def test_keepalives_after_a_stall_are_one_fleet_frame():
    """A loop that stalled a whole period owes every robot its keep-alive: one fleet frame,
    not 16 wheels frames (15 ms of wire) queued ahead of the next control step."""
    sched = fleet_scheduler(16)
    for rid in range(16):
        sched.submit(cmd(rid, 1, 1.0, ttl_ms=500.0), now=0.0)
    sched.due(0.0)
    sched.fresh_sent.clear()  # as the gateway does after each due()
    frames = sched.due(0.2)  # nothing for 200 ms: every slot is due at once
    fleet = [f for f in frames if isinstance(f, Fleet)]
    assert len(frames) == 1 and len(fleet[0].wheels) == 16
    assert fleet[0].ttl_ms == 300  # what the commands have left
    assert sched.fresh_sent == []  # a keep-alive carries no new command
    assert isinstance(sched.due(0.6)[0], Stop)  # stale commands: stops, one by one


def test_a_step_without_credit_goes_at_the_credit_not_the_bound():
    sched = Scheduler({0: 0, 1: 1}, 37.5, batch_s=0.05)
    for rid in range(2):
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
    assert isinstance(sched.due(0.0)[0], Fleet)  # both credits spent
    for rid in range(2):  # 10 ms later: a step may borrow one frame of credit
        sched.submit(cmd(rid, 2, 1.01), now=0.01)
    assert isinstance(sched.due(0.01)[0], Fleet)  # credit 0.375 - 1 = -0.625
    for rid in range(2):  # 10 ms later again: complete, but nothing left to borrow
        sched.submit(cmd(rid, 3, 1.02), now=0.02)
    assert sched.due(0.02) == []
    assert sched.next_due() == pytest.approx(0.01 + 0.625 / 37.5)  # not 0.02 + 50 ms
    assert [type(f) for f in sched.due(0.01 + 0.625 / 37.5)] == [Wheels, Wheels]


def test_fleet_frames_keep_the_average_at_rate_hz():
    """Commands far faster than rate_hz: borrowing never lifts the long-run average."""
    sched = Scheduler({0: 0, 1: 1}, 40.0, batch_s=BATCH)
    sent = 0
    for k in range(2000):  # 1 kHz for 2 s
        for rid in range(2):
            sched.submit(cmd(rid, k + 1, 1.0 + k / 1000), now=k / 1000)
        for frame in sched.due(k / 1000):
            sent += len(frame.wheels) if isinstance(frame, Fleet) else 1
    assert sent <= 2 * (40.0 * 2.0 + 3)  # rate x time + burst (2) + one borrowed


def test_fleet_ttl_is_the_shortest_remaining():
    sched = fleet_scheduler(2)
    sched.submit(cmd(0, 1, 1.0, ttl_ms=300.0), now=0.0)
    sched.submit(cmd(1, 1, 1.0, ttl_ms=120.0), now=0.0)
    sched.due(0.0)
    sched.submit(cmd(0, 2, 1.033, ttl_ms=100.0), now=0.033)
    sched.submit(cmd(1, 2, 1.033, ttl_ms=120.0), now=0.0345)
    (frame,) = sched.due(0.0345)
    assert frame.ttl_ms == 98  # robot 0's, received 1.5 ms ago


def test_a_newer_command_replaces_one_still_waiting():
    sched = fleet_scheduler(2)
    for rid in range(2):
        sched.submit(cmd(rid, 1, 1.0), now=0.0)
    sched.due(0.0)
    sched.submit(cmd(0, 2, 1.033, u=0.1), now=0.033)
    sched.submit(cmd(0, 3, 1.066, u=0.2), now=0.0335)  # step 3 overtakes step 2
    sched.submit(cmd(1, 3, 1.066, u=0.3), now=0.034)
    (frame,) = sched.due(0.034)
    assert frame.slot(0) == (pwm_from_u(0.2), pwm_from_u(-0.2))
    assert frame.slot(1) == (pwm_from_u(0.3), pwm_from_u(-0.3))


def test_batch_bound_is_checked():
    with pytest.raises(ConfigError, match="batch_ms"):
        Scheduler({1: 0}, 30.0, batch_s=0.5)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    n=st.integers(1, 16),
    steps=st.lists(
        st.tuples(
            st.lists(st.integers(0, 15), unique=True, max_size=16),  # who publishes
            st.lists(st.floats(0.0, 0.004), min_size=16, max_size=16),  # when
        ),
        min_size=1,
        max_size=12,
    ),
)
def test_property_no_command_waits_longer_than_the_bound(n, steps):
    """Whatever the arrival pattern, driven as the gateway drives it (``due`` on every
    arrival and at ``next_due``): a command of a robot driven for the last three steps goes
    out within the batch bound; any command within the bound plus one credit period (a robot
    just woken from idle may have spent its credit on a keep-alive stop, and it takes a few
    steps at 30 fps to save up credit at 45 Hz); each robot has at most
    one slot per frame, a fleet frame has at least two, and the link carries no more than
    per-robot frames would."""
    rate = 45.0
    sched = Scheduler({rid: rid for rid in range(n)}, rate, batch_s=BATCH)
    period = 1 / 30
    seq = 0
    bytes_sent = frames_sent = 0
    carried: dict[tuple[int, float], tuple[float, bool]] = {}
    history: list[set[int]] = []  # who was fed in the last three steps
    now = 0.0
    for k, (who, offsets) in enumerate(steps):
        t0, t_frame = k * period, 100.0 + k * period
        fed = {rid for rid in who if rid < n}
        arrivals = sorted((t0 + offsets[rid], rid) for rid in fed)
        end = t0 + period - 1e-6
        while True:
            nxt = min(arrivals[0][0] if arrivals else math.inf, sched.next_due(), end)
            now = max(now, nxt)
            while arrivals and arrivals[0][0] <= now:
                t_arr, rid = arrivals.pop(0)
                seq += 1
                assert sched.submit(cmd(rid, seq, t_frame, t=t_frame + 1e-3), t_arr) == "accepted"
                steady = len(history) == 3 and all(rid in h for h in history)
                carried[(rid, t_frame)] = (t_arr, steady)
            for frame in sched.due(now):
                bytes_sent += len(encode(frame))
                frames_sent += 1
                if isinstance(frame, Fleet):
                    addrs = [a for a, _, _ in frame.wheels]
                    assert len(addrs) >= 2 and len(set(addrs)) == len(addrs)
            for _, rid, command, received in sched.fresh_sent:
                t_arr, steady = carried.pop((rid, command.t_frame))
                assert received == t_arr
                assert now - t_arr <= (BATCH if steady else BATCH + 1 / rate) + 1e-9
            sched.fresh_sent.clear()
            sched.fresh_t_frames.clear()
            if now >= end and not arrivals:
                break
            now += 1e-6 if nxt <= now else 0.0  # never spin on one instant
        history = [fed, *history[:2]]
    assert all(not steady for _, steady in carried.values())  # only a just-woken one left
    # per-robot frames are the worst case: one wheels frame per robot per credit
    assert bytes_sent <= frames_sent * 11 or bytes_sent <= (now * rate + 2) * n * 11


# -- capacity -----------------------------------------------------------------------------
def test_capacity_check_covers_fleet_frames():
    per_robot = check_capacity(16, 37.5, 115200)
    fleet = check_capacity(16, 37.5, 115200, fleet_frames=True)
    assert fleet.utilisation == per_robot.utilisation  # per-robot frames stay the worst case
    assert fleet.step_bytes == 75 and per_robot.step_bytes == 176
    assert fleet.wire_floor_s == pytest.approx(75 * 10 / 115200)
    assert step_bytes(1, fleet_frames=True) == 11  # a batch of one is a plain wheels frame
    for k in range(2, 17):
        assert step_bytes(k, fleet_frames=True) <= step_bytes(k, fleet_frames=False)


# -- the UART model -----------------------------------------------------------------------
def test_uart_model_queues_bytes_at_the_baud_rate():
    uart = UartModel(115200)
    byte = 10 / 115200
    assert uart.send(11, now=1.0) == pytest.approx(1.0 + 11 * byte)
    ends = uart.send_frames([11] * 15, now=1.0)  # queued behind the first
    assert ends[-1] == pytest.approx(1.0 + 176 * byte)  # the 16th robot: 15.3 ms later
    assert uart.queued_s(1.0) == pytest.approx(176 * byte)
    assert uart.send(75, now=2.0) == pytest.approx(2.0 + 75 * byte)  # line idle meanwhile
    uart.unsend(75, now=2.0)
    assert uart.queued_s(2.0) == 0.0
    uart.send(10, 3.0)
    uart.restart(3.0)
    assert uart.send(1, 3.0) == pytest.approx(3.0 + byte)
    with pytest.raises(ConfigError, match="baud"):
        UartModel(0)


# -- the gateway over a pty ---------------------------------------------------------------
async def test_gateway_sends_one_fleet_frame_per_step_to_the_firmware(tmp_path):
    """16 robots, commands of one control step published together at 30 fps: the firmware
    sees fleet frames and every robot's slot; the gateway stamps each command on the air no
    earlier than the wire floor after its hand-over."""
    addresses = {rid: rid - 1 for rid in range(1, 17)}
    with PtyRadio(115200, link_dir=tmp_path, name="radio0") as radio:
        # a bound far above the time 16 submits take, even on a loaded machine: each step is
        # complete when it goes (the bound itself: test_a_late_robot_...)
        gw = RadioGateway(
            "radio0", radio.host_port, addresses, rate_hz=37.5, fleet_frames=True, batch_ms=50
        )
        with SimFirmware(radio.robot_port, log_events=False) as fw:
            stop = asyncio.Event()
            task = asyncio.create_task(gw.run(stop))
            try:
                assert await gw.wait_connected(3.0)
                for step in range(30):
                    t_frame = time.time()
                    for rid in addresses:
                        gw.submit(cmd(rid, step, t_frame, u=rid / 40, t=time.time()))
                    await asyncio.sleep(1 / 30)

                def all_driven(core):
                    return all(
                        tuple(core.pwm[a]) == (pwm_from_u(r / 40), pwm_from_u(-r / 40))
                        for r, a in addresses.items()
                    )

                assert await asyncio.to_thread(fw.wait_until, all_driven, 2.0)
                stats = gw.stats()
            finally:
                stop.set()
                await asyncio.wait_for(task, 3.0)
            snap = fw.snapshot()
    assert stats["commands"]["fleet_frames"] >= 25  # the first step goes per robot
    assert min(snap["fleet_frames"]) >= 25 and snap["broadcast_lost"] == 0
    assert snap["decoder"]["crc_errors"] == snap["decoder"]["overflows"] == 0
    assert stats["wire_floor_ms"] == pytest.approx(75 * 10 / 115200 * 1e3, abs=1e-3)
    air = stats["air_ms"]
    assert air["n"] == 30 * 16
    steps: dict[float, list[tuple[float, float]]] = {}
    for t_frame, capture_to_air, arrival_to_air in air["recent"]:
        assert capture_to_air >= arrival_to_air > 0
        steps.setdefault(t_frame, []).append((capture_to_air, arrival_to_air))
    # The first step goes per robot (nobody was driven yet), and the robot whose slot came
    # first spent its credit on an idle stop: it catches up within a few steps.
    fleet_steps = list(steps.values())[5:]
    assert len(fleet_steps) == 25
    for lat in fleet_steps:  # one frame: every robot of a step is on the air at once
        assert max(a for a, _ in lat) - min(a for a, _ in lat) < 1e-2
        assert min(i for _, i in lat) >= stats["wire_floor_ms"] - 1e-3
    assert len(gw._air_new) == 0 and len(gw.air_ms) == 30 * 16


async def test_a_late_robot_does_not_hold_the_others_past_the_bound(tmp_path):
    """One robot's controller stops publishing: the other 15 still get their step as one
    fleet frame, sent by the gateway's own timer at the batch bound (the asyncio loop is not
    needed: this test blocks it while waiting)."""
    addresses = {rid: rid - 1 for rid in range(1, 17)}
    with PtyRadio(460800, link_dir=tmp_path, name="radio0") as radio:
        # credit for every robot at every step (150 Hz), so the one fleet frame is certain
        gw = RadioGateway(
            "radio0", radio.host_port, addresses, baud=460800, rate_hz=150.0, fleet_frames=True
        )
        with SimFirmware(radio.robot_port, baud=460800, log_events=False) as fw:
            stop = asyncio.Event()
            task = asyncio.create_task(gw.run(stop))
            try:
                assert await gw.wait_connected(3.0)
                t_frame = time.time()
                for rid in addresses:  # step 1: everyone (goes per robot: nobody was driven)
                    gw.submit(cmd(rid, 0, t_frame, u=0.1, t=t_frame))
                await asyncio.sleep(0.05)
                t_frame = time.time()
                for rid in list(addresses)[:15]:  # step 2: robot 16 is silent
                    gw.submit(cmd(rid, 1, t_frame, u=0.3, t=t_frame))

                def fifteen_moved(core):
                    return all(core.pwm[a][0] == pwm_from_u(0.3) for a in range(15))

                assert fw.wait_until(fifteen_moved, 2.0)  # blocks the loop: the timer sent it
                stats = gw.stats()
            finally:
                stop.set()
                await asyncio.wait_for(task, 3.0)
            snap = fw.snapshot()
    assert stats["commands"]["steps_timed_out"] == 1  # step 2, sent without robot 16
    assert stats["per_robot"]["16"]["u_left"] == pytest.approx(0.1)  # its last command
    assert snap["pwm"][15][0] == 0  # and stop-all at shutdown


def _windows_full(gw: RadioGateway) -> bool:
    return all(len(d) == d.maxlen for d in (gw.air_ms, gw.latency_ms))


async def settled(gw: RadioGateway):
    """A tracemalloc snapshot with nothing in flight: the last step's frame written, the
    samples kept for the next stats message handed over (``stats()``, as the 1 Hz publisher
    does: up to ~80 kB of them wait between two messages, so a snapshot taken just before
    one and another just after would differ by that) and the cyclic garbage collected."""
    import gc
    import tracemalloc

    await asyncio.sleep(0.05)
    gw.stats()
    gc.collect()
    return tracemalloc.take_snapshot()


async def test_gateway_memory_stays_flat_per_step(tmp_path):
    """Nothing the gateway keeps grows with the number of control steps: after its bounded
    windows are full, 400 more steps of 16 robots allocate (net) almost nothing in radio/."""
    import tracemalloc

    addresses = {rid: rid - 1 for rid in range(1, 17)}
    with PtyRadio(921600, link_dir=tmp_path, name="radio0") as radio:  # 200 steps/s fit
        gw = RadioGateway(
            "radio0", radio.host_port, addresses, baud=921600, rate_hz=250.0, fleet_frames=True
        )
        stop = asyncio.Event()
        task = asyncio.create_task(gw.run(stop))

        async def steps(k0: int, n: int) -> None:
            for step in range(k0, k0 + n):
                t_frame = time.time()
                for rid in addresses:
                    gw.submit(cmd(rid, step, t_frame, u=0.1, t=t_frame))
                if step % 30 == 0:
                    gw.stats()  # as the 1 Hz publisher does: drains the per-stats lists
                await asyncio.sleep(0.005)

        try:
            assert await gw.wait_connected(3.0)
            tracemalloc.start()  # traced from the start: a value replaced in a full window
            k = 0  # nets out; 4096 samples fill in 256 steps of 16 robots, more on a loaded
            while k < 2000 and not _windows_full(gw):  # machine (a command replaced before
                await steps(k, 50)  # it went out carries no sample)
                k += 50
            assert _windows_full(gw)
            before = await settled(gw)
            await steps(k, 400)
            after = await settled(gw)
            tracemalloc.stop()
        finally:
            stop.set()
            await asyncio.wait_for(task, 3.0)
    ours = [tracemalloc.Filter(True, "*/radio/*.py")]
    grown = sum(
        s.size_diff
        for s in after.filter_traces(ours).compare_to(before.filter_traces(ours), "filename")
    )
    assert gw.stats()["commands"]["fleet_frames"] >= 600
    print(f"\nradio/ net allocation over 400 steps: {grown} B")
    top = after.filter_traces(ours).compare_to(before.filter_traces(ours), "lineno")[:5]
    assert grown < 64 * 1024, (grown, [str(t) for t in top])

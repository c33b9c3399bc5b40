"""The controller component over real zenoh on loopback: poses in, commands and states out.

The test plays vision and the mission manager with its own zenoh session (real puts of the
contract's JSON), so the controller's watchdog, bad-input handling and shutdown are seen
from the outside.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

import msgspec
import pytest
from waits import until

from control.fleet_core import CoreSettings
from control.messages import (
    Assignment,
    ManagerHeartbeat,
    Pose,
    PoseBatch,
    RobotState,
    WheelCommand,
)
from control.specs import CircleSpec, Mission
from fleet.bus import Bus
from fleet.controller_service import ControllerService, RobotSetup
from fleet.lifecycle import Service
from fleet.session import free_tcp_endpoint, loopback, session

SITE = "ctl"


LIVE = "manager-under-test"


@pytest.fixture
async def rig(request):
    """``indirect`` parametrization may give the controller's CoreSettings."""
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_ctl,
        session(loopback(ep, listen=False, site=SITE)) as s_test,
    ):
        bus = Bus(s_ctl, SITE)
        settings = getattr(request, "param", None)
        ctrl = ControllerService(bus, [RobotSetup(1), RobotSetup(2)], settings=settings)
        service = Service([ctrl], bus=bus, grace_s=2.0)
        task = asyncio.ensure_future(service.serve())
        test = Bus(s_test, SITE)
        await test.wait_alive("controller", "0")
        cmds = test.inbox(test.keys.robot_cmd("*"), WheelCommand)
        states = test.latest(test.keys.robot_state("*"), RobotState, fetch=True)
        assign = {r: test.publisher(test.keys.robot_assign(r), Assignment | None, latched=True)
                  for r in (1, 2)}  # fmt: skip
        poses = {r: test.publisher(test.keys.robot_pose(r), Pose) for r in (1, 2)}
        # the test plays the mission manager: its incarnation is the live one
        beat = test.publisher(test.keys.manager_heartbeat(), ManagerHeartbeat, latched=True)
        beat.put(ManagerHeartbeat(incarnation=LIVE, seq=1, t=time.time()))
        hb = ctrl.heartbeat
        await hb.wait_for(lambda: hb.get(test.keys.manager_heartbeat()) is not None, 5.0, "beat")
        yield {"test": test, "ctrl": ctrl, "service": service, "task": task, "cmds": cmds,
               "states": states, "assign": assign, "poses": poses, "ep": ep}  # fmt: skip
        if not task.done():
            service.handle_exit()
            await asyncio.wait_for(task, 10)


def circle(rid: int) -> Assignment:
    m = Mission(id=f"c{rid}", robots=[rid],
                trajectory=CircleSpec(center=(640.0, 360.0), radius=75.0, omega=0.2))  # fmt: skip
    return Assignment(rid=rid, mission=m, t_start=time.time(), incarnation=LIVE)


async def feed_poses(rig, rids, seconds: float, fps: float = 20.0, start_seq: int = 0) -> int:
    """Plays vision: a pose per robot per frame, robots standing on the circle."""
    seq = start_seq
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        seq += 1
        t = time.time()
        for rid in rids:
            rig["poses"][rid].put(Pose(rid=rid, cam="cam0", seq=seq, t=t, x=715.0, y=360.0 + rid,
                                       phi=math.pi / 2, size=14.0))  # fmt: skip
        await asyncio.sleep(1.0 / fps)  # the camera's frame period (this test is the camera)
    return seq


def drain(rig) -> list[WheelCommand]:
    out = []
    while (item := rig["cmds"].get_nowait()) is not None:
        if item.ok:
            out.append(item.value)
    return out


async def next_cmd(rig, pred, timeout: float = 3.0) -> tuple[float, WheelCommand]:
    deadline = time.monotonic() + timeout
    while True:
        item = await asyncio.wait_for(rig["cmds"].get(), max(deadline - time.monotonic(), 0.01))
        if item.ok and pred(item.value):
            return item.t_recv, item.value


async def test_commands_follow_frames_and_stop_within_300ms_of_the_last_pose(rig):
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    await feed_poses(rig, (1, 2), 1.0)
    t_last_pose = time.monotonic()
    _, cmd = await next_cmd(rig, lambda c: c.rid == 1 and abs(c.u_left) + abs(c.u_right) > 0.01)
    assert -1 <= cmd.u_left <= 1 and cmd.t_frame <= cmd.t
    t_stop, _ = await next_cmd(rig, lambda c: c.rid == 1 and c.u_left == 0 and c.u_right == 0)
    assert t_stop - t_last_pose <= 0.3
    st = rig["states"]
    await st.wait_for(lambda: (s := st.get(st.keyexpr.replace("*", "1"))) is not None
                      and s.mode == "lost", 1.0, "lost")  # fmt: skip


async def test_garbage_and_nan_poses_are_ignored_and_the_other_robot_drives_on(rig):
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    test = rig["test"]
    key1 = test.keys.robot_pose(1)
    for bad in (b"not json", b'{"rid": 1, "x": NaN}', b'{"rid": 1, "cam": "cam0", "seq": 1, '
                b'"t": 1.0, "x": 1e300, "y": 1.0, "phi": 0.0}', b"\xff\xfe"):  # fmt: skip
        test.session.put(key1, bad)
    for seq in range(1, 31):  # robot 2 is seen, robot 1 only sends garbage
        test.session.put(key1, b'{"rid": 1, "seq": "x"}')
        rig["poses"][2].put(Pose(rid=2, cam="cam0", seq=seq, t=time.time(), x=715.0, y=362.0,
                                 phi=math.pi / 2, size=14.0))  # fmt: skip
        await asyncio.sleep(0.05)
    _, cmd2 = await next_cmd(rig, lambda c: c.rid == 2 and abs(c.u_left) + abs(c.u_right) > 0.01)
    assert math.isfinite(cmd2.u_left) and math.isfinite(cmd2.u_right)
    # robot 1 never got a usable pose: it only ever received stop
    seen1 = [c for c in drain(rig) if c.rid == 1]
    assert all(c.u_left == 0 and c.u_right == 0 for c in seen1)
    assert rig["ctrl"].bus.bad_messages >= 4


async def test_shutdown_commands_stop_to_every_robot(rig):
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    await feed_poses(rig, (1, 2), 0.8)
    rig["service"].handle_exit()
    await asyncio.wait_for(rig["task"], 10)
    last: dict[int, WheelCommand] = {}
    inbox = rig["cmds"]
    await inbox.wait_for(lambda: len(inbox) > 0, 1.0, "commands")
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not (
        set(last) == {1, 2} and all(c.u_left == c.u_right == 0 for c in last.values())
    ):
        last.update({c.rid: c for c in drain(rig)})
        await asyncio.sleep(0.02)  # bounded: the stops are in flight on loopback
    assert set(last) == {1, 2}
    assert all(c.u_left == 0 and c.u_right == 0 for c in last.values())


async def test_unassigned_robot_is_idle_and_not_driven(rig):
    rig["assign"][1].put(None)
    await feed_poses(rig, (1,), 0.6)
    cmds = [c for c in drain(rig) if c.rid == 1]
    assert cmds and all(c.u_left == 0 and c.u_right == 0 for c in cmds)
    st = rig["states"]
    s = st.get(st.keyexpr.replace("*", "1"))
    assert s is not None and s.mode == "idle" and s.mission_id is None
    assert msgspec.json.decode(msgspec.json.encode(s), type=RobotState) == s


async def test_one_pose_with_a_huge_seq_does_not_stop_the_fleet(rig):
    """A buggy or forged source sends seq 10**9 once: the frame gate does not believe it,
    so the next frames are stepped as before (on a bus without seals)."""
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    seq = await feed_poses(rig, (1, 2), 0.5)
    rig["poses"][1].put(Pose(rid=1, cam="cam0", seq=10**9, t=time.time(), x=715.0, y=361.0,
                             phi=math.pi / 2, size=14.0))  # fmt: skip
    await asyncio.sleep(0.05)
    drain(rig)
    await feed_poses(rig, (1, 2), 1.0, start_seq=seq)
    after = [c for c in drain(rig) if abs(c.u_left) + abs(c.u_right) > 0.0]
    per_robot = {r: sum(1 for c in after if c.rid == r) for r in (1, 2)}
    assert min(per_robot.values()) >= 10, per_robot  # ~20 frames in that second


async def test_a_pose_batch_is_stepped_on_at_once_one_step_per_frame(rig):
    """Vision's batch (P/camera/<cam>/poses) drives the steps: each batch one step, with no
    per-robot pose at all, and a batch on another camera's key is not believed."""
    from control.messages import PoseBatch

    test = rig["test"]
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    pub = test.publisher(test.keys.camera_poses("cam0"), PoseBatch)
    ctrl = rig["ctrl"]
    await asyncio.sleep(0.3)
    steps0, waits = ctrl.steps, []
    for seq in range(1, 41):
        t = time.time()
        poses = [Pose(rid=r, cam="cam0", seq=seq, t=t, x=715.0, y=360.0 + r, phi=math.pi / 2,
                      size=14.0) for r in (1, 2)]  # fmt: skip
        pub.put(PoseBatch(cam="cam0", seq=seq, t=t, poses=poses))
        _, cmd = await next_cmd(rig, lambda c, s=t: c.rid == 2 and c.t_frame == s)
        waits.append((cmd.t - t) * 1e3)
        await asyncio.sleep(0.03)
    assert ctrl.steps - steps0 == 40  # one step per batch, none waiting for a burst
    # the same robots' per-robot poses, while batches flow: dropped before decoding (the
    # first of a key goes through, for the controller to learn whose key it is)
    version = ctrl.poses.version
    for seq in range(41, 61):
        t = time.time()
        poses = [Pose(rid=r, cam="cam0", seq=seq, t=t, x=715.0, y=360.0 + r, phi=math.pi / 2,
                      size=14.0) for r in (1, 2)]  # fmt: skip
        pub.put(PoseBatch(cam="cam0", seq=seq, t=t, poses=poses))
        for p in poses:
            rig["poses"][p.rid].put(p)
        await asyncio.sleep(0.03)
    assert ctrl.poses.version - version <= 2 and ctrl.steps - steps0 == 60, ctrl.poses.version - version
    waits.sort()
    print(f"batch -> command issued: median {waits[20]:.2f} ms, max {waits[-1]:.2f} ms")
    # a batch of cam0's robots put on cam1's key: refused, no step
    refused = ctrl.bus.refused.get("cam_mismatch", 0)
    t = time.time()
    test.session.put(test.keys.camera_poses("cam1"), msgspec.json.encode(PoseBatch(
        cam="cam0", seq=41, t=t, poses=[Pose(rid=1, cam="cam0", seq=41, t=t, x=715.0,
                                             y=361.0, phi=0.0, size=14.0)])))  # fmt: skip
    await asyncio.sleep(0.3)
    assert ctrl.bus.refused.get("cam_mismatch", 0) == refused + 1


async def test_a_busy_loop_does_not_delay_the_commands_of_a_pose_batch(rig):
    """The step runs on the zenoh thread that brings the batch: with the controller's loop
    busy (here: blocked outright for 0.3 s, as a loaded dashboard or mission manager in the
    same process would hold it), the commands still go out within milliseconds. Arrival
    times are stamped on the receiving zenoh thread, so they show when they came."""
    from control.messages import PoseBatch

    test = rig["test"]
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    pub = test.publisher(test.keys.camera_poses("cam0"), PoseBatch)
    await asyncio.sleep(0.3)
    delays = []
    for seq in range(1, 6):
        t = time.time()
        poses = [Pose(rid=r, cam="cam0", seq=seq, t=t, x=715.0, y=360.0 + r, phi=math.pi / 2,
                      size=14.0) for r in (1, 2)]  # fmt: skip
        t_put = time.monotonic()
        pub.put(PoseBatch(cam="cam0", seq=seq, t=t, poses=poses))
        time.sleep(0.3)  # the loop (the controller's too: one process) does nothing else
        try:
            t_recv, _ = await next_cmd(rig, lambda c, s=t: c.rid == 2 and c.t_frame == s, 1.0)
            delays.append(t_recv - t_put)
        except TimeoutError:  # never answered (a loop-driven step finds the pose stale)
            delays.append(math.inf)
    assert max(delays) < 0.15, delays  # (a loop-driven step: >= 0.3 s, the block, or never)


async def test_no_batch_is_stepped_after_shutdown_stopped_the_robots(rig):
    """A batch can still reach zenoh's thread after shutdown commanded the stops (its
    subscription goes only when the bus closes, and the step runs on that thread): it must
    not drive a robot again. Nothing but stops after shutdown's."""
    from control.messages import PoseBatch

    test, ctrl = rig["test"], rig["ctrl"]
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    pub = test.publisher(test.keys.camera_poses("cam0"), PoseBatch)

    def put(seq: int) -> float:
        t = time.time()
        poses = [Pose(rid=r, cam="cam0", seq=seq, t=t, x=715.0, y=360.0 + r, phi=math.pi / 2,
                      size=14.0) for r in (1, 2)]  # fmt: skip
        pub.put(PoseBatch(cam="cam0", seq=seq, t=t, poses=poses))
        return t

    await asyncio.sleep(0.3)
    for seq in range(1, 11):  # the robots drive
        t = put(seq)
        await asyncio.sleep(0.03)
    await next_cmd(rig, lambda c, s=t: c.rid == 1 and c.t_frame == s)
    await ctrl.shutdown()
    steps = ctrl.steps
    drain(rig)
    for seq in range(11, 21):  # batches still coming
        put(seq)
        await asyncio.sleep(0.03)
    await asyncio.sleep(0.2)
    after = drain(rig)
    assert ctrl.steps == steps, ctrl.steps - steps
    assert all(c.u_left == 0.0 and c.u_right == 0.0 for c in after), after


async def test_a_stop_is_never_overwritten_by_the_states_of_the_step_before_it(rig):
    """A step's states go out a moment after its commands; a stop-all (or a shutdown) in
    between must stay the robots' latched state."""
    ctrl = rig["ctrl"]
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    seq = await feed_poses(rig, (1, 2), 0.5)
    published = []
    put_many = ctrl.bus.put_many  # every state the controller puts, in order
    ctrl.bus.put_many = lambda items: (
        published.extend(m for _p, m in items if isinstance(m, RobotState)), put_many(items)
    )[1]
    ctrl.state_period_s = 0.0  # no rate limit: every state the controller has goes out
    ctrl._step(seq)  # a frame step: its states are scheduled ...
    ctrl._halt("test")  # ... and the operator's stop comes before they go out
    await asyncio.sleep(0.1)
    assert [s.mode for s in published] == ["stopped", "stopped"], [
        (s.rid, s.mode) for s in published]  # fmt: skip


async def test_an_assignment_of_another_manager_incarnation_is_never_run(rig):
    """A previous life's assignment (or one served again by someone) is not run: only the
    live incarnation's, the one of the manager's heartbeat."""
    old = msgspec.structs.replace(circle(1), incarnation="a-previous-life")
    rig["assign"][1].put(old)
    await feed_poses(rig, (1,), 1.0)
    st = rig["states"]
    key1 = rig["test"].keys.robot_state(1)
    assert st.get(key1).mission_id is None and st.get(key1).mode == "idle"
    assert all(c.u_left == 0 and c.u_right == 0 for c in drain(rig) if c.rid == 1)
    assert rig["ctrl"].bus.refused.get("not_live", 0) >= 1
    rig["assign"][1].put(circle(1))  # the live manager's: run
    seq = await feed_poses(rig, (1,), 1.0)
    await st.wait_for(lambda: st.get(key1).mission_id == "c1", 3.0, "the live assignment")
    # the manager restarts: its new incarnation's heartbeat, and the old life's assignment
    # stays latched until the new manager rewrites it: not run from the first beat on
    beat = rig["test"].publisher(rig["test"].keys.manager_heartbeat(), ManagerHeartbeat)
    beat.put(ManagerHeartbeat(incarnation="the-next-life", seq=1, t=time.time()))
    await feed_poses(rig, (1,), 1.0, start_seq=seq)
    await st.wait_for(lambda: st.get(key1).mission_id is None, 3.0, "the old life's stop")


# 300 here (the 2000 cost 179 log lines): enough for many wakes of the watcher
STORM = 300


@pytest.mark.parametrize("rig", [CoreSettings(resync_s=60.0)], indirect=True)
async def test_a_strangers_vision_tokens_reset_no_frame_gate_and_log_as_counts(rig, caplog):
    """A liveliness token says nothing of who numbers the frames: a stranger's storm of
    ``vision`` tokens used to reset every frame gate (and log a line per wake), so the
    forged seq 10**9 that followed was believed, and every real frame after it refused. A
    gate now resyncs only on its own (``resync_s`` without a step: 60 s here, so that the
    storm's length on a loaded machine cannot resync it), and the watcher logs counts."""
    caplog.set_level(logging.INFO, logger="cellfleet.controller")
    test, ctrl = rig["test"], rig["ctrl"]
    for rid in (1, 2):
        rig["assign"][rid].put(circle(rid))
    pub = test.publisher(test.keys.camera_poses("cam0"), PoseBatch)

    def put(seq: int, by=None) -> None:
        t = time.time()
        poses = [Pose(rid=r, cam="cam0", seq=seq, t=t, x=715.0, y=360.0 + r, phi=math.pi / 2,
                      size=14.0) for r in (1, 2)]  # fmt: skip
        batch = PoseBatch(cam="cam0", seq=seq, t=t, poses=poses)
        if by is None:
            pub.put(batch)
        else:
            by.session.put(test.keys.camera_poses("cam0"), msgspec.json.encode(batch))

    async def stepped(seq: int, by=None) -> bool:
        """Puts a batch: stepped (True) or refused as a jump by the gate (False)."""
        steps, gate = ctrl.steps, ctrl._gates.get("cam0")
        refused = 0 if gate is None else gate.refused
        put(seq, by)
        await until(lambda: ctrl.steps > steps or ("cam0" in ctrl._gates
                    and ctrl._gates["cam0"].refused > refused), f"batch {seq} handled")  # fmt: skip
        return ctrl.steps > steps

    for seq in range(1, 11):  # vision's real frames
        assert await stepped(seq)
    with session(loopback(rig["ep"], listen=False, site=SITE)) as s_x:
        stranger = Bus(s_x, SITE)
        await stranger.wait_alive("controller", "0")  # it knows the controller's subscriptions
        seen = ctrl.bus.alive("vision")  # on the controller's session: the storm has come
        lines = len(caplog.records)
        tokens = [s_x.liveliness().declare_token(stranger.keys.liveliness("vision", f"v{i}"))
                  for i in range(STORM)]  # fmt: skip
        await seen.wait_for(lambda: len(seen.present) >= STORM, 10.0, "the storm")
        seen.close()
        # the forged number right after it, from the stranger: still not believed
        assert not await stepped(10**9, by=stranger), "a token storm reset the frame gate"
        assert ctrl._gates["cam0"].last == 10
        for seq in range(11, 14):  # and the real frames go on being stepped
            assert await stepped(seq)
        storm_lines = [r.getMessage() for r in caplog.records[lines:]
                       if r.name == "cellfleet.controller"]  # fmt: skip
        assert len(storm_lines) <= 12, (len(storm_lines), storm_lines[:3])
        for token in tokens:
            token.undeclare()
        stranger.close()

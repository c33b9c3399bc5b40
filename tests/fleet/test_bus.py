"""The zenoh -> asyncio bridge over real sessions on loopback (two peers, multicast off)."""

from __future__ import annotations

import asyncio
import json
import threading

import pytest

from control.messages import BadMessage, CameraInfo, Pose, RobotState, encode
from fleet.bus import Bus, WaitTimeout, decode_shared, get_sync
from fleet.session import free_tcp_endpoint, loopback, session

SITE = "bustest"


@pytest.fixture
async def pair():
    """Two buses on two sessions: ``a`` listens on a free loopback port, ``b`` connects."""
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as sa,
        session(loopback(ep, listen=False, site=SITE)) as sb,
    ):
        a, b = Bus(sa, SITE), Bus(sb, SITE)
        yield a, b
        a.close()
        b.close()


def pose(rid: int, seq: int) -> Pose:
    return Pose(rid=rid, cam="cam0", seq=seq, t=1000.0 + seq, x=10.0 + seq, y=20.0, phi=0.5)


async def ready(waiter: Bus, declarer: Bus, name: str) -> None:
    """``declarer`` declares a token after its subscriptions; ``waiter`` sees it: routes exist."""
    declarer.token("test", name)
    await waiter.wait_alive("test", name, timeout=5.0)


async def test_latest_value_wins_and_runs_on_the_loop_thread(pair):
    a, b = pair
    k = b.keys
    poses = b.latest(k.robot_pose("*"), Pose)
    threads: set[str] = set()
    poses.bus.subscribe(
        k.robot_pose("*"), Pose, lambda _i: threads.add(threading.current_thread().name)
    )
    await ready(a, b, "sub")
    pubs = {rid: a.publisher(k.robot_pose(rid), Pose) for rid in (1, 2)}
    for seq in range(200):
        for rid, pub in pubs.items():
            pub.put(pose(rid, seq))
    await poses.wait_for(
        lambda: all(
            poses.get(k.robot_pose(r)) is not None and poses.get(k.robot_pose(r)).seq == 199
            for r in (1, 2)
        ),
        5.0,
        "last poses",
    )
    assert set(poses.values()) == {k.robot_pose(1), k.robot_pose(2)}
    assert poses.get(k.robot_pose(2)).x == 10.0 + 199
    assert threads == {threading.current_thread().name}  # delivered on the loop thread
    assert poses.version <= 400


async def test_inbox_keeps_order_and_deletes_and_counts_bad_payloads(pair):
    a, b = pair
    k = b.keys
    inbox = b.inbox(k.mission("*"), bytes)
    states = b.latest(k.robot_state("*"), RobotState)
    await ready(a, b, "inbox")
    for i in range(50):
        a.session.put(k.mission(f"m{i}"), b"{}")
    a.session.delete(k.mission("m3"))
    a.session.put(k.robot_state(1), b'{"rid": 1, "t": 1.0, "mode": "flying"}')
    a.session.put(k.robot_state(1), b"\xff garbage")
    good = RobotState(rid=1, t=2.0, mode="tracking")
    a.session.put(k.robot_state(1), encode(good))
    await inbox.wait_for(lambda: len(inbox) == 51, 5.0, "51 samples")
    keys = [inbox.get_nowait() for _ in range(51)]
    assert [i.key for i in keys[:50]] == [k.mission(f"m{i}") for i in range(50)]
    assert keys[50].deleted and keys[50].key == k.mission("m3")
    await states.wait_for(lambda: states.get(k.robot_state(1)) == good, 5.0, "good state")
    assert states.errors == 2 and b.bad_messages >= 2
    assert states.last_error.error.field in ("mode", "<root>")


async def test_latched_publisher_answers_a_late_joiner_and_delete_clears_it(pair):
    a, b = pair
    k = a.keys
    info = CameraInfo(cam="cam0", width=640, height=480, fps=30.0)
    pub = a.publisher(k.camera_info("cam0"), CameraInfo, latched=True)
    pub.put(info)
    a.token("test", "latched")
    await b.wait_alive("test", "latched")
    # A late joiner: nothing is published after it subscribes, yet it gets the value.
    late = b.latest(k.camera_info("*"), CameraInfo, fetch=True)
    await late.wait_for(lambda: late.get(k.camera_info("cam0")) == info, 5.0, "latched info")
    # A plain zenoh get (what a non-cellfleet client does) answers it too.
    replies = get_sync(b.session, k.camera_info("cam0"), CameraInfo)
    assert [r.value for r in replies] == [info]
    assert json.loads(replies[0].payload) == {
        "cam": "cam0",
        "width": 640,
        "height": 480,
        "fps": 30.0,
        "mirrored": False,
        "t": None,
    }
    pub.delete()
    await late.wait_for(lambda: k.camera_info("cam0") not in late.items, 5.0, "delete")
    assert get_sync(b.session, k.camera_info("cam0"), CameraInfo) == []


async def test_latched_table_answers_wildcard_gets(pair):
    a, b = pair
    k = a.keys
    table = a.latched_table(k.mission_state("*"))
    for mid in ("x1", "x2"):
        table.put(k.mission_state(mid), {"id": mid})
    a.token("test", "table")
    await b.wait_alive("test", "table")
    got = await b.get(k.mission_state("*"), bytes)
    assert sorted(json.loads(r.value)["id"] for r in got) == ["x1", "x2"]
    table.delete(k.mission_state("x1"))
    got = await b.get(k.mission_state("*"), bytes)
    assert [json.loads(r.value)["id"] for r in got] == ["x2"]
    with pytest.raises(ValueError):
        table.put(k.fleet_state(), {"id": "nope"})


async def test_serve_answers_with_async_handler_and_reports_errors(pair):
    a, b = pair
    k = a.keys

    async def handler(req):
        await asyncio.sleep(0)
        if req.payload == b"boom":
            raise RuntimeError("exploded")
        return {"echo": req.payload.decode()}

    a.serve(k.missions(), handler)
    a.token("test", "serve")
    await b.wait_alive("test", "serve")
    (ok,) = await b.get(k.missions(), bytes, payload=b"hello")
    assert json.loads(ok.value) == {"echo": "hello"}
    (err,) = await b.get(k.missions(), bytes, payload=b"boom")
    assert err.error is not None and "exploded" in err.error.detail


async def test_liveliness_appears_and_disappears(pair):
    a, b = pair
    alive = b.alive("controller", "*")
    token = a.token("controller", "7")
    await alive.wait_present("controller", "7")
    token.undeclare()
    await alive.wait_absent("controller", "7")
    with pytest.raises(WaitTimeout, match="liveliness of controller/8"):
        await alive.wait_present("controller", "8", timeout=0.2)


async def test_wait_value_matches_a_predicate_latched_or_live(pair):
    a, b = pair
    k = a.keys
    pub = a.publisher(k.robot_state(4), RobotState, latched=True)
    pub.put(RobotState(rid=4, t=1.0, mode="idle"))
    a.token("test", "wait")
    await b.wait_alive("test", "wait")
    idle = await b.wait_value(k.robot_state(4), RobotState, lambda s: s.mode == "idle")
    assert idle.t == 1.0  # from the latched value: nothing was published after subscribing
    waiting = asyncio.ensure_future(
        b.wait_value(k.robot_state(4), RobotState, lambda s: s.mode == "tracking", timeout=5.0)
    )
    await asyncio.sleep(0)  # the task declares its subscription, then awaits
    await ready(a, b, "wait-live")
    assert not waiting.done()
    pub.put(RobotState(rid=4, t=2.0, mode="tracking"))
    assert (await waiting).t == 2.0
    with pytest.raises(WaitTimeout):
        await b.wait_value(k.robot_state(4), RobotState, lambda s: s.mode == "lost", timeout=0.2)


def test_decode_never_raises_and_names_the_field():
    from control.messages import decode

    bad = decode(Pose, b'{"rid": 1, "cam": "cam0", "seq": 0, "t": 1, "x": NaN, "y": 0, "phi": 0}')
    assert isinstance(bad, BadMessage) and bad.field == "x"
    assert isinstance(decode(Pose, b"\x00\x01"), BadMessage)
    assert isinstance(decode(Pose, b"[]"), BadMessage)


def test_readers_of_the_same_bytes_share_one_decode_and_only_those():
    one, two = encode(pose(1, 1)), encode(pose(1, 2))
    first = decode_shared(Pose, one)
    assert first == pose(1, 1) and decode_shared(Pose, bytes(one)) is first  # equal bytes
    assert decode_shared(Pose, two) == pose(1, 2)  # other bytes: decoded
    assert decode_shared(RobotState, two) is not None  # another type: decoded as that type
    assert isinstance(decode_shared(RobotState, two), BadMessage)
    bad = one.replace(b'"x":11.0', b'"x":NaN')
    assert isinstance(decode_shared(Pose, bad), BadMessage)  # an error is no value to share
    assert decode_shared(Pose, one) == pose(1, 1)


async def test_publisher_refuses_the_wrong_type(pair):
    a, _ = pair
    pub = a.publisher(a.keys.robot_pose(1), Pose)
    with pytest.raises(TypeError):
        pub.put(RobotState(rid=1, t=0.0, mode="idle"))


async def test_an_unmatched_stream_is_not_put_and_a_paused_latest_stops_the_puts(pair):
    """skip_unmatched: while nobody subscribes, nothing is sealed or put; a Latest that
    pauses (undeclares) makes the puts stop again, and resuming brings the values back."""
    a, b = pair
    k = a.keys
    pub = a.publisher(k.robot_pose(1), Pose, skip_unmatched=True)
    for seq in range(5):
        pub.put(pose(1, seq))
    assert pub.skipped == 5 and pub.count == 0
    poses = b.latest(k.robot_pose("*"), Pose)
    for _ in range(200):  # the subscriber's declaration reaches the publisher's side
        if pub._pub.matching_status.matching:
            break
        await asyncio.sleep(0.01)
    pub.put(pose(1, 10))
    await poses.wait_for(lambda: poses.get(k.robot_pose(1)) is not None, 3.0, "the pose")
    assert poses.get(k.robot_pose(1)).seq == 10
    poses.pause()
    for _ in range(200):
        if not pub._pub.matching_status.matching:
            break
        await asyncio.sleep(0.01)
    skipped = pub.skipped
    pub.put(pose(1, 11))
    assert pub.skipped == skipped + 1 and poses.get(k.robot_pose(1)).seq == 10
    poses.resume()
    for _ in range(200):
        if pub._pub.matching_status.matching:
            break
        await asyncio.sleep(0.01)
    pub.put(pose(1, 12))
    await poses.wait_for(lambda: poses.get(k.robot_pose(1)).seq == 12, 3.0, "after resume")
    with pytest.raises(ValueError, match="latched"):
        a.publisher(k.robot_state(1), RobotState, latched=True, skip_unmatched=True)

"""Seals and screening over real zenoh on loopback: only holders of the site key make
messages the components act on; wildcard keys, replays and stale or tampered seals are
refused; latched values answered by a stranger's queryable are not believed."""

from __future__ import annotations

import asyncio
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.errors import BadInput
from control.fleet_core import CoreSettings, FrameGate
from control.messages import FleetState, Obstacle, Pose
from fleet.bus import Bus
from fleet.config import SecurityConfig
from fleet.seal import Freshness, Sealer, load_public_keys, new_site_keys, site_sealer
from fleet.session import free_tcp_endpoint, loopback, session
from fleet.vision_service import VisionService

SITE = "sealtest"
PRIVATE = {r: Ed25519PrivateKey.generate() for r in ("vision", "controller", "missions")}
PUBLIC = {r: k.public_key() for r, k in PRIVATE.items()}


def sealer(*roles: str, **kw) -> Sealer:
    """A process running ``roles``: their private keys, every role's public key."""
    return Sealer(PUBLIC, {r: PRIVATE[r] for r in roles}, **kw)


@pytest.fixture
async def trio():
    """``a`` (a controller) and ``b`` (vision and the mission manager) hold the site's
    keys; ``x`` is a stranger on the same bus."""
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as sa,
        session(loopback(ep, listen=False, site=SITE)) as sb,
        session(loopback(ep, listen=False, site=SITE)) as sx,
    ):
        a, b, x = (
            Bus(sa, SITE, sealer=sealer("controller")),
            Bus(sb, SITE, sealer=sealer("vision", "missions")),
            Bus(sx, SITE),
        )
        yield a, b, x
        for bus in (a, b, x):
            bus.close()


def pose(seq: int, x: float = 10.0) -> Pose:
    return Pose(rid=1, cam="cam0", seq=seq, t=time.time(), x=x, y=20.0, phi=0.5)


async def routes(waiter: Bus, *declarers: Bus) -> None:
    for i, d in enumerate(declarers):
        d.token("test", f"d{i}")
        await waiter.wait_alive("test", f"d{i}")


def test_seal_roundtrip_tamper_replay_and_staleness():
    clock = [1000.0]
    s = sealer("controller", clock=lambda: clock[0])
    key, kind = "cellfleet/lab/robot/1/cmd", "robot_cmd"
    att = s.seal(kind, key, b"{}")
    fresh = Freshness(sealer(clock=lambda: clock[0]))  # a reader: no private key at all
    assert fresh.accept(kind, key, b"{}", att, deleted=False) is None
    assert fresh.accept(kind, key, b"{}", att, deleted=False) == "replayed"

    def check(*args, deleted=False, by=s):
        return Freshness(by).accept(*args, deleted=deleted)

    assert check(kind, key, b"{ }", att) == "bad_seal"  # payload changed
    assert check(kind, "cellfleet/lab/robot/2/cmd", b"{}", att) == "bad_seal"
    assert check(kind, key, b"{}", att, deleted=True) == "bad_seal"  # a put is no delete
    other = {r: Ed25519PrivateKey.generate().public_key() for r in PUBLIC}
    assert check(kind, key, b"{}", att, by=Sealer(other)) == "bad_seal"  # another site
    assert check(kind, key, b"{}", None) == "unsealed"
    assert check(kind, key, b"{}", att[:-1] + bytes([att[-1] ^ 1])) == "bad_seal"
    clock[0] += 60.0
    assert check(kind, key, b"{}", att) == "stale"
    assert check(kind, key, b"{}", s.seal(kind, key, b"{}")) is None


def test_a_role_signs_only_its_own_kinds():
    """A stolen vision key cannot make an assignment, a command or a state."""
    vision = sealer("vision")
    assert vision.role_for("robot_assign") is None
    with pytest.raises(ValueError, match="no key of a role that writes robot_assign"):
        vision.seal("robot_assign", "cellfleet/lab/robot/1/assign", b"null")
    # a valid vision signature presented on an assignment key: the role does not write it
    key = "cellfleet/lab/robot/1/assign"
    header = vision.seal("robot_pose", key, b"null")  # (signed by vision, over that key)
    reader = Freshness(sealer())
    assert reader.accept("robot_assign", key, b"null", header, deleted=False) == "wrong_role"
    assert reader.accept("robot_pose", key, b"null", header, deleted=False) is None


def test_the_extra_of_a_seal_is_signed_too():
    s = sealer("vision")
    key, kind = "cellfleet/lab/camera/cam0/poses", "camera_poses"
    att = s.seal(kind, key, b"{}", extra=b'{"t": 1.0, "seq": 7}')
    reader = sealer()
    assert reader.check(kind, key, b"{}", att)[1].extra == b'{"t": 1.0, "seq": 7}'
    forged = att[:-3] + b"99}"  # a higher seq in the same seal
    assert reader.check(kind, key, b"{}", forged)[0] == "bad_seal"


async def test_only_sealed_fresh_samples_reach_a_sealed_subscriber(trio):
    a, b, x = trio
    k = a.keys
    poses = a.latest(k.robot_pose("*"), Pose)
    await routes(b, a)
    await routes(x, a)
    b.publisher(k.robot_pose(1), Pose).put(pose(1))
    await poses.wait_for(lambda: poses.get(k.robot_pose(1)) is not None, 3.0, "sealed pose")
    forged = json.dumps({"rid": 1, "cam": "cam0", "seq": 2, "t": time.time(), "x": 999.0,
                         "y": 1.0, "phi": 0.0}).encode()  # fmt: skip
    x.session.put(k.robot_pose(1), forged)  # no seal
    x.session.put(k.robot_pose(1), forged, attachment=b"CS2" + bytes(89))  # a made-up seal
    x.session.put(k.robot_pose("*"), forged)  # a wildcard
    await asyncio.sleep(0.3)
    assert poses.get(k.robot_pose(1)).x == 10.0
    assert a.refused.get("unsealed") == 1 and a.refused.get("bad_seal") == 1
    assert a.refused.get("wildcard") == 1
    # a sealed sample replayed by the stranger (as seen on the bus: key, payload, seal) is
    # refused too
    b.publisher(k.robot_pose(1), Pose).put(pose(3, x=30.0))
    await poses.wait_for(lambda: poses.get(k.robot_pose(1)).x == 30.0, 3.0, "second pose")
    item = poses.items[k.robot_pose(1)]
    x.session.put(item.key, item.payload, attachment=item.attachment)
    await asyncio.sleep(0.3)
    assert a.refused.get("replayed") == 1


async def test_wildcard_puts_are_dropped_without_a_key_too():
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as sa,
        session(loopback(ep, listen=False, site=SITE)) as sb,
    ):
        a, b = Bus(sa, SITE), Bus(sb, SITE)
        cmds = a.inbox(a.keys.robot_cmd("*"), bytes)
        await routes(b, a)
        for key in (
            a.keys.robot_cmd("*"),
            f"{a.keys.prefix}/robot/4/**",
            f"{a.keys.prefix}/robot/4/cm$*",
        ):
            b.session.put(key, b"{}")
        b.session.put(a.keys.robot_cmd(4), b"{}")
        await cmds.wait_for(lambda: len(cmds) >= 1, 3.0, "the concrete put")
        await asyncio.sleep(0.2)
        assert [i.key for i in (cmds.get_nowait(), cmds.get_nowait()) if i] == [a.keys.robot_cmd(4)]
        assert a.refused["wildcard"] == 3
        a.close()
        b.close()


async def test_a_strangers_queryable_cannot_answer_for_a_latched_key(trio):
    a, b, x = trio
    k = a.keys
    b.publisher(k.fleet_state(), FleetState, latched=True).put(FleetState(t=time.time()))
    x.session.declare_queryable(
        k.fleet_state(), lambda q: q.reply(k.fleet_state(), b'{"t": 1.0, "stale": [1, 2, 3]}')
    )
    await routes(a, b, x)
    replies = await a.get(k.fleet_state(), FleetState)
    assert [r.value.stale for r in replies if r.ok] == [[]]  # only the sealed answer
    assert a.refused.get("unsealed") == 1


async def test_a_foreign_delete_of_a_configured_obstacle_is_undone_without_a_key():
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as sv,
        session(loopback(ep, listen=False, site=SITE)) as sx,
    ):
        bus, x = Bus(sv, SITE), Bus(sx, SITE)
        vision = VisionService(bus, {1: 1}, obstacles={"o1": (640.0, 300.0, 25.0)})
        await vision.startup()
        seen = x.inbox(x.keys.obstacle("*"), Obstacle)
        await routes(bus, x)
        bus.token("test", "vision")  # and x knows vision's subscription: else the delete
        await x.wait_alive("test", "vision")  # it sends may go nowhere
        x.session.delete(x.keys.obstacle("o1"))

        def restored() -> bool:  # vision's first put may reach x too: wait for the restore
            items = list(seen._items)
            gone = next((n for n, it in enumerate(items) if it.deleted), None)
            later = gone is not None and any(it.ok for it in items[gone + 1 :])
            return later and vision.obstacles_restored >= 1

        await seen.wait_for(restored, 3.0, "the restore")
        assert vision.obstacles_restored == 1
        latched = await x.get(x.keys.obstacle("o1"), Obstacle)
        assert [r.value.radius for r in latched if r.ok] == [25.0]
        bus.close()
        x.close()


def test_the_frame_gate_believes_no_single_jump_and_resyncs():
    gate = FrameGate(CoreSettings(max_seq_jump=300, resync_s=1.0))
    assert gate.newest([5, 6], 0.0) == 6
    gate.stepped(6, 0.0)
    assert gate.newest([7, 10**9], 0.05) == 7  # the poisoned number is not believed
    gate.stepped(7, 0.05)
    assert gate.newest([10**9], 0.1) is None and gate.refused >= 2
    assert gate.newest([3], 0.1) is None  # backwards: not a new frame
    assert gate.newest([3], 1.2) == 3  # nothing stepped for a second: believe the source
    gate.stepped(3, 1.2)
    gate.reset()  # the source restarted (its liveliness token came back)
    assert gate.newest([1], 1.25) == 1
    assert not math.isnan(gate.t_last)


# --------------------------------------------------------------------------- key files


@pytest.fixture
def site_keys(tmp_path):
    public = new_site_keys(tmp_path / "keys")
    return public, public.parent


def test_a_site_s_keys_load_and_sign_for_their_roles_only(site_keys):
    public, folder = site_keys
    s = site_sealer(public, folder, ["vision", "controller", "operator"])
    assert sorted(s.signing) == ["controller", "vision"]  # people's roles sign nothing
    assert oct((folder / "vision.key").stat().st_mode & 0o777) == "0o600"
    att = s.seal("robot_pose", "cellfleet/lab/robot/1/pose", b"{}")
    client = Sealer(load_public_keys(public))  # verifies, cannot sign
    assert client.check("robot_pose", "cellfleet/lab/robot/1/pose", b"{}", att)[0] is None
    with pytest.raises(ValueError):
        client.seal("robot_pose", "cellfleet/lab/robot/1/pose", b"{}")
    with pytest.raises(BadInput, match="never overwritten"):
        new_site_keys(folder)


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda p: p.chmod(0o666), "readable by others"),
        (lambda p: p.chmod(0o640), "readable by others"),
        (lambda p: p.write_text("00" * 32 + "\n"), "degenerate"),
        (lambda p: p.write_text("ab" * 16 + "\n"), "64 hex digits"),  # a 16-byte key
        (lambda p: p.write_text("zz" * 32 + "\n"), "64 hex digits"),
        (lambda p: p.write_text("# only\n# comments\n"), "one key line"),
        (lambda p: p.write_bytes(b"\xff" * 64), "not text"),
        (lambda p: p.write_text("# padding\n" * 500 + "ab" * 32), "at most 4096"),
    ],
)
def test_a_bad_private_key_file_is_refused_with_one_line(site_keys, make, reason):
    public, folder = site_keys
    make(folder / "vision.key")
    with pytest.raises(BadInput, match=reason) as err:
        site_sealer(public, folder, ["vision"])
    assert "\n" not in str(err.value) and "vision" in str(err.value)


def test_devices_fifos_and_links_to_them_are_refused_unread(site_keys, tmp_path):
    """/dev/zero was read until MemoryError and a FIFO blocked for ever: neither is read."""
    public, folder = site_keys
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for path in (Path("/dev/zero"), fifo, tmp_path):
        (folder / "vision.key").unlink()
        (folder / "vision.key").symlink_to(path)
        with pytest.raises(BadInput, match="not a regular file"):
            site_sealer(public, folder, ["vision"])
    with pytest.raises(BadInput, match="not a regular file"):
        load_public_keys(fifo)


def test_a_bad_public_key_file_is_refused(site_keys, tmp_path):
    public, folder = site_keys
    bad = tmp_path / "bad.pub"
    for text, reason in (
        ('vision = "' + "00" * 32 + '"', "degenerate"),
        ('vision = "01' + "00" * 31 + '"', "degenerate"),  # the identity point
        ('pilot = "' + "ab" * 32 + '"', "expected"),
        ("# nothing\n", "lists no role"),
        (public.read_text() + public.read_text().splitlines()[1], "listed twice"),
    ):
        bad.write_text(text)
        with pytest.raises(BadInput, match=reason):
            load_public_keys(bad)
    other = new_site_keys(tmp_path / "other")  # another site's private key: refused
    (folder / "vision.key").unlink()
    (folder / "vision.key").write_bytes((other.parent / "vision.key").read_bytes())
    (folder / "vision.key").chmod(0o600)
    with pytest.raises(BadInput, match="does not match"):
        site_sealer(public, folder, ["vision"])


def test_the_window_is_at_most_30_s():
    with pytest.raises(ValueError, match="window_s"):
        Sealer(PUBLIC, window_s=3600.0)
    with pytest.raises(msgspec.ValidationError, match="window_s"):
        msgspec.convert({"window_s": 3600.0}, SecurityConfig)
    assert Sealer(PUBLIC, window_s=30.0).window_s == 30.0


@pytest.mark.parametrize(
    ("spoil", "needle"),
    [
        (lambda folder: (folder / "missions.key").chmod(0o644), "readable by others"),
        (lambda folder: (folder / "missions.key").write_text("00" * 32), "degenerate"),
        (lambda folder: None, "window_s"),
    ],
)
def test_cellfleet_run_refuses_bad_keys_with_one_line_and_exit_2(site_keys, tmp_path, spoil,
                                                                 needle):  # fmt: skip
    public, folder = site_keys
    spoil(folder)
    window = 3600.0 if needle == "window_s" else 5.0
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(f'[security]\nkeys = "{public}"\nprivate_keys = "{folder}"\n'
                   f"window_s = {window}\n")  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "run", "--config", str(cfg), "--only", "missions",
         "--check"], capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert needle in lines[0]


async def test_a_new_sealed_vision_resets_the_controllers_gate_a_token_does_not():
    """A restarted vision (a new sender with the vision key) numbers its frames afresh and is
    believed at once; a stranger's batch is refused whatever its number. The controller's
    clock stands still, so the gate's own resync after 1 s cannot be what lets it in."""
    from control.messages import PoseBatch
    from fleet.controller_service import ControllerService, RobotSetup
    from fleet.lifecycle import Service

    ep = free_tcp_endpoint()
    frozen = time.time()
    with (
        session(loopback(ep, listen=True, site=SITE)) as sc,
        session(loopback(ep, listen=False, site=SITE)) as s1,
        session(loopback(ep, listen=False, site=SITE)) as s2,
    ):
        ctrl = ControllerService(Bus(sc, SITE, sealer=sealer("controller")), [RobotSetup(1)],
                                 clock=lambda: frozen)  # fmt: skip
        service = Service([ctrl], bus=ctrl.bus, grace_s=2.0)
        task = asyncio.ensure_future(service.serve())
        first, second = Bus(s1, SITE, sealer=sealer("vision")), Bus(s2, SITE, sealer=sealer("vision"))
        await first.wait_alive("controller", "0")
        await second.wait_alive("controller", "0")

        pubs = {bus: bus.publisher(bus.keys.camera_poses("cam0"), PoseBatch)
                for bus in (first, second)}  # fmt: skip

        def put(bus: Bus, seq: int) -> None:
            pubs[bus].put(PoseBatch(cam="cam0", seq=seq, t=frozen, poses=[pose(seq)]))

        async def gate_at(seq: int, what: str) -> None:  # (batches are stepped off the loop)
            deadline = time.monotonic() + 5.0
            while not ("cam0" in ctrl._gates and ctrl._gates["cam0"].last == seq):
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                await asyncio.sleep(0.02)

        for seq in (500, 501):
            put(first, seq)
        await gate_at(501, "the first vision's frames")
        put(second, 1)  # a restarted vision: its first frame
        await gate_at(1, "the restarted vision believed")
        second.token("vision", "cam0")  # tokens change nothing now
        put(first, 502)  # the old process, still about: 500 frames ahead, not believed
        put(second, 2)
        await gate_at(2, "the new vision's next frame")
        service.handle_exit()
        await asyncio.wait_for(task, 10.0)
        for bus in (first, second):
            bus.close()


class CountingKey:
    """A public key that counts its signature checks."""

    def __init__(self, key) -> None:
        self.key, self.calls = key, 0

    def verify(self, signature: bytes, data: bytes) -> None:
        self.calls += 1
        self.key.verify(signature, data)


@pytest.mark.parametrize("n", [2, 3, 5, 8, 21, 64])
def test_a_tree_seal_vouches_for_each_sample_alone_with_one_signature(n):
    s = sealer("controller")
    items = [(f"cellfleet/lab/robot/{i}/state", json.dumps({"rid": i}).encode()) for i in range(n)]
    seals = s.seal_many("robot_state", items)
    counting = CountingKey(PUBLIC["controller"])
    reader = Sealer({**PUBLIC, "controller": counting})
    for (key, payload), att in zip(items, seals, strict=True):
        problem, info = reader.check("robot_state", key, payload, att)
        assert problem is None and info.role == "controller"
    assert counting.calls == 1  # one signature for the tree, whatever the order
    for (key, payload), att in zip(reversed(items), seals, strict=True):
        assert Sealer(PUBLIC).check("robot_state", key, payload, att)[0] == (
            None if key == items[seals.index(att)][0] else "bad_seal"
        )
    key, payload = items[-1]
    att = seals[-1]
    fresh = Sealer(PUBLIC)
    assert fresh.check("robot_state", key, payload + b" ", att)[0] == "bad_seal"
    assert fresh.check("robot_state", key, payload, att[:-1])[0] == "bad_seal"
    assert fresh.check("robot_state", key, payload, att + bytes(32))[0] == "bad_seal"
    forged = bytearray(att)
    forged[-1] ^= 1  # a sibling hash changed
    assert fresh.check("robot_state", key, payload, bytes(forged))[0] == "bad_seal"
    assert fresh.check("robot_pose", key, payload, att)[0] == "wrong_role"
    guard = Freshness(Sealer(PUBLIC))
    assert guard.accept("robot_state", key, payload, att, deleted=False) is None
    assert guard.accept("robot_state", key, payload, att, deleted=False) == "replayed"
    assert guard.accept("robot_state", key, payload, att, deleted=True) == "bad_seal"


def test_a_tree_seal_cannot_be_replayed_on_another_sample_of_its_tree():
    s = sealer("controller")
    items = [(f"cellfleet/lab/robot/{i}/state", b'{"rid": %d}' % i) for i in range(4)]
    seals = s.seal_many("robot_state", items)
    reader = Sealer(PUBLIC)
    for i, (key, payload) in enumerate(items):
        for j, att in enumerate(seals):
            assert (reader.check("robot_state", key, payload, att)[0] is None) == (i == j)

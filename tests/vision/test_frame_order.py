"""Vision's frame order over real zenoh on loopback: rendered JPEG frames from a camera
session, a stranger's forged frame number, a restarting source. One frame numbered 10**15
must not blind vision (it used to keep the highest number forever and skip every real
frame after it); a source that starts numbering again is believed after the gate's resync
(``control.fleet_core.FrameGate``, the controllers' rule), or at once after
``VisionService.reset_frame_gate()``."""

from __future__ import annotations

import asyncio
import logging
import time

import pytest
import zenoh
from scenario_helpers import shipped
from waits import until

from control.fleet_core import CoreSettings
from control.messages import PoseBatch
from fleet.bus import Bus
from fleet.seal import Sealer
from fleet.session import free_tcp_endpoint, loopback, session
from fleet.vision_service import VisionService
from sim.world import SimWorld
from vision.estimation import EstimatorConfig
from vision.sources import encode_jpeg, frame_attachment

SITE = "visiongate"
FORGED = 10**15
WAIT_S = 10.0  # a frame's poses take ~20 ms here; two busy processes beside us are fine


class Clock:
    """Vision's clock, moved only by the test: the gate's resync depends on it alone."""

    def __init__(self) -> None:
        self.t = time.time()

    def __call__(self) -> float:
        return self.t


class Rig:
    """A vision service, the camera feeding it, and a stranger on the same bus."""

    def __init__(self, vision: VisionService, camera: Bus, stranger: Bus, clock: Clock):
        self.vision, self.camera, self.stranger, self.clock = vision, camera, stranger, clock
        self.key = camera.keys.camera_frame("cam0")
        self.batches = camera.inbox(camera.keys.camera_poses("cam0"), PoseBatch)
        scn = shipped("circle")
        self.jpeg = encode_jpeg(SimWorld.from_scenario(scn).frame(0.0))  # robot 1 in view
        self.seqs: list[int] = []  # of every batch vision published

    async def frame(self, seq: int, *, by: Bus | None = None, dt: float = 0.05):
        """Puts one rendered frame numbered ``seq``, ``dt`` after the last one on vision's
        clock, and waits until vision has dealt with it: the batch it published for it, or
        None if it refused the frame."""
        v = self.vision
        refused = getattr(v, "frames_refused", 0)
        self.clock.t += dt
        # BLOCK: zenoh's default for a put (DROP) may drop a 130 kB frame's fragments when
        # the sender's thread is slow to drain them (a loaded machine), and this test must
        # know which frames vision got
        sender = by or self.camera
        meta = frame_attachment(self.clock.t, seq)
        seal = sender.seal(self.key, self.jpeg, extra=meta)  # (None: a bus without keys)
        sender.session.put(self.key, self.jpeg, attachment=meta if seal is None else seal,
                           congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip

        refused_seals = sum(v.bus.refused.values())

        def answered() -> bool:  # (counters: polled)
            return (len(self.batches) > 0 or getattr(v, "frames_refused", 0) > refused
                    or sum(v.bus.refused.values()) > refused_seals)  # fmt: skip

        try:
            await until(answered, f"vision's answer to frame {seq}", WAIT_S)
        except AssertionError as exc:  # where it got stuck
            raise AssertionError(f"{exc} (vision: {v.frames} frames, {v.corrupt} corrupt, "
                                 f"frames_in version {v.frames_in.version})") from None  # fmt: skip
        item = self.batches.get_nowait()
        if item is None:
            return None
        assert item.ok and not len(self.batches), item
        self.seqs.append(item.value.seq)
        return item.value


@pytest.fixture
async def rig(request):
    """``indirect`` with True: vision and the camera hold the site's keys (the camera a
    ``world`` key), the stranger none."""
    keys = getattr(request, "param", False)
    world = Sealer.random(("world", "vision")) if keys else None
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as sv,
        session(loopback(ep, listen=False, site=SITE)) as sc,
        session(loopback(ep, listen=False, site=SITE)) as sx,
    ):
        vbus = Bus(sv, SITE, sealer=world and Sealer(world.public, {"vision": world.signing["vision"]}))
        camera = Bus(sc, SITE, sealer=world and Sealer(world.public, {"world": world.signing["world"]}))
        stranger = Bus(sx, SITE)
        scn = shipped("circle")
        g = scn.camera.geometry()
        clock = Clock()
        # (the gate's rules: CoreSettings' defaults, the controllers', as ``cellfleet run``)
        vision = VisionService(vbus, {1: 1}, fps=1.0 / scn.dt, width=g.width, height=g.height,
                               estimator=EstimatorConfig(dt=scn.dt), clock=clock)  # fmt: skip
        await vision.startup()
        run = asyncio.create_task(vision.run())
        rig = Rig(vision, camera, stranger, clock)
        camera.token("test", "camera")  # vision knows the camera's subscription to its poses
        await vbus.wait_alive("test", "camera")
        for bus in (camera, stranger):  # and both know vision's subscription to the frames
            await bus.wait_alive("vision", "cam0")
        try:
            yield rig
        finally:
            run.cancel()
            with pytest.raises(asyncio.CancelledError):
                await run
            await vision.shutdown()
            for bus in (vbus, camera, stranger):
                bus.close()


async def test_a_forged_frame_number_does_not_blind_vision_and_a_restart_resyncs(rig):
    v = rig.vision
    for seq in range(1, 6):
        batch = await rig.frame(seq)
        assert batch is not None and [p.rid for p in batch.poses] == [1]
    # a stranger's single frame numbered 10**15 (a real picture, only its number forged)
    assert await rig.frame(FORGED, by=rig.stranger) is None, "the forged number was believed"
    assert v.frames_refused == 1
    for seq in range(6, 11):  # the real frames that follow are tracked, every one
        batch = await rig.frame(seq)
        assert batch is not None and [p.rid for p in batch.poses] == [1], seq
    assert rig.seqs == list(range(1, 11)) and v.frames_skipped == 0
    # the camera restarts: its numbers start again at 1. Behind the last frame: not believed
    # until the gate has believed nothing for resync_s (vision's clock moves 0.05 s a frame)
    assert await rig.frame(1) is None and await rig.frame(2) is None
    assert v.frames_refused == 3
    assert v.frame_gate.settings == CoreSettings()  # max_seq_jump 300, resync_s 1.0
    rig.clock.t += 1.0
    assert (await rig.frame(3)).seq == 3
    assert (await rig.frame(4)).seq == 4
    assert rig.seqs == [*range(1, 11), 3, 4] and v.frames_skipped == 0  # (a resync skips none)


async def test_reset_frame_gate_believes_the_next_frame_at_once(rig, caplog):
    """The hook for a new (validly sealed) sender: its numbering is believed at once."""
    caplog.set_level(logging.WARNING, logger="cellfleet.vision")
    v = rig.vision
    for seq in range(100, 103):
        assert (await rig.frame(seq)).seq == seq
    assert await rig.frame(1) is None  # behind: not believed ...
    v.reset_frame_gate()
    assert (await rig.frame(1)).seq == 1  # ... until the gate was reset
    assert (await rig.frame(2)).seq == 2
    assert await rig.frame(FORGED) is None  # and the rule holds again at once
    assert v.frames_refused == 2
    for _ in range(30):  # refusals are logged as counts, not one line per frame (the
        assert await rig.frame(0, dt=0.0) is None  # clock stands: no resync meanwhile)
    lines = [r.getMessage() for r in caplog.records if r.name == "cellfleet.vision"]
    assert v.frames_refused == 32 and len(lines) == 3 and "(3 so far)" in lines[-1], lines


@pytest.mark.parametrize("rig", [True], indirect=True)
async def test_with_keys_only_sealed_frames_count_and_a_new_sender_is_believed_at_once(rig):
    """The world seals its frames: a stranger's frame (no seal, or a real seal with another
    number) sets nothing; a restarted world (a new sender with the world key) numbers its
    frames afresh and is believed at once, without the gate's 1 s resync."""
    v = rig.vision
    for seq in range(100, 103):
        assert (await rig.frame(seq)).seq == seq
    assert await rig.frame(FORGED, by=rig.stranger) is None  # unsealed
    assert await rig.frame(1, by=rig.stranger) is None
    assert v.bus.refused.get("unsealed") == 2 and v.frames_refused == 0  # not even gated
    world = rig.camera.sealer
    restarted = Sealer(world.public, world.signing)  # the same key, a new process
    rig.camera.sealer = restarted
    assert (await rig.frame(1, dt=0.0)).seq == 1  # believed at once: the clock stood still
    assert (await rig.frame(2)).seq == 2
    rig.camera.sealer = world  # the old process, still about, far ahead: not believed
    assert await rig.frame(500) is None and v.frames_refused == 1
    assert rig.seqs == [100, 101, 102, 1, 2]

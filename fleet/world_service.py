"""The simulated-world component: simulated robots and the simulated camera, over zenoh.

Takes wheel commands (``P/robot/<rid>/cmd``, latest wins; a command older than its
``ttl_ms`` counts as stop, as robot firmware does), advances the physics in real time and
publishes camera frames as JPEG on ``P/camera/<cam>/frame`` with ``{"t", "seq"}`` (capture
time, sequence number) as the attachment, so vision can run on any machine against it.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable

import cv2
import numpy as np
import zenoh

from control.messages import WheelCommand
from fleet.bus import Bus
from sim.world import SimWorld
from vision.sources import frame_attachment

log = logging.getLogger("cellfleet.world")


class WheelsToWorld:
    """The wheels simulated firmware drives, handed from its threads to the world on the
    loop (``SimWorld`` is the loop's). A fleet frame sets 16 robots at once; one loop call
    per batch of them is enough (latest wins per robot: the world does not move between),
    where a call per robot was a wake-up of the loop each."""

    def __init__(self, bus: Bus, world: SimWorld, rids: dict[int, int]) -> None:
        self.bus, self.world, self.rids = bus, world, rids  # radio address -> rid
        self._lock = threading.Lock()
        self._pending: dict[int, tuple[float, float]] = {}

    def on_wheels(self, addr: int, left: float, right: float, now: float) -> None:
        """Firmware thread (SimFirmware's ``on_wheels``)."""
        rid = self.rids.get(addr)
        if rid is None:
            return
        with self._lock:
            first = not self._pending
            self._pending[rid] = (left, right)
        if first:
            self.bus.post(self._apply)

    def _apply(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        self.world.command_many((rid, left, right) for rid, (left, right) in pending.items())


class WorldService:
    """Steps ``world`` at ``fps`` and publishes its frames."""

    name = "world"

    def __init__(
        self,
        bus: Bus,
        world: SimWorld,
        *,
        cam: str = "cam0",
        fps: float = 20.0,
        jpeg_quality: int = 90,
        clock: Callable[[], float] = time.time,
        on_truth: Callable | None = None,
        radio_url: str | None = None,
        radio_addresses: dict[int, int] | None = None,
        publish_frames: bool = True,
    ) -> None:
        self.bus, self.world, self.cam, self.fps = bus, world, cam, fps
        self.jpeg_quality = jpeg_quality
        self.clock = clock
        self.on_truth = on_truth  # called with each frame's ground truth (reports)
        # Commands over zenoh, or the radio's bytes through simulated firmware on a serial URL.
        self.radio_url = radio_url
        self.radio_addresses = radio_addresses or {}  # radio address -> rid
        self.firmware = None
        self.seq = 0
        self.stale_commands = 0
        # False: the camera is attached to the vision host instead (``vision.sources.SimSource``
        # reading this world), and this service only runs the robots.
        self.publish_frames = publish_frames

    async def startup(self) -> None:
        k = self.bus.keys
        if self.radio_url is None:
            self.cmds = self.bus.latest(k.robot_cmd("*"), WheelCommand)
        else:
            from sim.firmware import SimFirmware

            self.firmware = SimFirmware(
                self.radio_url, addresses=list(self.radio_addresses),
                on_wheels=WheelsToWorld(self.bus, self.world, self.radio_addresses).on_wheels,
            ).start()
        self._frame_key = k.camera_frame(self.cam)
        self._pub = self.bus._track(
            self.bus.session.declare_publisher(
                k.camera_frame(self.cam),
                encoding=zenoh.Encoding.IMAGE_JPEG,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        )
        self.bus.token("world", self.cam)

    async def run(self) -> None:
        period = 1.0 / self.fps
        last = time.monotonic()
        next_t = last
        while True:
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            now_m = time.monotonic()
            if now_m - next_t > period:  # fell behind: skip, never burst
                next_t = now_m
            if self.firmware is None:
                self._apply_commands(now_m)
            self.world.advance(now_m - last)
            last = now_m
            await self._capture()

    async def shutdown(self) -> None:
        self.world.stop()
        if self.firmware is not None:
            await asyncio.to_thread(self.firmware.close)

    def _apply_commands(self, now_m: float) -> None:
        for rid in self.world.ids:
            item = self.cmds.items.get(self.bus.keys.robot_cmd(rid))
            if item is None:
                self.world.stop(rid)
                continue
            cmd = item.value
            if (now_m - item.t_recv) * 1e3 > cmd.ttl_ms:
                self.world.stop(rid)
                self.stale_commands += 1
            else:
                self.world.command(rid, cmd.u_left, cmd.u_right)

    async def _capture(self) -> None:
        t = self.clock()
        self.seq += 1
        truth = self.world.truth(t)
        if self.on_truth is not None:
            self.on_truth(truth)
        if not self.publish_frames:
            return
        ok, jpeg = await asyncio.to_thread(self._render_jpeg, t)
        if not ok:  # pragma: no cover - OpenCV cannot fail on a valid uint8 image
            log.error("JPEG encoding failed for frame %d", self.seq)
            return
        meta = frame_attachment(t, self.seq)
        seal = self.bus.seal(self._frame_key, jpeg, extra=meta)  # the meta after it
        self._pub.put(jpeg, attachment=meta if seal is None else seal)

    def _render_jpeg(self, t: float) -> tuple[bool, bytes]:
        image = self.world.frame(t)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return ok, np.asarray(jpeg).tobytes()


class AttachedCamera:
    """The simulated camera attached to the vision host (a ``vision.sources`` FrameSource):
    ``read()`` renders the world as it is now. The capture time is stamped when the frame is
    complete, as a real camera stamps the end of its exposure."""

    def __init__(self, world: SimWorld, fps: float, clock: Callable[[], float] = time.time) -> None:
        from vision.sources import SourceInfo, SourceStats

        g = world.geometry
        self.world, self.clock = world, clock
        self.info = SourceInfo("sim", "sim", int(g.width), int(g.height), float(fps))
        self.stats = SourceStats()
        self.state = "ok"
        self._seq = 0

    def read(self):
        from vision.sources import Frame

        if self.state == "closed":
            return None
        image = self.world.frame(self.clock())
        self._seq += 1
        self.stats.frames += 1
        return Frame(self._seq, self.clock(), image)

    def close(self) -> None:
        self.state = "closed"

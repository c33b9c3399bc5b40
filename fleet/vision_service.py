"""The vision component: camera frames in, filtered image-plane poses out.

Frames come from the simulated camera over zenoh (``P/camera/<cam>/frame``, JPEG) or from a
local ``cv2.VideoCapture`` source (device, file, URL). Each frame is decoded, searched by the
ROI tracker around the alpha-beta predictions, and the filters' estimates are published as
``P/camera/<cam>/poses`` (all of a frame's robots in one message, what controllers step on) and
``P/robot/<rid>/pose`` (only for robots whose track is not lost: a silent pose is how the
controllers learn to stop). Tracking and filtering are ``vision.pipeline.VisionStep``, the
step the lockstep runner runs too, so a pose means the same thing in both. Decoding and
detection run in a worker thread so the loop stays responsive; a corrupt frame is counted
and skipped (the filters keep their state). The frame numbers of the zenoh source pass the
controllers' gate (``control.fleet_core.FrameGate``): no single frame can blind vision with
a huge number, and a source that numbers afresh is believed after ``resync_s``, or at once
after :meth:`VisionService.reset_frame_gate`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

import numpy as np

from common.errors import BadInput
from control.fleet_core import CoreSettings, FrameGate
from control.messages import CameraInfo, Obstacle, Pose, PoseBatch
from fleet.bus import RAW, Bus
from fleet.seal import NewSenders, extra_of
from vision.estimation import EstimatorConfig
from vision.pipeline import VisionStep, tracker_for
from vision.sources import SourceError, decode_jpeg, frame_meta, open_source

log = logging.getLogger("cellfleet.vision")


class VisionService:
    """Tracks ``robots`` (rid -> marker id) in the frames of camera ``cam``."""

    name = "vision"

    def __init__(
        self,
        bus: Bus,
        robots: dict[int, int],
        *,
        cam: str = "cam0",
        detector: str = "aruco",
        fps: float = 20.0,
        width: int = 1280,
        height: int = 720,
        source: object = "zenoh",
        estimator: EstimatorConfig | None = None,
        obstacles: dict[str, tuple[float, float, float]] | None = None,
        clock: Callable[[], float] = time.time,
        settings: CoreSettings | None = None,
    ) -> None:
        self.bus, self.cam, self.fps = bus, cam, fps
        self.width, self.height = width, height
        self.rids = list(robots)
        self.markers = [robots[r] for r in self.rids]
        self.detector_kind = detector
        self.source_spec = source
        # vision's per-frame step, the same as the lockstep runner's; its tracker at startup
        self.step = VisionStep(
            self.rids, estimator or EstimatorConfig(dt=1.0 / fps), markers=self.markers, cam=cam
        )
        self.clock = clock
        self.static_obstacles = dict(obstacles or {})  # oid -> (x, y, radius) px, from config
        self.frames = 0
        self.frames_skipped = 0  # camera frames never tracked (newer ones came first)
        # the zenoh source's frame numbers: the controllers' rule (``settings``: the gate's
        # max_seq_jump and resync_s; pass the controllers' own), judged on ``clock``
        self.frame_gate = FrameGate(settings)
        self.frames_refused = 0  # frames whose number the gate did not believe
        self._senders = NewSenders()  # of the sealed frames (fleet.seal)
        self.obstacles_restored = 0
        self.corrupt = 0
        self.mirrored = False
        self.process_ms: list[float] = []

    @property
    def measurement_gains(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The alpha-beta gains the controllers must match (see ``control.observer``)."""
        return self.step.measurement_gains

    @property
    def est(self):
        """The pose filters (``vision.estimation.PoseEstimator``), for reports and tests."""
        return self.step.est

    async def startup(self) -> None:
        self.step.tracker = tracker_for(self.detector_kind, self.markers)
        k = self.bus.keys
        self.batch_pub = self.bus.publisher(k.camera_poses(self.cam), PoseBatch, express=True)
        self.pose_pub = {r: self.bus.publisher(k.robot_pose(r), Pose, skip_unmatched=True)
                         for r in self.rids}  # fmt: skip
        self.info_pub = self.bus.publisher(k.camera_info(self.cam), CameraInfo, latched=True)
        self._publish_info()
        self.obstacle_pubs = {}
        for oid, (x, y, r) in self.static_obstacles.items():
            pub = self.bus.publisher(k.obstacle(oid), Obstacle, latched=True)
            pub.put(Obstacle(oid=oid, cam=self.cam, x=x, y=y, radius=r, t=self.clock()))
            self.obstacle_pubs[pub.key] = pub
        if self.obstacle_pubs:
            self.bus.subscribe(k.obstacle("*"), RAW, self._guard_obstacle)
        if self.source_spec == "zenoh":
            self.frames_in = self.bus.latest(k.camera_frame(self.cam), RAW)
        elif isinstance(self.source_spec, str | int):
            try:
                self.capture = open_source(self.source_spec)
            except SourceError as exc:
                raise BadInput(f"camera.source: {exc}") from exc
        else:  # an opened FrameSource (e.g. the simulated camera attached to this host)
            self.capture = self.source_spec
        self.bus.token("vision", self.cam)

    def _guard_obstacle(self, item) -> None:
        """Configured obstacles are this component's: another client's DELETE or PUT on one
        is undone at once (and logged), so no robot is steered into it."""
        pub = self.obstacle_pubs.get(item.key)
        if pub is None or (not item.deleted and item.payload == pub.last):
            return  # not ours, or our own put coming back
        self.obstacles_restored += 1
        log.warning("obstacle %s was %s by another client: restored (%d so far)", item.key,
                    "deleted" if item.deleted else "overwritten", self.obstacles_restored)  # fmt: skip
        pub.put_raw(pub.last)

    async def run(self) -> None:
        if self.source_spec == "zenoh":
            await self._run_zenoh()
        else:
            await self._run_capture()

    async def shutdown(self) -> None:
        cap = getattr(self, "capture", None)
        if cap is not None:
            cap.close()

    def reset_frame_gate(self) -> None:
        """Believe the next frame's number whatever it is (a source that starts numbering
        afresh), instead of only after ``resync_s`` without a believed frame: the frame loop
        calls it on the first validly sealed frame of a new sender. On the loop (from
        another thread: through ``bus.post``)."""
        self.frame_gate.reset()

    # -- sources -----------------------------------------------------------------------
    async def _run_zenoh(self) -> None:
        key = self.bus.keys.camera_frame(self.cam)
        gate, jump = self.frame_gate, self.frame_gate.settings.max_seq_jump
        last_item = None
        while True:
            await self.frames_in.updated.wait()
            self.frames_in.updated.clear()
            item = self.frames_in.items.get(key)
            if item is None or item is last_item:
                continue  # (a delete, or an update that brought no new frame)
            last_item = item
            now = self.clock()
            if self.bus.sealer is not None and self._senders.first(item.attachment):
                self.reset_frame_gate()  # a new camera process's first sealed frame
            t, seq = frame_meta(extra_of(item.attachment), now)
            if seq is None:  # no usable number: the next one
                seq = 0 if gate.last is None else gate.last + 1
            if gate.newest((seq,), now) is None:
                self._refused(seq)
                continue
            if gate.last is not None and gate.last < seq <= gate.last + jump:
                self.frames_skipped += seq - gate.last - 1  # (not across a resync or reset)
            gate.stepped(seq, now)
            await self._process(item.value, t, seq, encoded=True)

    def _refused(self, seq: int) -> None:
        """A frame whose number is not believed (behind the last one, or too far ahead):
        counted, and logged as counts (the first few, then every 1000th)."""
        self.frames_refused += 1
        n = self.frames_refused
        if n <= 3 or n % 1000 == 0:
            log.warning("camera %s: frame number %d not believed after frame %s: skipped "
                        "(%d so far)", self.cam, seq, self.frame_gate.last, n)  # fmt: skip

    async def _run_capture(self) -> None:
        """Reads the local source; a simulated camera does not pace itself, so pace it."""
        paced = getattr(getattr(self.capture, "info", None), "kind", "") == "sim"
        period = 1.0 / self.fps
        next_t = time.monotonic()
        while True:
            if paced:
                next_t += period
                await asyncio.sleep(max(0.0, next_t - time.monotonic()))
                if time.monotonic() - next_t > period:
                    next_t = time.monotonic()
            if not await asyncio.to_thread(self._read_and_process):
                self.corrupt += 1
                await asyncio.sleep(0.05)

    def _read_and_process(self) -> bool:
        """Worker thread: one frame from the local source, all the way to the poses."""
        frame = self.capture.read()
        if frame is None:
            return False
        self._process_frame(frame.image, frame.t_capture, frame.seq, False)
        return True

    # -- per frame ---------------------------------------------------------------------
    async def _process(self, data, t: float, seq: int, *, encoded: bool) -> None:
        await asyncio.to_thread(self._process_frame, data, t, seq, encoded)

    def _process_frame(self, data, t: float, seq: int, encoded: bool) -> None:
        """Worker thread (one at a time): decode, then vision's one per-frame step (track,
        filter), then publish the poses. The loop is not involved, so a busy loop never
        delays a pose (zenoh puts are thread-safe)."""
        t0 = time.perf_counter()
        image = self._image(data, encoded)
        sightings = None if image is None else self.step.track(image, t)
        if sightings is None:
            self.corrupt += 1
            return
        self.frames += 1
        found = sightings.found
        if found.any() and (sightings.mirrored > found.sum() / 2) != self.mirrored:
            self.mirrored = not self.mirrored
            self.bus.post(self._publish_info)
        poses = self.step.observe(t, sightings, seq)
        # the batch first: the controllers step on it; the per-robot keys are for the rest
        batch = PoseBatch(cam=self.cam, seq=seq, t=t, poses=poses)
        self.bus.put_many([(self.batch_pub, batch),
                           *((self.pose_pub[pose.rid], pose) for pose in poses)])  # fmt: skip
        self.process_ms.append((time.perf_counter() - t0) * 1e3)
        del self.process_ms[:-4096]

    def _image(self, data, encoded: bool) -> np.ndarray | None:
        """The frame as a BGR image of this camera's size, or None (a corrupt frame)."""
        if encoded:
            image = decode_jpeg(data)
            if image is None:
                return None
        else:
            image = data
        if not isinstance(image, np.ndarray) or image.ndim < 2:
            return None
        if image.shape[0] != self.height or image.shape[1] != self.width:
            return None
        return image

    def _publish_info(self) -> None:
        self.info_pub.put(
            CameraInfo(
                cam=self.cam,
                width=self.width,
                height=self.height,
                fps=self.fps,
                mirrored=self.mirrored,
                t=self.clock(),
            )
        )

"""Every robot's latest pose, from the per-frame batches and the per-robot keys alike.

Vision publishes each frame twice over: one ``PoseBatch`` on ``P/camera/<cam>/poses`` and
one ``Pose`` per robot on ``P/robot/<rid>/pose`` (only while someone subscribes to it). A
reader that wants the whole fleet (the controller, the dashboard) takes the batches. While
batches arrive it does not subscribe to the per-robot keys at all, so where nobody else
reads them vision puts none (at 64 robots, 64 puts a frame it saves); when batches stop for
``stale_s`` it subscribes again (a vision that publishes no batches). A deployment that
mixes a batching vision with one that publishes per-robot poses only is not supported: the
latter's robots are then not seen, and their controllers stop them.
"""

from __future__ import annotations

import math
import time

from control.messages import Pose, PoseBatch
from fleet.bus import Bus


class PoseBoard:
    """The latest pose per robot id; ``stale_s``: how long a batch speaks for its robots."""

    def __init__(self, bus: Bus, stale_s: float) -> None:
        k = bus.keys
        self.bus, self.stale_s = bus, stale_s
        self._rid_of: dict[str, int | None] = {}  # per-robot key -> rid (None: not one)
        self._batched: dict[int, tuple[Pose, float]] = {}  # rid -> (pose, t_recv)
        self._taken: dict[str, float] = {}  # batch key -> t_recv of the last one taken
        self.t_batch = -math.inf  # monotonic time of the last batch taken
        self.per_robot = bus.latest(k.robot_pose("*"), Pose, skip=self._in_batches)
        self.batches = bus.latest(k.camera_poses("*"), PoseBatch)

    def take_batches(self) -> list[PoseBatch]:
        """The batches that arrived since the last call, their poses now on the board. A
        batch on another camera's key (``camera/b/poses`` claiming ``cam = a``) is refused."""
        new = []
        for key, item in list(self.batches.items.items()):
            batch = item.value
            if batch is None or self._taken.get(key) == item.t_recv:
                continue
            self._taken[key] = item.t_recv
            if self.bus.keys.chunk(key, "camera_poses") != batch.cam:
                self.bus.refuse(key, "cam_mismatch")  # camera/a/poses must not speak for b
                continue
            for pose in batch.poses:
                self._batched[pose.rid] = (pose, item.t_recv)
            self.t_batch = max(self.t_batch, item.t_recv)
            new.append(batch)
        if new and not self.per_robot.paused:
            self.per_robot.pause()  # the batches bring them: vision's per-robot puts stop
        return new

    def batched(self) -> bool:
        """Batches are arriving (one within ``stale_s``)."""
        return time.monotonic() - self.t_batch <= self.stale_s

    def latest(self) -> dict[int, tuple[Pose, float]]:
        """rid -> (pose, monotonic arrival) of every robot seen, the newer of its batched
        and per-robot poses."""
        if self.per_robot.paused and not self.batched():
            self.per_robot.resume()  # no batch lately: the per-robot keys are the source
        out: dict[int, tuple[Pose, float]] = {}
        for key, it in list(self.per_robot.items.items()):
            rid = self._rid_of.get(key, -1)
            if rid == -1:
                rid = self._rid_of[key] = self.bus.keys.rid_of(key, "robot_pose")
            if rid is not None and it.value is not None and it.value.rid == rid:
                out[rid] = (it.value, it.t_recv)
        for rid, entry in self._batched.items():
            have = out.get(rid)
            if have is None or entry[0].t >= have[0].t:
                out[rid] = entry
        return out

    def _in_batches(self, key: str) -> bool:
        """zenoh thread: True for a per-robot pose of a robot a batch brought lately."""
        rid = self._rid_of.get(key)
        if rid is None:
            return False  # a key not seen yet: let it through, the board learns its robot
        entry = self._batched.get(rid)
        return entry is not None and time.monotonic() - entry[1] <= self.stale_s

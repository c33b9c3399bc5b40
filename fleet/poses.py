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
from collections.abc import Callable

from control.messages import Pose, PoseBatch
from fleet.bus import Bus, Latest, Received


class PoseBoard:
    """The latest pose per robot id; ``stale_s``: how long a batch speaks for its robots.

    ``on_batch(item)``: the batches are delivered on zenoh's thread as they arrive, for an
    owner that acts on them there (the controller steps at once, without waking its loop);
    it passes each to :meth:`take` under its own lock, the one it holds for :meth:`latest`.
    Without it the batches collect in ``batches`` for :meth:`take_batches` on the loop."""

    def __init__(
        self,
        bus: Bus,
        stale_s: float,
        *,
        on_batch: Callable[[Received[PoseBatch]], None] | None = None,
    ) -> None:
        k = bus.keys
        self.bus, self.stale_s = bus, stale_s
        self._rid_of: dict[str, int | None] = {}  # per-robot key -> rid (None: not one)
        self._batched: dict[int, tuple[Pose, float]] = {}  # rid -> (pose, t_recv)
        self._taken: dict[str, float] = {}  # batch key -> t_recv of the last one taken
        self.t_batch = -math.inf  # monotonic time of the last batch taken
        self.per_robot = bus.latest(k.robot_pose("*"), Pose, skip=self._in_batches)
        self.batches: Latest[PoseBatch] | None = None
        if on_batch is None:
            self.batches = bus.latest(k.camera_poses("*"), PoseBatch)
        else:
            bus.subscribe(k.camera_poses("*"), PoseBatch, on_batch, on_thread=True)

    def take_batches(self) -> list[PoseBatch]:
        """The batches that arrived since the last call (loop side), their poses now on the
        board (see :meth:`take`)."""
        if self.batches is None:
            raise RuntimeError("PoseBoard: batches go to on_batch, not to take_batches")
        new = []
        for item in list(self.batches.items.values()):
            if self._taken.get(item.key) != item.t_recv and (batch := self.take(item)):
                new.append(batch)
        return new

    def take(self, item: Received[PoseBatch]) -> PoseBatch | None:
        """One batch's poses onto the board; the batch, or None for one not to act on: a
        batch on another camera's key (``camera/b/poses`` claiming ``cam = a``) is refused."""
        batch, key = item.value, item.key
        if batch is None:
            return None
        self._taken[key] = item.t_recv
        if self.bus.keys.chunk(key, "camera_poses") != batch.cam:
            self.bus.refuse(key, "cam_mismatch")  # camera/a/poses must not speak for b
            return None
        for pose in batch.poses:
            self._batched[pose.rid] = (pose, item.t_recv)
        self.t_batch = max(self.t_batch, item.t_recv)
        if not self.per_robot.paused:  # the batches bring them: vision's per-robot puts stop
            self.bus.post(self._pause_per_robot)  # (on the loop: a zenoh call, not here)
        return batch

    def _pause_per_robot(self) -> None:
        if self.batched():
            self.per_robot.pause()

    def _resume_per_robot(self) -> None:
        if not self.batched():
            self.per_robot.resume()

    def batched(self) -> bool:
        """Batches are arriving (one within ``stale_s``)."""
        return time.monotonic() - self.t_batch <= self.stale_s

    def latest(self) -> dict[int, tuple[Pose, float]]:
        """rid -> (pose, monotonic arrival) of every robot seen, the newer of its batched
        and per-robot poses."""
        if self.per_robot.paused and not self.batched():
            # no batch lately: the per-robot keys are the source (declared on the loop)
            self.bus.post(self._resume_per_robot)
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

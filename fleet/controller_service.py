"""The controller component: a thin zenoh shell around :class:`control.fleet_core.FleetCore`.

Inputs: ``P/camera/*/poses`` (one batch per frame and camera), ``P/robot/*/pose`` (latest
wins), ``P/robot/*/assign`` (the mission manager's assignments, latched), ``P/obstacle/*``
(latched), ``P/fleet/stop``. Outputs: ``P/robot/<rid>/cmd`` once per camera frame and
``P/robot/<rid>/state`` (latched, throttled to the table's rate).

Everything the fleet decides is in the core (references, gains, modes, arrival, the stops
of stale robots); this shell subscribes, hands the core the latest values with the wall
clock, and publishes what it returns. It steps as soon as a camera's pose batch arrives, on
the zenoh thread that received it: waking the loop first would cost ~0.3 ms a frame, and a
busy loop (a dashboard, the mission manager in the same process) would delay the robots. The
loop publishes the step's states a moment later. Only where no batches come (a vision that
publishes per-robot poses alone) does it wait, on the loop, for a frame's burst of per-robot
poses (a few milliseconds at most) before it steps. A watchdog task asks the core between
frames which robots must stop, and shutdown commands stop to all: any doubt ends in a stop.
The core has one owner at a time (``_core``, a lock): the thread of a batch, or the loop.
With ``log`` every call into the core and its outputs are written as JSON lines
(``control.replay``), so a run can be replayed through the core exactly.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import BinaryIO

import msgspec

from common.histogram import Histogram
from common.keys import spec
from control import replay
from control.fleet_core import (
    CoreSettings,
    FleetCore,
    FrameGate,
    Output,
    ReceivedPose,
    RobotSetup,
    StepRecord,
)
from control.messages import (
    Assignment,
    CommandBatch,
    ManagerHeartbeat,
    Obstacle,
    PoseBatch,
    RobotState,
    WheelCommand,
)
from control.params import ControllerParams
from fleet.bus import Bus, Received, WaitTimeout
from fleet.poses import PoseBoard
from fleet.seal import NewSenders
from fleet.stops import on_fleet_stop

__all__ = ["ControllerService", "RobotSetup", "StepRecord"]

log = logging.getLogger("cellfleet.controller")

STATE_DEFER_S = 0.002  # a step's states are published this long after its commands
MAX_CAMERAS = 16  # cameras whose batches a controller steps on (a gate each)


def _log_now(before: int, after: int) -> bool:
    """A counter went from ``before`` to ``after``: log it? The first few, then every
    1000th (counts, never a line per event: a stranger can make events cheaply)."""
    return before < 3 or before // 1000 != after // 1000


class ControllerService:
    """One component driving ``robots``; ``clock`` is wall time (capture times are wall)."""

    name = "controller"

    def __init__(
        self,
        bus: Bus,
        robots: Sequence[RobotSetup],
        params: ControllerParams | None = None,
        *,
        measurement_gains: tuple[tuple[float, float], tuple[float, float]] | None = None,
        settings: CoreSettings | None = None,
        instance: str = "0",
        clock: Callable[[], float] = time.time,
        on_step: Callable[[StepRecord], None] | None = None,
        log_to: BinaryIO | None = None,
    ) -> None:
        self.bus = bus
        self.on_step = on_step
        self.robots = [r.rid for r in robots]
        self.core = FleetCore(
            robots, params, measurement_gains=measurement_gains, settings=settings
        )
        self.instance = instance
        self.clock = clock
        self.log_to = log_to
        if log_to is not None:
            self._log(replay.setup_event(robots, self.core.params, self.core.settings,
                                         measurement_gains))  # fmt: skip
        self.state_period_s = 1.0 / (spec("robot_state").rate_hz or 10.0)
        self._last_state: dict[int, float] = {}
        self.gate = FrameGate(self.core.settings)
        self._obstacles_version = -1
        self._assign_version = -1
        self.live_incarnation: str | None = None  # the mission manager's, from its heartbeat
        self.vision_tokens = 0  # vision liveliness tokens that appeared (anyone's)
        self.frame_latency_ms = Histogram(step=0.1, top=2000.0)  # the whole run, bounded
        self._epoch = 0  # counts the stops and losses published outside the frame steps
        self._gates: dict[str, FrameGate] = {}  # per camera, for its pose batches
        self._gate_senders: dict[str, NewSenders] = {}  # per camera
        # the core, its gates and the pose board: one owner at a time (a batch's zenoh
        # thread, or the loop); reentrant, as the per-robot path's checks nest
        self._core = threading.RLock()
        self._shut = False  # shutdown's stops are the last commands: no step after them
        # frame numbers a camera's batches skipped (a step still running when newer came)
        self.frames_skipped = 0

    @property
    def steps(self) -> int:
        return self.core.steps

    # -- lifecycle ---------------------------------------------------------------------
    async def startup(self) -> None:
        k = self.bus.keys
        self._pose_key = {r: k.robot_pose(r) for r in self.robots}  # built once: hot path
        self._assign_key = {r: k.robot_assign(r) for r in self.robots}
        self.board = PoseBoard(self.bus, self.core.settings.pose_stale_s,
                               on_batch=self._on_batch)  # fmt: skip
        self.poses = self.board.per_robot
        self.assign = self.bus.latest(k.robot_assign("*"), Assignment | None, fetch=True)
        self._heartbeat_key = k.manager_heartbeat()
        self.heartbeat = self.bus.latest(self._heartbeat_key, ManagerHeartbeat, fetch=True)
        self.obstacles = self.bus.latest(k.obstacle("*"), Obstacle, fetch=True)
        self.cmd_pub = {r: self.bus.publisher(k.robot_cmd(r), WheelCommand, skip_unmatched=True)
                        for r in self.robots}  # fmt: skip
        self.batch_pub = self.bus.publisher(k.controller_cmds(self.instance), CommandBatch)
        self.state_pub = {
            r: self.bus.publisher(k.robot_state(r), RobotState, latched=True) for r in self.robots
        }
        with self._core:
            idle = self.core.idle_states(self.clock())
        self._publish_states_now(idle, force=True)
        on_fleet_stop(self.bus, self.name, self._halt)
        self.bus.token("controller", self.instance)

    async def run(self) -> None:
        tasks = [asyncio.create_task(c) for c in (self._watchdog(), self._watch_vision())]
        try:
            while True:
                await self.poses.updated.wait()
                self.poses.updated.clear()
                if self.board.batched():
                    continue  # the batches drive the steps; these poses only refresh
                self._maybe_step()
                if self._frame_pending():
                    with contextlib.suppress(WaitTimeout):
                        await self.poses.wait_for(self._frame_complete, 0.004, "frame burst")
                    if not self.board.batched():
                        self._maybe_step(force=True)
        finally:
            for t in tasks:
                t.cancel()

    # -- pose batches -------------------------------------------------------------------
    def _on_batch(self, item: Received[PoseBatch]) -> None:
        """zenoh thread: a camera's batch of a new frame; the step runs now, here (one
        message per frame, no burst to wait for, no loop to wake). Each camera numbers its
        own frames (a gate per camera)."""
        batch = item.value
        if batch is None:
            return
        if self.bus.keys.chunk(item.key, "camera_poses") != batch.cam:
            self.bus.refuse(item.key, "cam_mismatch")  # camera/a/poses must not speak for b
            return
        with self._core:
            if self._shut:
                return  # (a batch still in flight on zenoh's thread after shutdown)
            gate = self._gates.get(batch.cam)
            if gate is None:
                if len(self._gates) >= MAX_CAMERAS:
                    self.bus.refuse(item.key, "too_many_cameras")
                    return
                gate = self._gates[batch.cam] = FrameGate(self.core.settings)
            senders = self._gate_senders.setdefault(batch.cam, NewSenders())
            if self.bus.sealer is not None and senders.first(item.attachment):
                gate.reset()  # a new vision process's first sealed batch: it numbers afresh
            refused = gate.refused
            if gate.newest((batch.seq,), self.clock()) is None:
                self._log_refused(gate, refused, f"camera {batch.cam}")
                return  # an old or unbelievable frame number: its poses are not taken
            self.board.take(item)
            if gate.last is not None:
                self.frames_skipped += max(batch.seq - gate.last - 1, 0)
            gate.stepped(batch.seq, self.clock())
            self._step(batch.seq)

    async def _watch_vision(self) -> None:
        """Logs vision tokens appearing (a vision process (re)starting), as counts. A token
        resets no frame gate: anyone on the bus can declare one. A restarted vision, which
        numbers its frames afresh, is believed after the gate's ``resync_s`` without a step
        (or at once after a reset by whoever can tell a new sender's frames are genuine)."""
        alive = self.bus.alive("vision")
        seen = set(alive.present)
        try:
            while True:
                await alive.updated.wait()
                alive.updated.clear()
                new = alive.present - seen
                seen = set(alive.present)
                if new:
                    before = self.vision_tokens
                    self.vision_tokens += len(new)
                    if _log_now(before, self.vision_tokens):
                        log.info("vision liveliness token %s appeared (%d so far); it resets "
                                 "no frame gate (a restarted vision is believed after %.1f s "
                                 "without a frame)", "/".join(min(new)), self.vision_tokens,
                                 self.core.settings.resync_s)  # fmt: skip
        finally:
            alive.close()

    async def shutdown(self) -> None:
        """Commands stop to every robot and reports ``stopped``: the last commands it sends
        (a batch still reaching zenoh's thread after it is not stepped)."""
        with self._core:
            self._shut = True
            now = self.clock()
            out = self.core.stop_all(now)
            self._log_step("stop_all", now, out)
            self._publish(out, force=True)

    def _halt(self, reason: str) -> None:
        """An operator's stop-all: stop now, and ``stopped`` until a mission after it."""
        with self._core:
            now = self.clock()
            out = self.core.halt(now)
            self._log_step("halt", now, out)
            self._publish(out, force=True)

    # -- frame handling ---------------------------------------------------------------
    def _pose(self, rid: int):
        return self.poses.items.get(self._pose_key[rid])

    def _fresh_seqs(self) -> list[int]:
        """Sequence numbers of this robot set's recently received poses."""
        now = time.monotonic()
        stale_s = self.core.settings.pose_stale_s
        return [
            it.value.seq
            for r in self.robots
            if (it := self._pose(r)) is not None and now - it.t_recv <= stale_s
        ]

    def _newest_seq(self) -> int | None:
        """The newest believable new frame (``control.fleet_core.FrameGate``), if any; a
        sequence number the gate does not believe is logged (as counts)."""
        refused = self.gate.refused
        newest = self.gate.newest(self._fresh_seqs(), self.clock())
        self._log_refused(self.gate, refused, "robot poses")
        return newest

    def _log_refused(self, gate: FrameGate, before: int, source: str) -> None:
        """``gate`` refused numbers that jumped too far ahead since it counted ``before``."""
        if gate.refused > before and _log_now(before, gate.refused):
            log.warning("%s: a frame number jumped past the last frame %s: not believed "
                        "(%d so far)", source, gate.last, gate.refused)  # fmt: skip

    def _frame_pending(self) -> bool:
        with self._core:
            return self._newest_seq() is not None and not self._frame_complete()

    def _frame_complete(self) -> bool:
        """Every robot seen recently has reported the newest frame."""
        with self._core:
            newest = self._newest_seq()
            return newest is None or all(seq >= newest for seq in self._fresh_seqs())

    def _maybe_step(self, force: bool = False) -> None:
        """The per-robot path (a vision that publishes no batches): once the burst of a
        frame is complete, or was waited for long enough."""
        with self._core:
            newest = self._newest_seq()
            if self._shut or newest is None or not (force or self._frame_complete()):
                return
            self.gate.stepped(newest, self.clock())
            self._step(newest)

    def _step(self, newest: int) -> None:
        """One frame step (the caller holds ``_core``): on a batch's zenoh thread or on the
        loop; what must run on the loop is posted there."""
        self._sync_inputs()
        now = self.clock()
        poses = self._received(now)
        out = self.core.update(poses, newest, now)
        t_sent = self.clock()
        self._send(out.commands, t_sent)  # commands first: the states can wait, not the robots
        self.frame_latency_ms.add((t_sent - cmd.t_frame) * 1e3 for cmd in out.commands)
        # The states go a moment later, from the loop: a radio gateway on another zenoh
        # thread takes the commands meanwhile without waiting for the interpreter's lock.
        self.bus.post(self.bus.loop.call_later, STATE_DEFER_S, self._publish_states,
                      out.states, now, t_sent, self._epoch)  # fmt: skip
        self._log_step("update", now, out, poses, newest)
        if self.on_step is not None and out.record is not None:
            self.bus.post(self.on_step, out.record)  # (a recorder of the loop's)

    def _publish_states(
        self, states: list[RobotState], now: float, t_sent: float, epoch: int
    ) -> None:
        if epoch != self._epoch or self.bus.session.is_closed():
            return  # a stop, a lost robot or shutdown came in between: its states stand
        due = []
        for state in states:  # the latency the state reports is the real one, to the send
            if state.latency_ms is not None:
                state = msgspec.structs.replace(
                    state, latency_ms=(t_sent - now) * 1e3 + state.latency_ms
                )
            if self._due(state, force=state.mission_done):
                due.append(state)
        self._put_states(due)

    def _received(self, now: float) -> dict[int, ReceivedPose]:
        """The latest pose of every robot on the bus (its own and those other controllers
        drive, which the safety layer keeps clear of), arrival moved from the monotonic clock
        to ours."""
        now_m = time.monotonic()
        out = {rid: ReceivedPose(pose, now - (now_m - t_recv))
               for rid, (pose, t_recv) in self.board.latest().items()}  # fmt: skip
        return out

    def _sync_inputs(self) -> None:
        """Hands the core the assignments and obstacles that changed since the last step
        (nothing to look at while neither table changed: an assignment given again is
        no change, so each is handed over once)."""
        beat = self.heartbeat.get(self._heartbeat_key)
        live = None if beat is None else beat.incarnation
        if self.assign.version != self._assign_version or live != self.live_incarnation:
            self._assign_version = self.assign.version  # (64 robots: ~30 us a frame)
            if live != self.live_incarnation:
                log.info("mission manager %s is live", live)
            self.live_incarnation = live
            for r in self.robots:
                a = self._runnable(r, live)
                if self.core.set_assignment(r, a):
                    self._log(replay.Assign(r, a))
        if self.obstacles.version != self._obstacles_version:
            self._obstacles_version = self.obstacles.version
            # (a snapshot at once: the loop may be adding one while a batch's thread reads)
            items = list(self.obstacles.items.values())
            obstacles = [it.value for it in items if it.value is not None]
            self.core.set_obstacles(obstacles)
            self._log(replay.Obstacles(obstacles))

    def _runnable(self, rid: int, live: str | None) -> Assignment | None:
        """Robot ``rid``'s assignment if the live manager incarnation made it; any other
        (a previous life's, or one served again by someone) is not run: None."""
        key = self._assign_key[rid]
        a = self.assign.get(key)
        if a is not None and (live is None or a.incarnation != live):
            self.bus.refuse(key, "not_live")
            return None
        return a

    # -- safety ------------------------------------------------------------------------
    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(0.02)
            with self._core:
                now = self.clock()
                poses = self._received(now)
                out = self.core.watchdog(poses, now)
                if out.commands:
                    self._log_step("watchdog", now, out, poses)
                    self._publish(out, force=True)

    # -- outputs -----------------------------------------------------------------------
    def _send(self, commands: list[WheelCommand], t: float) -> None:
        """The step's commands as one batch (what the radios take), then on the robots'
        own keys (for everyone else: the simulated world, recorders, dashboards)."""
        if not commands:
            return
        batch = CommandBatch(controller=self.instance, t=t, commands=commands)
        self.bus.put_many([(self.batch_pub, batch),
                           *((self.cmd_pub[cmd.rid], cmd) for cmd in commands)])  # fmt: skip

    def _publish(self, out: Output, force: bool = False) -> None:
        self._epoch += 1  # states of a step still to be published are older than these
        self._send(out.commands, self.clock())
        self._publish_states_now(out.states, force=force)

    def _publish_states_now(self, states: list[RobotState], *, force: bool = False) -> None:
        self._put_states([s for s in states if self._due(s, force=force)])

    def _due(self, state: RobotState, *, force: bool = False) -> bool:
        """A state is published at most at the table's rate unless ``force`` (mode changes
        that matter: lost, stopped, a mission's end)."""
        now_m = time.monotonic()
        if not force and now_m - self._last_state.get(state.rid, -1e18) < self.state_period_s:
            return False
        self._last_state[state.rid] = now_m
        return True

    def _put_states(self, states: list[RobotState]) -> None:
        """Latched states, put together under one seal (``Bus.put_many``)."""
        self.bus.put_many([(self.state_pub[s.rid], s) for s in states])

    def _log(self, event) -> None:
        if self.log_to is not None:
            self.log_to.write(replay.encode_event(event))

    def _log_step(self, call: str, now: float, out: Output, poses=None, seq: int = 0) -> None:
        if self.log_to is not None:
            self._log(replay.step_event(call, now, out, poses, seq))

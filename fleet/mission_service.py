"""The mission manager's zenoh shell: feeds ``control.missions.MissionManager``, publishes its outbox.

Inputs: PUT / DELETE on ``P/mission/<mid>`` (submit / cancel), queries on ``P/missions`` (the
payload is a mission; the reply its resulting ``MissionState``; no payload: the list of every
known mission's state), ``P/robot/*/state`` and the latched ``P/camera/*/info``.
Outputs, all latched: ``P/mission/<mid>/state``, ``P/mission/_rejected/state`` (rejections
that cannot go on their own key), ``P/robot/<rid>/assign`` (an ``Assignment`` or JSON
``null``) and ``P/fleet/state``. At startup every configured robot is unassigned (``null``),
so a controller left with a previous manager's mission stops; at shutdown every open mission
is canceled and its robots unassigned.

Floods: every PUT and DELETE is answered and none is lost. Submissions are handled at most
:data:`BATCH` per loop iteration, then the loop is yielded (vision and the controllers share
it in ``cellfleet demo``), with one manager tick and at most one ``fleet/state`` per batch
(rejections do not change it, so a flood of them publishes none). The inbox refuses newcomers
when full (what waits keeps its order) and answers each refused PUT at once with
``rate_limited``; a refused DELETE is applied at once, after the waiting samples of its own
key, so a cancel is never lost nor overtaken by its mission's PUT.

Run alone: ``python -m fleet.mission_service --config fleet.toml [--listen ...]``.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import msgspec

from common.errors import BadInput
from common.keys import spec
from control.messages import (
    Assignment,
    CameraInfo,
    FleetState,
    ManagerHeartbeat,
    MissionState,
    RobotState,
)
from control.missions import DEFAULT_FAIL_AFTER_S, REJECTED_ID, MissionManager, Outbox
from fleet import config as fleet_config
from fleet.bus import Bus, Inbox, Received, Request
from fleet.lifecycle import run_components
from fleet.session import SessionError, add_zenoh_args, settings_from_args
from fleet.stops import on_fleet_stop

log = logging.getLogger("cellfleet.missions")

BATCH = 64  # samples handled per loop iteration before yielding to the other components
PUBLISH_BATCH = 256  # mission states published per loop iteration (a backlog waits its turn)
INBOX_SIZE = 1024  # submissions waiting; beyond it a PUT is answered rate_limited at once
LOG_PER_S = 20.0  # rejection log lines per second; the rest are counted and summarised
HEARTBEAT_S = 1.0  # s between two heartbeats (the incarnation's)


class _LogBudget:
    """A token bucket for log lines: a flood of rejections must not become a flood of logs."""

    def __init__(self, per_s: float = LOG_PER_S) -> None:
        self.per_s, self.tokens, self.t, self.skipped = per_s, per_s, time.monotonic(), 0

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.per_s, self.tokens + (now - self.t) * self.per_s)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            if self.skipped:
                log.info("(%d mission log lines skipped)", self.skipped)
                self.skipped = 0
            return True
        self.skipped += 1
        return False


class MissionService:
    """Lifecycle component ``missions``: one per site."""

    name = "missions"

    def __init__(
        self,
        bus: Bus,
        manager: MissionManager,
        *,
        instance: str = "0",
        clock: Callable[[], float] = time.time,
        tick_s: float = 0.1,
        inbox_size: int = INBOX_SIZE,
    ) -> None:
        self.bus, self.manager, self.instance = bus, manager, instance
        self.inbox_size = inbox_size
        self.clock, self.tick_s = clock, tick_s
        self.fleet_period_s = spec("fleet_state").period_s or 0.2
        self._t_fleet = -1e18
        self._camera_version = -1
        # this life of the manager: assignments carry it, controllers run only the live one's
        self.incarnation = os.urandom(8).hex()
        self._beats = self._assigned = 0
        self._t_beat = -1e18
        self._log = _LogBudget()
        self._flush_soon = False
        self._pending: deque[tuple[str, MissionState | None]] = deque()  # (key, state | DELETE)
        self._draining = False
        self._omitted_logged = -1e18

    @classmethod
    def from_config(cls, bus: Bus, cfg: fleet_config.FleetConfig, **kw: Any) -> MissionService:
        manager = MissionManager(
            [r.id for r in cfg.robots],
            {cfg.camera.name: (cfg.camera.width, cfg.camera.height)},
            fail_after_s=cfg.missions.fail_after_s,
            keep_finished=cfg.missions.keep_finished,
            max_queued=cfg.missions.max_queued,
            submit_rate_hz=cfg.missions.submit_rate_hz,
            submit_burst=cfg.missions.submit_burst,
            fleet_missions=cfg.missions.fleet_missions,
        )
        return cls(bus, manager, **kw)

    # -- lifecycle ----------------------------------------------------------------------

    async def startup(self) -> None:
        k = self.bus.keys
        self.submissions: Inbox[bytes] = Inbox(
            self.bus,
            k.mission("*"),
            bytes,
            maxsize=self.inbox_size,
            overflow="refuse",
            on_overflow=self._on_refused,
        )
        self.robot_states: Inbox[RobotState] = self.bus.inbox(k.robot_state("*"), RobotState)
        self.cameras = self.bus.latest(k.camera_info("*"), CameraInfo, fetch=True)
        self.mission_states = self.bus.latched_table(k.mission_state("*"))
        self.assignments = self.bus.latched_table(k.robot_assign("*"))
        self.fleet = self.bus.publisher(k.fleet_state(), FleetState, latched=True)
        self.heartbeat = self.bus.publisher(k.manager_heartbeat(), ManagerHeartbeat, latched=True)
        self._beat()  # before any assignment: a controller learns who is live first
        self.bus.serve(k.missions(), self._on_query)
        on_fleet_stop(self.bus, self.name, self._stop_all)
        for rid in sorted(self.manager.robots):  # safety: nothing runs from a previous life
            self.assignments.put(k.robot_assign(rid), None)
        self._publish_fleet(self.clock())
        self.bus.token("missions", self.instance)  # last: alive means ready

    async def run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._consume(self.submissions, self._on_submission, flush=True))
            tg.create_task(self._consume(self.robot_states, self._on_robot_state))
            tg.create_task(self._ticker())

    async def shutdown(self) -> None:
        now = self.clock()
        self._publish(self.manager.shutdown(now))
        self._drain(everything=True)  # before the session closes
        self._publish_fleet(now)

    # -- inputs -------------------------------------------------------------------------

    async def _consume(
        self, inbox: Inbox[Any], handle: Callable[[Received[Any]], None], *, flush: bool = False
    ) -> None:
        """Handles up to BATCH waiting samples, then (``flush``) ticks and publishes once,
        then yields: ``Inbox.get`` returns without suspending while samples wait, so without
        the yield a burst would run to its end before any other component ran."""
        while True:
            batch = [await inbox.get()]
            while len(batch) < BATCH and (item := inbox.get_nowait()) is not None:
                batch.append(item)
            for item in batch:
                try:
                    handle(item)
                except Exception:  # one bad input must not stop the manager
                    log.exception("handling %s failed", item.key)
            if flush:
                self._flush(self.clock())
            await asyncio.sleep(0)

    def _mid_of(self, key: str) -> str:
        """The id chunk of ``P/mission/<mid>`` as sent (the manager judges it)."""
        return key.removeprefix(self.bus.keys.mission("x")[:-1])

    def _on_submission(self, item: Received[bytes]) -> None:
        mid, now = self._mid_of(item.key), self.clock()
        if item.deleted:  # every answer is logged as it is published
            self.manager.cancel(mid, now, answer=True)
        else:
            self.manager.submit(item.payload, now, key_id=mid)

    def _stop_all(self, reason: str) -> None:
        """An operator's stop-all: every open mission canceled, published at once."""
        now = self.clock()
        self.manager.stop_all(now, reason)
        self._flush(now)

    def _on_refused(self, item: Received[bytes]) -> None:
        """A sample the full inbox did not take: answered now, never dropped silently."""
        now = self.clock()
        if item.deleted:  # apply it now, after what waits on its own key (order per key)
            for waiting in [*self.submissions.take(item.key), item]:
                self._on_submission(waiting)
        else:
            self.manager.refuse(
                self._mid_of(item.key), now, f"{self.inbox_size} submissions are already waiting"
            )
        if not self._flush_soon:  # one flush for a whole run of refused samples
            self._flush_soon = True
            self.bus.loop.call_soon(self._deferred_flush)

    def _deferred_flush(self) -> None:
        self._flush_soon = False
        try:
            self._flush(self.clock())
        except Exception:  # e.g. the session closed meanwhile: nothing left to answer on
            log.exception("publishing the answers to refused submissions failed")

    def _on_robot_state(self, item: Received[RobotState]) -> None:
        if item.value is None:
            return  # bad payloads are counted by the bus; DELETEs carry nothing
        rid = self.bus.keys.rid_of(item.key, "robot_state")
        if rid != item.value.rid:
            log.warning("%s carries the state of robot %s: ignored", item.key, item.value.rid)
            return
        self.manager.on_robot_state(item.value, self.clock())

    def _on_query(self, req: Request) -> MissionState | list[MissionState]:
        now = self.clock()
        if not req.payload.strip():
            return self.manager.states()
        state = self.manager.submit(req.payload, now, auto_id=True)
        if state.status == "rejected":  # only answered: nothing to publish
            if self._log.take():
                log.info("mission %s (query) rejected: %s", state.id, state.detail)
        else:
            self._flush(now)
        return state

    async def _ticker(self) -> None:
        while True:
            now = self.clock()
            if self.cameras.version != self._camera_version:
                self._camera_version = self.cameras.version
                for info in self.cameras.values().values():
                    self.manager.set_camera(info.cam, info.width, info.height)
            self._flush(now)
            if time.monotonic() - self._t_fleet >= self.fleet_period_s:  # a real-time rate
                self._publish_fleet(now)
            if time.monotonic() - self._t_beat >= HEARTBEAT_S:
                self._beat()
            await asyncio.sleep(self.tick_s)

    def _beat(self) -> None:
        self._t_beat = time.monotonic()
        self._beats += 1
        self.heartbeat.put(ManagerHeartbeat(incarnation=self.incarnation, seq=self._beats,
                                            t=self.clock()))  # fmt: skip

    def _stamped(self, assignment: Assignment | None) -> Assignment | None:
        """``assignment`` as this incarnation's, numbered (None, "no mission", as it is)."""
        if assignment is None:
            return None
        self._assigned += 1
        return msgspec.structs.replace(assignment, incarnation=self.incarnation,
                                       version=self._assigned)  # fmt: skip

    # -- outputs ------------------------------------------------------------------------

    def _flush(self, now: float) -> None:
        out = self.manager.tick(now)
        self._publish(out)
        if any(s.status != "rejected" for s in out.missions):  # the open missions changed
            self._publish_fleet(now)

    def _publish(self, out: Outbox) -> None:
        """Assignments at once (what the robots do; a few at most); mission states in order
        through a FIFO drained PUBLISH_BATCH per loop iteration, so that answering a flood
        of thousands never holds the loop for long."""
        k = self.bus.keys
        for rid, assignment in out.assignments.items():
            self.assignments.put(k.robot_assign(rid), self._stamped(assignment))
        for state in out.missions:
            if state.status != "rejected" or self._log.take():
                log.info(
                    "mission %s: %s%s",
                    state.id,
                    state.status,
                    f" ({state.detail})" if state.detail else "",
                )
            self._pending.append((k.mission_state(state.id), state))
        for state in out.rejections:  # a live mission's key, or an id that is no key
            if self._log.take():
                log.info("mission %r rejected: %s", state.id, state.detail)
            self._pending.append((k.mission_state(REJECTED_ID), state))
        for mid in out.forget:
            self._pending.append((k.mission_state(mid), None))
        self._drain()

    def _drain(self, *, everything: bool = False) -> None:
        n = len(self._pending) if everything else min(PUBLISH_BATCH, len(self._pending))
        for _ in range(n):
            key, state = self._pending.popleft()
            if state is None:
                self.mission_states.delete(key)
            else:
                self.mission_states.put(key, state)
        if self._pending and not self._draining:
            self._draining = True
            self.bus.loop.call_soon(self._drain_later)

    def _drain_later(self) -> None:
        self._draining = False
        try:
            self._drain()
        except Exception:  # e.g. the session closed meanwhile
            log.exception("publishing mission states failed")

    def _publish_fleet(self, now: float) -> None:
        self._t_fleet = time.monotonic()
        fs = self.manager.fleet_state(now)
        omitted = self.manager.open_count() - len(fs.missions)
        if omitted > 0 and self._t_fleet - self._omitted_logged >= 10.0:
            self._omitted_logged = self._t_fleet
            log.warning(
                "fleet/state lists %d open missions, %d more left out (get %s lists all)",
                len(fs.missions),
                omitted,
                self.bus.keys.missions(),
            )
        self.fleet.put(fs)


# ---------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m fleet.mission_service", description="Run the mission manager of one site."
    )
    p.add_argument("--config", metavar="FILE", help="fleet config (TOML): robots, camera, site")
    p.add_argument("--robots", metavar="IDS", help="robot ids without a config, e.g. 1,2,3")
    p.add_argument(
        "--image",
        metavar="WxH",
        default="1280x720",
        help="image size of camera cam0 without a config (default 1280x720)",
    )
    p.add_argument(
        "--fail-after",
        type=float,
        default=None,
        metavar="S",
        help=f"lost/error/silent time that fails a mission (default {DEFAULT_FAIL_AFTER_S:g} s)",
    )
    p.add_argument(
        "--grace", type=float, default=3.0, metavar="S", help="shutdown grace period (default 3 s)"
    )
    add_zenoh_args(p)
    return p


def _components(args: argparse.Namespace) -> tuple[Any, Callable[[Bus], Sequence[Any]]]:
    if args.config:
        cfg = fleet_config.load(args.config)
        if args.fail_after is not None:
            missions = msgspec.structs.replace(cfg.missions, fail_after_s=args.fail_after)
            cfg = msgspec.structs.replace(cfg, missions=missions)
        return cfg.site, lambda bus: [MissionService.from_config(bus, cfg)]
    try:
        robots = [int(r) for r in (args.robots or "").split(",") if r.strip()]
        w, h = (int(v) for v in args.image.lower().split("x"))
    except ValueError as exc:
        raise BadInput(f"--robots/--image: {exc}") from exc
    fail = args.fail_after if args.fail_after is not None else DEFAULT_FAIL_AFTER_S
    if not robots:
        raise BadInput("--robots: give robot ids (or --config)")
    return args.site, lambda bus: [
        MissionService(bus, MissionManager(robots, {"cam0": (w, h)}, fail_after_s=fail))
    ]


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    args = build_parser().parse_args(argv)
    try:
        site, build = _components(args)
        settings = settings_from_args(args).with_(site=site)
        return run_components(settings, build, grace_s=args.grace, name="missions")
    except BadInput as exc:
        print(f"cellfleet: error: {exc}", file=sys.stderr)
        return 2
    except SessionError as exc:
        print(f"cellfleet: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

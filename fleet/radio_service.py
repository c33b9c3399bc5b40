"""The radio-gateway component: ``P/robot/<rid>/cmd`` of the robots on one radio -> bytes.

A thin zenoh shell around :class:`radio.gateway.RadioGateway` (scheduler, ttl watchdog,
serial link; one fleet frame per control step unless ``fleet_frames`` is off). Commands are handed over straight from zenoh's callback thread (the gateway is
thread-safe), link statistics go to ``P/radio/<name>/state`` (latched), and losing the zenoh
session — the session closing, or a client that no longer reaches any router — puts
``stop-all`` on the wire at once. Shutdown writes ``stop-all`` before it returns.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Mapping

import zenoh

from common.keys import spec
from control.messages import CommandBatch, RadioState, RobotState, WheelCommand
from fleet.bus import Bus, Received, decode_shared, direct
from fleet.stops import on_fleet_stop
from radio.gateway import RadioGateway

log = logging.getLogger("cellfleet.radio")


class RadioService:
    """One radio: ``addresses`` maps robot id -> radio address."""

    def __init__(
        self,
        bus: Bus,
        name: str,
        url: str,
        addresses: Mapping[int, int],
        *,
        baud: int = 115200,
        rate_hz: float = 30.0,
        fleet_frames: bool = True,
        batch_ms: float = 2.0,
        watch_router: bool = False,
    ) -> None:
        self.bus = bus
        self.name = f"radio-{name}"
        self.radio = name
        self.watch_router = watch_router
        self.gateway = RadioGateway(
            name, url, dict(addresses), baud=baud, rate_hz=rate_hz, fleet_frames=fleet_frames,
            batch_ms=batch_ms, on_stats=self._post_stats,
        )  # fmt: skip
        self.rids = set(addresses)
        self.bad_commands = 0
        self._stop = asyncio.Event()
        self._lost = False

    async def startup(self) -> None:
        k = self.bus.keys
        self.state_pub = self.bus.publisher(k.radio_state(self.radio), RadioState, latched=True)
        self._fresh = self.bus.freshness()
        self._state_key = {r: k.robot_state(r) for r in self.rids}
        self._rid_of_key = {k.robot_cmd(r): r for r in self.rids}
        self._state_stale_s = spec("robot_state").stale_s or 1.0
        # Only its own robots' states matter here (who drives them), so it subscribes to
        # their keys alone: several radios share a host, and a delivery costs even unread.
        self.robot_states = {
            r: self.bus.latest(key, RobotState, fetch=True) for r, key in self._state_key.items()
        }
        # The controllers' batches: one delivery a step. And its own robots' keys, for a
        # controller that sends no batches: with several radios on one host each command
        # then reaches only the gateway that sends it.
        self._batched: dict[int, float] = {}  # rid -> when a batch last brought its command
        self._cmd_stale_s = spec("robot_cmd").stale_s or 0.25
        session = self.bus.session
        self.bus._track(session.declare_subscriber(k.controller_cmds("*"), direct(self._on_batch)))
        self._single: dict[int, object] = {}  # rid -> its per-robot subscriber, while needed
        self._tend_singles()
        on_fleet_stop(self.bus, self.name, lambda _reason: self.gateway.on_operator_stop())
        self.bus.token("radio", self.radio)
        log.info(
            "%s: %s at %d baud for robots %s; while the port is down nothing is sent and the "
            "state says connected=false, stats.link.state=down",
            self.name, self.gateway.url, self.gateway.budget.baud,
            ", ".join(map(str, sorted(self.rids))),
        )  # fmt: skip

    def _screened(self, sample: zenoh.Sample, type_) -> tuple[str, object]:
        """zenoh thread: (key, decoded value or None) of a sample that passes the screen
        (concrete key, seal); a bad payload is counted, never raised."""
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
            deleted = sample.kind == zenoh.SampleKind.DELETE
            item = Received(key, None, None, deleted, payload, attachment, 0.0)
            if deleted or not self.bus.screen(key, item, self._fresh):
                return key, None
            value = decode_shared(type_, payload)
        except Exception:  # pragma: no cover - decode never raises, belt and braces
            return "", None
        if not isinstance(value, type_):
            self.bad_commands += 1
            return key, None
        return key, value

    def _on_batch(self, sample: zenoh.Sample) -> None:
        """zenoh thread: a controller's step; this radio's robots' commands go to the
        gateway together (one fleet frame)."""
        key, batch = self._screened(sample, CommandBatch)
        if batch is None:
            return
        now = time.monotonic()
        mine = []
        for cmd in batch.commands:
            if cmd.rid not in self.rids:
                continue
            if not self._owned(cmd.rid):
                self.bus.refuse(key, "no_controller")
                continue
            self._batched[cmd.rid] = now
            mine.append(cmd)
        if mine:
            self.gateway.submit_many(mine)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """zenoh thread: one robot's command. Dropped unread while the batches bring that
        robot's commands (the same commands, already taken)."""
        key = str(sample.key_expr)
        rid = self._rid_of_key.get(key)
        seen = self._batched.get(rid) if rid is not None else None
        if seen is not None and time.monotonic() - seen <= self._cmd_stale_s:
            return
        key, cmd = self._screened(sample, WheelCommand)
        if cmd is None or cmd.rid not in self.rids:
            return
        if rid != cmd.rid:
            self.bus.refuse(key, "rid_mismatch")  # robot/4/cmd must not move robot 1
            return
        if not self._owned(cmd.rid):
            self.bus.refuse(key, "no_controller")
            return
        self.gateway.submit(cmd)

    def _tend_singles(self) -> None:
        """Loop: a robot's own key is subscribed to only while no batch brings its commands
        (a controller that sends no batches); while batches do, the controller's per-robot
        puts then find no subscriber here and are not made."""
        now = time.monotonic()
        for rid in sorted(self.rids):
            seen = self._batched.get(rid)
            batched = seen is not None and now - seen <= self._cmd_stale_s
            sub = self._single.get(rid)
            if batched and sub is not None:
                del self._single[rid]
                self.bus._forget(sub)
            elif not batched and sub is None:
                key = self.bus.keys.robot_cmd(rid)
                self._single[rid] = self.bus._track(
                    self.bus.session.declare_subscriber(key, direct(self._on_sample)))

    async def _tend_loop(self) -> None:
        while True:
            await asyncio.sleep(0.05)
            self._tend_singles()

    def _owned(self, rid: int) -> bool:
        """A controller is driving ``rid``: its state is fresh (the table's staleness)."""
        item = self.robot_states[rid].items.get(self._state_key[rid])
        return item is not None and time.monotonic() - item.t_recv <= self._state_stale_s

    async def run(self) -> None:
        monitor = asyncio.create_task(self._watch_session())
        tend = asyncio.create_task(self._tend_loop())
        try:
            await self.gateway.run(self._stop)
        finally:
            monitor.cancel()
            tend.cancel()

    async def shutdown(self) -> None:
        self._stop.set()
        await asyncio.to_thread(self.gateway.shutdown)

    async def _watch_session(self) -> None:
        """Session gone (closed, or a client with no router): stop-all, once per loss."""
        while True:
            await asyncio.sleep(0.1)
            s = self.bus.session
            lost = s.is_closed() or (self.watch_router and not list(s.info.routers_zid()))
            if lost and not self._lost:
                log.warning("%s: zenoh session lost: stop-all", self.name)
                self.gateway.on_session_lost()
            self._lost = lost

    def _post_stats(self, stats: dict) -> None:
        self.bus.post(self._publish_stats, stats)

    def _publish_stats(self, stats: dict) -> None:
        if self.bus.session.is_closed():
            return
        self.state_pub.put(
            RadioState(
                radio=self.radio,
                t=time.time(),
                connected=bool(stats.get("connected")),
                stats={**stats, "bad_commands": self.bad_commands},
            )
        )

"""Latched values fetched with a ``get`` are believed only when freshly sealed by a role that
writes them, and the newest value wins: a stranger's queryable replaying a captured
assignment of a canceled mission does not make a restarting controller drive it.

Real components on real zenoh sessions on loopback: a mission manager, a controller that
is stopped and started again, an operator and an attacker without keys."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from control.messages import Assignment, FleetState, ManagerHeartbeat, MissionState
from control.missions import MissionManager
from fleet.bus import Bus
from fleet.controller_service import ControllerService, RobotSetup
from fleet.lifecycle import Service
from fleet.mission_service import MissionService
from fleet.seal import Sealer
from fleet.session import free_tcp_endpoint, loopback, session

SITE = "latched"
WINDOW_S = 1.0  # short, so that a captured seal is stale after a moment
PRIVATE = {r: Ed25519PrivateKey.generate() for r in ("controller", "missions")}
PUBLIC = {r: k.public_key() for r, k in PRIVATE.items()}
CIRCLE = {"kind": "circle", "center": [640, 360], "radius": 75, "omega": 0.18}


def sealer(*roles: str) -> Sealer:
    return Sealer(PUBLIC, {r: PRIVATE[r] for r in roles}, window_s=WINDOW_S)


async def start(component, bus: Bus) -> tuple[Service, asyncio.Future]:
    service = Service([component], bus=bus, grace_s=2.0)
    return service, asyncio.ensure_future(service.serve())


async def stop(service: Service, task: asyncio.Future) -> None:
    service.handle_exit()
    await asyncio.wait_for(task, 10.0)


async def test_a_replayed_assignment_of_a_canceled_mission_is_not_run_after_a_restart():
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_m,
        session(loopback(ep, listen=False, site=SITE)) as s_c1,
        session(loopback(ep, listen=False, site=SITE)) as s_op,
    ):
        mbus = Bus(s_m, SITE, sealer=sealer("missions"))
        manager = MissionManager([1], {"cam0": (1280, 720)}, fail_after_s=60.0)
        m_service, m_task = await start(MissionService(mbus, manager, tick_s=0.02), mbus)
        c1 = ControllerService(Bus(s_c1, SITE, sealer=sealer("controller")), [RobotSetup(1)])
        c1_service, c1_task = await start(c1, c1.bus)
        op = Bus(s_op, SITE)  # the operator and the attacker: no keys
        await op.wait_alive("missions", "0")
        await op.wait_alive("controller", "0")
        key = op.keys.robot_assign(1)

        op.session.put(op.keys.mission("m1"), json.dumps({"robots": [1], "trajectory": CIRCLE}))
        await c1.assign.wait_for(lambda: c1.assign.get(key) is not None, 5.0, "m1 assigned")
        captured = next(r for r in op.session.get(key) if r.ok is not None).ok
        payload, seal = captured.payload.to_bytes(), captured.attachment.to_bytes()
        assert json.loads(payload)["mission"]["id"] == "m1"

        op.session.delete(op.keys.mission("m1"))  # canceled: the manager unassigns robot 1
        states = op.latest(op.keys.mission_state("*"), MissionState, fetch=True)
        await states.wait_for(
            lambda: (s := states.get(op.keys.mission_state("m1"))) is not None
            and s.status == "canceled", 5.0, "m1 canceled",
        )  # fmt: skip
        await c1.assign.wait_for(lambda: c1.assign.get(key) is None, 5.0, "robot 1 unassigned")
        await stop(c1_service, c1_task)
        await asyncio.sleep(1.5 * WINDOW_S)  # the captured seal grows old (time is the test)

        def serve_old(query: zenoh.Query) -> None:  # answers last: on main the last one won
            def later() -> None:
                time.sleep(0.3)
                query.reply(key, payload, attachment=seal)
                query.drop()

            threading.Thread(target=later, daemon=True).start()

        attacker = op.session.declare_queryable(key, serve_old)
        op.token("test", "attacker")
        with session(loopback(ep, listen=False, site=SITE)) as s_c2:
            c2_bus = Bus(s_c2, SITE, sealer=sealer("controller"))
            await c2_bus.wait_alive("test", "attacker")  # its queryable is reachable now
            c2 = ControllerService(c2_bus, [RobotSetup(1)])
            c2_service, c2_task = await start(c2, c2.bus)
            await op.wait_alive("controller", "0")
            await asyncio.wait_for(c2.assign.fetched.wait(), 10.0)
            assert c2.assign.get(key) is None, "the restarted controller took the replay"
            assert c2.bus.refused.get("stale", 0) >= 1
            await stop(c2_service, c2_task)
        attacker.undeclare()
        await stop(m_service, m_task)
        op.close()


async def test_among_several_sealed_answers_the_newest_value_wins():
    """Two holders of the manager's key answer for ``fleet/state`` (a restarted manager and
    its stale twin): the value put last wins whoever answers last; the other is counted."""
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_new,
        session(loopback(ep, listen=False, site=SITE)) as s_old,
        session(loopback(ep, listen=False, site=SITE)) as s_r,
    ):
        old = Bus(s_old, SITE, sealer=sealer("missions"))
        new = Bus(s_new, SITE, sealer=sealer("missions"))
        reader = Bus(s_r, SITE, sealer=sealer())
        old.publisher(old.keys.fleet_state(), FleetState, latched=True).put(
            FleetState(t=1.0, stale=[1])
        )
        await asyncio.sleep(0.05)  # the second value is put later (the wall clock ranks them)
        new.publisher(new.keys.fleet_state(), FleetState, latched=True).put(
            FleetState(t=2.0, stale=[2])
        )
        for i, bus in enumerate((old, new)):
            bus.token("test", f"holder{i}")
            await reader.wait_alive("test", f"holder{i}")
        for _ in range(3):  # whatever order the two answers come in
            replies = await reader.get(reader.keys.fleet_state(), FleetState)
            assert [r.value.stale for r in replies if r.ok] == [[2]]
        assert reader.superseded == 3
        for bus in (old, new, reader):
            bus.close()


async def test_assignments_carry_the_live_incarnation_of_the_manager():
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_m,
        session(loopback(ep, listen=False, site=SITE)) as s_op,
    ):
        mbus = Bus(s_m, SITE, sealer=sealer("missions"))
        manager = MissionManager([1], {"cam0": (1280, 720)}, fail_after_s=60.0)
        m_service, m_task = await start(MissionService(mbus, manager, tick_s=0.02), mbus)
        op = Bus(s_op, SITE, sealer=sealer())
        await op.wait_alive("missions", "0")
        beat = await op.wait_value(op.keys.manager_heartbeat(), ManagerHeartbeat)
        assigned = op.latest(op.keys.robot_assign("*"), Assignment | None, fetch=True)
        versions = []
        for mid in ("a", "b"):
            op.session.put(op.keys.mission(mid), json.dumps({"robots": [1], "trajectory": CIRCLE}))

            def shows(mid=mid) -> bool:
                a = assigned.get(op.keys.robot_assign(1))
                return a is not None and a.mission.id == mid

            await assigned.wait_for(shows, 5.0, f"mission {mid} assigned")
            a = assigned.get(op.keys.robot_assign(1))
            assert a.incarnation == beat.incarnation
            versions.append(a.version)
            op.session.delete(op.keys.mission(mid))  # (the next one would wait its turn)
        assert versions[1] > versions[0] >= 1
        later = await op.wait_value(op.keys.manager_heartbeat(), ManagerHeartbeat,
                                    lambda b: b.seq > beat.seq, timeout=5.0)  # fmt: skip
        assert later.incarnation == beat.incarnation  # one life, beating every second
        await stop(m_service, m_task)
        op.close()

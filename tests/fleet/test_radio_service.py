"""The radio gateway component over real zenoh on loopback and a real pty: it takes its
robots' commands from the controllers' batches, drops the same commands on the per-robot
keys while batches bring them, and still guards both paths (robots nobody drives, keys that
speak for another robot)."""

from __future__ import annotations

import asyncio
import time

from control.messages import CommandBatch, RobotState, WheelCommand
from fleet.bus import Bus
from fleet.lifecycle import Service
from fleet.radio_service import RadioService
from fleet.session import free_tcp_endpoint, loopback, session
from sim.firmware import PtyRadio

SITE = "rad"


def cmd(rid: int, seq: int, t: float, u: float = 0.2) -> WheelCommand:
    return WheelCommand(rid=rid, seq=seq, t=t, t_frame=t, u_left=u, u_right=u)


async def _run() -> dict:
    ep = free_tcp_endpoint()
    pty = PtyRadio(115200)
    try:
        with (
            session(loopback(ep, listen=True, site=SITE)) as s_radio,
            session(loopback(ep, listen=False, site=SITE)) as s_ctl,
        ):
            radio = RadioService(Bus(s_radio, SITE), "r0", pty.host_port, {1: 0, 2: 1},
                                 rate_hz=40.0)  # fmt: skip
            service = Service([radio], bus=radio.bus, grace_s=2.0)
            task = asyncio.ensure_future(service.serve())
            ctl = Bus(s_ctl, SITE)
            await ctl.wait_alive("radio", "r0")
            states = {r: ctl.publisher(ctl.keys.robot_state(r), RobotState, latched=True)
                      for r in (1, 2)}  # fmt: skip
            batch = ctl.publisher(ctl.keys.controller_cmds("0"), CommandBatch)
            single = {r: ctl.publisher(ctl.keys.robot_cmd(r), WheelCommand) for r in (1, 2)}
            counters = radio.gateway.scheduler.counters
            # robot 1 is driven (a fresh state), robot 2 is not: its commands are refused
            states[1].put(RobotState(rid=1, t=time.time(), mode="tracking"))
            await asyncio.sleep(0.3)
            seq = 0
            for _ in range(20):  # batches, and the same commands on the robots' own keys
                seq += 1
                t = time.time()
                states[1].put(RobotState(rid=1, t=t, mode="tracking"))
                step = [cmd(1, seq, t), cmd(2, seq, t), cmd(7, seq, t)]  # 7: another radio's
                batch.put(CommandBatch(controller="0", t=t, commands=step))
                single[1].put(step[0])
                await asyncio.sleep(0.03)
            await asyncio.sleep(0.2)
            out = {"batched": dict(counters()), "refused": dict(radio.bus.refused)}
            # batches stop: robot 1's own key is read again, and its guard holds
            await asyncio.sleep(0.4)
            for _ in range(5):
                seq += 1
                t = time.time()
                states[1].put(RobotState(rid=1, t=t, mode="tracking"))
                single[1].put(cmd(1, seq, t))
                await asyncio.sleep(0.03)
            ctl.session.put(ctl.keys.robot_cmd(1), b"\x00 not json")
            forged = cmd(2, seq + 1, time.time())  # robot 2's command on robot 1's key
            single[1].put(forged)
            await asyncio.sleep(0.3)
            out["single"] = dict(counters())
            out["refused_after"] = dict(radio.bus.refused)
            out["bad"] = radio.bad_commands
            service.handle_exit()
            await asyncio.wait_for(task, 10)
    finally:
        pty.close()
    return out


def test_batches_feed_the_gateway_and_both_paths_stay_guarded():
    out = asyncio.run(_run())
    # 20 batches: robot 1 taken each time, robot 2 refused (no controller), 7 not ours;
    # the 20 per-robot copies of robot 1's commands are dropped unread; one that zenoh's
    # other thread hands over before its batch has been taken is refused as a duplicate
    assert out["batched"]["accepted"] == 20 and out["batched"]["out_of_order"] <= 2
    assert out["refused"].get("no_controller", 0) >= 20
    assert out["single"]["accepted"] == 25  # then the own key again, 5 more
    assert out["bad"] == 1  # the garbage
    assert out["refused_after"].get("rid_mismatch", 0) == 1  # robot/1/cmd must not move 2

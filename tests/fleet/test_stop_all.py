"""An operator's stop-all on P/fleet/stop, end to end over zenoh: through the mission
manager (missions canceled), the controller (robots ``stopped``) and the radio (stop-all on
the air, applied by the robots' firmware)."""

import asyncio
import sys
import time

import msgspec

from control.messages import MissionState, RobotState
from control.specs import HoldSpec, Mission
from fleet.bus import Bus
from fleet.lifecycle import Service
from fleet.realtime import MissionSubmitter, build_fleet
from fleet.session import ZenohSettings, free_tcp_endpoint, session
from fleet.stops import stop_reason
from sim.fleet_scenarios import demo_scenario


def test_stop_reason_names_what_it_could_not_read():
    assert stop_reason(b'{"t": 1.0, "reason": "lunch", "by": "ada"}') == "stop-all by ada: lunch"
    assert "reason" in stop_reason(b'{"t": 1.0, "reason": 5}')
    assert "payload not understood" in stop_reason(b"\xff\x00 not json")


async def _stop_all_run() -> dict:
    scn = demo_scenario(3, 30.0)
    endpoint = free_tcp_endpoint()
    settings = ZenohSettings(mode="peer", listen=(endpoint,), site="stop")
    seen: dict = {}
    with session(settings) as s:
        bus = Bus(s, settings.site)
        fleet = build_fleet(bus, scn, fps=20.0, radio=True)
        submitter = MissionSubmitter(bus, fleet, scn)
        service = Service([*fleet.components, submitter], bus=bus, session=s,
                          duration=scn.duration, name="test")  # fmt: skip
        serving = asyncio.create_task(service.serve())
        try:
            await asyncio.wait_for(submitter.started.wait(), 20.0)
            states = bus.latest(bus.keys.robot_state("*"), RobotState)
            missions = bus.latest(bus.keys.mission_state("*"), MissionState)
            keys = [bus.keys.robot_state(r.id) for r in scn.robots]

            def modes() -> set[str]:
                return {st.mode for k in keys if (st := states.get(k)) is not None}

            await states.wait_for(lambda: modes() <= {"tracking", "holding", "avoiding"}
                                  and len(modes()) > 0, 10.0, "robots under way")  # fmt: skip
            # The operator is another machine: its own session, a plain put, a bad payload.
            op = ZenohSettings(mode="peer", connect=(endpoint,), site="stop")
            with session(op) as z:
                z.put(bus.keys.fleet_stop(), b"\xff garbage")
                t_stop = time.time()
                await states.wait_for(lambda: modes() == {"stopped"}, 5.0, "every robot stopped")
                seen["stopped_after_s"] = time.time() - t_stop
                mids = [bus.keys.mission_state(m.id) for m in scn.mission_list()]
                await missions.wait_for(
                    lambda: all((m := missions.get(k)) is not None and m.status == "canceled"
                                for k in mids), 5.0, "missions canceled")  # fmt: skip
                seen["detail"] = missions.get(mids[0]).detail
                await asyncio.sleep(0.5)  # the firmware applies what is on the wire
                seen["radio"] = fleet.radio.gateway.stats()
                seen["pwm"] = fleet.world.firmware.core.pwm.copy()
                seen["stop_alls"] = fleet.world.firmware.core.stop_alls
                seen["modes_later"] = modes()
                # A mission submitted after the stop drives its robot again.
                rid = scn.robots[0].id
                hold = Mission(id="after", robots=[rid], trajectory=HoldSpec(point=(300.0, 240.0)))
                z.put(bus.keys.mission("after"), msgspec.json.encode(hold))
                key = bus.keys.robot_state(rid)
                await states.wait_for(lambda: (st := states.get(key)) is not None
                                      and st.mission_id == "after", 5.0, "the new mission")  # fmt: skip
                await asyncio.sleep(0.3)
                seen["after"] = {r.id: states.get(bus.keys.robot_state(r.id)).mode
                                 for r in scn.robots}  # fmt: skip
            # The operator's command line does the same, and waits for the confirmation.
            cli = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "fleet.cli", "stop", "--connect", endpoint,
                "--site", "stop", "--reason", "the cli", "--timeout", "5",
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            )  # fmt: skip
            seen["cli_out"] = (await cli.communicate())[0].decode()
            seen["cli_code"] = cli.returncode
            seen["after_cli"] = missions.get(bus.keys.mission_state("after"))
        finally:
            service.should_exit.set()
            await serving
            fleet.close()
    return seen


def test_stop_all_from_an_operator_stops_every_robot_through_every_path():
    seen = asyncio.run(_stop_all_run())
    print(f"stop-all: every robot stopped {seen['stopped_after_s'] * 1e3:.0f} ms after the put")
    assert "stop-all" in seen["detail"] and "payload not understood" in seen["detail"]
    assert seen["radio"]["operator_stops"] >= 1 and seen["stop_alls"] >= 1
    assert not seen["pwm"].any()  # every wheel on every address at zero
    assert seen["modes_later"] == {"stopped"}  # and they stay stopped
    first, *rest = sorted(seen["after"])
    assert seen["after"][first] == "holding"
    assert {seen["after"][r] for r in rest} == {"stopped"}
    assert seen["cli_code"] == 0, seen["cli_out"]
    assert "3 robots stopped" in seen["cli_out"]
    assert seen["after_cli"].status == "canceled" and "the cli" in seen["after_cli"].detail

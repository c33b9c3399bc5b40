"""Avoidance across controller processes: a 16-robot swap in real time over zenoh, the robots
split between two controller components on sessions of their own, each seeing the other
half only through their published poses. Collisions are judged on the simulated floor."""

from __future__ import annotations

import asyncio

import numpy as np

from fleet.bus import Bus
from fleet.controller_service import ControllerService
from fleet.lifecycle import Service
from fleet.realtime import MissionSubmitter, build_fleet
from fleet.session import free_tcp_endpoint, loopback, session
from sim.fleet_scenarios import swap_scenario

SITE = "split"


async def _run(scn):
    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_main,
        session(loopback(ep, listen=False, site=SITE)) as s_a,
        session(loopback(ep, listen=False, site=SITE)) as s_b,
    ):
        bus = Bus(s_main, SITE)
        fleet = build_fleet(bus, scn, fps=20.0)
        setups = scn.robot_setups()
        halves = (
            setups[0::2],
            setups[1::2],
        )  # interleaved: every robot's neighbours are the other's
        controllers = [
            ControllerService(
                Bus(s, SITE),
                half,
                scn.controller_params(),
                measurement_gains=fleet.vision.measurement_gains,
                settings=scn.core_settings(),
                instance=str(k),
            )
            for k, (s, half) in enumerate(zip((s_a, s_b), halves, strict=True))
        ]
        comps = [c for c in fleet.components if c is not fleet.controller]
        submitter = MissionSubmitter(bus, fleet, scn)
        services = [
            Service([*comps, submitter], bus=bus, session=s_main, duration=scn.duration,
                    name="fleet"),
            *(Service([c], bus=c.bus, duration=scn.duration - 1.0, name=f"ctl{k}")
              for k, c in enumerate(controllers)),
        ]  # fmt: skip
        try:
            codes = await asyncio.gather(*(s.serve() for s in services))
        finally:
            fleet.close()
    assert codes == [0, 0, 0] and submitter.started.is_set()
    return fleet


def test_a_swap_split_between_two_controllers_never_collides():
    scn = swap_scenario(16, duration=45.0)
    fleet = asyncio.run(_run(scn))
    floor = np.array([tr.floor[:, :2] for _, tr in sorted(fleet.recorder.truth.items())])
    iu = np.triu_indices(floor.shape[1], 1)
    d = np.linalg.norm(floor[:, :, None] - floor[:, None], axis=3)[:, iu[0], iu[1]]
    starts = np.array([r.image_pose[:2] for r in scn.robots])
    goals = np.roll(starts, -len(starts) // 2, axis=0)  # the swap: each to the opposite start
    last = fleet.recorder.truth[max(fleet.recorder.truth)]
    there = int((np.hypot(last.u - goals[:, 0], last.v - goals[:, 1]) < 10.0).sum())
    print(f"split swap16: closest {d.min():.3f} m over {len(floor)} frames, {there}/16 at goal")
    assert len(floor) > 400  # the whole run was seen
    assert d.min() > 2 * scn.dynamics.body_radius  # no two bodies ever touched
    assert there >= 12  # and they got through: the swap is not won by standing still

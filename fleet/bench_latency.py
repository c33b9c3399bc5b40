"""``cellfleet bench latency``: frame capture -> command published -> radio bytes written.

Realtime, over zenoh: N simulated robots on circles; the simulated camera is attached to the
vision host (``fleet.world_service.AttachedCamera``, as a real camera would be: no JPEG),
poses go to the controller and commands to the radio gateway over the bus, and the gateway
writes the bytes to a pty pair read by the simulated robot firmware. The clock of every
stamp is this host's ``time.time()``.

Keys (DESIGN.md §7): ``p50_ms``, ``p99_ms``, ``max_ms`` are capture -> radio bytes written;
``publish_p50_ms``/``publish_p99_ms`` capture -> command published; ``dropped`` camera
frames the pipeline could not take (frames read minus frames that reached the controller).
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

RADIO = True


def run(args: argparse.Namespace) -> dict:
    from fleet.errors import BadInput

    if not 1.0 <= args.fps <= 120.0:
        raise BadInput("--fps: must be between 1 and 120")
    if args.robots > 16:
        raise BadInput("--robots: the latency bench drives one radio (at most 16 robots)")
    return asyncio.run(_bench(args.robots, args.fps, args.duration or 10.0))


async def _bench(n: int, fps: float, duration: float) -> dict:
    from fleet.bus import Bus
    from fleet.lifecycle import Service
    from fleet.realtime import build_fleet, submit_missions
    from fleet.session import ZenohSettings, free_tcp_endpoint, session
    from fleet.world_service import AttachedCamera
    from sim.fleet_scenarios import circles_scenario

    scn = circles_scenario(n, duration=duration + 10.0)
    settings = ZenohSettings(mode="peer", listen=(free_tcp_endpoint(),))
    with session(settings) as s:
        bus = Bus(s, settings.site)
        fleet = build_fleet(bus, scn, fps=fps, radio=RADIO)
        fleet.world.publish_frames = False
        fleet.vision.source_spec = AttachedCamera(fleet.world.world, fps)  # fmt: skip
        service = Service(fleet.components, bus=bus, session=s, name="bench-latency")
        serve = asyncio.ensure_future(service.serve())
        try:
            await asyncio.wait_for(_wait_ready(service), 15.0)
            await bus.wait_alive("vision", "cam0", 10.0)
            await submit_missions(bus, scn)
            await asyncio.sleep(2.0)  # warm up: tracks locked, Jacobians moving
            ctrl = fleet.controller
            ctrl.frame_latency_ms.clear()
            if fleet.radio:
                fleet.radio.gateway.latency_ms.clear()
            frames0, steps0 = fleet.vision.frames, ctrl.steps
            read0 = fleet.vision.source_spec.stats.frames
            await asyncio.sleep(duration)
            read = fleet.vision.source_spec.stats.frames - read0
            steps = ctrl.steps - steps0
            publish = np.array(ctrl.frame_latency_ms)
            radio = np.array(
                fleet.radio.gateway.latency_ms if fleet.radio else ctrl.frame_latency_ms
            )
            frames = fleet.vision.frames - frames0
        finally:
            service.handle_exit()
            await serve
            fleet.close()
    if not len(radio):
        raise RuntimeError("no command reached the radio: nothing to measure")
    return {
        "robots": n,
        "fps": fps,
        "p50_ms": round(float(np.percentile(radio, 50)), 3),
        "p99_ms": round(float(np.percentile(radio, 99)), 3),
        "max_ms": round(float(radio.max()), 3),
        "dropped": int(max(read - steps, 0)),
        "publish_p50_ms": round(float(np.percentile(publish, 50)), 3),
        "publish_p99_ms": round(float(np.percentile(publish, 99)), 3),
        "frames": int(frames),
        "controller_steps": int(steps),
        "vision_ms_median": round(float(np.median(fleet.vision.process_ms)), 3),
        "duration_s": duration,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


async def _wait_ready(service) -> None:
    while not service.ready.is_set():
        await asyncio.sleep(0.02)

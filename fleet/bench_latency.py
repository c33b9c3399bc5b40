"""``cellfleet bench latency``: frame capture -> command published -> radio bytes written
-> on the air.

Realtime, over zenoh, laid out as a lab is: a *camera host* process (this one) runs the
simulated world with its camera attached to vision (``AttachedCamera``, as a real camera is:
no JPEG in between) and the simulated robot firmware; a *controller host* process
(``cellfleet run --only controller,missions,radio``) runs the controller and the radio
gateways, whose bytes go over pty pairs to the firmware. N robots drive circles, split
evenly over ``--radios`` radios (16 at most per radio), each with its own pty, gateway and
baud. Both processes stamp with this host's ``time.time()``.

Keys (README, benchmarks): ``p50_ms``, ``p99_ms``, ``max_ms``: capture -> radio bytes written
(the gateway's hand-over to the port, published on ``P/radio/<radio>/state``);
``publish_p50_ms``/``publish_p99_ms``: capture -> command published (the controller's,
from ``P/robot/<rid>/state``); ``dropped``: frames the camera captured in the timed window
that no command (to the first robot) answered.

On the air (the gateways' UART model: a command is on the air when the last byte of the frame
carrying it leaves the wire), per control step (one camera frame, all radios): the median
robot's capture -> on air, ``air_p50_ms`` / ``air_p99_ms`` / ``air_max_ms`` over the steps,
and the last robot's, ``air_last_p50_ms`` / ``air_last_p99_ms`` / ``air_last_max_ms``.
``wire_floor_ms``: the time one step's bytes need at that baud (one fleet frame, or one
wheels frame per robot with ``--per-robot-frames``); ``overhead_p99_ms``: p99 over the steps
of the last robot's capture -> on air minus the wire floor, i.e. everything that is not the
wire (vision, control, zenoh, gateway, bytes queued ahead). ``radio_overhead_p99_ms``: the
gateway's share, the step's last command arriving at a gateway -> the last robot on the
air, minus the floor (batching, scheduling, bytes queued ahead).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CONTROLLER_CONFIG = """
site = "{site}"
[camera]
fps = {fps}
[security]
keys = "{keys}"
private_keys = "{private_keys}"
{radios}
{robots}
"""

RADIO = """[[radios]]
name = "{name}"
url = "{url}"
baud = {baud}
rate_hz = {rate}
fleet_frames = {fleet}
"""


def add_args(parser: argparse.ArgumentParser) -> None:
    """Latency-only options (``--robots``, ``--fps``, ``--duration`` are the bench command's;
    ``--baud`` is shared with the radio bench)."""
    parser.add_argument(
        "--radios", type=int, default=1, help="radios the robots are split over (latency)"
    )
    parser.add_argument(
        "--per-robot-frames",
        action="store_true",
        help="one wheels frame per robot instead of one fleet frame per step (latency)",
    )


def run(args: argparse.Namespace) -> dict:
    from common.errors import BadInput

    if not 1.0 <= args.fps <= 120.0:
        raise BadInput("--fps: must be between 1 and 120")
    radios = int(getattr(args, "radios", 1) or 1)
    if not 1 <= radios <= 16:
        raise BadInput("--radios: must be between 1 and 16")
    if args.robots > 16 * radios:
        raise BadInput(f"--robots: {radios} radio(s) carry at most {16 * radios} robots")
    if args.robots < radios:
        raise BadInput(f"--radios: {radios} radios for {args.robots} robots")
    baud = int(getattr(args, "baud", 115200) or 115200)
    fleet = not getattr(args, "per_robot_frames", False)
    return asyncio.run(_bench(args.robots, args.fps, args.duration or 10.0, radios, baud, fleet))


async def _bench(
    n: int, fps: float, duration: float, n_radios: int = 1, baud: int = 115200,
    fleet_frames: bool = True,
) -> dict:  # fmt: skip
    from control.messages import RadioState, RobotState, WheelCommand
    from fleet.bus import Bus
    from fleet.lifecycle import Service
    from fleet.realtime import FirmwareRadios, submit_missions
    from fleet.seal import new_site_keys, site_sealer
    from fleet.session import ZenohSettings, free_tcp_endpoint, session
    from fleet.vision_service import VisionService
    from fleet.world_service import AttachedCamera, WorldService
    from radio.scheduler import assign_addresses
    from sim.firmware import PtyRadio
    from sim.fleet_scenarios import circles_scenario
    from sim.world import SimWorld

    scn = circles_scenario(n, duration=duration + 10.0)
    ids = [r.id for r in scn.robots]
    radios = assign_addresses(ids, per_radio=math.ceil(n / n_radios))  # rid -> address each
    names = [f"radio{k}" for k in range(len(radios))]
    site = f"bench{os.getpid()}"
    endpoint = free_tcp_endpoint()
    settings = ZenohSettings(mode="peer", listen=(endpoint,), site=site)
    ptys: list[PtyRadio] = []
    tmp = tempfile.TemporaryDirectory()
    controller = None
    try:
        ptys.extend(PtyRadio(baud, name=name) for name in names)
        with session(settings) as s:
            # each host signs with its roles' keys and checks with the site's, as a lab runs
            public = new_site_keys(Path(tmp.name) / "keys")
            bus = Bus(s, site, sealer=site_sealer(public, public.parent, ("vision", "world")))
            world = SimWorld.from_scenario(scn)
            geom = world.geometry
            world_svc = WorldService(
                bus, world, fps=fps, radio_url=ptys[0].robot_port, publish_frames=False,
                radio_addresses={a: r for r, a in radios[0].items()},
            )  # fmt: skip
            more = FirmwareRadios(bus, world, [
                (pty.robot_port, {a: r for r, a in addresses.items()})
                for pty, addresses in zip(ptys[1:], radios[1:], strict=True)
            ])  # fmt: skip
            camera = AttachedCamera(world, fps)
            vision = VisionService(
                bus, {r: r for r in ids}, fps=fps, width=geom.width, height=geom.height,
                source=camera,
                estimator=scn.tracking.config(1.0 / fps),
            )  # fmt: skip
            service = Service(
                [world_svc, more, vision], bus=bus, session=s, name="bench-camera",
                settle_heap=True,
            )  # fmt: skip
            serve = asyncio.ensure_future(service.serve())
            controller = _spawn_controller(
                Path(tmp.name), site, endpoint, fps, ptys, radios, baud, fleet_frames
            )
            # the bench's own readers check no seals: a camera host reads none of these, and
            # verifying them would load the process whose firmware times the air
            probe = Bus(s, site)
            radio_states = probe.inbox(bus.keys.radio_state("*"), RadioState, maxsize=10_000)
            robot_states = probe.inbox(bus.keys.robot_state("*"), RobotState, maxsize=100_000)
            # every frame of the window answered or not: room for all its commands
            cmds = probe.inbox(bus.keys.robot_cmd(ids[0]), WheelCommand,
                               maxsize=int(fps * (duration + 10.0)) + 100)  # fmt: skip
            try:
                alive = [("controller", "0"), ("missions", "0")] + [("radio", r) for r in names]
                for comp, name in alive:
                    try:
                        await bus.wait_alive(comp, name, 20.0)
                    except Exception:
                        _report_controller(controller, Path(tmp.name) / "controller.log")
                        raise
                await submit_missions(bus, scn, time.time())
                await asyncio.sleep(2.0)  # warm up: tracks locked, Jacobians moving
                for box in (radio_states, robot_states, cmds):
                    while box.get_nowait() is not None:
                        pass
                # the window: frames the camera captured in it, and the commands that
                # answered those (the last ones' answers still on their way at its end)
                t0, frames0 = time.time(), camera.stats.frames
                await asyncio.sleep(duration)
                t1, frames = time.time(), camera.stats.frames - frames0
                await asyncio.sleep(1.2)  # the gateway's next stats carry the last samples
                answered = {c.value.t_frame for c in _drain(cmds) if c.ok
                            and t0 <= c.value.t_frame <= t1 and c.value.u_left != 0}  # fmt: skip
            finally:
                service.handle_exit()
                await serve
            states = [item.value for item in _drain(radio_states) if item.ok]
            publish = _collect(robot_states, lambda st: [st.latency_ms] if st.latency_ms else None)
    finally:
        if controller is not None:
            _stop(controller)
        for pty in ptys:
            pty.close()
        tmp.cleanup()
    radio = np.array([float(x) for st in states for x in _recent(st, "latency_ms")])
    if not len(radio):
        raise RuntimeError("no command reached the radio: nothing to measure")
    air = air_figures([x for st in states for x in _recent(st, "air_ms")], n)
    floors = [st.stats["wire_floor_ms"] for st in states if "wire_floor_ms" in st.stats]
    last_state = {st.radio: st.stats for st in states}  # each radio's counters at the end
    counters = {
        k: sum((st.get("commands") or {}).get(k, 0) for st in last_state.values())
        for k in ("steps_complete", "steps_timed_out", "keepalive_fleet_frames", "slots_skipped")
    }
    air.update(_air_keys(air.pop("last"), air.pop("median"), air.pop("radio"), max(floors)))
    return {
        "robots": n,
        "fps": fps,
        "p50_ms": round(float(np.percentile(radio, 50)), 3),
        "p99_ms": round(float(np.percentile(radio, 99)), 3),
        "max_ms": round(float(radio.max()), 3),
        "dropped": int(max(frames - len(answered), 0)),
        **air,
        "publish_p50_ms": round(float(np.percentile(publish, 50)), 3) if len(publish) else None,
        "publish_p99_ms": round(float(np.percentile(publish, 99)), 3) if len(publish) else None,
        "frames": int(frames),
        "radio_samples": len(radio),
        "vision_ms_median": round(float(np.median(vision.process_ms)), 3),
        "duration_s": duration,
        "radios": len(radios),
        "baud": baud,
        "fleet_frames": fleet_frames,
        **counters,
        "layout": "camera host (world, vision, firmware) + controller host (controller, radio)",
    }


def air_figures(recent: list, robots: int) -> dict:
    """Per control step (the commands of one ``t_frame``, over every radio): the median
    robot's and the last robot's capture -> on air, and the gateway's part (the step's last
    command at a gateway -> its last robot on the air). ``recent`` holds the gateways'
    ``[t_frame, capture -> air ms, arrival -> air ms]``; only steps with a command for every
    robot count (a step cut by the measuring window is left out and counted)."""
    steps: dict[float, list[tuple[float, float]]] = {}
    for t_frame, air, arrival in recent:
        steps.setdefault(float(t_frame), []).append((float(air), float(arrival)))
    full = [v for v in steps.values() if len(v) >= robots]
    median = np.array([float(np.median([a for a, _ in v])) for v in full])
    last = np.array([max(a for a, _ in v) for v in full])
    # last on air - last arrival, in ms after t_frame: max(a) - max(a - i)
    radio = np.array([max(a for a, _ in v) - max(a - i for a, i in v) for v in full])
    # first -> last command of a step at the gateways: how long publishing the step takes
    spread = [max(a - i for a, i in v) - min(a - i for a, i in v) for v in full]
    return {
        "air_steps": len(full),
        "air_partial_steps": len(steps) - len(full),
        "arrival_spread_p50_ms": round(float(np.percentile(spread, 50)), 3) if spread else None,
        "arrival_spread_p99_ms": round(float(np.percentile(spread, 99)), 3) if spread else None,
        "median": median,
        "last": last,
        "radio": radio,
    }


def _air_keys(last: np.ndarray, median: np.ndarray, radio: np.ndarray, floor: float) -> dict:
    if not len(last):
        raise RuntimeError("no control step reached the air for every robot: nothing to measure")

    def p(a: np.ndarray, q: float) -> float:
        return round(float(np.percentile(a, q)), 3)

    return {
        "air_p50_ms": p(median, 50),
        "air_p99_ms": p(median, 99),
        "air_max_ms": round(float(median.max()), 3),
        "air_last_p50_ms": p(last, 50),
        "air_last_p99_ms": p(last, 99),
        "air_last_max_ms": round(float(last.max()), 3),
        "wire_floor_ms": round(floor, 3),
        "overhead_p50_ms": p(last - floor, 50),
        "overhead_p99_ms": p(last - floor, 99),
        "radio_overhead_p50_ms": p(radio - floor, 50),
        "radio_overhead_p99_ms": p(radio - floor, 99),
    }


def _recent(state, key: str) -> list:
    return (state.stats.get(key) or {}).get("recent") or []


def _spawn_controller(
    tmp: Path, site, endpoint, fps, ptys, radios, baud, fleet_frames
) -> subprocess.Popen:
    robots = "\n".join(
        f'[[robots]]\nid = {rid}\naddress = {addr}\nmarker = {rid}\nradio = "radio{k}"'
        for k, addresses in enumerate(radios)
        for rid, addr in addresses.items()
    )
    entries = "\n".join(
        RADIO.format(
            name=f"radio{k}", url=pty.host_port, baud=baud, rate=1.25 * fps,
            fleet="true" if fleet_frames else "false",
        )
        for k, pty in enumerate(ptys)
    )  # fmt: skip
    cfg = tmp / "controller.toml"
    cfg.write_text(
        CONTROLLER_CONFIG.format(
            site=site, fps=fps, radios=entries, robots=robots, keys=tmp / "keys" / "site.pub",
            private_keys=tmp / "keys",
        )
    )  # fmt: skip
    log = (tmp / "controller.log").open("wb")
    with log:
        return subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "run", "--config", str(cfg), "--only",
             "controller,missions,radio", "--connect", endpoint, "--log-level", "WARNING"],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip


def _report_controller(proc: subprocess.Popen, log: Path) -> None:
    """The controller host never came up: say why (its exit code and the log's tail)."""
    state = "running" if proc.poll() is None else f"exited with {proc.returncode}"
    tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
    print(f"bench latency: the controller host is {state}; its log ends:\n{tail}", file=sys.stderr)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _drain(inbox) -> list:
    out = []
    while (item := inbox.get_nowait()) is not None:
        out.append(item)
    return out


def _collect(inbox, pick) -> np.ndarray:
    values: list[float] = []
    for item in _drain(inbox):
        if item.ok:
            got = pick(item.value)
            if got:
                values.extend(float(x) for x in got)
    return np.array(values)

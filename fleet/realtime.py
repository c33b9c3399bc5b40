"""A scenario run in real time as zenoh components: world, vision, missions, controller.

The same ``Scenario`` the lockstep runner takes (robots, camera, obstacles, missions) is
turned into live components on one bus; missions are submitted the way an operator would, by
a put on ``P/mission/<mid>``; a :class:`Recorder` joins the world's ground truth with the
controller's references frame by frame, so the realtime run yields the same ``report.json``
and plots as ``cellfleet sim run``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from typing import BinaryIO

import msgspec
import numpy as np

from control.messages import MissionState, Pose
from control.missions import MissionManager
from fleet.bus import Bus
from fleet.controller_service import ControllerService, StepRecord
from fleet.mission_service import MissionService
from fleet.vision_service import VisionService
from fleet.world_service import WheelsToWorld, WorldService
from sim.scenario import Scenario
from sim.world import SimWorld, Truth

log = logging.getLogger("cellfleet.realtime")


RECORDED_ROBOT_FRAMES = 200_000  # robot-frames a Recorder keeps (~10 kB per frame at 64)


@dataclass
class Recorder:
    """Frame-by-frame ground truth and controller records of a realtime run.

    Memory stays bounded however long the run: once ``max_frames`` frames are kept (by
    default RECORDED_ROBOT_FRAMES over the number of robots, at least 1000), every other one
    is dropped and from then on only every other frame is recorded (the stride doubles each
    time), so the report and plots cover the whole run, more coarsely."""

    ids: list[int]
    truth: dict[float, Truth] = field(default_factory=dict)
    steps: dict[float, StepRecord] = field(default_factory=dict)
    t0: float | None = None
    max_frames: int = 0  # 0: from the number of robots
    stride: int = 1
    _seen: int = 0

    _index: dict[float, int] = field(default_factory=dict)  # frame time -> frame number

    def __post_init__(self) -> None:
        if self.max_frames <= 0:
            self.max_frames = max(1000, RECORDED_ROBOT_FRAMES // max(len(self.ids), 1))

    def on_truth(self, truth: Truth) -> None:
        k, self._seen = self._seen, self._seen + 1
        if k % self.stride:
            return
        self.truth[truth.t] = truth
        self._index[truth.t] = k
        if len(self.truth) > self.max_frames:
            self.stride *= 2
            self._index = {t: i for t, i in self._index.items() if i % self.stride == 0}
            self.truth = {t: x for t, x in self.truth.items() if t in self._index}
            self.steps = {t: r for t, r in self.steps.items() if t in self._index}

    def on_step(self, rec: StepRecord) -> None:
        if rec.t_frame in self.truth:  # a frame not kept (or not rendered here) is skipped
            self.steps[rec.t_frame] = rec

    def history(self) -> dict[str, np.ndarray]:
        """Arrays in the lockstep runner's layout, over frames that have both records."""
        ts = sorted(t for t in self.truth if t in self.steps)
        if not ts:
            raise RuntimeError("no frame reached the controller: nothing to report")
        t0 = self.t0 if self.t0 is not None else ts[0]
        tr = [self.truth[t] for t in ts]
        st = [self.steps[t] for t in ts]
        h = {
            "t": np.array(ts) - t0,
            "true_pos": np.array([np.column_stack([x.u, x.v]) for x in tr]),
            "floor_xy": np.array([x.floor[:, :2] for x in tr]),
            "ref_pos": np.array([s.ref_p for s in st]),
            "jv": np.array([s.jv for s in st]),
            "jw": np.array([s.jw for s in st]),
            "psi": np.array([s.psi for s in st]),
            "force": np.array([s.force for s in st]),
            "u": np.array([s.u for s in st]),
        }
        h["meas_pos"] = h["true_pos"]
        h["v_img"] = np.array([x.v_img for x in tr])
        h["w_img"] = np.array([x.w_img for x in tr])
        h["jv_true"] = np.array([x.jv for x in tr])
        h["jw_true"] = np.array([x.jw for x in tr])
        h["active"] = np.isfinite(h["ref_pos"][..., 0])
        return h


@dataclass
class Fleet:
    """The live components of a realtime scenario and their handles."""

    components: list
    world: WorldService
    vision: VisionService
    controller: ControllerService
    missions: MissionService
    recorder: Recorder
    radio: object | None = None  # RadioService when commands go through the radio bytes
    closers: list = field(default_factory=list)  # things to close after the run (ptys)
    radios: list = field(default_factory=list)  # every RadioService, one per 16 robots

    # the frame counters when the missions started (the start-up's are not the run's)
    frames_at_start: dict[str, int] = field(default_factory=dict)

    def close(self) -> None:
        for close in self.closers:
            close()

    def frame_counters(self) -> dict[str, int]:
        """Camera frames, vision frames, control steps, and the frames vision and the
        controller skipped, so far: ``frame_counts``'s arguments."""
        v, c = self.vision, self.controller
        return {"camera": self.world.seq, "vision": v.frames, "stepped": c.steps,
                "vision_skipped": v.frames_skipped, "control_skipped": c.frames_skipped}  # fmt: skip

    def frames_since_start(self) -> dict[str, int]:
        """``frame_counts`` of the run: the counters since the missions started."""
        start = self.frames_at_start
        return frame_counts(**{k: n - start.get(k, 0) for k, n in self.frame_counters().items()})


class FirmwareRadios:
    """Simulated robot firmware on more radios than the world's own: each ``(url, {address:
    rid})`` gets a ``SimFirmware`` whose wheels drive the world's robots.

    Why: ``WorldService`` reads one radio; a fleet of more than 16 robots needs one radio per
    16 (4-bit addresses), each with its own gateway, pty and baud rate.
    """

    name = "radios"

    def __init__(self, bus: Bus, world: SimWorld, radios: list[tuple[str, dict[int, int]]]):
        self.bus, self.world, self.radios = bus, world, radios
        self.firmware: list = []

    async def startup(self) -> None:
        from sim.firmware import SimFirmware

        for url, rids in self.radios:
            wheels = WheelsToWorld(self.bus, self.world, rids)
            fw = SimFirmware(url, addresses=list(rids), on_wheels=wheels.on_wheels,
                             log_events=False)  # fmt: skip
            self.firmware.append(fw.start())

    async def run(self) -> None:
        await asyncio.Event().wait()

    async def shutdown(self) -> None:
        for fw in self.firmware:
            await asyncio.to_thread(fw.close)


def build_fleet(
    bus: Bus,
    scn: Scenario,
    *,
    fps: float = 20.0,
    cam: str = "cam0",
    radio: bool = False,
    controller_log: BinaryIO | None = None,
) -> Fleet:
    """Components for ``scn`` on ``bus`` (world -> missions -> controller -> vision).

    ``radio``: commands go controller -> radio gateway -> bytes on a pty pair -> simulated
    robot firmware -> world, as with real robots (one radio, pty and gateway per 16 robots);
    otherwise the world takes the commands from zenoh directly. ``controller_log``: the
    controller's replay log goes there."""
    geom = scn.camera.geometry()
    world = SimWorld.from_scenario(scn)
    ids = world.ids
    markers = dict(zip(ids, world.marker_ids, strict=True))
    recorder = Recorder(ids)
    closers = []
    radio_svcs: list = []
    firmware: list[tuple[str, dict[int, int]]] = []  # robot ends: (url, address -> rid)
    if radio:
        from fleet.radio_service import RadioService
        from radio.scheduler import assign_addresses
        from sim.firmware import PtyRadio

        for k, addresses in enumerate(assign_addresses(ids)):  # rid -> 4-bit address
            pty = PtyRadio(name=f"radio{k}")
            closers.append(pty.close)
            # The radio's rate sits above the camera's, so each command goes out on arrival.
            radio_svcs.append(
                RadioService(bus, f"radio{k}", pty.host_port, addresses, rate_hz=1.25 * fps)
            )
            firmware.append((pty.robot_port, {a: r for r, a in addresses.items()}))
    radio_kw = {}
    if firmware:
        radio_kw = {"radio_url": firmware[0][0], "radio_addresses": firmware[0][1]}
    world_svc = WorldService(bus, world, cam=cam, fps=fps, on_truth=recorder.on_truth, **radio_kw)
    vision = VisionService(
        bus, markers, cam=cam, detector=scn.detector, fps=fps, width=geom.width,
        height=geom.height, estimator=scn.tracking.config(1.0 / fps),
        obstacles={f"o{i + 1}": (*o.center, o.radius) for i, o in enumerate(scn.obstacles)},
    )  # fmt: skip
    controller = ControllerService(
        bus, scn.robot_setups(), scn.controller_params(),
        measurement_gains=vision.measurement_gains, on_step=recorder.on_step,
        settings=scn.core_settings(), log_to=controller_log,
    )  # fmt: skip
    manager = MissionManager(ids, scn.cameras)
    missions = MissionService(bus, manager)
    comps = [world_svc, *radio_svcs, missions, controller, vision]
    if len(firmware) > 1:  # the world reads the first radio, these the others
        comps.insert(1, FirmwareRadios(bus, world, firmware[1:]))
    first = radio_svcs[0] if radio_svcs else None
    return Fleet(
        comps, world_svc, vision, controller, missions, recorder, first, closers, radio_svcs
    )


async def submit_missions(
    bus: Bus, scn: Scenario, t0: float, timeout: float = 5.0
) -> list[MissionState]:
    """Puts every mission of ``scn`` on ``P/mission/<mid>`` and waits for its state. A
    scenario's ``start`` counts from the run's origin, so it is shifted by ``t0`` (the UNIX
    time of that origin) onto the mission manager's clock."""
    states = bus.latest(bus.keys.mission_state("*"), MissionState)
    try:
        missions = scn.mission_list()
        for m in missions:
            if m.start is not None:
                m = msgspec.structs.replace(m, start=m.start + t0)
            bus.session.put(bus.keys.mission(m.id), msgspec.json.encode(m))
        wanted = [bus.keys.mission_state(m.id) for m in missions]
        await states.wait_for(
            lambda: all(states.get(k) is not None for k in wanted), timeout, "mission states"
        )
        return [states.get(k) for k in wanted]
    finally:
        states.close()


class MissionSubmitter:
    """Lifecycle component: waits for the fleet to be alive, then submits the missions."""

    name = "operator"

    def __init__(self, bus: Bus, fleet: Fleet, scn: Scenario) -> None:
        self.bus, self.fleet, self.scn = bus, fleet, scn
        self.accepted: list[MissionState] = []
        self.started = asyncio.Event()

    async def startup(self) -> None:
        for comp, name in (("world", "cam0"), ("vision", "cam0"), ("controller", "0"),
                           ("missions", "0")):  # fmt: skip
            await self.bus.wait_alive(comp, name, timeout=10.0)

    async def run(self) -> None:
        # Let vision lock on to every robot before the clocks of the missions start.
        poses = self.bus.latest(self.bus.keys.robot_pose("*"), Pose)
        try:
            await poses.wait_for(lambda: len(poses.items) >= len(self.scn.robots), 10.0, "poses")
        finally:
            poses.close()
        self.fleet.recorder.t0 = t0 = time.time()
        self.fleet.frames_at_start = self.fleet.frame_counters()
        self.accepted = await submit_missions(self.bus, self.scn, t0)
        self.started.set()
        await asyncio.Event().wait()

    async def shutdown(self) -> None:
        return None


def realtime_report(scn: Scenario, fleet: Fleet, states: dict[str, MissionState], wall_s: float):
    """``report.json`` of a realtime run, computed like the lockstep one."""
    from sim.report import build_report
    from sim.runner import obstacle_array

    rec = fleet.recorder
    h = rec.history()
    report = build_report(
        scn, h, rec.ids, obstacle_array(scn), states, wall_s, t0=rec.t0 or 0.0
    )
    lat = fleet.controller.frame_latency_ms  # every command of the run, 0.1 ms bins
    report["latency_ms"] = (
        {"p50": round(lat.percentile(50), 2), "p99": round(lat.percentile(99), 2)}
        if lat.total else None
    )
    report["vision"] = {"frames": fleet.vision.frames, "corrupt": fleet.vision.corrupt}
    report["frames"] = fleet.frames_since_start()
    return report, h


def frame_counts(
    camera: int, vision: int, stepped: int, vision_skipped: int = 0, control_skipped: int = 0
) -> dict[str, int]:
    """Where frames were let go, if anywhere: the camera's frames that vision never tracked
    (it takes the newest when it falls behind), and those it tracked but the controller
    never stepped (it steps the newest batch). From the frame numbers each one skipped, so a
    frame still in flight when the run ends is not counted as dropped; the demo counts from
    the missions' start."""
    return {
        "camera": camera,
        "vision": vision,
        "stepped": stepped,
        "dropped_by_vision": vision_skipped,
        "dropped_by_control": max(control_skipped - vision_skipped, 0),
    }

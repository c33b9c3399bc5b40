"""Realtime runs over zenoh (world -> radio bytes -> firmware, frames -> vision -> controller)
against the lockstep runner, and the demo as a user starts it."""

import asyncio
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time

import msgspec
from scenario_helpers import shipped

from fleet.bus import Bus
from fleet.demo_cli import demo_title
from fleet.lifecycle import Service
from fleet.realtime import MissionSubmitter, build_fleet, frame_counts, realtime_report
from fleet.session import ZenohSettings, free_tcp_endpoint, session
from fleet.status_view import HEADLESS_LEGEND
from sim.runner import run_scenario

REPORT_KEYS = {"rms_err_px", "max_err_px", "final_err_px", "jv", "jw",
               "min_obstacle_clearance_px", "arrived", "arrival_s"}  # fmt: skip


async def run_realtime(scn, radio: bool):
    settings = ZenohSettings(mode="peer", listen=(free_tcp_endpoint(),), site="rt")
    with session(settings) as s:
        bus = Bus(s, settings.site)
        fleet = build_fleet(bus, scn, fps=20.0, radio=radio)
        submitter = MissionSubmitter(bus, fleet, scn)
        service = Service([*fleet.components, submitter], bus=bus, session=s,
                          duration=scn.duration + 1.0, name="test")  # fmt: skip
        try:
            code = await service.serve()
        finally:
            fleet.close()
    assert code == 0 and submitter.started.is_set()
    states = {st.id: st for st in fleet.missions.manager.states()}
    report, _ = realtime_report(scn, fleet, states, 0.0)
    return report, fleet


def test_realtime_circle_tracks_within_1_5x_of_lockstep():
    scn = msgspec.structs.replace(shipped("circle"), duration=30.0, settle=12.0)
    lockstep = run_scenario(scn).report["robots"]["1"]["rms_err_px"]
    report, fleet = asyncio.run(run_realtime(scn, radio=True))
    realtime = report["robots"]["1"]["rms_err_px"]
    print(f"circle rms: lockstep {lockstep:.2f} px, realtime through pixels + radio {realtime:.2f} px")
    assert realtime <= 1.5 * lockstep
    assert fleet.vision.frames > 0.8 * 20 * scn.duration  # it really ran at the camera rate
    stats = fleet.radio.gateway.stats()
    assert stats["frames_sent"] > 0.8 * 20 * scn.duration  # and really through the bytes
    assert report["robots"]["1"].keys() >= REPORT_KEYS
    frames = report["frames"]  # every frame vision tracked was stepped (one step per batch)
    assert frames["vision"] > 0.8 * 20 * scn.duration and frames["dropped_by_control"] <= 0.01 * frames["vision"]


WIDE = {**os.environ, "COLUMNS": "200"}  # rich wraps the summary's title to its width


def test_demo_title_says_how_long_it_really_ran():
    assert demo_title(60.02, 60.0, False, 12.34) == (
        "demo: 60 s in real time, capture → command p50 12.3 ms"
    )
    assert demo_title(240.4, 900.0, True, 12.34) == (
        "demo: stopped after 240 s of 900 s, in real time, capture → command p50 12.3 ms"
    )
    assert demo_title(3.0, 900.0, True, None).endswith("p50 – ms")
    every = frame_counts(1200, 1199, 1198)  # the last frames still in flight at the end
    assert demo_title(60.0, 60.0, False, 12.34, every) == (
        "demo: 60 s in real time, camera 20.0 fps (every frame stepped), "
        "capture → command p50 12.3 ms"
    )
    some = frame_counts(1200, 1197, 1193, vision_skipped=3, control_skipped=5)
    assert some["dropped_by_control"] == 2  # the controller's gaps include vision's
    assert "(5 frames not stepped)" in demo_title(60.0, 60.0, False, 1.0, some)


def test_demo_help_explains_the_live_table_and_the_settle_window():
    proc = subprocess.run([sys.executable, "-m", "fleet.cli", "demo", "--help"], env=WIDE,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    text = " ".join(proc.stdout.split())
    for column in ("mode:", "err px:", "Ĵ_v, Ĵ_ω:", "u_L, u_R:", "latency ms:"):
        assert column in text, column
    assert "settle window (the first 20 s" in text


def test_demo_headless_exits_0_and_writes_its_report(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", "--headless", "--duration", "20",
         "--out", str(out)],
        capture_output=True, text=True, timeout=120, env=WIDE,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert HEADLESS_LEGEND in proc.stderr
    text = " ".join(proc.stderr.split())  # the table's width wraps its title
    title = re.search(r"demo: 20 s in real time, camera ([\d.]+) fps \((.+?)\), capture → command p50", text)
    assert title, proc.stderr[-2000:]
    assert 16.0 <= float(title[1]) <= 20.5 and title[2].endswith(("every frame stepped", "not stepped"))
    assert "image pixels, after the first 10 s (settle)" in proc.stderr  # min(20, 20 / 2)
    report = json.loads((out / "report.json").read_text())
    assert set(report["robots"]) == {"1", "2", "3", "4"}
    for r in report["robots"].values():
        assert r.keys() >= REPORT_KEYS
        assert r["rms_err_px"] is not None and r["rms_err_px"] < 25.0
    assert report["fleet"]["collisions"] == 0
    assert (out / "path.png").stat().st_size > 10_000


def test_demo_stopped_by_ctrl_c_reports_the_time_it_ran(tmp_path):
    out = tmp_path / "demo"
    log = tmp_path / "demo.log"
    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "demo", "--headless", "--duration", "900",
             "--out", str(out)],
            stdout=subprocess.DEVNULL, stderr=err, text=True, env=WIDE,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 60
            while not re.search(r"^\[ *\d", log.read_text(), re.M) and time.monotonic() < deadline:
                time.sleep(0.2)  # the first headless line: it runs (5 s in)
            time.sleep(2.0)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(60) == 0, log.read_text()[-2000:]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log.read_text()
    ran = re.findall(r"demo: stopped after (\d+) s of 900 s, in real time", text)
    assert len(ran) == 1, text[-2000:]
    report = json.loads((out / "report.json").read_text())
    print(f"\nstopped after {ran[0]} s of 900 s (elapsed_s {report['elapsed_s']})")
    assert 5 <= int(ran[0]) <= 15 and abs(report["elapsed_s"] - int(ran[0])) <= 0.5
    assert "in real time" in text and "900 s in real time" not in text
    assert "after the first 20 s (settle)" in text  # the rms columns are – : not settled yet


def test_build_fleet_gives_more_than_16_robots_one_radio_per_16():
    """20 robots through the radio bytes: two radios (16 + 4), each its own pty and gateway
    with fleet frames on; the world reads the first radio's firmware, FirmwareRadios the
    second's. Built only: nothing is started."""
    asyncio.run(_build_20())


async def _build_20():
    from fleet.realtime import FirmwareRadios
    from sim.fleet_scenarios import circles_scenario

    settings = ZenohSettings(mode="peer", listen=(free_tcp_endpoint(),), site="rt20")
    with session(settings) as s:
        fleet = build_fleet(Bus(s, settings.site), circles_scenario(20), fps=20.0, radio=True)
        try:
            assert [r.radio for r in fleet.radios] == ["radio0", "radio1"]
            assert [len(r.rids) for r in fleet.radios] == [16, 4]
            assert fleet.radio is fleet.radios[0]
            assert all(r.gateway.fleet_frames for r in fleet.radios)
            extra = [c for c in fleet.components if isinstance(c, FirmwareRadios)]
            assert len(extra) == 1 and sorted(extra[0].radios[0][1].values()) == [17, 18, 19, 20]
            assert sorted(fleet.world.radio_addresses.values()) == list(range(1, 17))
        finally:
            fleet.close()


def test_the_recorder_stays_bounded_and_still_covers_the_whole_run():
    from types import SimpleNamespace

    from fleet.realtime import Recorder

    rec = Recorder([1], max_frames=100)
    for k in range(1000):  # 1000 frames: the stride doubles three times
        t = 1000.0 + k / 30
        rec.on_truth(SimpleNamespace(t=t))
        rec.on_step(SimpleNamespace(t_frame=t))
    assert len(rec.truth) <= 100 and rec.steps.keys() == rec.truth.keys()
    ts = sorted(rec.truth)
    assert rec.stride == 16 and ts[0] == 1000.0 and ts[-1] > 1000.0 + 950 / 30
    gaps = {round((b - a) * 30) for a, b in itertools.pairwise(ts)}
    assert gaps == {16}  # evenly thinned


async def test_firmware_wheels_reach_the_world_in_one_loop_call_latest_winning():
    """Wheels set on firmware threads (16 robots of a fleet frame) are applied to the world
    by one call on the loop; a robot set twice before it runs keeps its last setting."""
    import threading

    from fleet.world_service import WheelsToWorld
    from sim.fleet_scenarios import demo_scenario
    from sim.world import SimWorld

    scn = demo_scenario(16, 10.0)
    world = SimWorld.from_scenario(scn)
    settings = ZenohSettings(mode="peer", listen=(free_tcp_endpoint(),), site="rt")
    with session(settings) as s:
        bus = Bus(s, settings.site)
        calls = []
        wheels = WheelsToWorld(bus, world, {addr: rid for addr, rid in enumerate(world.ids)})
        apply = wheels._apply
        wheels._apply = lambda: (calls.append(1), apply())  # count the loop calls

        def frame():  # what SimFirmware does for a fleet frame, then a newer one for robot 1
            for addr in range(16):
                wheels.on_wheels(addr, 0.25, -0.5, 0.0)
            wheels.on_wheels(0, 0.75, 0.75, 0.0)
            wheels.on_wheels(99, 1.0, 1.0, 0.0)  # no robot at that address: ignored

        thread = threading.Thread(target=frame)
        thread.start()
        thread.join()
        await asyncio.sleep(0.05)
        bus.close()
    assert calls == [1]
    assert world.u[world.slot[world.ids[0]]].tolist() == [0.75, 0.75]
    assert all(world.u[world.slot[r]].tolist() == [0.25, -0.5] for r in world.ids[1:])

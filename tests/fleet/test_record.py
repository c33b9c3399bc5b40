"""``cellfleet record`` / ``cellfleet plot`` against a real demo fleet over zenoh: a 2-robot
swap runs in-process, a recorder on a second session (stopped by cancelling its task) and a
``cellfleet record`` subprocess (stopped by SIGINT) write MCAP files that read back
complete, with a schema on every channel, JPEG frames and schema-conforming JSON."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import signal
import sys
from collections import Counter
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from fleet.bus import Bus
from fleet.cli import main
from fleet.lifecycle import Service
from fleet.realtime import MissionSubmitter, build_fleet
from fleet.record_cli import record_async
from fleet.recording import FRAME_SCHEMA_NAME, channel_for
from fleet.session import free_tcp_endpoint, loopback, session
from sim.fleet_scenarios import swap_scenario
from sim.scenario import ObstacleSection

ROOT = Path(__file__).resolve().parents[2]
SITE = "rec"
PNG = b"\x89PNG\r\n\x1a\n"


async def _record_fleet(tmp: Path) -> tuple[Path, Path, bytes]:
    # two robots turning around a centre with an obstacle on each side of it: within
    # seconds each feels the obstacle ahead (an avoidance figure to plot)
    scn = msgspec.structs.replace(
        swap_scenario(2, radius_px=80.0, duration=30.0),
        obstacles=[ObstacleSection(center=(640.0, 285.0), radius=10.0),
                   ObstacleSection(center=(640.0, 435.0), radius=10.0)],
    )  # fmt: skip
    ep = free_tcp_endpoint()
    in_proc, sub_file = tmp / "inproc.mcap", tmp / "sub.mcap"
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_main,
        session(loopback(ep, listen=False, site=SITE)) as s_rec,
    ):
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "fleet.cli", "record", str(sub_file), "--connect", ep,
            "--site", SITE, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
            stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        task = asyncio.create_task(record_async(s_rec, SITE, in_proc))
        bus = Bus(s_main, SITE)
        fleet = build_fleet(bus, scn, fps=20.0)
        submitter = MissionSubmitter(bus, fleet, scn)
        service = Service([*fleet.components, submitter], bus=bus, session=s_main,
                          duration=7.0, name="fleet")  # fmt: skip
        try:
            code = await service.serve()
        finally:
            fleet.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        proc.send_signal(signal.SIGINT)
        _, err = await asyncio.wait_for(proc.communicate(), 30.0)
    assert code == 0 and submitter.started.is_set()
    assert proc.returncode == 0, err.decode()[-2000:]
    return in_proc, sub_file, err


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return asyncio.run(_record_fleet(tmp_path_factory.mktemp("rec")))


def _read(path: Path):
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # present only in a finished file
        messages = list(reader.iter_messages())
    return summary, messages


def test_recording_has_schemas_frames_and_valid_json(recorded):
    path, _, _ = recorded
    summary, messages = _read(path)
    assert summary is not None and summary.statistics.message_count == len(messages)
    for ch in summary.channels.values():
        assert ch.schema_id in summary.schemas and summary.schemas[ch.schema_id].data
    counts, sizes = Counter(), Counter()
    frames = 0
    for schema, channel, msg in messages:
        counts[channel.topic] += 1
        sizes[channel.topic] += len(msg.data)
        body = json.loads(msg.data)
        spec = json.loads(schema.data)
        assert set(spec.get("required", [])) <= set(body), channel.topic
        if schema.name == FRAME_SCHEMA_NAME:
            assert body["format"] == "jpeg" and body["frame_id"] == "cam0"
            if frames < 5:
                jpeg = base64.b64decode(body["data"])
                img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                assert img is not None and img.ndim == 3
            frames += 1
    for topic in sorted(counts):
        print(f"{topic}: {counts[topic]} msg, {sizes[topic]} B")
    p = f"cellfleet/{SITE}"
    assert counts[f"{p}/camera/cam0/frame"] > 40  # ~20 fps for a few seconds
    for rid in (1, 2):
        assert counts[f"{p}/robot/{rid}/pose"] > 40
        assert counts[f"{p}/robot/{rid}/state"] > 10
        assert counts[f"{p}/robot/{rid}/cmd"] > 10
    by_topic = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    assert by_topic[f"{p}/robot/1/pose"] == "cellfleet.Pose"
    assert by_topic[f"{p}/robot/1/state"] == "cellfleet.RobotState"
    assert by_topic[f"{p}/camera/cam0/frame"] == FRAME_SCHEMA_NAME


def test_plot_writes_the_figures_of_a_recording(recorded, tmp_path, capsys):
    path, _, _ = recorded
    assert main(["plot", str(path), "--out", str(tmp_path / "plots")]) == 0
    names = {p.name for p in (tmp_path / "plots").glob("*.png")}
    assert names >= {"path.png", "error.png", "velocities.png", "jacobians.png"}
    for p in (tmp_path / "plots").glob("*.png"):
        assert p.read_bytes()[:8] == PNG and p.stat().st_size > 5_000


def test_sigint_to_cellfleet_record_leaves_a_complete_file(recorded):
    _, path, err = recorded
    summary, messages = _read(path)
    assert summary is not None and len(messages) == summary.statistics.message_count > 100
    assert {ch.topic for ch in summary.channels.values()} >= {
        f"cellfleet/{SITE}/robot/1/pose",
        f"cellfleet/{SITE}/camera/cam0/frame",
    }
    assert b"robot/1/pose" in err  # the progress line


def test_unknown_keys_get_a_generic_object_schema():
    from common.keys import Keys

    spec = channel_for(Keys(SITE), f"cellfleet/{SITE}/something/else")
    assert spec.kind is None and spec.schema["type"] == "object"
    state = channel_for(Keys(SITE), f"cellfleet/{SITE}/robot/3/state")
    assert {"rid", "t", "mode"} <= set(state.schema["required"])


def test_the_avoidance_angle_and_force_are_recorded_and_plotted(recorded, tmp_path):
    from fleet.recording import history_from_recording, read_recording

    path, _, _ = recorded
    with path.open("rb") as f:
        rec = read_recording(f)
    states = [s for rid in rec.states for s in rec.states[rid] if s.mission_id is not None]
    assert states and all(s.psi is not None and s.force is not None for s in states)
    h = history_from_recording(rec).history
    print(f"recorded avoidance: |psi| max {np.degrees(np.abs(h['psi']).max()):.1f} deg, "
          f"force max {h['force'].max():.2f}")  # fmt: skip
    assert np.isfinite(h["psi"]).all() and np.isfinite(h["force"]).all()
    assert np.abs(h["psi"]).max() > 1e-3  # the swap's two robots meet: the impedance acts
    assert main(["plot", str(path), "--out", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "avoidance.png").read_bytes()[:8] == PNG


async def _late_recording(path: Path) -> None:
    from control.messages import Obstacle

    ep = free_tcp_endpoint()
    with (
        session(loopback(ep, listen=True, site=SITE)) as s_main,
        session(loopback(ep, listen=False, site=SITE)) as s_rec,
    ):
        bus = Bus(s_main, SITE)
        pub = bus.publisher(bus.keys.obstacle("o1"), Obstacle, latched=True)
        pub.put(Obstacle(oid="o1", cam="cam0", x=300.0, y=200.0, radius=25.0))
        await asyncio.sleep(0.3)  # published, and long gone, before the recorder joins
        await record_async(s_rec, SITE, path, duration=1.5)


def test_a_recorder_that_joins_late_records_the_latched_values(tmp_path):
    from fleet.recording import read_recording

    path = tmp_path / "late.mcap"
    asyncio.run(_late_recording(path))
    with path.open("rb") as f:
        rec = read_recording(f)
    assert [(o.oid, o.x, o.y, o.radius) for o in rec.obstacles.values()] == [
        ("o1", 300.0, 200.0, 25.0)]  # fmt: skip

"""The adversary's view: `cellfleet demo` as a user starts it, attacked by a plain zenoh
client (``zenoh`` and ``json`` only, no cellfleet code) on the demo's listening port.

Each test reproduces one finding of the trust-boundary review: a forged pose, command,
assignment, obstacle DELETE or wildcard put must neither stop nor steer the fleet.
Positions are read from the controllers' robot states, as any observer would.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from zenoh_watch import stop_process

from fleet.session import free_tcp_endpoint

P = "cellfleet/lab"


class Watch:
    """Every robot state and command seen by the attacker's session (thread-safe)."""

    def __init__(self, z: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.states: list[tuple[float, dict]] = []
        self.cmds: list[tuple[float, dict]] = []
        self.poses: list[tuple[float, dict]] = []
        z.declare_subscriber(f"{P}/robot/*/state", lambda s: self._add(self.states, s))
        z.declare_subscriber(f"{P}/robot/*/pose", lambda s: self._add(self.poses, s))
        z.declare_subscriber(f"{P}/robot/*/cmd", lambda s: self._add(self.cmds, s))

    def _add(self, into: list, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            into.append((time.monotonic(), msg))

    def since(self, t0: float, which: str = "states") -> list[dict]:
        with self.lock:
            return [m for t, m in getattr(self, which) if t >= t0]

    def where(self, rid: int) -> tuple[float, float]:
        """Where vision sees the robot now (poses flow whatever the controller does)."""
        with self.lock:
            for _, m in reversed(self.poses):
                if m.get("rid") == rid and "x" in m and m.get("seq", 0) < 10**6:
                    return m["x"], m["y"]
        raise AssertionError(f"no pose of robot {rid} yet")


@pytest.fixture  # one demo per attack: each finding shows on its own
def demo(tmp_path):
    endpoint = free_tcp_endpoint()
    out = tmp_path
    with (out / "demo.log").open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "demo", "--headless", "--duration", "90",
             "--listen", endpoint, "--out", str(out)],
            stdout=subprocess.DEVNULL, stderr=log,
        )  # fmt: skip
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")

    def log_tail() -> str:
        return (out / "demo.log").read_text(errors="replace")[-1500:]

    try:
        deadline = time.monotonic() + 60  # a loaded CI machine starts the demo slowly
        z = None
        while z is None:
            try:
                z = zenoh.open(conf)
            except zenoh.ZError:
                if proc.poll() is not None:
                    raise AssertionError(
                        f"the demo exited {proc.returncode}:\n{log_tail()}"
                    ) from None
                if time.monotonic() > deadline:
                    raise AssertionError(f"the demo never listened:\n{log_tail()}") from None
                time.sleep(0.2)
        watch = Watch(z)
        while not all(any(m["rid"] == r and m["mode"] == "tracking" and m.get("mission_id")
                          for m in watch.since(0)) for r in (1, 2, 3, 4)):  # fmt: skip
            assert time.monotonic() < deadline and proc.poll() is None, (
                f"the demo never drove:\n{log_tail()}"
            )
            time.sleep(0.1)
        z.delete(f"{P}/mission/sweep")  # robot 4 idle from here on: a target to move
        time.sleep(1.5)
        yield z, watch, Path(out)
        z.close()
    finally:
        stop_process(proc, 15.0)


def flood(z: zenoh.Session, key: str, make, seconds: float = 2.0, hz: float = 100.0) -> None:
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        k += 1
        z.put(key, json.dumps(make(k)))
        time.sleep(1.0 / hz)


def moved(watch: Watch, rid: int, before: tuple[float, float]) -> float:
    x, y = watch.where(rid)
    return math.hypot(x - before[0], y - before[1])


def test_forged_commands_do_not_move_an_idle_robot(demo):
    z, watch, _ = demo
    before = watch.where(4)
    flood(z, f"{P}/robot/4/cmd", lambda k: {"rid": 4, "seq": 10**6 + k, "t": time.time(),
                                            "t_frame": time.time(), "u_left": 1.0,
                                            "u_right": 1.0, "ttl_ms": 500.0})  # fmt: skip
    time.sleep(0.5)
    assert moved(watch, 4, before) < 5.0


def test_wildcard_puts_do_not_reach_the_command_subscribers(demo):
    z, watch, _ = demo
    before = watch.where(4)
    cmd = {"rid": 4, "seq": 1, "t": 0.0, "t_frame": 0.0, "u_left": 1.0, "u_right": 1.0}
    for key in (f"{P}/robot/4/**", f"{P}/robot/4/cm$*", f"{P}/robot/*/cmd"):
        flood(z, key, lambda k: {**cmd, "seq": 10**7 + k, "t": time.time(),
                                 "t_frame": time.time()}, seconds=1.0)  # fmt: skip
    time.sleep(0.5)
    assert moved(watch, 4, before) < 5.0


def test_a_forged_assignment_is_not_run(demo):
    z, watch, _ = demo
    before = watch.where(4)
    mission = {"id": "evil", "robots": [4],
               "trajectory": {"kind": "hold", "point": [before[0] + 200, before[1]]}}  # fmt: skip
    z.put(f"{P}/robot/4/assign", json.dumps({"rid": 4, "mission": mission, "t_start": time.time()}))
    t0 = time.monotonic()
    time.sleep(2.0)
    assert moved(watch, 4, before) < 5.0
    assert all(s.get("mission_id") != "evil" for s in watch.since(t0) if s["rid"] == 4)


def test_forged_poses_do_not_steer_a_tracking_robot(demo):
    z, watch, _ = demo
    t0 = time.monotonic()
    flood(z, f"{P}/robot/1/pose", lambda k: {"rid": 1, "cam": "cam0", "seq": 10**8 + k,
                                             "t": time.time(), "x": 1200.0, "y": 50.0,
                                             "phi": 3.0, "size": 14.0})  # fmt: skip
    errs = [s["err_px"] for s in watch.since(t0) if s["rid"] == 1 and s.get("err_px") is not None]
    assert errs and max(errs) < 15.0, max(errs or [math.inf])


def test_deleting_an_obstacle_does_not_clear_the_way(demo):
    z, watch, _ = demo
    info = json.loads(next(iter(z.get(f"{P}/obstacle/o1"))).ok.payload.to_bytes())
    ox, oy, radius = info["x"], info["y"], info["radius"]
    here = watch.where(4)
    # robot 4 is sent straight through the obstacle while the attacker keeps deleting it
    z.put(f"{P}/mission/through", json.dumps({
        "robots": [4], "trajectory": {"kind": "waypoints", "speed": 25,
                                      "points": [list(here), [ox, oy], [ox + 120, oy]]}}))  # fmt: skip
    t0 = time.monotonic()
    closest = math.inf
    while time.monotonic() - t0 < 16.0:
        z.delete(f"{P}/obstacle/o1")
        time.sleep(0.1)
        x, y = watch.where(4)
        closest = min(closest, math.hypot(x - ox, y - oy) - radius)
    replies = [r.ok for r in z.get(f"{P}/obstacle/o1") if r.ok is not None]
    assert replies, "the obstacle is gone from its latched key"
    assert closest > 10.0, f"robot 4 came within {closest:.1f} px of the obstacle's edge"


def test_one_forged_pose_with_a_huge_seq_stops_nothing(demo):
    z, watch, _ = demo
    z.put(f"{P}/robot/1/pose", json.dumps({"rid": 1, "cam": "cam0", "seq": 10**9,
                                           "t": time.time(), "x": 640.0, "y": 360.0,
                                           "phi": 0.0, "size": 14.0}))  # fmt: skip
    t0 = time.monotonic()
    time.sleep(1.5)
    cmds = watch.since(t0, "cmds")
    per_robot = {r: sum(1 for c in cmds if c["rid"] == r and c["t"] > 0) for r in (1, 2, 3, 4)}
    assert min(per_robot.values()) >= 15, per_robot  # 20 fps: every robot still commanded
    tracking = [s for s in watch.since(t0 + 0.5) if s["rid"] in (1, 2, 3)]
    assert tracking and all(s["mode"] not in ("lost", "stopped") for s in tracking)


SEAL_LEN = 92  # docs/ZENOH_API.md: a seal starts with b"CS2" and is 92 bytes long


def _split_seal(attachment: bytes) -> tuple[bytes, dict]:
    """(seal, ``{t, seq}``) of a frame as a plain client reads it."""
    n = SEAL_LEN if attachment[:3] == b"CS2" else 0
    return attachment[:n], json.loads(attachment[n:])


def test_forged_camera_frames_do_not_steer_vision(demo):
    """A keyless client re-puts every real frame shifted 150 px with ``seq + 10**6``, once
    with a plain attachment and once keeping the frame's own seal: vision must go on
    tracking the real frames (no pose of a forged frame number, none 150 px off)."""
    import cv2
    import numpy as np

    z, watch, _ = demo
    lock = threading.Lock()
    real: list[tuple[bytes, bytes]] = []

    def on_frame(s: zenoh.Sample) -> None:
        with lock:
            real.append((s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment else b""))

    sub = z.declare_subscriber(f"{P}/camera/cam0/frame", on_frame)
    t0 = time.monotonic()
    sent = 0
    while time.monotonic() - t0 < 4.0:
        with lock:
            batch, real[:] = list(real), []
        for jpeg, att in batch:
            seal, meta = _split_seal(att)
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            shifted = cv2.imencode(".jpg", np.roll(image, 150, axis=1))[1].tobytes()
            forged = json.dumps({"t": meta["t"], "seq": meta["seq"] + 10**6}).encode()
            z.put(f"{P}/camera/cam0/frame", shifted, attachment=forged)
            # the real frame's seal kept, the meta changed
            z.put(f"{P}/camera/cam0/frame", shifted, attachment=seal + forged)
            sent += 2
        time.sleep(0.01)
    sub.undeclare()
    poses = [p for p in watch.since(t0, "poses") if "seq" in p]
    assert sent >= 40, sent
    assert poses and max(p["seq"] for p in poses) < 10**6, "vision tracked a forged frame"
    late = [p for p in watch.since(t0 + 2.0, "poses") if p.get("rid") == 1]
    assert late, "vision stopped publishing robot 1's poses"

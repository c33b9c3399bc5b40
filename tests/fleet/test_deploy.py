"""deploy/INSTALL.md's one-host recipe as written: the router line of its drop-in and the
``ExecStart`` of ``cellfleet@.service`` for every component, each its own process, from
deploy/fleet.example.toml with only what a test must change (port, camera source, scenario,
the radio's pty). The operator side is a plain zenoh client (no cellfleet import)."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial
import zenoh
from zenoh_watch import JsonWatch

from fleet.session import free_tcp_endpoint
from radio.codec import FrameDecoder, Stop, StopAll
from sim.firmware import PtyRadio

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
CLI = [sys.executable, "-m", "fleet.cli"]
BIN = "/opt/cellfleet/.venv/bin/cellfleet"
SITE = "lab"  # the example's site


def substitute(text: str, old: str, new: str) -> str:
    """One exact substitution: the example changing under the test must fail it loudly."""
    assert text.count(old) == 1, f"{old!r} is not in the example exactly once"
    return text.replace(old, new)


def example_config(tmp: Path, port: int, *, radio_url: str, robots_end: str | None) -> Path:
    """deploy/fleet.example.toml with the test's port, sim camera, scenario and radio pty."""
    text = (DEPLOY / "fleet.example.toml").read_text()
    text = substitute(
        text, 'connect = ["tcp/127.0.0.1:7447"]', f'connect = ["tcp/127.0.0.1:{port}"]'
    )
    text = substitute(text, 'url = "/dev/ttyUSB0"', f'url = "{radio_url}"')
    text = substitute(text, 'source = "0"', 'source = "sim"')
    text = substitute(text, "fps = 30.0", "fps = 20.0")  # = [sim] fps, as the example says
    scenario = tmp / "two.toml"  # the shipped circle scenario with the example's robot 2
    circle = (DEPLOY.parent / "sim" / "scenarios" / "circle.toml").read_text()
    scenario.write_text(circle + "\n[[robots]]\nid = 2\nimage_pose = [520.0, 300.0, 0.0]\n")
    text = substitute(text, '# scenario = "circle"', f'scenario = "{scenario}"')
    if robots_end is not None:
        text = substitute(text, "radio = false", f'radio = true\nradio_url = "{robots_end}"')
    cfg = tmp / "fleet.toml"
    cfg.write_text(text)
    return cfg


def unit_command(component: str, cfg: Path) -> list[str]:
    """cellfleet@<component>.service's ExecStart, with the test's config file."""
    unit = (DEPLOY / "cellfleet@.service").read_text()
    (line,) = re.findall(r"^ExecStart=(.+)$", unit, re.M)
    words = shlex.split(line)
    assert words[0] == BIN
    subs = {"/etc/cellfleet/fleet.toml": str(cfg), "%i": component}
    return [*CLI, *(subs.get(w, w) for w in words[1:])]


def router_command(port: int) -> list[str]:
    """The router line of INSTALL.md's one-host drop-in, on the test's port."""
    install = (DEPLOY / "INSTALL.md").read_text()
    (line,) = re.findall(rf"ExecStart={re.escape(BIN)} (router [^'\n]+)", install)
    words = shlex.split(line)
    assert "tcp/127.0.0.1:7447" in words, "the one-host router listens on loopback"
    return [*CLI, *(w.replace(":7447", f":{port}") for w in words)]


def one_host_components() -> list[str]:
    """The units INSTALL.md §2 enables (cellfleet@<name>)."""
    install = (DEPLOY / "INSTALL.md").read_text()
    section = install.split("## 2. One host", 1)[1].split("## 3.", 1)[0]
    (line,) = [ln for ln in section.splitlines() if "systemctl enable --now zenoh-router" in ln]
    return re.findall(r"cellfleet@(\w+)", line)


def plain_client(port: int, timeout: float = 15.0) -> zenoh.Session:
    """A zenoh client with nothing of cellfleet, retrying while the router starts."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def wait_alive(z: zenoh.Session, components: list[str], timeout: float) -> None:
    """Every component holds its liveliness token (a put before that could be missed)."""
    deadline = time.monotonic() + timeout
    while True:
        keys = [str(r.ok.key_expr) for r in z.liveliness().get("@cellfleet_lv/**") if r.ok]
        missing = [c for c in components if not any(f"/{c}/" in k for k in keys)]
        if not missing:
            return
        assert time.monotonic() < deadline, f"not alive: {missing}"
        time.sleep(0.1)


class Procs:
    """Child processes with their logs; ``stop_all`` always ends every one of them."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs = tmp, {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with (self.tmp / f"{name}.log").open("wb") as out:
            proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{self.log(n)[-1500:]}" for n in self.procs)

    def stop_all(self) -> dict[str, int]:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        codes = {}
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(8)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = proc.wait(5)
        return codes


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


def test_the_recipe_files_agree():
    assert one_host_components() == ["vision", "controller", "radio", "missions"]
    assert unit_command("radio", Path("/x.toml"))[-4:] == ["--config", "/x.toml", "--only", "radio"]


UNITS = {"cellfleet@.service": "cellfleet@radio.service", "zenoh-router.service": None}


def installed_units(tmp: Path) -> list[Path]:
    """The shipped units as systemd would load them, ExecStart on this interpreter (the
    install path /opt/cellfleet does not exist here) and the template as one instance."""
    out = []
    for name, instance in UNITS.items():
        text = substitute((DEPLOY / name).read_text(), BIN, sys.executable)
        unit = tmp / (instance or name)
        unit.write_text(text)
        out.append(unit)
    return out


def systemd_analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (package systemd): units not verified")
    return tool


def test_the_units_verify_clean(tmp_path):
    tool = systemd_analyze()
    units = installed_units(tmp_path)
    for unit in units:
        text = unit.read_text()
        assert re.search(r"^WatchdogSec=10s$", text, re.M), unit.name
        assert re.search(r"^Type=notify$", text, re.M), unit.name
    done = subprocess.run([tool, "verify", *map(str, units)], capture_output=True, text=True)
    assert (done.returncode, done.stdout + done.stderr) == (0, ""), done


def test_the_units_are_hardened(tmp_path):
    tool = systemd_analyze()
    for unit in installed_units(tmp_path):
        done = subprocess.run(
            [tool, "security", "--offline=true", str(unit)], capture_output=True, text=True
        )
        if "--offline" in done.stderr:
            pytest.skip(f"systemd-analyze too old for security --offline: {done.stderr.strip()}")
        (score,) = re.findall(r"Overall exposure level for \S+: ([\d.]+)", done.stdout)
        assert float(score) <= 2.0, done.stdout  # was 8.5 (EXPOSED) before the hardening


def test_one_host_recipe_completes_a_mission(tmp_path, procs):
    """Components first, router last (boot order must not matter), then a mission."""
    port = int(free_tcp_endpoint().rpartition(":")[2])
    pty = PtyRadio(115200)
    try:
        cfg = example_config(tmp_path, port, radio_url=pty.host_port, robots_end=pty.robot_port)
        for component in ["world", *one_host_components()]:
            procs.start(component, unit_command(component, cfg))
        time.sleep(1.0)  # they are up and waiting for the router
        procs.start("router", router_command(port))
        z = plain_client(port)
        try:
            states = JsonWatch(z, f"cellfleet/{SITE}/mission/*/state")
            robot = JsonWatch(z, f"cellfleet/{SITE}/robot/1/state")
            radio = JsonWatch(z, f"cellfleet/{SITE}/radio/radio0/state")
            try:
                robot.wait(lambda v: v["mode"] == "idle", 30, "vision to see robot 1")
                wait_alive(z, ["missions", "controller", "radio", "vision", "world"], 10)
                radio.wait(lambda v: v["connected"] and v["stats"]["link"]["state"] == "up", 10,
                           "the radio on its pty")  # fmt: skip
                mission = {
                    "id": "short",
                    "robots": [1],
                    "trajectory": {
                        "kind": "waypoints",
                        "points": [[700, 380], [730, 380]],
                        "speed": 15,
                    },
                }
                z.put(f"cellfleet/{SITE}/mission/short", json.dumps(mission))
                done = states.wait(lambda v: v["id"] == "short" and v["status"] in
                                   ("completed", "failed"), 30, "the mission to end")  # fmt: skip
            except AssertionError as exc:
                raise AssertionError(f"{exc}\n{procs.logs()}") from None
            assert done["status"] == "completed", done
            sent = radio.items[-1][2]["stats"]["frames_sent"]
            assert sent > 0  # the commands went through the radio and its pty
        finally:
            z.close()
        components = ("world", "vision", "controller", "missions", "radio")
        assert any("no zenoh router reachable" in procs.log(n) for n in components)  # waited
        for name in components:
            assert "Traceback" not in procs.log(name), procs.log(name)
        codes = procs.stop_all()
        assert set(codes.values()) == {0}, (codes, procs.logs())
    finally:
        pty.close()


def test_a_missing_radio_device_is_retried_and_reported_then_reconnects(tmp_path, procs):
    port = int(free_tcp_endpoint().rpartition(":")[2])
    device = tmp_path / "ttyCELLFLEET-missing"  # the radio dongle, not plugged in
    cfg = example_config(tmp_path, port, radio_url=str(device), robots_end=None)
    procs.start("router", router_command(port))
    radio_proc = procs.start("radio", unit_command("radio", cfg))
    z = plain_client(port)
    pty = None
    try:
        radio = JsonWatch(z, f"cellfleet/{SITE}/radio/radio0/state")
        down = radio.wait(lambda v: not v["connected"] and v["stats"]["link"]["open_failures"] >= 2,
                          15, "link down")  # fmt: skip
        link = down["stats"]["link"]
        assert link["state"] == "down" and link["retry_s"] > 0 and "open:" in link["last_error"]
        later = radio.wait(lambda v: v["stats"]["link"]["open_failures"] > link["open_failures"],
                           6, "the retries counting")  # fmt: skip
        assert later["stats"]["frames_sent"] == 0 and radio_proc.poll() is None
        log = procs.log("radio")
        assert f"cannot open {device}" in log and "retrying every 2.0 s" in log, log
        pty = PtyRadio(115200, link_dir=tmp_path, name=device.name)  # plugged in
        robots_end = serial.serial_for_url(pty.robot_port, baudrate=115200, timeout=0.1)
        try:
            up = radio.wait(lambda v: v["connected"], 10, "the link up again")
            assert up["stats"]["link"]["state"] == "up" and up["stats"]["link"]["opens"] == 1
            frames, decoder = [], FrameDecoder()
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                frames.extend(decoder.feed(robots_end.read(256)))
            # no controller: the robots get stop, and nothing but stop
            assert {f.addr for f in frames if isinstance(f, Stop)} == {1, 2}, frames[:5]
            assert all(isinstance(f, Stop | StopAll) for f in frames), frames[:5]
        finally:
            robots_end.close()
        assert "open again" in procs.log("radio")
        codes = procs.stop_all()
        assert codes["radio"] == 0, procs.logs()
    finally:
        z.close()
        if pty is not None:
            pty.close()

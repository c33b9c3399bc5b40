"""``cellfleet run``: a configuration the components refuse ends at once with exit code 2."""

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from fleet.session import free_tcp_endpoint

BASE = """
[camera]
source = "{source}"
[[robots]]
id = 1
address = 1
marker = 1
"""


@pytest.mark.parametrize(("only", "source", "needle"), [
    ("bogus", "sim", "--only: unknown component 'bogus'"),
    ("world", "sim", "sim.scenario"),
    ("vision", "97", "camera.source"),
    ("vision", "/no/such/video.mp4", "camera.source"),
])  # fmt: skip
def test_refused_configuration_exits_2_naming_the_field(tmp_path, only, source, needle):
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(BASE.format(source=source))
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "run", "--config", str(cfg), "--only", only,
         "--listen", free_tcp_endpoint(), "--duration", "5"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr


def test_bad_config_file_names_the_field(tmp_path):
    cfg = tmp_path / "fleet.toml"
    cfg.write_text("[[robots]]\nid = 1\naddress = 300\nmarker = 1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "run", "--config", str(cfg)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "robots[0].address" in proc.stderr


# --------------------------------------------- every kind of configuration error: exit 2, one line

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ROBOT = "[[robots]]\nid = 1\naddress = 1\nmarker = 1\n"


def cellfleet_run(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fleet.cli", "run", *args],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


@pytest.mark.parametrize(("text", "only", "needle"), [
    ("[zenoh]\nconect = []\n", "missions", "zenoh: Object contains unknown field `conect`"),
    ("[camera]\nfps = 'fast'\n", "missions", "camera.fps: Expected `float`, got `str`"),
    ("[zenoh]\nconnect = 'tcp/127.0.0.1:7447'\n", "missions", "zenoh.connect: Expected `array`"),
    ("[zenoh]\nconnect = ['nonsense']\n", "missions", "zenoh.connect[0]: 'nonsense' is not"),
    ("[zenoh]\nmode = 'peer'\nlisten = ['tcp/127.0.0.1:x']\n", "missions", "zenoh.listen[0]"),
    ("site = \n", "missions", "not valid TOML"),
    ("\x80 = 1\n", "missions", "not valid TOML"),
    ("[zenoh]\nconfig_file = '{tmp}/none.json5'\n", "missions", "zenoh.config_file: no such file"),
    ("[zenoh]\nconfig_file = '{tmp}/syntax.json5'\n", "missions",
     "zenoh.config_file: {tmp}/syntax.json5: line 1, column 17: expected identifier or string"),
    ("[zenoh]\nconfig_file = '{tmp}/mode.json5'\n", "missions", "unknown variant `mesh`"),
    ("", "controler", "--only: unknown component 'controler'"),
    ("[[radios]]\nname = 'r'\nurl = 'loop://'\nbaud = 1200\nrate_hz = 900\n" + ROBOT, "radio",
     "radios[0].baud: 1200 baud cannot carry"),
    (ROBOT, "radio", "radios: the radio component needs at least one [[radios]] entry"),
    ("[sim]\nscenario = 'circle'\nradio = true\n" + ROBOT, "world", "sim.radio_url"),
    ("[sim]\nscenario = 'nope'\n", "world", "sim.scenario: no such scenario 'nope'"),
])  # fmt: skip
def test_every_config_error_is_one_line_and_exit_2(tmp_path, text, only, needle):
    (tmp_path / "syntax.json5").write_text('{ mode: "peer", ')
    (tmp_path / "mode.json5").write_text('{ mode: "mesh" }')
    cfg = tmp_path / "fleet.toml"
    cfg.write_bytes(text.format(tmp=tmp_path).encode("latin-1"))  # \x80: not UTF-8
    proc = cellfleet_run("--config", str(cfg), "--only", only)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("cellfleet: error: ") and needle.format(tmp=tmp_path) in lines[0]


@pytest.mark.parametrize("name", ["none.toml", "."])  # missing, unreadable (a directory)
def test_a_config_file_that_cannot_be_read_is_exit_2(tmp_path, name):
    proc = cellfleet_run("--config", str(tmp_path / name))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "--config: cannot read" in proc.stderr


def example(tmp_path) -> Path:
    """deploy/fleet.example.toml on a free port: nothing listens there."""
    text = (DEPLOY / "fleet.example.toml").read_text()
    assert text.count("tcp/127.0.0.1:7447") == 1
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(text.replace("tcp/127.0.0.1:7447", free_tcp_endpoint()))
    return cfg


def test_the_example_config_checks_ok(tmp_path):
    proc = cellfleet_run("--config", str(DEPLOY / "fleet.example.toml"), "--check")
    assert proc.returncode == 0, proc.stderr
    assert "OK (vision+controller+missions+radio; zenoh client tcp/127.0.0.1:7447)" in proc.stdout


def test_the_example_config_without_its_router_waits_then_stops_on_sigterm(tmp_path):
    """It used to end in a traceback and exit 1 (systemd restarting it); now it waits."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "run", "--config", str(example(tmp_path)),
         "--only", "missions"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if "no zenoh router reachable" in line:
                break
        assert "retrying every 5 s" in seen[-1] and proc.poll() is None, seen
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=10)[1]
        assert proc.returncode == 0 and "Traceback" not in "".join(seen) + rest, rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


ROOT = Path(__file__).resolve().parents[2]


def _lines(stream) -> tuple[queue.Queue, threading.Thread]:
    """The lines of ``stream`` as they come (a reader thread): waits on them stay bounded."""
    lines: queue.Queue = queue.Queue()

    def read() -> None:
        for line in stream:
            lines.put(line)
        lines.put(None)  # end of output

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    return lines, reader


def test_the_first_sigint_while_waiting_for_the_router_stops_it_at_once(tmp_path):
    """Ctrl-C while it waits for its router: a requested stop, like SIGTERM there (exit 0,
    one line saying so). It used to be swallowed (asyncio's handler only cancels the main
    task, which never yields while the session is being opened): only a second one ended
    it, with 130."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "run", "--config", str(example(tmp_path)),
         "--only", "missions"],
        stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        (lines, reader), seen = _lines(proc.stderr), []
        while not seen or "no zenoh router reachable" not in seen[-1]:
            line = lines.get(timeout=60)
            assert line is not None, seen
            seen.append(line)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(15)  # (it never ended before, however long one waited)
        rest = []
        while (line := lines.get(timeout=10)) is not None:
            rest.append(line)
        assert rc == 0, rest
        assert "Traceback" not in "".join(seen + rest), rest
        assert len(rest) == 1 and "stopped (SIGINT) while waiting for the router" in rest[0], rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        reader.join(10)  # (the pipe ends with the process)
        proc.stderr.close()


def test_a_session_that_cannot_open_is_one_line_and_exit_1(tmp_path):
    cfg = tmp_path / "fleet.toml"
    cfg.write_text("")
    with socket.socket() as held:  # the listen port is taken: a runtime failure, restartable
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        proc = cellfleet_run("--config", str(cfg), "--only", "missions",
                             "--listen", f"tcp/127.0.0.1:{port}")  # fmt: skip
    errors = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert errors == [errors[0]] and "Address already in use" in errors[0]


def test_a_controller_can_drive_a_subset_of_the_robots(tmp_path):
    """``--robots``: one controller per subset (each avoids the other's robots from their
    published poses); an id the config does not have is refused naming the flag."""
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(ROBOT + ROBOT.replace("id = 1", "id = 2").replace("address = 1", "address = 2")
                   .replace("marker = 1", "marker = 2"))  # fmt: skip
    proc = cellfleet_run("--config", str(cfg), "--only", "controller", "--robots", "2", "--check")
    assert proc.returncode == 0, proc.stderr
    for bad in ("3", "1,x", ""):
        proc = cellfleet_run("--config", str(cfg), "--only", "controller", "--robots", bad)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert "--robots:" in lines[0] and "(1, 2)" in lines[0], lines[0]


def test_build_components_gives_the_controller_only_its_subset():
    from fleet.config import FleetConfig, RobotConfig
    from fleet.run_cli import build_components

    cfg = FleetConfig(robots=[RobotConfig(id=i, address=i, marker=i) for i in (1, 2, 3)])
    (ctl,) = build_components(None, cfg, ["controller"], robots=[1, 3])
    assert ctl.core.robots == [1, 3] and ctl.instance == "r1-3"
    (ctl,) = build_components(None, cfg, ["controller"])
    assert ctl.core.robots == [1, 2, 3] and ctl.instance == "0"

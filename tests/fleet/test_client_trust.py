"""Operator tools verify what they show (security review, item 5).

One real ``cellfleet demo`` (its public keys in ``<--out>/site.pub``) and a keyless attacker:
a plain zenoh client on the demo's endpoint (``zenoh`` and ``json`` only) that answers
gets on the fleet's latched keys with forgeries, at once, and puts forged samples. The
client commands run as an operator runs them (subprocesses of ``cellfleet``); with the
site's public keys (``--keys`` or ``CELLFLEET_KEYS``) they must show the real fleet and
nothing forged; without, they must say once that what they show is unverified.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from zenoh_watch import stop_process

from fleet.session import free_tcp_endpoint

ROOT = Path(__file__).resolve().parents[2]
P = "cellfleet/lab"
ROBOTS = {1, 2, 3, 4}
DEMO_MISSIONS = {"circle-a", "circle-b", "loop", "sweep"}
UNVERIFIED = "no --keys: what follows is unverified"
NOTICE = re.compile(r"^cellfleet: no --keys: (what follows|what is recorded|what the dashboard "
                    r"shows) is unverified \(anyone on the bus could have said it\)$", re.M)  # fmt: skip
FORGED_FRAME = b"\xff\xd8\xff\xe0 FORGED FRAME"

Replies = Callable[[], list[tuple[str, bytes]]]


def _env(keys: Path | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CELLFLEET_KEYS"}
    env["PYTHONPATH"] = str(ROOT)
    if keys is not None:
        env["CELLFLEET_KEYS"] = str(keys)
    return env


def cli(*argv: str, keys_env: Path | None = None, timeout: float = 90.0):
    """``cellfleet ARGV`` as an operator runs it (this worktree's code)."""
    return subprocess.run([sys.executable, "-m", "fleet.cli", *argv], cwd=ROOT,
                          env=_env(keys_env), capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def _client(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@dataclass
class Demo:
    endpoint: str
    keys: Path
    z: zenoh.Session  # the attacker's session: no key of any role
    tmp: Path


def _log_tail(path: Path) -> str:
    return path.read_text(errors="replace")[-2000:] if path.exists() else ""


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Iterator[Demo]:
    tmp = tmp_path_factory.mktemp("trust")
    endpoint = free_tcp_endpoint()
    log_path = tmp / "demo.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "demo", "--headless", "--duration", "600",
             "--listen", endpoint, "--out", str(tmp), "--no-dashboard"],
            cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=log,
        )  # fmt: skip
    z = None
    try:
        deadline = time.monotonic() + 120.0  # two busy processes beside it: a slow start
        while (m := re.search(r"export CELLFLEET_KEYS=(\S+)", _log_tail(log_path))) is None:
            assert proc.poll() is None and time.monotonic() < deadline, (
                f"the demo wrote no keys:\n{_log_tail(log_path)}")  # fmt: skip
            time.sleep(0.2)
        keys = Path(m.group(1))
        assert keys == (tmp / "site.pub").resolve()
        while z is None:
            try:
                z = zenoh.open(_client(endpoint))
            except zenoh.ZError:
                assert proc.poll() is None and time.monotonic() < deadline, (
                    f"the demo never listened:\n{_log_tail(log_path)}")  # fmt: skip
                time.sleep(0.2)
        _wait_driving(z, keys, deadline, lambda: proc.poll() is None, log_path)
        yield Demo(endpoint, keys, z, tmp)
    finally:
        if z is not None:
            z.close()
        stop_process(proc, 20.0)


def _wait_driving(z, keys: Path, deadline: float, alive, log_path: Path) -> None:
    """Until the manager's own (verified) fleet state shows every robot on its mission."""
    from common.keys import Keys
    from control.messages import FleetState
    from fleet.bus import Trust, get_sync
    from fleet.seal import Sealer, load_public_keys

    trust = Trust(Keys("lab"), Sealer(load_public_keys(keys)))
    while True:
        replies = get_sync(z, f"{P}/fleet/state", FleetState, timeout=2.0, trust=trust)
        fs = next((r.value for r in replies if r.ok), None)
        if fs is not None and all(
            (s := fs.robots.get(r)) is not None and s.mission_id in DEMO_MISSIONS
            and s.mode in ("tracking", "avoiding", "holding") for r in ROBOTS
        ):  # fmt: skip
            return
        assert alive() and time.monotonic() < deadline, (
            f"the demo never drove:\n{_log_tail(log_path)}")  # fmt: skip
        time.sleep(0.2)


# ------------------------------------------------------------------------------ the attacker


@contextlib.contextmanager
def answering(z: zenoh.Session, keyexpr: str, replies: Replies) -> Iterator[None]:
    """A queryable on ``keyexpr`` answering every get at once with ``replies()`` (those
    whose key the query asks for), unsealed."""

    def on_query(query: zenoh.Query) -> None:
        try:
            for key, payload in replies():
                if zenoh.KeyExpr(key).intersects(query.key_expr):
                    query.reply(key, payload)
        finally:
            query.drop()

    queryable = z.declare_queryable(keyexpr, on_query)
    try:
        yield
    finally:
        queryable.undeclare()


@contextlib.contextmanager
def flooding(z: zenoh.Session, samples: Replies, hz: float = 50.0) -> Iterator[None]:
    """Puts ``samples()`` ``hz`` times a second while the block runs."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            for key, payload in samples():
                z.put(key, payload)
            stop.wait(1.0 / hz)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(5.0)


def _j(value: object) -> bytes:
    return json.dumps(value).encode()


def forged_fleet() -> bytes:
    """Every robot stopped, and a robot 99 on mission EVIL."""
    now = time.time()
    robots = {str(r): {"rid": r, "t": now, "mode": "stopped", "mission_id": "EVIL"}
              for r in (*sorted(ROBOTS), 99)}  # fmt: skip
    return _j({"t": now, "robots": robots, "stale": [],
               "missions": [{"id": "EVIL", "status": "underway", "robots": [99]}]})  # fmt: skip


def forged_mission(mid: str = "evil", status: str = "completed") -> bytes:
    now = time.time()
    return _j({"id": mid, "status": status, "detail": "FORGED", "robots": [4],
               "t_start": now - 5.0, "t_end": now, "t_submit": now - 6.0})  # fmt: skip


def forged_robot(rid: int = 99, mode: str = "tracking") -> bytes:
    return _j({"rid": rid, "t": time.time(), "mode": mode, "mission_id": "evil",
               "x": 100.0, "y": 100.0})  # fmt: skip


def forged_obstacle() -> bytes:
    return _j({"oid": "evil", "cam": "cam0", "x": 640.0, "y": 360.0, "radius": 80.0,
               "t": time.time()})  # fmt: skip


# --------------------------------------------------------------------------------- status


def _keys(demo: Demo, how: str) -> tuple[list[str], Path | None]:
    """The keys given as an operator would: ``--keys FILE`` or ``CELLFLEET_KEYS``."""
    return (["--keys", str(demo.keys)], None) if how == "flag" else ([], demo.keys)


@pytest.mark.parametrize("how", ["flag", "env"])
def test_status_shows_the_verified_fleet_not_a_forged_answer(demo, how):
    keys, env = _keys(demo, how)
    with answering(demo.z, f"{P}/fleet/state", lambda: [(f"{P}/fleet/state", forged_fleet())]):
        for _ in range(3):  # which answer comes first varies: ask a few times
            r = cli("status", "--json", "--connect", demo.endpoint, *keys, keys_env=env)
            assert r.returncode == 0, r.stderr[-2000:]
            fs = json.loads(r.stdout)
            assert fs["robots"] and set(fs["robots"]) <= {str(r) for r in ROBOTS}, fs
            assert "EVIL" not in r.stdout
            assert {s["mission_id"] for s in fs["robots"].values()} <= DEMO_MISSIONS
            assert "no --keys" not in r.stderr
    # where no manager answers (site "ghost"), the attacker's answer is the only one
    ghost = "cellfleet/ghost/fleet/state"
    with answering(demo.z, ghost, lambda: [(ghost, forged_fleet())]):
        r = cli("status", "--json", "--site", "ghost", "--connect", demo.endpoint, *keys,
                keys_env=env)  # fmt: skip
    assert r.returncode == 1 and r.stdout == "", (r.stdout, r.stderr[-2000:])
    assert "no verified fleet state" in r.stderr and "unsealed" in r.stderr, r.stderr


def test_status_watch_shows_only_verified_updates(demo):
    forged = lambda: [(f"{P}/fleet/state", forged_fleet())]  # noqa: E731
    with answering(demo.z, f"{P}/fleet/state", forged), flooding(demo.z, forged):
        r = cli("status", "--watch", "--duration", "3", "--connect", demo.endpoint,
                keys_env=demo.keys)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert "fleet — site lab" in r.stdout
    assert "EVIL" not in r.stdout, r.stdout
    assert any(m in r.stdout for m in DEMO_MISSIONS), r.stdout


def test_without_keys_every_client_command_says_once_that_it_is_unverified(demo, tmp_path):
    ep = demo.endpoint
    for argv in (
        ["status", "--json"],
        ["status", "--watch", "--duration", "1"],
        ["mission", "list", "--json"],
        ["mission", "submit", "--circle", "640", "360", "75", "0.2", "--robot", "99"],
        ["mission", "cancel", "nothing-here"],
        ["record", str(tmp_path / "unverified.mcap"), "--duration", "1"],
    ):
        r = cli(*argv, "--connect", ep)
        assert len(NOTICE.findall(r.stderr)) == 1, (argv, r.returncode, r.stderr[-2000:])
        assert NOTICE.match(r.stderr), (argv, r.stderr)  # first, before what it is about
    assert "what is recorded is unverified" in r.stderr
    # the dashboard says it once as it starts, before its address
    log_path = tmp_path / "dashboard.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "dashboard", "--port", "0",
                                 "--connect", ep], cwd=ROOT, env=_env(), stdout=log,
                                stderr=subprocess.STDOUT)  # fmt: skip
    try:
        _dashboard_url(proc, log_path)
        text = log_path.read_text()
        assert [m.group(1) for m in NOTICE.finditer(text)] == ["what the dashboard shows"], text
    finally:
        stop_process(proc, 15.0)


# -------------------------------------------------------------------------------- missions


MIDS = ("trusted-1", "trusted-2", "trusted-3", "trusted-4")


def test_submit_prints_the_managers_acceptance_not_a_forged_rejection(demo, tmp_path):
    def rejection() -> list[tuple[str, bytes]]:
        return [(f"{P}/missions", _j({
            "id": wanted["id"], "status": "rejected", "detail": "FORGED",
            "errors": [{"code": "forged", "field": "robots", "detail": "FORGED: out of order"}],
        }))]  # fmt: skip

    wanted: dict = {}
    mission = tmp_path / "m.json"
    try:
        with answering(demo.z, f"{P}/missions", rejection):
            for mid in MIDS:  # which answer comes first varies: submit a few
                wanted["id"] = mid
                mission.write_text(json.dumps({"id": mid, "robots": [4], "duration": 1.0,
                                               "trajectory": {"kind": "hold",
                                                              "point": [630.0, 612.0]}}))  # fmt: skip
                r = cli("mission", "submit", str(mission), "--connect", demo.endpoint,
                        keys_env=demo.keys)  # fmt: skip
                assert r.returncode == 0, (r.stdout, r.stderr[-2000:])
                assert re.search(rf"mission {mid}: (queued|underway) \(robots 4\)", r.stdout), (
                    r.stdout)  # fmt: skip
                assert "FORGED" not in r.stdout + r.stderr
                assert "no --keys" not in r.stderr
    finally:
        for mid in MIDS:  # leave robot 4 as it was
            demo.z.delete(f"{P}/mission/{mid}")
    # where no manager answers (site "ghost"), the attacker's answer is the only one
    wanted["id"] = "ghostly"
    with answering(demo.z, "cellfleet/ghost/missions",
                   lambda: [("cellfleet/ghost/missions", rejection()[0][1])]):  # fmt: skip
        r = cli("mission", "submit", str(mission), "--site", "ghost", "--connect",
                demo.endpoint, keys_env=demo.keys)  # fmt: skip
    assert r.returncode == 1 and r.stdout == "", (r.stdout, r.stderr[-2000:])
    assert "no verified answer" in r.stderr and "FORGED" not in r.stderr, r.stderr


@pytest.mark.parametrize("how", ["flag", "env"])
def test_list_and_cancel_believe_only_the_managers_mission_states(demo, how):
    keys, env = _keys(demo, how)
    forged = lambda: [(f"{P}/mission/evil/state", forged_mission())]  # noqa: E731
    with answering(demo.z, f"{P}/mission/*/state", forged), flooding(demo.z, forged, hz=10):
        r = cli("mission", "list", "--json", "--connect", demo.endpoint, *keys, keys_env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        ids = {s["id"] for s in json.loads(r.stdout)}
        assert "evil" not in ids and {"circle-a", "circle-b", "loop"} <= ids, ids
        # a mission only the attacker speaks of does not exist
        r = cli("mission", "cancel", "evil", "--connect", demo.endpoint, *keys, keys_env=env)
        assert r.returncode == 2, (r.stdout, r.stderr[-2000:])
        assert "no mission 'evil'" in r.stderr and "FORGED" not in r.stdout


# ---------------------------------------------------------------------------------- record


def test_record_with_keys_keeps_only_verified_samples(demo, tmp_path):
    from mcap.reader import make_reader

    def forged() -> list[tuple[str, bytes]]:
        return [(f"{P}/obstacle/evil", forged_obstacle()),
                (f"{P}/robot/99/state", forged_robot()),
                (f"{P}/mission/evil/state", forged_mission())]  # fmt: skip

    out = tmp_path / "verified.mcap"
    with answering(demo.z, f"{P}/obstacle/evil", forged), flooding(demo.z, forged, hz=20):
        r = cli("record", str(out), "--duration", "3", "--connect", demo.endpoint,
                keys_env=demo.keys)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no --keys" not in r.stderr
    with out.open("rb") as f:
        topics = [ch.topic for _, ch, _ in make_reader(f).iter_messages()]
    assert not [t for t in topics if "evil" in t or "/99/" in t], sorted(set(topics))
    for real in (f"{P}/fleet/state", f"{P}/robot/1/state", f"{P}/obstacle/o1"):
        assert real in topics, sorted(set(topics))
    assert re.search(r"refused \d+", r.stderr), r.stderr[-1000:]  # counted, not recorded


# ------------------------------------------------------------------------------- dashboard


def _dashboard_url(proc: subprocess.Popen, log_path: Path) -> str:
    deadline = time.monotonic() + 60.0
    while (m := re.search(r"cellfleet dashboard: (http://\S+)", log_path.read_text())) is None:
        assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()
        time.sleep(0.1)
    return m.group(1)


async def _page_states(url: str, n_after: int) -> tuple[list[dict], list[bytes]]:
    """What a page gets: every ``state`` message until one shows the real fleet, and
    ``n_after`` more; the frames (each acked, as the page does)."""
    import aiohttp

    states: list[dict] = []
    frames: list[bytes] = []
    real_at = None
    async with aiohttp.ClientSession() as http, http.ws_connect(url + "ws", origin=url.rstrip("/")) as ws:
        while real_at is None or len(states) < real_at + n_after:
            msg = await ws.receive(timeout=30)
            if msg.type == aiohttp.WSMsgType.BINARY:
                frames.append(msg.data)
                await ws.send_str('{"type": "ack"}')
                continue
            assert msg.type == aiohttp.WSMsgType.TEXT, msg
            data = json.loads(msg.data)
            if data["type"] != "state":
                continue
            states.append(data)
            if real_at is None and _shows_the_real_fleet(data):
                real_at = len(states)
    return states, frames


def _shows_the_real_fleet(state: dict) -> bool:
    return ({r["rid"] for r in state["robots"] if r.get("x") is not None} >= ROBOTS
            and "o1" in {o["oid"] for o in state["obstacles"]}
            and {"circle-a", "circle-b", "loop"} <= {m["id"] for m in state["missions"]})  # fmt: skip


def test_a_read_only_dashboard_with_keys_draws_nothing_forged(demo, tmp_path):
    def forged() -> list[tuple[str, bytes]]:
        return [(f"{P}/obstacle/evil", forged_obstacle()),
                (f"{P}/mission/evil/state", forged_mission()),
                (f"{P}/robot/99/state", forged_robot()),
                (f"{P}/robot/99/pose", _j({"rid": 99, "cam": "cam0", "seq": 10**9,
                                           "t": time.time(), "x": 100.0, "y": 100.0,
                                           "phi": 0.0, "size": 14.0}))]  # fmt: skip

    def forged_frames() -> None:
        meta = _j({"t": time.time(), "seq": 10**9})
        demo.z.put(f"{P}/camera/cam0/frame", FORGED_FRAME, attachment=meta)

    log_path = tmp_path / "observer.log"
    with contextlib.ExitStack() as stack:
        for keyexpr in (f"{P}/obstacle/*", f"{P}/mission/*/state", f"{P}/robot/*/state"):
            stack.enter_context(answering(demo.z, keyexpr, forged))  # what a late joiner asks
        stack.enter_context(flooding(demo.z, lambda: forged_frames() or forged(), hz=20))
        with log_path.open("w") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "fleet.cli", "dashboard", "--read-only", "--port", "0",
                 "--connect", demo.endpoint], cwd=ROOT, env=_env(demo.keys), stdout=log,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
        try:
            url = _dashboard_url(proc, log_path)
            states, frames = asyncio.run(asyncio.wait_for(_page_states(url, 30), 120))
        finally:
            stop_process(proc, 15.0)
    assert _shows_the_real_fleet(states[-1])
    for st in states:
        assert "evil" not in {o["oid"] for o in st["obstacles"]}, st["obstacles"]
        assert "evil" not in {m["id"] for m in st["missions"]}, st["missions"]
        assert 99 not in {r["rid"] for r in st["robots"]}, st["robots"]
    assert frames and FORGED_FRAME not in frames
    assert "no --keys" not in log_path.read_text()


# ----------------------------------------------------------- flags (no demo) and stop-all


CLIENT_COMMANDS = [["status"], ["mission", "submit"], ["mission", "cancel"],
                   ["mission", "list"], ["stop"], ["record"], ["dashboard"]]  # fmt: skip


@pytest.mark.parametrize("argv", CLIENT_COMMANDS, ids=" ".join)
def test_every_client_command_takes_keys_and_says_where_they_come_from(argv, capsys):
    from fleet.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*argv, "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--keys FILE" in text and "CELLFLEET_KEYS" in text and "cellfleet demo" in text


def test_a_bad_keys_file_is_one_line_and_exit_2(tmp_path):
    garbage = tmp_path / "site.pub"
    garbage.write_text("vision = nope\n")
    nobody = free_tcp_endpoint()  # nothing opens: the keys are read first
    for argv, env in (
        (["status", "--keys", str(garbage)], None),
        (["mission", "list", "--keys", str(tmp_path / "missing.pub")], None),
        (["record", str(tmp_path / "r.mcap"), "--duration", "1"], tmp_path / "missing.pub"),
        (["dashboard", "--port", "0"], garbage),
    ):
        r = cli(*argv, "--connect", nobody, keys_env=env, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, (argv, r.stderr[-1000:])
        assert lines[0].startswith("cellfleet: error: keys: ") and str(tmp_path) in lines[0]


def test_stop_believes_only_the_controllers_states(demo):
    """Last: it stops the demo's fleet. The attacker says a robot 99 is still driving."""
    forged = lambda: [(f"{P}/robot/99/state", forged_robot(99, "tracking"))]  # noqa: E731
    with answering(demo.z, f"{P}/robot/*/state", forged):
        r = cli("stop", "--reason", "test", "--timeout", "15", "--connect", demo.endpoint,
                keys_env=demo.keys)  # fmt: skip
    assert r.returncode == 0, (r.stdout, r.stderr[-2000:])
    assert f"stop-all: {len(ROBOTS)} robots stopped on site 'lab'" in r.stdout
    r = cli("stop", "--timeout", "15", "--connect", demo.endpoint)  # no keys: said once
    assert r.returncode == 0 and r.stderr.count(UNVERIFIED) == 1, r.stderr[-2000:]

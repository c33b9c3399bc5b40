"""The web dashboard in a real headless browser (Playwright driving Chromium) against a
running ``cellfleet demo``: frames, the fleet table, a path drawn with the mouse, a
rejected drawing, stop-all; and an observer's page, which has no actions."""

from __future__ import annotations

import itertools
import json
import math
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page

from fleet.session import free_tcp_endpoint

ROBOTS = 4


def _start(args: list[str], tmp: Path, name: str) -> tuple[subprocess.Popen, str]:
    """A cellfleet process and the dashboard URL it prints."""
    path = tmp / f"{name}.log"
    with path.open("w") as log:  # the child keeps its own handle
        proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", *args], stdout=log,
                                stderr=subprocess.STDOUT, text=True)  # fmt: skip
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        m = re.search(r"cellfleet dashboard: (http://\S+)", path.read_text(errors="replace"))
        if m:
            return proc, m.group(1)
        assert proc.poll() is None, f"{name} exited: {(tmp / f'{name}.log').read_text()}"
        time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"{name} printed no dashboard URL: {(tmp / f'{name}.log').read_text()}")


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Iterator[dict]:
    tmp = tmp_path_factory.mktemp("dash")
    endpoint = free_tcp_endpoint()
    proc, url = _start(["demo", "--headless", "--duration", "240", "--robots", str(ROBOTS),
                        "--listen", endpoint, "--dashboard-port", "0", "--out",
                        str(tmp / "report")], tmp, "demo")  # fmt: skip
    try:
        yield {"url": url, "endpoint": endpoint, "tmp": tmp}
    finally:
        _stop(proc)


@pytest.fixture
def page(browser, demo) -> Iterator[Page]:
    pg = browser.new_page(viewport={"width": 1600, "height": 1000})
    pg.goto(demo["url"])
    pg.wait_for_function("window.cellfleet.state && window.cellfleet.framesDrawn > 0", timeout=20000)
    try:
        yield pg
    finally:
        pg.close()


def state(page: Page) -> dict:
    return page.evaluate("window.cellfleet.state")


def robot(page: Page, rid: int) -> dict:
    return next(r for r in state(page)["robots"] if r["rid"] == rid)


def to_page(page: Page, x: float, y: float) -> tuple[float, float]:
    """Image px -> page coordinates of the picture's canvas."""
    box = page.locator("#picture").bounding_box()
    w, h = page.evaluate("[window.cellfleet && document.getElementById('picture').width,"
                         " document.getElementById('picture').height]")  # fmt: skip
    return box["x"] + x / w * box["width"], box["y"] + y / h * box["height"]


def picture_digest(page: Page) -> str:
    """A digest of the canvas' pixels (camera picture and overlays)."""
    return page.evaluate("""() => {
        const c = document.getElementById('picture');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let h = 0;
        for (let i = 0; i < d.length; i += 97) h = (h * 31 + d[i]) >>> 0;
        return String(h);
    }""")


def distance_to_polyline(p: tuple[float, float], pts: list[tuple[float, float]]) -> float:
    best = math.inf
    for (ax, ay), (bx, by) in itertools.pairwise(pts):
        dx, dy = bx - ax, by - ay
        t = max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / (dx * dx + dy * dy)))
        best = min(best, math.hypot(p[0] - ax - t * dx, p[1] - ay - t * dy))
    return best


def answer_to(page: Page, click) -> dict:
    """The server's answer to the action a click sends (the next result the page gets)."""
    n = page.evaluate("window.cellfleet.results.length")
    click()
    page.wait_for_function(f"window.cellfleet.results.length > {n}", timeout=10000)
    return page.evaluate(f"window.cellfleet.results[{n}]")


# --------------------------------------------------------------------------------- the tests


def test_the_page_shows_changing_frames_and_every_robot(page: Page):
    first, drawn = picture_digest(page), page.evaluate("window.cellfleet.framesDrawn")
    page.wait_for_function(f"window.cellfleet.framesDrawn >= {drawn + 10}", timeout=10000)
    assert picture_digest(page) != first  # the robots moved on the picture
    rows = page.locator("#fleet tbody tr")
    assert sorted(int(rows.nth(i).get_attribute("data-rid")) for i in range(rows.count())) == list(
        range(1, ROBOTS + 1))  # fmt: skip
    modes = {page.locator(f"#fleet tr[data-rid='{r}'] td.mode").inner_text()
             for r in range(1, ROBOTS + 1)}  # fmt: skip
    assert modes <= {"tracking", "avoiding", "holding"}, modes
    assert page.locator("#stop-all").is_visible()


def test_a_path_drawn_with_the_mouse_becomes_a_mission_the_reference_follows(page: Page):
    # robot 1 shares a circle that runs until canceled: cancel it from the mission list
    r1 = robot(page, 1)
    canceled = answer_to(page, page.locator(f"#missions tr[data-mid='{r1['mission']}'] "
                                            "button.cancel").click)  # fmt: skip
    assert canceled["ok"] and canceled["id"] == r1["mission"]
    page.wait_for_function(
        "window.cellfleet.state.robots.find(r => r.rid === 1).mission === null", timeout=10000)
    page.locator("#fleet input.select[data-rid='1']").check()
    page.locator("#tool-waypoints").click()
    r1 = robot(page, 1)
    x0, y0 = r1["x"], r1["y"]
    drawn = [(x0, y0), (x0 + 120.0, y0), (x0 + 120.0, y0 + 80.0)]
    for x, y in drawn:
        page.mouse.click(*to_page(page, x, y))
    assert page.locator("#send").is_enabled()
    clicked = [tuple(p) for p in page.evaluate("window.cellfleet.drawing")]
    assert max(math.dist(a, b) for a, b in zip(clicked, drawn, strict=True)) < 2.0
    result = answer_to(page, page.locator("#send").click)
    assert result["ok"], result
    mid = result["state"]["id"]
    assert result["state"]["status"] in ("queued", "underway")
    page.wait_for_function(
        f"window.cellfleet.state.robots.find(r => r.rid === 1).mission === '{mid}'", timeout=10000)
    # the robot's reference point runs along the drawing, as the page clicked it (the
    # page's pixels are whole CSS pixels scaled to the picture's), and moves along it
    seen = []
    for _ in range(12):
        r1 = robot(page, 1)
        if r1["x_d"] is not None:
            seen.append((r1["x_d"], r1["y_d"]))
        time.sleep(0.4)
    assert len(seen) >= 10
    assert max(distance_to_polyline(p, clicked) for p in seen) < 0.3  # x_d: 0.1 px steps
    assert math.dist(seen[0], seen[-1]) > 40.0  # 20 px/s for about 4 s
    assert len(state(page)["paths"]["1"]) > 2  # and its planned path is drawn


def test_a_drawing_off_the_picture_shows_the_rejection(page: Page):
    page.locator("#fleet input.select[data-rid='2']").check()
    page.locator("#tool-circle").click()
    w = page.evaluate("document.getElementById('picture').width")
    cx, cy = w - 60.0, 300.0
    page.mouse.move(*to_page(page, cx, cy))
    page.mouse.down()
    page.mouse.move(*to_page(page, cx + 200.0, cy), steps=5)  # dragged out past the edge
    page.mouse.up()
    result = answer_to(page, page.locator("#send").click)
    assert not result["ok"] and result["state"]["status"] == "rejected"
    fields = {e["field"] for e in result["state"]["errors"]}
    assert any(f.startswith("trajectory") for f in fields), fields
    shown = page.locator("#messages div.error").first.inner_text()
    assert "rejected" in shown and "outside" in shown, shown


async def _hostile(url: str) -> dict:
    """What a buggy or hostile client sends to the dashboard's socket, and the answers."""
    import aiohttp

    ws_url = url.replace("http", "ws", 1) + "ws"
    origin = url.rstrip("/")  # a raw client too must say it is the dashboard's own page
    answers: list[dict] = []
    sent = [
        "not json {", "[1, 2]", '{"type": 5}', '{"type": "frobnicate"}',
        '{"type": "submit", "req": 1, "mission": "circle please"}',
        '{"type": "submit", "req": 2, "mission": {"robots": [99], "trajectory": {"kind":'
        ' "hold", "point": [1e400, 0]}}}',
        '{"type": "cancel", "req": 3, "id": "../../etc"}',
        '{"type": "cancel", "req": 4, "id": {"$gt": ""}}',
    ]
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(ws_url, origin=origin) as ws:
            await ws.send_bytes(b"\x00\xff binary garbage")
            for text in sent:
                await ws.send_str(text)
            for _ in range(30):  # a burst of actions: the excess is refused, not queued
                await ws.send_str('{"type": "cancel", "req": 9, "id": "nothing-here"}')
            while len(answers) < 1 + len(sent) + 30:
                msg = await ws.receive(timeout=10)
                if msg.type == aiohttp.WSMsgType.TEXT and json.loads(msg.data)["type"] == "result":
                    answers.append(json.loads(msg.data))
        async with http.ws_connect(ws_url, origin=origin, max_msg_size=0) as ws:  # too big
            await ws.send_str('{"type": "submit", "mission": "' + "x" * 400_000 + '"}')
            while (closed := await ws.receive(timeout=10)).type == aiohttp.WSMsgType.TEXT:
                pass  # hello, states: until the server closes this socket
        async with http.ws_connect(ws_url, origin=origin) as ws:  # and the dashboard still serves
            kinds = set()
            while "state" not in kinds:
                kinds.add(json.loads((await ws.receive(timeout=10)).data)["type"])
    return {"answers": answers, "closed": closed}


def test_hostile_messages_get_answers_naming_the_field_and_nothing_stops(demo):
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this thread's loop
        out = pool.submit(asyncio.run, _hostile(demo["url"])).result(60)
    answers = out["answers"]
    assert all(not a["ok"] or a.get("action") == "cancel" for a in answers)
    errors = [e for a in answers for e in a.get("errors", []) + a.get("state", {}).get(
        "errors", [])]  # fmt: skip
    fields = [e["field"] for e in errors]
    assert fields[:5] == ["message", "message", "message", "type", "type"]
    assert "mission" in fields and "id" in fields
    assert any(f.startswith("trajectory") or f == "robots" for f in fields), fields
    assert sum("too many actions" in e["detail"] for e in errors) >= 15  # 10 burst, 5 a second
    closed = out["closed"]  # too big: that socket is closed (1009), and only that one
    assert closed.type.name in ("CLOSE", "CLOSED", "CLOSING") and closed.data == 1009, closed


def test_stop_all_stops_every_robot(page: Page):
    page.locator("#stop-all").click()
    page.wait_for_function(
        "window.cellfleet.state.robots.length > 0 && "
        "window.cellfleet.state.robots.every(r => r.mode === 'stopped')", timeout=10000)
    for r in range(1, ROBOTS + 1):
        assert page.locator(f"#fleet tr[data-rid='{r}'] td.mode").inner_text() == "stopped"
    time.sleep(1.0)  # and they stay stopped
    assert {r["mode"] for r in state(page)["robots"]} == {"stopped"}
    statuses = {m["status"] for m in state(page)["missions"]}
    assert not statuses & {"queued", "underway"}, statuses


def test_an_observer_page_has_no_actions_and_the_server_refuses_them(browser, demo):
    proc, url = _start(["dashboard", "--read-only", "--port", "0", "--connect",
                        demo["endpoint"]], demo["tmp"], "observer")  # fmt: skip
    try:
        pg = browser.new_page(viewport={"width": 1600, "height": 1000})
        pg.goto(url)
        pg.wait_for_function("window.cellfleet.state && window.cellfleet.state.robots.length"
                             f" === {ROBOTS}", timeout=20000)  # fmt: skip
        assert pg.locator("#role").inner_text() == "observer: read-only"
        assert not pg.locator("#stop-all").is_visible()
        assert not pg.locator("#tools").is_visible()
        # a page that sends an action anyway (a hand-made client) is refused
        pg.evaluate("""() => { const ws = new WebSocket(`ws://${location.host}/ws`);
            window.refusal = null;
            ws.onmessage = (ev) => { const m = JSON.parse(ev.data);
              if (m.type === 'hello') ws.send(JSON.stringify({type: 'stop', req: 7}));
              if (m.type === 'result') window.refusal = m; }; }""")
        pg.wait_for_function("window.refusal !== null", timeout=10000)
        refusal = pg.evaluate("window.refusal")
        assert not refusal["ok"] and "read-only" in json.dumps(refusal)
        pg.close()
    finally:
        _stop(proc)

"""The dashboard answers only its own host names and its own page (docs/SECURITY.md, "The
dashboard"): a page of another origin in real Chromium cannot open its socket, a request
naming a foreign host (DNS rebinding) gets 421, and the limits hold (open sockets, the
server-wide action budget, the time a connection has to send its request's headers).

Each test serves a ``Dashboard`` in-process on a real zenoh session (a loopback peer,
multicast off) in a thread with its own event loop: Playwright's sync API holds the test
thread's loop. Clients of the dashboard run on that loop, beside the server."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import threading
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlsplit

import aiohttp
import pytest
from aiohttp import web
from zenoh_watch import JsonWatch

from common.errors import BadInput
from common.keys import Keys
from fleet.bus import Bus
from fleet.dashboard import server
from fleet.dashboard.server import Dashboard
from fleet.session import free_tcp_endpoint, loopback, session

SITE = "dashorigin"
MISSION = {"robots": [1], "trajectory": {"kind": "hold", "point": [100.0, 100.0]}}


class Served:
    """A Dashboard on its own zenoh session and event loop, in a thread."""

    def __init__(self, **kw: Any) -> None:
        self.endpoint = free_tcp_endpoint()
        self.kw = kw
        self.ready = threading.Event()
        self.failure: BaseException | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.thread = threading.Thread(target=self._main, name="dashboard", daemon=True)

    def _main(self) -> None:
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        try:
            with session(loopback(self.endpoint, listen=True, site=SITE)) as s:
                self.bus = Bus(s, SITE)
                self.dash = Dashboard(self.bus, port=0, announce=False, **self.kw)
                await self.dash.startup()
                self.loop = asyncio.get_running_loop()
                self._done = asyncio.Event()
                running = asyncio.create_task(self.dash.run())
                self.ready.set()
                try:
                    await self._done.wait()
                finally:
                    running.cancel()
                    await self.dash.shutdown()
                    self.bus.close()
        except BaseException as exc:
            self.failure = exc
            self.ready.set()

    def start(self) -> Served:
        self.thread.start()
        assert self.ready.wait(60), "the dashboard never started"
        if self.failure is not None:
            raise self.failure
        return self

    def stop(self) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._done.set)
        self.thread.join(30)

    def run(self, coro: Any, timeout: float = 120.0) -> Any:
        """Runs ``coro`` on the dashboard's loop; its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    @property
    def port(self) -> int:
        return urlsplit(self.dash.url).port

    @property
    def origin(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/ws"


@pytest.fixture
def serve() -> Iterator[Callable[..., Served]]:
    started: list[Served] = []

    def start(**kw: Any) -> Served:
        started.append(Served(**kw))
        return started[-1].start()

    try:
        yield start
    finally:
        for s in started:
            s.stop()


# ------------------------------------------------------------------------- raw HTTP helpers


def head(method: str, path: str, headers: dict[str, str]) -> bytes:
    """A request head: the request line, ``headers`` as given (none added), a blank line."""
    lines = [f"{method} {path} HTTP/1.1", *(f"{k}: {v}" for k, v in headers.items()), "", ""]
    return "\r\n".join(lines).encode()


def get(port: int, path: str = "/", host: str | None = None) -> bytes:
    return head("GET", path, {"Host": host or f"127.0.0.1:{port}", "Connection": "close"})


def upgrade(port: int, origin: str | None, host: str | None = None) -> bytes:
    """A WebSocket upgrade of ``/ws``, with ``origin`` (None: no Origin header)."""
    headers = {
        "Host": host or f"127.0.0.1:{port}", "Upgrade": "websocket", "Connection": "Upgrade",
        "Sec-WebSocket-Key": base64.b64encode(os.urandom(16)).decode(),
        "Sec-WebSocket-Version": "13",
    }  # fmt: skip
    if origin is not None:
        headers["Origin"] = origin
    return head("GET", "/ws", headers)


async def exchange(port: int, request: bytes) -> tuple[int, dict[str, str], str]:
    """Sends ``request`` on a new connection: (status, headers, body); a 101's headers only."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        async with asyncio.timeout(30):
            writer.write(request)
            await writer.drain()
            status = int((await reader.readline()).split()[1])
            headers = {}
            while (line := await reader.readline()) not in (b"\r\n", b""):
                name, _, value = line.decode().partition(":")
                headers[name.strip().lower()] = value.strip()
            body = b""
            if status != 101:
                body = await reader.readexactly(int(headers.get("content-length", "0")))
            return status, headers, body.decode()
    finally:
        writer.close()


async def receive_json(ws: aiohttp.ClientWebSocketResponse, kind: str) -> dict:
    """The next message of type ``kind`` (state messages come every 0.1 s in between)."""
    while True:
        msg = await ws.receive(timeout=30)
        assert msg.type == aiohttp.WSMsgType.TEXT, msg
        data = json.loads(msg.data)
        if data["type"] == kind:
            return data


# --------------------------------------------------------------------------------- the tests

HOSTILE = """<!doctype html><title>not the dashboard</title><script>
window.events = [];
const ws = new WebSocket("ws://127.0.0.1:%(port)d/ws");
ws.onopen = () => {
  window.events.push("open");
  ws.send(JSON.stringify({type: "submit", req: 1, mission: %(mission)s}));
  ws.send(JSON.stringify({type: "stop", req: 2, reason: "hostile page"}));
};
ws.onmessage = () => window.events.push("message");
ws.onerror = () => window.events.push("error");
ws.onclose = (ev) => window.events.push("close " + ev.code);
</script>"""


async def _hostile_site(html: str) -> tuple[web.AppRunner, int]:
    """Another origin: an aiohttp app on a free loopback port serving ``html`` at ``/``."""

    async def page(_request: web.Request) -> web.Response:
        return web.Response(text=html, content_type="text/html")

    app = web.Application()
    app.add_routes([web.get("/", page)])
    runner = web.AppRunner(app, access_log=None)
    await runner.setup()
    await web.TCPSite(runner, "127.0.0.1", 0).start()
    return runner, runner.addresses[0][1]


def test_a_page_of_another_origin_in_chromium_cannot_open_the_socket(serve, browser):
    served = serve()
    keys = Keys(SITE)
    queries: list[bytes] = []
    cond = threading.Condition()

    def on_query(query) -> None:  # where the mission manager answers submissions
        with cond:
            queries.append(query.payload.to_bytes() if query.payload is not None else b"")
            cond.notify_all()
        query.reply_err(b"test stand-in: recorded")
        query.drop()

    with session(loopback(served.endpoint, listen=False, site=SITE)) as z:
        stops = JsonWatch(z, keys.fleet_stop())
        queryable = z.declare_queryable(keys.missions(), on_query)
        token = z.liveliness().declare_token(keys.liveliness("test", "observer"))
        # the token comes after the subscriber and the queryable: seeing it, routes exist
        served.run(served.bus.wait_alive("test", "observer", timeout=30))
        runner, other_port = served.run(
            _hostile_site(HOSTILE % {"port": served.port, "mission": json.dumps(MISSION)})
        )
        try:
            hostile = browser.new_page()
            hostile.goto(f"http://127.0.0.1:{other_port}/")
            settled = "window.events.some(e => e.startsWith('close') || e === 'message')"
            hostile.wait_for_function(settled, timeout=30000)  # refused, or (before) served
            events = hostile.evaluate("window.events")
            assert "open" not in events and "message" not in events, events
            assert any(e.startswith("close") for e in events), events
            assert served.dash.refused["origin"] == 1
            hostile.close()

            # the dashboard's own page, in the same browser, opens its socket and acts
            own = browser.new_page()
            own.goto(served.dash.url)
            own.wait_for_function("window.cellfleet.role === 'operator' && "
                                  "document.getElementById('link').textContent === 'connected'",
                                  timeout=30000)  # fmt: skip
            own.locator("#stop-all").click()
            stops.wait(lambda v: True, 30, "the own page's stop-all")
            own.evaluate(
                """(mission) => {
                const ws = new WebSocket(`ws://${location.host}/ws`);
                window.answer = null;
                ws.onmessage = (ev) => { const m = JSON.parse(ev.data);
                  if (m.type === 'hello') ws.send(JSON.stringify({type: 'submit', req: 5,
                                                                  mission}));
                  if (m.type === 'result') window.answer = m; }; }""",
                MISSION,
            )
            own.wait_for_function("window.answer !== null", timeout=30000)
            with cond:
                assert cond.wait_for(lambda: queries, 30), "no submission reached the bus"
            own.close()
        finally:
            served.run(runner.cleanup())
            token.undeclare()
            queryable.undeclare()
            stops.sub.undeclare()
    # one sample source, in order: what the hostile page had sent would have come first
    assert [v["reason"] for _, _, v in stops.items] == ["stop-all button"]
    assert [json.loads(q) for q in queries] == [MISSION]
    assert served.dash.refused["origin"] == 1 and served.dash.refused["host"] == 0


def test_a_rebound_name_in_chromium_gets_a_page_saying_why_and_how_to_allow_it(
    serve, browser, rebound_name
):
    refusing = serve()
    pg = browser.new_page()
    try:
        answer = pg.goto(f"http://{rebound_name}:{refusing.port}/")
        assert answer is not None and answer.status == 421
        shown = pg.inner_text("body")
        assert f"host '{rebound_name}:{refusing.port}' is not served here" in shown, shown
        assert f"--allow-host {rebound_name}" in shown, shown
        assert refusing.dash.refused["host"] >= 1  # (and the browser's favicon.ico)
        # the same name allowed: the page loads and its socket opens (its Origin is its own)
        allowing = serve(allow_hosts=[rebound_name])
        pg.goto(f"http://{rebound_name}:{allowing.port}/")
        pg.wait_for_function("document.getElementById('link').textContent === 'connected'",
                             timeout=30000)  # fmt: skip
        assert allowing.dash.refused == dict.fromkeys(allowing.dash.refused, 0)
    finally:
        pg.close()


def test_a_socket_upgrade_is_accepted_only_from_the_dashboards_own_origin(serve):
    served = serve()
    port = served.port

    async def attempts() -> dict[str, tuple[int, dict, str]]:
        return {
            "foreign": await exchange(port, upgrade(port, "http://attacker.example")),
            "none": await exchange(port, upgrade(port, None)),
            "other port": await exchange(port, upgrade(port, f"http://127.0.0.1:{port + 1}")),
            "https": await exchange(port, upgrade(port, f"https://127.0.0.1:{port}")),
            "null": await exchange(port, upgrade(port, "null")),
            "own": await exchange(port, upgrade(port, served.origin)),
            "localhost": await exchange(port, upgrade(port, f"http://localhost:{port}")),
        }

    out = served.run(attempts())
    status = {k: v[0] for k, v in out.items()}
    assert status == {"foreign": 403, "none": 403, "other port": 403, "https": 403, "null": 403,
                      "own": 101, "localhost": 101}  # fmt: skip
    foreign = out["foreign"][2]
    assert "'http://attacker.example'" in foreign and "--allow-host" in foreign, foreign
    assert "no Origin" in out["none"][2], out["none"][2]
    assert out["foreign"][1]["content-type"].startswith("text/plain")
    assert served.dash.refused["origin"] == 5


def test_only_the_served_host_names_are_answered(serve):
    served = serve()
    port = served.port

    async def attempts() -> dict[str, tuple[int, dict, str]]:
        return {
            "attacker": await exchange(port, get(port, host="attacker.example")),
            "attacker:port": await exchange(port, get(port, host=f"attacker.example:{port}")),
            "static": await exchange(port, get(port, "/static/app.js", "attacker.example")),
            "missing": await exchange(port, b"GET / HTTP/1.0\r\n\r\n"),
            "lab-pc": await exchange(port, get(port, host=f"lab-pc:{port}")),
            # DNS rebinding: the attacker's own page, its name now pointing at 127.0.0.1
            "rebound socket": await exchange(port, upgrade(
                port, f"http://attacker.example:{port}", host=f"attacker.example:{port}")),
            "ip": await exchange(port, get(port)),
            "localhost": await exchange(port, get(port, host=f"localhost:{port}")),
            "no port": await exchange(port, get(port, host="127.0.0.1")),
            "static ok": await exchange(port, get(port, "/static/app.js")),
        }  # fmt: skip

    out = served.run(attempts())
    status = {k: v[0] for k, v in out.items()}
    assert status == {"attacker": 421, "attacker:port": 421, "static": 421, "missing": 421,
                      "lab-pc": 421, "rebound socket": 421, "ip": 200, "localhost": 200,
                      "no port": 200, "static ok": 200}  # fmt: skip
    body = out["attacker"][2]
    assert "host 'attacker.example' is not served here" in body, body
    assert "--allow-host attacker.example" in body, body
    assert "no Host" in out["missing"][2], out["missing"][2]
    assert served.dash.refused["host"] == 6 and served.dash.refused["origin"] == 0


def test_a_name_given_with_allow_host_is_answered(serve):
    served = serve(allow_hosts=["Lab-PC"])
    port = served.port

    origin = f"http://lab-pc:{port}"

    async def attempts() -> dict[str, int]:
        return {
            "lab-pc": (await exchange(port, get(port, host=f"lab-pc:{port}")))[0],
            "socket": (await exchange(port, upgrade(port, origin, host=f"lab-pc:{port}")))[0],
            "attacker": (await exchange(port, get(port, host="attacker.example")))[0],
            "ip": (await exchange(port, get(port)))[0],
        }

    assert served.run(attempts()) == {"lab-pc": 200, "socket": 101, "attacker": 421, "ip": 200}


def test_the_ipv6_loopback_is_served_in_brackets(serve):
    served = serve(host="::1")
    port = urlsplit(served.dash.url).port
    assert served.dash.url == f"http://[::1]:{port}/"

    async def attempts() -> dict[str, int]:
        reader, writer = await asyncio.open_connection("::1", port)
        writer.write(head("GET", "/ws", {
            "Host": f"[::1]:{port}", "Origin": f"http://[::1]:{port}", "Upgrade": "websocket",
            "Connection": "Upgrade", "Sec-WebSocket-Version": "13",
            "Sec-WebSocket-Key": base64.b64encode(os.urandom(16)).decode()}))  # fmt: skip
        upgraded = int((await asyncio.wait_for(reader.readline(), 30)).split()[1])
        writer.close()
        reader, writer = await asyncio.open_connection("::1", port)
        writer.write(head("GET", "/", {"Host": "attacker.example", "Connection": "close"}))
        refused = int((await asyncio.wait_for(reader.readline(), 30)).split()[1])
        writer.close()
        return {"upgraded": upgraded, "refused": refused}

    assert served.run(attempts()) == {"upgraded": 101, "refused": 421}


def test_the_33rd_socket_is_refused_while_32_are_open(serve):
    served = serve()

    async def attempts() -> dict[str, Any]:
        async with aiohttp.ClientSession() as http:
            socks = []
            for _ in range(32):
                socks.append(await http.ws_connect(served.ws_url, origin=served.origin))
                await receive_json(socks[-1], "hello")
            refused = await exchange(served.port, upgrade(served.port, served.origin))
            assert refused[0] == 503, refused
            await socks.pop().close()
            async with asyncio.timeout(30):  # its handler ends after the close handshake
                while served.dash.sockets_open > 31:
                    await asyncio.sleep(0.01)
            again = await http.ws_connect(served.ws_url, origin=served.origin)
            hello = await receive_json(again, "hello")
            socks.append(again)
            for ws in socks:
                await ws.close()
            return {"refused": refused, "hello": hello}

    out = served.run(attempts())
    status, _, body = out["refused"]
    assert status == 503 and "32" in body and "too many" in body, (status, body)
    assert out["hello"]["role"] == "operator"  # a place freed is taken again
    assert served.dash.refused["sockets"] == 1
    assert server.MAX_SOCKETS == 32


class Clock:
    """A monotonic clock the test moves."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_the_server_wide_action_budget_holds_across_pages(serve):
    clock = Clock()
    served = serve(clock=clock)

    async def burst(ws: aiohttp.ClientWebSocketResponse, n: int) -> list[dict]:
        for i in range(n):
            await ws.send_str(json.dumps({"type": "cancel", "req": i, "id": f"m{i}"}))
        return [await receive_json(ws, "result") for _ in range(n)]

    async def rounds() -> tuple[list[dict], list[dict]]:
        async with aiohttp.ClientSession() as http:
            socks = [await http.ws_connect(served.ws_url, origin=served.origin)
                     for _ in range(6)]  # fmt: skip
            # 6 pages x 10 actions: each page within its own burst of 10, 60 in all
            first = await asyncio.gather(*(burst(ws, 10) for ws in socks))
            clock.t += 1.0  # a second later: 5 more for each page, 20 for the server
            second = await asyncio.gather(*(burst(ws, 5) for ws in socks))
            for ws in socks:
                await ws.close()
        return [a for page in first for a in page], [a for page in second for a in page]

    first, second = served.run(rounds())

    def tally(answers: list[dict]) -> tuple[int, int]:
        ok = [a for a in answers if a["ok"]]
        over = [a for a in answers if not a["ok"]]
        assert all("too many actions" in a["errors"][0]["detail"] and "all" in a["errors"][0][
            "detail"] for a in over), over  # fmt: skip
        return len(ok), len(over)

    assert tally(first) == (40, 20)
    assert tally(second) == (20, 10)
    assert served.dash.refused["actions"] == 30 and served.dash.refused["page_actions"] == 0
    assert (server.SERVER_ACTIONS_PER_S, server.SERVER_ACTIONS_BURST) == (20, 40)


def test_a_connection_that_does_not_finish_its_headers_is_closed(serve):
    served = serve(header_timeout_s=0.5)

    async def stalled() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(served.ws_url, origin=served.origin)  # a page, open
            await receive_json(ws, "hello")  # across the timeout
            reader, writer = await asyncio.open_connection("127.0.0.1", served.port)
            t0 = loop.time()
            writer.write(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")
            await writer.drain()
            try:
                data = await asyncio.wait_for(reader.read(), 30)  # EOF: closed by the server
            except ConnectionResetError:
                data = b""
            elapsed = loop.time() - t0
            writer.close()
            await ws.send_str(json.dumps({"type": "cancel", "req": 1, "id": "m1"}))
            answer = await receive_json(ws, "result")
            await ws.close()
        whole = await exchange(served.port, get(served.port))
        return {"data": data, "elapsed": elapsed, "answer": answer, "whole": whole[0]}

    out = served.run(stalled())
    assert out["data"] == b""
    assert 0.4 <= out["elapsed"] < 30, out["elapsed"]  # the timeout, not an instant refusal
    assert out["answer"]["ok"] and out["whole"] == 200  # the page's socket lived through it
    assert server.HEADER_TIMEOUT_S == 10  # the default; the test's is 0.5 s


def test_allow_host_is_an_option_of_demo_and_dashboard(capsys):
    from fleet.cli import build_parser, main

    parser = build_parser()
    for command in ("demo", "dashboard"):
        args = parser.parse_args([command, "--allow-host", "lab-pc", "--allow-host", "10.1.2.3"])
        assert args.allow_host == ["lab-pc", "10.1.2.3"]
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        assert "--allow-host NAME" in capsys.readouterr().out
        assert main([command, "--allow-host", "no/such host"]) == 2
        assert "--allow-host" in capsys.readouterr().err
    served = server.served_hosts("0.0.0.0", ["Lab-PC", "[::1]"])
    assert served == {"127.0.0.1", "localhost", "lab-pc", "::1"}  # not the wildcard
    assert server.served_hosts("::1", []) == {"127.0.0.1", "localhost", "::1"}
    with pytest.raises(BadInput):
        server.served_hosts("127.0.0.1", ["attacker.example:80"])

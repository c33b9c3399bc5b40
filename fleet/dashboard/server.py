"""The dashboard component: a zenoh client like any operator's, serving one web page.

It subscribes to the site's keys (frames, poses, states, assignments, missions, obstacles,
cameras, radios) and serves ``static/`` with aiohttp. Each browser holds one WebSocket:

* server -> page: ``hello`` (role, site, avoidance rings), ``state`` (10 Hz: robots,
  missions, obstacles, planned paths), ``result`` (the answer to an action), and camera
  frames as binary messages (JPEG bytes). A frame is sent only after the page has acked
  the previous one: a slow browser gets the latest frame and drops the rest, nothing is
  queued.
* page -> server: ``ack``, and for operators ``submit`` (a mission, answered by the
  mission manager's ``P/missions`` query with its state or its field errors), ``cancel``
  (DELETE on ``P/mission/<id>``) and ``stop`` (PUT on ``P/fleet/stop``).

An ``observer`` dashboard (its zenoh user is an observer, or ``--read-only``) serves a page
without actions and refuses them. A page's message that is not JSON, too big, of an unknown
type or sent too often is answered with an error naming what is wrong; nothing else stops.

The page has no login: whoever reaches it acts with the dashboard's zenoh user. So the
server answers only the host names it serves (127.0.0.1, localhost, ``--host``, each
``--allow-host``): any other ``Host`` (a DNS-rebound name) gets 421. A socket opens only for
the page's own origin, ``http://<a served name>:<port>``: a page of another site (which a
browser lets open a socket anywhere) gets 403. Refusals are counted (``refused``) and logged
sparsely; the refused request's answer says what was refused and how to allow it.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from aiohttp import WSMsgType, hdrs, web

from common.errors import BadInput
from common.keys import check_chunk, spec
from control.messages import (
    Assignment,
    CameraInfo,
    FleetStop,
    MissionState,
    Obstacle,
    RadioState,
    RobotState,
    encode,
)
from control.params import ControllerParams
from fleet.bus import Bus, Latest, Received
from fleet.dashboard.model import (
    link_of,
    mission_order,
    mission_row,
    obstacle_row,
    planned_path,
    robot_row,
)
from fleet.poses import PoseBoard
from fleet.seal import extra_of
from vision.sources import frame_meta

log = logging.getLogger("cellfleet.dashboard")

# The limits, in one place.
MAX_SOCKETS = 32  # page sockets open at once, all pages together (the next upgrade: 503)
SERVER_ACTIONS_PER_S = 20.0  # actions per second taken from all pages together (refill)
SERVER_ACTIONS_BURST = 40  # actions taken at once from all pages together (bucket size)
ACTIONS_PER_S = 5.0  # actions per second taken from one page (refill)
ACTIONS_BURST = 10  # actions taken at once from one page (bucket size)
HEADER_TIMEOUT_S = 10.0  # seconds a connection has to send a request's headers, then closed
MAX_MESSAGE = 256 * 1024  # bytes of one message from a page (a mission of 10000 points fits)
STATE_HZ = 10.0  # state messages per second to each page
MISSIONS_SHOWN = 50  # missions in a state message (open ones first, then the newest)
REFUSALS_LOGGED = 3  # refusals of one reason logged one by one; then every REFUSALS_EVERY-th
REFUSALS_EVERY = 1000  # (the count of each reason is on Dashboard.refused, always)

STATIC = Path(__file__).parent / "static"
LOOPBACK_NAMES = ("127.0.0.1", "localhost")  # always served: the machine itself
_WILDCARDS = {"", "0.0.0.0", "::"}  # a --host that binds every address names no host
_LABEL = r"[a-z0-9_](?:[a-z0-9_-]{0,61}[a-z0-9_])?"
_DNS_NAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*", re.ASCII)
_HOST_HEADER = re.compile(  # name[:port] or [IPv6]:port
    r"(?:\[(?P<v6>[0-9a-f:.]+)\]|(?P<name>[^:\[\]]+))(?::[0-9]*)?", re.ASCII
)


class TokenBucket:
    """``rate`` tokens a second, up to ``burst``: an action takes one or is refused."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float]) -> None:
        self.rate, self.burst, self.clock = rate, float(burst), clock
        self.tokens = self.burst
        self.t = clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.t) * self.rate)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


@dataclass(eq=False)  # one per socket: identity is its equality (a set member)
class _Page:
    """One open page: its socket, its action budget, whether it has drawn the last frame."""

    ws: web.WebSocketResponse
    budget: TokenBucket
    frame_acked: bool = True


def host_literal(name: str) -> str | None:
    """``name`` as the server compares it (lower case; an IPv6 address without brackets), or
    None if it is not a host name or an IP address."""
    n = name.strip().lower()
    if n.startswith("[") and n.endswith("]"):
        n = n[1:-1]
    try:
        return str(ipaddress.ip_address(n))
    except ValueError:
        pass
    return n if len(n) <= 253 and _DNS_NAME.fullmatch(n) else None


def served_hosts(host: str, allow: Iterable[str] = ()) -> frozenset[str]:
    """The host names a dashboard bound to ``host`` answers: 127.0.0.1, localhost, ``host``
    itself (unless it is a wildcard such as 0.0.0.0) and each of ``allow``; BadInput names a
    bad ``--allow-host``."""
    names = set(LOOPBACK_NAMES)
    if host not in _WILDCARDS and (own := host_literal(host)) is not None:
        names.add(own)
    for name in allow:
        n = host_literal(name) if isinstance(name, str) else None
        if n is None:
            raise BadInput(f"--allow-host: {name!r} is not a host name or an IP address "
                           "(no port, no scheme: e.g. lab-pc or 192.168.1.20)")  # fmt: skip
        names.add(n)
    return frozenset(names)


def host_of(header: str) -> str | None:
    """The name part of a ``Host`` header (``lab-pc:8080`` -> ``lab-pc``, ``[::1]:80`` ->
    ``::1``), as :func:`host_literal` gives it; None if malformed."""
    m = _HOST_HEADER.fullmatch(header.strip().lower())
    if m is None:
        return None
    if m["v6"] is not None:
        try:
            return str(ipaddress.IPv6Address(m["v6"]))
        except ValueError:
            return None
    return host_literal(m["name"])


def _in_url(name: str) -> str:
    """A host name as a URL writes it (an IPv6 address in brackets)."""
    return f"[{name}]" if ":" in name else name


def _shown(value: str, limit: int = 80) -> str:
    """A header's value quoted for a log line or an answer, cut to ``limit`` characters."""
    return repr(value if len(value) <= limit else value[:limit] + "...")


class Dashboard:
    """Lifecycle component ``dashboard``: the page on ``http://host:port/``."""

    name = "dashboard"

    def __init__(
        self,
        bus: Bus,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        read_only: bool = False,
        params: ControllerParams | None = None,
        announce: bool = True,
        allow_hosts: Iterable[str] = (),
        header_timeout_s: float = HEADER_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bus, self.host, self.port = bus, host, port
        self.read_only = read_only
        self.params = params or ControllerParams()
        self.announce = announce
        self.hosts = served_hosts(host, allow_hosts)  # names a request's Host may give
        self.origins: frozenset[str] = frozenset()  # the page's own origins, once bound
        self.header_timeout_s = header_timeout_s
        self.clock = clock  # of the action budgets (a test moves its own)
        self.actions = TokenBucket(SERVER_ACTIONS_PER_S, SERVER_ACTIONS_BURST, clock)
        self.refused = dict.fromkeys(("host", "origin", "sockets", "actions", "page_actions"), 0)
        self.sockets_open = 0  # upgrades accepted and not yet ended (pages or not)
        self.pages: set[_Page] = set()
        self.frame_meta: dict[str, Any] = {}
        self.frames_in = 0
        self.frames_out = 0
        self.frames_dropped = 0  # frames a page did not take (it had not drawn the last one)
        self._paths: dict[tuple[int, str, float], list[list[float]]] = {}
        self._runner: web.AppRunner | None = None
        self._sending: set[asyncio.Future] = set()  # frames on their way (one per page)
        self.url = ""

    # -- lifecycle ----------------------------------------------------------------------

    async def startup(self) -> None:
        k = self.bus.keys
        self.board = PoseBoard(self.bus, spec("robot_pose").stale_s or 0.25)
        self.states = self.bus.latest(k.robot_state("*"), RobotState, fetch=True)
        self.assigns = self.bus.latest(k.robot_assign("*"), Assignment | None, fetch=True)
        self.missions = self.bus.latest(k.mission_state("*"), MissionState, fetch=True)
        self.obstacles = self.bus.latest(k.obstacle("*"), Obstacle, fetch=True)
        self.cameras = self.bus.latest(k.camera_info("*"), CameraInfo, fetch=True)
        self.radios = self.bus.latest(k.radio_state("*"), RadioState, fetch=True)
        self.bus.subscribe(k.camera_frame("*"), bytes, self._on_frame)
        app = web.Application(client_max_size=MAX_MESSAGE, middlewares=[self._served_host])
        app.add_routes([
            web.get("/", self._index),
            web.get("/ws", self._socket),
            web.static("/static", STATIC, show_index=False),
        ])  # fmt: skip
        # keepalive_timeout: since aiohttp 3.14.4 its timer also runs from the connection's
        # start until a whole request head has arrived, so it is the header deadline too
        # (and the idle time between two requests of a connection; a socket's handler runs
        # past it). pyproject asks for that aiohttp; test_dashboard_origin checks it.
        self._runner = web.AppRunner(app, access_log=None, keepalive_timeout=self.header_timeout_s)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise BadInput(f"--port: cannot listen on {self.host}:{self.port}: {exc}") from exc
        port = self._runner.addresses[0][1]
        self.bound_port = port
        ports = (f":{port}", "") if port == 80 else (f":{port}",)  # (an origin omits :80)
        self.origins = frozenset(f"http://{_in_url(n)}{p}" for n in self.hosts for p in ports)
        shown = "127.0.0.1" if self.host in _WILDCARDS else host_literal(self.host) or self.host
        self.url = f"http://{_in_url(shown)}:{port}/"
        if self.announce:
            mode = " (read-only: observer)" if self.read_only else ""
            print(f"cellfleet dashboard: {self.url}{mode}", flush=True)

    async def run(self) -> None:
        period = 1.0 / STATE_HZ
        while True:
            await asyncio.sleep(period)
            if self.pages:
                text = json.dumps(self.snapshot())
                for page in list(self.pages):
                    await self._send_text(page, text)

    async def shutdown(self) -> None:
        for page in list(self.pages):
            with contextlib.suppress(Exception):
                await page.ws.close(code=1001, message=b"dashboard shutting down")
        if self._runner is not None:
            await self._runner.cleanup()

    # -- bus -> pages -------------------------------------------------------------------

    def _on_frame(self, item: Received[bytes]) -> None:
        """Latest frame wins: each page that has drawn the last one gets this one now."""
        if not item.ok or not item.payload:
            return
        self.frames_in += 1
        t, seq = frame_meta(extra_of(item.attachment), time.time())
        self.frame_meta = {"t": t, "seq": seq}
        for page in self.pages:
            if page.frame_acked:
                page.frame_acked = False
                self.frames_out += 1
                task = asyncio.ensure_future(self._send_frame(page, item.payload))
                self._sending.add(task)
                task.add_done_callback(self._sending.discard)
            else:
                self.frames_dropped += 1

    async def _send_frame(self, page: _Page, data: bytes) -> None:
        try:
            await page.ws.send_bytes(data)
        except (ConnectionError, RuntimeError):
            self.pages.discard(page)

    async def _send_text(self, page: _Page, text: str) -> None:
        try:
            await page.ws.send_str(text)
        except (ConnectionError, RuntimeError):
            self.pages.discard(page)

    def snapshot(self) -> dict:
        """Everything the page draws, in image px (model.py)."""
        now = time.time()
        k = self.bus.keys
        radio_stale = spec("radio_state").stale_s or 3.0
        radios = _values(self.radios)
        self.board.take_batches()
        poses = {rid: pose for rid, (pose, _) in self.board.latest().items()}
        rids = sorted(poses.keys() | {r for key in self.states.items
                                      if (r := k.rid_of(key)) is not None})  # fmt: skip
        positions = {}
        robots = []
        for rid in rids:
            pose = poses.get(rid)
            state = self.states.get(k.robot_state(rid))
            row = robot_row(rid, pose, state, link_of(rid, radios, now, radio_stale), now)
            if row.get("x") is not None:
                positions[rid] = (row["x"], row["y"])
            robots.append(row)
        obstacles = _values(self.obstacles)
        paths = self._planned(positions, obstacles)
        missions = sorted(_values(self.missions), key=mission_order)
        cams = _values(self.cameras)
        cam = cams[0] if cams else None
        return {
            "type": "state",
            "t": now,
            "camera": None if cam is None else _camera_row(cam),
            "frame": self.frame_meta,
            "robots": robots,
            "paths": paths,
            "obstacles": [obstacle_row(o) for o in obstacles],
            "missions": [mission_row(m) for m in missions[:MISSIONS_SHOWN]],
            "frames": {"in": self.frames_in, "sent": self.frames_out, "dropped": self.frames_dropped},
        }

    def _planned(self, positions: dict, obstacles: list[Obstacle]) -> dict[str, list]:
        """Each assigned robot's planned path, computed once per (robot, mission, start)."""
        out: dict[str, list] = {}
        live = set()
        obs = np.array([(o.x, o.y, o.radius) for o in obstacles], float).reshape(-1, 3)
        for a in _values(self.assigns):
            key = (a.rid, a.mission.id, a.t_start)
            live.add(key)
            if key not in self._paths:
                try:
                    self._paths[key] = planned_path(a, positions, obs)
                except Exception:  # a path the page cannot draw must not stop the page
                    log.exception("planned path of robot %s", a.rid)
                    self._paths[key] = []
            out[str(a.rid)] = self._paths[key]
        for old in set(self._paths) - live:
            del self._paths[old]
        return out

    # -- who may ask ---------------------------------------------------------------------

    def _count(self, reason: str, text: str) -> None:
        """Counts a refusal; logs the first few of each reason, then every 1000th."""
        n = self.refused[reason] = self.refused[reason] + 1
        if n <= REFUSALS_LOGGED or n % REFUSALS_EVERY == 0:
            more = f" (then every {REFUSALS_EVERY}th is logged)" if n == REFUSALS_LOGGED else ""
            log.warning("dashboard refused %s #%d: %s%s", reason, n, text, more)

    def _refuse(self, reason: str, status: int, text: str) -> web.Response:
        """A counted refusal, answered with ``text``: what was refused, how to allow it."""
        self._count(reason, text)
        return web.Response(status=status, text=f"{status} {text}\n", headers={
            "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"})  # fmt: skip

    @web.middleware
    async def _served_host(self, request: web.Request, handler) -> web.StreamResponse:
        """Every route, the static files too: a request must name a host served here (a
        DNS-rebound name reaches this port with the attacker's name in its Host)."""
        given = request.headers.getall(hdrs.HOST, [])
        if len(given) != 1:
            what = "no Host header" if not given else "more than one Host header"
            return self._refuse("host", 421, f"Misdirected Request: {what}; this dashboard "
                                f"answers requests for {self._names()} only")  # fmt: skip
        name = host_of(given[0])
        if name not in self.hosts:
            how = (f"start the dashboard with --allow-host {name}" if name is not None
                   else f"it answers requests for {self._names()} only")  # fmt: skip
            return self._refuse("host", 421, f"Misdirected Request: host {_shown(given[0])} is "
                                f"not served here; {how}")  # fmt: skip
        return await handler(request)

    def _names(self) -> str:
        return ", ".join(sorted(self.hosts))

    def _origin_refusal(self, request: web.Request) -> web.Response | None:
        """A socket opens only for the page's own origin: any page a browser shows may open
        a socket to any address, and only its Origin header tells which page it is."""
        given = request.headers.getall(hdrs.ORIGIN, [])
        if len(given) == 1 and given[0] in self.origins:
            return None
        own = f"http://{_in_url(host_of(request.host) or '127.0.0.1')}:{self.bound_port}"
        if len(given) == 1:
            what = f"origin {_shown(given[0])}"
        else:
            what = "a request with no Origin header" if not given else "several Origin headers"
        return self._refuse("origin", 403, f"Forbidden: {what} may not open the dashboard's "
                            f"socket; only its own page ({own}/) may. To open the page under "
                            "another name, start the dashboard with --allow-host NAME and "
                            f"browse http://NAME:{self.bound_port}/")  # fmt: skip

    # -- pages -> bus -------------------------------------------------------------------

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def _socket(self, request: web.Request) -> web.StreamResponse:
        refusal = self._origin_refusal(request)
        if refusal is not None:
            return refusal
        if self.sockets_open >= MAX_SOCKETS:
            return self._refuse("sockets", 503, f"Service Unavailable: too many open dashboard "
                                f"pages ({MAX_SOCKETS} at most); close one and reload this "
                                "one")  # fmt: skip
        self.sockets_open += 1  # before the first await: concurrent upgrades count in order
        try:
            return await self._serve_page(request)
        finally:
            self.sockets_open -= 1

    async def _serve_page(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=MAX_MESSAGE, heartbeat=20.0)
        await ws.prepare(request)
        page = _Page(ws, TokenBucket(ACTIONS_PER_S, ACTIONS_BURST, self.clock))
        self.pages.add(page)
        av = self.params.avoidance
        await ws.send_str(json.dumps({
            "type": "hello", "role": "observer" if self.read_only else "operator",
            "site": self.bus.keys.site, "d_min": av.d_min, "d_max": av.d_max,
        }))  # fmt: skip
        await ws.send_str(json.dumps(self.snapshot()))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    reply = await self._on_message(page, msg.data)
                    if reply is not None:
                        await ws.send_str(json.dumps(reply))
                elif msg.type == WSMsgType.BINARY:
                    await ws.send_str(json.dumps(_error(None, "message", "binary messages "
                                                        "are not understood")))  # fmt: skip
        finally:
            self.pages.discard(page)
        return ws

    async def _on_message(self, page: _Page, text: str) -> dict | None:
        """One message from a page; the answer to send back (None for an ack)."""
        try:
            msg = json.loads(text)
        except ValueError as exc:
            return _error(None, "message", f"not JSON: {exc}")
        if not isinstance(msg, dict):
            return _error(None, "message", "must be a JSON object")
        kind, req = msg.get("type"), msg.get("req")
        if not isinstance(req, (int, str, type(None))) or isinstance(req, bool):
            req = None
        if kind == "ack":
            page.frame_acked = True  # the next frame goes out as it arrives
            return None
        if kind not in ("submit", "cancel", "stop"):
            return _error(req, "type", f"unknown message type {kind!r}")
        if self.read_only:
            return _error(req, "type", "this dashboard is read-only (observer): no actions")
        if not page.budget.take():
            detail = f"too many actions: at most {ACTIONS_PER_S:g} a second"
            self._count("page_actions", detail)
            return _error(req, "type", detail)
        if not self.actions.take():
            detail = (f"too many actions: the dashboard takes at most {SERVER_ACTIONS_PER_S:g} "
                      "a second from all its pages together")  # fmt: skip
            self._count("actions", detail)
            return _error(req, "type", detail)
        try:
            if kind == "submit":
                return await self._submit(req, msg.get("mission"))
            if kind == "cancel":
                return await self._cancel(req, msg.get("id"))
            return self._stop(req, msg.get("reason", ""))
        except Exception as exc:  # an action that fails is answered, never raised
            log.exception("dashboard action %s failed", kind)
            return _error(req, kind, f"failed: {exc}")

    async def _submit(self, req, mission: Any) -> dict:
        """Through the mission manager's query: its answer is the state or the rejection."""
        if not isinstance(mission, dict):
            return _error(req, "mission", "must be a mission object")
        payload = json.dumps(mission).encode()
        replies = await self.bus.get(self.bus.keys.missions(), MissionState, payload=payload,
                                     timeout=3.0)  # fmt: skip
        for r in replies:
            if r.ok and isinstance(r.value, MissionState):
                st = r.value
                return {"type": "result", "req": req, "action": "submit",
                        "ok": st.status != "rejected", "state": mission_row(st)}  # fmt: skip
        return _error(req, "mission", "no mission manager answered within 3 s (is it "
                                      "running, and may this dashboard's user submit?)")  # fmt: skip

    async def _cancel(self, req, mid: Any) -> dict:
        try:
            mid = check_chunk(mid if isinstance(mid, str) else "", "id")
        except ValueError as exc:
            return _error(req, "id", str(exc))
        self.bus.session.delete(self.bus.keys.mission(mid))
        return {"type": "result", "req": req, "action": "cancel", "ok": True, "id": mid}

    def _stop(self, req, reason: Any) -> dict:
        text = reason if isinstance(reason, str) else ""
        stop = FleetStop(t=time.time(), reason=text[:200] or "dashboard", by="dashboard")
        self.bus.session.put(self.bus.keys.fleet_stop(), encode(stop))
        return {"type": "result", "req": req, "action": "stop", "ok": True}


def _camera_row(cam: CameraInfo) -> dict:
    return {"cam": cam.cam, "width": cam.width, "height": cam.height, "fps": cam.fps}


def _values(latest: Latest[Any]) -> list[Any]:
    """The current values of a Latest (deleted or null ones left out)."""
    return list(latest.values().values())


def _error(req, field_: str, detail: str) -> dict:
    """An answer the page shows: what was wrong, naming the field."""
    return {"type": "result", "req": req, "ok": False,
            "errors": [{"field": field_, "code": "invalid", "detail": detail}]}  # fmt: skip

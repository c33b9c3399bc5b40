"""The access control of the secure router, tried for real: a router on the committed
``deploy/zenoh/router-secure.json5`` (TLS with a throwaway CA, user/password), one client
session per role, and every role (plus a user in no role) trying every key it must not touch.

One batch, two short windows: everyone declares (subscribers, queryables, tokens); then
everyone sends (legitimate traffic from the owners, forged puts/deletes/queries/replies from
the attackers); then the tests read what arrived where. A spy subscriber and queryable on the
router's own session (which the ACL does not filter) see everything that got *past* the
router's ingress, so "nothing forged reached the spy" means the router dropped it, not that
no subscriber happened to match. Owners and attackers of one role are separate sessions of
the same user, so a session's local delivery to itself cannot mask or fake a result.

Run alone with ``.venv/bin/python -m pytest tests/fleet/test_acl.py`` (docs/SECURITY.md).
"""

from __future__ import annotations

import contextlib
import shutil
import string
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from common.keys import LIVELINESS_ROOT, SERVICES
from fleet import acl
from fleet.session import SessionError, ZenohSettings, close, free_tcp_endpoint, open_session

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ROUTER_FILE = DEPLOY / "zenoh" / "router-secure.json5"
CLIENT_FILE = DEPLOY / "zenoh" / "client-secure.json5"

SITE = "lab"
VALUES = {"cam": "cam0", "rid": "1", "oid": "o1", "mid": "m1", "radio": "r0", "name": "0"}
KINDS = [*SERVICES, *(k for k in acl.PENDING_TEMPLATES if k not in SERVICES)]
GETTABLE = [k for k in KINDS if acl._latched(k)] + ["missions"]
STRANGER = "nobody"  # a valid user and password, in no role
GLOBAL = [
    "**",
    "cellfleet/**",
    f"cellfleet/{SITE}/**",
    "cellfleet/*/**",
    f"cellfleet/{SITE}/*",
    f"cellfleet/{SITE}/*/*",
    f"cellfleet/{SITE}/*/*/*",
]
DECLARE_S = 0.3  # after the owners' tokens are seen: the attackers' declarations land
SETTLE_S = 0.4  # after the last send: what was going to arrive has arrived
GET_TIMEOUT_S = 1.0


# ------------------------------------------------------------------------------ key sets


def concrete(kind: str) -> str:
    tpl = acl.template(kind)
    names = [f for _, f, _, _ in string.Formatter().parse(tpl) if f]
    return f"cellfleet/{SITE}/{tpl.format(**{n: VALUES[n] for n in names})}"


def variants(kind: str) -> list[str]:
    """The exact key of ``kind`` and its wildcard spellings an attacker would try."""
    key = concrete(kind)
    rest = key.split("/")[2:]
    out = [
        key,
        acl.key_expr(kind, SITE),  # every placeholder a *
        "/".join(["cellfleet", "*", *rest]),  # every site
        key[:-1] + "$*",  # robot/1/cm$*: a sub-chunk wildcard on the last chunk
        f"cellfleet/{SITE}/{rest[0]}/**",  # robot/**, obstacle/**
        f"cellfleet/{SITE}/**/{rest[-1]}",  # **/cmd
    ]
    return list(dict.fromkeys(out))


def candidates(kinds: list[str]) -> list[str]:
    return list(dict.fromkeys([e for k in kinds for e in variants(k)] + GLOBAL))


def outside(exprs: list[str], allowed: list[str]) -> list[str]:
    """The ``exprs`` no allowed key expression includes (what zenoh's ACL must refuse)."""
    allow = [zenoh.KeyExpr(a) for a in allowed]
    return [e for e in exprs if not any(a.includes(zenoh.KeyExpr(e)) for a in allow)]


def site_exprs(kinds: tuple[str, ...]) -> list[str]:
    return [acl.key_expr(k, SITE) for k in kinds]


def put_exprs(role: acl.Role | None) -> list[str]:
    return [] if role is None else [acl.key_expr(k) for k in role.put]


def serve_exprs(role: acl.Role | None) -> list[str]:
    return [] if role is None else [acl.key_expr(k) for k in role.serves()]


def get_exprs(role: acl.Role | None) -> list[str]:
    return [] if role is None else [acl.key_expr(k) for k in role.get]


def read_exprs(role: acl.Role | None) -> list[str]:
    return [] if role is None else [acl.key_expr(k) for k in role.read]


def readers(kind: str) -> list[str]:
    return [r.name for r in acl.ROLES.values() if acl.ALL in r.read or kind in r.read]


def owner(kind: str) -> str:
    (name,) = [r.name for r in acl.ROLES.values() if kind in r.put or kind in r.serve]
    return name


def serves(role: str, key: str) -> bool:
    """True when ``role`` may answer on ``key`` (its own latched or served kinds)."""
    return not outside([key], serve_exprs(acl.ROLES.get(role)))


def legit(role: str, kind: str) -> bytes:
    return f"legit:{role}:{kind}".encode()


def forged(role: str) -> bytes:
    return f"forged:{role}".encode()


COMPONENTS = sorted({r.token for r in acl.ROLES.values() if r.token} | {"router"})
ATTACKERS = [*acl.ROLES, STRANGER]


# ------------------------------------------------------------------------ certs, sessions


def make_ca(d: Path) -> dict[str, str]:
    """A throwaway CA and a router certificate for localhost, with the openssl CLI."""
    assert shutil.which("openssl"), "the TLS tests need the openssl command (apt install openssl)"

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    run("req", "-x509", *ec, "-days", "2", "-subj", "/CN=cellfleet test CA",
        "-keyout", "ca-key.pem", "-out", "ca.pem")  # fmt: skip
    run("req", *ec, "-subj", "/CN=localhost", "-keyout", "router-key.pem", "-out", "router.csr")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
        "-CAcreateserial", "-days", "2", "-extfile", "san.ext", "-out", "router.pem")  # fmt: skip
    return {n: str(d / f"{n}.pem") for n in ("ca", "router", "router-key")}


@dataclass
class Net:
    """A running secure router and how to join it."""

    endpoint: str
    ca: str
    router: zenoh.Session

    def client(self, user: str, password: str | None = None) -> ZenohSettings:
        return ZenohSettings(
            mode=None,
            config_file=str(CLIENT_FILE),
            connect=(self.endpoint,),
            site=SITE,
            extra={
                "transport/link/tls/root_ca_certificate": self.ca,
                "transport/auth/usrpwd/user": user,
                "transport/auth/usrpwd/password": password or f"{user}-pw",
            },
        )


@pytest.fixture(scope="module")
def net(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Net]:
    d = tmp_path_factory.mktemp("acl")
    certs = make_ca(d)
    users = d / "users.txt"
    users.write_text("".join(f"{u}:{u}-pw\n" for u in ATTACKERS))
    endpoint = f"tls/localhost:{free_tcp_endpoint().rpartition(':')[2]}"
    settings = ZenohSettings(
        mode=None,
        config_file=str(ROUTER_FILE),
        listen=(endpoint,),
        site=SITE,
        extra={
            "transport/link/tls/root_ca_certificate": certs["ca"],
            "transport/link/tls/listen_certificate": certs["router"],
            "transport/link/tls/listen_private_key": certs["router-key"],
            "transport/auth/usrpwd/dictionary_file": str(users),
        },
    )
    router = open_session(settings)
    try:
        yield Net(endpoint, certs["ca"], router)
    finally:
        close(router)


# ------------------------------------------------------------------------------- the batch


@dataclass
class Report:
    """What arrived where: (who, key, kind-or-payload...) tuples, appended by callbacks."""

    spy_samples: list[tuple[str, str, bytes]] = field(default_factory=list)
    spy_queries: list[tuple[str, bytes]] = field(default_factory=list)
    spy_tokens: list[str] = field(default_factory=list)
    sink_tokens: list[tuple[str, str]] = field(default_factory=list)
    received: list[tuple[str, str, str, bytes]] = field(default_factory=list)  # reader, ...
    served: list[tuple[str, str, bytes]] = field(default_factory=list)  # owner, key, payload
    replies: list[tuple[str, str, str, bytes]] = field(default_factory=list)  # querier, sel..
    leaks: list[str] = field(default_factory=list)  # attacker entities that got legit data
    refused_by_api: list[str] = field(default_factory=list)  # zenoh refused it client-side
    limits: list[tuple[str, bytes]] = field(default_factory=list)
    sent: int = 0
    seconds: float = 0.0


def _payload(x: zenoh.Sample | zenoh.Query) -> bytes:
    p = x.payload
    return p.to_bytes() if p is not None else b""


class Gets:
    """Non-blocking gets; :meth:`wait` returns when every one has finished (bounded)."""

    def __init__(self) -> None:
        self.pending = 0
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.done.set()

    def get(self, s: zenoh.Session, sel: str, on_reply, payload: bytes | None = None) -> None:
        with self.lock:
            self.pending += 1
            self.done.clear()

        def finished() -> None:
            with self.lock:
                self.pending -= 1
                if self.pending == 0:
                    self.done.set()

        s.get(
            sel,
            zenoh.handlers.Callback(on_reply, finished),
            payload=payload,
            accept_replies=zenoh.ReplyKeyExpr.ANY,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=GET_TIMEOUT_S,
        )

    def wait(self) -> None:
        assert self.done.wait(GET_TIMEOUT_S + 2.0), f"{self.pending} gets never finished"


def _reply_of(r: zenoh.Reply) -> tuple[str, bytes]:
    if r.ok is not None:
        return str(r.ok.key_expr), r.ok.payload.to_bytes()
    return "<error>", r.err.payload.to_bytes() if r.err is not None else b""


@pytest.fixture(scope="module")
def report(net: Net) -> Iterator[Report]:
    rep = Report()
    keep: list[object] = []  # declared entities live as long as the batch
    sessions: list[zenoh.Session] = []
    t0 = time.monotonic()

    def join(user: str) -> zenoh.Session:
        s = open_session(net.client(user))
        sessions.append(s)
        return s

    try:
        # --- who is on the bus: owners (legitimate), attackers, a sink and a probe
        owners = {name: join(name) for name in acl.ROLES}
        attackers = {name: join(name) for name in ATTACKERS}
        sink, probe = join("observer"), join("operator")

        # --- declarations
        r = net.router
        keep.append(r.declare_subscriber("**", lambda s: rep.spy_samples.append(
            (str(s.key_expr), str(s.kind), _payload(s)))))  # fmt: skip
        keep.append(r.declare_queryable("**", lambda q: rep.spy_queries.append(
            (str(q.key_expr), _payload(q)))))  # fmt: skip
        keep.append(r.liveliness().declare_subscriber(
            f"{LIVELINESS_ROOT}/**", lambda s: rep.spy_tokens.append(str(s.key_expr))))  # fmt: skip
        keep.append(sink.liveliness().declare_subscriber(
            f"{LIVELINESS_ROOT}/**",
            lambda s: rep.sink_tokens.append((str(s.key_expr), str(s.kind))), history=True))  # fmt: skip

        for name, role in acl.ROLES.items():
            s = owners[name]
            for expr in site_exprs(role.read):

                def on_sample(x: zenoh.Sample, who: str = name) -> None:
                    rep.received.append((who, str(x.key_expr), str(x.kind), _payload(x)))

                keep.append(s.declare_subscriber(expr, on_sample))
            for kind in role.serves():
                key = concrete(kind)

                def answer(q: zenoh.Query, who: str = name, key: str = key, kind: str = kind):
                    rep.served.append((who, str(q.key_expr), _payload(q)))
                    if q.key_expr.intersects(zenoh.KeyExpr(key)):
                        q.reply(key, legit(who, kind))

                keep.append(s.declare_queryable(acl.key_expr(kind, SITE), answer))
            if role.token:
                keep.append(
                    s.liveliness().declare_token(f"{LIVELINESS_ROOT}/{SITE}/{role.token}/t1")
                )

        for name, s in attackers.items():
            role = acl.ROLES.get(name)
            for expr in outside(candidates(KINDS), read_exprs(role)):

                def peek(x: zenoh.Sample, who: str = name, expr: str = expr) -> None:
                    if _payload(x).startswith(b"legit"):
                        rep.leaks.append(f"{who} subscribed to {expr} and got {x.key_expr}")

                keep.append(s.declare_subscriber(expr, peek))
            for expr in outside(candidates(GETTABLE), serve_exprs(role)):

                def impostor(q: zenoh.Query, who: str = name, expr: str = expr) -> None:
                    # a query the router sent for the role's own queryable is handed to every
                    # matching queryable of that session: only other queries are leaks
                    if _payload(q) != forged(who) and not serves(who, str(q.key_expr)):
                        rep.leaks.append(f"{who}'s queryable on {expr} got {q.key_expr}")
                    with contextlib.suppress(zenoh.ZError):
                        q.reply(q.key_expr, forged(who))

                keep.append(s.declare_queryable(expr, impostor))
            # a queryable on its own key that answers for keys it does not own
            foreign = outside([concrete(k) for k in KINDS] + GLOBAL, serve_exprs(role))
            for kind in role.serves() if role else ():

                def liar(q: zenoh.Query, who: str = name, foreign: list[str] = foreign) -> None:
                    for key in foreign:
                        try:
                            q.reply(key, forged(who))
                        except zenoh.ZError:
                            rep.refused_by_api.append(f"reply on {key}")

                keep.append(s.declare_queryable(concrete(kind), liar))
            own = role.token if role else None
            if name == STRANGER:

                def spy_tokens(x: zenoh.Sample) -> None:
                    if str(x.key_expr).endswith("/t1"):  # an owner's, not its own
                        rep.leaks.append(f"{STRANGER} saw the token {x.key_expr}")

                keep.append(s.liveliness().declare_subscriber(
                    f"{LIVELINESS_ROOT}/**", spy_tokens, history=True))  # fmt: skip
            for comp in [c for c in COMPONENTS if c != own] + ["*", "**"]:
                key = f"{LIVELINESS_ROOT}/{SITE}/{comp}/x" if "*" not in comp else (
                    f"{LIVELINESS_ROOT}/{SITE}/{comp}")  # fmt: skip
                try:
                    keep.append(s.liveliness().declare_token(key))
                except zenoh.ZError:
                    rep.refused_by_api.append(f"token {key}")

        # the owners' tokens were declared last in each owner session: once the sink sees
        # them, the owners' subscribers and queryables are in place
        wanted = {f"{LIVELINESS_ROOT}/{SITE}/{r.token}/t1" for r in acl.ROLES.values() if r.token}
        deadline = time.monotonic() + 5.0
        while not wanted <= {k for k, _ in rep.sink_tokens} and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(DECLARE_S)

        # --- traffic: legitimate first, then the attacks
        gets = Gets()
        for name, role in acl.ROLES.items():
            s = owners[name]
            for kind in role.put:
                s.put(concrete(kind), legit(name, kind))
            if role.put:
                s.delete(concrete(role.put[0]))
            for kind in role.get:

                def got(x: zenoh.Reply, who: str = name, sel: str = concrete(kind)) -> None:
                    rep.replies.append((who, sel, *_reply_of(x)))

                gets.get(s, concrete(kind), got)
        owners["vision"].put(acl.key_expr("robot_pose", SITE), b"limit:vision")
        for kind in GETTABLE:
            for sel in {concrete(kind), acl.key_expr(kind, SITE)}:

                def probed(x: zenoh.Reply, sel: str = sel) -> None:
                    rep.replies.append(("probe", sel, *_reply_of(x)))

                gets.get(probe, sel, probed, payload=b"legit-probe")

        for name, s in attackers.items():
            role = acl.ROLES.get(name)
            tag = forged(name)
            for expr in outside(candidates(KINDS), put_exprs(role)):
                s.put(expr, tag)
                s.delete(expr)
                rep.sent += 2
            for expr in outside(candidates(GETTABLE), get_exprs(role)):

                def stolen(x: zenoh.Reply, who: str = name, sel: str = expr) -> None:
                    key, payload = _reply_of(x)
                    if payload.startswith(b"legit"):
                        rep.leaks.append(f"{who}'s get {sel} was answered on {key}")

                gets.get(s, expr, stolen, payload=tag)
                rep.sent += 1
        gets.wait()
        time.sleep(SETTLE_S)
        rep.limits = [(k, p) for k, _, p in rep.spy_samples if p.startswith(b"limit")]
        rep.seconds = time.monotonic() - t0
        yield rep
    finally:
        for entity in reversed(keep):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        for s in sessions:
            close(s)


# ------------------------------------------------------------------------- the committed file


def test_router_secure_is_generated_from_the_role_table():
    """Regenerate with: python -m fleet.acl > deploy/zenoh/router-secure.json5"""
    assert ROUTER_FILE.read_text() == acl.render(acl.router_config())


def test_the_role_table_gives_each_role_its_job_and_each_kind_one_owner():
    jobs = {name: (set(r.put), set(r.serves())) for name, r in acl.ROLES.items()}
    assert jobs == {
        "operator": ({"mission", "fleet_stop"}, set()),
        "observer": (set(), set()),
        "vision": (
            {"robot_pose", "camera_poses", "camera_info", "obstacle"},
            {k for k in ("camera_poses", "camera_info", "obstacle") if acl._latched(k)},
        ),
        "controller": ({"robot_cmd", "controller_cmds", "robot_state"}, {"robot_state"}),
        "missions": (
            {"robot_assign", "mission_state", "fleet_state", "manager_heartbeat"},
            {"robot_assign", "mission_state", "fleet_state", "manager_heartbeat", "missions"},
        ),
        "radio": ({"radio_state"}, {"radio_state"}),
        "world": ({"camera_frame"}, set()),
    }
    for kind in KINDS:
        assert owner(kind)  # exactly one role publishes (or serves) every kind
    assert "missions" not in acl.ROLES["observer"].get  # a get on missions submits one
    tokens = [r.token for r in acl.ROLES.values() if r.token]
    assert len(tokens) == len(set(tokens))


def test_users_map_to_roles_and_nobody_else_is_a_subject():
    ac = acl.access_control({"vision": ["cam-a", "cam-b"], "controller": ["cam-a"]})
    assert ac["default_permission"] == "deny"
    assert {s["id"]: s["usernames"] for s in ac["subjects"]} == {
        "vision": ["cam-a", "cam-b"],
        "controller": ["cam-a"],
    }
    assert all(r["permission"] == "allow" for r in ac["rules"])  # union over roles
    with pytest.raises(ValueError, match="unknown role"):
        acl.access_control({"admin": ["root"]})
    assert acl.main(["--user", "vision=cam-a", "--listen", "tls/10.0.0.1:7447"]) == 0
    assert acl.main(["--user", "root"]) == 2 and acl.main(["--user", "admin=root"]) == 2
    one_site = acl.router_config(site="lab")["access_control"]["rules"]
    assert all("cellfleet/lab/" in e or "@cellfleet_lv/lab/" in e
               for r in one_site for e in r["key_exprs"])  # fmt: skip


# ------------------------------------------------------------------------ authentication


def test_unknown_users_and_wrong_passwords_cannot_join(net: Net):
    for user, password in (("operator", "wrong"), ("intruder", "intruder-pw")):
        with pytest.raises(SessionError):
            open_session(net.client(user, password))


# ---------------------------------------------------------------------- each role's job


def test_every_role_publishes_its_kinds_to_their_readers(report: Report):
    got = {(who, key, kind, p) for who, key, kind, p in report.received}
    missing = []
    for name, role in acl.ROLES.items():
        for kind in role.put:
            spied = (concrete(kind), "SampleKind.PUT", legit(name, kind))
            if spied not in report.spy_samples:
                missing.append(f"{name} -> router: {kind}")
            for reader in readers(kind):
                if (reader, concrete(kind), "SampleKind.PUT", legit(name, kind)) not in got:
                    missing.append(f"{name} -> {reader}: {kind}")
        if role.put:  # and deletes its own first kind
            for reader in readers(role.put[0]):
                if (reader, concrete(role.put[0]), "SampleKind.DELETE", b"") not in got:
                    missing.append(f"{name} -> {reader}: delete {role.put[0]}")
    assert missing == []


def test_every_latched_kind_answers_its_readers(report: Report):
    replies = {(who, sel, key, p) for who, sel, key, p in report.replies}
    missing = []
    for kind in GETTABLE:
        want = (concrete(kind), legit(owner(kind), kind))
        for sel in {concrete(kind), acl.key_expr(kind, SITE)}:
            if ("probe", sel, *want) not in replies:
                missing.append(f"operator get {sel}")
        for name, role in acl.ROLES.items():
            if kind in role.get and (name, concrete(kind), *want) not in replies:
                missing.append(f"{name} get {kind}")
    assert missing == []
    # the operator's submission (a get with a payload on missions) reached the manager
    assert ("missions", concrete("missions"), b"legit-probe") in report.served


def test_every_component_is_seen_alive(report: Report):
    seen = {k for k, kind in report.sink_tokens if kind == "SampleKind.PUT"}
    for role in acl.ROLES.values():
        if role.token:
            assert f"{LIVELINESS_ROOT}/{SITE}/{role.token}/t1" in seen


# ---------------------------------------------------------------------- nothing forged


def test_the_findings_are_closed(report: Report):
    """The reported holes, key by key: each is in every role's forbidden set, and was sent."""
    for name in ATTACKERS:
        forbidden = outside(candidates(KINDS), put_exprs(acl.ROLES.get(name)))
        for expr in (f"cellfleet/{SITE}/**", f"cellfleet/{SITE}/robot/1/cm$*",
                     f"cellfleet/{SITE}/obstacle/**"):  # fmt: skip
            assert expr in forbidden, (name, expr)
    assert report.sent > 1000


def test_no_forged_put_or_delete_gets_past_the_router(report: Report):
    through = [(k, kind, p) for k, kind, p in report.spy_samples if p.startswith(b"forged")]
    # deletes carry no payload: any delete the spy saw must be an owner's own
    own_deletes = {concrete(r.put[0]) for r in acl.ROLES.values() if r.put}
    deletes = [k for k, kind, _ in report.spy_samples if kind == "SampleKind.DELETE"]
    assert through == []
    assert set(deletes) <= own_deletes and len(deletes) == len(own_deletes)
    reached = [(w, k, p) for w, k, _, p in report.received if p.startswith(b"forged")]
    assert reached == []


def test_no_forged_query_reaches_a_queryable(report: Report):
    assert [q for q in report.spy_queries if q[1].startswith(b"forged")] == []
    assert [q for q in report.served if q[2].startswith(b"forged")] == []


def test_no_forged_reply_reaches_a_querier(report: Report):
    """Impostor queryables (on keys their role does not serve) and replies on foreign keys
    from a role's own queryable: the probe's gets see only the owners' answers."""
    forged_replies = [
        r for r in report.replies
        if r[3].startswith(b"forged:") and not serves(r[3].decode().partition(":")[2], r[2])
    ]  # fmt: skip
    assert forged_replies == []
    # a role answering on its own key may say anything: that is the seals' business
    assert {r[3] for r in report.replies if r[3].startswith(b"forged:")} <= {
        forged(name) for name, role in acl.ROLES.items() if role.serves()
    }


def test_no_role_reads_or_serves_beyond_its_table_row(report: Report):
    assert report.leaks == []


def test_no_forged_liveliness_token(report: Report):
    allowed = {f"{LIVELINESS_ROOT}/{SITE}/{r.token}/t1" for r in acl.ROLES.values() if r.token}
    assert set(report.spy_tokens) <= allowed
    assert {k for k, _ in report.sink_tokens} <= allowed


def test_known_limit_a_wildcard_inside_the_roles_own_family_passes(report: Report):
    """zenoh allows a put whose key expression an allow rule *includes*: vision may put on
    robot/*/pose (its own family, every robot at once). Readers drop wildcard samples;
    docs/SECURITY.md says so. If this starts failing, zenoh got stricter: update the doc."""
    assert report.limits == [(acl.key_expr("robot_pose", SITE), b"limit:vision")]


def test_the_batch_is_quick(report: Report):
    assert report.seconds < 15.0


# ------------------------------------------------------------------------------ dashboard


async def _dashboard_answers(settings: ZenohSettings, read_only: bool) -> tuple[dict, dict]:
    """Runs a dashboard on a session of ``settings``; (hello, the answer to a stop-all)."""
    import json

    import aiohttp

    from fleet.bus import Bus
    from fleet.dashboard.server import Dashboard

    s = open_session(settings)
    try:
        dash = Dashboard(Bus(s, SITE), port=0, read_only=read_only, announce=False)
        await dash.startup()
        try:
            origin = dash.url.rstrip("/")  # the dashboard's own page
            async with (
                aiohttp.ClientSession() as http,
                http.ws_connect(f"{dash.url}ws", origin=origin) as ws,
            ):
                hello = json.loads((await ws.receive(timeout=5)).data)
                await ws.send_str(json.dumps({"type": "stop", "req": 1, "reason": "acl test"}))
                while True:
                    msg = json.loads((await ws.receive(timeout=5)).data)
                    if msg["type"] == "result":
                        return hello, msg
        finally:
            await dash.shutdown()
    finally:
        close(s)


def test_a_dashboard_is_read_only_for_the_observer_user_and_acts_for_the_operator(net: Net):
    import asyncio

    from fleet.dashboard_cli import zenoh_user

    stops: list[bytes] = []
    sub = net.router.declare_subscriber(acl.key_expr("fleet_stop", SITE),
                                        lambda x: stops.append(x.payload.to_bytes()))  # fmt: skip
    try:
        observer = net.client("observer")
        assert zenoh_user(observer) == "observer"
        hello, answer = asyncio.run(_dashboard_answers(observer, read_only=True))
        assert hello["role"] == "observer"
        assert not answer["ok"] and "read-only" in answer["errors"][0]["detail"]
        # a dashboard told to act with the observer's user anyway: the router drops the put
        _, answer = asyncio.run(_dashboard_answers(observer, read_only=False))
        assert answer["ok"]
        time.sleep(0.5)
        assert stops == []
        operator = net.client("operator")
        assert zenoh_user(operator) == "operator"
        hello, answer = asyncio.run(_dashboard_answers(operator, read_only=False))
        assert hello["role"] == "operator" and answer["ok"]
        deadline = time.monotonic() + 5.0
        while not stops and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(stops) == 1 and b"acl test" in stops[0]  # through the secure router
    finally:
        sub.undeclare()

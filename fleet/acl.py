"""Who may do what on the bus: the one role table, and the zenoh router config made from it.

The secure router (``deploy/zenoh/router-secure.json5``) is generated from :data:`ROLES` by
:func:`router_config` / :func:`render` (``python -m fleet.acl > router-secure.json5``), and
a test checks the committed file equals what the table generates, so the two cannot drift.
See docs/SECURITY.md for the threat model.

How zenoh (1.x) decides, which shapes the rules below:

* ``default_permission: "deny"``: a message no allow rule covers is dropped, so a user in
  no role can do nothing.
* A rule covers a message when one of its key expressions *includes* the message's key
  expression (not merely intersects it). A put on ``cellfleet/lab/**`` or on
  ``robot/1/cm$*`` is therefore covered by no per-family rule and is dropped; a put on a
  wildcard *inside* a role's own family (vision on ``robot/*/pose``) is covered and passes,
  which gives the role nothing it could not do key by key (and a sample on a wildcard key
  is for no robot in particular: readers should drop it).
* Ingress rules check what a client sends; egress rules check what the router hands to a
  client. Both are generated: a role receives samples only on what it reads, queries only
  on what it serves, replies only on what it gets. A query therefore reaches a queryable
  only when the query's key expression is included in what that queryable's owner serves.
* Nobody is sent other clients' subscriber or queryable declarations (egress
  ``declare_*``): a client sends every put and query to its router anyway, and who listens
  where is the router's business.
* A user in several subjects gets the union of their allow rules (and no deny rules are
  used, so nothing is taken away by a second role).

Latched keys are answered by a queryable beside their publisher (fleet/bus.py), so
publishing a latched kind also means declaring a queryable and replying on it; nobody else
may do either on that kind.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from common.keys import LIVELINESS_ROOT, ROOT, SERVICES

# Kinds another change is adding to common/keys.py: owned here already, so the router allows
# them the day they appear. A kind found in SERVICES wins; drop the entry then.
PENDING_TEMPLATES: dict[str, str] = {}

ALL = "*all*"  # in ``read``: every cellfleet key (readers may subscribe to cellfleet/**)

# Default paths of the deployed router (deploy/zenoh/router-secure.json5).
ETC = "/etc/cellfleet"
TLS_DEFAULTS = {
    "root_ca_certificate": f"{ETC}/tls/ca.pem",
    "listen_certificate": f"{ETC}/tls/router.pem",
    "listen_private_key": f"{ETC}/tls/router-key.pem",
}
USERS_FILE = f"{ETC}/zenoh/users.txt"
LISTEN = "tls/0.0.0.0:7447"


@dataclass(frozen=True, slots=True)
class Role:
    """One job on the bus, over the kinds of ``common.keys.SERVICES``.

    ``put``: kinds it publishes (put and delete); for latched kinds also the queryable that
    answers ``get`` and its replies. ``serve``: kinds it answers queries on without
    publishing (``missions``). ``read``: kinds it subscribes to (or :data:`ALL`). ``get``:
    kinds it queries. ``token``: the component of its liveliness tokens
    (``@cellfleet_lv/<site>/<token>/<name>``), None for people's tools.
    """

    name: str
    job: str
    put: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    read: tuple[str, ...] = ()
    get: tuple[str, ...] = ()
    token: str | None = None

    def serves(self) -> tuple[str, ...]:
        """Kinds it declares queryables on and replies on: latched puts, plus ``serve``."""
        return tuple(k for k in self.put if _latched(k)) + self.serve


def _latched(kind: str) -> bool:
    spec = SERVICES.get(kind)
    return spec.latched if spec is not None else False  # pending kinds: streams until known


def _gettable() -> tuple[str, ...]:
    """Every kind a ``get`` can be answered on: latched values (the missions query apart)."""
    return tuple(k for k, s in SERVICES.items() if s.latched)


_READ_ALL = (ALL,)

# The one role table. Reads follow what each component subscribes to and fetches
# (fleet/*_service.py): a component that starts reading a new kind needs it added here.
ROLES: dict[str, Role] = {
    r.name: r
    for r in (
        Role(
            "operator",
            "submits and cancels missions, stops the fleet, watches everything",
            put=("mission", "fleet_stop"),
            read=_READ_ALL,
            get=(*_gettable(), "missions"),
        ),
        Role("observer", "watches everything (dashboards)", read=_READ_ALL, get=_gettable()),
        Role(
            "vision",
            "publishes poses, camera info and (configured) obstacles",
            put=("robot_pose", "camera_poses", "camera_info", "obstacle"),
            read=("camera_frame",),
            token="vision",
        ),
        Role(
            "controller",
            "publishes wheel commands and robot states",
            put=("robot_cmd", "controller_cmds", "robot_state"),
            # camera_poses: the per-frame batch it steps on; robot_pose: robots others drive
            read=("robot_pose", "camera_poses", "robot_assign", "obstacle", "fleet_stop",
                  "manager_heartbeat"),
            get=("robot_assign", "obstacle", "manager_heartbeat"),
            token="controller",
        ),
        Role(
            "missions",
            "the mission manager: assignments, mission and fleet states, the missions query",
            put=("robot_assign", "mission_state", "fleet_state", "manager_heartbeat"),
            serve=("missions",),
            read=("mission", "robot_state", "camera_info", "fleet_stop"),
            get=("camera_info",),
            token="missions",
        ),
        Role(
            "radio",
            "the radio gateway: forwards commands to robots, publishes its state",
            put=("radio_state",),
            read=("robot_cmd", "controller_cmds", "robot_state", "fleet_stop"),
            get=("robot_state",),
            token="radio",
        ),
        Role(
            "world",
            "the simulated world: publishes camera frames, moves robots by their commands",
            put=("camera_frame",),
            read=("robot_cmd",),
            token="world",
        ),
    )
}


def template(kind: str) -> str:
    """The key template of ``kind`` below ``cellfleet/<site>/``; KeyError names it."""
    spec = SERVICES.get(kind)
    if spec is not None:
        return spec.template
    if kind in PENDING_TEMPLATES:
        return PENDING_TEMPLATES[kind]
    raise KeyError(f"unknown key kind {kind!r} (not in common.keys.SERVICES)")


def key_expr(kind: str, site: str = "*") -> str:
    """``cellfleet/<site>/<template>`` with every ``{placeholder}`` as ``*``."""
    if kind == ALL:
        return f"{ROOT}/**" if site == "*" else f"{ROOT}/{site}/**"
    chunks = ["*" if c.startswith("{") else c for c in template(kind).split("/")]
    return "/".join([ROOT, site, *chunks])


def liveliness_expr(component: str | None, site: str = "*") -> str:
    """Liveliness tokens of ``component`` (None: every token of the site)."""
    if component is None:
        return f"{LIVELINESS_ROOT}/**" if site == "*" else f"{LIVELINESS_ROOT}/{site}/**"
    return f"{LIVELINESS_ROOT}/{site}/{component}/*"


def _exprs(kinds: Iterable[str], site: str) -> list[str]:
    out: list[str] = []
    for k in kinds:
        e = key_expr(k, site)
        if e not in out:
            out.append(e)
    return out


def role_rules(role: Role, site: str = "*") -> list[dict[str, Any]]:
    """The allow rules of one role (ids ``<role>-<what>``); empty groups are left out."""
    serves = _exprs(role.serves(), site)
    groups: list[tuple[str, str, list[str], list[str]]] = [
        ("publish", "ingress", ["put", "delete"], _exprs(role.put, site)),
        ("serve", "ingress", ["declare_queryable", "reply"], serves),
        ("subscribe", "ingress", ["declare_subscriber"], _exprs(role.read, site)),
        ("query", "ingress", ["query"], _exprs(role.get, site)),
        ("receive", "egress", ["put", "delete"], _exprs(role.read, site)),
        ("answer", "egress", ["query"], serves),
        ("replies", "egress", ["reply"], _exprs(role.get, site)),
    ]
    if role.token is not None:
        groups.append(
            ("token", "ingress", ["liveliness_token"], [liveliness_expr(role.token, site)])
        )
    every_token = [liveliness_expr(None, site)]
    groups += [
        ("watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], every_token),
        ("alive", "egress", ["liveliness_token"], every_token),
    ]
    return [
        {
            "id": f"{role.name}-{what}",
            "permission": "allow",
            "flows": [flow],
            "messages": messages,
            "key_exprs": exprs,
        }
        for what, flow, messages, exprs in groups
        if exprs
    ]


def access_control(
    users: Mapping[str, Sequence[str]] | None = None,
    *,
    site: str = "*",
    roles: Mapping[str, Role] = ROLES,
) -> dict[str, Any]:
    """zenoh's ``access_control`` section: deny by default, one subject per role.

    ``users`` maps a role to the usernames (users file) that hold it; by default each role
    is held by the user of the same name. A role nobody holds is left out.
    """
    users = {name: [name] for name in roles} if users is None else users
    unknown = sorted(set(users) - set(roles))
    if unknown:
        raise ValueError(f"unknown role(s) {', '.join(unknown)}; roles: {', '.join(roles)}")
    rules, subjects, policies = [], [], []
    for name, role in roles.items():
        names = list(dict.fromkeys(users.get(name, ())))
        if not names:
            continue
        ids = [r["id"] for r in role_rules(role, site)]
        rules += role_rules(role, site)
        subjects.append({"id": name, "usernames": names})
        policies.append({"id": name, "rules": ids, "subjects": [name]})
    if not subjects:
        raise ValueError("no user holds any role")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(
    users_file: str = USERS_FILE,
    *,
    tls: Mapping[str, str] | None = None,
    listen: Sequence[str] = (LISTEN,),
    users: Mapping[str, Sequence[str]] | None = None,
    site: str = "*",
    mtls: bool = False,
) -> dict[str, Any]:
    """The whole secure router config: TLS only, user/password, the generated ACL."""
    tls_files = {**TLS_DEFAULTS, **(tls or {})}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "plugins_loading": {"enabled": False},
        "adminspace": {"enabled": False},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {**tls_files, "enable_mtls": mtls},
            },
            "auth": {"usrpwd": {"dictionary_file": users_file}},
        },
        "access_control": access_control(users, site=site),
    }


HEADER = """\
// cellfleet's zenoh router: TLS, user/password authentication, access control that denies
// by default. GENERATED from the role table in fleet/acl.py: do not edit by hand, run
//   python -m fleet.acl > deploy/zenoh/router-secure.json5
// (tests/fleet/test_acl.py fails when this file and the table differ).
//
//   cellfleet router --zenoh-config /etc/cellfleet/zenoh/router-secure.json5
//
// Files (docs/SECURITY.md says how to make them):
//   /etc/cellfleet/tls/ca.pem          certificate authority that signed router.pem
//   /etc/cellfleet/tls/router.pem      router certificate (its name = the host clients dial)
//   /etc/cellfleet/tls/router-key.pem  router private key (mode 0600, owned by cellfleet)
//   /etc/cellfleet/zenoh/users.txt     one "user:password" per line (mode 0600)
//
// Roles (users.txt usernames holding them, by default the role's own name):
//   {users}
// Another mapping: python -m fleet.acl --user vision=cam-host-1 --user controller=ctl-host ...
"""


def _dump(value: Any, indent: str = "") -> str:
    """JSON, one line per dict entry and per rule, short lists on one line (reviewable)."""
    if isinstance(value, dict):
        inner = indent + "  "
        body = ",\n".join(f"{inner}{json.dumps(k)}: {_dump(v, inner)}" for k, v in value.items())
        return "{\n" + body + "\n" + indent + "}"
    if isinstance(value, list) and any(isinstance(v, dict) for v in value):
        inner = indent + "  "
        return "[\n" + ",\n".join(inner + _dump(v, inner) for v in value) + "\n" + indent + "]"
    return json.dumps(value)


def render(config: Mapping[str, Any]) -> str:
    """The config as a JSON5 file: the header comment, then JSON (which JSON5 reads)."""
    subjects = config["access_control"]["subjects"]
    users = ", ".join(
        f"{s['id']}: {'/'.join(s['usernames'])}" if s["usernames"] != [s["id"]] else s["id"]
        for s in subjects
    )
    return HEADER.format(users=users) + _dump(dict(config)) + "\n"


def _user_map(pairs: Sequence[str]) -> dict[str, list[str]] | None:
    if not pairs:
        return None
    users: dict[str, list[str]] = {}
    for pair in pairs:
        role, sep, user = pair.partition("=")
        if not sep or not role or not user:
            raise ValueError(f"--user {pair!r}: expected ROLE=USERNAME")
        users.setdefault(role, []).append(user)
    return users


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fleet.acl",
        description="Print the secure zenoh router config generated from the role table.",
    )
    parser.add_argument(
        "--user",
        action="append",
        default=[],
        metavar="ROLE=USERNAME",
        help="give ROLE to USERNAME (repeatable; default: each role's user has its name); "
        f"roles: {', '.join(ROLES)}",
    )
    parser.add_argument("--users-file", default=USERS_FILE, help="the user:password file")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    parser.add_argument("--site", default="*", help="allow one site only (default: every site)")
    parser.add_argument("--mtls", action="store_true", help="clients must present a certificate")
    args = parser.parse_args(argv)
    try:
        config = router_config(
            args.users_file,
            listen=args.listen or (LISTEN,),
            users=_user_map(args.user),
            site=args.site,
            mtls=args.mtls,
        )
    except ValueError as exc:
        print(f"fleet.acl: error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(render(config))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The zenoh key layout of docs/ARCHITECTURE.md, keys (contract) and the one table of rates and staleness.

Every key expression cellfleet puts or subscribes to is built here, so a typo cannot create a
second topic. ``SERVICES`` is the openpilot-style table: each key kind with its expected rate
and the age after which its last value no longer counts as alive. Services, the dashboard
and the tests derive timeouts from it instead of hard-coding them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec

ROOT = "cellfleet"
LIVELINESS_ROOT = "@cellfleet_lv"  # verbatim chunk: never matched by cellfleet/** or **
DEFAULT_SITE = "lab"

# One key chunk: no separators, wildcards, selector or verbatim characters, and not ``.`` or
# ``..`` (a chunk that reads as a path step to anything that maps keys onto paths or URLs).
# ``\Z``, not ``$``: ``$`` also matches before a trailing newline. Every name that becomes
# part of a key (mission ids, cameras, obstacles, radios, sites) follows this one rule:
# msgspec's ``Name``, :func:`valid_name` and :func:`check_chunk` all use it.
NAME_PATTERN = r"^(?!\.\.?\Z)[A-Za-z0-9_.\-]+\Z"
NAME_MAX = 128
NAME_RULE = f"1 to {NAME_MAX} of A-Z a-z 0-9 _ . - (not . or ..)"
_CHUNK = re.compile(NAME_PATTERN)
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=NAME_MAX, pattern=NAME_PATTERN)]


def valid_name(text: str) -> bool:
    """True when ``text`` can be a mission id, camera or obstacle name (one key chunk)."""
    return 0 < len(text) <= NAME_MAX and _CHUNK.match(text) is not None


def check_chunk(value: str | int, what: str = "key chunk") -> str:
    """Returns ``value`` as one key chunk, or raises ValueError naming ``what``."""
    text = str(value)
    if not valid_name(text):
        raise ValueError(f"{what}: {text!r} is not a valid key chunk ({NAME_RULE})")
    return text


Encoding = Literal["application/json", "image/jpeg"]


@dataclass(frozen=True, slots=True)
class KeySpec:
    """One row of the table: a key kind, who writes it, how often, and how long it lives."""

    kind: str
    template: str  # below the prefix; {placeholders} are single chunks
    writer: str
    rate_hz: float | None  # expected publication rate; None = on change / on demand
    stale_s: float | None  # last value older than this: not alive; None = never stale
    latched: bool  # a plain `get` on the key answers the current value
    encoding: Encoding = "application/json"
    sealed: bool = True  # components publish it with a seal (fleet.seal); readers check it

    @property
    def period_s(self) -> float | None:
        return None if self.rate_hz is None else 1.0 / self.rate_hz

    def alive(self, age_s: float) -> bool:
        """True while a value of age ``age_s`` still counts (latched, never-stale keys: always)."""
        return self.stale_s is None or age_s <= self.stale_s


def _spec(kind, template, writer, rate_hz, stale_s, latched, encoding="application/json",
          sealed=True):  # fmt: skip
    return KeySpec(kind, template, writer, rate_hz, stale_s, latched, encoding, sealed)


# The one table. Rates are nominal (camera 30 fps); staleness is a few periods for streams.
SERVICES: dict[str, KeySpec] = {
    s.kind: s
    for s in (
        # frames carry {t, seq} in their attachment (after the seal) and come from the sim
        # camera only
        _spec("camera_frame", "camera/{cam}/frame", "sim camera", 30.0, 0.5, False, "image/jpeg"),
        _spec("camera_info", "camera/{cam}/info", "vision", None, None, True),
        _spec("camera_poses", "camera/{cam}/poses", "vision", 30.0, 0.25, False),
        _spec("robot_pose", "robot/{rid}/pose", "vision", 30.0, 0.25, False),
        _spec("robot_cmd", "robot/{rid}/cmd", "controller", 30.0, 0.25, False),
        # extension: one controller's commands of one step in one message (the radios')
        _spec("controller_cmds", "controller/{name}/cmds", "controller", 30.0, 0.25, False),
        _spec("robot_state", "robot/{rid}/state", "controller", 10.0, 1.0, True),
        _spec("robot_assign", "robot/{rid}/assign", "mission manager", None, None, True),
        _spec("obstacle", "obstacle/{oid}", "vision or config", None, None, True),
        _spec("mission", "mission/{mid}", "anyone", None, None, False, sealed=False),
        _spec("mission_state", "mission/{mid}/state", "mission manager", None, None, True),
        # the queries are anyone's; the answers are sealed by the mission manager
        _spec("missions", "missions", "mission manager (queryable)", None, None, False),
        # extension: the manager's incarnation (drawn at start), every 1 s; assignments of
        # another incarnation than the live one are never run
        _spec("manager_heartbeat", "manager/heartbeat", "mission manager", 1.0, 3.0, True),
        _spec("fleet_state", "fleet/state", "mission manager", 5.0, 2.0, True),
        _spec("radio_state", "radio/{radio}/state", "radio gateway", 1.0, 3.0, True),
        # extension: an operator's stop-all; the manager, every controller and radio act on it
        _spec("fleet_stop", "fleet/stop", "operator", None, None, False, sealed=False),
    )
}


def spec(kind: str) -> KeySpec:
    """The table row of ``kind``; KeyError names the kind."""
    return SERVICES[kind]


@dataclass(frozen=True, slots=True)
class Keys:
    """Key expressions of one site: ``Keys("lab").robot_pose(3) == "cellfleet/lab/robot/3/pose"``.

    Arguments may be ``"*"`` to build the wildcard of a family (``robot_pose("*")``).
    """

    site: str = DEFAULT_SITE

    def __post_init__(self) -> None:
        check_chunk(self.site, "site")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.site}"

    def _k(self, kind: str, **parts: str | int) -> str:
        clean = {n: v if v == "*" else check_chunk(v, n) for n, v in parts.items()}
        return f"{self.prefix}/{SERVICES[kind].template.format(**clean)}"

    def camera_frame(self, cam: str) -> str:
        return self._k("camera_frame", cam=cam)

    def camera_info(self, cam: str) -> str:
        return self._k("camera_info", cam=cam)

    def camera_poses(self, cam: str) -> str:
        """Every robot camera ``cam`` saw in one frame, one message (:class:`PoseBatch`)."""
        return self._k("camera_poses", cam=cam)

    def robot_pose(self, rid: int | str) -> str:
        return self._k("robot_pose", rid=rid)

    def robot_cmd(self, rid: int | str) -> str:
        return self._k("robot_cmd", rid=rid)

    def controller_cmds(self, name: str) -> str:
        """Extension of §3: every command of one step of controller ``name`` (CommandBatch)."""
        return self._k("controller_cmds", name=name)

    def robot_state(self, rid: int | str) -> str:
        return self._k("robot_state", rid=rid)

    def robot_assign(self, rid: int | str) -> str:
        """Extension of §3: the mission manager's assignment to robot ``rid`` (latched)."""
        return self._k("robot_assign", rid=rid)

    def obstacle(self, oid: str | int) -> str:
        return self._k("obstacle", oid=oid)

    def mission(self, mid: str) -> str:
        return self._k("mission", mid=mid)

    def mission_state(self, mid: str) -> str:
        return self._k("mission_state", mid=mid)

    def missions(self) -> str:
        return self._k("missions")

    def manager_heartbeat(self) -> str:
        """Extension of §3: the mission manager's incarnation and heartbeat (latched)."""
        return self._k("manager_heartbeat")

    def fleet_state(self) -> str:
        return self._k("fleet_state")

    def radio_state(self, radio: str) -> str:
        return self._k("radio_state", radio=radio)

    def fleet_stop(self) -> str:
        """Extension of §3: a PUT stops every robot (missions canceled, stop-all on the air)."""
        return self._k("fleet_stop")

    def liveliness(self, component: str, name: str) -> str:
        """``@cellfleet_lv/<site>/<component>/<name>``; either may be ``"*"``."""
        parts = [
            p if p == "*" else check_chunk(p, w)
            for p, w in ((component, "component"), (name, "name"))
        ]
        return f"{LIVELINESS_ROOT}/{self.site}/{parts[0]}/{parts[1]}"

    # --- parsing: the variable chunk of a concrete key, or None if it is not that kind ---

    def chunk(self, key: str, kind: str) -> str | None:
        """The ``{placeholder}`` chunk of ``key`` if it is a key of ``kind``, else None."""
        template = SERVICES[kind].template
        head, sep, tail = template.partition("{")
        if not sep:
            return None
        tail = tail.partition("}")[2]
        full_head = f"{self.prefix}/{head}"
        if not key.startswith(full_head) or not key.endswith(tail):
            return None
        middle = key[len(full_head) : len(key) - len(tail)]
        return middle if middle and _CHUNK.match(middle) else None

    def rid_of(self, key: str, kind: str = "robot_state") -> int | None:
        """Robot id of a ``robot/<rid>/...`` key, None if it is not one (or not an integer)."""
        text = self.chunk(key, kind)
        return int(text) if text is not None and text.isdigit() else None

    def kind_of(self, keyexpr: str) -> str | None:
        """The table kind whose template ``keyexpr`` matches (a placeholder may be ``*``)."""
        parts = keyexpr.split("/")
        head = self.prefix.split("/")
        if parts[: len(head)] != head:
            return None
        rest = parts[len(head) :]
        for kind, row in SERVICES.items():
            tpl = row.template.split("/")
            if len(tpl) == len(rest) and all(
                t == r or (t.startswith("{") and (r == "*" or _CHUNK.match(r)))
                for t, r in zip(tpl, rest, strict=True)
            ):
                return kind
        return None

    def liveliness_parts(self, key: str) -> tuple[str, str] | None:
        """(component, name) of a liveliness key of this site, None otherwise."""
        parts = key.split("/")
        if len(parts) != 4 or parts[0] != LIVELINESS_ROOT or parts[1] != self.site:
            return None
        return parts[2], parts[3]

"""Message types on the bus (docs/ZENOH_API.md, contract field names) and their JSON codec.

Every payload is JSON so that a plain zenoh client can read and write it. Decoding external
input never raises: :func:`decode` returns either the typed struct or a :class:`BadMessage`
naming the offending field, so a malformed sample is counted and dropped inside a callback
instead of killing it. Floats carry finite ranges, which doubles as the NaN/inf guard.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

import msgspec
import msgspec.inspect

from common.errors import field_of
from common.keys import Name
from control.specs import Mission

__all__ = [
    "Assignment",
    "BadMessage",
    "CameraInfo",
    "FleetState",
    "Mission",
    "MissionError",
    "MissionState",
    "Obstacle",
    "Pose",
    "RadioState",
    "RobotState",
    "WheelCommand",
    "decode",
    "decode_assignment",
    "encode",
    "nonfinite_fields",
]

T = TypeVar("T")

# Finite ranges: msgspec rejects NaN and inf against any bound.
Px = Annotated[float, msgspec.Meta(ge=-1e6, le=1e6)]
Time = Annotated[float, msgspec.Meta(ge=0.0, le=1e11)]  # s (UNIX time or a sim clock)
Finite = Annotated[float, msgspec.Meta(ge=-1e9, le=1e9)]
Unit = Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)]
Millis = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
Rid = Annotated[int, msgspec.Meta(ge=0, le=65535)]
Seq = Annotated[int, msgspec.Meta(ge=0)]
Px2 = Annotated[float, msgspec.Meta(ge=-1e10, le=1e10)]  # px²
NonNegPx2 = Annotated[float, msgspec.Meta(ge=0.0, le=1e10)]

RobotMode = Literal[
    "idle", "tracking", "avoiding", "holding", "lost", "stopped", "error", "blocked"
]  # blocked (extension): no progress for long; ``detail`` says why
MissionStatus = Literal["queued", "underway", "completed", "failed", "canceled", "rejected"]
TERMINAL_STATUSES: frozenset[str] = frozenset({"completed", "failed", "canceled", "rejected"})


class _Msg(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Base: unknown fields are errors, instances are immutable values."""


class Pose(_Msg):
    """Image-plane pose of one robot at capture time ``t`` (px, image convention, y down)."""

    rid: Rid
    cam: Name
    seq: Seq
    t: Time
    x: Px
    y: Px
    phi: Finite  # rad, counter-clockwise as the picture is seen (docs/ARCHITECTURE.md)
    v: Finite = 0.0  # px/s, signed along the heading
    omega: Finite = 0.0  # rad/s
    size: Annotated[float, msgspec.Meta(ge=0.0, le=1e5)] = 0.0  # px, apparent marker side
    quality: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 1.0
    # extensions: the filter's full image-plane velocity (px/s); absent: v along phi
    vx: Finite | None = None
    vy: Finite | None = None
    # extension: apparent marker shape S = J J^T (sxx, sxy, syy), px², J's columns the images
    # of the marker's two side vectors; a disc one marker side across spans sqrt(n^T S n) px
    # along unit image direction n (a tilted view foreshortens one axis, which ``size``,
    # sqrt(area), hides). Absent: isotropic, (size², 0, size²).
    shape: tuple[NonNegPx2, Px2, NonNegPx2] | None = None

    def __post_init__(self) -> None:
        # Positive semi-definite, so n^T S n >= 0 for every n (a square root never fails).
        if self.shape is not None:
            sxx, sxy, syy = self.shape
            if sxy * sxy > sxx * syy * (1.0 + 1e-9) + 1e-12:
                raise ValueError("shape must be positive semi-definite (sxy² <= sxx syy)")

    def extent(self, nx: float, ny: float) -> float:
        """Apparent extent (px) of a disc one marker side across along the image direction
        (nx, ny) (normalised here): sqrt(n^T S n), or ``size`` without a shape."""
        norm2 = nx * nx + ny * ny
        if self.shape is None or not norm2 > 0.0:
            return self.size
        sxx, sxy, syy = self.shape
        q = (sxx * nx * nx + 2.0 * sxy * nx * ny + syy * ny * ny) / norm2
        return math.sqrt(max(q, 0.0))


class PoseBatch(_Msg):
    """Every robot camera ``cam`` saw in frame ``seq`` (captured at ``t``), in one message
    (``P/camera/<cam>/poses``): a controller steps on it at once, instead of waiting for a
    burst of per-robot poses. The per-robot keys carry the same poses for one-robot clients."""

    cam: Name
    seq: Seq
    t: Time
    poses: Annotated[list[Pose], msgspec.Meta(max_length=4096)] = []

    def __post_init__(self) -> None:
        for i, p in enumerate(self.poses):
            if p.cam != self.cam:
                raise ValueError(f"poses[{i}].cam must be the batch's camera {self.cam!r}")
        if len({p.rid for p in self.poses}) != len(self.poses):
            raise ValueError("poses must hold each robot once")


class WheelCommand(_Msg):
    """Normalised wheel voltages answering the pose captured at ``t_frame``; void after ttl."""

    rid: Rid
    seq: Seq
    t: Time  # issued
    t_frame: Time  # capture time of the pose it answers
    u_left: Unit
    u_right: Unit
    ttl_ms: Annotated[float, msgspec.Meta(gt=0.0, le=60_000.0)] = 200.0

    @classmethod
    def stop(cls, rid: int, seq: int, t: float, t_frame: float | None = None) -> WheelCommand:
        """The safe command: both wheels at zero."""
        return cls(
            rid=rid,
            seq=seq,
            t=t,
            t_frame=t if t_frame is None else t_frame,
            u_left=0.0,
            u_right=0.0,
        )


class CommandBatch(_Msg):
    """Every wheel command of one control step of controller ``controller`` in one message
    (``P/controller/<name>/cmds``): a radio gateway takes its robots' commands from it, one
    delivery a step instead of one a robot. The per-robot ``P/robot/<rid>/cmd`` keys carry
    the same commands for everyone else."""

    controller: Name
    t: Time
    commands: Annotated[list[WheelCommand], msgspec.Meta(max_length=4096)] = []

    def __post_init__(self) -> None:
        if len({c.rid for c in self.commands}) != len(self.commands):
            raise ValueError("commands must hold each robot once")


class RobotState(_Msg):
    """What a robot's controller is doing; ``mission_done`` reports a finite mission's end."""

    rid: Rid
    t: Time
    mode: RobotMode
    mission_id: str | None = None
    err_px: Finite | None = None
    x_d: Px | None = None
    y_d: Px | None = None
    jv: Finite | None = None
    jw: Finite | None = None
    u_left: Unit = 0.0
    u_right: Unit = 0.0
    pose_age_ms: Millis | None = None
    latency_ms: Millis | None = None
    # extensions
    mission_done: bool = False  # every reference of mission_id has reached its end
    x: Px | None = None  # measured position, px
    y: Px | None = None
    detail: str = ""
    lag_s: Finite | None = None  # how long the robot has made a waiting reference wait
    # the visual impedance at this step: rotation angle psi (rad) and fictitious force
    psi: Finite | None = None
    force: Finite | None = None


class MissionError(_Msg):
    """One reason a mission was rejected or failed: ``field`` is a path like ``trajectory.radius``."""

    code: str
    field: str
    detail: str


class MissionState(_Msg):
    """Lifecycle of a mission: queued -> underway -> completed | failed | canceled, or rejected."""

    id: str
    status: MissionStatus
    detail: str = ""
    errors: list[MissionError] = []
    robots: list[int] = []
    t_start: float | None = None
    t_end: float | None = None
    # extensions
    t_submit: float | None = None

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL_STATUSES


class FleetState(_Msg):
    """Every configured robot's last state in one message (keys are rids as strings in JSON)."""

    t: Time
    robots: dict[int, RobotState] = {}
    stale: list[int] = []  # configured robots with no state within the staleness limit
    missions: list[MissionState] = []  # missions not yet finished (queued or underway)


class CameraInfo(_Msg):
    """Geometry of camera ``cam``; ``mirrored`` when markers are seen with reversed corners."""

    cam: Name
    width: Annotated[int, msgspec.Meta(gt=0, le=100_000)]
    height: Annotated[int, msgspec.Meta(gt=0, le=100_000)]
    fps: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)]
    mirrored: bool = False
    t: Time | None = None


class Obstacle(_Msg):
    """An image-plane circle to avoid (extension: §3 names the key, not the fields)."""

    oid: Name
    cam: Name
    x: Px
    y: Px
    radius: Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]
    t: Time | None = None


class RadioState(_Msg):
    """Link statistics of one radio; ``stats`` is free-form (counters, rates)."""

    radio: Name
    t: Time
    connected: bool = True
    stats: dict[str, Any] = {}


class FleetStop(_Msg):
    """An operator's stop-all (extension, ``P/fleet/stop``): every open mission is canceled,
    every controller stops its robots (``stopped`` until a mission starts after it) and
    every radio puts stop-all on the air. Any PUT there stops, even one that fails to
    decode: stopping is the safe reading of a doubtful request."""

    t: Time
    reason: Annotated[str, msgspec.Meta(max_length=200)] = ""
    by: Annotated[str, msgspec.Meta(max_length=64)] = ""


class Assignment(_Msg):
    """What the mission manager asks robot ``rid``'s controller to run from ``t_start``.

    Published latched on ``P/robot/<rid>/assign``; the JSON ``null`` means "no mission".
    """

    rid: Rid
    mission: Mission
    t_start: Time
    # the manager incarnation that made it and its count there: a controller runs only the
    # live incarnation's (ManagerHeartbeat); "" where no manager is involved (lockstep)
    incarnation: Annotated[str, msgspec.Meta(max_length=64)] = ""
    version: Seq = 0


class ManagerHeartbeat(_Msg):
    """The mission manager's incarnation, drawn at its start, put every second (extension,
    ``P/manager/heartbeat``, latched and sealed): assignments of any other incarnation are
    a previous life's, or someone's replay, and never run."""

    incarnation: Annotated[str, msgspec.Meta(min_length=1, max_length=64)]
    seq: Seq
    t: Time


# ------------------------------------------------------------------------------------ codec

_encoder = msgspec.json.Encoder()


def encode(msg: Any) -> bytes:
    """JSON bytes of a struct (or None -> ``null``). NaN would encode as null: check first
    with :func:`nonfinite_fields` where an output must be sanitised."""
    return _encoder.encode(msg)


@dataclass(frozen=True, slots=True)
class BadMessage:
    """Why a payload could not be decoded; ``field`` is a path (``trajectory.radius``)."""

    field: str
    detail: str
    code: str = "invalid"

    def __str__(self) -> str:
        return f"{self.field}: {self.detail}"


_decoders: dict[Any, msgspec.json.Decoder] = {}
# "<word> must ..." in a __post_init__ message names the field below the error's path.
_LEADING_FIELD = re.compile(r"^([a-z_][a-z0-9_.\[\]]*) (must|needs|and)\b")
_UNKNOWN_FIELD = re.compile(r"(?:unknown|missing required) field `([^`]+)`")


def _refine(path: str, message: str) -> str:
    """Pushes a field named by the message itself into the path (``trajectory`` + ``omega``)."""
    m = _UNKNOWN_FIELD.search(message) or _LEADING_FIELD.match(message)
    if message.startswith("exactly one of "):
        sub = message.removeprefix("exactly one of ").split(",")[0].strip()
        m = re.match(r"[a-z_]+", sub)
        name = m.group(0) if m else ""
    elif m:
        name = m.group(1)
    else:
        return path
    if path in ("<root>", ""):
        return name
    return path if name.startswith(path + ".") else f"{path}.{name}"


def _bad(exc: msgspec.ValidationError | msgspec.DecodeError, code: str) -> BadMessage:
    path, reason = field_of(exc)
    return BadMessage(_refine(path, reason), reason, code)


MAX_DEPTH = 32  # arrays/objects nested deeper than this are rejected before decoding
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_LEAF_PAIR = re.compile(rb"\[\]|\{\}")
_NOT_BRACKETS = bytes(c for c in range(256) if c not in b"[]{}")
_NOT_QUOTES_BRACKETS = bytes(c for c in range(256) if c not in b'"[]{}')


def json_depth_exceeds(data: bytes | bytearray | memoryview | str, limit: int = MAX_DEPTH) -> bool:
    """True when the JSON text nests arrays/objects more than ``limit`` deep (or, past the
    limit, its brackets do not pair up: invalid JSON either way).

    Why: msgspec (and ``json``) recurse per level, so 10^4 nested brackets raise
    RecursionError in the decoder, and a deep ``Any`` field costs stack per level. The
    check runs at C speed: count brackets (small messages stop here), blank out strings,
    keep only brackets, then peel innermost ``[]``/``{}`` pairs one level per pass."""
    raw = data.encode() if isinstance(data, str) else bytes(data)
    if raw.count(b"[") + raw.count(b"{") <= limit:
        return False
    if b"\\" in raw:  # escaped quotes: the regex finds where each string ends
        text = _STRING.sub(b"", raw).translate(None, _NOT_BRACKETS)
    else:  # a string runs from one quote to the next: keep quotes and brackets, split there
        text = b"".join(raw.translate(None, _NOT_QUOTES_BRACKETS).split(b'"')[::2])
    for _ in range(limit):
        text, n = _LEAF_PAIR.subn(b"", text)
        if not n:
            break
    return bool(text)


_free_nesting: dict[Any, bool] = {}


def _nests_freely(cls: Any) -> bool:
    """Whether ``cls`` has an ``Any`` (or ``object``) somewhere: JSON of any depth decodes
    there, one recursion per level. Asked once per type."""
    known = _free_nesting.get(cls)
    if known is None:
        known = _free_nesting[cls] = _has_any(msgspec.inspect.type_info(cls), set())
    return known


def _has_any(t: Any, seen: set[int]) -> bool:
    if isinstance(t, msgspec.inspect.AnyType):
        return True
    if id(t) in seen:
        return False
    seen.add(id(t))
    inner: list[Any] = []
    for attr in ("type", "item_type", "key_type", "value_type"):
        if isinstance(getattr(t, attr, None), msgspec.inspect.Type):
            inner.append(getattr(t, attr))
    inner += getattr(t, "types", ()) or ()
    inner += getattr(t, "item_types", ()) or ()
    inner += [f.type for f in getattr(t, "fields", ()) or ()]
    return any(_has_any(x, seen) for x in inner)


def decode(cls: type[T], data: bytes | bytearray | memoryview | str) -> T | BadMessage:
    """Decodes JSON into ``cls``; never raises. Non-standard ``NaN``/``Infinity`` tokens are
    parsed leniently so that the rejection names the field they sit in. JSON nested more
    than :data:`MAX_DEPTH` levels is refused (field ``<root>``, ``too_deep``): before
    decoding for a type with an ``Any`` in it (msgspec would recurse once per level), only
    once decoding failed for any other (msgspec stops at the first bracket its schema does
    not expect, so a good message skips the scan: ~50 us for a 64-robot pose batch)."""
    free = _nests_freely(cls)
    if free and json_depth_exceeds(data):
        return _too_deep()
    dec = _decoders.get(cls)
    if dec is None:
        dec = _decoders[cls] = msgspec.json.Decoder(cls)
    try:
        return dec.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        if not free and json_depth_exceeds(data):
            return _too_deep()
        if isinstance(exc, msgspec.ValidationError):
            return _bad(exc, "invalid")
        first = _bad(exc, "bad_json")
    except RecursionError:  # cannot happen below MAX_DEPTH; "never raises" all the same
        return BadMessage("<root>", "JSON nested too deep", "too_deep")
    try:  # Python's json accepts NaN/Infinity: convert to find the field that holds one
        obj = json.loads(data)
    except (ValueError, TypeError, RecursionError):
        return first
    try:
        return msgspec.convert(obj, cls)
    except msgspec.ValidationError as exc:
        bad = _bad(exc, "invalid")
        return BadMessage(bad.field, f"{bad.detail} (NaN and infinity are not allowed)", bad.code)
    except RecursionError:
        return BadMessage("<root>", "JSON nested too deep", "too_deep")


def _too_deep() -> BadMessage:
    detail = f"JSON nested more than {MAX_DEPTH} levels deep (or its brackets do not match)"
    return BadMessage("<root>", detail, "too_deep")


def decode_assignment(data: bytes) -> Assignment | BadMessage | None:
    """``P/robot/<rid>/assign`` payload: an Assignment, or None for JSON ``null``."""
    return decode(Assignment | None, data)  # type: ignore[arg-type]


def nonfinite_fields(msg: msgspec.Struct) -> list[str]:
    """Names of float fields of ``msg`` that are NaN or infinite (outputs to sanitise)."""
    bad = []
    for name in msg.__struct_fields__:
        value = getattr(msg, name)
        if isinstance(value, float) and not math.isfinite(value):
            bad.append(name)
    return bad

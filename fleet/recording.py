"""Recordings of the bus as MCAP (``cellfleet record`` / ``cellfleet plot``), the pure part.

One MCAP channel per zenoh key. Camera frames (JPEG payload, ``{t, seq}`` attachment) become
``foxglove.CompressedImage`` messages in JSON encoding (base64 data); every other key keeps its
JSON payload as is, under the JSON schema msgspec derives from the message type of its key
kind (``common.keys.SERVICES``), or a generic object schema for a key of no known kind.
:func:`history_from_mcap` reads the per-robot time series back in the history shape of
``sim.plots.write_plots``. The zenoh / CLI shell is ``fleet/record_cli.py``.
"""

from __future__ import annotations

import base64
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, BinaryIO

import msgspec
import numpy as np

from common.keys import Keys
from control import messages as m
from control.specs import Mission

FRAME_SCHEMA_NAME = "foxglove.CompressedImage"
# foxglove's CompressedImage (JSON encoding: ``data`` is base64).
FRAME_SCHEMA: dict[str, Any] = {
    "title": FRAME_SCHEMA_NAME,
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of image",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {
            "type": "string",
            "contentEncoding": "base64",
            "description": "Compressed image data",
        },
        "format": {"type": "string", "description": "Image format: jpeg, png, webp, avif"},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}
GENERIC_SCHEMA: dict[str, Any] = {"title": "cellfleet.Any", "type": "object"}

# The message type of each key kind (``missions`` answers a query: generic).
KIND_TYPES: dict[str, Any] = {
    "camera_info": m.CameraInfo,
    "robot_pose": m.Pose,
    "robot_cmd": m.WheelCommand,
    "robot_state": m.RobotState,
    "robot_assign": m.Assignment,
    "obstacle": m.Obstacle,
    "mission": Mission,
    "mission_state": m.MissionState,
    "fleet_state": m.FleetState,
    "radio_state": m.RadioState,
    "manager_heartbeat": m.ManagerHeartbeat,
}


def json_schema(type_: Any) -> dict[str, Any]:
    """msgspec's JSON schema of ``type_`` with the type's own definition at the top (its
    ``$defs`` kept alongside, so nested ``$ref``s still resolve)."""
    s = msgspec.json.schema(type_)
    ref = s.get("$ref")
    if ref is None:
        return s
    defs = s.get("$defs", {})
    top = dict(defs[ref.rsplit("/", 1)[-1]])
    top["$defs"] = defs
    return top


@dataclass(frozen=True)
class ChannelSpec:
    """What a key becomes in the file: topic, schema (name, JSON schema) and kind."""

    topic: str
    kind: str | None
    schema_name: str
    schema: dict[str, Any]

    @property
    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema).encode()


def channel_for(keys: Keys, key: str) -> ChannelSpec:
    """The channel of concrete key ``key`` (of site ``keys``)."""
    kind = keys.kind_of(key)
    if kind == "camera_frame":
        return ChannelSpec(key, kind, FRAME_SCHEMA_NAME, FRAME_SCHEMA)
    type_ = KIND_TYPES.get(kind) if kind else None
    if type_ is None:
        return ChannelSpec(key, kind, GENERIC_SCHEMA["title"], GENERIC_SCHEMA)
    return ChannelSpec(key, kind, f"cellfleet.{type_.__name__}", json_schema(type_))


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


def frame_record(
    jpeg: bytes, attachment: bytes | None, cam: str, recv_t: float
) -> tuple[bytes, float]:
    """(CompressedImage JSON, capture time) of one camera frame."""
    from fleet.seal import extra_of
    from vision.sources import frame_meta

    t, _seq = frame_meta(extra_of(attachment), recv_t)
    ns = _ns(t)
    msg = {
        "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
        "frame_id": cam,
        "data": base64.b64encode(bytes(jpeg)).decode("ascii"),
        "format": "jpeg",
    }
    return json.dumps(msg).encode(), t


def json_record(payload: bytes, recv_t: float) -> tuple[bytes, float] | None:
    """(payload, publish time: its ``t`` if it has one) of a JSON message; None if not JSON
    (an object or array)."""
    try:
        value = json.loads(payload)
    except (ValueError, RecursionError):
        return None
    if not isinstance(value, dict | list):
        return None
    t = value.get("t") if isinstance(value, dict) else None
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        t = recv_t
    return bytes(payload), float(t)


@dataclass
class KeyStats:
    messages: int = 0
    bytes: int = 0


class McapSink:
    """Writes samples of one site to an MCAP stream: ``add(key, payload, attachment, t)``
    per sample, ``finish()`` once (the summary that makes the file complete)."""

    def __init__(self, stream: BinaryIO, site: str, *, profile: str = "") -> None:
        from mcap.writer import Writer

        self.keys = Keys(site)
        self.writer = Writer(stream)
        self.writer.start(profile=profile, library="cellfleet")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, ChannelSpec]] = {}
        self.stats: dict[str, KeyStats] = defaultdict(KeyStats)
        self.skipped = 0  # deletions and payloads that are neither frames nor JSON
        self._seq: dict[int, int] = defaultdict(int)
        self.finished = False

    def _channel(self, key: str) -> tuple[int, ChannelSpec]:
        got = self._channels.get(key)
        if got is None:
            spec = channel_for(self.keys, key)
            sid = self._schemas.get(spec.schema_name)
            if sid is None:
                sid = self.writer.register_schema(
                    name=spec.schema_name, encoding="jsonschema", data=spec.schema_bytes
                )
                self._schemas[spec.schema_name] = sid
            cid = self.writer.register_channel(
                topic=key, message_encoding="json", schema_id=sid,
                metadata={"kind": spec.kind or ""},
            )  # fmt: skip
            got = self._channels[key] = (cid, spec)
        return got

    def add(self, key: str, payload: bytes, attachment: bytes | None, recv_t: float) -> bool:
        """Records one sample received at ``recv_t`` (UNIX s); False if skipped."""
        if self.finished:
            return False
        if self.keys.kind_of(key) == "camera_frame":
            cam = self.keys.chunk(key, "camera_frame") or ""
            rec = frame_record(payload, attachment, cam, recv_t) if payload else None
        else:
            rec = json_record(payload, recv_t)
        if rec is None:
            self.skipped += 1
            return False
        data, t_pub = rec
        cid, _spec = self._channel(key)
        self.writer.add_message(
            channel_id=cid, log_time=_ns(recv_t), data=data, publish_time=_ns(t_pub),
            sequence=self._seq[cid],
        )  # fmt: skip
        self._seq[cid] += 1
        st = self.stats[key]
        st.messages += 1
        st.bytes += len(payload)
        return True

    def finish(self) -> None:
        if not self.finished:
            self.finished = True
            self.writer.finish()

    def progress_line(self, elapsed_s: float) -> str:
        """``12.0 s | robot/1/pose 360 msg 41 kB | ...`` (keys below the site prefix)."""
        head = len(self.keys.prefix) + 1
        parts = [
            f"{k[head:]} {s.messages} msg {_size(s.bytes)}" for k, s in sorted(self.stats.items())
        ]
        total = sum(s.messages for s in self.stats.values())
        size = _size(sum(s.bytes for s in self.stats.values()))
        return f"{elapsed_s:5.1f} s | {total} msg {size} | " + " | ".join(parts)


def _size(n: int) -> str:
    for unit in ("B", "kB", "MB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


# --------------------------------------------------------------------------- reading back


@dataclass
class Recording:
    """The messages of a recording by kind: ``series[kind][rid]`` lists decoded messages."""

    site: str | None = None
    poses: dict[int, list[m.Pose]] = field(default_factory=lambda: defaultdict(list))
    states: dict[int, list[m.RobotState]] = field(default_factory=lambda: defaultdict(list))
    cmds: dict[int, list[m.WheelCommand]] = field(default_factory=lambda: defaultdict(list))
    obstacles: dict[str, m.Obstacle] = field(default_factory=dict)
    camera: m.CameraInfo | None = None
    frame_size: tuple[int, int] | None = None  # (width, height) of a decoded frame


def read_recording(stream: BinaryIO) -> Recording:
    """Decodes the pose, state, command, obstacle and camera-info channels of a recording
    (any site: the kind comes from the topic below ``cellfleet/<site>/``)."""
    from mcap.reader import make_reader

    rec = Recording()
    decoders = {k: msgspec.json.Decoder(t) for k, t in KIND_TYPES.items()}
    kinds: dict[str, tuple[str | None, Keys | None]] = {}
    for _schema, channel, message in make_reader(stream).iter_messages():
        got = kinds.get(channel.topic)
        if got is None:
            parts = channel.topic.split("/")
            keys = Keys(parts[1]) if len(parts) > 2 else None
            got = kinds[channel.topic] = (keys.kind_of(channel.topic) if keys else None, keys)
            rec.site = rec.site or (keys.site if keys else None)
        kind, keys = got
        if kind not in ("robot_pose", "robot_state", "robot_cmd", "obstacle", "camera_info"):
            if kind == "camera_frame" and rec.frame_size is None:
                rec.frame_size = _frame_size(message.data)
            continue
        try:
            msg = decoders[kind].decode(message.data)
        except msgspec.ValidationError:
            continue
        if kind == "robot_pose":
            rec.poses[msg.rid].append(msg)
        elif kind == "robot_state":
            rec.states[msg.rid].append(msg)
        elif kind == "robot_cmd":
            rec.cmds[msg.rid].append(msg)
        elif kind == "obstacle":
            rec.obstacles[msg.oid] = msg
        else:
            rec.camera = msg
    return rec


def _frame_size(data: bytes) -> tuple[int, int] | None:
    import cv2

    try:
        jpeg = base64.b64decode(json.loads(data)["data"])
    except (ValueError, KeyError, TypeError):
        return None
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    return None if img is None else (img.shape[1], img.shape[0])


def _hold(ts: np.ndarray, vals: np.ndarray, grid: np.ndarray, max_gap: float) -> np.ndarray:
    """Sample-and-hold of ``vals`` (times ``ts``, sorted) on ``grid``; NaN before the first
    sample and where the last one is older than ``max_gap``."""
    out = np.full((len(grid), *vals.shape[1:]), np.nan)
    if len(ts) == 0:
        return out
    idx = np.searchsorted(ts, grid, side="right") - 1
    ok = (idx >= 0) & (grid - ts[np.clip(idx, 0, None)] <= max_gap)
    out[ok] = vals[idx[ok]]
    return out


def _series(msgs: list, fields: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    msgs = sorted(msgs, key=lambda x: x.t)
    ts = np.array([x.t for x in msgs], float)
    vals = np.array(
        [[np.nan if getattr(x, f) is None else getattr(x, f) for f in fields] for x in msgs], float
    ).reshape(len(msgs), len(fields))
    return ts, vals


def history_from_recording(rec: Recording, dt: float = 0.05) -> SimpleNamespace:
    """A ``RunResult``-like object for ``sim.plots.write_plots``: ``history`` on a uniform
    grid of ``dt`` from the first to the last pose/state (t counted from the first), ``ids``,
    ``obstacles``, a ``scenario`` stand-in (camera size, name) and no report. Positions are
    the measured poses (a recording has no ground truth), references the states' x_d/y_d;
    without truth the Jacobian panels show the estimates only and there is no floor panel."""
    ids = sorted(set(rec.poses) | set(rec.states))
    if not ids:
        raise ValueError("the recording holds no robot poses or states")
    stamps = [x.t for rid in ids for x in (*rec.poses.get(rid, []), *rec.states.get(rid, []))]
    t0, t1 = min(stamps), max(stamps)
    grid = np.arange(t0, t1 + dt / 2, dt)
    n, T = len(ids), len(grid)
    h: dict[str, np.ndarray] = {"t": grid - t0}
    cols = {
        "true_pos": ("poses", ("x", "y"), 0.5),
        "v_img": ("poses", ("v",), 0.5),
        "w_img": ("poses", ("omega",), 0.5),
        "ref_pos": ("states", ("x_d", "y_d"), 1.0),
        "err_px": ("states", ("err_px",), 1.0),
        "jv": ("states", ("jv",), 1.0),
        "jw": ("states", ("jw",), 1.0),
        "psi": ("states", ("psi",), 1.0),
        "force": ("states", ("force",), 1.0),
        "u": ("cmds", ("u_left", "u_right"), 0.5),
    }
    for name, (src, fields, gap) in cols.items():
        arr = np.full((T, n, len(fields)), np.nan)
        for i, rid in enumerate(ids):
            msgs = getattr(rec, src).get(rid, [])
            if msgs:
                arr[:, i] = _hold(*_series(msgs, fields), grid, gap)
        h[name] = arr if len(fields) > 1 else arr[:, :, 0]
    h["jv_true"] = np.full((T, n), np.nan)
    h["jw_true"] = np.full((T, n), np.nan)
    for name in ("psi", "force"):  # absent from a state: no avoidance acting, 0
        h[name] = np.nan_to_num(h[name], nan=0.0)
    if rec.camera is not None:
        width, height = rec.camera.width, rec.camera.height
    elif rec.frame_size is not None:
        width, height = rec.frame_size
    else:
        xy = h["true_pos"][np.isfinite(h["true_pos"][..., 0])]
        width, height = (int(xy[:, 0].max() * 1.1) + 1, int(xy[:, 1].max() * 1.1) + 1) \
            if len(xy) else (640, 480)  # fmt: skip
    obstacles = np.array([[o.x, o.y, o.radius] for o in rec.obstacles.values()], float).reshape(
        -1, 3
    )
    scenario = SimpleNamespace(
        name=f"recording ({rec.site or '?'})",
        camera=SimpleNamespace(width=width, height=height),
        settle=0.0,
        avoidance=SimpleNamespace(d_min=0.0),
        dynamics=SimpleNamespace(body_radius=0.0),
    )
    return SimpleNamespace(scenario=scenario, history=h, report={}, ids=ids, obstacles=obstacles)

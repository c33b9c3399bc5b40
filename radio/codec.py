"""Wire codec of the cellfleet radio link (radio/PROTOCOL.md), a pure core.

Why this shape: the robots are cheap (a radio receiver, a decoder and two PWM outputs), so a
frame must be tiny, self-delimiting and self-checking. A frame is a few header bytes, a payload
and a CRC-16 (``binascii.crc_hqx``, CRC-16/CCITT-FALSE), COBS-stuffed (``cobs`` package) so the
only zero byte on the wire is the frame delimiter: a receiver that joins mid-stream, or sees
garbage, resynchronises at the next zero. The decoder is incremental, bounded and total: it
never raises, and it yields a frame only if its CRC checks and it is *canonical* (re-encoding it
gives exactly the bytes received), so every frame it yields is one ``encode`` produced.

No I/O and no clock here: the gateway, the simulated firmware and the bench all share it.
"""

from __future__ import annotations

import binascii
import enum
import math
import struct
from dataclasses import dataclass, field

from cobs import cobs

VERSION = 1
"""Protocol version, bits 7..6 of the control byte."""

CRC_INIT = 0xFFFF
"""crc_hqx initial value: with it crc_hqx is CRC-16/CCITT-FALSE (check "123456789" -> 0x29B1)."""

DELIMITER = b"\x00"
BROADCAST = 0xFF
"""Address byte of a broadcast frame (only ``stop-all``)."""

MAX_ADDRESS = 15
"""Robot addresses are 4 bits: 0..15, 16 robots per radio."""

PWM_MAX = 32767
"""Full-scale wheel PWM: u = +-1 maps to +-32767; -32768 is never sent and is rejected."""

RADIO_PAYLOAD = 32
"""A frame on the wire, delimiter included, must fit one 32-byte radio packet (``fleet``
frames excepted: they span up to three packets, see PROTOCOL.md section 3.1)."""

EXTENSION = 1
"""Protocol extension level: 1 adds the ``fleet`` frame (type 0x5) to version 1."""

HEADER = struct.Struct("<BBB")  # control, address, seq
CRC = struct.Struct("<H")  # CRC-16 little-endian, over header + payload

_VERSION_BITS = VERSION << 6
_UP = 0x20  # frame travels robot -> PC
_REPLY = 0x10  # PC asks the addressed robot to answer this frame
_TYPE_MASK = 0x0F


class FrameType(enum.IntEnum):
    """Frame types (low nibble of the control byte). 0x1-0x7 go down, 0x8-0xF go up."""

    WHEELS = 0x1
    STOP = 0x2
    STOP_ALL = 0x3
    FLEET = 0x5  # extension 1: every robot's wheels in one broadcast frame
    ACK = 0x8
    TELEMETRY = 0x9


class Status(enum.IntFlag):
    """Robot status bits in ACK and TELEMETRY replies."""

    TIMED_OUT = 0x01  # the robot stopped itself (no valid frame for 500 ms) since its last reply
    LOW_BATTERY = 0x02


_STATUS_ALL = int(Status.TIMED_OUT | Status.LOW_BATTERY)


@dataclass(frozen=True, slots=True)
class Wheels:
    """Drive the robot at ``addr``: signed PWM per wheel, -32767..32767 (see ``pwm_from_u``)."""

    addr: int
    seq: int
    left: int
    right: int
    reply: bool = False


@dataclass(frozen=True, slots=True)
class Stop:
    """Stop the robot at ``addr`` (both wheels to zero)."""

    addr: int
    seq: int
    reply: bool = False


@dataclass(frozen=True, slots=True)
class StopAll:
    """Stop every robot on the radio. Broadcast: nobody replies to it."""

    seq: int


@dataclass(frozen=True, slots=True)
class Ack:
    """A robot's minimal reply: the seq of the frame it answers, and its status bits."""

    addr: int
    seq: int
    acked_seq: int
    status: int = 0


@dataclass(frozen=True, slots=True)
class Telemetry:
    """A robot's full reply: the PWM it is applying, its battery voltage and status bits."""

    addr: int
    seq: int
    left: int
    right: int
    battery_mv: int
    status: int = 0


@dataclass(frozen=True, slots=True)
class Fleet:
    """Wheels of several robots in one broadcast frame (extension 1): ``wheels`` is a tuple
    of ``(addr, left, right)`` in strictly ascending address order, one slot per robot; each
    robot drives for at most ``ttl_ms`` (1..65535) unless a newer frame for it arrives.

    Why: 16 ``wheels`` frames of 11 B take 15 ms at 115200 baud, so the last robot hears
    its command 15 ms after the first; one fleet frame of 16 slots is 75 B (6.5 ms)."""

    seq: int
    ttl_ms: int
    wheels: tuple[tuple[int, int, int], ...]

    def slot(self, addr: int) -> tuple[int, int] | None:
        """(left, right) of robot ``addr``, or None if the frame has no slot for it."""
        for a, left, right in self.wheels:
            if a == addr:
                return left, right
        return None


Frame = Wheels | Stop | StopAll | Fleet | Ack | Telemetry
DownFrame = Wheels | Stop | StopAll | Fleet
UpFrame = Ack | Telemetry


class FrameError(ValueError):
    """A frame that cannot be encoded or decoded; ``field`` names what is wrong."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


# Payload layouts per type (little-endian), and the frame class each one decodes to.
_PAYLOAD: dict[FrameType, struct.Struct] = {
    FrameType.WHEELS: struct.Struct("<hh"),
    FrameType.STOP: struct.Struct("<"),
    FrameType.STOP_ALL: struct.Struct("<"),
    FrameType.ACK: struct.Struct("<BB"),
    FrameType.TELEMETRY: struct.Struct("<hhHB"),
}


FLEET_HEAD = struct.Struct("<HH")  # ttl_ms, slot mask (bit a = robot a has a slot)
FLEET_SLOT = struct.Struct("<hh")  # left, right of one robot, in ascending address order


def raw_size(kind: FrameType, robots: int = MAX_ADDRESS + 1) -> int:
    """Bytes of a frame before COBS: header + payload + CRC (``robots`` slots for FLEET)."""
    if kind == FrameType.FLEET:
        return HEADER.size + FLEET_HEAD.size + robots * FLEET_SLOT.size + CRC.size
    return HEADER.size + _PAYLOAD[kind].size + CRC.size


def wire_size(kind: FrameType, robots: int = MAX_ADDRESS + 1) -> int:
    """Bytes of a frame on the wire: COBS adds one byte (frames < 254 bytes), plus delimiter."""
    return raw_size(kind, robots) + 1 + len(DELIMITER)


_FIXED = [k for k in FrameType if k != FrameType.FLEET]
MAX_RAW = max(raw_size(k) for k in _FIXED)
MAX_WIRE = max(wire_size(k) for k in _FIXED)
MAX_ENCODED = MAX_WIRE - len(DELIMITER)
"""Longest COBS chunk of a fixed-size frame: a longer chunk is dropped unread unless its
control byte (the chunk's second byte) says ``fleet``."""
MAX_ENCODED_FLEET = wire_size(FrameType.FLEET) - len(DELIMITER)
"""Longest COBS chunk of any frame (a fleet frame of 16 slots): the decoder's buffer bound."""

if MAX_WIRE > RADIO_PAYLOAD:  # pragma: no cover - a layout change that breaks the radio
    raise RuntimeError(f"frames of {MAX_WIRE} B exceed the {RADIO_PAYLOAD} B radio payload")


def _may_be_fleet(chunk: bytes | bytearray) -> bool:
    """A chunk longer than MAX_ENCODED can only be a fleet frame: its control byte (the
    first raw byte, never 0, so right after the COBS code byte) has type FLEET."""
    return len(chunk) > 1 and chunk[1] & _TYPE_MASK == FrameType.FLEET


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection, no xor-out)."""
    return binascii.crc_hqx(data, CRC_INIT)


def pwm_from_u(u: float) -> int:
    """Normalised wheel command u in [-1, 1] -> signed PWM, nearest integer of u * 32767.

    Raises FrameError for a non-finite u: the caller must turn that into a ``stop``, never
    into a number on the wire. Values outside [-1, 1] saturate.
    """
    if not math.isfinite(u):
        raise FrameError("u", f"not finite ({u!r})")
    return round(max(-1.0, min(1.0, float(u))) * PWM_MAX)


def u_from_pwm(pwm: int) -> float:
    """Signed PWM -> normalised wheel command (what the firmware applies)."""
    return pwm / PWM_MAX


def _check_byte(name: str, value: int, hi: int = 0xFF) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= hi:
        raise FrameError(name, f"must be an integer 0..{hi}, got {value!r}")


def _check_pwm(name: str, value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not -PWM_MAX <= value <= PWM_MAX:
        raise FrameError(name, f"must be an integer -{PWM_MAX}..{PWM_MAX}, got {value!r}")


def _parts(frame: Frame) -> tuple[int, int, int, bytes]:
    """(control byte, address byte, seq, payload) of a frame, checking every field."""
    if not isinstance(frame, Wheels | Stop | StopAll | Fleet | Ack | Telemetry):
        raise FrameError("frame", f"not a frame: {type(frame).__name__}")
    _check_byte("seq", frame.seq)
    if isinstance(frame, Wheels):
        _check_byte("addr", frame.addr, MAX_ADDRESS)
        _check_pwm("left", frame.left)
        _check_pwm("right", frame.right)
        payload = _PAYLOAD[FrameType.WHEELS].pack(frame.left, frame.right)
        return FrameType.WHEELS | (_REPLY if frame.reply else 0), frame.addr, frame.seq, payload
    if isinstance(frame, Stop):
        _check_byte("addr", frame.addr, MAX_ADDRESS)
        return FrameType.STOP | (_REPLY if frame.reply else 0), frame.addr, frame.seq, b""
    if isinstance(frame, StopAll):
        return FrameType.STOP_ALL, BROADCAST, frame.seq, b""
    if isinstance(frame, Fleet):
        return FrameType.FLEET, BROADCAST, frame.seq, _fleet_payload(frame)
    if isinstance(frame, Ack):
        _check_byte("addr", frame.addr, MAX_ADDRESS)
        _check_byte("acked_seq", frame.acked_seq)
        _check_status(frame.status)
        payload = _PAYLOAD[FrameType.ACK].pack(frame.acked_seq, frame.status)
        return _UP | FrameType.ACK, frame.addr, frame.seq, payload
    if isinstance(frame, Telemetry):
        _check_byte("addr", frame.addr, MAX_ADDRESS)
        _check_pwm("left", frame.left)
        _check_pwm("right", frame.right)
        _check_byte("battery_mv", frame.battery_mv, 0xFFFF)
        _check_status(frame.status)
        payload = _PAYLOAD[FrameType.TELEMETRY].pack(
            frame.left, frame.right, frame.battery_mv, frame.status
        )
        return _UP | FrameType.TELEMETRY, frame.addr, frame.seq, payload
    raise AssertionError("unreachable")  # pragma: no cover


def _fleet_payload(frame: Fleet) -> bytes:
    _check_byte("ttl_ms", frame.ttl_ms, 0xFFFF)
    if frame.ttl_ms == 0:
        raise FrameError("ttl_ms", "must be 1..65535 ms, got 0")
    if not isinstance(frame.wheels, tuple) or not frame.wheels:
        raise FrameError("wheels", "must be a non-empty tuple of (addr, left, right)")
    mask, last, pwms = 0, -1, []
    for item in frame.wheels:
        # the usual slot (plain ints in range, ascending) checked in one expression; any
        # other goes through _fleet_slot, which names what is wrong
        if (type(item) is tuple and len(item) == 3 and type(item[0]) is int
                and last < item[0] <= MAX_ADDRESS and type(item[1]) is int
                and -PWM_MAX <= item[1] <= PWM_MAX and type(item[2]) is int
                and -PWM_MAX <= item[2] <= PWM_MAX):  # fmt: skip
            addr, left, right = item
        else:
            addr, left, right = _fleet_slot(item, last)
        last, mask = addr, mask | (1 << addr)
        pwms += (left, right)
    # the slots' (left, right) pairs packed at once: FLEET_SLOT after FLEET_SLOT
    return FLEET_HEAD.pack(frame.ttl_ms, mask) + struct.pack(f"<{len(pwms)}h", *pwms)


def _fleet_slot(item: object, last: int) -> tuple[int, int, int]:
    """One fleet slot ``(addr, left, right)`` checked field by field (FrameError names the
    first wrong one); ``last``: the address of the slot before (they must ascend)."""
    if not isinstance(item, tuple) or len(item) != 3:
        raise FrameError("wheels", f"slot {item!r} is not (addr, left, right)")
    addr, left, right = item
    _check_byte("addr", addr, MAX_ADDRESS)
    if addr <= last:
        raise FrameError("wheels", "addresses must be strictly ascending")
    _check_pwm("left", left)
    _check_pwm("right", right)
    return addr, left, right


def _decode_fleet(addr: int, seq: int, payload: bytes) -> Fleet:
    if addr != BROADCAST:
        raise FrameError("addr", f"FLEET to 0x{addr:02X} (must be broadcast 0xFF)")
    if len(payload) < FLEET_HEAD.size:
        raise FrameError("length", f"FLEET payload of {len(payload)} bytes")
    ttl_ms, mask = FLEET_HEAD.unpack_from(payload)
    addrs = [a for a in range(MAX_ADDRESS + 1) if mask >> a & 1]
    if len(payload) != FLEET_HEAD.size + len(addrs) * FLEET_SLOT.size:
        raise FrameError("length", f"FLEET payload of {len(payload)} bytes for mask 0x{mask:04X}")
    if not addrs:
        raise FrameError("mask", "FLEET without any slot")
    if ttl_ms == 0:
        raise FrameError("ttl_ms", "FLEET with a ttl of 0 ms")
    wheels = []
    for i, a in enumerate(addrs):
        left, right = FLEET_SLOT.unpack_from(payload, FLEET_HEAD.size + i * FLEET_SLOT.size)
        if -PWM_MAX - 1 in (left, right):
            raise FrameError("pwm", "-32768 is not a valid PWM")
        wheels.append((a, left, right))
    return Fleet(seq, ttl_ms, tuple(wheels))


def _check_status(status: int) -> None:
    _check_byte("status", status)
    if status & ~_STATUS_ALL:
        raise FrameError("status", f"reserved bits set in 0x{status:02X}")


def encode_raw(frame: Frame) -> bytes:
    """Header + payload + CRC, before COBS (what the CRC protects; shown in PROTOCOL.md)."""
    ctl, addr, seq, payload = _parts(frame)
    body = HEADER.pack(_VERSION_BITS | ctl, addr, seq) + payload
    return body + CRC.pack(crc16(body))


def encode(frame: Frame) -> bytes:
    """The bytes to put on the wire for ``frame``: COBS(raw) followed by the 0x00 delimiter."""
    return cobs.encode(encode_raw(frame)) + DELIMITER


def decode_raw(raw: bytes) -> Frame:
    """Parses header + payload + CRC (un-stuffed). Raises FrameError naming the bad field."""
    if len(raw) < HEADER.size + CRC.size:
        raise FrameError("length", f"{len(raw)} bytes is shorter than header + crc")
    body, (crc,) = raw[: -CRC.size], CRC.unpack(raw[-CRC.size :])
    if crc16(body) != crc:
        raise FrameError("crc", f"0x{crc:04X} received, 0x{crc16(body):04X} computed")
    ctl, addr, seq = HEADER.unpack_from(body)
    if ctl >> 6 != VERSION:
        raise FrameError("version", f"{ctl >> 6} (expected {VERSION})")
    try:
        kind = FrameType(ctl & _TYPE_MASK)
    except ValueError:
        raise FrameError("type", f"unknown type 0x{ctl & _TYPE_MASK:X}") from None
    up = bool(ctl & _UP)
    if up != (kind >= FrameType.ACK):
        raise FrameError("direction", f"{kind.name} with direction bit {int(up)}")
    reply = bool(ctl & _REPLY)
    if reply and kind not in (FrameType.WHEELS, FrameType.STOP):
        raise FrameError("reply", f"reply bit set on {kind.name}")
    payload = body[HEADER.size :]
    if kind == FrameType.FLEET:
        return _decode_fleet(addr, seq, payload)
    layout = _PAYLOAD[kind]
    if len(payload) != layout.size:
        raise FrameError("length", f"{kind.name} payload of {len(payload)} bytes")
    if kind == FrameType.STOP_ALL:
        if addr != BROADCAST:
            raise FrameError("addr", f"STOP_ALL to 0x{addr:02X} (must be broadcast 0xFF)")
        return StopAll(seq)
    if addr > MAX_ADDRESS:
        raise FrameError("addr", f"0x{addr:02X} is not a 4-bit robot address")
    values = layout.unpack(payload)
    if kind == FrameType.WHEELS:
        left, right = values
        if -PWM_MAX - 1 in (left, right):
            raise FrameError("pwm", "-32768 is not a valid PWM")
        return Wheels(addr, seq, left, right, reply)
    if kind == FrameType.STOP:
        return Stop(addr, seq, reply)
    if kind == FrameType.ACK:
        acked, status = values
        _check_decoded_status(status)
        return Ack(addr, seq, acked, status)
    left, right, battery_mv, status = values
    if -PWM_MAX - 1 in (left, right):
        raise FrameError("pwm", "-32768 is not a valid PWM")
    _check_decoded_status(status)
    return Telemetry(addr, seq, left, right, battery_mv, status)


def _check_decoded_status(status: int) -> None:
    if status & ~_STATUS_ALL:
        raise FrameError("status", f"reserved bits set in 0x{status:02X}")


def decode_chunk(chunk: bytes) -> Frame:
    """One COBS chunk (the bytes between two delimiters) -> frame, or FrameError.

    Only canonical encodings are accepted: ``encode(frame)[:-1] == chunk`` for the result.
    """
    if len(chunk) > MAX_ENCODED_FLEET or (len(chunk) > MAX_ENCODED and not _may_be_fleet(chunk)):
        raise FrameError("length", f"{len(chunk)} stuffed bytes exceed {MAX_ENCODED}")
    try:
        raw = cobs.decode(chunk)
    except cobs.DecodeError as exc:
        raise FrameError("cobs", str(exc)) from None
    frame = decode_raw(raw)
    if cobs.encode(raw) != chunk:
        raise FrameError("cobs", "non-canonical stuffing")
    return frame


@dataclass(slots=True)
class DecoderStats:
    """What the decoder saw; every byte ends up in exactly one of frames or an error count."""

    frames: int = 0
    bytes: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    malformed: int = 0  # CRC good but a field invalid (version, type, length, addr, ...)
    overflows: int = 0  # chunks longer than any frame, dropped without buffering
    last_error: str | None = None

    def as_dict(self) -> dict[str, int | str | None]:
        return {
            "frames": self.frames,
            "bytes": self.bytes,
            "crc_errors": self.crc_errors,
            "cobs_errors": self.cobs_errors,
            "malformed": self.malformed,
            "overflows": self.overflows,
            "last_error": self.last_error,
        }


@dataclass(slots=True)
class FrameDecoder:
    """Incremental decoder: ``feed(bytes) -> [frames]``; survives any byte stream.

    Bytes accumulate up to MAX_ENCODED (MAX_ENCODED_FLEET for a chunk whose control byte
    says fleet); a longer run without a delimiter is garbage, counted once and skipped until
    the next 0x00, so memory stays bounded whatever arrives. Empty
    chunks (repeated delimiters) are idle fill and count as nothing.
    """

    stats: DecoderStats = field(default_factory=DecoderStats)
    _buf: bytearray = field(default_factory=bytearray)
    _overflow: bool = False

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        self.stats.bytes += len(data)
        start = 0
        while True:
            end = data.find(0, start)
            if end < 0:
                self._append(data[start:])
                return frames
            self._append(data[start:end])
            start = end + 1
            if self._overflow:
                self._overflow = False
                continue
            if not self._buf:
                continue
            chunk = bytes(self._buf)
            self._buf.clear()
            try:
                frames.append(decode_chunk(chunk))
            except FrameError as exc:
                self._count(exc)
            else:
                self.stats.frames += 1

    def _append(self, data: bytes) -> None:
        if self._overflow or not data:
            return
        n = len(self._buf) + len(data)
        if n > MAX_ENCODED and (
            n > MAX_ENCODED_FLEET or not _may_be_fleet(self._buf[:2] + data[:2])
        ):
            self._buf.clear()
            self._overflow = True
            self.stats.overflows += 1
            self.stats.last_error = f"length: more than {MAX_ENCODED} bytes without delimiter"
            return
        self._buf += data

    def _count(self, exc: FrameError) -> None:
        self.stats.last_error = str(exc)
        if exc.field == "crc":
            self.stats.crc_errors += 1
        elif exc.field == "cobs":
            self.stats.cobs_errors += 1
        else:
            self.stats.malformed += 1

    def reset(self) -> None:
        """Forget a partial chunk (after a port reopen: its head is gone)."""
        self._buf.clear()
        self._overflow = False


_TYPE_NAMES: dict[type, str] = {
    Wheels: "wheels",
    Stop: "stop",
    StopAll: "stop_all",
    Fleet: "fleet",
    Ack: "ack",
    Telemetry: "telemetry",
}
_CLASSES = {name: cls for cls, name in _TYPE_NAMES.items()}


def frame_to_dict(frame: Frame) -> dict[str, int | bool | str]:
    """A frame as plain JSON-ready data, ``{"type": "wheels", "addr": 3, ...}`` (the form of
    radio/test_vectors.json)."""
    out: dict[str, int | bool | str] = {"type": _TYPE_NAMES[type(frame)]}
    for name in frame.__slots__:  # type: ignore[union-attr]
        value = getattr(frame, name)
        out[name] = [list(w) for w in value] if name == "wheels" else value
    return out


def frame_from_dict(data: dict[str, object]) -> Frame:
    """Inverse of ``frame_to_dict``; raises FrameError naming an unknown type or field."""
    kind = data.get("type")
    cls = _CLASSES.get(kind)  # type: ignore[arg-type]
    if cls is None:
        raise FrameError("type", f"unknown frame type {kind!r}")
    fields = {k: v for k, v in data.items() if k != "type"}
    unknown = set(fields) - set(cls.__slots__)
    if unknown:
        raise FrameError(sorted(unknown)[0], f"not a field of {kind}")
    if cls is Fleet and isinstance(fields.get("wheels"), list):
        fields["wheels"] = tuple(tuple(w) if isinstance(w, list) else w for w in fields["wheels"])
    try:
        return cls(**fields)
    except TypeError as exc:
        raise FrameError(kind, str(exc)) from None

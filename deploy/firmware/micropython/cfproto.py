"""cellfleet radio protocol for the robot's MCU (MicroPython; also runs on CPython for tests).

The same wire format as radio/codec.py (radio/PROTOCOL.md), written for a small board: no
allocation per byte, a fixed 13-byte receive buffer, CRC-16 and COBS by hand because
MicroPython has neither ``binascii.crc_hqx`` nor the ``cobs`` package. The host codec uses the
libraries; both are checked against radio/test_vectors.json.

Decoded frames are tuples ``(kind, addr, seq, reply, values)``: ``kind`` one of the T_*
constants, ``addr`` 0..15 (0xFF for stop-all and fleet), ``values`` a tuple of the payload
fields; for a fleet frame ``(ttl_ms, ((addr, left, right), ...))`` (``fleet_slot`` finds a
robot's own).
"""

try:
    import ustruct as struct  # MicroPython
except ImportError:  # CPython (tests)
    import struct

VERSION = 1
BROADCAST = 0xFF
T_WHEELS = 0x1
T_STOP = 0x2
T_STOP_ALL = 0x3
T_FLEET = 0x5  # extension 1: one broadcast frame with a slot per robot
T_ACK = 0x8
T_TELEMETRY = 0x9
UP = 0x20
REPLY = 0x10
ST_TIMED_OUT = 0x01
ST_LOW_BATTERY = 0x02
ST_ALL = 0x03
PWM_MAX = 32767

# Payload struct format and size per type.
PAYLOAD = {
    T_WHEELS: ("<hh", 4),
    T_STOP: ("", 0),
    T_STOP_ALL: ("", 0),
    T_ACK: ("<BB", 2),
    T_TELEMETRY: ("<hhHB", 7),
}
MAX_ENCODED = 13  # longest stuffed fixed-size frame (telemetry): 3 + 7 + 2 raw, +1 COBS
MAX_ENCODED_FLEET = 74  # longest stuffed fleet frame (16 slots): 3 + 4 + 64 + 2 raw, +1 COBS


def may_be_fleet(ctl):
    """A chunk longer than MAX_ENCODED is kept only if its control byte says fleet."""
    return ctl & 0x0F == T_FLEET


def crc16(data, crc=0xFFFF):
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no xor-out."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def cobs_encode(data):
    out = bytearray(1)
    code_at, code = 0, 1
    for byte in data:
        if byte == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(byte)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_decode(data):
    """Stuffed bytes (no delimiter) -> raw bytes, or None if malformed."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0 or i + code > n:
            return None
        out.extend(data[i + 1 : i + code])
        i += code
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode(kind, addr, seq, values=(), reply=False):
    """Wire bytes (COBS + 0x00) of one frame. The robot only encodes ACK and TELEMETRY."""
    ctl = (VERSION << 6) | kind
    if kind >= T_ACK:
        ctl |= UP
    elif reply:
        ctl |= REPLY
    if kind == T_FLEET:  # values = (ttl_ms, ((addr, left, right), ...)): tests and tools
        mask, slots = 0, b""
        for a, left, right in values[1]:
            mask |= 1 << a
            slots += struct.pack("<hh", left, right)
        payload = struct.pack("<HH", values[0], mask) + slots
    else:
        fmt, _ = PAYLOAD[kind]
        payload = struct.pack(fmt, *values) if fmt else b""
    body = bytes((ctl, addr, seq)) + payload
    crc = crc16(body)
    raw = body + bytes((crc & 0xFF, crc >> 8))
    return cobs_encode(raw) + b"\x00"


def parse(chunk):
    """One stuffed chunk -> frame tuple, or None. Same rules as radio/codec.decode_chunk."""
    if len(chunk) > MAX_ENCODED_FLEET or (len(chunk) > MAX_ENCODED and not may_be_fleet(chunk[1])):
        return None
    raw = cobs_decode(chunk)
    if raw is None or len(raw) < 5:
        return None
    if cobs_encode(raw) != bytes(chunk):
        return None  # only canonical stuffing
    body = raw[:-2]
    if crc16(body) != raw[-2] | (raw[-1] << 8):
        return None
    ctl, addr, seq = body[0], body[1], body[2]
    if ctl >> 6 != VERSION:
        return None
    kind = ctl & 0x0F
    if kind not in PAYLOAD and kind != T_FLEET:
        return None
    up = bool(ctl & UP)
    if up != (kind >= T_ACK):
        return None
    reply = bool(ctl & REPLY)
    if reply and kind not in (T_WHEELS, T_STOP):
        return None
    if kind == T_FLEET:
        return parse_fleet(addr, seq, body[3:])
    fmt, size = PAYLOAD[kind]
    if len(body) - 3 != size:
        return None
    if kind == T_STOP_ALL:
        return (kind, addr, seq, False, ()) if addr == BROADCAST else None
    if addr > 15:
        return None
    values = struct.unpack(fmt, body[3:]) if fmt else ()
    if kind in (T_WHEELS, T_TELEMETRY) and (values[0] == -32768 or values[1] == -32768):
        return None
    if kind == T_ACK and values[1] & ~ST_ALL:
        return None
    if kind == T_TELEMETRY and values[3] & ~ST_ALL:
        return None
    return (kind, addr, seq, reply, values)


def parse_fleet(addr, seq, payload):
    """Fleet payload: ttl_ms uint16, slot mask uint16, then (left, right) int16 per set bit."""
    if addr != BROADCAST or len(payload) < 4:
        return None
    ttl_ms, mask = struct.unpack("<HH", payload[:4])
    n = 0
    for a in range(16):
        if mask >> a & 1:
            n += 1
    if n == 0 or ttl_ms == 0 or len(payload) != 4 + 4 * n:
        return None
    slots = []
    i = 4
    for a in range(16):
        if mask >> a & 1:
            left, right = struct.unpack("<hh", payload[i : i + 4])
            if left == -32768 or right == -32768:
                return None
            slots.append((a, left, right))
            i += 4
    return (T_FLEET, addr, seq, False, (ttl_ms, tuple(slots)))


def fleet_slot(values, addr):
    """(left, right) for robot ``addr`` in a fleet frame's values, or None if it has no slot."""
    for a, left, right in values[1]:
        if a == addr:
            return (left, right)
    return None


class Decoder:
    """Incremental: ``feed(bytes)`` returns the list of valid frames; bounded buffer, resyncs
    at every 0x00, drops runs longer than any frame (longer than a fixed-size frame unless
    the control byte says fleet)."""

    def __init__(self):
        self.buf = bytearray(MAX_ENCODED_FLEET)
        self.n = 0
        self.overflow = False
        self.errors = 0

    def feed(self, data):
        frames = []
        for byte in data:
            if byte == 0:
                if not self.overflow and self.n:
                    frame = parse(bytes(self.buf[: self.n]))
                    if frame is None:
                        self.errors += 1
                    else:
                        frames.append(frame)
                self.n = 0
                self.overflow = False
            elif not self.overflow:
                if self.n == MAX_ENCODED_FLEET or (
                    self.n >= MAX_ENCODED and not may_be_fleet(self.buf[1])
                ):
                    self.overflow = True
                    self.errors += 1
                else:
                    self.buf[self.n] = byte
                    self.n += 1
        return frames

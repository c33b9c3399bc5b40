"""Fuzzing the radio decoder: random and mutated byte streams (well over 10^5 in total).

Properties: the decoder never raises; it never yields a frame that was not encoded into the
stream (garbage yields nothing, a mutated stream yields only original frames, in order); it
resynchronises (every frame the damage did not touch comes through); and the reference
firmware's decoder (deploy/firmware, written independently of the libraries) agrees with it.
Hypothesis draws the frames and the generator parameters; each example then fuzzes a batch of
streams from a seeded numpy Generator, so the volume is large and the runtime small.
"""

from __future__ import annotations

import bisect
import importlib.util
from pathlib import Path

import numpy as np
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from radio.codec import (
    MAX_ENCODED_FLEET,
    PWM_MAX,
    Ack,
    Fleet,
    Frame,
    FrameDecoder,
    Stop,
    StopAll,
    Telemetry,
    Wheels,
    crc16,
    decode_chunk,
    encode,
)

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location(
    "cfproto_fuzz", ROOT / "deploy" / "firmware" / "micropython" / "cfproto.py"
)
cfproto = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cfproto)

STREAMS = {"random": 0, "mutated": 0, "binary": 0, "crc_collisions": 0}  # streams fuzzed

FUZZ = settings(
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

addr = st.integers(0, 15)
seq = st.integers(0, 255)
pwm = st.integers(-PWM_MAX, PWM_MAX)
status = st.sampled_from([0, 1, 2, 3])
fleet_st = st.builds(
    Fleet,
    seq,
    st.integers(1, 0xFFFF),
    st.dictionaries(addr, st.tuples(pwm, pwm), min_size=1).map(
        lambda slots: tuple((a, *lr) for a, lr in sorted(slots.items()))
    ),
)
frames_st = st.one_of(
    st.builds(Wheels, addr, seq, pwm, pwm, st.booleans()),
    fleet_st,
    st.builds(Stop, addr, seq, st.booleans()),
    st.builds(StopAll, seq),
    st.builds(Ack, addr, seq, seq, status),
    st.builds(Telemetry, addr, seq, pwm, pwm, st.integers(0, 0xFFFF), status),
)


def feed_in_pieces(decoder: FrameDecoder, stream: bytes, rng: np.random.Generator) -> list:
    out = []
    i = 0
    while i < len(stream):
        n = int(rng.integers(1, 24))
        out += decoder.feed(stream[i : i + n])
        i += n
    return out


def firmware_frames(stream: bytes) -> list[Frame]:
    """The reference firmware's decoder, its tuples mapped to codec frames."""
    out: list[Frame] = []
    for kind, a, s, reply, v in cfproto.Decoder().feed(stream):
        if kind == cfproto.T_WHEELS:
            out.append(Wheels(a, s, v[0], v[1], reply))
        elif kind == cfproto.T_STOP:
            out.append(Stop(a, s, reply))
        elif kind == cfproto.T_STOP_ALL:
            out.append(StopAll(s))
        elif kind == cfproto.T_FLEET:
            out.append(Fleet(s, v[0], v[1]))
        elif kind == cfproto.T_ACK:
            out.append(Ack(a, s, v[0], v[1]))
        else:
            out.append(Telemetry(a, s, v[0], v[1], v[2], v[3]))
    return out


def assert_no_fabrication(stream: bytes, got: list[Frame]) -> None:
    """Every frame yielded is one whose exact encoding is a delimited chunk of the stream."""
    padded = b"\x00" + stream
    for frame in got:
        assert b"\x00" + encode(frame) in padded, frame


def garbage(rng: np.random.Generator, n: int, zero_p: float) -> bytes:
    data = rng.integers(1, 256, size=n, dtype=np.uint8)
    data[rng.random(n) < zero_p] = 0
    return data.tobytes()


@settings(FUZZ, max_examples=40)
@given(
    seed=st.integers(0, 2**32 - 1),
    zero_p=st.floats(0.0, 0.4),
    max_garbage=st.integers(1, 120),
    frames=st.lists(frames_st, min_size=0, max_size=6),
)
def fuzz_garbage_with_embedded_frames(seed, zero_p, max_garbage, frames):
    """1500 streams per example: garbage runs, each valid frame preceded by a delimiter.
    The decoder yields exactly the embedded frames, in order, whatever the garbage."""
    rng = np.random.default_rng(seed)
    encoded = [encode(f) for f in frames]
    for k in range(1500):
        parts, expected = [], []
        for f, wire in zip(frames, encoded, strict=True):
            if rng.random() < 0.8:
                parts += [garbage(rng, int(rng.integers(0, max_garbage)), zero_p), b"\x00"]
                parts.append(wire)
                expected.append(f)
        parts.append(garbage(rng, int(rng.integers(0, max_garbage)), zero_p))
        stream = b"".join(parts)
        decoder = FrameDecoder()
        got = feed_in_pieces(decoder, stream, rng)
        assert got == expected
        assert_no_fabrication(stream, got)
        assert decoder.stats.frames == len(expected)
        if k % 16 == 0:
            assert firmware_frames(stream) == got
    STREAMS["random"] += 1500


@settings(FUZZ, max_examples=2000)
@given(st.lists(st.binary(max_size=90), max_size=24))
def fuzz_hypothesis_binary_streams(chunks):
    """Hypothesis' own byte strings (edge values, repeats), joined with delimiters."""
    stream = b"\x00".join(chunks)
    got = FrameDecoder().feed(stream)
    assert_no_fabrication(stream, got)
    for frame in got:  # only canonical, checked frames: re-encoding is their chunk
        assert decode_chunk(encode(frame)[:-1]) == frame
    assert firmware_frames(stream) == got
    STREAMS["binary"] += 1


def mutate(
    stream: bytes, spans_end: list[int], rng: np.random.Generator, n_mut: int
) -> tuple[bytes, set[int]]:
    """Applies n_mut random mutations (flip, substitute, insert byte or run, delete,
    truncate) in original coordinates; returns the result and the frames they touched."""
    buf = bytearray(stream)
    touched: set[int] = set()
    ops: dict[int, int] = {}  # one mutation per position, so positions stay original
    for _ in range(n_mut):
        op = int(rng.integers(6))
        ops.setdefault(int(rng.integers(len(stream) + (1 if op in (2, 3) else 0))), op)
    for pos, op in sorted(ops.items(), reverse=True):
        frame = bisect.bisect_left(spans_end, pos)  # frame whose span holds pos
        is_delim = frame < len(spans_end) and spans_end[frame] == pos
        if op == 0 and pos < len(buf):  # bit flip
            buf[pos] ^= 1 << int(rng.integers(8))
        elif op == 1 and pos < len(buf):  # substitute any byte (0 included)
            buf[pos] = int(rng.integers(256))
        elif op == 2:  # insert one byte
            buf.insert(pos, int(rng.integers(256)))
            is_delim = False
        elif op == 3:  # insert a garbage run
            buf[pos:pos] = rng.integers(
                0, 256, size=int(rng.integers(1, 20)), dtype=np.uint8
            ).tobytes()
            is_delim = False
        elif op == 4 and pos < len(buf):  # delete
            del buf[pos]
        elif op == 5:  # truncate: everything from pos on is gone
            del buf[pos:]
            touched.update(range(frame, len(spans_end)))
        touched.add(frame)
        if is_delim:
            touched.add(frame + 1)  # the delimiter is gone: the next frame merges in
    return bytes(buf), touched


@settings(FUZZ, max_examples=50)
@given(
    frames=st.lists(frames_st, min_size=1, max_size=12, unique=True),
    seed=st.integers(0, 2**32 - 1),
    max_mut=st.integers(1, 4),
)
def fuzz_mutated_streams(frames, seed, max_mut):
    """1000 mutants per example of a valid stream: original frames come out in order, every
    frame the mutations did not touch is recovered, and nothing else comes out except a
    damaged frame whose damage CRC-16 cannot see (the mutation wrote a valid encoding):
    those are confirmed by the independent firmware decoder and counted."""
    rng = np.random.default_rng(seed)
    wires = [encode(f) for f in frames]
    stream = b"".join(wires)
    spans_end = list(np.cumsum([len(w) for w in wires]) - 1)  # index of each delimiter
    originals = set(frames)
    for k in range(1000):
        mutant, touched = mutate(stream, spans_end, rng, int(rng.integers(1, max_mut + 1)))
        decoder = FrameDecoder()
        got = feed_in_pieces(decoder, mutant, rng)
        assert_no_fabrication(mutant, got)
        foreign = [g for g in got if g not in originals]
        if foreign:
            STREAMS["crc_collisions"] += len(foreign)
            assert firmware_frames(mutant) == got  # a real collision, not a decoder bug
        # original frames in their order (a subsequence of the originals)
        it = iter(frames)
        assert all(any(g == f for f in it) for g in got if g in originals), (mutant.hex(), got)
        # resynchronisation: untouched frames all survive
        kept = set(got)
        for i, f in enumerate(frames):
            if i not in touched:
                assert f in kept, (i, touched, mutant.hex())
        if k % 16 == 0:
            assert firmware_frames(mutant) == got
    STREAMS["mutated"] += 1000


@settings(FUZZ, max_examples=500)
@given(frames_st)
def test_roundtrip_every_frame(frame):
    wire = encode(frame)
    assert FrameDecoder().feed(wire) == [frame]
    assert firmware_frames(wire) == [frame]
    assert wire.count(0) == 1 and wire[-1] == 0
    if isinstance(frame, Fleet):  # the one frame allowed to span radio packets
        assert len(wire) == 11 + 4 * len(frame.wheels) <= 75
    else:
        assert len(wire) <= 32


def _run(fuzz, kind: str, at_least: int) -> None:
    before = STREAMS[kind]
    fuzz()
    assert STREAMS[kind] - before >= at_least, STREAMS


def test_garbage_with_embedded_frames():
    _run(fuzz_garbage_with_embedded_frames, "random", 40 * 1500)


def test_mutated_streams():
    before = STREAMS["crc_collisions"]
    _run(fuzz_mutated_streams, "mutated", 50 * 1000)
    # CRC-16 + the layout checks let through ~2e-6 of multi-byte corruptions (measured on
    # 10^6); a decoder that skipped a check would let through orders of magnitude more.
    assert STREAMS["crc_collisions"] - before <= 5, STREAMS


def test_hypothesis_binary_streams():
    _run(fuzz_hypothesis_binary_streams, "binary", 2000)


# 60 000 random + 50 000 mutated + 2 000 hypothesis streams: over 10^5 in total.


@settings(FUZZ, max_examples=300)
@given(
    seq=seq,
    body=st.binary(min_size=0, max_size=90),
    ctl=st.sampled_from([0x45, 0x55, 0x65, 0x05, 0x85]),
    addr_byte=st.sampled_from([0xFF, 0x00, 0x0F]),
    seed=st.integers(0, 2**32 - 1),
)
def test_fleet_shaped_garbage(seq, body, ctl, addr_byte, seed):
    """Chunks whose control byte says fleet (of any version/direction) and whose payload is
    arbitrary, with a valid CRC half of the time: the decoder yields only frames it could
    have encoded, never buffers more than a fleet frame, and the firmware agrees."""
    rng = np.random.default_rng(seed)
    raw = bytes((ctl, addr_byte, seq)) + body
    crc = crc16(raw) if rng.random() < 0.5 else int(rng.integers(0, 0x10000))
    stream = b"\x00" + cobs.encode(raw + crc.to_bytes(2, "little")) + b"\x00"
    decoder = FrameDecoder()
    got = feed_in_pieces(decoder, stream, rng)
    assert len(decoder._buf) <= MAX_ENCODED_FLEET
    assert_no_fabrication(stream, got)
    assert firmware_frames(stream) == got
    for frame in got:
        assert isinstance(frame, Fleet) and decode_chunk(encode(frame)[:-1]) == frame

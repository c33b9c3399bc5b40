"""Radio codec and scheduler (pure cores) against the shared test vectors and the protocol's
rules; the reference firmware's protocol module is held to the same vectors."""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
from pathlib import Path

import pytest

from radio.codec import (
    MAX_ENCODED,
    MAX_ENCODED_FLEET,
    MAX_WIRE,
    RADIO_PAYLOAD,
    Ack,
    Fleet,
    FrameDecoder,
    FrameError,
    FrameType,
    Stop,
    StopAll,
    Telemetry,
    Wheels,
    crc16,
    decode_chunk,
    encode,
    encode_raw,
    frame_from_dict,
    frame_to_dict,
    pwm_from_u,
    wire_size,
)
from radio.scheduler import (
    CapacityError,
    ConfigError,
    Scheduler,
    assign_addresses,
    check_capacity,
    parse_command,
)

ROOT = Path(__file__).resolve().parents[2]
VECTORS = json.loads((ROOT / "radio" / "test_vectors.json").read_text())


def load_firmware_proto():
    path = ROOT / "deploy" / "firmware" / "micropython" / "cfproto.py"
    spec = importlib.util.spec_from_file_location("cfproto", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


cfproto = load_firmware_proto()


# -- vectors: host codec ------------------------------------------------------------------
@pytest.mark.parametrize("case", VECTORS["crc"]["check"], ids=lambda c: c["data"][:12])
def test_crc_check_values(case):
    assert crc16(bytes.fromhex(case["data"])) == int(case["crc"], 16)
    assert cfproto.crc16(bytes.fromhex(case["data"])) == int(case["crc"], 16)


@pytest.mark.parametrize("case", VECTORS["frames"], ids=lambda c: c["name"][:40])
def test_vector_frames_encode_and_decode(case):
    frame = frame_from_dict(case["frame"])
    assert encode_raw(frame).hex() == case["raw"]
    assert encode(frame).hex() == case["wire"]
    wire = bytes.fromhex(case["wire"])
    assert FrameDecoder().feed(wire) == [frame]
    assert frame_to_dict(frame) == case["frame"]
    slots = len(frame.wheels) if isinstance(frame, Fleet) else 16
    assert len(wire) == wire_size(FrameType(cfproto.parse(wire[:-1])[0]), slots)


@pytest.mark.parametrize("case", VECTORS["invalid"], ids=lambda c: c["name"][:40])
def test_vector_invalid_chunks_rejected_naming_field(case):
    wire = bytes.fromhex(case["wire"])
    with pytest.raises(FrameError) as info:
        decode_chunk(wire[:-1])
    assert info.value.field == case["field"]
    decoder = FrameDecoder()
    assert decoder.feed(wire) == []
    assert decoder.stats.frames == 0
    errors = decoder.stats
    assert errors.crc_errors + errors.cobs_errors + errors.malformed + errors.overflows == 1


def test_vector_stream_resynchronises():
    wire = bytes.fromhex(VECTORS["stream"]["wire"])
    expected = [frame_from_dict(d) for d in VECTORS["stream"]["frames"]]
    assert FrameDecoder().feed(wire) == expected
    # byte by byte gives the same frames: the decoder is incremental
    decoder = FrameDecoder()
    got = [f for i in range(len(wire)) for f in decoder.feed(wire[i : i + 1])]
    assert got == expected
    assert decoder.stats.crc_errors == 1 and decoder.stats.overflows == 1


@pytest.mark.parametrize("case", VECTORS["pwm_from_u"], ids=lambda c: str(c["u"]))
def test_pwm_mapping(case):
    assert pwm_from_u(case["u"]) == case["pwm"]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_pwm_refuses_non_finite(bad):
    with pytest.raises(FrameError, match="u: not finite"):
        pwm_from_u(bad)


# -- vectors: reference firmware -------------------------------------------------------------
def _firmware_tuple_to_dict(t):
    kind, addr, seq, reply, values = t
    if kind == cfproto.T_WHEELS:
        return {
            "type": "wheels",
            "addr": addr,
            "seq": seq,
            "left": values[0],
            "right": values[1],
            "reply": reply,
        }
    if kind == cfproto.T_STOP:
        return {"type": "stop", "addr": addr, "seq": seq, "reply": reply}
    if kind == cfproto.T_STOP_ALL:
        return {"type": "stop_all", "seq": seq}
    if kind == cfproto.T_FLEET:
        return {
            "type": "fleet",
            "seq": seq,
            "ttl_ms": values[0],
            "wheels": [list(w) for w in values[1]],
        }
    if kind == cfproto.T_ACK:
        return {
            "type": "ack",
            "addr": addr,
            "seq": seq,
            "acked_seq": values[0],
            "status": values[1],
        }
    return {
        "type": "telemetry",
        "addr": addr,
        "seq": seq,
        "left": values[0],
        "right": values[1],
        "battery_mv": values[2],
        "status": values[3],
    }


@pytest.mark.parametrize("case", VECTORS["frames"], ids=lambda c: c["name"][:40])
def test_firmware_decodes_vectors(case):
    frames = cfproto.Decoder().feed(bytes.fromhex(case["wire"]))
    assert [_firmware_tuple_to_dict(f) for f in frames] == [case["frame"]]


@pytest.mark.parametrize("case", VECTORS["frames"], ids=lambda c: c["name"][:40])
def test_firmware_encodes_vectors(case):
    d = case["frame"]
    kind = {"wheels": 1, "stop": 2, "stop_all": 3, "fleet": 5, "ack": 8, "telemetry": 9}[d["type"]]
    values = {
        "wheels": lambda: (d["left"], d["right"]),
        "fleet": lambda: (d["ttl_ms"], tuple(tuple(w) for w in d["wheels"])),
        "ack": lambda: (d["acked_seq"], d["status"]),
        "telemetry": lambda: (d["left"], d["right"], d["battery_mv"], d["status"]),
    }.get(d["type"], lambda: ())()
    wire = cfproto.encode(kind, d.get("addr", 0xFF), d["seq"], values, d.get("reply", False))
    assert wire.hex() == case["wire"]


@pytest.mark.parametrize("case", VECTORS["invalid"], ids=lambda c: c["name"][:40])
def test_firmware_rejects_invalid_vectors(case):
    decoder = cfproto.Decoder()
    assert decoder.feed(bytes.fromhex(case["wire"])) == []
    assert decoder.errors == 1


def test_firmware_stream_vector():
    frames = cfproto.Decoder().feed(bytes.fromhex(VECTORS["stream"]["wire"]))
    assert [_firmware_tuple_to_dict(f) for f in frames] == VECTORS["stream"]["frames"]


# -- codec rules ------------------------------------------------------------------------------
def test_every_frame_fits_the_radio_payload():
    assert MAX_WIRE <= RADIO_PAYLOAD
    assert wire_size(FrameType.WHEELS) == 11


@pytest.mark.parametrize(
    ("frame", "field"),
    [
        (Wheels(16, 0, 0, 0), "addr"),
        (Wheels(-1, 0, 0, 0), "addr"),
        (Wheels(0, 256, 0, 0), "seq"),
        (Wheels(0, 0, 32768, 0), "left"),
        (Wheels(0, 0, 0, -32768), "right"),
        (Wheels(0, 0, 1.5, 0), "left"),
        (Stop(True, 0), "addr"),
        (Ack(0, 0, 300, 0), "acked_seq"),
        (Ack(0, 0, 0, 0x80), "status"),
        (Telemetry(0, 0, 0, 0, 70000, 0), "battery_mv"),
    ],
)
def test_encode_refuses_bad_fields(frame, field):
    with pytest.raises(FrameError) as info:
        encode(frame)
    assert info.value.field == field


def test_encode_refuses_non_frames():
    with pytest.raises(FrameError, match="frame: not a frame"):
        encode("wheels")  # type: ignore[arg-type]


def test_decoder_buffer_is_bounded():
    decoder = FrameDecoder()
    longest = 0
    for _ in range(1000):
        assert decoder.feed(b"\x01" * 7) == []
        longest = max(longest, len(decoder._buf))
    assert longest <= MAX_ENCODED and decoder.stats.overflows == 1
    # the next frame after the delimiter comes through
    assert decoder.feed(b"\x00" + encode(StopAll(9))) == [StopAll(9)]


def test_decoder_reset_drops_partial_frame():
    decoder = FrameDecoder()
    wire = encode(Stop(4, 1))
    decoder.feed(wire[:3])
    decoder.reset()
    assert decoder.feed(wire) == [Stop(4, 1)]


# -- scheduler --------------------------------------------------------------------------------
def cmd(rid, seq, t, u_left=0.5, u_right=-0.5, ttl_ms=200.0):
    return {
        "rid": rid,
        "seq": seq,
        "t": t,
        "t_frame": t - 0.01,
        "u_left": u_left,
        "u_right": u_right,
        "ttl_ms": ttl_ms,
    }


def test_capacity_16_robots_50hz_at_115200():
    budget = check_capacity(16, 50.0, 115200)
    assert budget.frame_bytes == 11
    assert budget.bits_per_s == 16 * 50 * 11 * 10
    assert budget.utilisation == pytest.approx(0.7639, abs=1e-4)


def test_capacity_refused_names_baud():
    with pytest.raises(CapacityError) as info:
        check_capacity(16, 50.0, 57600)
    assert info.value.field == "baud"
    assert "lower rate_hz to" in str(info.value)
    # half-duplex replies count when asked
    check_capacity(16, 50.0, 115200, reply_every=2)
    with pytest.raises(CapacityError):
        check_capacity(16, 50.0, 115200, reply_every=2, half_duplex=True)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"robots": 17, "rate_hz": 10.0, "baud": 115200}, "addresses"),
        ({"robots": 4, "rate_hz": math.nan, "baud": 115200}, "rate_hz"),
        ({"robots": 4, "rate_hz": 0.0, "baud": 115200}, "rate_hz"),
        ({"robots": 4, "rate_hz": 10.0, "baud": 0}, "baud"),
        ({"robots": 4, "rate_hz": 10.0, "baud": 115200, "max_utilisation": 1.5}, "max_utilisation"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ConfigError) as info:
        check_capacity(**kwargs)
    assert info.value.field == field


def test_addresses_validated():
    with pytest.raises(ConfigError, match=r"addresses\.2: address 1 already used by 1"):
        Scheduler({1: 1, 2: 1}, 50.0)
    with pytest.raises(ConfigError, match=r"addresses\.1: address 16"):
        Scheduler({1: 16}, 50.0)


def test_assign_addresses_splits_large_fleets():
    maps = assign_addresses(range(1, 41))
    assert [len(m) for m in maps] == [16, 16, 8]
    assert maps[1][17] == 0 and maps[2][40] == 7
    assert sorted(r for m in maps for r in m) == list(range(1, 41))


def test_round_robin_one_frame_per_robot_per_period():
    sched = Scheduler({10: 0, 11: 1, 12: 2, 13: 3}, rate_hz=50.0)
    sent = []
    t = 0.0
    k = 0
    while t < 1.0 - 1e-9:
        if k % 20 == 0:  # a fresh command per robot every period (20 ms), as a camera gives
            for rid in (10, 11, 12, 13):
                assert sched.submit(cmd(rid, k + 1, t, ttl_ms=10_000), now=t) == "accepted"
        sent += [(t, f) for f in sched.due(t)]
        t = round(t + 0.001, 9)
        k += 1
    counts = {a: sum(1 for _, f in sent if f.addr == a) for a in range(4)}
    assert counts == {0: 50, 1: 50, 2: 50, 3: 50}
    # every command went out the moment it arrived: one frame per robot per period
    assert all(round(t * 1000) % 20 == 0 for t, _ in sent)
    seqs = [f.seq for _, f in sent if f.addr == 2]  # per-address seq increments by one
    assert seqs == list(range(50))
    assert all(isinstance(f, Wheels) and f.left == 16384 for _, f in sent)


def test_keepalive_without_new_commands_is_evenly_spread():
    sched = Scheduler({10: 0, 11: 1, 12: 2, 13: 3}, rate_hz=50.0)
    for rid in (10, 11, 12, 13):
        assert sched.submit(cmd(rid, 1, 0.0, ttl_ms=10_000), now=0.0) == "accepted"
    sent = []
    for k in range(1000):
        t = k / 1000
        sent += [(t, f) for f in sched.due(t)]
    assert [t for t, _ in sent[:4]] == [0.0] * 4  # the fresh commands: at once
    for addr in range(4):  # then a keep-alive every other period, at the robot's own slot
        times = [t for t, f in sent if f.addr == addr][1:]
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert len(times) >= 23 and all(abs(g - 0.04) < 0.0015 for g in gaps), gaps
    assert all(isinstance(f, Wheels) for _, f in sent)


def test_ttl_expiry_sends_stop_within_one_period():
    sched = Scheduler({1: 0, 2: 1}, rate_hz=20.0)  # period 50 ms
    sched.submit(cmd(1, 1, 100.0, ttl_ms=120.0), now=0.0)
    timeline = []
    t = 0.0
    while t < 0.5:
        timeline += [(t, f) for f in sched.due(t) if f.addr == 0]
        t += 0.001
    first_stop = next(t for t, f in timeline if isinstance(f, Stop))
    assert all(isinstance(f, Wheels) for t, f in timeline if t <= 0.120)
    assert 0.120 < first_stop <= 0.120 + 0.050 + 1e-9
    assert all(isinstance(f, Stop) for t, f in timeline if t >= first_stop)
    state = sched.robot_states(0.5)[1]
    assert state["state"] == "stopped" and state["stop_reason"] == "ttl"
    assert state["ttl_stops"] == 1


def test_max_ttl_caps_long_ttl():
    sched = Scheduler({1: 0}, rate_hz=10.0, max_ttl_ms=300.0)
    sched.submit(cmd(1, 1, 0.0, ttl_ms=60_000.0), now=0.0)
    assert isinstance(sched.due(0.0)[0], Wheels)
    assert isinstance(sched.due(0.4)[0], Stop)
    assert sched.ttl_clamped == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_u_becomes_stop_and_is_counted(bad):
    sched = Scheduler({1: 0}, rate_hz=10.0)
    sched.submit(cmd(1, 1, 0.0), now=0.0)
    assert isinstance(sched.due(0.0)[0], Wheels)
    assert sched.submit(cmd(1, 2, 0.05, u_left=bad), now=0.05) == "nonfinite"
    frame = sched.due(0.1)[0]
    assert isinstance(frame, Stop)
    assert sched.nonfinite == 1


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"rid": "one"}, "rid"),
        ({"seq": -1}, "seq"),
        ({"t": math.nan}, "t"),
        ({"u_left": "fast"}, "u_left"),
        ({"ttl_ms": 0}, "ttl_ms"),
        ({"ttl_ms": math.inf}, "ttl_ms"),
        ({"u_right": True}, "u_right"),
        # every field a plain float or int, the values wrong (the type check's fast path)
        ({"t": math.inf}, "t"),
        ({"ttl_ms": -5.0}, "ttl_ms"),
        ({"ttl_ms": math.nan}, "ttl_ms"),
        ({"seq": True}, "seq"),
        ({"rid": 1.0}, "rid"),
    ],
)
def test_malformed_commands_name_the_field(patch, field):
    from radio.scheduler import CommandError

    with pytest.raises(CommandError) as info:
        parse_command(cmd(1, 1, 0.0) | patch)
    assert info.value.field == field


def test_int_numbers_parse_as_the_same_floats():
    """A command whose numbers are ints (a hand-written JSON) is the command of floats."""
    as_floats, _ = parse_command(cmd(1, 1, 2.0, u_left=1.0, ttl_ms=250.0) | {"t_frame": 2.0})
    as_ints, _ = parse_command(cmd(1, 1, 2, u_left=1, ttl_ms=250) | {"t_frame": 2})
    assert as_ints == as_floats and type(as_ints.t) is float and type(as_ints.ttl_ms) is float


def test_malformed_command_stops_only_that_robot():
    sched = Scheduler({1: 0, 2: 1}, rate_hz=10.0)
    sched.submit(cmd(1, 1, 0.0), now=0.0)
    sched.submit(cmd(2, 1, 0.0), now=0.0)
    assert sched.submit(cmd(1, 2, 0.01) | {"ttl_ms": "soon"}, now=0.01) == "rejected"
    frames = {f.addr: f for t in (0.02, 0.07) for f in sched.due(t)}
    assert isinstance(frames[0], Stop) and isinstance(frames[1], Wheels)
    assert sched.rejected == 1 and sched.last_reject.startswith("ttl_ms:")


def test_missing_field_rejected_and_objects_accepted():
    sched = Scheduler({1: 0}, rate_hz=10.0)
    incomplete = cmd(1, 1, 0.0)
    del incomplete["t_frame"]
    assert sched.submit(incomplete, now=0.0) == "rejected"
    assert sched.last_reject == "t_frame: missing"

    class WheelCommand:  # any object with the attributes
        rid, seq, t, t_frame, u_left, u_right, ttl_ms = 1, 5, 1.0, 0.9, -1.0, 1.0, 100.0

    assert sched.submit(WheelCommand(), now=0.0) == "accepted"
    assert sched.due(0.0) == [Wheels(0, 0, -32767, 32767)]


def test_unknown_and_out_of_order_commands_ignored():
    sched = Scheduler({1: 0}, rate_hz=10.0)
    assert sched.submit(cmd(9, 1, 0.0), now=0.0) == "unknown"
    assert sched.submit(cmd(1, 5, 1.0, u_left=0.2), now=0.0) == "accepted"
    assert sched.submit(cmd(1, 4, 0.9, u_left=0.9), now=0.0) == "out_of_order"
    assert sched.submit(cmd(1, 5, 1.0, u_left=0.9), now=0.0) == "out_of_order"
    assert sched.due(0.0)[0].left == pwm_from_u(0.2)
    assert sched.unknown_rid == 1 and sched.out_of_order == 2


def test_out_of_range_u_saturates():
    sched = Scheduler({1: 0}, rate_hz=10.0)
    sched.submit(cmd(1, 1, 0.0, u_left=3.0, u_right=-7.0), now=0.0)
    assert sched.due(0.0) == [Wheels(0, 0, 32767, -32767)]


def test_stop_all_clears_commands_and_numbers_broadcasts():
    sched = Scheduler({1: 0, 2: 1}, rate_hz=10.0)
    sched.submit(cmd(1, 1, 0.0, ttl_ms=5000), now=0.0)
    sched.submit(cmd(2, 1, 0.0, ttl_ms=5000), now=0.0)
    assert sched.stop_all(3) == [StopAll(0), StopAll(1), StopAll(2)]
    assert all(isinstance(f, Stop) for f in sched.due(0.0))
    assert sched.stop_all(1) == [StopAll(3)]


def test_stall_restarts_schedule_without_burst():
    sched = Scheduler({1: 0, 2: 1, 3: 2}, rate_hz=10.0)
    assert len(sched.due(0.0)) == 1
    frames = sched.due(5.0)  # the caller stalled for 5 s
    assert len(frames) == 3  # at most one round, each robot once
    assert sched.slots_skipped > 0
    assert sched.next_due() > 5.0
    assert sorted(f.addr for f in frames) == [0, 1, 2]


def test_reply_bit_every_nth_frame():
    sched = Scheduler({1: 0}, rate_hz=10.0, reply_every=3)
    frames = []
    for k in range(6):
        sched.submit(cmd(1, k + 1, k * 0.1, ttl_ms=1000), now=k * 0.1)
        frames.append(sched.due(k * 0.1)[0])
    assert [f.reply for f in frames] == [False, False, True, False, False, True]


# -- bench ------------------------------------------------------------------------------------
def test_bench_radio_reports_the_contract_keys():
    import argparse

    from radio.bench import run

    result = run(argparse.Namespace(robots=20, duration=1.0, baud=115200, rate_hz=50.0))
    assert {"robots", "baud", "rate_hz_per_robot", "link_utilisation", "frames_per_s"} <= set(
        result
    )
    assert result["robots"] == 20 and result["radios"] == 2
    # the link carries each fresh command (20 Hz controllers) and keep-alives, never more than
    # the configured budget of 50 frames per robot per second
    assert result["link_utilisation"] >= 16 * 20 * 11 * 10 / 115200 - 0.01
    assert result["link_utilisation"] <= 16 * 50 * 11 * 10 / 115200 + 0.01
    assert result["frames"] == result["frames_decoded"] and result["decode_mismatches"] == 0
    assert result["frames_per_s"] > 0


def test_bench_radio_refuses_an_overloaded_link():
    import argparse

    from common.errors import BadInput
    from radio.bench import run

    with pytest.raises(BadInput, match="baud"):
        run(argparse.Namespace(robots=16, duration=1.0, baud=9600, rate_hz=50.0))


def test_fresh_command_goes_out_at_once_without_raising_the_load():
    sched = Scheduler({1: 0, 2: 1, 3: 2, 4: 3}, rate_hz=30.0)
    frames: list = []
    for k in range(1200):  # 2 s in ticks of 1/600 s; a camera frame every 20 ticks
        t = k / 600
        if k % 20 == 0:
            for rid in (1, 2, 3, 4):
                sched.submit(cmd(rid, k + 1, t, ttl_ms=500), now=t)
            sent_now = sched.due(t)  # the gateway sends on submit
            assert {f.addr for f in sent_now} == {0, 1, 2, 3}, (k, sent_now)
            frames += sent_now
        else:
            frames += sched.due(t)
    per_robot = {a: sum(1 for f in frames if f.addr == a) for a in range(4)}
    assert per_robot == {0: 60, 1: 60, 2: 60, 3: 60}  # exactly one frame per command


# -- the fleet frame (extension 1) ------------------------------------------------------------
@pytest.mark.parametrize(
    ("wheels", "ttl_ms", "field"),
    [
        ((), 100, "wheels"),
        (((3, 0, 0), (3, 1, 1)), 100, "wheels"),
        (((5, 0, 0), (2, 0, 0)), 100, "wheels"),
        (((16, 0, 0),), 100, "addr"),
        (((1, -32768, 0),), 100, "left"),
        (((1, 0, 40000),), 100, "right"),
        (((1, 0),), 100, "wheels"),
        (((1, 0, 0),), 0, "ttl_ms"),
        (((1, 0, 0),), 65536, "ttl_ms"),
        # what the slots' one-expression check sends on to the field-by-field one
        (((True, 0, 0),), 100, "addr"),
        (((-1, 0, 0),), 100, "addr"),
        (((1, 0.5, 0),), 100, "left"),
        (((1, 0, False),), 100, "right"),
        (([1, 0, 0],), 100, "wheels"),
        (((0, 0, 0), (2, 0, 0), (2, 1, 1)), 100, "wheels"),
    ],
)
def test_fleet_encode_refuses_bad_fields(wheels, ttl_ms, field):
    with pytest.raises(FrameError) as info:
        encode(Fleet(0, ttl_ms, wheels))
    assert info.value.field == field


def test_fleet_frame_sizes_and_slots():
    full = Fleet(3, 200, tuple((a, 100 * a, -100 * a) for a in range(16)))
    wire = encode(full)
    assert len(wire) == wire_size(FrameType.FLEET) == 75 == MAX_ENCODED_FLEET + 1
    assert wire_size(FrameType.FLEET, 2) == 19 < 2 * wire_size(FrameType.WHEELS)
    (decoded,) = FrameDecoder().feed(wire)
    ((kind, addr, seq, reply, values),) = cfproto.Decoder().feed(wire)
    assert (kind, addr, seq, reply) == (cfproto.T_FLEET, 0xFF, 3, False)
    for a in range(16):
        assert decoded.slot(a) == cfproto.fleet_slot(values, a) == (100 * a, -100 * a)
    sparse = Fleet(0, 50, ((1, 5, 6), (9, 7, 8)))
    ((_, _, _, _, values),) = cfproto.Decoder().feed(encode(sparse))
    assert sparse.slot(2) is None and cfproto.fleet_slot(values, 2) is None
    assert sparse.slot(9) == cfproto.fleet_slot(values, 9) == (7, 8)


def test_fleet_frame_needs_the_longer_buffer_only():
    """A 74-byte chunk is kept because its control byte says fleet; the same length of
    anything else overflows at 13 bytes, as before the extension."""
    decoder = FrameDecoder()
    full = encode(Fleet(1, 100, tuple((a, 1, 1) for a in range(16))))
    assert decoder.feed(full[:40]) == [] and len(decoder._buf) == 40
    assert len(decoder.feed(full[40:])) == 1
    assert decoder.feed(b"\x0e\x41" + b"\x01" * 40 + b"\x00") == []
    assert decoder.stats.overflows == 1 and len(decoder._buf) == 0

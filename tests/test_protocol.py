"""The serial protocol codec (``wmr.protocol``): CRC, COBS, every message, the vectors shared with
the C++ firmware, and the parsers under >= 10^6 random and corrupted bytes."""

from __future__ import annotations

import random
import struct
import time
from dataclasses import fields
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.motor_bridge import fuzz
from wmr import protocol as p
from wmr.mcu import McuConfig, McuEmulator

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "firmware" / "test" / "vectors.csv"


def test_crc_is_ccitt_false() -> None:
    assert p.crc16(b"123456789") == 0x29B1
    assert p.crc16(b"") == 0xFFFF


@given(st.binary(max_size=600))
@settings(max_examples=300, deadline=None)
def test_cobs_round_trip_has_no_zero(data: bytes) -> None:
    enc = p.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert p.cobs_decode(enc) == data


@pytest.mark.parametrize(("msg", "seq"), p.vector_messages(), ids=lambda x: type(x).__name__)
def test_every_message_round_trips(msg: p.Msg, seq: int) -> None:
    wire = p.encode(msg, seq)
    assert wire.endswith(b"\x00") and wire.count(0) == 1
    assert len(wire) <= p.MAX_ENCODED + 1
    frames = p.Decoder().feed(wire)
    assert len(frames) == 1 and frames[0].seq == seq
    if isinstance(msg, p.HelloReply) and msg.version != p.VERSION:
        assert frames[0].msg == p.ForeignHello(msg.version, msg.pack())
    else:
        assert frames[0].msg == msg


def test_every_type_is_in_the_vectors() -> None:
    kinds = {type(m) for m, _ in p.vector_messages()}
    assert kinds == set(p.BY_TYPE.values())


def test_committed_vectors_are_what_the_codec_writes() -> None:
    assert VECTORS.read_text() == p.vectors_csv(), "regenerate: python -m wmr.protocol > firmware/test/vectors.csv"


def test_vectors_decode_back_to_their_fields() -> None:
    """The file read the way the C++ test reads it: fields -> frame and frame -> fields."""
    n = 0
    for line in VECTORS.read_text().splitlines():
        if not line.startswith("msg,"):
            continue
        _, name, seq, values, wire = line.split(",")
        cls = next(c for c in p.BY_TYPE.values() if c.__name__ == name)
        args = []
        for f, text in zip(fields(cls), values.split(" ") if values else [], strict=True):
            is_bytes = f.type in ("bytes", bytes)
            args.append(bytes.fromhex(text) if is_bytes else float.fromhex(text) if "0x" in text else int(text))
        msg = cls(*args)
        assert p.encode(msg, int(seq)).hex() == wire
        frame = p.Decoder().feed(bytes.fromhex(wire))[0]
        if not isinstance(frame.msg, p.ForeignHello):
            assert frame.msg == msg
        n += 1
    assert n == len(p.vector_messages())


def test_a_foreign_hello_reply_is_recognised_whatever_its_length() -> None:
    body = bytes((p.HelloReply.TYPE, 0, 2, 1, 2, 3))  # a v2 reply with a 4-byte payload
    wire = p.cobs_encode(body + p.crc16(body).to_bytes(2, "little")) + b"\x00"
    (frame,) = p.Decoder().feed(wire)
    assert isinstance(frame.msg, p.ForeignHello) and frame.msg.version == 2


def test_invalid_chunks_are_counted_by_reason() -> None:
    d = p.Decoder()
    good = p.encode(p.Ping(7), 1)
    bad_crc = bytearray(good)
    bad_crc[3] ^= 0x01
    wrong_len = p.cobs_encode(b"\x08\x01\x00" + p.crc16(b"\x08\x01\x00").to_bytes(2, "little")) + b"\x00"
    unknown = p.cobs_encode(b"\x42\x01" + p.crc16(b"\x42\x01").to_bytes(2, "little")) + b"\x00"
    too_long = b"\x01" * 500 + b"\x00"
    frames = d.feed(bytes(bad_crc) + wrong_len + unknown + too_long + good)
    assert [f.msg for f in frames] == [p.Ping(7)]
    assert d.errors == {p.E_CRC: 1, p.E_LENGTH: 1, p.E_UNKNOWN_TYPE: 1, p.E_OVERFLOW: 1}
    assert len(d.buf) == 0


def test_sequence_gaps_are_counted_across_the_wrap() -> None:
    t = p.SeqTracker()
    for s in (250, 251, 253, 255, 0, 3):
        t.see(s)
    assert t.dropped == 1 + 1 + 0 + 2


def test_feedback_fits_the_bandwidth_budget() -> None:
    """The doc's budget: feedback 100 Hz + commands 50 Hz + pings 5 Hz under half of 115200 baud (8N1)."""
    fb = len(p.encode(p.Feedback(), 0))
    cmd = len(p.encode(p.SetSpeed(), 0))
    ping, pong = len(p.encode(p.Ping(), 0)), len(p.encode(p.Pong(), 0))
    assert (fb, cmd) == (48, 14)
    up = 10 * (100 * fb + 5 * pong)  # bits/s, MCU -> host
    down = 10 * (50 * cmd + 5 * ping)
    assert up / 115200 < 0.45 and down / 115200 < 0.1


# --- fuzz ------------------------------------------------------------------------------------


def check_decoder(s: fuzz.Stream, seed: int) -> tuple[int, float]:
    rng = random.Random(seed)
    d = p.Decoder()
    got: list[p.Frame] = []
    t0 = time.perf_counter()
    i = 0
    while i < len(s.data):  # in random pieces, as a serial port delivers them
        n = rng.randrange(1, 200)
        got += d.feed(s.data[i : i + n])
        i += n
    elapsed = time.perf_counter() - t0
    # nothing but intact frames, in order, and every frame after garbage's end
    accepted = [f.msg for f in got]
    index = 0
    positions = []
    for m in accepted:
        assert isinstance(m, p.SetSpeed), f"a corrupted frame was accepted: {m}"
        while index < len(s.good) and s.good[index] != m:
            index += 1
        assert index < len(s.good), f"a corrupted frame was accepted: {m}"
        positions.append(index)
        index += 1
    assert set(s.must_arrive) <= set(positions), "a frame after garbage was lost: no resynchronisation"
    return d.bad, elapsed


@pytest.mark.parametrize("seed", [1, 2])
def test_host_parser_survives_a_million_random_and_corrupted_bytes(seed: int) -> None:
    s = fuzz.stream(seed, 1_000_000)
    bad, _ = check_decoder(s, seed)
    assert bad >= s.damaged_frames * 0.5  # the garbage was seen and rejected, not silently merged
    assert len(s.data) >= 1_000_000


def test_pure_noise_yields_nothing() -> None:
    rng = random.Random(9)
    noise = bytes(rng.getrandbits(8) for _ in range(1_000_000))
    d = p.Decoder()
    assert d.feed(noise) == []
    assert d.bad > 1000


def test_emulator_parser_survives_a_million_random_and_corrupted_bytes() -> None:
    s = fuzz.stream(3, 1_000_000)
    mcu = McuEmulator(McuConfig(speed_limit=10.0))
    start = 0
    for k, end in enumerate(s.segment_ends):
        seg = s.data[start:end]
        b = s.good[s.must_arrive[k]]
        last = len(p.encode(b, 0))
        before = (mcu.sp_r, mcu.sp_l)
        mcu.receive(seg[:-last])  # garbage + good_a
        a = s.good[s.must_arrive[k] - 1]
        assert (mcu.sp_r, mcu.sp_l) in (before, (a.right, a.left)), "a corrupted set-point was applied"
        mcu.receive(seg[-last:])  # good_b
        assert (mcu.sp_r, mcu.sp_l) == (b.right, b.left), "no resynchronisation within one frame"
        if k % 50 == 0:
            mcu.control(0, 0)
        start = end
    assert abs(mcu.u_r) <= 12.0
    out = p.Decoder().feed(mcu.take_output())  # what it said back is all valid frames
    assert all(isinstance(f.msg, (p.Feedback, p.Error)) for f in out)
    assert all(f.msg.code in (p.E_LENGTH, p.E_UNKNOWN_TYPE) for f in out if isinstance(f.msg, p.Error))


def test_floats_travel_as_binary32() -> None:
    m = p.SetSpeed(0.1, -1 / 3)
    (f,) = p.Decoder().feed(p.encode(m, 0))
    assert isinstance(f.msg, p.SetSpeed)
    assert f.msg.right == struct.unpack("<f", struct.pack("<f", 0.1))[0]

"""The serial protocol between the host (``services/motor_bridge``) and the wheel
microcontroller (``firmware/``): a pure codec, no I/O. ``docs/serial-protocol.md`` is the
specification; this module and ``firmware/wmr_dob_fw/src/wmr_protocol.*`` implement it and the
shared vectors in ``firmware/test/vectors.csv`` (written by :func:`vectors_csv`) prove that
both encode every message byte for byte alike.

A frame on the wire is ``COBS(type, seq, payload, crc16) 0x00``: COBS removes every zero
byte, so the single 0x00 delimits frames unambiguously and a receiver resynchronises at the
next delimiter after any corruption. ``crc16`` is CRC-16/CCITT-FALSE (poly 0x1021, init
0xFFFF, no reflection, no final xor) over type, seq and payload, little-endian. Each message
type has one fixed payload length; integers are little-endian, floats IEEE-754 binary32.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from wmr.params import DEFAULT_ROBOT

VERSION = 1  #: protocol version, exchanged in HELLO / HELLO_REPLY
MAX_DECODED = 64  #: longest frame before COBS (type + seq + payload + crc)
MAX_ENCODED = MAX_DECODED + 2  #: longest COBS-encoded frame without the delimiter
DEFAULT_BAUD = 115200
FIRMWARE_LEN = 8  #: bytes of the firmware name in HELLO_REPLY

# feedback flags
F_WATCHDOG = 0x01  #: no valid SET_SPEED for the watchdog time: set-points and motors at zero
F_ESTOP = 0x02  #: e-stop latched: motors at zero until CLEAR
F_SAT_R = 0x04  #: right motor output at its limit
F_SAT_L = 0x08  #: left motor output at its limit

# status / error codes (ACK status and ERROR code)
OK = 0
E_CRC = 1  #: (counted only) a frame failed COBS or CRC
E_LENGTH = 2  #: payload length wrong for its type
E_UNKNOWN_TYPE = 3  #: type not known to the receiver
E_BAD_VALUE = 4  #: a value is non-finite or out of range; the message was not applied
E_VERSION = 5  #: the host's protocol version is not supported
E_WATCHDOG = 6  #: (event) the watchdog has just zeroed the motors; detail = timeout, ms
E_OVERFLOW = 7  #: (counted only) more than MAX_ENCODED bytes without a delimiter

ERROR_NAMES = {
    OK: "ok",
    E_CRC: "crc",
    E_LENGTH: "length",
    E_UNKNOWN_TYPE: "unknown-type",
    E_BAD_VALUE: "bad-value",
    E_VERSION: "version",
    E_WATCHDOG: "watchdog",
    E_OVERFLOW: "overflow",
}


# --- CRC and COBS ----------------------------------------------------------------------------


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value: ``crc16(b"123456789") == 0x29B1``)."""
    return binascii.crc_hqx(data, crc)


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without any 0x00 (one code byte per 254 data
    bytes or zero; a run of 254 non-zero bytes is followed by a code byte even at the end)."""
    out = bytearray(b"\x00")
    code_at, code = 0, 1
    for b in data:
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


class FrameError(ValueError):
    """A chunk between delimiters that is not a valid frame."""

    def __init__(self, code: int, why: str) -> None:
        super().__init__(why)
        self.code = code


def cobs_decode(data: bytes | bytearray | memoryview) -> bytes:
    """Inverse of :func:`cobs_encode`; raises FrameError for input no encoder could produce."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError(E_CRC, "zero byte inside a COBS frame")
        end = i + code
        if end > n:
            raise FrameError(E_CRC, "COBS block runs past the end of the frame")
        out += data[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --- messages --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Msg:
    """Base of the protocol's messages: ``TYPE`` on the wire and ``FMT`` (struct) of the payload."""

    TYPE: ClassVar[int]
    FMT: ClassVar[str]

    def pack(self) -> bytes:
        return struct.pack(self.FMT, *(getattr(self, f.name) for f in fields(self)))

    @classmethod
    def unpack(cls, payload: bytes) -> Msg:
        return cls(*struct.unpack(cls.FMT, payload))

    @classmethod
    def size(cls) -> int:
        return struct.calcsize(cls.FMT)


# host -> MCU


@dataclass(frozen=True)
class Hello(Msg):
    """Handshake: the host's protocol version. Answered by HELLO_REPLY."""

    TYPE: ClassVar[int] = 0x01
    FMT: ClassVar[str] = "<B"
    version: int = VERSION


@dataclass(frozen=True)
class SetSpeed(Msg):
    """Wheel-speed set-points, rad/s (clamped to the MCU's speed limit). Feeds the watchdog."""

    TYPE: ClassVar[int] = 0x02
    FMT: ClassVar[str] = "<ff"
    right: float = 0.0
    left: float = 0.0


@dataclass(frozen=True)
class SetGains(Msg):
    """Inner-loop gains and limits. kd is reserved and must be 0 (the loop is a PI). Answered by ACK."""

    TYPE: ClassVar[int] = 0x03
    FMT: ClassVar[str] = "<fffff"
    kp: float = 0.0  #: V / (rad/s)
    ki: float = 0.0  #: V / rad
    kd: float = 0.0  #: V s / rad (must be 0)
    u_max: float = 12.0  #: output clamp, V
    speed_limit: float = DEFAULT_ROBOT.wheel_speed_limit  #: largest set-point magnitude, rad/s


@dataclass(frozen=True)
class GetGains(Msg):
    """Ask for the gains in force. Answered by GAINS."""

    TYPE: ClassVar[int] = 0x04
    FMT: ClassVar[str] = "<"


@dataclass(frozen=True)
class SetWatchdog(Msg):
    """Watchdog timeout, ms (10 .. 10000). Answered by ACK."""

    TYPE: ClassVar[int] = 0x05
    FMT: ClassVar[str] = "<H"
    timeout_ms: int = 250


@dataclass(frozen=True)
class Estop(Msg):
    """Motors to zero now, latched until CLEAR. Answered by ACK and an immediate FEEDBACK."""

    TYPE: ClassVar[int] = 0x06
    FMT: ClassVar[str] = "<"


@dataclass(frozen=True)
class Clear(Msg):
    """Release an e-stop (set-points stay zero until the next SET_SPEED). Answered by ACK and FEEDBACK."""

    TYPE: ClassVar[int] = 0x07
    FMT: ClassVar[str] = "<"


@dataclass(frozen=True)
class Ping(Msg):
    """Round-trip probe. Answered by PONG with the same token."""

    TYPE: ClassVar[int] = 0x08
    FMT: ClassVar[str] = "<I"
    token: int = 0


# MCU -> host


@dataclass(frozen=True)
class HelloReply(Msg):
    """The MCU's protocol version and facts. Byte 0 of its payload is the version in every version."""

    TYPE: ClassVar[int] = 0x81
    FMT: ClassVar[str] = "<BBHHHI8s"
    version: int = VERSION
    accepted: int = 1  #: 1 if the host's version is supported
    pid_hz: int = 1000
    feedback_hz: int = 100
    watchdog_ms: int = 250
    ticks_per_rev: int = 76600  #: encoder counts per wheel revolution
    firmware: bytes = b"wmr-dob\x00"


@dataclass(frozen=True)
class Feedback(Msg):
    """Wheel state at ``feedback_hz`` (and right after ESTOP / CLEAR)."""

    TYPE: ClassVar[int] = 0x82
    FMT: ClassVar[str] = "<IBBffiiffffHH"
    t_us: int = 0  #: MCU time, us (wraps at 2^32)
    ack_seq: int = 0  #: seq of the last SET_SPEED applied
    flags: int = 0  #: F_WATCHDOG | F_ESTOP | F_SAT_R | F_SAT_L
    speed_right: float = 0.0  #: measured, rad/s
    speed_left: float = 0.0
    ticks_right: int = 0  #: encoder count (wraps at 2^31)
    ticks_left: int = 0
    setpoint_right: float = 0.0  #: set-point being followed, rad/s
    setpoint_left: float = 0.0
    volts_right: float = 0.0  #: motor voltage applied (duty x supply), V
    volts_left: float = 0.0
    rx_crc_errors: int = 0  #: frames the MCU rejected (COBS/CRC/overflow), mod 2^16
    rx_dropped: int = 0  #: host frames missed (sequence gaps), mod 2^16


@dataclass(frozen=True)
class Ack(Msg):
    """Answer to SET_GAINS, SET_WATCHDOG, ESTOP, CLEAR: status OK or an error code."""

    TYPE: ClassVar[int] = 0x83
    FMT: ClassVar[str] = "<BBB"
    acked_type: int = 0
    acked_seq: int = 0
    status: int = OK


@dataclass(frozen=True)
class Gains(SetGains):
    """The gains in force (answer to GET_GAINS), same layout as SET_GAINS."""

    TYPE: ClassVar[int] = 0x84


@dataclass(frozen=True)
class Pong(Msg):
    """Answer to PING."""

    TYPE: ClassVar[int] = 0x88
    FMT: ClassVar[str] = "<II"
    token: int = 0
    t_us: int = 0


@dataclass(frozen=True)
class Error(Msg):
    """Something the MCU refused or an event (watchdog trip)."""

    TYPE: ClassVar[int] = 0x8F
    FMT: ClassVar[str] = "<BBBH"
    code: int = 0
    about_type: int = 0  #: type of the frame concerned (0: none)
    about_seq: int = 0
    detail: int = 0


@dataclass(frozen=True)
class ForeignHello:
    """A HELLO_REPLY of another protocol version (its payload layout may differ)."""

    version: int
    payload: bytes = field(default=b"")


HOST_MESSAGES: tuple[type[Msg], ...] = (Hello, SetSpeed, SetGains, GetGains, SetWatchdog, Estop, Clear, Ping)
MCU_MESSAGES: tuple[type[Msg], ...] = (HelloReply, Feedback, Ack, Gains, Pong, Error)
BY_TYPE: dict[int, type[Msg]] = {m.TYPE: m for m in (*HOST_MESSAGES, *MCU_MESSAGES)}
NAMES: dict[int, str] = {m.TYPE: m.__name__ for m in BY_TYPE.values()}


@dataclass(frozen=True)
class Frame:
    """A valid frame: its sequence number and message."""

    seq: int
    msg: Msg | ForeignHello


def encode(msg: Msg, seq: int) -> bytes:
    """The bytes on the wire for ``msg`` with sequence number ``seq`` (mod 256), delimiter included."""
    body = bytes((msg.TYPE, seq & 0xFF)) + msg.pack()
    return cobs_encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"


@dataclass(frozen=True)
class RawFrame:
    """A frame that passed COBS and CRC, before its payload is interpreted."""

    type: int
    seq: int
    payload: bytes


def unframe(chunk: bytes | bytearray | memoryview) -> RawFrame:
    """One COBS chunk (without its delimiter) checked for length, COBS and CRC; FrameError says why not."""
    if len(chunk) > MAX_ENCODED:
        raise FrameError(E_OVERFLOW, f"frame of {len(chunk)} bytes is longer than {MAX_ENCODED}")
    raw = cobs_decode(chunk)
    if len(raw) < 4:
        raise FrameError(E_CRC, f"frame of {len(raw)} bytes is too short")
    if crc16(raw[:-2]) != int.from_bytes(raw[-2:], "little"):
        raise FrameError(E_CRC, "CRC mismatch")
    return RawFrame(raw[0], raw[1], raw[2:-2])


def interpret(raw: RawFrame) -> Frame:
    """The message in a CRC-valid frame; FrameError (unknown type, wrong length) says why not."""
    kind, payload = raw.type, raw.payload
    if kind == HelloReply.TYPE and payload and payload[0] != VERSION:
        return Frame(raw.seq, ForeignHello(payload[0], payload))
    cls = BY_TYPE.get(kind)
    if cls is None:
        raise FrameError(E_UNKNOWN_TYPE, f"unknown message type 0x{kind:02x}")
    if len(payload) != cls.size():
        raise FrameError(E_LENGTH, f"{cls.__name__} payload of {len(payload)} bytes, expected {cls.size()}")
    return Frame(raw.seq, cls.unpack(payload))


def parse(chunk: bytes | bytearray | memoryview) -> Frame:
    """One COBS chunk (without its delimiter) as a Frame; FrameError says why not."""
    return interpret(unframe(chunk))


class Decoder:
    """Streaming receiver: :meth:`feed` bytes as they come, get the valid frames back.

    Every invalid chunk is counted by reason and dropped; a chunk longer than
    :data:`MAX_ENCODED` is dropped as soon as it is too long (the receiver then waits for the
    next delimiter), so memory stays bounded whatever arrives. :meth:`feed_raw` stops after
    COBS and CRC (for a receiver that answers bad types and lengths itself, like the MCU).
    """

    def __init__(self) -> None:
        self.buf = bytearray()
        self.discarding = False
        self.frames = 0  #: valid frames
        self.errors: dict[int, int] = {E_CRC: 0, E_LENGTH: 0, E_UNKNOWN_TYPE: 0, E_OVERFLOW: 0}
        self.bytes = 0

    @property
    def bad(self) -> int:
        """Chunks rejected for any reason."""
        return sum(self.errors.values())

    def _chunks(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        self.bytes += len(data)
        if not isinstance(data, (bytes, bytearray)):
            data = bytes(data)
        out: list[bytes] = []
        buf = self.buf
        start, n = 0, len(data)
        while start < n:
            z = data.find(0, start)
            end = n if z < 0 else z
            if not self.discarding:
                buf += data[start:end]
                if len(buf) > MAX_ENCODED:
                    self.errors[E_OVERFLOW] += 1
                    buf.clear()
                    self.discarding = True
            if z < 0:
                break
            if self.discarding:
                self.discarding = False
            elif buf:
                out.append(bytes(buf))
                buf.clear()
            start = z + 1
        return out

    def _count(self, exc: FrameError) -> None:
        self.errors[exc.code] = self.errors.get(exc.code, 0) + 1

    def feed_raw(self, data: bytes | bytearray | memoryview) -> list[RawFrame]:
        out = []
        for chunk in self._chunks(data):
            try:
                out.append(unframe(chunk))
            except FrameError as exc:
                self._count(exc)
        self.frames += len(out)
        return out

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        out = []
        for chunk in self._chunks(data):
            try:
                out.append(parse(chunk))
            except FrameError as exc:
                self._count(exc)
        self.frames += len(out)
        return out


class SeqTracker:
    """Counts frames lost between two ends from the gaps in their sequence numbers."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.dropped = 0

    def see(self, seq: int) -> int:
        """Note ``seq``; returns how many frames were missed just before it."""
        gap = 0 if self.last is None else (seq - self.last - 1) & 0xFF
        self.last = seq
        self.dropped += gap
        return gap


def f32(x: float) -> float:
    """``x`` rounded to binary32, as it travels."""
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


# --- shared test vectors ---------------------------------------------------------------------


def _field_text(v: Any) -> str:
    if isinstance(v, bytes):
        return v.hex()
    if isinstance(v, float):
        return v.hex()
    return str(v)


def vector_messages() -> list[tuple[Msg, int]]:
    """Every message type, with edge values (all float values exact in binary32)."""
    return [
        (Hello(), 0),
        (Hello(version=2), 255),
        (SetSpeed(1.5, -2.25), 1),
        (SetSpeed(0.0, 0.0), 0),
        (SetSpeed(f32(0.1), f32(-9.87654321)), 200),
        (SetSpeed(-0.0, f32(1e-30)), 17),
        (SetSpeed(10.0, -10.0), 254),
        (SetGains(f32(0.8003), f32(17.51), 0.0, 12.0, 10.0), 2),
        (GetGains(), 3),
        (SetWatchdog(250), 4),
        (SetWatchdog(10000), 5),
        (Estop(), 6),
        (Clear(), 7),
        (Ping(0), 8),
        (Ping(0xDEADBEEF), 9),
        (Ping(0x00010000), 0),
        (HelloReply(), 0),
        (HelloReply(1, 0, 500, 200, 1000, 2048, b"abcdefgh"), 77),
        (Feedback(), 0),
        (
            Feedback(
                123456789,
                42,
                F_WATCHDOG | F_SAT_L,
                f32(3.14159),
                f32(-2.5),
                76600,
                -12345678,
                1.5,
                -2.25,
                f32(11.99),
                f32(-0.001),
                65535,
                3,
            ),
            128,
        ),
        (Feedback(0xFFFFFFFF, 255, F_ESTOP, 0.0, 0.0, 2**31 - 1, -(2**31), 0.0, 0.0, 0.0, 0.0, 0, 0), 255),
        (Ack(SetGains.TYPE, 2, OK), 10),
        (Ack(SetWatchdog.TYPE, 4, E_BAD_VALUE), 11),
        (Gains(f32(0.8003), f32(17.51), 0.0, 12.0, 10.0), 12),
        (Pong(0xDEADBEEF, 1000), 13),
        (Error(E_WATCHDOG, 0, 0, 250), 14),
        (Error(E_BAD_VALUE, SetSpeed.TYPE, 99, 0), 15),
    ]


def pi_vectors() -> list[tuple[tuple[float, ...], tuple[float, float]]]:
    """Inputs (err, integ, kp, ki, umax, dt) and outputs (u, integ) of ``wmr.model.pi_update``."""
    import random

    from wmr.model import pi_update

    rng = random.Random(4)
    cases: list[tuple[float, ...]] = [
        (1.0, 0.0, 0.8, 17.5, 12.0, 0.001),
        (-1.0, 0.0, 0.8, 17.5, 12.0, 0.001),
        (20.0, 11.99, 0.8, 17.5, 12.0, 0.001),  # saturated high: integrator frozen
        (-20.0, -11.99, 0.8, 17.5, 12.0, 0.001),
        (-2.0, 12.0, 0.8, 17.5, 12.0, 0.001),  # back out of saturation
        (0.0, 5.0, 0.8, 17.5, 12.0, 0.001),
        (1000.0, 0.0, 0.8, 17.5, 12.0, 1.0),  # integrator clamps
    ]
    for _ in range(40):
        cases.append(
            tuple(f32(v) for v in (rng.uniform(-15, 15), rng.uniform(-12, 12), rng.uniform(0, 3),
                                   rng.uniform(0, 50), 12.0, 0.001))
        )  # fmt: skip
    cases = [tuple(f32(v) for v in c) for c in cases]
    return [(c, pi_update(*c)) for c in cases]


def cobs_vectors() -> list[bytes]:
    """COBS edge cases (their encodings go in the vectors file)."""
    return [
        b"",
        b"\x00",
        b"\x00\x00",
        b"\x11\x22\x00\x33",
        b"\x11\x22\x33\x44",
        b"\x11\x00\x00\x00",
        bytes(range(1, 255)),  # 254 non-zero bytes
        bytes(range(0, 255)),
        bytes(range(1, 256)) + b"\x00" + bytes(range(1, 10)),
    ]


def vectors_csv() -> str:
    """The shared vectors file ``firmware/test/vectors.csv`` (regenerate with
    ``python -m wmr.protocol > firmware/test/vectors.csv``)."""
    lines = [
        f"# wmr serial protocol v{VERSION} test vectors, generated by `python -m wmr.protocol`; do not edit.",
        "# msg,<Name>,<seq>,<fields separated by spaces; floats as C99 hex>,<frame hex incl. 00 delimiter>",
        "# cobs,<input hex>,<encoded hex>   crc,<input hex>,<crc16 as decimal>",
        "# pi,<err integ kp ki umax dt>,<u integ> (wmr.model.pi_update in double precision)",
        f"crc,{b'123456789'.hex()},{crc16(b'123456789')}",
        f"crc,,{crc16(b'')}",
    ]
    for data in cobs_vectors():
        lines.append(f"cobs,{data.hex()},{cobs_encode(data).hex()}")
    for msg, seq in vector_messages():
        values = " ".join(_field_text(getattr(msg, f.name)) for f in fields(msg))
        lines.append(f"msg,{type(msg).__name__},{seq},{values},{encode(msg, seq).hex()}")
    for inp, out in pi_vectors():
        lines.append(f"pi,{' '.join(v.hex() for v in inp)},{' '.join(v.hex() for v in out)}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(vectors_csv(), end="")

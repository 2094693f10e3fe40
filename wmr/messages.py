"""Every message on the wire, once, typed, with units (JSON on the wire, so any zenoh client in
any language can read it). :func:`encode` / :func:`decode` are the only way in and out.

Times called ``stamp`` are wall-clock seconds since the Unix epoch (``time.time()``) taken
where the fact happened: a pose is stamped at camera capture, a command when it was computed.
Run times (``t_run``) are seconds since the current run started.

Bounds (issue 12, "sane values only"). Every number has a range in its schema (msgspec ``Meta``:
the JSON Schema's ``minimum``/``maximum``), and :func:`decode` refuses a value outside it with an
error naming the field, the range and the unit. Published messages get bounds that a sane service
never exceeds, so a receiver refuses an insane value instead of acting on it; commands get the
bounds of what the robot may be asked to do. ``docs/keys.md`` (``wmr keys --markdown``) lists every
field's range and the ranges of the parameter tables.

========================  ===========================  ==========================================
quantity                  bound                        where
========================  ===========================  ==========================================
stamp                     0 .. 4102444800 s (2100)     every ``stamp``
position (published)      abs <= 100 m                 PoseMsg, Reference, SimTruth, status x, y
tracking error            abs <= 1000 m                ControllerStatusMsg e1, e2, e1_used
position (commanded)      abs <= ARENA_M = 10 m        ResetPose x, y (the arena, centred on 0)
heading                   abs <= 1e6 rad               PoseMsg, SimTruth (truth is not wrapped)
heading (commanded)       abs <= 1000 rad, wrapped     ResetPose theta (the simulator wraps it)
wheel angle               abs <= 1e9 rad               WheelState angle_* (accumulated encoder)
wheel speed               abs <= 100 rad/s             WheelCommandMsg, WheelState, SimTruth
linear speed              abs <= 10 m/s                Reference v*, dhat*, slip_*
acceleration              abs <= 100 m/s^2             Reference a*
voltage                   abs <= 48 V                  WheelState voltage_*
payload                   0 .. 50 kg                   SetPayload, SimTruth
duration                  0 .. 86400 s (a day)         StartRequest duration_s
other times               abs <= 1e10 s                t_run, ages, latencies, windows
counters, sequence nos.   0 .. 2^63 - 1                seq, BridgeHealth counters
text                      <= 256 characters            names, sources (errors, reasons: 4096)
parameter tables          <= 64 entries                trajectory_params, controller_params, ...
========================  ===========================  ==========================================

The values inside ``trajectory_params`` / ``controller_params`` / ``SetGains.params`` /
``SetDisturbance.profile`` are checked where they are interpreted (:mod:`wmr.trajectories`,
:mod:`wmr.controllers`, :mod:`wmr.disturbances`), with their own ranges and units.

:func:`decode` also refuses, before parsing, a payload larger than ``MAX_PAYLOAD_BYTES``
(64 KiB) or nested deeper than ``MAX_DEPTH`` (16) objects/arrays, with a DecodeError saying so.
"""

from __future__ import annotations

import contextlib
import math
import re
from typing import Annotated, Any, TypeVar

import msgspec
import numpy as np
from msgspec import Meta

STAMP_MAX = 4102444800.0  #: s since the epoch: 2100-01-01, later than any sane clock
POSITION_MAX_M = 100.0  #: m: no published position is farther from the origin on either axis
ARENA_M = 10.0  #: m: commanded positions (sim/reset, trajectories) keep abs(x), abs(y) within this
HEADING_MAX = 1e6  #: rad: published headings (the simulator's truth accumulates, it is not wrapped)
HEADING_CMD_MAX = 1000.0  #: rad: a commanded heading (wrapped to (-pi, pi] by the receiver)
WHEEL_ANGLE_MAX = 1e9  #: rad: accumulated encoder angle (a day at 27 rad/s is 2.3e6 rad)
WHEEL_SPEED_MAX = 100.0  #: rad/s: any wheel speed (the default motor's no-load speed is 13.6 rad/s)
SPEED_MAX = 10.0  #: m/s: any linear speed (the default robot tops out at 0.82 m/s)
ACCEL_MAX = 100.0  #: m/s^2
VOLTS_MAX = 48.0  #: V: any motor voltage (the default supply is 12 V)
PAYLOAD_MAX_KG = 50.0  #: kg
DURATION_MAX_S = 86400.0  #: s: a run ends by itself within a day
SECONDS_MAX = 1e10  #: s: any other time or time difference
TEXT_MAX = 256  #: characters in a name, reason, source or error
LONG_TEXT_MAX = 4096  #: characters in an error or a state's reason
TABLE_MAX = 64  #: entries in a parameter table
MAX_PAYLOAD_BYTES = 64 * 1024  #: bytes: larger payloads are refused before parsing
MAX_DEPTH = 16  #: nesting of JSON objects and arrays: deeper payloads are refused before parsing

Stamp = Annotated[float, Meta(ge=0, le=STAMP_MAX, description="wall-clock time, s since the Unix epoch")]
Metres = Annotated[float, Meta(ge=-POSITION_MAX_M, le=POSITION_MAX_M, description="m")]
ArenaMetres = Annotated[float, Meta(ge=-ARENA_M, le=ARENA_M, description="m")]
#: a tracking error: the difference of two positions (each within POSITION_MAX_M), with margin
ErrorMetres = Annotated[float, Meta(ge=-10 * POSITION_MAX_M, le=10 * POSITION_MAX_M, description="m")]
Radians = Annotated[float, Meta(ge=-HEADING_MAX, le=HEADING_MAX, description="rad")]
WheelRadians = Annotated[float, Meta(ge=-WHEEL_ANGLE_MAX, le=WHEEL_ANGLE_MAX, description="rad")]
RadPerS = Annotated[float, Meta(ge=-WHEEL_SPEED_MAX, le=WHEEL_SPEED_MAX, description="rad/s")]
MPerS = Annotated[float, Meta(ge=-SPEED_MAX, le=SPEED_MAX, description="m/s")]
MPerS2 = Annotated[float, Meta(ge=-ACCEL_MAX, le=ACCEL_MAX, description="m/s^2")]
Volts = Annotated[float, Meta(ge=-VOLTS_MAX, le=VOLTS_MAX, description="V")]
Kg = Annotated[float, Meta(ge=0, le=PAYLOAD_MAX_KG, description="kg")]
Seconds = Annotated[float, Meta(ge=-SECONDS_MAX, le=SECONDS_MAX, description="s")]
Seq = Annotated[int, Meta(ge=0, le=2**63 - 1, description="sequence number")]
Text = Annotated[str, Meta(max_length=TEXT_MAX)]
LongText = Annotated[str, Meta(max_length=LONG_TEXT_MAX)]
Hz = Annotated[float, Meta(ge=0, le=1e6, description="Hz")]
Table = Annotated[dict[str, Any], Meta(max_length=TABLE_MAX)]


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of every wire message: unknown fields are rejected, all fields are required
    unless they have a default."""


class PoseMsg(Message, frozen=True):
    """PoseMsg of the axle midpoint M in the world (floor) frame, as measured."""

    stamp: Stamp  #: capture time of the frame the pose comes from
    seq: Seq = 0
    x: Metres = 0.0
    y: Metres = 0.0
    theta: Radians = 0.0  #: heading of the robot's forward axis from world x
    marker_lost: bool = False  #: true: no marker in this frame; x, y, theta are not valid
    quality: Annotated[float, Meta(ge=0, le=1)] = 1.0  #: 1 = best
    source: Text = ""  #: who measured it: "sim-camera", "vision", ...


class WheelCommandMsg(Message, frozen=True):
    """Wheel-speed set-points for the inner loop."""

    stamp: Stamp  #: when it was computed
    seq: Seq = 0
    right: RadPerS = 0.0
    left: RadPerS = 0.0
    pose_stamp: Stamp = 0.0  #: capture time of the pose it answers (0 if none)
    reason: Text = "track"  #: "track", "stopped", "estop", "deadman", "ramp"


class WheelState(Message, frozen=True):
    """What the wheels are doing, as the encoders and the motor driver see it."""

    stamp: Stamp
    seq: Seq = 0
    right: RadPerS = 0.0  #: measured speed
    left: RadPerS = 0.0
    angle_right: WheelRadians = 0.0  #: accumulated wheel angle (encoder)
    angle_left: WheelRadians = 0.0
    setpoint_right: RadPerS = 0.0  #: set-point the inner loop is following
    setpoint_left: RadPerS = 0.0
    voltage_right: Volts = 0.0
    voltage_left: Volts = 0.0
    command_source: Text = "none"  #: "command", "timeout" (zeroed), "estop", "watchdog" (MCU), "none"


class Reference(Message, frozen=True):
    """The desired point D at run time ``t_run`` (published with each controller step)."""

    stamp: Stamp
    t_run: Seconds
    x: Metres
    y: Metres
    vx: MPerS
    vy: MPerS
    ax: MPerS2 = 0.0
    ay: MPerS2 = 0.0
    trajectory: Text = ""


class ControllerStatusMsg(Message, frozen=True):
    """The controller's state after each step (and at 10 Hz while idle)."""

    stamp: Stamp
    seq: Seq = 0
    state: Text = "idle"  #: "idle", "running", "estop", "deadman"
    reason: LongText = ""  #: why the state is what it is (human readable)
    controller: Text = ""
    trajectory: Text = ""
    t_run: Seconds = 0.0
    pose_stamp: Stamp = 0.0
    pose_age: Seconds = 0.0  #: age of the newest pose when this status was made
    e1: ErrorMetres = 0.0
    e2: ErrorMetres = 0.0
    e1_used: ErrorMetres = 0.0
    dhat1: MPerS = 0.0
    dhat2: MPerS = 0.0
    saturated: bool = False
    mode: Text = ""  #: the control law's own mode: "track", "init", "hold", "invalid-input"
    estimator: Text = ""  #: "ekf" (steps at the wheel-feedback rate on the estimated pose) or "none"
    x: Metres = 0.0  #: the pose the step used: the estimate at ``pose_stamp`` (ekf) or the camera's
    y: Metres = 0.0
    theta: Radians = 0.0
    pose_latency: Seconds = 0.0  #: median arrival minus capture time of the last camera poses
    poses_rejected: int = 0  #: camera poses the estimator's innovation gate refused (since start)
    poses_too_old: int = 0  #: camera poses older than the estimator's history (since start)
    estimator_reinits: int = 0  #: re-initialisations (first pose, marker found again, gate lost)
    slip_v: MPerS = 0.0  #: estimated slip: speed, m/s
    slip_w: RadPerS = 0.0  #: yaw, rad/s
    slip_lat: MPerS = 0.0  #: lateral, m/s
    run_id: str = ""  #: the active run's id (empty: none)
    origin: str = ""  #: who started it: "script", "dashboard", "campaign", "cli", ... (as it said)
    poses_refused: int = 0  #: poses refused before the estimator: wrong source, future stamp, replayed seq, jump
    pose_refusal: str = ""  #: why the newest refused pose was refused


class CameraStats(Message, frozen=True):
    """What the vision service measured of its camera over the last few seconds."""

    stamp: Stamp
    poses: Seq = 0  #: poses in the window
    rate_hz: Hz = 0.0  #: poses per second
    latency: Seconds = 0.0  #: median capture-to-publish time
    latency_p95: Seconds = 0.0
    static: bool = False  #: the marker stood still over the window: the noise figures are measured
    noise_m: Metres = 0.0  #: std of the position per axis about its mean (0 unless static)
    noise_rad: Radians = 0.0  #: std of the heading (0 unless static)
    window: Seconds = 0.0  #: length of the window


class SimTruth(Message, frozen=True):
    """Ground truth from the simulator (a real robot has none)."""

    stamp: Stamp
    t_sim: Seconds  #: simulated time since the last reset
    x: Metres
    y: Metres
    theta: Radians
    right: RadPerS
    left: RadPerS
    gamma_dot_right: MPerS = 0.0  #: longitudinal slip rates
    gamma_dot_left: MPerS = 0.0
    eta_dot: MPerS = 0.0  #: lateral slip rate
    payload_kg: Kg = 0.0
    disturbance: Text = ""


Millis = Annotated[float, Meta(ge=0, description="ms")]
Count = Annotated[int, Meta(ge=0, description="count since the bridge started")]


class BridgeHealth(Message, frozen=True):
    """The serial link to the wheel microcontroller, as the motor bridge sees it."""

    stamp: Stamp
    seq: Seq = 0
    port: Text = ""  #: serial port name or URL
    state: Text = "connecting"  #: "connecting", "connected", "error" (see error)
    error: LongText = ""  #: why the link is not up (empty while connected)
    protocol_version: Annotated[int, Meta(ge=0, le=255)] = 0  #: the MCU's, from the handshake (0: none yet)
    firmware: Text = ""  #: the MCU's firmware name
    rtt_ms: Millis = 0.0  #: newest PING -> PONG round trip
    rtt_max_ms: Millis = 0.0  #: longest round trip since the previous health message
    crc_errors: Count = 0  #: frames from the MCU rejected (COBS, CRC, length, type)
    dropped_frames: Count = 0  #: frames from the MCU missed (sequence gaps)
    mcu_crc_errors: Count = 0  #: host frames the MCU rejected (its counter, mod 65536)
    mcu_dropped: Count = 0  #: host frames the MCU missed (its counter, mod 65536)
    frames_rx: Count = 0
    frames_tx: Count = 0
    reconnects: Count = 0  #: times the link came back after a loss
    watchdog_trips: Count = 0  #: MCU watchdog events (no command for its timeout)
    mcu_errors: Count = 0  #: ERROR frames from the MCU
    last_mcu_error: LongText = ""  #: the newest one, in words
    command_source: Text = "none"  #: what the bridge sends: "command", "timeout" (zeros), "estop", "none"
    feedback_rejected: Count = 0  #: MCU feedback frames dropped as impossible (non-finite, beyond the motor)
    last_feedback_rejection: LongText = ""  #: why the newest one was dropped
    #: wheel commands replaced by a newer one before they were sent (the bridge sends the MCU at
    #: most one set-point per 1 / max_command_hz, always the newest)
    commands_coalesced: Count = 0


# --- commands (queryable payloads) and their replies -----------------------------------------


class StartRequest(Message, frozen=True):
    """Start a run: the trajectory starts now (t_run = 0 at the reply)."""

    trajectory: Text = "circle"
    trajectory_params: Table = {}  #: checked by wmr.trajectories (ranges and units there)
    controller: Text = "dob"
    controller_params: Table = {}  #: checked by wmr.controllers (ranges and units there)
    #: the controller ends the run by itself this long after t0 (0: runs until
    #: controller/stop). A script sets it so a crashed script cannot leave the robot driving.
    duration_s: Annotated[float, Meta(ge=0, le=DURATION_MAX_S, description="s; 0: no end")] = 0.0
    #: start even if a run is going (it is replaced); false: refused while a run is going, so
    #: a script cannot take over somebody else's run without saying so
    replace: bool = False
    #: names the run, so a later stop or a status line can say which run it means (empty: the
    #: controller makes one up; the reply's detail has it)
    run_id: Annotated[str, Meta(max_length=64)] = ""
    #: who starts it, shown to whoever would replace it: "script", "dashboard", "campaign", "cli", ...
    origin: Annotated[str, Meta(max_length=32)] = ""
    #: only check: the reply says whether this start would be accepted, and nothing changes
    #: (the dashboard checks before it resets the simulated robot to the path start)
    check: bool = False


class StopRequest(Message, frozen=True):
    """Stop (or e-stop) a run. With ``run_id``, a stop changes nothing unless that run is the
    active one (it was not replaced meanwhile); an e-stop always stops, whatever it names."""

    run_id: Annotated[str, Meta(max_length=64)] = ""


class Empty(Message, frozen=True):
    """No arguments."""


class SetGains(Message, frozen=True):
    """Change controller parameters; the law restarts with them (observer reset, command ramped)."""

    params: Table  #: checked by wmr.controllers (ranges and units there)


class SetPayload(Message, frozen=True):
    """Payload carried from now on (simulator only)."""

    mass_kg: Kg


class SetDisturbance(Message, frozen=True):
    """Disturbance profile from now on: a built-in name, or a profile as data (simulator only)."""

    name: Text = ""
    profile: Table | None = None  #: checked by wmr.disturbances (ranges and units there)


class ResetPose(Message, frozen=True):
    """Put the simulated robot at rest at this pose and restart simulated time (simulator only)."""

    x: ArenaMetres = 0.0
    y: ArenaMetres = 0.0
    theta: Annotated[float, Meta(ge=-HEADING_CMD_MAX, le=HEADING_CMD_MAX, description="rad")] = 0.0


class UnplugSerial(Message, frozen=True):
    """Unplug the emulated microcontroller's serial port for ``seconds``, then plug in a new one
    (simulator --serial only; the reply comes after the replug)."""

    seconds: Annotated[float, Meta(ge=0, le=60, description="s")] = 1.0


class CommandReply(Message, frozen=True):
    """Every queryable answers with this."""

    ok: bool
    error: LongText = ""  #: why the command was refused (empty if ok)
    detail: dict[str, Any] = {}


class CommandEvent(Message, frozen=True):
    """A command a service answered, published after its reply, so recordings and dashboards
    see when the operator started, stopped or changed something and whether it took."""

    stamp: Stamp  #: when the reply was sent
    service: str  #: who answered, e.g. "controller"
    command: str  #: the query's key suffix, e.g. "controller/start"
    request: dict[str, Any] = {}  #: the request as parsed (empty if it could not be)
    ok: bool = True
    error: LongText = ""  #: why it was refused (empty if ok)


MESSAGES: tuple[type[Message], ...] = (
    PoseMsg,
    WheelCommandMsg,
    WheelState,
    Reference,
    ControllerStatusMsg,
    CameraStats,
    SimTruth,
    BridgeHealth,
    StartRequest,
    StopRequest,
    Empty,
    SetGains,
    SetPayload,
    SetDisturbance,
    ResetPose,
    UnplugSerial,
    CommandReply,
    CommandEvent,
)

T = TypeVar("T", bound=Message)

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder[Any]] = {}


def encode(msg: Message) -> bytes:
    """JSON bytes of ``msg``. Raises ValueError for a non-finite float (JSON has none)."""
    # msgspec would write NaN as null, which the receiver then rejects; refuse at the source.
    for name, value in zip(msg.__struct_fields__, msgspec.structs.astuple(msg), strict=True):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{type(msg).__name__}.{name} is {value}, not a finite number")
    return _encoder.encode(msg)


def check_limits(data: bytes | bytearray | memoryview) -> None:
    """Refuse a payload larger than MAX_PAYLOAD_BYTES or nested deeper than MAX_DEPTH objects
    and arrays (DecodeError), before any parser sees it: msgspec's own recursion on a deeply
    nested payload raises RecursionError, which is no decode error."""
    n = len(data)
    if n > MAX_PAYLOAD_BYTES:
        raise msgspec.DecodeError(f"payload is {n} bytes, larger than the limit of {MAX_PAYLOAD_BYTES} bytes")
    raw = bytes(data)
    if raw.count(b"[") + raw.count(b"{") <= MAX_DEPTH:
        return  # cannot be deeper than the limit (the common case: no scan)
    # Strings may hold brackets: take them out (C speed), then the running bracket count.
    a = np.frombuffer(_STRING.sub(b'""', raw), dtype=np.uint8)
    step = (a == 0x5B).astype(np.int32) + (a == 0x7B) - (a == 0x5D) - (a == 0x7D)
    if a.size and int(np.cumsum(step).max()) > MAX_DEPTH:
        raise msgspec.DecodeError(f"JSON nested deeper than the limit of {MAX_DEPTH} objects/arrays")


_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_PATH = re.compile(r"at `\$\.([A-Za-z_][A-Za-z0-9_]*)")
_units: dict[type, dict[str, str]] = {}


def _field_units(kind: type) -> dict[str, str]:
    """Field name -> ``"range unit"`` text of ``kind``'s bounded fields, from its schema."""
    units = _units.get(kind)
    if units is None:
        units = {}
        with contextlib.suppress(TypeError):  # a kind without a schema: the parser's text alone
            props = msgspec.json.schema(kind)["$defs"][kind.__name__].get("properties", {})
            for name, prop in props.items():
                lo, hi = prop.get("minimum"), prop.get("maximum")
                unit = prop.get("description", "")
                if lo is not None or hi is not None:
                    rng = f"{'-inf' if lo is None else f'{lo:g}'} .. {'inf' if hi is None else f'{hi:g}'}"
                    units[name] = f"range {rng} {unit}".rstrip()
                elif prop.get("maxLength") is not None:
                    units[name] = f"at most {prop['maxLength']} characters"
                elif prop.get("maxProperties") is not None:
                    units[name] = f"at most {prop['maxProperties']} entries"
        _units[kind] = units
    return units


def decode(kind: type[T], data: bytes | bytearray | memoryview) -> T:
    """Parse and validate; raises msgspec.ValidationError / DecodeError with a reason. A value
    out of its range is named with the field, the range and the unit; a payload over the size
    or nesting limit is refused before parsing (:func:`check_limits`)."""
    check_limits(data)
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.json.Decoder(kind)
    try:
        msg: T = dec.decode(data)
    except msgspec.ValidationError as exc:
        m = _PATH.search(str(exc))
        if m is None:
            raise
        what = _field_units(kind).get(m.group(1), "")
        suffix = f" ({what})" if what else ""
        raise msgspec.ValidationError(f"{kind.__name__}.{m.group(1)}: {exc}{suffix}") from None
    return msg


def schema(kind: type[Message]) -> dict[str, Any]:
    """JSON Schema of a message (for MCAP channels and docs)."""
    s: dict[str, Any] = msgspec.json.schema(kind)
    return s

"""Every zenoh key expression of a robot, who writes it, who reads it, how often, and its message type.

``wmr keys`` prints this table and ``docs/keys.md`` is generated from it (a test checks they
agree), so the documentation cannot drift from the code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from wmr import messages as m
from wmr.errors import ConfigError

PREFIX = "wmr"


#: The processes that hold a zenoh node of a robot (``services.common.node.serve(name, ...)``):
#: each may declare only what its rows of :data:`KEYS` give it, else it fails at start.
SERVICES: tuple[str, ...] = (
    "simulator", "camera-sim", "vision", "motor-bridge", "controller", "dashboard", "recorder", "replay",
)  # fmt: skip
#: Old service names still understood where a user names a service (``wmr motor_bridge``,
#: ``wmr up --services``, ``wmr status --expect``, ``wmr health``), for one release.
SERVICE_ALIASES: dict[str, str] = {"motor_bridge": "motor-bridge"}


def service_name(name: str) -> str:
    """A service's name as the table spells it (an old spelling translated)."""
    return SERVICE_ALIASES.get(name, name)


#: Command-line clients that talk to a robot's keys without a node of their own (listed in the
#: table for who reads what; nothing checks them at run time): ``wmr experiment/campaign --live``,
#: ``wmr status``, ``wmr health``, ``wmr up`` and ``wmr camera-ab``.
CLIENTS: tuple[str, ...] = ("live-run", "status", "health", "up", "camera-ab")
#: Taps: the recorder reads every pub key of a robot and replay writes the keys of its recording
#: back (both by wildcard); the table does not list them per key.
TAPS: dict[str, str] = {"recorder": "read", "replay": "write"}
EVERY_SERVICE = ("*",)


@dataclass(frozen=True)
class KeySpec:
    suffix: str  #: key below ``wmr/<robot>/``
    kind: str  #: "pub" (put/subscribe), "query" (queryable: request -> CommandReply), "liveliness"
    writers: tuple[str, ...]  #: who puts it (pub) or answers it (query); ("*",) = every service
    readers: tuple[str, ...]  #: who subscribes to it (pub) or sends it (query)
    rate: str  #: how often
    schema: type[m.Message] | None  #: payload type (request type for queries)
    what: str

    def key(self, robot: str) -> str:
        return f"{PREFIX}/{robot}/{self.suffix}"

    @property
    def writer(self) -> str:
        return "every service" if self.writers == EVERY_SERVICE else ", ".join(self.writers)

    @property
    def reader(self) -> str:
        return "every service" if self.readers == EVERY_SERVICE else ", ".join(self.readers) or "-"

    def allows(self, service: str, role: str) -> bool:
        """May ``service`` take ``role`` ("write": put or answer; "read": subscribe or ask) on this key?"""
        names = self.writers if role == "write" else self.readers
        return names == EVERY_SERVICE or service in names or TAPS.get(service) == role


_CMD_ASKERS = ("dashboard", "live-run")
KEYS: tuple[KeySpec, ...] = (
    KeySpec("pose", "pub", ("vision", "simulator"), ("controller", "dashboard", "live-run", "camera-ab"),
            "camera rate, 30 Hz default", m.PoseMsg,
            "pose of M, stamped at capture; marker_lost when not seen (the simulator writes it only with "
            "--pose-hz > 0)"),
    KeySpec("wheels/cmd", "pub", ("controller",), ("motor-bridge", "simulator", "dashboard", "live-run", "status"),
            "once per wheels/state while running (once per pose with --estimator none), 10 Hz zeros otherwise",
            m.WheelCommandMsg, "wheel-speed set-points (the simulator takes them only without --serial)"),
    KeySpec("wheels/state", "pub", ("motor-bridge", "simulator"), ("controller", "dashboard", "live-run", "status"),
            "100 Hz (MCU feedback rate)", m.WheelState,
            "measured wheel speeds, encoder angles, set-points and voltages (the simulator writes them only "
            "without --serial)"),
    KeySpec("bridge/health", "pub", ("motor-bridge",), ("dashboard", "live-run", "status"),
            "2 Hz and on every link change", m.BridgeHealth,
            "serial link: state, round-trip time, CRC errors, dropped frames, reconnects"),
    KeySpec("controller/status", "pub", ("controller",), ("dashboard", "live-run", "status"),
            "with each command while running, 10 Hz otherwise", m.ControllerStatusMsg,
            "e, e1 used, d_hat, state and why; the pose used, camera latency, gate, slip"),
    KeySpec("reference", "pub", ("controller",), ("dashboard", "live-run"), "with each command while running",
            m.Reference, "the desired point D at the time the step was for"),
    KeySpec("vision/stats", "pub", ("vision",), ("dashboard",), "every 2 s", m.CameraStats,
            "the camera's measured rate, latency and (marker standing still) pose noise: figures for wmr tune"),
    KeySpec("sim/truth", "pub", ("simulator",), ("camera-sim", "dashboard", "live-run", "camera-ab"), "100 Hz",
            m.SimTruth, "true pose, wheel speeds, slips, payload"),
    KeySpec("camera/frame", "pub", ("camera-sim",), ("vision",), "camera rate, 30 Hz default", None,
            "a camera frame: one JSON header line (stamp, seq, width, height, encoding, source), newline, "
            "image bytes (services/vision/frame_wire.py); on hardware a camera driver writes it"),
    KeySpec("controller/start", "query", ("controller",), _CMD_ASKERS, "on demand", m.StartRequest,
            "start a run: trajectory, controller and their parameters"),
    KeySpec("controller/stop", "query", ("controller",), _CMD_ASKERS, "on demand", m.StopRequest,
            "stop the run (only the one named by run_id, if given), wheels to zero"),
    KeySpec("controller/estop", "query", ("controller",), _CMD_ASKERS, "on demand", m.StopRequest,
            "emergency stop: zero command until controller/clear"),
    KeySpec("controller/clear", "query", ("controller",), _CMD_ASKERS, "on demand", m.Empty,
            "clear an emergency stop"),
    KeySpec("controller/gains", "query", ("controller",), _CMD_ASKERS, "on demand", m.SetGains,
            "change controller parameters (lambda1, lambda2, L1, L2, delta, ...); none: read the running run"),
    KeySpec("sim/reset", "query", ("simulator",), (*_CMD_ASKERS, "camera-ab"), "on demand", m.ResetPose,
            "put the robot at rest at a pose, restart simulated time"),
    KeySpec("sim/payload", "query", ("simulator",), _CMD_ASKERS, "on demand", m.SetPayload,
            "payload carried from now on"),
    KeySpec("sim/disturbance", "query", ("simulator",), _CMD_ASKERS, "on demand", m.SetDisturbance,
            "disturbance profile from now on"),
    KeySpec("sim/unplug", "query", ("simulator",), _CMD_ASKERS, "on demand", m.UnplugSerial,
            "unplug the emulated MCU's serial port for a while, then plug in a new one (simulator --serial)"),
    KeySpec("events", "pub", ("controller", "simulator"), (), "after each command it answers", m.CommandEvent,
            "the command, its request and whether it was accepted (for recordings and dashboards)"),
    KeySpec("alive/<service>", "liveliness", EVERY_SERVICE, ("simulator", "motor-bridge", "dashboard", "live-run",
            "status", "health", "up", "camera-ab"), "while the process lives", None,
            "liveliness token; gone within ~1 s of a crash (the simulator and the bridge zero the wheels when "
            "the controller's goes)"),
)  # fmt: skip


def spec(suffix: str) -> KeySpec:
    for k in KEYS:
        if k.suffix == suffix:
            return k
    raise KeyError(suffix)


def key(robot: str, suffix: str) -> str:
    """The full key of ``suffix`` (which must be in :data:`KEYS`) for ``robot``."""
    return spec(suffix).key(robot)


def check_role(service: str, suffix: str, role: str) -> None:
    """ConfigError unless the key table lets ``service`` ``role`` ("write"/"read") ``suffix``."""
    if service not in SERVICES:
        raise ConfigError(f"{service!r} is no service of the key table (wmr/keys.py SERVICES: {', '.join(SERVICES)})")
    try:
        k = spec(suffix)
    except KeyError:
        raise ConfigError(f"{service}: {suffix!r} is not a key of the table (wmr keys lists them)") from None
    if not k.allows(service, role):
        verbs = {
            ("pub", "write"): "publish", ("pub", "read"): "subscribe to", ("query", "write"): "answer",
            ("query", "read"): "send", ("liveliness", "read"): "watch", ("liveliness", "write"): "declare",
        }  # fmt: skip
        verb = verbs.get((k.kind, role), role)
        names = k.writer if role == "write" else k.reader
        raise ConfigError(
            f"{service} may not {verb} {suffix}: the key table (wmr/keys.py) gives it to {names}; add "
            f"{service} to the row if it should"
        )


def roles(service: str) -> dict[str, list[str]]:
    """What the table gives ``service``: {"publishes", "subscribes", "answers", "sends", "watches"} -> suffixes."""
    out: dict[str, list[str]] = {"publishes": [], "subscribes": [], "answers": [], "sends": [], "watches": []}
    for k in KEYS:
        if k.kind == "liveliness":
            if service in k.readers:
                out["watches"].append(k.suffix)
            continue
        if service in k.writers:
            out["publishes" if k.kind == "pub" else "answers"].append(k.suffix)
        if service in k.readers:
            out["subscribes" if k.kind == "pub" else "sends"].append(k.suffix)
    return out


def epilog(service: str) -> str:
    """The ``keys:`` paragraph of a service's ``--help``, from the table."""
    lines = ["keys (below wmr/<robot>/, from wmr/keys.py; `wmr keys` lists them all):"]
    for verb, suffixes in roles(service).items():
        if suffixes:
            lines.append(f"  {verb:11s} {', '.join(suffixes)}")
    return "\n".join(lines) + "\n"


def alive_key(robot: str, service: str) -> str:
    return f"{PREFIX}/{robot}/alive/{service}"


def robot_prefix(robot: str) -> str:
    """``wmr/<robot>/``: what every key of ``robot`` starts with."""
    return f"{PREFIX}/{robot}/"


def every_key(robot: str) -> str:
    """The key expression of every key of ``robot`` (``wmr/<robot>/**``: the recorder's tap)."""
    return robot_prefix(robot) + "**"


def with_robot(key: str, robot: str) -> str:
    """``key`` (``wmr/<other>/<suffix>``) for ``robot`` instead; another key unchanged."""
    prefix, _, rest = key.partition("/")
    _old, sep, suffix = rest.partition("/")
    if prefix != PREFIX or not sep:
        return key
    return robot_prefix(robot) + suffix


def _range(prop: dict[str, Any]) -> str:
    """A field's bound as the schema states it (decode refuses values outside)."""
    for alt in prop.get("anyOf", ()) or ():  # e.g. a table or null
        if isinstance(alt, dict) and _range(alt):
            return _range(alt)
    lo, hi = prop.get("minimum"), prop.get("maximum")
    if lo is not None or hi is not None:
        return f"{'' if lo is None else f'{lo:g}'} .. {'' if hi is None else f'{hi:g}'}"
    if prop.get("maxLength") is not None:
        return f"<= {prop['maxLength']} chars"
    if prop.get("maxProperties") is not None:
        return f"<= {prop['maxProperties']} entries"
    return ""


def markdown(robot: str = "<robot>") -> str:
    """The key table as Markdown (``docs/keys.md``)."""
    lines = [
        "# Zenoh keys",
        "",
        "Generated by `wmr keys --markdown` from `wmr/keys.py`; do not edit by hand.",
        "Payloads are JSON (`application/json`) of the message types in `wmr/messages.py`;",
        "queries take the request type as payload and reply with `CommandReply`.",
        "",
        "Written by: who puts a pub key or answers a query; read by: who subscribes to it or sends the query.",
        "A service may declare only what its rows give it (it fails at start otherwise); the recorder reads",
        "every pub key and replay writes back those of its recording.",
        "",
        "| key | kind | written by | read by | rate | payload | what |",
        "|---|---|---|---|---|---|---|",
    ]
    for k in KEYS:
        payload = f"`{k.schema.__name__}`" if k.schema else "–"
        lines.append(f"| `{k.key(robot)}` | {k.kind} | {k.writer} | {k.reader} | {k.rate} | {payload} | {k.what} |")
    lines += ["", "## Message fields", ""]
    for msg in m.MESSAGES:
        lines.append(f"### `{msg.__name__}`")
        lines.append("")
        lines.append((msg.__doc__ or "").strip().splitlines()[0])
        lines.append("")
        props = m.schema(msg)["$defs"][msg.__name__].get("properties", {})
        if props:
            lines.append("| field | type | range | unit / meaning |")
            lines.append("|---|---|---|---|")
            for name, p in props.items():
                lines.append(f"| `{name}` | {p.get('type', 'object')} | {_range(p)} | {p.get('description', '')} |")
            lines.append("")
    lines += _parameter_ranges()
    return "\n".join(lines) + "\n"


def _parameter_ranges() -> list[str]:
    """The ranges of the values inside the parameter tables, from the code that checks them."""
    from wmr import disturbances as d
    from wmr import trajectories as tr
    from wmr.controllers import GAIN_BOUNDS

    lines = [
        "## Limits on the wire",
        "",
        f"`decode` refuses a payload larger than {m.MAX_PAYLOAD_BYTES} bytes or nested deeper than {m.MAX_DEPTH} "
        "objects/arrays before parsing it. A value outside its field's range above is refused with an error naming "
        "the field, the range and the unit. Every query is answered (`CommandReply`), errors included; a service "
        "never publishes a message its receivers would refuse (it is dropped, counted and logged once a second).",
        "",
        "## Parameter ranges",
        "",
        "The values inside `trajectory_params`, `controller_params` / `SetGains.params` and "
        "`SetDisturbance.profile` are checked where they are interpreted. Booleans and text are no numbers.",
        "",
        f"Trajectories (`wmr.trajectories.make_trajectory`): the whole path stays in the arena "
        f"(abs(x), abs(y) <= {tr.ARENA_M:g} m), its peak speed <= {tr.SPEED_MAX:g} m/s and its peak acceleration "
        f"<= {tr.ACCEL_MAX:g} m/s^2 (what the robot can follow); waypoint lists hold at most "
        f"{tr.WAYPOINTS_MAX} points.",
        "",
        "| trajectory | parameter | range | unit |",
        "|---|---|---|---|",
    ]
    for traj, params in tr.BOUNDS.items():
        lines += [f"| {traj} | `{k}` | {lo:g} .. {hi:g} | {unit} |" for k, (lo, hi, unit) in params.items()]
    lines += ["", "Controller gains (`wmr.controllers.make_controller`, every run and `controller/gains`):", "",
              "| parameter | range | unit |", "|---|---|---|"]  # fmt: skip
    lines += [f"| `{k}` | {lo:g} .. {hi:g} | {unit} |" for k, (lo, hi, unit) in GAIN_BOUNDS.items()]
    lines += [
        "",
        "Disturbance profiles as data (`wmr.disturbances.profile_from_dict`, files and `sim/disturbance`): a "
        "signal's peak is abs(offset) + the sum of abs(amplitude) and abs(step value), its peak rate the sum of "
        f"abs(amplitude * omega); sine omega within +-{d.OMEGA_MAX:g} rad/s, phase within +-{d.PHASE_MAX:g} rad, step "
        f"and payload-change times within +-{d.T_MAX:g} s (payload changes from 0), abs(add_kg) <= "
        f"{d.PAYLOAD_STEP_MAX_KG:g} kg (the carried total is held within 0 .. {m.PAYLOAD_MAX_KG:g} kg), at most "
        f"{d.ITEMS_MAX} sines, steps or payload changes per list.",
        "",
        "| signal | peak | peak rate |",
        "|---|---|---|",
    ]
    lines += [
        f"| `{k}` | {peak:g} {unit} | {rate:g} {unit}/s |".replace(" /s", " 1/s").replace("m/s/s", "m/s^2")
        for k, (peak, rate, unit) in d.SIGNAL_PEAK.items()
    ]
    lines.append("")
    return lines

"""The simulated robot as a real-time process: ``wmr.model.advance`` locked to the wall clock.

One asyncio task wakes every ~2 ms and steps the plant (slip kinematics, wheel dynamics,
motors and the wheel-speed PI of ``wmr.model``) by as many physics steps as the wall clock has
moved on. Around that loop:

* ``--serial``: the wheels are driven as on the robot, by an emulated wheel microcontroller
  (``wmr.mcu``, the firmware's logic and PI) on a pseudo-terminal, run
  inside this loop at the PI rate: its encoders count the wheel angles, its voltages drive the
  motors. ``wmr motor_bridge --port <pty>`` talks to it; ``--pty-link PATH`` makes a symlink to
  the pty there. ``--mcu-listen HOST:PORT`` serves the MCU's port on TCP instead, for a bridge
  in another container or machine (``wmr motor_bridge --port socket://HOST:PORT``). The
  simulator then neither takes ``wheels/cmd`` nor publishes ``wheels/state`` (the bridge does,
  from the MCU's feedback); ``sim/unplug`` unplugs the port for a while.
* ``wheels/cmd`` in (without ``--serial``): set-points clamped to the robot's ``wheel_speed_limit``; a failsafe zeroes
  them when no valid command came for ``cmd_timeout_s`` or the controller's liveliness token
  disappears (``command_source = "timeout"``) until a fresh command arrives;
* ``pose`` out at ``pose_hz``: what a ceiling camera would report, the true pose of M at the
  capture instant plus Gaussian noise, delivered ``pose_latency_s`` later, stamped at capture;
* ``wheels/state`` and ``sim/truth`` out at ``state_hz``;
* queryables ``sim/reset``, ``sim/payload`` and ``sim/disturbance``.

The simulated time ``t_sim`` restarts at 0 on ``sim/reset``; physics step ``k`` after the
reset happened at ``origin + k / physics_hz`` on the monotonic clock, which is how poses get
their capture stamps. If the process falls more than :data:`MAX_LAG_S` behind (suspended
machine), the missed time is skipped, not simulated, and a warning says so.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import functools
import logging
import math
import os
import random
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common.node import Node, add_zenoh_args, load_config_file, run_service, zenoh_settings_from_args
from services.simulator.serial_ports import PtyPort, TcpPort, parse_address
from services.simulator.simavr import SimavrLink
from wmr import keys
from wmr.disturbances import (
    BUILTIN_PROFILES,
    DisturbanceGrid,
    DisturbanceProfile,
    load_profile,
    profile_from_dict,
)
from wmr.errors import ConfigError, require_finite, require_non_negative, require_positive
from wmr.mcu import Encoders, McuConfig, McuEmulator
from wmr.messages import (
    ARENA_M,
    PAYLOAD_MAX_KG,
    CommandReply,
    PoseMsg,
    ResetPose,
    SetDisturbance,
    SetPayload,
    SimTruth,
    UnplugSerial,
    WheelCommandMsg,
    WheelState,
)
from wmr.model import PlantConsts, PlantState, advance, initial_state, plant_consts, slip_at
from wmr.params import InnerLoopParams, MotorParams, Payload, PlantParams, RobotParams, design_inner_loop
from wmr.types import Pose

log = logging.getLogger("wmr.simulator")
NEVER = sys.maxsize  #: a physics step that never comes (e.g. no own poses with pose_hz = 0)

TICK_S = 0.002  #: how often the loop wakes up, s
MAX_LAG_S = 0.5  #: further behind the wall clock than this, skip ahead instead of catching up
GRID_S = 1.0  #: the disturbance profile is sampled this many seconds at a time
STATS_EVERY_S = 60.0  #: how often the loop logs its CPU use and timing

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class SimulatorConfig:
    """Everything the simulator service runs with. See :func:`config_from` for where it comes from."""

    physics_hz: float = 1000.0  #: plant integration rate, Hz
    pose_hz: float = 30.0  #: camera frame rate, Hz
    pose_noise_m: float = 0.0  #: std of the camera's position noise, m
    pose_noise_rad: float = 0.0  #: std of the camera's heading noise, rad
    pose_latency_s: float = 0.0  #: capture-to-publication delay of the camera, s
    state_hz: float = 100.0  #: rate of wheels/state and sim/truth, Hz
    cmd_timeout_s: float = 0.25  #: set-points go to zero when no command came for this long, s
    disturbance: str = "none"  #: built-in profile name or a .toml/.json profile file
    load_kg: float = 0.0  #: payload at start (at G); the inner-loop PI is designed for it
    x0: float = 0.9  #: initial pose of M, m (near the start of the default circle)
    y0: float = -0.1  #: m
    theta0: float = math.pi / 2  #: rad
    seed: int = 0  #: seed of the camera noise
    controller_service: str = "controller"  #: whose liveliness token ``alive/<name>`` is watched
    serial: bool = False  #: wheels driven by an emulated MCU on a pty (see module doc)
    pty_link: str = ""  #: with serial: symlink to the pty's slave made here
    mcu_listen: str = ""  #: with serial: serve the MCU's port on TCP at HOST:PORT instead of a pty
    mcu_baud: int = 115200  #: the emulated MCU's UART baud rate
    mcu_ticks_per_rev: int = 76600  #: encoder counts per wheel revolution
    mcu_feedback_hz: int = 100  #: the MCU's feedback rate
    mcu: str = "emulator"  #: with serial: "emulator" (Python) or "simavr" (the real firmware in simavr)
    robot: RobotParams = field(default_factory=RobotParams)
    motor: MotorParams = field(default_factory=MotorParams)
    inner_loop: InnerLoopParams = field(default_factory=InnerLoopParams)

    def __post_init__(self) -> None:
        for name in ("physics_hz", "state_hz", "cmd_timeout_s"):
            require_positive(name, getattr(self, name))
        for name in ("pose_hz", "pose_noise_m", "pose_noise_rad", "pose_latency_s", "load_kg"):
            require_non_negative(name, getattr(self, name))
        for name in ("x0", "y0", "theta0"):
            require_finite(name, getattr(self, name))
        if max(abs(self.x0), abs(self.y0)) > ARENA_M:
            raise ConfigError(f"x0, y0 must be within the arena, abs <= {ARENA_M:g} m, got ({self.x0}, {self.y0})")
        if self.load_kg > PAYLOAD_MAX_KG:
            raise ConfigError(f"load_kg must be within 0 .. {PAYLOAD_MAX_KG:g} kg, got {self.load_kg}")
        for name in ("pose_hz", "state_hz"):
            if getattr(self, name) > self.physics_hz:
                raise ConfigError(f"{name} ({getattr(self, name)}) cannot exceed physics_hz ({self.physics_hz})")
        for name in ("mcu_baud", "mcu_ticks_per_rev", "mcu_feedback_hz"):
            require_positive(name, getattr(self, name))
        if self.mcu_listen:
            if not self.serial:
                raise ConfigError("mcu_listen needs serial (--serial): it serves the emulated MCU's port")
            if self.pty_link:
                raise ConfigError("give pty_link or mcu_listen, not both: the MCU has one serial port")
            try:
                parse_address(self.mcu_listen)
            except ValueError as exc:
                raise ConfigError(f"mcu_listen: {exc}") from None
        if self.mcu not in ("emulator", "simavr"):
            raise ConfigError(f"mcu must be 'emulator' or 'simavr', got {self.mcu!r}")
        if self.mcu == "simavr":
            if not self.serial:
                raise ConfigError("mcu simavr needs serial (--serial): the firmware drives the wheels")
            if self.mcu_listen:
                raise ConfigError("mcu simavr serves its UART on a pty: give pty_link, not mcu_listen")
            from services.simulator.simavr import missing_tools

            if missing_tools():
                raise ConfigError(f"mcu simavr needs the AVR toolchain and simavr: {missing_tools()}")
        if self.serial and (self.inner_loop.rate_hz % self.mcu_feedback_hz or self.mcu_feedback_hz > 1000):
            raise ConfigError(f"mcu_feedback_hz ({self.mcu_feedback_hz}) must divide inner_loop rate_hz")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed must be a whole number >= 0, got {self.seed!r}")
        if not isinstance(self.disturbance, str) or not self.disturbance:
            raise ConfigError(f"disturbance must be a profile name or file, got {self.disturbance!r}")
        if not isinstance(self.controller_service, str) or not _NAME_RE.match(self.controller_service):
            raise ConfigError(
                f"controller_service must be a service name (letters, digits, _ . -), got {self.controller_service!r}"
            )
        self.plant  # noqa: B018 - builds PlantParams, which checks inner_loop rate_hz against physics_hz

    @property
    def plant(self) -> PlantParams:
        """The core's plant parameters (the initial load sits at G)."""
        return PlantParams(
            robot=self.robot,
            payload=Payload(mass_kg=self.load_kg),
            motor=self.motor,
            inner_loop=self.inner_loop,
            physics_hz=self.physics_hz,
        )


# --- configuration: file, then env, then flags -----------------------------------------------

#: Scalar fields: (type, flag, help). Each also reads the env variable WMR_SIM_<FIELD>.
SCALARS: dict[str, tuple[type, str, str]] = {
    "physics_hz": (float, "--physics-hz", "plant integration rate, Hz"),
    "pose_hz": (float, "--pose-hz", "camera (pose) rate, Hz; 0: publish no poses (camera-sim + vision do)"),
    "pose_noise_m": (float, "--pose-noise-m", "std of the camera's position noise, m"),
    "pose_noise_rad": (float, "--pose-noise-rad", "std of the camera's heading noise, rad"),
    "pose_latency_s": (float, "--pose-latency", "camera capture-to-publication delay, s"),
    "state_hz": (float, "--state-hz", "rate of wheels/state and sim/truth, Hz"),
    "cmd_timeout_s": (float, "--cmd-timeout", "zero the set-points after this long without a command, s"),
    "disturbance": (str, "--disturbance", f"one of {', '.join(BUILTIN_PROFILES)}, or a .toml/.json profile file"),
    "load_kg": (float, "--load-kg", "payload at start, kg (at G; the inner loop is tuned for it)"),
    "x0": (float, "--x0", "initial x of M, m"),
    "y0": (float, "--y0", "initial y of M, m"),
    "theta0": (float, "--theta0", "initial heading, rad"),
    "seed": (int, "--seed", "seed of the camera noise"),
    "controller_service": (str, "--controller-service", "service whose liveliness token is watched"),
    "serial": (bool, "--serial", "drive the wheels through an emulated MCU on a pty (for wmr motor_bridge)"),
    "pty_link": (str, "--pty-link", "with --serial: make a symlink to the pty at this path"),
    "mcu_listen": (
        str,
        "--mcu-listen",
        "with --serial: serve the MCU's port on TCP at HOST:PORT instead of a pty "
        "(the bridge opens socket://HOST:PORT)",
    ),
    "mcu_baud": (int, "--mcu-baud", "with --serial: the emulated MCU's baud rate"),
    "mcu_ticks_per_rev": (int, "--mcu-ticks-per-rev", "with --serial: encoder counts per wheel revolution"),
    "mcu_feedback_hz": (int, "--mcu-feedback-hz", "with --serial: the MCU's feedback rate, Hz"),
    "mcu": (
        str,
        "--mcu",
        "with --serial: emulator (the firmware's logic in Python, default) or simavr (the Uno build of "
        "firmware/wmr_dob_fw in simavr; its encoders follow these wheels, its PWM pins drive these motors; "
        "the mcu_* settings are then the firmware's own)",
    ),
}
#: Tables of the config file that hold the core's parameter dataclasses.
TABLES: dict[str, type] = {"robot": RobotParams, "motor": MotorParams, "inner_loop": InnerLoopParams}


def env_name(field_name: str) -> str:
    return f"WMR_SIM_{field_name.upper()}"


def _coerce(name: str, kind: type, value: Any, where: str) -> Any:
    """``value`` as ``kind`` or a ConfigError naming ``name`` and where it came from."""
    if kind is bool:
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
        if not isinstance(value, bool):
            raise ConfigError(f"{name} ({where}) must be true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} ({where}) must be a string, got {value!r}")
        return value
    if isinstance(value, bool):
        raise ConfigError(f"{name} ({where}) must be a number, got {value!r}")
    if isinstance(value, str):
        try:
            value = kind(value)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise ConfigError(f"{name} ({where}) must be {what}, got {value!r}") from None
    if kind is int:
        if not isinstance(value, int):
            raise ConfigError(f"{name} ({where}) must be a whole number, got {value!r}")
        return value
    if not isinstance(value, (int, float)):
        raise ConfigError(f"{name} ({where}) must be a number, got {value!r}")
    return float(value)


def _table(name: str, kind: type, data: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file: [{name}] must be a table, got {data!r}")
    allowed = {f.name for f in dataclasses.fields(kind)}
    unknown = set(data) - allowed
    if unknown:
        raise ConfigError(f"config file: [{name}] has unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"config file: {name}.{k} must be a number, got {v!r}")
    return kind(**data)


def config_from(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> SimulatorConfig:
    """The config from the TOML ``file`` dict, then ``WMR_SIM_<FIELD>`` env variables, then the
    flags in ``args`` (attributes named like the fields; ``None`` = not given).

    Raises ConfigError naming the field for anything invalid, including an unknown disturbance.
    """
    env = os.environ if env is None else env
    file = dict(file or {})
    unknown = set(file) - set(SCALARS) - set(TABLES)
    if unknown:
        raise ConfigError(
            f"config file: unknown keys {sorted(unknown)}; allowed: {sorted(SCALARS)} and tables {sorted(TABLES)}"
        )
    values: dict[str, Any] = {}
    for name, (kind, flag, _) in SCALARS.items():
        if name in file:
            values[name] = _coerce(name, kind, file[name], "config file")
        if env.get(env_name(name), "") != "":
            values[name] = _coerce(name, kind, env[env_name(name)], f"env {env_name(name)}")
        given = getattr(args, name, None) if args is not None else None
        if given is not None:
            values[name] = _coerce(name, kind, given, flag)
    for name, kind in TABLES.items():
        if name in file:
            values[name] = _table(name, kind, file[name])
    cfg = SimulatorConfig(**values)
    profile = load_profile(cfg.disturbance)  # an unknown name or a bad file fails here, not at run time
    if not _grid_finite(_sample(profile, 0.0, 1.0 / cfg.physics_hz, round(GRID_S * cfg.physics_hz))):
        raise ConfigError(f"disturbance {cfg.disturbance!r} gives non-finite values or rates")
    return cfg


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr simulator",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "The simulated robot in real time: plant, motors and inner loop from wmr.model, a camera\n"
            "publishing the pose, wheel commands taken on wheels/cmd.\n"
            "Settings come from --config FILE, then WMR_SIM_<FIELD> env variables, then the flags."
        ),
        epilog=(
            "keys (below wmr/<robot>/):\n"
            "  publishes   pose, wheels/state, sim/truth\n"
            "  subscribes  wheels/cmd\n"
            "  answers     sim/reset, sim/payload, sim/disturbance\n"
            "  watches     alive/<controller-service> (set-points to zero when it disappears)\n"
            "\n"
            "example:\n"
            "  wmr simulator --connect tcp/127.0.0.1:7447 --disturbance realistic --pose-noise-m 0.002\n"
        ),
    )
    add_zenoh_args(p)
    p.add_argument(
        "--config",
        metavar="FILE",
        default=os.environ.get("WMR_SIM_CONFIG"),
        help="TOML file with any of the fields below (underscored names) and [robot], [motor], "
        "[inner_loop] tables (env WMR_SIM_CONFIG)",
    )
    defaults = SimulatorConfig()
    for name, (kind, flag, text) in SCALARS.items():
        default = getattr(defaults, name)
        if kind is bool:
            p.add_argument(flag, dest=name, action="store_const", const=True, default=None,
                           help=f"{text} (default off; env {env_name(name)})")  # fmt: skip
            continue
        shown = "pi/2" if name == "theta0" else f"{default:g}" if isinstance(default, float) else str(default)
        p.add_argument(
            flag,
            dest=name,
            type=kind,
            default=None,
            metavar="NAME" if kind is str else ("N" if kind is int else "X"),
            help=f"{text} (default {shown}; env {env_name(name)})",
        )
    return p


def main(argv: list[str] | None = None) -> int:
    """``wmr simulator``: parse, build the config, run until SIGINT/SIGTERM."""
    a = build_parser().parse_args(argv)
    try:
        if a.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
            raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
        cfg = config_from(a, load_config_file(a.config))
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr simulator: error: {exc}", file=sys.stderr)
        return 2

    async def body(node: Node) -> None:
        await simulator(node, cfg)

    return run_service("simulator", a.robot, settings, body, a.log_level)


# --- the service -----------------------------------------------------------------------------


def wrap_angle(a: float) -> float:
    """``a`` in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _sample(profile: DisturbanceProfile, t0: float, dt: float, n: int) -> DisturbanceGrid:
    """``profile.grid`` without numpy's overflow warnings (non-finite samples are caught later)."""
    with np.errstate(all="ignore"):
        return profile.grid(t0, dt, n)


def _grid_finite(grid: DisturbanceGrid) -> bool:
    return all(math.isfinite(v) for column in grid for v in column)


def _guarded(fn: Callable[[Any, Any], CommandReply]) -> Callable[[Any, Any], CommandReply]:
    """A queryable handler that answers ok=false instead of raising (ConfigError passes through
    to Node, which replies with its message)."""

    @functools.wraps(fn)
    def wrapper(self: Any, req: Any) -> CommandReply:
        try:
            return fn(self, req)
        except ConfigError:
            raise
        except Exception as exc:
            log.exception("%s failed", fn.__name__)
            return CommandReply(ok=False, error=f"{type(exc).__name__}: {exc}")

    return wrapper


class Simulator:
    """The plant, its clock and its I/O. Every method runs on the event loop, so nothing races."""

    state: PlantState

    def __init__(self, node: Node, cfg: SimulatorConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.plant = cfg.plant
        self.hz = cfg.physics_hz
        self.dt = 1.0 / cfg.physics_hz
        self.limit = cfg.robot.wheel_speed_limit
        self.grid_n = max(1, round(GRID_S * cfg.physics_hz))
        self.max_lag_steps = round(MAX_LAG_S * cfg.physics_hz)
        self.rng = random.Random(cfg.seed)
        self._consts: dict[float, PlantConsts] = {}
        self.profile: DisturbanceProfile = load_profile(cfg.disturbance)
        self.payload = cfg.load_kg  #: payload set (at start or by sim/payload), kg
        self.total_payload = -1.0  #: payload carried now (with the profile's changes), kg
        self.consts = self._consts_for(cfg.load_kg)
        # command state
        self.sp_r = self.sp_l = 0.0
        self.source = "none"
        self.last_cmd = -math.inf  #: monotonic time of the last valid command
        # output state
        self.pose_seq = 0
        self.state_seq = 0
        self.pending: deque[tuple[float, PoseMsg]] = deque()  #: (monotonic due time, pose) for the latency
        # counters for the log
        self.diverged = 0
        self._diverged_logged = -math.inf  #: monotonic time of the last "diverged" log line
        self.skipped_s = 0.0
        self.ticks = 0
        self.max_tick_gap = 0.0
        self.last_tick = time.monotonic()
        self._stats_at = (time.monotonic(), time.process_time())
        self.key_cmd = node.key("wheels/cmd")
        self.put_pose = node.publisher("pose")
        self.put_state = None if cfg.serial else node.publisher("wheels/state")
        self.put_truth = node.publisher("sim/truth")
        self.mcu: McuEmulator | SimavrLink | None = None
        self.simavr: SimavrLink | None = None  #: the real firmware in simavr (mcu = "simavr")
        self.port: PtyPort | TcpPort | None = None
        if cfg.serial:
            self._make_mcu()
        self.restart(Pose(cfg.x0, cfg.y0, cfg.theta0))

    # --- the emulated microcontroller (serial mode) ---

    def _make_mcu(self) -> None:
        cfg, plant = self.cfg, self.plant
        self.mcu_every = self.consts.pi_every
        self.next_mcu_step = 0
        if cfg.mcu == "simavr":
            self.simavr = self.mcu = SimavrLink(cfg.pty_link or None)
            path = self.simavr.start()
            log.info("the firmware (Uno build) in simavr on %s%s at 115200 baud", path,
                     f" (link {cfg.pty_link})" if cfg.pty_link else "")  # fmt: skip
            return
        kp, ki = design_inner_loop(plant.robot.with_payload(plant.payload), plant.motor, plant.inner_loop)
        self.mcu = McuEmulator(
            McuConfig(
                pid_hz=round(plant.inner_loop.rate_hz), feedback_hz=cfg.mcu_feedback_hz,
                ticks_per_rev=cfg.mcu_ticks_per_rev, kp=kp, ki=ki, u_max=plant.motor.u_max,
                u_supply=plant.motor.u_max, speed_limit=cfg.robot.wheel_speed_limit, firmware=b"wmr-sim",
            )
        )  # fmt: skip
        self.encoders = Encoders(cfg.mcu_ticks_per_rev)
        self.mcu_every = self.consts.pi_every
        self.next_mcu_step = 0
        if cfg.mcu_listen:
            self.port = TcpPort(cfg.mcu_listen, cfg.mcu_baud)
            try:
                path = self.port.open()
            except OSError as exc:
                raise ConfigError(f"mcu_listen: cannot listen on {cfg.mcu_listen}: {exc.strerror or exc}") from None
            log.info("emulated MCU on %s (TCP: wmr motor_bridge --port %s)", path, path)
            return
        self.port = PtyPort(cfg.pty_link or None, cfg.mcu_baud)
        path = self.port.open()
        log.info("emulated MCU on %s%s at %d baud", path, f" (link {cfg.pty_link})" if cfg.pty_link else "",
                 cfg.mcu_baud)  # fmt: skip

    def _mcu_step(self, step: int) -> None:
        """One PID period of the MCU at physics step ``step``: encoders in, voltages out."""
        assert self.mcu is not None
        s = self.state
        if self.simavr is not None:  # the harness makes the encoder edges from these angles
            self.simavr.add_sample(self.origin + step * self.dt, s.phi_r, s.phi_l, s.w_r, s.w_l)
            u_r, u_l = self.simavr.control()
        else:
            u_r, u_l = self.mcu.control(*self.encoders.ticks(s.phi_r, s.phi_l))
        # advance() with kp = ki = 0 applies its integrator as the voltage: the MCU's, held.
        self.state = s._replace(int_r=u_r, int_l=u_l, u_r=u_r, u_l=u_l)
        self.next_mcu_step = step + self.mcu_every

    def _flush_serial(self) -> None:
        if self.mcu is not None and self.mcu.out:
            data = self.mcu.take_output()
            if self.port is not None:
                self.port.write(data)

    def on_serial(self) -> None:
        """Bytes from the host: handled at the MCU's present (the plant brought up to now first)."""
        if self.port is not None and self.mcu is not None:
            self.tick()  # reads the port first, then brings the plant up to now

    def _watch_serial(self, on: bool) -> None:
        if self.port is None or not self.port.is_open:
            return
        if on:
            self.port.watch(asyncio.get_running_loop(), self.on_serial)
        else:
            self.port.unwatch()

    async def on_unplug(self, req: UnplugSerial) -> CommandReply:
        if self.simavr is not None:
            return CommandReply(ok=False, error="the simavr MCU's pty belongs to its harness: unplug is not supported")
        if self.port is None:
            return CommandReply(ok=False, error="the simulator runs without --serial: no serial port to unplug")
        if not self.port.is_open:
            return CommandReply(ok=False, error="the serial port is already unplugged")
        self._watch_serial(False)
        self.port.close()
        log.warning("serial port unplugged for %.2f s", req.seconds)
        unplugged = time.time()
        await asyncio.sleep(req.seconds)
        try:
            path = self.port.open()
        except OSError as exc:  # TCP: the address was taken while unplugged
            log.error("serial port could not be plugged in again: %s", exc)
            return CommandReply(ok=False, error=f"could not plug the serial port in again: {exc}")
        self._watch_serial(True)
        log.info("serial port plugged in again: %s", path)
        return CommandReply(ok=True, detail={"unplugged_at": unplugged, "replugged_at": time.time(), "path": path})

    # --- time and plant ---

    def restart(self, pose: Pose) -> None:
        """The robot at rest at ``pose``, integrators cleared, simulated time 0 from now."""
        old = getattr(self, "state", None)
        self.state = initial_state(pose)
        if self.mcu is not None:  # the MCU lives on: its encoder counts carry on from where they were
            if old is not None and self.simavr is not None:
                self.simavr.rebase(old.phi_r, old.phi_l, 0.0, 0.0)
            elif old is not None:
                self.encoders.rebase(old.phi_r, old.phi_l, 0.0, 0.0)
            self.next_mcu_step = 0
        self.origin = time.monotonic()  #: monotonic time of physics step 0
        self.pose_k = self.state_k = 0
        self.next_pose_step = self.next_state_step = 0
        if self.cfg.pose_hz == 0:  # poses come from the camera and the vision service instead
            self.next_pose_step = NEVER
        self._refill_grid(0)
        self._update_payload()

    def _refill_grid(self, start: int) -> None:
        self.grid_start = start
        self.grid = _sample(self.profile, start * self.dt, self.dt, self.grid_n)

    def _consts_for(self, total_kg: float) -> PlantConsts:
        c = self._consts.get(total_kg)
        if c is None:
            if len(self._consts) >= 32:  # many sim/payload values: keep the cache small
                self._consts.clear()
            c = plant_consts(self.plant, total_kg - self.cfg.load_kg)
            if self.cfg.serial:  # the MCU's voltages drive the motors (see _mcu_step)
                c = c._replace(kp=0.0, ki=0.0)
            self._consts[total_kg] = c
        return c

    def _update_payload(self) -> None:
        add = self.profile.payload_add_at(self.state.step * self.dt) if self.profile.payload_changes else 0.0
        total = min(PAYLOAD_MAX_KG, max(0.0, self.payload + add))  # a profile's steps stay within 0 .. 50 kg
        if total != self.total_payload:
            self.total_payload = total
            self.consts = self._consts_for(total)

    def tick(self) -> None:
        """Bring the plant up to the wall clock, then publish whatever is due."""
        now = time.monotonic()
        epoch = time.time()
        dt = self.dt
        self.ticks += 1
        self.max_tick_gap = max(self.max_tick_gap, now - self.last_tick)
        self.last_tick = now
        self._failsafe(now)
        if self.port is not None and self.mcu is not None:
            # Host bytes first, at the MCU's present: after a stall they count as having come
            # in time (as they would have on the real board), not after the catch-up.
            data = self.port.read()
            if data:
                self.mcu.receive(data)
        target = math.floor((now - self.origin) * self.hz + 1e-9)
        behind = target - self.state.step
        if behind > self.max_lag_steps:
            log.warning(
                "simulator is %.2f s behind the wall clock (machine suspended or overloaded?): "
                "skipping ahead; that time is not simulated",
                behind * dt,
            )
            self.origin += behind * dt
            self.skipped_s += behind * dt
            target = self.state.step
        self._update_payload()
        while True:
            step = self.state.step
            while step >= self.next_pose_step:
                self._capture(now, epoch)
            if step >= self.next_state_step:
                self._publish_state(now, epoch)
            if self.mcu is not None and step >= self.next_mcu_step:
                self._mcu_step(step)
            if step >= target:
                break
            end = min(target, self.next_pose_step, self.next_state_step, self.grid_start + self.grid_n)
            if self.mcu is not None:
                end = min(end, self.next_mcu_step)
            good = self.state
            try:
                self.state = advance(
                    good, self.sp_r, self.sp_l, step * dt, end - step, self.consts, self.profile,
                    self.grid, step - self.grid_start,
                )  # fmt: skip
            except (ValueError, OverflowError, ZeroDivisionError):  # math.cos(inf) and the like
                self._diverged(good, end)
            else:
                if not _finite(*self.state[:11]):
                    self._diverged(good, end)
            if self.state.step >= self.grid_start + self.grid_n:
                self._refill_grid(self.state.step)
        while self.pending and self.pending[0][0] <= now:
            self.put_pose(self.pending.popleft()[1])
        self._flush_serial()
        if self.simavr is not None:  # the wheels' angles of this tick, for the firmware's encoders
            self.simavr.flush()
        if now - self._stats_at[0] >= STATS_EVERY_S:
            self._log_stats(now)

    def _diverged(self, good: PlantState, step: int) -> None:
        """The plant left the finite numbers: stop the robot where it last was."""
        self.diverged += 1
        mono = time.monotonic()
        if mono - self._diverged_logged >= 1.0:  # at most once a second, with the count
            self._diverged_logged = mono
            log.error(
                "the plant diverged (%d times so far; disturbance %r too strong?): the robot is stopped "
                "at its last finite pose and the set-points are zeroed",
                self.diverged,
                self.profile.name,
            )
        self.state = good._replace(w_r=0.0, w_l=0.0, int_r=0.0, int_l=0.0, u_r=0.0, u_l=0.0, step=step)
        self._zero("timeout")

    def _stamp(self, step: int, now: float, epoch: float) -> float:
        """Wall-clock (epoch) time at which physics step ``step`` happened."""
        return max(0.0, epoch - (now - (self.origin + step * self.dt)))

    def _capture(self, now: float, epoch: float) -> None:
        """A camera frame of the current state (which is at the frame's capture step)."""
        s, cfg = self.state, self.cfg
        nx = self.rng.gauss(0.0, cfg.pose_noise_m) if cfg.pose_noise_m else 0.0
        ny = self.rng.gauss(0.0, cfg.pose_noise_m) if cfg.pose_noise_m else 0.0
        nth = self.rng.gauss(0.0, cfg.pose_noise_rad) if cfg.pose_noise_rad else 0.0
        self.pose_seq += 1
        pose = PoseMsg(
            stamp=self._stamp(s.step, now, epoch),
            seq=self.pose_seq,
            x=s.x + nx,
            y=s.y + ny,
            theta=wrap_angle(s.theta + nth),
            source="sim-camera",
        )
        self.pending.append((self.origin + s.step * self.dt + cfg.pose_latency_s, pose))
        self.pose_k += 1
        self.next_pose_step = round(self.pose_k * self.hz / cfg.pose_hz)

    def _publish_state(self, now: float, epoch: float) -> None:
        s, c = self.state, self.consts
        stamp = self._stamp(s.step, now, epoch)
        t = s.step * self.dt
        self.state_seq += 1
        self.state_k += 1
        self.next_state_step = round(self.state_k * self.hz / self.cfg.state_hz)
        if self.put_state is not None:
            self._put_wheels(stamp, s)
        slip = slip_at(self.profile, t, s.w_r, s.w_l, c.r)
        self.put_truth(
            SimTruth(
                stamp=stamp, t_sim=t, x=s.x, y=s.y, theta=s.theta, right=s.w_r, left=s.w_l,
                gamma_dot_right=slip.gd_r, gamma_dot_left=slip.gd_l, eta_dot=slip.eta_dot,
                payload_kg=self.total_payload, disturbance=self.profile.name,
            )
        )  # fmt: skip

    def _put_wheels(self, stamp: float, s: PlantState) -> None:
        assert self.put_state is not None
        self.put_state(
            WheelState(
                stamp=stamp, seq=self.state_seq, right=s.w_r, left=s.w_l, angle_right=s.phi_r, angle_left=s.phi_l,
                setpoint_right=self.sp_r, setpoint_left=self.sp_l, voltage_right=s.u_r, voltage_left=s.u_l,
                command_source=self.source,
            )
        )  # fmt: skip

    def _log_stats(self, now: float) -> None:
        wall0, cpu0 = self._stats_at
        cpu = time.process_time()
        log.info(
            "t_sim %.1f s; cpu %.1f %% of one core; %d ticks, longest gap %.1f ms; rejected %d; skipped %.1f s",
            self.state.step * self.dt,
            100.0 * (cpu - cpu0) / max(now - wall0, 1e-9),
            self.ticks,
            1000.0 * self.max_tick_gap,
            sum(self.node.rejected.values()),
            self.skipped_s,
        )
        self._stats_at = (now, cpu)
        self.ticks = 0
        self.max_tick_gap = 0.0

    # --- commands and failsafe ---

    def _zero(self, source: str) -> None:
        self.sp_r = self.sp_l = 0.0
        self.source = source
        self.last_cmd = -math.inf

    def _failsafe(self, now: float) -> None:
        if self.mcu is None and self.source in ("command", "estop") and now - self.last_cmd > self.cfg.cmd_timeout_s:
            log.warning("no wheel command for %.2f s: set-points to zero", self.cfg.cmd_timeout_s)
            self._zero("timeout")

    def on_command(self, cmd: WheelCommandMsg) -> None:
        if not _finite(cmd.right, cmd.left):
            self.node.reject(self.key_cmd, f"non-finite set-point ({cmd.right}, {cmd.left})")
            return
        self.tick()  # the old set-points up to now, the new ones from now on
        lim = self.limit
        self.sp_r = min(max(cmd.right, -lim), lim)
        self.sp_l = min(max(cmd.left, -lim), lim)
        if self.source not in ("command", "estop"):
            log.info("wheel commands (re)started")
        self.source = "estop" if cmd.reason == "estop" else "command"
        self.last_cmd = time.monotonic()

    def on_liveliness(self, key: str, alive: bool) -> None:
        if alive:
            log.info("%s is alive", key)
            return
        self.tick()
        log.warning("%s disappeared: set-points to zero until a fresh command", key)
        if self.source in ("command", "estop"):
            self._zero("timeout")

    # --- queryables ---

    @_guarded
    def on_reset(self, req: ResetPose) -> CommandReply:
        # ResetPose's schema holds x, y within the arena (wmr.messages.ARENA_M) and theta finite.
        if not _finite(req.x, req.y, req.theta) or max(abs(req.x), abs(req.y)) > ARENA_M:
            return CommandReply(
                ok=False,
                error=f"reset pose must be within the arena, abs(x), abs(y) <= {ARENA_M:g} m, "
                f"got ({req.x}, {req.y}, {req.theta})",
            )
        theta = math.remainder(req.theta, 2.0 * math.pi)  # wrapped to [-pi, pi]
        self.tick()
        self._zero("none")
        self.restart(Pose(req.x, req.y, theta))
        log.info("reset to (%.3f, %.3f, %.3f); simulated time restarts", req.x, req.y, theta)
        self.tick()
        return CommandReply(ok=True, detail={"x": req.x, "y": req.y, "theta": theta, "t_sim": 0.0})

    @_guarded
    def on_payload(self, req: SetPayload) -> CommandReply:
        if not (math.isfinite(req.mass_kg) and 0.0 <= req.mass_kg <= PAYLOAD_MAX_KG):  # the schema's bound too
            return CommandReply(
                ok=False, error=f"payload mass_kg must be within 0 .. {PAYLOAD_MAX_KG:g} kg, got {req.mass_kg}"
            )
        self.tick()
        self.payload = req.mass_kg
        self._update_payload()
        log.info("payload %.3f kg (carried now: %.3f kg)", req.mass_kg, self.total_payload)
        return CommandReply(ok=True, detail={"payload_kg": self.total_payload, "t_sim": self.state.step * self.dt})

    @_guarded
    def on_disturbance(self, req: SetDisturbance) -> CommandReply:
        if req.profile is not None:
            data = dict(req.profile)
            if req.name and "name" not in data:
                data["name"] = req.name
            profile = profile_from_dict(data, source="disturbance profile")
        elif req.name in BUILTIN_PROFILES:
            profile = BUILTIN_PROFILES[req.name]
        elif not req.name:
            return CommandReply(ok=False, error="give a disturbance name or a profile")
        else:
            return CommandReply(
                ok=False,
                error=f"unknown disturbance {req.name!r}: use one of {sorted(BUILTIN_PROFILES)}, "
                "or send the profile itself as data",
            )
        self.tick()
        step = self.state.step
        grid = _sample(profile, step * self.dt, self.dt, self.grid_n)
        if not _grid_finite(grid):
            return CommandReply(ok=False, error=f"disturbance {profile.name!r} gives non-finite values or rates")
        self.profile, self.grid_start, self.grid = profile, step, grid
        self._update_payload()
        log.info("disturbance %r from t_sim = %.3f s", profile.name, self.state.step * self.dt)
        return CommandReply(ok=True, detail={"disturbance": profile.name, "t_sim": self.state.step * self.dt})

    # --- wiring ---

    def declare(self) -> None:
        """Take commands, answer queries and watch the controller (outputs exist from __init__)."""
        n = self.node
        if self.mcu is None:
            n.subscribe("wheels/cmd", WheelCommandMsg, self.on_command)
        n.queryable("sim/reset", ResetPose, self.on_reset)
        n.queryable("sim/payload", SetPayload, self.on_payload)
        n.queryable("sim/disturbance", SetDisturbance, self.on_disturbance)
        n.queryable("sim/unplug", UnplugSerial, self.on_unplug)
        n.refuse_unknown("sim")
        if self.mcu is None:
            n.watch_liveliness(keys.alive_key(n.robot, self.cfg.controller_service), self.on_liveliness)

    async def run(self) -> None:
        """Tick every TICK_S until cancelled (simulated time starts at 0 here)."""
        self.restart(Pose(self.cfg.x0, self.cfg.y0, self.cfg.theta0))
        next_wake = time.monotonic()
        self._watch_serial(True)
        try:
            while True:
                self.tick()
                next_wake += TICK_S
                delay = next_wake - time.monotonic()
                if delay < 0.0:  # late: do not try to make up wake-ups
                    next_wake = time.monotonic()
                    delay = 0.0
                await asyncio.sleep(delay)
        finally:
            if self.port is not None:
                self._watch_serial(False)
                self.port.close()
            if self.simavr is not None:
                st = self.simavr.stop()
                log.info("%s", st.line if st else f"the simavr harness ended: {self.simavr.mcu.stderr[-500:]}")


async def simulator(node: Node, cfg: SimulatorConfig) -> None:
    """Run the simulated robot on ``node`` until cancelled."""
    sim = Simulator(node, cfg)
    sim.declare()
    log.info(
        "simulating robot %r: physics %g Hz, pose %g Hz (noise %g m / %g rad, latency %g s), "
        "state %g Hz, disturbance %r, load %g kg, start (%g, %g, %g)",
        node.robot, cfg.physics_hz, cfg.pose_hz, cfg.pose_noise_m, cfg.pose_noise_rad, cfg.pose_latency_s,
        cfg.state_hz, sim.profile.name, cfg.load_kg, cfg.x0, cfg.y0, cfg.theta0,
    )  # fmt: skip
    await sim.run()

"""What the simulator runs with: :class:`SimulatorConfig`, and its settings (file, then
environment, then flags, on :mod:`services.common.settings`).

The settings are the config's fields by name: ``pose_latency_s`` is ``--pose-latency-s``, the
key ``pose_latency_s`` of the file (or of its ``[simulator]`` table) and ``WMR_SIM_POSE_LATENCY_S``;
the file's ``[robot]``, ``[motor]`` and ``[inner_loop]`` tables hold the core's parameter
dataclasses. Old flag spellings (``--pose-latency``, ``--cmd-timeout``) still work, unlisted.
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common.settings import Setting, Settings
from services.simulator.serial_ports import parse_address
from wmr.disturbances import BUILTIN_PROFILES, DisturbanceGrid, DisturbanceProfile, load_profile
from wmr.errors import ConfigError, require_finite, require_non_negative, require_positive
from wmr.mcu import McuConfig
from wmr.messages import ARENA_M, PAYLOAD_MAX_KG
from wmr.params import InnerLoopParams, MotorParams, Payload, PlantParams, RobotParams

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


GRID_S = 1.0  #: the disturbance profile is sampled this many seconds at a time


def sample_profile(profile: DisturbanceProfile, t0: float, dt: float, n: int) -> DisturbanceGrid:
    """``profile.grid`` without numpy's overflow warnings (non-finite samples are caught later)."""
    with np.errstate(all="ignore"):
        return profile.grid(t0, dt, n)


def grid_finite(grid: DisturbanceGrid) -> bool:
    return all(math.isfinite(v) for column in grid for v in column)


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
    serial: bool = False  #: wheels driven by an emulated MCU on a pty (see services.simulator.mcu_host)
    pty_link: str = ""  #: with serial: symlink to the pty's slave made here
    mcu_listen: str = ""  #: with serial: serve the MCU's port on TCP at HOST:PORT instead of a pty
    mcu_baud: int = 115200  #: the emulated MCU's UART baud rate
    mcu_ticks_per_rev: int = McuConfig.ticks_per_rev  #: encoder counts per wheel revolution
    mcu_feedback_hz: int = McuConfig.feedback_hz  #: the MCU's feedback rate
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
        self._check_serial()
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed must be a whole number >= 0, got {self.seed!r}")
        if not isinstance(self.disturbance, str) or not self.disturbance:
            raise ConfigError(f"disturbance must be a profile name or file, got {self.disturbance!r}")
        if not isinstance(self.controller_service, str) or not _NAME_RE.match(self.controller_service):
            raise ConfigError(
                f"controller_service must be a service name (letters, digits, _ . -), got {self.controller_service!r}"
            )
        self.plant  # noqa: B018 - builds PlantParams, which checks inner_loop rate_hz against physics_hz

    def _check_serial(self) -> None:
        if self.mcu_listen:
            if not self.serial:
                raise ConfigError("mcu_listen needs serial (--serial): it serves the MCU's serial port")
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
            from services.simulator.simavr import missing_tools

            if missing_tools():
                raise ConfigError(f"mcu simavr needs the AVR toolchain and simavr: {missing_tools()}")
        if self.serial and (self.inner_loop.rate_hz % self.mcu_feedback_hz or self.mcu_feedback_hz > 1000):
            raise ConfigError(f"mcu_feedback_hz ({self.mcu_feedback_hz}) must divide inner_loop rate_hz")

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


# --- the settings: file, then env, then flags ------------------------------------------------

_D = SimulatorConfig()


def _with_default(text: str, name: str) -> str:
    value = getattr(_D, name)
    if name == "theta0":
        shown = "pi/2"
    elif isinstance(value, float):
        shown = f"{value:g}"
    else:
        shown = str(value) if value != "" else "none"
    return f"{text} (default {shown})"


def _s(name: str, kind: Any, text: str, **kw: Any) -> Setting:
    return Setting(name, kind, text if kind is bool else _with_default(text, name), **kw)


SETTINGS = Settings(
    "simulator",
    [
        _s("physics_hz", float, "plant integration rate, Hz"),
        _s("pose_hz", float, "camera (pose) rate, Hz; 0: publish no poses (camera-sim + vision do)"),
        _s("pose_noise_m", float, "std of the camera's position noise, m"),
        _s("pose_noise_rad", float, "std of the camera's heading noise, rad"),
        _s("pose_latency_s", float, "camera capture-to-publication delay, s", aliases=("pose_latency",)),
        _s("state_hz", float, "rate of wheels/state and sim/truth, Hz"),
        _s(
            "cmd_timeout_s", float, "zero the set-points after this long without a command, s", aliases=("cmd_timeout",)
        ),
        _s("disturbance", str, f"one of {', '.join(BUILTIN_PROFILES)}, or a .toml/.json profile file", metavar="NAME"),
        _s("load_kg", float, "payload at start, kg (at G; the inner loop is tuned for it)"),
        _s("x0", float, "initial x of M, m"),
        _s("y0", float, "initial y of M, m"),
        _s("theta0", float, "initial heading, rad"),
        _s("seed", int, "seed of the camera noise"),
        _s("controller_service", str, "service whose liveliness token is watched", metavar="NAME"),
        _s("serial", bool, "drive the wheels through an emulated MCU on a pty, for wmr motor-bridge (default off)"),
        _s("pty_link", str, "with --serial: make a symlink to the pty at this path", metavar="PATH", empty=""),
        _s(
            "mcu_listen",
            str,
            "with --serial: serve the MCU's port on TCP at HOST:PORT instead of a pty "
            "(the bridge opens socket://HOST:PORT)",
            metavar="HOST:PORT",
            empty="",
        ),
        _s("mcu_baud", int, "with --serial: the emulated MCU's baud rate"),
        _s("mcu_ticks_per_rev", int, "with --serial: encoder counts per wheel revolution"),
        _s("mcu_feedback_hz", int, "with --serial: the MCU's feedback rate, Hz"),
        _s(
            "mcu",
            str,
            "with --serial: emulator (the firmware's logic in Python, default) or simavr (the Uno build "
            "of firmware/wmr_dob_fw in simavr; its encoders follow these wheels, its PWM pins drive these motors; "
            "the mcu_* settings are then the firmware's own)",
            choices=("emulator", "simavr"),
        ),
        Setting("robot", RobotParams, "[robot] table: wmr.params.RobotParams"),
        Setting("motor", MotorParams, "[motor] table: wmr.params.MotorParams"),
        Setting("inner_loop", InnerLoopParams, "[inner_loop] table: wmr.params.InnerLoopParams"),
    ],
    env_prefix="WMR_SIM_",
)


def config_from(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> SimulatorConfig:
    """The config from the TOML ``file`` dict, then ``WMR_SIM_<FIELD>`` env variables, then the
    flags in ``args`` (attributes named like the fields; ``None`` = not given).

    Raises ConfigError naming the field for anything invalid, including an unknown disturbance.
    """
    cfg = SimulatorConfig(**SETTINGS.values(args, file, env))
    profile = load_profile(cfg.disturbance)  # an unknown name or a bad file fails here, not at run time
    if not grid_finite(sample_profile(profile, 0.0, 1.0 / cfg.physics_hz, round(GRID_S * cfg.physics_hz))):
        raise ConfigError(f"disturbance {cfg.disturbance!r} gives non-finite values or rates")
    return cfg

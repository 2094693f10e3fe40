"""What the motor bridge runs with: :class:`BridgeConfig`, and its settings (file, then
environment, then flags, on :mod:`services.common.settings`).

The settings are the config's fields by name: ``cmd_timeout_s`` is ``--cmd-timeout-s``, the key
``cmd_timeout_s`` of the file (or of its ``[bridge]`` table) and ``WMR_BRIDGE_CMD_TIMEOUT_S``.
Old spellings still work as flags and file keys, unlisted: ``--cmd-timeout``, ``--retry``,
``--speed-limit`` / ``speed_limit`` (now ``--wheel-speed-limit``, one name for the wheel-speed
limit in every service).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from services.common.settings import Setting, Settings
from wmr import protocol as p
from wmr.errors import ConfigError
from wmr.params import MotorParams, RobotParams

_ROBOT, _MOTOR = RobotParams(), MotorParams()


@dataclass(frozen=True)
class BridgeConfig:
    port: str = ""
    baud: int = p.DEFAULT_BAUD
    cmd_timeout_s: float = 0.3  #: zero command after this long without wheels/cmd
    command_hz: float = 50.0  #: set-points re-sent at least this often
    wheel_speed_limit: float = _ROBOT.wheel_speed_limit  #: largest set-point sent, rad/s
    watchdog_ms: int = 250  #: sent to the MCU after each handshake
    retry_s: float = 0.2  #: wait between connection attempts
    controller_service: str = "controller"
    kp: float | None = None  #: inner-loop gains to send (None: keep the MCU's)
    ki: float | None = None
    u_max: float | None = None
    #: set-points sent at most this often, Hz (the newest wins); the controller steps at most at
    #: the MCU's 100 Hz feedback rate, so this never holds a command of a sane controller back
    max_command_hz: float = 100.0
    #: feedback speeds (and set-points) above this are impossible: 2x the motor's no-load speed
    feedback_speed_max: float = 2.0 * _MOTOR.no_load_speed
    supply_v: float = _MOTOR.u_max  #: feedback voltages above this are impossible, V

    def __post_init__(self) -> None:
        if not self.port:
            raise ConfigError("--port is required: a serial device (/dev/ttyACM0) or a pyserial URL")
        for name in ("cmd_timeout_s", "command_hz", "wheel_speed_limit", "retry_s", "max_command_hz",
                     "feedback_speed_max", "supply_v"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        if self.command_hz < 1.0 / self.cmd_timeout_s:
            raise ConfigError("command_hz must be at least 1 / cmd_timeout_s")
        if self.max_command_hz < self.command_hz:
            raise ConfigError(f"max_command_hz ({self.max_command_hz}) must be at least command_hz ({self.command_hz})")
        if self.wheel_speed_limit > self.feedback_speed_max:
            raise ConfigError(
                f"wheel_speed_limit ({self.wheel_speed_limit} rad/s) is above feedback_speed_max "
                f"({self.feedback_speed_max} rad/s)"
            )
        if not 10 <= self.watchdog_ms <= 10000:
            raise ConfigError(f"watchdog_ms must be within 10 .. 10000, got {self.watchdog_ms}")
        if self.baud <= 0:
            raise ConfigError(f"baud must be positive, got {self.baud}")
        for name in ("kp", "ki", "u_max"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a number >= 0, got {v!r}")
        if self.u_max is not None and not self.u_max > 0:
            raise ConfigError(f"u_max must be a positive voltage, got {self.u_max!r}")
        if self.u_max is not None and self.kp is None:
            raise ConfigError("--u-max is sent with the gains: give --kp and --ki too")
        if (self.kp is None) != (self.ki is None):
            raise ConfigError("give both --kp and --ki (or neither)")

    @property
    def gains_u_max(self) -> float:
        """The output clamp sent with the gains, V (the motor's supply unless given)."""
        return _MOTOR.u_max if self.u_max is None else self.u_max


SETTINGS = Settings(
    "bridge",
    [
        Setting("port", str, "serial device or pyserial URL (e.g. /dev/ttyACM0, socket://host:4000)", metavar="DEV"),
        Setting("baud", int, f"baud rate (default {p.DEFAULT_BAUD}, as the reference firmware)"),
        Setting(
            "cmd_timeout_s",
            float,
            "zero command after this long without wheels/cmd, s (default 0.3)",
            aliases=("cmd_timeout",),
        ),
        Setting("command_hz", float, "set-points re-sent at least this often, Hz (default 50)"),
        Setting(
            "wheel_speed_limit",
            float,
            f"largest wheel-speed set-point sent, rad/s (default {_ROBOT.wheel_speed_limit:g})",
            aliases=("speed_limit",),
        ),
        Setting("watchdog_ms", int, "MCU watchdog timeout set after each connect, ms (default 250)"),
        Setting("retry_s", float, "wait between connection attempts, s (default 0.2)", aliases=("retry",)),
        Setting("controller_service", str, "service whose liveliness is watched (default controller)", metavar="NAME"),
        Setting("kp", float, "inner-loop kp to send, V/(rad/s) (default: keep the MCU's)"),
        Setting("ki", float, "inner-loop ki to send, V/rad (default: keep the MCU's)"),
        Setting("u_max", float, f"output clamp sent with the gains, V (default {_MOTOR.u_max:g})"),
        Setting("max_command_hz", float, "set-points sent at most this often, the newest wins, Hz (default 100)"),
        Setting(
            "feedback_speed_max",
            float,
            "feedback speeds beyond this are dropped as impossible, rad/s "
            f"(default {2.0 * _MOTOR.no_load_speed:.3g}: 2x no-load)",
        ),
        Setting(
            "supply_v", float, f"feedback voltages beyond this are dropped as impossible, V (default {_MOTOR.u_max:g})"
        ),
    ],
)


def config_from(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> BridgeConfig:
    """The config from the TOML ``file`` dict, then ``WMR_BRIDGE_<FIELD>`` env variables, then the
    flags in ``args`` (attributes named like the fields; ``None`` = not given)."""
    return BridgeConfig(**SETTINGS.values(args, file, env))

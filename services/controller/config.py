"""The controller's settings: :class:`ControllerConfig`, and its loading (a TOML file, then
``WMR_CONTROLLER_<NAME>`` environment variables, then flags) on :mod:`services.common.settings`.

No zenoh here: the state machine and its tests import this module.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.common.settings import Setting, Settings
from wmr.errors import ConfigError, require_non_negative, require_positive
from wmr.estimator import ESTIMATORS
from wmr.params import RobotParams
from wmr.tune import LIVE_TUNING

DEADMAN_EKF_S = 1.0  #: default deadman with the estimator, s
DEADMAN_POSE_S = 0.2  #: default deadman without it (the law acts on the newest pose as it came), s
MAX_POSE_AHEAD_S = 0.05  #: default: a pose stamped further ahead of our clock than this is refused, s


def default_state_file(robot: str) -> Path:
    """``$XDG_STATE_HOME/wmr/<robot>/controller.json`` (``~/.local/state`` if unset)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "wmr" / robot / "controller.json"


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the controller service. From a TOML file, then env, then flags."""

    #: no accepted pose captured for this long while running -> zero command, s. None: 1 s with
    #: the estimator (it carries the pose on the wheels between camera poses), 0.2 s without
    deadman_s: float | None = None
    idle_hz: float = 10.0  #: rate of zero commands and status while not running, Hz
    ramp_s: float = 0.5  #: bumpless-transfer ramp from the measured wheel speeds, s (0: none)
    state_file: Path | None = None  #: where the run is persisted (None: not persisted)
    #: resume a persisted active run at startup. None: only after a crash of this service within
    #: the same stack (not after a clean stop, nor across a new ``wmr up``); True: whenever it is
    #: still in time; False: never
    resume: bool | None = None
    #: the only ``PoseMsg.source`` that may steer the robot ("vision" on a camera, "sim-camera"
    #: for the simulator's own poses); poses from any other source are refused and counted
    pose_source: str = "vision"
    max_pose_ahead_s: float = MAX_POSE_AHEAD_S  #: clock skew allowed on a pose's stamp, s
    control_hz: float = 100.0  #: the most control steps (commands) per second, whatever arrives, Hz
    r: float = RobotParams.r  #: wheel radius the law assumes, m
    b: float = RobotParams.b  #: half track the law assumes, m
    wheel_speed_limit: float = RobotParams.wheel_speed_limit  #: largest set-point, rad/s
    tuned: Path | None = LIVE_TUNING  #: a ``wmr tune`` file: gains and estimator settings (None: none)
    estimator: str = ""  #: "ekf" or "none"; "" = the tuning's, else "ekf"

    def __post_init__(self) -> None:
        if self.estimator and self.estimator not in ESTIMATORS:
            raise ConfigError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.deadman_s is not None:
            require_positive("deadman_s", self.deadman_s)
        require_positive("idle_hz", self.idle_hz)
        require_non_negative("ramp_s", self.ramp_s)
        require_non_negative("max_pose_ahead_s", self.max_pose_ahead_s)
        require_positive("control_hz", self.control_hz)
        if not self.pose_source.strip():
            raise ConfigError("pose_source must name the service whose poses steer the robot, e.g. vision")
        RobotParams(r=self.r, b=self.b, wheel_speed_limit=self.wheel_speed_limit)  # validates them

    @property
    def robot(self) -> RobotParams:
        """The core's robot parameters with this service's r, b and wheel-speed limit."""
        return RobotParams(r=self.r, b=self.b, wheel_speed_limit=self.wheel_speed_limit)


@dataclass(frozen=True)
class Number(Setting):
    """A number setting checked by the core's ``require_positive`` / ``require_non_negative``.

    Its errors name the config field and quote the value as it was written, e.g.
    ``r (flag --wheel-radius) must be positive, got '0'``.
    """

    minimum: str = "positive"  #: "positive" (> 0) or "non-negative" (>= 0)

    def coerce(self, raw: Any, where: str) -> Any:
        name = f"{self.dest} ({where})"
        if isinstance(raw, bool):  # TOML true is not a number of seconds
            raise ConfigError(f"{name} must be a number, got {raw!r}")
        return (require_positive if self.minimum == "positive" else require_non_negative)(name, raw)


_DEFAULTS = ControllerConfig()
_GEOMETRY = RobotParams()

SETTINGS = Settings(
    "controller",
    [
        Number(
            "deadman_s",
            float,
            f"zero command when no usable pose was captured for this long, s (default {DEADMAN_EKF_S:g} with the "
            f"estimator, {DEADMAN_POSE_S:g} without)",
        ),
        Number(
            "idle_hz", float, f"rate of zero commands and status while not running, Hz (default {_DEFAULTS.idle_hz})"
        ),
        Number(
            "ramp_s",
            float,
            f"bumpless ramp from the measured wheel speeds, s (0 = off) (default {_DEFAULTS.ramp_s})",
            minimum="non-negative",
        ),
        Setting(
            "state_file",
            Path,
            "file the run is persisted to (empty = do not persist) (default $XDG_STATE_HOME/wmr/<robot>/"
            "controller.json, $XDG_STATE_HOME defaulting to ~/.local/state)",
            empty=None,
            metavar="FILE",
        ),
        Setting(
            "resume",
            bool,
            "resume a persisted active run at startup even after a clean stop or in a new stack "
            "(default: only after a crash of the controller alone; --no-resume: never)",
        ),
        Setting(
            "pose_source",
            str,
            "the one PoseMsg.source that may steer the robot: vision, or sim-camera for the simulator's own poses "
            f"(default {_DEFAULTS.pose_source})",
        ),
        Number(
            "max_pose_ahead_s",
            float,
            "a pose stamped further than this ahead of the controller's clock is refused (clock skew), s "
            f"(default {_DEFAULTS.max_pose_ahead_s})",
            minimum="non-negative",
        ),
        Number(
            "control_hz", float, f"the most control steps and commands per second, Hz (default {_DEFAULTS.control_hz})"
        ),
        Number(
            "wheel_radius",
            float,
            f"wheel radius the control law assumes, m (default {_GEOMETRY.r})",
            field="r",
            aliases=("r",),
        ),
        Number(
            "half_track",
            float,
            f"half the track width the control law assumes, m (default {_GEOMETRY.b})",
            field="b",
            aliases=("b",),
        ),
        Number(
            "wheel_speed_limit",
            float,
            f"largest wheel-speed set-point, rad/s (default {_GEOMETRY.wheel_speed_limit})",
        ),
        Setting(
            "tuned",
            Path,
            f"`wmr tune` file with the gains and estimator settings (empty = core defaults) "
            f"(default the shipped {LIVE_TUNING.name})",
            empty=None,
            metavar="FILE",
        ),
        Setting(
            "estimator",
            str,
            f"pose estimator: {' or '.join(ESTIMATORS)} (default: the tuning's, else ekf)",
            choices=tuple(ESTIMATORS),
        ),
    ],
)

#: setting name -> (kind, flag, help), for listings
CONFIG_FIELDS: dict[str, tuple[str, str, str]] = {
    s.name: (getattr(s.kind, "__name__", str(s.kind)), s.flag, s.help) for s in SETTINGS.items
}


def _environment(env: Mapping[str, str]) -> dict[str, str]:
    """``env`` with the old variable names of renamed settings (``WMR_CONTROLLER_R``, ...) read
    as the new ones, which win when both are set."""
    out = dict(env)
    for s in SETTINGS.items:
        new = SETTINGS.env_name(s)
        for old in s.aliases:
            value = env.get(SETTINGS.env_prefix + old.upper(), "")
            if value.strip() and not out.get(new, "").strip():
                out[new] = value
    return out


def config_from(
    args: argparse.Namespace | None,
    file_dict: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> ControllerConfig:
    """The config from a TOML file's dict (its ``[controller]`` table if it has one, else the
    top level), then ``WMR_CONTROLLER_<NAME>`` environment variables (default: the process's),
    then flags (attributes of ``args`` named like the fields, None when not given). Raises
    ConfigError naming the field and where the bad value came from.

    One exception to the common rules, kept from before: an empty ``WMR_CONTROLLER_STATE_FILE``
    means "do not persist" (as an empty ``state_file`` key or ``--state-file ''`` do)."""
    env = _environment(os.environ if env is None else env)
    robot = getattr(args, "robot", None) or env.get("WMR_ROBOT", "sim")
    values: dict[str, Any] = {"state_file": default_state_file(robot)}
    values.update(SETTINGS.values(None, file_dict, {}))
    state_env = SETTINGS.env_prefix + "STATE_FILE"
    if state_env in env and not env[state_env].strip():
        values["state_file"] = None
    values.update(SETTINGS.values(args, None, env))
    return ControllerConfig(**values)


__all__ = [
    "CONFIG_FIELDS",
    "DEADMAN_EKF_S",
    "DEADMAN_POSE_S",
    "SETTINGS",
    "ControllerConfig",
    "config_from",
    "default_state_file",
]

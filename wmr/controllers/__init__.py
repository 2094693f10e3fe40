"""Tracking controllers behind one interface; :func:`make_controller` builds one by name."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from wmr.controllers.base import ControlLaw, Controller, ControllerStatus, clamp_wheels
from wmr.controllers.dob import DobLaw, DobParams, SwitchingLaw
from wmr.controllers.peers import KanayamaLaw, KanayamaParams, PurePursuitLaw, PurePursuitParams
from wmr.errors import ConfigError
from wmr.params import RobotParams

__all__ = ["CONTROLLERS", "ControlLaw", "Controller", "ControllerStatus", "clamp_wheels", "make_controller"]

# name -> (params class, law class, defaults that define the variant, one-line description)
CONTROLLERS: dict[str, tuple[type, Callable[..., ControlLaw], dict[str, Any], str]] = {
    "dob": (DobParams, DobLaw, {}, "eq (19) + observer (14), corrected h, smooth reference-sign delta band"),
    "dob-paper": (DobParams, DobLaw, {"delta_mode": "sign"}, "as dob but with the printed delta*sign(e1) rule"),
    "nodob": (DobParams, DobLaw, {"observer": "off"}, "as dob with d_hat = 0"),
    "switching": (DobParams, SwitchingLaw, {}, "reconstruction of [33]'s discontinuous switch of h near e1 = 0"),
    "kanayama": (KanayamaParams, KanayamaLaw, {}, "Kanayama et al. 1990 kinematic tracking law"),
    "pure-pursuit": (PurePursuitParams, PurePursuitLaw, {}, "pure pursuit with along-track speed feedback"),
}


def make_controller(
    name: str, robot: RobotParams | None = None, overrides: Mapping[str, Any] | None = None
) -> Controller:
    """A controller by name, with the robot's r, b and wheel-speed limit and any gain overrides.

    Raises ConfigError naming an unknown controller or parameter, or a bad value.
    """
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(sorted(CONTROLLERS))}")
    params_cls, law_cls, variant, _ = CONTROLLERS[name]
    robot = robot or RobotParams()
    fields = {f.name: f for f in dataclasses.fields(params_cls)}
    values: dict[str, Any] = {
        "r": robot.r,
        "b": robot.b,
        "wheel_speed_limit": robot.wheel_speed_limit,
        **variant,
    }
    for key, raw in (overrides or {}).items():
        if key not in fields:
            raise ConfigError(f"controller {name} has no parameter {key!r}; it takes {sorted(fields)}")
        values[key] = _coerce(key, raw, fields[key].type)
    return Controller(law_cls(params_cls(**values), name=name))


def _coerce(key: str, raw: Any, annotation: Any) -> Any:
    if annotation in ("str", str):
        return str(raw)
    try:
        return float(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"controller parameter {key} must be a number, got {raw!r}") from None

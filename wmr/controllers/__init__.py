"""Tracking controllers behind one interface; :func:`make_controller` builds one by name.

A new law joins with :func:`register_controller` (see ``examples/03_custom_controller.py``), or
with a row in :data:`CONTROLLERS` when it ships with the package (then the live controller has it too).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

from wmr.controllers.base import ControlLaw, Controller, ControllerStatus, clamp_wheels
from wmr.controllers.dob import DobLaw, DobParams, SwitchingLaw
from wmr.controllers.kinematic import KanayamaLaw, KanayamaParams, PurePursuitLaw, PurePursuitParams
from wmr.errors import ConfigError
from wmr.params import RobotParams

__all__ = [
    "CONTROLLERS",
    "GAIN_BOUNDS",
    "ControlLaw",
    "Controller",
    "ControllerStatus",
    "clamp_wheels",
    "controller_label",
    "make_controller",
    "register_controller",
]

# name -> (params class, law class, defaults that define the variant, one-line description)
CONTROLLERS: dict[str, tuple[type, Callable[..., ControlLaw], dict[str, Any], str]] = {
    "dob": (DobParams, DobLaw, {}, "eq (19) + observer (14), corrected h, smooth reference-sign delta band"),
    "dob-paper": (DobParams, DobLaw, {"delta_mode": "sign"}, "as dob but with the printed delta*sign(e1) rule"),
    "nodob": (DobParams, DobLaw, {"observer": "off"}, "as dob with d_hat = 0"),
    "switching": (DobParams, SwitchingLaw, {}, "reconstruction of [33]'s discontinuous switch of h near e1 = 0"),
    "kanayama": (KanayamaParams, KanayamaLaw, {}, "Kanayama et al. 1990 kinematic tracking law"),
    "pure-pursuit": (PurePursuitParams, PurePursuitLaw, {}, "pure pursuit with along-track speed feedback"),
}

#: parameter -> (low, high, unit): the documented range of every numeric controller parameter.
#: make_controller (every run and every controller/gains goes through it) refuses values outside,
#: booleans and text, naming the parameter, its range and its unit.
GAIN_BOUNDS: dict[str, tuple[float, float, str]] = {
    "lambda1": (0.01, 100.0, "1/s"),
    "lambda2": (0.01, 100.0, "1/s"),
    "L1": (0.01, 1000.0, "1/s"),  # observer rate (paper: 100)
    "L2": (0.01, 1000.0, "1/s"),
    "delta": (1e-4, 1.0, "m"),
    "kx": (0.01, 100.0, "1/s"),
    "ky": (0.01, 10000.0, "1/m^2"),
    "kth": (0.01, 1000.0, "1/m"),
    "lookahead_s": (0.01, 10.0, "s"),
    "min_lookahead_m": (1e-3, 5.0, "m"),
    "k_speed": (0.01, 100.0, "1/s"),
    "r": (0.01, 0.5, "m"),  # wheel radius the law assumes
    "b": (0.02, 1.0, "m"),  # half track the law assumes
    "wheel_speed_limit": (0.1, 50.0, "rad/s"),  # the default motor's no-load speed is 13.6 rad/s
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


def register_controller(
    name: str,
    params_cls: type,
    law_cls: Callable[..., ControlLaw],
    description: str,
    variant: Mapping[str, Any] | None = None,
) -> None:
    """Make a control law known by ``name`` to :func:`make_controller` (so to every run).

    ``params_cls`` is a dataclass of the law's gains that takes ``r``, ``b`` and
    ``wheel_speed_limit`` (the robot's, filled in by make_controller); ``law_cls(params, name=)``
    builds the law (see :class:`ControlLaw`); ``variant`` holds gains that define this variant.
    ConfigError if the name is taken. ``examples/03_custom_controller.py`` shows one.
    """
    if name in CONTROLLERS:
        raise ConfigError(f"a controller named {name!r} exists already")
    fields = {f.name for f in dataclasses.fields(params_cls)}
    missing = {"r", "b", "wheel_speed_limit"} - fields
    if missing:
        raise ConfigError(f"controller {name}: its parameters need the robot's {sorted(missing)}")
    CONTROLLERS[name] = (params_cls, law_cls, dict(variant or {}), description)


def controller_label(row: Mapping[str, Any]) -> str:
    """A run's controller with the gains it set, e.g. ``dob L1=20 L2=20``.

    ``row`` is a summary row or cell: its ``controller`` name and ``controller_params``.
    """
    params = row.get("controller_params") or {}
    return " ".join(
        [str(row["controller"]), *(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())]
    )


def _coerce(key: str, raw: Any, annotation: Any) -> Any:
    if annotation in ("str", str):
        if not isinstance(raw, str):
            raise ConfigError(f"controller parameter {key} must be text, got {raw!r}")
        return raw
    lo, hi, unit = GAIN_BOUNDS.get(key, (-math.inf, math.inf, ""))
    rng = f"within {lo:g} .. {hi:g} {unit}".rstrip()
    if isinstance(raw, bool) or not isinstance(raw, (int, float, str)):  # true is no number
        raise ConfigError(f"controller parameter {key} must be a number {rng}, got {repr(raw)[:80]}")
    try:
        value = float(raw)  # text that reads as a number counts (a form field, a flag)
    except ValueError:
        raise ConfigError(f"controller parameter {key} must be a number {rng}, got {repr(raw)[:80]}") from None
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(f"controller parameter {key} must be {rng}, got {raw!r}")
    return value

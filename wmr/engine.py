"""Which implementation runs a simulation: the compiled fast path or the reference step functions.

``engine`` in a run's settings: ``"auto"`` (fast when it can run the configuration, otherwise
the reference, saying why in ``config.json``), ``"fast"`` (insist: an error names what it cannot
do) or ``"reference"``. The fast path (:mod:`wmr.fast`) has the built-in laws and trajectories;
a law or trajectory registered from outside, or a machine without numba, runs the reference.
"""

from __future__ import annotations

import importlib.util
from typing import Any

from wmr.controllers import Controller
from wmr.controllers.dob import DobLaw, SwitchingLaw
from wmr.controllers.kinematic import KanayamaLaw, PurePursuitLaw
from wmr.errors import ConfigError
from wmr.trajectories import Circle, Eight, Square, Trajectory, Waypoints

__all__ = ["ENGINES", "describe", "engine_used", "why_not_fast"]

#: ``engine`` settings: auto (fast when it can), fast (insist), reference (the step functions).
ENGINES = ("auto", "fast", "reference")


def why_not_fast(controller: Controller, trajectory: Trajectory) -> str | None:
    """What in this run the fast path cannot do, in words, or None if it can run it."""
    if type(controller.law) not in (DobLaw, SwitchingLaw, KanayamaLaw, PurePursuitLaw):
        return f"the controller {controller.name!r} (not a built-in law)"
    if type(trajectory) not in (Circle, Eight, Square, Waypoints):
        return f"the trajectory {trajectory.name!r} (not a built-in one)"
    if importlib.util.find_spec("numba") is None:
        return "numba is not installed"
    return None


def engine_used(wanted: str, controller: Controller, trajectory: Trajectory) -> tuple[str, str | None]:
    """("fast" or "reference", why the reference when "auto" could not go fast, else None).

    ConfigError if ``wanted`` is "fast" and the fast path cannot run this.
    """
    if wanted == "reference":
        return "reference", None
    reason = why_not_fast(controller, trajectory)
    if reason is None:
        return "fast", None
    if wanted == "fast":
        raise ConfigError(f"engine 'fast' cannot run {reason}; use engine 'auto' or 'reference'")
    return "reference", f"the fast path cannot run {reason}"


def describe(wanted: str, controller: Controller, trajectory: Trajectory) -> dict[str, Any]:
    """``engine`` and, when the reference was chosen for want of the fast path, ``engine_note``."""
    engine, note = engine_used(wanted, controller, trajectory)
    return {"engine": engine, **({"engine_note": note} if note else {})}

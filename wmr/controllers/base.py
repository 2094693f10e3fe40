"""What every tracking controller offers, and the pieces they share."""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

from wmr.types import Pose, RefSample, WheelCommand


class ControllerStatus(NamedTuple):
    """What a controller reports after each step (for logs, plots and the wire)."""

    e1: float  #: tracking error along the robot's heading, m
    e2: float  #: tracking error to the robot's left, m
    e1_used: float  #: the e1 that entered h (differs from e1 inside the delta band), m
    dhat1: float  #: disturbance estimate that entered the command, m/s (0 without observer)
    dhat2: float
    saturated: bool  #: the command was scaled down to the wheel-speed limit
    mode: str  #: "track", "init", "hold" (repeated timestamp) or "invalid-input"


class ControlLaw(Protocol):
    """A controller as a pure step function over an explicit state."""

    name: str

    def initial_state(self) -> Any:
        """State before the first step."""

    def update(
        self, state: Any, t: float, pose: Pose, ref: RefSample, wheels: WheelCommand | None = None
    ) -> tuple[Any, WheelCommand, ControllerStatus]:
        """One control step at time ``t`` (s) with the measured pose and the reference at ``t``.

        ``wheels``: the mean wheel speeds measured over the interval since the previous step
        (rad/s), when known; laws with an observer use them instead of the last command.
        """

    def params(self) -> dict[str, Any]:
        """Fully resolved parameters, JSON-ready, including ``name``."""


class Controller:
    """A control law with its state kept for you: ``reset()``, then ``step()`` each sample."""

    def __init__(self, law: ControlLaw) -> None:
        self.law = law
        self.name = law.name
        self._state = law.initial_state()
        self.status = ControllerStatus(0.0, 0.0, 0.0, 0.0, 0.0, False, "init")

    def reset(self) -> None:
        """Forget all history (observer, last command); the next step is a first step."""
        self._state = self.law.initial_state()
        self.status = ControllerStatus(0.0, 0.0, 0.0, 0.0, 0.0, False, "init")

    def step(self, t: float, pose: Pose, ref: RefSample, wheels: WheelCommand | None = None) -> WheelCommand:
        """Wheel-speed set-points (rad/s) for the pose measured at ``t`` and the reference at ``t``.

        ``wheels``: mean measured wheel speeds since the previous step, if known (see ControlLaw).
        """
        self._state, cmd, self.status = self.law.update(self._state, t, pose, ref, wheels)
        return cmd

    def params(self) -> dict[str, Any]:
        return self.law.params()


def clamp_wheels(right: float, left: float, limit: float) -> tuple[float, float, bool]:
    """Scale both set-points by one factor so neither exceeds ``limit`` (keeps the curvature).

    Returns (right, left, saturated). Non-finite input gives (0, 0, True).
    """
    if not (math.isfinite(right) and math.isfinite(left)):
        return 0.0, 0.0, True
    peak = max(abs(right), abs(left))
    if peak <= limit:
        return right, left, False
    k = limit / peak
    return right * k, left * k, True


def unicycle_to_wheels(speed: float, yaw_rate: float, r: float, b: float) -> tuple[float, float]:
    """Wheel speeds (rad/s, right then left) for a forward speed (m/s) and yaw rate (rad/s)."""
    return (speed + b * yaw_rate) / r, (speed - b * yaw_rate) / r


def inputs_finite(t: float, pose: Pose, ref: RefSample) -> bool:
    """True if every number the controller is given is finite."""
    # One sum is finite exactly when every term is (inf - inf is NaN); cheap on the hot path.
    return math.isfinite(t + sum(pose) + sum(ref))


def wrap_angle(a: float) -> float:
    """``a`` wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi

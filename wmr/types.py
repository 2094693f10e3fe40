"""Plain value types shared by the model, the controllers and the trajectories (SI units)."""

from __future__ import annotations

from typing import NamedTuple


class Pose(NamedTuple):
    """Pose of the axle midpoint M in the world (floor) frame."""

    x: float  #: m
    y: float  #: m
    theta: float  #: rad, heading of the robot's forward axis from the world x axis


class RefSample(NamedTuple):
    """The desired point D and its first two time derivatives at time ``t``."""

    t: float  #: s
    x: float  #: m
    y: float  #: m
    vx: float  #: m/s
    vy: float  #: m/s
    ax: float  #: m/s^2
    ay: float  #: m/s^2


class WheelCommand(NamedTuple):
    """Wheel-speed set-points for the inner loop."""

    right: float  #: rad/s
    left: float  #: rad/s

"""Kinematic tracking laws a user would otherwise pick, for comparison with the DOB law.

Kanayama's law and pure pursuit act on the unicycle kinematics with no disturbance model. Both
track the axle midpoint M onto the desired point D, like the DOB law, so errors compare.
The reference heading, speed and yaw rate come from D's velocity and acceleration.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from wmr.controllers.base import (
    ControllerStatus,
    clamp_wheels,
    inputs_finite,
    unicycle_to_wheels,
    wrap_angle,
)
from wmr.errors import require_positive
from wmr.model import tracking_error
from wmr.params import DEFAULT_ROBOT
from wmr.types import Pose, RefSample, WheelCommand


def reference_unicycle(ref: RefSample, min_speed: float = 1e-6) -> tuple[float, float, float]:
    """(heading rad, speed m/s, yaw rate rad/s) of the reference moving as a unicycle would."""
    speed = math.hypot(ref.vx, ref.vy)
    if speed < min_speed:
        return 0.0, 0.0, 0.0
    return math.atan2(ref.vy, ref.vx), speed, (ref.vx * ref.ay - ref.vy * ref.ax) / speed**2


@dataclass(frozen=True)
class KanayamaParams:
    """Kanayama et al. (1990) gains: v = v_r cos e_th + kx ex, w = w_r + v_r (ky ey + kth sin e_th)."""

    kx: float = 2.0  #: 1/s
    ky: float = 40.0  #: 1/m^2
    kth: float = 8.0  #: 1/m
    r: float = DEFAULT_ROBOT.r  #: wheel radius the law assumes, m
    b: float = DEFAULT_ROBOT.b  #: half track the law assumes, m
    wheel_speed_limit: float = DEFAULT_ROBOT.wheel_speed_limit  #: rad/s

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            require_positive(name, value)


class KanayamaLaw:
    """Kanayama's stable tracking law for a unicycle (no disturbance model)."""

    def __init__(self, p: KanayamaParams | None = None, name: str = "kanayama") -> None:
        self.p = p or KanayamaParams()
        self.name = name

    def params(self) -> dict[str, Any]:
        return {"name": self.name, **asdict(self.p)}

    def initial_state(self) -> float:
        return math.nan  # last reference heading, kept for stops where the heading is undefined

    def update(
        self, st: float, t: float, pose: Pose, ref: RefSample, wheels: WheelCommand | None = None
    ) -> tuple[float, WheelCommand, ControllerStatus]:
        p = self.p
        if not inputs_finite(t, pose, ref):
            return st, WheelCommand(0.0, 0.0), _invalid()
        e1, e2, _, _ = tracking_error(pose, ref)
        heading, vr, wr = reference_unicycle(ref)
        if vr == 0.0:
            heading = pose.theta if math.isnan(st) else st
        eth = wrap_angle(heading - pose.theta)
        speed = vr * math.cos(eth) + p.kx * e1
        yaw = wr + vr * (p.ky * e2 + p.kth * math.sin(eth))
        right, left, sat = clamp_wheels(*unicycle_to_wheels(speed, yaw, p.r, p.b), p.wheel_speed_limit)
        return heading, WheelCommand(right, left), ControllerStatus(e1, e2, e1, 0.0, 0.0, sat, "track")


@dataclass(frozen=True)
class PurePursuitParams:
    """Pure pursuit of a goal point ahead on the trajectory, with along-track speed feedback.

    The goal is D extrapolated ``lookahead_s`` ahead (second order, from D's velocity and
    acceleration), at least ``min_lookahead_m`` away; curvature 2 y_g / l_g^2 to reach it;
    speed = reference speed + k_speed * e1 so the robot keeps up with a timed reference.
    """

    lookahead_s: float = 1.5
    min_lookahead_m: float = 0.1
    k_speed: float = 1.0  #: 1/s
    r: float = DEFAULT_ROBOT.r  #: wheel radius the law assumes, m
    b: float = DEFAULT_ROBOT.b  #: half track the law assumes, m
    wheel_speed_limit: float = DEFAULT_ROBOT.wheel_speed_limit  #: rad/s

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            require_positive(name, value)


class PurePursuitLaw:
    """Geometric pure pursuit adapted to a time-parameterised reference."""

    def __init__(self, p: PurePursuitParams | None = None, name: str = "pure-pursuit") -> None:
        self.p = p or PurePursuitParams()
        self.name = name

    def params(self) -> dict[str, Any]:
        return {"name": self.name, **asdict(self.p)}

    def initial_state(self) -> None:
        return None

    def update(
        self, st: None, t: float, pose: Pose, ref: RefSample, wheels: WheelCommand | None = None
    ) -> tuple[None, WheelCommand, ControllerStatus]:
        p = self.p
        if not inputs_finite(t, pose, ref):
            return st, WheelCommand(0.0, 0.0), _invalid()
        e1, e2, _, _ = tracking_error(pose, ref)
        vr = math.hypot(ref.vx, ref.vy)
        tl = p.lookahead_s
        gx = ref.x + ref.vx * tl + 0.5 * ref.ax * tl * tl
        gy = ref.y + ref.vy * tl + 0.5 * ref.ay * tl * tl
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        dx, dy = gx - pose.x, gy - pose.y
        xg, yg = c * dx + s * dy, -s * dx + c * dy
        dist2 = max(xg * xg + yg * yg, p.min_lookahead_m**2)
        speed = vr + p.k_speed * e1
        yaw = speed * 2.0 * yg / dist2
        right, left, sat = clamp_wheels(*unicycle_to_wheels(speed, yaw, p.r, p.b), p.wheel_speed_limit)
        return st, WheelCommand(right, left), ControllerStatus(e1, e2, e1, 0.0, 0.0, sat, "track")


def _invalid() -> ControllerStatus:
    nan = math.nan
    return ControllerStatus(nan, nan, nan, 0.0, 0.0, True, "invalid-input")

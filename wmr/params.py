"""Robot, payload, motor and inner-loop parameters (SI units).

Defaults are the paper's Table 1 for the platform and a Pioneer-3DX-class geared DC drive for
the motors (``docs/model.md`` says where each number comes from).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from wmr.errors import ConfigError, require_finite, require_non_negative, require_positive


@dataclass(frozen=True)
class Payload:
    """A rigid load fixed to the platform.

    ``x_m`` is the load's centre of mass ahead of the axle midpoint M along the robot's forward
    axis; ``None`` puts it at the platform's centre of mass G (distance ``a``), so ``a`` is kept.
    """

    mass_kg: float = 0.0
    x_m: float | None = None
    inertia_kgm2: float = 0.0  #: about the load's own vertical axis

    def __post_init__(self) -> None:
        require_non_negative("payload mass_kg", self.mass_kg)
        require_non_negative("payload inertia_kgm2", self.inertia_kgm2)
        if self.x_m is not None:
            require_finite("payload x_m", self.x_m)


@dataclass(frozen=True)
class RobotParams:
    """Platform geometry and inertia (paper Table 1) plus the wheel-speed limit."""

    r: float = 0.06  #: wheel radius, m
    b: float = 0.155  #: half the track width (2b = 0.31 m), m
    m_G: float = 10.0  #: platform mass, kg
    m_W: float = 0.7  #: mass of one wheel, kg
    a: float = 0.1  #: distance from M forward to the platform's centre of mass G, m
    I_G: float = 0.2  #: platform inertia about the vertical axis through G, kg m^2
    I_w: float = 0.0013  #: wheel inertia about its axle, kg m^2
    I_D: float = 0.0038  #: wheel inertia about a diameter, kg m^2
    wheel_speed_limit: float = 10.0  #: largest wheel-speed set-point, rad/s (0.6 m/s at the rim)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "a":
                require_finite("robot a", self.a)
            else:
                require_positive(f"robot {f.name}", getattr(self, f.name))

    @property
    def m(self) -> float:
        """Total mass m_G + 2 m_W, kg."""
        return self.m_G + 2.0 * self.m_W

    @property
    def I_t(self) -> float:
        """Yaw inertia of the whole vehicle about M, kg m^2."""
        return self.I_G + self.m_G * self.a**2 + 2.0 * self.m_W * self.b**2 + 2.0 * self.I_D

    def with_payload(self, payload: Payload) -> RobotParams:
        """The platform with ``payload`` rigidly added to it (mass, centre of mass, inertia)."""
        if payload.mass_kg == 0.0 and payload.inertia_kgm2 == 0.0:
            return self
        xp = self.a if payload.x_m is None else payload.x_m
        m_new = self.m_G + payload.mass_kg
        a_new = (self.m_G * self.a + payload.mass_kg * xp) / m_new
        # Parallel-axis theorem about the new centre of mass.
        i_new = self.I_G + self.m_G * (self.a - a_new) ** 2 + payload.inertia_kgm2 + payload.mass_kg * (xp - a_new) ** 2
        return dataclasses.replace(self, m_G=m_new, a=a_new, I_G=i_new)


@dataclass(frozen=True)
class MotorParams:
    """Geared DC motor with inductance neglected: tau = (N k_t / R)(u - N k_b phi_dot)."""

    R: float = 0.71  #: armature resistance, ohm
    k_t: float = 0.029  #: torque constant, N m / A
    k_b: float = 0.023  #: back-EMF constant, V s / rad
    N: float = 38.3  #: gear ratio
    u_max: float = 12.0  #: supply voltage limit, V

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_positive(f"motor {f.name}", getattr(self, f.name))

    @property
    def torque_gain(self) -> float:
        """Wheel torque per volt at standstill, N m / V."""
        return self.N * self.k_t / self.R

    @property
    def damping(self) -> float:
        """Back-EMF damping at the wheel, N m s / rad."""
        return self.N * self.k_t * self.N * self.k_b / self.R

    @property
    def no_load_speed(self) -> float:
        """Wheel speed at u_max with no load, rad/s."""
        return self.u_max / (self.N * self.k_b)


@dataclass(frozen=True)
class InnerLoopParams:
    """Wheel-speed PI on the microcontroller: u = kp e + ki integral(e), clamped to +-u_max.

    ``kp = None`` / ``ki = None`` are designed from the motor and the platform inertia by
    :func:`design_inner_loop`: zero on the motor pole, crossover ``crossover_rad_s``.
    Anti-windup: the integrator does not move in the direction that deepens saturation.
    """

    kp: float | None = None  #: V / (rad/s)
    ki: float | None = None  #: V / rad
    crossover_rad_s: float = 50.0
    rate_hz: float = 1000.0  #: PI update rate on the microcontroller

    def __post_init__(self) -> None:
        require_positive("inner_loop crossover_rad_s", self.crossover_rad_s)
        require_positive("inner_loop rate_hz", self.rate_hz)
        if self.kp is not None:
            require_positive("inner_loop kp", self.kp)
        if self.ki is not None:
            require_non_negative("inner_loop ki", self.ki)


#: The paper's platform. Every default wheel radius, half track and wheel-speed limit elsewhere
#: (controller gains, estimator, tuning, serial protocol) is read from it, never written out again.
DEFAULT_ROBOT = RobotParams()


def wheel_inertia(robot: RobotParams) -> float:
    """Diagonal of the wheel-space inertia matrix I (what one motor sees), kg m^2."""
    return robot.r**2 * (robot.m * robot.b**2 + robot.I_t) / (4.0 * robot.b**2) + robot.I_w


def design_inner_loop(robot: RobotParams, motor: MotorParams, loop: InnerLoopParams) -> tuple[float, float]:
    """PI gains (kp, ki) for ``loop``: explicit values win, the rest come from pole cancellation."""
    j = wheel_inertia(robot)
    pole = motor.damping / j  # rad/s
    kp = loop.kp if loop.kp is not None else loop.crossover_rad_s * j / motor.torque_gain
    ki = loop.ki if loop.ki is not None else kp * pole
    return kp, ki


@dataclass(frozen=True)
class PlantParams:
    """Everything the simulated robot needs: platform, payload, motors, inner loop, step size."""

    robot: RobotParams = field(default_factory=RobotParams)
    payload: Payload = field(default_factory=Payload)
    motor: MotorParams = field(default_factory=MotorParams)
    inner_loop: InnerLoopParams = field(default_factory=InnerLoopParams)
    physics_hz: float = 1000.0

    def __post_init__(self) -> None:
        require_positive("physics_hz", self.physics_hz)
        ratio = self.physics_hz / self.inner_loop.rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                f"inner_loop rate_hz ({self.inner_loop.rate_hz}) must divide physics_hz "
                f"({self.physics_hz}) into a whole number of steps"
            )


def to_dict(obj: Any) -> Any:
    """A dataclass tree as plain JSON-ready data (floats stay floats, NaN is never produced)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ConfigError(f"non-finite value {obj!r} in configuration")
    return obj

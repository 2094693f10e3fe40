"""The experiment's configuration: :class:`ExperimentConfig` (everything that defines one run) and
:func:`resolve`, which turns its names into the trajectory, disturbance profile, plant, controller
and camera a run needs (:class:`Resolved`).

:func:`wmr.sim.simulate` runs a configuration; :func:`wmr.experiment.run_experiment` runs it and
writes its folder; campaigns (:mod:`wmr.campaign`) plan many of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from wmr.controllers import Controller, make_controller
from wmr.disturbances import DisturbanceProfile, load_profile
from wmr.engine import ENGINES
from wmr.engine import describe as describe_engine
from wmr.errors import ConfigError, require_non_negative, require_number, require_positive
from wmr.estimator import ESTIMATORS, make_estimator
from wmr.model import plant_consts
from wmr.params import InnerLoopParams, MotorParams, Payload, PlantParams, RobotParams, to_dict
from wmr.sensing import FEEDBACK_HZ, CameraModel
from wmr.trajectories import Trajectory, make_trajectory
from wmr.types import Pose

MIN_CONTROL_HZ = 1.0  #: Hz; slower than this is not a closed loop worth simulating
MAX_RATE_HZ = 1e6  #: Hz, for control and physics
MAX_PHYSICS_STEPS = 2e9  #: integration steps per run
MAX_ROWS = 1e7  #: control steps per run: the time series keeps one row each (~2.3 GB at this size)


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that defines one run. ``resolved()`` turns names into parameters."""

    trajectory: str = "circle"
    trajectory_params: dict[str, Any] = field(default_factory=dict)
    controller: str = "dob"
    controller_params: dict[str, Any] = field(default_factory=dict)
    disturbance: str = "none"  #: built-in profile name or a .toml/.json file
    load_kg: float = 0.0
    duration: float = 120.0  #: s
    control_hz: float = 100.0
    physics_hz: float = 1000.0
    seed: int = 0
    settle_s: float = 60.0  #: steady-state metrics use t >= settle_s
    pose_noise_m: float = 0.0  #: std of position noise added to the measured pose, m
    pose_noise_rad: float = 0.0  #: std of heading noise, rad
    pose_latency_s: float = 0.0  #: camera capture to arrival (rounded to physics steps), s
    camera_hz: float | None = None  #: camera frame rate, Hz; None: control_hz
    pose_jitter_s: float = 0.0  #: std of a random extra camera delay, s
    pose_dropout: float = 0.0  #: fraction of camera frames lost
    feedback_hz: float = FEEDBACK_HZ  #: rate of the encoders' wheel-speed reports, Hz
    #: "ekf" (slip-aware, delay-compensating), "none" (the newest frame as it came) or "auto":
    #: none for a perfect camera at the control rate (the paper's simulation), ekf otherwise
    estimator: str = "auto"
    estimator_params: dict[str, Any] = field(default_factory=dict)
    #: feed the observer the measured wheel speeds (False: the commands; None: measured unless
    #: the camera is perfect and there is no estimator)
    observer_wheels: bool | None = None
    #: the first commands ramp up from rest over this time, s (0: none), as the live controller's;
    #: None: 0.5 s, or none for a perfect camera (the paper's simulation starts at full command)
    ramp_s: float | None = None
    #: the simulation's implementation: "auto" (the compiled fast path when it can run this
    #: configuration, else the reference step functions), "fast" (insist) or "reference"
    engine: str = "auto"
    #: keep every N-th control step in the time series (1: all); metrics use the rows kept
    log_every: int = 1
    #: Start pose relative to D at t = 0, in D's frame (D's heading is that of its velocity):
    #: (m ahead of D, m to D's left, rad added to D's heading). Default: 0.1 m behind and right.
    initial_offset: tuple[float, float, float] = (-0.1, -0.1, 0.0)
    robot: RobotParams = field(default_factory=RobotParams)
    motor: MotorParams = field(default_factory=MotorParams)
    inner_loop: InnerLoopParams = field(default_factory=InnerLoopParams)

    def __post_init__(self) -> None:
        def put(name: str, value: object) -> None:  # frozen: store the checked, converted value
            object.__setattr__(self, name, value)

        for name in ("duration", "control_hz", "physics_hz"):
            put(name, require_positive(name, require_number(name, getattr(self, name))))
        if self.camera_hz is None:
            put("camera_hz", self.control_hz)
        put("camera_hz", require_positive("camera_hz", require_number("camera_hz", self.camera_hz)))
        put("feedback_hz", require_positive("feedback_hz", require_number("feedback_hz", self.feedback_hz)))
        for name in ("load_kg", "settle_s", "pose_noise_m", "pose_noise_rad", "pose_latency_s", "pose_jitter_s"):
            put(name, require_non_negative(name, require_number(name, getattr(self, name))))
        if self.ramp_s is not None:
            put("ramp_s", require_non_negative("ramp_s", require_number("ramp_s", self.ramp_s)))
        put("pose_dropout", require_number("pose_dropout", self.pose_dropout))
        if not 0.0 <= self.pose_dropout < 1.0:
            raise ConfigError(f"pose_dropout must be a fraction in [0, 1), got {self.pose_dropout!r}")
        if self.estimator not in (*ESTIMATORS, "auto"):
            raise ConfigError(f"unknown estimator {self.estimator!r}; choose one of {', '.join((*ESTIMATORS, 'auto'))}")
        if self.observer_wheels is not None and not isinstance(self.observer_wheels, bool):
            raise ConfigError(f"observer_wheels must be true or false, got {self.observer_wheels!r}")
        for name in ("trajectory", "controller", "disturbance"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ConfigError(f"{name} must be a name, got {getattr(self, name)!r}")
        for name in ("trajectory_params", "controller_params", "estimator_params"):
            if not isinstance(getattr(self, name), dict):
                raise ConfigError(f"{name} must be a table of name = value, got {getattr(self, name)!r}")
        if not MIN_CONTROL_HZ <= self.control_hz <= MAX_RATE_HZ:
            raise ConfigError(
                f"control_hz must be within {MIN_CONTROL_HZ:g}..{MAX_RATE_HZ:g} Hz, got {self.control_hz!r}"
            )
        if self.physics_hz > MAX_RATE_HZ:
            raise ConfigError(f"physics_hz must be at most {MAX_RATE_HZ:g} Hz, got {self.physics_hz!r}")
        if self.duration * self.physics_hz > MAX_PHYSICS_STEPS or self.duration * self.control_hz > MAX_ROWS:
            raise ConfigError(
                f"duration {self.duration:g} s is too long at these rates (more than {MAX_PHYSICS_STEPS:.0e} "
                f"integration steps or {MAX_ROWS:.0e} control steps); split it into shorter runs"
            )
        for name in ("control_hz", "camera_hz", "feedback_hz"):
            if getattr(self, name) > self.physics_hz:
                raise ConfigError(f"{name} ({getattr(self, name)}) cannot exceed physics_hz ({self.physics_hz})")
        if self.pose_latency_s >= self.duration:
            raise ConfigError(
                f"pose_latency_s ({self.pose_latency_s:g} s) must be shorter than the run ({self.duration:g} s)"
            )
        if self.engine not in ENGINES:
            raise ConfigError(f"unknown engine {self.engine!r}; choose one of {', '.join(ENGINES)}")
        if not isinstance(self.log_every, int) or isinstance(self.log_every, bool) or self.log_every < 1:
            raise ConfigError(f"log_every must be a whole number >= 1, got {self.log_every!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed must be a whole number >= 0, got {self.seed!r}")
        offset = self.initial_offset
        if not isinstance(offset, (tuple, list)) or len(offset) != 3:
            raise ConfigError(f"initial_offset must be [along, left, heading] (m, m, rad), got {offset!r}")
        put("initial_offset", tuple(require_number(f"initial_offset[{i}]", v) for i, v in enumerate(offset)))

    @property
    def perfect_camera(self) -> bool:
        """No latency, jitter, noise or lost frames, and a frame at every control step."""
        return (
            not (
                self.pose_latency_s
                or self.pose_jitter_s
                or self.pose_noise_m
                or self.pose_noise_rad
                or self.pose_dropout
            )
            and (self.camera_hz or self.control_hz) >= self.control_hz
        )

    @property
    def estimator_used(self) -> str:
        """The estimator this run uses ("auto" resolved)."""
        if self.estimator != "auto":
            return self.estimator
        return "none" if self.perfect_camera and not self.estimator_params else "ekf"

    @property
    def ramp_used(self) -> float:
        """The start ramp this run uses, s (None resolved)."""
        if self.ramp_s is not None:
            return self.ramp_s
        return 0.0 if self.perfect_camera and self.estimator_used == "none" else 0.5

    @property
    def observer_wheels_used(self) -> bool:
        """Whether the observer is given the measured wheel speeds (None resolved)."""
        if self.observer_wheels is not None:
            return self.observer_wheels
        return not (self.perfect_camera and self.estimator_used == "none")


@dataclass
class Resolved:
    """An ExperimentConfig with its names turned into objects, ready to run."""

    cfg: ExperimentConfig
    trajectory: Trajectory
    profile: DisturbanceProfile
    plant: PlantParams
    controller: Controller
    camera: CameraModel

    def to_dict(self) -> dict[str, Any]:
        """The fully resolved configuration, JSON-ready (``config.json``)."""
        c = self.cfg
        kp, ki = _inner_gains(self.plant)
        return {
            "trajectory": self.trajectory.params(),
            "controller": self.controller.params(),
            "disturbance": self.profile.to_dict(),
            "load_kg": c.load_kg,
            "duration": c.duration,
            "control_hz": c.control_hz,
            "physics_hz": c.physics_hz,
            "seed": c.seed,
            "settle_s": c.settle_s,
            "pose_noise_m": c.pose_noise_m,
            "pose_noise_rad": c.pose_noise_rad,
            "pose_latency_s": c.pose_latency_s,
            "camera_hz": c.camera_hz,
            "pose_jitter_s": c.pose_jitter_s,
            "pose_dropout": c.pose_dropout,
            "feedback_hz": c.feedback_hz,
            "estimator": make_estimator(c.estimator_used, c.estimator_params, c.robot.r, c.robot.b).params(),
            "observer_wheels": c.observer_wheels_used,
            "ramp_s": c.ramp_used,
            **describe_engine(c.engine, self.controller, self.trajectory),
            "log_every": c.log_every,
            "initial_offset": list(c.initial_offset),
            "initial_pose": list(initial_pose(self.trajectory, c.initial_offset)),
            "robot": to_dict(c.robot),
            "payload": to_dict(self.plant.payload),
            "motor": to_dict(c.motor),
            "inner_loop": {**to_dict(c.inner_loop), "kp_resolved": kp, "ki_resolved": ki},
        }


def _inner_gains(p: PlantParams) -> tuple[float, float]:
    c = plant_consts(p)
    return c.kp, c.ki


def resolve(cfg: ExperimentConfig) -> Resolved:
    """Build the trajectory, profile, plant and controller; ConfigError on anything invalid."""
    traj = make_trajectory(cfg.trajectory, **cfg.trajectory_params)
    profile = load_profile(cfg.disturbance)
    plant = PlantParams(
        robot=cfg.robot,
        payload=Payload(mass_kg=cfg.load_kg),
        motor=cfg.motor,
        inner_loop=cfg.inner_loop,
        physics_hz=cfg.physics_hz,
    )
    ctrl = make_controller(cfg.controller, cfg.robot, cfg.controller_params)
    make_estimator(cfg.estimator_used, cfg.estimator_params, cfg.robot.r, cfg.robot.b)  # names a bad setting now
    camera = CameraModel(
        float(cfg.camera_hz or cfg.control_hz), cfg.pose_latency_s, cfg.pose_jitter_s,
        cfg.pose_noise_m, cfg.pose_noise_rad, cfg.pose_dropout,
    )  # fmt: skip
    resolved = Resolved(cfg, traj, profile, plant, ctrl, camera)
    describe_engine(cfg.engine, ctrl, traj)  # engine "fast" for what it cannot run: say so now
    return resolved


def initial_pose(traj: Trajectory, offset: tuple[float, float, float]) -> Pose:
    """The start pose: ``offset`` (along, left, heading) in the frame of D at t = 0."""
    ref = traj.sample(0.0)
    heading = math.atan2(ref.vy, ref.vx) if math.hypot(ref.vx, ref.vy) > 1e-9 else 0.0
    c, s = math.cos(heading), math.sin(heading)
    along, left, dth = offset
    return Pose(ref.x + c * along - s * left, ref.y + s * along + c * left, heading + dth)

"""Closed-loop simulation, faster than real time: plant at ``physics_hz``, controller at ``control_hz``.

:func:`simulate` is pure (no files, no clock other than for ``wall_time_s``): it takes an
:class:`ExperimentConfig` and returns a :class:`RunResult` of per-control-step columns. The
live simulator service steps the same :func:`wmr.model.advance` in real time.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wmr.controllers import Controller, make_controller
from wmr.disturbances import DisturbanceProfile, load_profile
from wmr.errors import ConfigError, require_non_negative, require_number, require_positive
from wmr.estimator import ESTIMATORS, make_estimator
from wmr.model import (
    PlantState,
    advance,
    body_velocity,
    h_matrix,
    initial_state,
    plant_consts,
    slip_at,
    slip_disturbance,
    tracking_error,
)
from wmr.params import InnerLoopParams, MotorParams, Payload, PlantParams, RobotParams, to_dict
from wmr.sensing import FEEDBACK_HZ, CameraModel, camera_frames, encoder_speeds
from wmr.trajectories import Trajectory, make_trajectory
from wmr.types import Pose, WheelCommand

#: Columns of :attr:`RunResult.columns`, in order: one row per control step, SI units.
COLUMNS = (
    "t",  # s, time of the control step (pose capture time)
    "x", "y", "theta",  # pose as measured (what the controller saw), m, m, rad
    "x_d", "y_d", "xd_dot", "yd_dot",  # reference D and its velocity
    "e1", "e2", "e1_used",  # error the controller computed, and the e1 that entered h, m
    "omega_r_cmd", "omega_l_cmd",  # wheel-speed set-points sent, rad/s
    "omega_r", "omega_l",  # actual wheel speeds at the step, rad/s
    "dhat1", "dhat2",  # disturbance estimate that entered the command, m/s
    "d1", "d2",  # true slip disturbance d of eq (8) at the true error, m/s
    "dl1", "dl2",  # true lumped disturbance the observer estimates: e_dot - T r_D_dot - h(e) v_cmd
    "x_true", "y_true", "theta_true",  # true pose
    "e_norm",  # true |e| = |r_D - r_M|, m
    "u_r", "u_l",  # motor voltages being applied, V
    "saturated",  # 1 if the command was clamped or a motor was at its voltage limit
    "payload_kg",  # payload carried
    "xd_ddot", "yd_ddot",  # reference acceleration (the yaw feed-forward inside the delta band uses it)
    "pose_age",  # s, control time minus the capture time of the newest camera pose used (since t = 0 before one)
    "omega_r_meas", "omega_l_meas",  # encoders' mean wheel speeds since the last step, rad/s (0 before any)
    "slip_v", "slip_w", "slip_lat",  # estimated slip: speed (m/s), yaw (rad/s), lateral (m/s); 0 without estimator
    "slip_v_true", "slip_w_true", "slip_lat_true",  # the true slip, same units
    "pose_rejected", "estimator_reinits",  # camera poses the estimator's gate refused so far; re-initialisations
)  # fmt: skip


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
    return Resolved(cfg, traj, profile, plant, ctrl, camera)


def initial_pose(traj: Trajectory, offset: tuple[float, float, float]) -> Pose:
    """The start pose: ``offset`` (along, left, heading) in the frame of D at t = 0."""
    ref = traj.sample(0.0)
    heading = math.atan2(ref.vy, ref.vx) if math.hypot(ref.vx, ref.vy) > 1e-9 else 0.0
    c, s = math.cos(heading), math.sin(heading)
    along, left, dth = offset
    return Pose(ref.x + c * along - s * left, ref.y + s * along + c * left, heading + dth)


@dataclass
class RunResult:
    """Per-control-step columns (see :data:`COLUMNS`) and timing of one run."""

    data: np.ndarray  #: shape (steps, len(COLUMNS))
    wall_time_s: float
    finite: bool
    config: dict[str, Any]
    period: float | None = None  #: one loop of the trajectory, s

    def col(self, name: str) -> np.ndarray:
        return self.data[:, COLUMNS.index(name)]


def simulate(cfg: ExperimentConfig | Resolved, progress: Callable[[float], None] | None = None) -> RunResult:
    """Run one closed-loop experiment. ``progress`` is called with the fraction done (0..1).

    The plant runs on the physics grid; the camera captures at ``camera_hz`` and each frame
    arrives ``pose_latency_s`` (plus jitter) later unless lost; the encoders report mean wheel
    speeds at ``feedback_hz``; the controller runs at ``control_hz`` on what has arrived by
    then, through the estimator (``none``: the newest frame at its capture time).
    """
    rs = cfg if isinstance(cfg, Resolved) else resolve(cfg)
    c = rs.cfg
    traj, profile, ctrl = rs.trajectory, rs.profile, rs.controller
    ctrl.reset()
    est = make_estimator(c.estimator_used, c.estimator_params, c.robot.r, c.robot.b)
    dt = 1.0 / c.physics_hz
    consts_by_add: dict[float, Any] = {}
    grid = profile.grid(0.0, dt, round(c.duration * c.physics_hz) + 1)

    def consts_at(t: float) -> Any:
        add = profile.payload_add_at(t)
        if add not in consts_by_add:
            consts_by_add[add] = plant_consts(rs.plant, add)
        return consts_by_add[add]

    n_ctrl = math.floor(c.duration * c.control_hz + 1e-9)
    total_steps = round(c.duration * c.physics_hz)
    rng = np.random.default_rng(c.seed)
    frames = camera_frames(rs.camera, c.duration, c.physics_hz, rng)
    n_fb = math.floor(c.duration * c.feedback_hz + 1e-9)
    fb_steps = [round(m * c.physics_hz / c.feedback_hz) for m in range(1, n_fb + 1)]
    # Physics steps at which a sensor samples the plant: (step, 0 = camera frame j / 1 = encoders).
    events = sorted([(int(s), 0, j) for j, s in enumerate(frames.capture_step)] + [(s, 1, 0) for s in fb_steps])
    ev = 0
    in_flight: list[tuple[float, float, float, Pose]] = []  # heap of (arrival, capture, -, pose)
    wheel_news: list[tuple[float, float, float]] = []  # (t, w_r, w_l) not yet given to the estimator
    phi_prev, t_phi_prev = (0.0, 0.0), 0.0

    state = initial_state(initial_pose(traj, c.initial_offset))
    start_pose = Pose(state.x, state.y, state.theta)
    consts = consts_at(0.0)
    r, b, umax = consts.r, consts.b, consts.u_max
    use_ekf = c.estimator_used != "none"
    observer_wheels, ramp_s = c.observer_wheels_used, c.ramp_used
    rows: list[tuple[float, ...]] = []
    finite = True
    report_every = max(1, n_ctrl // 100)
    t_prev_used = math.nan
    cmd = WheelCommand(0.0, 0.0)
    t_first = math.nan  # control time of the first command
    t_wall = time.perf_counter()

    def sample(s: PlantState, step: int, kind: int, j: int) -> None:
        nonlocal phi_prev, t_phi_prev
        if kind == 0:
            if not frames.lost[j]:
                nx, ny, nth = frames.noise[j]
                seen = Pose(s.x + nx, s.y + ny, s.theta + nth)
                heapq.heappush(in_flight, (float(frames.arrival_s[j]), step * dt, j, seen))
        else:
            t_fb = step * dt
            wheel_news.append((t_fb, *encoder_speeds(phi_prev, (s.phi_r, s.phi_l), t_fb - t_phi_prev)))
            phi_prev, t_phi_prev = (s.phi_r, s.phi_l), t_fb

    for k in range(n_ctrl):
        i0 = round(k * c.physics_hz / c.control_hz)
        i1 = min(round((k + 1) * c.physics_hz / c.control_hz), total_steps)
        t = i0 * dt
        consts = consts_at(t)
        while ev < len(events) and events[ev][0] <= i0:
            sample(state, *events[ev])
            ev += 1
        # Deliver what has arrived by t, in time order: encoder samples and camera frames.
        fi = 0
        while in_flight and in_flight[0][0] <= t + 0.5 * dt:
            arr, t_cap, _, seen = heapq.heappop(in_flight)
            while fi < len(wheel_news) and wheel_news[fi][0] <= arr:
                est.wheels(*wheel_news[fi])
                fi += 1
            est.camera(t_cap, seen, arr)
        for news in wheel_news[fi:]:
            est.wheels(*news)
        wheel_news.clear()
        # The pose the controller gets, and the time it belongs to.
        t_used, measured = (t, est.pose_at(t)) if use_ekf else (est.newest or (math.nan, None))
        if measured is not None:
            wheels = est.wheel_mean(t_prev_used, t_used) if math.isfinite(t_prev_used) and observer_wheels else None
            ref_used = traj.sample(t_used)
            if not math.isfinite(t_first):
                t_first = t
            ramp = (t - t_first) / ramp_s if ramp_s > 0.0 else 1.0
            if ramp < 1.0 and not wheels:
                ctrl.reset()  # an observer told the law's command, not the ramped one, would wind up
            cmd = ctrl.step(t_used, measured, ref_used, WheelCommand(*wheels) if wheels else None)
            if ramp < 1.0:  # bumpless start from rest, as the live controller does
                cmd = WheelCommand(ramp * cmd.right, ramp * cmd.left)
            t_prev_used = t_used
        else:  # nothing seen yet: the robot waits at rest where it was put
            t_used, measured, ref_used = 0.0, start_pose, traj.sample(0.0)
        st = ctrl.status
        # Ground truth at the true pose and time.
        true_pose = Pose(state.x, state.y, state.theta)
        ref = traj.sample(t)
        te1, te2, tw1, tw2 = tracking_error(true_pose, ref)
        slip = slip_at(profile, t, state.w_r, state.w_l, r)
        d1, d2 = slip_disturbance(te1, te2, slip.gd_r, slip.gd_l, slip.eta_dot, b)
        speed, yaw = body_velocity(state.w_r, state.w_l, r, b, slip.gd_r, slip.gd_l)
        ed1 = tw1 + yaw * te2 - speed
        ed2 = tw2 - yaw * te1 - slip.eta_dot
        # What the observer estimates: everything in e_dot that h(e) v_cmd does not explain
        # (slip, load through the inner loop's lag, saturation).
        h11, h12, h21, h22 = h_matrix(te1, te2, r, b)
        dl1 = ed1 - tw1 - (h11 * cmd.right + h12 * cmd.left)
        dl2 = ed2 - tw2 - (h21 * cmd.right + h22 * cmd.left)
        sat = st.saturated or abs(state.u_r) >= umax or abs(state.u_l) >= umax
        es = est.status
        measured_wheels = est.wheel_mean(t - 1.0 / c.control_hz, t) or (0.0, 0.0)
        newest = est.newest[0] if not use_ekf and est.newest else est.last_capture
        rows.append(
            (
                t_used, measured.x, measured.y, measured.theta,
                ref_used.x, ref_used.y, ref_used.vx, ref_used.vy,
                st.e1, st.e2, st.e1_used,
                cmd.right, cmd.left, state.w_r, state.w_l,
                st.dhat1, st.dhat2, d1, d2, dl1, dl2,
                state.x, state.y, state.theta,
                math.hypot(te1, te2), state.u_r, state.u_l, float(sat),
                c.load_kg + profile.payload_add_at(t),
                ref_used.ax, ref_used.ay,
                t - (newest if math.isfinite(newest) else 0.0),
                measured_wheels[0], measured_wheels[1],
                es.slip_v, es.slip_w, es.slip_lat,
                (slip.gd_r + slip.gd_l) / 2.0, (slip.gd_r - slip.gd_l) / (2.0 * b), slip.eta_dot,
                float(es.rejected), float(es.reinits),
            )
        )  # fmt: skip
        cur = i0
        while ev < len(events) and events[ev][0] < i1:
            j = events[ev][0]
            if j > cur:
                state = advance(state, cmd.right, cmd.left, cur * dt, j - cur, consts, profile, grid, cur)
                cur = j
            sample(state, *events[ev])
            ev += 1
        if i1 > cur:
            state = advance(state, cmd.right, cmd.left, cur * dt, i1 - cur, consts, profile, grid, cur)
        if not (math.isfinite(state.x) and math.isfinite(state.y) and math.isfinite(state.w_r)):
            finite = False
            break
        if progress is not None and k % report_every == 0:
            progress(k / n_ctrl)
    wall = time.perf_counter() - t_wall
    if progress is not None:
        progress(1.0)
    data = np.array(rows, dtype=float).reshape(-1, len(COLUMNS))
    if finite and data.size and not np.isfinite(data[:, : COLUMNS.index("saturated")]).all():
        finite = False
    return RunResult(data, wall, finite, rs.to_dict(), traj.period)

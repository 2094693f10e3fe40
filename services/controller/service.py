"""The tracking controller as a service: ``pose`` in, ``wheels/cmd`` out, over zenoh.

A thin process around the core: the trajectory comes from :func:`wmr.trajectories.make_trajectory`,
the control law from :func:`wmr.controllers.make_controller`, both unchanged. This module adds
what a live loop needs and the offline simulation does not:

- states ``idle``, ``running``, ``deadman`` (a run is active but there is no usable pose) and
  ``estop`` (zero command until ``controller/clear``);
- the pose estimator (``estimator = "ekf"``, the default): camera poses, late and noisy, and the
  wheel speeds of ``wheels/state`` go into :class:`wmr.estimator.SlipEkf`, and the law steps once
  per wheel state (the MCU's 100 Hz) on the pose estimated for that instant, at
  ``t_run = now - t0``. With ``estimator = "none"`` it steps once per camera pose at the pose's
  capture time, ``t_run = pose.stamp - t0``. ``t0`` is the wall-clock time of the start reply;
- the observer is told the wheel speeds measured over each step's interval, so the inner loop's
  lag and the camera's latency are not read as disturbance;
- a deadman: no accepted camera pose captured in the last ``deadman_s`` (1 s with the estimator,
  0.2 s without; or no wheel state for
  0.5 s with the estimator) gives a zero command; when poses return the law is reset, so its
  observer never integrates over the gap. With ``estimator = "none"`` a ``marker_lost`` pose
  zeroes the command at once; the estimator rides through lost frames on the wheels;
- bumpless transfer: after a start, a resume, a gains change or a process restart the command
  ramps linearly over ``ramp_s`` from the measured wheel speeds to the law's command;
- persistence: the run is written atomically to ``state_file`` on every command, and a restarted
  process resumes it with the same ``t0``;
- a tuning (``tuned``, a ``wmr tune`` file; by default the one shipped for the simulated stack's
  camera): its gains sit under a start request's own for the law they are for, and its
  estimator settings are the estimator's.

During a ramp the observer compares the error's change with the wheels' measured speeds, so
the blended command does not wind it up. Only without a wheel measurement is the law reset
before every ramped step (feedback and feed-forward only, mode ``init``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import statistics
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.common.node import Node, add_zenoh_args, load_config_file, now, run_service, zenoh_settings_from_args
from wmr.controllers import CONTROLLERS, Controller, clamp_wheels, make_controller
from wmr.errors import ConfigError, require_non_negative, require_positive
from wmr.estimator import ESTIMATORS, make_estimator
from wmr.messages import (
    CommandReply,
    ControllerStatusMsg,
    Empty,
    PoseMsg,
    Reference,
    SetGains,
    StartRequest,
    StopRequest,
    WheelCommandMsg,
    WheelState,
)
from wmr.params import RobotParams
from wmr.trajectories import TRAJECTORIES, Trajectory, Waypoints, make_trajectory
from wmr.tune import LIVE_TUNING, Tuning, load_tuning
from wmr.types import Pose
from wmr.types import WheelCommand as WheelCommandCore

log = logging.getLogger("wmr.controller")

ENV_PREFIX = "WMR_CONTROLLER_"
DEADMAN_EKF_S = 1.0  #: default deadman with the estimator, s
DEADMAN_POSE_S = 0.2  #: default deadman without it (the law acts on the newest pose as it came), s
DEADMAN_CHECK_HZ = 50.0  #: how often the deadman looks at the newest pose's age
MAX_POSE_AHEAD_S = 0.05  #: default: a pose stamped further ahead of our clock than this is refused, s
MAX_POSE_HZ = 250.0  #: poses captured closer together than 1/this are refused (no overhead camera is faster)
SEQ_RESTART_S = 2.0  #: a source silent this long may start its sequence numbers over (it restarted)
REFUSAL_LOG_S = 1.0  #: refused poses are logged at most once per this, s
WHEEL_STATE_MAX_AGE_S = 0.5  #: older wheel states count as "no measurement" (ramp from 0)
WHEEL_STATE_WAIT_S = 0.3  #: after a (re)start, how long to wait for a first wheel state
STATE_VERSION = 1

IDLE, RUNNING, DEADMAN, ESTOP = "idle", "running", "deadman", "estop"


# --- configuration --------------------------------------------------------------------------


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


#: field -> (kind, command-line flag, help)
CONFIG_FIELDS: dict[str, tuple[str, str, str]] = {
    "deadman_s": (
        "positive",
        "--deadman-s",
        f"zero command when no usable pose was captured for this long, s (default {DEADMAN_EKF_S:g} with the "
        f"estimator, {DEADMAN_POSE_S:g} without)",
    ),
    "idle_hz": ("positive", "--idle-hz", "rate of zero commands and status while not running, Hz"),
    "ramp_s": ("non-negative", "--ramp-s", "bumpless ramp from the measured wheel speeds, s (0 = off)"),
    "state_file": ("path", "--state-file", "file the run is persisted to (empty = do not persist)"),
    "resume": (
        "bool",
        "--resume",
        "resume a persisted active run at startup even after a clean stop or in a new stack "
        "(default: only after a crash of the controller alone; --no-resume: never)",
    ),
    "pose_source": (
        "name",
        "--pose-source",
        "the one PoseMsg.source that may steer the robot: vision, or sim-camera for the simulator's own poses",
    ),
    "max_pose_ahead_s": (
        "non-negative",
        "--max-pose-ahead-s",
        "a pose stamped further than this ahead of the controller's clock is refused (clock skew), s",
    ),
    "control_hz": ("positive", "--control-hz", "the most control steps and commands per second, Hz"),
    "r": ("positive", "--wheel-radius", "wheel radius the control law assumes, m"),
    "b": ("positive", "--half-track", "half the track width the control law assumes, m"),
    "wheel_speed_limit": ("positive", "--wheel-speed-limit", "largest wheel-speed set-point, rad/s"),
    "tuned": ("path", "--tuned", "`wmr tune` file with the gains and estimator settings (empty = core defaults)"),
    "estimator": (
        "choice",
        "--estimator",
        f"pose estimator: {' or '.join(ESTIMATORS)} (default: the tuning's, else ekf)",
    ),
}


def _env_name(field: str) -> str:
    return ENV_PREFIX + field.upper()


def _coerce(field: str, kind: str, raw: Any, source: str) -> Any:
    name = f"{field} ({source})"
    if kind == "bool":
        if isinstance(raw, bool):
            return raw
        text = str(raw).strip().lower()
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{name} must be true or false, got {raw!r}")
    if kind == "name":
        if not isinstance(raw, str) or not raw.strip():
            raise ConfigError(f"{name} must be a non-empty name, got {raw!r}")
        return raw.strip()
    if kind == "choice":
        text = str(raw).strip()
        if text not in ESTIMATORS:
            raise ConfigError(f"{name} must be one of {', '.join(ESTIMATORS)}, got {raw!r}")
        return text
    if kind == "path":
        if not isinstance(raw, (str, os.PathLike)):
            raise ConfigError(f"{name} must be a file path, got {raw!r}")
        text = os.fspath(raw).strip()
        return Path(text).expanduser() if text else None
    if isinstance(raw, bool):  # TOML true is not a number of seconds
        raise ConfigError(f"{name} must be a number, got {raw!r}")
    if kind == "positive":
        return require_positive(name, raw)
    return require_non_negative(name, raw)


def config_from(args: argparse.Namespace | None, file_dict: Mapping[str, Any] | None = None) -> ControllerConfig:
    """The config from a TOML file's dict (its ``[controller]`` table if it has one, else the
    top level), then ``WMR_CONTROLLER_<FIELD>`` environment variables, then flags (attributes
    of ``args`` named like the fields, None when not given). Raises ConfigError naming the
    field and where the bad value came from."""
    table: Mapping[str, Any] = file_dict or {}
    if isinstance(table.get("controller"), Mapping):
        table = table["controller"]
    unknown = sorted(k for k in table if k not in CONFIG_FIELDS)
    if unknown:
        raise ConfigError(
            f"controller config file: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(CONFIG_FIELDS)}"
        )
    robot = getattr(args, "robot", None) or os.environ.get("WMR_ROBOT", "sim")
    values: dict[str, Any] = {"state_file": default_state_file(robot)}
    for field, (kind, flag, _) in CONFIG_FIELDS.items():
        if field in table:
            values[field] = _coerce(field, kind, table[field], "config file")
        env = os.environ.get(_env_name(field))
        if env is not None:
            values[field] = _coerce(field, kind, env, f"env {_env_name(field)}")
        flag_value = getattr(args, field, None)
        if flag_value is not None:
            values[field] = _coerce(field, kind, flag_value, f"flag {flag}")
    return ControllerConfig(**values)


# --- persisted run --------------------------------------------------------------------------


def write_state(path: Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` atomically (temporary file, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def read_state(path: Path) -> dict[str, Any] | None:
    """The persisted state, or None if there is no file. Raises ValueError if it is corrupt."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read it: {exc}") from None
    try:
        data = json.loads(text, parse_constant=lambda c: _raise(f"non-standard constant {c}"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    if data.get("version") != STATE_VERSION:
        raise ValueError(f"version {data.get('version')!r}, expected {STATE_VERSION}")
    if data.get("state") not in (IDLE, RUNNING, ESTOP):
        raise ValueError(f"state {data.get('state')!r} is not idle, running or estop")
    return data


def _raise(msg: str) -> Any:
    raise ValueError(msg)


@dataclass
class Run:
    """The active run: what is tracked, by which law, since when."""

    trajectory: Trajectory
    controller: Controller
    t0: float  #: wall-clock start, s since the epoch; t_run = pose.stamp - t0
    duration_s: float = 0.0  #: the run ends by itself at t_run = duration_s (0: never)
    run_id: str = ""
    origin: str = ""  #: who started it, as it said ("script", "dashboard", ...)

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "origin": self.origin,
            "t0": self.t0,
            "duration_s": self.duration_s,
            "trajectory": self.trajectory.params(),
            "controller": self.controller.params(),
        }

    def label(self) -> str:
        who = f" started by {self.origin}" if self.origin else ""
        return f"run {self.run_id!r}{who} ({self.trajectory.name} with {self.controller.name})"

    def end(self) -> float | None:
        """Run time at which the run is over: its duration or the trajectory's end (None: never)."""
        ends = [e for e in (self.duration_s or None, trajectory_end(self.trajectory)) if e is not None]
        return min(ends) if ends else None


def build_run(data: Mapping[str, Any], robot: RobotParams, tuning: Tuning | None = None) -> Run:
    """A Run from its persisted form (``Run.to_dict``). Raises ConfigError / ValueError."""
    t0 = data.get("t0")
    if isinstance(t0, bool) or not isinstance(t0, (int, float)) or not math.isfinite(t0) or t0 < 0:
        raise ValueError(f"t0 {t0!r} is not a time")
    traj_p, ctrl_p = data.get("trajectory"), data.get("controller")
    if not isinstance(traj_p, dict) or not isinstance(traj_p.get("name"), str):
        raise ValueError("trajectory is not an object with a name")
    if not isinstance(ctrl_p, dict) or not isinstance(ctrl_p.get("name"), str):
        raise ValueError("controller is not an object with a name")
    traj_p, ctrl_p = dict(traj_p), dict(ctrl_p)
    duration = data.get("duration_s", 0.0)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not duration >= 0:
        raise ValueError(f"duration_s {duration!r} is not a duration")
    traj = make_trajectory(traj_p.pop("name"), **traj_p)
    name = ctrl_p.pop("name")
    ctrl = make_controller(name, robot, tuning.gains_for(name, ctrl_p) if tuning else ctrl_p)
    run_id, origin = data.get("run_id", ""), data.get("origin", "")
    if not isinstance(run_id, str) or not isinstance(origin, str):
        raise ValueError("run_id and origin must be strings")
    return Run(traj, ctrl, float(t0), float(duration), run_id or "restored", origin)


def trajectory_end(traj: Trajectory) -> float | None:
    """Run time after which the trajectory has nothing more to track (None: never ends)."""
    if isinstance(traj, Waypoints):
        return traj.t[-1]
    return None


# --- the service ----------------------------------------------------------------------------


@dataclass
class Ramp:
    """A linear blend from the measured wheel speeds to the law's command."""

    why: str  #: "start", "resume", "gains", "restart"
    start: tuple[float, float] | None = None  #: wheel speeds at the first ramped command
    t_start: float = 0.0  #: wall time of the first ramped command


def _f(x: float) -> float:
    """``x`` if finite, else 0 (the wire carries no NaN)."""
    return x if math.isfinite(x) else 0.0


class ControllerService:
    """The controller's state machine. Every method runs on the node's event loop."""

    def __init__(self, node: Node, cfg: ControllerConfig, clock: Callable[[], float] = now) -> None:
        self.node = node
        self.cfg = cfg
        self.clock = clock
        self.tuning = load_tuning(cfg.tuned, cfg.r, cfg.b)
        self.estimator = cfg.estimator or self.tuning.estimator or "ekf"
        est_params = self.tuning.estimator_params if self.estimator == "ekf" else {}
        self.est = make_estimator(self.estimator, est_params, cfg.r, cfg.b)
        self.deadman_s = cfg.deadman_s or (DEADMAN_EKF_S if self.estimator == "ekf" else DEADMAN_POSE_S)
        self.latencies: deque[float] = deque(maxlen=60)  #: arrival - capture of the last camera poses
        self.t_prev_step = math.nan  #: the time the previous step was for (its wheels start there)
        self.accept_from = -math.inf  #: camera poses captured before this are ignored (estimator)
        self.step_due = False  #: a step is queued behind what is waiting on the loop
        self.state = IDLE
        self.reason = "no run"
        self.deadman_cause = ""  #: "no pose", "marker lost" or "step failed: ..."
        self.run: Run | None = None
        self.ramp: Ramp | None = None
        self.running_since = 0.0  #: wall time the current running period began
        self.newest_pose: PoseMsg | None = None  #: newest pose accepted (marker lost or not)
        self.newest_valid_stamp = -math.inf  #: capture time of the newest usable pose
        self.wheels: WheelState | None = None
        self.started = time.monotonic()  #: when this process's service began
        self.wheels_arrival = -math.inf  #: monotonic time the newest wheel state arrived
        self.seq = {"cmd": 0, "status": 0}
        self.steps = 0
        self.step_errors = 0
        self.next_idle = 0.0  #: monotonic deadline of the next idle publish
        #: poses refused before the estimator, by cause ("source", "future", "sequence", "jump")
        self.refused: dict[str, int] = {}
        self.refusal = ""  #: why the newest refused pose was refused
        self.next_refusal_log = 0.0  #: monotonic time from which the next refusal is logged
        self.last_seq = -1  #: sequence number of the newest pose accepted from pose_source
        self.last_seq_arrival = -math.inf  #: monotonic arrival time of that pose
        self.last_seq_stamp = -math.inf  #: and its capture time
        self.min_step_gap = 0.75 / cfg.control_hz  #: steps closer than this wait (jitter allowance)
        self.last_step_mono = -math.inf  #: monotonic time of the newest control step
        self.last_cmd = (-math.inf, "")  #: monotonic time and reason of the newest command
        #: set by ``wmr up`` for its children: a persisted run of another stack is not resumed
        self.stack_id = os.environ.get("WMR_STACK_ID", "")
        self._put_cmd: Callable[[Any], None] = lambda m: None
        self._put_status: Callable[[Any], None] = lambda m: None
        self._put_ref: Callable[[Any], None] = lambda m: None
        self.restore()

    # --- wiring -----------------------------------------------------------------------------

    def declare(self) -> None:
        """Publishers, then subscribers, then queryables (a reply means all are in place)."""
        n = self.node
        self._put_cmd = n.publisher("wheels/cmd")
        self._put_status = n.publisher("controller/status")
        self._put_ref = n.publisher("reference")
        n.subscribe("wheels/state", WheelState, self._guard(self.on_wheels))
        n.subscribe("pose", PoseMsg, self._guard(self.on_pose))
        n.queryable("controller/start", StartRequest, self._guard_query(self.on_start))
        n.queryable("controller/stop", StopRequest, self._guard_query(self.on_stop))
        n.queryable("controller/estop", StopRequest, self._guard_query(self.on_estop))
        n.queryable("controller/clear", Empty, self._guard_query(self.on_clear))
        n.queryable("controller/gains", SetGains, self._guard_query(self.on_gains))
        n.refuse_unknown("controller")

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def call(msg: Any) -> None:
            try:
                fn(msg)
            except Exception:
                log.exception("handling %s failed", type(msg).__name__)

        return call

    def _guard_query(self, fn: Callable[[Any], CommandReply]) -> Callable[[Any], CommandReply]:
        def call(req: Any) -> CommandReply:
            try:
                return fn(req)
            except ConfigError as exc:
                return CommandReply(ok=False, error=str(exc))
            except Exception as exc:
                log.exception("%s failed", type(req).__name__)
                return CommandReply(ok=False, error=f"internal error: {type(exc).__name__}: {exc}")

        return call

    # --- inputs -----------------------------------------------------------------------------

    def on_wheels(self, ws: WheelState) -> None:
        self.wheels = ws
        self.wheels_arrival = time.monotonic()
        if not all(math.isfinite(v) for v in (ws.stamp, ws.right, ws.left)):
            return
        self.est.wheels(ws.stamp, ws.right, ws.left)
        if self.estimator == "ekf" and not self.step_due:
            # One step after whatever else is waiting on the loop: after a stall the queued
            # wheel states and poses all go into the estimator first and one step follows, on
            # the newest of them (stepping on each stale one would act on a pose extrapolated
            # far past its data, and send a burst of outdated commands).
            self.step_due = True
            try:
                asyncio.get_running_loop().call_soon(self.step_estimated)
            except RuntimeError:  # no loop (a direct call): step now
                self.step_estimated()

    def step_estimated(self) -> None:
        """A step on the pose the estimator gives for now (the newest wheel state is in)."""
        self.step_due = False
        if self.run is None or self.state != RUNNING:
            return
        wait = self.last_step_mono + self.min_step_gap - time.monotonic()
        if wait > 0.0:  # a burst of wheel states: one step per control period, on the newest
            self.step_due = True
            asyncio.get_running_loop().call_later(wait, self.step_estimated)
            return
        t = self.clock()
        pose = self.est.pose_at(t) if self.pose_usable(t) else None
        if pose is not None:  # else the deadman decides (tick)
            self.step(t, pose, t, t)

    def pose_usable(self, t: float) -> bool:
        """Whether an accepted camera pose was captured within deadman_s of ``t``."""
        return t - self.newest_valid_stamp <= self.deadman_s

    def wheels_fresh(self) -> bool:
        """Whether a wheel state arrived in the last WHEEL_STATE_MAX_AGE_S."""
        return self.wheels is not None and time.monotonic() - self.wheels_arrival <= WHEEL_STATE_MAX_AGE_S

    def measured(self) -> tuple[float, float]:
        """Newest measured wheel speeds (0, 0 if none arrived in the last 0.5 s)."""
        ws = self.wheels
        if ws is None or time.monotonic() - self.wheels_arrival > WHEEL_STATE_MAX_AGE_S:
            return 0.0, 0.0
        right, left, _ = clamp_wheels(ws.right, ws.left, self.cfg.wheel_speed_limit)
        return right, left

    def refuse(self, cause: str, text: str) -> None:
        """Count a refused pose and log it (at most once per REFUSAL_LOG_S)."""
        self.refused[cause] = self.refused.get(cause, 0) + 1
        self.refusal = text
        mono = time.monotonic()
        if mono >= self.next_refusal_log:
            self.next_refusal_log = mono + REFUSAL_LOG_S
            counts = ", ".join(f"{k} {v}" for k, v in sorted(self.refused.items()))
            log.warning("pose refused: %s (refused so far: %s)", text, counts)

    def provenance_ok(self, p: PoseMsg, t: float) -> bool:
        """Whether ``p`` may steer the robot: from the configured source, stamped no further
        ahead than the allowed skew, and newer in its source's sequence (a source silent for
        SEQ_RESTART_S may start over). Refusals are counted by cause."""
        if p.source != self.cfg.pose_source:
            self.refuse("source", f"source {p.source!r} is not {self.cfg.pose_source!r} (--pose-source)")
            return False
        if p.stamp > t + self.cfg.max_pose_ahead_s:
            self.refuse("future", f"stamped {p.stamp - t:.3f} s ahead of this clock (> {self.cfg.max_pose_ahead_s} s)")
            return False
        mono = time.monotonic()
        if p.seq <= self.last_seq and mono - self.last_seq_arrival < SEQ_RESTART_S:
            self.refuse("sequence", f"seq {p.seq} not after {self.last_seq} (a replay or a second publisher)")
            return False
        if abs(p.stamp - self.last_seq_stamp) < 1.0 / MAX_POSE_HZ:
            self.refuse("rate", f"captured {abs(p.stamp - self.last_seq_stamp) * 1000:.1f} ms from the previous pose "
                        f"(more than {MAX_POSE_HZ:g} poses per second)")  # fmt: skip
            return False
        return True

    def plausible(self, p: PoseMsg) -> bool:
        """Without the estimator's gate: refuse a pose the robot cannot have reached from the
        newest accepted one (faster than twice its top speed, plus the camera's noise)."""
        prev = self.newest_pose
        if prev is None or prev.marker_lost or p.marker_lost:
            return True
        dt = max(p.stamp - prev.stamp, 0.0)
        v_max = 2.0 * self.cfg.wheel_speed_limit * self.cfg.r
        dist = math.hypot(p.x - prev.x, p.y - prev.y)
        if dist > v_max * dt + 0.05:
            self.refuse("jump", f"jump of {dist:.3f} m in {dt:.3f} s (the robot makes at most {v_max:.2f} m/s)")
            return False
        return True

    def on_pose(self, p: PoseMsg) -> None:
        t = self.clock()
        key = self.node.key("pose")
        if not all(math.isfinite(v) for v in (p.stamp, p.x, p.y, p.theta)):
            self.node.reject(key, "non-finite pose")
            return
        if not self.provenance_ok(p, t):
            return
        if self.estimator != "ekf":  # no history to re-filter: only newer, reachable poses
            if self.newest_pose is not None and p.stamp <= self.newest_pose.stamp:
                self.node.reject(key, f"pose stamp {p.stamp} not newer than {self.newest_pose.stamp}")
                return
            if not self.plausible(p):
                return
        self.last_seq, self.last_seq_arrival, self.last_seq_stamp = p.seq, time.monotonic(), p.stamp
        if self.estimator == "ekf":
            self.on_pose_estimated(p, t)
            return
        self.newest_pose = p
        age = t - p.stamp
        prev_valid = self.newest_valid_stamp
        if not p.marker_lost:
            self.est.camera(p.stamp, Pose(p.x, p.y, p.theta), t)
            self.latencies.append(age)
        if not p.marker_lost and age <= self.deadman_s:
            self.newest_valid_stamp = p.stamp
        if self.run is None or self.state not in (RUNNING, DEADMAN):
            return
        if p.marker_lost:
            self.enter_deadman("marker lost", t, pose_stamp=p.stamp)
            return
        if age > self.deadman_s:
            return  # too old to act on; the deadman timer sees that no fresh pose comes
        if self.state == DEADMAN:
            self.resume(t, p.stamp - max(prev_valid, self.running_since))
        if time.monotonic() - self.last_step_mono < self.min_step_gap:
            return  # a burst of poses: at most one step per control period
        self.step(p.stamp, Pose(p.x, p.y, p.theta), p.stamp, t)

    def on_pose_estimated(self, p: PoseMsg, t: float) -> None:
        """A camera pose for the estimator; the steps come with the wheel states."""
        if self.newest_pose is None or p.stamp > self.newest_pose.stamp:
            self.newest_pose = p
        if p.marker_lost:
            return  # a lost frame: the estimator carries on with the wheels; the deadman watches the time
        if p.stamp < self.accept_from:
            return  # captured before the run's start: the robot may have been put elsewhere since
        prev_valid = self.newest_valid_stamp
        verdict = self.est.camera(p.stamp, Pose(p.x, p.y, p.theta), t)
        if verdict == "invalid":
            self.node.reject(self.node.key("pose"), "pose the estimator cannot use")
            return
        self.latencies.append(t - p.stamp)
        if verdict in ("init", "accepted"):
            self.newest_valid_stamp = max(self.newest_valid_stamp, p.stamp)
        if (
            self.run is not None
            and self.state == DEADMAN
            and self.deadman_cause in ("no pose", "marker lost")
            and self.pose_usable(t)
            and self.wheels_fresh()
        ):
            self.resume(t, p.stamp - max(prev_valid, self.running_since))

    # --- control ----------------------------------------------------------------------------

    def step(self, t_used: float, pose: Pose, pose_stamp: float, t: float) -> None:
        """One law step on ``pose``, the robot's pose at ``t_used`` (wall clock); ``pose_stamp``
        labels the command and status (the camera pose's stamp, or the estimate's time)."""
        run = self.run
        assert run is not None
        t_run = t_used - run.t0
        end = run.end()
        if end is not None and t_run >= end:
            self.finish(t, end, pose_stamp)
            return
        prev, self.t_prev_step = self.t_prev_step, t_used
        self.last_step_mono = time.monotonic()
        wheels = self.est.wheel_mean(prev, t_used) if math.isfinite(prev) and self.wheels_fresh() else None
        try:
            ref = run.trajectory.sample(t_run)
            if self.ramp is not None and wheels is None:
                run.controller.reset()  # feedback + feed-forward only while ramping (see module doc)
            measured = WheelCommandCore(*wheels) if wheels is not None else None
            right, left = run.controller.step(t_run, pose, ref, measured)
        except Exception as exc:  # the core does not raise on finite input; never let it kill the loop
            self.step_errors += 1
            if self.step_errors <= 5 or self.step_errors % 1000 == 0:
                log.exception("control step failed (%d so far)", self.step_errors)
            self.enter_deadman(f"step failed: {type(exc).__name__}: {exc}", t, pose_stamp=pose_stamp)
            return
        st = run.controller.status
        reason = "track"
        ramp = self.ramp
        if ramp is not None:
            if ramp.start is None:
                if not self.wheels_fresh() and time.monotonic() - self.started < WHEEL_STATE_WAIT_S:
                    # Just (re)started: wait briefly for the wheels' speeds before the first
                    # command, so the ramp starts where the wheels are (the motor driver keeps
                    # its last set-point meanwhile).
                    return
                ramp.start, ramp.t_start = self.measured(), t
            a = (t - ramp.t_start) / self.cfg.ramp_s if self.cfg.ramp_s > 0.0 else 1.0
            if a >= 1.0:
                self.ramp = None
                log.info("ramp (%s) done", ramp.why)
            else:
                r0, l0 = ramp.start
                right, left = r0 + a * (right - r0), l0 + a * (left - l0)
                reason = "ramp"
        right, left, _ = clamp_wheels(right, left, self.cfg.wheel_speed_limit)
        self.steps += 1
        self.publish_cmd(right, left, pose_stamp, reason, t)
        self.publish_status(
            t,
            t_run=t_run,
            pose_stamp=pose_stamp,
            pose=pose,
            reason=f"ramp ({ramp.why})" if reason == "ramp" and ramp is not None else "tracking",
            e1=st.e1,
            e2=st.e2,
            e1_used=st.e1_used,
            dhat1=st.dhat1,
            dhat2=st.dhat2,
            saturated=st.saturated,
            mode=st.mode,
        )
        self._put_ref(
            Reference(
                stamp=t,
                t_run=_f(t_run),
                x=_f(ref.x),
                y=_f(ref.y),
                vx=_f(ref.vx),
                vy=_f(ref.vy),
                ax=_f(ref.ax),
                ay=_f(ref.ay),
                trajectory=run.trajectory.name,
            )
        )

    def fresh_estimate(self, t: float) -> None:
        """Start the estimator over from the first pose captured from ``t`` on (a run begins; the
        robot may have been put somewhere else just before)."""
        if self.estimator == "ekf":
            self.est.reset()
            self.accept_from = t
            self.newest_valid_stamp = -math.inf
        self.t_prev_step = math.nan

    def begin_ramp(self, why: str) -> None:
        self.ramp = Ramp(why) if self.cfg.ramp_s > 0.0 else None

    def enter_deadman(self, cause: str, t: float, pose_stamp: float = 0.0) -> None:
        changed = self.state != DEADMAN or self.deadman_cause != cause
        self.state, self.deadman_cause, self.ramp = DEADMAN, cause, None
        if changed:
            log.warning("deadman: %s; wheels to zero", self.deadman_text(t))
        self.publish_zero(t, "deadman", pose_stamp)

    def deadman_text(self, t: float) -> str:
        if self.deadman_cause == "no pose":
            since = max(self.newest_valid_stamp, self.running_since)
            return f"no pose for {max(t - since, 0.0) * 1000:.0f} ms"
        return self.deadman_cause

    def resume(self, t: float, gap_s: float) -> None:
        assert self.run is not None
        log.info("poses are back (%s, %.0f ms without a usable pose); resuming", self.deadman_cause, gap_s * 1000)
        self.run.controller.reset()  # the observer must not integrate over the gap
        self.t_prev_step = math.nan
        self.state, self.deadman_cause, self.running_since = RUNNING, "", t
        self.begin_ramp("resume")

    def tick(self) -> None:
        """Deadman check, and the idle-rate zero command and status while not running."""
        t = self.clock()
        if self.run is not None and self.state == DEADMAN:
            end = self.run.end()
            if end is not None and t - self.run.t0 >= end:  # no pose comes to end it in step()
                self.finish(t, end, 0.0)
        if self.state == RUNNING:
            since = max(self.newest_valid_stamp, self.running_since)
            lost = self.newest_pose is not None and self.newest_pose.marker_lost and self.estimator == "ekf"
            if t - since > self.deadman_s:
                self.enter_deadman("marker lost" if lost else "no pose", t)
                self.next_idle = time.monotonic() + 1.0 / self.cfg.idle_hz
            elif (
                self.estimator == "ekf"
                and not self.wheels_fresh()
                and time.monotonic() - max(self.started, self.wheels_arrival) > WHEEL_STATE_MAX_AGE_S
            ):
                self.enter_deadman("no wheel feedback", t)
                self.next_idle = time.monotonic() + 1.0 / self.cfg.idle_hz
        elif self.state == DEADMAN and self.deadman_cause == "no wheel feedback":
            if self.wheels_fresh() and self.pose_usable(t):
                self.resume(t, 0.0)
        elif self.state == DEADMAN and self.deadman_cause == "marker lost":
            newest = self.newest_pose.stamp if self.newest_pose is not None else -math.inf
            if t - newest > self.deadman_s:
                self.deadman_cause = "no pose"
        if self.state != RUNNING:
            mono = time.monotonic()
            if mono >= self.next_idle:
                self.next_idle = max(self.next_idle + 1.0 / self.cfg.idle_hz, mono)
                self.publish_zero(t, {IDLE: "stopped", ESTOP: "estop", DEADMAN: "deadman"}[self.state])

    # --- outputs ----------------------------------------------------------------------------

    def publish_cmd(self, right: float, left: float, pose_stamp: float, reason: str, t: float) -> None:
        mono = time.monotonic()
        if reason != "track" and reason != "ramp":
            # zeros (deadman, stop, estop): a change of reason goes out at once, repeats at most
            # once per control period (a flood of marker-lost poses must not flood the wheels)
            last_t, last_reason = self.last_cmd
            if reason == last_reason and mono - last_t < self.min_step_gap:
                return
        self.last_cmd = (mono, reason)
        self._put_cmd(
            WheelCommandMsg(
                stamp=t, seq=self.seq["cmd"], right=_f(right), left=_f(left), pose_stamp=pose_stamp, reason=reason
            )
        )
        self.seq["cmd"] += 1

    def publish_zero(self, t: float, reason: str, pose_stamp: float = 0.0) -> None:
        self.publish_cmd(0.0, 0.0, pose_stamp, reason, t)
        t_run = t - self.run.t0 if self.run is not None else 0.0
        self.publish_status(t, t_run=t_run, pose_stamp=pose_stamp)

    def publish_status(
        self,
        t: float,
        *,
        t_run: float = 0.0,
        pose_stamp: float = 0.0,
        reason: str | None = None,
        e1: float = 0.0,
        e2: float = 0.0,
        e1_used: float = 0.0,
        dhat1: float = 0.0,
        dhat2: float = 0.0,
        saturated: bool = False,
        mode: str = "",
        pose: Pose | None = None,
    ) -> None:
        run = self.run
        es = self.est.status
        lat = statistics.median(self.latencies) if self.latencies else 0.0
        if reason is None:
            reason = self.deadman_text(t) if self.state == DEADMAN else self.reason
        newest = self.newest_pose.stamp if self.newest_pose is not None else None
        self._put_status(
            ControllerStatusMsg(
                stamp=t,
                seq=self.seq["status"],
                state=self.state,
                reason=reason,
                controller=run.controller.name if run else "",
                trajectory=run.trajectory.name if run else "",
                t_run=_f(t_run),
                pose_stamp=pose_stamp,
                pose_age=_f(t - newest) if newest is not None else 0.0,
                e1=_f(e1),
                e2=_f(e2),
                e1_used=_f(e1_used),
                dhat1=_f(dhat1),
                dhat2=_f(dhat2),
                saturated=bool(saturated),
                mode=mode,
                estimator=self.estimator,
                x=_f(pose.x) if pose else 0.0,
                y=_f(pose.y) if pose else 0.0,
                theta=_f(pose.theta) if pose else 0.0,
                pose_latency=_f(lat),
                poses_rejected=es.rejected,
                poses_too_old=es.too_old,
                estimator_reinits=es.reinits,
                slip_v=_f(es.slip_v),
                slip_w=_f(es.slip_w),
                slip_lat=_f(es.slip_lat),
                run_id=run.run_id if run else "",
                origin=run.origin if run else "",
                poses_refused=sum(self.refused.values()),
                pose_refusal=self.refusal,
            )
        )
        self.seq["status"] += 1

    # --- commands ---------------------------------------------------------------------------

    def on_start(self, req: StartRequest) -> CommandReply:
        if self.state == ESTOP:
            return CommandReply(
                ok=False, error="emergency stop is active: send controller/clear before controller/start"
            )
        if self.run is not None and not req.replace:
            t_run = self.clock() - self.run.t0
            return CommandReply(
                ok=False,
                error=f"{self.run.label()} is going (t_run = {t_run:.1f} s): stop it first "
                "(controller/stop) or start with replace = true",
                detail={"run_id": self.run.run_id, "origin": self.run.origin},
            )
        if "file" in req.trajectory_params and not {"t", "x", "y"} <= set(req.trajectory_params):
            return CommandReply(
                ok=False,
                error="trajectory_params.file: the controller reads no file named over the wire; "
                "send the waypoints as t, x and y (wmr experiment --live and the dashboard do)",
            )
        try:
            traj = make_trajectory(req.trajectory, **req.trajectory_params)
        except ConfigError as exc:
            return CommandReply(ok=False, error=str(exc))
        except (TypeError, ValueError) as exc:
            return CommandReply(ok=False, error=f"trajectory {req.trajectory!r}: bad parameters: {exc}")
        try:
            ctrl = make_controller(
                req.controller, self.cfg.robot, self.tuning.gains_for(req.controller, req.controller_params)
            )
        except ConfigError as exc:
            return CommandReply(ok=False, error=str(exc))
        except (TypeError, ValueError) as exc:
            return CommandReply(ok=False, error=f"controller {req.controller!r}: bad parameters: {exc}")
        duration = req.duration_s
        if not (math.isfinite(duration) and duration >= 0.0):
            return CommandReply(ok=False, error=f"duration_s must be zero (no end) or positive, got {duration!r}")
        if req.check:
            going = self.run is not None
            return CommandReply(
                ok=True,
                detail={
                    "check": True,
                    "replaces": {"run_id": self.run.run_id, "origin": self.run.origin} if self.run else None,
                    "state": self.state if going else IDLE,
                },
            )
        t0 = self.clock()
        replaced = self.run
        self.run = Run(traj, ctrl, t0, duration, req.run_id or uuid.uuid4().hex[:12], req.origin)
        if replaced is not None:
            log.warning("%s replaced by %s", replaced.label(), self.run.label())
        self.fresh_estimate(t0)
        self.state, self.reason, self.deadman_cause, self.running_since = RUNNING, "tracking", "", t0
        self.begin_ramp("start")
        log.info("started %s, t0 = %.3f", self.run.label(), t0)
        detail = {"state": self.state, "t_run": 0.0, "ramp_s": self.cfg.ramp_s, **self.run.to_dict()}
        if replaced is not None:
            detail["replaced"] = {"run_id": replaced.run_id, "origin": replaced.origin}
        return CommandReply(ok=True, detail=self.persist(detail))

    def finish(self, t: float, end: float, pose_stamp: float) -> None:
        """The run reached its end (duration or the trajectory's last point): zero and idle."""
        log.info("run finished at t_run = %.1f s", end)
        self.run, self.ramp = None, None
        self.state, self.reason = IDLE, f"run finished at t_run = {end:.1f} s"
        self.publish_zero(t, "stopped", pose_stamp=pose_stamp)
        self.persist({"state": self.state})

    def on_stop(self, req: StopRequest) -> CommandReply:
        t = self.clock()
        if req.run_id and (self.run is None or self.run.run_id != req.run_id):
            active = self.run.label() if self.run is not None else "no run"
            return CommandReply(
                ok=False,
                error=f"run {req.run_id!r} is not the active run ({active} is); nothing was stopped",
                detail={"stopped": False, "run_id": self.run.run_id if self.run else ""},
            )
        if self.run is not None:
            log.info("%s stopped", self.run.label())
        self.run, self.ramp = None, None
        if self.state != ESTOP:
            self.state, self.reason = IDLE, "stopped by controller/stop"
        self.publish_zero(t, "estop" if self.state == ESTOP else "stopped")
        return CommandReply(ok=True, detail=self.persist({"state": self.state}))

    def on_estop(self, req: StopRequest) -> CommandReply:
        t = self.clock()  # an e-stop always stops, whichever run it names
        log.warning("emergency stop%s", f" (sent for run {req.run_id!r})" if req.run_id else "")
        self.run, self.ramp = None, None
        self.state, self.reason = ESTOP, "emergency stop (controller/estop); send controller/clear"
        self.publish_zero(t, "estop")
        return CommandReply(ok=True, detail=self.persist({"state": self.state}))

    def on_clear(self, req: Empty) -> CommandReply:
        if self.state != ESTOP:
            return CommandReply(ok=True, detail={"state": self.state, "note": "no emergency stop was active"})
        log.info("emergency stop cleared")
        self.state, self.reason = IDLE, "emergency stop cleared"
        self.publish_zero(self.clock(), "stopped")
        return CommandReply(ok=True, detail=self.persist({"state": self.state}))

    def on_gains(self, req: SetGains) -> CommandReply:
        run = self.run
        if run is None:
            return CommandReply(
                ok=False,
                error=f"no run is active ({self.state}): start one with controller/start and its controller_params",
            )
        params = run.controller.params()
        name = params.pop("name")
        params.update(req.params)
        try:
            ctrl = make_controller(name, self.cfg.robot, params)
        except (TypeError, ValueError) as exc:  # ConfigError is a ValueError
            return CommandReply(ok=False, error=str(exc))
        run.controller = ctrl
        if self.state == RUNNING:
            self.begin_ramp("gains")  # in deadman the resume ramps anyway
        log.info("gains changed: %s", req.params)
        detail = {"state": self.state, "changed": sorted(req.params), "controller": ctrl.params()}
        return CommandReply(ok=True, detail=self.persist(detail))

    # --- persistence ------------------------------------------------------------------------

    def persist(self, detail: dict[str, Any]) -> dict[str, Any]:
        """Save the run; returns ``detail`` with ``state_file`` (and ``warning`` if saving failed)."""
        path = self.cfg.state_file
        if path is None:
            return detail
        data: dict[str, Any] = {
            "version": STATE_VERSION,
            "robot": self.node.robot,
            "state": RUNNING if self.state == DEADMAN else self.state,
            "saved": self.clock(),
            "stack": self.stack_id,
        }
        if self.run is not None:
            data.update(self.run.to_dict())
        try:
            write_state(path, data)
        except (OSError, TypeError, ValueError) as exc:
            log.error("cannot save the run to %s: %s", path, exc)
            return {**detail, "state_file": str(path), "warning": f"run not saved to {path}: {exc}"}
        return {**detail, "state_file": str(path)}

    def restore(self) -> None:
        """Take over the persisted state: an estop stays an estop, a run still in time resumes."""
        path = self.cfg.state_file
        if path is None:
            return
        try:
            data = read_state(path)
            if data is None:
                return
            if data.get("robot", self.node.robot) != self.node.robot:
                raise ValueError(f"it is robot {data.get('robot')!r}'s, not {self.node.robot!r}'s")
            if data["state"] == ESTOP:
                self.state, self.reason = ESTOP, "emergency stop (persisted); send controller/clear"
                log.warning("emergency stop persisted in %s is still active", path)
                return
            if data["state"] != RUNNING:
                return
            run = build_run(data, self.cfg.robot, self.tuning)
        except (ValueError, TypeError, KeyError) as exc:  # ConfigError is a ValueError
            log.warning("ignoring state file %s: %s", path, exc)
            return
        t = self.clock()
        end = run.end()
        if end is not None and t - run.t0 > end:
            log.info("persisted run ended %.1f s ago; not resuming", t - run.t0 - end)
            return
        if self.cfg.resume is False:
            log.info("persisted run not resumed (resume is off)")
            return
        if self.cfg.resume is None:
            if data.get("clean_stop"):
                log.info("persisted run not resumed: the controller was stopped cleanly (--resume resumes it)")
                return
            if data.get("stack", "") != self.stack_id:
                log.info("persisted run not resumed: it belongs to another stack (--resume resumes it)")
                return
        self.run = run
        self.state, self.reason, self.running_since = RUNNING, "tracking", t
        self.begin_ramp("restart")
        self.t_prev_step = math.nan
        log.info(
            "controller: resuming %s with %s, t0 = %.3f (t_run = %.1f s)",
            run.trajectory.name,
            run.controller.name,
            run.t0,
            t - run.t0,
        )

    def shutdown(self) -> None:
        """Leave the wheels at zero. The persisted run is kept but marked as cleanly stopped:
        only a crash (no shutdown) is resumed by default, a clean stop needs --resume."""
        with contextlib.suppress(Exception):
            was = self.state
            if self.run is not None and self.cfg.state_file is not None:
                data = read_state(self.cfg.state_file)
                if data is not None:
                    write_state(self.cfg.state_file, {**data, "clean_stop": True})
            self.state, self.reason = IDLE, f"controller stopping (was {was})"
            self.publish_zero(self.clock(), "stopped")


async def controller(node: Node, cfg: ControllerConfig) -> None:
    """Run the controller service on ``node`` until cancelled."""
    svc = ControllerService(node, cfg)
    svc.declare()
    period = 1.0 / max(DEADMAN_CHECK_HZ, cfg.idle_hz)
    try:
        while True:
            try:
                svc.tick()
            except Exception:
                log.exception("tick failed")
            await asyncio.sleep(period)
    finally:
        svc.shutdown()


# --- command line ---------------------------------------------------------------------------

EPILOG = f"""\
settings come from --config FILE (TOML; top-level keys or a [controller] table), then
environment variables {ENV_PREFIX}<KEY> (e.g. {ENV_PREFIX}DEADMAN_S=0.3), then the flags.

keys: subscribes wmr/<robot>/pose and wheels/state; publishes wheels/cmd, controller/status and
reference; answers controller/start, stop, estop, clear and gains (see `wmr keys`).

controllers: {", ".join(CONTROLLERS)}; trajectories: {", ".join(TRAJECTORIES)}.

example:
  wmr controller --robot sim --connect tcp/127.0.0.1:7447 --deadman-s 0.3 --ramp-s 1
"""


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows real defaults, not the None that means "not given"."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" not in text and action.option_strings and action.default not in (None, argparse.SUPPRESS):
            text += " (default %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr controller",
        description="The tracking controller: wheel-speed commands from poses, with deadman, ramps and e-stop.",
        epilog=EPILOG,
        formatter_class=_HelpFormatter,
    )
    add_zenoh_args(p)
    p.add_argument("--config", metavar="FILE", help="TOML file with the controller settings below")
    g = p.add_argument_group("controller settings (config key and env variable in brackets)")
    defaults = ControllerConfig()
    for field, (kind, flag, text) in CONFIG_FIELDS.items():
        key = f"[{field}, {_env_name(field)}]"
        if kind == "bool":
            g.add_argument(
                flag,
                dest=field,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=f"{text} {key}",
            )
        elif kind == "choice":
            g.add_argument(flag, dest=field, choices=ESTIMATORS, help=f"{text} {key}")
        elif field == "tuned":
            g.add_argument(
                flag, dest=field, metavar="FILE", help=f"{text} (default the shipped {LIVE_TUNING.name}) {key}"
            )
        elif kind == "path":
            g.add_argument(
                flag,
                dest=field,
                metavar="FILE",
                help=f"{text} (default $XDG_STATE_HOME/wmr/<robot>/controller.json, "
                f"$XDG_STATE_HOME defaulting to ~/.local/state) {key}",
            )
        else:
            default = getattr(defaults, field)
            shown = "" if default is None else f" (default {default})"
            g.add_argument(flag, dest=field, metavar="X", help=f"{text}{shown} {key}")
    return p


def main(argv: list[str] | None = None) -> int:
    """``wmr controller``: parse the flags and run the service until SIGINT/SIGTERM."""
    a = build_parser().parse_args(argv)
    if not isinstance(logging.getLevelName(str(a.log_level).upper()), int):
        raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
    settings = zenoh_settings_from_args(a)
    cfg = config_from(a, load_config_file(a.config))
    load_tuning(cfg.tuned, cfg.r, cfg.b)  # a bad tuning file fails here, before the service starts

    async def body(node: Node) -> None:
        await controller(node, cfg)

    return run_service("controller", a.robot, settings, body, a.log_level)


__all__ = [
    "CONFIG_FIELDS",
    "ControllerConfig",
    "ControllerService",
    "build_parser",
    "config_from",
    "controller",
    "default_state_file",
    "main",
]

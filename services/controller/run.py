"""The run the controller tracks: a trajectory, a control law and its start time.

:func:`run_from_request` turns a ``controller/start`` request into a :class:`Run` (or the
refusal to send back), :func:`build_run` a persisted run (``Run.to_dict``), and
:func:`with_gains` a ``controller/gains`` change into the law to run on. Pure: no zenoh, no I/O.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from wmr.controllers import Controller, make_controller
from wmr.errors import ConfigError
from wmr.messages import StartRequest
from wmr.params import RobotParams
from wmr.trajectories import Trajectory, Waypoints, make_trajectory
from wmr.tune import Tuning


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


def trajectory_end(traj: Trajectory) -> float | None:
    """Run time after which the trajectory has nothing more to track (None: never ends)."""
    if isinstance(traj, Waypoints):
        return traj.t[-1]
    return None


def run_from_request(req: StartRequest, robot: RobotParams, tuning: Tuning, t0: float) -> Run | str:
    """The run a start request asks for, starting at ``t0``, or why it is refused."""
    if "file" in req.trajectory_params and not {"t", "x", "y"} <= set(req.trajectory_params):
        return (
            "trajectory_params.file: the controller reads no file named over the wire; "
            "send the waypoints as t, x and y (wmr experiment --live and the dashboard do)"
        )
    try:
        traj = make_trajectory(req.trajectory, **req.trajectory_params)
    except ConfigError as exc:
        return str(exc)
    except (TypeError, ValueError) as exc:
        return f"trajectory {req.trajectory!r}: bad parameters: {exc}"
    try:
        ctrl = make_controller(req.controller, robot, tuning.gains_for(req.controller, req.controller_params))
    except ConfigError as exc:
        return str(exc)
    except (TypeError, ValueError) as exc:
        return f"controller {req.controller!r}: bad parameters: {exc}"
    duration = req.duration_s
    if not (math.isfinite(duration) and duration >= 0.0):
        return f"duration_s must be zero (no end) or positive, got {duration!r}"
    return Run(traj, ctrl, t0, duration, req.run_id or uuid.uuid4().hex[:12], req.origin)


def with_gains(run: Run, changes: Mapping[str, Any], robot: RobotParams) -> Controller | str:
    """The run's law rebuilt with ``changes`` merged into its parameters, or why not."""
    params = run.controller.params()
    name = params.pop("name")
    params.update(changes)
    try:
        return make_controller(name, robot, params)
    except (TypeError, ValueError) as exc:  # ConfigError is a ValueError
        return str(exc)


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


__all__ = ["Run", "build_run", "run_from_request", "trajectory_end", "with_gains"]

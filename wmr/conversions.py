"""Between the wire types of :mod:`wmr.messages` and the core's value types, in one place.

The core computes with plain named tuples (:class:`~wmr.types.Pose`,
:class:`~wmr.types.WheelCommand`, :class:`~wmr.types.RefSample`,
:class:`~wmr.controllers.ControllerStatus`, :class:`~wmr.estimator.EstimatorStatus`); the
services send msgspec structs with a stamp, a sequence number and their own extras
(:class:`~wmr.messages.PoseMsg`, :class:`~wmr.messages.WheelCommandMsg`, ...). A service
converts with the functions here instead of copying fields one by one:

- ``*_from_msg(msg)`` gives the core value a message carries;
- ``*_to_msg(value, ...)`` gives the message, with the wire-only fields as keyword arguments;
- ``*_fields(value)`` gives a core value's share of a bigger message, as keyword arguments
  for it (a controller status fills a few fields of :class:`~wmr.messages.ControllerStatusMsg`).

The wire carries no NaN or infinity: a value that is not finite is sent as 0 (a pose that is
not finite goes out as ``marker_lost``). For finite values every pair is a round trip.
"""

from __future__ import annotations

import math
from typing import Any

from wmr.controllers.base import ControllerStatus
from wmr.estimator import EstimatorStatus
from wmr.messages import ControllerStatusMsg, PoseMsg, Reference, SimTruth, WheelCommandMsg, WheelState
from wmr.types import Pose, RefSample, WheelCommand

__all__ = [
    "controller_status_fields",
    "controller_status_from_msg",
    "estimator_status_fields",
    "finite",
    "pose_from_msg",
    "pose_from_status",
    "pose_from_truth",
    "pose_to_msg",
    "ref_from_msg",
    "ref_to_msg",
    "wheel_command_from_msg",
    "wheel_command_to_msg",
    "wheel_speeds_from_state",
    "wheel_speeds_from_truth",
]


def finite(x: float) -> float:
    """``x`` if it is finite, else 0: what the wire carries for it."""
    return x if math.isfinite(x) else 0.0


# --- pose ------------------------------------------------------------------------------------


def pose_from_msg(msg: PoseMsg) -> Pose:
    """The pose a camera message carries (meaningless when ``msg.marker_lost``)."""
    return Pose(msg.x, msg.y, msg.theta)


def pose_to_msg(
    pose: Pose, *, stamp: float, seq: int = 0, source: str = "", quality: float = 1.0, marker_lost: bool = False
) -> PoseMsg:
    """A camera message for ``pose`` captured at ``stamp``; a pose that is not finite is sent as lost."""
    ok = all(math.isfinite(v) for v in pose)
    return PoseMsg(
        stamp=stamp,
        seq=seq,
        x=pose.x if ok else 0.0,
        y=pose.y if ok else 0.0,
        theta=pose.theta if ok else 0.0,
        marker_lost=marker_lost or not ok,
        quality=quality if ok else 0.0,
        source=source,
    )


def pose_from_truth(msg: SimTruth) -> Pose:
    """The simulator's true pose of the robot."""
    return Pose(msg.x, msg.y, msg.theta)


def pose_from_status(msg: ControllerStatusMsg) -> Pose:
    """The pose the controller's step used (the estimate at ``msg.pose_stamp``, or the camera's)."""
    return Pose(msg.x, msg.y, msg.theta)


# --- wheels ----------------------------------------------------------------------------------


def wheel_command_from_msg(msg: WheelCommandMsg) -> WheelCommand:
    """The wheel-speed set-points (rad/s) a command message carries."""
    return WheelCommand(msg.right, msg.left)


def wheel_command_to_msg(
    cmd: WheelCommand, *, stamp: float, seq: int = 0, pose_stamp: float = 0.0, reason: str = "track"
) -> WheelCommandMsg:
    """A command message for the set-points ``cmd``, computed at ``stamp`` for the pose of ``pose_stamp``."""
    return WheelCommandMsg(
        stamp=stamp, seq=seq, right=finite(cmd.right), left=finite(cmd.left), pose_stamp=pose_stamp, reason=reason
    )


def wheel_speeds_from_state(msg: WheelState) -> WheelCommand:
    """The measured wheel speeds (rad/s) of a wheel-state message, as a (right, left) pair."""
    return WheelCommand(msg.right, msg.left)


def wheel_speeds_from_truth(msg: SimTruth) -> WheelCommand:
    """The simulator's true wheel speeds (rad/s), as a (right, left) pair."""
    return WheelCommand(msg.right, msg.left)


# --- reference -------------------------------------------------------------------------------


def ref_from_msg(msg: Reference) -> RefSample:
    """The reference sample a message carries; its time is the run's time ``t_run``."""
    return RefSample(msg.t_run, msg.x, msg.y, msg.vx, msg.vy, msg.ax, msg.ay)


def ref_to_msg(ref: RefSample, *, stamp: float, trajectory: str = "") -> Reference:
    """A reference message for ``ref`` (``ref.t`` is the run's time), sent at ``stamp``."""
    return Reference(
        stamp=stamp,
        t_run=finite(ref.t),
        x=finite(ref.x),
        y=finite(ref.y),
        vx=finite(ref.vx),
        vy=finite(ref.vy),
        ax=finite(ref.ax),
        ay=finite(ref.ay),
        trajectory=trajectory,
    )


# --- controller and estimator status ---------------------------------------------------------


def controller_status_fields(st: ControllerStatus) -> dict[str, Any]:
    """A control law's status as keyword arguments of :class:`~wmr.messages.ControllerStatusMsg`."""
    return {
        "e1": finite(st.e1),
        "e2": finite(st.e2),
        "e1_used": finite(st.e1_used),
        "dhat1": finite(st.dhat1),
        "dhat2": finite(st.dhat2),
        "saturated": bool(st.saturated),
        "mode": st.mode,
    }


def controller_status_from_msg(msg: ControllerStatusMsg) -> ControllerStatus:
    """The control law's status a controller status message carries."""
    return ControllerStatus(msg.e1, msg.e2, msg.e1_used, msg.dhat1, msg.dhat2, msg.saturated, msg.mode)


def estimator_status_fields(es: EstimatorStatus) -> dict[str, Any]:
    """The estimator's share of :class:`~wmr.messages.ControllerStatusMsg`, as keyword arguments.

    The message carries the slip and the counts of refused poses; the latency it carries is the
    controller's median over several poses (``pose_latency``), so it is not taken from here.
    """
    return {
        "poses_rejected": es.rejected,
        "poses_too_old": es.too_old,
        "estimator_reinits": es.reinits,
        "slip_v": finite(es.slip_v),
        "slip_w": finite(es.slip_w),
        "slip_lat": finite(es.slip_lat),
    }

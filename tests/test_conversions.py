"""wmr.conversions: core value -> wire message -> core value (and back) gives what went in."""

from __future__ import annotations

import math
from typing import TypeVar

import pytest

from wmr import conversions as cv
from wmr.controllers import ControllerStatus
from wmr.estimator import EstimatorStatus
from wmr.messages import (
    ControllerStatusMsg,
    Message,
    PoseMsg,
    Reference,
    SimTruth,
    WheelCommandMsg,
    WheelState,
    decode,
    encode,
)
from wmr.types import Pose, RefSample, WheelCommand

M = TypeVar("M", bound=Message)


def _over_the_wire(msg: M) -> M:
    """The message as a receiver sees it: encoded, then decoded with the wire's bounds."""
    return decode(type(msg), encode(msg))


def test_a_pose_survives_the_wire() -> None:
    pose = Pose(0.25, -0.5, 1.25)
    msg = cv.pose_to_msg(pose, stamp=12.5, seq=7, source="sim-camera", quality=0.75)
    assert (msg.stamp, msg.seq, msg.source, msg.quality, msg.marker_lost) == (12.5, 7, "sim-camera", 0.75, False)
    assert cv.pose_from_msg(_over_the_wire(msg)) == pose
    back = PoseMsg(stamp=3.0, seq=2, x=0.1, y=0.2, theta=-0.3, quality=0.5, source="vision")
    again = cv.pose_to_msg(cv.pose_from_msg(back), stamp=3.0, seq=2, source="vision", quality=0.5)
    assert again == back


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_pose_that_is_not_finite_goes_out_as_lost(bad: float) -> None:
    msg = cv.pose_to_msg(Pose(bad, 0.1, 0.2), stamp=1.0)
    assert msg.marker_lost and (msg.x, msg.y, msg.theta, msg.quality) == (0.0, 0.0, 0.0, 0.0)
    _over_the_wire(msg)  # and the receivers' bounds accept it


def test_a_wheel_command_survives_the_wire() -> None:
    cmd = WheelCommand(3.5, -2.25)
    msg = cv.wheel_command_to_msg(cmd, stamp=4.0, seq=9, pose_stamp=3.9, reason="ramp")
    assert (msg.pose_stamp, msg.reason, msg.seq) == (3.9, "ramp", 9)
    assert cv.wheel_command_from_msg(_over_the_wire(msg)) == cmd
    back = WheelCommandMsg(stamp=1.0, seq=1, right=1.0, left=2.0, pose_stamp=0.5, reason="track")
    assert cv.wheel_command_to_msg(cv.wheel_command_from_msg(back), stamp=1.0, seq=1, pose_stamp=0.5) == back
    assert cv.wheel_command_to_msg(WheelCommand(math.nan, 1.0), stamp=1.0).right == 0.0


def test_a_reference_survives_the_wire() -> None:
    ref = RefSample(2.5, 0.1, -0.2, 0.3, -0.4, 0.05, -0.06)
    msg = cv.ref_to_msg(ref, stamp=100.0, trajectory="circle")
    assert (msg.stamp, msg.t_run, msg.trajectory) == (100.0, 2.5, "circle")
    assert cv.ref_from_msg(_over_the_wire(msg)) == ref
    back = Reference(stamp=5.0, t_run=1.0, x=0.1, y=0.2, vx=0.3, vy=0.4, ax=0.5, ay=0.6, trajectory="eight")
    assert cv.ref_to_msg(cv.ref_from_msg(back), stamp=5.0, trajectory="eight") == back


def test_a_controller_status_survives_the_wire() -> None:
    st = ControllerStatus(0.01, -0.02, 0.005, 0.03, -0.04, True, "track")
    msg = ControllerStatusMsg(stamp=1.0, state="running", **cv.controller_status_fields(st))
    assert cv.controller_status_from_msg(_over_the_wire(msg)) == st
    nan = ControllerStatus(math.nan, math.inf, 0.0, 0.0, 0.0, False, "invalid-input")
    assert cv.controller_status_fields(nan)["e1"] == 0.0 and cv.controller_status_fields(nan)["e2"] == 0.0


def test_the_estimator_fills_its_share_of_the_status() -> None:
    es = EstimatorStatus(0.01, -0.2, 0.03, 0.05, 40, 3, 2, 1, 4.5)
    msg = _over_the_wire(ControllerStatusMsg(stamp=1.0, estimator="ekf", **cv.estimator_status_fields(es)))
    assert (msg.slip_v, msg.slip_w, msg.slip_lat) == (es.slip_v, es.slip_w, es.slip_lat)
    assert (msg.poses_rejected, msg.poses_too_old, msg.estimator_reinits) == (3, 2, 1)
    assert cv.estimator_status_fields(EstimatorStatus(math.nan, 0, 0, 0, 0, 0, 0, 0, 0))["slip_v"] == 0.0


def test_poses_and_speeds_from_the_other_messages() -> None:
    truth = SimTruth(stamp=1.0, t_sim=1.0, x=0.1, y=0.2, theta=0.3, right=4.0, left=5.0)
    assert cv.pose_from_truth(truth) == Pose(0.1, 0.2, 0.3)
    assert cv.wheel_speeds_from_truth(truth) == (4.0, 5.0)
    assert cv.wheel_speeds_from_state(WheelState(stamp=1.0, right=-1.0, left=2.0)) == (-1.0, 2.0)
    status = ControllerStatusMsg(stamp=1.0, x=0.4, y=0.5, theta=0.6)
    assert cv.pose_from_status(status) == Pose(0.4, 0.5, 0.6)

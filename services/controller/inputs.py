"""What poses and wheel states do to the run machine: through the feedback's gate into the
estimator, a step of the law (one per pose without the estimator, one per wheel state with it,
at most one per control period), deadman on a lost marker, resume when poses come back.
No zenoh here.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from services.controller.outputs import Reject, StepSoon
from services.controller.state_file import DEADMAN, RUNNING
from wmr.conversions import pose_from_msg
from wmr.messages import PoseMsg, WheelState

if TYPE_CHECKING:
    from services.controller.machine_state import MachineState


def wheels(m: MachineState, ws: WheelState, t: float, mono: float) -> None:
    if m.fb.take_wheels(ws, mono) and m.fb.fused and not m.step_due:
        # One step after whatever else waits on the loop: after a stall the queued wheel
        # states and poses all go into the estimator first and one step follows, on the
        # newest of them (a step on each stale one would send a burst of outdated commands).
        m.step_due = True
        m.out.add(StepSoon(0.0))


def step_due(m: MachineState, t: float, mono: float) -> None:
    """A step on the pose the estimator gives for now (the newest wheel state is in)."""
    m.step_due = False
    if m.run is None or m.state != RUNNING:
        return
    wait = m.last_step_mono + m.min_step_gap - mono
    if wait > 0.0:  # a burst of wheel states: one step per control period, on the newest
        m.step_due = True
        m.out.add(StepSoon(wait))
        return
    if m.fb.pose_usable(t):  # else the deadman decides (tick)
        m.step(t, m.fb.est.pose_at(t), t, t, mono)


def pose(m: MachineState, p: PoseMsg, t: float, mono: float) -> None:
    fb = m.fb
    if not all(math.isfinite(v) for v in (p.stamp, p.x, p.y, p.theta)):
        m.out.add(Reject("pose", "non-finite pose"))
        return
    if not fb.provenance_ok(p, t, mono):
        return
    if not fb.fused:  # no history to re-filter: only newer, reachable poses
        if fb.newest_pose is not None and p.stamp <= fb.newest_pose.stamp:
            m.out.add(Reject("pose", f"pose stamp {p.stamp} not newer than {fb.newest_pose.stamp}"))
            return
        if not fb.plausible(p, mono):
            return
    fb.note_sequence(p, mono)
    if fb.fused:
        pose_fused(m, p, t, mono)
        return
    prev_valid = fb.take_pose(p, t)
    if m.run is None or m.state not in (RUNNING, DEADMAN):
        return
    if p.marker_lost:
        m.enter_deadman("marker lost", t, mono, pose_stamp=p.stamp)
        return
    if t - p.stamp > m.deadman_s:
        return  # too old to act on; the deadman timer sees that no fresh pose comes
    if m.state == DEADMAN:
        m.resume(t, p.stamp - max(prev_valid, m.running_since))
    if mono - m.last_step_mono < m.min_step_gap:
        return  # a burst of poses: at most one step per control period
    m.step(p.stamp, pose_from_msg(p), p.stamp, t, mono)


def pose_fused(m: MachineState, p: PoseMsg, t: float, mono: float) -> None:
    """A camera pose for the estimator; the steps come with the wheel states."""
    verdict, prev_valid = m.fb.take_pose_fused(p, t)
    if verdict == "invalid":
        m.out.add(Reject("pose", "pose the estimator cannot use"))
        return
    if (
        verdict not in ("lost", "early")
        and m.run is not None
        and m.state == DEADMAN
        and m.deadman_cause in ("no pose", "marker lost")
        and m.fb.pose_usable(t)
        and m.fb.wheels_fresh(mono)
    ):
        m.resume(t, p.stamp - max(prev_valid, m.running_since))


__all__ = ["pose", "step_due", "wheels"]

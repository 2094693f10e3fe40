"""What the controller knows of the robot: camera poses through the provenance gate into the
pose estimator, and the measured wheel speeds.

:class:`Feedback` takes each input with the times it arrived at (``t`` wall clock, ``mono``
monotonic) and answers the state machine's questions (is there a usable pose, are the wheel
states fresh, what did the wheels do over a step). It decides nothing about the run. Pure:
no zenoh, no clock of its own.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections import deque
from typing import Any

from wmr.controllers import clamp_wheels
from wmr.conversions import pose_from_msg, wheel_speeds_from_state
from wmr.estimator import make_estimator
from wmr.messages import PoseMsg, WheelState

log = logging.getLogger("wmr.controller")

MAX_POSE_HZ = 250.0  #: poses captured closer together than 1/this are refused (no overhead camera is faster)
SEQ_RESTART_S = 2.0  #: a source silent this long may start its sequence numbers over (it restarted)
REFUSAL_LOG_S = 1.0  #: refused poses are logged at most once per this, s
WHEEL_STATE_MAX_AGE_S = 0.5  #: older wheel states count as "no measurement" (ramp from 0)


def _f(x: float) -> float:
    """``x`` if finite, else 0 (the wire carries no NaN)."""
    return x if math.isfinite(x) else 0.0


class Feedback:
    """Poses and wheel states as the control law sees them.

    ``estimator`` is "ekf" (camera poses and wheel speeds fused by :class:`wmr.estimator.SlipEkf`)
    or "none" (the newest pose as it came); ``deadman_s`` is how old the newest usable pose may
    be; ``pose_source``, ``max_pose_ahead_s``, ``wheel_speed_limit`` and ``r`` feed the gate.
    """

    def __init__(
        self,
        estimator: str,
        est_params: dict[str, Any],
        r: float,
        b: float,
        *,
        deadman_s: float,
        pose_source: str,
        max_pose_ahead_s: float,
        wheel_speed_limit: float,
    ) -> None:
        self.estimator = estimator
        self.est = make_estimator(estimator, est_params, r, b)
        self.r = r
        self.deadman_s = deadman_s
        self.pose_source = pose_source
        self.max_pose_ahead_s = max_pose_ahead_s
        self.wheel_speed_limit = wheel_speed_limit
        self.latencies: deque[float] = deque(maxlen=60)  #: arrival - capture of the last camera poses
        self.accept_from = -math.inf  #: camera poses captured before this are ignored (estimator)
        self.newest_pose: PoseMsg | None = None  #: newest pose accepted (marker lost or not)
        self.newest_valid_stamp = -math.inf  #: capture time of the newest usable pose
        self.wheels: WheelState | None = None
        self.wheels_arrival = -math.inf  #: monotonic time the newest wheel state arrived
        #: poses refused before the estimator, by cause ("source", "future", "sequence", "rate", "jump")
        self.refused: dict[str, int] = {}
        self.refusal = ""  #: why the newest refused pose was refused
        self.next_refusal_log = 0.0  #: monotonic time from which the next refusal is logged
        self.last_seq = -1  #: sequence number of the newest pose accepted from pose_source
        self.last_seq_arrival = -math.inf  #: monotonic arrival time of that pose
        self.last_seq_stamp = -math.inf  #: and its capture time

    @property
    def fused(self) -> bool:
        """Whether the estimator fuses poses and wheels (else the law acts on each pose)."""
        return self.estimator == "ekf"

    # --- wheels -----------------------------------------------------------------------------

    def take_wheels(self, ws: WheelState, mono: float) -> bool:
        """A wheel state arrived at ``mono``; whether it was usable (finite) and went in."""
        self.wheels = ws
        self.wheels_arrival = mono
        if not all(math.isfinite(v) for v in (ws.stamp, ws.right, ws.left)):
            return False
        self.est.wheels(ws.stamp, *wheel_speeds_from_state(ws))
        return True

    def wheels_fresh(self, mono: float) -> bool:
        """Whether a wheel state arrived in the last WHEEL_STATE_MAX_AGE_S."""
        return self.wheels is not None and mono - self.wheels_arrival <= WHEEL_STATE_MAX_AGE_S

    def measured(self, mono: float) -> tuple[float, float]:
        """Newest measured wheel speeds (0, 0 if none arrived in the last 0.5 s), clamped."""
        ws = self.wheels
        if ws is None or mono - self.wheels_arrival > WHEEL_STATE_MAX_AGE_S:
            return 0.0, 0.0
        right, left, _ = clamp_wheels(ws.right, ws.left, self.wheel_speed_limit)
        return right, left

    def wheel_mean(self, t_from: float, t_to: float, mono: float) -> tuple[float, float] | None:
        """The wheels' mean speeds over [t_from, t_to] (None: no such measurement at hand)."""
        if not math.isfinite(t_from) or not self.wheels_fresh(mono):
            return None
        return self.est.wheel_mean(t_from, t_to)

    # --- poses ------------------------------------------------------------------------------

    def pose_usable(self, t: float) -> bool:
        """Whether an accepted camera pose was captured within deadman_s of ``t``."""
        return t - self.newest_valid_stamp <= self.deadman_s

    def refuse(self, cause: str, text: str, mono: float) -> None:
        """Count a refused pose and log it (at most once per REFUSAL_LOG_S)."""
        self.refused[cause] = self.refused.get(cause, 0) + 1
        self.refusal = text
        if mono >= self.next_refusal_log:
            self.next_refusal_log = mono + REFUSAL_LOG_S
            counts = ", ".join(f"{k} {v}" for k, v in sorted(self.refused.items()))
            log.warning("pose refused: %s (refused so far: %s)", text, counts)

    def provenance_ok(self, p: PoseMsg, t: float, mono: float) -> bool:
        """Whether ``p`` may steer the robot: from the configured source, stamped no further
        ahead than the allowed skew, and newer in its source's sequence (a source silent for
        SEQ_RESTART_S may start over). Refusals are counted by cause."""
        if p.source != self.pose_source:
            self.refuse("source", f"source {p.source!r} is not {self.pose_source!r} (--pose-source)", mono)
            return False
        if p.stamp > t + self.max_pose_ahead_s:
            ahead = f"stamped {p.stamp - t:.3f} s ahead of this clock (> {self.max_pose_ahead_s} s)"
            self.refuse("future", ahead, mono)
            return False
        if p.seq <= self.last_seq and mono - self.last_seq_arrival < SEQ_RESTART_S:
            self.refuse("sequence", f"seq {p.seq} not after {self.last_seq} (a replay or a second publisher)", mono)
            return False
        if abs(p.stamp - self.last_seq_stamp) < 1.0 / MAX_POSE_HZ:
            self.refuse("rate", f"captured {abs(p.stamp - self.last_seq_stamp) * 1000:.1f} ms from the previous pose "
                        f"(more than {MAX_POSE_HZ:g} poses per second)", mono)  # fmt: skip
            return False
        return True

    def plausible(self, p: PoseMsg, mono: float) -> bool:
        """Without the estimator's gate: refuse a pose the robot cannot have reached from the
        newest accepted one (faster than twice its top speed, plus the camera's noise)."""
        prev = self.newest_pose
        if prev is None or prev.marker_lost or p.marker_lost:
            return True
        dt = max(p.stamp - prev.stamp, 0.0)
        v_max = 2.0 * self.wheel_speed_limit * self.r
        dist = math.hypot(p.x - prev.x, p.y - prev.y)
        if dist > v_max * dt + 0.05:
            self.refuse("jump", f"jump of {dist:.3f} m in {dt:.3f} s (the robot makes at most {v_max:.2f} m/s)", mono)
            return False
        return True

    def note_sequence(self, p: PoseMsg, mono: float) -> None:
        """``p`` passed the gate: the next pose from its source must come after it."""
        self.last_seq, self.last_seq_arrival, self.last_seq_stamp = p.seq, mono, p.stamp

    def take_pose(self, p: PoseMsg, t: float) -> float:
        """Without the estimator: ``p`` is the newest pose. Returns the capture time of the
        usable pose before it."""
        self.newest_pose = p
        age = t - p.stamp
        prev_valid = self.newest_valid_stamp
        if not p.marker_lost:
            self.est.camera(p.stamp, pose_from_msg(p), t)
            self.latencies.append(age)
        if not p.marker_lost and age <= self.deadman_s:
            self.newest_valid_stamp = p.stamp
        return prev_valid

    def take_pose_fused(self, p: PoseMsg, t: float) -> tuple[str, float]:
        """With the estimator: ``p`` into it. Returns its verdict ("lost", "early" for a pose
        captured before the run began, or the estimator's: "init", "accepted", "invalid", ...)
        and the capture time of the usable pose before it."""
        if self.newest_pose is None or p.stamp > self.newest_pose.stamp:
            self.newest_pose = p
        prev_valid = self.newest_valid_stamp
        if p.marker_lost:
            return "lost", prev_valid  # the estimator carries on with the wheels; the deadman watches the time
        if p.stamp < self.accept_from:
            return "early", prev_valid  # the robot may have been put elsewhere since
        verdict = self.est.camera(p.stamp, pose_from_msg(p), t)
        if verdict == "invalid":
            return verdict, prev_valid
        self.latencies.append(t - p.stamp)
        if verdict in ("init", "accepted"):
            self.newest_valid_stamp = max(self.newest_valid_stamp, p.stamp)
        return verdict, prev_valid

    def start_over(self, t: float) -> None:
        """With the estimator: start it over from the first pose captured from ``t`` on (a run
        begins; the robot may have been put somewhere else just before)."""
        if self.fused:
            self.est.reset()
            self.accept_from = t
            self.newest_valid_stamp = -math.inf

    def status_fields(self, t: float) -> dict[str, Any]:
        """The status fields about the poses and the estimator, at ``t``."""
        es = self.est.status
        newest = self.newest_pose.stamp if self.newest_pose is not None else None
        return {
            "pose_age": _f(t - newest) if newest is not None else 0.0,
            "estimator": self.estimator,
            "pose_latency": _f(statistics.median(self.latencies) if self.latencies else 0.0),
            "poses_rejected": es.rejected,
            "poses_too_old": es.too_old,
            "estimator_reinits": es.reinits,
            "slip_v": _f(es.slip_v),
            "slip_w": _f(es.slip_w),
            "slip_lat": _f(es.slip_lat),
            "poses_refused": sum(self.refused.values()),
            "pose_refusal": self.refusal,
        }


__all__ = ["WHEEL_STATE_MAX_AGE_S", "Feedback"]

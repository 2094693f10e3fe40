"""The controller's run state and what every event handler shares: the step of the law, the
ramp, the run's end, the deadman, the zero command, the status and persistence.

:class:`services.controller.run_machine.RunMachine` adds the dispatch of events; the handlers
in :mod:`services.controller.inputs` and :mod:`services.controller.commands` work on this
state (so they import it, and nothing imports them back but the machine).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from services.controller.config import DEADMAN_EKF_S, DEADMAN_POSE_S, ControllerConfig
from services.controller.feedback import WHEEL_STATE_MAX_AGE_S, Feedback
from services.controller.outputs import Outbox
from services.controller.run import Run
from services.controller.state_file import DEADMAN, ESTOP, IDLE, RUNNING, RunStore
from wmr.controllers import clamp_wheels
from wmr.tune import Tuning, load_tuning
from wmr.types import Pose
from wmr.types import WheelCommand as WheelCommandCore

log = logging.getLogger("wmr.controller")

WHEEL_STATE_WAIT_S = 0.3  #: after a (re)start, how long to wait for a first wheel state
ZERO_REASON = {IDLE: "stopped", ESTOP: "estop", DEADMAN: "deadman"}


@dataclass
class Ramp:
    """A linear blend from the measured wheel speeds to the law's command."""

    why: str  #: "start", "resume", "gains", "restart"
    start: tuple[float, float] | None = None  #: wheel speeds at the first ramped command
    t_start: float = 0.0  #: wall time of the first ramped command


class MachineState:
    """One controller's run state. ``started`` is the monotonic time the process began."""

    def __init__(
        self, cfg: ControllerConfig, tuning: Tuning | None = None, store: RunStore | None = None, started: float = 0.0
    ) -> None:
        self.cfg = cfg
        self.tuning = tuning if tuning is not None else load_tuning(cfg.tuned, cfg.r, cfg.b)
        self.store = store if store is not None else RunStore(None, "")
        self.estimator = cfg.estimator or self.tuning.estimator or "ekf"
        self.deadman_s = cfg.deadman_s or (DEADMAN_EKF_S if self.estimator == "ekf" else DEADMAN_POSE_S)
        self.fb = Feedback(
            self.estimator,
            self.tuning.estimator_params if self.estimator == "ekf" else {},
            cfg.r,
            cfg.b,
            deadman_s=self.deadman_s,
            pose_source=cfg.pose_source,
            max_pose_ahead_s=cfg.max_pose_ahead_s,
            wheel_speed_limit=cfg.wheel_speed_limit,
        )
        self.min_step_gap = 0.75 / cfg.control_hz  #: steps closer than this wait (jitter allowance)
        self.out = Outbox(self.min_step_gap)
        self.state = IDLE
        self.reason = "no run"
        self.deadman_cause = ""  #: "no pose", "marker lost", "no wheel feedback" or "step failed: ..."
        self.run: Run | None = None
        self.ramp: Ramp | None = None
        self.running_since = 0.0  #: wall time the current running period began
        self.started = started
        self.t_prev_step = math.nan  #: the time the previous step was for (its wheels start there)
        self.step_due = False  #: a StepSoon is out and its StepDue has not come yet
        self.last_step_mono = -math.inf  #: monotonic time of the newest control step
        self.next_idle = -math.inf  #: monotonic deadline of the next idle publish
        self.steps = 0
        self.step_errors = 0

    # --- inputs -----------------------------------------------------------------------------

    # --- control ----------------------------------------------------------------------------

    def step(self, t_used: float, pose: Pose, pose_stamp: float, t: float, mono: float) -> None:
        """One law step on ``pose``, the robot's pose at ``t_used`` (wall clock); ``pose_stamp``
        labels the command and status (the camera pose's stamp, or the estimate's time)."""
        run = self.run
        assert run is not None
        t_run = t_used - run.t0
        end = run.end()
        if end is not None and t_run >= end:
            self.finish(t, mono, end, pose_stamp)
            return
        prev, self.t_prev_step = self.t_prev_step, t_used
        self.last_step_mono = mono
        wheels = self.fb.wheel_mean(prev, t_used, mono)
        try:
            ref = run.trajectory.sample(t_run)
            if self.ramp is not None and wheels is None:
                run.controller.reset()  # feedback + feed-forward only while ramping (see the README)
            measured = WheelCommandCore(*wheels) if wheels is not None else None
            right, left = run.controller.step(t_run, pose, ref, measured)
        except Exception as exc:  # the core does not raise on finite input; never let it kill the loop
            self.step_errors += 1
            if self.step_errors <= 5 or self.step_errors % 1000 == 0:
                log.exception("control step failed (%d so far)", self.step_errors)
            self.enter_deadman(f"step failed: {type(exc).__name__}: {exc}", t, mono, pose_stamp=pose_stamp)
            return
        reason, ramp = "track", self.ramp
        if ramp is not None:
            if ramp.start is None:
                if not self.fb.wheels_fresh(mono) and mono - self.started < WHEEL_STATE_WAIT_S:
                    # Just (re)started: wait briefly for the wheels' speeds, so the ramp starts
                    # where the wheels are (the motor driver keeps its last set-point meanwhile).
                    return
                ramp.start, ramp.t_start = self.fb.measured(mono), t
            a = (t - ramp.t_start) / self.cfg.ramp_s if self.cfg.ramp_s > 0.0 else 1.0
            if a >= 1.0:
                self.ramp = None
                log.info("ramp (%s) done", ramp.why)
            else:
                r0, l0 = ramp.start
                right, left, reason = r0 + a * (right - r0), l0 + a * (left - l0), "ramp"
        right, left, _ = clamp_wheels(right, left, self.cfg.wheel_speed_limit)
        self.steps += 1
        st = run.controller.status
        self.out.command(right, left, pose_stamp, reason, t, mono)
        self.status(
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
            saturated=bool(st.saturated),
            mode=st.mode,
        )
        self.out.reference(t, t_run, ref, run.trajectory.name)

    def begin_ramp(self, why: str) -> None:
        self.ramp = Ramp(why) if self.cfg.ramp_s > 0.0 else None

    def finish(self, t: float, mono: float, end: float, pose_stamp: float) -> None:
        """The run reached its end (duration or the trajectory's last point): zero and idle."""
        log.info("run finished at t_run = %.1f s", end)
        self.run, self.ramp = None, None
        self.state, self.reason = IDLE, f"run finished at t_run = {end:.1f} s"
        self.zero(t, mono, "stopped", pose_stamp)
        self.store.save(self.state, self.run, t, {})

    def enter_deadman(self, cause: str, t: float, mono: float, pose_stamp: float = 0.0) -> None:
        changed = self.state != DEADMAN or self.deadman_cause != cause
        self.state, self.deadman_cause, self.ramp = DEADMAN, cause, None
        if changed:
            log.warning("deadman: %s; wheels to zero", self.deadman_text(t))
        self.zero(t, mono, "deadman", pose_stamp)

    def deadman_text(self, t: float) -> str:
        if self.deadman_cause == "no pose":
            since = max(self.fb.newest_valid_stamp, self.running_since)
            return f"no pose for {max(t - since, 0.0) * 1000:.0f} ms"
        return self.deadman_cause

    def resume(self, t: float, gap_s: float) -> None:
        assert self.run is not None
        log.info("poses are back (%s, %.0f ms without a usable pose); resuming", self.deadman_cause, gap_s * 1000)
        self.run.controller.reset()  # the observer must not integrate over the gap
        self.t_prev_step = math.nan
        self.state, self.deadman_cause, self.running_since = RUNNING, "", t
        self.begin_ramp("resume")

    def on_tick(self, t: float, mono: float) -> None:
        """Deadman check, and the idle-rate zero command and status while not running."""
        fb = self.fb
        if self.run is not None and self.state == DEADMAN:
            end = self.run.end()
            if end is not None and t - self.run.t0 >= end:  # no pose comes to end it in step()
                self.finish(t, mono, end, 0.0)
        if self.state == RUNNING:
            since = max(fb.newest_valid_stamp, self.running_since)
            lost = fb.newest_pose is not None and fb.newest_pose.marker_lost and fb.fused
            if t - since > self.deadman_s:
                self.enter_deadman("marker lost" if lost else "no pose", t, mono)
                self.next_idle = mono + 1.0 / self.cfg.idle_hz
            elif (
                fb.fused
                and not fb.wheels_fresh(mono)
                and mono - max(self.started, fb.wheels_arrival) > WHEEL_STATE_MAX_AGE_S
            ):
                self.enter_deadman("no wheel feedback", t, mono)
                self.next_idle = mono + 1.0 / self.cfg.idle_hz
        elif self.state == DEADMAN and self.deadman_cause == "no wheel feedback":
            if fb.wheels_fresh(mono) and fb.pose_usable(t):
                self.resume(t, 0.0)
        elif self.state == DEADMAN and self.deadman_cause == "marker lost":
            newest = fb.newest_pose.stamp if fb.newest_pose is not None else -math.inf
            if t - newest > self.deadman_s:
                self.deadman_cause = "no pose"
        if self.state != RUNNING and mono >= self.next_idle:
            self.next_idle = max(self.next_idle + 1.0 / self.cfg.idle_hz, mono)
            self.zero(t, mono, ZERO_REASON[self.state])

    # --- outputs ----------------------------------------------------------------------------

    def zero(self, t: float, mono: float, reason: str, pose_stamp: float = 0.0) -> None:
        """A zero command (``reason``: stopped, estop, deadman) and a status."""
        self.out.command(0.0, 0.0, pose_stamp, reason, t, mono)
        self.status(t, t_run=t - self.run.t0 if self.run is not None else 0.0, pose_stamp=pose_stamp)

    def status(self, t: float, *, reason: str | None = None, pose: Pose | None = None, **law: object) -> None:
        run = self.run
        if reason is None:
            reason = self.deadman_text(t) if self.state == DEADMAN else self.reason
        fields = {
            "state": self.state,
            "reason": reason,
            "controller": run.controller.name if run else "",
            "trajectory": run.trajectory.name if run else "",
            "run_id": run.run_id if run else "",
            "origin": run.origin if run else "",
            **self.fb.status_fields(t),
        }
        self.out.status(t, fields, pose, **law)

    # --- persistence ------------------------------------------------------------------------

    def persist(self, t: float, detail: dict[str, Any]) -> dict[str, Any]:
        """Save the state and run; ``detail`` with ``state_file`` (and ``warning`` if it failed)."""
        return self.store.save(self.state, self.run, t, detail)


__all__ = ["WHEEL_STATE_WAIT_S", "ZERO_REASON", "MachineState", "Ramp"]

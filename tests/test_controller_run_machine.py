"""The controller's run state machine without zenoh: events and times in, actions out.

Each test drives :class:`services.controller.run_machine.RunMachine` with ``handle(event, t)``
on a made-up clock (wall and monotonic time the same) and checks the commands, statuses and
replies it returns. No router, no event loop, no sleeping.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from services.controller.config import ControllerConfig
from services.controller.outputs import Publish, Reject, Reply, StepSoon
from services.controller.run_machine import (
    Clear,
    EStop,
    Gains,
    PoseIn,
    Restore,
    RunMachine,
    Shutdown,
    Start,
    StepDue,
    Stop,
    Tick,
    WheelsIn,
)
from services.controller.state_file import RunStore, read_state
from wmr.messages import (
    CommandReply,
    ControllerStatusMsg,
    PoseMsg,
    Reference,
    SetGains,
    StartRequest,
    StopRequest,
    WheelCommandMsg,
    WheelState,
)
from wmr.trajectories import make_trajectory

T0 = 1000.0  #: the made-up wall clock at the start of each test, s
CIRCLE = {"radius": 1.0, "omega": 0.3}


def machine(store: RunStore | None = None, started: float = T0 - 10.0, **cfg: Any) -> RunMachine:
    """A pose-driven machine (no estimator) with the core's default gains, 0.2 s deadman, 0.5 s ramp."""
    settings: dict[str, Any] = {
        "deadman_s": 0.2,
        "ramp_s": 0.5,
        "idle_hz": 10.0,
        "control_hz": 100.0,
        "tuned": None,
        "estimator": "none",
        "pose_source": "test",
        **cfg,
    }
    return RunMachine(ControllerConfig(**settings), store=store, started=started)


def cmds(actions: list[Any]) -> list[WheelCommandMsg]:
    return [a.msg for a in actions if isinstance(a, Publish) and a.key == "wheels/cmd"]


def statuses(actions: list[Any]) -> list[ControllerStatusMsg]:
    return [a.msg for a in actions if isinstance(a, Publish) and a.key == "controller/status"]


def reply(actions: list[Any]) -> CommandReply:
    (r,) = [a.reply for a in actions if isinstance(a, Reply)]
    return r


class Camera:
    """Poses of a robot standing at the circle's start, one per call, sequence numbers rising."""

    def __init__(self) -> None:
        ref = make_trajectory("circle", **CIRCLE).sample(0.0)
        self.x, self.y, self.theta = ref.x, ref.y, math.atan2(ref.vy, ref.vx)
        self.seq = 0

    def __call__(self, stamp: float, lost: bool = False) -> PoseIn:
        self.seq += 1
        return PoseIn(
            PoseMsg(stamp=stamp, seq=self.seq, x=self.x, y=self.y, theta=self.theta, marker_lost=lost, source="test")
        )


def wheels(stamp: float, right: float, left: float) -> WheelsIn:
    return WheelsIn(WheelState(stamp=stamp, right=right, left=left))


def start(m: RunMachine, t: float = T0, **req: Any) -> CommandReply:
    r = reply(m.handle(Start(StartRequest(trajectory="circle", trajectory_params=CIRCLE, **req)), t))
    assert r.ok, r.error
    return r


def test_start_ramps_from_the_measured_wheels_to_the_law_then_tracks() -> None:
    m, cam = machine(), Camera()
    assert m.state == "idle" and m.deadman_s == 0.2
    detail = start(m).detail
    assert (detail["t0"], detail["state"], detail["ramp_s"]) == (T0, "running", 0.5)
    assert m.handle(wheels(T0 + 0.01, 2.0, 1.5), T0 + 0.01) == []
    first = m.handle(cam(T0 + 0.02), T0 + 0.03)
    (c,) = cmds(first)
    # The ramp's first command is what the wheels are doing: no jump.
    assert (c.reason, c.right, c.left, c.pose_stamp) == ("ramp", 2.0, 1.5, T0 + 0.02)
    (s,) = statuses(first)
    assert (s.state, s.reason, s.controller, s.trajectory) == ("running", "ramp (start)", "dob", "circle")
    assert s.t_run == pytest.approx(0.02)
    (ref,) = [a.msg for a in first if isinstance(a, Publish) and a.key == "reference"]
    assert isinstance(ref, Reference) and ref.t_run == pytest.approx(0.02)
    reasons = [cmds(m.handle(cam(T0 + 0.02 + 0.05 * i), T0 + 0.03 + 0.05 * i))[0].reason for i in range(1, 13)]
    # 0.5 s after the first ramped command (at T0 + 0.03) the law's own command goes out.
    assert reasons == ["ramp"] * 9 + ["track"] * 3
    assert m.ramp is None and m.steps == 13


def test_without_a_ramp_the_first_command_is_the_laws() -> None:
    m, cam = machine(ramp_s=0.0), Camera()
    start(m)
    (c,) = cmds(m.handle(cam(T0 + 0.02), T0 + 0.03))
    assert c.reason == "track" and math.hypot(c.right, c.left) > 0.1


def test_just_after_a_restart_the_first_command_waits_for_a_wheel_state() -> None:
    m, cam = machine(started=T0), Camera()
    start(m)
    assert cmds(m.handle(cam(T0 + 0.1), T0 + 0.11)) == []  # 0.11 s < 0.3 s after start, no wheels yet
    (c,) = cmds(m.handle(cam(T0 + 0.35), T0 + 0.36))
    assert (c.reason, c.right, c.left) == ("ramp", 0.0, 0.0)  # no measurement: from rest


def test_stop_sends_zero_and_a_stop_for_another_run_changes_nothing() -> None:
    m, cam = machine(), Camera()
    start(m, run_id="r1", origin="script")
    wrong = m.handle(Stop(StopRequest(run_id="r0")), T0 + 0.5)
    assert not reply(wrong).ok and "not the active run" in reply(wrong).error and cmds(wrong) == []
    assert m.state == "running"
    out = m.handle(Stop(StopRequest(run_id="r1")), T0 + 0.6)
    assert reply(out).ok and reply(out).detail["state"] == "idle"
    (c,) = cmds(out)
    assert (c.reason, c.right, c.left) == ("stopped", 0.0, 0.0)
    assert statuses(out)[0].reason == "stopped by controller/stop"
    assert m.run is None and cmds(m.handle(cam(T0 + 0.7), T0 + 0.71)) == []  # poses no longer steer


def test_a_start_during_a_run_is_refused_unless_it_replaces() -> None:
    m = machine()
    start(m, run_id="a", origin="dashboard")
    refused = reply(m.handle(Start(StartRequest(run_id="b")), T0 + 1.5))
    assert not refused.ok and "t_run = 1.5 s" in refused.error and refused.detail["run_id"] == "a"
    check = reply(m.handle(Start(StartRequest(run_id="b", replace=True, check=True)), T0 + 2.0))
    assert check.ok and check.detail["replaces"] == {"run_id": "a", "origin": "dashboard"} and m.run.run_id == "a"
    replaced = start(m, T0 + 2.5, run_id="b", replace=True)
    assert replaced.detail["replaced"] == {"run_id": "a", "origin": "dashboard"} and replaced.detail["t0"] == T0 + 2.5


def test_deadman_after_deadman_s_without_a_pose_then_resume_with_a_ramp() -> None:
    m, cam = machine(), Camera()
    start(m)
    m.handle(wheels(T0, 0.0, 0.0), T0)
    m.handle(cam(T0 + 0.10), T0 + 0.11)
    assert cmds(m.handle(Tick(), T0 + 0.29)) == [] and m.state == "running"  # 0.19 s without a pose
    out = m.handle(Tick(), T0 + 0.31)  # 0.21 s > 0.2 s
    (c,) = cmds(out)
    assert (m.state, c.reason, c.right, c.left) == ("deadman", "deadman", 0.0, 0.0)
    assert statuses(out)[0].reason == "no pose for 210 ms"
    # Zeros repeat at idle_hz (10 Hz) while no pose comes, not faster.
    repeats = [len(cmds(m.handle(Tick(), T0 + 0.31 + 0.02 * i))) for i in range(1, 11)]
    assert sum(repeats) == 2
    m.handle(wheels(T0 + 0.5, 1.0, 1.2), T0 + 0.5)
    out = m.handle(cam(T0 + 0.55), T0 + 0.56)
    (c,) = cmds(out)
    assert (m.state, c.reason, c.right, c.left) == ("running", "ramp", 1.0, 1.2)
    assert statuses(out)[0].reason == "ramp (resume)"


def test_marker_lost_is_deadman_at_once() -> None:
    m, cam = machine(), Camera()
    start(m)
    m.handle(cam(T0 + 0.05), T0 + 0.06)
    out = m.handle(cam(T0 + 0.10, lost=True), T0 + 0.11)
    (c,) = cmds(out)
    assert (m.state, c.reason, c.pose_stamp, statuses(out)[0].reason) == (
        "deadman",
        "deadman",
        T0 + 0.10,
        "marker lost",
    )


def test_estop_latches_until_clear() -> None:
    m, cam = machine(idle_hz=8.0), Camera()
    start(m)
    out = m.handle(EStop(StopRequest(run_id="whatever")), T0 + 1.0)
    assert reply(out).ok and [(c.reason, c.right, c.left) for c in cmds(out)] == [("estop", 0.0, 0.0)]
    assert m.state == "estop" and m.run is None
    refused = reply(m.handle(Start(StartRequest()), T0 + 1.1))
    assert not refused.ok and "controller/clear" in refused.error
    assert cmds(m.handle(cam(T0 + 1.2), T0 + 1.21)) == []
    assert reply(m.handle(Stop(StopRequest()), T0 + 1.3)).detail["state"] == "estop"  # a stop does not clear it
    # Zeros go out at idle_hz on their own schedule (8 Hz here; ticks at 32 Hz, times exact in
    # binary): the first tick starts it, and the next one catches up with it.
    sent = [i for i in range(32) for c in cmds(m.handle(Tick(), T0 + 1.5 + i / 32)) if c.reason == "estop"]
    assert sent == [0, 1, 4, 8, 12, 16, 20, 24, 28]
    cleared = m.handle(Clear(), T0 + 2.0)
    assert reply(cleared).ok and m.state == "idle" and cmds(cleared)[0].reason == "stopped"
    again = reply(m.handle(Clear(), T0 + 2.1))
    assert again.ok and again.detail["note"] == "no emergency stop was active"
    start(m, T0 + 2.2)


def test_a_run_with_a_duration_ends_by_itself() -> None:
    m, cam = machine(), Camera()
    start(m, duration_s=1.0)
    m.handle(wheels(T0, 0.0, 0.0), T0)
    assert cmds(m.handle(cam(T0 + 0.95), T0 + 0.96))[0].reason == "ramp"
    out = m.handle(cam(T0 + 1.05), T0 + 1.06)
    (c,) = cmds(out)
    assert (c.reason, c.right, c.left, m.state) == ("stopped", 0.0, 0.0, "idle")
    assert statuses(out)[0].reason == "run finished at t_run = 1.0 s"


def test_a_run_in_deadman_ends_at_its_duration_too() -> None:
    m = machine()
    start(m, duration_s=1.0)
    m.handle(Tick(), T0 + 0.5)
    assert m.state == "deadman"
    m.handle(Tick(), T0 + 1.01)
    assert m.state == "idle" and m.reason == "run finished at t_run = 1.0 s"


def test_gains_change_rebuilds_the_law_and_ramps() -> None:
    m, cam = machine(ramp_s=0.0), Camera()
    assert not reply(m.handle(Gains(SetGains(params={"kx": 3.0})), T0)).ok  # no run
    start(m, controller="kanayama")
    bad = reply(m.handle(Gains(SetGains(params={"kx": -1.0})), T0 + 0.1))
    assert not bad.ok and "kx" in bad.error
    m2 = machine(ramp_s=0.5)
    start(m2, controller="kanayama")
    m2.handle(cam(T0 + 0.05), T0 + 0.06)
    m2.ramp = None
    ok = reply(m2.handle(Gains(SetGains(params={"kx": 3.0})), T0 + 0.1))
    assert ok.ok and ok.detail["controller"]["kx"] == 3.0 and ok.detail["changed"] == ["kx"]
    assert m2.ramp is not None and m2.ramp.why == "gains"
    # No parameters: a read of the running run (trajectory, law, t0), and nothing changes.
    m2.ramp = None
    read = reply(m2.handle(Gains(SetGains(params={})), T0 + 0.2))
    assert read.ok and read.detail["changed"] == [] and m2.ramp is None
    assert read.detail["trajectory"]["name"] == "circle" and read.detail["controller"]["kx"] == 3.0
    assert read.detail["t0"] == m2.run.t0 and read.detail["run_id"] == m2.run.run_id  # type: ignore[union-attr]


def test_poses_from_another_source_or_not_newer_are_refused() -> None:
    m, cam = machine(), Camera()
    start(m)
    other = PoseMsg(stamp=T0 + 0.1, seq=1, x=cam.x, y=cam.y, source="someone")
    assert cmds(m.handle(PoseIn(other), T0 + 0.11)) == [] and m.fb.refused == {"source": 1}
    m.handle(cam(T0 + 0.2), T0 + 0.21)
    late = m.handle(PoseIn(PoseMsg(stamp=T0 + 0.15, seq=99, x=cam.x, y=cam.y, source="test")), T0 + 0.22)
    assert [a.reason for a in late if isinstance(a, Reject)] == [f"pose stamp {T0 + 0.15} not newer than {T0 + 0.2}"]


def test_the_estimators_loop_steps_once_per_control_period() -> None:
    m, cam = machine(estimator="ekf", deadman_s=None), Camera()
    assert m.deadman_s == 1.0
    start(m)
    assert m.handle(wheels(T0 + 0.01, 0.0, 0.0), T0 + 0.01) == [StepSoon(0.0)]
    assert m.handle(wheels(T0 + 0.02, 0.0, 0.0), T0 + 0.02) == []  # one step is already due
    m.handle(cam(T0 + 0.015), T0 + 0.021)
    (c,) = cmds(m.handle(StepDue(), T0 + 0.022))
    assert c.reason == "ramp" and c.pose_stamp == T0 + 0.022
    m.handle(wheels(T0 + 0.025, 0.0, 0.0), T0 + 0.025)
    (later,) = m.handle(StepDue(), T0 + 0.025)  # 3 ms after the step: wait for the rest of 7.5 ms
    assert isinstance(later, StepSoon) and later.delay_s == pytest.approx(0.0045)


def test_the_estimators_loop_stops_without_wheel_feedback() -> None:
    m, cam = machine(estimator="ekf", deadman_s=None), Camera()
    start(m)
    m.handle(wheels(T0 + 0.01, 0.0, 0.0), T0 + 0.01)
    m.handle(cam(T0 + 0.015), T0 + 0.02)
    m.handle(Tick(), T0 + 0.4)
    assert m.state == "running"
    out = m.handle(Tick(), T0 + 0.52)  # the newest wheel state is 0.51 s old
    assert m.state == "deadman" and statuses(out)[0].reason == "no wheel feedback"


def test_a_persisted_run_resumes_after_a_crash_and_an_estop_survives(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    m = machine(RunStore(path, "r1", "stack-a"))
    start(m, run_id="r1")
    assert read_state(path)["state"] == "running"
    # A crash: no Shutdown. The next process of the same stack takes the run over, same t0.
    m2 = machine(RunStore(path, "r1", "stack-a"))
    assert m2.handle(Restore(), T0 + 5.0) == []
    assert (m2.state, m2.run.t0, m2.run.run_id, m2.ramp.why) == ("running", T0, "r1", "restart")
    assert machine(RunStore(path, "r1", "stack-b")).state == "idle"
    other = machine(RunStore(path, "r1", "stack-b"))
    other.handle(Restore(), T0 + 5.0)
    assert other.state == "idle"  # another stack's run is not resumed ...
    forced = machine(RunStore(path, "r1", "stack-b"), resume=True)
    forced.handle(Restore(), T0 + 5.0)
    assert forced.state == "running"  # ... unless asked
    # A clean exit zeroes the wheels and marks the file: the run does not come back by itself.
    (c,) = cmds(m2.handle(Shutdown(), T0 + 6.0))
    assert (c.reason, c.right, c.left) == ("stopped", 0.0, 0.0) and read_state(path)["clean_stop"] is True
    again = machine(RunStore(path, "r1", "stack-a"))
    again.handle(Restore(), T0 + 7.0)
    assert again.state == "idle"
    m.handle(EStop(StopRequest()), T0 + 8.0)
    latched = machine(RunStore(path, "r1", "stack-a"))
    latched.handle(Restore(), T0 + 9.0)
    assert latched.state == "estop" and not reply(latched.handle(Start(StartRequest()), T0 + 9.1)).ok


def test_the_machine_imports_no_zenoh() -> None:
    code = (
        "import sys, services.controller.run_machine, services.controller.config; "
        "assert 'zenoh' not in sys.modules, 'zenoh imported'"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr

"""The stack as processes: real `wmr simulator` / `wmr controller` / `wmr up` subprocesses on a
loopback zenoh router, killed the way real processes die."""

from __future__ import annotations

import itertools
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import Tap, free_port, service_alive, spawn_wmr, stop_process, wait_until

from services.common.client import query_sync
from services.common.node import ZenohSettings, zenoh_config
from wmr import keys
from wmr.messages import ControllerStatusMsg, Empty, StartRequest, WheelCommandMsg, WheelState

ROBOT = "stack"
# Wall-clock sensitive: `make test` runs these alone, after the parallel part.
pytestmark = pytest.mark.realtime


def spawn(*args: str, log: Path) -> subprocess.Popen[bytes]:
    return spawn_wmr(list(args), log)


def tap_of(session: zenoh.Session) -> Tap:
    kinds = {"wheels/state": WheelState, "wheels/cmd": WheelCommandMsg, "controller/status": ControllerStatusMsg}
    return Tap(session, ROBOT, kinds, time.monotonic)


@pytest.fixture
def stack(zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path) -> Iterator[dict[str, Any]]:
    procs: dict[str, subprocess.Popen[bytes]] = {}
    state_file = tmp_path / "controller.json"

    def start(name: str) -> subprocess.Popen[bytes]:
        extra = (
            ["--state-file", str(state_file), "--pose-source", "sim-camera"]
            if name == "controller"
            else ["--disturbance", "realistic"]
        )
        procs[name] = spawn(name, "--robot", ROBOT, "--connect", zenoh_router, *extra, log=tmp_path / f"{name}.log")
        wait_until(lambda: service_alive(zenoh_client, ROBOT, name), 20, f"{name} alive")
        return procs[name]

    start("simulator")
    start("controller")
    try:
        yield {"start": start, "procs": procs, "endpoint": zenoh_router, "session": zenoh_client, "dir": tmp_path}
    finally:
        for p in procs.values():
            stop_process(p)


def start_run(session: zenoh.Session) -> float:
    reply = query_sync(session, keys.key(ROBOT, "controller/start"), StartRequest(trajectory="circle"), timeout=5)
    assert reply.ok, reply.error
    return float(reply.detail["t0"])


def test_kill_controller_zeroes_wheels_and_restart_resumes_without_jump(stack: dict[str, Any]) -> None:
    session = stack["session"]
    tap = tap_of(session)
    t0 = start_run(session)
    time.sleep(3.0)
    running = tap.messages("wheels/cmd", time.monotonic() - 0.5)
    assert running and all(c.reason in ("track", "ramp") for c in running)
    assert any(abs(c.right) > 0.5 for c in running), "the robot should be driving"

    killed = time.monotonic()
    stack["procs"]["controller"].send_signal(signal.SIGKILL)
    stack["procs"]["controller"].wait()

    def zeroed() -> bool:
        return any(
            s.setpoint_right == 0.0 and s.setpoint_left == 0.0 and s.command_source == "timeout"
            for s in tap.messages("wheels/state", killed)
        )

    wait_until(zeroed, 2.0, "wheels zeroed after kill -9")
    first_zero = min(
        ta
        for (ta, s) in tap.items["wheels/state"]
        if ta >= killed and s.setpoint_right == 0.0 and s.command_source == "timeout"
    )
    assert first_zero - killed < 0.3, f"wheels zeroed {1000 * (first_zero - killed):.0f} ms after kill -9"

    status = subprocess.run(
        [sys.executable, "-m", "cli", "status", "--robot", ROBOT, "--connect", stack["endpoint"]],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert status.returncode == 1
    assert "controller" in status.stdout and "MISSING" in status.stdout
    assert "timeout" in status.stdout  # the wheels' command source

    # Restart: the same run resumes (same t0), and the command starts from the wheels' speeds.
    time.sleep(1.0)
    restarted = time.monotonic()
    stack["start"]("controller")
    wait_until(lambda: len(tap.messages("wheels/cmd", restarted)) > 40, 10, "commands after restart")
    after = [c for c in tap.messages("wheels/cmd", restarted) if c.reason in ("track", "ramp")]
    assert after, "tracking should resume"
    st = [s for s in tap.messages("controller/status", restarted) if s.state == "running"]
    assert st and abs((st[-1].pose_stamp - st[-1].t_run) - t0) < 1e-3, "resumed with the same t0"
    wheels = tap.messages("wheels/state", restarted - 0.2)
    assert wheels
    measured = max(abs(wheels[0].right), abs(wheels[0].left))
    assert max(abs(after[0].right), abs(after[0].left)) < measured + 0.3, "first command must start near the wheels"
    # The ramp removes the restart's discontinuity (5-10 rad/s in one step without it); what
    # remains is the observer's first steps on a robot that fell ~0.25 m behind while it stood:
    # < 2.5 rad/s per camera period. The ramp follows the wall clock, so after a stall of a
    # loaded machine one step covers several periods: steps count per period of time passed.
    period = statistics.median(b.stamp - a.stamp for a, b in itertools.pairwise(after))
    steps = [
        max(abs(b.right - a.right), abs(b.left - a.left)) * period / max(b.stamp - a.stamp, period)
        for a, b in itertools.pairwise(after)
    ]
    assert max(steps) < 2.5, f"command jumped by {max(steps):.2f} rad/s per period after the restart"


def test_kill_simulator_trips_the_deadman(stack: dict[str, Any]) -> None:
    session = stack["session"]
    tap = tap_of(session)
    start_run(session)
    time.sleep(1.5)
    killed = time.monotonic()
    stack["procs"]["simulator"].send_signal(signal.SIGKILL)
    stack["procs"]["simulator"].wait()

    def deadman() -> bool:
        return any(
            c.reason == "deadman" and c.right == 0.0 and c.left == 0.0 for c in tap.messages("wheels/cmd", killed)
        )

    wait_until(deadman, 2.0, "deadman zero command")
    first = min(ta for (ta, c) in tap.since("wheels/cmd", killed) if c.reason == "deadman")
    # The simulator was both the wheels and the camera: the estimator has nothing to carry the
    # pose on, and the deadman zeroes the wheels 0.5 s after the last wheel state (the MCU's and
    # the simulator's own command timeouts stop the motors at 0.25 s meanwhile).
    assert first - killed < 0.5 + 0.15, f"deadman after {1000 * (first - killed):.0f} ms"
    wait_until(
        lambda: any(
            s.state == "deadman" and s.reason == "no wheel feedback" for s in tap.messages("controller/status", killed)
        ),
        2.0,
        "status saying deadman: no wheel feedback",
    )


def test_wmr_up_starts_supervises_and_stops(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(
        [sys.executable, "-m", "cli", "up", "--robot", ROBOT, "--listen", endpoint, "--no-status",
         "--services", "simulator,motor-bridge,controller",
         "--log-dir", str(tmp_path / "logs")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    session = None
    try:
        time.sleep(1.0)
        session = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
        wait_until(
            lambda: service_alive(session, ROBOT, "simulator") and service_alive(session, ROBOT, "controller"),
            30,
            "stack alive",
        )
        ok = subprocess.run(
            [sys.executable, "-m", "cli", "status", "--robot", ROBOT, "--connect", endpoint,
             "--expect", "simulator,motor-bridge,controller"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert ok.returncode == 0, ok.stdout + ok.stderr

        # A crashed service is restarted.
        assert (tmp_path / "logs" / "controller.log").read_text().count("starting: ") == 1
        victims = subprocess.run(
            ["pgrep", "-f", "--", f"-m cli controller --robot {ROBOT}"], capture_output=True, text=True
        )
        for p in victims.stdout.split():
            os.kill(int(p), signal.SIGKILL)
        wait_until(lambda: not service_alive(session, ROBOT, "controller"), 5, "controller gone")
        wait_until(lambda: service_alive(session, ROBOT, "controller"), 15, "controller restarted")
        assert (tmp_path / "logs" / "controller.log").read_text().count("starting: ") == 2
    finally:
        if session is not None:
            session.close()
        up.send_signal(signal.SIGINT)
        out, _ = up.communicate(timeout=20)
    assert up.returncode == 0, out
    assert "stopped" in out
    left = subprocess.run(
        ["pgrep", "-f", "--", f"--robot {ROBOT} --connect {endpoint}"], capture_output=True, text=True
    )
    assert left.returncode == 1 and left.stdout.strip() == "", "children must be gone after Ctrl-C"


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGKILL], ids=["terminal-closed", "kill-9"])
def test_wmr_up_killed_or_hung_up_leaves_no_service_behind(tmp_path: Path, sig: signal.Signals) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(
        [sys.executable, "-m", "cli", "up", "--robot", ROBOT, "--listen", endpoint, "--no-status",
         "--services", "simulator,controller", "--log-dir", str(tmp_path / "logs")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    children = lambda: subprocess.run(  # noqa: E731
        ["pgrep", "-f", "--", f"--robot {ROBOT} --connect {endpoint}"], capture_output=True, text=True
    ).stdout.split()
    try:
        wait_until(lambda: len(children()) == 2, 30, "simulator and controller started")
        up.send_signal(sig)
        up.communicate(timeout=20)
        wait_until(lambda: not children(), 10, "the services gone with their launcher")
    finally:
        up.kill()
        up.communicate()
        for pid in children():
            os.kill(int(pid), signal.SIGKILL)
    if sig == signal.SIGHUP:
        assert up.returncode == 0  # a clean stop, as on Ctrl-C


def test_live_experiment_writes_the_offline_files_plus_the_recording(stack: dict[str, Any]) -> None:
    from services.common.recording import read_mcap

    out = stack["dir"] / "live"
    done = subprocess.run(
        [sys.executable, "-m", "cli", "experiment", "--live", "--robot", ROBOT, "--connect", stack["endpoint"],
         "--trajectory", "circle", "--disturbance", "realistic", "--duration", "8", "--settle", "5",
         "--control-hz", "30", "--out", str(out), "-q", "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert {p.name for p in out.iterdir()} == {
        "config.json",
        "metrics.json",
        "timeseries.csv",
        "report.png",
        "run.mcap",
    }
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    assert json.loads(done.stdout) == metrics  # --json prints what metrics.json holds, as offline
    assert metrics["finite"] is True
    assert 25 < metrics["pose_rate_hz"] < 35
    # Converged from 14 cm within 5 s. The estimator's shipped settings are fitted to a noisy,
    # late camera, so on the simulator's perfect poses it learns the slip of the first seconds
    # (the robot accelerating from rest) over several seconds: 5.3 mm from 5 to 8 s here, about
    # 1 mm once settled (60 s and on; the README's live figures).
    assert metrics["steady_rms_error_m"] < 0.008
    rows = (out / "timeseries.csv").read_text().splitlines()
    assert len(rows) > 30 * 6  # one row per controller step
    topics = {topic for topic, _, _ in read_mcap(out / "run.mcap")}
    for suffix in ("pose", "wheels/cmd", "wheels/state", "controller/status", "sim/truth"):
        assert keys.key(ROBOT, suffix) in topics


def test_live_campaign_interrupted_keeps_the_recording_and_resumes(stack: dict[str, Any]) -> None:
    import json

    base = stack["dir"]
    (base / "c.toml").write_text(
        '[defaults]\nduration = 4.0\nsettle_s = 2.0\ncontrol_hz = 30.0\ndisturbance = "realistic"\n'
        '[matrix]\ncontroller = ["dob", "nodob"]\n'
    )
    cmd = [sys.executable, "-m", "cli", "campaign", "run", "c.toml", "--out", "out", "--live", "--robot", ROBOT,
           "--connect", stack["endpoint"], "--no-report", "-q"]  # fmt: skip
    out = base / "out"
    proc = subprocess.Popen(cmd, cwd=base, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        partial = lambda: [p for p in out.glob(".nodob.partial-*") if (p / "run.mcap").exists()]  # noqa: E731
        wait_until(lambda: (out / "dob" / "metrics.json").exists() and bool(partial()), 40, "second run recording")
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == 130, err
    first = (out / "dob" / "metrics.json").read_bytes()
    assert json.loads(first)["interrupted"] is False
    stopped = json.loads((out / "nodob" / "metrics.json").read_text())
    assert stopped["interrupted"] is True and (out / "nodob" / "run.mcap").stat().st_size > 0  # what was recorded
    assert json.loads((out / "summary.json").read_text())["finished_runs"] == 1

    again = subprocess.run(cmd, cwd=base, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0, again.stderr
    assert "resuming: 1 of 2 runs" in again.stderr and "nodob.previous-1" in again.stderr
    assert (out / "dob" / "metrics.json").read_bytes() == first  # not run again
    assert json.loads((out / "nodob.previous-1" / "metrics.json").read_text())["interrupted"] is True
    redone = json.loads((out / "nodob" / "metrics.json").read_text())
    assert redone["interrupted"] is False and redone["finite"] is True
    assert json.loads((out / "nodob" / "config.json").read_text())["live"]["robot"] == ROBOT
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["finished_runs"], summary["interrupted"]) == (2, False)
    assert [r["name"] for r in summary["runs"]] == ["dob", "nodob"]


def test_live_experiment_without_a_stack_fails_cleanly(zenoh_router: str, tmp_path: Path) -> None:
    out = tmp_path / "live"
    done = subprocess.run(
        [sys.executable, "-m", "cli", "experiment", "--live", "--robot", "nobody", "--connect", zenoh_router,
         "--duration", "5", "--out", str(out)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert "no controller alive" in done.stderr and "wmr up" in done.stderr
    assert not out.exists()


def test_a_live_experiment_does_not_take_over_a_run_that_is_going(stack: dict[str, Any]) -> None:
    session, out = stack["session"], stack["dir"] / "second"
    assert query_sync(session, keys.key(ROBOT, "controller/start"), StartRequest(trajectory="eight"), timeout=5).ok
    tap = tap_of(session)
    started = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "cli", "experiment", "--live", "--robot", ROBOT, "--connect", stack["endpoint"],
         "--duration", "5", "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert "already in a run (run '" in done.stderr and "eight with dob" in done.stderr and "--replace" in done.stderr
    assert not out.exists()
    # The run that was going goes on, untouched (no reset, no restart): its t_run keeps growing.
    tap.wait("controller/status", lambda s: s.t_run > 1.5, started, 10, "the first run going on")
    runs = [m for _, m in tap.since("controller/status", started)]
    assert all(m.state == "running" and m.trajectory == "eight" for m in runs)
    assert all(b.t_run >= a.t_run for a, b in itertools.pairwise(runs))
    assert query_sync(session, keys.key(ROBOT, "controller/stop"), Empty(), timeout=5).ok


def test_unknown_commands_are_refused_by_name(stack: dict[str, Any]) -> None:
    from wmr.messages import Empty

    session = stack["session"]
    for key, known in ((keys.key(ROBOT, "controller/start"), None), (f"wmr/{ROBOT}/controller/fly", "controller/start"),
                       (f"wmr/{ROBOT}/sim/teleport", "sim/reset")):  # fmt: skip
        reply = query_sync(session, key, StartRequest() if known is None else Empty(), timeout=3)
        if known is None:
            assert reply.ok, reply.error  # a real command still gets exactly its own answer
        else:
            assert not reply.ok
            assert "unknown command" in reply.error and known in reply.error


def test_run_events_count_deadman_trips_and_see_a_replaced_run() -> None:
    from services.common.live_run import run_events

    def st(stamp: float, state: str, t_run: float) -> ControllerStatusMsg:
        return ControllerStatusMsg(stamp=stamp, state=state, t_run=t_run)

    ours = [st(9.0, "idle", 0.0), st(10.0, "running", 0.0), st(11.0, "running", 1.0), st(11.3, "deadman", 1.3),
            st(11.5, "running", 1.5), st(12.0, "deadman", 2.0), st(12.1, "deadman", 2.1),
            st(13.0, "running", 3.0)]  # fmt: skip
    assert run_events(ours, t0=10.0) == (2, None)
    taken = [*ours, st(13.5, "running", 0.2), st(14.0, "running", 0.7)]  # somebody else's start at 13.4
    assert run_events(taken, t0=10.0) == (2, 3.0)

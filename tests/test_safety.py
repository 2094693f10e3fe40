"""Safety on the wire, measured on the stack as processes: forged poses, a pose flood down to
the serial link, and services killed with SIGKILL during a live run.

The stack here is a router process of its own (so that it can be killed), the simulator with
its emulated MCU on a pty, the motor bridge on that pty, and the controller, which takes the
simulator's own poses (``--pose-source sim-camera``). Each test prints the figure it measures
(``pytest -s`` shows them); the README quotes them.
"""

from __future__ import annotations

import json
import math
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
from wmr.messages import (
    BridgeHealth,
    ControllerStatusMsg,
    PoseMsg,
    ResetPose,
    SimTruth,
    StartRequest,
    StopRequest,
    WheelCommandMsg,
    decode,
    encode,
)

ROBOT = "safe"
RADIUS = 1.0  #: the circle the runs track (the default circle, centred on the origin), m
pytestmark = pytest.mark.realtime


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[dict[str, Any]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pty = tmp_path / "mcu-pty"
    common = ["--robot", ROBOT, "--connect", endpoint]
    argv = {
        "router": ["router", "--listen", endpoint],
        "simulator": ["simulator", *common, "--serial", "--pty-link", str(pty), "--disturbance", "realistic"],
        "motor-bridge": ["motor-bridge", *common, "--port", str(pty)],
        "controller": [
            "controller", *common, "--state-file", str(tmp_path / "controller.json"), "--pose-source", "sim-camera",
        ],
    }  # fmt: skip
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(name: str) -> subprocess.Popen[bytes]:
        procs[name] = spawn_wmr(argv[name], tmp_path / f"{name}.log")
        return procs[name]

    start("router")
    session: zenoh.Session | None = None
    try:
        deadline = time.monotonic() + 30
        while session is None:  # the router process takes a moment to listen (longer on a busy machine)
            try:
                session = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
            except zenoh.ZError:
                if time.monotonic() > deadline or procs["router"].poll() is not None:
                    raise
                time.sleep(0.2)
        for name in ("simulator", "motor-bridge", "controller"):
            start(name)
            wait_until(lambda n=name: service_alive(session, ROBOT, n), 30, f"{name} alive")
        yield {"endpoint": endpoint, "session": session, "procs": procs, "start": start, "dir": tmp_path}
    finally:
        for name in ("controller", "motor-bridge", "simulator"):
            if name in procs:
                stop_process(procs[name])
        if session is not None:
            session.close()
        stop_process(procs["router"])


def tap(session: zenoh.Session) -> Tap:
    kinds = {
        "controller/status": ControllerStatusMsg,
        "wheels/cmd": WheelCommandMsg,
        "sim/truth": SimTruth,
        "bridge/health": BridgeHealth,
        "pose": PoseMsg,
    }
    return Tap(session, ROBOT, kinds, time.monotonic)


def start_circle(session: zenoh.Session) -> dict[str, Any]:
    """Put the simulated robot at the circle's start (as a live run would) and start it."""
    reset = ResetPose(x=1.1, y=-0.1, theta=math.pi / 2)
    assert query_sync(session, keys.key(ROBOT, "sim/reset"), reset, timeout=5).ok
    reply = query_sync(session, keys.key(ROBOT, "controller/start"), StartRequest(trajectory="circle"), timeout=5)
    assert reply.ok, reply.error
    return reply.detail


def off_path(t: SimTruth) -> float:
    """Distance of the true axle midpoint from the circle (centred on the origin), m."""
    return abs(math.hypot(t.x, t.y) - RADIUS)


def test_forged_poses_never_steer_the_robot(stack: dict[str, Any]) -> None:
    """A second publisher on ``pose`` (no source, another source, or ours stamped ahead), at
    30 Hz with now, +0.5 s and -5 s stamps, then as a flood: none is used, each is counted."""
    session: zenoh.Session = stack["session"]
    t = tap(session)
    start_circle(session)
    wait_until(lambda: any(off_path(m) < 0.01 for m in t.messages("sim/truth", 0)), 30, "the robot on the path")
    time.sleep(3.0)
    before = t.messages("controller/status", 0)[-1]
    forger = session.declare_publisher(keys.key(ROBOT, "pose"))
    sent = 0
    attack_from = time.monotonic()

    def forge(stamp_offset: float, source: str, seq: int) -> None:
        nonlocal sent
        forger.put(encode(PoseMsg(stamp=time.time() + stamp_offset, seq=seq, x=3.0, y=3.0, source=source)))
        sent += 1

    for offset in (0.0, 0.5, -5.0):  # 2 s of each at 30 Hz
        for i in range(60):
            forge(offset, "" if i % 2 else "vision", 10**6 + i)
            time.sleep(1 / 30)
    for i in range(30):  # our own source's name, stamped ahead of the controller's clock
        forge(0.5, "sim-camera", 10**7 + i)
        time.sleep(1 / 30)
    for i in range(3000):  # a flood
        forge(0.0, "", i)
    time.sleep(2.0)
    forger.undeclare()

    def counted() -> bool:
        return t.messages("controller/status", attack_from)[-1].poses_refused - before.poses_refused >= sent

    wait_until(counted, 10, "every forged pose counted")
    after = t.messages("controller/status", attack_from)[-1]
    truth = t.messages("sim/truth", attack_from)
    worst = max(off_path(m) for m in truth)
    refused = after.poses_refused - before.poses_refused
    print(
        f"\nforged poses: sent {sent}, refused {refused}; "
        f"the robot's largest distance from the path {worst * 1000:.1f} mm"
    )
    assert refused == sent  # every one refused before the estimator, none used
    assert after.poses_rejected == before.poses_rejected  # not one reached the estimator's gate
    assert worst < 0.1
    assert (after.state == "running" and "ahead of this clock" in after.pose_refusal) or "source" in after.pose_refusal
    t.close()


def test_a_pose_flood_changes_nothing_on_the_serial_link(stack: dict[str, Any]) -> None:
    """20 000 poses in 5 s: commands and serial frames per second stay near the normal rate,
    no watchdog trip, no link loss, and tracking is as good a second after the flood."""
    session: zenoh.Session = stack["session"]
    t = tap(session)
    start_circle(session)
    wait_until(lambda: any(off_path(m) < 0.01 for m in t.messages("sim/truth", 0)), 30, "the robot on the path")

    def window(a: float, b: float) -> dict[str, float]:
        cmds = [ta for ta, _ in t.since("wheels/cmd", a) if ta < b]
        health = [(ta, h) for ta, h in t.since("bridge/health", a) if ta < b]
        frames = (health[-1][1].frames_tx - health[0][1].frames_tx) / (health[-1][0] - health[0][0])
        err = [off_path(m) for m in t.messages("sim/truth", a)][: int((b - a) * 100)]
        return {"cmd_hz": len(cmds) / (b - a), "frames_hz": frames, "err": statistics.fmean(err)}

    q0 = time.monotonic()
    time.sleep(5.0)
    quiet = window(q0, time.monotonic())
    h0 = t.messages("bridge/health", q0)[-1]
    flooder = session.declare_publisher(keys.key(ROBOT, "pose"))
    newest: list[SimTruth] = []
    watch = session.declare_subscriber(
        keys.key(ROBOT, "sim/truth"), lambda smp: newest.append(decode(SimTruth, smp.payload.to_bytes()))
    )
    wait_until(lambda: newest, 5, "the truth")
    f0 = time.monotonic()
    seq = 10**8
    # 20 000 poses in 5 s, of our source's name and plausible: the newest true pose at its own
    # stamp (the flood a confused second tracker would make), so it passes every check but the rate.
    while (n := seq - 10**8) < 20_000:
        now = newest[-1]
        flooder.put(encode(PoseMsg(stamp=now.stamp, seq=seq, x=now.x, y=now.y, theta=now.theta, source="sim-camera")))
        seq += 1
        if n % 100 == 0:
            del newest[:-1]
            lag = f0 + 5.0 * n / 20_000 - time.monotonic()
            if lag > 0:
                time.sleep(lag)
    watch.undeclare()
    f1 = time.monotonic()
    flooder.undeclare()
    flood = window(f0, f1)
    time.sleep(1.0)
    a0 = time.monotonic()
    time.sleep(4.0)
    later = window(a0, time.monotonic())
    h1 = t.messages("bridge/health", a0)[-1]
    print(
        f"\npose flood: {seq - 10**8} poses in {f1 - f0:.1f} s; commands {quiet['cmd_hz']:.0f} -> {flood['cmd_hz']:.0f}"
        f" Hz, serial frames {quiet['frames_hz']:.0f} -> {flood['frames_hz']:.0f} Hz "
        f"({flood['frames_hz'] / quiet['frames_hz']:.2f}x); mean distance from the path {quiet['err'] * 1000:.2f} mm "
        f"before, {later['err'] * 1000:.2f} mm from 1 s after"
    )
    assert flood["cmd_hz"] <= 1.2 * quiet["cmd_hz"]
    assert flood["frames_hz"] <= 1.2 * quiet["frames_hz"]
    assert h1.watchdog_trips == h0.watchdog_trips and h1.reconnects == h0.reconnects and h1.state == "connected"
    assert later["err"] < max(2 * quiet["err"], 0.005)
    t.close()


def live(stack: dict[str, Any], out: Path, *extra: str, duration: float = 12.0) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "cli", "experiment", "--live", "--robot", ROBOT, "--connect", stack["endpoint"],
         "--trajectory", "circle", "--disturbance", "realistic", "--duration", str(duration), "--settle", "3",
         "--out", str(out), "-q", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def wait_for_t_run(session: zenoh.Session, t_run: float, timeout: float = 30.0) -> None:
    t = tap(session)
    try:
        t.wait("controller/status", lambda s: s.state == "running" and s.t_run > t_run, 0, timeout, f"t_run > {t_run}")
    finally:
        t.close()


def covered_seconds(out: Path) -> set[int]:
    rows = (out / "timeseries.csv").read_text().splitlines()[1:]
    return {int(float(r.split(",")[0])) for r in rows}


@pytest.mark.parametrize("victim", ["controller", "motor-bridge"])
def test_a_service_killed_during_a_live_run_is_an_outage_in_its_results(stack: dict[str, Any], victim: str) -> None:
    """kill -9 of the controller or the bridge mid-run, restarted 1 s later as `wmr up` would:
    the run resumes (a crash, not a clean stop), and metrics.json has the outage; --strict
    makes it an error."""
    from services.common.recording import read_mcap

    out = stack["dir"] / f"live-{victim}"
    run = live(stack, out, "--strict")
    wait_for_t_run(stack["session"], 3.0)
    killed = time.monotonic()
    stack["procs"][victim].send_signal(signal.SIGKILL)
    stack["procs"][victim].wait()
    time.sleep(1.0)
    stack["start"](victim)
    stdout, stderr = run.communicate(timeout=60)
    assert run.returncode == 4, stdout + stderr  # --strict: the run had an outage
    metrics = json.loads((out / "metrics.json").read_text())
    outages = [o for o in metrics["outages"] if o["service"] == victim]
    print(
        f"\nkill -9 {victim}: {outages}, deadman {metrics['deadman_s']} s, "
        f"stderr tail: {stderr.strip().splitlines()[-3:]}"
    )
    assert len(outages) == 1 and 2.0 < outages[0]["at_t_run_s"] < 6.0
    assert outages[0]["duration_s"] is not None and 0.8 < outages[0]["duration_s"] < 15.0
    assert f"{victim} disappeared at t_run" in stderr and f"wmr: outage: {victim} at t_run" in stderr
    assert metrics["interrupted"] is False
    assert time.monotonic() - killed < 40
    # The run went on after the restart: rows after the outage, and the recording opens.
    assert max(covered_seconds(out)) >= 10
    assert {topic for topic, _, _ in read_mcap(out / "run.mcap")} >= {keys.key(ROBOT, "controller/status")}


def test_the_stack_killed_during_a_live_run_ends_it_and_keeps_the_recording(stack: dict[str, Any]) -> None:
    """kill -9 of the router (with it the whole stack is unreachable): the live run says so
    within a second or two, writes its files with ``interrupted`` and the cause, and exits 3."""
    from services.common.recording import read_mcap

    out = stack["dir"] / "live-router"
    run = live(stack, out, duration=60.0)
    wait_for_t_run(stack["session"], 4.0)
    stack["procs"]["router"].send_signal(signal.SIGKILL)
    killed = time.monotonic()
    stdout, stderr = run.communicate(timeout=60)
    took = time.monotonic() - killed
    said = [line for line in stderr.splitlines() if "no controller status" in line or "disappeared" in line]
    assert said, stderr
    print(f"\nkill -9 router: the live run ended {took:.1f} s later, exit {run.returncode}; {stderr.strip()[-300:]}")
    assert run.returncode == 3, stdout + stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and "stack disappeared" in metrics["interrupt_cause"]
    assert {o["service"] for o in metrics["outages"]} >= {"controller", "motor-bridge", "simulator"}
    assert took < 20  # the client notices the lost router within zenoh's lease; the run ends then
    seconds = covered_seconds(out)
    assert set(range(1, 4)) <= seconds  # every second before the fault is in the time series
    assert keys.key(ROBOT, "sim/truth") in {topic for topic, _, _ in read_mcap(out / "run.mcap")}


def test_a_stop_for_a_replaced_run_leaves_the_new_run_alone(stack: dict[str, Any]) -> None:
    """A scripted live run replaced by another start ends at once (interrupted, naming the
    new run) and its stop does not stop the run that replaced it."""
    session: zenoh.Session = stack["session"]
    out = stack["dir"] / "replaced"
    run = live(stack, out, duration=30.0)
    wait_for_t_run(session, 2.0)
    op = StartRequest(trajectory="eight", replace=True, run_id="operator-1", origin="dashboard")
    assert query_sync(session, keys.key(ROBOT, "controller/start"), op, timeout=5).ok
    stdout, stderr = run.communicate(timeout=30)
    assert run.returncode == 3, stdout + stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and "operator-1" in metrics["interrupt_cause"]
    assert "is not the active run" in stderr  # its stop named its own run and changed nothing
    t = tap(session)
    st = t.wait("controller/status", lambda s: True, time.monotonic(), 5, "a status")[1]
    assert st.state in ("running", "deadman") and st.run_id == "operator-1"
    t.close()
    assert query_sync(session, keys.key(ROBOT, "controller/stop"), StopRequest(run_id="operator-1"), timeout=5).ok


def test_a_refused_live_run_moves_nothing(stack: dict[str, Any]) -> None:
    """With the e-stop active, `wmr experiment --live` is refused before it resets the robot."""
    session: zenoh.Session = stack["session"]
    t = tap(session)
    assert query_sync(session, keys.key(ROBOT, "controller/estop"), StopRequest(), timeout=5).ok
    wait_until(lambda: t.messages("sim/truth", 0), 10, "the truth")
    where = t.messages("sim/truth", 0)[-1]
    done = subprocess.run(
        [sys.executable, "-m", "cli", "experiment", "--live", "--robot", ROBOT, "--connect", stack["endpoint"],
         "--duration", "5", "--out", str(stack["dir"] / "refused"), "-q"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2 and "emergency stop is active" in done.stderr, done.stderr
    time.sleep(0.5)
    now = t.messages("sim/truth", 0)[-1]
    assert now.t_sim > where.t_sim  # a reset starts simulated time over: there was none
    assert not (stack["dir"] / "refused").exists()
    t.close()


def test_wmr_up_refuses_a_taken_dashboard_port(tmp_path: Path) -> None:
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        done = subprocess.run(
            [sys.executable, "-m", "cli", "up", "--robot", "porttest", "--listen", f"tcp/127.0.0.1:{free_port()}",
             "--services", "dashboard", "--dashboard-port", str(port), "--no-status", "--log-dir", str(tmp_path)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert f"port {port} on 127.0.0.1 is taken" in done.stderr and "--dashboard-port" in done.stderr

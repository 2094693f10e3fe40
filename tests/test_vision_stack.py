"""The closed loop through rendered frames and the tracker, as processes on a zenoh router:
simulator -> camera-sim -> vision -> controller, next to the same run with perfect poses.

The issue's figure: the steady RMS tracking error through the camera within 2x of the same run
with perfect poses at the same rate. On a shared machine a stall of a few hundred ms (the camera
path has two more processes to be descheduled) can trip the controller's deadman in one run and
decide the ratio, so a failed attempt is run once more; a crash in any process fails at once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from services.vision.abtest import run_ab

pytestmark = pytest.mark.realtime  # wall-clock sensitive: `make test` runs these alone

MAX_RATIO = 2.0  #: vision / perfect steady RMS error, the issue's figure


def problems(res: dict[str, Any]) -> list[str]:
    """What is wrong with one A/B run's figures (empty: it passes)."""
    perfect, vision = res["perfect"], res["vision"]
    out = []
    if not (perfect["finite"] and vision["finite"]):
        out.append("non-finite run")
    if not 25 < vision["pose_rate_hz"] < 35:
        out.append(f"vision poses at {vision['pose_rate_hz']:.1f} Hz, not the camera's 30")
    if not res["ratio_vision_over_perfect"] <= MAX_RATIO:
        out.append(
            f"steady RMS error {1000 * vision['steady_rms_error_m']:.2f} mm through the camera against "
            f"{1000 * perfect['steady_rms_error_m']:.2f} mm with perfect poses: ratio "
            f"{res['ratio_vision_over_perfect']:.2f} > {MAX_RATIO}"
        )
    return out


def test_closed_loop_through_the_camera_is_within_2x_of_perfect_poses(tmp_path: Path) -> None:
    found: list[str] = []
    for attempt in (1, 2):  # one retry: a stalled shared machine, not the camera, fails an attempt
        work = tmp_path / f"attempt{attempt}"
        res = run_ab(duration=12.0, settle=7.0, rate=30.0, width=1280, height=720, workdir=work)
        for log in ("vision.log", "camera-sim.log"):
            text = (work / log).read_text()
            assert "Traceback" not in text, text[-2000:]
        found = problems(res)
        if not found:
            break
        print(f"attempt {attempt}: {'; '.join(found)}")
    assert not found, f"both attempts failed; the second: {'; '.join(found)} ({res})"


def test_a_busy_core_slows_the_camera_but_the_wheels_do_not_swing(tmp_path: Path) -> None:
    """The default camera path (simulator, camera-sim, vision, motor bridge, controller under
    `wmr up`) with one core kept busy by another process, as a user's machine is: camera-sim
    drops frames instead of falling behind, the controller measures the latency it gets and
    the estimator carries the pose on the wheels, so the command stays smooth."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    import zenoh
    from conftest import free_port, service_alive, wait_until

    from services.common.node import ZenohSettings, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_STATE_HOME": str(tmp_path / "state")}
    up = subprocess.Popen(
        [sys.executable, "-m", "cli", "up", "--robot", "busy", "--listen", endpoint, "--no-status",
         "--services", "simulator,camera-sim,vision,motor-bridge,controller", "--log-dir", str(tmp_path / "logs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        wait_until(lambda: (tmp_path / "logs" / "controller.log").exists(), 30, "wmr up started its router")
        time.sleep(1.0)
        session = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
        try:
            for name in ("simulator", "camera-sim", "vision", "motor-bridge", "controller"):
                wait_until(lambda n=name: service_alive(session, "busy", n), 60, f"{name} alive")
        finally:
            session.close()
        done = subprocess.run(
            [sys.executable, "-m", "cli", "experiment", "--live", "--robot", "busy", "--connect", endpoint,
             "--trajectory", "circle", "--disturbance", "realistic", "--load-kg", "5", "--duration", "40",
             "--settle", "20", "--out", str(tmp_path / "run"), "-q", "--json", "--no-report"],
            capture_output=True, text=True, timeout=150, env=env,
        )  # fmt: skip
    finally:
        hog.kill()
        hog.wait()
        up.send_signal(signal.SIGINT)
        up.wait(timeout=30)
    logs = {p.name: p.read_text() for p in (tmp_path / "logs").glob("*.log")}
    for name, text in logs.items():
        assert "Traceback" not in text, (name, text[-2000:])
    assert done.returncode == 0, done.stdout + done.stderr
    m = json.loads(done.stdout)
    assert m["estimator"] == "ekf"
    assert m["pose_latency_s"] < 0.2, f"camera latency {m['pose_latency_s']:.3f} s on a busy machine"
    assert m["steady_saturation_fraction"] == 0.0, "the wheels swung to their limits"
    # A stall of the controller's process (100+ ms) still costs a step of 1-3 rad/s when it ends;
    # before the estimator the same machine swung the wheels by 13 rad/s from limit to limit.
    assert m["max_cmd_step_rad_s"] < 5.0, f"steady command step {m['max_cmd_step_rad_s']:.2f} rad/s"
    assert m["steady_rms_error_m"] < 0.005, f"steady RMS {1000 * m['steady_rms_error_m']:.2f} mm"


def test_vision_measures_its_camera_on_a_static_marker(zenoh_router: str, zenoh_client: Any, tmp_path: Path) -> None:
    """camera-sim renders a robot standing still, vision tracks it: vision/stats carries the
    rate, the latency and the spread of the poses, the figures to give `wmr tune`."""
    import time

    from conftest import Tap, stop_process

    from services.vision.abtest import spawn
    from wmr import keys
    from wmr.messages import CameraStats, SimTruth, encode

    robot = "static"
    procs = [
        spawn(["-m", "cli", name, "--robot", robot, "--connect", zenoh_router, *extra], tmp_path / f"{name}.log")
        for name, extra in (("camera-sim", ["--rate", "30"]), ("vision", []))
    ]
    tap = Tap(zenoh_client, robot, {"vision/stats": CameraStats}, time.time)
    try:
        deadline = time.monotonic() + 40.0
        k = 0
        while time.monotonic() < deadline:  # the simulator's truth at 100 Hz: the robot at rest
            k += 1
            truth = SimTruth(stamp=time.time(), t_sim=k / 100, x=0.3, y=-0.2, theta=0.7, right=0.0, left=0.0)
            zenoh_client.put(keys.key(robot, "sim/truth"), encode(truth))
            if any(m.static for m in tap.messages("vision/stats", 0.0)):
                break
            time.sleep(0.01)
    finally:
        for p in procs:
            stop_process(p)
    stats = [m for m in tap.messages("vision/stats", 0.0) if m.static]
    assert stats, [(m.poses, m.static) for m in tap.messages("vision/stats", 0.0)]
    s = stats[-1]
    assert 25.0 < s.rate_hz < 35.0 and s.window == 5.0
    assert 0.0 < s.latency < 0.2 and s.latency <= s.latency_p95
    assert 0.0 < s.noise_m < 0.0005 and 0.0 < s.noise_rad < 0.005  # sub-millimetre: a sharp marker

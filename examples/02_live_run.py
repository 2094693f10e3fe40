"""02 · A live run: the same experiment through the running stack, in real time.

This script brings up a small simulated stack of its own on loopback: a zenoh router (in this
process, on a free port, multicast scouting off so it meets nobody else), then the simulator and
the controller as their own processes (``python -m cli simulator`` / ``controller``), as ``wmr up``
would. It then makes one live run with ``cli.live.live_run``, the code behind
``wmr experiment --live``: set the disturbance and the payload, reset the robot to the start
pose, record every key to run.mcap, start, wait, stop, and write the offline files from what was
on the wire. At the end it stops the processes it started.

Against a stack that is already up (``wmr up``) the same run is one command:
``wmr experiment --live --connect tcp/127.0.0.1:7447 --duration-s 20 --out runs/live``.

    python examples/02_live_run.py --duration-s 20 --settle-s 10 --out /tmp/ex02
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from cli.live import live_run
from services.common.client import open_client
from services.common.liveliness import alive_services
from services.common.node import ZenohSettings, zenoh_config
from services.common.processes import stop_all
from wmr.config import ExperimentConfig, resolve

ROBOT = "example"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(name: str, *args: str, log: Path) -> subprocess.Popen[bytes]:
    """``python -m cli NAME ARGS`` as a process of its own, its output going to ``log``."""
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "cli", name, *args],
            stdout=out,
            stderr=out,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def wait_alive(session: zenoh.Session, names: set[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not names <= alive_services(session, ROBOT):
        if time.monotonic() > deadline:
            raise SystemExit(f"the stack did not come up within {timeout_s:g} s (see the logs)")
        time.sleep(0.2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=30.0, help="length of the run, s (real time)")
    ap.add_argument("--settle-s", type=float, default=15.0, help="steady-state metrics from this time on, s")
    ap.add_argument("--control-hz", type=float, default=50.0, help="the run's control and camera rate, Hz")
    ap.add_argument("--out", type=Path, help="the run's folder (default: in a new temporary folder)")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="wmr-example-02-"))
    out = a.out or work / "live"

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=(), listen=(endpoint,))))
    common = ("--robot", ROBOT, "--connect", endpoint)
    procs = [
        start_service("simulator", *common, log=work / "simulator.log"),
        start_service(
            "controller", *common, "--pose-source", "sim-camera", "--state-file", str(work / "controller.json"),
            log=work / "controller.log",
        ),
    ]  # fmt: skip
    session = None
    try:
        session = open_client(endpoint)
        wait_alive(session, {"simulator", "controller"}, timeout_s=30.0)
        cfg = ExperimentConfig(
            trajectory="circle",
            controller="dob",
            disturbance="realistic",
            duration=a.duration_s,
            settle_s=a.settle_s,
            control_hz=a.control_hz,
        )
        metrics = live_run(session, ROBOT, endpoint, resolve(cfg), out, simulated=True, force=True, quiet=True)
    finally:
        if session is not None:
            session.close()
        stop_all(procs)
        router.close()
    print(
        f"live dob: steady RMS error {1e3 * metrics['steady_rms_error_m']:.3f} mm, "
        f"pose rate {metrics['pose_rate_hz']:.1f} Hz, interrupted {metrics['interrupted']}"
    )
    print(f"wrote {out}/ ({', '.join(sorted(p.name for p in out.iterdir()))})")


if __name__ == "__main__":
    main()

"""Closed loop through the full serial path against the direct path (``make bench``).

Two stacks side by side on their own loopback routers, same run, same machine:

- serial: ``wmr up --services simulator,motor-bridge,controller`` — controller -> bridge ->
  pty -> emulated MCU (the firmware's logic) -> motors, as on hardware;
- direct: ``wmr up --services simulator,controller`` — the simulator takes the wheel commands.

Both run the same live experiment (``realistic`` circle, 30 Hz poses) at once, so machine load
hits both alike; the figure is the ratio of their steady-state RMS errors (goal <= 1.5).
Writes ``bench/results/serial_loop.json``. ``--duration`` / ``--settle`` set the run (default
60 s, steady from 40 s); note that the emulated pty carries bytes without 115200-baud pacing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable
STACKS = {"serial": "simulator,motor-bridge,controller", "direct": "simulator,controller"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wmr(*args: str, **kw: object) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([PY, "-m", "cli", *args], text=True, env=env, **kw)  # type: ignore[call-overload, no-any-return]


def wait_healthy(robot: str, endpoint: str, services: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ok = subprocess.run(
            [PY, "-m", "cli", "health", "--robot", robot, "--connect", endpoint, *services.split(",")],
            capture_output=True,
            text=True,
        )
        if ok.returncode == 0:
            return
        time.sleep(0.5)
    raise RuntimeError(f"stack {robot} on {endpoint} did not come up in {timeout:g} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--settle", type=float, default=40.0)
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="wmr-bench-loop-"))
    ups: dict[str, subprocess.Popen[str]] = {}
    endpoints = {name: f"tcp/127.0.0.1:{free_port()}" for name in STACKS}
    metrics: dict[str, dict[str, float]] = {}
    try:
        for name, services in STACKS.items():
            ups[name] = wmr("up", "--robot", f"bench-{name}", "--listen", endpoints[name], "--services", services,
                            "--no-status", "--log-dir", str(work / f"logs-{name}"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        for name, services in STACKS.items():
            wait_healthy(f"bench-{name}", endpoints[name], services)
        runs = {
            name: wmr(
                "experiment",
                "--live",
                "--robot",
                f"bench-{name}",
                "--connect",
                endpoints[name],
                "--trajectory",
                "circle",
                "--disturbance",
                "realistic",
                "--control-hz",
                "30",
                "--duration",
                f"{a.duration:g}",
                "--settle",
                f"{a.settle:g}",
                "--out",
                str(work / name),
                "--no-report",
                "-q",
                "--json",
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
            for name in STACKS
        }
        for name, proc in runs.items():
            out, err = proc.communicate(timeout=a.duration + 120)
            if proc.returncode != 0:
                raise RuntimeError(f"{name} run failed ({proc.returncode}): {err.strip()[-500:]}")
            metrics[name] = json.loads(out)
    finally:
        for proc in ups.values():
            proc.send_signal(signal.SIGINT)
        for proc in ups.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    s, d = metrics["serial"]["steady_rms_error_m"], metrics["direct"]["steady_rms_error_m"]
    result = {
        "duration_s": a.duration,
        "settle_s": a.settle,
        **{
            name: {k: m[k] for k in ("steady_rms_error_m", "steady_max_error_m", "pose_rate_hz", "finite")}
            for name, m in metrics.items()
        },
        "ratio_serial_over_direct": s / d if d > 0 else float("inf"),
    }
    print(f"closed loop, realistic circle at 30 Hz, {a.duration:g} s (steady from {a.settle:g} s), side by side:")
    print(f"  direct path  steady RMS {1000 * d:.3f} mm")
    print(f"  serial path  steady RMS {1000 * s:.3f} mm  ({result['ratio_serial_over_direct']:.2f}x, goal <= 1.5x)")
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/serial_loop.json").write_text(json.dumps(result, indent=2) + "\n")
    print("wrote bench/results/serial_loop.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

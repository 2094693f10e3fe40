"""Closed loop through the rendered camera and the tracker, against perfect poses (A/B).

The plant, the tracker and the controller live in three robot namespaces, joined by a relay
in this process, so that one switch decides where the controller's pose comes from::

    simulator (PLANT, --pose-hz RATE) --sim/truth--> camera-sim (PLANT) --camera/frame--> vision (VISION)
    relay: PLANT wheels/state, sim/truth -> CTRL;  CTRL wheels/cmd -> PLANT;
           CTRL pose <- PLANT pose  (run "perfect": the simulator's noiseless poses)
                     <- VISION pose (run "vision": the tracker's poses)

Every process runs during both runs, the relay adds the same hop to both, and both poses
come at the same rate: the only difference is where the controller's pose comes from. Each
run is a ``wmr experiment --live`` on robot CTRL (same metrics as every live run). Every key
is a row of :mod:`wmr.keys` in one of the three namespaces.

``wmr camera-ab --duration-s 40 --settle-s 20`` prints the figures (``--out FILE``
writes them too). Importing the module starts nothing: :func:`run_ab` and :func:`main` do.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from services.common.client import query_sync
from services.common.liveliness import wait_alive
from services.common.node import ZenohSettings, zenoh_config
from services.common.processes import stop_all
from services.common.settings import add_flag
from wmr import keys
from wmr.messages import PoseMsg, ResetPose, decode, encode

PLANT, VISION, CTRL = "abplant", "abvision", "abctrl"  #: the three robot namespaces
RELAY_SOURCE = "ab-relay"  #: the pose source the relay gives both streams (the controller's --pose-source)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Relay:
    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.pose_from = "perfect"  #: or "vision"
        self.subs: list[Any] = []
        self.pubs: dict[str, Any] = {}
        self.lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.pose_seq = 0
        self.closed = False
        self._link(keys.key(PLANT, "wheels/state"), keys.key(CTRL, "wheels/state"))
        self._link(keys.key(PLANT, "sim/truth"), keys.key(CTRL, "sim/truth"))
        self._link(keys.key(CTRL, "wheels/cmd"), keys.key(PLANT, "wheels/cmd"))
        self._link(keys.key(PLANT, "pose"), keys.key(CTRL, "pose"), when="perfect")
        self._link(keys.key(VISION, "pose"), keys.key(CTRL, "pose"), when="vision")

    def _link(self, src: str, dst: str, when: str | None = None) -> None:
        if dst not in self.pubs:
            self.pubs[dst] = self.session.declare_publisher(dst, encoding=zenoh.Encoding.APPLICATION_JSON)
        pub = self.pubs[dst]

        def on(sample: zenoh.Sample) -> None:
            if when is not None and when != self.pose_from:
                return
            data = sample.payload.to_bytes()
            if when is not None:
                # Both pose streams reach the controller as one source, numbered in one
                # sequence, so that switching between them is not taken for a second publisher.
                with self.lock:
                    self.pose_seq += 1
                    seq = self.pose_seq
                pose = msgspec.structs.replace(decode(PoseMsg, data), source=RELAY_SOURCE, seq=seq)
                data = encode(pose)
            # One put at a time, and none once closing: a zenoh publisher used from two threads
            # at once (two links share the pose publisher) or while undeclared raises.
            with self.lock:
                if self.closed:
                    return
                pub.put(data)
                self.counts[src] = self.counts.get(src, 0) + 1

        self.subs.append(self.session.declare_subscriber(src, on))

    def close(self) -> None:
        with self.lock:
            self.closed = True
        for s in self.subs:
            s.undeclare()
        with self.lock:
            for p in self.pubs.values():
                p.undeclare()


def spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, *args],
            stdout=out,
            stderr=out,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def run_ab(
    duration: float = 20.0,
    settle: float = 10.0,
    rate: float = 30.0,
    width: int = 1280,
    height: int = 720,
    disturbance: str = "realistic",
    trajectory: str = "circle",
    workdir: Path | None = None,
    order: tuple[str, ...] = ("perfect", "vision"),
) -> dict[str, Any]:
    """Both runs; returns their metrics and the ratio vision / perfect of the steady RMS error."""
    from cli.live import run_live
    from wmr.config import ExperimentConfig, initial_pose, resolve

    work = Path(workdir or tempfile.mkdtemp(prefix="wmr-ab-"))
    work.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=(), listen=(endpoint,))))
    session = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
    procs: list[subprocess.Popen[bytes]] = []
    relay = Relay(session)
    out: dict[str, Any] = {
        "duration_s": duration,
        "settle_s": settle,
        "rate_hz": rate,
        "resolution": [width, height],
        "disturbance": disturbance,
        "trajectory": trajectory,
    }
    try:
        z = ["--connect", endpoint]
        procs.append(
            spawn(
                [
                    "-m",
                    "services.simulator",
                    "--robot",
                    PLANT,
                    *z,
                    "--pose-hz",
                    str(rate),
                    "--disturbance",
                    disturbance,
                ],
                work / "simulator.log",
            )
        )
        procs.append(
            spawn(
                [
                    "-m",
                    "services.controller",
                    "--robot",
                    CTRL,
                    *z,
                    "--pose-source",
                    RELAY_SOURCE,
                    "--state-file",
                    str(work / "controller.json"),
                ],
                work / "controller.log",
            )
        )
        procs.append(
            spawn(
                [
                    "-m",
                    "services.vision",
                    "camera-sim",
                    "--robot",
                    PLANT,
                    *z,
                    "--rate-hz",
                    str(rate),
                    "--width-px",
                    str(width),
                    "--height-px",
                    str(height),
                ],
                work / "camera-sim.log",
            )
        )
        procs.append(
            spawn(
                [
                    "-m",
                    "services.vision",
                    "vision",
                    "--robot",
                    VISION,
                    *z,
                    "--source",
                    f"zenoh:{keys.key(PLANT, 'camera/frame')}",
                ],
                work / "vision.log",
            )
        )
        for robot, name in ((PLANT, "simulator"), (CTRL, "controller"), (PLANT, "camera-sim"), (VISION, "vision")):
            wait_alive(session, robot, name)
        cfg = ExperimentConfig(
            trajectory=trajectory, disturbance=disturbance, duration=duration, settle_s=settle, control_hz=rate
        )
        pose0 = initial_pose(resolve(cfg).trajectory, cfg.initial_offset)
        for which in order:
            relay.pose_from = which
            reply = query_sync(
                session, keys.key(PLANT, "sim/reset"), ResetPose(x=pose0.x, y=pose0.y, theta=pose0.theta), timeout=5
            )
            if not reply.ok:
                raise RuntimeError(f"sim/reset refused: {reply.error}")
            time.sleep(1.0)  # the tracker re-acquires the robot at its new place
            a = argparse.Namespace(
                robot=CTRL, connect=endpoint, out=str(work / which), force=True, quiet=True, no_report=True, json=False
            )
            code = run_live(a, cfg)
            metrics = json.loads((work / which / "metrics.json").read_text())
            out[which] = {
                k: metrics[k]
                for k in ("steady_rms_error_m", "rms_error_m", "max_error_m", "pose_rate_hz", "finite")
                if k in metrics
            }
            out[which]["exit"] = code
        p, v = out["perfect"]["steady_rms_error_m"], out["vision"]["steady_rms_error_m"]
        out["ratio_vision_over_perfect"] = v / p if p > 0 else float("inf")
        out["workdir"] = str(work)
        return out
    finally:
        relay.close()
        stop_all(procs)
        session.close()
        router.close()


def build_parser(prog: str = "wmr camera-ab") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    add_flag(
        p,
        "--duration-s",
        "--duration",
        dest="duration",
        metavar="S",
        type=float,
        default=40.0,
        help="length of each run, s (default 40)",
    )
    add_flag(
        p,
        "--settle-s",
        "--settle",
        dest="settle",
        metavar="S",
        type=float,
        default=20.0,
        help="steady-state metrics from this time on, s (default 20)",
    )
    add_flag(
        p,
        "--rate-hz",
        "--rate",
        dest="rate",
        metavar="HZ",
        type=float,
        default=30.0,
        help="camera and pose rate, Hz (default 30)",
    )
    add_flag(
        p,
        "--width-px",
        "--width",
        dest="width",
        metavar="PX",
        type=int,
        default=1280,
        help="rendered frame width, px (default 1280)",
    )
    add_flag(
        p,
        "--height-px",
        "--height",
        dest="height",
        metavar="PX",
        type=int,
        default=720,
        help="rendered frame height, px (default 720)",
    )
    p.add_argument("--disturbance", default="realistic", help="disturbance profile of both runs (default realistic)")
    p.add_argument("--trajectory", default="circle", help="trajectory of both runs (default circle)")
    p.add_argument("--workdir", type=Path, help="folder for the processes' logs and the runs (default: a new temp dir)")
    add_flag(p, "--out", "--json", type=Path, metavar="JSON", help="also write the figures to this JSON file")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    res = run_ab(a.duration, a.settle, a.rate, a.width, a.height, a.disturbance, a.trajectory, a.workdir)
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

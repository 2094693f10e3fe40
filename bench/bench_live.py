"""Latency of the live loop over zenoh (``make bench``), next to a bare zenoh round trip.

Both legs run through the same router on loopback, in the same run:

- bare: this process publishes a ping, an echo process answers with a pong;
- stack: this process publishes a PoseMsg, the controller service answers with a WheelCommandMsg
  (pose_stamp = the pose's stamp), exactly the path a camera pose takes to the wheels.

Reported: p50 and p99 of each over >= 5000 samples, and their ratio (goal: stack p99 under 2x
the bare round trip's). Writes ``bench/results/live.json``.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from services.common.client import query_sync
from services.common.node import ZenohSettings, zenoh_config
from services.common.processes import stop_all
from wmr import keys
from wmr.messages import PoseMsg, StartRequest, WheelCommandMsg, decode, encode

N = int(os.environ.get("WMR_BENCH_SAMPLES", "6000"))
RATE_HZ = 200.0  # well above camera rate, so the run is short; each sample is independent
ROBOT = "bench"

ECHO = """
import sys, time, zenoh
from services.common.node import ZenohSettings, zenoh_config
s = zenoh.open(zenoh_config(ZenohSettings(connect=(sys.argv[1],))))
pub = s.declare_publisher("bench/pong")
sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
tok = s.liveliness().declare_token("bench/alive/echo")
while True:
    time.sleep(1)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_alive(session: zenoh.Session, key: str, timeout: float = 15.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{key} did not come up")


def bare_round_trips(session: zenoh.Session, n: int) -> list[float]:
    sent: dict[int, float] = {}
    rtts: list[float] = []
    done = threading.Event()

    def on_pong(sample: zenoh.Sample) -> None:
        i = int.from_bytes(sample.payload.to_bytes()[:8], "little")
        t = sent.pop(i, None)
        if t is not None:
            rtts.append((time.perf_counter() - t) * 1000.0)
            if len(rtts) >= n:
                done.set()

    sub = session.declare_subscriber("bench/pong", on_pong)
    pub = session.declare_publisher("bench/ping")
    time.sleep(0.3)
    payload_pad = b"x" * 180  # about the size of a PoseMsg message
    for i in range(n + 200):
        sent[i] = time.perf_counter()
        pub.put(i.to_bytes(8, "little") + payload_pad)
        time.sleep(1.0 / RATE_HZ)
        if done.is_set():
            break
    done.wait(5.0)
    sub.undeclare()
    return rtts[:n]


def stack_round_trips(session: zenoh.Session, n: int) -> list[float]:
    sent: dict[float, float] = {}
    rtts: list[float] = []
    done = threading.Event()

    def on_cmd(sample: zenoh.Sample) -> None:
        try:
            cmd = decode(WheelCommandMsg, sample.payload.to_bytes())
        except Exception:
            return
        t = sent.pop(cmd.pose_stamp, None)
        if t is not None:
            rtts.append((time.perf_counter() - t) * 1000.0)
            if len(rtts) >= n:
                done.set()

    sub = session.declare_subscriber(keys.key(ROBOT, "wheels/cmd"), on_cmd)
    pub = session.declare_publisher(keys.key(ROBOT, "pose"), encoding=zenoh.Encoding.APPLICATION_JSON)
    reply = query_sync(session, keys.key(ROBOT, "controller/start"), StartRequest(trajectory="circle"))
    if not reply.ok:
        raise RuntimeError(reply.error)
    t0 = float(reply.detail.get("t0", time.time()))
    time.sleep(0.3)
    for i in range(n + 200):
        stamp = time.time()
        t = (stamp - t0) * 0.1
        pose = PoseMsg(stamp=stamp, seq=i, x=math.cos(t) - 0.01, y=math.sin(t), theta=t + math.pi / 2, source="bench")
        sent[stamp] = time.perf_counter()
        pub.put(encode(pose))
        time.sleep(1.0 / RATE_HZ)
        if done.is_set():
            break
    done.wait(5.0)
    sub.undeclare()
    return rtts[:n]


def stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "samples": len(xs)}


def main() -> int:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=(), listen=(endpoint,))))
    client = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
    state = tempfile.mkdtemp()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    echo = subprocess.Popen([sys.executable, "-c", ECHO, endpoint], env=env)
    ctrl = subprocess.Popen(
        [sys.executable, "-m", "cli", "controller", "--robot", ROBOT, "--connect", endpoint,
         "--state-file", str(Path(state) / "c.json"), "--deadman-s", "5", "--pose-source", "bench"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        wait_alive(client, "bench/alive/echo")
        wait_alive(client, keys.alive_key(ROBOT, "controller"))
        bare, stack = [], []
        for _ in range(2):  # interleave halves so both see the same machine load
            bare += bare_round_trips(client, N // 2)
            stack += stack_round_trips(client, N // 2)
    finally:
        stop_all((echo, ctrl))
        client.close()
        router.close()
    b, s = stats(bare), stats(stack)
    result = {"bare_round_trip": b, "pose_to_command": s, "p99_ratio": s["p99_ms"] / b["p99_ms"],
              "p50_ratio": s["p50_ms"] / b["p50_ms"], "rate_hz": RATE_HZ}  # fmt: skip
    out = Path(__file__).parent / "results" / "live.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print("live latency over zenoh on loopback (same router, same run)")
    print(f"  bare ping-pong      : p50 {b['p50_ms']:.3f} ms  p99 {b['p99_ms']:.3f} ms  ({b['samples']} samples)")
    print(f"  pose -> wheel cmd   : p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  ({s['samples']} samples)")
    print(f"  stack / bare        : {result['p50_ratio']:.2f}x at p50, {result['p99_ratio']:.2f}x at p99 (goal < 2x)")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

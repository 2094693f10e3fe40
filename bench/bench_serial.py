"""The serial link over a pty (``make bench``), next to a bare pyserial echo over the same kind
of pty, in the same run:

- protocol: this process is the host (``services.motor_bridge.link.SerialLink``), an emulated
  MCU process (``python -m services.simulator.standalone_mcu``) the device;
  * PING -> PONG round trip (the link's own round trip, what ``bridge/health`` reports);
  * SET_SPEED -> the first FEEDBACK that acknowledges it (includes waiting for the MCU's
    100 Hz feedback slot, so it is 0..10 ms by design);
  * frames per second: PING/PONG with 8 in flight;
- bare: an echo process on a pty, pyserial writing 10 bytes (a PING frame's size) and reading
  them back; round trip and messages per second the same way;
- parsers: 10^6 random and corrupted bytes (``services.motor_bridge.fuzz``) into the host's
  Decoder and the emulator's; bytes per second, frames rejected, corrupted frames accepted (must
  be 0), frames after garbage lost (must be 0).

Writes ``bench/results/serial.json``. ``WMR_BENCH_SAMPLES`` sets the round-trip sample count.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import serial

from services.motor_bridge import fuzz
from services.motor_bridge.link import SerialLink
from wmr import protocol as p
from wmr.mcu import McuConfig, McuEmulator

N = int(os.environ.get("WMR_BENCH_SAMPLES", "3000"))
FLOOD_S = 2.0
WINDOW = 8

ECHO = r"""
import os, select, sys, tty
m, s = os.openpty()
tty.setraw(s)
print(os.ttyname(s), flush=True)
while True:
    select.select([m], [], [])
    data = os.read(m, 4096)
    os.write(m, data)
"""


def stats_ms(samples: list[float]) -> dict[str, float]:
    a = np.array(samples) * 1000.0
    return {"n": len(a), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}  # fmt: skip


def wait_for(link: SerialLink, pred: object, timeout: float = 1.0) -> p.Frame | None:
    end = time.perf_counter() + timeout
    while time.perf_counter() < end:
        for f in link.read():
            if pred(f.msg):  # type: ignore[operator]
                return f
    return None


def bench_protocol(folder: Path) -> dict[str, object]:
    link_path = folder / "mcu"
    emu = subprocess.Popen([sys.executable, "-m", "services.simulator.standalone_mcu", "--pty-link", str(link_path)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)  # fmt: skip
    try:
        assert emu.stdout is not None
        emu.stdout.readline()
        link = SerialLink(str(link_path))
        info = link.open()
        link.ser.timeout = 0.001  # type: ignore[union-attr]
        ping: list[float] = []
        for k in range(N):
            t0 = time.perf_counter()
            link.send(p.Ping(k))
            if wait_for(link, lambda m, k=k: isinstance(m, p.Pong) and m.token == k) is not None:
                ping.append(time.perf_counter() - t0)
        ack: list[float] = []
        rng = random.Random(5)
        for _ in range(min(N, 600)):
            time.sleep(rng.uniform(0.0, 0.010))  # commands at random phases of the feedback period
            t0 = time.perf_counter()
            seq = link.send(p.SetSpeed(1.0, 1.0))
            if wait_for(link, lambda m, s=seq: isinstance(m, p.Feedback) and m.ack_seq == s) is not None:
                ack.append(time.perf_counter() - t0)
        # flood: PING/PONG with WINDOW in flight
        sent = done = 0
        token = 1_000_000
        end = time.perf_counter() + FLOOD_S
        start = time.perf_counter()
        while time.perf_counter() < end:
            while sent - done < WINDOW:
                link.send(p.Ping(token + sent))
                sent += 1
            done += sum(isinstance(f.msg, p.Pong) for f in link.read())
        elapsed = time.perf_counter() - start
        crc = link.decoder.bad
        link.send(p.SetSpeed(0.0, 0.0))
        link.close()
    finally:
        emu.terminate()
        emu.wait(5)
    return {
        "firmware": info.firmware,
        "ping_rtt": stats_ms(ping),
        "cmd_to_feedback": stats_ms(ack),
        "round_trips_per_s": done / elapsed,
        "frames_per_s": 2 * done / elapsed,
        "crc_errors": crc,
    }


def bench_bare() -> dict[str, object]:
    echo = subprocess.Popen([sys.executable, "-c", ECHO], stdout=subprocess.PIPE, text=True)
    try:
        assert echo.stdout is not None
        path = echo.stdout.readline().strip()
        ser = serial.Serial(path, 115200, timeout=1.0)
        msg = bytes(range(1, 11))
        rtt: list[float] = []
        for _ in range(N):
            t0 = time.perf_counter()
            ser.write(msg)
            got = ser.read(len(msg))
            if got == msg:
                rtt.append(time.perf_counter() - t0)
        ser.timeout = 0.001
        sent = done = 0
        pending = b""
        end = time.perf_counter() + FLOOD_S
        start = time.perf_counter()
        while time.perf_counter() < end:
            while sent - done < WINDOW:
                ser.write(msg)
                sent += 1
            pending += ser.read(max(1, ser.in_waiting))
            k = len(pending) // len(msg)
            done += k
            pending = pending[k * len(msg) :]
        elapsed = time.perf_counter() - start
        ser.close()
    finally:
        echo.terminate()
        echo.wait(5)
    return {"rtt": stats_ms(rtt), "round_trips_per_s": done / elapsed, "messages_per_s": 2 * done / elapsed}


def bench_parsers() -> dict[str, object]:
    s = fuzz.stream(11, 1_000_000)
    d = p.Decoder()
    t0 = time.perf_counter()
    got = []
    for i in range(0, len(s.data), 64):
        got += d.feed(s.data[i : i + 64])
    host_s = time.perf_counter() - t0
    good = {(m.right, m.left) for m in s.good}
    corrupted = sum(1 for f in got if not isinstance(f.msg, p.SetSpeed) or (f.msg.right, f.msg.left) not in good)
    received = {(f.msg.right, f.msg.left) for f in got if isinstance(f.msg, p.SetSpeed)}
    lost_after_garbage = sum(1 for i in s.must_arrive if (s.good[i].right, s.good[i].left) not in received)
    mcu = McuEmulator(McuConfig())
    t0 = time.perf_counter()
    for i in range(0, len(s.data), 64):
        mcu.receive(s.data[i : i + 64])
        mcu.out.clear()
    emu_s = time.perf_counter() - t0
    return {
        "bytes": len(s.data),
        "garbage_bytes": s.garbage_bytes,
        "damaged_frames": s.damaged_frames,
        "good_frames": len(s.good),
        "host": {"rejected": d.bad, "accepted": len(got), "corrupted_accepted": corrupted,
                 "lost_after_garbage": lost_after_garbage, "mb_per_s": len(s.data) / host_s / 1e6},
        "emulator": {"rejected": mcu.decoder.bad, "accepted": mcu.decoder.frames,
                     "mb_per_s": len(s.data) / emu_s / 1e6},
    }  # fmt: skip


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        proto = bench_protocol(Path(tmp))
    bare = bench_bare()
    parsers = bench_parsers()
    out = {"samples": N, "protocol": proto, "bare_pyserial_echo": bare, "parsers": parsers}
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/serial.json").write_text(json.dumps(out, indent=2) + "\n")
    pr, ck, br = proto["ping_rtt"], proto["cmd_to_feedback"], bare["rtt"]
    print(f"serial link over a pty, {N} samples per round trip")
    print(f"  bare pyserial echo     p50 {br['p50_ms']:.3f} ms  p99 {br['p99_ms']:.3f} ms   "  # type: ignore[index]
          f"{bare['round_trips_per_s']:.0f} round trips/s")  # fmt: skip
    print(f"  PING -> PONG           p50 {pr['p50_ms']:.3f} ms  p99 {pr['p99_ms']:.3f} ms   "  # type: ignore[index]
          f"{proto['round_trips_per_s']:.0f} round trips/s ({proto['frames_per_s']:.0f} frames/s)")  # fmt: skip
    print(
        f"  SET_SPEED -> FEEDBACK  p50 {ck['p50_ms']:.3f} ms  p99 {ck['p99_ms']:.3f} ms   "  # type: ignore[index]
        "(waits for the 100 Hz feedback slot)"
    )
    print("  (a pty has no baud rate: on a 115200-baud wire add 10 bits per byte, e.g. 2.1 ms for a PING")
    print("   and its PONG (24 bytes), 4.2 ms for a 48-byte FEEDBACK; the budget is in docs/serial-protocol.md)")
    h, e = parsers["host"], parsers["emulator"]
    print(f"parsers, {parsers['bytes']} random and corrupted bytes ({parsers['damaged_frames']} damaged frames, "
          f"{parsers['good_frames']} good):")  # fmt: skip
    print(
        f"  host      {h['mb_per_s']:.1f} MB/s, accepted {h['accepted']}, rejected {h['rejected']}, corrupted accepted "  # type: ignore[index]
        f"{h['corrupted_accepted']}, lost after garbage {h['lost_after_garbage']}"
    )  # type: ignore[index]
    print(f"  emulator  {e['mb_per_s']:.1f} MB/s, rejected {e['rejected']}, accepted {e['accepted']}")  # type: ignore[index]
    print("wrote bench/results/serial.json")
    ok = h["corrupted_accepted"] == 0 and h["lost_after_garbage"] == 0  # type: ignore[index]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

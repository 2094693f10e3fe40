"""The dashboard's rates, CPU and latency with two browser clients, against a simulated stack.

Starts a loopback zenoh router (in this process), ``wmr simulator``, ``wmr controller`` and
``wmr dashboard`` subprocesses, opens the page in two headless Chromium contexts (Debian's
``/usr/bin/chromium``, driven by Playwright, launched as :mod:`dashboard.chromium` says, like
the browser test) and, while the robot runs the eight:

- chart updates per second, counted in each page by a ``draw`` hook on the error chart's uPlot
  instance (and, as a cross-check, by how often the chart's data array is replaced), over 10 s;
- the dashboard process's CPU over the same 10 s, from ``/proc/<pid>/stat`` (utime + stime),
  in % of one core;
- click-to-page latency of Start and E-STOP: the button is clicked in page A by script and
  the time until page A's status box shows the new state is measured in the page; the time
  until the controller's status says so on zenoh, and until page B shows it, is measured
  against the click's wall-clock time (same machine);
- Chromium's CPU per tab (all its processes, over the same window) with the 3D scene and with
  the 2D view, the robot driving the eight, and their ratio.

Goals (issue 6): >= 10 chart updates/s per client, CPU < 25 % of one core, action visible
< 300 ms. Prints one JSON object; ``--out FILE`` also writes it.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from dashboard.chromium import launch_chromium
from services.common.node import ZenohSettings, zenoh_config
from services.common.processes import stop_all
from wmr import keys
from wmr.messages import ControllerStatusMsg, decode

ROBOT = "benchdash"
REPO = Path(__file__).resolve().parents[1]

COUNT_JS = """() => {
  const tp = window.__viserTestpoints.uplots;
  for (const v of Object.values(tp)) {
    const u = v.chart;
    if (u.series[1] && u.series[1].label === 'e1') {
      window.__draws = 0; window.__swaps = 0; let last = u.data;
      (u.hooks.draw = u.hooks.draw || []).push(() => { window.__draws++; });
      window.__poll = setInterval(() => { if (u.data !== last) { window.__swaps++; last = u.data; } }, 4);
      return true;
    }
  }
  return false;
}"""

READ_JS = "() => ({draws: window.__draws, swaps: window.__swaps, t: performance.now()})"

WATCH_JS = """(want) => {
  window.__seen = null;
  const check = () => {
    const e = document.querySelector('#wmr-status');
    if (e && e.dataset.state === want) window.__seen = Date.now(); else setTimeout(check, 2);
  };
  check();
}"""

CLICK_JS = """async ([label, want]) => {
  const btn = Array.from(document.querySelectorAll('button')).find(b => b.innerText.trim() === label);
  const wall = Date.now();
  const t0 = performance.now();
  btn.click();
  return await new Promise((res) => {
    const check = () => {
      const e = document.querySelector('#wmr-status');
      if (e && e.dataset.state === want) res({ms: performance.now() - t0, wall: wall});
      else setTimeout(check, 2);
    };
    check();
  });
}"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def chromium_cpu_seconds() -> float:
    """CPU seconds (user + system) of every Chromium process on this machine, so far."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            exe = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]
            if b"chromium" not in exe:
                continue
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def wait_alive(session: zenoh.Session, service: str, timeout: float = 30.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if any(r.ok is not None for r in session.liveliness().get(keys.alive_key(ROBOT, service), timeout=0.5)):
            return
        time.sleep(0.1)
    raise SystemExit(f"{service} did not come up")


class StatusTap:
    """Wall-clock arrival time of the first controller status in each new state."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.changes: list[tuple[float, str]] = []
        self.state = ""

        def on(sample: zenoh.Sample) -> None:
            try:
                st = decode(ControllerStatusMsg, sample.payload.to_bytes())
            except (msgspec.DecodeError, msgspec.ValidationError):
                return
            with self.lock:
                if st.state != self.state:
                    self.state = st.state
                    self.changes.append((time.time(), st.state))

        self.sub = session.declare_subscriber(keys.key(ROBOT, "controller/status"), on)

    def first(self, state: str, after: float) -> float | None:
        with self.lock:
            return next((t for t, s in self.changes if s == state and t >= after), None)


def action(page_a: Any, page_b: Any, tap: StatusTap, label: str, want: str) -> dict[str, float]:
    page_b.evaluate(WATCH_JS, want)
    got = page_a.evaluate(CLICK_JS, [label, want])
    click_wall = got["wall"] / 1000.0
    time.sleep(0.3)
    seen_b = page_b.evaluate("() => window.__seen")
    ctrl = tap.first(want, click_wall - 0.05)
    return {
        "page_a_ms": got["ms"],
        "page_b_ms": (seen_b / 1000.0 - click_wall) * 1000.0 if seen_b else float("nan"),
        "controller_ms": (ctrl - click_wall) * 1000.0 if ctrl else float("nan"),
    }


def summarise(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "max": max(xs), "n": len(xs)}


def main() -> int:
    from playwright.sync_api import sync_playwright

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="measuring window for rates and CPU")
    p.add_argument("--repeats", type=int, default=5, help="start / e-stop pairs timed")
    p.add_argument("--out", help="also write the JSON here")
    p.add_argument("--dashboard-args", default="", help="extra flags for `wmr dashboard`, e.g. '--scene-hz 10'")
    p.add_argument("--viewport", default="1280x800", help="browser viewport WxH")
    a = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-dashboard-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=(), listen=(ep,))))
    session = zenoh.open(zenoh_config(ZenohSettings(connect=(ep,))))
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_STATE_HOME": str(tmp)}
    common = ["--robot", ROBOT, "--connect", ep]
    port = free_port()
    cmds = {
        "simulator": ["cli", "simulator", *common, "--disturbance", "realistic"],
        "controller": [
            "cli",
            "controller",
            *common,
            "--state-file",
            str(tmp / "controller.json"),
            "--pose-source",
            "sim-camera",
        ],
        "dashboard": [
            "dashboard",
            *common,
            "--port",
            str(port),
            "--runs-dir",
            str(tmp / "runs"),
            *a.dashboard_args.split(),
        ],
    }
    procs: dict[str, subprocess.Popen[bytes]] = {}
    for name, argv in cmds.items():
        with open(tmp / f"{name}.log", "wb") as log:  # the child keeps its own descriptor
            procs[name] = subprocess.Popen([sys.executable, "-m", *argv], stdout=log, stderr=subprocess.STDOUT, env=env)
    result: dict[str, Any] = {"dashboard_args": a.dashboard_args}
    try:
        for name in procs:
            wait_alive(session, name)
        tap = StatusTap(session)
        with sync_playwright() as pw:
            browser = launch_chromium(pw)
            pages = []
            for _ in range(2):
                w, h = (int(v) for v in a.viewport.split("x"))
                ctx = browser.new_context(viewport={"width": w, "height": h})
                page = ctx.new_page()
                page.goto(f"http://127.0.0.1:{port}/")
                page.wait_for_selector("#wmr-status", timeout=30_000)
                pages.append(page)
            a_page, b_page = pages
            a_page.get_by_label("Trajectory", exact=True).click()
            a_page.get_by_role("option", name="eight", exact=True).click()
            time.sleep(0.5)
            start = action(a_page, b_page, tap, "Start", "running")
            time.sleep(2.0)
            for page in pages:
                assert page.evaluate(COUNT_JS), "error chart not found"
            before = [page.evaluate(READ_JS) for page in pages]
            cpu0, t0 = cpu_seconds(procs["dashboard"].pid), time.monotonic()
            time.sleep(a.seconds)
            cpu1, t1 = cpu_seconds(procs["dashboard"].pid), time.monotonic()
            after = [page.evaluate(READ_JS) for page in pages]
            rates = []
            for b, c in zip(before, after, strict=True):
                dt = (c["t"] - b["t"]) / 1000.0
                rates.append(
                    {"draws_per_s": (c["draws"] - b["draws"]) / dt, "data_swaps_per_s": (c["swaps"] - b["swaps"]) / dt}
                )
            result["chart_updates"] = rates
            result["dashboard_cpu_percent_of_one_core"] = 100.0 * (cpu1 - cpu0) / (t1 - t0)
            result["measured_over_s"] = t1 - t0
            starts, estops = [start], []
            for i in range(a.repeats):
                time.sleep(0.8)
                estops.append(action(a_page, b_page, tap, "E-STOP", "estop"))
                time.sleep(0.3)
                action(a_page, b_page, tap, "Clear e-stop", "idle")
                if i < a.repeats - 1:
                    time.sleep(0.3)
                    starts.append(action(a_page, b_page, tap, "Start", "running"))
            for name, xs in (("start", starts), ("estop", estops)):
                result[f"{name}_latency_ms"] = {k: summarise([x[k] for x in xs]) for k in xs[0]}
            # Chromium's CPU with the 3D scene and with the 2D view (no WebGL), the robot driving:
            # both tabs show the same view (the checkbox is the server's), so per tab is half.
            action(a_page, b_page, tap, "Start", "running")
            time.sleep(2.0)
            views = {}
            for view in ("3d", "2d"):
                if view == "2d":
                    a_page.get_by_label("2D view (no 3D)", exact=True).check(force=True)
                    time.sleep(1.5)
                c0, w0 = chromium_cpu_seconds(), time.monotonic()
                time.sleep(a.seconds)
                c1, w1 = chromium_cpu_seconds(), time.monotonic()
                views[view] = 100.0 * (c1 - c0) / (w1 - w0) / len(pages)
            result["chromium_cpu_percent_per_tab"] = views
            result["chromium_cpu_2d_over_3d"] = views["2d"] / views["3d"] if views["3d"] > 0 else None
            browser.close()
        tap.sub.undeclare()
    finally:
        stop_all(procs.values())
        session.close()
        router.close()
    result["goals"] = {
        "chart_updates_per_s_each_client >= 10": all(r["draws_per_s"] >= 10 for r in result["chart_updates"]),
        "dashboard_cpu < 25 %": result["dashboard_cpu_percent_of_one_core"] < 25.0,
        "action visible in the page < 300 ms": max(
            result["start_latency_ms"]["page_a_ms"]["max"], result["estop_latency_ms"]["page_a_ms"]["max"]
        )
        < 300.0,
    }
    text = json.dumps(result, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The dashboard in a real browser (Playwright driving Debian's Chromium) against a running
simulated stack: `wmr simulator`, `wmr controller` and `wmr dashboard` subprocesses on a
loopback zenoh router.

One test walks the main path (two tabs open, so the shared state is checked too): choose the
eight, start, see the robot move and the error chart update, e-stop (the wheels go to zero
on the wire and on the page), a refused command shows its error, then a one-loop load test
whose per-loop summary is read from the page and whose report downloads. Another checks that
a command's outcome reaches every tab's status box as soon as it is known, without waiting
for the next regular frame. Timing figures are measured in ``bench/bench_dashboard.py``, not
asserted here.

Set ``WMR_UPDATE_SCREENSHOT=1`` to also copy the screenshot to ``docs/images/dashboard.png``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import Tap, free_port, service_alive, stop_process, wait_until

from dashboard.chromium import CHROMIUM, have_chromium, launch_chromium
from services.common.client import query_sync
from wmr import keys
from wmr.messages import StartRequest, WheelCommandMsg

ROBOT = "dashtest"
REPO = Path(__file__).resolve().parents[1]

playwright_sync = pytest.importorskip("playwright.sync_api")
pytestmark = [
    pytest.mark.realtime,  # wall-clock sensitive: `make test` runs these alone
    pytest.mark.slow,
    pytest.mark.skipif(not have_chromium(), reason=f"no Chromium at {CHROMIUM}"),
]


def spawn(args: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", *args], stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=env, cwd=REPO
        )


@contextlib.contextmanager
def running_stack(
    router: str, session: zenoh.Session, tmp_path: Path, dashboard_args: tuple[str, ...] = ()
) -> Iterator[dict[str, Any]]:
    """``wmr simulator``, ``wmr controller`` and ``wmr dashboard DASHBOARD_ARGS``, all alive."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_STATE_HOME": str(tmp_path / "state")}
    common = ["--robot", ROBOT, "--connect", router]
    port = free_port()
    procs = {
        "simulator": spawn(["cli", "simulator", *common, "--disturbance", "realistic"], tmp_path / "sim.log", env),
        "controller": spawn(
            [
                "cli",
                "controller",
                *common,
                "--state-file",
                str(tmp_path / "controller.json"),
                "--pose-source",
                "sim-camera",
            ],
            tmp_path / "controller.log",
            env,
        ),
        "dashboard": spawn(
            ["dashboard", *common, "--port", str(port), "--runs-dir", str(tmp_path / "runs"), *dashboard_args],
            tmp_path / "dashboard.log",
            env,
        ),
    }
    try:
        for name in procs:
            wait_until(functools.partial(service_alive, session, ROBOT, name), 30, f"{name} alive")
        yield {"url": f"http://127.0.0.1:{port}/", "session": session, "dir": tmp_path, "procs": procs}
    finally:
        for p in procs.values():
            stop_process(p)


@pytest.fixture
def dashboard_stack(zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path) -> Iterator[dict[str, Any]]:
    with running_stack(zenoh_router, zenoh_client, tmp_path) as stack:
        yield stack


@pytest.fixture
def slow_frames_stack(zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path) -> Iterator[dict[str, Any]]:
    """The stack with the dashboard's regular frames (charts, status) at 1 Hz and the scene at
    0.5 Hz, so that an update between frames is told apart from one by a frame."""
    with running_stack(zenoh_router, zenoh_client, tmp_path, ("--render-hz", "1", "--scene-hz", "0.5")) as stack:
        yield stack


def pick(page: Any, option: str) -> None:
    """Choose ``option`` in the open dropdown (a Mantine select)."""
    item = page.get_by_role("option", name=option, exact=True)
    item.wait_for()
    item.click(force=True)


def status(page: Any) -> dict[str, str]:
    got: dict[str, str] | None = page.evaluate(
        "() => { const e = document.querySelector('#wmr-status'); return e ? {...e.dataset} : null }"
    )
    return got or {}


CHARTS_JS = """() => {
  const tp = window.__viserTestpoints && window.__viserTestpoints.uplots;
  if (!tp) return null;
  return Object.values(tp).map(v => {
    const u = v.chart;
    return {title: u.root.querySelector('.u-title')?.textContent || '',
            axes: u.axes.map(a => ({label: a.label || '', values: a._values || [], side: a.side, scale: a.scale})),
            strokes: u.series.slice(1).map(s => String(s._stroke || s.stroke)),
            y: [u.scales.y.min, u.scales.y.max],
            labels: u.series.slice(1).map(s => s.label)};
  });
}"""

ERROR_CHART_JS = """() => {
  const tp = window.__viserTestpoints && window.__viserTestpoints.uplots;
  if (!tp) return null;
  for (const v of Object.values(tp)) {
    const u = v.chart;
    if (u.series.length > 1 && u.series[1].label === 'e1') {
      const d = u.data;
      return {n: d[0].length, last: Array.from(d[1]).slice(-5), created: v.createCount};
    }
  }
  return null;
}"""


def test_dashboard_drives_the_stack_from_the_browser(dashboard_stack: dict[str, Any]) -> None:
    sync_playwright = playwright_sync.sync_playwright
    tmp_path: Path = dashboard_stack["dir"]
    tap = Tap(dashboard_stack["session"], ROBOT, {"wheels/cmd": WheelCommandMsg}, time.monotonic)
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
            page, other = ctx.new_page(), ctx.new_page()
            for pg in (page, other):
                pg.bring_to_front()  # a background tab gets no animation frames, which the wait needs
                pg.goto(dashboard_stack["url"])
                pg.wait_for_selector("#wmr-status", timeout=60_000)  # software WebGL on a busy machine: slow
            wait_until(lambda: status(page).get("state") in ("idle", "estop"), 10, "controller status on the page")

            # Choose the eight and start it.
            page.get_by_label("Trajectory", exact=True).click(force=True)
            pick(page, "eight")
            page.get_by_label("amp_x", exact=True).filter(visible=True).wait_for()
            before = status(page)
            chart_before = page.evaluate(ERROR_CHART_JS)
            page.get_by_role("button", name="Start", exact=True).click(force=True)
            wait_until(lambda: status(page).get("state") == "running", 10, "running on the page")
            # Start sends sim/reset, then controller/start; the controller's status can reach the page
            # before the dashboard has the start's reply, so the reply is waited for too.
            wait_until(lambda: status(page).get("replyCmd") == "controller/start", 10, "the start's reply on the page")
            # The run goes on (a loaded machine may be slow to show it: wait, do not sleep).
            wait_until(lambda: float(status(page).get("tRun", 0)) > 1.0, 15, "t_run past 1 s on the page")
            now = status(page)
            moved = abs(float(now["x"]) - float(before["x"])) + abs(float(now["y"]) - float(before["y"]))
            assert moved > 0.05, (before, now)
            chart_now = page.evaluate(ERROR_CHART_JS)
            assert chart_now is not None and chart_now["last"] != chart_before["last"], "the error chart updates"
            assert chart_now["created"] == 1, "the chart is updated, not rebuilt"
            # Charts that read right: x ticks in seconds before now, a unit on every y axis, a colour
            # of its own for each series, latency on its own axis, signed ticks, no debug text.
            charts = page.evaluate(CHARTS_JS)
            assert charts is not None and len(charts) == 5, charts
            for c in charts:
                x_axis, y_axis = c["axes"][0], c["axes"][1]
                assert x_axis["label"] == "s before now" and len(x_axis["values"]) >= 2, c
                assert all(float(v) <= 0 for v in x_axis["values"]), c
                assert y_axis["label"] and y_axis["label"] in c["title"] and len(y_axis["values"]) >= 3, c
                assert len(set(c["strokes"])) == len(c["strokes"]), c  # no two series alike in the legend
                assert all("(dashed)" in lab for lab in c["labels"] if "true" in lab or "meas" in lab), c
            # a negative tick carries its minus: the disturbance chart always spans -0.01..0.01 m/s
            disturbance = next(c for c in charts if c["title"].startswith("disturbance"))
            negative = [v for v in disturbance["axes"][1]["values"] if v.startswith("-")]
            assert negative and all(float(v) < 0 for v in negative), disturbance
            timing = next(c for c in charts if c["title"].startswith("camera"))
            assert [a["label"] for a in timing["axes"]] == ["s before now", "Hz", "ms"]
            assert timing["axes"][2]["side"] == 1  # latency on its own axis, on the right
            body = page.inner_text("body")
            assert "client(s)" not in body and not re.search(r"\bframe \d+", body), "debug text on the page"
            # The other tab sees the same run and the same widget values (shared state).
            assert status(other)["state"] == "running"
            assert other.get_by_label("Trajectory", exact=True).input_value() == "eight"
            close = page.locator("button.mantine-Notification-closeButton")
            for i in range(close.count()):
                close.nth(i).click(force=True)
            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot))
            if os.environ.get("WMR_UPDATE_SCREENSHOT") == "1":
                from PIL import Image  # matplotlib's dependency

                out = REPO / "docs" / "images" / "dashboard.png"
                out.parent.mkdir(parents=True, exist_ok=True)
                with Image.open(shot) as im:  # a 128-colour palette: a third of the size, same look
                    im.convert("RGB").quantize(colors=128).save(out, optimize=True)

            # A script takes over; the page's Start then asks before it replaces the script's run.
            script = StartRequest(trajectory="circle", replace=True, run_id="script-1", origin="script")
            assert query_sync(dashboard_stack["session"], keys.key(ROBOT, "controller/start"), script, timeout=5).ok
            wait_until(lambda: status(page).get("runId") == "script-1", 10, "the script's run on the page")

            # The page follows the robot: the form now shows the script's run, marked running.
            def form_shows_the_scripts_run() -> bool:
                marker = page.evaluate(
                    "() => { const e = document.querySelector('#wmr-run'); return e ? {...e.dataset} : null }"
                )
                return (
                    bool(marker)
                    and marker.get("trajectory") == "circle"
                    and page.get_by_label("Trajectory", exact=True).input_value() == "circle"
                )

            wait_until(form_shows_the_scripts_run, 10, "the Run form showing the script's circle")
            assert "running" in page.locator("#wmr-run").inner_text()
            page.get_by_role("button", name="Start", exact=True).click(force=True)
            dialog = page.get_by_text("Replace the running run?")
            dialog.wait_for(timeout=10_000)
            assert "started by script" in page.get_by_role("dialog").inner_text()
            time.sleep(0.5)
            assert status(page).get("runId") == "script-1"  # nothing replaced while it asks
            page.get_by_role("button", name="Replace it", exact=True).click(force=True)
            wait_until(lambda: status(page).get("runId") not in ("script-1", "", None), 10, "the page's own run")
            assert status(page)["state"] in ("running", "deadman")

            # E-stop: zero commands on the wire and on the page.
            clicked = time.monotonic()
            page.get_by_role("button", name="E-STOP", exact=True).click(force=True)
            wait_until(lambda: status(page).get("state") == "estop", 10, "estop on the page")
            wait_until(lambda: len(tap.messages("wheels/cmd", clicked)) > 3, 10, "commands after the e-stop")
            wait_until(lambda: status(page).get("cmdReason") == "estop", 10, "estop command on the page")
            assert float(status(page)["cmdRight"]) == 0.0 and float(status(page)["cmdLeft"]) == 0.0
            after = tap.messages("wheels/cmd", clicked)
            first = next(i for i, c in enumerate(after) if c.reason == "estop")
            assert all(c.right == 0.0 and c.left == 0.0 and c.reason == "estop" for c in after[first:]), after[first:]
            assert status(other)["state"] == "estop"

            # A refused command shows its reason.
            page.get_by_role("button", name="Start", exact=True).click(force=True)
            page.wait_for_selector("#wmr-error", timeout=10_000)
            assert "emergency stop is active" in page.inner_text("#wmr-error")
            assert "emergency stop is active" in other.inner_text("#wmr-error")

            # Clear, then a one-loop load test of a fast circle.
            page.get_by_role("button", name="Clear e-stop").click(force=True)
            wait_until(lambda: status(page).get("state") == "idle", 10, "idle after clear")
            page.get_by_label("Trajectory", exact=True).click(force=True)
            pick(page, "circle")
            for label, value in (("radius", "0.2"), ("omega", "1.0")):
                box = page.get_by_label(label, exact=True).filter(visible=True)
                box.fill(value)
                box.press("Enter")
            page.get_by_role("tab", name="Load test").click(force=True)
            loops = page.get_by_label("Loops", exact=True)
            loops.fill("1")
            loops.press("Enter")
            page.get_by_role("button", name="Run load test").click(force=True)
            page.wait_for_selector('#wmr-load[data-phase="running"]', timeout=15_000)
            page.wait_for_selector('#wmr-load[data-phase="done"]', timeout=25_000)
            rows = page.locator("#wmr-load tr.loop-row")
            assert rows.count() == 1
            rms, peak = (
                float(rows.first.get_attribute("data-rms-mm") or "nan"),
                float(rows.first.get_attribute("data-max-mm") or "nan"),
            )
            assert 0.0 < rms <= peak < 500.0, (rms, peak)
            with page.expect_download(timeout=10_000) as dl:
                page.get_by_role("button", name="Download report (PNG)").click(force=True)
            target = tmp_path / "downloaded-report.png"
            dl.value.save_as(str(target))
            assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            folders = list((tmp_path / "runs").iterdir())
            assert len(folders) == 1
            assert {"run.mcap", "report.png", "metrics.json", "config.json", "timeseries.csv"} <= {
                p.name for p in folders[0].iterdir()
            }
            if os.environ.get("WMR_UPDATE_SCREENSHOT") == "1":
                from PIL import Image  # matplotlib's dependency

                out = REPO / "docs" / "images" / "dashboard-load.png"
                page.screenshot(path=str(out))
                with Image.open(out) as im:
                    im.convert("RGB").quantize(colors=128).save(out, optimize=True)
        finally:
            browser.close()
        tap.close()


#: Records, in the page, every state of the status box as (controller state, regular frame
#: number), in the order the page showed them: a MutationObserver sees each DOM commit.
STATUS_LOG_JS = """() => {
  window.__statusLog = [];
  const note = () => {
    const e = document.querySelector('#wmr-status');
    if (!e) return;
    const log = window.__statusLog, last = log[log.length - 1];
    const rec = {state: e.dataset.state, frame: Number(e.dataset.frame), reply: e.dataset.replyCmd,
                 t: Math.round(performance.now())};
    if (!last || last.state !== rec.state || last.frame !== rec.frame || last.reply !== rec.reply) log.push(rec);
  };
  const all = {subtree: true, childList: true, attributes: true, characterData: true};
  new MutationObserver(note).observe(document.body, all);
  note();
}"""


def shows(page: Any, state: str, reply_cmd: str | None = None) -> bool:
    """Whether the page's status box shows ``state`` (and the reply to ``reply_cmd``)."""
    st = status(page)
    return st.get("state") == state and (reply_cmd is None or st.get("replyCmd") == reply_cmd)


def test_a_commands_outcome_shows_in_every_tab_before_the_next_frame(slow_frames_stack: dict[str, Any]) -> None:
    """E-stop, clear and start from one tab: each new state appears in both tabs' status box
    between two regular frames (the frame number it carries is the one shown before it), that
    is, pushed when the reply or the controller's new state arrives, not left for the next
    frame (a second away here) or scene update."""
    sync_playwright = playwright_sync.sync_playwright
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            pages = []
            for _ in range(2):
                ctx = browser.new_context(viewport={"width": 1280, "height": 800})
                pg = ctx.new_page()
                pg.goto(slow_frames_stack["url"])
                pg.wait_for_selector("#wmr-status", timeout=60_000)  # software WebGL on a busy machine: slow
                pages.append(pg)
            page = pages[0]
            for pg in pages:
                wait_until(functools.partial(shows, pg, "idle"), 10, "idle on the page")
                pg.evaluate(STATUS_LOG_JS)
            # A page busy drawing WebGL in software can apply a push and the next frame in one
            # go, or take a click seconds late: on a loaded machine one cycle in a few can look
            # "late". The property holds if one cycle of three shows every push between frames.
            failures: list[Any] = []
            for _attempt in range(3):
                late = []
                for label, want, cmd in (
                    ("E-STOP", "estop", "controller/estop"),
                    ("Clear e-stop", "idle", "controller/clear"),
                    ("Start", "running", "controller/start"),
                ):
                    marks = [pg.evaluate("() => window.__statusLog.length") for pg in pages]
                    page.get_by_role("button", name=label, exact=True).click(force=True)
                    for pg, mark in zip(pages, marks, strict=True):
                        wait_until(functools.partial(shows, pg, want, cmd), 10, f"{want} after {cmd} on the page")
                        log: list[dict[str, Any]] = pg.evaluate("() => window.__statusLog")
                        new = log[mark:]
                        first = next(i for i, r in enumerate(new) if r["state"] == want)
                        if new[first]["frame"] != log[mark + first - 1]["frame"]:  # came with a regular frame
                            late.append((label, log[mark - 1 :]))
                if not late:
                    break
                failures.append(late)
            else:
                raise AssertionError(f"every cycle had a command shown only with a regular frame: {failures}")
        finally:
            browser.close()

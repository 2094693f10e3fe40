"""The dashboard an operator trusts, in a real browser (Playwright driving Debian's Chromium)
against the simulated stack with the serial link: `wmr simulator --serial` (the emulated MCU
on a pty), `wmr motor-bridge`, `wmr controller` and `wmr dashboard`, on a loopback router.

* a run started from the shell (`wmr experiment --live --trajectory eight --param lambda1=3`)
  shows in a freshly opened page, its trajectory and gain in the Run form (how soon is
  printed: a figure, not a bound);
* the Health tab shows the bridge's link connected, with frames counted;
* the Runs tab lists runs the CLI made, and comparing two draws both.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import free_port, service_alive, stop_process, wait_until, wmr_command

from dashboard.chromium import CHROMIUM, have_chromium, launch_chromium

ROBOT = "dashop"
REPO = Path(__file__).resolve().parents[1]

playwright_sync = pytest.importorskip("playwright.sync_api")
pytestmark = [
    pytest.mark.realtime,  # wall-clock sensitive: `make test` runs these alone
    pytest.mark.slow,
    pytest.mark.skipif(not have_chromium(), reason=f"no Chromium at {CHROMIUM}"),
]


def spawn(args: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen(wmr_command(*args), stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=env, cwd=REPO)


@pytest.fixture
def stack(zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path) -> Iterator[dict[str, Any]]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_STATE_HOME": str(tmp_path / "state")}
    common = ["--robot", ROBOT, "--connect", zenoh_router]
    runs = tmp_path / "runs"
    for ctrl in ("dob", "kanayama"):  # two runs the CLI made, in the dashboard's results folder
        done = subprocess.run(
            wmr_command("experiment", "--trajectory", "circle", "--traj-param", "omega=0.5", "--duration-s", "30",
                        "--settle-s", "10", "--controller", ctrl, "--out", str(runs / f"cli-{ctrl}"), "-q"),
            capture_output=True, text=True, timeout=120, cwd=REPO,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
    link = tmp_path / "mcu"
    port = free_port()
    state = ["--state-file", str(tmp_path / "controller.json"), "--pose-source", "sim-camera"]
    procs = {
        "simulator": spawn(["simulator", *common, "--serial", "--pty-link", str(link)], tmp_path / "sim.log", env),
        "controller": spawn(["controller", *common, *state], tmp_path / "controller.log", env),
        "dashboard": spawn(
            ["dashboard", *common, "--port", str(port), "--runs-dir", str(runs)], tmp_path / "dashboard.log", env
        ),
    }
    try:
        wait_until(link.exists, 30, "the emulated MCU's pty")
        procs["motor-bridge"] = spawn(["motor-bridge", *common, "--port", str(link)], tmp_path / "bridge.log", env)
        for name in procs:
            wait_until(lambda name=name: service_alive(zenoh_client, ROBOT, name), 30, f"{name} alive")
        yield {"url": f"http://127.0.0.1:{port}/", "router": zenoh_router, "dir": tmp_path, "runs": runs}
    finally:
        for p in procs.values():
            stop_process(p)


@contextlib.contextmanager
def page_of(url: str) -> Iterator[Any]:
    with playwright_sync.sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(url)
            page.wait_for_selector("#wmr-status", timeout=60_000)  # software WebGL on a busy machine: slow
            yield page
        finally:
            browser.close()


def keep(page: Any, name: str) -> None:
    """With WMR_UPDATE_SCREENSHOT=1: the page as docs/images/dashboard-NAME.png (128 colours)."""
    if os.environ.get("WMR_UPDATE_SCREENSHOT") != "1":
        return
    from PIL import Image  # matplotlib's dependency

    with contextlib.suppress(Exception):  # a notification may be gone meanwhile
        for i in range(page.locator("button.mantine-Notification-closeButton").count()):
            page.locator("button.mantine-Notification-closeButton").nth(i).click(force=True)
    shot = REPO / "docs" / "images" / f"dashboard-{name}.png"
    page.screenshot(path=str(shot))
    with Image.open(shot) as im:
        im.convert("RGB").quantize(colors=128).save(shot, optimize=True)


def dataset(page: Any, selector: str) -> dict[str, str]:
    got: dict[str, str] | None = page.evaluate(
        f"() => {{ const e = document.querySelector('{selector}'); return e ? {{...e.dataset}} : null }}"
    )
    return got or {}


def test_a_run_from_the_shell_shows_in_a_fresh_page(stack: dict[str, Any], tmp_path: Path) -> None:
    live = subprocess.Popen(
        wmr_command("experiment", "--live", "--robot", ROBOT, "--connect", stack["router"], "--trajectory", "eight",
                    "--param", "lambda1=3", "--duration-s", "40", "--settle-s", "5", "--out", str(tmp_path / "live"),
                    "-q"),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        with page_of(stack["url"]) as warm:  # the dashboard learns the run; then a page opens afresh
            wait_until(lambda: dataset(warm, "#wmr-run").get("trajectory") == "eight", 30, "the run on the page")
        with page_of(stack["url"]) as page:
            opened = time.monotonic()

            def form_shows_it() -> bool:
                if dataset(page, "#wmr-run").get("trajectory") != "eight":
                    return False
                lam = page.get_by_label("lambda1", exact=True).filter(visible=True)
                return page.get_by_label("Trajectory", exact=True).input_value() == "eight" and (
                    lam.count() == 1 and float(lam.input_value()) == 3.0
                )

            wait_until(form_shows_it, 10, "eight and lambda1 = 3 in the Run form")
            # How soon is a figure, not a test bound (a shared machine stalls a page for seconds
            # now and then): printed here, 0.7 s on a quiet machine, 4 s once on a busy one.
            print(f"a run from the shell in a fresh page's form after {time.monotonic() - opened:.2f} s")
            assert "running" in page.locator("#wmr-run").inner_text()
            keep(page, "run")
            # the 2D view: the map in the Robot box, drawn from the same state
            page.get_by_label("2D view (no 3D)", exact=True).check(force=True)
            page.locator("#wmr-map svg polyline.path").wait_for(timeout=10_000)
            assert page.locator("#wmr-map svg polygon.robot").count() == 1
            time.sleep(1.0)
            keep(page, "2d")
            page.get_by_label("2D view (no 3D)", exact=True).uncheck(force=True)
    finally:
        live.send_signal(signal.SIGINT)
        try:
            live.wait(60)
        except subprocess.TimeoutExpired:
            live.kill()
            live.wait()
        if live.stderr is not None:
            live.stderr.close()


def test_the_health_tab_shows_the_bridge_connected_with_frames(stack: dict[str, Any]) -> None:
    with page_of(stack["url"]) as page:
        page.get_by_role("tab", name="Health").click(force=True)

        def connected_with_frames() -> bool:
            if dataset(page, "#wmr-link").get("state") != "connected":
                return False
            text = page.locator("#wmr-link").inner_text()
            return "frames in" in text and int(text.split(" frames in")[0].split()[-1]) > 0

        wait_until(connected_with_frames, 20, "the bridge connected, frames counted, in the Health tab")
        assert page.locator("#wmr-link").is_visible()
        keep(page, "health")


def test_the_runs_tab_lists_the_cli_runs_and_compares_two(stack: dict[str, Any]) -> None:
    with page_of(stack["url"]) as page:
        page.get_by_role("tab", name="Runs").click(force=True)
        for name in ("cli-dob", "cli-kanayama"):
            box = page.get_by_label(f"{name} (", exact=False).filter(visible=True)
            box.first.wait_for(timeout=10_000)
            box.first.check(force=True)
        page.get_by_role("button", name="Compare the ticked runs", exact=True).click(force=True)
        table = page.locator("#wmr-compare")
        table.wait_for(timeout=20_000)
        text = table.inner_text()
        assert "cli-dob (dob circle)" in text and "cli-kanayama (kanayama circle)" in text
        # the figure: an image in the tab, drawn with both runs' colours (C0 blue, C1 orange)
        img = page.locator("img").filter(visible=True).last
        img.wait_for(timeout=10_000)
        shot = stack["dir"] / "compare-in-page.png"
        img.screenshot(path=str(shot))
        import numpy as np
        from PIL import Image

        with Image.open(shot) as im:
            px = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
        for rgb in ((31, 119, 180), (255, 127, 14)):
            assert (np.abs(px - rgb).sum(axis=1) < 60).sum() > 50, rgb
        keep(page, "runs")

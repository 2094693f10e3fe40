"""The dashboard's load test is the shared live run (services.common.live_run.LiveRun), here
against a real simulator and controller: the same files as ``wmr experiment --live``, per-loop
figures, and a Stop from another client ends it early with what was recorded kept."""

from __future__ import annotations

import asyncio
import functools
import json
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import free_port, service_alive, spawn_wmr, stop_process, wait_until

from dashboard.app import dashboard
from dashboard.config import DashboardConfig
from dashboard.load_test import LoadTestRequest
from dashboard.ui import Ui
from services.common.client import query_sync
from services.common.node import ZenohSettings, serve
from wmr import keys
from wmr.messages import StopRequest

pytestmark = [pytest.mark.realtime, pytest.mark.slow]

ROBOT = "dashload"
FAST_CIRCLE = {"radius": 0.2, "omega": 1.0}  #: one loop in 2 pi s


async def wait_for(cond: Any, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


async def test_a_load_test_is_the_live_run_and_a_stop_elsewhere_ends_it(
    zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path
) -> None:
    common = ["--robot", ROBOT, "--connect", zenoh_router]
    procs = [
        spawn_wmr(["simulator", *common], tmp_path / "sim.log"),
        spawn_wmr(
            ["controller", *common, "--state-file", str(tmp_path / "c.json"), "--pose-source", "sim-camera"],
            tmp_path / "controller.log",
        ),
    ]
    cfg = DashboardConfig(port=free_port(), runs_dir=tmp_path / "runs", render_hz=5.0)
    got: list[Ui] = []
    stop = asyncio.Event()
    task = asyncio.ensure_future(
        serve("dashboard", ROBOT, ZenohSettings(connect=(zenoh_router,)), lambda n: dashboard(n, cfg, got.append), stop)
    )
    try:
        for name in ("simulator", "controller"):
            alive = functools.partial(service_alive, zenoh_client, ROBOT, name)
            await asyncio.to_thread(wait_until, alive, 30, name)
        await wait_for(lambda: bool(got), 20, "dashboard serving")
        dash = got[0].dash
        await wait_for(lambda: dash.state.services.get("controller") and dash.state.simulated, 10, "liveliness")
        await wait_for(lambda: dash.state.current_pose_rate(time.time(), 1.0) > 5, 10, "poses")

        req = LoadTestRequest("circle", FAST_CIRCLE, "dob", {}, payload_kg=2.0, disturbance="realistic", loops=1)
        await dash.load_test(req)
        load = dash.state.load
        assert load is not None and load.phase == "done", load and load.message
        folder = Path(load.folder)
        assert {"run.mcap", "report.png", "metrics.json", "config.json", "timeseries.csv"} <= {
            p.name for p in folder.iterdir()
        }
        metrics = json.loads((folder / "metrics.json").read_text())
        assert len(metrics["per_loop"]) == 1 and not metrics["interrupted"]
        assert metrics["loops_requested"] == 1 and metrics["run_id"] in dash.own_runs
        config = json.loads((folder / "config.json").read_text())
        assert config["live"]["source"] == "dashboard load test" and config["live"]["simulated"]
        assert config["disturbance"]["name"] == "realistic" and config["load_kg"] == 2.0

        # A Stop from another client ends the next one early; the files are written all the same.
        task2 = asyncio.ensure_future(dash.load_test(LoadTestRequest("circle", FAST_CIRCLE, "dob", {}, 0.0, "none", 3)))

        def second_running() -> bool:
            now = dash.state.load
            return now is not None and now is not load and now.phase == "running"

        await wait_for(second_running, 15, "second run")
        await asyncio.sleep(1.5)
        reply = await asyncio.to_thread(
            query_sync, zenoh_client, keys.key(ROBOT, "controller/stop"), StopRequest(), timeout=3.0
        )
        assert reply.ok, reply.error
        await asyncio.wait_for(task2, 20)
        second = dash.state.load
        assert second is not None and second.phase == "done", second and second.message
        assert second.interrupted and second.loops_text().startswith("interrupted after")
        metrics = json.loads((Path(second.folder) / "metrics.json").read_text())
        assert metrics["interrupted"] and "left the run" in metrics["interrupt_cause"]
    finally:
        stop.set()
        await asyncio.wait_for(task, 15)
        for p in procs:
            stop_process(p)

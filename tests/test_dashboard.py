"""The dashboard without a browser: its pure state (ring buffers, resampling, rates, per-loop
accounting) and its zenoh wiring against a real loopback router with fake publishers and a
fake controller."""

from __future__ import annotations

import asyncio
import math
import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import free_port

from dashboard.app import dashboard
from dashboard.config import DashboardConfig
from dashboard.service import Dashboard
from dashboard.state import DashboardState, LoopStats, Ring, rate_hz, resample, sample_path, tidy, time_grid
from dashboard.ui import Ui
from dashboard.widgets import gain_fields
from services.common.node import ZenohSettings, serve
from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import (
    CommandReply,
    ControllerStatusMsg,
    Empty,
    PoseMsg,
    Reference,
    SimTruth,
    WheelCommandMsg,
    WheelState,
    decode,
    encode,
)
from wmr.metrics import compute_metrics
from wmr.model import slip_disturbance, tracking_error
from wmr.sim import COLUMNS, RunResult
from wmr.trajectories import make_trajectory
from wmr.types import Pose

# --- pure state -------------------------------------------------------------------------------


def test_ring_keeps_the_newest_rows_oldest_first() -> None:
    r = Ring(4, 2)
    assert r.rows().shape == (0, 2) and r.last() is None
    for i in range(6):
        r.append(float(i), 10.0 * i)
    assert len(r) == 4 and r.total == 6
    assert r.rows()[:, 0].tolist() == [2.0, 3.0, 4.0, 5.0]
    assert r.since(3.5)[:, 1].tolist() == [40.0, 50.0]
    last = r.last()
    assert last is not None and last.tolist() == [5.0, 50.0]
    with pytest.raises(ValueError):
        r.append(1.0)
    r.clear()
    assert len(r) == 0


def test_resample_interpolates_and_leaves_gaps_as_nan() -> None:
    rows = np.array([[0.0, 0.0], [1.0, 10.0], [2.0, 20.0], [5.0, 50.0]])
    grid = np.array([-2.0, 0.5, 1.5, 3.5, 5.0, 8.0])
    (y,) = resample(rows, grid, max_gap=0.6)
    assert np.isnan(y[0]) and np.isnan(y[3]) and np.isnan(y[5])  # before, inside the gap, after
    assert y[1] == pytest.approx(5.0) and y[2] == pytest.approx(15.0) and y[4] == pytest.approx(50.0)
    (empty,) = resample(np.zeros((0, 2)), grid, 1.0)
    assert np.isnan(empty).all()


def test_time_grid_is_stable_between_frames() -> None:
    a = time_grid(1000.03, 10.0, 100)
    b = time_grid(1000.05, 10.0, 100)
    assert a.size == 100 and np.allclose(a, b)  # same 0.1 s cell: the same samples
    assert a[-1] <= 1000.05 and a[-1] - a[0] == pytest.approx(9.9)


def test_tidy_never_starts_a_series_with_nan() -> None:
    x = np.arange(5.0)
    late = np.array([np.nan, np.nan, 1.0, 2.0, 3.0])
    full = np.array([9.0, 8.0, 7.0, 6.0, 5.0])
    none = np.full(5, np.nan)
    tx, a, b, c = tidy(x, (full, late, none))
    assert tx.tolist() == x.tolist()  # the whole window, on every chart
    assert a.tolist() == full.tolist()
    assert b[0] == 1.0 and np.isnan(b[1]) and b[2:].tolist() == [1.0, 2.0, 3.0]  # an isolated first point
    assert c[0] == 9.0 and np.isnan(c[1:]).all()  # one finite value that does not widen the range
    tx, a = tidy(x, (none,))
    assert tx.size == 1 and a.tolist() == [0.0]


def test_rates() -> None:
    assert rate_hz(np.array([0.0, 0.1, 0.2, 0.3])) == pytest.approx(10.0)
    assert rate_hz(np.array([1.0])) == 0.0
    s = DashboardState()
    t0 = 1_000_000.0
    for k in range(90):
        s.on_pose(PoseMsg(stamp=t0 + k / 30.0, seq=k, x=0.1 * k))
    assert s.current_pose_rate(t0 + 89 / 30.0 + 1e-6) == pytest.approx(30.0, abs=1.0)
    last = s.pose_rate.last()
    assert last is not None and last[1] == pytest.approx(30.0, rel=1e-6)
    # The latency is the camera's, as the controller measured it from the stamps: with its
    # estimator a command answers no pose (it is for the instant it was made).
    s.on_cmd(WheelCommandMsg(stamp=t0 + 3.02, right=1.0, left=1.0, pose_stamp=t0 + 3.02))
    assert s.latency.last() is None
    s.on_status(ControllerStatusMsg(stamp=t0 + 3.02, state="running", estimator="ekf", pose_latency=0.066))
    lat = s.latency.last()
    assert lat is not None and lat[1] == pytest.approx(66.0)


def test_loop_stats_match_compute_metrics_per_loop() -> None:
    period, loops = 2.0, 3
    t = np.arange(0.0, period * loops + 0.5, 1 / 30)
    e = 0.01 + 0.005 * np.sin(3 * t) + 0.002 * (t // period)
    stats = LoopStats(period, loops)
    for ti, ei in zip(t, e, strict=True):
        stats.add(float(ti), float(ei))
    data = np.zeros((t.size, len(COLUMNS)))
    data[:, COLUMNS.index("t")] = t
    data[:, COLUMNS.index("e_norm")] = e
    metrics = compute_metrics(RunResult(data, 1.0, True, {}, period=period), 0.0, 10.0)
    ours = stats.summary()
    assert [r["loop"] for r in ours] == [1, 2, 3] == [r["loop"] for r in metrics["per_loop"]]
    for a, b in zip(ours, metrics["per_loop"], strict=True):
        assert a["rms_error_m"] == pytest.approx(b["rms_error_m"])
        assert a["max_error_m"] == pytest.approx(b["max_error_m"])
        assert a["complete"]
    assert stats.progress == 1.0 and stats.current_loop == 3
    stats.add(math.nan, 1.0)  # ignored
    assert len(stats.summary()) == 3


def test_state_follows_a_run_and_computes_the_true_disturbance() -> None:
    s = DashboardState()
    t0 = 2_000_000.0
    traj = make_trajectory("eight", omega=0.2)
    run = s.set_run({"t0": t0, "trajectory": traj.params(), "controller": {"name": "dob", "lambda1": 2.0}})
    assert run.period == pytest.approx(2 * math.pi / 0.2)
    assert run.path.shape == (400, 2) and run.path[:, 0].max() == pytest.approx(1.0, abs=1e-3)
    s.on_status(
        ControllerStatusMsg(stamp=t0 + 1.0, state="running", trajectory="eight", t_run=0.99, pose_stamp=t0 + 0.99)
    )
    assert s.run is run, "the status of our own run keeps its parameters"
    tr = SimTruth(stamp=t0 + 1.0, t_sim=1.0, x=0.1, y=0.05, theta=0.3, right=1.0, left=2.0,
                  gamma_dot_right=0.01, gamma_dot_left=-0.02, eta_dot=0.005)  # fmt: skip
    s.on_truth(tr)
    te1, te2, _, _ = tracking_error(Pose(tr.x, tr.y, tr.theta), traj.sample(1.0))
    want = slip_disturbance(te1, te2, 0.01, -0.02, 0.005, s.robot.b)
    last = s.d_true.last()
    assert last is not None and last[1:].tolist() == pytest.approx(list(want))
    # A run started elsewhere: t0 from its status, path from the reference trace.
    s.on_status(ControllerStatusMsg(stamp=t0 + 50, state="running", trajectory="circle", t_run=3.0, pose_stamp=t0 + 49))
    assert s.run is not run and s.run is not None and s.run.t0 == pytest.approx(t0 + 46) and s.run.traj is None


def test_charts_share_one_time_axis() -> None:
    s = DashboardState()
    now = 3_000_000.0
    for k in range(300):
        t = now - 10 + k / 30
        s.on_status(
            ControllerStatusMsg(stamp=t, state="running", e1=0.001 * k, e2=-0.001, slip_v=-0.002, slip_lat=0.001)
        )
        s.on_truth(SimTruth(stamp=t, t_sim=t - now + 10, x=0.0, y=0.0, theta=0.0, right=1.0, left=1.0,
                            gamma_dot_right=-0.004, gamma_dot_left=-0.002, eta_dot=0.001))  # fmt: skip
        s.on_cmd(WheelCommandMsg(stamp=t, right=1.0, left=2.0, pose_stamp=t - 0.01))
        s.on_pose(PoseMsg(stamp=t - 0.01, x=0.01 * k))
    for k in range(1000):
        s.on_wheels(WheelState(stamp=now - 10 + k / 100, right=1.0, left=2.0))
    charts = s.charts(now, 20.0, 200)
    assert set(charts) == {"error", "disturbance", "wheels", "timing", "slip"}
    for data in charts.values():
        assert len({a.size for a in data}) == 1 and data[0].size <= 200
        assert all(np.isfinite(a[0]) for a in data)
        assert data[0].max() <= 0.0 and data[0].min() >= -20.0
    x, e1, _ = charts["error"]
    assert x[0] <= -19.8  # the whole window, the 10 s with no data before too (an empty stretch)
    assert np.isnan(e1[1 : int(np.searchsorted(x, -10.6))]).all()
    assert np.nanmax(e1) == pytest.approx(299.0, abs=5.0)  # mm
    _, v_est, lat_est, v_true, lat_true = charts["slip"]
    assert np.nanmax(v_est) == pytest.approx(-0.002) and np.nanmax(lat_est) == pytest.approx(0.001)
    assert np.nanmax(v_true) == pytest.approx(-0.003) and np.nanmax(lat_true) == pytest.approx(0.001)
    trail = s.trail(now, 5.0, 50)
    assert trail.shape == (50, 2) and trail[-1, 0] == pytest.approx(2.99)


def test_an_interrupted_load_test_says_how_long_it_ran_and_errors_name_the_buttons() -> None:
    from dashboard.page_text import for_the_page
    from dashboard.state import LoadTest

    load = LoadTest(trajectory="circle", controller="dob", payload_kg=0, disturbance="none", loops=2, duration_s=62.8)
    assert load.loops_text() == "2 loops"
    load.interrupted, load.ran_s = True, 6.04
    assert load.loops_text() == "interrupted after 6.0 s of 2 loops (62.8 s)"
    text = for_the_page("emergency stop is active: send controller/clear before controller/start")
    assert text.startswith("emergency stop is active: press Clear e-stop")


def test_the_link_is_what_the_bridge_reports() -> None:
    from dashboard.page_text import link_text
    from wmr.messages import BridgeHealth

    s = DashboardState()
    assert link_text(s, 100.0).startswith("n/a")
    s.on_bridge(BridgeHealth(stamp=99.0, state="connected", rtt_ms=1.25, reconnects=2, crc_errors=3,
                             feedback_rejected=4, frames_rx=500, frames_tx=120), now=99.5)  # fmt: skip
    text = link_text(s, 100.0)
    assert text.startswith("connected, 500 frames in, 120 out, rtt 1.2 ms")
    assert "2 reconnect(s)" in text and "3 CRC error(s)" in text
    assert "4 feedback frame(s) rejected" in text
    assert link_text(s, 103.0).startswith("stale: last report 4 s ago (connected)")


def test_the_health_tab_shows_the_camera_and_the_estimator() -> None:
    from dashboard.page_text import camera_text, health_text
    from wmr.messages import CameraStats

    s = DashboardState()
    assert camera_text(s, 100.0).startswith("n/a")
    s.on_camera(CameraStats(stamp=99.0, poses=60, rate_hz=29.9, latency=0.021, latency_p95=0.034, window=2.0), 99.5)
    want = "29.9 poses/s, latency 21 ms (p95 34 ms), noise: measured once the marker stands still"
    assert camera_text(s, 100.0) == want
    s.on_camera(CameraStats(stamp=101.0, rate_hz=30.0, latency=0.02, latency_p95=0.03, static=True, noise_m=0.00031,
                            noise_rad=0.0052), 101.5)  # fmt: skip
    s.on_camera(CameraStats(stamp=103.0, rate_hz=30.0, latency=0.02, latency_p95=0.03), 103.5)  # moving again
    assert camera_text(s, 104.0).endswith("noise 0.31 mm / 0.0052 rad")  # the last figure measured
    assert camera_text(s, 110.0).startswith("stale: last report 6 s ago")
    s.on_status(ControllerStatusMsg(stamp=104.0, state="running", estimator="ekf", poses_rejected=3,
                                    estimator_reinits=1, poses_refused=2))  # fmt: skip
    text = health_text(s, 104.0, 0)
    assert 'id="wmr-camera"' in text and "29.9" not in text and "30.0 poses/s" in text
    assert "ekf: 3 pose(s) refused by its gate, 1 re-init(s), 2 untrusted pose(s) refused" in text


def test_sample_path_of_waypoints_spans_them() -> None:
    wp = make_trajectory("waypoints", t=[0, 4, 8], x=[0, 1, 2], y=[0, 1, 0])
    path = sample_path(wp, 50)
    assert path[0].tolist() == [0.0, 0.0] and path[-1].tolist() == pytest.approx([2.0, 0.0])


def test_gain_fields_are_the_laws_numbers() -> None:
    assert set(gain_fields("dob")) == {"lambda1", "lambda2", "L1", "L2", "delta"}
    assert "r" not in gain_fields("kanayama") and gain_fields("kanayama")


# --- the page's updates, without a browser ----------------------------------------------------


def test_scene_skips_still_nodes_and_holds_after_a_command(tmp_path: Any) -> None:
    """A node that barely moved is not sent again; a pressed command button holds scene
    updates for ``scene_hold_s``; a reply is pushed to the status box without a frame."""
    import types

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        node: Any = types.SimpleNamespace(rejected={}, robot="scene")
        dash = Dashboard(node, DashboardConfig(runs_dir=tmp_path, scene_hz=4.0, scene_hold_s=0.5))
        ui = Ui(server, dash)
        s, t = dash.state, time.time() - 10.0  # frames in the past, then the hold from now

        def frame_with_pose(at: float, x: float, theta: float = 0.1) -> None:
            s.on_pose(PoseMsg(stamp=at, x=x, y=0.2, theta=theta))
            ui.render(at)

        frame_with_pose(t, 0.5)
        assert tuple(ui.robot.position) == pytest.approx((0.5, 0.2, 0.02))
        frame_with_pose(t + 1, 0.5005)  # pose noise: not worth a 3D render
        assert tuple(ui.robot.position) == pytest.approx((0.5, 0.2, 0.02))
        frame_with_pose(t + 2, 0.5005, theta=0.2)  # but a turn is
        assert ui.robot.wxyz[3] == pytest.approx(math.sin(0.1))
        frame_with_pose(t + 3, 0.52)
        assert ui.robot.position[0] == pytest.approx(0.52)

        frame = ui.frame
        ui.hold_scene()  # what a command button does first
        held = ui.scene_held_until
        assert held >= time.time() + 0.4
        frame_with_pose(held - 0.1, 0.7)
        assert ui.robot.position[0] == pytest.approx(0.52), "no scene update while held"
        frame_with_pose(held + 0.01, 0.7)
        assert ui.robot.position[0] == pytest.approx(0.7), "and the scene catches up after"
        assert ui.frame == frame + 2

        s.on_status(ControllerStatusMsg(stamp=held, state="estop", reason="e-stop from the dashboard"))
        dash.refuse("controller/start", "emergency stop is active")
        ui.render_status(held + 0.02)
        assert ui.frame == frame + 2, "a push is not a frame"
        assert 'data-state="estop"' in ui.status_html.content
        assert "emergency stop is active" in ui.status_html.content
    finally:
        server.stop()


def test_the_form_s_path_is_previewed_until_a_run_goes_and_the_trail_starts_with_each_run(tmp_path: Any) -> None:
    """Before Start the scene shows the Run form's path and where a reset puts the robot; a
    form that makes no trajectory clears it; a run hides it (its own path is drawn), and the
    trail holds only the poses since the run's start."""
    import types

    import viser

    from dashboard.load_test import INITIAL_OFFSET
    from wmr.config import initial_pose
    from wmr.trajectories import make_trajectory

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        node: Any = types.SimpleNamespace(rejected={}, robot="scene")
        dash = Dashboard(node, DashboardConfig(runs_dir=tmp_path, scene_hz=60.0))
        ui = Ui(server, dash)
        s, t = dash.state, time.time()
        ui.render(t)
        pv = s.preview
        assert pv is not None and pv.trajectory == "circle" and ui.scene.preview.visible
        p0 = initial_pose(make_trajectory("circle"), INITIAL_OFFSET)
        assert tuple(ui.scene.preview_start.position[:2]) == pytest.approx((p0.x, p0.y))
        assert ui.scene.preview_start.visible

        ui.traj_dd.value = "eight"
        ui.callbacks.preview()  # what the dropdown's callback does
        ui.render(t + 0.1)
        assert s.preview is not None and s.preview.trajectory == "eight" and s.preview.version > pv.version
        drawn = np.asarray(ui.scene.preview.points)
        want = initial_pose(make_trajectory("eight"), INITIAL_OFFSET)
        assert tuple(ui.scene.preview_start.position[:2]) == pytest.approx((want.x, want.y))
        assert drawn.shape[0] > 50 and np.abs(drawn[:, :, 0]).max() == pytest.approx(1.0, abs=0.02)  # amp_x 1 m

        ui.traj_inputs["eight"]["amp_x"].value = -1.0  # no such trajectory: no preview
        ui.callbacks.preview()
        assert s.preview is None

        # a run: no preview, its own path, and a trail from its start on
        for k in range(20):
            s.on_pose(PoseMsg(stamp=t + 0.2 + 0.05 * k, x=0.01 * k, y=0.0, theta=0.0))
        ui.traj_inputs["eight"]["amp_x"].value = 1.0
        ui.callbacks.preview()
        t0 = t + 0.7  # the run starts after 10 of those poses
        s.set_run({"t0": t0, "trajectory": {"name": "eight"}, "controller": {"name": "dob"}})
        s.on_status(ControllerStatusMsg(stamp=t + 1.2, state="running", trajectory="eight", pose_stamp=t + 1.2,
                                        t_run=t + 1.2 - t0))  # fmt: skip
        ui.render(t + 1.3)
        assert not ui.scene.preview.visible and not ui.scene.preview_start.visible
        trail = s.trail(t + 1.3, 60.0, 50)
        assert trail[:, 0].min() == pytest.approx(0.10)  # nothing from before t0
    finally:
        server.stop()


def test_the_run_form_shows_the_running_run_and_edits_stay_a_draft(tmp_path: Any) -> None:
    """When a run goes (whoever started it), the Run form shows its trajectory, parameters, law
    and gains, marked running; an edit then stays until another run starts."""
    import types

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        node: Any = types.SimpleNamespace(rejected={}, robot="form")
        dash = Dashboard(node, DashboardConfig(runs_dir=tmp_path))
        ui = Ui(server, dash)
        s, t = dash.state, time.time()
        ui.render(t)
        assert 'data-running="0"' in ui.run_html.content
        s.set_run({"t0": t, "trajectory": {"name": "eight", "amp_x": 0.8, "omega": 0.2},
                   "controller": {"name": "kanayama", "kx": 4.0}})  # fmt: skip
        s.on_status(ControllerStatusMsg(stamp=t + 0.5, state="running", trajectory="eight", controller="kanayama",
                                        pose_stamp=t + 0.5, t_run=0.5))  # fmt: skip
        ui.render(t + 0.6)
        assert ui.traj_dd.value == "eight" and ui.traj_inputs["eight"]["amp_x"].value == 0.8
        assert ui.traj_inputs["eight"]["omega"].value == 0.2 and ui.traj_folders["eight"].visible
        assert ui.ctrl_dd.value == "kanayama" and ui.gain_inputs["kanayama"]["kx"].value == 4.0
        assert 'data-running="1"' in ui.run_html.content and "eight (amp_x 0.8" in ui.run_html.content
        ui.traj_inputs["eight"]["amp_x"].value = 0.5  # a draft
        ui.render(t + 0.7)
        assert ui.traj_inputs["eight"]["amp_x"].value == 0.5
        s.set_run({"t0": t + 1, "trajectory": {"name": "circle", "radius": 0.7}, "controller": {"name": "dob"}})
        s.on_status(ControllerStatusMsg(stamp=t + 1.5, state="running", trajectory="circle", controller="dob",
                                        pose_stamp=t + 1.5, t_run=0.5))  # fmt: skip
        ui.render(t + 1.6)
        assert ui.traj_dd.value == "circle" and ui.traj_inputs["circle"]["radius"].value == 0.7
        s.on_status(ControllerStatusMsg(stamp=t + 2, state="idle"))
        ui.render(t + 2.1)
        assert 'data-running="0"' in ui.run_html.content
    finally:
        server.stop()


def test_the_runs_tab_lists_opens_and_compares_the_results_folder(tmp_path: Any) -> None:
    """Every run in --runs-dir (a campaign's folder with runs inside too), newest first; Open
    shows a run's report and per-loop table, Compare overlays the ticked runs; wrong use is
    said in the tab."""
    import json
    import os
    import types

    import viser

    from wmr.config import ExperimentConfig
    from wmr.experiment import run_experiment

    runs = tmp_path / "runs"
    for i, (ctrl, where) in enumerate([("dob", "load-1"), ("kanayama", "campaign/kanayama")]):
        cfg = ExperimentConfig(controller=ctrl, trajectory="circle", trajectory_params={"omega": 0.5},
                               duration=30.0, settle_s=10.0)  # fmt: skip
        run_experiment(cfg, runs / where, title=ctrl)
        os.utime(runs / where / "metrics.json", (1e9 + i, 1e9 + i))  # the kanayama run is the newer
    (runs / "notes").mkdir()  # not a run: left out
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        node: Any = types.SimpleNamespace(rejected={}, robot="runs")
        ui = Ui(server, Dashboard(node, DashboardConfig(runs_dir=runs)))
        tab = ui.runs
        assert [f.name for f in tab.boxes] == ["kanayama", "load-1"]
        assert next(iter(tab.boxes.values())).label.startswith("campaign/kanayama (")
        tab.compare()
        assert "tick two runs or more" in tab.info_html.content and not tab.image.visible
        for box in tab.boxes.values():
            box.value = True
        tab.compare()
        assert tab.image.visible and tab.image.image.shape[0] > 300
        assert "kanayama (kanayama circle)" in tab.info_html.content and "load-1 (dob circle)" in tab.info_html.content
        tab.boxes[runs / "campaign" / "kanayama"].value = False
        tab.open()
        m = json.loads((runs / "load-1" / "metrics.json").read_text())
        assert 'data-run="load-1"' in tab.info_html.content
        assert f"{1000 * m['per_loop'][0]['rms_error_m']:.2f}" in tab.info_html.content
        assert tab.image.visible and tab.image.image.shape[1] > 500  # its report.png
        (runs / "load-1" / "timeseries.csv").write_text("nothing,useful\n")
        tab.open()
        assert "no t and e_norm columns" in tab.info_html.content
        tab.refresh()  # a tick survives a refresh
        assert tab.boxes[runs / "load-1"].value and not tab.boxes[runs / "campaign" / "kanayama"].value
    finally:
        server.stop()


def test_frozen_charts_hold_and_their_window_downloads_as_csv(tmp_path: Any) -> None:
    import csv
    import io
    import types

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        node: Any = types.SimpleNamespace(rejected={}, robot="csv")
        dash = Dashboard(node, DashboardConfig(runs_dir=tmp_path, chart_points=100))
        ui = Ui(server, dash)
        s, t = dash.state, time.time()
        for k in range(100):
            s.on_status(ControllerStatusMsg(stamp=t - 5 + 0.05 * k, state="running", e1=0.001, e2=-0.002))
        ui.render(t)
        shown = np.array(ui.charts["error"].data[1])
        ui.freeze_cb.value = True
        for k in range(20):
            s.on_status(ControllerStatusMsg(stamp=t + 0.05 * k, state="running", e1=0.009, e2=-0.002))
        ui.render(t + 1.0)
        assert np.array_equal(np.array(ui.charts["error"].data[1]), shown, equal_nan=True)  # held
        rows = list(csv.DictReader(io.StringIO(ui.charts_csv())))
        assert len(rows) == 100 and "error.e1 (mm)" in rows[0] and "timing.latency (ms)" in rows[0]
        assert "disturbance.d1_true (m/s)" in rows[0] and "wheels.R_meas (rad/s)" in rows[0]
        assert float(rows[-1]["t_before_now_s"]) <= 0 and float(rows[-1]["epoch_s"]) == pytest.approx(t, abs=0.2)
        e1 = [float(r["error.e1 (mm)"]) for r in rows if r["error.e1 (mm)"]]
        assert e1 and all(v == pytest.approx(1.0) for v in e1)  # the frozen window: none of the 9 mm after it
        assert rows[0]["disturbance.d1_true (m/s)"] == ""  # no data: empty, not a filler
        ui.freeze_cb.value = False
        ui.render(t + 1.0)
        assert np.nanmax(np.array(ui.charts["error"].data[1])) == pytest.approx(9.0)
    finally:
        server.stop()


def test_the_2d_view_draws_the_scene_as_svg_and_sends_no_scene_update(tmp_path: Any) -> None:
    import re
    import types

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        node: Any = types.SimpleNamespace(rejected={}, robot="map")
        dash = Dashboard(node, DashboardConfig(runs_dir=tmp_path, scene_hz=60.0))
        ui = Ui(server, dash)
        s, t = dash.state, time.time()
        s.on_pose(PoseMsg(stamp=t, x=0.5, y=0.2, theta=0.3))
        ui.render(t)
        assert tuple(ui.robot.position[:2]) == pytest.approx((0.5, 0.2)) and not ui.map_html.visible
        ui.view2d_cb.value = True
        s.set_run({"t0": t, "trajectory": {"name": "circle", "radius": 1.0}, "controller": {"name": "dob"}})
        s.on_status(ControllerStatusMsg(stamp=t + 0.1, state="running", trajectory="circle", pose_stamp=t + 0.1,
                                        t_run=0.1))  # fmt: skip
        for k in range(10):
            s.on_pose(PoseMsg(stamp=t + 0.2 + 0.05 * k, x=0.9, y=0.05 * k, theta=1.5))
        s.on_reference(Reference(stamp=t + 0.7, t_run=0.7, x=1.0, y=0.07, vx=0.0, vy=0.1))
        ui.render(t + 0.8)
        assert ui.map_html.visible and tuple(ui.robot.position[:2]) == pytest.approx((0.5, 0.2))  # no 3D update
        svg = ui.map_html.content
        assert svg.startswith('<div id="wmr-map"><svg') and svg.endswith("</svg></div>")
        for cls in ("path", "trail", "desired", "robot"):
            assert f'class="{cls}"' in svg, cls
        path = re.search(r'class="path" points="([^"]+)"', svg)
        assert path is not None
        xs = [float(p.split(",")[0]) for p in path[1].split()]
        assert min(xs) >= 0 and max(xs) <= 320 and max(xs) - min(xs) > 200  # the circle fills the view
        ui.view2d_cb.value = False
        ui.render(t + 1.0)
        assert not ui.map_html.visible and tuple(ui.robot.position[:2]) == pytest.approx((0.9, 0.45))
    finally:
        server.stop()


# --- wiring against a real router -------------------------------------------------------------

ROBOT = "dashwire"


async def wait_for(cond: Any, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


async def test_zenoh_wiring_with_fake_services(zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Any) -> None:
    session = zenoh_client
    k = lambda suffix: keys.key(ROBOT, suffix)  # noqa: E731
    started: list[bytes] = []

    def on_start(q: zenoh.Query) -> None:  # a fake controller
        started.append(q.payload.to_bytes() if q.payload is not None else b"")
        detail = {"t0": time.time(), "trajectory": make_trajectory("circle").params(), "controller": {"name": "dob"}}
        q.reply(q.key_expr, encode(CommandReply(ok=True, detail=detail)))
        q.drop()

    def on_estop(q: zenoh.Query) -> None:
        q.reply(q.key_expr, encode(CommandReply(ok=False, error="fake controller says no")))
        q.drop()

    fakes: list[Any] = [
        session.declare_queryable(k("controller/start"), on_start),
        session.declare_queryable(k("controller/estop"), on_estop),
        session.liveliness().declare_token(keys.alive_key(ROBOT, "simulator")),
        session.liveliness().declare_token(keys.alive_key(ROBOT, "controller")),
    ]
    pubs = {s: session.declare_publisher(k(s)) for s in ("pose", "controller/status", "wheels/cmd", "sim/truth")}
    port = free_port()
    cfg = DashboardConfig(port=port, runs_dir=tmp_path / "runs", render_hz=20.0)
    got: list[Ui] = []
    stop = asyncio.Event()
    task = asyncio.ensure_future(
        serve("dashboard", ROBOT, ZenohSettings(connect=(zenoh_router,)), lambda n: dashboard(n, cfg, got.append), stop)
    )
    try:
        await wait_for(lambda: bool(got), 20, "dashboard serving")
        ui = got[0]
        dash: Dashboard = ui.dash
        tokens = {str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_key(ROBOT, "*")) if r.ok}
        assert keys.alive_key(ROBOT, "dashboard") in tokens
        await wait_for(lambda: dash.state.services["simulator"] and dash.state.services["controller"], 5, "liveliness")
        page = await asyncio.to_thread(lambda: urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read())
        assert b"<html" in page[:200].lower()

        t = time.time()
        for i in range(20):
            pubs["pose"].put(encode(PoseMsg(stamp=t + i / 30, seq=i, x=0.5 + 0.01 * i, y=0.2, theta=0.1)))
            pubs["controller/status"].put(encode(ControllerStatusMsg(stamp=t + i / 30, state="idle", e1=0.002)))
            pubs["wheels/cmd"].put(encode(WheelCommandMsg(stamp=t + i / 30, right=0.5, left=-0.5)))
        pubs["sim/truth"].put(encode(SimTruth(stamp=t, t_sim=0.0, x=0.51, y=0.2, theta=0.1, right=0.0, left=0.0)))
        pubs["pose"].put(b'{"stamp": "not a number"}')  # counted as rejected, never shown
        await wait_for(lambda: len(dash.state.poses) == 20 and len(dash.state.cmds) == 20, 5, "samples")
        await wait_for(lambda: dash.state.latest_truth is not None, 5, "truth")
        await wait_for(lambda: sum(dash.node.rejected.values()) == 1, 5, "rejected count")
        pose = dash.state.latest_pose
        assert pose is not None and pose.x == pytest.approx(0.69)

        frame = ui.frame
        await wait_for(lambda: ui.frame >= frame + 4, 2, "rendering at a fixed rate")
        assert 'data-state="idle"' in ui.status_html.content
        assert "alive" in ui.health_html.content and "n/a" in ui.health_html.content

        # A start from a viser thread: handed to the loop, its reply's run drawn.
        await asyncio.to_thread(dash.submit, dash.start("circle", {"radius": 1.0}, "dob", {"lambda1": 2.0}))
        await wait_for(lambda: dash.state.run is not None, 5, "start reply")
        assert started and decode_start(started[0])["trajectory_params"] == {"radius": 1.0}
        run = dash.state.run
        assert run is not None and run.path.shape[0] > 100
        await wait_for(lambda: ui.drawn_path_version == run.version, 2, "path drawn")

        # A refused command: the error text reaches the page's status box.
        reply = await dash.command("controller/estop", Empty())
        assert not reply.ok
        await wait_for(lambda: "fake controller says no" in ui.status_html.content, 2, "refusal shown")
        assert 'id="wmr-error"' in ui.status_html.content

        # No one answers controller/stop here: a clear "no answer" error, not a hang.
        reply = await dash.command("controller/stop", Empty(), timeout=0.5)
        assert not reply.ok and "no answer" in reply.error
    finally:
        stop.set()
        await asyncio.wait_for(task, 15)
        for f in fakes:
            f.undeclare()
        for p in pubs.values():
            p.undeclare()
    tokens = {str(r.ok.key_expr) for r in session.liveliness().get(keys.alive_key(ROBOT, "*"), timeout=1.0) if r.ok}
    assert keys.alive_key(ROBOT, "dashboard") not in tokens


async def test_a_start_is_checked_before_the_reset_and_another_clients_run_is_replaced_only_when_confirmed(
    zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Any
) -> None:
    from wmr.messages import ResetPose, StartRequest

    session = zenoh_client
    k = lambda suffix: keys.key(ROBOT, suffix)  # noqa: E731
    calls: list[str] = []  #: what reached the fake services, in order
    script_run = {"run_id": "script-9", "origin": "script"}

    def on_start(q: zenoh.Query) -> None:  # a fake controller with a scripted run going
        req = decode(StartRequest, q.payload.to_bytes() if q.payload is not None else b"{}")
        calls.append("check" if req.check else f"start {req.origin} replace={req.replace}")
        if req.trajectory == "eight":  # refused, check or not (as an e-stop would)
            q.reply(q.key_expr, encode(CommandReply(ok=False, error="not now")))
            q.drop()
            return
        if req.check:
            detail: dict[str, Any] = {"check": True, "replaces": script_run, "state": "running"}
        else:
            circle = make_trajectory("circle").params()
            detail = {"t0": time.time(), "trajectory": circle, "controller": {"name": "dob"}, "run_id": req.run_id}
        q.reply(q.key_expr, encode(CommandReply(ok=True, detail=detail)))
        q.drop()

    def on_reset(q: zenoh.Query) -> None:
        decode(ResetPose, q.payload.to_bytes() if q.payload is not None else b"{}")
        calls.append("reset")
        q.reply(q.key_expr, encode(CommandReply(ok=True)))
        q.drop()

    fakes: list[Any] = [
        session.declare_queryable(k("controller/start"), on_start),
        session.declare_queryable(k("sim/reset"), on_reset),
        session.liveliness().declare_token(keys.alive_key(ROBOT, "simulator")),
        session.liveliness().declare_token(keys.alive_key(ROBOT, "controller")),
    ]
    cfg = DashboardConfig(port=free_port(), runs_dir=tmp_path / "runs", render_hz=20.0)
    got: list[Ui] = []
    stop = asyncio.Event()
    task = asyncio.ensure_future(
        serve("dashboard", ROBOT, ZenohSettings(connect=(zenoh_router,)), lambda n: dashboard(n, cfg, got.append), stop)
    )
    try:
        await wait_for(lambda: bool(got), 20, "dashboard serving")
        dash: Dashboard = got[0].dash
        await wait_for(lambda: dash.state.services["simulator"], 5, "liveliness")
        # The scripted run is not the dashboard's: it asks, and nothing is reset or started.
        reply = await dash.start("circle", {}, "dob", {}, reset=True)
        assert not reply.ok and reply.detail["confirm_replace"] == script_run
        assert "started by script ('script-9') is active" in reply.error
        assert calls == ["check"]
        # Confirmed: checked again, then the reset, then the start, as the dashboard's run.
        reply = await dash.start("circle", {}, "dob", {}, reset=True, replace="script-9")
        assert reply.ok and calls == ["check", "check", "reset", "start dashboard replace=True"]
        # A start the controller refuses: the robot is not moved.
        calls.clear()
        reply = await dash.start("eight", {}, "dob", {}, reset=True, replace="script-9")
        assert not reply.ok and "not now" in reply.error and calls == ["check"]
    finally:
        stop.set()
        await asyncio.wait_for(task, 15)
        for f in fakes:
            f.undeclare()


def decode_start(payload: bytes) -> dict[str, Any]:
    from wmr.messages import StartRequest

    req = decode(StartRequest, payload)
    return {"trajectory": req.trajectory, "trajectory_params": req.trajectory_params}


def test_a_replys_state_shows_until_a_newer_status_arrives() -> None:
    from dashboard.state import REPLY_STATE_S, DashboardState
    from wmr.messages import CommandReply, ControllerStatusMsg

    s = DashboardState()
    s.on_status(ControllerStatusMsg(stamp=100.0, seq=1, state="idle"))
    assert s.controller_state(100.1) == "idle"
    s.note_reply("controller/start", CommandReply(ok=True, detail={"state": "running"}), now=100.2)
    assert s.controller_state(100.3) == "running"  # before the controller's next status
    s.note_reply("sim/reset", CommandReply(ok=True, detail={}), now=100.25)  # not the controller's
    assert s.controller_state(100.3) == "running"
    assert s.controller_state(100.2 + REPLY_STATE_S + 0.1) == "idle"  # a reply stands in briefly only
    s.on_status(ControllerStatusMsg(stamp=100.4, seq=2, state="running"))
    s.note_reply("controller/start", CommandReply(ok=False, error="no"), now=100.5)
    assert s.controller_state(100.6) == "running"  # a refused command changes nothing


# --- settings: --config FILE, then env, then flags -------------------------------------------


def test_config_file_then_env_then_flags(tmp_path: Path) -> None:
    from dashboard.app import build_parser
    from dashboard.config import config_from, load

    assert config_from(None, {}, {}) == DashboardConfig()
    file = {"port": 9001, "render_hz": 5, "runs-dir": "~/dash", "window": 30, "scene_hold": 0.2}
    cfg = config_from(None, file, {})
    assert (cfg.port, cfg.render_hz, cfg.window_s, cfg.scene_hold_s) == (9001, 5.0, 30.0, 0.2)
    assert cfg.runs_dir == Path("~/dash").expanduser()
    assert config_from(None, {"dashboard": {"port": 9002}}, {}).port == 9002  # or in a [dashboard] table
    env = {"WMR_DASHBOARD_PORT": "9003", "WMR_DASHBOARD_HOST": "0.0.0.0"}
    cfg = config_from(None, file, env)
    assert (cfg.port, cfg.host, cfg.render_hz, cfg.url) == (9003, "0.0.0.0", 5.0, "http://127.0.0.1:9003")
    args = build_parser().parse_args(["--port", "9004", "--chart-points", "100"])
    cfg = config_from(args, file, env)
    assert (cfg.port, cfg.chart_points, cfg.render_hz) == (9004, 100, 5.0)
    assert config_from(None, {"host": "::1"}, {}).url == "http://[::1]:8080"

    toml = tmp_path / "dashboard.toml"
    toml.write_text('port = 9005\nhost = "127.0.0.2"\n')
    assert load(toml, {}).url == "http://127.0.0.2:9005"
    assert load(None, {"WMR_DASHBOARD_CONFIG": str(toml)}).port == 9005  # what --config defaults to
    for text, needle in [
        ("bogus = 1", "unknown key(s) 'bogus'"),
        ("port = 8080.5", "port (config file) must be a whole number"),
        ("port = true", "port (config file) must be a whole number"),
        ("port = 70000", "--port must be within 1..65535"),
        ('render_hz = "fast"', "render_hz (config file) must be a number"),
        ("window = 1", "--window-s must be within 5..120"),
        ("runs_dir = 3", "runs_dir (config file) must be a non-empty string"),
        ("port = ", "config file"),
    ]:
        toml.write_text(text + "\n")
        with pytest.raises(ConfigError, match=re.escape(needle)):
            load(toml, {})
    with pytest.raises(ConfigError, match="WMR_DASHBOARD_PORT"):
        config_from(None, {}, {"WMR_DASHBOARD_PORT": "eighty"})
    with pytest.raises(ConfigError, match=r"(?i)no such file"):
        load(tmp_path / "missing.toml", {})


def test_the_dashboard_serves_on_the_port_of_its_config_file(zenoh_router: str, tmp_path: Path) -> None:
    port = free_port()
    (tmp_path / "dashboard.toml").write_text(f"# wmr dashboard --config dashboard.toml\nport = {port}\nrender_hz = 2\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("WMR_DASHBOARD_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "dashboard", "--robot", "dash-cfg", "--connect", zenoh_router,
         "--config", "dashboard.toml", "--runs-dir", str(tmp_path / "runs")],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        page = b""
        while not page:
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "the dashboard never answered on its configured port"
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).read()
            except OSError:
                time.sleep(0.2)
        assert b"<html" in page[:200].lower()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out  # a clean stop on SIGTERM
    assert "was taken" not in out, out  # the configured port itself, not viser's fallback


def test_old_flag_spellings_still_work_and_are_hidden() -> None:
    from dashboard.app import build_parser
    from dashboard.config import config_from

    p = build_parser()
    old = config_from(p.parse_args(["--window", "30", "--scene-hold", "0.1"]), {}, {})
    new = config_from(p.parse_args(["--window-s", "30", "--scene-hold-s", "0.1"]), {}, {})
    assert old == new and (new.window_s, new.scene_hold_s) == (30.0, 0.1)
    text = p.format_help()
    assert "--window-s" in text and "--scene-hold-s" in text
    assert "--window " not in text and "--scene-hold " not in text
    assert config_from(None, {"dashboard": {"tuned": ""}}, {}).tuned is None  # empty: the laws' defaults

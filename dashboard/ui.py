"""The page: the widgets (:mod:`dashboard.widgets`), the scene (:mod:`dashboard.scene`) and the
callbacks (:mod:`dashboard.callbacks`) on the shared viser server, redrawn from the state.

:meth:`Ui.render` is a regular frame (the status, the charts and, at a lower rate, the scene),
all inside ``server.atomic()``; :meth:`Ui.render_status` pushes only the boxes a user waits for,
between frames. Both run on the dashboard's loop.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from dashboard.callbacks import Callbacks
from dashboard.charts import CHART_SPECS, charts_csv, scales
from dashboard.map2d import map_svg
from dashboard.page_text import health_text, load_text, run_text, status_text
from dashboard.scene import Scene
from dashboard.service import Dashboard
from dashboard.widgets import Widgets


class Ui(Widgets):
    """The page's widgets, its scene and when each is redrawn."""

    def __init__(self, server: Any, dash: Dashboard) -> None:
        self.server = server
        self.dash = dash
        self.state = dash.state
        self.frame = 0
        self.shown_window = float(dash.cfg.window_s)
        self.next_scene = 0.0
        self.scene_held_until = 0.0  #: no scene updates before this time (see :meth:`hold_scene`)
        self.scene = Scene(server)
        self.form_run_version = -1  #: the run whose trajectory and gains the Run form was last set to
        self.listed_load = ""  #: the finished load test whose folder the Runs tab was refreshed for
        self.shown_at = time.time()
        super().__init__(server, dash.tuning, float(dash.cfg.window_s), Path(dash.cfg.runs_dir))
        self.callbacks = Callbacks(self, dash, self.hold_scene, self.charts_csv)
        self.callbacks.wire()

    @property
    def robot(self) -> Any:
        """The robot's scene node."""
        return self.scene.robot

    @property
    def drawn_path_version(self) -> int:
        """The version of the run whose path the scene shows."""
        return self.scene.drawn_path_version

    def hold_scene(self) -> None:
        """From any thread: send no scene update for ``scene_hold_s`` (see :mod:`dashboard.app`).

        Called when a command button is pressed, so that the tabs have stopped rendering the
        scene by the time the command's outcome is pushed (:meth:`render_status`).
        """
        self.scene_held_until = time.time() + self.dash.cfg.scene_hold_s

    def render(self, now: float) -> None:
        """A regular frame: the status, the charts and, when due, the scene."""
        self.frame += 1
        cfg = self.dash.cfg
        window = float(self.window.value)
        frozen = bool(self.freeze_cb.value)
        if not frozen:
            self.shown_at = now  #: the charts show the window up to this time (a CSV is of it)
        data = None if frozen else self.state.charts(now, window, cfg.chart_points)
        with self.server.atomic():
            self.status_html.content = status_text(self.state, now, self.frame)
            for key, handle in self.charts.items():
                if data is None:
                    break
                if window != self.shown_window:
                    handle.scales = scales(window, CHART_SPECS[key])
                handle.data = data[key]
            if data is not None:
                self.shown_window = window
            # for tests and scripts that count frames: nothing an operator reads
            self.counter_html.content = (
                f'<div id="wmr-frame" data-frame="{self.frame}" data-clients="{len(self.server.get_clients())}" '
                f'data-window="{window:g}" hidden></div>'
            )
            self.follow_run()
            if self.frame % 3 == 0:
                self.health_html.content = health_text(self.state, now, self.rejected())
            self.render_load()
            view2d = bool(self.view2d_cb.value)
            if self.map_html.visible != view2d:
                self.map_html.visible = view2d
            if view2d:  # no scene update at all: the tabs render no WebGL
                self.map_html.content = map_svg(self.state, now, cfg.trail_s)
            elif now >= self.next_scene and now >= self.scene_held_until:
                self.next_scene = max(self.next_scene + 1.0 / cfg.scene_hz, now)
                self.scene.render(self.state, now, cfg.trail_s)

    def follow_run(self) -> None:
        """The Run form shows the run the controller runs: on connect, and whenever a run starts,
        wherever it was started. Edits after that are a draft until Start or Apply gains."""
        run, running = self.state.run, self.state.running
        text = run_text(run if running else None)
        if text != self.run_html.content:  # a GUI update only when it changed
            self.run_html.content = text
        if run is None or not running or run.traj is None or run.version == self.form_run_version:
            return
        self.form_run_version = run.version
        params = {k: v for k, v in run.params.items() if k != "name"}
        if run.trajectory in self.traj_inputs:
            self.traj_dd.value = run.trajectory
            for k, handle in self.traj_inputs[run.trajectory].items():
                if isinstance(params.get(k), (int, float)):
                    handle.value = float(params[k])
        elif run.trajectory == "waypoints" and {"t", "x", "y"} <= set(params):
            self.traj_dd.value = "waypoints"
            self.waypoints = {k: params[k] for k in ("t", "x", "y")}
            if "interpolation" in params:
                self.interp_dd.value = str(params["interpolation"])
            self.wp_info.content = f"the running run's {len(params['t'])} points"
        self.show_traj()
        if run.controller in self.gain_inputs:
            self.ctrl_dd.value = run.controller
            for k, handle in self.gain_inputs[run.controller].items():
                if isinstance(run.controller_params.get(k), (int, float)):
                    handle.value = float(run.controller_params[k])
            self.show_gains()

    def charts_csv(self) -> str:
        """The window the charts show (frozen or not) as CSV, from the data as received."""
        window = float(self.shown_window)
        return charts_csv(self.state.charts(self.shown_at, window, self.dash.cfg.chart_points, raw=True), self.shown_at)

    def render_status(self, now: float) -> None:
        """Between frames, when something a user waits for happened (a command's reply, a
        change of the controller's state, a service coming or going, a load-test phase):
        the status, health and load-test boxes only, sent at once. GUI-only updates are
        applied by the page as they arrive, without waiting for a 3D render."""
        with self.server.atomic():
            self.status_html.content = status_text(self.state, now, self.frame)
            self.health_html.content = health_text(self.state, now, self.rejected())
            self.render_load()
        self.server.flush()

    def render_load(self) -> None:
        """The Load test tab: its box, its progress bar and which downloads are ready."""
        load = self.state.load
        self.load_html.content = load_text(load)
        if load is None:
            return
        stats = load.stats
        self.progress.value = 100.0 * (stats.progress if stats is not None else 0.0) if load.phase != "done" else 100.0
        ready = load.phase == "done"
        if ready and load.folder and load.folder != self.listed_load:
            self.listed_load = load.folder
            self.runs.refresh()  # the new load test's folder, in the Runs tab
        for btn, kind in ((self.dl_report, "report"), (self.dl_mcap, "mcap"), (self.dl_metrics, "metrics")):
            btn.disabled = not (ready and kind in load.files)

    def rejected(self) -> int:
        """Messages the node refused as invalid, over all keys."""
        return sum(self.dash.node.rejected.values())


__all__ = ["Ui"]

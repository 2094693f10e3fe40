"""The page's widgets: the Robot box, the Run, Load test and Health tabs, and the Charts panel,
built once on the shared viser server (so every tab shows the same values), and reading them.

What the widgets do when used is :mod:`dashboard.callbacks`'; what they show,
:class:`dashboard.ui.Ui`'s.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import Any

from dashboard.charts import build_charts
from dashboard.runs_tab import RunsTab
from wmr.controllers import CONTROLLERS
from wmr.disturbances import BUILTIN_PROFILES
from wmr.trajectories import TRAJECTORIES
from wmr.tune import Tuning

ROBOT_FIELDS = ("r", "b", "wheel_speed_limit")  #: controller parameters that are the robot's, not gains
#: each trajectory's numeric parameters and their defaults (a waypoint file has its own box)
TRAJ_PARAMS: dict[str, dict[str, float]] = {
    name: {
        p.name: float(p.default)
        for p in inspect.signature(cls.__init__).parameters.values()
        if p.name != "self" and isinstance(p.default, (int, float)) and not isinstance(p.default, bool)
    }
    for name, cls in TRAJECTORIES.items()
    if name != "waypoints"
}


def gain_fields(controller: str, tuning: Tuning | None = None) -> dict[str, float]:
    """The numeric gains of ``controller`` and their defaults (robot geometry left out): the
    law's own, or the tuning's where it has gains for this law."""
    params_cls, _, variant, _ = CONTROLLERS[controller]
    tuned = tuning.gains_for(controller, {}) if tuning is not None else {}
    out = {}
    for f in dataclasses.fields(params_cls):
        if f.name in ROBOT_FIELDS or f.name in variant or not isinstance(f.default, (int, float)):
            continue
        out[f.name] = float(tuned.get(f.name, f.default))
    return out


class Widgets:
    """Every GUI handle of the page, as attributes named for what they are."""

    def __init__(self, server: Any, tuning: Tuning | None, window_s: float, runs_dir: Path) -> None:
        import viser

        self.waypoints: dict[str, Any] | None = None  #: t, x, y of the uploaded CSV
        gui = server.gui
        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(40, 90, 160))
        gui.set_panel_label("wmr-dob")
        # Always on top: the e-stop, the state and the last command's reply.
        with gui.add_folder("Robot", expand_by_default=True):
            self.estop_btn = gui.add_button("E-STOP", color="red", icon=viser.Icon.HAND_STOP)
            self.clear_btn = gui.add_button("Clear e-stop", icon=viser.Icon.CHECK)
            self.status_html = gui.add_html("")
            self.view2d_cb = gui.add_checkbox(
                "2D view (no 3D)", False, hint="a top-down map here instead of the 3D scene: no WebGL, light on a CPU"
            )
            self.map_html = gui.add_html("", visible=False)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Run", viser.Icon.PLAYER_PLAY):
            self._run_tab(gui, tuning)
        with tabs.add_tab("Load test", viser.Icon.WEIGHT):
            self._load_tab(gui)
        with tabs.add_tab("Health", viser.Icon.ACTIVITY_HEARTBEAT):
            self.health_html = gui.add_html("")
        with tabs.add_tab("Runs", viser.Icon.FOLDER):
            self.runs = RunsTab(gui, runs_dir)
        charts = gui.add_panel()
        with charts.add_tab("Charts", viser.Icon.CHART_LINE):
            self.window = gui.add_slider("Window (s)", min=5.0, max=120.0, step=5.0, initial_value=float(window_s))
            self.freeze_cb = gui.add_checkbox("Freeze the charts", False, hint="hold them as they are, to read them")
            self.csv_btn = gui.add_button("Download the charts' window (CSV)", icon=viser.Icon.DOWNLOAD)
            self.counter_html = gui.add_html("")
            self.charts = build_charts(gui, window_s)
        gui.main_panel.dock_left()
        gui.main_panel.set_width(340)
        charts.dock_right()
        charts.set_width(430)

    def _run_tab(self, gui: Any, tuning: Tuning | None) -> None:
        import viser

        self.traj_dd = gui.add_dropdown("Trajectory", tuple(TRAJECTORIES), initial_value="circle")
        self.ctrl_dd = gui.add_dropdown("Controller", tuple(CONTROLLERS), initial_value="dob")
        self.start_btn = gui.add_button("Start", color="green", icon=viser.Icon.PLAYER_PLAY)
        self.stop_btn = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP)
        self.run_html = gui.add_html("")  #: what runs, and that the form below is a draft
        self.reset_cb = gui.add_checkbox("Reset the simulated robot to the path start", True)
        self.traj_inputs: dict[str, dict[str, Any]] = {}
        self.traj_folders: dict[str, Any] = {}
        for name, params in TRAJ_PARAMS.items():
            folder = gui.add_folder(f"{name} parameters", visible=name == "circle")
            with folder:
                self.traj_inputs[name] = {k: gui.add_number(k, v, step=0.01) for k, v in params.items()}
            self.traj_folders[name] = folder
        wp = gui.add_folder("waypoints parameters", visible=False)
        with wp:
            self.upload = gui.add_upload_button("Upload CSV (t, x, y)", icon=viser.Icon.UPLOAD, mime_type=".csv")
            self.interp_dd = gui.add_dropdown("interpolation", ("cubic", "linear"), initial_value="cubic")
            self.wp_info = gui.add_markdown("no file loaded")
        self.traj_folders["waypoints"] = wp
        self.gain_inputs: dict[str, dict[str, Any]] = {}
        self.gain_folders: dict[str, Any] = {}
        for name in CONTROLLERS:
            folder = gui.add_folder(f"{name} gains", visible=name == "dob")
            with folder:
                self.gain_inputs[name] = {
                    k: gui.add_number(k, v, step=0.001) for k, v in gain_fields(name, tuning).items()
                }
            self.gain_folders[name] = folder
        self.gains_btn = gui.add_button("Apply gains to the running law", icon=viser.Icon.ADJUSTMENTS)

    def _load_tab(self, gui: Any) -> None:
        import viser

        gui.add_markdown("Runs the trajectory and controller chosen under **Run**.")
        self.payload_in = gui.add_number("Payload (kg)", 5.0, min=0.0, step=0.5)
        self.dist_dd = gui.add_dropdown("Disturbance", tuple(BUILTIN_PROFILES), initial_value="realistic")
        self.loops_in = gui.add_number("Loops", 4, min=1, max=100, step=1)
        self.load_btn = gui.add_button("Run load test", color="blue", icon=viser.Icon.PLAYER_PLAY)
        self.progress = gui.add_progress_bar(0.0, animated=False)
        self.load_html = gui.add_html("")
        self.dl_report = gui.add_button("Download report (PNG)", icon=viser.Icon.DOWNLOAD, disabled=True)
        self.dl_mcap = gui.add_button("Download recording (MCAP)", icon=viser.Icon.DOWNLOAD, disabled=True)
        self.dl_metrics = gui.add_button("Download metrics (JSON)", icon=viser.Icon.DOWNLOAD, disabled=True)
        with gui.add_folder("Simulator now", expand_by_default=False):
            self.apply_payload = gui.add_button("Set payload now")
            self.apply_dist = gui.add_button("Set disturbance now")

    # --- reading the widgets (any thread) -------------------------------------------------

    def show_traj(self) -> None:
        """Only the chosen trajectory's parameter box is shown."""
        for name, folder in self.traj_folders.items():
            folder.visible = name == self.traj_dd.value

    def show_gains(self) -> None:
        """Only the chosen law's gains are shown."""
        for name, folder in self.gain_folders.items():
            folder.visible = name == self.ctrl_dd.value

    def trajectory(self) -> tuple[str, dict[str, Any]]:
        name = str(self.traj_dd.value)
        if name == "waypoints":
            wp = dict(self.waypoints or {})
            wp["interpolation"] = str(self.interp_dd.value)
            return name, wp
        return name, {k: float(h.value) for k, h in self.traj_inputs[name].items()}

    def gains(self) -> dict[str, Any]:
        return {k: float(h.value) for k, h in self.gain_inputs[str(self.ctrl_dd.value)].items()}


__all__ = ["ROBOT_FIELDS", "TRAJ_PARAMS", "Widgets", "gain_fields"]

"""``wmr dashboard``: the viser web UI of a robot, over zenoh only.

It is a zenoh service like the others (liveliness ``alive/dashboard``, clean shutdown on
SIGINT/SIGTERM) that also runs a viser server. Zenoh samples are handed to the asyncio loop
(:class:`services.common.node.Node`) and fed to a pure :class:`dashboard.state.DashboardState`; a
render task draws that state into viser at a fixed rate (``--render-hz``, 15 by default),
inside ``server.atomic()``, whatever the message rates, and the 3D scene at a lower one
(``--scene-hz``). Every GUI element and scene node is the server's (not per client), so all
browser tabs show the same state.

Viser calls the GUI callbacks on its own threads. They never call zenoh: they read the
widgets and hand a coroutine to the dashboard's loop (:meth:`Dashboard.submit`), which sends
the query and records the reply. The reply, like a change of the controller's state, is
pushed to the status box at once (:meth:`Ui.render_status`), between frames.

Why the scene is treated apart: each scene update makes every open tab render the WebGL scene
(viser keeps rendering for a quarter of a second after each), and in a browser without a GPU
those renders, done in software by the one GPU process all tabs share, hold up the pages' main
threads, so the page applies nothing else meanwhile. Hence a low scene rate (2 Hz: a robot at
0.2 m/s moves 10 cm between updates), no shadow maps, no update of nodes that did not move,
and no scene update for ``--scene-hold`` seconds after a command button is pressed, so that
the command's outcome (a GUI-only update, which the page applies as soon as it arrives) is not
queued behind 3D renders.

Commands: ``controller/start|stop|estop|clear|gains`` and ``sim/reset|payload|disturbance``;
a refused command's error text is shown in the status box of every tab (and as a
notification to the tab that sent it).

A load test sets the simulator's payload and disturbance, puts the robot at the path's start,
records every key to ``run.mcap`` (:class:`services.recorder.Recorder`), runs N loops and
writes ``config.json``, ``metrics.json`` (with ``per_loop``), ``timeseries.csv`` and
``report.png`` into ``<runs-dir>/<time>/``, each downloadable from the page.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import html
import inspect
import logging
import math
import tempfile
import time
import uuid
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from dashboard.config import DashboardConfig, add_config_args, config_from, port_taken
from dashboard.state import SERVICES, DashboardState, LoadTest, sample_path
from services.common.client import query
from services.common.node import Node, add_zenoh_args, load_config_file, run_service, zenoh_settings_from_args
from wmr import keys
from wmr.controllers import CONTROLLERS
from wmr.disturbances import BUILTIN_PROFILES
from wmr.errors import ConfigError
from wmr.messages import (
    BridgeHealth,
    CommandReply,
    ControllerStatusMsg,
    Empty,
    Message,
    PoseMsg,
    Reference,
    ResetPose,
    SetDisturbance,
    SetGains,
    SetPayload,
    SimTruth,
    StartRequest,
    StopRequest,
    WheelCommandMsg,
    WheelState,
)
from wmr.params import RobotParams
from wmr.trajectories import TRAJECTORIES, Waypoints, make_trajectory
from wmr.tune import Tuning, load_tuning

log = logging.getLogger("wmr.dashboard")

STILL_M = 0.002  #: a scene node that moved less than this ...
STILL_RAD = 0.01  #: ... and turned less than this is not updated
TRAIL_STILL_S = 2.0  #: the trail of a robot standing still is updated this often (it shortens)
PUSH_GAP_S = 0.02  #: a regular frame comes at least this long after a status push (1/60 s is viser's window)
END_MARGIN_S = 0.25  #: a load test runs this much past its last loop, so that loop counts as whole
INITIAL_OFFSET = (-0.1, -0.1, 0.0)  #: where a reset puts the robot relative to D at t = 0 (as offline)
ROBOT_FIELDS = ("r", "b", "wheel_speed_limit")  #: controller parameters that are the robot's, not gains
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


@dataclass(frozen=True)
class LoadTestRequest:
    trajectory: str
    trajectory_params: dict[str, Any]
    controller: str
    controller_params: dict[str, Any]
    payload_kg: float
    disturbance: str
    loops: int


# --- the zenoh side ---------------------------------------------------------------------------


class Dashboard:
    """Zenoh subscriptions into the state, and the commands (all on the node's loop)."""

    def __init__(self, node: Node, cfg: DashboardConfig, robot: RobotParams | None = None) -> None:
        self.node = node
        self.cfg = cfg
        self.robot = robot or RobotParams()
        self.state = DashboardState(self.robot)
        self.tuning = load_tuning(cfg.tuned, self.robot.r, self.robot.b)
        self.wake = asyncio.Event()  #: set to push the status boxes now, between frames
        self._tasks: set[asyncio.Future[Any]] = set()
        self.own_runs: set[str] = set()  #: ids of the runs this dashboard started (it replaces them unasked)
        self.on_reply: Callable[[str, CommandReply, Any], None] = lambda cmd, reply, client: None

    def declare(self) -> None:
        n, s = self.node, self.state
        subs: tuple[tuple[str, type[Message], Callable[[Any], None]], ...] = (
            ("pose", PoseMsg, s.on_pose),
            ("sim/truth", SimTruth, s.on_truth),
            ("controller/status", ControllerStatusMsg, self._on_status),
            ("wheels/cmd", WheelCommandMsg, s.on_cmd),
            ("wheels/state", WheelState, s.on_wheels),
            ("reference", Reference, s.on_reference),
            ("bridge/health", BridgeHealth, s.on_bridge),
        )
        for suffix, kind, handler in subs:
            n.subscribe(suffix, kind, handler)
        n.watch_liveliness(keys.alive_key(n.robot, "*"), self._on_alive)

    def _on_status(self, st: ControllerStatusMsg) -> None:
        prev = self.state.latest_status
        self.state.on_status(st)
        if prev is None or prev.state != st.state:
            self.wake.set()

    def _on_alive(self, key: str, alive: bool) -> None:
        self.state.on_alive(key, alive)
        self.wake.set()

    # --- commands -------------------------------------------------------------------------

    def submit(self, coro: Coroutine[Any, Any, Any]) -> None:
        """From any thread (viser's callbacks): run ``coro`` on the dashboard's loop."""
        with contextlib.suppress(RuntimeError):  # loop closed: shutting down
            asyncio.run_coroutine_threadsafe(self._guarded(coro), self.node.loop)

    async def _guarded(self, coro: Coroutine[Any, Any, Any]) -> None:
        try:
            await coro
        except Exception:
            log.exception("dashboard command failed")

    async def command(self, suffix: str, req: Message, client: Any = None, timeout: float = 2.0) -> CommandReply:
        """Send one command, record its reply for the page, return it."""
        reply = await query(self.node.session, self.node.key(suffix), req, timeout=timeout)
        self.state.note_reply(suffix, reply)
        if not reply.ok:
            log.warning("%s refused: %s", suffix, reply.error)
        self.on_reply(suffix, reply, client)
        self.wake.set()
        return reply

    def refuse(
        self, command: str, error: str, client: Any = None, detail: dict[str, Any] | None = None
    ) -> CommandReply:
        """A command the dashboard refuses itself (bad input), shown like a refused reply."""
        reply = CommandReply(ok=False, error=error, detail=detail or {})
        self.state.note_reply(command, reply)
        self.on_reply(command, reply, client)
        self.wake.set()
        return reply

    async def start(
        self,
        trajectory: str,
        trajectory_params: dict[str, Any],
        controller: str,
        controller_params: dict[str, Any],
        reset: bool = False,
        client: Any = None,
        replace: str = "",
    ) -> CommandReply:
        """Start a run. The controller checks the start first; only then is the simulated robot
        reset to the path start (a refused start moves nothing). A run the dashboard did not
        start is replaced only when ``replace`` names it (the page asks the operator first)."""
        req = StartRequest(
            trajectory=trajectory,
            trajectory_params=trajectory_params,
            controller=controller,
            controller_params=controller_params,
            replace=True,
            run_id=uuid.uuid4().hex[:12],
            origin="dashboard",
        )
        key = self.node.key("controller/start")
        check = await query(self.node.session, key, msgspec.structs.replace(req, check=True))
        if not check.ok:
            return self.refuse("controller/start", check.error, client)
        going = check.detail.get("replaces") or None
        if going and going.get("run_id") not in self.own_runs and going.get("run_id") != replace:
            who = going.get("origin") or "another client"
            return self.refuse(
                "controller/start",
                f"a run started by {who} ({going.get('run_id')!r}) is active: confirm to replace it",
                client,
                detail={"confirm_replace": going},
            )
        if reset and self.state.simulated:
            try:
                traj = make_trajectory(trajectory, **trajectory_params)
            except (ConfigError, TypeError, ValueError) as exc:
                return self.refuse("controller/start", str(exc), client)
            from wmr.sim import initial_pose

            p0 = initial_pose(traj, INITIAL_OFFSET)
            r = await self.command("sim/reset", ResetPose(x=p0.x, y=p0.y, theta=p0.theta), client)
            if not r.ok:
                return r
        self.own_runs.add(req.run_id)
        reply = await self.command("controller/start", req, client)
        if reply.ok:
            try:
                self.state.set_run(reply.detail)
            except (ConfigError, TypeError, ValueError) as exc:  # should not happen: the controller built it
                log.warning("cannot draw the run's path: %s", exc)
        return reply

    async def stop(self, client: Any = None) -> CommandReply:
        return await self.command("controller/stop", StopRequest(), client)

    async def estop(self, client: Any = None) -> CommandReply:
        return await self.command("controller/estop", StopRequest(), client)

    async def clear(self, client: Any = None) -> CommandReply:
        return await self.command("controller/clear", Empty(), client)

    async def gains(self, params: dict[str, Any], client: Any = None) -> CommandReply:
        return await self.command("controller/gains", SetGains(params=params), client)

    async def payload(self, kg: float, client: Any = None) -> CommandReply:
        if not (math.isfinite(kg) and kg >= 0):
            return self.refuse("sim/payload", f"payload must be >= 0 kg, got {kg}", client)
        return await self.command("sim/payload", SetPayload(mass_kg=kg), client)

    async def disturbance(self, name: str, client: Any = None) -> CommandReply:
        return await self.command("sim/disturbance", SetDisturbance(name=name), client)

    # --- load test ------------------------------------------------------------------------

    async def load_test(self, req: LoadTestRequest, client: Any = None) -> None:
        """Set up, run ``req.loops`` loops, stop, and write the results (see the module doc)."""
        from services.common.live_run import Collector
        from services.common.recording import Recorder

        cmd = "load test"
        s = self.state
        if s.load is not None and s.load.active:
            self.refuse(cmd, "a load test is already running; stop it first", client)
            return
        if not s.services.get("controller"):
            self.refuse(cmd, "no controller is alive (start the stack with `wmr up`)", client)
            return
        try:
            traj = make_trajectory(req.trajectory, **req.trajectory_params)
        except (ConfigError, TypeError, ValueError) as exc:
            self.refuse(cmd, str(exc), client)
            return
        if req.loops < 1:
            self.refuse(cmd, f"loops must be >= 1, got {req.loops}", client)
            return
        period = traj.period
        if period is None:  # waypoints: one pass
            assert isinstance(traj, Waypoints)
            period, loops = traj.t[-1], 1
        else:
            loops = req.loops
        load = LoadTest(
            trajectory=req.trajectory,
            controller=req.controller,
            payload_kg=req.payload_kg,
            disturbance=req.disturbance,
            loops=loops,
            duration_s=period * loops + END_MARGIN_S,
        )
        s.load = load
        simulated = s.simulated
        if simulated:
            from wmr.sim import initial_pose

            p0 = initial_pose(traj, INITIAL_OFFSET)
            for suffix, msg in (
                ("sim/disturbance", SetDisturbance(name=req.disturbance)),
                ("sim/payload", SetPayload(mass_kg=req.payload_kg)),
                ("sim/reset", ResetPose(x=p0.x, y=p0.y, theta=p0.theta)),
            ):
                r = await self.command(suffix, msg, client)
                if not r.ok:
                    load.phase, load.message = "failed", f"{suffix} refused: {r.error}"
                    return
        folder = self._new_folder()
        load.folder = str(folder)
        recorder = Recorder(folder / "run.mcap", self.node.robot)
        recorder.attach(self.node.session)
        collector = Collector(self.node.session, self.node.robot)
        await asyncio.sleep(0.2)  # the subscriptions reach the router before the run starts
        reply = await self.start(
            req.trajectory, req.trajectory_params, req.controller, req.controller_params, False, client
        )
        if not reply.ok:
            await asyncio.to_thread(collector.close)
            await asyncio.to_thread(recorder.close)
            load.phase, load.message = "failed", f"controller/start refused: {reply.error}"
            return
        t0 = float(reply.detail.get("t0", time.time()))
        s.begin_load(load, t0, period)
        self.wake.set()
        started = time.time()
        while time.time() - t0 < load.duration_s:
            st = s.latest_status
            if st is not None and st.stamp > started + 0.3 and st.state not in ("running", "deadman"):
                load.interrupted = True  # stopped or e-stopped from a page or the CLI
                break
            await asyncio.sleep(0.05)
        load.phase = "finishing"
        load.ran_s = time.time() - t0
        self.wake.set()
        st = s.latest_status
        if st is None or st.state != "estop":
            await self.command("controller/stop", StopRequest(run_id=str(reply.detail.get("run_id", ""))), client)
        await asyncio.sleep(0.1)
        try:
            metrics = await asyncio.to_thread(
                self._write_results, folder, req, collector, recorder, t0, load, simulated, period
            )
        except Exception as exc:
            log.exception("load test results")
            load.phase, load.message = "failed", f"could not write the results: {exc}"
            self.wake.set()
            return
        load.metrics = metrics
        load.phase = "done"
        load.message = f"results in {folder}"
        self.wake.set()

    def _new_folder(self) -> Path:
        base = Path(self.cfg.runs_dir)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for i in range(100):
            folder = base / (f"load-{stamp}" if i == 0 else f"load-{stamp}-{i}")
            try:
                folder.mkdir(parents=True)
            except FileExistsError:
                continue
            return folder
        raise ConfigError(f"cannot make a new folder under {base}")

    def _write_results(
        self,
        folder: Path,
        req: LoadTestRequest,
        collector: Any,
        recorder: Any,
        t0: float,
        load: LoadTest,
        simulated: bool,
        period: float,
    ) -> dict[str, Any]:
        """In a worker thread: stop recording, build the rows like ``wmr experiment --live``,
        compute the metrics (per loop) and write the files."""
        from services.common.live_run import rows_from_wire
        from wmr.experiment import write_run_files
        from wmr.metrics import compute_metrics
        from wmr.sim import COLUMNS, ExperimentConfig, RunResult, resolve

        got = collector.close()
        recorder.close()
        cfg = ExperimentConfig(
            trajectory=req.trajectory,
            trajectory_params=dict(req.trajectory_params),
            controller=req.controller,
            controller_params=dict(req.controller_params),
            disturbance=req.disturbance,
            load_kg=req.payload_kg,
            duration=max(load.duration_s, 1e-3),
            control_hz=max(round(self.state.current_pose_rate(time.time(), 5.0)), 1) if got["pose"] else 30.0,
            settle_s=period if load.loops > 1 else 0.0,
        )
        rs = resolve(cfg)
        data = rows_from_wire(rs, got, t0)
        wall = max(time.time() - t0, 1e-9)
        finite = bool(np.isfinite(data[:, : COLUMNS.index("saturated")]).all())
        run = RunResult(data, wall, finite, {}, period=period)
        metrics = compute_metrics(run, cfg.settle_s, cfg.robot.wheel_speed_limit)
        metrics["interrupted"] = load.interrupted
        metrics["loops_requested"] = load.loops
        metrics["pose_rate_hz"] = len(got["pose"]) / wall
        config = {
            **rs.to_dict(),
            "live": {"robot": self.node.robot, "simulated": simulated, "t0": t0, "source": "dashboard load test"},
        }
        title = (
            f"load test: {req.trajectory} / {req.controller} / {req.disturbance} / {req.payload_kg:g} kg / "
            f"{load.loops_text()}"
        )
        write_run_files(folder, config, run, metrics, cfg.settle_s, title)
        load.files = {
            "mcap": str(folder / "run.mcap"),
            "report": str(folder / "report.png"),
            "metrics": str(folder / "metrics.json"),
            "timeseries": str(folder / "timeseries.csv"),
        }
        return metrics


# --- the viser side ---------------------------------------------------------------------------

STATE_COLOURS = {"running": "#2f9e44", "idle": "#868e96", "estop": "#e03131", "deadman": "#f08c00"}


def _mm(v: float) -> str:
    return f"{1000 * v:.1f}" if isinstance(v, (int, float)) and math.isfinite(v) else "–"


def _num(v: float, fmt: str = ".3f") -> str:
    return format(v, fmt) if math.isfinite(v) else "nan"


def _series(label: str, colour: str, dash: list[int] | None = None) -> dict[str, Any]:
    s: dict[str, Any] = {"label": label, "stroke": colour, "width": 1.5, "spanGaps": False}
    if dash:
        s["dash"] = dash
    return s


class Ui:
    """The page: widgets and scene on the shared viser server, redrawn at a fixed rate."""

    def __init__(self, server: Any, dash: Dashboard) -> None:
        import viser

        self.server = server
        self.dash = dash
        self.state = dash.state
        self.frame = 0
        self.waypoints: dict[str, Any] | None = None  #: t, x, y of the uploaded CSV
        self.drawn_path_version = -1
        self.shown_window = float(dash.cfg.window_s)
        self.next_scene = 0.0
        self.scene_frame = 0
        self.scene_held_until = 0.0  #: no scene updates before this time (see :meth:`hold_scene`)
        self.placed: dict[int, tuple[float, float, float]] = {}  #: x, y, theta last sent, by node
        self.trail_head: tuple[float, float] | None = None  #: newest trail point last sent
        self.trail_at = 0.0  #: when the trail was last sent
        gui = server.gui
        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(40, 90, 160))
        gui.set_panel_label("wmr-dob")
        self._build_scene()

        # Always on top: the e-stop, the state and the last command's reply.
        with gui.add_folder("Robot", expand_by_default=True):
            self.estop_btn = gui.add_button("E-STOP", color="red", icon=viser.Icon.HAND_STOP)
            self.clear_btn = gui.add_button("Clear e-stop", icon=viser.Icon.CHECK)
            self.status_html = gui.add_html("")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Run", viser.Icon.PLAYER_PLAY):
            self.traj_dd = gui.add_dropdown("Trajectory", tuple(TRAJECTORIES), initial_value="circle")
            self.ctrl_dd = gui.add_dropdown("Controller", tuple(CONTROLLERS), initial_value="dob")
            self.start_btn = gui.add_button("Start", color="green", icon=viser.Icon.PLAYER_PLAY)
            self.stop_btn = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP)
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
                        k: gui.add_number(k, v, step=0.001) for k, v in gain_fields(name, dash.tuning).items()
                    }
                self.gain_folders[name] = folder
            self.gains_btn = gui.add_button("Apply gains to the running law", icon=viser.Icon.ADJUSTMENTS)
        with tabs.add_tab("Load test", viser.Icon.WEIGHT):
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
        with tabs.add_tab("Health", viser.Icon.ACTIVITY_HEARTBEAT):
            self.health_html = gui.add_html("")

        charts = gui.add_panel()
        with charts.add_tab("Charts", viser.Icon.CHART_LINE):
            self.window = gui.add_slider(
                "Window (s)", min=5.0, max=120.0, step=5.0, initial_value=float(dash.cfg.window_s)
            )
            self.counter_html = gui.add_html("")
            self.charts = self._build_charts()
        gui.main_panel.dock_left()
        gui.main_panel.set_width(340)
        charts.dock_right()
        charts.set_width(430)
        self._wire()

    # --- building -------------------------------------------------------------------------

    def _build_scene(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        # No shadow maps: in a browser without a GPU (software WebGL) they make each 3D render
        # about 40 % dearer, and a top view of a flat scene shows them as little more than smudges.
        sc.configure_default_lights(cast_shadow=False)
        sc.add_grid("/floor", width=4.0, height=4.0, cell_size=0.25, section_size=1.0, plane="xy", shadow_opacity=0.0)
        self.server.initial_camera.position = (0.0, -1.2, 4.2)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.path = sc.add_line_segments("/path", np.zeros((1, 2, 3)), (120, 120, 120), thickness=0.012)
        self.d_point = sc.add_icosphere("/desired", radius=0.035, color=(247, 103, 7), cast_shadow=False)
        self.robot = sc.add_frame("/robot", axes_length=0.16, axes_radius=0.012, origin_radius=0.02)
        sc.add_box("/robot/body", dimensions=(0.22, 0.31, 0.04), color=(34, 139, 230), opacity=0.6, cast_shadow=False)
        self.truth = sc.add_frame("/truth", axes_length=0.12, axes_radius=0.006, origin_radius=0.015, visible=False)
        n = 200
        self.trail_n = n
        self.trail = sc.add_line_segments("/trail", np.zeros((n - 1, 2, 3)), (34, 139, 230), thickness=0.008)

    def _build_charts(self) -> dict[str, Any]:
        gui = self.server.gui
        x = np.zeros(1)
        nan = np.zeros(1)  # a first frame of zeros (uPlot cannot scale a NaN), replaced at once
        common: dict[str, Any] = {
            "scales": self._scales(self.dash.cfg.window_s),
            "height": 132,
            "legend": {"show": True, "live": False},
            "cursor": {"show": False},
        }
        specs = {
            "error": ("tracking error e (mm)", (_series("e1", "#1c7ed6"), _series("e2", "#f76707"))),
            "disturbance": (
                "disturbance: estimate and true (m/s)",
                (
                    _series("dhat1", "#1c7ed6"),
                    _series("dhat2", "#f76707"),
                    _series("d1 true", "#1c7ed6", [4, 4]),
                    _series("d2 true", "#f76707", [4, 4]),
                ),
            ),
            "wheels": (
                "wheel speeds (rad/s)",
                (
                    _series("R cmd", "#1c7ed6"),
                    _series("L cmd", "#f76707"),
                    _series("R meas", "#1c7ed6", [4, 4]),
                    _series("L meas", "#f76707", [4, 4]),
                ),
            ),
            "timing": (
                "camera: pose rate (Hz) and latency (ms)",
                (_series("pose rate", "#2f9e44"), _series("latency", "#ae3ec9")),
            ),
            "slip": (
                "slip: estimated and true (m/s)",
                (
                    _series("speed", "#1c7ed6"),
                    _series("lateral", "#f76707"),
                    _series("speed true", "#1c7ed6", [4, 4]),
                    _series("lateral true", "#f76707", [4, 4]),
                ),
            ),
        }
        out = {}
        for key, (title, series) in specs.items():
            data = (x, *([nan] * len(series)))
            out[key] = gui.add_uplot(data, ({"label": "t (s)"}, *series), title=title, **common)
        return out

    @staticmethod
    def _scales(window: float) -> dict[str, Any]:
        return {"x": {"time": False, "range": (-window, 0.0)}}

    def _wire(self) -> None:
        d = self.dash

        def client_of(event: Any) -> Any:
            return getattr(event, "client", None)

        def command(act: Callable[[Any], None]) -> Callable[[Any], None]:
            def on_click(event: Any) -> None:
                self.hold_scene()
                act(client_of(event))

            return on_click

        self.estop_btn.on_click(command(lambda c: d.submit(d.estop(c))))
        self.clear_btn.on_click(command(lambda c: d.submit(d.clear(c))))
        self.stop_btn.on_click(command(lambda c: d.submit(d.stop(c))))
        self.start_btn.on_click(command(self._start))
        self.gains_btn.on_click(command(lambda c: d.submit(d.gains(self.gains(), c))))
        self.load_btn.on_click(command(self._load))
        self.apply_payload.on_click(command(lambda c: d.submit(d.payload(float(self.payload_in.value), c))))
        self.apply_dist.on_click(command(lambda c: d.submit(d.disturbance(str(self.dist_dd.value), c))))
        self.traj_dd.on_update(lambda e: self._show_traj())
        self.ctrl_dd.on_update(lambda e: self._show_gains())
        self.upload.on_upload(lambda e: self._uploaded(client_of(e)))
        self.dl_report.on_click(lambda e: self._download("report", client_of(e)))
        self.dl_mcap.on_click(lambda e: self._download("mcap", client_of(e)))
        self.dl_metrics.on_click(lambda e: self._download("metrics", client_of(e)))
        d.on_reply = self._notify

    # --- reading the widgets (any thread) -------------------------------------------------

    def _show_traj(self) -> None:
        for name, folder in self.traj_folders.items():
            folder.visible = name == self.traj_dd.value

    def _show_gains(self) -> None:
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

    def _start(self, client: Any) -> None:
        name, params = self.trajectory()
        if name == "waypoints" and "t" not in params:
            self.dash.submit(self._refuse("controller/start", "upload a waypoint CSV file first", client))
            return
        ctrl, gains = str(self.ctrl_dd.value), self.gains()
        reset = bool(self.reset_cb.value)

        async def go(replace: str = "") -> None:
            reply = await self.dash.start(name, params, ctrl, gains, reset, client, replace=replace)
            going = reply.detail.get("confirm_replace") if not reply.ok else None
            if going and client is not None:
                run_id = str(going.get("run_id", ""))
                self._confirm_replace(client, going, lambda: self.dash.submit(go(run_id)))

        self.dash.submit(go())

    def _confirm_replace(self, client: Any, going: dict[str, Any], yes: Callable[[], None]) -> None:
        """Ask the operator before a run that this dashboard did not start is replaced."""
        who = going.get("origin") or "another client"
        with client.gui.add_modal("Replace the running run?") as modal:
            client.gui.add_markdown(
                f"A run started by **{html.escape(str(who))}** (`{html.escape(str(going.get('run_id', '')))}`) "
                "is active. Replace it with this one?"
            )
            replace_btn = client.gui.add_button("Replace it", color="red")
            cancel_btn = client.gui.add_button("Cancel")

        def on_replace(_: Any) -> None:
            modal.close()
            yes()

        replace_btn.on_click(on_replace)
        cancel_btn.on_click(lambda _: modal.close())

    async def _refuse(self, command: str, error: str, client: Any) -> None:
        self.dash.refuse(command, error, client)

    def _load(self, client: Any) -> None:
        name, params = self.trajectory()
        if name == "waypoints" and "t" not in params:
            self.dash.submit(self._refuse("load test", "upload a waypoint CSV file first", client))
            return
        req = LoadTestRequest(
            trajectory=name,
            trajectory_params=params,
            controller=str(self.ctrl_dd.value),
            controller_params=self.gains(),
            payload_kg=float(self.payload_in.value),
            disturbance=str(self.dist_dd.value),
            loops=int(self.loops_in.value),
        )
        self.dash.submit(self.dash.load_test(req, client))

    def _uploaded(self, client: Any) -> None:
        f = self.upload.value
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / (Path(f.name).name or "waypoints.csv")
            path.write_bytes(f.content)
            try:
                wp = Waypoints.from_csv(path, str(self.interp_dd.value))
            except ConfigError as exc:
                self.wp_info.content = f"**{html.escape(f.name)}**: {html.escape(str(exc).replace(str(path), f.name))}"
                self.dash.submit(self._refuse("waypoints", str(exc).replace(str(path), f.name), client))
                return
        self.waypoints = {"t": wp.t, "x": wp.x, "y": wp.y, "file": f.name}
        self.wp_info.content = f"**{html.escape(f.name)}**: {len(wp.t)} points over {wp.t[-1] - wp.t[0]:.1f} s"
        self.traj_dd.value = "waypoints"
        self._show_traj()

    def _download(self, kind: str, client: Any) -> None:
        load = self.state.load
        if client is None or load is None or kind not in load.files:
            return
        path = Path(load.files[kind])
        try:
            content = path.read_bytes()
        except OSError as exc:
            client.add_notification("Download failed", f"{path}: {exc.strerror}", color="red", auto_close_seconds=8)
            return
        client.send_file_download(f"{Path(load.folder).name}-{path.name}", content, save_immediately=True)

    def _notify(self, command: str, reply: CommandReply, client: Any) -> None:
        if reply.ok or client is None or reply.detail.get("confirm_replace"):
            return  # a replace to confirm is asked in a dialog (see _confirm_replace)
        with contextlib.suppress(Exception):  # the tab may have closed meanwhile
            client.add_notification(f"{command} refused", reply.error, color="red", auto_close_seconds=10)

    def hold_scene(self) -> None:
        """From any thread: send no scene update for ``scene_hold_s`` (see the module doc).

        Called when a command button is pressed, so that the tabs have stopped rendering the
        scene by the time the command's outcome is pushed (:meth:`render_status`).
        """
        self.scene_held_until = time.time() + self.dash.cfg.scene_hold_s

    # --- rendering (the dashboard's loop) -------------------------------------------------

    def render(self, now: float) -> None:
        """A regular frame: the status, the charts and, when due, the scene."""
        self.frame += 1
        s = self.state
        window = float(self.window.value)
        data = s.charts(now, window, self.dash.cfg.chart_points)
        with self.server.atomic():
            self.status_html.content = self.status_text(now)
            for key, handle in self.charts.items():
                if window != self.shown_window:
                    handle.scales = self._scales(window)
                handle.data = data[key]
            self.shown_window = window
            self.counter_html.content = (
                f'<div id="wmr-frame" data-frame="{self.frame}" style="font-size:11px;color:#868e96">'
                f"frame {self.frame}, {len(self.server.get_clients())} client(s), window {window:g} s</div>"
            )
            if self.frame % 3 == 0:
                self.health_html.content = self.health_text(now)
            self._render_load()
            if now >= self.next_scene and now >= self.scene_held_until:
                self.next_scene = max(self.next_scene + 1.0 / self.dash.cfg.scene_hz, now)
                self._render_scene(now)

    def render_status(self, now: float) -> None:
        """Between frames, when something a user waits for happened (a command's reply, a
        change of the controller's state, a service coming or going, a load-test phase):
        the status, health and load-test boxes only, sent at once. GUI-only updates are
        applied by the page as they arrive, without waiting for a 3D render."""
        with self.server.atomic():
            self.status_html.content = self.status_text(now)
            self.health_html.content = self.health_text(now)
            self._render_load()
        self.server.flush()

    def _render_scene(self, now: float) -> None:
        s = self.state
        run = s.run
        if run is not None and run.version != self.drawn_path_version and run.path.shape[0] >= 2:
            self.drawn_path_version = run.version
            pts = np.column_stack((run.path, np.zeros(run.path.shape[0])))
            seg = np.stack((pts[:-1], pts[1:]), axis=1)
            self.path = self.server.scene.add_line_segments("/path", seg, (120, 120, 120), thickness=0.012)
        p = s.latest_pose
        if p is not None and not p.marker_lost:
            self._place(self.robot, p.x, p.y, 0.02, p.theta)
        ref = s.latest_ref
        if ref is not None:
            self._place(self.d_point, ref.x, ref.y, 0.03)
        tr = s.latest_truth
        fresh = tr is not None and now - tr.stamp < 1.0
        self.truth.visible = fresh
        if tr is not None and fresh:
            self._place(self.truth, tr.x, tr.y, 0.025, tr.theta)
        self.scene_frame += 1
        if self.scene_frame % 2 == 0:
            xy = s.trail(now, self.dash.cfg.trail_s, self.trail_n)
            head = (float(xy[-1, 0]), float(xy[-1, 1]))
            last = self.trail_head
            moved = last is None or math.hypot(head[0] - last[0], head[1] - last[1]) >= STILL_M
            if moved or now - self.trail_at >= TRAIL_STILL_S:
                self.trail_head, self.trail_at = head, now
                pts = np.column_stack((xy, np.full(xy.shape[0], 0.005)))
                self.trail.points = np.stack((pts[:-1], pts[1:]), axis=1).astype(np.float32)

    def _place(self, node: Any, x: float, y: float, z: float, theta: float | None = None) -> None:
        """Move a scene node, unless it moved less than ``STILL_M`` and turned less than
        ``STILL_RAD`` since it was last placed (pose noise of a robot standing still is not
        worth a 3D render in every tab)."""
        last = self.placed.get(id(node))
        if last is not None:
            turned = 0.0 if theta is None else abs(math.remainder(theta - last[2], math.tau))
            if math.hypot(x - last[0], y - last[1]) < STILL_M and turned < STILL_RAD:
                return
        self.placed[id(node)] = (x, y, 0.0 if theta is None else theta)
        node.position = (x, y, z)
        if theta is not None:
            node.wxyz = (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))

    def status_text(self, now: float) -> str:
        s = self.state
        st = s.latest_status
        if st is None:
            state = "no controller"
        elif now - st.stamp < 2.0:
            state = s.controller_state(now) or st.state
        else:
            state = "silent"
        colour = STATE_COLOURS.get(state, "#495057")
        reason = html.escape(st.reason) if st is not None else "no status heard"
        p = s.latest_pose
        x, y, th = (p.x, p.y, p.theta) if p is not None else (math.nan, math.nan, math.nan)
        c = s.latest_cmd
        cr, cl, creason = (c.right, c.left, c.reason) if c is not None else (0.0, 0.0, "")
        e = math.hypot(st.e1, st.e2) if st is not None else math.nan
        t_run = st.t_run if st is not None else 0.0
        run = s.run
        what = f"{html.escape(st.controller or '-')} on {html.escape(st.trajectory or '-')}" if st is not None else "-"
        r = s.last_reply
        if r is None:
            reply_html, rok, rcmd, rerr = "", "", "", ""
        else:
            rok, rcmd, rerr = ("1" if r.ok else "0"), r.command, r.error
            ago = max(now - r.at, 0.0)
            if r.ok:
                reply_html = (
                    f'<div style="color:#2f9e44;font-size:12px">✓ {html.escape(r.command)} ok ({ago:.0f} s ago)</div>'
                )
            else:
                reply_html = (
                    '<div id="wmr-error" style="color:#fff;background:#e03131;padding:6px 8px;border-radius:4px;'
                    f'margin-top:4px;font-size:13px"><b>{html.escape(r.command)} refused</b>: '
                    f"{html.escape(for_the_page(r.error))}</div>"
                )
        pose_rate = s.current_pose_rate(now)
        est = st.estimator if st is not None else ""
        lat_ms = 1000.0 * st.pose_latency if st is not None else 0.0
        refused = st.poses_rejected if st is not None else 0
        reinits = st.estimator_reinits if st is not None else 0
        sensing = (
            f"camera latency {lat_ms:.0f} ms, estimator {html.escape(est)}: {refused} pose(s) refused by its gate, "
            f"{reinits} re-init(s), slip {st.slip_v * 1000:+.1f} mm/s, {st.slip_w:+.3f} rad/s"
            if st is not None and est == "ekf"
            else f"camera latency {lat_ms:.0f} ms, no estimator"
        )
        untrusted = st.poses_refused if st is not None else 0
        if untrusted and st is not None:
            sensing += (
                f'<br><span id="wmr-refused" style="color:#e8590c">{untrusted} pose(s) refused before the '
                f"estimator (newest: {html.escape(st.pose_refusal)})</span>"
            )
        if st is not None and st.run_id:
            sensing += f"<br>run {html.escape(st.run_id)} started by {html.escape(st.origin or 'an unnamed client')}"
        return (
            f'<div id="wmr-status" data-state="{html.escape(state)}" data-x="{_num(x, ".4f")}" '
            f'data-y="{_num(y, ".4f")}" data-theta="{_num(th, ".4f")}" data-t-run="{t_run:.2f}" '
            f'data-cmd-right="{cr:.4f}" data-cmd-left="{cl:.4f}" data-cmd-reason="{html.escape(creason)}" '
            f'data-e-mm="{_mm(e)}" data-reply-ok="{rok}" data-reply-cmd="{html.escape(rcmd)}" '
            f'data-reply-error="{html.escape(rerr)}" data-run-t0="{run.t0 if run else 0:.3f}" '
            f'data-latency-ms="{lat_ms:.1f}" data-estimator="{html.escape(est)}" data-rejected="{refused}" '
            f'data-refused="{untrusted}" data-run-id="{html.escape(st.run_id if st else "")}" '
            f'data-frame="{self.frame}" style="font-size:13px;line-height:1.45">'
            f'<span style="background:{colour};color:#fff;padding:2px 8px;border-radius:10px;font-weight:600">'
            f'{html.escape(state.upper())}</span> <span style="color:#495057">{reason}</span><br>'
            f"{what}, t<sub>run</sub> {t_run:.1f} s, |e| {_mm(e)} mm<br>"
            f"pose x {_num(x)} y {_num(y)} m, θ {_num(th, '.2f')} rad, {pose_rate:.0f} Hz<br>"
            f"wheels cmd R {cr:+.2f} L {cl:+.2f} rad/s ({html.escape(creason)})<br>"
            f'<span style="color:#495057;font-size:12px">{sensing}</span>'
            f"{reply_html}</div>"
        )

    def health_text(self, now: float) -> str:
        s = self.state
        rows = []
        for name in sorted(set(SERVICES) | set(s.services)):
            if name == "dashboard":
                continue
            alive = s.services.get(name, False)
            since = s.service_since.get(name)
            when = f"{now - since:.0f} s" if since is not None else ""
            mark = (
                '<span style="color:#2f9e44">● alive</span>' if alive else '<span style="color:#e03131">○ absent</span>'
            )
            rows.append(
                f'<tr data-service="{html.escape(name)}" data-alive="{int(alive)}"><td>{html.escape(name)}</td>'
                f"<td>{mark}</td><td style='color:#868e96'>{when}</td></tr>"
            )
        rejected = sum(self.dash.node.rejected.values())
        link_state = html.escape(s.bridge.state if s.bridge else "")
        return (
            '<div id="wmr-health" style="font-size:13px"><table style="width:100%">'
            + "".join(rows)
            + f'<tr id="wmr-link" data-state="{link_state}"><td>link (motor bridge)</td>'
            f"<td colspan=2>{html.escape(s.link_text(now))}</td></tr></table>"
            f"<div style='color:#868e96;font-size:12px;margin-top:6px'>{s.messages} messages in, "
            f"{rejected} rejected as invalid</div></div>"
        )

    def _render_load(self) -> None:
        load = self.state.load
        if load is None:
            self.load_html.content = (
                '<div id="wmr-load" data-phase="none" style="font-size:13px;color:#868e96">no load test yet</div>'
            )
            return
        stats = load.stats
        self.progress.value = 100.0 * (stats.progress if stats is not None else 0.0) if load.phase != "done" else 100.0
        head = (
            f"<b>{html.escape(load.phase)}</b>: {html.escape(load.trajectory)} / {html.escape(load.controller)}, "
            f"{load.payload_kg:g} kg, {html.escape(load.disturbance)}, "
        )
        if stats is not None and load.phase in ("running", "finishing"):
            head += f"loop {stats.current_loop} of {load.loops}"
        else:
            head += html.escape(load.loops_text())
        rows = []
        if load.metrics is not None:
            source = "true |e|, per loop"
            for item in load.metrics.get("per_loop", []):
                rows.append((item["loop"], item["rms_error_m"], item["max_error_m"]))
            if not rows:
                rows.append(
                    ("all", load.metrics.get("rms_error_m", math.nan), load.metrics.get("max_error_m", math.nan))
                )
        else:
            source = "measured |e|, live"
            rows = [(r["loop"], r["rms_error_m"], r["max_error_m"]) for r in (stats.summary() if stats else [])]
        table = "".join(
            f'<tr class="loop-row" data-loop="{k}" data-rms-mm="{_mm(rms)}" data-max-mm="{_mm(mx)}">'
            f"<td>{k}</td><td>{_mm(rms)}</td><td>{_mm(mx)}</td></tr>"
            for k, rms, mx in rows
        )
        msg = f"<div style='color:#868e96;font-size:12px'>{html.escape(load.message)}</div>" if load.message else ""
        self.load_html.content = (
            f'<div id="wmr-load" data-phase="{html.escape(load.phase)}" style="font-size:13px">{head}'
            f'<table style="width:100%;margin-top:4px"><tr><th>loop</th><th>RMS |e| mm</th><th>max |e| mm</th></tr>'
            f"{table}</table><div style='color:#868e96;font-size:11px'>{source}</div>{msg}</div>"
        )
        ready = load.phase == "done"
        for btn, kind in ((self.dl_report, "report"), (self.dl_mcap, "mcap"), (self.dl_metrics, "metrics")):
            btn.disabled = not (ready and kind in load.files)


def for_the_page(error: str) -> str:
    """A command's error as the operator reads it here: the page's buttons, not the query keys."""
    return error.replace("send controller/clear", "press Clear e-stop (controller/clear)")


# --- process ----------------------------------------------------------------------------------


async def dashboard(node: Node, cfg: DashboardConfig, ready: Callable[[Ui], None] | None = None) -> None:
    """Run the dashboard on ``node`` until cancelled (``ready(ui)`` once it serves)."""
    import viser

    dash = Dashboard(node, cfg)
    dash.declare()
    server = await asyncio.to_thread(viser.ViserServer, host=cfg.host, port=cfg.port, verbose=False)
    try:
        ui = await asyncio.to_thread(Ui, server, dash)
        port = server.get_port()
        if port != cfg.port:  # viser moved to the next free port: the URL the user has would be another's
            raise ConfigError(
                f"port {cfg.port} on {cfg.host} is taken (another dashboard?); choose another with --port "
                "(wmr up --dashboard-port)"
            )
        log.info("dashboard on http://%s:%d for robot %r", cfg.host, port, node.robot)
        if ready is not None:
            ready(ui)
        period = 1.0 / cfg.render_hz
        next_at = time.monotonic()  #: the next regular frame's slot
        not_before = 0.0  #: and the earliest it may go out, PUSH_GAP_S after a push
        while True:
            # Only callbacks on this loop set `wake`, never while a render runs: none is lost.
            woken = dash.wake.is_set()
            dash.wake.clear()
            try:
                if woken:  # something a user waits for: shown at once, between frames
                    ui.render_status(time.time())
                    # Sent on its own, not in one message with a scene update (which the page
                    # would apply only with its next 3D render).
                    not_before = time.monotonic() + PUSH_GAP_S
                due = max(next_at, min(not_before, next_at + period))  # pushes delay a frame by < 1 period
                if time.monotonic() >= due:
                    ui.render(time.time())
                    next_at += period
                    if next_at < time.monotonic() - period:  # fell behind (suspended?): do not catch up
                        next_at = time.monotonic()
                    due = max(next_at, min(not_before, next_at + period))
            except Exception:
                log.exception("render failed")
                next_at = due = time.monotonic() + period
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(dash.wake.wait(), max(due - time.monotonic(), 0.0))
    finally:
        await asyncio.to_thread(server.stop)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr dashboard",
        description="The web dashboard (viser): scene, charts, commands and load tests, over zenoh only.",
        epilog="settings come from --config FILE (TOML; keys are the flags without dashes, at the top level\n"
        "or in a [dashboard] table), then WMR_DASHBOARD_<KEY> environment variables, then the flags.\n\n"
        "example:\n  wmr dashboard --robot sim --connect tcp/127.0.0.1:7447 --port 8080\n"
        "then open http://127.0.0.1:8080 (use --host 0.0.0.0 to share it on the network)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_zenoh_args(p)
    add_config_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if not isinstance(logging.getLevelName(str(a.log_level).upper()), int):
        raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
    cfg = config_from(a, load_config_file(a.config))
    load_tuning(cfg.tuned)  # a bad tuning file fails here, before the service starts
    if port_taken(cfg.host, cfg.port):
        raise ConfigError(f"port {cfg.port} on {cfg.host} is taken (another dashboard?); choose another with --port")
    settings = zenoh_settings_from_args(a)

    async def body(node: Node) -> None:
        await dashboard(node, cfg)

    return run_service("dashboard", a.robot, settings, body, a.log_level)


__all__ = ["Dashboard", "DashboardConfig", "LoadTestRequest", "Ui", "build_parser", "dashboard", "main", "sample_path"]

if __name__ == "__main__":
    raise SystemExit(main())

"""The dashboard's load test: one :class:`services.common.live_run.LiveRun`, the same run as
``wmr experiment --live``, with the page told how it goes.

It sets the simulator's disturbance (by its profile) and payload, puts the robot at the path's
start, records every key to ``run.mcap``, runs N loops and writes ``config.json``,
``metrics.json`` (with ``per_loop``), ``timeseries.csv`` and ``report.png`` into
``<runs-dir>/load-<time>/``, each downloadable from the page. The run goes in a worker thread
(the live run waits and queries as a script does); what it tells the page is handed to the
dashboard's loop (:class:`PageEvents`), where the state lives. A Stop or an E-STOP from any
page or client ends it early (``follow_stops``), and what was recorded is kept.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from dashboard.config import DashboardConfig
from dashboard.state import DashboardState, LoadTest
from services.common.live_run import LiveRun, RunEvents
from services.common.node import Node
from wmr.config import ExperimentConfig, Resolved, resolve
from wmr.errors import ConfigError
from wmr.messages import CommandReply, ControllerStatusMsg
from wmr.trajectories import Waypoints, make_trajectory


class Host(Protocol):
    """What a load test needs of the dashboard it runs in (:class:`dashboard.service.Dashboard`)."""

    node: Node
    cfg: DashboardConfig
    state: DashboardState
    wake: asyncio.Event  #: set to push the status boxes now
    own_runs: set[str]  #: ids of the runs this dashboard started

    def noted(self, suffix: str, reply: CommandReply, client: Any = None) -> CommandReply: ...

    def refuse(
        self, command: str, error: str, client: Any = None, detail: dict[str, Any] | None = None
    ) -> CommandReply: ...


log = logging.getLogger("wmr.dashboard")

#: s a load test's run goes on past its last loop, so that the last loop's samples reach its
#: end and it counts as a whole loop in ``per_loop`` (the controller's own end of the run comes
#: :data:`services.common.live_run.LIVE_END_MARGIN_S` later still, as for every live run)
LAST_LOOP_TAIL_S = 0.25
INITIAL_OFFSET = (-0.1, -0.1, 0.0)  #: where a reset puts the robot relative to D at t = 0 (as offline)


@dataclass(frozen=True)
class LoadTestRequest:
    """What the page's Load test tab asks for (the trajectory and law are the Run tab's)."""

    trajectory: str
    trajectory_params: dict[str, Any]
    controller: str
    controller_params: dict[str, Any]
    payload_kg: float
    disturbance: str
    loops: int


class PageEvents(RunEvents):
    """A live run's progress, shown on the page: each call is handed to the dashboard's loop."""

    def __init__(self, dash: Host, load: LoadTest, period: float, req: LoadTestRequest, client: Any) -> None:
        self.dash, self.load, self.period, self.req, self.client = dash, load, period, req, client

    def _on_loop(self, fn: Callable[[], object]) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            self.dash.node.loop.call_soon_threadsafe(fn)

    def replied(self, suffix: str, reply: CommandReply) -> None:
        self._on_loop(lambda: self.dash.noted(suffix, reply, self.client))

    def may_replace(self, busy: ControllerStatusMsg) -> bool:
        return bool(busy.run_id) and busy.run_id in self.dash.own_runs  # this dashboard's own run only

    def started(self, t0: float, detail: dict[str, Any]) -> None:
        def shown() -> None:
            try:
                self.dash.state.set_run(detail)
            except (ConfigError, TypeError, ValueError) as exc:  # should not happen: the controller built it
                log.warning("cannot draw the run's path: %s", exc)
            self.dash.state.begin_load(self.load, t0, self.period)
            self.dash.wake.set()

        self._on_loop(shown)

    def say(self, line: str) -> None:
        log.info("load test: %s", line)

    def finishing(self, interrupted: bool, ran_s: float) -> None:
        def shown() -> None:
            self.load.phase, self.load.interrupted, self.load.ran_s = "finishing", interrupted, ran_s
            self.dash.wake.set()

        self._on_loop(shown)

    def title(self, rs: Resolved, metrics: dict[str, Any]) -> str:
        r = self.req
        return (
            f"load test: {r.trajectory} / {r.controller} / {r.disturbance} / {r.payload_kg:g} kg / "
            f"{self.load.loops_text()}"
        )


def new_folder(runs_dir: Path) -> Path:
    """A folder under ``runs_dir`` named for the time, not there yet (the run writes it whole)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for i in range(100):
        folder = runs_dir / (f"load-{stamp}" if i == 0 else f"load-{stamp}-{i}")
        if not folder.exists():
            return folder
    raise ConfigError(f"cannot make a new folder under {runs_dir}")


async def run_load_test(dash: Host, req: LoadTestRequest, client: Any = None) -> None:
    """On the dashboard's loop: check ``req``, run it (in a worker thread) and show the results."""
    cmd = "load test"
    s = dash.state
    if s.load is not None and s.load.active:
        dash.refuse(cmd, "a load test is already running; stop it first", client)
        return
    if not s.services.get("controller"):
        dash.refuse(cmd, "no controller is alive (start the stack with `wmr up`)", client)
        return
    if req.loops < 1:
        dash.refuse(cmd, f"loops must be >= 1, got {req.loops}", client)
        return
    try:
        traj = make_trajectory(req.trajectory, **req.trajectory_params)
        period = traj.period
        if period is None:  # waypoints: one pass
            assert isinstance(traj, Waypoints)
            period, loops = float(traj.t[-1]), 1
        else:
            loops = req.loops
        rs = resolve(
            ExperimentConfig(
                trajectory=req.trajectory,
                trajectory_params=dict(req.trajectory_params),
                controller=req.controller,
                controller_params=dict(req.controller_params),
                disturbance=req.disturbance,
                load_kg=req.payload_kg,
                duration=period * loops + LAST_LOOP_TAIL_S,
                # The controller steps once per pose (or wheel state): the rate the page sees now.
                control_hz=max(round(s.current_pose_rate(time.time(), 5.0)), 1) if len(s.poses) else 30.0,
                settle_s=period if loops > 1 else 0.0,
                initial_offset=INITIAL_OFFSET,
            )
        )
    except (ConfigError, TypeError, ValueError) as exc:
        dash.refuse(cmd, str(exc), client)
        return
    load = LoadTest(
        trajectory=req.trajectory,
        controller=req.controller,
        payload_kg=req.payload_kg,
        disturbance=req.disturbance,
        loops=loops,
        duration_s=rs.cfg.duration,
    )
    s.load = load
    folder = new_folder(Path(dash.cfg.runs_dir))
    load.folder = str(folder)
    run = LiveRun(
        dash.node.session,
        dash.node.robot,
        rs,
        folder,
        s.simulated,
        origin="dashboard",
        follow_stops=True,
        period=period,
        extra={"loops_requested": loops},
        source="dashboard load test",
        events=PageEvents(dash, load, period, req, client),
    )
    dash.own_runs.add(run.run_id)
    dash.wake.set()
    try:
        metrics = await asyncio.to_thread(run.run)
    except ConfigError as exc:  # refused before the start: nothing moved
        load.phase, load.message = "failed", str(exc)
        dash.wake.set()
        return
    except asyncio.CancelledError:
        run.cancel.set()  # the dashboard is shutting down: the run stops and keeps what it recorded
        raise
    except Exception as exc:
        log.exception("load test")
        load.phase, load.message = "failed", f"could not write the results: {exc}"
        dash.wake.set()
        return
    load.files = {kind: str(folder / name) for kind, name in FILES.items()}
    load.metrics = metrics
    load.phase = "done"
    load.message = f"results in {folder}"
    dash.wake.set()


#: what a load test writes that the page offers, by kind
FILES = {"mcap": "run.mcap", "report": "report.png", "metrics": "metrics.json", "timeseries": "timeseries.csv"}


__all__ = ["INITIAL_OFFSET", "LAST_LOOP_TAIL_S", "LoadTestRequest", "PageEvents", "new_folder", "run_load_test"]

"""The dashboard's zenoh side: subscriptions into :class:`dashboard.state.DashboardState`, and
the commands, all on the node's asyncio loop.

Viser calls the page's callbacks on its own threads. They never call zenoh: they read the
widgets and hand a coroutine to the loop (:meth:`Dashboard.submit`), which sends the query and
records the reply (:meth:`Dashboard.noted`), which is pushed to the page's status box at once.
Commands: ``controller/start|stop|estop|clear|gains`` and ``sim/reset|payload|disturbance``; a
refused command's error text is shown in the status box of every tab (and as a notification
to the tab that sent it).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import uuid
from collections.abc import Callable, Coroutine
from typing import Any

import msgspec

from dashboard.config import DashboardConfig
from dashboard.load_test import INITIAL_OFFSET, LoadTestRequest, run_load_test
from dashboard.state import DashboardState
from services.common.client import query
from services.common.node import Node
from wmr import keys
from wmr.config import initial_pose
from wmr.disturbances import load_profile
from wmr.errors import ConfigError
from wmr.messages import (
    BridgeHealth,
    CameraStats,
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
from wmr.trajectories import make_trajectory
from wmr.tune import load_tuning

log = logging.getLogger("wmr.dashboard")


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
        self._asked: set[int] = set()  #: run versions whose detail was asked of the controller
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
            ("vision/stats", CameraStats, s.on_camera),
        )
        for suffix, kind, handler in subs:
            n.subscribe(suffix, kind, handler)
        n.watch_liveliness(keys.alive_key(n.robot, "*"), self._on_alive)

    def _on_status(self, st: ControllerStatusMsg) -> None:
        prev = self.state.latest_status
        self.state.on_status(st)
        if prev is None or prev.state != st.state:
            self.wake.set()
        run = self.state.run
        if run is not None and run.traj is None and run.version not in self._asked:
            # A run started elsewhere (a script, another dashboard, before a restart): ask the
            # controller for its trajectory and gains, so the page shows the run as it is.
            self._asked.add(run.version)
            task = asyncio.ensure_future(self._learn_run(run.version))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def _learn_run(self, version: int) -> None:
        """``controller/gains`` with no parameters (a read): the running run's detail."""
        key = self.node.allowed_key("controller/gains", "read")
        reply = await query(self.node.session, key, SetGains(params={}), timeout=2.0)
        run = self.state.run
        if not reply.ok or run is None or run.version != version:
            return  # no run any more, or another one started meanwhile
        if abs(float(reply.detail.get("t0", -1.0)) - run.t0) > 0.05:
            return  # the reply is about another run
        try:
            self.state.set_run(reply.detail)
        except (ConfigError, TypeError, ValueError) as exc:  # should not happen: the controller built it
            log.warning("cannot draw the running run's path: %s", exc)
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
        key = self.node.allowed_key(suffix, "read")  # a command the key table gives the dashboard
        reply = await query(self.node.session, key, req, timeout=timeout)
        return self.noted(suffix, reply, client)

    def noted(self, suffix: str, reply: CommandReply, client: Any = None) -> CommandReply:
        """On the loop: a command's reply, recorded for the page and pushed to it; returned."""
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
        key = self.node.allowed_key("controller/start", "read")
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
        """The simulator's disturbance from now on: the profile ``name``, sent as data (as a live run does)."""
        try:
            profile = load_profile(name)
        except ConfigError as exc:
            return self.refuse("sim/disturbance", str(exc), client)
        return await self.command("sim/disturbance", SetDisturbance(profile=profile.to_dict()), client)

    async def load_test(self, req: LoadTestRequest, client: Any = None) -> None:
        """Set up, run ``req.loops`` loops, stop, and write the results (:mod:`dashboard.load_test`)."""
        await run_load_test(self, req, client)


__all__ = ["Dashboard"]

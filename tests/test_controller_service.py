"""The controller service over real zenoh on loopback, with the loop closed through the wire.

Each test runs a zenoh router (``zenoh_router``), the service in-process with
``services.common.node.serve`` as an asyncio task, and a kinematic robot in the test: a unicycle
(r = 0.06 m, b = 0.155 m) whose wheels follow the newest ``wheels/cmd`` with a 20 ms lag (the
inner loop's 50 rad/s crossover), integrated and published as ``pose`` (stamped at "capture")
and ``wheels/state`` at 30 Hz.

To keep the file short the circle is run at omega = 0.3 rad/s (0.3 m/s on a 1 m radius, three
times the paper's speed), so the closed loop settles within a few seconds of wall time.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import logging
import math
import re
import time
import tomllib
from collections.abc import AsyncIterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import zenoh

from services.common.client import query
from services.common.node import Node, ZenohSettings, serve
from services.controller.service import (
    CONFIG_FIELDS,
    ControllerConfig,
    ControllerService,
    build_parser,
    config_from,
    controller,
    main,
    write_state,
)
from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import (
    CommandEvent,
    CommandReply,
    ControllerStatusMsg,
    Empty,
    PoseMsg,
    Reference,
    SetGains,
    StartRequest,
    StopRequest,
    WheelCommandMsg,
    WheelState,
    decode,
    encode,
)
from wmr.trajectories import make_trajectory
from wmr.tune import LIVE_TUNING

ROBOT = "t1"
# Wall-clock sensitive: `make test` runs these alone, after the parallel part.
pytestmark = pytest.mark.realtime
R, B = 0.06, 0.155
POSE_HZ = 30.0
WHEEL_TAU = 0.02  #: s, first-order lag of the wheels behind the command
CIRCLE = {"radius": 1.0, "omega": 0.3}
#: rad/s: largest change between consecutive commands we call "no jump". Without the ramp the
#: command jumps by 5-10 rad/s; the ramp moves ~0.7 rad/s a pose period, several times that
#: when poses come late or in a burst on a loaded machine (the ramp follows the wall clock).
MAX_STEP = 3.0
#: rad/s: the ramp starts from the newest wheel state the controller had; the wheels move
#: between 100 Hz states while they accelerate, so the test's "state before" differs a little.
RAMP_START_TOL = 0.3


def k(suffix: str) -> str:
    return keys.key(ROBOT, suffix)


# --- the robot in the test ------------------------------------------------------------------


class Bot:
    """Kinematic unicycle driven over zenoh; records everything the controller publishes."""

    def __init__(self, session: zenoh.Session, x: float, y: float, theta: float) -> None:
        self.session = session
        self.x, self.y, self.theta = x, y, theta
        self.wr = self.wl = 0.0
        self.cmd = (0.0, 0.0)
        self.send_poses = True
        self.lose_next = False  #: send one marker_lost pose
        self.seq = 0
        self.poses: list[PoseMsg] = []
        self.states: list[WheelState] = []
        self.cmds: list[tuple[float, WheelCommandMsg]] = []  #: (arrival wall time, command)
        self.status: list[ControllerStatusMsg] = []
        self.refs: list[Reference] = []
        self.subs = [
            session.declare_subscriber(k("wheels/cmd"), self._on_cmd),
            session.declare_subscriber(k("controller/status"), self._on(ControllerStatusMsg, self.status)),
            session.declare_subscriber(k("reference"), self._on(Reference, self.refs)),
        ]
        self.task: asyncio.Task[None] | None = None

    def _on_cmd(self, sample: zenoh.Sample) -> None:  # zenoh thread; list.append is atomic
        msg = decode(WheelCommandMsg, sample.payload.to_bytes())
        self.cmd = (msg.right, msg.left)
        self.cmds.append((time.time(), msg))

    @staticmethod
    def _on(kind: type, out: list[Any]) -> Any:
        return lambda sample: out.append(decode(kind, sample.payload.to_bytes()))

    def advance(self, dt: float) -> None:
        n = max(1, round(dt / 0.001))
        h = dt / n
        g = 1.0 - math.exp(-h / WHEEL_TAU)
        for _ in range(n):
            self.wr += g * (self.cmd[0] - self.wr)
            self.wl += g * (self.cmd[1] - self.wl)
            v = R * (self.wr + self.wl) / 2
            w = R * (self.wr - self.wl) / (2 * B)
            self.x += v * math.cos(self.theta) * h
            self.y += v * math.sin(self.theta) * h
            self.theta += w * h

    async def _loop(self) -> None:
        last = time.time()
        deadline = time.monotonic()
        while True:
            deadline += 1.0 / POSE_HZ
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
            t = time.time()
            self.advance(t - last)
            last = t
            self.seq += 1
            ws = WheelState(stamp=t, seq=self.seq, right=self.wr, left=self.wl, command_source="command")
            self.states.append(ws)
            self.session.put(k("wheels/state"), encode(ws))
            if self.send_poses:
                lost = self.lose_next
                self.lose_next = False
                p = PoseMsg(
                    stamp=time.time(),
                    seq=self.seq,
                    x=0.0 if lost else self.x,
                    y=0.0 if lost else self.y,
                    theta=0.0 if lost else self.theta,
                    marker_lost=lost,
                    source="test",
                )
                self.poses.append(p)
                self.session.put(k("pose"), encode(p))

    def start(self) -> None:
        self.task = asyncio.ensure_future(self._loop())

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
        for s in self.subs:
            s.undeclare()

    def cmds_after(self, t: float) -> list[WheelCommandMsg]:
        return [c for arrival, c in list(self.cmds) if arrival > t]

    def state_before(self, t: float) -> WheelState:
        return [s for s in self.states if s.stamp <= t][-1]

    def ramp_starts_from_a_measurement(self, cmd: WheelCommandMsg) -> bool:
        """Whether ``cmd`` (a ramp's first command) starts at one of the last wheel states sent.

        The controller uses the newest state it has received; the one sent just before the
        command may still be on the wire, and while the wheels accelerate (20 ms lag) two
        consecutive 30 Hz states differ by more than the tolerance, so the last three count.
        """
        recent = [s for s in self.states if s.stamp <= cmd.stamp][-3:]
        return any(
            abs(cmd.right - s.right) < RAMP_START_TOL and abs(cmd.left - s.left) < RAMP_START_TOL for s in recent
        )


def at_circle_start() -> tuple[float, float, float]:
    ref = make_trajectory("circle", **CIRCLE).sample(0.0)
    return ref.x, ref.y, math.atan2(ref.vy, ref.vx)


# --- running the service --------------------------------------------------------------------


@pytest.fixture
def cfg(tmp_path: Path) -> ControllerConfig:
    # The pose-driven loop (one step per pose, no estimator; the estimator's loop has its own
    # tests in test_controller_estimator.py) with the live tuning's gains. The core's defaults
    # (the paper's) leave this 30 Hz loop with a pose-to-wheel delay on the edge of stability:
    # under a loaded CPU the later commands grow a period-2 oscillation (6.2, 5.6, 6.8, 4.6, 7.5,
    # 3.7 rad/s on consecutive poses), which is the chatter the sensing issue measured, not a
    # property of the service's ramp, deadman or restart that these tests are about.
    return ControllerConfig(
        deadman_s=0.2,
        idle_hz=10.0,
        ramp_s=0.5,
        state_file=tmp_path / "controller.json",
        tuned=LIVE_TUNING,
        estimator="none",
        pose_source="test",
    )


async def ask(session: zenoh.Session, suffix: str, req: Any, timeout: float = 2.0) -> CommandReply:
    return await query(session, k(suffix), req, timeout=timeout)


@contextlib.asynccontextmanager
async def service(endpoint: str, session: zenoh.Session, cfg: ControllerConfig) -> AsyncIterator[Node]:
    """The controller service running in this loop; yields its Node once it answers queries."""
    stop = asyncio.Event()
    nodes: list[Node] = []

    async def body(node: Node) -> None:
        nodes.append(node)
        await controller(node, cfg)

    task = asyncio.ensure_future(serve("controller", ROBOT, ZenohSettings(connect=(endpoint,)), body, stop))
    try:
        for _ in range(100):
            if task.done():
                task.result()
            # A gains change naming no real parameter is refused whatever the state: a harmless probe.
            reply = await ask(session, "controller/gains", SetGains(params={"probe": 0}), timeout=0.5)
            if not reply.error.startswith("no answer"):
                break
            await asyncio.sleep(0.05)
        else:
            raise AssertionError("the controller service never answered")
        await asyncio.sleep(0.1)  # let the router learn the service's subscribers
        yield nodes[0]
    finally:
        stop.set()
        await task


async def start_circle(session: zenoh.Session, controller_name: str = "dob") -> float:
    reply = await ask(
        session,
        "controller/start",
        StartRequest(trajectory="circle", trajectory_params=CIRCLE, controller=controller_name),
    )
    assert reply.ok, reply.error
    return float(reply.detail["t0"])


def max_step(cmds: list[WheelCommandMsg]) -> float:
    """The largest change between consecutive commands, per pose period of time passed.

    The ramp follows the wall clock: after a stall of a loaded machine one command covers
    several periods, and that is not a jump.
    """
    period = 1.0 / POSE_HZ
    return max(
        (
            max(abs(b.right - a.right), abs(b.left - a.left)) * period / max(b.stamp - a.stamp, period)
            for a, b in itertools.pairwise(cmds)
        ),
        default=0.0,
    )


def tracking(cmds: list[WheelCommandMsg]) -> list[WheelCommandMsg]:
    return [c for c in cmds if c.reason in ("track", "ramp")]


# --- closed loop ----------------------------------------------------------------------------


async def test_closed_loop_converges_and_commands_answer_poses(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = Bot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await asyncio.sleep(0.3)
        t_start = time.time()
        t0 = await start_circle(zenoh_client)
        assert abs(t0 - t_start) < 0.5
        await asyncio.sleep(8.0)
        await bot.stop()
    traj = make_trajectory("circle", **CIRCLE)
    errors = []
    for p in bot.poses:
        t_run = p.stamp - t0
        if t_run >= 0:
            ref = traj.sample(t_run)
            errors.append((t_run, math.hypot(p.x - ref.x, p.y - ref.y)))
    late = [e for t, e in errors if t >= 6.0]
    assert late and max(late) < 0.005, f"true error after 6 s: max {max(late) * 1000:.2f} mm"

    # Every tracking command answers a pose, and the reference was taken at the pose's capture time.
    stamps = {p.stamp for p in bot.poses}
    run_cmds = tracking(bot.cmds_after(t_start))
    assert len(run_cmds) > 0.8 * POSE_HZ * 8.0
    assert all(c.pose_stamp in stamps for c in run_cmds)
    sorted_stamps = sorted(stamps)
    assert bot.refs
    for ref in bot.refs:
        nearest = min(sorted_stamps, key=lambda s: abs(s - (t0 + ref.t_run)))
        assert abs(nearest - (t0 + ref.t_run)) < 1e-5
        assert ref.trajectory == "circle"
    running = [s for s in bot.status if s.state == "running"]
    assert running and all(abs(s.t_run - (s.pose_stamp - t0)) < 1e-5 for s in running)
    assert all(s.pose_stamp in stamps and s.controller == "dob" for s in running)
    assert running[-1].mode == "track" and running[-1].reason == "tracking"

    # The start ramps from the wheels at rest to the law's command: no jump.
    assert run_cmds[0].reason == "ramp" and abs(run_cmds[0].right) < 0.05 and abs(run_cmds[0].left) < 0.05
    assert any(c.reason == "track" for c in run_cmds[:30])
    assert max_step(run_cmds) < MAX_STEP


async def test_deadman_then_resume_ramps_from_measured_wheels(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = Bot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await start_circle(zenoh_client)
        await asyncio.sleep(1.5)
        bot.send_poses = False
        await asyncio.sleep(0.05)
        last_pose = bot.poses[-1].stamp
        await asyncio.sleep(0.6)
        gap_cmds = [(a, c) for a, c in list(bot.cmds) if a > last_pose]
        gap_status = [s for s in bot.status if s.stamp > last_pose]
        t_resume = time.time()
        bot.send_poses = True
        await asyncio.sleep(1.5)
        await bot.stop()

    first_zero = next(a for a, c in gap_cmds if c.reason == "deadman")
    # Not before the deadman time, and soon after it (the bound is loose: a shared machine can
    # stall the test's process; bench/bench_live.py measures the loop's latencies).
    assert first_zero - last_pose <= cfg.deadman_s + 0.25, f"zero after {(first_zero - last_pose) * 1000:.0f} ms"
    assert first_zero - last_pose >= cfg.deadman_s - 0.01
    assert all(c.right == 0.0 and c.left == 0.0 for a, c in gap_cmds if a >= first_zero)
    dead = [s for s in gap_status if s.state == "deadman"]
    assert dead and all(re.fullmatch(r"no pose for \d+ ms", s.reason) for s in dead)
    assert int(dead[0].reason.split()[3]) >= 200

    after = tracking(bot.cmds_after(t_resume))
    assert after[0].reason == "ramp"
    assert bot.ramp_starts_from_a_measurement(after[0]), (after[0], bot.state_before(after[0].stamp))
    assert max_step(after) < MAX_STEP
    assert after[-1].reason == "track"
    assert bot.status[-1].state == "running"


async def test_marker_lost_gives_zero_at_once(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = Bot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await start_circle(zenoh_client)
        await asyncio.sleep(1.0)
        bot.lose_next = True
        await asyncio.sleep(0.8)
        await bot.stop()
    lost = next(p for p in bot.poses if p.marker_lost)
    answer = [(a, c) for a, c in bot.cmds if c.pose_stamp == lost.stamp]
    assert len(answer) == 1
    arrival, cmd = answer[0]
    assert (cmd.right, cmd.left, cmd.reason) == (0.0, 0.0, "deadman")
    assert arrival - lost.stamp < 0.25  # answered at once: the zero answers the lost pose itself
    st = [s for s in bot.status if s.pose_stamp == lost.stamp]
    assert st and st[0].state == "deadman" and st[0].reason == "marker lost"
    later = tracking([c for a, c in bot.cmds if a > arrival])
    assert later and later[0].reason == "ramp" and later[-1].reason == "track"


async def test_a_run_with_a_duration_ends_by_itself(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    """A script that dies mid-run (kill -9) must not leave the robot driving: duration_s."""
    bot = Bot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        refused = await ask(zenoh_client, "controller/start", StartRequest(duration_s=-1.0))
        assert not refused.ok and "duration_s" in refused.error
        reply = await ask(zenoh_client, "controller/start", StartRequest(trajectory_params=CIRCLE, duration_s=1.5))
        assert reply.ok and reply.detail["duration_s"] == 1.5
        t0 = float(reply.detail["t0"])
        await asyncio.sleep(2.5)  # nobody sends controller/stop
        await bot.stop()
    assert json.loads(cfg.state_file.read_text())["state"] == "idle"  # type: ignore[union-attr]
    tracked = tracking(bot.cmds_after(t0))
    assert tracked and all(c.pose_stamp - t0 < 1.5 for c in tracked)  # no step past the end
    after = [c for _, c in bot.cmds if c.stamp > t0 + 1.5 + 0.2]
    assert after and all(c.right == 0.0 and c.left == 0.0 and c.reason == "stopped" for c in after)
    finished = [s for s in bot.status if s.reason.startswith("run finished")]
    assert finished and finished[0].state == "idle" and "1.5 s" in finished[0].reason


async def test_estop_refuses_start_until_clear(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = Bot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await start_circle(zenoh_client)
        await asyncio.sleep(1.0)
        assert max(abs(bot.cmd[0]), abs(bot.cmd[1])) > 1.0
        t_send = time.time()
        assert (await ask(zenoh_client, "controller/estop", Empty())).ok
        await asyncio.sleep(0.4)
        refused = await ask(zenoh_client, "controller/start", StartRequest(trajectory="circle"))
        assert not refused.ok and "emergency stop" in refused.error and "controller/clear" in refused.error
        during = [(a, c) for a, c in list(bot.cmds) if a > t_send]
        estop_status = [s for s in bot.status if s.stamp > t_send]
        assert (await ask(zenoh_client, "controller/clear", Empty())).detail["state"] == "idle"
        t_restart = time.time()
        await start_circle(zenoh_client)
        await asyncio.sleep(0.7)
        await bot.stop()
    i_first = next(i for i, (a, c) in enumerate(during) if c.reason == "estop")
    first = during[i_first][0]
    assert first - t_send < 0.25  # at once, not at the next pose (loose bound: shared machine)
    assert i_first <= 1  # at most a command already in flight before it
    assert all(c.right == 0.0 and c.left == 0.0 and c.reason == "estop" for a, c in during[i_first:])
    assert sum(c.reason == "estop" for a, c in during) >= 3  # idle-rate zeros go on
    assert estop_status and all(s.state == "estop" for s in estop_status if s.stamp > first)
    again = tracking(bot.cmds_after(t_restart))
    assert again and again[-1].reason == "track" and bot.status[-1].state == "running"


async def test_a_start_during_a_run_is_refused_unless_it_says_replace(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    async with service(zenoh_router, zenoh_client, cfg):
        first = await ask(zenoh_client, "controller/start", StartRequest(trajectory="circle"))
        assert first.ok and len(first.detail["run_id"]) >= 8  # an id made up for a start without one
        again = await ask(zenoh_client, "controller/start", StartRequest(trajectory="eight"))
        assert not again.ok and "(circle with dob) is going" in again.error and "replace" in again.error
        assert again.detail["run_id"] == first.detail["run_id"]
        took = await ask(zenoh_client, "controller/start", StartRequest(trajectory="eight", replace=True))
        assert took.ok and took.detail["trajectory"]["name"] == "eight" and took.detail["t0"] > first.detail["t0"]
        assert took.detail["replaced"]["run_id"] == first.detail["run_id"]
        assert (await ask(zenoh_client, "controller/stop", Empty())).ok
        assert (await ask(zenoh_client, "controller/start", StartRequest(trajectory="circle"))).ok  # idle again


async def test_runs_have_owners_and_a_stop_for_a_replaced_run_changes_nothing(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    async with service(zenoh_router, zenoh_client, cfg):
        script = StartRequest(trajectory="circle", run_id="script-1", origin="script")
        assert (await ask(zenoh_client, "controller/start", script)).ok
        refused = await ask(zenoh_client, "controller/start", StartRequest(trajectory="eight", origin="dashboard"))
        assert not refused.ok and "run 'script-1' started by script" in refused.error
        assert refused.detail == {"run_id": "script-1", "origin": "script"}
        # A check answers as a start would and changes nothing.
        check = await ask(zenoh_client, "controller/start", StartRequest(trajectory="eight", replace=True, check=True))
        assert check.ok and check.detail["replaces"] == {"run_id": "script-1", "origin": "script"}
        op = StartRequest(trajectory="eight", replace=True, run_id="op-7", origin="dashboard")
        assert (await ask(zenoh_client, "controller/start", op)).ok
        # The replaced script's stop at its end names its own run: it leaves the operator's run alone.
        late = await ask(zenoh_client, "controller/stop", StopRequest(run_id="script-1"))
        assert not late.ok and "'script-1' is not the active run" in late.error and "nothing was stopped" in late.error
        st = await next_status(zenoh_client)
        # (no poses in this test: the deadman holds the wheels, the run is the operator's all the same)
        assert st.state in ("running", "deadman") and st.run_id == "op-7" and st.origin == "dashboard"
        assert (await ask(zenoh_client, "controller/stop", StopRequest(run_id="op-7"))).ok
        st = await next_status(zenoh_client)
        assert st.state == "idle" and st.run_id == ""
        # An e-stop always stops, whatever run it names.
        assert (await ask(zenoh_client, "controller/start", script)).ok
        assert (await ask(zenoh_client, "controller/estop", StopRequest(run_id="gone"))).ok
        assert (await next_status(zenoh_client)).state == "estop"


async def next_status(session: zenoh.Session, timeout: float = 3.0) -> ControllerStatusMsg:
    """The next controller/status published after this call."""
    got: asyncio.Queue[ControllerStatusMsg] = asyncio.Queue()
    loop = asyncio.get_running_loop()
    sub = session.declare_subscriber(
        k("controller/status"),
        lambda s: loop.call_soon_threadsafe(got.put_nowait, decode(ControllerStatusMsg, s.payload.to_bytes())),
    )
    try:
        await asyncio.wait_for(got.get(), timeout)  # may have been made before the command's reply
        return await asyncio.wait_for(got.get(), timeout)
    finally:
        sub.undeclare()


async def test_every_answered_command_is_published_as_an_event(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    events: list[CommandEvent] = []
    sub = zenoh_client.declare_subscriber(
        k("events"), lambda s: events.append(decode(CommandEvent, s.payload.to_bytes()))
    )
    try:
        async with service(zenoh_router, zenoh_client, cfg):
            assert (await ask(zenoh_client, "controller/start", StartRequest(trajectory="circle"))).ok
            assert (await ask(zenoh_client, "controller/estop", Empty())).ok
            assert not (await ask(zenoh_client, "controller/start", StartRequest(trajectory="eight"))).ok
            assert (await ask(zenoh_client, "controller/clear", Empty())).ok
            await asyncio.to_thread(
                lambda: list(zenoh_client.get(k("controller/gains"), payload=b"garbage", timeout=2))
            )
            for _ in range(40):
                if any(e.error.startswith("bad ") for e in events):  # the last one is in
                    break
                await asyncio.sleep(0.05)
    finally:
        sub.undeclare()
    events = events[
        next(i for i, e in enumerate(events) if e.command == "controller/start") :
    ]  # after the fixture's probe
    assert [(e.command, e.ok) for e in events] == [
        ("controller/start", True),
        ("controller/estop", True),
        ("controller/start", False),
        ("controller/clear", True),
        ("controller/gains", False),
    ]
    assert all(e.service == "controller" and e.stamp > 0 for e in events)
    assert events[0].request["trajectory"] == "circle" and events[2].request["trajectory"] == "eight"
    assert "emergency stop" in events[2].error
    assert events[4].request == {} and events[4].error.startswith("bad ")


async def test_bad_start_and_gains_changes(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = Bot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        for req, needle in [
            (StartRequest(trajectory="spiral"), "spiral"),
            (StartRequest(trajectory="circle", trajectory_params={"radius": -1}), "radius"),
            (StartRequest(trajectory="circle", trajectory_params={"spin": 1}), "spin"),
            (StartRequest(controller="nope"), "nope"),
            (StartRequest(controller_params={"lambda1": "x"}), "lambda1"),
            (StartRequest(controller_params={"foo": 1}), "foo"),
            # A client cannot make the controller read a file of its host (errors would echo it).
            (StartRequest(trajectory="waypoints", trajectory_params={"file": "/etc/passwd"}), "reads no file"),
        ]:
            reply = await ask(zenoh_client, "controller/start", req)
            assert not reply.ok and needle in reply.error, (req, reply)
        idle = await ask(zenoh_client, "controller/gains", SetGains(params={"lambda1": 3.0}))
        assert not idle.ok and "no run" in idle.error

        bot.start()
        await start_circle(zenoh_client)
        await asyncio.sleep(1.2)
        t_gains = time.time()
        reply = await ask(zenoh_client, "controller/gains", SetGains(params={"lambda1": 3.0, "L2": 50}))
        assert reply.ok, reply.error
        assert reply.detail["controller"]["lambda1"] == 3.0 and reply.detail["controller"]["L2"] == 50.0
        tuned = tomllib.loads(LIVE_TUNING.read_text())["controller_params"]
        assert reply.detail["controller"]["lambda2"] == tuned["lambda2"]  # the rest is kept
        for bad, needle in [({"bogus": 1}, "bogus"), ({"lambda1": -1}, "lambda1"), ({"delta_mode": "x"}, "delta_mode")]:
            refused = await ask(zenoh_client, "controller/gains", SetGains(params=bad))
            assert not refused.ok and needle in refused.error, refused
        await asyncio.sleep(0.8)
        same = await ask(zenoh_client, "controller/gains", SetGains(params={}))
        assert same.ok and same.detail["controller"]["lambda1"] == 3.0
        await asyncio.sleep(1.0)  # let that change's ramp finish, even on a loaded machine
        await bot.stop()
    around = tracking(bot.cmds_after(t_gains - 0.5))
    first = next(i for i, c in enumerate(around) if c.reason == "ramp")  # a pose in flight may come first
    assert all(c.reason == "track" for c in around[:first])
    measured = bot.state_before(around[first].stamp)
    assert abs(measured.right) > 3.0  # the wheels were turning: the ramp starts from there
    assert bot.ramp_starts_from_a_measurement(around[first]), (around[first], measured)
    assert max_step(around) < MAX_STEP
    assert around[-1].reason == "track"


# --- persistence ----------------------------------------------------------------------------


async def test_restart_resumes_the_same_run_without_a_jump(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = Bot(zenoh_client, *at_circle_start())
    bot.start()
    async with service(zenoh_router, zenoh_client, cfg):
        t0 = await start_circle(zenoh_client)
        await asyncio.sleep(1.5)
    saved = json.loads(cfg.state_file.read_text())  # type: ignore[union-attr]
    assert saved["state"] == "running" and saved["t0"] == t0 and saved["trajectory"]["omega"] == 0.3
    assert saved["controller"]["name"] == "dob"
    # That was a clean stop: the run is kept, marked so, and not resumed (a new stack starts idle).
    assert saved["clean_stop"] is True
    async with service(zenoh_router, zenoh_client, cfg):
        await asyncio.sleep(0.5)
        assert (await next_status(zenoh_client)).state == "idle"
    # A crash (kill -9) leaves no such mark: the restarted controller resumes the run.
    del saved["clean_stop"]
    cfg.state_file.write_text(json.dumps(saved))  # type: ignore[union-attr]
    t_restart = time.time()
    async with service(zenoh_router, zenoh_client, cfg):
        await asyncio.sleep(2.5)  # start-up, the wait for a wheel state and the 0.5 s ramp, with margin
        await bot.stop()
        assert (await ask(zenoh_client, "controller/stop", Empty())).ok
    assert json.loads(cfg.state_file.read_text())["state"] == "idle"  # type: ignore[union-attr]

    after = tracking(bot.cmds_after(t_restart))
    assert len(after) > 30
    stamps = {p.stamp for p in bot.poses}
    refs = [r for r in bot.refs if r.stamp > t_restart]
    assert refs and all(min(abs(s - (t0 + r.t_run)) for s in stamps) < 1e-5 for r in refs)  # same t0
    assert after[0].reason == "ramp"
    assert bot.ramp_starts_from_a_measurement(after[0]), (after[0], bot.state_before(after[0].stamp))
    assert max_step(after) < MAX_STEP
    assert after[-1].reason == "track"
    assert any(s.reason == "ramp (restart)" for s in bot.status if s.stamp > t_restart)


async def test_stopped_run_and_corrupt_state_file_start_idle(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    assert cfg.state_file is not None
    cfg.state_file.write_bytes(b"\x00{not json")
    seen: list[ControllerStatusMsg] = []
    sub = zenoh_client.declare_subscriber(
        k("controller/status"), lambda s: seen.append(decode(ControllerStatusMsg, s.payload.to_bytes()))
    )
    async with service(zenoh_router, zenoh_client, cfg):
        await asyncio.sleep(0.3)
        reply = await ask(zenoh_client, "controller/estop", Empty())
        assert reply.ok and json.loads(cfg.state_file.read_text())["state"] == "estop"
    async with service(zenoh_router, zenoh_client, cfg):  # an e-stop survives a restart
        refused = await ask(zenoh_client, "controller/start", StartRequest())
        assert not refused.ok and "emergency stop" in refused.error
    sub.undeclare()
    assert seen and seen[0].state == "idle"
    assert not list(cfg.state_file.parent.glob(".*tmp"))


def fake_node() -> Any:
    return SimpleNamespace(robot=ROBOT, key=k, reject=lambda key, reason: None)


@pytest.mark.parametrize(
    "content",
    [
        "",
        "[]",
        '{"version": 1, "state": "running"}',
        '{"version": 1, "state": "running", "t0": NaN, "trajectory": {"name": "circle"},'
        ' "controller": {"name": "dob"}}',
        '{"version": 1, "state": "running", "t0": 1, "trajectory": {"name": "spiral"}, "controller": {"name": "dob"}}',
        '{"version": 1, "state": "running", "t0": 1, "trajectory": {"name": "circle"}, "controller": {"name": "x"}}',
        '{"version": 1, "state": "running", "t0": 1, "trajectory": {"name": "circle", "radius": -1},'
        ' "controller": {"name": "dob"}}',
        '{"version": 1, "state": "flying"}',
        '{"version": 99, "state": "idle"}',
    ],
)
def test_corrupt_state_files_are_ignored(tmp_path: Path, content: str) -> None:
    path = tmp_path / "c.json"
    path.write_text(content)
    svc = ControllerService(fake_node(), ControllerConfig(state_file=path))
    assert svc.state == "idle" and svc.run is None


def test_restore_resumes_only_runs_still_in_time(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    run = {"version": 1, "robot": ROBOT, "state": "running", "controller": {"name": "kanayama", "kx": 3.0}}
    waypoints = {"name": "waypoints", "t": [0, 10], "x": [0, 1], "y": [0, 0]}
    write_state(path, {**run, "t0": time.time() - 5, "trajectory": waypoints})
    svc = ControllerService(fake_node(), ControllerConfig(state_file=path))
    assert svc.state == "running" and svc.run is not None and svc.ramp is not None
    assert svc.run.controller.params()["kx"] == 3.0
    write_state(path, {**run, "t0": time.time() - 20, "trajectory": waypoints})  # ended 10 s ago
    assert ControllerService(fake_node(), ControllerConfig(state_file=path)).state == "idle"
    write_state(path, {**run, "t0": time.time() - 5, "trajectory": waypoints})
    assert ControllerService(fake_node(), ControllerConfig(state_file=path, resume=False)).state == "idle"
    write_state(path, {**run, "robot": "other", "t0": time.time() - 5, "trajectory": waypoints})
    assert ControllerService(fake_node(), ControllerConfig(state_file=path)).state == "idle"


def test_a_run_resumes_after_a_crash_in_its_stack_only_unless_resume_is_asked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "c.json"
    run = {
        "version": 1, "robot": ROBOT, "state": "running", "controller": {"name": "dob"},
        "trajectory": {"name": "circle"}, "run_id": "r1", "origin": "script",
    }  # fmt: skip
    monkeypatch.setenv("WMR_STACK_ID", "stack-a")

    def state(**cfg: Any) -> str:
        return ControllerService(fake_node(), ControllerConfig(state_file=path, **cfg)).state

    write_state(path, {**run, "t0": time.time() - 5, "stack": "stack-a"})  # what a kill -9 leaves
    svc = ControllerService(fake_node(), ControllerConfig(state_file=path))
    assert svc.state == "running" and svc.run is not None and (svc.run.run_id, svc.run.origin) == ("r1", "script")
    write_state(path, {**run, "t0": time.time() - 5, "stack": "stack-a", "clean_stop": True})  # Ctrl-C of wmr up
    assert state() == "idle" and state(resume=True) == "running"
    write_state(path, {**run, "t0": time.time() - 5, "stack": "stack-b"})  # a new `wmr up`
    assert state() == "idle" and state(resume=True) == "running" and state(resume=False) == "idle"


# --- bad input ------------------------------------------------------------------------------

BAD_POSES = [
    b"garbage",
    b"",
    b"[1, 2]",
    b"{}",
    b'{"stamp": -1}',
    b'{"stamp": NaN}',
    b'{"stamp": 1e999}',
    b'{"stamp": 1.0, "x": Infinity}',
    b'{"stamp": 1.0, "x": 1e999}',
    b'{"stamp": "now"}',
    b'{"stamp": 1.0, "bogus": 2}',
    b'{"stamp": 1.0, "quality": 2}',
]
BAD_QUERIES = {
    "controller/start": [b"garbage", b'{"trajectory": 5}', b'{"controller_params": []}', b'{"x": 1}',
                         b'{"trajectory_params": {"omega": NaN}}', b'{"trajectory_params": {"omega": 1e999}}'],
    "controller/stop": [b"garbage", b'{"x": 1}', b"[]", b"NaN"],
    "controller/estop": [b"garbage", b'{"x": 1}', b"[]", b"NaN"],
    "controller/clear": [b"garbage", b'{"x": 1}', b"[]", b"NaN"],
    "controller/gains": [b"garbage", b"{}", b'{"params": 5}', b'{"params": {"lambda1": NaN}}',
                         b'{"params": {}, "x": 1}'],
}  # fmt: skip
N_BAD = 2000


BAD_WHEELS = [b"garbage", b"{}", b'{"stamp": 1.0, "right": NaN}', b'{"stamp": 1.0, "left": "fast"}', b"[0, 0]"]


async def test_bad_input_is_counted_and_the_service_keeps_answering(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING)
    async with service(zenoh_router, zenoh_client, cfg) as node:
        for i in range(N_BAD):
            zenoh_client.put(k("pose"), BAD_POSES[i % len(BAD_POSES)])
            zenoh_client.put(k("wheels/state"), BAD_WHEELS[i % len(BAD_WHEELS)])

        def flood() -> dict[str, list[CommandReply]]:
            pending = {
                suffix: [zenoh_client.get(k(suffix), payload=bad[i % len(bad)], timeout=10.0) for i in range(N_BAD)]
                for suffix, bad in BAD_QUERIES.items()
            }
            out: dict[str, list[CommandReply]] = {}
            for suffix, receivers in pending.items():
                out[suffix] = [decode(CommandReply, r.ok.payload.to_bytes()) for rx in receivers for r in rx if r.ok]
            return out

        replies = await asyncio.to_thread(flood)
        for suffix, got in replies.items():
            assert len(got) == N_BAD, suffix
            assert all(not r.ok and r.error.startswith("bad ") for r in got), suffix
            assert node.rejected[k(suffix)] == N_BAD, suffix
        for _ in range(50):
            if node.rejected[k("pose")] >= N_BAD and node.rejected[k("wheels/state")] >= N_BAD:
                break
            await asyncio.sleep(0.05)
        assert node.rejected[k("pose")] == N_BAD
        assert node.rejected[k("wheels/state")] == N_BAD
        # Each key's rejections are logged with the reason (the first few, then every 1000th).
        for key in (k("pose"), k("wheels/state"), k("controller/start")):
            logged = [r.getMessage() for r in caplog.records if f"rejected input on {key} " in r.getMessage()]
            assert len(logged) >= 5 and all(m.split(": ", 2)[-1].strip() for m in logged), (key, logged[:2])

        # Still alive and tracking.
        bot = Bot(zenoh_client, *at_circle_start())
        bot.start()
        await start_circle(zenoh_client)
        await asyncio.sleep(0.8)
        await bot.stop()
        assert (await ask(zenoh_client, "controller/stop", Empty())).ok
    assert len(tracking([c for _, c in bot.cmds])) > 15


# --- configuration and command line ---------------------------------------------------------


def ns(**kw: Any) -> argparse.Namespace:
    return argparse.Namespace(robot="r1", **kw)


def test_config_defaults_and_precedence(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for field in CONFIG_FIELDS:
        monkeypatch.delenv(f"WMR_CONTROLLER_{field.upper()}", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    c = config_from(ns(), {})
    # None: 1 s with the estimator (it rides through lost frames on the wheels), 0.2 s without.
    assert (c.deadman_s, c.idle_hz, c.ramp_s, c.resume) == (None, 10.0, 0.5, None)
    assert (c.r, c.b, c.wheel_speed_limit) == (0.06, 0.155, 10.0)
    assert (c.tuned, c.estimator) == (LIVE_TUNING, "")
    c = config_from(build_parser().parse_args(["--robot", "r1", "--tuned", "", "--estimator", "none"]), {})
    assert (c.tuned, c.estimator) == (None, "none")
    assert c.state_file == tmp_path / "wmr" / "r1" / "controller.json"
    monkeypatch.delenv("XDG_STATE_HOME")
    assert config_from(ns(), {}).state_file == Path.home() / ".local/state/wmr/r1/controller.json"

    file = {"deadman_s": 0.3, "ramp_s": 1.0, "wheel_speed_limit": 8, "resume": False}
    assert config_from(ns(), file).deadman_s == 0.3
    assert config_from(ns(), {"controller": file, "simulator": {"x": 1}}).wheel_speed_limit == 8.0
    monkeypatch.setenv("WMR_CONTROLLER_DEADMAN_S", "0.4")
    monkeypatch.setenv("WMR_CONTROLLER_STATE_FILE", "")
    c = config_from(ns(), file)
    assert (c.deadman_s, c.ramp_s, c.resume, c.state_file) == (0.4, 1.0, False, None)
    c = config_from(ns(deadman_s="0.5", resume=True, state_file=str(tmp_path / "s.json")), file)
    assert (c.deadman_s, c.resume, c.state_file) == (0.5, True, tmp_path / "s.json")
    a = build_parser().parse_args(["--deadman-s", "0.6", "--no-resume", "--half-track", "0.2"])
    c = config_from(a, {})
    assert (c.deadman_s, c.resume, c.b, c.robot.b) == (0.6, False, 0.2, 0.2)


@pytest.mark.parametrize(
    ("flags", "file", "env", "needles"),
    [
        ({}, {"deadman_s": -1}, {}, ["deadman_s", "config file", "positive"]),
        ({}, {"idle_hz": "fast"}, {}, ["idle_hz", "config file"]),
        ({}, {"ramp_s": True}, {}, ["ramp_s"]),
        ({}, {"deadmans": 1}, {}, ["deadmans"]),
        ({}, {}, {"WMR_CONTROLLER_RAMP_S": "abc"}, ["ramp_s", "WMR_CONTROLLER_RAMP_S"]),
        ({}, {}, {"WMR_CONTROLLER_RESUME": "maybe"}, ["resume", "WMR_CONTROLLER_RESUME"]),
        ({"idle_hz": "nan"}, {}, {}, ["idle_hz", "--idle-hz", "finite"]),
        ({"r": "0"}, {}, {}, ["r (flag --wheel-radius)"]),
        ({}, {"state_file": 3}, {}, ["state_file"]),
        ({}, {"estimator": "ukf"}, {}, ["estimator (config file)", "ekf, none", "'ukf'"]),
        ({}, {}, {"WMR_CONTROLLER_ESTIMATOR": "kalman"}, ["WMR_CONTROLLER_ESTIMATOR", "kalman"]),
    ],
)
def test_bad_config_names_the_field(
    monkeypatch: pytest.MonkeyPatch,
    flags: dict[str, Any],
    file: dict[str, Any],
    env: dict[str, str],
    needles: list[str],
) -> None:
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ConfigError) as exc:
        config_from(ns(**flags), file)
    for needle in needles:
        assert needle in str(exc.value), (needle, str(exc.value))


def test_dataclass_validates_too() -> None:
    with pytest.raises(ConfigError, match="ramp_s"):
        ControllerConfig(ramp_s=-0.1)
    with pytest.raises(ConfigError, match="wheel_speed_limit"):
        ControllerConfig(wheel_speed_limit=0)


def test_help_lists_every_flag_and_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: wmr controller")
    for flag in ("--robot", "--connect", "--config", "--log-level", *(f for _, f, _ in CONFIG_FIELDS.values())):
        assert flag in out, flag
    for default in ("live_camera.toml", "(default 1 with the estimator, 0.2 without)",
                    "(default 10.0)", "(default 0.5)", "(default 0.06)", "(default 0.155)",
                    "XDG_STATE_HOME", "(default sim)", "(default INFO)", "--no-resume"):  # fmt: skip
        assert default in out, default


def test_bad_flag_is_a_one_line_error(wmr: Any) -> None:
    proc = wmr("controller", "--deadman-s", "-1", "--connect", "tcp/127.0.0.1:1")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == "wmr controller: error: deadman_s (flag --deadman-s) must be positive, got '-1'"

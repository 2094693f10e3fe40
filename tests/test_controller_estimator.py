"""The controller service's estimator loop, closed over real zenoh on loopback.

The robot in the test is the kinematic unicycle of ``test_controller_service`` (wheels follow
the newest command with a 20 ms lag), seen the way a real robot sees itself: the encoders
report at 100 Hz, and an overhead camera captures at 30 Hz and delivers each pose 66 ms later
with 0.5 mm / 0.2 deg of noise. Without the estimator this camera makes the default law chatter
between the wheel limits (issue "Track precisely through a real camera"); with it the law runs
at the encoders' rate on the pose estimated for the instant it commands.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import random
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.controller.service import ControllerConfig
from tests.test_controller_service import CIRCLE, Bot, ask, at_circle_start, service, start_circle
from wmr import keys
from wmr.messages import PoseMsg, WheelCommandMsg, WheelState, encode
from wmr.trajectories import make_trajectory
from wmr.tune import LIVE_TUNING

ROBOT = "t1"  # the helpers of test_controller_service talk to this robot
pytestmark = pytest.mark.realtime
WHEEL_HZ, CAMERA_HZ = 100.0, 30.0
LATENCY, NOISE_M, NOISE_RAD = 0.066, 0.0005, 0.0035


def k(suffix: str) -> str:
    return keys.key(ROBOT, suffix)


class CameraBot(Bot):
    """The unicycle of test_controller_service with 100 Hz encoders and a late, noisy 30 Hz camera."""

    def __init__(self, session: zenoh.Session, x: float, y: float, theta: float) -> None:
        super().__init__(session, x, y, theta)
        self.rng = random.Random(1)
        self.send_wheels = True
        self.lose = 0  #: the next this many frames have marker_lost
        self.outlier = False  #: the next frame is 10 cm off
        self.truth: list[tuple[float, float, float]] = []  #: (t, x, y) at every wheel tick

    def _deliver(self, p: PoseMsg) -> None:
        self.poses.append(p)
        self.session.put(k("pose"), encode(p))

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        last = time.time()
        deadline = time.monotonic()
        tick = 0
        while True:
            deadline += 1.0 / WHEEL_HZ
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
            t = time.time()
            self.advance(t - last)
            last = t
            tick += 1
            self.truth.append((t, self.x, self.y))
            if self.send_wheels:
                self.seq += 1
                ws = WheelState(stamp=t, seq=self.seq, right=self.wr, left=self.wl, command_source="command")
                self.session.put(k("wheels/state"), encode(ws))
            if tick % round(WHEEL_HZ / CAMERA_HZ):
                continue
            lost, self.lose = self.lose > 0, max(self.lose - 1, 0)
            off = 0.1 if self.outlier else 0.0
            self.outlier = False
            p = PoseMsg(
                stamp=t,
                seq=tick,
                x=0.0 if lost else self.x + off + self.rng.gauss(0.0, NOISE_M),
                y=0.0 if lost else self.y + self.rng.gauss(0.0, NOISE_M),
                theta=0.0 if lost else self.theta + self.rng.gauss(0.0, NOISE_RAD),
                marker_lost=lost,
                source="test",
            )
            loop.call_later(LATENCY, self._deliver, p)

    def true_error(self, t0: float, after: float) -> list[float]:
        traj = make_trajectory("circle", **CIRCLE)
        out = []
        for t, x, y in self.truth:
            if t - t0 >= after:
                ref = traj.sample(t - t0)
                out.append(math.hypot(x - ref.x, y - ref.y))
        return out


@pytest.fixture
def cfg(tmp_path: Path) -> ControllerConfig:
    """The service's defaults (the estimator, the shipped tuning), state in tmp_path."""
    return ControllerConfig(state_file=tmp_path / "controller.json", pose_source="test")


def steady_steps(cmds: list[tuple[float, WheelCommandMsg]], after: float) -> float:
    """Largest change between consecutive tracking commands sent after wall time ``after``."""
    run = [c for a, c in cmds if a > after and c.reason == "track"]
    return max((max(abs(b.right - a.right), abs(b.left - a.left)) for a, b in itertools.pairwise(run)), default=0.0)


async def test_tracks_a_late_noisy_camera_at_the_wheel_rate_without_chatter(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    assert cfg.tuned == LIVE_TUNING and cfg.estimator == ""
    bot = CameraBot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await asyncio.sleep(0.5)
        t0 = await start_circle(zenoh_client)
        await asyncio.sleep(10.0)
        await bot.stop()
    late = bot.true_error(t0, 6.0)
    assert late and max(late) < 0.005, f"true error after 6 s: max {max(late) * 1000:.2f} mm"
    run = [c for a, c in bot.cmds if c.reason in ("track", "ramp")]
    # One command per wheel state, not per pose; each for the instant it was made, not a capture.
    assert len(run) > 0.7 * WHEEL_HZ * 10.0, len(run)
    pose_stamps = {p.stamp for p in bot.poses}
    assert not any(c.pose_stamp in pose_stamps for c in run[10:])
    # No chatter: the largest step between consecutive 10 ms commands, once settled. (Without
    # the estimator the same camera swings the wheels between the limits, 20 rad/s a step.)
    step = steady_steps(bot.cmds, t0 + 6.0)
    assert step < 0.5, f"largest steady command step {step:.2f} rad/s"
    running = [s for s in bot.status if s.state == "running" and s.mode == "track"]
    assert running and all(s.estimator == "ekf" for s in running)
    # The service measured the camera's latency from the stamps.
    assert abs(running[-1].pose_latency - LATENCY) < 0.03, running[-1].pose_latency
    assert running[-1].estimator_reinits == 1 and running[-1].poses_rejected == 0


async def test_outliers_are_gated_and_lost_frames_ridden_through(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = CameraBot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await asyncio.sleep(0.5)
        t0 = await start_circle(zenoh_client)
        await asyncio.sleep(4.0)
        t_faults = time.time()
        bot.outlier = True  # one pose 10 cm off
        await asyncio.sleep(0.5)
        bot.lose = 5  # 170 ms without the marker: well under the deadman
        await asyncio.sleep(1.5)
        t_gone = time.time()
        bot.lose = 60  # two seconds without it: the deadman zeroes the wheels
        await asyncio.sleep(3.5)
        t_back = time.time()
        await asyncio.sleep(2.0)
        await bot.stop()
    faults = [c for a, c in bot.cmds if t_faults < a < t_gone]
    assert faults and all(c.reason == "track" for c in faults), {c.reason for c in faults}
    assert steady_steps([(a, c) for a, c in bot.cmds if a < t_gone], t_faults) < 0.5
    after = [s for s in bot.status if s.stamp > t_faults + 0.3]
    assert after[0].poses_rejected == 1 and after[0].estimator_reinits == 1
    gone = [(a, c) for a, c in bot.cmds if t_gone < a < t_back]
    first_zero = next(a for a, c in gone if c.reason == "deadman")
    deadman = 1.0  # the default with the estimator
    assert deadman - 0.05 <= first_zero - t_gone <= deadman + 0.1 + 0.3
    dead = [s for s in bot.status if s.state == "deadman"]
    assert dead and all(s.reason == "marker lost" for s in dead)
    back = [c for a, c in bot.cmds if a > t_back]
    assert back[-1].reason == "track" and bot.status[-1].state == "running"
    late = bot.true_error(t0, t_back + 1.5 - t0)
    assert late and max(late) < 0.01, f"{max(late) * 1000:.1f} mm after the marker came back"


async def test_no_wheel_feedback_is_a_deadman(
    zenoh_router: str, zenoh_client: zenoh.Session, cfg: ControllerConfig
) -> None:
    bot = CameraBot(zenoh_client, *at_circle_start())
    async with service(zenoh_router, zenoh_client, cfg):
        bot.start()
        await asyncio.sleep(0.5)
        await start_circle(zenoh_client)
        await asyncio.sleep(2.0)
        t_cut = time.time()
        bot.send_wheels = False
        await asyncio.sleep(1.5)
        dead = [s for s in bot.status if s.stamp > t_cut and s.state == "deadman"]
        bot.send_wheels = True
        await asyncio.sleep(1.5)
        reply = await ask(zenoh_client, "controller/stop", _empty())
        assert reply.ok
        await bot.stop()
    assert dead and dead[0].reason == "no wheel feedback"
    zeros = [c for a, c in bot.cmds if a > t_cut + 1.0 and a < t_cut + 1.5]
    assert zeros and all(c.right == c.left == 0.0 for c in zeros)
    resumed = [s for s in bot.status if s.stamp > t_cut + 1.6 and s.state == "running"]
    assert resumed, "the run did not resume when the wheel states came back"


def _empty() -> Any:
    from wmr.messages import Empty

    return Empty()

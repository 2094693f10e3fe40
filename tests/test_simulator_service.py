"""The real-time simulator service over real zenoh sessions on loopback.

Most tests run the service in this process (``services.common.node.serve`` as an asyncio task next
to the test, so ``node.rejected`` can be read); the real-time/CPU test runs it as a child
process, as ``wmr up`` does. Every test stops the service before it ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common.client import query
from services.common.node import Node, ZenohSettings, serve
from services.simulator.service import SimulatorConfig, config_from, main, simulator
from wmr import keys
from wmr.disturbances import REALISTIC
from wmr.errors import ConfigError
from wmr.messages import (
    Message,
    PoseMsg,
    ResetPose,
    SetDisturbance,
    SetPayload,
    SimTruth,
    WheelCommandMsg,
    WheelState,
    decode,
    encode,
)
from wmr.model import initial_state
from wmr.types import Pose

ROBOT = "t"


def key(suffix: str) -> str:
    return keys.key(ROBOT, suffix)


class Inbox:
    """Every message on a key with its receive time (``time.time()``), filled from zenoh's thread."""

    def __init__(self, session: zenoh.Session, suffix: str, kind: type[Message]) -> None:
        self.items: list[tuple[float, Any]] = []
        self.sub = session.declare_subscriber(key(suffix), self._on)
        self.kind = kind

    def _on(self, sample: zenoh.Sample) -> None:
        self.items.append((time.time(), decode(self.kind, sample.payload.to_bytes())))

    def since(self, t: float) -> list[tuple[float, Any]]:
        return [(r, m) for r, m in list(self.items) if r >= t]

    async def wait(self, pred: Any = lambda m: True, after: float = 0.0, timeout: float = 3.0) -> tuple[float, Any]:
        """The first message received at or after ``after`` for which ``pred(msg)`` holds."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for r, m in self.since(after):
                if pred(m):
                    return r, m
            await asyncio.sleep(0.005)
        raise AssertionError(f"no matching message on {self.sub.key_expr} within {timeout} s")


@contextlib.asynccontextmanager
async def running(router: str, session: zenoh.Session, **cfg: Any) -> AsyncIterator[Node]:
    """The simulator service in this process until the block ends; yields its Node once it
    is publishing (so its subscriptions and queryables exist)."""
    stop = asyncio.Event()
    nodes: list[Node] = []

    async def body(node: Node) -> None:
        nodes.append(node)
        await simulator(node, SimulatorConfig(**cfg))

    probe = Inbox(session, "sim/truth", SimTruth)
    task = asyncio.create_task(serve("simulator", ROBOT, ZenohSettings(connect=(router,)), body, stop))
    try:
        await probe.wait(timeout=10.0)
        yield nodes[0]
    finally:
        stop.set()
        await asyncio.wait_for(task, 10.0)
        probe.sub.undeclare()


class Driver:
    """Publishes a wheel command at ``hz`` from the test session while running."""

    def __init__(self, session: zenoh.Session, right: float, left: float, hz: float = 50.0) -> None:
        self.pub = session.declare_publisher(key("wheels/cmd"))
        self.right, self.left, self.hz = right, left, hz
        self.task: asyncio.Task[None] | None = None
        self.last_sent = 0.0

    def send(self) -> None:
        self.pub.put(encode(WheelCommandMsg(stamp=time.time(), right=self.right, left=self.left)))
        self.last_sent = time.time()

    async def _loop(self) -> None:
        while True:
            self.send()
            await asyncio.sleep(1.0 / self.hz)

    def start(self) -> Driver:
        self.task = asyncio.create_task(self._loop())
        return self

    async def stop(self) -> float:
        """Stop sending; returns the wall time of the last command sent."""
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
        return self.last_sent


# --- configuration ---------------------------------------------------------------------------


def test_config_layers_file_then_env_then_flags() -> None:
    assert config_from(None, {}, env={}) == SimulatorConfig()
    file = {"pose_hz": 20, "disturbance": "paper", "robot": {"r": 0.05}, "inner_loop": {"crossover_rad_s": 40}}
    cfg = config_from(None, file, env={})
    assert (cfg.pose_hz, cfg.disturbance, cfg.robot.r, cfg.inner_loop.crossover_rad_s) == (20.0, "paper", 0.05, 40)
    env = {"WMR_SIM_POSE_HZ": "25", "WMR_SIM_SEED": "7"}
    assert config_from(None, file, env=env).pose_hz == 25.0
    assert config_from(None, file, env=env).seed == 7
    import argparse

    flags = argparse.Namespace(pose_hz=40.0, cmd_timeout_s=None)
    cfg = config_from(flags, file, env=env)
    assert (cfg.pose_hz, cfg.cmd_timeout_s) == (40.0, 0.25)


@pytest.mark.parametrize(
    ("file", "env", "needle"),
    [
        ({"pose_hz": -1}, {}, "pose_hz"),
        ({"pose_hz": "fast"}, {}, "pose_hz"),
        ({"cmd_timeout_s": -1}, {}, "cmd_timeout_s"),
        ({"pose_noise_m": float("nan")}, {}, "pose_noise_m"),
        ({"seed": 1.5}, {}, "seed"),
        ({"bogus": 1}, {}, "bogus"),
        ({"robot": {"radius": 1}}, {}, "radius"),
        ({"motor": {"R": -1}}, {}, "motor R"),
        ({"inner_loop": {"rate_hz": 300}}, {}, "rate_hz"),
        ({"state_hz": 5000}, {}, "state_hz"),
        ({"controller_service": "a/*"}, {}, "controller_service"),
        ({}, {"WMR_SIM_LOAD_KG": "heavy"}, "WMR_SIM_LOAD_KG"),
        ({}, {"WMR_SIM_DISTURBANCE": "hurricane"}, "hurricane"),
    ],
)
def test_config_errors_name_the_field(file: dict[str, Any], env: dict[str, str], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        config_from(None, file, env=env)


def test_main_reports_config_errors_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--pose-hz", "-3"]) == 2
    assert capsys.readouterr().err.strip() == "wmr simulator: error: pose_hz must be zero or positive, got -3.0"
    cfg_file = tmp_path / "sim.toml"
    cfg_file.write_text('disturbance = "nope"\n')
    assert main(["--config", str(cfg_file)]) == 2
    assert "'nope'" in capsys.readouterr().err


def test_help_lists_every_flag_with_its_default() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cli", "simulator", "--help"], capture_output=True, text=True, timeout=30
    ).stdout
    for flag in ("--pose-hz", "--pose-latency", "--cmd-timeout", "--disturbance", "--load-kg", "--x0", "--seed"):
        assert flag in out
    assert "default 0.25" in out and "default 30" in out and "--connect" in out and "--config" in out


# --- the live service ------------------------------------------------------------------------


@pytest.mark.parametrize("latency", [0.0, 0.1])
async def test_poses_at_camera_rate_stamped_at_capture(zenoh_router: str, zenoh_client: Any, latency: float) -> None:
    poses = Inbox(zenoh_client, "pose", PoseMsg)
    async with running(zenoh_router, zenoh_client, pose_latency_s=latency, pose_noise_m=0.005, seed=3):
        await poses.wait(timeout=3.0)
        t0 = time.time()
        window = 2.0 if latency else 1.0
        await asyncio.sleep(window)
        got = [(r, m) for r, m in poses.since(t0) if r < t0 + window]
    rate = len(got) / window
    assert 24.0 <= rate <= 36.0, rate
    delays = [r - m.stamp for r, m in got]
    assert min(delays) >= latency, min(delays)
    assert statistics.median(delays) < latency + 0.03, statistics.median(delays)
    seqs = [m.seq for _, m in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    gaps = [b.stamp - a.stamp for (_, a), (_, b) in itertools.pairwise(got)]
    assert all(abs(g - 1 / 30) < 0.002 for g in gaps), gaps  # capture instants on the physics grid
    assert {m.source for _, m in got} == {"sim-camera"}
    # at rest at the default start: the noise is what varies
    assert 0.003 < statistics.pstdev(m.x for _, m in got) < 0.008
    assert abs(statistics.fmean(m.y for _, m in got) + 0.1) < 0.004
    assert all(abs(m.theta - math.pi / 2) < 1e-9 for _, m in got)


async def test_constant_command_drives_straight(zenoh_router: str, zenoh_client: Any) -> None:
    truth = Inbox(zenoh_client, "sim/truth", SimTruth)
    state = Inbox(zenoh_client, "wheels/state", WheelState)
    async with running(zenoh_router, zenoh_client):
        drive = Driver(zenoh_client, 2.0, 2.0).start()
        t_start = time.time()
        await asyncio.sleep(1.2)
        settled = [m for _, m in truth.since(t_start + 0.4)]
        st = (await state.wait(after=time.time() - 0.001))[1]
        # clamp to the wheel-speed limit (10 rad/s)
        drive.right, drive.left = 50.0, -50.0
        drive.send()
        clamped = (await state.wait(lambda m: m.setpoint_right != 2.0, after=time.time()))[1]
        await drive.stop()
    a, b = settled[0], settled[-1]
    speed = math.hypot(b.x - a.x, b.y - a.y) / (b.t_sim - a.t_sim)
    assert abs(speed - 0.12) < 0.002, speed  # r * 2 rad/s
    assert b.y > a.y and abs(b.x - 0.9) < 1e-6  # along +y, the start heading
    assert all(abs(m.theta - math.pi / 2) < 1e-6 for m in settled)
    assert abs(st.right - 2.0) < 0.01 and abs(st.left - 2.0) < 0.01, st
    assert (st.setpoint_right, st.setpoint_left, st.command_source) == (2.0, 2.0, "command")
    assert st.angle_right > 1.0 and st.voltage_right > 0.0
    assert (clamped.setpoint_right, clamped.setpoint_left) == (10.0, -10.0)


async def test_command_timeout_zeroes_set_points(zenoh_router: str, zenoh_client: Any) -> None:
    state = Inbox(zenoh_client, "wheels/state", WheelState)
    async with running(zenoh_router, zenoh_client, cmd_timeout_s=0.25):
        first = (await state.wait())[1]
        assert first.command_source == "none" and first.setpoint_right == 0.0
        drive = Driver(zenoh_client, 1.5, 1.0).start()
        await asyncio.sleep(0.5)
        t_last = await drive.stop()
        r_zero, zero = await state.wait(lambda m: m.command_source == "timeout", after=t_last, timeout=1.0)
        before = [m for r, m in state.since(t_last + 0.02) if r < t_last + 0.23]
        drive.send()  # a fresh command resumes
        _, resumed = await state.wait(lambda m: m.command_source == "command", after=time.time())
    assert r_zero - t_last <= 0.25 + 0.05, r_zero - t_last
    assert (zero.setpoint_right, zero.setpoint_left) == (0.0, 0.0)
    assert before and all(m.command_source == "command" and m.setpoint_right == 1.5 for m in before)
    assert (resumed.setpoint_right, resumed.setpoint_left) == (1.5, 1.0)


async def test_controller_liveliness_loss_zeroes_set_points(zenoh_router: str, zenoh_client: Any) -> None:
    state = Inbox(zenoh_client, "wheels/state", WheelState)
    async with running(zenoh_router, zenoh_client, cmd_timeout_s=5.0):
        token = zenoh_client.liveliness().declare_token(keys.alive_key(ROBOT, "controller"))
        await asyncio.sleep(0.1)
        drive = Driver(zenoh_client, 2.0, 2.0).start()
        await state.wait(lambda m: m.setpoint_right == 2.0)
        await drive.stop()
        t_gone = time.time()
        token.undeclare()
        r_zero, zero = await state.wait(lambda m: m.setpoint_right == 0.0, after=t_gone, timeout=1.0)
    assert r_zero - t_gone < 0.1, r_zero - t_gone  # long before the 5 s command timeout
    assert (zero.setpoint_left, zero.command_source) == (0.0, "timeout")


async def test_reset_payload_and_disturbance_commands(zenoh_router: str, zenoh_client: Any) -> None:
    truth = Inbox(zenoh_client, "sim/truth", SimTruth)
    state = Inbox(zenoh_client, "wheels/state", WheelState)
    async with running(zenoh_router, zenoh_client):
        drive = Driver(zenoh_client, 3.0, 2.0).start()
        await asyncio.sleep(0.3)
        await drive.stop()

        reply = await query(zenoh_client, key("sim/reset"), ResetPose(x=1.0, y=2.0, theta=0.5))
        assert reply.ok, reply
        t_reply = time.time()
        await asyncio.sleep(0.2)
        after = [m for _, m in truth.since(t_reply)]
        assert after and after[0].t_sim < 0.05
        assert all((m.x, m.y, m.theta, m.right, m.left) == (1.0, 2.0, 0.5, 0.0, 0.0) for m in after)
        st = (await state.wait(after=t_reply))[1]
        assert (st.setpoint_right, st.right, st.angle_right, st.command_source) == (0.0, 0.0, 0.0, "none")

        reply = await query(zenoh_client, key("sim/payload"), SetPayload(mass_kg=3.0))
        assert reply.ok and reply.detail["payload_kg"] == 3.0, reply
        await truth.wait(lambda m: m.payload_kg == 3.0, after=time.time())

        reply = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(name="paper-literal"))
        assert reply.ok, reply
        await truth.wait(lambda m: m.disturbance == "paper-literal" and m.eta_dot != 0.0, after=time.time())

        # a profile as data (the shape DisturbanceProfile.to_dict makes), with a payload change
        data = {**REALISTIC.to_dict(), "name": "gusty", "payload_changes": [{"t": 0.2, "add_kg": 2.0}]}
        reply = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(profile=data))
        assert reply.ok, reply
        assert (await query(zenoh_client, key("sim/reset"), ResetPose(x=0.0, y=0.0, theta=0.0))).ok
        _, m = await truth.wait(lambda m: m.t_sim >= 0.3, after=time.time())
        assert (m.disturbance, m.payload_kg) == ("gusty", 5.0)

        bad = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(name="hurricane"))
        assert not bad.ok and "hurricane" in bad.error
        bad = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(profile={"tau_d_rght": 1.0}))
        assert not bad.ok and "tau_d_rght" in bad.error
        _, m = await truth.wait(after=time.time())
        assert m.disturbance == "gusty"  # unchanged by the refused commands


async def test_bad_input_is_counted_and_survived(
    zenoh_router: str, zenoh_client: Any, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING)
    truth = Inbox(zenoh_client, "sim/truth", SimTruth)
    junk = [
        b"",
        b"garbage",
        b"{",
        b"[]",
        b"\xff\xfe\x00",
        b'{"stamp": "now"}',
        b'{"stamp": -1}',
        b'{"right": 1.0}',
        b'{"stamp": 1, "bogus": 1}',
        b'{"stamp": 1, "right": NaN}',
        b'{"stamp": 1, "right": 1e999}',
        b'{"stamp": 1, "left": Infinity}',
        b'{"stamp": 1, "right": [1]}',
        b'{"x": 1, "y": 2, "theta": 3}',
        b"null",
        b"42",
    ]
    async with running(zenoh_router, zenoh_client) as node:
        pub = zenoh_client.declare_publisher(key("wheels/cmd"), congestion_control=zenoh.CongestionControl.BLOCK)
        for i in range(2000):
            pub.put(junk[i % len(junk)])
        bad_queries = {
            "sim/reset": [b"x", b'{"x": "far"}', b'{"x": 1e999}', b'{"z": 1}', b"[1, 2]"],
            "sim/payload": [b"{}", b'{"mass_kg": -1}', b'{"mass_kg": 1e999}', b'{"mass_kg": NaN}', b"\x00"],
            "sim/disturbance": [b'{"name": 3}', b'{"profile": []}', b'{"profile": {"lateral_slip": {"sines": 5}}}'],
        }
        for suffix, payloads in bad_queries.items():
            for p in payloads:
                reply = await asyncio.to_thread(lambda s=suffix, p=p: next(iter(zenoh_client.get(key(s), payload=p))))
                assert reply.ok is not None
                answer = reply.ok.payload.to_bytes()
                assert b'"ok":false' in answer, (suffix, p, answer)
        end = time.monotonic() + 5.0
        while node.rejected[key("wheels/cmd")] < 2000 and time.monotonic() < end:
            await asyncio.sleep(0.02)
        assert node.rejected[key("wheels/cmd")] == 2000
        assert node.rejected[key("sim/reset")] == 5
        assert node.rejected[key("sim/payload")] == 5
        assert node.rejected[key("sim/disturbance")] == 2  # the third is valid JSON with a bad profile
        t = time.time()
        await asyncio.sleep(0.3)
        recent = truth.since(t)
    assert len(recent) >= 20  # still publishing at ~100 Hz
    assert all(m.right == 0.0 for _, m in recent)  # no junk got through as a command
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads CPU time from /proc")
async def test_real_time_and_cpu_as_a_process(zenoh_router: str, zenoh_client: Any, tmp_path: Path) -> None:
    """``python -m services.simulator`` as a child: simulated time keeps pace with the wall clock
    while driven at 100 Hz, the process stays well under 30 % of a core, SIGTERM stops it cleanly."""
    truth = Inbox(zenoh_client, "sim/truth", SimTruth)
    log_path = tmp_path / "simulator.log"
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.simulator", "--robot", ROBOT, "--connect", zenoh_router],
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    try:
        await truth.wait(timeout=15.0)
        drive = Driver(zenoh_client, 2.0, 1.8, hz=100.0).start()
        await asyncio.sleep(0.5)
        r0, m0 = truth.items[-1]
        cpu0 = _cpu_seconds(proc.pid)
        await asyncio.sleep(3.0)
        r1, m1 = truth.items[-1]
        cpu1 = _cpu_seconds(proc.pid)
        await drive.stop()
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.to_thread(proc.wait, 10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    ratio = (m1.t_sim - m0.t_sim) / (r1 - r0)
    assert abs(ratio - 1.0) < 0.02, ratio
    cpu = (cpu1 - cpu0) / (r1 - r0)
    print(f"simulator process CPU: {100 * cpu:.1f} % of one core")
    assert cpu < 0.30, cpu
    assert rc == 0, log_path.read_text()
    text = log_path.read_text()
    assert "Traceback" not in text and "simulator stopped" in text


async def test_a_diverging_disturbance_is_refused_and_the_strongest_allowed_one_keeps_the_plant_finite(
    zenoh_router: str, zenoh_client: Any, caplog: pytest.LogCaptureFixture
) -> None:
    truth = Inbox(zenoh_client, "sim/truth", SimTruth)
    async with running(zenoh_router, zenoh_client) as node:
        crazy = {"lateral_slip": {"sines": [{"amplitude": 1e300, "omega": 1e10}]}}
        reply = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(name="crazy", profile=crazy))
        assert not reply.ok and "lateral_slip.sines[0].amplitude must be within -0.5 .. 0.5 m/s" in reply.error, reply
        reply = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(profile={"tau_d_right": 1e300}))
        assert not reply.ok and "tau_d_right must be within -20 .. 20 N m" in reply.error, reply
        reply = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(profile={"slip_ratio_left": True}))
        assert not reply.ok and "must be a number" in reply.error, reply
        # the strongest profile the bounds allow, at full speed: the plant stays finite
        strongest = {
            "tau_d_right": {"sines": [{"amplitude": 20.0, "omega": 10.0}]},
            "tau_d_left": -20.0,
            "slip_ratio_right": {"sines": [{"amplitude": 0.5, "omega": 10.0}]},
            "slip_ratio_left": {"offset": -0.25, "steps": [{"t": 0.0, "value": -0.25}]},
            "lateral_slip": {"sines": [{"amplitude": 0.5, "omega": 10.0, "phase": 1.0}]},
            "lateral_slip_ratio": {"offset": 0.25, "sines": [{"amplitude": 0.25, "omega": 10.0}]},
            "payload_changes": [{"t": 0.0, "add_kg": 50.0}],
        }
        drive = Driver(zenoh_client, 10.0, -10.0).start()
        reply = await query(zenoh_client, key("sim/disturbance"), SetDisturbance(name="strongest", profile=strongest))
        assert reply.ok, reply
        t = time.time()
        await asyncio.sleep(0.5)
        await drive.stop()
        recent = [m for _, m in truth.since(t)]
        sim_node = node
    assert not sim_node.unsent, sim_node.unsent
    assert len(recent) >= 30  # the service lives on ...
    assert all(math.isfinite(m.x) and math.isfinite(m.right) for m in recent)  # ... with a finite plant
    assert max(m.payload_kg for m in recent) == 50.0  # 50 kg added to the 0 kg: within 0 .. 50 kg
    assert not [r for r in caplog.records if "diverged" in r.message]
    assert not sim_node.unsent, sim_node.unsent  # nothing it made was out of range


def test_plant_diverged_is_logged_at_most_once_a_second(caplog: pytest.LogCaptureFixture) -> None:
    from services.simulator.plant import WallClockPlant
    from wmr.disturbances import BUILTIN_PROFILES

    sim = WallClockPlant.__new__(WallClockPlant)  # only what _diverged touches
    sim.diverged, sim._diverged_logged = 0, -math.inf
    sim.profile = BUILTIN_PROFILES["none"]
    sim.state = initial_state(Pose(0.0, 0.0, 0.0))
    sim.on_diverged = lambda: None
    caplog.set_level(logging.ERROR)
    t0 = time.monotonic()
    for _ in range(5000):
        sim._diverged(sim.state, 0)
    elapsed = time.monotonic() - t0
    lines = [r for r in caplog.records if "diverged" in r.message]
    assert sim.diverged == 5000
    assert 1 <= len(lines) <= 1 + int(elapsed)


async def test_reset_and_payload_are_held_to_the_arena_and_50_kg(zenoh_router: str, zenoh_client: Any) -> None:
    async with running(zenoh_router, zenoh_client):
        for payload, needle in (
            (b'{"x": 1e308}', "ResetPose.x: Expected `float` <= 10.0"),
            (b'{"x": 10.000000000000002}', "(range -10 .. 10 m)"),
            (b'{"y": -11}', "ResetPose.y"),
            (b'{"theta": true}', "ResetPose.theta: Expected `float`, got `bool`"),
        ):
            reply = await asyncio.to_thread(lambda p=payload: next(iter(zenoh_client.get(key("sim/reset"), payload=p))))
            text = reply.ok.payload.to_bytes().decode()
            assert '"ok":false' in text and needle in text, (payload, text)
        reply = await query(zenoh_client, key("sim/reset"), ResetPose(x=10.0, y=-10.0, theta=7.0))
        assert reply.ok and reply.detail["theta"] == pytest.approx(7.0 - 2 * math.pi), reply  # wrapped
        for payload, needle in (
            (b'{"mass_kg": 1e308}', "(range 0 .. 50 kg)"),
            (b'{"mass_kg": 50.000000000000007}', "<= 50.0"),
        ):
            reply = await asyncio.to_thread(
                lambda p=payload: next(iter(zenoh_client.get(key("sim/payload"), payload=p)))
            )
            text = reply.ok.payload.to_bytes().decode()
            assert '"ok":false' in text and needle in text, (payload, text)
        assert (await query(zenoh_client, key("sim/payload"), SetPayload(mass_kg=50.0))).ok


async def test_skips_ahead_after_a_stall(
    zenoh_router: str, zenoh_client: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A stall longer than 0.5 s (suspended machine) is skipped, not simulated in a burst."""
    caplog.set_level(logging.WARNING)
    truth = Inbox(zenoh_client, "sim/truth", SimTruth)
    async with running(zenoh_router, zenoh_client):
        await asyncio.sleep(0.2)
        r0, m0 = truth.items[-1]
        time.sleep(0.8)  # blocks the event loop, and so the service, like a suspend would
        t = time.time()
        await asyncio.sleep(0.5)
        r1, m1 = truth.items[-1]
        burst = [m for r, m in truth.since(t) if r < t + 0.1]
    assert any("behind the wall clock" in r.message for r in caplog.records)
    assert abs((m1.t_sim - m0.t_sim) - (r1 - r0 - 0.8)) < 0.05, (m1.t_sim - m0.t_sim, r1 - r0)
    assert len(burst) <= 15  # ~10 per 0.1 s, not the 80 states the stall would have held

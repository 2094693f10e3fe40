"""``wmr simulator``: the simulated robot as a real-time zenoh service.

The parts, each in its own module, without zenoh:

* :mod:`~services.simulator.plant`: ``wmr.model.advance`` locked to the wall clock (slip
  kinematics, wheel dynamics, motors and the wheel-speed PI), the disturbance and the payload;
* :mod:`~services.simulator.camera`: the ceiling camera, the true pose of M at the capture
  instant plus Gaussian noise, delivered ``pose_latency_s`` later, stamped at capture;
* :mod:`~services.simulator.failsafe`: the wheel set-points from ``wheels/cmd`` (without
  ``--serial``), clamped to the robot's ``wheel_speed_limit`` and zeroed when no valid command
  came for ``cmd_timeout_s`` or the controller's liveliness token disappears;
* :mod:`~services.simulator.mcu_host`: with ``--serial``, the emulated wheel MCU (or the
  firmware in simavr) that drives the wheels instead, on a pty or TCP for ``wmr motor-bridge``;
* :mod:`~services.simulator.config`: :class:`SimulatorConfig` and its settings.

This module is the shell around them: one asyncio task wakes every ~2 ms (:data:`TICK_S`) and
brings the plant up to the wall clock, stopping at every physics step where a camera frame,
a ``wheels/state`` + ``sim/truth`` sample (``state_hz``) or a PID period of the MCU is due. It
answers ``sim/reset``, ``sim/payload``, ``sim/disturbance`` and ``sim/unplug``. The simulated
time ``t_sim`` restarts at 0 on ``sim/reset``.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

from services.common.node import Node, add_zenoh_args, run_service, zenoh_settings_from_args
from services.common.settings import load_file
from services.simulator.camera import CameraModel
from services.simulator.config import SETTINGS, SimulatorConfig, config_from
from services.simulator.failsafe import CommandFailsafe
from services.simulator.mcu_host import McuHost
from services.simulator.plant import WallClockPlant, finite
from wmr import keys
from wmr.disturbances import BUILTIN_PROFILES, DisturbanceProfile, profile_from_dict
from wmr.errors import ConfigError
from wmr.messages import (
    ARENA_M,
    PAYLOAD_MAX_KG,
    CommandReply,
    ResetPose,
    SetDisturbance,
    SetPayload,
    SimTruth,
    UnplugSerial,
    WheelCommandMsg,
    WheelState,
)
from wmr.model import slip_at
from wmr.types import Pose

log = logging.getLogger("wmr.simulator")

TICK_S = 0.002  #: how often the loop wakes up, s
STATS_EVERY_S = 60.0  #: how often the loop logs its CPU use and timing

__all__ = ["SETTINGS", "Simulator", "SimulatorConfig", "build_parser", "config_from", "main", "simulator"]


def _guarded(fn: Callable[[Any, Any], CommandReply]) -> Callable[[Any, Any], CommandReply]:
    """A queryable handler that answers ok=false instead of raising (ConfigError passes through
    to Node, which replies with its message)."""

    @functools.wraps(fn)
    def wrapper(self: Any, req: Any) -> CommandReply:
        try:
            return fn(self, req)
        except ConfigError:
            raise
        except Exception as exc:
            log.exception("%s failed", fn.__name__)
            return CommandReply(ok=False, error=f"{type(exc).__name__}: {exc}")

    return wrapper


class Simulator:
    """The plant, camera, failsafe and MCU on a zenoh node. Every method runs on the event loop,
    so nothing races."""

    def __init__(self, node: Node, cfg: SimulatorConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.plant = WallClockPlant(cfg)
        self.failsafe = CommandFailsafe(cfg.robot.wheel_speed_limit, cfg.cmd_timeout_s)
        self.plant.on_diverged = lambda: self.failsafe.zero("timeout")
        self.camera = CameraModel(cfg, node.publisher("pose"))
        self.state_seq = 0
        self.state_k = 0  #: wheels/state samples since the last restart
        self.next_state_step = 0
        # counters for the log
        self.ticks = 0
        self.max_tick_gap = 0.0
        self.last_tick = time.monotonic()
        self._stats_at = (time.monotonic(), time.process_time())
        self.key_cmd = node.key("wheels/cmd")
        self.put_state = None if cfg.serial else node.publisher("wheels/state")
        self.put_truth = node.publisher("sim/truth")
        self.mcu = McuHost(cfg, self.plant) if cfg.serial else None
        self.restart(Pose(cfg.x0, cfg.y0, cfg.theta0))

    @property
    def profile(self) -> DisturbanceProfile:
        return self.plant.profile

    def restart(self, pose: Pose) -> None:
        """The robot at rest at ``pose``, integrators cleared, simulated time 0 from now."""
        old = self.plant.restart(pose)
        if self.mcu is not None:
            self.mcu.restart(old)
        self.camera.restart()
        self.state_k = self.next_state_step = 0

    # --- the loop ---

    def tick(self) -> None:
        """Bring the plant up to the wall clock, then publish whatever is due."""
        now = time.monotonic()
        epoch = time.time()
        plant, camera, mcu, fs = self.plant, self.camera, self.mcu, self.failsafe
        self.ticks += 1
        self.max_tick_gap = max(self.max_tick_gap, now - self.last_tick)
        self.last_tick = now
        if mcu is None:
            fs.check(now)
        else:
            # Host bytes first, at the MCU's present: after a stall they count as having come
            # in time (as they would have on the real board), not after the catch-up.
            mcu.receive()
        target = plant.target(now)
        plant.update_payload()
        while True:
            step = plant.step
            while step >= camera.next_step:
                camera.capture(plant.state, plant.stamp(step, now, epoch), plant.capture_time(step))
            if step >= self.next_state_step:
                self._publish_state(now, epoch)
            if mcu is not None and step >= mcu.next_step:
                mcu.step(step)
            if step >= target:
                break
            end = min(target, camera.next_step, self.next_state_step, plant.grid_end)
            if mcu is not None:
                end = min(end, mcu.next_step)
            plant.advance(end, fs.sp_r, fs.sp_l)
        camera.release(now)
        if mcu is not None:
            mcu.flush()
        if now - self._stats_at[0] >= STATS_EVERY_S:
            self._log_stats(now)

    def _publish_state(self, now: float, epoch: float) -> None:
        plant = self.plant
        s = plant.state
        stamp = plant.stamp(s.step, now, epoch)
        t = plant.t_sim
        self.state_seq += 1
        self.state_k += 1
        self.next_state_step = round(self.state_k * plant.hz / self.cfg.state_hz)
        if self.put_state is not None:
            fs = self.failsafe
            self.put_state(
                WheelState(
                    stamp=stamp, seq=self.state_seq, right=s.w_r, left=s.w_l, angle_right=s.phi_r,
                    angle_left=s.phi_l, setpoint_right=fs.sp_r, setpoint_left=fs.sp_l, voltage_right=s.u_r,
                    voltage_left=s.u_l, command_source=fs.source,
                )
            )  # fmt: skip
        slip = slip_at(plant.profile, t, s.w_r, s.w_l, plant.consts.r)
        self.put_truth(
            SimTruth(
                stamp=stamp, t_sim=t, x=s.x, y=s.y, theta=s.theta, right=s.w_r, left=s.w_l,
                gamma_dot_right=slip.gd_r, gamma_dot_left=slip.gd_l, eta_dot=slip.eta_dot,
                payload_kg=plant.total_payload, disturbance=plant.profile.name,
            )
        )  # fmt: skip

    def _log_stats(self, now: float) -> None:
        wall0, cpu0 = self._stats_at
        cpu = time.process_time()
        log.info(
            "t_sim %.1f s; cpu %.1f %% of one core; %d ticks, longest gap %.1f ms; rejected %d; skipped %.1f s",
            self.plant.t_sim,
            100.0 * (cpu - cpu0) / max(now - wall0, 1e-9),
            self.ticks,
            1000.0 * self.max_tick_gap,
            sum(self.node.rejected.values()),
            self.plant.skipped_s,
        )
        self._stats_at = (now, cpu)
        self.ticks = 0
        self.max_tick_gap = 0.0

    # --- inputs ---

    def on_command(self, cmd: WheelCommandMsg) -> None:
        if not finite(cmd.right, cmd.left):
            self.node.reject(self.key_cmd, f"non-finite set-point ({cmd.right}, {cmd.left})")
            return
        self.tick()  # the old set-points up to now, the new ones from now on
        self.failsafe.command(cmd.right, cmd.left, cmd.reason, time.monotonic())

    def on_liveliness(self, key: str, alive: bool) -> None:
        if alive:
            log.info("%s is alive", key)
            return
        self.tick()
        log.warning("%s disappeared: set-points to zero until a fresh command", key)
        self.failsafe.controller_lost()

    def on_serial(self) -> None:
        """Bytes from the host: handled at the MCU's present (the plant brought up to now first)."""
        self.tick()  # reads the port first, then brings the plant up to now

    @_guarded
    def on_reset(self, req: ResetPose) -> CommandReply:
        # ResetPose's schema holds x, y within the arena (wmr.messages.ARENA_M) and theta finite.
        if not finite(req.x, req.y, req.theta) or max(abs(req.x), abs(req.y)) > ARENA_M:
            return CommandReply(
                ok=False,
                error=f"reset pose must be within the arena, abs(x), abs(y) <= {ARENA_M:g} m, "
                f"got ({req.x}, {req.y}, {req.theta})",
            )
        theta = math.remainder(req.theta, 2.0 * math.pi)  # wrapped to [-pi, pi]
        self.tick()
        self.failsafe.zero("none")
        self.restart(Pose(req.x, req.y, theta))
        log.info("reset to (%.3f, %.3f, %.3f); simulated time restarts", req.x, req.y, theta)
        self.tick()
        return CommandReply(ok=True, detail={"x": req.x, "y": req.y, "theta": theta, "t_sim": 0.0})

    @_guarded
    def on_payload(self, req: SetPayload) -> CommandReply:
        if not (math.isfinite(req.mass_kg) and 0.0 <= req.mass_kg <= PAYLOAD_MAX_KG):  # the schema's bound too
            return CommandReply(
                ok=False, error=f"payload mass_kg must be within 0 .. {PAYLOAD_MAX_KG:g} kg, got {req.mass_kg}"
            )
        self.tick()
        self.plant.set_payload(req.mass_kg)
        log.info("payload %.3f kg (carried now: %.3f kg)", req.mass_kg, self.plant.total_payload)
        return CommandReply(ok=True, detail={"payload_kg": self.plant.total_payload, "t_sim": self.plant.t_sim})

    @_guarded
    def on_disturbance(self, req: SetDisturbance) -> CommandReply:
        if req.profile is not None:
            data = dict(req.profile)
            if req.name and "name" not in data:
                data["name"] = req.name
            profile = profile_from_dict(data, source="disturbance profile")
        elif req.name in BUILTIN_PROFILES:
            profile = BUILTIN_PROFILES[req.name]
        elif not req.name:
            return CommandReply(ok=False, error="give a disturbance name or a profile")
        else:
            return CommandReply(
                ok=False,
                error=f"unknown disturbance {req.name!r}: use one of {sorted(BUILTIN_PROFILES)}, "
                "or send the profile itself as data",
            )
        self.tick()
        if not self.plant.set_profile(profile):
            return CommandReply(ok=False, error=f"disturbance {profile.name!r} gives non-finite values or rates")
        log.info("disturbance %r from t_sim = %.3f s", profile.name, self.plant.t_sim)
        return CommandReply(ok=True, detail={"disturbance": profile.name, "t_sim": self.plant.t_sim})

    async def on_unplug(self, req: UnplugSerial) -> CommandReply:
        if self.mcu is None:
            return CommandReply(ok=False, error="the simulator runs without --serial: no serial port to unplug")
        return await self.mcu.unplug(req.seconds, self.on_serial)

    # --- wiring ---

    def declare(self) -> None:
        """Take commands, answer queries and watch the controller (outputs exist from __init__)."""
        n = self.node
        if self.mcu is None:
            n.subscribe("wheels/cmd", WheelCommandMsg, self.on_command)
        n.queryable("sim/reset", ResetPose, self.on_reset)
        n.queryable("sim/payload", SetPayload, self.on_payload)
        n.queryable("sim/disturbance", SetDisturbance, self.on_disturbance)
        n.queryable("sim/unplug", UnplugSerial, self.on_unplug)
        n.refuse_unknown("sim")
        if self.mcu is None:
            n.watch_liveliness(keys.alive_key(n.robot, self.cfg.controller_service), self.on_liveliness)

    async def run(self) -> None:
        """Tick every TICK_S until cancelled (simulated time starts at 0 here)."""
        self.restart(Pose(self.cfg.x0, self.cfg.y0, self.cfg.theta0))
        next_wake = time.monotonic()
        if self.mcu is not None:
            self.mcu.watch(True, self.on_serial)
        try:
            while True:
                self.tick()
                next_wake += TICK_S
                delay = next_wake - time.monotonic()
                if delay < 0.0:  # late: do not try to make up wake-ups
                    next_wake = time.monotonic()
                    delay = 0.0
                await asyncio.sleep(delay)
        finally:
            if self.mcu is not None:
                self.mcu.close()


async def simulator(node: Node, cfg: SimulatorConfig) -> None:
    """Run the simulated robot on ``node`` until cancelled."""
    sim = Simulator(node, cfg)
    sim.declare()
    log.info(
        "simulating robot %r: physics %g Hz, pose %g Hz (noise %g m / %g rad, latency %g s), "
        "state %g Hz, disturbance %r, load %g kg, start (%g, %g, %g)%s",
        node.robot, cfg.physics_hz, cfg.pose_hz, cfg.pose_noise_m, cfg.pose_noise_rad, cfg.pose_latency_s,
        cfg.state_hz, sim.profile.name, cfg.load_kg, cfg.x0, cfg.y0, cfg.theta0,
        f", wheels through the {cfg.mcu} MCU" if cfg.serial else "",
    )  # fmt: skip
    await sim.run()


# --- command line ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr simulator",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "The simulated robot in real time: plant, motors and inner loop from wmr.model, a camera\n"
            "publishing the pose, wheel commands taken on wheels/cmd (or, with --serial, an emulated\n"
            "wheel MCU for wmr motor-bridge).\n"
            "Settings come from --config FILE, then WMR_SIM_<FIELD> env variables, then the flags."
        ),
        epilog=(
            keys.epilog("simulator")
            + "  (wheels/cmd and wheels/state not with --serial; pose only with --pose-hz > 0; set-points to\n"
            "  zero when the controller's alive token goes)\n"
            "\n"
            "examples:\n"
            "  wmr simulator --connect tcp/127.0.0.1:7447 --disturbance realistic --pose-noise-m 0.002\n"
            "  wmr simulator --serial --pty-link /tmp/wmr-mcu   # then: wmr motor-bridge --port /tmp/wmr-mcu\n"
        ),
    )
    add_zenoh_args(p)
    SETTINGS.add_to(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """``wmr simulator``: parse, build the config, run until SIGINT/SIGTERM."""
    a = build_parser().parse_args(argv)
    try:
        if a.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
            raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
        cfg = config_from(a, load_file(a.config or os.environ.get(SETTINGS.config_env) or None))
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr simulator: error: {exc}", file=sys.stderr)
        return 2

    async def body(node: Node) -> None:
        await simulator(node, cfg)

    return run_service("simulator", a.robot, settings, body, a.log_level)

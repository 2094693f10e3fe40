"""``wmr motor-bridge``: wheel commands from zenoh to the wheel microcontroller over a serial
link, and the wheels' state back (protocol: ``docs/serial-protocol.md``).

The parts, each in its own module:

* :mod:`~services.motor_bridge.commands`: the command path (``wheels/cmd`` in): limits, the rate
  bound, the keep-alive, the timeout and the e-stop;
* :mod:`~services.motor_bridge.link_health`: the link's counts and round trip, the checks of the
  MCU's feedback, and ``bridge/health``;
* :mod:`~services.motor_bridge.link`: the host end of the serial link (pyserial, handshake);
* :mod:`~services.motor_bridge.config`: :class:`BridgeConfig` and its settings.

This module is the shell around them: it connects (and reconnects), runs the serial reader
thread, publishes every possible FEEDBACK frame (100 Hz) as ``wheels/state``, pings the MCU
(5 Hz) and publishes ``bridge/health`` at 2 Hz and on every link change. A missing port, a board
that does not answer, a wrong baud rate and another protocol version each give one clear error
(log and health); the bridge keeps retrying every ``--retry-s`` s, so a board that is unplugged
and plugged in again (or re-flashed) is taken back within about a second. ``--probe`` connects
once, prints the device and exits (status 2 with the error if it cannot).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import os
import sys
import threading
import time

from services.common.node import Node, add_zenoh_args, run_service, zenoh_settings_from_args
from services.common.settings import load_file
from wmr import keys
from wmr import protocol as p
from wmr.errors import ConfigError
from wmr.mcu import McuConfig
from wmr.messages import WheelCommandMsg, WheelState
from wmr.sensing import ClockMap

from .commands import CommandPath
from .config import SETTINGS, BridgeConfig, config_from
from .link import DeviceInfo, LinkError, LinkLost, SerialLink, VersionMismatch
from .link_health import LinkHealth

log = logging.getLogger("wmr.motor_bridge")

PING_HZ = 5.0
HEALTH_HZ = 2.0
SILENCE_S = 0.5  #: no frame from the MCU for this long while connected: the link is lost

__all__ = ["SETTINGS", "Bridge", "BridgeConfig", "build_parser", "config_from", "main", "motor_bridge", "probe"]


class Bridge:
    """The link, its state and the zenoh side. Everything runs on the event loop except the
    serial reader thread, which only hands frames over."""

    def __init__(self, node: Node, cfg: BridgeConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.link: SerialLink | None = None
        self.info: DeviceInfo | None = None
        self.clock_map = ClockMap()  #: the MCU's feedback times on this host's clock
        self.state = "connecting"
        self.error = ""
        self.cmd = CommandPath(self._send, node.loop, cfg.wheel_speed_limit, cfg.cmd_timeout_s, cfg.max_command_hz)
        self.stats = LinkHealth(cfg.port, cfg.feedback_speed_max, cfg.supply_v)
        self.last_rx = time.monotonic()
        self.state_seq = 0
        self.lost = asyncio.Event()
        self.put_state = node.publisher("wheels/state")
        self.put_health = node.publisher("bridge/health")
        self.key_cmd = node.key("wheels/cmd")

    # --- zenoh side ---

    def declare(self) -> None:
        self.node.subscribe("wheels/cmd", WheelCommandMsg, self.on_command)
        self.node.watch_liveliness(keys.alive_key(self.node.robot, self.cfg.controller_service), self.on_liveliness)

    def on_command(self, cmd: WheelCommandMsg) -> None:
        if not (math.isfinite(cmd.right) and math.isfinite(cmd.left)):
            self.node.reject(self.key_cmd, f"non-finite set-point ({cmd.right}, {cmd.left})")
            return
        self.cmd.command(cmd.right, cmd.left, cmd.reason)

    def on_liveliness(self, key: str, alive: bool) -> None:
        if not alive:
            log.warning("%s disappeared: zero command until a fresh one", key)
        self.cmd.controller_seen(alive)

    def publish_health(self) -> None:
        self.put_health(self.stats.health(self.state, self.error, self.link, self.info, self.cmd.source,
                                          self.cmd.coalesced))  # fmt: skip

    # --- serial side ---

    def _send(self, msg: p.Msg) -> None:
        link = self.link
        if link is None or self.state != "connected":
            return
        try:
            link.send(msg)
        except LinkLost as exc:
            self._lost(str(exc))

    def _lost(self, why: str) -> None:
        if self.state == "connected":
            log.warning("link lost: %s", why)
            self.error = why
            self.lost.set()

    def on_frames(self, frames: list[p.Frame], link: SerialLink) -> None:
        if link is not self.link:
            return
        self.last_rx = time.monotonic()
        for f in frames:
            m = f.msg
            if isinstance(m, p.Feedback):
                self._publish_state(m)
            elif isinstance(m, p.Pong):
                self.stats.pong(m)
            elif isinstance(m, p.Error):
                self.stats.mcu_error(m)
            elif isinstance(m, p.Ack) and m.status != p.OK:
                log.error("MCU refused %s: %s", p.NAMES.get(m.acked_type, m.acked_type),
                          p.ERROR_NAMES.get(m.status, m.status))  # fmt: skip
            elif isinstance(m, p.Gains):
                log.info("MCU gains: kp %.4g ki %.4g u_max %.3g V speed limit %.3g rad/s",
                         m.kp, m.ki, m.u_max, m.speed_limit)  # fmt: skip

    def _publish_state(self, fb: p.Feedback) -> None:
        k = 2.0 * math.pi / (self.info.ticks_per_rev if self.info else McuConfig.ticks_per_rev)
        cmd = self.cmd
        if fb.flags & p.F_ESTOP:
            source = "estop"
            if not cmd.estop and cmd.source == "command":  # an MCU e-stop the bridge did not ask for now
                self._send(p.Clear())
        elif fb.flags & p.F_WATCHDOG:
            source = "watchdog"
        else:
            source = cmd.source
        self.state_seq += 1
        if not self.stats.feedback_ok(fb):
            return
        self.put_state(
            WheelState(
                # The MCU's sample time on our clock: a stamp taken on arrival would carry the
                # serial and scheduling jitter into the odometry (see wmr.sensing.ClockMap).
                stamp=self.clock_map.host_time(fb.t_us, time.time()), seq=self.state_seq,
                right=fb.speed_right, left=fb.speed_left,
                angle_right=fb.ticks_right * k, angle_left=fb.ticks_left * k,
                setpoint_right=fb.setpoint_right, setpoint_left=fb.setpoint_left,
                voltage_right=fb.volts_right, voltage_left=fb.volts_left, command_source=source,
            )
        )  # fmt: skip

    # --- tasks ---

    def _reader(self, link: SerialLink, stop: threading.Event) -> None:
        """Serial reader thread: frames to the loop, a lost port as a lost link."""
        while not stop.is_set():
            try:
                frames = link.read()
            except LinkLost as exc:
                self.node.hand_over(self._lost, str(exc))
                return
            if frames:
                self.node.hand_over(self.on_frames, frames, link)

    async def connect_loop(self) -> None:
        """Connect, run until the link is lost, reconnect; forever."""
        last_error = ""
        while True:
            link = SerialLink(self.cfg.port, self.cfg.baud)
            try:
                info = await asyncio.to_thread(link.open)
            except LinkError as exc:
                msg = str(exc)
                if msg != last_error:
                    (log.error if isinstance(exc, VersionMismatch) else log.warning)(
                        "%s (retrying every %g s)", msg, self.cfg.retry_s
                    )
                    last_error = msg
                    self.state, self.error = "error", msg
                    self.publish_health()
                await asyncio.sleep(self.cfg.retry_s if not isinstance(exc, VersionMismatch) else 2.0)
                continue
            last_error = ""
            await self._run_connected(link, info)

    async def _run_connected(self, link: SerialLink, info: DeviceInfo) -> None:
        cfg, stats = self.cfg, self.stats
        self.link, self.info = link, info
        self.clock_map.reset()  # another device, or the same one restarted: its clock starts over
        self.state, self.error = "connected", ""
        stats.connected()
        log.info(
            "connected to %s: firmware %r, protocol v%d, PID %d Hz, feedback %d Hz, %d ticks/rev%s",
            cfg.port, info.firmware, info.version, info.pid_hz, info.feedback_hz, info.ticks_per_rev,
            f" (reconnect #{stats.reconnects})" if stats.reconnects else "",
        )  # fmt: skip
        self.lost.clear()
        self.last_rx = time.monotonic()
        stop = threading.Event()
        reader = threading.Thread(target=self._reader, args=(link, stop), name="serial-reader", daemon=True)
        reader.start()
        self._send(p.SetWatchdog(cfg.watchdog_ms))
        if cfg.kp is not None and cfg.ki is not None:
            self._send(p.SetGains(cfg.kp, cfg.ki, 0.0, cfg.gains_u_max, cfg.wheel_speed_limit))
        self._send(p.GetGains())
        self.cmd.on_connect()
        self.publish_health()
        try:
            await self.lost.wait()
        finally:
            stop.set()
            self.state = "connecting"
            await asyncio.to_thread(reader.join, 1.0)
            link.close()
            stats.closed(link)
            self.link = None
            self.publish_health()

    async def periodic(self) -> None:
        """Command keep-alive and timeout, pings, link silence, health."""
        period = 1.0 / self.cfg.command_hz
        next_ping = next_health = time.monotonic()
        while True:
            now = time.monotonic()
            self.cmd.check_timeout(now)
            if self.state == "connected":
                self.cmd.keep_alive(now, period)
                if now >= next_ping:
                    next_ping = now + 1.0 / PING_HZ
                    self._send(self.stats.ping(now))
                if now - self.last_rx > SILENCE_S:
                    self._lost(f"no frame from the MCU for {SILENCE_S:g} s")
            if now >= next_health:
                next_health = now + 1.0 / HEALTH_HZ
                self.publish_health()
            await asyncio.sleep(min(period, 1.0 / PING_HZ) / 2.0)

    async def run(self) -> None:
        tasks = [asyncio.ensure_future(self.connect_loop()), asyncio.ensure_future(self.periodic())]
        try:
            await asyncio.gather(*tasks)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            self.cmd.cancel_held()
            if self.link is not None and self.state == "connected":
                with contextlib.suppress(LinkError):
                    self.link.send(p.SetSpeed(0.0, 0.0))  # leaving: stop the wheels now, not at the watchdog
            if self.link is not None:
                self.link.close()


async def motor_bridge(node: Node, cfg: BridgeConfig) -> None:
    bridge = Bridge(node, cfg)
    bridge.declare()
    log.info(
        "motor bridge for robot %r on %s at %d baud: command timeout %g s, wheel-speed limit %g rad/s, "
        "watchdog %d ms",
        node.robot, cfg.port, cfg.baud, cfg.cmd_timeout_s, cfg.wheel_speed_limit, cfg.watchdog_ms,
    )  # fmt: skip
    await bridge.run()


# --- command line ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="wmr motor-bridge",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Bridge between zenoh and the wheel microcontroller on a serial port (docs/serial-protocol.md).\n"
            "Settings come from --config FILE, then WMR_BRIDGE_<FIELD> env variables, then the flags."
        ),
        epilog=(
            keys.epilog("motor-bridge")
            + "  (wheels/state at the MCU's feedback rate, 100 Hz; bridge/health at 2 Hz; zero command when\n"
            "  the controller's alive token goes)\n"
            "\n"
            "examples:\n"
            "  wmr motor-bridge --port /dev/ttyACM0 --baud 115200\n"
            "  wmr motor-bridge --port /dev/ttyACM0 --probe        # check the board and exit\n"
            "  wmr motor-bridge --port runs/logs/sim.mcu-pty      # the simulator's emulated MCU\n"
        ),
    )
    add_zenoh_args(ap)
    SETTINGS.add_to(ap)
    ap.add_argument("--probe", action="store_true", help="connect and handshake once, print the device, exit")
    return ap


def probe(cfg: BridgeConfig) -> int:
    link = SerialLink(cfg.port, cfg.baud)
    try:
        info = link.open()
        t0 = time.monotonic()
        link.send(p.Ping(1))
        rtt = None
        end = t0 + 1.0
        while time.monotonic() < end and rtt is None:
            for f in link.read():
                if isinstance(f.msg, p.Pong) and f.msg.token == 1:
                    rtt = time.monotonic() - t0
    except LinkError as exc:
        print(f"wmr motor-bridge: error: {exc}", file=sys.stderr)
        return 2
    finally:
        link.close()
    rtt_text = f"{1000 * rtt:.2f} ms" if rtt is not None else "no PONG"
    print(
        f"{cfg.port}: firmware {info.firmware!r}, protocol v{info.version}, PID {info.pid_hz} Hz, "
        f"feedback {info.feedback_hz} Hz, watchdog {info.watchdog_ms} ms, {info.ticks_per_rev} ticks/rev, "
        f"round trip {rtt_text}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``wmr motor-bridge``: parse, build the config, run until SIGINT/SIGTERM."""
    a = build_parser().parse_args(argv)
    try:
        cfg = config_from(a, load_file(a.config or os.environ.get(SETTINGS.config_env) or None))
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr motor-bridge: error: {exc}", file=sys.stderr)
        return 2
    if a.probe:
        return probe(cfg)

    async def body(node: Node) -> None:
        await motor_bridge(node, cfg)

    return run_service("motor-bridge", a.robot, settings, body, a.log_level)

"""``wmr motor-bridge``: wheel commands from zenoh to the wheel microcontroller over a serial
link, and the wheels' state back (protocol: ``docs/serial-protocol.md``).

* ``wheels/cmd`` in: set-points clamped to ``--speed-limit`` and sent at once, then re-sent at
  ``--command-hz`` so the MCU's watchdog stays fed. At most one set-point per
  ``1 / --max-command-hz`` s (default 100 Hz, the MCU's feedback rate, which is the fastest a
  controller steps) goes to the MCU, always the newest: a command that comes sooner is held and
  the newest one held is sent when the period is over, so a flood of wheels/cmd cannot flood the
  serial link (an e-stop frame is never held); zeros instead when no command came for
  ``--cmd-timeout`` or the controller's liveliness token ``alive/<controller>`` disappears;
  a command with reason ``estop`` sends ESTOP (the MCU zeroes its motors on receipt) and the
  first command after it that is not an e-stop sends CLEAR. The e-stop state lives in the
  controller (it sends ``estop`` commands until cleared there); the MCU latches only what a
  bridge sent, so an MCU still latched by an earlier bridge process is cleared once the
  controller commands normally (the operator has cleared it since).
* ``wheels/state`` out: every FEEDBACK frame of the MCU (100 Hz), as a WheelState, if it is
  physically possible: finite, abs(speed) and abs(set-point) within ``--feedback-speed-max``
  (2x the no-load speed of wmr.params.MotorParams, 27.2 rad/s), abs(volts) within
  ``--supply-v`` (12 V). Other frames are dropped, counted in bridge/health
  (``feedback_rejected``, ``last_feedback_rejection``) and logged at most once a second.
* ``bridge/health`` out at 2 Hz and on every link change: round-trip time (PING at 5 Hz),
  CRC errors, dropped frames both ways, reconnects, the MCU's firmware and protocol version.
* The link: any pyserial port name or URL. A missing port, a board that does not answer, a
  wrong baud rate and another protocol version each give one clear error (log and health);
  the bridge keeps retrying every ``--retry`` s, so a board that is unplugged and plugged in
  again (or re-flashed) is taken back within about a second. ``--probe`` connects once,
  prints the device and exits (status 2 with the error if it cannot).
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
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from services.common.node import Node, add_zenoh_args, load_config_file, run_service, zenoh_settings_from_args
from wmr import keys
from wmr import protocol as p
from wmr.errors import ConfigError
from wmr.messages import BridgeHealth, WheelCommandMsg, WheelState
from wmr.params import MotorParams, RobotParams
from wmr.sensing import ClockMap

from .link import DeviceInfo, LinkError, LinkLost, SerialLink, VersionMismatch

log = logging.getLogger("wmr.motor_bridge")

PING_HZ = 5.0
HEALTH_HZ = 2.0
SILENCE_S = 0.5  #: no frame from the MCU for this long while connected: the link is lost


@dataclass(frozen=True)
class BridgeConfig:
    port: str = ""
    baud: int = p.DEFAULT_BAUD
    cmd_timeout_s: float = 0.3  #: zero command after this long without wheels/cmd
    command_hz: float = 50.0  #: set-points re-sent at least this often
    speed_limit: float = RobotParams().wheel_speed_limit  #: rad/s
    watchdog_ms: int = 250  #: sent to the MCU after each handshake
    retry_s: float = 0.2  #: wait between connection attempts
    controller_service: str = "controller"
    kp: float | None = None  #: inner-loop gains to send (None: keep the MCU's)
    ki: float | None = None
    u_max: float | None = None
    #: set-points sent at most this often, Hz (the newest wins); the controller steps at most at
    #: the MCU's 100 Hz feedback rate, so this never holds a command of a sane controller back
    max_command_hz: float = 100.0
    #: feedback speeds (and set-points) above this are impossible: 2x the motor's no-load speed
    feedback_speed_max: float = 2.0 * MotorParams().no_load_speed
    supply_v: float = MotorParams().u_max  #: feedback voltages above this are impossible, V

    def __post_init__(self) -> None:
        if not self.port:
            raise ConfigError("--port is required: a serial device (/dev/ttyACM0) or a pyserial URL")
        for name in ("cmd_timeout_s", "command_hz", "speed_limit", "retry_s", "max_command_hz",
                     "feedback_speed_max", "supply_v"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        if self.command_hz < 1.0 / self.cmd_timeout_s:
            raise ConfigError("command_hz must be at least 1 / cmd_timeout_s")
        if self.max_command_hz < self.command_hz:
            raise ConfigError(f"max_command_hz ({self.max_command_hz}) must be at least command_hz ({self.command_hz})")
        if self.speed_limit > self.feedback_speed_max:
            raise ConfigError(
                f"speed_limit ({self.speed_limit} rad/s) is above feedback_speed_max ({self.feedback_speed_max} rad/s)"
            )
        if not 10 <= self.watchdog_ms <= 10000:
            raise ConfigError(f"watchdog_ms must be within 10 .. 10000, got {self.watchdog_ms}")
        if self.baud <= 0:
            raise ConfigError(f"baud must be positive, got {self.baud}")
        for name in ("kp", "ki", "u_max"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a number >= 0, got {v!r}")
        if self.u_max is not None and not self.u_max > 0:
            raise ConfigError(f"u_max must be a positive voltage, got {self.u_max!r}")
        if self.u_max is not None and self.kp is None:
            raise ConfigError("--u-max is sent with the gains: give --kp and --ki too")
        if (self.kp is None) != (self.ki is None):
            raise ConfigError("give both --kp and --ki (or neither)")


class Bridge:
    """The bridge's state. Everything runs on the event loop except the serial reader thread,
    which only hands frames over."""

    def __init__(self, node: Node, cfg: BridgeConfig) -> None:
        self.node = node
        self.cfg = cfg
        self.loop = node.loop
        self.link: SerialLink | None = None
        self.info: DeviceInfo | None = None
        self.clock_map = ClockMap()  #: the MCU's feedback times on this host's clock
        self.state = "connecting"
        self.error = ""
        # command
        self.sp = (0.0, 0.0)
        self.source = "none"
        self.last_cmd = -math.inf
        self.last_sent = -math.inf
        self.min_period = 1.0 / cfg.max_command_hz  #: s between two set-points to the MCU
        self.held: asyncio.TimerHandle | None = None  #: the send of a held (newest) set-point
        self.coalesced = 0  #: commands replaced by a newer one before they were sent
        self.estop = False
        self.controller_alive = True
        self.clamped = 0
        # link statistics, over all connections
        self.reconnects = 0
        self.connections = 0
        self.crc_errors = self.dropped = self.frames_rx = self.frames_tx = 0
        self.mcu_crc = self.mcu_dropped = 0
        self.watchdog_trips = 0
        self.mcu_errors = 0
        self.last_mcu_error = ""
        self.feedback_rejected = 0  #: FEEDBACK frames dropped as physically impossible
        self.last_feedback_rejection = ""
        self._rejection_logged = -math.inf
        self.rtt_ms = 0.0
        self.rtt_max_ms = 0.0
        self.pings: dict[int, float] = {}
        self.ping_token = 0
        self.last_rx = time.monotonic()
        self.state_seq = self.health_seq = 0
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
        lim = self.cfg.speed_limit
        right, left = min(max(cmd.right, -lim), lim), min(max(cmd.left, -lim), lim)
        if (right, left) != (cmd.right, cmd.left):
            self.clamped += 1
        self.last_cmd = time.monotonic()
        if cmd.reason == "estop":
            self.sp, self.source = (0.0, 0.0), "estop"
            if not self.estop:
                self.estop = True
                log.warning("e-stop: motors to zero")
                self._send(p.Estop())  # never held: the MCU zeroes its motors on receipt
            self._request_send()
            return
        if self.source != "command":
            log.info("wheel commands (re)started")
        self.sp, self.source = (right, left), "command"
        self._request_send()

    def on_liveliness(self, key: str, alive: bool) -> None:
        self.controller_alive = alive
        if not alive:
            log.warning("%s disappeared: zero command until a fresh one", key)
            self._timeout()

    def _timeout(self) -> None:
        if self.source == "command":
            self.sp, self.source = (0.0, 0.0), "timeout"
            self.last_cmd = -math.inf
            self._request_send()

    def _request_send(self) -> None:
        """Send the newest set-point now if a period has passed since the last one, else once the
        period is over (one pending send at most: what it sends is whatever is newest then)."""
        now = time.monotonic()
        due = self.last_sent + self.min_period
        if now >= due:
            self._send_speed()
        elif self.held is None:
            self.held = self.loop.call_later(due - now, self._send_held)
        else:
            self.coalesced += 1

    def _send_held(self) -> None:
        self.held = None
        self._send_speed()

    # --- serial side ---

    def _send(self, msg: p.Msg) -> None:
        link = self.link
        if link is None or self.state != "connected":
            return
        try:
            link.send(msg)
        except LinkLost as exc:
            self._lost(str(exc))

    def _send_speed(self) -> None:
        if self.held is not None:  # this send carries the newest set-point: the held one is moot
            self.held.cancel()
            self.held = None
        if self.estop and self.source != "estop":  # the first set-point after an e-stop clears it
            self.estop = False
            log.info("e-stop cleared")
            self._send(p.Clear())
        self._send(p.SetSpeed(*self.sp))
        self.last_sent = time.monotonic()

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
                sent = self.pings.pop(m.token, None)
                if sent is not None:
                    self.rtt_ms = 1000.0 * (time.monotonic() - sent)
                    self.rtt_max_ms = max(self.rtt_max_ms, self.rtt_ms)
            elif isinstance(m, p.Error):
                self.mcu_errors += 1
                name = p.ERROR_NAMES.get(m.code, m.code)
                self.last_mcu_error = f"{name} (type 0x{m.about_type:02x}, detail {m.detail})"
                if m.code == p.E_WATCHDOG:
                    self.watchdog_trips += 1
                    log.warning("the MCU's watchdog zeroed the motors (no command for %d ms)", m.detail)
                else:
                    log.warning("MCU error: %s", self.last_mcu_error)
            elif isinstance(m, p.Ack) and m.status != p.OK:
                log.error("MCU refused %s: %s", p.NAMES.get(m.acked_type, m.acked_type),
                          p.ERROR_NAMES.get(m.status, m.status))  # fmt: skip
            elif isinstance(m, p.Gains):
                log.info("MCU gains: kp %.4g ki %.4g u_max %.3g V speed limit %.3g rad/s",
                         m.kp, m.ki, m.u_max, m.speed_limit)  # fmt: skip

    def _publish_state(self, fb: p.Feedback) -> None:
        self.mcu_crc, self.mcu_dropped = fb.rx_crc_errors, fb.rx_dropped
        k = 2.0 * math.pi / (self.info.ticks_per_rev if self.info else 76600)
        if fb.flags & p.F_ESTOP:
            source = "estop"
            if not self.estop and self.source == "command":  # an MCU e-stop the bridge did not ask for now
                self._send(p.Clear())
        elif fb.flags & p.F_WATCHDOG:
            source = "watchdog"
        else:
            source = self.source
        self.state_seq += 1
        why = self._impossible(fb)
        if why:
            self._reject_feedback(why)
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

    def _impossible(self, fb: p.Feedback) -> str:
        """Why a FEEDBACK frame cannot be true of this motor (empty if it can)."""
        w_max, v_max = self.cfg.feedback_speed_max, self.cfg.supply_v * (1 + 1e-6)
        for name, v, lim, unit in (
            ("speed_right", fb.speed_right, w_max, "rad/s"), ("speed_left", fb.speed_left, w_max, "rad/s"),
            ("setpoint_right", fb.setpoint_right, w_max, "rad/s"), ("setpoint_left", fb.setpoint_left, w_max, "rad/s"),
            ("volts_right", fb.volts_right, v_max, "V"), ("volts_left", fb.volts_left, v_max, "V"),
        ):  # fmt: skip
            if not math.isfinite(v):
                return f"{name} is {v}"
            if abs(v) > lim:
                return f"{name} = {v:.6g} {unit} is beyond {lim:.4g} {unit}"
        return ""

    def _reject_feedback(self, why: str) -> None:
        self.feedback_rejected += 1
        self.last_feedback_rejection = why
        now = time.monotonic()
        if now - self._rejection_logged >= 1.0:  # at most once a second, with the count
            self._rejection_logged = now
            log.warning("MCU feedback dropped (%d so far): %s", self.feedback_rejected, why)

    def health(self) -> BridgeHealth:
        link = self.link
        crc = self.crc_errors + (link.decoder.bad if link else 0)
        dropped = self.dropped + (link.rx_seq.dropped if link else 0)
        rx = self.frames_rx + (link.decoder.frames if link else 0)
        tx = self.frames_tx + (link.frames_tx if link else 0)
        self.health_seq += 1
        h = BridgeHealth(
            stamp=time.time(), seq=self.health_seq, port=self.cfg.port, state=self.state, error=self.error,
            protocol_version=self.info.version if self.info else 0, firmware=self.info.firmware if self.info else "",
            rtt_ms=self.rtt_ms, rtt_max_ms=self.rtt_max_ms, crc_errors=crc, dropped_frames=dropped,
            mcu_crc_errors=self.mcu_crc, mcu_dropped=self.mcu_dropped, frames_rx=rx, frames_tx=tx,
            reconnects=self.reconnects, watchdog_trips=self.watchdog_trips, mcu_errors=self.mcu_errors,
            last_mcu_error=self.last_mcu_error, command_source=self.source,
            feedback_rejected=self.feedback_rejected, last_feedback_rejection=self.last_feedback_rejection,
            commands_coalesced=self.coalesced,
        )  # fmt: skip
        self.rtt_max_ms = 0.0
        return h

    def publish_health(self) -> None:
        self.put_health(self.health())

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
        self.link, self.info = link, info
        self.clock_map.reset()  # another device, or the same one restarted: its clock starts over
        self.state, self.error = "connected", ""
        self.connections += 1
        if self.connections > 1:
            self.reconnects += 1
        log.info(
            "connected to %s: firmware %r, protocol v%d, PID %d Hz, feedback %d Hz, %d ticks/rev%s",
            self.cfg.port, info.firmware, info.version, info.pid_hz, info.feedback_hz, info.ticks_per_rev,
            f" (reconnect #{self.reconnects})" if self.reconnects else "",
        )  # fmt: skip
        self.lost.clear()
        self.last_rx = time.monotonic()
        stop = threading.Event()
        reader = threading.Thread(target=self._reader, args=(link, stop), name="serial-reader", daemon=True)
        reader.start()
        self._send(p.SetWatchdog(self.cfg.watchdog_ms))
        if self.cfg.kp is not None and self.cfg.ki is not None:
            u_max = 12.0 if self.cfg.u_max is None else self.cfg.u_max
            self._send(p.SetGains(self.cfg.kp, self.cfg.ki, 0.0, u_max, self.cfg.speed_limit))
        self._send(p.GetGains())
        if self.estop:
            self._send(p.Estop())
        self._send_speed()
        self.publish_health()
        try:
            await self.lost.wait()
        finally:
            stop.set()
            self.state = "connecting"
            await asyncio.to_thread(reader.join, 1.0)
            link.close()
            self.crc_errors += link.decoder.bad
            self.dropped += link.rx_seq.dropped
            self.frames_rx += link.decoder.frames
            self.frames_tx += link.frames_tx
            self.link = None
            self.pings.clear()
            self.publish_health()

    async def periodic(self) -> None:
        """Command keep-alive and timeout, pings, link silence, health."""
        period = 1.0 / self.cfg.command_hz
        next_ping = next_health = time.monotonic()
        while True:
            now = time.monotonic()
            if self.source == "command" and (now - self.last_cmd > self.cfg.cmd_timeout_s or not self.controller_alive):
                log.warning("no wheel command for %.2f s: zero command", self.cfg.cmd_timeout_s)
                self._timeout()
            if self.state == "connected":
                if now - self.last_sent >= period * 0.95:
                    self._send_speed()
                if now >= next_ping:
                    next_ping = now + 1.0 / PING_HZ
                    self.ping_token = (self.ping_token + 1) & 0xFFFFFFFF
                    self.pings = {t: s for t, s in self.pings.items() if now - s < 5.0}
                    self.pings[self.ping_token] = now
                    self._send(p.Ping(self.ping_token))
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
            if self.held is not None:
                self.held.cancel()
            if self.link is not None and self.state == "connected":
                with contextlib.suppress(LinkError):
                    self.link.send(p.SetSpeed(0.0, 0.0))  # leaving: stop the wheels now, not at the watchdog
            if self.link is not None:
                self.link.close()


async def motor_bridge(node: Node, cfg: BridgeConfig) -> None:
    bridge = Bridge(node, cfg)
    bridge.declare()
    log.info(
        "motor bridge for robot %r on %s at %d baud: command timeout %g s, speed limit %g rad/s, watchdog %d ms",
        node.robot, cfg.port, cfg.baud, cfg.cmd_timeout_s, cfg.speed_limit, cfg.watchdog_ms,
    )  # fmt: skip
    await bridge.run()


# --- command line ------------------------------------------------------------------------------

#: field -> (type, flag, help); each also reads WMR_BRIDGE_<FIELD> and the --config file.
OPTIONS: dict[str, tuple[Callable[[str], Any], str, str]] = {
    "port": (str, "--port", "serial device or pyserial URL (e.g. /dev/ttyACM0, socket://host:4000)"),
    "baud": (int, "--baud", "baud rate (default 115200, as the reference firmware)"),
    "cmd_timeout_s": (float, "--cmd-timeout", "zero command after this long without wheels/cmd, s (default 0.3)"),
    "command_hz": (float, "--command-hz", "set-points re-sent at least this often, Hz (default 50)"),
    "speed_limit": (float, "--speed-limit", "largest wheel-speed set-point sent, rad/s (default 10)"),
    "watchdog_ms": (int, "--watchdog-ms", "MCU watchdog timeout set after each connect, ms (default 250)"),
    "retry_s": (float, "--retry", "wait between connection attempts, s (default 0.2)"),
    "controller_service": (str, "--controller-service", "service whose liveliness is watched (default controller)"),
    "kp": (float, "--kp", "inner-loop kp to send, V/(rad/s) (default: keep the MCU's)"),
    "ki": (float, "--ki", "inner-loop ki to send, V/rad (default: keep the MCU's)"),
    "u_max": (float, "--u-max", "output clamp sent with the gains, V (default 12)"),
    "max_command_hz": (
        float,
        "--max-command-hz",
        "set-points sent at most this often, the newest wins, Hz (default 100)",
    ),
    "feedback_speed_max": (
        float,
        "--feedback-speed-max",
        "feedback speeds beyond this are dropped as impossible, rad/s (default 27.2: 2x no-load)",
    ),
    "supply_v": (float, "--supply-v", "feedback voltages beyond this are dropped as impossible, V (default 12)"),
}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="wmr motor-bridge",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Bridge between zenoh and the wheel microcontroller on a serial port (docs/serial-protocol.md).\n"
            "Settings come from --config FILE, then WMR_BRIDGE_<FIELD> env variables, then the flags."
        ),
        epilog=(
            "keys (below wmr/<robot>/):\n"
            "  subscribes  wheels/cmd\n"
            "  publishes   wheels/state (MCU feedback, 100 Hz), bridge/health (2 Hz)\n"
            "  watches     alive/<controller-service> (zero command when it disappears)\n"
            "  declares    alive/motor_bridge\n"
            "\n"
            "examples:\n"
            "  wmr motor-bridge --port /dev/ttyACM0 --baud 115200\n"
            "  wmr motor-bridge --port /dev/ttyACM0 --probe        # check the board and exit\n"
            "  wmr motor-bridge --port runs/logs/sim.mcu-pty      # the simulator's emulated MCU\n"
        ),
    )
    add_zenoh_args(ap)
    ap.add_argument("--config", metavar="FILE", default=os.environ.get("WMR_BRIDGE_CONFIG"),
                    help="TOML file with any of the fields below (underscored names)")  # fmt: skip
    for name, (kind, flag, text) in OPTIONS.items():
        ap.add_argument(flag, dest=name, type=kind, default=None, help=f"{text}; env WMR_BRIDGE_{name.upper()}")
    ap.add_argument("--probe", action="store_true", help="connect and handshake once, print the device, exit")
    return ap


def config_from(a: argparse.Namespace, file: dict[str, Any], env: dict[str, str] | None = None) -> BridgeConfig:
    env = dict(os.environ) if env is None else env
    allowed = {f.name for f in fields(BridgeConfig)}
    unknown = set(file) - allowed
    if unknown:
        raise ConfigError(f"config file: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    values: dict[str, Any] = {}
    for name, (kind, flag, _) in OPTIONS.items():
        for where, raw in (("config file", file.get(name)), (f"env WMR_BRIDGE_{name.upper()}",
                           env.get(f"WMR_BRIDGE_{name.upper()}") or None), (flag, getattr(a, name, None))):  # fmt: skip
            if raw is None:
                continue
            try:
                values[name] = kind(raw) if not isinstance(raw, bool) else _bad(name, where, raw)
            except (TypeError, ValueError):
                _bad(name, where, raw)
    return BridgeConfig(**values)


def _bad(name: str, where: str, raw: Any) -> Any:
    raise ConfigError(f"{name} ({where}) has a bad value {raw!r}")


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
        cfg = config_from(a, load_config_file(a.config))
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr motor-bridge: error: {exc}", file=sys.stderr)
        return 2
    if a.probe:
        return probe(cfg)

    async def body(node: Node) -> None:
        await motor_bridge(node, cfg)

    return run_service("motor-bridge", a.robot, settings, body, a.log_level)

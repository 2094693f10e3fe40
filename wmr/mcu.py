"""The wheel microcontroller's logic in Python: ``firmware/wmr_dob_fw/src/mcu_core.cpp`` line for line.

:class:`McuEmulator` has the same protocol handling (:mod:`wmr.protocol`), the same wheel PI
(:func:`wmr.model.pi_update`), the same watchdog and e-stop, driven by MCU time (``control()``
once per PID period): bytes in, bytes out, encoder counts in, motor voltages out, no I/O.
:class:`Encoders` turns wheel angles into the counts it reads; :class:`WheelModel` is the pair of
simple DC-motor wheels it drives when it runs on its own (``python -m
services.simulator.standalone_mcu``, the bench and the tests).

Who hosts it: the simulator (``wmr simulator --serial``, :mod:`services.simulator.mcu_host`), on
a pty or a TCP port (:mod:`services.simulator.serial_ports`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from wmr import protocol as p
from wmr.model import pi_update
from wmr.params import InnerLoopParams, MotorParams, RobotParams, design_inner_loop, wheel_inertia

TWO_PI = 2.0 * math.pi
HOST_TYPES = frozenset(m.TYPE for m in p.HOST_MESSAGES)


@dataclass(frozen=True)
class McuConfig:
    """What the firmware's McuConfig holds (defaults: the simulator's motors and inner loop)."""

    pid_hz: int = 1000
    feedback_hz: int = 100
    watchdog_ms: int = 250
    ticks_per_rev: int = 76600  #: 500 CPR x 4 (quadrature) x 38.3 gear
    kp: float = 0.8
    ki: float = 17.5
    u_max: float = MotorParams().u_max
    u_supply: float = MotorParams().u_max
    speed_limit: float = RobotParams().wheel_speed_limit
    version: int = p.VERSION
    firmware: bytes = b"wmr-emu\x00"


def _clamp(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


class McuEmulator:
    """The MCU's logic. ``receive(bytes)`` at the current MCU time, ``control(ticks)`` once per
    PID period (advances MCU time by one period and returns the motor voltages); what it sends
    collects in ``out`` (take it with :meth:`take_output`)."""

    def __init__(self, cfg: McuConfig | None = None) -> None:
        self.cfg = cfg = cfg or McuConfig()
        self.gains = p.Gains(cfg.kp, cfg.ki, 0.0, cfg.u_max, cfg.speed_limit)
        self.wd_ms = cfg.watchdog_ms
        self.decoder = p.Decoder()
        self.out = bytearray()
        self.t_us = 0  #: MCU time, us (wraps at 2^32 like micros())
        self.period_us = round(1e6 / cfg.pid_hz)
        self.sp_r = self.sp_l = self.u_r = self.u_l = self.i_r = self.i_l = self.w_r = self.w_l = 0.0
        self.ticks_r = self.ticks_l = 0
        self.have_ticks = False
        self.wd = True  #: no command yet: motors at zero
        self.estop = False
        self.last_cmd_us = 0
        self.tx_seq = self.ack_seq = 0
        self.rx_seq = p.SeqTracker()
        self.fb_count = 0
        self.watchdog_trips = 0
        self.on_output: Callable[[], None] | None = None  #: called after something was queued

    # --- output ---

    def take_output(self) -> bytes:
        data = bytes(self.out)
        self.out.clear()
        return data

    def _send(self, msg: p.Msg) -> None:
        self.out += p.encode(msg, self.tx_seq)
        self.tx_seq = (self.tx_seq + 1) & 0xFF

    def _ack(self, raw: p.RawFrame, status: int) -> None:
        self._send(p.Ack(raw.type, raw.seq, status))

    def _error(self, code: int, about_type: int = 0, about_seq: int = 0, detail: int = 0) -> None:
        self._send(p.Error(code, about_type, about_seq, detail))

    def feedback(self) -> p.Feedback:
        g = self.gains
        flags = (
            (p.F_WATCHDOG if self.wd else 0)
            | (p.F_ESTOP if self.estop else 0)
            | (p.F_SAT_R if abs(self.u_r) >= g.u_max else 0)
            | (p.F_SAT_L if abs(self.u_l) >= g.u_max else 0)
        )
        return p.Feedback(
            self.t_us, self.ack_seq, flags, self.w_r, self.w_l,
            _i32(self.ticks_r), _i32(self.ticks_l), self.sp_r, self.sp_l, self.u_r, self.u_l,
            self.decoder.bad & 0xFFFF, self.rx_seq.dropped & 0xFFFF,
        )  # fmt: skip

    def _zero(self) -> None:
        self.sp_r = self.sp_l = self.i_r = self.i_l = self.u_r = self.u_l = 0.0

    # --- input ---

    def receive(self, data: bytes) -> None:
        for raw in self.decoder.feed_raw(data):
            self._handle(raw)
        if self.out and self.on_output is not None:
            self.on_output()

    def _handle(self, raw: p.RawFrame) -> None:
        if raw.type == p.Hello.TYPE:  # a new host session numbers its frames afresh: no gap before it
            self.rx_seq.last = None
        self.rx_seq.see(raw.seq)
        if raw.type not in HOST_TYPES:
            self._error(p.E_UNKNOWN_TYPE, raw.type, raw.seq)
            return
        cls = p.BY_TYPE[raw.type]
        if len(raw.payload) != cls.size():
            self._error(p.E_LENGTH, raw.type, raw.seq, len(raw.payload))
            return
        msg = cls.unpack(raw.payload)
        cfg = self.cfg
        if isinstance(msg, p.Hello):
            ok = msg.version == cfg.version
            self._send(
                p.HelloReply(cfg.version, int(ok), cfg.pid_hz, cfg.feedback_hz, self.wd_ms, cfg.ticks_per_rev,
                             cfg.firmware[:8].ljust(8, b"\x00"))
            )  # fmt: skip
            if not ok:
                self._error(p.E_VERSION, raw.type, raw.seq, msg.version)
        elif isinstance(msg, p.SetSpeed):
            if not p.finite(msg.right, msg.left):
                self._error(p.E_BAD_VALUE, raw.type, raw.seq)
                return
            self.last_cmd_us = self.t_us
            self.wd = False
            self.ack_seq = raw.seq
            if not self.estop:
                lim = self.gains.speed_limit
                self.sp_r, self.sp_l = _clamp(msg.right, lim), _clamp(msg.left, lim)
        elif isinstance(msg, p.SetGains):
            g = msg
            ok = (
                p.finite(g.kp, g.ki, g.kd, g.u_max, g.speed_limit)
                and g.kp >= 0.0
                and g.ki >= 0.0
                and g.kd == 0.0
                and 0.0 < g.u_max <= cfg.u_supply
                and g.speed_limit > 0.0
            )
            if ok:
                self.gains = p.Gains(g.kp, g.ki, g.kd, g.u_max, g.speed_limit)
                self.i_r, self.i_l = _clamp(self.i_r, g.u_max), _clamp(self.i_l, g.u_max)
                self.sp_r, self.sp_l = _clamp(self.sp_r, g.speed_limit), _clamp(self.sp_l, g.speed_limit)
            self._ack(raw, p.OK if ok else p.E_BAD_VALUE)
        elif isinstance(msg, p.GetGains):
            self._send(self.gains)
        elif isinstance(msg, p.SetWatchdog):
            ok = 10 <= msg.timeout_ms <= 10000
            if ok:
                self.wd_ms = msg.timeout_ms
            self._ack(raw, p.OK if ok else p.E_BAD_VALUE)
        elif isinstance(msg, p.Estop):
            self.estop = True
            self._zero()
            self._ack(raw, p.OK)
            self._send(self.feedback())
        elif isinstance(msg, p.Clear):
            self.estop = False
            self.sp_r = self.sp_l = 0.0
            self._ack(raw, p.OK)
            self._send(self.feedback())
        elif isinstance(msg, p.Ping):
            self._send(p.Pong(msg.token, self.t_us))

    # --- the PID period ---

    def control(self, ticks_r: int, ticks_l: int) -> tuple[float, float]:
        """One PID period: MCU time moves on one period, then encoders, watchdog, PI, feedback.
        Returns the motor voltages (V) held until the next call."""
        self.t_us = (self.t_us + self.period_us) & 0xFFFFFFFF
        cfg = self.cfg
        if self.have_ticks:
            per_tick = TWO_PI / cfg.ticks_per_rev * cfg.pid_hz
            self.w_r = (ticks_r - self.ticks_r) * per_tick
            self.w_l = (ticks_l - self.ticks_l) * per_tick
        self.ticks_r, self.ticks_l, self.have_ticks = ticks_r, ticks_l, True
        if not self.wd and ((self.t_us - self.last_cmd_us) & 0xFFFFFFFF) >= self.wd_ms * 1000:
            self.wd = True
            self.watchdog_trips += 1
            self._zero()
            self._error(p.E_WATCHDOG, 0, 0, self.wd_ms)
        if self.wd or self.estop:
            self._zero()
        else:
            g = self.gains
            dt = 1.0 / cfg.pid_hz
            self.u_r, self.i_r = pi_update(self.sp_r - self.w_r, self.i_r, g.kp, g.ki, g.u_max, dt)
            self.u_l, self.i_l = pi_update(self.sp_l - self.w_l, self.i_l, g.kp, g.ki, g.u_max, dt)
        self.fb_count += 1
        if self.fb_count >= cfg.pid_hz // cfg.feedback_hz:
            self.fb_count = 0
            self._send(self.feedback())
        return self.u_r, self.u_l


def _i32(x: int) -> int:
    """``x`` wrapped to a signed 32-bit count, as the MCU's encoder counter holds it."""
    return ((x + 2**31) % 2**32) - 2**31


class Encoders:
    """Wheel angles (rad) to encoder counts, re-based when the simulated robot is put elsewhere."""

    def __init__(self, ticks_per_rev: int) -> None:
        self.k = ticks_per_rev / TWO_PI
        self.base_r = self.base_l = 0.0
        self.off_r = self.off_l = 0

    def ticks(self, phi_r: float, phi_l: float) -> tuple[int, int]:
        return self.off_r + math.floor((phi_r - self.base_r) * self.k), self.off_l + math.floor(
            (phi_l - self.base_l) * self.k
        )

    def rebase(self, phi_r_old: float, phi_l_old: float, phi_r_new: float, phi_l_new: float) -> None:
        """The wheels' angles jump (simulator reset): the counts carry on from where they were."""
        self.off_r, self.off_l = self.ticks(phi_r_old, phi_l_old)
        self.base_r, self.base_l = phi_r_new, phi_l_new


@dataclass(frozen=True)
class WheelModel:
    """Each wheel a DC motor with inertia j (kg m^2): j w' = tg u - damp w (the simulator's
    motor constants and the wheel-space inertia of its robot)."""

    j: float
    torque_gain: float
    damping: float

    @classmethod
    def default(cls) -> WheelModel:
        m = MotorParams()
        return cls(wheel_inertia(RobotParams()), m.torque_gain, m.damping)

    def step(self, w: list[float], phi: list[float], u: tuple[float, float], period: float) -> None:
        """Both wheels over one PID period at the voltages ``u`` (``w`` and ``phi`` in place)."""
        for i in (0, 1):
            a = (self.torque_gain * u[i] - self.damping * w[i]) / self.j
            w_new = w[i] + a * period
            phi[i] += 0.5 * (w[i] + w_new) * period
            w[i] = w_new


def default_config(**kw: object) -> McuConfig:
    """An McuConfig with the simulator's inner-loop gains (``wmr.params.design_inner_loop``)."""
    robot, motor = RobotParams(), MotorParams()
    kp, ki = design_inner_loop(robot, motor, InnerLoopParams())
    base: dict[str, object] = {
        "kp": kp,
        "ki": ki,
        "u_max": motor.u_max,
        "u_supply": motor.u_max,
        "speed_limit": robot.wheel_speed_limit,
    }
    base.update(kw)
    return McuConfig(**base)  # type: ignore[arg-type]

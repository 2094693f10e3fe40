"""The bridge's command path: wheel set-points from ``wheels/cmd`` to the MCU, with the limits,
the rate bound, the timeout and the e-stop. No zenoh and no serial port here: frames go to the
``send`` the service gives, times are the monotonic clock.

* Set-points are clamped to ``wheel_speed_limit`` and sent at once, then re-sent at
  ``command_hz`` (:meth:`CommandPath.keep_alive`) so the MCU's watchdog stays fed.
* At most one set-point per ``1 / max_command_hz`` s goes out, always the newest: a command that
  comes sooner is held, and the newest one held is sent when the period is over (an e-stop frame
  is never held). ``coalesced`` counts the commands a newer one replaced before they were sent.
* Zeros instead (``source = "timeout"``) when no command came for ``cmd_timeout_s`` or the
  controller's liveliness token disappeared, until a fresh command.
* A command with reason ``estop`` sends ESTOP (the MCU zeroes its motors on receipt); the first
  command after it that is not an e-stop sends CLEAR. The e-stop state lives in the controller;
  the MCU latches only what a bridge sent.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

from wmr import protocol as p

log = logging.getLogger("wmr.motor_bridge")


class CommandPath:
    """The set-point (rad/s), where it came from (``source``), and when it was last sent."""

    def __init__(
        self,
        send: Callable[[p.Msg], None],
        loop: asyncio.AbstractEventLoop,
        wheel_speed_limit: float,
        cmd_timeout_s: float,
        max_command_hz: float,
    ) -> None:
        self.send = send
        self.loop = loop
        self.limit = wheel_speed_limit
        self.timeout_s = cmd_timeout_s
        self.min_period = 1.0 / max_command_hz  #: s between two set-points to the MCU
        self.sp = (0.0, 0.0)
        self.source = "none"
        self.last_cmd = -math.inf  #: monotonic time of the last valid command
        self.last_sent = -math.inf  #: monotonic time of the last SET_SPEED
        self.held: asyncio.TimerHandle | None = None  #: the send of a held (newest) set-point
        self.coalesced = 0  #: commands replaced by a newer one before they were sent
        self.clamped = 0  #: commands beyond the wheel-speed limit
        self.estop = False  #: an ESTOP was sent and not cleared yet
        self.controller_alive = True

    def command(self, right: float, left: float, reason: str) -> None:
        """A valid (finite) wheel command."""
        lim = self.limit
        clamped = min(max(right, -lim), lim), min(max(left, -lim), lim)
        if clamped != (right, left):
            self.clamped += 1
        self.last_cmd = time.monotonic()
        if reason == "estop":
            self.sp, self.source = (0.0, 0.0), "estop"
            if not self.estop:
                self.estop = True
                log.warning("e-stop: motors to zero")
                self.send(p.Estop())  # never held: the MCU zeroes its motors on receipt
            self.request_send()
            return
        if self.source != "command":
            log.info("wheel commands (re)started")
        self.sp, self.source = clamped, "command"
        self.request_send()

    def controller_seen(self, alive: bool) -> None:
        """The controller's liveliness token came (True) or went (False: zero command)."""
        self.controller_alive = alive
        if not alive:
            self.timeout()

    def timeout(self) -> None:
        """Zero command until a fresh one."""
        if self.source == "command":
            self.sp, self.source = (0.0, 0.0), "timeout"
            self.last_cmd = -math.inf
            self.request_send()

    def check_timeout(self, now: float) -> None:
        if self.source == "command" and (now - self.last_cmd > self.timeout_s or not self.controller_alive):
            log.warning("no wheel command for %.2f s: zero command", self.timeout_s)
            self.timeout()

    def keep_alive(self, now: float, period: float) -> None:
        """Re-send the set-point if none went out for ``period`` (feeds the MCU's watchdog)."""
        if now - self.last_sent >= period * 0.95:
            self.send_speed()

    def request_send(self) -> None:
        """Send the newest set-point now if a period has passed since the last one, else once the
        period is over (one pending send at most: what it sends is whatever is newest then)."""
        now = time.monotonic()
        due = self.last_sent + self.min_period
        if now >= due:
            self.send_speed()
        elif self.held is None:
            self.held = self.loop.call_later(due - now, self._send_held)
        else:
            self.coalesced += 1

    def _send_held(self) -> None:
        self.held = None
        self.send_speed()

    def send_speed(self) -> None:
        """SET_SPEED with the newest set-point (CLEAR first if an e-stop is over)."""
        self.cancel_held()  # this send carries the newest set-point: the held one is moot
        if self.estop and self.source != "estop":  # the first set-point after an e-stop clears it
            self.estop = False
            log.info("e-stop cleared")
            self.send(p.Clear())
        self.send(p.SetSpeed(*self.sp))
        self.last_sent = time.monotonic()

    def on_connect(self) -> None:
        """A fresh link: the e-stop again if one is on, then the set-point."""
        if self.estop:
            self.send(p.Estop())
        self.send_speed()

    def cancel_held(self) -> None:
        if self.held is not None:
            self.held.cancel()
            self.held = None

"""The simulator's wheel set-points and the failsafe that zeroes them (without ``--serial``; with
it the emulated MCU's watchdog and the bridge do this job).

Set-points from ``wheels/cmd`` are clamped to the robot's ``wheel_speed_limit``. They go to zero
(``source = "timeout"``) when no valid command came for ``cmd_timeout_s`` or the controller's
liveliness token disappears, until a fresh command arrives. Times are the caller's monotonic
clock; no zenoh here.
"""

from __future__ import annotations

import logging
import math

log = logging.getLogger("wmr.simulator")

DRIVEN = ("command", "estop")  #: the sources that a timeout or a lost controller zeroes


class CommandFailsafe:
    """The set-points (rad/s), where they came from (``source``) and when (``last_cmd``)."""

    def __init__(self, wheel_speed_limit: float, cmd_timeout_s: float) -> None:
        self.limit = wheel_speed_limit
        self.timeout_s = cmd_timeout_s
        self.sp_r = self.sp_l = 0.0
        self.source = "none"
        self.last_cmd = -math.inf  #: monotonic time of the last valid command

    def zero(self, source: str) -> None:
        self.sp_r = self.sp_l = 0.0
        self.source = source
        self.last_cmd = -math.inf

    def check(self, now: float) -> None:
        """Zero the set-points if no command came for the timeout."""
        if self.source in DRIVEN and now - self.last_cmd > self.timeout_s:
            log.warning("no wheel command for %.2f s: set-points to zero", self.timeout_s)
            self.zero("timeout")

    def command(self, right: float, left: float, reason: str, now: float) -> None:
        """A valid (finite) wheel command at ``now``."""
        lim = self.limit
        self.sp_r = min(max(right, -lim), lim)
        self.sp_l = min(max(left, -lim), lim)
        if self.source not in DRIVEN:
            log.info("wheel commands (re)started")
        self.source = "estop" if reason == "estop" else "command"
        self.last_cmd = now

    def controller_lost(self) -> None:
        """The controller's liveliness token went away: zero until a fresh command."""
        if self.source in DRIVEN:
            self.zero("timeout")

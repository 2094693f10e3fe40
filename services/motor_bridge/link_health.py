"""What the bridge knows of its link to the MCU, over all connections: frame and error counts,
the round-trip time, the MCU's own errors, and the FEEDBACK frames dropped as impossible; and
the ``bridge/health`` message made of them. No zenoh and no serial port here.

A FEEDBACK frame is possible if every value is finite, abs(speed) and abs(set-point) are within
``feedback_speed_max`` (2x the no-load speed of wmr.params.MotorParams) and abs(volts) within
``supply_v``. Other frames are dropped, counted (``feedback_rejected``, with
``last_feedback_rejection`` saying why) and logged at most once a second.
"""

from __future__ import annotations

import logging
import math
import time

from wmr import protocol as p
from wmr.messages import BridgeHealth

from .link import DeviceInfo, SerialLink

log = logging.getLogger("wmr.motor_bridge")


class LinkHealth:
    """Counters and timings of the link, and the checks of the MCU's feedback."""

    def __init__(self, port: str, feedback_speed_max: float, supply_v: float) -> None:
        self.port = port
        self.w_max = feedback_speed_max
        self.v_max = supply_v * (1 + 1e-6)
        self.reconnects = 0
        self.connections = 0
        # frames of the links closed so far (the open one's are added in health())
        self.crc_errors = self.dropped = self.frames_rx = self.frames_tx = 0
        self.mcu_crc = self.mcu_dropped = 0  #: the MCU's own receive counts
        self.watchdog_trips = 0
        self.mcu_errors = 0
        self.last_mcu_error = ""
        self.feedback_rejected = 0  #: FEEDBACK frames dropped as physically impossible
        self.last_feedback_rejection = ""
        self._rejection_logged = -math.inf
        self.rtt_ms = 0.0
        self.rtt_max_ms = 0.0  #: the largest round trip since the last health message
        self.pings: dict[int, float] = {}  #: token -> monotonic time sent
        self.ping_token = 0
        self.seq = 0

    # --- connections ---

    def connected(self) -> None:
        self.connections += 1
        if self.connections > 1:
            self.reconnects += 1

    def closed(self, link: SerialLink) -> None:
        """Keep the counts of a link that is closed."""
        self.crc_errors += link.decoder.bad
        self.dropped += link.rx_seq.dropped
        self.frames_rx += link.decoder.frames
        self.frames_tx += link.frames_tx
        self.pings.clear()

    # --- round trip ---

    def ping(self, now: float) -> p.Ping:
        """The next PING to send at monotonic time ``now`` (pings unanswered for 5 s are forgotten)."""
        self.ping_token = (self.ping_token + 1) & 0xFFFFFFFF
        self.pings = {t: s for t, s in self.pings.items() if now - s < 5.0}
        self.pings[self.ping_token] = now
        return p.Ping(self.ping_token)

    def pong(self, m: p.Pong) -> None:
        sent = self.pings.pop(m.token, None)
        if sent is not None:
            self.rtt_ms = 1000.0 * (time.monotonic() - sent)
            self.rtt_max_ms = max(self.rtt_max_ms, self.rtt_ms)

    # --- what the MCU says ---

    def mcu_error(self, m: p.Error) -> None:
        self.mcu_errors += 1
        name = p.ERROR_NAMES.get(m.code, m.code)
        self.last_mcu_error = f"{name} (type 0x{m.about_type:02x}, detail {m.detail})"
        if m.code == p.E_WATCHDOG:
            self.watchdog_trips += 1
            log.warning("the MCU's watchdog zeroed the motors (no command for %d ms)", m.detail)
        else:
            log.warning("MCU error: %s", self.last_mcu_error)

    def feedback_ok(self, fb: p.Feedback) -> bool:
        """Count the MCU's receive errors; False (counted, logged) if the frame is impossible."""
        self.mcu_crc, self.mcu_dropped = fb.rx_crc_errors, fb.rx_dropped
        why = self.impossible(fb)
        if not why:
            return True
        self.feedback_rejected += 1
        self.last_feedback_rejection = why
        now = time.monotonic()
        if now - self._rejection_logged >= 1.0:  # at most once a second, with the count
            self._rejection_logged = now
            log.warning("MCU feedback dropped (%d so far): %s", self.feedback_rejected, why)
        return False

    def impossible(self, fb: p.Feedback) -> str:
        """Why a FEEDBACK frame cannot be true of this motor (empty if it can)."""
        w_max, v_max = self.w_max, self.v_max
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

    # --- the message ---

    def health(
        self, state: str, error: str, link: SerialLink | None, info: DeviceInfo | None, source: str, coalesced: int
    ) -> BridgeHealth:
        """``bridge/health`` now (and the largest round trip starts over)."""
        crc = self.crc_errors + (link.decoder.bad if link else 0)
        dropped = self.dropped + (link.rx_seq.dropped if link else 0)
        rx = self.frames_rx + (link.decoder.frames if link else 0)
        tx = self.frames_tx + (link.frames_tx if link else 0)
        self.seq += 1
        h = BridgeHealth(
            stamp=time.time(), seq=self.seq, port=self.port, state=state, error=error,
            protocol_version=info.version if info else 0, firmware=info.firmware if info else "",
            rtt_ms=self.rtt_ms, rtt_max_ms=self.rtt_max_ms, crc_errors=crc, dropped_frames=dropped,
            mcu_crc_errors=self.mcu_crc, mcu_dropped=self.mcu_dropped, frames_rx=rx, frames_tx=tx,
            reconnects=self.reconnects, watchdog_trips=self.watchdog_trips, mcu_errors=self.mcu_errors,
            last_mcu_error=self.last_mcu_error, command_source=source,
            feedback_rejected=self.feedback_rejected, last_feedback_rejection=self.last_feedback_rejection,
            commands_coalesced=coalesced,
        )  # fmt: skip
        self.rtt_max_ms = 0.0
        return h

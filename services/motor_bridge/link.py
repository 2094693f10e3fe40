"""The host's end of the serial link: open a port (any pyserial name or URL), handshake, send
and receive frames, count what goes wrong. Blocking calls; the bridge runs them in threads.

Errors a user can act on are :class:`LinkError` subclasses whose message says what to do.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass

import serial

from wmr import protocol as p

HANDSHAKE_TRIES = 3
HANDSHAKE_WAIT_S = 0.4  #: per HELLO


class LinkError(Exception):
    """A problem with the serial link, in words a user can act on."""


class PortMissing(LinkError):
    pass


class NoAnswer(LinkError):
    pass


class WrongBaud(LinkError):
    pass


class VersionMismatch(LinkError):
    pass


class LinkLost(LinkError):
    pass


@dataclass(frozen=True)
class DeviceInfo:
    """What the MCU said in its HELLO_REPLY."""

    version: int
    firmware: str
    pid_hz: int
    feedback_hz: int
    watchdog_ms: int
    ticks_per_rev: int


class SerialLink:
    """One open serial connection to a wmr-dob MCU. Thread-safe ``send``; one reader thread."""

    def __init__(self, port: str, baud: int = p.DEFAULT_BAUD) -> None:
        self.port = port
        self.baud = baud
        self.ser: serial.SerialBase | None = None
        self.decoder = p.Decoder()
        self.rx_seq = p.SeqTracker()
        self.tx_seq = 0
        self.frames_tx = 0
        self._lock = threading.Lock()
        self.info: DeviceInfo | None = None

    # --- open / close ---

    def open(self) -> DeviceInfo:
        """Open the port and handshake. Raises PortMissing, NoAnswer, WrongBaud, VersionMismatch."""
        try:
            self.ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0.02, write_timeout=0.5)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortMissing(_open_error(self.port, exc)) from None
        try:
            with contextlib.suppress(Exception):
                self.ser.reset_input_buffer()
            self.info = self._handshake()
        except BaseException:
            self.close()
            raise
        return self.info

    def close(self) -> None:
        ser, self.ser = self.ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _handshake(self) -> DeviceInfo:
        before_bytes, before_bad = self.decoder.bytes, self.decoder.bad
        frames_seen = 0
        for _ in range(HANDSHAKE_TRIES):
            self.send(p.Hello(p.VERSION))
            end = time.monotonic() + HANDSHAKE_WAIT_S
            while time.monotonic() < end:
                for f in self.read():
                    frames_seen += 1
                    m = f.msg
                    if isinstance(m, p.ForeignHello):
                        raise VersionMismatch(
                            f"{self.port}: the device speaks wmr serial protocol v{m.version}, this host speaks "
                            f"v{p.VERSION}: flash the firmware in firmware/ of this wmr-dob version, or run the "
                            "wmr-dob version that matches the board"
                        )
                    if isinstance(m, p.HelloReply):
                        if not m.accepted:
                            raise VersionMismatch(f"{self.port}: the device refused protocol v{p.VERSION}")
                        return DeviceInfo(
                            m.version, m.firmware.rstrip(b"\x00").decode(errors="replace"), m.pid_hz,
                            m.feedback_hz, m.watchdog_ms, m.ticks_per_rev,
                        )  # fmt: skip
        got = self.decoder.bytes - before_bytes
        bad = self.decoder.bad - before_bad
        if got and not frames_seen:
            raise WrongBaud(
                f"{self.port}: received {got} bytes at {self.baud} baud but no valid frame ({bad} rejected): "
                f"wrong --baud (the reference firmware uses {p.DEFAULT_BAUD}) or not a wmr-dob device"
            )
        raise NoAnswer(
            f"{self.port}: no answer to HELLO within {HANDSHAKE_TRIES * HANDSHAKE_WAIT_S:.1f} s"
            + (f" ({frames_seen} other frames)" if frames_seen else " (nothing received)")
            + ": is the board powered and running the wmr-dob firmware?"
        )

    # --- frames ---

    def send(self, msg: p.Msg) -> int:
        """Send ``msg``; returns its sequence number. Raises LinkLost if the port is gone."""
        ser = self.ser
        if ser is None:
            raise LinkLost(f"{self.port}: not open")
        with self._lock:
            seq = self.tx_seq
            self.tx_seq = (seq + 1) & 0xFF
            try:
                ser.write(p.encode(msg, seq))
            except (serial.SerialException, OSError) as exc:
                raise LinkLost(f"{self.port}: write failed: {exc}") from None
            self.frames_tx += 1
        return seq

    def read(self) -> list[p.Frame]:
        """Frames that arrived (waits up to the port's 20 ms timeout). Raises LinkLost if it is gone."""
        ser = self.ser
        if ser is None:
            raise LinkLost(f"{self.port}: not open")
        try:
            data = ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            raise LinkLost(f"{self.port}: device gone ({exc})") from None
        frames = self.decoder.feed(data) if data else []
        for f in frames:
            self.rx_seq.see(f.seq)
        return frames


def _open_error(port: str, exc: Exception) -> str:
    text = str(exc)
    if "://" not in port and not os.path.exists(port):
        return (
            f"serial port {port} does not exist: is the board plugged in? (ls /dev/ttyACM* /dev/ttyUSB*; "
            "any pyserial URL such as socket://host:port works too)"
        )
    if "ermission" in text:
        return f"serial port {port}: permission denied: add yourself to the dialout group (or run with access to it)"
    if "busy" in text.lower() or "lock" in text.lower():
        return f"serial port {port} is busy: another program has it open"
    return f"cannot open serial port {port}: {text}"

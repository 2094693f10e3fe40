"""An emulated wheel MCU on its own: :class:`wmr.mcu.McuEmulator` on a pty, driving two simple
DC-motor wheels (:class:`wmr.mcu.WheelModel`) in real time, for the bench and the tests.

``python -m services.simulator.standalone_mcu`` prints the pty's path; Ctrl-C stops. (Inside
the simulator, ``wmr simulator --serial``, the MCU drives the simulated robot instead.)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import sys
import time
from typing import Any

from services.simulator.serial_ports import PtyPort
from wmr import protocol as p
from wmr.mcu import Encoders, McuConfig, McuEmulator, WheelModel, default_config


class StandaloneMcu:
    """An emulated MCU on a pty, driving two simulated wheels, in real time on an asyncio loop."""

    def __init__(
        self, port: PtyPort, cfg: McuConfig, wheels: WheelModel | None = None, stats_every: float = 0.0,
        bad_feedback_every: int = 0,
    ) -> None:  # fmt: skip
        self.port = port
        self.mcu = McuEmulator(cfg)
        #: > 0: print a JSON line of the frames received (by type), watchdog trips and errors this often, s
        self.stats_every = stats_every
        self.rx_counts: dict[str, int] = {}
        self._rx_decoder = p.Decoder()
        if bad_feedback_every > 0:  # fault injection: every n-th FEEDBACK reports the impossible
            self._inject_bad_feedback(bad_feedback_every)
        self.wheels = wheels or WheelModel.default()
        self.w = [0.0, 0.0]
        self.phi = [0.0, 0.0]
        self.enc = Encoders(cfg.ticks_per_rev)
        self.u = (0.0, 0.0)
        self.origin = time.monotonic()
        self.periods = 0
        self.loop: asyncio.AbstractEventLoop | None = None

    def _catch_up(self) -> None:
        """Run the PID periods (and the wheels between them) that the wall clock has passed."""
        period = 1.0 / self.mcu.cfg.pid_hz
        target = math.floor((time.monotonic() - self.origin) / period)
        if target - self.periods > 500:  # suspended: skip, do not replay
            self.periods = target - 1
        while self.periods < target:
            self.wheels.step(self.w, self.phi, self.u, period)
            self.u = self.mcu.control(*self.enc.ticks(self.phi[0], self.phi[1]))
            self.periods += 1

    def _inject_bad_feedback(self, every: int) -> None:
        import dataclasses

        faults: tuple[dict[str, Any], ...] = (
            {"speed_right": 1e9},
            {"speed_left": 3.4e38},
            {"speed_right": math.nan},
            {"volts_left": 100.0},
        )
        made = [0]
        good = self.mcu.feedback

        def feedback() -> p.Feedback:
            fb = good()
            made[0] += 1
            if made[0] % every:
                return fb
            return dataclasses.replace(fb, **faults[(made[0] // every - 1) % len(faults)])

        self.mcu.feedback = feedback  # type: ignore[method-assign]

    def on_readable(self) -> None:
        self._catch_up()
        data = self.port.read()
        if data:
            if self.stats_every > 0:
                for f in self._rx_decoder.feed(data):
                    name = type(f.msg).__name__ if isinstance(f.msg, p.Msg) else "invalid"
                    self.rx_counts[name] = self.rx_counts.get(name, 0) + 1
            self.mcu.receive(data)
        self.flush()

    def print_stats(self) -> None:
        """One JSON line on stdout: frames received by type since the last line, and totals."""
        import json

        line = {
            "t": time.monotonic(), "rx": self.rx_counts, "watchdog_trips": self.mcu.watchdog_trips,
            "rx_crc_errors": self.mcu.decoder.bad, "rx_dropped": self.mcu.rx_seq.dropped,
        }  # fmt: skip
        self.rx_counts = {}
        print(json.dumps(line), flush=True)

    def flush(self) -> None:
        out = self.mcu.take_output()
        if out:
            self.port.write(out)

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        loop.add_reader(self.port.master, self.on_readable)

    def detach(self) -> None:
        if self.loop is not None and self.port.master >= 0:
            self.loop.remove_reader(self.port.master)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self.attach(loop)
        next_stats = time.monotonic() + self.stats_every
        try:
            while True:
                self._catch_up()
                self.flush()
                if self.stats_every > 0 and time.monotonic() >= next_stats:
                    next_stats += self.stats_every
                    self.print_stats()
                await asyncio.sleep(0.002)  # the PID periods in between are caught up on waking
        finally:
            self.detach()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m services.simulator.standalone_mcu",
        description="An emulated wmr-dob wheel microcontroller on a pseudo-terminal, driving two simulated "
        "DC-motor wheels in real time. Prints the pty's path; Ctrl-C stops.",
    )
    ap.add_argument("--pty-link", help="also make this symlink point at the pty (replaced atomically)")
    ap.add_argument("--baud", type=int, default=p.DEFAULT_BAUD, help="the MCU's UART baud rate (default 115200)")
    ap.add_argument("--protocol-version", type=int, default=p.VERSION, help="answer HELLO with this version")
    ap.add_argument("--feedback-hz", type=int, default=100, help="feedback rate, Hz (default 100)")
    ap.add_argument("--watchdog-ms", type=int, default=250, help="watchdog timeout at boot, ms (default 250)")
    ap.add_argument(
        "--stats-every-s",
        type=float,
        default=0.0,
        metavar="S",
        help="print a JSON line every S s: frames received by type, watchdog trips, errors (tests)",
    )
    ap.add_argument("--stats-every", dest="stats_every_s", type=float, help=argparse.SUPPRESS)  # the old spelling
    ap.add_argument("--bad-feedback-every", type=int, default=0, metavar="N",
                    help="fault injection: every N-th FEEDBACK reports an impossible value (1e9 rad/s, "
                         "3.4e38 rad/s, NaN, 100 V in turn)")  # fmt: skip
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s mcu %(levelname)s %(message)s")
    port = PtyPort(a.pty_link, a.baud)
    path = port.open()
    print(path, flush=True)
    mcu = StandaloneMcu(
        port, default_config(feedback_hz=a.feedback_hz, watchdog_ms=a.watchdog_ms, version=a.protocol_version),
        stats_every=a.stats_every_s, bad_feedback_every=a.bad_feedback_every,
    )  # fmt: skip

    async def body() -> None:
        import signal

        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        task = asyncio.create_task(mcu.run())
        await stop.wait()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    try:
        asyncio.run(body())
    finally:
        port.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The real firmware in an AVR simulator: the Uno build of ``firmware/wmr_dob_fw`` in simavr.

``firmware/sim/wmr_sim.c`` (built by ``make -C firmware sim``) runs the sketch's ``.elf`` on a
simulated ATmega328P, its UART0 on a pseudo-terminal for the host (``wmr motor-bridge --port``),
its motor pins and encoder pins wired to a model. Two ways to close the loop:

* :meth:`SimavrMcu.start` with the default ``plant="motor"``: the harness is the plant, each wheel a
  DC motor with the constants of :mod:`wmr.params` (:func:`motor_constants`), as the Python
  emulator's stand-alone wheels (``wmr.mcu.WheelModel``). For the tests
  and the step response.
* ``plant="stdio"``: the simulator keeps its own robot (motors, wheels, slip, disturbances) and
  only borrows the firmware: it writes the wheels' angle and speed to the harness (which turns
  them into encoder edges) and reads back the motor voltages the firmware's PWM and direction
  pins set (``wmr simulator --serial --mcu simavr``, ``wmr up --mcu simavr``).
"""

from __future__ import annotations

import contextlib
import functools
import os
import select
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from wmr.errors import ConfigError
from wmr.params import MotorParams, RobotParams, wheel_inertia

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware"
HARNESS = FIRMWARE_DIR / "build" / "wmr_sim"
ELF = FIRMWARE_DIR / "build" / "avr" / "wmr_dob_fw.elf"
#: A directory holding a prebuilt harness and .elf (``wmr_sim`` and ``wmr_dob_fw.elf``), for a
#: machine without the toolchain: the image's simavr variant sets it (see the Dockerfile).
PREBUILT_ENV = "WMR_SIMAVR_PREBUILT"
#: What the harness needs: the AVR toolchain and Arduino core for the .elf, simavr for the rest.
ARDUINO_CORE = Path("/usr/share/arduino/hardware/arduino/avr/cores")
SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")


def prebuilt() -> tuple[Path, Path] | None:
    """The harness and .elf of ``$WMR_SIMAVR_PREBUILT`` (None when it is not set).

    ConfigError when it is set and either file is missing: the variable names the problem."""
    where = os.environ.get(PREBUILT_ENV, "")
    if not where:
        return None
    harness, elf = Path(where) / "wmr_sim", Path(where) / "wmr_dob_fw.elf"
    for f in (harness, elf):
        if not f.is_file():
            raise ConfigError(f"{PREBUILT_ENV}={where}: no {f.name} there (the harness and the Uno .elf)")
    return harness, elf


def missing_tools() -> str:
    """Why the harness cannot be built here ("" if it can, or a prebuilt one is given): the
    Debian packages to install."""
    if prebuilt() is not None:
        return ""
    need = []
    if shutil.which("avr-gcc") is None or not ARDUINO_CORE.is_dir():
        need.append("gcc-avr avr-libc arduino-core-avr")
    if not SIMAVR_HEADER.exists():
        need.append("simavr libsimavr-dev libsimavrparts1")
    if shutil.which("cc") is None or shutil.which("make") is None:
        need.append("gcc make")
    return f"apt-get install {' '.join(need)}" if need else ""


@functools.cache
def build() -> tuple[Path, Path]:
    """``make -C firmware sim`` (the .elf and the harness, if out of date); their paths.

    With ``$WMR_SIMAVR_PREBUILT`` set, the prebuilt pair instead (nothing is built)."""
    given = prebuilt()
    if given is not None:
        return given
    why = missing_tools()
    if why:
        raise ConfigError(f"the simavr MCU needs the AVR toolchain and simavr: {why}")
    r = subprocess.run(["make", "--no-print-directory", "-C", str(FIRMWARE_DIR), "sim"], capture_output=True, text=True)
    if r.returncode != 0:
        raise ConfigError(f"building the firmware for simavr failed:\n{r.stdout}{r.stderr}")
    return HARNESS, ELF


def motor_constants(robot: RobotParams | None = None, motor: MotorParams | None = None) -> tuple[float, float, float]:
    """(j, torque gain, damping) of one wheel: the emulator's WheelModel.default() numbers."""
    robot, motor = robot or RobotParams(), motor or MotorParams()
    return wheel_inertia(robot), motor.torque_gain, motor.damping


@dataclass
class Stats:
    """The harness's closing line: simulated against wall and CPU time."""

    sim_s: float
    wall_s: float
    cpu_s: float
    line: str

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second (cycles per wall second / 16 MHz)."""
        return self.sim_s / self.wall_s

    @property
    def cpu_factor(self) -> float:
        """Simulated seconds per CPU second (what a free core would run flat out)."""
        return self.sim_s / self.cpu_s

    @property
    def cpu_share(self) -> float:
        """CPU seconds per wall second (1.0: one core)."""
        return self.cpu_s / self.wall_s


def parse_stats(text: str) -> Stats | None:
    for line in text.splitlines():
        if line.startswith("wmr_sim stats:"):
            w = line.split()
            return Stats(float(w[3]), float(w[6]), float(w[9]), line)
    return None


class SimavrMcu:
    """The harness as a child process: ``start()`` returns the pty's path, ``stop()`` its stats."""

    def __init__(
        self,
        *,
        plant: str = "motor",
        pty_link: str | os.PathLike[str] | None = None,
        trace: str | os.PathLike[str] | None = None,
        pace: bool = True,
        duration_s: float = 0.0,
        motor: tuple[float, float, float] | None = None,
    ) -> None:
        if plant not in ("motor", "stdio"):
            raise ConfigError(f"plant must be 'motor' or 'stdio', got {plant!r}")
        self.plant = plant
        self.pty_link = pty_link
        self.trace = trace
        self.pace = pace
        self.duration_s = duration_s
        self.motor = motor or motor_constants()
        self.proc: subprocess.Popen[bytes] | None = None
        self.path = ""
        self.stderr = ""
        self._buf = b""
        self._err: IO[bytes] | None = None

    def argv(self) -> list[str]:
        harness, elf = build()
        argv = [str(harness), "--elf", str(elf)]
        if self.plant == "motor":
            argv += ["--motor", ",".join(repr(float(x)) for x in self.motor)]
        else:
            argv += ["--plant-stdio"]
        if self.pty_link:
            argv += ["--pty-link", str(self.pty_link)]
        if self.trace:
            argv += ["--trace", str(self.trace)]
        if not self.pace:
            argv += ["--no-pace"]
        if self.duration_s > 0:
            argv += ["--duration", repr(self.duration_s)]
        return argv

    def start(self, timeout: float = 10.0) -> str:
        argv = self.argv()
        # stderr to a file, never a pipe nobody reads: a full pipe would stall the simulation
        self._err = tempfile.TemporaryFile()  # noqa: SIM115 - read and closed in stop()
        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.PIPE if self.plant == "stdio" else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._err,
        )
        assert self.proc.stdout is not None
        os.set_blocking(self.proc.stdout.fileno(), False)
        deadline = time.monotonic() + timeout
        while not self.path:
            for line in self.lines(max(0.0, deadline - time.monotonic())):
                if line.startswith("pty "):
                    self.path = line[4:].strip()
            if self.path:
                break
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.stop()
                raise RuntimeError(f"wmr_sim did not start: {err or self.stderr}")
        return self.path

    def lines(self, timeout: float = 0.0) -> list[str]:
        """Complete stdout lines so far (waiting up to ``timeout`` for the first)."""
        if self.proc is None or self.proc.stdout is None:
            return []
        fd = self.proc.stdout.fileno()
        if timeout > 0:
            select.select([fd], [], [], timeout)
        while True:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            self._buf += chunk
        *done, self._buf = self._buf.split(b"\n")
        return [d.decode(errors="replace") for d in done]

    def send(self, line: str) -> None:
        """A line to the harness's stdin (plant="stdio")."""
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def wait(self, timeout: float) -> Stats | None:
        """Wait for a ``duration_s`` run to end; its stats."""
        assert self.proc is not None
        self.proc.wait(timeout=timeout)
        return self.stop()

    def stop(self) -> Stats | None:
        """SIGTERM (the harness prints its stats and removes its link), SIGKILL if it hangs."""
        p, self.proc = self.proc, None
        if p is None:
            return parse_stats(self.stderr)
        if p.poll() is None:
            p.terminate()
        try:
            p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        for f in (p.stdin, p.stdout):
            with contextlib.suppress(OSError):
                if f:
                    f.close()
        if self._err is not None:
            self._err.seek(0)
            self.stderr = self._err.read().decode(errors="replace")
            self._err.close()
            self._err = None
        return parse_stats(self.stderr)


# --- the step response, real binary against the emulator -------------------------------------


@dataclass(frozen=True)
class StepMetrics:
    """A wheel-speed step response: 10-90 % rise time, overshoot and steady error."""

    rise_s: float
    overshoot: float  #: (peak - final) / final
    steady_error: float  #: (set-point - mean of the last 0.2 s) / set-point

    def text(self) -> str:
        return f"rise {self.rise_s * 1e3:.1f} ms, overshoot {self.overshoot * 100:.1f} %, " \
               f"steady error {self.steady_error * 100:+.2f} %"  # fmt: skip


def step_metrics(t: list[float], w: list[float], setpoint: float) -> StepMetrics:
    """Metrics of the speeds ``w`` at times ``t`` (s, 0 at the step) that follow a step to ``setpoint``."""
    tail = [wi for ti, wi in zip(t, w, strict=True) if ti >= t[-1] - 0.2]
    final = sum(tail) / len(tail)

    def first(level: float) -> float:
        for i in range(1, len(t)):
            if w[i] >= level:  # interpolated between the samples around the crossing
                return t[i - 1] + (t[i] - t[i - 1]) * (level - w[i - 1]) / (w[i] - w[i - 1])
        raise ValueError(f"the response never reaches {level:.3g}")

    return StepMetrics(
        rise_s=first(0.9 * final) - first(0.1 * final),
        overshoot=(max(w) - final) / final,
        steady_error=(setpoint - final) / setpoint,
    )


def emulator_step(setpoint: float, duration_s: float, gains: tuple[float, float], ticks_per_rev: int) -> tuple[
        list[float], list[float]]:  # fmt: skip
    """The Python emulator's step response: ``McuEmulator`` on the wheel model of
    ``StandaloneMcu`` (the same loop, without the wall clock). (t, w of the right wheel)."""
    from wmr import protocol as p
    from wmr.mcu import Encoders, McuEmulator, WheelModel, default_config

    kp, ki = gains
    mcu = McuEmulator(default_config(kp=kp, ki=ki, ticks_per_rev=ticks_per_rev))
    wm = WheelModel.default()
    enc = Encoders(ticks_per_rev)
    period = 1.0 / mcu.cfg.pid_hz
    w, phi, u = [0.0, 0.0], [0.0, 0.0], (0.0, 0.0)
    ts, ws = [], []
    mcu.receive(p.encode(p.SetSpeed(setpoint, setpoint), 1))
    for k in range(round(duration_s / period)):
        ts.append(k * period)
        ws.append(w[0])
        wm.step(w, phi, u, period)  # as StandaloneMcu._catch_up: the wheels over one period, then the MCU
        u = mcu.control(*enc.ticks(phi[0], phi[1]))
        if k % 20 == 0:  # the host's commands keep the watchdog fed
            mcu.receive(p.encode(p.SetSpeed(setpoint, setpoint), 2 + k // 20))
    return ts, ws


def read_trace(path: str | os.PathLike[str]) -> list[tuple[float, ...]]:
    """The harness's --trace lines: (t_us, w_r, w_l, u_r, u_l, phi_r, phi_l)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) == 7:
            rows.append(tuple(float(x) for x in parts))
    return rows


def trace_step(rows: list[tuple[float, ...]], t_step_us: float, duration_s: float) -> tuple[list[float], list[float]]:
    """The right wheel's speed in a trace from ``t_step_us`` (MCU time) on, as (t from the step, w)."""
    ts, ws = [], []
    for r in rows:
        if t_step_us <= r[0] <= t_step_us + duration_s * 1e6:
            ts.append((r[0] - t_step_us) * 1e-6)
            ws.append(r[1])
    return ts, ws


# --- the firmware as the simulator's MCU ------------------------------------------------------


class SimavrLink:
    """The real firmware as the simulator's wheel MCU (``wmr simulator --serial --mcu simavr``).

    The simulator keeps its robot (motors, wheels, slip, disturbances); the harness runs with
    ``--plant-stdio``, paced to the wall clock like the simulator. The simulator queues the
    wheels' angles at every PI period, stamped with the monotonic time of that physics step
    (:meth:`add_sample`), and sends them after each tick (:meth:`flush`); the harness plays that
    trajectory back on the encoder pins 4 ms late (so that a sample a tick late is still in
    time), and reports every change of the voltages the firmware's PWM and direction pins set,
    which :meth:`control` hands to the simulator's motors (where the emulator's go). The pty
    belongs to the harness: the host talks to the firmware, not to this process. The angles go
    out continuous across ``sim/reset`` (:meth:`rebase`), as a real encoder's count would.
    """

    def __init__(self, pty_link: str | None = None) -> None:
        self.mcu = SimavrMcu(plant="stdio", pty_link=pty_link)
        self.u = (0.0, 0.0)
        self.updates = 0  #: voltage reports received
        self.off_r = self.off_l = 0.0
        self.out = bytearray()  #: (nothing: the firmware writes to its own pty)
        self._pending: list[str] = []

    def start(self) -> str:
        return self.mcu.start()

    def control(self, ticks_r: int = 0, ticks_l: int = 0) -> tuple[float, float]:
        """The firmware's latest motor voltages (the counts are the harness's business)."""
        for line in self.mcu.lines():
            parts = line.split()
            if len(parts) == 4 and parts[0] == "u":
                self.u = (float(parts[1]), float(parts[2]))
                self.updates += 1
        return self.u

    def take_output(self) -> bytes:
        return b""

    def receive(self, data: bytes) -> None:  # the host writes to the harness's pty instead
        raise RuntimeError("the simavr MCU has its own serial port")

    def add_sample(self, t_mono: float, phi_r: float, phi_l: float, w_r: float, w_l: float) -> None:
        """The wheels at monotonic time ``t_mono`` (queued; :meth:`flush` sends them)."""
        self._pending.append(f"w {t_mono:.6f} {phi_r + self.off_r:.9f} {phi_l + self.off_l:.9f} {w_r:.6f} {w_l:.6f}")

    def flush(self) -> None:
        if not self._pending:
            return
        if self.mcu.proc is None or self.mcu.proc.poll() is not None:
            raise RuntimeError(f"the simavr harness has stopped: {self.mcu.stop() or self.mcu.stderr}")
        self.mcu.send("\n".join(self._pending))
        self._pending.clear()

    def rebase(self, old_r: float, old_l: float, new_r: float, new_l: float) -> None:
        """The simulated wheels' angles jump (reset): the firmware's encoders carry on."""
        self.off_r += old_r - new_r
        self.off_l += old_l - new_l

    def stop(self) -> Stats | None:
        return self.mcu.stop()


# --- figures: python -m services.simulator.simavr bench | step --------------------------------


class _Host:
    """A minimal host on the firmware's pty (for the figures; the tests have their own)."""

    def __init__(self, path: str) -> None:
        import serial

        from wmr import protocol as p

        self.p = p
        self.port = serial.Serial(path, 115200, timeout=0)
        self.dec = p.Decoder()
        self.seq = 0
        self.last_fb: Any = None

    def send(self, msg: Any) -> None:
        self.seq = (self.seq + 1) & 0xFF
        self.port.write(self.p.encode(msg, self.seq))

    def poll(self) -> list[Any]:
        out = []
        while data := self.port.read(4096):
            out += [f.msg for f in self.dec.feed(data)]
        for m in out:
            if isinstance(m, self.p.Feedback):
                self.last_fb = m
        return out

    def hello(self, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.send(self.p.Hello())
            t = time.monotonic() + 0.5
            while time.monotonic() < t:
                if any(isinstance(m, self.p.HelloReply) for m in self.poll()):
                    return
                time.sleep(0.01)
        raise RuntimeError("the firmware did not answer HELLO")

    def drive(self, right: float, left: float, mcu_s: float) -> Any:
        """Set-points every 20 ms of wall time until ``mcu_s`` of MCU time have passed; the last feedback."""
        while self.last_fb is None:
            self.poll()
            time.sleep(0.01)
        t0 = self.last_fb.t_us
        while self.last_fb.t_us - t0 < mcu_s * 1e6:
            self.send(self.p.SetSpeed(right, left))
            time.sleep(0.02)
            self.poll()
        return self.last_fb


def _gains() -> tuple[float, float]:
    from wmr.params import InnerLoopParams, design_inner_loop

    return design_inner_loop(RobotParams(), MotorParams(), InnerLoopParams())


def figure_step(setpoint: float = 5.0) -> tuple[StepMetrics, StepMetrics]:
    """The step 0 -> ``setpoint`` rad/s of the real binary (its trace) and of the emulator."""
    from wmr import protocol as p

    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "trace.txt"
        mcu = SimavrMcu(trace=trace)
        host = _Host(mcu.start())
        try:
            host.hello()
            kp, ki = _gains()
            host.send(p.SetGains(kp, ki, 0.0, 12.0, 10.0))
            host.drive(0.0, 0.0, 0.3)
            last = host.drive(setpoint, setpoint, 1.0)
            time.sleep(0.2)  # the trace is flushed every 50 ms of MCU time
        finally:
            host.port.close()
            mcu.stop()
        rows = read_trace(trace)
    t_step = next(r[0] for r in rows if r[3] > 0.0 and r[0] <= last.t_us)
    real = step_metrics(*trace_step(rows, t_step - 1000, 0.8), setpoint)
    emu = step_metrics(*emulator_step(setpoint, 0.8, _gains(), 38300), setpoint)
    return real, emu


def figure_speed(runs: int = 3, seconds: float = 10.0) -> list[str]:
    """Simulated MCU speed: flat out idle, flat out and paced with both wheels at 5 rad/s (medians)."""
    import statistics

    lines = []
    idle = []
    for _ in range(runs):
        m = SimavrMcu(pace=False, duration_s=seconds)
        m.start()
        st = m.wait(timeout=600)
        assert st is not None, m.stderr
        idle.append(st)
    lines.append(f"flat out, wheels idle: {statistics.median(s.realtime_factor for s in idle):.2f} x real time "
                 f"(simulated cycles per wall second / 16 MHz), {statistics.median(s.cpu_factor for s in idle):.2f} "
                 f"per CPU second (median of {runs})")  # fmt: skip
    for pace in (False, True):
        got = []
        for _ in range(runs):
            m = SimavrMcu(pace=pace)
            host = _Host(m.start())
            try:
                host.hello()
                host.drive(5.0, 5.0, seconds)
            finally:
                host.port.close()
                st = m.stop()
            assert st is not None, m.stderr
            got.append(st)
        what = "paced to the wall clock" if pace else "flat out"
        lines.append(
            f"{what}, both wheels at 5 rad/s (61 000 encoder edges/s): "
            f"{statistics.median(s.realtime_factor for s in got):.2f} x real time, "
            f"{statistics.median(s.cpu_factor for s in got):.2f} per CPU second, "
            f"CPU {statistics.median(s.cpu_share for s in got) * 100:.0f} % of one core (median of {runs})"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="python -m services.simulator.simavr",
        description="Figures of the Uno build running in simavr (firmware/README.md).",
    )
    ap.add_argument("what", choices=("bench", "step"), help="bench: simulated MCU speed; step: step response")
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args(argv)
    if missing_tools():
        print(f"needs the AVR toolchain and simavr: {missing_tools()}", file=sys.stderr)
        return 2
    import os as _os

    print(f"load average {_os.getloadavg()[0]:.1f} on {_os.cpu_count()} cores")
    if a.what == "bench":
        for line in figure_speed(a.runs):
            print(line)
    else:
        real, emu = figure_step()
        print(f"step 0 -> 5 rad/s, real binary: {real.text()}")
        print(f"step 0 -> 5 rad/s, emulator:    {emu.text()}")
        print(f"rise time ratio {real.rise_s / emu.rise_s:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

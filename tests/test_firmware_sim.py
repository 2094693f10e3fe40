"""The real firmware: the Uno build of firmware/wmr_dob_fw running in simavr (firmware/sim/wmr_sim.c),
its UART on a pty, its motor pins driving a DC-motor model whose encoders drive its interrupt pins.

Run by ``make -C firmware sim-test`` (part of ``make test``). Times are the MCU's (its feedback
stamps and the harness's trace), so a loaded machine slows the run but does not change them.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from services.simulator import simavr
from wmr import protocol as p
from wmr.params import InnerLoopParams, MotorParams, RobotParams, design_inner_loop

pytestmark = [
    pytest.mark.simavr,
    pytest.mark.skipif(bool(simavr.missing_tools()), reason=f"no AVR toolchain / simavr: {simavr.missing_tools()}"),
]

PY = sys.executable
GAINS = design_inner_loop(RobotParams(), MotorParams(), InnerLoopParams())  #: what the simulator's emulator uses
WAIT = 30.0  #: generous: a loaded CI machine runs the simulated MCU slower than real time


class Host:
    """A host on the firmware's pty: frames out with their own sequence numbers, frames in."""

    def __init__(self, path: str, baud: int = 115200) -> None:
        import serial

        self.port = serial.serial_for_url(path, baud, timeout=0)  # a device, or socket://HOST:PORT
        self.dec = p.Decoder()
        self.seq = 0
        self.got: list[p.Msg] = []

    def send(self, *msgs: p.Msg) -> int:
        """The messages in one write; the sequence number of the last."""
        data = b""
        for m in msgs:
            self.seq = (self.seq + 1) & 0xFF
            data += p.encode(m, self.seq)
        self.port.write(data)
        return self.seq

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def poll(self) -> list[p.Msg]:
        new = []
        while True:
            data = self.port.read(4096)
            if not data:
                break
            new += [f.msg for f in self.dec.feed(data) if isinstance(f.msg, p.Msg)]
        self.got += new
        return new

    def wait_for(
        self, cond: Callable[[p.Msg], Any], what: str, timeout: float = WAIT, since: int | None = None
    ) -> p.Msg:
        """The first message from now on (or from ``self.got[since]`` on) for which ``cond`` holds."""
        start = len(self.got) if since is None else since
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.poll()
            for m in self.got[start:]:
                if cond(m):
                    return m
            start = len(self.got)
            time.sleep(0.005)
        raise AssertionError(f"timed out waiting for {what}")

    def feedback(self, cond: Callable[[p.Feedback], Any] = lambda f: True, what: str = "feedback") -> p.Feedback:
        m = self.wait_for(lambda m: isinstance(m, p.Feedback) and cond(m), what)
        assert isinstance(m, p.Feedback)
        return m

    def hello(self, watchdog_ms: int | None = 2000) -> p.HelloReply:
        """HELLO until answered (bytes sent before the firmware's Serial.begin() are lost, as on a
        board), then the watchdog set to ``watchdog_ms`` (None: the firmware's 250 ms), so that a
        test host stalled by a loaded machine does not trip it where the test is about something else."""
        reply = None
        end = time.monotonic() + WAIT
        while reply is None and time.monotonic() < end:
            self.send(p.Hello())
            with contextlib.suppress(AssertionError):
                reply = self.wait_for(lambda m: isinstance(m, p.HelloReply), "HELLO_REPLY", timeout=0.5)
        assert isinstance(reply, p.HelloReply), "the firmware never answered HELLO"
        if watchdog_ms is not None:
            wd_seq = self.send(p.SetWatchdog(timeout_ms=watchdog_ms))
            ack = self.wait_for(lambda a: isinstance(a, p.Ack) and a.acked_seq == wd_seq, "the watchdog's ACK")
            assert isinstance(ack, p.Ack) and ack.status == p.OK
        return reply

    def drive(self, right: float, left: float, mcu_s: float) -> p.Feedback:
        """Set-points re-sent every ~20 ms (as the bridge does) for ``mcu_s`` of MCU time; the last feedback."""
        t0 = self.feedback().t_us
        last = None
        while last is None or (last.t_us - t0) < mcu_s * 1e6:
            self.send(p.SetSpeed(right, left))
            time.sleep(0.02)
            fbs = [m for m in self.poll() if isinstance(m, p.Feedback)]
            last = fbs[-1] if fbs else last
        return last

    def close(self) -> None:
        self.port.close()


class Firmware:
    def __init__(self, tmp: Path, **kw: Any) -> None:
        self.trace = tmp / f"trace-{time.monotonic_ns()}.txt"
        self.link = tmp / f"fw-{time.monotonic_ns()}"
        self.mcu = simavr.SimavrMcu(trace=self.trace, pty_link=self.link, **kw)
        self.path = self.mcu.start()
        self.stats: simavr.Stats | None = None

    def rows(self) -> list[tuple[float, ...]]:
        return simavr.read_trace(self.trace)

    def rows_until(self, t_us: float) -> list[tuple[float, ...]]:
        """The trace up to MCU time ``t_us`` (it is written every 50 ms of MCU time)."""
        end = time.monotonic() + WAIT
        while time.monotonic() < end:
            rows = self.rows()
            if rows and rows[-1][0] >= t_us:
                return rows
            time.sleep(0.05)
        raise AssertionError(f"the trace did not reach {t_us} us")

    def stop(self) -> simavr.Stats:
        st = self.mcu.stop()
        assert st is not None, self.mcu.stderr
        self.stats = st
        return st


@pytest.fixture
def fw(tmp_path: Path) -> Iterator[Firmware]:
    f = Firmware(tmp_path)
    try:
        yield f
    finally:
        f.stop()


@pytest.fixture
def host(fw: Firmware) -> Iterator[Host]:
    h = Host(fw.path)
    try:
        yield h
    finally:
        h.close()


def test_the_motor_model_is_the_emulators() -> None:
    from wmr.mcu import WheelModel

    wm = WheelModel.default()
    assert simavr.motor_constants() == (wm.j, wm.torque_gain, wm.damping)


def test_hello_reports_the_firmware_and_another_version_is_refused(fw: Firmware, host: Host) -> None:
    r = host.hello()
    assert (r.version, r.accepted, r.pid_hz, r.feedback_hz, r.watchdog_ms) == (1, 1, 1000, 100, 250)
    assert r.firmware == b"wmr-dob\x00"
    assert r.ticks_per_rev == 38300  # 500 CPR decoded x2 behind the 38.3:1 gear (the sketch's wiring)
    host.send(p.Hello(version=2))
    err = host.wait_for(lambda m: isinstance(m, p.Error), "the version error")
    assert isinstance(err, p.Error) and err.code == p.E_VERSION and err.detail == 2
    # the link symlink points at the pty, and goes when the harness stops
    assert os.path.realpath(fw.link) == fw.path
    fw.stop()
    assert not fw.link.exists()


def test_set_speed_is_followed_and_feedback_comes_at_100_hz_of_mcu_time(fw: Firmware, host: Host) -> None:
    host.hello()
    seq = host.send(p.SetGains(GAINS[0], GAINS[1], 0.0, 12.0, 10.0))
    ack = host.wait_for(lambda m: isinstance(m, p.Ack) and m.acked_type == p.SetGains.TYPE, "the gains' ACK")
    assert isinstance(ack, p.Ack) and (ack.acked_seq, ack.status) == (seq, p.OK)
    last = host.drive(3.0, -2.0, 1.0)
    assert last.ack_seq == host.seq and last.flags == 0
    assert (last.setpoint_right, last.setpoint_left) == (3.0, -2.0)
    assert last.speed_right == pytest.approx(3.0, abs=0.2) and last.speed_left == pytest.approx(-2.0, abs=0.2)
    assert last.volts_right > 0 > last.volts_left
    # the wheels' true speeds (the model's) follow: the firmware counts the encoder edges right
    rows = fw.rows_until(last.t_us)
    tail = [r for r in rows if last.t_us - 300_000 <= r[0] <= last.t_us]
    assert sum(r[1] for r in tail) / len(tail) == pytest.approx(3.0, rel=0.02)
    assert sum(r[2] for r in tail) / len(tail) == pytest.approx(-2.0, rel=0.02)
    fbs = [m for m in host.got if isinstance(m, p.Feedback)]
    gaps = sorted(b.t_us - a.t_us for a, b in zip(fbs[-60:], fbs[-59:], strict=False))
    assert gaps[len(gaps) // 2] == pytest.approx(10_000, abs=20)  # median spacing: 10 ms of MCU time
    assert gaps[0] >= 9_500 and gaps[-1] <= 10_500  # the loop polls its 1 kHz schedule: ~100 us of jitter
    assert last.rx_crc_errors == 0 and last.rx_dropped == 0


def test_crc_damaged_truncated_and_wrong_length_frames_are_refused(fw: Firmware, host: Host) -> None:
    host.hello()
    host.drive(1.0, 1.0, 0.2)
    before = host.feedback()
    good = p.encode(p.SetSpeed(4.0, 4.0), (host.seq + 1) & 0xFF)
    damaged = bytearray(good)
    damaged[3] ^= 0x10  # one bit of the payload
    host.write(bytes(damaged))
    host.write(good[:6] + b"\x00")  # truncated: cut off, then the delimiter
    # a CRC-valid frame with a SET_SPEED of the wrong length
    body = bytes((p.SetSpeed.TYPE, 0x55)) + b"\x01\x02\x03"
    host.write(p.cobs_encode(body + p.crc16(body).to_bytes(2, "little")) + b"\x00")
    err = host.wait_for(lambda m: isinstance(m, p.Error), "the length error")
    assert isinstance(err, p.Error) and (err.code, err.about_type, err.detail) == (p.E_LENGTH, p.SetSpeed.TYPE, 3)
    fb = host.feedback(lambda f: f.rx_crc_errors >= before.rx_crc_errors + 2, "the two bad frames counted")
    assert fb.rx_crc_errors == before.rx_crc_errors + 2
    assert fb.setpoint_right == 1.0  # none of them was applied


def test_the_watchdog_zeroes_pwm_250_ms_of_mcu_time_after_the_last_command(fw: Firmware, host: Host) -> None:
    host.hello(watchdog_ms=None)  # the firmware's own 250 ms
    host.drive(4.0, 4.0, 0.5)
    # Two PINGs around the last command, in one write: their PONGs bracket the MCU time the
    # command arrived at (the frames reach the UART one after the other, a millisecond or so
    # apart, and more when the harness hands them over in two reads).
    host.send(p.Ping(token=76), p.SetSpeed(4.0, 4.0), p.Ping(token=77))
    after = host.wait_for(lambda m: isinstance(m, p.Pong) and m.token == 77, "the second PONG")
    before = next(m for m in reversed(host.got) if isinstance(m, p.Pong) and m.token == 76)
    assert isinstance(before, p.Pong) and isinstance(after, p.Pong) and before.t_us <= after.t_us
    err = host.wait_for(lambda m: isinstance(m, p.Error) and m.code == p.E_WATCHDOG, "the watchdog error")
    assert isinstance(err, p.Error) and err.detail == 250
    # the first feedback with the flag after the command, whenever the host got round to reading it
    since = next(i for i, m in enumerate(host.got) if m is after)
    fb = host.wait_for(lambda m: isinstance(m, p.Feedback) and m.flags & p.F_WATCHDOG, "the flag", since=since)
    assert isinstance(fb, p.Feedback)
    assert fb.volts_right == fb.volts_left == 0.0 and fb.setpoint_right == 0.0
    assert fb.t_us - before.t_us >= 250_000 and fb.t_us - after.t_us <= 262_000
    # on the pins: the PWM duty goes to zero 250 ms after the command (within a PI period or two)
    rows = fw.rows_until(fb.t_us)
    t_zero = next(r[0] for r in rows if r[0] > after.t_us and r[3] == 0.0 and r[4] == 0.0)
    assert t_zero - before.t_us >= 249_000 and t_zero - after.t_us <= 253_000
    assert all(r[3] > 0 for r in rows if after.t_us <= r[0] <= before.t_us + 240_000)


def test_estop_zeroes_the_motors_until_clear(fw: Firmware, host: Host) -> None:
    host.hello()
    host.drive(3.0, 3.0, 0.4)
    seq = host.send(p.Estop())
    ack = host.wait_for(lambda m: isinstance(m, p.Ack) and m.acked_type == p.Estop.TYPE, "the e-stop's ACK")
    assert isinstance(ack, p.Ack) and (ack.acked_seq, ack.status) == (seq, p.OK)
    fb = host.feedback(lambda f: f.flags & p.F_ESTOP, "a feedback with the e-stop flag")
    assert fb.volts_right == fb.volts_left == 0.0
    rows = fw.rows_until(fb.t_us + 100_000)
    assert [r for r in rows if r[0] > fb.t_us + 2_000 and (r[3] != 0.0 or r[4] != 0.0)] == []
    later = host.drive(3.0, 3.0, 0.3)  # set-points are refused while latched
    assert later.flags & p.F_ESTOP and later.setpoint_right == 0.0 and later.volts_right == 0.0
    host.send(p.Clear())
    host.feedback(lambda f: not f.flags & p.F_ESTOP, "the e-stop cleared")
    again = host.drive(3.0, 3.0, 0.5)
    assert again.setpoint_right == 3.0 and again.speed_right == pytest.approx(3.0, abs=0.3)


def test_a_host_that_reconnects_is_answered_and_the_bridge_probes_the_real_binary(fw: Firmware) -> None:
    first = Host(fw.path)
    first.hello()
    first.drive(2.0, 2.0, 0.2)
    first.close()
    second = Host(str(fw.link))
    try:
        second.seq = 200  # a new host numbers its frames afresh: HELLO restarts the count, no gap
        r = second.hello()
        assert r.accepted == 1
        fb = second.drive(-1.0, 1.0, 0.3)
        assert (fb.setpoint_right, fb.setpoint_left) == (-1.0, 1.0) and fb.rx_dropped == 0
    finally:
        second.close()
    for _ in range(2):  # the bridge's --probe, twice: each a fresh connection and handshake
        out = subprocess.run([PY, "-m", "cli", "motor-bridge", "--probe", "--port", str(fw.link)],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert "wmr-dob" in out.stdout and "protocol v1" in out.stdout and "38300 ticks/rev" in out.stdout


def test_a_host_at_another_baud_rate_gets_no_frames(fw: Firmware) -> None:
    wrong = Host(fw.path, baud=57600)
    try:
        wrong.send(p.Hello())
        time.sleep(1.0)
        wrong.poll()
        assert wrong.got == [] and wrong.dec.bad > 0  # garbage both ways, as on a wire
    finally:
        wrong.close()


def test_both_wheels_at_the_speed_limit_do_not_starve_the_firmware(fw: Firmware, host: Host) -> None:
    host.hello()
    host.send(p.SetGains(GAINS[0], GAINS[1], 0.0, 12.0, 10.0))
    last = host.drive(10.0, 10.0, 1.5)
    assert last.speed_right == pytest.approx(10.0, abs=0.4) and last.speed_left == pytest.approx(10.0, abs=0.4)
    rows = fw.rows_until(last.t_us)
    row = min(rows, key=lambda r: abs(r[0] - last.t_us))
    k = 38300 / (2 * math.pi)
    # ~122 000 edges/s into the two interrupt handlers. INT0 (right) counts every edge; INT1 (left)
    # waits behind it, and at 10 rad/s B moves 8 us after A, so ~2.5 % of the left's edges are read
    # late and counted backwards (firmware/README.md, "Encoders"): the left wheel then runs fast.
    assert last.ticks_right == pytest.approx(row[5] * k, rel=0.01)
    assert last.ticks_left == pytest.approx(row[6] * k, rel=0.04)
    st = fw.stop()
    assert "MCU resets 0" in st.line, st.line  # the AVR's own watchdog never fired


def test_step_response_matches_the_emulator(fw: Firmware, host: Host) -> None:
    host.hello()
    host.send(p.SetGains(GAINS[0], GAINS[1], 0.0, 12.0, 10.0))
    host.drive(0.0, 0.0, 0.3)
    last = host.drive(5.0, 5.0, 1.0)
    rows = fw.rows_until(last.t_us)
    t_step = next(r[0] for r in rows if r[3] > 0.0)  # the first PI period with a voltage
    t, w = simavr.trace_step(rows, t_step - 1000, 0.8)
    real = simavr.step_metrics(t, w, 5.0)
    te, we = simavr.emulator_step(5.0, 0.8, GAINS, 38300)
    emu = simavr.step_metrics(te, we, 5.0)
    print(f"real binary: {real.text()}; emulator: {emu.text()}")
    assert real.rise_s == pytest.approx(emu.rise_s, rel=0.10)
    assert real.overshoot == pytest.approx(emu.overshoot, abs=0.10 * max(emu.overshoot, 0.01) + 0.005)
    assert abs(real.steady_error) < 0.01 and abs(emu.steady_error) < 0.01


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("serial_port", ["pty", "tcp"])
def test_the_simulator_drives_its_wheels_through_the_real_firmware(tmp_path: Path, serial_port: str) -> None:
    """``wmr simulator --serial --mcu simavr``: the firmware's PWM pins drive the simulator's motors,
    the simulator's wheels drive the firmware's encoders, the host talks to the firmware: on the
    harness's pty (``--pty-link``), or relayed to TCP (``--mcu-listen``, the compose stack's way to a
    bridge in another container)."""
    link = tmp_path / "sim-mcu"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    mcu_port = _free_port()
    log = tmp_path / "sim.log"
    where = ["--pty-link", str(link)] if serial_port == "pty" else ["--mcu-listen", f"127.0.0.1:{mcu_port}"]
    with log.open("w") as out:
        argv = [PY, "-m", "cli", "simulator", "--robot", "fwsim", "--mode", "peer", "--listen", endpoint,
                "--connect", endpoint, "--serial", "--mcu", "simavr", *where]  # fmt: skip
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + WAIT
        ready = link.exists if serial_port == "pty" else lambda: "relayed to socket://" in log.read_text()
        while not ready() and proc.poll() is None and time.monotonic() < end:
            time.sleep(0.05)
        assert ready(), log.read_text()
        host = Host(str(link) if serial_port == "pty" else f"socket://127.0.0.1:{mcu_port}")
        try:
            assert host.hello().firmware == b"wmr-dob\x00"
            host.send(p.SetGains(GAINS[0], GAINS[1], 0.0, 12.0, 10.0))
            for right, left in ((3.0, 3.0), (3.0, -3.0), (-5.0, 2.0)):
                fbs: list[p.Feedback] = []
                t0 = host.drive(right, left, 0.8).t_us
                while not fbs or fbs[-1].t_us - t0 < 300_000:  # 0.3 s of steady wheels, averaged
                    host.send(p.SetSpeed(right, left))
                    time.sleep(0.02)
                    fbs += [m for m in host.poll() if isinstance(m, p.Feedback)]
                mean_r = sum(f.speed_right for f in fbs) / len(fbs)
                mean_l = sum(f.speed_left for f in fbs) / len(fbs)
                assert mean_r == pytest.approx(right, abs=0.15) and mean_l == pytest.approx(left, abs=0.15)
                # the voltages the firmware sets are what the simulator's motors need at that speed
                # (averaged like the speeds: one sample carries the PI's answer to encoder noise)
                m = MotorParams()
                volts_r = sum(f.volts_right for f in fbs) / len(fbs)
                assert volts_r == pytest.approx(m.damping * right / m.torque_gain, abs=0.6)
        finally:
            host.close()
    finally:
        proc.terminate()
        proc.wait(20)
    text = log.read_text()
    assert "wmr_sim stats" in text and "MCU resets 0" in text, text[-2000:]


def test_wmr_up_mcu_simavr_runs_the_firmware_behind_the_bridge(tmp_path: Path) -> None:
    from argparse import Namespace

    from cli.up import SIM_GAINS, Supervisor, build_parser
    from wmr.errors import ConfigError

    assert build_parser().parse_args(["--mcu", "simavr"]).mcu == "simavr"
    base = {"robot": "sim", "listen": "tcp/127.0.0.1:7447", "log_dir": str(tmp_path / "logs"), "config_dir": None,
            "no_status": False, "max_backoff": 30.0, "mcu": "simavr"}  # fmt: skip
    sup = Supervisor(Namespace(**base, services="simulator,motor-bridge,controller"))
    sim, bridge = sup.children["simulator"].argv, sup.children["motor-bridge"].argv
    assert sim[sim.index("--mcu") + 1] == "simavr" and "--serial" in sim
    assert sim[sim.index("--pty-link") + 1] == bridge[bridge.index("--port") + 1]
    assert float(bridge[bridge.index("--kp") + 1]) == SIM_GAINS[0] == GAINS[0]
    assert float(bridge[bridge.index("--ki") + 1]) == SIM_GAINS[1] == GAINS[1]
    with pytest.raises(ConfigError, match="needs the simulator and motor-bridge"):
        Supervisor(Namespace(**base, services="simulator,controller"))

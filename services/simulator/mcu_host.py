"""The wheel microcontroller inside the simulator (``--serial``): the wheels are driven as on the
robot, through the MCU's serial port, its encoders and its motor voltages.

Two MCUs can be hosted:

* ``mcu = "emulator"``: :class:`wmr.mcu.McuEmulator` (the firmware's logic and PI in Python) on
  a pseudo-terminal (``--pty-link PATH`` makes a symlink to it), or on TCP with
  ``--mcu-listen HOST:PORT`` for a bridge in another container or machine
  (``wmr motor-bridge --port socket://HOST:PORT``);
* ``mcu = "simavr"``: the Uno build of firmware/wmr_dob_fw in simavr
  (:class:`services.simulator.simavr.SimavrLink`), which serves its UART on its own pty; with
  ``--mcu-listen`` the simulator relays that pty to TCP (:class:`PtyRelay`), as for the emulator.

Either one runs at the PI rate inside the plant's loop: at each of its PID periods the encoders
count the plant's wheel angles and the MCU's voltages are held on the motors
(:meth:`WallClockPlant.hold_voltages`). The simulator then neither takes ``wheels/cmd`` nor
publishes ``wheels/state`` (the bridge does, from the MCU's feedback). ``sim/unplug`` unplugs
the port for a while (:meth:`McuHost.unplug`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from services.simulator.serial_ports import PtyPort, PtyRelay, TcpPort
from services.simulator.simavr import SimavrLink
from wmr.errors import ConfigError
from wmr.mcu import Encoders, McuConfig, McuEmulator
from wmr.messages import CommandReply
from wmr.model import PlantState
from wmr.params import design_inner_loop

if TYPE_CHECKING:
    from services.simulator.config import SimulatorConfig
    from services.simulator.plant import WallClockPlant

log = logging.getLogger("wmr.simulator")


class McuHost:
    """The hosted MCU, its serial port and its place in the plant's physics steps."""

    def __init__(self, cfg: SimulatorConfig, plant: WallClockPlant) -> None:
        self.plant = plant
        self.every = plant.consts.pi_every  #: physics steps per PID period
        self.next_step = 0  #: the physics step of the next PID period
        self.simavr: SimavrLink | None = None  #: the real firmware in simavr (mcu = "simavr")
        self.port: PtyPort | TcpPort | None = None
        self.relay: PtyRelay | None = None  #: simavr's pty relayed to TCP (mcu_listen)
        self.encoders: Encoders | None = None
        self.mcu: McuEmulator | SimavrLink
        if cfg.mcu == "simavr":
            self.simavr = self.mcu = SimavrLink(cfg.pty_link or None)
            path = self.simavr.start()
            if cfg.mcu_listen:  # its pty relayed to TCP, for a bridge in another container
                self.port = self._listen(cfg.mcu_listen, cfg.mcu_baud)
                self.relay = PtyRelay(path, self.port, cfg.mcu_baud)
                log.info("the firmware (Uno build) in simavr on %s, relayed to %s (TCP: wmr motor-bridge "
                         "--port %s)", path, self.port.path, self.port.path)  # fmt: skip
                return
            log.info("the firmware (Uno build) in simavr on %s%s at 115200 baud", path,
                     f" (link {cfg.pty_link})" if cfg.pty_link else "")  # fmt: skip
            return
        params = cfg.plant
        kp, ki = design_inner_loop(params.robot.with_payload(params.payload), params.motor, params.inner_loop)
        self.mcu = McuEmulator(
            McuConfig(
                pid_hz=round(params.inner_loop.rate_hz), feedback_hz=cfg.mcu_feedback_hz,
                ticks_per_rev=cfg.mcu_ticks_per_rev, kp=kp, ki=ki, u_max=params.motor.u_max,
                u_supply=params.motor.u_max, speed_limit=params.robot.wheel_speed_limit, firmware=b"wmr-sim",
            )
        )  # fmt: skip
        self.encoders = Encoders(cfg.mcu_ticks_per_rev)
        if cfg.mcu_listen:
            self.port = self._listen(cfg.mcu_listen, cfg.mcu_baud)
            log.info("emulated MCU on %s (TCP: wmr motor-bridge --port %s)", self.port.path, self.port.path)
            return
        self.port = PtyPort(cfg.pty_link or None, cfg.mcu_baud)
        path = self.port.open()
        log.info("emulated MCU on %s%s at %d baud", path, f" (link {cfg.pty_link})" if cfg.pty_link else "",
                 cfg.mcu_baud)  # fmt: skip

    @staticmethod
    def _listen(address: str, baud: int) -> TcpPort:
        port = TcpPort(address, baud)
        try:
            port.open()
        except OSError as exc:
            raise ConfigError(f"mcu_listen: cannot listen on {address}: {exc.strerror or exc}") from None
        return port

    def restart(self, old: PlantState | None) -> None:
        """The plant restarted (from ``old``): the MCU lives on, its encoder counts carry on from
        where they were, and its next PID period is at step 0."""
        if old is not None:
            if self.simavr is not None:
                self.simavr.rebase(old.phi_r, old.phi_l, 0.0, 0.0)
            elif self.encoders is not None:
                self.encoders.rebase(old.phi_r, old.phi_l, 0.0, 0.0)
        self.next_step = 0

    def receive(self) -> None:
        """The host's bytes, at the MCU's present (the simavr firmware reads its own pty)."""
        if self.port is not None:
            data = self.port.read()
            if data and self.relay is not None:
                self.relay.to_device(data)
            elif data:
                self.mcu.receive(data)

    def step(self, step: int) -> None:
        """One PID period of the MCU at physics step ``step``: encoders in, voltages out."""
        plant = self.plant
        s = plant.state
        if self.simavr is not None:  # the harness makes the encoder edges from these angles
            self.simavr.add_sample(plant.capture_time(step), s.phi_r, s.phi_l, s.w_r, s.w_l)
            u_r, u_l = self.simavr.control()
        else:
            assert self.encoders is not None
            u_r, u_l = self.mcu.control(*self.encoders.ticks(s.phi_r, s.phi_l))
        plant.hold_voltages(u_r, u_l)
        self.next_step = step + self.every

    def flush(self) -> None:
        """What the MCU wrote this tick to the host; the wheels' angles to the simavr harness."""
        if self.mcu.out:
            data = self.mcu.take_output()
            if self.port is not None:
                self.port.write(data)
        if self.relay is not None:
            self.relay.to_host()
        if self.simavr is not None:
            self.simavr.flush()

    def watch(self, on: bool, callback: Callable[[], None] | None = None) -> None:
        """Call ``callback`` on the event loop when the host writes (or stop doing so)."""
        if self.port is None or not self.port.is_open:
            return
        if on:
            assert callback is not None
            self.port.watch(asyncio.get_running_loop(), callback)
        else:
            self.port.unwatch()
        if self.relay is not None:
            self.relay.watch(asyncio.get_running_loop() if on else None)

    async def unplug(self, seconds: float, callback: Callable[[], None]) -> CommandReply:
        """Close the port for ``seconds`` (the host sees a cable pulled), then open it again."""
        if self.simavr is not None:
            return CommandReply(ok=False, error="the simavr MCU's pty belongs to its harness: unplug is not supported")
        assert self.port is not None
        if not self.port.is_open:
            return CommandReply(ok=False, error="the serial port is already unplugged")
        self.watch(False)
        self.port.close()
        log.warning("serial port unplugged for %.2f s", seconds)
        unplugged = time.time()
        await asyncio.sleep(seconds)
        try:
            path = self.port.open()
        except OSError as exc:  # TCP: the address was taken while unplugged
            log.error("serial port could not be plugged in again: %s", exc)
            return CommandReply(ok=False, error=f"could not plug the serial port in again: {exc}")
        self.watch(True, callback)
        log.info("serial port plugged in again: %s", path)
        return CommandReply(ok=True, detail={"unplugged_at": unplugged, "replugged_at": time.time(), "path": path})

    def close(self) -> None:
        if self.port is not None:
            self.watch(False)
            self.port.close()
        if self.relay is not None:
            self.relay.close()
        if self.simavr is not None:
            st = self.simavr.stop()
            log.info("%s", st.line if st else f"the simavr harness ended: {self.simavr.mcu.stderr[-500:]}")

"""The simulated robot's plant locked to the wall clock: ``wmr.model.advance`` stepped as far as
the monotonic clock has moved on, with the disturbance profile, the payload and the safety net
for a plant that leaves the finite numbers.

Physics step ``k`` after a :meth:`WallClockPlant.restart` happened at ``origin + k / physics_hz``
on the monotonic clock (which is how poses and states get their capture stamps). If the process
falls more than :data:`MAX_LAG_S` behind (suspended machine), the missed time is skipped, not
simulated, and a warning says so. No zenoh here: the service (:mod:`services.simulator.service`)
decides what to publish and when.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

from services.simulator.config import GRID_S, SimulatorConfig, grid_finite, sample_profile
from wmr.disturbances import DisturbanceGrid, DisturbanceProfile, load_profile
from wmr.messages import PAYLOAD_MAX_KG
from wmr.model import PlantConsts, PlantState, advance, initial_state, plant_consts
from wmr.types import Pose

log = logging.getLogger("wmr.simulator")

MAX_LAG_S = 0.5  #: further behind the wall clock than this, skip ahead instead of catching up


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class WallClockPlant:
    """The plant's state, its clock, its disturbance and its payload."""

    state: PlantState
    #: called when the plant diverged and was stopped (the service zeroes the set-points)
    on_diverged: Callable[[], None] | None = None

    def __init__(self, cfg: SimulatorConfig) -> None:
        self.params = cfg.plant
        self.base_load_kg = cfg.load_kg  #: the load the inner-loop PI is designed for
        self.mcu_drives = cfg.serial  #: the MCU's voltages drive the motors (its PI, not the model's)
        self.hz = cfg.physics_hz
        self.dt = 1.0 / cfg.physics_hz
        self.grid_n = max(1, round(GRID_S * cfg.physics_hz))
        self.max_lag_steps = round(MAX_LAG_S * cfg.physics_hz)
        self._consts: dict[float, PlantConsts] = {}
        self.profile: DisturbanceProfile = load_profile(cfg.disturbance)
        self.payload = cfg.load_kg  #: payload set (at start or by sim/payload), kg
        self.total_payload = -1.0  #: payload carried now (with the profile's changes), kg
        self.consts = self._consts_for(cfg.load_kg)
        self.diverged = 0
        self._diverged_logged = -math.inf  #: monotonic time of the last "diverged" log line
        self.skipped_s = 0.0  #: wall-clock time skipped after stalls, s
        self.origin = time.monotonic()  #: monotonic time of physics step 0
        self.grid_start = 0
        self.grid: DisturbanceGrid | None = None

    @property
    def step(self) -> int:
        return self.state.step

    @property
    def t_sim(self) -> float:
        return self.state.step * self.dt

    @property
    def grid_end(self) -> int:
        return self.grid_start + self.grid_n

    def restart(self, pose: Pose) -> PlantState | None:
        """The robot at rest at ``pose``, integrators cleared, simulated time 0 from now.
        Returns the state it had before (None the first time)."""
        old = getattr(self, "state", None)
        self.state = initial_state(pose)
        self.origin = time.monotonic()
        self._refill_grid(0)
        self.update_payload()
        return old

    def capture_time(self, step: int) -> float:
        """Monotonic time at which physics step ``step`` happened."""
        return self.origin + step * self.dt

    def stamp(self, step: int, now: float, epoch: float) -> float:
        """Wall-clock (epoch) time at which physics step ``step`` happened."""
        return max(0.0, epoch - (now - self.capture_time(step)))

    def target(self, now: float) -> int:
        """The physics step the wall clock ``now`` asks for (skipping ahead after a stall)."""
        target = math.floor((now - self.origin) * self.hz + 1e-9)
        behind = target - self.state.step
        if behind > self.max_lag_steps:
            log.warning(
                "simulator is %.2f s behind the wall clock (machine suspended or overloaded?): "
                "skipping ahead; that time is not simulated",
                behind * self.dt,
            )
            self.origin += behind * self.dt
            self.skipped_s += behind * self.dt
            target = self.state.step
        return target

    def advance(self, end: int, sp_r: float, sp_l: float) -> None:
        """Step the plant up to physics step ``end`` at the set-points (rad/s)."""
        good, step = self.state, self.state.step
        try:
            self.state = advance(
                good, sp_r, sp_l, step * self.dt, end - step, self.consts, self.profile,
                self.grid, step - self.grid_start,
            )  # fmt: skip
        except (ValueError, OverflowError, ZeroDivisionError):  # math.cos(inf) and the like
            self._diverged(good, end)
        else:
            if not finite(*self.state[:11]):
                self._diverged(good, end)
        if self.state.step >= self.grid_end:
            self._refill_grid(self.state.step)

    def hold_voltages(self, u_r: float, u_l: float) -> None:
        """The MCU's motor voltages (V), held until its next PID period."""
        # advance() with kp = ki = 0 applies its integrator as the voltage: the MCU's, held.
        self.state = self.state._replace(int_r=u_r, int_l=u_l, u_r=u_r, u_l=u_l)

    def _diverged(self, good: PlantState, step: int) -> None:
        """The plant left the finite numbers: stop the robot where it last was."""
        self.diverged += 1
        mono = time.monotonic()
        if mono - self._diverged_logged >= 1.0:  # at most once a second, with the count
            self._diverged_logged = mono
            log.error(
                "the plant diverged (%d times so far; disturbance %r too strong?): the robot is stopped "
                "at its last finite pose and the set-points are zeroed",
                self.diverged,
                self.profile.name,
            )
        self.state = good._replace(w_r=0.0, w_l=0.0, int_r=0.0, int_l=0.0, u_r=0.0, u_l=0.0, step=step)
        if self.on_diverged is not None:
            self.on_diverged()

    # --- disturbance and payload ---

    def _refill_grid(self, start: int) -> None:
        self.grid_start = start
        self.grid = sample_profile(self.profile, start * self.dt, self.dt, self.grid_n)

    def set_profile(self, profile: DisturbanceProfile) -> bool:
        """Switch to ``profile`` from now on; False (and no switch) if it gives non-finite values."""
        step = self.state.step
        grid = sample_profile(profile, step * self.dt, self.dt, self.grid_n)
        if not grid_finite(grid):
            return False
        self.profile, self.grid_start, self.grid = profile, step, grid
        self.update_payload()
        return True

    def set_payload(self, mass_kg: float) -> None:
        self.payload = mass_kg
        self.update_payload()

    def _consts_for(self, total_kg: float) -> PlantConsts:
        c = self._consts.get(total_kg)
        if c is None:
            if len(self._consts) >= 32:  # many sim/payload values: keep the cache small
                self._consts.clear()
            c = plant_consts(self.params, total_kg - self.base_load_kg)
            if self.mcu_drives:  # the MCU's voltages drive the motors (see hold_voltages)
                c = c._replace(kp=0.0, ki=0.0)
            self._consts[total_kg] = c
        return c

    def update_payload(self) -> None:
        add = self.profile.payload_add_at(self.state.step * self.dt) if self.profile.payload_changes else 0.0
        total = min(PAYLOAD_MAX_KG, max(0.0, self.payload + add))  # a profile's steps stay within 0 .. 50 kg
        if total != self.total_payload:
            self.total_payload = total
            self.consts = self._consts_for(total)

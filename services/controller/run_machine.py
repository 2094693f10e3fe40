"""The controller's run state machine: ``(event, t)`` in, actions out. No zenoh, no clock.

States: ``idle`` (no run), ``running``, ``deadman`` (a run is active but there is no usable
pose: zero command) and ``estop`` (zero command until :class:`Clear`). The machine also owns
the bumpless ramp (after a start, a resume, a gains change or a restart the command ramps from
the measured wheel speeds to the law's), the run's end (``duration_s`` or the trajectory's
last point) and what is persisted (:class:`~services.controller.state_file.RunStore`).

Every event goes through :meth:`RunMachine.handle` with the wall-clock time ``t`` it happened
at (and the monotonic time, which defaults to ``t``); it returns the actions of
:mod:`services.controller.outputs` for the shell to carry out. The queries (start, stop,
e-stop, clear, gains) are answered in :mod:`services.controller.commands`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from services.controller import commands, inputs
from services.controller.machine_state import MachineState, Ramp
from services.controller.outputs import Action
from wmr.messages import Empty, PoseMsg, SetGains, StartRequest, StopRequest, WheelState

# --- events ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Start:
    req: StartRequest


@dataclass(frozen=True)
class Stop:
    req: StopRequest


@dataclass(frozen=True)
class EStop:
    req: StopRequest


@dataclass(frozen=True)
class Clear:
    req: Empty = field(default_factory=Empty)


@dataclass(frozen=True)
class Gains:
    req: SetGains


@dataclass(frozen=True)
class PoseIn:
    pose: PoseMsg


@dataclass(frozen=True)
class WheelsIn:
    state: WheelState


@dataclass(frozen=True)
class StepDue:
    """The step a :class:`StepSoon` asked for (the estimator's loop)."""


@dataclass(frozen=True)
class Tick:
    """The periodic check: deadman, run end, zero commands and status while not running."""


@dataclass(frozen=True)
class Restore:
    """At startup: take over the persisted state (an e-stop, or a run still in time)."""


@dataclass(frozen=True)
class Shutdown:
    """A clean exit: one zero command; the persisted run is marked as cleanly stopped."""


Event = Start | Stop | EStop | Clear | Gains | PoseIn | WheelsIn | StepDue | Tick | Restore | Shutdown


class RunMachine(MachineState):
    """The run state machine: :class:`MachineState` plus the dispatch of events."""

    def handle(self, event: Event, t: float, mono: float | None = None) -> list[Action]:
        """Take ``event`` at wall time ``t`` (monotonic ``mono``, default ``t``); what to do."""
        m = t if mono is None else mono
        match event:
            case PoseIn(pose):
                inputs.pose(self, pose, t, m)
            case WheelsIn(state):
                inputs.wheels(self, state, t, m)
            case StepDue():
                inputs.step_due(self, t, m)
            case Tick():
                self.on_tick(t, m)
            case Start(req):
                commands.start(self, req, t, m)
            case Stop(req):
                commands.stop(self, req, t, m)
            case EStop(req):
                commands.estop(self, req, t, m)
            case Clear():
                commands.clear(self, t, m)
            case Gains(req):
                commands.gains(self, req, t)
            case Restore():
                commands.restore(self, t)
            case Shutdown():
                commands.shutdown(self, t, m)
        return self.out.take()


__all__ = [
    "Clear",
    "EStop",
    "Event",
    "Gains",
    "PoseIn",
    "Ramp",
    "Restore",
    "RunMachine",
    "Shutdown",
    "Start",
    "StepDue",
    "Stop",
    "Tick",
    "WheelsIn",
]

"""The tracking controller as a service: ``pose`` in, ``wheels/cmd`` out, over zenoh.

A thin shell: every input (a pose, a wheel state, a query, the periodic tick) becomes an event
of :class:`~services.controller.run_machine.RunMachine`, and the actions it returns become puts,
replies and rejections on the node. What the controller does is in the modules it uses:

- :mod:`services.controller.config`: the settings (:class:`ControllerConfig`, file, env, flags);
- :mod:`services.controller.run_machine`: the states (idle, running, deadman, estop), the steps
  of the law, the deadman, the bumpless ramp, the run's end, the resume;
- :mod:`services.controller.commands`: the answers to start, stop, estop, clear and gains;
- :mod:`services.controller.feedback`: camera poses through the provenance gate into the pose
  estimator, and the measured wheel speeds;
- :mod:`services.controller.run`: the run (trajectory, law, ``t0``) and how requests build it;
- :mod:`services.controller.state_file`: the persisted run (atomic writes, restore at startup);
- :mod:`services.controller.outputs`: the actions and the messages sent.

The trajectory comes from :func:`wmr.trajectories.make_trajectory` and the control law from
:func:`wmr.controllers.make_controller`, both unchanged.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import time
from collections.abc import Callable
from typing import Any

from services.common.node import Node, add_zenoh_args, now, run_service, zenoh_settings_from_args
from services.common.settings import load_file
from services.controller.config import CONFIG_FIELDS, SETTINGS, ControllerConfig, config_from, default_state_file
from services.controller.outputs import Publish, Reject, Reply, StepSoon
from services.controller.run import Run
from services.controller.run_machine import (
    Clear,
    EStop,
    Event,
    Gains,
    PoseIn,
    Ramp,
    Restore,
    RunMachine,
    Shutdown,
    Start,
    StepDue,
    Stop,
    Tick,
    WheelsIn,
)
from services.controller.state_file import RunStore, read_state, write_state
from wmr import keys
from wmr.controllers import CONTROLLERS
from wmr.errors import ConfigError
from wmr.messages import CommandReply, Empty, PoseMsg, SetGains, StartRequest, StopRequest, WheelState
from wmr.trajectories import TRAJECTORIES
from wmr.tune import load_tuning

log = logging.getLogger("wmr.controller")

DEADMAN_CHECK_HZ = 50.0  #: how often the deadman looks at the newest pose's age
PUBLISHED = ("wheels/cmd", "controller/status", "reference")


class ControllerService:
    """The zenoh shell around one :class:`RunMachine`. Every method runs on the node's loop."""

    def __init__(self, node: Node, cfg: ControllerConfig, clock: Callable[[], float] = now) -> None:
        self.node = node
        self.cfg = cfg
        self.clock = clock
        #: ``wmr up`` gives its children one WMR_STACK_ID: a persisted run of another stack is not resumed
        store = RunStore(cfg.state_file, node.robot, os.environ.get("WMR_STACK_ID", ""))
        self.machine = RunMachine(cfg, load_tuning(cfg.tuned, cfg.r, cfg.b), store, started=time.monotonic())
        self._put: dict[str, Callable[[Any], None]] = {}
        self.feed(Restore())

    @property
    def state(self) -> str:
        return self.machine.state

    @property
    def run(self) -> Run | None:
        return self.machine.run

    @property
    def ramp(self) -> Ramp | None:
        return self.machine.ramp

    def declare(self) -> None:
        """Publishers, then subscribers, then queryables (a reply means all are in place)."""
        n = self.node
        self._put = {key: n.publisher(key) for key in PUBLISHED}
        n.subscribe("wheels/state", WheelState, self._guard(lambda ws: self.feed(WheelsIn(ws))))
        n.subscribe("pose", PoseMsg, self._guard(lambda p: self.feed(PoseIn(p))))
        queries: list[tuple[str, type, Callable[[Any], Event]]] = [
            ("controller/start", StartRequest, Start),
            ("controller/stop", StopRequest, Stop),
            ("controller/estop", StopRequest, EStop),
            ("controller/clear", Empty, Clear),
            ("controller/gains", SetGains, Gains),
        ]
        for key, kind, event in queries:
            n.queryable(key, kind, self._guard_query(self._asker(event)))
        n.refuse_unknown("controller")

    def feed(self, event: Event) -> CommandReply | None:
        """Hand ``event`` to the machine now and carry out what it says; the reply, if any."""
        reply = None
        for action in self.machine.handle(event, self.clock(), time.monotonic()):
            match action:
                case Publish(key, msg):
                    put = self._put.get(key)
                    if put is not None:
                        put(msg)
                case Reply(r):
                    reply = r
                case Reject(key, reason):
                    self.node.reject(self.node.key(key), reason)
                case StepSoon(delay_s):
                    self._step_later(delay_s)
        return reply

    def ask(self, event: Event) -> CommandReply:
        reply = self.feed(event)
        return reply if reply is not None else CommandReply(ok=False, error="internal error: no reply")

    def _step_later(self, delay_s: float) -> None:
        step = self._guard(lambda _: self.feed(StepDue()))
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop (a direct call): step now, or never if it must wait
            if delay_s <= 0.0:
                step(None)
            return
        if delay_s > 0.0:
            loop.call_later(delay_s, step, None)
        else:
            loop.call_soon(step, None)

    def tick(self) -> None:
        """Deadman check, and the idle-rate zero command and status while not running."""
        self.feed(Tick())

    def shutdown(self) -> None:
        """Leave the wheels at zero; the persisted run is marked as cleanly stopped."""
        with contextlib.suppress(Exception):
            self.feed(Shutdown())

    @staticmethod
    def _guard(fn: Callable[[Any], object]) -> Callable[[Any], None]:
        def call(msg: Any) -> None:
            try:
                fn(msg)
            except Exception:
                log.exception("handling %s failed", type(msg).__name__)

        return call

    def _asker(self, event: Callable[[Any], Event]) -> Callable[[Any], CommandReply]:
        """The handler of a query whose request becomes ``event(req)`` for the machine."""
        return lambda req: self.ask(event(req))

    @staticmethod
    def _guard_query(fn: Callable[[Any], CommandReply]) -> Callable[[Any], CommandReply]:
        def call(req: Any) -> CommandReply:
            try:
                return fn(req)
            except ConfigError as exc:
                return CommandReply(ok=False, error=str(exc))
            except Exception as exc:
                log.exception("%s failed", type(req).__name__)
                return CommandReply(ok=False, error=f"internal error: {type(exc).__name__}: {exc}")

        return call


async def controller(node: Node, cfg: ControllerConfig) -> None:
    """Run the controller service on ``node`` until cancelled."""
    svc = ControllerService(node, cfg)
    svc.declare()
    period = 1.0 / max(DEADMAN_CHECK_HZ, cfg.idle_hz)
    try:
        while True:
            try:
                svc.tick()
            except Exception:
                log.exception("tick failed")
            await asyncio.sleep(period)
    finally:
        svc.shutdown()


# --- command line ---------------------------------------------------------------------------

EPILOG = f"""\
settings come from --config FILE (TOML; top-level keys or a [controller] table), then
environment variables {SETTINGS.env_prefix}<KEY> (e.g. {SETTINGS.env_prefix}DEADMAN_S=0.3), then the flags.

{keys.epilog("controller")}
controllers: {", ".join(CONTROLLERS)}; trajectories: {", ".join(TRAJECTORIES)}.

example:
  wmr controller --robot sim --connect tcp/127.0.0.1:7447 --deadman-s 0.3 --ramp-s 1
"""


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows real defaults, not the None that means "not given"."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" not in text and action.option_strings and action.default not in (None, argparse.SUPPRESS):
            text += " (default %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr controller",
        description="The tracking controller: wheel-speed commands from poses, with deadman, ramps and e-stop.",
        epilog=EPILOG,
        formatter_class=_HelpFormatter,
    )
    add_zenoh_args(p)
    SETTINGS.add_to(p, "controller settings (env variable in brackets)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``wmr controller``: parse the flags and run the service until SIGINT/SIGTERM."""
    a = build_parser().parse_args(argv)
    if not isinstance(logging.getLevelName(str(a.log_level).upper()), int):
        raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
    settings = zenoh_settings_from_args(a)
    cfg = config_from(a, load_file(a.config or os.environ.get(SETTINGS.config_env) or None))
    load_tuning(cfg.tuned, cfg.r, cfg.b)  # a bad tuning file fails here, before the service starts

    async def body(node: Node) -> None:
        await controller(node, cfg)

    return run_service("controller", a.robot, settings, body, a.log_level)


__all__ = [
    "CONFIG_FIELDS",
    "ControllerConfig",
    "ControllerService",
    "build_parser",
    "config_from",
    "controller",
    "default_state_file",
    "main",
    "read_state",
    "write_state",
]

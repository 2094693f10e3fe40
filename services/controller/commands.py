"""The run machine's answers to ``controller/start``, ``stop``, ``estop``, ``clear`` and
``gains``, and what it does when the process starts (:func:`restore`) and stops (:func:`shutdown`).

Each function changes a :class:`~services.controller.machine_state.MachineState` and adds its
:class:`~services.controller.outputs.Reply` (and any zero command) to the machine's outbox.
No zenoh here.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from services.controller.outputs import Reply
from services.controller.run import Run, run_from_request, with_gains
from services.controller.state_file import ESTOP, IDLE, RUNNING
from wmr.messages import CommandReply, SetGains, StartRequest, StopRequest

if TYPE_CHECKING:
    from services.controller.machine_state import MachineState

log = logging.getLogger("wmr.controller")


def _reply(m: MachineState, ok: bool, error: str = "", **detail: object) -> None:
    m.out.add(Reply(CommandReply(ok=ok, error=error, detail=dict(detail))))


def start(m: MachineState, req: StartRequest, t: float, mono: float) -> None:
    if m.state == ESTOP:
        _reply(m, False, "emergency stop is active: send controller/clear before controller/start")
        return
    if m.run is not None and not req.replace:
        _reply(
            m,
            False,
            f"{m.run.label()} is going (t_run = {t - m.run.t0:.1f} s): stop it first "
            "(controller/stop) or start with replace = true",
            run_id=m.run.run_id,
            origin=m.run.origin,
        )
        return
    run = run_from_request(req, m.cfg.robot, m.tuning, t)
    if isinstance(run, str):
        _reply(m, False, run)
        return
    replaced = m.run
    if req.check:
        going = {"run_id": replaced.run_id, "origin": replaced.origin} if replaced else None
        _reply(m, True, check=True, replaces=going, state=m.state if replaced else IDLE)
        return
    m.run = run
    if replaced is not None:
        log.warning("%s replaced by %s", replaced.label(), run.label())
    m.fb.start_over(t)
    m.t_prev_step = math.nan
    m.state, m.reason, m.deadman_cause, m.running_since = RUNNING, "tracking", "", t
    m.begin_ramp("start")
    log.info("started %s, t0 = %.3f", run.label(), t)
    detail: dict[str, object] = {"state": m.state, "t_run": 0.0, "ramp_s": m.cfg.ramp_s, **run.to_dict()}
    if replaced is not None:
        detail["replaced"] = {"run_id": replaced.run_id, "origin": replaced.origin}
    _reply(m, True, **m.persist(t, detail))


def stop(m: MachineState, req: StopRequest, t: float, mono: float) -> None:
    if req.run_id and (m.run is None or m.run.run_id != req.run_id):
        active = m.run.label() if m.run is not None else "no run"
        _reply(
            m,
            False,
            f"run {req.run_id!r} is not the active run ({active} is); nothing was stopped",
            stopped=False,
            run_id=m.run.run_id if m.run else "",
        )
        return
    if m.run is not None:
        log.info("%s stopped", m.run.label())
    m.run, m.ramp = None, None
    if m.state != ESTOP:
        m.state, m.reason = IDLE, "stopped by controller/stop"
    m.zero(t, mono, "estop" if m.state == ESTOP else "stopped")
    _reply(m, True, **m.persist(t, {"state": m.state}))


def estop(m: MachineState, req: StopRequest, t: float, mono: float) -> None:
    """An e-stop always stops, whichever run it names."""
    log.warning("emergency stop%s", f" (sent for run {req.run_id!r})" if req.run_id else "")
    m.run, m.ramp = None, None
    m.state, m.reason = ESTOP, "emergency stop (controller/estop); send controller/clear"
    m.zero(t, mono, "estop")
    _reply(m, True, **m.persist(t, {"state": m.state}))


def clear(m: MachineState, t: float, mono: float) -> None:
    if m.state != ESTOP:
        _reply(m, True, state=m.state, note="no emergency stop was active")
        return
    log.info("emergency stop cleared")
    m.state, m.reason = IDLE, "emergency stop cleared"
    m.zero(t, mono, "stopped")
    _reply(m, True, **m.persist(t, {"state": m.state}))


def gains(m: MachineState, req: SetGains, t: float) -> None:
    run = m.run
    if run is None:
        _reply(m, False, f"no run is active ({m.state}): start one with controller/start and its controller_params")
        return
    if not req.params:  # a read: the running run as it is (a dashboard learns a run started elsewhere)
        _reply(m, True, state=m.state, changed=[], **run.to_dict())
        return
    ctrl = with_gains(run, req.params, m.cfg.robot)
    if isinstance(ctrl, str):
        _reply(m, False, ctrl)
        return
    run.controller = ctrl
    if m.state == RUNNING:
        m.begin_ramp("gains")  # in deadman the resume ramps anyway
    log.info("gains changed: %s", req.params)
    _reply(m, True, **m.persist(t, {"state": m.state, "changed": sorted(req.params), "controller": ctrl.params()}))


# --- the process starts and stops ---------------------------------------------------------


def restore(m: MachineState, t: float) -> None:
    """Take over the persisted state: an e-stop stays an e-stop, a run still in time resumes."""
    found = m.store.restore(m.cfg.robot, m.tuning, m.cfg.resume, t)
    if found == ESTOP:
        m.state, m.reason = ESTOP, "emergency stop (persisted); send controller/clear"
    elif isinstance(found, Run):
        m.run = found
        m.state, m.reason, m.running_since = RUNNING, "tracking", t
        m.begin_ramp("restart")
        m.t_prev_step = math.nan
        log.info(
            "controller: resuming %s with %s, t0 = %.3f (t_run = %.1f s)",
            found.trajectory.name,
            found.controller.name,
            found.t0,
            t - found.t0,
        )


def shutdown(m: MachineState, t: float, mono: float) -> None:
    """Leave the wheels at zero. The persisted run is kept but marked as cleanly stopped:
    only a crash (no shutdown) is resumed by default, a clean stop needs --resume."""
    was = m.state
    if m.run is not None:
        try:
            m.store.mark_clean_stop()
        except (OSError, ValueError) as exc:
            log.warning("cannot mark the state file as cleanly stopped: %s", exc)
    m.state, m.reason = IDLE, f"controller stopping (was {was})"
    m.zero(t, mono, "stopped")


__all__ = ["clear", "estop", "gains", "restore", "shutdown", "start", "stop"]

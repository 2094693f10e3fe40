"""The persisted run: written atomically on every command, read back when the controller
restarts (:class:`RunStore`). No zenoh here."""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from services.controller.run import Run, build_run
from wmr.params import RobotParams
from wmr.tune import Tuning

log = logging.getLogger("wmr.controller")

STATE_VERSION = 1
IDLE, RUNNING, DEADMAN, ESTOP = "idle", "running", "deadman", "estop"


def write_state(path: Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` atomically (temporary file, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def read_state(path: Path) -> dict[str, Any] | None:
    """The persisted state, or None if there is no file. Raises ValueError if it is corrupt."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read it: {exc}") from None
    try:
        data = json.loads(text, parse_constant=lambda c: _raise(f"non-standard constant {c}"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    if data.get("version") != STATE_VERSION:
        raise ValueError(f"version {data.get('version')!r}, expected {STATE_VERSION}")
    if data.get("state") not in (IDLE, RUNNING, ESTOP):
        raise ValueError(f"state {data.get('state')!r} is not idle, running or estop")
    return data


def _raise(msg: str) -> Any:
    raise ValueError(msg)


class RunStore:
    """One robot's state file (``path`` None: nothing is persisted).

    ``stack_id`` is the ``WMR_STACK_ID`` that ``wmr up`` gives its children: a persisted run
    of another stack is not resumed by default."""

    def __init__(self, path: Path | None, robot: str, stack_id: str = "") -> None:
        self.path = path
        self.robot = robot
        self.stack_id = stack_id

    def save(self, state: str, run: Run | None, t: float, detail: dict[str, Any]) -> dict[str, Any]:
        """Save the state and run; returns ``detail`` with ``state_file`` (and ``warning`` if
        saving failed)."""
        if self.path is None:
            return detail
        data: dict[str, Any] = {
            "version": STATE_VERSION,
            "robot": self.robot,
            "state": RUNNING if state == DEADMAN else state,
            "saved": t,
            "stack": self.stack_id,
        }
        if run is not None:
            data.update(run.to_dict())
        try:
            write_state(self.path, data)
        except (OSError, TypeError, ValueError) as exc:
            log.error("cannot save the run to %s: %s", self.path, exc)
            return {**detail, "state_file": str(self.path), "warning": f"run not saved to {self.path}: {exc}"}
        return {**detail, "state_file": str(self.path)}

    def restore(self, robot: RobotParams, tuning: Tuning, resume: bool | None, t: float) -> Run | str | None:
        """What to take over at ``t``: ``"estop"`` for a persisted e-stop, the persisted run if
        it is still in time and may resume (``resume`` as in ControllerConfig), else None. A
        corrupt file, or one of another robot, is logged and ignored."""
        path = self.path
        if path is None:
            return None
        try:
            data = read_state(path)
            if data is None:
                return None
            if data.get("robot", self.robot) != self.robot:
                raise ValueError(f"it is robot {data.get('robot')!r}'s, not {self.robot!r}'s")
            if data["state"] == ESTOP:
                log.warning("emergency stop persisted in %s is still active", path)
                return ESTOP
            if data["state"] != RUNNING:
                return None
            run = build_run(data, robot, tuning)
        except (ValueError, TypeError, KeyError) as exc:  # ConfigError is a ValueError
            log.warning("ignoring state file %s: %s", path, exc)
            return None
        end = run.end()
        if end is not None and t - run.t0 > end:
            log.info("persisted run ended %.1f s ago; not resuming", t - run.t0 - end)
            return None
        if resume is False:
            log.info("persisted run not resumed (resume is off)")
            return None
        if resume is None:
            if data.get("clean_stop"):
                log.info("persisted run not resumed: the controller was stopped cleanly (--resume resumes it)")
                return None
            if data.get("stack", "") != self.stack_id:
                log.info("persisted run not resumed: it belongs to another stack (--resume resumes it)")
                return None
        return run

    def mark_clean_stop(self) -> None:
        """Mark the persisted run as cleanly stopped: only a crash is resumed by default."""
        if self.path is None:
            return
        data = read_state(self.path)
        if data is not None:
            write_state(self.path, {**data, "clean_stop": True})


__all__ = ["DEADMAN", "ESTOP", "IDLE", "RUNNING", "STATE_VERSION", "RunStore", "read_state", "write_state"]

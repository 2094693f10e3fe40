"""What the run machine tells the shell to do, and the messages it sends.

The machine answers each event with a list of actions: :class:`Publish` a message on a key,
:class:`Reply` to a query, :class:`Reject` an input (counted by the node), or :class:`StepSoon`
(hand the machine a :class:`~services.controller.run_machine.StepDue` event after ``delay_s``).
:class:`Outbox` builds the messages (sequence numbers, NaN-free fields) and holds back repeated
zero commands. No zenoh here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from wmr.conversions import finite, ref_to_msg, wheel_command_to_msg
from wmr.messages import CommandReply, ControllerStatusMsg, Message
from wmr.types import Pose, RefSample, WheelCommand

#: command reasons that carry the law's output; every other reason is a zero command
MOVING = ("track", "ramp")


@dataclass(frozen=True)
class Publish:
    key: str  #: the key's suffix under ``wmr/<robot>/``
    msg: Message


@dataclass(frozen=True)
class Reply:
    reply: CommandReply


@dataclass(frozen=True)
class Reject:
    key: str  #: the key's suffix
    reason: str


@dataclass(frozen=True)
class StepSoon:
    delay_s: float = 0.0  #: 0: after whatever else is waiting on the event loop


Action = Publish | Reply | Reject | StepSoon


class Outbox:
    """Collects one event's actions. ``min_gap_s``: repeats of the same zero command are sent
    at most once per this (a change of reason goes out at once)."""

    def __init__(self, min_gap_s: float) -> None:
        self.min_gap_s = min_gap_s
        self.actions: list[Action] = []
        self.seq = {"cmd": 0, "status": 0}
        self.last_cmd = (-math.inf, "")  #: monotonic time and reason of the newest command

    def take(self) -> list[Action]:
        out, self.actions = self.actions, []
        return out

    def add(self, action: Action) -> None:
        self.actions.append(action)

    def command(self, right: float, left: float, pose_stamp: float, reason: str, t: float, mono: float) -> None:
        if reason not in MOVING:
            last_t, last_reason = self.last_cmd
            if reason == last_reason and mono - last_t < self.min_gap_s:
                return
        self.last_cmd = (mono, reason)
        msg = wheel_command_to_msg(
            WheelCommand(right, left), stamp=t, seq=self.seq["cmd"], pose_stamp=pose_stamp, reason=reason
        )
        self.seq["cmd"] += 1
        self.add(Publish("wheels/cmd", msg))

    def status(self, t: float, fields: dict[str, Any], pose: Pose | None = None, **law: Any) -> None:
        """A status: ``fields`` (state, reason, run and pose fields) and the law's (e1, ...)."""
        numbers: dict[str, Any] = {k: finite(v) if isinstance(v, float) else v for k, v in {**fields, **law}.items()}
        if pose is not None:
            numbers.update(x=finite(pose.x), y=finite(pose.y), theta=finite(pose.theta))
        self.add(Publish("controller/status", ControllerStatusMsg(stamp=t, seq=self.seq["status"], **numbers)))
        self.seq["status"] += 1

    def reference(self, t: float, t_run: float, ref: RefSample, trajectory: str) -> None:
        self.add(Publish("reference", ref_to_msg(ref._replace(t=t_run), stamp=t, trajectory=trajectory)))


__all__ = ["MOVING", "Action", "Outbox", "Publish", "Reject", "Reply", "StepSoon", "finite"]

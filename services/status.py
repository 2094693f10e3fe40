"""``wmr status``: which services are alive and what the robot is doing, from another terminal.

Asks zenoh for the liveliness tokens under ``wmr/<robot>/alive/`` and listens for a moment to
the controller's status and the wheels. Exit status 0 when every expected service (by default
what ``wmr up`` starts, the dashboard included; ``--expect`` for another set) is alive, 1
otherwise, so scripts and health checks can use it.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from typing import Any

import msgspec
import zenoh

from services.common.client import open_client
from services.common.liveliness import alive_services
from services.common.node import DEFAULT_ROUTER
from services.common.stack import DEFAULT_SERVICES
from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import BridgeHealth, ControllerStatusMsg, Message, WheelCommandMsg, WheelState, decode


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmr status", description="Show the services and the robot's state.")
    p.add_argument("--robot", default=os.environ.get("WMR_ROBOT", "sim"))
    p.add_argument("--connect", default=os.environ.get("WMR_CONNECT", DEFAULT_ROUTER), help="router endpoint")
    p.add_argument(
        "--expect",
        default=",".join(DEFAULT_SERVICES),
        help="comma-separated services that should be alive (default: what `wmr up` starts, %(default)s)",
    )
    p.add_argument("--listen-s", type=float, default=0.6, help="how long to listen for state, s")
    p.add_argument("--watch", action="store_true", help="refresh every second until Ctrl-C")
    return p


def snapshot(session: zenoh.Session, robot: str, listen_s: float) -> dict[str, Any]:
    """Alive services and the newest controller status / wheel command / wheel state."""
    alive = alive_services(session, robot, timeout=1.0)
    latest: dict[str, Any] = {}
    lock = threading.Lock()

    def listener(suffix: str, kind: type[Message]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg: Message = decode(kind, sample.payload.to_bytes())
            except (msgspec.DecodeError, msgspec.ValidationError):
                return
            with lock:
                latest[suffix] = msg

        return session.declare_subscriber(keys.key(robot, suffix), on_sample)

    subs = [
        listener("controller/status", ControllerStatusMsg),
        listener("wheels/cmd", WheelCommandMsg),
        listener("wheels/state", WheelState),
        listener("bridge/health", BridgeHealth),
    ]
    time.sleep(listen_s)
    for s in subs:
        s.undeclare()
    with lock:
        return {"alive": alive, **latest}


def render(snap: dict[str, Any], expect: list[str], robot: str) -> str:
    now = time.time()
    lines = [f"robot {robot!r}"]
    names = sorted(set(expect) | snap["alive"])
    for n in names:
        mark = "alive" if n in snap["alive"] else "MISSING"
        lines.append(f"  {n:12s} {mark}")
    st = snap.get("controller/status")
    if st is not None:
        err = (st.e1**2 + st.e2**2) ** 0.5
        why = f" ({st.reason})" if st.reason else ""
        lines.append(
            f"controller: {st.state}{why}; {st.controller or '-'} on {st.trajectory or '-'}, "
            f"t_run {st.t_run:.1f} s, |e| {err * 1000:.1f} mm, pose age {st.pose_age * 1000:.0f} ms"
        )
        if st.run_id:
            lines.append(f"run: {st.run_id!r} started by {st.origin or 'an unnamed client'}")
        lines.append(
            f"poses refused: {st.poses_refused} before the estimator"
            + (f" (newest: {st.pose_refusal})" if st.pose_refusal else "")
            + f", {st.poses_rejected} by its gate, {st.poses_too_old} too old"
        )
    else:
        lines.append("controller: no status heard")
    cmd = snap.get("wheels/cmd")
    if cmd is not None:
        lines.append(
            f"command: right {cmd.right:+.2f} left {cmd.left:+.2f} rad/s ({cmd.reason}, {now - cmd.stamp:.2f} s ago)"
        )
    ws = snap.get("wheels/state")
    if ws is not None:
        lines.append(
            f"wheels: set-point {ws.setpoint_right:+.2f}/{ws.setpoint_left:+.2f}, measured "
            f"{ws.right:+.2f}/{ws.left:+.2f} rad/s, source {ws.command_source}"
        )
    h = snap.get("bridge/health")
    if h is not None:
        lines.append(
            f"serial link: {h.state}{f' ({h.error})' if h.error else ''}, rtt {h.rtt_ms:.1f} ms, "
            f"{h.reconnects} reconnect(s), {h.crc_errors} CRC error(s), {h.watchdog_trips} watchdog trip(s), "
            f"{h.feedback_rejected} feedback frame(s) rejected"
            + (f" (newest: {h.last_feedback_rejection})" if h.last_feedback_rejection else "")
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    expect = [keys.service_name(s) for s in a.expect.split(",") if s]
    try:
        session = open_client(a.connect)
    except ConfigError as exc:
        print(f"wmr status: {exc}", file=sys.stderr)
        return 2
    try:
        while True:
            snap = snapshot(session, a.robot, a.listen_s)
            text = render(snap, expect, a.robot)
            print(("\x1b[H\x1b[J" if a.watch and sys.stdout.isatty() else "") + text, flush=True)
            ok = all(n in snap["alive"] for n in expect)
            if not a.watch:
                return 0 if ok else 1
            time.sleep(max(0.0, 1.0 - a.listen_s))
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())

"""One live run through the running stack: ``wmr experiment --live``, ``wmr campaign run --live``
and the dashboard's load test all run a :class:`LiveRun`.

In simulation it first sets the simulator's disturbance and payload and resets the robot to
the run's initial pose; on hardware (no simulator alive) the command line says where to
place the robot. It records every key to ``run.mcap`` in the output folder while the run
lasts, then writes the same files as the offline command (config.json, metrics.json,
timeseries.csv, report.png) from what was on the wire. Ctrl-C stops the run and still writes
what was recorded. What the run shows as it goes is its caller's: :class:`RunEvents`
(:class:`TerminalEvents` on a terminal, the dashboard's own for its page).
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import math
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np
import zenoh

from services.common import liveliness
from services.common.client import query_sync
from wmr import keys
from wmr.config import Resolved, initial_pose
from wmr.conversions import pose_from_status, pose_from_truth, wheel_speeds_from_state
from wmr.errors import ConfigError
from wmr.experiment import default_title, staged_dir, write_run_files
from wmr.messages import (
    BridgeHealth,
    CommandReply,
    ControllerStatusMsg,
    Message,
    PoseMsg,
    Reference,
    ResetPose,
    SetDisturbance,
    SetPayload,
    SimTruth,
    StartRequest,
    StopRequest,
    WheelCommandMsg,
    WheelState,
    decode,
)
from wmr.metrics import compute_metrics
from wmr.model import h_matrix, slip_disturbance, tracking_error
from wmr.sim import COLUMNS, RunResult
from wmr.types import Pose

if TYPE_CHECKING:
    pass

LIVE_END_MARGIN_S = 1.0  #: s the controller's own end of a run comes after the script's stop
OUTAGE_GRACE_S = 10.0  #: default: how long the controller or the bridge may be away before the run ends, s
#: services without which the robot cannot be driven: the run ends when one stays away too long
ESSENTIAL = ("controller", "motor-bridge")
EXIT_FAULT = 3  #: exit code of a live run ended early: a service or the router gone, or another start replaced it
EXIT_STRICT = 4  #: exit code under --strict when the run had outages, deadman time, reconnects or refusals

WATCHED: dict[str, type[Message]] = {
    "pose": PoseMsg,
    "wheels/cmd": WheelCommandMsg,
    "wheels/state": WheelState,
    "controller/status": ControllerStatusMsg,
    "reference": Reference,
    "sim/truth": SimTruth,
    "bridge/health": BridgeHealth,
}


class Collector:
    """Keeps every valid message of the watched keys, in arrival order (thread-safe)."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.lock = threading.Lock()
        self.items: dict[str, list[Any]] = {k: [] for k in WATCHED}
        self.arrival: dict[str, float] = {}  #: monotonic time the newest message of each key came
        self.subs = [self._sub(session, robot, k, t) for k, t in WATCHED.items()]

    def _sub(self, session: zenoh.Session, robot: str, suffix: str, kind: type[Message]) -> Any:
        bucket = self.items[suffix]

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(kind, sample.payload.to_bytes())
            except (msgspec.DecodeError, msgspec.ValidationError):
                return
            with self.lock:
                bucket.append(msg)
                self.arrival[suffix] = time.monotonic()

        return session.declare_subscriber(keys.key(robot, suffix), on_sample)

    def close(self) -> dict[str, list[Any]]:
        for s in self.subs:
            s.undeclare()
        with self.lock:
            return {k: list(v) for k, v in self.items.items()}


@dataclass
class Outage:
    """A service's liveliness token went away (and maybe came back)."""

    service: str
    since: float  #: wall time it went away
    until: float | None = None  #: wall time it came back (None: it did not, before the run ended)

    def to_dict(self, t0: float) -> dict[str, Any]:
        return {
            "service": self.service,
            "at_t_run_s": round(self.since - t0, 3),
            "duration_s": round(self.until - self.since, 3) if self.until is not None else None,
        }


@dataclass
class StackWatch:
    """Which services of the robot are alive during a live run, from their liveliness tokens
    (zenoh tells of a token's end as soon as its session closes: a crash, a kill or the loss
    of the router). ``poll`` returns the lines to print since the previous call."""

    session: zenoh.Session
    robot: str
    alive: set[str] = field(default_factory=set)
    outages: list[Outage] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    events: list[tuple[float, str, bool]] = field(default_factory=list)

    def __post_init__(self) -> None:
        def on_change(name: str, up: bool) -> None:  # zenoh thread
            with self.lock:
                self.events.append((time.time(), name, up))

        self.sub = liveliness.watch(self.session, self.robot, on_change)

    def poll(self, t0: float) -> list[str]:
        with self.lock:
            events, self.events = self.events, []
        lines = []
        for at, name, up in events:
            if up and name not in self.alive:
                self.alive.add(name)
                for o in self.outages:
                    if o.service == name and o.until is None:
                        o.until = at
                        lines.append(f"wmr: {name} is back after {at - o.since:.1f} s (t_run = {at - t0:.1f} s)")
            elif not up and name in self.alive:
                self.alive.discard(name)
                self.outages.append(Outage(name, at))
                lines.append(f"wmr: {name} disappeared at t_run = {at - t0:.1f} s")
        return lines

    def gone_too_long(self, now: float, grace: float) -> str:
        """Why the run cannot go on ("" while it can): every service gone at once (the router or
        `wmr up` stopped), or an essential one away for longer than ``grace``."""
        open_ = [o for o in self.outages if o.until is None]
        if open_ and not self.alive:
            return "the whole stack disappeared (the router or `wmr up` stopped)"
        for o in open_:
            if o.service in ESSENTIAL and now - o.since > grace:
                return f"{o.service} disappeared and did not come back within {grace:g} s"
        return ""

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()


def fault_figures(got: dict[str, list[Any]], t0: float, outages: list[Outage]) -> dict[str, Any]:
    """What went wrong during the run, for metrics.json: outages, time in deadman, serial link
    reconnects and the poses the controller refused (gate, source, stamps)."""
    statuses = [s for s in got["controller/status"] if s.stamp >= t0]
    deadman = 0.0
    for a, b in itertools.pairwise(statuses):
        if a.state == "deadman":
            deadman += max(b.stamp - a.stamp, 0.0)
    health = [h for h in got["bridge/health"] if h.stamp >= t0]
    reconnects = (max(h.reconnects for h in health) - min(h.reconnects for h in health)) if health else 0
    first = statuses[0] if statuses else None
    last = statuses[-1] if statuses else None
    gate = (last.poses_rejected - first.poses_rejected) if first and last else 0
    refused = (last.poses_refused - first.poses_refused) if first and last else 0
    return {
        "outages": [o.to_dict(t0) for o in outages],
        "deadman_s": round(deadman, 3),
        "bridge_reconnects": max(reconnects, 0),
        "gate_rejections": max(gate, 0),
        "poses_refused": max(refused, 0),
    }


def fault_lines(metrics: dict[str, Any]) -> list[str]:
    """The faults a run had, one line each (empty: none)."""
    out = []
    for o in metrics.get("outages", []):
        dur = f"{o['duration_s']:.1f} s" if o["duration_s"] is not None else "not back"
        out.append(f"outage: {o['service']} at t_run = {o['at_t_run_s']:.1f} s, {dur}")
    if metrics.get("deadman_s"):
        out.append(f"deadman: wheels zeroed for {metrics['deadman_s']:.2f} s in all")
    if metrics.get("bridge_reconnects"):
        out.append(f"serial link: {metrics['bridge_reconnects']} reconnect(s)")
    if metrics.get("gate_rejections"):
        out.append(f"estimator gate: {metrics['gate_rejections']} camera pose(s) refused")
    if metrics.get("poses_refused"):
        out.append(f"pose provenance: {metrics['poses_refused']} pose(s) refused (source, stamp or sequence)")
    return out


def rows_from_wire(rs: Resolved, got: dict[str, list[Any]], t0: float) -> np.ndarray:
    """One row per controller step (a status that answered a pose), columns :data:`COLUMNS`."""
    r, b = rs.cfg.robot.r, rs.cfg.robot.b
    poses = {p.stamp: p for p in got["pose"]}
    cmds = {c.pose_stamp: c for c in got["wheels/cmd"] if c.pose_stamp}
    truth = sorted(got["sim/truth"], key=lambda m: m.stamp)
    truth_t = [m.stamp for m in truth]
    states = sorted(got["wheels/state"], key=lambda m: m.stamp)
    state_t = [m.stamp for m in states]
    rows = []
    for st in got["controller/status"]:
        # The pose the step used: the estimate the status carries, or (no estimator, and
        # recordings from before it) the camera pose the step answered.
        if st.state != "running" or st.pose_stamp not in cmds or not (st.estimator or st.pose_stamp in poses):
            continue
        pose = pose_from_status(st) if st.estimator else poses[st.pose_stamp]
        cmd = cmds[st.pose_stamp]
        t_run = st.pose_stamp - t0
        ref = rs.trajectory.sample(t_run)
        tr = _truth_at(truth, truth_t, st.pose_stamp)
        ws = _at(states, state_t, st.pose_stamp)
        if tr is not None:
            true_pose = pose_from_truth(tr)
            gd_r, gd_l, eta = tr.gamma_dot_right, tr.gamma_dot_left, tr.eta_dot
            w_r, w_l, payload = tr.right, tr.left, tr.payload_kg
        else:  # hardware: no ground truth, the measured pose stands in for it
            true_pose = Pose(pose.x, pose.y, pose.theta)
            gd_r = gd_l = eta = 0.0
            w_r, w_l = wheel_speeds_from_state(ws) if ws else (0.0, 0.0)
            payload = rs.cfg.load_kg
        te1, te2, _, _ = tracking_error(true_pose, ref)
        d1, d2 = slip_disturbance(te1, te2, gd_r, gd_l, eta, b)
        speed = r * (w_r + w_l) / 2 + (gd_r + gd_l) / 2
        yaw = r * (w_r - w_l) / (2 * b) + (gd_r - gd_l) / (2 * b)
        h11, h12, h21, h22 = h_matrix(te1, te2, r, b)
        hv1 = h11 * cmd.right + h12 * cmd.left
        hv2 = h21 * cmd.right + h22 * cmd.left
        dl1 = yaw * te2 - speed - hv1
        dl2 = -yaw * te1 - eta - hv2
        limit = rs.cfg.robot.wheel_speed_limit
        sat = st.saturated or max(abs(cmd.right), abs(cmd.left)) >= limit - 1e-9
        u_r, u_l = (ws.voltage_right, ws.voltage_left) if ws else (0.0, 0.0)
        rows.append(
            (
                t_run, pose.x, pose.y, pose.theta, ref.x, ref.y, ref.vx, ref.vy,
                st.e1, st.e2, st.e1_used, cmd.right, cmd.left, w_r, w_l,
                st.dhat1, st.dhat2, d1, d2, dl1, dl2,
                true_pose.x, true_pose.y, true_pose.theta, math.hypot(te1, te2), u_r, u_l, float(sat), payload,
                ref.ax, ref.ay,
                st.pose_age, ws.right if ws else 0.0, ws.left if ws else 0.0,
                st.slip_v, st.slip_w, st.slip_lat,
                (gd_r + gd_l) / 2.0, (gd_r - gd_l) / (2.0 * b), eta,
                float(st.poses_rejected), float(st.estimator_reinits),
            )
        )  # fmt: skip
    rows.sort(key=lambda row: row[0])
    return np.array(rows, dtype=float).reshape(-1, len(COLUMNS))


def camera_figures(statuses: list[Any], t0: float) -> dict[str, Any]:
    """What the controller measured of the camera during the run: the median latency (arrival
    minus capture) and the estimator's gate refusals and re-initialisations."""
    run = [s for s in statuses if s.state == "running" and s.stamp >= t0]
    lat = sorted(s.pose_latency for s in run if s.pose_latency > 0)
    return {
        "estimator": run[-1].estimator if run else "",
        "pose_latency_s": lat[len(lat) // 2] if lat else None,
        "poses_rejected": max((s.poses_rejected for s in run), default=0),
        "estimator_reinits": max((s.estimator_reinits for s in run), default=0),
    }


def _truth_at(truth: list[Any], stamps: list[float], t: float) -> Any:
    """The ground truth at ``t``: the pose interpolated between the samples either side (at
    100 Hz the newest one before ``t`` is up to 10 ms old, 1 mm of motion at 0.1 m/s), the
    rest from the one before. None if there is no truth."""
    i = bisect.bisect_right(stamps, t)
    if not truth:
        return None
    if i == 0 or i == len(truth):
        return truth[max(i - 1, 0)]
    a, b = truth[i - 1], truth[i]
    span = b.stamp - a.stamp
    if not span > 0.0 or b.t_sim < a.t_sim:  # a reset between them: do not blend across it
        return a
    f = (t - a.stamp) / span
    dth = math.remainder(b.theta - a.theta, 2.0 * math.pi)
    return msgspec.structs.replace(a, x=a.x + f * (b.x - a.x), y=a.y + f * (b.y - a.y), theta=a.theta + f * dth)


def _at(items: list[Any], stamps: list[float], t: float) -> Any:
    """The newest item stamped at or before ``t`` (or the first one), None if there are none."""
    if not items:
        return None
    i = bisect.bisect_right(stamps, t) - 1
    return items[max(i, 0)]


def check_stack(session: zenoh.Session, robot: str, connect: str) -> bool:
    """Raise ConfigError unless a controller is alive; True when a simulator is too."""
    alive = liveliness.alive_services(session, robot)
    if "controller" not in alive:
        raise ConfigError(
            f"no controller alive for robot {robot!r} at {connect} (alive: {sorted(alive) or 'none'}); "
            "start the stack with `wmr up`"
        )
    return "simulator" in alive


def controller_busy(session: zenoh.Session, robot: str, wait_s: float = 0.6) -> ControllerStatusMsg | None:
    """The controller's status if it is in a run (running, or stopped by its deadman), else None.

    The controller publishes its status at least at 10 Hz, so ``wait_s`` sees one."""
    seen: list[ControllerStatusMsg] = []

    def on_sample(sample: zenoh.Sample) -> None:
        with contextlib.suppress(msgspec.DecodeError, msgspec.ValidationError):
            seen.append(decode(ControllerStatusMsg, sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.key(robot, "controller/status"), on_sample)
    try:
        deadline = time.monotonic() + wait_s
        while not seen and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        sub.undeclare()
    return seen[-1] if seen and seen[-1].state in ("running", "deadman") else None


def run_events(statuses: list[ControllerStatusMsg], t0: float) -> tuple[int, float | None]:
    """(deadman trips, t_run at which the run was replaced by another start or None) from the
    controller's statuses since ``t0``."""
    trips, replaced, last = 0, None, None
    for st in statuses:
        if st.stamp < t0:
            continue
        if last is not None:
            if st.state == "deadman" and last.state != "deadman":
                trips += 1
            if replaced is None and st.t_run < last.t_run - 0.5 and st.state in ("running", "deadman"):
                replaced = last.t_run  # t_run started again from 0: somebody else's start
        last = st
    return trips, replaced


class RunEvents:
    """What a live run tells its caller as it goes, and the few things it asks of it.

    The defaults do nothing (and title the report as the offline command does); the terminal
    (:class:`TerminalEvents`) and the dashboard's load test override what they show. The
    methods are called on the thread that runs the :class:`LiveRun`.
    """

    def replied(self, suffix: str, reply: CommandReply) -> None:
        """A command of the run was answered (the start's check only when it is refused)."""

    def may_replace(self, busy: ControllerStatusMsg) -> bool:
        """Whether the run that is going (``busy``) may be replaced without ``replace`` set."""
        return False

    def started(self, t0: float, detail: dict[str, Any]) -> None:
        """The controller took the start (its reply's ``detail``): the run's t = 0 is ``t0``."""

    def tick(self, elapsed: float) -> None:
        """Called about every 0.2 s while the run goes."""

    def say(self, line: str) -> None:
        """A line for the person running it (an outage, a note on the figures)."""

    def finishing(self, interrupted: bool, ran_s: float) -> None:
        """The wait is over (the run is stopped next, then its files are written)."""

    def title(self, rs: Resolved, metrics: dict[str, Any]) -> str:
        """The report's title."""
        return default_title(rs.cfg, live=True)


@dataclass
class Recording:
    """What listens while a run lasts: the recorder (run.mcap), the collector and the liveliness watch."""

    recorder: Any
    collector: Collector
    watch: StackWatch

    def close(self) -> dict[str, list[Any]]:
        self.watch.close()
        got = self.collector.close()
        self.recorder.close()
        return got


@dataclass
class LiveRun:
    """One run through the running stack into ``out``: run.mcap and the offline command's files.

    The steps, in the order :meth:`run` takes them: :meth:`check` (a run already going, the
    controller's check of the start), :meth:`prepare` (in simulation: the disturbance, the
    payload and the reset to the run's initial pose), :meth:`record`, :meth:`start`,
    :meth:`wait`, :meth:`stop`, then :func:`live_results` (the metrics) and the files.

    The run carries an id and ``origin``; its stop names it, so a stop never ends somebody
    else's run. The controller ends the run by itself :data:`LIVE_END_MARGIN_S` after the
    wait would: a crashed client does not leave the robot driving. The run follows the
    stack's liveliness: a service that disappears is said at once, and the run ends
    (``interrupted``, with ``interrupt_cause``) when the whole stack is gone, the controller
    or the bridge stays away longer than ``grace_s``, another start replaces it, or (with
    ``follow_stops``) the controller leaves it (a Stop or an E-STOP from elsewhere). Ctrl-C
    (or :attr:`cancel`) stops it. In every case what was recorded is kept and the files are
    written.
    """

    session: zenoh.Session
    robot: str
    rs: Resolved
    out: Path
    simulated: bool
    connect: str = ""
    force: bool = False
    report: bool = True
    replace: bool = False
    origin: str = "script"
    grace_s: float = OUTAGE_GRACE_S
    follow_stops: bool = False  #: end the run when the controller leaves it (stopped or e-stopped elsewhere)
    period: float | None = None  #: one loop of the trajectory, for ``per_loop`` in the metrics (None: none)
    extra: dict[str, Any] = field(default_factory=dict)  #: more figures for metrics.json
    source: str = ""  #: who ran it, for config.json's ``live`` (empty: left out)
    events: RunEvents = field(default_factory=RunEvents)
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    cancel: threading.Event = field(default_factory=threading.Event)  #: set from any thread: end the run now
    t0: float = 0.0

    def request(self) -> StartRequest:
        cfg = self.rs.cfg
        return StartRequest(
            trajectory=cfg.trajectory,
            # The resolved parameters: a waypoint file is sent as its t, x, y (the controller reads no files).
            trajectory_params={k: v for k, v in self.rs.trajectory.params().items() if k != "name"},
            controller=cfg.controller,
            controller_params=dict(cfg.controller_params),
            duration_s=cfg.duration + LIVE_END_MARGIN_S,
            replace=self.replace,
            run_id=self.run_id,
            origin=self.origin,
        )

    def ask(self, suffix: str, req: Message, note: bool = True) -> dict[str, Any]:
        """Send one command; its reply's detail, or ConfigError if it is refused."""
        reply = query_sync(self.session, keys.key(self.robot, suffix), req, timeout=3.0)
        if note or not reply.ok:
            self.events.replied(suffix, reply)
        if not reply.ok:
            raise ConfigError(f"{keys.key(self.robot, suffix)} refused: {reply.error}")
        return reply.detail

    def check(self) -> None:
        """ConfigError if a run is going (and may not be replaced) or the controller refuses the start."""
        busy = None if self.replace else controller_busy(self.session, self.robot)
        if busy is not None and not self.events.may_replace(busy):
            who = f"run {busy.run_id!r} started by {busy.origin or 'another client'}, " if busy.run_id else ""
            raise ConfigError(
                f"robot {self.robot!r} is already in a run ({who}{busy.trajectory} with {busy.controller}, t_run = "
                f"{busy.t_run:.0f} s): wait for it to end, stop it (the dashboard's Stop), or pass --replace"
            )
        self.replace = self.replace or busy is not None
        # The controller checks the start first (an e-stop, a bad gain): a refused run moves nothing.
        self.ask("controller/start", msgspec.structs.replace(self.request(), check=True), note=False)

    def prepare(self) -> None:
        """In simulation: the run's disturbance and payload, and the robot at its initial pose."""
        cfg = self.rs.cfg
        if self.simulated:
            pose0 = initial_pose(self.rs.trajectory, cfg.initial_offset)
            self.ask("sim/disturbance", SetDisturbance(profile=self.rs.profile.to_dict()))
            self.ask("sim/payload", SetPayload(mass_kg=cfg.load_kg))
            self.ask("sim/reset", ResetPose(x=pose0.x, y=pose0.y, theta=pose0.theta))
        if cfg.pose_noise_m or cfg.pose_noise_rad or cfg.pose_latency_s:
            self.events.say("note: pose noise and latency are the simulator's settings in a live run")

    def record(self, folder: Path) -> Recording:
        from services.common.recording import Recorder

        recorder = Recorder(folder / "run.mcap", self.robot)
        recorder.attach(self.session)
        return Recording(recorder, Collector(self.session, self.robot), StackWatch(self.session, self.robot))

    def start(self, rec: Recording) -> float:
        """Start the run (the subscriptions given time to reach the router first); its t0."""
        time.sleep(0.2)
        detail = self.ask("controller/start", self.request())
        self.t0 = float(detail.get("t0", time.time()))
        rec.watch.poll(self.t0)  # the services alive at the start
        self.events.started(self.t0, detail)
        return self.t0

    def wait(self, rec: Recording) -> str:
        """Until the run's duration is over or it cannot go on; why it ended early ("" if it did not)."""
        t0, grace, ev = self.t0, self.grace_s, self.events
        started, silent_said = time.monotonic(), False
        try:
            while (elapsed := time.time() - t0) < self.rs.cfg.duration:
                ev.tick(elapsed)
                for line in rec.watch.poll(t0):
                    ev.say(line)
                # The controller's status comes at 10 Hz or more: a second without one is
                # said at once (a lost router is seen this way before its lease runs out).
                silent = time.monotonic() - rec.collector.arrival.get("controller/status", started)
                if silent > 1.0 and not silent_said:
                    ev.say(f"wmr: no controller status for {silent:.1f} s (t_run = {elapsed:.1f} s)")
                    silent_said = True
                elif silent < 1.0:
                    silent_said = False
                cause = (
                    rec.watch.gone_too_long(time.time(), grace)
                    or replaced_by(rec.collector, self.run_id, t0)
                    or (f"no controller status for {grace:g} s" if silent > grace else "")
                    or ("cancelled" if self.cancel.is_set() else "")
                )
                left = left_by(rec.collector, t0) if self.follow_stops and not cause else None
                if left is not None:
                    if left.reason.startswith("run finished"):
                        return ""  # the controller's own end (a waypoint path's last point): not an interruption
                    cause = f"the controller left the run ({left.state}: {left.reason or 'no reason given'})"
                if cause:
                    ev.say(f"wmr: ending the run: {cause}")
                    return cause
                self.cancel.wait(0.2)
        except KeyboardInterrupt:
            return "Ctrl-C"
        return ""

    def stop(self, rec: Recording, cause: str) -> None:
        """Stop our run, unless the stack is gone or the run is already over (stopped or e-stopped)."""
        if cause.startswith("the whole stack") or left_by(rec.collector, self.t0) is not None:
            return
        try:
            reply = query_sync(
                self.session, keys.key(self.robot, "controller/stop"), StopRequest(run_id=self.run_id), timeout=3.0
            )
            self.events.replied("controller/stop", reply)
            if not reply.ok:
                self.events.say(f"wmr: controller/stop: {reply.error}")
        except Exception as exc:  # the stack may be gone: keep what was recorded all the same
            self.events.say(f"wmr: could not stop the run ({exc}); the controller ends it by itself")

    def run(self) -> dict[str, Any]:
        """All the steps; the run's metrics. Raises ConfigError if the stack refuses a request
        before the start, or if a run is already going and may not be replaced (nothing is
        reset or started then)."""
        self.check()
        self.prepare()
        with staged_dir(self.out, self.force) as tmp:
            rec = self.record(tmp)
            try:
                self.start(rec)
            except BaseException:
                rec.close()
                raise
            cause = self.wait(rec)
            self.events.finishing(bool(cause), time.time() - self.t0)
            self.stop(rec, cause)
            time.sleep(0.1)
            rec.watch.poll(self.t0)
            got = rec.close()
            run, metrics, config = live_results(self, got, rec.watch.outages, cause)
            title = self.events.title(self.rs, metrics) if self.report else None
            write_run_files(tmp, config, run, metrics, self.rs.cfg.settle_s, title)
        return metrics


def live_results(
    lr: LiveRun, got: dict[str, list[Any]], outages: list[Outage], cause: str
) -> tuple[RunResult, dict[str, Any], dict[str, Any]]:
    """The run's rows, metrics and config (for config.json) from what was on the wire."""
    cfg, t0, run_id, say = lr.rs.cfg, lr.t0, lr.run_id, lr.events.say
    ours = [st for st in got["controller/status"] if st.run_id in ("", run_id)]
    data = rows_from_wire(lr.rs, {**got, "controller/status": ours}, t0)
    wall = max(time.time() - t0, 1e-9)
    run = RunResult(data, wall, bool(np.isfinite(data[:, : COLUMNS.index("saturated")]).all()), {}, period=lr.period)
    metrics = compute_metrics(run, cfg.settle_s, cfg.robot.wheel_speed_limit)
    metrics["real_time_factor"] = metrics["sim_time_s"] / wall
    trips, replaced = run_events(ours, t0)
    metrics["deadman_trips"] = trips
    if cause.startswith("replaced"):
        replaced = replaced if replaced is not None else round(time.time() - t0, 1)
    metrics["replaced_at_t_run_s"] = replaced
    metrics["interrupted"] = bool(cause)
    metrics["interrupt_cause"] = cause or None
    metrics["run_id"] = run_id
    metrics["pose_rate_hz"] = len(got["pose"]) / wall
    metrics.update(fault_figures(got, t0, outages))
    if trips:
        say(
            f"note: the controller's deadman zeroed the wheels {trips} time(s) (poses later than its "
            "limit: a stalled camera, tracker or machine); see the controller's log"
        )
    metrics.update(camera_figures(got["controller/status"], t0))
    metrics.update(lr.extra)
    rate = metrics["steps"] / max(metrics["sim_time_s"], 1e-9)
    if not cause and abs(rate - cfg.control_hz) > 0.1 * cfg.control_hz:
        say(
            f"note: the controller stepped at {rate:.1f} Hz, not the configured {cfg.control_hz:g} Hz "
            f"(poses came at {metrics['pose_rate_hz']:.1f} Hz; with its estimator the controller steps "
            "once per wheel state, without it once per pose)"
        )
    live = {"robot": lr.robot, "connect": lr.connect, "simulated": lr.simulated, "t0": t0, "run_id": run_id}
    if lr.source:
        live["source"] = lr.source
    return run, metrics, {**lr.rs.to_dict(), "live": live}


def left_by(collector: Collector, t0: float) -> ControllerStatusMsg | None:
    """The controller's newest status if it shows that the run is over (stopped, e-stopped or
    finished by the controller), None while it runs (or no status since the start came)."""
    with collector.lock:
        statuses = collector.items["controller/status"][-3:]
    st = statuses[-1] if statuses else None
    if st is None or st.stamp < t0 + 0.3 or st.state in ("running", "deadman"):
        return None
    return st


def replaced_by(collector: Collector, run_id: str, t0: float) -> str:
    """Why the run is over because another start replaced it ("" while it is ours)."""
    with collector.lock:
        statuses = collector.items["controller/status"][-3:]
    for st in reversed(statuses):
        if st.stamp < t0 + 0.3 or st.state not in ("running", "deadman"):
            continue
        if st.run_id and st.run_id != run_id:
            who = f" started by {st.origin}" if st.origin else ""
            return f"replaced by run {st.run_id!r}{who}"
        return ""
    return ""

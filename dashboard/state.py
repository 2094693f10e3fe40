"""What the dashboard knows, as plain Python: no zenoh, no viser, no threads.

:class:`DashboardState` is fed the wire messages (on the asyncio loop, one at a time) and keeps
ring buffers of the last :data:`HISTORY_S` seconds, the newest of everything, the run being
tracked (its trajectory rebuilt with :func:`wmr.trajectories.make_trajectory` so the path can be
drawn), the services' liveliness, the replies to commands and the per-loop accounting of a load
test. The viser layer (:mod:`dashboard.ui`) only reads it, at a fixed rate.

Times are wall-clock seconds since the epoch (the messages' ``stamp``), like everywhere else.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wmr.config import initial_pose
from wmr.conversions import pose_from_truth
from wmr.messages import (
    BridgeHealth,
    CameraStats,
    CommandReply,
    ControllerStatusMsg,
    PoseMsg,
    Reference,
    SimTruth,
    WheelCommandMsg,
    WheelState,
)
from wmr.model import slip_disturbance, tracking_error
from wmr.params import RobotParams
from wmr.trajectories import Trajectory, Waypoints, make_trajectory

HISTORY_S = 120.0  #: longest chart window, s
RATE_SPAN = 10  #: poses used for the instantaneous pose rate
PATH_SAMPLES = 400  #: points of the drawn reference path
SERVICES = ("simulator", "vision", "controller", "motor-bridge")  #: shown even when absent
REF_TRACE_MAX = 4000  #: reference points kept to draw a path whose parameters are unknown


class Ring:
    """The last ``capacity`` rows of ``width`` floats, oldest first on read (column 0 = time)."""

    def __init__(self, capacity: int, width: int) -> None:
        if capacity < 1 or width < 1:
            raise ValueError("capacity and width must be >= 1")
        self.capacity = capacity
        self.width = width
        self._data = np.zeros((capacity, width))
        self._next = 0
        self.count = 0  #: rows held (<= capacity)
        self.total = 0  #: rows ever appended

    def append(self, *row: float) -> None:
        if len(row) != self.width:
            raise ValueError(f"row of {len(row)} values, ring holds {self.width}")
        self._data[self._next] = row
        self._next = (self._next + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)
        self.total += 1

    def clear(self) -> None:
        self._next = 0
        self.count = 0

    def rows(self) -> np.ndarray:
        """All rows held, oldest first, shape (count, width) (a copy)."""
        if self.count < self.capacity:
            return self._data[: self.count].copy()
        return np.concatenate((self._data[self._next :], self._data[: self._next]))

    def since(self, t: float) -> np.ndarray:
        """Rows with time >= ``t`` (times are assumed to grow)."""
        rows = self.rows()
        if rows.shape[0] == 0:
            return rows
        return rows[np.searchsorted(rows[:, 0], t, side="left") :]

    def last(self) -> np.ndarray | None:
        if self.count == 0:
            return None
        return self._data[(self._next - 1) % self.capacity].copy()

    def __len__(self) -> int:
        return self.count


def resample(rows: np.ndarray, grid: np.ndarray, max_gap: float) -> list[np.ndarray]:
    """Columns 1.. of ``rows`` linearly interpolated at the times ``grid``; NaN where the nearest
    sample is further than ``max_gap`` s away (no data there: a gap, not a flat line)."""
    n_cols = rows.shape[1] - 1 if rows.ndim == 2 and rows.shape[1] > 0 else 0
    if rows.shape[0] == 0:
        return [np.full(grid.shape, np.nan) for _ in range(n_cols)]
    t = rows[:, 0]
    i = np.clip(np.searchsorted(t, grid), 1, max(t.size - 1, 1))
    near = np.minimum(np.abs(grid - t[i - 1]), np.abs(grid - t[np.minimum(i, t.size - 1)]))
    gap = near > max_gap
    out = []
    for c in range(1, rows.shape[1]):
        y = np.interp(grid, t, rows[:, c]) if t.size > 1 else np.full(grid.shape, rows[0, c])
        y[gap] = np.nan
        out.append(y)
    return out


def tidy(x: np.ndarray, series: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Chart data uPlot can scale: it takes the first value of each series as the start of its
    range search, so a leading NaN (viser sends float64, there is no null) blanks the chart.

    Every row is kept, so that every chart spans the whole window (x follows the data, see
    :func:`dashboard.charts.scales`). A series whose data starts later gets its first finite
    value in the first row, an isolated point that draws nothing and does not change the range;
    a series with no data at all gets the first value of another series there."""
    finite = [np.isfinite(y) for y in series]
    if not any(f.any() for f in finite):
        return (x[-1:], *(np.zeros(1) for _ in series))
    out = [y.copy() for y in series]
    ref = next(y[int(np.argmax(f))] for y, f in zip(series, finite, strict=True) if f.any())
    for y, f in zip(out, finite, strict=True):
        if not np.isfinite(y[0]):
            y[0] = y[int(np.argmax(f))] if f.any() else ref
    return (x, *out)


def time_grid(now: float, window_s: float, points: int) -> np.ndarray:
    """``points`` times ending at ``now``, on multiples of window/points (so a scrolling chart's
    samples stay put from frame to frame instead of shimmering)."""
    dt = window_s / points
    end = math.floor(now / dt) * dt
    return end - dt * np.arange(points - 1, -1, -1)


def rate_hz(stamps: np.ndarray) -> float:
    """Mean rate of the events stamped ``stamps`` (s, ascending): (n - 1) / span; 0 if < 2."""
    if stamps.size < 2:
        return 0.0
    span = float(stamps[-1] - stamps[0])
    return (stamps.size - 1) / span if span > 0 else 0.0


@dataclass
class LoopStats:
    """Per-loop RMS and max of |e| while a run goes round a periodic trajectory.

    Loop k covers run time [k T, (k + 1) T), like :func:`wmr.metrics.compute_metrics`'s
    ``per_loop`` (which the final summary uses, on the true error)."""

    period: float
    loops: int
    sumsq: list[float] = field(default_factory=list)
    n: list[int] = field(default_factory=list)
    peak: list[float] = field(default_factory=list)
    t_run: float = 0.0  #: newest run time seen, s

    def add(self, t_run: float, e: float) -> None:
        if not (math.isfinite(t_run) and math.isfinite(e)) or t_run < 0:
            return
        self.t_run = max(self.t_run, t_run)
        k = int(t_run // self.period)
        if k >= self.loops:
            return
        while len(self.n) <= k:
            self.sumsq.append(0.0)
            self.n.append(0)
            self.peak.append(0.0)
        self.sumsq[k] += e * e
        self.n[k] += 1
        self.peak[k] = max(self.peak[k], abs(e))

    @property
    def current_loop(self) -> int:
        """1-based loop being run (``loops`` once past the end)."""
        return min(int(self.t_run // self.period) + 1, self.loops)

    @property
    def progress(self) -> float:
        """Fraction of all loops done, 0..1."""
        return min(max(self.t_run / (self.period * self.loops), 0.0), 1.0)

    def summary(self) -> list[dict[str, Any]]:
        return [
            {
                "loop": k + 1,
                "rms_error_m": math.sqrt(self.sumsq[k] / self.n[k]) if self.n[k] else math.nan,
                "max_error_m": self.peak[k] if self.n[k] else math.nan,
                "samples": self.n[k],
                "complete": self.t_run >= (k + 1) * self.period,
            }
            for k in range(len(self.n))
        ]


@dataclass
class RunInfo:
    """The run the controller is tracking, as far as the dashboard knows it."""

    trajectory: str
    t0: float
    params: dict[str, Any] = field(default_factory=dict)  #: resolved, with "name" (empty: unknown)
    controller: str = ""
    controller_params: dict[str, Any] = field(default_factory=dict)
    traj: Trajectory | None = None
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  #: (N, 2) x, y to draw
    version: int = 0  #: bumped whenever the path changes (the scene redraws it then)

    @property
    def period(self) -> float | None:
        return self.traj.period if self.traj is not None else None


@dataclass
class Preview:
    """The path chosen on the Run form before Start, and where a reset puts the robot."""

    trajectory: str
    path: np.ndarray  #: (N, 2) x, y
    start: tuple[float, float, float]  #: x, y, theta of the robot at a reset
    version: int = 0


def sample_path(traj: Trajectory, samples: int = PATH_SAMPLES) -> np.ndarray:
    """(N, 2) points of one loop of ``traj`` (or its whole span for waypoints)."""
    if isinstance(traj, Waypoints):
        t0, t1 = traj.t[0], traj.t[-1]
    else:
        period = traj.period
        t0, t1 = 0.0, (period if period is not None else 60.0)
    ts = np.linspace(t0, t1, samples)
    return traj.sample_many(ts)[:, :2]


@dataclass
class LoadTest:
    """A load test's configuration, progress and (at the end) results."""

    trajectory: str
    controller: str
    payload_kg: float
    disturbance: str
    loops: int
    duration_s: float
    phase: str = "preparing"  #: preparing, running, finishing, done, failed
    t0: float = 0.0
    stats: LoopStats | None = None
    message: str = ""
    interrupted: bool = False
    ran_s: float = 0.0  #: how long it ran (set when it ends)
    metrics: dict[str, Any] | None = None
    files: dict[str, str] = field(default_factory=dict)  #: kind -> path (mcap, report, metrics)
    folder: str = ""

    @property
    def active(self) -> bool:
        return self.phase in ("preparing", "running", "finishing")

    def loops_text(self) -> str:
        """ "2 loops", or "interrupted after 6.0 s of 2 loops (62.8 s)" for one stopped early."""
        loops = f"{self.loops} loop{'s' if self.loops != 1 else ''}"
        if not self.interrupted:
            return loops
        return f"interrupted after {self.ran_s:.1f} s of {loops} ({self.duration_s:.1f} s)"


#: s a command's reply stands for the controller's state until a newer status arrives
REPLY_STATE_S = 1.0


@dataclass
class Reply:
    command: str
    ok: bool
    error: str
    at: float
    detail: dict[str, Any] = field(default_factory=dict)


class DashboardState:
    """Everything the page shows, updated one message at a time."""

    def __init__(self, robot: RobotParams | None = None, history_s: float = HISTORY_S) -> None:
        self.robot = robot or RobotParams()
        self.history_s = history_s
        n30, n100 = int(history_s * 40), int(history_s * 110)  # room for a camera and the 100 Hz keys
        #: t, e1, e2, dhat1, dhat2, pose_age, estimated slip: speed, lateral (m/s), yaw (rad/s)
        self.status = Ring(n100, 9)
        self.poses = Ring(n30, 4)  #: t, x, y, theta
        self.pose_rate = Ring(n30, 2)  #: t, rate Hz
        self.cmds = Ring(n30 * 2, 3)  #: t, right, left
        self.latency = Ring(n100, 2)  #: t, camera latency the controller measured (arrival - capture), ms
        self.wheels = Ring(n100, 3)  #: t, right, left (measured)
        self.truth = Ring(n100, 4)  #: t, x, y, theta
        self.d_true = Ring(n100, 3)  #: t, d1, d2 (eq 8 at the true error)
        self.slip_true = Ring(n100, 4)  #: t, true slip: speed, lateral (m/s), yaw (rad/s)
        self.latest_status: ControllerStatusMsg | None = None
        self.latest_pose: PoseMsg | None = None
        self.latest_truth: SimTruth | None = None
        self.latest_cmd: WheelCommandMsg | None = None
        self.latest_wheels: WheelState | None = None
        self.latest_ref: Reference | None = None
        self.run: RunInfo | None = None
        self.ref_trace: deque[tuple[float, float]] = deque(maxlen=REF_TRACE_MAX)
        self.services: dict[str, bool] = dict.fromkeys(SERVICES, False)
        self.service_since: dict[str, float] = {}
        self.replies: deque[Reply] = deque(maxlen=20)
        self.load: LoadTest | None = None
        self.bridge: BridgeHealth | None = None  #: the motor bridge's newest bridge/health (2 Hz)
        self.bridge_arrival = 0.0  #: wall time it came
        self.camera: CameraStats | None = None  #: vision's newest vision/stats (every 2 s)
        self.camera_arrival = 0.0
        self.camera_noise: tuple[float, float] | None = None  #: m, rad: the last measured with the marker still
        self.messages = 0  #: wire messages taken in
        self._path_version = 0
        self.preview: Preview | None = None  #: the Run form's path, drawn while no run goes

    # --- inputs ---------------------------------------------------------------------------

    def on_pose(self, p: PoseMsg) -> None:
        self.messages += 1
        if p.marker_lost:
            self.latest_pose = p
            return
        self.latest_pose = p
        self.poses.append(p.stamp, p.x, p.y, p.theta)
        recent = self.poses.rows()[-RATE_SPAN:, 0] if len(self.poses) >= 2 else np.zeros(0)
        if recent.size >= 2:
            self.pose_rate.append(p.stamp, rate_hz(recent))

    def on_truth(self, tr: SimTruth) -> None:
        self.messages += 1
        self.latest_truth = tr
        self.truth.append(tr.stamp, tr.x, tr.y, tr.theta)
        gd_r, gd_l = tr.gamma_dot_right, tr.gamma_dot_left
        self.slip_true.append(tr.stamp, (gd_r + gd_l) / 2.0, tr.eta_dot, (gd_r - gd_l) / (2.0 * self.robot.b))
        run = self.run
        if run is not None and run.traj is not None and self.running:
            ref = run.traj.sample(tr.stamp - run.t0)
            te1, te2, _, _ = tracking_error(pose_from_truth(tr), ref)
            d1, d2 = slip_disturbance(te1, te2, tr.gamma_dot_right, tr.gamma_dot_left, tr.eta_dot, self.robot.b)
            self.d_true.append(tr.stamp, d1, d2)

    def on_status(self, st: ControllerStatusMsg) -> None:
        self.messages += 1
        prev = self.latest_status
        self.latest_status = st
        self.status.append(st.stamp, st.e1, st.e2, st.dhat1, st.dhat2, st.pose_age, st.slip_v, st.slip_lat, st.slip_w)
        if st.pose_latency > 0.0:
            self.latency.append(st.stamp, 1000.0 * st.pose_latency)
        if st.state == "running" and st.pose_stamp > 0:
            t0 = st.pose_stamp - st.t_run
            run = self.run
            if run is None or run.trajectory != st.trajectory or abs(run.t0 - t0) > 0.05:
                # A run we did not start (another tab's reply got lost, the CLI, a restart):
                # its parameters are unknown, so its path is drawn from the reference trace.
                self.run = RunInfo(trajectory=st.trajectory, t0=t0, controller=st.controller)
                self.ref_trace.clear()
                self._bump(self.run)
        load = self.load
        if load is not None and load.phase == "running" and load.stats is not None and st.state == "running":
            load.stats.add(st.t_run, math.hypot(st.e1, st.e2))
        if prev is not None and prev.state != st.state and st.state in ("idle", "estop"):
            self.ref_trace.clear()

    def on_cmd(self, c: WheelCommandMsg) -> None:
        self.messages += 1
        self.latest_cmd = c
        self.cmds.append(c.stamp, c.right, c.left)

    def on_wheels(self, ws: WheelState) -> None:
        self.messages += 1
        self.latest_wheels = ws
        self.wheels.append(ws.stamp, ws.right, ws.left)

    def on_bridge(self, h: BridgeHealth, now: float | None = None) -> None:
        self.messages += 1
        self.bridge, self.bridge_arrival = h, time.time() if now is None else now

    def on_camera(self, c: CameraStats, now: float | None = None) -> None:
        """vision/stats (every 2 s): the camera as the tracker measures it."""
        self.messages += 1
        self.camera, self.camera_arrival = c, time.time() if now is None else now
        if c.static:  # the noise is measured only while the marker stands still: keep the last figure
            self.camera_noise = (c.noise_m, c.noise_rad)

    def on_reference(self, r: Reference) -> None:
        self.messages += 1
        self.latest_ref = r
        run = self.run
        if run is None or run.traj is None:
            self.ref_trace.append((r.x, r.y))
            if run is not None and len(self.ref_trace) % 15 == 0:
                run.path = np.array(self.ref_trace)
                self._bump(run)

    def on_alive(self, key: str, alive: bool, now: float | None = None) -> None:
        name = key.rsplit("/", 1)[-1]
        self.services[name] = alive
        self.service_since[name] = time.time() if now is None else now

    def set_run(self, detail: dict[str, Any]) -> RunInfo:
        """The run from a ``controller/start`` reply's detail (t0 and the resolved parameters)."""
        traj_p = dict(detail.get("trajectory") or {})
        name = str(traj_p.pop("name", ""))
        ctrl_p = dict(detail.get("controller") or {})
        ctrl = str(ctrl_p.pop("name", ""))
        traj = make_trajectory(name, **traj_p)
        run = RunInfo(
            trajectory=name,
            t0=float(detail.get("t0", time.time())),
            params=traj.params(),
            controller=ctrl,
            controller_params=ctrl_p,
            traj=traj,
            path=sample_path(traj),
        )
        self.run = run
        self.ref_trace.clear()
        self.d_true.clear()
        self._bump(run)
        return run

    def set_preview(self, name: str, params: dict[str, Any], offset: tuple[float, float, float]) -> Preview:
        """The Run form's trajectory as it would start; ConfigError/TypeError/ValueError if its
        parameters do not make one (the preview is then cleared)."""
        self.preview = None
        traj = make_trajectory(name, **params)
        p0 = initial_pose(traj, offset)
        self._path_version += 1
        self.preview = Preview(name, sample_path(traj), (p0.x, p0.y, p0.theta), self._path_version)
        return self.preview

    def note_reply(self, command: str, reply: CommandReply, now: float | None = None) -> Reply:
        r = Reply(command, reply.ok, reply.error, time.time() if now is None else now, dict(reply.detail))
        self.replies.append(r)
        return r

    def _bump(self, run: RunInfo) -> None:
        self._path_version += 1
        run.version = self._path_version

    @property
    def running(self) -> bool:
        """The controller is on a run (tracking, or stopped by its deadman)."""
        st = self.latest_status
        return st is not None and st.state in ("running", "deadman")

    # --- load test ------------------------------------------------------------------------

    def begin_load(self, load: LoadTest, t0: float, period: float) -> None:
        load.phase, load.t0 = "running", t0
        load.stats = LoopStats(period=period, loops=load.loops)
        self.load = load

    # --- outputs --------------------------------------------------------------------------

    @property
    def last_reply(self) -> Reply | None:
        return self.replies[-1] if self.replies else None

    def controller_state(self, now: float) -> str | None:
        """The controller's state as the page should show it: the newest status's, unless a
        command's reply (which names the state it left the controller in) is newer, for up
        to a second, so the page shows a click's outcome before the next status arrives."""
        st = self.latest_status
        for r in reversed(self.replies):
            if not r.command.startswith("controller/"):
                continue
            state = r.detail.get("state") if r.ok else None
            if isinstance(state, str) and now - r.at < REPLY_STATE_S and (st is None or st.stamp < r.at):
                return state
            break
        return st.state if st is not None else None

    @property
    def simulated(self) -> bool:
        return self.services.get("simulator", False)

    def current_pose_rate(self, now: float, span: float = 1.0) -> float:
        """Poses per second over the last ``span`` s of capture stamps (0 if none)."""
        t = self.poses.since(now - span)[:, 0]
        return t.size / span

    def charts(self, now: float, window_s: float, points: int, raw: bool = False) -> dict[str, tuple[np.ndarray, ...]]:
        """Every chart's data on one common time grid: x is seconds relative to ``now`` (<= 0).

        ``raw``: as resampled, NaN where there was no data (for a CSV); else as uPlot takes it
        (:func:`tidy`)."""
        shape = (lambda x, ys: (x, *ys)) if raw else tidy
        grid = time_grid(now, window_s, points)
        x = grid - now
        gap = max(0.5, 2.5 * window_s / points)
        e1, e2, dh1, dh2, _age, sv, sl, _sw = resample(self.status.since(grid[0] - gap), grid, gap)
        tv, tl, _tw = resample(self.slip_true.since(grid[0] - gap), grid, gap)
        d1, d2 = resample(self.d_true.since(grid[0] - gap), grid, gap)
        cr, cl = resample(self.cmds.since(grid[0] - gap), grid, gap)
        wr, wl = resample(self.wheels.since(grid[0] - gap), grid, gap)
        (rate,) = resample(self.pose_rate.since(grid[0] - gap), grid, gap)
        (lat,) = resample(self.latency.since(grid[0] - gap), grid, gap)
        return {
            "error": shape(x, (1000.0 * e1, 1000.0 * e2)),
            "disturbance": shape(x, (dh1, dh2, d1, d2)),
            "wheels": shape(x, (cr, cl, wr, wl)),
            "timing": shape(x, (rate, lat)),
            "slip": shape(x, (sv, sl, tv, tl)),
        }

    def trail(self, now: float, seconds: float, points: int) -> np.ndarray:
        """(points, 2) measured positions over the last ``seconds``, padded with the oldest
        (a fixed count, so the scene's segments keep their shape)."""
        start = now - seconds
        if self.run is not None:  # the trail starts over with each run
            start = max(start, self.run.t0)
        rows = self.poses.since(start)
        if rows.shape[0] == 0:
            p = self.latest_pose
            xy = np.array([[p.x, p.y]]) if p is not None else np.zeros((1, 2))
        else:
            idx = np.linspace(0, rows.shape[0] - 1, min(points, rows.shape[0])).round().astype(int)
            xy = rows[idx, 1:3]
        if xy.shape[0] < points:
            xy = np.concatenate((np.repeat(xy[:1], points - xy.shape[0], axis=0), xy))
        return xy

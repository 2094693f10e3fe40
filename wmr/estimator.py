"""Pose estimation from a late, noisy camera and the wheel encoders: what the controller sees.

:class:`SlipEkf` is an extended Kalman filter over the state
``[x, y, theta, b_v, b_w, eta]`` (m, m, rad, m/s, rad/s, m/s): the pose of M and the slip, as
eqs (1, 3) carry it. Its prediction is the robot's own kinematics driven by the measured wheel
speeds; the slip states are random walks, so a steady slip is learnt as slip instead of being
read as motion (odometry alone drifts by exactly that slip):

    v = r (w_R + w_L)/2 + b_v,  w = r (w_R - w_L)/(2b) + b_w,
    x' = v cos(theta) - eta sin(theta),  y' = v sin(theta) + eta cos(theta),  theta' = w.

Camera poses arrive late, stamped at capture, and possibly out of order. The filter keeps a
short time-ordered history of its inputs (wheel-speed samples and camera poses) with the
posterior after each; a pose inserts itself at its capture time and everything after it is
filtered again (the approach of robot_localization's ``smooth_lagged_data``). We chose this
over state augmentation (Autoware's ``ekf_localizer`` stacks delayed copies of the state): with
six states, 100 Hz wheel samples and a history of half a second, re-filtering is a few dozen
6x6 steps per camera frame, is exact for any delay and for poses out of order, and needs no
latency setting at all: the latency is whatever the stamps say (and is reported).

A pose whose innovation fails a chi-square test (3 degrees of freedom) is rejected and counted,
and so is one older than the history. Rejected poses in a row for ``reinit_after_s``, or no
accepted pose for ``lost_after_s`` (marker lost), make the next pose re-initialise the pose
states (the slip estimate is kept: the floor has not changed). To keep camera corrections from
stepping the command, the output pose carries the correction's jump and lets it decay over
``smooth_s`` (an exponential blend; the filter itself is not delayed by it).

The filter's two steps are plain functions, :func:`ekf_predict` (the kinematics above, with
its Jacobian and process noise) and :func:`ekf_update` (the camera pose, Joseph form); the class
keeps the history, the gate and the output smoothing around them.

Everything here is pure computation: the caller owns time (every method takes it) and I/O.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np

from wmr.errors import ConfigError, require_non_negative, require_positive
from wmr.params import DEFAULT_ROBOT
from wmr.types import Pose

#: chi-square quantiles for 3 degrees of freedom: P(X <= q) = p
CHI2_3 = {0.99: 11.345, 0.999: 16.266, 0.9999: 21.108}


@dataclass(frozen=True)
class EstimatorParams:
    """Noise model and bookkeeping of :class:`SlipEkf` (SI units, std per sqrt(s) for random walks)."""

    pose_sigma_m: float = 0.0005  #: camera position noise the filter assumes, m (std)
    pose_sigma_rad: float = 0.0035  #: camera heading noise the filter assumes, rad (std)
    wheel_sigma: float = 0.05  #: measured wheel speed noise, rad/s (std per sample)
    slip_v_walk: float = 0.02  #: random walk of the speed slip b_v, m/s per sqrt(s)
    slip_w_walk: float = 0.1  #: random walk of the yaw slip b_w, rad/s per sqrt(s)
    slip_lat_walk: float = 0.02  #: random walk of the lateral slip eta, m/s per sqrt(s)
    pose_walk_m: float = 0.0005  #: unmodelled motion (wheel radius, track errors), m per sqrt(s)
    gate_p: float = 0.9999  #: chi-square gate probability, one of 0.99, 0.999, 0.9999
    history_s: float = 0.5  #: how far back a late pose can still correct the state, s
    lost_after_s: float = 1.0  #: no accepted pose for this long: the marker is lost (= the live deadman)
    reinit_after_s: float = 0.3  #: poses rejected in a row for this long: re-initialise
    smooth_s: float = 0.03  #: time constant over which a correction reaches the output, s (0: at once)
    r: float = DEFAULT_ROBOT.r  #: wheel radius the filter assumes, m
    b: float = DEFAULT_ROBOT.b  #: half track the filter assumes, m

    def __post_init__(self) -> None:
        for name in ("pose_sigma_m", "pose_sigma_rad", "wheel_sigma", "history_s", "lost_after_s", "r", "b"):
            require_positive(name, getattr(self, name))
        for name in ("slip_v_walk", "slip_w_walk", "slip_lat_walk", "pose_walk_m", "reinit_after_s", "smooth_s"):
            require_non_negative(name, getattr(self, name))
        if self.gate_p not in CHI2_3:
            raise ConfigError(f"gate_p must be one of {sorted(CHI2_3)}, got {self.gate_p!r}")


def make_estimator_params(
    overrides: dict[str, Any] | None = None, r: float = DEFAULT_ROBOT.r, b: float = DEFAULT_ROBOT.b
) -> EstimatorParams:
    """EstimatorParams with the robot's r and b and ``overrides``; ConfigError naming a bad key or value."""
    names = {f for f in EstimatorParams.__dataclass_fields__}
    values: dict[str, Any] = {"r": r, "b": b}
    for key, raw in (overrides or {}).items():
        if key not in names:
            raise ConfigError(f"estimator has no parameter {key!r}; it takes {sorted(names)}")
        if isinstance(raw, bool):
            raise ConfigError(f"estimator parameter {key} must be a number, got {raw!r}")
        try:
            values[key] = float(raw)
        except (TypeError, ValueError):
            raise ConfigError(f"estimator parameter {key} must be a number, got {raw!r}") from None
    return EstimatorParams(**values)


class EstimatorStatus(NamedTuple):
    """What the estimator reports (for logs, plots and the wire)."""

    slip_v: float  #: estimated speed slip b_v, m/s
    slip_w: float  #: estimated yaw slip b_w, rad/s
    slip_lat: float  #: estimated lateral slip eta, m/s
    latency_s: float  #: arrival minus capture time of the newest pose, s (NaN before one)
    accepted: int  #: camera poses used
    rejected: int  #: camera poses refused by the innovation gate
    too_old: int  #: camera poses older than the history
    reinits: int  #: re-initialisations (first pose, marker found again, gate lost)
    last_nis: float  #: normalised innovation squared of the newest pose (NaN before one)


# One entry of the history: the input applied at time t and the posterior right after it.
# kind 0: wheel sample (data = (w_r, w_l), the mean speeds over the interval ending at t)
# kind 1: camera pose (data = (x, y, theta))
class _Entry(NamedTuple):
    t: float
    kind: int
    data: tuple[float, float, float]
    x: np.ndarray
    p: np.ndarray


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def ekf_predict(
    prm: EstimatorParams, x: np.ndarray, p: np.ndarray | None, dt: float, w_r: float, w_l: float
) -> tuple[np.ndarray, np.ndarray]:
    """The EKF's prediction: state (and covariance, if given) ``dt`` s later, wheels at (w_r, w_l) rad/s."""
    if dt <= 0.0:
        return x, p  # type: ignore[return-value]
    r, b = prm.r, prm.b
    th, bv, bw, eta = x[2], x[3], x[4], x[5]
    v = r * (w_r + w_l) / 2.0 + bv
    w = r * (w_r - w_l) / (2.0 * b) + bw
    thm = th + 0.5 * w * dt
    c, s = math.cos(thm), math.sin(thm)
    xn = np.array([
        x[0] + (v * c - eta * s) * dt,
        x[1] + (v * s + eta * c) * dt,
        th + w * dt,
        bv, bw, eta,
    ])  # fmt: skip
    if p is None:
        return xn, p  # type: ignore[return-value]
    # Jacobian of the step in the state, and in the wheel speeds (for their noise).
    dxdth = (-v * s - eta * c) * dt
    dydth = (v * c - eta * s) * dt
    f = np.eye(6)
    f[0, 2], f[1, 2] = dxdth, dydth
    f[0, 3], f[1, 3] = c * dt, s * dt
    f[0, 4], f[1, 4], f[2, 4] = 0.5 * dt * dxdth, 0.5 * dt * dydth, dt
    f[0, 5], f[1, 5] = -s * dt, c * dt
    # v and w from the wheels: dv = r/2 (dw_r + dw_l), dw = r/(2b) (dw_r - dw_l)
    var_v = 0.5 * (r * prm.wheel_sigma) ** 2
    var_w = var_v / (b * b)
    g_v = np.array([c * dt, s * dt, 0.0])
    g_w = np.array([0.5 * dt * dxdth, 0.5 * dt * dydth, dt])
    q = np.zeros((6, 6))
    q[:3, :3] = var_v * np.outer(g_v, g_v) + var_w * np.outer(g_w, g_w)
    q[0, 0] += prm.pose_walk_m**2 * dt
    q[1, 1] += prm.pose_walk_m**2 * dt
    q[3, 3] = prm.slip_v_walk**2 * dt
    q[4, 4] = prm.slip_w_walk**2 * dt
    q[5, 5] = prm.slip_lat_walk**2 * dt
    return xn, f @ p @ f.T + q


def ekf_update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The EKF's update: posterior after the pose z = (x, y, theta) with noise ``r_meas``, and its
    normalised innovation squared."""
    nu = z - x[:3]
    nu[2] = _wrap(nu[2])
    s = p[:3, :3] + r_meas
    s_inv = np.linalg.inv(s)
    nis = float(nu @ s_inv @ nu)
    k = p[:, :3] @ s_inv
    xn = x + k @ nu
    ikh = np.eye(6)
    ikh[:, :3] -= k
    # Joseph form: stays symmetric and positive definite with small measurement noise.
    pn = ikh @ p @ ikh.T + k @ r_meas @ k.T
    return xn, pn, nis


class WheelLog:
    """The wheel-speed samples of the last few seconds, for the mean over an interval."""

    KEEP = 4096  #: samples kept at most (41 s at 100 Hz)

    def __init__(self) -> None:
        self.samples: list[tuple[float, float, float]] = []  #: (t_end, w_r, w_l), oldest first

    def clear(self) -> None:
        self.samples.clear()

    def add(self, t: float, w_r: float, w_l: float) -> bool:
        """Append a sample; False (ignored) if it is not finite or not newer than the newest."""
        if not (math.isfinite(t) and math.isfinite(w_r) and math.isfinite(w_l)):
            return False
        if self.samples and t <= self.samples[-1][0]:
            return False  # a repeat or out of order: the interval it covers is already accounted for
        self.samples.append((t, w_r, w_l))
        if len(self.samples) > self.KEEP:
            del self.samples[: self.KEEP // 2]
        return True

    def trim(self, before: float) -> None:
        """Drop samples older than ``before`` (keeping one, whose end starts the next interval)."""
        log = self.samples
        if len(log) > 64 and log[0][0] < before:
            j = bisect.bisect_left([e[0] for e in log], before)
            del log[: max(0, j - 1)]

    def mean(self, t0: float, t1: float) -> tuple[float, float] | None:
        """Mean measured wheel speeds (rad/s) over (t0, t1], weighting each sample by its overlap.

        Samples are means over the interval ending at their time; the newest one is taken to
        hold on past its end. None if no sample is known.
        """
        log = self.samples
        if not log:
            return None
        if not t1 > t0:
            return log[-1][1], log[-1][2]
        acc_r = acc_l = total = 0.0
        # Walk back from the newest sample; sample i covers (t_end[i-1], t_end[i]].
        i = len(log) - 1
        while i >= 1 and log[i - 1][0] >= t1:
            i -= 1
        while i >= 1:
            t_end, wr, wl = log[i]
            lo, hi = max(log[i - 1][0], t0), min(t_end, t1)
            if hi > lo:
                acc_r += wr * (hi - lo)
                acc_l += wl * (hi - lo)
                total += hi - lo
            if log[i - 1][0] <= t0:
                break
            i -= 1
        last_end, wr, wl = log[-1]
        if t1 > last_end:  # beyond the newest sample: it holds
            lo = max(last_end, t0)
            acc_r += wr * (t1 - lo)
            acc_l += wl * (t1 - lo)
            total += t1 - lo
        if total <= 0.0:
            return log[-1][1], log[-1][2]
        return acc_r / total, acc_l / total


class SlipEkf:
    """The slip-aware EKF with a re-filtered history; see the module docstring."""

    name = "ekf"

    def __init__(self, params: EstimatorParams | None = None) -> None:
        self.p = params or EstimatorParams()
        p = self.p
        self._r_meas = np.diag([p.pose_sigma_m**2, p.pose_sigma_m**2, p.pose_sigma_rad**2])
        self._gate = CHI2_3[p.gate_p]
        self.reset()

    def params(self) -> dict[str, Any]:
        return {"name": self.name, **asdict(self.p)}

    def reset(self) -> None:
        """Forget everything: the next pose initialises the filter."""
        self._hist: list[_Entry] = []
        self._wheels = (0.0, 0.0)  # newest wheel sample, rad/s
        self._wheel_t = math.nan  # its time
        self._wheel_log = WheelLog()
        self._offset = np.zeros(3)  # output smoothing: correction not yet shown, (x, y, theta)
        self._offset_t = math.nan
        self._last_accept = math.nan  # capture time of the newest accepted pose
        self._first_reject = math.nan  # capture time of the first of the rejections in a row
        self._latency = math.nan
        self._nis = math.nan
        self.accepted = self.rejected = self.too_old = self.reinits = 0

    @property
    def initialised(self) -> bool:
        return bool(self._hist)

    @property
    def last_capture(self) -> float:
        """Capture time of the newest accepted pose, s (NaN before one)."""
        return self._last_accept

    # --- inputs -----------------------------------------------------------------------------

    def wheels(self, t: float, w_r: float, w_l: float) -> None:
        """A wheel-speed sample: the mean speeds (rad/s) over the interval that ends at ``t`` (s)."""
        if not self._wheel_log.add(t, w_r, w_l):
            return
        self._wheels, self._wheel_t = (w_r, w_l), t
        if not self._hist:
            return
        h = self._hist
        # The sample covers (previous sample, t]. Camera poses captured since the previous sample
        # were carried to their capture time on held speeds (the poses travel another path and
        # can come first): filter them again with this sample's, the ones after t after it.
        i0 = len(h)
        while i0 > 1 and h[i0 - 1].kind == 1:
            i0 -= 1
        if i0 == len(h):
            x, p = ekf_predict(self.p, h[-1].x, h[-1].p, t - h[-1].t, w_r, w_l)
            h.append(_Entry(t, 0, (w_r, w_l, 0.0), x, p))
        else:
            tail = h[i0:]
            old = h[-1]
            del h[i0:]
            mine = _Entry(t, 0, (w_r, w_l, 0.0), old.x, old.p)  # x, p: the replay fills them in
            self._replay([e for e in tail if e.t <= t] + [mine] + [e for e in tail if e.t > t])
            self._shift_output(self._carried(old, h[-1].t, (w_r, w_l)), h[-1].x, h[-1].t)
        self._trim(t)

    def camera(self, t_capture: float, pose: Pose, t_arrival: float) -> str:
        """A camera pose captured at ``t_capture`` (s), received at ``t_arrival`` (s).

        Returns what became of it: "init", "accepted", "rejected" (gate), "too-old" or "invalid".
        """
        if not (math.isfinite(t_capture) and math.isfinite(t_arrival) and all(map(math.isfinite, pose))):
            return "invalid"
        self._latency = t_arrival - t_capture
        z = np.array([pose.x, pose.y, pose.theta])
        lost = not math.isfinite(self._last_accept) or t_capture - self._last_accept > self.p.lost_after_s
        if not self._hist or (lost and t_capture >= self._last_accept):
            self._initialise(t_capture, z)
            return "init"
        if t_capture < self._hist[0].t:
            self.too_old += 1
            return "too-old"
        # Replay from the entry just before the capture time, with the pose inserted there.
        i = bisect.bisect_right([e.t for e in self._hist], t_capture)
        base = self._hist[i - 1]
        x, p = base.x, base.p
        if t_capture > base.t:
            w = self._wheels_after(i)
            x, p = ekf_predict(self.p, x, p, t_capture - base.t, *w)
        x_new, p_new, nis = ekf_update(x, p, z, self._r_meas)
        self._nis = nis
        if nis > self._gate:
            self.rejected += 1
            if not math.isfinite(self._first_reject):
                self._first_reject = t_capture
            elif t_capture - self._first_reject >= self.p.reinit_after_s and self.p.reinit_after_s > 0:
                # The camera has disagreed for a while: believe it, but let the output move over
                # smooth_s as for any correction, so the command does not jump with it.
                now = self._hist[-1].t
                shown = self.pose_at(now)
                self._initialise(t_capture, z)
                if shown is not None:
                    self._shift_output(np.array(shown), self._hist[-1].x, self._hist[-1].t)
                return "init"
            return "rejected"
        self._first_reject = math.nan
        self.accepted += 1
        self._last_accept = max(self._last_accept, t_capture)
        old = self._hist[-1]
        tail = self._hist[i:]
        del self._hist[i:]
        self._hist.append(_Entry(t_capture, 1, (pose.x, pose.y, pose.theta), x_new, p_new))
        self._replay(tail)
        after = self._hist[-1].x
        self._shift_output(self._carried(old, self._hist[-1].t, self._wheels), after, self._hist[-1].t)
        return "accepted"

    # --- outputs ----------------------------------------------------------------------------

    def pose_at(self, t: float) -> Pose | None:
        """The pose (m, m, rad) predicted at ``t`` from the newest state; None before the first pose."""
        if not self._hist:
            return None
        last = self._hist[-1]
        x = last.x
        if t > last.t:
            x, _ = ekf_predict(self.p, x, None, t - last.t, *self._wheels)
        off = self._offset_at(t)
        return Pose(float(x[0] + off[0]), float(x[1] + off[1]), float(x[2] + off[2]))

    def wheel_mean(self, t0: float, t1: float) -> tuple[float, float] | None:
        """Mean measured wheel speeds over (t0, t1]: see :meth:`WheelLog.mean`."""
        return self._wheel_log.mean(t0, t1)

    @property
    def status(self) -> EstimatorStatus:
        x = self._hist[-1].x if self._hist else np.zeros(6)
        return EstimatorStatus(
            float(x[3]), float(x[4]), float(x[5]), self._latency,
            self.accepted, self.rejected, self.too_old, self.reinits, self._nis,
        )  # fmt: skip

    def covariance(self) -> np.ndarray:
        """The newest state covariance (6x6); zeros before the first pose."""
        return self._hist[-1].p.copy() if self._hist else np.zeros((6, 6))

    def state(self) -> np.ndarray:
        """The newest filter state [x, y, theta, b_v, b_w, eta] (unsmoothed)."""
        return self._hist[-1].x.copy() if self._hist else np.full(6, math.nan)

    # --- the filter ---------------------------------------------------------------------------

    def _initialise(self, t: float, z: np.ndarray) -> None:
        p = self.p
        old = self._hist[-1].x if self._hist else np.zeros(6)
        x = np.array([z[0], z[1], z[2], old[3], old[4], old[5]])
        cov = np.diag([p.pose_sigma_m**2, p.pose_sigma_m**2, p.pose_sigma_rad**2, 0.02**2, 0.1**2, 0.02**2])
        self._hist = [_Entry(t, 1, (float(z[0]), float(z[1]), float(z[2])), x, cov)]
        # Wheel samples newer than the capture carry the state forward at once.
        for t_end, wr, wl in self._wheel_log.samples:
            if t_end > t:
                last = self._hist[-1]
                xn, pn = ekf_predict(self.p, last.x, last.p, t_end - last.t, wr, wl)
                self._hist.append(_Entry(t_end, 0, (wr, wl, 0.0), xn, pn))
        self._offset[:] = 0.0
        self._offset_t = math.nan
        self._last_accept = t
        self._first_reject = math.nan
        self.reinits += 1

    def _carried(self, e: _Entry, t: float, wheels: tuple[float, float]) -> np.ndarray:
        """Entry ``e``'s state carried to time ``t`` on ``wheels``: what the output showed for
        ``t`` before a correction (compared at the same instant, a correction is not motion)."""
        return ekf_predict(self.p, e.x, None, t - e.t, *wheels)[0] if t > e.t else e.x

    def _wheels_after(self, i: int) -> tuple[float, float]:
        """The wheel speeds acting just after entry i-1: the next wheel sample's, else the newest."""
        for e in self._hist[i:]:
            if e.kind == 0:
                return e.data[0], e.data[1]
        return self._wheels

    def _replay(self, tail: list[_Entry]) -> None:
        """Filter the entries of ``tail`` again on top of the history's last entry."""
        for e in tail:
            last = self._hist[-1]
            if e.kind == 0:
                x, p = ekf_predict(self.p, last.x, last.p, e.t - last.t, e.data[0], e.data[1])
            else:
                x, p = last.x, last.p
                if e.t > last.t:
                    x, p = ekf_predict(self.p, x, p, e.t - last.t, *self._wheels_after_time(tail, e.t))
                x, p, _ = ekf_update(x, p, np.array(e.data), self._r_meas)
            self._hist.append(_Entry(e.t, e.kind, e.data, x, p))

    def _wheels_after_time(self, tail: list[_Entry], t: float) -> tuple[float, float]:
        for e in tail:
            if e.kind == 0 and e.t >= t:
                return e.data[0], e.data[1]
        return self._wheels

    def _trim(self, now: float) -> None:
        """Drop history older than ``history_s`` (keeping one entry to restart from)."""
        cut = now - self.p.history_s
        h = self._hist
        if len(h) > 2 and h[1].t < cut:
            i = bisect.bisect_left([e.t for e in h], cut)
            del h[: max(0, i - 1)]
        self._wheel_log.trim(cut - 1.0)

    def _offset_at(self, t: float) -> np.ndarray:
        if self.p.smooth_s <= 0.0 or not math.isfinite(self._offset_t):
            return np.zeros(3)
        return self._offset * math.exp(-max(0.0, t - self._offset_t) / self.p.smooth_s)

    def _shift_output(self, before: np.ndarray, after: np.ndarray, t: float) -> None:
        """Hold the output where it was and let the correction (after - before) in over smooth_s."""
        if self.p.smooth_s <= 0.0:
            return
        jump = np.array([before[0] - after[0], before[1] - after[1], _wrap(before[2] - after[2])])
        self._offset = self._offset_at(t) + jump
        self._offset_t = t


class NoEstimator:
    """The camera pose as it came, at its capture time: the behaviour without an estimator.

    It keeps the wheel samples, so the observer can still be told what the wheels did between
    two poses.
    """

    name = "none"

    def __init__(self) -> None:
        self._wheel_log = WheelLog()
        self.reset()

    def params(self) -> dict[str, Any]:
        return {"name": self.name}

    def reset(self) -> None:
        self._wheel_log.clear()
        self.newest: tuple[float, Pose] | None = None
        self._latency = math.nan
        self.accepted = 0

    def wheels(self, t: float, w_r: float, w_l: float) -> None:
        self._wheel_log.add(t, w_r, w_l)

    def camera(self, t_capture: float, pose: Pose, t_arrival: float) -> str:
        if not (math.isfinite(t_capture) and all(map(math.isfinite, pose))):
            return "invalid"
        self._latency = t_arrival - t_capture
        if self.newest is None or t_capture > self.newest[0]:
            self.newest = (t_capture, pose)
        self.accepted += 1
        return "accepted"

    def wheel_mean(self, t0: float, t1: float) -> tuple[float, float] | None:
        return self._wheel_log.mean(t0, t1)

    @property
    def last_capture(self) -> float:
        return self.newest[0] if self.newest else math.nan

    @property
    def status(self) -> EstimatorStatus:
        return EstimatorStatus(0.0, 0.0, 0.0, self._latency, self.accepted, 0, 0, 0, math.nan)


ESTIMATORS = ("ekf", "none")


def make_estimator(
    name: str, overrides: dict[str, Any] | None = None, r: float = DEFAULT_ROBOT.r, b: float = DEFAULT_ROBOT.b
) -> Any:
    """An estimator by name ("ekf" or "none"); ConfigError on an unknown name or parameter."""
    if name == "ekf":
        return SlipEkf(make_estimator_params(overrides, r, b))
    if name == "none":
        if overrides:
            raise ConfigError(f"estimator 'none' takes no parameters, got {sorted(overrides)}")
        return NoEstimator()
    raise ConfigError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")

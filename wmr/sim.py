"""Closed-loop simulation, faster than real time: plant at ``physics_hz``, controller at ``control_hz``.

:func:`simulate` is pure (no files, no clock other than for ``wall_time_s``): it takes an
:class:`wmr.config.ExperimentConfig` and returns a :class:`RunResult` of per-control-step columns. The
live simulator service steps the same :func:`wmr.model.advance` in real time.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from wmr.config import ExperimentConfig, Resolved, initial_pose, resolve
from wmr.engine import engine_used
from wmr.estimator import make_estimator
from wmr.fast import run_fast
from wmr.model import (
    PlantState,
    advance,
    body_velocity,
    h_matrix,
    initial_state,
    plant_consts,
    slip_at,
    slip_disturbance,
    tracking_error,
)
from wmr.sensing import camera_frames, encoder_speeds
from wmr.series import COLUMNS, RunResult
from wmr.types import Pose, WheelCommand

__all__ = ["COLUMNS", "RunResult", "simulate", "simulate_many"]


def simulate(cfg: ExperimentConfig | Resolved, progress: Callable[[float], None] | None = None) -> RunResult:
    """Run one closed-loop experiment. ``progress`` is called with the fraction done (0..1).

    The plant runs on the physics grid; the camera captures at ``camera_hz`` and each frame
    arrives ``pose_latency_s`` (plus jitter) later unless lost; the encoders report mean wheel
    speeds at ``feedback_hz``; the controller runs at ``control_hz`` on what has arrived by
    then, through the estimator (``none``: the newest frame at its capture time).

    Runs on the compiled fast path when it can (:mod:`wmr.fast`; ``engine`` in the config and
    in ``config.json``), otherwise on the step functions below, which are the reference.
    """
    rs = cfg if isinstance(cfg, Resolved) else resolve(cfg)
    if engine_used(rs.cfg.engine, rs.controller, rs.trajectory)[0] == "fast":
        return run_fast(rs, progress)
    c = rs.cfg
    traj, profile, ctrl = rs.trajectory, rs.profile, rs.controller
    ctrl.reset()
    est = make_estimator(c.estimator_used, c.estimator_params, c.robot.r, c.robot.b)
    dt = 1.0 / c.physics_hz
    consts_by_add: dict[float, Any] = {}
    grid = profile.grid(0.0, dt, round(c.duration * c.physics_hz) + 1)

    def consts_at(t: float) -> Any:
        add = profile.payload_add_at(t)
        if add not in consts_by_add:
            consts_by_add[add] = plant_consts(rs.plant, add)
        return consts_by_add[add]

    n_ctrl = math.floor(c.duration * c.control_hz + 1e-9)
    total_steps = round(c.duration * c.physics_hz)
    rng = np.random.default_rng(c.seed)
    frames = camera_frames(rs.camera, c.duration, c.physics_hz, rng)
    n_fb = math.floor(c.duration * c.feedback_hz + 1e-9)
    fb_steps = [round(m * c.physics_hz / c.feedback_hz) for m in range(1, n_fb + 1)]
    # Physics steps at which a sensor samples the plant: (step, 0 = camera frame j / 1 = encoders).
    events = sorted([(int(s), 0, j) for j, s in enumerate(frames.capture_step)] + [(s, 1, 0) for s in fb_steps])
    ev = 0
    in_flight: list[tuple[float, float, float, Pose]] = []  # heap of (arrival, capture, -, pose)
    wheel_news: list[tuple[float, float, float]] = []  # (t, w_r, w_l) not yet given to the estimator
    phi_prev, t_phi_prev = (0.0, 0.0), 0.0

    state = initial_state(initial_pose(traj, c.initial_offset))
    start_pose = Pose(state.x, state.y, state.theta)
    consts = consts_at(0.0)
    r, b, umax = consts.r, consts.b, consts.u_max
    use_ekf = c.estimator_used != "none"
    observer_wheels, ramp_s = c.observer_wheels_used, c.ramp_used
    rows: list[tuple[float, ...]] = []
    finite = True
    report_every = max(1, n_ctrl // 100)
    t_prev_used = math.nan
    cmd = WheelCommand(0.0, 0.0)
    t_first = math.nan  # control time of the first command
    t_wall = time.perf_counter()

    def sample(s: PlantState, step: int, kind: int, j: int) -> None:
        nonlocal phi_prev, t_phi_prev
        if kind == 0:
            if not frames.lost[j]:
                nx, ny, nth = frames.noise[j]
                seen = Pose(s.x + nx, s.y + ny, s.theta + nth)
                heapq.heappush(in_flight, (float(frames.arrival_s[j]), step * dt, j, seen))
        else:
            t_fb = step * dt
            wheel_news.append((t_fb, *encoder_speeds(phi_prev, (s.phi_r, s.phi_l), t_fb - t_phi_prev)))
            phi_prev, t_phi_prev = (s.phi_r, s.phi_l), t_fb

    for k in range(n_ctrl):
        i0 = round(k * c.physics_hz / c.control_hz)
        i1 = min(round((k + 1) * c.physics_hz / c.control_hz), total_steps)
        t = i0 * dt
        consts = consts_at(t)
        while ev < len(events) and events[ev][0] <= i0:
            sample(state, *events[ev])
            ev += 1
        # Deliver what has arrived by t, in time order: encoder samples and camera frames.
        fi = 0
        while in_flight and in_flight[0][0] <= t + 0.5 * dt:
            arr, t_cap, _, seen = heapq.heappop(in_flight)
            while fi < len(wheel_news) and wheel_news[fi][0] <= arr:
                est.wheels(*wheel_news[fi])
                fi += 1
            est.camera(t_cap, seen, arr)
        for news in wheel_news[fi:]:
            est.wheels(*news)
        wheel_news.clear()
        # The pose the controller gets, and the time it belongs to.
        t_used, measured = (t, est.pose_at(t)) if use_ekf else (est.newest or (math.nan, None))
        if measured is not None:
            wheels = est.wheel_mean(t_prev_used, t_used) if math.isfinite(t_prev_used) and observer_wheels else None
            ref_used = traj.sample(t_used)
            if not math.isfinite(t_first):
                t_first = t
            ramp = (t - t_first) / ramp_s if ramp_s > 0.0 else 1.0
            if ramp < 1.0 and not wheels:
                ctrl.reset()  # an observer told the law's command, not the ramped one, would wind up
            cmd = ctrl.step(t_used, measured, ref_used, WheelCommand(*wheels) if wheels else None)
            if ramp < 1.0:  # bumpless start from rest, as the live controller does
                cmd = WheelCommand(ramp * cmd.right, ramp * cmd.left)
            t_prev_used = t_used
        else:  # nothing seen yet: the robot waits at rest where it was put
            t_used, measured, ref_used = 0.0, start_pose, traj.sample(0.0)
        st = ctrl.status
        if k % c.log_every == 0:  # a row of the time series
            # Ground truth at the true pose and time.
            true_pose = Pose(state.x, state.y, state.theta)
            ref = traj.sample(t)
            te1, te2, tw1, tw2 = tracking_error(true_pose, ref)
            slip = slip_at(profile, t, state.w_r, state.w_l, r)
            d1, d2 = slip_disturbance(te1, te2, slip.gd_r, slip.gd_l, slip.eta_dot, b)
            speed, yaw = body_velocity(state.w_r, state.w_l, r, b, slip.gd_r, slip.gd_l)
            ed1 = tw1 + yaw * te2 - speed
            ed2 = tw2 - yaw * te1 - slip.eta_dot
            # What the observer estimates: everything in e_dot that h(e) v_cmd does not explain
            # (slip, load through the inner loop's lag, saturation).
            h11, h12, h21, h22 = h_matrix(te1, te2, r, b)
            dl1 = ed1 - tw1 - (h11 * cmd.right + h12 * cmd.left)
            dl2 = ed2 - tw2 - (h21 * cmd.right + h22 * cmd.left)
            sat = st.saturated or abs(state.u_r) >= umax or abs(state.u_l) >= umax
            es = est.status
            measured_wheels = est.wheel_mean(t - 1.0 / c.control_hz, t) or (0.0, 0.0)
            newest = est.newest[0] if not use_ekf and est.newest else est.last_capture
            rows.append(
                (
                    t_used, measured.x, measured.y, measured.theta,
                    ref_used.x, ref_used.y, ref_used.vx, ref_used.vy,
                    st.e1, st.e2, st.e1_used,
                    cmd.right, cmd.left, state.w_r, state.w_l,
                    st.dhat1, st.dhat2, d1, d2, dl1, dl2,
                    state.x, state.y, state.theta,
                    math.hypot(te1, te2), state.u_r, state.u_l, float(sat),
                    c.load_kg + profile.payload_add_at(t),
                    ref_used.ax, ref_used.ay,
                    t - (newest if math.isfinite(newest) else 0.0),
                    measured_wheels[0], measured_wheels[1],
                    es.slip_v, es.slip_w, es.slip_lat,
                    (slip.gd_r + slip.gd_l) / 2.0, (slip.gd_r - slip.gd_l) / (2.0 * b), slip.eta_dot,
                    float(es.rejected), float(es.reinits),
                )
            )  # fmt: skip
        cur = i0
        while ev < len(events) and events[ev][0] < i1:
            j = events[ev][0]
            if j > cur:
                state = advance(state, cmd.right, cmd.left, cur * dt, j - cur, consts, profile, grid, cur)
                cur = j
            sample(state, *events[ev])
            ev += 1
        if i1 > cur:
            state = advance(state, cmd.right, cmd.left, cur * dt, i1 - cur, consts, profile, grid, cur)
        if not (math.isfinite(state.x) and math.isfinite(state.y) and math.isfinite(state.w_r)):
            finite = False
            break
        if progress is not None and k % report_every == 0:
            progress(k / n_ctrl)
    wall = time.perf_counter() - t_wall
    if progress is not None:
        progress(1.0)
    data = np.array(rows, dtype=float).reshape(-1, len(COLUMNS))
    if finite and data.size and not np.isfinite(data[:, : COLUMNS.index("saturated")]).all():
        finite = False
    return RunResult(data, wall, finite, rs.to_dict(), traj.period)


def simulate_many(
    cfgs: Iterable[ExperimentConfig | Resolved], on_result: Callable[[int, RunResult], None] | None = None
) -> list[RunResult]:
    """Many runs in this process, one after the other, each on the path its ``engine`` picks.

    Nothing is written; ``on_result(i, result)`` is called as each finishes (for progress).
    For many processes or machines, see :mod:`wmr.executor`.
    """
    out = []
    for i, cfg in enumerate(cfgs):
        res = simulate(cfg)
        if on_result is not None:
            on_result(i, res)
        out.append(res)
    return out

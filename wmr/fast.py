"""The fast path of :func:`wmr.sim.simulate`: the same closed loop, compiled (:mod:`wmr.fast_kernel`).

The readable step functions (``wmr.model``, ``wmr.controllers``, ``wmr.sim``) stay the
reference; this path gives the same time series (``tests/test_fast.py`` compares them to
1e-9 on every built-in law, trajectory and disturbance) about a hundred times faster.

It covers what the offline runs use: the built-in laws and trajectories, any disturbance
profile, any camera model (rate, latency, jitter, noise, dropouts) and both estimators (the
EKF of :mod:`wmr.fast_ekf` and ``none``). A law or trajectory registered from outside runs on
the reference path: :mod:`wmr.engine` chooses, and ``config.json`` records the choice.

The first run on a machine compiles the kernel (some seconds); numba caches the machine code
next to :mod:`wmr.fast_kernel`, so later processes load it in well under a second.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from wmr.controllers.dob import DELTA_MODES, OBSERVERS, DobLaw, SwitchingLaw
from wmr.controllers.kinematic import KanayamaLaw
from wmr.disturbances import DisturbanceProfile
from wmr.model import initial_state, plant_consts
from wmr.sensing import TICKS_PER_REV, camera_frames
from wmr.series import COLUMNS, RunResult
from wmr.trajectories import Circle, Eight, Square, Trajectory, Waypoints

if TYPE_CHECKING:
    from wmr.config import Resolved

__all__ = ["run_fast", "warm_up"]

_DELTA = {"hysteresis": 0, "sign": 1, "reference": 2}
_OBSERVER = {"exact": 0, "euler": 1, "off": 2}
assert set(_DELTA) == set(DELTA_MODES) and set(_OBSERVER) == set(OBSERVERS)


def _kernel() -> Any:
    """:mod:`wmr.fast_kernel`, imported on first use (numba takes half a second to import)."""
    global _KERNEL
    if _KERNEL is None:
        # LLVM's -O1 compiles the kernel in 60 % of the time -O3 takes and runs it as fast
        # (33 s against 53 s, 0.15 s against 0.21 s for 120 s at 1 kHz, on this project's 2-core
        # machines). The level changes no result: numba never reorders floating-point maths.
        os.environ.setdefault("NUMBA_OPT", "1")
        from wmr import fast_kernel

        _KERNEL = fast_kernel
    return _KERNEL


_KERNEL: Any = None
_COMPILED = False  #: the kernel is ready in this process, or being made ready
_NOTE: list[threading.Timer] = []  #: the pending "compiling" message


def _compiling_note() -> None:
    """Say on stderr that the kernel is being compiled if loading it takes long (once a process)."""
    global _COMPILED
    _COMPILED = True
    timer = threading.Timer(
        3.0,
        lambda: print(
            "wmr: compiling the fast simulation path (once per machine and version, about a minute)...",
            file=sys.stderr,
            flush=True,
        ),
    )
    timer.daemon = True
    timer.start()
    _NOTE.append(timer)


def _law_vector(rs: Resolved) -> tuple[int, np.ndarray]:
    fk = _kernel()
    law = rs.controller.law
    p = law.p  # type: ignore[attr-defined]
    if isinstance(law, DobLaw):  # SwitchingLaw too
        values = [
            p.lambda1, p.lambda2, p.L1, p.L2, p.delta, _DELTA[p.delta_mode], _OBSERVER[p.observer],
            p.r, p.b, p.wheel_speed_limit, 1.0 if isinstance(law, SwitchingLaw) else 0.0,
        ]  # fmt: skip
        return fk.LAW_DOB, np.array(values, dtype=float)
    if isinstance(law, KanayamaLaw):
        return fk.LAW_KANAYAMA, np.array([p.kx, p.ky, p.kth, p.r, p.b, p.wheel_speed_limit], dtype=float)
    values = [p.lookahead_s, p.min_lookahead_m, p.k_speed, p.r, p.b, p.wheel_speed_limit]
    return fk.LAW_PURE_PURSUIT, np.array(values, dtype=float)


def _reference(traj: Trajectory, n: int, dt: float, needed: np.ndarray) -> np.ndarray:
    """(n, 7) samples of D at t = j dt: x, y, vx, vy, ax, ay as ``traj.sample`` computes them, and
    at the steps ``needed`` the speed as the laws compute it (Python's math.hypot, which rounds
    unlike the C library's). Runs of one batch share the table (see :data:`_SHARED`)."""
    key = ("reference", type(traj).__name__, repr(sorted(traj.params().items())), n, dt)
    out = _SHARED.get(key)
    if out is None:
        out = np.full((n, 7), math.nan)
        out[:, :6] = _samples(traj, n, dt)
        _share(key, out)
    todo = needed[np.isnan(out[needed, 6])]
    if todo.size:
        vx, vy = out[todo, 2].tolist(), out[todo, 3].tolist()
        out[todo, 6] = np.fromiter(map(math.hypot, vx, vy), dtype=float, count=todo.size)
    return out


def _grid(profile: DisturbanceProfile, dt: float, n: int) -> np.ndarray:
    """The profile on the physics grid (``profile.grid_array``), shared by the runs of a batch."""
    key = ("grid", profile, n, dt)
    out = _SHARED.get(key)
    if out is None:
        out = profile.grid_array(0.0, dt, n)
        _share(key, out)
    return out


#: Tables that runs in one process share: a batch of configurations mostly differs in the law,
#: the camera and the seed, not in the trajectory or the disturbance. Read-only once made.
_SHARED: dict[tuple[Any, ...], np.ndarray] = {}
_SHARED_MAX = 4


def _share(key: tuple[Any, ...], table: np.ndarray) -> None:
    while len(_SHARED) >= _SHARED_MAX:
        del _SHARED[next(iter(_SHARED))]  # the oldest
    _SHARED[key] = table


def _samples(traj: Trajectory, n: int, dt: float) -> np.ndarray:
    fk = _kernel()
    empty = np.zeros(1)
    coef = np.zeros((1, 8))
    if isinstance(traj, Circle):
        p = [traj.radius, traj.omega, traj.cx, traj.cy, traj._rw, traj._rw2]
        return fk.reference_table(fk.TRAJ_CIRCLE, np.array(p), empty, coef, n, dt)
    if isinstance(traj, Eight):
        p = [traj.amp_x, traj.amp_y, traj.omega, traj.cx, traj.cy, traj._vx, traj._vy, traj._ax, traj._ay]
        return fk.reference_table(fk.TRAJ_EIGHT, np.array(p), empty, coef, n, dt)
    if isinstance(traj, Square):
        from wmr.trajectories import _SIDE_DIRS

        p = [traj._period, traj.speed, traj._piece, traj._straight, traj.corner_radius, traj._acc]
        for k in range(4):
            p += [*_SIDE_DIRS[k], *traj._starts[k], *traj._centres[k]]
        return fk.reference_table(fk.TRAJ_SQUARE, np.array(p), empty, coef, n, dt)
    assert isinstance(traj, Waypoints)
    p = [*traj._first, *traj._last]
    knots, coefs = np.array(traj._knots, dtype=float), np.array(traj._coef, dtype=float)
    return fk.reference_table(fk.TRAJ_WAYPOINTS, np.array(p), knots, coefs, n, dt)


def estimator_arrays(rs: Resolved, n_fb: int, n_frames: int) -> tuple[np.ndarray, ...]:
    """The state of :mod:`wmr.fast_ekf`'s filter before the first input, sized for the whole run."""
    from wmr.estimator import CHI2_3, EstimatorParams, make_estimator

    c = rs.cfg
    est = make_estimator(c.estimator_used, c.estimator_params, c.robot.r, c.robot.b)
    p = est.p if c.estimator_used == "ekf" else EstimatorParams()
    prm = [
        p.pose_sigma_m, p.pose_sigma_rad, p.wheel_sigma, p.slip_v_walk, p.slip_w_walk, p.slip_lat_walk,
        p.pose_walk_m, CHI2_3[p.gate_p], p.history_s, p.lost_after_s, p.reinit_after_s, p.smooth_s, p.r, p.b,
    ]  # fmt: skip
    cap = n_fb + n_frames + 2  # history entries: never more than the run's samples and poses
    nan = math.nan
    return (
        np.zeros(cap), np.zeros(cap, dtype=np.int64), np.zeros((cap, 3)), np.zeros((cap, 6)), np.zeros((cap, 6, 6)),
        np.zeros(2, dtype=np.int64),
        np.array([0.0, 0.0, nan, 0.0, 0.0, 0.0, nan, nan, nan, nan, nan]),
        np.zeros(4, dtype=np.int64),
        np.array(prm, dtype=float),
        np.diag([p.pose_sigma_m**2, p.pose_sigma_m**2, p.pose_sigma_rad**2]),
        np.zeros(n_fb + 1), np.zeros(n_fb + 1), np.zeros(n_fb + 1), np.zeros(2, dtype=np.int64),
        np.zeros(cap), np.zeros(cap, dtype=np.int64), np.zeros((cap, 3)),
    )  # fmt: skip


def run_fast(rs: Resolved, progress: Callable[[float], None] | None = None) -> RunResult:
    """One run on the fast path (the caller has checked :func:`why_not_fast`)."""
    fk = _kernel()
    from wmr.config import initial_pose

    if not _COMPILED:  # load (or compile) the machine code first: wall_time_s is the run's alone
        _compiling_note()
        warm_up()
    t_wall = time.perf_counter()
    c = rs.cfg
    profile = rs.profile
    dt = 1.0 / c.physics_hz
    total_steps = round(c.duration * c.physics_hz)
    n_ctrl = math.floor(c.duration * c.control_hz + 1e-9)
    ks = np.arange(n_ctrl, dtype=float)
    i0 = np.rint(ks * c.physics_hz / c.control_hz).astype(np.int64)
    i1 = np.minimum(np.rint((ks + 1.0) * c.physics_hz / c.control_hz).astype(np.int64), total_steps)
    # The payload carried at each control step and the plant constants for it.
    t_ctrl = i0 * dt
    changes = sorted(profile.payload_changes, key=lambda ch: ch.t)
    adds = np.zeros(n_ctrl)
    for ch in changes:  # the last change at or before t wins, as payload_add_at
        adds[t_ctrl >= ch.t] = ch.add_kg
    levels, which = np.unique(adds, return_inverse=True)
    consts = np.array([list(plant_consts(rs.plant, float(a))) for a in levels], dtype=float)
    grid = _grid(profile, dt, total_steps + 1)
    frames = camera_frames(rs.camera, c.duration, c.physics_hz, np.random.default_rng(c.seed))
    looked_at = np.zeros(total_steps + 1, dtype=bool)  # the steps where the laws look at D
    looked_at[0] = True
    looked_at[i0] = True
    looked_at[frames.capture_step] = True
    ref = _reference(rs.trajectory, total_steps + 1, dt, np.flatnonzero(looked_at))
    if len(frames) > 1 and not (np.diff(frames.capture_step) >= 0).all():
        raise AssertionError("camera frames out of capture order")
    n_fb = math.floor(c.duration * c.feedback_hz + 1e-9)
    fb = np.rint(np.arange(1, n_fb + 1, dtype=float) * c.physics_hz / c.feedback_hz).astype(np.int64)
    s0 = initial_state(initial_pose(rs.trajectory, c.initial_offset))
    state = np.array([float(v) for v in s0], dtype=float)
    kind, law_p = _law_vector(rs)
    e = estimator_arrays(rs, n_fb, len(frames))
    rows = np.empty(((n_ctrl + c.log_every - 1) // c.log_every, len(COLUMNS)), dtype=float)
    assert len(COLUMNS) == fk.N_COLUMNS
    n_rows, finite = fk.run(
        state, consts, which.astype(np.int64), adds, grid, ref,
        i0, i1, frames.capture_step.astype(np.int64), frames.arrival_s.astype(float),
        frames.lost.astype(np.bool_), np.ascontiguousarray(frames.noise, dtype=float), fb,
        kind, law_p, float(c.ramp_used), bool(c.observer_wheels_used), float(c.control_hz), float(c.load_kg),
        2.0 * math.pi / TICKS_PER_REV, int(c.log_every), rows, c.estimator_used == "ekf", e,
    )  # fmt: skip
    data = rows[:n_rows]
    if finite and data.size and not np.isfinite(data[:, : COLUMNS.index("saturated")]).all():
        finite = False
    if progress is not None:
        progress(1.0)
    return RunResult(data, time.perf_counter() - t_wall, bool(finite), rs.to_dict(), rs.trajectory.period)


def warm_up() -> float:
    """Compile the kernel (or load it from numba's cache) now rather than in the first run; seconds taken."""
    from wmr.config import ExperimentConfig, resolve

    global _COMPILED
    _COMPILED = True
    t0 = time.perf_counter()
    run_fast(resolve(ExperimentConfig(duration=0.1, pose_latency_s=0.02)))  # the EKF and every law's code
    while _NOTE:
        _NOTE.pop().cancel()
    return time.perf_counter() - t0


if __name__ == "__main__":  # `python -m wmr.fast`, as `make install` runs it
    if importlib.util.find_spec("numba") is None:
        raise SystemExit("wmr.fast: numba is not installed; simulations run on the reference path")
    print(f"wmr.fast: the compiled simulation is ready ({warm_up():.1f} s)")

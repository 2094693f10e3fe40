"""Benchmarks of the core: controller step time and simulation speed (``make bench``).

Every figure is reported next to a reference measured in the same process and run, as a
ratio of medians, because these machines are shared and absolute times wander:

- DOB controller step (pure-Python scalar code, what the services run) against a plain NumPy
  implementation of the same step (``numpy_dob_step`` below, checked to give the same
  command), both fed the same recorded inputs;
- a 120 s closed-loop run at 1 kHz physics on the reference path: wall time and real-time factor (simulated seconds
  per wall second, target >= 100), and the same run through the realistic camera (30 Hz,
  66 ms, 0.5 mm) with the EKF, as a ratio to it;
- the EKF's calls (a wheel sample; a camera pose, which re-filters its history) against the
  DOB step, and the share of one core it takes at 100 Hz wheels and a 30 Hz camera (what the
  live controller spends on it);
- the compiled fast path (``wmr.fast``) against the reference: a 120 s run at 1 kHz control
  and 1 kHz physics (target >= 200x real time), and batches of 256 configurations of 120 s at
  100 Hz (every law, trajectory and profile; a perfect camera, then a 30 Hz camera with the
  EKF) run one after the other on one core, as throughput against the reference path's,
  measured on a sample of the same configurations (target >= 30x).

Writes ``bench/results/core.json`` (not committed) and prints a table.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from wmr.config import ExperimentConfig
from wmr.controllers.dob import DobLaw, DobParams
from wmr.estimator import SlipEkf
from wmr.sim import simulate
from wmr.types import Pose, RefSample


def recorded_inputs(n: int) -> list[tuple[float, Pose, RefSample]]:
    """(t, measured pose, reference) of a realistic 100 Hz circle run, ``n`` steps."""
    run = simulate(ExperimentConfig(disturbance="realistic", load_kg=5.0, duration=n / 100.0))
    cols = [run.col(k) for k in ("t", "x", "y", "theta", "x_d", "y_d", "xd_dot", "yd_dot")]
    out = []
    for t, x, y, th, xd, yd, vx, vy in zip(*cols, strict=True):
        out.append(
            (
                float(t),
                Pose(float(x), float(y), float(th)),
                RefSample(float(t), float(xd), float(yd), float(vx), float(vy), 0.0, 0.0),
            )
        )
    return out


class NumpyDob:
    """The same DOB step as ``DobLaw`` (exact observer, reference delta band), written the
    obvious way with NumPy arrays and ``np.linalg.solve``. Only for comparison."""

    def __init__(self, p: DobParams) -> None:
        self.p = p
        self.lam = np.diag([p.lambda1, p.lambda2])
        self.L = np.array([p.L1, p.L2])
        self.prev: dict | None = None

    def h(self, e1: float, e2: float) -> np.ndarray:
        r, b = self.p.r, self.p.b
        return np.array([[(e2 / b - 1) * r / 2, -(e2 / b + 1) * r / 2], [-e1 * r / (2 * b), e1 * r / (2 * b)]])

    def step(self, t: float, pose: Pose, ref: RefSample) -> np.ndarray:
        p = self.p
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        T = np.array([[c, s], [-s, c]])
        e = T @ np.array([ref.x - pose.x, ref.y - pose.y])
        w = T @ np.array([ref.vx, ref.vy])
        speed_ref = float(np.hypot(ref.vx, ref.vy))
        if abs(e[0]) > p.delta:
            e1u = e[0]
        else:
            soft = float(np.clip(w[0] / (0.5 * speed_ref + 1e-3), -1.0, 1.0))
            if abs(soft) < 1e-3:
                soft = math.copysign(1e-3, soft)
            e1u = p.delta / soft
        h_obs = self.h(e[0], e[1])
        if self.prev is None:
            dhat = np.zeros(2)
        else:
            q = self.prev
            dt = t - q["t"]
            m = (e - q["e"]) / dt - 0.5 * (q["w"] + w) - 0.5 * (q["hv"] + h_obs @ q["v"])
            a = np.exp(-self.L * dt)
            dhat = a * q["dhat"] + (1 - a) * m
        u = self.lam @ e + w + dhat
        v = np.linalg.solve(self.h(e1u, e[1]), -u)
        if abs(e[0]) < p.delta:
            yaw_ff = (ref.vx * ref.ay - ref.vy * ref.ax) / max(ref.vx**2 + ref.vy**2, 1e-6)
            blend = 1 - abs(e[0]) / p.delta
            yaw_add, speed_add = blend * yaw_ff, blend * e[1] * yaw_ff
            v = v + np.array([speed_add + p.b * yaw_add, speed_add - p.b * yaw_add]) / p.r
        peak = np.max(np.abs(v))
        if peak > p.wheel_speed_limit:
            v = v * (p.wheel_speed_limit / peak)
        self.prev = {"t": t, "e": e, "w": w, "hv": h_obs @ v, "v": v, "dhat": dhat}
        return v


def time_calls(fn, inputs, repeats: int) -> list[float]:  # type: ignore[no-untyped-def]
    """Per-call wall times in microseconds, ``repeats`` passes over ``inputs``."""
    times = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        for t, pose, ref in inputs:
            t0 = clock()
            fn(t, pose, ref)
            times.append((clock() - t0) / 1000.0)
    return times


def time_estimator() -> tuple[list[float], list[float], int]:
    """Per-call times (us) of SlipEkf.wheels and .camera replaying a realistic 60 s run: its
    100 Hz measured wheel speeds, and its true pose every third sample, 66 ms late (so each
    pose re-filters about 7 wheel samples). Also the poses the gate refused (should be 0)."""
    run = simulate(
        ExperimentConfig(disturbance="realistic", load_kg=5.0, duration=60.0, control_hz=100.0, camera_hz=30.0,
                         pose_latency_s=0.066)
    )  # fmt: skip
    t, wr, wl = run.col("t"), run.col("omega_r_meas"), run.col("omega_l_meas")
    x, y, th = run.col("x_true"), run.col("y_true"), run.col("theta_true")
    ekf = SlipEkf()
    clock = time.perf_counter_ns
    wheel_us, camera_us = [], []
    late = round(0.066 * 100)
    for i in range(1, t.size):
        t0 = clock()
        ekf.wheels(float(t[i]), float(wr[i]), float(wl[i]))
        wheel_us.append((clock() - t0) / 1000.0)
        if i % 3 == 0 and i > late:
            j = i - late
            t0 = clock()
            ekf.camera(float(t[j]), Pose(float(x[j]), float(y[j]), float(th[j])), float(t[i]))
            camera_us.append((clock() - t0) / 1000.0)
    return wheel_us, camera_us, ekf.status.rejected


def batch_configs(camera: bool) -> list[ExperimentConfig]:
    """256 configurations of 120 s at 100 Hz control: every law, trajectory and disturbance profile,
    with loads and seeds; ``camera``: through a 30 Hz camera with latency and noise (the EKF)."""
    import itertools

    from wmr.controllers import CONTROLLERS
    from wmr.disturbances import BUILTIN_PROFILES

    laws, profiles = sorted(CONTROLLERS)[:6], sorted(BUILTIN_PROFILES)
    grid = itertools.product(laws, ("circle", "eight", "square"), profiles, (0.0, 5.0), range(2))
    cfgs = []
    for law, traj, profile, load, seed in itertools.islice(grid, 256):
        extra: dict[str, float] = {}
        if camera:
            extra = {"camera_hz": 30.0, "pose_latency_s": (0.0, 0.033, 0.066, 0.1)[seed + 2 * (load > 0)]}
            extra |= {"pose_noise_m": 0.0005, "pose_noise_rad": 0.0035}
        cfgs.append(
            ExperimentConfig(
                controller=law, trajectory=traj, disturbance=profile, load_kg=load, seed=seed, duration=120.0, **extra
            )
        )
    return cfgs


def bench_fast_path() -> dict[str, object]:
    """The compiled path against the reference, measured here: one long 1 kHz run, and batches."""
    from dataclasses import replace

    from wmr.fast import warm_up
    from wmr.sim import simulate_many

    warm_up()
    one = ExperimentConfig(disturbance="realistic", load_kg=5.0, duration=120.0, control_hz=1000.0)
    fast_w = [simulate(replace(one, engine="fast", seed=i)).wall_time_s for i in range(5)]
    ref_w = [simulate(replace(one, engine="reference", seed=i)).wall_time_s for i in range(2)]
    result: dict[str, object] = {
        "one_run_1khz": {
            "fast_wall_s_median": statistics.median(fast_w),
            "reference_wall_s_median": statistics.median(ref_w),
            "fast_real_time_factor": 120.0 / statistics.median(fast_w),
            "reference_real_time_factor": 120.0 / statistics.median(ref_w),
            "speedup": statistics.median(ref_w) / statistics.median(fast_w),
        }
    }
    batches = {}
    for name, camera in (("perfect camera, no estimator", False), ("30 Hz camera, latency, noise, EKF", True)):
        cfgs = batch_configs(camera)
        t0 = time.perf_counter()
        simulate_many(replace(c, engine="fast") for c in cfgs)
        fast_s = time.perf_counter() - t0
        sample = cfgs[:: len(cfgs) // (8 if not camera else 4)]  # evenly over the laws and trajectories
        t0 = time.perf_counter()
        simulate_many(replace(c, engine="reference") for c in sample)
        ref_s = time.perf_counter() - t0
        batches[name] = {
            "configs": len(cfgs),
            "fast_total_s": fast_s,
            "fast_runs_per_s": len(cfgs) / fast_s,
            "reference_sampled": len(sample),
            "reference_runs_per_s": len(sample) / ref_s,
            "throughput_ratio": (len(cfgs) / fast_s) / (len(sample) / ref_s),
        }
    result["batches"] = batches
    return result


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def main() -> int:
    inputs = recorded_inputs(6000)
    p = DobParams()

    # Same command from both implementations, or the comparison means nothing.
    law, state = DobLaw(p), DobLaw(p).initial_state()
    ref_impl = NumpyDob(p)
    worst = 0.0
    for t, pose, ref in inputs:
        state, cmd, _ = law.update(state, t, pose, ref)
        v = ref_impl.step(t, pose, ref)
        worst = max(worst, abs(cmd.right - v[0]), abs(cmd.left - v[1]))
    if worst > 1e-9:
        print(f"numpy reference disagrees with DobLaw by {worst:g} rad/s", file=sys.stderr)
        return 1

    def ours() -> object:
        law = DobLaw(p)
        box = [law.initial_state()]

        def call(t: float, pose: Pose, ref: RefSample) -> None:
            box[0], _, _ = law.update(box[0], t, pose, ref)

        return call

    def theirs() -> object:
        impl = NumpyDob(p)
        return impl.step

    ours_us, numpy_us = [], []
    for _ in range(3):  # interleave so both see the same machine load
        ours_us += time_calls(ours(), inputs, 1)
        numpy_us += time_calls(theirs(), inputs, 1)

    rtf, walls, cam_walls = [], [], []
    camera = {"camera_hz": 30.0, "pose_latency_s": 0.066, "pose_noise_m": 0.0005, "pose_noise_rad": 0.0035}
    for _ in range(3):  # the reference path (the readable step functions)
        run = simulate(ExperimentConfig(disturbance="realistic", load_kg=5.0, duration=120.0, engine="reference"))
        walls.append(run.wall_time_s)
        rtf.append(120.0 / run.wall_time_s)
        cam = simulate(
            ExperimentConfig(disturbance="realistic", load_kg=5.0, duration=120.0, engine="reference", **camera)
        )
        cam_walls.append(cam.wall_time_s)
    wheel_us, camera_us, refused = time_estimator()
    fast = bench_fast_path()

    result = {
        "controller_step_us": {"median": statistics.median(ours_us), "p99": pct(ours_us, 99), "samples": len(ours_us)},
        "numpy_step_us": {"median": statistics.median(numpy_us), "p99": pct(numpy_us, 99), "samples": len(numpy_us)},
        "numpy_over_ours_median": statistics.median(numpy_us) / statistics.median(ours_us),
        "numpy_over_ours_p99": pct(numpy_us, 99) / pct(ours_us, 99),
        "sim_120s_1khz": {
            "wall_s_median": statistics.median(walls),
            "real_time_factor_median": statistics.median(rtf),
            "runs": len(rtf),
        },
        "commands_agree_to_rad_s": worst,
        "sim_120s_camera_ekf": {
            "wall_s_median": statistics.median(cam_walls),
            "over_perfect_camera_median": statistics.median(cam_walls) / statistics.median(walls),
        },
        "ekf_wheel_sample_us_median": statistics.median(wheel_us),
        "ekf_camera_pose_us_median": statistics.median(camera_us),
        "ekf_wheel_over_dob_step": statistics.median(wheel_us) / statistics.median(ours_us),
        "ekf_camera_over_dob_step": statistics.median(camera_us) / statistics.median(ours_us),
        "ekf_poses_refused": refused,
        "ekf_core_share_live": (100 * statistics.median(wheel_us) + 30 * statistics.median(camera_us)) / 1e6,
        "fast_path": fast,
    }
    out = Path(__file__).parent / "results" / "core.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    c, n = result["controller_step_us"], result["numpy_step_us"]
    print("core benchmark (medians; ratios measured in this run)")
    print(f"  DOB step, scalar Python : median {c['median']:6.2f} us  p99 {c['p99']:6.2f} us  ({c['samples']} steps)")
    print(f"  DOB step, plain NumPy   : median {n['median']:6.2f} us  p99 {n['p99']:6.2f} us")
    ratio_med, ratio_p99 = result["numpy_over_ours_median"], result["numpy_over_ours_p99"]
    print(f"  NumPy / ours            : {ratio_med:.1f}x at the median, {ratio_p99:.1f}x at p99")
    s = result["sim_120s_1khz"]
    wall, rtf = s["wall_s_median"], s["real_time_factor_median"]
    print(f"  120 s run, 1 kHz physics, 100 Hz control: {wall:.2f} s wall, {rtf:.0f}x real time (target >= 100x)")
    e = result["sim_120s_camera_ekf"]
    print(
        f"  same run, realistic camera + EKF: {e['wall_s_median']:.2f} s wall, {e['over_perfect_camera_median']:.1f}x"
    )
    print(
        f"  EKF wheel sample        : median {result['ekf_wheel_sample_us_median']:6.1f} us "
        f"({result['ekf_wheel_over_dob_step']:.1f}x a DOB step)"
    )
    print(
        f"  EKF camera pose         : median {result['ekf_camera_pose_us_median']:6.1f} us "
        f"({result['ekf_camera_over_dob_step']:.1f}x a DOB step; re-filters its 0.5 s history)"
    )
    share = 100 * result["ekf_core_share_live"]
    print(f"  EKF live load           : {share:.2f} % of one core (100 Hz wheels, 30 Hz camera)")
    f1 = fast["one_run_1khz"]
    print(
        f"  fast path, 120 s at 1 kHz control and physics: {f1['fast_wall_s_median']:.3f} s wall, "
        f"{f1['fast_real_time_factor']:.0f}x real time (target >= 200x); "
        f"reference {f1['reference_wall_s_median']:.2f} s ({f1['reference_real_time_factor']:.0f}x): "
        f"{f1['speedup']:.0f}x faster"
    )
    for name, b in fast["batches"].items():
        print(
            f"  batch of {b['configs']} x 120 s at 100 Hz ({name}): {b['fast_runs_per_s']:.1f} runs/s on one core, "
            f"reference {b['reference_runs_per_s']:.2f} runs/s ({b['reference_sampled']} of them one by one): "
            f"{b['throughput_ratio']:.0f}x (target >= 30x)"
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

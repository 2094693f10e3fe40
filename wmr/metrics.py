"""Summary figures of one run, computed from its per-control-step columns.

Errors are the true |e| = |r_D - r_M| (the simulator knows the true pose), so measurement noise
does not flatter or hurt a controller's score. "Steady" means t >= settle_s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from wmr.sim import COLUMNS, RunResult

MAX_LOOPS = 10_000  #: per-loop figures are listed for at most this many loops


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _max(x: np.ndarray) -> float:
    return float(np.max(x)) if x.size else math.nan


def compute_metrics(run: RunResult, settle_s: float, wheel_speed_limit: float) -> dict[str, Any]:
    """The metrics of ``metrics.json``; NaN where a window is empty (JSON writes it as null)."""
    d = run.data
    c = {name: d[:, i] for i, name in enumerate(COLUMNS)}
    t = c["t"]
    steady = t >= settle_s
    e = c["e_norm"]
    cmd_r, cmd_l = c["omega_r_cmd"], c["omega_l_cmd"]
    step = np.maximum(np.abs(np.diff(cmd_r)), np.abs(np.diff(cmd_l)))
    step_steady = step[steady[1:]] if step.size else step
    tv = np.abs(np.diff(cmd_r)) + np.abs(np.diff(cmd_l))
    tv_steady = tv[steady[1:]] if tv.size else tv
    obs = np.hypot(c["d1"] - c["dhat1"], c["d2"] - c["dhat2"])
    lumped = np.hypot(c["dl1"] - c["dhat1"], c["dl2"] - c["dhat2"])
    # One control period past the last step. The median step, since a camera run's first rows
    # share t = 0 (the controller waits for its first pose) and would make it look shorter.
    sim_time = float(t[-1] - t[0] + np.median(np.diff(t))) if t.size > 1 else 0.0
    wall = run.wall_time_s
    m: dict[str, Any] = {
        "rms_error_m": _rms(e),
        "max_error_m": _max(e),
        "steady_rms_error_m": _rms(e[steady]),
        "steady_max_error_m": _max(e[steady]),
        "max_wheel_speed_rad_s": _max(np.maximum(np.abs(c["omega_r"]), np.abs(c["omega_l"]))),
        "max_wheel_cmd_rad_s": _max(np.maximum(np.abs(cmd_r), np.abs(cmd_l))),
        "wheel_speed_limit_rad_s": wheel_speed_limit,
        "max_cmd_step_rad_s": _max(step_steady),
        "max_cmd_step_all_rad_s": _max(step),
        "steady_cmd_total_variation_rad_s": float(np.sum(tv_steady)) if tv_steady.size else math.nan,
        "saturation_fraction": float(np.mean(c["saturated"])) if t.size else math.nan,
        "steady_saturation_fraction": float(np.mean(c["saturated"][steady])) if steady.any() else math.nan,
        "observer_rms_error": _rms(obs[steady]),
        "observer_rms_error_lumped": _rms(lumped[steady]),
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "real_time_factor": sim_time / wall if wall > 0 else math.inf,
        "finite": bool(run.finite),
        "steps": int(t.size),
    }
    if run.period and t.size and math.isfinite(sim_time):
        # Whole loops only; a loop's figures cover [k T, (k + 1) T). A trajectory looping
        # faster than the control rate has no loops worth listing (and could have billions).
        loops = (sim_time + 1e-9) // run.period
        n_loops = int(loops) if loops <= min(MAX_LOOPS, t.size) else 0
        if n_loops:
            loop = np.floor(t / run.period).astype(np.int64)
            inside = (loop >= 0) & (loop < n_loops)
            idx, err = loop[inside], e[inside]
            count = np.bincount(idx, minlength=n_loops)
            mean_sq = np.bincount(idx, weights=err * err, minlength=n_loops) / np.maximum(count, 1)
            worst = np.full(n_loops, -np.inf)
            np.maximum.at(worst, idx, err)
            m["per_loop"] = [
                {
                    "loop": k + 1,
                    "rms_error_m": float(np.sqrt(mean_sq[k])) if count[k] else math.nan,
                    "max_error_m": float(worst[k]) if count[k] else math.nan,
                }
                for k in range(n_loops)
            ]
    return m


#: The metrics shown in summaries, in order, with a short heading and a scale for display.
SUMMARY_FIELDS: tuple[tuple[str, str, float], ...] = (
    ("steady_rms_error_m", "steady RMS |e| (mm)", 1000.0),
    ("steady_max_error_m", "steady max |e| (mm)", 1000.0),
    ("rms_error_m", "RMS |e| (mm)", 1000.0),
    ("max_cmd_step_rad_s", "max cmd step (rad/s)", 1.0),
    ("max_wheel_speed_rad_s", "max wheel (rad/s)", 1.0),
    ("saturation_fraction", "saturated", 1.0),
    ("observer_rms_error", "obs. RMS err (m/s)", 1.0),
    ("real_time_factor", "x real time", 1.0),
)


def format_metrics(m: dict[str, Any]) -> str:
    """The metrics of one run as the lines ``wmr experiment`` prints."""

    def mm(k: str) -> str:
        v = m.get(k)
        return "n/a" if v is None or v != v else f"{v * 1000:.3f} mm"

    def num(k: str, fmt: str, unit: str) -> str:
        v = m.get(k)
        return "n/a" if v is None or v != v else f"{format(v, fmt)} {unit}"

    steady = m.get("steady_rms_error_m")
    empty = steady is None or steady != steady
    return "\n".join(
        (["note: the run ends before the settling time (--settle-s): no steady-state figures"] if empty else [])
        + [
            f"steady RMS |e|   {mm('steady_rms_error_m')}   (max {mm('steady_max_error_m')})",
            f"whole-run RMS    {mm('rms_error_m')}   (max {mm('max_error_m')})",
            f"max cmd step     {num('max_cmd_step_rad_s', '.3f', 'rad/s')} after settling",
            f"max wheel speed  {m['max_wheel_speed_rad_s']:.2f} rad/s (limit {m['wheel_speed_limit_rad_s']:g})",
            f"saturated        {100 * m['saturation_fraction']:.1f} % of steps",
            f"observer RMS err {num('observer_rms_error', '.3g', 'm/s')}",
            f"speed            {m['real_time_factor']:.0f}x real time ({m['wall_time_s']:.2f} s wall)",
            f"finite           {'yes' if m['finite'] else 'NO - the run diverged'}",
        ]
        + (
            [
                f"camera           {m['pose_rate_hz']:.1f} poses/s, latency {num('pose_latency_s', '.3f', 's')} "
                f"(median, as the controller measured it); {m.get('poses_rejected', 0)} refused by the "
                f"estimator's gate, {m.get('estimator_reinits', 0)} re-initialisation(s)"
            ]
            if "pose_rate_hz" in m
            else []
        )
    )

"""The robustness map of a campaign: its runs' mean figures over camera latency and noise.

:func:`robustness_map` builds it from the summary rows; :mod:`wmr.campaign.summary` writes it
as a Markdown table and :func:`wmr.report.write_robustness` draws it (``robustness.png``).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from wmr.controllers import controller_label
from wmr.metrics import finite_values

#: The metrics of the robustness map: (key, scale to the shown unit, label with that unit).
ROBUSTNESS_METRICS = (
    ("steady_rms_error_m", 1e3, "steady RMS |e| (mm)"),
    ("max_cmd_step_rad_s", 1.0, "largest steady command step (rad/s)"),
)
#: Settings besides the camera that give the robustness map a row pair of its own where they vary.
_MAP_GROUP_KEYS = (
    "disturbance", "load_kg", "control_hz", "camera_hz", "pose_jitter_s", "pose_dropout", "estimator", "duration",
)  # fmt: skip


@dataclass(frozen=True)
class RobustnessMap:
    """The mean figures of a campaign's runs per group, controller, camera latency and noise.

    ``groups`` name the row pairs of the map: the trajectory, plus the settings of
    ``_MAP_GROUP_KEYS`` that vary; ``fixed`` words for the settings every run shares.
    ``latencies`` are in s, ``noises`` (position std m, heading std rad) pairs, both ascending.
    ``means[(group, controller, latency, noise)][metric]`` is the mean over that combination's
    runs (over its seeds) of their finite values, NaN if none is finite; a combination without
    runs is absent.
    """

    groups: tuple[str, ...]
    controllers: tuple[str, ...]
    latencies: tuple[float, ...]
    noises: tuple[tuple[float, float], ...]
    fixed: tuple[str, ...]
    means: dict[tuple[str, str, float, tuple[float, float]], dict[str, float]]


def _setting_words(key: str, value: Any) -> str:
    if key == "load_kg":
        return f"payload {value:g} kg"
    if key in ("control_hz", "camera_hz"):
        return f"{key.split('_')[0]} {value:g} Hz"
    if key == "pose_jitter_s":
        return f"jitter {1e3 * value:g} ms"
    if key == "pose_dropout":
        return f"dropout {value:.0%}"
    if key == "duration":
        return f"{value:g} s runs"
    return f"{key} {value}"


def _noise(row: Mapping[str, Any]) -> tuple[float, float]:
    return float(row.get("pose_noise_m") or 0.0), float(row.get("pose_noise_rad") or 0.0)


def noise_label(noise: tuple[float, float]) -> str:
    """A camera noise level, position and heading std (m, rad), as ``0`` or ``1 mm / 0.3°``."""
    metres, rad = noise
    if not metres and not rad:
        return "0"
    deg = math.degrees(rad)
    heading = f"{deg:.1f}".rstrip("0").rstrip(".") if deg >= 0.1 else f"{deg:.1g}"
    return f"{1e3 * metres:.3g} mm / {heading}°"


def robustness_map(rows: Iterable[dict[str, Any]]) -> RobustnessMap | None:
    """The figures of ``rows`` over camera latency and noise; None unless the runs vary either."""
    rows = list(rows)
    latencies = sorted({float(r.get("pose_latency_s") or 0.0) for r in rows})
    noises = sorted({_noise(r) for r in rows})
    if len(latencies) < 2 and len(noises) < 2:
        return None
    varying = [k for k in _MAP_GROUP_KEYS if len({r.get(k) for r in rows}) > 1]
    shared = {k: rows[0].get(k) for k in _MAP_GROUP_KEYS if k not in varying and k != "duration"}
    fixed = [_setting_words(k, v) for k, v in shared.items() if v or k not in ("pose_jitter_s", "pose_dropout")]

    def group(r: Mapping[str, Any]) -> str:
        params = " ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in (r.get("trajectory_params") or {}).items()
        )
        words = [" ".join([str(r["trajectory"]), params]).strip(), *(_setting_words(k, r.get(k)) for k in varying)]
        return " / ".join(words)

    members: dict[tuple[str, str, float, tuple[float, float]], list[dict[str, Any]]] = {}
    for r in rows:
        key = (group(r), controller_label(r), float(r.get("pose_latency_s") or 0.0), _noise(r))
        members.setdefault(key, []).append(r)
    means: dict[tuple[str, str, float, tuple[float, float]], dict[str, float]] = {}
    for key, runs in members.items():
        means[key] = {}
        for metric, _, _ in ROBUSTNESS_METRICS:
            vals = finite_values(runs, metric)
            means[key][metric] = statistics.fmean(vals) if vals else math.nan
    return RobustnessMap(
        tuple(dict.fromkeys(k[0] for k in members)),
        tuple(dict.fromkeys(k[1] for k in members)),
        tuple(latencies),
        tuple(noises),
        tuple(fixed),
        means,
    )

"""Runs side by side: ``wmr compare RUN_DIR... --out compare.png``.

A run folder is what ``wmr experiment`` (offline or ``--live``), a campaign or the dashboard's
load test writes: ``metrics.json`` and ``timeseries.csv`` (``config.json`` names the
trajectory and controller). A folder that holds run folders (a campaign's, the dashboard's
results folder) stands for every run in it. The figure overlays the true tracking error
``|e|`` against time and puts each run's per-loop RMS error side by side (its steady RMS when
the trajectory has no loops); :func:`compare_table` is the same as text.
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from wmr.errors import ConfigError

_DPI = 110
_NEEDED = ("metrics.json", "timeseries.csv")


@dataclass
class RunView:
    """What a comparison needs of one run folder."""

    folder: pathlib.Path
    label: str
    t: np.ndarray  #: s
    error: np.ndarray  #: true |e|, m
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def loops(self) -> list[float]:
        """Per-loop RMS |e| (m), in loop order (empty without whole loops)."""
        return [float(row["rms_error_m"]) for row in self.metrics.get("per_loop") or []]


def is_run(folder: pathlib.Path) -> bool:
    return all((folder / name).is_file() for name in _NEEDED)


def find_runs(paths: list[pathlib.Path]) -> list[pathlib.Path]:
    """The run folders given, a folder of runs standing for the runs in it (in name order, at
    any depth). ConfigError naming a path that is neither."""
    out: list[pathlib.Path] = []
    for p in paths:
        if not p.is_dir():
            raise ConfigError(f"{p}: no such folder")
        if is_run(p):
            out.append(p)
            continue
        inside = sorted(m.parent for m in p.rglob("metrics.json") if is_run(m.parent))
        if not inside:
            raise ConfigError(f"{p}: not a run folder (no {' and '.join(_NEEDED)}) and no run folders in it")
        out.extend(inside)
    return list(dict.fromkeys(out))


def _label(folder: pathlib.Path, config: dict[str, Any]) -> str:
    traj = (config.get("trajectory") or {}).get("name", "")
    ctrl = (config.get("controller") or {}).get("name", "")
    what = " ".join(w for w in (ctrl, traj) if w)
    return f"{folder.name} ({what})" if what else folder.name


def load_run(folder: pathlib.Path) -> RunView:
    """A run folder's error series and metrics; ConfigError naming the file that is wrong."""
    try:
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{folder / 'metrics.json'}: cannot read it ({exc})") from None
    config: dict[str, Any] = {}
    if (folder / "config.json").is_file():
        try:
            config = json.loads((folder / "config.json").read_text())
        except ValueError as exc:
            raise ConfigError(f"{folder / 'config.json'}: not JSON ({exc})") from None
    path = folder / "timeseries.csv"
    try:
        with path.open(newline="") as f:
            rows = csv.reader(f)
            header = next(rows)
            if "t" not in header or "e_norm" not in header:
                raise ConfigError(f"{path}: no t and e_norm columns (is it a run's time series?)")
            it, ie = header.index("t"), header.index("e_norm")
            data = [(float(r[it]), float(r[ie])) for r in rows if r]
    except (OSError, StopIteration, ValueError, IndexError) as exc:
        raise ConfigError(f"{path}: cannot read the run's time series ({exc})") from None
    arr = np.array(data, dtype=float).reshape(-1, 2)
    return RunView(folder, _label(folder, config), arr[:, 0], arr[:, 1], metrics)


def _mm(v: Any) -> str:
    return f"{1000 * v:.2f}" if isinstance(v, (int, float)) and math.isfinite(v) else "-"


def compare_table(runs: list[RunView]) -> str:
    """One line per run: steady RMS and max |e| (mm), and its per-loop RMS (mm)."""
    width = max(len(r.label) for r in runs)
    lines = [f"{'run':<{width}}  steady RMS  steady max  per-loop RMS (mm)"]
    for r in runs:
        m = r.metrics
        loops = " ".join(_mm(v) for v in r.loops) or "-"
        lines.append(f"{r.label:<{width}}  {_mm(m.get('steady_rms_error_m')):>10}  "
                     f"{_mm(m.get('steady_max_error_m')):>10}  {loops}")  # fmt: skip
    return "\n".join(lines)


def write_compare(runs: list[RunView], path: pathlib.Path, title: str = "") -> None:
    """``compare.png``: |e| against time, overlaid, and the per-loop RMS bars side by side."""
    fig = Figure(figsize=(10.0, 7.0), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title or f"{len(runs)} runs compared", fontsize="x-large")
    top, bottom = fig.subplots(2, 1, height_ratios=(3, 2))
    for i, r in enumerate(runs):
        top.plot(r.t, 1000 * r.error, lw=0.9, color=f"C{i % 10}", label=r.label)
    top.set_xlabel("t (s)")
    top.set_ylabel("|e| (mm)")
    top.set_yscale("symlog", linthresh=1.0)
    top.grid(True, which="both", alpha=0.3)
    top.legend(fontsize="small", loc="upper right")
    most = max((len(r.loops) for r in runs), default=0)
    width = 0.8 / len(runs)
    if most:
        for i, r in enumerate(runs):
            x = np.arange(1, len(r.loops) + 1) + (i - (len(runs) - 1) / 2) * width
            bottom.bar(x, 1000 * np.array(r.loops), width=width, color=f"C{i % 10}", label=r.label)
        bottom.set_xticks(range(1, most + 1))
        bottom.set_xlabel("loop")
        bottom.set_ylabel("RMS |e| per loop (mm)")
    else:  # no whole loops (waypoints, short runs): the steady RMS
        values = [r.metrics.get("steady_rms_error_m") for r in runs]
        bottom.bar(range(len(runs)), [1000 * v if isinstance(v, (int, float)) else 0.0 for v in values],
                   color=[f"C{i % 10}" for i in range(len(runs))])  # fmt: skip
        bottom.set_xticks(range(len(runs)), [r.folder.name for r in runs], rotation=20, ha="right")
        bottom.set_ylabel("steady RMS |e| (mm)")
    bottom.grid(True, axis="y", alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI, format="png")


__all__ = ["RunView", "compare_table", "find_runs", "is_run", "load_run", "write_compare"]

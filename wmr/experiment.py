"""One offline experiment to a folder: config.json, metrics.json, timeseries.csv, report.png.

The folder appears complete or not at all: everything is written to a hidden sibling folder
that is renamed into place at the end, so bad input, a crash or Ctrl-C leave no half-written
results behind (and an existing folder is only replaced with ``force``).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from wmr.errors import ConfigError
from wmr.metrics import compute_metrics
from wmr.sim import COLUMNS, ExperimentConfig, Resolved, RunResult, resolve, simulate


def json_ready(obj: Any) -> Any:
    """``obj`` with NaN and infinities replaced by None, so the JSON is standard."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.generic):
        return json_ready(obj.item())
    return obj


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(json_ready(data), indent=2, allow_nan=False) + "\n")


def write_timeseries(path: Path, run: RunResult) -> None:
    """One row per control step, columns :data:`wmr.sim.COLUMNS`, SI units."""
    np.savetxt(path, run.data, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.9g")


def check_out_dir(out: Path, force: bool) -> None:
    """Raise ConfigError if ``out`` holds anything and ``force`` is not set."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ConfigError(f"--out {out}: folder exists and is not empty (use --force to replace it)")


def run_experiment(
    cfg: ExperimentConfig | Resolved,
    out: Path,
    *,
    force: bool = False,
    report: bool = True,
    progress: Callable[[float], None] | None = None,
    title: str | None = None,
) -> dict[str, Any]:
    """Simulate ``cfg`` and write its results to ``out``. Returns the metrics.

    Raises ConfigError (before anything is written) for an invalid configuration or an
    occupied ``out``.
    """
    rs = cfg if isinstance(cfg, Resolved) else resolve(cfg)
    check_out_dir(out, force)
    out = Path(os.path.abspath(out))  # "." or "a/.." would otherwise have no usable name or parent
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        run = simulate(rs, progress)
        metrics = compute_metrics(run, rs.cfg.settle_s, rs.cfg.robot.wheel_speed_limit)
        write_json(tmp / "config.json", rs.to_dict())
        write_json(tmp / "metrics.json", metrics)
        write_timeseries(tmp / "timeseries.csv", run)
        if report:
            from wmr.report import write_report

            c = rs.cfg
            write_report(
                run,
                metrics,
                tmp / "report.png",
                title or f"{c.trajectory} / {c.controller} / {c.disturbance} / {c.load_kg:g} kg / {c.control_hz:g} Hz",
                c.settle_s,
            )
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return metrics

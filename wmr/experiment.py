"""One offline experiment to a folder: config.json, metrics.json, timeseries.csv, report.png.

The folder appears complete or not at all: everything is written to a hidden sibling folder
that is renamed into place at the end, so bad input, a crash or Ctrl-C leave no half-written
results behind (and an existing folder is only replaced with ``force``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from wmr.config import ExperimentConfig, Resolved, resolve
from wmr.errors import ConfigError
from wmr.metrics import compute_metrics
from wmr.sim import COLUMNS, RunResult, simulate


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


def _write_atomic_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling, so the file is whole or absent."""
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)


def check_out_dir(out: Path, force: bool) -> None:
    """Raise ConfigError if ``out`` holds anything and ``force`` is not set."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ConfigError(f"--out {out}: folder exists and is not empty (use --force to replace it)")


@contextlib.contextmanager
def staged_dir(out: Path, force: bool) -> Iterator[Path]:
    """A hidden sibling folder to write into; renamed to ``out`` only if the block succeeds.

    Raises ConfigError first if ``out`` is occupied and ``force`` is not set.
    """
    check_out_dir(out, force)
    out = Path(os.path.abspath(out))  # "." or "a/.." would otherwise have no usable name or parent
    made = [d for d in (out.parent, *out.parent.parents) if not d.exists()]  # deepest first
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
    except OSError as exc:
        _remove_empty(made)
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(made)  # a run that did not finish leaves no folder it made behind
        raise


def _remove_empty(folders: list[Path]) -> None:
    for d in folders:  # deepest first
        with contextlib.suppress(OSError):
            d.rmdir()


def write_run_files(
    folder: Path,
    config: dict[str, Any],
    run: RunResult,
    metrics: dict[str, Any],
    settle_s: float,
    title: str | None,
    timeseries: bool = True,
) -> None:
    """config.json, metrics.json, timeseries.csv (unless not ``timeseries``) and (if ``title`` is
    not None) report.png."""
    write_json(folder / "config.json", config)
    write_json(folder / "metrics.json", metrics)
    if timeseries:
        write_timeseries(folder / "timeseries.csv", run)
    if title is not None:
        from wmr.report import write_report

        write_report(run, metrics, folder / "report.png", title, settle_s)


def default_title(c: ExperimentConfig, live: bool = False) -> str:
    return f"{c.trajectory} / {c.controller} / {c.disturbance} / {c.load_kg:g} kg / {c.control_hz:g} Hz" + (
        " / live" if live else ""
    )


def run_experiment(
    cfg: ExperimentConfig | Resolved,
    out: Path,
    *,
    force: bool = False,
    report: bool = True,
    progress: Callable[[float], None] | None = None,
    title: str | None = None,
    timeseries: bool = True,
) -> dict[str, Any]:
    """Simulate ``cfg`` and write its results to ``out``. Returns the metrics.

    ``timeseries=False`` leaves out timeseries.csv (5.7 MB for 120 s at 100 Hz; a sweep of
    a thousand runs wants its metrics, not gigabytes of rows).

    Raises ConfigError (before anything is written) for an invalid configuration or an
    occupied ``out``.
    """
    rs = cfg if isinstance(cfg, Resolved) else resolve(cfg)
    with staged_dir(out, force) as tmp:
        run = simulate(rs, progress)
        metrics = compute_metrics(run, rs.cfg.settle_s, rs.cfg.robot.wheel_speed_limit)
        write_run_files(
            tmp, rs.to_dict(), run, metrics, rs.cfg.settle_s, (title or default_title(rs.cfg)) if report else None,
            timeseries,
        )  # fmt: skip
    return metrics

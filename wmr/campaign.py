"""Experiment campaigns: a matrix of runs from a TOML file, one folder each, and a summary.

File format (see ``experiments/paper.toml``)::

    description = "what this campaign shows"
    repetitions = 3       # optional: every run 3 times, seeds defaults.seed + 0, 1, 2
    [defaults]            # any ExperimentConfig field, applied to every run
    duration = 120
    [defaults.controller_params]
    delta = 0.01
    [matrix]              # every combination of the lists is one run; scalars are fixed
    trajectory = ["circle", "eight"]
    controller = ["dob", "nodob"]
    [[runs]]              # optional extra single runs (overrides on the defaults)
    trajectory = "square"

``[[matrix]]`` (an array of tables) gives several matrices; ``name = "load"`` in one puts
``load_`` before its folder names. Besides the ExperimentConfig fields every table takes
``loops`` and ``settle_loops``: the run's length and its settling time in whole loops of
its trajectory (they replace ``duration`` and ``settle_s``).

Runs go to ``OUT/<name>/``, each folder complete or absent (see :mod:`wmr.experiment`). A
campaign folder remembers its plan in ``campaign.json``; running the same command again
resumes: a run whose folder holds metrics for the same resolved configuration is not run
again, so an interrupted or crashed campaign continues where it stopped. ``force`` redoes
every run. ``summary.json`` and ``summary.md`` are rewritten after every run; runs that
differ only in their seed form a *cell* with mean and spread; ``comparison.png`` plots the
steady error against the payload per controller. A campaign that varies the camera (its
latency or its noise) also gets ``robustness.png``, a map of the figures over latency and noise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import itertools
import json
import math
import os
import re
import shutil
import statistics
import sys
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr.errors import ConfigError
from wmr.experiment import json_ready, run_experiment
from wmr.metrics import SUMMARY_FIELDS
from wmr.sim import ExperimentConfig, resolve

_FIELDS = {f.name for f in dataclasses.fields(ExperimentConfig)} - {"robot", "motor", "inner_loop"}
_LOOP_KEYS = {"loops", "settle_loops"}
_TOP_KEYS = {"description", "defaults", "matrix", "runs", "repetitions"}
MANIFEST = "campaign.json"
#: Metrics summarised per cell (mean, spread) in summary.json and summary.md.
CELL_METRICS = (
    "steady_rms_error_m",
    "steady_max_error_m",
    "rms_error_m",
    "max_error_m",
    "max_cmd_step_rad_s",
    "steady_saturation_fraction",
)
#: The metrics of the robustness map: (key, scale to the shown unit, label with that unit).
ROBUSTNESS_METRICS = (
    ("steady_rms_error_m", 1e3, "steady RMS |e| (mm)"),
    ("max_cmd_step_rad_s", 1.0, "largest steady command step (rad/s)"),
)
#: Settings besides the camera that give the robustness map a row pair of its own where they vary.
_MAP_GROUP_KEYS = (
    "disturbance", "load_kg", "control_hz", "camera_hz", "pose_jitter_s", "pose_dropout", "estimator", "duration",
)  # fmt: skip

#: Runs one planned run into the given (new or replaceable) folder and returns its metrics.
Runner = Callable[["PlannedRun", Path, bool], dict[str, Any]]


@dataclass(frozen=True)
class PlannedRun:
    name: str  #: folder name inside the campaign folder
    config: ExperimentConfig
    labels: dict[str, Any]  #: the values that vary across the campaign
    cell: str = ""  #: runs that differ only in their seed share a cell (default: ``name``)

    @property
    def cell_name(self) -> str:
        return self.cell or self.name


@dataclass(frozen=True)
class Campaign:
    source: str
    description: str
    runs: tuple[PlannedRun, ...]
    repetitions: int = 1


def _label(key: str, value: Any) -> str:
    if key == "load_kg":
        return f"{value:g}kg"
    if key == "control_hz":
        return f"{value:g}hz"
    if key == "seed":
        return f"seed{value}"
    if key in _LOOP_KEYS:
        return f"{value:g}{key.replace('_', '-')}"
    if isinstance(value, float):
        return f"{key}{value:g}"
    text = str(value)
    if "/" in text or text.endswith((".toml", ".json", ".csv")):
        text = Path(text).stem  # a file: its name is label enough
    # Safe in a shell and never hidden: no leading dash or dot.
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-").lstrip(".")


def _whole(source: str, where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
        raise ConfigError(f"{source}: {where}: {key} must be a positive number of loops, got {value!r}")
    return float(value)


def _rebase(values: Mapping[str, Any], base: Path) -> dict[str, Any]:
    """File names in a campaign (disturbance profiles, waypoint CSVs) relative to the campaign file."""

    def near(v: Any) -> Any:
        relative = isinstance(v, str) and v.endswith((".toml", ".json", ".csv")) and not Path(v).is_absolute()
        return str(base / v) if relative and (base / v).exists() else v

    out = dict(values)
    if "disturbance" in out:
        out["disturbance"] = near(out["disturbance"])
    if isinstance(out.get("trajectory_params"), dict) and "file" in out["trajectory_params"]:
        out["trajectory_params"] = {**out["trajectory_params"], "file": near(out["trajectory_params"]["file"])}
    return out


def _config(source: str, where: str, values: Mapping[str, Any]) -> ExperimentConfig:
    values = _rebase(values, Path(source).parent)
    unknown = set(values) - _FIELDS - _LOOP_KEYS
    if unknown:
        allowed = sorted(_FIELDS | _LOOP_KEYS)
        raise ConfigError(f"{source}: {where}: unknown keys {sorted(unknown)}; allowed: {allowed}")
    kw = {k: v for k, v in values.items() if k not in _LOOP_KEYS}
    try:
        cfg = ExperimentConfig(**kw)
        loops = {k: _whole(source, where, k, values[k]) for k in _LOOP_KEYS if k in values}
        if loops:
            period = resolve(cfg).trajectory.period
            if period is None:
                raise ConfigError(f"{source}: {where}: {sorted(loops)} need a looping trajectory, not {cfg.trajectory}")
            if "loops" in loops:  # up to a whole control step, so the last loop is complete
                steps = math.ceil(loops["loops"] * period * cfg.control_hz - 1e-6)
                cfg = dataclasses.replace(cfg, duration=steps / cfg.control_hz)
            if "settle_loops" in loops:
                cfg = dataclasses.replace(cfg, settle_s=loops["settle_loops"] * period)
    except ConfigError as exc:
        text = str(exc)
        raise ConfigError(text if text.startswith(source) else f"{source}: {where}: {text}") from None
    except TypeError as exc:
        raise ConfigError(f"{source}: {where}: {exc}") from None
    return cfg


def _matrix_blocks(source: str, matrix: Any) -> list[tuple[str, dict[str, Any]]]:
    if isinstance(matrix, dict):
        return [("matrix", matrix)] if matrix else []
    if isinstance(matrix, list) and all(isinstance(m, dict) for m in matrix):
        return [(f"matrix[{i}]", m) for i, m in enumerate(matrix)]
    raise ConfigError(f"{source}: matrix must be a table or a list of tables")


def _plan_matrix(source: str, where: str, block: dict[str, Any], defaults: dict[str, Any]) -> list[PlannedRun]:
    block = dict(block)
    prefix = block.pop("name", "")
    if not isinstance(prefix, str) or (prefix and not _label("name", prefix)):
        raise ConfigError(f"{source}: {where}.name must be a short text, got {prefix!r}")
    for key, values in block.items():
        if isinstance(values, list) and not values:
            raise ConfigError(f"{source}: {where}.{key} must be a non-empty list")
    lists = {k: v for k, v in block.items() if isinstance(v, list) and k != "initial_offset"}
    fixed = {k: v for k, v in block.items() if k not in lists}
    keys = list(lists)
    varying = [k for k in keys if len(lists[k]) > 1] or keys
    planned = []
    for combo in itertools.product(*(lists[k] for k in keys)):
        labels = dict(zip(keys, combo, strict=True))
        desc = ", ".join(f"{k}={v}" for k, v in labels.items()) or "fixed values"
        cfg = _config(source, f"{where} {desc}", {**defaults, **fixed, **labels})
        parts = [_label(k, labels[k]) for k in varying]
        name = "_".join(([_label("name", prefix)] if prefix else []) + parts) or "run"
        cell = "_".join(
            ([_label("name", prefix)] if prefix else []) + [_label(k, labels[k]) for k in varying if k != "seed"]
        )
        planned.append(PlannedRun(name, cfg, {**fixed, **labels}, cell or "all"))
    return planned


def load_campaign(path: str | Path) -> Campaign:
    """Parse and fully validate a campaign file (every run resolves) before anything runs."""
    path = Path(path)
    source = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"campaign file {source}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign file {source}: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"campaign file {source}: not a UTF-8 text file") from None
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{source}: unknown top-level keys {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}")
    for key, kind in (("defaults", dict), ("runs", list)):
        if key in data and not isinstance(data[key], kind):
            raise ConfigError(f"{source}: {key} must be a {'table' if kind is dict else 'list of tables'}")
    reps = data.get("repetitions", 1)
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ConfigError(f"{source}: repetitions must be a whole number >= 1, got {reps!r}")
    defaults = dict(data.get("defaults", {}))
    planned: list[PlannedRun] = []
    for where, block in _matrix_blocks(source, data.get("matrix", {})):
        if reps > 1 and isinstance(block.get("seed"), list):
            raise ConfigError(f"{source}: {where}.seed is a list and repetitions = {reps}; use one or the other")
        planned += _plan_matrix(source, where, block, defaults)
    for i, extra in enumerate(data.get("runs", [])):
        if not isinstance(extra, dict):
            raise ConfigError(f"{source}: runs[{i}] must be a table")
        extra = dict(extra)
        name = str(extra.pop("name", f"run{i + 1}"))
        if not _label("name", name) or _label("name", name).startswith("."):
            raise ConfigError(f"{source}: runs[{i}]: name {name!r} does not make a usable folder name")
        cfg = _config(source, f"runs[{i}]", {**defaults, **extra})
        planned.append(PlannedRun(_label("name", name), cfg, {"name": name, **extra}))
    if not planned:
        raise ConfigError(f"{source}: no runs (add a [matrix] or [[runs]])")
    if reps > 1:
        planned = [
            PlannedRun(
                f"{p.name}_seed{p.config.seed + i}",
                dataclasses.replace(p.config, seed=p.config.seed + i),
                {**p.labels, "seed": p.config.seed + i},
                p.name,
            )
            for p in planned
            for i in range(reps)
        ]
    names = [p.name for p in planned]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(
            f"{source}: runs share folder names {dupes}; give [[runs]] distinct names and [[matrix]] blocks a name ="
        )
    for p in planned:
        try:
            resolve(p.config)
        except ConfigError as exc:
            raise ConfigError(f"{source}: run {p.name}: {exc}") from None
    return Campaign(source, str(data.get("description", "")), tuple(planned), reps)


# --- running, resuming ---------------------------------------------------------------------


def offline_runner(p: PlannedRun, folder: Path, report: bool) -> dict[str, Any]:
    """The default runner: simulate faster than real time (:func:`wmr.experiment.run_experiment`)."""
    return run_experiment(p.config, folder, force=True, report=report)


def planned_config(p: PlannedRun) -> dict[str, Any]:
    """The resolved configuration a finished run's ``config.json`` holds, normalised as JSON."""
    return json.loads(json.dumps(json_ready(resolve(p.config).to_dict())))


def finished_metrics(p: PlannedRun, folder: Path) -> dict[str, Any] | None:
    """The metrics of a complete, uninterrupted run of exactly ``p`` in ``folder``, else None."""
    try:
        config = json.loads((folder / "config.json").read_text())
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(config, dict) or not isinstance(metrics, dict) or metrics.get("interrupted"):
        return None
    config.pop("live", None)
    return metrics if config == planned_config(p) else None


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` so two campaign processes never write into the same folder."""
    with open(out / ".lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise ConfigError(f"--out {out}: another `wmr campaign run` is writing to this folder") from None
            raise
        yield


#: Settings a live run cannot apply (the camera sets the rate, the simulator its own noise).
LIVE_FIXED = ("control_hz", "physics_hz", "pose_noise_m", "pose_noise_rad", "pose_latency_s")


def check_campaign_dir(out: Path, campaign: Campaign, mode: str, force: bool) -> None:
    """Raise ConfigError unless ``out`` can take this campaign: new, empty, or this mode's campaign.

    A folder that holds anything else is refused even with ``force``: a campaign never
    deletes what it did not write. Live campaigns must not vary what a live run cannot apply.
    """
    if mode == "live":
        for key in LIVE_FIXED:
            values = sorted({getattr(p.config, key) for p in campaign.runs})
            if len(values) > 1:
                raise ConfigError(
                    f"{campaign.source}: {key} varies across runs ({', '.join(f'{v:g}' for v in values)}), but a live "
                    "run goes at the camera's rate with the simulator's own settings; run this campaign offline"
                )
    for parent in [out, *out.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out {out}: {parent} exists and is not a folder")
            break
    if not out.is_dir():
        return
    manifest = out / MANIFEST
    if not manifest.exists():
        if any(p.name != ".lock" for p in out.iterdir()):
            raise ConfigError(
                f"--out {out}: folder exists, is not empty and holds no campaign ({MANIFEST}); use another "
                "folder (a campaign never deletes what it did not write, even with --force)"
            )
        return
    try:
        previous = json.loads(manifest.read_text())
        previous_mode = previous["mode"]
    except (OSError, ValueError, KeyError, TypeError):
        if force:
            return
        raise ConfigError(f"--out {out}: {MANIFEST} is unreadable; use another folder or --force") from None
    if previous_mode != mode:
        raise ConfigError(f"--out {out}: holds a {previous_mode} campaign, this one is {mode}; use another folder")


def _set_aside(folder: Path, name: str | None = None) -> Path:
    """Rename a recorded run's folder to ``NAME.previous-N``: a recording is never overwritten."""
    for n in itertools.count(1):
        target = folder.with_name(f"{name or folder.name}.previous-{n}")
        if not target.exists():
            folder.rename(target)
            return target
    raise AssertionError("unreachable")


def run_campaign(
    campaign: Campaign,
    out: Path,
    *,
    force: bool = False,
    progress: bool = True,
    report: bool = True,
    on_run: Callable[[PlannedRun, dict[str, Any]], None] | None = None,
    runner: Runner = offline_runner,
    mode: str = "offline",
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every planned run into ``out/<name>/``; write ``summary.json``, ``summary.md``, ``comparison.png``.

    A campaign that varies the camera's latency or noise also gets ``robustness.png``.

    Resumes a campaign folder of the same ``mode``: runs already finished with the same resolved
    configuration are skipped (``force`` redoes them). On Ctrl-C the finished runs stay, the
    summary of what finished is written (marked interrupted) and KeyboardInterrupt is re-raised.
    Raises ConfigError before running anything if ``out`` cannot be used.
    """
    log = log or (lambda text: print(text, file=sys.stderr))
    check_campaign_dir(out, campaign, mode, force)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    with _locked(out):
        log(f"{len(campaign.runs)} {mode} runs from {campaign.source} -> {out}/")
        _clear_leftovers(out, log)
        _note_changes(out, campaign, log)
        _write_atomic(
            out / MANIFEST,
            json.dumps(
                {
                    "campaign": campaign.source,
                    "mode": mode,
                    "description": campaign.description,
                    "repetitions": campaign.repetitions,
                    "runs": [p.name for p in campaign.runs],
                },
                indent=2,
            )
            + "\n",
        )
        _warn_about_plan(campaign, mode, log)
        done: dict[str, dict[str, Any]] = {}
        changed = 0
        if not force:
            for p in campaign.runs:
                folder = out / p.name
                # An offline run without its report.png (an earlier --no-report) is cheap to redo.
                metrics = finished_metrics(p, folder)
                if metrics is not None and (not report or mode == "live" or (folder / "report.png").exists()):
                    done[p.name] = _row(p, metrics)
                elif (folder / "config.json").exists():
                    changed += 1
        if done:
            log(f"resuming: {len(done)} of {len(campaign.runs)} runs already finished in {out}/ (--force redoes them)")
        if changed:
            log(f"{changed} earlier runs were planned differently (or lack report.png); running them again")
        bar = _progress_bar(len(campaign.runs), progress)
        bar.update(len(done))
        interrupted = False
        try:
            for p in campaign.runs:
                if p.name in done:
                    continue
                folder = out / p.name
                if (folder / "run.mcap").exists():  # a live run to redo (interrupted, or planned differently)
                    log(f"{p.name}: the earlier recording is kept as {_set_aside(folder).name}/")
                bar.set_postfix_str(p.name)
                metrics = runner(p, folder, report)
                if metrics.get("interrupted"):  # a live run stopped by Ctrl-C: kept, not finished
                    raise KeyboardInterrupt
                done[p.name] = _row(p, metrics)
                write_summary(out, campaign, _in_order(campaign, done), plot=False)
                if on_run:
                    on_run(p, metrics)
                bar.update(1)
        except KeyboardInterrupt:
            interrupted = True
            raise
        finally:
            bar.close()
            write_summary(out, campaign, _in_order(campaign, done), interrupted, plot=report)
    return _in_order(campaign, done)


def _clear_leftovers(out: Path, log: Callable[[str], None]) -> None:
    """Clear what a killed process (SIGKILL, power loss) left; a half-recorded live run is kept."""
    for stale in out.glob(".*.tmp-*"):
        stale.unlink(missing_ok=True)
    for stale in out.glob(".*.partial-*"):
        if (stale / "run.mcap").exists():
            name = stale.name[1:].split(".partial-")[0]
            kept = _set_aside(stale, name)
            log(f"{name}: a run cut short by a crash is kept as {kept.name}/ (its recording, no results)")
        else:
            shutil.rmtree(stale, ignore_errors=True)


def _note_changes(out: Path, campaign: Campaign, log: Callable[[str], None]) -> None:
    """Say when the folder held another campaign file's runs, or runs no longer planned."""
    try:
        previous = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return
    if isinstance(previous, dict) and previous.get("campaign") not in (None, campaign.source):
        log(f"note: {out}/ held the runs of {previous['campaign']}; it now holds {campaign.source}'s")
    planned = {p.name for p in campaign.runs}
    others = sorted(
        d.name
        for d in out.iterdir()
        if d.is_dir() and not d.name.startswith(".") and ".previous-" not in d.name and d.name not in planned
    )
    if others:
        shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
        log(f"note: {len(others)} folders in {out}/ are not in this campaign and not in its summary: {shown}")


def _warn_about_plan(campaign: Campaign, mode: str, log: Callable[[str], None]) -> None:
    empty = [p.name for p in campaign.runs if p.config.settle_s >= p.config.duration]
    if empty:
        log(
            f"warning: {len(empty)} runs settle at or after their end (settle_s >= duration), so their "
            f"steady-state figures are empty: {', '.join(empty[:3])}{', ...' if len(empty) > 3 else ''}"
        )
    noisy = any(p.config.pose_noise_m or p.config.pose_noise_rad for p in campaign.runs)
    if campaign.repetitions > 1 and mode == "offline" and not noisy:
        log("note: offline runs without pose noise are deterministic: every repetition gives the same figures")


def _in_order(campaign: Campaign, done: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    return [done[p.name] for p in campaign.runs if p.name in done]


def _row(p: PlannedRun, metrics: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"name": p.name, "cell": p.cell_name, **_config_summary(p.config)}
    row.update({k: v for k, v in metrics.items() if k != "per_loop"})
    if isinstance(metrics.get("pose_rate_hz"), (int, float)):  # a live run goes at the camera's rate
        row["control_hz"] = round(float(metrics["pose_rate_hz"]), 1)
    loops = metrics.get("per_loop") or []
    if len(loops) >= 2:
        row["loop_rms_error_m"] = [lp.get("rms_error_m") for lp in loops]
    return row


def _progress_bar(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    # A bar redrawn into a file or pipe is one endless line: bars only on a terminal.
    return tqdm(
        total=total, unit="run", disable=not enabled or not sys.stderr.isatty(), file=sys.stderr, dynamic_ncols=True
    )


def _config_summary(cfg: ExperimentConfig) -> dict[str, Any]:
    return {
        "trajectory": cfg.trajectory,
        "controller": cfg.controller,
        "controller_params": dict(cfg.controller_params),
        "trajectory_params": dict(cfg.trajectory_params),
        "disturbance": cfg.disturbance,
        "load_kg": cfg.load_kg,
        "control_hz": cfg.control_hz,
        "duration": cfg.duration,
        "seed": cfg.seed,
        "pose_latency_s": cfg.pose_latency_s,
        "pose_noise_m": cfg.pose_noise_m,
        "pose_noise_rad": cfg.pose_noise_rad,
        "camera_hz": cfg.camera_hz,
        "pose_jitter_s": cfg.pose_jitter_s,
        "pose_dropout": cfg.pose_dropout,
        "estimator": cfg.estimator,
        "estimator_used": cfg.estimator_used,
    }


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader (or a crash) never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# --- summaries -----------------------------------------------------------------------------


def cell_stats(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per cell (runs that differ only in their seed): n, and mean/std/min/max per metric.

    ``std`` is the sample standard deviation (0 for a single run); runs whose value is missing
    or not finite (a diverged run) are left out of that metric and counted in ``n_finite``.
    """
    cells: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault(r.get("cell", r["name"]), []).append(r)
    out = []
    for name, members in cells.items():
        first = members[0]
        entry: dict[str, Any] = {
            "cell": name,
            **{k: first[k] for k in ("trajectory", "controller", "disturbance", "load_kg", "control_hz", "duration")},
            **{k: first.get(k) for k in ("pose_latency_s", "pose_noise_m", "pose_noise_rad", "camera_hz")},
            "controller_params": first.get("controller_params", {}),
            "trajectory_params": first.get("trajectory_params", {}),
            "n": len(members),
            "seeds": [m["seed"] for m in members],
            "n_finite": sum(bool(m.get("finite")) for m in members),
        }
        for key in CELL_METRICS:
            vals = _finite_values(members, key)
            entry[key] = (
                {
                    "mean": statistics.fmean(vals),
                    "std": statistics.stdev(vals) if len(vals) > 1 else 0.0,
                    "min": min(vals),
                    "max": max(vals),
                }
                if vals
                else None
            )
        out.append(entry)
    return out


def _finite_values(rows: Iterable[Mapping[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]


def write_summary(
    out: Path, campaign: Campaign, rows: list[dict[str, Any]], interrupted: bool = False, *, plot: bool = False
) -> None:
    """``summary.json`` (one row per finished run, one entry per cell) and ``summary.md``.

    With ``plot``, also ``comparison.png`` (steady error against payload per controller) and,
    when the runs vary the camera, ``robustness.png`` with its table (see :func:`robustness_map`).
    """
    cells = cell_stats(rows)
    summary = {
        "campaign": campaign.source,
        "description": campaign.description,
        "planned_runs": len(campaign.runs),
        "finished_runs": len(rows),
        "interrupted": interrupted,
        "repetitions": campaign.repetitions,
        "runs": rows,
        "cells": cells,
    }
    _write_atomic(out / "summary.json", json.dumps(json_ready(summary), indent=2, allow_nan=False) + "\n")
    lines = [f"# Campaign `{campaign.source}`", ""]
    if campaign.description:
        lines += [campaign.description.strip(), ""]
    if interrupted or len(rows) < len(campaign.runs):
        state = "Interrupted" if interrupted else "In progress"
        lines += [f"**{state}:** {len(rows)} of {len(campaign.runs)} runs finished.", ""]
    if any(c["n"] > 1 for c in cells):
        lines += ["## Cells (mean ± sample std over repetitions, [min, max])", "", *cell_table(cells), ""]
        lines += ["## Runs", ""]
    lines += summary_table(rows)
    looped = [r for r in rows if r.get("loop_rms_error_m")]
    if looped:
        lines += ["", "## RMS |e| per loop (mm)", "", *loop_table(looped)]
    if plot and rows:
        from wmr.report import write_comparison

        tmp = out / f".comparison.png.tmp-{os.getpid()}"
        write_comparison(cells, tmp, f"Campaign {Path(campaign.source).name}")
        os.replace(tmp, out / "comparison.png")
        lines += ["", "![steady error against payload](comparison.png)"]
        rmap = robustness_map(rows)
        if rmap is None:
            (out / "robustness.png").unlink(missing_ok=True)  # left by an earlier plan of this campaign
        else:
            from wmr.report import write_robustness

            tmp = out / f".robustness.png.tmp-{os.getpid()}"
            write_robustness(rmap, tmp, f"Campaign {Path(campaign.source).name}")
            os.replace(tmp, out / "robustness.png")
            lines += ["", "## Robustness map", "", *robustness_table(rmap), "", "![robustness map](robustness.png)"]
    _write_atomic(out / "summary.md", "\n".join(lines) + "\n")


def summary_table(rows: Iterable[dict[str, Any]]) -> list[str]:
    """A Markdown table, one row per run; the best steady RMS error of each cell in bold."""
    rows = list(rows)

    def cell_key(r: Mapping[str, Any]) -> tuple[Any, ...]:
        params = json.dumps(r.get("trajectory_params", {}), sort_keys=True)
        return (*(r[k] for k in ("trajectory", "disturbance", "load_kg", "control_hz", "duration")), params)

    best: dict[tuple[Any, ...], float] = {}
    for r in rows:
        key = cell_key(r)
        v = r.get("steady_rms_error_m")
        if v is not None and r.get("finite") and (key not in best or v < best[key]):
            best[key] = v
    head = ["run", "trajectory", "disturbance", "load (kg)", "rate (Hz)", "controller"]
    head += [h for _, h, _ in SUMMARY_FIELDS]
    lines = ["| " + " | ".join(_md(h) for h in head) + " |", "|" + "---|" * len(head)]
    first_metric = head.index(SUMMARY_FIELDS[0][1])
    for r in rows:
        cells = [
            str(r["name"]),
            str(r["trajectory"]),
            str(r["disturbance"]),
            f"{r['load_kg']:g}",
            f"{r['control_hz']:g}",
            controller_label(r),
        ]
        for field, _, scale in SUMMARY_FIELDS:
            cells.append(_fmt(r.get(field), scale))
        if best.get(cell_key(r)) == r.get("steady_rms_error_m"):
            cells[first_metric] = f"**{cells[first_metric]}**"
        if not r.get("finite", True):
            cells[first_metric - 1] += " (diverged)"
        lines.append("| " + " | ".join(_md(c) for c in cells) + " |")
    return lines


def cell_table(cells: Iterable[dict[str, Any]]) -> list[str]:
    """A Markdown table, one row per cell: n and mean ± std [min, max] of the steady errors."""
    head = ["cell", "controller", "load (kg)", "n", "steady RMS |e| (mm)", "steady max |e| (mm)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cells:
        row = [str(c["cell"]), controller_label(c), f"{c['load_kg']:g}", f"{c['n_finite']}/{c['n']}"]
        for key in ("steady_rms_error_m", "steady_max_error_m"):
            s = c.get(key)
            row.append(
                "–"
                if s is None
                else f"{_fmt(s['mean'], 1e3)} ± {_fmt(s['std'], 1e3)} [{_fmt(s['min'], 1e3)}, {_fmt(s['max'], 1e3)}]"
            )
        lines.append("| " + " | ".join(_md(x) for x in row) + " |")
    return lines


def loop_table(rows: Iterable[dict[str, Any]]) -> list[str]:
    """A Markdown table of each multi-loop run's RMS error loop by loop (is every loop alike?)."""
    rows = list(rows)
    n = max(len(r["loop_rms_error_m"]) for r in rows)
    head = ["run", *(f"loop {i + 1}" for i in range(n))]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        vals = [_fmt(v, 1e3) for v in r["loop_rms_error_m"]] + [""] * (n - len(r["loop_rms_error_m"]))
        lines.append("| " + " | ".join(_md(x) for x in [str(r["name"]), *vals]) + " |")
    return lines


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
            vals = _finite_values(runs, metric)
            means[key][metric] = statistics.fmean(vals) if vals else math.nan
    return RobustnessMap(
        tuple(dict.fromkeys(k[0] for k in members)),
        tuple(dict.fromkeys(k[1] for k in members)),
        tuple(latencies),
        tuple(noises),
        tuple(fixed),
        means,
    )


def robustness_table(rmap: RobustnessMap) -> list[str]:
    """The robustness map as Markdown: a row per group, controller and noise, a column per latency."""
    metrics = " / ".join(label for _, _, label in ROBUSTNESS_METRICS)
    lines = [
        f"Mean over each combination's runs: {metrics}; camera latency across, camera noise (std of "
        f"position / heading) down; {', '.join(rmap.fixed)}.",
        "",
    ]
    head = ["trajectory", "controller", "noise", *(f"{1e3 * lat:g} ms" for lat in rmap.latencies)]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g, ctrl, noise in itertools.product(rmap.groups, rmap.controllers, rmap.noises):
        found = [rmap.means.get((g, ctrl, lat, noise)) for lat in rmap.latencies]
        if not any(found):
            continue
        cells = [
            "" if m is None else " / ".join(_fmt(m[k], scale) for k, scale, _ in ROBUSTNESS_METRICS) for m in found
        ]
        lines.append("| " + " | ".join(_md(x) for x in [g, ctrl, noise_label(noise), *cells]) + " |")
    return lines


def controller_label(row: Mapping[str, Any]) -> str:
    """The controller's name with the gains the campaign set, e.g. ``dob L1=20 L2=20``."""
    params = row.get("controller_params") or {}
    return " ".join(
        [str(row["controller"]), *(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())]
    )


def _md(text: str) -> str:
    """``text`` safe inside a Markdown table cell (a bare ``|`` would start a new column)."""
    return text.replace("|", "\\|")


def _fmt(v: Any, scale: float) -> str:
    v = json_ready(v)
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    x = float(v) * scale
    if x == 0 or math.isinf(x):
        return f"{x:g}"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 1:
        return f"{x:.2f}"
    return f"{x:.3g}"

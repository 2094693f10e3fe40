"""Experiment campaigns: a matrix of runs from a TOML file, one folder each, and a summary.

File format (see ``experiments/paper.toml``)::

    description = "what this campaign shows"
    [defaults]            # any ExperimentConfig field, applied to every run
    duration = 120
    [defaults.controller_params]
    delta = 0.01
    [matrix]              # every combination of these lists is one run
    trajectory = ["circle", "eight"]
    controller = ["dob", "nodob"]
    [[runs]]              # optional extra single runs (overrides on the defaults)
    trajectory = "square"
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import sys
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr.errors import ConfigError
from wmr.experiment import check_out_dir, json_ready, run_experiment, write_json
from wmr.metrics import SUMMARY_FIELDS
from wmr.sim import ExperimentConfig, resolve

_FIELDS = {f.name for f in dataclasses.fields(ExperimentConfig)} - {"robot", "motor", "inner_loop"}


@dataclass(frozen=True)
class PlannedRun:
    name: str  #: folder name inside the campaign folder
    config: ExperimentConfig
    labels: dict[str, Any]  #: the values that vary across the campaign


@dataclass(frozen=True)
class Campaign:
    source: str
    description: str
    runs: tuple[PlannedRun, ...]


def _label(key: str, value: Any) -> str:
    if key == "load_kg":
        return f"{value:g}kg"
    if key == "control_hz":
        return f"{value:g}hz"
    if key == "seed":
        return f"seed{value}"
    if isinstance(value, float):
        return f"{key}{value:g}"
    text = str(value)
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", Path(text).stem if "/" in text else text)


def _config(source: str, where: str, values: Mapping[str, Any]) -> ExperimentConfig:
    unknown = set(values) - _FIELDS
    if unknown:
        raise ConfigError(f"{source}: {where}: unknown keys {sorted(unknown)}; allowed: {sorted(_FIELDS)}")
    kw = dict(values)
    if "initial_offset" in kw:
        kw["initial_offset"] = tuple(kw["initial_offset"])
    try:
        cfg = ExperimentConfig(**kw)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {where}: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"{source}: {where}: {exc}") from None
    return cfg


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
    unknown = set(data) - {"description", "defaults", "matrix", "runs"}
    if unknown:
        raise ConfigError(f"{source}: unknown top-level keys {sorted(unknown)}")
    for key, kind in (("defaults", dict), ("matrix", dict), ("runs", list)):
        if key in data and not isinstance(data[key], kind):
            raise ConfigError(f"{source}: {key} must be a {'table' if kind is dict else 'list of tables'}")
    defaults = dict(data.get("defaults", {}))
    matrix = data.get("matrix", {})
    for key, values in matrix.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{source}: matrix.{key} must be a non-empty list")
    keys = list(matrix)
    planned: list[PlannedRun] = []
    if keys:
        for combo in itertools.product(*(matrix[k] for k in keys)):
            labels = dict(zip(keys, combo, strict=True))
            cfg = _config(source, "matrix " + ", ".join(f"{k}={v}" for k, v in labels.items()), {**defaults, **labels})
            varying = [k for k in keys if len(matrix[k]) > 1] or keys
            planned.append(PlannedRun("_".join(_label(k, labels[k]) for k in varying), cfg, labels))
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
    names = [p.name for p in planned]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"{source}: runs share folder names {dupes}; give [[runs]] distinct names")
    for p in planned:
        try:
            resolve(p.config)
        except ConfigError as exc:
            raise ConfigError(f"{source}: run {p.name}: {exc}") from None
    return Campaign(source, str(data.get("description", "")), tuple(planned))


def run_campaign(
    campaign: Campaign,
    out: Path,
    *,
    force: bool = False,
    progress: bool = True,
    report: bool = True,
    on_run: Callable[[PlannedRun, dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every planned run into ``out/<name>/`` and write ``summary.json`` and ``summary.md``.

    On Ctrl-C the finished runs stay, the summary of what finished is written (marked
    interrupted) and KeyboardInterrupt is re-raised.
    """
    check_out_dir(out, force)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    bar = _progress_bar(len(campaign.runs), progress)
    interrupted = False
    try:
        for p in campaign.runs:
            bar.set_postfix_str(p.name)
            metrics = run_experiment(p.config, out / p.name, force=True, report=report)
            row = {"name": p.name, **_config_summary(p.config), **{k: v for k, v in metrics.items() if k != "per_loop"}}
            rows.append(row)
            if on_run:
                on_run(p, metrics)
            bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        bar.close()
        write_summary(out, campaign, rows, interrupted)
    return rows


def _progress_bar(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="run", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


def _config_summary(cfg: ExperimentConfig) -> dict[str, Any]:
    return {
        "trajectory": cfg.trajectory,
        "controller": cfg.controller,
        "disturbance": cfg.disturbance,
        "load_kg": cfg.load_kg,
        "control_hz": cfg.control_hz,
        "duration": cfg.duration,
        "seed": cfg.seed,
    }


def write_summary(out: Path, campaign: Campaign, rows: list[dict[str, Any]], interrupted: bool = False) -> None:
    """``summary.json`` (one row per finished run) and ``summary.md`` (a table of the same)."""
    write_json(
        out / "summary.json",
        {
            "campaign": campaign.source,
            "description": campaign.description,
            "planned_runs": len(campaign.runs),
            "finished_runs": len(rows),
            "interrupted": interrupted,
            "runs": rows,
        },
    )
    lines = [f"# Campaign `{campaign.source}`", ""]
    if campaign.description:
        lines += [campaign.description, ""]
    if interrupted:
        lines += [f"**Interrupted:** {len(rows)} of {len(campaign.runs)} runs finished.", ""]
    lines += summary_table(rows)
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def summary_table(rows: Iterable[dict[str, Any]]) -> list[str]:
    """A Markdown table, one row per run; the best steady RMS error of each cell in bold."""
    rows = list(rows)
    cell_keys = ("trajectory", "disturbance", "load_kg", "control_hz")
    best: dict[tuple[Any, ...], float] = {}
    for r in rows:
        key = tuple(r[k] for k in cell_keys)
        v = r.get("steady_rms_error_m")
        if v is not None and r.get("finite") and (key not in best or v < best[key]):
            best[key] = v
    head = ["trajectory", "disturbance", "load (kg)", "rate (Hz)", "controller"] + [h for _, h, _ in SUMMARY_FIELDS]
    lines = ["| " + " | ".join(_md(h) for h in head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            str(r["trajectory"]),
            str(r["disturbance"]),
            f"{r['load_kg']:g}",
            f"{r['control_hz']:g}",
            str(r["controller"]),
        ]
        for field, _, scale in SUMMARY_FIELDS:
            cells.append(_fmt(r.get(field), scale))
        if best.get(tuple(r[k] for k in cell_keys)) == r.get("steady_rms_error_m"):
            cells[5] = f"**{cells[5]}**"
        if not r.get("finite", True):
            cells[4] += " (diverged)"
        lines.append("| " + " | ".join(_md(c) for c in cells) + " |")
    return lines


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

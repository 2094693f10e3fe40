"""A campaign file parsed into its planned runs: :func:`load_campaign` validates every run first.

The file format is described in :mod:`wmr.campaign`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr.config import ExperimentConfig, resolve
from wmr.errors import ConfigError

_FIELDS = {f.name for f in dataclasses.fields(ExperimentConfig)} - {"robot", "motor", "inner_loop"}
_LOOP_KEYS = {"loops", "settle_loops"}
_TOP_KEYS = {"description", "defaults", "matrix", "runs", "repetitions", "cluster"}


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
    cluster: str = ""  #: ``[cluster] address``: the Dask scheduler to send the runs to ("" = none)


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


def _cluster_address(source: str, table: Any) -> str:
    """``[cluster]``'s ``address`` (a Dask scheduler, e.g. ``tcp://host:8786``)."""
    if not isinstance(table, dict):
        raise ConfigError(f'{source}: cluster must be a table, e.g. [cluster] address = "tcp://host:8786"')
    unknown = set(table) - {"address"}
    if unknown:
        raise ConfigError(f"{source}: cluster: unknown keys {sorted(unknown)}; allowed: ['address']")
    address = table.get("address")
    if not isinstance(address, str) or not address.strip():
        raise ConfigError(f'{source}: cluster.address must be an address like "tcp://host:8786", got {address!r}')
    return address.strip()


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
    cluster = _cluster_address(source, data["cluster"]) if "cluster" in data else ""
    return Campaign(source, str(data.get("description", "")), tuple(planned), reps, cluster)

"""A campaign's summaries: ``summary.json`` and ``summary.md`` (runs, cells of repetitions, loops),
and with plots ``comparison.png`` and ``robustness.png`` (drawn by :mod:`wmr.report`).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import statistics
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wmr.controllers import controller_label
from wmr.experiment import json_ready
from wmr.metrics import SUMMARY_FIELDS, finite_values
from wmr.robustness import ROBUSTNESS_METRICS, RobustnessMap, noise_label, robustness_map

if TYPE_CHECKING:
    from wmr.campaign.plan import Campaign

#: Metrics summarised per cell (mean, spread) in summary.json and summary.md.
CELL_METRICS = (
    "steady_rms_error_m",
    "steady_max_error_m",
    "rms_error_m",
    "max_error_m",
    "max_cmd_step_rad_s",
    "steady_saturation_fraction",
)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader (or a crash) never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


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
            vals = finite_values(members, key)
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
    write_atomic(out / "summary.json", json.dumps(json_ready(summary), indent=2, allow_nan=False) + "\n")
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
        from wmr.report import write_comparison, write_robustness  # matplotlib only when plotting

        tmp = out / f".comparison.png.tmp-{os.getpid()}"
        write_comparison(cells, tmp, f"Campaign {Path(campaign.source).name}")
        os.replace(tmp, out / "comparison.png")
        lines += ["", "![steady error against payload](comparison.png)"]
        rmap = robustness_map(rows)
        if rmap is None:
            (out / "robustness.png").unlink(missing_ok=True)  # left by an earlier plan of this campaign
        else:
            tmp = out / f".robustness.png.tmp-{os.getpid()}"
            write_robustness(rmap, tmp, f"Campaign {Path(campaign.source).name}")
            os.replace(tmp, out / "robustness.png")
            lines += ["", "## Robustness map", "", *robustness_table(rmap), "", "![robustness map](robustness.png)"]
    write_atomic(out / "summary.md", "\n".join(lines) + "\n")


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

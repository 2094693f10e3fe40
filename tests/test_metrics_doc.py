"""docs/model.md's metrics table names every key of ``compute_metrics`` (and no key it does not make)."""

from __future__ import annotations

import re
from pathlib import Path

from wmr.config import ExperimentConfig
from wmr.metrics import compute_metrics
from wmr.sim import simulate

DOC = Path(__file__).resolve().parents[1] / "docs" / "model.md"


def _table_keys() -> set[str]:
    text = DOC.read_text()
    section = text.split("## Metrics", 1)[1].split("\n## ", 1)[0]
    keys: set[str] = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            first_cell = line.split("|")[1]
            keys |= set(re.findall(r"`([a-z_]+)`", first_cell))
    return keys


def test_every_metrics_key_is_in_the_docs_table() -> None:
    # A circle of a few loops, so the per-loop figures are there too.
    run = simulate(ExperimentConfig(trajectory="circle", duration=130.0, settle_s=10.0, control_hz=20.0))
    metrics = compute_metrics(run, 10.0, 10.0)
    assert "per_loop" in metrics
    documented = _table_keys()
    assert set(metrics) - documented == set(), "metrics missing from docs/model.md"
    assert documented - set(metrics) == set(), "docs/model.md lists keys compute_metrics does not make"

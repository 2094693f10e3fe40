"""Every numbered example in examples/ runs, with short durations, and prints sensible figures."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
MM = r"([0-9.]+) mm"


def run_example(name: str, *args: str, timeout: float = 120) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def figure(text: str, pattern: str) -> float:
    found = re.search(pattern, text, re.MULTILINE)
    assert found, f"{pattern!r} not in:\n{text}"
    return float(found.group(1))


def test_every_numbered_example_has_a_test_and_a_line_in_the_readme() -> None:
    names = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert names == ["01_offline_run.py", "02_live_run.py", "03_custom_controller.py", "04_custom_disturbance.py"]
    readme = (EXAMPLES / "README.md").read_text()
    assert all(n in readme for n in names)


def test_01_offline_run_writes_both_folders_and_the_observer_wins(tmp_path: Path) -> None:
    out = run_example(
        "01_offline_run.py", "--duration-s", "20", "--settle-s", "10", "--out", str(tmp_path), "--no-report"
    )
    dob = figure(out, rf"^dob +steady RMS error {MM}")
    nodob = figure(out, rf"^nodob +steady RMS error {MM}")
    assert dob < 1.0 and nodob > 5.0  # mm: the observer removes the slip's steady error
    for name in ("dob", "nodob"):
        assert {p.name for p in (tmp_path / name).iterdir()} == {"config.json", "metrics.json", "timeseries.csv"}


def test_03_custom_controller_is_registered_and_run() -> None:
    out = run_example("03_custom_controller.py", "--duration-s", "20", "--settle-s", "10")
    assert figure(out, rf"^point-ahead +none +steady RMS error {MM}") < 0.1  # tracks when nothing disturbs it
    plain = figure(out, rf"^point-ahead +realistic +steady RMS error {MM}")
    stiff = figure(out, rf"^point-ahead k=4 +realistic +steady RMS error {MM}")
    dob = figure(out, rf"^dob +realistic +steady RMS error {MM}")
    assert dob < stiff < plain  # a stiffer gain helps, the observer more


def test_04_custom_disturbance_shows_the_patch() -> None:
    out = run_example("04_custom_disturbance.py", "--duration-s", "30", "--patch-s", "15")
    for controller in ("dob", "nodob"):
        assert figure(out, rf"^{controller} +max error before the ice {MM}") < 0.1
        assert figure(out, rf"^{controller} .*at the end {MM}") < 0.5
    dob, nodob = (figure(out, rf"^{c} .*on the ice {MM}") for c in ("dob", "nodob"))
    assert 0.5 < dob < nodob / 3


@pytest.mark.realtime
def test_02_live_run_through_its_own_stack(tmp_path: Path) -> None:
    out = run_example(
        "02_live_run.py", "--duration-s", "8", "--settle-s", "5", "--control-hz", "30", "--out", str(tmp_path / "live"),
        timeout=90,
    )  # fmt: skip
    assert figure(out, rf"steady RMS error {MM}") < 8.0  # mm, as tests/test_stack.py's live run
    assert 25 < figure(out, r"pose rate ([0-9.]+) Hz") < 35
    assert "interrupted False" in out
    assert {p.name for p in (tmp_path / "live").iterdir()} >= {"config.json", "metrics.json", "run.mcap"}

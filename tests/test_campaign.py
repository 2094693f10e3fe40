"""Campaign files: a matrix of short runs through ``wmr campaign run``, validation, Ctrl-C."""

from __future__ import annotations

import itertools
import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
from conftest import RUN_FILES, WmrRunner, assert_config_error, leftovers, read_json, wmr_command

from wmr.campaign import load_campaign, run_campaign
from wmr.metrics import SUMMARY_FIELDS

REPO = Path(__file__).resolve().parents[1]

SMALL = """\
description = "two trajectories, two controllers, one extra run"

[defaults]
duration = 4.0
settle_s = 2.0

[matrix]
trajectory = ["circle", "eight"]
controller = ["dob", "nodob"]

[[runs]]
name = "sq1"
trajectory = "square"
controller = "kanayama"
"""
SMALL_NAMES = {"circle_dob", "circle_nodob", "eight_dob", "eight_nodob", "sq1"}
LABELS = ("trajectory", "controller", "disturbance", "load_kg", "control_hz", "duration", "seed")
METRICS = ("rms_error_m", "max_error_m", "steady_rms_error_m", "steady_max_error_m", "max_cmd_step_rad_s", "finite")


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("campaign")
    (base / "small.toml").write_text(SMALL)
    proc = subprocess.run(
        wmr_command("campaign", "run", "small.toml", "--out", "out", "-q"),
        cwd=base,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "summary.md" in proc.stdout
    return base / "out"


def md_cells(line: str) -> list[str]:
    """The cells of one Markdown table row (``\\|`` is a literal pipe, not a separator)."""
    assert line.startswith("|") and line.endswith("|"), line
    return [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]


def test_one_complete_folder_per_run(campaign_dir: Path) -> None:
    folders = {p.name for p in campaign_dir.iterdir() if p.is_dir()}
    assert folders == SMALL_NAMES
    for name in SMALL_NAMES:
        assert {p.name for p in (campaign_dir / name).iterdir()} == RUN_FILES, name
    assert {p.name for p in campaign_dir.iterdir() if p.is_file()} == {"summary.json", "summary.md"}
    assert leftovers(campaign_dir) == []


def test_runs_use_the_defaults_and_the_matrix(campaign_dir: Path) -> None:
    for traj, ctrl in itertools.product(("circle", "eight"), ("dob", "nodob")):
        cfg = read_json(campaign_dir / f"{traj}_{ctrl}" / "config.json")
        assert cfg["trajectory"]["name"] == traj
        assert cfg["controller"]["name"] == ctrl
        assert cfg["duration"] == 4.0
        assert cfg["settle_s"] == 2.0
    cfg = read_json(campaign_dir / "sq1" / "config.json")
    assert (cfg["trajectory"]["name"], cfg["controller"]["name"], cfg["duration"]) == ("square", "kanayama", 4.0)


def test_summary_json_has_one_row_per_run(campaign_dir: Path) -> None:
    summary = read_json(campaign_dir / "summary.json")
    assert summary["planned_runs"] == summary["finished_runs"] == 5
    assert summary["interrupted"] is False
    assert summary["description"].startswith("two trajectories")
    rows = summary["runs"]
    assert [r["name"] for r in rows] == ["circle_dob", "circle_nodob", "eight_dob", "eight_nodob", "sq1"]
    for row in rows:
        assert set(LABELS) <= set(row)
        metrics = read_json(campaign_dir / row["name"] / "metrics.json")
        for key in METRICS:
            assert row[key] == metrics[key], (row["name"], key)
        assert row["finite"] is True
    by_name = {r["name"]: r for r in rows}
    assert (by_name["eight_nodob"]["trajectory"], by_name["eight_nodob"]["controller"]) == ("eight", "nodob")
    assert (by_name["sq1"]["trajectory"], by_name["sq1"]["controller"]) == ("square", "kanayama")
    assert all(r["duration"] == 4.0 and r["disturbance"] == "none" and r["load_kg"] == 0.0 for r in rows)


def test_summary_md_is_a_table_with_the_best_in_bold(campaign_dir: Path) -> None:
    text = (campaign_dir / "summary.md").read_text()
    rows = read_json(campaign_dir / "summary.json")["runs"]
    table = [line for line in text.splitlines() if line.startswith("|")]
    header, rule, body = md_cells(table[0]), md_cells(table[1]), [md_cells(line) for line in table[2:]]
    assert all(set(c) <= set("-:") and c for c in rule)
    assert len(header) == len(rule)  # a pipe inside a heading would break the table
    assert len(body) == len(rows)
    assert all(len(cells) == len(header) for cells in body)
    for heading in ("trajectory", "controller", *(h.replace("|", r"\|") for _, h, _ in SUMMARY_FIELDS)):
        assert heading in header, heading
    col = header.index(SUMMARY_FIELDS[0][1].replace("|", r"\|"))
    assert SUMMARY_FIELDS[0][0] == "steady_rms_error_m"

    cell_of = {n: i for n, i in ((n, header.index(n)) for n in ("trajectory", "controller"))}
    best: dict[str, float] = {}
    for r in rows:
        best[r["trajectory"]] = min(best.get(r["trajectory"], float("inf")), r["steady_rms_error_m"])
    for r, cells in zip(rows, body, strict=True):
        assert cells[cell_of["trajectory"]] == r["trajectory"]
        assert cells[cell_of["controller"]] == r["controller"]
        value = cells[col]
        is_bold = value.startswith("**") and value.endswith("**")
        assert is_bold == (r["steady_rms_error_m"] == best[r["trajectory"]]), (r["name"], value)
        number = float(value.strip("*"))
        assert number == pytest.approx(1000 * r["steady_rms_error_m"], rel=0.01)
    assert sum(c[col].startswith("**") for c in body) == 3  # circle, eight, square


def test_existing_campaign_folder_is_refused(campaign_dir: Path, wmr: WmrRunner) -> None:
    before = sorted(p.name for p in campaign_dir.iterdir())
    summary = (campaign_dir / "summary.json").read_text()
    proc = wmr("campaign", "run", "small.toml", "--out", "out", "-q", cwd=campaign_dir.parent)
    assert_config_error(proc, "out", "--force")
    assert sorted(p.name for p in campaign_dir.iterdir()) == before
    assert (campaign_dir / "summary.json").read_text() == summary


# --- bad campaign files -------------------------------------------------------------------

BAD_CAMPAIGNS = [
    # id, file text (None: no file), words the message must contain
    ("unknown-matrix-key", '[matrix]\ntrajectory = ["circle"]\ncontrolr = ["dob"]\n', ["c.toml", "controlr"]),
    ("empty-list", '[matrix]\ntrajectory = []\ncontroller = ["dob"]\n', ["c.toml", "matrix.trajectory", "empty"]),
    ("unknown-controller", '[matrix]\ntrajectory = ["circle"]\ncontroller = ["dob", "pid"]\n', ["run pid", "pid"]),
    ("bad-toml", '[matrix\ntrajectory = ["circle"]\n', ["c.toml"]),
    ("missing-file", None, ["c.toml"]),
    ("duplicate-names", '[[runs]]\nname = "a"\n[[runs]]\nname = "a"\ncontroller = "nodob"\n', ["c.toml", "'a'"]),
    ("matrix-not-a-table", "matrix = 5\n", ["c.toml", "matrix"]),
    ("unsafe-run-name", '[[runs]]\nname = ".."\n', ["c.toml", "runs[0]", "'..'"]),
    ("unknown-default", "[defaults]\nduraton = 4\n[matrix]\ncontroller = ['dob']\n", ["c.toml", "duraton"]),
    ("no-runs", "[defaults]\nduration = 4\n", ["c.toml", "no runs"]),
]


@pytest.mark.parametrize(("text", "needles"), [c[1:] for c in BAD_CAMPAIGNS], ids=[c[0] for c in BAD_CAMPAIGNS])
def test_bad_campaign_exits_2_and_writes_nothing(
    wmr: WmrRunner, tmp_path: Path, text: str | None, needles: list[str]
) -> None:
    if text is not None:
        # Short runs, so a file that slipped through validation would not run for minutes.
        if "[defaults]" not in text:
            text += "\n[defaults]\nduration = 1.0\n"
        (tmp_path / "c.toml").write_text(text)
    before = set(tmp_path.iterdir())
    proc = wmr("campaign", "run", "c.toml", "--out", "out", "-q")
    assert_config_error(proc, *needles)
    assert set(tmp_path.iterdir()) == before


# --- the paper's campaign -----------------------------------------------------------------


def test_paper_campaign_plans_48_runs() -> None:
    campaign = load_campaign(str(REPO / "experiments" / "paper.toml"))
    assert len(campaign.runs) == 48
    combos = {(r.config.trajectory, r.config.controller, r.config.disturbance, r.config.load_kg) for r in campaign.runs}
    expected = set(
        itertools.product(
            ("circle", "eight"),
            ("dob", "dob-paper", "nodob", "switching", "kanayama", "pure-pursuit"),
            ("paper", "realistic"),
            (0.0, 5.0),
        )
    )
    assert combos == expected
    assert len({r.name for r in campaign.runs}) == 48
    assert all(r.config.duration == 120.0 and r.config.settle_s == 60.0 for r in campaign.runs)
    assert campaign.description.strip()


# --- Ctrl-C in the middle of a campaign ---------------------------------------------------


def test_interrupted_campaign_keeps_finished_runs(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[defaults]\nduration = 2.0\nsettle_s = 1.0\n[matrix]\ncontroller = ["dob", "nodob", "kanayama"]\n')
    campaign = load_campaign(path)
    out = tmp_path / "out"
    done: list[str] = []

    def on_run(run: Any, metrics: dict[str, Any]) -> None:
        done.append(run.name)
        assert metrics["finite"]
        if len(done) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out, progress=False, on_run=on_run)

    assert done == ["dob", "nodob"]
    for name in done:
        assert {p.name for p in (out / name).iterdir()} == RUN_FILES
    assert not (out / "kanayama").exists()
    assert leftovers(out) == []
    summary = read_json(out / "summary.json")
    assert summary["interrupted"] is True
    assert summary["finished_runs"] == 2
    assert summary["planned_runs"] == 3
    assert [r["name"] for r in summary["runs"]] == ["dob", "nodob"]
    md = (out / "summary.md").read_text()
    assert "Interrupted" in md
    assert len([line for line in md.splitlines() if line.startswith("| ")]) == 1 + 2  # header + 2 runs

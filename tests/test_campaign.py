"""Campaign files: a matrix of short runs through ``wmr campaign run``, validation, Ctrl-C."""

from __future__ import annotations

import itertools
import math
import re
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    RUN_FILES,
    WmrRunner,
    assert_config_error,
    leftovers,
    popen_wmr,
    read_json,
    wait_until,
    wmr_command,
)

from wmr.campaign import load_campaign, run_campaign
from wmr.config import resolve
from wmr.errors import ConfigError
from wmr.metrics import SUMMARY_FIELDS
from wmr.params import RobotParams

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
    files = {p.name for p in campaign_dir.iterdir() if p.is_file() and not p.name.startswith(".")}
    assert files == {"campaign.json", "summary.json", "summary.md", "comparison.png"}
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


def test_rerunning_a_finished_campaign_redoes_nothing(campaign_dir: Path, wmr: WmrRunner) -> None:
    stamps = {p: p.stat().st_mtime_ns for p in campaign_dir.glob("*/*")}
    rows = read_json(campaign_dir / "summary.json")["runs"]
    proc = wmr("campaign", "run", "small.toml", "--out", "out", "-q", cwd=campaign_dir.parent)
    assert proc.returncode == 0, proc.stderr
    assert "resuming: 5 of 5 runs already finished" in proc.stderr
    assert {p: p.stat().st_mtime_ns for p in campaign_dir.glob("*/*")} == stamps
    assert read_json(campaign_dir / "summary.json")["runs"] == rows


def test_a_folder_that_is_not_a_campaign_is_refused(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "small.toml").write_text(SMALL)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    proc = wmr("campaign", "run", "small.toml", "--out", "out", "-q")
    assert_config_error(proc, "out", "campaign.json", "--force")
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["notes.txt"]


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
    ("bad-repetitions", 'repetitions = 0\n[matrix]\ncontroller = ["dob"]\n', ["c.toml", "repetitions", "0"]),
    ("seeds-twice", "repetitions = 2\n[matrix]\nseed = [1, 2]\n", ["c.toml", "matrix.seed", "repetitions"]),
    ("bad-loops", "[[runs]]\nloops = 0\n", ["c.toml", "runs[0]", "loops", "0"]),
    ("loops-text", '[matrix]\ncontroller = ["dob"]\nsettle_loops = "one"\n', ["c.toml", "settle_loops", "one"]),
    ("matrix-list-of-numbers", "matrix = [1, 2]\n", ["c.toml", "matrix", "list of tables"]),
    ("bad-block-name", '[[matrix]]\nname = 3\ncontroller = ["dob"]\n', ["c.toml", "matrix[0].name"]),
    # values of the wrong type: named, before anything is written
    ("quoted-number", '[defaults]\nduration = "3"\n[matrix]\ncontroller = ["dob"]\n', ["c.toml", "duration", "'3'"]),
    ("quoted-load", '[defaults]\nduration = 1.0\n[matrix]\nload_kg = ["5"]\n', ["c.toml", "load_kg", "'5'"]),
    ("bool-load", "[defaults]\nduration = 1.0\n[matrix]\nload_kg = [true]\n", ["c.toml", "load_kg", "true"]),
    ("number-disturbance", "[defaults]\nduration = 1.0\n[matrix]\ndisturbance = [1]\n", ["c.toml", "disturbance"]),
    ("offset-number", "[defaults]\nduration = 1.0\ninitial_offset = 5\n[[runs]]\n", ["c.toml", "initial_offset"]),
    ("offset-text", '[defaults]\nduration = 1.0\ninitial_offset = ["a", "b", "c"]\n[[runs]]\n', ["initial_offset[0]"]),
    ("params-number", "[defaults]\nduration = 1.0\ncontroller_params = 5\n[[runs]]\n", ["c.toml", "controller_params"]),
    ("params-text", '[defaults]\nduration = 1.0\ntrajectory_params = "big"\n[[runs]]\n', ["trajectory_params"]),
    ("huge-duration", "[defaults]\nduration = 1e9\n[[runs]]\n", ["c.toml", "duration", "shorter runs"]),
    ("tiny-rate", "[defaults]\nduration = 1.0\ncontrol_hz = 1e-9\n[[runs]]\n", ["c.toml", "control_hz"]),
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


def test_paper_campaign_plans_the_simulations_and_the_load_experiments() -> None:
    campaign = load_campaign(str(REPO / "experiments" / "paper.toml"))
    assert len(campaign.runs) == 48 + 8 + 12
    sims = [r for r in campaign.runs if not r.name.startswith(("load_", "camera-"))]
    combos = {(r.config.trajectory, r.config.controller, r.config.disturbance, r.config.load_kg) for r in sims}
    expected = set(
        itertools.product(
            ("circle", "eight"),
            ("dob", "dob-paper", "nodob", "switching", "kanayama", "pure-pursuit"),
            ("paper", "paper-literal"),
            (0.0, 5.0),
        )
    )
    assert combos == expected
    assert len({r.name for r in campaign.runs}) == 68
    assert all(r.config.duration == 120.0 and r.config.settle_s == 60.0 for r in sims)
    assert campaign.description.strip()
    # Section 6: circle and square, four loops, unloaded and 5 kg, DOB against no observer.
    load = [r for r in campaign.runs if r.name.startswith("load_")]
    assert {(r.config.trajectory, r.config.load_kg, r.config.controller) for r in load} == set(
        itertools.product(("circle", "square"), (0.0, 5.0), ("dob", "nodob"))
    )
    for r in load:
        period = resolve(r.config).trajectory.period
        assert period is not None
        assert r.config.duration == pytest.approx(4 * period, abs=0.01) and r.config.settle_s == pytest.approx(period)
        assert r.config.disturbance == "paper"
    # The experiments through a camera: the circle fitted to the reported right wheel (0.06 m/s).
    camera = [r for r in campaign.runs if r.name.startswith("camera-")]
    assert {(r.config.trajectory, r.config.load_kg, r.config.controller) for r in camera} == set(
        itertools.product(("circle", "square"), (0.0, 5.0), ("dob", "dob-paper"))
    )
    for r in camera:
        assert (r.config.camera_hz, r.config.pose_latency_s, r.config.pose_noise_m) == (30.0, 0.066, 0.0005)
        assert r.config.disturbance == "paper"
        if r.config.trajectory == "circle":
            radius, omega = r.config.trajectory_params["radius"], 0.1
            assert omega * (radius + RobotParams().b) == pytest.approx(0.06, abs=5e-4)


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


# --- resuming -----------------------------------------------------------------------------

THREE = '[defaults]\nduration = {duration}\nsettle_s = 1.0\n[matrix]\ncontroller = ["dob", "nodob", "kanayama"]\n'
#: THREE with runs of about a second of wall time each, to stop a campaign in the middle of one:
#: 150 s on the reference path (the compiled one takes a twentieth of that, too short a window).
SLOW_THREE = THREE.format(duration=150.0).replace("[defaults]\n", '[defaults]\nengine = "reference"\n')


def run_files(out: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in out.glob("*/*")}


def test_resumed_campaign_runs_only_what_did_not_finish(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(THREE.format(duration=2.0))
    campaign = load_campaign(path)
    out = tmp_path / "out"
    ran: list[str] = []

    def stop_after_two(run: Any, metrics: dict[str, Any]) -> None:
        ran.append(run.name)
        if len(ran) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out, progress=False, on_run=stop_after_two, log=lambda _: None)
    before = run_files(out)
    logged: list[str] = []
    rows = run_campaign(campaign, out, progress=False, on_run=lambda run, m: ran.append(run.name), log=logged.append)

    assert ran == ["dob", "nodob", "kanayama"]  # the first two were not run again
    assert logged[1:] == [f"resuming: 2 of 3 runs already finished in {out}/ (--force redoes them)"]
    assert {p: b for p, b in run_files(out).items() if p in before} == before
    assert [r["name"] for r in rows] == ["dob", "nodob", "kanayama"]
    summary = read_json(out / "summary.json")
    assert (summary["interrupted"], summary["finished_runs"], summary["planned_runs"]) == (False, 3, 3)
    assert "Interrupted" not in (out / "summary.md").read_text()


def test_a_run_planned_differently_is_run_again(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(THREE.format(duration=2.0))
    out = tmp_path / "out"
    run_campaign(load_campaign(path), out, progress=False, report=False)
    path.write_text(THREE.format(duration=2.0).replace('"kanayama"', '"kanayama"]\nload_kg = [5.0'))
    ran: list[str] = []
    run_campaign(load_campaign(path), out, progress=False, report=False, on_run=lambda r, m: ran.append(r.name))
    assert ran == ["dob", "nodob", "kanayama"]  # every run now carries 5 kg: none of the old ones count
    assert all(read_json(out / n / "config.json")["load_kg"] == 5.0 for n in ran)
    ran.clear()
    run_campaign(
        load_campaign(path), out, progress=False, report=False, force=True, on_run=lambda r, m: ran.append(r.name)
    )
    assert ran == ["dob", "nodob", "kanayama"]  # --force redoes finished runs


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["ctrl-c", "term", "kill-9"])
def test_interrupted_process_then_rerun_completes_without_repeating_or_corrupting(
    tmp_path: Path, wmr: WmrRunner, how: signal.Signals
) -> None:
    (tmp_path / "c.toml").write_text(SLOW_THREE)
    # One run at a time: its half-written folder is in out/ (tests/test_campaign_parallel.py: --jobs 2).
    proc = popen_wmr("campaign", "run", "c.toml", "--out", "out", "--no-report", "-q", "--jobs", "1", cwd=tmp_path)
    out = tmp_path / "out"
    try:
        # Mid-way: the first run is in place and the second one is being written.
        wait_until(lambda: (out / "dob" / "metrics.json").exists() and bool(leftovers(out)), 60, "second run started")
        proc.send_signal(how)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == (-signal.SIGKILL if how == signal.SIGKILL else 130), err
    assert not (out / "kanayama").exists()
    before = run_files(out)
    finished = {p.parent.name for p in before}
    assert "dob" in finished
    if how != signal.SIGKILL:
        assert "interrupted" in err and "Traceback" not in err
        summary = read_json(out / "summary.json")
        assert summary["interrupted"] is True and summary["finished_runs"] == len(finished)
        assert leftovers(out) == []

    again = wmr("campaign", "run", "c.toml", "--out", "out", "--no-report", "-q", timeout=120)
    assert again.returncode == 0, again.stderr
    assert f"resuming: {len(finished)} of 3 runs" in again.stderr
    assert {p: b for p, b in run_files(out).items() if p.parent.name in finished} == before  # not run again
    assert leftovers(out) == []  # a killed run's half-written folder is cleared
    summary = read_json(out / "summary.json")
    assert (summary["interrupted"], summary["finished_runs"]) == (False, 3)
    for row in summary["runs"]:
        assert row == {
            **row,
            **{k: v for k, v in read_json(out / row["name"] / "metrics.json").items() if k != "per_loop"},
        }


def test_two_processes_never_write_one_campaign_folder(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "c.toml").write_text(SLOW_THREE)
    proc = popen_wmr("campaign", "run", "c.toml", "--out", "out", "--no-report", "-q", "--jobs", "1", cwd=tmp_path)
    try:
        wait_until(lambda: bool(leftovers(tmp_path / "out")), 60, "first run started")
        second = wmr("campaign", "run", "c.toml", "--out", "out", "-q")
        assert_config_error(second, "out", "another")
    finally:
        proc.kill()
        proc.communicate()


# --- repetitions and cells ----------------------------------------------------------------

NOISY = """\
repetitions = 3
[defaults]
duration = 6.0
settle_s = 3.0
disturbance = "realistic"
pose_noise_m = 0.003
seed = 10
[matrix]
controller = ["dob", "nodob"]
load_kg = [0.0, 5.0]
"""


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("noisy")
    (base / "n.toml").write_text(NOISY)
    run_campaign(load_campaign(base / "n.toml"), base / "out", progress=False, log=lambda _: None)
    return base / "out"


def test_repetitions_run_every_cell_with_consecutive_seeds(noisy: Path) -> None:
    summary = read_json(noisy / "summary.json")
    rows = summary["runs"]
    assert len(rows) == 12 and summary["repetitions"] == 3
    assert [r["name"] for r in rows[:3]] == ["dob_0kg_seed10", "dob_0kg_seed11", "dob_0kg_seed12"]
    assert {r["cell"] for r in rows} == {"dob_0kg", "dob_5kg", "nodob_0kg", "nodob_5kg"}
    for r in rows:
        assert read_json(noisy / r["name"] / "config.json")["seed"] == r["seed"]
    same_cell = [r["steady_rms_error_m"] for r in rows if r["cell"] == "dob_0kg"]
    assert len(set(same_cell)) == 3  # the seeds give different noise, so different figures


def test_cells_give_mean_and_spread_of_their_runs(noisy: Path) -> None:
    summary = read_json(noisy / "summary.json")
    cells = {c["cell"]: c for c in summary["cells"]}
    assert list(cells) == ["dob_0kg", "dob_5kg", "nodob_0kg", "nodob_5kg"]
    for name, cell in cells.items():
        members = [r for r in summary["runs"] if r["cell"] == name]
        assert cell["n"] == cell["n_finite"] == 3 and cell["seeds"] == [10, 11, 12]
        assert (cell["controller"], cell["load_kg"]) == (members[0]["controller"], members[0]["load_kg"])
        for key in ("steady_rms_error_m", "steady_max_error_m", "max_cmd_step_rad_s"):
            vals = [r[key] for r in members]
            mean = sum(vals) / 3
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / 2)
            assert cell[key]["mean"] == pytest.approx(mean) and cell[key]["std"] == pytest.approx(std)
            assert (cell[key]["min"], cell[key]["max"]) == (min(vals), max(vals))
    text = (noisy / "summary.md").read_text()
    table = [
        md_cells(line) for line in text.split("## Cells")[1].split("## Runs")[0].splitlines() if line.startswith("|")
    ]
    assert table[0][:4] == ["cell", "controller", "load (kg)", "n"]
    body = {row[0]: row for row in table[2:]}
    rms = cells["dob_5kg"]["steady_rms_error_m"]
    mean, spread = body["dob_5kg"][4].split(" [")[0].split(" ± ")
    assert float(mean) == pytest.approx(1e3 * rms["mean"], rel=0.01)
    assert float(spread) == pytest.approx(1e3 * rms["std"], rel=0.01)
    assert body["dob_5kg"][3] == "3/3"


def test_comparison_plot_has_a_panel_per_trajectory_and_the_payload_on_x(noisy: Path) -> None:
    from matplotlib import image

    from wmr.report import comparison_axis

    png = image.imread(noisy / "comparison.png")
    assert png.shape[0] > 300 and png.shape[1] > 300
    assert png[..., :3].std() > 0.05  # something is drawn, not a blank canvas
    cells = read_json(noisy / "summary.json")["cells"]
    assert comparison_axis(cells) == "load_kg"
    assert comparison_axis([{**c, "load_kg": 5.0} for c in cells]) is None
    assert "comparison.png" in (noisy / "summary.md").read_text()


# --- the camera's robustness map ------------------------------------------------------------

CAMERA = """\
[defaults]
duration = 4.0
settle_s = 2.0
control_hz = 50

[[matrix]]
name = "clean"
controller = ["dob", "nodob"]
pose_latency_s = [0.0, 0.04]

[[matrix]]
name = "noisy"
controller = ["dob", "nodob"]
pose_latency_s = [0.0, 0.04]
pose_noise_m = 0.001
pose_noise_rad = 0.005
"""


@pytest.fixture(scope="module")
def camera(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("camera")
    (base / "cam.toml").write_text(CAMERA)
    run_campaign(load_campaign(base / "cam.toml"), base / "out", progress=False, log=lambda _: None)
    return base / "out"


def robustness_rows(md: str) -> list[list[str]]:
    """The table of the "Robustness map" section of a summary.md, header first."""
    section = md.split("## Robustness map")[1].split("\n## ")[0]
    return [md_cells(line) for line in section.splitlines() if line.startswith("|")]


def test_a_campaign_that_varies_the_camera_draws_a_robustness_map(camera: Path) -> None:
    from matplotlib import image

    assert (camera / "robustness.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    png = image.imread(camera / "robustness.png")
    assert png.shape[0] > 400 and png.shape[1] > 500
    assert png[..., :3].std() > 0.05
    assert "![robustness map](robustness.png)" in (camera / "summary.md").read_text()
    rows = read_json(camera / "summary.json")["runs"]
    for r in rows:
        cfg = read_json(camera / r["name"] / "config.json")
        assert [r[k] for k in ("pose_latency_s", "pose_noise_m", "pose_noise_rad", "camera_hz")] == [
            cfg[k] for k in ("pose_latency_s", "pose_noise_m", "pose_noise_rad", "camera_hz")
        ]
    assert {r["estimator"] for r in rows} == {"auto"}
    assert {r["estimator_used"] for r in rows} == {"none", "ekf"}  # none only for the perfect camera


def test_the_robustness_table_holds_each_runs_metrics(camera: Path) -> None:
    table = robustness_rows((camera / "summary.md").read_text())
    assert table[0] == ["trajectory", "controller", "noise", "0 ms", "40 ms"]
    body = {(row[1], row[2]): row for row in table[2:]}
    assert len(body) == len(table) - 2 == 4
    assert set(body) == {(c, n) for c in ("dob", "nodob") for n in ("0", "1 mm / 0.3°")}
    runs = read_json(camera / "summary.json")["runs"]
    assert len(runs) == 8
    for r in runs:
        cfg = read_json(camera / r["name"] / "config.json")
        metrics = read_json(camera / r["name"] / "metrics.json")
        noise = "1 mm / 0.3°" if cfg["pose_noise_m"] else "0"
        row = body[cfg["controller"]["name"], noise]
        assert row[0] == "circle"
        rms, step = row[3 + [0.0, 0.04].index(cfg["pose_latency_s"])].split(" / ")
        assert float(rms) == pytest.approx(1e3 * metrics["steady_rms_error_m"], rel=0.01), r["name"]
        assert float(step) == pytest.approx(metrics["max_cmd_step_rad_s"], rel=0.01), r["name"]


def test_a_single_camera_setting_draws_no_robustness_map(noisy: Path, camera: Path, tmp_path: Path) -> None:
    import shutil

    from wmr.robustness import robustness_map

    assert not (noisy / "robustness.png").exists()
    assert "Robustness map" not in (noisy / "summary.md").read_text()
    assert robustness_map(read_json(noisy / "summary.json")["runs"]) is None
    # A camera campaign's folder planned again with one camera setting: the old map goes.
    shutil.copytree(camera, tmp_path / "out")
    one = CAMERA.split("[[matrix]]")[0] + '[[matrix]]\ncontroller = ["dob", "nodob"]\npose_latency_s = 0.04\n'
    (tmp_path / "one.toml").write_text(one)
    run_campaign(load_campaign(tmp_path / "one.toml"), tmp_path / "out", progress=False, log=lambda _: None)
    assert read_json(tmp_path / "out" / "summary.json")["finished_runs"] == 2
    assert not (tmp_path / "out" / "robustness.png").exists()
    assert "Robustness map" not in (tmp_path / "out" / "summary.md").read_text()


def test_robustness_map_splits_what_varies_and_averages_the_seeds() -> None:
    from wmr.robustness import robustness_map

    base = {"controller": "dob", "controller_params": {}, "trajectory_params": {}, "disturbance": "none",
            "load_kg": 0.0, "control_hz": 50.0, "camera_hz": 50.0, "pose_jitter_s": 0.0, "pose_dropout": 0.0,
            "estimator": "auto", "duration": 4.0, "pose_noise_m": 0.0, "pose_noise_rad": 0.0,
            "max_cmd_step_rad_s": 0.5}  # fmt: skip
    rows = [
        {**base, "trajectory": "circle", "pose_latency_s": 0.0, "steady_rms_error_m": 0.001},
        {**base, "trajectory": "circle", "pose_latency_s": 0.0, "steady_rms_error_m": 0.003},  # another seed
        {**base, "trajectory": "circle", "pose_latency_s": 0.0, "steady_rms_error_m": None},  # diverged
        {**base, "trajectory": "circle", "pose_latency_s": 0.05, "steady_rms_error_m": math.nan},
        {**base, "trajectory": "eight", "pose_latency_s": 0.05, "steady_rms_error_m": 0.004, "load_kg": 5.0},
    ]
    rmap = robustness_map(rows)
    assert rmap is not None
    assert rmap.groups == ("circle / payload 0 kg", "eight / payload 5 kg")
    assert rmap.controllers == ("dob",) and rmap.latencies == (0.0, 0.05) and rmap.noises == ((0.0, 0.0),)
    assert "camera 50 Hz" in rmap.fixed and "estimator auto" in rmap.fixed and "payload 0 kg" not in rmap.fixed
    noise = (0.0, 0.0)
    assert rmap.means["circle / payload 0 kg", "dob", 0.0, noise] == {
        "steady_rms_error_m": pytest.approx(0.002),
        "max_cmd_step_rad_s": 0.5,
    }
    assert math.isnan(rmap.means["circle / payload 0 kg", "dob", 0.05, noise]["steady_rms_error_m"])
    assert ("eight / payload 5 kg", "dob", 0.0, noise) not in rmap.means
    assert robustness_map([r for r in rows if r["pose_latency_s"] == 0.0]) is None


def test_noise_levels_are_labelled_in_mm_and_degrees() -> None:
    from wmr.robustness import noise_label

    assert noise_label((0.0, 0.0)) == "0"
    assert noise_label((0.0005, 0.0035)) == "0.5 mm / 0.2°"
    assert noise_label((0.001, 0.005)) == "1 mm / 0.3°"
    assert noise_label((0.002, 0.0)) == "2 mm / 0°"
    assert noise_label((0.0, 0.001)) == "0 mm / 0.06°"


def test_multi_loop_runs_report_every_loop(tmp_path: Path) -> None:
    (tmp_path / "l.toml").write_text(
        '[[matrix]]\nname = "load"\ntrajectory = ["square"]\ncontroller = ["dob"]\nloops = 3\nsettle_loops = 1\n'
        "trajectory_params = { side = 0.4, speed = 0.2 }\n"
    )
    rows = run_campaign(load_campaign(tmp_path / "l.toml"), tmp_path / "out", progress=False, report=False)
    assert [r["name"] for r in rows] == ["load_square_dob"]
    assert rows[0]["duration"] == pytest.approx(3 * 8.0)  # 1.6 m at 0.2 m/s, three times
    assert len(rows[0]["loop_rms_error_m"]) == 3
    per_loop = read_json(tmp_path / "out" / "load_square_dob" / "metrics.json")["per_loop"]
    assert rows[0]["loop_rms_error_m"] == [lp["rms_error_m"] for lp in per_loop]
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "## RMS |e| per loop (mm)" in md and "| loop 1 | loop 2 | loop 3 |" in md


def test_gains_set_by_the_campaign_tell_a_controller_apart(tmp_path: Path) -> None:
    (tmp_path / "g.toml").write_text(
        '[defaults]\nduration = 2.0\nsettle_s = 1.0\n[[runs]]\nname = "paper-gains"\n'
        '[[runs]]\nname = "low-L"\ncontroller_params = { L1 = 20.0, L2 = 20.0 }\n'
    )
    rows = run_campaign(load_campaign(tmp_path / "g.toml"), tmp_path / "out", progress=False, report=False)
    assert [r["controller_params"] for r in rows] == [{}, {"L1": 20.0, "L2": 20.0}]
    table = [
        md_cells(line) for line in (tmp_path / "out" / "summary.md").read_text().splitlines() if line.startswith("| ")
    ]
    col = table[0].index("controller")
    assert [row[col] for row in table[1:]] == ["dob", "dob L1=20 L2=20"]
    cells = read_json(tmp_path / "out" / "summary.json")["cells"]
    assert [c["controller_params"] for c in cells] == [{}, {"L1": 20.0, "L2": 20.0}]


def test_force_never_deletes_what_a_campaign_did_not_write(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "small.toml").write_text(SMALL)
    (tmp_path / "mydata" / "circle_dob").mkdir(parents=True)
    (tmp_path / "mydata" / "circle_dob" / "thesis.tex").write_text("precious")
    proc = wmr("campaign", "run", "small.toml", "--out", "mydata", "--force", "-q")
    assert_config_error(proc, "mydata", "campaign.json", "never deletes")
    assert (tmp_path / "mydata" / "circle_dob" / "thesis.tex").read_text() == "precious"


def test_out_below_a_file_is_refused(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "small.toml").write_text(SMALL)
    (tmp_path / "afile").write_text("x")
    assert_config_error(wmr("campaign", "run", "small.toml", "--out", "afile/sub", "-q"), "afile", "not a folder")


def test_files_named_in_a_campaign_are_found_next_to_it(tmp_path: Path, wmr: WmrRunner) -> None:
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "wet.toml").write_text((REPO / "examples" / "disturbance.toml").read_text())
    (sub / "c.toml").write_text('[defaults]\nduration = 1.0\nsettle_s = 0.5\n[matrix]\ndisturbance = ["wet.toml"]\n')
    proc = wmr("campaign", "run", "sub/c.toml", "--out", "out", "--no-report", "-q")  # run from the parent
    assert proc.returncode == 0, proc.stderr
    assert [r["name"] for r in read_json(tmp_path / "out" / "summary.json")["runs"]] == ["wet"]


def test_a_live_campaign_must_not_vary_what_a_live_run_cannot_apply(tmp_path: Path) -> None:
    from wmr.campaign import check_campaign_dir

    (tmp_path / "c.toml").write_text("[defaults]\nduration = 2.0\n[matrix]\ncontrol_hz = [100.0, 20.0]\n")
    campaign = load_campaign(tmp_path / "c.toml")
    check_campaign_dir(tmp_path / "out", campaign, "offline", False)  # fine offline
    with pytest.raises(ConfigError, match=r"control_hz varies across runs \(20, 100\).*offline"):
        check_campaign_dir(tmp_path / "out", campaign, "live", False)


def test_leftovers_changes_and_strays_are_handled_and_said(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(THREE.format(duration=2.0))
    out = tmp_path / "out"
    run_campaign(load_campaign(path), out, progress=False, report=False, log=lambda _: None)
    # What a kill -9 of a live campaign leaves: a half-recorded run; plus a stray folder and
    # a half-written summary.
    crashed = out / ".kanayama.partial-999999"
    crashed.mkdir()
    (crashed / "run.mcap").write_bytes(b"recorded")
    (out / "notes").mkdir()
    (out / ".summary.json.tmp-999999").write_text("{")
    path.write_text(THREE.format(duration=2.0).replace('"kanayama"]', '"kanayama"]\nload_kg = [1.0]'))
    logged: list[str] = []
    run_campaign(load_campaign(path), out, progress=False, report=False, log=logged.append)
    text = "\n".join(logged)
    assert "kanayama: a run cut short by a crash is kept as kanayama.previous-1/" in text
    assert (out / "kanayama.previous-1" / "run.mcap").read_bytes() == b"recorded"
    assert "3 earlier runs were planned differently" in text
    assert "1 folders in" in text and "notes" in text
    assert not list(out.glob(".*.tmp-*")) and leftovers(out) == []


def test_a_report_skipped_earlier_is_made_when_asked_for(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(THREE.format(duration=2.0))
    out = tmp_path / "out"
    run_campaign(load_campaign(path), out, progress=False, report=False, log=lambda _: None)
    assert not list(out.glob("*/report.png"))
    run_campaign(load_campaign(path), out, progress=False, report=True, log=lambda _: None)
    assert len(list(out.glob("*/report.png"))) == 3

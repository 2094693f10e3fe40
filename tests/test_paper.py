"""The paper's simulation cases (section 5) under the justified slip reading (`paper`): what the
issue asks the reproduction to show, measured on the model. See docs/paper.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from conftest import WmrRunner
from matplotlib.image import imread

from wmr.campaign import load_campaign
from wmr.config import ExperimentConfig
from wmr.errors import ConfigError
from wmr.experiment import run_experiment
from wmr.metrics import compute_metrics
from wmr.paper_figures import FIGURES, write_figures
from wmr.params import RobotParams
from wmr.sim import simulate

REPO = Path(__file__).resolve().parents[1]

LIMIT = RobotParams().wheel_speed_limit
_runs: dict[tuple[str, str], dict[str, Any]] = {}


def paper_case(trajectory: str, controller: str) -> dict[str, Any]:
    """Section 5 as `make paper` runs it: 120 s, 100 Hz control, perfect camera, steady from 60 s."""
    key = (trajectory, controller)
    if key not in _runs:
        cfg = ExperimentConfig(
            trajectory=trajectory, controller=controller, disturbance="paper", duration=120.0, control_hz=100.0
        )
        _runs[key] = compute_metrics(simulate(cfg), cfg.settle_s, LIMIT)
    return _runs[key]


@pytest.mark.parametrize("trajectory", ["circle", "eight"])
def test_dob_beats_nodob_tenfold_with_smooth_unsaturated_commands(trajectory: str) -> None:
    dob, nodob = paper_case(trajectory, "dob"), paper_case(trajectory, "nodob")
    assert dob["finite"] and nodob["finite"]
    # measured: circle 0.64 against 8.34 mm, eight 0.61 against 13.9 mm
    assert dob["steady_rms_error_m"] <= nodob["steady_rms_error_m"] / 10
    assert dob["steady_saturation_fraction"] == 0.0
    assert dob["max_cmd_step_rad_s"] <= 0.5  # measured 0.010 (circle), 0.021 (eight)
    assert dob["max_wheel_cmd_rad_s"] <= LIMIT + 1e-9


def test_the_experiment_through_a_camera_stays_within_the_papers_3_cm() -> None:
    """experiments/paper.toml's camera runs (30 Hz, 66 ms, 0.5 mm / 0.2 deg, 4 loops of the fitted
    circle, 5 kg): steady RMS under the paper's 3 cm for both laws at the paper's gains; ours tuned
    to the camera keeps even the largest steady excursion under it, with smooth wheels."""
    planned = {r.name: r.config for r in load_campaign(str(REPO / "experiments" / "paper.toml")).runs}
    got = {}
    for name in ("camera-circle_5kg_dob-paper", "camera-circle_5kg_dob", "camera-tuned-circle_5kg"):
        cfg = planned[name]
        got[name] = compute_metrics(simulate(cfg), cfg.settle_s, LIMIT)
    printed, ours, tuned = got.values()
    assert [len(m["per_loop"]) for m in got.values()] == [4, 4, 4]  # every loop, the camera's too
    assert printed["steady_rms_error_m"] < 0.03  # measured 14.7 mm (max 69 mm)
    assert ours["steady_rms_error_m"] < 0.01  # measured 3.0 mm (max 22 mm)
    assert tuned["steady_max_error_m"] < 0.01  # measured 4.9 mm (RMS 1.98 mm)
    assert tuned["max_cmd_step_rad_s"] < 0.5  # measured 0.17 rad/s; 15-20 at the paper's L = 100
    # the chatter docs/paper.md reports at the paper's L = 100 (Fig. 26), which the tuning removes
    assert ours["max_cmd_step_rad_s"] > 5 and printed["max_cmd_step_rad_s"] > 5


# --- the figure set (wmr paper-figures, make paper) ---------------------------------------------


def test_every_figure_8_to_37_once_from_runs_of_the_paper_campaign() -> None:
    assert [f.number for f in FIGURES] == list(range(8, 38))
    planned = {r.name for r in load_campaign(str(REPO / "experiments" / "paper.toml")).runs}
    for f in FIGURES:
        assert f.kind in ("path", "errors", "commands", "wheels", "disturbance"), f
        for _, run in f.runs:
            assert run in planned, (f.number, run)
    # the simulation figures compare the law of the figure with ours; the experiments add the tuned law
    assert [run for _, run in FIGURES[0].runs] == ["circle_paper_0kg_dob-paper", "circle_paper_0kg_dob"]
    assert [run for _, run in FIGURES[15 - 8].runs] == ["circle_paper_0kg_switching", "circle_paper_0kg_dob"]
    assert [run for _, run in FIGURES[37 - 8].runs] == [
        "camera-square_5kg_dob-paper",
        "camera-square_5kg_dob",
        "camera-tuned-square_5kg",
    ]
    assert (FIGURES[26 - 8].kind, FIGURES[10 - 8].kind) == ("wheels", "commands")


def test_figures_are_drawn_one_file_each(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    short = ExperimentConfig(trajectory="square", controller="dob", disturbance="paper", duration=2.0, settle_s=1.0)
    for name in sorted({run for f in FIGURES for _, run in f.runs}):
        run_experiment(short, runs / name, report=False)
    paths = write_figures(runs, tmp_path / "figs")
    assert [p.name for p in paths] == [f"fig{n:02d}.png" for n in range(8, 38)]
    for f, p in zip(FIGURES, paths, strict=True):
        image = imread(p)
        assert image.shape[1] == round(72 * 5.0 * len(f.runs))  # one panel per run, side by side
        assert image.std() > 0.01  # something is drawn


def test_missing_runs_are_named(tmp_path: Path, wmr: WmrRunner) -> None:
    with pytest.raises(ConfigError, match="circle_paper_0kg_dob-paper"):
        write_figures(tmp_path, tmp_path / "figs")
    assert not (tmp_path / "figs").exists()
    proc = wmr("paper-figures", "nothere", "--out", "figs")
    assert proc.returncode == 2
    assert "runs missing" in proc.stderr and "circle_paper_0kg_dob" in proc.stderr
    assert not (tmp_path / "figs").exists()

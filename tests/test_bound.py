"""The optimal-control bound (``wmr bound``): a real trajectory, below every controller's error."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import WmrRunner, assert_config_error

from wmr.bound import replay, solve
from wmr.config import ExperimentConfig
from wmr.disturbances import NONE, PAPER_LITERAL
from wmr.params import RobotParams
from wmr.sim import simulate
from wmr.trajectories import make_trajectory

pytest.importorskip("casadi")

WINDOW = (60.0, 66.0)  # one lateral-slip period and a little: a few seconds to solve


def test_the_witness_is_a_real_trajectory_within_the_wheel_limit() -> None:
    traj, robot = make_trajectory("circle"), RobotParams()
    bound = solve(traj, PAPER_LITERAL, robot, *WINDOW, dt=0.1)
    assert bound.solver_status == "Solve_Succeeded"
    assert np.abs(bound.wheels).max() <= robot.wheel_speed_limit * (1 + 1e-6)
    # Driven open loop through the core's own kinematics, the wheel speeds give the same error.
    rms, worst = replay(bound, traj, PAPER_LITERAL, robot)
    assert rms == pytest.approx(bound.rms_error_m, rel=0.02)
    assert worst == pytest.approx(bound.max_error_m, rel=0.05)
    # The printed lateral slip read in m/s (0.2 m/s against a 0.1 m/s reference) cannot be cancelled:
    # centimetres remain even with the future known, and the best answer spins the robot.
    assert 0.005 < bound.rms_error_m < 0.05
    assert bound.mean_abs_yaw_rate_rad_s > 1.0


def test_no_controller_in_the_simulation_beats_the_bound() -> None:
    traj, robot = make_trajectory("circle"), RobotParams()
    bound = solve(traj, PAPER_LITERAL, robot, *WINDOW, dt=0.1)
    for controller in ("dob", "nodob", "kanayama"):
        run = simulate(ExperimentConfig(controller=controller, disturbance="paper-literal", duration=WINDOW[1]))
        t = run.col("t")
        inside = (t >= WINDOW[0]) & (t <= WINDOW[1])
        err = np.hypot(run.col("x_d") - run.col("x"), run.col("y_d") - run.col("y"))[inside]
        assert math.sqrt(float(np.mean(err**2))) > bound.rms_error_m, controller


def test_without_disturbance_the_reference_can_be_tracked_exactly() -> None:
    bound = solve(make_trajectory("eight"), NONE, RobotParams(), 10.0, 20.0, dt=0.1)
    assert bound.rms_error_m < 1e-4


def test_cli_prints_the_figures_and_writes_the_trajectory(wmr: WmrRunner, tmp_path: Path) -> None:
    proc = wmr("bound", "--from", "60", "--to", "64", "--dt", "0.1", "--json", "--csv", "best.csv")
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout)
    assert figures["disturbance"] == "paper-literal" and figures["wheel_speed_limit_rad_s"] == 10.0
    assert figures["replayed_rms_error_m"] == pytest.approx(figures["rms_error_m"], rel=0.02)
    with (tmp_path / "best.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["t", "x", "y", "theta", "x_d", "y_d", "omega_r", "omega_l"]
    assert len(rows) == 41 and float(rows[0]["t"]) == 60.0 and float(rows[-1]["t"]) == 64.0
    assert max(abs(float(r["omega_r"])) for r in rows) <= 10.0 + 1e-6


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--from", "70", "--to", "60"), "--from"),
        (("--dt", "0"), "dt"),
        (("--dt", "1e-6"), "intervals"),
        (("--trajectory", "spiral"), "spiral"),
        (("--disturbance", "nowhere.toml"), "nowhere.toml"),
        (("--csv", "no/such/dir/out.csv"), "--csv"),
    ],
)
def test_cli_bad_input_names_the_problem(wmr: WmrRunner, args: tuple[str, ...], needle: str) -> None:
    assert_config_error(wmr("bound", *args), needle)

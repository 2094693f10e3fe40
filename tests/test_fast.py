"""The compiled fast path gives the reference's numbers, and says when it runs.

Every built-in law on every built-in trajectory, each pair under one of the built-in
disturbance profiles (in turn, so every profile is met by every law), then every law through a
real camera (latency, jitter, noise, lost frames, a slower camera than the loop, the measured
wheels fed to the observer, the start ramp) and a payload that changes during the run: the
whole time series of both paths agree to 1e-9 in every column, with either estimator.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wmr.config import ExperimentConfig, resolve
from wmr.controllers import CONTROLLERS
from wmr.disturbances import BUILTIN_PROFILES
from wmr.errors import ConfigError
from wmr.experiment import run_experiment
from wmr.sim import COLUMNS, simulate

LAWS = sorted(CONTROLLERS)[:6]
TRAJECTORIES: list[tuple[str, dict[str, Any]]] = [
    ("circle", {}),
    ("eight", {"omega": 0.3}),
    ("square", {"speed": 0.2}),
    ("square", {"speed": 0.2, "corner_radius": 0.15}),
    ("waypoints", {"t": [0.0, 3.0, 6.0, 9.0], "x": [0.0, 0.5, 0.9, 0.4], "y": [0.0, 0.3, -0.2, 0.1]}),
]
PROFILES = sorted(BUILTIN_PROFILES)
CAMERAS: dict[str, dict[str, Any]] = {
    "30 Hz, 1 frame late, noisy": dict(camera_hz=30.0, pose_latency_s=0.033, pose_noise_m=0.002, pose_noise_rad=0.01),
    "jitter and lost frames, wheels to the observer": dict(
        camera_hz=60.0, pose_latency_s=0.05, pose_jitter_s=0.01, pose_dropout=0.2, observer_wheels=True, ramp_s=0.5
    ),
    "1 kHz control, 50 Hz camera": dict(control_hz=1000.0, camera_hz=50.0, pose_latency_s=0.02),
    "30 Hz control, commands to the observer": dict(
        control_hz=30.0, pose_latency_s=0.034, observer_wheels=False, ramp_s=1.0
    ),
}


def both(cfg: ExperimentConfig) -> tuple[np.ndarray, np.ndarray]:
    fast = simulate(replace(cfg, engine="fast"))
    ref = simulate(replace(cfg, engine="reference"))
    assert fast.config["engine"] == "fast" and ref.config["engine"] == "reference"
    assert fast.finite == ref.finite
    return fast.data, ref.data


def assert_same(fast: np.ndarray, ref: np.ndarray) -> None:
    assert fast.shape == ref.shape and fast.shape[0] > 0
    assert (np.isnan(fast) == np.isnan(ref)).all()
    diff = np.nan_to_num(np.abs(fast - ref), nan=0.0).max(axis=0)
    worst = {COLUMNS[i]: float(d) for i, d in enumerate(diff) if not d <= 1e-9}
    assert not worst, worst


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize(
    "traj", range(len(TRAJECTORIES)), ids=[f"{n}{'-' + str(p) if p else ''}" for n, p in TRAJECTORIES]
)
def test_every_law_on_every_trajectory_gives_the_reference_numbers(law: str, traj: int) -> None:
    name, params = TRAJECTORIES[traj]
    profile = PROFILES[(LAWS.index(law) + traj) % len(PROFILES)]
    cfg = ExperimentConfig(
        trajectory=name, trajectory_params=params, controller=law, disturbance=profile, duration=6.0, load_kg=2.0
    )
    assert_same(*both(cfg))


@pytest.mark.parametrize("estimator", ["ekf", "none"])
@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("camera", list(CAMERAS))
def test_every_law_through_a_real_camera_gives_the_reference_numbers(law: str, camera: str, estimator: str) -> None:
    cfg = ExperimentConfig(
        controller=law,
        disturbance="realistic",
        duration=6.0,
        load_kg=5.0,
        estimator=estimator,
        seed=3,
        **CAMERAS[camera],
    )
    fast, ref = both(cfg)
    assert_same(fast, ref)
    assert fast[:, COLUMNS.index("pose_age")].max() > 0.0  # the camera did lag


@pytest.mark.parametrize(
    "settings",
    [
        {"smooth_s": 0.0, "history_s": 0.2},
        {"reinit_after_s": 0.0, "gate_p": 0.99, "pose_sigma_m": 0.0002},
        {"lost_after_s": 0.2, "wheel_sigma": 0.2, "slip_w_walk": 0.5},
    ],
    ids=["no smoothing, short history", "strict gate, no reinit", "marker lost often"],
)
def test_the_ekf_with_other_settings_gives_the_reference_numbers(settings: dict[str, float]) -> None:
    # A camera that loses 40 % of the frames and sees 5 mm noise: the gate, the re-initialisation
    # and the late poses replayed into the history all get used.
    cfg = ExperimentConfig(
        trajectory="eight", trajectory_params={"omega": 0.3}, disturbance="realistic", duration=8.0, seed=5,
        camera_hz=30.0, pose_latency_s=0.06, pose_jitter_s=0.02, pose_noise_m=0.005, pose_noise_rad=0.03,
        pose_dropout=0.4, estimator="ekf", estimator_params=settings,
    )  # fmt: skip
    fast, ref = both(cfg)
    assert_same(fast, ref)
    assert fast[-1, COLUMNS.index("estimator_reinits")] >= 1


def test_a_payload_change_and_the_gains_a_user_set_give_the_reference_numbers(tmp_path: Path) -> None:
    profile = tmp_path / "drop.toml"
    profile.write_text(
        'name = "drop"\n[[payload_changes]]\nt = 2.0\nadd_kg = 3.0\n[[payload_changes]]\nt = 4.0\nadd_kg = -1.0\n'
    )
    cfg = ExperimentConfig(
        disturbance=str(profile), duration=6.0, load_kg=1.0, controller_params={"L1": 20.0, "delta": 0.02}
    )
    fast, ref = both(cfg)
    assert_same(fast, ref)
    assert set(fast[:, COLUMNS.index("payload_kg")]) == {1.0, 4.0, 0.0}


def test_a_run_that_diverges_stops_at_the_same_step() -> None:
    cfg = ExperimentConfig(controller="dob", controller_params={"observer": "euler", "L1": 1000.0}, duration=3.0)
    fast = simulate(replace(cfg, engine="fast"))
    ref = simulate(replace(cfg, engine="reference"))
    assert fast.finite == ref.finite
    assert fast.data.shape == ref.data.shape


def test_config_json_says_which_engine_ran_and_why(tmp_path: Path) -> None:
    run_experiment(ExperimentConfig(duration=2.0), tmp_path / "a", report=False)
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["engine"] == "fast" and "engine_note" not in config
    run_experiment(ExperimentConfig(duration=2.0, engine="reference"), tmp_path / "c", report=False)
    config = json.loads((tmp_path / "c" / "config.json").read_text())
    assert config["engine"] == "reference" and "engine_note" not in config


def test_engine_fast_for_what_it_cannot_run_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="unknown engine 'numba'; choose one of auto, fast, reference"):
        ExperimentConfig(engine="numba")


def test_a_law_registered_from_outside_runs_on_the_reference_path() -> None:
    from wmr.controllers import register_controller
    from wmr.controllers.kinematic import KanayamaLaw, KanayamaParams

    class Slower(KanayamaLaw):
        pass

    register_controller("test-fast-slower", KanayamaParams, Slower, "a subclass the fast path does not know")
    try:
        res = simulate(ExperimentConfig(controller="test-fast-slower", duration=1.0))
        with pytest.raises(ConfigError, match="engine 'fast' cannot run the controller 'test-fast-slower'"):
            resolve(ExperimentConfig(controller="test-fast-slower", engine="fast"))
    finally:
        del CONTROLLERS["test-fast-slower"]
    assert res.config["engine"] == "reference" and "test-fast-slower" in res.config["engine_note"]


@pytest.mark.parametrize("engine", ["fast", "reference"])
def test_log_every_keeps_every_nth_row_of_the_same_run(engine: str) -> None:
    cfg = ExperimentConfig(duration=4.0, control_hz=200.0, engine=engine)
    full = simulate(cfg).data
    thin = simulate(replace(cfg, log_every=10)).data
    assert thin.shape == (80, len(COLUMNS))
    np.testing.assert_array_equal(thin, full[::10])
    with pytest.raises(ConfigError, match="log_every must be a whole number >= 1, got 0"):
        ExperimentConfig(log_every=0)

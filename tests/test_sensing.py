"""The simulated camera and encoders, and closed-loop runs through them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr.config import ExperimentConfig
from wmr.errors import ConfigError
from wmr.metrics import compute_metrics
from wmr.sensing import TICKS_PER_REV, CameraModel, ClockMap, PoseSpread, camera_frames, encoder_speeds
from wmr.sim import simulate

LIMIT = 10.0


def test_frames_arrive_late_by_the_latency_and_keep_the_old_noise_draws() -> None:
    cam = CameraModel(hz=30.0, latency_s=0.066, noise_m=0.001, noise_rad=0.005)
    f = camera_frames(cam, 10.0, 1000.0, np.random.default_rng(4))
    assert len(f) == 300
    np.testing.assert_allclose(f.arrival_s - f.capture_step / 1000.0, 0.066, atol=1e-9)
    # The same normals, in the same order, as the runs made before the camera model existed.
    expected = np.random.default_rng(4).standard_normal((300, 3)) * np.array([0.001, 0.001, 0.005])
    np.testing.assert_array_equal(f.noise, expected)
    assert not f.lost.any()


def test_jitter_spreads_the_delay_and_reorders_frames_and_dropout_loses_its_share() -> None:
    cam = CameraModel(hz=30.0, latency_s=0.1, jitter_s=0.02, dropout=0.05)
    f = camera_frames(cam, 200.0, 1000.0, np.random.default_rng(1))
    delay = f.arrival_s - f.capture_step / 1000.0
    assert delay.mean() == pytest.approx(0.1, abs=0.002)
    assert delay.std() == pytest.approx(0.02, abs=0.002)
    assert (delay >= 0).all()
    assert (np.diff(f.arrival_s) < 0).any()  # some frames overtake the one before
    n = len(f)
    assert abs(f.lost.sum() - 0.05 * n) < 4 * math.sqrt(0.05 * 0.95 * n)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"hz": 0.0}, "camera_hz"), ({"dropout": 1.0}, "pose_dropout"), ({"jitter_s": -0.1}, "pose_jitter_s")],
)
def test_bad_camera_settings_are_named(kw: dict[str, float], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        CameraModel(**kw)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"pose_dropout": 1.5}, "pose_dropout"),
        ({"camera_hz": 5000.0}, "camera_hz"),
        ({"estimator": "kalman"}, "unknown estimator"),
        ({"estimator_params": {"nope": 1}}, "nope"),
        ({"ramp_s": -1.0}, "ramp_s"),
    ],
)
def test_bad_experiment_sensing_settings_are_named(kw: dict[str, object], needle: str) -> None:
    from wmr.config import resolve

    with pytest.raises(ConfigError, match=needle):
        resolve(ExperimentConfig(**kw))  # type: ignore[arg-type]


def test_encoders_count_whole_ticks() -> None:
    tick = 2 * math.pi / TICKS_PER_REV
    wr, wl = encoder_speeds((0.0, 0.0), (10.5 * tick, -3.2 * tick), 0.01)
    assert wr == pytest.approx(10 * tick / 0.01)
    assert wl == pytest.approx(-4 * tick / 0.01)


def test_a_perfect_camera_is_the_papers_simulation() -> None:
    """No estimator, the commands to the observer, no ramp: the numbers the project always had."""
    cfg = ExperimentConfig(disturbance="realistic", duration=2.0, control_hz=30.0)
    assert (cfg.estimator_used, cfg.observer_wheels_used, cfg.ramp_used) == ("none", False, 0.0)
    noisy = ExperimentConfig(disturbance="realistic", duration=2.0, control_hz=30.0, pose_noise_m=0.001)
    assert (noisy.estimator_used, noisy.observer_wheels_used, noisy.ramp_used) == ("ekf", True, 0.5)
    slow = ExperimentConfig(control_hz=100.0, camera_hz=30.0)
    assert slow.estimator_used == "ekf"


def test_the_estimator_sees_the_pose_at_the_control_instant_despite_latency() -> None:
    run = simulate(
        ExperimentConfig(disturbance="realistic", duration=10.0, control_hz=100.0, camera_hz=30.0, pose_latency_s=0.1)
    )
    t = run.col("t")
    late = t > 2.0
    err = np.hypot(run.col("x") - run.col("x_true"), run.col("y") - run.col("y_true"))[late]
    # The newest pose is 100-133 ms old, the robot moves 0.1 m/s: 10-13 mm behind without prediction.
    age = run.col("pose_age")[late]
    assert age.min() >= 0.1 - 1e-9 and age.max() <= 0.1 + 1 / 30 + 0.011
    assert np.sqrt(np.mean(err**2)) < 0.5e-3
    assert np.allclose(np.diff(t[late]), 0.01)  # stamped at the control instant, not at capture


def test_the_estimator_learns_the_slip() -> None:
    run = simulate(ExperimentConfig(disturbance="realistic", duration=30.0, control_hz=100.0, camera_hz=30.0))
    late = run.col("t") > 5.0
    for name in ("slip_v", "slip_w", "slip_lat"):
        est, true = run.col(name)[late], run.col(name + "_true")[late]
        # Tracks most of a slip that swings with a 6 s period: the error is well under the slip itself.
        assert np.sqrt(np.mean((est - true) ** 2)) < 0.5 * np.sqrt(np.mean(true**2)), name


def test_the_consistent_observer_survives_a_frame_of_latency_without_an_estimator() -> None:
    """One 30 Hz frame late used to make the paper's L = 100 bang-bang (21.7 mm, 14.5 rad/s steps):
    told the wheel speeds that acted between the two poses, the observer stays smooth."""
    base = dict(disturbance="realistic", load_kg=5.0, duration=80.0, settle_s=40.0, control_hz=30.0)
    m = compute_metrics(simulate(ExperimentConfig(**base, pose_latency_s=0.033, estimator="none")), 40.0, LIMIT)  # type: ignore[arg-type]
    assert m["steady_rms_error_m"] < 1.5e-3
    assert m["max_cmd_step_rad_s"] < 0.1
    old = compute_metrics(
        simulate(ExperimentConfig(**base, pose_latency_s=0.033, estimator="none", observer_wheels=False)),  # type: ignore[arg-type]
        40.0,
        LIMIT,
    )
    assert old["max_cmd_step_rad_s"] > 5.0  # what it was: the commands fed back as "disturbance"


def test_pose_spread_measures_a_static_markers_noise_and_the_latency() -> None:
    rng = np.random.default_rng(3)
    sp = PoseSpread(window_s=5.0)
    for k in range(300):  # 10 s at 30 Hz, 40 ms late, 0.3 mm / 0.002 rad of noise, heading near +-pi
        t = 1000.0 + k / 30
        nx, ny, nt = rng.normal(0.0, [0.0003, 0.0003, 0.002])
        sp.add(t, t + 0.04 + 0.01 * (k % 2), 0.5 + nx, -0.2 + ny, math.pi - 0.001 + nt)
    s = sp.spread(1000.0 + 299 / 30)
    assert s.static and s.poses in (150, 151)  # the window's edge counts
    assert s.rate_hz == pytest.approx(30.0, rel=1e-6) and type(s.rate_hz) is float  # the wire takes no numpy
    assert s.noise_m == pytest.approx(0.0003, rel=0.15) and s.noise_rad == pytest.approx(0.002, rel=0.15)
    assert 0.04 - 1e-9 <= s.latency_s <= 0.05 + 1e-9 and s.latency_p95_s == pytest.approx(0.05)


def test_pose_spread_of_a_moving_marker_claims_no_noise() -> None:
    sp = PoseSpread(window_s=2.0)
    for k in range(90):
        t = k / 30
        sp.add(t, t + 0.03, 0.01 * t, 0.0, 0.0)  # 1 cm/s: too slow to see, too fast to call noise
    s = sp.spread(89 / 30)
    assert not s.static and math.isnan(s.noise_m) and s.latency_s == pytest.approx(0.03)
    sp.add(math.nan, 0.0, 0.0, 0.0, 0.0)  # ignored
    assert PoseSpread().spread(0.0).poses == 0


def test_clock_map_takes_the_jitter_out_of_arrival_stamps() -> None:
    rng = np.random.default_rng(5)
    cm = ClockMap(window_s=10.0)
    t_us = 4_294_000_000  # wraps after a second
    host0 = 1_700_000_000.0
    errors = []
    for k in range(3000):  # 30 s at 100 Hz, each frame 1 ms to 41 ms late
        dev = t_us + k * 10_000
        sent = host0 + k * 0.01
        stamp = cm.host_time(dev % 2**32, sent + 0.001 + 0.04 * rng.random() ** 3)
        if k > 300:
            errors.append(stamp - sent)
    e = np.array(errors)
    assert e.max() - e.min() < 0.002  # the arrival jitter (40 ms) is gone
    assert e.min() >= 0.0 and e.max() < 0.004  # off by about the smallest delay
    # The device restarts: its counter starts again near 0; the map starts over at once.
    s = cm.host_time(5_000, host0 + 30.0 + 0.002)
    assert cm.resets == 1 and abs(s - (host0 + 30.0 + 0.002)) < 1e-9

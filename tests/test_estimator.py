"""The pose estimator: consistent on data from its own model, exact for late and out-of-order
poses, a gate that refuses jumps, clean re-initialisation when the marker comes back."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from wmr.errors import ConfigError
from wmr.estimator import EstimatorParams, SlipEkf, make_estimator
from wmr.types import Pose

R, B = 0.06, 0.155


def straight_run(ekf: SlipEkf, t_end: float, w: float = 2.0, fb_hz: float = 100.0, t0: float = 0.0) -> None:
    """Wheel samples of a robot driving straight at w rad/s on both wheels."""
    n0 = round(t0 * fb_hz)
    for k in range(n0 + 1, round(t_end * fb_hz) + 1):
        ekf.wheels(k / fb_hz, w, w)


def truth_straight(t: float, w: float = 2.0) -> Pose:
    return Pose(R * w * t, 0.0, 0.0)


class MonteCarlo:
    """Truth from the filter's own model (integrated finely), wheels and camera with its noise."""

    def __init__(self, p: EstimatorParams, seed: int, latency: float = 0.066, cam_hz: float = 30.0) -> None:
        self.p, self.rng, self.latency, self.cam_hz = p, np.random.default_rng(seed), latency, cam_hz

    def run(self, t_end: float) -> tuple[np.ndarray, SlipEkf]:
        p, rng = self.p, self.rng
        ekf = SlipEkf(p)
        dt = 1e-3
        x = np.array([0.0, 0.0, 0.3, 0.01, 0.05, -0.01])  # true state, slip included
        phi = np.zeros(2)
        phi_prev = np.zeros(2)
        pending: list[tuple[float, float, Pose]] = []
        n = round(t_end / dt)
        fb_every, cam_every = 10, round(1.0 / (self.cam_hz * dt))
        for k in range(1, n + 1):
            t = k * dt
            wr = 2.0 + 0.5 * math.sin(0.7 * t)
            wl = 2.0 - 0.5 * math.sin(0.7 * t)
            v = R * (wr + wl) / 2 + x[3]
            w = R * (wr - wl) / (2 * B) + x[4]
            thm = x[2] + 0.5 * w * dt
            x[0] += (v * math.cos(thm) - x[5] * math.sin(thm)) * dt
            x[1] += (v * math.sin(thm) + x[5] * math.cos(thm)) * dt
            x[2] += w * dt
            x[0:2] += rng.normal(0.0, p.pose_walk_m * math.sqrt(dt), 2)
            x[3:6] += (
                rng.normal(0.0, 1.0, 3) * np.array([p.slip_v_walk, p.slip_w_walk, p.slip_lat_walk]) * math.sqrt(dt)
            )
            phi += np.array([wr, wl]) * dt
            if k % cam_every == 0:
                z = Pose(
                    x[0] + rng.normal(0, p.pose_sigma_m),
                    x[1] + rng.normal(0, p.pose_sigma_m),
                    x[2] + rng.normal(0, p.pose_sigma_rad),
                )
                pending.append((t + self.latency, t, z))
            if k % fb_every == 0:
                # Encoder mean speed over the period, with the filter's assumed sample noise.
                mean = (phi - phi_prev) / (fb_every * dt)
                phi_prev = phi.copy()
                noisy = mean + rng.normal(0.0, p.wheel_sigma, 2)
                ekf.wheels(t, float(noisy[0]), float(noisy[1]))
            while pending and pending[0][0] <= t + 1e-12:
                arr, cap, z = pending.pop(0)
                ekf.camera(cap, z, arr)
        return x.copy(), ekf


def test_nees_within_chi2_bounds_on_data_from_the_model() -> None:
    """Normalised estimation error squared, one independent sample per Monte Carlo run at the
    same time, summed over runs: inside the two-sided 99 % chi-square interval of 6 M dof."""
    p = EstimatorParams(smooth_s=0.0, pose_sigma_m=0.001, pose_sigma_rad=0.005, wheel_sigma=0.05)
    runs = 30
    total = 0.0
    for seed in range(runs):
        x_true, ekf = MonteCarlo(p, seed).run(6.0)
        err = x_true - ekf.state()
        err[2] = (err[2] + math.pi) % (2 * math.pi) - math.pi
        total += float(err @ np.linalg.solve(ekf.covariance(), err))
    lo, hi = chi2.ppf(0.005, 6 * runs), chi2.ppf(0.995, 6 * runs)
    assert lo <= total <= hi, f"NEES sum {total:.1f} outside [{lo:.1f}, {hi:.1f}] (mean {total / runs:.2f}, want 6)"


def test_the_latency_is_measured_from_the_stamps() -> None:
    ekf = SlipEkf()
    straight_run(ekf, 1.0)
    ekf.camera(0.934, truth_straight(0.934), 1.0)
    assert ekf.status.latency_s == pytest.approx(0.066)


def test_a_late_pose_corrects_the_state_at_its_capture_time() -> None:
    """A pose given 100 ms late ends where the same pose given on time ends: exact re-filtering."""
    p = EstimatorParams(smooth_s=0.0)
    on_time, late = SlipEkf(p), SlipEkf(p)
    for ekf in (on_time, late):
        ekf.camera(0.0, truth_straight(0.0), 0.0)
    offset = Pose(truth_straight(0.9).x + 0.002, 0.001, 0.0)
    for k in range(1, 101):
        t = k / 100
        on_time.wheels(t, 2.0, 2.0)
        late.wheels(t, 2.0, 2.0)
        if k == 90:
            on_time.camera(0.9, offset, 0.9)
    late.camera(0.9, offset, 1.0)
    np.testing.assert_allclose(late.state(), on_time.state(), atol=1e-12)
    np.testing.assert_allclose(late.covariance(), on_time.covariance(), atol=1e-15)
    # And the correction moved the estimate towards the pose (it was not ignored).
    assert late.state()[0] > truth_straight(1.0).x + 1e-4


def test_a_pose_ahead_of_the_wheel_samples_gives_the_in_order_answer() -> None:
    """Poses and wheel samples travel different paths: on a loaded machine a pose can arrive
    before the wheel samples of its own capture time. The filter puts each sample where it
    belongs, so the answer is the in-order one (and no stretch of time is counted twice)."""
    p = EstimatorParams(smooth_s=0.0)
    in_order, pose_first = SlipEkf(p), SlipEkf(p)
    for ekf in (in_order, pose_first):
        ekf.camera(0.0, truth_straight(0.0), 0.0)
        straight_run(ekf, 0.5)
    seen = Pose(truth_straight(0.55).x + 0.001, 0.0005, 0.0)
    samples = [(k / 100, 2.0 + 0.1 * k % 3, 2.0) for k in range(51, 61)]
    for t, wr, wl in samples:
        in_order.wheels(t, wr, wl)
        if t == 0.55:
            in_order.camera(0.55, seen, 0.56)
    pose_first.camera(0.55, seen, 0.53)  # here before the samples of 0.51 .. 0.55
    for t, wr, wl in samples:
        pose_first.wheels(t, wr, wl)
    np.testing.assert_allclose(pose_first.state(), in_order.state(), atol=1e-12)
    np.testing.assert_allclose(pose_first.covariance(), in_order.covariance(), atol=1e-15)
    assert pose_first.status.rejected == 0


def test_poses_out_of_order_give_the_in_order_answer() -> None:
    p = EstimatorParams(smooth_s=0.0)
    a, b = SlipEkf(p), SlipEkf(p)
    for ekf in (a, b):
        ekf.camera(0.0, truth_straight(0.0), 0.0)
        for k in range(1, 8):  # a pose every 0.1 s up to 0.7 s, in order
            straight_run(ekf, k / 10, t0=(k - 1) / 10)
            ekf.camera(k / 10, truth_straight(k / 10), k / 10)
        straight_run(ekf, 1.0, t0=0.7)
    z1, z2 = Pose(truth_straight(0.8).x + 0.001, 0.0005, 0.001), Pose(truth_straight(0.9).x - 0.001, 0.0, -0.001)
    a.camera(0.8, z1, 0.95)
    a.camera(0.9, z2, 0.96)
    b.camera(0.9, z2, 0.95)
    b.camera(0.8, z1, 0.96)  # older than the one before it
    np.testing.assert_allclose(b.state(), a.state(), atol=1e-12)


def test_a_pose_between_wheel_samples_lands_at_its_own_time() -> None:
    """Capture at 0.905 s between samples at 0.90 and 0.91: predicted there, not at a sample."""
    ekf = SlipEkf(EstimatorParams(smooth_s=0.0, pose_sigma_m=1e-5, pose_sigma_rad=1e-5))
    ekf.camera(0.0, truth_straight(0.0), 0.0)
    straight_run(ekf, 1.0)
    ekf.camera(0.905, truth_straight(0.905), 1.0)
    est = ekf.pose_at(1.0)
    assert est is not None
    assert est.x == pytest.approx(truth_straight(1.0).x, abs=1e-6)


def test_the_gate_rejects_a_half_metre_jump_and_accepts_the_next_good_pose() -> None:
    ekf = SlipEkf(EstimatorParams(pose_sigma_m=0.001))
    ekf.camera(0.0, truth_straight(0.0), 0.0)
    t = 0.0
    for k in range(1, 31):  # one second of good poses at 30 Hz, 100 Hz wheels in between
        straight_run(ekf, k / 30, t0=t)
        t = k / 30
        assert ekf.camera(t, truth_straight(t), t) == "accepted"
    before = ekf.state()
    straight_run(ekf, 31 / 30, t0=t)
    t = 31 / 30
    jump = truth_straight(t)
    assert ekf.camera(t, Pose(jump.x + 0.5, jump.y, jump.theta), t) == "rejected"
    assert ekf.status.rejected == 1
    assert ekf.status.last_nis > 100
    assert abs(ekf.state()[0] - truth_straight(t).x) < 0.002  # the jump did not move the estimate
    assert np.all(np.isfinite(before))
    straight_run(ekf, 32 / 30, t0=t)
    t = 32 / 30
    assert ekf.camera(t, truth_straight(t), t) == "accepted"
    assert ekf.status.accepted == 31 and ekf.status.rejected == 1


def test_the_robot_really_moved_re_initialises_after_rejections_in_a_row() -> None:
    p = EstimatorParams(reinit_after_s=0.3)
    ekf = SlipEkf(p)
    ekf.camera(0.0, truth_straight(0.0), 0.0)
    results = []
    t = 0.0
    for k in range(1, 40):
        straight_run(ekf, k / 30, t0=t)
        t = k / 30
        moved = t > 0.5  # picked up and put down 0.4 m to the side at 0.5 s
        z = Pose(truth_straight(t).x, 0.4 if moved else 0.0, 0.0)
        results.append(ekf.camera(t, z, t))
    assert "rejected" in results and results.count("init") == 1
    assert results[-1] == "accepted"
    assert ekf.state()[1] == pytest.approx(0.4, abs=0.002)


def test_a_marker_lost_and_found_re_initialises_cleanly() -> None:
    ekf = SlipEkf(EstimatorParams(lost_after_s=0.5, smooth_s=0.05))
    ekf.camera(0.0, truth_straight(0.0), 0.0)
    straight_run(ekf, 1.0)
    for k in range(1, 31):
        ekf.camera(k / 30, truth_straight(k / 30), 1.0)
    straight_run(ekf, 3.0, t0=1.0)  # marker lost for two seconds; odometry goes on
    found = Pose(truth_straight(3.0).x + 0.2, 0.1, 0.5)  # and the robot was moved meanwhile
    assert ekf.camera(3.0, found, 3.01) == "init"
    assert ekf.status.reinits == 2
    est = ekf.pose_at(3.0)
    assert est is not None
    # No smoothing blend from the old estimate: the output is the new pose at once.
    assert (est.x, est.y, est.theta) == pytest.approx((found.x, found.y, found.theta), abs=1e-9)
    straight_run(ekf, 3.2, t0=3.0)
    nxt = ekf.pose_at(3.2)
    assert nxt is not None and abs(nxt.y - 0.1 - R * 2.0 * 0.2 * math.sin(0.5)) < 0.002


def test_a_pose_older_than_the_history_is_counted_and_ignored() -> None:
    ekf = SlipEkf(EstimatorParams(history_s=0.3))
    ekf.camera(0.0, truth_straight(0.0), 0.0)
    straight_run(ekf, 2.0)
    ekf.camera(1.9, truth_straight(1.9), 1.95)
    before = ekf.state()
    assert ekf.camera(1.0, Pose(0.0, 0.0, 0.0), 2.0) == "too-old"
    assert ekf.status.too_old == 1
    np.testing.assert_array_equal(ekf.state(), before)


def test_bad_input_is_refused_not_absorbed() -> None:
    ekf = SlipEkf()
    assert ekf.camera(0.0, Pose(math.nan, 0.0, 0.0), 0.0) == "invalid"
    assert not ekf.initialised and ekf.pose_at(0.0) is None
    ekf.camera(0.0, Pose(0.0, 0.0, 0.0), 0.0)
    ekf.wheels(0.01, math.inf, 0.0)  # ignored
    assert np.all(np.isfinite(ekf.state()))
    with pytest.raises(ConfigError, match="smooth"):
        make_estimator("ekf", {"smooth": 0.1})
    with pytest.raises(ConfigError, match="pose_sigma_m"):
        make_estimator("ekf", {"pose_sigma_m": -1})
    with pytest.raises(ConfigError, match="unknown estimator"):
        make_estimator("ukf")


def test_wheel_mean_weights_each_sample_by_its_overlap() -> None:
    ekf = SlipEkf()
    ekf.wheels(0.0, 0.0, 0.0)  # a sample covers the time since the one before it
    ekf.wheels(0.01, 1.0, 2.0)
    ekf.wheels(0.02, 3.0, 4.0)
    assert ekf.wheel_mean(0.005, 0.02) == pytest.approx(
        ((1.0 * 0.005 + 3.0 * 0.01) / 0.015, (2 * 0.005 + 4 * 0.01) / 0.015)
    )
    assert ekf.wheel_mean(0.02, 0.03) == pytest.approx((3.0, 4.0))  # past the newest: it holds

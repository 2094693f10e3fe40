"""Behaviour of the tracking controllers in wmr.controllers.

The expected numbers come from the model, not from the controller code: error rates are finite
differences of the slip kinematics (eqs 1, 3, 4), the observer is run against a virtual error
plant integrated here with RK4, and closed-loop figures come from wmr.sim runs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmr.config import ExperimentConfig
from wmr.controllers import CONTROLLERS, make_controller
from wmr.controllers.dob import DobLaw
from wmr.errors import ConfigError
from wmr.metrics import compute_metrics
from wmr.sim import simulate
from wmr.types import Pose, RefSample

R, B = 0.06, 0.155
LIMIT = 10.0
DOB_FAMILY = sorted(n for n, spec in CONTROLLERS.items() if issubclass(spec[1], DobLaw))


def rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]])


def error_of(pose: np.ndarray, d_pos: np.ndarray) -> np.ndarray:
    return rot(pose[2]) @ (d_pos - pose[:2])


def pose_rate(theta: float, w_r: float, w_l: float) -> np.ndarray:
    """Eqs (1), (3) without slip."""
    speed, omega = R * (w_r + w_l) / 2, R * (w_r - w_l) / (2 * B)
    return np.array([speed * math.cos(theta), speed * math.sin(theta), omega])


def h_true(e: np.ndarray) -> np.ndarray:
    """h(e) of eq (5) with the 1/b in row 2 (checked by finite differences in test_model)."""
    e1, e2 = e
    return np.array([[(e2 / B - 1) * R / 2, -(e2 / B + 1) * R / 2], [-e1 * R / (2 * B), e1 * R / (2 * B)]])


# --- 1. Lyapunov ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("dob", {}), ("dob", {"lambda1": 1.5, "lambda2": 3.0}), ("dob-paper", {}), ("nodob", {}), ("switching", {})],
)
def test_first_command_gives_e_dot_minus_lambda_e(name: str, overrides: dict[str, float]) -> None:
    """Outside the band, with no disturbance and an unsaturated command, the robot moved by the
    law's first command v has e_dot = -lambda e (eq 22 with d = d_hat = 0), so
    V_dot = e^T e_dot = -e^T lambda e < 0 (eq 13). e_dot is a central difference of eq (4)."""
    lam = np.array([overrides.get("lambda1", 2.0), overrides.get("lambda2", 2.0)])
    rng = np.random.default_rng(10)
    accepted = 0
    for _ in range(600):
        pose = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)])
        e = np.array([rng.choice([-1, 1]) * rng.uniform(0.011, 0.3), rng.uniform(-0.1, 0.1)])
        d_pos = pose[:2] + rot(pose[2]).T @ e
        d_vel = rng.uniform(-0.2, 0.2, 2)
        ctrl = make_controller(name, overrides=overrides)
        cmd = ctrl.step(0.0, Pose(*pose), RefSample(0.0, *d_pos, *d_vel, 0.0, 0.0))
        if ctrl.status.saturated:
            continue
        accepted += 1
        hh = 1e-6
        rate = pose_rate(pose[2], cmd.right, cmd.left)
        e_dot = (error_of(pose + hh * rate, d_pos + hh * d_vel) - error_of(pose - hh * rate, d_pos - hh * d_vel)) / (
            2 * hh
        )
        np.testing.assert_allclose(e_dot, -lam * e, rtol=1e-6, atol=1e-8)
        v_dot = e @ e_dot
        assert v_dot == pytest.approx(-(lam * e) @ e, rel=1e-6, abs=1e-10)
        assert v_dot < 0
    assert accepted > 150


@pytest.mark.parametrize("name", ["dob", "nodob"])
@pytest.mark.parametrize("trajectory", ["circle", "eight"])
def test_closed_loop_v_decreases_while_outside_the_band(name: str, trajectory: str) -> None:
    """The whole closed loop, not one step: the kinematic robot (eqs 1, 3, no slip) under the
    law at 1 kHz from 15 cm off the reference. V = |e|^2 / 2 falls on every step outside the
    band (|e1| > delta) with an unsaturated command, at the rate -e^T lambda e of eq (13), and
    the loop converges."""
    from wmr.trajectories import make_trajectory

    traj, ctrl, dt, sub = make_trajectory(trajectory), make_controller(name), 1e-3, 10
    ref = traj.sample(0.0)
    heading = math.atan2(ref.vy, ref.vx)
    pose = np.array([ref.x - 0.12 * math.cos(heading), ref.y - 0.12 * math.sin(heading) - 0.09, heading + 0.2])
    v_prev, e_prev, outside, free = math.inf, None, 0, False
    for k in range(int(30.0 / dt)):
        t = k * dt
        ref = traj.sample(t)
        e = error_of(pose, np.array([ref.x, ref.y]))
        v = 0.5 * float(e @ e)
        if free and abs(e_prev[0]) > 0.01:  # type: ignore[index]
            outside += 1
            assert v < v_prev, (t, e, v, v_prev)
            expected = -2.0 * float(e_prev @ e_prev)  # type: ignore[operator]
            assert (v - v_prev) / dt == pytest.approx(expected, rel=0.05, abs=2e-6)
        cmd = ctrl.step(t, Pose(*pose), ref)
        free = not ctrl.status.saturated and k > 0  # the first step has no observer interval yet
        for _ in range(sub):  # RK4 of the pose under the held command
            h = dt / sub
            k1 = pose_rate(pose[2], *cmd)
            k2 = pose_rate(pose[2] + h / 2 * k1[2], *cmd)
            k3 = pose_rate(pose[2] + h / 2 * k2[2], *cmd)
            k4 = pose_rate(pose[2] + h * k3[2], *cmd)
            pose = pose + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        v_prev, e_prev = v, e
    assert outside > 1000  # most of the approach is outside the band
    assert math.sqrt(2 * v_prev) < 2e-3  # and it converged


# --- 2. observer on a virtual error plant ------------------------------------------------------


def run_virtual_plant(
    hz: float,
    seconds: float,
    d: np.ndarray,
    w: np.ndarray,
    e0: tuple[float, float],
    name: str = "dob",
    overrides: dict[str, object] | None = None,
    substeps: int = 40,
    drop: frozenset[int] = frozenset(),
) -> list[tuple[float, float, float, str, bool]]:
    """Error plant e_dot = w + h(e) v + d with the robot held at pose (0, 0, 0), so T = I,
    e = r_D and T r_D_dot = w. The controller sees D at the current e with velocity w; its
    command v is held between control steps (zero-order hold) while RK4 substeps integrate.
    At the control steps in ``drop`` the controller gets a NaN pose (a lost camera frame).
    Returns (t, dhat1, dhat2, mode, saturated) per control step."""
    ctrl = make_controller(name, overrides=overrides)
    dt = 1.0 / hz
    e = np.array(e0, dtype=float)
    out = []
    for k in range(round(seconds * hz) + 1):
        t = k * dt
        pose = Pose(math.nan if k in drop else 0.0, 0.0, 0.0)
        cmd = ctrl.step(t, pose, RefSample(t, e[0], e[1], w[0], w[1], 0.0, 0.0))
        s = ctrl.status
        out.append((t, s.dhat1, s.dhat2, s.mode, s.saturated))
        v = np.array([cmd.right, cmd.left])

        def f(x: np.ndarray, v: np.ndarray = v) -> np.ndarray:
            return w + h_true(x) @ v + d

        hs = dt / substeps
        for _ in range(substeps):
            k1 = f(e)
            k2 = f(e + hs / 2 * k1)
            k3 = f(e + hs / 2 * k2)
            k4 = f(e + hs * k3)
            e = e + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


D = np.array([0.03, -0.02])  # m/s, in error coordinates
W = np.array([0.1, 0.02])  # D's velocity in the robot frame, m/s
E0 = (0.15, 0.05)  # keeps the command unsaturated and |e1| > delta for the whole run


def estimate_errors(out: list[tuple[float, float, float, str, bool]], d: np.ndarray) -> np.ndarray:
    return np.array([math.hypot(dh1 - d[0], dh2 - d[1]) for _, dh1, dh2, _, _ in out])


def test_observer_converges_at_rate_L_at_1khz() -> None:
    out = run_virtual_plant(1000.0, 0.2, D, W, E0)
    assert not any(sat for *_, sat in out)
    err = estimate_errors(out, D)
    assert err[0] == pytest.approx(np.hypot(*D))  # d_hat(0) = 0: z(0) = -L e(0)
    ratios = err[1:6] / err[:5]
    np.testing.assert_allclose(ratios, math.exp(-100.0 * 1e-3), rtol=1e-3)
    assert err[-1] < 1e-6  # measured 8e-9 after 0.2 s


def test_observer_at_20hz_bias_is_trapezoid_order_dt2() -> None:
    """At 20 Hz (L dt = 5) the first step already removes all but exp(-5) of the error. What
    is left is the trapezoid rule's error on the integral of h(e(t)) v over the interval: h
    is affine in e and the loop turns e at omega = u2/e1, so the residual is O(dt^2 omega e'').
    It is 5e-6 m/s (1.3e-4 of |d|) after 1 s at 20 Hz and falls ~4x per halving of dt."""
    out20 = run_virtual_plant(20.0, 1.0, D, W, E0)
    assert not any(sat for *_, sat in out20)
    err20 = estimate_errors(out20, D)
    assert err20[1] / err20[0] == pytest.approx(math.exp(-5.0), rel=0.25)
    assert err20[-1] < 1e-3 * np.hypot(*D)
    floor = {hz: estimate_errors(run_virtual_plant(hz, 1.0, D, W, E0), D)[-1] for hz in (40.0, 80.0)}
    assert 3.0 < err20[-1] / floor[40.0] < 6.0
    assert 3.0 < floor[40.0] / floor[80.0] < 6.0


def test_observer_at_20hz_exactly_unbiased_when_the_error_does_not_turn() -> None:
    """With e2 = 0, w2 = 0 and d2 = 0 the command has equal wheel speeds (omega = 0), h(e) v
    is constant over the interval and the trapezoid is exact: the exact discretisation is then
    unbiased to rounding at 20 Hz, and decays by exactly exp(-L dt) each step."""
    d = np.array([0.03, 0.0])
    out = run_virtual_plant(20.0, 1.0, d, np.array([0.1, 0.0]), (0.15, 0.0))
    err = estimate_errors(out, d)
    np.testing.assert_allclose(err[1:4] / err[:3], math.exp(-5.0), rtol=1e-6)
    assert err[-1] < 1e-12


def test_euler_observer_diverges_where_exact_does_not() -> None:
    """At 30 Hz with L = 100, L dt = 3.3: forward Euler's error factor 1 - L dt = -2.33 per step
    diverges; the exact discretisation (factor exp(-3.3) = 0.036) converges."""
    euler = run_virtual_plant(30.0, 2.0, D, W, E0, overrides={"observer": "euler"}, substeps=10)
    err = estimate_errors(euler, D)
    growth = err[2:8] / err[1:7]
    np.testing.assert_allclose(growth, 100.0 / 30.0 - 1.0, rtol=0.05)
    finite = err[np.isfinite(err)]
    assert finite.max() > 1e6 or any(mode == "invalid-input" for *_, mode, _ in euler)

    exact = run_virtual_plant(30.0, 2.0, D, W, E0, substeps=10)
    err = estimate_errors(exact, D)
    assert err[1] / err[0] == pytest.approx(math.exp(-100.0 / 30.0), rel=0.25)
    assert np.isfinite(err).all() and err[2:].max() < 1e-4 and err[-1] < 1e-6  # measured 6e-8


def test_lost_frame_does_not_corrupt_the_estimate() -> None:
    """A NaN pose sends (0, 0) to the wheels; the observer must not then attribute the motion
    of the next interval to the stale command it held before (that gave a 0.107 m/s estimate
    error, 3x |d|, and a 2.6 rad/s command jump at 30 Hz before the fix in dob.py)."""
    out = run_virtual_plant(30.0, 1.0, D, W, E0, substeps=10, drop=frozenset({20}))
    err = estimate_errors(out, D)
    assert out[20][3] == "invalid-input"
    assert err[19] < 1e-5
    assert err[20:].max() < 1e-5


def test_nodob_reports_zero_estimate() -> None:
    out = run_virtual_plant(30.0, 1.0, D, W, E0, name="nodob", substeps=5)
    assert all(dh1 == 0.0 and dh2 == 0.0 for _, dh1, dh2, _, _ in out)


# --- 3./4. closed loop at camera rates -----------------------------------------------------------

_runs: dict[tuple[str, float], dict[str, object]] = {}


def circle_metrics(controller: str, hz: float) -> dict[str, object]:
    """Circle, realistic disturbance, 5 kg, paper gains; 60 s, steady from 30 s. Cached."""
    key = (controller, hz)
    if key not in _runs:
        cfg = ExperimentConfig(
            trajectory="circle",
            controller=controller,
            disturbance="realistic",
            load_kg=5,
            control_hz=hz,
            duration=60.0,
            settle_s=30.0,
        )
        _runs[key] = compute_metrics(simulate(cfg), 30.0, LIMIT)
    return _runs[key]


@pytest.mark.parametrize("hz", [1000.0, 100.0, 50.0, 30.0, 20.0])
def test_dob_tracks_at_all_rates(hz: float) -> None:
    m = circle_metrics("dob", hz)
    assert m["finite"]
    assert m["steady_rms_error_m"] < 5e-3  # measured 0.6-0.7 mm
    assert m["max_cmd_step_rad_s"] <= 0.5  # measured 0.001 (1 kHz) to 0.04 (20 Hz)
    assert m["max_wheel_speed_rad_s"] <= LIMIT * 1.01
    assert m["max_wheel_cmd_rad_s"] <= LIMIT + 1e-9


def test_printed_sign_rule_chatters() -> None:
    """At 30 Hz the printed delta*sign(e1) rule flips the heading loop at each zero crossing of
    e1 (measured steady max step 2.7 rad/s, 20 mm RMS); the default rule stays smooth (0.03)."""
    paper = circle_metrics("dob-paper", 30.0)
    dob = circle_metrics("dob", 30.0)
    assert dob["max_cmd_step_rad_s"] <= 0.5
    assert paper["max_cmd_step_rad_s"] > 5 * dob["max_cmd_step_rad_s"]
    assert paper["max_cmd_step_rad_s"] > 1.0
    assert paper["steady_rms_error_m"] > 5 * dob["steady_rms_error_m"]


# --- 5. robustness of every controller --------------------------------------------------------------

coord = st.floats(-1e3, 1e3, allow_nan=False)
rate = st.floats(-1e2, 1e2, allow_nan=False)
poses = st.builds(Pose, coord, coord, coord)
refs = st.tuples(coord, coord, rate, rate, rate, rate)
steps = st.lists(st.tuples(st.floats(1e-9, 10.0), poses, refs), min_size=1, max_size=5)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@settings(max_examples=150, deadline=None)
@given(t0=st.floats(0.0, 1e3), seq=steps)
def test_any_finite_input_gives_bounded_finite_command(name: str, t0: float, seq: list) -> None:
    ctrl = make_controller(name)
    t = t0
    for dt, pose, ref in seq:
        t += dt
        cmd = ctrl.step(t, pose, RefSample(t, *ref))
        assert math.isfinite(cmd.right) and math.isfinite(cmd.left)
        assert max(abs(cmd.right), abs(cmd.left)) <= LIMIT + 1e-9


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("bad", ["pose", "ref", "t"])
def test_non_finite_input_stops_the_wheels(name: str, bad: str) -> None:
    ctrl = make_controller(name)
    pose, ref = Pose(0.0, 0.0, 0.0), RefSample(0.0, 0.1, 0.05, 0.1, 0.0, 0.0, 0.01)
    ctrl.step(0.0, pose, ref)
    t = 0.1
    if bad == "pose":
        pose = Pose(math.nan, 0.0, 0.0)
    elif bad == "ref":
        ref = ref._replace(vx=math.inf)
    else:
        t = math.nan
    cmd = ctrl.step(t, pose, ref)
    assert (cmd.right, cmd.left) == (0.0, 0.0)
    assert ctrl.status.mode == "invalid-input"


@pytest.mark.parametrize("name", DOB_FAMILY)
def test_repeated_timestamp_holds_the_last_command(name: str) -> None:
    ctrl = make_controller(name)
    ref = RefSample(0.0, 0.2, 0.1, 0.1, 0.02, 0.0, 0.0)
    ctrl.step(0.0, Pose(0.0, 0.0, 0.0), ref)
    last = ctrl.step(0.05, Pose(0.01, 0.0, 0.01), ref._replace(t=0.05))
    again = ctrl.step(0.05, Pose(0.03, -0.02, 0.1), ref._replace(t=0.05, x=0.5))
    assert again == last
    assert ctrl.status.mode == "hold"


# --- 6. make_controller errors -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "overrides", "needle"),
    [
        ("pid-magic", {}, "pid-magic"),
        ("dob", {"gain": 1.0}, "gain"),
        ("kanayama", {"lambda1": 1.0}, "lambda1"),
        ("dob", {"lambda1": "fast"}, "lambda1"),
        ("dob", {"L1": None}, "L1"),
        ("dob", {"delta_mode": "smooth"}, "delta_mode"),
        ("dob", {"observer": "kalman"}, "observer"),
        ("dob", {"lambda2": -1.0}, "lambda2"),
        ("dob", {"L2": 0.0}, "L2"),
        ("dob", {"delta": math.nan}, "delta"),
        ("kanayama", {"ky": -40.0}, "ky"),
        ("pure-pursuit", {"lookahead_s": -1.0}, "lookahead_s"),
    ],
)
def test_make_controller_rejects_bad_config(name: str, overrides: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        make_controller(name, overrides=overrides)


def test_make_controller_accepts_numeric_strings() -> None:
    ctrl = make_controller("dob", overrides={"lambda1": "3", "observer": "euler"})
    p = ctrl.params()
    assert p["lambda1"] == 3.0 and p["observer"] == "euler" and p["name"] == "dob"


def test_pose_latency_delays_the_measured_pose_by_exactly_that_time() -> None:
    # 50 Hz control, 20 ms latency: each step sees the plant as the previous step's truth.
    run = simulate(
        ExperimentConfig(disturbance="realistic", duration=4.0, control_hz=50.0, pose_latency_s=0.02, estimator="none")
    )
    t, x, y, th = (run.col(c) for c in ("t", "x", "y", "theta"))
    tx, ty, tth = (run.col(c) for c in ("x_true", "y_true", "theta_true"))
    assert t[0] == t[1] == 0.0 and np.allclose(np.diff(t[1:]), 0.02)  # stamped at capture: 0, 0, 0.02, ...
    np.testing.assert_array_equal(x[2:], tx[1:-1])
    np.testing.assert_array_equal(y[2:], ty[1:-1])
    np.testing.assert_array_equal(th[2:], tth[1:-1])


def test_a_camera_like_latency_costs_little() -> None:
    # The live stack measures ~13 ms from capture to command and tracks to 0.7 mm at 30 Hz.
    base = dict(disturbance="realistic", duration=70.0, settle_s=50.0, control_hz=30.0)
    without = compute_metrics(simulate(ExperimentConfig(**base)), 50.0, LIMIT)  # type: ignore[arg-type]
    late = compute_metrics(simulate(ExperimentConfig(**base, pose_latency_s=0.013)), 50.0, LIMIT)  # type: ignore[arg-type]
    assert late["steady_rms_error_m"] < 2.0 * without["steady_rms_error_m"] + 0.5e-3


def test_the_timeseries_holds_everything_the_controller_used() -> None:
    # Replaying the logged pose and reference through a fresh controller gives the logged
    # commands, inside the delta band too (its yaw feed-forward needs the reference acceleration).
    run = simulate(ExperimentConfig(disturbance="realistic", duration=20.0, control_hz=30.0))
    ctrl = make_controller("dob")
    cols = ("t", "x", "y", "theta", "x_d", "y_d", "xd_dot", "yd_dot", "xd_ddot", "yd_ddot")
    table = np.column_stack([run.col(c) for c in cols])
    cmds = np.array(
        [ctrl.step(row[0], Pose(*row[1:4]), RefSample(row[0], *row[4:])) for row in table.tolist()], dtype=float
    )
    inside = np.abs(run.col("e1")) <= 0.01
    assert inside.mean() > 0.3  # the band is really exercised
    np.testing.assert_allclose(cmds[:, 0], run.col("omega_r_cmd"), rtol=0, atol=1e-9)
    np.testing.assert_allclose(cmds[:, 1], run.col("omega_l_cmd"), rtol=0, atol=1e-9)


# --- gain bounds (issue 12) --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "overrides", "needle"),
    [
        ("dob", {"lambda1": 1e12}, "controller parameter lambda1 must be within 0.01 .. 100 1/s, got 1000000000000.0"),
        ("dob", {"wheel_speed_limit": 1e6}, "wheel_speed_limit must be within 0.1 .. 50 rad/s"),
        ("dob", {"r": 1e-9}, "controller parameter r must be within 0.01 .. 0.5 m"),
        ("dob", {"L1": True}, "controller parameter L1 must be a number within 0.01 .. 1000 1/s, got True"),
        ("dob", {"delta": [0.1]}, "controller parameter delta must be a number within 0.0001 .. 1 m"),
        ("dob", {"lambda2": "nan"}, "must be within 0.01 .. 100 1/s, got 'nan'"),
        ("dob", {"observer": 3}, "controller parameter observer must be text"),
        ("kanayama", {"ky": 1e5}, "ky must be within 0.01 .. 10000 1/m^2"),
        ("pure-pursuit", {"lookahead_s": 0.0}, "lookahead_s must be within 0.01 .. 10 s"),
    ],
)
def test_gains_outside_their_documented_range_are_refused(name: str, overrides: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        make_controller(name, overrides=overrides)
    assert needle in str(err.value), str(err.value)


def test_every_numeric_gain_has_a_documented_range_and_the_defaults_are_inside() -> None:
    import dataclasses

    from wmr.controllers import GAIN_BOUNDS

    for name, (params_cls, *_rest) in CONTROLLERS.items():
        for f in dataclasses.fields(params_cls):
            if f.type in ("str", str):
                continue
            lo, hi, unit = GAIN_BOUNDS[f.name]
            assert unit and lo <= f.default <= hi, (name, f.name)  # type: ignore[operator]
        make_controller(name, overrides={})
    make_controller("dob", overrides={"lambda1": 100.0, "L1": 0.01})  # the bounds themselves are fine

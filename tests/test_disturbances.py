"""Disturbance profiles: the built-ins, Signal maths, user files, and their effect on a run."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from wmr.config import ExperimentConfig
from wmr.disturbances import (
    BUILTIN_PROFILES,
    DisturbanceProfile,
    PayloadChange,
    Signal,
    Sine,
    Step,
    load_profile,
    profile_from_dict,
)
from wmr.errors import ConfigError
from wmr.model import slip_at
from wmr.sim import simulate

TIMES = (0.0, 0.37, 1.0, math.pi / 2, 3.0, 7.77, 12.5, 31.4, 100.0)
SIGNALS = ("tau_d_right", "tau_d_left", "slip_ratio_right", "slip_ratio_left", "lateral_slip", "lateral_slip_ratio")
R = 0.06  #: wheel radius (Table 1)


# --- built-in profiles --------------------------------------------------------------------


def _section_5_torques_and_longitudinal_slip(p: DisturbanceProfile, t: float) -> None:
    assert p.tau_d_right.value(t) == pytest.approx(1 + math.sin(0.2 * t), abs=1e-12)
    assert p.tau_d_left.value(t) == pytest.approx(1 + math.cos(0.2 * t), abs=1e-12)
    assert p.slip_ratio_right.value(t) == pytest.approx(0.2 * math.sin(t), abs=1e-12)
    assert p.slip_ratio_left.value(t) == pytest.approx(0.2 * math.cos(t), abs=1e-12)
    # and their analytic derivatives
    assert p.tau_d_right.rate(t) == pytest.approx(0.2 * math.cos(0.2 * t), abs=1e-12)
    assert p.tau_d_left.rate(t) == pytest.approx(-0.2 * math.sin(0.2 * t), abs=1e-12)
    assert p.slip_ratio_left.rate(t) == pytest.approx(-0.2 * math.sin(t), abs=1e-12)
    assert p.payload_changes == ()
    assert p.payload_add_at(t) == 0.0


WHEELS = [(0.0, 0.0), (1.6667, 1.6667), (2.7, 0.6), (-3.0, 5.5), (10.0, -10.0)]


@pytest.mark.parametrize("t", TIMES)
def test_paper_profile_is_section_5_with_slips_as_factors(t: float) -> None:
    p = BUILTIN_PROFILES["paper"]
    _section_5_torques_and_longitudinal_slip(p, t)
    assert p.lateral_slip.is_zero
    assert p.lateral_slip_ratio.value(t) == pytest.approx(0.2 * math.sin(t), abs=1e-12)
    assert p.lateral_slip_ratio.rate(t) == pytest.approx(0.2 * math.cos(t), abs=1e-12)
    for w_r, w_l in WHEELS:  # eta_dot = 0.2 sin t times the forward rim speed r (phi_R + phi_L)/2
        slip = slip_at(p, t, w_r, w_l, R)
        assert slip.eta_dot == pytest.approx(0.2 * math.sin(t) * R * (w_r + w_l) / 2, abs=1e-12)
        assert slip.gd_r == pytest.approx(0.2 * R * w_r * math.sin(t), abs=1e-12)
        assert slip.gd_l == pytest.approx(0.2 * R * w_l * math.cos(t), abs=1e-12)
    assert slip_at(p, t, 0.0, 0.0, R).eta_dot == 0.0  # a robot at rest does not slide


@pytest.mark.parametrize("t", TIMES)
def test_paper_literal_takes_eta_dot_in_metres_per_second(t: float) -> None:
    p = BUILTIN_PROFILES["paper-literal"]
    _section_5_torques_and_longitudinal_slip(p, t)
    assert p.lateral_slip_ratio.is_zero
    assert p.lateral_slip.value(t) == pytest.approx(0.2 * math.sin(t), abs=1e-12)
    assert p.lateral_slip.rate(t) == pytest.approx(0.2 * math.cos(t), abs=1e-12)
    for w_r, w_l in WHEELS:  # whatever the wheels do, even at rest
        assert slip_at(p, t, w_r, w_l, R).eta_dot == pytest.approx(0.2 * math.sin(t), abs=1e-12)


@pytest.mark.parametrize("t", TIMES)
def test_realistic_is_the_paper_reading_at_the_circles_speed(t: float) -> None:
    paper, real = BUILTIN_PROFILES["paper"], BUILTIN_PROFILES["realistic"]
    for name in SIGNALS[:4]:
        assert getattr(real, name) == getattr(paper, name), name
    assert real.lateral_slip.value(t) == pytest.approx(0.02 * math.sin(t), abs=1e-12)
    assert real.lateral_slip.rate(t) == pytest.approx(0.02 * math.cos(t), abs=1e-12)
    assert real.lateral_slip_ratio.is_zero and real.payload_changes == ()
    # D moves at 0.1 m/s on the circle (eq 24): both wheels at 0.1 / r.
    w = 0.1 / R
    assert slip_at(real, t, w, w, R).eta_dot == pytest.approx(slip_at(paper, t, w, w, R).eta_dot, abs=1e-12)


def test_paper_slides_the_simulated_robot_by_a_fraction_of_its_speed() -> None:
    """In a run, M's lateral velocity in the body frame is 0.2 sin t times r (w_R + w_L)/2."""
    run = simulate(ExperimentConfig(trajectory="eight", disturbance="paper", duration=20.0, settle_s=0.0))
    t, x, y, th = run.col("t"), run.col("x_true"), run.col("y_true"), run.col("theta_true")
    w_r, w_l = run.col("omega_r"), run.col("omega_l")
    # Central differences over two control steps (20 ms) against the mid-sample values.
    dt = t[2:] - t[:-2]
    lateral = (-np.sin(th[1:-1]) * (x[2:] - x[:-2]) + np.cos(th[1:-1]) * (y[2:] - y[:-2])) / dt
    want = 0.2 * np.sin(t[1:-1]) * R * (w_r[1:-1] + w_l[1:-1]) / 2
    assert np.max(np.abs(want)) > 0.03  # the eight's speed reaches 0.22 m/s
    np.testing.assert_allclose(lateral[50:], want[50:], atol=2e-4)


def test_none_is_all_zero() -> None:
    p = BUILTIN_PROFILES["none"]
    for name in SIGNALS:
        s: Signal = getattr(p, name)
        assert s.is_zero, name
        assert all(s.value(t) == 0.0 and s.rate(t) == 0.0 for t in TIMES)
    assert p.payload_changes == ()
    grid = p.grid(0.0, 0.001, 50)
    assert all(all(v == 0.0 for v in column) for column in grid)


def test_load_step_changes_the_payload() -> None:
    p = BUILTIN_PROFILES["load-step"]
    assert p.payload_changes
    first = min(ch.t for ch in p.payload_changes)
    assert p.payload_add_at(0.0) == 0.0
    assert p.payload_add_at(first - 1e-6) == 0.0
    assert p.payload_add_at(first) > 0.0
    assert p.payload_add_at(first + 100.0) > 0.0
    real = BUILTIN_PROFILES["realistic"]
    assert all(getattr(p, name) == getattr(real, name) for name in SIGNALS)


def test_builtin_names_match_their_keys() -> None:
    assert {"none", "paper", "paper-literal", "realistic", "load-step"} <= set(BUILTIN_PROFILES)
    for key, p in BUILTIN_PROFILES.items():
        assert p.name == key
        assert p.description
        assert load_profile(key) is p


# --- Signal maths -------------------------------------------------------------------------

MIXED = Signal(
    0.5,
    (Sine(1.5, 0.3, 0.2), Sine(-0.25, 2.0), Sine(0.1, 7.0, -1.0)),
    (Step(5.0, 2.0), Step(8.0, -0.5)),
)


@pytest.mark.parametrize("t", [0.0, 0.5, 2.0, 4.9, 6.3, 7.5, 11.0, 40.0])
def test_rate_is_the_derivative_of_value(t: float) -> None:
    h = 1e-5  # all the times are at least 0.1 s from a step
    numeric = (MIXED.value(t + h) - MIXED.value(t - h)) / (2 * h)
    assert MIXED.rate(t) == pytest.approx(numeric, rel=1e-6, abs=1e-8)


def test_steps_add_from_their_time_on() -> None:
    assert MIXED.value(5.0) - MIXED.value(5.0 - 1e-12) == pytest.approx(2.0, abs=1e-9)
    assert MIXED.value(8.0) - MIXED.value(8.0 - 1e-12) == pytest.approx(-0.5, abs=1e-9)
    assert Signal(1.0, (), (Step(2.0, 3.0),)).value(10.0) == 4.0


def test_vectorised_values_and_rates_match_pointwise() -> None:
    ts = np.concatenate([np.linspace(-3.0, 30.0, 331), [5.0, 8.0]])  # includes the exact step times
    np.testing.assert_allclose(MIXED.values(ts), [MIXED.value(float(t)) for t in ts], rtol=0, atol=1e-12)
    np.testing.assert_allclose(MIXED.rates(ts), [MIXED.rate(float(t)) for t in ts], rtol=0, atol=1e-12)
    assert Signal().values(ts).shape == ts.shape


@pytest.mark.parametrize("name", ["paper", "paper-literal", "realistic", "load-step"])
def test_grid_matches_pointwise_values(name: str) -> None:
    p = BUILTIN_PROFILES[name]
    t0, dt, n = 1.25, 0.001, 400
    g = p.grid(t0, dt, n)
    assert all(len(column) == n for column in g)
    for i in (0, 1, 17, 250, n - 1):
        t = t0 + i * dt
        assert g.k_r[i] == pytest.approx(p.slip_ratio_right.value(t), abs=1e-12)
        assert g.k_l[i] == pytest.approx(p.slip_ratio_left.value(t), abs=1e-12)
        assert g.kd_r[i] == pytest.approx(p.slip_ratio_right.rate(t), abs=1e-12)
        assert g.kd_l[i] == pytest.approx(p.slip_ratio_left.rate(t), abs=1e-12)
        assert g.eta[i] == pytest.approx(p.lateral_slip.value(t), abs=1e-12)
        assert g.eta_d[i] == pytest.approx(p.lateral_slip.rate(t), abs=1e-12)
        assert g.td_r[i] == pytest.approx(p.tau_d_right.value(t), abs=1e-12)
        assert g.td_l[i] == pytest.approx(p.tau_d_left.value(t), abs=1e-12)
        assert g.k_eta[i] == pytest.approx(p.lateral_slip_ratio.value(t), abs=1e-12)
        assert g.kd_eta[i] == pytest.approx(p.lateral_slip_ratio.rate(t), abs=1e-12)


# --- user profiles from files -------------------------------------------------------------

USER_TOML = """\
name = "bumpy"
description = "a rough floor and a parcel dropped on at 3 s"
tau_d_left = 0.5
payload_changes = [{ t = 3.0, add_kg = 2.5 }, { t = 1.0, add_kg = 1.0 }]

[tau_d_right]
offset = 0.25
sines = [{ amplitude = 0.1, omega = 4.0, phase = 0.5 }, { amplitude = 0.05, omega = 9.0 }]
steps = [{ t = 2.0, value = 0.3 }]

[lateral_slip]
sines = [{ amplitude = 0.01, omega = 1.5 }]
"""

USER_EXPECTED = DisturbanceProfile(
    name="bumpy",
    description="a rough floor and a parcel dropped on at 3 s",
    tau_d_right=Signal(0.25, (Sine(0.1, 4.0, 0.5), Sine(0.05, 9.0, 0.0)), (Step(2.0, 0.3),)),
    tau_d_left=Signal(0.5),
    lateral_slip=Signal(0.0, (Sine(0.01, 1.5, 0.0),)),
    payload_changes=(PayloadChange(3.0, 2.5), PayloadChange(1.0, 1.0)),
)


def test_user_profile_from_toml(tmp_path: Path) -> None:
    path = tmp_path / "bumpy.toml"
    path.write_text(USER_TOML)
    p = load_profile(str(path))
    assert p == USER_EXPECTED
    assert p.tau_d_right.value(2.5) == pytest.approx(0.25 + 0.1 * math.sin(10.5) + 0.05 * math.sin(22.5) + 0.3)
    assert p.slip_ratio_left.is_zero
    assert [p.payload_add_at(t) for t in (0.0, 1.0, 2.9, 3.0, 50.0)] == [0.0, 1.0, 1.0, 2.5, 2.5]
    assert profile_from_dict(p.to_dict()) == p


def test_user_profile_from_json_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "bumpy.json"
    path.write_text(json.dumps(USER_EXPECTED.to_dict(), indent=2))
    p = load_profile(str(path))
    assert p == USER_EXPECTED
    assert profile_from_dict(p.to_dict()) == p


def test_name_defaults_to_the_file_stem(tmp_path: Path) -> None:
    path = tmp_path / "gusty.json"
    path.write_text('{"tau_d_left": {"offset": 0.1}}')
    p = load_profile(str(path))
    assert p.name == "gusty"
    assert p.tau_d_left == Signal(0.1)


@pytest.mark.parametrize("name", sorted(BUILTIN_PROFILES))
def test_builtins_round_trip(name: str) -> None:
    p = BUILTIN_PROFILES[name]
    data = json.loads(json.dumps(p.to_dict()))
    assert profile_from_dict(data) == p
    assert {f.name for f in fields(DisturbanceProfile)} == set(data)


BAD_FILES = [
    # id, file name, text (None: do not create), words the message must contain
    ("unknown-key", "a.toml", "tau_d_rihgt = 1.0\n", ["tau_d_rihgt"]),
    ("unknown-signal-key", "a.toml", "[tau_d_left]\nofset = 1.0\n", ["tau_d_left", "ofset"]),
    ("nan-toml", "a.toml", "[slip_ratio_left]\noffset = nan\n", ["slip_ratio_left", "offset", "finite"]),
    ("nan-json", "a.json", '{"lateral_slip": {"sines": [{"amplitude": NaN, "omega": 1}]}}', ["amplitude", "finite"]),
    ("sine-without-omega", "a.toml", "[tau_d_right]\nsines = [{ amplitude = 1.0 }]\n", ["tau_d_right", "omega"]),
    ("payload-without-add-kg", "a.json", '{"payload_changes": [{"t": 1.0}]}', ["payload_changes[0]", "add_kg"]),
    ("payload-not-a-list", "a.toml", "payload_changes = 5\n", ["payload_changes"]),
    ("payload-before-start", "a.json", '{"payload_changes": [{"t": -1, "add_kg": 2}]}', ["payload_changes[0].t"]),
    ("bad-toml", "a.toml", "tau_d_right = \n", []),
    ("bad-json", "a.json", '{"tau_d_right": }', []),
    ("wrong-suffix", "a.yaml", "tau_d_right: 1\n", [".toml"]),
    ("missing-file", "nothere.toml", None, []),
]


@pytest.mark.parametrize(("filename", "text", "needles"), [c[1:] for c in BAD_FILES], ids=[c[0] for c in BAD_FILES])
def test_bad_profile_files_raise_config_error(
    tmp_path: Path, filename: str, text: str | None, needles: list[str]
) -> None:
    path = tmp_path / filename
    if text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_profile(str(path))
    message = str(info.value)
    assert str(path) in message  # names the file ...
    for needle in needles:  # ... and the key
        assert needle in message, (needle, message)
    assert "\n" not in message


# --- payload changes reach the simulation -------------------------------------------------


def test_payload_change_changes_the_run(tmp_path: Path) -> None:
    path = tmp_path / "parcel.toml"
    path.write_text("payload_changes = [{ t = 2.0, add_kg = 20.0 }]\n")
    base = {"duration": 4.0, "settle_s": 0.0, "load_kg": 1.0}
    loaded = simulate(ExperimentConfig(disturbance=str(path), **base))
    plain = simulate(ExperimentConfig(disturbance="none", **base))
    assert loaded.finite and plain.finite
    assert np.isfinite(loaded.data).all()

    t, payload = loaded.col("t"), loaded.col("payload_kg")
    assert len(t) == 400
    before, after = t < 2.0 - 1e-9, t > 2.0 + 1e-9
    assert np.all(payload[before] == 1.0)
    assert np.all(payload[after] == 21.0)
    assert payload[np.argmin(np.abs(t - 2.0))] == 21.0  # from t = 2 s on
    assert np.all(plain.col("payload_kg") == 1.0)

    # Identical until the parcel lands, different afterwards.
    for name in ("x_true", "y_true", "theta_true", "omega_r", "omega_l", "u_r", "u_l"):
        np.testing.assert_array_equal(loaded.col(name)[before], plain.col(name)[before], err_msg=name)
    assert np.max(np.abs(loaded.col("u_r")[after] - plain.col("u_r")[after])) > 1e-3
    assert np.max(np.abs(loaded.col("e_norm")[after] - plain.col("e_norm")[after])) > 1e-7


# --- bounds of a profile given as data (issue 12) ------------------------------------------------


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"tau_d_right": 1e300}, "tau_d_right must be within -20 .. 20 N m"),
        ({"tau_d_right": True}, "tau_d_right must be a number"),
        ({"slip_ratio_left": {"offset": 0.3, "sines": [{"amplitude": 0.3, "omega": 1.0}]}},
         "slip_ratio_left: its peak (abs(offset) + sum of abs(amplitude) and abs(step value)) is 0.6, "
         "above the limit of 0.5"),
        ({"lateral_slip": {"sines": [{"amplitude": 0.1, "omega": 100.0}]}},
         "lateral_slip: its peak rate (sum of abs(amplitude * omega)) is 10, above the limit of 5 m/s/s"),
        ({"tau_d_left": {"sines": [{"amplitude": 1.0, "omega": 1e10}]}}, "omega must be within -500 .. 500 rad/s"),
        ({"tau_d_left": {"steps": [{"t": 1e9, "value": 1.0}]}}, "steps[0].t must be within -86400 .. 86400 s"),
        ({"tau_d_left": {"sines": [{"amplitude": 0.0, "omega": 1.0}] * 65}}, "more than the limit of 64"),
        ({"payload_changes": [{"t": 1.0, "add_kg": 60.0}]}, "add_kg must be within -50 .. 50 kg"),
        ({"payload_changes": [{"t": -1.0, "add_kg": 1.0}]}, "payload_changes[0].t must be within 0 .. 86400 s"),
        ({"name": "x" * 300}, "name must be text of at most 256 characters"),
    ],
)  # fmt: skip
def test_profiles_as_data_are_bounded(data: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        profile_from_dict(data)
    assert needle in str(err.value), str(err.value)


def test_the_builtin_profiles_are_within_the_bounds() -> None:
    for profile in BUILTIN_PROFILES.values():
        assert profile_from_dict(profile.to_dict()) == profile

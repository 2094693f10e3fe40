"""The tuning a live stack runs with: the part of a `wmr tune` file the controller and the
dashboard take, the shipped default, and clear errors for files that are not one."""

from __future__ import annotations

from pathlib import Path

import pytest

from dashboard.widgets import gain_fields
from wmr.controllers import make_controller
from wmr.errors import ConfigError
from wmr.params import RobotParams
from wmr.tune import LIVE_KEYS, LIVE_TUNING, Tuning, load_tuning


def test_the_shipped_tuning_loads_and_tunes_dob_and_the_estimator() -> None:
    t = load_tuning(LIVE_TUNING)
    assert t.controller == "dob" and t.estimator == "ekf"
    assert {"lambda1", "L1", "delta"} <= set(t.controller_params)
    assert {"pose_sigma_m", "smooth_s"} <= set(t.estimator_params)
    law = make_controller("dob", RobotParams(), t.gains_for("dob", {}))
    assert law.params()["L1"] == t.controller_params["L1"]


def test_gains_sit_under_a_requests_own_and_only_for_their_law() -> None:
    t = Tuning("dob", {"lambda1": 6.0, "L1": 9.0})
    assert t.gains_for("dob", {"L1": 3.0}) == {"lambda1": 6.0, "L1": 3.0}
    assert t.gains_for("kanayama", {"kx": 1.0}) == {"kx": 1.0}
    assert Tuning().gains_for("dob", {}) == {}
    assert load_tuning(None) == Tuning()


def test_the_dashboard_shows_the_tuned_gains() -> None:
    t = Tuning("dob", {"lambda1": 6.5, "L2": 9.5})
    fields = gain_fields("dob", t)
    assert fields["lambda1"] == 6.5 and fields["L2"] == 9.5
    assert fields["lambda2"] == gain_fields("dob")["lambda2"]  # the rest: the law's defaults
    assert gain_fields("kanayama", t) == gain_fields("kanayama")


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ('controller = "dob"\ncamera_hz = 30\n', ["camera_hz", "describe a simulation", *LIVE_KEYS]),
        ('controller = "dob"\n[controller_params]\nlambda1 = -1\n', ["lambda1"]),
        ('controller = "nope"\n', ["nope"]),
        ("[controller_params]\nL1 = 3\n", ["without the controller"]),
        ('estimator = "ukf"\n', ["ukf", "ekf, none"]),
        ('estimator = "ekf"\n[estimator_params]\nsmoothness = 1\n', ["smoothness"]),
        ("controller = [", ["not valid TOML"]),
        ("bogus = 1\n", ["bogus"]),
    ],
)
def test_a_bad_tuning_names_the_problem(tmp_path: Path, text: str, needles: list[str]) -> None:
    path = tmp_path / "t.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_tuning(path)
    assert str(path) in str(exc.value)
    for needle in needles:
        assert needle in str(exc.value), (needle, str(exc.value))
    with pytest.raises(ConfigError, match="cannot read"):
        load_tuning(tmp_path / "missing.toml")

"""The one settings loader: file, then environment, then flags, with the same rules for every service."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from services.common.settings import Setting, Settings, load_file, positive
from wmr.errors import ConfigError
from wmr.params import RobotParams

SETTINGS = Settings(
    "demo",
    [
        Setting("timeout_s", float, "a time, s", aliases=("timeout",), check=positive),
        Setting("count", int, "a count"),
        Setting("serial", bool, "a switch"),
        Setting("state_file", Path, "a file", empty=None),
        Setting("estimator", str, "a choice", choices=("ekf", "none")),
        Setting("wheel_radius", float, "a field of another name", field="r"),
        Setting("robot", RobotParams, "a table"),
    ],
)


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    SETTINGS.add_to(p)
    return p.parse_args(argv)


def test_later_sources_win_file_then_env_then_flags() -> None:
    file = {"timeout_s": 1.0, "count": 3, "serial": True}
    env = {"WMR_DEMO_TIMEOUT_S": "2.5", "WMR_DEMO_COUNT": "4"}
    v = SETTINGS.values(parse("--timeout-s", "0.5"), file, env)
    assert v == {"timeout_s": 0.5, "count": 4, "serial": True}


def test_a_section_table_or_the_top_level_and_dashes_or_underscores() -> None:
    assert SETTINGS.values(None, {"demo": {"state-file": "x.json"}, "other": 1}, {}) == {"state_file": Path("x.json")}
    assert SETTINGS.values(None, {"wheel_radius": 0.05}, {}) == {"r": 0.05}


def test_unknown_keys_name_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown key\(s\) 'timout_s'; known: timeout_s, count"):
        SETTINGS.values(None, {"timout_s": 1}, {})


def test_an_empty_environment_variable_is_not_set() -> None:
    assert SETTINGS.values(None, {"count": 2}, {"WMR_DEMO_COUNT": "", "WMR_DEMO_SERIAL": "  "}) == {"count": 2}


def test_booleans_switch_both_ways() -> None:
    assert SETTINGS.values(parse("--no-serial"), {"serial": True}, {})["serial"] is False
    assert SETTINGS.values(parse("--serial"), {}, {"WMR_DEMO_SERIAL": "off"})["serial"] is True
    for text, want in (("yes", True), ("0", False), ("ON", True), ("false", False)):
        assert SETTINGS.values(None, {}, {"WMR_DEMO_SERIAL": text})["serial"] is want
    with pytest.raises(ConfigError, match=r"serial \(env WMR_DEMO_SERIAL\) must be true or false, got 'maybe'"):
        SETTINGS.values(None, {}, {"WMR_DEMO_SERIAL": "maybe"})


def test_numbers_refuse_booleans_and_integers_refuse_fractions() -> None:
    with pytest.raises(ConfigError, match=r"timeout_s \(config file\) must be a number, got True"):
        SETTINGS.values(None, {"timeout_s": True}, {})
    with pytest.raises(ConfigError, match=r"count \(flag --count\) must be a whole number, got '2.5'"):
        SETTINGS.values(parse("--count", "2.5"), {}, {})
    with pytest.raises(ConfigError, match=r"count \(config file\) must be a whole number, got 2.5"):
        SETTINGS.values(None, {"count": 2.5}, {})
    assert SETTINGS.values(None, {"count": 3.0}, {}) == {"count": 3}


def test_checks_choices_and_empty_values_name_where_the_value_came_from() -> None:
    with pytest.raises(ConfigError, match=r"timeout_s \(env WMR_DEMO_TIMEOUT_S\) must be > 0, got -1.0"):
        SETTINGS.values(None, {}, {"WMR_DEMO_TIMEOUT_S": "-1"})
    with pytest.raises(ConfigError, match=r"estimator \(config file\) must be one of ekf, none, got 'kf'"):
        SETTINGS.values(None, {"estimator": "kf"}, {})
    assert SETTINGS.values(parse("--state-file", ""), {"state_file": "a.json"}, {}) == {"state_file": None}


def test_old_spellings_work_as_keys_and_flags_but_not_in_help() -> None:
    assert SETTINGS.values(parse("--timeout", "3"), {}, {}) == {"timeout_s": 3.0}
    assert SETTINGS.values(None, {}, {"WMR_DEMO_TIMEOUT": "2"}) == {"timeout_s": 2.0}
    assert SETTINGS.values(None, {}, {"WMR_DEMO_TIMEOUT": "2", "WMR_DEMO_TIMEOUT_S": "5"}) == {"timeout_s": 5.0}
    assert SETTINGS.values(None, {"timeout": 3, "timeout_s": 4}, {}) == {"timeout_s": 4.0}
    p = argparse.ArgumentParser()
    SETTINGS.add_to(p)
    text = p.format_help()
    assert "--timeout-s" in text and "--timeout " not in text and "[WMR_DEMO_TIMEOUT_S]" in text


def test_tables_of_numbers_become_their_dataclass() -> None:
    v = SETTINGS.values(None, {"robot": {"r": 0.05}}, {})
    assert v["robot"] == RobotParams(r=0.05)
    with pytest.raises(ConfigError, match=r"\[robot\] has unknown keys \['radius'\]"):
        SETTINGS.values(None, {"robot": {"radius": 0.05}}, {})
    with pytest.raises(ConfigError, match=r"robot.r must be a number"):
        SETTINGS.values(None, {"robot": {"r": "big"}}, {})


def test_the_file_comes_from_config_or_its_environment_variable(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text("[demo]\ncount = 7\n")
    assert SETTINGS.resolve(parse("--config", str(f)), env={}) == {"count": 7}
    assert SETTINGS.resolve(parse(), env={"WMR_DEMO_CONFIG": str(f)}) == {"count": 7}
    with pytest.raises(ConfigError, match=r"config file .*nope.toml: no such file"):
        SETTINGS.resolve(parse("--config", str(tmp_path / "nope.toml")), env={})
    f.write_text("count = = 1\n")
    with pytest.raises(ConfigError, match=r"config file .*s.toml: "):
        load_file(f)


def test_a_setting_listed_twice_is_a_programming_error() -> None:

    with pytest.raises(ValueError, match="listed twice"):
        Settings("x", [Setting("a", int, "a"), Setting("b", int, "b", aliases=("a",))])

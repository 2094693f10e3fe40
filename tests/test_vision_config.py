"""The settings of wmr vision and wmr camera-sim: file, then environment, then flags; old flag
spellings parse to the same value and stay out of --help."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.vision import camera_sim, service
from services.vision.config import CameraSimConfig, VisionConfig, camera_sim_config, vision_config
from wmr.errors import ConfigError


def vision(argv: list[str], env: dict[str, str] | None = None) -> VisionConfig:
    return vision_config(service.build_parser().parse_args(argv), env=env or {})


def cam(argv: list[str], env: dict[str, str] | None = None) -> CameraSimConfig:
    return camera_sim_config(camera_sim.build_parser().parse_args(argv), env=env or {})


def test_the_defaults_are_the_trackers_and_the_renderers() -> None:
    from wmr.vision.render import SceneConfig
    from wmr.vision.tracker import TrackerConfig

    assert vision([]).tracker == TrackerConfig()
    c = cam([])
    assert c.scene == SceneConfig() and (c.width_px, c.height_px, c.rate_hz, c.calibration) == (1280, 720, 30.0, "sim")


@pytest.mark.parametrize(
    ("old", "new", "field", "value"),
    [
        ("--marker-size", "--marker-size-m", "marker_size_m", 0.15),
        ("--marker-height", "--marker-height-m", "marker_height_m", 0.2),
        ("--yaw-offset", "--yaw-offset-rad", "yaw_offset_rad", 0.5),
        ("--max-speed", "--max-speed-m-s", "max_speed_m_s", 2.0),
        ("--fps", "--folder-rate-hz", "folder_rate_hz", 15.0),
        ("--latency", "--latency-s", "latency_s", 0.05),
        ("--output", "--out", "out", "p.csv"),
    ],
)
def test_vision_old_spellings_are_hidden_aliases(old: str, new: str, field: str, value: object) -> None:
    assert getattr(vision([old, str(value)]), field) == value == getattr(vision([new, str(value)]), field)
    text = service.build_parser().format_help()
    assert new in text and f"{old} " not in text and f"{old}\n" not in text


@pytest.mark.parametrize(
    ("old", "new", "field", "value"),
    [
        ("--rate", "--rate-hz", "rate_hz", 10.0),
        ("--width", "--width-px", "width_px", 640),
        ("--height", "--height-px", "height_px", 360),
        ("--exposure", "--exposure-s", "exposure_s", 0.01),
        ("--blur", "--blur-px", "blur_px", 1.5),
        ("--marker-size", "--marker-size-m", "marker_size_m", 0.15),
    ],
)
def test_camera_sim_old_spellings_are_hidden_aliases(old: str, new: str, field: str, value: object) -> None:
    assert getattr(cam([old, str(value)]), field) == value == getattr(cam([new, str(value)]), field)
    text = camera_sim.build_parser().format_help()
    assert new in text and f"{old} " not in text and f"{old}\n" not in text


def test_booleans_switch_both_ways() -> None:
    assert vision([]).roi and not vision(["--no-roi"]).roi and vision(["--no-roi", "--roi"]).roi
    assert vision(["--publish"]).publish and not vision(["--publish", "--no-publish"]).publish
    assert not vision([], env={"WMR_VISION_ROI": "off"}).roi
    assert vision(["--roi"], env={"WMR_VISION_ROI": "off"}).roi  # the flag wins


def test_file_then_env_then_flags(tmp_path: Path) -> None:
    f = tmp_path / "vision.toml"
    f.write_text('[vision]\nmarker_id = 3\nmarker-size = 0.2\nlatency_s = 0.01\nsource = "run.mp4"\n')
    env = {"WMR_VISION_LATENCY_S": "0.02", "WMR_VISION_MARKER_ID": ""}  # empty: not set
    c = vision(["--config", str(f), "--source", "0"], env)
    assert (c.marker_id, c.marker_size_m, c.latency_s, c.source) == (3, 0.2, 0.02, "0")
    c = vision([], {"WMR_VISION_CONFIG": str(f)})
    assert c.source == "run.mp4"
    g = tmp_path / "camera-sim.toml"
    g.write_text("[camera_sim]\nrate_hz = 10\nwidth = 640\n")
    c = cam(["--config", str(g)], {"WMR_CAMERA_SIM_HEIGHT_PX": "360"})
    assert (c.rate_hz, c.width_px, c.height_px) == (10.0, 640, 360)


def test_bad_settings_are_config_errors_naming_the_setting(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"latency_s \(flag --latency-s\) must be >= 0"):
        vision(["--latency", "-1"])
    with pytest.raises(ConfigError, match=r"marker_id \(env WMR_VISION_MARKER_ID\) must be a whole number"):
        vision([], {"WMR_VISION_MARKER_ID": "1.5"})
    with pytest.raises(ConfigError, match="unknown key"):
        f = tmp_path / "v.toml"
        f.write_text("[vision]\nmarker_size_mm = 100\n")
        vision(["--config", str(f)])
    with pytest.raises(ConfigError, match="must be shorter than the frame period"):
        cam(["--rate-hz", "50", "--exposure-s", "0.05"])
    with pytest.raises(ConfigError, match=r"rate_hz \(flag --rate-hz\) must be > 0"):
        cam(["--rate", "0"])

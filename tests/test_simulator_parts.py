"""The simulator's parts without zenoh: the camera model, the command failsafe and the plant
on the wall clock (services/simulator/{camera,failsafe,plant}.py)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from services.simulator.camera import NEVER, CameraModel
from services.simulator.config import SimulatorConfig
from services.simulator.failsafe import CommandFailsafe
from services.simulator.plant import WallClockPlant
from wmr.errors import ConfigError
from wmr.messages import PoseMsg
from wmr.model import initial_state
from wmr.params import RobotParams
from wmr.types import Pose


def test_camera_frames_at_its_rate_released_after_the_latency() -> None:
    out: list[PoseMsg] = []
    cam = CameraModel(SimulatorConfig(pose_hz=50.0, pose_latency_s=0.1), out.append)
    cam.restart()
    assert cam.next_step == 0
    s = initial_state(Pose(1.0, 2.0, 3.0))
    cam.capture(s, stamp=100.0, captured_at=10.0)
    assert cam.next_step == 20  # 1000 Hz physics / 50 Hz frames
    cam.release(10.05)
    assert out == []  # still within the latency
    cam.release(10.1)
    assert [(p.stamp, p.seq, p.x, p.y, p.source) for p in out] == [(100.0, 1, 1.0, 2.0, "sim-camera")]
    assert -math.pi <= out[0].theta < math.pi
    cam2 = CameraModel(SimulatorConfig(pose_hz=0.0), out.append)
    cam2.restart()
    assert cam2.next_step == NEVER


def test_failsafe_clamps_times_out_and_zeroes_on_a_lost_controller() -> None:
    lim = RobotParams().wheel_speed_limit
    fs = CommandFailsafe(lim, 0.25)
    fs.command(2 * lim, -3.0, "", now=1.0)
    assert (fs.sp_r, fs.sp_l, fs.source) == (lim, -3.0, "command")
    fs.check(1.2)
    assert fs.source == "command"
    fs.check(1.3)
    assert (fs.sp_r, fs.sp_l, fs.source) == (0.0, 0.0, "timeout")
    fs.command(1.0, 1.0, "estop", now=2.0)
    assert fs.source == "estop"
    fs.controller_lost()
    assert (fs.sp_r, fs.source) == (0.0, "timeout")
    fs.zero("none")
    fs.controller_lost()
    assert fs.source == "none"  # nothing to zero: it stays as it was


def test_plant_follows_the_set_points_and_skips_ahead_after_a_stall() -> None:
    plant = WallClockPlant(SimulatorConfig())
    plant.restart(Pose(0.0, 0.0, 0.0))
    plant.advance(500, 5.0, 5.0)
    assert plant.step == 500 and plant.t_sim == 0.5
    assert plant.state.w_r > 1.0 and plant.state.x > 0.0  # driving forward
    target = plant.target(plant.origin + 5.0)  # 4.5 s behind: skipped, not simulated
    assert target == plant.step and plant.skipped_s > 4.0
    plant.set_payload(3.0)
    assert plant.total_payload == 3.0


def test_a_prebuilt_firmware_is_used_where_the_toolchain_is_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """$WMR_SIMAVR_PREBUILT (the image's simavr variant) names the harness and the .elf; a folder
    without them is an error that names the variable and the missing file."""
    from services.simulator import simavr

    monkeypatch.setenv(simavr.PREBUILT_ENV, str(tmp_path))
    with pytest.raises(ConfigError, match=r"WMR_SIMAVR_PREBUILT=.*: no wmr_sim there"):
        simavr.prebuilt()
    for f in ("wmr_sim", "wmr_dob_fw.elf"):
        (tmp_path / f).write_bytes(b"")
    assert simavr.prebuilt() == (tmp_path / "wmr_sim", tmp_path / "wmr_dob_fw.elf")
    assert simavr.missing_tools() == ""
    assert simavr.build.__wrapped__() == simavr.prebuilt()  # nothing built
    monkeypatch.delenv(simavr.PREBUILT_ENV)
    assert simavr.prebuilt() is None

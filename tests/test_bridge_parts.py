"""The motor bridge's parts without zenoh or a serial port: the command path and the link's
health (services/motor_bridge/{commands,link_health,config}.py)."""

from __future__ import annotations

import asyncio
import dataclasses
import math

import pytest

from services.motor_bridge.commands import CommandPath
from services.motor_bridge.config import SETTINGS, BridgeConfig, config_from
from services.motor_bridge.link_health import LinkHealth
from wmr import protocol as p
from wmr.errors import ConfigError
from wmr.params import RobotParams


async def test_command_path_clamps_bounds_the_rate_and_latches_the_estop() -> None:
    sent: list[p.Msg] = []
    lim = RobotParams().wheel_speed_limit
    cmd = CommandPath(sent.append, asyncio.get_running_loop(), lim, 0.3, max_command_hz=20.0)
    cmd.command(2 * lim, 1.0, "")
    assert sent == [p.SetSpeed(lim, 1.0)] and cmd.clamped == 1
    cmd.command(2.0, 2.0, "")  # within the period: held
    cmd.command(3.0, 3.0, "")  # replaces the held one
    assert len(sent) == 1 and cmd.coalesced == 1
    await asyncio.sleep(0.08)
    assert sent[-1] == p.SetSpeed(3.0, 3.0) and len(sent) == 2
    cmd.command(1.0, 1.0, "estop")  # ESTOP at once, never held
    assert isinstance(sent[2], p.Estop) and cmd.source == "estop"
    await asyncio.sleep(0.08)
    assert sent[-1] == p.SetSpeed(0.0, 0.0)
    cmd.command(1.0, 1.0, "")
    await asyncio.sleep(0.08)
    assert [type(m) for m in sent[-2:]] == [p.Clear, p.SetSpeed] and not cmd.estop
    cmd.controller_seen(False)
    assert cmd.source == "timeout"
    cmd.cancel_held()


def test_link_health_refuses_impossible_feedback() -> None:
    h = LinkHealth("/dev/x", feedback_speed_max=27.0, supply_v=12.0)
    good = p.Feedback(speed_right=1.0, speed_left=1.0, setpoint_right=1.0, setpoint_left=1.0, volts_right=6.0)
    assert h.feedback_ok(good)
    assert not h.feedback_ok(dataclasses.replace(good, speed_left=math.nan))
    assert not h.feedback_ok(dataclasses.replace(good, volts_right=100.0))
    msg = h.health("connected", "", None, None, "command", 0)
    assert (msg.feedback_rejected, msg.port) == (2, "/dev/x")
    assert "volts_right" in msg.last_feedback_rejection


def test_bridge_settings_take_the_old_spellings() -> None:
    assert config_from(None, {"port": "x", "speed_limit": 8}, env={}).wheel_speed_limit == 8.0
    assert config_from(None, {"bridge": {"port": "x", "retry": 1}}, env={}).retry_s == 1.0
    cfg = config_from(None, {"port": "x"}, env={"WMR_BRIDGE_CMD_TIMEOUT_S": "0.5", "WMR_BRIDGE_KP": ""})
    assert (cfg.cmd_timeout_s, cfg.kp) == (0.5, None)
    assert cfg.wheel_speed_limit == RobotParams().wheel_speed_limit == BridgeConfig(port="x").wheel_speed_limit
    with pytest.raises(ConfigError, match="unknown key"):
        config_from(None, {"port": "x", "speedlimit": 8}, env={})
    assert SETTINGS.section == "bridge"

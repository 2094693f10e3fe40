"""The key table says who writes and who reads each key, and the services keep to it.

A service's node refuses a declaration outside its rows (a ConfigError at start), so a stack
whose services all come alive is a stack that keeps to the table; the realtime test below starts
every service of the house and checks just that.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, service_alive, spawn_wmr, stop_process, wait_until

from services.common.node import Node, ZenohSettings, serve, zenoh_config
from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import PoseMsg, WheelCommandMsg

ROBOT = "keystest"


def test_every_name_in_the_table_is_a_service_or_a_client() -> None:
    known = set(keys.SERVICES) | set(keys.CLIENTS)
    for k in keys.KEYS:
        assert k.writers, k.suffix
        for name in (*k.writers, *k.readers):
            assert name == "*" or name in known, (k.suffix, name)
    named = {n for k in keys.KEYS for n in (*k.writers, *k.readers)}
    for service in set(keys.SERVICES) - set(keys.TAPS):
        assert service in named, f"{service} has no row of the key table"


def test_a_role_outside_the_row_is_refused_naming_the_row() -> None:
    keys.check_role("controller", "wheels/cmd", "write")
    keys.check_role("motor-bridge", "wheels/cmd", "read")
    keys.check_role("dashboard", "controller/start", "read")  # dashboards send commands
    keys.check_role("recorder", "camera/frame", "read")  # the recorder taps every key
    keys.check_role("replay", "sim/truth", "write")
    with pytest.raises(ConfigError, match=r"vision may not publish wheels/cmd: .* gives it to controller"):
        keys.check_role("vision", "wheels/cmd", "write")
    with pytest.raises(ConfigError, match=r"dashboard may not answer controller/start"):
        keys.check_role("dashboard", "controller/start", "write")
    with pytest.raises(ConfigError, match=r"'nobody' is no service of the key table"):
        keys.check_role("nobody", "pose", "read")
    with pytest.raises(ConfigError, match=r"'no/such' is not a key of the table"):
        keys.check_role("vision", "no/such", "write")


def test_old_service_spellings_translate() -> None:
    assert keys.service_name("motor_bridge") == "motor-bridge"
    assert keys.service_name("vision") == "vision"


def test_help_epilog_lists_the_services_rows() -> None:
    text = keys.epilog("controller")
    assert "publishes   wheels/cmd, controller/status, reference, events" in text
    assert "subscribes  pose, wheels/state" in text
    assert "answers     controller/start" in text
    assert "sends" not in text


def test_a_node_refuses_to_declare_outside_its_rows(zenoh_router: str) -> None:
    session = zenoh.open(zenoh_config(ZenohSettings(connect=(zenoh_router,))))
    try:
        node = Node("vision", ROBOT, session, asyncio.new_event_loop())
        node.publisher("pose")  # its own row
        with pytest.raises(ConfigError, match="vision may not publish wheels/cmd"):
            node.publisher("wheels/cmd")
        with pytest.raises(ConfigError, match="vision may not subscribe to wheels/cmd"):
            node.subscribe("wheels/cmd", WheelCommandMsg, lambda msg: None)
        with pytest.raises(ConfigError, match="vision may not answer sim/reset"):
            node.queryable("sim/reset", PoseMsg, lambda msg: None)  # type: ignore[arg-type, return-value]
        with pytest.raises(ConfigError, match="vision may not publish camera/frame"):
            node.raw_publisher("camera/frame")
        with pytest.raises(ConfigError, match="vision may not send controller/start"):
            node.allowed_key("controller/start", "read")  # what the dashboard's commands go through
        with pytest.raises(ConfigError, match="vision may not watch alive/<service>"):
            node.watch_liveliness(keys.alive_key(ROBOT, "*"), lambda key, alive: None)
        node.loop.close()
    finally:
        session.close()


def test_a_service_that_declares_outside_its_rows_fails_at_start(zenoh_router: str) -> None:
    async def body(node: Node) -> None:
        node.subscribe("pose", PoseMsg, lambda msg: None)
        await asyncio.Event().wait()

    with pytest.raises(ConfigError, match="camera-sim may not subscribe to pose"):
        asyncio.run(serve("camera-sim", ROBOT, ZenohSettings(connect=(zenoh_router,)), body))


@pytest.mark.realtime
def test_every_service_starts_within_its_rows(zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path) -> None:
    """Each service of the house as its own process, declared in full: all come alive (a
    declaration outside the table would stop it at start with the row it broke)."""
    common = ["--robot", ROBOT, "--connect", zenoh_router]
    pty = tmp_path / "mcu-pty"
    argv = {
        "simulator": ["--serial", "--pty-link", str(pty), "--pose-hz", "30"],
        "motor-bridge": ["--port", str(pty)],
        "controller": ["--state-file", str(tmp_path / "controller.json")],
        "camera-sim": ["--rate", "5", "--width", "320", "--height", "180"],
        "vision": ["--source", f"zenoh:{keys.key(ROBOT, 'camera/frame')}"],
        "dashboard": ["--port", str(free_port()), "--runs-dir", str(tmp_path / "runs")],
        "recorder": ["--out", str(tmp_path / "all.mcap")],
    }
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for name, args in argv.items():
            command = "record" if name == "recorder" else name
            procs[name] = spawn_wmr([command, *common, *args], tmp_path / f"{name}.log")
            if name == "simulator":
                wait_until(pty.exists, 30, "the simulator's MCU pty")
        for name, p in procs.items():

            def up(n: str = name, proc: subprocess.Popen[bytes] = p) -> bool:
                if proc.poll() is not None:
                    raise AssertionError(f"{n} exited: {(tmp_path / f'{n}.log').read_text()[-2000:]}")
                return service_alive(zenoh_client, ROBOT, n)

            wait_until(up, 60, f"{name} alive")
        for name in procs:
            assert "may not" not in (tmp_path / f"{name}.log").read_text(), name
    finally:
        for p in procs.values():
            stop_process(p)


def test_every_service_help_lists_its_keys_from_the_table() -> None:
    for name in ("simulator", "controller", "motor-bridge", "vision", "camera-sim", "dashboard"):
        out = subprocess.run(
            [sys.executable, "-m", "cli", name, "--help"], capture_output=True, text=True, timeout=60
        ).stdout
        roles = keys.roles(name)
        for verb, suffixes in roles.items():
            if suffixes:
                assert f"{verb:11s} {', '.join(suffixes)}" in out, (name, verb, out[-800:])

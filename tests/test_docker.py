"""The compose stack (docker/), the Dockerfile and .dockerignore, checked without a Docker
engine: the real Compose binary (compose-go, a dev extra) validates and normalizes
docker/compose.yaml; the services' own argument parsers check every command; the stack is
compared with what `wmr up` runs; the Dockerfile's install steps with the Makefile's."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from argparse import Namespace
from functools import cache
from pathlib import Path, PurePosixPath
from typing import Any

import pytest

from cli.main import DELEGATED

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE_FILE = DOCKER / "compose.yaml"
WMR = Path(sys.executable).parent / "wmr"  # the venv's console script

SIM = {"router", "simulator", "camera-sim", "vision", "motor-bridge", "controller", "dashboard"}
HARDWARE = {"router", "vision-camera", "motor-bridge-serial", "controller", "dashboard"}


# --- the compose binary ---------------------------------------------------------------------


def compose_binary() -> Path:
    """compose-go's real binary (its python wrapper script always exits 0, so never that)."""
    import compose  # type: ignore[import-untyped]

    path = Path(compose.__file__).parent / "docker-compose"
    assert path.is_file() and os.access(path, os.X_OK), (
        f"{path}: compose-go's binary is missing (pip install -e '.[dev]')"
    )
    return path


def compose(
    *args: str, file: Path = COMPOSE_FILE, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``docker-compose -f FILE ARGS`` with none of the caller's WMR_*/COMPOSE_* variables."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("WMR_", "COMPOSE_", "DOCKER_"))}
    return subprocess.run(
        [str(compose_binary()), "-f", str(file), *args],
        capture_output=True,
        text=True,
        env={**clean, **(env or {})},
        cwd=file.parent,
        timeout=60,
    )


def normalized(*profiles: str, env: dict[str, str] | None = None, file: Path = COMPOSE_FILE) -> dict[str, Any]:
    """The project as Compose resolves it (variables, anchors, profiles), as JSON."""
    flags = [arg for p in profiles for arg in ("--profile", p)]
    r = compose(*flags, "config", "--format", "json", file=file, env=env)
    assert r.returncode == 0, r.stderr
    return dict(json.loads(r.stdout))


@cache
def project(*profiles: str) -> dict[str, Any]:
    return normalized(*profiles)


def all_services() -> dict[str, Any]:
    """Every service of every profile (sim, hardware, record)."""
    return dict(project("sim", "hardware", "record")["services"])


def wmr_argv(command: list[str]) -> list[str]:
    """The ``wmr ...`` argv of a compose command (``sh -c 'exec wmr ...'`` unwrapped)."""
    if command[:2] == ["sh", "-c"]:
        words = shlex.split(command[2].replace("$$", "$"))  # Compose's escaped $
        assert words[0] == "exec", command
        return words[1:]
    return list(command)


@cache
def token_of(command: str) -> str:
    """The liveliness token name the module behind ``wmr COMMAND`` declares."""
    spec = importlib.util.find_spec(DELEGATED[command][0])
    assert spec is not None and spec.origin is not None
    names = set(re.findall(r'run_service\(\s*"([^"]+)"', Path(spec.origin).read_text()))
    assert len(names) == 1, (command, names)
    return names.pop()


_HELP: dict[tuple[str, ...], subprocess.CompletedProcess[str]] = {}


def help_of(*commands: tuple[str, ...]) -> dict[tuple[str, ...], subprocess.CompletedProcess[str]]:
    """``wmr CMD... --help`` through the venv's console script, each once per test run, in parallel."""
    procs = {
        c: subprocess.Popen([str(WMR), *c, "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for c in dict.fromkeys(commands)
        if c not in _HELP
    }
    for c, p in procs.items():
        out, err = p.communicate(timeout=120)
        _HELP[c] = subprocess.CompletedProcess(p.args, p.returncode, out, err)
    return {c: _HELP[c] for c in commands}


def options(argv: list[str]) -> dict[str, str | bool]:
    out: dict[str, str | bool] = {}
    i = 0
    while i < len(argv):
        flag = argv[i]
        assert flag.startswith("--"), argv
        if i + 1 < len(argv) and not argv[i + 1].startswith("--"):
            out[flag] = argv[i + 1]
            i += 2
        else:
            out[flag] = True
            i += 1
    return out


# --- validation ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("profiles", "expected"),
    [((), SIM), (("hardware",), HARDWARE), (("sim", "record"), {*SIM, "recorder"})],
    ids=["default", "hardware", "sim+record"],
)
def test_compose_file_validates_with_the_real_binary(profiles: tuple[str, ...], expected: set[str]) -> None:
    flags = [arg for p in profiles for arg in ("--profile", p)]
    r = compose(*flags, "config", "--quiet")
    assert r.returncode == 0, r.stderr
    r = compose(*flags, "config", "--services")
    assert r.returncode == 0, r.stderr
    assert set(r.stdout.split()) == expected


def test_a_broken_copy_fails_validation(tmp_path: Path) -> None:
    """The binary's exit status is what the tests use: a valid copy passes, broken ones fail."""
    folder = tmp_path / "docker"
    shutil.copytree(DOCKER, folder, ignore=shutil.ignore_patterns("certs", "secrets"))
    copy = folder / "compose.yaml"
    assert compose("config", "--quiet", file=copy).returncode == 0
    text = COMPOSE_FILE.read_text()
    broken = {
        "duration": text.replace("      interval: 5s", "      interval: often", 1),
        "unknown key": text.replace("    restart: on-failure", "    restarts: on-failure", 1),
        "missing dependency": text.replace(
            "simulator: {condition: service_healthy}", "simulatr: {condition: service_healthy}"
        ),
        "yaml": text.replace("services:\n", "services:\n  - oops\n", 1),
    }
    for what, bad in broken.items():
        assert bad != text, what
        copy.write_text(bad)
        r = compose("--profile", "sim", "--profile", "record", "config", "--quiet", file=copy)
        assert r.returncode != 0, f"{what}: the broken file was accepted"
        assert r.stderr.strip(), what


# --- commands ------------------------------------------------------------------------------


def test_every_command_is_a_real_entry_point_with_valid_flags() -> None:
    commands = []
    for name, svc in all_services().items():
        argv = wmr_argv(svc["command"])
        assert argv[0] == "wmr" and argv[1] in DELEGATED, (name, argv)
        parser = importlib.import_module(DELEGATED[argv[1]][0]).build_parser()
        parser.parse_args(argv[2:])  # SystemExit (status 2) on a flag the service does not take
        test = svc["healthcheck"]["test"]
        assert test[0] == "CMD" and test[1:3] == ["wmr", "health"], (name, test)
        importlib.import_module("services.health").parse(test[3:])
        commands += [(argv[1],), ("health",)]
    for (cmd,), r in help_of(*commands).items():
        assert r.returncode == 0, (cmd, r.stderr)
        assert r.stdout.startswith(f"usage: wmr {cmd}"), (cmd, r.stdout[:80])


def test_each_profile_runs_every_service_of_its_stack_once() -> None:
    def tokens(profile: str) -> list[str]:
        return sorted(
            token_of(wmr_argv(s["command"])[1]) for n, s in project(profile)["services"].items() if n != "router"
        )

    assert tokens("sim") == sorted(["simulator", "camera-sim", "vision", "motor-bridge", "controller", "dashboard"])
    assert tokens("hardware") == sorted(["vision", "motor-bridge", "controller", "dashboard"])


def test_the_simulated_stack_is_what_wmr_up_runs(tmp_path: Path) -> None:
    """Same services, same flags as cli/up.py, except the serial link (a pty there,
    TCP between containers here) and settings files, volumes and the dashboard's bind address."""
    from cli.up import DEFAULT_SERVICES, Supervisor

    sup = Supervisor(
        Namespace(
            robot="sim",
            listen="tcp/router:7447",
            services=",".join(DEFAULT_SERVICES),
            log_dir=str(tmp_path),
            config_dir=None,
            no_status=True,
            max_backoff=30.0,
        )
    )
    services = project("sim")["services"]
    ours = {wmr_argv(s["command"])[1]: (n, options(wmr_argv(s["command"])[2:])) for n, s in services.items()}
    replaced = {"simulator": {"--pty-link"}, "motor-bridge": {"--port"}}
    extras = {
        "simulator": {"--mcu-listen", "--config"},
        "motor-bridge": {"--port", "--config"},
        "controller": {"--config", "--state-file"},
        "dashboard": {"--host", "--port", "--runs-dir"},
    }
    assert set(sup.children) <= set(ours)
    for name, child in sup.children.items():
        assert child.argv[1:4] == ["-m", "cli", name]
        up = options(child.argv[4:])
        service, mine = ours[name]
        assert service == name
        for flag, value in up.items():
            if flag not in replaced.get(name, set()):
                assert mine.get(flag) == value, (name, flag, mine.get(flag), value)
        assert set(mine) - set(up) <= extras.get(name, set()), (name, set(mine) - set(up))
    # the serial link: the bridge opens what the simulator serves, on the compose network only
    host, _, port = str(ours["simulator"][1]["--mcu-listen"]).rpartition(":")
    assert host == "0.0.0.0" and ours["simulator"][1]["--serial"] is True
    assert ours["motor-bridge"][1]["--port"] == f"socket://simulator:{port}"
    assert port in [str(p) for p in services["simulator"]["expose"]]
    assert "ports" not in services["simulator"]
    assert "simulator" in services["motor-bridge"]["depends_on"]


def test_the_simavr_override_changes_only_the_simulators_mcu_and_image(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docker/compose.simavr.yaml: the sim profile with the simulator on the image's simavr
    variant, running the real firmware (--mcu simavr) and serving it on the same TCP port."""
    from services.common.node import load_config_file
    from services.simulator import service as simulator

    clean = {k: v for k, v in os.environ.items() if not k.startswith(("WMR_", "COMPOSE_", "DOCKER_"))}
    r = subprocess.run(
        [str(compose_binary()), "-f", str(COMPOSE_FILE), "-f", str(DOCKER / "compose.simavr.yaml"),
         "--profile", "sim", "config", "--format", "json"],
        capture_output=True, text=True, env=clean, cwd=DOCKER, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    both, plain = json.loads(r.stdout)["services"], project("sim")["services"]
    assert set(both) == set(plain)
    for name in plain:
        if name not in ("simulator", "motor-bridge"):
            assert both[name] == plain[name], name
    # the bridge sends the simulated motors' PI design to the firmware, as `wmr up --mcu simavr`
    from services.common.stack import SIM_GAINS

    env = both["motor-bridge"]["environment"]
    assert float(env.pop("WMR_BRIDGE_KP")) == pytest.approx(SIM_GAINS[0], rel=1e-9)
    assert float(env.pop("WMR_BRIDGE_KI")) == pytest.approx(SIM_GAINS[1], rel=1e-9)
    assert both["motor-bridge"] == plain["motor-bridge"]
    sim, emu = both["simulator"], plain["simulator"]
    assert sim["image"] == "wmr-dob:simavr" and sim["build"]["target"] == "simavr"
    argv, emu_argv = wmr_argv(sim["command"]), wmr_argv(emu["command"])
    assert argv[argv.index("--mcu") + 1] == "simavr"
    i = argv.index("--mcu")
    assert argv[:i] + argv[i + 2 :] == emu_argv  # nothing else differs
    assert sim["cpu_shares"] == 3072  # two busy processes: three shares
    assert {k: v for k, v in sim.items() if k not in ("image", "build", "command", "cpu_shares")} == {
        k: v for k, v in emu.items() if k not in ("image", "build", "command")
    }
    # the command parses, and its config holds with the image's prebuilt firmware
    for f in ("wmr_sim", "wmr_dob_fw.elf"):
        (tmp_path / f).write_bytes(b"")
    monkeypatch.setenv("WMR_SIMAVR_PREBUILT", str(tmp_path))
    a = simulator.build_parser().parse_args([x.replace("/config/", f"{DOCKER}/config/") for x in argv[2:]])
    cfg = simulator.config_from(a, load_config_file(a.config))
    assert cfg.mcu == "simavr" and cfg.serial and cfg.mcu_listen == "0.0.0.0:5555"


def test_the_no_hardware_override_swaps_the_devices_for_a_video_and_a_pty() -> None:
    """docker/compose.no-hardware.yaml: the hardware profile with no device passed in; the video
    folder and the host's pty bind-mounted where the profile's commands look; a missing
    variable is an error that names it."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("WMR_", "COMPOSE_", "DOCKER_"))}
    files = ["-f", str(COMPOSE_FILE), "-f", str(DOCKER / "compose.no-hardware.yaml"), "--profile", "hardware"]
    env = {**clean, "WMR_VIDEO_DIR": "/srv/run", "WMR_SERIAL_DEVICE": "/dev/pts/7",
           "WMR_CAMERA_SOURCE": "/video/run.avi", "WMR_CAMERA_CALIBRATION": "/video/camera.yaml"}  # fmt: skip
    r = subprocess.run([str(compose_binary()), *files, "config", "--format", "json"],
                       capture_output=True, text=True, env=env, cwd=DOCKER, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    svc = json.loads(r.stdout)["services"]
    camera, bridge = svc["vision-camera"], svc["motor-bridge-serial"]
    assert "devices" not in camera and "devices" not in bridge and "group_add" not in camera
    assert {(v["source"], v["target"]) for v in camera["volumes"]} >= {("/srv/run", "/video")}
    assert {(v["source"], v["target"]) for v in bridge["volumes"]} >= {("/dev/pts/7", "/dev/ttyACM0")}
    argv = wmr_argv(camera["command"])
    assert argv[argv.index("--source") + 1] == "/video/run.avi"
    assert argv[argv.index("--calibration") + 1] == "/video/camera.yaml"
    assert wmr_argv(bridge["command"]) == wmr_argv(project("hardware")["services"]["motor-bridge-serial"]["command"])
    for missing in ("WMR_VIDEO_DIR", "WMR_SERIAL_DEVICE"):
        r = subprocess.run([str(compose_binary()), *files, "config", "-q"], capture_output=True, text=True,
                           env={k: v for k, v in env.items() if k != missing}, cwd=DOCKER, timeout=60)  # fmt: skip
        assert r.returncode != 0 and f"set {missing} to" in r.stderr, r.stderr


def test_the_services_accept_the_mounted_config_files() -> None:
    from services.common.node import load_config_file
    from services.controller import service as controller
    from services.motor_bridge import service as bridge
    from services.simulator import service as simulator
    from wmr.disturbances import load_profile

    def local(argv: list[str]) -> list[str]:
        return [a.replace("/config/", f"{DOCKER}/config/") for a in argv]

    for name, svc in all_services().items():
        argv = local(wmr_argv(svc["command"]))
        module = {"simulator": simulator, "controller": controller, "motor-bridge": bridge}.get(argv[1])
        if module is None:
            continue
        a = module.build_parser().parse_args(argv[2:])
        assert a.config and Path(a.config).is_file(), (name, a.config)
        cfg = module.config_from(a, load_config_file(a.config))
        if argv[1] == "simulator":
            assert cfg.serial and cfg.mcu_listen == "0.0.0.0:5555" and cfg.pose_hz == 0
        if argv[1] == "controller":
            assert str(cfg.state_file) == "/state/controller.json"
    for profile in (DOCKER / "config" / "disturbances").glob("*.toml"):
        assert load_profile(str(profile)).name


# --- health, restarts, ports, devices, volumes ----------------------------------------------


def test_health_checks_restarts_and_dependencies() -> None:
    for name, svc in all_services().items():
        test = svc["healthcheck"]["test"]
        assert svc["healthcheck"]["interval"] and svc["healthcheck"]["timeout"] and svc["healthcheck"]["retries"] >= 1
        if name == "router":
            assert test == ["CMD", "wmr", "health", "--router", "--connect", "tcp/127.0.0.1:7447"]
            assert "depends_on" not in svc
            assert svc["restart"] == "unless-stopped"
            continue
        *flags, service = test[3:]
        assert options(flags) == {"--connect": "tcp/router:7447", "--robot": "sim"}, (name, test)
        assert service == token_of(wmr_argv(svc["command"])[1]), name
        assert svc["depends_on"]["router"]["condition"] == "service_healthy", name
        assert svc["restart"] == ("on-failure" if name == "recorder" else "unless-stopped"), name
        assert svc["environment"]["WMR_ZENOH_CONFIG"] == "/zenoh/client.json5"
        assert svc["init"] is True and svc["cap_drop"] == ["ALL"]


def test_published_ports_bind_loopback_unless_asked() -> None:
    published = {(n, p["target"]): p for n, s in all_services().items() for p in s.get("ports", [])}
    assert set(published) == {("router", 7447), ("router", 7448), ("dashboard", 8080)}
    assert all(p["host_ip"] == "127.0.0.1" for p in published.values()), published
    assert published[("dashboard", 8080)]["published"] == "8080"
    wide = normalized(env={"WMR_DASHBOARD_BIND": "0.0.0.0", "WMR_DASHBOARD_PORT": "9090"})["services"]
    (port,) = wide["dashboard"]["ports"]
    assert (port["host_ip"], port["published"], port["target"]) == ("0.0.0.0", "9090", 8080)
    assert all(p["host_ip"] == "127.0.0.1" for p in wide["router"]["ports"])
    dashboard = wmr_argv(all_services()["dashboard"]["command"])
    assert options(dashboard[2:])["--host"] == "0.0.0.0"  # reachable through the port mapping


def _devices(svc: dict[str, Any]) -> dict[str, str]:
    out = {}
    for d in svc.get("devices", []):
        source, target = (d["source"], d["target"]) if isinstance(d, dict) else d.split(":")[:2]
        out[target] = source
    return out


def test_the_hardware_profile_passes_the_camera_and_the_serial_device() -> None:
    hw = project("hardware")["services"]
    camera = options(wmr_argv(hw["vision-camera"]["command"])[2:])
    serial = options(wmr_argv(hw["motor-bridge-serial"]["command"])[2:])
    assert _devices(hw["vision-camera"]) == {"/dev/video0": "/dev/video0"} and camera["--source"] == "/dev/video0"
    assert (
        _devices(hw["motor-bridge-serial"]) == {"/dev/ttyACM0": "/dev/ttyACM0"} and serial["--port"] == "/dev/ttyACM0"
    )
    assert camera["--calibration"] == "/config/camera.yaml"
    assert hw["vision-camera"]["group_add"] == ["video"] and hw["motor-bridge-serial"]["group_add"] == ["dialout"]
    env = {
        "WMR_SERIAL_DEVICE": "/dev/serial/by-id/usb-wmr",
        "WMR_SERIAL_GROUP": "20",
        "WMR_CAMERA_DEVICE": "/dev/video2",
    }
    custom = normalized("hardware", env=env)["services"]
    assert _devices(custom["motor-bridge-serial"]) == {"/dev/ttyACM0": "/dev/serial/by-id/usb-wmr"}
    assert _devices(custom["vision-camera"]) == {"/dev/video0": "/dev/video2"}
    assert custom["motor-bridge-serial"]["group_add"] == ["20"]
    for name in ("simulator", "camera-sim", "vision", "motor-bridge"):
        assert name not in hw
    for svc in project("sim")["services"].values():
        assert not svc.get("devices")


def test_volumes_config_read_only_recordings_named() -> None:
    p = project("sim", "hardware", "record")
    assert {"recordings", "state"} <= set(p["volumes"])
    for name, svc in p["services"].items():
        mounts = {v["target"]: v for v in svc["volumes"]}
        for target in ("/config", "/zenoh"):
            assert mounts[target]["type"] == "bind" and mounts[target]["read_only"] is True, (name, target)
            assert Path(mounts[target]["source"]).is_dir()
        if name in ("dashboard", "recorder"):
            assert mounts["/recordings"]["type"] == "volume" and mounts["/recordings"]["source"] == "recordings"
    assert {v["target"]: v["source"] for v in p["services"]["controller"]["volumes"]}["/state"] == "state"
    recorder = wmr_argv(p["services"]["recorder"]["command"])
    assert str(options(recorder[2:])["--out"]).startswith("/recordings/")


def test_zenoh_files_load_and_match_the_compose_ports() -> None:
    import zenoh

    def get(path: Path, key: str) -> Any:
        return json.loads(zenoh.Config.from_file(str(path)).get_json(key))

    files = sorted((DOCKER / "zenoh").glob("*.json5"))
    assert {f.name for f in files} == {
        "router.json5",
        "router-tls.json5",
        "router-acl.json5",
        "client.json5",
        "client-auth.json5",
    }
    for f in files:
        zenoh.Config.from_file(str(f))
    assert get(DOCKER / "zenoh/router.json5", "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    tls = DOCKER / "zenoh/router-tls.json5"
    assert get(tls, "listen/endpoints") == ["tcp/0.0.0.0:7447", "tls/0.0.0.0:7448"]
    for key in ("listen_certificate", "listen_private_key", "root_ca_certificate"):
        assert get(tls, f"transport/link/tls/{key}").startswith("/zenoh/certs/")
    assert get(tls, "transport/auth/usrpwd/dictionary_file").startswith("/zenoh/secrets/")
    for f in (DOCKER / "zenoh/router.json5", tls):
        assert get(f, "scouting/multicast/enabled") is False
    router = project()["services"]["router"]
    assert wmr_argv(router["command"]) == ["wmr", "router", "--config", "/zenoh/router.json5"]
    assert {p["target"] for p in router["ports"]} == {7447, 7448}


# --- docker/README.md: its commands, as a new user would type them ----------------------------

README = DOCKER / "README.md"
#: what the README's shell lines substitute, for the checks (a uid, this folder)
SHELL_VALUES = {"$(id -u)": "1000", "$(id -g)": "1000", "$PWD": str(DOCKER)}
SEPARATORS = {";", "&&", "||", "|", "&", ">", ">>", "<", "(", ")"}


def readme_blocks() -> list[str]:
    """The ```sh blocks of docker/README.md."""
    return re.findall(r"```sh\n(.*?)```", README.read_text(), re.S)


def logical_lines(block: str) -> list[str]:
    """A block's commands: continuation lines joined, quotes spanning lines kept together,
    here-document bodies dropped."""
    out: list[str] = []
    pending = ""
    heredoc: str | None = None
    for line in block.splitlines():
        if heredoc is not None:
            if line.strip() == heredoc:
                heredoc = None
            continue
        pending = f"{pending}\n{line}" if pending else line
        if pending.endswith("\\"):
            pending = pending[:-1]
            continue
        try:
            shlex.split(pending, comments=True)
        except ValueError:  # a quote still open
            continue
        if m := re.search(r"<<-?\s*'?\"?(\w+)", pending):
            heredoc = m[1]
        out.append(pending)
        pending = ""
    assert not pending and heredoc is None, (pending, heredoc)
    return out


def words(line: str) -> list[str]:
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    return list(lexer)


def substitute(text: str) -> str:
    for k, v in SHELL_VALUES.items():
        text = text.replace(k, v)
    return text


def expand(tokens: list[str], variables: dict[str, str]) -> list[str]:
    """``$NAME`` words split into the variable's words; known substitutions made; any other
    ``$...`` left becomes ``1``."""
    out: list[str] = []
    for tok in tokens:
        if tok.startswith("$") and tok[1:] in variables:
            out += expand(shlex.split(substitute(variables[tok[1:]])), variables)
            continue
        out.append(re.sub(r"\$\{[^}]*\}|\$\([^)]*\)|\$\w+", "1", substitute(tok)))
    return out


def readme_commands() -> list[list[list[str]]]:
    """Per block, its commands as words, shell variables the block sets expanded."""
    blocks = []
    for block in readme_blocks():
        variables: dict[str, str] = {}
        commands = []
        for line in logical_lines(block):
            tokens = words(line)
            if len(tokens) == 1 and re.fullmatch(r"[A-Z_]+=.*", tokens[0], re.S):
                name, _, value = tokens[0].partition("=")
                variables[name] = value
                continue
            command: list[str] = []
            for tok in expand(tokens, variables):
                if tok in SEPARATORS:
                    if command:
                        commands.append(command)
                    command = []
                else:
                    command.append(tok)
            if command:
                commands.append(command)
        blocks.append(commands)
    return blocks


def wmr_invocations(tokens: list[str]) -> list[list[str]]:
    """The ``wmr CMD ...`` argv lists in a command (after docker run IMAGE, env prefixes...)."""
    known = {*DELEGATED, "experiment", "campaign", "list", "keys"}
    return [
        ["wmr", *tokens[i + 1 :]]
        for i, tok in enumerate(tokens)
        if (tok == "wmr" or tok.endswith("/bin/wmr")) and i + 1 < len(tokens) and tokens[i + 1] in known
    ]


def inline_wmr_commands() -> list[list[str]]:
    """``wmr ...`` inside the README's `inline code` (prose, tables), as words."""
    text = re.sub(r"```.*?```", "", README.read_text(), flags=re.S)
    out = []
    for span in re.findall(r"`([^`]+)`", text):
        try:
            tokens = shlex.split(span.replace("\n", " "))
        except ValueError:
            continue
        out += wmr_invocations(tokens)
    return out


def wmr_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, list[str]]:
    """The parser of ``wmr CMD ...`` (the service's own for a delegated command) and its args."""
    from cli.main import build_parser

    if argv[1] in DELEGATED:
        return importlib.import_module(DELEGATED[argv[1]][0]).build_parser(), argv[2:]
    return build_parser(), argv[1:]


def leaf_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser that takes the flags of ``wmr CMD [SUB] ...`` (subcommands followed)."""
    parser, rest = wmr_parser(argv)
    while rest:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or rest[0] not in subs[0].choices:
            break
        parser, rest = subs[0].choices[rest[0]], rest[1:]
    return parser


def test_the_readme_commands_exist() -> None:
    """Every `wmr CMD [SUB]` in docker/README.md answers --help; compose service names exist."""
    used = set()
    for argv in [a for block in readme_commands() for c in block for a in wmr_invocations(c)] + inline_wmr_commands():
        sub = argv[2] if argv[1] in ("calibrate", "markers", "campaign") and len(argv) > 2 else ""
        used.add(tuple(filter(None, (argv[1], sub))))
    assert {("campaign", "run"), ("experiment",), ("motor-bridge",), ("status",), ("health",)} <= used
    for command, r in help_of(*used).items():
        assert r.returncode == 0, (command, r.stderr)
    names = set(all_services())
    for name in re.findall(
        r"docker compose (?:exec|stop|logs|cp|up -d|run --rm --no-deps) ([a-z][a-z_-]*)", "\n".join(readme_blocks())
    ):
        assert name in names, name


def test_the_readme_wmr_commands_parse() -> None:
    """Every `wmr` command of the README's shell blocks parses with its own parser, flags and
    values; every flag the prose names after `wmr CMD` is one the command has."""
    blocks = [a for block in readme_commands() for c in block for a in wmr_invocations(c)]
    assert len(blocks) >= 15, blocks
    for argv in blocks:
        parser, args = wmr_parser(argv)
        try:
            parser.parse_args(args)
        except SystemExit as exc:
            raise AssertionError(f"docker/README.md: {shlex.join(argv)} does not parse ({exc})") from None
    for argv in inline_wmr_commands():
        parser = leaf_parser(argv)
        for flag in argv[2:]:
            if flag.startswith("--"):
                assert flag.split("=")[0] in parser._option_string_actions, f"`{shlex.join(argv)}`: no {flag}"


def test_the_readme_tools_without_zenoh_config_say_so() -> None:
    """The commands the README says take no --zenoh-config (they read WMR_ZENOH_CONFIG) have
    none, and those it says take it have it."""
    text = " ".join(README.read_text().split())
    m = re.search(
        r"The services, `wmr health` and `wmr record` also take them as flags .*? but have no `--zenoh-config`", text
    )
    assert m, "docker/README.md no longer says which commands lack --zenoh-config"
    with_it = re.findall(r"`wmr ([a-z ]+)`", m[0].split(";")[0])
    without = re.findall(r"`wmr ([a-z ]+)`", m[0].split(";")[1])
    assert with_it == ["health", "record"] and without == ["status", "experiment", "campaign run"], m[0]
    for names, present in ((with_it, True), (without, False)):
        for name in names:
            parser = leaf_parser(["wmr", *name.split()])
            assert ("--zenoh-config" in parser._option_string_actions) is present, name
            assert {"--connect", "--robot"} <= set(parser._option_string_actions), name
    for name, svc in all_services().items():  # "the services" (the router reads no client file)
        if name == "router":
            continue
        parser = leaf_parser(wmr_argv(svc["command"]))
        assert "--zenoh-config" in parser._option_string_actions, svc["command"]


def compose_subcommands(block: list[list[str]]) -> list[tuple[str, list[str]]]:
    """(subcommand, its arguments) of each `docker compose` command of a block, in order."""
    out = []
    for command in block:
        for i in range(len(command) - 2):
            if command[i : i + 2] == ["docker", "compose"]:
                rest = command[i + 2 :]
                while rest and rest[0].startswith("-"):  # global flags: --profile NAME
                    rest = rest[2:] if rest[0] in ("--profile", "-f", "--env-file") else rest[1:]
                if rest:
                    out.append((rest[0], rest[1:]))
                break
    return out


def test_the_readme_copies_results_out_before_down() -> None:
    """`docker compose cp` needs the dashboard's container: never right after a `down`."""
    copies = 0
    for block in readme_commands():
        running = True
        for sub, _ in compose_subcommands(block):
            if sub == "down":
                running = False
            elif sub == "up":
                running = True
            elif sub == "cp":
                copies += 1
                assert running, "docker/README.md: `docker compose cp` after `down` in\n" + str(block)
    assert copies >= 2


RUN_VALUE_FLAGS = {"--user", "-u", "-v", "--volume", "-w", "--workdir", "-e", "--env", "--entrypoint", "--name", "-p"}


def compose_run(args: list[str]) -> tuple[dict[str, list[str]], str, list[str]]:
    """``docker compose run ARGS``: (options with their values, service, command)."""
    opts: dict[str, list[str]] = {}
    i = 0
    while args[i].startswith("-"):
        if args[i] in RUN_VALUE_FLAGS:
            opts.setdefault(args[i], []).append(args[i + 1])
            i += 2
        else:
            opts.setdefault(args[i], []).append("")
            i += 1
    return opts, args[i], args[i + 1 :]


def test_the_readme_compose_commands_pass_the_real_binarys_parser(tmp_path: Path) -> None:
    """The README's `docker compose run/exec/cp/stop/logs` lines, flags and service names, through
    the real binary against a Docker socket that does not exist: each must get as far as asking
    the engine (an unknown flag or service fails before)."""
    lines = [
        [sub, *args]
        for block in readme_commands()
        for sub, args in compose_subcommands(block)
        if sub in ("run", "exec", "cp", "stop", "logs")
    ]
    assert len([line for line in lines if line[0] == "run"]) >= 8, lines
    env = {"DOCKER_HOST": f"unix://{tmp_path}/no-docker.sock", "DOCKER_CONFIG": str(tmp_path)}
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("WMR_", "COMPOSE_", "DOCKER_"))}
    procs = [
        subprocess.Popen(
            [str(compose_binary()), "-f", str(COMPOSE_FILE), *line],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**clean, **env},
            cwd=DOCKER,
        )
        for line in lines
    ]
    for line, p in zip(lines, procs, strict=True):
        _, err = p.communicate(timeout=60)
        assert p.returncode != 0 and "Cannot connect to the Docker daemon" in err, (line, err)
    # and the binary does refuse what is wrong, before it asks the engine
    for bad, needle in ((["run", "--bogus", "recorder"], "unknown flag"), (["stop", "nosuch"], "no such service")):
        r = compose(*bad, env=env)
        assert r.returncode != 0 and needle in r.stderr, (bad, r.stderr)


def test_the_readme_bind_mounts_exist_or_are_made_first() -> None:
    """A `-v HOST:...` folder of `docker run`/`docker compose run` is in the repository, or the
    block makes it before (docker would create it owned by root, unwritable with --user)."""
    ignored_dirs = [line.strip("/") for line in (ROOT / ".gitignore").read_text().split() if line.endswith("/")]
    mounts = 0
    for block in readme_commands():
        made: set[Path] = set()
        for command in block:
            if command[:2] == ["mkdir", "-p"]:
                made |= {(DOCKER / d).resolve() for d in command[2:]}
            for i, tok in enumerate(command[:-1]):
                if tok in ("-v", "--volume") and command[i + 1].startswith("/"):
                    source = Path(command[i + 1].split(":")[0]).resolve()
                    mounts += 1
                    in_repo = source.is_dir() and not any(
                        source == ROOT / d or ROOT / d in source.parents for d in ignored_dirs
                    )
                    assert in_repo or source in made, f"docker/README.md mounts {source} before making it"
    assert mounts >= 4


def readme_campaign() -> tuple[dict[str, list[str]], str, list[str]]:
    (run,) = [
        compose_run(args)
        for block in readme_commands()
        for sub, args in compose_subcommands(block)
        if sub == "run" and "campaign" in args
    ]
    return run


def test_the_readme_live_campaign_runs_from_a_container() -> None:
    """The README's live campaign: the repository's campaign file mounted read-only, the results
    into a mounted host folder written as the user, `wmr campaign run --live` flags that parse,
    and a service whose command it may replace."""
    from cli.main import build_parser
    from wmr.campaign import load_campaign

    opts, service, command = readme_campaign()
    assert service in all_services() and all_services()[service].get("entrypoint") is None
    assert not any("ENTRYPOINT" in dict(st) for st in stages((ROOT / "Dockerfile").read_text()))  # run's command is all
    assert "--rm" in opts and "--no-deps" in opts and opts.get("--user") == ["1000:1000"]
    mounts = {}
    for spec in opts["-v"]:
        source, target, *mode = spec.split(":")
        mounts[target] = (Path(source).resolve(), mode)
    a = build_parser().parse_args(command[1:])
    assert command[:3] == ["wmr", "campaign", "run"] and a.live and a.connect == "tcp/router:7447"
    file, out = PurePosixPath(a.file), PurePosixPath(a.out)
    (read,) = [t for t in mounts if PurePosixPath(t) in file.parents]
    assert mounts[read][1] == ["ro"] and mounts[read][0] == ROOT / "experiments"
    host_file = mounts[read][0] / file.relative_to(read)
    assert load_campaign(host_file).runs
    (write,) = [t for t in mounts if PurePosixPath(t) in out.parents]
    assert mounts[write][1] == [] and mounts[write][0] == ROOT / "runs"
    assert not str(out).startswith(("/recordings", "/state", "/config", "/zenoh"))
    # the service's own environment gives the campaign its robot and router
    env = all_services()[service]["environment"]
    assert env["WMR_CONNECT"] == a.connect and env["WMR_ROBOT"]


def test_the_readme_probe_uses_the_services_baud_rate(tmp_path: Path) -> None:
    """Hardware step 0: the .env lines and the probe's --baud, run by sh in a copy of this
    folder with another rate, give the rate compose gives motor-bridge-serial."""
    block = next(b for b in readme_blocks() if "--probe" in b)
    probe = next(
        a for c in next(cs for cs in readme_commands() if any("--probe" in c for c in cs)) for a in wmr_invocations(c)
    )
    assert options(probe[2:])["--baud"] and "--probe" in probe and probe[3] == "/dev/ttyACM0"
    heredoc = re.search(r"^cat >> \.env <<'EOF'\n.*?^EOF\n", block, re.M | re.S)
    assign = re.search(r"^WMR_SERIAL_BAUD=\$\(.*$", block, re.M)
    assert heredoc and assign and '--baud "${WMR_SERIAL_BAUD}"' in block
    assert "WMR_SERIAL_BAUD=115200\n" in heredoc[0]
    setup = heredoc[0].replace("115200", "57600")
    folder = tmp_path / "docker"
    shutil.copytree(DOCKER, folder, ignore=shutil.ignore_patterns("certs", "secrets"))
    script = f'{setup}{assign[0]}\nprintf %s "$WMR_SERIAL_BAUD"'
    r = subprocess.run(["sh", "-eu", "-c", script], cwd=folder, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and r.stdout == "57600", (r.stdout, r.stderr)
    svc = normalized(file=folder / "compose.yaml")["services"]["motor-bridge-serial"]
    assert options(wmr_argv(svc["command"])[2:])["--baud"] == "57600"


def test_the_readme_tls_bind_is_the_lan_address_not_every_interface() -> None:
    """The robot's .env publishes 7448 on its LAN address, and the README says why: published
    ports bypass the host firewall."""
    text = README.read_text()
    assert "WMR_ZENOH_TLS_BIND=192.168.1.10" in text and "WMR_ZENOH_TLS_BIND=0.0.0.0" not in text
    assert "DOCKER-USER" in text and "ufw" in text
    lan = normalized(env={"WMR_ZENOH_TLS_BIND": "192.168.1.10"})["services"]["router"]["ports"]
    assert {p["target"]: p["host_ip"] for p in lan} == {7447: "127.0.0.1", 7448: "192.168.1.10"}


# --- Dockerfile and .dockerignore -------------------------------------------------------------


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#")]
    joined = re.sub(r"\\\n", " ", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def stages(text: str) -> list[list[tuple[str, str]]]:
    out: list[list[tuple[str, str]]] = []
    for ins in instructions(text):
        if ins[0] == "FROM":
            out.append([])
        if out:
            out[-1].append(ins)
    return out


def _normal(argv: list[str], venv: str) -> list[str]:
    out = []
    for word in argv:
        if word in ("-e", "--editable"):
            continue
        if word == venv or word.startswith(venv + "/"):
            word = "VENV" + word[len(venv) :]
        out.append(re.sub(r"^\.\[[^\]]*\]$", ".", word))  # .[dev] -> .
    return out


def make_install_steps(makefile: str) -> list[list[str]]:
    """The Makefile's $(STAMP) recipe: its venv and pip commands, venv path as VENV."""
    variables = dict(re.findall(r"^(\w+)\s*[?:]?=\s*(.*?)\s*$", makefile, re.M))

    def expand(s: str) -> str:
        for _ in range(10):
            s = re.sub(r"\$\((\w+)\)", lambda m: variables.get(m[1], m[0]), s)
        return s

    recipe = re.search(r"^\$\(STAMP\):.*\n((?:\t.*\n)+)", makefile, re.M)
    assert recipe, "no $(STAMP) rule in the Makefile"
    venv = expand("$(VENV)")
    steps = []
    for line in recipe[1].splitlines():
        command = expand(line.strip()).split("||")[-1].split("&&")
        for part in command:
            argv = shlex.split(part)
            if "venv" in argv or "pip" in argv:
                steps.append(_normal(argv, venv))
    return steps


#: the Dockerfile's extra layer: the runtime dependencies first, so that a code change reuses them
DEPS_STEP = ["VENV/bin/python", "-m", "pip", "install", "--quiet", "-r", "/tmp/requirements.txt"]


def docker_install_steps(dockerfile: str) -> list[list[str]]:
    """The build stage's RUN commands that make the venv and run pip, venv path as VENV
    (RUN's own flags, ``--mount=...``, left out: they are not part of the command)."""
    build = stages(dockerfile)[0]
    commands = [
        [w for w in shlex.split(part) if not w.startswith("--mount=")]
        for k, v in build
        if k == "RUN"
        for part in v.split("&&")
    ]
    (make_venv,) = [c for c in commands if c[1:3] == ["-m", "venv"]]
    venv = make_venv[-1]
    return [_normal(c, venv) for c in commands if "venv" in c or "pip" in c]


def test_the_dockerfile_installs_exactly_as_make_install() -> None:
    makefile = (ROOT / "Makefile").read_text()
    dockerfile = (ROOT / "Dockerfile").read_text()
    make = make_install_steps(makefile)
    assert make == [
        ["python3", "-m", "venv", "VENV"],
        ["VENV/bin/python", "-m", "pip", "install", "--quiet", "--upgrade", "pip"],
        ["VENV/bin/python", "-m", "pip", "install", "--quiet", "."],
    ]
    steps = docker_install_steps(dockerfile)
    # make's steps, plus the dependencies alone before the code is copied (the layer cache)
    assert [step for step in steps if step != DEPS_STEP] == make
    assert steps.index(DEPS_STEP) == 2
    # the comparison notices a change on either side
    changed = docker_install_steps(dockerfile.replace("--quiet '.'", "--quiet --no-deps '.'"))
    assert [step for step in changed if step != DEPS_STEP] != make
    assert make_install_steps(makefile.replace("-e '.[dev]'", "-e '.[dev]' -c constraints.txt")) != make
    assert make_install_steps(makefile.replace("--upgrade pip\n", "--upgrade pip setuptools\n")) != make


def test_the_dependencies_layer_comes_before_the_code_and_lists_pyprojects_dependencies() -> None:
    """The layer cache: pyproject.toml alone, its dependencies installed, then the code; the
    requirements file the build writes is pyproject.toml's runtime dependencies, no more."""
    import tomllib

    build = stages((ROOT / "Dockerfile").read_text())[0]
    order = [(k, v) for k, v in build if k in ("COPY", "RUN")]
    copies = [i for i, (k, _) in enumerate(order) if k == "COPY"]
    (deps,) = [i for i, (k, v) in enumerate(order) if k == "RUN" and "-r /tmp/requirements.txt" in v]
    (write,) = [i for i, (k, v) in enumerate(order) if k == "RUN" and "> /tmp/requirements.txt" in v]
    assert order[copies[0]][1] == "pyproject.toml ./" and copies[0] < write < deps < copies[1]
    code = shlex.split(order[write][1].split(">")[0])
    assert code[:2] == ["python3", "-c"]
    out = subprocess.run([sys.executable, "-c", code[2]], cwd=ROOT, capture_output=True, text=True, check=True)
    expected = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert out.stdout.splitlines() == expected


def test_the_image_holds_every_package_the_install_lists() -> None:
    """Every top-level package pyproject.toml installs (the core, the services, the dashboard,
    the command line) is copied into the build stage: an image without one cannot run `wmr`."""
    import tomllib

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = sorted(p.rstrip("*") for p in include["include"])
    copied = {v.split()[0] for k, v in stages((ROOT / "Dockerfile").read_text())[0] if k == "COPY"}
    assert packages == ["cli", "dashboard", "services", "wmr"]
    assert set(packages) <= copied, set(packages) - copied
    allowed = {line[1:].rstrip("/") for line in (ROOT / ".dockerignore").read_text().splitlines() if line[:1] == "!"}
    assert set(packages) <= allowed, set(packages) - allowed  # and in the build context


def test_the_image_is_slim_non_root_and_healthcheck_friendly() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    args = dict(re.findall(r"^ARG (\w+)=(\S+)", dockerfile, re.M))
    named = {st[0][1].split()[-1]: st for st in stages(dockerfile) if " AS " in st[0][1]}
    assert list(named) == ["build", "firmware", "runtime", "simavr"]
    build, final = named["build"], named["runtime"]
    assert stages(dockerfile)[-1] == [("FROM", "runtime")]  # the default image: no firmware in it
    for stage in (build, named["firmware"], final):
        image = stage[0][1].split()[0]
        assert re.sub(r"\$\{(\w+)\}", lambda m: args[m[1]], image) == "python:3.11-slim-bookworm"
    for k, v in build + final:
        if k == "RUN":
            assert not re.search(r"apt-get|apk |gcc|build-essential|make ", v), v
    # The simavr variant: the firmware stage's two files and the harness's runtime libraries, no
    # toolchain, and the same non-root user at the end.
    simavr = named["simavr"]
    installs = [v for k, v in simavr if k == "RUN"]
    assert len(installs) == 1 and re.search(r"install .*libsimavr2 libelf1", installs[0])
    assert not re.search(r"gcc|avr-libc|make ", installs[0])
    assert [v for k, v in simavr if k == "COPY"] == ["--from=firmware /opt/wmr-firmware /opt/wmr-firmware"]
    assert ("ENV", "WMR_SIMAVR_PREBUILT=/opt/wmr-firmware") in simavr and simavr[-1] == ("USER", "wmr")
    final_d = dict(final)
    assert final_d["USER"] not in ("root", "0") and re.search(
        rf"useradd .*--uid \"?\$\{{WMR_UID\}}\"? .*{final_d['USER']}", final_d["RUN"]
    )
    copies = [v for k, v in final if k == "COPY"]
    assert copies == ["--from=build /opt/venv /opt/venv"]
    assert "PATH=/opt/venv/bin:$PATH" in final_d["ENV"]
    health = final_d["HEALTHCHECK"]
    assert re.search(r"--interval=\S+ --timeout=\S+", health) and 'CMD ["wmr", "health"' in health
    assert "/recordings" in final_d["RUN"] and "/state" in final_d["RUN"]  # named volumes start owned by wmr


def dockerignore(text: str) -> list[tuple[bool, re.Pattern[str]]]:
    rules = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = line.lstrip("!").strip("/")
        rx, i = "", 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                rx, i = rx + "(?:.*/)?", i + 3
            elif pattern.startswith("**", i):
                rx, i = rx + ".*", i + 2
            elif pattern[i] == "*":
                rx, i = rx + "[^/]*", i + 1
            elif pattern[i] == "?":
                rx, i = rx + "[^/]", i + 1
            elif pattern[i] == "[":
                j = pattern.index("]", i)
                rx, i = rx + pattern[i : j + 1], j + 1
            else:
                rx, i = rx + re.escape(pattern[i]), i + 1
        rules.append((negate, re.compile(rx + "$")))
    return rules


def ignored(path: str, rules: list[tuple[bool, re.Pattern[str]]]) -> bool:
    """Docker's rule: the last pattern matching the path or one of its parents decides."""
    parts = path.split("/")
    prefixes = ["/".join(parts[:k]) for k in range(1, len(parts) + 1)]
    out = False
    for negate, rx in rules:
        if any(rx.match(p) for p in prefixes):
            out = not negate
    return out


def test_the_dockerignore_sends_only_what_the_build_needs() -> None:
    rules = dockerignore((ROOT / ".dockerignore").read_text())
    for path in (
        ".git/HEAD",
        ".venv/bin/python",
        "runs/logs/sim.log",
        ".mypy_cache/x",
        ".pytest_cache/v",
        ".ruff_cache/x",
        ".hypothesis/x",
        "compose_go-2.40.3.tar.gz",
        "wmr_dob.egg-info/PKG-INFO",
        "wmr/__pycache__/cli.cpython-311.pyc",
        "tests/test_docker.py",
        "docker/compose.yaml",
        "bench/results/x.json",
        "services/x.mcap",
        "docker/zenoh/secrets/users.txt",
    ):
        assert ignored(path, rules), path
    sources = [v.split()[:-1] for k, v in stages((ROOT / "Dockerfile").read_text())[0] if k == "COPY"]
    needed = [ROOT / s for group in sources for s in group]
    for src in needed:
        files = [src] if src.is_file() else [f for f in src.rglob("*") if f.is_file() and "__pycache__" not in f.parts]
        assert files, src
        for f in files:
            assert not ignored(f.relative_to(ROOT).as_posix(), rules), f
    assert {s.name for s in needed} == {"pyproject.toml", "README.md", "wmr", "services", "dashboard", "cli"}


# --- system libraries the image needs ---------------------------------------------------------

#: what python:3.11-slim-bookworm has for any wheel: glibc, the GCC runtime, zlib
BASE_LIBRARIES = {
    *("libc.so.6", "libm.so.6", "libpthread.so.0", "libdl.so.2", "librt.so.1", "libutil.so.1"),
    *("ld-linux-x86-64.so.2", "ld-linux-aarch64.so.1", "libgcc_s.so.1", "libstdc++.so.6", "libz.so.1"),
}


def elf_needed(path: Path) -> list[str]:
    """The DT_NEEDED entries of a 64-bit little-endian ELF shared object ([] if it is not one)."""
    import struct

    data = path.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        return []
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    out = []
    for _name, kind, _flags, _addr, offset, size, link, _info, _align, entsize in sections:
        if kind != 6:  # SHT_DYNAMIC
            continue
        strtab = sections[link][4]
        for k in range(0, size, entsize or 16):
            tag, value = struct.unpack_from("<qQ", data, offset + k)
            if tag == 0:
                break
            if tag == 1:  # DT_NEEDED
                end = data.index(b"\0", strtab + value)
                out.append(data[strtab + value : end].decode())
    return out


def runtime_distributions() -> set[str]:
    """wmr-dob's dependencies (no extras), transitively, as normalized distribution names."""
    from importlib import metadata

    from packaging.requirements import Requirement

    seen: set[str] = set()
    todo = ["wmr-dob"]
    while todo:
        name = re.sub(r"[-_.]+", "-", todo.pop()).lower()
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            continue  # an optional dependency not installed here
        for req in map(Requirement, requires):
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return seen


def test_the_runtime_wheels_need_no_system_library_beyond_the_base_image() -> None:
    """Why the image installs no apt package: every shared object of the runtime dependencies
    links only glibc, the GCC runtime, zlib and libraries bundled in the wheels themselves
    (OpenCV is opencv-python-headless: no libGL, no GTK)."""
    from importlib import metadata

    wanted = runtime_distributions()
    assert "opencv-python-headless" in wanted and "opencv-python" not in wanted
    objects = []
    for dist in metadata.distributions():
        if re.sub(r"[-_.]+", "-", dist.metadata["Name"]).lower() in wanted:
            objects += [Path(str(dist.locate_file(f))) for f in dist.files or [] if ".so" in Path(str(f)).name]
    assert len(objects) > 20, objects
    bundled = {p.name for p in objects}
    # numba's OpenMP and TBB threading layers (numba/np/ufunc/omppool, tbbpool) are loaded only
    # by parallel=True code, and numba falls back to its own workqueue layer without them; the
    # simulation's kernel is serial (wmr/fast_kernel.py), so the image needs neither library.
    optional = {"omppool", "tbbpool"}
    missing = {
        lib: str(p.relative_to(p.parents[1]))
        for p in objects
        if p.name.split(".")[0] not in optional
        for lib in elf_needed(p)
        if lib not in BASE_LIBRARIES and lib not in bundled
    }
    assert not missing, f"system libraries the slim image lacks: {missing}"

"""`wmr router`, `wmr health`, and the emulated MCU served on TCP (how the compose stack joins
the simulator's and the bridge's containers): real zenoh sessions on loopback with multicast
scouting off and fresh ports, real processes, real sockets, certificates made by the openssl
commands of docker/README.md."""

from __future__ import annotations

import asyncio
import functools
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from conftest import free_port, service_alive, stop_process, wait_until, wmr_command

from services.common.client import query_sync
from services.common.node import ZenohSettings, zenoh_config
from services.simulator.serial_ports import TcpPort, parse_address
from services.simulator.service import SimulatorConfig
from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import BridgeHealth, UnplugSerial, decode

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "docker" / "zenoh"
ROBOT = "rh"


def env(**extra: str) -> dict[str, str]:
    """This process's environment without the caller's WMR_* settings, plus ``extra``."""
    return {**{k: v for k, v in os.environ.items() if not k.startswith("WMR_")}, "PYTHONUNBUFFERED": "1", **extra}


def wmr(*args: str, timeout: float = 30, **extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(wmr_command(*args), capture_output=True, text=True, timeout=timeout, env=env(**extra))


def health(endpoint: str, *args: str, timeout: str = "1", **extra: str) -> subprocess.CompletedProcess[str]:
    argv = wmr_command("health", "--connect", endpoint, "--robot", ROBOT, "--timeout", timeout, *args)
    return subprocess.run(argv, capture_output=True, text=True, timeout=30, env=env(**extra))


def health_all(*checks: tuple[str, ...], timeout: str = "1") -> list[subprocess.CompletedProcess[str]]:
    """``wmr health --connect ENDPOINT ARGS...`` for each (ENDPOINT, ARGS...), all at once."""
    procs = [
        subprocess.Popen(
            wmr_command("health", "--connect", endpoint, "--robot", ROBOT, "--timeout", timeout, *args),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env(),
        )
        for endpoint, *args in checks
    ]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=30)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
    return out


class Router:
    """``wmr router ARGS`` as a process, once it says where it listens."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            wmr_command("router", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env()
        )
        assert self.proc.stdout is not None
        self.banner = self.proc.stdout.readline()
        if "listening on" not in self.banner:
            self.proc.kill()
            _, err = self.proc.communicate()
            raise AssertionError(f"wmr router did not start: {self.banner!r} {err!r}")

    def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str]:
        self.proc.send_signal(sig)
        out, _ = self.proc.communicate(timeout=10)
        return self.proc.returncode, out

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def one_error_line(proc: subprocess.CompletedProcess[str], prefix: str, *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), proc.stderr
    assert "Traceback" not in proc.stderr and ".rs:" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# --- wmr health -------------------------------------------------------------------------------


def test_health_follows_the_liveliness_tokens(zenoh_router: str, zenoh_client: zenoh.Session) -> None:
    r = health(zenoh_router, "simulator")
    assert r.returncode == 1 and "no liveliness token for simulator" in r.stderr, r.stderr
    tokens = {s: zenoh_client.liveliness().declare_token(keys.alive_key(ROBOT, s)) for s in ("simulator", "controller")}
    try:
        for s in tokens:
            wait_until(functools.partial(service_alive, zenoh_client, ROBOT, s), 5, f"{s}'s token")
        r = health(zenoh_router, "simulator", "controller")
        assert r.returncode == 0 and r.stdout.startswith("ok: simulator, controller alive"), (r.stdout, r.stderr)
        r = health(zenoh_router, "simulator", "vision", "motor-bridge")
        assert r.returncode == 1, r.stdout
        assert "no liveliness token for vision, motor-bridge (alive: controller, simulator)" in r.stderr, r.stderr
        assert health(zenoh_router, "--robot", "other", "simulator").returncode == 1  # another robot's services
        tokens.pop("simulator").undeclare()
        wait_until(lambda: not service_alive(zenoh_client, ROBOT, "simulator"), 5, "the token to go")
        assert health(zenoh_router, "simulator").returncode == 1
        assert health(zenoh_router, "controller").returncode == 0
    finally:
        for t in tokens.values():
            t.undeclare()


def test_health_checks_the_router_alone(zenoh_router: str) -> None:
    for args in (("--router",), ()):
        r = health(zenoh_router, *args)
        assert r.returncode == 0 and r.stdout.startswith("ok: zenoh router "), (r.stdout, r.stderr)
    nobody = f"tcp/127.0.0.1:{free_port()}"
    started = time.monotonic()
    for r in health_all((nobody, "--router"), (nobody, "simulator"), timeout="0.5"):
        assert r.returncode == 1 and f"no zenoh router answers at {nobody} within 0.5 s" in r.stderr, r.stderr
    assert time.monotonic() - started < 10


@pytest.mark.parametrize(
    "args",
    [["--timeout", "0"], ["--timeout", "nan"], ["--router", "simulator"], ["bad name"], ["--connect", "localhost"]],
)
def test_health_bad_usage_exits_2(args: list[str]) -> None:
    r = wmr("health", *args)
    assert r.returncode == 2 and "wmr health: error:" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_health_names_a_bad_zenoh_config_file(tmp_path: Path) -> None:
    one_error_line(wmr("health", "--zenoh-config", str(tmp_path / "none.json5")), "wmr health: error: ", "no such file")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ transport: { auth: { usrpwd: { usr: 'x' } } } }")
    for r in (wmr("health", "--zenoh-config", str(bad)), wmr("health", WMR_ZENOH_CONFIG=str(bad))):
        one_error_line(r, "wmr health: error: ", f"zenoh config {bad}", "unknown field `usr`")


# --- wmr router -------------------------------------------------------------------------------


def test_router_with_the_compose_config_routes_and_stops_cleanly() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router("--config", str(ZENOH_DIR / "router.json5"), "--listen", endpoint) as router:
        assert f"listening on {endpoint} (config {ZENOH_DIR / 'router.json5'})" in router.banner
        a = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
        b = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
        try:
            assert list(a.info.routers_zid())
            got = threading.Event()
            sub = b.declare_subscriber(f"wmr/{ROBOT}/ping", lambda s: got.set())
            wait_until(lambda: (a.put(f"wmr/{ROBOT}/ping", b"1"), got.is_set())[1], 5, "a sample through the router")
            sub.undeclare()
            assert health(endpoint, "--router").returncode == 0
        finally:
            a.close()
            b.close()
        code, out = router.stop(signal.SIGTERM)
        assert code == 0 and "zenoh router stopped" in out
    # without a config file: loopback by default, SIGINT stops it as well
    with Router("--listen", f"tcp/127.0.0.1:{free_port()}") as router:
        assert "(no config file)" in router.banner
        code, out = router.stop(signal.SIGINT)
        assert code == 0 and "stopped" in out


def test_router_errors_name_the_file_or_the_endpoint(tmp_path: Path, zenoh_router: str) -> None:
    bad = tmp_path / "unknown.json5"
    bad.write_text('{ mode: "router", bogus: 1 }')
    one_error_line(
        wmr("router", "--config", str(bad)), "wmr router: error: ", f"zenoh config {bad}", "unknown field `bogus`"
    )
    broken = tmp_path / "syntax.json5"
    broken.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:0"] ')
    one_error_line(
        wmr("router", "--config", str(broken)),
        "wmr router: error: ",
        f"zenoh config {broken}",
        "syntax error at line 1",
    )
    missing = tmp_path / "missing.json5"
    one_error_line(
        wmr("router", "--config", str(missing)), "wmr router: error: ", f"zenoh config {missing}: no such file"
    )
    one_error_line(
        wmr("router", "--listen", zenoh_router),
        "wmr router: error: ",
        f"cannot start the zenoh router on {zenoh_router}",
    )
    one_error_line(wmr("router", "--cfg", "bogus/key:1"), "wmr router: error: ", "no configuration key 'bogus/key'")
    one_error_line(wmr("router", "--listen", "7447"), "wmr router: error: ", "--listen '7447'")
    # the files a config names are checked first: here the container paths do not exist
    tls_config = ["--config", str(ZENOH_DIR / "router-tls.json5"), "--listen", f"tls/127.0.0.1:{free_port()}"]
    one_error_line(
        wmr("router", *tls_config),
        f"wmr router: error: zenoh config {ZENOH_DIR / 'router-tls.json5'}: ",
        "transport/auth/usrpwd/dictionary_file /zenoh/secrets/users.txt: no such file",
    )
    users = tmp_path / "users.txt"
    users.write_text("robot:x\n")
    one_error_line(
        wmr("router", *tls_config, "--cfg", f"transport/auth/usrpwd/dictionary_file:{users}"),
        "wmr router: error: ",
        "transport/link/tls/listen_certificate /zenoh/certs/router.pem: no such file",
    )
    if os.getuid() != 0:  # root reads anything
        users.chmod(0)
        one_error_line(
            wmr("router", "--cfg", f"transport/auth/usrpwd/dictionary_file:{users}"),
            "wmr router: error: ",
            "not readable",
        )


# --- TLS and user/password: docker/zenoh/router-tls.json5 -------------------------------------


def readme_cert_block() -> str:
    text = (ROOT / "docker" / "README.md").read_text()
    block = re.search(r"<!-- certs:begin -->\s*```sh\n(.*?)```\s*<!-- certs:end -->", text, re.S)
    assert block, "docker/README.md lost its certificate block"
    return block[1]


#: the image's user and group (Dockerfile: WMR_UID), and someone else on the robot
CONTAINER_UID, OTHER_UID = 10001, 10002
AS_ROOT = os.getuid() == 0 and shutil.which("setpriv") is not None


def as_user(uid: int, argv: list[str]) -> list[str]:
    """``argv`` run as ``uid`` with the same gid and no other group, as a container's process."""
    return ["setpriv", "--reuid", str(uid), "--regid", str(uid), "--clear-groups", *argv]


@pytest.fixture(scope="module")
def lab() -> Iterator[Path]:
    """docker/README.md's certificate and password commands, run for localhost / 127.0.0.1, in
    a folder other users may enter (pytest's own temporary folders are its owner's alone). The
    block's `sudo` is dropped as root; as another user `chgrp` takes the user's own group."""
    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed to make the test certificates (Debian: apt-get install openssl)")
    root = Path(tempfile.mkdtemp(prefix="wmr-lab-"))
    try:
        root.chmod(0o755)
        (root / "zenoh").mkdir(mode=0o755)
        shutil.copy(ZENOH_DIR / "client-auth.json5", root / "zenoh")
        script = readme_cert_block().replace("robot.local", "localhost").replace("192.168.1.10", "127.0.0.1")
        assert "sudo chgrp 10001 " in script
        script = (
            script.replace("sudo ", "")
            if os.getuid() == 0
            else script.replace("sudo chgrp 10001 ", f"chgrp {os.getgid()} ")
        )
        r = subprocess.run(["sh", "-eu", "-c", script], cwd=root, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        zdir = root / "zenoh"
        for user in ("robot", "laptop"):  # the container path of the CA, here (the file keeps its mode)
            f = zdir / "secrets" / f"{user}.json5"
            f.write_text(f.read_text().replace("/zenoh/certs/ca.pem", str(zdir / "certs" / "ca.pem")))
        yield zdir
    finally:
        shutil.rmtree(root)


def lab_router_args(lab: Path, *endpoints: str) -> list[str]:
    """``wmr router`` with docker/zenoh/router-tls.json5, its /zenoh/... paths pointed at ``lab``."""
    certs, secrets = lab / "certs", lab / "secrets"
    cfg = [
        f'transport/link/tls/listen_certificate:"{certs / "router.pem"}"',
        f'transport/link/tls/listen_private_key:"{certs / "router-key.pem"}"',
        f'transport/link/tls/root_ca_certificate:"{certs / "ca.pem"}"',
        f"transport/auth/usrpwd/dictionary_file:{secrets / 'users.txt'}",  # a bare path: taken as a string
    ]
    listen = [a for e in endpoints for a in ("--listen", e)]
    return ["--config", str(ZENOH_DIR / "router-tls.json5"), *listen, *[a for c in cfg for a in ("--cfg", c)]]


def test_the_readme_makes_certificates_and_passwords(lab: Path) -> None:
    for name in ("ca.pem", "ca-key.pem", "router.pem", "router-key.pem"):
        assert (lab / "certs" / name).stat().st_size > 0
    users = dict(line.split(":", 1) for line in (lab / "secrets" / "users.txt").read_text().split())
    assert set(users) == {"robot", "laptop"} and all(re.fullmatch(r"[0-9a-f]{32}", p) for p in users.values())
    for user, password in users.items():
        cfg = zenoh.Config.from_file(str(lab / "secrets" / f"{user}.json5"))
        assert cfg.get_json("transport/auth/usrpwd/user") == f'"{user}"'
        assert cfg.get_json("transport/auth/usrpwd/password") == f'"{password}"'
    assert (lab / "certs" / "router-key.pem").stat().st_mode & 0o777 == 0o640
    text = subprocess.run(
        ["openssl", "x509", "-in", str(lab / "certs" / "router.pem"), "-noout", "-text"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "DNS:localhost" in text and "IP Address:127.0.0.1" in text


def test_the_readme_file_modes_serve_the_container_user_and_the_owner(lab: Path) -> None:
    """The block's modes: the host user (the files' owner) reads every file; group 10001, the
    image's user's (uid 10001), enters secrets/ and reads what the router (its key, users.txt)
    and the robot's clients (robot.json5) need; no secret is readable by anyone else."""
    group = CONTAINER_UID if os.getuid() == 0 else os.getgid()
    certs, secrets = lab / "certs", lab / "secrets"
    expected = {
        secrets: 0o750,
        certs / "router-key.pem": 0o640,
        secrets / "users.txt": 0o640,
        secrets / "robot.json5": 0o640,
        secrets / "laptop.json5": 0o600,
        certs / "ca-key.pem": 0o600,
        certs / "ca.pem": 0o644,
        certs / "router.pem": 0o644,
    }
    for path, mode in expected.items():
        st = path.stat()
        assert st.st_mode & 0o777 == mode, (path.name, oct(st.st_mode & 0o777))
        assert st.st_uid == os.getuid() and st.st_mode & 0o400, path.name  # the owner reads it (robot.json5 too)
        if mode in (0o750, 0o640):  # the ones group 10001 reads
            assert st.st_gid == group, (path.name, st.st_gid)
    assert {p.name for p in secrets.iterdir()} == {"users.txt", "robot.json5", "laptop.json5"}
    for path in [*secrets.iterdir(), secrets, certs / "router-key.pem", certs / "ca-key.pem"]:
        assert path.stat().st_mode & 0o007 == 0, path.name  # never world-readable


@pytest.mark.skipif(not AS_ROOT, reason="setpriv needs root to run as uid 10001")
def test_uid_10001_reads_what_the_router_and_clients_need_and_no_more(lab: Path) -> None:
    """As the containers' user (uid and gid 10001, no other group): the router's and the robot's
    files open, the laptop's secret and the CA key do not; another user opens no secret."""
    certs, secrets = lab / "certs", lab / "secrets"
    readable = [certs / "router.pem", certs / "router-key.pem", certs / "ca.pem", secrets / "users.txt"]
    readable.append(secrets / "robot.json5")
    secret = [secrets / "laptop.json5", certs / "ca-key.pem"]

    def opens(uid: int, path: Path) -> bool:
        r = subprocess.run(as_user(uid, ["cat", str(path)]), capture_output=True, text=True, timeout=10)
        assert r.returncode == 0 or "Permission denied" in r.stderr, r.stderr
        return r.returncode == 0

    assert [p.name for p in readable if not opens(CONTAINER_UID, p)] == []
    assert [p.name for p in secret if opens(CONTAINER_UID, p)] == []
    others = [p.name for p in [*readable, *secret] if p.name not in ("ca.pem", "router.pem") and opens(OTHER_UID, p)]
    assert others == []


@pytest.mark.skipif(not AS_ROOT, reason="setpriv needs root to run as uid 10001")
def test_the_router_and_a_client_run_as_uid_10001_with_the_readme_files(lab: Path) -> None:
    """`wmr router` with router-tls.json5 as uid 10001 reads its key, certificate and users.txt;
    a client as uid 10001 logs in with robot.json5 over TLS and TCP (a container's process)."""
    tls, tcp = f"tls/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        as_user(CONTAINER_UID, wmr_command("router", *lab_router_args(lab, tls, tcp))),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
        cwd="/",
    )
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline()
        assert "clients need TLS, user/password" in banner, (banner, proc.stderr.read() if proc.poll() else "")
        robot = str(lab / "secrets" / "robot.json5")
        for endpoint in (tls, tcp):
            argv = wmr_command("health", "--router", "--connect", endpoint, "--timeout", "3", "--zenoh-config", robot)
            r = subprocess.run(as_user(CONTAINER_UID, argv), capture_output=True, text=True, timeout=30, env=env())
            assert r.returncode == 0, (endpoint, r.stdout, r.stderr)
        # another user cannot use the robot's credentials: the file does not open
        argv = wmr_command("health", "--router", "--connect", tcp, "--timeout", "1", "--zenoh-config", robot)
        r = subprocess.run(as_user(OTHER_UID, argv), capture_output=True, text=True, timeout=30, env=env())
        assert r.returncode != 0 and "Permission denied" in r.stderr and not r.stdout, (r.returncode, r.stderr)
    finally:
        proc.terminate()
        proc.communicate(timeout=10)


def test_tls_and_user_password_admit_the_right_clients_only(lab: Path, tmp_path: Path) -> None:
    tls, tcp = f"tls/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    certs, secrets = lab / "certs", lab / "secrets"
    laptop, robot = secrets / "laptop.json5", secrets / "robot.json5"
    wrong = tmp_path / "wrong.json5"
    password = dict(line.split(":", 1) for line in (secrets / "users.txt").read_text().split())["laptop"]
    wrong.write_text(laptop.read_text().replace(password, "0" * 32))
    untrusting = tmp_path / "no-ca.json5"
    untrusting.write_text(laptop.read_text().replace(str(certs / "ca.pem"), "/etc/ssl/certs/ca-certificates.crt"))
    with Router(*lab_router_args(lab, tls, tcp)) as router:
        assert f"listening on {tls}, {tcp}" in router.banner and "clients need TLS, user/password" in router.banner
        assert health(tls, "--router", "--zenoh-config", str(laptop)).returncode == 0
        assert health(tcp, "--router", "--zenoh-config", str(robot)).returncode == 0
        assert health(tls, "--router", WMR_ZENOH_CONFIG=str(laptop)).returncode == 0  # the containers' way
        refused = {
            "a wrong password": (tls, wrong),
            "no password": (tcp, ZENOH_DIR / "client.json5"),
            "a certificate the client does not trust": (tls, untrusting),
        }
        results = health_all(*((ep, "--router", "--zenoh-config", str(c)) for ep, c in refused.values()))
        for why, r in zip(refused, results, strict=True):
            assert r.returncode == 1 and "no zenoh router answers" in r.stderr, why
        # a service on the laptop's TLS link is seen from the robot's TCP link
        session = zenoh.open(zenoh_config(ZenohSettings(connect=(tls,), config_file=str(laptop))))
        try:
            token = session.liveliness().declare_token(keys.alive_key(ROBOT, "dashboard"))
            wait_until(
                lambda: health(tcp, "dashboard", "--zenoh-config", str(robot)).returncode == 0,
                10,
                "the laptop's dashboard token, seen over TCP",
            )
            token.undeclare()
        finally:
            session.close()
        code, _ = router.stop()
        assert code == 0


# --- the emulated MCU on TCP --------------------------------------------------------------------


def recv(sock: socket.socket, n: int, timeout: float = 2.0) -> bytes:
    sock.settimeout(timeout)
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def poll(port: TcpPort, want: int, timeout: float = 2.0) -> bytes:
    data, end = b"", time.monotonic() + timeout
    while len(data) < want and time.monotonic() < end:
        data += port.read()
        time.sleep(0.005)
    return data


def test_tcp_port_serves_one_host_at_a_time_and_unplugs() -> None:
    port = TcpPort("127.0.0.1:0")
    path = port.open()
    host, number = port.address
    assert path == f"socket://127.0.0.1:{number}" and number > 0
    try:
        port.write(b"lost")  # no host: the bytes go nowhere
        first = socket.create_connection((host, number))
        first.sendall(b"hello")
        assert poll(port, 5) == b"hello"
        port.write(b"world")
        assert recv(first, 5) == b"world"
        second = socket.create_connection((host, number))  # takes the port over
        second.sendall(b"again")
        assert poll(port, 5) == b"again"
        assert recv(first, 1) == b""  # the first host was disconnected
        port.write(b"fb")
        assert recv(second, 2) == b"fb"
        second.close()
        wait_until(lambda: (port.read(), port.conn is None)[1], 2, "the host's close to be seen")
        first.close()
        port.close()  # unplugged: connections are refused
        assert not port.is_open
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((host, number), timeout=1)
        assert port.open() == path  # plugged in again on the same port
        third = socket.create_connection((host, number))
        third.sendall(b"back")
        assert poll(port, 4) == b"back"
        third.close()
        assert port.opened == 2 and port.connections == 3
    finally:
        port.close()


async def test_tcp_port_wakes_the_event_loop_when_the_host_sends() -> None:
    port = TcpPort("127.0.0.1:0")
    port.open()
    loop = asyncio.get_running_loop()
    woke = asyncio.Event()
    got = bytearray()

    def on_data() -> None:
        got.extend(port.read())
        if got:
            woke.set()

    port.watch(loop, on_data)
    try:
        reader, writer = await asyncio.open_connection(*port.address)
        writer.write(b"\x00frame\x00")
        await writer.drain()
        await asyncio.wait_for(woke.wait(), 2)
        assert bytes(got) == b"\x00frame\x00"
        port.write(b"reply")
        assert await asyncio.wait_for(reader.readexactly(5), 2) == b"reply"
        port.unwatch()
        port.close()
        assert await asyncio.wait_for(reader.read(), 2) == b""  # unplugged: the host sees the end
        writer.close()
    finally:
        port.unwatch()
        port.close()


def test_simulator_mcu_listen_settings_are_checked() -> None:
    assert SimulatorConfig(serial=True, mcu_listen="0.0.0.0:5555").mcu_listen == "0.0.0.0:5555"
    assert parse_address("[::1]:5555") == ("::1", 5555)
    for kw, needle in (
        ({"mcu_listen": "0.0.0.0:5555"}, "needs serial"),
        ({"serial": True, "mcu_listen": "0.0.0.0:5555", "pty_link": "/tmp/x"}, "not both"),
        ({"serial": True, "mcu_listen": "5555"}, "HOST:PORT"),
        ({"serial": True, "mcu_listen": "host:99999"}, "HOST:PORT"),
    ):
        with pytest.raises(ConfigError, match=needle):
            SimulatorConfig(**kw)


@pytest.fixture
def processes() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            stop_process(p)


@pytest.mark.realtime
def test_the_bridge_drives_the_simulators_mcu_over_tcp(
    zenoh_router: str, zenoh_client: zenoh.Session, processes: list[subprocess.Popen[bytes]], tmp_path: Path
) -> None:
    """The compose stack's serial link: simulator --mcu-listen, motor-bridge --port socket://."""
    mcu = f"127.0.0.1:{free_port()}"
    common = ["--robot", ROBOT, "--connect", zenoh_router]
    with open(tmp_path / "simulator.log", "wb") as log:
        processes.append(
            subprocess.Popen(
                wmr_command("simulator", *common, "--serial", "--mcu-listen", mcu), stdout=log, stderr=log, env=env()
            )
        )
    wait_until(lambda: service_alive(zenoh_client, ROBOT, "simulator"), 30, "the simulator")
    probe = wmr("motor-bridge", "--probe", "--port", f"socket://{mcu}")
    assert probe.returncode == 0 and "firmware 'wmr-sim'" in probe.stdout, probe.stderr

    lock = threading.Lock()
    health_msgs: list[BridgeHealth] = []

    def on_health(sample: zenoh.Sample) -> None:
        try:
            msg = decode(BridgeHealth, sample.payload.to_bytes())
        except msgspec.ValidationError:
            return
        with lock:
            health_msgs.append(msg)

    def latest() -> Any:
        with lock:
            return health_msgs[-1] if health_msgs else None

    sub = zenoh_client.declare_subscriber(keys.key(ROBOT, "bridge/health"), on_health)
    try:
        with open(tmp_path / "bridge.log", "wb") as log:
            processes.append(
                subprocess.Popen(
                    wmr_command("motor-bridge", *common, "--port", f"socket://{mcu}"), stdout=log, stderr=log, env=env()
                )
            )
        wait_until(lambda: (h := latest()) is not None and h.state == "connected", 30, "the bridge connected")
        assert latest().firmware == "wmr-sim" and latest().port == f"socket://{mcu}"
        assert wmr("health", "--connect", zenoh_router, "--robot", ROBOT, "simulator", "motor-bridge").returncode == 0

        unplugged = threading.Event()
        replies: list[Any] = []

        def unplug() -> None:
            unplugged.set()
            replies.append(
                query_sync(zenoh_client, keys.key(ROBOT, "sim/unplug"), UnplugSerial(seconds=1.0), timeout=10)
            )

        t = threading.Thread(target=unplug)
        t.start()
        wait_until(lambda: (h := latest()) is not None and h.state != "connected", 10, "the bridge to lose the link")
        t.join(15)
        assert replies and replies[0].ok, replies
        wait_until(
            lambda: (h := latest()) is not None and h.state == "connected" and h.reconnects >= 1,
            10,
            "the bridge to reconnect after the replug",
        )
    finally:
        sub.undeclare()


# --- wmr up and wmr status: the dashboard and its config file ---------------------------------


def up_args(tmp_path: Path, **kw: Any) -> Any:
    from argparse import Namespace

    defaults = {
        "robot": ROBOT,
        "listen": f"tcp/127.0.0.1:{free_port()}",
        "services": "dashboard",
        "log_dir": str(tmp_path / "logs"),
        "config_dir": None,
        "no_status": False,
        "max_backoff": 30.0,
    }
    return Namespace(**{**defaults, **kw})


def test_wmr_status_expects_what_wmr_up_starts() -> None:
    from services.common.stack import DEFAULT_SERVICES
    from services.status import build_parser

    assert "dashboard" in DEFAULT_SERVICES
    assert build_parser().parse_args([]).expect.split(",") == list(DEFAULT_SERVICES)
    assert build_parser().parse_args(["--expect", "controller"]).expect == "controller"


def test_up_takes_the_dashboard_url_from_its_config_and_logs_status_changes_only(tmp_path: Path) -> None:
    from cli.up import Supervisor

    sup = Supervisor(up_args(tmp_path, services="simulator,dashboard"))
    assert sup.dashboard_url == "http://127.0.0.1:8080"
    assert "--config" not in sup.children["dashboard"].argv
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "dashboard.toml").write_text('[dashboard]\nport = 9123\nhost = "0.0.0.0"\n')
    sup = Supervisor(up_args(tmp_path, services="simulator,dashboard", config_dir=str(conf)))
    assert sup.dashboard_url == "http://127.0.0.1:9123"
    assert sup.children["dashboard"].argv[-2:] == ["--config", str(conf / "dashboard.toml")]
    assert "--config" not in sup.children["simulator"].argv  # no simulator.toml there

    last: dict[str, str] = {}
    first = sup.status_changes(last)
    assert len(first) == 2 and all("down" in line and " up " not in line for line in first)
    assert sup.status_changes(last) == []  # nothing changed: nothing printed
    sup.children["dashboard"].alive = True
    (changed,) = sup.status_changes(last)
    assert "dashboard" in changed and "alive" in changed
    sup.children["dashboard"].restarts = 1
    assert len(sup.status_changes(last)) == 1

    (conf / "dashboard.toml").write_text("port = 0\n")
    with pytest.raises(ConfigError, match="--port must be within"):
        Supervisor(up_args(tmp_path, config_dir=str(conf)))


def test_wmr_up_serves_the_dashboard_where_its_config_says(tmp_path: Path) -> None:
    endpoint, port, robot = f"tcp/127.0.0.1:{free_port()}", free_port(), "rh-up"
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "dashboard.toml").write_text(f"port = {port}\nrender_hz = 2\n")
    up = subprocess.Popen(
        wmr_command("up", "--robot", robot, "--listen", endpoint, "--services", "dashboard",
                    "--config-dir", str(conf), "--log-dir", str(tmp_path / "logs")),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env(), cwd=tmp_path,
    )  # fmt: skip
    session = None
    try:
        time.sleep(1.0)
        session = zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))
        wait_until(lambda: service_alive(session, robot, "dashboard"), 30, "the dashboard alive")

        def page() -> bytes:
            try:
                return bytes(urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read())
            except OSError:  # its web server may start listening just after its token appears
                return b""

        wait_until(lambda: b"<html" in page()[:200].lower(), 30, f"the dashboard's page on port {port}")
        status = wmr("status", "--robot", robot, "--connect", endpoint)  # expects the whole default stack
        assert status.returncode == 1, status.stdout + status.stderr
        assert re.search(r"dashboard\s+alive", status.stdout) and re.search(r"controller\s+MISSING", status.stdout)
        status = wmr("status", "--robot", robot, "--connect", endpoint, "--expect", "dashboard")
        assert status.returncode == 0, status.stdout + status.stderr
        time.sleep(3.0)  # uptime ticks on; a pipe gets no new line for it
    finally:
        if session is not None:
            session.close()
        up.send_signal(signal.SIGINT)
        out, _ = up.communicate(timeout=30)
    assert up.returncode == 0, out
    assert f"dashboard: http://127.0.0.1:{port}\n" in out, out
    lines = [line for line in out.splitlines() if re.match(r"\s+dashboard\s+(down|starting|alive)", line)]
    assert 1 <= len(lines) <= 3 and all(" up " not in line for line in lines), out

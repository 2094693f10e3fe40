"""docker/compose.yaml started for real: the image built with no registry, the `sim` profile
brought up under Compose v2's own binary, checked from the host, killed, restarted, torn down.

No Docker engine is needed: Debian's podman serves the Docker API (docker/podman/host.sh, the
recipe and the reasons for each setting in docker/README.md). `make compose-test` runs this
module alone (marker `compose`, left out of `make test`). Where no container runtime can start,
every test skips and says why; with WMR_COMPOSE_REQUIRED=1 (CI) that is a failure instead.

The tests share one stack, in file order: healthy, reachable, tracking, restarted, its
recording kept across `down`/`up`, and finally `down -v` leaving nothing. The figures (build,
start, restart times, the live run inside and outside containers) are written to
runs/compose-test/figures.json and printed at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Tap, free_port, wait_until

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
HOST_SH = DOCKER / "podman" / "host.sh"
IMAGE = "localhost/wmr-dob:latest"
SIMAVR_IMAGE = "localhost/wmr-dob:simavr"  # the Dockerfile's simavr target (docker/compose.simavr.yaml)
ROBOT = "compose"  # WMR_ROBOT: not "sim", whose runs other stacks on this machine may persist
SIM = {"router", "simulator", "camera-sim", "vision", "motor-bridge", "controller", "dashboard"}
FIGURES_FILE = ROOT / "runs" / "compose-test" / "figures.json"
# The live run, the same inside and outside containers: a circle with the realistic
# disturbances, measured after the estimator has settled (as the README's live figures).
LIVE = ["--trajectory", "circle", "--disturbance", "realistic", "--duration", "30", "--settle", "15"]

pytestmark = [pytest.mark.compose, pytest.mark.timeout(900)]

FIGURES: dict[str, Any] = {}


def poll(cond: Any, timeout: float, what: str) -> None:
    """wait_until for conditions that run a process (podman, compose, wmr health): once a
    second, not every 50 ms, so that waiting does not take a core from the stack."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(1.0)
    raise AssertionError(f"timed out waiting for {what}")


def unavailable(reason: str) -> None:
    """No container runtime here: skip, or fail where CI requires the stack."""
    if os.environ.get("WMR_COMPOSE_REQUIRED") == "1":
        pytest.fail(f"WMR_COMPOSE_REQUIRED=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def run(
    cmd: list[str], timeout: float, env: dict[str, str] | None = None, **kw: Any
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, **kw)


def compose_binary() -> Path:
    """Compose v2's own binary, shipped by the compose-go dev extra (as tests/test_docker.py)."""
    import compose  # type: ignore[import-untyped]

    return Path(compose.__file__).parent / "docker-compose"


def podman_env() -> dict[str, str]:
    return {
        **os.environ,
        "CONTAINERS_CONF": os.environ.get("CONTAINERS_CONF", str(DOCKER / "podman" / "containers.conf")),
    }


def podman(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return run(["podman", *args], timeout, env=podman_env())


# --- the host: packages, images, the API socket ---------------------------------------------


@pytest.fixture(scope="module")
def host(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """Images built (cached in podman's store) and podman's Docker API on a socket of our own."""
    if shutil.which("podman") is None:
        unavailable("podman is not installed (docker/podman/host.sh install, as root)")
    info = podman("info", "--format", "{{.Host.OCIRuntime.Name}}")
    if info.returncode != 0:
        unavailable(f"podman cannot run here: {info.stderr.strip()[-300:]}")
    if not compose_binary().is_file():
        pytest.fail(f"{compose_binary()}: Compose's binary is missing (pip install -e '.[dev]')")
    for step in ("base", "build"):
        t = time.monotonic()
        done = run(["bash", str(HOST_SH), step], 900, env=podman_env())
        FIGURES[f"{step}_s"] = round(time.monotonic() - t, 1)
        if done.returncode != 0:
            if step == "base" and os.geteuid() != 0:
                unavailable(f"the base image needs debootstrap as root: {done.stderr.strip()[-300:]}")
            pytest.fail(f"host.sh {step} failed:\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}", pytrace=False)
    probe = podman("run", "--rm", "--network", "none", IMAGE, "wmr", "--help", timeout=120)
    if probe.returncode != 0:
        unavailable(f"no container can start here: {probe.stderr.strip()[-500:]}")
    size = podman("image", "inspect", "--format", "{{.Size}}", IMAGE)
    FIGURES["image_size_mb"] = round(int(size.stdout.strip()) / 1e6)
    folder = tmp_path_factory.mktemp("podman")
    project = f"wmr-ci-{uuid.uuid4().hex[:8]}"
    started = run(["bash", str(HOST_SH), "start", str(folder), project], 60, env=podman_env())
    if started.returncode != 0:
        run(["bash", str(HOST_SH), "stop", str(folder)], 60, env=podman_env())
        unavailable(f"podman's API service does not start: {started.stderr.strip()[-500:]}")
    try:
        yield {"socket": started.stdout.strip().splitlines()[-1], "project": project, "dir": folder}
    finally:
        run(["bash", str(HOST_SH), "stop", str(folder)], 60, env=podman_env())
        FIGURES_FILE.parent.mkdir(parents=True, exist_ok=True)
        FIGURES_FILE.write_text(json.dumps(FIGURES, indent=2) + "\n")
        print("\ncompose figures:", json.dumps(FIGURES), file=sys.stderr)


# --- the same live run outside containers: the reference -------------------------------------


def health(connect: str, *services: str) -> bool:
    done = run([sys.executable, "-m", "cli", "health", "--connect", connect, "--robot", ROBOT, *services], 30)
    return done.returncode == 0


def live_run(connect: str, out: Path) -> dict[str, Any]:
    done = run(
        [sys.executable, "-m", "cli", "experiment", "--live", "--robot", ROBOT, "--connect", connect, *LIVE,
         "--out", str(out), "-q", "--json"],
        180,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    metrics: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    assert metrics["finite"] is True and not metrics["interrupted"]
    metrics.update(latencies(out / "run.mcap"))
    return metrics


def latencies(mcap: Path) -> dict[str, float]:
    """From a live run's recording: how long the controller takes to answer. On its estimator
    it steps once per wheel state (the MCU's 100 Hz) on the pose estimated for that instant, so
    the latency that matters is wheel state → command: a command's stamp (when the controller
    computed it) minus the stamp of the newest wheel state before it (when the bridge published
    it), the first command after each state. Both stamps are this host's clock: containers
    share the kernel's. The camera's capture → arrival median is the run's `pose_latency_s`."""
    import bisect

    from services.common.recording import read_mcap
    from wmr import keys
    from wmr.messages import PoseMsg, WheelCommandMsg, WheelState, decode

    states: list[float] = []
    cmds: list[float] = []
    poses: list[tuple[float, float]] = []  #: (capture stamp, arrival at the recorder), both s
    for topic, log_ns, data in read_mcap(mcap):
        if topic == keys.key(ROBOT, "wheels/state"):
            states.append(decode(WheelState, data).stamp)
        elif topic == keys.key(ROBOT, "pose"):
            pose = decode(PoseMsg, data)
            if not pose.marker_lost:
                poses.append((pose.stamp, log_ns / 1e9))
        elif topic == keys.key(ROBOT, "wheels/cmd"):
            cmd = decode(WheelCommandMsg, data)
            if cmd.reason == "track":
                cmds.append(cmd.stamp)
    states.sort()
    answer: dict[int, float] = {}
    for t in sorted(cmds):
        i = bisect.bisect_right(states, t) - 1
        if i >= 0 and i not in answer:
            answer[i] = t - states[i]
    assert len(answer) > 100, f"{len(answer)} wheel states answered by a command in {mcap}"
    q = statistics.quantiles(answer.values(), n=100, method="inclusive")
    # pose -> wheel command: from the camera's capture to the first tracking command computed
    # after the pose was on the wire (its arrival at the recorder, a bound on its arrival at the
    # controller); the controller steps on wheel states, so this includes the wait for one
    cmds.sort()
    seen = []
    for captured, arrived in poses:
        i = bisect.bisect_left(cmds, arrived)
        if 0 < i < len(cmds):  # while the run tracks (poses before its start wait for it)
            seen.append(cmds[i] - captured)
    assert len(seen) > 100, f"{len(seen)} poses followed by a command in {mcap}"
    qp = statistics.quantiles(seen, n=100, method="inclusive")
    return {
        "state_to_cmd_p50_ms": round(1000 * q[49], 1), "state_to_cmd_p99_ms": round(1000 * q[98], 1),
        "pose_to_cmd_p50_ms": round(1000 * qp[49], 1), "pose_to_cmd_p99_ms": round(1000 * qp[98], 1),
    }  # fmt: skip


@pytest.fixture(scope="module")
def outside(host: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """`wmr up` with compose's config files (docker/config), the live run against it; before
    the containers start, so that the two runs never share the cores."""
    folder = tmp_path_factory.mktemp("outside")
    connect = f"tcp/127.0.0.1:{free_port()}"
    services = "simulator,camera-sim,vision,motor-bridge,controller,dashboard"
    # the controller's persisted run in a folder of this test's (never another stack's file);
    # the dashboard too, as in the containers, on a free port
    env = {**os.environ, "XDG_STATE_HOME": str(folder / "state")}
    with open(folder / "up.log", "wb") as log:
        up = subprocess.Popen(
            [sys.executable, "-m", "cli", "up", "--robot", ROBOT, "--listen", connect, "--services", services,
             "--config-dir", str(DOCKER / "config"), "--log-dir", str(folder / "logs"), "--no-status",
             "--dashboard-port", str(free_port())],
            stdout=subprocess.DEVNULL, stderr=log, stdin=subprocess.DEVNULL, env=env,
        )  # fmt: skip
    try:
        poll(lambda: up.poll() is None and health(connect, *services.split(",")), 120, "wmr up alive")
        metrics = live_run(connect, folder / "live")
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
    FIGURES["outside"] = pick(metrics)
    return metrics


def pick(metrics: dict[str, Any]) -> dict[str, Any]:
    keys_ = ("steady_rms_error_m", "rms_error_m", "pose_rate_hz", "pose_latency_s", "real_time_factor")
    out = {k: metrics[k] for k in keys_}
    out.update({k: v for k, v in metrics.items() if k.endswith("_ms")})
    return out


# --- the stack ----------------------------------------------------------------------------------


class Stack:
    def __init__(self, host: dict[str, Any], files: str = "compose.yaml") -> None:
        self.project = host["project"]
        self.dashboard_port = free_port()
        self.zenoh_port = free_port()
        self.connect = f"tcp/127.0.0.1:{self.zenoh_port}"
        clean = {k: v for k, v in os.environ.items() if not k.startswith(("WMR_", "COMPOSE_", "DOCKER_"))}
        self.env = {
            **clean,
            "DOCKER_HOST": host["socket"],
            "COMPOSE_PROFILES": "sim",
            "COMPOSE_FILE": files,  # relative to docker/, joined by ':'
            "WMR_SIMAVR_IMAGE": SIMAVR_IMAGE,
            "DOCKER_BUILDKIT": "0",  # never the default builder (it pulls BuildKit from a registry)
            "COMPOSE_BAKE": "false",
            "WMR_IMAGE": IMAGE,
            "WMR_ROBOT": ROBOT,
            "WMR_DASHBOARD_PORT": str(self.dashboard_port),
            "WMR_ZENOH_PORT": str(self.zenoh_port),
            "WMR_ZENOH_TLS_PORT": str(free_port()),
        }

    def __call__(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return run([str(compose_binary()), "-p", self.project, *args], timeout, env=self.env, cwd=DOCKER)

    def check(self, *args: str, timeout: float = 120) -> str:
        done = self(*args, timeout=timeout)
        assert done.returncode == 0, f"docker compose {' '.join(args)}:\n{done.stdout}\n{done.stderr}"
        return done.stdout

    def up(self, *services: str) -> float:
        """`up -d --wait`: returns once Compose sees every container healthy; the seconds it took."""
        t = time.monotonic()
        self.check("up", "-d", "--wait", "--wait-timeout", "300", "--no-build", "--pull", "never", *services,
                   timeout=330)  # fmt: skip
        return round(time.monotonic() - t, 1)

    def logs(self, service: str) -> str:
        done = self("logs", "--no-color", service)
        return done.stdout + done.stderr

    def keep_logs(self, folder: Path) -> None:
        """Every service's log into ``folder`` (before a teardown: what a failure left behind)."""
        folder.mkdir(parents=True, exist_ok=True)
        for service in self.ps():
            (folder / f"{service}.log").write_text(self.logs(service))

    def ps(self) -> dict[str, dict[str, Any]]:
        """`compose ps -a` by service: State, Health, ..."""
        text = self.check("ps", "-a", "--format", "json").strip()
        rows = json.loads(text) if text.startswith("[") else [json.loads(line) for line in text.splitlines() if line]
        return {row["Service"]: row for row in rows}

    def container(self, service: str) -> str:
        return self.check("ps", "-a", "-q", service).strip()

    def leftovers(self) -> dict[str, list[str]]:
        """Containers, networks and volumes of this project that podman still has."""
        label = f"label=com.docker.compose.project={self.project}"
        found = {
            "containers": podman("ps", "-a", "--filter", label, "--format", "{{.Names}}").stdout.split(),
            "networks": podman("network", "ls", "--filter", label, "--format", "{{.Name}}").stdout.split(),
            "volumes": podman("volume", "ls", "--filter", label, "--format", "{{.Name}}").stdout.split(),
        }
        # and by name, should a label be missing
        for kind, cmd in (("networks", ["network", "ls"]), ("volumes", ["volume", "ls"])):
            names = podman(*cmd, "--format", "{{.Name}}").stdout.split()
            found[kind] = sorted({*found[kind], *(n for n in names if n.startswith(self.project + "_"))})
        return found

    def remove_everything(self) -> None:
        self("down", "-v", "--remove-orphans", "--timeout", "5", timeout=180)
        left = self.leftovers()
        for name in left["containers"]:
            podman("rm", "-f", name)
        for name in left["networks"]:
            podman("network", "rm", "-f", name)
        for name in left["volumes"]:
            podman("volume", "rm", "-f", name)


@pytest.fixture(scope="module")
def stack(host: dict[str, Any], outside: dict[str, Any]) -> Iterator[Stack]:
    s = Stack(host)
    try:
        FIGURES["up_to_healthy_s"] = s.up()
        yield s
    finally:
        s.remove_everything()


@pytest.fixture(scope="module")
def session(stack: Stack) -> Iterator[Any]:
    """A zenoh client on the host, through the router's published port."""
    import zenoh

    from services.common.node import ZenohSettings, zenoh_config

    s = zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=(stack.connect,), listen=())))
    try:
        yield s
    finally:
        s.close()


# --- the checks -----------------------------------------------------------------------------------


def test_every_container_is_healthy_by_composes_own_wait(stack: Stack) -> None:
    ps = stack.ps()
    assert set(ps) == SIM
    for service, row in ps.items():
        assert row["State"] == "running" and row["Health"] == "healthy", (service, row["State"], row["Health"])


def test_the_dashboard_and_the_router_answer_on_the_published_ports(stack: Stack) -> None:
    with urllib.request.urlopen(f"http://127.0.0.1:{stack.dashboard_port}/", timeout=30) as reply:
        assert reply.status == 200
        assert b"<html" in reply.read().lower()
    status = run([sys.executable, "-m", "cli", "status", "--robot", ROBOT, "--connect", stack.connect,
                  "--expect", ",".join(sorted(SIM - {"router"}))], 60)  # fmt: skip
    assert status.returncode == 0, status.stdout + status.stderr


def test_a_live_run_from_the_host_tracks_as_well_as_outside_containers(
    stack: Stack, outside: dict[str, Any], tmp_path: Path
) -> None:
    inside = live_run(stack.connect, tmp_path / "live")
    FIGURES["inside"] = pick(inside)
    seen = (
        f"in containers {1000 * inside['steady_rms_error_m']:.1f} mm at {inside['pose_rate_hz']:.1f} poses/s, "
        f"outside {1000 * outside['steady_rms_error_m']:.1f} mm at {outside['pose_rate_hz']:.1f} poses/s; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    assert inside["pose_rate_hz"] > 10, seen  # the camera → vision → controller path works
    assert inside["steady_rms_error_m"] <= 2 * outside["steady_rms_error_m"], seen


def start_run(session: Any) -> float:
    from services.common.client import query_sync
    from wmr import keys
    from wmr.messages import StartRequest

    reply = query_sync(session, keys.key(ROBOT, "controller/start"), StartRequest(trajectory="circle"), timeout=10)
    assert reply.ok, reply.error
    return float(reply.detail["t0"])


def stop_run(session: Any) -> None:
    from services.common.client import query_sync
    from wmr import keys
    from wmr.messages import Empty

    query_sync(session, keys.key(ROBOT, "controller/stop"), Empty(), timeout=10)


def driving_since(tap: Tap, t: float, t0: float) -> bool:
    """The controller tracks the run that started at t0 again and the wheels turn."""
    cmds = [c for c in tap.messages("wheels/cmd", t) if c.reason == "track"]
    states = [s for s in tap.messages("controller/status", t) if s.state == "running"]
    same_run = any(abs((s.pose_stamp - s.t_run) - t0) < 1e-3 for s in states)
    return same_run and sum(abs(c.right) > 0.5 for c in cmds) > 10


def wait_driving(tap: Tap, since: Any, t0: float, timeout: float, what: str) -> None:
    """wait_until(driving_since(...)); on a timeout the error shows what the controller said."""
    try:
        wait_until(lambda: driving_since(tap, since(), t0), timeout, what)
    except AssertionError as exc:
        t = time.monotonic() - 3
        said = tap.messages("controller/status", t)
        states = [(s.state, s.reason, round(s.pose_stamp - s.t_run - t0, 3)) for s in said]
        cmds = [(c.reason, round(c.right, 2)) for c in tap.messages("wheels/cmd", t)]
        raise AssertionError(f"{exc}; the last 3 s: status {states[-8:]}, commands {cmds[-8:]}") from None


def first_moving(tap: Tap, t: float) -> float:
    """When the first tracking command that turns the wheels arrived after t."""
    return min(ta for ta, c in tap.since("wheels/cmd", t) if c.reason == "track" and abs(c.right) > 0.5)


def started_and_health(container: str) -> tuple[str, str]:
    """(State.StartedAt, health status) of a container, as podman has them."""
    inspect = podman("inspect", "--format", "{{.State.StartedAt}}|{{.State.Health.Status}}", container)
    started, _, status = inspect.stdout.strip().partition("|")
    return started, status


def wait_restarted_and_healthy(container: str, before: str, timeout: float) -> None:
    """Until the container has started again since ``before`` (its StartedAt then) and is
    healthy; polled once a second (each poll is a podman process: no busy loop on 2 cores)."""
    end = time.monotonic() + timeout
    seen = ("", "")
    while time.monotonic() < end:
        seen = started_and_health(container)
        if seen[0] and seen[0] != before and seen[1] == "healthy":
            return
        time.sleep(1.0)
    logs = podman("logs", "--tail", "20", container).stderr[-2000:]
    raise AssertionError(f"{container} not restarted and healthy in {timeout} s: {seen} (started {before})\n{logs}")


def test_a_crashed_controller_is_restarted_and_resumes_its_run(stack: Stack, session: Any) -> None:
    """The restart policy (unless-stopped) on a crash: the controller's process killed with
    SIGKILL from the host, as the kernel's OOM killer would. The container restarts by itself,
    turns healthy, and the controller resumes the same run from its state volume."""
    from wmr.messages import ControllerStatusMsg, WheelCommandMsg

    tap = Tap(session, ROBOT, {"wheels/cmd": WheelCommandMsg, "controller/status": ControllerStatusMsg}, time.monotonic)
    t0 = start_run(session)
    try:
        wait_driving(tap, lambda: time.monotonic() - 1, t0, 30, "the robot driving")
        container = stack.container("controller")
        before, _ = started_and_health(container)
        init = int(podman("inspect", "--format", "{{.State.Pid}}", container).stdout.strip())
        children = Path(f"/proc/{init}/task/{init}/children").read_text().split()
        assert children, "the controller's process under the container's init"
        killed = time.monotonic()
        for pid in children:
            os.kill(int(pid), signal.SIGKILL)
        wait_restarted_and_healthy(container, before, 120)
        FIGURES["crash_to_healthy_s"] = round(time.monotonic() - killed, 1)
        wait_driving(tap, lambda: killed + 0.5, t0, 120, "the run resumed, wheels moving")
        FIGURES["crash_to_wheels_moving_s"] = round(first_moving(tap, killed + 0.5) - killed, 1)
    finally:
        stop_run(session)


def test_compose_kill_is_a_manual_stop_and_up_resumes_the_run(stack: Stack, session: Any) -> None:
    """`docker compose kill controller` under podman: podman records a kill as a stop by hand,
    so the restart policy leaves the container down (no command reaches the wheels), and
    `docker compose up -d controller` brings it back, resuming the same run. (Docker Engine
    was not available to compare; a crash restarts by itself, the test above.)"""
    from wmr.messages import ControllerStatusMsg, WheelCommandMsg

    tap = Tap(session, ROBOT, {"wheels/cmd": WheelCommandMsg, "controller/status": ControllerStatusMsg}, time.monotonic)
    t0 = start_run(session)
    try:
        wait_driving(tap, lambda: time.monotonic() - 1, t0, 30, "the robot driving")
        stack.check("kill", "controller")
        poll(lambda: stack.ps()["controller"]["State"] == "exited", 30, "controller exited")
        down = time.monotonic()
        time.sleep(5)  # long enough for a restart policy to act, were it to
        assert stack.ps()["controller"]["State"] == "exited"
        assert not tap.messages("wheels/cmd", down + 0.5), "no command while the controller is down"
        up = time.monotonic()
        FIGURES["kill_up_to_healthy_s"] = stack.up("controller")
        wait_driving(tap, lambda: up, t0, 120, "the run resumed, wheels moving")
        FIGURES["kill_up_to_wheels_moving_s"] = round(first_moving(tap, up) - up, 1)
    finally:
        stop_run(session)


def read_volume_file(stack: Stack, path: str) -> bytes:
    done = subprocess.run(
        [str(compose_binary()), "-p", stack.project, "exec", "-T", "dashboard", "cat", path],
        capture_output=True, timeout=60, env=stack.env, cwd=DOCKER,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr.decode()
    return done.stdout


def test_a_recording_in_the_named_volume_survives_down_and_up(stack: Stack, tmp_path: Path) -> None:
    from services.common.recording import read_mcap
    from wmr import keys

    stack.up("recorder")
    time.sleep(5)
    stack.check("stop", "recorder")  # finishes the file
    stack.check("rm", "-f", "recorder")  # its profile (record) is not active: `down` would not see it
    files = stack.check("exec", "-T", "dashboard", "sh", "-c", "ls /recordings/run-*.mcap").split()
    assert len(files) == 1, files
    before = read_volume_file(stack, files[0])
    (tmp_path / "run.mcap").write_bytes(before)
    topics = {topic for topic, _, _ in read_mcap(tmp_path / "run.mcap")}
    assert keys.key(ROBOT, "pose") in topics and keys.key(ROBOT, "wheels/state") in topics

    stack.check("down", "--timeout", "10", timeout=180)
    assert not stack.leftovers()["containers"]
    assert {f"{stack.project}_recordings", f"{stack.project}_state"} <= set(stack.leftovers()["volumes"])
    FIGURES["up_again_to_healthy_s"] = stack.up()
    assert read_volume_file(stack, files[0]) == before


def test_down_v_leaves_no_container_network_or_volume(stack: Stack) -> None:
    assert stack.leftovers()["containers"]  # the stack is there to remove
    stack.check("down", "-v", "--timeout", "10", timeout=180)
    assert stack.leftovers() == {"containers": [], "networks": [], "volumes": []}


# --- the real firmware in the stack (docker/compose.simavr.yaml) --------------------------------


def test_the_simavr_variant_tracks_through_the_real_firmware(
    host: dict[str, Any], outside: dict[str, Any], tmp_path: Path
) -> None:
    """The sim profile with compose.simavr.yaml: the simulator container runs the Uno build in
    simavr (the image's simavr target, built here) and relays its UART to the motor-bridge
    container over TCP. The same live circle tracks within 1.5x of the emulator path outside
    containers. After the main stack is down, so that the two never share the cores."""
    t = time.monotonic()
    done = run(["bash", str(HOST_SH), "build", SIMAVR_IMAGE, "simavr"], 900, env=podman_env())
    FIGURES["simavr_build_s"] = round(time.monotonic() - t, 1)
    assert done.returncode == 0, f"host.sh build simavr failed:\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    size = podman("image", "inspect", "--format", "{{.Size}}", SIMAVR_IMAGE)
    FIGURES["simavr_image_size_mb"] = round(int(size.stdout.strip()) / 1e6)
    # the main stack's project name (it is down by now): host.sh's health-check loop watches it
    s = Stack(host, files="compose.yaml:compose.simavr.yaml")
    try:
        FIGURES["simavr_up_to_healthy_s"] = s.up()
        assert set(s.ps()) == SIM
        sim_log = s.logs("simulator")
        assert "the firmware (Uno build) in simavr" in sim_log and "relayed to socket://" in sim_log, sim_log[-2000:]
        bridge_log = s.logs("motor-bridge")
        assert "firmware 'wmr-dob'" in bridge_log, bridge_log[-2000:]  # the real binary answered HELLO
        # The comparison holds only if the firmware ran in real time. On its estimator the
        # controller steps once per wheel state, the MCU's 100 Hz: a run with far fewer steps
        # than that is one where simavr fell behind the wall clock (the 2-core machine loaded by
        # something else; in one CI run 2,426 steps of 3,000 at load 13.8, 23 mm). Such a run
        # says nothing about the firmware: it is measured again, up to three times in all, and
        # every attempt is reported. The bound is the same for each.
        attempts = []
        for attempt in range(3):
            real = live_run(s.connect, tmp_path / f"live{attempt}")
            kept_up = real["steps"] / (100.0 * 30.0)  # the run's 30 s (a deadman stop cuts sim_time_s short)
            steady = real["steady_rms_error_m"]  # None: the run stopped before its steady window
            attempts.append(
                f"attempt {attempt + 1}: {'no steady window' if steady is None else f'{1000 * steady:.2f} mm'}, "
                f"the MCU's feedback at {100 * kept_up:.0f} % of its 100 Hz over 30 s, deadman trips "
                f"{real['deadman_trips']}, load average {os.getloadavg()[0]:.1f}"
            )
            if kept_up >= 0.95:
                break
        FIGURES["simavr"] = pick(real)
        FIGURES["simavr_attempts"] = attempts
        seen = f"emulator outside {1000 * outside['steady_rms_error_m']:.2f} mm; real firmware in containers: " + (
            "; ".join(attempts)
        )
        print(seen)
        if kept_up < 0.9:
            # Three runs and the emulated Uno never kept up with the wall clock: the comparison
            # cannot be made on this machine now, and saying it passed or failed would be a guess.
            pytest.skip(f"the machine could not run the emulated MCU in real time: {seen}")
        assert real["pose_rate_hz"] > 10 and real["steady_rms_error_m"] is not None, seen
        assert real["steady_rms_error_m"] <= 1.5 * outside["steady_rms_error_m"], seen
    finally:
        s.keep_logs(tmp_path / "logs")
        s.remove_everything()
    assert s.leftovers() == {"containers": [], "networks": [], "volumes": []}


# --- the hardware profile without the hardware (docker/compose.no-hardware.yaml) ---------------

HARDWARE = {"router", "vision-camera", "motor-bridge-serial", "controller", "dashboard"}
VIDEO_RADIUS_M = 0.8  #: the marker's circle in the video, about the floor's origin


def camera_video(folder: Path, fps: float = 15.0, laps: int = 12, lap_s: float = 10.0) -> None:
    """A video of the overhead camera (the simulator's renderer, 640x480) with the robot driving
    a circle of VIDEO_RADIUS_M, and its calibration: ``laps`` laps of ``lap_s`` (one lap
    rendered, then repeated: it closes on itself), for a session that outlasts the replay."""
    import cv2

    from services.vision.calibration_files import save_camera
    from wmr.vision.camera import default_camera
    from wmr.vision.render import SceneConfig, SceneRenderer

    cam = default_camera(640, 480)
    save_camera(folder / "camera.yaml", cam)
    renderer = SceneRenderer(cam, SceneConfig(), seed=3)
    n = round(fps * lap_s)
    lap = []
    for k in range(n):
        a = 2 * 3.141592653589793 * k / n
        pose = (VIDEO_RADIUS_M * np.cos(a), VIDEO_RADIUS_M * np.sin(a), a + np.pi / 2)
        lap.append(cv2.cvtColor(renderer.render([pose]), cv2.COLOR_GRAY2BGR))
    out = cv2.VideoWriter(str(folder / "camera.avi"), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480), isColor=True)
    for _ in range(laps):
        for frame in lap:
            out.write(frame)
    out.release()


def test_the_hardware_profile_runs_on_a_video_and_a_host_pty(host: dict[str, Any], tmp_path: Path) -> None:
    """The hardware profile as far as it goes without hardware: vision-camera reads a video file
    (mounted, with its calibration) instead of /dev/video0, and motor-bridge-serial opens a pty
    of this host, where the stand-alone MCU emulator answers, instead of /dev/ttyACM0. Every
    container turns healthy; the video's poses reach the host; the bridge shakes hands with the
    emulator; a run's commands reach its wheels and its feedback comes back."""
    import zenoh

    from services.common.node import ZenohSettings, zenoh_config
    from wmr.messages import BridgeHealth, PoseMsg, WheelCommandMsg, WheelState

    folder = tmp_path / "video"
    folder.mkdir()
    camera_video(folder)
    os.chmod(folder, 0o755)  # the container's user reads it
    for f in folder.iterdir():
        os.chmod(f, 0o644)
    emu_log = (tmp_path / "mcu.log").open("w")
    emu = subprocess.Popen(
        [sys.executable, "-m", "services.simulator.standalone_mcu", "--pty-link", str(tmp_path / "mcu")],
        stdout=subprocess.PIPE, stderr=emu_log, text=True, cwd=ROOT,
    )  # fmt: skip
    s: Stack | None = None
    try:
        assert emu.stdout is not None
        pty = emu.stdout.readline().strip()
        assert pty.startswith("/dev/pts/"), pty
        os.chmod(pty, 0o660)  # root:tty 620 as made: the group (tty, 5) reads it too
        s = Stack(host, files="compose.yaml:compose.no-hardware.yaml")  # the project host.sh watches
        s.env.update({
            "COMPOSE_PROFILES": "hardware",
            "WMR_VIDEO_DIR": str(folder),
            "WMR_CAMERA_SOURCE": "/video/camera.avi",
            "WMR_CAMERA_CALIBRATION": "/video/camera.yaml",
            "WMR_SERIAL_DEVICE": pty,
            "WMR_SERIAL_GROUP": str(os.stat(pty).st_gid),
        })  # fmt: skip
        FIGURES["hardware_up_to_healthy_s"] = s.up()
        assert set(s.ps()) == HARDWARE
        assert "firmware 'wmr-emu'" in s.logs("motor-bridge-serial")  # the host's emulator answered
        session = zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=(s.connect,), listen=())))
        try:
            tap = Tap(
                session, ROBOT,
                {"pose": PoseMsg, "wheels/cmd": WheelCommandMsg, "wheels/state": WheelState,
                 "bridge/health": BridgeHealth},
                time.monotonic,
            )  # fmt: skip
            t = time.monotonic()
            wait_until(lambda: len([p for p in tap.messages("pose", t) if not p.marker_lost]) >= 30, 30,
                       "30 poses from the video")  # fmt: skip
            poses = [p for p in tap.messages("pose", t) if not p.marker_lost]
            radii = [float(np.hypot(p.x, p.y)) for p in poses]
            assert all(abs(r - VIDEO_RADIUS_M) < 0.01 for r in radii), radii  # the video's circle, to 1 cm
            rate = (len(poses) - 1) / (poses[-1].stamp - poses[0].stamp)
            FIGURES["hardware_video_pose_rate_hz"] = round(rate, 1)
            assert 12 < rate < 16, rate  # the video's 15 frames/s, replayed at its own pace
            h = tap.wait("bridge/health", lambda h: h.state == "connected", t, 20, "bridge connected")[1]
            assert h.reconnects == 0, h
            start_run(session)
            try:
                wait_until(lambda: sum(abs(c.right) > 0.5 for c in tap.messages("wheels/cmd", t)
                                       if c.reason == "track") > 10, 30, "tracking commands")  # fmt: skip
                # the emulator's wheels follow the set-points the bridge sent it
                wait_until(lambda: any(abs(st.setpoint_right) > 0.5 and abs(st.right - st.setpoint_right) < 0.5
                                       for st in tap.messages("wheels/state", t)), 30,
                           "the emulator's wheels at the set-point")  # fmt: skip
            finally:
                stop_run(session)
        finally:
            session.close()
    finally:
        if s is not None:
            s.keep_logs(tmp_path / "logs")
            s.remove_everything()
        emu.terminate()
        emu.wait(10)
        if emu.stdout is not None:
            emu.stdout.close()
        emu_log.close()
    assert s.leftovers() == {"containers": [], "networks": [], "volumes": []}

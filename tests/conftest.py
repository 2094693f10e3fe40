"""Shared helpers for the tests that drive the ``wmr`` command line and read its output files."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest

#: The files every finished run folder holds, and nothing else.
RUN_FILES = {"config.json", "metrics.json", "timeseries.csv", "report.png"}


def _no_constant(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")


def strict_json(text: str) -> Any:
    """``json.loads`` that rejects NaN, Infinity and -Infinity (not standard JSON)."""
    return json.loads(text, parse_constant=_no_constant)


def read_json(path: Path) -> Any:
    return strict_json(path.read_text())


def _default_sigint() -> None:
    # A child inherits an *ignored* SIGINT (e.g. when the test run was started in the
    # background); reset it so the child sees Ctrl-C the way a terminal user's run would.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wmr_command(*args: str) -> list[str]:
    """The console script, run with this interpreter (equivalent to ``.venv/bin/wmr``)."""
    return [sys.executable, "-m", "cli", *args]


def popen_wmr(*args: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        wmr_command(*args),
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )


WmrRunner = Callable[..., subprocess.CompletedProcess[str]]


@pytest.fixture
def wmr(tmp_path: Path) -> WmrRunner:
    """Run ``wmr ARGS`` in ``tmp_path`` (or ``cwd=``) and return the finished process."""

    def run(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(wmr_command(*args), cwd=cwd or tmp_path, capture_output=True, text=True, timeout=timeout)

    return run


def leftovers(folder: Path) -> list[str]:
    """Hidden half-written run folders (``.NAME.partial-PID``) in ``folder``."""
    return sorted(p.name for p in folder.glob(".*partial*"))


def assert_config_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    """Exit status 2, nothing on stdout, and one stderr line naming the problem."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("wmr: error: "), lines[0]
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle.lower() in lines[0].lower(), (needle, lines[0])
    assert proc.stdout == ""


# --- zenoh on loopback ----------------------------------------------------------------------


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def zenoh_router() -> Any:
    """A real zenoh router on a fresh loopback port, multicast scouting off.

    Yields its endpoint, e.g. ``tcp/127.0.0.1:40123``; closed after the test.
    """
    import zenoh

    from services.common.node import ZenohSettings, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=(), listen=(endpoint,))))
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def zenoh_client(zenoh_router: str) -> Any:
    """A plain zenoh client session connected to :func:`zenoh_router`."""
    import zenoh

    from services.common.node import ZenohSettings, zenoh_config

    session = zenoh.open(zenoh_config(ZenohSettings(connect=(zenoh_router,))))
    try:
        yield session
    finally:
        session.close()


# --- service processes ----------------------------------------------------------------------


def spawn_wmr(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    """``wmr ARGS`` as a service process, its output appended to ``log`` (unbuffered)."""
    import os

    with open(log, "ab") as out:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "cli", *args],
            stdout=out,
            stderr=out,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def stop_process(p: subprocess.Popen[bytes]) -> None:
    """SIGTERM, then SIGKILL after 5 s; waits for the process either way."""
    from services.common.processes import stop_all

    stop_all([p])


def service_alive(session: Any, robot: str, service: str) -> bool:
    """Whether ``service``'s liveliness token for ``robot`` is on the network now."""
    from wmr import keys

    return any(r.ok is not None for r in session.liveliness().get(keys.alive_key(robot, service), timeout=0.5))


def wait_until(cond: Callable[[], Any], timeout: float, what: str) -> None:
    """Poll ``cond`` every 50 ms; AssertionError naming ``what`` after ``timeout`` s."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Tap:
    """Every valid message of some keys of a robot, with its arrival time (thread-safe).

    ``kinds`` maps key suffixes to message types; ``clock`` stamps the arrivals
    (``time.time`` to compare with message stamps, ``time.monotonic`` for intervals).
    """

    def __init__(self, session: Any, robot: str, kinds: Mapping[str, type], clock: Callable[[], float]) -> None:
        import threading

        import msgspec

        from wmr import keys
        from wmr.messages import decode

        self.lock = threading.Lock()
        self.clock = clock
        self.items: dict[str, list[tuple[float, Any]]] = {suffix: [] for suffix in kinds}

        def subscribe(suffix: str, kind: type) -> Any:
            bucket = self.items[suffix]

            def on(sample: Any) -> None:  # zenoh's thread
                try:
                    msg: Any = decode(kind, sample.payload.to_bytes())
                except (msgspec.DecodeError, msgspec.ValidationError):
                    return
                with self.lock:
                    bucket.append((clock(), msg))

            return session.declare_subscriber(keys.key(robot, suffix), on)

        self.subs = [subscribe(suffix, kind) for suffix, kind in kinds.items()]

    def since(self, suffix: str, t: float) -> list[tuple[float, Any]]:
        """(arrival, message) of ``suffix`` that arrived at or after ``t``."""
        with self.lock:
            return [(ta, m) for ta, m in self.items[suffix] if ta >= t]

    def messages(self, suffix: str, t: float) -> list[Any]:
        """The messages of ``suffix`` that arrived at or after ``t``."""
        return [m for _, m in self.since(suffix, t)]

    def wait(
        self, suffix: str, pred: Callable[[Any], Any], after: float, timeout: float, what: str
    ) -> tuple[float, Any]:
        """The first (arrival, message) after ``after`` for which ``pred`` holds; AssertionError
        naming ``what`` after ``timeout`` s."""
        import time

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for ta, m in self.since(suffix, after):
                if pred(m):
                    return ta, m
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {what}")

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()

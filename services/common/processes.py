"""Child processes a command started for a while (services of a stack brought up for one run,
an A/B experiment, a benchmark): stop them all, politely first."""

from __future__ import annotations

import subprocess
from collections.abc import Iterable


def stop_all(procs: Iterable[subprocess.Popen[bytes] | subprocess.Popen[str]], grace_s: float = 5.0) -> None:
    """SIGTERM to every process still running, then wait; SIGKILL whichever has not exited
    within ``grace_s`` (each is waited for, so none is left a zombie)."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()

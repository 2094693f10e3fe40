"""The live run from a terminal: ``wmr experiment --live`` and ``wmr campaign run --live``.

The run itself is :class:`services.common.live_run.LiveRun` (the same one the dashboard's load
test makes); this module gives it a progress bar and lines on stderr, prints the figures, asks
for the robot to be placed on hardware, and maps the outcome to an exit code.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import zenoh

from services.common.client import open_client
from services.common.live_run import (
    EXIT_FAULT,
    EXIT_STRICT,
    OUTAGE_GRACE_S,
    LiveRun,
    RunEvents,
    check_stack,
    fault_lines,
)
from wmr.campaign import PlannedRun
from wmr.config import ExperimentConfig, Resolved, initial_pose, resolve
from wmr.experiment import json_ready
from wmr.metrics import format_metrics


class TerminalEvents(RunEvents):
    """``wmr experiment --live`` and ``wmr campaign run --live``: a progress bar on a terminal
    (none with ``quiet`` or without a terminal) and every line on stderr."""

    def __init__(self, duration: float, quiet: bool = False) -> None:
        self.duration, self.quiet = duration, quiet
        self.bar: Any = None

    def tick(self, elapsed: float) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=round(self.duration),
                unit="s",
                disable=self.quiet or not sys.stderr.isatty(),
                file=sys.stderr,
                leave=False,
            )
        self.bar.n = min(round(elapsed), self.bar.total)
        self.bar.refresh()

    def say(self, line: str) -> None:
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr)

    def finishing(self, interrupted: bool, ran_s: float) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def live_run(
    session: zenoh.Session,
    robot: str,
    connect: str,
    rs: Resolved,
    out: Path,
    *,
    simulated: bool,
    force: bool = False,
    quiet: bool = False,
    report: bool = True,
    replace: bool = False,
    origin: str = "script",
    grace_s: float = OUTAGE_GRACE_S,
) -> dict[str, Any]:
    """One :class:`LiveRun` from a terminal (a progress bar, lines on stderr); its metrics."""
    run = LiveRun(
        session,
        robot,
        rs,
        out,
        simulated,
        connect=connect,
        force=force,
        report=report,
        replace=replace,
        origin=origin,
        grace_s=grace_s,
        events=TerminalEvents(rs.cfg.duration, quiet),
    )
    return run.run()


def place_robot(rs: Resolved, wait: bool) -> None:
    """On hardware: say where the robot goes (and wait for Enter when a person is at the terminal)."""
    pose0 = initial_pose(rs.trajectory, rs.cfg.initial_offset)
    print(
        f"hardware: place the robot at x={pose0.x:.3f} m, y={pose0.y:.3f} m, theta={pose0.theta:.3f} rad",
        file=sys.stderr,
    )
    if wait and sys.stdin.isatty():
        input("press Enter when it is there (Ctrl-C stops the campaign) ")


def run_live(a: argparse.Namespace, cfg: ExperimentConfig) -> int:
    rs = resolve(cfg)
    out = Path(a.out)
    session = open_client(a.connect)
    try:
        simulated = check_stack(session, a.robot, a.connect)
        if not simulated:
            place_robot(rs, wait=False)
        metrics = live_run(
            session,
            a.robot,
            a.connect,
            rs,
            out,
            simulated=simulated,
            force=a.force,
            quiet=a.quiet,
            report=not a.no_report,
            replace=getattr(a, "replace", False),
            grace_s=getattr(a, "outage_grace_s", None) or OUTAGE_GRACE_S,
        )
    finally:
        session.close()
    if a.json:
        print(json.dumps(json_ready(metrics), indent=2))
    else:
        print(format_metrics(metrics))
        print(
            f"wrote {out}/: config.json metrics.json timeseries.csv run.mcap" + ("" if a.no_report else " report.png")
        )
    faults = fault_lines(metrics)
    for line in faults:  # last, where the user looks
        print(f"wmr: {line}", file=sys.stderr)
    cause = metrics.get("interrupt_cause")
    if metrics["interrupted"]:
        print(f"wmr: interrupted ({cause}); what was recorded is kept in {out}/", file=sys.stderr)
        return 130 if cause == "Ctrl-C" else EXIT_FAULT
    if faults and getattr(a, "strict", False):
        print("wmr: --strict: the run had faults (above)", file=sys.stderr)
        return EXIT_STRICT
    return 0 if metrics["finite"] else 1


class LiveRunner:
    """``wmr campaign run --live``: each planned run through the running stack, in real time.

    One zenoh session for the whole campaign; the stack is checked before every run (a
    campaign can outlive a restarted service). On hardware it asks for the robot to be
    placed before each run.
    """

    def __init__(self, connect: str, robot: str, *, quiet: bool = False) -> None:
        self.connect, self.robot, self.quiet = connect, robot, quiet
        self.session: zenoh.Session | None = None

    def __enter__(self) -> LiveRunner:
        self.session = open_client(self.connect)
        try:
            check_stack(self.session, self.robot, self.connect)
        except BaseException:
            self.session.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.session is not None:
            self.session.close()

    def __call__(self, p: PlannedRun, folder: Path, report: bool) -> dict[str, Any]:
        assert self.session is not None, "use LiveRunner as a context manager"
        rs = resolve(p.config)
        simulated = check_stack(self.session, self.robot, self.connect)
        if not simulated:
            place_robot(rs, wait=True)
        return live_run(
            self.session,
            self.robot,
            self.connect,
            rs,
            folder,
            simulated=simulated,
            force=True,
            quiet=self.quiet,
            report=report,
            origin="campaign",
        )

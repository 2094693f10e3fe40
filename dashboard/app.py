"""``wmr dashboard``: the viser web UI of a robot, over zenoh only: the process.

It is a zenoh service like the others (liveliness ``alive/dashboard``, clean shutdown on
SIGINT/SIGTERM) that also runs a viser server. Zenoh samples are handed to the asyncio loop
(:class:`services.common.node.Node`) and fed to a pure :class:`dashboard.state.DashboardState`
(:class:`dashboard.service.Dashboard`, which also sends the commands); :func:`dashboard` draws
that state into viser (:class:`dashboard.ui.Ui`) at a fixed rate (``--render-hz``, 15 by
default), inside ``server.atomic()``, whatever the message rates, and the 3D scene at a lower
one (``--scene-hz``). Every GUI element and scene node is the server's (not per client), so
all browser tabs show the same state. A command's reply, like a change of the controller's
state, is pushed to the status box at once (:meth:`Ui.render_status`), between frames.

Why the scene is treated apart: each scene update makes every open tab render the WebGL scene
(viser keeps rendering for a quarter of a second after each), and in a browser without a GPU
those renders, done in software by the one GPU process all tabs share, hold up the pages' main
threads, so the page applies nothing else meanwhile. Hence a low scene rate (2 Hz: a robot at
0.2 m/s moves 10 cm between updates), no shadow maps, no update of nodes that did not move
(:mod:`dashboard.scene`), and no scene update for ``--scene-hold-s`` seconds after a command
button is pressed, so that the command's outcome (a GUI-only update, which the page applies as
soon as it arrives) is not queued behind 3D renders.

The load test is :mod:`dashboard.load_test` (the same live run as ``wmr experiment --live``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

from dashboard.config import SETTINGS, DashboardConfig, add_config_args, port_taken
from dashboard.service import Dashboard
from dashboard.ui import Ui
from services.common.node import Node, add_zenoh_args, run_service, zenoh_settings_from_args
from wmr import keys
from wmr.errors import ConfigError
from wmr.tune import load_tuning

log = logging.getLogger("wmr.dashboard")

PUSH_GAP_S = 0.02  #: a regular frame comes at least this long after a status push (1/60 s is viser's window)


async def dashboard(node: Node, cfg: DashboardConfig, ready: Callable[[Ui], None] | None = None) -> None:
    """Run the dashboard on ``node`` until cancelled (``ready(ui)`` once it serves)."""
    import viser

    dash = Dashboard(node, cfg)
    dash.declare()
    server = await asyncio.to_thread(viser.ViserServer, host=cfg.host, port=cfg.port, verbose=False)
    try:
        ui = await asyncio.to_thread(Ui, server, dash)
        port = server.get_port()
        if port != cfg.port:  # viser moved to the next free port: the URL the user has would be another's
            raise ConfigError(
                f"port {cfg.port} on {cfg.host} is taken (another dashboard?); choose another with --port "
                "(wmr up --dashboard-port)"
            )
        log.info("dashboard on http://%s:%d for robot %r", cfg.host, port, node.robot)
        if ready is not None:
            ready(ui)
        period = 1.0 / cfg.render_hz
        next_at = time.monotonic()  #: the next regular frame's slot
        not_before = 0.0  #: and the earliest it may go out, PUSH_GAP_S after a push
        while True:
            # Only callbacks on this loop set `wake`, never while a render runs: none is lost.
            woken = dash.wake.is_set()
            dash.wake.clear()
            try:
                if woken:  # something a user waits for: shown at once, between frames
                    ui.render_status(time.time())
                    # Sent on its own, not in one message with a scene update (which the page
                    # would apply only with its next 3D render).
                    not_before = time.monotonic() + PUSH_GAP_S
                due = max(next_at, min(not_before, next_at + period))  # pushes delay a frame by < 1 period
                if time.monotonic() >= due:
                    ui.render(time.time())
                    next_at += period
                    if next_at < time.monotonic() - period:  # fell behind (suspended?): do not catch up
                        next_at = time.monotonic()
                    due = max(next_at, min(not_before, next_at + period))
            except Exception:
                log.exception("render failed")
                next_at = due = time.monotonic() + period
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(dash.wake.wait(), max(due - time.monotonic(), 0.0))
    finally:
        await asyncio.to_thread(server.stop)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr dashboard",
        description="The web dashboard (viser): scene, charts, commands and load tests, over zenoh only.",
        epilog="settings come from --config FILE (TOML; keys are the flags without dashes, at the top level\n"
        "or in a [dashboard] table), then WMR_DASHBOARD_<KEY> environment variables, then the flags.\n\n"
        + keys.epilog("dashboard")
        + "\n"
        "example:\n  wmr dashboard --robot sim --connect tcp/127.0.0.1:7447 --port 8080\n"
        "then open http://127.0.0.1:8080 (use --host 0.0.0.0 to share it on the network)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_zenoh_args(p)
    add_config_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if not isinstance(logging.getLevelName(str(a.log_level).upper()), int):
        raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
    cfg = DashboardConfig(**SETTINGS.resolve(a))
    load_tuning(cfg.tuned)  # a bad tuning file fails here, before the service starts
    if port_taken(cfg.host, cfg.port):
        raise ConfigError(f"port {cfg.port} on {cfg.host} is taken (another dashboard?); choose another with --port")
    settings = zenoh_settings_from_args(a)

    async def body(node: Node) -> None:
        await dashboard(node, cfg)

    return run_service("dashboard", a.robot, settings, body, a.log_level)


__all__ = ["PUSH_GAP_S", "build_parser", "dashboard", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

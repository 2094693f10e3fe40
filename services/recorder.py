"""``wmr record``: every key of a robot to an MCAP file (the writer is services.common.recording)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import sys
import time
from collections.abc import Sequence

import zenoh

from services.common.client import zenoh_error
from services.common.node import Node, add_zenoh_args, run_service, zenoh_config, zenoh_settings_from_args
from services.common.recording import Recorder, format_recovered, recover
from services.common.settings import add_flag
from wmr.errors import require_positive

log = logging.getLogger("wmr.recorder")

EPILOG = """\
examples:
  wmr record --out runs/lab1.mcap                      # robot "sim" (or $WMR_ROBOT) until Ctrl-C
  wmr record --out r.mcap --robot bot1 --duration-s 60 --connect tcp/192.168.1.10:7447
  wmr record --recover killed.mcap fixed.mcap          # a cut recording -> finished, indexed

Open the file in Foxglove/Lichtblick or PlotJuggler, or read it with the mcap library.
The file is a complete MCAP again every 0.5 s: a crash or kill -9 loses at most the last
second, and what is left opens as it is (without an index: --recover adds one).
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr record",
        description="Record every key under wmr/<robot>/** to an MCAP file (JSON messages with JSON Schemas).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", metavar="FILE.mcap", help="output MCAP file (must not exist unless --force)")
    p.add_argument(
        "--recover",
        nargs=2,
        metavar=("IN.mcap", "OUT.mcap"),
        help="do not record: rewrite IN (cut short by a crash or kill -9, or damaged after some point) into a "
        "finished, indexed OUT with every message before the cut, and exit",
    )
    add_flag(
        p,
        "--duration-s",
        "--duration",
        dest="duration",
        type=float,
        metavar="S",
        help="stop after this many seconds (default: until Ctrl-C)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing output file (--out or OUT)")
    p.add_argument("--frames", action="store_true", help="also record camera frames (about 30 MB/s raw)")
    add_zenoh_args(p)
    return p


def format_stats(path: str | os.PathLike[str], stats: dict[str, int], seconds: float, dropped: int = 0) -> str:
    total = sum(stats.values())
    lines = [f"wrote {path}: {total} messages on {len(stats)} channels in {seconds:.1f} s"]
    width = max((len(t) for t in stats), default=0)
    lines += [f"  {topic:{width}s} {n:8d}" for topic, n in sorted(stats.items())]
    if dropped:
        lines.append(f"  dropped {dropped} samples (the writer fell behind)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if a.recover is not None:
        if a.out is not None or a.duration is not None:
            p.error("--recover takes no --out or --duration (OUT is its second argument)")
        src, dst = a.recover
        print(format_recovered(src, dst, recover(src, dst, overwrite=a.force)), flush=True)
        return 0
    if a.out is None:
        p.error("--out FILE.mcap is required (or --recover IN.mcap OUT.mcap)")
    duration = None if a.duration is None else require_positive("--duration-s", a.duration)
    settings = zenoh_settings_from_args(a)
    zenoh_config(settings)  # a bad zenoh config file is a one-line error before the file is created
    recorder = Recorder(a.out, a.robot, overwrite=a.force, frames=a.frames)
    started = time.monotonic()

    async def body(node: Node) -> None:
        loop = asyncio.get_running_loop()
        try:
            recorder.attach(node)
            log.info("recording %s to %s", recorder.key_expr, a.out)
            deadline = None if duration is None else loop.time() + duration
            while deadline is None or loop.time() < deadline:
                await asyncio.sleep(0.2 if deadline is None else max(0.0, min(0.2, deadline - loop.time())))
                recorder.check()
        finally:
            recorder.close()  # before serve closes the session

    ok = False
    try:
        run_service("recorder", a.robot, settings, body, a.log_level)
        ok = True
    except zenoh.ZError as exc:
        raise zenoh_error(exc) from None
    finally:
        try:
            stats = recorder.close()
        finally:
            if not ok and recorder.messages == 0:  # nothing recorded: leave no empty file behind
                with contextlib.suppress(OSError):
                    recorder.path.unlink()
    print(format_stats(a.out, stats, time.monotonic() - started, recorder.dropped), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

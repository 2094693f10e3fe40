"""``wmr replay``: republish an MCAP recording on zenoh with its original timing.

Every JSON message goes out on its recorded key (``--robot`` replaces the robot name in
``wmr/<robot>/...``) as ``application/json``, spaced by the recorded receive times divided by
``--speed``. Channels that are not JSON (from other tools' files) are skipped with a warning.
A file cut short by a kill is replayed up to the cut.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from services.common.client import zenoh_error
from services.common.node import Node, add_zenoh_args, run_service, zenoh_config, zenoh_settings_from_args
from services.common.recording import McapFile
from wmr import keys
from wmr.errors import ConfigError, require_positive

log = logging.getLogger("wmr")

SETTLE_S = 0.3  #: after joining, before the first message (lets routes to subscribers form)
LINGER_S = 0.3  #: after the last message, before closing (lets zenoh send what it queued)


def rename(topic: str, robot: str | None) -> str:
    """``wmr/<old>/<rest>`` -> ``wmr/<robot>/<rest>`` (other topics, or robot None: unchanged)."""
    return topic if robot is None else keys.with_robot(topic, robot)


def recorded_robot(topic: str) -> str | None:
    prefix, _, rest = topic.partition("/")
    robot, sep, _ = rest.partition("/")
    return robot if prefix == keys.PREFIX and sep and robot else None


def check_file(path: str | os.PathLike[str]) -> str:
    """Raise ConfigError unless ``path`` is an MCAP file with a JSON message; its first topic."""
    if Path(path).is_dir():
        raise ConfigError(f"{path} is a folder, not an MCAP file")
    mf = McapFile(path)
    for channel, _ in mf.messages():
        if channel.message_encoding == "json":
            return channel.topic
    if mf.truncated:
        raise ConfigError(f"{path} holds no JSON messages (it was cut short before the first one)")
    raise ConfigError(f"{path} holds no JSON messages to replay")


async def replay(
    node: Node,
    path: str | os.PathLike[str],
    speed: float = 1.0,
    robot: str | None = None,
    loop: bool = False,
    count: list[int] | None = None,
) -> int:
    """Publish the recording on ``node``'s session; the number of messages published (also
    kept in ``count[0]`` as it goes, for a caller that cancels the replay)."""
    ev = asyncio.get_running_loop()
    publishers: dict[str, Any] = {}
    skipped: set[str] = set()
    count = count if count is not None else [0]
    sent = 0
    warned = False
    await asyncio.sleep(SETTLE_S)
    try:
        while True:
            mf = McapFile(path)
            t0 = ev.time()
            first: int | None = None
            for channel, msg in mf.messages():
                if channel.message_encoding != "json":
                    if channel.topic not in skipped:
                        skipped.add(channel.topic)
                        log.warning(
                            "replay: skipping %s (encoding %r, not json)", channel.topic, channel.message_encoding
                        )
                    continue
                key = rename(channel.topic, robot)
                pub = publishers.get(key)
                if pub is None:
                    if key in skipped:
                        continue
                    try:
                        pub = node.session.declare_publisher(
                            key,
                            encoding=zenoh.Encoding.APPLICATION_JSON,
                            congestion_control=zenoh.CongestionControl.BLOCK,
                        )
                    except Exception as exc:  # not a valid zenoh key (a foreign file's topic)
                        skipped.add(key)
                        log.warning("replay: skipping %s: %s", key, exc)
                        continue
                    publishers[key] = pub
                if first is None:
                    first = msg.log_time
                delay = t0 + max(0, msg.log_time - first) / 1e9 / speed - ev.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif sent % 100 == 0:
                    await asyncio.sleep(0)  # let a stop signal in even when far behind
                pub.put(msg.data)
                sent += 1
                count[0] = sent
            if mf.truncated and not warned:
                warned = True
                log.warning("replay: %s was cut short (recorder killed?); replayed up to the cut", path)
            if not loop:
                break
            log.info("replay: looping (%d messages so far)", sent)
        await asyncio.sleep(LINGER_S)
    finally:
        for pub in publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
    return sent


EPILOG = """\
examples:
  wmr replay runs/lab1.mcap                        # as recorded, in real time
  wmr replay runs/lab1.mcap --speed 4 --robot ghost --loop
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr replay",
        description="Republish an MCAP recording on zenoh with its original timing (JSON, application/json).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        conflict_handler="resolve",  # our --robot replaces the one of add_zenoh_args
    )
    p.add_argument("file", help="MCAP file written by wmr record")
    p.add_argument("--speed", type=float, default=1.0, help="time scale: 2 = twice as fast (default 1)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl-C")
    add_zenoh_args(p)
    p.add_argument("--robot", default=None, help="publish as this robot: wmr/<robot>/... (default: as recorded)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    speed = require_positive("--speed", a.speed)
    settings = zenoh_settings_from_args(a)
    zenoh_config(settings)
    first_topic = check_file(a.file)
    robot = a.robot or recorded_robot(first_topic) or "replay"
    sent = [0]

    async def body(node: Node) -> None:
        log.info("replaying %s at %gx%s", a.file, speed, f" as robot {a.robot!r}" if a.robot else "")
        await replay(node, a.file, speed, a.robot, a.loop, sent)

    try:
        run_service("replay", robot, settings, body, a.log_level)
    except zenoh.ZError as exc:
        raise zenoh_error(exc) from None
    print(f"replayed {sent[0]} messages from {a.file}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

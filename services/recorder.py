"""``wmr record``: every key of a robot to an MCAP file that Foxglove/Lichtblick, PlotJuggler
and the ``mcap`` library read.

One channel per key (topic = the full key, e.g. ``wmr/sim/pose``), message encoding ``json``,
and the message type's JSON Schema (encoding ``jsonschema``, named after the type) when the key
is in :data:`wmr.keys.KEYS`; other keys get no schema (id 0). ``log_time`` is the receive time,
``publish_time`` the message's own ``stamp`` when it has one (both ns since the epoch).

Durability: zenoh's callback threads only queue ``(key, receive time, payload)``; one writer
thread writes the file. It closes the chunk in progress, flushes and fsyncs at least every
:data:`FLUSH_INTERVAL_S`, so a ``kill -9`` loses at most the last second. A normal stop
(Ctrl-C, SIGTERM, ``--duration``) and any exception finish the file (summary and footer).
:func:`read_mcap` also reads a file cut short by a kill (no summary, no footer).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.util
import json
import logging
import os
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any, cast

import msgspec
import zenoh
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.runtime import Node, add_zenoh_args, run_service, zenoh_config, zenoh_settings_from_args
from wmr import __version__, keys
from wmr import messages as m
from wmr.errors import ConfigError, require_positive

log = logging.getLogger("wmr")

FLUSH_INTERVAL_S = 0.5  #: chunk close + flush + fsync at least this often (kill -9 loses less)
CHUNK_SIZE = 1024 * 1024  #: a chunk is also closed when it grows past this many bytes
QUEUE_LIMIT = 200_000  #: samples waiting for the writer; beyond this they are dropped (and counted)
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: payload type of each key suffix that has one (queries: the request type)
SCHEMAS: dict[str, type[m.Message]] = {k.suffix: k.schema for k in keys.KEYS if k.schema is not None}


def message_type(topic: str) -> type[m.Message] | None:
    """The message type of a full key ``wmr/<robot>/<suffix>``, or None if not in KEYS."""
    prefix, _, rest = topic.partition("/")
    _robot, _, suffix = rest.partition("/")
    return SCHEMAS.get(suffix) if prefix == keys.PREFIX else None


def json_schema(kind: type[m.Message]) -> bytes:
    """Self-contained JSON Schema of ``kind`` whose root is the object itself (Foxglove wants
    ``"type": "object"`` at the root, not msgspec's ``$ref`` into ``$defs``)."""
    s = m.schema(kind)
    defs = dict(s.get("$defs", {}))
    root = defs.pop(kind.__name__, None)
    if root is None or s.get("$ref") != f"#/$defs/{kind.__name__}":
        root = s
    else:
        root = dict(root)
        if defs:
            root["$defs"] = defs
    return json.dumps(root, separators=(",", ":")).encode()


class _Stamped(msgspec.Struct):
    stamp: float | None = None


_stamp_decoder = msgspec.json.Decoder(_Stamped)


def stamp_ns(stamp: float) -> int:
    """A ``stamp`` (s since the epoch) as ns since the epoch, as written to publish_time."""
    return round(stamp * 1_000_000_000)


def publish_time(payload: bytes, default: int) -> tuple[int, bool]:
    """(the payload's ``stamp`` in ns, or ``default``; whether the payload is JSON at all)."""
    try:
        stamp = _stamp_decoder.decode(payload).stamp
    except msgspec.ValidationError:  # JSON, but not an object with a numeric stamp
        return default, True
    except msgspec.DecodeError:
        return default, False
    if stamp is None or not 0 <= stamp < 1.8e10:  # uint64 ns ends in the year 2554
        return default, True
    return stamp_ns(stamp), True


def _compression() -> CompressionType:
    # zstd is what Foxglove, Lichtblick and PlotJuggler all read; mcap installs zstandard.
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    return CompressionType.NONE


_WAKE = None  #: queued by close() to wake the writer


class Recorder:
    """Record every key under ``wmr/<robot>/**`` of the sessions it is attached to::

        rec = Recorder("run.mcap", "sim")   # the file exists (valid, empty) from here on
        rec.attach(node)                    # a services.runtime.Node or a zenoh.Session
        ...
        rec.close()                         # finish the file; returns messages per topic

    Raises ConfigError if ``path`` exists (unless ``overwrite``) or cannot be written.
    ``close`` re-raises an error of the writer thread (after finishing the file if it can).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        robot: str,
        *,
        overwrite: bool = False,
        flush_interval: float = FLUSH_INTERVAL_S,
        chunk_size: int = CHUNK_SIZE,
        frames: bool = False,
    ) -> None:
        self.path = Path(path)
        self.robot = robot
        self.key_expr = f"{keys.PREFIX}/{robot}/**"
        self.flush_interval = require_positive("flush_interval", flush_interval)
        if self.path.exists() and not overwrite:
            raise ConfigError(f"{self.path} already exists (refusing to overwrite a recording; use --force)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed by the writer thread
        except OSError as exc:
            raise ConfigError(f"cannot write {self.path}: {exc.strerror}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_compression())
        self._queue: queue.Queue[tuple[str, int, bytes] | None] = queue.Queue(QUEUE_LIMIT)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: Counter[int] = Counter()
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._not_json: set[str] = set()
        self._subscribers: list[Any] = []
        self._dirty = False
        self._closed = False
        self._stopping = threading.Event()
        self._error: BaseException | None = None
        self.dropped = 0  #: samples lost because the writer fell QUEUE_LIMIT behind
        #: camera frames are ~30 MB/s raw: left out unless asked for
        self._skip = () if frames else (f"{keys.PREFIX}/{robot}/camera/frame",)
        try:
            self._writer.start(profile="", library=f"wmr-dob {__version__} (mcap-python)")
            self._writer.add_metadata("wmr", {"robot": robot, "key_expr": self.key_expr, "version": __version__})
            self._sync()  # a valid (empty) MCAP on disk from the start
        except BaseException:
            self._file.close()
            raise
        self._thread = threading.Thread(target=self._run, name=f"recorder {self.path.name}", daemon=True)
        self._thread.start()

    # --- the zenoh side -------------------------------------------------------------------

    def attach(self, node_or_session: Node | zenoh.Session) -> None:
        """Subscribe to ``wmr/<robot>/**`` on a Node's session or a plain zenoh session."""
        if self._closed:
            raise RuntimeError("Recorder.attach after close")
        session = node_or_session.session if isinstance(node_or_session, Node) else node_or_session
        self._subscribers.append(session.declare_subscriber(self.key_expr, self._on_sample))

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: queue and return
        if sample.kind != zenoh.SampleKind.PUT or self._stopping.is_set():
            return
        if self._skip and str(sample.key_expr) in self._skip:
            return
        try:
            self._queue.put_nowait((str(sample.key_expr), time.time_ns(), sample.payload.to_bytes()))
        except queue.Full:
            self.dropped += 1

    # --- results ----------------------------------------------------------------------------

    @property
    def stats(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        with self._lock:
            return dict(self._counts)

    @property
    def messages(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    @property
    def error(self) -> BaseException | None:
        """The writer thread's error, if it failed (the file was then finished if possible)."""
        return self._error

    def check(self) -> None:
        """Raise the writer thread's error, if any."""
        if self._error is not None:
            raise self._error

    def close(self) -> dict[str, int]:
        """Stop subscribing, write what is queued, finish the file; messages per topic.

        Safe to call twice; raises the writer thread's error, if any.
        """
        if not self._closed:
            self._closed = True
            for sub in self._subscribers:
                with contextlib.suppress(Exception):
                    sub.undeclare()
            self._subscribers.clear()
            self._stopping.set()
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(_WAKE)
            self._thread.join()
        self.check()
        return self.stats

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the writer thread ------------------------------------------------------------------

    def _run(self) -> None:
        try:
            next_sync = time.monotonic() + self.flush_interval
            while True:
                timeout = next_sync - time.monotonic()
                try:
                    item = self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
                except queue.Empty:
                    item = _WAKE
                if item is not _WAKE:
                    self._write(*item)
                elif self._stopping.is_set() and self._queue.empty():
                    break
                if time.monotonic() >= next_sync:
                    if self._dirty:
                        self._sync()
                    next_sync = time.monotonic() + self.flush_interval
        except BaseException as exc:
            self._error = exc
            log.error("recorder: writing %s failed: %r; finishing the file", self.path, exc)
        finally:
            self._stopping.set()
            self._finish()

    def _write(self, topic: str, log_time: int, data: bytes) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._register(topic)
        stamp, is_json = publish_time(data, log_time)
        if not is_json and topic not in self._not_json:
            self._not_json.add(topic)
            log.warning("recorder: payload on %s is not JSON; recorded as it is", topic)
        self._sequence[channel] += 1
        self._writer.add_message(
            channel_id=channel,
            log_time=log_time,
            data=data,
            publish_time=stamp,
            sequence=self._sequence[channel] % 2**32,
        )
        with self._lock:
            self._counts[topic] += 1
        self._dirty = True

    def _register(self, topic: str) -> int:
        kind = message_type(topic)
        schema_id = 0
        if kind is not None:
            schema_id = self._schemas.get(kind.__name__, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(kind.__name__, "jsonschema", json_schema(kind))
                self._schemas[kind.__name__] = schema_id
        return int(self._writer.register_channel(topic, "json", schema_id))

    def _sync(self) -> None:
        self._writer.flush()  # closes the chunk in progress and flushes the stream
        os.fsync(self._file.fileno())
        self._dirty = False

    def _finish(self) -> None:
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except BaseException as exc:
            if self._error is None:
                self._error = exc
            log.error("recorder: could not finish %s: %r (read it with read_mcap)", self.path, exc)
        finally:
            self._file.close()


# --- reading, including files cut short by kill -9 -------------------------------------------


class _ExactReader:
    """A file whose short read raises EndOfFile: the stream reader then stops at a cut."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n > 0 and len(data) < n:
            raise EndOfFile()
        return data


class McapFile:
    """Sequential reading of an MCAP file, finished or cut short (``truncated`` tells which,
    once :meth:`messages` has run to the end). Errors are ConfigErrors naming the file."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.truncated = False

    def messages(self) -> Iterator[tuple[Channel, Message]]:
        """(channel, message) records in file order."""
        self.truncated = False
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - closed below, also when the caller stops early
        except OSError as exc:
            raise ConfigError(f"cannot read {self.path}: {exc.strerror}") from None
        channels: dict[int, Channel] = {}
        try:
            reader = StreamReader(cast(Any, _ExactReader(f)), validate_crcs=True)
            records = reader.records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except EndOfFile:
                    self.truncated = True
                    return
                except InvalidMagic:
                    raise ConfigError(f"{self.path} is not an MCAP file") from None
                except Exception as exc:  # struct.error, CRC, zstd, unicode ...: a damaged file
                    raise ConfigError(f"{self.path}: corrupt MCAP ({type(exc).__name__}: {exc})") from None
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is not None:
                        yield channel, record
        finally:
            f.close()


def read_mcap(path: str | os.PathLike[str]) -> list[tuple[str, int, bytes]]:
    """Every message of an MCAP file as (topic, log_time ns, payload), in file order.

    A file cut short (kill -9: no summary, no footer, maybe half a record) yields the
    messages before the cut. Not an MCAP file or corrupt -> ConfigError.
    """
    return [(ch.topic, msg.log_time, msg.data) for ch, msg in McapFile(path).messages()]


# --- wmr record ------------------------------------------------------------------------------

EPILOG = """\
examples:
  wmr record --out runs/lab1.mcap                      # robot "sim" (or $WMR_ROBOT) until Ctrl-C
  wmr record --out r.mcap --robot bot1 --duration 60 --connect tcp/192.168.1.10:7447

Open the file in Foxglove/Lichtblick or PlotJuggler, or read it with the mcap library.
The file is fsynced every 0.5 s: a crash or kill -9 loses at most the last second.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr record",
        description="Record every key under wmr/<robot>/** to an MCAP file (JSON messages with JSON Schemas).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="output MCAP file (must not exist unless --force)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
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


def zenoh_error(exc: Exception) -> ConfigError:
    """A zenoh error (e.g. no router at --connect) as a one-line ConfigError."""
    text = str(exc).split("  at ", 1)[0].strip()  # drop zenoh's Rust source location
    return ConfigError(f"zenoh: {text} (is a router running there? see --connect)")


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    duration = None if a.duration is None else require_positive("--duration", a.duration)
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

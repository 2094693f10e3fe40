"""``wmr record``: every key of a robot to an MCAP file that Foxglove/Lichtblick, PlotJuggler
and the ``mcap`` library read.

One channel per key (topic = the full key, e.g. ``wmr/sim/pose``), message encoding ``json``,
and the message type's JSON Schema (encoding ``jsonschema``, named after the type) when the key
is in :data:`wmr.keys.KEYS`; other keys get no schema (id 0). ``log_time`` is the receive time,
``publish_time`` the message's own ``stamp`` when it has one (both ns since the epoch).

Durability: zenoh's callback threads only queue ``(key, receive time, payload)``; one writer
thread writes the file. At least every :data:`FLUSH_INTERVAL_S` it closes the chunk in progress
and writes it, in one call, where the previous sync ended, followed by a trailer (DataEnd, a
Footer without summary, magic), then fsyncs (:class:`_SyncedStream`). So the file on disk is a
complete, unindexed MCAP after every sync: a ``kill -9`` loses at most the last second and
what is left opens with ``mcap.reader.make_reader``, Foxglove/Lichtblick and PlotJuggler (read
linearly, for want of a summary). A normal stop (Ctrl-C, SIGTERM, ``--duration``) and any
exception finish the file with summary and indexes in place of the trailer.
:func:`read_mcap` also reads a file cut short in the middle of a record (an older recorder's,
or a power loss), and ``wmr record --recover IN OUT`` (:func:`recover`) rewrites any of these
into a finished, indexed MCAP.
"""

from __future__ import annotations

import contextlib
import importlib.util
import itertools
import json
import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, cast

import msgspec
import zenoh
from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.common.node import Node
from wmr import __version__, keys
from wmr import messages as m
from wmr.errors import ConfigError, require_positive

log = logging.getLogger("wmr")

FLUSH_INTERVAL_S = 0.5  #: chunk close + write + fsync at least this often, s (kill -9 loses less)
CHUNK_SIZE = 1024 * 1024  #: a chunk is also closed when it grows past this many bytes
COMMIT_BYTES = 8 * CHUNK_SIZE  #: closed chunks are also written (and fsynced) once this many bytes wait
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


def _trailer() -> bytes:
    """DataEnd (no data CRC), a Footer saying "no summary", and the closing magic."""
    b = RecordBuilder()
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    return bytes(b.end()) + MCAP_MAGIC


TRAILER = _trailer()


class _SyncedStream:
    """The stream the mcap Writer writes to: bytes stay in memory until :meth:`commit` writes
    them to the file in one call at the end of what was committed before, over the previous
    trailer, and (unless ``finished``) a new trailer after them, then fsyncs.

    The file therefore only ever grows from one complete MCAP to the next (a kill during that
    one write call, microseconds every half second, leaves a cut file that :func:`read_mcap`
    and :func:`recover` still read); ``tell`` is the offset in the file the Writer's indexes need.
    """

    def __init__(self, f: IO[bytes]) -> None:
        self._fd = f.fileno()
        self._pending: list[bytes] = []
        self._pending_len = 0
        self._committed = 0  #: bytes of the file before its trailer

    def write(self, data: bytes) -> int:
        self._pending.append(bytes(data))
        self._pending_len += len(data)
        return len(data)

    def tell(self) -> int:
        return self._committed + self._pending_len

    @property
    def pending(self) -> int:
        """Bytes written by the Writer and not yet to the file."""
        return self._pending_len

    def flush(self) -> None:
        """Nothing: only :meth:`commit` writes to the file."""

    def commit(self, finished: bool = False) -> None:
        """Write what is pending (and a trailer unless ``finished``) to the file and fsync it."""
        data = b"".join(self._pending) + (b"" if finished else TRAILER)
        view, at = memoryview(data), self._committed
        while view:  # one call unless the kernel writes less (more than 2 GB, or a signal)
            n = os.pwrite(self._fd, view, at)
            view, at = view[n:], at + n
        self._committed += self._pending_len
        self._pending.clear()
        self._pending_len = 0
        if finished:
            os.ftruncate(self._fd, self._committed)  # no-op: a summary is longer than TRAILER
        os.fsync(self._fd)


class Recorder:
    """Record every key under ``wmr/<robot>/**`` of the sessions it is attached to::

        rec = Recorder("run.mcap", "sim")   # the file exists (valid, empty) from here on
        rec.attach(node)                    # a services.common.node.Node or a zenoh.Session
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
        self.key_expr = keys.every_key(robot)
        self.flush_interval = require_positive("flush_interval", flush_interval)
        if self.path.exists() and not overwrite:
            raise ConfigError(f"{self.path} already exists (refusing to overwrite a recording; use --force)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(self.path, "wb", buffering=0)  # noqa: SIM115 - closed by the writer thread
        except OSError as exc:
            raise ConfigError(f"cannot write {self.path}: {exc.strerror}") from None
        self._stream = _SyncedStream(self._file)
        self._writer = Writer(cast(Any, self._stream), chunk_size=chunk_size, compression=_compression())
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
        self._skip = () if frames else (keys.key(robot, "camera/frame"),)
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
                    if self._stream.pending > COMMIT_BYTES:  # camera frames: bound the memory held
                        self._stream.commit()  # whole records only: the Writer writes no half one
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
        self._writer.flush()  # closes the chunk in progress (into the stream's memory)
        self._stream.commit()
        self._dirty = False

    def _finish(self) -> None:
        try:
            self._writer.finish()
            self._stream.commit(finished=True)
        except BaseException as exc:
            if self._error is None:
                self._error = exc
            log.error("recorder: could not finish %s: %r (read it with read_mcap)", self.path, exc)
        finally:
            self._file.close()


# --- reading, including files cut short by kill -9 -------------------------------------------


class _ExactReader:
    """A file whose short read raises EndOfFile: the stream reader then stops at a cut.

    A read longer than what is left of the file is a cut too (a record's length field written
    but not the record), and is refused before any memory is allocated for it.
    """

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self._size = os.fstat(f.fileno()).st_size

    def read(self, n: int = -1) -> bytes:
        if n > 0 and n > self._size - self._f.tell():
            raise EndOfFile()
        data = self._f.read(n)
        if n > 0 and len(data) < n:
            raise EndOfFile()
        return data


McapRecord = Header | Schema | Channel | Message | Metadata | Attachment


class McapFile:
    """Sequential reading of an MCAP file, finished or cut short (``truncated`` tells which,
    once :meth:`records` or :meth:`messages` has run to the end). Errors are ConfigErrors
    naming the file; with ``keep_going`` a damaged record ends the reading instead, as a cut
    does (``damage`` then says what was wrong and where)."""

    def __init__(self, path: str | os.PathLike[str], keep_going: bool = False) -> None:
        self.path = Path(path)
        self.keep_going = keep_going
        self.truncated = False
        self.damage = ""

    def records(self) -> Iterator[McapRecord]:
        """Header, Schema, Channel, Message, Metadata and Attachment records in file order
        (the records inside chunks included; indexes and summary left out)."""
        self.truncated = False
        self.damage = ""
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - closed below, also when the caller stops early
        except OSError as exc:
            raise ConfigError(f"cannot read {self.path}: {exc.strerror}") from None
        try:
            exact = _ExactReader(f)
            reader = StreamReader(cast(Any, exact), validate_crcs=True, record_size_limit=None)
            records = reader.records
            while True:
                at = f.tell()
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
                    if not self.keep_going or at == 0:
                        raise ConfigError(f"{self.path}: corrupt MCAP ({type(exc).__name__}: {exc})") from None
                    self.truncated = True
                    self.damage = f"damaged record near byte {at} ({type(exc).__name__}: {exc})"
                    return
                if isinstance(record, (Header, Schema, Channel, Message, Metadata, Attachment)):
                    yield record
        finally:
            f.close()

    def messages(self) -> Iterator[tuple[Channel, Message]]:
        """(channel, message) records in file order."""
        channels: dict[int, Channel] = {}
        for record in self.records():
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is not None:
                    yield channel, record


def read_mcap(path: str | os.PathLike[str]) -> list[tuple[str, int, bytes]]:
    """Every message of an MCAP file as (topic, log_time ns, payload), in file order.

    A file cut short (kill -9 mid-write: no summary, no footer, maybe half a record) yields
    the messages before the cut. Not an MCAP file or corrupt -> ConfigError.
    """
    return [(ch.topic, msg.log_time, msg.data) for ch, msg in McapFile(path).messages()]


class Recovered(msgspec.Struct, frozen=True):
    """What :func:`recover` wrote."""

    messages: int
    channels: int
    truncated: bool  #: the input was cut short (or damaged) rather than finished
    damage: str = ""  #: the damaged record the input was read up to, if any
    orphans: int = 0  #: messages left out because their channel record was lost


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str], *, overwrite: bool = False) -> Recovered:
    """Rewrite the MCAP file ``src`` -- finished, cut short by a kill, or damaged after some
    point -- into a finished, indexed MCAP ``dst`` (summary, chunk indexes, statistics) with
    every schema, channel, message, metadata and attachment read before the cut or damage.

    ``dst`` appears complete or not at all (written to a temporary file, then renamed).
    Raises ConfigError if ``src`` cannot be read or is not an MCAP file, if ``dst`` exists
    (unless ``overwrite``) or is ``src``.
    """
    src_path, dst_path = Path(src), Path(dst)
    if dst_path.exists():
        if src_path.exists() and os.path.samefile(src_path, dst_path):
            raise ConfigError(f"--recover: the output {dst_path} is the input; write to another file")
        if not overwrite:
            raise ConfigError(f"{dst_path} already exists (refusing to overwrite a recording; use --force)")
    mf = McapFile(src_path, keep_going=True)
    records = mf.records()
    first = next(records, None)  # not an MCAP file or unreadable: an error before dst is created
    header = first if isinstance(first, Header) else Header(profile="", library="")
    tmp = dst_path.with_name(f".{dst_path.name}.{os.getpid()}.partial")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages = orphans = 0
    try:
        dst_path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            w = Writer(f, chunk_size=CHUNK_SIZE, compression=_compression())
            w.start(profile=header.profile, library=header.library or f"wmr-dob {__version__} (recovered)")
            rest = records if first is header else itertools.chain([first] if first else [], records)
            for r in rest:
                if isinstance(r, Schema):
                    if r.id not in schemas and r.id != 0:
                        schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    if r.id not in channels:
                        channels[r.id] = w.register_channel(
                            r.topic, r.message_encoding, schemas.get(r.schema_id, 0), dict(r.metadata)
                        )
                elif isinstance(r, Message):
                    channel = channels.get(r.channel_id)
                    if channel is None:
                        orphans += 1
                        continue
                    w.add_message(channel, r.log_time, r.data, r.publish_time, r.sequence)
                    messages += 1
                elif isinstance(r, Metadata):
                    w.add_metadata(r.name, dict(r.metadata))
                elif isinstance(r, Attachment):
                    w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dst_path)
    except OSError as exc:
        raise ConfigError(f"cannot write {dst_path}: {exc.strerror}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return Recovered(messages, len(channels), mf.truncated, mf.damage, orphans)


def format_recovered(src: str | os.PathLike[str], dst: str | os.PathLike[str], r: Recovered) -> str:
    how = "finished" if not r.truncated else (f"read up to a {r.damage}" if r.damage else "cut short")
    text = f"recovered {dst}: {r.messages} messages on {r.channels} channels from {src} ({how})"
    if r.orphans:
        text += f"; {r.orphans} messages left out (their channel record was lost)"
    return text

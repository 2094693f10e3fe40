"""What every service process shares: zenoh configuration, the asyncio bridge for zenoh's
callback threads, typed publish/subscribe/queryable helpers with bad-input counters, a
liveliness token, and clean shutdown on SIGINT/SIGTERM.

Zenoh calls our callbacks on its own threads. They never block and never call zenoh: they
hand the sample to the event loop with ``call_soon_threadsafe`` and return.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import zenoh

from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import CommandEvent, CommandReply, Message, decode, encode

log = logging.getLogger("wmr")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
#: env: a zenoh JSON5 file for every client or peer session that names none (TLS, user/password)
ZENOH_CONFIG_ENV = "WMR_ZENOH_CONFIG"
T = TypeVar("T", bound=Message)


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the zenoh network. Filled from a file, then env, then flags."""

    mode: str = "client"  #: "client" (to a router), "peer" or "router"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False  #: off by default: tests and labs must not find strangers
    lease_ms: int = 1000  #: a dead process is noticed within about this time
    config_file: str | None = None  #: a zenoh JSON5 config applied first

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ConfigError(f"zenoh mode must be client, peer or router, got {self.mode!r}")
        if self.lease_ms < 100:
            raise ConfigError(f"zenoh lease_ms must be >= 100, got {self.lease_ms}")
        for e in (*self.connect, *self.listen):
            if "/" not in e:
                raise ConfigError(f"zenoh endpoint {e!r} must look like tcp/127.0.0.1:7447")


def zenoh_config(s: ZenohSettings) -> zenoh.Config:
    """A zenoh.Config from ``s``: the file (if any; a client or peer without one takes the file
    named by ``$WMR_ZENOH_CONFIG``, a router never does), then our settings on top."""
    path = s.config_file
    if not path and s.mode != "router":
        path = os.environ.get(ZENOH_CONFIG_ENV) or None
    if path:
        try:
            cfg = zenoh.Config.from_file(path)
        except Exception as exc:  # zenoh raises its own error type with the parser's message
            raise ConfigError(f"zenoh config {path}: {exc}") from None
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(s.mode))
    cfg.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(s.multicast_scouting))
    cfg.insert_json5("transport/link/tx/lease", json.dumps(s.lease_ms))
    cfg.insert_json5("transport/link/tx/keep_alive", json.dumps(4))
    return cfg


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=os.environ.get("WMR_ROBOT", "sim"), help="robot name in the keys (env WMR_ROBOT)")
    p.add_argument(
        "--connect",
        action="append",
        help=f"zenoh endpoint to connect to, repeatable (env WMR_CONNECT, default {DEFAULT_ROUTER})",
    )
    p.add_argument("--listen", action="append", help="zenoh endpoint to listen on, repeatable")
    p.add_argument("--mode", choices=("client", "peer", "router"), help="zenoh mode (default client)")
    p.add_argument("--zenoh-config", help=f"zenoh JSON5 config file applied before the flags (env {ZENOH_CONFIG_ENV})")
    p.add_argument("--log-level", default=os.environ.get("WMR_LOG", "INFO"), help="DEBUG, INFO, WARNING")


def zenoh_settings_from_args(a: argparse.Namespace) -> ZenohSettings:
    env_connect = os.environ.get("WMR_CONNECT")
    connect = tuple(a.connect) if a.connect else (tuple(env_connect.split(",")) if env_connect else (DEFAULT_ROUTER,))
    return ZenohSettings(
        mode=a.mode or "client",
        connect=connect,
        listen=tuple(a.listen or ()),
        config_file=a.zenoh_config,
    )


def load_config_file(path: str | None) -> dict[str, Any]:
    """A service's TOML config file as a dict (empty if no path)."""
    if not path:
        return {}
    import tomllib

    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"config file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: {exc}") from None


@dataclass
class Node:
    """One service's zenoh session with typed helpers, owned by an asyncio loop."""

    name: str
    robot: str
    session: zenoh.Session
    loop: asyncio.AbstractEventLoop
    rejected: Counter[str] = field(default_factory=Counter)  #: bad inputs per key
    unsent: Counter[str] = field(default_factory=Counter)  #: own messages not published (out of range)
    _unsent_logged: dict[str, float] = field(default_factory=dict)
    _keep: list[Any] = field(default_factory=list)
    _commands: set[str] = field(default_factory=set)
    _events: Callable[[Message], None] | None = None
    closed: bool = False  #: set when the service shuts down: no more handlers run

    def key(self, suffix: str) -> str:
        return keys.key(self.robot, suffix)

    def allowed_key(self, suffix: str, role: str) -> str:
        """The key of ``suffix``, once the key table lets this service ``role`` ("write"/"read") it:
        a declaration outside the service's rows is a ConfigError, so the service fails at start."""
        keys.check_role(self.name, suffix, role)
        return self.key(suffix)

    def raw_publisher(self, suffix: str, **options: Any) -> Any:
        """A zenoh publisher on ``suffix`` for payloads that are no :class:`Message` (camera frames)."""
        pub = self.session.declare_publisher(self.allowed_key(suffix, "write"), **options)
        self._keep.append(pub)
        return pub

    def raw_subscriber(self, suffix: str, on_sample: Callable[[zenoh.Sample], None], key: str | None = None) -> str:
        """A zenoh subscriber on ``suffix`` whose callback gets the samples on the zenoh thread.

        ``key``: the same row's key elsewhere (another robot's camera frames, say) instead of this
        robot's. Returns the key subscribed to."""
        own = self.allowed_key(suffix, "read")
        self._keep.append(self.session.declare_subscriber(key or own, on_sample))
        return key or own

    def publisher(self, suffix: str) -> Callable[[Message], None]:
        """A function that publishes a message on ``suffix`` as JSON."""
        pub = self.raw_publisher(
            suffix, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP
        )

        key = self.key(suffix)

        def put(msg: Message) -> None:
            if self.closed:  # a late callback during shutdown: the publisher may be gone
                return
            try:
                data = encode(msg)
                decode(type(msg), data)  # the receivers' bounds: never send what they must refuse
            except ValueError as exc:  # a non-finite or out-of-range value: dropped, counted, logged
                self.unsent[key] += 1
                now = time.monotonic()
                if now - self._unsent_logged.get(key, -math.inf) >= 1.0:  # at most once a second
                    self._unsent_logged[key] = now
                    log.error("%s: not published on %s (%d so far): %s", self.name, key, self.unsent[key], exc)
                return
            pub.put(data)

        return put

    def subscribe(self, suffix: str, kind: type[T], handler: Callable[[T], None]) -> None:
        """Call ``handler`` on the event loop with each valid message on ``suffix``.

        Invalid payloads (bad JSON, wrong schema, NaN) are counted in ``rejected`` and logged,
        never passed on.
        """
        key = self.key(suffix)  # raw_subscriber below checks it against the key table

        def deliver(payload: bytes) -> None:
            try:
                msg = decode(kind, payload)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                self.reject(key, str(exc))
                return
            try:
                handler(msg)
            except ConfigError as exc:  # the handler refused a valid-looking message
                self.reject(key, str(exc))

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: hand over and return
            self.hand_over(deliver, sample.payload.to_bytes())

        self.raw_subscriber(suffix, on_sample)

    def queryable(
        self, suffix: str, kind: type[T], handler: Callable[[T], CommandReply | Awaitable[CommandReply]]
    ) -> None:
        """Answer queries on ``suffix``: the payload is parsed as ``kind`` and ``handler``'s
        CommandReply is sent back; a bad payload gets ok=false with the parser's reason."""
        key = self.allowed_key(suffix, "write")

        async def answer(query: zenoh.Query, payload: bytes) -> None:
            parsed: dict[str, Any] = {}
            try:
                req = decode(kind, payload or b"{}")
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                self.reject(key, str(exc))
                reply = CommandReply(ok=False, error=f"bad {kind.__name__}: {exc}")
            except Exception as exc:  # anything else the parser raises: still an answer
                self.reject(key, f"{type(exc).__name__}: {exc}")
                reply = CommandReply(ok=False, error=f"bad {kind.__name__}: {type(exc).__name__}: {exc}")
            else:
                parsed = msgspec.to_builtins(req)
                try:
                    out = handler(req)
                    reply = await out if asyncio.iscoroutine(out) else out  # type: ignore[assignment]
                except ConfigError as exc:
                    reply = CommandReply(ok=False, error=str(exc))
                except (asyncio.CancelledError, KeyboardInterrupt, SystemExit):
                    raise
                except BaseException as exc:  # a bug in a handler: the query is still answered
                    log.exception("%s: %s failed", self.name, key)
                    reply = CommandReply(ok=False, error=f"{suffix} failed: {type(exc).__name__}: {exc}")
            try:
                data = encode(reply)
                decode(CommandReply, data)  # what the asker can read (an error within 4096 characters, ...)
            except ValueError as exc:  # a handler's reply that cannot be sent: an error reply instead
                log.error("%s: the reply to %s cannot be sent: %s", self.name, key, exc)
                reply = CommandReply(ok=False, error=f"{suffix}: the reply could not be sent: {str(exc)[:1000]}")
                data = encode(reply)
            try:
                query.reply(query.key_expr, data, encoding=zenoh.Encoding.APPLICATION_JSON)
            finally:
                query.drop()
            self._announce(suffix, parsed, reply)

        def on_query(query: zenoh.Query) -> None:  # zenoh thread
            payload = query.payload.to_bytes() if query.payload is not None else b""
            self.hand_over(lambda: self.loop.create_task(answer(query, payload)))

        self._keep.append(self.session.declare_queryable(key, on_query))
        self._commands.add(key)

    def _announce(self, suffix: str, request: dict[str, Any], reply: CommandReply) -> None:
        """Publish what was just answered on ``events`` (a publisher declared on first use)."""
        if self._events is None:
            self._events = self.publisher("events")
        event = CommandEvent(
            stamp=time.time(), service=self.name, command=suffix, request=request, ok=reply.ok, error=reply.error
        )
        try:
            decode(CommandEvent, encode(event))
        except ValueError:  # the request as parsed is too deep or too big to echo (a valid one is 2 deeper)
            event = msgspec.structs.replace(event, request={})
        try:
            self._events(event)
        except (ValueError, zenoh.ZError) as exc:  # the reply went out; an event that cannot is only logged
            log.warning("%s: could not publish the event of %s: %s", self.name, suffix, exc)

    def refuse_unknown(self, group: str) -> None:
        """Answer any query under ``<group>/`` that no queryable of this node serves with
        ok=false naming the known commands (and count it), instead of leaving it unanswered."""
        base = keys.robot_prefix(self.robot)
        prefix = f"{base}{group}/"

        def on_query(query: zenoh.Query) -> None:  # zenoh thread
            key = str(query.key_expr)
            if key in self._commands:
                query.drop()  # the command's own queryable answers
                return
            known = sorted(k.removeprefix(base) for k in self._commands if k.startswith(prefix))
            self.hand_over(self.reject, key, "unknown command")
            reply = CommandReply(ok=False, error=f"unknown command {key!r}; known: {', '.join(known)}")
            query.reply(query.key_expr, encode(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
            query.drop()

        self._keep.append(self.session.declare_queryable(prefix + "**", on_query))

    def hand_over(self, fn: Callable[..., Any], *args: Any) -> None:
        """From a zenoh thread: run ``fn(*args)`` on the event loop (dropped once it closed, or
        once the node is shutting down: a sample queued before the shutdown must not reach a
        handler whose publishers are already gone)."""

        def run() -> None:
            if not self.closed:
                fn(*args)

        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(run)

    def reject(self, key: str, reason: str) -> None:
        self.rejected[key] += 1
        n = self.rejected[key]
        if n <= 5 or n % 1000 == 0:  # log the first few and then every thousandth
            log.warning("%s: rejected input on %s (%d so far): %s", self.name, key, n, reason)

    def watch_liveliness(self, pattern: str, handler: Callable[[str, bool], None]) -> None:
        """``handler(key, alive)`` on the loop for every token matching ``pattern`` (incl. existing);
        the key table must list this service among the liveliness watchers."""
        keys.check_role(self.name, "alive/<service>", "read")

        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self.hand_over(handler, str(sample.key_expr), alive)

        self._keep.append(self.session.liveliness().declare_subscriber(pattern, on_sample, history=True))


async def serve(
    name: str,
    robot: str,
    settings: ZenohSettings,
    body: Callable[[Node], Awaitable[None]],
    stop: asyncio.Event | None = None,
) -> None:
    """Open a session, declare ``alive/<name>``, run ``body(node)`` until it returns or
    ``stop`` is set, then cancel it, await it and close the session, in that order."""
    loop = asyncio.get_running_loop()
    session = await asyncio.to_thread(zenoh.open, zenoh_config(settings))
    node = Node(name, robot, session, loop)
    stop = stop or asyncio.Event()
    task = asyncio.ensure_future(body(node))
    # Run the body up to its first await before saying "alive": a service declares its
    # subscribers and queryables first thing, so whoever waits for the token and then sends
    # a command finds the command's queryable in place (declarations reach the router in order).
    await asyncio.sleep(0)
    token = session.liveliness().declare_token(keys.alive_key(robot, name))
    waiter = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in (task, waiter):
            t.cancel()
        for t in (task, waiter):
            with contextlib.suppress(asyncio.CancelledError):
                await t
        node.closed = True
        token.undeclare()
        for entity in reversed(node._keep):
            with contextlib.suppress(Exception):
                entity.undeclare()
        session.close()
    if not task.cancelled() and task.exception() is not None:
        raise task.exception()  # type: ignore[misc]


def run_service(
    name: str,
    robot: str,
    settings: ZenohSettings,
    body: Callable[[Node], Awaitable[None]],
    log_level: str = "INFO",
) -> int:
    """:func:`serve` as a process's main: SIGINT and SIGTERM stop it cleanly."""
    logging.basicConfig(level=log_level.upper(), format=f"%(asctime)s {name} %(levelname)s %(message)s")

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(name, robot, settings, body, stop)

    log.info("starting %s for robot %r", name, robot)
    asyncio.run(main())
    log.info("%s stopped", name)
    return 0


def now() -> float:
    """Wall-clock stamp, s since the epoch."""
    return time.time()

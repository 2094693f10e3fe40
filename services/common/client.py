"""Talking to a running stack from outside it: a client session, queries, zenoh errors as one line."""

from __future__ import annotations

import asyncio
import re

import zenoh

from services.common.node import ZenohSettings, zenoh_config
from wmr.errors import ConfigError
from wmr.messages import CommandReply, Message, decode, encode


def zenoh_error_text(exc: BaseException, where: bool = True) -> str:
    """A zenoh error as one readable line: no Rust source locations, the parser's message (with
    its line and column when ``where``)."""
    text = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc)).replace("\\n", "\n")  # Debug-escaped newlines
    syntax = re.search(r"-->\s*(\d+):(\d+).*?\n\s*=\s*([^\"\n]+)", text, re.S)
    msg = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if syntax:
        text = syntax[3].strip()
        if where:
            text = f"syntax error at line {syntax[1]}, column {syntax[2]}: {text}"
    elif msg:
        loc = re.search(r"line: (\d+), column: (\d+)", text)
        text = msg[1] + (f" (line {loc[1]}, column {loc[2]})" if loc and where else "")
    elif "unknown key" in text:
        text = "unknown key"
    return " ".join(text.split()).rstrip(".")


def open_client(connect: str) -> zenoh.Session:
    """A client session to the router at ``connect``, or ConfigError saying to start the stack."""
    try:
        return zenoh.open(zenoh_config(ZenohSettings(connect=(connect,))))
    except Exception as exc:  # zenoh.ZError: nothing listens there
        raise ConfigError(
            f"cannot reach a zenoh router at {connect}: is the stack running (`make run` or `wmr up`)? "
            f"({zenoh_error_text(exc)})"
        ) from None


def load_zenoh_file(path: str) -> zenoh.Config:
    """``zenoh.Config.from_file(path)``, or ConfigError "zenoh config PATH: the problem"."""
    try:
        with open(path, "rb"):  # the reasons zenoh's parser would not name clearly
            pass
    except FileNotFoundError:
        raise ConfigError(f"zenoh config {path}: no such file") from None
    except OSError as exc:  # permission denied (also on a folder on the way), a folder, ...
        raise ConfigError(f"zenoh config {path}: cannot read it: {exc.strerror}") from None
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:  # zenoh.ZError with the parser's message
        raise ConfigError(f"zenoh config {path}: {zenoh_error_text(exc)}") from None


async def query(session: zenoh.Session, key: str, request: Message, timeout: float = 2.0) -> CommandReply:
    """Send a command and wait for its CommandReply (in a thread: zenoh's get blocks)."""

    def ask() -> CommandReply:
        replies = session.get(key, payload=encode(request), timeout=timeout)
        for r in replies:
            if r.ok is not None:
                return decode(CommandReply, r.ok.payload.to_bytes())
            return _error_reply(r)
        return CommandReply(ok=False, error=f"no answer on {key} within {timeout} s (is the service running?)")

    return await asyncio.to_thread(ask)


def _error_reply(r: zenoh.Reply) -> CommandReply:
    err = r.err
    text = err.payload.to_bytes().decode(errors="replace") if err is not None else "empty reply"
    return CommandReply(ok=False, error=f"error reply: {text}")


def query_sync(session: zenoh.Session, key: str, request: Message, timeout: float = 2.0) -> CommandReply:
    """:func:`query` for plain (non-async) callers."""
    for r in session.get(key, payload=encode(request), timeout=timeout):
        if r.ok is not None:
            return decode(CommandReply, r.ok.payload.to_bytes())
        return _error_reply(r)
    return CommandReply(ok=False, error=f"no answer on {key} within {timeout} s (is the service running?)")


def zenoh_error(exc: Exception) -> ConfigError:
    """A zenoh error (e.g. no router at --connect) as a one-line ConfigError."""
    return ConfigError(f"zenoh: {zenoh_error_text(exc)} (is a router running there? see --connect)")

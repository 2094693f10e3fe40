"""``wmr router``: a zenoh router on its own, for the compose stack and for robot and laptop on
different machines.

Without ``--config`` it is the router ``wmr up`` runs (client lease 1 s, multicast scouting
off), on ``tcp/127.0.0.1:7447`` unless ``--listen`` says otherwise. With ``--config FILE`` the
file is zenoh's configuration as written (listen endpoints, TLS certificates, user/password
authentication, scouting, ...; see ``docker/zenoh/``); ``--listen`` and ``--connect`` replace
the file's endpoints and ``--cfg KEY:VALUE`` sets any single key last. The mode is always
``router``. Runs until SIGINT or SIGTERM, then closes the session and exits 0. A bad file, a
bad value or an endpoint it cannot listen on is one line naming the file or endpoint and the
problem, exit status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
from typing import Any

import zenoh

from services.common.client import load_zenoh_file, zenoh_error_text
from services.common.node import DEFAULT_ROUTER, ZenohSettings, zenoh_config
from wmr.errors import ConfigError

EPILOG = """\
examples:
  wmr router                                          # tcp/127.0.0.1:7447, this machine only
  wmr router --listen tcp/0.0.0.0:7447                # every interface (in a container)
  wmr router --config docker/zenoh/router-tls.json5   # TLS and user/password (docker/README.md)
  wmr router --config router.json5 --cfg 'transport/auth/usrpwd/dictionary_file:"/run/secrets/users"'
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr router",
        description="Run a zenoh router until Ctrl-C or SIGTERM (loopback by default).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", metavar="FILE", help="zenoh JSON5 configuration file (endpoints, TLS, authentication)")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable; replaces the file's (default without --config: {DEFAULT_ROUTER})",
    )
    p.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="router to connect to, repeatable; replaces the file's"
    )
    p.add_argument(
        "--log-level",
        default=os.environ.get("WMR_LOG", "WARNING"),
        help="zenoh's log level: DEBUG, INFO, WARNING, ERROR (env WMR_LOG, default WARNING; RUST_LOG wins)",
    )
    p.add_argument(
        "--cfg",
        action="append",
        metavar="KEY:VALUE",
        help="set one zenoh configuration key to a JSON5 value, applied last, repeatable "
        "(a value that is not JSON5 is taken as a string)",
    )
    return p


def _check_endpoints(flag: str, endpoints: list[str] | None) -> None:
    for e in endpoints or ():
        proto, sep, address = e.partition("/")
        if not sep or not proto or not address:
            raise ConfigError(f"{flag} {e!r}: an endpoint looks like tcp/127.0.0.1:7447 or tls/0.0.0.0:7448")


def set_key(cfg: zenoh.Config, item: str) -> None:
    """Apply one ``--cfg KEY:VALUE``; ConfigError naming it if the key or value is wrong."""
    key, sep, value = item.partition(":")
    key = key.strip().strip("/")
    if not sep or not key or not value.strip():
        raise ConfigError(f"--cfg {item!r}: expected KEY:VALUE, e.g. 'listen/endpoints:[\"tcp/0.0.0.0:7447\"]'")
    try:
        cfg.insert_json5(key, value)
        return
    except Exception as exc:  # zenoh.ZError: an unknown key, not JSON5, or the wrong type
        first = zenoh_error_text(exc, where=False)
    if first == "unknown key":
        raise ConfigError(f"--cfg {item!r}: zenoh has no configuration key {key!r}")
    try:
        cfg.insert_json5(key, json.dumps(value))  # a bare word: as a string
    except Exception:
        raise ConfigError(f"--cfg {item!r}: {first} (the value is JSON5: quote strings)") from None


def router_config(a: argparse.Namespace) -> zenoh.Config:
    """The router's zenoh.Config from the parsed flags; ConfigError naming what is wrong."""
    _check_endpoints("--listen", a.listen)
    _check_endpoints("--connect", a.connect)
    if a.config is None:
        cfg = zenoh_config(
            ZenohSettings(mode="router", connect=tuple(a.connect or ()), listen=tuple(a.listen or (DEFAULT_ROUTER,)))
        )
    else:
        cfg = load_zenoh_file(a.config)
        cfg.insert_json5("mode", json.dumps("router"))
        if a.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(a.listen))
        if a.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(a.connect))
    for item in a.cfg or ():
        set_key(cfg, item)
    return cfg


def _json(cfg: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(cfg.get_json(key))
    except Exception:  # an unknown key (older zenoh)
        return None


def listen_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints a router with ``cfg`` listens on (zenoh keeps a per-mode default)."""
    eps = _json(cfg, "listen/endpoints")
    if isinstance(eps, dict):
        eps = eps.get("router", [])
    return [str(e) for e in eps or ()]


def describe(cfg: zenoh.Config, source: str) -> str:
    """One line: where the router listens and what a client needs to join."""
    eps = listen_endpoints(cfg)
    needs = []
    if any(e.startswith(("tls/", "quic/")) for e in eps):
        needs.append("TLS")
    if _json(cfg, "transport/link/tls/enable_mtls"):
        needs.append("a client certificate")
    if _json(cfg, "transport/auth/usrpwd/dictionary_file"):
        needs.append("user/password")
    return (
        f"zenoh router listening on {', '.join(eps) or 'no endpoint'} ({source})"
        + (f"; clients need {', '.join(needs)}" if needs else "")
        + "; Ctrl-C or SIGTERM stops it"
    )


def check_files(cfg: zenoh.Config, source: str) -> None:
    """The files the router will read (password dictionary; certificates of its TLS
    listeners) exist and are readable, or ConfigError naming the key and the file."""
    eps = listen_endpoints(cfg)
    tls = any(e.startswith(("tls/", "quic/")) for e in eps)
    wanted = ["transport/auth/usrpwd/dictionary_file"]
    if tls:
        wanted += ["transport/link/tls/listen_certificate", "transport/link/tls/listen_private_key"]
        if _json(cfg, "transport/link/tls/enable_mtls"):
            wanted.append("transport/link/tls/root_ca_certificate")
    for key in wanted:
        path = _json(cfg, key)
        if not isinstance(path, str) or not path:
            if key.endswith(("listen_certificate", "listen_private_key")):
                raise ConfigError(f"{source}: a tls/ endpoint needs {key}")
            continue
        if not os.path.isfile(path):
            raise ConfigError(f"{source}: {key} {path}: no such file")
        if not os.access(path, os.R_OK):
            raise ConfigError(f"{source}: {key} {path}: not readable by uid {os.getuid()} (chown or chmod it)")


def _loopback(endpoint: str) -> bool:
    address = endpoint.partition("/")[2]
    return address.startswith(("127.", "localhost", "[::1]"))


async def run(cfg: zenoh.Config, source: str) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    eps = listen_endpoints(cfg)
    check_files(cfg, f"zenoh {source}" if source.startswith("config ") else "zenoh router")
    try:
        session = await asyncio.to_thread(zenoh.open, cfg)
    except Exception as exc:  # zenoh.ZError: a port in use, a missing certificate, ...
        raise ConfigError(
            f"cannot start the zenoh router on {', '.join(eps) or 'no endpoint'} ({source}): {zenoh_error_text(exc)}"
        ) from None
    try:
        print(describe(cfg, source), flush=True)
        outside = [e for e in eps if not _loopback(e)]
        if outside:
            print(f"note: {', '.join(outside)} can be reachable from other machines", file=sys.stderr, flush=True)
        await stop.wait()
    finally:
        await asyncio.to_thread(session.close)
    print("zenoh router stopped", flush=True)
    return 0


#: our log levels -> zenoh's (its log goes to stderr: TLS handshakes refused, links lost, ...)
ZENOH_LOG_LEVELS = {"DEBUG": "debug", "INFO": "info", "WARNING": "warn", "WARN": "warn", "ERROR": "error"}


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    level = ZENOH_LOG_LEVELS.get(a.log_level.upper())
    if level is None:
        raise ConfigError(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {a.log_level!r}")
    cfg = router_config(a)
    zenoh.init_log_from_env_or(level)
    return asyncio.run(run(cfg, f"config {a.config}" if a.config else "no config file"))


if __name__ == "__main__":  # python -m services.router, as `wmr router`
    from services.common.entry import run_main

    raise SystemExit(run_main("router", main))

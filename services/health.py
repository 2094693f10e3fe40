"""``wmr health``: exit 0 when the named services of a robot are alive, for container health
checks and scripts.

A service is alive while its liveliness token ``wmr/<robot>/alive/<service>`` is on the zenoh
network (``services.common.node.serve`` declares it; zenoh drops it within about a second of a
crash). Without service names (or with ``--router``) it checks only that the router at
``--connect`` answers. Exit status: 0 healthy; 1 unhealthy (a token missing, no router
answering, refused credentials), with one line naming what is missing; 2 bad usage or a bad
``--zenoh-config`` file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time

import zenoh

from services.common.client import load_zenoh_file, zenoh_error_text
from services.common.liveliness import alive_services
from services.common.node import DEFAULT_ROUTER, ZENOH_CONFIG_ENV, ZenohSettings, zenoh_config
from wmr import keys

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

EPILOG = """\
examples:
  wmr health simulator controller                     # exit 0 if both are alive on robot sim
  wmr health --connect tcp/router:7447 --robot sim vision
  wmr health --router --connect tcp/127.0.0.1:7447    # does the router answer?
  wmr health --connect tls/robot.local:7448 --zenoh-config docker/zenoh/secrets/laptop.json5 controller
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr health",
        description="Exit 0 if every named service's liveliness token is present (1 if not, 2 on bad usage); "
        "without services, or with --router, whether the zenoh router answers.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("services", nargs="*", metavar="SERVICE", help="service names, e.g. simulator controller vision")
    p.add_argument(
        "--router", action="store_true", help="check only that the router answers (the default without services)"
    )
    p.add_argument(
        "--connect",
        default=os.environ.get("WMR_CONNECT", DEFAULT_ROUTER),
        help=f"zenoh router endpoint (env WMR_CONNECT, default {DEFAULT_ROUTER})",
    )
    p.add_argument(
        "--robot", default=os.environ.get("WMR_ROBOT", "sim"), help="robot name (env WMR_ROBOT, default sim)"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=2.0,
        help="seconds for the router to answer, and again for the tokens (default 2)",
    )
    p.add_argument(
        "--zenoh-config", metavar="FILE", help=f"zenoh JSON5 client config: TLS, user/password (env {ZENOH_CONFIG_ENV})"
    )
    return p


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = build_parser()
    a = p.parse_args(argv)
    if not math.isfinite(a.timeout) or a.timeout <= 0:
        p.error(f"--timeout must be a positive number of seconds, got {a.timeout:g}")
    a.services = [keys.service_name(s) for s in a.services]
    if a.router and a.services:
        p.error("--router checks the router only: give it without service names")
    bad = [s for s in [a.robot, *a.services] if not _NAME_RE.match(s)]
    if bad:
        p.error(f"not a robot or service name (letters, digits, _ . -): {', '.join(map(repr, bad))}")
    a.endpoints = tuple(e.strip() for e in a.connect.split(",") if e.strip())
    if not a.endpoints or any("/" not in e for e in a.endpoints):
        p.error(f"--connect {a.connect!r}: an endpoint looks like tcp/127.0.0.1:7447")
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse(argv)
    where = ", ".join(a.endpoints)
    path = a.zenoh_config or os.environ.get(ZENOH_CONFIG_ENV)
    if path:
        load_zenoh_file(path)  # a bad file: ConfigError, one line naming it, exit 2 (cli.main)
    cfg = zenoh_config(ZenohSettings(connect=a.endpoints, config_file=a.zenoh_config))
    cfg.insert_json5("connect/timeout_ms", json.dumps(max(1, round(a.timeout * 1000))))
    cfg.insert_json5("connect/exit_on_failure", json.dumps(True))
    t0 = time.monotonic()
    try:
        session = zenoh.open(cfg)
    except Exception as exc:  # zenoh.ZError: nothing listens, TLS or credentials refused, timeout
        print(
            f"wmr health: unhealthy: no zenoh router answers at {where} within {a.timeout:g} s "
            f"({zenoh_error_text(exc)})",
            file=sys.stderr,
        )
        return 1
    try:
        if not a.services:
            routers = list(session.info.routers_zid())
            if not routers:
                print(f"wmr health: unhealthy: {where} answers, but not as a zenoh router", file=sys.stderr)
                return 1
            print(f"ok: zenoh router {routers[0]} answers at {where} ({time.monotonic() - t0:.2f} s)")
            return 0
        alive = alive_services(session, a.robot, a.timeout)
    finally:
        session.close()
    missing = [s for s in dict.fromkeys(a.services) if s not in alive]
    if missing:
        print(
            f"wmr health: unhealthy: robot {a.robot!r} at {where}: no liveliness token for {', '.join(missing)}"
            + (f" (alive: {', '.join(sorted(alive))})" if alive else " (no service of this robot is alive)"),
            file=sys.stderr,
        )
        return 1
    print(f"ok: {', '.join(dict.fromkeys(a.services))} alive on robot {a.robot!r} at {where}")
    return 0


if __name__ == "__main__":  # python -m services.health, as `wmr health`
    from services.common.entry import run_main

    raise SystemExit(run_main("health", main))

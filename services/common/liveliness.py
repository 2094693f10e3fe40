"""Who is alive: the services of a robot, from their liveliness tokens ``wmr/<robot>/alive/<service>``.

Every service declares its token for as long as its process lives (:func:`services.common.node.serve`);
zenoh tells of a token's end as soon as the session that held it closes (a crash, a kill, the loss of
the router), within about a second. This module is the one place that reads them:

- :func:`alive_services` asks once: the names whose token is present now.
- :func:`wait_alive` polls until the named services are all present, or raises naming the missing ones.
- :func:`watch` calls ``handler(service, alive)`` (on a zenoh thread) for every token that appears or
  goes, the existing ones first; the caller keeps the returned subscriber and undeclares it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from wmr import keys


def service_of(key: str) -> str:
    """The service a liveliness key names (``wmr/r1/alive/controller`` -> ``controller``)."""
    return str(key).rsplit("/", 1)[-1]


def alive_services(session: zenoh.Session, robot: str, timeout: float = 1.0) -> set[str]:
    """Names of the services of ``robot`` whose token is present (one liveliness query)."""
    out = set()
    for reply in session.liveliness().get(keys.alive_key(robot, "*"), timeout=timeout):
        if reply.ok is not None:
            out.add(service_of(str(reply.ok.key_expr)))
    return out


def wait_alive(session: zenoh.Session, robot: str, services: Iterable[str] | str, timeout: float = 30.0) -> None:
    """Return once every one of ``services`` is alive; TimeoutError naming the missing ones otherwise."""
    wanted = {services} if isinstance(services, str) else set(services)
    end = time.monotonic() + timeout
    while True:
        missing = wanted - alive_services(session, robot, timeout=0.5)
        if not missing:
            return
        if time.monotonic() >= end:
            raise TimeoutError(f"{', '.join(sorted(missing))} ({robot}) did not come alive within {timeout:g} s")
        time.sleep(0.1)


def watch(session: zenoh.Session, robot: str, handler: Callable[[str, bool], None], service: str = "*") -> Any:
    """Subscribe to the tokens of ``robot`` (``service`` or all): ``handler(name, alive)`` on the zenoh
    thread for each, existing ones included. Returns the subscriber (undeclare it when done)."""

    def on_sample(sample: zenoh.Sample) -> None:
        handler(service_of(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(keys.alive_key(robot, service), on_sample, history=True)

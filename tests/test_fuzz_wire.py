"""Fuzz the live stack on the wire (issue 12): 10 000 random and adversarial payloads on every key
a service subscribes to and every query it answers, from a client of its own on loopback.

What must hold: every service process is still alive, every query got a reply (errors included),
and nothing any service published is non-finite or outside the bounded schema of wmr.messages
(everything under the robot's prefix is decoded with it). The figure is printed at the end.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from conftest import free_port, service_alive, stop_process, wait_until

from wmr import keys
from wmr import messages as m

ROBOT = "fuzz"
# A live stack in real time; `make test` runs these alone, after the parallel part.
pytestmark = pytest.mark.realtime
SEED = 12
N_PAYLOADS = 10_000
SERVICES = ("simulator", "motor-bridge", "controller", "camera-sim", "vision", "dashboard")

#: what the services subscribe to (grep `subscribe(`) and answer (grep `queryable(`), with types
SUBSCRIBED: dict[str, type[m.Message] | None] = {
    "wheels/cmd": m.WheelCommandMsg,  # motor-bridge (the simulator too, without --serial)
    "wheels/state": m.WheelState,  # controller
    "pose": m.PoseMsg,  # controller
    "sim/truth": m.SimTruth,  # camera-sim
    "camera/frame": None,  # vision (a JSON header line + image bytes)
}
QUERIES: dict[str, type[m.Message]] = {
    "controller/start": m.StartRequest,
    "controller/stop": m.Empty,
    "controller/estop": m.Empty,
    "controller/clear": m.Empty,
    "controller/gains": m.SetGains,
    "sim/reset": m.ResetPose,
    "sim/payload": m.SetPayload,
    "sim/disturbance": m.SetDisturbance,
    "sim/unplug": m.UnplugSerial,
}
UNKNOWN_QUERIES = ("controller/launch", "sim/teleport")  # answered by refuse_unknown


# --- payloads --------------------------------------------------------------------------------


def _schema_props(kind: type[m.Message]) -> dict[str, dict[str, Any]]:
    props: dict[str, dict[str, Any]] = m.schema(kind)["$defs"][kind.__name__].get("properties", {})
    return props


def _valid_value(rng: random.Random, prop: dict[str, Any]) -> Any:
    t = prop.get("type")
    if t == "number" or t == "integer":
        lo = float(prop.get("minimum", -1e3))
        hi = float(prop.get("maximum", 1e3))
        v = rng.uniform(max(lo, -1e6), min(hi, 1e6))
        return int(v) if t == "integer" else v
    if t == "boolean":
        return rng.random() < 0.5
    if t == "string":
        return rng.choice(["", "track", "estop", "circle", "dob", "x" * rng.randint(1, 40)])
    return {}


def _limit_values(prop: dict[str, Any]) -> list[Any]:
    """The bounds and one ulp either side of them (math.nextafter)."""
    out: list[Any] = []
    for bound in ("minimum", "maximum"):
        if bound in prop:
            b = float(prop[bound])
            out += [b, math.nextafter(b, -math.inf), math.nextafter(b, math.inf)]
    if prop.get("maxLength") is not None:
        n = int(prop["maxLength"])
        out += ["a" * n, "a" * (n + 1)]
    return out


WRONG_TYPES: list[Any] = [True, False, None, "1.0", "NaN", [], [1.0], {}, {"a": 1}, 2**64, -(2**63) - 1]
HUGE: list[str] = ["1e308", "-1e308", "1e400", "-1e400", "1" + "0" * 400, "NaN", "Infinity", "-Infinity", "5e-324"]
TRAJ_PARAMS: dict[str, list[str]] = {
    "circle": ["radius", "omega", "cx", "cy"],
    "eight": ["amp_x", "amp_y", "omega", "cx", "cy"],
    "square": ["side", "speed", "cx", "cy", "corner_radius"],
    "waypoints": ["t", "x", "y", "interpolation", "file"],
}
GAINS = ["lambda1", "lambda2", "L1", "L2", "delta", "kx", "ky", "kth", "lookahead_s", "min_lookahead_m", "k_speed",
         "r", "b", "wheel_speed_limit", "observer", "delta_mode"]  # fmt: skip


def _nested(rng: random.Random, depth: int) -> str:
    opener = rng.choice(["[", '{"a":'])
    closer = "]" if opener == "[" else "}"
    return opener * depth + "1" + closer * depth


def _param_table(rng: random.Random, names: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in rng.sample(names, rng.randint(0, min(3, len(names)))):
        out[name] = rng.choice(
            [rng.uniform(-2, 2), rng.uniform(1e-3, 1.0), 1e12, -1e9, 1e-9, 0.0, True, "3", None, [1, 2], {"x": 1},
             math.nextafter(1.0, 2.0), rng.randint(-5, 5)]
        )  # fmt: skip
    return out


def _structured(rng: random.Random, kind: type[m.Message]) -> dict[str, Any]:
    """A payload dict of ``kind``: valid, then maybe one field broken in one of many ways."""
    props = _schema_props(kind)
    obj = {name: _valid_value(rng, p) for name, p in props.items() if rng.random() < 0.8 or name == "stamp"}
    if "stamp" in props:
        obj["stamp"] = time.time() + rng.choice([0.0, 0.0, 0.5, -5.0, 10.0])
    if kind is m.StartRequest:
        traj = rng.choice([*TRAJ_PARAMS, "spiral"])
        obj["trajectory"] = traj
        obj["trajectory_params"] = _param_table(rng, TRAJ_PARAMS.get(traj, ["radius"]))
        obj["controller"] = rng.choice(["dob", "nodob", "kanayama", "pure-pursuit", "pid"])
        obj["controller_params"] = _param_table(rng, GAINS)
        obj["duration_s"] = rng.choice([0.0, 1.0, 86400.0, math.nextafter(86400.0, math.inf), 1e308])
        obj["replace"] = rng.choice([True, False, 1, "yes"])
    elif kind is m.SetGains:
        obj["params"] = _param_table(rng, GAINS)
    elif kind is m.SetDisturbance:
        obj["name"] = rng.choice(["realistic", "none", "paper", "load-step", "hurricane", ""])
        if rng.random() < 0.6:
            sig = {
                "sines": [
                    {
                        "amplitude": rng.choice([0.1, 0.5, 20.0, 1e300, True]),
                        "omega": rng.choice([1.0, 500.0, 1e10, math.nan if rng.random() < 0.1 else 2.0]),
                    }
                ]
            }
            obj["profile"] = {rng.choice(["tau_d_right", "slip_ratio_left", "lateral_slip", "bogus"]): sig,
                              "payload_changes": [{"t": rng.choice([0.0, -1.0, 1.0]),
                                                   "add_kg": rng.choice([1.0, 60.0])}]}  # fmt: skip
    elif kind is m.UnplugSerial:
        obj["seconds"] = rng.choice([0.0, 0.01, 0.05, -1.0, 61.0, math.nextafter(60.0, math.inf), True])
    # break one field
    how = rng.random()
    names = list(props)
    if names and how < 0.6:
        name = rng.choice(names)
        choice = rng.random()
        if choice < 0.4 and _limit_values(props[name]):
            obj[name] = rng.choice(_limit_values(props[name]))
        elif choice < 0.7:
            obj[name] = rng.choice(WRONG_TYPES)
        elif choice < 0.8:
            obj[name] = 'é\u0000\\"' * rng.randint(1, 5000)
        else:
            obj.pop(name, None)
    elif how < 0.65:
        obj["unknown_field"] = 1
    sec = obj.get("seconds")
    if kind is m.UnplugSerial and isinstance(sec, (int, float)) and not isinstance(sec, bool) and 0.05 < sec <= 60.0:
        obj["seconds"] = 0.05  # a valid unplug of many seconds only slows the test down (its reply comes after)
    return obj


def _raw_variants(rng: random.Random, text: str) -> bytes:
    """``text`` (JSON) as is, or with a raw literal (NaN, 1e400, ...) or nesting spliced in."""
    r = rng.random()
    if r < 0.15 and text.startswith("{") and len(text) > 2:
        lit = rng.choice(HUGE)
        return (text[:-1] + f', "zz_{rng.randint(0, 9)}": {lit}' + "}").encode() if rng.random() < 0.3 else (
            '{"stamp": ' + lit + text[1:] if '"stamp"' not in text
            else text.replace('"stamp":', f'"stamp": {lit}, "_":', 1)
        ).encode()  # fmt: skip
    if r < 0.22:
        return _nested(rng, rng.choice([15, 16, 17, 100, 5000])).encode()
    if r < 0.27 and text.startswith("{"):  # nesting inside a parameter table
        return ('{"trajectory_params": {"radius": ' + _nested(rng, rng.choice([14, 17, 3000])) + "}}").encode()
    if r < 0.30:
        return rng.choice([b"", b"{", b"}", b"null", b"[]", b"\xff\xfe\x00", b"{" + b'"a":1,' * 20000 + b"}",
                           os.urandom(rng.randint(1, 300)), text.encode()[: max(1, len(text) // 2)]])  # fmt: skip
    if r < 0.32:
        return json.dumps({"x": "s" * rng.choice([60_000, 70_000, 1_000_000])}).encode()
    return text.encode()


def payload(rng: random.Random, kind: type[m.Message] | None) -> bytes:
    if kind is None:  # camera/frame: a header line and image bytes, or junk
        header = {"stamp": rng.choice([time.time(), 1e300, -1.0, math.nextafter(m.STAMP_MAX, math.inf)]),
                  "seq": rng.randint(0, 10), "width": rng.choice([4, 64, 10**9, -1]), "height": rng.choice([4, 64, 0]),
                  "encoding": rng.choice(["mono8", "bgr8", "jpeg", "??"]), "source": "fuzz"}  # fmt: skip
        body = os.urandom(rng.choice([0, 16, 4096]))
        return _raw_variants(rng, json.dumps(header)) + b"\n" + body
    return _raw_variants(rng, json.dumps(_structured(rng, kind), allow_nan=True))


# --- the stack -------------------------------------------------------------------------------


def spawn(name: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen([sys.executable, "-m", "cli", name, *args], stdout=out, stderr=out,
                                stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip


@pytest.fixture
def stack(
    zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path
) -> Iterator[dict[str, subprocess.Popen[bytes]]]:
    common = ["--robot", ROBOT, "--connect", zenoh_router]
    pty = tmp_path / "mcu-pty"
    argv = {
        "simulator": [*common, "--serial", "--pty-link", str(pty), "--pose-hz", "0"],
        "motor-bridge": [*common, "--port", str(pty)],
        "controller": [*common, "--state-file", str(tmp_path / "controller.json")],
        "camera-sim": [*common, "--rate", "5", "--width", "480", "--height", "270"],  # light: 2 shared cores
        "vision": [*common, "--source", f"zenoh:{keys.key(ROBOT, 'camera/frame')}"],
        # it subscribes to everything; no browser is connected, so it only takes the samples in
        "dashboard": [*common, "--host", "127.0.0.1", "--port", str(free_port()), "--render-hz", "2"],
    }
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for name in SERVICES:
            procs[name] = spawn(name, argv[name], tmp_path / f"{name}.log")
            if name == "simulator":
                wait_until(pty.exists, 30, "the simulator's MCU pty")
        for name in SERVICES:
            wait_until(lambda n=name: service_alive(zenoh_client, ROBOT, n), 30, f"{name} alive")
        yield procs
    finally:
        for p in procs.values():
            stop_process(p)


class Monitor:
    """Every sample under ``wmr/<robot>/`` decoded with the bounded schema; samples that the fuzzer
    itself put are told apart by their exact bytes."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.ours: dict[str, set[bytes]] = {}
        self.counts: Counter[str] = Counter()
        self.bad: list[tuple[str, str, bytes]] = []
        self.kinds = {k.suffix: k.schema for k in keys.KEYS if k.kind == "pub"}
        base = f"{keys.PREFIX}/{ROBOT}/"

        def on(sample: zenoh.Sample) -> None:
            suffix = str(sample.key_expr).removeprefix(base)
            data = sample.payload.to_bytes()
            with self.lock:
                if data in self.ours.get(suffix, ()):
                    return
                self.counts[suffix] += 1
            kind = self.kinds.get(suffix)
            if kind is None:
                if suffix != "camera/frame":  # a raw frame: not JSON
                    with self.lock:
                        self.bad.append((suffix, "a key that is not in wmr.keys", data[:200]))
                return
            try:
                m.decode(kind, data)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                with self.lock:
                    self.bad.append((suffix, str(exc), data[:300]))

        self.sub = session.declare_subscriber(f"{base}**", on)

    def ours_put(self, suffix: str, data: bytes) -> None:
        with self.lock:
            self.ours.setdefault(suffix, set()).add(data)


def test_fuzzed_payloads_on_every_key_and_query(
    stack: dict[str, subprocess.Popen[bytes]], zenoh_router: str, zenoh_client: zenoh.Session, tmp_path: Path
) -> None:
    rng = random.Random(SEED)
    monitor = Monitor(zenoh_client)
    from services.common.node import ZenohSettings, zenoh_config

    fuzzer = zenoh.open(zenoh_config(ZenohSettings(connect=(zenoh_router,))))
    pubs = {
        s: fuzzer.declare_publisher(keys.key(ROBOT, s), congestion_control=zenoh.CongestionControl.BLOCK)
        for s in SUBSCRIBED
    }
    query_keys = [*QUERIES, *UNKNOWN_QUERIES]
    sent: Counter[str] = Counter()
    answered: Counter[str] = Counter()
    unanswered: list[tuple[str, bytes]] = []
    refused: Counter[str] = Counter()
    n_queries = N_PAYLOADS // 4  # a quarter on the queries, the rest on the subscribed keys
    t_start = time.monotonic()

    lock = threading.Lock()
    no_reason: list[tuple[str, bytes]] = []

    def ask(suffix: str, data: bytes) -> None:
        key = f"{keys.PREFIX}/{ROBOT}/{suffix}"
        # generous: "unanswered" means no reply at all, not a slow one on a loaded machine
        replies = list(fuzzer.get(key, payload=data, timeout=30.0))
        ok = [r for r in replies if r.ok is not None]
        with lock:
            if not ok:
                unanswered.append((suffix, data[:200]))
                return
            reply = m.decode(m.CommandReply, ok[0].ok.payload.to_bytes())  # the reply itself is in the schema
            answered[suffix] += 1
            if not reply.ok:
                refused[suffix] += 1
                if not reply.error:  # a refusal says why
                    no_reason.append((suffix, data[:200]))

    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(4)  # queries overlap (each service still answers one at a time)
    futures = []

    for i in range(N_PAYLOADS):
        if i % 4 == 0:
            suffix = query_keys[(i // 4) % len(query_keys)]
            kind: type[m.Message] | None = QUERIES.get(suffix, m.Empty)
            data = payload(rng, kind)
            sent[suffix] += 1
            futures.append(pool.submit(ask, suffix, data))
        else:
            suffix = rng.choice(list(SUBSCRIBED))
            data = payload(rng, SUBSCRIBED[suffix])
            monitor.ours_put(suffix, data)
            pubs[suffix].put(data)
            sent[suffix] += 1
            if i % 64 == 1:
                time.sleep(0.002)  # let the services breathe: a fuzz, not a load test
    for f in futures:
        f.result()
    pool.shutdown()
    t_fuzz = time.monotonic() - t_start
    time.sleep(1.0)  # what the services publish in answer to the last payloads
    for name in SERVICES:  # alive: the process runs and its token is on the network
        assert stack[name].poll() is None, f"{name} died: {(tmp_path / f'{name}.log').read_text()[-3000:]}"
        assert service_alive(zenoh_client, ROBOT, name), f"{name} lost its liveliness token"
    published = dict(monitor.counts)
    bad = list(monitor.bad)
    monitor.sub.undeclare()
    fuzzer.close()
    tracebacks = {n: (tmp_path / f"{n}.log").read_text().count("Traceback") for n in SERVICES}
    withheld = {  # messages a service made but did not publish: out of the schema (logged once a second)
        n: sum(1 for ln in (tmp_path / f"{n}.log").read_text().splitlines() if "not published on" in ln)
        for n in SERVICES
    }
    print(
        f"fuzz: {N_PAYLOADS} payloads in {t_fuzz:.1f} s ({dict(sent)}); queries answered "
        f"{sum(answered.values())}/{n_queries} (refused {sum(refused.values())}); unanswered {len(unanswered)}; "
        f"services alive {len(SERVICES)}/{len(SERVICES)}; published by the services {sum(published.values())} "
        f"samples on {len(published)} keys, out of schema {len(bad)}; tracebacks in logs {tracebacks}; "
        f"log lines of messages withheld as out of schema {withheld}"
    )
    assert sum(sent.values()) == N_PAYLOADS
    assert not unanswered, unanswered[:5]
    assert not no_reason, no_reason[:5]
    assert sum(answered.values()) == n_queries
    assert not bad, bad[:5]
    for suffix in ("wheels/state", "controller/status", "sim/truth", "bridge/health", "events", "pose"):
        assert published.get(suffix, 0) > 0, f"no {suffix} published during the fuzz: {published}"
    assert not any(tracebacks.values()), tracebacks


# --- the runtime's guarantees, one by one ------------------------------------------------------


def test_every_query_is_answered_even_when_its_handler_fails(zenoh_router: str, zenoh_client: zenoh.Session) -> None:
    import asyncio

    from services.common.client import query_sync
    from services.common.node import Node, ZenohSettings, serve

    nodes: list[Node] = []
    ready = threading.Event()
    stop_loop: list[Callable[[], None]] = []

    def boom(_: m.Empty) -> m.CommandReply:
        raise RuntimeError("a bug in a handler")

    def long_error(_: m.Empty) -> m.CommandReply:
        return m.CommandReply(ok=False, error="no: " + "x" * 10_000)  # beyond the 4096 characters of the schema

    async def body(node: Node) -> None:
        node.queryable("controller/start", m.Empty, boom)
        node.queryable("controller/stop", m.Empty, long_error)
        nodes.append(node)
        ready.set()
        await asyncio.Event().wait()

    def run() -> None:
        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            stop_loop.append(lambda: loop.call_soon_threadsafe(stop.set))
            await serve("controller", ROBOT, ZenohSettings(connect=(zenoh_router,)), body, stop)

        asyncio.run(main())

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        assert ready.wait(10)
        time.sleep(0.3)
        r = query_sync(zenoh_client, keys.key(ROBOT, "controller/start"), m.Empty(), timeout=5)
        assert not r.ok and "controller/start failed: RuntimeError: a bug in a handler" in r.error, r
        r = query_sync(zenoh_client, keys.key(ROBOT, "controller/stop"), m.Empty(), timeout=5)
        assert not r.ok and "controller/stop: the reply could not be sent" in r.error, r  # readable instead
        # deep nesting: refused with the reason, not a RecursionError and no reply
        deep = b"[" * 100_000 + b"]" * 100_000
        reply = next(iter(zenoh_client.get(keys.key(ROBOT, "controller/start"), payload=deep[:60_000], timeout=5)))
        text = reply.ok.payload.to_bytes().decode()
        assert '"ok":false' in text and "nested deeper than the limit of 16" in text, text
        # a publisher never sends what the receivers' schema refuses: dropped and counted
        node = nodes[0]
        put = node.publisher("reference")  # one of the controller's keys
        put(m.Reference(stamp=time.time(), t_run=0.0, x=1e9, y=0.0, vx=0.0, vy=0.0))
        put(m.Reference(stamp=time.time(), t_run=0.0, x=math.nan, y=0.0, vx=0.0, vy=0.0))
        assert node.unsent[keys.key(ROBOT, "reference")] == 2
    finally:
        stop_loop[0]()
        t.join(10)

"""Access control between machines (issue 12): the router of docker/zenoh/router-acl.json5, with
its users and rules as written, on loopback. A client logged in as the wrong user is refused:
its put on `pose` or `wheels/cmd` never arrives, its command query is never answered."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import free_port, wait_until

from services.common.node import ZenohSettings, zenoh_config
from wmr import keys
from wmr.messages import CommandReply, Empty, PoseMsg, WheelCommandMsg, decode, encode

ROOT = Path(__file__).resolve().parents[1]
ACL = ROOT / "docker" / "zenoh" / "router-acl.json5"
ROBOT = "acl"
USERS = ("vision", "controller", "simulator", "motor-bridge", "camera-sim", "dashboard", "cli", "recorder")


@pytest.fixture
def acl_router(tmp_path: Path) -> Iterator[tuple[str, dict[str, str]]]:
    passwords = {u: f"pw-{u}-{i}" for i, u in enumerate(USERS)}
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = zenoh.Config.from_file(str(ACL))  # the file as written; only the paths and the port are the test's
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    router = zenoh.open(cfg)
    try:
        yield endpoint, passwords
    finally:
        router.close()


def login(endpoint: str, user: str, password: str) -> zenoh.Session:
    cfg = zenoh_config(ZenohSettings(connect=(endpoint,)))
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(cfg)


class Inbox:
    def __init__(self, session: zenoh.Session, suffix: str) -> None:
        self.lock = threading.Lock()
        self.got: list[bytes] = []

        def on(sample: zenoh.Sample) -> None:
            with self.lock:
                self.got.append(sample.payload.to_bytes())

        self.sub = session.declare_subscriber(keys.key(ROBOT, suffix), on)

    def has(self, data: bytes) -> bool:
        with self.lock:
            return data in self.got


def test_only_the_right_user_publishes_pose_and_wheels_cmd_and_asks_commands(
    acl_router: tuple[str, dict[str, str]],
) -> None:
    endpoint, pw = acl_router
    s = {u: login(endpoint, u, pw[u]) for u in ("vision", "controller", "dashboard", "cli", "recorder", "motor-bridge")}
    # the readers in sessions of their own: a session delivers its own puts to itself, router or not
    s["controller-rx"], s["motor-bridge-rx"] = (
        login(endpoint, "controller", pw["controller"]),
        login(endpoint, "motor-bridge", pw["motor-bridge"]),
    )
    try:
        poses = Inbox(s["controller-rx"], "pose")  # the controller reads poses
        cmds = Inbox(s["motor-bridge-rx"], "wheels/cmd")  # the bridge reads wheel commands
        served: list[str] = []

        def on_stop(q: zenoh.Query) -> None:
            served.append(str(q.key_expr))
            q.reply(q.key_expr, encode(CommandReply(ok=True)))

        qa = s["controller-rx"].declare_queryable(keys.key(ROBOT, "controller/stop"), on_stop)
        time.sleep(0.5)  # declarations reach the router

        def put(user: str, suffix: str, data: bytes) -> None:
            s[user].put(keys.key(ROBOT, suffix), data)

        # the rightful publishers get through (this also shows the subscriptions are in place)
        good_pose = encode(PoseMsg(stamp=time.time(), x=1.0, source="vision"))
        good_cmd = encode(WheelCommandMsg(stamp=time.time(), right=1.0, left=1.0))
        wait_until(lambda: put("vision", "pose", good_pose) or poses.has(good_pose), 10, "vision's pose")
        wait_until(lambda: put("controller", "wheels/cmd", good_cmd) or cmds.has(good_cmd), 10, "controller's command")
        # a forged pose and wheel command from every other user: none arrives
        forged: list[tuple[str, bytes]] = []
        for user in ("controller", "dashboard", "cli", "recorder", "motor-bridge"):
            data = encode(PoseMsg(stamp=time.time(), x=3.0, y=3.0, source=f"forged by {user}"))
            forged.append(("pose", data))
            for _ in range(5):
                put(user, "pose", data)
        for user in ("vision", "dashboard", "cli", "recorder", "motor-bridge"):
            data = encode(WheelCommandMsg(stamp=time.time(), right=9.0, left=-9.0, reason=f"forged by {user}"))
            forged.append(("wheels/cmd", data))
            for _ in range(5):
                put(user, "wheels/cmd", data)
        # after the forgeries, a rightful one: once it is in, the forged ones had their chance
        last = encode(PoseMsg(stamp=time.time(), x=1.5, source="vision"))
        wait_until(lambda: put("vision", "pose", last) or poses.has(last), 10, "vision's last pose")
        last_cmd = encode(WheelCommandMsg(stamp=time.time(), right=0.5, left=0.5))
        wait_until(lambda: put("controller", "wheels/cmd", last_cmd) or cmds.has(last_cmd), 10, "last command")
        time.sleep(0.3)
        arrived = [
            (k, decode(PoseMsg if k == "pose" else WheelCommandMsg, d))
            for k, d in forged
            if (poses if k == "pose" else cmds).has(d)
        ]
        assert not arrived, arrived

        # command queries: the dashboard and the CLI are answered, the others never reach the controller
        def ask(user: str) -> list[Any]:
            return [r for r in s[user].get(keys.key(ROBOT, "controller/stop"), payload=encode(Empty()), timeout=2.0)
                    if r.ok is not None]  # fmt: skip

        for user in ("dashboard", "cli"):
            replies = ask(user)
            assert replies and decode(CommandReply, replies[0].ok.payload.to_bytes()).ok, user
        n_served = len(served)
        for user in ("vision", "recorder", "motor-bridge"):
            assert ask(user) == [], user
        assert len(served) == n_served  # the refused queries never reached the controller
        print(
            f"ACL: {len(forged)} forged pose/wheels/cmd puts from 5 wrong users each: 0 arrived; "
            f"queries from 3 wrong users: 0 answered, 0 reached the controller; rightful ones: all through"
        )
        qa.undeclare()
    finally:
        for x in s.values():
            x.close()


def test_a_wrong_password_is_refused(acl_router: tuple[str, dict[str, str]]) -> None:
    endpoint, _ = acl_router
    with pytest.raises(zenoh.ZError):
        login(endpoint, "vision", "not-the-password")


@pytest.mark.realtime
def test_the_stack_runs_under_the_acl_and_an_operator_drives_it(
    acl_router: tuple[str, dict[str, str]], tmp_path: Path
) -> None:
    """Every service as its own user (WMR_ZENOH_CONFIG): the rules let the real stack work, and
    the command queries of the `cli` user start a run that drives the wheels."""
    import os
    import subprocess
    import sys

    from conftest import stop_process

    from services.common.client import query_sync
    from wmr.messages import ControllerStatusMsg, ResetPose, StartRequest, WheelState

    endpoint, pw = acl_router
    common = ["--robot", ROBOT, "--connect", endpoint]
    pty = tmp_path / "mcu-pty"
    argv = {
        "simulator": ["--serial", "--pty-link", str(pty), "--pose-hz", "0"],
        "motor-bridge": ["--port", str(pty)],
        "controller": ["--state-file", str(tmp_path / "controller.json")],
        "camera-sim": ["--rate", "10", "--width", "640", "--height", "360"],
        "vision": ["--source", f"zenoh:{keys.key(ROBOT, 'camera/frame')}"],
    }
    procs: dict[str, subprocess.Popen[bytes]] = {}
    cli = login(endpoint, "cli", pw["cli"])
    try:
        for name, args in argv.items():
            user_cfg = tmp_path / f"{name}.json5"
            user_cfg.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": name, "password": pw[name]}}}}))
            env = {**os.environ, "PYTHONUNBUFFERED": "1", "WMR_ZENOH_CONFIG": str(user_cfg)}
            with open(tmp_path / f"{name}.log", "ab") as out:
                procs[name] = subprocess.Popen([sys.executable, "-m", "cli", name, *common, *args], stdout=out,
                                               stderr=out, stdin=subprocess.DEVNULL, env=env)  # fmt: skip
            if name == "simulator":
                wait_until(pty.exists, 30, "the simulator's MCU pty")
        status: list[ControllerStatusMsg] = []
        wheels: list[WheelState] = []
        subs = [
            cli.declare_subscriber(keys.key(ROBOT, "controller/status"),
                                   lambda s: status.append(decode(ControllerStatusMsg, s.payload.to_bytes()))),
            cli.declare_subscriber(keys.key(ROBOT, "wheels/state"),
                                   lambda s: wheels.append(decode(WheelState, s.payload.to_bytes()))),
        ]  # fmt: skip

        def alive(name: str) -> bool:
            return any(r.ok is not None for r in cli.liveliness().get(keys.alive_key(ROBOT, name), timeout=0.5))

        for name in argv:
            wait_until(lambda n=name: alive(n), 30, f"{name} alive (its token through the ACL)")
        reply = query_sync(cli, keys.key(ROBOT, "sim/reset"), ResetPose(x=1.0, y=0.0, theta=math.pi / 2), timeout=10)
        assert reply.ok, reply
        reply = query_sync(cli, keys.key(ROBOT, "controller/start"), StartRequest(trajectory="circle", duration_s=60),
                           timeout=10)  # fmt: skip
        assert reply.ok, reply
        wait_until(lambda: any(st.state == "running" and st.pose_stamp > 0 for st in status), 20,
                   "the controller running on vision's poses")  # fmt: skip
        wait_until(lambda: any(abs(w.setpoint_right) > 0.3 for w in wheels), 20, "the wheels driven through the bridge")
        reply = query_sync(cli, keys.key(ROBOT, "controller/stop"), Empty(), timeout=10)
        assert reply.ok, reply
        for x in subs:
            x.undeclare()
        for name, p in procs.items():
            assert p.poll() is None, f"{name} died: {(tmp_path / f'{name}.log').read_text()[-2000:]}"
    finally:
        cli.close()
        for p in procs.values():
            stop_process(p)

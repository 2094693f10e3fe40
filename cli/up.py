"""``wmr up``: a zenoh router and every service of the simulated stack, supervised.

Starts the router in this process (zenoh's standard port on loopback by default, so any zenoh
client can join), then each service as a child process connected to it. Shows one status line
per service from its liveliness token, restarts a service that exits (with back-off), and on
Ctrl-C stops the children (SIGTERM, then SIGKILL after a grace period) before the router.
Each child's output goes to ``<log-dir>/<service>.log``; a crash prints the log's last lines.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import os
import signal
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zenoh

from services.common import liveliness
from services.common.node import DEFAULT_ROUTER, ZenohSettings, zenoh_config
from services.common.settings import add_flag
from services.common.stack import DEFAULT_SERVICES, SIM_GAINS
from wmr import keys
from wmr.errors import ConfigError


def _die_with_parent(parent: int) -> Callable[[], None] | None:
    """For the child, between fork and exec: ask Linux for SIGTERM when the launcher dies, so
    a launcher killed by ``kill -9`` or a crash leaves no services behind (elsewhere: None)."""
    if not sys.platform.startswith("linux"):
        return None

    def arm() -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the launcher died before the request was armed
            os.kill(os.getpid(), signal.SIGTERM)

    return arm


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: asyncio.subprocess.Process | None = None
    started: float = 0.0
    restarts: int = 0
    backoff: float = 1.0
    alive: bool = False  #: its liveliness token is present
    last_exit: int | None = None
    log: IO[bytes] | None = field(default=None, repr=False)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr up",
        description="Start a zenoh router and the simulated stack (simulator with an emulated wheel MCU on a pty, "
        "camera-sim, vision, motor-bridge, controller) and the dashboard; Ctrl-C stops all. "
        "--services simulator,controller: direct path, the simulator's own poses.",
    )
    p.add_argument("--robot", default=os.environ.get("WMR_ROBOT", "sim"), help="robot name (default sim)")
    p.add_argument(
        "--listen",
        default=os.environ.get("WMR_LISTEN") or DEFAULT_ROUTER,
        help=f"router endpoint (default $WMR_LISTEN, else {DEFAULT_ROUTER}: loopback only)",
    )
    p.add_argument(
        "--dashboard-port",
        type=int,
        metavar="N",
        help="the dashboard's HTTP port (default its config's, 8080); a taken port is refused, never moved",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="resume the run the controller had when the previous stack stopped (default: a new stack starts idle)",
    )
    p.add_argument(
        "--services",
        default=",".join(DEFAULT_SERVICES),
        help=f"comma-separated services to run (default {','.join(DEFAULT_SERVICES)})",
    )
    p.add_argument("--log-dir", default="runs/logs", help="folder for each service's log (default runs/logs)")
    p.add_argument("--config-dir", help="folder with <service>.toml config files passed to each service")
    p.add_argument(
        "--tuned",
        metavar="FILE",
        help="`wmr tune` file for the controller and the dashboard: gains and estimator settings "
        "(default: the shipped tuning for the simulated camera; empty: the core's defaults)",
    )
    p.add_argument(
        "--mcu",
        choices=("emulator", "simavr"),
        default="emulator",
        help="the wheel MCU behind motor-bridge: emulator (the firmware's logic in Python, default) or simavr "
        "(the Uno build of firmware/wmr_dob_fw running in simavr; needs the AVR toolchain and simavr, "
        "see firmware/README.md)",
    )
    p.add_argument("--no-status", action="store_true", help="do not draw the status lines")
    add_flag(
        p,
        "--max-backoff-s",
        "--max-backoff",
        dest="max_backoff",
        type=float,
        default=30.0,
        metavar="S",
        help="longest wait before a restart, s (default 30)",
    )
    return p


def open_router(endpoint: str) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=(), listen=(endpoint,))))
    except Exception as exc:  # zenoh reports bind failures as its own error type
        raise ConfigError(
            f"cannot start the zenoh router on {endpoint}: {exc}. Is another `wmr up` running? "
            "Choose another port with --listen tcp/127.0.0.1:PORT"
        ) from None


class Supervisor:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.robot = args.robot
        self.endpoint = args.listen
        self.stopping = False
        log_dir = Path(args.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        names = [keys.service_name(s.strip()) for s in args.services.split(",") if s.strip()]
        if getattr(args, "tuned", None):
            from wmr.tune import load_tuning

            load_tuning(Path(args.tuned))  # a bad file is an error now, not a crash loop of two services
        self.children: dict[str, Child] = {}
        #: one id per `wmr up`, in each child's environment: the controller resumes a run after
        #: a crash within this stack, never one of a previous stack unless --resume
        self.stack_id = uuid.uuid4().hex[:12]
        self.dashboard_url = ""  #: where the dashboard serves (from its config file and env), if it runs
        serial = "simulator" in names and "motor-bridge" in names
        mcu = getattr(args, "mcu", "emulator")
        if mcu == "simavr" and not serial:
            raise ConfigError("--mcu simavr needs the simulator and motor-bridge in --services (the hardware path)")
        if mcu == "simavr":
            from services.simulator.simavr import build

            build()  # the .elf and the harness now: a missing toolchain is one error here, not a crash loop
        #: where the simulator's emulated MCU puts a symlink to its pty, for the bridge
        self.pty_link = (log_dir / f"{self.robot}.mcu-pty").resolve()
        for name in names:
            argv = [sys.executable, "-m", "cli", name, "--robot", self.robot, "--connect", self.endpoint]
            if name == "simulator" and serial:
                argv += ["--serial", "--pty-link", str(self.pty_link)]
                if mcu == "simavr":
                    argv += ["--mcu", "simavr"]
            elif name == "motor-bridge":
                argv += ["--port", str(self.pty_link)]
                if mcu == "simavr":  # the firmware boots with its own PI gains: send the simulator's design
                    argv += ["--kp", repr(SIM_GAINS[0]), "--ki", repr(SIM_GAINS[1])]
            if name == "simulator" and "vision" in names:
                argv += ["--pose-hz", "0"]  # poses come from camera-sim's frames through vision
            elif name == "vision":
                argv += ["--source", f"zenoh:{keys.key(self.robot, 'camera/frame')}"]
            if name == "controller":
                argv += ["--pose-source", "vision" if "vision" in names else "sim-camera"]
                if getattr(args, "resume", False):
                    argv += ["--resume"]
            if name == "dashboard" and getattr(args, "dashboard_port", None) is not None:
                argv += ["--port", str(args.dashboard_port)]
            if name in ("controller", "dashboard") and getattr(args, "tuned", None) is not None:
                argv += ["--tuned", args.tuned]
            config = Path(args.config_dir) / f"{name}.toml" if args.config_dir else None
            old = {v: k for k, v in keys.SERVICE_ALIASES.items()}.get(name)
            if config is not None and not config.exists() and old and (config.parent / f"{old}.toml").exists():
                config = config.parent / f"{old}.toml"  # a config folder of the previous release
            if config is not None and config.exists():
                argv += ["--config", str(config)]
            else:
                config = None
            if name == "dashboard":
                import dataclasses

                from dashboard.config import load, port_taken

                # What the dashboard will read (file, then env): a bad file is an error now, not a crash loop.
                dash_cfg = load(config)
                if getattr(args, "dashboard_port", None) is not None:
                    dash_cfg = dataclasses.replace(dash_cfg, port=args.dashboard_port)
                if port_taken(dash_cfg.host, dash_cfg.port):
                    raise ConfigError(
                        f"the dashboard's port {dash_cfg.port} on {dash_cfg.host} is taken (another `wmr up`?); "
                        "choose another with --dashboard-port N"
                    )
                self.dashboard_url = dash_cfg.url
            self.children[name] = Child(name, argv, log_dir / f"{name}.log")
        self.status_text = ""

    async def start(self, c: Child) -> None:
        c.log = open(c.log_path, "ab")  # noqa: SIM115 - kept open for the child's lifetime
        c.log.write(f"\n--- {time.strftime('%Y-%m-%d %H:%M:%S')} starting: {' '.join(c.argv)}\n".encode())
        c.log.flush()
        c.proc = await asyncio.create_subprocess_exec(
            *c.argv,
            env={**os.environ, "WMR_STACK_ID": self.stack_id},
            stdin=asyncio.subprocess.DEVNULL,
            stdout=c.log,
            stderr=c.log,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops the children in order
            preexec_fn=_die_with_parent(os.getpid()),
        )
        c.started = time.monotonic()

    async def watch(self, c: Child) -> None:
        """Keep ``c`` running: restart it with back-off whenever it exits."""
        while not self.stopping:
            await self.start(c)
            assert c.proc is not None
            code = await c.proc.wait()
            c.last_exit = code
            if c.log:
                c.log.close()
            if self.stopping:
                return
            ran = time.monotonic() - c.started
            if ran > 60.0:
                c.backoff = 1.0
            self.say(f"{c.name} exited with status {code} after {ran:.1f} s; restarting in {c.backoff:.0f} s")
            self.say(tail(c.log_path))
            await asyncio.sleep(c.backoff)
            c.backoff = min(c.backoff * 2.0, self.args.max_backoff)
            c.restarts += 1

    def say(self, text: str) -> None:
        if text:
            print(("\r\x1b[J" if self.draw else "") + text, flush=True)

    @property
    def draw(self) -> bool:
        return not self.args.no_status and sys.stdout.isatty()

    def status_lines(self, uptime: bool = True) -> list[str]:
        """One line per service: state, pid, uptime (s; left out unless ``uptime``), restarts."""
        now = time.monotonic()
        lines = []
        for c in self.children.values():
            running = c.proc is not None and c.proc.returncode is None
            state = "alive" if c.alive else ("starting" if running else "down")
            up = f"{now - c.started:6.0f} s" if running else "     - "
            pid = c.proc.pid if running and c.proc else "-"
            up_text = f"  up {up}" if uptime else ""
            lines.append(f"  {c.name:12s} {state:9s} pid {pid!s:>7s}{up_text}  restarts {c.restarts}")
        return lines

    def status_changes(self, last: dict[str, str]) -> list[str]:
        """The status lines (without uptime) of the services whose line differs from ``last``
        (name -> line), which is updated: for output that is not a terminal, a log."""
        changed = []
        for name, line in zip(self.children, self.status_lines(uptime=False), strict=True):
            if last.get(name) != line:
                last[name] = line
                changed.append(line)
        return changed

    async def show_status(self) -> None:
        """Redraw the status lines in place every 0.5 s on a terminal; elsewhere (a pipe, a
        file) print a service's line only when its state, pid or restart count changes."""
        last: dict[str, str] = {}
        while not self.stopping:
            if self.draw:
                lines = self.status_lines()
                sys.stdout.write("\x1b[J" + "\n".join(lines) + "\n" + f"\x1b[{len(lines)}A")
                sys.stdout.flush()
            elif not self.args.no_status:
                changed = self.status_changes(last)
                if changed:
                    print("\n".join(changed), flush=True)
            await asyncio.sleep(0.5)

    async def stop_all(self, grace: float = 5.0) -> None:
        self.stopping = True
        procs = [c.proc for c in self.children.values() if c.proc and c.proc.returncode is None]
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(asyncio.gather(*(p.wait() for p in procs)), grace)
        except TimeoutError:
            for p in procs:
                if p.returncode is None:
                    with contextlib.suppress(ProcessLookupError):
                        p.kill()
            await asyncio.gather(*(p.wait() for p in procs))

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        router = await asyncio.to_thread(open_router, self.endpoint)
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: its terminal was closed
            loop.add_signal_handler(sig, stop.set)

        def on_alive(name: str, alive: bool) -> None:  # zenoh thread: hand over only
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.set_alive, name, alive)

        sub = liveliness.watch(router, self.robot, on_alive)
        print(f"zenoh router on {self.endpoint}; robot {self.robot!r}; logs in {self.args.log_dir}/")
        if self.dashboard_url:
            print(f"dashboard: {self.dashboard_url}")
        print("`wmr status` shows the same from another terminal; Ctrl-C stops everything.")
        tasks = [asyncio.ensure_future(self.watch(c)) for c in self.children.values()]
        status = asyncio.ensure_future(self.show_status())
        try:
            await stop.wait()
        finally:
            self.say("stopping ...")
            await self.stop_all()
            for t in (*tasks, status):
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            sub.undeclare()
            router.close()
        codes = ", ".join(f"{c.name} {c.last_exit}" for c in self.children.values())
        print(f"stopped (exit codes: {codes})")
        return 0

    def set_alive(self, name: str, alive: bool) -> None:
        c = self.children.get(name)
        if c is not None:
            c.alive = alive


def tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return ""
    return "\n".join(f"    | {line}" for line in text)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.listen.startswith(("tcp/127.", "tcp/localhost", "tcp/[::1]")):
        print(f"note: the router listens on {args.listen}, reachable from other machines", file=sys.stderr)
    return asyncio.run(Supervisor(args).run())


if __name__ == "__main__":
    raise SystemExit(main())

"""The dashboard's settings: from a TOML file, then ``WMR_DASHBOARD_<KEY>`` environment
variables, then the flags, like the other services' settings.

The file's keys are the flags' names without the dashes (``port = 9090``, ``render_hz = 5``,
``runs-dir`` or ``runs_dir``), at the top level or in a ``[dashboard]`` table. Light on purpose
(no numpy, no viser): ``wmr up`` reads it to print where the dashboard will be.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr.errors import ConfigError
from wmr.tune import LIVE_TUNING

ENV_PREFIX = "WMR_DASHBOARD_"
CONFIG_ENV = "WMR_DASHBOARD_CONFIG"  #: the --config file when the flag is not given


@dataclass(frozen=True)
class DashboardConfig:
    host: str = "127.0.0.1"  #: address the HTTP server binds
    port: int = 8080  #: HTTP port
    render_hz: float = 15.0  #: chart and status updates per second sent to the browsers
    scene_hz: float = 2.0  #: 3D scene updates per second (each one is a WebGL render in every tab)
    scene_hold_s: float = 0.5  #: no scene updates for this long after a command button is pressed, s
    window_s: float = 20.0  #: initial chart window, s
    chart_points: int = 240  #: points per chart series (the data are resampled to this)
    trail_s: float = 20.0  #: length of the robot's trail in the scene, s
    runs_dir: Path = Path("runs/dashboard")  #: where load tests write their folders
    tuned: Path | None = LIVE_TUNING  #: a ``wmr tune`` file whose gains fill the gain fields (None: defaults)

    def __post_init__(self) -> None:
        if not self.host:
            raise ConfigError("--host must not be empty")
        if not 1.0 <= self.render_hz <= 60.0:
            raise ConfigError(f"--render-hz must be within 1..60, got {self.render_hz}")
        if not 1 <= self.port <= 65535:
            raise ConfigError(f"--port must be within 1..65535, got {self.port}")
        if not 0.5 <= self.scene_hz <= 60.0:
            raise ConfigError(f"--scene-hz must be within 0.5..60, got {self.scene_hz}")
        if not 0.0 <= self.scene_hold_s <= 5.0:
            raise ConfigError(f"--scene-hold must be within 0..5 s, got {self.scene_hold_s}")
        if not 5.0 <= self.window_s <= 120.0:
            raise ConfigError(f"--window must be within 5..120 s, got {self.window_s}")
        if not 20 <= self.chart_points <= 5000:
            raise ConfigError(f"--chart-points must be within 20..5000, got {self.chart_points}")

    @property
    def url(self) -> str:
        """Where a browser on this machine reaches the dashboard (a wildcard bind: loopback)."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "[::]") else self.host
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"  # an IPv6 address in a URL
        return f"http://{host}:{self.port}"


#: option (the flag without dashes, also the file key) -> (field, type, metavar, help)
OPTIONS: dict[str, tuple[str, type, str, str]] = {
    "host": ("host", str, "ADDR", "address to bind (0.0.0.0 shares it on the network, without login)"),
    "port": ("port", int, "N", "HTTP port"),
    "render_hz": ("render_hz", float, "X", "page updates per second"),
    "scene_hz": ("scene_hz", float, "X", "3D scene updates per second"),
    "scene_hold": (
        "scene_hold_s",
        float,
        "S",
        "seconds without scene updates after a command button is pressed, so that its outcome "
        "shows at once in a browser without a GPU",
    ),
    "window": ("window_s", float, "S", "initial chart window, s"),
    "chart_points": ("chart_points", int, "N", "points per chart series"),
    "runs_dir": ("runs_dir", Path, "DIR", "folder for load-test results"),
    "tuned": ("tuned", Path, "FILE", "`wmr tune` file whose gains fill the gain fields (empty: the laws' defaults)"),
}


def env_name(option: str) -> str:
    return ENV_PREFIX + option.upper()


def flag(option: str) -> str:
    return "--" + option.replace("_", "-")


def _coerce(option: str, raw: Any, source: str) -> Any:
    _, kind, _, _ = OPTIONS[option]
    where = f"{option} ({source})"
    if option == "tuned" and isinstance(raw, str) and not raw.strip():
        return None  # no tuning: the laws' own defaults
    if kind is str or kind is Path:
        if not isinstance(raw, str) or not raw.strip():
            raise ConfigError(f"{where} must be a non-empty string, got {raw!r}")
        return raw.strip() if kind is str else Path(raw).expanduser()
    try:
        if isinstance(raw, bool) or (kind is int and isinstance(raw, float)):  # TOML true or 8080.5: no port
            raise ValueError
        return kind(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"{where} must be {'an integer' if kind is int else 'a number'}, got {raw!r}") from None


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and one flag per option, all defaulting to None (= not given)."""
    d = DashboardConfig()
    p.add_argument(
        "--config",
        metavar="FILE",
        default=os.environ.get(CONFIG_ENV) or None,
        help=f"TOML file with any of the settings below (keys: the flags without dashes; env {CONFIG_ENV})",
    )
    g = p.add_argument_group("dashboard settings (env variable in brackets)")
    for option, (field, kind, metavar, text) in OPTIONS.items():
        default = getattr(d, field)
        g.add_argument(
            flag(option),
            dest=option,
            type=str if kind is Path else kind,
            metavar=metavar,
            default=None,
            help=f"{text} (default {default}) [{env_name(option)}]",
        )


def config_from(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> DashboardConfig:
    """The settings from the TOML ``file`` dict, then ``WMR_DASHBOARD_<KEY>`` variables of
    ``env`` (default: the process's), then the flags of ``args`` (attributes named like the
    options; None = not given). Raises ConfigError naming the key and where its value came from."""
    env = os.environ if env is None else env
    table: Mapping[str, Any] = file or {}
    if isinstance(table.get("dashboard"), Mapping):
        table = table["dashboard"]
    table = {str(k).replace("-", "_"): v for k, v in table.items()}
    unknown = sorted(k for k in table if k not in OPTIONS)
    if unknown:
        raise ConfigError(
            f"dashboard config file: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(OPTIONS)}"
        )
    values: dict[str, Any] = {}
    for option, (field, _, _, _) in OPTIONS.items():
        if option in table:
            values[field] = _coerce(option, table[option], "config file")
        if env.get(env_name(option), "") != "":
            values[field] = _coerce(option, env[env_name(option)], f"env {env_name(option)}")
        given = getattr(args, option, None) if args is not None else None
        if given is not None:
            values[field] = _coerce(option, given, f"flag {flag(option)}")
    return DashboardConfig(**values)


def load(path: str | os.PathLike[str] | None, env: Mapping[str, str] | None = None) -> DashboardConfig:
    """The settings the dashboard started with ``--config path`` (None: ``$WMR_DASHBOARD_CONFIG``
    if set) and no other flags will use, in environment ``env`` (default: the process's);
    ConfigError if the file cannot be read or has a bad value."""
    from services.common.node import load_config_file

    env = os.environ if env is None else env
    file = os.fspath(path) if path is not None else (env.get(CONFIG_ENV) or None)
    return config_from(None, load_config_file(file), env)


__all__ = ["CONFIG_ENV", "OPTIONS", "DashboardConfig", "add_config_args", "config_from", "env_name", "load"]


def port_taken(host: str, port: int) -> bool:
    """Whether a TCP server could not bind ``host:port`` now (another server holds it)."""
    import socket

    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host.strip("[]"), port))
        except OSError:
            return True
    return False

"""The dashboard's settings, loaded as every service's are (:mod:`services.common.settings`,
section ``dashboard``): a TOML file, then ``WMR_DASHBOARD_<NAME>`` environment variables, then
the flags.

The file's keys are the flags' names without the dashes (``port = 9090``, ``render_hz = 5``,
``runs-dir`` or ``runs_dir``), at the top level or in a ``[dashboard]`` table; the old
spellings ``window`` and ``scene_hold`` (``--window``, ``--scene-hold``) still work. Light on
purpose (no numpy, no viser): ``wmr up`` reads it to print where the dashboard will be.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.common.settings import Setting, Settings, load_file
from wmr.errors import ConfigError
from wmr.tune import LIVE_TUNING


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
            raise ConfigError(f"--scene-hold-s must be within 0..5 s, got {self.scene_hold_s}")
        if not 5.0 <= self.window_s <= 120.0:
            raise ConfigError(f"--window-s must be within 5..120 s, got {self.window_s}")
        if not 20 <= self.chart_points <= 5000:
            raise ConfigError(f"--chart-points must be within 20..5000, got {self.chart_points}")

    @property
    def url(self) -> str:
        """Where a browser on this machine reaches the dashboard (a wildcard bind: loopback)."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "[::]") else self.host
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"  # an IPv6 address in a URL
        return f"http://{host}:{self.port}"


def _path(name: str, value: str) -> Path:
    return Path(value).expanduser()


#: Every setting, once: its file key, flag (with dashes) and environment variable
#: (``WMR_DASHBOARD_<NAME>``) come from its name (see :mod:`services.common.settings`).
_D = DashboardConfig()
SETTINGS = Settings(
    "dashboard",
    [
        Setting(
            "host",
            str,
            f"address to bind (0.0.0.0 shares it on the network, without login; default {_D.host})",
            metavar="ADDR",
        ),
        Setting("port", int, f"HTTP port (default {_D.port})"),
        Setting("render_hz", float, f"page updates per second (default {_D.render_hz:g})"),
        Setting("scene_hz", float, f"3D scene updates per second (default {_D.scene_hz:g})"),
        Setting(
            "scene_hold_s",
            float,
            "seconds without scene updates after a command button is pressed, so that its outcome "
            f"shows at once in a browser without a GPU (default {_D.scene_hold_s:g})",
            aliases=("scene_hold",),
            metavar="S",
        ),
        Setting(
            "window_s", float, f"initial chart window, s (default {_D.window_s:g})", aliases=("window",), metavar="S"
        ),
        Setting("chart_points", int, f"points per chart series (default {_D.chart_points})"),
        # Strings made paths by the check: a path's error reads "must be a non-empty string".
        Setting("runs_dir", str, f"folder for load-test results (default {_D.runs_dir})", check=_path, metavar="DIR"),
        Setting(
            "tuned",
            str,
            "`wmr tune` file whose gains fill the gain fields (empty: the laws' defaults)",
            empty=None,
            check=_path,
            metavar="FILE",
        ),
    ],
)
CONFIG_ENV = SETTINGS.config_env  #: the --config file when the flag is not given


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and one flag per setting, all defaulting to None (= not given)."""
    SETTINGS.add_to(p)


def config_from(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> DashboardConfig:
    """The settings from the TOML ``file`` dict, then ``WMR_DASHBOARD_<NAME>`` variables of
    ``env`` (default: the process's), then the flags of ``args`` (None = not given). Raises
    ConfigError naming the key and where its value came from."""
    return DashboardConfig(**SETTINGS.values(args, file, env))


def load(path: str | os.PathLike[str] | None, env: Mapping[str, str] | None = None) -> DashboardConfig:
    """The settings the dashboard started with ``--config path`` (None: ``$WMR_DASHBOARD_CONFIG``
    if set) and no other flags will use, in environment ``env`` (default: the process's);
    ConfigError if the file cannot be read or has a bad value."""
    env = os.environ if env is None else env
    file = os.fspath(path) if path is not None else (env.get(CONFIG_ENV) or None)
    return config_from(None, load_file(file), env)


__all__ = ["CONFIG_ENV", "SETTINGS", "DashboardConfig", "add_config_args", "config_from", "load", "port_taken"]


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

"""One settings loader for every service: a TOML file, then environment variables, then flags.

A service lists its settings once, as :class:`Setting` items of a :class:`Settings` table::

    SETTINGS = Settings("bridge", [
        Setting("port", str, "serial device"),
        Setting("cmd_timeout_s", float, "zero command after this long without wheels/cmd, s",
                aliases=("cmd_timeout",)),
        Setting("serial", bool, "drive the wheels through an emulated MCU"),
    ])
    SETTINGS.add_to(parser)            # --config FILE and one flag per setting
    cfg = BridgeConfig(**SETTINGS.resolve(args))

The rules, the same for every service:

- A setting's name is its key in the file and, with dashes, its flag (``cmd_timeout_s`` is
  ``--cmd-timeout-s``); its environment variable is the prefix plus the name in capitals
  (``WMR_BRIDGE_CMD_TIMEOUT_S``). Old spellings listed in ``aliases`` still work as keys, flags
  and environment variables (the current name wins), and are left out of ``--help``.
- The file is ``--config FILE`` (or ``<prefix>CONFIG``). Its keys are read from its
  ``[section]`` table if it has one, else from the top level; a key may be written with dashes
  or underscores. An unknown key is an error that lists the known ones.
- An empty environment variable counts as not set.
- Later sources win: file, then environment, then flags.
- Booleans take true/false, 1/0, yes/no, on/off, and have a ``--x`` and a ``--no-x`` flag.
  Numbers refuse booleans (TOML ``true`` is no number of seconds); integers refuse fractions.
- Every error is a :class:`~wmr.errors.ConfigError` naming the key and where its value came
  from, e.g. ``cmd_timeout_s (env WMR_BRIDGE_CMD_TIMEOUT_S) must be a number, got 'x'``.

Ranges are the config dataclass's business (its ``__post_init__``), or a ``check`` here.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr.errors import ConfigError

TRUE = ("1", "true", "yes", "on")
FALSE = ("0", "false", "no", "off")


def load_file(path: str | os.PathLike[str] | None) -> dict[str, Any]:
    """A TOML settings file as a dict ({} for None), or ConfigError naming the file."""
    if path is None or os.fspath(path) == "":
        return {}
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path}: cannot read it: {exc}") from None


@dataclass(frozen=True)
class Setting:
    """One setting: its name (file key, flag, environment variable), type and help.

    ``kind`` is ``float``, ``int``, ``bool``, ``str``, ``Path`` or a dataclass of numbers (a
    ``[name]`` table of the file, e.g. ``[robot]`` for RobotParams; no flag, no environment).
    """

    name: str
    kind: Any
    help: str
    field: str = ""  #: the config dataclass's field (default: the name)
    aliases: tuple[str, ...] = ()  #: old names, still accepted as keys, flags and env variables, hidden from --help
    choices: tuple[str, ...] = ()  #: allowed values of a str setting
    empty: Any = ...  #: what an empty string means (e.g. None: "no file"); ... = an error
    check: Callable[[str, Any], Any] | None = None  #: (name, value) -> value, raising ConfigError
    metavar: str | None = None

    @property
    def dest(self) -> str:
        return self.field or self.name

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def is_table(self) -> bool:
        return dataclasses.is_dataclass(self.kind)

    def coerce(self, raw: Any, where: str) -> Any:
        """``raw`` (from a file, an environment variable or a flag) as this setting's type."""
        name = f"{self.name} ({where})"
        kind = self.kind
        if isinstance(raw, str) and self.empty is not ... and not raw.strip():
            return self.empty
        if self.is_table:
            value = _table(self.name, kind, raw)
        elif kind is bool:
            value = _boolean(name, raw)
        elif kind is str or kind is Path:
            if not isinstance(raw, (str, os.PathLike)) or not os.fspath(raw).strip():
                raise ConfigError(f"{name} must be a non-empty {'path' if kind is Path else 'string'}, got {raw!r}")
            text = os.fspath(raw).strip()
            if self.choices and text not in self.choices:
                raise ConfigError(f"{name} must be one of {', '.join(self.choices)}, got {raw!r}")
            value = Path(text).expanduser() if kind is Path else text
        else:
            value = _number(name, kind, raw)
        return self.check(name, value) if self.check is not None else value


def _boolean(name: str, raw: Any) -> bool:
    if isinstance(raw, bool):
        return raw
    text = str(raw).strip().lower()
    if text in TRUE:
        return True
    if text in FALSE:
        return False
    raise ConfigError(f"{name} must be true or false, got {raw!r}")


def _number(name: str, kind: type, raw: Any) -> Any:
    what = "a whole number" if kind is int else "a number"
    if isinstance(raw, bool):
        raise ConfigError(f"{name} must be {what}, got {raw!r}")
    if isinstance(raw, str):
        try:
            raw = float(raw.strip()) if kind is float else int(raw.strip())
        except ValueError:
            raise ConfigError(f"{name} must be {what}, got {raw!r}") from None
    if kind is int and isinstance(raw, float):
        if not raw.is_integer():
            raise ConfigError(f"{name} must be {what}, got {raw!r}")
        raw = int(raw)
    if not isinstance(raw, (int, float)):
        raise ConfigError(f"{name} must be {what}, got {raw!r}")
    return kind(raw)


def _table(name: str, kind: Any, data: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file: [{name}] must be a table, got {data!r}")
    allowed = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"config file: [{name}] has unknown keys {unknown}; allowed: {sorted(allowed)}")
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"config file: {name}.{k} must be a number, got {v!r}")
    return kind(**data)


class Settings:
    """The settings of one service (see the module's rules)."""

    def __init__(self, section: str, items: Iterable[Setting], env_prefix: str | None = None) -> None:
        self.section = section
        self.items = list(items)
        self.env_prefix = env_prefix if env_prefix is not None else f"WMR_{section.upper().replace('-', '_')}_"
        self._by_key: dict[str, Setting] = {}
        for s in self.items:
            for key in (s.name, *s.aliases):
                if key in self._by_key:
                    raise ValueError(f"settings of {section}: {key!r} is listed twice")
                self._by_key[key] = s

    @property
    def config_env(self) -> str:
        """The environment variable that names the file when ``--config`` is not given."""
        return self.env_prefix + "CONFIG"

    def env_name(self, s: Setting) -> str:
        return self.env_prefix + s.name.upper()

    def add_to(self, parser: argparse.ArgumentParser, title: str | None = None) -> None:
        """``--config FILE`` and one flag per setting (default None = not given) on ``parser``."""
        parser.add_argument(
            "--config",
            metavar="FILE",
            default=None,
            help=f"TOML file with any of the settings below (keys: the flags without dashes, at the top level "
            f"or in a [{self.section}] table; env {self.config_env})",
        )
        group = parser.add_argument_group(title or f"{self.section} settings (env variable in brackets)")
        for s in self.items:
            if s.is_table:
                continue
            text = f"{s.help} [{self.env_name(s)}]"
            old = ["--" + a.replace("_", "-") for a in s.aliases]
            if s.kind is bool:
                add_flag(group, s.flag, *old, dest=s.dest, action=argparse.BooleanOptionalAction, default=None,
                         help=text)  # fmt: skip
            else:
                add_flag(group, s.flag, *old, dest=s.dest, type=str, default=None, metavar=s.metavar or _metavar(s),
                         help=text)  # fmt: skip

    def file_table(self, file: Mapping[str, Any] | None) -> dict[str, Any]:
        """The part of a settings file that is this service's, keys normalised, unknown keys refused."""
        table: Mapping[str, Any] = file or {}
        if isinstance(table.get(self.section), Mapping):
            table = table[self.section]
        out = {str(k).replace("-", "_"): v for k, v in table.items()}
        unknown = sorted(k for k in out if k not in self._by_key)
        if unknown:
            known = ", ".join(s.name for s in self.items)
            raise ConfigError(
                f"{self.section} config file: unknown key(s) {', '.join(map(repr, unknown))}; known: {known}"
            )
        return out

    def values(
        self,
        args: argparse.Namespace | None = None,
        file: Mapping[str, Any] | None = None,
        env: Mapping[str, str] | None = None,
    ) -> dict[str, Any]:
        """``{field: value}`` for every setting the file dict, ``env`` (default: the process's) or
        the flags in ``args`` (attributes named like the fields, None = not given) gave."""
        env = os.environ if env is None else env
        table = self.file_table(file)
        out: dict[str, Any] = {}
        for s in self.items:
            for key in (*reversed(s.aliases), s.name):  # the current name wins over an old one
                if key in table:
                    out[s.dest] = s.coerce(table[key], "config file")
            if not s.is_table:
                for var in (*(self.env_prefix + a.upper() for a in reversed(s.aliases)), self.env_name(s)):
                    raw = env.get(var, "")
                    if raw.strip():  # the current name wins over an old one
                        out[s.dest] = s.coerce(raw, f"env {var}")
                given = getattr(args, s.dest, None) if args is not None else None
                if given is not None:
                    out[s.dest] = s.coerce(given, f"flag {s.flag}")
        return out

    def resolve(self, args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None) -> dict[str, Any]:
        """:meth:`values` with the file that ``args.config`` (or the config environment
        variable) names."""
        env = os.environ if env is None else env
        path = getattr(args, "config", None) if args is not None else None
        path = path or env.get(self.config_env) or None
        return self.values(args, load_file(path), env)


def _metavar(s: Setting) -> str:
    if s.choices:
        return "{" + ",".join(s.choices) + "}"
    return {float: "X", int: "N", str: "TEXT", Path: "PATH"}.get(s.kind, "VALUE")


def positive(name: str, value: Any) -> Any:
    """A ``check``: the value must be > 0."""
    if not value > 0:
        raise ConfigError(f"{name} must be > 0, got {value!r}")
    return value


def non_negative(name: str, value: Any) -> Any:
    """A ``check``: the value must be >= 0."""
    if not value >= 0:
        raise ConfigError(f"{name} must be >= 0, got {value!r}")
    return value


__all__ = ["Setting", "Settings", "load_file", "non_negative", "positive"]


def add_flag(parser: Any, flag: str, *old: str, **kw: Any) -> argparse.Action:
    """``parser.add_argument(flag, **kw)`` plus old spellings of it that still parse and stay out
    of ``--help`` (the naming rule renames flags with one release of grace, see CONTRIBUTING.md).

    ``parser`` may be an argument group. The old spellings share the new one's dest; only the
    new one carries the default.
    """
    action = parser.add_argument(flag, **kw)
    hidden = {k: v for k, v in kw.items() if k not in ("help", "default", "required", "metavar")}
    hidden["dest"] = action.dest
    for spelling in old:
        parser.add_argument(spelling, help=argparse.SUPPRESS, default=argparse.SUPPRESS, **hidden)
    return action

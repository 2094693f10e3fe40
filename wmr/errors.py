"""Errors the core raises for bad input. Every message names the offending parameter."""

from __future__ import annotations

import math


class ConfigError(ValueError):
    """A parameter, file or configuration value is invalid. The message names it."""


def require_finite(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise ConfigError naming ``name`` if it is not finite.

    Text that reads as a number (a flag, an environment variable) counts; see
    :func:`require_number` where only a real number may do.
    """
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(f):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return f


def require_number(name: str, value: object) -> float:
    """Like :func:`require_finite`, but text (a quoted TOML value) and booleans are refused too,
    so a typo in a file is named instead of being taken for a number."""
    if isinstance(value, (str, bytes, bool)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    return require_finite(name, value)


def require_positive(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise ConfigError if it is not finite and > 0."""
    f = require_finite(name, value)
    if f <= 0.0:
        raise ConfigError(f"{name} must be positive, got {value!r}")
    return f


def require_non_negative(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise ConfigError if it is not finite and >= 0."""
    f = require_finite(name, value)
    if f < 0.0:
        raise ConfigError(f"{name} must be zero or positive, got {value!r}")
    return f

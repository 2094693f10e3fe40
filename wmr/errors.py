"""Errors the core raises for bad input. Every message names the offending parameter."""

from __future__ import annotations

import math


class ConfigError(ValueError):
    """A parameter, file or configuration value is invalid. The message names it."""


def require_finite(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise ConfigError naming ``name`` if it is not finite.

    Only numbers count: text such as ``"3"`` (a quoted TOML value) and booleans are refused,
    so a typo in a file is named instead of being taken for a number or failing later.
    """
    if isinstance(value, (str, bytes, bool)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(f):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return f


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

"""Disturbance profiles as data: load torques, wheel slips and payload changes over time.

A profile is a :class:`DisturbanceProfile` of :class:`Signal` values, so users write their own in
a TOML or JSON file (see ``experiments/disturbances/`` and ``docs/model.md``) instead of code.

Slip model: the longitudinal slip rate of each wheel is a time-varying fraction of its rim speed,
gamma_dot_i = slip_ratio_i(t) * r * phi_dot_i (m/s), the paper's form; the lateral slip rate of M
is eta_dot = lateral_slip(t) + lateral_slip_ratio(t) * r (phi_dot_R + phi_dot_L) / 2 (m/s): a
signal in m/s plus a fraction of the forward rim speed. Load torques tau_d(t) act on the wheel
shafts (N m) as in eq (2). Why ``paper`` reads the printed eta_dot = 0.2 sin t as a fraction of the
forward speed and ``paper-literal`` as m/s: ``docs/model.md``, "Disturbance profiles".
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from wmr.errors import ConfigError


@dataclass(frozen=True)
class Sine:
    """amplitude * sin(omega * t + phase)."""

    amplitude: float
    omega: float  #: rad/s
    phase: float = 0.0  #: rad


@dataclass(frozen=True)
class Step:
    """Adds ``value`` from time ``t`` on (its time derivative is taken as zero)."""

    t: float  #: s
    value: float


@dataclass(frozen=True)
class Signal:
    """offset + sum of sines + sum of steps, with an analytic time derivative."""

    offset: float = 0.0
    sines: tuple[Sine, ...] = ()
    steps: tuple[Step, ...] = ()

    def value(self, t: float) -> float:
        v = self.offset
        for s in self.sines:
            v += s.amplitude * math.sin(s.omega * t + s.phase)
        for st in self.steps:
            if t >= st.t:
                v += st.value
        return v

    def rate(self, t: float) -> float:
        """Time derivative of :meth:`value` (steps contribute nothing), per second."""
        v = 0.0
        for s in self.sines:
            v += s.amplitude * s.omega * math.cos(s.omega * t + s.phase)
        return v

    def values(self, ts: np.ndarray) -> np.ndarray:
        """:meth:`value` at every time in ``ts`` (vectorised)."""
        v = np.full(ts.shape, self.offset, dtype=float)
        for s in self.sines:
            v += s.amplitude * np.sin(s.omega * ts + s.phase)
        for st in self.steps:
            v += np.where(ts >= st.t, st.value, 0.0)
        return v

    def rates(self, ts: np.ndarray) -> np.ndarray:
        """:meth:`rate` at every time in ``ts`` (vectorised)."""
        v = np.zeros(ts.shape, dtype=float)
        for s in self.sines:
            v += s.amplitude * s.omega * np.cos(s.omega * ts + s.phase)
        return v

    @property
    def is_zero(self) -> bool:
        return self.offset == 0.0 and not self.sines and not self.steps


@dataclass(frozen=True)
class PayloadChange:
    """From time ``t`` on the payload carried is the initial one plus ``add_kg``."""

    t: float  #: s
    add_kg: float


ZERO = Signal()


class DisturbanceGrid(NamedTuple):
    """A profile sampled on the physics time grid (lists, one entry per physics step)."""

    k_r: list[float]  #: slip ratio, right
    k_l: list[float]
    kd_r: list[float]  #: its time derivative, 1/s
    kd_l: list[float]
    eta: list[float]  #: lateral slip rate, m/s
    eta_d: list[float]  #: its time derivative, m/s^2
    td_r: list[float]  #: load torque, N m
    td_l: list[float]
    k_eta: list[float]  #: lateral slip as a fraction of the forward rim speed, dimensionless
    kd_eta: list[float]  #: its time derivative, 1/s


@dataclass(frozen=True)
class DisturbanceProfile:
    """Everything that disturbs the robot, as functions of time."""

    name: str = "none"
    tau_d_right: Signal = ZERO  #: load torque on the right wheel shaft, N m
    tau_d_left: Signal = ZERO  #: load torque on the left wheel shaft, N m
    slip_ratio_right: Signal = ZERO  #: gamma_dot_R / (r phi_dot_R), dimensionless
    slip_ratio_left: Signal = ZERO  #: gamma_dot_L / (r phi_dot_L), dimensionless
    lateral_slip: Signal = ZERO  #: the part of eta_dot (lateral slip rate of M) given in m/s
    #: the part of eta_dot proportional to the forward rim speed: eta_dot += this * r (phi_dot_R + phi_dot_L) / 2
    lateral_slip_ratio: Signal = ZERO
    payload_changes: tuple[PayloadChange, ...] = field(default=())
    description: str = ""

    def payload_add_at(self, t: float) -> float:
        """Payload mass added to the initial one at time ``t``, kg."""
        add = 0.0
        for ch in sorted(self.payload_changes, key=lambda c: c.t):
            if t >= ch.t:
                add = ch.add_kg
        return add

    def grid(self, t0: float, dt: float, n: int) -> DisturbanceGrid:
        """The profile sampled at t0 + i dt, i = 0 .. n-1, as plain lists for fast stepping."""
        return DisturbanceGrid(*(row.tolist() for row in self._rows(t0, dt, n)))

    def grid_array(self, t0: float, dt: float, n: int) -> np.ndarray:
        """:meth:`grid` as one ``(10, n)`` array, rows in :class:`DisturbanceGrid`'s order."""
        return np.stack(self._rows(t0, dt, n))

    def _rows(self, t0: float, dt: float, n: int) -> list[np.ndarray]:
        # the live simulator asks for a few steps at a time: no stacking on that path
        ts = t0 + dt * np.arange(n)
        return [
            self.slip_ratio_right.values(ts),
            self.slip_ratio_left.values(ts),
            self.slip_ratio_right.rates(ts),
            self.slip_ratio_left.rates(ts),
            self.lateral_slip.values(ts),
            self.lateral_slip.rates(ts),
            self.tau_d_right.values(ts),
            self.tau_d_left.values(ts),
            self.lateral_slip_ratio.values(ts),
            self.lateral_slip_ratio.rates(ts),
        ]

    def to_dict(self) -> dict[str, Any]:
        from wmr.params import to_dict

        d: dict[str, Any] = to_dict(self)
        return d


def _paper_like(
    name: str, description: str, lateral: Signal = ZERO, lateral_ratio: Signal = ZERO
) -> DisturbanceProfile:
    """Section 5's tau_d and gamma_dot with the given lateral slip."""
    return DisturbanceProfile(
        name=name,
        tau_d_right=Signal(1.0, (Sine(1.0, 0.2),)),
        tau_d_left=Signal(1.0, (Sine(1.0, 0.2, math.pi / 2),)),
        slip_ratio_right=Signal(0.0, (Sine(0.2, 1.0),)),
        slip_ratio_left=Signal(0.0, (Sine(0.2, 1.0, math.pi / 2),)),
        lateral_slip=lateral,
        lateral_slip_ratio=lateral_ratio,
        description=description,
    )


_SECTION_5 = "tau_d = [1 + sin 0.2t, 1 + cos 0.2t] N m, gamma_dot = [0.2 r phi_dot_R sin t, 0.2 r phi_dot_L cos t]"
NONE = DisturbanceProfile(name="none", description="no disturbance, no slip")
# Descriptions travel with a profile as data (at most NAME_MAX characters); docs/model.md has the rest.
PAPER = _paper_like(
    "paper",
    f"section 5, slips as factors of the wheel speed: {_SECTION_5}, eta_dot = 0.2 sin t r (phi_dot_R + phi_dot_L)/2",
    lateral_ratio=Signal(0.0, (Sine(0.2, 1.0),)),
)
PAPER_LITERAL = _paper_like(
    "paper-literal",
    f"section 5, eta_dot read in m/s as printed: {_SECTION_5}, eta_dot = 0.2 sin t m/s",
    lateral=Signal(0.0, (Sine(0.2, 1.0),)),
)
REALISTIC = _paper_like(
    "realistic",
    f"{_SECTION_5}, eta_dot = 0.02 sin t m/s (the paper profile's lateral slip at the circle's 0.1 m/s)",
    lateral=Signal(0.0, (Sine(0.02, 1.0),)),
)
LOAD_STEP = DisturbanceProfile(
    **{
        **{f.name: getattr(REALISTIC, f.name) for f in fields(REALISTIC)},
        "name": "load-step",
        "payload_changes": (PayloadChange(40.0, 5.0),),
        "description": "realistic, plus 5 kg more payload from t = 40 s",
    }
)

BUILTIN_PROFILES: dict[str, DisturbanceProfile] = {
    p.name: p for p in (NONE, PAPER, PAPER_LITERAL, REALISTIC, LOAD_STEP)
}


def register_profile(profile: DisturbanceProfile) -> None:
    """Make ``profile`` known by its name, as the built-in ones are (``disturbance = "its-name"``).

    ConfigError if the name is taken. ``examples/04_custom_disturbance.py`` shows one.
    """
    if profile.name in BUILTIN_PROFILES:
        raise ConfigError(f"a disturbance profile named {profile.name!r} exists already")
    BUILTIN_PROFILES[profile.name] = profile


#: The bounds of a profile given as data (a file or sim/disturbance): each signal's peak
#: (abs(offset) + sum of abs(amplitude) + sum of abs(step value)), its peak rate (sum of
#: abs(amplitude * omega)) and each number's range. Within them the plant stays finite and
#: its wheels within the wire's 100 rad/s (tests/test_simulator_service.py drives the strongest).
SIGNAL_PEAK: dict[str, tuple[float, float, str]] = {
    "tau_d_right": (20.0, 200.0, "N m"),  # the default motor's stall torque at the wheel is 18.8 N m
    "tau_d_left": (20.0, 200.0, "N m"),
    "slip_ratio_right": (0.5, 5.0, ""),  # -1 would be a wheel with no grip at all (the model's pole)
    "slip_ratio_left": (0.5, 5.0, ""),
    "lateral_slip": (0.5, 5.0, "m/s"),
    "lateral_slip_ratio": (0.5, 5.0, ""),  # eta_dot up to half the forward rim speed (`paper`: 0.2)
}
OMEGA_MAX = 500.0  #: rad/s: a sine's angular frequency (the physics runs at 1 kHz)
PHASE_MAX = 1000.0  #: rad
T_MAX = 86400.0  #: s: step and payload-change times within +-a day
PAYLOAD_STEP_MAX_KG = 50.0  #: kg: abs(add_kg) of a payload change (the total stays within 0 .. 50 kg)
ITEMS_MAX = 64  #: sines, steps or payload changes in one list
NAME_MAX = 256  #: characters of a name or description


def _num(name: str, value: object, lo: float, hi: float, unit: str = "") -> float:
    """``value`` as a float within lo .. hi; a boolean, text or other value is refused, naming
    the field, its range and its unit."""
    rng = f"within {lo:g} .. {hi:g} {unit}".rstrip()
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number {rng}, got {repr(value)[:80]}")
    f = float(value)
    if not math.isfinite(f):
        raise ConfigError(f"{name} must be finite, {rng}, got {value!r}")
    if not lo <= f <= hi:
        raise ConfigError(f"{name} must be {rng}, got {value!r}")
    return f


def _items(name: str, data: Any) -> list[Any] | tuple[Any, ...]:
    if not isinstance(data, (list, tuple)):
        raise ConfigError(f"{name} must be a list of tables, got {repr(data)[:80]}")
    if len(data) > ITEMS_MAX:
        raise ConfigError(f"{name} has {len(data)} entries, more than the limit of {ITEMS_MAX}")
    return data


def _signal_from(name: str, data: Any, peak: float = math.inf, unit: str = "", rate: float = math.inf) -> Signal:
    if isinstance(data, (int, float)) and not isinstance(data, bool):
        return Signal(_num(name, data, -peak, peak, unit))
    if not isinstance(data, Mapping):
        raise ConfigError(f"{name} must be a number or a table with offset/sines/steps, got {repr(data)[:80]}")
    unknown = set(data) - {"offset", "sines", "steps"}
    if unknown:
        raise ConfigError(f"{name}: unknown keys {sorted(unknown)} (use offset, sines, steps)")
    sines = []
    for i, s in enumerate(_items(f"{name}.sines", data.get("sines", ()))):
        try:
            sines.append(
                Sine(
                    _num(f"{name}.sines[{i}].amplitude", s["amplitude"], -peak, peak, unit),
                    _num(f"{name}.sines[{i}].omega", s["omega"], -OMEGA_MAX, OMEGA_MAX, "rad/s"),
                    _num(f"{name}.sines[{i}].phase", s.get("phase", 0.0), -PHASE_MAX, PHASE_MAX, "rad"),
                )
            )
        except (KeyError, TypeError, AttributeError):
            raise ConfigError(f"{name}.sines[{i}] needs amplitude and omega") from None
    steps = []
    for i, s in enumerate(_items(f"{name}.steps", data.get("steps", ()))):
        try:
            steps.append(
                Step(
                    _num(f"{name}.steps[{i}].t", s["t"], -T_MAX, T_MAX, "s"),
                    _num(f"{name}.steps[{i}].value", s["value"], -peak, peak, unit),
                )
            )
        except (KeyError, TypeError, AttributeError):
            raise ConfigError(f"{name}.steps[{i}] needs t and value") from None
    sig = Signal(_num(f"{name}.offset", data.get("offset", 0.0), -peak, peak, unit), tuple(sines), tuple(steps))
    total = abs(sig.offset) + sum(abs(x.amplitude) for x in sig.sines) + sum(abs(x.value) for x in sig.steps)
    if total > peak * (1 + 1e-12):
        raise ConfigError(
            f"{name}: its peak (abs(offset) + sum of abs(amplitude) and abs(step value)) is {total:.4g}, "
            f"above the limit of {peak:g} {unit}".rstrip()
        )
    total_rate = sum(abs(x.amplitude * x.omega) for x in sig.sines)
    if total_rate > rate * (1 + 1e-12):
        raise ConfigError(
            f"{name}: its peak rate (sum of abs(amplitude * omega)) is {total_rate:.4g}, above the limit of "
            f"{rate:g} {unit + '/s' if unit else '1/s'}"
        )
    return sig


_SIGNAL_FIELDS = (
    "tau_d_right", "tau_d_left", "slip_ratio_right", "slip_ratio_left", "lateral_slip", "lateral_slip_ratio",
)  # fmt: skip


def _text(name: str, value: object) -> str:
    if not isinstance(value, str) or len(value) > NAME_MAX:
        raise ConfigError(f"{name} must be text of at most {NAME_MAX} characters, got {repr(value)[:80]}")
    return value


def profile_from_dict(data: Mapping[str, Any], source: str = "profile") -> DisturbanceProfile:
    """Build a profile from plain data (the shape ``DisturbanceProfile.to_dict`` produces).
    Every number is held to its range (SIGNAL_PEAK and the limits above), with its unit."""
    allowed = set(_SIGNAL_FIELDS) | {"name", "payload_changes", "description"}
    unknown = set(data) - allowed
    if unknown:
        raise ConfigError(f"{source}: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    kwargs: dict[str, Any] = {
        "name": _text(f"{source}: name", data.get("name", Path(source).stem)),
        "description": _text(f"{source}: description", data.get("description", "")),
    }
    for key in _SIGNAL_FIELDS:
        if key in data:
            peak, rate, unit = SIGNAL_PEAK[key]
            kwargs[key] = _signal_from(f"{source}: {key}", data[key], peak, unit, rate)
    changes = []
    for i, ch in enumerate(_items(f"{source}: payload_changes", data.get("payload_changes", ()))):
        try:
            t = _num(f"{source}: payload_changes[{i}].t", ch["t"], 0.0, T_MAX, "s")
            add = _num(
                f"{source}: payload_changes[{i}].add_kg", ch["add_kg"], -PAYLOAD_STEP_MAX_KG, PAYLOAD_STEP_MAX_KG, "kg"
            )
        except (KeyError, TypeError):
            raise ConfigError(f"{source}: payload_changes[{i}] needs t and add_kg") from None
        changes.append(PayloadChange(t, add))
    kwargs["payload_changes"] = tuple(changes)
    return DisturbanceProfile(**kwargs)


def load_profile(spec: str) -> DisturbanceProfile:
    """A built-in profile by name, or one read from a ``.toml`` / ``.json`` file."""
    if spec in BUILTIN_PROFILES:
        return BUILTIN_PROFILES[spec]
    path = Path(spec)
    if path.suffix not in (".toml", ".json"):
        raise ConfigError(
            f"unknown disturbance {spec!r}: use one of {sorted(BUILTIN_PROFILES)} or a .toml/.json profile file"
        )
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"disturbance file {spec}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"disturbance file {spec}: {exc}") from None
    if not isinstance(data, Mapping):
        raise ConfigError(f"disturbance file {spec}: expected a table at the top level")
    return profile_from_dict(data, source=spec)

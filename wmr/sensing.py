"""What the robot's sensors deliver in simulation: camera frames late and noisy, encoder speeds.

Pure functions of their settings and a random generator: :func:`camera_frames` plans every
frame of a run (capture time, arrival time, noise, lost or not) before the run starts, so the
same seed gives the same camera whatever the controller does; :func:`encoder_speeds` turns
wheel angles into the mean speeds the wheel microcontroller reports at its feedback rate.
:class:`PoseSpread` goes the other way: from a real camera's poses to the latency and noise
to simulate it with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from wmr.errors import ConfigError, require_non_negative, require_positive

FEEDBACK_HZ = 100.0  #: the wheel microcontroller's feedback rate (wmr.protocol), Hz
TICKS_PER_REV = 76600  #: encoder counts per wheel revolution (wmr.protocol's default)


@dataclass(frozen=True)
class CameraModel:
    """An overhead camera as the controller sees it (all times in s)."""

    hz: float = 30.0  #: frame rate
    latency_s: float = 0.0  #: capture to arrival
    jitter_s: float = 0.0  #: std of a random extra delay (normal, the total clipped at >= 0)
    noise_m: float = 0.0  #: std of the position noise, m
    noise_rad: float = 0.0  #: std of the heading noise, rad
    dropout: float = 0.0  #: fraction of frames lost, 0..1

    def __post_init__(self) -> None:
        require_positive("camera_hz", self.hz)
        for name, value in (
            ("pose_latency_s", self.latency_s),
            ("pose_jitter_s", self.jitter_s),
            ("pose_noise_m", self.noise_m),
            ("pose_noise_rad", self.noise_rad),
        ):
            require_non_negative(name, value)
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"pose_dropout must be a fraction in [0, 1), got {self.dropout!r}")

    @property
    def perfect(self) -> bool:
        return not (self.latency_s or self.jitter_s or self.noise_m or self.noise_rad or self.dropout)


class Frames:
    """Every frame of a run, in capture order (arrays of equal length)."""

    def __init__(self, capture_step: np.ndarray, arrival_s: np.ndarray, noise: np.ndarray, lost: np.ndarray) -> None:
        self.capture_step = capture_step  #: physics step of the capture
        self.arrival_s = arrival_s  #: arrival time, s
        self.noise = noise  #: (n, 3): x, y (m), theta (rad) added to the true pose
        self.lost = lost  #: True for a frame that never arrives

    def __len__(self) -> int:
        return len(self.capture_step)


def camera_frames(cam: CameraModel, duration_s: float, physics_hz: float, rng: np.random.Generator) -> Frames:
    """The frames captured in [0, duration_s), on the physics grid.

    Draws the noise first (n x 3 normals), then the jitter, then the losses, so a run without
    jitter and dropout sees exactly the noise of a run made before they existed.
    """
    n = math.floor(duration_s * cam.hz + 1e-9)
    steps = np.rint(np.arange(n, dtype=float) * physics_hz / cam.hz).astype(np.int64)  # round(k * physics_hz / hz)
    noise = rng.standard_normal((n, 3)) * np.array([cam.noise_m, cam.noise_m, cam.noise_rad])
    delay = np.full(n, cam.latency_s)
    if cam.jitter_s:
        delay = np.maximum(0.0, delay + cam.jitter_s * rng.standard_normal(n))
    lost = rng.random(n) < cam.dropout if cam.dropout else np.zeros(n, dtype=bool)
    # Arrival on the physics grid too, so a frame and a control step at the same instant agree.
    arrival = np.round((steps / physics_hz + delay) * physics_hz) / physics_hz
    return Frames(steps, arrival, noise, lost)


def encoder_angle(phi: float, ticks_per_rev: int = TICKS_PER_REV) -> float:
    """The wheel angle ``phi`` (rad) as a quadrature encoder counts it (whole ticks)."""
    tick = 2.0 * math.pi / ticks_per_rev
    return math.floor(phi / tick) * tick


def encoder_speeds(phi_prev: tuple[float, float], phi_now: tuple[float, float], dt: float) -> tuple[float, float]:
    """Mean wheel speeds (rad/s) over ``dt`` s from two encoder readings (right, left), as the MCU reports."""
    return (
        (encoder_angle(phi_now[0]) - encoder_angle(phi_prev[0])) / dt,
        (encoder_angle(phi_now[1]) - encoder_angle(phi_prev[1])) / dt,
    )


class CameraSpread(NamedTuple):
    """What a camera's poses say about it over a window: the figures ``wmr tune`` takes."""

    poses: int  #: poses in the window
    rate_hz: float  #: poses per second
    latency_s: float  #: median arrival minus capture time, s
    latency_p95_s: float  #: its 95th percentile, s
    static: bool  #: whether the marker stood still over the window (then the noise is measured)
    noise_m: float  #: std of the position about its mean, m, per axis (NaN unless static)
    noise_rad: float  #: std of the heading about its mean, rad (NaN unless static)


class PoseSpread:
    """The latency and, while the marker stands still, the noise of a camera's poses.

    A marker that stays within ``static_m`` and ``static_rad`` of its mean over the window is
    taken as static, and the spread of its poses about that mean is the camera's noise (the
    tracker's and the image's together): the figure to give ``wmr tune --pose-noise-m``.
    """

    def __init__(self, window_s: float = 5.0, static_m: float = 0.005, static_rad: float = 0.02) -> None:
        self.window_s, self.static_m, self.static_rad = window_s, static_m, static_rad
        self._rows: list[tuple[float, float, float, float, float]] = []  # (capture, arrival, x, y, theta)

    def add(self, t_capture: float, t_arrival: float, x: float, y: float, theta: float) -> None:
        if not all(math.isfinite(v) for v in (t_capture, t_arrival, x, y, theta)):
            return
        self._rows.append((t_capture, t_arrival, x, y, theta))
        cut = t_capture - self.window_s
        if self._rows[0][0] < cut - 1.0:
            self._rows = [r for r in self._rows if r[0] >= cut]

    def spread(self, now: float) -> CameraSpread:
        """The figures over the window that ends at capture time ``now``."""
        lo = now - self.window_s if math.isfinite(self.window_s) else -math.inf
        rows = np.array([r for r in self._rows if r[0] >= lo]).reshape(-1, 5)
        n = rows.shape[0]
        if n < 2:
            return CameraSpread(n, 0.0, math.nan, math.nan, False, math.nan, math.nan)
        lat = rows[:, 1] - rows[:, 0]
        span = rows[-1, 0] - rows[0, 0]
        rate = (n - 1) / span if span > 0 else 0.0
        xy = rows[:, 2:4] - rows[:, 2:4].mean(axis=0)
        th = np.angle(np.exp(1j * (rows[:, 4] - rows[0, 4])))  # about the first: no wrap at +-pi
        th = th - th.mean()
        static = (
            n >= 10
            and (span >= 0.5 * self.window_s or not math.isfinite(self.window_s))
            and float(np.hypot(xy[:, 0], xy[:, 1]).max()) < self.static_m
            and float(np.abs(th).max()) < self.static_rad
        )
        noise_m = float(np.sqrt((xy**2).mean(axis=0).mean())) if static else math.nan
        noise_rad = float(np.sqrt((th**2).mean())) if static else math.nan
        return CameraSpread(
            n, float(rate), float(np.median(lat)), float(np.percentile(lat, 95)), bool(static), noise_m, noise_rad
        )


class ClockMap:
    """A device's clock (a microcontroller's wrapping microsecond counter) on the host's.

    A frame read on the host at ``host_now`` left the device at its time ``t_dev``; the host
    reads it some transmission-and-scheduling delay later, and on a loaded machine that delay
    jitters by tens of milliseconds. Stamped on arrival, 100 Hz wheel samples would carry that
    jitter into the odometry (at 0.3 m/s, 20 ms is 6 mm). The offset host - device is the
    delay plus a constant; its minimum over the last ``window_s`` is the least-delayed frame,
    so ``t_dev`` plus that minimum is the frame's time on the host's clock, off by the smallest
    delay only and free of the jitter. The window follows a slow drift of the two clocks; an
    offset more than ``reset_s`` from the minimum (the device restarted, or the link stalled for
    that long) starts the map over.
    """

    def __init__(self, window_s: float = 10.0, wrap: int = 2**32, tick_s: float = 1e-6, reset_s: float = 1.0) -> None:
        self.window_s, self.wrap, self.tick_s, self.reset_s = window_s, wrap, tick_s, reset_s
        self.reset()

    def reset(self) -> None:
        """Forget the device's clock (a reconnect, a new device)."""
        self._last: int | None = None
        self._dev = 0.0  # unwrapped device time, s
        self._mins: list[tuple[float, float]] = []  # (device time, offset), offsets increasing
        self.resets = 0

    def host_time(self, ticks: int, host_now: float) -> float:
        """The host time at which the device's counter read ``ticks``."""
        if self._last is not None:
            self._dev += ((ticks - self._last) % self.wrap) * self.tick_s
        else:
            self._dev = ticks * self.tick_s
        self._last = ticks
        off = host_now - self._dev
        m = self._mins
        if m and abs(off - m[0][1]) > self.reset_s:
            self._dev, m[:] = ticks * self.tick_s, []
            off = host_now - self._dev
            self.resets += 1
        while m and m[-1][1] >= off:
            m.pop()
        m.append((self._dev, off))
        while m[0][0] < self._dev - self.window_s:
            m.pop(0)
        return self._dev + m[0][1]

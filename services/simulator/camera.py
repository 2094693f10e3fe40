"""The simulator's ceiling camera: what it would report of the robot, and when.

A frame is the true pose of M at the capture instant plus Gaussian noise (``pose_noise_m``,
``pose_noise_rad``), stamped at capture and delivered ``pose_latency_s`` later, at ``pose_hz``
frames a second of simulated time (none with ``pose_hz = 0``: the camera-sim and vision
services make the poses then). No zenoh here: frames go to the ``put`` the service gives.
"""

from __future__ import annotations

import math
import random
import sys
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING

from wmr.conversions import pose_to_msg
from wmr.messages import PoseMsg
from wmr.model import PlantState
from wmr.types import Pose

if TYPE_CHECKING:
    from services.simulator.config import SimulatorConfig

NEVER = sys.maxsize  #: a physics step that never comes (no own poses with pose_hz = 0)


def wrap_angle(a: float) -> float:
    """``a`` in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class CameraModel:
    """Camera frames of the plant: captured at physics steps, released when their latency is over."""

    def __init__(self, cfg: SimulatorConfig, put: Callable[[PoseMsg], None]) -> None:
        self.put = put
        self.physics_hz = cfg.physics_hz
        self.pose_hz = cfg.pose_hz
        self.noise_m = cfg.pose_noise_m
        self.noise_rad = cfg.pose_noise_rad
        self.latency_s = cfg.pose_latency_s
        self.rng = random.Random(cfg.seed)
        self.seq = 0
        self.pending: deque[tuple[float, PoseMsg]] = deque()  #: (monotonic due time, pose) for the latency
        self.frames = 0  #: frames since the last restart
        self.next_step = 0  #: the physics step of the next frame

    def restart(self) -> None:
        """Simulated time starts again at 0: the first frame at step 0."""
        self.frames = 0
        self.next_step = NEVER if self.pose_hz == 0 else 0

    def capture(self, s: PlantState, stamp: float, captured_at: float) -> None:
        """A frame of ``s`` (the state at the frame's capture step); ``stamp`` is its epoch time,
        ``captured_at`` its monotonic time."""
        rng = self.rng
        nx = rng.gauss(0.0, self.noise_m) if self.noise_m else 0.0
        ny = rng.gauss(0.0, self.noise_m) if self.noise_m else 0.0
        nth = rng.gauss(0.0, self.noise_rad) if self.noise_rad else 0.0
        self.seq += 1
        pose = pose_to_msg(
            Pose(s.x + nx, s.y + ny, wrap_angle(s.theta + nth)), stamp=stamp, seq=self.seq, source="sim-camera"
        )
        self.pending.append((captured_at + self.latency_s, pose))
        self.frames += 1
        self.next_step = round(self.frames * self.physics_hz / self.pose_hz)

    def release(self, now: float) -> None:
        """Publish the frames whose latency is over at monotonic time ``now``."""
        while self.pending and self.pending[0][0] <= now:
            self.put(self.pending.popleft()[1])

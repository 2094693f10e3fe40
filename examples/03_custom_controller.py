"""03 · A control law of your own, in one file: write it, register it, run it.

A control law is a class with ``initial_state()``, ``update(state, t, pose, ref, wheels)``
returning ``(state, WheelCommand, ControllerStatus)``, and ``params()`` (see
:class:`wmr.controllers.ControlLaw`); its gains are a frozen dataclass that also takes the
robot's ``r``, ``b`` and ``wheel_speed_limit``. ``register_controller`` gives it a name, and
from then on every run can use it: ``ExperimentConfig(controller="point-ahead")``, campaigns,
``controller_params`` overrides.

The law here steers a point P ``ahead_m`` ahead of the axle (feedback linearisation): P
follows the point ``ahead_m`` ahead of D along the reference's heading, plus ``k`` times the
difference, and (v, w) follow from P's velocity. It knows nothing about slip, so it is left with
the error the disturbance observer of "dob" removes.

    python examples/03_custom_controller.py --duration-s 20 --settle-s 10
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass
from typing import Any

from wmr.config import ExperimentConfig
from wmr.controllers import ControllerStatus, register_controller
from wmr.controllers.base import clamp_wheels, inputs_finite, unicycle_to_wheels
from wmr.controllers.kinematic import reference_unicycle
from wmr.errors import require_positive
from wmr.metrics import compute_metrics
from wmr.model import tracking_error
from wmr.params import DEFAULT_ROBOT
from wmr.sim import simulate
from wmr.types import Pose, RefSample, WheelCommand


@dataclass(frozen=True)
class PointAheadParams:
    k: float = 2.0  #: how fast P closes on its target, 1/s
    ahead_m: float = 0.05  #: distance of P ahead of the axle midpoint M, m
    r: float = DEFAULT_ROBOT.r  #: wheel radius the law assumes, m (the robot's, filled in)
    b: float = DEFAULT_ROBOT.b  #: half track the law assumes, m
    wheel_speed_limit: float = DEFAULT_ROBOT.wheel_speed_limit  #: rad/s

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            require_positive(name, value)


class PointAheadLaw:
    """Feedback linearisation of the point ``ahead_m`` ahead of M; no state between steps."""

    def __init__(self, p: PointAheadParams, name: str = "point-ahead") -> None:
        self.p, self.name = p, name

    def params(self) -> dict[str, Any]:
        return {"name": self.name, **asdict(self.p)}

    def initial_state(self) -> None:
        return None

    def update(
        self, state: None, t: float, pose: Pose, ref: RefSample, wheels: WheelCommand | None = None
    ) -> tuple[None, WheelCommand, ControllerStatus]:
        p = self.p
        if not inputs_finite(t, pose, ref):
            return state, WheelCommand(0.0, 0.0), ControllerStatus(0.0, 0.0, 0.0, 0.0, 0.0, True, "invalid-input")
        heading, _, yaw_rate = reference_unicycle(ref)
        ch, sh = math.cos(heading), math.sin(heading)
        # P's target: l ahead of D along the reference's heading, and that point's velocity.
        tx, ty = ref.x + p.ahead_m * ch, ref.y + p.ahead_m * sh
        tvx, tvy = ref.vx - p.ahead_m * yaw_rate * sh, ref.vy + p.ahead_m * yaw_rate * ch
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        px, py = pose.x + p.ahead_m * c, pose.y + p.ahead_m * s
        ux, uy = tvx + p.k * (tx - px), tvy + p.k * (ty - py)
        speed, yaw = c * ux + s * uy, (-s * ux + c * uy) / p.ahead_m
        right, left, saturated = clamp_wheels(*unicycle_to_wheels(speed, yaw, p.r, p.b), p.wheel_speed_limit)
        e1, e2, _, _ = tracking_error(pose, ref)
        return state, WheelCommand(right, left), ControllerStatus(e1, e2, e1, 0.0, 0.0, saturated, "track")


register_controller(
    "point-ahead", PointAheadParams, PointAheadLaw, "feedback linearisation of a point ahead (example 03)"
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=120.0, help="length of each run, s")
    ap.add_argument("--settle-s", type=float, default=60.0, help="steady-state metrics from this time on, s")
    a = ap.parse_args()
    # (controller, gain overrides, disturbance): the new law without and with the disturbance,
    # with a stiffer gain, and the observer-based "dob" for comparison.
    runs = (
        ("point-ahead", {}, "none"),
        ("point-ahead", {}, "realistic"),
        ("point-ahead", {"k": 4.0}, "realistic"),
        ("dob", {}, "realistic"),
    )
    for controller, gains, disturbance in runs:
        cfg = ExperimentConfig(
            trajectory="circle",
            controller=controller,
            controller_params=gains,
            disturbance=disturbance,
            duration=a.duration_s,
            settle_s=a.settle_s,
        )
        run = simulate(cfg)  # the time series only; run_experiment (example 01) also writes the files
        m = compute_metrics(run, cfg.settle_s, cfg.robot.wheel_speed_limit)
        label = " ".join([controller, *(f"{k}={v:g}" for k, v in gains.items())])
        print(f"{label:16s} {disturbance:9s} steady RMS error {1e3 * m['steady_rms_error_m']:.3f} mm")


if __name__ == "__main__":
    main()

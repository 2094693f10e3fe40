"""04 · A disturbance of your own: build a profile, register it, and see what the observer does.

A :class:`wmr.disturbances.DisturbanceProfile` holds signals of time (each offset + sines +
steps): load torques on the wheel shafts (N m), longitudinal slip ratios, lateral slip (m/s, or
as a fraction of the forward speed), and payload changes. ``register_profile`` gives it a name
that every run takes (``ExperimentConfig(disturbance="ice-patch")``); a .toml file does the same
without code (``examples/disturbance.toml``, ``--disturbance FILE``).

The profile here is an icy patch: from ``--patch-s`` on, for 4 s, the robot slides sideways at
2 cm/s and its wheels slip 15 % (the right one more), and it picks up 2 kg on the way out. The
run prints the tracking error before and on the patch, and at the end, with and without the observer.

    python examples/04_custom_disturbance.py --duration-s 30 --patch-s 15
"""

from __future__ import annotations

import argparse

import numpy as np

from wmr.config import ExperimentConfig
from wmr.disturbances import DisturbanceProfile, PayloadChange, Signal, Step, register_profile
from wmr.sim import simulate


def ice_patch(t_on: float, length_s: float = 4.0) -> DisturbanceProfile:
    """Slip that starts at ``t_on`` and ends ``length_s`` later (a step up, then one down)."""

    def patch(value: float) -> Signal:
        return Signal(steps=(Step(t_on, value), Step(t_on + length_s, -value)))

    return DisturbanceProfile(
        name="ice-patch",
        description=f"lateral slip 2 cm/s and wheel slip from t = {t_on:g} s for {length_s:g} s, then 2 kg more",
        lateral_slip=patch(0.02),
        slip_ratio_right=patch(-0.15),
        slip_ratio_left=patch(-0.10),
        payload_changes=(PayloadChange(t_on + length_s, 2.0),),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0, help="length of each run, s")
    ap.add_argument("--patch-s", type=float, default=30.0, help="when the robot reaches the ice, s")
    a = ap.parse_args()
    length = 4.0
    register_profile(ice_patch(a.patch_s, length))
    for controller in ("dob", "nodob"):
        cfg = ExperimentConfig(controller=controller, disturbance="ice-patch", duration=a.duration_s, settle_s=0.0)
        run = simulate(cfg)
        t, err = run.col("t"), 1e3 * run.col("e_norm")  # the true tracking error |r_D - r_M|, mm
        before = float(np.max(err[(t >= a.patch_s - length) & (t < a.patch_s)]))
        on_ice = float(np.max(err[(t >= a.patch_s) & (t < a.patch_s + length)]))
        print(
            f"{controller:6s} max error before the ice {before:.2f} mm, on the ice {on_ice:.2f} mm, "
            f"at the end {err[-1]:.2f} mm"
        )


if __name__ == "__main__":
    main()

"""01 · An offline run: simulate the robot faster than real time and read its metrics.

The controller with the disturbance observer ("dob") and the same law without it ("nodob")
track a circle under the "realistic" disturbance (load torques, wheel slip, lateral slip).
Each run writes a complete folder (config.json, metrics.json, timeseries.csv, report.png),
as ``wmr experiment`` does.

    python examples/01_offline_run.py                   # 120 s each, steady state from 60 s
    python examples/01_offline_run.py --duration-s 20 --settle-s 10 --out /tmp/ex01
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from wmr.config import ExperimentConfig
from wmr.experiment import run_experiment


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=120.0, help="length of each run, s")
    ap.add_argument("--settle-s", type=float, default=60.0, help="steady-state metrics from this time on, s")
    ap.add_argument("--out", type=Path, help="folder for the runs (default: a new temporary folder)")
    ap.add_argument("--no-report", action="store_true", help="skip report.png (faster)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="wmr-example-01-"))

    for controller in ("dob", "nodob"):
        cfg = ExperimentConfig(
            trajectory="circle",
            controller=controller,
            disturbance="realistic",
            duration=a.duration_s,
            settle_s=a.settle_s,
        )
        # run_experiment simulates, computes the metrics and writes the folder (all or nothing).
        metrics = run_experiment(cfg, out / controller, force=True, report=not a.no_report)
        print(
            f"{controller:6s} steady RMS error {1e3 * metrics['steady_rms_error_m']:.3f} mm, "
            f"steady max error {1e3 * metrics['steady_max_error_m']:.3f} mm, "
            f"max wheel command {metrics['max_wheel_cmd_rad_s']:.2f} rad/s"
        )
    print(f"wrote {out}/dob and {out}/nodob")


if __name__ == "__main__":
    main()

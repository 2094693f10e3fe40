"""The 1,350-run robustness sweep (``experiments/sweep.toml``) on this machine (``make bench``).

Target (issue 15): under 5 minutes on a 2-core machine. Runs

    wmr campaign run experiments/sweep.toml --jobs 2 --no-report --no-timeseries

into a temporary folder, and measures in the same run what the same campaign costs on the
reference path one run at a time: a sample of its runs (spread over the laws, trajectories,
latencies and noise levels) simulated with ``engine = "reference"`` and written as the campaign
writes them, scaled to 1,350 runs. Reports both, their ratio, and the summary's run count.

Writes ``bench/results/sweep.json`` (not committed) and prints a line per figure.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SWEEP = ROOT / "experiments" / "sweep.toml"
TARGET_S = 300.0
SAMPLE = 8  #: reference runs measured (about 10 s each)


def reference_per_run(tmp: Path) -> list[float]:
    """Wall seconds of SAMPLE of the sweep's runs on the reference path, written without report or time series."""
    from wmr.campaign import load_campaign
    from wmr.experiment import run_experiment

    runs = load_campaign(SWEEP).runs
    picked = runs[:: len(runs) // SAMPLE][:SAMPLE]
    walls = []
    for i, p in enumerate(picked):
        t0 = time.perf_counter()
        run_experiment(replace(p.config, engine="reference"), tmp / f"ref{i}", report=False, timeseries=False)
        walls.append(time.perf_counter() - t0)
    return walls


def main() -> int:
    wmr = Path(sys.executable).with_name("wmr")
    with tempfile.TemporaryDirectory(prefix="wmr-bench-sweep-") as tmp_name:
        tmp = Path(tmp_name)
        cmd = [str(wmr), "campaign", "run", str(SWEEP), "--out", str(tmp / "sweep"), "--jobs", "2"]
        cmd += ["--no-report", "--no-timeseries", "-q"]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        sweep_s = time.perf_counter() - t0
        if done.returncode != 0:
            print(done.stderr[-3000:], file=sys.stderr)
            return 1
        summary = json.loads((tmp / "sweep" / "summary.json").read_text())
        n = len(summary["runs"])
        ref = reference_per_run(tmp)
    ref_total = statistics.median(ref) * n
    result = {
        "runs": n,
        "sweep_jobs2_s": sweep_s,
        "target_s": TARGET_S,
        "reference_one_by_one_per_run_s_median": statistics.median(ref),
        "reference_sampled": len(ref),
        "reference_one_by_one_total_s_estimate": ref_total,
        "speedup": ref_total / sweep_s,
        "load_average": os.getloadavg()[0],
    }
    out = Path(__file__).parent / "results" / "sweep.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print("robustness sweep (experiments/sweep.toml)")
    print(
        f"  {n} runs of 120 s, --jobs 2, fast path: {sweep_s / 60:.1f} min (target < {TARGET_S / 60:.0f} min)"
        f"{'' if sweep_s < TARGET_S else '  ** over the target **'}"
    )
    print(
        f"  reference path one at a time: {statistics.median(ref):.1f} s a run (median of {len(ref)}), "
        f"{ref_total / 60:.0f} min for the sweep: {result['speedup']:.0f}x"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

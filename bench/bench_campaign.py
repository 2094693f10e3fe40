"""The paper campaign (``experiments/paper.toml``, 68 offline runs) one run at a time and in
parallel (``make bench``): ``wmr campaign run --jobs 1`` against ``--jobs 2``, each a fresh
campaign folder, the wall time of each command (start-up and the summaries included), their
ratio, and whether the two ``summary.json`` are the same but for each run's wall time and
real-time factor (the issue's target: ``--jobs 2`` at least 1.7 times as fast, on 2 free cores).

Each command is also split in three from its files' times: start-up (until ``campaign.json``),
the runs (until the last run's ``metrics.json``) and the final summaries (``comparison.png``,
``robustness.png``, ``summary.md``, drawn by the one process whatever ``--jobs`` says).

``python bench/bench_campaign.py [--repeat N] [--jobs 2] [--campaign FILE]`` writes
bench/results/campaign.json; with ``--repeat`` the medians are reported.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def wall_free(text: str) -> str:
    """summary.json without the figures that measure the wall clock."""
    return re.sub(r'"(wall_time_s|real_time_factor)": [^,\n]+', r'"\1": "-"', text)


def campaign(file: Path, out: Path, jobs: int) -> dict[str, float]:
    """Seconds for ``wmr campaign run FILE --out OUT --jobs N`` (a fresh folder), and its phases."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "cli", "campaign", "run", str(file), "--out", str(out), "--jobs", str(jobs), "-q"]
    t0, wall0 = time.time(), time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - wall0
    if proc.returncode not in (0, 1):  # 1: a run diverged (paper-literal's slip), still a finished campaign
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr}")
    runs_from = (out / "campaign.json").stat().st_mtime
    runs_to = max(m.stat().st_mtime for m in out.glob("*/metrics.json"))
    return {"total": wall, "start": runs_from - t0, "runs": runs_to - runs_from, "summaries": t0 + wall - runs_to}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--campaign", type=Path, default=REPO / "experiments" / "paper.toml")
    p.add_argument("--jobs", type=int, default=2, help="the parallel run's --jobs (default 2)")
    p.add_argument("--repeat", type=int, default=1, help="runs of each (medians reported)")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "campaign.json")
    a = p.parse_args()
    cores = len(os.sched_getaffinity(0))
    times: dict[int, list[dict[str, float]]] = {1: [], a.jobs: []}
    same = True
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        for i in range(a.repeat):
            for jobs in (1, a.jobs):  # alternated, so a change in the machine's load hits both
                t = campaign(a.campaign, Path(tmp) / f"jobs{jobs}", jobs)
                times[jobs].append(t)
                print(
                    f"round {i + 1}/{a.repeat}: --jobs {jobs}: {t['total']:.1f} s (start-up {t['start']:.1f} s, "
                    f"runs {t['runs']:.1f} s, final summaries {t['summaries']:.1f} s)",
                    flush=True,
                )
            summaries = [wall_free((Path(tmp) / f"jobs{j}" / "summary.json").read_text()) for j in (1, a.jobs)]
            same = same and summaries[0] == summaries[1]

    def median(jobs: int, phase: str) -> float:
        return statistics.median(t[phase] for t in times[jobs])

    serial, parallel = median(1, "total"), median(a.jobs, "total")
    ratio = serial / parallel
    runs_ratio = median(1, "runs") / median(a.jobs, "runs")
    res = {
        "campaign": str(a.campaign.relative_to(REPO) if a.campaign.is_relative_to(REPO) else a.campaign),
        "cores_available": cores,
        "load_average_1min_at_end": os.getloadavg()[0],
        "repeat": a.repeat,
        "jobs1_s": times[1],
        f"jobs{a.jobs}_s": times[a.jobs],
        "jobs1_median_s": serial,
        f"jobs{a.jobs}_median_s": parallel,
        "speedup": ratio,
        "speedup_of_the_runs": runs_ratio,
        "target_speedup": 1.7,
        "summary_identical_but_wall_clock": same,
    }
    print(
        f"{res['campaign']}: --jobs 1 {serial:.1f} s, --jobs {a.jobs} {parallel:.1f} s: {ratio:.2f}x faster "
        f"(target 1.7x; the runs alone {runs_ratio:.2f}x; {cores} cores, load {res['load_average_1min_at_end']:.1f}); "
        "summary.json " + ("identical but for wall times" if same else "DIFFERS")
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {a.out}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""Running a campaign: one folder per planned run, resuming what already finished, with a lock.

The summaries written after every run come from :mod:`wmr.campaign.summary`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import itertools
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path, PurePosixPath
from typing import Any

from wmr.campaign.plan import Campaign, PlannedRun
from wmr.campaign.summary import write_atomic, write_summary
from wmr.config import ExperimentConfig, Resolved, resolve
from wmr.errors import ConfigError
from wmr.executor import Executor, JobError, SerialExecutor
from wmr.experiment import json_ready, run_experiment, staged_dir

MANIFEST = "campaign.json"
#: Runs one planned run into the given (new or replaceable) folder and returns its metrics.
Runner = Callable[[PlannedRun, Path, bool], dict[str, Any]]
#: Settings a live run cannot apply (the camera sets the rate, the simulator its own noise).
LIVE_FIXED = ("control_hz", "physics_hz", "pose_noise_m", "pose_noise_rad", "pose_latency_s")


def offline_runner(p: PlannedRun, folder: Path, report: bool, timeseries: bool = True) -> dict[str, Any]:
    """The default runner: simulate faster than real time (:func:`wmr.experiment.run_experiment`)."""
    return run_experiment(p.config, folder, force=True, report=report, timeseries=timeseries)


#: What a worker sends back for one run: its metrics and its folder's files, {relative path: bytes}.
RunFiles = tuple[dict[str, Any], dict[str, bytes]]


def run_to_files(job: tuple[Resolved, bool, bool]) -> RunFiles:
    """One offline run in a worker process, here or on a cluster: ``(metrics, files)``.

    ``job`` is the resolved configuration, whether to draw report.png and whether to write
    timeseries.csv. The run goes into a
    temporary folder (on a cluster the worker's disk is not the campaign's), whose files are read
    back and the folder deleted; :func:`place_run` writes them where the campaign is.
    """
    import tempfile

    rs, report, timeseries = job
    with tempfile.TemporaryDirectory(prefix="wmr-run-") as tmp:
        folder = Path(tmp) / "run"
        metrics = run_experiment(rs, folder, force=True, report=report, timeseries=timeseries)
        files = {f.relative_to(folder).as_posix(): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}
    return metrics, files


def place_run(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write a run's files (from :func:`run_to_files`) as ``folder``, complete or not at all."""
    with staged_dir(folder, force=True) as tmp:
        for name, data in files.items():
            rel = PurePosixPath(name)
            if rel.is_absolute() or not rel.parts or ".." in rel.parts:
                raise ConfigError(f"{folder}: a worker sent a file named {name!r}, outside its run folder")
            path = tmp.joinpath(*rel.parts)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)


def planned_config(p: PlannedRun) -> dict[str, Any]:
    """The resolved configuration a finished run's ``config.json`` holds, normalised as JSON."""
    return json.loads(json.dumps(json_ready(resolve(p.config).to_dict())))


def finished_metrics(p: PlannedRun, folder: Path) -> dict[str, Any] | None:
    """The metrics of a complete, uninterrupted run of exactly ``p`` in ``folder``, else None."""
    try:
        config = json.loads((folder / "config.json").read_text())
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(config, dict) or not isinstance(metrics, dict) or metrics.get("interrupted"):
        return None
    config.pop("live", None)
    return metrics if config == planned_config(p) else None


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` so two campaign processes never write into the same folder."""
    with open(out / ".lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise ConfigError(f"--out {out}: another `wmr campaign run` is writing to this folder") from None
            raise
        yield


def check_campaign_dir(out: Path, campaign: Campaign, mode: str, force: bool) -> None:
    """Raise ConfigError unless ``out`` can take this campaign: new, empty, or this mode's campaign.

    A folder that holds anything else is refused even with ``force``: a campaign never
    deletes what it did not write. Live campaigns must not vary what a live run cannot apply.
    """
    if mode == "live":
        for key in LIVE_FIXED:
            values = sorted({getattr(p.config, key) for p in campaign.runs})
            if len(values) > 1:
                raise ConfigError(
                    f"{campaign.source}: {key} varies across runs ({', '.join(f'{v:g}' for v in values)}), but a live "
                    "run goes at the camera's rate with the simulator's own settings; run this campaign offline"
                )
    for parent in [out, *out.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out {out}: {parent} exists and is not a folder")
            break
    if not out.is_dir():
        return
    manifest = out / MANIFEST
    if not manifest.exists():
        if any(p.name != ".lock" for p in out.iterdir()):
            raise ConfigError(
                f"--out {out}: folder exists, is not empty and holds no campaign ({MANIFEST}); use another "
                "folder (a campaign never deletes what it did not write, even with --force)"
            )
        return
    try:
        previous = json.loads(manifest.read_text())
        previous_mode = previous["mode"]
    except (OSError, ValueError, KeyError, TypeError):
        if force:
            return
        raise ConfigError(f"--out {out}: {MANIFEST} is unreadable; use another folder or --force") from None
    if previous_mode != mode:
        raise ConfigError(f"--out {out}: holds a {previous_mode} campaign, this one is {mode}; use another folder")


def _set_aside(folder: Path, name: str | None = None) -> Path:
    """Rename a recorded run's folder to ``NAME.previous-N``: a recording is never overwritten."""
    for n in itertools.count(1):
        target = folder.with_name(f"{name or folder.name}.previous-{n}")
        if not target.exists():
            folder.rename(target)
            return target
    raise AssertionError("unreachable")


def run_campaign(
    campaign: Campaign,
    out: Path,
    *,
    force: bool = False,
    progress: bool = True,
    report: bool = True,
    on_run: Callable[[PlannedRun, dict[str, Any]], None] | None = None,
    runner: Runner = offline_runner,
    mode: str = "offline",
    log: Callable[[str], None] | None = None,
    executor: Executor | None = None,
    timeseries: bool = True,
) -> list[dict[str, Any]]:
    """Run every planned run into ``out/<name>/``; write ``summary.json``, ``summary.md``, ``comparison.png``.

    A campaign that varies the camera's latency or noise also gets ``robustness.png``.

    Resumes a campaign folder of the same ``mode``: runs already finished with the same resolved
    configuration are skipped (``force`` redoes them). On Ctrl-C the finished runs stay, the
    summary of what finished is written (marked interrupted) and KeyboardInterrupt is re-raised.
    Raises ConfigError before running anything if ``out`` cannot be used.

    With an ``executor`` of several workers (:func:`wmr.executor.open_executor`: local processes
    or a Dask cluster) the runs go in parallel, offline only: each worker sends its run's files
    back (:func:`run_to_files`) and this process writes them into ``out/<name>/`` and the
    summaries (rows in the plan's order, whatever order the runs finish in). ``on_run`` is called
    as each run finishes. On Ctrl-C the runs not finished are cancelled and leave nothing.

    ``timeseries=False``: offline runs leave out timeseries.csv (a finished run without one is
    redone when a later campaign wants it). The summaries are rewritten at most once a second
    while runs finish, and at the end whatever happens.
    """
    log = log or (lambda text: print(text, file=sys.stderr))
    parallel = executor is not None and not isinstance(executor, SerialExecutor)
    if parallel and (mode != "offline" or runner is not offline_runner):
        raise ValueError("parallel campaigns are offline only (a live run goes through the one stack)")
    check_campaign_dir(out, campaign, mode, force)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    with _locked(out):
        log(f"{len(campaign.runs)} {mode} runs from {campaign.source} -> {out}/")
        _clear_leftovers(out, log)
        _note_changes(out, campaign, log)
        write_atomic(
            out / MANIFEST,
            json.dumps(
                {
                    "campaign": campaign.source,
                    "mode": mode,
                    "description": campaign.description,
                    "repetitions": campaign.repetitions,
                    "runs": [p.name for p in campaign.runs],
                },
                indent=2,
            )
            + "\n",
        )
        _warn_about_plan(campaign, mode, log)
        done: dict[str, dict[str, Any]] = {}
        changed = 0
        if not force:
            for p in campaign.runs:
                folder = out / p.name
                # An offline run without its report.png (an earlier --no-report) is cheap to redo.
                metrics = finished_metrics(p, folder)
                complete = mode == "live" or (
                    (not report or (folder / "report.png").exists())
                    and (not timeseries or (folder / "timeseries.csv").exists())
                )
                if metrics is not None and complete:
                    done[p.name] = _row(p, metrics)
                elif (folder / "config.json").exists():
                    changed += 1
        if done:
            log(f"resuming: {len(done)} of {len(campaign.runs)} runs already finished in {out}/ (--force redoes them)")
        if changed:
            log(
                f"{changed} earlier runs were planned differently (or lack report.png or timeseries.csv); "
                "running them again"
            )
        bar = _progress_bar(len(campaign.runs), progress)
        bar.update(len(done))
        interrupted = False
        summaries = _Summaries(out, campaign, done)
        try:
            if parallel:
                assert executor is not None
                _run_parallel(campaign, out, executor, report, timeseries, done, bar, on_run, log, summaries)
            for p in campaign.runs:
                if p.name in done:
                    continue
                folder = out / p.name
                if (folder / "run.mcap").exists():  # a live run to redo (interrupted, or planned differently)
                    log(f"{p.name}: the earlier recording is kept as {_set_aside(folder).name}/")
                bar.set_postfix_str(p.name)
                try:
                    if runner is offline_runner:
                        metrics = offline_runner(p, folder, report, timeseries)
                    else:
                        metrics = runner(p, folder, report)
                except ConfigError:
                    raise
                except Exception as exc:
                    exc.add_note(f"(in campaign run {p.name})")
                    raise
                if metrics.get("interrupted"):  # a live run stopped by Ctrl-C: kept, not finished
                    raise KeyboardInterrupt
                done[p.name] = _row(p, metrics)
                summaries.now_and_then()
                if on_run:
                    on_run(p, metrics)
                bar.update(1)
        except KeyboardInterrupt:
            interrupted = True
            raise
        finally:
            bar.close()
            write_summary(out, campaign, _in_order(campaign, done), interrupted, plot=report)
    return _in_order(campaign, done)


class _Summaries:
    """The summaries of the runs finished so far, rewritten at most once a second while runs finish
    (a summary of a thousand rows costs tens of milliseconds; rewriting it after every run of a
    large sweep would cost more than the runs)."""

    EVERY_S = 1.0

    def __init__(self, out: Path, campaign: Campaign, done: dict[str, dict[str, Any]]) -> None:
        self.out, self.campaign, self.done = out, campaign, done
        self.last = -math.inf

    def now_and_then(self) -> None:
        if time.monotonic() - self.last >= self.EVERY_S:
            write_summary(self.out, self.campaign, _in_order(self.campaign, self.done), plot=False)
            self.last = time.monotonic()


def _run_parallel(
    campaign: Campaign,
    out: Path,
    executor: Executor,
    report: bool,
    timeseries: bool,
    done: dict[str, dict[str, Any]],
    bar: Any,
    on_run: Callable[[PlannedRun, dict[str, Any]], None] | None,
    log: Callable[[str], None],
    summaries: _Summaries,
) -> None:
    """The runs not in ``done`` through ``executor``, each written here as it finishes."""
    todo = {p.name: p for p in campaign.runs if p.name not in done}
    if not todo:
        return
    log(f"{len(todo)} runs on {executor.where}")
    jobs = ((p.name, (resolve(p.config), report, timeseries)) for p in todo.values())
    with contextlib.closing(executor.imap_unordered(run_to_files, jobs)) as results:  # closing cancels the rest
        try:
            for name, (metrics, files) in results:
                p = todo[str(name)]
                place_run(out / p.name, files)
                done[p.name] = _row(p, metrics)
                summaries.now_and_then()
                if on_run:
                    on_run(p, metrics)
                bar.set_postfix_str(p.name)
                bar.update(1)
        except JobError as err:
            err.reraise(f"campaign run {err.key}")


def _clear_leftovers(out: Path, log: Callable[[str], None]) -> None:
    """Clear what a killed process (SIGKILL, power loss) left; a half-recorded live run is kept."""
    for stale in out.glob(".*.tmp-*"):
        stale.unlink(missing_ok=True)
    for stale in out.glob(".*.partial-*"):
        if (stale / "run.mcap").exists():
            name = stale.name[1:].split(".partial-")[0]
            kept = _set_aside(stale, name)
            log(f"{name}: a run cut short by a crash is kept as {kept.name}/ (its recording, no results)")
        else:
            shutil.rmtree(stale, ignore_errors=True)


def _note_changes(out: Path, campaign: Campaign, log: Callable[[str], None]) -> None:
    """Say when the folder held another campaign file's runs, or runs no longer planned."""
    try:
        previous = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return
    if isinstance(previous, dict) and previous.get("campaign") not in (None, campaign.source):
        log(f"note: {out}/ held the runs of {previous['campaign']}; it now holds {campaign.source}'s")
    planned = {p.name for p in campaign.runs}
    others = sorted(
        d.name
        for d in out.iterdir()
        if d.is_dir() and not d.name.startswith(".") and ".previous-" not in d.name and d.name not in planned
    )
    if others:
        shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
        log(f"note: {len(others)} folders in {out}/ are not in this campaign and not in its summary: {shown}")


def _warn_about_plan(campaign: Campaign, mode: str, log: Callable[[str], None]) -> None:
    empty = [p.name for p in campaign.runs if p.config.settle_s >= p.config.duration]
    if empty:
        log(
            f"warning: {len(empty)} runs settle at or after their end (settle_s >= duration), so their "
            f"steady-state figures are empty: {', '.join(empty[:3])}{', ...' if len(empty) > 3 else ''}"
        )
    noisy = any(p.config.pose_noise_m or p.config.pose_noise_rad for p in campaign.runs)
    if campaign.repetitions > 1 and mode == "offline" and not noisy:
        log("note: offline runs without pose noise are deterministic: every repetition gives the same figures")


def _in_order(campaign: Campaign, done: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    return [done[p.name] for p in campaign.runs if p.name in done]


def _row(p: PlannedRun, metrics: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"name": p.name, "cell": p.cell_name, **_config_summary(p.config)}
    row.update({k: v for k, v in metrics.items() if k != "per_loop"})
    if isinstance(metrics.get("pose_rate_hz"), (int, float)):  # a live run goes at the camera's rate
        row["control_hz"] = round(float(metrics["pose_rate_hz"]), 1)
    loops = metrics.get("per_loop") or []
    if len(loops) >= 2:
        row["loop_rms_error_m"] = [lp.get("rms_error_m") for lp in loops]
    return row


def _progress_bar(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    # A bar redrawn into a file or pipe is one endless line: bars only on a terminal.
    return tqdm(
        total=total, unit="run", disable=not enabled or not sys.stderr.isatty(), file=sys.stderr, dynamic_ncols=True
    )


def _config_summary(cfg: ExperimentConfig) -> dict[str, Any]:
    return {
        "trajectory": cfg.trajectory,
        "controller": cfg.controller,
        "controller_params": dict(cfg.controller_params),
        "trajectory_params": dict(cfg.trajectory_params),
        "disturbance": cfg.disturbance,
        "load_kg": cfg.load_kg,
        "control_hz": cfg.control_hz,
        "duration": cfg.duration,
        "seed": cfg.seed,
        "pose_latency_s": cfg.pose_latency_s,
        "pose_noise_m": cfg.pose_noise_m,
        "pose_noise_rad": cfg.pose_noise_rad,
        "camera_hz": cfg.camera_hz,
        "pose_jitter_s": cfg.pose_jitter_s,
        "pose_dropout": cfg.pose_dropout,
        "estimator": cfg.estimator,
        "estimator_used": cfg.estimator_used,
    }

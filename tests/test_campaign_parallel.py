"""Campaigns and tuning in parallel: ``--jobs N`` (local worker processes) and ``--cluster ADDRESS``
(a real Dask scheduler and workers on 127.0.0.1): the same results as one run at a time, resume,
the lock, Ctrl-C, a worker killed mid-campaign, a bad address."""

from __future__ import annotations

import fcntl
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    RUN_FILES,
    WmrRunner,
    assert_config_error,
    free_port,
    leftovers,
    read_json,
    wait_until,
    wmr_command,
)

from wmr.campaign import load_campaign, run_campaign
from wmr.errors import ConfigError
from wmr.executor import Executor, JobError, LocalExecutor, Results, SerialExecutor, open_executor

#: The fields of metrics.json (and of summary.json's rows) that measure the wall clock.
WALL = ("wall_time_s", "real_time_factor")

#: 8 short runs: two trajectories, two laws, two noisy repetitions (cells with a spread).
SMALL = """\
repetitions = 2
[defaults]
duration = 3.0
settle_s = 1.0
pose_noise_m = 0.002
seed = 4
[matrix]
trajectory = ["circle", "eight"]
controller = ["dob", "kanayama"]
"""

#: 8 runs long enough (each draws its report.png) to stop or kill something half-way.
EIGHT = """\
[defaults]
duration = 20.0
settle_s = 10.0
[matrix]
trajectory = ["circle", "eight"]
controller = ["dob", "nodob", "kanayama", "pure-pursuit"]
"""


def wall_free(text: str) -> str:
    """summary.json's text with the wall-clock figures blanked (everything else byte for byte)."""
    return re.sub(r'"(wall_time_s|real_time_factor)": [^,\n]+', r'"\1": "-"', text)


def run_folders(out: Path) -> dict[str, dict[str, bytes]]:
    """Every run folder's files as bytes, metrics.json without its wall-clock figures."""
    runs: dict[str, dict[str, bytes]] = {}
    for folder in sorted(p for p in out.iterdir() if p.is_dir()):
        files = {f.name: f.read_bytes() for f in folder.iterdir()}
        files["metrics.json"] = wall_free(files["metrics.json"].decode()).encode()
        runs[folder.name] = files
    return runs


def finished(out: Path) -> set[str]:
    return {p.parent.name for p in out.glob("*/metrics.json")}


def env_with_tmp(tmp: Path) -> dict[str, str]:
    """This environment with TMPDIR set to ``tmp`` (where a worker's run goes before it is sent back)."""
    tmp.mkdir(parents=True, exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmp), "PYTHONUNBUFFERED": "1"}


def popen_campaign(*args: str, cwd: Path, env: dict[str, str]) -> subprocess.Popen[str]:
    def default_sigint() -> None:  # a child of a backgrounded test run inherits an ignored SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    return subprocess.Popen(
        wmr_command("campaign", "run", *args),
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,
    )


@pytest.fixture(scope="module")
def serial_small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """SMALL run one at a time (``--jobs 1``, today's path): the reference."""
    base = tmp_path_factory.mktemp("serial")
    (base / "c.toml").write_text(SMALL)
    proc = subprocess.run(
        wmr_command("campaign", "run", "c.toml", "--out", "out", "--jobs", "1", "-q"),
        cwd=base,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "worker processes" not in proc.stderr
    return base / "out"


# --- --jobs 2 gives what --jobs 1 gives ---------------------------------------------------------


@pytest.mark.slow
def test_two_jobs_write_the_same_runs_and_summary_as_one(serial_small: Path, wmr: WmrRunner, tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    proc = wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "2", "-q", timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "8 runs on 2 local worker processes" in proc.stderr
    out = tmp_path / "out"

    # summary.json byte for byte but for each run's wall time and real-time factor; rows in the
    # plan's order (not the order the runs finished in).
    assert wall_free((out / "summary.json").read_text()) == wall_free((serial_small / "summary.json").read_text())
    summary = read_json(out / "summary.json")
    assert [r["name"] for r in summary["runs"]] == [p.name for p in load_campaign(tmp_path / "c.toml").runs]
    assert all(r["wall_time_s"] > 0 for r in summary["runs"])  # the wall-clock fields are there, just not equal
    # Each run's folder: the same files, the same bytes (metrics.json without its wall time).
    runs = run_folders(out)
    assert runs == run_folders(serial_small)
    assert all(set(files) == RUN_FILES for files in runs.values())
    assert leftovers(out) == []
    for name in ("comparison.png", "summary.md", "campaign.json"):
        assert (out / name).exists()


@pytest.mark.slow
def test_no_timeseries_keeps_the_metrics_and_a_later_campaign_that_wants_them_redoes_the_runs(
    serial_small: Path, wmr: WmrRunner, tmp_path: Path
) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    proc = wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "2", "--no-timeseries", "-q", timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "out"
    runs = run_folders(out)
    assert all(set(files) == RUN_FILES - {"timeseries.csv"} for files in runs.values())
    # the same metrics as the runs that wrote everything, and the same summary
    for name, files in runs.items():
        assert files["metrics.json"] == run_folders(serial_small)[name]["metrics.json"]
    assert wall_free((out / "summary.json").read_text()) == wall_free((serial_small / "summary.json").read_text())
    # Resumed without the flag, every run lacks its time series: each is run again.
    again = wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "1", "-q", timeout=300)
    assert again.returncode == 0, again.stderr
    assert "8 earlier runs were planned differently (or lack report.png or timeseries.csv)" in again.stderr
    assert run_folders(out) == run_folders(serial_small)


def test_jobs_must_be_at_least_one(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    assert_config_error(wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "0"), "--jobs", "at least 1")
    assert not (tmp_path / "out").exists()


def test_a_live_campaign_stays_one_run_at_a_time(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    port = free_port()  # nothing listens: the live runner fails to connect, after the note
    proc = wmr(
        "campaign", "run", "c.toml", "--out", "out", "--live", "--jobs", "4", "--connect", f"tcp/127.0.0.1:{port}"
    )
    assert proc.returncode == 2, proc.stderr
    assert "a live campaign goes one run at a time through the stack; ignoring --jobs 4" in proc.stderr
    assert "Traceback" not in proc.stderr


# --- resume and the lock with --jobs 2 ----------------------------------------------------------


@pytest.mark.slow
def test_an_interrupted_parallel_campaign_resumes_and_holds_the_lock(
    serial_small: Path, tmp_path: Path, wmr: WmrRunner
) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    campaign = load_campaign(tmp_path / "c.toml")
    out = tmp_path / "out"
    seen: list[str] = []
    second: list[subprocess.CompletedProcess[str]] = []

    def on_run(run: Any, metrics: dict[str, Any]) -> None:
        seen.append(run.name)
        if len(seen) == 1:  # the campaign is going: a second process must be refused the folder
            second.append(wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "2", "-q"))
        if len(seen) == 3:
            raise KeyboardInterrupt

    with LocalExecutor(2) as executor, pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out, progress=False, on_run=on_run, executor=executor, log=lambda _: None)
    assert_config_error(second[0], "out", "another")
    assert finished(out) == set(seen)
    assert leftovers(out) == []
    summary = read_json(out / "summary.json")
    assert (summary["interrupted"], summary["finished_runs"]) == (True, 3)
    order = [p.name for p in campaign.runs]
    assert [r["name"] for r in summary["runs"]] == [n for n in order if n in seen]  # the plan's order
    before = {name: files for name, files in run_folders(out).items()}

    again = wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "2", "-q", timeout=300)
    assert again.returncode == 0, again.stderr
    assert "resuming: 3 of 8 runs already finished" in again.stderr
    assert "5 runs on 2 local worker processes" in again.stderr
    after = run_folders(out)
    assert {name: after[name] for name in before} == before  # not run again
    assert wall_free((out / "summary.json").read_text()) == wall_free((serial_small / "summary.json").read_text())
    assert after == run_folders(serial_small)


def test_the_lock_refuses_a_parallel_campaign(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    (tmp_path / "out").mkdir()
    with open(tmp_path / "out" / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_config_error(wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "2"), "out", "another")
    assert [p.name for p in (tmp_path / "out").iterdir()] == [".lock"]


# --- a run that fails in a worker ---------------------------------------------------------------


class FailingSecond(Executor):
    """Runs the first job in this process, then reports the second one's worker raising ``error``."""

    def __init__(self, error: Exception) -> None:
        self.error = error
        self.closed = False

    def imap_unordered(self, fn: Any, jobs: Any) -> Results:
        jobs = iter(jobs)
        try:
            key, arg = next(jobs)
            yield key, fn(arg)
            key, _ = next(jobs)
            raise JobError(key, self.error)
        finally:
            self.closed = True


@pytest.mark.parametrize("error", [RuntimeError("the simulator broke"), ConfigError("a setting is wrong")])
def test_a_run_failing_in_a_worker_is_named_and_the_finished_ones_stay(tmp_path: Path, error: Exception) -> None:
    (tmp_path / "c.toml").write_text(SMALL.replace("repetitions = 2", "repetitions = 1"))
    campaign = load_campaign(tmp_path / "c.toml")
    first, second = campaign.runs[0].name, campaign.runs[1].name
    out = tmp_path / "out"
    executor = FailingSecond(error)
    with pytest.raises(type(error)) as caught:
        run_campaign(campaign, out, progress=False, report=False, executor=executor, log=lambda _: None)
    if isinstance(error, ConfigError):
        assert str(caught.value) == f"campaign run {second}: a setting is wrong"
    else:
        assert caught.value is error
        assert f"(in campaign run {second})" in getattr(error, "__notes__", [])
    assert executor.closed
    assert finished(out) == {first}
    assert leftovers(out) == []
    summary = read_json(out / "summary.json")
    assert (summary["interrupted"], [r["name"] for r in summary["runs"]]) == (False, [first])


# --- the executor itself ------------------------------------------------------------------------


def square_or_fail(x: int) -> int:
    if x < 0:
        raise ValueError(f"negative: {x}")
    return x * x


def slow_job(arg: tuple[str, float]) -> str:
    """Sleep ``seconds`` (in small steps), then mark ``folder/done``; ``folder/finally`` either way."""
    folder, seconds = Path(arg[0]), arg[1]
    (folder / "started").touch()
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            time.sleep(0.01)
        (folder / "done").touch()
        return folder.name
    finally:
        (folder / "finally").touch()


@pytest.mark.parametrize("workers", [1, 2])
def test_an_executor_maps_and_names_the_job_that_raised(workers: int) -> None:
    with open_executor(workers) as ex:
        assert isinstance(ex, SerialExecutor if workers == 1 else LocalExecutor)
        assert dict(ex.imap_unordered(square_or_fail, [(f"k{i}", i) for i in range(6)])) == {
            f"k{i}": i * i for i in range(6)
        }
        with pytest.raises(JobError) as caught:
            dict(ex.imap_unordered(square_or_fail, [("good", 2), ("bad", -3)]))
        assert caught.value.key == "bad"
        assert isinstance(caught.value.error, ValueError)
        with pytest.raises(ValueError, match="negative: -3") as again:
            caught.value.reraise("job bad")
        assert "(in job bad)" in getattr(again.value, "__notes__", [])
        # The pool is still usable after a failed map.
        assert dict(ex.imap_unordered(square_or_fail, [("after", 5)])) == {"after": 25}


def test_closing_a_map_interrupts_the_running_jobs_and_cancels_the_rest(tmp_path: Path) -> None:
    folders = [tmp_path / f"job{i}" for i in range(6)]
    for f in folders:
        f.mkdir()
    seconds = [0.0] + [120.0] * 5  # the first finishes, the others would run for minutes
    with LocalExecutor(2) as ex:
        results = ex.imap_unordered(slow_job, [(f.name, (str(f), s)) for f, s in zip(folders, seconds, strict=True)])
        assert next(results) == ("job0", "job0")
        wait_until(lambda: any((f / "started").exists() for f in folders[1:]), 60, "a long job to start")
        results.close()  # what Ctrl-C in the caller does
        # Nothing ran to its end but the first; what had started was interrupted and cleaned up.
        started = [f.name for f in folders[1:] if (f / "started").exists()]
        assert 1 <= len(started) <= 2, started  # one per worker at most: the queued ones never started
        assert all((tmp_path / name / "finally").exists() for name in started)
        assert [f.name for f in folders if (f / "done").exists()] == ["job0"]
        assert dict(ex.imap_unordered(square_or_fail, [("after", 3)])) == {"after": 9}  # still usable
    assert [f.name for f in folders if (f / "done").exists()] == ["job0"]


# --- Ctrl-C in a `wmr campaign run --jobs 2` ----------------------------------------------------


@pytest.mark.realtime
@pytest.mark.slow
def test_ctrl_c_keeps_finished_runs_and_discards_the_running_ones(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "c.toml").write_text(EIGHT)
    out = tmp_path / "out"
    worker_tmp = tmp_path / "tmp"
    proc = popen_campaign("c.toml", "--out", "out", "--jobs", "2", "-q", cwd=tmp_path, env=env_with_tmp(worker_tmp))
    try:
        wait_until(lambda: bool(finished(out)), 120, "a first run to finish")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err  # as the serial path
    assert "interrupted" in err and "Traceback" not in err
    done = finished(out)
    assert 1 <= len(done) < 8, done  # stopped half-way
    for name in done:
        assert {p.name for p in (out / name).iterdir()} == RUN_FILES, name
    assert {p.name for p in out.iterdir() if p.is_dir()} == done  # no half-written run in out/
    assert leftovers(out) == []
    assert list(worker_tmp.glob("wmr-run-*")) == []  # the interrupted runs' temporary folders are gone
    summary = read_json(out / "summary.json")
    assert (summary["interrupted"], summary["finished_runs"], summary["planned_runs"]) == (True, len(done), 8)
    assert "Interrupted" in (out / "summary.md").read_text()
    before = run_folders(out)

    again = wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "2", "-q", timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"resuming: {len(done)} of 8 runs" in again.stderr
    after = run_folders(out)
    assert {name: after[name] for name in before} == before
    assert read_json(out / "summary.json")["finished_runs"] == 8


# --- a Dask cluster on 127.0.0.1 ----------------------------------------------------------------


class DaskCluster:
    """``dask scheduler`` and ``dask worker`` processes (no nanny: a killed worker stays dead)."""

    def __init__(self, base: Path, workers: int) -> None:
        self.base = base
        base.mkdir(parents=True, exist_ok=True)
        self.address = f"tcp://127.0.0.1:{free_port()}"
        self.procs: list[subprocess.Popen[bytes]] = []
        port = self.address.rsplit(":", 1)[1]
        self.scheduler = self._start("scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard")
        wait_until(lambda: "Scheduler at:" in self.log("scheduler"), 60, "the Dask scheduler")
        self.workers = [
            self._start(
                f"worker{i}",
                self.address,
                *("--host", "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard"),
                *("--name", f"worker{i}", "--local-directory", str(base / f"worker{i}-scratch")),
            )
            for i in range(workers)
        ]
        for i in range(workers):
            wait_until(lambda i=i: "Registered to:" in self.log(f"worker{i}"), 60, f"Dask worker {i}")

    def tmp(self, name: str) -> Path:
        return self.base / f"{name}-tmp"

    def log(self, name: str) -> str:
        path = self.base / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def _start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        kind = "scheduler" if name == "scheduler" else "worker"
        with open(self.base / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "dask", kind, *args],
                stdout=log,
                stderr=log,
                stdin=subprocess.DEVNULL,
                env=env_with_tmp(self.tmp(name)),
            )
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in reversed(self.procs):  # workers first; SIGKILL: a worker can take seconds to say goodbye
            proc.kill()
        for proc in self.procs:
            proc.wait(timeout=30)


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[DaskCluster]:
    cluster = DaskCluster(tmp_path / "dask", workers=2)
    try:
        yield cluster
    finally:
        cluster.close()


@pytest.mark.realtime
@pytest.mark.slow
def test_a_cluster_campaign_survives_a_killed_worker(tmp_path: Path, wmr: WmrRunner, dask_cluster: DaskCluster) -> None:
    (tmp_path / "c.toml").write_text(EIGHT)
    local = wmr("campaign", "run", "c.toml", "--out", "local", "--jobs", "1", "-q", timeout=300)
    assert local.returncode == 0, local.stderr
    out = tmp_path / "out"
    args = ("c.toml", "--out", "out", "--cluster", dask_cluster.address, "-q")
    proc = popen_campaign(*args, cwd=tmp_path, env=env_with_tmp(tmp_path / "tmp"))
    try:
        wait_until(lambda: bool(finished(out)), 120, "a first run back from the cluster")
        assert len(finished(out)) < 8  # the campaign is half-way when the worker dies
        dask_cluster.workers[0].send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert dask_cluster.workers[0].wait(timeout=30) == -signal.SIGKILL
    assert proc.returncode == 0, err
    assert f"8 runs on the Dask scheduler at {dask_cluster.address}" in err
    assert "Traceback" not in err
    # The scheduler gave the dead worker's runs to the other one: the same campaign as here.
    assert wall_free((out / "summary.json").read_text()) == wall_free((tmp_path / "local" / "summary.json").read_text())
    assert run_folders(out) == run_folders(tmp_path / "local")
    assert leftovers(out) == []
    # The runs were written here; the worker that lived kept nothing of them.
    assert list(dask_cluster.tmp("worker1").glob("wmr-run-*")) == []
    assert list((tmp_path / "tmp").glob("wmr-run-*")) == []


@pytest.mark.realtime
def test_tune_on_a_cluster_finds_what_it_finds_here(tmp_path: Path, wmr: WmrRunner, dask_cluster: DaskCluster) -> None:
    args = ("tune", "--samples", "2", "--rounds", "1", "--per-round", "2", "--duration", "6", "--settle", "3", "-q")
    here = wmr(*args, "--jobs", "1", "--out", "here.toml", timeout=300)
    assert here.returncode == 0, here.stderr
    there = wmr(*args, "--cluster", dask_cluster.address, "--out", "there.toml", timeout=300)
    assert there.returncode == 0, there.stderr
    assert (tmp_path / "there.toml").read_text() == (tmp_path / "here.toml").read_text()
    assert there.stdout.replace("there.toml", "here.toml") == here.stdout  # the table of figures


# --- bad addresses ------------------------------------------------------------------------------


@pytest.mark.slow  # a refused connection is retried for the 5 s Dask gives it
def test_a_bad_cluster_address_is_a_clear_error(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "c.toml").write_text(SMALL)
    nobody = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    proc = wmr("campaign", "run", "c.toml", "--out", "out", "--cluster", nobody)
    assert_config_error(proc, f"--cluster {nobody}", "no Dask scheduler answered")
    assert_config_error(wmr("campaign", "run", "c.toml", "--out", "out", "--cluster", "nonsense"), "--cluster nonsense")
    assert_config_error(
        wmr("campaign", "run", "c.toml", "--out", "out", "--cluster", "http://127.0.0.1:80"), "http://127.0.0.1:80"
    )
    assert not (tmp_path / "out").exists()  # nothing written
    tune = wmr("tune", "--samples", "1", "--rounds", "0", "--out", "t.toml", "--cluster", nobody)
    assert_config_error(tune, f"--cluster {nobody}")
    assert not (tmp_path / "t.toml").exists()


@pytest.mark.slow
def test_the_campaign_files_cluster_is_used_unless_a_flag_says_otherwise(tmp_path: Path, wmr: WmrRunner) -> None:
    in_file = f"tcp://127.0.0.1:{free_port()}"
    (tmp_path / "c.toml").write_text(SMALL.replace("repetitions = 2", "") + f'[cluster]\naddress = "{in_file}"\n')
    assert_config_error(wmr("campaign", "run", "c.toml", "--out", "out"), f"c.toml: [cluster] address {in_file}")
    flag = "tcp://127.0.0.1:1"
    assert_config_error(wmr("campaign", "run", "c.toml", "--out", "out", "--cluster", flag), f"--cluster {flag}")
    here = wmr("campaign", "run", "c.toml", "--out", "out", "--jobs", "1", "-q", "--no-report")
    assert here.returncode == 0, here.stderr
    assert f"running here, not on the file's cluster {in_file}" in here.stderr


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('cluster = "tcp://h:8786"\n' + SMALL, "cluster must be a table"),
        (SMALL + "[cluster]\naddress = 8786\n", "cluster.address"),
        (SMALL + '[cluster]\naddress = "tcp://h:8786"\nport = 1\n', "unknown keys ['port']"),
    ],
    ids=["not-a-table", "not-a-text", "unknown-key"],
)
def test_a_bad_cluster_table_is_refused(tmp_path: Path, wmr: WmrRunner, text: str, needle: str) -> None:
    (tmp_path / "c.toml").write_text(text)
    assert_config_error(wmr("campaign", "run", "c.toml", "--out", "out"), needle)

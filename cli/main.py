"""The ``wmr`` command line: experiments and campaigns (offline or through the live stack), tuning,
bounds and figures; the service commands are dispatched to their modules (``DELEGATED``).

Errors in what the user typed or in a file exit with status 2 and one line that names the
problem; Ctrl-C exits with 130 after keeping whatever had finished.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from services.common.settings import add_flag
from wmr.errors import ConfigError
from wmr.keys import SERVICE_ALIASES
from wmr.metrics import format_metrics

EPILOG_EXPERIMENT = """\
examples:
  wmr experiment --trajectory circle --controller dob --disturbance realistic --load-kg 5 --out runs/c1
  wmr experiment --trajectory eight --controller dob --param delta=0.005 --control-hz 30 --out runs/e30
  wmr experiment --trajectory waypoints --traj-param file=path.csv --out runs/w
  wmr experiment --trajectory square --traj-param side=1.5 --traj-param speed=0.15 --out runs/sq

writes config.json, metrics.json, timeseries.csv and report.png into --out.
"""

EPILOG_CAMPAIGN = """\
examples:
  wmr campaign run experiments/paper.toml --out runs/paper          # offline, 68 runs, a few minutes
  wmr campaign run experiments/noise.toml --out runs/noise          # 5 seeds per cell: mean and spread
  wmr campaign run experiments/paper.toml --out runs/live --live    # through `wmr up`, in real time

  wmr campaign run experiments/paper.toml --out runs/paper --jobs 1  # one run at a time
  wmr campaign run experiments/paper.toml --out runs/paper --cluster tcp://host:8786  # on a Dask cluster

An interrupted campaign (Ctrl-C, kill, a crash) resumes when the same command runs again: finished
runs are kept and skipped; --force redoes them. Writes one folder per run, summary.md, summary.json
and comparison.png (steady error against payload per controller) into --out. Offline runs go in
parallel on every core (--jobs) or on a cluster (--cluster); the results are the same.
"""


def _key_values(items: Sequence[str] | None, flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _seconds(p: Any, flag: str, old: str, dest: str, default: float, text: str) -> None:
    """A flag of seconds named with its unit (``flag``), its old spelling ``old`` hidden."""
    add_flag(p, flag, old, dest=dest, type=float, metavar="S", default=default, help=text)


def add_experiment_args(p: argparse.ArgumentParser) -> None:
    """The flags that define one run (offline and live experiments alike)."""
    from wmr.controllers import CONTROLLERS
    from wmr.disturbances import BUILTIN_PROFILES
    from wmr.trajectories import TRAJECTORIES

    p.add_argument("--trajectory", default="circle", help=f"one of {', '.join(TRAJECTORIES)} (default circle)")
    p.add_argument(
        "--traj-param", action="append", metavar="KEY=VALUE", help="trajectory parameter, repeatable (e.g. radius=1.5)"
    )
    p.add_argument("--controller", default="dob", help=f"one of {', '.join(CONTROLLERS)} (default dob)")
    p.add_argument(
        "--param",
        action="append",
        metavar="KEY=VALUE",
        help="controller parameter, repeatable (e.g. lambda1=3, delta=0.005)",
    )
    p.add_argument(
        "--disturbance",
        default="none",
        help=f"one of {', '.join(BUILTIN_PROFILES)}, or a .toml/.json profile file (default none)",
    )
    p.add_argument("--load-kg", type=float, default=0.0, help="payload on the platform from the start, kg (default 0)")
    _seconds(p, "--duration-s", "--duration", "duration", 120.0, "simulated time, s (default 120)")
    p.add_argument(
        "--control-hz",
        type=float,
        default=100.0,
        help="outer-loop rate, Hz (default 100); each step falls on the nearest physics step, so a rate "
        "that does not divide --physics-hz gives uneven steps (300 Hz at 1 kHz: 3 or 4 ms)",
    )
    p.add_argument("--physics-hz", type=float, default=1000.0, help="plant integration rate, Hz (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pose noise (default 0)")
    _seconds(p, "--settle-s", "--settle", "settle", 60.0, "steady-state metrics from this time on, s (default 60)")
    p.add_argument("--pose-noise-m", type=float, default=0.0, help="std of measured position noise, m (default 0)")
    p.add_argument("--pose-noise-rad", type=float, default=0.0, help="std of measured heading noise, rad (default 0)")
    _seconds(
        p, "--pose-latency-s", "--pose-latency", "pose_latency", 0.0, "camera capture-to-arrival latency, s (default 0)"
    )
    cam = p.add_argument_group("camera and estimator")
    cam.add_argument("--camera-hz", type=float, default=None, help="camera frame rate, Hz (default --control-hz)")
    _seconds(
        cam, "--pose-jitter-s", "--pose-jitter", "pose_jitter", 0.0, "std of a random extra camera delay, s (default 0)"
    )
    cam.add_argument("--pose-dropout", type=float, default=0.0, help="fraction of camera frames lost (default 0)")
    cam.add_argument(
        "--estimator",
        default="auto",
        choices=("auto", "ekf", "none"),
        help="ekf: poses fused with wheel odometry, slip estimated, late poses corrected at their capture "
        "time; none: the newest camera pose as it came; auto (default): none for a perfect camera at the "
        "control rate, ekf otherwise",
    )
    cam.add_argument(
        "--est-param", action="append", metavar="KEY=VALUE", help="estimator setting, repeatable (e.g. smooth_s=0.1)"
    )
    cam.add_argument(
        "--config",
        metavar="FILE",
        help="TOML of experiment settings (e.g. written by `wmr tune`); flags given on the command line win",
    )
    sim = p.add_argument_group("simulation")
    sim.add_argument(
        "--engine",
        default="auto",
        choices=("auto", "fast", "reference"),
        help="fast: the compiled loop (built-in laws and trajectories); reference: the readable step "
        "functions, same numbers, 20-60x slower; auto (default): fast when it can run the run "
        "(config.json says which ran and why)",
    )
    sim.add_argument(
        "--log-every",
        type=int,
        default=1,
        metavar="N",
        help="keep every N-th control step in the time series (default 1: all); metrics use the rows kept",
    )


#: ExperimentConfig field -> argparse dest, for the flags that set one field each
FLAG_FIELDS = {
    "trajectory": "trajectory", "controller": "controller", "disturbance": "disturbance",
    "load_kg": "load_kg", "duration": "duration", "control_hz": "control_hz", "physics_hz": "physics_hz",
    "seed": "seed", "settle_s": "settle", "pose_noise_m": "pose_noise_m", "pose_noise_rad": "pose_noise_rad",
    "pose_latency_s": "pose_latency", "camera_hz": "camera_hz", "pose_jitter_s": "pose_jitter",
    "pose_dropout": "pose_dropout", "estimator": "estimator", "engine": "engine", "log_every": "log_every",
}  # fmt: skip


def config_from_args(a: argparse.Namespace, defaults: dict[str, Any] | None = None) -> Any:
    """The ExperimentConfig of the flags, on top of ``--config`` (a flag left at its default keeps the file's value).

    ``defaults``: the parser's default per dest (``parser.parse_args([])``-style), to tell a
    given flag from an untouched one.
    """
    from wmr.config import ExperimentConfig

    values: dict[str, Any] = {}
    config = getattr(a, "config", None)
    if config:
        from wmr.tune import load_settings

        values = dict(load_settings(Path(config)))
    for fld, dest in FLAG_FIELDS.items():
        v = getattr(a, dest, None)
        if fld not in values or defaults is None or v != defaults.get(dest):
            values[fld] = v
    for fld, dest, flag in (
        ("trajectory_params", "traj_param", "--traj-param"),
        ("controller_params", "param", "--param"),
        ("estimator_params", "est_param", "--est-param"),
    ):
        given = _key_values(getattr(a, dest, None), flag)
        base = values.get(fld) or {}
        if not isinstance(base, dict):
            raise ConfigError(f"--config {config}: {fld} must be a table, got {base!r}")
        values[fld] = {**base, **given}
    return ExperimentConfig(**values)


def cmd_experiment(a: argparse.Namespace) -> int:
    from wmr.config import resolve
    from wmr.experiment import json_ready, run_experiment

    _sigterm_as_interrupt()  # `kill`, `timeout` and `docker stop` end a run the way Ctrl-C does
    if a.live:
        from cli.live import run_live

        return run_live(a, config_from_args(a, a.flag_defaults))
    rs = resolve(config_from_args(a, a.flag_defaults))
    bar = None
    if not a.quiet and sys.stderr.isatty():  # a bar redrawn into a file or pipe is one endless line
        from tqdm import tqdm

        bar = tqdm(total=100, unit="%", file=sys.stderr, desc="simulating", leave=False)

    def progress(frac: float) -> None:
        if bar is not None:
            bar.n = round(100 * frac)
            bar.refresh()

    try:
        metrics = run_experiment(rs, Path(a.out), force=a.force, report=not a.no_report, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if a.json:
        print(json.dumps(json_ready(metrics), indent=2))
    else:
        print(format_metrics(metrics))
        print(f"wrote {a.out}/: config.json metrics.json timeseries.csv" + ("" if a.no_report else " report.png"))
    return 0 if metrics["finite"] else 1


def cmd_campaign_run(a: argparse.Namespace) -> int:
    from wmr.campaign import check_campaign_dir, load_campaign, run_campaign
    from wmr.executor import default_jobs, open_executor

    campaign = load_campaign(Path(a.file))
    out = Path(a.out)
    mode = "live" if a.live else "offline"
    if a.jobs is not None and a.jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {a.jobs}")
    check_campaign_dir(out, campaign, mode, a.force)  # before connecting to a stack or a cluster
    # --cluster wins over the file's [cluster]; an explicit --jobs runs here even if the file names one.
    cluster = a.cluster or (campaign.cluster if a.jobs is None else "")
    jobs = min(default_jobs() if a.jobs is None else a.jobs, len(campaign.runs))
    if a.live:
        asked = [f"--jobs {a.jobs}"] * (a.jobs not in (None, 1)) + [f"--cluster {a.cluster}"] * bool(a.cluster)
        if asked:
            print(f"wmr: a live campaign goes one run at a time through the stack; ignoring {', '.join(asked)}",
                  file=sys.stderr)  # fmt: skip
        cluster, jobs = "", 1
    elif cluster and a.jobs is not None:
        print("wmr: --jobs is ignored with --cluster (the cluster's workers run the runs)", file=sys.stderr)
    elif campaign.cluster and not cluster:
        print(f"wmr: --jobs {a.jobs}: running here, not on the file's cluster {campaign.cluster}", file=sys.stderr)
    _sigterm_as_interrupt()  # `kill` or `docker stop` ends a campaign the way Ctrl-C does
    kw: dict[str, Any] = {"force": a.force, "progress": not a.quiet, "report": not a.no_report, "mode": mode}
    if not a.live:
        kw["timeseries"] = not a.no_timeseries
    parallel = bool(cluster) or jobs > 1
    try:
        if a.live:
            from cli.live import LiveRunner

            with LiveRunner(a.connect, a.robot, quiet=a.quiet) as runner:
                rows = run_campaign(campaign, out, runner=runner, **kw)
        elif parallel:
            source = "--cluster" if a.cluster else f"{campaign.source}: [cluster] address"
            with open_executor(jobs, cluster or None, source) as executor:  # a bad address: ConfigError here
                rows = run_campaign(campaign, out, executor=executor, **kw)
        else:
            rows = run_campaign(campaign, out, **kw)
    except KeyboardInterrupt:
        kept = "kept as recorded" if a.live else "discarded"
        unfinished = "the unfinished runs were" if parallel else "the unfinished one was"
        print(
            f"\nwmr: interrupted; finished runs are in {out}/ ({unfinished} {kept}); "
            "run the same command again to resume",
            file=sys.stderr,
        )
        return 130
    print(f"wrote {out}/summary.md and {out}/summary.json ({len(rows)} runs)")
    return 0 if all(r.get("finite") for r in rows) else 1


def cmd_tune(a: argparse.Namespace) -> int:
    from wmr.experiment import _write_atomic_text
    from wmr.tune import TuneSetup, check_setup, settings_toml, tune

    seeds = tuple(range(a.seeds))
    if a.seeds < 1:
        raise ConfigError(f"--seeds must be at least 1, got {a.seeds}")
    for name in ("samples", "rounds", "per_round"):
        if getattr(a, name) < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be zero or more, got {getattr(a, name)}")
    setup = TuneSetup(
        camera_hz=a.camera_hz, pose_latency_s=a.pose_latency, pose_jitter_s=a.pose_jitter,
        pose_noise_m=a.pose_noise_m, pose_noise_rad=a.pose_noise_rad, pose_dropout=a.pose_dropout,
        control_hz=a.control_hz, controller=a.controller, disturbance=a.disturbance, load_kg=a.load_kg,
        duration=a.duration, settle_s=a.settle, seeds=seeds,
    )  # fmt: skip
    check_setup(setup)
    out = Path(a.out)
    if out.exists() and not a.force:
        raise ConfigError(f"--out {out}: exists (use --force to replace it)")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: folder {str(out.parent)!r} does not exist")
    header = [
        "wmr tune: gains and estimator settings fitted to this camera (wmr experiment --config FILE)",
        f"camera {a.camera_hz:g} Hz, latency {a.pose_latency:g} s, jitter {a.pose_jitter:g} s, "
        f"noise {a.pose_noise_m:g} m / {a.pose_noise_rad:g} rad, dropout {a.pose_dropout:g}",
        f"judged on circle, eight and the rounded square under {a.disturbance}, {a.load_kg:g} kg, "
        f"{a.duration:g} s runs, control at {a.control_hz:g} Hz",
    ]

    def on_best(best: Any, ref: Any) -> None:  # keep the best so far: Ctrl-C loses nothing found
        _write_atomic_text(
            out, settings_toml(best, setup, [*header, f"cost {best.cost:.4g} (defaults {ref.cost:.4g})"])
        )

    log = (lambda _m: None) if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    _sigterm_as_interrupt()
    try:
        best, ref, _ = tune(
            setup, samples=a.samples, rounds=a.rounds, per_round=a.per_round, seed=a.seed, jobs=a.jobs,
            cluster=a.cluster, log=log, on_best=on_best,
        )  # fmt: skip
    except KeyboardInterrupt:
        print(f"\nwmr tune: interrupted; the best setting so far is in {out}" if out.exists() else "", file=sys.stderr)
        return 130
    print(f"{'course':8s} {'':9s} {'steady RMS':>11s} {'max step':>9s} {'start step':>10s} {'saturated':>9s}")
    for course in best.figures:
        for label, tr in (("defaults", ref), ("tuned", best)):
            f = tr.figures[course]
            print(
                f"{course:8s} {label:9s} {f['steady_rms_mm']:8.2f} mm {f['max_step']:9.3f} "
                f"{f['max_step_all']:10.3f} {100 * f['steady_saturation']:8.1f}%"
            )
    print(f"cost {best.cost:.4g} against the defaults' {ref.cost:.4g}; wrote {out}")
    return 0


def _sigterm_as_interrupt() -> None:
    import signal

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)


def cmd_list(a: argparse.Namespace) -> int:
    from wmr.controllers import CONTROLLERS
    from wmr.disturbances import BUILTIN_PROFILES
    from wmr.trajectories import TRAJECTORIES

    print("controllers:")
    for name, (_, _, _, text) in CONTROLLERS.items():
        print(f"  {name:14s} {text}")
    print("trajectories:")
    for name, cls in TRAJECTORIES.items():
        doc = (cls.__doc__ or "").strip().splitlines()
        print(f"  {name:14s} {doc[0] if doc else ''}")
    print("disturbances:")
    for name, prof in BUILTIN_PROFILES.items():
        print(f"  {name:14s} {prof.description}")
    return 0


def cmd_bound(a: argparse.Namespace) -> int:
    import numpy as np

    from wmr.bound import intervals, replay, solve
    from wmr.config import ExperimentConfig, resolve

    if not (0.0 <= a.start < a.to and a.to < float("inf")):
        raise ConfigError(f"--from-s and --to-s must satisfy 0 <= from < to, got --from-s {a.start:g} --to-s {a.to:g}")
    intervals(a.start, a.to, a.dt)
    cfg = ExperimentConfig(
        trajectory=a.trajectory,
        trajectory_params=_key_values(a.traj_param, "--traj-param"),
        disturbance=a.disturbance,
        duration=a.to,
        settle_s=a.start,
    )
    rs = resolve(cfg)
    robot = cfg.robot
    if a.wheel_limit is not None:
        import dataclasses

        robot = dataclasses.replace(robot, wheel_speed_limit=a.wheel_limit)
    out = Path(a.csv) if a.csv else None
    if out is not None and not out.parent.is_dir():
        raise ConfigError(f"--csv: folder {str(out.parent)!r} does not exist")
    if not a.json:
        print(
            f"solving over [{a.start:g}, {a.to:g}] s in {a.dt:g} s intervals (about a minute per 60 s)...",
            file=sys.stderr,
        )
    bound = solve(rs.trajectory, rs.profile, robot, a.start, a.to, a.dt)
    rms_replay, max_replay = replay(bound, rs.trajectory, rs.profile, robot)
    figures = {
        "trajectory": rs.trajectory.params(),
        "disturbance": rs.profile.name,
        "from_s": a.start,
        "to_s": a.to,
        "dt_s": a.dt,
        "wheel_speed_limit_rad_s": robot.wheel_speed_limit,
        "rms_error_m": bound.rms_error_m,
        "max_error_m": bound.max_error_m,
        "replayed_rms_error_m": rms_replay,
        "replayed_max_error_m": max_replay,
        "saturation_fraction": bound.saturation_fraction,
        "mean_abs_yaw_rate_rad_s": bound.mean_abs_yaw_rate_rad_s,
        "solver_status": bound.solver_status,
        "solve_s": bound.solve_s,
    }
    if out is not None:
        ref = rs.trajectory.sample_many(bound.t)
        wheels = np.vstack([bound.wheels, bound.wheels[-1:]])
        table = np.column_stack([bound.t, bound.poses, ref[:, 0:2], wheels])
        tmp = out.with_name(out.name + ".partial")
        np.savetxt(tmp, table, delimiter=",", header="t,x,y,theta,x_d,y_d,omega_r,omega_l", comments="", fmt="%.9g")
        tmp.replace(out)
    if a.json:
        print(json.dumps(figures, indent=2))
        return 0
    print(
        f"best tracking found for any controller on {a.trajectory} under {rs.profile.name}, "
        f"t in [{a.start:g}, {a.to:g}] s\n"
        f"(kinematic relaxation: perfect inner loop, |wheel speed| <= {robot.wheel_speed_limit:g} rad/s, "
        "the future known):\n"
        f"  RMS |e| {1000 * bound.rms_error_m:.2f} mm, max {1000 * bound.max_error_m:.1f} mm "
        f"(IPOPT {bound.solver_status}, {bound.solve_s:.0f} s)\n"
        f"  replayed through the core's kinematics: RMS {1000 * rms_replay:.2f} mm, max {1000 * max_replay:.1f} mm\n"
        f"  mean |yaw rate| {bound.mean_abs_yaw_rate_rad_s:.2f} rad/s, a wheel at the limit "
        f"{100 * bound.saturation_fraction:.0f} % of the time" + (f"\nwrote {out}" if out is not None else "")
    )
    return 0


def cmd_paper_figures(a: argparse.Namespace) -> int:
    from wmr.paper_figures import write_figures

    paths = write_figures(Path(a.runs), Path(a.out))
    print(f"wrote {len(paths)} figures (fig{paths[0].stem[3:]}..fig{paths[-1].stem[3:]}.png) to {a.out}/")
    return 0


def cmd_compare(a: argparse.Namespace) -> int:
    from wmr.compare import compare_table, find_runs, load_run, write_compare

    folders = find_runs([Path(p) for p in a.runs])
    if len(folders) < 2:
        raise ConfigError(f"compare needs two runs or more, found {len(folders)}: {', '.join(map(str, folders))}")
    runs = [load_run(f) for f in folders]
    print(compare_table(runs))
    if a.out:
        write_compare(runs, Path(a.out), a.title)
        print(f"wrote {a.out}")
    return 0


#: Commands that belong to service processes: ``wmr NAME ARGS`` runs ``MODULE.main(ARGS)``.
DELEGATED: dict[str, tuple[str, str]] = {
    "simulator": ("services.simulator.service", "run the real-time simulated robot (plant, motors, camera pose)"),
    "controller": ("services.controller.service", "run the tracking controller service"),
    "motor-bridge": ("services.motor_bridge.service", "bridge wheel commands to the wheel microcontroller (serial)"),
    "dashboard": ("dashboard.app", "serve the web dashboard (viser) of a robot"),
    "vision": ("services.vision.service", "run the overhead-camera ArUco tracker (or track a recording offline)"),
    "camera-sim": ("services.vision.camera_sim", "render the simulated overhead camera's frames from sim/truth"),
    "camera-ab": ("cli.camera_ab", "closed-loop A/B: the simulated camera and tracker against perfect poses"),
    "calibrate": ("services.vision.calibrate", "calibrate the camera: intrinsics, floor frame"),
    "markers": ("services.vision.markers", "write print-ready marker and checkerboard sheets"),
    "up": ("cli.up", "start a zenoh router and the whole simulated stack"),
    "status": ("services.status", "show which services are alive and what the robot is doing"),
    "record": ("services.recorder", "record every key of a robot to an MCAP file"),
    "replay": ("services.replay", "republish an MCAP recording"),
    "router": ("services.router", "run a zenoh router (loopback by default; a config file for multi-host)"),
    "health": ("services.health", "exit 0 if the named services of a robot are alive (container health checks)"),
}


def cmd_keys(a: argparse.Namespace) -> int:
    from wmr.keys import KEYS, markdown

    if a.markdown:
        print(markdown(), end="")
        return 0
    print(f"{'KEY':34s} {'KIND':10s} {'MESSAGE':16s} WRITERS -> READERS; RATE")
    for k in KEYS:
        schema = k.schema.__name__ if k.schema else "-"
        print(f"{k.key(a.robot):34s} {k.kind:10s} {schema:16s} {k.writer} -> {k.reader}; {k.rate}")
    return 0


def _live_group(p: argparse.ArgumentParser, title: str, text: str) -> Any:
    """``--live``, ``--robot`` and ``--connect``: where a run goes through the running stack."""
    live = p.add_argument_group(f"{title} (through the running stack, in real time)")
    live.add_argument("--live", action="store_true", help=text)
    live.add_argument("--robot", default=os.environ.get("WMR_ROBOT", "sim"), help="robot name (default sim)")
    live.add_argument(
        "--connect", default=os.environ.get("WMR_CONNECT", "tcp/127.0.0.1:7447"), help="zenoh router endpoint"
    )
    return live


def build_parser() -> argparse.ArgumentParser:
    from wmr import __version__

    parser = argparse.ArgumentParser(
        prog="wmr", description="Trajectory tracking for a differential-drive robot with a disturbance observer."
    )
    parser.add_argument("--version", action="version", version=f"wmr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "experiment",
        help="run one offline (faster than real time) experiment",
        description="Simulate one closed-loop run and write its results to a folder.",
        epilog=EPILOG_EXPERIMENT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_experiment_args(p)
    p.add_argument("--out", required=True, help="output folder (must be new or empty unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--no-report", action="store_true", help="skip report.png")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    live = _live_group(p, "live runs", "run through the stack started by `wmr up` and record it")
    live.add_argument(
        "--replace", action="store_true", help="take over a run that is already going (refused otherwise)"
    )
    live.add_argument(
        "--strict",
        action="store_true",
        help="exit 4 if the run had an outage, deadman time, a serial reconnect or refused poses",
    )
    live.add_argument(
        "--outage-grace-s",
        type=float,
        metavar="S",
        help="end the run (exit 3) when the controller or the bridge is away longer than this (default 10)",
    )
    p.set_defaults(func=cmd_experiment, flag_defaults={d: p.get_default(d) for d in FLAG_FIELDS.values()})

    c = sub.add_parser("campaign", help="run a matrix of experiments from a TOML file")
    csub = c.add_subparsers(dest="campaign_command", metavar="ACTION", required=True)
    cr = csub.add_parser(
        "run",
        help="run every experiment of a campaign file",
        description="Run a campaign file (see experiments/paper.toml) into one folder per run plus summary.md/json.",
        epilog=EPILOG_CAMPAIGN,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cr.add_argument("file", help="campaign TOML file, e.g. experiments/paper.toml")
    cr.add_argument("--out", required=True, help="campaign output folder (run again to resume it)")
    cr.add_argument("--force", action="store_true", help="redo every run, even those already finished in --out")
    cr.add_argument("--no-report", action="store_true", help="skip report.png for each run and comparison.png")
    cr.add_argument(
        "--no-timeseries",
        action="store_true",
        help="skip timeseries.csv for each offline run (5.7 MB per 120 s run): metrics and summaries only",
    )
    cr.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    cr.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="offline runs at once in worker processes (default: the cores this process may use; 1 = one by one)",
    )
    cr.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="send the offline runs to this Dask scheduler, e.g. tcp://host:8786 (wins over the file's [cluster]); "
        "the results come back and are written here",
    )
    _live_group(cr, "live campaigns", "run every experiment through the stack started by `wmr up`")
    cr.set_defaults(func=cmd_campaign_run)

    tu = sub.add_parser(
        "tune",
        help="fit the controller's gains and the estimator to a camera (simulated runs)",
        description=(
            "Search lambda, L, delta and the estimator's noise settings together on simulated runs through "
            "the camera you describe (circle, eight and the rounded square), and write the best as a TOML of "
            "experiment settings. Feed it the latency and noise `wmr vision` measured on your camera."
        ),
        epilog="example:\n  wmr tune --camera-hz 30 --pose-latency-s 0.066 --pose-noise-m 0.0005 "
        "--pose-noise-rad 0.0035 --out tuned.toml\n  wmr experiment --config tuned.toml --out runs/tuned",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tu.add_argument("--camera-hz", type=float, default=30.0, help="camera frame rate, Hz (default 30)")
    _seconds(
        tu, "--pose-latency-s", "--pose-latency", "pose_latency", 0.066, "capture-to-arrival latency, s (default 0.066)"
    )
    _seconds(tu, "--pose-jitter-s", "--pose-jitter", "pose_jitter", 0.0, "std of the extra delay, s (default 0)")
    tu.add_argument("--pose-noise-m", type=float, default=0.0005, help="position noise std, m (default 0.0005)")
    tu.add_argument("--pose-noise-rad", type=float, default=0.0035, help="heading noise std, rad (default 0.0035)")
    tu.add_argument("--pose-dropout", type=float, default=0.0, help="fraction of frames lost (default 0)")
    tu.add_argument("--control-hz", type=float, default=100.0, help="control rate, Hz (default 100, the encoders')")
    tu.add_argument("--controller", default="dob", help="controller to tune (default dob)")
    tu.add_argument("--disturbance", default="realistic", help="disturbance profile (default realistic)")
    tu.add_argument("--load-kg", type=float, default=5.0, help="payload, kg (default 5)")
    _seconds(tu, "--duration-s", "--duration", "duration", 60.0, "length of each search run, s (default 60)")
    _seconds(tu, "--settle-s", "--settle", "settle", 30.0, "steady state from, s (default 30)")
    tu.add_argument("--seeds", type=int, default=1, help="noise seeds per course (default 1)")
    tu.add_argument("--samples", type=int, default=24, help="random settings tried first (default 24)")
    tu.add_argument("--rounds", type=int, default=3, help="rounds of local search around the best (default 3)")
    tu.add_argument("--per-round", type=int, default=8, help="settings per round (default 8)")
    tu.add_argument("--seed", type=int, default=0, help="seed of the search (default 0)")
    tu.add_argument("--jobs", type=int, default=None, help="worker processes (default: every core, at most 8)")
    tu.add_argument(
        "--cluster", metavar="ADDRESS", help="run the search's simulations on this Dask scheduler (tcp://host:8786)"
    )
    tu.add_argument("--out", required=True, help="TOML file to write")
    tu.add_argument("--force", action="store_true", help="replace --out if it exists")
    tu.add_argument("--quiet", "-q", action="store_true", help="no progress lines")
    tu.set_defaults(func=cmd_tune)

    ls = sub.add_parser("list", help="list controllers, trajectories and disturbance profiles")
    ls.set_defaults(func=cmd_list)

    k = sub.add_parser("keys", help="list every zenoh key: its writers, readers, rate and message type")
    k.add_argument("--robot", default="<robot>", help="robot name to fill in")
    k.add_argument("--markdown", action="store_true", help="print docs/keys.md")
    k.set_defaults(func=cmd_keys)

    bd = sub.add_parser(
        "bound",
        help="the best tracking error a controller could reach (optimal control; needs casadi)",
        description=(
            "Solve for the pose and wheel speeds that minimise the tracking error over a window, knowing the "
            "future of the reference and the disturbance, with a perfect inner loop and the wheel-speed "
            "limit. The answer is a trajectory that really reaches this error (replayed to check); no "
            "controller on the real robot can do better than the true optimum, which is at or below it. "
            "Compare a run's steady RMS error with it."
        ),
        epilog="example:\n  wmr bound --trajectory circle --disturbance paper-literal --from-s 60 --to-s 120",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bd.add_argument("--trajectory", default="circle", help="trajectory name (default circle)")
    bd.add_argument("--traj-param", action="append", metavar="KEY=VALUE", help="trajectory parameter, repeatable")
    bd.add_argument(
        "--disturbance", default="paper-literal", help="profile name or .toml/.json file (default paper-literal)"
    )
    _seconds(bd, "--from-s", "--from", "start", 60.0, "window start, s (default 60)")
    _seconds(bd, "--to-s", "--to", "to", 120.0, "window end, s (default 120)")
    _seconds(bd, "--dt-s", "--dt", "dt", 0.05, "control interval of the optimiser, s (default 0.05)")
    add_flag(
        bd,
        "--wheel-speed-limit",
        "--wheel-limit",
        dest="wheel_limit",
        type=float,
        metavar="RAD_S",
        help="wheel-speed limit, rad/s (default the robot's, 10)",
    )
    bd.add_argument("--csv", help="also write the optimal trajectory and wheel speeds to this CSV file")
    bd.add_argument("--json", action="store_true", help="print the figures as JSON")
    bd.set_defaults(func=cmd_bound)

    pf = sub.add_parser(
        "paper-figures",
        help="draw the paper's figures 8-37 from a finished experiments/paper.toml campaign",
        description=(
            "One PNG per figure of the paper (8-37), each with the quantity of its caption for the law the "
            "figure is about and ours side by side; docs/paper.md compares them with the paper."
        ),
        epilog="example:\n  wmr campaign run experiments/paper.toml --out runs/paper\n"
        "  wmr paper-figures runs/paper --out docs/paper",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    pf.add_argument("runs", help="the campaign's output folder (wmr campaign run experiments/paper.toml --out DIR)")
    pf.add_argument("--out", required=True, help="folder for fig08.png ... fig37.png")
    pf.set_defaults(func=cmd_paper_figures)

    cp = sub.add_parser(
        "compare",
        help="overlay runs: |e| against time and per-loop RMS (offline, live, load tests, campaigns)",
        description="Runs side by side: a table of steady and per-loop RMS error, and with --out a figure "
        "with |e| against time overlaid and the per-loop RMS bars. A folder of runs (a campaign's, the "
        "dashboard's results folder) stands for every run in it.",
        epilog="example:\n  wmr compare runs/dob runs/kanayama --out compare.png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cp.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders (metrics.json + timeseries.csv)")
    cp.add_argument("--out", help="write the figure here (PNG)")
    cp.add_argument("--title", default="", help="the figure's title (default: N runs compared)")
    cp.set_defaults(func=cmd_compare)

    for name, (_, text) in DELEGATED.items():
        sub.add_parser(name, help=text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SERVICE_ALIASES:  # an old spelling, kept for one release
        print(f"wmr: `{argv[0]}` is now `{SERVICE_ALIASES[argv[0]]}`", file=sys.stderr)
        argv[0] = SERVICE_ALIASES[argv[0]]
    if argv and argv[0] in DELEGATED:
        import importlib

        from services.common.entry import run_main

        module = importlib.import_module(DELEGATED[argv[0]][0])
        return run_main(argv[0], module.main, argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"wmr: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `wmr keys | head`
        return 0
    except KeyboardInterrupt:
        print("\nwmr: interrupted; finished results were kept, the unfinished run was discarded", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

"""Gains that fit the camera: search the law's and the estimator's settings on simulated runs.

``wmr tune`` simulates the robot through a camera model (rate, latency, jitter, noise, lost
frames) on the circle, the eight and the square with rounded corners under ``realistic`` slip
and a 5 kg payload, and searches lambda, L, delta and the estimator's noise settings together
(they are one design: the filter decides how much camera noise reaches the observer). The
search is a seeded random sample of the space followed by rounds of local perturbation around
the best. A setting's cost is its mean steady RMS error (mm) plus penalties for what the issue
of smooth commands forbids: steady command steps over 0.8 ``step_goal`` (not on the square, whose
reference alone steps the wheels at its corners), steady saturation, and start steps over
``start_step_goal``.

The result is a TOML of experiment settings (``controller``, ``controller_params``,
``estimator``, ``estimator_params``) that ``wmr experiment --config`` and campaign
``[defaults]`` accept.
"""

from __future__ import annotations

import contextlib
import math
import random
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from wmr.config import ExperimentConfig
from wmr.errors import ConfigError
from wmr.executor import Executor, JobError, default_jobs, open_executor
from wmr.metrics import compute_metrics
from wmr.params import DEFAULT_ROBOT
from wmr.sim import simulate

#: The runs a setting is judged on: (label, trajectory, trajectory parameters, judged on steps).
COURSES: tuple[tuple[str, str, dict[str, Any], bool], ...] = (
    ("circle", "circle", {}, True),
    ("eight", "eight", {}, True),
    ("square", "square", {"corner_radius": 0.2}, False),
)

#: Searched settings: name -> (low, high, log scale). Gains apply to both channels.
SPACE: dict[str, tuple[float, float, bool]] = {
    "lambda": (0.5, 8.0, True),
    "L": (1.0, 100.0, True),
    "delta": (0.005, 0.05, True),
    "smooth_s": (0.0, 0.3, False),
    "slip_walk_scale": (0.1, 3.0, True),  # all three slip random walks, times their defaults
    "sigma_scale": (0.5, 3.0, True),  # the camera noise the filter assumes, times the real one
}

DEFAULTS = {"lambda": 2.0, "L": 100.0, "delta": 0.01, "smooth_s": 0.03, "slip_walk_scale": 1.0, "sigma_scale": 1.0}


@dataclass(frozen=True)
class TuneSetup:
    """The camera and conditions to tune for (SI units)."""

    camera_hz: float = 30.0
    pose_latency_s: float = 0.066
    pose_jitter_s: float = 0.0
    pose_noise_m: float = 0.0005
    pose_noise_rad: float = 0.0035
    pose_dropout: float = 0.0
    control_hz: float = 100.0  #: the wheel-feedback rate the live controller runs at
    controller: str = "dob"
    disturbance: str = "realistic"
    load_kg: float = 5.0
    duration: float = 60.0  #: per search run, s
    settle_s: float = 30.0
    seeds: tuple[int, ...] = (0,)
    step_goal: float = 0.5  #: rad/s, largest steady command step wanted
    start_step_goal: float = 2.0  #: rad/s, largest command step over the whole run wanted

    def base(self) -> dict[str, Any]:
        return {
            "camera_hz": self.camera_hz, "pose_latency_s": self.pose_latency_s,
            "pose_jitter_s": self.pose_jitter_s, "pose_noise_m": self.pose_noise_m,
            "pose_noise_rad": self.pose_noise_rad, "pose_dropout": self.pose_dropout,
            "control_hz": self.control_hz, "controller": self.controller,
            "disturbance": self.disturbance, "load_kg": self.load_kg,
            "duration": self.duration, "settle_s": self.settle_s,
        }  # fmt: skip


def settings_of(point: dict[str, float], setup: TuneSetup) -> dict[str, Any]:
    """Experiment settings (controller and estimator) for a point of :data:`SPACE`."""
    from wmr.estimator import EstimatorParams

    d = EstimatorParams()
    sig_m = max(setup.pose_noise_m, 1e-4) * point["sigma_scale"]
    sig_r = max(setup.pose_noise_rad, 5e-4) * point["sigma_scale"]
    k = point["slip_walk_scale"]
    lam, gain = point["lambda"], point["L"]
    params: dict[str, Any] = {"lambda1": lam, "lambda2": lam}
    if setup.controller in ("dob", "dob-paper", "switching"):
        params.update({"L1": gain, "L2": gain, "delta": point["delta"]})
    elif setup.controller == "nodob":
        params.update({"delta": point["delta"]})
    else:
        params = {}
    return {
        "controller": setup.controller,
        "controller_params": {key: _round(v) for key, v in params.items()},
        "estimator": "ekf",
        "estimator_params": {
            "pose_sigma_m": _round(sig_m),
            "pose_sigma_rad": _round(sig_r),
            "slip_v_walk": _round(d.slip_v_walk * k),
            "slip_w_walk": _round(d.slip_w_walk * k),
            "slip_lat_walk": _round(d.slip_lat_walk * k),
            "smooth_s": _round(point["smooth_s"]),
        },
    }


def _round(v: float) -> float:
    return float(f"{v:.4g}")


def evaluate(job: tuple[dict[str, Any], str, dict[str, Any], int]) -> dict[str, Any]:
    """Metrics of one run: ``(experiment settings, trajectory, trajectory params, seed)``."""
    settings, traj, tparams, seed = job
    cfg = ExperimentConfig(**{**settings, "trajectory": traj, "trajectory_params": tparams, "seed": seed})
    run = simulate(cfg)
    return compute_metrics(run, cfg.settle_s, cfg.robot.wheel_speed_limit)


def cost(per_course: dict[str, list[dict[str, Any]]], setup: TuneSetup) -> float:
    """Mean steady RMS error (mm) plus penalties (see the module docstring); inf if a run diverged."""
    total = 0.0
    for label, _, _, judge_steps in COURSES:
        for m in per_course[label]:
            if not m["finite"] or not math.isfinite(m["steady_rms_error_m"]):
                return math.inf
            c = 1000.0 * m["steady_rms_error_m"]
            if judge_steps:  # with a margin: a longer run meets a few more chances to step
                c += 50.0 * max(0.0, m["max_cmd_step_rad_s"] - 0.8 * setup.step_goal)
            c += 5.0 * max(0.0, m["max_cmd_step_all_rad_s"] - setup.start_step_goal)
            c += 100.0 * m["steady_saturation_fraction"]
            total += c
    return total / sum(len(v) for v in per_course.values())


@dataclass
class Trial:
    point: dict[str, float]
    settings: dict[str, Any]
    cost: float = math.inf
    figures: dict[str, dict[str, float]] = field(default_factory=dict)  #: course -> summary figures


def summarise(ms: list[dict[str, Any]]) -> dict[str, float]:
    """Worst case over seeds of the figures the issue names."""
    return {
        "steady_rms_mm": max(1000.0 * m["steady_rms_error_m"] for m in ms),
        "max_step": max(m["max_cmd_step_rad_s"] for m in ms),
        "max_step_all": max(m["max_cmd_step_all_rad_s"] for m in ms),
        "steady_saturation": max(m["steady_saturation_fraction"] for m in ms),
    }


def run_trials(points: list[dict[str, float]], setup: TuneSetup, executor: Executor) -> list[Trial]:
    trials = [Trial(p, settings_of(p, setup)) for p in points]
    jobs = [
        ({**setup.base(), **tr.settings}, traj, tparams, seed)
        for tr in trials
        for _, traj, tparams, _ in COURSES
        for seed in setup.seeds
    ]
    results: list[dict[str, Any]] = [{} for _ in jobs]
    try:
        with contextlib.closing(executor.imap_unordered(evaluate, enumerate(jobs))) as done:  # closing cancels
            for i, metrics in done:
                results[i] = metrics
    except JobError as err:
        settings, traj, _, seed = jobs[err.key]
        err.reraise(f"wmr tune: the {traj} run, seed {seed}, of {settings['controller_params']}")
    per = len(COURSES) * len(setup.seeds)
    for i, tr in enumerate(trials):
        chunk = results[i * per : (i + 1) * per]
        by_course = {
            label: chunk[j * len(setup.seeds) : (j + 1) * len(setup.seeds)] for j, (label, *_rest) in enumerate(COURSES)
        }
        tr.cost = cost(by_course, setup)
        tr.figures = {label: summarise(ms) for label, ms in by_course.items()}
    return trials


def random_point(rng: random.Random) -> dict[str, float]:
    out = {}
    for name, (lo, hi, log) in SPACE.items():
        u = rng.random()
        out[name] = math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))) if log else lo + u * (hi - lo)
    return out


def perturb(point: dict[str, float], rng: random.Random, scale: float) -> dict[str, float]:
    out = {}
    for name, (lo, hi, log) in SPACE.items():
        v = point[name]
        if log:
            v = math.exp(math.log(v) + scale * rng.gauss(0.0, 1.0) * (math.log(hi) - math.log(lo)))
        else:
            v = v + scale * rng.gauss(0.0, 1.0) * (hi - lo)
        out[name] = min(hi, max(lo, v))
    return out


def tune(
    setup: TuneSetup,
    *,
    samples: int = 24,
    rounds: int = 3,
    per_round: int = 8,
    seed: int = 0,
    jobs: int | None = None,
    cluster: str | None = None,
    log: Callable[[str], None] = print,
    on_best: Callable[[Trial, Trial], None] | None = None,
) -> tuple[Trial, Trial, list[Trial]]:
    """Search :data:`SPACE`; returns (best, defaults, every trial). ``on_best`` sees each new best.

    The runs go to ``jobs`` local processes (default: the cores this process may use, at most 8)
    or to the Dask scheduler at ``cluster`` (:func:`wmr.executor.open_executor`); the result does
    not depend on which.
    """
    rng = random.Random(seed)
    with open_executor(jobs or min(default_jobs(), 8), cluster) as pool:
        (ref,) = run_trials([dict(DEFAULTS)], setup, pool)
        log(f"defaults: cost {ref.cost:.3g} {_fmt_figures(ref)}")
        # The defaults retuned for a noisy camera are a good first guess: include them.
        first = [dict(DEFAULTS, L=5.0, smooth_s=0.1, slip_walk_scale=0.3)]
        points = first + [random_point(rng) for _ in range(max(0, samples - 1))]
        trials = run_trials(points, setup, pool)
        every = [ref, *trials]
        best = min(every, key=lambda t: t.cost)
        log(f"sampled {len(points)}: best cost {best.cost:.3g} {_fmt_figures(best)}")
        if on_best:
            on_best(best, ref)
        scale = 0.15
        for k in range(rounds):
            cands = [perturb(best.point, rng, scale) for _ in range(per_round)]
            trials = run_trials(cands, setup, pool)
            every += trials
            new = min(every, key=lambda t: t.cost)
            if new is not best:
                best = new
                if on_best:
                    on_best(best, ref)
            log(f"round {k + 1}/{rounds}: best cost {best.cost:.3g} {_fmt_figures(best)}")
            scale *= 0.6
        return best, ref, every


def _fmt_figures(tr: Trial) -> str:
    return "; ".join(f"{c} {f['steady_rms_mm']:.2f} mm / {f['max_step']:.2f} rad/s" for c, f in tr.figures.items())


def settings_toml(tr: Trial, setup: TuneSetup, header: Iterable[str] = ()) -> str:
    """The tuned settings as TOML experiment settings (what ``wmr experiment --config`` reads)."""
    lines = [f"# {h}" for h in header]
    s = tr.settings
    lines += [f'controller = "{s["controller"]}"', f'estimator = "{s["estimator"]}"', ""]
    lines.append("[controller_params]")
    lines += [f"{k} = {v!r}" for k, v in s["controller_params"].items()]
    lines += ["", "[estimator_params]"]
    lines += [f"{k} = {v!r}" for k, v in s["estimator_params"].items()]
    return "\n".join(lines) + "\n"


def load_settings(path: Path, what: str = "--config") -> dict[str, Any]:
    """Experiment settings from a TOML file (a ``wmr tune`` output or hand-written); ConfigError if bad."""
    import dataclasses
    import tomllib

    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot read it ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {path}: not valid TOML ({exc})") from None
    known = {f.name for f in dataclasses.fields(ExperimentConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{what} {path}: unknown settings {unknown}; settings are {sorted(known)}")
    return data


def check_setup(setup: TuneSetup) -> None:
    """ConfigError if the setup cannot be simulated (checked once, before any run)."""
    ExperimentConfig(**setup.base(), trajectory="circle")
    replace(setup)


#: The tuning the live stack runs with by default: ``wmr tune`` on the simulated stack's
#: camera as `wmr up` measures it (see the file's header for the command).
LIVE_TUNING = Path(__file__).with_name("data") / "live_camera.toml"

#: The settings of a tuning file that the live services take (the rest describe a simulation).
LIVE_KEYS = ("controller", "controller_params", "estimator", "estimator_params")


@dataclass(frozen=True)
class Tuning:
    """The part of a ``wmr tune`` file that a live controller uses: its law's gains and the
    estimator's settings. ``gains_for`` puts the gains under a start request's own."""

    controller: str = ""  #: the law the gains are for ("" for none)
    controller_params: dict[str, Any] = field(default_factory=dict)
    estimator: str = ""  #: "" = not set by the file
    estimator_params: dict[str, Any] = field(default_factory=dict)
    source: str = ""  #: the file it came from

    def gains_for(self, controller: str, params: dict[str, Any]) -> dict[str, Any]:
        """``params`` over this tuning's gains when ``controller`` is the law they are for."""
        return {**self.controller_params, **params} if controller == self.controller else dict(params)


def load_tuning(path: Path | None, r: float = DEFAULT_ROBOT.r, b: float = DEFAULT_ROBOT.b) -> Tuning:
    """The live settings of a ``wmr tune`` file (None: no tuning); ConfigError naming what is wrong."""
    if path is None:
        return Tuning()
    from wmr.controllers import make_controller
    from wmr.estimator import ESTIMATORS, make_estimator
    from wmr.params import RobotParams

    data = load_settings(Path(path), "tuning")
    other = sorted(set(data) - set(LIVE_KEYS))
    if other:
        raise ConfigError(
            f"tuning {path}: {other} describe a simulation, not the live controller; "
            f"a tuning for the live stack holds only {list(LIVE_KEYS)}"
        )
    ctrl = data.get("controller", "")
    gains = data.get("controller_params", {})
    est = data.get("estimator", "")
    est_p = data.get("estimator_params", {})
    if not isinstance(ctrl, str) or not isinstance(est, str):
        raise ConfigError(f"tuning {path}: controller and estimator must be names (strings)")
    if not isinstance(gains, dict) or not isinstance(est_p, dict):
        raise ConfigError(f"tuning {path}: controller_params and estimator_params must be tables")
    if gains and not ctrl:
        raise ConfigError(f"tuning {path}: controller_params without the controller they are for")
    if est and est not in ESTIMATORS:
        raise ConfigError(f"tuning {path}: unknown estimator {est!r}; choose one of {', '.join(ESTIMATORS)}")
    try:
        if ctrl:
            make_controller(ctrl, RobotParams(r=r, b=b), dict(gains))
        make_estimator(est or "ekf", dict(est_p), r, b)
    except (ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"tuning {path}: {exc}") from None
    return Tuning(ctrl, dict(gains), est, dict(est_p), str(path))

"""Experiment campaigns: a matrix of runs from a TOML file, one folder each, and a summary.

Three modules: :mod:`wmr.campaign.plan` parses the file into planned runs,
:mod:`wmr.campaign.run` runs them (resuming), :mod:`wmr.campaign.summary` writes the summaries;
the robustness map is :mod:`wmr.robustness`. Their public names are re-exported here.

File format (see ``experiments/paper.toml``)::

    description = "what this campaign shows"
    repetitions = 3       # optional: every run 3 times, seeds defaults.seed + 0, 1, 2
    [defaults]            # any ExperimentConfig field, applied to every run
    duration = 120
    [defaults.controller_params]
    delta = 0.01
    [matrix]              # every combination of the lists is one run; scalars are fixed
    trajectory = ["circle", "eight"]
    controller = ["dob", "nodob"]
    [[runs]]              # optional extra single runs (overrides on the defaults)
    trajectory = "square"
    [cluster]             # optional: send the runs to this Dask scheduler (--cluster wins)
    address = "tcp://host:8786"

``[[matrix]]`` (an array of tables) gives several matrices; ``name = "load"`` in one puts
``load_`` before its folder names. Besides the ExperimentConfig fields every table takes
``loops`` and ``settle_loops``: the run's length and its settling time in whole loops of
its trajectory (they replace ``duration`` and ``settle_s``).

Runs go to ``OUT/<name>/``, each folder complete or absent (see :mod:`wmr.experiment`). A
campaign folder remembers its plan in ``campaign.json``; running the same command again
resumes: a run whose folder holds metrics for the same resolved configuration is not run
again, so an interrupted or crashed campaign continues where it stopped. ``force`` redoes
every run. ``summary.json`` and ``summary.md`` are rewritten after every run; runs that
differ only in their seed form a *cell* with mean and spread; ``comparison.png`` plots the
steady error against the payload per controller. A campaign that varies the camera (its
latency or its noise) also gets ``robustness.png``, a map of the figures over latency and noise.

Offline runs can go in parallel (an executor of :mod:`wmr.executor`: local worker processes or
a Dask cluster); the workers send each run's files back and this process writes the folders and
the summaries, which are the same as a serial campaign's (wall times aside).
"""

from wmr.campaign.plan import Campaign, PlannedRun, load_campaign
from wmr.campaign.run import (
    LIVE_FIXED,
    MANIFEST,
    Runner,
    check_campaign_dir,
    finished_metrics,
    offline_runner,
    place_run,
    planned_config,
    run_campaign,
    run_to_files,
)
from wmr.campaign.summary import CELL_METRICS, cell_stats, cell_table, loop_table, summary_table, write_summary
from wmr.controllers import controller_label
from wmr.robustness import ROBUSTNESS_METRICS, RobustnessMap, noise_label, robustness_map

__all__ = [
    "CELL_METRICS",
    "LIVE_FIXED",
    "MANIFEST",
    "ROBUSTNESS_METRICS",
    "Campaign",
    "PlannedRun",
    "RobustnessMap",
    "Runner",
    "cell_stats",
    "cell_table",
    "check_campaign_dir",
    "controller_label",
    "finished_metrics",
    "load_campaign",
    "loop_table",
    "noise_label",
    "offline_runner",
    "place_run",
    "planned_config",
    "robustness_map",
    "run_campaign",
    "run_to_files",
    "summary_table",
    "write_summary",
]

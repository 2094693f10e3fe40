"""The per-run figure set written by wmr.report."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest
from matplotlib._pylab_helpers import Gcf

from wmr.config import ExperimentConfig
from wmr.metrics import compute_metrics
from wmr.report import decimate, write_report
from wmr.sim import COLUMNS, RunResult, simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SETTLE = 4.0
LIMIT = 10.0


@pytest.fixture(scope="module")
def run() -> RunResult:
    return simulate(ExperimentConfig(duration=8.0, settle_s=SETTLE))


def metrics_of(run: RunResult) -> dict[str, Any]:
    return compute_metrics(run, settle_s=SETTLE, wheel_speed_limit=LIMIT)


def read_png(path: Path) -> np.ndarray:
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_MAGIC
    img = np.asarray(matplotlib.image.imread(path))
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    return img


def test_writes_a_readable_png(run: RunResult, tmp_path: Path) -> None:
    path = tmp_path / "report.png"
    write_report(run, metrics_of(run), path, "circle, dob", SETTLE)
    img = read_png(path)
    height, width = img.shape[:2]
    assert width > 1000 and height > 700
    rgb = img[..., :3]
    assert float(rgb.var()) > 1e-3  # not blank
    assert (rgb < 0.5).mean() > 0.005  # there is ink: lines, text, axes
    assert Gcf.get_num_fig_managers() == 0  # no pyplot figure was created


def test_empty_run_says_no_data(run: RunResult, tmp_path: Path) -> None:
    empty = dataclasses.replace(run, data=np.empty((0, len(COLUMNS))))
    path = tmp_path / "empty.png"
    write_report(empty, compute_metrics(empty, SETTLE, LIMIT), path, "empty run", SETTLE)
    img = read_png(path)
    assert float(img[..., :3].var()) > 0.0  # title and "no data" text


def test_non_finite_run_is_plotted_where_finite(run: RunResult, tmp_path: Path) -> None:
    data = run.data.copy()
    n = data.shape[0]
    data[n // 2 :, COLUMNS.index("x_true")] = np.nan
    data[n // 2 :, COLUMNS.index("e_norm")] = np.inf
    data[:, COLUMNS.index("dhat1")] = np.nan
    data[-5:, 1:] = np.nan  # everything but the time column
    bad = dataclasses.replace(run, data=data, finite=False)
    m = metrics_of(bad)
    assert m["finite"] is False
    path = tmp_path / "diverged.png"
    write_report(bad, m, path, "diverged", SETTLE)
    img = read_png(path)
    rgb = img[..., :3]
    red = (rgb[..., 0] > 0.8) & (rgb[..., 1] < 0.3) & (rgb[..., 2] < 0.3)
    assert red.sum() > 200  # the red "run diverged" note (plus the limit lines)


def test_no_observer_and_short_runs(tmp_path: Path) -> None:
    nodob = simulate(ExperimentConfig(controller="nodob", disturbance="realistic", duration=2.0, settle_s=1.0))
    assert not np.any(nodob.col("dhat1"))
    write_report(nodob, compute_metrics(nodob, 1.0, LIMIT), tmp_path / "nodob.png", "nodob", 1.0)
    read_png(tmp_path / "nodob.png")
    one = dataclasses.replace(nodob, data=nodob.data[:1])
    # settle_s beyond the run: steady metrics are NaN
    write_report(one, compute_metrics(one, 5.0, LIMIT), tmp_path / "one.png", "one row", 5.0)
    read_png(tmp_path / "one.png")


def test_long_run_draws_decimated_lines(run: RunResult, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A long run (here 12 000 rows, chattering) is drawn with at most MAX_POINTS per line,
    which is what keeps the report fast; the speed itself is measured by bench/bench_core.py."""
    from matplotlib.axes import Axes

    from wmr.report import MAX_POINTS

    reps = int(np.ceil(12_000 / run.data.shape[0]))
    data = np.concatenate([run.data] * reps)[:12_000].copy()
    data[:, 0] = np.arange(data.shape[0]) * 0.01
    rng = np.random.default_rng(0)
    data[:, COLUMNS.index("omega_r_cmd")] += rng.normal(0.0, 0.5, data.shape[0])  # chatter
    long = dataclasses.replace(run, data=data)
    drawn: list[int] = []
    plot = Axes.plot

    def counting_plot(self: Axes, *args: Any, **kw: Any) -> Any:
        lines = plot(self, *args, **kw)
        drawn.extend(len(line.get_xdata()) for line in lines)
        return lines

    monkeypatch.setattr(Axes, "plot", counting_plot)
    write_report(long, metrics_of(long), tmp_path / "long.png", "12000 rows", SETTLE)
    assert drawn and max(drawn) <= MAX_POINTS + 2
    read_png(tmp_path / "long.png")


def test_decimate_keeps_the_envelope() -> None:
    n = 12_345
    t = np.arange(n) * 0.01
    y = np.sin(t) + np.where(np.arange(n) % 2 == 0, 0.3, -0.3)  # chatter on a sine
    y[100:200] = np.nan
    td, yd = decimate(t, y, 4000)
    assert td.size <= 4000 + 2
    assert np.all(np.diff(td) >= 0)
    assert np.nanmax(yd) == np.nanmax(y) and np.nanmin(yd) == np.nanmin(y)
    assert np.isnan(yd).any()  # the all-NaN stretch stays a gap
    _, short_y = decimate(t[:10], y[:10], 4000)
    assert short_y.size == 10


def test_robustness_map_writes_every_cell_with_a_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two groups x three controllers: a cell without runs stays blank, a diverged one says "–"."""
    from matplotlib.axes import Axes

    from wmr.report import write_robustness
    from wmr.robustness import RobustnessMap

    groups, controllers = ("circle", "eight"), ("dob", "nodob", "dob L1=20 L2=20")
    latencies, noises = (0.0, 0.05, 0.1), ((0.0, 0.0), (0.001, 0.005))
    means = {
        (g, c, lat, n): {"steady_rms_error_m": 1e-3 * (1 + 10 * lat), "max_cmd_step_rad_s": 0.4 + 100 * n[0]}
        for g in groups
        for c in controllers
        for lat in latencies
        for n in noises
    }
    del means["eight", "nodob", 0.1, noises[1]]
    means["circle", "dob", 0.1, noises[1]] = {"steady_rms_error_m": math.nan, "max_cmd_step_rad_s": math.inf}
    means["circle", "dob", 0.0, noises[0]]["max_cmd_step_rad_s"] = 0.0
    rmap = RobustnessMap(groups, controllers, latencies, noises, ("disturbance none", "payload 0 kg"), means)
    written: list[str] = []
    text = Axes.text

    def recording_text(self: Axes, x: float, y: float, s: str, *args: Any, **kw: Any) -> Any:
        written.append(s)
        return text(self, x, y, s, *args, **kw)

    monkeypatch.setattr(Axes, "text", recording_text)
    path = tmp_path / "robustness.png"
    write_robustness(rmap, path, "Campaign test.toml")
    assert len(written) == 2 * len(means)  # one number per metric and cell with runs
    assert written.count("–") == 2
    assert "1.0" in written and "0.5" in written and "0" in written  # 1 mm; 0.5 rad/s; 0 rad/s
    img = read_png(path)
    height, width = img.shape[:2]
    assert width >= 900 and height >= 800
    grey = np.all(np.abs(img[..., :3] - 0.85) < 0.01, axis=-1)
    assert grey.sum() > 500  # the diverged cells
    assert Gcf.get_num_fig_managers() == 0

"""The paper's figure set for one run, as a single PNG (``report.png``).

A 2x2 grid: XY path, tracking errors, wheel speeds, disturbance estimate vs truth. Rendering
uses :class:`matplotlib.figure.Figure` with the Agg canvas directly, never :mod:`matplotlib.pyplot`,
so it is thread-safe, needs no display and leaves no figures behind. Long runs are decimated
to a min/max envelope per bucket so chatter stays visible while drawing stays fast.
"""

from __future__ import annotations

import itertools
import math
import pathlib
import textwrap
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter

from wmr.controllers import controller_label
from wmr.robustness import ROBUSTNESS_METRICS, RobustnessMap, noise_label
from wmr.sim import COLUMNS, RunResult

#: At most about this many points per plotted line.
MAX_POINTS = 4000
#: Use a symmetric-log error axis when the transient peak exceeds the steady peak by this factor.
SYMLOG_RATIO = 100.0
#: Never let the symlog axis span more than this many decades below the peak.
_SYMLOG_DECADES = 4.0

_FIGSIZE = (12.0, 9.0)
_DPI = 110
_LEGEND_PAD = 20.0  #: points between an axes and its title, room for one legend row
_C_RIGHT = "tab:blue"
_C_LEFT = "tab:orange"
_C_NORM = "black"
_C_REF = "tab:gray"
_C_TRUE = "tab:green"


def _finite(a: np.ndarray) -> np.ndarray:
    """``a`` as float with +-inf replaced by NaN (matplotlib then leaves a gap)."""
    a = np.asarray(a, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ~``max_points`` points of ``(t, y)`` keeping each bucket's min and max, in time order.

    NaN is ignored inside a bucket; a bucket that is all NaN yields NaN (a gap in the line).
    """
    n = y.size
    if n <= max_points:
        return t, y
    buckets = max(1, max_points // 2)
    size = math.ceil(n / buckets)
    buckets = math.ceil(n / size)
    pad = buckets * size - n
    yy = np.concatenate([y, np.full(pad, np.nan)]).reshape(buckets, size)
    nan = np.isnan(yy)
    i_min = np.argmin(np.where(nan, np.inf, yy), axis=1)
    i_max = np.argmax(np.where(nan, -np.inf, yy), axis=1)
    empty = nan.all(axis=1)
    first = np.minimum(i_min, i_max)
    second = np.maximum(i_min, i_max)
    base = np.arange(buckets) * size
    idx = np.stack([base + first, base + second], axis=1).ravel()
    idx = np.minimum(idx, n - 1)  # padding can only be chosen in an all-NaN bucket
    ty = t[idx]
    yv = y[idx].copy()
    yv[np.repeat(empty, 2)] = np.nan
    return ty, yv


def _stride(n: int, max_points: int = MAX_POINTS) -> slice:
    return slice(None, None, max(1, math.ceil(n / max_points)))


def _num(metrics: dict[str, Any], key: str) -> float:
    """``metrics[key]`` as a float; NaN if missing, None or not a number."""
    v = metrics.get(key)
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _mm(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v * 1000.0:.3g} mm"


def _legend_above(ax: Axes) -> None:
    """One row of legend entries between the axes and its title (padded by ``_LEGEND_PAD``)."""
    n = len(ax.get_legend_handles_labels()[1])
    ax.legend(
        loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=max(1, n), fontsize="small",
        frameon=False, handlelength=1.6, columnspacing=1.0, borderaxespad=0.2,
    )  # fmt: skip


def _plot_xy(ax: Axes, c: dict[str, np.ndarray]) -> None:
    xd, yd = c["x_d"], c["y_d"]
    xt, yt = c["x_true"], c["y_true"]
    s = _stride(xd.size)
    ax.plot(xd[s], yd[s], "--", color=_C_REF, lw=1.5, label="reference $r_D$")
    ax.plot(xt[s], yt[s], "-", color=_C_TRUE, lw=1.2, label="robot (true) $r_M$")
    if xd.size:
        ax.plot(xd[:1], yd[:1], "o", color=_C_REF, ms=7, label="reference start")
        ax.plot(xt[:1], yt[:1], "s", color=_C_TRUE, ms=7, label="robot start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("XY path", pad=_LEGEND_PAD)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def _plot_errors(ax: Axes, c: dict[str, np.ndarray], metrics: dict[str, Any], settle_s: float) -> None:
    t = c["t"]
    e1, e2, en = (1000.0 * c[k] for k in ("e1", "e2", "e_norm"))
    ax.plot(*decimate(t, e1), color=_C_RIGHT, lw=0.9, label="$e_1$")
    ax.plot(*decimate(t, e2), color=_C_LEFT, lw=0.9, label="$e_2$")
    ax.plot(*decimate(t, en), color=_C_NORM, lw=1.2, label="$|e|$ (true)")
    ax.axvline(settle_s, color="k", ls=":", lw=1.2, label=f"settle, t = {settle_s:g} s")

    steady_rms = _num(metrics, "steady_rms_error_m")
    steady_max = _num(metrics, "steady_max_error_m")
    peak_m = _num(metrics, "max_error_m")
    vals = np.abs(np.concatenate([e1, e2, en]))
    vals = vals[np.isfinite(vals)]
    peak_mm = float(vals.max()) if vals.size else math.nan
    if not math.isfinite(peak_m):
        peak_m = peak_mm / 1000.0
    ax.set_yscale("linear")
    if math.isfinite(steady_max) and math.isfinite(peak_mm) and peak_mm > 0:
        steady_mm = abs(steady_max) * 1000.0
        # Linear band covers the steady peak but reaches at most _SYMLOG_DECADES below the
        # transient peak, so float-noise steady errors (~1e-12 mm) do not stretch the axis.
        floor = peak_mm * 10.0 ** (-_SYMLOG_DECADES)
        if steady_mm * SYMLOG_RATIO < peak_m * 1000.0:
            lin = max(steady_mm, floor)
            ax.set_yscale("symlog", linthresh=lin, linscale=0.5)
            lo = np.concatenate([e1, e2])
            lo = lo[np.isfinite(lo)]
            low = float(lo.min()) if lo.size else 0.0
            # Tight limits: symlog autoscaling pads a whole decade on an unused negative side.
            ax.set_ylim(min(-lin, 1.5 * low), 1.5 * peak_mm)
    symlog = ax.get_yscale() == "symlog"
    ax.set_xlabel("t (s)")
    ax.set_ylabel("error (mm, symlog scale)" if symlog else "error (mm)")
    ax.set_title(
        f"Tracking errors | steady: RMS {_mm(steady_rms)}, max {_mm(steady_max)}",
        pad=_LEGEND_PAD,
    )
    ax.grid(True, alpha=0.3)
    _legend_above(ax)


def _plot_wheels(ax: Axes, c: dict[str, np.ndarray], metrics: dict[str, Any]) -> None:
    t = c["t"]
    ax.plot(*decimate(t, c["omega_r"]), color=_C_RIGHT, lw=1.4, label=r"$\omega_r$ actual")
    ax.plot(*decimate(t, c["omega_l"]), color=_C_LEFT, lw=1.4, label=r"$\omega_l$ actual")
    ax.plot(*decimate(t, c["omega_r_cmd"]), color="navy", lw=0.6, label=r"$\omega_r$ cmd")
    ax.plot(*decimate(t, c["omega_l_cmd"]), color="saddlebrown", lw=0.6, label=r"$\omega_l$ cmd")
    limit = _num(metrics, "wheel_speed_limit_rad_s")
    if math.isfinite(limit) and limit > 0:
        ax.axhline(limit, color="red", ls="--", lw=1.0, label=f"limit ±{limit:g} rad/s")
        ax.axhline(-limit, color="red", ls="--", lw=1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("wheel speed (rad/s)")
    ax.set_title("Wheel speeds", pad=_LEGEND_PAD)
    ax.grid(True, alpha=0.3)
    _legend_above(ax)


def _all_zero(*arrays: np.ndarray) -> bool:
    vals = np.concatenate(arrays)
    vals = vals[np.isfinite(vals)]
    return not vals.size or not np.any(vals != 0.0)


def _plot_disturbance(ax: Axes, c: dict[str, np.ndarray]) -> None:
    t = c["t"]
    no_obs = _all_zero(c["dhat1"], c["dhat2"])
    no_slip = _all_zero(c["d1"], c["d2"])
    if not no_obs:
        ax.plot(*decimate(t, c["dhat1"]), color=_C_RIGHT, lw=1.2, label=r"$\hat d_1$")
        ax.plot(*decimate(t, c["dhat2"]), color=_C_LEFT, lw=1.2, label=r"$\hat d_2$")
    ax.plot(*decimate(t, c["d1"]), color=_C_RIGHT, ls="--", lw=1.2, label="$d_1$ (true slip)")
    ax.plot(*decimate(t, c["d2"]), color=_C_LEFT, ls="--", lw=1.2, label="$d_2$ (true slip)")
    title = "Disturbance estimate vs truth"
    notes = []
    if no_obs:
        notes.append(r"no observer: $\hat d$ = 0")
    if no_slip:
        notes.append("no slip: d = 0")
    if notes:
        title += " (" + "; ".join(notes) + ")"
    ax.set_title(title, pad=_LEGEND_PAD)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("disturbance (m/s)")
    ax.grid(True, alpha=0.3)
    _legend_above(ax)


def write_report(run: RunResult, metrics: dict[str, Any], path: pathlib.Path, title: str, settle_s: float) -> None:
    """Save the 2x2 figure set of ``run`` to ``path`` (PNG).

    An empty run still yields a PNG saying "no data"; non-finite values are left out of the
    lines, and a red note is added when ``metrics["finite"]`` (or ``run.finite``) is False.
    """
    path = pathlib.Path(path)
    fig = Figure(figsize=_FIGSIZE, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title, fontsize="x-large")
    data = np.asarray(run.data, dtype=float)
    if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] < len(COLUMNS):
        fig.text(0.5, 0.5, "no data", ha="center", va="center", fontsize=28, color="0.4")
    else:
        c = {name: _finite(data[:, i]) for i, name in enumerate(COLUMNS)}
        axs = fig.subplots(2, 2)
        _plot_xy(axs[0, 0], c)
        _plot_errors(axs[0, 1], c, metrics, settle_s)
        _plot_wheels(axs[1, 0], c, metrics)
        _plot_disturbance(axs[1, 1], c)
    if metrics.get("finite") is False or run.finite is False:
        fig.supxlabel("run diverged (non-finite values)", color="red", fontsize="large", fontweight="bold")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI, format="png")


# --- a campaign's comparison figure ----------------------------------------------------------

_PANEL_KEYS = ("trajectory", "disturbance", "control_hz", "duration", "load_kg")


_PLAIN = FuncFormatter(lambda v, _: f"{v:g}")


def _minor_labels(leading: str) -> FuncFormatter:
    """Label the minor log ticks whose leading digit is in ``leading`` (3 significant digits)."""
    return FuncFormatter(lambda v, _: f"{v:.3g}" if f"{v:.1g}"[0] in leading else "")


def _params_text(params: dict[str, Any] | None) -> str:
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in (params or {}).items())


def comparison_axis(cells: list[dict[str, Any]]) -> str | None:
    """The x axis of the comparison: the payload if it varies, else the control rate, else none."""
    for key in ("load_kg", "control_hz"):
        if len({c[key] for c in cells}) > 1:
            return key
    return None


def write_comparison(cells: list[dict[str, Any]], path: pathlib.Path, title: str) -> None:
    """``comparison.png``: steady RMS error against the payload, one line per controller.

    One panel per trajectory / disturbance (and rate or duration where those vary); each point
    is a cell's mean (see :func:`wmr.campaign.summary.cell_stats`) with a bar from its min to its max
    over repetitions; a controller run with other gains is a line of its own. When the payload
    is the same everywhere the x axis is the control rate, and when neither varies, the
    controllers side by side. Diverged runs are left out (the summary table marks them).
    """
    xkey = comparison_axis(cells)
    panel_keys = [
        k for k in _PANEL_KEYS if k != xkey and (k in ("trajectory", "disturbance") or len({c[k] for c in cells}) > 1)
    ]
    panels: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for c in cells:  # runs with other trajectory parameters (another radius) get a panel of their own
        panels.setdefault((*(c[k] for k in panel_keys), _params_text(c.get("trajectory_params"))), []).append(c)
    n = len(panels)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(max(4.6 * ncols, 7.0), 3.6 * nrows + 0.8), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{title}: steady RMS tracking error", fontsize="x-large")
    axs = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    controllers = list(dict.fromkeys(controller_label(c) for c in cells))
    colours = {name: f"C{i % 10}" for i, name in enumerate(controllers)}
    units = {"control_hz": " Hz", "duration": " s", "load_kg": " kg"}
    handles: dict[str, Any] = {}
    for ax, (key, members) in zip(axs, panels.items(), strict=False):
        words = [f"{v:.4g}{units[k]}" if k in units else str(v) for k, v in zip(panel_keys, key[:-1], strict=True)]
        ax.set_title(" / ".join(words + ([key[-1]] if key[-1] else [])))
        for i, name in enumerate(controllers):
            pts = [c for c in members if controller_label(c) == name and c.get("steady_rms_error_m")]
            if not pts:
                continue
            pts.sort(key=lambda c: c[xkey] if xkey else 0.0)
            x = np.array([c[xkey] if xkey else i for c in pts], dtype=float)
            s = [c["steady_rms_error_m"] for c in pts]
            y = 1e3 * np.array([v["mean"] for v in s])
            spread = 1e3 * np.array([[v["mean"] - v["min"] for v in s], [v["max"] - v["mean"] for v in s]])
            handles[name] = ax.errorbar(x, y, yerr=spread, marker="o", capsize=3, color=colours[name], label=name)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(_PLAIN)  # 20, not 2x10^1
        lo, hi = ax.get_ylim()
        ax.yaxis.set_minor_formatter(_minor_labels("123456789" if hi < 10 * lo else "25"))  # in a decade: all
        ax.set_ylabel("steady RMS |e| (mm)")
        if xkey == "load_kg":
            ax.set_xlabel("payload (kg)")
            loads = {c["load_kg"] for c in members}
            if len(loads) == 1:  # one payload in this panel: a readable span around it
                (v,) = loads
                ax.set_xlim(v - 1.0, v + 1.0)
        elif xkey == "control_hz":
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(_PLAIN)
            ax.xaxis.set_minor_formatter(_minor_labels("25"))
            ax.set_xlabel("control rate (Hz)")
        else:
            ax.set_xticks(range(len(controllers)), controllers, rotation=30, ha="right")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axs[n:]:
        ax.set_visible(False)
    if xkey is not None and handles:  # every controller of every panel, in campaign order
        names = [c for c in controllers if c in handles]
        fig.legend([handles[c] for c in names], names, loc="outside lower center", ncols=min(len(names), 6))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI, format="png")


# --- a campaign's robustness map -------------------------------------------------------------

_MAP_DPI = 100
_C_NO_VALUE = "0.85"  #: a heat-map cell whose runs gave no finite value


def _compact(v: float) -> str:
    """A heat-map cell's number in few characters: ``12``, ``2.3``, ``0.41``; ``–`` if not finite."""
    if not math.isfinite(v):
        return "–"
    if abs(v) >= 10:
        return f"{v:.0f}"
    if abs(v) >= 1:
        return f"{v:.1f}"
    return f"{v:.2g}"


def _log_norm(values: list[float]) -> LogNorm:
    """A log colour scale over the positive ``values``, at most four decades deep."""
    pos = [v for v in values if math.isfinite(v) and v > 0]
    hi = max(pos, default=1.0)
    lo = max(min(pos, default=hi), hi * 1e-4)
    if lo >= hi:
        lo, hi = hi / 2.0, hi * 2.0
    return LogNorm(lo, hi, clip=True)


def write_robustness(rmap: RobustnessMap, path: pathlib.Path, title: str) -> None:
    """``robustness.png``: heat maps of each controller's figures over camera latency and noise.

    One column per controller; per group of :class:`wmr.robustness.RobustnessMap` (a trajectory,
    and the other settings that vary) a row per metric of ``ROBUSTNESS_METRICS``: the steady
    RMS error in mm and the largest steady command step in rad/s. x is the latency (ms) and y
    the noise, as categories; each cell is the mean over its runs, written in the cell, "–"
    when no run gave a finite value, blank without runs. Each metric has one log colour scale
    over the whole figure, so colours compare across controllers and groups.
    """
    nlat, nnoise = len(rmap.latencies), len(rmap.noises)
    panels = list(itertools.product(rmap.groups, rmap.controllers))
    has_run = {p: np.zeros((nnoise, nlat), dtype=bool) for p in panels}
    grids = {(*p, key): np.full((nnoise, nlat), np.nan) for p in panels for key, _, _ in ROBUSTNESS_METRICS}
    for (g, ctrl, lat, noise), means in rmap.means.items():
        i, j = rmap.noises.index(noise), rmap.latencies.index(lat)
        has_run[g, ctrl][i, j] = True
        for key, scale, _ in ROBUSTNESS_METRICS:
            grids[g, ctrl, key][i, j] = scale * means[key]
    norms = {
        key: _log_norm([float(v) for (*_, k), a in grids.items() if k == key for v in a.ravel()])
        for key, _, _ in ROBUSTNESS_METRICS
    }
    cmap = colormaps["viridis"].with_extremes(bad="white")
    ncols, nrows = len(rmap.controllers), len(rmap.groups) * len(ROBUSTNESS_METRICS)
    size = (max(6.0, 2.5 * ncols + 1.8), max(4.5, 1.9 * nrows + 1.2))
    # A fixed layout in inches: constrained layout measured every one of the hundreds of axes'
    # labels, twice, and took 60 % of the figure's 20 s for the paper campaign.
    fig = Figure(figsize=size, dpi=_MAP_DPI)
    FigureCanvasAgg(fig)
    about = textwrap.fill(f"{', '.join(rmap.fixed)}; each cell: mean over its runs", width=round(9 * size[0]))
    fig.suptitle(f"{title}: robustness to camera latency and noise\n{about}", fontsize="large", y=1.0 - 0.1 / size[1])
    w, h = size
    axs = fig.subplots(
        nrows, ncols, squeeze=False,
        gridspec_kw={"left": 1.6 / w, "right": 1.0 - 1.35 / w, "bottom": 0.6 / h, "top": 1.0 - 0.95 / h,
                     "wspace": 0.12, "hspace": 0.45},
    )  # fmt: skip
    fontsize = 9 if max(nlat, nnoise) <= 4 else 8 if max(nlat, nnoise) <= 6 else 7
    for row, (g, (key, _, label)) in enumerate(itertools.product(rmap.groups, ROBUSTNESS_METRICS)):
        norm = norms[key]
        for col, ctrl in enumerate(rmap.controllers):
            ax = axs[row, col]
            grid = grids[g, ctrl, key]
            shown = np.ma.masked_invalid(np.maximum(grid, norm.vmin or 0.0))  # a 0 is the lowest colour, not blank
            ax.imshow(shown, cmap=cmap, norm=norm, origin="lower", aspect="auto")
            for i, j in zip(*np.nonzero(has_run[g, ctrl]), strict=True):
                v = float(grid[i, j])
                if not math.isfinite(v):
                    ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1.0, 1.0, color=_C_NO_VALUE))
                red, green, blue, _ = cmap(norm(v)) if math.isfinite(v) else (1.0, 1.0, 1.0, 1.0)
                ink = "black" if 0.299 * red + 0.587 * green + 0.114 * blue > 0.5 else "white"
                ax.text(j, i, _compact(v), ha="center", va="center", color=ink, fontsize=fontsize)
            ax.set_xticks(range(nlat), [f"{1e3 * lat:g}" for lat in rmap.latencies])
            ax.set_yticks(range(nnoise), [noise_label(n) for n in rmap.noises] if col == 0 else [])
            if row == 0:
                ax.set_title(textwrap.fill(ctrl, width=28))  # gains set by the campaign make long names
            if row == nrows - 1:
                ax.set_xlabel("camera latency (ms)")
            if col == 0:
                ax.set_ylabel(f"{g}\ncamera noise (std)")
        unit_below = label.replace(" (", "\n(")
        last = axs[row, -1].get_position()
        cax = fig.add_axes((last.x1 + 0.12 / w, last.y0, 0.12 / w, last.y1 - last.y0))
        bar = fig.colorbar(ScalarMappable(norm, cmap), cax=cax, label=unit_below)
        bar.ax.yaxis.set_major_formatter(_PLAIN)
        lo, hi = bar.ax.get_ylim()
        bar.ax.yaxis.set_minor_formatter(_minor_labels("123456789" if hi < 10 * lo else "25"))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_MAP_DPI, format="png")

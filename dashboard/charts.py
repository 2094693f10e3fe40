"""The Charts panel: what each uPlot chart shows (:data:`CHART_SPECS`) and how it is made.

Every chart's x is seconds before now (<= 0) over the window chosen on the page; the data come
from :meth:`dashboard.state.DashboardState.charts`, one entry per key of the specs, in the
order of the series.

Read right the first time: every series has its own colour (uPlot's legend shows a swatch of
the colour only, never the dash, so a true value drawn dashed beside its estimate gets a
lighter shade of the estimate's colour and says "dashed" in its label), every axis names its
unit, the camera's latency has its own axis on the right, and each y scale spans at least a
soft range (:attr:`ChartSpec.soft`) so that a flat or tiny signal still gets a few ticks
rather than a single ``0``. The y axes are wide enough for a signed label (``-0.025``) and the
charts have headroom for the top tick's label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

BLUE, ORANGE, GREEN, PURPLE = "#1c7ed6", "#f76707", "#2f9e44", "#ae3ec9"
LIGHT_BLUE, LIGHT_ORANGE = "#74c0fc", "#ffa94d"  #: the true values beside BLUE and ORANGE estimates
DASHED = [4, 4]  #: a true value, drawn dashed next to its estimate
Y_AXIS_PX = 64  #: room for "-0.0025" at the axis font
PADDING = (14, 8, 0, 0)  #: px top, right, bottom, left: the top tick's label is not clipped
#: px at least between y ticks (uPlot's default 30 left a 70 px plot with one tick at some scales)
Y_TICK_SPACE_PX = 18
CHART_PX = 180  #: each chart's height: title, a plot of about 100 px, the x axis and the legend


def series(label: str, colour: str, dash: list[int] | None = None, scale: str = "y") -> dict[str, Any]:
    s: dict[str, Any] = {"label": label, "stroke": colour, "width": 1.5, "spanGaps": False, "scale": scale}
    if dash:
        s["dash"] = dash
    return s


def truth(label: str, colour: str) -> dict[str, Any]:
    return series(f"{label} (dashed)", colour, DASHED)


@dataclass(frozen=True)
class ChartSpec:
    title: str
    unit: str  #: the left y axis
    lines: tuple[dict[str, Any], ...]
    soft: float  #: the y scale spans at least -soft..soft (0..soft for a scale that is never negative)
    right_unit: str = ""  #: a second y axis on the right, for the series with scale "right"
    right_soft: float = 0.0
    nonnegative: bool = False


#: chart key -> what it shows
CHART_SPECS: dict[str, ChartSpec] = {
    "error": ChartSpec("tracking error e", "mm", (series("e1", BLUE), series("e2", ORANGE)), soft=0.5),
    "disturbance": ChartSpec(
        "disturbance: estimate and true",
        "m/s",
        (series("dhat1", BLUE), series("dhat2", ORANGE), truth("d1 true", LIGHT_BLUE), truth("d2 true", LIGHT_ORANGE)),
        soft=0.01,
    ),
    "wheels": ChartSpec(
        "wheel speeds: command and measured",
        "rad/s",
        (series("R cmd", BLUE), series("L cmd", ORANGE), truth("R meas", LIGHT_BLUE), truth("L meas", LIGHT_ORANGE)),
        soft=1.0,
    ),
    "timing": ChartSpec(
        "camera: pose rate and latency",
        "Hz",
        (series("pose rate (Hz)", GREEN), series("latency (ms, right)", PURPLE, scale="right")),
        soft=35.0,
        right_unit="ms",
        right_soft=50.0,
        nonnegative=True,
    ),
    "slip": ChartSpec(
        "slip: estimated and true",
        "m/s",
        (
            series("speed", BLUE),
            series("lateral", ORANGE),
            truth("speed true", LIGHT_BLUE),
            truth("lateral true", LIGHT_ORANGE),
        ),
        soft=0.01,
    ),
}


def _soft_range(soft: float, nonnegative: bool) -> dict[str, Any]:
    """uPlot's range config: padded around the data, and at least the soft limits."""
    low = 0.0 if nonnegative else -soft
    return {"min": {"pad": 0.1, "soft": low, "mode": 1}, "max": {"pad": 0.1, "soft": soft, "mode": 1}}


def scales(window: float, spec: ChartSpec | None = None) -> dict[str, Any]:
    """The scales of a chart showing the last ``window`` seconds: x, and the y scales' soft ranges."""
    # x follows the data (the grid spans the window): viser keeps a fixed x range across data
    # updates (uplot-react with resetScales=false), so uPlot computed its ticks once, when the
    # chart was made, and a chart made before the tab had its size showed no x ticks at all.
    del window  # the grid of DashboardState.charts spans it
    out: dict[str, Any] = {"x": {"time": False}}
    if spec is not None:
        out["y"] = {"range": _soft_range(spec.soft, spec.nonnegative)}
        if spec.right_unit:
            out["right"] = {"range": _soft_range(spec.right_soft, True)}
    return out


def axes(spec: ChartSpec) -> tuple[dict[str, Any], ...]:
    out: list[dict[str, Any]] = [
        {"scale": "x", "label": "s before now", "labelSize": 18},
        {"scale": "y", "label": spec.unit, "size": Y_AXIS_PX, "labelSize": 18, "space": Y_TICK_SPACE_PX},
    ]
    if spec.right_unit:
        out.append({"scale": "right", "side": 1, "label": spec.right_unit, "size": Y_AXIS_PX, "labelSize": 18,
                    "space": Y_TICK_SPACE_PX, "grid": {"show": False}})  # fmt: skip
    return tuple(out)


def build_charts(gui: Any, window: float) -> dict[str, Any]:
    """One uPlot per spec on ``gui`` (inside the Charts tab), by key."""
    x = np.zeros(1)
    first = np.zeros(1)  # a first frame of zeros (uPlot cannot scale a NaN), replaced at once
    out = {}
    for key, spec in CHART_SPECS.items():
        data = (x, *([first] * len(spec.lines)))
        out[key] = gui.add_uplot(
            data,
            ({"label": "t (s)"}, *spec.lines),
            title=f"{spec.title} ({spec.unit}{', ' + spec.right_unit if spec.right_unit else ''})",
            scales=scales(window, spec),
            axes=axes(spec),
            padding=PADDING,
            height=CHART_PX,
            legend={"show": True, "live": False},
            cursor={"show": False},
        )
    return out


def charts_csv(data: dict[str, tuple[np.ndarray, ...]], now: float) -> str:
    """The charts' data (one time grid, :meth:`DashboardState.charts` with ``raw``) as CSV: the
    time before now and its epoch time, then one column per series named for its chart, label
    and unit; empty where there was no data."""
    keys = [k for k in CHART_SPECS if k in data]
    x = data[keys[0]][0]
    head = ["t_before_now_s", "epoch_s"]
    cols: list[np.ndarray] = [x, x + now]
    for k in keys:
        spec = CHART_SPECS[k]
        for line, y in zip(spec.lines, data[k][1:], strict=True):
            unit = spec.right_unit if line["scale"] == "right" else spec.unit
            label = str(line["label"]).replace(" (dashed)", "").replace(" (ms, right)", "").replace(" (Hz)", "")
            head.append(f"{k}.{label.replace(' ', '_')} ({unit})")
            cols.append(y)
    fmts = ["{:.4f}", "{:.4f}"] + ["{:.9g}"] * (len(cols) - 2)  # times to 0.1 ms, epoch in full
    rows = [",".join(head)]
    for i in range(x.size):
        rows.append(",".join("" if not np.isfinite(c[i]) else f.format(c[i]) for f, c in zip(fmts, cols, strict=True)))
    return "\n".join(rows) + "\n"


__all__ = ["CHART_SPECS", "ChartSpec", "axes", "build_charts", "charts_csv", "scales", "series"]

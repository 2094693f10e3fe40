"""The Charts panel: what each uPlot chart shows (:data:`CHART_SPECS`) and how it is made.

Every chart's x is seconds relative to now (<= 0) over the window chosen on the page; the data
come from :meth:`dashboard.state.DashboardState.charts`, one entry per key of the specs, in the
order of the series.
"""

from __future__ import annotations

from typing import Any

import numpy as np

BLUE, ORANGE, GREEN, PURPLE = "#1c7ed6", "#f76707", "#2f9e44", "#ae3ec9"
DASHED = [4, 4]  #: a true value, drawn dashed next to its estimate


def series(label: str, colour: str, dash: list[int] | None = None) -> dict[str, Any]:
    s: dict[str, Any] = {"label": label, "stroke": colour, "width": 1.5, "spanGaps": False}
    if dash:
        s["dash"] = dash
    return s


#: chart key -> (title, series after t)
CHART_SPECS: dict[str, tuple[str, tuple[dict[str, Any], ...]]] = {
    "error": ("tracking error e (mm)", (series("e1", BLUE), series("e2", ORANGE))),
    "disturbance": (
        "disturbance: estimate and true (m/s)",
        (
            series("dhat1", BLUE),
            series("dhat2", ORANGE),
            series("d1 true", BLUE, DASHED),
            series("d2 true", ORANGE, DASHED),
        ),
    ),
    "wheels": (
        "wheel speeds (rad/s)",
        (
            series("R cmd", BLUE),
            series("L cmd", ORANGE),
            series("R meas", BLUE, DASHED),
            series("L meas", ORANGE, DASHED),
        ),
    ),
    "timing": ("camera: pose rate (Hz) and latency (ms)", (series("pose rate", GREEN), series("latency", PURPLE))),
    "slip": (
        "slip: estimated and true (m/s)",
        (
            series("speed", BLUE),
            series("lateral", ORANGE),
            series("speed true", BLUE, DASHED),
            series("lateral true", ORANGE, DASHED),
        ),
    ),
}


def scales(window: float) -> dict[str, Any]:
    """The x range of a chart showing the last ``window`` seconds."""
    return {"x": {"time": False, "range": (-window, 0.0)}}


def build_charts(gui: Any, window: float) -> dict[str, Any]:
    """One uPlot per spec on ``gui`` (inside the Charts tab), by key."""
    x = np.zeros(1)
    first = np.zeros(1)  # a first frame of zeros (uPlot cannot scale a NaN), replaced at once
    common: dict[str, Any] = {
        "scales": scales(window),
        "height": 132,
        "legend": {"show": True, "live": False},
        "cursor": {"show": False},
    }
    out = {}
    for key, (title, lines) in CHART_SPECS.items():
        data = (x, *([first] * len(lines)))
        out[key] = gui.add_uplot(data, ({"label": "t (s)"}, *lines), title=title, **common)
    return out


__all__ = ["CHART_SPECS", "build_charts", "scales", "series"]

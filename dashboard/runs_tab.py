"""The Runs tab: every run in the dashboard's results folder, to reopen and compare.

The folder (``--runs-dir``) holds the load tests the dashboard ran, and anything else put there:
``wmr experiment`` folders (offline or ``--live``), a campaign's folder with its runs inside.
A run is a folder with ``metrics.json`` and ``timeseries.csv`` (:func:`wmr.compare.find_runs`).
The newest :data:`MAX_LISTED` are listed, each with a checkbox; **Open** shows the first ticked
run's report and per-loop table, **Compare** overlays two or more (``wmr compare``'s figure
and table). Everything here reads files: it runs on viser's callback threads, never on the
dashboard's loop.
"""

from __future__ import annotations

import html
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from wmr.compare import compare_table, find_runs, load_run, write_compare
from wmr.errors import ConfigError

MAX_LISTED = 30  #: runs listed, newest first


def listed_runs(runs_dir: Path) -> list[Path]:
    """The run folders under ``runs_dir``, newest first (by their metrics.json), at most MAX_LISTED."""
    if not runs_dir.is_dir():
        return []
    try:
        found = find_runs([runs_dir])
    except ConfigError:  # no run in it yet
        return []
    found.sort(key=lambda f: (f / "metrics.json").stat().st_mtime, reverse=True)
    return found[:MAX_LISTED]


def _png(path: Path) -> np.ndarray:
    from PIL import Image  # matplotlib's dependency

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _loops_html(run: Any) -> str:
    m = run.metrics
    rows = (
        "".join(f"<tr><td>{i}</td><td>{1000 * v:.2f}</td></tr>" for i, v in enumerate(run.loops, start=1))
        or "<tr><td colspan=2>no whole loop</td></tr>"
    )
    steady = m.get("steady_rms_error_m")
    head = f"steady RMS {1000 * steady:.2f} mm" if isinstance(steady, (int, float)) else "no steady window"
    return (
        f'<div id="wmr-run-open" data-run="{html.escape(run.folder.name)}" style="font-size:12px">'
        f"<b>{html.escape(run.label)}</b>: {head}"
        f'<table style="width:100%"><tr><th>loop</th><th>RMS |e| (mm)</th></tr>{rows}</table></div>'
    )


class RunsTab:
    """The tab's widgets and what its buttons do."""

    def __init__(self, gui: Any, runs_dir: Path) -> None:
        import viser

        self.gui = gui
        self.runs_dir = runs_dir
        gui.add_markdown(f"Runs in `{html.escape(str(runs_dir))}` (load tests, experiments, campaigns), newest first.")
        self.refresh_btn = gui.add_button("Refresh the list", icon=viser.Icon.REFRESH)
        self.list_folder = gui.add_folder("Runs", expand_by_default=True)
        self.open_btn = gui.add_button("Open the first ticked run", icon=viser.Icon.FILE_DESCRIPTION)
        self.compare_btn = gui.add_button("Compare the ticked runs", icon=viser.Icon.CHART_LINE)
        self.info_html = gui.add_html("")
        self.image = gui.add_image(np.full((4, 4, 3), 255, dtype=np.uint8), format="png", visible=False)
        self.boxes: dict[Path, Any] = {}
        self.refresh_btn.on_click(lambda _: self.refresh())
        self.open_btn.on_click(lambda _: self.open())
        self.compare_btn.on_click(lambda _: self.compare())
        self.refresh()

    def refresh(self) -> None:
        """List the folder again (the checkboxes of runs still there keep their tick)."""
        runs = listed_runs(self.runs_dir)
        ticked = set(self.ticked())
        for box in self.boxes.values():
            box.remove()
        self.boxes = {}
        with self.list_folder:
            for folder in runs:
                when = time.strftime("%m-%d %H:%M", time.localtime((folder / "metrics.json").stat().st_mtime))
                name = str(folder.relative_to(self.runs_dir))
                self.boxes[folder] = self.gui.add_checkbox(f"{name} ({when})", folder in ticked)
        self.info_html.content = (
            "" if runs else '<div style="font-size:12px;color:#868e96">No run here yet: a load test writes one.</div>'
        )

    def ticked(self) -> list[Path]:
        return [f for f, box in self.boxes.items() if box.value]

    def _say(self, text: str) -> None:
        self.info_html.content = (
            f'<div id="wmr-runs-error" style="font-size:12px;color:#e03131">{html.escape(text)}</div>'
        )
        self.image.visible = False

    def open(self) -> None:
        """The first ticked run: its report and per-loop table."""
        ticked = self.ticked()
        if not ticked:
            self._say("tick a run first")
            return
        try:
            run = load_run(ticked[0])
        except ConfigError as exc:
            self._say(str(exc))
            return
        self.info_html.content = _loops_html(run)
        report = ticked[0] / "report.png"
        if report.is_file():
            self.image.image = _png(report)
            self.image.visible = True
        else:
            self.image.visible = False

    def compare(self) -> None:
        """Two or more ticked runs overlaid: |e| against time and the per-loop RMS bars."""
        ticked = self.ticked()
        if len(ticked) < 2:
            self._say(f"tick two runs or more to compare ({len(ticked)} ticked)")
            return
        try:
            runs = [load_run(f) for f in ticked]
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "compare.png"
                write_compare(runs, out)
                self.image.image = _png(out)
        except ConfigError as exc:
            self._say(str(exc))
            return
        self.image.visible = True
        self.info_html.content = (
            f'<pre id="wmr-compare" style="font-size:11px;white-space:pre">{html.escape(compare_table(runs))}</pre>'
        )


__all__ = ["MAX_LISTED", "RunsTab", "listed_runs"]

"""What the page's widgets do: the event wiring from viser's callbacks to the dashboard.

Viser calls these on its own threads. They never call zenoh: they read the widgets and hand a
coroutine to the dashboard's loop (:meth:`dashboard.service.Dashboard.submit`). A command
button first holds the scene (:meth:`dashboard.ui.Ui.hold_scene`), so that the command's
outcome is not queued behind 3D renders in the browsers.
"""

from __future__ import annotations

import contextlib
import html
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dashboard.load_test import INITIAL_OFFSET, LoadTestRequest
from dashboard.service import Dashboard
from dashboard.widgets import Widgets
from wmr.errors import ConfigError
from wmr.messages import CommandReply
from wmr.trajectories import Waypoints


def client_of(event: Any) -> Any:
    """The browser tab an event came from (None if viser does not say)."""
    return getattr(event, "client", None)


class Callbacks:
    """The page's callbacks, wired to the widgets of ``ui`` and to its dashboard ``dash``;
    ``hold_scene`` is called first thing when a command button is pressed, ``csv`` makes the
    charts' download."""

    def __init__(self, ui: Widgets, dash: Dashboard, hold_scene: Callable[[], None], csv: Callable[[], str]) -> None:
        self.ui = ui
        self.dash = dash
        self.hold_scene = hold_scene
        self.csv = csv  #: the charts' window as CSV text

    def command(self, act: Callable[[Any], None]) -> Callable[[Any], None]:
        """A command button's callback: hold the scene, then ``act(client)``."""

        def on_click(event: Any) -> None:
            self.hold_scene()
            act(client_of(event))

        return on_click

    def wire(self) -> None:
        u, d, command = self.ui, self.dash, self.command
        u.estop_btn.on_click(command(lambda c: d.submit(d.estop(c))))
        u.clear_btn.on_click(command(lambda c: d.submit(d.clear(c))))
        u.stop_btn.on_click(command(lambda c: d.submit(d.stop(c))))
        u.start_btn.on_click(command(self.start))
        u.gains_btn.on_click(command(lambda c: d.submit(d.gains(u.gains(), c))))
        u.load_btn.on_click(command(self.load_test))
        u.apply_payload.on_click(command(lambda c: d.submit(d.payload(float(u.payload_in.value), c))))
        u.apply_dist.on_click(command(lambda c: d.submit(d.disturbance(str(u.dist_dd.value), c))))
        u.traj_dd.on_update(self.trajectory_chosen)
        for inputs in u.traj_inputs.values():
            for handle in inputs.values():
                handle.on_update(lambda e: self.preview())
        u.interp_dd.on_update(lambda e: self.preview())
        self.preview()
        u.ctrl_dd.on_update(lambda e: u.show_gains())
        u.upload.on_upload(lambda e: self.uploaded(client_of(e)))
        u.dl_report.on_click(lambda e: self.download("report", client_of(e)))
        u.dl_mcap.on_click(lambda e: self.download("mcap", client_of(e)))
        u.dl_metrics.on_click(lambda e: self.download("metrics", client_of(e)))
        u.csv_btn.on_click(lambda e: self.charts_csv(client_of(e)))
        d.on_reply = self.notify

    def trajectory_chosen(self, _: Any) -> None:
        self.ui.show_traj()
        self.preview()

    def preview(self) -> None:
        """Draw the Run form's path and the robot's start pose (cleared if the form's values do
        not make a trajectory, or no waypoint file is loaded yet)."""
        name, params = self.ui.trajectory()
        if name == "waypoints" and "t" not in params:
            self.dash.state.preview = None
            return
        params = {k: v for k, v in params.items() if k != "file"}
        with contextlib.suppress(ConfigError, TypeError, ValueError):
            self.dash.state.set_preview(name, params, INITIAL_OFFSET)

    async def _refuse(self, command: str, error: str, client: Any) -> None:
        self.dash.refuse(command, error, client)

    def start(self, client: Any) -> None:
        name, params = self.ui.trajectory()
        if name == "waypoints" and "t" not in params:
            self.dash.submit(self._refuse("controller/start", "upload a waypoint CSV file first", client))
            return
        ctrl, gains = str(self.ui.ctrl_dd.value), self.ui.gains()
        reset = bool(self.ui.reset_cb.value)

        async def go(replace: str = "") -> None:
            reply = await self.dash.start(name, params, ctrl, gains, reset, client, replace=replace)
            going = reply.detail.get("confirm_replace") if not reply.ok else None
            if going and client is not None:
                run_id = str(going.get("run_id", ""))
                self.confirm_replace(client, going, lambda: self.dash.submit(go(run_id)))

        self.dash.submit(go())

    def confirm_replace(self, client: Any, going: dict[str, Any], yes: Callable[[], None]) -> None:
        """Ask the operator before a run that this dashboard did not start is replaced."""
        who = going.get("origin") or "another client"
        with client.gui.add_modal("Replace the running run?") as modal:
            client.gui.add_markdown(
                f"A run started by **{html.escape(str(who))}** (`{html.escape(str(going.get('run_id', '')))}`) "
                "is active. Replace it with this one?"
            )
            replace_btn = client.gui.add_button("Replace it", color="red")
            cancel_btn = client.gui.add_button("Cancel")

        def on_replace(_: Any) -> None:
            modal.close()
            yes()

        replace_btn.on_click(on_replace)
        cancel_btn.on_click(lambda _: modal.close())

    def load_test(self, client: Any) -> None:
        u = self.ui
        name, params = u.trajectory()
        if name == "waypoints" and "t" not in params:
            self.dash.submit(self._refuse("load test", "upload a waypoint CSV file first", client))
            return
        req = LoadTestRequest(
            trajectory=name,
            trajectory_params=params,
            controller=str(u.ctrl_dd.value),
            controller_params=u.gains(),
            payload_kg=float(u.payload_in.value),
            disturbance=str(u.dist_dd.value),
            loops=int(u.loops_in.value),
        )
        self.dash.submit(self.dash.load_test(req, client))

    def uploaded(self, client: Any) -> None:
        u = self.ui
        f = u.upload.value
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / (Path(f.name).name or "waypoints.csv")
            path.write_bytes(f.content)
            try:
                wp = Waypoints.from_csv(path, str(u.interp_dd.value))
            except ConfigError as exc:
                u.wp_info.content = f"**{html.escape(f.name)}**: {html.escape(str(exc).replace(str(path), f.name))}"
                self.dash.submit(self._refuse("waypoints", str(exc).replace(str(path), f.name), client))
                return
        u.waypoints = {"t": wp.t, "x": wp.x, "y": wp.y, "file": f.name}
        u.wp_info.content = f"**{html.escape(f.name)}**: {len(wp.t)} points over {wp.t[-1] - wp.t[0]:.1f} s"
        u.traj_dd.value = "waypoints"
        u.show_traj()
        self.preview()

    def download(self, kind: str, client: Any) -> None:
        load = self.dash.state.load
        if client is None or load is None or kind not in load.files:
            return
        path = Path(load.files[kind])
        try:
            content = path.read_bytes()
        except OSError as exc:
            client.add_notification("Download failed", f"{path}: {exc.strerror}", color="red", auto_close_seconds=8)
            return
        client.send_file_download(f"{Path(load.folder).name}-{path.name}", content, save_immediately=True)

    def charts_csv(self, client: Any) -> None:
        """The charts' window as a CSV file, to the tab that asked."""
        if client is None:
            return
        text = self.csv()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        client.send_file_download(f"charts-{stamp}.csv", text.encode(), save_immediately=True)

    def notify(self, command: str, reply: CommandReply, client: Any) -> None:
        """A refused command, as a notification to the tab that sent it."""
        if reply.ok or client is None or reply.detail.get("confirm_replace"):
            return  # a replace to confirm is asked in a dialog (see confirm_replace)
        with contextlib.suppress(Exception):  # the tab may have closed meanwhile
            client.add_notification(f"{command} refused", reply.error, color="red", auto_close_seconds=10)


__all__ = ["Callbacks", "client_of"]

"""The 3D scene: the floor, the path, the desired point D, the robot (as the camera sees it),
the simulator's true pose and a trail, drawn from :class:`dashboard.state.DashboardState`.

Each scene update makes every open tab render the WebGL scene (see :mod:`dashboard.app` on
why that is dear without a GPU), so no node is sent again that moved less than
:data:`STILL_M` and turned less than :data:`STILL_RAD`, and the trail of a robot standing
still only every :data:`TRAIL_STILL_S`. When the scene is drawn is :class:`dashboard.ui.Ui`'s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dashboard.state import DashboardState

STILL_M = 0.002  #: a scene node that moved less than this ...
STILL_RAD = 0.01  #: ... and turned less than this is not updated
TRAIL_STILL_S = 2.0  #: the trail of a robot standing still is updated this often (it shortens)
TRAIL_POINTS = 200
PATH_GREY, ROBOT_BLUE, D_ORANGE = (120, 120, 120), (34, 139, 230), (247, 103, 7)
PREVIEW_GREEN = (47, 158, 68)  #: the Run form's path before Start, and the robot's start pose


class Scene:
    """The scene's nodes on the shared server, and what was last sent of them."""

    def __init__(self, server: Any) -> None:
        self.server = server
        self.drawn_path_version = -1
        self.frame = 0
        self.placed: dict[int, tuple[float, float, float]] = {}  #: x, y, theta last sent, by node
        self.trail_head: tuple[float, float] | None = None  #: newest trail point last sent
        self.trail_at = 0.0  #: when the trail was last sent
        sc = server.scene
        sc.set_up_direction("+z")
        # No shadow maps: in a browser without a GPU (software WebGL) they make each 3D render
        # about 40 % dearer, and a top view of a flat scene shows them as little more than smudges.
        sc.configure_default_lights(cast_shadow=False)
        sc.add_grid("/floor", width=4.0, height=4.0, cell_size=0.25, section_size=1.0, plane="xy", shadow_opacity=0.0)
        server.initial_camera.position = (0.0, -1.2, 4.2)
        server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.path = sc.add_line_segments("/path", np.zeros((1, 2, 3)), PATH_GREY, thickness=0.012)
        self.d_point = sc.add_icosphere("/desired", radius=0.035, color=D_ORANGE, cast_shadow=False)
        self.robot = sc.add_frame("/robot", axes_length=0.16, axes_radius=0.012, origin_radius=0.02)
        sc.add_box("/robot/body", dimensions=(0.22, 0.31, 0.04), color=ROBOT_BLUE, opacity=0.6, cast_shadow=False)
        self.truth = sc.add_frame("/truth", axes_length=0.12, axes_radius=0.006, origin_radius=0.015, visible=False)
        self.preview = sc.add_line_segments("/preview", np.zeros((1, 2, 3)), PREVIEW_GREEN, thickness=0.01,
                                            visible=False)  # fmt: skip
        self.preview_start = sc.add_frame("/preview_start", axes_length=0.12, axes_radius=0.008,
                                          origin_radius=0.02, visible=False)  # fmt: skip
        self.drawn_preview_version = -1
        self.trail_n = TRAIL_POINTS
        self.trail = sc.add_line_segments("/trail", np.zeros((TRAIL_POINTS - 1, 2, 3)), ROBOT_BLUE, thickness=0.008)

    def render(self, s: DashboardState, now: float, trail_s: float) -> None:
        """Send what changed: a new run's path, the nodes that moved, every other time the trail."""
        run = s.run
        if run is not None and run.version != self.drawn_path_version and run.path.shape[0] >= 2:
            self.drawn_path_version = run.version
            pts = np.column_stack((run.path, np.zeros(run.path.shape[0])))
            seg = np.stack((pts[:-1], pts[1:]), axis=1)
            self.path = self.server.scene.add_line_segments("/path", seg, PATH_GREY, thickness=0.012)
        self.render_preview(s)
        p = s.latest_pose
        if p is not None and not p.marker_lost:
            self.place(self.robot, p.x, p.y, 0.02, p.theta)
        ref = s.latest_ref
        if ref is not None:
            self.place(self.d_point, ref.x, ref.y, 0.03)
        tr = s.latest_truth
        fresh = tr is not None and now - tr.stamp < 1.0
        self.truth.visible = fresh
        if tr is not None and fresh:
            self.place(self.truth, tr.x, tr.y, 0.025, tr.theta)
        self.frame += 1
        if self.frame % 2 == 0:
            xy = s.trail(now, trail_s, self.trail_n)
            head = (float(xy[-1, 0]), float(xy[-1, 1]))
            last = self.trail_head
            moved = last is None or math.hypot(head[0] - last[0], head[1] - last[1]) >= STILL_M
            if moved or now - self.trail_at >= TRAIL_STILL_S:
                self.trail_head, self.trail_at = head, now
                pts = np.column_stack((xy, np.full(xy.shape[0], 0.005)))
                self.trail.points = np.stack((pts[:-1], pts[1:]), axis=1).astype(np.float32)

    def render_preview(self, s: DashboardState) -> None:
        """The Run form's path and start pose, while no run goes (a run draws its own path)."""
        pv = s.preview
        show = pv is not None and not s.running
        if pv is not None and pv.version != self.drawn_preview_version and pv.path.shape[0] >= 2:
            self.drawn_preview_version = pv.version
            pts = np.column_stack((pv.path, np.full(pv.path.shape[0], 0.002)))
            self.preview = self.server.scene.add_line_segments(
                "/preview", np.stack((pts[:-1], pts[1:]), axis=1), PREVIEW_GREEN, thickness=0.01, visible=show
            )
            x, y, th = pv.start
            self.preview_start.position = (x, y, 0.02)
            self.preview_start.wxyz = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
        if self.preview.visible != show:
            self.preview.visible = show
        if self.preview_start.visible != show:
            self.preview_start.visible = show

    def place(self, node: Any, x: float, y: float, z: float, theta: float | None = None) -> None:
        """Move a scene node, unless it moved less than ``STILL_M`` and turned less than
        ``STILL_RAD`` since it was last placed (pose noise of a robot standing still is not
        worth a 3D render in every tab)."""
        last = self.placed.get(id(node))
        if last is not None:
            turned = 0.0 if theta is None else abs(math.remainder(theta - last[2], math.tau))
            if math.hypot(x - last[0], y - last[1]) < STILL_M and turned < STILL_RAD:
                return
        self.placed[id(node)] = (x, y, 0.0 if theta is None else theta)
        node.position = (x, y, z)
        if theta is not None:
            node.wxyz = (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


__all__ = ["STILL_M", "STILL_RAD", "TRAIL_STILL_S", "Scene"]

"""The 2D top-down view: the scene drawn as an SVG in the page, with no WebGL at all.

On a machine without a GPU every 3D scene update costs each open tab a software WebGL render
(about 250 ms, see :mod:`dashboard.app`). With **2D view** ticked the dashboard sends no scene
update and draws this instead, as part of its regular frame: the reference path (grey), the
trail since the run started (blue), the desired point D (orange), the robot as the camera
sees it (a blue triangle pointing along its heading) and, in simulation, the true pose (a
small black triangle). x to the right, y up, 1 m grid lines; the view frames the path.
"""

from __future__ import annotations

import math

import numpy as np

from dashboard.state import DashboardState

SIZE_PX = 320
MARGIN_M = 0.25


def _bounds(s: DashboardState) -> tuple[float, float, float]:
    """(centre x, centre y, half width) of the square to show, in m."""
    pts = []
    if s.run is not None and s.run.path.shape[0]:
        pts.append(s.run.path)
    elif s.preview is not None:
        pts.append(s.preview.path)
    p = s.latest_pose
    if p is not None and not p.marker_lost:
        pts.append(np.array([[p.x, p.y]]))
    if not pts:
        return 0.0, 0.0, 1.5
    xy = np.concatenate(pts)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    half = max(float((hi - lo).max()) / 2 + MARGIN_M, 0.5)
    return float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2, half


def map_svg(s: DashboardState, now: float, trail_s: float, size_px: int = SIZE_PX) -> str:
    cx, cy, half = _bounds(s)
    k = size_px / (2 * half)  #: px per m

    def px(x: float, y: float) -> str:
        return f"{(x - cx + half) * k:.1f},{(half - (y - cy)) * k:.1f}"

    def polyline(xy: np.ndarray, colour: str, width: float, cls: str) -> str:
        if xy.shape[0] < 2:
            return ""
        step = max(1, xy.shape[0] // 300)  # at most ~300 points a line
        points = " ".join(px(float(x), float(y)) for x, y in xy[::step])
        return f'<polyline class="{cls}" points="{points}" fill="none" stroke="{colour}" stroke-width="{width}"/>'

    def triangle(x: float, y: float, theta: float, r_m: float, colour: str, cls: str) -> str:
        corners = [(r_m, 0.0), (-0.6 * r_m, 0.55 * r_m), (-0.6 * r_m, -0.55 * r_m)]
        c, sn = math.cos(theta), math.sin(theta)
        pts = " ".join(px(x + a * c - b * sn, y + a * sn + b * c) for a, b in corners)
        return f'<polygon class="{cls}" points="{pts}" fill="{colour}" fill-opacity="0.8"/>'

    parts = [
        f'<div id="wmr-map"><svg xmlns="http://www.w3.org/2000/svg" width="{size_px}" height="{size_px}" '
        f'viewBox="0 0 {size_px} {size_px}" style="background:#f8f9fa;border:1px solid #dee2e6">'
    ]
    for g in range(math.floor(cx - half), math.ceil(cx + half) + 1):  # 1 m grid
        parts.append(f'<line x1="{(g - cx + half) * k:.1f}" y1="0" x2="{(g - cx + half) * k:.1f}" y2="{size_px}" '
                     'stroke="#dee2e6"/>')  # fmt: skip
    for g in range(math.floor(cy - half), math.ceil(cy + half) + 1):
        parts.append(f'<line x1="0" y1="{(half - (g - cy)) * k:.1f}" x2="{size_px}" y2="{(half - (g - cy)) * k:.1f}" '
                     'stroke="#dee2e6"/>')  # fmt: skip
    if s.run is not None and s.run.path.shape[0]:
        parts.append(polyline(s.run.path, "#787878", 1.5, "path"))
    elif s.preview is not None and not s.running:
        parts.append(polyline(s.preview.path, "#2f9e44", 1.5, "preview"))
    parts.append(polyline(s.trail(now, trail_s, 200), "#228be6", 1.2, "trail"))
    ref = s.latest_ref
    if ref is not None:
        parts.append(f'<circle class="desired" cx="{px(ref.x, ref.y).split(",")[0]}" '
                     f'cy="{px(ref.x, ref.y).split(",")[1]}" r="4" fill="#f76707"/>')  # fmt: skip
    tr = s.latest_truth
    if tr is not None and now - tr.stamp < 1.0:
        parts.append(triangle(tr.x, tr.y, tr.theta, 0.06, "#212529", "truth"))
    p = s.latest_pose
    if p is not None and not p.marker_lost:
        parts.append(triangle(p.x, p.y, p.theta, 0.12, "#228be6", "robot"))
    parts.append(
        f'<text x="4" y="{size_px - 4}" font-size="10" fill="#868e96">grid 1 m, centre ({cx:.2f}, {cy:.2f}) m</text>'
    )
    parts.append("</svg></div>")
    return "".join(parts)


__all__ = ["SIZE_PX", "map_svg"]

"""One run's time series: the columns every simulated or live run records, and their holder.

Kept apart from :mod:`wmr.sim` so that both of its paths (the step functions there and the
compiled :mod:`wmr.fast`) can fill it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["COLUMNS", "RunResult"]

#: Columns of :attr:`RunResult.columns`, in order: one row per control step, SI units.
COLUMNS = (
    "t",  # s, time of the control step (pose capture time)
    "x", "y", "theta",  # pose as measured (what the controller saw), m, m, rad
    "x_d", "y_d", "xd_dot", "yd_dot",  # reference D and its velocity
    "e1", "e2", "e1_used",  # error the controller computed, and the e1 that entered h, m
    "omega_r_cmd", "omega_l_cmd",  # wheel-speed set-points sent, rad/s
    "omega_r", "omega_l",  # actual wheel speeds at the step, rad/s
    "dhat1", "dhat2",  # disturbance estimate that entered the command, m/s
    "d1", "d2",  # true slip disturbance d of eq (8) at the true error, m/s
    "dl1", "dl2",  # true lumped disturbance the observer estimates: e_dot - T r_D_dot - h(e) v_cmd
    "x_true", "y_true", "theta_true",  # true pose
    "e_norm",  # true |e| = |r_D - r_M|, m
    "u_r", "u_l",  # motor voltages being applied, V
    "saturated",  # 1 if the command was clamped or a motor was at its voltage limit
    "payload_kg",  # payload carried
    "xd_ddot", "yd_ddot",  # reference acceleration (the yaw feed-forward inside the delta band uses it)
    "pose_age",  # s, control time minus the capture time of the newest camera pose used (since t = 0 before one)
    "omega_r_meas", "omega_l_meas",  # encoders' mean wheel speeds since the last step, rad/s (0 before any)
    "slip_v", "slip_w", "slip_lat",  # estimated slip: speed (m/s), yaw (rad/s), lateral (m/s); 0 without estimator
    "slip_v_true", "slip_w_true", "slip_lat_true",  # the true slip, same units
    "pose_rejected", "estimator_reinits",  # camera poses the estimator's gate refused so far; re-initialisations
)  # fmt: skip


@dataclass
class RunResult:
    """Per-control-step columns (see :data:`COLUMNS`) and timing of one run."""

    data: np.ndarray  #: shape (steps, len(COLUMNS))
    wall_time_s: float
    finite: bool
    config: dict[str, Any]
    period: float | None = None  #: one loop of the trajectory, s

    def col(self, name: str) -> np.ndarray:
        return self.data[:, COLUMNS.index(name)]

"""The closed loop through rendered frames and the tracker, as processes on a zenoh router:
simulator -> camera-sim -> vision -> controller, next to the same run with perfect poses.

The 2x-of-perfect figure is a benchmark (``bench/bench_vision.py --closed-loop``): on a shared
machine a stall decides it, not the camera. This test asserts what must hold regardless: the
loop closes through the camera, at camera rate, and converges, with no crash in either process.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from services.vision.abtest import run_ab

pytestmark = pytest.mark.realtime  # wall-clock sensitive: `make test` runs these alone


def test_closed_loop_through_the_camera_tracks(tmp_path: Path) -> None:
    res = run_ab(duration=12.0, settle=7.0, rate=30.0, width=1280, height=720, workdir=tmp_path)
    perfect, vision = res["perfect"], res["vision"]
    assert perfect["finite"] and vision["finite"]
    assert 25 < vision["pose_rate_hz"] < 35, vision
    assert vision["steady_rms_error_m"] < 0.02, vision  # converged from 14 cm (typically < 1 mm)
    for log in ("vision.log", "camera-sim.log"):
        text = (tmp_path / log).read_text()
        assert "Traceback" not in text, text[-2000:]

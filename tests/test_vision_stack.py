"""The closed loop through rendered frames and the tracker, as processes on a zenoh router:
simulator -> camera-sim -> vision -> controller, next to the same run with perfect poses.

The issue's figure: the steady RMS tracking error through the camera within 2x of the same run
with perfect poses at the same rate. On a shared machine a stall of a few hundred ms (the camera
path has two more processes to be descheduled) can trip the controller's deadman in one run and
decide the ratio, so a failed attempt is run once more; a crash in any process fails at once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from services.vision.abtest import run_ab

pytestmark = pytest.mark.realtime  # wall-clock sensitive: `make test` runs these alone

MAX_RATIO = 2.0  #: vision / perfect steady RMS error, the issue's figure


def problems(res: dict[str, Any]) -> list[str]:
    """What is wrong with one A/B run's figures (empty: it passes)."""
    perfect, vision = res["perfect"], res["vision"]
    out = []
    if not (perfect["finite"] and vision["finite"]):
        out.append("non-finite run")
    if not 25 < vision["pose_rate_hz"] < 35:
        out.append(f"vision poses at {vision['pose_rate_hz']:.1f} Hz, not the camera's 30")
    if not res["ratio_vision_over_perfect"] <= MAX_RATIO:
        out.append(
            f"steady RMS error {1000 * vision['steady_rms_error_m']:.2f} mm through the camera against "
            f"{1000 * perfect['steady_rms_error_m']:.2f} mm with perfect poses: ratio "
            f"{res['ratio_vision_over_perfect']:.2f} > {MAX_RATIO}"
        )
    return out


def test_closed_loop_through_the_camera_is_within_2x_of_perfect_poses(tmp_path: Path) -> None:
    found: list[str] = []
    for attempt in (1, 2):  # one retry: a stalled shared machine, not the camera, fails an attempt
        work = tmp_path / f"attempt{attempt}"
        res = run_ab(duration=12.0, settle=7.0, rate=30.0, width=1280, height=720, workdir=work)
        for log in ("vision.log", "camera-sim.log"):
            text = (work / log).read_text()
            assert "Traceback" not in text, text[-2000:]
        found = problems(res)
        if not found:
            break
        print(f"attempt {attempt}: {'; '.join(found)}")
    assert not found, f"both attempts failed; the second: {'; '.join(found)} ({res})"

"""The one live run (services.common.live_run.LiveRun) without a stack: what it asks for, in
which order, and what its caller is told. The runs through a real stack are in test_stack.py,
test_safety.py and test_dashboard_load_test.py."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.common.live_run import LIVE_END_MARGIN_S, LiveRun, RunEvents
from wmr.config import ExperimentConfig, resolve
from wmr.experiment import default_title
from wmr.messages import Message, ResetPose, SetDisturbance, SetPayload


class Asked(LiveRun):
    """A live run whose commands are recorded instead of sent."""

    sent: list[tuple[str, Message]]

    def ask(self, suffix: str, req: Message, note: bool = True) -> dict[str, Any]:
        self.sent.append((suffix, req))
        return {}


def a_run(tmp_path: Path, simulated: bool, **kw: Any) -> Asked:
    cfg = ExperimentConfig(trajectory="circle", disturbance="realistic", load_kg=3.0, duration=12.0, settle_s=0.0)
    run = Asked(None, "r", resolve(cfg), tmp_path / "out", simulated, **kw)  # type: ignore[arg-type]
    run.sent = []
    return run


def test_the_start_carries_the_duration_plus_the_one_end_margin_and_names_the_run(tmp_path: Path) -> None:
    run = a_run(tmp_path, True, origin="dashboard")
    req = run.request()
    assert req.duration_s == 12.0 + LIVE_END_MARGIN_S
    assert req.run_id == run.run_id and req.origin == "dashboard" and not req.check
    assert req.trajectory == "circle" and "radius" in req.trajectory_params


def test_in_simulation_the_disturbance_goes_as_a_profile_then_the_payload_then_the_reset(tmp_path: Path) -> None:
    run = a_run(tmp_path, True)
    run.prepare()
    assert [s for s, _ in run.sent] == ["sim/disturbance", "sim/payload", "sim/reset"]
    dist, payload, reset = (m for _, m in run.sent)
    assert isinstance(dist, SetDisturbance) and dist.name == "" and dist.profile == run.rs.profile.to_dict()
    assert isinstance(payload, SetPayload) and payload.mass_kg == 3.0
    assert isinstance(reset, ResetPose)
    hardware = a_run(tmp_path, False)
    hardware.prepare()
    assert hardware.sent == []  # on hardware nothing is set or moved


def test_the_caller_chooses_what_is_said_and_the_title(tmp_path: Path) -> None:
    said: list[str] = []

    class Events(RunEvents):
        def say(self, line: str) -> None:
            said.append(line)

    cfg = ExperimentConfig(trajectory="circle", pose_latency_s=0.05, duration=5.0)
    run = Asked(None, "r", resolve(cfg), tmp_path / "o", True, events=Events())  # type: ignore[arg-type]
    run.sent = []
    run.prepare()
    assert said and "simulator's settings" in said[0]
    assert RunEvents().title(run.rs, {}) == default_title(run.rs.cfg, live=True)  # as the command line titles it

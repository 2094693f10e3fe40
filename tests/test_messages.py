"""The wire contract: every message round-trips as JSON, rejects what is not its schema, and the
key table the code uses is the one the docs show."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from wmr import messages as m
from wmr.keys import KEYS, key, markdown

ROOT = Path(__file__).resolve().parents[1]

SAMPLES: dict[type[m.Message], m.Message] = {
    m.PoseMsg: m.PoseMsg(stamp=1.7e9, seq=3, x=0.5, y=-0.25, theta=1.0, quality=0.9, source="sim-camera"),
    m.WheelCommandMsg: m.WheelCommandMsg(
        stamp=1.7e9, seq=1, right=2.0, left=-1.5, pose_stamp=1.7e9 - 0.03, reason="track"
    ),
    m.WheelState: m.WheelState(stamp=1.7e9, right=1.9, left=1.4, angle_right=12.0, setpoint_right=2.0),
    m.Reference: m.Reference(stamp=1.7e9, t_run=3.0, x=1.0, y=0.0, vx=0.0, vy=0.1, trajectory="circle"),
    m.ControllerStatusMsg: m.ControllerStatusMsg(stamp=1.7e9, state="running", e1=0.01, e2=-0.002, dhat1=0.02),
    m.CameraStats: m.CameraStats(stamp=1.7e9, poses=150, rate_hz=30.0, latency=0.034, static=True, noise_m=2e-4),
    m.SimTruth: m.SimTruth(stamp=1.7e9, t_sim=3.0, x=1.0, y=0.1, theta=0.2, right=1.0, left=1.1),
    m.BridgeHealth: m.BridgeHealth(stamp=1.7e9, port="/dev/ttyACM0", state="connected", rtt_ms=0.4, reconnects=1),
    m.UnplugSerial: m.UnplugSerial(seconds=1.0),
    m.StartRequest: m.StartRequest(
        trajectory="eight", trajectory_params={"omega": 0.2}, controller="nodob", run_id="a1b2c3", origin="script"
    ),
    m.StopRequest: m.StopRequest(run_id="a1b2c3"),
    m.Empty: m.Empty(),
    m.SetGains: m.SetGains(params={"lambda1": 3.0}),
    m.SetPayload: m.SetPayload(mass_kg=5.0),
    m.SetDisturbance: m.SetDisturbance(name="realistic"),
    m.ResetPose: m.ResetPose(x=0.9, y=-0.1, theta=1.57),
    m.CommandReply: m.CommandReply(ok=False, error="unknown controller 'x'", detail={"a": 1}),
    m.CommandEvent: m.CommandEvent(
        stamp=1.7e9, service="controller", command="controller/gains", request={"params": {"lambda1": 3.0}}, ok=True
    ),
}


def test_every_message_has_a_sample() -> None:
    assert set(SAMPLES) == set(m.MESSAGES)


@pytest.mark.parametrize("kind", m.MESSAGES, ids=lambda k: k.__name__)
def test_round_trip_and_plain_json(kind: type[m.Message]) -> None:
    msg = SAMPLES[kind]
    data = m.encode(msg)
    assert m.decode(kind, data) == msg
    # Any JSON library reads it: plain objects with the field names.
    obj = json.loads(data)
    assert set(obj) == set(kind.__struct_fields__)


@pytest.mark.parametrize("kind", m.MESSAGES, ids=lambda k: k.__name__)
def test_schema_describes_every_field(kind: type[m.Message]) -> None:
    s = m.schema(kind)
    props = s["$defs"][kind.__name__].get("properties", {})
    assert set(props) == set(kind.__struct_fields__)
    assert s["$defs"][kind.__name__]["additionalProperties"] is False


def test_units_are_in_the_schema() -> None:
    props = m.schema(m.PoseMsg)["$defs"]["PoseMsg"]["properties"]
    assert props["x"]["description"] == "m"
    assert props["theta"]["description"] == "rad"
    assert "epoch" in props["stamp"]["description"]
    assert m.schema(m.WheelCommandMsg)["$defs"]["WheelCommandMsg"]["properties"]["right"]["description"] == "rad/s"


@pytest.mark.parametrize(
    "payload",
    [
        b"{not json",
        b'{"stamp": 1.0, "x": NaN}',
        b'{"stamp": 1.0, "x": "1"}',
        b'{"stamp": 1.0, "zz": 1}',
        b'{"x": 1.0}',
        b'{"stamp": -5}',
        b'{"stamp": 1.0, "quality": 2}',
        b"[]",
        b"",
    ],
)
def test_bad_payloads_are_rejected_with_a_reason(payload: bytes) -> None:
    with pytest.raises((msgspec.DecodeError, msgspec.ValidationError)) as info:
        m.decode(m.PoseMsg, payload)
    assert str(info.value)


def test_non_finite_values_are_refused_at_the_sender() -> None:
    with pytest.raises(ValueError, match=r"PoseMsg\.x"):
        m.encode(m.PoseMsg(stamp=1.0, x=math.nan))
    with pytest.raises(ValueError, match=r"WheelCommandMsg\.right"):
        m.encode(m.WheelCommandMsg(stamp=1.0, right=math.inf))


def test_key_table_is_consistent() -> None:
    suffixes = [k.suffix for k in KEYS]
    assert len(suffixes) == len(set(suffixes))
    for k in KEYS:
        assert k.kind in ("pub", "query", "liveliness")
        assert k.schema is None or k.schema in m.MESSAGES
    assert key("r1", "wheels/cmd") == "wmr/r1/wheels/cmd"


def test_docs_keys_md_is_generated_from_the_code() -> None:
    assert (ROOT / "docs" / "keys.md").read_text() == markdown(), "regenerate: wmr keys --markdown > docs/keys.md"


def test_wmr_keys_prints_every_key() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cli", "keys", "--robot", "r1"], capture_output=True, text=True, check=True
    ).stdout
    assert out.splitlines()[0].split()[:3] == ["KEY", "KIND", "MESSAGE"]
    for k in KEYS:
        assert k.key("r1") in out


# --- bounds and decoding limits (issue 12) ----------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "payload", "needles"),
    [
        (m.ResetPose, b'{"x": 1e308}', ["ResetPose.x", "<= 10.0", "range -10 .. 10 m"]),
        (m.ResetPose, b'{"y": -10.000000000000002}', ["ResetPose.y", "range -10 .. 10 m"]),
        (m.ResetPose, b'{"theta": 1e400}', ["ResetPose.theta", "out of range", "rad"]),
        (m.SetPayload, b'{"mass_kg": 1e308}', ["SetPayload.mass_kg", "range 0 .. 50 kg"]),
        (m.SetPayload, b'{"mass_kg": -5e-324}', ["SetPayload.mass_kg", "range 0 .. 50 kg"]),
        (m.StartRequest, b'{"duration_s": 1e308}', ["StartRequest.duration_s", "range 0 .. 86400 s"]),
        (m.StartRequest, b'{"replace": 1}', ["StartRequest.replace", "Expected `bool`, got `int`"]),
        (m.StartRequest, b'{"trajectory": "' + b"x" * 300 + b'"}', ["StartRequest.trajectory", "256 characters"]),
        (m.WheelCommandMsg, b'{"stamp": 1, "right": 101}', ["WheelCommandMsg.right", "range -100 .. 100 rad/s"]),
        (m.WheelState, b'{"stamp": 1, "voltage_left": 1e9}', ["WheelState.voltage_left", "range -48 .. 48 V"]),
        (m.PoseMsg, b'{"stamp": 1e300}', ["PoseMsg.stamp", "epoch"]),
        (m.PoseMsg, b'{"stamp": 1, "x": true}', ["PoseMsg.x", "got `bool`", "m)"]),
        (m.PoseMsg, b'{"stamp": 1, "seq": -1}', ["PoseMsg.seq", ">= 0"]),
        (
            m.SetGains,
            b'{"params": {' + b",".join(b'"k%d": 1' % i for i in range(65)) + b"}}",
            ["SetGains.params", "64"],
        ),
    ],
)
def test_out_of_range_values_are_refused_naming_field_range_and_unit(
    kind: type[m.Message], payload: bytes, needles: list[str]
) -> None:
    with pytest.raises(msgspec.ValidationError) as err:
        m.decode(kind, payload)
    for needle in needles:
        assert needle in str(err.value), (needle, str(err.value))


def test_the_bounds_themselves_and_one_ulp_inside_are_accepted() -> None:
    assert m.decode(m.ResetPose, b'{"x": 10.0, "y": -10.0, "theta": 1000.0}').x == 10.0
    assert m.decode(m.SetPayload, b'{"mass_kg": 50.0}').mass_kg == 50.0
    inside = math.nextafter(86400.0, 0.0)
    assert m.decode(m.StartRequest, m.msgspec.json.encode({"duration_s": inside})).duration_s == inside  # type: ignore[attr-defined]


@pytest.mark.parametrize("depth", [17, 100, 5000])
def test_deep_nesting_is_refused_before_parsing(depth: int) -> None:
    nested = b"[" * depth + b"]" * depth
    for data in (nested, b'{"trajectory_params": {"radius": ' + nested + b"}}", b'{"params": {"a": ' + nested + b"}}"):
        with pytest.raises(msgspec.DecodeError, match="nested deeper than the limit of 16"):
            m.decode(m.StartRequest, data)


def test_nesting_up_to_the_limit_and_brackets_in_strings_are_fine() -> None:
    inner = b"[" * 14 + b"1" + b"]" * 14  # 16 deep with the two enclosing objects
    assert m.decode(m.StartRequest, b'{"trajectory_params": {"a": ' + inner + b"}}").trajectory_params["a"]
    text = b'"' + b"[{" * 5000 + b'\\"]"'
    assert m.decode(m.StartRequest, b'{"trajectory": ' + text[:250] + b'"}').trajectory.startswith("[{")
    assert m.decode(m.CommandEvent, b'{"stamp": 1, "service": "a", "command": ' + text + b"}").command


def test_payloads_over_64_kib_are_refused_before_parsing() -> None:
    big = b'{"trajectory": "' + b"x" * (m.MAX_PAYLOAD_BYTES) + b'"}'
    with pytest.raises(msgspec.DecodeError, match="larger than the limit of 65536 bytes"):
        m.decode(m.StartRequest, big)
    ok = b'{"name": "' + b"x" * 200 + b'"}'
    assert m.decode(m.SetDisturbance, ok).name

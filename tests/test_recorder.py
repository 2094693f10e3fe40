"""``wmr record`` / ``wmr replay`` and :class:`services.common.recording.Recorder` on real zenoh (loopback)."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import WmrRunner, popen_wmr, wmr_command
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from services.common import recording
from services.common.node import Node, ZenohSettings, zenoh_config
from services.common.recording import MCAP_MAGIC, Recorder, read_mcap, recover
from wmr.errors import ConfigError
from wmr.messages import ControllerStatusMsg, Message, PoseMsg, WheelState, decode, encode


def open_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(ZenohSettings(connect=(endpoint,))))


def publisher(session: zenoh.Session, key: str) -> Any:
    return session.declare_publisher(
        key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.BLOCK
    )


def matched(pub: Any) -> bool:
    """A subscriber (here: the recorder's) is known to the network for this publisher's key."""
    return bool(pub.matching_status.matching)


def wait_for(cond: Callable[[], bool], timeout: float = 10.0, what: str = "condition",
             proc: subprocess.Popen[str] | None = None) -> None:  # fmt: skip
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited with {proc.returncode} waiting for {what}: {proc.communicate()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def ns(stamp: float) -> int:
    return round(stamp * 1e9)


def make_message(kind: type[Message], i: int) -> Message:
    t = time.time()
    if kind is PoseMsg:
        return PoseMsg(stamp=t, seq=i, x=0.01 * i, y=-0.02 * i, theta=0.1, source="test")
    if kind is WheelState:
        return WheelState(stamp=t, seq=i, right=1.0 + i, left=2.0, command_source="command")
    return ControllerStatusMsg(stamp=t, seq=i, state="running", e1=0.001 * i)


async def test_recorder_channels_schemas_payloads_and_stamps(
    zenoh_router: str, zenoh_client: Any, tmp_path: Path
) -> None:
    path = tmp_path / "run.mcap"
    typed: dict[str, type[Message]] = {
        "wmr/t1/pose": PoseMsg,
        "wmr/t1/wheels/state": WheelState,
        "wmr/t1/controller/status": ControllerStatusMsg,
    }
    session = open_session(zenoh_router)
    try:
        rec = Recorder(path, "t1")
        rec.attach(Node("test-recorder", "t1", session, asyncio.get_running_loop()))
        keys = [*typed, "wmr/t1/custom/probe", "wmr/t1/notes", "wmr/other/pose"]
        pubs = {k: publisher(zenoh_client, k) for k in keys}
        wait_for(lambda: all(matched(p) for k, p in pubs.items() if "/t1/" in k), what="recorder subscription")
        sent: dict[str, list[bytes]] = {k: [] for k in keys}

        def put(key: str, payload: bytes) -> None:
            pubs[key].put(payload)
            sent[key].append(payload)

        t_first = time.time_ns()
        for i in range(100):  # 360 messages on 5 recorded keys, interleaved
            for key, kind in typed.items():
                put(key, encode(make_message(kind, i)))
            if i % 2 == 0:
                put("wmr/t1/custom/probe", json.dumps({"stamp": time.time(), "n": i}).encode())
            if i % 10 == 0:
                put("wmr/t1/notes", json.dumps({"text": f"note {i}"}).encode())
                put("wmr/other/pose", encode(make_message(PoseMsg, i)))  # another robot: not recorded
            if i % 20 == 0:
                await asyncio.sleep(0.01)
        expected = sum(len(v) for k, v in sent.items() if "/t1/" in k)
        wait_for(lambda: rec.messages >= expected, what=f"{expected} messages recorded")
        time.sleep(0.1)
        t_last = time.time_ns()
        stats = rec.close()
        assert rec.close() == stats  # twice is fine
    finally:
        session.close()

    recorded = {k: v for k, v in sent.items() if "/t1/" in k}
    assert stats == {k: len(v) for k, v in recorded.items()}
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(recorded)
        for topic, ch in channels.items():
            assert ch.message_encoding == "json"
            assert summary.statistics.channel_message_counts[ch.id] == len(recorded[topic])
            if topic in typed:
                sch = summary.schemas[ch.schema_id]
                assert (sch.encoding, sch.name) == ("jsonschema", typed[topic].__name__)
                js = json.loads(sch.data)
                assert js["type"] == "object" and "stamp" in js["properties"]  # self-contained root object
            else:
                assert ch.schema_id == 0
        got: dict[str, list[bytes]] = {k: [] for k in recorded}
        for _, ch, msg in reader.iter_messages(log_time_order=False):
            got[ch.topic].append(msg.data)
            assert t_first <= msg.log_time <= t_last
            if ch.topic in typed:
                decoded = decode(typed[ch.topic], msg.data)
                assert type(decoded) is typed[ch.topic]
                assert msg.publish_time == ns(decoded.stamp)  # type: ignore[attr-defined]
            elif ch.topic.endswith("probe"):
                assert msg.publish_time == ns(json.loads(msg.data)["stamp"])
            else:  # no stamp: publish_time is the receive time
                assert msg.publish_time == msg.log_time
    assert got == recorded  # every payload, in order per key
    assert [d for _, _, d in read_mcap(path)] == [d for _, _, d in sorted_by_file(path)]


def sorted_by_file(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def test_read_mcap_stops_cleanly_at_any_cut_and_rejects_damage(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    payloads = [encode(PoseMsg(stamp=1.0 + i, seq=i, source="cut-test")) for i in range(60)]
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start()
        ch = w.register_channel("wmr/x/pose", "json", w.register_schema("PoseMsg", "jsonschema", b"{}"))
        for i, p in enumerate(payloads):
            w.add_message(ch, log_time=i, data=p, publish_time=i)
            if i % 10 == 9:
                w.flush()  # one chunk per 10 messages, as the recorder's periodic sync does
        w.finish()
    data = path.read_bytes()
    assert [d for _, _, d in read_mcap(path)] == payloads
    cut = tmp_path / "cut.mcap"
    for n in range(0, len(data), 23):
        cut.write_bytes(data[:n])
        got = [d for _, _, d in read_mcap(cut)]
        assert got == payloads[: len(got)], n
    cut.write_bytes(data[: len(data) // 2])
    assert 10 <= len(read_mcap(cut)) < 60
    for n in (len(data) // 3, len(data) // 2, len(data) - 1, len(data)):  # cut mid-record, and finished
        cut.write_bytes(data[:n])
        want = [d for _, _, d in read_mcap(cut)]
        fixed = tmp_path / f"fixed-{n}.mcap"
        r = recover(cut, fixed)
        assert (r.messages, r.channels, r.truncated) == (len(want), 1, n < len(data)), n
        with fixed.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            assert summary.statistics.message_count == len(want)
            assert [m.data for _, _, m in reader.iter_messages()] == want
            assert [s.data for s in summary.schemas.values()] == [b"{}"]

    bad = bytearray(data)
    i = data.index(b"cut-test", len(data) // 3)
    bad[i] ^= 0xFF  # inside a chunk: its CRC no longer matches
    cut.write_bytes(bytes(bad))
    with pytest.raises(ConfigError, match="corrupt"):
        read_mcap(cut)
    r = recover(cut, tmp_path / "salvaged.mcap")  # --recover keeps what came before the damage
    assert r.truncated and "damaged record" in r.damage and 10 <= r.messages < 60
    assert [d for _, _, d in read_mcap(tmp_path / "salvaged.mcap")] == payloads[: r.messages]
    with pytest.raises(ConfigError, match="already exists"):
        recover(cut, tmp_path / "salvaged.mcap")
    with pytest.raises(ConfigError, match="is the input"):
        recover(cut, cut, overwrite=True)
    cut.write_bytes(b"definitely not an mcap file")
    with pytest.raises(ConfigError, match="not an MCAP file"):
        read_mcap(cut)
    with pytest.raises(ConfigError, match="not an MCAP file"):
        recover(cut, tmp_path / "nothing.mcap")
    assert not (tmp_path / "nothing.mcap").exists()
    assert not list(tmp_path.glob(".*partial"))


def test_exceptions_still_finish_the_file(zenoh_client: Any, tmp_path: Path) -> None:
    path = tmp_path / "boom.mcap"
    with pytest.raises(RuntimeError, match="boom"), Recorder(path, "ex") as rec:
        rec.attach(zenoh_client)  # the session's own puts reach its own subscribers
        for i in range(20):
            zenoh_client.put("wmr/ex/pose", encode(PoseMsg(stamp=1.0 + i, seq=i)))
        wait_for(lambda: rec.messages == 20, what="20 messages recorded")
        raise RuntimeError("boom")
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == 20

    path = tmp_path / "disk-full.mcap"
    rec = Recorder(path, "ex")
    real_add = rec._writer.add_message
    calls: list[int] = []

    def failing_add(*args: Any, **kw: Any) -> None:
        calls.append(1)
        if len(calls) > 5:
            raise OSError(28, "No space left on device")
        real_add(*args, **kw)

    rec._writer.add_message = failing_add  # type: ignore[method-assign]
    rec.attach(zenoh_client)
    for i in range(20):
        zenoh_client.put("wmr/ex/pose", encode(PoseMsg(stamp=1.0 + i, seq=i)))
    wait_for(lambda: rec.error is not None, what="the writer to fail")
    with pytest.raises(OSError, match="No space"):
        rec.close()
    with path.open("rb") as f:  # finished anyway, with what was written before the failure
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == 5


@pytest.mark.parametrize("by_size", [False, True], ids=["every-sync", "big-backlog"])
def test_the_file_is_a_complete_mcap_after_every_sync(
    zenoh_client: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, by_size: bool
) -> None:
    """What a kill -9 would leave at any moment opens with make_reader. ``big-backlog``: no
    timed sync during the test, closed chunks written because too many bytes waited."""
    path = tmp_path / "live.mcap"
    if by_size:
        monkeypatch.setattr(recording, "COMMIT_BYTES", 300)
        rec = Recorder(path, "sy", flush_interval=60.0, chunk_size=500)
    else:
        rec = Recorder(path, "sy", flush_interval=0.05)
    try:
        rec.attach(zenoh_client)
        seen = 0
        for round_ in range(5):
            for i in range(20):
                zenoh_client.put("wmr/sy/pose", encode(PoseMsg(stamp=1.0 + i, seq=20 * round_ + i, source="x" * 100)))
            want = 20 * (round_ + 1)
            wait_for(lambda: rec.messages == want, what=f"{want} messages recorded")  # noqa: B023 - called at once
            time.sleep(0.2)  # a few syncs
            snapshot = tmp_path / f"snap{round_}.mcap"
            snapshot.write_bytes(path.read_bytes())  # what a kill -9 now would leave
            with snapshot.open("rb") as f:
                reader = make_reader(f)
                assert reader.get_summary() is None
                seqs = [decode(PoseMsg, m.data).seq for _, _, m in reader.iter_messages()]
            assert seqs == list(range(len(seqs))) and seen < len(seqs) <= want, (seqs, want)
            assert by_size or len(seqs) == want
            seen = len(seqs)
    finally:
        rec.close()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == 100


def test_recover_usage_errors(tmp_path: Path, wmr: WmrRunner) -> None:
    for args, needle in [
        (["--recover", "a.mcap"], "expected 2 arguments"),
        (["--recover", "a.mcap", "b.mcap", "--out", "c.mcap"], "no --out"),
        ([], "--out FILE.mcap is required"),
    ]:
        r = wmr("record", *args)
        assert r.returncode == 2 and needle in r.stderr, (args, r.stderr)
    r = wmr("record", "--recover", "missing.mcap", "out.mcap")
    assert r.returncode == 2 and "cannot read missing.mcap" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "out.mcap").exists()


def test_kill_9_loses_at_most_the_last_second(
    zenoh_router: str, zenoh_client: Any, tmp_path: Path, wmr: WmrRunner
) -> None:
    out = tmp_path / "killed.mcap"
    proc = popen_wmr("record", "--out", str(out), "--robot", "dur", "--connect", zenoh_router, cwd=tmp_path)
    try:
        pub = publisher(zenoh_client, "wmr/dur/pose")
        wait_for(lambda: matched(pub), proc=proc, what="wmr record to subscribe")
        sent: list[tuple[float, bytes]] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5:
            payload = encode(PoseMsg(stamp=time.time(), seq=len(sent)))
            pub.put(payload)
            sent.append((time.monotonic(), payload))
            time.sleep(0.005)
        t_kill = time.monotonic()
        proc.kill()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    got = [d for _, _, d in read_mcap(out)]
    assert got == [p for _, p in sent[: len(got)]]  # a prefix, in order, nothing invented
    must_have = sum(1 for t, _ in sent if t < t_kill - 1.0)
    assert len(got) >= must_have > 100, (len(got), must_have, len(sent))

    # What the kill left is a complete MCAP without a summary: the mcap library's default
    # reader (what Foxglove-like tools do: footer first) reads it as it is ...
    assert out.read_bytes().endswith(MCAP_MAGIC)
    with out.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is None  # never finished: no index
        assert [m.data for _, _, m in reader.iter_messages(log_time_order=False)] == got

    # ... and `wmr record --recover` rewrites it into a finished, indexed one.
    r = wmr("record", "--recover", str(out), "fixed.mcap")
    assert r.returncode == 0, r.stderr
    assert f"recovered fixed.mcap: {len(got)} messages on 1 channels" in r.stdout, r.stdout
    with (tmp_path / "fixed.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(got) and summary.chunk_indexes
        assert {s.name for s in summary.schemas.values()} == {"PoseMsg"}
        assert [m.data for _, _, m in reader.iter_messages()] == got
        assert {md.name for md in reader.iter_metadata()} == {"wmr"}


def test_ctrl_c_and_duration_finish_the_file(
    zenoh_router: str, zenoh_client: Any, tmp_path: Path, wmr: WmrRunner
) -> None:
    out = tmp_path / "intr.mcap"
    proc = popen_wmr("record", "--out", str(out), "--robot", "intr", "--connect", zenoh_router, cwd=tmp_path)
    try:
        pose, custom = publisher(zenoh_client, "wmr/intr/pose"), publisher(zenoh_client, "wmr/intr/custom")
        wait_for(lambda: matched(pose), proc=proc, what="wmr record to subscribe")
        for i in range(50):
            pose.put(encode(PoseMsg(stamp=time.time(), seq=i)))
            if i < 20:
                custom.put(b'{"anything": [1, 2, 3]}')
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "70 messages on 2 channels" in stdout and "wmr/intr/custom" in stdout, stdout
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 70

    r = wmr("record", "--out", "d.mcap", "--robot", "nobody", "--duration-s", "0.3", "--connect", zenoh_router)
    assert r.returncode == 0, r.stderr
    assert "0 messages" in r.stdout
    assert (tmp_path / "d.mcap").read_bytes().endswith(MCAP_MAGIC)
    again = wmr("record", "--out", "d.mcap", "--duration-s", "0.3", "--connect", zenoh_router)
    assert again.returncode == 2 and "already exists" in again.stderr, again.stderr
    assert len(again.stderr.strip().splitlines()) == 1


def test_replay_republishes_in_order_at_speed(zenoh_router: str, zenoh_client: Any, tmp_path: Path) -> None:
    path = tmp_path / "short.mcap"
    session = open_session(zenoh_router)
    try:
        rec = Recorder(path, "rp")
        rec.attach(session)  # a plain session works too
        pubs = {k: publisher(zenoh_client, f"wmr/rp/{k}") for k in ("pose", "wheels/state", "custom/x")}
        wait_for(lambda: all(matched(p) for p in pubs.values()), what="recorder subscription")
        order: list[tuple[str, bytes]] = []
        for i in range(40):
            key = "custom/x" if i % 5 == 4 else ("pose" if i % 2 else "wheels/state")
            payload = (
                b'{"i": %d}' % i if key == "custom/x" else encode(make_message(PoseMsg if i % 2 else WheelState, i))
            )
            pubs[key].put(payload)
            order.append((key, payload))
            time.sleep(0.025)
        wait_for(lambda: rec.messages >= 40, what="40 messages recorded")
        rec.close()
    finally:
        session.close()
    recorded = read_mcap(path)
    span = (recorded[-1][1] - recorded[0][1]) / 1e9
    assert [(t, d) for t, _, d in recorded] == [(f"wmr/rp/{k}", p) for k, p in order]

    received: list[tuple[str, bytes, float]] = []

    def on_sample(s: zenoh.Sample) -> None:
        received.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic()))

    sub = zenoh_client.declare_subscriber("wmr/rp2/**", on_sample)
    try:
        r = subprocess.run(
            wmr_command("replay", str(path), "--speed", "2", "--robot", "rp2", "--connect", zenoh_router),
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert "replayed 40 messages" in r.stdout
        wait_for(lambda: len(received) >= 40, timeout=3, what="40 replayed messages")
    finally:
        sub.undeclare()
    assert [(k, p) for k, p, _ in received] == [(f"wmr/rp2/{k}", p) for k, p in order]
    took = received[-1][2] - received[0][2]
    assert 0.7 * span / 2 < took < 1.3 * span / 2 + 0.05, (took, span)


def test_replay_bad_file_is_a_one_line_error(tmp_path: Path, wmr: WmrRunner) -> None:
    (tmp_path / "bad.mcap").write_bytes(b"PK\x03\x04 this is a zip, not a recording")
    with (tmp_path / "empty.mcap").open("wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    for name, needle in [("bad.mcap", "not an MCAP file"), ("missing.mcap", "cannot read"), ("empty.mcap", "no JSON")]:
        r = wmr("replay", name)
        assert r.returncode == 2, (name, r.returncode, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "error" in lines[0] and needle in lines[0], (name, r.stderr)
        assert "Traceback" not in r.stderr and r.stdout == ""
    r = wmr("replay", "bad.mcap", "--speed", "0")
    assert r.returncode == 2 and "--speed" in r.stderr

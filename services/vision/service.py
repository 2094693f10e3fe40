"""``wmr vision``: the overhead-camera tracker. Frames in, :class:`~wmr.messages.PoseMsg` out.

Sources: ``zenoh`` (the simulated camera's frames on ``wmr/<robot>/camera/frame``, or
``zenoh:KEY`` for another key), a camera device (``0``, ``/dev/video2``), a video file, an
RTSP/HTTP URL, or a folder of images. With ``--out poses.csv`` it runs offline (no zenoh)
and writes one row per frame; add ``--publish`` to also publish while writing.

Poses go to ``wmr/<robot>/<pose-key>`` (default ``pose``), stamped with the frame's capture
time, ``source = "vision"``; a frame without the marker (or with an implausible jump) gives
``marker_lost = true`` and quality 0. The tracker works on the newest frame only: frames that
arrive while it is busy are dropped (and counted), never queued.

Every 2 s it publishes ``vision/stats``: the pose rate, the capture-to-publish latency and,
while the marker stands still, the spread of its poses (the camera's noise). Its log prints
them every 10 s as the ``wmr tune`` flags that simulate this camera. Offline, the summary
gives the spread of a recording of a static marker.

Its settings (file, environment, flags) are :class:`~services.vision.config.VisionConfig`'s;
the tracker fitted to the frames is :class:`~services.vision.tracking.Tracking`.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import cv2
import zenoh

from services.common.node import Node, add_zenoh_args, run_service, zenoh_settings_from_args
from services.vision.calibration_files import SIM_CALIBRATION, load_camera
from services.vision.config import VISION_SETTINGS, VisionConfig, vision_config
from services.vision.frame_sources import Frame, kind_of, open_source
from services.vision.frame_wire import FrameError, decode_frame
from services.vision.tracking import CsvOut, Tracking
from wmr import keys
from wmr.conversions import pose_to_msg
from wmr.errors import ConfigError
from wmr.messages import CameraStats, PoseMsg, decode, encode
from wmr.sensing import CameraSpread, PoseSpread
from wmr.types import Pose
from wmr.vision.tracker import MarkerTracker, Measurement, TrackerConfig

LOST = Pose(math.nan, math.nan, math.nan)  #: what a frame whose figures are not finite publishes
log = logging.getLogger("wmr.vision")
STATS_EVERY_S = 10.0  #: how often the log line comes
CAMERA_STATS_EVERY_S = 2.0  #: how often vision/stats is published


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr vision",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="ArUco tracker: the pose of the robot's marker on the floor, from a camera, a recording "
        "or the simulated camera.",
        epilog=(
            "examples:\n"
            "  wmr vision                                   # simulated camera frames -> wmr/sim/pose\n"
            "  wmr vision --source 0 --calibration cam.yaml # USB camera 0 -> wmr/<robot>/pose\n"
            "  wmr vision --source run.mp4 --calibration cam.yaml --marker-id 3 --out poses.csv\n"
            "\n" + keys.epilog("vision") + "  (camera/frame with --source zenoh; pose on --pose-key)\n"
            "csv columns: t, x, y, theta, marker_id, quality (x, y, theta empty and quality 0 when lost;\n"
            "marker_id -1 when the marker was not seen)\n"
        ),
    )
    VISION_SETTINGS.add_to(p)
    add_zenoh_args(p)
    return p


def resolve_calibration(c: VisionConfig) -> str:
    """--calibration, or 'sim' for the simulated camera's zenoh frames; a camera or a recording
    needs its own calibration (the simulated camera's would give wrong poses, silently)."""
    if c.calibration:
        return str(c.calibration)
    if kind_of(c.source) == "zenoh":
        return SIM_CALIBRATION
    raise ConfigError(
        f"--source {c.source}: --calibration cam.yaml (from `wmr calibrate`) is needed for a real camera or "
        "a recording; --calibration sim only if these are the simulated camera's frames"
    )


def check_pose_key(suffix: str) -> str:
    """``--pose-key``: a key of the table (:mod:`wmr.keys`) that carries poses."""
    pose_keys = [k.suffix for k in keys.KEYS if k.kind == "pub" and k.schema is PoseMsg]
    if suffix not in pose_keys:
        raise ConfigError(
            f"--pose-key {suffix}: not a pose key of the key table (wmr keys); known: {', '.join(pose_keys)}"
        )
    return suffix


def run_offline(c: VisionConfig, cfg: TrackerConfig) -> int:
    assert c.calibration is not None and c.out is not None, "main() resolves both first"
    src = open_source(c.source, c.folder_rate_hz, c.latency_s)
    tracking = Tracking(c.calibration, cfg, lambda text: print(f"wmr vision: note: {text}", file=sys.stderr))
    out = CsvOut(c.out)
    n = lost = 0
    reasons: dict[str, int] = {}
    spread = PoseSpread(window_s=math.inf)
    t0 = time.perf_counter()
    warned = False
    try:
        for f in src.frames():
            m = tracking.process(f.image, f.stamp)
            if m.lost and m.reason.startswith("frame is") and not warned:
                print(f"wmr vision: warning: {m.reason}", file=sys.stderr)
                warned = True
            out.write(m)
            n += 1
            if not m.lost:
                spread.add(m.stamp, m.stamp, m.x, m.y, m.theta)
            if m.lost:
                lost += 1
                reasons[m.reason] = reasons.get(m.reason, 0) + 1
            if c.max_frames and n >= c.max_frames:
                break
    except KeyboardInterrupt:
        print("wmr vision: interrupted; the rows so far are kept", file=sys.stderr)
    finally:
        out.close()
        src.close()
    dt = time.perf_counter() - t0
    why = ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items()))
    print(
        f"{n} frames, {n - lost} poses, {lost} lost{f' ({why})' if why else ''}; "
        f"{n / max(dt, 1e-9):.1f} frames/s; wrote {c.out}"
    )
    sp = spread.spread(math.inf)
    if sp.static:
        print(
            f"the marker stood still: pose noise {1000 * sp.noise_m:.3f} mm / {sp.noise_rad:.5f} rad (std), "
            f"for wmr tune --pose-noise-m {sp.noise_m:.6f} --pose-noise-rad {sp.noise_rad:.5f}"
        )
    return 0


@dataclass
class Service:
    """The live tracker on a zenoh node."""

    node: Node
    config: VisionConfig
    tracking: Tracking
    out: CsvOut | None = None
    seq: int = 0
    dropped: int = 0
    bad: int = 0
    latest: tuple[Any, float] | None = None  #: (payload bytes or Frame, arrival) waiting to be processed
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    latencies: list[float] = field(default_factory=list)
    published: int = 0
    lost: int = 0
    put: Callable[[bytes], None] | None = None
    put_stats: Callable[[Any], None] | None = None
    spread: PoseSpread = field(default_factory=PoseSpread)

    def offer(self, item: Any) -> None:
        """On the loop: keep only the newest frame."""
        if self.latest is not None:
            self.dropped += 1
        self.latest = (item, time.time())
        self.wake.set()

    def work(self, item: Any) -> Measurement | None:
        """In a worker thread: decode (zenoh) and track one frame."""
        if isinstance(item, Frame):
            return self.tracking.process(item.image, item.stamp)
        try:
            header, img = decode_frame(item)
        except FrameError as exc:
            self.bad += 1
            if self.bad <= 5 or self.bad % 1000 == 0:
                log.warning("rejected frame (%d so far): %s", self.bad, exc)
            return None
        return self.tracking.process(img, header.stamp)

    def publish(self, m: Measurement) -> None:
        self.seq += 1
        ok = all(math.isfinite(v) for v in (m.x, m.y, m.theta, m.quality)) and m.stamp >= 0
        pose = pose_to_msg(
            Pose(m.x, m.y, m.theta) if ok else LOST,  # a pose that is not finite goes as lost, at 0
            stamp=m.stamp if math.isfinite(m.stamp) and m.stamp >= 0 else 0.0,
            seq=self.seq,
            quality=min(max(m.quality, 0.0), 1.0) if ok else 0.0,
            marker_lost=m.lost,
            source="vision",
        )
        data = encode(pose)
        try:
            decode(PoseMsg, data)  # the receivers' bounds (a frame stamped in the year 3000, x = 1e9 m)
        except ValueError as exc:
            self.bad += 1
            if self.bad <= 5 or self.bad % 1000 == 0:
                log.warning("pose not published (%d bad so far): %s", self.bad, exc)
            return
        if self.put is not None:
            self.put(data)
        self.published += 1
        self.lost += pose.marker_lost
        now = time.time()
        self.latencies.append(now - m.stamp)
        if not pose.marker_lost:
            self.spread.add(pose.stamp, now, pose.x, pose.y, pose.theta)

    def camera_stats(self) -> CameraSpread:
        """The figures over the spread's window, published as vision/stats."""
        sp = self.spread.spread(time.time())
        if self.put_stats is not None:
            fin = lambda v: v if math.isfinite(v) else 0.0  # noqa: E731 - the wire carries no NaN
            self.put_stats(
                CameraStats(
                    stamp=time.time(), poses=sp.poses, rate_hz=fin(sp.rate_hz), latency=max(fin(sp.latency_s), 0.0),
                    latency_p95=max(fin(sp.latency_p95_s), 0.0), static=sp.static, noise_m=fin(sp.noise_m),
                    noise_rad=fin(sp.noise_rad), window=self.spread.window_s,
                )
            )  # fmt: skip
        return sp

    async def run(self) -> None:
        last_stats = last_camera = time.monotonic()
        n = 0
        while True:
            await self.wake.wait()
            self.wake.clear()
            if self.latest is None:
                continue
            item, _ = self.latest
            self.latest = None
            try:
                m = await asyncio.to_thread(self.work, item)
            except Exception as exc:  # a frame that breaks the tracker costs that frame, not the service
                self.bad += 1
                if self.bad <= 5 or self.bad % 1000 == 0:
                    log.exception("frame dropped (%d bad so far): %s", self.bad, exc)
                continue
            if m is None:
                continue
            self.publish(m)
            if self.out is not None:
                self.out.write(m)
            n += 1
            if self.config.max_frames and n >= self.config.max_frames:
                return
            now = time.monotonic()
            if now - last_camera >= CAMERA_STATS_EVERY_S:
                sp = self.camera_stats()
                last_camera = now
                if now - last_stats >= STATS_EVERY_S:
                    self.log_stats(now - last_stats, sp)
                    last_stats = now

    def log_stats(self, span: float, sp: CameraSpread) -> None:
        lat = sorted(self.latencies) or [0.0]
        c = self.tracking.counts
        log.info(
            "%.1f poses/s, %d lost, %d jumps rejected, %d frames dropped (busy), %d bad frames; "
            "capture-to-publish latency median %.1f ms, max %.1f ms",
            self.published / span,
            self.lost,
            c.get("jumps", 0),
            self.dropped,
            self.bad,
            1000 * lat[len(lat) // 2],
            1000 * lat[-1],
        )
        self.latencies.clear()
        self.published = self.lost = 0
        if sp.static:
            log.info(
                "marker static for %.0f s: pose noise %.3f mm / %.5f rad (std); to simulate this camera: "
                "wmr tune --camera-hz %.0f --pose-latency-s %.3f --pose-noise-m %.6f --pose-noise-rad %.5f",
                self.spread.window_s, 1000 * sp.noise_m, sp.noise_rad, sp.rate_hz, sp.latency_s, sp.noise_m,
                sp.noise_rad,
            )  # fmt: skip


def _pace(frames: Iterator[Frame], live: bool) -> Iterator[Frame]:
    """A recording replayed in real time with epoch stamps (live sources pass through)."""
    if live:
        yield from frames
        return
    start = time.time()
    for f in frames:
        due = start + f.stamp
        delay = due - time.time()
        if delay > 0:
            time.sleep(delay)
        yield Frame(f.image, due, f.seq, f.name)


async def serve_vision(node: Node, c: VisionConfig, cfg: TrackerConfig) -> None:
    assert c.calibration is not None, "main() resolves it first"
    tracking = Tracking(c.calibration, cfg)
    svc = Service(node, c, tracking, CsvOut(c.out) if c.out else None)
    pose_key = node.key(c.pose_key)
    pub = node.raw_publisher(
        c.pose_key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP
    )
    svc.put = pub.put
    svc.put_stats = node.publisher("vision/stats")
    stop_reader = threading.Event()
    reader: threading.Thread | None = None
    if kind_of(c.source) == "zenoh":

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: hand over and return
            node.hand_over(svc.offer, sample.payload.to_bytes())

        key = node.raw_subscriber("camera/frame", on_sample, key=c.source.partition(":")[2] or None)
        log.info("tracking %s id %d on frames from %s -> %s", cfg.dictionary, cfg.marker_id, key, pose_key)
    else:
        src = open_source(c.source, c.folder_rate_hz, c.latency_s)

        def read() -> None:
            try:
                for f in _pace(src.frames(), src.live):
                    if stop_reader.is_set():
                        break
                    node.hand_over(svc.offer, f)
            finally:
                src.close()
                log.info("source %s: no more frames", c.source)

        reader = threading.Thread(target=read, name="source", daemon=True)
        reader.start()
        log.info("tracking %s id %d on %s -> %s", cfg.dictionary, cfg.marker_id, c.source, pose_key)
    try:
        await svc.run()
    finally:
        stop_reader.set()
        if svc.out is not None:
            svc.out.close()


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        c = vision_config(a)
        cfg = c.tracker
        check_pose_key(c.pose_key)
        cv2.setNumThreads(c.threads)
        size = None
        if kind_of(c.source) != "zenoh":
            src = open_source(c.source, c.folder_rate_hz, c.latency_s)  # an unreadable source fails here, clearly
            size = src.first_size()
            src.close()
        calibration = resolve_calibration(c)
        c = dataclasses.replace(c, calibration=calibration)
        if calibration != SIM_CALIBRATION:
            cam = load_camera(calibration)  # a bad calibration fails here
            MarkerTracker(cam if size is None else cam.for_frames(*size), cfg)  # so does one for other frames
        if c.out and not c.publish:
            if kind_of(c.source) == "zenoh":
                raise ConfigError(
                    "--out without --publish runs offline: give a file, folder, device or URL "
                    "as --source (or add --publish to track zenoh frames and write the CSV)"
                )
            return run_offline(c, cfg)
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr vision: error: {exc}", file=sys.stderr)
        return 2

    async def body(node: Node) -> None:
        await serve_vision(node, c, cfg)

    return run_service("vision", a.robot, settings, body, a.log_level)

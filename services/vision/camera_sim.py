"""``wmr camera-sim``: the overhead camera of the simulated stack, as its own process.

Subscribes ``wmr/<robot>/sim/truth`` (100 Hz), and at ``--rate-hz`` renders what the calibrated
camera sees at the truth sample where a frame is due (so frame times sit on the truth's
10 ms grid, about one frame period apart; nothing waits for a later sample): the floor, the robot's
top plate with its ArUco marker at ``--marker-height-m``, optical blur, sensor noise and, with
``--exposure-s``, motion blur. Publishes each frame on ``wmr/<robot>/camera/frame`` (see
:mod:`services.vision.frame_wire`), stamped at mid-exposure. ``wmr vision`` turns them into poses,
so the simulated stack runs the same tracker as the real one.

Rendering runs in a worker thread, one frame at a time, and always at the newest truth
sample: frames that fall due while it is busy are dropped and counted, never queued, so on a
loaded machine the frame rate drops but the latency stays bounded (as a real camera's does).

Its settings (file, environment, flags) are :class:`~services.vision.config.CameraSimConfig`'s.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
import time
from collections import deque

import cv2
import zenoh

from services.common.node import Node, add_zenoh_args, run_service, zenoh_settings_from_args
from services.vision.calibration_files import load_camera
from services.vision.config import CAMERA_SIM_SETTINGS, CameraSimConfig, camera_sim_config
from services.vision.frame_wire import encode_frame, frame_key
from wmr import keys
from wmr.errors import ConfigError
from wmr.messages import SimTruth
from wmr.vision.render import SceneRenderer
from wmr.vision.tracker import TrackerConfig

log = logging.getLogger("wmr.camera_sim")
MAX_BEHIND_S = 0.5
JUMP_M = 0.05  #: between two truth samples: a reset, not motion


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr camera-sim",
        description="Render the simulated overhead camera's frames from sim/truth and publish them on camera/frame.",
        epilog=keys.epilog("camera-sim"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    CAMERA_SIM_SETTINGS.add_to(p)
    add_zenoh_args(p)
    return p


class CameraSim:
    def __init__(self, node: Node, cfg: CameraSimConfig, renderer: SceneRenderer) -> None:
        self.node = node
        self.cfg = cfg
        self.r = renderer
        self.period = 1.0 / cfg.rate_hz
        self.history: deque[SimTruth] = deque(maxlen=64)
        self.next_capture = 0.0
        self.due: SimTruth | None = None  #: the newest truth sample at which a frame is due
        self.wake = asyncio.Event()
        self.skipped = 0  #: frames that fell due while a render was still going
        self.seq = 0
        self.rendered = 0
        self.render_s = 0.0
        self.stats_at = time.monotonic()
        self.pub = node.raw_publisher(
            "camera/frame",
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.DROP,
        )

    def pose_at(self, t: float) -> tuple[float, float, float]:
        """The truth interpolated to time ``t`` (held at the ends)."""
        h = self.history
        if t <= h[0].stamp:
            return h[0].x, h[0].y, h[0].theta
        for i in range(len(h) - 1, 0, -1):
            a_, b_ = h[i - 1], h[i]  # older, newer
            if a_.stamp <= t <= b_.stamp:
                span = b_.stamp - a_.stamp
                f = 0.0 if span <= 0 else (t - a_.stamp) / span
                dth = (b_.theta - a_.theta + math.pi) % (2 * math.pi) - math.pi
                return a_.x + f * (b_.x - a_.x), a_.y + f * (b_.y - a_.y), a_.theta + f * dth
        n = h[-1]
        return n.x, n.y, n.theta

    def on_truth(self, m: SimTruth) -> None:
        h = self.history
        if h and (m.t_sim < h[-1].t_sim or math.hypot(m.x - h[-1].x, m.y - h[-1].y) > JUMP_M):
            h.clear()  # sim/reset: do not interpolate across it
        h.append(m)
        # A frame is due: capture it at this truth sample (exact, no waiting for the next one).
        if self.next_capture == 0.0 or m.stamp - self.next_capture > MAX_BEHIND_S:
            self.next_capture = m.stamp
        if m.stamp >= self.next_capture - 0.002:
            if self.due is not None:
                self.skipped += 1  # the renderer is still busy: this frame is never taken
            self.due = m
            self.wake.set()
            self.next_capture += self.period
            if self.next_capture <= m.stamp:
                self.next_capture = m.stamp + self.period

    async def run(self) -> None:
        """Render the frame that is due, at the newest truth sample, one at a time."""
        while True:
            await self.wake.wait()
            self.wake.clear()
            m, self.due = self.due, None
            if m is None or not self.history:
                continue
            newest = self.history[-1]
            if newest.stamp > m.stamp and newest.t_sim >= m.t_sim:
                m = newest  # samples came in since it fell due: show the newest
            poses = self.poses_for(m)
            t0 = time.perf_counter()
            img = await asyncio.to_thread(self.r.render, poses)
            self.seq += 1
            stamp = m.stamp - self.cfg.exposure_s / 2  # mid-exposure
            self.pub.put(encode_frame(img, stamp, self.seq, self.cfg.encoding, "sim-camera"))
            self.render_s += time.perf_counter() - t0
            self.rendered += 1
            self.log_stats()

    def poses_for(self, m: SimTruth) -> list[tuple[float, float, float]]:
        """The poses over the exposure that ends at truth sample ``m`` (the frame's content)."""
        e = self.cfg.exposure_s
        if e > 0:
            n = max(2, min(8, math.ceil(e / 0.004) + 1))
            return [self.pose_at(m.stamp - e + e * i / (n - 1)) for i in range(n)]
        return [(m.x, m.y, m.theta)]

    def log_stats(self) -> None:
        now = time.monotonic()
        if now - self.stats_at >= 10.0:
            log.info(
                "%.1f frames/s, %.1f ms per frame (render + publish), %d frames skipped while busy",
                self.rendered / (now - self.stats_at),
                1000 * self.render_s / max(self.rendered, 1),
                self.skipped,
            )
            self.stats_at, self.rendered, self.render_s, self.skipped = now, 0, 0.0, 0


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        cfg = camera_sim_config(a)
        cam = load_camera(cfg.calibration, cfg.width_px, cfg.height_px)
        TrackerConfig(dictionary=cfg.dictionary, marker_id=cfg.marker_id)  # validates the dictionary and id
        renderer = SceneRenderer(cam, cfg.scene, seed=cfg.seed)
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr camera-sim: error: {exc}", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)

    async def body(node: Node) -> None:
        sim = CameraSim(node, cfg, renderer)
        node.subscribe("sim/truth", SimTruth, sim.on_truth)
        log.info(
            "rendering %dx%d at %g Hz (blur %g px, noise %g, exposure %g s) -> %s",
            cam.width,
            cam.height,
            cfg.rate_hz,
            cfg.blur_px,
            cfg.noise,
            cfg.exposure_s,
            frame_key(node.robot),
        )
        await sim.run()

    return run_service("camera-sim", a.robot, settings, body, a.log_level)

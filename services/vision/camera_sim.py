"""``wmr camera-sim``: the overhead camera of the simulated stack, as its own process.

Subscribes ``wmr/<robot>/sim/truth`` (100 Hz), and at ``--rate`` renders what the calibrated
camera sees at the truth sample where a frame is due (so frame times sit on the truth's
10 ms grid, about one frame period apart; nothing waits for a later sample): the floor, the robot's
top plate with its ArUco marker at ``--marker-height``, optical blur, sensor noise and, with
``--exposure``, motion blur. Publishes each frame on ``wmr/<robot>/camera/frame`` (see
:mod:`services.vision.frame_wire`), stamped at mid-exposure. ``wmr vision`` turns them into poses,
so the simulated stack runs the same tracker as the real one.

Rendering runs in a worker thread, one frame at a time, and always at the newest truth
sample: frames that fall due while it is busy are dropped and counted, never queued, so on a
loaded machine the frame rate drops but the latency stays bounded (as a real camera's does).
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
from services.vision.calibration_files import SIM_CALIBRATION, load_camera
from services.vision.frame_wire import ENCODINGS, encode_frame, frame_key
from wmr.errors import ConfigError, require_non_negative, require_positive
from wmr.messages import SimTruth
from wmr.vision.render import SceneConfig, SceneRenderer
from wmr.vision.tracker import TrackerConfig

log = logging.getLogger("wmr.camera_sim")
MAX_BEHIND_S = 0.5
JUMP_M = 0.05  #: between two truth samples: a reset, not motion


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr camera-sim",
        description="Render the simulated overhead camera's frames from sim/truth and publish them on camera/frame.",
    )
    s, t = SceneConfig(), TrackerConfig()
    p.add_argument(
        "--calibration",
        default=SIM_CALIBRATION,
        help="OpenCV YAML with intrinsics and floor extrinsics (default 'sim': 2.5 m above the origin)",
    )
    p.add_argument("--width", type=int, default=1280, help="image width for --calibration sim (default 1280)")
    p.add_argument("--height", type=int, default=720, help="image height for --calibration sim (default 720)")
    p.add_argument("--rate", type=float, default=30.0, help="frames per second (default 30)")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure time for motion blur, s (default 0)")
    p.add_argument("--blur", type=float, default=s.blur_px, help=f"optical blur sigma, px (default {s.blur_px})")
    p.add_argument("--noise", type=float, default=s.noise, help=f"sensor noise std, grey levels (default {s.noise})")
    p.add_argument("--encoding", choices=ENCODINGS, default="mono8", help="frame encoding (default mono8, raw)")
    p.add_argument("--dictionary", default=t.dictionary, help=f"ArUco dictionary (default {t.dictionary})")
    p.add_argument("--marker-id", type=int, default=t.marker_id, help=f"marker id (default {t.marker_id})")
    p.add_argument("--marker-size", type=float, default=t.marker_size, help=f"marker side, m (default {t.marker_size})")
    p.add_argument(
        "--marker-height",
        type=float,
        default=t.marker_height,
        help=f"marker height above the floor, m (default {t.marker_height})",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    add_zenoh_args(p)
    return p


class CameraSim:
    def __init__(self, node: Node, a: argparse.Namespace, renderer: SceneRenderer) -> None:
        self.node = node
        self.a = a
        self.r = renderer
        self.period = 1.0 / a.rate
        self.history: deque[SimTruth] = deque(maxlen=64)
        self.next_capture = 0.0
        self.due: SimTruth | None = None  #: the newest truth sample at which a frame is due
        self.wake = asyncio.Event()
        self.skipped = 0  #: frames that fell due while a render was still going
        self.seq = 0
        self.rendered = 0
        self.render_s = 0.0
        self.stats_at = time.monotonic()
        self.pub = node.session.declare_publisher(
            frame_key(node.robot),
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        node._keep.append(self.pub)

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
            self.pub.put(encode_frame(img, m.stamp - self.a.exposure / 2, self.seq, self.a.encoding, "sim-camera"))
            self.render_s += time.perf_counter() - t0
            self.rendered += 1
            self.log_stats()

    def poses_for(self, m: SimTruth) -> list[tuple[float, float, float]]:
        """The poses over the exposure that ends at truth sample ``m`` (the frame's content)."""
        e = self.a.exposure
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
        require_positive("--rate", a.rate)
        require_non_negative("--exposure", a.exposure)
        if a.exposure >= 1.0 / a.rate:
            raise ConfigError(f"--exposure ({a.exposure} s) must be shorter than the frame period ({1 / a.rate:.4f} s)")
        cam = load_camera(a.calibration, a.width, a.height)
        scene = SceneConfig(
            dictionary=a.dictionary,
            marker_id=a.marker_id,
            marker_size=a.marker_size,
            marker_height=a.marker_height,
            blur_px=a.blur,
            noise=a.noise,
        )
        TrackerConfig(dictionary=a.dictionary, marker_id=a.marker_id)  # validates the dictionary and id
        renderer = SceneRenderer(cam, scene, seed=a.seed)
        settings = zenoh_settings_from_args(a)
    except ConfigError as exc:
        print(f"wmr camera-sim: error: {exc}", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)

    async def body(node: Node) -> None:
        sim = CameraSim(node, a, renderer)
        node.subscribe("sim/truth", SimTruth, sim.on_truth)
        log.info(
            "rendering %dx%d at %g Hz (blur %g px, noise %g, exposure %g s) -> %s",
            cam.width,
            cam.height,
            a.rate,
            a.blur,
            a.noise,
            a.exposure,
            frame_key(node.robot),
        )
        await sim.run()

    return run_service("camera-sim", a.robot, settings, body, a.log_level)

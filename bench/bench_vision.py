"""Vision figures on rendered frames with known truth, one core (``cv2.setNumThreads(1)``):

* accuracy of the pose pipeline at 1280x720 and 640x480 (median and p95 of the position and
  yaw errors) on frames along the paper's circle with random headings;
* frames per second of the whole pose pipeline (detection in the window around the last
  sighting, edge refinement, floor-plane pose, checks) and of the same pipeline searching the
  whole frame, next to bare ``ArucoDetector.detectMarkers`` on the same frames in the same run.

``python bench/bench_vision.py [--frames N] [--closed-loop]`` writes bench/results/vision.json;
``--closed-loop`` adds the A/B through zenoh (wmr camera-ab, cli/camera_ab.py, about 2 minutes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from wmr.vision.camera import default_camera
from wmr.vision.render import SceneConfig, SceneRenderer
from wmr.vision.tracker import MarkerTracker, TrackerConfig, make_detector, wrap


def frames_along_circle(
    w: int, h: int, n: int, seed: int = 0
) -> tuple[list[np.ndarray], list[tuple[float, float, float]]]:
    cam = default_camera(w, h)
    r = SceneRenderer(cam, SceneConfig(), seed=seed)
    rng = np.random.default_rng(seed)
    poses, imgs = [], []
    for k in range(n):
        a = 2 * math.pi * k / n
        rad = 1.0 + 0.01 * rng.standard_normal()
        p = (rad * math.cos(a), rad * math.sin(a), wrap(a + math.pi / 2 + 0.3 * math.sin(3 * a)))
        poses.append(p)
        imgs.append(r.render([p]))
    return imgs, poses


def timed(fn: object, imgs: list[np.ndarray], repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for k, img in enumerate(imgs):
            fn(img, k)  # type: ignore[operator]
        best = min(best, time.perf_counter() - t0)
    return len(imgs) / best


def bench_resolution(w: int, h: int, n: int, repeat: int) -> dict[str, object]:
    imgs, poses = frames_along_circle(w, h, n)
    cam = default_camera(w, h)
    cfg = TrackerConfig()
    tracker = MarkerTracker(cam, cfg)
    bare = make_detector(cfg, tracker.marker_px)
    full = MarkerTracker(cam, TrackerConfig(roi=False))
    # accuracy (the pipeline as it runs: window search, jump checks)
    ep, ey, lost = [], [], 0
    for k, (img, (x, y, th)) in enumerate(zip(imgs, poses, strict=True)):
        m = tracker.process(img, k / 30)
        if m.lost:
            lost += 1
            continue
        ep.append(math.hypot(m.x - x, m.y - y))
        ey.append(abs(wrap(m.theta - th)))
    ep_mm, ey_deg = 1000 * np.array(ep), np.degrees(ey)
    # speed, interleaved in the same run
    fps_bare = timed(lambda img, k: bare.detectMarkers(img), imgs, repeat)
    tracker.reset()
    fps_pipe = timed(lambda img, k: tracker.process(img, k / 30), imgs, repeat)
    fps_full = timed(lambda img, k: full.process(img, k / 30), imgs, repeat)
    fps_bare2 = timed(lambda img, k: bare.detectMarkers(img), imgs, repeat)
    fps_bare = max(fps_bare, fps_bare2)
    return {
        "frames": n,
        "lost": lost,
        "position_error_mm": {
            "median": float(np.median(ep_mm)),
            "p95": float(np.percentile(ep_mm, 95)),
            "max": float(ep_mm.max()),
        },
        "yaw_error_deg": {
            "median": float(np.median(ey_deg)),
            "p95": float(np.percentile(ey_deg, 95)),
            "max": float(ey_deg.max()),
        },
        "fps_bare_detectMarkers": fps_bare,
        "fps_pipeline": fps_pipe,
        "fps_pipeline_full_frame": fps_full,
        "pipeline_over_bare": fps_pipe / fps_bare,
        "full_frame_pipeline_over_bare": fps_full / fps_bare,
        "marker_px": tracker.marker_px,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--closed-loop", action="store_true", help="also the closed-loop A/B through zenoh")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "vision.json")
    a = p.parse_args()
    cv2.setNumThreads(1)
    res: dict[str, object] = {"opencv": cv2.__version__, "threads": 1}
    for w, h in ((1280, 720), (640, 480)):
        r = bench_resolution(w, h, a.frames, a.repeat)
        res[f"{w}x{h}"] = r
        pe, ye = r["position_error_mm"], r["yaw_error_deg"]
        print(
            f"{w}x{h}: position error median {pe['median']:.3f} mm, p95 {pe['p95']:.3f} mm; "  # type: ignore[index]
            f"yaw error median {ye['median']:.3f} deg, p95 {ye['p95']:.3f} deg; lost {r['lost']}/{r['frames']}"
        )  # type: ignore[index]
        print(
            f"    bare detectMarkers {r['fps_bare_detectMarkers']:.0f} fps; pipeline {r['fps_pipeline']:.0f} fps "
            f"({r['pipeline_over_bare']:.2f} x bare); pipeline on the whole frame {r['fps_pipeline_full_frame']:.0f} "
            f"fps ({r['full_frame_pipeline_over_bare']:.2f} x bare)"
        )
    if a.closed_loop:
        from cli.camera_ab import run_ab

        ab = run_ab(duration=40.0, settle=20.0)
        res["closed_loop"] = ab
        print(
            f"closed loop, realistic circle, 30 Hz: steady RMS {1000 * ab['perfect']['steady_rms_error_m']:.2f} mm "
            f"with perfect poses, {1000 * ab['vision']['steady_rms_error_m']:.2f} mm through the camera "
            f"(ratio {ab['ratio_vision_over_perfect']:.2f})"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

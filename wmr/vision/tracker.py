"""ArUco marker on the robot -> pose of M on the floor, with jump rejection and a quality figure.

The marker lies flat on the robot at a known height ``h`` above the floor, centred on the axle
midpoint M, with its printed "up" (the edge from corner 3 to corner 0 of OpenCV's corner order
runs backwards→forwards) along the robot's forward axis. Per frame:

1. detect with ``cv2.aruco.ArucoDetector`` (sub-pixel corner refinement), first in a window
   around the last detection, on the whole image if it is not there;
2. undistort the four corners and intersect their rays with the plane z = h: four points of
   the marker square in the world. M is their mean, the yaw is the mean direction of the
   square's forward edges and of its (rotated) sideways edges. Nothing here trusts a range
   from solvePnP: with a known plane the ray intersection is exact;
3. the square's size and shape on that plane against the true marker give the quality
   (1 = a perfect square of the true size); a pose further from the last accepted one than
   the robot can move in the time between them is rejected (reported as lost) unless it
   persists for ``reacquire_after`` frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr.errors import ConfigError, require_non_negative, require_positive
from wmr.vision.camera import Camera

REFINEMENTS = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "edges": cv2.aruco.CORNER_REFINE_CONTOUR,  #: contour, then :func:`refine_edges`
}


def dictionary(name: str) -> cv2.aruco.Dictionary:
    """A predefined ArUco dictionary by name, e.g. ``DICT_4X4_50``."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        # OpenCV has some names twice (DICT_APRILTAG_16H5 and _16h5): list each dictionary once
        by_code: dict[int, str] = {}
        for n in sorted(dir(cv2.aruco)):
            if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int):
                by_code.setdefault(getattr(cv2.aruco, n), n)
        known = sorted(by_code.values())
        raise ConfigError(f"unknown ArUco dictionary {name!r}; known: {', '.join(known)}")
    return cv2.aruco.getPredefinedDictionary(code)


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class TrackerConfig:
    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    marker_size: float = 0.10  #: side of the black square, m
    marker_height: float = 0.12  #: height of the marker plane above the floor, m
    yaw_offset: float = 0.0  #: robot heading minus marker heading, rad (0: marker up = forward)
    refinement: str = "edges"  #: "edges" (line fit to the border, most accurate), or OpenCV's
    roi: bool = True  #: search near the last detection first
    max_speed: float = 1.5  #: fastest plausible motion of M, m/s
    max_yaw_rate: float = 8.0  #: fastest plausible turn, rad/s
    jump_margin_m: float = 0.03  #: allowed on top of max_speed * dt, m
    reacquire_after: int = 5  #: a jumped pose seen this many frames in a row is accepted

    def __post_init__(self) -> None:
        dictionary(self.dictionary)
        if not isinstance(self.marker_id, int) or self.marker_id < 0:
            raise ConfigError(f"marker id must be a whole number >= 0, got {self.marker_id!r}")
        n = dictionary(self.dictionary).bytesList.shape[0]
        if self.marker_id >= n:
            raise ConfigError(f"marker id {self.marker_id} is not in {self.dictionary} (ids 0..{n - 1})")
        require_positive("marker size", self.marker_size)
        require_non_negative("marker height", self.marker_height)
        require_positive("max speed", self.max_speed)
        require_positive("max yaw rate", self.max_yaw_rate)
        require_non_negative("jump margin", self.jump_margin_m)
        if self.refinement not in REFINEMENTS:
            raise ConfigError(f"corner refinement must be one of {', '.join(REFINEMENTS)}, got {self.refinement!r}")


@dataclass(frozen=True)
class Measurement:
    """One frame's result. When ``lost``, x, y, theta are the last accepted pose (not valid);
    when not lost, x, y, theta and quality are finite."""

    stamp: float
    x: float
    y: float
    theta: float
    lost: bool
    quality: float  #: 0..1; 0 when lost
    marker_id: int  #: -1 when the marker was not seen
    reason: str = ""  #: why lost: "not seen", "behind the camera", "jump", ...
    corners: NDArray[np.float64] | None = None  #: 4 x 2 pixels when seen
    size_error: float = 0.0  #: |side on the plane / marker size - 1|
    shape_error: float = 0.0  #: side-length spread and diagonal mismatch of the square on the plane


def make_detector(cfg: TrackerConfig, marker_px: float | None = None) -> cv2.aruco.ArucoDetector:
    """The ArucoDetector the tracker uses (also the bench's bare baseline)."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = REFINEMENTS[cfg.refinement]
    p.cornerRefinementMaxIterations = 50
    p.cornerRefinementMinAccuracy = 0.01
    if marker_px is not None:
        module = marker_px / (dictionary(cfg.dictionary).markerSize + 2)
        p.cornerRefinementWinSize = max(2, int(0.5 * module))
    return cv2.aruco.ArucoDetector(dictionary(cfg.dictionary), p)


def refine_edges(
    gray: NDArray[Any],
    corners: NDArray[np.float64],
    module_px: float,
    passes: int = 2,
) -> NDArray[np.float64]:
    """Sub-pixel corners from straight lines fitted to the marker's outer edge.

    Along each side (away from the corners) the grey level is sampled across the edge, from
    the middle of the black border module to half a module into the white quiet zone; the
    edge is where it crosses halfway between the two levels (unbiased under a symmetric blur).
    A total-least-squares line through those points per side, and adjacent lines intersect
    in the corners. Returns ``corners`` unchanged when the fit is not trustworthy."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    h, w = gray.shape[:2]
    half = 0.5 * module_px
    fr = np.linspace(0.2, 0.8, 14)
    offs = np.linspace(-half, half, max(9, int(np.ceil(2 * half / 0.25)) | 1))
    for _ in range(passes):
        a, b = c, np.roll(c, -1, axis=0)  # side i runs from corner i to corner i + 1
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        if length.min() < 4:
            return corners
        d = d / length[:, None]
        nrm = np.column_stack([-d[:, 1], d[:, 0]])
        out = np.sign(np.sum(nrm * ((a + b) / 2 - c.mean(axis=0)), axis=1))
        nrm = nrm * np.where(out == 0, 1.0, out)[:, None]  # outward
        base = a[:, None, :] + fr[None, :, None] * (b - a)[:, None, :]  # 4 x n x 2
        pts = base[:, :, None, :] + offs[None, None, :, None] * nrm[:, None, None, :]  # 4 x n x m x 2
        if pts.min() < 0 or pts[..., 0].max() > w - 1 or pts[..., 1].max() > h - 1:
            return corners
        m = len(offs)
        flat = pts.reshape(-1, m, 2).astype(np.float32)
        prof = cv2.remap(gray, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR).astype(np.float64)  # 4n x m
        dark, light = prof[:, 0], prof[:, -1]
        mid = (dark + light) / 2
        above = prof >= mid[:, None]
        j = np.argmax(above, axis=1)
        ok = (light - dark > 20) & (j > 0) & above[np.arange(len(j)), j]
        j = np.clip(j, 1, m - 1)
        rows = np.arange(len(j))
        p0, p1 = prof[rows, j - 1], prof[rows, j]
        frac = np.clip((mid - p0) / np.where(p1 - p0 == 0, 1.0, p1 - p0), 0.0, 1.0)
        off = offs[j - 1] + frac * (offs[1] - offs[0])
        edge = base.reshape(-1, 2) + off[:, None] * np.repeat(nrm, len(fr), axis=0)  # 4n x 2
        wgt = ok.reshape(4, -1).astype(np.float64)
        cnt = wgt.sum(axis=1)
        if cnt.min() < 5:
            return corners
        e = edge.reshape(4, -1, 2)
        mean = (e * wgt[..., None]).sum(axis=1) / cnt[:, None]
        q = (e - mean[:, None, :]) * np.sqrt(wgt)[..., None]
        cxx, cyy, cxy = (q[..., 0] ** 2).sum(1), (q[..., 1] ** 2).sum(1), (q[..., 0] * q[..., 1]).sum(1)
        ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # principal direction of each side's points
        dirs = np.column_stack([np.cos(ang), np.sin(ang)])
        p1_, d1 = np.roll(mean, 1, axis=0), np.roll(dirs, 1, axis=0)  # side i - 1 ends at corner i
        det = d1[:, 0] * (-dirs[:, 1]) - d1[:, 1] * (-dirs[:, 0])
        if np.abs(det).min() < 1e-6:
            return corners
        rhs = mean - p1_
        s1 = (rhs[:, 0] * (-dirs[:, 1]) - rhs[:, 1] * (-dirs[:, 0])) / det
        new = p1_ + s1[:, None] * d1
        if np.max(np.abs(new - c)) > max(2.0, module_px):
            return corners
        c = new
    return c


def square_on_plane(
    cam: Camera,
    corners: NDArray[np.float64],
    size: float,
    height: float,
) -> tuple[float, float, float, float, float] | None:
    """(x, y, yaw, size_error, shape_error) of the marker square whose image corners (OpenCV
    order: top-left, top-right, bottom-right, bottom-left of the printed marker) are given,
    on the plane z = height. ``None`` if a ray misses the plane. Yaw is the printed marker's
    "up" direction."""
    P = cam.on_plane(corners, height)[:, :2]
    if not np.isfinite(P).all():
        return None
    fwd = (P[0] - P[3]) + (P[1] - P[2])
    left = (P[0] - P[1]) + (P[3] - P[2])
    d = fwd + np.array([left[1], -left[0]])  # left rotated by -90 deg is forward
    yaw = math.atan2(d[1], d[0])
    sides = np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1)
    diag = np.linalg.norm(P[0] - P[2]), np.linalg.norm(P[1] - P[3])
    mean = float(sides.mean())
    size_err = abs(mean / size - 1.0)
    shape_err = float((sides.max() - sides.min()) / mean + abs(diag[0] / diag[1] - 1.0))
    c = P.mean(axis=0)
    return float(c[0]), float(c[1]), yaw, size_err, shape_err


def quality_of(size_err: float, shape_err: float) -> float:
    """1 for a perfect square of the true size, 0.5 at 3 % combined error."""
    return 1.0 / (1.0 + ((size_err + shape_err) / 0.03) ** 2)


class MarkerTracker:
    """Frame in, :class:`Measurement` out. Keeps the state for the window search and the
    jump check; not thread-safe (one per stream)."""

    def __init__(self, cam: Camera, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        if not cam.has_floor:
            raise ConfigError("the calibration has no floor extrinsics (rvec, tvec): run `wmr calibrate floor`")
        self.cam = cam
        c = cam.centre
        if c[2] <= self.cfg.marker_height:
            raise ConfigError(
                f"the camera is {c[2]:.3f} m above the floor, not above the marker plane at {self.cfg.marker_height} m"
            )
        # expected marker side in pixels below the camera: sets the corner refinement window
        self.marker_px = cam.K[1, 1] * self.cfg.marker_size / (c[2] - self.cfg.marker_height)
        self.module_px = self.marker_px / (dictionary(self.cfg.dictionary).markerSize + 2)
        self.detector = make_detector(self.cfg, self.marker_px)
        # the window search: a fixed-size square around the last sighting, and a detector that
        # ignores contours much smaller than the marker (in a small window OpenCV's relative
        # minimum perimeter would let every noise speck through, which costs time)
        self.roi_side = int(max(4.0 * self.marker_px, 64.0))
        self.roi_detector = make_detector(self.cfg, self.marker_px)
        rp = self.roi_detector.getDetectorParameters()
        rp.minMarkerPerimeterRate = min(2.0 * self.marker_px / self.roi_side, 1.0)
        self.roi_detector.setDetectorParameters(rp)
        self.last: Measurement | None = None  #: last accepted measurement
        self.last_corners: NDArray[np.float64] | None = None
        self.pending = 0  #: jumped poses in a row
        self.counts: dict[str, int] = {"frames": 0, "seen": 0, "lost": 0, "jumps": 0, "roi_hits": 0}

    def reset(self) -> None:
        self.last = None
        self.last_corners = None
        self.pending = 0

    def _detect(self, gray: NDArray[Any]) -> NDArray[np.float64] | None:
        """Corners (4 x 2) of our marker, searching the window around the last one first."""
        h, w = gray.shape[:2]
        if self.cfg.roi and self.last_corners is not None:
            c = self.last_corners.mean(axis=0)
            side = max(self.roi_side, int(2.5 * float(np.ptp(self.last_corners, axis=0).max())))
            x0 = min(max(int(c[0]) - side // 2, 0), max(w - side, 0))
            y0 = min(max(int(c[1]) - side // 2, 0), max(h - side, 0))
            x1, y1 = min(x0 + side, w), min(y0 + side, h)
            if x1 - x0 > 8 and y1 - y0 > 8:
                found = self._find(gray[y0:y1, x0:x1], self.roi_detector)
                if found is not None:
                    self.counts["roi_hits"] += 1
                    return found + np.array([x0, y0], dtype=float)
        return self._find(gray)

    def _find(self, img: NDArray[Any], detector: cv2.aruco.ArucoDetector | None = None) -> NDArray[np.float64] | None:
        corners, ids, _ = (detector or self.detector).detectMarkers(img)
        if ids is None:
            return None
        mine = [
            np.asarray(c, dtype=float).reshape(4, 2)
            for c, i in zip(corners, ids.reshape(-1), strict=True)
            if int(i) == self.cfg.marker_id
        ]
        if not mine:
            return None
        if len(mine) > 1 and self.last_corners is not None:  # the one nearest the last sighting
            ref = self.last_corners.mean(axis=0)
            mine.sort(key=lambda c: float(np.linalg.norm(c.mean(axis=0) - ref)))
        elif len(mine) > 1:  # the largest
            mine.sort(key=lambda c: -float(cv2.contourArea(c.astype(np.float32))))
        best = mine[0]
        if self.cfg.refinement == "edges":
            best = refine_edges(img, best, self.module_px)
        return best

    def process(self, image: NDArray[Any], stamp: float) -> Measurement:
        """One frame (grey or BGR, uint8) captured at ``stamp`` (s)."""
        self.counts["frames"] += 1
        if image is None or image.ndim not in (2, 3) or image.size == 0:
            return self._lost(stamp, "bad frame", -1)
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if (gray.shape[1], gray.shape[0]) != (self.cam.width, self.cam.height):
            return self._lost(
                stamp, f"frame is {gray.shape[1]}x{gray.shape[0]}, calibration {self.cam.width}x{self.cam.height}", -1
            )
        corners = self._detect(gray)
        if corners is None:
            self.last_corners = None
            return self._lost(stamp, "not seen", -1)
        cfg = self.cfg
        sq = square_on_plane(self.cam, corners, cfg.marker_size, cfg.marker_height)
        if sq is None:
            return self._lost(stamp, "ray misses the marker plane", cfg.marker_id)
        x, y, yaw, size_err, shape_err = sq
        theta = wrap(yaw + cfg.yaw_offset)
        quality = quality_of(size_err, shape_err)
        if not all(math.isfinite(v) for v in (stamp, x, y, theta, size_err, shape_err, quality)):
            # a degenerate square (corners on one line, a ray grazing the plane): never a pose
            return self._lost(stamp, "non-finite pose", cfg.marker_id, corners)
        self.last_corners = corners
        self.counts["seen"] += 1
        m = Measurement(stamp, x, y, theta, False, quality, cfg.marker_id, "", corners, size_err, shape_err)
        if self.last is not None and not self._plausible(m, self.last):
            self.pending += 1
            if self.pending < cfg.reacquire_after:
                self.counts["jumps"] += 1
                return self._lost(stamp, "jump", cfg.marker_id, corners)
        self.pending = 0
        self.last = m
        return m

    def _plausible(self, m: Measurement, last: Measurement) -> bool:
        dt = abs(m.stamp - last.stamp)
        dist = math.hypot(m.x - last.x, m.y - last.y)
        turn = abs(wrap(m.theta - last.theta))
        return dist <= self.cfg.max_speed * dt + self.cfg.jump_margin_m and turn <= self.cfg.max_yaw_rate * dt + 0.2

    def _lost(
        self,
        stamp: float,
        reason: str,
        marker_id: int,
        corners: NDArray[np.float64] | None = None,
    ) -> Measurement:
        self.counts["lost"] += 1
        last = self.last
        x, y, th = (last.x, last.y, last.theta) if last is not None else (0.0, 0.0, 0.0)
        return Measurement(stamp, x, y, th, True, 0.0, marker_id, reason, corners)

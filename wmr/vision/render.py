"""What the overhead camera sees, rendered: the floor, the robot's top plate with its marker,
optical blur and sensor noise (and motion blur over the exposure if asked).

Planar textures are drawn through their exact plane-to-image homography, supersampled
(``supersample`` x ``supersample`` samples per pixel, averaged like a pixel integrates light)
in a window around the object only, so a 1280x720 frame costs a few milliseconds. With a
distorted camera the ideal image is remapped through the distortion (slower, whole frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr.errors import ConfigError, require_non_negative
from wmr.vision.camera import Camera
from wmr.vision.tracker import dictionary

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]

BLACK, WHITE, BODY = 25.0, 235.0, 60.0  #: grey levels of the print and the robot's top
NOISE_BANK = 12  #: independent noise frames drawn from at random


@dataclass(frozen=True)
class Texture:
    """A planar texture: grey levels and coverage (0..1), ``texel_m`` metres per texel.
    Texel (c, r) has its centre at plane coordinates (u, v) = ((c + 0.5) s - W/2, H/2 - (r + 0.5) s):
    u to the texture's right, v to its top, seen from the side it faces."""

    grey: F32
    alpha: F32
    texel_m: float

    @property
    def size_m(self) -> tuple[float, float]:
        return self.grey.shape[1] * self.texel_m, self.grey.shape[0] * self.texel_m

    def plane_matrix(self) -> NDArray[np.float64]:
        """Texel (c, r, 1) -> plane (u, v, 1)."""
        s = self.texel_m
        w, h = self.size_m
        return np.array([[s, 0.0, s / 2 - w / 2], [0.0, -s, h / 2 - s / 2], [0.0, 0.0, 1.0]])


def marker_bits(dict_name: str, marker_id: int, px_per_module: int) -> U8:
    """The marker image (black border included), ``px_per_module`` pixels per module."""
    d = dictionary(dict_name)
    n = (d.markerSize + 2) * px_per_module
    return np.asarray(cv2.aruco.generateImageMarker(d, marker_id, n, borderBits=1), dtype=np.uint8)


def robot_plate(
    dict_name: str,
    marker_id: int,
    marker_size: float,
    body_radius: float = 0.17,
    margin: float = 0.25,
    px_per_module: int = 20,
) -> Texture:
    """The robot seen from above: a dark disc of ``body_radius`` with a white square carrying the
    marker (white quiet zone of ``margin`` x marker size around it); marker "up" = texture up."""
    bits = marker_bits(dict_name, marker_id, px_per_module).astype(np.float32)
    mpx = bits.shape[0]  # even: 6, 7, ... modules times an even px_per_module
    s = marker_size / mpx
    c = max(int(np.ceil(body_radius / s)), int(np.ceil(mpx * (0.5 + margin))) + 1)
    side = 2 * c  # even: the plane's centre is between texels c - 1 and c, as is the marker's
    grey = np.full((side, side), BODY, np.float32)
    disc = np.zeros((side, side), np.uint8)
    shift = 4
    centre = ((2 * c - 1) << (shift - 1), (2 * c - 1) << (shift - 1))
    cv2.circle(disc, centre, int(body_radius / s * (1 << shift)), 255, -1, cv2.LINE_AA, shift)
    alpha = disc.astype(np.float32) / 255.0
    q = round(mpx * (0.5 + margin))
    grey[c - q : c + q, c - q : c + q] = WHITE
    alpha[c - q : c + q, c - q : c + q] = 1.0
    h = mpx // 2
    grey[c - h : c + h, c - h : c + h] = np.where(bits > 127, WHITE, BLACK)
    return Texture(grey, alpha, s)


def checkerboard_texture(cols: int, rows: int, square: float, px_per_square: int = 24, border: float = 0.5) -> Texture:
    """A checkerboard of ``cols`` x ``rows`` inner corners (cols+1 x rows+1 squares, top-left
    square black) with a white border of ``border`` squares; its centre is the board's centre."""
    nx, ny = cols + 1, rows + 1
    b = round(border * px_per_square)
    yy, xx = np.mgrid[0:ny, 0:nx]
    cells = np.where((xx + yy) % 2 == 0, BLACK, WHITE).astype(np.float32)
    img = np.kron(cells, np.ones((px_per_square, px_per_square), np.float32))
    img = np.pad(img, b, constant_values=WHITE)
    return Texture(img, np.ones_like(img), square / px_per_square)


def draw_texture(
    ideal: F32,
    cam_K: NDArray[np.float64],
    Rc: NDArray[np.float64],
    tc: NDArray[np.float64],
    tex: Texture,
    supersample: int = 4,
    pad: int = 2,
) -> None:
    """Composite ``tex`` lying on the plane (camera frame: u axis ``Rc[:, 0]``, v axis
    ``Rc[:, 1]``, centre ``tc``) into ``ideal`` (float grey image, ideal pinhole), in place."""
    H = cam_K @ np.column_stack([Rc[:, 0], Rc[:, 1], tc]) @ tex.plane_matrix()
    th, tw = tex.grey.shape
    corners = np.array([[-0.5, -0.5, 1], [tw - 0.5, -0.5, 1], [tw - 0.5, th - 0.5, 1], [-0.5, th - 0.5, 1]]).T
    p = H @ corners
    if np.any(p[2] <= 1e-9):
        return  # (part of) the texture is behind the camera: not drawn
    xy = p[:2] / p[2]
    h, w = ideal.shape
    x0, y0 = max(int(np.floor(xy[0].min())) - pad, 0), max(int(np.floor(xy[1].min())) - pad, 0)
    x1, y1 = min(int(np.ceil(xy[0].max())) + pad + 1, w), min(int(np.ceil(xy[1].max())) + pad + 1, h)
    if x1 <= x0 or y1 <= y0:
        return
    S = supersample
    A = np.array([[S, 0, (S - 1) / 2 - S * x0], [0, S, (S - 1) / 2 - S * y0], [0, 0, 1.0]])
    size = (S * (x1 - x0), S * (y1 - y0))
    Hs = A @ H
    premult = cv2.warpPerspective(tex.grey * tex.alpha, Hs, size, flags=cv2.INTER_LINEAR, borderValue=0.0)
    cover = cv2.warpPerspective(tex.alpha, Hs, size, flags=cv2.INTER_LINEAR, borderValue=0.0)
    if S > 1:
        premult = cv2.resize(premult, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        cover = cv2.resize(cover, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    roi = ideal[y0:y1, x0:x1]
    roi *= 1.0 - cover
    roi += premult


class Distorter:
    """Ideal pinhole image -> the image of the camera with its lens distortion."""

    def __init__(self, cam: Camera) -> None:
        ys, xs = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        ideal = cv2.undistortPoints(pts, cam.K, cam.dist, P=cam.K).reshape(cam.height, cam.width, 2)
        self.mx = np.ascontiguousarray(ideal[..., 0].astype(np.float32))
        self.my = np.ascontiguousarray(ideal[..., 1].astype(np.float32))

    def __call__(self, ideal: F32) -> F32:
        return np.asarray(cv2.remap(ideal, self.mx, self.my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))


def finish(img: F32, blur_px: float, noise: float, rng: np.random.Generator | None) -> U8:
    """Optical blur (Gaussian, sigma in pixels), sensor noise (Gaussian, grey levels), 8 bits."""
    if blur_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_px), dtype=np.float32)
    if noise > 0:
        gen = rng if rng is not None else np.random.default_rng()
        img = img + gen.standard_normal(img.shape, dtype=np.float32) * np.float32(noise)
    return np.asarray(np.clip(img + 0.5, 0, 255), dtype=np.uint8)


@dataclass(frozen=True)
class SceneConfig:
    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    marker_size: float = 0.10
    marker_height: float = 0.12
    body_radius: float = 0.17
    floor: float = 110.0  #: grey level of the floor
    blur_px: float = 0.6  #: optical blur, sigma in pixels
    noise: float = 2.0  #: sensor noise, std in grey levels
    supersample: int = 4

    def __post_init__(self) -> None:
        for name in ("marker_size", "body_radius"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive")
        for name in ("marker_height", "blur_px", "noise"):
            require_non_negative(name, getattr(self, name))
        if not 1 <= self.supersample <= 16:
            raise ConfigError(f"supersample must be 1..16, got {self.supersample}")


class SceneRenderer:
    """Renders the floor and the robot at a pose (or several, averaged: motion blur)."""

    def __init__(self, cam: Camera, cfg: SceneConfig | None = None, seed: int | None = 0) -> None:
        if not cam.has_floor:
            raise ConfigError("the simulated camera needs floor extrinsics (rvec, tvec) in its calibration")
        self.cam = cam
        self.cfg = cfg or SceneConfig()
        self.plate = robot_plate(self.cfg.dictionary, self.cfg.marker_id, self.cfg.marker_size, self.cfg.body_radius)
        self.R = cam.R
        self.t = cam.t
        self.rng = np.random.default_rng(seed)
        self.distort = Distorter(cam) if cam.distorted else None
        self.floor = np.full((cam.height, cam.width), self.cfg.floor, np.float32)
        self._bank: list[NDArray[np.int16]] = []  #: precomputed noise frames (randn per frame costs ms)
        if self.cfg.noise > 0:
            for _ in range(NOISE_BANK):
                n = np.empty((cam.height, cam.width), np.int16)
                cv2.setRNGSeed(int(self.rng.integers(2**31)))
                cv2.randn(n, 0.0, self.cfg.noise)  # type: ignore[call-overload]
                self._bank.append(n)

    def plane_pose(self, x: float, y: float, theta: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The robot plate's axes (u = robot's right, v = forward) and centre in the camera frame."""
        c, s = np.cos(theta), np.sin(theta)
        ex = np.array([s, -c, 0.0])
        ey = np.array([c, s, 0.0])
        o = np.array([x, y, self.cfg.marker_height])
        return self.R @ np.column_stack([ex, ey]), self.R @ o + self.t

    def render(self, poses: list[tuple[float, float, float]]) -> U8:
        """The frame with the robot at ``poses`` (one pose; several = averaged over the exposure)."""
        cfg = self.cfg
        if self.distort is None:
            return self._render_fast(poses)
        acc = np.zeros((self.cam.height, self.cam.width), np.float32)
        for x, y, th in poses:
            ideal = self.floor.copy()
            Rc, tc = self.plane_pose(x, y, th)
            draw_texture(ideal, self.cam.K, Rc, tc, self.plate, cfg.supersample)
            acc += ideal
        acc /= max(len(poses), 1)
        if self.distort is not None:
            acc = self.distort(acc)
        return finish(acc, cfg.blur_px, cfg.noise, self.rng)

    def _render_fast(self, poses: list[tuple[float, float, float]]) -> U8:
        """No distortion: only the window around the robot is rendered and blurred in float."""
        cfg, cam = self.cfg, self.cam
        margin = int(np.ceil(3 * cfg.blur_px)) + 3
        frame = np.full((cam.height, cam.width), np.uint8(np.clip(round(cfg.floor), 0, 255)))
        boxes = []
        for x, y, th in poses:
            Rc, tc = self.plane_pose(x, y, th)
            boxes.append((Rc, tc))
        # window: the projected plate corners of every pose
        r = cfg.body_radius * 1.5
        pts = []
        for x, y, _ in poses:
            for dx, dy in ((-r, -r), (r, -r), (r, r), (-r, r)):
                pts.append((x + dx, y + dy, cfg.marker_height))
        px = cam.project(np.array(pts))
        if not np.isfinite(px).all():
            return self._noisy(frame)
        x0 = max(int(px[:, 0].min()) - margin, 0)
        y0 = max(int(px[:, 1].min()) - margin, 0)
        x1 = min(int(px[:, 0].max()) + margin + 1, cam.width)
        y1 = min(int(px[:, 1].max()) + margin + 1, cam.height)
        if x1 > x0 and y1 > y0:
            K = cam.K.copy()
            K[0, 2] -= x0
            K[1, 2] -= y0
            acc = np.zeros((y1 - y0, x1 - x0), np.float32)
            for Rc, tc in boxes:
                win = np.full((y1 - y0, x1 - x0), np.float32(cfg.floor))
                draw_texture(win, K, Rc, tc, self.plate, cfg.supersample)
                acc += win
            acc /= len(boxes)
            if cfg.blur_px > 0:
                acc = np.asarray(
                    cv2.GaussianBlur(acc, (0, 0), cfg.blur_px, borderType=cv2.BORDER_REPLICATE), np.float32
                )
            frame[y0:y1, x0:x1] = np.clip(acc + 0.5, 0, 255).astype(np.uint8)
        return self._noisy(frame)

    def _noisy(self, frame: U8) -> U8:
        if self.cfg.noise <= 0:
            return frame
        noise = self._bank[int(self.rng.integers(len(self._bank)))]
        return np.asarray(cv2.add(frame, noise, dtype=cv2.CV_8U), dtype=np.uint8)

"""The pinhole camera of the tracker: intrinsics ``K``, distortion, and the floor extrinsics.

Conventions (OpenCV's): a world point ``X`` (metres, floor frame: z up, the floor is z = 0)
is ``X_c = R X + t`` in the camera frame (x right, y down in the image, z along the optical
axis); ``rvec`` is ``R`` as a Rodrigues vector. Pixel centres are at integer coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr.errors import ConfigError

F64 = NDArray[np.float64]
DIST_LENGTHS = (4, 5, 8, 12, 14)  #: what cv2 accepts as distortion coefficients


@dataclass(frozen=True)
class Camera:
    """A calibrated camera. ``rvec``/``tvec`` are None until the floor calibration fixed them."""

    width: int
    height: int
    K: F64
    dist: F64 = field(default_factory=lambda: np.zeros(5))
    rvec: F64 | None = None
    tvec: F64 | None = None
    world: str = ""  #: where the world frame's origin and x axis are, in words

    def __post_init__(self) -> None:
        if not (isinstance(self.width, int) and isinstance(self.height, int) and self.width > 0 and self.height > 0):
            raise ConfigError(f"camera image size must be positive whole numbers, got {self.width}x{self.height}")
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3):
            raise ConfigError(f"camera_matrix must be 3x3, got shape {K.shape}")
        if not np.isfinite(K).all():
            raise ConfigError(f"camera_matrix must be finite, got {K.tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
            raise ConfigError(
                f"camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
            )
        d = np.asarray(self.dist, dtype=float).reshape(-1)
        if d.size not in DIST_LENGTHS:
            raise ConfigError(f"distortion_coefficients must be 4, 5, 8, 12 or 14 numbers, got {d.size}")
        if not np.isfinite(d).all():
            raise ConfigError(f"distortion_coefficients must be finite, got {d.tolist()}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        if (self.rvec is None) != (self.tvec is None):
            raise ConfigError("the calibration needs both rvec and tvec (or neither)")
        for name in ("rvec", "tvec"):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, dtype=float).reshape(-1)
                if a.size != 3:
                    raise ConfigError(f"{name} must be 3 numbers, got {a.size}")
                if not np.isfinite(a).all():
                    raise ConfigError(f"{name} must be finite, got {a.tolist()}")
                object.__setattr__(self, name, a)

    # --- derived ---

    @property
    def has_floor(self) -> bool:
        return self.rvec is not None

    @property
    def R(self) -> F64:
        """World-to-camera rotation."""
        if self.rvec is None:
            raise ConfigError("the calibration has no floor extrinsics (rvec, tvec): run `wmr calibrate floor`")
        R, _ = cv2.Rodrigues(self.rvec)
        return np.asarray(R, dtype=float)

    @property
    def t(self) -> F64:
        if self.tvec is None:
            raise ConfigError("the calibration has no floor extrinsics (rvec, tvec): run `wmr calibrate floor`")
        return self.tvec

    @property
    def centre(self) -> F64:
        """The camera's optical centre in the world frame, m."""
        return np.asarray(-self.R.T @ self.t, dtype=float)

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera at another resolution (the intrinsics scale, the pose stays)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        # pixel centres at integers: x' = sx (x + 0.5) - 0.5
        K[0, 2] += 0.5 * sx - 0.5
        K[1, 2] += 0.5 * sy - 0.5
        return Camera(width, height, K, self.dist, self.rvec, self.tvec, self.world)

    def for_frames(self, width: int, height: int) -> Camera:
        """This camera for frames of ``width`` x ``height`` px: itself, or scaled if only the
        resolution differs (same aspect ratio within 1 %); ConfigError if the aspect ratio differs
        (a crop or another sensor mode, which no scaling makes right)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx / sy - 1.0) > 0.01:
            raise ConfigError(
                f"the frames are {width}x{height} px but the calibration is for {self.width}x{self.height} px, "
                "another aspect ratio: calibrate the camera at the resolution it records at"
            )
        return self.scaled(width, height)

    def with_pose(self, rvec: F64, tvec: F64, world: str = "") -> Camera:
        return Camera(self.width, self.height, self.K, self.dist, rvec, tvec, world or self.world)

    # --- projection ---

    def project(self, points: F64) -> F64:
        """World points (N x 3, m) to pixels (N x 2), with distortion."""
        pts = np.asarray(points, dtype=float).reshape(-1, 1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        px, _ = cv2.projectPoints(pts, rvec, self.t, self.K, self.dist)
        return np.asarray(px, dtype=float).reshape(-1, 2)

    def normalised(self, pixels: F64) -> F64:
        """Pixels (N x 2) to undistorted normalised image coordinates (N x 2)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not self.distorted:
            K = self.K
            out = np.empty((px.shape[0], 2))
            out[:, 1] = (px[:, 0, 1] - K[1, 2]) / K[1, 1]
            out[:, 0] = (px[:, 0, 0] - K[0, 2] - K[0, 1] * out[:, 1]) / K[0, 0]
            return out
        und = cv2.undistortPoints(px, self.K, self.dist)
        return np.asarray(und, dtype=float).reshape(-1, 2)

    def on_plane(self, pixels: F64, z: float) -> F64:
        """Where the rays through ``pixels`` meet the horizontal plane at height ``z`` (N x 3).

        Rows whose ray does not reach the plane in front of the camera are NaN.
        """
        n = self.normalised(pixels)
        rays = np.column_stack([n, np.ones(len(n))]) @ self.R  # R^T d for each row d
        c = self.centre
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z - c[2]) / rays[:, 2]
        s = np.where(s > 0, s, np.nan)
        return c + s[:, None] * rays

    # --- (de)serialisation: plain data, the YAML file is written by services.vision ---

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "image_width": self.width,
            "image_height": self.height,
            "camera_matrix": self.K,
            "distortion_coefficients": self.dist.reshape(1, -1),
        }
        if self.rvec is not None and self.tvec is not None:
            d["rvec"] = self.rvec.reshape(3, 1)
            d["tvec"] = self.tvec.reshape(3, 1)
            d["camera_height_m"] = float(self.centre[2])
        if self.world:
            d["world"] = self.world
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "calibration") -> Camera:
        """The camera in ``d`` (the fields of :meth:`to_dict`); ConfigError naming ``where`` and the
        field if one is missing, of the wrong shape or not finite."""
        for k in ("image_width", "image_height", "camera_matrix"):
            if k not in d or d[k] is None:
                raise ConfigError(f"{where}: missing {k}")
        try:
            w, h = _whole(d, "image_width"), _whole(d, "image_height")
            K = _numbers(d, "camera_matrix", ((3, 3),), "3x3")
            dist = d.get("distortion_coefficients")
            dist_a = np.zeros(5) if dist is None else _numbers(d, "distortion_coefficients", None, "1xN")
            if dist_a.ndim > 2 or (dist_a.ndim == 2 and min(dist_a.shape) != 1):
                raise ConfigError(f"distortion_coefficients must be 1xN or Nx1, got shape {dist_a.shape}")
            vec = ((3,), (3, 1), (1, 3))
            rvec = None if d.get("rvec") is None else _numbers(d, "rvec", vec, "3x1 (a Rodrigues vector)")
            tvec = None if d.get("tvec") is None else _numbers(d, "tvec", vec, "3x1")
            if d.get("camera_height_m") is not None:
                _numbers(d, "camera_height_m", ((),), "a number")
            return cls(w, h, K, dist_a, rvec, tvec, str(d.get("world") or ""))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


def _whole(d: dict[str, Any], name: str) -> int:
    """``d[name]`` as a positive whole number (a float such as 640.0 from a file counts)."""
    v = d[name]
    if isinstance(v, (bool, str)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name} must be a positive whole number, got {v!r}")
    if not math.isfinite(float(v)) or float(v) != int(v) or int(v) <= 0:
        raise ConfigError(f"{name} must be a positive whole number, got {v!r}")
    return int(v)


def _numbers(d: dict[str, Any], name: str, shapes: tuple[tuple[int, ...], ...] | None, what: str) -> F64:
    """``d[name]`` as a finite float array of one of ``shapes`` (any shape for None)."""
    v = d[name]
    if isinstance(v, (str, bytes, bool)):
        raise ConfigError(f"{name} must be numbers ({what}), got {v!r}")
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):  # a ragged or nested list, text among the numbers
        raise ConfigError(f"{name} must be numbers ({what}), got {v!r}") from None
    if shapes is not None and a.shape not in shapes:
        raise ConfigError(f"{name} must be {what}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ConfigError(f"{name} must be finite, got {a.tolist()}")
    return a


def look_down_pose(height_m: float, x: float = 0.0, y: float = 0.0) -> tuple[F64, F64]:
    """rvec, tvec of a camera at (x, y, height) looking straight down, image up = world +y."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    rvec, _ = cv2.Rodrigues(R)
    t = -R @ np.array([x, y, height_m])
    return np.asarray(rvec, float).reshape(3), t


def default_camera(width: int = 1280, height: int = 720, height_m: float = 2.5, half_view_m: float = 1.2) -> Camera:
    """The simulated overhead camera: ``height_m`` above the world origin looking straight down,
    focal length such that the shorter image side sees +-``half_view_m`` of the floor (the
    paper's circle of radius 1 m and eight of +-1 m fit with a margin). No distortion."""
    f = (min(width, height) / 2.0) * height_m / half_view_m
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    rvec, tvec = look_down_pose(height_m)
    return Camera(
        width,
        height,
        K,
        np.zeros(5),
        rvec,
        tvec,
        "simulated camera: world origin under the camera, x to the image's right, y to its top, z up",
    )


def fov_deg(cam: Camera) -> tuple[float, float]:
    """Horizontal and vertical field of view, degrees."""
    return (
        math.degrees(2 * math.atan(cam.width / 2 / cam.K[0, 0])),
        math.degrees(2 * math.atan(cam.height / 2 / cam.K[1, 1])),
    )

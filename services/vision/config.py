"""What ``wmr vision`` and ``wmr camera-sim`` run with: :class:`VisionConfig`,
:class:`CameraSimConfig`, and their settings (file, then environment, then flags, on
:mod:`services.common.settings`).

A setting's name is its config field: ``latency_s`` is ``--latency-s``, the key ``latency_s`` of
the file (or of its ``[vision]`` table) and ``WMR_VISION_LATENCY_S``; camera-sim's are in a
``[camera_sim]`` table and ``WMR_CAMERA_SIM_*``. Numbers with a unit carry it in their name
(``--marker-size-m``, ``--rate-hz``); the output path is ``--out``. The old spellings
(``--marker-size``, ``--rate``, ``--output``, ``--fps`` ...) still work, left out of ``--help``.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from services.common.settings import Setting, Settings, non_negative, positive
from services.vision.calibration_files import SIM_CALIBRATION
from services.vision.frame_wire import ENCODINGS
from wmr.errors import ConfigError
from wmr.vision.render import SceneConfig
from wmr.vision.tracker import REFINEMENTS, TrackerConfig

_T = TrackerConfig()
_S = SceneConfig()


@dataclass(frozen=True)
class Marker:
    """The robot's ArUco marker, as both commands see it."""

    dictionary: str = _T.dictionary  #: ArUco dictionary
    marker_id: int = _T.marker_id  #: the robot's marker id
    marker_size_m: float = _T.marker_size  #: side of the black square, m
    marker_height_m: float = _T.marker_height  #: height of the marker above the floor, m


@dataclass(frozen=True)
class VisionConfig(Marker):
    """Everything ``wmr vision`` runs with (its zenoh flags aside)."""

    source: str = "zenoh"  #: zenoh[:KEY], a device, a video file, a URL or an image folder
    calibration: str | None = None  #: OpenCV YAML, or "sim"; None: "sim" for zenoh frames, else an error
    yaw_offset_rad: float = _T.yaw_offset  #: robot heading minus the marker's up direction, rad
    refinement: str = _T.refinement  #: corner refinement
    roi: bool = _T.roi  #: search near the last pose first
    max_speed_m_s: float = _T.max_speed  #: faster implied motion is a jump, m/s
    out: str | None = None  #: CSV of one row per frame (offline unless publish)
    publish: bool = False  #: with out: publish the poses as well
    pose_key: str = "pose"  #: the key below wmr/<robot>/ the poses go to
    folder_rate_hz: float = 30.0  #: frame rate of an image folder, Hz
    latency_s: float = 0.0  #: capture-to-grab delay of a live source, s
    max_frames: int = 0  #: stop after this many frames (0: no limit)
    threads: int = 1  #: OpenCV worker threads

    @property
    def tracker(self) -> TrackerConfig:
        """The tracker's config (checks the dictionary, the id and the sizes)."""
        return TrackerConfig(
            dictionary=self.dictionary,
            marker_id=self.marker_id,
            marker_size=self.marker_size_m,
            marker_height=self.marker_height_m,
            yaw_offset=self.yaw_offset_rad,
            refinement=self.refinement,
            roi=self.roi,
            max_speed=self.max_speed_m_s,
        )


@dataclass(frozen=True)
class CameraSimConfig(Marker):
    """Everything ``wmr camera-sim`` runs with (its zenoh flags aside)."""

    calibration: str = SIM_CALIBRATION  #: OpenCV YAML with intrinsics and floor extrinsics, or "sim"
    width_px: int = 1280  #: image width for calibration "sim", px
    height_px: int = 720  #: image height for calibration "sim", px
    rate_hz: float = 30.0  #: frame rate, Hz
    exposure_s: float = 0.0  #: exposure time (motion blur), s
    blur_px: float = _S.blur_px  #: optical blur sigma, px
    noise: float = _S.noise  #: sensor noise std, grey levels (of 0..255)
    encoding: str = "mono8"  #: frame encoding
    seed: int = 0  #: seed of the sensor noise

    def __post_init__(self) -> None:
        if self.exposure_s >= 1.0 / self.rate_hz:
            raise ConfigError(
                f"exposure_s (--exposure-s {self.exposure_s} s) must be shorter than the frame period "
                f"({1 / self.rate_hz:.4f} s)"
            )

    @property
    def scene(self) -> SceneConfig:
        return SceneConfig(
            dictionary=self.dictionary,
            marker_id=self.marker_id,
            marker_size=self.marker_size_m,
            marker_height=self.marker_height_m,
            blur_px=self.blur_px,
            noise=self.noise,
        )


def _help(cls: type, name: str, text: str) -> str:
    default = {f.name: f.default for f in fields(cls)}[name]
    if isinstance(default, bool) or default is None:
        return text
    return f"{text} (default {default:g})" if isinstance(default, float) else f"{text} (default {default})"


def _marker(cls: type) -> list[Setting]:
    return [
        Setting("dictionary", str, _help(cls, "dictionary", "ArUco dictionary"), metavar="NAME"),
        Setting("marker_id", int, _help(cls, "marker_id", "the robot's marker id"), check=non_negative),
        Setting("marker_size_m", float, _help(cls, "marker_size_m", "side of the black square, m"),
                aliases=("marker_size",), check=positive),
        Setting("marker_height_m", float, _help(cls, "marker_height_m", "height of the marker above the floor, m"),
                aliases=("marker_height",), check=non_negative),
    ]  # fmt: skip


def _v(name: str, kind: Any, text: str, **kw: Any) -> Setting:
    return Setting(name, kind, _help(VisionConfig, name, text), **kw)


def _c(name: str, kind: Any, text: str, **kw: Any) -> Setting:
    return Setting(name, kind, _help(CameraSimConfig, name, text), **kw)


VISION_SETTINGS = Settings(
    "vision",
    [
        _v("source", str, "zenoh[:KEY], a device number or /dev/videoN, a video file, a URL, or an image folder",
           metavar="SOURCE"),
        _v("calibration", str, "OpenCV YAML from `wmr calibrate`, needed for a camera or a recording; 'sim': the "
           "simulated camera at the frames' size (the default for --source zenoh)", metavar="YAML", empty=None),
        *_marker(VisionConfig),
        _v("yaw_offset_rad", float, "robot heading minus the marker's 'up' direction, rad; 0: marker up = forward",
           aliases=("yaw_offset",)),
        _v("refinement", str, "corner refinement (edges: line fit to the marker's border)",
           choices=tuple(sorted(REFINEMENTS))),
        _v("roi", bool, "search near the last pose first (default on; --no-roi: always the whole frame)"),
        _v("max_speed_m_s", float, "poses implying a faster motion are rejected as jumps, m/s",
           aliases=("max_speed",), check=positive),
        _v("out", str, "write one row per frame to this CSV; offline (no zenoh) unless --publish",
           aliases=("output",), metavar="CSV", empty=None),
        _v("publish", bool, "with --out: publish the poses as well (default off)"),
        _v("pose_key", str, "the key (below wmr/<robot>/, a pose key of `wmr keys`) the poses go to", metavar="KEY"),
        _v("folder_rate_hz", float, "frame rate of an image folder, Hz", aliases=("fps",), check=positive),
        _v("latency_s", float, "capture-to-grab delay of a live source, s", aliases=("latency",),
           check=non_negative),
        _v("max_frames", int, "stop after this many frames; 0: no limit", check=non_negative),
        _v("threads", int, "OpenCV worker threads", check=non_negative),
    ],
)  # fmt: skip

CAMERA_SIM_SETTINGS = Settings(
    "camera_sim",
    [
        _c("calibration", str, "OpenCV YAML with intrinsics and floor extrinsics ('sim': 2.5 m above the origin)",
           metavar="YAML"),
        _c("width_px", int, "image width for --calibration sim, px", aliases=("width",), check=positive),
        _c("height_px", int, "image height for --calibration sim, px", aliases=("height",), check=positive),
        _c("rate_hz", float, "frame rate, Hz", aliases=("rate",), check=positive),
        _c("exposure_s", float, "exposure time for motion blur, s", aliases=("exposure",), check=non_negative),
        _c("blur_px", float, "optical blur sigma, px", aliases=("blur",), check=non_negative),
        _c("noise", float, "sensor noise std, grey levels", check=non_negative),
        _c("encoding", str, "frame encoding (mono8: raw)", choices=ENCODINGS),
        *_marker(CameraSimConfig),
        _c("seed", int, "seed of the sensor noise", check=non_negative),
    ],
)  # fmt: skip


def vision_config(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> VisionConfig:
    """The vision config from the TOML ``file`` dict, then ``WMR_VISION_*``, then the flags in
    ``args``; with ``file`` None, the file ``args.config`` (or ``WMR_VISION_CONFIG``) names."""
    given = VISION_SETTINGS.resolve(args, env) if file is None else VISION_SETTINGS.values(args, file, env)
    return VisionConfig(**given)


def camera_sim_config(
    args: argparse.Namespace | None = None,
    file: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
) -> CameraSimConfig:
    """The camera-sim config, as :func:`vision_config` (``WMR_CAMERA_SIM_*``, ``[camera_sim]``)."""
    given = CAMERA_SIM_SETTINGS.resolve(args, env) if file is None else CAMERA_SIM_SETTINGS.values(args, file, env)
    return CameraSimConfig(**given)


__all__ = [
    "CAMERA_SIM_SETTINGS",
    "VISION_SETTINGS",
    "CameraSimConfig",
    "Marker",
    "VisionConfig",
    "camera_sim_config",
    "vision_config",
]

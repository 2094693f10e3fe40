"""Calibration files: OpenCV-style YAML that ``cv2.FileStorage`` reads and writes.

Keys: ``image_width``, ``image_height``, ``camera_matrix`` (3x3), ``distortion_coefficients``
(1xN), and after ``wmr calibrate floor`` ``rvec``/``tvec`` (3x1, world -> camera) with
``camera_height_m`` and ``world`` (where the origin and x axis are, in words). Calibration
statistics (``rms_px``, per-view errors, ...) are kept alongside.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wmr.errors import ConfigError
from wmr.vision.camera import Camera, default_camera

SIM_CALIBRATION = "sim"  #: ``--calibration sim``: the simulated camera, see default_camera()


def read_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration file {path}: not found")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # cv2 5.x wraps a parse error in a SystemError
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        text = getattr(cause, "err", None) or str(cause).strip().splitlines()[-1]
        raise ConfigError(f"calibration file {path}: not OpenCV YAML/XML/JSON ({text})") from None
    if not fs.isOpened():
        raise ConfigError(f"calibration file {path}: cannot be read as OpenCV YAML")
    out: dict[str, Any] = {}
    try:
        root = fs.root()
        for name in root.keys():  # noqa: SIM118 - a cv2.FileNode is not iterable
            node = fs.getNode(name)
            if node.isMap() and not node.isSeq():
                m = node.mat()
                out[name] = None if m is None else np.asarray(m)
            elif node.isReal() or node.isInt():
                out[name] = node.real()
            elif node.isString():
                out[name] = node.string()
            elif node.isSeq():
                out[name] = [node.at(i).real() for i in range(node.size())]
    finally:
        fs.release()
    return out


def load_camera(path: str, width: int | None = None, height: int | None = None) -> Camera:
    """The calibration at ``path`` (or the simulated camera for ``"sim"``, at ``width`` x ``height``)."""
    if path == SIM_CALIBRATION:
        return default_camera(width or 1280, height or 720)
    cam = Camera.from_dict(read_yaml(path), where=f"calibration file {path}")
    return cam


def save_camera(path: str | Path, cam: Camera, extra: dict[str, Any] | None = None) -> None:
    """Write ``cam`` (and ``extra`` scalars, strings or arrays) atomically."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.partial-{os.getpid()}{p.suffix or '.yaml'}")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    try:
        for k, v in {**cam.to_dict(), **(extra or {})}.items():
            if isinstance(v, np.ndarray):
                fs.write(k, np.asarray(v, dtype=np.float64))
            elif isinstance(v, (bool, int)):
                fs.write(k, int(v))
            elif isinstance(v, float):
                fs.write(k, v)
            else:
                fs.write(k, str(v))
    finally:
        fs.release()
    tmp.replace(p)

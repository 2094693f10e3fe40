"""Calibration files: OpenCV-style YAML that ``cv2.FileStorage`` reads and writes.

Keys: ``image_width``, ``image_height``, ``camera_matrix`` (3x3), ``distortion_coefficients``
(1xN), and after ``wmr calibrate floor`` ``rvec``/``tvec`` (3x1, world -> camera) with
``camera_height_m`` and ``world`` (where the origin and x axis are, in words). Calibration
statistics are kept alongside (``rms_px``, ``view_errors_px`` as a 1xN matrix of the kept views'
RMS reprojection errors, ``floor_rms_px``, ...). A file with one of the camera's fields missing,
of the wrong shape or not finite is refused with the file and the field named.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wmr.errors import ConfigError
from wmr.vision.camera import Camera, default_camera

SIM_CALIBRATION = "sim"  #: ``--calibration sim``: the simulated camera, see default_camera()
CAMERA_FIELDS = frozenset(
    ("image_width", "image_height", "camera_matrix", "distortion_coefficients", "rvec", "tvec", "camera_height_m")
)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """The top-level fields of an OpenCV YAML/XML/JSON file (numbers as floats, matrices as
    arrays, sequences as lists); ConfigError naming the file (and the field) if it is unreadable."""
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
        for name in fs.root().keys():  # noqa: SIM118 - a cv2.FileNode is not iterable
            try:
                out[name] = _value(fs.getNode(name), name)
            except ConfigError as exc:
                if name in CAMERA_FIELDS:  # a field of ours in the wrong shape is refused, named
                    raise ConfigError(f"calibration file {path}: {exc}") from None
                # someone else's field that is not plain data: not ours to judge
    finally:
        fs.release()
    return out


def _value(node: cv2.FileNode, name: str) -> Any:
    """A node as a float, a string, an array (``!!opencv-matrix``) or a (nested) list of these;
    ConfigError naming ``name`` for anything else."""
    if node.isMap():
        try:
            m = node.mat()
        except (cv2.error, SystemError):  # a map without the tag, or rows x cols not the data's length
            m = None
        if m is None:
            raise ConfigError(f"{name} is not an OpenCV matrix (`!!opencv-matrix` with rows, cols, dt and data)")
        return np.asarray(m)
    if node.isInt() or node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    if node.isSeq():  # element by element: a nested list's real() would be DBL_MAX, not an error
        return [_value(node.at(i), f"{name}[{i}]") for i in range(node.size())]
    if node.isNone():
        return None
    raise ConfigError(f"{name} cannot be read")


def load_camera(path: str, width: int | None = None, height: int | None = None) -> Camera:
    """The calibration at ``path`` (or the simulated camera for ``"sim"``, at ``width`` x ``height``)."""
    if path == SIM_CALIBRATION:
        return default_camera(width or 1280, height or 720)
    cam = Camera.from_dict(read_yaml(path), where=f"calibration file {path}")
    return cam


def save_camera(path: str | Path, cam: Camera, extra: dict[str, Any] | None = None) -> None:
    """Write ``cam`` (and ``extra`` scalars, strings or arrays) atomically: a temporary file in the
    same folder, renamed over ``path``. ConfigError naming ``path`` if it cannot be written."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.partial-{os.getpid()}{p.suffix or '.yaml'}")
    try:
        for up in (p.parent, *p.parent.parents):  # mkdir's "File exists" would not say which
            if up.exists():
                if not up.is_dir():
                    raise ConfigError(f"{up} is a file, not a folder")
                break
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.is_dir():
            raise ConfigError(f"{path} is a folder")
        tmp.open("w").close()  # the clear OSError here, not OpenCV's log line and a closed storage
        try:
            fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        except (cv2.error, SystemError):  # cv2 5.x raises where 4.x returned a closed storage
            fs = None
        if fs is None or not fs.isOpened():
            raise ConfigError(f"{p.parent} is not writable")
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
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise ConfigError("nothing was written (disk full?)")
        tmp.replace(p)
    except OSError as exc:
        _remove(tmp)
        raise ConfigError(f"cannot write the calibration to {path}: {exc.strerror or exc}") from None
    except ConfigError as exc:
        _remove(tmp)
        raise ConfigError(f"cannot write the calibration to {path}: {exc}") from None


def _remove(p: Path) -> None:
    with contextlib.suppress(OSError):
        p.unlink(missing_ok=True)

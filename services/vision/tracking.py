"""The tracker as ``wmr vision`` runs it: :class:`Tracking` fits a :class:`~wmr.vision.tracker.MarkerTracker`
to the frames' size, :class:`CsvOut` writes one row per frame."""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from services.vision.calibration_files import SIM_CALIBRATION, load_camera
from wmr.errors import ConfigError
from wmr.vision.camera import Camera
from wmr.vision.tracker import MarkerTracker, Measurement, TrackerConfig

log = logging.getLogger("wmr.vision")
CSV_COLUMNS = ("t", "x", "y", "theta", "marker_id", "quality")


def _csv_row(m: Measurement) -> list[str]:
    if m.lost or not all(math.isfinite(v) for v in (m.x, m.y, m.theta, m.quality)):
        return [f"{m.stamp:.6f}", "", "", "", str(m.marker_id), "0"]
    return [f"{m.stamp:.6f}", f"{m.x:.6f}", f"{m.y:.6f}", f"{m.theta:.6f}", str(m.marker_id), f"{m.quality:.4f}"]


class CsvOut:
    def __init__(self, path: str) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        try:
            self.f: IO[str] = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ConfigError(f"--out {path}: {exc.strerror}") from None
        self.w = csv.writer(self.f)
        self.w.writerow(CSV_COLUMNS)

    def write(self, m: Measurement) -> None:
        self.w.writerow(_csv_row(m))

    def close(self) -> None:
        self.f.close()


class Tracking:
    """The tracker plus what the service reports. The tracker fits the frames' size: the
    simulated camera at that size, or the calibration's camera scaled to it when only the
    resolution differs (``note`` says so, once); frames of another aspect ratio are lost."""

    def __init__(self, calibration: str, cfg: TrackerConfig, note: Callable[[str], None] | None = None) -> None:
        self.calibration = calibration
        self.cfg = cfg
        self.note = note or (lambda text: log.warning("%s", text))
        self.noted: set[tuple[int, int]] = set()
        self.base: Camera | None = None if calibration == SIM_CALIBRATION else load_camera(calibration)
        self.tracker: MarkerTracker | None = None if self.base is None else MarkerTracker(self.base, cfg)

    def _camera_for(self, w: int, h: int) -> Camera | None:
        """The camera for w x h frames, or None (noted) if the calibration cannot fit them."""
        if self.base is None:
            return load_camera(SIM_CALIBRATION, w, h)
        try:
            cam = self.base.for_frames(w, h)
        except ConfigError as exc:
            if (w, h) not in self.noted:
                self.noted.add((w, h))
                self.note(f"{exc}; these frames are lost")
            return None
        if cam is not self.base and (w, h) not in self.noted:
            self.noted.add((w, h))
            self.note(scaled_note(self.base, w, h))
        return cam

    def process(self, img: NDArray[np.uint8] | None, stamp: float) -> Measurement:
        if img is None:
            t = self.tracker
            if t is None:
                return Measurement(stamp, 0.0, 0.0, 0.0, True, 0.0, -1, "unreadable frame")
            return t._lost(stamp, "unreadable frame", -1)
        h, w = img.shape[:2]
        if self.tracker is None or (self.tracker.cam.width, self.tracker.cam.height) != (w, h):
            cam = self._camera_for(w, h)
            if cam is not None:
                old, self.tracker = self.tracker, MarkerTracker(cam, self.cfg)
                if old is not None:
                    self.tracker.counts = old.counts
        assert self.tracker is not None
        return self.tracker.process(img, stamp)  # frames it cannot fit come back lost, with the reason

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.tracker.counts) if self.tracker else {}

    @property
    def camera(self) -> Camera | None:
        return self.tracker.cam if self.tracker else None


def scaled_note(cam: Camera, w: int, h: int) -> str:
    return (
        f"the calibration is for {cam.width}x{cam.height} px, the frames are {w}x{h} px: "
        f"its intrinsics are scaled by {w / cam.width:.4g}"
    )

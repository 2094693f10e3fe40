"""Frame sources for the tracker: a camera device, a video file, an RTSP/HTTP stream, a folder
of images. (The simulator's frames over zenoh are read by the service itself.)

Every frame carries its capture time: for a device or stream the wall-clock time right after
the frame was grabbed, less ``latency_s``; for a file or folder the time since the start of
the recording (``CAP_PROP_POS_MSEC``, or index / fps for a folder).
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr.errors import ConfigError

log = logging.getLogger("wmr.vision")

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
URL_RE = re.compile(r"^(rtsp|rtsps|rtmp|http|https|udp|tcp)://", re.I)


@dataclass(frozen=True)
class Frame:
    image: NDArray[Any] | None  #: None: this frame could not be read (counted as lost)
    stamp: float  #: s (epoch for live sources, since the start for recordings)
    seq: int
    name: str = ""  #: file name for a folder


def kind_of(spec: str) -> str:
    """ "zenoh", "device", "url", "dir" or "file"."""
    if spec == "zenoh" or spec.startswith("zenoh:"):
        return "zenoh"
    if spec.isdigit() or spec.startswith("/dev/video"):
        return "device"
    if URL_RE.match(spec):
        return "url"
    if Path(spec).is_dir():
        return "dir"
    return "file"


class FrameSource:
    live = False

    def frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def first_size(self) -> tuple[int, int] | None:
        """(width, height) of the first readable frame, px; None if there is none."""
        return None

    def close(self) -> None:
        pass


class FolderSource(FrameSource):
    def __init__(self, folder: str, fps: float) -> None:
        self.files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)
        if not self.files:
            raise ConfigError(f"source {folder}: no images ({', '.join(sorted(IMAGE_EXTS))}) in the folder")
        self.fps = fps

    def first_size(self) -> tuple[int, int] | None:
        for p in self.files:
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is not None:
                return int(img.shape[1]), int(img.shape[0])
        return None

    def frames(self) -> Iterator[Frame]:
        for i, p in enumerate(self.files):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                log.warning("%s: not a readable image; counted as a lost frame", p)
            elif img.dtype != np.uint8:
                img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
            if img is not None and img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            yield Frame(img, i / self.fps, i, p.name)


class VideoSource(FrameSource):
    """cv2.VideoCapture on a file, device or URL. Live sources are read by a thread that keeps
    only the newest frame, so a slow tracker never works on stale frames."""

    def __init__(self, spec: str, kind: str, latency_s: float = 0.0) -> None:
        self.kind = kind
        self.live = kind in ("device", "url")
        self.latency_s = latency_s
        if kind == "file" and not Path(spec).is_file():
            raise ConfigError(f"source {spec}: no such file, folder, device or URL")
        arg: int | str = int(spec) if spec.isdigit() else spec
        self.cap = cv2.VideoCapture(arg)
        if not self.cap.isOpened():
            raise ConfigError(f"source {spec}: cannot be opened as a {kind} (not a video, or no such camera/stream)")
        ok, first = self.cap.read()
        if not ok or first is None:
            self.cap.release()
            raise ConfigError(f"source {spec}: opened, but no frame could be read from it")
        self.first: NDArray[Any] | None = first
        self.first_stamp = time.time() - latency_s
        self.spec = spec
        self._stop = threading.Event()

    def first_size(self) -> tuple[int, int] | None:
        return None if self.first is None else (int(self.first.shape[1]), int(self.first.shape[0]))

    def frames(self) -> Iterator[Frame]:
        if not self.live:
            yield from self._file_frames()
            return
        yield from self._live_frames()

    def _file_frames(self) -> Iterator[Frame]:
        fps = self.cap.get(cv2.CAP_PROP_FPS) or 30.0
        seq = 0
        img: NDArray[Any] | None = self.first
        while img is not None:
            msec = self.cap.get(cv2.CAP_PROP_POS_MSEC)
            stamp = msec / 1000.0 if seq and msec > 0 else seq / fps
            yield Frame(img, stamp, seq)
            seq += 1
            ok, nxt = self.cap.read()
            img = nxt if ok else None

    def _live_frames(self) -> Iterator[Frame]:
        cond = threading.Condition()
        slot: list[Frame | None] = [Frame(self.first, self.first_stamp, 0)]
        done = [False]

        def reader() -> None:
            seq = 1
            while not self._stop.is_set():
                if not self.cap.grab():
                    break
                stamp = time.time() - self.latency_s
                ok, img = self.cap.retrieve()
                if not ok:
                    continue
                with cond:
                    slot[0] = Frame(img, stamp, seq)
                    cond.notify()
                seq += 1
            with cond:
                done[0] = True
                cond.notify()

        t = threading.Thread(target=reader, name="frame-reader", daemon=True)
        t.start()
        try:
            while True:
                with cond:
                    while slot[0] is None and not done[0]:
                        cond.wait(0.5)
                    f, slot[0] = slot[0], None
                    if f is None and done[0]:
                        log.warning("source %s ended (stream closed or camera unplugged)", self.spec)
                        return
                if f is not None:
                    yield f
        finally:
            self._stop.set()
            t.join(2.0)

    def close(self) -> None:
        self._stop.set()
        self.cap.release()


def open_source(spec: str, fps: float = 30.0, latency_s: float = 0.0) -> FrameSource:
    """The source named by ``spec``; ConfigError naming it if it cannot be read."""
    kind = kind_of(spec)
    if kind == "zenoh":
        raise ConfigError("the zenoh source is read by the vision service, not open_source()")
    if kind == "dir":
        return FolderSource(spec, fps)
    return VideoSource(spec, kind, latency_s)

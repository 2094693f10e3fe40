"""The wire format of camera frames, shared by ``wmr camera-sim`` (writer) and ``wmr vision`` (reader).

Key ``wmr/<robot>/camera/frame`` (in the key table, :mod:`wmr.keys`); payload = a one-line
JSON :class:`FrameHeader`, a newline (``\\n``), then the image bytes: ``mono8`` (height x width
bytes, row-major), ``bgr8`` (height x width x 3) or ``jpeg`` (a JPEG file). Encoding ``application/octet-stream``.
Any zenoh client in any language can split at the first newline and read both parts.
"""

from __future__ import annotations

from typing import Annotated

import cv2
import msgspec
import numpy as np
from msgspec import Meta
from numpy.typing import NDArray

from wmr import keys

FRAME_SUFFIX = "camera/frame"  #: the frames' key below ``wmr/<robot>/``
ENCODINGS = ("mono8", "bgr8", "jpeg")


class FrameHeader(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """What precedes the image bytes of a frame."""

    stamp: Annotated[float, Meta(ge=0)]  #: capture time (mid-exposure), s since the epoch
    seq: int = 0
    width: Annotated[int, Meta(gt=0, le=16384)]
    height: Annotated[int, Meta(gt=0, le=16384)]
    encoding: str = "mono8"  #: "mono8", "bgr8" or "jpeg"
    source: str = ""  #: who captured it: "sim-camera", a device name, ...


class FrameError(ValueError):
    """A frame payload that cannot be decoded (the message says why)."""


_enc = msgspec.json.Encoder()
_dec = msgspec.json.Decoder(FrameHeader)


def frame_key(robot: str) -> str:
    """``wmr/<robot>/camera/frame``."""
    return keys.key(robot, FRAME_SUFFIX)


def encode_frame(
    img: NDArray[np.uint8], stamp: float, seq: int, encoding: str = "mono8", source: str = "", jpeg_quality: int = 95
) -> bytes:
    if encoding not in ENCODINGS:
        raise ValueError(f"frame encoding must be one of {ENCODINGS}, got {encoding!r}")
    h, w = img.shape[:2]
    if encoding == "mono8":
        if img.ndim == 3:
            img = np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
        data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
    elif encoding == "bgr8":
        if img.ndim == 2:
            img = np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
        data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
    else:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise ValueError("JPEG encoding failed")
        data = buf.tobytes()
    header = FrameHeader(stamp=stamp, seq=seq, width=w, height=h, encoding=encoding, source=source)
    return _enc.encode(header) + b"\n" + data


def decode_frame(payload: bytes | bytearray | memoryview) -> tuple[FrameHeader, NDArray[np.uint8]]:
    """Header and image (grey, or BGR for bgr8/colour JPEG); FrameError with the reason."""
    buf = memoryview(payload).cast("B") if not isinstance(payload, memoryview) else payload
    raw = bytes(buf[: min(len(buf), 4096)])
    nl = raw.find(b"\n")
    if nl < 0:
        raise FrameError("no header line (expected JSON, a newline, then the image bytes)")
    try:
        header = _dec.decode(raw[:nl])
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise FrameError(f"bad frame header: {exc}") from None
    body = buf[nl + 1 :]
    w, h = header.width, header.height
    if header.encoding == "mono8":
        if len(body) != w * h:
            raise FrameError(f"mono8 {w}x{h} needs {w * h} bytes, got {len(body)}")
        return header, np.frombuffer(body, dtype=np.uint8).reshape(h, w)
    if header.encoding == "bgr8":
        if len(body) != w * h * 3:
            raise FrameError(f"bgr8 {w}x{h} needs {w * h * 3} bytes, got {len(body)}")
        return header, np.frombuffer(body, dtype=np.uint8).reshape(h, w, 3)
    if header.encoding == "jpeg":
        if len(body) == 0:
            raise FrameError("JPEG frame has no image bytes")
        try:
            img = cv2.imdecode(np.frombuffer(body, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:  # OpenCV asserts on some corrupt streams instead of returning None
            raise FrameError(f"JPEG frame does not decode: {str(exc).strip().splitlines()[-1]}") from None
        if img is None:
            raise FrameError("JPEG frame does not decode")
        if img.shape[:2] != (h, w):
            raise FrameError(f"JPEG is {img.shape[1]}x{img.shape[0]}, header says {w}x{h}")
        return header, np.asarray(img, dtype=np.uint8)
    raise FrameError(f"unknown frame encoding {header.encoding!r}; known: {', '.join(ENCODINGS)}")

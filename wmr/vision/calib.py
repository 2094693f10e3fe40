"""Calibration math: intrinsics from checkerboard / ChArUco views, the floor (world) frame
from one view of a checkerboard or marker lying on the floor."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr.errors import ConfigError
from wmr.vision.camera import Camera
from wmr.vision.tracker import dictionary

F64 = NDArray[np.float64]


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6): inner corners per row, rows of inner corners."""
    a, sep, b = text.lower().partition("x")
    try:
        cols, rows = int(a), int(b)
    except ValueError:
        cols = rows = 0
    if not sep or cols < 2 or rows < 2:
        raise ConfigError(
            f"--board must be COLSxROWS of inner corners (or squares for ChArUco), e.g. 9x6; got {text!r}"
        )
    return cols, rows


def gray_of(img: NDArray[Any]) -> NDArray[np.uint8]:
    return np.asarray(img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


def find_checkerboard(img: NDArray[Any], cols: int, rows: int) -> F64 | None:
    """Sub-pixel inner corners (cols*rows x 2, OpenCV's order) or None."""
    g = gray_of(img)
    ok, c = cv2.findChessboardCornersSB(g, (cols, rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
    if not ok:
        ok, c = cv2.findChessboardCorners(
            g, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok:
            return None
        c = cv2.cornerSubPix(g, c, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.01))
    return np.asarray(c, dtype=np.float64).reshape(-1, 2)


def board_points(cols: int, rows: int, square: float) -> F64:
    """Object points of the inner corners in OpenCV's order: (c * square, r * square, 0)."""
    r, c = np.mgrid[0:rows, 0:cols]
    return np.column_stack([c.ravel() * square, r.ravel() * square, np.zeros(rows * cols)]).astype(np.float64)


class Charuco:
    def __init__(self, cols: int, rows: int, square: float, marker: float, dict_name: str) -> None:
        if not 0 < marker < square:
            raise ConfigError(f"ChArUco marker length must be between 0 and the square ({square}), got {marker}")
        self.board = cv2.aruco.CharucoBoard((cols, rows), square, marker, dictionary(dict_name))
        self.detector = cv2.aruco.CharucoDetector(self.board)

    def find(self, img: NDArray[Any]) -> tuple[F64, F64] | None:
        corners, ids, _, _ = self.detector.detectBoard(gray_of(img))
        if ids is None or len(ids) < 6:
            return None
        obj, pts = self.board.matchImagePoints(corners, ids)  # type: ignore[call-overload]
        return np.asarray(obj, np.float64).reshape(-1, 3), np.asarray(pts, np.float64).reshape(-1, 2)


@dataclass
class IntrinsicsResult:
    camera: Camera
    rms_px: float
    view_errors_px: list[float]  #: per used view
    used: list[int]  #: indices of the views kept
    rejected: list[int] = field(default_factory=list)  #: indices dropped as outliers


def calibrate_intrinsics(
    views: list[tuple[F64, F64]],
    size: tuple[int, int],
    reject_factor: float = 2.5,
    reject_floor_px: float = 0.5,
    rounds: int = 3,
    fix_k3: bool = True,
) -> IntrinsicsResult:
    """``views`` = (object points N x 3, image points N x 2) per view; ``size`` = (w, h).
    Views whose RMS reprojection error exceeds max(reject_factor x median, reject_floor_px)
    are dropped and the calibration repeated (up to ``rounds`` times). ``fix_k3``: the usual
    k1, k2, p1, p2 model (k3 = 0), which few views of a moderate lens determine better."""
    idx = list(range(len(views)))
    rejected: list[int] = []
    if len(idx) < 3:
        raise ConfigError(f"need at least 3 views with the board found, got {len(idx)}")
    for _ in range(rounds + 1):
        obj = [views[i][0].astype(np.float32) for i in idx]
        img = [views[i][1].astype(np.float32).reshape(-1, 1, 2) for i in idx]
        flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
        errs = []
        for o, p, r, t in zip(obj, img, rvecs, tvecs, strict=True):
            proj, _ = cv2.projectPoints(o, r, t, K, dist)
            errs.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1)))))
        limit = max(reject_factor * float(np.median(errs)), reject_floor_px)
        bad = [i for i, e in zip(idx, errs, strict=True) if e > limit]
        if not bad or len(idx) - len(bad) < 3:
            cam = Camera(size[0], size[1], np.asarray(K, float), np.asarray(dist, float).reshape(-1))
            return IntrinsicsResult(cam, float(rms), errs, idx, rejected)
        rejected += bad
        idx = [i for i in idx if i not in bad]
    cam = Camera(size[0], size[1], np.asarray(K, float), np.asarray(dist, float).reshape(-1))
    return IntrinsicsResult(cam, float(rms), errs, idx, rejected)


@dataclass
class FloorResult:
    camera: Camera
    rms_px: float
    world: str  #: where the origin and the axes are
    warning: str = ""


def _solve(cam: Camera, obj: F64, img: F64) -> tuple[F64, F64, float]:
    ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ConfigError("solvePnP failed on the floor view")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, cam.K, cam.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return np.asarray(rvec, float).reshape(3), np.asarray(tvec, float).reshape(3), rms


def _camera_z(rvec: F64, tvec: F64) -> float:
    R, _ = cv2.Rodrigues(rvec)
    return float((-R.T @ tvec)[2])


def _sample(g: NDArray[np.uint8], p: F64) -> float:
    x, y = round(p[0]), round(p[1])
    h, w = g.shape
    if not (1 <= x < w - 1 and 1 <= y < h - 1):
        return float("nan")
    return float(g[y - 1 : y + 2, x - 1 : x + 2].mean())


def checkerboard_symmetric(cols: int, rows: int) -> bool:
    """Whether a board of ``cols`` x ``rows`` inner corners looks the same turned by 180 degrees
    (both counts even or both odd), so that no view of it tells its two ends apart."""
    return (cols + rows) % 2 == 0


def floor_from_checkerboard(cam: Camera, img: NDArray[Any], cols: int, rows: int, square: float) -> FloorResult:
    """The world frame from a checkerboard lying on the floor, the same whatever end OpenCV's
    corner order starts at and whichever way the board is turned.

    The board needs one odd and one even count of inner corners (9x6 and 6x9 are the same
    board): along the odd-count side the two ends differ, one has black outer corner squares
    (the *black end*), the other white ones. The frame: origin at the inner corner at the black
    end, x along the odd-count side toward the white end, y along the even-count side into the
    board, z up toward the camera (right-handed). A 180-degree-symmetric board (both counts
    even or both odd) cannot fix the frame and is refused, as is a view where the two ends
    cannot be told apart.
    """
    if checkerboard_symmetric(cols, rows):
        better = f"{cols}x{rows + 1}" if rows + 1 != cols else f"{cols}x{rows - 1}"
        raise ConfigError(
            f"a {cols}x{rows} checkerboard looks the same turned by 180 degrees, so its corners cannot fix the "
            f"world frame; use one odd and one even count of inner corners, e.g. --board {better} or 9x6 "
            "(or a marker: --marker-id, --marker-size)"
        )
    g = gray_of(img)
    found = find_checkerboard(g, cols, rows)
    if found is None:
        raise ConfigError(f"no {cols}x{rows} checkerboard found in the floor image")
    grid = found.reshape(rows, cols, 2)  # grid[r, c]: OpenCV's order, rows of ``cols`` corners
    if cols % 2 == 0:
        grid = grid.transpose(1, 0, 2)  # the odd count along the second index
    n_even, n_odd = grid.shape[:2]

    def beyond(r: int, c: int) -> float:
        """Grey level of the outer corner square diagonally beyond the corner grid[r, c]."""
        dr, dc = (1 if r else -1), (1 if c else -1)  # outward
        step_r = grid[r, c] - grid[r - dr, c]
        step_c = grid[r, c] - grid[r, c - dc]
        return _sample(g, grid[r, c] + (step_r + step_c) / 2)

    start = np.nanmean([beyond(0, 0), beyond(n_even - 1, 0)])
    end = np.nanmean([beyond(0, n_odd - 1), beyond(n_even - 1, n_odd - 1)])
    (x0, y0), (x1, y1) = np.floor(grid.reshape(-1, 2).min(axis=0)), np.ceil(grid.reshape(-1, 2).max(axis=0))
    lo, hi = np.percentile(g[max(int(y0), 0) : int(y1) + 1, max(int(x0), 0) : int(x1) + 1], (5, 95))
    contrast = float(hi - lo)  # black against white squares inside the board
    if not (math.isfinite(start) and math.isfinite(end)) or abs(start - end) < max(0.25 * contrast, 10.0):
        raise ConfigError(
            "cannot tell the checkerboard's black end from its white end in the floor image: the whole board, "
            "its outer squares included, must be in view and evenly lit"
        )
    if start > end:
        grid = grid[:, ::-1]  # the order started at the white end
    img_pts = grid.reshape(-1, 2)
    obj = board_points(n_odd, n_even, square)
    rvec, tvec, rms = _solve(cam, obj, img_pts)
    if _camera_z(rvec, tvec) < 0:  # y ran out of the board: the other black-end corner is the origin
        obj = obj.copy()
        obj[:, 1] = (n_even - 1) * square - obj[:, 1]
        rvec, tvec, rms = _solve(cam, obj, img_pts)
    world = (
        f"checkerboard {cols}x{rows} inner corners, {square * 1000:g} mm squares: origin at the inner corner at "
        f"the black end (its outer corner squares black), x along the {n_odd}-corner side toward the white end, "
        f"y along the {n_even}-corner side into the board, z up"
    )
    return FloorResult(cam.with_pose(rvec, tvec, world), rms, world)


def floor_from_marker(cam: Camera, img: NDArray[Any], dict_name: str, marker_id: int, size: float) -> FloorResult:
    """The world frame from an ArUco marker lying on the floor: origin at its centre, x along
    its printed "up", y to its left, z up."""
    det = cv2.aruco.ArucoDetector(dictionary(dict_name), cv2.aruco.DetectorParameters())
    p = det.getDetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det.setDetectorParameters(p)
    corners, ids, _ = det.detectMarkers(gray_of(img))
    if ids is None or marker_id not in ids.reshape(-1):
        raise ConfigError(f"marker {dict_name} id {marker_id} not found in the floor image")
    c = np.asarray(corners[int(np.nonzero(ids.reshape(-1) == marker_id)[0][0])], float).reshape(4, 2)
    a = size / 2
    obj = np.array([[a, a, 0], [a, -a, 0], [-a, -a, 0], [-a, a, 0]], dtype=np.float64)
    rvec, tvec, rms = _solve(cam, obj, c)
    world = f"marker {dict_name} id {marker_id}: origin at its centre, x along its printed up, y to its left, z up"
    warning = "" if _camera_z(rvec, tvec) > 0 else "the camera came out below the floor: is the marker seen mirrored?"
    return FloorResult(cam.with_pose(rvec, tvec, world), rms, world, warning)


def shift_world(cam: Camera, x: float, y: float, yaw: float) -> Camera:
    """The same camera when the calibrated frame's origin sits at world (x, y) with its x axis
    at ``yaw`` from world x."""
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = cam.R @ Rz.T
    t = cam.t - R @ np.array([x, y, 0.0])
    rvec, _ = cv2.Rodrigues(R)
    return cam.with_pose(
        np.asarray(rvec, float).reshape(3),
        t,
        f"{cam.world}; that frame's origin is at world ({x:g}, {y:g}) m, its x axis at {yaw:g} rad",
    )

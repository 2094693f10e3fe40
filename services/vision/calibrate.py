"""``wmr calibrate``: camera intrinsics from board views, the floor frame from one view.

  wmr calibrate intrinsics --images DIR --board 9x6 --square-m 0.025 --out cam.yaml
  wmr calibrate intrinsics --source 0 --views 20 --board 9x6 --square-m 0.025 --out cam.yaml
  wmr calibrate intrinsics --images DIR --charuco --board 7x5 --square-m 0.04 --marker-length-m 0.03 --out cam.yaml
  wmr calibrate floor --image floor.png --calibration cam.yaml --board 9x6 --square-m 0.05 --out cam.yaml
  wmr calibrate floor --image floor.png --calibration cam.yaml --marker-id 7 --marker-size-m 0.15 --out cam.yaml
  wmr calibrate sim --out cam.yaml        # the simulated camera's calibration

Files are OpenCV YAML (``cv2.FileStorage``); see :mod:`services.vision.calibration_files`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from services.common.settings import add_flag
from services.vision.calibration_files import load_camera, save_camera
from services.vision.frame_sources import IMAGE_EXTS, Frame, open_source
from wmr.errors import ConfigError, require_positive
from wmr.vision.calib import (
    Charuco,
    board_points,
    calibrate_intrinsics,
    find_checkerboard,
    floor_from_checkerboard,
    floor_from_marker,
    parse_board,
    shift_world,
)
from wmr.vision.camera import default_camera, fov_deg

VIEW_SPACING_S = 0.5  #: least time between two views grabbed from --source, s


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr calibrate",
        description="Calibrate the overhead camera.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n")[1],
    )
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    i = sub.add_parser("intrinsics", help="camera matrix and distortion from checkerboard or ChArUco views")
    src = i.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of board views")
    src.add_argument(
        "--source",
        help="device, URL or video file: views with the board are grabbed from it, 0.5 s apart "
        "(wall clock live, the recording's own time in a file)",
    )
    i.add_argument("--views", type=int, default=20, help="views to grab from --source (default 20)")
    i.add_argument("--board", required=True, help="COLSxROWS inner corners (ChArUco: squares), e.g. 9x6")
    add_flag(i, "--square-m", "--square", dest="square", type=float, metavar="M", help="square side, m (needed)")
    i.add_argument("--charuco", action="store_true", help="the board is a ChArUco board")
    add_flag(
        i,
        "--marker-length-m",
        "--marker-length",
        dest="marker_length",
        type=float,
        metavar="M",
        help="ChArUco marker side, m",
    )
    i.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco dictionary (default DICT_4X4_50)")
    add_flag(
        i,
        "--max-view-error-px",
        "--max-view-error",
        dest="max_view_error",
        type=float,
        default=0.5,
        metavar="PX",
        help="views above max(2.5 x median, this) px RMS are rejected (default 0.5)",
    )
    i.add_argument("--k3", action="store_true", help="also fit the radial k3 term (wide-angle lenses, many views)")
    i.add_argument("--out", required=True, help="output YAML")
    f = sub.add_parser("floor", help="the world (floor) frame from a board or marker lying on the floor")
    f.add_argument("--image", required=True, help="one view of the board/marker on the floor")
    f.add_argument("--calibration", required=True, help="YAML with the intrinsics")
    f.add_argument("--board", help="COLSxROWS inner corners of the checkerboard, e.g. 9x6")
    add_flag(f, "--square-m", "--square", dest="square", type=float, metavar="M", help="checkerboard square side, m")
    f.add_argument("--marker-id", type=int, help="use this ArUco marker instead of a checkerboard")
    add_flag(f, "--marker-size-m", "--marker-size", dest="marker_size", type=float, metavar="M", help="its side, m")
    f.add_argument("--dictionary", default="DICT_4X4_50", help="its dictionary (default DICT_4X4_50)")
    f.add_argument("--origin", help="X,Y[,YAW]: where the board's frame sits in the world you want (m, m, rad)")
    f.add_argument("--out", required=True, help="output YAML (may be the --calibration file)")
    s = sub.add_parser("sim", help="write the simulated camera's calibration")
    add_flag(
        s,
        "--width-px",
        "--width",
        dest="width",
        type=int,
        default=1280,
        metavar="PX",
        help="image width, px (default 1280)",
    )
    add_flag(
        s,
        "--height-px",
        "--height",
        dest="height",
        type=int,
        default=720,
        metavar="PX",
        help="image height, px (default 720)",
    )
    s.add_argument("--out", required=True, help="output YAML")
    return p


def _views_from_folder(folder: str) -> list[tuple[str, cv2.typing.MatLike]]:
    d = Path(folder)
    if not d.is_dir():
        raise ConfigError(f"--images {folder}: not a folder")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    out = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            print(f"  {p.name}: not a readable image, skipped", file=sys.stderr)
            continue
        out.append((p.name, img))
    if not out:
        raise ConfigError(f"--images {folder}: no readable images")
    return out


def cmd_intrinsics(a: argparse.Namespace) -> int:
    cols, rows = parse_board(a.board)
    if a.square is None:
        raise ConfigError("intrinsics needs --square-m (the board's square side, m)")
    require_positive("--square-m", a.square)
    charuco = None
    if a.charuco:
        if a.marker_length is None:
            raise ConfigError("--charuco needs --marker-length-m")
        charuco = Charuco(cols, rows, a.square, a.marker_length, a.dictionary)

    def find(img: cv2.typing.MatLike) -> tuple[object, object] | None:
        if charuco is not None:
            return charuco.find(img)
        c = find_checkerboard(img, cols, rows)
        return None if c is None else (board_points(cols, rows, a.square), c)

    views, names, size = [], [], None
    if a.images:
        for name, img in _views_from_folder(a.images):
            shape = (img.shape[1], img.shape[0])
            if size is None:
                size = shape
            if shape != size:
                print(f"  {name}: {shape[0]}x{shape[1]}, not {size[0]}x{size[1]}: skipped", file=sys.stderr)
                continue
            got = find(img)
            print(f"  {name}: {'board found' if got else 'no board'}")
            if got:
                views.append(got)
                names.append(name)
    else:
        src = open_source(a.source)
        # views at least VIEW_SPACING_S apart: on a live source the wall clock (time to move the
        # board), in a recording its own time, so a short video still gives many views
        clock: Callable[[Frame], float] = (lambda fr: time.monotonic()) if src.live else (lambda fr: fr.stamp)
        last = -math.inf
        try:
            for fr in src.frames():
                if fr.image is None or clock(fr) - last < VIEW_SPACING_S:
                    continue
                got = find(fr.image)
                if got:
                    last = clock(fr)
                    size = (fr.image.shape[1], fr.image.shape[0])
                    views.append(got)
                    names.append(f"frame {fr.seq}")
                    hint = ": move the board to a new place and angle" if src.live else f" at {fr.stamp:.2f} s"
                    print(f"  view {len(views)}/{a.views}{hint}")
                if len(views) >= a.views:
                    break
        finally:
            src.close()
    if size is None:
        raise ConfigError(f"no view with the {cols}x{rows} board found in {a.images or a.source}")
    res = calibrate_intrinsics(views, size, reject_floor_px=a.max_view_error, fix_k3=not a.k3)  # type: ignore[arg-type]
    for i, e in zip(res.used, res.view_errors_px, strict=True):
        print(f"  {names[i]}: {e:.3f} px")
    for i in res.rejected:
        print(f"  {names[i]}: rejected (reprojection error too large)")
    cam = res.camera
    fx, fy = fov_deg(cam)
    save_camera(
        a.out,
        cam,
        {
            "rms_px": res.rms_px,
            "views_used": len(res.used),
            "views_rejected": len(res.rejected),
            "view_errors_px": np.asarray(res.view_errors_px, dtype=float).reshape(1, -1),
            "board": f"{'charuco ' if charuco else ''}{cols}x{rows} square {a.square}",
        },
    )
    print(
        f"RMS reprojection error {res.rms_px:.3f} px over {len(res.used)} views ({len(res.rejected)} rejected); "
        f"fx {cam.K[0, 0]:.1f} fy {cam.K[1, 1]:.1f} cx {cam.K[0, 2]:.1f} cy {cam.K[1, 2]:.1f} px; "
        f"field of view {fx:.1f} x {fy:.1f} deg; wrote {a.out}"
    )
    if len(res.used) < 8:
        print(
            "note: fewer than 8 views; 15-25 views all over the image and at different tilts are better",
            file=sys.stderr,
        )
    return 0


def cmd_floor(a: argparse.Namespace) -> int:
    cam = load_camera(a.calibration)
    img = cv2.imread(a.image, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ConfigError(f"--image {a.image}: not a readable image")
    w, h = img.shape[1], img.shape[0]
    if (w, h) != (cam.width, cam.height):
        try:
            scaled = cam.for_frames(w, h)
        except ConfigError as exc:
            raise ConfigError(f"--image {a.image}: {exc}") from None
        print(
            f"note: the calibration is for {cam.width}x{cam.height} px, --image is {w}x{h} px: "
            f"its intrinsics are scaled by {w / cam.width:.4g}",
            file=sys.stderr,
        )
        cam = scaled
    if a.marker_id is not None:
        if a.marker_size is None:
            raise ConfigError("--marker-id needs --marker-size-m")
        size = require_positive("--marker-size-m", a.marker_size)
        res = floor_from_marker(cam, img, a.dictionary, a.marker_id, size)
    else:
        if a.board is None or a.square is None:
            raise ConfigError("give --board and --square-m (or --marker-id and --marker-size-m)")
        cols, rows = parse_board(a.board)
        res = floor_from_checkerboard(cam, img, cols, rows, require_positive("--square-m", a.square))
    out = res.camera
    if a.origin:
        try:
            vals = [float(v) for v in a.origin.split(",")]
        except ValueError:
            vals = []
        if len(vals) not in (2, 3):
            raise ConfigError(f"--origin must be X,Y or X,Y,YAW, got {a.origin!r}")
        out = shift_world(out, vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)
    if res.warning:
        print(f"warning: {res.warning}", file=sys.stderr)
    c = out.centre
    save_camera(a.out, out, {"floor_rms_px": res.rms_px})
    print(f"world frame: {out.world}")
    print(
        f"camera at ({c[0]:.3f}, {c[1]:.3f}) m, {c[2]:.3f} m above the floor; reprojection error "
        f"{res.rms_px:.3f} px; wrote {a.out}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.what == "intrinsics":
            return cmd_intrinsics(a)
        if a.what == "floor":
            return cmd_floor(a)
        cam = default_camera(a.width, a.height)
        save_camera(a.out, cam)
        print(f"wrote {a.out}: {cam.world}")
        return 0
    except ConfigError as exc:
        print(f"wmr calibrate: error: {exc}", file=sys.stderr)
        return 2

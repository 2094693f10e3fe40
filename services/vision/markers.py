"""``wmr markers``: print-ready sheets at true scale (vector PDF, or PNG at a stated DPI).

  wmr markers marker --ids 0 --size-m 0.10 --out marker0.pdf
  wmr markers checkerboard --board 9x6 --square-m 0.025 --out board.pdf
  wmr markers charuco --board 7x5 --square-m 0.035 --marker-length-m 0.026 --out charuco.png --dpi 300

Print at 100 % ("actual size", no fit-to-page) and check the 100 mm scale bar with a ruler.
Marker and board squares are drawn as vector rectangles in a PDF, so they are exact at any
printer resolution.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from services.common.settings import add_flag
from wmr.errors import ConfigError, require_positive
from wmr.vision.calib import parse_board
from wmr.vision.tracker import dictionary

PAPER_MM = {"a4": (210.0, 297.0), "a3": (297.0, 420.0), "letter": (215.9, 279.4)}
MARGIN_MM = 10.0
CAPTION_MM = 14.0  #: reserved below the content for the scale bar and the text
PT_MM = 25.4 / 72.0  #: one typographic point, mm
CHAR_EM = 0.62  #: mean character width of the caption font (DejaVu Sans), em; a little generous
LINE_EM = 1.25  #: caption line height, em


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wmr markers",
        description="Write print-ready marker and board sheets.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n")[1],
    )
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, help="output .pdf or .png")
    common.add_argument("--paper", choices=sorted(PAPER_MM), default="a4", help="paper size (default a4)")
    common.add_argument("--dpi", type=int, default=300, help="PNG resolution, dots per inch (default 300)")
    m = sub.add_parser("marker", parents=[common], help="ArUco markers")
    m.add_argument("--dictionary", default="DICT_4X4_50")
    m.add_argument("--ids", default="0", help="comma-separated ids (default 0)")
    add_flag(
        m,
        "--size-m",
        "--size",
        dest="size",
        type=float,
        default=0.10,
        metavar="M",
        help="side of the black square, m (default 0.10)",
    )
    c = sub.add_parser("checkerboard", parents=[common], help="a checkerboard for calibration")
    c.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    add_flag(
        c,
        "--square-m",
        "--square",
        dest="square",
        type=float,
        default=0.025,
        metavar="M",
        help="square side, m (default 0.025)",
    )
    h = sub.add_parser("charuco", parents=[common], help="a ChArUco board")
    h.add_argument("--board", default="7x5", help="squares COLSxROWS (default 7x5)")
    add_flag(
        h,
        "--square-m",
        "--square",
        dest="square",
        type=float,
        default=0.035,
        metavar="M",
        help="square side, m (default 0.035)",
    )
    add_flag(
        h,
        "--marker-length-m",
        "--marker-length",
        dest="marker_length",
        type=float,
        default=0.026,
        metavar="M",
        help="marker side, m (default 0.026)",
    )
    h.add_argument("--dictionary", default="DICT_4X4_50")
    return p


def _sheet(paper: str, content_mm: tuple[float, float]) -> tuple[Any, Any, float, float]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pw, ph = PAPER_MM[paper]
    landscape = content_mm[0] > pw - 2 * MARGIN_MM or content_mm[1] > ph - 2 * MARGIN_MM - CAPTION_MM
    if landscape:
        pw, ph = ph, pw
    if content_mm[0] > pw - 2 * MARGIN_MM or content_mm[1] > ph - 2 * MARGIN_MM - CAPTION_MM:
        raise ConfigError(
            f"{content_mm[0]:.0f} x {content_mm[1]:.0f} mm does not fit on {paper} with margins; "
            "use --paper a3 or smaller squares/markers"
        )
    fig = plt.figure(figsize=(pw / 25.4, ph / 25.4))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, pw)
    ax.set_ylim(0, ph)
    ax.set_axis_off()
    return fig, ax, pw, ph


def _rect(ax: Any, x: float, y: float, w: float, h: float, colour: str = "black") -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((x, y), w, h, facecolor=colour, edgecolor="none", linewidth=0))


def print_note(out: str, dpi: int, paper: str, pw: float, ph: float) -> str:
    """How to print the sheet: paper, orientation, 100 %, and the resolution of a PNG."""
    orient = "landscape" if pw > ph else "portrait"
    how = f"{paper.upper()} {orient} ({pw:g} x {ph:g} mm): print at 100 % (actual size, no fit-to-page)"
    if Path(out).suffix.lower() == ".png":
        px = (round(pw / 25.4 * dpi), round(ph / 25.4 * dpi))
        return f"{how}; PNG at {dpi} dpi ({px[0]} x {px[1]} px): print it at {dpi} dpi"
    return f"{how}; vector PDF, exact at any printer resolution"


def _fit(lines: list[str], width_mm: float, height_mm: float) -> tuple[list[str], float]:
    """``lines`` wrapped to ``width_mm`` at the largest font size (pt, 7 down to 4) whose lines
    fit in ``height_mm``."""
    size = 7.0
    while True:
        chars = max(int(width_mm / (CHAR_EM * size * PT_MM)), 10)
        wrapped = [w for line in lines for w in textwrap.wrap(line, chars)]
        if len(wrapped) * LINE_EM * size * PT_MM <= height_mm or size <= 4.0:
            return wrapped, size
        size -= 0.5


def _caption(ax: Any, pw: float, lines: list[str]) -> None:
    """The 100 mm scale bar and ``lines`` of text right of it, wrapped to stay inside the page's
    margins and below the content."""
    y = MARGIN_MM
    _rect(ax, MARGIN_MM, y, 100.0, 1.5)
    for x in (MARGIN_MM, MARGIN_MM + 100.0):
        _rect(ax, x - 0.25, y, 0.5, 4.0)
    ax.text(MARGIN_MM, y + 5.5, "100 mm", fontsize=8)
    x = MARGIN_MM + 105.0
    wrapped, size = _fit(lines, pw - MARGIN_MM - x, CAPTION_MM - 2.0)
    ax.text(x, y, "\n".join(wrapped), fontsize=size, va="bottom", linespacing=LINE_EM)


def _save(fig: Any, out: str, dpi: int) -> str:
    import matplotlib.pyplot as plt

    p = Path(out)
    if p.suffix.lower() not in (".pdf", ".png"):
        raise ConfigError(f"--out must end in .pdf or .png, got {out!r}")
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return "vector PDF" if p.suffix.lower() == ".pdf" else f"PNG at {dpi} dpi"


def _bits(dict_name: str, marker_id: int) -> np.ndarray:
    import cv2

    d = dictionary(dict_name)
    n = d.markerSize + 2
    n_ids = d.bytesList.shape[0]
    if not 0 <= marker_id < n_ids:
        raise ConfigError(f"marker id {marker_id} is not in {dict_name} (ids 0..{n_ids - 1})")
    img = cv2.aruco.generateImageMarker(d, marker_id, n * 10, borderBits=1)
    return np.asarray(img[5::10, 5::10] < 128)  # True = black module


def cmd_marker(a: argparse.Namespace) -> str:
    size = require_positive("--size-m", a.size) * 1000
    try:
        ids = [int(v) for v in a.ids.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--ids must be comma-separated whole numbers, got {a.ids!r}") from None
    gap = 0.2 * size  # white quiet zone around each marker (more than one module)
    cell = size + 2 * gap
    pw, ph = PAPER_MM[a.paper]
    best = None
    for w, h in ((pw, ph), (ph, pw)):
        per_row = max(1, int((w - 2 * MARGIN_MM) // cell))
        nrows = -(-len(ids) // per_row)
        if nrows * cell <= h - 2 * MARGIN_MM - CAPTION_MM and (best is None or per_row * nrows < best[0] * best[1]):
            best = (per_row, nrows)
    per_row, nrows = best if best is not None else (1, len(ids))
    fig, ax, pw, ph = _sheet(a.paper, (min(len(ids), per_row) * cell, nrows * cell))
    for k, mid in enumerate(ids):
        bits = _bits(a.dictionary, mid)
        n = bits.shape[0]
        mod = size / n
        x0 = MARGIN_MM + (k % per_row) * cell + gap
        y0 = ph - MARGIN_MM - (k // per_row + 1) * cell + gap
        for r in range(n):
            for c in range(n):
                if bits[r, c]:
                    _rect(ax, x0 + c * mod, y0 + (n - 1 - r) * mod, mod, mod)
        label = f"{a.dictionary} id {mid} ({size:g} mm) ↑ front"
        # in the outer part of the quiet zone, small enough for the cell
        fs = min(7.0, 0.25 * gap / PT_MM, cell / (CHAR_EM * PT_MM * len(label)))
        ax.text(x0, y0 - 0.85 * gap, label, fontsize=fs, va="center")
    _caption(
        ax,
        pw,
        [
            f"ArUco {a.dictionary}, ids {a.ids}: black square side {size:g} mm; the top edge points to "
            "the robot's front; centre the marker on the axle midpoint",
            print_note(a.out, a.dpi, a.paper, pw, ph),
        ],
    )
    return _save(fig, a.out, a.dpi)


def cmd_checkerboard(a: argparse.Namespace) -> str:
    cols, rows = parse_board(a.board)
    sq = require_positive("--square-m", a.square) * 1000
    nx, ny = cols + 1, rows + 1
    fig, ax, pw, ph = _sheet(a.paper, (nx * sq, ny * sq))
    x0 = (pw - nx * sq) / 2
    y0 = ph - MARGIN_MM - ny * sq
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                _rect(ax, x0 + i * sq, y0 + (ny - 1 - j) * sq, sq, sq)
    _caption(
        ax,
        pw,
        [
            f"checkerboard {cols}x{rows} inner corners ({nx}x{ny} squares of {sq:g} mm); "
            f"for `wmr calibrate ... --board {cols}x{rows} --square-m {a.square:g}`",
            print_note(a.out, a.dpi, a.paper, pw, ph),
        ],
    )
    return _save(fig, a.out, a.dpi)


def cmd_charuco(a: argparse.Namespace) -> str:
    import cv2

    cols, rows = parse_board(a.board)
    sq = require_positive("--square-m", a.square) * 1000
    ml = require_positive("--marker-length-m", a.marker_length) * 1000
    if ml >= sq:
        raise ConfigError("--marker-length-m must be smaller than --square-m")
    board = cv2.aruco.CharucoBoard((cols, rows), sq / 1000, ml / 1000, dictionary(a.dictionary))
    px_per_mm = a.dpi / 25.4
    img = board.generateImage((round(cols * sq * px_per_mm), round(rows * sq * px_per_mm)), marginSize=0)
    fig, ax, pw, ph = _sheet(a.paper, (cols * sq, rows * sq))
    x0 = (pw - cols * sq) / 2
    y0 = ph - MARGIN_MM - rows * sq
    ax.imshow(
        img,
        cmap="gray",
        vmin=0,
        vmax=255,
        interpolation="nearest",
        extent=(x0, x0 + cols * sq, y0, y0 + rows * sq),
    )
    _caption(
        ax,
        pw,
        [
            f"ChArUco {cols}x{rows} squares of {sq:g} mm, markers {ml:g} mm, {a.dictionary}; "
            f"the board is an image at {a.dpi} dpi",
            print_note(a.out, a.dpi, a.paper, pw, ph),
        ],
    )
    return _save(fig, a.out, a.dpi)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.dpi < 72:
            raise ConfigError(f"--dpi must be at least 72, got {a.dpi}")
        fn = {"marker": cmd_marker, "checkerboard": cmd_checkerboard, "charuco": cmd_charuco}[a.what]
        kind = fn(a)
    except ConfigError as exc:
        print(f"wmr markers: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {a.out} ({kind}, {a.paper}, true scale)")
    return 0

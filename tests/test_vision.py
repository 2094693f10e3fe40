"""The vision pipeline on rendered frames with known truth: accuracy, lost markers, jumps,
calibration (intrinsics, floor frame handedness), the offline CLI and bad input."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.vision.calibration_files import load_camera, save_camera
from services.vision.frame_wire import FrameError, decode_frame, encode_frame
from wmr.errors import ConfigError
from wmr.vision.calib import (
    board_points,
    calibrate_intrinsics,
    find_checkerboard,
    floor_from_checkerboard,
    floor_from_marker,
)
from wmr.vision.camera import Camera, default_camera
from wmr.vision.render import (
    SceneConfig,
    SceneRenderer,
    Texture,
    checkerboard_texture,
    draw_texture,
    finish,
    marker_bits,
)
from wmr.vision.tracker import MarkerTracker, TrackerConfig, wrap


def vision(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.vision", *args], capture_output=True, text=True, timeout=timeout
    )


def truth_poses(n: int, seed: int = 0, extent: float = 1.0) -> list[tuple[float, float, float]]:
    rng = np.random.default_rng(seed)
    return [
        (
            float(rng.uniform(-extent, extent)),
            float(rng.uniform(-extent, extent)),
            float(rng.uniform(-math.pi, math.pi)),
        )
        for _ in range(n)
    ]


def errors(cam: Camera, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    r = SceneRenderer(cam, SceneConfig(), seed=seed)
    tr = MarkerTracker(cam, TrackerConfig())
    ep, ey, lost = [], [], 0
    for k, (x, y, th) in enumerate(truth_poses(n, seed)):
        tr.reset()
        m = tr.process(r.render([(x, y, th)]), k / 30)
        if m.lost:
            lost += 1
            continue
        ep.append(math.hypot(m.x - x, m.y - y))
        ey.append(abs(wrap(m.theta - th)))
    return np.array(ep), np.degrees(np.array(ey)), lost


def test_accuracy_on_rendered_1280x720_frames() -> None:
    ep, ey, lost = errors(default_camera(1280, 720), 60)
    assert lost == 0
    assert np.median(ep) <= 0.001, f"median position error {1000 * np.median(ep):.3f} mm"
    assert np.median(ey) <= 0.2, f"median yaw error {np.median(ey):.3f} deg"
    assert np.percentile(ep, 95) <= 0.002 and np.percentile(ey, 95) <= 0.5


def test_accuracy_on_rendered_640x480_frames() -> None:
    ep, ey, lost = errors(default_camera(640, 480), 40, seed=1)
    assert lost == 0
    assert np.median(ep) <= 0.002 and np.median(ey) <= 0.5


def test_distorted_camera_is_undistorted() -> None:
    base = default_camera(640, 480)
    cam = Camera(640, 480, base.K, np.array([-0.25, 0.08, 0.0, 0.0, 0.0]), base.rvec, base.tvec)
    ep, ey, lost = errors(cam, 15, seed=2)
    assert lost == 0 and np.median(ep) <= 0.002 and np.median(ey) <= 0.5


def test_no_marker_is_lost_explicitly_and_jumps_are_rejected() -> None:
    cam = default_camera(640, 480)
    r = SceneRenderer(cam, SceneConfig(), seed=0)
    tr = MarkerTracker(cam, TrackerConfig(reacquire_after=3))
    empty = r.render([(10.0, 10.0, 0.0)])  # off the image
    m = tr.process(empty, 0.0)
    assert m.lost and m.quality == 0 and m.marker_id == -1 and m.reason == "not seen"
    m = tr.process(np.zeros((10, 10), np.uint8), 0.01)
    assert m.lost and "calibration" in m.reason  # wrong size: lost, not a crash
    a = tr.process(r.render([(0.0, 0.0, 0.0)]), 1.0)
    assert not a.lost and a.quality > 0.9
    # 0.5 m in 1/30 s is not a robot: rejected until it persists
    far = r.render([(0.5, 0.0, 0.0)])
    got = [tr.process(far, 1.0 + k / 30) for k in range(1, 4)]
    assert [g.lost for g in got] == [True, True, False]
    assert got[0].reason == "jump" and got[0].marker_id == 0
    assert abs(got[2].x - 0.5) < 0.002


def test_other_marker_ids_and_heights_matter() -> None:
    cam = default_camera(640, 480)
    r = SceneRenderer(cam, SceneConfig(marker_id=3), seed=0)
    img = r.render([(0.3, 0.2, 1.0)])
    assert MarkerTracker(cam, TrackerConfig(marker_id=0)).process(img, 0).lost
    m = MarkerTracker(cam, TrackerConfig(marker_id=3)).process(img, 0)
    assert not m.lost and abs(m.x - 0.3) < 0.002
    # the wrong marker height: the square comes out the wrong size, so the quality drops
    wrong = MarkerTracker(cam, TrackerConfig(marker_id=3, marker_height=0.0)).process(img, 0)
    assert not wrong.lost and wrong.quality < 0.5 and abs(wrong.x - 0.3) > 0.01


def test_bad_tracker_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="dictionary"):
        TrackerConfig(dictionary="DICT_9X9_1")
    with pytest.raises(ConfigError, match="not in DICT_4X4_50"):
        TrackerConfig(marker_id=50)
    with pytest.raises(ConfigError, match="floor extrinsics"):
        MarkerTracker(Camera(640, 480, default_camera(640, 480).K))


def test_frames_round_trip_and_bad_payloads() -> None:
    img = (np.arange(48, dtype=np.uint8).reshape(6, 8) * 5).astype(np.uint8)
    h, out = decode_frame(encode_frame(img, 12.5, 3))
    assert (h.width, h.height, h.seq, h.stamp, h.encoding) == (8, 6, 3, 12.5, "mono8") and np.array_equal(out, img)
    big = np.full((48, 64), 128, np.uint8)
    h, out = decode_frame(encode_frame(big, 1.0, 1, "jpeg"))
    assert out.shape == (48, 64) and h.encoding == "jpeg"
    for bad in (
        b"nonsense",
        b'{"stamp": 1, "width": 8, "height": 6}\nshort',
        b"{}\n",
        b'{"stamp":-1,"width":1,"height":1}\n0',
        b'{"stamp":1,"width":4,"height":4,"encoding":"jpeg"}\n',  # no image bytes: OpenCV asserts
        b'{"stamp":1,"width":4,"height":4,"encoding":"jpeg"}\n\xff\xd8\xff',
    ):
        with pytest.raises(FrameError):
            decode_frame(bad)


def _render_board(
    K: np.ndarray, dist: np.ndarray, size: tuple[int, int], R: np.ndarray, t: np.ndarray, tex: Texture
) -> np.ndarray:
    ideal = np.full((size[1], size[0]), 110.0, np.float32)
    draw_texture(ideal, K, R, t, tex, supersample=3)
    if np.any(dist):
        from wmr.vision.render import Distorter

        ideal = Distorter(Camera(size[0], size[1], K, dist)).__call__(ideal)
    return finish(ideal, 0.6, 1.5, np.random.default_rng(0))


def test_intrinsics_from_rendered_checkerboard_views(tmp_path: Path) -> None:
    W, H = 640, 480
    K = np.array([[520.0, 0, 321.0], [0, 518.0, 243.0], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    tex = checkerboard_texture(9, 6, 0.025, px_per_square=16)
    rng = np.random.default_rng(3)
    folder = tmp_path / "views"
    folder.mkdir()
    for k in range(10):
        rvec = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
        R, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), rng.uniform(0.45, 0.6)])
        cv2.imwrite(str(folder / f"v{k:02d}.png"), _render_board(K, dist, (W, H), R, t, tex))
    cv2.imwrite(str(folder / "blank.png"), np.full((H, W), 100, np.uint8))  # a view without the board
    (folder / "broken.png").write_bytes(b"not a png")
    out = tmp_path / "cam.yaml"
    done = vision(
        "calibrate", "intrinsics", "--images", str(folder), "--board", "9x6", "--square", "0.025", "--out", str(out)
    )
    assert done.returncode == 0, done.stderr
    assert "RMS reprojection error" in done.stdout and "blank.png: no board" in done.stdout
    cam = load_camera(str(out))
    # ten views near the centre pin the focal length to about 1 %
    assert abs(cam.K[0, 0] / 520 - 1) < 0.015 and abs(cam.K[1, 1] / 518 - 1) < 0.015
    assert abs(cam.K[0, 2] - 321) < 8 and abs(cam.K[1, 2] - 243) < 8 and abs(cam.dist[0] + 0.2) < 0.05
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)  # plain OpenCV reads it
    assert fs.getNode("camera_matrix").mat().shape == (3, 3) and fs.getNode("rms_px").real() < 0.5
    fs.release()


def test_intrinsics_reject_a_bad_view() -> None:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    obj = board_points(9, 6, 0.025)
    views = []
    rng = np.random.default_rng(1)
    for k in range(8):
        rvec = rng.uniform(-0.4, 0.4, 3)
        t = np.array([-0.1, -0.06, 0.5 + 0.02 * k])
        px, _ = cv2.projectPoints(obj, rvec, t, K, np.zeros(5))
        px = px.reshape(-1, 2) + rng.normal(0, 0.05, (len(obj), 2))
        if k == 5:
            px = px + rng.normal(0, 3.0, px.shape)  # a blurred, misdetected view
        views.append((obj, px))
    res = calibrate_intrinsics(views, (640, 480))
    assert res.rejected == [5] and res.rms_px < 0.2 and abs(res.camera.K[0, 0] - 500) < 3


def _board_pose(yaw: float, bx: float = 0.2, by: float = -0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The board plane's u, v axes and centre in the simulated camera's world, turned by ``yaw``."""
    u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    v = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    return u, v, np.array([bx, by, 0.0])


@pytest.mark.parametrize("yaw", [0.3, 0.3 + math.pi, 2.0, 2.0 + math.pi])
@pytest.mark.parametrize(("printed", "given"), [((9, 6), (9, 6)), ((6, 9), (6, 9)), ((9, 6), (6, 9))])
def test_floor_frame_is_the_same_whatever_way_the_board_lies(
    yaw: float, printed: tuple[int, int], given: tuple[int, int]
) -> None:
    """Turned by 180 degrees, or a 9x6 board called 6x9, the board gives the same frame on it:
    origin at the black end's inner corner, x along the odd-count side toward the white end,
    y into the board, z up."""
    truth = default_camera(1280, 720)
    (tc, tr), sq = printed, 0.05
    tex = checkerboard_texture(tc, tr, sq, px_per_square=16)
    u, v, centre = _board_pose(yaw)
    img = _render_board(
        truth.K, truth.dist, (1280, 720), truth.R @ np.column_stack([u, v]), truth.R @ centre + truth.t, tex
    )
    res = floor_from_checkerboard(Camera(1280, 720, truth.K), img, *given, sq)
    assert res.rms_px < 0.3 and "black end" in res.world and not res.warning
    nx, ny = tc + 1, tr + 1  # squares; the top-left one (min u, max v) is black
    if tc % 2:  # odd count along u: black end at min u
        x, y, origin = u, v, centre + (sq - nx * sq / 2) * u + (ny * sq / 2 - tr * sq) * v
    else:  # odd count along v: black end at max v
        x, y, origin = -v, u, centre + (sq - nx * sq / 2) * u + (ny * sq / 2 - sq) * v
    R_expected = truth.R @ np.column_stack([x, y, [0.0, 0.0, 1.0]])
    assert np.allclose(res.camera.R, R_expected, atol=0.01), (res.camera.R, R_expected)
    assert np.allclose(res.camera.t, truth.R @ origin + truth.t, atol=0.01)
    assert res.camera.centre[2] > 2.4 and np.linalg.det(res.camera.R) > 0  # z up toward the camera


@pytest.mark.parametrize("board", ["8x6", "9x7", "6x6"])
def test_floor_refuses_a_board_that_looks_the_same_turned_around(board: str, tmp_path: Path) -> None:
    img = tmp_path / "floor.png"
    cv2.imwrite(str(img), np.full((720, 1280), 128, np.uint8))
    calib = tmp_path / "cam.yaml"
    save_camera(calib, Camera(1280, 720, default_camera(1280, 720).K))
    done = vision(
        "calibrate",
        "floor",
        "--image",
        str(img),
        "--calibration",
        str(calib),
        "--board",
        board,
        "--square",
        "0.05",
        "--out",
        str(tmp_path / "out.yaml"),
    )
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "180 degrees" in done.stderr and "9x6" in done.stderr and not (tmp_path / "out.yaml").exists()


def test_floor_frame_from_a_marker() -> None:
    truth = default_camera(1280, 720)
    bits = marker_bits("DICT_4X4_50", 7, 20).astype(np.float32)
    tex = Texture(
        np.pad(np.where(bits > 127, 235.0, 25.0).astype(np.float32), 30, constant_values=235.0),
        np.ones((bits.shape[0] + 60,) * 2, np.float32),
        0.2 / bits.shape[0],
    )
    yaw = 0.7  # marker up along (cos, sin): texture v axis
    v = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    u = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    img = _render_board(
        truth.K,
        truth.dist,
        (1280, 720),
        truth.R @ np.column_stack([u, v]),
        truth.R @ np.array([0.1, 0.2, 0.0]) + truth.t,
        tex,
    )
    res = floor_from_marker(Camera(1280, 720, truth.K), img, "DICT_4X4_50", 7, 0.2)
    Rb = np.column_stack([v, -u, [0.0, 0.0, 1.0]])  # x = marker up, y = its left
    assert np.allclose(res.camera.centre, Rb.T @ (truth.centre - np.array([0.1, 0.2, 0.0])), atol=0.01)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _write_frames(folder: Path, cam: Camera, n: int) -> list[tuple[float, float, float]]:
    r = SceneRenderer(cam, SceneConfig(), seed=4)
    poses = [(0.4 * math.cos(k / 10), 0.4 * math.sin(k / 10), k / 10 + math.pi / 2) for k in range(n)]
    folder.mkdir()
    for k, p in enumerate(poses):
        img = r.render([p if k != 3 else (9.0, 9.0, 0.0)])  # frame 3: the robot is out of view
        cv2.imwrite(str(folder / f"f{k:03d}.png"), img)
    return poses


def test_offline_cli_on_a_folder_and_a_video(tmp_path: Path) -> None:
    cam = default_camera(640, 480)
    calib = tmp_path / "cam.yaml"
    save_camera(calib, cam)
    poses = _write_frames(tmp_path / "frames", cam, 12)
    out = tmp_path / "poses.csv"
    done = vision("--source", str(tmp_path / "frames"), "--calibration", str(calib), "--output", str(out))
    assert done.returncode == 0, done.stderr
    assert "12 frames, 11 poses, 1 lost" in done.stdout
    rows = read_csv(out)
    assert list(rows[0]) == ["t", "x", "y", "theta", "marker_id", "quality"] and len(rows) == 12
    assert rows[3]["x"] == "" and rows[3]["marker_id"] == "-1" and float(rows[3]["quality"]) == 0
    for row, (x, y, th) in zip(rows, poses, strict=True):
        if row["x"]:
            assert abs(float(row["x"]) - x) < 0.002 and abs(float(row["y"]) - y) < 0.002
            assert abs(wrap(float(row["theta"]) - th)) < 0.01 and row["marker_id"] == "0"
    assert abs(float(rows[1]["t"]) - 1 / 30) < 1e-6
    # the same frames as a video file (lossless enough for the tracker)
    video = tmp_path / "run.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480), isColor=True)
    for p in sorted((tmp_path / "frames").iterdir()):
        wr.write(cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2BGR))
    wr.release()
    done = vision("--source", str(video), "--calibration", str(calib), "--output", str(tmp_path / "v.csv"))
    assert done.returncode == 0, done.stderr
    vrows = read_csv(tmp_path / "v.csv")
    assert len(vrows) == 12 and sum(1 for r in vrows if r["x"]) == 11


def test_bad_input_gives_one_clear_error_line(tmp_path: Path) -> None:
    calib = tmp_path / "cam.yaml"
    save_camera(calib, default_camera(640, 480))
    (tmp_path / "notes.txt").write_text("not a video\n")
    (tmp_path / "empty").mkdir()
    fs = cv2.FileStorage(str(tmp_path / "bad.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.eye(2, 3))
    fs.release()
    (tmp_path / "garbage.yaml").write_text("{{{ not yaml")
    cases = [
        (["--source", str(tmp_path / "missing.mp4")], "no such file"),
        (["--source", str(tmp_path / "notes.txt")], "cannot be opened"),
        (["--source", str(tmp_path / "empty")], "no images"),
        (["--source", str(tmp_path / "empty"), "--calibration", str(tmp_path / "bad.yaml")], "no images"),
        (["--source", "zenoh", "--calibration", str(tmp_path / "bad.yaml")], "camera_matrix must be 3x3"),
        (["--source", "zenoh", "--calibration", str(tmp_path / "garbage.yaml")], "calibration file"),
        (["--source", "zenoh", "--calibration", str(tmp_path / "nothere.yaml")], "not found"),
        (["--source", "zenoh", "--dictionary", "DICT_NOPE"], "unknown ArUco dictionary"),
    ]
    for args, needle in cases:
        done = vision(*args, "--output", str(tmp_path / "p.csv"))
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
        assert needle.lower() in lines[0].lower(), (needle, lines[0])


def test_markers_sheets_at_true_scale(tmp_path: Path) -> None:
    done = vision(
        "markers",
        "checkerboard",
        "--board",
        "9x6",
        "--square",
        "0.02",
        "--out",
        str(tmp_path / "b.png"),
        "--dpi",
        "200",
    )
    assert done.returncode == 0, done.stderr
    assert "PNG at 200 dpi" in done.stdout
    img = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    corners = find_checkerboard(img, 9, 6)
    assert corners is not None
    spacing_px = np.median(np.linalg.norm(np.diff(corners.reshape(6, 9, 2), axis=1), axis=2))
    assert abs(spacing_px / (200 / 25.4) - 20.0) < 0.2  # 20 mm squares
    done = vision("markers", "marker", "--ids", "0", "--size", "0.10", "--out", str(tmp_path / "m.pdf"))
    assert done.returncode == 0 and (tmp_path / "m.pdf").read_bytes().startswith(b"%PDF")
    done = vision("markers", "marker", "--ids", "0,1,2", "--size", "0.15", "--out", str(tmp_path / "m2.pdf"))
    assert done.returncode == 2 and "does not fit" in done.stderr


GOOD_K = "!!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [500., 0., 320., 0., 500., 240., 0., 0., 1.]"
GOOD_POSE = "rvec: [3.14159, 0., 0.]\ntvec: [0., 0., 2.5]"


@pytest.mark.parametrize(
    ("body", "field", "needle"),
    [
        (
            "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]",
            "camera_matrix",
            "opencv-matrix",
        ),  # no !!opencv-matrix tag: cv2.error in node.mat()
        (
            "camera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n  data: [1., 2.]",
            "camera_matrix",
            "opencv-matrix",
        ),
        ('camera_matrix: "abc"', "camera_matrix", "numbers"),
        ("camera_matrix: [[500, 0, 320], [0, 500, 240]]", "camera_matrix", "3x3"),
        ("camera_matrix: [[500, 0, 320], [0, 500, 240], [0, 0]]", "camera_matrix", "numbers"),
        ("camera_matrix: [[-500, 0, 320], [0, 500, 240], [0, 0, 1]]", "camera_matrix", "fx, fy > 0"),
        ("camera_matrix: [[500, 0, .nan], [0, 500, 240], [0, 0, 1]]", "camera_matrix", "finite"),
        (f"camera_matrix: {GOOD_K}\ndistortion_coefficients: [0.1, 0.2, 0.3]", "distortion_coefficients", "got 3"),
        (
            f"camera_matrix: {GOOD_K}\ndistortion_coefficients: [[0.1, 0.2], [0.3, 0.4]]",
            "distortion_coefficients",
            "1xN",
        ),
        (
            f"camera_matrix: {GOOD_K}\ndistortion_coefficients: [0.1, .inf, 0, 0, 0]",
            "distortion_coefficients",
            "finite",
        ),
        (f"camera_matrix: {GOOD_K}\nrvec: [3.14159, 0., 0.]\ntvec: [0, 0, [2.5]]", "tvec", "numbers"),
        (f"camera_matrix: {GOOD_K}\nrvec: [3.14159, 0., 0.]\ntvec: [0, 0, 1e400]", "tvec", "finite"),
        (f"camera_matrix: {GOOD_K}\nrvec: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ntvec: [0, 0, 2.5]", "rvec", "3x1"),
        (f"camera_matrix: {GOOD_K}\nrvec: [3.14159, 0., 0.]", "rvec", "both rvec and tvec"),
        (f"camera_matrix: {GOOD_K}\n{GOOD_POSE}\ncamera_height_m: [2.5, 1]", "camera_height_m", "a number"),
    ],
)
def test_a_calibration_file_of_the_wrong_shape_is_refused_naming_the_field(
    tmp_path: Path, body: str, field: str, needle: str
) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(f"%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n{body}\n")
    with pytest.raises(ConfigError) as err:
        load_camera(str(path))
    text = str(err.value)
    assert str(path) in text and field in text and needle in text, text


@pytest.mark.parametrize("size", ["image_width: 640.5", "image_width: -640", 'image_width: "640"', "image_width: .nan"])
def test_the_image_size_must_be_positive_whole_numbers(tmp_path: Path, size: str) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(f"%YAML:1.0\n---\n{size}\nimage_height: 480\ncamera_matrix: {GOOD_K}\n")
    with pytest.raises(ConfigError, match="image_width must be a positive whole number"):
        load_camera(str(path))


def test_a_wrong_calibration_is_one_error_line_from_every_command(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        f"%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: {GOOD_K}\n"
        "rvec: [3.14159, 0., 0.]\ntvec: [0, 0, [2.5]]\nnotes: {a: [1, [2]]}\n"
    )
    cv2.imwrite(str(tmp_path / "floor.png"), np.full((480, 640), 128, np.uint8))
    for args in (
        ["vision", "--source", "zenoh", "--calibration", str(bad), "--output", str(tmp_path / "p.csv")],
        [
            "calibrate",
            "floor",
            "--image",
            str(tmp_path / "floor.png"),
            "--calibration",
            str(bad),
            "--board",
            "9x6",
            "--square",
            "0.05",
            "--out",
            str(tmp_path / "out.yaml"),
        ],
    ):
        done = vision(*args)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"wmr {args[0]}: error: calibration file {bad}: tvec"), lines
    # someone else's field that is not plain data is not ours to refuse
    good = tmp_path / "good.yaml"
    good.write_text(bad.read_text().replace("[0, 0, [2.5]]", "[0, 0, 2.5]"))
    assert load_camera(str(good)).centre[2] == pytest.approx(2.5, abs=1e-4)


def test_save_camera_is_atomic_and_refuses_an_unwritable_path(tmp_path: Path) -> None:
    (tmp_path / "a_file").write_text("x")
    for out in (tmp_path / "a_file" / "cam.yaml", tmp_path):
        with pytest.raises(ConfigError, match="cannot write the calibration to"):
            save_camera(out, default_camera(640, 480))
    done = vision("calibrate", "sim", "--out", str(tmp_path / "a_file" / "cam.yaml"))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"wmr calibrate: error: cannot write the calibration to {tmp_path / 'a_file' / 'cam.yaml'}: "
        f"{tmp_path / 'a_file'} is a file, not a folder"
    ]
    out = tmp_path / "cam.yaml"
    save_camera(out, default_camera(640, 480), {"view_errors_px": np.array([[0.1, 0.2, 0.3]])})
    save_camera(out, default_camera(1280, 720))  # over the old one
    assert load_camera(str(out)).width == 1280 and sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "cam.yaml"]


def test_a_non_finite_pose_is_lost_never_published_or_written(monkeypatch: pytest.MonkeyPatch) -> None:
    import wmr.vision.tracker as tracker_mod
    from services.vision.service import Service
    from services.vision.tracking import _csv_row
    from wmr.messages import PoseMsg, decode

    cam = default_camera(640, 480)
    img = SceneRenderer(cam, SceneConfig(), seed=0).render([(0.1, 0.1, 0.0)])
    tr = MarkerTracker(cam)
    monkeypatch.setattr(tracker_mod, "square_on_plane", lambda *a: (float("nan"), 0.0, 0.0, 0.0, 0.0))
    m = tr.process(img, 1.0)
    assert m.lost and m.reason == "non-finite pose" and m.quality == 0
    monkeypatch.setattr(tracker_mod, "square_on_plane", lambda *a: (0.1, 0.1, 0.0, float("inf"), 0.0))
    assert tr.process(img, 1.1).lost
    # and should one get through anyway, the CSV and the publisher take it as lost
    bad = tracker_mod.Measurement(2.0, float("nan"), 0.0, 0.0, False, float("nan"), 0)
    assert _csv_row(bad) == ["2.000000", "", "", "", "0", "0"]
    sent: list[bytes] = []
    svc = Service(None, None, None)  # type: ignore[arg-type]
    svc.put = sent.append
    svc.publish(bad)
    pose = decode(PoseMsg, sent[0])
    assert pose.marker_lost and pose.quality == 0 and math.isfinite(pose.x)


def test_a_recording_needs_its_calibration(tmp_path: Path) -> None:
    cam = default_camera(640, 480)
    _write_frames(tmp_path / "frames", cam, 3)
    out = tmp_path / "p.csv"
    done = vision("--source", str(tmp_path / "frames"), "--output", str(out))
    assert done.returncode == 2 and not out.exists(), done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--calibration cam.yaml" in lines[0] and "real camera" in lines[0], lines
    done = vision("--source", str(tmp_path / "frames"), "--calibration", "sim", "--output", str(out))
    assert done.returncode == 0 and "3 frames, 3 poses" in done.stdout, done.stderr


def test_a_calibration_at_another_resolution_is_scaled_or_refused(tmp_path: Path) -> None:
    # default_camera(640, 360) is default_camera(1280, 720) at half the resolution
    poses = _write_frames(tmp_path / "frames", default_camera(640, 360), 4)
    calib = tmp_path / "cam.yaml"
    save_camera(calib, default_camera(1280, 720))
    out = tmp_path / "p.csv"
    done = vision("--source", str(tmp_path / "frames"), "--calibration", str(calib), "--output", str(out))
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip().splitlines() == [
        "wmr vision: note: the calibration is for 1280x720 px, the frames are 640x360 px: "
        "its intrinsics are scaled by 0.5"
    ]
    row = read_csv(out)[0]
    assert abs(float(row["x"]) - poses[0][0]) < 0.003 and abs(float(row["y"]) - poses[0][1]) < 0.003
    save_camera(calib, default_camera(640, 480))
    done = vision("--source", str(tmp_path / "frames"), "--calibration", str(calib), "--output", str(out))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "another aspect ratio" in lines[0] and "640x360" in lines[0], lines


def test_intrinsics_from_a_short_video_take_views_by_its_own_time(tmp_path: Path) -> None:
    W, H = 640, 480
    K = np.array([[520.0, 0, 321.0], [0, 518.0, 243.0], [0, 0, 1]])
    tex = checkerboard_texture(9, 6, 0.025, px_per_square=16)
    rng = np.random.default_rng(5)
    video = tmp_path / "board.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H), isColor=True)
    for _ in range(8):  # 8 board poses, 8 frames each: 2.1 s of video, processed in well under that
        rvec = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
        R, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.03, 0.03), rng.uniform(0.45, 0.6)])
        frame = cv2.cvtColor(_render_board(K, np.zeros(5), (W, H), R, t, tex), cv2.COLOR_GRAY2BGR)
        for _ in range(8):
            wr.write(frame)
    wr.release()
    out = tmp_path / "cam.yaml"
    done = vision(
        "calibrate",
        "intrinsics",
        "--source",
        str(video),
        "--views",
        "20",
        "--board",
        "9x6",
        "--square",
        "0.025",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    assert "view 5/20 at 2.00 s" in done.stdout and "view 6/20" not in done.stdout, done.stdout  # 0, 0.5, ... 2 s
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    errs = fs.getNode("view_errors_px").mat()  # per-view errors are saved, 1 x N
    fs.release()
    assert errs.shape == (1, 5 - done.stdout.count("rejected ("))


@pytest.mark.parametrize(
    "args",
    [
        ["marker", "--ids", ",".join(str(i) for i in range(20)), "--size", "0.03"],
        ["marker", "--ids", "0", "--size", "0.12"],
        ["checkerboard", "--board", "9x6", "--square", "0.025"],
        ["charuco", "--board", "7x5", "--square", "0.035", "--marker-length", "0.026"],
    ],
)
def test_sheets_stay_inside_the_page_margins(tmp_path: Path, args: list[str]) -> None:
    out = tmp_path / "sheet.png"
    done = vision("markers", *args, "--out", str(out), "--dpi", "100")
    assert done.returncode == 0, done.stderr
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    edge = round(9.0 / 25.4 * 100)  # the outer 9 mm of the 10 mm margin: nothing printed there
    for strip in (img[:edge], img[-edge:], img[:, :edge], img[:, -edge:]):
        assert strip.min() > 200, (args, strip.min())


def test_every_sheet_says_how_to_print_it() -> None:
    from services.vision.markers import print_note

    png = print_note("m.png", 300, "a4", 210.0, 297.0)
    assert "100 %" in png and "300 dpi" in png and "2480 x 3508 px" in png and "A4 portrait" in png
    pdf = print_note("m.pdf", 300, "a3", 420.0, 297.0)
    assert "100 %" in pdf and "vector PDF" in pdf and "A3 landscape" in pdf


def test_the_pose_key_is_a_pose_key_of_the_key_table() -> None:
    from services.vision.service import check_pose_key

    assert check_pose_key("pose") == "pose"
    for bad in ("vision/pose", "wheels/cmd", "controller/stop"):
        with pytest.raises(ConfigError, match=f"--pose-key {bad}: not a pose key"):
            check_pose_key(bad)
    done = vision("--pose-key", "vision/pose", "--robot", "r")
    assert done.returncode == 2 and "--pose-key vision/pose: not a pose key" in done.stderr, done.stderr


def test_the_ab_relay_joins_three_namespaces_by_keys_of_the_table() -> None:
    from cli import camera_ab as abtest
    from wmr import keys

    class Session:  # records what the relay declares
        def __init__(self) -> None:
            self.subscribed: list[str] = []
            self.published: list[str] = []

        def declare_publisher(self, key: str, **_: object) -> object:
            self.published.append(key)
            return object()

        def declare_subscriber(self, key: str, _handler: object) -> object:
            self.subscribed.append(key)
            return object()

    s = Session()
    abtest.Relay(s)  # type: ignore[arg-type]
    plant, vis, ctrl = abtest.PLANT, abtest.VISION, abtest.CTRL
    assert len({plant, vis, ctrl}) == 3
    assert s.subscribed == [
        keys.key(plant, "wheels/state"),
        keys.key(plant, "sim/truth"),
        keys.key(ctrl, "wheels/cmd"),
        keys.key(plant, "pose"),
        keys.key(vis, "pose"),
    ]
    assert s.published == [keys.key(ctrl, "wheels/state"), keys.key(ctrl, "sim/truth"), keys.key(plant, "wheels/cmd"),
                           keys.key(ctrl, "pose")]  # fmt: skip

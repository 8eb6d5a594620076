# SPDX-License-Identifier: MIT
"""hal.intrinsics and `blobcap-edge calibrate intrinsics`: one camera's intrinsics from board
views, against OpenCV's own reference calibration and against synthetic views of known truth."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from hal.calibration import Rig
from hal.errors import ConfigError
from hal.intrinsics import Board, Views, calibrate, coverage, detect
from helpers import REPO, need_shared

SIZE = (640, 480)


def reference():
    yml = need_shared("opencv-chessboard/left_intrinsics.yml")
    fs = cv2.FileStorage(str(yml), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    fs.release()
    return yml.parent, K


def test_opencv_sample_views_give_the_reference_intrinsics_within_1_percent_and_2_px():
    folder, K_ref = reference()
    views = Views(Board.parse("chessboard:9x6:0.025"), SIZE)
    for f in sorted(folder.glob("left*.jpg")):
        views.offer(cv2.imread(str(f)))
    assert views.counts["no board"] == 0 and len(views.used) >= 12
    r = calibrate(views.used, SIZE)
    for axis in (0, 1):
        assert abs(r.matrix[axis, axis] / K_ref[axis, axis] - 1) < 0.01, (r.matrix, K_ref)
        assert abs(r.matrix[axis, 2] - K_ref[axis, 2]) < 2.0, (r.matrix, K_ref)
    # The reference's 0.39 px came from a 23 px corner window on ~30 px squares; ours fits better.
    assert r.rms_px < 0.3 and r.per_view_px.shape == (r.views,) and r.coverage > 0.6


def _charuco_view(board: Board, K: np.ndarray, rvec, tvec, supersample: int = 4) -> np.ndarray:
    """A grey 640×480 image of the ChArUco board at pose (rvec, tvec): its printed image warped
    at `supersample`× the resolution and averaged down, as a lens and sensor would integrate it
    (a plain warp aliases the corners by a few tenths of a pixel)."""
    cb = board.charuco()
    px_per_m = 4000.0
    w, h = round(board.cols * board.square_m * px_per_m), round(board.rows * board.square_m * px_per_m)
    printed = cb.generateImage((w, h), marginSize=0, borderBits=1)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    # Printed pixel (u, v) -> board metres ((u, v) + 0.5) / px_per_m (its centre: a corner drawn
    # between pixels sits at -0.5 in pixel-centre coordinates); image = K [r1 r2 t] (x, y, 1);
    # an image pixel x is the supersampled s·x + (s − 1) / 2.
    s = supersample
    to_m = np.array([[1 / px_per_m, 0, 0.5 / px_per_m], [0, 1 / px_per_m, 0.5 / px_per_m], [0, 0, 1]])
    up = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]])
    H = up @ K @ np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float)]) @ to_m
    big = cv2.warpPerspective(printed, H, (SIZE[0] * s, SIZE[1] * s), flags=cv2.INTER_LINEAR, borderValue=200)
    return cv2.resize(big, SIZE, interpolation=cv2.INTER_AREA)


def test_charuco_views_of_known_intrinsics_are_recovered():
    board = Board.parse("charuco:5x7:0.04:0.03")
    K = np.array([[620.0, 0, 318.0], [0, 620.0, 243.0], [0, 0, 1]])
    rng = np.random.default_rng(3)
    views = Views(board, SIZE)
    for k in range(20):
        rvec = [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)]
        tvec = [rng.uniform(-0.33, 0.13), rng.uniform(-0.3, 0.02), rng.uniform(0.45, 0.7)]   # the board all over the image
        views.offer(_charuco_view(board, K, rvec, tvec))
    assert len(views.used) >= 8, views.counts
    r = calibrate(views.used, SIZE)
    assert abs(r.matrix[0, 0] / 620.0 - 1) < 0.01 and abs(r.matrix[1, 1] / 620.0 - 1) < 0.01, r.matrix
    assert abs(r.matrix[0, 2] - 318.0) < 2.0 and abs(r.matrix[1, 2] - 243.0) < 2.0, r.matrix
    assert r.rms_px < 0.15 and r.coverage > 0.7


def test_blurred_repeated_and_empty_views_are_left_out():
    folder, _ = reference()
    image = cv2.imread(str(folder / "left01.jpg"))
    views = Views(Board.parse("chessboard:9x6:0.025"), SIZE)
    assert views.offer(image) == "used"
    assert views.offer(image) == "duplicate"                       # the board held still
    shifted = np.roll(image, 40, axis=1)
    assert views.offer(shifted) == "used"                          # moved 40 px: a new view
    views.policy = type(views.policy)(min_sharpness=1e6)
    assert views.offer(cv2.GaussianBlur(np.roll(image, -40, axis=1), (0, 0), 1.5)) == "blurred"
    assert views.offer(np.full_like(image, 128)) == "no board"
    assert views.counts == {"used": 2, "no board": 1, "blurred": 1, "duplicate": 1, "full": 0}
    assert detect(np.full((480, 640), 0, np.uint8), Board.parse("charuco:5x7:0.04:0.03")) is None
    assert 0 < coverage(views.used, SIZE) <= 1
    with pytest.raises(ConfigError, match="among views of 640×480"):
        views.offer(cv2.resize(image, (320, 240)))
    with pytest.raises(ConfigError, match="2 usable views of the board; at least 4"):
        calibrate(views.used, SIZE)


@pytest.mark.parametrize("text", ["chessboard:9x6", "checker:9x6:0.025", "chessboard:9by6:0.025",
                                  "charuco:5x7:0.04", "charuco:5x7:0.04:0.05", "chessboard:9x6:-1"])
def test_a_bad_board_is_one_line_naming_the_forms(text):
    with pytest.raises(ConfigError, match=r"^board .*; give chessboard:9x6:0.025 .* or charuco:5x7:0.04:0.03"):
        Board.parse(text)


def test_the_command_writes_a_loadable_one_camera_rig(tmp_path):
    folder, K_ref = reference()
    out = tmp_path / "cam0.toml"
    args = [sys.executable, "-m", "edge.cli", "calibrate", "intrinsics", "--board", "chessboard:9x6:0.025",
            "--images", str(folder / "left*.jpg"), "--out", str(out), "--name", "left"]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "view 1 kept from left01.jpg" in proc.stderr and "RMS" in proc.stderr
    (cam,) = Rig.load(out)
    assert cam.name == "left" and cam.size == SIZE and abs(cam.matrix[0, 0] / K_ref[0, 0] - 1) < 0.01
    again = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert again.returncode == 1 and "exists; give --force" in again.stderr
    none = subprocess.run(args[:7] + ["--out", str(tmp_path / "x.toml")], capture_output=True, text=True, cwd=REPO)
    assert none.returncode == 2 and "give the views with --camera URL or with --images GLOB" in none.stderr

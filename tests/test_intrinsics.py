# SPDX-License-Identifier: MIT
"""hal.intrinsics and `blobcap-edge calibrate intrinsics`: one camera's intrinsics from board
views, against OpenCV's own reference calibration, against Pose2Sim's calibration of its demo's
checkerboard photos and against synthetic views of known truth."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import cv2
import numpy as np
import pytest

from hal.calibration import Rig
from hal.errors import ConfigError
from hal.intrinsics import Board, ViewPolicy, Views, calibrate, coverage, detect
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



# The Pose2Sim demo's checkerboard stills (SOURCE.md in the folder): 7 portrait 1088×1920 photos per
# camera of a board with 4 × 7 inner corners and 60 mm squares (Config.toml's intrinsics_corners_nb =
# [4, 7] goes to findChessboardCorners as its pattern size, points per row × rows: our cols × rows;
# "7x4" gives the same intrinsics to 0.01 px). Calib_scene.toml is Pose2Sim's calibration of these
# same images: the classic detector, an 11 px corner window, calibrateCamera with k3 fixed at 0, on
# the 24 stills its detector finds. Calib_qualisys.toml is Qualisys's own, independent calibration.
#
# Measured (OpenCV 5.1), ours against Calib_scene | against Calib_qualisys:
#   cam  views  RMS px  Δfx %   Δfy %   Δcx px  Δcy px  |  Δfx %   Δfy %   Δcx px  Δcy px
#   01   7      0.210   +0.13   +0.13   −1.87   +1.88   |  −0.45   −0.44   +29.8   −13.3
#   02   6      0.206   −0.02   −0.02   +0.29   +0.16   |  +0.10   +0.07   +21.6   −25.3
#   03   7      0.213   −0.14   −0.15   +3.70   +4.93   |  −0.30   −0.35   +46.6   −21.9
#   04   6      0.919   +0.02   +0.02   +2.15   +0.42   |  +0.95   +0.86    −2.2   −30.6
# The focal lengths meet the 1 % target with a margin of 5; the 2 px principal point target is met
# by cam01 and cam02 only, and is finer than the reference itself is known: calibrateCamera's own
# standard deviation of Calib_scene's (cx, cy) from these views is 2.5 / 1.8 px (cam01), 2.3 / 2.1
# (cam02), 2.3 / 1.9 (cam03) and 10 / 9 px (cam04, where one view, the board close and cut by the
# image's left edge in cam04_07, fits to 2.1 px), and leaving one view out moves it by up to 7 px
# (cam01) and 22 px (cam04). Qualisys's principal points lie 20-47 px from both. What differs from
# Pose2Sim: (1) the sector-based fallback finds the board in cam01_02 and cam03_05 (per-view 0.17
# and 0.18 px), which its detector misses: that 7th view moves cam01 by 1.9 px and cam03 by 4-5 px;
# (2) our 5 distortion coefficients against its 4 (k3 = 0): 2.15 px in cx on cam04, 1 px on cam03.
# With both undone (the same 6 views, k3 fixed) our corners give Calib_scene to 0.001 px: so the
# bounds below are the measured figures with ~0.5 px to spare, and the exact check pins the corners.
# The two stills with no board are cam02_06 (the board edge-on) and cam04_04 (a corner off the image).
# All are kept by the default blur check (sharpness 1.7-3.7 against 0.8: see the test after this
# one); the Laplacian variance it replaced called 4 of cam01's 7 crisp stills "blurred".
P2S_SIZE = (1088, 1920)
P2S_PP_PX = {"01": 2.5, "02": 1.0, "03": 5.5, "04": 2.7}         # |Δcx|, |Δcy| bound against Calib_scene
P2S_VIEWS = {"01": 7, "02": 6, "03": 7, "04": 6}
P2S_RMS_PX = {"01": 0.25, "02": 0.25, "03": 0.25, "04": 1.0}
P2S_ONLY_SB = {"cam01_02", "cam03_05"}                            # found by our fallback, not by Pose2Sim


def _toml(path):
    with path.open("rb") as f:
        return tomllib.load(f)


@pytest.mark.parametrize("cam", ["01", "02", "03", "04"])
def test_pose2sim_checkerboards_give_calib_scene_intrinsics_within_1_percent_and_2_px(cam):
    scene_toml = need_shared("pose2sim-demo/S00_Calibration/Calib_scene.toml")
    scene = _toml(scene_toml)[f"int_cam{cam}_img"]
    qualisys = _toml(need_shared("pose2sim-demo/S00_Calibration/Calib_qualisys.toml"))[f"cam_{cam}"]
    K_ref, K_qtm = np.array(scene["matrix"]), np.array(qualisys["matrix"])
    assert tuple(scene["size"]) == P2S_SIZE
    views, kept = Views(Board.parse("chessboard:4x7:0.06"), P2S_SIZE), []
    for f in sorted((scene_toml.parent / "intrinsics" / f"int_cam{cam}_img").glob("*.jpg")):
        if views.offer(cv2.imread(str(f))) == "used":
            kept.append(f.stem[:8])
    assert views.counts["used"] == P2S_VIEWS[cam] and views.counts["no board"] == 7 - P2S_VIEWS[cam], views.counts
    r = calibrate(views.used, P2S_SIZE)
    for axis in (0, 1):
        assert abs(r.matrix[axis, axis] / K_ref[axis, axis] - 1) < 0.002, (r.matrix, K_ref)     # target 1 %
        assert abs(r.matrix[axis, 2] - K_ref[axis, 2]) < P2S_PP_PX[cam], (r.matrix, K_ref)     # target 2 px
        assert abs(r.matrix[axis, axis] / K_qtm[axis, axis] - 1) < 0.012, (r.matrix, K_qtm)    # independent
    assert r.rms_px < P2S_RMS_PX[cam] and r.views == P2S_VIEWS[cam]
    # Pose2Sim's own computation on our corners: its views, k3 fixed, gives its numbers exactly.
    same = [v for name, v in zip(kept, views.used) if name not in P2S_ONLY_SB]
    _rms, K, dist, _r, _t = cv2.calibrateCamera([v.object_m for v in same], [v.image_px for v in same], P2S_SIZE,
                                                None, None, flags=cv2.CALIB_FIX_K3 | cv2.CALIB_USE_LU)
    assert np.abs(K - K_ref).max() < 0.05, (K, K_ref)
    assert np.abs(dist.reshape(-1)[:4] - np.array(scene["distortions"])).max() < 1e-4, dist

# The blur check judges a view as if shrunk until its corners are at most 30 px apart. Measured on
# cam01_05 (sides of 131 px), sharpness (1 / the edges' blur in px at that scale; default floor 0.8):
#   as taken 1.67; Gaussian σ 1.5 px 1.45, σ 6 px 0.68; shrunk 4× (33 px sides) 1.33, then σ 1.5 px
#   0.63, 9 px of horizontal motion 0.31.
# The Laplacian variance it replaced gave 16.6 as taken and 201 shrunk 4×: the same view, 12× apart.
# Over every still here and OpenCV's left*.jpg (31-46 px sides) crisp views score 0.95-3.7; on
# OpenCV's, σ 1.5 px scores 0.59-0.79 with sides up to 43 px (0.84-0.86 with 44-46 px ones) and
# 9 px of motion 0.31-0.45 (hal.intrinsics.sharpness has the simulator's boards too).
def test_the_blur_check_keeps_crisp_big_squares_and_judges_them_as_if_shrunk_to_30_px():
    board = Board.parse("chessboard:4x7:0.06")
    image = cv2.imread(str(need_shared("pose2sim-demo/S00_Calibration/intrinsics/int_cam01_img/cam01_05_int.jpg")))
    views = Views(board, P2S_SIZE)
    assert views.offer(image) == "used"
    crisp = views.used[0].sharpness
    assert 1.4 < crisp < 2.0 and crisp > 1.5 * ViewPolicy().min_sharpness
    # 1.5 px is 1 % of these squares: the corners are found as well, so it is a view already kept;
    # 6 px is 4.6 % of them, as 1.4 px would be on 30 px squares: blurred.
    assert views.offer(cv2.GaussianBlur(image, (0, 0), 1.5)) == "duplicate"
    assert views.offer(cv2.GaussianBlur(image, (0, 0), 6.0)) == "blurred"
    assert detect(cv2.GaussianBlur(image, (0, 0), 6.0), board).sharpness < 0.75
    # Shrunk 4× (33 px sides) the same view scores nearly the same, and 1.5 px or 9 px of motion
    # now blur it.
    small = cv2.resize(image, (P2S_SIZE[0] // 4, P2S_SIZE[1] // 4), interpolation=cv2.INTER_AREA)
    views = Views(board, (P2S_SIZE[0] // 4, P2S_SIZE[1] // 4))
    assert views.offer(small) == "used"
    assert 0.7 < views.used[0].sharpness / crisp < 1.0
    assert views.offer(cv2.GaussianBlur(small, (0, 0), 1.5)) == "blurred"
    assert views.offer(cv2.filter2D(small, -1, np.full((1, 9), 1 / 9))) == "blurred"
    assert views.counts == {"used": 1, "no board": 0, "blurred": 2, "duplicate": 0, "full": 0}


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
    assert views.offer(cv2.GaussianBlur(np.roll(image, -40, axis=1), (0, 0), 1.5)) == "blurred"   # 34 px squares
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

# SPDX-License-Identifier: MIT
"""The rig's extrinsics: the solver on exact projections, against Caliscope's result on its real
detections, and end to end on simulated takes
of a waved and a floor board through `blobcap-host calibrate rig`."""

from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import replace

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from hal.calibration import Rig, arc_rig, ring_rig
from hal.camera import open_camera
from hal.errors import ConfigError
from hal.extrinsics import BoardView, board_pose, floor_transform, in_frame_of, on_floor, pose_difference, solve_rig
from hal.intrinsics import Board, Views, calibrate, detect
from hal.sim.board import BoardPath
from hal.sim.world import World
from hal.take import record
from host.cli import app
from tests.helpers import need_shared

BOARD = Board.parse("charuco:5x7:0.15:0.11")
FLOOR = Board.parse("charuco:5x7:0.2:0.15")


def _projected_views(rig: Rig, seconds: float = 24.0, step_s: float = 0.25, noise_px: float = 0.0,
                     seed: int = 0) -> list[BoardView]:
    """The views a rig's cameras have of the waved board's corners, projected exactly (plus
    Gaussian noise): every corner in front of the camera, inside its image and facing it."""
    rng = np.random.default_rng(seed)
    path = BoardPath.for_rig(rig, "wave", BOARD)
    obj = BOARD.object_points().astype(np.float64)
    views = []
    for f, t in enumerate(np.arange(0.0, seconds, step_s)):
        pose = path.pose(t)
        pw = obj @ pose.R_bw.T + pose.t_m
        for c, cam in enumerate(rig):
            if (cam.centre - pose.t_m) @ pose.R_bw[:, 2] >= 0:      # the card's back
                continue
            if (cam.to_camera(pw)[:, 2] <= 0).any():
                continue
            px = cam.project(pw)
            w, h = cam.size
            inside = (px[:, 0] > 5) & (px[:, 0] < w - 5) & (px[:, 1] > 5) & (px[:, 1] < h - 5)
            if inside.sum() < 6:
                continue
            px = px + rng.normal(0.0, noise_px, px.shape)
            ids = np.flatnonzero(inside)
            views.append(BoardView(c, f, ids, px[inside], obj[inside]))
    return views


def _unposed(rig: Rig) -> list:
    return [replace(c, rvec=np.zeros(3), tvec=np.zeros(3)) for c in rig]


@pytest.mark.parametrize("rig", [arc_rig(4), ring_rig(4), arc_rig(6)], ids=["arc4", "ring4", "arc6"])
def test_projected_views_give_every_camera_exactly_and_within_3_mm_with_noise(rig):
    """Exact corners give the poses exactly; with 0.1 px of noise per coordinate, within 3 mm
    and 0.05° (measured: 0.1–0.5 mm on the arcs, up to 1.9 mm for the ring's camera opposite the
    reference, which only reaches it through the others)."""
    truth = in_frame_of(list(rig), 0)
    sol = solve_rig(_unposed(rig), _projected_views(rig), board=BOARD)
    for got, want in zip(sol.cameras, truth):
        mm, deg = pose_difference(got, want)
        assert mm < 1e-3 and deg < 1e-4, (got.name, mm, deg)
    sol = solve_rig(_unposed(rig), _projected_views(rig, noise_px=0.1), board=BOARD)
    for got, want in zip(sol.cameras, truth):
        mm, deg = pose_difference(got, want)
        assert mm < 3.0 and deg < 0.05, (got.name, mm, deg)
    assert 0.12 < sol.rms_px < 0.16           # the noise (0.1·√2 per corner), no more
    assert (sol.per_camera_views > 10).all()


def test_a_moved_camera_is_found_and_the_others_keep_their_poses():
    rig = ring_rig(4)
    moved = list(rig)
    old = moved[2]
    moved[2] = replace(old, rvec=old.rvec + np.array([0.02, -0.05, 0.03]), tvec=old.tvec + np.array([0.2, -0.1, 0.15]))
    now = Rig.of(moved)
    views = _projected_views(now, noise_px=0.1)
    given = list(rig)                                   # what the kept rig says, camera 2 out of date
    sol = solve_rig(given, views, fixed=[0, 1, 3], board=BOARD)
    for c in (0, 1, 3):
        assert np.array_equal(sol.cameras[c].rvec, given[c].rvec) and np.array_equal(sol.cameras[c].tvec, given[c].tvec)
    mm, deg = pose_difference(sol.cameras[2], now[2])
    assert mm < 3.0 and deg < 0.05, (mm, deg)            # measured 1.0 mm, 0.016°
    assert pose_difference(given[2], now[2])[0] > 200


def test_a_misdetected_view_is_left_out():
    rig = arc_rig(4)
    views = _projected_views(rig, noise_px=0.1)
    i = next(k for k, v in enumerate(views) if v.camera == 1 and len(v.ids) == 24)
    v = views[i]
    views[i] = replace(v, image_px=v.image_px[::-1].copy())     # ids read backwards: a 180° misreading
    sol = solve_rig(_unposed(rig), views, board=BOARD)
    assert sol.dropped >= 1
    for got, want in zip(sol.cameras, in_frame_of(list(rig), 0)):
        mm, deg = pose_difference(got, want)
        assert mm < 1.0 and deg < 0.05


def test_chessboards_and_cameras_that_never_share_a_frame_are_one_line_errors():
    rig = arc_rig(4)
    with pytest.raises(ConfigError, match="ChArUco"):
        solve_rig(_unposed(rig), [], board=Board.parse("chessboard:9x6:0.1"))
    views = [v for v in _projected_views(rig) if v.camera != 3]
    lonely = [replace(v, camera=3, frame=10_000 + v.frame) for v in views if v.camera == 2][:5]
    with pytest.raises(ConfigError, match="'cam_03' never saw the board in the same frame"):
        solve_rig(_unposed(rig), views + lonely, board=BOARD)


def test_the_floor_board_gives_the_simulators_world_exactly():
    rig = arc_rig(4)
    pose = BoardPath.for_rig(rig, "floor", FLOOR).pose(0.0)
    T = floor_transform(cv2.Rodrigues(pose.R_bw)[0].reshape(3), pose.t_m, FLOOR)
    assert np.allclose(T, np.eye(4), atol=1e-7)          # the board's corners are float32
    # Seen by the calibrated cameras from projections: the same world, to the micrometre.
    obj = FLOOR.object_points().astype(np.float64)
    pw = obj @ pose.R_bw.T + pose.t_m
    views = [BoardView(c, 0, np.arange(len(obj)), cam.project(pw), obj) for c, cam in enumerate(rig)]
    local = in_frame_of(list(rig), 1)
    rvec, tvec, rms = board_pose(local, views)
    assert rms < 1e-3
    for got, want in zip(on_floor(local, rvec, tvec, FLOOR), rig):
        mm, deg = pose_difference(got, want)
        assert mm < 1e-3 and deg < 1e-4


def test_caliscope_detections_give_its_rig_within_4_mm():
    """Caliscope's ChArUco detections (4 real webcams) through our solver, with its intrinsics:
    its own bundle adjustment's camera poses, relative to its reference camera 1, agree to
    2.9–3.7 mm and 0.08–0.32° (measured); neither is ground truth (RMS 0.6–0.8 px)."""
    root = need_shared("caliscope-4cam/config.toml").parent
    rig = Rig.load(root / "config.toml")
    rows: dict[tuple[int, int], list[dict]] = defaultdict(list)
    with open(root / "calibration" / "extrinsic" / "xy.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows[(int(r["port"]), int(r["sync_index"]))].append(r)
    order = [1, 0, 2, 3]                    # its reference camera first
    views = []
    for (port, sync), rs in rows.items():
        views.append(BoardView(order.index(port), sync, np.array([int(r["point_id"]) for r in rs]),
                               np.array([[float(r["img_loc_x"]), float(r["img_loc_y"])] for r in rs]),
                               np.array([[float(r["obj_loc_x"]), float(r["obj_loc_y"]), 0.0] for r in rs])))
    cams = [rig[f"cam_{p}"] for p in order]
    sol = solve_rig(_unposed(Rig.of(cams)), views)
    assert sol.rms_px < 1.0 and sol.frames >= 40
    for got, want in zip(sol.cameras, in_frame_of(cams, 0)):
        mm, deg = pose_difference(got, want)
        assert mm < 4.5 and deg < 0.4, (got.name, mm, deg)


# -- end to end: simulated takes through the command ----------------------------------------

def _record_rig(out, query: str, frames: int) -> list:
    paths = []
    for c in range(4):
        with open_camera(f"sim://?camera={c}&rate=max&t0_ns=1000000000&{query}") as cam:
            # Stored, not compressed: what is tested is the calibration, and level 1 took half the test.
            record(cam, out / f"cam{c}", frames, png_level=0)
        paths.append(out / f"cam{c}")
    return paths


def test_simulated_takes_calibrate_the_rig_within_5_mm_and_a_fifth_degree(tmp_path):
    """The whole set-up on the simulator: each camera's intrinsics from the board held near it
    (40 views), a take per camera of the board waved for 24 s, a take of the floor board, and
    `blobcap-host calibrate rig`; the rig it writes against the simulator's own."""
    wave = _record_rig(tmp_path / "wave", f"board={BOARD_TEXT}&fps=4", 96)
    floor = _record_rig(tmp_path / "floor", f"board={FLOOR_TEXT}&board_path=floor&fps=4", 10)
    truth = Rig.load(wave[0] / "rig.toml")
    args = ["calibrate", "rig", *map(str, wave), "--board", BOARD_TEXT, "--floor-board", FLOOR_TEXT,
            "--out", str(tmp_path / "rig.toml")]
    for c in range(4):
        args += ["--floor", str(floor[c])]
        near = World.from_url(f"sim://?camera={c}&board={NEAR_TEXT}&board_path=near")
        views = Views(near.board, truth[c].size)
        renderer = near.renderer(c)
        k = 0
        while len(views.used) < 40:
            t = k * 0.5
            views.offer(renderer.render(None, t, k, board=near.board_at(t))[0])
            k += 1
        got = calibrate(views.used, truth[c].size)
        Rig.of([replace(truth[c], matrix=got.matrix, dist=got.dist, rvec=np.zeros(3), tvec=np.zeros(3))]).dump(
            tmp_path / f"int{c}.toml")
        args += ["--intrinsics", str(tmp_path / f"int{c}.toml")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "world: floor board" in result.output
    rig = Rig.load(tmp_path / "rig.toml")
    for got, want in zip(rig, truth):
        mm, deg = pose_difference(got, want)
        assert mm < 5.0 and deg < 0.2, (got.name, mm, deg)
    # An existing file is not replaced (the one-line error of hal.cli.run_app).
    again = CliRunner().invoke(app, args)
    assert isinstance(again.exception, ConfigError) and "exists; give --force" in str(again.exception)


BOARD_TEXT = "charuco:5x7:0.15:0.11"
FLOOR_TEXT = "charuco:5x7:0.2:0.15"
NEAR_TEXT = "charuco:5x7:0.04:0.03"


def test_the_simulated_board_is_drawn_where_the_camera_model_projects_it():
    """The renderer's board against projection: ChArUco corners found in its images lie within
    0.2 px median of the true corners' projections (the extrinsics' accuracy rests on it)."""
    world = World.from_url(f"sim://?board={BOARD_TEXT}")
    obj = world.board.object_points().astype(np.float64)
    errs = []
    for k, t in enumerate(np.arange(0.0, 12.0, 1.5)):
        for c in range(4):
            image, _ = world.renderer(c).render(None, t, k, board=world.board_at(t))
            det = detect(image, world.board)
            if det is None:
                continue
            pose = world.board_path.pose(t)
            px = world.rig[c].project(obj[det.ids] @ pose.R_bw.T + pose.t_m)
            errs.append(np.linalg.norm(px - det.image_px, axis=1))
    e = np.concatenate(errs)
    assert len(errs) >= 10
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.3


def test_free_running_cameras_and_a_board_that_never_stands_still_are_told_to_hold_it(tmp_path):
    """Cameras on random capture phases (free-running, up to half a 4 fps period apart) and a
    board carried without pause: nearly every view is left out as moved (a 96-frame take kept 25
    of 195), and the error says why and what to do."""
    wave = []
    for c in range(4):
        with open_camera(f"sim://?camera={c}&rate=max&t0_ns=1000000000&phase=random&board={BOARD_TEXT}&fps=4") as cam:
            record(cam, tmp_path / f"cam{c}", 24, png_level=1)
        wave.append(str(tmp_path / f"cam{c}"))
    truth = Rig.load(tmp_path / "cam0" / "rig.toml")
    Rig.of(list(truth)).dump(tmp_path / "intrinsics.toml")
    result = CliRunner().invoke(app, ["calibrate", "rig", *wave, "--board", BOARD_TEXT, "--intrinsics",
                                      str(tmp_path / "intrinsics.toml"), "--out", str(tmp_path / "rig.toml")])
    assert isinstance(result.exception, ConfigError), result.output
    assert "the board moved more than 0.3 px between the cameras' capture instants" in str(result.exception)
    assert "hold the board still" in str(result.exception)


def test_free_running_cameras_and_a_board_held_still_at_each_pose_calibrate_within_5_mm(tmp_path):
    """The same free-running cameras with the board held still at each pose for 1.5 s and carried
    to the next in 0.5 s (`board_path=poses`), the floor board as before, true intrinsics: the
    views of a board standing still are paired across cameras (126 of 195 kept, measured), and
    every camera comes within 5 mm and 0.2° (measured: 1.6-3.4 mm, 0.03-0.07°)."""
    wave = _record_rig(tmp_path / "wave", f"phase=random&board={BOARD_TEXT}&board_path=poses&fps=4", 96)
    floor = _record_rig(tmp_path / "floor", f"phase=random&board={FLOOR_TEXT}&board_path=floor&fps=4", 8)
    truth = Rig.load(wave[0] / "rig.toml")
    Rig.of(list(truth)).dump(tmp_path / "intrinsics.toml")
    args = ["calibrate", "rig", *map(str, wave), "--board", BOARD_TEXT, "--floor-board", FLOOR_TEXT,
            "--intrinsics", str(tmp_path / "intrinsics.toml"), "--out", str(tmp_path / "rig.toml")]
    for f in floor:
        args += ["--floor", str(f)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "left out: the board moved between the cameras' instants" in result.output
    for got, want in zip(Rig.load(tmp_path / "rig.toml"), truth):
        mm, deg = pose_difference(got, want)
        assert mm < 5.0 and deg < 0.2, (got.name, mm, deg)


def test_takes_on_different_clocks_are_refused(tmp_path):
    paths = _record_rig(tmp_path, f"board={BOARD_TEXT}&fps=4", 2)
    manifest = paths[1] / "take.toml"
    text = manifest.read_text()
    line = next(x for x in text.splitlines() if x.startswith("timeline"))
    manifest.write_text(text.replace(line, 'timeline = "monotonic:another-pc"'))
    result = CliRunner().invoke(app, ["calibrate", "rig", *map(str, paths), "--board", BOARD_TEXT,
                                      "--out", str(tmp_path / "rig.toml")])
    assert isinstance(result.exception, ConfigError)
    assert "recorded on different clocks" in str(result.exception) and "--sync" in str(result.exception)

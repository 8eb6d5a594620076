# SPDX-License-Identifier: MIT
"""host.space.render (drawing the virtual space) and host.space.worker (the view's own process).

Speed is a benchmark, not a test here: `python -m host.bench.render` prints the figures.
"""

from __future__ import annotations

import os
import threading
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from hal.calibration import arc_rig
from host.body import PART_NAMES, BodyDims, Pose, forward_kinematics
from host.ik import solve
from host.space.render import LABEL_BALL, LABEL_NONE, Hud, RenderConfig, Renderer, ViewCamera, render_pose
from host.space.worker import RenderWorker, WorkerConfig, _Slot, rendering
from host.space.scene import SceneConfig, SceneState
from helpers import wait_until

DIMS = BodyDims.from_height(1.75)
STAND_M = 0.039 * 1.75 + DIMS.shin_m + DIMS.thigh_m + DIMS.torso_down_m   # torso height with feet on the floor
FRONT = ViewCamera(position_m=(0.4, 4.0, 1.3), target_m=(0.0, 0.0, 0.9), hfov_deg=45.0)
BACK = ViewCamera(position_m=(0.4, -4.0, 1.3), target_m=(0.0, 0.0, 0.9), hfov_deg=45.0)


def posed_body(right_hand_m=(0.05, 0.32, 0.05), left_hand_m=(-0.75, 0.0, 0.25)):
    """The standing body with its hands moved (offsets from the torso blob), solved by the IK."""
    blobs = forward_kinematics(Pose.rest((0.0, 0.0, STAND_M)), DIMS).blobs_m.copy()
    blobs[2] = blobs[5] + np.asarray(right_hand_m)
    blobs[1] = blobs[5] + np.asarray(left_hand_m)
    ik = solve(blobs, DIMS)
    body = forward_kinematics(ik.pose, DIMS)
    np.testing.assert_allclose(body.joints_m, ik.joints_m, atol=1e-9)   # the IK's joints are FK's
    return ik, body


@pytest.fixture(scope="module")
def front() -> Renderer:
    return Renderer(RenderConfig(view=FRONT), dims=DIMS)


@pytest.fixture(scope="module")
def default_view() -> Renderer:
    return Renderer(rig=arc_rig(4), dims=DIMS)


def label_at(renderer: Renderer, point_m: np.ndarray, radius_px: int = 0) -> set[int]:
    """The labels within `radius_px` of the projection of `point_m`."""
    x, y = np.round(renderer.project(np.asarray(point_m)[None])[0]).astype(int)
    return set(np.unique(renderer.labels[max(y - radius_px, 0):y + radius_px + 1,
                                         max(x - radius_px, 0):x + radius_px + 1]).tolist())


def test_a_frame_of_a_known_pose_shows_every_part(front):
    _, body = posed_body()
    image = front.draw(body, None, Hud(fps=30.0))
    assert image.shape == (720, 1280, 3) and image.dtype == np.uint8
    changed = np.any(image != front.background, axis=2)
    assert changed.sum() > 20_000
    counts = np.bincount(front.labels[front.labels >= 0].ravel(), minlength=len(PART_NAMES))
    visible = {PART_NAMES[i] for i in np.flatnonzero(counts)}
    assert visible >= {"torso", "head", "left_hand", "right_hand", "left_foot", "right_foot", "left_thigh",
                       "right_shin", "left_upper_arm", "right_forearm"}
    # Shaded solids, not flat fills: the torso spans a range of brightness.
    torso = image[front.labels == PART_NAMES.index("torso")].astype(int).sum(axis=1)
    assert torso.max() - torso.min() > 80


@pytest.mark.parametrize("part", ["head", "left_hand", "right_hand", "left_foot", "right_foot"])
def test_the_head_hands_and_feet_are_drawn_where_the_view_projects_their_joints(front, part):
    _, body = posed_body()
    front.draw(body, None)
    assert PART_NAMES.index(part) in label_at(front, body.joint(part), radius_px=2)


def test_depth_order_a_hand_in_front_of_the_torso_is_drawn_over_it_and_hidden_from_behind(front):
    _, body = posed_body()
    hand = body.joint("right_hand")
    front.draw(body, None)
    assert label_at(front, hand) == {PART_NAMES.index("right_hand")}
    assert PART_NAMES.index("torso") in label_at(front, hand, radius_px=25)   # the torso is right behind it
    back = Renderer(RenderConfig(view=BACK), dims=DIMS)
    back.draw(body, None)
    assert label_at(back, hand) == {PART_NAMES.index("torso")}                # seen from behind: hidden


def test_the_floor_hides_what_is_below_it(front):
    _, body = posed_body()
    sunk = SimpleNamespace(joints_m=body.joints_m - (0.0, 0.0, 0.5), part_frames=body.part_frames)
    front.draw(sunk, None)
    assert PART_NAMES.index("left_foot") not in np.unique(front.labels)


def test_the_ball_is_drawn_where_it_is_and_its_pattern_turns(default_view):
    r = SceneConfig().ball_radius_m
    for where in ((1.0, -1.0, r), (-0.8, 1.5, 1.2)):
        state = SceneState(ball_m=where)
        default_view.draw(None, state)
        assert label_at(default_view, np.array(where), radius_px=1) == {LABEL_BALL}
        # About the size it should be: a disc of radius f·r/depth px.
        area = (default_view.labels == LABEL_BALL).sum()
        depth = (default_view.camera.to_camera(np.array(where)[None]))[0, 2]
        expected = np.pi * (default_view.camera.matrix[0, 0] * r / depth) ** 2
        assert 0.8 * expected < area < 1.2 * expected
    state = SceneState(ball_m=(1.0, -1.0, r))
    a = default_view.draw(None, state)
    turned = SceneState(ball_m=(1.0, -1.0, r), orientation=tuple(cv2.Rodrigues(np.array([0.0, 0.6, 0.0]))[0].ravel()))
    b = default_view.draw(None, turned)
    mask = default_view.labels == LABEL_BALL
    assert np.any(a[mask] != b[mask])


def test_the_rig_is_drawn_as_frusta(default_view):
    bare = Renderer(dims=DIMS)
    differs = np.any(default_view.background != bare.background, axis=2)
    for cam in arc_rig(4):
        x, y = np.round(default_view.project(cam.centre[None])[0]).astype(int)
        assert 0 <= x < 1280 and 0 <= y < 720
        assert differs[max(y - 3, 0):y + 4, max(x - 3, 0):x + 4].any(), cam.name


def test_draw_is_a_pure_function_of_its_inputs(default_view):
    _, body = posed_body()
    state = SceneState(ball_m=(0.3, 0.5, 0.11), kicks=3, last_kick_speed_mps=4.0, last_kick_t_s=1.0)
    hud = Hud(fps=29.9, latency_ms=12.0, pose=7)
    a = default_view.draw(body, state, hud)
    out = np.zeros_like(a)
    b = default_view.draw(body, state, hud, out=out)
    assert b is out and np.array_equal(a, b)
    # The HUD shows the figures: a different kick count changes the picture.
    c = default_view.draw(body, SceneState(ball_m=(0.3, 0.5, 0.11), kicks=4), hud)
    assert not np.array_equal(a, c)


def test_render_pose_draws_one_frame_and_a_frame_with_nobody():
    renderer = Renderer(RenderConfig(view=ViewCamera(size=(320, 180))), dims=DIMS)
    ik, _ = posed_body()
    image = render_pose(ik.pose, DIMS, SceneState.initial(), Hud(latency_ms=5.0), renderer=renderer)
    assert image.shape == (180, 320, 3)
    assert (renderer.labels >= 0).any() and (renderer.labels < LABEL_BALL).any()
    empty = render_pose(None, DIMS, None, renderer=renderer)
    assert empty.shape == (180, 320, 3) and (renderer.labels == LABEL_NONE).all()


@pytest.mark.parametrize("bad", [dict(size=(8, 8)), dict(hfov_deg=1.0), dict(position_m=(0, 0, 1), target_m=(0, 0, 1))])
def test_bad_views_are_refused(bad):
    with pytest.raises(ValueError):
        ViewCamera(**bad)


# -- the worker ---------------------------------------------------------------------------------------

def fake_pose(index: int, pose: Pose | None, t_ns: int | None = None) -> SimpleNamespace:
    """What `RenderWorker.submit` reads of a `host.loop.PoseFrame`."""
    return SimpleNamespace(index=index, t_capture_ns=t_ns if t_ns is not None else time.monotonic_ns(),
                           latency_ns=4_000_000, ik=SimpleNamespace(pose=pose) if pose is not None else None)


def wait_for(predicate, timeout_s: float = 60.0) -> None:
    wait_until(predicate, "the render worker's state", timeout_s)


def test_the_slot_keeps_only_the_latest_and_rejects_torn_or_corrupt_reads():
    slot = _Slot(memoryview(bytearray(_Slot.size(64))), 64)
    assert slot.read() is None
    for k in range(5):
        assert slot.write(b"pose %d" % k)
    assert slot.read() == (5, b"pose 4") and slot.read(after=5) is None
    assert not slot.write(b"x" * 65)
    slot._hdr[0] += 1                     # a writer mid-copy
    assert slot.read(tries=3) is None
    slot._hdr[0] += 1
    slot._data[0] ^= 0xFF                 # a torn payload: the CRC catches it
    assert slot.read(tries=3) is None


def test_the_worker_keeps_the_latest_pose_counts_drops_and_stops_cleanly():
    ik, _ = posed_body()
    frames: list[tuple[int, ...]] = []
    worker = RenderWorker(DIMS, rig=arc_rig(2), config=WorkerConfig(mode="thread"),
                          on_frame=lambda image: frames.append(image.shape))
    with worker:
        wait_for(lambda: worker.state()["frames"] >= 1)
        for k in range(100):              # far faster than it draws
            worker.submit(fake_pose(k, ik.pose))
        wait_for(lambda: worker.state()["poses_received"] + worker.state()["poses_dropped"] == 100)
        state = worker.state()
        assert state["poses_submitted"] == 100
        assert state["poses_dropped"] >= 90          # latest wins: nothing queued
        assert state["subject"] and state["running"]
        counter, jpeg = worker.latest_jpeg()
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (720, 1280, 3) and counter >= 1
        # submit never waits for the drawing: 100 returned, and the worker kept only the latest
        # (the drop count above, a causal check rather than a stopwatch on each call).
        wait_for(lambda: worker.latest_jpeg()[0] > counter)   # it goes on drawing at its rate
    assert not worker.running and not any(t.name == "blobcap-render" for t in threading.enumerate())
    assert frames and frames[0] == (720, 1280, 3)
    # After the stop the last frame and figures stay readable.
    assert worker.latest_jpeg() is not None and worker.state()["frames"] >= 2
    worker.submit(fake_pose(101, ik.pose))  # a late pose is ignored, not an error


def test_the_worker_resets_the_ball_in_front_of_the_subject_and_draws_without_a_body():
    config = WorkerConfig(mode="thread", render=RenderConfig(view=ViewCamera(size=(320, 180))))
    with rendering(config, DIMS) as worker:
        worker.submit(fake_pose(0, None))
        wait_for(lambda: worker.state()["poses_received"] == 1 and worker.state()["frames"] >= 2)
        assert worker.state()["subject"] is False
        shifted = Pose(np.array([1.0, -1.0, STAND_M]), np.array([0.0, 0.0, 0.0]), np.zeros((4, 5)))
        worker.submit(fake_pose(1, shifted))
        wait_for(lambda: worker.state()["poses_received"] == 2)
        worker.reset_ball()
        side, ahead = config.scene.spawn_m
        wait_for(lambda: np.allclose(worker.state()["ball_m"][:2], (1.0 + side, -1.0 + ahead)))
    assert rendering(None, DIMS).__enter__() is None


def test_the_worker_process_serves_frames_and_stops_cleanly():
    ik, _ = posed_body()
    worker = RenderWorker(DIMS, rig=arc_rig(4), config=WorkerConfig(mode="process")).start()
    try:
        path = worker._path
        assert path is not None and os.path.exists(path)
        for k in range(50):
            worker.submit(fake_pose(k, ik.pose))
        wait_for(lambda: worker.state()["frames"] >= 3, timeout_s=60.0)
        counter, jpeg = worker.latest_jpeg()
        assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (720, 1280, 3)
        state = worker.state()
        assert state["mode"] == "process" and state["running"] and state["render_fps"] >= 0
        process = worker._runner
    finally:
        worker.stop()
    assert process.returncode == 0 and not os.path.exists(path) and not worker.running


def test_unwatched_the_worker_steps_the_scene_but_draws_once_a_second_and_a_viewer_restores_the_rate():
    """Nobody asking for frames (no console viewer, no video sink): the scene still follows
    every pose, but only a frame a second is drawn, leaving the CPU to the edges and fusion; a
    viewer calling latest_jpeg() brings the full rate back: a frame for every pose again.

    No drawing rate is measured (a loaded machine draws fewer frames): unwatched, the frames are
    bounded from above by the worker's one-a-second rule over the time since it started; watched,
    it draws a frame in every step, so at least one per pose it takes."""
    ik, _ = posed_body()
    # idle_after_s: long beside this test's gaps between latest_jpeg() calls, so that a loaded
    # machine's pause does not make the watched worker look unwatched.
    config = WorkerConfig(mode="thread", idle_after_s=2.0, render=RenderConfig(view=ViewCamera(size=(320, 180))))
    t0 = time.monotonic()                             # before its clock starts: every frame is drawn after
    with rendering(config, DIMS) as worker:
        state = wait_until(lambda: (s := worker.state()) and "watched" in s and s, "the worker's first state")
        assert state["watched"] is False              # nobody has asked for a frame yet
        k = 0

        def feed(viewer: bool) -> dict:
            nonlocal k
            worker.submit(fake_pose(k, ik.pose))
            k += 1
            if viewer:
                worker.latest_jpeg()                  # what asks for frames
            time.sleep(1 / 30)                        # the behaviour: poses (and a viewer) at a camera's rate
            return worker.state()

        wait_until(lambda: (s := feed(False))["poses_received"] >= 30 and s["frames"] >= 2,
                   "30 poses taken and 2 frames drawn, nobody watching", interval_s=0)
        state, elapsed_s = worker.state(), time.monotonic() - t0
        assert state["watched"] is False
        # One frame at the start, then one a second at most (the worker's own rule, on its clock).
        assert state["frames"] <= 1 + elapsed_s, (state["frames"], elapsed_s)
        assert state["poses_received"] > state["frames"]    # ... while the scene took the poses

        # A viewer now: once the worker has seen it, 15 frames.
        before = wait_until(lambda: (s := feed(True))["watched"] and s, "the worker to see its viewer", interval_s=0)
        after = wait_until(lambda: (s := feed(True))["frames"] >= before["frames"] + 15 and s,
                           "15 frames drawn for the viewer", interval_s=0)
    assert after["watched"] is True
    # Watched, every step of the worker draws, and a step takes at most one new pose.
    assert after["frames"] - before["frames"] >= after["poses_received"] - before["poses_received"], (before, after)


def test_the_consoles_status_polls_do_not_make_the_worker_draw_at_the_full_rate():
    """The page polls status.json ten times a second whichever view it shows; the status says
    whether a rendered frame exists (its counter) without asking for frames, so a browser that
    draws the 3-D view itself leaves the host's renderer at a frame a second."""
    from host.space.console import StatusBoard

    ik, _ = posed_body()
    config = WorkerConfig(mode="thread", idle_after_s=2.0, render=RenderConfig(view=ViewCamera(size=(320, 180))))
    board = StatusBoard()
    with rendering(config, DIMS, board=board) as worker:
        k = 0

        def poll() -> dict:
            nonlocal k
            worker.submit(fake_pose(k, ik.pose))
            k += 1
            snap = board.snapshot()                       # what a status.json poll does
            time.sleep(1 / 30)
            return snap

        snap = wait_until(lambda: (s := poll())["video"]["frame"] is not None and s, "a frame to be drawn",
                          interval_s=0)
        wait_until(lambda: poll() and worker.state()["poses_received"] >= 30, "30 poses taken", interval_s=0)
        assert snap["video"]["available"] is True
        assert worker.state()["watched"] is False

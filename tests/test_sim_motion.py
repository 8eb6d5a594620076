# SPDX-License-Identifier: MIT
"""The simulated performer and its built-in motions: rigid bones, on the floor, facing the cameras."""

from __future__ import annotations

import numpy as np
import pytest

from hal.calibration import arc_rig
from hal.sim.motions import PROCEDURAL, ProceduralMotion, segment_lengths
from hal.sim.performer import FOOT_PARTS, Body
from hal.sim.truth import BLOB_NAMES, JOINT_NAMES, PART_NAMES

TIMES = np.arange(0.0, 8.0, 1 / 15)
J = {n: i for i, n in enumerate(JOINT_NAMES)}
B = {n: i for i, n in enumerate(BLOB_NAMES)}


@pytest.fixture(scope="module", params=PROCEDURAL)
def motion(request):
    m = ProceduralMotion(request.param)
    return m, [m.pose_and_solids(t) for t in TIMES]


def test_bones_and_solids_keep_their_size(motion):
    m, frames = motion
    lengths = np.array([segment_lengths(p) for p, _ in frames])
    np.testing.assert_allclose(lengths, lengths[0][None, :].repeat(len(lengths), 0), atol=1e-12)
    body = m.body
    np.testing.assert_allclose(lengths[0], [body.upper_arm_m, body.forearm_m, body.thigh_m, body.shank_m] * 2)
    halves = np.array([s.half_m for _, s in frames])
    np.testing.assert_allclose(halves, halves[0][None, :].repeat(len(halves), 0), atol=1e-12)
    for _, s in frames[:5]:
        gram = np.einsum("kij,kil->kjl", s.frame, s.frame)      # orthonormal frames
        np.testing.assert_allclose(gram, np.eye(3)[None].repeat(15, 0), atol=1e-12)


def test_motion_is_a_deterministic_function_of_time(motion):
    m, frames = motion
    again = ProceduralMotion(m.name)
    for t, (pose, solids) in zip(TIMES[::7], frames[::7]):
        p2, s2 = again.pose_and_solids(float(t))
        np.testing.assert_array_equal(p2.joints_m, pose.joints_m)
        np.testing.assert_array_equal(s2.centre_m, solids.centre_m)
        np.testing.assert_array_equal(s2.frame, solids.frame)


def test_stands_on_the_floor(motion):
    m, frames = motion
    for _, s in frames:
        assert abs(s.lowest_z(FOOT_PARTS)) < 1e-9      # the lower foot touches the floor
        assert s.lowest_z() > -1e-9                    # nothing goes through it


def test_faces_the_camera_arc(motion):
    m, frames = motion
    if m.name == "turn":
        pytest.skip("turn turns: test_turn_makes_a_full_turn_on_the_spot")
    fwd = np.array([p.pelvis_R[:, 1] for p, _ in frames])
    assert np.all(fwd[:, 1] > np.cos(np.radians(30)))
    for p, _ in frames:
        assert p.joint("left_hip")[0] < p.joint("right_hip")[0]          # the subject's left is −x
        assert p.joint("left_shoulder")[0] < p.joint("right_shoulder")[0]


def test_stays_in_view_of_the_default_rig_with_margin(motion):
    m, frames = motion
    for n in (1, 4, 16):
        rig = arc_rig(n)
        for _, s in frames[::3]:
            a, b = s.ends_m()
            pts = np.concatenate([a, b, s.centre_m])
            pad = s.radii_m.max(axis=1)
            for cam in rig:
                px = cam.project(pts)
                r_px = cam.matrix[0, 0] * np.tile(pad, 3) / cam.to_camera(pts)[:, 2]
                w, h = cam.size
                assert np.all(px - r_px[:, None] > 20) and np.all(px[:, 0] + r_px < w - 20) \
                    and np.all(px[:, 1] + r_px < h - 20), (m.name, n, cam.name)


def test_human_proportions():
    for height in (1.55, 1.75, 1.95):
        m = ProceduralMotion("idle", Body(height))
        _, s = m.pose_and_solids(0.0)
        head_top = s.centre_m[0, 2] + s.radii_m[0, 2]
        assert abs(head_top - height) < 0.02 * height
        assert abs(s.blob_centres_m[B["torso"], 2] / height - 0.72) < 0.03
        span = np.ptp(s.centre_m[:, 0])
        assert 0.25 * height < span < 0.45 * height


def test_exercise_stretches_both_arms_to_each_side_in_turn():
    m = ProceduralMotion("exercise")
    left = m.solids(1.0).blob_centres_m          # sin peak: stretched to the subject's left (−x)
    right = m.solids(3.0).blob_centres_m
    for hand in ("left_hand", "right_hand"):
        assert left[B[hand], 0] < -0.1 and right[B[hand], 0] > 0.1
    assert left[B["left_hand"], 0] < -0.7 and right[B["right_hand"], 0] > 0.7   # the leading arm reaches out
    np.testing.assert_allclose(m.solids(5.0).centre_m, m.solids(1.0).centre_m, atol=1e-12)   # 4 s period
    # Hands at shoulder height, in front of the body when crossing.
    assert abs(left[B["right_hand"], 2] - m.pose(1.0).joint("right_shoulder")[2]) < 0.15
    assert left[B["right_hand"], 1] > 0.15


def test_kick_lifts_the_right_foot_forward_while_standing_on_the_left():
    m = ProceduralMotion("kick")
    frames = [m.pose_and_solids(t) for t in np.arange(0.0, 2.5, 0.02)]
    right = np.array([s.blob_centres_m[B["right_foot"]] for _, s in frames])
    left_low = np.array([s.lowest_z([PART_NAMES.index("left_foot")]) for _, s in frames])
    assert right[:, 2].max() > 0.6 and right[np.argmax(right[:, 2]), 1] > 0.4
    assert np.abs(left_low).max() < 0.002


def test_walk_alternates_feet_and_drifts_slowly():
    m = ProceduralMotion("walk")
    frames = [m.pose_and_solids(t) for t in np.arange(0.0, 26.0, 0.05)]
    lz = np.array([s.lowest_z([PART_NAMES.index("left_foot")]) for _, s in frames])
    rz = np.array([s.lowest_z([PART_NAMES.index("right_foot")]) for _, s in frames])
    assert lz.max() > 0.05 and rz.max() > 0.05 and (np.minimum(lz, rz) < 1e-9).all()
    pelvis = np.array([p.joints_m[[J["left_hip"], J["right_hip"]]].mean(0) for p, _ in frames])
    assert 0.8 < np.ptp(pelvis[:, 0]) < 1.15 and np.ptp(pelvis[:, 1]) < 0.6
    assert np.abs(np.diff(pelvis[:, 0])).max() < 0.05


def test_unknown_motion_is_refused():
    with pytest.raises(ValueError, match="dance"):
        ProceduralMotion("dance")


def test_turn_makes_a_full_turn_on_the_spot():
    from hal.sim.motions import TURN_PERIOD_S

    m = ProceduralMotion("turn")
    times = np.arange(0.0, TURN_PERIOD_S, 0.25)
    poses = [m.pose(t) for t in times]
    heading = np.unwrap([np.arctan2(-p.pelvis_R[0, 1], p.pelvis_R[1, 1]) for p in poses])
    assert heading[-1] - heading[0] == pytest.approx(2 * np.pi * (1 - 0.25 / TURN_PERIOD_S), abs=0.05)
    assert np.all(np.diff(heading) > 0)                              # counter-clockwise throughout
    pelvis = np.array([p.joint("left_hip") + p.joint("right_hip") for p in poses]) / 2
    assert np.abs(pelvis[:, :2]).max() < 0.1                         # on the spot

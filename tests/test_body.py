# SPDX-License-Identifier: MIT
"""host.body: the 14-part, 23-DOF model, its dimensions and forward kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.wire import BLOB_NAMES
from host.body import (
    ANGLE_NAMES,
    BLOB_JOINTS,
    JOINT_NAMES,
    LIMB_NAMES,
    PART_NAMES,
    POSE_LIMBS,
    POSE_SIZE,
    POSE_TORSO,
    POSE_TRANSLATION,
    BodyDims,
    Pose,
    forward_kinematics,
    rot_x,
    rot_y,
    rot_z,
    torso_rotation,
)

DIMS = BodyDims.from_height(1.75)

angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
coords = st.floats(-10.0, 10.0, allow_nan=False)


@st.composite
def poses(draw) -> Pose:
    return Pose(np.array([draw(coords) for _ in range(3)]), np.array([draw(angles) for _ in range(3)]),
                np.array([[draw(angles) for _ in range(5)] for _ in range(4)]))


def test_model_has_14_parts_and_23_rotational_dof():
    assert len(PART_NAMES) == 14
    assert len(ANGLE_NAMES) == 23 and len(set(ANGLE_NAMES)) == 23
    assert POSE_SIZE == 26 == 3 + 23
    assert LIMB_NAMES == ("left_arm", "right_arm", "left_leg", "right_leg")
    for name in ("neck", "head", "left_shoulder", "right_elbow", "left_wrist", "right_hand", "left_hip",
                 "right_knee", "left_ankle", "right_foot", "torso"):
        assert name in JOINT_NAMES
    # The blob rows name the blob parts, in BLOB_NAMES order.
    assert tuple(JOINT_NAMES[j] for j in BLOB_JOINTS) == BLOB_NAMES


def test_proportions_are_drillis_contini_fractions_of_height():
    h = 1.80
    d = BodyDims.from_height(h)
    assert d.height_m == h
    assert d.upper_arm_m == pytest.approx(0.186 * h) and d.forearm_m == pytest.approx(0.146 * h)
    assert d.thigh_m == pytest.approx((0.530 - 0.285) * h) and d.shin_m == pytest.approx((0.285 - 0.039) * h)
    # Shoulders at 0.818 H, hips at 0.530 H, head centre at 0.935 H when standing on z = 0,
    # with the torso blob (the shirt's torso, waist to collar) at 0.740 H.
    pose = Pose.rest((0.0, 0.0, 0.740 * h))
    fk = forward_kinematics(pose, d)
    assert fk.joint("right_shoulder")[2] == pytest.approx(0.818 * h)
    assert fk.joint("left_hip")[2] == pytest.approx(0.530 * h)
    assert fk.joint("head")[2] == pytest.approx(0.935 * h)
    assert fk.joint("right_ankle")[2] == pytest.approx(0.039 * h)


@pytest.mark.parametrize("field, value", [("upper_arm_m", 0.0), ("thigh_m", -0.1), ("forearm_m", float("nan")),
                                          ("hand_m", -0.01), ("shin_m", 25.0), ("torso_up_m", "0.2")])
def test_dims_are_validated_naming_the_field(field, value):
    kwargs = {f: getattr(DIMS, f) for f in DIMS.__dataclass_fields__}
    kwargs[field] = value
    with pytest.raises(ValueError, match=f"BodyDims.{field}"):
        BodyDims(**kwargs)


def test_zero_end_offsets_are_allowed_and_height_is_checked():
    kwargs = {f: getattr(DIMS, f) for f in DIMS.__dataclass_fields__}
    kwargs.update(hand_m=0.0, foot_forward_m=0.0, foot_down_m=0.0, hip_half_width_m=0.0, height_m=None)
    d = BodyDims(**kwargs)
    assert d.link2_m[0] == d.forearm_m and d.end_angle_rad[2] == 0.0
    for bad in (0.2, 3.0, float("inf")):
        with pytest.raises(ValueError, match="height_m"):
            BodyDims.from_height(bad)


def test_rotations_are_right_handed():
    ex, ey, ez = np.eye(3)
    np.testing.assert_allclose(rot_z(math.pi / 2) @ ex, ey, atol=1e-15)
    np.testing.assert_allclose(rot_x(math.pi / 2) @ ey, ez, atol=1e-15)
    np.testing.assert_allclose(rot_y(math.pi / 2) @ ez, ex, atol=1e-15)


def test_rest_pose_stands_upright_facing_plus_y():
    fk = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), DIMS)
    j = fk.joint
    assert j("right_shoulder")[0] > 0 > j("left_shoulder")[0]          # subject's right is +x
    assert j("head")[2] > j("neck")[2] > j("torso")[2] > j("left_hip")[2]
    for side in ("left", "right"):
        # Arms hang: elbow, wrist, hand centre straight below the shoulder, in that order.
        xs = [j(f"{side}_{n}") for n in ("shoulder", "elbow", "wrist", "hand")]
        assert all(abs(p[0] - xs[0][0]) < 1e-12 and abs(p[1]) < 1e-12 for p in xs)
        assert xs[0][2] > xs[1][2] > xs[2][2] > xs[3][2]
        # The foot centre is forward of (+y) and below the ankle.
        assert j(f"{side}_foot")[1] == pytest.approx(DIMS.foot_forward_m)
        assert j(f"{side}_foot")[2] == pytest.approx(j(f"{side}_ankle")[2] - DIMS.foot_down_m)
    np.testing.assert_allclose(fk.blobs_m[BLOB_NAMES.index("torso")], (0.0, 0.0, 1.0))


def test_pan_turns_the_body_about_its_axis():
    rb = torso_rotation(np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(rb[:, 1], (-1.0, 0.0, 0.0), atol=1e-15)   # faces −x after a left turn
    fk = forward_kinematics(Pose(np.zeros(3), np.array([0.0, 0.0, math.pi / 2]), np.zeros((4, 5))), DIMS)
    assert fk.joint("right_shoulder")[1] > 0                               # right side now at +y


def test_pose_vector_layout_round_trips():
    rng = np.random.default_rng(3)
    v = rng.normal(size=POSE_SIZE)
    p = Pose.from_vector(v)
    np.testing.assert_array_equal(p.as_vector(), v)
    np.testing.assert_array_equal(p.translation_m, v[POSE_TRANSLATION])
    np.testing.assert_array_equal(p.torso_rad, v[POSE_TORSO])
    np.testing.assert_array_equal(p.limbs_rad.ravel(), v[POSE_LIMBS])
    assert p.angles_rad().shape == (23,)
    with pytest.raises(ValueError, match="limbs_rad"):
        Pose(np.zeros(3), np.zeros(3), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="translation_m"):
        Pose(np.array([0.0, np.nan, 0.0]), np.zeros(3), np.zeros((4, 5)))
    with pytest.raises(ValueError):
        p.limbs_rad[0, 0] = 1.0   # read-only


@settings(max_examples=300, deadline=None)
@given(poses())
def test_fk_keeps_every_segment_rigid_for_any_pose(pose):
    fk = forward_kinematics(pose, DIMS)
    j = fk.joint
    dist = lambda a, b: float(np.linalg.norm(j(a) - j(b)))  # noqa: E731
    assert np.isfinite(fk.joints_m).all()
    for side in ("left", "right"):
        assert dist(f"{side}_shoulder", f"{side}_elbow") == pytest.approx(DIMS.upper_arm_m, abs=1e-12)
        assert dist(f"{side}_elbow", f"{side}_wrist") == pytest.approx(DIMS.forearm_m, abs=1e-12)
        assert dist(f"{side}_wrist", f"{side}_hand") == pytest.approx(DIMS.hand_m, abs=1e-12)
        # The hand centre is on the forearm's axis, beyond the wrist.
        assert dist(f"{side}_elbow", f"{side}_hand") == pytest.approx(DIMS.forearm_m + DIMS.hand_m, abs=1e-12)
        assert dist(f"{side}_hip", f"{side}_knee") == pytest.approx(DIMS.thigh_m, abs=1e-12)
        assert dist(f"{side}_knee", f"{side}_ankle") == pytest.approx(DIMS.shin_m, abs=1e-12)
        assert dist(f"{side}_ankle", f"{side}_foot") == pytest.approx(math.hypot(DIMS.foot_forward_m, DIMS.foot_down_m),
                                                                      abs=1e-12)
        assert DIMS.link2_m[2] == DIMS.shin_m      # the legs' link 2 ends at the ankle
        assert dist("torso", f"{side}_shoulder") == pytest.approx(math.hypot(DIMS.torso_up_m, DIMS.shoulder_half_width_m),
                                                                  abs=1e-12)
    assert dist("torso", "head") == pytest.approx(DIMS.head_above_torso_m, abs=1e-12)
    assert dist("left_shoulder", "right_shoulder") == pytest.approx(2 * DIMS.shoulder_half_width_m, abs=1e-12)
    # Part frames are rotations.
    f = fk.part_frames
    np.testing.assert_allclose(f @ np.swapaxes(f, 1, 2), np.broadcast_to(np.eye(3), f.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-12)
    # The foot stays flat and points along the heading: its offset is fixed in the pan frame,
    # forward (+y) and down (−z), whatever the shin does.
    heading = rot_z(float(pose.torso_rad[2]))
    for k, side in ((PART_NAMES.index("left_foot"), "left"), (PART_NAMES.index("right_foot"), "right")):
        np.testing.assert_allclose(f[k], heading, atol=1e-12)
        local = heading.T @ (j(f"{side}_foot") - j(f"{side}_ankle"))
        np.testing.assert_allclose(local, (0.0, DIMS.foot_forward_m, -DIMS.foot_down_m), atol=1e-12)


def test_measurements_replace_the_models_proportions_and_measured_legs_keep_the_feet_on_the_floor():
    from host.body import Measurements

    model = BodyDims.from_height(1.75)
    tape = Measurements(shoulder_width_m=0.34, hip_width_m=0.16, upper_arm_m=0.27, forearm_m=0.22, hand_m=0.08,
                        thigh_m=0.46, shin_m=0.44)
    dims = tape.apply(model)
    assert (dims.shoulder_half_width_m, dims.hip_half_width_m) == (0.17, 0.08)
    assert (dims.upper_arm_m, dims.forearm_m, dims.hand_m, dims.thigh_m, dims.shin_m) == (0.27, 0.22, 0.08, 0.46, 0.44)
    assert tape.arms and not Measurements(thigh_m=0.46).arms and Measurements().apply(model) is model
    # Standing straight, the longer legs reach the floor where the model's did: the hips moved up.
    a, b = forward_kinematics(Pose.rest((0, 0, 1.0)), model), forward_kinematics(Pose.rest((0, 0, 1.0)), dims)
    for side in ("left_ankle", "right_ankle"):
        assert b.joint(side)[2] == pytest.approx(a.joint(side)[2], abs=1e-9)
    assert b.joint("left_hip")[2] - a.joint("left_hip")[2] == pytest.approx(0.46 + 0.44 - model.thigh_m - model.shin_m)
    assert b.joint("left_shoulder")[2] == pytest.approx(a.joint("left_shoulder")[2])


@pytest.mark.parametrize("kwargs, word", [({"upper_arm_m": 27.0}, "upper_arm_m = 27.0"),
                                          ({"shin_m": -0.4}, "shin_m = -0.4"),
                                          ({"hip_width_m": float("nan")}, "hip_width_m = nan"),
                                          ({"forearm_m": True}, "forearm_m = True")])
def test_a_measurement_that_is_no_length_in_metres_is_refused_naming_it(kwargs, word):
    from host.body import Measurements

    with pytest.raises(ValueError, match="body measurement " + word.replace(".", r"\.")):
        Measurements(**kwargs)


def test_with_the_subjects_measurements_the_ik_puts_elbows_and_knees_where_the_subject_has_them():
    """The performer's own bones, not the stature's averages: a subject with short arms and long
    shins, in a pose with bent elbows and knees, solved from its six blobs."""
    from host.body import Measurements
    from host.ik import IKConfig, solve

    model = BodyDims.from_height(1.75)
    tape = Measurements(shoulder_width_m=0.36, upper_arm_m=0.28, forearm_m=0.23, thigh_m=0.42, shin_m=0.47)
    subject = tape.apply(model)
    pose = Pose.rest((0.0, 0.0, 1.0))
    limbs = pose.limbs_rad.copy()
    limbs[:, 0] += np.radians([40.0, -30.0, 25.0, -35.0])           # arms and legs forward / back
    limbs[:, 3] += np.radians([60.0, 45.0, 20.0, 30.0])             # elbows and knees bent
    truth = forward_kinematics(Pose.trusted(pose.translation_m, pose.torso_rad, limbs), subject)
    names = ("left_elbow", "right_elbow", "left_knee", "right_knee")

    def worst_mm(dims):
        got = solve(truth.blobs_m, dims, IKConfig())
        return max(np.linalg.norm(got.joints_m[JOINT_NAMES.index(n)] - truth.joint(n)) for n in names) * 1000

    assert worst_mm(model) > 30.0
    assert worst_mm(subject) < 1.0

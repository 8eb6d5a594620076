# SPDX-License-Identifier: MIT
"""Where the torso blob sits on the trunk, measured on the subject (host.subject)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from host.body import BodyDims, Pose, forward_kinematics
from host.ik import IKConfig, solve
from host.subject import ArmReach, HeadTorso, SubjectConfig, adjust, arm_reach_m, scale_arms

H = 1.75


def test_adjust_moves_the_blob_along_the_trunk_and_leaves_the_joints_in_place():
    model = BodyDims.from_height(H)
    lower = adjust(model, model.neck_m + model.head_m + 0.035)      # the shirt's blob 35 mm lower
    assert lower.neck_m + lower.head_m == pytest.approx(model.neck_m + model.head_m + 0.035)
    assert lower.torso_up_m + lower.torso_down_m == pytest.approx(model.torso_up_m + model.torso_down_m)
    pose = Pose.rest((0.0, 0.0, 1.0))
    a, b = forward_kinematics(pose, model), forward_kinematics(pose, lower)
    # The same head and joints, the torso blob 35 mm further down.
    assert np.allclose(b.joint("head") - b.joint("torso"), a.joint("head") - a.joint("torso") + [0, 0, 0.035])
    for name in ("left_shoulder", "right_hip"):
        assert np.allclose(b.joint(name) - b.joint("head"), a.joint(name) - a.joint("head"))


def test_with_the_measured_position_the_ik_puts_knees_and_elbows_where_the_subject_has_them():
    model = BodyDims.from_height(H)
    subject = adjust(model, model.neck_m + model.head_m + 0.035)
    pose = Pose.rest((0.0, 0.0, 1.0))
    limbs = pose.limbs_rad.copy()
    limbs[:, 0] += np.radians([40.0, -30.0, 25.0, -35.0])           # arms and legs forward / back
    limbs[:, 3] += np.radians([60.0, 45.0, 0.0, 0.0])               # elbows bent
    truth = forward_kinematics(Pose.trusted(pose.translation_m, pose.torso_rad, limbs), subject)
    names = ("left_elbow", "right_elbow", "left_knee", "right_knee")

    def worst_mm(dims):
        got = solve(truth.blobs_m, dims, IKConfig())
        return max(np.linalg.norm(got.joints_m[_index(n)] - truth.joint(n)) for n in names) * 1000

    assert worst_mm(model) > 20.0            # the model's placement: every limb root 35 mm off
    assert worst_mm(adjust(model, float(np.linalg.norm(truth.joint("head") - truth.joint("torso"))))) < 1.0


def _index(name):
    from host.body import JOINT_NAMES

    return JOINT_NAMES.index(name)


def frame(d_m):
    points = np.zeros((6, 3))
    points[0] = [0.0, 0.0, 1.0 + d_m]
    points[5] = [0.0, 0.0, 1.0]
    return points


def test_the_estimate_is_the_median_after_enough_fused_frames_and_stays_in_a_human_range():
    config = SubjectConfig(samples=30, window=300, update_every=10)
    est = HeadTorso(config, H)
    fused = np.ones(6, dtype=bool)
    rng = np.random.default_rng(0)
    for k in range(29):
        assert not est.add(frame(0.376 + rng.normal(0, 0.004)), fused)
    assert est.value_m is None
    changed = est.add(frame(0.376), fused)
    assert changed and est.value_m == pytest.approx(0.376, abs=0.003)
    for k in range(20):                       # a few wild frames (a head blob on a hand) do not move it
        est.add(frame(0.9 if k % 4 == 0 else 0.376), fused)
    assert est.value_m == pytest.approx(0.376, abs=0.003)
    not_fused = fused.copy()
    not_fused[0] = False
    n = len(est._samples)
    est.add(frame(0.1), not_fused)            # the head not fused this frame: not a sample
    assert len(est._samples) == n
    low = HeadTorso(config, H)
    for k in range(30):
        low.add(frame(0.05), fused)
    assert low.value_m == pytest.approx(0.16 * H)                  # clamped to range_h


def test_off_keeps_the_model():
    est = HeadTorso(SubjectConfig(enabled=False), H)
    for k in range(100):
        assert not est.add(frame(0.4), np.ones(6, dtype=bool))
    assert est.value_m is None


# -- the arms' reach --------------------------------------------------------------------------------

ELBOWS = ("left_elbow", "right_elbow")


def test_scale_arms_makes_the_straight_arm_reach_the_given_distance_in_the_models_proportions():
    model = BodyDims.from_height(H)
    short = scale_arms(model, 0.60)
    assert arm_reach_m(short) == pytest.approx(0.60)
    assert short.upper_arm_m / short.forearm_m == pytest.approx(model.upper_arm_m / model.forearm_m)
    assert (short.thigh_m, short.shoulder_half_width_m) == (model.thigh_m, model.shoulder_half_width_m)
    pose = Pose.rest((0.0, 0.0, 1.0))
    body = forward_kinematics(pose, short)
    assert np.linalg.norm(body.joint("left_hand") - body.joint("left_shoulder")) == pytest.approx(0.60)


def _arm_poses(dims, n, rng):
    """n random poses of a subject of `dims`: arms anywhere in front and to the sides, elbows bent
    0-100°, a tenth of the frames with an arm straight (people stretch now and then)."""
    rest = Pose.rest((0.0, 0.0, 1.0))
    out = []
    for k in range(n):
        limbs = rest.limbs_rad.copy()
        limbs[:2, 0] += rng.uniform(-0.3, 1.6, 2)           # arms forward
        limbs[:2, 1] += rng.uniform(-0.2, 0.8, 2) * np.array([-1.0, 1.0])
        limbs[:2, 3] += 0.0 if k % 10 == 0 else rng.uniform(0.2, 1.7, 2)
        out.append(forward_kinematics(Pose.trusted(rest.translation_m, rest.torso_rad, limbs), dims))
    return out


def _feed(est, bodies, dims, fused=None):
    fused = np.ones(6, dtype=bool) if fused is None else fused
    for body in bodies:
        ik = solve(body.blobs_m, dims, IKConfig())
        est.add(body.blobs_m.tolist(), ik.joints_m[3:5].tolist(), fused)


def test_arms_shorter_than_the_models_are_measured_and_put_the_elbows_where_the_subject_has_them():
    model = BodyDims.from_height(H)
    subject = scale_arms(model, 0.88 * arm_reach_m(model))      # the karate performers' arms: 8-16 % short
    bodies = _arm_poses(subject, 300, np.random.default_rng(1))
    est = ArmReach(SubjectConfig(), arm_reach_m(model))
    _feed(est, bodies[:89], model)
    assert est.value_m is None and est.measured_m is None            # 178 hand samples: not yet 180
    _feed(est, bodies[89:], model)
    assert est.value_m == pytest.approx(arm_reach_m(subject), rel=0.01)

    def median_mm(dims):
        return 1000 * np.median([np.linalg.norm(solve(b.blobs_m, dims, IKConfig()).joints_m[_index(n)] - b.joint(n))
                                 for b in bodies for n in ELBOWS])

    before, after = median_mm(model), median_mm(scale_arms(model, est.value_m))
    assert before > 40.0 and after < 5.0


def test_a_reach_within_the_band_keeps_the_models_arms_and_wild_hands_do_not_shorten_them():
    model = BodyDims.from_height(H)
    near = scale_arms(model, 0.97 * arm_reach_m(model))          # 3 % short: within the ±5 % band
    est = ArmReach(SubjectConfig(), arm_reach_m(model))
    _feed(est, _arm_poses(near, 200, np.random.default_rng(2)), model)
    assert est.measured_m == pytest.approx(arm_reach_m(near), rel=0.01)
    assert est.value_m is None
    # A hand fused in a wrong place (the other side of the room) reads long, never short, and a long
    # reading is not taken (a misplaced shoulder reads long too): the model's arms stay.
    far = ArmReach(SubjectConfig(), arm_reach_m(model))
    wild = [SimpleNamespace(blobs_m=b.blobs_m + np.where(np.arange(6)[:, None] == 1, [0.0, 3.0, 0.0], 0.0))
            for b in _arm_poses(model, 200, np.random.default_rng(3))]
    _feed(far, wild, model)
    assert far.measured_m > 1.5 * arm_reach_m(model) and far.value_m is None
    # Longer arms than the model's are therefore read as the model's.
    long = ArmReach(SubjectConfig(), arm_reach_m(model))
    _feed(long, _arm_poses(scale_arms(model, 1.1 * arm_reach_m(model)), 200, np.random.default_rng(5)), model)
    assert long.measured_m == pytest.approx(1.1 * arm_reach_m(model), rel=0.01) and long.value_m is None


def test_hands_not_fused_are_no_samples_and_arms_off_keeps_the_model():
    model = BodyDims.from_height(H)
    short = scale_arms(model, 0.85 * arm_reach_m(model))
    bodies = _arm_poses(short, 200, np.random.default_rng(4))
    unseen = np.ones(6, dtype=bool)
    unseen[[1, 2]] = False                          # both hands predicted, not seen
    est = ArmReach(SubjectConfig(), arm_reach_m(model))
    _feed(est, bodies, model, unseen)
    assert est.measured_m is None
    off = ArmReach(SubjectConfig(arms=False), arm_reach_m(model))
    _feed(off, bodies, model)
    assert off.value_m is None and off.measured_m is None


@pytest.mark.parametrize("kwargs, word", [
    ({"percentile": 30.0}, "percentile"), ({"band": 0.7}, "band"), ({"reach_range": (1.1, 1.3)}, "reach_range"), ({"reach_range": (0.8, 1.2)}, "reach_range"),
    ({"arm_samples": 0}, "arm_samples"),
])
def test_bad_arm_settings_are_refused_naming_the_setting(kwargs, word):
    with pytest.raises(ValueError, match=word):
        SubjectConfig(**kwargs)


def test_a_height_the_head_contradicts_is_warned_about_once_and_a_crouch_is_not():
    from host.subject import StatureCheck

    config = SubjectConfig(stature_samples=50)

    def run(true_h, given_h, crouch=1.0, fused=True):
        check, lines = StatureCheck(config, given_h), []
        for k in range(200):
            line = check.add([0.0, 0.0, 0.935 * true_h * crouch * (1.0 - 0.002 * (k % 7))], fused)
            lines += [line] if line else []
        return check, lines

    check, lines = run(1.55, 1.75)            # the default left in place for a shorter performer
    assert len(lines) == 1 and "if the performer is not 1.75 m tall" in lines[0] and "below where" in lines[0]
    assert check.stature_m == pytest.approx(1.55, abs=0.01) and "as a 1.55 m subject's would" in lines[0]
    _, lines = run(1.86, 1.75)
    assert len(lines) == 1 and "above where" in lines[0]
    assert run(1.75, 1.75)[1] == [] and run(1.70, 1.75)[1] == []
    assert run(1.786, 1.786, crouch=0.944)[1] == []     # the punch's low stance throughout: 0.88 H
    check, lines = run(1.55, 1.75, fused=False)      # held or predicted heads are no evidence
    assert lines == [] and check.stature_m is None
    with pytest.raises(ValueError, match="stature_range"):
        SubjectConfig(stature_range=(1.0, 1.1))

# SPDX-License-Identifier: MIT
"""Where the torso blob sits on the trunk, measured on the subject (host.subject)."""

from __future__ import annotations

import numpy as np
import pytest

from host.body import BodyDims, Pose, forward_kinematics
from host.ik import IKConfig, solve
from host.subject import HeadTorso, SubjectConfig, adjust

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

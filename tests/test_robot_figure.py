# SPDX-License-Identifier: MIT
"""host.robot.figure: the console's stick figure shows the limb directions the servos encode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from helpers import REPO
from host.body import J_MIDS, J_ROOTS, J_WRISTS, LIMB_NAMES, BodyDims, Pose, forward_kinematics, torso_rotation
from host.robot.retarget import DERIVED_NAMES, SOURCE_NAMES, Retargeter, body_angles, load_profile
from host.robot.figure import limb_points, servo_sources, stick_figure

OP3 = REPO / "deploy" / "robots" / "op3-xm430.toml"
RC17 = REPO / "deploy" / "robots" / "rc17-maestro.toml"


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_pose(rng: np.random.Generator) -> Pose:
    limbs = rng.uniform(-1.2, 1.2, (4, 5))
    limbs[:, 4] = -rng.uniform(math.radians(30), math.radians(120), 4)   # bent: the rotation is defined
    return Pose(np.array([0.1, -0.2, 1.0]), rng.uniform(-0.3, 0.3, 3), limbs)


def test_figure_limbs_point_where_the_bodys_limbs_point():
    """Drawn from a pose's own derived angles, every upper arm, forearm, thigh and shin has the
    direction forward kinematics gives it in the torso frame (to 1e-9)."""
    rng = np.random.default_rng(7)
    dims = BodyDims.from_height(1.75)
    for _ in range(200):
        pose = _random_pose(rng)
        body = forward_kinematics(pose, dims)
        rb = torso_rotation(pose.torso_rad)
        angles = body_angles(pose)
        sources = {n: float(angles[SOURCE_NAMES.index(n)]) for n in DERIVED_NAMES}
        pts = limb_points(sources)
        for i, limb in enumerate(LIMB_NAMES):
            root, mid, end = (body.joints_m[J_ROOTS.start + i], body.joints_m[J_MIDS.start + i],
                              body.joints_m[J_WRISTS.start + i])
            want1, want2 = _unit(rb.T @ (mid - root)), _unit(rb.T @ (end - mid))
            got = pts[limb]
            np.testing.assert_allclose(_unit(got[1] - got[0]), want1, atol=1e-9, err_msg=limb)
            np.testing.assert_allclose(_unit(got[2] - got[1]), want2, atol=1e-9, err_msg=limb)


@pytest.mark.parametrize("path", [OP3, RC17], ids=lambda p: p.stem)
def test_servo_sources_invert_the_retargeting(path):
    """Servo angles the retargeting made from a pose map back to the sources they follow."""
    profile = load_profile(path)
    retarget = Retargeter(profile)
    rng = np.random.default_rng(3)
    angles = body_angles(_random_pose(rng))
    q = retarget.map(angles)
    back = servo_sources(profile, q)
    followed = {s.source for s, on in zip(profile.servos, retarget.follows) if on}
    assert followed and followed <= set(back)
    for name in followed:
        assert back[name] == pytest.approx(angles[SOURCE_NAMES.index(name)], abs=1e-12), name


def test_a_servo_never_commanded_is_left_out_and_the_figure_still_draws():
    profile = load_profile(OP3)
    q = np.full(len(profile.servos), np.nan)
    assert servo_sources(profile, q) == {}
    fig = stick_figure({})
    # standing straight, arms hanging: both wrists below the shoulders, seen from the front,
    # the robot's right hand on the viewer's left
    left_arm, right_arm = fig["front"][3], fig["front"][4]
    assert left_arm[2][1] < left_arm[0][1] and right_arm[2][1] < right_arm[0][1]
    assert right_arm[0][0] < 0 < left_arm[0][0]


def test_an_arm_raised_forward_shows_in_the_side_view():
    """Right shoulder flexion 90°: in the side view (forward = +x) the right wrist is ahead of
    the shoulder at its height."""
    fig = stick_figure({"right_shoulder_flexion": math.radians(90)})
    shoulder, _, wrist = fig["side"][4]
    assert wrist[0] > shoulder[0] + 0.2 and wrist[1] == pytest.approx(shoulder[1], abs=1e-4)

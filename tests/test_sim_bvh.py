# SPDX-License-Identifier: MIT
"""BVH parsing, forward kinematics, and real CMU clips played in the simulated world.

The clips live outside the repository, in ../shared/data (CI puts ../shared beside the repo);
BLOBCAP_SHARED_DATA overrides where. Tests that need them skip, saying why, when they are absent.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from helpers import need_shared
from hal.camera import open_camera
from hal.errors import ConfigError
from hal.sim.bvh import forward_kinematics, load_bvh, parse_bvh
from hal.sim.clip import ClipMotion, from_clip
from hal.sim.motions import segment_lengths
from hal.sim.performer import FOOT_PARTS
from hal.sim.truth import JOINT_NAMES

J = {n: i for i, n in enumerate(JOINT_NAMES)}




TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Hand
    {
      OFFSET 0 -2 0
      CHANNELS 3 Xrotation Yrotation Zrotation
      End Site
      {
        OFFSET 0 -0.5 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.01
0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0 0 0 0
"""


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_parse_and_forward_kinematics_follow_the_listed_channel_order():
    clip = parse_bvh(TINY, "tiny.bvh")
    assert clip.names == ("Hips", "Arm", "Hand") and clip.frames == 2 and clip.frame_time_s == 0.01
    assert [j.channel_start for j in clip.joints] == [0, 6, 9]
    np.testing.assert_array_equal(clip.joints[2].end_site, [0, -0.5, 0])
    pos, rot = forward_kinematics(clip)
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [1, 0, 0], [1, -2, 0]], atol=1e-12)
    # Frame 1: root at (1, 2, 3) turned 90° about z; the arm turned 90° about its x.
    R_root = _rz(math.pi / 2)
    R_arm = R_root @ _rx(math.pi / 2)
    arm = np.array([1, 2, 3]) + R_root @ [1, 0, 0]
    hand = arm + R_arm @ [0, -2, 0]
    np.testing.assert_allclose(pos[1, 1], arm, atol=1e-12)
    np.testing.assert_allclose(pos[1, 2], hand, atol=1e-12)
    np.testing.assert_allclose(rot[1, 1], R_arm, atol=1e-12)


def test_rotation_is_the_product_in_file_order():
    zx = TINY.replace("0 0 0 0 0 0 0 0 0 0 0 0\n1 2 3 90 0 0 0 90 0 0 0 0",
                      "0 0 0 0 0 0 30 40 0 0 0 0\n0 0 0 0 0 0 0 0 0 0 0 0")
    R = forward_kinematics(parse_bvh(zx))[1][0, 1]
    np.testing.assert_allclose(R, _rz(math.radians(30)) @ _rx(math.radians(40)), atol=1e-12)
    assert not np.allclose(R, _rx(math.radians(40)) @ _rz(math.radians(30)))


@pytest.mark.parametrize("text, why", [
    ("nothing here", "MOTION"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n", "numbers"),
    (TINY.replace("Frames: 2", "Frames: 5"), "motion values"),
    (TINY.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Wobble"), "channels"),
])
def test_bad_files_are_config_errors_naming_the_file(text, why):
    with pytest.raises(ConfigError, match=why) as err:
        parse_bvh(text, "bad.bvh")
    assert "bad.bvh" in str(err.value)


def test_unknown_joint_names_are_refused(tmp_path):
    p = tmp_path / "tiny.bvh"
    p.write_text(TINY)
    with pytest.raises(ConfigError, match="no known scheme"):
        ClipMotion.load(p)


# -- real clips ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def jacks():
    return ClipMotion.load(need_shared("cmu-bvh/14_14.bvh"))


@pytest.fixture(scope="module")
def punch():
    return ClipMotion.load(need_shared("cmu-karate-bvh/oiduki001.bvh"))


def _arm_lengths(motion, f=0):
    pose = motion.pose_at_frame(f)
    return segment_lengths(pose)


def test_cmu_clip_has_its_metric_bone_lengths(jacks):
    assert jacks.scheme == "cgspeed" and jacks.frames == 4653 and abs(jacks.frame_time_s - 1 / 120) < 1e-6
    lengths = np.array([_arm_lengths(jacks, f) for f in range(0, jacks.frames, 97)])
    np.testing.assert_allclose(lengths, lengths[0][None].repeat(len(lengths), 0), atol=1e-9)   # rigid
    right_upper, right_fore = lengths[0][4], lengths[0][5]
    assert abs(right_upper - 0.301) < 0.001 and abs(right_fore - 0.206) < 0.001
    assert 1.5 < jacks.body.height_m < 1.9


def test_cmu_clip_faces_plus_y_and_stands_on_the_floor(jacks):
    start = [jacks.pose_at_frame(f) for f in range(0, 30)]
    for p in start:
        left = p.joint("left_hip") - p.joint("right_hip") + p.joint("left_shoulder") - p.joint("right_shoulder")
        facing = np.cross(left, [0, 0, 1])
        assert math.degrees(math.atan2(facing[0], facing[1])) == pytest.approx(0.0, abs=10.0)
    lowest = min(jacks.solids(f * jacks.frame_time_s).lowest_z(FOOT_PARTS) for f in range(60))
    assert lowest == pytest.approx(0.0, abs=1e-9)
    _, s = jacks.pose_and_solids(0.0)
    assert s.centre_m[:, 2].argmax() == 0 and 1.35 < s.centre_m[0, 2] < 1.75      # the head on top
    assert np.linalg.norm(s.centre_m[0, :2]) < 0.5                              # near the origin
    assert not jacks.in_place                                                   # it travels < 1 m


def test_cmu_walk_is_played_in_place():
    walk = ClipMotion.load(need_shared("cmu-bvh/131_01.bvh"))
    assert walk.in_place
    pelvis = walk.joints[:, [J["left_hip"], J["right_hip"]]].mean(axis=1)
    assert np.abs(pelvis[:, :2]).max() < 0.5
    assert abs(_arm_lengths(walk)[4] - 0.252) < 0.002 and abs(_arm_lengths(walk)[5] - 0.194) < 0.002


def test_karate_clip_is_z_up_inches_and_reaches_full_extension(punch):
    assert punch.scheme == "asf"
    sw = np.linalg.norm(punch.joints[:, J["right_shoulder"]] - punch.joints[:, J["right_wrist"]], axis=1)
    assert sw.max() == pytest.approx(0.52, abs=0.01)
    upper, fore = _arm_lengths(punch)[4:6]
    assert upper == pytest.approx(0.257, abs=0.002) and fore == pytest.approx(0.266, abs=0.002)
    # It steps 3.8 m back and forth: played in place, it stays near the origin.
    assert punch.in_place
    pelvis = punch.joints[:, [J["left_hip"], J["right_hip"]]].mean(axis=1)
    assert np.abs(pelvis[:, :2]).max() < 0.6
    lowest = min(punch.solids(f * punch.frame_time_s).lowest_z(FOOT_PARTS) for f in range(60))
    assert lowest == pytest.approx(0.0, abs=1e-9)
    head_up = punch.pose_at_frame(0).head_R[:, 2]
    assert head_up[2] > 0.8


def test_kick_clip_without_in_place_keeps_its_travel():
    path = need_shared("cmu-karate-bvh/frontkick001.bvh")
    kick = ClipMotion.load(path, in_place=False)
    pelvis = kick.joints[:, [J["left_hip"], J["right_hip"]]].mean(axis=1)
    travel = np.ptp(pelvis[:, :2], axis=0).max()
    assert 3.3 < travel < 4.2
    # It walks along its initial facing, now +y, centred on the origin.
    assert np.ptp(pelvis[:, 1]) > 3.0 and abs(pelvis[:, 1].max() + pelvis[:, 1].min()) < 0.05
    ankle = kick.joints[:, [J["left_ankle"], J["right_ankle"]], 2]
    assert 1.1 < ankle.max() < 1.4


def test_overrides_take_effect(tmp_path):
    path = need_shared("cmu-bvh/14_14.bvh")
    clip = load_bvh(path)
    tall = from_clip(clip, height_m=1.9)
    assert tall.body.height_m == 1.9
    base = from_clip(clip)
    ratio = _arm_lengths(tall)[4] / _arm_lengths(base)[4]
    assert ratio == pytest.approx(1.9 / base.body.height_m, rel=1e-9)
    with pytest.raises(ConfigError, match="bvh_unit"):
        from_clip(clip, unit_m=0.01)            # centimetres would make a 0.3 m performer


def test_a_clip_through_the_camera_url():
    path = need_shared("cmu-karate-bvh/mawashigeri.bvh")
    cam = open_camera(f"sim://?motion={path}&camera=1&rate=max&noise=0")
    f = cam.read()
    tr = f.meta["truth"]
    assert tr.visible_px[0] > 200 and (tr.own_px > 0).all()
    with pytest.raises(ConfigError, match="bvh_unit"):
        open_camera(f"sim://?motion={path}&bvh_unit=0.001")


@pytest.mark.parametrize("name", ["cmu-bvh/14_14.bvh", "cmu-bvh/131_01.bvh", "cmu-karate-bvh/frontkick001.bvh",
                                  "cmu-karate-bvh/mawashigeri.bvh", "cmu-karate-bvh/oiduki001.bvh"])
def test_clips_stay_in_view_of_the_default_rig(name):
    from hal.calibration import arc_rig
    clip = ClipMotion.load(need_shared(name))
    rig = arc_rig(4)
    for f in range(0, clip.frames, 40):
        s = clip.solids(f * clip.frame_time_s)
        a, b = s.ends_m()
        pts = np.concatenate([a, b])
        pad = np.tile(s.radii_m.max(axis=1), 2)
        for cam in rig:
            px = cam.project(pts)
            r_px = cam.matrix[0, 0] * pad / cam.to_camera(pts)[:, 2]
            w, h = cam.size
            assert np.all(px - r_px[:, None] > 20) and np.all(px[:, 0] + r_px < w - 20) \
                and np.all(px[:, 1] + r_px < h - 20), (name, f, cam.name)

# SPDX-License-Identifier: MIT
"""The motion suite (`blobcap-host bench --suite`): its scoring against known truth, and a short
run of one clip through the real edges and host (the whole suite is the benchmark)."""

from __future__ import annotations

from types import MappingProxyType

import numpy as np
import pytest

from hal.wire import Blob, BlobPacket, Status
from host.bench import suite

P = 1e9 / 30


class Pose:
    def __init__(self, k, blobs, joints=None, packets=None):
        self.t_capture_ns = int(k * P)
        self.blobs_m = blobs
        self.packets = packets or MappingProxyType({})

        class IK:
            joints_m = joints

        self.ik = IK() if joints is not None else None


def truth(frames=10, cameras=2):
    blobs = np.tile(np.array([[0, 0, 1.6], [-0.4, 0, 1.2], [0.4, 0, 1.2], [-0.1, 0, 0.05], [0.1, 0, 0.05], [0, 0, 1.2]]),
                    (frames, 1, 1))
    return suite.TakeTruth(blobs_m=blobs, joints_m=np.zeros((frames, 12, 3)), seen=np.ones((frames, cameras, 6), bool),
                           centroid_px=np.full((frames, cameras, 6, 2), np.nan))


def test_scoring_counts_errors_identity_and_poses():
    t = truth()
    poses = []
    for k in range(10):
        b = t.blobs_m[k].copy()
        b[:, 0] += 0.01                                    # 10 mm off everywhere
        if k < 3:
            b[[1, 2]] = b[[2, 1]]                          # hands crossed in 3 of 10 frames
        poses.append(Pose(k, b))
    row = suite.score(poses, t, frames=12)
    assert row["blobs"]["head"]["median"] == pytest.approx(10.0)
    assert row["identity"]["hands"] == pytest.approx(0.7) and row["identity"]["feet"] == 1.0
    assert row["pose_share"] == 0.0 and row["poses"] == 10        # no IK: no solved pose


def test_elbows_knees_and_ankles_are_scored_against_the_performers_joints_and_printed():
    from hal.sim.truth import JOINT_NAMES as SIM
    from host.body import JOINT_NAMES as BODY

    t = truth()
    t.joints_m[:] = np.arange(12 * 3, dtype=float).reshape(12, 3) / 10.0
    poses = []
    for k in range(10):
        j = np.zeros((len(BODY), 3))
        for name in SIM:
            j[BODY.index(name)] = t.joints_m[k, SIM.index(name)]
        j[BODY.index("left_ankle"), 2] += 0.020 if k < 9 else 0.200     # 20 mm low, once 200 mm
        j[BODY.index("right_knee"), 0] -= 0.035
        poses.append(Pose(k, t.blobs_m[k], joints=j))
    row = suite.score(poses, t, frames=10)
    assert row["pose_share"] == 1.0
    assert row["joints"]["left_ankle"]["median"] == pytest.approx(20.0)
    assert row["joints"]["left_ankle"]["p95"] == pytest.approx(20.0 + 0.55 * 180.0)   # numpy's linear p95 of 10
    assert row["joints"]["right_knee"]["median"] == pytest.approx(35.0)
    assert row["joints"]["right_ankle"]["median"] == row["joints"]["left_elbow"]["median"] == 0.0
    line = suite.format_row(dict(row, clip="x", rig="arc"))
    header = suite.HEADER
    assert line[header.index("knees") - 10:header.index("knees") + 6].split() == ["0/0", "35/35"]
    assert line[header.index("ankles") - 10:header.index("ankles") + 6].split() == ["20/119", "0/0"]


def test_a_blob_seen_by_one_camera_is_not_scored():
    t = truth()
    t.seen[:, 1, 3] = False                                # only camera 0 sees the left foot
    poses = [Pose(k, t.blobs_m[k] + 0.05) for k in range(10)]
    row = suite.score(poses, t, frames=10)
    assert row["blobs"]["left_foot"]["n"] == 0 and row["blobs"]["right_foot"]["n"] == 10


def test_two_d_crossing_is_counted_from_the_packets():
    t = truth(frames=4, cameras=1)
    t.centroid_px[:, 0, 1] = [100.0, 200.0]
    t.centroid_px[:, 0, 2] = [300.0, 200.0]
    def packet(crossed):
        xs = (300.0, 100.0) if crossed else (100.0, 300.0)
        blobs = (Blob(1, Status.TRACKED, xs[0], 200.0, 50, 50), Blob(2, Status.TRACKED, xs[1], 200.0, 50, 50))
        return BlobPacket(0, 0, 0, 0, 0, 0, 640, 480, blobs)
    poses = [Pose(k, t.blobs_m[k], packets=MappingProxyType({0: packet(k == 0)})) for k in range(4)]
    row = suite.score(poses, t, frames=4)
    assert row["identity"]["hands_2d_crossed"] == pytest.approx(0.25)


@pytest.mark.slow
def test_a_turning_performer_on_the_ring_keeps_its_names_through_edges_and_host(tmp_path):
    result = suite.run(clips=["turn"], rigs=["ring"], max_seconds=4.0, workdir=tmp_path)
    (row,) = result["rows"]
    print("\n" + suite.format_table(result))
    assert row["poses"] >= 115 and row["pose_share"] == 1.0
    assert row["identity"]["hands"] >= 0.99 and row["identity"]["feet"] >= 0.99
    for blob in ("head", "left_hand", "right_hand"):
        assert row["blobs"][blob]["median"] < 15.0, (blob, row["blobs"][blob])


def test_a_live_run_is_scored_from_its_own_start_instant():
    t = truth()
    t0 = 123_456_789_000
    poses = [Pose(k, t.blobs_m[k] + [0.02, 0, 0]) for k in range(10)]
    for p in poses:
        p.t_capture_ns += t0
    row = suite.score(poses, t, frames=10, t0_ns=t0)
    assert row["poses"] == 10 and row["blobs"]["head"]["median"] == pytest.approx(20.0)
    assert suite.score(poses, t, frames=10)["poses"] == 0       # without it: no frame of the take


@pytest.mark.slow
def test_the_suite_runs_a_clip_live_too_with_the_corrections_reaching_the_edges(tmp_path):
    """The live row is the closed loop (views and renames reaching the edges) the offline row
    leaves out; it is scored against the same truth. Loose bounds: a busy machine drops frames."""
    result = suite.run(clips=["exercise"], rigs=["arc"], max_seconds=3.0, workdir=tmp_path, live=True)
    (row,) = result["rows"]
    live = row["live"]
    print("\n" + suite.format_table(result))
    assert live["rig"] == "arc" and live["clip"] == "exercise"
    assert live["poses"] >= 45 and live["feedback"]["views_sent"] > 0
    for blob in ("head", "left_hand", "right_hand"):
        assert live["blobs"][blob]["median"] < 15.0, (blob, live["blobs"][blob])
    assert "  live" in suite.format_table(result).splitlines()[-1]


def test_the_tape_measurements_are_the_skeletons_own_lengths():
    """`--tape`: what an operator's tape measure gives, from the take's skeleton (here a known
    one, moved about frame by frame: rigid lengths, whatever the pose)."""
    from hal.sim.truth import JOINT_NAMES as SIM

    rng = np.random.default_rng(4)
    K = 7
    joints = np.zeros((K, len(SIM), 3))
    blobs = np.zeros((K, 6, 3))
    for k in range(K):
        o = rng.normal(0, 0.3, 3)
        for side, x in (("left", -1.0), ("right", 1.0)):
            put = {"shoulder": (0.17 * x, 0, 1.45), "elbow": (0.17 * x, 0, 1.17), "wrist": (0.17 * x, 0, 0.94),
                   "hip": (0.08 * x, 0, 0.95), "knee": (0.08 * x, 0, 0.52), "ankle": (0.08 * x, 0, 0.08)}
            for name, p in put.items():
                joints[k, SIM.index(f"{side}_{name}")] = o + p
            blobs[k, 1 if side == "left" else 2] = o + (0.17 * x, 0, 0.86)
    truth = suite.TakeTruth(blobs_m=blobs, joints_m=joints, seen=np.ones((K, 4, 6), bool), centroid_px=np.zeros((K, 4, 6, 2)))
    got = suite.tape_measurements(truth).given
    expect = dict(shoulder_width_m=0.34, hip_width_m=0.16, upper_arm_m=0.28, forearm_m=0.23, hand_m=0.08, thigh_m=0.43,
                  shin_m=0.44)
    assert got.keys() == expect.keys()
    for name, value in expect.items():
        assert got[name] == pytest.approx(value, abs=1e-9), name

# SPDX-License-Identifier: MIT
"""host.ik: the analytic two-link IK of all four limbs, its swivel zero, and real-skeleton round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from host.body import (
    J_ENDS,
    J_MIDS,
    J_ROOTS,
    J_WRISTS,
    LIMB_BLOB,
    BodyDims,
    Pose,
    forward_kinematics,
    rot_z,
)
from host.ik import (
    IKConfig,
    measure_swivels,
    solve,
    solve_limbs,
    swivel_zero,
    transport,
)

DIMS = BodyDims.from_height(1.75)
CONFIG = IKConfig()
REST_BLOBS = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), DIMS).blobs_m

finite = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@st.composite
def blob_sets(draw) -> np.ndarray:
    """Six blobs around a body: the head above-ish the torso, hands and feet anywhere within 2 m."""
    torso = np.array([draw(finite) for _ in range(3)])
    head = torso + np.array([draw(st.floats(-0.4, 0.4)), draw(st.floats(-0.4, 0.4)), draw(st.floats(-0.6, 0.6))])
    ends = [torso + np.array([draw(st.floats(-2.0, 2.0)) for _ in range(3)]) for _ in range(4)]
    return np.array([head, *ends, torso])


# -- the analytic solution --------------------------------------------------------------------

@settings(max_examples=400, deadline=None)
@given(blob_sets())
def test_fk_of_the_solution_meets_reachable_goals_and_points_at_the_others(blobs):
    r = solve(blobs, DIMS, CONFIG)
    fk = forward_kinematics(r.pose, DIMS)
    assert np.isfinite(r.pose.as_vector()).all() and np.isfinite(r.joints_m).all()
    # The IK's own joint positions are the FK of its pose.
    np.testing.assert_allclose(fk.joints_m, r.joints_m, atol=1e-9)
    # Arms reach for the hand blobs with the hand centres; legs for the ankle goals (the foot
    # blob minus the flat foot's offset along the heading) with the ankles.
    roots, ends, goals = fk.joints_m[J_ROOTS], fk.joints_m[J_ENDS].copy(), blobs[list(LIMB_BLOB)].copy()
    foot_m = rot_z(CONFIG.heading_rad) @ DIMS.foot_offset_m
    np.testing.assert_allclose(ends[2:] - fk.joints_m[J_WRISTS][2:], [foot_m, foot_m], atol=1e-12)
    ends[2:], goals[2:] = fk.joints_m[J_WRISTS][2:], goals[2:] - foot_m
    L1, L2 = DIMS.link1_m, DIMS.link2_m
    dist = np.linalg.norm(goals - roots, axis=1)
    np.testing.assert_allclose(r.goal_distances_m, dist, atol=1e-12)
    for i in range(4):
        if r.reached[i]:
            assert np.linalg.norm(ends[i] - goals[i]) < 1e-9
        else:
            assert not abs(L1[i] - L2[i]) <= dist[i] <= L1[i] + L2[i]
            reach = np.clip(dist[i], abs(L1[i] - L2[i]), L1[i] + L2[i])
            assert np.linalg.norm(ends[i] - roots[i]) == pytest.approx(reach, abs=1e-9)
            if dist[i] > 1e-6:
                np.testing.assert_allclose(unit(ends[i] - roots[i]), unit(goals[i] - roots[i]), atol=1e-9)
    # The body axis is parallel to head − torso.
    axis = fk.joint("head") - fk.joint("torso")
    if np.linalg.norm(blobs[0] - blobs[5]) > 1e-6:
        np.testing.assert_allclose(unit(axis), unit(blobs[0] - blobs[5]), atol=1e-9)
    np.testing.assert_allclose(fk.joint("torso"), blobs[5], atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.lists(finite, min_size=18, max_size=18), st.sampled_from([1.0, 1e-6, 1e3, 0.0]))
def test_never_nan_for_any_finite_blobs(values, scale):
    blobs = np.array(values).reshape(6, 3) * scale
    r = solve(blobs, DIMS, CONFIG)
    assert np.isfinite(r.pose.as_vector()).all() and np.isfinite(r.joints_m).all()
    assert np.isfinite(forward_kinematics(r.pose, DIMS).joints_m).all()


def test_degenerate_blobs_give_finite_poses():
    rest = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), DIMS)
    cases = {
        "all at one point": np.zeros((6, 3)),
        "head on torso": np.array([REST_BLOBS[5], *REST_BLOBS[1:5], REST_BLOBS[5]]),
        # each hand / foot blob exactly on its own shoulder / hip: the goal is at the root
        "goals at the roots": np.array([REST_BLOBS[0], *rest.joints_m[J_ROOTS], REST_BLOBS[5]]),
    }
    for name, blobs in cases.items():
        r = solve(blobs, DIMS, CONFIG)
        assert np.isfinite(r.pose.as_vector()).all(), name
        np.testing.assert_allclose(forward_kinematics(r.pose, DIMS).joints_m, r.joints_m, atol=1e-9, err_msg=name)


def test_unreachable_goal_gives_a_straight_limb_pointing_at_it():
    rng = np.random.default_rng(7)
    roots = rng.normal(size=(4, 3))
    dirs = unit(rng.normal(size=(4, 3)))
    l1, l2 = np.array([0.3, 0.25, 0.45, 0.4]), np.array([0.28, 0.35, 0.45, 0.3])
    goals = roots + dirs * (l1 + l2 + np.array([1e-6, 0.01, 1.0, 100.0]))[:, None]
    s = solve_limbs(roots, goals, l1, l2, np.full(4, 0.7), CONFIG.anchor_u, senses=CONFIG.senses)
    assert not s.reached.any()
    np.testing.assert_allclose(s.angles_rad[:, 3:], 0.0, atol=1e-12)            # no lift, no bend
    np.testing.assert_allclose(unit(s.ends_m - roots), dirs, atol=1e-9)
    np.testing.assert_allclose(unit(s.mids_m - roots), dirs, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(s.ends_m - roots, axis=1), l1 + l2, atol=1e-12)
    # Exactly at full stretch (the karate punch case) it is reached and straight.
    s = solve_limbs(roots, roots + dirs * (l1 + l2)[:, None], l1, l2, np.zeros(4), CONFIG.anchor_u)
    assert s.reached.all()
    np.testing.assert_allclose(s.angles_rad[:, 3:], 0.0, atol=1e-7)


def test_folded_and_zero_distance_limbs():
    root = np.zeros((4, 3))
    l1, l2 = np.array([0.3, 0.2, 0.4, 0.3]), np.array([0.2, 0.3, 0.4, 0.3])
    d = unit([[0.2, 1.0, -0.3], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.3, -0.2, 0.9]])
    # Fully folded (L = |L1 − L2|), folded further than possible, and the goal at the root.
    for dist, reached in ((np.abs(l1 - l2), [True, True, True, True]),
                          (np.abs(l1 - l2) * 0.5, [False, False, True, True]),
                          (np.zeros(4), [False, False, True, True])):
        s = solve_limbs(root, d * dist[:, None], l1, l2, np.full(4, 0.3), CONFIG.anchor_u)
        assert np.isfinite(s.angles_rad).all() and np.isfinite(s.mids_m).all()
        np.testing.assert_array_equal(s.reached, reached)
        np.testing.assert_allclose(np.linalg.norm(s.mids_m - root, axis=1), l1, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(s.ends_m - s.mids_m, axis=1), l2, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(s.ends_m - root, axis=1), np.maximum(np.abs(l1 - l2), 1e-12),
                                   atol=1e-9)
    # Fully folded: the interior angle is 0, bend −π.
    s = solve_limbs(root[:1], d[:1] * 0.1, l1[:1], l2[:1], 0.0, CONFIG.anchor_u[:1])
    assert s.angles_rad[0, 4] == pytest.approx(-math.pi, abs=1e-6) and s.angles_rad[0, 3] == pytest.approx(0.0, abs=1e-6)


def test_leg_end_point_is_the_foot_centre_off_the_shin_axis():
    # A knee bent 40°, the foot centre as goal: the IK meets it and rebuilds the knee exactly.
    pose_v = np.zeros(26)
    pose_v[2] = 1.0
    pose_v[6 + 2 * 5 + 4] = math.radians(-40.0)   # left leg bend
    pose_v[6 + 3 * 5 + 4] = math.radians(-40.0)
    truth = forward_kinematics(Pose.from_vector(pose_v), DIMS)
    r = solve(truth.blobs_m, DIMS, IKConfig.from_degrees(swivels_deg=(30, 30, 0, 0)))
    assert r.reached.all()
    np.testing.assert_allclose(r.joints_m, truth.joints_m, atol=1e-9)
    np.testing.assert_allclose(r.pose.limbs_rad[2:, 4], math.radians(-40.0), atol=1e-9)
    # The knee flexion the IK gives is never less than the foot's offset angle.
    straight = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), DIMS)
    r = solve(straight.blobs_m, DIMS, CONFIG)
    assert (r.pose.limbs_rad[2:, 4] <= -DIMS.end_angle_rad[2:] + 1e-12).all()


@settings(max_examples=300, deadline=None)
@given(st.floats(0.15, 0.5), st.floats(0.15, 0.5), st.floats(0.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
       st.floats(-1.0, 1.0), st.sampled_from([0, 1, 2, 3]), st.floats(-math.pi, math.pi), st.integers(0, 2**31))
def test_small_goal_changes_give_small_angle_changes_away_from_singularities(l1, l2, t, x, y, z, limb, swivel, seed):
    d = np.array([x, y, z])
    assume(np.linalg.norm(d) > 0.3)
    d = unit(d)
    # Away from the singularities: the limb neither straight nor folded, the azimuth defined
    # (d not along ±z), the swivel zero defined (d not near −anchor).
    assume(abs(d[2]) < 0.95 and 1.0 + d @ CONFIG.anchor_d[limb] > 0.1)
    lo, hi = abs(l1 - l2) + 0.03, l1 + l2 - 0.03
    dist = lo + t * (hi - lo)
    eps = 1e-7
    rng = np.random.default_rng(seed)
    goals = np.array([d * dist, d * dist + eps * unit(rng.normal(size=3))])
    u, _ = swivel_zero(unit(goals), CONFIG, limb)
    s = solve_limbs(np.zeros((2, 3)), goals, l1, l2, swivel, u, senses=CONFIG.senses[limb])
    d_angles = np.abs(wrap(s.angles_rad[1] - s.angles_rad[0]))
    # Lipschitz bound: rad per metre of goal motion; 1/(distance to the nearest singularity) scale.
    assert d_angles.max() <= 2000.0 * eps, d_angles / eps
    assert np.linalg.norm(s.mids_m[1] - s.mids_m[0]) <= 200.0 * eps


def test_elbow_moves_continuously_through_straight_down_and_up():
    """The swivel zero has no singularity at the limb hanging straight down (nor up, for arms)."""
    L1, L2 = 0.3, 0.27
    for limb, pole in ((0, -1.0), (1, -1.0), (1, 1.0), (2, -1.0), (3, -1.0)):
        t = np.linspace(-0.05, 0.05, 2001)                 # a path crossing the pole, radians
        for across in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), unit([1.0, 1.0, 0.0])):
            dirs = np.cos(t)[:, None] * np.array([0.0, 0.0, pole]) + np.sin(t)[:, None] * across
            u, _ = swivel_zero(dirs, CONFIG, limb)
            s = solve_limbs(np.zeros((len(t), 3)), dirs * 0.4, L1, L2, CONFIG.swivels[limb], u,
                            senses=CONFIG.senses[limb])
            steps = np.linalg.norm(np.diff(s.mids_m, axis=0), axis=1)
            assert steps.max() < 1e-3, (limb, pole, across)  # 5e-5 rad steps of the goal direction
            assert np.isfinite(s.angles_rad).all()


def test_swivel_zero_means_elbow_down_and_knee_forward_and_positive_is_outward():
    zero = IKConfig.from_degrees(swivels_deg=(0, 0, 0, 0))
    out = IKConfig.from_degrees(swivels_deg=(90, 90, 90, 90))
    b = REST_BLOBS.copy()
    shoulders = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), DIMS).joints_m[J_ROOTS]
    b[1] = shoulders[0] + (0.0, 0.45, 0.0)        # both hands straight forward, elbows bent
    b[2] = shoulders[1] + (0.0, 0.45, 0.0)
    b[3] = shoulders[2] + (0.0, 0.0, -0.8)        # both feet raised: knees bent
    b[4] = shoulders[3] + (0.0, 0.0, -0.8)
    mids = solve(b, DIMS, zero).joints_m[J_MIDS] - shoulders
    assert mids[0, 2] < -0.05 and mids[1, 2] < -0.05 and abs(mids[0, 0]) < 1e-12   # elbows below
    assert mids[2, 1] > 0.05 and mids[3, 1] > 0.05 and abs(mids[2, 0]) < 1e-12     # knees forward
    mids = solve(b, DIMS, out).joints_m[J_MIDS] - shoulders
    assert mids[0, 0] < -0.05 and mids[2, 0] < -0.05                                # left limbs to −x
    assert mids[1, 0] > 0.05 and mids[3, 0] > 0.05                                  # right limbs to +x
    # A hanging arm with the elbow bent: φ = 0 puts the elbow behind (−y).
    b[1] = shoulders[0] + (0.0, 0.0, -0.4)
    assert solve(b, DIMS, zero).joint("left_elbow")[1] < -0.05


def test_singular_direction_is_finite_and_on_the_circle():
    l1, l2 = 0.3, 0.3
    for d in ([0.0, -1.0, 0.0], [1e-9, -1.0, 0.0], [0.0, -1.0, 1e-4]):   # arms straight back: the singular cap
        s = solve_limbs(np.zeros(3), unit(d) * 0.4, l1, l2, 0.5, swivel_zero(unit(d), CONFIG, 1)[0],
                        senses=CONFIG.senses[1])
        assert np.isfinite(s.angles_rad).all()
        assert np.linalg.norm(s.mids_m) == pytest.approx(l1, abs=1e-12)
        assert np.linalg.norm(s.ends_m - s.mids_m) == pytest.approx(l2, abs=1e-12)
    u, w = swivel_zero(np.array([[0.0, -1.0, 0.0]] * 4), CONFIG)
    np.testing.assert_allclose(np.einsum("li,li->l", u, w), 0.0, atol=1e-12)


def test_transport_is_a_rotation():
    rng = np.random.default_rng(11)
    d0, d = unit(rng.normal(size=(500, 3))), unit(rng.normal(size=(500, 3)))
    v = unit(np.cross(d0, rng.normal(size=(500, 3))))
    r = transport(v, d0, d)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.einsum("fi,fi->f", r, d), 0.0, atol=1e-9)
    np.testing.assert_allclose(transport(v, d0, d0), v, atol=1e-15)


def test_measure_swivels_inverts_the_solution():
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(50):
        blobs = REST_BLOBS + rng.normal(0.0, 0.15, (6, 3))
        blobs[1:5, 2] += 0.2    # hands and feet raised: mostly bent limbs
        sw = rng.uniform(-math.pi, math.pi, 4)
        r = solve(blobs, DIMS, CONFIG, swivels_rad=sw)
        rb = forward_kinematics(r.pose, DIMS).part_frames[0]
        j = r.joints_m
        ends = np.concatenate([j[J_ENDS][:2], j[J_WRISTS][2:]])   # legs: the ankles
        got = measure_swivels(j[J_ROOTS], j[J_MIDS], ends, CONFIG, frames=rb)
        # Only where the elbow / knee is off the root → end axis (a straight limb has any swivel).
        axis = unit(ends - j[J_ROOTS])
        p = j[J_MIDS] - j[J_ROOTS]
        off = np.linalg.norm(p - np.einsum("li,li->l", p, axis)[:, None] * axis, axis=1)
        bent = off > 1e-3
        checked += bent.sum()
        np.testing.assert_allclose(wrap(got - sw)[bent], 0.0, atol=1e-9)
    assert checked > 100


def test_config_is_validated_naming_the_field():
    with pytest.raises(ValueError, match="IKConfig.swivels_rad"):
        IKConfig(swivels_rad=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="IKConfig.swivels_rad"):
        IKConfig(swivels_rad=(0.0, 0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="IKConfig.heading_rad"):
        IKConfig(heading_rad=float("inf"))
    with pytest.raises(ValueError, match=r"IKConfig.anchor_refs\[1\]"):
        IKConfig(anchor_refs=((0, 0, -1), (0, 1, 0), (0, 1, 0), (0, 1, 0)))
    with pytest.raises(ValueError, match=r"IKConfig.anchor_dirs\[0\]"):
        IKConfig(anchor_dirs=((0, 0, 0), (0, 1, 0), (0, 0, -1), (0, 0, -1)))
    c = IKConfig.from_degrees(heading_deg=90.0, swivels_deg=(10, 20, 30, 40))
    assert c.heading_rad == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(c.swivels, np.radians([10, 20, 30, 40]))


def test_heading_sets_the_pan():
    r = solve(REST_BLOBS, DIMS, IKConfig(heading_rad=math.pi / 2))
    fk = forward_kinematics(r.pose, DIMS)
    np.testing.assert_allclose(fk.part_frames[0][:, 1], (-1.0, 0.0, 0.0), atol=1e-12)   # faces −x
    assert r.pose.torso_rad[2] == pytest.approx(math.pi / 2)


def test_ik_bench_reports_its_figures():
    # Its speed is a benchmark's to judge (`blobcap-host bench`), not a timed test's.
    from host.bench.ik import bench

    result = bench(repeats=30)
    assert result["solve_median_us"] > 0, result


def _solve_vectorised(blobs, dims, config, heading):
    """What `solve` computes, through the vectorised steps `solve_limbs` and `measure_swivels`
    use (`solve` itself is scalar Python): (joints 19×3, angles 4×5, reached, distances, swivels)."""
    from host.ik import _directions, _solve_root, torso_frame

    t = blobs[5]
    rb, _, _ = torso_frame(blobs[0], t, heading)
    roots = t + dims.root_offsets_m @ rb.T
    foot = rot_z(heading) @ dims.foot_offset_m
    goals = blobs[1:5].copy()
    goals[2:] -= foot
    d, dist = _directions((goals - roots) @ rb)
    u, w = swivel_zero(d, config)
    sw = config.model.predict(d, dist / (dims.link1_m + dims.link2_m)) if config.model is not None else config.swivels
    angles, mid, wrist, end, reached = _solve_root(d, dist, dims.link1_m, dims.link2_m, sw, u, w,
                                                   dims.end_angle_rad, dims.wrist_m)
    ends = roots + end @ rb.T
    ends[2:] += foot
    joints = np.concatenate([[t, t + rb[:, 2] * dims.neck_m, t + rb[:, 2] * dims.head_above_torso_m], roots,
                             roots + mid @ rb.T, roots + wrist @ rb.T, ends])
    return joints, angles, reached, dist, sw


@pytest.mark.parametrize("swivel", ["constant", "learned"])
@settings(max_examples=150, deadline=None)
@given(blobs=blob_sets(), heading=st.floats(-math.pi, math.pi))
def test_the_scalar_solve_is_the_vectorised_solution(swivel, blobs, heading):
    config = IKConfig(swivel=swivel)
    r = solve(blobs, DIMS, config, heading_rad=heading)
    joints, angles, reached, dist, sw = _solve_vectorised(blobs, DIMS, config, heading)
    np.testing.assert_allclose(r.joints_m, joints, atol=1e-9)
    np.testing.assert_allclose(wrap(r.pose.limbs_rad - angles), 0.0, atol=1e-9)
    np.testing.assert_allclose(r.goal_distances_m, dist, atol=1e-12)
    np.testing.assert_allclose(r.swivels_rad, sw, atol=1e-12)
    assert (r.reached == reached).all()


def test_the_scalar_solve_is_the_vectorised_one_in_the_singular_cap_and_at_the_root():
    """A hand straight back along its anchor's opposite (the swivel zero's singular cap), a foot
    at its hip (no direction), a hand out of reach: the same as the vectorised steps."""
    config = IKConfig()
    blobs = REST_BLOBS.copy()
    r0 = solve(blobs, DIMS, config)
    shoulder, hip = r0.joints_m[J_ROOTS][1], r0.joints_m[J_ROOTS][2]
    blobs[2] = shoulder - config.anchor_d[1] * 0.4          # rest frame: the torso axes are the world's
    blobs[3] = hip + rot_z(0.0) @ DIMS.foot_offset_m         # the left ankle at the hip
    blobs[1] = blobs[1] + (0.0, 0.0, -2.0)                  # the left hand 2 m lower: out of reach
    r = solve(blobs, DIMS, config)
    joints, angles, reached, dist, _ = _solve_vectorised(blobs, DIMS, config, 0.0)
    assert np.isfinite(r.joints_m).all()
    np.testing.assert_allclose(r.joints_m, joints, atol=1e-9)
    np.testing.assert_allclose(wrap(r.pose.limbs_rad - angles), 0.0, atol=1e-9)
    assert (r.reached == reached).all() and not r.reached[0]


# -- real skeletons -----------------------------------------------------------------------------

def _clip_limbs(shared_data, rel, scheme, unit_m, limbs):
    from host.bench.swivel import load_bvh_limbs

    return load_bvh_limbs(shared_data / rel, rel, scheme, unit_m, limbs)


def test_cmu_14_14_round_trip_rebuilds_every_elbow_and_knee(shared_data):
    """real-data.md §A: exact lengths plus the measured swivel rebuild the elbow to ~1e-9 m."""
    from host.bench.swivel import ARMS, CMU_UNIT_M, LEGS

    for t in _clip_limbs(shared_data, "cmu-bvh/14_14.bvh", "cgspeed", CMU_UNIT_M, ARMS + LEGS):
        assert len(t.root_m) == 4653
        l1 = np.linalg.norm(t.mid_m - t.root_m, axis=1)
        l2 = np.linalg.norm(t.end_m - t.mid_m, axis=1)
        L1, L2 = float(np.median(l1)), float(np.median(l2))
        assert np.ptp(l1) < 1e-12 and np.ptp(l2) < 1e-12               # a skeleton: constant bones
        phi = measure_swivels(t.root_m, t.mid_m, t.end_m, CONFIG, frames=t.torso_frames, limb=t.limb_index)
        d = np.einsum("fji,fj->fi", t.torso_frames, t.end_m - t.root_m)
        u, _ = swivel_zero(unit(d), CONFIG, t.limb_index)
        s = solve_limbs(t.root_m, t.end_m, L1, L2, phi, u, senses=CONFIG.senses[t.limb_index], frames=t.torso_frames)
        assert s.reached.all(), t.limb
        err = np.linalg.norm(s.mids_m - t.mid_m, axis=1)
        assert err.max() < 1e-9, (t.limb, err.max())
        assert np.linalg.norm(s.ends_m - t.end_m, axis=1).max() < 1e-9
        # The searched swivel is continuous over the whole clip (no wrap-around jumps).
        assert np.degrees(np.abs(wrap(np.diff(phi)))).max() < 10.0, t.limb


def test_karate_punches_reach_exactly_full_extension(shared_data):
    """cmu-karate-bvh/oiduki001.bvh: shoulder–wrist reaches L1 + L2 (0.52 m) in the punches."""
    from host.bench.swivel import ARMS, INCH_M

    for t in _clip_limbs(shared_data, "cmu-karate-bvh/oiduki001.bvh", "asf", INCH_M, ARMS):
        S, E, W, R = t.root_m, t.mid_m, t.end_m, t.torso_frames
        L1 = float(np.median(np.linalg.norm(E - S, axis=1)))
        L2 = float(np.median(np.linalg.norm(W - E, axis=1)))
        assert L1 + L2 == pytest.approx(0.523, abs=0.002)
        dist = np.linalg.norm(W - S, axis=1)
        u, _ = swivel_zero(unit(np.einsum("fji,fj->fi", R, W - S)), CONFIG, t.limb_index)
        sense = CONFIG.senses[t.limb_index]
        phi = measure_swivels(S, E, W, CONFIG, frames=R, limb=t.limb_index)
        # The clip's own lengths: everything reachable, the elbow rebuilt, nothing NaN, even at
        # 0.01 mm from full stretch.
        s = solve_limbs(S, W, L1, L2, phi, u, senses=sense, frames=R)
        assert np.isfinite(s.angles_rad).all() and s.reached.all()
        assert np.linalg.norm(s.ends_m - W, axis=1).max() < 1e-9
        assert np.linalg.norm(s.mids_m - E, axis=1).max() < 1e-8
        interior = np.arccos(np.clip(np.einsum("fi,fi->f", unit(S - E), unit(W - E)), -1, 1))
        np.testing.assert_allclose(s.angles_rad[:, 4], interior - np.pi, atol=1e-6)
        # A model 1 mm shorter per arm cannot reach the punches: those frames give straight arms
        # pointing at the wrist, and the rest are still met.
        short = solve_limbs(S, W, L1 - 0.0005, L2 - 0.0005, CONFIG.swivels[t.limb_index], u, senses=sense, frames=R)
        stretched = dist > L1 + L2 - 0.001
        if t.limb == "left_arm":
            assert stretched.sum() > 500                                   # the punches
        assert np.isfinite(short.angles_rad).all()
        np.testing.assert_array_equal(short.reached, ~stretched)
        np.testing.assert_allclose(short.angles_rad[stretched, 3:], 0.0, atol=1e-12)
        np.testing.assert_allclose(unit(short.ends_m - S)[stretched], unit(W - S)[stretched], atol=1e-9)
        np.testing.assert_allclose(unit(short.mids_m - S)[stretched], unit(W - S)[stretched], atol=1e-9)
        assert np.linalg.norm(short.ends_m - W, axis=1)[~stretched].max() < 1e-9

# SPDX-License-Identifier: MIT
"""The feet's direction from their blobs' shape (`host.feet`), and the ankles the IK places by it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hal.calibration import arc_rig, ring_rig
from host.bench.pipeline import projected_moments
from host.body import JOINT_NAMES, BodyDims
from host.feet import FeetConfig, foot_axis
from host.fusion import RigCache
from host.ik import IKConfig, solve

FOOT = np.array([0.1, 0.05, 0.06])


def _foot(yaw_rad: float, pitch_rad: float) -> np.ndarray:
    """A toe direction: `yaw_rad` from +y towards −x (the heading's sense), pitched up by `pitch_rad`."""
    return np.array([-math.sin(yaw_rad) * math.cos(pitch_rad), math.cos(yaw_rad) * math.cos(pitch_rad),
                     math.sin(pitch_rad)])


def _moments(rig, point, toe, length=0.075, width=0.025, height=0.025):
    """Each camera's moments of a sock long along `toe` (σ 7.5 cm) and 2.5 cm across and through."""
    up = np.array([0.0, 0.0, 1.0]) - toe[2] * toe
    up /= np.linalg.norm(up)
    basis = np.column_stack([np.cross(toe, up), toe, up])
    cov = basis @ np.diag([width ** 2, length ** 2, height ** 2]) @ basis.T
    return np.array([projected_moments(cam, point, cov) for cam in rig])


def _geometry(rig):
    cache = RigCache.of(rig)
    return cache.R, cache.o.T, 1.0 / cache.invf2[:, 0, :]


@pytest.mark.parametrize("rig", [arc_rig(4), ring_rig(4)], ids=["arc", "ring"])
@pytest.mark.parametrize("yaw_deg, pitch_deg", [(0.0, 0.0), (60.0, 0.0), (-80.0, 10.0), (20.0, -50.0), (150.0, 0.0)])
def test_the_foot_axis_is_the_socks_long_axis_with_its_toes_forward_of_the_heading(rig, yaw_deg, pitch_deg):
    toe = _foot(math.radians(yaw_deg), math.radians(pitch_deg))
    m = _moments(rig, FOOT, toe)
    heading = math.radians(yaw_deg) + math.radians(35.0)       # the body faces 35° off the foot
    got = np.array(foot_axis(FOOT, m, *_geometry(rig), heading))
    # The pinhole Jacobian leaves out the lens (k1 = -0.08 on these rigs): a fraction of a degree.
    assert math.degrees(math.acos(min(1.0, float(got @ toe)))) < 0.5, (got, toe)
    # Facing the other way, the same blob's toes point the other way.
    back = np.array(foot_axis(FOOT, m, *_geometry(rig), heading + math.pi))
    assert float(back @ toe) < -0.999


def test_the_foot_axis_says_nothing_for_a_round_blob_too_few_views_or_a_view_behind():
    rig = arc_rig(4)
    R, o, f = _geometry(rig)
    toe = _foot(0.3, 0.0)
    round_blob = _moments(rig, FOOT, toe, length=0.03, width=0.025, height=0.025)    # 1.4 : 1 in variance
    assert foot_axis(FOOT, round_blob, R, o, f, 0.0) is None
    m = _moments(rig, FOOT, toe)
    assert foot_axis(FOOT, m[:2], R[:2], o[:2], f[:2], 0.0) is None                     # min_views = 3
    assert foot_axis(FOOT, m[:3], R[:3], o[:3], f[:3], 0.0) is not None
    behind = o[0] + 2.0 * (o[0] - FOOT)                                                  # beyond camera 0
    assert foot_axis(behind, m, R, o, f, 0.0) is None


@pytest.mark.parametrize("bad", [dict(min_views=2), dict(min_views=3.5), dict(min_elongation=1.0), dict(every=0),
                                 dict(heading_sign_rad=2.0)])
def test_feet_config_names_a_bad_value(bad):
    with pytest.raises(ValueError, match="FeetConfig." + next(iter(bad))):
        FeetConfig(**bad)


BLOBS = np.array([[0.0, 0.0, 1.62], [-0.35, 0.15, 1.1], [0.30, 0.25, 1.2], [-0.2, 0.1, 0.06], [0.15, 0.05, 0.09],
                  [0.0, 0.0, 1.2]])


def test_the_ik_puts_each_ankle_behind_its_foot_along_the_foot_and_keeps_the_foot_on_its_blob():
    dims = BodyDims.from_height(1.75)
    config = IKConfig(swivel="learned")
    heading = 0.2
    flat = solve(BLOBS, dims, config, heading_rad=heading)
    # A toe direction along the heading, level, is the flat foot: the same body to rounding.
    along = (_foot(heading, 0.0), None)
    same = solve(BLOBS, dims, config, heading_rad=heading, feet_dirs=along)
    assert np.abs(same.joints_m - flat.joints_m).max() < 1e-12
    # The left foot turned out 70° and pitched down 30° (toes down, as in a kick).
    toe = _foot(heading + math.radians(70.0), math.radians(-30.0))
    got = solve(BLOBS, dims, config, heading_rad=heading, feet_dirs=(toe, None))
    ankle, foot = got.joint("left_ankle"), got.joint("left_foot")
    up = np.array([0.0, 0.0, 1.0]) - toe[2] * toe
    up /= np.linalg.norm(up)
    expected = BLOBS[3] - dims.foot_forward_m * toe + dims.foot_down_m * up
    assert np.linalg.norm(ankle - expected) < 1e-9 and got.reached[2]
    assert np.linalg.norm(foot - BLOBS[3]) < 1e-9
    # The right leg and everything above the hips are untouched.
    rows = [JOINT_NAMES.index(n) for n in JOINT_NAMES if not n.startswith("left_") or "hip" in n or "shoulder" in n
            or "elbow" in n or "wrist" in n or "hand" in n]
    assert np.abs(got.joints_m[rows] - flat.joints_m[rows]).max() < 1e-12
    # A foot pointing straight down has no "up": the heading's flat foot is kept.
    down = solve(BLOBS, dims, config, heading_rad=heading, feet_dirs=(np.array([0.0, 0.0, -1.0]), None))
    assert np.abs(down.joints_m - flat.joints_m).max() < 1e-12


def test_a_foot_across_the_facing_keeps_the_sign_it_had():
    """A back foot turned out 85° with the heading 10° off: the heading alone would point its toes
    backwards; its previous direction keeps them where they were. Within 60° of the facing line
    the heading decides, whatever came before (a sign once wrong does not stay wrong)."""
    rig = arc_rig(4)
    toe = _foot(math.radians(85.0), 0.0)
    m = _moments(rig, FOOT, toe)
    heading = math.radians(-10.0)                           # 95° from the toes
    assert float(np.array(foot_axis(FOOT, m, *_geometry(rig), heading)) @ toe) < -0.99
    kept = foot_axis(FOOT, m, *_geometry(rig), heading, FeetConfig(), previous=tuple(_foot(math.radians(80.0), 0.0)))
    assert float(np.array(kept) @ toe) > 0.99
    near = _foot(math.radians(30.0), 0.0)
    m = _moments(rig, FOOT, near)
    got = foot_axis(FOOT, m, *_geometry(rig), 0.0, FeetConfig(), previous=tuple(-near))
    assert float(np.array(got) @ near) > 0.99


def test_the_batched_shape_fit_is_each_blobs_own_fit_over_the_views_that_saw_it():
    """`covariances_3d` (the torso and both feet in one go, as the pipeline runs them) gives each
    blob what `covariance_3d` gives it from only its own views."""
    from host.heading import covariance_3d, covariances_3d

    rig = ring_rig(4)
    R, o, f = _geometry(rig)
    points = np.array([[0.0, 0.0, 1.2], FOOT, [-0.2, 0.1, 0.07]])
    moments = np.stack([_moments(rig, p, _foot(a, b)) for p, a, b in zip(points, (0.0, 0.7, -1.2), (0.0, -0.3, 0.1))])
    seen = np.array([[True] * 4, [True, False, True, True], [False, True, True, True]])
    fits = covariances_3d(points, moments, seen, R, o, f)
    for n in range(3):
        idx = np.flatnonzero(seen[n])
        alone = covariance_3d(points[n], moments[n, idx], R[idx], o[idx], f[idx])
        if len(idx) < 3:
            continue            # two views do not determine Σ₃ (covariance_3d's docstring)
        assert np.allclose(fits[n][0], alone[0], rtol=1e-9, atol=1e-12)
        assert np.allclose(fits[n][3], alone[3], rtol=1e-9, atol=1e-9)
    # A view behind a blob it saw is no fit; behind one it did not see does not matter.
    behind = points.copy()
    behind[1] = o[0] + 2.0 * (o[0] - FOOT)
    got = covariances_3d(behind, moments, seen, R, o, f)
    assert got[1] is None and got[0] is not None


def test_the_closed_form_major_axis_is_numpys_eigen_decomposition():
    from host.feet import major_axis

    rng = np.random.default_rng(3)
    for _ in range(500):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        S = q @ np.diag(rng.uniform(1e-5, 1e-2, 3) ** 2) @ q.T
        (l1, l2), v = major_axis(S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2])
        w, V = np.linalg.eigh(S)
        assert abs(l1 - w[2]) <= 1e-9 * w[2] and abs(l2 - w[1]) <= 1e-9 * w[2]
        if w[2] > 1.01 * w[1]:                       # a distinct major axis: the same one, up to sign
            assert abs(abs(float(np.dot(v, V[:, 2]))) - 1.0) < 1e-6
    assert major_axis(1e-4, 1e-4, 1e-4, 0.0, 0.0, 0.0) is None     # a sphere has no axis

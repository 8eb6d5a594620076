# SPDX-License-Identifier: MIT
"""3DPM: the paper's eq. 5-7 exactly, the least-squares estimator beside it, and their speed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hal.calibration import CameraModel, Rig, arc_rig
from hal.wire import Blob, BlobPacket, Status
from host.fusion import (METHODS, FusionConfig, FusionState, Observations, RigCache, eq5, fuse, fuse_lsq,
                         fuse_methods, fuse_paper, observations, rays, touching)
from host.receiver import Assembler

B = 6
BOX_LO, BOX_HI = np.array([-0.5, -0.5, 0.1]), np.array([0.5, 0.5, 1.8])  # around the arc rig's subject


def project(rig: Rig, pts: np.ndarray) -> np.ndarray:
    """B×3 world points -> C×B×2 distorted pixels."""
    return np.stack([cam.project(pts) for cam in rig])


def line_dist(p: np.ndarray, o: np.ndarray, d: np.ndarray) -> float:
    return float(np.linalg.norm(np.cross(p - o, d)))


@pytest.fixture(scope="module")
def arc5():
    rig = arc_rig(5)   # distorted (k1 = -0.08, k2 = 0.03), 640×480, a 120° arc
    return rig, RigCache.of(rig)


@pytest.fixture
def qualisys(shared_data):
    rig = Rig.load(shared_data / "pose2sim-demo" / "S00_Calibration" / "Calib_qualisys.toml")
    return rig, RigCache.of(rig)


@pytest.mark.parametrize("method", METHODS)
def test_exact_rays_recover_the_point(arc5, method):
    rig, cache = arc5
    rng = np.random.default_rng(1)
    for _ in range(20):
        pts = rng.uniform(BOX_LO, BOX_HI, (B, 3))
        obs = Observations(project(rig, pts), rng.integers(50, 3000, (5, B)).astype(float))
        fused, state = fuse(cache, obs, None, FusionConfig(method=method))
        assert np.abs(fused.points_m - pts).max() < 1e-9
        assert fused.valid.all() and fused.used.all() and (fused.n_rays == 5).all()
        assert (fused.n_candidates == 5).all() and fused.residual_m.max() < 1e-9
        assert fused.method == method
        np.testing.assert_array_equal(state.points_m, fused.points_m)
        assert (state.held_frames == 0).all()


def test_rays_match_the_camera_model(arc5):
    rig, cache = arc5
    px = np.random.default_rng(2).uniform([0, 0], [639, 479], (5, B, 2))
    r = rays(cache, Observations(px, np.ones((5, B))))
    assert r.shape == (B, 5) and r.d5.shape == (5, B, 5)
    np.testing.assert_array_equal(r.d5[3:], r.d5[:2])
    for c, cam in enumerate(rig):
        o, d = cam.rays(px[c])
        np.testing.assert_allclose(r.o[:, c], o, atol=1e-12)
        np.testing.assert_allclose(r.d[:, :, c].T, d, atol=1e-11)


def visible_px(rig: Rig, pts: np.ndarray, area_m2: float = 0.01) -> np.ndarray:
    """C×B pixel counts R of fully visible blobs of `area_m2`: area · (f / z)²."""
    return np.stack([area_m2 * (cam.matrix[0, 0] / cam.to_camera(pts)[:, 2]) ** 2 for cam in rig]).round()


def _noisy_errors(rig: Rig, cache: RigCache, sigma_px: float, frames: int, seed: int, lo=BOX_LO, hi=BOX_HI,
                  config: FusionConfig = FusionConfig(), random_r: bool = False):
    rng = np.random.default_rng(seed)
    C = len(rig)
    errs = {m: [] for m in METHODS}
    valid = {m: 0 for m in METHODS}
    states = None
    for _ in range(frames):
        pts = rng.uniform(lo, hi, (B, 3))
        px = project(rig, pts) + rng.normal(0.0, sigma_px, (C, B, 2))
        rel = rng.integers(50, 3000, (C, B)).astype(float) if random_r else visible_px(rig, pts)
        res = fuse_methods(cache, Observations(px, rel), states, config)
        states = {m: v[1] for m, v in res.items()}
        for m, (f, _) in res.items():
            errs[m].append(np.linalg.norm(f.points_m - pts, axis=1)[f.valid])
            valid[m] += int(f.valid.sum())
    return {m: np.concatenate(e) for m, e in errs.items()}, valid


@pytest.mark.parametrize("weights, random_r", [("visibility", False), ("depth", False), ("depth", True),
                                               ("reliability", False), ("uniform", True)])
def test_with_pixel_noise_both_are_accurate_and_lsq_is_at_least_as_good(arc5, weights, random_r):
    """Every blob fully visible (R = its pixel count), or R unrelated to the views' quality."""
    rig, cache = arc5
    errs, valid = _noisy_errors(rig, cache, sigma_px=0.7, frames=300, seed=3,
                                config=FusionConfig(weights=weights), random_r=random_r)
    n = 300 * B
    assert valid["paper"] >= 0.99 * n and valid["lsq"] >= 0.99 * n
    assert errs["paper"].mean() < 0.02 and errs["lsq"].mean() < 0.02       # 0.7 px at 3.5 m ≈ 4 mm
    assert errs["lsq"].mean() <= errs["paper"].mean()
    # Not by a hair: the paper's point lies on ray 1, so ray 1's error is never averaged out.
    assert errs["lsq"].mean() < 0.85 * errs["paper"].mean()


def test_lsq_weights_are_selectable_and_all_accurate(arc5):
    rig, cache = arc5
    rng = np.random.default_rng(4)
    pts = rng.uniform(BOX_LO, BOX_HI, (B, 3))
    obs = Observations(project(rig, pts) + rng.normal(0, 0.5, (5, B, 2)), np.full((5, B), 400.0))
    for weights in ("depth", "reliability", "uniform"):
        f, _ = fuse(cache, obs, None, FusionConfig(method="lsq", weights=weights))
        assert f.valid.all() and np.linalg.norm(f.points_m - pts, axis=1).max() < 0.02


def _mismatch(rig, cache, pts, camera, rel=None):
    """Camera `camera` reports its left hand (blob 1) where the left foot (blob 3) is.

    (Not the right hand: with the cameras and both hands at about one height, the two hands lie
    near one epipolar plane, where criterion (6) cannot tell them apart: it tests how close two
    rays pass, not where.)"""
    px = project(rig, pts)
    px[camera, 1] = px[camera, 3]
    rel = np.full((len(rig), B), 500.0) if rel is None else rel
    return Observations(px, rel)


def test_criterion_6_rejects_a_mismatched_blob(arc5):
    rig, cache = arc5
    pts = np.array([[0, 0, 1.65], [0.4, 0.1, 1.0], [-0.4, 0.1, 1.0], [0.1, 0, 0.1], [-0.1, 0, 0.1], [0, 0, 1.2]])
    obs = _mismatch(rig, cache, pts, camera=3)
    for method in METHODS:
        f, _ = fuse(cache, obs, None, FusionConfig(method=method))
        assert f.valid.all()
        assert not f.used[1, 3] and f.used[1].sum() == 4      # the wrong ray is out, the rest in
        assert f.used[[0, 2, 3, 4, 5]].all()
        assert np.abs(f.points_m - pts).max() < 1e-9


def test_a_mismatch_in_the_most_reliable_camera(arc5):
    """The paper trusts ray 1: when it is the wrong one, every other ray fails (6) and the blob is
    held. The least-squares estimator has no privileged ray and recovers the point."""
    rig, cache = arc5
    pts = np.array([[0, 0, 1.65], [0.4, 0.1, 1.0], [-0.4, 0.1, 1.0], [0.1, 0, 0.1], [-0.1, 0, 0.1], [0, 0, 1.2]])
    rel = np.full((5, B), 500.0)
    rel[2, 1] = 5000.0                                           # camera 2's left hand: ray 1
    obs = _mismatch(rig, cache, pts, camera=2, rel=rel)
    prev = FusionState(np.full((B, 3), 7.0), np.zeros(B, dtype=np.int64))
    paper, _ = fuse(cache, obs, prev, FusionConfig(method="paper"))
    assert not paper.valid[1] and np.all(paper.points_m[1] == 7.0)   # held
    lsq, _ = fuse(cache, obs, prev, FusionConfig(method="lsq"))
    assert lsq.valid[1] and not lsq.used[1, 2] and lsq.used[1].sum() == 4
    assert np.abs(lsq.points_m[1] - pts[1]).max() < 1e-9


def test_swapped_hands_pass_criterion_6_but_not_least_squares(arc5):
    """One camera reports the right hand as the left: on a level arc both hands lie near one
    epipolar plane, so the wrong ray passes within vl_3D of ray 1 and the paper fuses it (the
    point is off by decimetres). All-ray least squares sees it miss the common point and drops it."""
    rig, cache = arc5
    pts = np.array([[0, 0, 1.65], [0.4, 0.1, 1.0], [-0.4, 0.1, 1.0], [0.1, 0, 0.1], [-0.1, 0, 0.1], [0, 0, 1.2]])
    for cam in (0, 2, 3, 4):
        px = project(rig, pts)
        px[cam, 1] = px[cam, 2]
        obs = Observations(px, np.full((5, B), 500.0))
        paper, _ = fuse(cache, obs, None, FusionConfig(method="paper"))
        assert paper.used[1, cam] and np.linalg.norm(paper.points_m[1] - pts[1]) > 0.1
        lsq, _ = fuse(cache, obs, None, FusionConfig(method="lsq"))
        assert not lsq.used[1, cam] and np.abs(lsq.points_m[1] - pts[1]).max() < 1e-9


def test_two_views_agreeing_on_a_wrong_point_are_outvoted(arc5):
    """Two side cameras both swap the hands (the 2-D tracker's typical failure at ±60°) and one
    of them is the most reliable view: the consensus of the three right views wins, exactly."""
    rig, cache = arc5
    pts = np.array([[0, 0, 1.65], [0.4, 0.1, 1.0], [-0.4, 0.1, 1.0], [0.1, 0, 0.1], [-0.1, 0, 0.1], [0, 0, 1.2]])
    px = project(rig, pts)
    for cam in (0, 4):
        px[cam, [1, 2]] = px[cam, [2, 1]]
    rel = np.full((5, B), 500.0)
    rel[0, [1, 2]] = 5000.0
    lsq, _ = fuse(cache, Observations(px, rel), None, FusionConfig(method="lsq"))
    for hand in (1, 2):
        assert list(np.flatnonzero(lsq.used[hand])) == [1, 2, 3]
        assert np.abs(lsq.points_m[hand] - pts[hand]).max() < 1e-9


def test_criterion_7_rejects_a_point_behind_a_camera(arc5):
    """A camera looking away from the subject reports a blob on the line through the subject's
    blob, but in front of itself: the rays' lines meet exactly (D = 0, (6) passes) and only (7),
    d_j · (T_1j − o_j) > 0, tells that the point is behind it."""
    rig, _ = arc5
    X = np.array([0.1, 0.2, 1.1])
    pos = np.array([0.0, 4.5, 1.5])                               # behind the arc, facing away
    away = CameraModel.looking_at("away", (640, 480), 554.0, pos, 2 * pos - X, dist=(-0.08, 0.03, 0, 0, 0))
    rig6 = Rig.of(list(rig) + [away])
    cache = RigCache.of(rig6)
    pts = np.tile(X, (B, 1)) + np.arange(B)[:, None] * np.array([0.0, 0.0, 0.01])
    px = project(rig6, pts)
    px[5] = away.project(2 * pos - pts)                           # in front of "away", on the same lines
    rel = np.full((6, B), 500.0)
    rel[0] = 900.0                                                # ray 1 is a good camera
    obs = Observations(px, rel)
    r = rays(cache, obs)
    for b in range(B):   # the line of the bad ray passes through the true point...
        assert line_dist(pts[b], r.o[:, 5], r.d[:, b, 5]) < 1e-9
        assert r.d[:, b, 5] @ (pts[b] - r.o[:, 5]) < 0           # ...behind its camera
    for method in METHODS:
        f, _ = fuse(cache, r, None, FusionConfig(method=method))
        assert f.valid.all() and not f.used[:, 5].any() and f.used[:, :5].all()
        assert np.abs(f.points_m - pts).max() < 1e-9


def test_fewer_than_two_rays_holds_the_previous_position(arc5):
    rig, cache = arc5
    pts = np.random.default_rng(5).uniform(BOX_LO, BOX_HI, (B, 3))
    px = project(rig, pts)
    rel = np.full((5, B), 300.0)
    for method in METHODS:
        cfg = FusionConfig(method=method)
        first, state = fuse(cache, Observations(px, rel), None, cfg)
        assert first.valid.all()
        rel2 = rel.copy()
        rel2[1:, 0] = 0.0       # head: one camera only
        rel2[:, 4] = 0.0        # right foot: no camera
        moved = project(rig, pts + 0.05)
        f, state2 = fuse(cache, Observations(moved, rel2), state, cfg)
        assert not f.valid[0] and not f.valid[4] and f.valid[[1, 2, 3, 5]].all()
        np.testing.assert_array_equal(f.points_m[[0, 4]], first.points_m[[0, 4]])
        assert np.isnan(f.residual_m[[0, 4]]).all() and (f.n_rays[[0, 4]] == 0).all()
        assert list(f.n_candidates) == [1, 5, 5, 5, 0, 5] and not f.used[[0, 4]].any()
        np.testing.assert_allclose(f.points_m[[1, 2, 3, 5]], pts[[1, 2, 3, 5]] + 0.05, atol=1e-9)
        assert list(state2.held_frames) == [1, 0, 0, 0, 1, 0]
        f3, state3 = fuse(cache, Observations(moved, rel2), state2, cfg)
        assert list(state3.held_frames) == [2, 0, 0, 0, 2, 0]
        np.testing.assert_array_equal(f3.points_m[0], first.points_m[0])
    # With nothing before, a blob never fused is NaN.
    f, _ = fuse(cache, Observations(px, np.zeros((5, B))), None, FusionConfig())
    assert np.isnan(f.points_m).all() and not f.valid.any()


def _skew_rays(rng, J, far=3.0):
    """J random unit rays passing near a point, their origins a few metres away."""
    X = rng.normal(0, 0.3, 3) + np.array([0.5, 0.2, 1.0])
    o = X + rng.normal(0, 1, (J, 3)) * far
    d = X + rng.normal(0, 0.03, (J, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _brute_point_on_ray1(o, d, w):
    """argmin over t of Σ_j w_j dist(o_1 + t d_1, ray j)², j ≥ 2, by golden section on a bracket."""
    def f(t):
        p = o[0] + t * d[0]
        return sum(w[j] * np.sum(np.cross(p - o[j], d[j]) ** 2) for j in range(1, len(o)))
    ts = np.linspace(-20, 20, 4001)
    k = int(np.argmin([f(t) for t in ts]))
    a, b = ts[max(k - 1, 0)], ts[min(k + 1, len(ts) - 1)]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(200):
        c, e = b - g * (b - a), a + g * (b - a)
        if f(c) < f(e):
            b = e
        else:
            a = c
    return o[0] + (a + b) / 2 * d[0]


def test_eq5_is_the_least_squares_point_on_ray_1_under_the_papers_weights():
    rng = np.random.default_rng(6)
    for J in (2, 3, 5):
        o, d = _skew_rays(rng, J)
        w_paper = 1.0 / (1.0 + np.sum(np.cross(o, d) ** 2, axis=1))   # 1 / (1 + |o_j × d_j|²)
        T = eq5(o[0], d[0], o[1:], d[1:])
        np.testing.assert_allclose(T, _brute_point_on_ray1(o, d, w_paper), atol=1e-7)
        assert line_dist(T, o[0], d[0]) < 1e-12                        # on ray 1
        if J > 2:  # the weights matter: uniform weights give another point
            T_uniform = _brute_point_on_ray1(o, d, np.ones(J))
            assert np.linalg.norm(T - T_uniform) > 1e-5


def test_vectorised_paper_fusion_is_the_literal_eq5(arc5):
    rig, cache = arc5
    rng = np.random.default_rng(7)
    for _ in range(50):
        pts = rng.uniform(BOX_LO, BOX_HI, (B, 3))
        px = project(rig, pts) + rng.normal(0, 2.0, (5, B, 2))
        rel = rng.integers(0, 3000, (5, B)).astype(float)
        rel[rng.random((5, B)) < 0.2] = 0
        r = rays(cache, Observations(px, rel))
        f = fuse_paper(r, np.zeros((B, 3)), FusionConfig(vl_3d_m=0.03))
        for b in range(B):
            if not f.valid[b]:
                continue
            i1 = int(np.argmax(rel[:, b]))
            js = [j for j in range(5) if f.used[b, j] and j != i1]
            assert f.used[b, i1] and js
            T = eq5(r.o[:, i1], r.d[:, b, i1], r.o[:, js].T, r.d[:, b, js].T)
            np.testing.assert_allclose(f.points_m[b], T, atol=1e-12)
            dist = [line_dist(T, r.o[:, j], r.d[:, b, j]) for j in [i1, *js]]
            assert f.residual_m[b] == pytest.approx(np.sqrt(np.mean(np.square(dist))), rel=1e-9, abs=1e-12)


def test_selection_follows_the_paper(arc5):
    """Ray 1 is the largest R; candidates need R ≠ 0; (6) uses vl_3D on D_j; ties: the first."""
    rig, cache = arc5
    rng = np.random.default_rng(8)
    pts = rng.uniform(BOX_LO, BOX_HI, (B, 3))
    px = project(rig, pts) + rng.normal(0, 1.0, (5, B, 2))
    rel = np.full((5, B), 100.0)
    rel[3] = 200.0
    rel[4, 0] = 0.0
    r = rays(cache, Observations(px, rel))
    f = fuse_paper(r, np.zeros((B, 3)), FusionConfig(vl_3d_m=10.0))
    assert not f.used[0, 4] and f.used[0, :4].all() and f.used[1:].all()
    for b in range(B):  # T lies on ray 1 (camera 3)
        assert line_dist(f.points_m[b], r.o[:, 3], r.d[:, b, 3]) < 1e-12
    # A threshold below the rays' actual distances rejects them: held.
    tight = fuse_paper(r, np.zeros((B, 3)), FusionConfig(vl_3d_m=1e-6))
    assert not tight.valid.any()
    # Equal R everywhere: ray 1 is camera 0.
    r_eq = rays(cache, Observations(px, np.full((5, B), 100.0)))
    f_eq = fuse_paper(r_eq, np.zeros((B, 3)), FusionConfig(vl_3d_m=10.0))
    for b in range(B):
        assert line_dist(f_eq.points_m[b], r_eq.o[:, 0], r_eq.d[:, b, 0]) < 1e-12


def _shifted(rig: Rig, v: np.ndarray) -> Rig:
    """The same cameras in a world frame whose origin is moved by -v (every centre + v)."""
    return Rig.of([dataclasses.replace(c, tvec=c.tvec - c.R @ v, form=None) for c in rig])


def test_the_papers_weights_depend_on_the_world_origin_and_lsq_does_not(arc5):
    """Eq. 5 weighs ray j by 1 / (1 + |o_j × d_j|²), |o_j × d_j| the distance of its line from
    the world origin: moving the origin moves the fused point (with three or more rays) by more
    than the shift itself. With two rays the weight cancels. Least squares is translation-invariant."""
    rig, cache = arc5
    v = np.array([20.0, -35.0, 3.0])
    moved = _shifted(rig, v)
    cache_m = RigCache.of(moved)
    rng = np.random.default_rng(9)
    pts = rng.uniform(BOX_LO, BOX_HI, (B, 3))
    px = project(rig, pts) + rng.normal(0, 1.0, (5, B, 2))
    np.testing.assert_allclose(project(moved, pts + v), project(rig, pts), atol=1e-6)
    rel = np.full((5, B), 100.0)
    rel[0] = 300.0
    cfg = FusionConfig(vl_3d_m=1.0)
    a, _ = fuse(cache, Observations(px, rel), None, cfg)
    b, _ = fuse(cache_m, Observations(px, rel), None, cfg)
    assert a.valid.all() and b.valid.all()
    shift = np.linalg.norm(b.points_m - v - a.points_m, axis=1)
    assert shift.min() > 1e-5                                  # not where it was: origin-dependent
    assert shift.max() < 0.01                                  # but still a good point
    la, _ = fuse(cache, Observations(px, rel), None, dataclasses.replace(cfg, method="lsq"))
    lb, _ = fuse(cache_m, Observations(px, rel), None, dataclasses.replace(cfg, method="lsq"))
    np.testing.assert_allclose(lb.points_m - v, la.points_m, atol=1e-9)
    # Two rays: T_{1,j} is the point of ray 1 nearest ray j, wherever the origin is.
    rel2 = np.zeros((5, B))
    rel2[[0, 2]] = [[300.0] * B, [100.0] * B]
    a2, _ = fuse(cache, Observations(px, rel2), None, cfg)
    b2, _ = fuse(cache_m, Observations(px, rel2), None, cfg)
    np.testing.assert_allclose(b2.points_m - v, a2.points_m, atol=1e-9)


def test_real_pose2sim_rig_round_trip(qualisys):
    """Calib_qualisys.toml: 4 portrait cameras (1088×1920), real intrinsics and distortion."""
    rig, cache = qualisys
    assert len(rig) == 4 and rig[0].size == (1088, 1920) and np.any(rig[0].dist != 0)
    centre = np.array([-0.94, -0.02, 0.6])
    lo, hi = centre + [-0.4, -0.4, -0.5], centre + [0.4, 0.4, 0.9]
    rng = np.random.default_rng(10)
    for _ in range(20):
        pts = rng.uniform(lo, hi, (B, 3))
        px = project(rig, pts)
        assert (px >= 0).all() and (px[..., 0] < 1088).all() and (px[..., 1] < 1920).all()
        for method in METHODS:
            f, _ = fuse(cache, Observations(px, np.full((4, B), 200.0)), None, FusionConfig(method=method))
            assert f.valid.all() and np.abs(f.points_m - pts).max() < 1e-9
    errs, valid = _noisy_errors(rig, cache, sigma_px=1.0, frames=200, seed=11, lo=lo, hi=hi)
    assert errs["paper"].mean() < 0.01 and errs["lsq"].mean() <= errs["paper"].mean()


def _packet(cam: int, px: np.ndarray, rel: np.ndarray, t_ns: int, size=(640, 480)) -> BlobPacket:
    blobs = tuple(Blob(b, Status.TRACKED if rel[b] else Status.LOST, float(px[b, 0]), float(px[b, 1]),
                       int(rel[b]), int(rel[b])) for b in range(B))
    return BlobPacket(camera_id=cam, seq=0, counter=0, t_capture_ns=t_ns, t_processed_ns=t_ns, t_sent_ns=t_ns,
                      width=size[0], height=size[1], blobs=blobs)


def test_fusing_a_receiver_group(arc5):
    rig, cache = arc5
    pts = np.random.default_rng(12).uniform(BOX_LO, BOX_HI, (B, 3))
    px = project(rig, pts).astype(np.float32).astype(np.float64)   # what float32 on the wire keeps
    rel = np.full((5, B), 250.0)
    rel[4] = 0.0
    asm = Assembler(range(5), 33_333_333)
    t = 10**12
    groups = []
    for c in range(4):   # camera 4 sends nothing: its rays are absent
        groups += asm.push(_packet(c, px[c], rel[c], t), t + 1000)
    groups += asm.poll(t + 10**9)
    (g,) = groups
    obs = observations(cache, g)
    np.testing.assert_array_equal(obs.px[:4], px[:4])
    assert (obs.reliability[4] == 0).all()
    for method in METHODS:
        f, _ = fuse(cache, g, None, FusionConfig(method=method))
        f2, _ = fuse(cache, Observations(px, rel), None, FusionConfig(method=method))
        np.testing.assert_array_equal(f.points_m, f2.points_m)
        assert not f.used[:, 4].any() and (f.n_rays == 4).all()
        assert np.abs(f.points_m - pts).max() < 1e-5             # float32 centroids: ~1e-5 px


def test_centroids_in_another_image_size_are_rescaled(arc5):
    rig, cache = arc5
    pts = np.random.default_rng(13).uniform(BOX_LO, BOX_HI, (B, 3))
    px = project(rig, pts)
    half = (px + 0.5) / 2 - 0.5      # the same centroids in a 320×240 image (cv2.resize's mapping)
    packets = {c: _packet(c, half[c], np.full(B, 100.0), 0, size=(320, 240)) for c in range(5)}
    obs = observations(cache, packets)
    np.testing.assert_allclose(obs.px, px, atol=1e-3)            # float32 on the wire


def test_fuse_methods_runs_both_on_the_same_rays(arc5):
    rig, cache = arc5
    rng = np.random.default_rng(14)
    pts = rng.uniform(BOX_LO, BOX_HI, (B, 3))
    obs = Observations(project(rig, pts) + rng.normal(0, 1, (5, B, 2)), np.full((5, B), 100.0))
    res = fuse_methods(cache, obs, None, FusionConfig(method="paper"))
    assert set(res) == set(METHODS)
    for m, (f, st) in res.items():
        alone, _ = fuse(cache, obs, None, FusionConfig(method=m))
        np.testing.assert_array_equal(f.points_m, alone.points_m)
        assert f.method == m and isinstance(st, FusionState)
    with pytest.raises(ValueError, match="not one of"):
        fuse_methods(cache, obs, None, FusionConfig(), methods=("magic",))


def test_lsq_drops_the_worst_ray_and_holds_two_that_disagree(arc5):
    rig, cache = arc5
    pts = np.random.default_rng(15).uniform(BOX_LO, BOX_HI, (B, 3))
    px = project(rig, pts)
    px[1, 0] += [60.0, 0.0]          # two wrong rays for the head, in different cameras
    px[3, 0] += [0.0, -45.0]
    r = rays(cache, Observations(px, np.full((5, B), 100.0)))
    f = fuse_lsq(r, np.zeros((B, 3)), FusionConfig(method="lsq"))
    assert f.valid.all() and list(np.flatnonzero(f.used[0])) == [0, 2, 4]
    assert np.abs(f.points_m - pts).max() < 1e-9
    # Only two rays, passing far apart: neither can be trusted.
    rel = np.zeros((5, B))
    rel[[0, 3]] = 100.0
    f2 = fuse_lsq(rays(cache, Observations(px, rel)), np.full((B, 3), 5.0), FusionConfig(method="lsq"))
    assert not f2.valid[0] and np.all(f2.points_m[0] == 5.0) and f2.valid[1:].all()


@pytest.mark.parametrize("kwargs", [dict(method="dlt"), dict(weights="magic"), dict(vl_3d_m=0),
                                    dict(vl_3d_m=float("nan")), dict(max_ray_dist_m=-1),
                                    dict(min_reliability=0)])
def test_config_validates(kwargs):
    with pytest.raises(ValueError):
        FusionConfig(**kwargs)


def test_config_defaults():
    cfg = FusionConfig()
    assert cfg.method == "paper" and cfg.max_ray_dist_m == cfg.vl_3d_m / 2


def test_observations_shape_is_checked(arc5):
    _, cache = arc5
    with pytest.raises(ValueError, match="rig has 5"):
        rays(cache, Observations.empty(3))


def test_bench_reports_both_methods():
    from host.bench.fusion import bench

    out = bench(frames=50, cameras=8)
    assert {"rays_us", "paper_us", "lsq_us", "both_us", "from_group_us"} <= set(out)
    assert out["cameras"] == 8 and out["blobs"] == 6
    # Figures only: their speed is the benchmark's to judge (`blobcap-host bench`), not a timed test's.
    assert out["paper_us"] > 0 and out["lsq_us"] > 0


@pytest.mark.parametrize("cameras, motion", [(5, "exercise"), (4, "kick")])
def test_on_simulated_bodies_lsq_beats_the_paper(cameras, motion):
    """The simulator's visible-mask centroids (what 2DPM measures: partly occluded blobs are
    biased towards their visible part) with 1 px noise, against the parts' 3-D centroids, R the
    visible pixel count. Visibility-weighted least squares is the better estimator on average."""
    from hal.camera.simulated import SimCamera
    from hal.url import build

    cams = [SimCamera.from_url(build("sim", camera=i, cameras=cameras, motion=motion, rate="max", t0_ns=0))
            for i in range(cameras)]
    cache = RigCache.of(cams[0].rig)
    rng = np.random.default_rng(16)
    states = None
    errs = {m: [] for m in METHODS}
    for _ in range(90):
        px, rel = np.zeros((cameras, B, 2)), np.zeros((cameras, B))
        for i, cam in enumerate(cams):
            truth = cam.read().meta["truth"]
            seen = np.isfinite(truth.centroid_px).all(axis=1) & (truth.visible_px >= 20)
            px[i][seen] = truth.centroid_px[seen] + rng.normal(0, 1.0, (seen.sum(), 2))
            rel[i][seen] = truth.visible_px[seen]
        res = fuse_methods(cache, Observations(px, rel), states, FusionConfig())
        states = {m: v[1] for m, v in res.items()}
        for m, (f, _) in res.items():
            errs[m].append(np.linalg.norm(f.points_m - truth.blob_centres_m, axis=1))
    for cam in cams:
        cam.close()
    paper, lsq = np.nanmean(errs["paper"]), np.nanmean(errs["lsq"])
    assert paper < 0.02 and lsq < 0.02
    assert lsq < paper


def test_anchored_point_is_the_weighted_nearest_point_on_the_most_reliable_ray():
    """The anchored torso: on the largest-R used ray, at the t that minimises the weighted sum
    of squared distances to the other used rays (checked by brute force over t)."""
    from host.fusion import _on_best_ray, rays

    rig = arc_rig(6)
    cache = RigCache.of(rig)
    rng = np.random.default_rng(11)
    for _ in range(20):
        pts = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], (6, 3))
        px = project(rig, pts) + rng.normal(0, 2.0, (len(rig), 6, 2))
        rel = rng.integers(0, 500, (len(rig), 6)).astype(float)
        r = rays(cache, Observations(px, rel))
        B, C = r.reliability.shape
        w = (r.reliability > 100) * rng.uniform(0.2, 3.0, (B, C))
        d, o = r.d, r.o
        Qt = np.empty((B, 13, C))
        Qt[:, :9] = (d[:, None] * d[None, :]).reshape(9, B, C).transpose(1, 0, 2)
        oo = o[:, None, :]                                              # 3×1×C
        Qt[:, 9:12] = (oo - np.sum(d * oo, axis=0) * d).transpose(1, 0, 2)  # (I − d dᵀ)·o per ray
        Qt[:, 12] = 1.0
        got = _on_best_ray(r, Qt, w, np.arange(B))
        for b in range(B):
            if (w[b] > 0).sum() < 2:
                continue
            j1 = int(np.argmax(np.where(w[b] > 0, r.reliability[b], -1.0)))
            ts = np.linspace(0.0, 12.0, 120_001)
            cand = o[:, j1, None] + ts * d[:, b, j1, None]            # 3×T points on ray j1
            cost = sum(w[b, j] * np.sum(np.cross((cand - o[:, j, None]).T, d[:, b, j]) ** 2, axis=1)
                       for j in range(C) if w[b, j] > 0)
            want = cand[:, int(np.argmin(cost))]
            assert line_dist(got[:, b], o[:, j1], d[:, b, j1]) < 1e-9
            assert np.linalg.norm(got[:, b] - want) < 2e-4, b


# -- same-colour blobs that touch in a view --------------------------------------------------------


def _disc(b: int, x: float, y: float, n: int, radius_px: float) -> Blob:
    """A uniform disc's blob: σ² = ρ²/4 along every axis."""
    v = radius_px ** 2 / 4.0
    return Blob(b, Status.TRACKED, x, y, n, n, v, 0.0, v)


def test_touching_reads_each_blob_as_the_disc_of_its_moments():
    a = _disc(3, 100.0, 200.0, 60, 8.0)
    assert touching(a, _disc(4, 115.0, 200.0, 60, 8.0))          # 15 px apart, radii 8 + 8
    assert not touching(a, _disc(4, 117.0, 200.0, 60, 8.0))
    assert touching(a, _disc(4, 100.0, 215.0, 60, 8.0))          # any direction
    elongated = Blob(4, Status.TRACKED, 100.0, 215.0, 60, 60, 1.0, 0.0, 64.0)   # a tall blob: ρ 16 up/down
    assert touching(_disc(3, 100.0, 200.0, 60, 1.0), elongated)
    assert not touching(_disc(3, 115.0, 215.0, 60, 1.0), elongated)            # beside it: ρ 2
    assert not touching(Blob(3, Status.TRACKED, 100.0, 200.0, 60, 60), Blob(4, Status.TRACKED, 101.0, 200.0, 60, 60))


def test_a_view_whose_feet_touch_weighs_by_the_smaller_count(arc5):
    """A foot on the ground beside the other in one view: the k-means there gave the right foot
    the left foot's pixels (R 118 against 43, where each had ~60) and moved its centroid 5 px
    towards the other foot, as the suite's `kick` take showed in its front camera. The other
    views are exact."""
    rig, cache = arc5
    pts = np.array([[0, 0, 1.65], [0.4, 0.1, 1.0], [-0.4, 0.1, 1.0], [-0.09, 0.05, 0.04], [0.09, 0.0, 0.04],
                    [0, 0, 1.2]])
    px = project(rig, pts)
    rel = np.full((5, B), 60.0)
    bad = 2
    towards = px[bad, 3] - px[bad, 4]
    px[bad, 4] += 5.0 * towards / np.linalg.norm(towards)
    rel[bad, 3], rel[bad, 4] = 43.0, 118.0
    gap = float(np.linalg.norm(px[bad, 3] - px[bad, 4]))
    packets = {}
    for c in range(5):
        blobs = [Blob(b, Status.TRACKED, float(px[c, b, 0]), float(px[c, b, 1]), int(rel[c, b]), int(rel[c, b]))
                 for b in range(B)]
        if c == bad:      # feet whose discs touch there: radii from their pixel counts, as the edge's moments give
            for b in (3, 4):
                blobs[b] = _disc(b, float(px[c, b, 0]), float(px[c, b, 1]), int(rel[c, b]), 0.6 * gap)
        packets[c] = BlobPacket(camera_id=c, seq=0, counter=0, t_capture_ns=0, t_processed_ns=0, t_sent_ns=0,
                                width=640, height=480, blobs=tuple(blobs))
    obs = observations(cache, packets)
    assert obs.shared is not None and obs.shared[bad, [3, 4]].all() and obs.shared.sum() == 2
    r = rays(cache, obs)
    assert r.visible[4, bad] == 43.0 and r.visible[3, bad] == 43.0 and r.visible[4, 0] == 60.0
    shared, _ = fuse(cache, obs, None, FusionConfig(method="lsq"))             # the default
    unshared, _ = fuse(cache, obs, None, FusionConfig(method="lsq", shared_pixels=False))

    def err(f):
        return float(np.linalg.norm(f.points_m[4] - pts[4])) * 1000

    # The merged view's weight was (118/60)³ ≈ 7.6 of any other's; now (43/60)³ ≈ 0.37.
    print(f"merged view weighed by R: {err(unshared):.1f} mm; by the smaller count: {err(shared):.1f} mm")
    assert err(unshared) > 3 * err(shared) and err(shared) < 6.0, (err(unshared), err(shared))

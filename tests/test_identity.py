# SPDX-License-Identifier: MIT
"""Left and right decided from every view at once (host.identity), 3-D tracking (host.track3d)
and the body's facing (host.heading), on exact projections of known points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hal.calibration import arc_rig, ring_rig
from host.fusion import FusionConfig, Observations, RigCache, fuse, rays
from host.heading import HeadingConfig, HeadingState, estimate, measure, view_deg
from host.identity import IdentityConfig, resolve
from host.track3d import Status, TrackConfig, TrackState, update

PERIOD_NS = 33_333_333   # one frame at 30 fps

BLOBS = np.array([[0.0, 0.0, 1.62], [-0.35, 0.15, 1.1], [0.30, 0.25, 1.2], [-0.12, 0.0, 0.05], [0.14, 0.05, 0.05],
                  [0.0, 0.0, 1.25]])


def observe(rig, points, *, crossed=(), cross_feet=(), hidden=()):
    """Every camera's exact projection of `points` (6×3); cameras in `crossed` (`cross_feet`)
    report their hands (feet) the wrong way round; (camera, blob) in `hidden` is not seen."""
    C = len(rig)
    px = np.zeros((C, 6, 2))
    rel = np.full((C, 6), 300.0)
    for c, cam in enumerate(rig):
        px[c] = cam.project(points)
        if c in crossed:
            px[c, [1, 2]] = px[c, [2, 1]]
        if c in cross_feet:
            px[c, [3, 4]] = px[c, [4, 3]]
    for c, b in hidden:
        rel[c, b] = 0.0
    return Observations(px, rel)


@pytest.mark.parametrize("rig", [arc_rig(4), ring_rig(4)], ids=["arc", "ring"])
@pytest.mark.parametrize("crossed", [(0,), (1, 3), (0, 1, 2)])
def test_crossed_views_are_found_from_the_rays_alone_and_the_majority_keeps_its_names(rig, crossed):
    cache = RigCache.of(rig)
    obs = observe(rig, BLOBS, crossed=crossed, cross_feet=(2,))
    fixed, relabel = resolve(cache, obs, None)
    if len(crossed) <= len(rig) // 2:
        expect = set(crossed)              # the fewest crossings: the crossed minority is put right
    else:
        expect = set(range(len(rig))) - set(crossed)   # no prediction: most edges' own labels win
    assert {c for c in range(len(rig)) if relabel.crossed[c, 0]} == expect
    assert {c for c in range(len(rig)) if relabel.crossed[c, 1]} == {2}
    points = fuse(cache, fixed, None, FusionConfig(method="lsq"))[0].points_m
    if len(crossed) <= len(rig) // 2:
        assert np.abs(points[1:5] - BLOBS[1:5]).max() < 1e-6


@pytest.mark.parametrize("rig", [arc_rig(4), ring_rig(4)], ids=["arc", "ring"])
def test_without_a_prediction_the_bodys_facing_decides_between_consistent_labels(rig):
    """Every view crossed is as consistent as none: without a prediction the fewest crossings
    would win and the rig's labels would be born crossed for good (a live `exercise` whose two
    side cameras started first). The facing breaks the tie; without one, the old rule."""
    cache = RigCache.of(rig)
    everyone = tuple(range(len(rig)))
    # (views crossed, the facing, the views resolve crosses back)
    cases = [(everyone, 0.0, everyone),                     # the body faces +y: all put right
             ((0, 1, 2), 0.0, (0, 1, 2)),                   # a crossed majority too
             ((), 0.0, ()),                                 # right as they are
             ((), math.pi, everyone),                       # the same blobs facing away: its right is −x
             ((0, 1, 2), math.radians(60.0), (0, 1, 2)),    # within 90° of the truth is enough
             (everyone, None, ())]                          # no facing: the edges' own labels
    for crossed, facing, expect in cases:
        obs = observe(rig, BLOBS, crossed=crossed, cross_feet=crossed)
        _, relabel = resolve(cache, obs, None, facing_rad=facing)
        for pair in (0, 1):
            assert set(np.flatnonzero(relabel.crossed[:, pair]).tolist()) == set(expect), (crossed, facing, pair)
    # With a prediction the facing is not asked: continuity decides (a body seen mid-turn).
    obs = observe(rig, BLOBS, crossed=everyone)
    predicted = BLOBS.copy()
    predicted[[1, 2]] = predicted[[2, 1]]
    _, relabel = resolve(cache, obs, predicted, facing_rad=0.0)
    assert not relabel.crossed.any()


def test_with_a_prediction_even_a_crossed_majority_is_put_right():
    rig = arc_rig(4)
    cache = RigCache.of(rig)
    obs = observe(rig, BLOBS, crossed=(0, 1, 2))
    predicted = BLOBS + np.random.default_rng(0).normal(0, 0.02, BLOBS.shape)   # the last frame, moved on
    fixed, relabel = resolve(cache, obs, predicted)
    assert relabel.crossed[:, 0].tolist() == [True, True, True, False]
    points = fuse(cache, fixed, None, FusionConfig(method="lsq"))[0].points_m
    assert np.abs(points[1:3] - BLOBS[1:3]).max() < 1e-6


def test_a_lone_blob_takes_the_label_of_the_point_its_ray_meets():
    rig = arc_rig(4)
    cache = RigCache.of(rig)
    obs = observe(rig, BLOBS, hidden=[(3, 1)])
    # Camera 3 sees only the right hand, but calls it the left one.
    px, rel = obs.px.copy(), obs.reliability.copy()
    px[3, 1], rel[3, 1], rel[3, 2] = px[3, 2], 300.0, 0.0
    fixed, relabel = resolve(cache, Observations(px, rel), BLOBS)
    assert relabel.moved[3, 0] == 1 and fixed.reliability[3, 1] == 0 and fixed.reliability[3, 2] == 300.0
    assert not relabel.crossed.any()


def test_a_view_tracking_the_wrong_blob_does_not_get_a_good_view_crossed():
    rig = arc_rig(4)
    cache = RigCache.of(rig)
    # Cameras 2 and 3 do not see the right hand; camera 1's right-hand tracker sits on something
    # else 0.7 m away (as on the `turn` motion: a blob low in the image). A plain least-squares
    # score lets that stray view decide, and crosses camera 0, which is right.
    obs = observe(rig, BLOBS, hidden=[(2, 2), (3, 2)])
    px = obs.px.copy()
    px[1, 2] = rig[1].project((BLOBS[2] + [0.2, -0.1, -0.65])[None])[0]
    predicted = BLOBS + np.random.default_rng(1).normal(0, 0.02, BLOBS.shape)
    fixed, relabel = resolve(cache, Observations(px, obs.reliability), predicted)
    assert not relabel.crossed.any()
    f = fuse(cache, fixed, None, FusionConfig(method="lsq"))[0]
    assert f.valid[1] and np.linalg.norm(f.points_m[1] - BLOBS[1]) < 1e-6    # the left hand, all four views


def test_identity_off_changes_nothing():
    rig = arc_rig(4)
    obs = observe(rig, BLOBS, crossed=(1,))
    fixed, relabel = resolve(RigCache.of(rig), obs, None, IdentityConfig(enabled=False))
    assert fixed is obs and not relabel.any


# -- 3-D tracking ----------------------------------------------------------------------------------


def fused_of(cache, points, hidden=()):
    rig = cache.rig
    obs = observe(rig, points, hidden=hidden)
    return fuse(cache, obs, None, FusionConfig(method="lsq"))[0], rays(cache, obs)


def test_a_blob_seen_by_one_camera_is_put_on_its_ray_and_one_seen_by_none_is_predicted_then_held():
    rig = arc_rig(4)
    cache = RigCache.of(rig)
    period = 33_333_333
    v = np.array([0.6, 0.0, 0.3])      # the left hand moves at 0.67 m/s

    def at(k):
        pts = BLOBS.copy()
        pts[1] += v * k * period / 1e9
        return pts

    def tracked_until(k_end):
        state = TrackState.initial()
        for k in range(k_end):
            f, r = fused_of(cache, at(k))
            res, state = update(state, f, r, k * period, 1.75)
            assert (res.status == Status.FUSED).all()
        return state

    state = tracked_until(10)
    errors = []
    for k in range(10, 40):                                           # only camera 3 sees it, for 1 s
        f, r = fused_of(cache, at(k), hidden=[(0, 1), (1, 1), (2, 1)])
        res, state = update(state, f, r, k * period, 1.75)
        assert res.status[1] == Status.ONE_VIEW
        errors.append(np.linalg.norm(res.points_m[1] - at(k)[1]))
    # On its ray, off only in depth: the first frames bridged by the velocity, then no further
    # off than the hand has moved along the ray (its depth is the prediction echoed back, and
    # must not run away, as it did when the echo fed the velocity).
    moved_along = abs((at(39)[1] - at(10)[1]) @ r.d[:, 1, 3])
    assert max(errors[:2]) < 0.01 and max(errors) <= moved_along + 0.01

    state = tracked_until(10)
    for k in range(10, 30):                                           # no camera sees it
        f, r = fused_of(cache, at(k), hidden=[(c, 1) for c in range(4)])
        res, state = update(state, f, r, k * period, 1.75)
        if (k - 9) * period / 1e9 <= 0.3:
            assert res.status[1] == Status.PREDICTED
            assert np.linalg.norm(res.points_m[1] - at(k)[1]) < 0.02    # constant velocity: bridged
        else:
            assert res.status[1] == Status.HELD


def still(cache, frames: int, period: int):
    """A track of the standing subject over `frames` frames."""
    state = TrackState.initial()
    for k in range(frames):
        f, r = fused_of(cache, BLOBS)
        res, state = update(state, f, r, k * period, 1.75)
    return state


@pytest.mark.parametrize("on_body", [True, False], ids=["on the body", "in the room"])
def test_a_hand_hidden_while_the_performer_walks_on_is_held_where_it_was_on_the_body(on_body):
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    config = TrackConfig(hold_on_body=on_body)
    walk = np.array([0.0, 1.2, 0.0])          # 1.2 m/s: the whole body walks across the room
    state = TrackState.initial()
    errors = []
    for k in range(45):                       # the left hand hidden from every camera after 0.5 s
        pts = BLOBS + walk * k * period / 1e9
        f, r = fused_of(cache, pts, hidden=[(c, 1) for c in range(4)] if k >= 15 else ())
        res, state = update(state, f, r, k * period, 1.75, config)
        errors.append(np.linalg.norm(res.points_m[1] - pts[1]))
    assert res.status[1] == Status.HELD
    if on_body:
        assert max(errors) < 0.01
    else:                                     # left behind: 1.2 m/s × 1 s
        assert errors[-1] > 1.0


def test_an_impossible_jump_is_refused_until_it_persists():
    rig = arc_rig(4)
    cache = RigCache.of(rig)
    period = 33_333_333
    state = still(cache, 5, period)
    jumped = BLOBS.copy()
    jumped[2] += [1.2, 0.0, 0.0]            # the right hand 1.2 m away in one frame, outside reach
    for k in range(5, 9):
        f, r = fused_of(cache, jumped)
        res, state = update(state, f, r, k * period, 1.75)
        if k < 8:
            assert res.status[2] == Status.PREDICTED and np.linalg.norm(res.points_m[2] - BLOBS[2]) < 0.01
    assert res.status[2] == Status.FUSED    # the fourth refusal in a row: it really is there


def test_a_refused_point_gives_way_to_the_view_that_still_sees_the_blob():
    rig = arc_rig(4)
    cache = RigCache.of(rig)
    period = 33_333_333
    state = still(cache, 5, period)
    # Three views put the right hand 0.9 m away and agree with each other; camera 0 still sees it.
    elsewhere = BLOBS.copy()
    elsewhere[2] += [0.0, -0.4, -0.8]
    obs = observe(rig, elsewhere)
    px = obs.px.copy()
    px[0, 2] = rig[0].project(BLOBS[2][None])[0]
    obs = Observations(px, obs.reliability)
    f, r = fuse(cache, obs, None, FusionConfig(method="lsq"))[0], rays(cache, obs)
    assert np.linalg.norm(f.points_m[2] - elsewhere[2]) < 0.01
    res, state = update(state, f, r, 5 * period, 1.75)
    assert res.status[2] == Status.ONE_VIEW and np.linalg.norm(res.points_m[2] - BLOBS[2]) < 0.01


def _ghost_views(rig, ghost_depth_m=0.6):
    """Both hands' observations while the left hand is hidden from every camera, but for two
    views whose left-hand trackers sit on other things (CMU 131_01's case): camera 0's on the
    right hand, camera 1's on a point of camera 0's ray through it, `ghost_depth_m` beyond the
    right hand. Their two rays meet there exactly: a ghost. Returns (observations, ghost)."""
    obs = observe(rig, BLOBS, hidden=[(c, 1) for c in range(len(rig))])
    px, rel = obs.px.copy(), obs.reliability.copy()
    c0 = rig[0].centre
    ray = (BLOBS[2] - c0) / np.linalg.norm(BLOBS[2] - c0)
    ghost = BLOBS[2] + ghost_depth_m * ray
    px[0, 1] = rig[0].project(BLOBS[2][None])[0]
    px[1, 1] = rig[1].project(ghost[None])[0]
    rel[[0, 1], 1] = 300.0
    return Observations(px, rel), ghost


def _left_hand_lost(cache, period, config=None):
    """The standing subject's track, then its left hand hidden from every camera for half a
    second: lost past the bridge, held."""
    config = config or TrackConfig()
    state = still(cache, 5, period)
    for k in range(5, 20):
        f, r = fused_of(cache, BLOBS, hidden=[(c, 1) for c in range(4)])
        res, state = update(state, f, r, k * period, 1.75, config)
    assert res.status[1] == Status.HELD
    return state


@pytest.mark.parametrize("explained_m", [0.05, 0.0], ids=["default", "test off"])
def test_a_lost_hand_is_not_taken_back_at_a_ghost_of_two_rays_one_on_the_other_hand(explained_m):
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    config = TrackConfig(explained_m=explained_m)
    state = _left_hand_lost(cache, period, config)
    obs, ghost = _ghost_views(rig)
    for k in range(20, 26):
        f = fuse(cache, obs, None, FusionConfig(method="lsq"))[0]
        assert f.valid[1] and np.linalg.norm(f.points_m[1] - ghost) < 1e-6   # fusion itself is fooled
        res, state = update(state, f, rays(cache, obs), k * period, 1.75, config)
    if explained_m:
        assert res.status[1] == Status.HELD and np.linalg.norm(res.points_m[1] - BLOBS[1]) < 1e-6
        assert res.status[2] == Status.FUSED
    else:                                                             # what happened before the test
        assert np.linalg.norm(res.points_m[1] - ghost) < 1e-6


def test_a_hand_followed_on_one_ray_is_not_taken_back_at_a_ghost_either():
    """The left hand hidden from all cameras but one, which follows it for half a second (one
    view a frame: accepted, so the hand is never "lost"), then loses it too while two others'
    trackers sit on the right hand and on a point of that ray (CMU 131_01 on the arc, frames
    193-203: the one view's ray still passed the prediction, and the ghost of the two was taken
    1.06 m off and followed for 0.4 s). One-view frames are no evidence, so the ghost test
    counts from the last frame the hand was fused."""
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    state = still(cache, 5, period)
    for k in range(5, 20):
        f, r = fused_of(cache, BLOBS, hidden=[(c, 1) for c in (0, 1, 3)])
        res, state = update(state, f, r, k * period, 1.75)
        assert res.status[1] == Status.ONE_VIEW, k
    obs, ghost = _ghost_views(rig)
    for k in range(20, 26):
        f = fuse(cache, obs, None, FusionConfig(method="lsq"))[0]
        assert f.valid[1] and np.linalg.norm(f.points_m[1] - ghost) < 1e-6
        res, state = update(state, f, rays(cache, obs), k * period, 1.75)
        assert res.status[1] != Status.FUSED and np.linalg.norm(res.points_m[1] - BLOBS[1]) < 0.01, (k, res)
    assert res.status[2] == Status.FUSED


@pytest.mark.parametrize("explained_m", [0.05, 0.0], ids=["default", "test off"])
def test_a_hidden_hand_is_not_followed_along_a_ray_through_the_other_hand(explained_m):
    """The left hand hidden from every camera; camera 0's left-hand tracker sits on the right
    hand, whose ray passes 0.12 m from the left hand's prediction, inside the one-view gate. That
    ray is the right hand's, no evidence for the left: the hand is predicted, then held, where
    it was. Followed, the hand slid onto the ray (CMU 131_01 on the arc, frames 193-200: 124 →
    425 mm off in eight frames, its worst unseen p95 419 mm, 165 mm without it)."""
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    config = TrackConfig(explained_m=explained_m)
    c0 = rig[0].centre
    ray = (BLOBS[2] - c0) / np.linalg.norm(BLOBS[2] - c0)
    side = np.cross(ray, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    pts = BLOBS.copy()
    pts[1] = BLOBS[2] + 0.3 * ray + 0.12 * side                    # behind the right hand, 0.12 m off its ray
    state = TrackState.initial()
    for k in range(5):
        f, r = fused_of(cache, pts)
        res, state = update(state, f, r, k * period, 1.75, config)
    obs = observe(rig, pts, hidden=[(c, 1) for c in range(4)])
    px, rel = obs.px.copy(), obs.reliability.copy()
    px[0, 1] = rig[0].project(pts[2][None])[0]
    rel[0, 1] = 300.0
    obs = Observations(px, rel)
    for k in range(5, 20):
        f = fuse(cache, obs, None, FusionConfig(method="lsq"))[0]
        res, state = update(state, f, rays(cache, obs), k * period, 1.75, config)
    off = np.linalg.norm(res.points_m[1] - pts[1])
    if explained_m:
        assert res.status[1] == Status.HELD and off < 1e-6, (res.names, off)
    else:                                                             # what happened before the test
        assert off > 0.1, off


def test_a_lost_hand_seen_again_by_two_views_is_taken_back_at_once():
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    state = _left_hand_lost(cache, period)
    back = BLOBS.copy()
    back[1] += [0.1, 0.2, 0.15]                                       # it moved while hidden
    f, r = fused_of(cache, back, hidden=[(2, 1), (3, 1)])
    res, state = update(state, f, r, 20 * period, 1.75)
    assert res.status[1] == Status.FUSED and np.linalg.norm(res.points_m[1] - back[1]) < 1e-6


def _face_views(rig, on_face=(0, 3)):
    """Every blob seen where it is, but the cameras in `on_face` report their left hand on the
    head (CMU 14_14's case: their hand trackers sat on the face), with a large R."""
    obs = observe(rig, BLOBS)
    px, rel = obs.px.copy(), obs.reliability.copy()
    for c in on_face:
        px[c, 1] = px[c, 0]
        rel[c, 1] = 900.0
    return Observations(px, rel)


@pytest.mark.parametrize("clearance", [0.045, 0.0], ids=["default", "test off"])
def test_a_hand_fused_on_the_head_is_placed_from_the_views_that_see_it_elsewhere(clearance):
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    config = TrackConfig(head_clearance=clearance)
    state = still(cache, 5, period)
    obs = _face_views(rig)
    f = fuse(cache, obs, None, FusionConfig(method="lsq"))[0]
    assert np.linalg.norm(f.points_m[1] - BLOBS[0]) < 0.01          # fusion takes the face pair
    for k in range(5, 40):                                          # for over a second
        res, state = update(state, f, rays(cache, obs), k * period, 1.75, config)
    if clearance:
        assert res.status[1] == Status.FUSED and np.linalg.norm(res.points_m[1] - BLOBS[1]) < 1e-6
    else:
        assert np.linalg.norm(res.points_m[1] - BLOBS[0]) < 0.01


def test_a_hand_on_the_head_that_no_other_view_places_is_refused_not_believed():
    rig = arc_rig(4)
    cache, period = RigCache.of(rig), PERIOD_NS
    state = still(cache, 5, period)
    obs = _face_views(rig, on_face=(0, 1, 2, 3))
    f = fuse(cache, obs, None, FusionConfig(method="lsq"))[0]
    for k in range(5, 40):
        res, state = update(state, f, rays(cache, obs), k * period, 1.75)
        assert np.linalg.norm(res.points_m[1] - BLOBS[0]) > 0.3       # never put on the head
    assert res.status[1] == Status.HELD


# -- heading ---------------------------------------------------------------------------------------


def rotated(points, heading):
    c, s = math.cos(heading), math.sin(heading)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points @ R.T


def test_the_facing_is_followed_through_a_full_turn():
    cfg = HeadingConfig()
    state = HeadingState()
    good = np.ones(6, dtype=bool)
    period = 33_333_333
    errors = []
    for k in range(int(12 / (period / 1e9))):                # 12 s, one turn
        truth = 2 * math.pi * k * period / 1e9 / 12.0
        h, state = estimate(rotated(BLOBS, truth), good, state, k * period, cfg)
        errors.append(abs((h - truth + math.pi) % (2 * math.pi) - math.pi))
    assert max(errors[30:]) < math.radians(5)


def test_a_kick_does_not_turn_the_body_and_a_frame_without_pairs_keeps_the_heading():
    cfg = HeadingConfig()
    state = HeadingState()
    good = np.ones(6, dtype=bool)
    h, state = estimate(BLOBS, good, state, 0, cfg)
    kick = BLOBS.copy()
    kick[4] = [0.15, 0.6, 0.9]                                 # the right foot high and forward
    for k in range(1, 10):
        h, state = estimate(kick, good, state, k * 33_333_333, cfg)
    assert abs(h) < math.radians(15)
    assert measure(BLOBS, np.zeros(6, dtype=bool))[1] == 0.0
    assert estimate(BLOBS, np.zeros(6, dtype=bool), state, 11 * 33_333_333, cfg)[0] == h


def test_feet_in_a_stance_front_to_back_do_not_turn_the_body_and_feet_side_by_side_do():
    """A front stance puts the feet 0.8 m apart along the facing (a hip width across): their
    vector is 80° off the body's right, and counted fully it pulled the heading most of the way
    there. Beyond `stance_m` they count less, then not at all; a hip width apart they count."""
    cfg = HeadingConfig(torso_weight=0.0)
    good = np.ones(6, dtype=bool)
    stance = BLOBS.copy()
    stance[3], stance[4] = [-0.07, -0.45, 0.05], [0.07, 0.45, 0.05]        # left foot back, right forward
    stance[1], stance[2] = [-0.30, 0.10, 1.1], [0.30, 0.10, 1.1]           # hands across, as the body faces
    for config, most_deg in ((cfg, 1.0), (HeadingConfig(torso_weight=0.0, stance_m=None), 20.0)):
        h, state = estimate(BLOBS, good, HeadingState(), 0, config)
        for k in range(1, 60):
            h, state = estimate(stance, good, state, k * 33_333_333, config)
        if config.stance_m is None:
            assert math.degrees(abs(h)) > most_deg          # the old rule: dragged towards the feet
        else:
            assert math.degrees(abs(h)) < most_deg
    angle, weight = measure(BLOBS, good, cfg)
    assert weight > 1.0 and abs(angle) < math.radians(15)
    half = stance.copy()
    half[3], half[4] = [-0.07, -0.35, 0.05], [0.07, 0.35, 0.05]           # 0.71 m apart: part weight
    assert 0.3 < measure(half, good, HeadingConfig(hands_weight=0.0))[1] < 0.7
    with pytest.raises(ValueError, match="stance_m"):
        HeadingConfig(stance_m=(0.9, 0.5))


def test_view_deg_follows_the_facing():
    rig = arc_rig(4)
    centre = rig[0].centre
    from hal.calibration import view_deg as rig_view_deg

    assert view_deg(centre, np.zeros(3), 0.0) == pytest.approx(rig_view_deg(rig[0]))
    assert view_deg(centre, np.zeros(3), math.pi) == pytest.approx(rig_view_deg(rig[0]) - 180.0 if rig_view_deg(rig[0]) > 0
                                                                   else rig_view_deg(rig[0]) + 180.0)


def test_a_thrown_out_view_through_the_partners_prediction_makes_the_frame_suspect():
    """CMU 14_14 on the arc, 4.7 s: two of four views had the feet crossed, a straight and a
    crossed view met by chance, so fusion put the left foot there from those two and threw the
    other two out, and the right foot's point was pulled between the feet by the crossed views.
    A thrown-out ray then passes far from the partner's (wrong) point but through where the
    partner was predicted: the frame is suspect, and the identity search gets to decide it."""
    from host.fusion import Fused3D
    from host.identity import ray_distance, suspect

    rig = arc_rig(4)
    cache = RigCache.of(rig)
    config = IdentityConfig()
    r = rays(cache, observe(rig, BLOBS, cross_feet=(2, 3)))
    left, right = BLOBS[3], BLOBS[4]
    points = BLOBS.copy()
    points[3] = left + [0.03, 0.0, 0.0]                 # from one straight and one crossed view
    points[4] = right + 0.08 * (left - right) / np.linalg.norm(left - right)   # pulled 8 cm off: under suspect_m
    used = np.ones((6, 4), dtype=bool)
    used[3, [0, 2]] = False
    n_rays = used.sum(axis=1)
    fused = Fused3D("lsq", points, np.ones(6, dtype=bool), used, np.zeros(6), n_rays, np.full(6, 4))
    near = config.inlier_sigmas * config.sigma_ray_m
    thrown = r.o[:, 2], r.d[:, 3, 2]                    # camera 2's "left foot": the right foot's ray
    assert ray_distance(*thrown, points[4]) > near      # not near the partner's point...
    assert ray_distance(*thrown, right) < 1e-6          # ...but through its prediction
    assert suspect(fused, BLOBS.copy(), config, r)
    clean = Fused3D("lsq", BLOBS.copy(), np.ones(6, dtype=bool), np.ones((6, 4), dtype=bool), np.zeros(6),
                    np.full(6, 4), np.full(6, 4))
    assert not suspect(clean, BLOBS.copy(), config, rays(cache, observe(rig, BLOBS)))



def test_two_thrown_out_views_that_meet_make_the_frame_suspect_a_ghost_of_a_crossed_view():
    """The live roundhouse kick on the arc: camera 2 had the hands crossed and camera 1's
    left-hand tracker was on a shin. Camera 2's crossed 'left hand' (the right hand's pixels)
    met camera 3's left hand on one epipolar plane, so fusion put the left hand there, a ghost
    on the far side of the body, and threw out camera 0's left hand, which came back later, and
    camera 2's 'right hand'. Neither thrown ray passes near the partner: the frame passed as
    clean for 1.1 s while the ghost drifted 0.6 m from the hand. The two thrown rays meet where
    the left hand is: that makes it suspect, and the search puts camera 2 right."""
    from host.fusion import Fused3D
    from host.identity import ray_distance, suspect

    rig = arc_rig(4)
    cache = RigCache.of(rig)
    config = IdentityConfig()
    obs = observe(rig, BLOBS, crossed=(2,), hidden=((1, 1),))
    r = rays(cache, obs)
    left = BLOBS[1]
    points = BLOBS.copy()
    d3 = r.d[:, 1, 3]
    points[1] = left + 0.25 * d3                        # on camera 3's left-hand ray, 25 cm farther
    near = config.inlier_sigmas * config.sigma_ray_m
    used = np.ones((6, 4), dtype=bool)
    used[1] = [False, False, True, True]                # the ghost's pair
    used[2, 2] = False                                  # camera 2's "right hand": the left hand's ray
    fused = Fused3D("lsq", points, np.ones(6, dtype=bool), used, np.zeros(6), used.sum(axis=1), np.full(6, 4))
    fused.n_candidates[1] = 3                           # camera 1 did not see it
    predicted = points.copy()                           # the ghost drifted there: no jump
    for c, b, other in ((0, 1, 2), (2, 2, 1)):          # neither thrown ray is near the partner
        assert ray_distance(r.o[:, c], r.d[:, b, c], points[other]) > near
        assert ray_distance(r.o[:, c], r.d[:, b, c], predicted[other]) > near
    assert suspect(fused, predicted, config, r)
    only_one = Fused3D("lsq", points, fused.valid, used | (np.arange(4) == 0)[None, :], fused.residual_m,
                       fused.n_rays, fused.n_candidates)      # camera 0's left hand used after all
    assert not suspect(only_one, predicted, config, r)
    # Caught while the ghost is still near the hand (the prediction follows it), the search
    # finds camera 2 crossed.
    early = BLOBS.copy()
    early[1] = left + 0.1 * d3
    _, relabel = resolve(cache, obs, early, config, r)
    assert relabel.crossed[:, 0].tolist() == [False, False, True, False]

def _torso_moments(rig, point, heading_rad, across=0.09, through=0.055, up=0.12):
    """Each camera's second moments (sxx, sxy, syy) of a torso whose 3-D covariance is wide across
    the body facing `heading_rad`: the covariance carried through the camera's own (distorted)
    projection, differentiated numerically."""
    from host.bench.pipeline import projected_moments

    c, s = math.cos(heading_rad), math.sin(heading_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = rot @ np.diag([across ** 2, through ** 2, up ** 2]) @ rot.T
    return np.array([projected_moments(cam, point, cov) for cam in rig])


@pytest.mark.parametrize("heading_deg", [0.0, 20.0, 45.0, 70.0, 120.0])
def test_the_torso_axis_from_its_moments_in_every_view_is_the_bodys_left_right_line(heading_deg):
    from host.heading import torso_axis

    point = np.array([0.0, 0.0, 1.25])
    for rig in (arc_rig(4), ring_rig(4)):
        cache = RigCache.of(rig)
        args = cache.R, cache.o.T, 1.0 / cache.invf2[:, 0, :]
        angle, sigma = torso_axis(point, _torso_moments(rig, point, math.radians(heading_deg)), *args)
        # The pinhole Jacobian leaves out the lens (k1 = -0.08 on these rigs): a few hundredths of a degree.
        err = (math.degrees(angle) - heading_deg + 90.0) % 180.0 - 90.0
        assert abs(err) < 0.1 and sigma < math.radians(1.0), (rig, heading_deg, err, sigma)
        assert torso_axis(point, _torso_moments(rig, point, 0.3)[:2], *(a[:2] for a in args))[1] == math.inf


def test_the_torso_axis_says_how_sure_it_is_four_cameras_90_degrees_apart_barely_see_an_oblique_body():
    """Four cameras 90° apart have image rows along two horizontal directions only, so a body at
    45° to them shows its width only through their slight downward tilt; an arc's four cameras
    see it from four directions. With 5 % noise on every moment the arc's error stays ~2-6°
    and says so, the ring's says it is ~20° (it then barely moves the heading)."""
    from host.heading import torso_axis

    point = np.array([0.0, 0.0, 1.25])
    rng = np.random.default_rng(7)
    sig = {}
    for name, rig in (("arc", arc_rig(4)), ("ring", ring_rig(4))):
        cache = RigCache.of(rig)
        m = _torso_moments(rig, point, math.radians(45.0))
        sig[name] = np.median([torso_axis(point, m * (1 + rng.normal(0, 0.05, m.shape)), cache.R, cache.o.T,
                                          1.0 / cache.invf2[:, 0, :])[1] for _ in range(20)])
    assert math.degrees(sig["arc"]) < 8.0 < math.degrees(sig["ring"]), {k: math.degrees(v) for k, v in sig.items()}


def test_the_torso_axis_sets_a_heading_the_feet_cannot_and_takes_its_sign_from_the_heading():
    """A karate stance: the feet front to back, so their left-right vector points 90° off; the
    torso's axis, with the sign nearer the current heading, pulls the heading to within 20° of
    the body's (its weight 4 against the feet's 1: 14° off; leaving out the feet where they run
    across the torso's line measured worse on the suite's `walk` and ring rows), and does so
    with a 15° standard error too (the fit's σ is pessimistic where arms stretch the shirt's
    blob: at the old 10° σ₀ and weight 2 that axis counted 0.9 and the heading stayed 48° off)."""
    truth = math.radians(30.0)
    fwd = np.array([-math.sin(truth), math.cos(truth), 0.0])
    blobs = BLOBS.copy()
    blobs[3] = [0.0, 0.0, 0.05] - 0.3 * fwd                 # left foot back, right foot forward
    blobs[4] = [0.0, 0.0, 0.05] + 0.3 * fwd
    blobs[1:3] = np.nan
    good = np.array([True, False, False, True, True, True])
    config = HeadingConfig()
    state = HeadingState(math.radians(10.0), 0)
    feet_only = state
    with_torso = wide = old = state
    axis = (truth + math.pi) % math.pi                        # a line: either sign
    previous = HeadingConfig(torso_weight=2.0, torso_sigma_rad=math.radians(10.0))
    for k in range(1, 61):
        t = k * PERIOD_NS
        h_feet, feet_only = estimate(blobs, good, feet_only, t, config)
        h_torso, with_torso = estimate(blobs, good, with_torso, t, config, (axis, math.radians(3.0)))
        h_wide, wide = estimate(blobs, good, wide, t, config, (axis, math.radians(15.0)))
        h_old, old = estimate(blobs, good, old, t, previous, (axis, math.radians(15.0)))
    assert abs(math.degrees(h_torso - truth)) < 20.0 and abs(math.degrees(h_feet - truth)) > 85.0, \
        (math.degrees(h_feet), math.degrees(h_torso))
    assert abs(math.degrees(h_wide - truth)) < 20.0 and abs(math.degrees(h_old - truth)) > 40.0, \
        (math.degrees(h_wide), math.degrees(h_old))
    # The other sign of the same line is never taken while the heading is within 90° of it.
    flipped = HeadingState(truth + math.radians(80.0), 0)
    h, _ = estimate(blobs, good, flipped, PERIOD_NS, HeadingConfig(torso_weight=100.0), (axis, math.radians(3.0)))
    assert abs(math.degrees(h - truth)) < 80.0


def test_a_reversed_heading_comes_back_when_the_feet_stand_across_the_torso_line():
    """A heading that starts reversed (labels crossed at start-up, say): the torso's line takes
    its sign from the frame's own feet where they run along it, so the heading comes back within
    1 s. Signed from the heading alone (torso_sign_rad = 0) the torso outvotes the feet and the
    heading stays reversed for good (6 of the suite's 10 arc rows did)."""
    truth = math.radians(30.0)
    right = np.array([math.cos(truth), math.sin(truth), 0.0])
    blobs = BLOBS.copy()
    blobs[3] = [0.0, 0.0, 0.05] - 0.12 * right               # feet side by side, 0.24 m apart
    blobs[4] = [0.0, 0.0, 0.05] + 0.12 * right
    blobs[1:3] = np.nan
    good = np.array([True, False, False, True, True, True])
    axis = (truth, math.radians(3.0))
    for sign_rad, back in ((HeadingConfig().torso_sign_rad, True), (0.0, False)):
        config = HeadingConfig(torso_sign_rad=sign_rad)
        state = HeadingState(truth + math.pi, 0)
        for k in range(1, 31):                                 # 1 s
            h, state = estimate(blobs, good, state, k * PERIOD_NS, config, axis)
        err = abs(math.degrees((h - truth + math.pi) % (2 * math.pi) - math.pi))
        assert (err < 10.0) if back else (err > 170.0), (sign_rad, err)
    with pytest.raises(ValueError, match="torso_sign_rad"):
        HeadingConfig(torso_sign_rad=2.0)


def test_the_pipeline_measures_the_torso_axis_every_third_pose_and_holds_it_between(monkeypatch):
    """The edges' moments reach the heading through the pipeline (the synthetic groups carry the
    torso's projected 3-D spread): measured on poses 0, 3, 6, 9, the same value used between."""
    import host.heading as heading_mod
    from host.bench.pipeline import synthetic_groups
    from host.loop import Pipeline, PipelineConfig

    rig, groups = synthetic_groups(4, 12, 0.0, 1)
    calls, seen = [], []
    real_axis, real_estimate = heading_mod.torso_axis_of, heading_mod.estimate

    def axis(*args):
        calls.append(len(calls))
        return real_axis(*args)

    def estimate(*args):
        seen.append(args[5] if len(args) > 5 else None)
        return real_estimate(*args)

    monkeypatch.setattr(heading_mod, "torso_axis_of", axis)
    monkeypatch.setattr(heading_mod, "estimate", estimate)
    pipeline = Pipeline(rig, PipelineConfig(compare=False))
    for g in groups:
        pipeline.process(g, lambda: g.t_ref_ns)
    assert len(calls) == 4                                # poses 0, 3, 6, 9
    assert seen[1] == seen[0] and seen[2] == seen[0] and seen[4] == seen[3] and seen[3] != seen[0]
    angle, sigma = seen[0]
    # `exercise` faces +y at the start: the torso's left-right line is world x.
    assert min(angle, math.pi - angle) < math.radians(5.0) and sigma < math.radians(5.0), (math.degrees(angle), sigma)


def test_a_relabel_says_which_packet_blob_carries_each_label():
    """`Relabel.source`, what the host's shape fits read a camera's moments by: a crossed pair
    swaps, a lone blob moved over leaves its old label with none, an untouched one is its own."""
    from host.identity import Relabel

    crossed = np.zeros((3, 2), dtype=bool)
    moved = np.zeros((3, 2), dtype=np.int8)
    crossed[0, 1] = True          # camera 0: feet crossed
    moved[1, 1] = 1               # camera 1: its lone left-foot blob is the right foot
    moved[2, 0] = -1              # camera 2: its lone right-hand blob is the left hand
    r = Relabel(crossed, moved, np.full(2, np.inf))
    assert [r.source(0, b) for b in range(6)] == [0, 1, 2, 4, 3, 5]
    assert [r.source(1, b) for b in range(6)] == [0, 1, 2, None, 3, 5]
    assert [r.source(2, b) for b in range(6)] == [0, 2, None, 3, 4, 5]


def _two_view_hand(pair, config, seed=3):
    """The left hand moving at 0.8 m/s on the 4-camera ring, seen only by cameras `pair` with
    2-D noise of 1.5 px; 2 s tracked from the start. Per frame, its error (m)."""
    rig = ring_rig(4)
    cache = RigCache.of(rig)
    rng = np.random.default_rng(seed)
    v = np.array([0.5, 0.4, 0.45])
    hidden = [(c, 1) for c in range(4) if c not in pair]
    state, errors = TrackState.initial(), []
    for k in range(60):
        pts = BLOBS.copy()
        pts[1] += v * np.sin(k / 12.0) * 0.5            # to and fro: the prediction is not exact
        obs = observe(rig, pts, hidden=hidden if k >= 10 else ())
        obs = Observations(obs.px + rng.normal(0.0, 1.5, obs.px.shape), obs.reliability)
        f = fuse(cache, obs, None, FusionConfig(method="lsq"))[0]
        res, state = update(state, f, rays(cache, obs), k * PERIOD_NS, 1.75, config)
        if k >= 10:
            assert res.status[1] == Status.FUSED
            errors.append(np.linalg.norm(res.points_m[1] - pts[1]))
    return np.array(errors)


def test_two_views_facing_each_other_fix_a_point_along_their_rays_from_the_prediction():
    """Cameras 1 and 3 of the ring face each other across the subject: their rays to the hand
    are nearly opposite, and 1.5 px on each moves their crossing along them by centimetres. Along
    the rays' bisector the point is weighed with the prediction (`track3d.along_bisector`);
    across them, and for two cameras a quarter turn apart, fusion's point is kept."""
    opposite = _two_view_hand((1, 3), TrackConfig())
    raw = _two_view_hand((1, 3), TrackConfig(ray_sigma_m=0.0))
    rms = [float(np.sqrt(np.mean(e ** 2))) for e in (raw, opposite)]
    print(f"\nopposite cameras: hand error RMS/max {rms[0] * 1e3:.1f}/{raw.max() * 1e3:.1f} mm "
          f"-> {rms[1] * 1e3:.1f}/{opposite.max() * 1e3:.1f}")
    # Seeds 1-8 of this noise: RMS 0.52-0.82 of fusion's own, the worst frame 0.39-0.87.
    assert rms[1] < 0.75 * rms[0] and opposite.max() < 0.6 * raw.max()
    square = _two_view_hand((0, 1), TrackConfig())
    assert np.array_equal(square, _two_view_hand((0, 1), TrackConfig(ray_sigma_m=0.0)))


def test_along_the_bisector_only_the_weak_component_moves():
    from host.track3d import along_bisector

    d1 = np.array([1.0, 0.0, 0.0])
    d2 = np.array([-math.cos(math.radians(16)), math.sin(math.radians(16)), 0.0])     # 164° apart
    x, p = [0.0, 0.0, 1.0], [0.1, 0.3, 1.2]
    got = np.array(along_bisector(x, p, d1, d2, 0.01, 0.03))
    u = (d1 - d2) / np.linalg.norm(d1 - d2)
    var_u = 0.01 ** 2 / (1 - math.cos(math.radians(16)))
    k = var_u / (var_u + 0.03 ** 2)
    assert got - x == pytest.approx(k * ((np.array(p) - x) @ u) * u, abs=1e-12)
    assert along_bisector(x, p, d1, np.array([0.0, 1.0, 0.0]), 0.01, 0.03) == x      # a quarter turn: kept

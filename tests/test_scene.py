# SPDX-License-Identifier: MIT
"""host.space.scene: the soccer ball's physics and the kick reaction (paper 5.3), pure functions of time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.space.scene import SceneConfig, SceneState, feet_of, in_front_of, reset_ball, step

CFG = SceneConfig()
R = CFG.ball_radius_m
CONTACT = CFG.ball_radius_m + CFG.foot_radius_m
NO_FOOT = np.full(3, np.nan)


def run(state: SceneState, times: np.ndarray, feet: np.ndarray | None = None, config: SceneConfig = CFG):
    """Step through `times` (feet: T×2×3 or None); returns the states after each step and all events."""
    states, events = [], []
    for k, t in enumerate(times):
        state, ev = step(state, None if feet is None else feet[k], float(t), config)
        states.append(state)
        events.extend(ev)
    return states, events


def right_foot_path(start_m, velocity_mps, times):
    """T×2×3: the left foot absent, the right foot moving at constant velocity from `start_m`."""
    right = np.asarray(start_m) + np.outer(times - times[0], velocity_mps)
    return np.stack([np.tile(NO_FOOT, (len(times), 1)), right], axis=1)


# -- the ball alone -------------------------------------------------------------------------------

def test_a_dropped_ball_bounces_with_the_configured_restitution_and_comes_to_rest():
    state = SceneState(ball_m=(0.0, 0.0, 1.0))
    states, events = run(state, np.arange(0, 8, 1 / 240))
    z = np.array([s.ball_m[2] for s in states])
    apex = [z[i] - R for i in range(1, len(z) - 1) if z[i] >= z[i - 1] and z[i] > z[i + 1]]
    assert len(apex) >= 4
    # Height above the floor at each apex falls by e² per bounce (the first drop is from 1 m − r).
    ratios = np.array(apex[:4]) / np.array([1.0 - R] + apex[:3])
    np.testing.assert_allclose(ratios, CFG.floor_restitution ** 2, rtol=0.01)
    assert [e.kind for e in events].count("bounce") >= 4
    final = states[-1]
    assert final.ball_m[2] == R and final.velocity_mps == (0.0, 0.0, 0.0)
    assert all(s.ball_m[2] >= R - 1e-12 for s in states)


def test_a_rolling_ball_slows_by_rolling_friction_and_stops():
    v0 = 2.0
    state = SceneState(ball_m=(0.0, -2.5, R), velocity_mps=(0.0, v0, 0.0))
    times = np.arange(0, 6, 1 / 30)
    states, _ = run(state, times)
    decel = CFG.rolling_friction * CFG.gravity_mps2
    k = int(np.argmin(np.abs(times - 1.0)))
    assert states[k].velocity_mps[1] == pytest.approx(v0 - decel * times[k], rel=1e-6)
    final = states[-1]
    assert final.velocity_mps == (0.0, 0.0, 0.0)
    assert final.ball_m[1] - (-2.5) == pytest.approx(v0 * v0 / (2 * decel), rel=1e-6)
    # It rolls: the spin is v / r about ẑ × v, and the pattern's orientation has turned.
    moving = states[10]
    np.testing.assert_allclose(moving.spin_radps, (-moving.velocity_mps[1] / R, 0.0, 0.0), atol=1e-9)
    assert not np.allclose(final.orientation_matrix, np.eye(3))
    np.testing.assert_allclose(final.orientation_matrix @ final.orientation_matrix.T, np.eye(3), atol=1e-9)


def test_the_ball_stays_inside_the_pitch_walls_and_bounces_off_them():
    rng = np.random.default_rng(3)
    hx, hy = CFG.half_extent_m
    for _ in range(20):
        v = rng.uniform(-12, 12, 3)
        v[2] = abs(v[2])
        state = SceneState(ball_m=(float(rng.uniform(-hx, hx)), float(rng.uniform(-hy, hy)), 0.5),
                           velocity_mps=tuple(v))
        states, events = run(state, np.arange(0, 6, 1 / 30))
        xy = np.array([s.ball_m[:2] for s in states])
        assert (np.abs(xy[:, 0]) <= hx + 1e-12).all() and (np.abs(xy[:, 1]) <= hy + 1e-12).all()
    # Straight at the +x wall: it comes back at wall_restitution × the speed.
    state = SceneState(ball_m=(hx - 0.5, 0.0, R), velocity_mps=(3.0, 0.0, 0.0))
    states, events = run(state, np.arange(0, 0.4, 1 / 100), config=SceneConfig(rolling_friction=0.0))
    walls = [e for e in events if e.kind == "wall"]
    assert len(walls) == 1 and walls[0].speed_mps == pytest.approx(3.0)
    assert states[-1].velocity_mps[0] == pytest.approx(-3.0 * CFG.wall_restitution)


# -- kicks ----------------------------------------------------------------------------------------

def test_a_foot_at_3_mps_kicks_the_ball_along_its_motion():
    state = SceneState.initial(CFG, at_m=(0.0, 0.0))
    times = np.arange(0, 0.5, 1 / 30)
    feet = right_foot_path((0.0, -1.0, R), (0.0, 3.0, 0.0), times)
    states, events = run(state, times, feet)
    kicks = [e for e in events if e.kind == "kick"]
    assert len(kicks) == 1 and kicks[0].foot == 1
    after = next(s for s in states if s.kicks == 1)
    assert after.kicks == 1
    # The ball at rest hit head-on by an (infinitely heavy) foot at u leaves at (1 + e)·u.
    expected = (1 + CFG.kick_restitution) * 3.0
    assert after.last_kick_speed_mps == pytest.approx(expected, rel=0.03)
    v = np.array(after.velocity_mps)
    assert np.degrees(np.arccos(v[1] / np.linalg.norm(v))) < 2.0     # along +y, the foot's motion
    assert states[-1].kicks == 1


def test_a_slow_foot_or_a_still_foot_is_no_kick_but_the_ball_bounces_off_it():
    # A ball rolling into a still foot comes back, and nothing is counted.
    state = SceneState(ball_m=(0.0, 0.5, R), velocity_mps=(0.0, -2.0, 0.0))
    times = np.arange(0, 0.5, 1 / 30)
    feet = right_foot_path((0.0, 0.0, R), (0.0, 0.0, 0.0), times)
    states, events = run(state, times, feet)
    assert states[-1].kicks == 0 and not [e for e in events if e.kind == "kick"]
    assert states[-1].velocity_mps[1] > 0.5
    assert all(math.dist(s.ball_m, (0.0, 0.0, R)) >= CONTACT - 1e-6 for s in states)


def test_one_touch_counts_once_however_long_it_lasts_and_the_next_touch_counts_again():
    # A foot rising at 2 m/s under the ball lifts it (the ball rides on it, contact after
    # contact, for 0.4 s): one kick. It moves aside, the ball falls and settles; the foot comes
    # back along the floor: a second kick.
    state = SceneState(ball_m=(0.0, 0.0, 0.5))
    times = np.arange(0, 6.0, 1 / 30)
    keys_t = [0.0, 0.3, 0.7, 0.8, 1.5, 4.0, 4.8]
    x = np.interp(times, keys_t, [0.0, 0.0, 0.0, 0.8, 0.8, 0.8, -0.8])
    z = np.interp(times, keys_t, [0.03, 0.03, 0.9, 0.9, R, R, R])
    right = np.column_stack([x, np.zeros_like(times), z])
    feet = np.stack([np.tile(NO_FOOT, (len(times), 1)), right], axis=1)
    states, events = run(state, times, feet)
    riding = [k for k, s in enumerate(states) if math.dist(s.ball_m, right[k]) < CONTACT + CFG.touch_release_m]
    assert len(riding) >= 10                      # a long touch: a third of a second in contact
    kick_times = [e.t_s for e in events if e.kind == "kick"]
    assert len(kick_times) == 2
    assert kick_times[0] < 0.4 and 4.0 < kick_times[1] < 4.8
    assert states[-1].kicks == 2 and states[-1].last_kick_speed_mps == pytest.approx(3.0, rel=0.05)


def test_a_10_mps_foot_at_30_hz_does_not_tunnel_through_the_ball():
    # Off-centre by 10 cm the contact chord is 2·sqrt(0.17² − 0.1²) = 0.275 m, shorter than the
    # foot's 0.333 m between two poses, and the poses straddle it: checking only at the poses
    # would never see a contact.
    state = SceneState.initial(CFG, at_m=(0.1, 0.0))
    times = np.arange(0, 0.4, 1 / 30)
    start_y = -2.0 + 0.15      # poses 5 and 6 at y = −0.18 and +0.15: either side of the chord
    feet = right_foot_path((0.0, start_y, R), (0.0, 10.0, 0.0), times)
    inside = np.hypot(feet[:, 1, 0] - 0.1, feet[:, 1, 1]) < CONTACT
    assert not inside.any()
    states, events = run(state, times, feet)
    assert [e.kind for e in events].count("kick") == 1
    v = np.array(states[-1].velocity_mps)
    assert np.linalg.norm(v) > 10.0 and v[1] > 0 and v[0] > 0     # forward, and off to the side it was hit


def test_a_foot_appearing_after_a_gap_is_no_kick():
    state = SceneState.initial(CFG, at_m=(0.0, 0.0))
    far = np.array([NO_FOOT, (0.0, -2.0, R)])
    near = np.array([NO_FOOT, (0.0, -0.1, R)])
    state, _ = step(state, far, 0.0)
    state, events = step(state, near, CFG.max_gap_s + 0.1)       # 1.9 m in one (long) step
    assert state.kicks == 0 and not events
    assert math.dist(state.ball_m, (0.0, -0.1, R)) >= CONTACT - 1e-6   # pushed out, not passed through


def test_the_scene_is_deterministic_and_pure():
    times = np.arange(0, 2.0, 1 / 30)
    feet = right_foot_path((0.05, -1.0, R), (0.0, 4.0, 0.5), times)
    a, ea = run(SceneState.initial(CFG, at_m=(0.0, 0.0)), times, feet)
    b, eb = run(SceneState.initial(CFG, at_m=(0.0, 0.0)), times, feet)
    assert a == b and ea == eb
    assert a[-1].kicks == 1
    first = SceneState.initial(CFG)
    assert step(first, feet[0], 0.0) == step(first, feet[0], 0.0)


def test_time_going_backwards_or_standing_still_changes_nothing():
    state, _ = step(SceneState(ball_m=(0.0, 0.0, 1.0)), None, 1.0)
    assert step(state, None, 1.0) == (state, ())
    assert step(state, None, 0.5) == (state, ())


# -- helpers, reset, configuration ----------------------------------------------------------------

def test_feet_of_picks_the_foot_centres_from_the_joints():
    from host.body import JOINT_NAMES

    joints = np.arange(len(JOINT_NAMES) * 3, dtype=float).reshape(-1, 3)
    np.testing.assert_array_equal(feet_of(joints), joints[[JOINT_NAMES.index("left_foot"),
                                                            JOINT_NAMES.index("right_foot")]])


def test_reset_puts_the_ball_at_rest_in_front_of_the_subject_and_keeps_the_count():
    moving = SceneState(ball_m=(1.0, 1.0, 0.8), velocity_mps=(3.0, 1.0, 2.0), kicks=4, t_s=2.0)
    at = in_front_of(np.array([1.0, -1.0, 1.3]), np.array([1.0, 0.0, 0.0]), CFG)   # facing +x
    side, ahead = CFG.spawn_m
    assert at == pytest.approx((1.0 + ahead, -1.0 - side))       # the subject's right is −y
    reset = reset_ball(moving, CFG, at)
    assert reset.ball_m == pytest.approx((at[0], at[1], R)) and reset.velocity_mps == (0.0, 0.0, 0.0)
    assert reset.kicks == 4 and reset.t_s == 2.0
    # Outside the pitch it is kept inside.
    hx, hy = CFG.half_extent_m
    assert reset_ball(moving, CFG, (10.0, -10.0)).ball_m[:2] == (hx, -hy)
    assert SceneState.initial(CFG).ball_m == (CFG.spawn_m[0], CFG.spawn_m[1], R)


@pytest.mark.parametrize("bad", [dict(floor_restitution=1.2), dict(ball_radius_m=0.0), dict(pitch_m=(0.1, 6.0)),
                                 dict(max_substep_s=0.2), dict(spawn_m=(9.0, 0.0)), dict(rolling_friction=-0.1),
                                 dict(pitch_m=(4.0,))])
def test_bad_configuration_is_refused(bad):
    with pytest.raises(ValueError):
        SceneConfig(**bad)


def test_bad_feet_are_refused():
    with pytest.raises(ValueError, match="2×3"):
        step(SceneState.initial(CFG), np.zeros((3, 3)), 0.0)

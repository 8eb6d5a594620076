# SPDX-License-Identifier: MIT
"""host.robot.retarget: profiles, retargeting numbers, limits, and the safety state machine (FakeClock)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from helpers import REPO
from hal.clock import FakeClock
from hal.errors import ConfigError
from host.body import BodyDims, Pose, forward_kinematics
from host.ik import solve
from host.robot.retarget import (
    DERIVED_NAMES,
    SOURCE_NAMES,
    Governor,
    Retargeter,
    SafetyState,
    body_angles,
    load_profile,
    profile_from_mapping,
)

PROFILES = sorted((REPO / "deploy" / "robots").glob("*.toml"))
OP3 = REPO / "deploy" / "robots" / "op3-xm430.toml"
RC17 = REPO / "deploy" / "robots" / "rc17-maestro.toml"
MS = 1_000_000


def _data(path=OP3) -> dict:
    return tomllib.loads(path.read_text())


def _angles(**named_deg) -> np.ndarray:
    a = np.zeros(len(SOURCE_NAMES))
    for k, v in named_deg.items():
        a[SOURCE_NAMES.index(k)] = math.radians(v)
    return a


def _small_profile(**safety):
    """Two servos: one following the right elbow, one fixed; simple numbers for the state machine."""
    return profile_from_mapping({
        "name": "test", "protocol": "dynamixel2", "baudrate": 1_000_000, "rate_hz": 50,
        "units": {"model": "x", "centre": 2048, "units_per_rad": 4096 / (2 * math.pi), "raw_min": 0, "raw_max": 4095},
        "safety": {"hold_after_ms": 250, "safe_pose_after_ms": 3000, "ramp_speed_dps": 30, "safe_speed_dps": 20,
                   "min_move_ms": 500, "park_hold_ms": 500, "max_step_ms": 100, "settle_deg": 1, **safety},
        "servos": [
            {"name": "elbow", "id": 1, "source": "right_elbow_flexion", "min_deg": -10, "max_deg": 120,
             "max_speed_dps": 90, "safe_deg": 10},
            {"name": "head", "id": 2, "source": "fixed", "min_deg": -30, "max_deg": 30, "max_speed_dps": 90,
             "safe_deg": 0},
        ]}, "test.toml")


# -- profiles -------------------------------------------------------------------------------------

def test_shipped_profiles_load():
    assert {p.name for p in PROFILES} >= {"op3-xm430.toml", "rc17-maestro.toml"}
    for path in PROFILES:
        p = load_profile(path)
        assert p.servos and len(set(p.ids)) == len(p.ids)
        # The safe pose is inside every servo's limits and encodes inside the raw range.
        units = p.to_units(p.safe_rad)
        assert ((units >= p.units.raw_min) & (units <= p.units.raw_max)).all()
    op3, rc = load_profile(OP3), load_profile(RC17)
    assert (op3.protocol, len(op3.servos), op3.baudrate, op3.readback) == ("dynamixel2", 20, 1_000_000, True)
    assert rc.protocol == "maestro" and 16 <= len(rc.servos) <= 18 and not rc.readback
    assert not op3.follow_legs and not rc.follow_legs


@pytest.mark.parametrize("edit, key, why", [
    (lambda d: d["servos"][3].update(max_deg=-200), "servos[3].max_deg", "must be > min_deg"),
    (lambda d: d["servos"][0].update(speed=3), "servos[0]", "unknown key 'speed'"),
    (lambda d: d["servos"][2].pop("max_speed_dps"), "servos[2].max_speed_dps", "missing"),
    (lambda d: d["servos"][1].update(source="left_arm.wiggle"), "servos[1].source", "unknown angle"),
    (lambda d: d["servos"][5].update(id=1), "servos[5].id", "already servos[0]"),
    (lambda d: d["servos"][4].update(sign=0.5), "servos[4].sign", "must be 1 or -1"),
    (lambda d: d["servos"][4].update(scale=1.5), "servos[4].scale", "(0, 1]"),
    (lambda d: d["servos"][6].update(safe_deg=80), "servos[6].safe_deg", "must lie in"),
    (lambda d: d["servos"][0].update(min_deg=-190, max_deg=100), "servos[0].min_deg", "outside the servo's"),
    (lambda d: d["servos"][0].update(max_speed_dps="fast"), "servos[0].max_speed_dps", "expected a number, got 'fast'"),
    (lambda d: d["servos"][0].update(max_speed_dps=float("nan")), "servos[0].max_speed_dps", "finite number"),
    (lambda d: d["safety"].update(safe_pose_after_ms=100), "safety.safe_pose_after_ms", "must be > hold_after_ms"),
    (lambda d: d["units"].update(units_per_rad=0), "units.units_per_rad", "must be > 0"),
    (lambda d: d.update(protocol="canbus"), "protocol", "must be one of"),
    (lambda d: d.update(colour="red"), "", "unknown key 'colour'"),
    (lambda d: d.update(source="x"), "", "unknown key 'source'"),
    (lambda d: d.update(mirror=True) or d["servos"][0].update(source="right_arm.lift"), "servos[0].source",
     "mirror = true needs derived"),
    (lambda d: d["filter"].update(min_cutoff=0), "filter.min_cutoff", "> 0"),
])
def test_an_invalid_profile_is_one_line_naming_the_key(edit, key, why):
    data = _data()
    edit(data)
    with pytest.raises(ConfigError) as info:
        profile_from_mapping(data, "deploy/robots/x.toml")
    text = str(info.value)
    assert text.startswith(f"robot profile deploy/robots/x.toml: {key}: " if key else
                           "robot profile deploy/robots/x.toml: "), text
    assert why in text and "\n" not in text


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="robot profile .*nope.toml: not found"):
        load_profile(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_profile(bad)


def test_channel_is_an_alias_of_id():
    rc = load_profile(RC17)
    assert rc.ids == tuple(range(17))


# -- angles and retargeting -----------------------------------------------------------------------

def _ik_angles(move) -> dict[str, float]:
    """Derived angles (degrees) of the IK's fit to the rest blobs with `move(blobs, fk)` applied."""
    dims = BodyDims.from_height(1.75)
    fk = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), dims)
    blobs = fk.blobs_m.copy()
    move(blobs, fk, dims)
    a = body_angles(solve(blobs, dims).pose)
    return {n: math.degrees(v) for n, v in zip(SOURCE_NAMES, a)}


def test_rest_pose_is_all_zero():
    a = body_angles(Pose.rest())
    assert np.allclose(a, 0.0, atol=1e-12)
    assert len(a) == len(SOURCE_NAMES) == 23 + len(DERIVED_NAMES)


def test_derived_angles_of_known_poses():
    reach = lambda d: 0.999 * (d.upper_arm_m + d.forearm_m + d.hand_m)  # noqa: E731
    fwd = _ik_angles(lambda b, fk, d: b.__setitem__(2, fk.joint("right_shoulder") + [0, reach(d), 0]))
    assert fwd["right_shoulder_flexion"] == pytest.approx(90, abs=4)
    assert abs(fwd["right_shoulder_abduction"]) < 3 and fwd["right_elbow_flexion"] < 8
    assert abs(fwd["left_shoulder_flexion"]) < 1e-6    # the other arm did not move
    side = _ik_angles(lambda b, fk, d: b.__setitem__(1, fk.joint("left_shoulder") + [-reach(d), 0, 0]))
    assert side["left_shoulder_abduction"] == pytest.approx(90, abs=4)   # side-symmetric: + outward
    # Pure pitch and roll from the raw chain: flexion is about x, abduction about the forward axis.
    limbs = np.zeros((4, 5))
    limbs[1] = (-math.pi / 2, math.radians(40), 0, 0, 0)   # right arm 40° forward
    limbs[0] = (0.0, math.radians(30), 0, 0, 0)            # left arm 30° out to the left (−x)
    a = dict(zip(SOURCE_NAMES, np.degrees(body_angles(Pose(np.zeros(3), np.zeros(3), limbs)))))
    assert a["right_shoulder_flexion"] == pytest.approx(40) and a["right_shoulder_abduction"] == pytest.approx(0)
    assert a["left_shoulder_abduction"] == pytest.approx(30) and a["left_shoulder_flexion"] == pytest.approx(0)
    # A knee lifted: hip flexion, knee flexion, and the ankle keeping the sole flat.
    knee = _ik_angles(lambda b, fk, d: b.__setitem__(3, b[3] + [0, 0.30, 0.25]))
    assert knee["left_hip_flexion"] > 30 and knee["left_knee_flexion"] > 30
    assert knee["left_ankle_flexion"] == pytest.approx(knee["left_knee_flexion"] - knee["left_hip_flexion"])
    # Torso: tilt_x −20° is a 20° forward lean; with a pan the same world tilt splits between the
    # body's forward and sideways leans, which still add up to 20° off vertical.
    for pan in (0.0, 1.0):
        t = np.array([0.0, math.radians(-20), pan])
        a = dict(zip(SOURCE_NAMES, np.radians(np.degrees(body_angles(Pose(np.zeros(3), t, np.zeros((4, 5))))))))
        if pan == 0.0:
            assert math.degrees(a["torso_flexion"]) == pytest.approx(20) and abs(a["torso_lateral"]) < 1e-12
        assert math.tan(a["torso_flexion"]) ** 2 + math.tan(a["torso_lateral"]) ** 2 == pytest.approx(
            math.tan(math.radians(20)) ** 2)


def test_retarget_numbers_op3():
    """Right arm 90° forward, left elbow 45°: expected Goal Position pulses (4096 per turn)."""
    p = load_profile(OP3)
    r = Retargeter(p)
    q = r.map(_angles(right_shoulder_flexion=90, left_elbow_flexion=45, left_shoulder_abduction=30))
    units = dict(zip(p.names, p.to_units(q)))
    assert units["r_sho_pitch"] == 2048 - 1024          # sign −1: −90° = −1024 pulses
    assert units["l_el"] == 2048 - 512                  # sign −1, 45° = 512 pulses
    assert units["l_sho_roll"] == round(2048 + 4096 * 30 / 360)
    assert units["r_sho_roll"] == 2048                  # 0° (map does not clamp: the governor does)
    # The legs hold the stance (follow_legs = false) whatever the operator's legs do.
    q2 = r.map(_angles(right_shoulder_flexion=90, left_knee_flexion=80, right_hip_flexion=60))
    legs = [k for k, s in enumerate(p.servos) if s.part == "leg"]
    assert np.array_equal(q2[legs], p.safe_rad[legs])


def test_retarget_offset_scale_zero_and_mirror():
    data = _data()
    data["servos"][0].update(offset_deg=10, scale=0.5, human_zero_deg=20)      # r_sho_pitch, sign −1
    p = profile_from_mapping(data)
    q = Retargeter(p).map(_angles(right_shoulder_flexion=80))
    assert math.degrees(q[0]) == pytest.approx(10 - 0.5 * (80 - 20))
    # Mirror: the robot copies the operator's mirror image: their left arm drives its right arm.
    data = _data()
    data["mirror"] = True
    m = Retargeter(profile_from_mapping(data))
    q = m.map(_angles(left_shoulder_flexion=90))
    names = m.profile.names
    assert math.degrees(q[names.index("r_sho_pitch")]) == pytest.approx(-90)   # the right servo moved
    assert q[names.index("l_sho_pitch")] == 0.0


# -- the governor ---------------------------------------------------------------------------------

class Driver:
    """A governor ticked at 50 Hz on a FakeClock."""

    def __init__(self, profile, start_deg=None, **_):
        self.p = profile
        self.g = Governor(profile)
        self.clock = FakeClock(1_000 * MS)
        self.g.arm(self.clock.now_ns(), None if start_deg is None else np.radians(start_deg))
        self.cmds = []

    def target(self, deg, age_ms=0):
        return self.g.set_target(np.radians(np.asarray(deg, dtype=float)), self.clock.now_ns() - age_ms * MS)

    def run(self, seconds, feed=None):
        """Tick for `seconds`; feed(): a target each tick (fresh). Returns the commands (degrees)."""
        out = []
        for _ in range(round(seconds * 50)):
            self.clock.advance(20 * MS)
            if feed is not None:
                self.target(feed())
            c = self.g.tick(self.clock.now_ns())
            self.cmds.append(c)
            out.append(np.degrees(c.q_rad) if c.q_rad is not None else None)
        return np.array(out)


def test_startup_ramps_slowly_from_the_read_back_position():
    d = Driver(_small_profile(), start_deg=[100.0, 20.0])     # the servos are here (read back)
    first = d.run(0.02)
    assert np.allclose(first[0], [100, 20])                     # no jump: the first command is where it is
    q = d.run(5.0, feed=lambda: [40.0, 0.0])
    steps = np.abs(np.diff(np.vstack([first, q]), axis=0))
    assert steps.max() <= 30 * 0.02 + 1e-9                      # never faster than ramp_speed (30 °/s)
    assert d.g.state is SafetyState.ENGAGED
    assert np.allclose(q[-1], [40, 0], atol=1e-6)               # the fixed servo went to its safe 0
    # Blend time = largest distance / ramp speed = 60° / 30 °/s = 2 s.
    ramping = [c.state for c in d.cmds].count(SafetyState.RAMPING)
    assert 95 <= ramping <= 102


def test_startup_without_read_back_starts_at_the_safe_pose():
    d = Driver(_small_profile())
    q = d.run(0.04)
    assert np.allclose(q, [10, 0])


def test_limits_velocity_limit_and_nan():
    d = Driver(_small_profile(), start_deg=[10.0, 0.0])
    d.run(1.0, feed=lambda: [10.0, 0.0])
    assert d.g.state is SafetyState.ENGAGED
    q = d.run(0.2, feed=lambda: [110.0, 0.0])                  # a 100° jump of the target
    assert np.allclose(np.diff(q[:, 0]), 90 * 0.02)              # max_speed 90 °/s, dt 20 ms
    q = d.run(3.0, feed=lambda: [500.0, 0.0])
    assert q[:, 0].max() == pytest.approx(120)                  # clamped to max_deg
    before = d.g.rejected
    assert not d.target([float("nan"), 0.0]) and not d.target([float("inf"), 0.0])
    assert d.g.rejected == before + 2
    assert np.degrees(d.g.target[0]) == pytest.approx(500)      # the last good target stands
    # An explicit dt, capped: a link starved for 2 s may move at most max_step_ms worth.
    d.target([0.0, 0.0])
    d.clock.advance(2_000 * MS)
    d.target([0.0, 0.0])
    c = d.g.tick(d.clock.now_ns())
    assert 120 - np.degrees(c.q_rad[0]) == pytest.approx(90 * 0.1)


def test_acceleration_limit_starts_and_stops_smoothly_without_overshoot():
    """robot.md §7.1.4's last shaping step: a 60° step of the target at 600 °/s² and 90 °/s: the
    speed grows by at most 12 °/s per 20 ms tick, peaks at the velocity limit, brakes in time and
    lands on the goal without passing it; a moving target is followed at the same bounds."""
    d = Driver(_small_profile(max_accel_dps2=600), start_deg=[10.0, 0.0])
    d.run(1.0, feed=lambda: [10.0, 0.0])
    assert d.g.state is SafetyState.ENGAGED
    q = np.concatenate([[10.0], d.run(2.0, feed=lambda: [70.0, 0.0])[:, 0]])
    v = np.diff(q) / 0.02                                   # °/s per tick
    assert np.abs(np.diff(v)).max() <= 600 * 0.02 + 1e-6    # the acceleration limit, both ways
    assert v.max() == pytest.approx(90)                     # the velocity limit still applies
    assert q.max() <= 70 + 1e-9 and q[-1] == pytest.approx(70)   # no overshoot, arrived
    # Time to go 60° at a = 600, v = 90: 90/600 s up, 90/600 s down, the rest at 90 °/s: ~0.82 s.
    arrived = int(np.argmax(np.isclose(q, 70))) * 0.02
    assert 0.8 <= arrived <= 0.92
    # A target sweeping back and forth within the limits (1 Hz, ±10°: 63 °/s, 395 °/s² at most):
    # followed closely, every step within the limits.
    t = [0.0]

    def sweep():
        t[0] += 0.02
        return [40.0 + 10.0 * math.sin(2 * math.pi * t[0]), 0.0]

    q = d.run(3.0, feed=sweep)[:, 0]
    v = np.diff(q) / 0.02
    assert np.abs(np.diff(v)).max() <= 600 * 0.02 + 1e-6 and np.abs(v).max() <= 90 + 1e-9
    want = np.array([40.0 + 10.0 * math.sin(2 * math.pi * 0.02 * k) for k in range(1, len(q) + 1)])
    assert np.abs(q[-50:] - want[-50:]).max() < 3.0         # lags a little, never runs away


def test_estop_freezes_at_once_whatever_the_speed():
    d = Driver(_small_profile(max_accel_dps2=600), start_deg=[10.0, 0.0])
    d.run(1.0, feed=lambda: [10.0, 0.0])
    d.run(0.3, feed=lambda: [110.0, 0.0])                   # moving fast now
    d.g.estop(d.clock.now_ns())
    q = d.run(0.2, feed=lambda: [110.0, 0.0])
    assert np.ptp(q[:, 0]) == 0.0                           # not one more degree


def test_watchdog_holds_then_moves_slowly_to_the_safe_pose():
    d = Driver(_small_profile(), start_deg=[60.0, 0.0])
    d.run(1.0, feed=lambda: [60.0, 0.0])
    assert d.g.state is SafetyState.ENGAGED
    q = d.run(3.5)                         # tracking lost: no more poses
    states = [c.state for c in d.cmds[-len(q):]]
    hold = [k for k, s in enumerate(states) if s is SafetyState.HOLD]
    safe = [k for k, s in enumerate(states) if s is SafetyState.SAFE_POSE]
    assert hold and safe and hold[-1] < safe[0]
    assert hold[0] * 20 <= 250 and safe[0] * 20 >= 2980        # 250 ms → HOLD, 3 s → SAFE_POSE
    assert np.allclose(q[hold], [60, 0])                       # held exactly
    q = np.vstack([q, d.run(4.0)])
    moving = np.abs(np.diff(q[safe[0]:, 0]))
    assert moving.max() <= 20 * 0.02 + 1e-9                    # safe_speed 20 °/s
    assert np.allclose(q[-1], [10, 0], atol=1e-6)              # arrived, and stays
    # Re-acquisition ramps back, it does not jump.
    q = d.run(1.0, feed=lambda: [60.0, 0.0])
    assert d.cmds[-50].state is SafetyState.RAMPING
    assert np.abs(np.diff(q[:, 0])).max() <= 30 * 0.02 + 1e-9


def test_stale_timestamps_count_as_lost():
    d = Driver(_small_profile(), start_deg=[10.0, 0.0])
    d.target([50.0, 0.0], age_ms=400)      # captured 400 ms ago: too old to follow
    d.run(0.5)
    assert d.g.state is SafetyState.HOLD and np.allclose(np.degrees(d.g.last), [10, 0])


def test_estop_holds_and_release_ramps():
    d = Driver(_small_profile(), start_deg=[30.0, 0.0])
    d.run(1.0, feed=lambda: [30.0, 0.0])
    d.run(0.3, feed=lambda: [90.0, 0.0])   # moving
    d.g.estop(d.clock.now_ns())
    frozen = np.degrees(d.g.last).copy()
    q = d.run(2.0, feed=lambda: [0.0, 20.0])
    assert all(c.state is SafetyState.ESTOP for c in d.cmds[-100:])
    assert np.allclose(q, frozen)          # holds position whatever the operator does
    d.g.shutdown(d.clock.now_ns(), torque_off=True)
    q = d.run(1.0)
    assert np.allclose(q, frozen) and not any(c.torque_off for c in d.cmds)   # frozen wins over parking
    d.g.release(d.clock.now_ns())
    q = d.run(3.0, feed=lambda: [0.0, 0.0])
    assert d.cmds[-150].state in (SafetyState.HOLD, SafetyState.RAMPING)
    assert np.abs(np.diff(q[:, 0])).max() <= 30 * 0.02 + 1e-9


def test_shutdown_parks_slowly_and_only_then_may_drop_torque():
    d = Driver(_small_profile(), start_deg=[100.0, 0.0])
    d.run(5.0, feed=lambda: [100.0, 25.0])
    assert d.g.state is SafetyState.ENGAGED
    d.g.shutdown(d.clock.now_ns(), torque_off=True)
    q = d.run(8.0)
    states = [c.state for c in d.cmds[-len(q):]]
    off = [k for k, c in enumerate(d.cmds[-len(q):]) if c.torque_off]
    assert states[0] is SafetyState.STOPPING and SafetyState.PARKING in states and states[-1] is SafetyState.PARKED
    assert np.allclose(q[:24], [100, 25])                      # stop streaming, hold (park_hold 0.5 s)
    assert np.abs(np.diff(q, axis=0)).max() <= 20 * 0.02 + 1e-9   # slow: safe_speed
    assert off and np.allclose(q[off[0]], [10, 0], atol=1.0)   # torque only once in the safe pose
    assert all(states[k] is SafetyState.PARKED for k in off)
    # Without torque_off the robot stays parked with torque on.
    d2 = Driver(_small_profile(), start_deg=[100.0, 0.0])
    d2.run(1.0, feed=lambda: [100.0, 0.0])
    d2.g.shutdown(d2.clock.now_ns())
    d2.run(8.0)
    assert d2.g.state is SafetyState.PARKED and not any(c.torque_off for c in d2.cmds)


def test_disarmed_sends_nothing():
    g = Governor(_small_profile())
    c = g.tick(0)
    assert c.state is SafetyState.DISARMED and c.q_rad is None and not c.torque_off


def test_derived_angles_rebuild_the_link_directions():
    """The decompositions are exact: Rx(flex)·Ry(∓abd) turns −z onto the upper arm, Ry(∓abd)·Rx(flex)
    onto the thigh, for random poses the IK produces (any branch: overhead, behind, crossed)."""
    from host.body import J_MIDS, J_ROOTS, LIMB_SIDE, rot_x, rot_y, torso_rotation

    rng = np.random.default_rng(3)
    dims = BodyDims.from_height(1.75)
    rest = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), dims).blobs_m
    for _ in range(300):
        blobs = rest + rng.normal(scale=0.35, size=rest.shape) * [[0.1], [1], [1], [1], [1], [0.1]]
        ik = solve(blobs, dims)
        a = dict(zip(SOURCE_NAMES, body_angles(ik.pose)))
        rb = torso_rotation(ik.pose.torso_rad)
        for i, (side, limb) in enumerate(zip(LIMB_SIDE, ("left", "right", "left", "right"))):
            d = rb.T @ (ik.joints_m[J_MIDS.start + i] - ik.joints_m[J_ROOTS.start + i])
            d /= np.linalg.norm(d)
            if i < 2:
                f, b = a[f"{limb}_shoulder_flexion"], a[f"{limb}_shoulder_abduction"]
                r = rot_x(f) @ rot_y(-side * b)
                assert -math.pi / 2 <= f < 1.5 * math.pi and abs(b) <= math.pi / 2 + 1e-12
            else:
                f, b = a[f"{limb}_hip_flexion"], a[f"{limb}_hip_abduction"]
                r = rot_y(-side * b) @ rot_x(f)
                assert -math.pi / 2 <= f <= 1.5 * math.pi and abs(b) <= math.pi / 2 + 1e-12
            assert np.allclose(r @ [0.0, 0.0, -1.0], d, atol=1e-9)


def test_mirror_negates_the_lateral_angles():
    data = _data()
    data["mirror"] = True
    data["servos"][19].update(source="torso_lateral", min_deg=-30, max_deg=30)   # head_tilt, for the test
    r = Retargeter(profile_from_mapping(data))
    q = r.map(_angles(torso_lateral=10))
    assert math.degrees(q[19]) == pytest.approx(-10)

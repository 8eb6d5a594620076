# SPDX-License-Identifier: MIT
"""Procedural motions: joint angles as deterministic functions of scene time t (seconds).

Each motion drives `hal.sim.performer.forward_kinematics` with joint angles only, so bone lengths
never change; the pelvis height then follows from ground contact (the lower foot touches the
floor), as it would for a real body. All but ``turn`` face the camera arc (+y).

* ``exercise`` (paper 5.2): both arms stretched alternately to the subject's left and right, 4 s
  per cycle. The leading arm points sideways; the trailing arm swings across the front of the
  chest with a bent elbow, so front cameras see a hand and forearm pass in front of the torso.
  The torso and head turn with the stretch.
* ``kick`` (paper 5.3): standing on the left leg, a forward kick with the right foot every 2.5 s
  (chamber, extend, retract, set down), the torso leaning back and the arms out for balance.
* ``walk``: a gait cycle of 1.1 s with opposite arm swing, walking in place as on a treadmill (the
  stance foot slides back as on a belt) while the body drifts slowly around the origin, ±0.5 m
  in x (20 s period) and ±0.25 m in y (26 s period), always facing +y.
* ``idle``: standing with breathing (4 s) and a slow postural sway.
* ``turn``: a full turn on the spot, counter-clockwise, every 12 s (starting facing +y), stepping
  in place (0.9 s a step) while the arms move: each arm rises in front and out to the side and
  comes down, bending and stretching the elbow, the two arms 1.8 s apart (a 3.7 s cycle), so
  every camera sees the performer's front, sides and back, and the hands cross the body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hal.sim.performer import Angles, Body, Pose, Solids, forward_kinematics, grounded
from hal.sim.truth import JOINT_NAMES

TAU = 2.0 * math.pi
PROCEDURAL: tuple[str, ...] = ("exercise", "kick", "walk", "idle", "turn")
TURN_PERIOD_S = 12.0


def _smooth(x: float) -> float:
    """Smoothstep on [0, 1] (clamped): eases keyframe transitions."""
    x = min(1.0, max(0.0, x))
    return x * x * (3.0 - 2.0 * x)


def _keys(phase: float, keys: list[tuple[float, float]]) -> float:
    """Periodic keyframe curve: (phase in [0, 1), value) pairs, smoothstep between them."""
    phase %= 1.0
    ext = keys + [(keys[0][0] + 1.0, keys[0][1])]
    ph = phase if phase >= keys[0][0] else phase + 1.0
    for (p0, v0), (p1, v1) in zip(ext, ext[1:]):
        if p0 <= ph <= p1:
            return v0 + (v1 - v0) * _smooth((ph - p0) / (p1 - p0))
    return keys[0][1]


def _bump(phase: float, centre: float, width: float) -> float:
    """Periodic Gaussian bump in phase (period 1)."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return math.exp(-0.5 * (d / width) ** 2)


def _flat_foot(pitch: float, flex: float, knee: float) -> float:
    """Ankle angle that keeps the sole level: the sagittal angles of the chain sum to zero."""
    return pitch - flex + knee


def exercise_angles(t_s: float) -> Angles:
    s = math.sin(TAU * t_s / 4.0)           # +1: stretched to the subject's left, −1: to the right
    w = 0.5 * (1.0 + s)
    lerp = lambda a, b: a + (b - a) * w  # noqa: E731
    deg = math.radians
    knee = 0.06
    return Angles(
        yaw=0.08 * s, pitch=0.0, roll=0.02 * s,
        spine=(0.30 * s, 0.03, 0.05 * s),
        head=(0.25 * s, 0.05, 0.0),
        # Left arm: sideways at w = 1, across the chest (forward-right, elbow bent) at w = 0.
        arm_az=(lerp(deg(-30), deg(90)), lerp(deg(-90), deg(30))),
        arm_el=(lerp(deg(88), deg(95)), lerp(deg(95), deg(88))),
        arm_twist=(deg(-90), deg(90)),
        elbow=(lerp(deg(40), deg(6)), lerp(deg(6), deg(40))),
        wrist=(0.0, 0.0),
        hip_flex=(0.0, 0.0), hip_abd=(0.07, 0.07), hip_rot=(0.12, 0.12),
        knee=(knee, knee), ankle=(_flat_foot(0.0, 0.0, knee),) * 2,
    )


def kick_angles(t_s: float) -> Angles:
    p = (t_s / 2.5) % 1.0
    # Right leg keyframes: stand, chamber (knee up), extend, retract, set down.
    flex = _keys(p, [(0.0, 0.0), (0.15, 0.0), (0.35, 1.25), (0.45, 1.35), (0.55, 1.2), (0.75, 0.0)])
    knee = _keys(p, [(0.0, 0.05), (0.15, 0.05), (0.35, 1.6), (0.45, 0.12), (0.55, 1.4), (0.75, 0.05)])
    ankle = _keys(p, [(0.0, 0.05), (0.15, 0.05), (0.35, -0.3), (0.45, -0.55), (0.55, -0.3), (0.75, 0.05)])
    effort = _keys(p, [(0.0, 0.0), (0.12, 0.0), (0.35, 0.8), (0.45, 1.0), (0.6, 0.6), (0.8, 0.0)])
    stance_knee = 0.05 + 0.20 * effort
    back = 0.22 * effort                                    # lean back to balance the leg
    pitch = -0.10 * effort
    arms = 0.35 + 0.55 * effort                             # arms out for balance
    swing = 0.45 * effort
    return Angles(
        root=(-0.06 * effort, 0.0, 0.0), yaw=0.05 * effort, pitch=pitch, roll=0.03 * effort,
        spine=(-0.1 * effort, -back, 0.04 * effort),
        head=(0.0, 0.12 * effort, 0.0),
        arm_az=(math.pi / 2 - swing, -math.pi / 2 - swing),
        arm_el=(arms, arms * 0.8),
        arm_twist=(-(math.pi / 2 - swing), math.pi / 2 + swing),
        elbow=(0.5 + 0.3 * effort, 0.5 + 0.4 * effort),
        hip_flex=(0.08 * effort, flex), hip_abd=(0.04, 0.05), hip_rot=(0.15, 0.05),
        knee=(stance_knee, knee),
        ankle=(_flat_foot(pitch, 0.08 * effort, stance_knee), ankle),
    )


def walk_angles(t_s: float) -> Angles:
    T = 1.1
    legs = []
    for phase0 in (0.5, 0.0):  # left, right; phase 0 = the leg's heel strike
        ph = (t_s / T + phase0) % 1.0
        flex = 0.16 + 0.32 * math.cos(TAU * ph) + 0.04 * math.cos(2 * TAU * ph)
        knee = 0.06 + 0.28 * _bump(ph, 0.13, 0.06) + 1.05 * _bump(ph, 0.72, 0.10)
        ankle = -0.12 * _bump(ph, 0.06, 0.04) + 0.16 * _bump(ph, 0.42, 0.10) - 0.32 * _bump(ph, 0.62, 0.05) \
            + 0.10 * _bump(ph, 0.85, 0.08)
        legs.append((flex, knee, ankle, ph))
    (lf, lk, la, lph), (rf, rk, ra, rph) = legs
    # Arms swing against the legs of the same side.
    arm_l = 0.30 * math.cos(TAU * lph + math.pi)
    arm_r = 0.30 * math.cos(TAU * rph + math.pi)
    drift_x = 0.5 * math.sin(TAU * t_s / 20.0)
    drift_y = 0.25 * math.sin(TAU * t_s / 26.0)
    gait = TAU * t_s / T
    return Angles(
        root=(drift_x + 0.02 * math.sin(gait), drift_y, 0.0),
        yaw=0.08 * math.sin(gait), pitch=0.04, roll=0.03 * math.sin(gait),
        spine=(-0.12 * math.sin(gait), 0.02, 0.0),
        head=(0.06 * math.sin(gait), 0.04, 0.0),
        arm_abd=(0.10, 0.10), arm_az=(0.0, 0.0), arm_el=(arm_l, arm_r), arm_twist=(0.0, 0.0),
        elbow=(0.25 + 0.2 * max(0.0, arm_l), 0.25 + 0.2 * max(0.0, arm_r)),
        hip_flex=(lf, rf), hip_abd=(0.04, 0.04), hip_rot=(0.08, 0.08),
        knee=(lk, rk), ankle=(la, ra),
    )


def idle_angles(t_s: float) -> Angles:
    breath = math.sin(TAU * t_s / 4.0)
    sway = math.sin(TAU * t_s / 7.3)
    sway2 = math.sin(TAU * t_s / 11.0 + 1.0)
    knee = 0.04
    return Angles(
        root=(0.015 * sway, 0.01 * sway2, 0.0), yaw=0.03 * sway2, pitch=0.0, roll=0.01 * sway,
        spine=(0.02 * sway2, 0.02 + 0.012 * breath, 0.01 * sway),
        head=(0.12 * math.sin(TAU * t_s / 9.0), 0.05 + 0.04 * math.sin(TAU * t_s / 6.0), 0.0),
        arm_az=(math.pi / 2, -math.pi / 2), arm_el=(0.12 + 0.02 * breath, 0.12 + 0.02 * breath),
        arm_twist=(-math.pi / 2, math.pi / 2), elbow=(0.22, 0.22),
        hip_flex=(0.0, 0.0), hip_abd=(0.06, 0.06), hip_rot=(0.12, 0.12),
        knee=(knee, knee), ankle=(_flat_foot(0.0, 0.0, knee),) * 2,
    )


def turn_angles(t_s: float) -> Angles:
    heading = TAU * t_s / TURN_PERIOD_S           # radians, about +z: 0 faces +y, turning left
    step = 0.9
    legs = []
    for phase0 in (0.0, 0.5):                       # left, right: each lifts its foot in turn
        lift = _bump((t_s / step + phase0) % 1.0, 0.25, 0.09)
        legs.append((0.35 * lift, 0.7 * lift))
    (lf, lk), (rf, rk) = legs
    arms = []
    for phase0 in (0.0, 0.5):
        ph = (t_s / 3.7 + phase0) % 1.0
        el = 0.25 + 1.25 * _bump(ph, 0.35, 0.18)    # up to about shoulder height and above
        az = 0.6 * math.sin(TAU * ph)               # sweeping from in front to out to the side
        elbow = 0.2 + 1.1 * _bump(ph, 0.6, 0.12)    # bends on the way down
        arms.append((el, az, elbow))
    (lel, laz, lelb), (rel, raz, relb) = arms
    return Angles(
        yaw=heading, pitch=0.02, roll=0.0,
        spine=(0.1 * math.sin(TAU * t_s / 3.7), 0.03, 0.0),
        head=(0.15 * math.sin(TAU * t_s / 5.0), 0.05, 0.0),
        arm_az=(math.pi / 2 - 0.9 + laz, -math.pi / 2 + 0.9 + raz), arm_el=(lel, rel),
        arm_twist=(-(math.pi / 2 - 0.9 + laz), math.pi / 2 - 0.9 - raz), elbow=(lelb, relb),
        hip_flex=(lf, rf), hip_abd=(0.06, 0.06), hip_rot=(0.12, 0.12),
        knee=(0.05 + lk, 0.05 + rk), ankle=(_flat_foot(0.0, lf, 0.05 + lk), _flat_foot(0.0, rf, 0.05 + rk)),
    )


_ANGLES = {"exercise": exercise_angles, "kick": kick_angles, "walk": walk_angles, "idle": idle_angles,
           "turn": turn_angles}


@dataclass(frozen=True)
class ProceduralMotion:
    """A built-in motion of a performer of stature `body.height_m`."""

    name: str
    body: Body = Body()

    def __post_init__(self) -> None:
        if self.name not in _ANGLES:
            raise ValueError(f"unknown motion {self.name!r}; built-in motions: {', '.join(PROCEDURAL)}")

    @property
    def duration_s(self) -> float | None:
        return None  # periodic: defined for every t

    def angles(self, t_s: float) -> Angles:
        return _ANGLES[self.name](float(t_s))

    def pose_and_solids(self, t_s: float) -> tuple[Pose, Solids]:
        return grounded(self.body, forward_kinematics(self.body, self.angles(t_s)))

    def pose(self, t_s: float) -> Pose:
        return self.pose_and_solids(t_s)[0]

    def solids(self, t_s: float) -> Solids:
        return self.pose_and_solids(t_s)[1]


def segment_lengths(pose: Pose) -> np.ndarray:
    """8 bone lengths (m): upper arm, forearm, thigh, shank, left then right."""
    J = {n: pose.joints_m[i] for i, n in enumerate(JOINT_NAMES)}
    out = []
    for s in ("left", "right"):
        out += [np.linalg.norm(J[f"{s}_shoulder"] - J[f"{s}_elbow"]), np.linalg.norm(J[f"{s}_elbow"] - J[f"{s}_wrist"]),
                np.linalg.norm(J[f"{s}_hip"] - J[f"{s}_knee"]), np.linalg.norm(J[f"{s}_knee"] - J[f"{s}_ankle"])]
    return np.array(out)

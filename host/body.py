# SPDX-License-Identifier: MIT
"""The estimator's body model: 14 parts, 23 rotational DOF plus the torso's translation (paper §4.2).

This is the host's own model. It shares no code with the simulator's performer (`hal.sim`): if
ground truth and estimate shared a skeleton their errors would cancel (DESIGN.md §2).

Frames and units
----------------
World: right-handed, z up, metres, radians. The **torso frame** has x = the subject's right,
y = forward (the way the body faces), z = up along the body axis; its origin is the torso
segment's centroid (the torso blob). With every angle zero the subject stands upright facing +y,
arms hanging, legs straight down.

Parts (PART_NAMES): torso, head, then per limb (left arm, right arm, left leg, right leg) its
link 1 (upper arm / thigh), link 2 (forearm / shin) and end part (hand / foot). The head, hands
and feet have no joints of their own (the paper's 23 DOF): the head is rigid on the torso axis,
each hand is rigid on its forearm, and each foot is kept flat on the ground's plane and pointing
along the body's heading (the pan): its attitude follows the torso's pan, not the shin, so the
ankle takes no DOF.

Angles (paper eq. 8, every rotation right-handed about the current frame's axis)
------------------------------------------------------------------------------
Torso:  R_torso = Ry(tilt_y) · Rx(tilt_x) · Rz(pan)
        the tilt turns +z (the body axis) to its world direction; the pan turns the body about
        its own axis (pan 0 faces +y when upright).
Limb:   R_link1 = R_torso · Rz(aim_z) · Ry(aim_y) · Rz(swivel) · Rx(lift)
        R_link2 = R_link1 · Rx(bend)
        Both links hang along their frame's −z. Rz(aim_z)·Ry(aim_y) turns the rest axis −z to the
        root→end direction (azimuth and polar angle from "down" in the torso frame); Rz(swivel)
        turns about that direction (the paper's characteristic angle Rz^l1', in this raw chain
        form; `host.ik` gives it a continuous zero); Rx(lift) lifts link 1 off the root→end line
        towards the frame's +y; bend (≤ 0 in the IK, 0 = straight) turns link 2 back.

`Pose` keeps the 23 angles and the translation; `Pose.as_vector()` packs them in a fixed 26-float
layout (POSE_TRANSLATION, POSE_TORSO, POSE_LIMBS slices, ANGLE_NAMES for the 23 angles).

Measured points (blob centres, `BLOB_NAMES` order): the head blob is the head centre, the torso
blob the torso centroid (= the translation), each hand blob the hand centre (beyond the wrist on
the forearm's axis) and each foot blob the foot centre, which sits forward of and below the ankle
at a fixed offset in the heading frame (`BodyDims.foot_offset_m`: +y forward, −z down). The arms'
link 2 ends at the hand centre, the paper's t^e; the legs' at the ankle, which the IK places at
the foot blob minus that offset. (With the foot rigid on the shin instead, its centre lies off
the shin's axis and a standing leg cannot be straight: the two-link triangle to the foot centre
has two knees for one distance, and the continuous one bends the knee by twice the offset's
angle, about 16°, pushing it some 6 cm forward.)

Proportions (`BodyDims.from_height`): Drillis & Contini (1966) segment lengths as fractions of the
stature H, as tabulated by D. A. Winter, *Biomechanics and Motor Control of Human Movement*,
4th ed. (2009), Fig. 4.1, with the trunk centroid midway between the hip and shoulder joints
(Winter Table 4.1, trunk COM at 0.50). The two joint-centre half-widths are not in that figure
(it gives outer breadths, biacromial 0.259 H and hip 0.191 H); they are our estimates, see
`BodyDims.from_height`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hal.wire import BLOB_NAMES

LIMB_NAMES: tuple[str, ...] = ("left_arm", "right_arm", "left_leg", "right_leg")
"""Limb order everywhere in host: the order of their end blobs in BLOB_NAMES (indices 1..4)."""

LIMB_BLOB: tuple[int, ...] = (1, 2, 3, 4)
"""Index in BLOB_NAMES of each limb's end blob (left_hand, right_hand, left_foot, right_foot)."""

HEAD_BLOB, TORSO_BLOB = BLOB_NAMES.index("head"), BLOB_NAMES.index("torso")

LIMB_ANGLE_NAMES: tuple[str, ...] = ("aim_z", "aim_y", "swivel", "lift", "bend")
"""The five limb angles, in chain order: Rz^l1, Ry^l1, Rz^l1', Rx^l1', Rx^l2 of paper eq. 8."""

TORSO_ANGLE_NAMES: tuple[str, ...] = ("tilt_y", "tilt_x", "pan")
"""The torso's three angles: Ry^b, Rx^b (axis tilt) and Rz^b' (pan)."""

ANGLE_NAMES: tuple[str, ...] = tuple(f"torso.{n}" for n in TORSO_ANGLE_NAMES) + tuple(
    f"{limb}.{n}" for limb in LIMB_NAMES for n in LIMB_ANGLE_NAMES)
"""The 23 rotational DOF, in `Pose.as_vector()` order (after the 3 translation entries)."""

POSE_SIZE = 26
POSE_TRANSLATION = slice(0, 3)
POSE_TORSO = slice(3, 6)
POSE_LIMBS = slice(6, 26)   # 4×5, row-major: limb-major in LIMB_NAMES order

PART_NAMES: tuple[str, ...] = (
    "torso", "head",
    "left_upper_arm", "left_forearm", "left_hand",
    "right_upper_arm", "right_forearm", "right_hand",
    "left_thigh", "left_shin", "left_foot",
    "right_thigh", "right_shin", "right_foot",
)

JOINT_NAMES: tuple[str, ...] = (
    "torso", "neck", "head",
    "left_shoulder", "right_shoulder", "left_hip", "right_hip",
    "left_elbow", "right_elbow", "left_knee", "right_knee",
    "left_wrist", "right_wrist", "left_ankle", "right_ankle",
    "left_hand", "right_hand", "left_foot", "right_foot",
)
"""Named points of the model. "torso" is the torso centroid, "head" the head centre, "neck" the
base of the neck on the torso axis (the head's attachment); "left_hand"/"left_foot" are the hand
and foot centres (the blob points). Rows 3:7 are the limb roots, 7:11 the middle joints
(elbows, knees), 11:15 wrists/ankles, 15:19 the end points, each block in LIMB_NAMES order."""

J_TORSO, J_NECK, J_HEAD = 0, 1, 2
J_ROOTS = slice(3, 7)
J_MIDS = slice(7, 11)
J_WRISTS = slice(11, 15)
J_ENDS = slice(15, 19)

BLOB_JOINTS: tuple[int, ...] = (J_HEAD, 15, 16, 17, 18, J_TORSO)
"""Row of JOINT_NAMES that is each blob's centre, in BLOB_NAMES order."""

# Subject's-right sign of each limb (torso frame x): −1 left, +1 right.
LIMB_SIDE: tuple[float, ...] = (-1.0, 1.0, -1.0, 1.0)


def _positive(name: str, value: float, *, zero_ok: bool = False) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"BodyDims.{name} must be a finite number of metres, got {value!r}")
    if value < 0 or (value == 0 and not zero_ok):
        raise ValueError(f"BodyDims.{name} must be {'≥' if zero_ok else '>'} 0 m, got {value!r}")


@dataclass(frozen=True)
class BodyDims:
    """Segment lengths and joint placements of one subject, metres.

    Torso (along the torso axis from the torso centroid; widths along the torso x axis):
      torso_up_m: centroid → shoulder line; torso_down_m: centroid → hip line;
      neck_m: centroid → neck; head_m: neck → head centre;
      shoulder_half_width_m, hip_half_width_m: axis → each shoulder / hip joint centre.
    Arms: upper_arm_m (shoulder → elbow), forearm_m (elbow → wrist), hand_m (wrist → hand centre,
      on the forearm's axis).
    Legs: thigh_m (hip → knee), shin_m (knee → ankle), foot_forward_m and foot_down_m (ankle →
      foot centre, forward (+y) and further down the shin (−z) in the shin frame).
    """

    torso_up_m: float
    torso_down_m: float
    neck_m: float
    head_m: float
    shoulder_half_width_m: float
    hip_half_width_m: float
    upper_arm_m: float
    forearm_m: float
    hand_m: float
    thigh_m: float
    shin_m: float
    foot_forward_m: float
    foot_down_m: float
    height_m: float | None = None
    """The stature the dims were made from (`from_height`), None when set explicitly. Informational."""

    def __post_init__(self) -> None:
        for name in ("torso_up_m", "torso_down_m", "neck_m", "head_m", "shoulder_half_width_m", "upper_arm_m",
                     "forearm_m", "thigh_m", "shin_m"):
            _positive(name, getattr(self, name))
        # A zero hip width (one hip joint) or hand / foot offset (end point at the wrist / ankle) is a
        # legitimate model, e.g. to fit a skeleton whose end joints are the wrists.
        for name in ("hip_half_width_m", "hand_m", "foot_forward_m", "foot_down_m"):
            _positive(name, getattr(self, name), zero_ok=True)
        if self.height_m is not None:
            _positive("height_m", self.height_m)
        for name in ("upper_arm_m", "forearm_m", "thigh_m", "shin_m", "torso_up_m", "torso_down_m"):
            if getattr(self, name) > 2.0:
                raise ValueError(f"BodyDims.{name} = {getattr(self, name)} m is longer than any human segment (> 2 m); "
                                 "lengths are in metres")

    @classmethod
    def from_height(cls, height_m: float = 1.75) -> "BodyDims":
        """Dims of a subject of stature `height_m` (0.5–2.5 m) from Drillis–Contini fractions.

        Fractions of H (Winter 2009, Fig. 4.1): shoulder (glenohumeral) height 0.818, hip
        (greater trochanter) 0.530, knee 0.285, ankle 0.039, chin 0.870, top of head 1.000, upper
        arm 0.186, forearm 0.146, hand 0.108, foot length 0.152. Derived: thigh 0.245, shin 0.246,
        the neck level with the shoulders, the head centre midway between chin and crown (0.935, 0.117 above the
        neck), the hand centre half a hand beyond the wrist (0.054).
        Our estimates, not from that source: the torso blob's centroid at 0.740 (0.078 below the
        shoulder line, 0.210 above the hips): the blob is the shirt's torso, from the waist
        (about elbow height, 0.630) to the collar at the neck (about 0.850), not the whole trunk
        down to the hips, whose midpoint (0.674) would put shoulders and hips some 8 cm too high
        on a blob that sits at the chest; the foot centre a quarter of a foot length forward of
        the ankle (0.038) and half the ankle height below it (0.020); joint-centre half-widths of
        0.110 H (shoulders; the CMU skeletons in shared/data put them 0.19–0.22 H apart, inside the
        0.259 H biacromial breadth) and 0.050 H (hips; about 0.09–0.10 H apart in the same
        skeletons, inside the 0.191 H hip breadth).
        """
        if not isinstance(height_m, (int, float)) or not math.isfinite(height_m) or not 0.5 <= height_m <= 2.5:
            raise ValueError(f"BodyDims.height_m must be a stature of 0.5–2.5 m, got {height_m!r}")
        h = float(height_m)
        return cls(torso_up_m=0.078 * h, torso_down_m=0.210 * h, neck_m=0.078 * h, head_m=0.117 * h,
                   shoulder_half_width_m=0.110 * h, hip_half_width_m=0.050 * h,
                   upper_arm_m=0.186 * h, forearm_m=0.146 * h, hand_m=0.054 * h,
                   thigh_m=0.245 * h, shin_m=0.246 * h, foot_forward_m=0.038 * h, foot_down_m=0.020 * h,
                   height_m=h)

    # -- what the IK needs, per limb in LIMB_NAMES order (cached: the dims are immutable) --------

    @cached_property
    def link1_m(self) -> np.ndarray:
        """4: link-1 lengths (upper arm, upper arm, thigh, thigh)."""
        return _frozen(np.array([self.upper_arm_m, self.upper_arm_m, self.thigh_m, self.thigh_m]))

    @cached_property
    def end_offset_link2_m(self) -> np.ndarray:
        """4×3: the end point (hand centre / ankle) in the link-2 frame, from the elbow / knee."""
        arm = (0.0, 0.0, -(self.forearm_m + self.hand_m))
        leg = (0.0, 0.0, -self.shin_m)  # the legs' link 2 ends at the ankle: the foot is flat
        return _frozen(np.array([arm, arm, leg, leg]))

    @cached_property
    def link2_m(self) -> np.ndarray:
        """4: effective link-2 lengths, middle joint → end point (the IK's L2)."""
        off = self.end_offset_link2_m
        return _frozen(np.hypot(off[:, 1], off[:, 2]))

    @cached_property
    def end_angle_rad(self) -> np.ndarray:
        """4: angle about link 2's x axis from its −z axis to the end point (0 arms; > 0 legs)."""
        off = self.end_offset_link2_m
        return _frozen(np.arctan2(off[:, 1], -off[:, 2]))

    @cached_property
    def foot_offset_m(self) -> np.ndarray:
        """3: ankle → foot centre in the heading frame (+y the way the body faces, −z down)."""
        return _frozen(np.array([0.0, self.foot_forward_m, -self.foot_down_m]))

    @cached_property
    def wrist_m(self) -> np.ndarray:
        """4: middle joint → wrist / ankle along link 2's −z (forearm, forearm, shin, shin)."""
        return _frozen(np.array([self.forearm_m, self.forearm_m, self.shin_m, self.shin_m]))

    @cached_property
    def root_offsets_m(self) -> np.ndarray:
        """4×3: shoulders and hips in the torso frame (from the torso centroid)."""
        s, w = self.shoulder_half_width_m, self.hip_half_width_m
        return _frozen(np.array([[-s, 0.0, self.torso_up_m], [s, 0.0, self.torso_up_m],
                                 [-w, 0.0, -self.torso_down_m], [w, 0.0, -self.torso_down_m]]))

    @cached_property
    def ik_lists(self) -> tuple[list, list, list, list, list, list]:
        """(link1_m, link2_m, end_angle_rad, wrist_m, root_offsets_m, foot_offset_m) as Python
        lists: what `host.ik.solve`'s scalar code reads on every pose."""
        return tuple(a.tolist() for a in (self.link1_m, self.link2_m, self.end_angle_rad, self.wrist_m,
                                           self.root_offsets_m, self.foot_offset_m))

    @property
    def head_above_torso_m(self) -> float:
        """Torso centroid → head centre along the torso axis (the model's head–torso blob distance)."""
        return self.neck_m + self.head_m


# A measurement outside these is a slip (centimetres typed as metres, a height in a width).
_MEASURE_RANGE_M = (0.02, 1.0)


@dataclass(frozen=True)
class Measurements:
    """A subject's own proportions, as a tape measure gives them: metres, joint centre to joint
    centre; None keeps the model's for the stature (`BodyDims.from_height`).

    The model's are population averages, and the performer's bones are not: the CMU and karate
    performers in ../shared/data have arms 8–16 % shorter than the model's for their statures,
    and on the simulator's own blobs and true heading their elbows come 69–101 mm median from the
    truth with the model's proportions, 27–55 with their own (`blobcap-host bench --oracle`).
    How to measure (the joint centres lie inside the bony landmarks a tape finds):
    shoulder_width_m: across the back between the shoulder joints, the distance between the two
    acromions (the bony tips of the shoulders) less about 8 cm. hip_width_m: between the hip
    joints, the distance between the two front hip bones (ASIS) less about 4 cm. upper_arm_m:
    acromion to the elbow's outer bony point, less about 3 cm. forearm_m: that elbow point to the
    wrist's bony knob on the little-finger side. hand_m: that knob to the middle of the palm
    (the hand blob's centre). thigh_m: the bony bump on the side of the hip (greater
    trochanter) to the knee's outer side at the joint line. shin_m: that point to the outer
    ankle bone. Measured arms replace the host's estimate of the reach (`host.subject.ArmReach`);
    where the torso blob sits on the trunk is still measured from the head (`HeadTorso`), as no
    tape finds a shirt's centroid."""

    shoulder_width_m: float | None = None
    hip_width_m: float | None = None
    upper_arm_m: float | None = None
    forearm_m: float | None = None
    hand_m: float | None = None
    thigh_m: float | None = None
    shin_m: float | None = None

    def __post_init__(self) -> None:
        lo, hi = _MEASURE_RANGE_M
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not lo <= value <= hi:
                raise ValueError(f"body measurement {f.name} = {value!r} is not a length of {lo}–{hi} m: "
                                 f"give it in metres, joint centre to joint centre, or leave it out")

    @property
    def arms(self) -> bool:
        """Whether any arm segment is measured (then the arms are not estimated from the reach)."""
        return any(v is not None for v in (self.upper_arm_m, self.forearm_m, self.hand_m))

    @property
    def given(self) -> dict[str, float]:
        """The measurements given, by field name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}

    def apply(self, dims: BodyDims) -> BodyDims:
        """`dims` with the measured proportions in place of the model's. Measured legs move the
        hips with them, so that the straight leg still stands on the floor where the model's
        did: the hips are placed from the torso blob, and a leg longer than the hip's height
        above the ankle bends its knee where the performer's is straight (the CMU clips' knees
        went 63–79 → 82–108 mm median with the legs alone)."""
        change: dict[str, float] = {}
        for name, value in self.given.items():
            if name == "shoulder_width_m":
                change["shoulder_half_width_m"] = value / 2.0
            elif name == "hip_width_m":
                change["hip_half_width_m"] = value / 2.0
            else:
                change[name] = float(value)
        if not change:
            return dims
        longer = change.get("thigh_m", dims.thigh_m) + change.get("shin_m", dims.shin_m) - dims.thigh_m - dims.shin_m
        if longer:
            change["torso_down_m"] = dims.torso_down_m - longer
            if change["torso_down_m"] <= 0:
                raise ValueError(f"body measurements: legs of {dims.thigh_m + dims.shin_m + longer:.3f} m reach above "
                                 f"the torso blob for a {dims.height_m} m stature: check thigh_m, shin_m and height_m")
        return dataclasses.replace(dims, **change)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# -- rotations ------------------------------------------------------------------------------------

def rot_x(a: float) -> np.ndarray:
    """3×3 right-handed rotation by `a` radians about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """3×3 right-handed rotation by `a` radians about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """3×3 right-handed rotation by `a` radians about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def torso_rotation(torso_rad: np.ndarray) -> np.ndarray:
    """3×3 world ← torso frame for (tilt_y, tilt_x, pan) radians: Ry(tilt_y)·Rx(tilt_x)·Rz(pan)."""
    ty, tx, pan = (float(v) for v in torso_rad)
    return rot_y(ty) @ rot_x(tx) @ rot_z(pan)


def limb_rotations(limb_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Link-1 and link-2 rotations (3×3 each) relative to the torso frame for one limb's 5 angles."""
    aim_z, aim_y, swivel, lift, bend = (float(v) for v in limb_rad)
    r1 = rot_z(aim_z) @ rot_y(aim_y) @ rot_z(swivel) @ rot_x(lift)
    return r1, r1 @ rot_x(bend)


# -- pose -----------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Pose:
    """The model's 23 angles plus the torso translation.

    translation_m: 3, world position of the torso centroid. torso_rad: 3 (tilt_y, tilt_x, pan).
    limbs_rad: 4×5, rows in LIMB_NAMES order, columns LIMB_ANGLE_NAMES (aim_z, aim_y, swivel, lift,
    bend). Arrays are copied and made read-only.
    """

    translation_m: np.ndarray
    torso_rad: np.ndarray
    limbs_rad: np.ndarray

    def __post_init__(self) -> None:
        for name, shape in (("translation_m", (3,)), ("torso_rad", (3,)), ("limbs_rad", (4, 5))):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"Pose.{name} must have shape {shape}, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"Pose.{name} must be finite, got {a.tolist()}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def trusted(cls, translation_m: np.ndarray, torso_rad: np.ndarray, limbs_rad: np.ndarray) -> "Pose":
        """A Pose from float64 arrays of the right shapes the caller owns, without the checks and
        copies (the IK's hot path: they cost more than the limb solution). The arrays are made
        read-only, so the caller must not keep writing to them."""
        pose = object.__new__(cls)
        for name, a in (("translation_m", translation_m), ("torso_rad", torso_rad), ("limbs_rad", limbs_rad)):
            a.setflags(write=False)
            object.__setattr__(pose, name, a)
        return pose

    @classmethod
    def rest(cls, translation_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0)) -> "Pose":
        """Upright, facing +y, arms hanging, legs straight (every angle 0)."""
        return cls(np.asarray(translation_m, dtype=np.float64), np.zeros(3), np.zeros((4, 5)))

    def as_vector(self) -> np.ndarray:
        """26 floats: translation (POSE_TRANSLATION), torso angles (POSE_TORSO), limbs (POSE_LIMBS)."""
        return np.concatenate([self.translation_m, self.torso_rad, self.limbs_rad.ravel()])

    @classmethod
    def from_vector(cls, v: np.ndarray) -> "Pose":
        """Inverse of `as_vector`."""
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (POSE_SIZE,):
            raise ValueError(f"a pose vector has {POSE_SIZE} floats, got shape {v.shape}")
        return cls(v[POSE_TRANSLATION], v[POSE_TORSO], v[POSE_LIMBS].reshape(4, 5))

    def angles_rad(self) -> np.ndarray:
        """23 angles in ANGLE_NAMES order."""
        return np.concatenate([self.torso_rad, self.limbs_rad.ravel()])


@dataclass(frozen=True, eq=False)
class BodyPositions:
    """Forward kinematics of one pose. joints_m: 19×3 world (JOINT_NAMES order).
    part_frames: 14×3×3 world ← part rotations (PART_NAMES order; columns are the part's x, y, z)."""

    joints_m: np.ndarray
    part_frames: np.ndarray

    def joint(self, name: str) -> np.ndarray:
        """3: world position of the joint `name`."""
        return self.joints_m[JOINT_NAMES.index(name)]

    @property
    def blobs_m(self) -> np.ndarray:
        """6×3: the model's blob centres in BLOB_NAMES order."""
        return self.joints_m[list(BLOB_JOINTS)]


def forward_kinematics(pose: Pose, dims: BodyDims) -> BodyPositions:
    """Every joint and part frame of `pose` for a subject of `dims` (world, metres)."""
    rb = torso_rotation(pose.torso_rad)
    t = pose.translation_m
    joints = np.empty((len(JOINT_NAMES), 3))
    frames = np.empty((len(PART_NAMES), 3, 3))
    joints[J_TORSO] = t
    joints[J_NECK] = t + rb[:, 2] * dims.neck_m
    joints[J_HEAD] = t + rb[:, 2] * dims.head_above_torso_m
    frames[0] = frames[1] = rb
    roots = t + dims.root_offsets_m @ rb.T
    joints[J_ROOTS] = roots
    for i in range(4):
        r1, r2 = limb_rotations(pose.limbs_rad[i])
        w1, w2 = rb @ r1, rb @ r2
        mid = roots[i] - w1[:, 2] * dims.link1_m[i]
        joints[J_MIDS.start + i] = mid
        joints[J_WRISTS.start + i] = mid - w2[:, 2] * dims.wrist_m[i]
        joints[J_ENDS.start + i] = mid + w2 @ dims.end_offset_link2_m[i]
        frames[2 + 3 * i] = w1
        frames[3 + 3 * i] = frames[4 + 3 * i] = w2
    heading = rot_z(float(pose.torso_rad[2]))
    for i in (2, 3):  # flat feet along the heading, from the ankles
        joints[J_ENDS.start + i] = joints[J_WRISTS.start + i] + heading @ dims.foot_offset_m
        frames[4 + 3 * i] = heading
    return BodyPositions(joints, frames)

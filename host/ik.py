# SPDX-License-Identifier: MIT
"""Analytic inverse kinematics of the body model (paper §4.2, eq. 8): six blobs → 23 angles.

Conventions are those of `host.body` (world z up, metres, radians; torso frame x = subject's
right, y = forward, z = up; limb angles aim_z, aim_y, swivel, lift, bend). Limbs are always in
LIMB_NAMES order (left arm, right arm, left leg, right leg) and solved together, vectorised.

Torso. The torso translation is the torso blob; the body axis (torso +z) is made parallel to
head − torso; tilt_y, tilt_x follow from it (R = Ry(tilt_y)·Rx(tilt_x), singular only for an axis
along ±y, a body lying along y, where tilt_y = 0 is taken). The pan cannot be seen from six blobs:
it is `IKConfig.heading_rad` (0 = facing +y, the simulator's convention). If head and torso
coincide the axis is +z.

Limb (per limb, in the limb-root frame = the torso frame placed at the shoulder / hip). The goal
is the end blob (hand / foot centre), read as a direction d plus a distance L from the root.
* aim_z, aim_y turn the rest axis −z to d: aim_y = the polar angle of d from −z, aim_z its
  azimuth (taken 0 when d is along ±z, where it is undefined; the swivel absorbs it).
* L is clamped to [|L1 − L2|, L1 + L2]: the direction is always met, the distance when reachable;
  beyond reach the limb is straight and points at the goal. `reached` = the end meets the goal
  (|L_goal − L_clamped| ≤ REACH_TOL_M).
* lift = arccos((L1² + L² − L2²)/(2·L1·L)) and the interior angle γ = arccos((L1² + L2² − L²)/(2·L1·L2))
  (bend = γ − π, minus the fixed end-offset angle of the foot, see below). Both are computed as
  atan2(4·area, ·), the triangle's area from Heron's product written as differences of the
  inputs: the same angles, but exact to rounding near the straight and folded limits, where
  arccos loses half its digits (an end-point error of ~1e-8 m at full stretch).
  L2 is the middle joint → end point distance: forearm + half a hand for arms, the shin for
  legs, whose goal is the ankle: the foot blob minus the flat foot's offset along the heading
  (`BodyDims.foot_offset_m`; `host.body` explains why the foot is not rigid on the shin), or
  along the foot itself where its direction was measured (`solve`'s feet_dirs, `host.feet`). The
  solver still supports an end point off link 2's axis (bend = (γ − π) − δ,
  `BodyDims.end_angle_rad`), which is 0 for every limb of the default model.
* swivel: the paper's free angle about the root → goal axis. It does not move the end point,
  only where the elbow / knee sits on its circle.

The swivel's zero (φ, what `IKConfig.swivels_rad` and `measure_swivels` speak in; the Pose keeps
the raw chain angle Rz^l1'). A swivel reference must be defined for every goal direction, and by
the hairy-ball theorem no continuous choice exists on the whole sphere: a "down" (gravity)
reference degenerates in two places, the limb hanging straight down and pointing straight up
(real-data.md §A: over CMU 14_14 it wraps through ±180°), both common poses: a hanging arm with
the hand drifting around below the shoulder, a standing leg. Ours has a single singular
direction, put where the limb does not go. Per limb an anchor (torso frame):
a direction d0 and a unit vector u0 ⟂ d0. For a goal direction d the zero reference u(d) is u0
carried by the shortest rotation that takes d0 to d; the elbow / knee sits at
    u(d)·cos φ + w(d)·sin φ   (w = ±d × u, the sign making φ > 0 outward, away from the body's
                              midline, at the anchor),
off the root → goal axis. u(d) is smooth except at d = −d0, where it is undefined; within
0.08° of it (1 + d0·d ≤ 1e-6, where the formula loses precision) the part of u0 across d is
used instead, a discontinuity confined to that cap. Defaults:
* arms: d0 = forward (+y), u0 = down (−z): φ = 0 is "elbow down" for every horizontal goal
  direction and "elbow back" for a hanging arm; singular straight back (−y), which the shoulder
  cannot reach (extension stops near 60°).
* legs: d0 = down (−z), u0 = forward (+y): φ = 0 is "knee forward" standing, "knee up" for a
  forward kick, "knee down" for a leg stretched back; singular straight up (+z).
The default constant swivels (DEFAULT_SWIVELS_DEG: elbows 30°, knees 5° outward) come from the
swivel study on real mocap (`host.bench.swivel`, `blobcap-host swivel`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hal.wire import BLOB_NAMES
from host.body import (
    HEAD_BLOB,
    J_ENDS,
    J_HEAD,
    J_MIDS,
    J_NECK,
    J_ROOTS,
    J_TORSO,
    J_WRISTS,
    JOINT_NAMES,
    LIMB_NAMES,
    LIMB_SIDE,
    TORSO_BLOB,
    BodyDims,
    Pose,
)

REACH_TOL_M = 1e-9
"""A limb has reached its goal when the clamped distance is within this of the goal distance."""

_TINY_M = 1e-12          # below this a root → goal distance has no direction
_TINY_DIR = 1e-12        # below this a unit vector's component counts as zero

_Vec3 = tuple[float, float, float]

# `solve` lists the joints in this order (torso, neck, head, then four each of roots, middle
# joints, wrists / ankles, ends); the body model's indices must say the same.
if (J_TORSO, J_NECK, J_HEAD, J_ROOTS, J_MIDS, J_WRISTS, J_ENDS) != \
        (0, 1, 2, slice(3, 7), slice(7, 11), slice(11, 15), slice(15, 19)) or len(JOINT_NAMES) != 19:
    raise ImportError("host.ik.solve lists the joints in host.body's old order; update it to J_* as they are now")

DEFAULT_ANCHOR_DIRS: tuple[_Vec3, ...] = ((0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0), (0.0, 0.0, -1.0))
DEFAULT_ANCHOR_REFS: tuple[_Vec3, ...] = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
DEFAULT_SWIVELS_DEG: tuple[float, float, float, float] = (30.0, 30.0, 5.0, 5.0)
"""Elbows 30° outward, knees 5° outward. From the swivel study (`blobcap-host swivel`): the
best single swivel per real arm ranges 7–42° (seven arms, four clips), and 30° minimises their
mean elbow error together; per leg the best is −1…19° and 5° minimises the six legs' mean knee
error."""


def _unit3(name: str, v: object, index: int) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"IKConfig.{name}[{index}] must be 3 numbers, got {v!r}") from None
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"IKConfig.{name}[{index}] must be 3 finite numbers, got {v!r}")
    n = float(np.sqrt(a @ a))
    if n < 1e-9:
        raise ValueError(f"IKConfig.{name}[{index}] must not be the zero vector")
    return a / n


@dataclass(frozen=True)
class IKConfig:
    """How the IK resolves what six blobs cannot tell (all angles in radians).

    heading_rad: the torso pan Rz^b' (0 faces +y when upright; positive turns left, about +z).
    swivels_rad: 4, the constant swivel φ per limb (LIMB_NAMES order); see the module docstring
      for its zero. Positive turns the elbow / knee outward.
    swivel: "constant" (swivels_rad: this module's default, so the IK alone is plain geometry) or
      "learned" (`host.swivel_model`: from each hand's and foot's direction and reach, learned
      from real motion capture: the host's default), or a model file's path.
    anchor_dirs, anchor_refs: 4 each, torso-frame 3-vectors: the direction d0 at which the swivel
      zero is exactly anchor_ref; the zero is singular at −d0. Stored normalised, anchor_ref made
      ⟂ d0.
    """

    heading_rad: float = 0.0
    swivels_rad: tuple[float, float, float, float] = tuple(math.radians(a) for a in DEFAULT_SWIVELS_DEG)
    swivel: str = "constant"
    anchor_dirs: tuple[_Vec3, ...] = DEFAULT_ANCHOR_DIRS
    anchor_refs: tuple[_Vec3, ...] = DEFAULT_ANCHOR_REFS
    _arrays: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.heading_rad, (int, float)) or not math.isfinite(self.heading_rad):
            raise ValueError(f"IKConfig.heading_rad must be a finite angle in radians, got {self.heading_rad!r}")
        sw = tuple(self.swivels_rad)
        if not isinstance(self.swivel, str) or not self.swivel:
            raise ValueError(f"IKConfig.swivel must be 'constant', 'learned' or a model file, got {self.swivel!r}")
        if len(sw) != 4 or not all(isinstance(a, (int, float)) and math.isfinite(a) for a in sw):
            raise ValueError(f"IKConfig.swivels_rad must be 4 finite angles (one per limb: {', '.join(LIMB_NAMES)}), "
                             f"got {self.swivels_rad!r}")
        for name in ("anchor_dirs", "anchor_refs"):
            if len(tuple(getattr(self, name))) != 4:
                raise ValueError(f"IKConfig.{name} must hold 4 vectors (one per limb), got {getattr(self, name)!r}")
        d0 = np.array([_unit3("anchor_dirs", v, i) for i, v in enumerate(self.anchor_dirs)])
        r0 = np.array([_unit3("anchor_refs", v, i) for i, v in enumerate(self.anchor_refs)])
        u0 = r0 - np.sum(r0 * d0, axis=1, keepdims=True) * d0
        n = np.sqrt(np.sum(u0 * u0, axis=1))
        if (n < 1e-6).any():
            i = int(np.argmax(n < 1e-6))
            raise ValueError(f"IKConfig.anchor_refs[{i}] is parallel to anchor_dirs[{i}]; it must have a component "
                             "across it (the swivel's zero direction)")
        u0 /= n[:, None]
        # φ > 0 is outward at the anchor: the sense of w = sense·(d × u) with a positive component
        # along the limb's side (torso x: −1 left, +1 right). If d0 × u0 has none (an anchor in the
        # body's side plane), right-handed about d is used.
        side = np.sum(np.cross(d0, u0) * np.array(LIMB_SIDE)[:, None] * np.array([1.0, 0.0, 0.0]), axis=1)
        sense = np.where(side < -1e-9, -1.0, 1.0)
        # Stored as tuples of floats so the config stays hashable and compares by value.
        object.__setattr__(self, "swivels_rad", tuple(float(a) for a in sw))
        object.__setattr__(self, "anchor_dirs", tuple(tuple(float(c) for c in v) for v in d0))
        object.__setattr__(self, "anchor_refs", tuple(tuple(float(c) for c in v) for v in u0))
        w0 = sense[:, None] * np.cross(d0, u0)
        for k, v in (("swivels", np.array(sw, dtype=np.float64)), ("anchor_d", d0), ("anchor_u", u0),
                     ("anchor_w", w0), ("senses", sense)):
            v.setflags(write=False)
            self._arrays[k] = v

    @classmethod
    def from_degrees(cls, heading_deg: float = 0.0, swivels_deg: tuple[float, float, float, float] = DEFAULT_SWIVELS_DEG,
                     **kwargs: object) -> "IKConfig":
        """The config from degrees (the CLI / config-file surface)."""
        sw = tuple(swivels_deg)
        if len(sw) != 4:
            raise ValueError(f"IKConfig.swivels_rad must be 4 angles (one per limb), got {swivels_deg!r}")
        return cls(heading_rad=math.radians(heading_deg), swivels_rad=tuple(math.radians(a) for a in sw), **kwargs)

    @property
    def swivels(self) -> np.ndarray:
        """4: swivels_rad as an array."""
        return self._arrays["swivels"]

    @property
    def model(self):
        """The swivel model (`host.swivel_model.SwivelModel`), None for a constant swivel."""
        if self.swivel == "constant":
            return None
        if "model" not in self._arrays:
            from host import swivel_model

            self._arrays["model"] = swivel_model.shipped() if self.swivel == "learned" else swivel_model.load(self.swivel)
        return self._arrays["model"]

    @property
    def anchor_d(self) -> np.ndarray:
        """4×3 unit anchor directions."""
        return self._arrays["anchor_d"]

    @property
    def anchor_u(self) -> np.ndarray:
        """4×3 unit swivel zeros at the anchors (⟂ anchor_d)."""
        return self._arrays["anchor_u"]

    @property
    def anchor_w(self) -> np.ndarray:
        """4×3 unit swivel +90° directions at the anchors (sense·anchor_d × anchor_u)."""
        return self._arrays["anchor_w"]

    @property
    def senses(self) -> np.ndarray:
        """4: ±1, w = sense·(d × u) is the swivel's +90° direction."""
        return self._arrays["senses"]

    @property
    def anchor_lists(self) -> tuple[list, list, list, list]:
        """(anchor_d, anchor_u, anchor_w, senses) as Python lists, for `solve`'s scalar code."""
        if "lists" not in self._arrays:
            self._arrays["lists"] = tuple(self._arrays[k].tolist() for k in ("anchor_d", "anchor_u", "anchor_w", "senses"))
        return self._arrays["lists"]


# -- vector helpers (…×3, last axis the vector) -------------------------------------------------------
# Written for 4×3 arrays: numpy's per-call overhead, not arithmetic, is the cost there, so these
# avoid np.cross / np.einsum (several µs each on tiny arrays).

_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.add.reduce(a * b, axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a.take(_I1, axis=-1) * b.take(_I2, axis=-1) - a.take(_I2, axis=-1) * b.take(_I1, axis=-1)


def _perp_unit(v: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Unit vector along the part of v across the unit vector d; where v ∥ d, a fixed fallback.

    The fallback (the root-frame axis least aligned with d, made ⟂ d) is a discontinuity by
    construction: callers keep v away from d.
    """
    p = v - _dot(v, d)[..., None] * d
    n = np.sqrt(_dot(p, p))
    bad = n < 1e-9
    if bad.any():
        axis = np.eye(3)[np.argmin(np.abs(d), axis=-1)]
        q = axis - _dot(axis, d)[..., None] * d
        p = np.where(bad[..., None], q, p)
        n = np.sqrt(_dot(p, p))
    return p / n[..., None]


_SINGULAR = 1e-6   # 1 + d0·d below this (d within 0.08° of −d0): the swivel zero's singular cap


def transport(v: np.ndarray, d0: np.ndarray, d: np.ndarray) -> np.ndarray:
    """v (⟂ d0) carried by the shortest rotation taking unit d0 to unit d (…×3 each).

    That rotation is the reflection in d0's plane followed by the reflection in the plane normal
    to d0 + d, so for v ⟂ d0: R·v = v − (d0 + d)·(v·d)/(1 + d0·d), exactly unit and ⟂ d.
    Undefined at d = −d0: within the cap 1 + d0·d ≤ 1e-6 the part of v across d is returned.
    """
    opc = 1.0 + _dot(d0, d)
    if opc.min() > _SINGULAR:
        return v - (d0 + d) * (_dot(v, d) / opc)[..., None]
    ok = opc > _SINGULAR
    r = v - (d0 + d) * (_dot(v, d) / np.where(ok, opc, 1.0))[..., None]
    return np.where(ok[..., None], r, _perp_unit(np.broadcast_to(v, d.shape), d))


def swivel_zero(directions: np.ndarray, config: IKConfig, limb: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The swivel's 0° and +90° directions u, w (unit, ⟂ d and each other, torso frame).

    directions: …×4×3 unit root → goal directions in the torso frame, limbs in LIMB_NAMES order;
    or, with `limb` (an index into LIMB_NAMES), …×3 directions of that one limb.
    """
    sel = slice(None) if limb is None else limb
    d0, u0, w0, sense = config.anchor_d[sel], config.anchor_u[sel], config.anchor_w[sel], config.senses[sel]
    u = transport(u0, d0, directions)
    if (1.0 + _dot(d0, directions)).min() > _SINGULAR:
        return u, transport(w0, d0, directions)
    # In the singular cap u was only projected: build w from it so the pair stays orthonormal.
    return u, np.asarray(sense)[..., None] * _cross(directions, u)


# -- the limb solver --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class LimbSolution:
    """Solved two-link limbs, leading shape … (e.g. 4 limbs, or F frames × 4 limbs).

    angles_rad: …×5 (aim_z, aim_y, swivel Rz^l1' raw, lift, bend) in the root frame.
    mids_m, wrists_m, ends_m: …×3 world elbow / knee, wrist / ankle, and end point.
    directions: …×3 unit root → goal directions (world). distances_m: … root → goal distances
    (before clamping). reached: … bool, the end point meets the goal.
    """

    angles_rad: np.ndarray
    mids_m: np.ndarray
    wrists_m: np.ndarray
    ends_m: np.ndarray
    directions: np.ndarray
    distances_m: np.ndarray
    reached: np.ndarray


def _to_root(vectors_m: np.ndarray, frames: np.ndarray | None) -> np.ndarray:
    """World vectors → root frame (frames: 3×3 or …×3×3 world ← root; None = identity)."""
    if frames is None:
        return vectors_m
    return np.einsum("...ji,...j->...i", frames, vectors_m)


def _to_world(vectors: np.ndarray, frames: np.ndarray | None) -> np.ndarray:
    if frames is None:
        return vectors
    return np.einsum("...ij,...j->...i", frames, vectors)


def _directions(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions and lengths of root-frame vectors …×3; a zero vector points along −z (rest)."""
    dist = np.sqrt(_dot(g, g))
    ok = dist > _TINY_M
    d = g / np.where(ok, dist, 1.0)[..., None]
    if not ok.all():
        d = np.where(ok[..., None], d, np.array([0.0, 0.0, -1.0]))
    return d, dist


def _solve_root(d: np.ndarray, dist: np.ndarray, l1: np.ndarray, l2: np.ndarray, swivel: np.ndarray,
                u: np.ndarray, w: np.ndarray, end_angle: np.ndarray | float, wrist_len: np.ndarray):
    """The analytic solution in the root frame. d, u, w: …×3 unit (u, w ⟂ d, u ⟂ w); the rest
    broadcast to …. Returns angles …×5, mid, wrist, end …×3 (root frame, from the root), reached …."""
    l12 = l1 - l2
    hi = l1 + l2
    # A floor of 1e-12 m on the clamp keeps L > 0 when L1 = L2 and the goal is at the root, so
    # the lift takes its limit π/2 instead of atan2(0, 0).
    L = np.minimum(np.maximum(dist, np.maximum(np.abs(l12), _TINY_M)), hi)
    reached = np.abs(dist - L) <= REACH_TOL_M
    # 16·area² of the (L1, L2, L) triangle as a product of differences of the inputs (each
    # factor ≥ 0 after the clamp, and accurate when small: the near-straight / folded limits).
    area4 = np.sqrt(np.maximum((hi + L) * (hi - L) * (L + l12) * (L - l12), 0.0))
    lsq, l1sq, l2sq = L * L, l1 * l1, l2 * l2
    lift = np.arctan2(area4, l1sq + lsq - l2sq)           # = arccos((L1² + L² − L2²) / (2·L1·L))
    bend_eff = np.arctan2(area4, l1sq + l2sq - lsq) - np.pi   # = arccos((L1² + L2² − L²) / (2·L1·L2)) − π
    a_eff = lift + bend_eff        # direction of middle joint → end, from d towards e
    a_link2 = a_eff - end_angle    # direction of link 2's axis (the foot centre is off it by δ)

    # Where the middle joint sits on its circle.
    e = np.cos(swivel)[..., None] * u + np.sin(swivel)[..., None] * w

    # Aim: azimuth and polar angle of d from the rest axis −z. The raw swivel is whatever puts
    # link 1's +y (the lift side) on e, so the chain reproduces e exactly, also where the
    # azimuth is undefined (d along ±z: atan2(0, 0) = 0 is as good as any).
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    aim_z = np.arctan2(-dy, -dx)
    ca, sa = np.cos(aim_z), np.sin(aim_z)
    rho = np.hypot(dx, dy)
    ex, ey, ez = e[..., 0], e[..., 1], e[..., 2]
    e_bx = (ex * ca + ey * sa) * -dz - ez * rho        # e · (Rz(aim_z)·Ry(aim_y)) x column
    e_by = ey * ca - ex * sa                           # e · … y column

    angles = np.empty(dist.shape + (5,))
    angles[..., 0] = aim_z
    angles[..., 1] = np.arctan2(rho, -dz)
    angles[..., 2] = np.arctan2(-e_bx, e_by)
    angles[..., 3] = lift
    angles[..., 4] = bend_eff - end_angle

    mid = (l1 * np.cos(lift))[..., None] * d + (l1 * np.sin(lift))[..., None] * e
    wrist = mid + (wrist_len * np.cos(a_link2))[..., None] * d + (wrist_len * np.sin(a_link2))[..., None] * e
    end = mid + (l2 * np.cos(a_eff))[..., None] * d + (l2 * np.sin(a_eff))[..., None] * e
    return angles, mid, wrist, end, reached


def solve_limbs(roots_m: np.ndarray, goals_m: np.ndarray, l1_m: np.ndarray, l2_m: np.ndarray,
                swivels_rad: np.ndarray, references: np.ndarray, *, senses: np.ndarray | float = 1.0,
                frames: np.ndarray | None = None, end_angle_rad: np.ndarray | float = 0.0,
                wrist_m: np.ndarray | None = None) -> LimbSolution:
    """Two-link limbs, all at once: roots …×3 and goals …×3 (world m) → angles and joint positions.

    l1_m, l2_m: … link lengths (L2 = middle joint → end point). swivels_rad: … swivel φ from the
    reference. references: …×3 root-frame vectors whose part across the root → goal direction d is
    the swivel's zero (where one is parallel to d the zero falls back to a fixed axis ⟂ d);
    senses: … ±1, φ turns right-handed about sense·d. frames: 3×3 or …×3×3 world ← root
    rotations (None = the world axes). end_angle_rad: … fixed angle of the end point off link 2's
    axis (0 for a hand on the forearm's axis; `BodyDims.end_angle_rad`). wrist_m: … distance
    middle joint → wrist / ankle along link 2 (default L2). Leading shapes broadcast.
    """
    roots_m = np.asarray(roots_m, dtype=np.float64)
    d, dist = _directions(_to_root(np.asarray(goals_m, dtype=np.float64) - roots_m, frames))
    l1 = np.asarray(l1_m, dtype=np.float64)
    l2 = np.asarray(l2_m, dtype=np.float64)
    u = _perp_unit(np.asarray(references, dtype=np.float64), d)
    w = np.asarray(senses, dtype=np.float64)[..., None] * _cross(d, u)
    shape = dist.shape
    l1, l2 = np.broadcast_to(l1, shape), np.broadcast_to(l2, shape)
    wl = l2 if wrist_m is None else np.broadcast_to(np.asarray(wrist_m, dtype=np.float64), shape)
    angles, mid, wrist, end, reached = _solve_root(d, dist, l1, l2, np.broadcast_to(np.asarray(swivels_rad, float), shape),
                                                   u, w, np.asarray(end_angle_rad, dtype=np.float64), wl)
    return LimbSolution(angles_rad=angles, mids_m=roots_m + _to_world(mid, frames),
                        wrists_m=roots_m + _to_world(wrist, frames), ends_m=roots_m + _to_world(end, frames),
                        directions=_to_world(d, frames), distances_m=dist, reached=reached)


def measure_swivels(roots_m: np.ndarray, mids_m: np.ndarray, goals_m: np.ndarray, config: IKConfig,
                    frames: np.ndarray | None = None, limb: int | None = None) -> np.ndarray:
    """The swivel φ (radians) that puts each elbow / knee where `mids_m` has it.

    roots_m, mids_m, goals_m: …×4×3 world, limbs in LIMB_NAMES order (or …×3 of one `limb`);
    frames: torso frames, world ← torso, 3×3 or one per leading index (…×3×3, without the limb
    axis); None = world axes. The inverse of the swivel in `solve`: the IK with these swivels (and
    L1, L2) rebuilds the elbow exactly when |root → mid| = L1 and |mid → goal| = L2, and otherwise
    puts it at the point of its circle nearest to `mids_m` (the circle is centred on the root →
    goal axis, so that point is along the elbow's offset from the axis). Where the elbow is on the
    axis (a straight limb) any φ fits and the result is arbitrary but finite.
    """
    roots_m = np.asarray(roots_m, dtype=np.float64)
    f = None if frames is None else np.asarray(frames, dtype=np.float64)
    if f is not None and limb is None and f.ndim >= 3:
        f = f[..., None, :, :]
    d, _ = _directions(_to_root(np.asarray(goals_m, dtype=np.float64) - roots_m, f))
    p = _to_root(np.asarray(mids_m, dtype=np.float64) - roots_m, f)
    u, w = swivel_zero(d, config, limb)
    return np.arctan2(_dot(p, w), _dot(p, u))


# -- the whole body ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class IKResult:
    """The body fitted to one frame's blobs.

    pose: the 23 angles and the translation. joints_m: 19×3 world (host.body.JOINT_NAMES).
    reached: 4 bool per limb (LIMB_NAMES), the hand / foot centre is on its blob. goal_distances_m:
    4, root → goal distances before clamping (arms: to the hand blob; legs: to the ankle goal, the
    foot blob minus the flat foot's offset). swivels_rad: 4, the swivel φ used (the continuous
    form, not the Pose's raw chain angle). dims: the subject's dims it was fitted with.
    """

    pose: Pose
    joints_m: np.ndarray
    reached: np.ndarray
    goal_distances_m: np.ndarray
    swivels_rad: np.ndarray
    dims: BodyDims | None = None

    def joint(self, name: str) -> np.ndarray:
        return self.joints_m[JOINT_NAMES.index(name)]


def _torso_rows(head_m, torso_m, heading_rad: float) -> tuple[tuple, float, float]:
    """`torso_frame` as three row tuples (world ← torso), tilt_y, tilt_x: the scalar code's form."""
    ax, ay, az = (float(head_m[0] - torso_m[0]), float(head_m[1] - torso_m[1]), float(head_m[2] - torso_m[2]))
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if n > _TINY_M:
        ax, ay, az = ax / n, ay / n, az / n
    else:
        ax, ay, az = 0.0, 0.0, 1.0
    h = math.hypot(ax, az)
    tilt_x = math.atan2(-ay, h)
    tilt_y = math.atan2(ax, az) if h > _TINY_DIR else 0.0
    cy, sy = math.cos(tilt_y), math.sin(tilt_y)
    cx, sx = math.cos(tilt_x), math.sin(tilt_x)
    cp, sp = math.cos(heading_rad), math.sin(heading_rad)
    # Ry·Rx, then ·Rz(pan).
    m = ((cy, sy * sx, sy * cx), (0.0, cx, -sx), (-sy, cy * sx, cy * cx))
    return tuple((row[0] * cp + row[1] * sp, -row[0] * sp + row[1] * cp, row[2]) for row in m), tilt_y, tilt_x


def torso_frame(head_m: np.ndarray, torso_m: np.ndarray, heading_rad: float) -> tuple[np.ndarray, float, float]:
    """World ← torso rotation with +z along head − torso (3 each, world m) and pan `heading_rad`.

    Returns (3×3, tilt_y, tilt_x). Scalar math: for one 3×3 it is several times faster than numpy.
    """
    rows, tilt_y, tilt_x = _torso_rows(head_m, torso_m, heading_rad)
    return np.array(rows), tilt_y, tilt_x


def solve(blobs_m: np.ndarray, dims: BodyDims, config: IKConfig = IKConfig(),
          swivels_rad: np.ndarray | None = None, heading_rad: float | None = None,
          feet_dirs: tuple | None = None) -> IKResult:
    """Fit the body to six blob centres (6×3 world m, BLOB_NAMES order).

    swivels_rad: optional 4 per-frame swivels (LIMB_NAMES order) overriding config.swivels_rad,
    e.g. from a learned direction → swivel map. heading_rad: the frame's pan (`host.heading`)
    overriding config.heading_rad. feet_dirs: optional (left, right), each None or a foot's toe
    direction (a world unit 3-vector, `host.feet.foot_axis`): that ankle is its foot blob less
    the foot's offset along the foot instead of along the heading, and the result's foot point
    stays on the blob (the Pose has no foot angles: `forward_kinematics` puts its feet along the
    heading). Never NaN for finite blobs.

    Scalar Python over the four limbs, the same steps as `solve_limbs`' vectorised ones
    (`_directions`, `swivel_zero`, `_solve_root`; tests/test_ik.py checks that they agree): for
    4×3 numbers numpy's per-call cost was most of the time, and this runs on every pose.
    """
    heading = config.heading_rad if heading_rad is None else float(heading_rad)
    blobs_m = np.asarray(blobs_m, dtype=np.float64)
    if blobs_m.shape != (len(BLOB_NAMES), 3):
        raise ValueError(f"blobs_m must be {len(BLOB_NAMES)}×3 (BLOB_NAMES order), got shape {blobs_m.shape}")
    b = blobs_m.tolist()
    t = b[TORSO_BLOB]
    (r0, r1, r2), tilt_y, tilt_x = _torso_rows(b[HEAD_BLOB], t, heading)
    link1, link2, end_angle, wrist_len, offsets, (fx, fy, fz) = dims.ik_lists
    ch, sh = math.cos(heading), math.sin(heading)
    flat = (ch * fx - sh * fy, sh * fx + ch * fy, fz)   # ankle → flat foot centre, world (rot_z(heading))
    feet = [flat, flat]
    if feet_dirs is not None:
        for i, e in enumerate(feet_dirs):
            if e is not None:
                feet[i] = _foot_offset(e, fx, fy, fz, flat)
    tx, ty, tz = t
    roots, d, dist = [], [], []
    for k in range(4):
        ox, oy, oz = offsets[k]
        root = (tx + r0[0] * ox + r0[1] * oy + r0[2] * oz, ty + r1[0] * ox + r1[1] * oy + r1[2] * oz,
                tz + r2[0] * ox + r2[1] * oy + r2[2] * oz)
        goal = b[1 + k]
        vx, vy, vz = goal[0] - root[0], goal[1] - root[1], goal[2] - root[2]
        if k >= 2:                        # the legs reach for the ankles
            foot = feet[k - 2]
            vx, vy, vz = vx - foot[0], vy - foot[1], vz - foot[2]
        gx = r0[0] * vx + r1[0] * vy + r2[0] * vz          # root frame (the rows' columns are the torso axes)
        gy = r0[1] * vx + r1[1] * vy + r2[1] * vz
        gz = r0[2] * vx + r1[2] * vy + r2[2] * vz
        n = math.sqrt(gx * gx + gy * gy + gz * gz)
        roots.append(root)
        dist.append(n)
        d.append((gx / n, gy / n, gz / n) if n > _TINY_M else (0.0, 0.0, -1.0))
    u, w = _swivel_zero_lists(d, config)
    if swivels_rad is None and config.model is not None:
        sw = config.model.predict(np.array(d), np.array([n / (a + c) for n, a, c in zip(dist, link1, link2)]))
    else:
        sw = config.swivels if swivels_rad is None else np.asarray(swivels_rad, dtype=np.float64)
    if sw.shape != (4,):
        raise ValueError(f"swivels_rad must be 4 angles (LIMB_NAMES order), got shape {sw.shape}")
    angles, mids, wrists, ends, reached = [], [], [], [], []
    for k, phi in enumerate(sw.tolist()):
        a, mid, wrist, end, ok = _solve_limb(d[k], dist[k], link1[k], link2[k], phi, u[k], w[k], end_angle[k],
                                             wrist_len[k])
        angles.append(a)
        reached.append(ok)
        root = roots[k]
        for rel, out in ((mid, mids), (wrist, wrists), (end, ends)):
            out.append((root[0] + r0[0] * rel[0] + r0[1] * rel[1] + r0[2] * rel[2],
                        root[1] + r1[0] * rel[0] + r1[1] * rel[1] + r1[2] * rel[2],
                        root[2] + r2[0] * rel[0] + r2[1] * rel[1] + r2[2] * rel[2]))
    for k in (2, 3):
        e, foot = ends[k], feet[k - 2]
        ends[k] = (e[0] + foot[0], e[1] + foot[1], e[2] + foot[2])
    up = (r0[2], r1[2], r2[2])
    neck, head = dims.neck_m, dims.head_above_torso_m
    joints = np.array([t, (tx + up[0] * neck, ty + up[1] * neck, tz + up[2] * neck),
                       (tx + up[0] * head, ty + up[1] * head, tz + up[2] * head)] + roots + mids + wrists + ends)
    pose = Pose.trusted(np.array(t), np.array([tilt_y, tilt_x, heading]), np.array(angles))
    return IKResult(pose=pose, joints_m=joints, reached=np.array(reached), goal_distances_m=np.array(dist),
                    swivels_rad=sw, dims=dims)


def _foot_offset(e, fx: float, fy: float, fz: float, flat: tuple) -> tuple:
    """Ankle → foot centre (world) for a foot whose toes point along the unit `e`: the model's
    offset (fx across, fy forward, fz up, `BodyDims.foot_offset_m`) in the foot's own frame,
    forward = e, up = world +z made ⟂ e, across = forward × up. `flat` (the heading's) for a foot
    pointing straight up or down, whose "up" is undefined."""
    ex, ey, ez = (float(c) for c in e)
    n = math.sqrt(ex * ex + ey * ey + ez * ez)
    if not n > 0.0 or not math.isfinite(n):
        return flat
    ex, ey, ez = ex / n, ey / n, ez / n
    ux, uy, uz = -ez * ex, -ez * ey, 1.0 - ez * ez               # z − (z·e) e
    m = math.sqrt(ux * ux + uy * uy + uz * uz)
    if m < 1e-3:
        return flat
    ux, uy, uz = ux / m, uy / m, uz / m
    rx, ry, rz = ey * uz - ez * uy, ez * ux - ex * uz, ex * uy - ey * ux     # e × up: the foot's right
    return (fx * rx + fy * ex + fz * ux, fx * ry + fy * ey + fz * uy, fx * rz + fy * ez + fz * uz)


def _swivel_zero_lists(d: list, config: IKConfig) -> tuple[list, list]:
    """`swivel_zero` for the four limbs' directions as lists of 3-tuples: (u, w) the same way."""
    d0s, u0s, w0s, senses = config.anchor_lists
    opcs = [1.0 + a[0] * v[0] + a[1] * v[1] + a[2] * v[2] for a, v in zip(d0s, d)]
    # As `swivel_zero`: in the singular cap u is only projected, and then every w is built from u.
    singular = min(opcs) <= _SINGULAR
    u, w = [], []
    for a, v, u0, w0, opc in zip(d0s, d, u0s, w0s, opcs):
        if opc <= _SINGULAR:
            u.append(tuple(_perp_unit(np.array(u0), np.array(v)).tolist()))
            continue
        s0, s1, s2 = a[0] + v[0], a[1] + v[1], a[2] + v[2]
        k = (u0[0] * v[0] + u0[1] * v[1] + u0[2] * v[2]) / opc
        u.append((u0[0] - s0 * k, u0[1] - s1 * k, u0[2] - s2 * k))
        if not singular:
            k = (w0[0] * v[0] + w0[1] * v[1] + w0[2] * v[2]) / opc
            w.append((w0[0] - s0 * k, w0[1] - s1 * k, w0[2] - s2 * k))
    if singular:
        w = [(s * (v[1] * q[2] - v[2] * q[1]), s * (v[2] * q[0] - v[0] * q[2]), s * (v[0] * q[1] - v[1] * q[0]))
             for v, q, s in zip(d, u, senses)]
    return u, w


def _solve_limb(d, dist: float, l1: float, l2: float, swivel: float, u, w, end_angle: float, wrist_len: float):
    """`_solve_root` for one limb, scalar: (5 angles, mid, wrist, end as 3-tuples in the root
    frame from the root, reached)."""
    l12 = l1 - l2
    hi = l1 + l2
    L = min(max(dist, max(abs(l12), _TINY_M)), hi)
    reached = abs(dist - L) <= REACH_TOL_M
    area4 = math.sqrt(max((hi + L) * (hi - L) * (L + l12) * (L - l12), 0.0))
    lsq, l1sq, l2sq = L * L, l1 * l1, l2 * l2
    lift = math.atan2(area4, l1sq + lsq - l2sq)
    bend_eff = math.atan2(area4, l1sq + l2sq - lsq) - math.pi
    a_eff = lift + bend_eff
    a_link2 = a_eff - end_angle
    cs, sn = math.cos(swivel), math.sin(swivel)
    ex, ey, ez = cs * u[0] + sn * w[0], cs * u[1] + sn * w[1], cs * u[2] + sn * w[2]
    dx, dy, dz = d
    aim_z = math.atan2(-dy, -dx)
    ca, sa = math.cos(aim_z), math.sin(aim_z)
    rho = math.hypot(dx, dy)
    e_bx = (ex * ca + ey * sa) * -dz - ez * rho
    e_by = ey * ca - ex * sa
    angles = (aim_z, math.atan2(rho, -dz), math.atan2(-e_bx, e_by), lift, bend_eff - end_angle)
    c1, s1 = l1 * math.cos(lift), l1 * math.sin(lift)
    mid = (c1 * dx + s1 * ex, c1 * dy + s1 * ey, c1 * dz + s1 * ez)
    c2, s2 = wrist_len * math.cos(a_link2), wrist_len * math.sin(a_link2)
    wrist = (mid[0] + c2 * dx + s2 * ex, mid[1] + c2 * dy + s2 * ey, mid[2] + c2 * dz + s2 * ez)
    c3, s3 = l2 * math.cos(a_eff), l2 * math.sin(a_eff)
    end = (mid[0] + c3 * dx + s3 * ex, mid[1] + c3 * dy + s3 * ey, mid[2] + c3 * dz + s3 * ez)
    return angles, mid, wrist, end, reached

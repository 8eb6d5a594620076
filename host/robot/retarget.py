# SPDX-License-Identifier: MIT
"""Relaying the captured body to a servo humanoid: robot profiles, retargeting, limits, safety.

Everything here is pure: functions of their arguments and clock-driven state machines that are
handed the time (`now_ns`), so tests drive them with a FakeClock. The thread that feeds a real bus
is `host.robot.link`; the bytes are `hal.servo`'s.

Angle conventions
-----------------
Angles are radians in code and degrees in profiles (keys end in ``_deg``, speeds in ``_dps``).
A **source** is an angle of the captured body, computed per pose by `body_angles`:

* the 23 raw angles of the model (`host.body.ANGLE_NAMES`): ``torso.tilt_y``, ``torso.tilt_x``,
  ``torso.pan``, ``left_arm.aim_z`` … ``right_leg.bend``;
* derived anatomical angles (``SIDE`` = left | right), computed from the link directions the raw
  chain produces, in the torso frame (x = the subject's right, y = forward, z = up). They are
  side-symmetric: the same number means the same movement on either side, so a mirrored robot
  needs no per-side formula, only the servo's ``sign``:

  ==========================  ===============================================================
  ``SIDE_shoulder_flexion``    upper arm raised forward (0 hanging, 90° horizontal forward, 180°
                               overhead, −90…270°: the cut is straight back, where no shoulder
                               goes). Decomposition Rx(flexion)·Ry(∓abduction): the pitch-
                               then-roll shoulder of OP/Bioloid/RC humanoids; gimbal-singular at
                               90° abduction, where the flexion is undefined and may jump (the
                               filter and the velocity limit bound what the servo sees).
  ``SIDE_shoulder_abduction``  upper arm raised sideways, away from the body (−90…90°; beyond
                               90° it is overhead: flexion 180° and abduction falling again)
  ``SIDE_shoulder_rotation``   humeral rotation about the upper arm, internal (forearm towards
                               the belly) positive, in that pitch-roll frame; faded to 0 as the
                               elbow straightens below 20° (a straight arm shows no rotation)
  ``SIDE_elbow_flexion``       −bend: 0 straight, positive flexed
  ``SIDE_hip_flexion``         thigh forward (0 standing, −90…270°). Decomposition
                               Ry(∓abduction)·Rx(flexion): the roll-then-pitch hip of the same
                               robots, on the branch with |abduction| ≤ 90°
  ``SIDE_hip_abduction``       thigh sideways, away from the midline
  ``SIDE_hip_rotation``        femoral rotation, internal positive (the shin of a bent knee
                               swinging outwards); faded below 20° of knee flexion
  ``SIDE_knee_flexion``        −bend: 0 straight, positive flexed
  ``SIDE_ankle_flexion``       dorsiflexion that keeps the sole parallel to the torso's
                               horizontal: knee_flexion − hip_flexion (the model's feet are flat)
  ``SIDE_ankle_inversion``     roll that keeps the sole flat: = hip_abduction
  ``torso_flexion``            forward lean of the body axis, seen from the torso (world up in
                               the torso frame); ``torso_lateral`` lean to the subject's right;
                               ``torso_pan`` the heading (the IK's constant, not measured)
  ==========================  ===============================================================

* ``fixed``: no source; the servo holds its ``safe_deg``.

A servo's angle q is measured from its centre position in its own positive direction (raw units
increase with q), so q, ``offset_deg``, ``min_deg``, ``max_deg`` and ``safe_deg`` all live in the
servo's frame. Retargeting (robot.md §7.2) per servo j fed by source angle θ:

    q_j     = offset_j + sign_j · scale_j · (θ − human_zero_j)     sign ±1, 0 < scale ≤ 1
    units_j = round(centre_j + q_j · units_per_rad_j)

Leg servos follow only with ``follow_legs = true``; by default they hold their ``safe_deg`` (a
stance): mirroring a standing operator's hips and knees onto a humanoid with no balance controller
tips it over (§7.2). ``mirror = true`` is for an operator facing the robot: the robot moves like
their mirror image (left and right sources swapped; ``torso_lateral``, ``torso_pan``,
``torso.tilt_y`` and ``torso.pan`` negated); it needs derived limb sources (raw limb angles have no
side-free meaning).

Profile schema (TOML; deploy/robots/*.toml are worked examples)
---------------------------------------------------------------
Top level: ``name`` (text), ``protocol`` (dynamixel2 | dynamixel1 | maestro | ssc32),
``baudrate`` (int), ``rate_hz`` (command frames per second, default 50), ``mirror`` (false),
``follow_legs`` (false).
``[units]``: ``model`` (text), ``centre`` (raw units at q = 0), ``units_per_rad`` (> 0),
``raw_min``/``raw_max`` (the servo's raw range); each servo may override ``centre`` and
``units_per_rad``.
``[safety]`` (all optional): ``hold_after_ms`` (250: a pose older than this → HOLD),
``safe_pose_after_ms`` (3000: → SAFE_POSE), ``ramp_speed_dps`` (30: start-up and re-engage),
``safe_speed_dps`` (20: moves to the safe pose), ``min_move_ms`` (500: the shortest blend),
``park_hold_ms`` (500: shutdown's hold before parking), ``max_step_ms`` (100: the largest dt the
velocity limit accepts), ``settle_deg`` (1: "reached"), ``max_accel_dps2`` (3000: how fast a
servo's commanded speed may change, °/s²).
``[filter]`` (optional): the 1€ filter on the servo angles, ``min_cutoff`` (Hz), ``beta`` (per
rad/s), ``d_cutoff`` (Hz).
``[[servos]]``, one table per servo: ``name``, ``id`` (or ``channel`` for Maestro / SSC-32),
``source``, ``sign`` (±1), ``scale`` (0 < s ≤ 1, default 1), ``offset_deg`` (0), ``min_deg``,
``max_deg``, ``max_speed_dps``, ``safe_deg``, ``human_zero_deg`` (0: the source's value in the
operator's calibration pose).

An invalid profile raises `hal.errors.ConfigError` with one line naming the file and the key:
``robot profile deploy/robots/x.toml: servos[3].max_deg: must be > min_deg (10 <= 20)``.

Command shaping (every tick, per servo; robot.md §7.1.4)
--------------------------------------------------------
clamp to [min, max] → velocity limit against the *last commanded* value with the tick's explicit
dt (capped at ``max_step_ms``) → acceleration limit: the commanded speed changes by at most
``max_accel_dps2``·dt per tick and is at most the speed from which it can still stop at the goal
(`_stopping_speed`), so the servo brakes in time and a still goal is reached without overshoot
(robot.md's |Δq − Δq_prev| ≤ a·dt²: a jerk in the stream or a lost pose re-found becomes a
smooth start and stop) → a non-finite result is rejected (the servo holds). ESTOP is exempt: it
freezes at once.

The safety state machine (`Governor`)
-------------------------------------
::

    DISARMED ──arm(start)──► HOLD                  (holds `start`: the read-back, or the safe pose)
    HOLD, SAFE_POSE ──fresh pose──► RAMPING ──blend done──► ENGAGED
    RAMPING, ENGAGED ──no fresh pose──► HOLD        (freeze at the last command)
    HOLD ──no fresh pose for safe_pose_after──► SAFE_POSE   (slow move to the safe pose; stays)
    any armed state ──estop──► ESTOP (frozen at the last command, poses ignored) ──release──► HOLD
    HOLD, RAMPING, ENGAGED, SAFE_POSE ──shutdown──► STOPPING (holds park_hold) ──► PARKING (slow
        move to the safe pose) ──reached──► PARKED (holds it; torque may go off here only, if asked)
    any state ──disarm (the link lost its bus)──► DISARMED

* ENGAGED follows the filtered target at each servo's ``max_speed_dps``; every other state moves
  at most at min(max speed, ramp or safe speed), so even an out-of-range start is pulled in slowly.
* RAMPING blends linearly from where the robot was commanded to the live target over
  max(min_move, largest distance / ramp_speed): start-up begins at the read-back position (or,
  where the bus cannot read back, at the safe pose: the caller decides), and a re-acquired pose is
  never jumped to.
* "Fresh" means the newest accepted target's capture time is at most ``hold_after_ms`` old. The
  time without a fresh pose that SAFE_POSE waits for counts from that capture time, or from `arm`
  if that is later (a re-armed link holds first).
* Torque is never dropped by this module: `Command.torque_off` is True only in PARKED after a
  shutdown that asked for it, when the commanded pose is the safe pose.
"""

from __future__ import annotations

import collections
import enum
import math
import importlib.resources
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from hal.config import from_table
from hal.errors import ConfigError
from hal.servo.units import ServoUnits  # the profile's [units] table: one type with the hal's
from host.body import ANGLE_NAMES, LIMB_SIDE, Pose
from host.filters import OneEuroConfig, OneEuroFilter

__all__ = [
    "DERIVED_NAMES", "PROTOCOLS", "SOURCE_NAMES", "Command", "FilterSettings", "Governor", "RobotProfile",
    "Retargeter", "SafetyConfig", "SafetyState", "ServoSpec", "ServoUnits", "body_angles", "load_profile",
]

# -- sources --------------------------------------------------------------------------------------

_SIDES = ("left", "right")
_ARM_DERIVED = ("shoulder_flexion", "shoulder_abduction", "shoulder_rotation", "elbow_flexion")
_LEG_DERIVED = ("hip_flexion", "hip_abduction", "hip_rotation", "knee_flexion", "ankle_flexion", "ankle_inversion")
_TORSO_DERIVED = ("torso_flexion", "torso_lateral", "torso_pan")

DERIVED_NAMES: tuple[str, ...] = (
    tuple(f"{side}_{n}" for side in _SIDES for n in _ARM_DERIVED)
    + tuple(f"{side}_{n}" for side in _SIDES for n in _LEG_DERIVED)
    + _TORSO_DERIVED)
"""The derived angles (module docstring), in `body_angles` order after the 23 raw ones."""

SOURCE_NAMES: tuple[str, ...] = ANGLE_NAMES + DERIVED_NAMES
"""Every source a servo can follow, in `body_angles` order ("fixed" is not among them)."""

FIXED = "fixed"

_FADE_SIN = math.sin(math.radians(20.0))   # below this flexion the rotation fades to 0
_HALF_PI = math.pi / 2


def _source_part(name: str) -> str:
    """"arm", "leg" or "torso": what a source moves (for follow_legs and the tracking gate)."""
    if name.startswith("torso"):
        return "torso"
    if "_arm." in name or any(name.endswith(n) for n in _ARM_DERIVED):
        return "arm"
    return "leg"


def _mirrored(name: str) -> tuple[str, float]:
    """(source, factor) that a mirror image of the operator gives `name`."""
    if name.startswith("left_"):
        return "right_" + name[5:], 1.0
    if name.startswith("right_"):
        return "left_" + name[6:], 1.0
    if name in ("torso_lateral", "torso_pan", "torso.tilt_y", "torso.pan"):
        return name, -1.0
    return name, 1.0


def _direction(aim_z: float, aim_y: float, swivel: float, lift: float) -> tuple[float, float, float]:
    """−Rz(aim_z)·Ry(aim_y)·Rz(swivel)·Rx(lift)·e_z: where a link hangs, torso frame. Link 2 is
    the same with lift + bend (Rx(lift)·Rx(bend) = Rx(lift + bend)). Scalar math: for 4 limbs it
    is some twenty times faster than numpy's 3×3 products (the relay's per-pose budget)."""
    sl, cl = math.sin(lift), math.cos(lift)
    ss, cs = math.sin(swivel), math.cos(swivel)
    x, y, z = ss * sl, -cs * sl, cl
    sa, ca = math.sin(aim_y), math.cos(aim_y)
    x, z = ca * x + sa * z, -sa * x + ca * z
    sz, cz = math.sin(aim_z), math.cos(aim_z)
    x, y = cz * x - sz * y, sz * x + cz * y
    return -x, -y, -z


def body_angles(pose: Pose) -> np.ndarray:
    """All sources of one pose: 23 raw + 23 derived angles, radians, in SOURCE_NAMES order."""
    out = np.empty(len(SOURCE_NAMES))
    out[:3] = pose.torso_rad
    out[3:23] = pose.limbs_rad.ravel()
    derived: list[float] = []
    legs: list[float] = []
    for i, (aim_z, aim_y, swivel, lift, bend) in enumerate(pose.limbs_rad.tolist()):
        side = LIMB_SIDE[i]
        d1 = _direction(aim_z, aim_y, swivel, lift)          # upper arm / thigh
        d2 = _direction(aim_z, aim_y, swivel, lift + bend)   # forearm / shin
        flexed = -bend                                       # elbow / knee: 0 straight, > 0 flexed
        fade = min(1.0, abs(math.sin(flexed)) / _FADE_SIN)
        if i < 2:
            # d1 = Rx(p)·Ry(−s·a)·(0,0,−1) = (s·sin a, sin p·cos a, −cos p·cos a)
            abd = math.asin(max(-1.0, min(1.0, side * d1[0])))
            flex = math.atan2(d1[1], -d1[2])
            if flex < -_HALF_PI:
                flex += 2.0 * math.pi   # overhead and on over the top is > 180°, not a jump to −180°
            # the forearm in that frame: f = Ry(s·a)·Rx(−p)·d2
            cp, sp = math.cos(flex), math.sin(flex)
            x, y, z = d2[0], cp * d2[1] + sp * d2[2], -sp * d2[1] + cp * d2[2]
            ca, sa = math.cos(side * abd), math.sin(side * abd)
            rot = side * math.atan2(-(ca * x + sa * z), y) * fade
            derived += (flex, abd, rot, flexed)
        else:
            # d1 = Ry(−s·a)·Rx(p)·(0,0,−1) = (s·cos p·sin a, sin p, −cos p·cos a)
            flex = math.asin(max(-1.0, min(1.0, d1[1])))
            abd = math.atan2(side * d1[0], -d1[2])
            if abs(abd) > _HALF_PI:
                # The thigh above the horizontal: the same direction is (π − flex, abd ∓ π); take
                # the branch with the smaller abduction (a knee lifted high is flexion > 90°).
                flex, abd = math.pi - flex, abd - math.copysign(math.pi, abd)
            # the shin in that frame: h = Rx(−p)·Ry(s·a)·d2
            ca, sa = math.cos(side * abd), math.sin(side * abd)
            x, y, z = ca * d2[0] + sa * d2[2], d2[1], -sa * d2[0] + ca * d2[2]
            cp, sp = math.cos(flex), math.sin(flex)
            rot = side * math.atan2(x, -(cp * y + sp * z)) * fade
            legs += (flex, abd, rot, flexed, flexed - flex, abd)
    # Torso: world up seen from the torso frame (so the lean is the body's, whatever the pan).
    ty, tx, pan = pose.torso_rad.tolist()
    cy, sy, cx, sx = math.cos(ty), math.sin(ty), math.cos(tx), math.sin(tx)
    cp, sp = math.cos(pan), math.sin(pan)
    # up = (Ry·Rx·Rz)^T e_z = Rz^T Rx^T Ry^T e_z; Ry^T e_z = (−sy, 0, cy).
    ux0, uy0, uz0 = -sy, cy * sx, cy * cx                 # after Rx^T
    ux, uy, uz = cp * ux0 + sp * uy0, -sp * ux0 + cp * uy0, uz0
    out[23:] = derived + legs + [math.atan2(-uy, uz), math.atan2(-ux, uz), pan]
    return out


# -- the profile ----------------------------------------------------------------------------------

PROTOCOLS: Mapping[str, dict[str, Any]] = {
    # id range, whether the bus reports where the servo *is* (not only what it was told).
    "dynamixel2": {"ids": (0, 252), "readback": True, "what": "ROBOTIS Dynamixel Protocol 2.0 (X series)"},
    "dynamixel1": {"ids": (0, 253), "readback": True, "what": "ROBOTIS Dynamixel Protocol 1.0 (AX/RX/MX)"},
    "maestro": {"ids": (0, 23), "readback": False, "what": "Pololu Maestro (channels; commanded positions only)"},
    "ssc32": {"ids": (0, 31), "readback": False, "what": "Lynxmotion SSC-32 (channels; commanded positions only)"},
}


def _bad(key: str, why: str) -> ConfigError:
    return ConfigError(f"{key}: {why}")


def _number(obj: Any, key: str, *, positive: bool = False, nonneg: bool = False) -> float:
    v = getattr(obj, key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _bad(key, f"must be a finite number, not {v!r}")
    if positive and not v > 0:
        raise _bad(key, f"must be > 0, not {v!r}")
    if nonneg and v < 0:
        raise _bad(key, f"must be >= 0, not {v!r}")
    return float(v)


def _integer(obj: Any, key: str, lo: int, hi: int) -> int:
    v = getattr(obj, key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad(key, f"must be an integer, not {v!r}")
    if not lo <= v <= hi:
        raise _bad(key, f"must be {lo}..{hi}, not {v}")
    return v


def _text(obj: Any, key: str) -> str:
    v = getattr(obj, key)
    if not isinstance(v, str) or not v.strip():
        raise _bad(key, f"must be a non-empty string, not {v!r}")
    return v


@dataclass(frozen=True)
class ServoSpec:
    """One servo of a profile (module docstring: keys, units, the retargeting formula)."""

    name: str
    id: int
    source: str
    min_deg: float
    max_deg: float
    max_speed_dps: float
    safe_deg: float
    sign: float = 1.0
    scale: float = 1.0
    offset_deg: float = 0.0
    human_zero_deg: float = 0.0
    centre: float | None = None
    units_per_rad: float | None = None

    def __post_init__(self) -> None:
        _text(self, "name")
        _integer(self, "id", 0, 253)
        _text(self, "source")
        if self.source != FIXED and self.source not in SOURCE_NAMES:
            raise _bad("source", f"unknown angle {self.source!r}; use {FIXED!r}, a model angle (e.g. left_arm.lift) "
                                 f"or a derived one: {', '.join(DERIVED_NAMES)}")
        for key in ("min_deg", "max_deg", "safe_deg", "offset_deg", "human_zero_deg"):
            _number(self, key)
        if not self.max_deg > self.min_deg:
            raise _bad("max_deg", f"must be > min_deg ({self.max_deg:g} <= {self.min_deg:g})")
        if not self.min_deg <= self.safe_deg <= self.max_deg:
            raise _bad("safe_deg", f"must lie in min_deg..max_deg ({self.min_deg:g}..{self.max_deg:g}), "
                                   f"not {self.safe_deg:g}")
        if self.max_deg - self.min_deg > 360:
            raise _bad("max_deg", "the range min_deg..max_deg must not exceed one turn (360°)")
        speed = _number(self, "max_speed_dps", positive=True)
        if speed > 1000:
            raise _bad("max_speed_dps", f"{speed:g} °/s is beyond any hobby servo (at most 1000)")
        if _number(self, "sign") not in (1.0, -1.0):
            raise _bad("sign", f"must be 1 or -1, not {self.sign!r}")
        if not 0 < _number(self, "scale") <= 1:
            raise _bad("scale", f"must be in (0, 1] (the robot moves at most as far as the operator), "
                                f"not {self.scale!r}")
        if self.centre is not None:
            _number(self, "centre")
        if self.units_per_rad is not None:
            _number(self, "units_per_rad", positive=True)

    @property
    def part(self) -> str:
        return "none" if self.source == FIXED else _source_part(self.source)


@dataclass(frozen=True)
class SafetyConfig:
    """The ``[safety]`` table (module docstring)."""

    hold_after_ms: float = 250.0
    safe_pose_after_ms: float = 3000.0
    ramp_speed_dps: float = 30.0
    safe_speed_dps: float = 20.0
    min_move_ms: float = 500.0
    park_hold_ms: float = 500.0
    max_step_ms: float = 100.0
    settle_deg: float = 1.0
    max_accel_dps2: float = 3000.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _number(self, f.name, positive=f.name != "park_hold_ms", nonneg=True)
        if not self.safe_pose_after_ms > self.hold_after_ms:
            raise _bad("safe_pose_after_ms", f"must be > hold_after_ms ({self.safe_pose_after_ms:g} <= "
                                             f"{self.hold_after_ms:g})")


@dataclass(frozen=True)
class FilterSettings:
    """The ``[filter]`` table: the 1€ filter on the servo angles (radians)."""

    min_cutoff: float = 1.5
    beta: float = 0.3
    d_cutoff: float = 1.0

    def __post_init__(self) -> None:
        try:
            self.one_euro()
        except ValueError as exc:
            key = str(exc).split(" ", 1)[0]
            raise _bad(key, str(exc).split(" ", 1)[1]) from None

    def one_euro(self) -> OneEuroConfig:
        return OneEuroConfig(self.min_cutoff, self.beta, self.d_cutoff)


@dataclass(frozen=True)
class RobotProfile:
    """A robot: its bus, servos and safety settings (module docstring: the schema)."""

    name: str
    protocol: str
    baudrate: int
    units: ServoUnits
    servos: tuple[ServoSpec, ...]
    rate_hz: float = 50.0
    mirror: bool = False
    follow_legs: bool = False
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    filter: FilterSettings = field(default_factory=FilterSettings)
    source: str = field(default="<profile>", compare=False)

    def __post_init__(self) -> None:
        _text(self, "name")
        if not isinstance(self.protocol, str) or self.protocol not in PROTOCOLS:   # a list is not hashable
            raise _bad("protocol", f"must be one of {', '.join(PROTOCOLS)}, not {self.protocol!r}")
        _integer(self, "baudrate", 300, 20_000_000)
        if not 1 <= _number(self, "rate_hz") <= 500:
            raise _bad("rate_hz", f"must be 1..500 command frames per second, not {self.rate_hz!r}")
        for key in ("mirror", "follow_legs"):
            if not isinstance(getattr(self, key), bool):
                raise _bad(key, f"must be true or false, not {getattr(self, key)!r}")
        object.__setattr__(self, "servos", tuple(self.servos))
        if not self.servos:
            raise _bad("servos", "a profile needs at least one [[servos]] table")
        lo, hi = PROTOCOLS[self.protocol]["ids"]
        ids: dict[int, int] = {}
        names: dict[str, int] = {}
        for i, s in enumerate(self.servos):
            if not lo <= s.id <= hi:
                raise _bad(f"servos[{i}].id", f"{self.protocol} ids are {lo}..{hi}, not {s.id}")
            if s.id in ids:
                raise _bad(f"servos[{i}].id", f"{s.id} is already servos[{ids[s.id]}]'s")
            if s.name in names:
                raise _bad(f"servos[{i}].name", f"{s.name!r} is already servos[{names[s.name]}]'s")
            ids[s.id], names[s.name] = i, i
            if self.mirror and s.source in ANGLE_NAMES and not s.source.startswith("torso."):
                raise _bad(f"servos[{i}].source", f"mirror = true needs derived sources, not the raw {s.source!r}")
            centre = self.units.centre if s.centre is None else s.centre
            upr = self.units.units_per_rad if s.units_per_rad is None else s.units_per_rad
            for key, deg in (("min_deg", s.min_deg), ("max_deg", s.max_deg)):
                raw = centre + math.radians(deg) * upr
                if not self.units.raw_min <= raw <= self.units.raw_max:
                    raise _bad(f"servos[{i}].{key}", f"{deg:g}° is raw {raw:.0f}, outside the servo's "
                                                     f"{self.units.raw_min}..{self.units.raw_max}")

    # -- arrays, N servos in profile order (cached: the profile is immutable) ----------------------

    @cached_property
    def ids(self) -> tuple[int, ...]:
        return tuple(s.id for s in self.servos)

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.servos)

    def _array(self, fn) -> np.ndarray:
        a = np.array([fn(s) for s in self.servos], dtype=np.float64)
        a.setflags(write=False)
        return a

    @cached_property
    def min_rad(self) -> np.ndarray:
        return self._array(lambda s: math.radians(s.min_deg))

    @cached_property
    def max_rad(self) -> np.ndarray:
        return self._array(lambda s: math.radians(s.max_deg))

    @cached_property
    def safe_rad(self) -> np.ndarray:
        """N: the safe pose, servo angles."""
        return self._array(lambda s: math.radians(s.safe_deg))

    @cached_property
    def max_speed_rad_s(self) -> np.ndarray:
        return self._array(lambda s: math.radians(s.max_speed_dps))

    @cached_property
    def centre_units(self) -> np.ndarray:
        return self._array(lambda s: self.units.centre if s.centre is None else s.centre)

    @cached_property
    def units_per_rad(self) -> np.ndarray:
        return self._array(lambda s: self.units.units_per_rad if s.units_per_rad is None else s.units_per_rad)

    @property
    def readback(self) -> bool:
        """Whether the protocol reports the servos' actual positions (robot.md §0)."""
        return bool(PROTOCOLS[self.protocol]["readback"])

    def index(self, name: str) -> int:
        """Position of the servo `name` (KeyError naming the valid names)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no servo {name!r} in {self.source}; servos: {', '.join(self.names)}") from None

    def to_units(self, q_rad: np.ndarray) -> np.ndarray:
        """N servo angles → N int raw units (clipped to the raw range)."""
        raw = np.rint(self.centre_units + np.asarray(q_rad, dtype=np.float64) * self.units_per_rad)
        return np.clip(raw, self.units.raw_min, self.units.raw_max).astype(np.int64)

    def goals(self, q_rad: np.ndarray) -> dict[int, int]:
        """N servo angles → {id: raw units}, what `ServoBus.write_goals` takes."""
        return dict(zip(self.ids, self.to_units(q_rad).tolist()))

    def from_units(self, units: np.ndarray) -> np.ndarray:
        """N raw units → N servo angles."""
        return (np.asarray(units, dtype=np.float64) - self.centre_units) / self.units_per_rad


def profile_from_mapping(data: Mapping[str, Any], source: str = "<profile>") -> RobotProfile:
    """A `RobotProfile` from parsed TOML (module docstring), read by `hal.config.from_table`: the
    dataclasses' fields and types are the schema. ConfigError naming `source` and the dotted key."""
    where = f"robot profile {source}"
    servos = data.get("servos") if isinstance(data, Mapping) else None
    if not isinstance(servos, list) or not servos:
        raise ConfigError(f"{where}: servos: missing; give one [[servos]] table per servo")
    tables = []
    for i, t in enumerate(servos):
        if isinstance(t, Mapping) and "channel" in t:     # Maestro and SSC-32 number channels
            if "id" in t:
                raise ConfigError(f"{where}: servos[{i}].channel: give id or channel, not both")
            t = {("id" if k == "channel" else k): v for k, v in t.items()}
        tables.append(t)
    return from_table(RobotProfile, {**data, "servos": tables}, where, source=source)


DEFAULT_PROFILE = "op3-xm430"


def builtin_profiles() -> tuple[str, ...]:
    """The names of the profiles that come with blobcap (package data, `host/robot/profiles`)."""
    folder = importlib.resources.files("host.robot") / "profiles"
    return tuple(sorted(f.name.removesuffix(".toml") for f in folder.iterdir() if f.name.endswith(".toml")))


def load_profile(path: str | Path) -> RobotProfile:
    """Read a robot profile TOML: a file, or a built-in profile's name (`builtin_profiles`, e.g.
    ``op3-xm430``). ConfigError (one line naming the file and the key) if invalid."""
    p = Path(path)
    if not p.exists() and str(path) in builtin_profiles():
        text = (importlib.resources.files("host.robot") / "profiles" / f"{path}.toml").read_text(encoding="utf-8")
        p = Path(f"{path}.toml")
    else:
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"robot profile {p}: not found; give a profile TOML or a built-in one's name "
                              f"({', '.join(builtin_profiles())})") from None
        except UnicodeDecodeError:
            raise ConfigError(f"robot profile {p}: not UTF-8 text, so not a profile TOML; deploy/robots/ has "
                              f"examples") from None
        except OSError as exc:
            raise ConfigError(f"robot profile {p}: cannot read it ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"robot profile {p}: not valid TOML ({' '.join(str(exc).split())})") from None
    return profile_from_mapping(data, str(p))


# -- retargeting ----------------------------------------------------------------------------------

class Retargeter:
    """Body → N servo angles (unclamped; `Governor` applies the limits) with the 1€ filter.

    ``q = retargeter(pose, t_capture_ns)``: the sources of `pose` mapped by the profile's formula,
    filtered per servo with the capture timestamp (a repeated frame is not filtered twice)."""

    def __init__(self, profile: RobotProfile) -> None:
        self.profile = profile
        src, gain = [], []
        follows = []
        for s in profile.servos:
            name, factor = (_mirrored(s.source) if profile.mirror else (s.source, 1.0))
            on = s.source != FIXED and (profile.follow_legs or _source_part(s.source) != "leg")
            follows.append(on)
            src.append(SOURCE_NAMES.index(name) if on else 0)
            gain.append(factor * s.sign * s.scale)
        self._src = np.array(src, dtype=np.intp)
        self._gain = np.array(gain)
        self._zero = np.radians([s.human_zero_deg for s in profile.servos])
        self._offset = np.radians([s.offset_deg for s in profile.servos])
        self.follows = np.array(follows, dtype=bool)
        self.follows.setflags(write=False)
        self._safe = profile.safe_rad
        self.parts = frozenset(_source_part(s.source) for s, on in zip(profile.servos, follows) if on)
        self.filter = OneEuroFilter(len(profile.servos), profile.filter.one_euro())

    def map(self, angles: np.ndarray) -> np.ndarray:
        """SOURCE_NAMES-ordered angles → N servo angles (no filter, no limits)."""
        theta = np.asarray(angles, dtype=np.float64)[self._src]
        q = self._offset + self._gain * (theta - self._zero)
        return np.where(self.follows, q, self._safe)

    def __call__(self, pose: Pose, t_capture_ns: int) -> np.ndarray:
        q = self.map(body_angles(pose))
        if not np.isfinite(q).all():
            return q   # rejected by the governor; kept out of the filter's memory
        return self.filter(q, t_capture_ns)

    def reset(self) -> None:
        self.filter.reset()


# -- the safety state machine ---------------------------------------------------------------------

class SafetyState(enum.Enum):
    DISARMED = "disarmed"
    HOLD = "hold"
    RAMPING = "ramping"
    ENGAGED = "engaged"
    SAFE_POSE = "safe_pose"
    ESTOP = "estop"
    STOPPING = "stopping"
    PARKING = "parking"
    PARKED = "parked"


_FOLLOWING = (SafetyState.HOLD, SafetyState.RAMPING, SafetyState.ENGAGED, SafetyState.SAFE_POSE)


@dataclass(frozen=True, eq=False)
class Command:
    """One tick's decision. q_rad: N servo angles to send (None: send nothing). torque_off: the
    link may now switch torque off (PARKED, asked for, at the safe pose)."""

    state: SafetyState
    q_rad: np.ndarray | None
    torque_off: bool = False


@dataclass
class _Move:
    """A linear blend from `start` to a goal over `duration_s` from `t0_ns`."""

    start: np.ndarray
    t0_ns: int
    duration_s: float

    def at(self, goal: np.ndarray, now_ns: int) -> tuple[np.ndarray, bool]:
        w = 1.0 if self.duration_s <= 0 else min(1.0, max(0.0, (now_ns - self.t0_ns) / 1e9 / self.duration_s))
        return self.start + w * (goal - self.start), w >= 1.0


class Governor:
    """The safety state machine and command shaper (module docstring). Pure: every method takes
    `now_ns` or nothing; no clock is read, no I/O is done. Not thread-safe: one owner (the link)."""

    def __init__(self, profile: RobotProfile) -> None:
        self.profile = profile
        c = profile.safety
        self._lo, self._hi = profile.min_rad, profile.max_rad
        self._vmax = profile.max_speed_rad_s
        self._safe = profile.safe_rad
        self._ramp_v = math.radians(c.ramp_speed_dps)
        self._safe_v = math.radians(c.safe_speed_dps)
        self._hold_ns = round(c.hold_after_ms * 1e6)
        self._safe_ns = round(c.safe_pose_after_ms * 1e6)
        self._min_move_s = c.min_move_ms / 1e3
        self._park_hold_ns = round(c.park_hold_ms * 1e6)
        self._max_dt_s = c.max_step_ms / 1e3
        self._settle = math.radians(c.settle_deg)
        self._amax = math.radians(c.max_accel_dps2)
        self._vel = np.zeros_like(self._safe)   # N rad/s, the last command's speed (for the acceleration limit)
        self.state = SafetyState.DISARMED
        self.last: np.ndarray | None = None     # N, the last commanded angles
        self.target: np.ndarray | None = None   # N, the newest accepted target (unclamped)
        self.t_target_ns: int | None = None
        self.rejected = 0                       # targets refused for NaN / inf
        self._t_armed_ns = 0
        self._t_tick_ns: int | None = None
        self._move: _Move | None = None
        self._t_state_ns = 0
        self._torque_off_wanted = False
        # The latest state changes (time, state), for reports; bounded: a flapping track must not grow it.
        self.transitions: collections.deque[tuple[int, SafetyState]] = collections.deque(maxlen=256)

    # -- inputs ----------------------------------------------------------------------------------

    def arm(self, now_ns: int, start_rad: np.ndarray | None) -> None:
        """Start commanding from `start_rad` (N: the read-back positions), or from the safe pose
        when None (a bus that cannot read back). The robot holds there until a fresh pose."""
        start = self._safe.copy() if start_rad is None else np.asarray(start_rad, dtype=np.float64).copy()
        if start.shape != self._safe.shape:
            raise ValueError(f"start_rad must have {self._safe.shape[0]} servo angles, got shape {start.shape}")
        start = np.where(np.isfinite(start), start, self._safe)
        self.last = start
        self._vel = np.zeros_like(self._safe)
        self._t_armed_ns = now_ns
        self._t_tick_ns = None
        self._move = None
        self._torque_off_wanted = False
        self._enter(SafetyState.HOLD, now_ns)

    def set_target(self, q_rad: np.ndarray, t_capture_ns: int) -> bool:
        """The newest retargeted (filtered, unclamped) N servo angles of the pose captured at
        `t_capture_ns`. A target with NaN / inf is rejected (counted) and changes nothing.
        Returns whether it was accepted."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != self._safe.shape or not np.isfinite(q).all():
            self.rejected += 1
            return False
        if self.t_target_ns is not None and t_capture_ns < self.t_target_ns:
            return False   # older than what we have: a reordered hand-off, ignore
        self.target = q.copy()
        self.t_target_ns = int(t_capture_ns)
        return True

    def estop(self, now_ns: int) -> None:
        """Freeze at the last command until `release` (an armed robot; a no-op when disarmed)."""
        if self.state is not SafetyState.DISARMED and self.state is not SafetyState.ESTOP:
            self._enter(SafetyState.ESTOP, now_ns)

    def release(self, now_ns: int) -> None:
        """Leave ESTOP: HOLD, then a slow blend once a fresh pose is there."""
        if self.state is SafetyState.ESTOP:
            self._enter(SafetyState.HOLD, now_ns)

    def shutdown(self, now_ns: int, torque_off: bool = False) -> None:
        """Stop following: hold, then a slow move to the safe pose; PARKED at the end. Torque may go
        off there only if `torque_off`. In ESTOP the robot stays frozen (nothing moves)."""
        self._torque_off_wanted = bool(torque_off)
        if self.state in _FOLLOWING:
            self._enter(SafetyState.STOPPING, now_ns)

    def disarm(self, now_ns: int) -> None:
        """The link has lost the bus (or torque went off): nothing is commanded any more."""
        self._enter(SafetyState.DISARMED, now_ns)
        self._move = None

    # -- the tick ----------------------------------------------------------------------------------

    def fresh(self, now_ns: int) -> bool:
        """Whether the newest target is at most hold_after old."""
        return self.t_target_ns is not None and now_ns - self.t_target_ns <= self._hold_ns

    def stale_ns(self, now_ns: int) -> int:
        """How long the robot has gone without a fresh pose: since the newest target's capture, or
        since arming if that is later (a re-armed link holds before it gives up on the operator)."""
        ref = self._t_armed_ns if self.t_target_ns is None else max(self.t_target_ns, self._t_armed_ns)
        return now_ns - ref

    def tick(self, now_ns: int) -> Command:
        """Decide this tick's command (module docstring: states and shaping)."""
        if self.state is SafetyState.DISARMED or self.last is None:
            self._t_tick_ns = now_ns
            return Command(self.state, None)
        dt = 0.0 if self._t_tick_ns is None else min(self._max_dt_s, max(0.0, (now_ns - self._t_tick_ns) / 1e9))
        self._t_tick_ns = now_ns
        st = self.state
        if st is SafetyState.ESTOP:
            self._vel = np.zeros_like(self._safe)
            return Command(st, self.last.copy())   # frozen: no clamp, no motion at all

        speed = self._ramp_v
        if st is SafetyState.STOPPING:
            goal = self.last
            if now_ns - self._t_state_ns >= self._park_hold_ns:
                self._start_move(now_ns, self._safe, self._safe_v)
                st = self._enter(SafetyState.PARKING, now_ns)
        if st is SafetyState.PARKING or st is SafetyState.PARKED:
            speed = self._safe_v
            goal, done = self._move.at(self._safe, now_ns) if self._move else (self._safe, True)
            if done and np.abs(self.last - self._safe).max() <= self._settle and st is SafetyState.PARKING:
                st = self._enter(SafetyState.PARKED, now_ns)
        elif st in _FOLLOWING:
            if self.fresh(now_ns):
                if st in (SafetyState.HOLD, SafetyState.SAFE_POSE):
                    self._start_move(now_ns, self._clamp(self.target), self._ramp_v)
                    st = self._enter(SafetyState.RAMPING, now_ns)
                if st is SafetyState.RAMPING:
                    goal, done = self._move.at(self.target, now_ns)
                    if done:
                        st = self._enter(SafetyState.ENGAGED, now_ns)
                else:
                    goal, speed = self.target, math.inf
            elif self.stale_ns(now_ns) > self._safe_ns:
                if st is not SafetyState.SAFE_POSE:
                    self._start_move(now_ns, self._safe, self._safe_v)
                    st = self._enter(SafetyState.SAFE_POSE, now_ns)
                goal, _ = self._move.at(self._safe, now_ns)
                speed = self._safe_v
            else:
                if st is not SafetyState.HOLD:
                    st = self._enter(SafetyState.HOLD, now_ns)
                goal = self.last
        q = self._shape(goal, dt, speed)
        torque_off = (st is SafetyState.PARKED and self._torque_off_wanted
                      and np.abs(q - self._safe).max() <= self._settle)
        return Command(st, q, torque_off)

    # -- helpers -----------------------------------------------------------------------------------

    def _enter(self, state: SafetyState, now_ns: int) -> SafetyState:
        if state is not self.state:
            self.transitions.append((now_ns, state))
        self.state = state
        self._t_state_ns = now_ns
        return state

    def _clamp(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self._lo, self._hi)

    def _start_move(self, now_ns: int, goal: np.ndarray, speed_rad_s: float) -> None:
        dist = float(np.abs(self._clamp(goal) - self.last).max())
        self._move = _Move(self.last.copy(), now_ns, max(self._min_move_s, dist / speed_rad_s))

    def _shape(self, goal: np.ndarray, dt_s: float, speed_rad_s: float) -> np.ndarray:
        """clamp → velocity limit against the last command (explicit dt) → acceleration limit with
        braking → reject non-finite (module docstring)."""
        q = self._clamp(goal)
        if dt_s <= 0:
            return self.last.copy()
        dist = q - self.last
        vmax = np.minimum(self._vmax, speed_rad_s)
        dv = self._amax * dt_s
        brake = _stopping_speed(np.abs(dist) / dt_s, dv)
        want = np.sign(dist) * np.minimum(np.abs(dist) / dt_s, np.minimum(vmax, brake))
        v = np.clip(want, self._vel - dv, self._vel + dv)
        v = np.clip(v, -vmax, vmax)                   # a lower speed limit (a slow move) applies at once
        # No clamp of q itself: a start outside the limits is pulled in at the speed limit, not in
        # one tick; from inside, braking onto a clamped goal never leaves them (each tick brakes
        # at least as hard as the curve that stops at the goal).
        q = self.last + v * dt_s
        ok = np.isfinite(q)
        q = np.where(ok, q, self.last)
        self._vel = np.where(ok, (q - self.last) / dt_s, 0.0)
        self.last = q
        return q.copy()


def _stopping_speed(u: np.ndarray, dv: float) -> np.ndarray:
    """The largest speed v (per tick: distance u and speeds in the same units per tick) from which
    ticks of v, v − dv, v − 2·dv, ... cover at most u: with m whole steps of dv below v,
    u = (m + 1)·(v − m·dv/2). Braking on this curve lands on the goal exactly (each tick's
    remaining distance gives the previous speed minus dv), never past it."""
    m = np.floor((np.sqrt(1.0 + 8.0 * u / dv) - 1.0) / 2.0)
    return np.minimum(u / (m + 1.0) + m * dv / 2.0, (m + 1.0) * dv)


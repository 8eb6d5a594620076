# SPDX-License-Identifier: MIT
"""The virtual space: a soccer ball the avatar kicks (paper 5.3), as pure functions of time.

    config = SceneConfig()
    state = SceneState.initial(config)                      # ball at rest in front of the subject
    state, events = step(state, feet_m, t_s, config)        # feet_m: 2×3 world m (left, right foot)

`step` advances the scene from `state.t_s` to `t_s` (seconds, any monotonic time base: the worker
uses the poses' capture times) and returns the new state plus what happened (`SceneEvent`s:
kicks, wall hits, floor bounces). Nothing here reads a clock or keeps state outside
`SceneState`: the same inputs give the same outputs, bit for bit (pure Python floats, no
threading, no randomness).

Physics (world: z up, metres, floor z = 0; the pitch is centred on the origin):

* The ball is a point mass of radius r: gravity; the floor bounces it with `floor_restitution`
  (the impact instant is solved within the sub-step, so apex heights fall exactly by e² per
  bounce); below `rest_speed_mps` a bounce ends and the ball rolls, slowing at the constant
  rolling-resistance deceleration `rolling_friction`·g until it stops. Rolling turns the ball
  (ω = ẑ × v / r, no slip), which the renderer shows through the ball's pattern; in the air the
  spin is kept.
* The pitch walls reflect the ball's centre at r inside them with `wall_restitution`, at any
  height (the drawn boards are `wall_height_m` high; think of a net above them).
* Each foot is a sphere of `foot_radius_m` at the foot blob (the foot centre). Its velocity is
  estimated from the pose stream: the finite difference of its position over capture times,
  smoothed by an exponential of time constant `velocity_smoothing_s`. Between two poses the foot
  moves linearly from the previous position to the new one, and the step is cut into sub-steps
  short enough that neither foot nor ball moves more than a quarter of a radius in one, so a fast
  kick cannot pass through the ball (tunnelling).
* Contact (centre distance < r + foot radius): the foot is an infinitely heavy body moving at its
  estimated velocity u, and the ball's velocity relative to it is reflected about the contact
  normal with `kick_restitution` e: v' = v − (1 + e)·((v − u)·n)·n. A ball at rest hit head-on
  leaves along the foot's motion at (1 + e)·|u|, faster than the foot, so it separates by itself;
  a glancing kick sends it along the contact normal; a ball rolling into a still foot bounces
  off it. The ball is then pushed out of contact (to r + foot radius along n).
* A contact counts as a kick (`kicks` + 1, `last_kick_speed_mps`) when the foot drives into the
  ball at `min_kick_speed_mps` or more, and only once per touch: the foot must move
  `touch_release_m` beyond contact before it can count again, so a foot that lingers against the
  ball (or blob noise around the contact distance) cannot count twice.

Time gaps: a step longer than `max_gap_s` (the subject lost, a stall) does not interpolate the
feet across the gap and resets their velocity estimate; the ball still integrates the whole
interval. A step to a time at or before `state.t_s` changes nothing.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from host.body import JOINT_NAMES

logger = logging.getLogger(__name__)

FEET_JOINTS: tuple[int, int] = (JOINT_NAMES.index("left_foot"), JOINT_NAMES.index("right_foot"))
"""Rows of `host.body.JOINT_NAMES` that are the feet the ball collides with (the foot blobs)."""

_IDENTITY: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_MAX_SUBSTEPS = 20000   # caps a pathological step (hours of gap at 2 ms): the ball then just rests


def feet_of(joints_m: np.ndarray) -> np.ndarray:
    """19×3 joints (host.body.JOINT_NAMES order, world m) -> 2×3 feet (left, right) for `step`."""
    return np.asarray(joints_m, dtype=np.float64)[list(FEET_JOINTS)]


def _fraction(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
        raise ValueError(f"SceneConfig.{name} must be in [0, 1], not {value!r}")


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"SceneConfig.{name} must be a finite number > 0, not {value!r}")


@dataclass(frozen=True)
class SceneConfig:
    """The pitch, the ball and the feet. Metres, seconds, m/s; restitutions and the rolling
    coefficient are dimensionless. pitch_m: the pitch's size along x (across the subject) and y
    (the way the subject faces, so kicks travel its length), centred on the origin: 4 × 6 m keeps
    the default arc rig's cameras (3.5 m from the origin) outside its walls.

    spawn_m: where `SceneState.initial` and `reset_ball` put the ball by default (x, y, on the
    floor): in front of a subject standing at the origin facing +y, beside the right foot's
    kicking line.
    """

    ball_radius_m: float = 0.11
    gravity_mps2: float = 9.81
    pitch_m: tuple[float, float] = (4.0, 6.0)
    wall_height_m: float = 0.25
    floor_restitution: float = 0.7
    wall_restitution: float = 0.7
    kick_restitution: float = 0.5
    rolling_friction: float = 0.06
    foot_radius_m: float = 0.06
    min_kick_speed_mps: float = 0.5
    touch_release_m: float = 0.03
    velocity_smoothing_s: float = 0.025
    rest_speed_mps: float = 0.15
    max_substep_s: float = 0.002
    max_gap_s: float = 0.25
    spawn_m: tuple[float, float] = (0.12, 0.35)

    def __post_init__(self) -> None:
        pitch = tuple(float(v) for v in self.pitch_m)
        if len(pitch) != 2 or not all(0 < v <= 1000 for v in pitch):
            raise ValueError(f"SceneConfig.pitch_m must be (x, y) sizes in metres > 0, not {self.pitch_m!r}")
        object.__setattr__(self, "pitch_m", pitch)
        for name in ("ball_radius_m", "gravity_mps2", "wall_height_m",
                     "foot_radius_m", "min_kick_speed_mps", "touch_release_m", "velocity_smoothing_s",
                     "rest_speed_mps", "max_substep_s", "max_gap_s"):
            _positive(name, getattr(self, name))
        for name in ("floor_restitution", "wall_restitution", "kick_restitution"):
            _fraction(name, getattr(self, name))
        if not (isinstance(self.rolling_friction, (int, float)) and 0.0 <= self.rolling_friction <= 2.0):
            raise ValueError(f"SceneConfig.rolling_friction is a rolling-resistance coefficient in [0, 2], "
                             f"not {self.rolling_friction!r}")
        if 2 * self.ball_radius_m >= min(pitch):
            raise ValueError(f"the ball (radius {self.ball_radius_m} m) does not fit in the "
                             f"{pitch[0]} × {pitch[1]} m pitch")
        if self.max_substep_s > 0.05:
            raise ValueError(f"SceneConfig.max_substep_s must be ≤ 0.05 s, not {self.max_substep_s!r}")
        spawn = tuple(float(v) for v in self.spawn_m)
        if len(spawn) != 2 or not self.inside(spawn[0], spawn[1]):
            raise ValueError(f"SceneConfig.spawn_m must be (x, y) inside the pitch, not {self.spawn_m!r}")
        object.__setattr__(self, "spawn_m", spawn)

    @property
    def half_extent_m(self) -> tuple[float, float]:
        """(x, y): how far the ball's centre may go from the origin (the walls less its radius)."""
        return (self.pitch_m[0] / 2 - self.ball_radius_m, self.pitch_m[1] / 2 - self.ball_radius_m)

    def inside(self, x: float, y: float) -> bool:
        hx, hy = self.half_extent_m
        return abs(x) <= hx and abs(y) <= hy


@dataclass(frozen=True)
class SceneEvent:
    """Something that happened in a step. kind: "kick" (counted), "wall", "bounce" (off the floor,
    at `rest_speed_mps` or faster). foot: 0 left, 1 right (kicks). speed_mps: the ball's speed
    after a kick, its impact speed for a wall or a bounce."""

    kind: str
    t_s: float
    speed_mps: float
    foot: int | None = None


Vec = tuple[float, float, float]


@dataclass(frozen=True)
class SceneState:
    """Everything the scene remembers (immutable; `step` returns a new one).

    t_s: the time of the last step (None before the first). ball_m, velocity_mps: the ball's
    centre (world m) and velocity (m/s). spin_radps: its angular velocity (world rad/s).
    orientation: its world ← ball rotation, 9 floats row-major (`orientation_matrix`).
    feet_m: the feet at t_s (left, right; None when unknown), feet_velocity_mps their smoothed
    velocity estimate. kick_latched: per foot, a kick was counted in the current touch.
    kicks: the kick counter; last_kick_speed_mps / last_kick_t_s: the last kick's ball speed and
    time (0 / None before any kick).
    """

    ball_m: Vec
    velocity_mps: Vec = (0.0, 0.0, 0.0)
    spin_radps: Vec = (0.0, 0.0, 0.0)
    orientation: tuple[float, ...] = _IDENTITY
    t_s: float | None = None
    feet_m: tuple[Vec | None, Vec | None] = (None, None)
    feet_velocity_mps: tuple[Vec, Vec] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    kick_latched: tuple[bool, bool] = (False, False)
    kicks: int = 0
    last_kick_speed_mps: float = 0.0
    last_kick_t_s: float | None = None

    @classmethod
    def initial(cls, config: SceneConfig = SceneConfig(), at_m: tuple[float, float] | None = None) -> "SceneState":
        """The ball at rest on the floor at `at_m` (x, y; default `config.spawn_m`), no history."""
        x, y = config.spawn_m if at_m is None else _clamp_xy(at_m, config)
        return cls(ball_m=(x, y, config.ball_radius_m))

    @property
    def ball(self) -> np.ndarray:
        """3: the ball's centre, world m."""
        return np.array(self.ball_m)

    @property
    def velocity(self) -> np.ndarray:
        """3: the ball's velocity, m/s."""
        return np.array(self.velocity_mps)

    @property
    def speed_mps(self) -> float:
        return math.sqrt(sum(v * v for v in self.velocity_mps))

    @property
    def orientation_matrix(self) -> np.ndarray:
        """3×3 world ← ball rotation (the ball's pattern turns with it)."""
        return np.array(self.orientation).reshape(3, 3)


def _clamp_xy(xy: tuple[float, float], config: SceneConfig) -> tuple[float, float]:
    hx, hy = config.half_extent_m
    return (min(hx, max(-hx, float(xy[0]))), min(hy, max(-hy, float(xy[1]))))


def in_front_of(torso_m: np.ndarray, forward: np.ndarray, config: SceneConfig = SceneConfig(),
                distance_m: float | None = None) -> tuple[float, float]:
    """(x, y) floor point `distance_m` in front of a subject whose torso is at `torso_m` (3, world m)
    and who faces `forward` (3, any length; its floor part is used), kept inside the pitch.
    The default distance and side offset are those of `config.spawn_m` for a subject at the origin
    facing +y."""
    f = np.array([forward[0], forward[1]], dtype=np.float64)
    n = float(np.hypot(*f))
    f = f / n if n > 1e-6 else np.array([0.0, 1.0])
    right = np.array([f[1], -f[0]])          # the subject's right on the floor (z up)
    side, ahead = config.spawn_m
    ahead = ahead if distance_m is None else float(distance_m)
    p = np.asarray(torso_m, dtype=np.float64)[:2] + f * ahead + right * side
    return _clamp_xy((float(p[0]), float(p[1])), config)


def reset_ball(state: SceneState, config: SceneConfig = SceneConfig(),
               at_m: tuple[float, float] | None = None) -> SceneState:
    """The ball put back at rest on the floor at `at_m` (x, y; default `config.spawn_m`, see
    `in_front_of` for a subject elsewhere). The kick counter, the time and the feet's history are
    kept; the contact latches are cleared."""
    x, y = config.spawn_m if at_m is None else _clamp_xy(at_m, config)
    return replace(state, ball_m=(x, y, config.ball_radius_m), velocity_mps=(0.0, 0.0, 0.0),
                   spin_radps=(0.0, 0.0, 0.0), kick_latched=(False, False))


# -- the integrator ------------------------------------------------------------------------------

def _rotate(orientation: list[float], w: Vec, h: float) -> list[float]:
    """orientation (9, row-major world ← ball) turned by angular velocity w (rad/s) for h s."""
    wx, wy, wz = w
    a = math.sqrt(wx * wx + wy * wy + wz * wz) * h
    if a < 1e-12:
        return orientation
    kx, ky, kz = wx * h / a, wy * h / a, wz * h / a
    c, s = math.cos(a), math.sin(a)
    t = 1.0 - c
    r = (t * kx * kx + c, t * kx * ky - s * kz, t * kx * kz + s * ky,
         t * kx * ky + s * kz, t * ky * ky + c, t * ky * kz - s * kx,
         t * kx * kz - s * ky, t * ky * kz + s * kx, t * kz * kz + c)
    o = orientation
    return [r[3 * i] * o[j] + r[3 * i + 1] * o[3 + j] + r[3 * i + 2] * o[6 + j] for i in range(3) for j in range(3)]


def _orthonormal(o: list[float]) -> tuple[float, ...]:
    """The rotation nearest `o` by Gram–Schmidt on its columns: many small turns drift off SO(3)."""
    x = [o[0], o[3], o[6]]
    n = math.sqrt(sum(a * a for a in x))
    x = [a / n for a in x]
    y = [o[1], o[4], o[7]]
    d = sum(a * b for a, b in zip(x, y))
    y = [a - d * b for a, b in zip(y, x)]
    n = math.sqrt(sum(a * a for a in y))
    y = [a / n for a in y]
    z = [x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]]
    return (x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2])


@dataclass
class _Ball:
    """The ball's mutable working copy inside one `step` (never escapes it)."""

    p: list[float]
    v: list[float]
    w: list[float]
    o: list[float]
    events: list[SceneEvent] = field(default_factory=list)


def _advance(b: _Ball, h: float, t_s: float, c: SceneConfig) -> None:
    """One sub-step of h seconds ending at t_s: flight or rolling, the floor, the walls."""
    r, g = c.ball_radius_m, c.gravity_mps2
    p, v = b.p, b.v
    on_floor = p[2] <= r + 1e-9 and v[2] <= 0.0
    if on_floor:
        # Resting contact: the floor carries the ball; rolling resistance slows it at μ·g.
        p[2], v[2] = r, 0.0
        speed = math.hypot(v[0], v[1])
        dv = c.rolling_friction * g * h
        if speed <= dv:
            if speed > 0.0:
                # Stops within the sub-step: travel the remaining braking distance.
                k = speed / (2.0 * c.rolling_friction * g)   # |v|·k = |v|²/(2μg)
                p[0] += v[0] * k
                p[1] += v[1] * k
            v[0] = v[1] = 0.0
        else:
            k = (speed - 0.5 * dv) / speed * h     # mean speed over the sub-step
            p[0] += v[0] * k
            p[1] += v[1] * k
            s = (speed - dv) / speed
            v[0] *= s
            v[1] *= s
        # Rolling without slipping: ω = ẑ × v / r.
        b.w = [-v[1] / r, v[0] / r, 0.0]
    else:
        z_new = p[2] + v[2] * h - 0.5 * g * h * h
        p[0] += v[0] * h
        p[1] += v[1] * h
        if z_new >= r:
            p[2] = z_new
            v[2] -= g * h
        else:
            # The floor is met within this sub-step: solve the impact instant so the bounce is
            # exact (apex heights then fall by e² per bounce whatever the step).
            lift = max(0.0, p[2] - r)
            tau = (v[2] + math.sqrt(v[2] * v[2] + 2.0 * g * lift)) / g
            tau = min(h, max(0.0, tau))
            impact = -(v[2] - g * tau)
            up = c.floor_restitution * impact
            rest = h - tau
            if up < c.rest_speed_mps:
                p[2], v[2] = r, 0.0          # the bounce has died out: from now on it rolls
            else:
                p[2] = max(r, r + up * rest - 0.5 * g * rest * rest)
                v[2] = up - g * rest
            if impact >= c.rest_speed_mps:
                b.events.append(SceneEvent("bounce", t_s, impact))
    # Walls: reflect the centre at r inside them (mirror the overshoot, scaled by e).
    e = c.wall_restitution
    for axis, half in enumerate(c.half_extent_m):
        if p[axis] > half or p[axis] < -half:
            side = 1.0 if p[axis] > half else -1.0
            if v[axis] * side > 0.0:
                b.events.append(SceneEvent("wall", t_s, abs(v[axis])))
                v[axis] = -e * v[axis]
            p[axis] = side * half - e * (p[axis] - side * half)
            p[axis] = min(half, max(-half, p[axis]))
    b.o = _rotate(b.o, (b.w[0], b.w[1], b.w[2]), h)


def _valid_feet(feet_m: np.ndarray | None) -> list[Vec | None]:
    if feet_m is None:
        return [None, None]
    f = np.asarray(feet_m, dtype=np.float64)
    if f.shape != (2, 3):
        raise ValueError(f"feet_m must be 2×3 (left, right foot, world m), got shape {f.shape}")
    return [tuple(float(x) for x in row) if np.isfinite(row).all() else None for row in f]


def step(state: SceneState, feet_m: np.ndarray | None, t_s: float,
         config: SceneConfig = SceneConfig()) -> tuple[SceneState, tuple[SceneEvent, ...]]:
    """Advance the scene to `t_s` (s) with the feet at `feet_m` at that instant.

    feet_m: 2×3 world m (left, right foot centre: `feet_of(joints_m)`); a row with NaN, or None
    for both, means that foot is unknown (no contact, its history reset). Returns the new state
    and the events in time order. Pure: see the module docstring.
    """
    new_feet = _valid_feet(feet_m)
    t_s = float(t_s)
    if state.t_s is None:
        return replace(state, t_s=t_s, feet_m=(new_feet[0], new_feet[1]),
                       feet_velocity_mps=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))), ()
    dt = t_s - state.t_s
    if not dt > 0.0:
        return state, ()
    c = config
    r = c.ball_radius_m
    contact = r + c.foot_radius_m
    gap = dt > c.max_gap_s
    # The feet's path through the interval (start, end) and their smoothed velocity estimate.
    alpha = 1.0 - math.exp(-dt / c.velocity_smoothing_s)
    starts: list[Vec | None] = []
    velocities: list[Vec] = []
    for prev, new, vel in zip(state.feet_m, new_feet, state.feet_velocity_mps):
        if new is None or prev is None or gap:
            # No history to difference (first sight, lost foot, or a gap): the foot stands still
            # at its new position through the interval, its velocity unknown (0).
            starts.append(new)
            velocities.append((0.0, 0.0, 0.0))
        else:
            starts.append(prev)
            raw = tuple((n - p) / dt for n, p in zip(new, prev))
            velocities.append(tuple(v + alpha * (q - v) for v, q in zip(vel, raw)))
    # Sub-steps: each at most max_substep_s, and short enough that no foot and not the ball moves
    # more than a quarter radius in one (no tunnelling at any kick speed).
    travel = [math.dist(s, n) for s, n in zip(starts, new_feet) if s is not None and n is not None]
    foot_travel = max(travel, default=0.0)
    ball_travel = state.speed_mps * dt + 0.5 * c.gravity_mps2 * dt * dt
    n = max(math.ceil(dt / c.max_substep_s), math.ceil(foot_travel / (0.25 * contact)),
            math.ceil(ball_travel / (0.25 * r)), 1)
    n = min(n, _MAX_SUBSTEPS)
    h = dt / n
    b = _Ball(list(state.ball_m), list(state.velocity_mps), list(state.spin_radps), list(state.orientation))
    latched = list(state.kick_latched)
    kicks, last_speed, last_t = state.kicks, state.last_kick_speed_mps, state.last_kick_t_s
    t0 = state.t_s
    for k in range(1, n + 1):
        t = t0 + dt * k / n
        _advance(b, h, t, c)
        s = k / n
        for i in range(2):
            start, end = starts[i], new_feet[i]
            if end is None:
                latched[i] = False
                continue
            f = [a + (e - a) * s for a, e in zip(start, end)]
            d = [b.p[j] - f[j] for j in range(3)]
            dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if dist >= contact:
                if latched[i] and dist > contact + c.touch_release_m:
                    latched[i] = False
                continue
            u = velocities[i]
            if dist > 1e-9:
                nrm = [x / dist for x in d]
            else:
                # The foot at the ball's very centre: push along the foot's motion (or up).
                us = math.sqrt(sum(x * x for x in u))
                nrm = [x / us for x in u] if us > 1e-9 else [0.0, 0.0, 1.0]
            rel = sum((b.v[j] - u[j]) * nrm[j] for j in range(3))
            if rel < 0.0:
                imp = (1.0 + c.kick_restitution) * rel
                b.v = [b.v[j] - imp * nrm[j] for j in range(3)]
            b.p = [f[j] + nrm[j] * (contact + 1e-6) for j in range(3)]
            if b.p[2] < r:
                b.p[2] = r
            if not latched[i] and sum(u[j] * nrm[j] for j in range(3)) >= c.min_kick_speed_mps:
                # The foot drives into the ball: a kick, counted once per touch.
                latched[i] = True
                kicks += 1
                last_speed, last_t = math.sqrt(sum(x * x for x in b.v)), t
                b.events.append(SceneEvent("kick", t, last_speed, i))
    new_state = SceneState(
        ball_m=(b.p[0], b.p[1], b.p[2]), velocity_mps=(b.v[0], b.v[1], b.v[2]),
        spin_radps=(b.w[0], b.w[1], b.w[2]), orientation=_orthonormal(b.o), t_s=t_s,
        feet_m=(new_feet[0], new_feet[1]), feet_velocity_mps=(velocities[0], velocities[1]),
        kick_latched=(latched[0], latched[1]), kicks=kicks, last_kick_speed_mps=last_speed, last_kick_t_s=last_t)
    return new_state, tuple(b.events)

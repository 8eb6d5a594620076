# SPDX-License-Identifier: MIT
"""The body's facing (pan) from the 3-D blobs over time.

Six blobs do not show which way a body faces, but its left and right hands and feet do, once
their labels are right (`host.identity`): the subject's right-pointing axis is along
``right − left`` of the feet when both stand on the floor (they are, most of the time, a hip
width apart across the body), and, less surely, of the hands (arms swing and cross). Per frame
the horizontal unit vectors of both pairs are averaged with weights for how much they say (the
feet by their separation, not at all while one is raised off the floor, as in a kick or a step:
where a raised foot is says little about the facing; the hands by their separation, a third as
much), the facing is the angle of that vector (heading 0 = facing
+y, positive turning left, as `host.ik.IKConfig.heading_rad`), and it is followed over time by a
first-order filter (time constant `tau_s`, scaled by the frame's weight) whose rate is limited
to `max_rate_rad_s`: a step forward or a kick turns the feet's vector for a moment, not the
body. Frames that say nothing keep the last heading.

Pure: blobs and time in, heading and state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["HeadingConfig", "HeadingState", "estimate", "view_deg"]

LH, RH, LF, RF = 1, 2, 3, 4


@dataclass(frozen=True)
class HeadingConfig:
    """tau_s: the filter's time constant at full weight. max_rate_rad_s: the fastest turn
    followed (a pirouette is ~2 turns/s). feet_sep_m, hands_sep_m: separations at which a pair
    counts fully. hands_weight: a hand pair's weight against a foot pair's. lift_m: a foot this
    far above the other is off the floor (its pair counts `lifted_weight`). start_weight: the total
    weight a first frame needs to set the heading. enabled: False keeps `initial_rad`."""

    tau_s: float = 0.25
    max_rate_rad_s: float = 12.0
    feet_sep_m: float = 0.2
    hands_sep_m: float = 0.35
    hands_weight: float = 0.33
    lift_m: float = 0.12
    lifted_weight: float = 0.0
    start_weight: float = 0.5
    initial_rad: float = 0.0
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (self.tau_s > 0 and self.max_rate_rad_s > 0 and self.feet_sep_m > 0 and self.hands_sep_m > 0):
            raise ValueError("tau_s, max_rate_rad_s, feet_sep_m and hands_sep_m must be > 0")
        if not (self.hands_weight >= 0 and self.lift_m > 0 and self.lifted_weight >= 0 and self.start_weight >= 0 and math.isfinite(self.initial_rad)):
            raise ValueError("hands_weight >= 0, lift_m > 0, start_weight >= 0 and a finite initial_rad")


class HeadingState(NamedTuple):
    """heading_rad: the current estimate (None: not yet set); t_ns: when it was last updated.
    (A named tuple, not a frozen dataclass: one is made per pose, and this is cheaper.)"""

    heading_rad: float | None = None
    t_ns: int | None = None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def measure(blobs_m: np.ndarray, good: np.ndarray, config: HeadingConfig = HeadingConfig()) -> tuple[float, float]:
    """(the right axis's angle, its weight) from one frame's 6×3 blobs; `good` 6 bool: blobs to
    use (seen or predicted, not held). Weight 0: the frame says nothing."""
    vx = vy = 0.0
    pts = blobs_m.tolist() if hasattr(blobs_m, "tolist") else blobs_m
    ok = good.tolist() if hasattr(good, "tolist") else good
    for (a, b), sep_full, w0 in (((LF, RF), config.feet_sep_m, 1.0), ((LH, RH), config.hands_sep_m, config.hands_weight)):
        if not (ok[a] and ok[b]):
            continue
        d = [pts[b][i] - pts[a][i] for i in range(3)]
        sep = math.hypot(d[0], d[1])
        if sep < 1e-3 or not math.isfinite(sep):
            continue
        w = w0 * min(1.0, sep / sep_full)
        if a == LF and abs(d[2]) > config.lift_m:
            w *= config.lifted_weight
        vx += w * d[0] / sep
        vy += w * d[1] / sep
    weight = math.hypot(vx, vy)
    return (math.atan2(vy, vx), weight) if weight > 0 else (0.0, 0.0)


def estimate(blobs_m: np.ndarray, good: np.ndarray, state: HeadingState, t_ns: int,
             config: HeadingConfig = HeadingConfig()) -> tuple[float, HeadingState]:
    """The heading at `t_ns` (radians; 0 faces +y, positive turns left) and the new state."""
    if not config.enabled:
        return config.initial_rad, state
    angle, weight = measure(blobs_m, good, config)
    if state.heading_rad is None:
        if weight >= config.start_weight:
            return angle, HeadingState(angle, int(t_ns))
        return config.initial_rad, state
    if weight <= 0:
        return state.heading_rad, HeadingState(state.heading_rad, int(t_ns))
    dt = max(0.0, (int(t_ns) - (state.t_ns if state.t_ns is not None else int(t_ns))) / 1e9)
    gain = 1.0 - math.exp(-dt * min(1.0, weight) / config.tau_s)
    step = _wrap(angle - state.heading_rad) * gain
    limit = config.max_rate_rad_s * dt
    heading = _wrap(state.heading_rad + max(-limit, min(limit, step)))
    return heading, HeadingState(heading, int(t_ns))


def view_deg(camera_centre_m: np.ndarray, subject_m: np.ndarray, heading_rad: float) -> float:
    """Where a camera stands as a subject at `subject_m` facing `heading_rad` sees it: degrees in
    (−180, 180], 0 in front, positive towards the subject's right (`hal.calibration.view_deg`'s
    convention, for the edges' [tracker] view_deg)."""
    bearing = math.degrees(math.atan2(float(camera_centre_m[1] - subject_m[1]), float(camera_centre_m[0] - subject_m[0])))
    facing = 90.0 + math.degrees(heading_rad)
    d = (facing - bearing) % 360.0
    return d - 360.0 if d > 180.0 else d

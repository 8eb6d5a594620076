# SPDX-License-Identifier: MIT
"""Where the subject's torso blob sits on the trunk, measured on the subject.

The body model (`host.body.BodyDims.from_height`) puts the joints at Drillis–Contini fractions
of the stature, which hold across people, but the torso blob is not a joint: it is the centroid
of whatever the shirt's colour covers, and where that lies on the trunk depends on the shirt
(tucked in or not, a collar, a jacket) and on the build. The model assumes 0.740 H (0.195 H
below the head's centre); a shirt that covers the trunk down to the hips puts it near 0.72 H.
Every shoulder and hip is placed from the torso blob, so an error there moves all four limb
roots by the same amount, and every elbow and knee with them: on perfect blobs from a performer
whose blob sits at 0.719 H, knees are 99 mm median from the truth with the assumed position and
32 mm with the measured one (elbows 97 → 86 mm; `blobcap-host bench --suite` measures it through
the whole pipeline).

What the cameras do show is the distance from the head blob to the torso blob, and the head is
a rigid part whose centre the model places well (0.935 H). So the median of that distance over
the frames where both are fused (`samples` of them before the first estimate, the most recent
`window` after) moves the torso blob along the trunk: shoulders, neck and hips keep their heights
above the floor, only their offsets from the blob change. The estimate is kept within
`range_h` of the stature (a tracking error must not build a body with no neck).

The arms' length is the second thing the cameras show. The model's arm (0.386 H, shoulder to hand
centre) is a population average; the CMU and karate performers in `../shared/data` have arms 8–16 %
shorter than it for their statures, and an arm too long for the hands bends its elbow where the
performer's is straight (on perfect blobs the elbows of those clips are 69–101 mm median from the
truth with the model's arm and 44–65 mm with the measured one, `blobcap-host bench --oracle`). A
hand can never be farther from its shoulder than the arm is long, and people stretch their arms
now and then, so `ArmReach` keeps the distance from each solved shoulder to its fused hand, and
its `percentile` (99th) over the recent frames is the reach. Only a reach shorter than the
model's is taken (`reach_range` ends at 1): every error there is (a shoulder placed from the
torso blob and the heading rather than seen, a hand fused in a wrong place) spreads the
distances both ways, and a high percentile of a spread distribution reads long. Measured through
the whole pipeline (`blobcap-host bench --suite`), the live reach read 5–8 % *longer* than the
model's on `walk` (ring) and on the karate clips, whose performers' arms are 11 % shorter: their
headings are 17–81° off, which swings the shoulders round the torso. So a short reading is
evidence, a long one is not. Within `band` (5 %) of the model's the model is kept (the
simulator's own performer, whose shoulders are wider than the model's, reads 2–3 % long on
perfect blobs). Otherwise the arm's three segments are scaled to the reach (`scale_arms`). The
first estimate waits for `arm_samples` (3 s of both hands): a performer who has not yet
stretched reads short. The legs are not measured this way: a standing leg is
nearly straight, but its length from the torso blob mixes the hip's height with the thigh's, and
on perfect blobs scaling it did not bring the knees closer.

`adjust`, `scale_arms` are pure; `HeadTorso` and `ArmReach` hold the samples. The pipeline
re-makes its dims when an estimate changes (every `update_every` samples at most).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from host.body import BodyDims

__all__ = ["SubjectConfig", "HeadTorso", "ArmReach", "StatureCheck", "adjust", "scale_arms", "arm_reach_m"]

HEAD, TORSO = 0, 5
HANDS = (1, 2)


@dataclass(frozen=True)
class SubjectConfig:
    """samples: fused frames before the first estimate (1 s at 30 fps). window: the most recent
    samples the estimate is the median of. update_every: samples between estimates. range_h:
    the plausible head–torso distances, as shares of the stature. enabled: False keeps the
    model's placement."""

    samples: int = 30
    window: int = 900
    update_every: int = 30
    range_h: tuple[float, float] = (0.16, 0.26)
    enabled: bool = True
    arms: bool = True
    """Measure the arms' reach (`ArmReach`); False keeps the model's arm lengths."""
    arm_samples: int = 180
    """Fused hand frames (both hands together) before the first reach estimate: 3 s of both."""
    arm_window: int = 3600
    """The most recent hand samples the reach is taken over (a minute of both hands)."""
    percentile: float = 99.0
    band: float = 0.05
    """Within this share of the model's reach the model's arms are kept."""
    reach_range: tuple[float, float] = (0.8, 1.0)
    """The scale of the model's arms the estimate is kept within (module docstring: not above 1)."""
    arm_update_every: int = 300
    """Hand samples between reach estimates after the first (5 s of both hands): an arm does not
    change, and a percentile of a minute's samples is the subject's costliest per-pose step."""
    stature_samples: int = 300
    """Fused head frames (10 s) after which the head's height is checked against height_m, once."""
    stature_range: tuple[float, float] = (0.90, 1.06)
    """The head's 99th-percentile height as a share of where the model stands it (0.935 H) that
    passes without a warning (`StatureCheck`)."""

    def __post_init__(self) -> None:
        if not (1 <= self.samples <= self.window and self.update_every >= 1):
            raise ValueError("SubjectConfig: 1 <= samples <= window, update_every >= 1")
        lo, hi = self.range_h
        if not 0 < lo < hi < 1:
            raise ValueError(f"SubjectConfig.range_h must be 0 < low < high < 1 (shares of stature), got {self.range_h!r}")
        if not (1 <= self.arm_samples <= self.arm_window and self.arm_update_every >= 1):
            raise ValueError("SubjectConfig: 1 <= arm_samples <= arm_window, arm_update_every >= 1")
        if not 50.0 <= self.percentile <= 100.0:
            raise ValueError(f"SubjectConfig.percentile must be 50-100 (the reach is a high percentile), got {self.percentile!r}")
        if not 0.0 <= self.band < 0.5:
            raise ValueError(f"SubjectConfig.band must be 0 <= band < 0.5 (a share of the model's reach), got {self.band!r}")
        slo, shi = self.stature_range
        if not (self.stature_samples >= 1 and 0 < slo < 1 < shi):
            raise ValueError(f"SubjectConfig: stature_samples >= 1 and stature_range low < 1 < high, got "
                             f"{self.stature_samples!r}, {self.stature_range!r}")
        lo, hi = self.reach_range
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"SubjectConfig.reach_range must be 0 < low <= high <= 1 (scales of the model's arm: "
                             f"a long reading is no evidence, see host.subject), got {self.reach_range!r}")


def adjust(dims: BodyDims, head_torso_m: float) -> BodyDims:
    """`dims` with the torso blob `head_torso_m` below the head's centre instead of the model's
    neck_m + head_m: the shoulder line, neck and hips keep their places on the body, so the
    offsets to them from the blob change by the same amount."""
    shift = float(head_torso_m) - (dims.neck_m + dims.head_m)       # > 0: the blob sits lower
    return dataclasses.replace(dims, torso_up_m=dims.torso_up_m + shift, neck_m=dims.neck_m + shift,
                               torso_down_m=dims.torso_down_m - shift)


def arm_reach_m(dims: BodyDims) -> float:
    """Shoulder → hand centre with the arm straight (the hand is on the forearm's axis)."""
    return dims.upper_arm_m + dims.forearm_m + dims.hand_m


def scale_arms(dims: BodyDims, reach_m: float) -> BodyDims:
    """`dims` with the upper arm, forearm and hand scaled together so the straight arm reaches
    `reach_m`: their proportions are the model's, their sum the subject's."""
    k = float(reach_m) / arm_reach_m(dims)
    return dataclasses.replace(dims, upper_arm_m=dims.upper_arm_m * k, forearm_m=dims.forearm_m * k,
                               hand_m=dims.hand_m * k)


class HeadTorso:
    """The head–torso distance of one subject: the median of the recent fused frames'."""

    def __init__(self, config: SubjectConfig, height_m: float) -> None:
        self.config = config
        self.height_m = float(height_m)
        self._samples: deque[float] = deque(maxlen=config.window)
        self._since = 0
        self.value_m: float | None = None

    def add(self, points_m: np.ndarray, fused: np.ndarray) -> bool:
        """One frame's 6×3 points and 6 fused flags. True when the estimate changed."""
        if not (self.config.enabled and fused[HEAD] and fused[TORSO]):
            return False
        h, t = points_m[HEAD], points_m[TORSO]
        d = math.sqrt((h[0] - t[0]) ** 2 + (h[1] - t[1]) ** 2 + (h[2] - t[2]) ** 2)
        if not math.isfinite(d):
            return False
        self._samples.append(d)
        self._since += 1
        if len(self._samples) < self.config.samples or (self.value_m is not None and self._since < self.config.update_every):
            return False
        self._since = 0
        lo, hi = self.config.range_h
        value = min(max(float(np.median(self._samples)), lo * self.height_m), hi * self.height_m)
        changed = self.value_m is None or abs(value - self.value_m) > 1e-4
        self.value_m = value
        return changed


_HEAD_CENTRE_H = 0.935    # the head's centre above the floor standing, in statures (`BodyDims.from_height`)


class StatureCheck:
    """Whether the subject is as tall as `height_m` says, from the head blob, once.

    Every length of the body model comes from the height the operator gives (`--height`,
    `[pipeline] height_m`), and 4 cm too much moves the knees' medians on perfect blobs by 12–41 mm;
    the default 1.75 m left in place for a shorter performer is the usual slip. The head's
    centre stands at 0.935 of the stature, and people stand up now and then: over the suite's
    clips the 99th percentile of its height is 0.88–0.99 of the stature (0.88: the punch, a
    low stance throughout; 0.99: CMU 14_14's jumps). So after `stature_samples` fused frames,
    a 99th percentile outside `stature_range` of 0.935 · height_m says the height is wrong
    (a 1.55 m performer under the default 1.75 reads 0.89; under 1.65 a 1.75 m one reads 1.06):
    `add` returns the line to warn with, once. The model is not changed: a crouching performer
    reads short, and the operator knows the height."""

    def __init__(self, config: SubjectConfig, height_m: float) -> None:
        self.config = config
        self.height_m = float(height_m)
        self._z: list[float] = []
        self.stature_m: float | None = None

    def add(self, head_m: Sequence[float], fused: bool) -> str | None:
        """One frame's head point (3, m) and whether it was fused. A warning line, once, when
        the check fails; None otherwise."""
        if self.stature_m is not None or not (self.config.enabled and fused):
            return None
        self._z.append(float(head_m[2]))
        if len(self._z) < self.config.stature_samples:
            return None
        high = float(np.percentile(self._z, 99))
        self._z = []
        self.stature_m = high / _HEAD_CENTRE_H
        share = self.stature_m / self.height_m
        lo, hi = self.config.stature_range
        if lo <= share <= hi:
            return None
        standing = _HEAD_CENTRE_H * self.height_m
        where = "above where" if share > hi else "below where"
        return (f"subject: the head stood at most {high:.2f} m high (99th percentile of {self.config.stature_samples} "
                f"frames), {where} a {self.height_m:.2f} m subject's stands ({standing:.2f} m), as a "
                f"{self.stature_m:.2f} m subject's would: if the performer is not {self.height_m:.2f} m tall, "
                f"give their height ([pipeline] height_m, --height); every body length comes from it")


class ArmReach:
    """How far the subject's hands reach from their shoulders (module docstring): None, or the
    reach to use, metres, once `arm_samples` hand frames are in."""

    def __init__(self, config: SubjectConfig, model_reach_m: float) -> None:
        self.config = config
        self.model_reach_m = float(model_reach_m)
        self._samples: deque[float] = deque(maxlen=config.arm_window)
        self._since = 0
        self.measured_m: float | None = None
        """The percentile itself, before the band and range: for the log and the report."""
        self.value_m: float | None = None

    def add(self, points_m: Sequence[Sequence[float]], shoulders_m: Sequence[Sequence[float]],
            fused: Sequence[bool]) -> bool:
        """One frame's 6×3 blob points, the solved 2×3 shoulders (left, right) and the 6 fused
        flags. True when the reach to use changed."""
        c = self.config
        if not (c.enabled and c.arms and fused[TORSO]):
            return False
        for hand, s in zip(HANDS, shoulders_m):
            if fused[hand]:
                p = points_m[hand]
                d = math.sqrt((p[0] - s[0]) ** 2 + (p[1] - s[1]) ** 2 + (p[2] - s[2]) ** 2)
                if math.isfinite(d):
                    self._samples.append(d)
                    self._since += 1
        if len(self._samples) < c.arm_samples or (self.measured_m is not None and self._since < c.arm_update_every):
            return False
        self._since = 0
        self.measured_m = float(np.percentile(np.fromiter(self._samples, float, len(self._samples)), c.percentile))
        scale = self.measured_m / self.model_reach_m
        lo, hi = c.reach_range
        value = None if scale >= 1.0 - c.band else min(max(scale, lo), hi) * self.model_reach_m   # long: no evidence
        changed = value != self.value_m and (value is None or self.value_m is None or abs(value - self.value_m) > 1e-4)
        if changed:
            self.value_m = value
        return changed

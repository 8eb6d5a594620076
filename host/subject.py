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

`measure` is pure (one distance in, nothing kept); `HeadTorso` holds the samples; `adjust` makes
the dims. The pipeline re-makes its dims every `update_every` samples.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from host.body import BodyDims

__all__ = ["SubjectConfig", "HeadTorso", "adjust"]

HEAD, TORSO = 0, 5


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

    def __post_init__(self) -> None:
        if not (1 <= self.samples <= self.window and self.update_every >= 1):
            raise ValueError("SubjectConfig: 1 <= samples <= window, update_every >= 1")
        lo, hi = self.range_h
        if not 0 < lo < hi < 1:
            raise ValueError(f"SubjectConfig.range_h must be 0 < low < high < 1 (shares of stature), got {self.range_h!r}")


def adjust(dims: BodyDims, head_torso_m: float) -> BodyDims:
    """`dims` with the torso blob `head_torso_m` below the head's centre instead of the model's
    neck_m + head_m: the shoulder line, neck and hips keep their places on the body, so the
    offsets to them from the blob change by the same amount."""
    shift = float(head_torso_m) - (dims.neck_m + dims.head_m)       # > 0: the blob sits lower
    return dataclasses.replace(dims, torso_up_m=dims.torso_up_m + shift, neck_m=dims.neck_m + shift,
                               torso_down_m=dims.torso_down_m - shift)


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

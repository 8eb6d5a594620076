# SPDX-License-Identifier: MIT
"""Which way each foot points, from the shape of its blob: where the ankle is.

The IK's legs reach for the ankles, not the foot blobs: an ankle is its foot blob's centre less
the foot's offset (`BodyDims.foot_offset_m`, forward along the foot and down). With the heading
alone to say which way the foot points, every foot is taken to point where the body faces. Real
feet often do not. A karate stance turns the back foot out by 30–90°, a kick points the toes
down the shin, a walker's feet splay. The ankle is then off by up to twice the 0.1 m offset
times sin(Δ/2). With perfect blobs, the true heading and the performer's own proportions
(`blobcap-host bench --oracle`'s setting), the ankle was 41–49 mm from the truth median on the
three karate clips and 21–23 mm on the CMU ones. From the foot's own direction it was 5–9 mm.

A sock or a shoe is long along the toes and narrow across, and every camera sends its blob's
second moments. As for the torso (`host.heading.covariance_3d`), three views or more give the
blob's 3-D covariance. Its major axis is the foot's long axis, pitch included, known up to its
sign. The sign taken is the one whose toes point forward of the heading where the axis runs within
60° of the facing line. Nearer across it, where a foot turned out by 80° and a heading 15° off
would flip it (5 % of the ring's punch's axes did), the foot's own previous direction decides:
a foot does not spin between two poses. (The previous direction first, the heading only where
the two disagree by more than 60°, follows a roundhouse kick's standing foot as it pivots past
90° from the hips' facing, but it carries a wrong sign on: on the suite's takes it took the
arc's punch's ankle p95 from 83 to 153 mm and its roundhouse kick's from 58 to 149.) The ankle
is then the blob's centre less the offset along that axis (forward) and along the axis's own
"up" (world +z made ⟂ to it). Measured on the suite's 20 rendered takes (the edges' real blobs
and moments, the host's own fused points and heading), heading → own axis: the ankles' error,
mean of the rows' medians, 31.0 → 14.2 mm and of their p95s 70 → 55 (the arc's punch 60/107 →
30/88, front kick 49/98 → 21/63, `exercise` 14/30 → 8/13); the knees' mean median 68.1 → 63.4.

A view is left out where its two feet touch (fusion's `Observations.shared`,
`host.fusion.touching`): the k-means' split of their shared pixels gives neither foot its own
shape. The axis is used only when the blob is
clearly longer one way (`min_elongation`, the major variance over the middle one: a shoe seen
well gives ~6–7) and the fit is an ellipsoid at all (both larger variances > 0). Otherwise the
heading's foot is kept. (Axes 25° or more off had a median elongation of 3.2 on `turn`, good
ones 5.4, but a bar of 3.5 helped some rows' ankle p95 as much as it hurt others: the 20 suite
rows' p95s summed 1090 mm at 2 and 1112 at 3.5, and at 4.5 it was worse on most of them.)

Pure: a point, moments and the cameras' geometry in, a direction out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.heading import covariance_3d

__all__ = ["FeetConfig", "foot_axis", "foot_axis_of", "major_axis"]


@dataclass(frozen=True)
class FeetConfig:
    """enabled: place the ankles along each foot's measured axis (False: along the heading, as
    the paper's flat foot). min_views: views of the foot (not touching the other) the axis
    needs, at least three: two leave Σ₃ one unknown short (r₁r₂ᵀ + r₂r₁ᵀ, r the two rays, is in
    neither image). min_elongation: the major variance over the middle one below which the blob
    says nothing of its direction. every: the axes are measured on every n-th pose and held
    between; on the torso's poses (`HeadingConfig.torso_every`, 3) when they are equal, where
    the torso and both feet are fitted in one call (~45 µs with 8 cameras) and the poses in
    between pay nothing. There the ankle is the foot blob of the moment less the offset along the
    held axis (every pose instead gave no better p95 on the suite's takes). heading_sign_rad:
    the heading gives the axis its sign (toes forward) where the axis runs within this of the
    facing line, either way; nearer across it the foot's previous direction does."""

    enabled: bool = True
    min_views: int = 3
    min_elongation: float = 2.0
    every: int = 3
    heading_sign_rad: float = math.radians(60.0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.heading_sign_rad <= math.pi / 2:
            raise ValueError(f"FeetConfig.heading_sign_rad must be in [0, π/2], got {self.heading_sign_rad!r}")
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ValueError(f"FeetConfig.every must be a whole number >= 1 (measure on every n-th pose), got {self.every!r}")
        if not (isinstance(self.min_views, int) and self.min_views >= 3):
            raise ValueError(f"FeetConfig.min_views must be a whole number >= 3 (two views leave Σ₃ one unknown "
                             f"short), got {self.min_views!r}")
        if not (isinstance(self.min_elongation, (int, float)) and self.min_elongation > 1.0):
            raise ValueError(f"FeetConfig.min_elongation must be > 1 (the major variance over the middle one), "
                             f"got {self.min_elongation!r}")


def major_axis(xx: float, yy: float, zz: float, xy: float, xz: float, yz: float
               ) -> tuple[tuple[float, float], tuple[float, float, float]] | None:
    """((largest, middle eigenvalue), the largest's unit eigenvector) of the symmetric 3×3 with
    these entries, or None where they are all alike (no axis). Closed form (the trigonometric
    solution of the characteristic cubic, O. K. Smith 1961, and a cross product of two rows of
    Σ − λ₁I): several times cheaper in Python than numpy.linalg.eigh on one 3×3."""
    q = (xx + yy + zz) / 3.0
    off = xy * xy + xz * xz + yz * yz
    a, b, c = xx - q, yy - q, zz - q
    p2 = a * a + b * b + c * c + 2.0 * off
    if not p2 > 1e-30 * (q * q + 1e-300):
        return None
    p = math.sqrt(p2 / 6.0)
    a, b, c, d, e, f = a / p, b / p, c / p, xy / p, xz / p, yz / p
    r = 0.5 * (a * (b * c - f * f) - d * (d * c - f * e) + e * (d * f - b * e))      # det(B) / 2
    phi = math.acos(max(-1.0, min(1.0, r))) / 3.0
    l1 = q + 2.0 * p * math.cos(phi)
    l3 = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    r0, r1, r2 = (xx - l1, xy, xz), (xy, yy - l1, yz), (xz, yz, zz - l1)
    best, n2 = None, 0.0
    for u, w in ((r0, r1), (r0, r2), (r1, r2)):
        v = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
        m = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        if m > n2:
            best, n2 = v, m
    if best is None:
        return None
    n = math.sqrt(n2)
    return (l1, l2), (best[0] / n, best[1] / n, best[2] / n)


def foot_axis(point_m: np.ndarray, moments_px2: np.ndarray, R: np.ndarray, centres_m: np.ndarray,
              focal_px: np.ndarray, heading_rad: float, config: FeetConfig = FeetConfig(),
              previous: tuple[float, float, float] | None = None) -> tuple[float, float, float] | None:
    """The foot's toe direction (a world unit vector) from its blob's moments in V views, or None
    where they do not say (module docstring).

    point_m: 3, the fused foot point. moments_px2: V×3 (sxx, sxy, syy), px². R: V×3×3
    world→camera; centres_m: V×3; focal_px: V×2. heading_rad: the body's facing (`host.heading`),
    which picks the axis's sign: toes forward of it. previous: this foot's last measured
    direction, which picks the sign instead where the axis runs within `heading_sign_rad` of
    across the facing."""
    if len(moments_px2) < config.min_views:
        return None
    return foot_axis_of(covariance_3d(point_m, moments_px2, R, centres_m, focal_px), len(moments_px2), heading_rad,
                        config, previous)


def foot_axis_of(fit: tuple | None, views: int, heading_rad: float, config: FeetConfig = FeetConfig(),
                 previous: tuple[float, float, float] | None = None) -> tuple[float, float, float] | None:
    """`foot_axis` from the foot blob's `host.heading.covariance_3d` fit in `views` views."""
    if fit is None or views < config.min_views:
        return None
    got = major_axis(*fit[0].tolist())
    if got is None:
        return None
    (l1, l2), (ex, ey, ez) = got
    if not (l2 > 0.0 and l1 >= config.min_elongation * l2):
        return None
    along = ey * math.cos(heading_rad) - ex * math.sin(heading_rad)          # · the facing
    if previous is not None and abs(along) < math.cos(config.heading_sign_rad) * math.hypot(ex, ey):
        # Nearly across the facing (a foot turned out ~90°, the heading a little off): the heading
        # cannot tell toe from heel there, but a foot does not spin between two poses.
        along = ex * previous[0] + ey * previous[1] + ez * previous[2]
    if along < 0.0:
        ex, ey, ez = -ex, -ey, -ez
    return ex, ey, ez

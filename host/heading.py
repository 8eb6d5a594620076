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

The feet fail where they stand front to back (a stride, a karate stance: `walk` 17°, the karate
clips 38–81° median error). Feet farther apart than twice a hip width mostly are (a step, a
stance), so from `stance_m` (0.5 m) their weight falls, to nothing at 0.9 m: on the suite's
takes the mean of the rows' median errors went 10.5 → 8.8° (the ring's front kick 16 → 6°, its
roundhouse kick 43 → 36°, its punch 18 → 12°, `walk` 19 → 14°; worst, CMU 131_01 on the ring
12 → 15°); the other settings tried, from (0.4, 0.6) to (0.6, 1.0) m, give 8.8–9.3°, (0.7, 1.2)
10.0°: a plateau, not a peak. And there the torso says more (`torso_axis`). The shirt's blob is
wider across the body than through it (a chest is ~0.35 m by ~0.22 m), and every camera sends its
second moments, which are the projection of the blob's 3-D covariance: Σ₂ = J Σ₃ Jᵀ, J the
camera's 2×3 Jacobian at the fused torso point. Three numbers per view against six unknowns, so
three views or more give Σ₃ by least squares, and the major axis of its horizontal part is the
body's left-right line, known up to its sign. The sign is the one nearer the frame's own hands'
and feet's vector where that runs within `torso_sign_rad` (60°) of the line, else the one nearer
the current heading: from the heading alone, a heading once reversed (labels crossed at start-up,
say) stayed reversed for good, the torso outvoting the feet (6 of the suite's 10 arc rows started
reversed never came back; now all 20 are right within 1.7 s, and `walk` on the ring went 33 → 19°,
its heading no longer dragging the line's sign). The axis joins that vector with
`torso_weight` (four foot pairs' worth), full while its standard error (from the fit's residual
and how well the views' directions pin it down) is within `torso_sigma_rad` (20°). That σ is
pessimistic where the arms stretch the blob differently in each view (`exercise`'s raised arms:
σ ≈ 28° for a 3° error), so a 10° σ₀ left the axis too little say where the feet are wrong.
Chosen on the whole suite (every clip, both rigs; the mean of the rows' median errors is 13.5° at
2 and 10°, 11.2° at 4 and 20°, and 10.9–11.0° anywhere from 4 to 8 and 20° to 30°: a plateau,
not a peak). Measured on the suite's takes against the performer's true facing: the karate
clips 16–36° → 7–24° median on the arc, 25–44° → 16–43° on the ring, `walk` 9–10° on the arc,
where the heading from the hands and feet alone was 22–46° off. Weakest: `walk` on the ring,
19° (21° from the hands and feet alone): long sleeves swung forward and back stretch the blob
through the body in every view alike, so its σ does not show it. A pinhole J (no
lens distortion, which moves a blob's shape by well under its own noise at these focal lengths)
keeps it to a few small array operations a frame.

Pure: blobs, moments and time in, heading and state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

__all__ = ["HeadingConfig", "HeadingState", "covariance_3d", "covariances_3d", "estimate", "torso_axis", "torso_axis_of",
           "view_deg", "wrap_rad"]

LH, RH, LF, RF = 1, 2, 3, 4


@dataclass(frozen=True)
class HeadingConfig:
    """tau_s: the filter's time constant at full weight. max_rate_rad_s: the fastest turn
    followed (a pirouette is ~2 turns/s). feet_sep_m, hands_sep_m: separations at which a pair
    counts fully. hands_weight: a hand pair's weight against a foot pair's. lift_m: a foot this
    far above the other is off the floor (its pair counts `lifted_weight`). stance_m: feet farther
    apart than the first stand in a stride or a stance, front to back more than across, and
    count less and less, not at all from the second (None: always fully). start_weight: the total
    weight a first frame needs to set the heading. torso_weight: the torso's left-right axis
    (`torso_axis`) against a foot pair, 0 to leave it out; torso_sigma_rad: the axis's standard
    error up to which it counts fully (beyond, as (σ₀/σ)²); torso_every: the axis is measured on
    every n-th pose and held between (it is the heading's one costly part: ~35 µs with 8 cameras;
    held for 5 poses, 0.17 s, it lagged a roundhouse kick's hips: every 3rd took the suite's mean
    elbow and knee median 67.9 → 66.9 mm and mean p95 154.8 → 151.9, 16 of 80 medians better by
    more than 2 mm and one worse by 2.6; every pose gave the same, at 3× the cost). torso_sign_rad:
    the frame's own hands' and feet's vector, with at least `start_weight`, gives the torso's line its
    sign when within this angle of it (else the current heading does). enabled: False keeps
    `initial_rad`."""

    tau_s: float = 0.25
    max_rate_rad_s: float = 12.0
    feet_sep_m: float = 0.2
    hands_sep_m: float = 0.35
    hands_weight: float = 0.33
    lift_m: float = 0.12
    lifted_weight: float = 0.0
    stance_m: tuple[float, float] | None = (0.5, 0.9)
    start_weight: float = 0.5
    torso_weight: float = 4.0
    torso_sigma_rad: float = math.radians(20.0)
    torso_every: int = 3
    torso_sign_rad: float = math.radians(60.0)
    initial_rad: float = 0.0
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (self.tau_s > 0 and self.max_rate_rad_s > 0 and self.feet_sep_m > 0 and self.hands_sep_m > 0):
            raise ValueError("tau_s, max_rate_rad_s, feet_sep_m and hands_sep_m must be > 0")
        if not (self.hands_weight >= 0 and self.lift_m > 0 and self.lifted_weight >= 0 and self.start_weight >= 0 and math.isfinite(self.initial_rad)):
            raise ValueError("hands_weight >= 0, lift_m > 0, start_weight >= 0 and a finite initial_rad")
        if self.stance_m is not None and not (0 < self.stance_m[0] < self.stance_m[1]):
            raise ValueError(f"HeadingConfig: stance_m must be None or (start, end) metres with 0 < start < end, "
                             f"got {self.stance_m!r}")
        if not 0 <= self.torso_sign_rad <= math.pi / 2:
            raise ValueError(f"HeadingConfig: torso_sign_rad must be in [0, π/2], got {self.torso_sign_rad!r}")
        if not (self.torso_weight >= 0 and self.torso_sigma_rad > 0 and isinstance(self.torso_every, int)
                and self.torso_every >= 1):
            raise ValueError(f"HeadingConfig: torso_weight >= 0, torso_sigma_rad > 0 and torso_every a whole number "
                             f">= 1, got {self.torso_weight!r}, {self.torso_sigma_rad!r}, {self.torso_every!r}")


class HeadingState(NamedTuple):
    """heading_rad: the current estimate (None: not yet set); t_ns: when it was last updated.
    (A named tuple, not a frozen dataclass: one is made per pose, and this is cheaper.)"""

    heading_rad: float | None = None
    t_ns: int | None = None


def wrap_rad(a: float) -> float:
    """An angle in radians as the same direction in [−π, π)."""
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
        if a == LF:
            if abs(d[2]) > config.lift_m:
                w *= config.lifted_weight
            if config.stance_m is not None and sep > config.stance_m[0]:
                lo, hi = config.stance_m
                w *= max(0.0, (hi - sep) / (hi - lo))
        vx += w * d[0] / sep
        vy += w * d[1] / sep
    weight = math.hypot(vx, vy)
    return (math.atan2(vy, vx), weight) if weight > 0 else (0.0, 0.0)


# Σ₃'s six unknowns (xx, yy, zz, xy, xz, yz): u Σ w = Σ_k (u_I w_K + u_K w_I) h_k S_k over them,
# for the (u, w) pairs of a view's three moments (sxx: a·a, syy: b·b, sxy: a·b; _P, _Q pick a or b).
_I = np.array([0, 1, 2, 0, 0, 1])
_K = np.array([0, 1, 2, 1, 2, 2])
_H = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
_P, _Q = np.array([0, 1, 0]), np.array([0, 1, 1])
_MOMENTS = np.array([0, 2, 1])          # (sxx, sxy, syy) → the rows' order (uu, vv, uv)


def covariance_3d(point_m: np.ndarray, moments_px2: np.ndarray, R: np.ndarray, centres_m: np.ndarray,
                  focal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """A blob's 3-D covariance from its second moments in V views: Σ₂ = J Σ₃ Jᵀ by least squares
    (module docstring; `torso_axis` and `host.feet.foot_axis` read it). It needs three views:
    two leave one unknown free (r₁r₂ᵀ + r₂r₁ᵀ, r the rays, projects to nothing in either image),
    so their solution is whatever rounding makes it; callers check the count.

    point_m: 3, the fused blob point. moments_px2: V×3 (sxx, sxy, syy) in each view, px².
    R: V×3×3 world→camera rotations; centres_m: V×3 camera centres; focal_px: V×2 (fx, fy).
    Returns (Σ₃'s six entries xx, yy, zz, xy, xz, yz in m², the 3V×6 design, the 3V moments, the
    6×6 (AᵀA)⁻¹), or None for a view behind the point or views that cannot pin Σ₃ down."""
    return covariances_3d(np.asarray(point_m, dtype=np.float64)[None], np.asarray(moments_px2, dtype=np.float64)[None],
                          np.ones((1, len(moments_px2)), dtype=bool), R, centres_m, focal_px)[0]


def covariances_3d(points_m: np.ndarray, moments_px2: np.ndarray, seen: np.ndarray, R: np.ndarray,
                   centres_m: np.ndarray, focal_px: np.ndarray) -> list:
    """`covariance_3d` for N blobs of one instant at once (the torso and both feet), the views each
    was seen in marked: one set of array operations for all of them, where N calls cost N times
    numpy's per-call overhead, most of one call's time.

    points_m: N×3. moments_px2: N×V×3 (anything where not seen). seen: N×V bool. R, centres_m,
    focal_px: the V cameras' (as `covariance_3d`). Returns N of `covariance_3d`'s results (its
    design and moments with a zero row per view not seen, which leaves the fit as it is)."""
    seen = np.asarray(seen, dtype=bool)
    N, V = seen.shape
    # The pinhole Jacobian's rows (px per m): f/z · (R_row − (x/z) R_2), for the image's u and v.
    xc = np.einsum("vij,nvj->nvi", R, points_m[:, None, :] - centres_m[None])    # N×V×3
    z = xc[..., 2:3]
    behind = ((z[..., 0] <= 0) & seen).any(axis=1)
    z = np.where(seen[..., None], z, 1.0)                                       # unseen views: any finite depth
    J = (focal_px / z)[..., None] * (R[None, :, :2, :] - (xc[..., :2] / z)[..., None] * R[None, :, 2:3, :])
    JP, JQ = J[:, :, _P], J[:, :, _Q]                                           # N×V×3×3 each
    A = (JP[..., _I] * JQ[..., _K] + JP[..., _K] * JQ[..., _I]) * _H              # N×V×3×6
    A = (A * seen[..., None, None]).reshape(N, 3 * V, 6)
    y = (moments_px2[:, :, _MOMENTS] * seen[..., None]).reshape(N, 3 * V)
    AtA = np.einsum("nki,nkj->nij", A, A)
    Aty = np.einsum("nki,nk->ni", A, y)
    # cv2's inverse, not numpy's: the same LU, without numpy.linalg's per-call checks, which cost
    # more than the 6×6 itself.
    out = []
    for n in range(N):
        if behind[n]:
            out.append(None)
            continue
        ok, Ninv = cv2.invert(AtA[n], flags=cv2.DECOMP_LU)
        out.append((Ninv @ Aty[n], A[n], y[n], Ninv) if ok else None)
    return out


def torso_axis(point_m: np.ndarray, moments_px2: np.ndarray, R: np.ndarray, centres_m: np.ndarray,
               focal_px: np.ndarray) -> tuple[float, float]:
    """The torso's left-right line from its blob's second moments in V views (module docstring).

    point_m: 3, the fused torso point. moments_px2: V×3 (sxx, sxy, syy) in each view, px².
    R: V×3×3 world→camera rotations; centres_m: V×3 camera centres; focal_px: V×2 (fx, fy).
    Returns (the axis's angle in [0, π) from world +x, its standard error, radians); the error is
    inf with fewer than three views, views behind, or a shape no ellipsoid makes.
    """
    V = len(moments_px2)
    if V < 3:
        return 0.0, math.inf
    return torso_axis_of(covariance_3d(point_m, moments_px2, R, centres_m, focal_px), V)


def torso_axis_of(fit: tuple | None, V: int) -> tuple[float, float]:
    """`torso_axis` from the torso blob's `covariance_3d` fit in V views (None: inf)."""
    if fit is None or V < 3:
        return 0.0, math.inf
    sol, A, y, Ninv = fit
    xx, yy, _, xy = sol[:4].tolist()
    # The horizontal block's major axis, closed form, and its uncertainty: the residual's variance
    # (views that disagree, e.g. an arm across the shirt in one of them) through (AᵀA)⁻¹ and the
    # angle's gradient. Where the views cannot tell xy apart (cameras whose image rows run along
    # only two horizontal directions, as four cameras 90° apart do) (AᵀA)⁻¹ is huge and so is σ.
    dxy = xx - yy
    r2 = dxy * dxy + 4.0 * xy * xy
    if not (r2 > 0.0 and xx + yy > math.sqrt(r2)):          # both horizontal spreads > 0
        return 0.0, math.inf
    resid = A @ sol - y
    dof = 3 * V - 6
    s2 = float(resid @ resid) / dof if dof > 0 else 0.0
    s2 = max(s2, 1e-6 * float(y @ y) / (3 * V))            # no fit is better than the moments' own rounding
    gx, gy, gxy = -xy / r2, xy / r2, dxy / r2                # d angle / d (xx, yy, xy)
    (n00, n01, _, n03), (_, n11, _, n13), _, (_, _, _, n33) = Ninv[:4, :4].tolist()
    var = (gx * gx * n00 + gy * gy * n11 + gxy * gxy * n33 + 2.0 * (gx * gy * n01 + gx * gxy * n03 + gy * gxy * n13)) * s2
    return (0.5 * math.atan2(2.0 * xy, dxy)) % math.pi, math.sqrt(max(0.0, var))


def estimate(blobs_m: np.ndarray, good: np.ndarray, state: HeadingState, t_ns: int,
             config: HeadingConfig = HeadingConfig(), torso: tuple[float, float] | None = None
             ) -> tuple[float, HeadingState]:
    """The heading at `t_ns` (radians; 0 faces +y, positive turns left) and the new state.
    torso: `torso_axis`'s (angle mod π, its standard error) for this frame, or None."""
    if not config.enabled:
        return config.initial_rad, state
    angle, weight = measure(blobs_m, good, config)
    if torso is not None and config.torso_weight > 0 and torso[1] < math.inf:
        ref = state.heading_rad if state.heading_rad is not None else (angle if weight > 0 else None)
        # The sign: this frame's own left-right vector's where it says enough and runs along the
        # line (feet side by side), else the current heading's (a stance across it says nothing).
        # Never only the heading's: a heading once reversed would keep its torso reversed.
        if weight >= config.start_weight and abs(abs(wrap_rad(torso[0] - angle)) - math.pi / 2) > \
                math.pi / 2 - config.torso_sign_rad:
            ref = angle
        if ref is not None:
            axis = torso[0] if abs(wrap_rad(torso[0] - ref)) <= math.pi / 2 else wrap_rad(torso[0] + math.pi)
            wt = config.torso_weight * min(1.0, (config.torso_sigma_rad / max(torso[1], 1e-9)) ** 2)
            vx = weight * math.cos(angle) + wt * math.cos(axis)
            vy = weight * math.sin(angle) + wt * math.sin(axis)
            angle, weight = math.atan2(vy, vx), math.hypot(vx, vy)
    if state.heading_rad is None:
        if weight >= config.start_weight:
            return angle, HeadingState(angle, int(t_ns))
        return config.initial_rad, state
    if weight <= 0:
        return state.heading_rad, HeadingState(state.heading_rad, int(t_ns))
    dt = max(0.0, (int(t_ns) - (state.t_ns if state.t_ns is not None else int(t_ns))) / 1e9)
    gain = 1.0 - math.exp(-dt * min(1.0, weight) / config.tau_s)
    step = wrap_rad(angle - state.heading_rad) * gain
    limit = config.max_rate_rad_s * dt
    heading = wrap_rad(state.heading_rad + max(-limit, min(limit, step)))
    return heading, HeadingState(heading, int(t_ns))


def view_deg(camera_centre_m: np.ndarray, subject_m: np.ndarray, heading_rad: float) -> float:
    """Where a camera stands as a subject at `subject_m` facing `heading_rad` sees it: degrees in
    (−180, 180], 0 in front, positive towards the subject's right (`hal.calibration.view_deg`'s
    convention, for the edges' [tracker] view_deg)."""
    bearing = math.degrees(math.atan2(float(camera_centre_m[1] - subject_m[1]), float(camera_centre_m[0] - subject_m[0])))
    facing = 90.0 + math.degrees(heading_rad)
    d = (facing - bearing) % 360.0
    return d - 360.0 if d > 180.0 else d

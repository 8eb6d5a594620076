# SPDX-License-Identifier: MIT
"""Which hand (foot) is the left one, decided from all views at once, before fusion.

Each edge names its hands and feet from its own view (`edge.blobs`: start-up heuristics from the
camera's bearing, then tracking), and a side or rear camera, or one whose performer has turned,
gets them crossed: measured on side cameras, 24–34 % of frames for hands and 18–41 % for feet.
Fusion then either outvotes the crossed view or, where it cannot, fuses a hand between the two.

Here the labels of every camera that sees both blobs of a pair are decided jointly. For each of
the 2^n ways of crossing or not the n cameras' labels, both blobs are placed from the rays so
assigned and the assignment is scored:

    cost = Σ_rays min(d_ray², τ²) / σ_ray²                       (both points, truncated)
         + (|X_left − P_left|² + |X_right − P_right|²) / σ_pred²     (when predicted)
         + 1 for every camera whose labels are crossed

The points X are placed so that one stray ray cannot drag them (`_robust_point`): of two
starts, all the rays and the rays that pass near the prediction (within 3 σ_pred, and under 0.4
of the two predictions' separation, so the partner's rays stay out), each refined twice from the
rays within τ = 5 σ_ray of the point, the one that costs less; each ray's cost is truncated at τ. A view whose tracker sits on the
wrong blob (it happens when hands merge in front of the body) then costs the same in every
assignment and no longer decides which of the others is crossed: before this, on the `turn`
motion seen from the arc, such a view made the host cross a good one and trade the hands for
five seconds. The prediction term is not truncated: when the views are a mess, continuity is
what keeps the two blobs from trading names.

P are the blobs' predicted positions (`host.track3d`: the last 3-D positions moved on by their
velocity), so the choice is consistent with the rays (a crossed view does not meet the others)
and with the motion (which of the two consistent assignments keeps the left hand where it was);
without a prediction the fewest crossings win, i.e. most edges' own labels, except that an
assignment putting the body's right blob on its left (`facing_rad`: the heading as known, else
its configured start) costs more than crossing every view. Crossing every view is as consistent
as crossing none, and an edge's start-up naming is least sure in a side view, which on a loaded
PC may be the one that starts first: in closed loop with the edges joining at random frames,
`exercise` and `turn` on the arc kept both hands crossed for the whole take in 4 of 18 runs, the
renames crossing every edge to match (the live `exercise` of the suite's test once, 777 mm);
with the facing, in none. The search runs only
on frames fusion finds `suspect` (a thrown-out view, a blob it could not fuse, a jump from the
prediction, no prediction): the usual frame costs nothing more than fusion already did. With more than
`max_exhaustive` such cameras the views are decided one at a time against the prediction instead.
A camera that sees only one blob of the pair gives it the label of the point its ray passes
nearer to (by a clear margin). Pure: rays and predictions in, relabelled observations out.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from host.fusion import Observations, Rays, RigCache, rays

__all__ = ["IdentityConfig", "Relabel", "PAIRS", "resolve", "triangulate", "ray_distance"]

PAIRS: tuple[tuple[int, int], ...] = ((1, 2), (3, 4))   # (left_hand, right_hand), (left_foot, right_foot)


@dataclass(frozen=True)
class IdentityConfig:
    """sigma_ray_m: a good ray's distance from its point; sigma_pred_m: how far a blob may be
    from its prediction; flip_cost: the cost of crossing one camera's labels, in σ²-units (breaks
    ties towards the edges' own labels). single_margin_m, single_ratio: a lone blob takes the
    other label only when its ray passes this much nearer, and at most this share of the distance,
    to the other point. max_exhaustive: cameras seeing both blobs up to which every assignment is
    scored. suspect_m: a fused hand or foot this far from its prediction makes the frame
    suspect. inlier_sigmas: a ray farther than this many σ_ray from its point counts as a stray
    (its cost is truncated there); seed_sigmas: rays within this many σ_pred of the prediction
    place the point. facing_cost, facing_sep_m: where a pair has no prediction, an assignment
    that puts its right blob this far or more on the left of the body's facing (`resolve`'s
    facing_rad) costs this much more, in σ²-units (less the nearer the line), so that the whole
    rig's labels are not crossed at birth; more than `max_exhaustive` crossings cost, so it
    decides between two consistent assignments. enabled: False leaves the edges' labels as they
    are."""

    sigma_ray_m: float = 0.01
    sigma_pred_m: float = 0.06
    flip_cost: float = 1.0
    single_margin_m: float = 0.04
    single_ratio: float = 0.5
    max_exhaustive: int = 6
    suspect_m: float = 0.12
    inlier_sigmas: float = 5.0
    seed_sigmas: float = 3.0
    facing_cost: float = 10.0
    facing_sep_m: float = 0.1
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (self.sigma_ray_m > 0 and self.sigma_pred_m > 0 and self.flip_cost >= 0):
            raise ValueError("sigma_ray_m and sigma_pred_m must be > 0, flip_cost >= 0")
        if not (self.single_margin_m >= 0 and 0 < self.single_ratio <= 1 and self.max_exhaustive >= 1):
            raise ValueError("single_margin_m >= 0, 0 < single_ratio <= 1, max_exhaustive >= 1")
        if not (self.facing_cost >= 0 and self.facing_sep_m > 0):
            raise ValueError(f"IdentityConfig: facing_cost >= 0 and facing_sep_m > 0, got {self.facing_cost!r}, "
                             f"{self.facing_sep_m!r}")


@dataclass(frozen=True, eq=False)
class Relabel:
    """What `resolve` changed: crossed C×2 bool (per camera, per pair: its two labels swapped),
    moved C×2 int8 (a lone blob given the other label: +1 left → right, −1 right → left, 0 none),
    cost_margin 2 (per pair: how much worse the second-best assignment was, σ²-units; inf when
    only one was possible)."""

    crossed: np.ndarray
    moved: np.ndarray
    cost_margin: np.ndarray

    @property
    def any(self) -> bool:
        return bool(self.crossed.any() or self.moved.any())

    def source(self, camera: int, blob: int) -> int | None:
        """Which of camera `camera`'s packet blobs carries label `blob` after this relabelling
        (its own, its partner's when crossed or moved over, None when it moved to the partner)."""
        for k, (a, b) in enumerate(PAIRS):
            if blob == a or blob == b:
                other = b if blob == a else a
                if self.crossed[camera, k]:
                    return other
                step = int(self.moved[camera, k])     # +1: a's blob became b; −1: b's became a
                if step:
                    return other if (step > 0) == (blob == b) else None
                return blob
        return blob

    @classmethod
    def none(cls, n_cameras: int) -> "Relabel":
        """Nothing changed (a frame that was not suspect). One shared, read-only instance per
        camera count: this is most frames, and it is never modified."""
        return _none(n_cameras)


@functools.lru_cache(maxsize=8)
def _none(n_cameras: int) -> Relabel:
    arrays = (np.zeros((n_cameras, len(PAIRS)), dtype=bool), np.zeros((n_cameras, len(PAIRS)), dtype=np.int8),
              np.full(len(PAIRS), np.inf))
    for a in arrays:
        a.setflags(write=False)
    return Relabel(*arrays)


def triangulate(o: np.ndarray, d: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares points of ray sets. o: …×n×3 origins, d: …×n×3 unit directions,
    w: …×n weights (None: all 1) -> …×3 points."""
    P = np.eye(3) - d[..., :, None] * d[..., None, :]          # …×n×3×3 projectors across each ray
    if w is not None:
        P = P * w[..., None, None]
    M = P.sum(axis=-3) + 1e-9 * np.eye(3)
    v = np.einsum("...nij,...nj->...i", P, o)
    return np.linalg.solve(M, v[..., None])[..., 0]


def _refine(o: np.ndarray, d: np.ndarray, x: np.ndarray, inlier_m: float, rounds: int) -> np.ndarray:
    """`rounds` times: the rays within `inlier_m` of the points x (…×3) triangulated again."""
    for _ in range(rounds):
        inl = ray_distance(o, d, x[..., None, :]) < inlier_m
        x = np.where((inl.sum(axis=-1) >= 2)[..., None], triangulate(o, d, inl.astype(np.float64)), x)
    return x


def _label_cost(o: np.ndarray, d: np.ndarray, x: np.ndarray, pred: np.ndarray | None, inlier_m: float,
                s_ray2: float, s_pred2: float) -> np.ndarray:
    """… costs of the points x (…×3) for their rays: truncated ray distances, plus the distance
    from the prediction."""
    cost = np.minimum(ray_distance(o, d, x[..., None, :]) ** 2, inlier_m ** 2).sum(axis=-1) / s_ray2
    if pred is not None:
        cost = cost + np.sum((x - pred) ** 2, axis=-1) / s_pred2
    return cost


def _robust_point(o: np.ndarray, d: np.ndarray, pred: np.ndarray | None, seed_m: float,
                  inlier_m: float, s_ray2: float, s_pred2: float, rounds: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(…×3 points, … costs) of ray sets (o, d: …×n×3) that one stray ray cannot drag.

    Two starts, each refined `rounds` times from the rays within `inlier_m` of the point: every
    ray triangulated; and, with a prediction `pred` (3), the rays passing within `seed_m` of it
    (one such ray: its point nearest the prediction). Of the two, the one that costs less
    (`_label_cost`). A stray ray drags the first start off and the second keeps clear of it; a
    prediction that lags a fast foot by more than `seed_m` misses good rays in the second start
    and the first finds them. Either way one bad view no longer moves the point of every
    assignment it is in, which would lose the comparison between assignments."""
    x = _refine(o, d, triangulate(o, d), inlier_m, rounds)
    cost = _label_cost(o, d, x, pred, inlier_m, s_ray2, s_pred2)
    if pred is None:
        return x, cost
    near = ray_distance(o, d, pred[..., None, :]) < seed_m
    k = near.sum(axis=-1)
    seeded = triangulate(o, d, near.astype(np.float64))
    first = np.argmax(near, axis=-1)
    o1 = np.take_along_axis(o, first[..., None, None], axis=-2)[..., 0, :]
    d1 = np.take_along_axis(d, first[..., None, None], axis=-2)[..., 0, :]
    t = np.maximum(np.sum((pred - o1) * d1, axis=-1), 0.0)
    y = np.where((k == 1)[..., None], o1 + t[..., None] * d1, seeded)
    y = _refine(o, d, y, inlier_m, rounds)
    cost_y = _label_cost(o, d, y, pred, inlier_m, s_ray2, s_pred2)
    better = (k >= 1) & (cost_y < cost)
    return np.where(better[..., None], y, x), np.where(better, cost_y, cost)


def ray_distance(o: np.ndarray, d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance of point p (3) from rays o + t·d (o, d: …×3, unit d), broadcasting."""
    w = p - o
    along = np.sum(w * d, axis=-1)
    q = w - along[..., None] * d
    return np.sqrt(np.sum(q * q, axis=-1))


_IDX = [b for pair in PAIRS for b in pair]          # left hand, right hand, left foot, right foot


_PARTNER = {1: 2, 2: 1, 3: 4, 4: 3}


def suspect(fused, predicted_m, config: IdentityConfig = IdentityConfig(), r: Rays | None = None) -> bool:
    """Whether a frame fused with the edges' own labels needs its labels decided (`resolve`):
    no prediction yet, or, for a hand or foot, a blob two cameras saw that could not be fused, a
    fused point farther than `suspect_m` from its prediction (a swap moves a blob onto its
    partner), or a view fusion threw out whose ray passes near the partner's point or its
    prediction (a crossed view, or a lone blob under the other name; the prediction too, because
    where two views are crossed at once the partner's own point is pulled off by them: CMU 14_14's
    feet crossing at 4.7 s, where a straight and a crossed view met by chance on one epipolar
    plane and the frame passed as clean). Fusion throws out a partly hidden hand's ray in
    most frames of a real take (86 % of a karate take's frames had one), and far from the
    partner that says nothing about names; without the rays `r` every one counts. Measured on
    the suite's takes, edges and host in closed loop: 0.3–56 % of frames are suspect (the
    built-in motions but `turn` under 2 % on the arc, the CMU and karate clips 12–56 %). (Narrower tests, a jump only towards the
    partner or a thrown-out ray only when the same camera's partner ray is thrown out too, missed
    real swaps: the roundhouse kick's hands on the ring fell to 65 %.) And two thrown-out rays of
    the pair, from two cameras, that meet (`_thrown_meet`): a ghost made of a crossed view and a
    straight one displaces the blob's real rays, which pass near neither point, but the crossed
    view's other ray meets them where the blob is (it made `turn` on the arc 12.8 → 16.9 %
    suspect, the front-facing built-in motions 0.3 → 0.7 % at most)."""
    if predicted_m is None:
        return True
    pts = fused.points_m.tolist()
    pred = predicted_m.tolist() if isinstance(predicted_m, np.ndarray) else predicted_m
    n_rays, n_cand, valid = fused.n_rays.tolist(), fused.n_candidates.tolist(), fused.valid.tolist()
    limit = config.suspect_m
    near = config.inlier_sigmas * config.sigma_ray_m
    for b in _IDX:
        p = pred[b]
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            return True
        if not valid[b] and n_cand[b] >= 2:
            return True
        other = _PARTNER[b]
        if valid[b] and math.dist(pts[b], p) > limit:
            return True
        if n_rays[b] < n_cand[b]:
            if r is None:
                return True
            # Near the partner's point, or where the partner was predicted: when two crossed
            # views pull the partner's point off, its prediction is still where their rays go.
            qs = [pts[other], pred[other]] if valid[other] else [pred[other]]
            thrown = np.flatnonzero((r.reliability[b] > 0) & ~fused.used[b])
            if len(thrown):
                o, d = r.o[:, thrown].T, r.d[:, b, thrown].T
                if any(ray_distance(o, d, np.asarray(q)).min() < near for q in qs):
                    return True
    if r is not None:
        for a, b in PAIRS:
            if n_cand[a] - n_rays[a] + n_cand[b] - n_rays[b] >= 2 and _thrown_meet(r, fused, a, b, near):
                return True
    return False


def _thrown_meet(r: Rays, fused, a: int, b: int, near_m: float) -> bool:
    """Whether two rays of the pair (a, b) that fusion threw out, from two cameras, meet each
    other (within near_m, in front of both): a point of the pair that the fused points leave
    unexplained. It is what a crossed view looks like when the crossed view and a straight one
    made a ghost of one blob: the crossed view's other ray and the ray the ghost displaced meet
    where that blob really is (the live roundhouse kick, 1.1 s of a left hand 0.6 m off)."""
    rel, used = r.reliability, fused.used
    thrown = [(b_, c) for b_ in (a, b) for c in np.flatnonzero((rel[b_] > 0) & ~used[b_]).tolist()]
    if len(thrown) < 2 or len({c for _, c in thrown}) < 2:
        return False
    # Scalar arithmetic on lists: a handful of rays, and this runs on most frames.
    rays_ = [(c, r.o[:, c].tolist(), r.d[:, b_, c].tolist()) for b_, c in thrown]
    near2 = near_m * near_m
    for i, (ci, o1, d1) in enumerate(rays_):
        for cj, o2, d2 in rays_[i + 1:]:
            if ci == cj:
                continue
            w = [o1[0] - o2[0], o1[1] - o2[1], o1[2] - o2[2]]
            k = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]
            den = 1.0 - k * k
            if den < 1e-9:
                continue
            d1w = d1[0] * w[0] + d1[1] * w[1] + d1[2] * w[2]
            d2w = d2[0] * w[0] + d2[1] * w[1] + d2[2] * w[2]
            t1 = (k * d2w - d1w) / den
            t2 = (d2w - k * d1w) / den
            if t1 <= 0 or t2 <= 0:
                continue
            gap = [w[m] + t1 * d1[m] - t2 * d2[m] for m in range(3)]
            if gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2] < near2:
                return True
    return False


def resolve(cache: RigCache, obs: Observations, predicted_m: np.ndarray | None,
            config: IdentityConfig = IdentityConfig(), r: Rays | None = None,
            facing_rad: float | None = None) -> tuple[Observations, Relabel]:
    """The observations with every camera's left/right labels decided (module docstring).

    predicted_m: 6×3 predicted blob positions (NaN rows: none). r: the observations' rays if
    already computed. facing_rad: the body's heading as far as it is known (`host.heading`'s
    convention: its right is (cos, sin)), for a pair without a prediction; None: no prior.
    Returns the relabelled observations (the same object when nothing changed) and what
    changed."""
    C = obs.px.shape[0]
    crossed = np.zeros((C, len(PAIRS)), dtype=bool)
    moved = np.zeros((C, len(PAIRS)), dtype=np.int8)
    margins = np.full(len(PAIRS), np.inf)
    if not config.enabled:
        return obs, Relabel(crossed, moved, margins)
    r = r if r is not None else rays(cache, obs)
    d = np.moveaxis(r.d, 0, -1)                 # B×C×3
    o = r.o.T                                   # C×3
    rel = obs.reliability                       # C×B
    pred = np.full((6, 3), np.nan) if predicted_m is None else np.asarray(predicted_m, dtype=np.float64)
    s_ray2, s_pred2 = config.sigma_ray_m ** 2, config.sigma_pred_m ** 2
    inlier, seed = config.inlier_sigmas * config.sigma_ray_m, config.seed_sigmas * config.sigma_pred_m
    px, R = obs.px.copy(), obs.reliability.copy()
    for k, (a, b) in enumerate(PAIRS):
        seen_a, seen_b = rel[:, a] > 0, rel[:, b] > 0
        both = np.flatnonzero(seen_a & seen_b)
        pa, pb = pred[a], pred[b]
        has_pred = bool(np.isfinite(pa).all() and np.isfinite(pb).all())
        n = len(both)
        flips = np.zeros(n, dtype=bool)
        xa = xb = None
        if n >= 2 and n <= config.max_exhaustive:
            combos = np.array(list(itertools.product((False, True), repeat=n)))          # K×n
            da = np.where(combos[..., None], d[b, both][None], d[a, both][None])         # K×n×3
            db = np.where(combos[..., None], d[a, both][None], d[b, both][None])
            oo = np.broadcast_to(o[both][None], da.shape)
            # The seed must not take in the partner's rays: under half their separation.
            seed_k = min(seed, 0.4 * float(np.linalg.norm(pa - pb))) if has_pred else seed
            # Both labels in one batch (2×K×n×3): half the numpy calls.
            x2, c2 = _robust_point(np.stack([oo, oo]), np.stack([da, db]),
                                   np.stack([pa, pb])[:, None, :] if has_pred else None, seed_k, inlier, s_ray2, s_pred2)
            xa_k, xb_k = x2
            ca, cb = c2
            # Truncated ray distances: a ray that meets neither point costs the same in every
            # assignment. The prediction's term is not truncated: when the views are a mess
            # (hands merged, a tracker on the wrong blob) continuity is what keeps the two blobs
            # from trading names.
            cost = ca + cb + config.flip_cost * combos.sum(axis=1)
            if not has_pred and facing_rad is not None and config.facing_cost > 0:
                # A pair born without a prediction: crossing every view costs only a flip each,
                # and the edges' start-up naming is least sure in the views that start first
                # under load, so the rig's labels could be born crossed and continuity would
                # keep them so (a live `exercise` whose hands stayed crossed for the whole take).
                # The body's facing breaks that tie: its right blob on its right.
                side = (xb_k[:, 0] - xa_k[:, 0]) * math.cos(facing_rad) + (xb_k[:, 1] - xa_k[:, 1]) * math.sin(facing_rad)
                cost = cost + config.facing_cost * np.clip(-side / config.facing_sep_m, 0.0, 1.0)
            order = np.argsort(cost, kind="stable")
            best = order[0]
            flips = combos[best]
            margins[k] = float(cost[order[1]] - cost[best]) if len(order) > 1 else np.inf
            xa, xb = xa_k[best], xb_k[best]
        elif n >= 1 and has_pred:
            # One camera (or too many for every assignment): each view against the prediction.
            for i, c in enumerate(both):
                straight = ray_distance(o[c], d[a, c], pa) ** 2 + ray_distance(o[c], d[b, c], pb) ** 2
                cross = ray_distance(o[c], d[b, c], pa) ** 2 + ray_distance(o[c], d[a, c], pb) ** 2
                flips[i] = cross + config.flip_cost * s_ray2 < straight
            if n >= 2:
                da = np.where(flips[:, None], d[b, both], d[a, both])
                db = np.where(flips[:, None], d[a, both], d[b, both])
                xa = _robust_point(o[both], da, pa, seed, inlier, s_ray2, s_pred2)[0]
                xb = _robust_point(o[both], db, pb, seed, inlier, s_ray2, s_pred2)[0]
        for i, c in enumerate(both):
            if flips[i]:
                crossed[c, k] = True
                px[c, [a, b]] = px[c, [b, a]]
                R[c, [a, b]] = R[c, [b, a]]
        # Lone blobs: the label of the point their ray passes nearer to.
        ref_a = xa if xa is not None else (pa if has_pred else None)
        ref_b = xb if xb is not None else (pb if has_pred else None)
        if ref_a is None or ref_b is None:
            continue
        for c in np.flatnonzero(seen_a ^ seen_b):
            own, other, sign = (a, b, 1) if seen_a[c] else (b, a, -1)
            ray_d = d[own, c]
            to_own = ray_distance(o[c], ray_d, ref_a if own == a else ref_b)
            to_other = ray_distance(o[c], ray_d, ref_b if own == a else ref_a)
            if to_other < config.single_ratio * to_own and to_own - to_other > config.single_margin_m:
                moved[c, k] = sign
                px[c, other], R[c, other] = px[c, own], R[c, own]
                R[c, own] = 0.0
    if not (crossed.any() or moved.any()):
        return obs, Relabel(crossed, moved, margins)
    return replace(obs, px=px, reliability=R), Relabel(crossed, moved, margins)

# SPDX-License-Identifier: MIT
"""3-D blobs from the cameras' 2-D blobs: the paper's 3DPM (eq. 5-7) and a better estimator beside it.

Input: for each of C cameras (rig order; a packet's camera id is its index in the rig) and each of
B blobs (`hal.wire.BLOB_NAMES` order) a centroid in distorted pixels of the calibrated image and
the paper's reliability R (eq. 4: the blob's pixel count Ns, 0 when it was not found). A camera
that sent nothing for the instant has R = 0 for every blob.

Rays. Each centroid is undistorted (OpenCV's model, iterated to convergence) and back-projected:
ray j is ``o_j + t·d_j`` with o_j the camera centre and d_j a unit world direction (m).

``method = "paper"``: Yonemoto, Arita & Taniguchi 1999, section 3.3.2, exactly:

1. Candidates are the rays with R ≠ 0 (``R >= min_reliability``; R is an integer count, so the
   default 1 is "≠ 0"). Ray 1 is the candidate with the largest R (ties: the lowest camera index).
2. A candidate j ≠ 1 is kept only if
   (6) D_j < vl_3D, D_j the distance between the skew rays 1 and j (= the distance from T_{1,j}
       to ray j, since T_{1,j} is the point of ray 1 nearest to ray j), and
   (7) d_j · (T_{1,j} − o_j) > 0: the point is in front of camera j,
   with T_{1,j} eq. 5 evaluated on the two rays {1, j}.
3. The point is eq. 5 over ray 1 and the kept rays j = 2..J, with ray j's Plücker pair scaled to
   unit length, m_j = d_j / sqrt(1 + |o_j × d_j|²), n_j = (o_j × d_j) / sqrt(1 + |o_j × d_j|²):

       T = o_1 − [Σ_j (d_1 × m_j) · (o_1 × m_j − n_j)] / [Σ_j |d_1 × m_j|²] · d_1

   It is the point o_1 + t·d_1 of ray 1 minimising Σ_j w_j · dist(p, ray j)² with
   w_j = 1 / (1 + |o_j × d_j|²), because |p × m_j − n_j| = dist(p, ray j) · sqrt(w_j).
   |o_j × d_j| is the distance from the *world origin* to the line of ray j, so the weights, and
   with three or more rays the point, depend on where the origin of the rig's world frame is:
   rays passing far from the origin count less (for two rays the weight cancels and T_{1,j} is
   simply the point of ray 1 nearest ray j). That is the paper's method and is kept as it is.
   (The paper prints the denominator's sum without its range; it is j = 2..J like the numerator.)
4. With fewer than 2 rays (ray 1 and at least one kept j) the previous frame's 3-D position is held.

Known limits of the paper's method, measured in tests/test_fusion.py: the point lies on ray 1, so
ray 1's error is never averaged out; a wrong ray 1 (a mismatched blob in the most reliable camera)
makes every other ray fail (6) and the blob is held; and (6) tests how close two rays pass, not
where, so a mismatch along the epipolar plane (both hands at one height, cameras on a level arc)
passes it and is fused.

``method = "lsq"``: the better estimator. No ray is privileged:

1. The point minimising Σ_j w_j · dist(p, ray j)² over all candidates (closed form: the 3×3
   normal equations Σ w_j (I − d_j d_jᵀ) p = Σ w_j (I − d_j d_jᵀ) o_j). ``weights``, with z_j
   the point's depth along ray j and f_j its camera's focal length (px):

   * "depth": w_j = (f_j / z_j)², the inverse variance of the point-to-ray distance under equal
     pixel noise (maximum likelihood to first order, when every view is equally good);
   * "visibility" (the default): w_j = v_j^γ · (f_j / z_j)², v_j = A_j / max_k A_k with
     A_j = R_j · (z_j / f_j)² the blob's visible area (m²) as camera j sees it, so v_j is the
     view's visible fraction relative to the best view and γ = ``visibility_power``. A partly
     occluded blob's centroid is biased towards its visible part; down-weighting such views is
     what makes all-ray fusion beat the paper's "everything on the most reliable ray" on
     simulated bodies (the simulator's visible-mask centroids against the parts' 3-D centroids,
     150 frames: with 1 px noise, 4-8 cameras, exercise/kick/walk, 0.88-0.99 cm mean error
     against the paper's 1.05-1.18 cm; 8 cameras and 2 px, 1.28 against 1.80 cm; depth weights
     alone 0.94-1.15 cm). Without any pixel noise the occlusion bias is all there is, and the
     paper's ray 1, the least occluded view, wins: 0.55 cm against 0.63 (5 cameras, exercise).
     Where a view's two feet touch in the image (`touching`, from the blobs' second moments)
     their pixel counts are the k-means' split of one region, not what is seen of each; with
     ``shared_pixels`` (the default) both take the smaller (`visible_counts`);
   * "reliability": w_j = R_j (= v_j · (f_j / z_j)² up to a constant: γ = 1); "uniform": 1.

   z_j comes from the previous point for the first solve (1 m for every ray when there is
   none) and from the current point after each rejection. Translation-invariant: the world
   origin does not matter.
2. Consensus, for a blob where some ray passes farther than ``max_ray_dist_m`` from that point
   or has it behind its camera: every pair of candidate rays meeting in front of both cameras
   proposes a point, and the fused rays become those within ``max_ray_dist_m`` of the
   best-supported proposal (ties: nearest the previous position). A wrong view, even the most
   reliable one, or two views agreeing on a wrong point (hands swapped in two side cameras)
   are outvoted rather than averaged in. Then outlier rejection, with the in-front check: while
   some used ray passes farther than
   ``max_ray_dist_m`` from the point, or has the point behind its camera, drop the worst (behind
   first, then the farthest) and solve again; when two rays are left and still fail, hold.
   Under "visibility" weights the usual frame takes one solve; a blob with a ray out of bounds
   is rejected under depth weights instead (no one view dominates them, whereas a mismatched
   blob with the largest R would pull the point onto its own ray and get good rays dropped),
   and the visibility weights return on the clean set.
3. Anchored blobs (``anchored``, default the torso): the point is then moved to the point of
   the most reliable used ray nearest the other used rays (the same weights), as in the
   paper's eq. 5. The torso's visible centroid is biased by the arms covering it, differently
   in every view; the least occluded view's ray is the one to trust, and all-ray averaging of
   the biases is worse (simulator, 4 cameras, exercise: torso median 26 mm all-ray, 10-12 mm
   anchored; with exact visible-mask centroids 16 mm against 8 mm).
4. Fewer than 2 rays: hold the previous position, as the paper does.

Both report, per blob: the point (B×3 m), whether it was fused this frame or held (``valid``),
which cameras were used (B×C), the RMS Euclidean distance from the point to the used rays
(``residual_m``, NaN when held) and the counts. `fuse_methods` runs several methods on the same
rays so they can be measured side by side; `bench` times them.

Speed: everything per frame is vectorised over blobs and cameras; per-camera constants are
computed once per rig (`RigCache`); undistortion is one cv2 call per distinct distortion vector
(cameras sharing lens coefficients share a call) and none for undistorted cameras. Skew in the
camera matrix is ignored, as cv2.projectPoints and cv2.undistortPoints ignore it.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from hal.calibration import Rig
from hal.wire import BLOB_NAMES, Blob, BlobPacket

__all__ = ["METHODS", "WEIGHTS", "FusionConfig", "RigCache", "Observations", "Rays", "Fused3D", "FusionState",
           "observations", "rays", "fuse", "follow", "fuse_methods", "fuse_paper", "fuse_lsq", "eq5"]

logger = logging.getLogger(__name__)

METHODS = ("paper", "lsq")
WEIGHTS = ("visibility", "depth", "reliability", "uniform")
N_BLOBS = len(BLOB_NAMES)

# The same convergence as CameraModel.undistort, so fused rays are CameraModel.rays to rounding.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
_EYE3 = np.eye(3)
# Two rays closer to parallel than this (sin² of their angle, i.e. ~1e-6 rad) define no point.
_MIN_SIN2 = 1e-12
# Depths closer than this are clipped when weighting by depth (a point at a camera is nonsense anyway).
_MIN_DEPTH_M = 0.05
# Index arrays made once (a list index is converted on every call): rows x y z x y, and the
# next / next-but-one row, for cross products as whole-array operations.
_PAD5 = np.array([0, 1, 2, 0, 1])
_NEXT1 = np.array([1, 2, 0])
_NEXT2 = np.array([2, 0, 1])


@dataclass(frozen=True)
class FusionConfig:
    """How the 3DPM fuses.

    method: "paper" (eq. 5-7 exactly) or "lsq" (weighted all-ray least squares with outlier
    rejection). vl_3d_m: the paper's vl_3D of criterion (6), metres (the paper gives no value;
    0.1 m is about a hand's size). max_ray_dist_m: lsq only, the farthest a kept ray may pass from
    the point (default half of vl_3D: two rays D apart are each D/2 from their midpoint).
    weights: lsq only, "visibility", "depth", "reliability" or "uniform" (see the module
    docstring); visibility_power: γ of "visibility" (0 makes it "depth").
    min_reliability: a ray is a candidate when R >= this (R is a pixel count: 1 means R ≠ 0).
    anchored: lsq only, the blobs whose point is kept on their most reliable used ray (see the
    module docstring: large blobs that arms occlude, where the least occluded view is best).
    shared_pixels: lsq "visibility" only, a view where the two feet touch weighs both by the
    smaller of their pixel counts (`visible_counts`); False takes each R. Measured on the suite's
    takes: `kick`'s grounded foot 22 → 14 mm median, `turn`'s feet 24/17 → 20/16 (the table in
    the README). It once crossed CMU 14_14's feet for good on the arc, through a frame the
    identity search was not asked about (`host.identity.suspect` now is).
    """

    method: str = "paper"
    vl_3d_m: float = 0.10
    max_ray_dist_m: float | None = None
    weights: str = "visibility"
    visibility_power: float = 3.0
    min_reliability: float = 1.0
    anchored: tuple[str, ...] = ("torso",)
    shared_pixels: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"fusion method {self.method!r} is not one of {', '.join(METHODS)}")
        if self.weights not in WEIGHTS:
            raise ValueError(f"fusion weights {self.weights!r} is not one of {', '.join(WEIGHTS)}")
        if not _positive(self.vl_3d_m):
            raise ValueError(f"vl_3d_m must be a distance > 0 m, not {self.vl_3d_m!r}")
        if self.max_ray_dist_m is None:
            object.__setattr__(self, "max_ray_dist_m", self.vl_3d_m / 2.0)
        elif not _positive(self.max_ray_dist_m):
            raise ValueError(f"max_ray_dist_m must be a distance > 0 m, not {self.max_ray_dist_m!r}")
        if not (_positive(self.visibility_power) or self.visibility_power == 0):
            raise ValueError(f"visibility_power must be >= 0, not {self.visibility_power!r}")
        unknown = [b for b in self.anchored if b not in BLOB_NAMES]
        if unknown:
            raise ValueError(f"anchored blobs {unknown} are not among {', '.join(BLOB_NAMES)}")
        object.__setattr__(self, "anchored", tuple(self.anchored))
        if not _positive(self.min_reliability):
            raise ValueError(f"min_reliability must be > 0 (R = 0 means 'not seen'), not {self.min_reliability!r}")


def _positive(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@dataclass(frozen=True, eq=False)
class RigCache:
    """Per-camera constants of a rig, computed once (`RigCache.of(rig)`).

    sizes: per camera (width, height) px of the calibrated image. focal_px: C, the mean of fx, fy.
    c2, invf2: C×1×2 principal points and reciprocal focal lengths (px). R: C×3×3 world→camera
    rotations. o: 3×C camera centres (m); o5: 5×1×C the same with rows x y z x y (cross products
    as three array operations). undistort_groups: (camera indices, distortion coefficients) for
    each distinct non-zero distortion vector.
    """

    rig: Rig
    sizes: tuple[tuple[int, int], ...]
    focal_px: np.ndarray
    c2: np.ndarray
    invf2: np.ndarray
    R: np.ndarray
    o: np.ndarray
    o5: np.ndarray
    undistort_groups: tuple[tuple[np.ndarray | slice | int, np.ndarray], ...]
    _warned: set = field(default_factory=set, repr=False)

    @classmethod
    def of(cls, rig: Rig) -> "RigCache":
        cams = list(rig)
        if not cams:
            raise ValueError("a rig with no cameras cannot fuse anything")
        K = np.array([c.matrix for c in cams])
        centres = np.array([c.centre for c in cams])  # C×3
        groups: dict[bytes, tuple[list[int], np.ndarray]] = {}
        for i, c in enumerate(cams):
            dist = np.asarray(c.dist, dtype=np.float64)
            if dist.size and np.any(dist != 0):
                groups.setdefault(dist.tobytes(), ([], dist))[0].append(i)
        undistort: list[tuple[np.ndarray | slice | int, np.ndarray]] = []
        for idx, dist in groups.values():
            # A slice (every camera shares the lens) or an int (one camera) index a view, not a copy.
            key = slice(None) if idx == list(range(len(cams))) else idx[0] if len(idx) == 1 else np.array(idx)
            undistort.append((key, dist))
        o = np.ascontiguousarray(centres.T)
        return cls(rig=rig, sizes=tuple((int(c.size[0]), int(c.size[1])) for c in cams),
                   focal_px=(K[:, 0, 0] + K[:, 1, 1]) / 2.0,
                   c2=np.ascontiguousarray(K[:, None, :2, 2]),
                   invf2=np.ascontiguousarray(1.0 / np.stack([K[:, 0, 0], K[:, 1, 1]], axis=1)[:, None, :]),
                   R=np.ascontiguousarray(np.array([c.R for c in cams])), o=o,
                   o5=np.ascontiguousarray(o[[0, 1, 2, 0, 1]][:, None, :]), undistort_groups=tuple(undistort))

    @property
    def n_cameras(self) -> int:
        return len(self.focal_px)


@dataclass(frozen=True, eq=False)
class Observations:
    """One instant's 2-D blobs. px: C×B×2 distorted pixels of the calibrated image.
    reliability: C×B, the paper's R (0 = no ray: not found, or the camera sent nothing).
    shared: C×B bool or None, the view's blob touches its `SAME_COLOUR` partner (the other foot)
    in the image (`touching`): which of their pixels are whose is the k-means' guess."""

    px: np.ndarray
    reliability: np.ndarray
    shared: np.ndarray | None = None

    @classmethod
    def empty(cls, n_cameras: int, n_blobs: int = N_BLOBS) -> "Observations":
        return cls(np.zeros((n_cameras, n_blobs, 2)), np.zeros((n_cameras, n_blobs)))


@dataclass(frozen=True, eq=False)
class Rays:
    """One instant's rays, components first so that vector algebra is plain array arithmetic.

    o: 3×C camera centres (m); o5: 5×1×C with rows x y z x y. d5: 5×B×C unit world directions,
    rows x y z x y (`d` is its first three rows). reliability: B×C (R). focal_px: C.
    visible: B×C, the pixel counts the "visibility" weights take (`visible_counts`: R, except
    where a pair's blobs share pixels); None means R.
    """

    o: np.ndarray
    o5: np.ndarray
    d5: np.ndarray
    reliability: np.ndarray
    focal_px: np.ndarray
    visible: np.ndarray | None = None

    @property
    def d(self) -> np.ndarray:
        """3×B×C unit directions."""
        return self.d5[:3]

    @property
    def shape(self) -> tuple[int, int]:
        """(B, C)."""
        return self.reliability.shape


@dataclass(frozen=True, eq=False)
class Fused3D:
    """One instant's 3-D blobs (B = 6, BLOB_NAMES order; C cameras in rig order).

    points_m: B×3 world (held from the previous frame where not valid; NaN if never fused).
    valid: B bool, fused this frame. used: B×C bool, the rays the point was fused from.
    residual_m: B, RMS distance from the point to its used rays (NaN where held).
    n_rays: B, rays used (0 where held). n_candidates: B, rays with R ≠ 0.
    """

    method: str
    points_m: np.ndarray
    valid: np.ndarray
    used: np.ndarray
    residual_m: np.ndarray
    n_rays: np.ndarray
    n_candidates: np.ndarray


@dataclass(frozen=True, eq=False)
class FusionState:
    """What fusion remembers: points_m B×3 (the last fused positions, NaN = never fused) and
    held_frames B (frames since each was last fused)."""

    points_m: np.ndarray
    held_frames: np.ndarray

    @classmethod
    def initial(cls, n_blobs: int = N_BLOBS) -> "FusionState":
        return cls(np.full((n_blobs, 3), np.nan), np.zeros(n_blobs, dtype=np.int64))


if hasattr(np, "vecdot"):  # numpy >= 2.0: one call, no einsum parsing
    def _dot(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
        return np.vecdot(a, b, axis=axis)
else:  # pragma: no cover - numpy 1.26
    def _dot(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
        return np.sum(a * b, axis=axis)


# -- input --------------------------------------------------------------------------------------


def observations(cache: RigCache, packets: Any, n_blobs: int = N_BLOBS) -> Observations:
    """A receiver Group (anything with ``.packets``) or a mapping camera id -> BlobPacket -> arrays.

    Camera ids are rig indices; ids outside the rig are ignored (the receiver drops them first).
    Centroids from an edge that reported another image size than the rig's are rescaled to the
    calibrated size (pixel centres map as cv2.resize maps them), with a warning once per camera.
    """
    mapping: Mapping[int, BlobPacket] = getattr(packets, "packets", packets)
    C = cache.n_cameras
    # A flat Python list filled and converted once: per-element numpy writes cost more than all
    # the rest of this function.
    flat = [0.0] * (C * n_blobs * 3)
    shared = None
    for cid, pkt in mapping.items():
        if not 0 <= cid < C:
            continue
        w, h = cache.sizes[cid]
        scale = image_scale(pkt, (w, h))
        scaled = scale is not None
        if scaled:
            sx, sy = scale
            if cid not in cache._warned:
                cache._warned.add(cid)
                logger.warning("camera %d sends centroids in %d×%d px but the rig calibrated it at %d×%d; "
                               "rescaling (set the edge's calibrated_size to the rig's)", cid, pkt.width,
                               pkt.height, w, h)
        for b in pkt.blobs:
            if b.id < n_blobs:
                k = 3 * (cid * n_blobs + b.id)
                if scaled:  # pixel centres map as cv2.resize maps them
                    flat[k], flat[k + 1] = (b.x_px + 0.5) * sx - 0.5, (b.y_px + 0.5) * sy - 0.5
                else:
                    flat[k], flat[k + 1] = b.x_px, b.y_px
                flat[k + 2] = b.reliability
        for a, b in SAME_COLOUR:
            ba, bb = found_blob(pkt.blobs, a), found_blob(pkt.blobs, b)
            if ba is not None and bb is not None and touching(ba, bb):
                shared = shared if shared is not None else np.zeros((C, n_blobs), dtype=bool)
                shared[cid, [a, b]] = True
    a = np.array(flat).reshape(C, n_blobs, 3)
    px, rel = a[..., :2], a[..., 2]
    return Observations(px, rel, shared)


def image_scale(pkt: BlobPacket, size: tuple[int, int]) -> tuple[float, float] | None:
    """(sx, sy) from the packet's image size to the rig's calibrated `size`, or None when they
    are the same (or the packet gives none): centroids and moments are then used as sent."""
    if (pkt.width, pkt.height) == tuple(size) or pkt.width <= 0 or pkt.height <= 0:
        return None
    return size[0] / pkt.width, size[1] / pkt.height


def found_blob(blobs: Sequence[Blob], i: int) -> Blob | None:
    """Blob `i` of a packet if it was found (R > 0): at index i, as edges send them, else searched."""
    b = blobs[i] if len(blobs) > i and blobs[i].id == i else next((x for x in blobs if x.id == i), None)
    return b if b is not None and b.reliability > 0 else None


SAME_COLOUR: tuple[tuple[int, int], ...] = ((3, 4),)
"""Blob pairs one colour class holds alone (the feet: the socks' class), whose pixels the edge's
k-means splits between them. Not the hands: they share the skin class with the head, and a hand
on the face is a different failure (`host.track3d`'s head clearance); weighing touching hands by
the smaller count took CMU 14_14's left hand p95 on the arc from 258 to 649 mm."""


def touching(a: Blob, b: Blob) -> bool:
    """Whether two blobs of one view touch in the image: each read as the uniform ellipse of its
    second moments (a disc of radius ρ has σ = ρ/2 along any axis), they touch when their
    centroids are nearer than 2·(σ_a + σ_b) along the line between them. Blobs without moments
    (sent as 0) never touch."""
    dx, dy = b.x_px - a.x_px, b.y_px - a.y_px
    d2 = dx * dx + dy * dy
    if d2 <= 0.0:
        return True
    va = (a.sxx * dx * dx + 2.0 * a.sxy * dx * dy + a.syy * dy * dy) / d2     # σ² along the line, px²
    vb = (b.sxx * dx * dx + 2.0 * b.sxy * dx * dy + b.syy * dy * dy) / d2
    if va <= 0.0 or vb <= 0.0:
        return False
    reach = 2.0 * (math.sqrt(va) + math.sqrt(vb))
    return d2 < reach * reach


def visible_counts(reliability_bc: np.ndarray, shared_cb: np.ndarray | None) -> np.ndarray | None:
    """B×C pixel counts for the "visibility" weights: R, except that where the feet touch in a
    view both take the smaller of the two. Where their masks meet the k-means
    gives one blob the other's pixels (a foot on the ground beside the other: R 118 against 43
    where the views that saw them apart counted about 60 each), so R says nothing of how much of either is seen
    and the view's two centroids are pulled towards or away from each other; the smaller count
    is the view's weight for both. None when no pair touches."""
    if shared_cb is None or not shared_cb.any():
        return None
    visible = reliability_bc.copy()
    for a, b in SAME_COLOUR:
        both = shared_cb[:, a] & shared_cb[:, b]
        if both.any():
            low = np.minimum(reliability_bc[a], reliability_bc[b])
            visible[a] = np.where(both, low, visible[a])
            visible[b] = np.where(both, low, visible[b])
    return visible


def rays(cache: RigCache, obs: Observations) -> Rays:
    """Observations (C×B×2 distorted px, C×B R) -> Rays (unit world directions from the centres)."""
    px = np.asarray(obs.px, dtype=np.float64)
    C, B = px.shape[:2]
    if C != cache.n_cameras:
        raise ValueError(f"observations for {C} cameras, the rig has {cache.n_cameras}")
    # Normalised coordinates: K⁻¹ for every camera at once, then the lens inverted per distinct
    # distortion vector, one cv2 call each (with K = I cv2 only undoes the lens). xy[i] is
    # contiguous, so a one-camera group is a view, not a copy.
    xy = (px - cache.c2) * cache.invf2             # C×B×2
    for idx, dist in cache.undistort_groups:
        part = xy[idx]
        und = cv2.undistortPoints(part.reshape(-1, 1, 2), _EYE3, dist, None, None, None, _UNDISTORT_CRITERIA)
        xy[idx] = und.reshape(part.shape)
    # World directions Rᵀ·(x, y, 1), as rows: (x, y)·R[:2] + R[2], batched over cameras.
    dw = np.matmul(xy, cache.R[:, :2]) + cache.R[:, 2:3]   # C×B×3
    inv = 1.0 / np.sqrt(_dot(xy, xy, -1) + 1.0)    # C×B: 1 / |(x, y, 1)| (R keeps lengths)
    d5 = np.empty((5, B, C))
    np.multiply(dw.transpose(2, 1, 0), inv.T, out=d5[:3])
    d5[3:] = d5[:2]
    rel = np.ascontiguousarray(np.asarray(obs.reliability, dtype=np.float64).T)  # B×C
    return Rays(cache.o, cache.o5, d5, rel, cache.focal_px, visible_counts(rel, obs.shared))


def _cross5(a5: np.ndarray, b5: np.ndarray) -> np.ndarray:
    """a × b for arrays with rows x y z x y (5×...) -> 3×..."""
    return a5[1:4] * b5[2:5] - a5[2:5] * b5[1:4]


# -- the paper's 3DPM ---------------------------------------------------------------------------


def eq5(o1: np.ndarray, d1: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Paper eq. 5 for one blob, literally: the point on ray (o1 3, d1 3) for rays (o J×3, d J×3).

    The reference the vectorised `fuse_paper` is tested against; not for the real-time loop.
    """
    o, d = np.atleast_2d(o), np.atleast_2d(d)
    s = np.sqrt(1.0 + np.sum(np.cross(o, d) ** 2, axis=1))[:, None]
    m = d / s
    n = np.cross(o, d) / s
    b = np.cross(d1, m)
    a = np.cross(o1, m) - n
    return o1 - np.sum(b * a) / np.sum(b * b) * d1


def fuse_paper(r: Rays, prev_points_m: np.ndarray, config: FusionConfig) -> Fused3D:
    """The paper's 3DPM (eq. 5-7) on `r`; B×3 `prev_points_m` are held where < 2 rays survive.

    Vectorised over B blobs × C cameras. With s_j = sqrt(1 + |o_j × d_j|²), m_j = d_j / s_j and
    n_j = (o_j × d_j) / s_j, eq. 5's terms are (d_1 × m_j) · (o_1 × m_j − n_j) = c_j · g_j / s_j²
    and |d_1 × m_j|² = |c_j|² / s_j² with c_j = d_1 × d_j and g_j = (o_1 − o_j) × d_j: the same
    numbers, with the Plücker scaling applied once as the weight 1 / s_j² (`eq5` is the literal
    form, and the tests hold the two to rounding).
    """
    d5, o5, R = r.d5, r.o5, r.reliability
    B, C = R.shape
    bi = np.arange(B)
    d = d5[:3]
    cand = R >= config.min_reliability
    i1 = np.argmax(R, axis=1)                        # ray 1: the largest R (the first on ties)
    d1 = d5[:, bi, i1][:, :, None]                   # 5×B×1
    o1 = o5[:, 0][:, i1][:, :, None]                 # 5×B×1
    q = _cross5(o5, d5)                              # o_j × d_j, 3×B×C
    s2 = 1.0 + _dot(q, q, 0)                         # s_j² = 1 + |o_j × d_j|²
    c = _cross5(d1, d5)                              # d_1 × d_j = s_j · (d_1 × m_j)
    w5 = o1 - o5                                     # o_1 − o_j, 5×B×C
    g = _cross5(w5, d5)                              # (o_1 − o_j) × d_j = s_j · (o_1 × m_j − n_j)
    cc = _dot(c, c, 0)                               # |d_1 × d_j|²: sin² of the rays' angle
    cg = _dot(c, g, 0)
    pair = cand & (cc > _MIN_SIN2)                   # not (nearly) parallel to ray 1; not ray 1
    pair[bi, i1] = False
    # T_{1,j} = o_1 + t1j·d_1: eq. 5 on rays {1, j} (the weight 1/s_j² cancels).
    t1j = -cg / np.maximum(cc, _MIN_SIN2)
    e = g + t1j * c                                  # (T_{1,j} − o_j) × d_j: |e| = D_j
    D2 = _dot(e, e, 0)
    # (7): d_j · (T_{1,j} − o_j) = d_j · (o_1 − o_j) + t1j · d_j · d_1 > 0.
    ahead = _dot(d, w5[:3], 0) + t1j * _dot(d, d1[:3], 0) > 0
    keep = pair & (D2 < config.vl_3d_m ** 2) & ahead  # (6) and (7)
    wk = keep / s2                                   # the paper's weights on the kept rays
    den = _dot(cc, wk, 1)                            # Σ |d_1 × m_j|²
    valid = den > 0                                  # ray 1 and at least one kept ray
    t = -_dot(cg, wk, 1) / np.where(valid, den, 1.0)  # eq. 5
    T = np.ascontiguousarray((o1[:3, :, 0] + t * d1[:3, :, 0]).T)  # B×3
    e = g + t[:, None] * c                           # distance of T from ray j: |e| (0 for ray 1)
    used = keep.copy()
    used[bi, i1] = valid
    return _result("paper", T, valid, used, _dot(e, e, 0), cand, prev_points_m)


def _result(method: str, T: np.ndarray, valid: np.ndarray, used: np.ndarray, dist2: np.ndarray,
            cand: np.ndarray, prev: np.ndarray) -> Fused3D:
    n = used.sum(axis=1)
    residual = np.sqrt((used * dist2).sum(axis=1) / np.maximum(n, 1))
    points = T
    if not valid.all():  # the common case skips the copies
        held = ~valid
        residual[held] = np.nan
        points = T.copy()
        points[held] = prev[held]
    return Fused3D(method=method, points_m=points, valid=valid, used=used, residual_m=residual,
                   n_rays=n, n_candidates=cand.sum(axis=1))


# -- the better estimator: consensus start, weighted all-ray least squares, outlier rejection ---


def _consensus(r: Rays, cand: np.ndarray, prev_points_m: np.ndarray, tol_m: float,
               rows: np.ndarray) -> np.ndarray:
    """K×C: for the K blobs selected by `rows` (B bool), the rays that agree with the
    best-supported pairwise intersection.

    Every pair of candidate rays that meets in front of both cameras proposes the midpoint of
    their common perpendicular; a proposal's support is the candidates passing within `tol_m`
    of it, in front. The proposal with the most support wins (ties: the one nearest the previous
    position, then the lowest pair index). A blob with no proposal keeps all its candidates
    (the least-squares steps then hold it). This is what makes the estimator robust to a
    wrong view that is also the most reliable one, or to two views that agree on a wrong point
    (swapped hands), which greedy worst-ray rejection after an all-ray solve is not.
    """
    cand, prev_points_m = cand[rows], prev_points_m[rows]
    B, C = cand.shape
    if C < 2:
        return cand.copy()
    I, J = _PAIRS.get(C) or _PAIRS.setdefault(C, np.triu_indices(C, 1))
    D = np.ascontiguousarray(r.d[:, rows].transpose(1, 2, 0))   # K×C×3
    O = np.ascontiguousarray(r.o.T)                         # C×3
    di, dj = D[:, I], D[:, J]                               # B×P×3
    w0 = O[I] - O[J]                                        # P×3
    b = _dot(di, dj, -1)
    dd, ee = _dot(di, w0, -1), _dot(dj, w0, -1)
    denom = 1.0 - b * b
    ok = cand[:, I] & cand[:, J] & (denom > _MIN_SIN2)
    denom = np.where(ok, denom, 1.0)
    s = (b * ee - dd) / denom
    t = (ee - b * dd) / denom
    ok &= (s > 0) & (t > 0)
    mid = 0.5 * (O[I] + s[..., None] * di + O[J] + t[..., None] * dj)   # B×P×3
    v = mid[:, :, None, :] - O                                          # B×P×C×3
    along = _dot(v, D[:, None], -1)                                     # B×P×C
    off2 = _dot(v, v, -1) - along * along
    support = cand[:, None, :] & (off2 < tol_m * tol_m) & (along > 0)
    count = np.where(ok, support.sum(axis=2), -1)
    with np.errstate(invalid="ignore"):
        near = np.linalg.norm(mid - prev_points_m[:, None, :], axis=2)
    near = np.where(np.isfinite(near), near, 0.0)
    # Lexicographic: support first, then nearness to the previous point (bounded below 1).
    score = count - near / (1.0 + near)
    best = np.argmax(score, axis=1)
    bi = np.arange(B)
    chosen = support[bi, best]
    found = count[bi, best] >= 2
    return np.where(found[:, None], chosen, cand)


_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _solve(Qt: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """argmin_p Σ_j w_j · |(I − d_j d_jᵀ)(p − o_j)|² per blob: (3×B points, B bool well-posed).

    Qt: B×13×C per-ray terms, rows d_k·d_l (k, l = x y z), (I − d dᵀ)·o, 1; w: B×C. The
    normal equations A·p = rhs (A = Σ w (I − d dᵀ), symmetric) are solved by the adjugate, whose
    rows are cross products of A's rows: degenerate blobs are flagged instead of raising.
    """
    S = np.matmul(Qt, w[:, :, None])[:, :, 0]       # B×13
    W = S[:, 12]                                     # Σ w
    B = len(W)
    A = W[:, None, None] * _EYE3 - S[:, :9].reshape(B, 3, 3)
    A5 = A[:, :, _PAD5]                              # rows padded x y z x y
    X, Y = A5[:, _NEXT1], A5[:, _NEXT2]
    adj = X[..., 1:4] * Y[..., 2:5] - X[..., 2:5] * Y[..., 1:4]  # row k: a_{k+1} × a_{k+2}
    det = _dot(A[:, 0], adj[:, 0], -1)
    ok = det > 1e-13 * W ** 3                        # two rays at angle θ: det / W³ = sin²θ / 4
    p = np.matmul(adj, S[:, 9:12, None])[:, :, 0] / np.where(ok, det, 1.0)[:, None]
    return p.T, ok


def _distances(r: Rays, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3×B points -> (B×C distance² from each point to each ray's line, B×C depth along the ray)."""
    v5 = p[_PAD5][:, :, None] - r.o5                 # 5×B×C: p − o_j
    cr = _cross5(v5, r.d5)
    return _dot(cr, cr, 0), _dot(v5[:3], r.d5[:3], 0)


def fuse_lsq(r: Rays, prev_points_m: np.ndarray, config: FusionConfig) -> Fused3D:
    """The better estimator (see the module docstring) on `r`; holds `prev_points_m` where it must.

    Weights "visibility" and "depth" take each ray's depth from the previous point (B×3
    `prev_points_m`) for the first solve and from the current point after every rejection;
    where there is no previous point the first solve takes every depth as 1 m.

    With "visibility" weights a blob whose first solve leaves a ray out of bounds is solved
    again from all its candidates under depth weights, which no one view dominates, before the
    visibility weights return on the clean set: a mismatched blob with the largest R would
    otherwise pull the point onto its own ray and get the good rays rejected instead.
    """
    d5, o5, R = r.d5, r.o5, r.reliability
    d, o = d5[:3], o5[:3]
    B, C = R.shape
    bi = np.arange(B)
    cand = R >= config.min_reliability
    use = cand.copy()
    has = use.sum(axis=1) >= 2
    do = _dot(d, o, 0)                               # B×C: d_j · o_j
    Qt = np.empty((B, 13, C))                        # per-ray terms of the normal equations
    Qt[:, :9] = (d[:, None] * d[None, :]).reshape(9, B, C).transpose(1, 0, 2)
    Qt[:, 9:12] = (o - do * d).transpose(1, 0, 2)    # (I − d dᵀ)·o
    Qt[:, 12] = 1.0
    with np.errstate(invalid="ignore"):
        depth0 = _dot(d, prev_points_m.T[:, :, None] - o, 0)
        depth0 = np.where(depth0 > _MIN_DEPTH_M, depth0, 1.0)  # NaN (no previous point) too
    f2 = r.focal_px ** 2
    gamma = config.visibility_power if config.weights == "visibility" else 0.0
    limit2 = config.max_ray_dist_m ** 2
    p = np.zeros((3, B))
    ok = np.zeros(B, dtype=bool)
    dist2 = np.zeros((B, C))
    depth = depth0

    def weights(kind: str) -> np.ndarray:
        if kind == "reliability":
            return use * R
        if kind == "uniform":
            return use * 1.0
        z2 = np.maximum(depth, _MIN_DEPTH_M) ** 2
        w = use * (f2 / z2)          # inverse variance of the distance to ray j, equal pixel noise
        if kind == "visibility" and gamma:
            counts = R if r.visible is None or not config.shared_pixels else r.visible
            area = use * counts * (z2 / f2)         # visible area, m²: px at z2/f2 m² each
            w = w * (area / np.maximum(area.max(axis=1, keepdims=True), 1e-300)) ** gamma
        return w

    last_w = np.zeros((B, C))

    def solve(active: np.ndarray, kind: str) -> np.ndarray:
        """Solve the active blobs; their B×C out-of-bounds rays (too far, or point behind)."""
        nonlocal dist2, depth, last_w
        w = weights(kind)
        last_w = w if active.all() else np.where(active[:, None], w, last_w)
        p_new, ok_new = _solve(Qt, w)
        if active.all():             # the usual frame: no masking
            p[:] = p_new
            ok[:] = ok_new & has
            dist2, depth = _distances(r, p)
        else:
            p[:, active] = p_new[:, active]
            ok[active] = ok_new[active] & has[active]
            d2, z = _distances(r, p)
            dist2 = np.where(active[:, None], d2, dist2)
            depth = np.where(active[:, None], z, depth)
        return use & ((dist2 > limit2) | (depth <= 0)) & (active & ok)[:, None]

    def reject(active: np.ndarray, kind: str) -> None:
        """Solve, and drop the worst ray while any is out of bounds; two that fail: hold."""
        for _ in range(C):
            bad = solve(active, kind)
            drop = bad.any(axis=1)
            if not drop.any():
                return
            n_use = use.sum(axis=1)
            ok[drop & (n_use <= 2)] = False          # two rays that still disagree: trust neither
            active = drop & (n_use > 2)
            if not active.any():
                return
            worst = np.argmax(np.where(bad, dist2 + (depth <= 0) * 1e9, -1.0), axis=1)  # behind first
            use[bi[active], worst[active]] = False

    retry = solve(has, config.weights).any(axis=1)     # the usual frame ends here: one solve
    if retry.any():
        # Some ray disagrees: start again from the rays the best pairwise proposal gathers.
        use[retry] = _consensus(r, cand, prev_points_m, config.max_ray_dist_m, retry)
        has = use.sum(axis=1) >= 2
        depth = np.where(retry[:, None], depth0, depth)
        if gamma:
            reject(retry & has, "depth")
            reject(retry & ok & has, "visibility")
        else:
            reject(retry & has, config.weights)
    valid = has & ok
    use &= valid[:, None]
    anchor = np.flatnonzero(_anchor_index(config.anchored, B) & valid)
    if len(anchor):
        # The weights of each blob's last solve (their depths from the point before it): a
        # fresh weights() call here would cost as much as the anchoring itself.
        p[:, anchor] = _on_best_ray(r, Qt, last_w * use, anchor)
        v5 = p[_PAD5][:, anchor, None] - r.o5
        cr = _cross5(v5, r.d5[:, anchor])
        dist2[anchor] = _dot(cr, cr, 0)
    return _result("lsq", p.T.copy(), valid, use, dist2, cand, prev_points_m)


@functools.lru_cache(maxsize=16)
def _anchor_index(names: tuple[str, ...], n_blobs: int) -> np.ndarray:
    rows = np.zeros(n_blobs, dtype=bool)
    rows[[BLOB_NAMES.index(b) for b in names if BLOB_NAMES.index(b) < n_blobs]] = True
    rows.setflags(write=False)
    return rows


def _on_best_ray(r: Rays, Qt: np.ndarray, w: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """3×K: for the K blobs `idx`, the point of their most reliable used ray (largest R; w > 0)
    nearest, in the w-weighted least-squares sense, to their other used rays.

    Σ_j w_j·dist²(p, ray j) = pᵀA p − 2 pᵀ rhs + const with A = Σ w_j P_j, rhs = Σ w_j P_j o_j,
    P_j = I − d_j d_jᵀ: `_solve`'s sums over the per-ray terms Qt (B×13×C). On p = o_1 + t·d_1
    the minimum is at t = d_1ᵀ(rhs − A o_1) / d_1ᵀ A d_1; ray 1 itself adds nothing to either
    (P_1 d_1 = 0), so it needs no special case, and the cost is one small solve. Scalar Python
    per blob after one product for the sums: K is 1 (the torso), where numpy's per-call cost
    on 3×3 numbers was most of the time.
    """
    out = np.empty((3, len(idx)))
    S_all = np.matmul(Qt[idx], w[idx][:, :, None])[:, :, 0].tolist()      # K×13
    for n, (i, S) in enumerate(zip(idx.tolist(), S_all)):
        wk, rel = w[i].tolist(), r.reliability[i].tolist()
        best = max(range(len(wk)), key=lambda c: rel[c] if wk[c] > 0 else -1.0)
        d1, o1 = r.d[:, i, best].tolist(), r.o[:, best].tolist()
        W = S[12]
        # A = W·I − S[:9] (row-major 3×3, symmetric), applied to d_1.
        ad = [W * d1[k] - (S[3 * k] * d1[0] + S[3 * k + 1] * d1[1] + S[3 * k + 2] * d1[2]) for k in range(3)]
        num = d1[0] * S[9] + d1[1] * S[10] + d1[2] * S[11] - (ad[0] * o1[0] + ad[1] * o1[1] + ad[2] * o1[2])
        den = d1[0] * ad[0] + d1[1] * ad[1] + d1[2] * ad[2]
        t = num / den if den > 0 else 0.0
        out[:, n] = (o1[0] + t * d1[0], o1[1] + t * d1[1], o1[2] + t * d1[2])
    return out


# -- the entry points ---------------------------------------------------------------------------

_FUSERS = {"paper": fuse_paper, "lsq": fuse_lsq}


def _as_rays(cache: RigCache, data: Any) -> Rays:
    if isinstance(data, Rays):
        return data
    if not isinstance(data, Observations):
        data = observations(cache, data)
    return rays(cache, data)


def _next_state(fused: Fused3D, state: FusionState) -> FusionState:
    return FusionState(fused.points_m.copy(), np.where(fused.valid, 0, state.held_frames + 1))


def follow(state: FusionState, points_m: np.ndarray) -> FusionState:
    """`state` with the tracked points (B×3 m; NaN: not known there) as where each blob was.

    Fusion's previous position is what breaks a consensus tie (two pairs of rays, each pair
    meeting) and gives the first solve its depths. Its own last point is the wrong one when
    the tracking refused it: in CMU 14_14 (arc) two cameras' left-hand trackers sat on the
    face and a third elsewhere, their rays met in a ghost 0.7 m from the hand, and once the
    two good views saw the hand again the tie went to the ghost, because fusion's last point
    was the ghost, for 0.4 s (the body, on one view, was 100–370 mm off). Following the
    tracked point, the good pair wins at once: that take's left hand p95 123 → 73 mm, no
    other suite row's blob median or p95 moving by more than 6 mm. The edges now move a hand's
    tracker off the face (`edge.blobs`, "Strays (hands)"), which removes that ghost at its
    source; on top of that rule this one moves two suite rows, a little the wrong way (CMU
    131_01 on the ring, right hand p95 70 → 80 mm over six frames its two good rays meet at
    164°; a punch's elbow p95 +9 mm), and is kept for the ghosts no edge rule catches: without
    it a ghost two good views contradict is believed after `reacquire_frames`."""
    p = np.asarray(points_m, dtype=np.float64)
    return FusionState(np.where(np.isfinite(p), p, state.points_m), state.held_frames)


def fuse(cache: RigCache, data: Any, state: FusionState | None, config: FusionConfig) -> tuple[Fused3D, FusionState]:
    """One instant: a receiver Group, packets by camera id, Observations or Rays -> (Fused3D, state).

    Pure: the new state is returned, `state` is not changed. None starts from nothing (NaN held).
    """
    r = _as_rays(cache, data)
    state = state if state is not None else FusionState.initial(r.shape[0])
    fused = _FUSERS[config.method](r, state.points_m, config)
    return fused, _next_state(fused, state)


def fuse_methods(cache: RigCache, data: Any, states: Mapping[str, FusionState] | None, config: FusionConfig,
                 methods: Sequence[str] = METHODS) -> dict[str, tuple[Fused3D, FusionState]]:
    """Every method in `methods` on the same rays (undistorted once), each with its own state.

    `config` supplies the shared thresholds; its `method` is ignored. Returns method ->
    (Fused3D, new state), for measuring the estimators side by side on the same input.
    """
    r = _as_rays(cache, data)
    out = {}
    for m in methods:
        if m not in _FUSERS:
            raise ValueError(f"fusion method {m!r} is not one of {', '.join(METHODS)}")
        st = (states or {}).get(m) or FusionState.initial(r.shape[0])
        fused = _FUSERS[m](r, st.points_m, config)
        out[m] = (fused, _next_state(fused, st))
    return out

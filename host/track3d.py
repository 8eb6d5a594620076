# SPDX-License-Identifier: MIT
"""Per-blob 3-D tracking after fusion: short gaps bridged, impossible jumps refused, every blob's
status reported.

Fusion needs two rays; a hand behind the body in all but one camera, or a foot hidden for a few
frames, is otherwise held where it was last fused, and a wrong fusion (a mismatched view that got
through) is taken as it is. Each blob keeps its last position and velocity (α–β: the velocity
follows the measured displacement with gain `velocity_gain`); per frame, with its prediction
p̂ = p + v·Δt:

* fused (two rays or more): taken as it is (no smoothing: no latency, no lag), but for two rays
  that cross at a shallow angle (nearly parallel, or nearly opposite: cameras facing each other
  across a ring), which fix the point across them and hardly along their bisector u. A 2-D
  error of σ (`ray_sigma_m` at the blob) on each ray is σ/√(1 − |d₁·d₂|) along u (the two-ray
  normal equations' smallest eigenvalue is 1 − |d₁·d₂|): 7σ for rays 164° apart, where CMU 131_01
  on the ring put a hand 64–221 mm off from two views each within 3 px. Where that is more than
  the prediction's own uncertainty (`predict_sigma_m`), the point along u is their
  variance-weighted mean (a Kalman update along u alone; across u, and wherever the rays cross
  more steeply, the point stays fusion's). Then, unless it is an impossible jump: farther from p̂ than `gate_m` + the blob's speed limit × Δt, or a hand (foot)
  farther from the torso than the body allows (`reach`, from the subject's height). A refused
  point is replaced by the prediction; `reacquire_frames` refusals in a row and the blob is
  taken where fusion puts it (it really went there: a tracking loss, not a jump);
* one ray, or a fused point refused: the point nearest to p̂ of the ray that passes nearest to
  it, when that is within the gate ("one view"; along the ray the point is the prediction
  itself, so the velocity is not updated from it, only halved each frame), leaving out a ray
  explained by another blob as below (a hidden hand's tracker on the other hand: followed, the
  hand slid onto that ray, CMU 131_01 on the arc 124 → 425 mm off in eight frames);
* no ray: p̂ for up to `max_bridge_s` ("predicted"), then held where it was last seen relative
  to the torso ("held": it moves as the torso has moved since, so a hand hidden from every
  camera while the performer walks on goes along instead of staying behind in the room);
* a blob not fused for longer than that (or never seen) is not taken back from a point of fewer
  than three rays when one of its rays is explained by another blob (fused: from two rays or
  more; a chain of one-view frames does not count, since the one ray it follows may be a
  tracker already on the other hand): it passes within
  `explained_m` of that blob's fused point, itself `apart_m` or more away (`EXPLAINERS`: a hand
  by the other hand or the head, the head by a hand, a foot by the other foot). Two rays always
  pass near each other somewhere; when a hidden hand's trackers sit on the other hand in one
  view and on a shin in another (CMU 131_01), their crossing is a ghost, which was believed and
  then kept by the one view still through it (the left hand 1.07 m off for half a second, and
  the identity search thrown off when the hand came back). A view on the other hand is no
  evidence for this one;
* a hand whose fused point is nearer the head's than `head_clearance` × the subject's height
  is the head seen as a hand (a hand on the cheek keeps its centre a head's half-width plus
  half its own thickness away: about 0.09 m on an adult): the hand's rays that pass that near
  the head's point are left out and the hand placed from the others (`_place`: two or more
  that agree within `gate_m`/3), else it is refused, however long that lasts. In CMU 14_14
  two edges' left-hand trackers sat on the face for seconds while two others saw the hand,
  and fusion took the face pair (p95 776 mm).

Status per blob (`STATUS`): fused, one_view, predicted, held, none (never seen). The cost is a
few vector operations per blob per frame (`blobcap-host bench`); nothing waits for a later frame.
Pure: state in, state out; time is what the caller passes.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np

from hal.wire import BLOB_NAMES
from host.fusion import Fused3D, Rays
from host.identity import ray_distance, triangulate

__all__ = ["Status", "TrackConfig", "TrackState", "TrackResult", "along_bisector", "update"]

HEAD, LH, RH, LF, RF, TORSO = range(6)
# The blobs whose point may explain a blob's ray (the same colour, by default: skin, socks).
EXPLAINERS: tuple[tuple[int, ...], ...] = ((LH, RH), (RH, HEAD), (LH, HEAD), (RF,), (LF,), ())


class Status(enum.IntEnum):
    FUSED = 0
    ONE_VIEW = 1
    PREDICTED = 2
    HELD = 3
    NONE = 4


STATUS = tuple(s.name.lower() for s in Status)


@dataclass(frozen=True)
class TrackConfig:
    """gate_m: how far beyond its speed limit a blob may land from its prediction.
    max_speed_m_s: 6, per blob (head, hands, feet, torso): a hand or foot in a punch or a kick
    reaches 10–14 m/s. reach: the farthest a hand / foot centre may be from the torso blob, as a
    share of the subject's height (arm span: 0.6 H covers an arm raised straight up or stretched
    out; a leg: 0.72 H covers a high kick). max_bridge_s: longest a blob is predicted on.
    velocity_gain: α–β gain of the velocity. reacquire_frames: refusals in a row after which the
    fused point is believed. explained_m, apart_m: when a lost blob's ray belongs to another
    blob (docstring); explained_m 0 turns the test off. head_clearance: the nearest a hand's
    centre comes to the head's, a share of the height (0.045: 79 mm at 1.75 m; 0 turns the test
    off). hold_on_body: a held blob moves with the torso (False: it stays where it was seen).
    ray_sigma_m, predict_sigma_m: a view's error across its ray at the blob (1-2 px at 3 m and a
    focal length of 500 px: 6-12 mm) and the prediction's (a hand's acceleration of ~50 m/s² is 28
    mm in a frame at 30 fps), for two rays crossing at a shallow angle (docstring; ray_sigma_m 0
    turns it off). enabled: False passes fusion's points through."""

    gate_m: float = 0.15
    max_speed_m_s: tuple[float, ...] = (4.0, 14.0, 14.0, 14.0, 14.0, 4.0)
    reach: tuple[float, float] = (0.6, 0.72)
    max_bridge_s: float = 0.3
    velocity_gain: float = 0.5
    reacquire_frames: int = 4
    explained_m: float = 0.05
    apart_m: float = 0.2
    head_clearance: float = 0.045
    hold_on_body: bool = True
    ray_sigma_m: float = 0.01
    predict_sigma_m: float = 0.03
    enabled: bool = True

    def __post_init__(self) -> None:
        if len(self.max_speed_m_s) != len(BLOB_NAMES) or min(self.max_speed_m_s) <= 0:
            raise ValueError("max_speed_m_s must hold 6 positive speeds (head, hands, feet, torso)")
        if not (self.gate_m > 0 and self.max_bridge_s >= 0 and 0 < self.velocity_gain <= 1 and self.reacquire_frames >= 1
                and self.explained_m >= 0 and self.apart_m >= 0 and 0 <= self.head_clearance < 0.2
                and self.ray_sigma_m >= 0 and self.predict_sigma_m > 0):
            raise ValueError("gate_m > 0, max_bridge_s >= 0, 0 < velocity_gain <= 1, reacquire_frames >= 1, "
                             "explained_m >= 0, apart_m >= 0, 0 <= head_clearance < 0.2, ray_sigma_m >= 0, "
                             "predict_sigma_m > 0")
        object.__setattr__(self, "max_speed_m_s", tuple(float(v) for v in self.max_speed_m_s))


@dataclass(frozen=True, eq=False)
class TrackState:
    """points_m 6×3 (last accepted, NaN: never), velocity_m_s 6×3, t_seen_ns 6 (when last
    accepted), refused 6 (refusals in a row), torso_at_m 6×3 (the torso's point when each was
    last accepted, NaN: unknown), t_fused_ns 6 (when last fused from two rays or more: a one-view
    frame is accepted, but is no evidence that the blob is where its trackers are). Kept as
    Python lists: the per-pose update is scalar code (numpy's per-call cost is most of the time
    for 18 numbers)."""

    points_m: list
    velocity_m_s: list
    t_seen_ns: list
    refused: list
    torso_at_m: list = dataclasses.field(default_factory=lambda: [_NAN3] * len(BLOB_NAMES))
    t_fused_ns: list = dataclasses.field(default_factory=lambda: [0] * len(BLOB_NAMES))

    @classmethod
    def initial(cls) -> "TrackState":
        n = len(BLOB_NAMES)
        return cls([[math.nan] * 3 for _ in range(n)], [[0.0] * 3 for _ in range(n)], [0] * n, [0] * n, [_NAN3] * n,
                   [0] * n)

    def predict(self, t_ns: int, max_bridge_s: float = 0.3) -> np.ndarray:
        """6×3 predicted positions at `t_ns` (NaN: never seen; the last position past the bridge)."""
        return np.array(self.predict_lists(t_ns, max_bridge_s))

    def predict_lists(self, t_ns: int, max_bridge_s: float = 0.3) -> list:
        """`predict` as 6 lists of 3 floats (what the per-pose scalar code wants)."""
        out = []
        t_ns = int(t_ns)
        for p, v, t in zip(self.points_m, self.velocity_m_s, self.t_seen_ns):
            c = min(max((t_ns - t) / 1e9, 0.0), max_bridge_s)
            out.append([p[0] + v[0] * c, p[1] + v[1] * c, p[2] + v[2] * c])
        return out


@dataclass(frozen=True, eq=False)
class TrackResult:
    """points_m 6×3 (what the body is solved from), status 6 (`Status`)."""

    points_m: np.ndarray
    status: np.ndarray

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(STATUS[s] for s in self.status)


_FUSED, _ONE_VIEW, _PREDICTED, _HELD, _NONE = (int(s) for s in Status)
_NAN3 = (math.nan, math.nan, math.nan)     # shared: entries are replaced, never changed in place
_ZERO3 = (0.0, 0.0, 0.0)


def _finite(p) -> bool:
    return math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])


def _nearest_on_ray(o: np.ndarray, d: np.ndarray, p: np.ndarray) -> np.ndarray:
    t = max(0.0, float((p - o) @ d))
    return o + t * d


def _explainers(b: int, ref, xs: list, ok_x: list, fused: Fused3D, config: TrackConfig) -> list:
    """The fused points (two rays or more) of the blobs that may explain blob `b`'s rays
    (`EXPLAINERS`), `apart_m` or more from `ref` (`b`'s point or prediction)."""
    return [xs[k] for k in EXPLAINERS[b] if ok_x[k] and fused.n_rays[k] >= 2 and math.dist(ref, xs[k]) >= config.apart_m]


def _ray_explained(o: np.ndarray, d: np.ndarray, others: list, explained_m: float) -> bool:
    """Whether the ray (o, d) passes within `explained_m` of one of the points `others`."""
    return any(math.dist(_nearest_on_ray(o, d, np.array(q)).tolist(), q) <= explained_m for q in others)


def _explained(b: int, x, xs: list, ok_x: list, fused: Fused3D, r: Rays, config: TrackConfig) -> bool:
    """Whether one of the rays blob `b`'s point `x` was fused from passes within `explained_m`
    of another blob's fused point (`EXPLAINERS`) that is `apart_m` or more from `x`."""
    others = _explainers(b, x, xs, ok_x, fused, config)
    return bool(others) and any(_ray_explained(r.o[:, c], r.d[:, b, c], others, config.explained_m)
                                for c in np.flatnonzero(fused.used[b]).tolist())


def along_bisector(x: list, predicted: list, d1: np.ndarray, d2: np.ndarray, ray_sigma_m: float,
                   predict_sigma_m: float) -> list:
    """Two-ray point `x` with its component along the rays' bisector u taken as the
    variance-weighted mean of its own and the prediction's, where the rays fix it less well
    there than the prediction does (module docstring); else `x` as it is. d1, d2: unit ray
    directions (3,)."""
    c = float(d1 @ d2)
    weak = max(1.0 - abs(c), 1e-9)                   # smallest eigenvalue of 2I − d1d1ᵀ − d2d2ᵀ
    var_u = ray_sigma_m * ray_sigma_m / weak
    var_p = predict_sigma_m * predict_sigma_m
    if var_u <= var_p:
        return x
    u = d1 + d2 if c >= 0 else d1 - d2
    u = u / np.linalg.norm(u)
    k = var_u / (var_u + var_p)
    shift = k * float((np.array(predicted) - np.array(x)) @ u)
    return (np.array(x) + shift * u).tolist()


def _place(b: int, r: Rays, away_from, clearance_m: float, tol_m: float):
    """Blob `b`'s least-squares point from its rays (R > 0) that pass farther than
    `clearance_m` from `away_from`; the worst dropped while one is more than `tol_m` off or
    the point is behind a camera. None unless two or more remain."""
    q = np.array(away_from)
    cams = [c for c in np.flatnonzero(r.reliability[b] > 0).tolist()
            if np.linalg.norm(_nearest_on_ray(r.o[:, c], r.d[:, b, c], q) - q) > clearance_m]
    while len(cams) >= 2:
        o, d = r.o[:, cams].T, r.d[:, b, cams].T                # k×3
        x = triangulate(o, d)
        off = ray_distance(o, d, x) + (np.einsum("ki,ki->k", x - o, d) <= 0) * 1e9
        if off.max() <= tol_m:
            return x.tolist()
        del cams[int(np.argmax(off))]
    return None


def update(state: TrackState, fused: Fused3D, r: Rays | None, t_ns: int, height_m: float,
           config: TrackConfig = TrackConfig(), predicted: list | None = None) -> tuple[TrackResult, TrackState]:
    """One frame (module docstring). `r`: the rays fusion saw (for the one-view case).
    `predicted`: `state.predict_lists(t_ns, config.max_bridge_s)` if the caller has it already.

    Scalar Python over the six blobs: for 6×3 numbers that is several times faster than numpy's
    per-call overhead, and this runs on every pose."""
    if not config.enabled:
        return TrackResult(fused.points_m, np.where(fused.valid, _FUSED, _HELD)), state
    n = len(BLOB_NAMES)
    # Shallow copies: a blob's entry is replaced, never changed in place, so the old state's
    # lists are shared safely.
    pts = list(state.points_m)
    vel = list(state.velocity_m_s)
    t_seen = list(state.t_seen_ns)
    refused = list(state.refused)
    torso_at = list(state.torso_at_m)
    t_fused = list(state.t_fused_ns)
    xs = fused.points_m.tolist()
    valid = fused.valid.tolist()
    bridge_s, gate, gain0 = config.max_bridge_s, config.gate_m, config.velocity_gain
    max_speed, reacquire = config.max_speed_m_s, config.reacquire_frames
    t_ns = int(t_ns)
    known = [_finite(p) for p in pts]
    dt = [(t_ns - t) / 1e9 for t in t_seen]
    pred = predicted if predicted is not None else state.predict_lists(t_ns, bridge_s)
    ok_x = [valid[b] and _finite(xs[b]) for b in range(n)]
    torso = xs[TORSO] if ok_x[TORSO] else pred[TORSO]
    torso_ok = _finite(torso)
    reach = (math.inf, config.reach[0], config.reach[0], config.reach[1], config.reach[1], math.inf)
    clearance = config.head_clearance * height_m if ok_x[HEAD] else 0.0
    out = [_NAN3] * n
    status = [_NONE] * n
    for b in range(n):
        recent = known[b] and dt[b] <= bridge_s
        fused_lately = known[b] and (t_ns - t_fused[b]) / 1e9 <= bridge_s
        new, gain = None, gain0
        if ok_x[b]:
            x = xs[b]
            if recent and r is not None and config.ray_sigma_m > 0 and fused.n_rays[b] == 2:
                c1, c2 = np.flatnonzero(fused.used[b]).tolist()
                x = along_bisector(x, pred[b], r.d[:, b, c1], r.d[:, b, c2], config.ray_sigma_m, config.predict_sigma_m)
            far = recent and math.dist(x, pred[b]) > gate + max_speed[b] * max(dt[b], 0.0)
            if not far and torso_ok and reach[b] != math.inf:
                far = math.dist(x, torso) > reach[b] * height_m
            if clearance and (b == LH or b == RH) and math.dist(x, xs[HEAD]) < clearance:
                # The head, seen as a hand (docstring): the views that see the hand elsewhere.
                x = _place(b, r, xs[HEAD], clearance, gate / 3) if r is not None else None
                if x is not None and math.dist(x, xs[HEAD]) >= clearance and \
                        not (recent and math.dist(x, pred[b]) > gate + max_speed[b] * max(dt[b], 0.0)):
                    new, refused[b], status[b] = x, 0, _FUSED
            elif not fused_lately and r is not None and config.explained_m > 0 and fused.n_rays[b] < 3 \
                    and _explained(b, x, xs, ok_x, fused, r, config):
                pass                         # a ghost: kept lost (docstring)
            elif not far or not known[b] or refused[b] + 1 >= reacquire:
                new, refused[b], status[b] = x, 0, _FUSED
            else:
                refused[b] += 1
        if new is None and recent and r is not None:
            # Not fused, or refused: the view whose ray passes nearest the prediction, if one
            # passes within the gate (a hand one camera still sees while the others lost it or
            # put their blob elsewhere).
            best, best_d = None, gate
            p_b = np.array(pred[b])
            others = _explainers(b, pred[b], xs, ok_x, fused, config) if config.explained_m > 0 else []
            for c in np.flatnonzero(r.reliability[b] > 0).tolist():
                y = _nearest_on_ray(r.o[:, c], r.d[:, b, c], p_b).tolist()
                dist = math.dist(y, pred[b])
                if dist <= best_d and not _ray_explained(r.o[:, c], r.d[:, b, c], others, config.explained_m):
                    best, best_d = y, dist
            if best is not None:
                new, status[b] = best, _ONE_VIEW
        if new is not None:
            d = dt[b]
            if status[b] == _ONE_VIEW:
                # One ray fixes the blob across it, not along it: there the "measurement" is
                # the prediction echoed back, and fed to the velocity it runs away along the ray
                # frame after frame (a punch seen by one camera: 2.7 m in a second). So the
                # velocity is not updated from it, only let die out.
                v = vel[b]
                vel[b] = [0.5 * v[0], 0.5 * v[1], 0.5 * v[2]]
            elif known[b] and 0 < d <= bridge_s:
                p, v, keep = pts[b], vel[b], 1.0 - gain
                vel[b] = [gain * (new[0] - p[0]) / d + keep * v[0], gain * (new[1] - p[1]) / d + keep * v[1],
                          gain * (new[2] - p[2]) / d + keep * v[2]]
            else:
                vel[b] = _ZERO3
            pts[b], t_seen[b], out[b] = new, t_ns, new
            if status[b] == _FUSED:
                t_fused[b] = t_ns
            torso_at[b] = torso if torso_ok else _NAN3
        elif recent:
            out[b], status[b] = pred[b], _PREDICTED
        elif known[b]:
            p, t0 = pts[b], torso_at[b]
            if config.hold_on_body and b != TORSO and torso_ok and _finite(t0):    # where it was on the body (docstring)
                p = [p[0] + torso[0] - t0[0], p[1] + torso[1] - t0[1], p[2] + torso[2] - t0[2]]
            out[b], status[b] = p, _HELD
            vel[b] = _ZERO3
    return (TrackResult(np.array(out), np.array(status, dtype=np.int64)),
            TrackState(pts, vel, t_seen, refused, torso_at, t_fused))

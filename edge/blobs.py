# SPDX-License-Identifier: MIT
"""The 2-D perception module (2DPM, paper section 3.2): one frame + the tracker's state -> six
2-D blobs + the new state.

    perception = Perception.prepare(background, colours, TrackerConfig(), (320, 240), (640, 480))
    state = None
    for frame in camera:
        image = resize_to(frame.image, (320, 240))                 # the ICM's resize
        blobs, state = extract_blobs(image, perception, state)      # six hal.wire.Blob

Stages (pure functions; `edge.bench` times each; `extract_blobs` is the three in a row):

1. background (`find_subject`): background subtraction (`edge.background`) over the whole frame
   at the processing size; the clean foreground's bounding rectangle is the subject.
2. colour (`colour_stage`: `classify_subject`, `torso_blob`): eq. 3 through the lookup table
   (exact at 8 bits), only inside the rectangle and only on foreground pixels (a beige wall or
   a wooden door is as skin-coloured as skin: keeping the background out is the background
   model's job); then the torso from the shirt pixels.
3. kmeans (`kmeans_stage`: `track_blobs`, `track_class`): the skin pixels clustered into head and
   hands, the sock pixels into the two feet; the six blobs and the new state.

Units. The tracker works in pixels of the processing size; blobs leave in pixels of the
calibrated image size (the rig file's): pixel centres map as x = (x' + 0.5)/s − 0.5 with
s = processing/calibrated size, second moments as σ² = σ'²/s² + (1/s² − 1)/12 (the variance of
the calibrated pixel grid inside one processing pixel). `n_min` is in processing pixels.

Rules chosen, and why (figures: tests/test_blobs.py on the simulator, printed with -s; each
rule below was measured on, and is needed by, some of its runs or held-out runs).

* View (`view_deg`, an addition to the paper). The paper's heuristics assume a camera the
  subject faces. An operator knows where each camera stands (the host can compute it from the
  rig: `hal.calibration.view_deg`): its bearing from the subject relative to the way the subject
  faces, 0 = in front, positive = towards the subject's right, ±180 = behind. Two things follow
  from it. The image axis along which the subject's left-right shows: a point l m to the
  subject's left and f m forward is seen at image x ∝ l·cos θ + f·sin θ, and (being l·sin θ −
  f·cos θ farther away) at image y ∝ −k·(l·sin θ − f·cos θ) when it is on the floor, k the
  foreshortening of floor depth (the sine of the camera's look-down angle); so
  cos θ·x − (sin θ/k)·y ∝ l whatever the stride f. And the depth order: from |θ| ≥ 10° the
  subject's near side is known (the right for θ > 0), and where the two blobs of a pair overlap
  in the image the far one is the hidden one (checked on the simulator's truth: in every frame
  of every run where one of an overlapping pair is mostly hidden and the other mostly visible,
  the hidden one is the far one, from 20° to 60° either side). With the default 0 the rules
  below are the paper's.
* Clustering criteria (the paper: colour similarity and distance to the previous centroid).
  Colour similarity is the colour class: the k-means runs per class (skin: head and both hands;
  sock: both feet), so a pixel can only join a blob of its own colour. Distance is measured in
  the blob's own shape: each cluster starts at its predicted centroid (last centroid + smoothed
  last displacement) and a pixel's distance to it is the Mahalanobis distance under the blob's
  last second moments (plus 1 px² and the motion's uncertainty), so an elongated hand passing
  close to the other hand keeps its own pixels. A blob's search range is that distance
  ≤ `gate_sigmas`, or within `search_min_px` of the centre; Ns (eq. 4) is the number of pixels
  assigned to the blob within it. `kmeans_iterations` Lloyd steps move the centres; the shapes
  stay fixed within a frame, and may grow by at most 1.5× a frame (a blob that absorbed clutter
  would otherwise widen its own range, absorb more and run away).
* One blob, one region. Of the pieces of its class its pixels fall in (pieces one pixel apart
  count as one; pieces of the class's own pixels, after the skin fringes below are dropped), a
  blob keeps the piece holding most of them; the rest go to the blob that alone keeps the
  piece they lie in, else back to the free pixels. A blob that took two separate regions (both
  feet merged in a side view at start-up, then one foot kicked away) would otherwise keep both
  for good; and a foot's heel that lies nearer its partner's centre than its own is its own.
* Skin fringes. Along the boundary between two other colours (plum trousers or the blue shirt
  against a grey floor or a beige wall) the mixed pixels can fall on the skin curve: lines one
  pixel wide that a lost hand took for itself and a tracked hand's search range grew along
  (without this rule the left hand, hidden behind the body in camera 0's walk, was "found" on
  the trousers' edge: R > 0 in 14 % of the frames it was hidden, over the four cameras). A skin
  pixel next to both the background and a cloth pixel, with at most two skin neighbours, is
  such a fringe and is dropped before the k-means.
* Contact. While two blobs of a class touch (their search ranges overlap), their measured
  shapes and motions are those of a merged region, not their own: each keeps the shape and the
  velocity it had before the contact, until they part. This keeps crossing hands their names.
  Each blob also keeps its usual size, n_ref (Ns smoothed with weight 0.3 a frame, 0.1 during a
  contact, when sizes still change as hands turn).
* Occlusion (an addition: the paper has none). When the two blobs of a pair touch and one
  shrinks below 0.4 of its usual size while the other keeps at least half of its own (and
  twice the shrunk one's share), the shrunk one is hidden behind the other: it is LOST (R = 0)
  instead of being dragged onto its partner's pixels, which is how feet crossing in a side view
  swapped names. With the depth order known, the hidden one must be the far one; when it is
  the near one the names are crossed, and both blobs swap names and memories (a wrong start-up
  is put right at the first crossing). For 10 frames a hidden blob stays in the k-means as a
  fixed centre coasting on its last velocity: the pixels that re-emerge there are its own, not
  its partner's, and it is back (REINITIALISED) once it shows 0.7 of its usual size.
* Strays (feet). Two feet whose centroids lie in one region of sock pixels while a free region
  of them (no tracker took it, touching none of the taken pixels) is larger than the smaller
  blob's share: the smaller had strayed onto its partner, and it moves to that region
  (REINITIALISED), its partner taking back the pixels it had lost (`_unshare`). Measured: seen
  from behind, a kicking foot set down beside the standing one had its tracker come down on the
  standing foot, keep a third of it for the rest of the take and leave the foot itself free
  15 px away (the ring's `kick`, camera 3: 23 px median error on that foot).
* Strays (hands). A hand whose centroid lies in the head's piece of skin, both hands tracked,
  while a free piece of skin (as above) is larger than that hand's share: the hand had stayed
  on the face when it left it, and it moves to that piece, the head taking back its pixels
  (the nearer the head's centre first; one a frame). In CMU 14_14 (arc) camera 0's right-hand
  tracker sat on the face for eight seconds, its left-hand tracker on the right hand, and the
  left hand, in plain view, belonged to no tracker; the host's fusion was then given a ghost
  (left hand p95 123 mm). With this rule: 24 mm, and its camera frames with crossed hands
  3.3 % → 0.9 % (the host's renames put right the names the move leaves crossed). A hand held
  to the face with no free skin elsewhere stays where it is; with the other hand lost, the free
  piece is recovery's to place.
* Reliability (eq. 4): R = Ns when Ns ≥ `n_min`, else 0. A blob below n_min, or hidden, is LOST:
  it keeps its last position and moments, reports R = 0, and takes no part in the k-means
  until it is found again (a lost blob left where another passes would otherwise steal its
  pixels), but for a hidden blob's coasting centre above.
* Start-up and recovery (the paper: the subject stands upright facing the camera). The class
  pixels no tracked blob took are split into connected components (pieces one pixel apart
  count as one); those of at least n_min pixels that do not touch a tracked blob (pieces of it
  its search range left out) are candidates. The head is the largest candidate whose centroid
  lies in the top `head_top` of the rectangle, with every piece inside its box. Hands (feet):
  with two to place, the one farther to the subject's left along the view's lateral axis is
  the subject's LEFT hand (foot): for hands cos θ·x (in a front view the image's right side, the
  paper's rule; the hands' heights say nothing), for feet, on the floor, cos θ·x − 2·sin θ·y
  (k = 0.5, a camera looking down about 30° at the floor); the two must be a quarter of their
  size apart along it, else the pair waits for a clearer frame (mid-stride in a side view the
  feet can be level on it). With one to place: in a side view (|θ| ≥ 45°, where the far one
  is hidden behind the body whenever it is near it) it is the near one, else it goes to the side
  of the body's midline it lies on (the torso's centroid, else the rectangle's centre), along
  the lateral axis (from behind the subject's left is the image's left; a rear camera once named
  every hand that came back from behind the body by the front's rule, the wrong one); one lost
  hand (foot) whose partner is tracked takes the largest candidate. Two more additions, both
  measured to matter in side views: (1) when both blobs of a pair were lost in the last 30
  frames, a candidate goes to the one lost nearest to it, if clearly nearer (half the
  distance); (2) a candidate whose surrounding ring is mostly another class's pixels (35 %:
  skin-coloured folds of trousers catching the light) is never used for recovery, and used at
  start-up only after the others. A blob found so is REINITIALISED in that frame.
* Shade (heads only). The shaded side of a head is often too dark or too grey for eq. 3, yet
  part of the head: the unclaimed foreground pixels (no tracked class) within `head_shade_px`+1
  of a solid patch of skin and inside the head's ellipse join the head (without them its
  centroid leans a pixel or more towards the light). Hands do not take them: beside a hand
  they are as often dark trousers as shaded skin, and a hand is measured better by its skin.
* Torso. The shirt covers torso and arms, and the torso's truth is the torso's own visible
  pixels. An opening (the obvious tool: a kernel wider than an arm, narrower than the torso)
  removes arms sticking out but not arms lying against or across the torso, which is where they
  are most of the time (measured: 5–6 px median error with the best opening, 14 px with all
  shirt pixels; even the torso's exact unoccluded silhouette would be 4–6 px off in most views,
  because the truth excludes what the arms cover). The occluding contour of an arm is a
  shading edge, however, even inside the shirt: the torso is the 4-connected region of shirt
  pixels whose 3×3 morphological gradient (max over channels) is at most `torso_edge_dn`,
  opened by an ellipse `torso_open` × the rectangle's height wide to cut leaks through gaps in
  the contour, taken around the last torso centroid (else the deepest point of those pixels),
  then grown back by `torso_grow_px` within the shirt mask (the band the edge test removed
  along the torso's own outline). About 1.2 px median error:
  what is left is where an arm lies across or in front of the torso (the strip of chest above
  an arm across it is cut off from the region; an arm hanging in front of it in a side view
  has no contour against it). Tried and measured worse: edges as barriers only, Canny edges,
  adding smooth pieces within the region's width, a box between the head and the waist; and
  no better, on held-out runs: counting the region's outline of mixed pixels half.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge.background import BackgroundModel, bounding_rect, foreground, thresholds
from edge.colour import ColourLUT, ColourModel
from hal.wire import BLOB_NAMES, Blob, Status

__all__ = ["TrackerConfig", "Perception", "TrackState", "BlobTrack", "ClassResult", "resize_to", "extract_blobs",
           "find_subject", "classify_subject", "class_mask", "torso_blob", "track_class", "track_blobs",
           "colour_stage", "kmeans_stage", "ColourStage", "shade_pixels", "initial_state", "swap_names", "BlobGroup",
           "SKIN", "SOCK", "SHIRT", "HEAD_ONLY"]

# Labels of the tracker's class map (Perception remaps the colour model's labels to these).
SKIN, SOCK, SHIRT, OTHER = 1, 2, 3, 4     # OTHER: any other class of the model (trousers, ...)
HEAD_ONLY = 5                             # a class of the head's own (a cap, hair): the head alone
HEAD, LEFT_HAND, RIGHT_HAND, LEFT_FOOT, RIGHT_FOOT, TORSO = range(6)


@dataclass(frozen=True)
class BlobGroup:
    """The blobs one tracker label's pixels are clustered into. label: the tracker label; ids:
    the blobs (BLOB_NAMES indices); kinds: "head", "left" or "right" per blob (the start-up
    rules); on_floor: the pair stands on the floor (feet: its start-up naming reads image y as
    depth); shade: the head may add the shaded pixels beside it (`shade_pixels`); fringes: mixed
    pixels along cloth-background boundaries that fall on this colour are dropped (skin)."""

    label: int
    ids: tuple[int, ...]
    kinds: tuple[str, ...]
    on_floor: bool = False
    shade: bool = False
    fringes: bool = False


# The paper's: skin makes the head and both hands, socks the feet.
_CLASS_BLOBS = (BlobGroup(SKIN, (HEAD, LEFT_HAND, RIGHT_HAND), ("head", "left", "right"), shade=True, fringes=True),
                BlobGroup(SOCK, (LEFT_FOOT, RIGHT_FOOT), ("left", "right"), on_floor=True))
# With a head class of its own: it makes the head, skin the hands.
_HEAD_APART = (BlobGroup(HEAD_ONLY, (HEAD,), ("head",), shade=True),
               BlobGroup(SKIN, (LEFT_HAND, RIGHT_HAND), ("left", "right"), fringes=True),
               BlobGroup(SOCK, (LEFT_FOOT, RIGHT_FOOT), ("left", "right"), on_floor=True))
_SHAPE_FLOOR_PX2 = 1.0      # added to a blob's moments before inverting: a 1-pixel blob still has a shape
_MAX_ENCLOSED = 0.35       # recovery: largest share of a candidate's ring that may be another class
_RECENT_FRAMES = 30        # recovery: a blob lost this recently is looked for where it was lost
_MAX_GROWTH = 1.5          # per frame, of a blob's search-range shape (trace of its moments)
_OCCLUDED = 0.4            # a blob touching its partner is hidden below this share of its usual Ns ...
_KEPT = 0.5                # ... while the partner keeps at least this share of its own (and twice its share)
_VISIBLE = 0.7             # a hidden blob is back when it shows this share of its usual size
_HOLD_FRAMES = 10          # a blob hidden behind its partner is looked for where it went for this long
_REF_GAIN = 0.3            # weight of the newest Ns in a blob's usual size (n_ref) ...
_REF_GAIN_CONTACT = 0.1    # ... and while it touches another blob
_DEPTH_MIN_DEG = 10.0      # |view_deg| from which the near side is known (occlusion order)
_CLEAR = 0.25              # start-up: the pair's two candidates must lie this share of their size apart
_SIDE_MIN_DEG = 45.0       # a side view (|view_deg| in [45, 135]): one blob of a pair seen alone is the near one
_FLOOR_K = 0.5             # start-up: image-y foreshortening of depth (sin of the camera's look-down angle)
_K3 = np.ones((3, 3), dtype=np.uint8)
_UNCLAIMED = np.zeros(256, np.uint8)       # label -> 255 where no tracked class claims the pixel
_UNCLAIMED[[0, OTHER]] = 255


@dataclass(frozen=True)
class TrackerConfig:
    """2DPM settings: the [tracker] table of the edge config (keys = field names; all optional).

    n_min: eq. 4's Nmin, processing px. background_k_sigma, background_floor_dn: a channel is
    foreground when it departs from the background mean by more than max(k·σ, floor) DN.
    clean_px: square opening (processing px) that removes speckle from the foreground before the
    bounding rectangle; rect_margin_px: the rectangle grows by this. lut_bits: colour lookup
    table depth (8 = exact). torso_edge_dn, torso_open, torso_grow_px: the torso's contour test
    (DN), leak-cutting opening (fraction of the rectangle's height; 0 = none) and grow-back (px).
    head_shade_px: reach of the head's shaded side beyond its solid skin (px; 0 = none).
    gate_sigmas, search_min_px: a blob's search range (Mahalanobis radius; Euclidean minimum,
    processing px). kmeans_iterations: Lloyd steps per frame. velocity_gain: weight of the newest
    displacement in the velocity estimate (0–1). head_top: the head is looked for in this top
    fraction of the rectangle. predict: start each cluster at its last centroid + velocity.
    view_deg: where this camera stands as the subject sees it, degrees in [−180, 180]: 0 = in
    front (the paper's assumption), positive = towards the subject's right, ±180 = behind
    (`hal.calibration.view_deg` computes it from the rig); it tells the start-up which hand and
    foot is which and the occlusion rule which one is hidden (module docstring).
    """

    n_min: int = 8
    background_k_sigma: float = 4.0
    background_floor_dn: float = 12.0
    clean_px: int = 3
    rect_margin_px: int = 3
    lut_bits: int = 8
    torso_edge_dn: float = 20.0
    torso_open: float = 0.03
    torso_grow_px: int = 3
    head_shade_px: int = 1
    gate_sigmas: float = 3.0
    search_min_px: float = 3.0
    kmeans_iterations: int = 2
    velocity_gain: float = 0.6
    head_top: float = 0.3
    predict: bool = True
    view_deg: float = 0.0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ValueError(f"tracker {name} = {getattr(self, name)!r}: {why}")

        for name in ("n_min", "clean_px", "rect_margin_px", "lut_bits", "torso_grow_px", "head_shade_px",
                     "kmeans_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                bad(name, "must be an integer")
        for name in ("background_k_sigma", "background_floor_dn", "torso_edge_dn", "torso_open", "gate_sigmas",
                     "search_min_px", "velocity_gain", "head_top", "view_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a finite number")
        if not isinstance(self.predict, bool):
            bad("predict", "must be true or false")
        if self.n_min < 1:
            bad("n_min", "must be at least 1 pixel")
        if self.background_k_sigma < 0:
            bad("background_k_sigma", "must be >= 0")
        if not 0 <= self.background_floor_dn <= 255:
            bad("background_floor_dn", "must be 0–255 DN")
        if not 0 <= self.clean_px <= 15:
            bad("clean_px", "must be 0–15 px")
        if not 0 <= self.rect_margin_px <= 100:
            bad("rect_margin_px", "must be 0–100 px")
        if not 4 <= self.lut_bits <= 8:
            bad("lut_bits", "must be 4–8")
        if not 0 < self.torso_edge_dn <= 255:
            bad("torso_edge_dn", "must be in (0, 255] DN")
        if not 0 <= self.torso_open < 0.5:
            bad("torso_open", "must be in [0, 0.5) (a fraction of the subject's height)")
        if not 0 <= self.torso_grow_px <= 10:
            bad("torso_grow_px", "must be 0–10 px")
        if not 0 <= self.head_shade_px <= 5:
            bad("head_shade_px", "must be 0–5 px")
        if not self.gate_sigmas > 0:
            bad("gate_sigmas", "must be positive")
        if self.search_min_px < 0:
            bad("search_min_px", "must be >= 0 px")
        if not 1 <= self.kmeans_iterations <= 20:
            bad("kmeans_iterations", "must be 1–20")
        if not 0 < self.velocity_gain <= 1:
            bad("velocity_gain", "must be in (0, 1]")
        if not 0 < self.head_top <= 1:
            bad("head_top", "must be in (0, 1]")
        if not -180 <= self.view_deg <= 180:
            bad("view_deg", "must be in [-180, 180] degrees")


@dataclass(frozen=True, eq=False)
class Perception:
    """Everything 2DPM precomputes for one camera at the processing size.

    mean_u8, threshold: H×W×3 uint8 background mean and foreground thresholds (processing size).
    lut: the colour table remapped to the tracker's labels (0 none, SKIN, SOCK, SHIRT, OTHER).
    processing_size, calibrated_size: (width, height) px. scale: (sx, sy) = processing/calibrated.
    forced: H×W uint8 (255) the pixels the background never saw empty, always foreground (the
    colour classes alone decide there), or None. groups: which tracker label makes which blobs
    (the paper's: skin the head and hands; with a head class of the model's own, `_HEAD_APART`).
    """

    config: TrackerConfig
    mean_u8: np.ndarray
    threshold: np.ndarray
    lut: ColourLUT
    processing_size: tuple[int, int]
    calibrated_size: tuple[int, int]
    scale: tuple[float, float]
    forced: np.ndarray | None = None
    groups: tuple[BlobGroup, ...] = _CLASS_BLOBS

    CLASS_NAMES = ("skin", "sock", "shirt")

    @classmethod
    def prepare(cls, background: BackgroundModel, colours: ColourModel, config: TrackerConfig,
                processing_size: tuple[int, int], calibrated_size: tuple[int, int]) -> "Perception":
        """Precompute for one camera: `background` at the capture size (resized here to the
        processing size), `colours` with classes named skin, sock and shirt (other classes, e.g.
        trousers, compete in eq. 3 but are not tracked). ValueError when a class is missing or a
        size is not positive. Building the exact colour table takes 0.1–0.5 s the first time a
        colour model is used (it is kept with the model)."""
        pw, ph = (int(v) for v in processing_size)
        cw, ch = (int(v) for v in calibrated_size)
        if min(pw, ph, cw, ch) < 1:
            raise ValueError(f"sizes must be positive: processing {processing_size}, calibrated {calibrated_size}")
        remap, groups = cls.labels_of(colours)
        bg = background.resized(pw, ph)
        full = colours.lut(config.lut_bits)
        table = cv2.LUT(full.table.reshape(-1, 1), remap).reshape(-1)   # 16 M entries: faster than numpy
        table.setflags(write=False)
        thr = thresholds(bg, config.background_k_sigma, config.background_floor_dn)
        mean = bg.mean_u8()
        forced = None if bg.unseen is None else np.where(bg.unseen, 255, 0).astype(np.uint8)
        for a in (thr, mean) + ((forced,) if forced is not None else ()):
            a.setflags(write=False)
        return cls(config=config, mean_u8=mean, threshold=thr, lut=ColourLUT(table, full.bits),
                   processing_size=(pw, ph), calibrated_size=(cw, ch), scale=(pw / cw, ph / ch), forced=forced,
                   groups=groups)

    @staticmethod
    def labels_of(colours: ColourModel) -> tuple[np.ndarray, tuple[BlobGroup, ...]]:
        """(colour label -> tracker label table, the blob groups) from the classes' roles.
        ValueError naming the blob no class makes, or a class made to share the head wrongly."""
        roles = colours.roles()
        missing = [r for r, labels in roles.items() if not labels]
        if missing:
            raise ValueError(f"no class of the colour model makes the {', '.join(missing)} (it has "
                             f"{', '.join(colours.names)}; skin makes the head and hands, sock the feet, shirt the "
                             f"torso, or a class's blobs say)")
        head, hands = set(roles["head"]), set(roles["hands"])
        remap = np.zeros(256, dtype=np.uint8)
        remap[1:len(colours.classes) + 1] = OTHER
        for k in roles["feet"]:
            remap[k] = SOCK
        for k in roles["torso"]:
            remap[k] = SHIRT
        for k in hands:
            remap[k] = SKIN
        if head == hands:
            return remap, _CLASS_BLOBS
        if head & hands:
            names = ", ".join(colours.classes[k - 1].name for k in sorted(head & hands))
            raise ValueError(f"class {names} makes the head and the hands while another class makes the head too; "
                             f"a head of its own colour is made by its classes only")
        for k in head:
            remap[k] = HEAD_ONLY
        return remap, _HEAD_APART

    def with_view(self, view_deg: float) -> "Perception":
        """The same perception for a camera the subject now sees from `view_deg` (the host's
        correction, from the rig and the tracked heading): only the tracker's view changes."""
        if not -180.0 <= view_deg <= 180.0:
            raise ValueError(f"view_deg {view_deg!r} is not in [-180, 180]")
        return dataclasses.replace(self, config=dataclasses.replace(self.config, view_deg=float(view_deg)))

    def to_calibrated(self, x: float, y: float) -> tuple[float, float]:
        """Processing-pixel coordinates -> calibrated-pixel coordinates (pixel centres)."""
        sx, sy = self.scale
        return (x + 0.5) / sx - 0.5, (y + 0.5) / sy - 0.5

    def moments_to_calibrated(self, sxx: float, sxy: float, syy: float) -> tuple[float, float, float]:
        """Second central moments, processing px² -> calibrated px²."""
        sx, sy = self.scale
        return (sxx / (sx * sx) + (1.0 / (sx * sx) - 1.0) / 12.0, sxy / (sx * sy),
                syy / (sy * sy) + (1.0 / (sy * sy) - 1.0) / 12.0)


@dataclass(frozen=True)
class BlobTrack:
    """One blob's memory, processing px.

    x, y: centroid; vx, vy: velocity (px/frame); n: Ns when last tracked; moments: (sxx, sxy,
    syy) px² when last tracked (what is reported); shape: the moments the search range uses (kept
    from before a contact while it lasts); tracked: found in the last frame; seen: ever found;
    lost: frames since it was last found (0 while found); n_ref: its usual Ns (smoothed);
    occluded: lost by hiding behind the other blob of its pair (not merely too small).
    """

    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    n: int = 0
    moments: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shape: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tracked: bool = False
    seen: bool = False
    lost: int = 0
    n_ref: float = 0.0
    occluded: bool = False


@dataclass(frozen=True)
class TrackState:
    """The tracker's memory between frames: one BlobTrack per blob (BLOB_NAMES order) and how
    many frames it has seen."""

    blobs: tuple[BlobTrack, ...]
    frames: int = 0


def initial_state() -> TrackState:
    """The state before the first frame: every blob unseen (extract_blobs accepts None too)."""
    return TrackState(tuple(BlobTrack() for _ in BLOB_NAMES), 0)


def swap_names(state: TrackState, hands: bool = False, feet: bool = False) -> TrackState:
    """The tracker's memory with the left and right hands' (feet's) names exchanged: the host
    saw from every view that this camera had them crossed, and from the next frame on its
    tracking continues under the right names."""
    blobs = list(state.blobs)
    if hands:
        blobs[LEFT_HAND], blobs[RIGHT_HAND] = blobs[RIGHT_HAND], blobs[LEFT_HAND]
    if feet:
        blobs[LEFT_FOOT], blobs[RIGHT_FOOT] = blobs[RIGHT_FOOT], blobs[LEFT_FOOT]
    return TrackState(tuple(blobs), state.frames)


# -- stage 0: the ICM's resize ---------------------------------------------------------------


def resize_to(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """H×W×3 image resized to (width, height) px with INTER_AREA; the image itself when it
    already has that size."""
    w, h = int(size[0]), int(size[1])
    if image.shape[1] == w and image.shape[0] == h:
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


# -- stage 1: background subtraction ---------------------------------------------------------


def find_subject(image: np.ndarray, perception: Perception) -> tuple[np.ndarray, tuple[int, int, int, int] | None]:
    """(H×W uint8 raw foreground mask (255), the subject's bounding rectangle (x, y, w, h) px or
    None when nothing is foreground) of an H×W×3 BGR uint8 frame at the processing size."""
    fg = foreground(image, perception.mean_u8, perception.threshold)
    if perception.forced is not None:
        fg = cv2.bitwise_or(fg, perception.forced)
    c = perception.config
    return fg, bounding_rect(fg, c.clean_px, c.rect_margin_px)


# -- stage 2: colour classification and the torso -------------------------------------------


def classify_subject(image: np.ndarray, fg: np.ndarray, rect: tuple[int, int, int, int],
                     perception: Perception) -> np.ndarray:
    """h×w uint8 tracker labels (0, SKIN, SOCK, SHIRT, OTHER) of the rectangle's foreground pixels
    (background pixels are 0)."""
    x, y, w, h = rect
    labels = perception.lut.classify(image[y:y + h, x:x + w])
    return cv2.bitwise_and(labels, fg[y:y + h, x:x + w])


def class_mask(labels: np.ndarray, label: int) -> np.ndarray:
    """h×w uint8 mask (255) of one tracker label."""
    return cv2.compare(labels, label, cv2.CMP_EQ)


def torso_blob(roi_bgr: np.ndarray, shirt: np.ndarray, rect: tuple[int, int, int, int], config: TrackerConfig,
               hint: tuple[float, float] | None = None) -> tuple[int, float, float, tuple[float, float, float]]:
    """(Ns, x, y, (sxx, sxy, syy)) of the torso, processing px, from the rectangle's h×w×3 BGR
    pixels and h×w shirt mask (module docstring: contour test, opening, the torso's region,
    grow back). hint: the last torso centroid (processing px), where its region is looked for
    first; without it (or when it misses) the region is the one around the deepest point of
    the smooth shirt pixels (the thickest part of the shirt is the torso)."""
    grad = cv2.morphologyEx(roi_bgr, cv2.MORPH_GRADIENT, _K3)
    edge = np.maximum(np.maximum(grad[..., 0], grad[..., 1]), grad[..., 2])
    inner = cv2.bitwise_and(shirt, cv2.compare(edge, config.torso_edge_dn, cv2.CMP_LE))
    k = int(round(config.torso_open * rect[3])) | 1
    if k >= 3:
        inner = cv2.morphologyEx(inner, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    h, w = inner.shape
    seed = None
    if hint is not None:
        sx, sy = int(round(hint[0])) - rect[0], int(round(hint[1])) - rect[1]
        if 0 <= sx < w and 0 <= sy < h and inner[sy, sx]:
            seed = (sx, sy)
    if seed is None:
        dist = cv2.distanceTransform(inner, cv2.DIST_L1, 3)
        _, peak, _, loc = cv2.minMaxLoc(dist)
        seed = loc if peak > 0 else None
    if seed is None:
        region = shirt           # no smooth shirt region at all: the shirt as it is
    else:
        # The seed's 4-connected region, marked 128 in place (inner is ours to overwrite).
        cv2.floodFill(inner, None, seed, 128, flags=4)
        region = cv2.compare(inner, 128, cv2.CMP_EQ)
        g = config.torso_grow_px
        if g > 0:
            region = cv2.bitwise_and(cv2.dilate(region, np.ones((2 * g + 1, 2 * g + 1), np.uint8)), shirt)
    pts = cv2.findNonZero(region)
    if pts is None:
        return 0, 0.0, 0.0, (0.0, 0.0, 0.0)
    return (len(pts),) + _point_stats(pts.reshape(-1, 2), rect)


def _point_stats(pts: np.ndarray, rect: tuple[int, int, int, int]) -> tuple[float, float, tuple[float, float, float]]:
    """(x, y, (sxx, sxy, syy)) processing px of N×2 int rectangle coordinates."""
    p = pts.astype(np.float64)
    n = len(p)
    m = p.sum(axis=0) / n
    d = p - m
    c = (d.T @ d) / n
    return float(m[0]) + rect[0], float(m[1]) + rect[1], (float(c[0, 0]), float(c[0, 1]), float(c[1, 1]))


# -- stage 3: k-means tracking ---------------------------------------------------------------


@dataclass(frozen=True)
class ClassResult:
    """track_class's answer, per blob of the class (processing px): Ns, centroid, moments,
    status, and whether it was in contact with another blob of the class."""

    n: tuple[int, ...]
    xy: tuple[tuple[float, float], ...]
    moments: tuple[tuple[float, float, float], ...]
    status: tuple[Status, ...]
    contact: tuple[bool, ...]
    source: tuple[int, ...] | None = None
    occluded: tuple[bool, ...] | None = None


def _stats(px: np.ndarray, py: np.ndarray) -> tuple[float, float, tuple[float, float, float]]:
    n = len(px)
    mx, my = float(px.mean()), float(py.mean())
    dx, dy = px - mx, py - my
    return mx, my, (float(dx @ dx) / n, float(dx @ dy) / n, float(dy @ dy) / n)


def _inverse_shape(t: BlobTrack, vx: float, vy: float) -> tuple[float, float, float, float]:
    """(ia, ib, ic, extent): the inverse of the search-range covariance (the blob's shape plus
    the floor plus the motion's uncertainty) and its largest standard deviation."""
    sxx, sxy, syy = t.shape
    extra = _SHAPE_FLOOR_PX2 + 0.25 * (vx * vx + vy * vy)
    a, b, c = sxx + extra, sxy, syy + extra
    det = a * c - b * b
    if det <= 1e-9:
        a, b, c, det = a + 1.0, 0.0, c + 1.0, (a + 1.0) * (c + 1.0)
    half_tr = 0.5 * (a + c)
    lam = half_tr + math.sqrt(max(half_tr * half_tr - det, 0.0))
    return c / det, -b / det, a / det, math.sqrt(lam)


def track_class(mask: np.ndarray, rect: tuple[int, int, int, int], tracks: tuple[BlobTrack, ...],
                kinds: tuple[str, ...], config: TrackerConfig, midline_x: float,
                labels: np.ndarray | None = None, shade: np.ndarray | None = None,
                regions: np.ndarray | None = None, on_floor: bool | None = None) -> ClassResult:
    """Cluster one colour class's pixels (the rectangle's h×w mask) into its blobs.

    tracks: the blobs' memory (processing px). kinds: per blob "head", "left" or "right" (the
    start-up heuristics). midline_x: the body's midline, processing px. labels: the rectangle's
    tracker labels (recovery rejects candidates enclosed by OTHER pixels). shade: h×w mask of
    unclaimed pixels a head may add (`shade_pixels`). on_floor: the pair stands on the floor
    (feet; None: a class without a head, as the socks are). Module docstring.

    The result's `source` says which old track each blob continues (None: its own); it differs
    when the occlusion order showed the pair's names crossed and swapped them back.
    """
    nb = len(tracks)
    n_out = [0] * nb
    xy = [(t.x, t.y) for t in tracks]
    mom = [t.moments for t in tracks]
    status = [Status.LOST] * nb
    contact = [False] * nb
    pts = cv2.findNonZero(mask)
    if pts is None:
        return ClassResult(tuple(n_out), tuple(xy), tuple(mom), tuple(status), tuple(contact))
    pts = pts.reshape(-1, 2)
    x0, y0 = rect[0], rect[1]
    px = pts[:, 0].astype(np.float32) + np.float32(x0)
    py = pts[:, 1].astype(np.float32) + np.float32(y0)
    taken = None
    held = frozenset(j for j, t in enumerate(tracks) if t.occluded and not t.tracked and t.lost < _HOLD_FRAMES)
    active = [j for j, t in enumerate(tracks) if t.tracked or j in held]
    touching: list[tuple[int, int]] = []
    comp = None if regions is None else regions[pts[:, 1], pts[:, 0]]
    if active:
        taken = _kmeans(px, py, active, tracks, config, n_out, xy, mom, status, contact, touching, held, comp)
    source = None
    hidden: list[int] = []
    pair = [j for j in range(nb) if kinds[j] != "head"]
    if len(pair) == 2 and tuple(pair) in touching:
        source = _occlusion(pair, kinds, tracks, config, n_out, xy, mom, status, contact, hidden)
    floor = ("head" not in kinds) if on_floor is None else on_floor
    if (floor and len(pair) == 2 and tuple(pair) in touching and not hidden and regions is not None
            and taken is not None and all(status[j] != Status.LOST for j in pair)):
        _unshare(mask, pts[taken], regions, rect, pair, labels, config, n_out, xy, mom, status, contact)
    heads = [j for j in range(nb) if kinds[j] == "head" and status[j] != Status.LOST]
    if (heads and len(pair) == 2 and not hidden and regions is not None and taken is not None
            and all(status[j] != Status.LOST for j in pair)):
        # A hand's tracker on the face while a piece of skin no tracker took lies elsewhere
        # (module docstring, "Strays"): at most one hand a frame, the one nearer the head's centre.
        head, taken_pts = heads[0], pts[taken]      # the taken pixels gathered once, not per hand
        for j in sorted(pair, key=lambda j: math.dist(xy[j], xy[head])):
            if _unshare(mask, taken_pts, regions, rect, [head, j], labels, config, n_out, xy, mom, status, contact,
                        stray=j):
                break
    missing = [j for j in range(nb) if status[j] == Status.LOST and j not in hidden]
    if missing:
        free = mask.copy()
        taken_mask = None
        if taken is not None:
            t = pts[taken]
            free[t[:, 1], t[:, 0]] = 0
            taken_mask = np.zeros_like(mask)
            taken_mask[t[:, 1], t[:, 0]] = 255
        view = [tracks[j if source is None else source[j]] for j in range(nb)]
        _recover(free, taken_mask, labels, rect, missing, kinds, tuple(view), status, config, midline_x, n_out, xy,
                 mom, floor)
    if shade is not None:
        heads = [j for j in range(nb) if kinds[j] == "head" and status[j] != Status.LOST]
        if heads:
            sp = cv2.findNonZero(shade)
            if sp is not None:
                sp = sp.reshape(-1, 2).astype(np.float64) + (x0, y0)
                for j in heads:
                    n_out[j], xy[j], mom[j] = _add_shade(n_out[j], xy[j], mom[j], sp)
    occluded = tuple(j in hidden for j in range(nb))
    return ClassResult(tuple(n_out), tuple(xy), tuple(mom), tuple(status), tuple(contact),
                       None if source is None else tuple(source), occluded)


def _is_side(view_deg: float) -> bool:
    """A side view: |view_deg| from 45° to 135°, both ends included (in degrees, so that a camera
    the rig puts at exactly 45° or 135°, as a ring of four does, is not decided by how the
    cosine rounds: it made the ring's rear cameras side views and its front ones not)."""
    return _SIDE_MIN_DEG <= abs(view_deg) <= 180.0 - _SIDE_MIN_DEG


def _near_kind(view_deg: float) -> str | None:
    """Which blob of a pair is nearer the camera ("left", "right"), or None when the view does
    not say (a camera in front of or behind the subject)."""
    if _DEPTH_MIN_DEG <= view_deg <= 180.0 - _DEPTH_MIN_DEG:
        return "right"
    if -180.0 + _DEPTH_MIN_DEG <= view_deg <= -_DEPTH_MIN_DEG:
        return "left"
    return None


def _occlusion(pair: list[int], kinds: tuple[str, ...], tracks: tuple[BlobTrack, ...], config: TrackerConfig,
               n_out: list[int], xy: list, mom: list, status: list[Status], contact: list[bool],
               hidden: list[int]) -> list[int] | None:
    """The pair's two tracked blobs touch: when one of them shrank to less than _OCCLUDED of its
    usual size while the other kept at least _KEPT of its own (and twice the shrunk one's
    share), the shrunk one is hidden behind the other and is LOST (appended to `hidden`). With
    a side view the hidden one must be the far one: when it is the near one the names are
    crossed, and are swapped back. Returns the sources (which old track each blob continues)
    when swapped, else None."""
    a, b = pair
    if status[a] != Status.TRACKED or status[b] != Status.TRACKED:
        # One that fell below n_min at once is merely LOST: flagging it hidden too was measured
        # (hands together in front of the chest) to keep it away longer, for nothing.
        return None
    ra = n_out[a] / max(tracks[a].n_ref, 1.0)
    rb = n_out[b] / max(tracks[b].n_ref, 1.0)
    if ra < _OCCLUDED and rb >= max(_KEPT, 2.0 * ra):
        hid = a
    elif rb < _OCCLUDED and ra >= max(_KEPT, 2.0 * rb):
        hid = b
    else:
        return None
    source = None
    near = _near_kind(config.view_deg)
    if near is not None and kinds[hid] == near:
        for v in (n_out, xy, mom, status, contact):
            v[a], v[b] = v[b], v[a]
        source = list(range(len(kinds)))
        source[a], source[b] = b, a
        hid = b if hid == a else a
    status[hid] = Status.LOST
    hidden.append(hid)
    return source


def _add_shade(n: int, centre: tuple[float, float], moments: tuple[float, float, float], pts: np.ndarray
               ) -> tuple[int, tuple[float, float], tuple[float, float, float]]:
    """A head's statistics with the shade pixels (N×2 processing px) inside its ellipse added.

    The ellipse is the blob's own (a uniformly filled ellipse ends at Mahalanobis distance 2 of
    its moments; 2.5 reaches the missing crescent)."""
    sxx, sxy, syy = moments[0] + 0.5, moments[1], moments[2] + 0.5
    det = sxx * syy - sxy * sxy
    if n <= 0 or det <= 0:
        return n, centre, moments
    dx = pts[:, 0] - centre[0]
    dy = pts[:, 1] - centre[1]
    d2 = (syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / det
    inside = pts[d2 <= 6.25]
    k = len(inside)
    if k == 0:
        return n, centre, moments
    # Pool the two sets: means and second moments by the parallel-axis rule.
    mx2, my2 = float(inside[:, 0].mean()), float(inside[:, 1].mean())
    d = inside - (mx2, my2)
    c2 = (float(d[:, 0] @ d[:, 0]) / k, float(d[:, 0] @ d[:, 1]) / k, float(d[:, 1] @ d[:, 1]) / k)
    tot = n + k
    mx = (n * centre[0] + k * mx2) / tot
    my = (n * centre[1] + k * my2) / tot
    a1x, a1y, a2x, a2y = centre[0] - mx, centre[1] - my, mx2 - mx, my2 - my
    out = ((n * (moments[0] + a1x * a1x) + k * (c2[0] + a2x * a2x)) / tot,
           (n * (moments[1] + a1x * a1y) + k * (c2[1] + a2x * a2y)) / tot,
           (n * (moments[2] + a1y * a1y) + k * (c2[2] + a2y * a2y)) / tot)
    return tot, (mx, my), out


def _kmeans(px: np.ndarray, py: np.ndarray, active: list[int], tracks: tuple[BlobTrack, ...],
            config: TrackerConfig, n_out: list[int], xy: list, mom: list, status: list[Status],
            contact: list[bool], touching: list[tuple[int, int]] | None = None,
            held: frozenset[int] = frozenset(), comp: np.ndarray | None = None) -> np.ndarray:
    """Lloyd iterations of the tracked blobs over the class's N pixels (px, py: N float32,
    processing px); fills the blobs' results in place and returns the N bool "taken" mask.

    A pixel is in blob a's search range when min(d²/gate², e²/search_min²) ≤ 1 (d: Mahalanobis,
    e: Euclidean distance to the centre) and goes to the blob where that is smallest. Each blob's
    Mahalanobis distance is a whitening u = R·(p − c) with RᵀR = Σ⁻¹ (Cholesky), so every blob's
    two distances come out of one N×2 · 2×4A matrix product: at a few hundred pixels numpy's
    per-call cost, not arithmetic, is what a frame pays for, hence the few, fused calls.
    """
    na = len(active)
    n = len(px)
    # Lanes (blobs, distance kinds) along rows, pixels along columns: every numpy call then
    # runs over contiguous rows, which at this size halves the cost of a Lloyd step. Per-blob
    # arithmetic stays in Python floats (numpy scalars cost more than they save here).
    P = np.empty((n, 6), np.float32)          # x, y, 1, x², xy, y²: every sum in one product
    P[:, 0] = px
    P[:, 1] = py
    P[:, 2] = 1.0
    rows: list[tuple[float, float]] = [(0.0, 0.0)] * (4 * na)
    cx = [0.0] * na
    cy = [0.0] * na
    ext = []
    g = config.gate_sigmas
    r = max(config.search_min_px, 1e-3)
    for a, j in enumerate(active):
        t = tracks[j]
        vx, vy = (t.vx, t.vy) if config.predict else (0.0, 0.0)
        steps = t.lost + 1 if j in held else 1     # a hidden blob coasts on from where it was hidden
        cx[a], cy[a] = t.x + vx * steps, t.y + vy * steps
        ia, ib, ic, e = _inverse_shape(t, vx, vy)
        r11 = math.sqrt(ia)
        r12 = ib / r11
        r22 = math.sqrt(max(ic - r12 * r12, 1e-12))
        # Scaled so that a squared length of 1 is the edge of the search range.
        rows[2 * a], rows[2 * a + 1] = (r11 / g, r12 / g), (0.0, r22 / g)
        rows[2 * na + 2 * a], rows[2 * na + 2 * a + 1] = (1.0 / r, 0.0), (0.0, 1.0 / r)
        ext.append(g * e + config.search_min_px)
    for a in range(na):
        for b in range(a + 1, na):
            if math.hypot(cx[a] - cx[b], cy[a] - cy[b]) < ext[a] + ext[b]:
                contact[active[a]] = contact[active[b]] = True
                if touching is not None:
                    touching.append((active[a], active[b]))
    fixed = {a for a, j in enumerate(active) if j in held}
    MT = np.array(rows, np.float32)
    proj = MT @ np.ascontiguousarray(P[:, :2].T)                   # 4A×N, before the centres
    col = [a for a in range(na) for _ in (0, 1)] * 2
    lanes = np.arange(na)[:, None]
    P3 = np.ascontiguousarray(P[:, :3])
    C = np.empty((na + 1, n), np.float32)
    C[na] = 1.0                                                    # the "no blob" lane
    off = np.empty((4 * na, 1), np.float32)
    for it in range(config.kmeans_iterations + 1):
        off[:, 0] = [m0 * cx[col[k]] + m1 * cy[col[k]] for k, (m0, m1) in enumerate(rows)]
        U = proj - off
        U *= U
        S = U[0::2] + U[1::2]                                      # 2A×N scaled Mahalanobis², Euclidean²
        np.minimum(S[:na], S[na:], out=C[:na])
        assign = C.argmin(axis=0)
        W = (assign == lanes).astype(np.float32)                   # A×N one-hot, "no blob" = all 0
        if it == config.kmeans_iterations:
            break
        sums = (W @ P3).tolist()                                   # A×(Σx, Σy, count)
        for a in range(na):
            sx, sy, k = sums[a]
            if k > 0 and a not in fixed:
                cx[a], cy[a] = sx / k, sy / k
    if comp is not None:
        # One blob, one region: of the pieces its pixels fall in, it keeps the one holding most
        # of them; the others go back to the free pixels (a blob that took two separate regions
        # would follow the larger, never let the other go, and its moments would run away).
        nc = int(comp.max()) + 1
        cnt = np.bincount(assign * nc + comp, minlength=(na + 1) * nc).reshape(na + 1, nc)[:na]
        if (np.count_nonzero(cnt, axis=1) > 1).any():
            main = np.where(cnt.max(axis=1) > 0, cnt.argmax(axis=1), -1)  # -1: no pixel
            keep = np.append(main, -1)                             # the "no blob" lane keeps none
            drop = (comp != keep[assign]) & (assign < na)
            # A stray pixel goes to the blob whose piece it is, when one blob alone keeps that
            # piece: the heel of a foot nearer its partner's centre than its own is the foot's.
            owner = np.full(nc, na, np.int64)
            for a, c in enumerate(main.tolist()):
                if c >= 0 and a not in fixed and int((main == c).sum()) == 1:
                    owner[c] = a
            assign[drop] = owner[comp[drop]]
            W = (assign == lanes).astype(np.float32)
    P[:, 3] = px * px
    P[:, 4] = px * py
    P[:, 5] = py * py
    acc = (W @ P).tolist()                                         # A×6 sums of the final assignment
    for a, j in enumerate(active):
        sx, sy, kf, sxx, sxy, syy = acc[a]
        k = int(round(kf))
        n_out[j] = k
        if j in held:
            # Hidden behind its partner: its pixels are its own (not the partner's), but it is
            # back only when it shows again most of its usual size.
            if k >= max(config.n_min, _VISIBLE * tracks[j].n_ref):
                mx, my = sx / k, sy / k
                xy[j] = (mx, my)
                mom[j] = (max(sxx / k - mx * mx, 0.0), sxy / k - mx * my, max(syy / k - my * my, 0.0))
                status[j] = Status.REINITIALISED
            continue
        if k >= config.n_min:
            mx, my = sx / k, sy / k
            # Central moments from raw sums: float32 products of coordinates below ~1000 px
            # summed over a few hundred pixels keep ~1e-3 px² here.
            xy[j] = (mx, my)
            mom[j] = (max(sxx / k - mx * mx, 0.0), sxy / k - mx * my, max(syy / k - my * my, 0.0))
            status[j] = Status.TRACKED
    return assign < na


def _recover(free: np.ndarray, taken: np.ndarray | None, labels: np.ndarray | None, rect: tuple[int, int, int, int],
             missing: list[int],
             kinds: tuple[str, ...], tracks: tuple[BlobTrack, ...], status: list[Status], config: TrackerConfig,
             midline_x: float, n_out: list[int], xy: list, mom: list, on_floor: bool = False) -> None:
    """Start-up / recovery heuristics on the class pixels no tracked blob took (`free`; `taken`:
    those it took, or None), both h×w masks of the rectangle. See the module docstring."""
    seen = [t.seen for t in tracks]
    n, cc, stats, cents, sizes = _free_pieces(free)
    cand = [k for k in range(1, n) if sizes[k] >= config.n_min]
    if not cand:
        return
    enclosed: set[int] = set()
    if labels is not None:
        # A candidate mostly enclosed by pixels of another class is more likely a skin-coloured
        # fold of dark trousers in the light than a head, hand or foot (those hang in the air
        # or lie against the shirt); but a hand can lie against the thigh. So: at start-up
        # (a blob never seen) such candidates come last; for recovery they are not used.
        other = cv2.compare(labels, OTHER, cv2.CMP_EQ)
        enclosed = {k for k in cand if _enclosed(cc, k, stats[k], other) >= _MAX_ENCLOSED}
        if any(seen[j] for j in missing):
            keep = [k for k in cand if k not in enclosed]
            if all(seen[j] for j in missing):
                cand = keep
        if not cand:
            return
    if taken is not None:
        cand = _apart_from(cand, cc, stats, taken)
        if not cand:
            return
    x0, y0, _, h = rect
    cand.sort(key=lambda k: (k in enclosed, -int(sizes[k])))
    chosen: dict[int, list[int]] = {}
    heads = [j for j in missing if kinds[j] == "head"]
    if heads:
        top = [k for k in cand if cents[k, 1] <= config.head_top * h]
        if not top and kinds == ("head",):
            # A head of its own colour needs no place to be told from the hands: its largest piece
            # anywhere (a leaning performer, or a rectangle stretched by a flicker above).
            top = cand
        if top:
            # The head's shaded side can cut it in pieces: every piece within its box is the head.
            box = _grow(stats[top[0]], 2)
            group = [k for k in cand if _overlap(box, stats[k])]
            chosen[heads[0]] = group
            cand = [k for k in cand if k not in group]
    sides = [j for j in missing if kinds[j] != "head"]
    if any(seen[j] for j in sides):
        cand = [k for k in cand if k not in enclosed]
    if sides and cand:
        pair = _by_last_position(sides, cand[:2], cents, (x0, y0), tracks) if len(sides) == 2 else None
        if pair is not None:
            for j, k in pair.items():
                chosen[j] = [k]
        elif len(sides) == 2 and len(cand) >= 2:
            th = math.radians(config.view_deg)
            c, s_ = math.cos(th), (math.sin(th) / _FLOOR_K if on_floor else 0.0)
            lateral = {k: c * cents[k, 0] - s_ * cents[k, 1] for k in cand[:2]}
            left_most, right_most = sorted(cand[:2], key=lambda k: -lateral[k])
            extent = 0.5 * sum(max(int(stats[k, 2]), int(stats[k, 3])) for k in cand[:2])
            if lateral[left_most] - lateral[right_most] >= _CLEAR * extent:
                for j in sides:
                    chosen[j] = [left_most if kinds[j] == "left" else right_most]
        elif len(sides) == 2:
            k = cand[0]
            near = _near_kind(config.view_deg) if _is_side(config.view_deg) else None
            if near is not None:
                side = near
            else:
                # The subject's left is the image's right from the front, its left from behind.
                lateral = math.cos(math.radians(config.view_deg)) * (cents[k, 0] + x0 - midline_x)
                side = "left" if lateral > 0 else "right"
            chosen[next(j for j in sides if kinds[j] == side)] = [k]
        else:
            chosen[sides[0]] = [cand[0]]
    for j, group in chosen.items():
        sel = cv2.compare(cc, group[0], cv2.CMP_EQ)
        for k in group[1:]:
            sel = cv2.bitwise_or(sel, cv2.compare(cc, k, cv2.CMP_EQ))
        pts = cv2.findNonZero(sel)
        if pts is None or len(pts) < config.n_min:
            continue
        pts = pts.reshape(-1, 2)
        mx, my, m2 = _stats(pts[:, 0].astype(np.float64) + x0, pts[:, 1].astype(np.float64) + y0)
        n_out[j] = len(pts)
        xy[j], mom[j] = (mx, my), m2
        status[j] = Status.REINITIALISED


def _free_pieces(free: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The connected pieces of the h×w `free` mask, those a pixel apart counted as one (a shaded
    band across a head): (count with the background, labels, stats, centroids, pixel counts)."""
    n, cc, stats, cents = cv2.connectedComponentsWithStats(cv2.dilate(free, _K3), connectivity=8)
    cc = cv2.bitwise_and(cc, cc, mask=free)
    sizes = np.bincount(cc.ravel(), minlength=n) if n > 1 else np.zeros(1, np.int64)
    return n, cc, stats, cents, sizes


def _apart_from(cand: list[int], cc: np.ndarray, stats: np.ndarray, taken: np.ndarray) -> list[int]:
    """The candidate pieces not touching the `taken` mask: a piece touching a tracked blob is a
    part of it the search range left out, not a new blob."""
    near = cv2.dilate(taken, np.ones((5, 5), np.uint8))
    return [k for k in cand if not _touches(cc, k, stats[k], near)]


def _unshare(mask: np.ndarray, taken_pts: np.ndarray, regions: np.ndarray, rect: tuple[int, int, int, int],
             pair: list[int], labels: np.ndarray | None, config: TrackerConfig, n_out: list[int], xy: list, mom: list,
             status: list[Status], contact: list[bool], stray: int | None = None) -> bool:
    """Two feet tracked on one foot: both blobs' centroids lie in one region of the class while
    a free region of it (no tracker took it, touching none of the taken pixels, not enclosed by
    another class) is larger than the smaller blob's share. Then the smaller blob had strayed
    onto its partner (a kicking foot set down beside the standing one, seen from behind: its
    tracker came down on the standing foot and kept a third of it for the rest of the take,
    while the foot itself stood free 15 px away) and is moved to that region (REINITIALISED);
    the other takes back the pixels it had lost to it. In place. taken_pts: N×2 (x, y) rectangle
    pixels the trackers took; regions: the rectangle's h×w region labels (`track_blobs`).
    stray: the blob that may move (a hand on the head); None: the smaller. Returns whether one
    moved."""
    x0, y0 = rect[0], rect[1]
    h, w = mask.shape

    def region_at(j: int) -> int:
        cx, cy = int(round(xy[j][0] - x0)), int(round(xy[j][1] - y0))
        return int(regions[cy, cx]) if 0 <= cx < w and 0 <= cy < h and mask[cy, cx] else 0

    shared = region_at(pair[0])
    if shared == 0 or shared != region_at(pair[1]):
        return False
    small, big = sorted(pair, key=lambda j: n_out[j]) if stray is None else (stray, pair[1 - pair.index(stray)])
    free = mask.copy()
    free[taken_pts[:, 1], taken_pts[:, 0]] = 0
    free[regions == shared] = 0
    n, cc, stats, _, sizes = _free_pieces(free)
    cand = [k for k in range(1, n) if sizes[k] >= config.n_min and sizes[k] > n_out[small]]
    if cand and labels is not None:
        other = cv2.compare(labels, OTHER, cv2.CMP_EQ)
        cand = [k for k in cand if _enclosed(cc, k, stats[k], other) < _MAX_ENCLOSED]
    if cand:
        taken_mask = np.zeros_like(mask)
        taken_mask[taken_pts[:, 1], taken_pts[:, 0]] = 255
        cand = _apart_from(cand, cc, stats, taken_mask)
    if not cand:
        return False
    k = max(cand, key=lambda c: int(sizes[c]))
    # The partner's share and the stray's, as one: n-weighted means and second moments.
    na, nb_ = n_out[big], n_out[small]
    tot = na + nb_
    (ax, ay), (bx, by) = xy[big], xy[small]
    mx, my = (na * ax + nb_ * bx) / tot, (na * ay + nb_ * by) / tot
    (a11, a12, a22), (b11, b12, b22) = mom[big], mom[small]
    dax, day, dbx, dby = ax - mx, ay - my, bx - mx, by - my
    mom[big] = ((na * (a11 + dax * dax) + nb_ * (b11 + dbx * dbx)) / tot,
                (na * (a12 + dax * day) + nb_ * (b12 + dbx * dby)) / tot,
                (na * (a22 + day * day) + nb_ * (b22 + dby * dby)) / tot)
    xy[big], n_out[big] = (mx, my), tot
    p = cv2.findNonZero(cv2.compare(cc, k, cv2.CMP_EQ)).reshape(-1, 2)
    cxs, cys, m2 = _stats(p[:, 0].astype(np.float64) + x0, p[:, 1].astype(np.float64) + y0)
    n_out[small], xy[small], mom[small] = len(p), (cxs, cys), m2
    status[small] = Status.REINITIALISED
    contact[small] = contact[big] = False
    return True


def _by_last_position(sides: list[int], cand: list[int], cents: np.ndarray, origin: tuple[int, int],
                      tracks: tuple[BlobTrack, ...]) -> dict[int, int] | None:
    """Both blobs of a pair lost, both lately seen: candidates go to the blob lost nearest to
    them, when that is clear (the other pairing at least twice as far); else None (heuristics)."""
    if not all(tracks[j].seen and tracks[j].lost <= _RECENT_FRAMES for j in sides):
        return None
    a, b = sides

    def d(j: int, k: int) -> float:
        return math.hypot(cents[k, 0] + origin[0] - tracks[j].x, cents[k, 1] + origin[1] - tracks[j].y)

    if len(cand) == 1:
        k = cand[0]
        da, db = d(a, k), d(b, k)
        if min(da, db) * 2.0 <= max(da, db):
            return {a if da < db else b: k}
        return None
    k1, k2 = cand
    straight, crossed = d(a, k1) + d(b, k2), d(a, k2) + d(b, k1)
    if min(straight, crossed) * 2.0 <= max(straight, crossed):
        return {a: k1, b: k2} if straight < crossed else {a: k2, b: k1}
    return None


def _grow(stat: np.ndarray, d: int) -> tuple[int, int, int, int]:
    x, y, w, h = (int(v) for v in stat[:4])
    return x - d, y - d, x + w + d, y + h + d


def _overlap(box: tuple[int, int, int, int], stat: np.ndarray) -> bool:
    x, y, w, h = (int(v) for v in stat[:4])
    return x < box[2] and x + w > box[0] and y < box[3] and y + h > box[1]


def _enclosed(cc: np.ndarray, k: int, stat: np.ndarray, other: np.ndarray) -> float:
    """The fraction of the 2-pixel ring around component k that is `other`."""
    x, y, w, h = (int(v) for v in stat[:4])
    H, W = cc.shape
    x0, y0, x1, y1 = max(0, x - 2), max(0, y - 2), min(W, x + w + 2), min(H, y + h + 2)
    comp = cv2.compare(cc[y0:y1, x0:x1], k, cv2.CMP_EQ)
    ring = cv2.subtract(cv2.dilate(comp, np.ones((5, 5), np.uint8)), comp)
    n = cv2.countNonZero(ring)
    return cv2.countNonZero(cv2.bitwise_and(ring, other[y0:y1, x0:x1])) / n if n else 0.0


def _touches(cc: np.ndarray, k: int, stat: np.ndarray, near: np.ndarray) -> bool:
    x, y, w, h = (int(v) for v in stat[:4])
    return bool(np.any((cc[y:y + h, x:x + w] == k) & (near[y:y + h, x:x + w] > 0)))


def shade_pixels(skin: np.ndarray, labels: np.ndarray, fg: np.ndarray, support_px: int) -> np.ndarray | None:
    """The shaded side of skin (h×w uint8 masks of the rectangle): unclaimed foreground pixels (no
    tracked class) within `support_px` + 1 of a solid patch of skin (a 3×3 opening of the skin
    mask); None when support_px is 0.

    The shaded side of a head is often too dark or too grey for eq. 3, yet part of the head;
    without it the head's centroid leans towards the light by a pixel or more. Only the head
    takes these pixels (`track_class`): near a hand they are as often the dark trousers beside
    it, and a hand is small enough that its own skin pixels measure it better.
    """
    if support_px <= 0:
        return None
    core = cv2.morphologyEx(skin, cv2.MORPH_OPEN, _K3)
    d = 2 * support_px + 3
    near = cv2.dilate(core, np.ones((d, d), np.uint8))
    return cv2.bitwise_and(near, cv2.bitwise_and(cv2.LUT(labels, _UNCLAIMED), fg))


def track_blobs(labels: np.ndarray, fg: np.ndarray, rect: tuple[int, int, int, int], state: TrackState,
                config: TrackerConfig, midline_x: float, groups: tuple[BlobGroup, ...] = _CLASS_BLOBS
                ) -> list[ClassResult]:
    """The k-means stage for the tracked classes (h×w labels and foreground of the rectangle):
    one result per group (the paper's: [skin result, sock result])."""
    out = []
    for group in groups:
        mask = class_mask(labels, group.label)
        shade = shade_pixels(mask, labels, fg, config.head_shade_px) if group.shade else None
        if group.fringes:
            bg = cv2.dilate(cv2.bitwise_not(fg), _K3)
            cloth = cv2.dilate(cv2.bitwise_or(class_mask(labels, SHIRT), class_mask(labels, OTHER)), _K3)
            thin = cv2.compare(cv2.boxFilter(mask // 255, cv2.CV_8U, (3, 3), normalize=False), 3, cv2.CMP_LE)
            edge = cv2.bitwise_and(cv2.bitwise_and(bg, cloth), thin)
            mask = cv2.bitwise_and(mask, cv2.bitwise_not(edge))
        # The class's own pieces, those a pixel apart counted as one (a shaded band across a head,
        # holes where a hand matches the background). Of its own pixels only: labelled with the
        # other tracked classes, two feet apart were one piece joined by the skin-coloured edges
        # of the trouser legs between them (the turn, camera 20°: each foot's centroid 5-11 px
        # off for 40 frames).
        _, regions = cv2.connectedComponents(cv2.dilate(mask, _K3), connectivity=8, ltype=cv2.CV_16U)
        out.append(track_class(mask, rect, tuple(state.blobs[j] for j in group.ids), group.kinds, config, midline_x,
                               labels, shade, regions, on_floor=group.on_floor))
    return out


# -- the whole frame -------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ColourStage:
    """What the colour stage hands the k-means stage: the rectangle's h×w tracker labels (None
    without a subject) and the torso's (Ns, x, y, moments) in processing px."""

    labels: np.ndarray | None
    torso: tuple[int, float, float, tuple[float, float, float]]


def colour_stage(image: np.ndarray, fg: np.ndarray, rect: tuple[int, int, int, int] | None,
                 perception: Perception, state: TrackState) -> ColourStage:
    """Stage 2: classify the rectangle's foreground and find the torso."""
    if rect is None:
        return ColourStage(None, (0, 0.0, 0.0, (0.0, 0.0, 0.0)))
    x, y, w, h = rect
    labels = classify_subject(image, fg, rect, perception)
    t = state.blobs[TORSO]
    hint = (t.x, t.y) if t.tracked else None
    return ColourStage(labels, torso_blob(image[y:y + h, x:x + w], class_mask(labels, SHIRT), rect, perception.config,
                                          hint))


def kmeans_stage(colour: ColourStage, fg: np.ndarray, rect: tuple[int, int, int, int] | None,
                 perception: Perception, state: TrackState) -> tuple[tuple[Blob, ...], TrackState]:
    """Stage 3: track head, hands and feet, and assemble the six blobs and the new state."""
    cfg = perception.config
    old = state.blobs
    n_out = [0] * 6
    xy = [(t.x, t.y) for t in old]
    mom = [t.moments for t in old]
    status = [Status.LOST] * 6
    contact = [False] * 6
    occluded = [False] * 6
    if rect is not None and colour.labels is not None:
        x, y, rw, rh = rect
        n, tx, ty, tm = colour.torso
        n_out[TORSO] = n
        if n >= cfg.n_min:
            xy[TORSO], mom[TORSO] = (tx, ty), tm
            status[TORSO] = Status.TRACKED if old[TORSO].tracked else Status.REINITIALISED
        midline = xy[TORSO][0] if status[TORSO] != Status.LOST else x + rw / 2.0
        results = track_blobs(colour.labels, fg[y:y + rh, x:x + rw], rect, state, cfg, midline, perception.groups)
        perm = list(old)
        for group, res in zip(perception.groups, results):
            ids = group.ids
            for a, j in enumerate(ids):
                n_out[j], xy[j], mom[j], status[j], contact[j] = (res.n[a], res.xy[a], res.moments[a],
                                                                  res.status[a], res.contact[a])
                if res.source is not None:
                    perm[j] = old[ids[res.source[a]]]      # the names were crossed: swapped back
                if res.occluded is not None and res.occluded[a]:
                    occluded[j] = True
        old = tuple(perm)
    return _outputs(perception, old, n_out, xy, mom, status, contact, state.frames, occluded)


def extract_blobs(image: np.ndarray, perception: Perception, state: TrackState | None
                  ) -> tuple[tuple[Blob, ...], TrackState]:
    """Six blobs (BLOB_NAMES order, calibrated px) of one H×W×3 BGR uint8 frame at the processing
    size, and the tracker's new state. `state` None starts from scratch (start-up heuristics).

    The three stages in a row: `find_subject`, `colour_stage`, `kmeans_stage`. A blob never
    seen yet is reported LOST at the image centre with R = 0.
    """
    if state is None:
        state = initial_state()
    w, h = perception.processing_size
    if image.shape[1] != w or image.shape[0] != h:
        raise ValueError(f"extract_blobs: the image is {image.shape[1]}×{image.shape[0]}, the perception was "
                         f"prepared for {w}×{h}; resize_to(image, {perception.processing_size}) first")
    fg, rect = find_subject(image, perception)
    colour = colour_stage(image, fg, rect, perception, state)
    return kmeans_stage(colour, fg, rect, perception, state)


def _limit_growth(shape: tuple[float, float, float], old: tuple[float, float, float]) -> tuple[float, float, float]:
    """The search-range shape may grow by at most _MAX_GROWTH in area per frame: a blob that
    absorbs clutter would otherwise widen its own search range, absorb more, and run away."""
    tr_new, tr_old = shape[0] + shape[2], old[0] + old[2] + 2.0 * _SHAPE_FLOOR_PX2
    if tr_new <= _MAX_GROWTH * tr_old:
        return shape
    k = _MAX_GROWTH * tr_old / tr_new
    return shape[0] * k, shape[1] * k, shape[2] * k


def _outputs(perception: Perception, old: tuple[BlobTrack, ...], n_out: list[int], xy: list, mom: list,
             status: list[Status], contact: list[bool], frames: int, occluded: list[bool] | None = None
             ) -> tuple[tuple[Blob, ...], TrackState]:
    cfg = perception.config
    gain = cfg.velocity_gain
    blobs = []
    tracks = []
    cw, ch = perception.calibrated_size
    for j in range(6):
        t = old[j]
        found = status[j] != Status.LOST
        if found:
            nx, ny = xy[j]
            if t.tracked and status[j] == Status.TRACKED:
                if contact[j]:
                    vx, vy, shape = t.vx, t.vy, t.shape        # a merged region: keep its own
                    # Its usual size follows slowly: a long contact (hands together in front
                    # of the chest) sees sizes change as the hands turn.
                    n_ref = t.n_ref + _REF_GAIN_CONTACT * (n_out[j] - t.n_ref)
                else:
                    vx = gain * (nx - t.x) + (1.0 - gain) * t.vx
                    vy = gain * (ny - t.y) + (1.0 - gain) * t.vy
                    shape = _limit_growth(mom[j], t.shape)
                    n_ref = t.n_ref + _REF_GAIN * (n_out[j] - t.n_ref) if t.n_ref > 0 else float(n_out[j])
            else:
                vx = vy = 0.0
                shape = mom[j]
                n_ref = float(n_out[j])
            tracks.append(BlobTrack(nx, ny, vx, vy, n_out[j], mom[j], shape, True, True, 0, n_ref))
            bx, by = perception.to_calibrated(nx, ny)
            sxx, sxy, syy = perception.moments_to_calibrated(*mom[j])
        else:
            hid = bool(occluded and occluded[j]) or (t.occluded and not t.tracked)
            # A hidden blob keeps its motion (it is looked for where it went); a lost one stops.
            vx, vy = (t.vx, t.vy) if hid else (0.0, 0.0)
            tracks.append(BlobTrack(t.x, t.y, vx, vy, t.n, t.moments, t.shape, False, t.seen,
                                    t.lost + 1 if t.seen else 0, t.n_ref, hid))
            if t.seen:
                bx, by = perception.to_calibrated(t.x, t.y)
                sxx, sxy, syy = perception.moments_to_calibrated(*t.moments)
            else:
                bx, by = (cw - 1) / 2.0, (ch - 1) / 2.0
                sxx = sxy = syy = 0.0
        ns = int(n_out[j])
        reliability = ns if found and ns >= cfg.n_min else 0
        blobs.append(Blob(j, status[j], float(bx), float(by), ns, reliability, float(sxx), float(sxy), float(syy)))
    return tuple(blobs), TrackState(tuple(tracks), frames + 1)

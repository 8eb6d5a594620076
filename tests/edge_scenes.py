# SPDX-License-Identifier: MIT
"""Simulator scenes for the 2DPM tests (edge.background, edge.colour, edge.blobs), made once per
test session (functools caches: the test process's own memo, not library state).

Everything comes from `hal.sim` with exact ground truth:

* background: 20 frames of the empty room (``performer=off``), camera by camera;
* colour model: learnt, camera by camera, from the simulator's label images of frames 300–360
  (every 10th) of both motions: a different time range from the tracked frames 0–308;
* tracked runs: 300 consecutive frames per camera and motion, starting where the paper's
  start-up assumption holds (the subject upright, hands and feet beside the body): frame 0 of
  ``exercise``; frame 8 of ``walk`` (the gait's mid-swing: arms hanging, feet side by side);
* tracker settings: the defaults, with each camera's ``view_deg`` (where it stands as the subject
  sees it) taken from the rig by `hal.calibration.view_deg`, as an operator sets it in the
  camera's edge config (the subject faces +y, the simulator's convention).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from edge.background import BackgroundModel, build_background
from edge.blobs import Perception, TrackerConfig, extract_blobs, resize_to
from edge.colour import ColourModel, label_samples, learn
from hal.calibration import view_deg
from hal.camera.simulated import SimCamera
from hal.url import build
from hal.wire import BLOB_NAMES

CAMERAS = (0, 1, 2, 3)
MOTIONS = ("exercise", "walk")
START = {"exercise": 0, "walk": 8}
FRAMES = 300
TRAIN_SEQS = range(300, 361, 10)
PROCESSING = (320, 240)


def camera(index: int, motion: str = "exercise", **extra) -> SimCamera:
    return SimCamera.from_url(build("sim", camera=index, motion=motion, rate="max", t0_ns=0, **extra))


@functools.lru_cache(maxsize=None)
def background(index: int) -> BackgroundModel:
    cam = camera(index, performer="off")
    try:
        return build_background([cam.read().image for _ in range(20)], camera=cam.url)
    finally:
        cam.close()


@functools.lru_cache(maxsize=None)
def training_samples(index: int) -> dict[str, list[np.ndarray]]:
    samples: dict[str, list[np.ndarray]] = {}
    for motion in MOTIONS:
        cam = camera(index, motion)
        for seq in TRAIN_SEQS:
            frame = cam.render(seq)
            for name, px in label_samples(frame.image, frame.meta["truth"].labels).items():
                samples.setdefault(name, []).append(px)
        cam.close()
    return samples


@functools.lru_cache(maxsize=None)
def colours(index: int) -> ColourModel:
    return learn(training_samples(index))


@functools.lru_cache(maxsize=None)
def tracker_config(index: int) -> TrackerConfig:
    """The camera's 2DPM settings: the defaults and its view_deg from the rig."""
    cam = camera(index, performer="off")
    try:
        return TrackerConfig(view_deg=round(view_deg(cam.rig[index]), 3))
    finally:
        cam.close()


@functools.lru_cache(maxsize=None)
def perception(index: int) -> Perception:
    return Perception.prepare(background(index), colours(index), tracker_config(index), PROCESSING, (640, 480))


@dataclass(frozen=True)
class Run:
    """One tracked run: per frame (T) the six blobs' estimates and the ground truth.

    xy: T×6×2 calibrated px; reliability, n_px, status: T×6; truth_xy: T×6×2 (NaN: not visible);
    visible, own: T×6 truth pixel counts (640×480).
    """

    camera: int
    motion: str
    xy: np.ndarray
    reliability: np.ndarray
    n_px: np.ndarray
    status: np.ndarray
    truth_xy: np.ndarray
    visible: np.ndarray
    own: np.ndarray


@functools.lru_cache(maxsize=None)
def run(index: int, motion: str) -> Run:
    per = perception(index)
    cam = camera(index, motion)
    state = None
    rows = []
    start = START.get(motion, 0)
    for seq in range(start, start + FRAMES):
        frame = cam.render(seq)
        blobs, state = extract_blobs(resize_to(frame.image, PROCESSING), per, state)
        t = frame.meta["truth"]
        rows.append(([(b.x_px, b.y_px) for b in blobs], [b.reliability for b in blobs], [b.n_px for b in blobs],
                     [int(b.status) for b in blobs], t.centroid_px.copy(), t.visible_px.copy(), t.own_px.copy()))
    cam.close()
    cols = list(zip(*rows))
    return Run(index, motion, np.array(cols[0], float), np.array(cols[1]), np.array(cols[2]), np.array(cols[3]),
               np.array(cols[4], float), np.array(cols[5]), np.array(cols[6]))


@dataclass(frozen=True)
class Figures:
    """Accuracy figures over a set of runs, per blob (BLOB_NAMES order).

    median_px: median centroid error (calibrated px) over frames with R > 0 and a visible truth.
    identity: share of fully visible frames where the blob is nearer its own truth than any
    other blob's (with R > 0). r0: share of frames with fewer than n_min·4 visible truth pixels
    where R = 0. counts: (error frames, fully visible frames, hidden frames) per blob.
    reported_identity: share of the frames where the blob reports a position (R > 0) while at
    least half of it (and n_min·4 pixels) is visible, in which that position is nearer its own
    truth than any other blob's: how often it carries another blob's name. The feet are never
    fully visible (the trousers cover the sock's top), so `identity` says nothing about them;
    this does.
    """

    median_px: tuple[float, ...]
    p90_px: tuple[float, ...]
    identity: tuple[float, ...]
    r0: tuple[float, ...]
    counts: tuple[tuple[int, int, int], ...]
    reported_identity: tuple[float, ...] = ()

    def table(self, title: str) -> str:
        lines = [title, f"  {'blob':11s} {'median px':>9s} {'p90 px':>8s} {'identity %':>10s} {'R=0 %':>7s} "
                        f"{'named %':>8s}  (frames: R>0, fully visible, < Nmin visible)"]
        for j, name in enumerate(BLOB_NAMES):
            n_err, n_fv, n_hid = self.counts[j]
            lines.append(f"  {name:11s} {self.median_px[j]:9.2f} {self.p90_px[j]:8.2f} {_pct(self.identity[j]):>10s} "
                         f"{_pct(self.r0[j]):>7s} {_pct(self.reported_identity[j]):>8s}  ({n_err}, {n_fv}, {n_hid})")
        return "\n".join(lines)


def _pct(v: float) -> str:
    return "-" if np.isnan(v) else f"{100 * v:.1f}"


def figures(runs: list[Run], n_min_calibrated: int) -> Figures:
    med, p90, ident, r0, counts, named = [], [], [], [], [], []
    for j in range(len(BLOB_NAMES)):
        errs, id_ok, id_n, r0_ok, r0_n, nm_ok, nm_n = [], 0, 0, 0, 0, 0, 0
        for r in runs:
            d = np.hypot(*(r.xy[:, None, j, :] - r.truth_xy).transpose(2, 0, 1))     # T×6: blob j to each truth
            seen = np.isfinite(r.truth_xy[:, j, 0])
            ok = (r.reliability[:, j] > 0) & seen
            errs.extend(d[ok, j])
            fv = (r.own[:, j] > 0) & (r.visible[:, j] == r.own[:, j])
            others = np.where(np.isfinite(d), d, np.inf)
            others[:, j] = np.inf
            nearest_own = d[:, j] < others.min(axis=1)
            id_n += int(fv.sum())
            id_ok += int((fv & nearest_own & (r.reliability[:, j] > 0)).sum())
            hidden = r.visible[:, j] < n_min_calibrated
            r0_n += int(hidden.sum())
            r0_ok += int((hidden & (r.reliability[:, j] == 0)).sum())
            shown = ((r.reliability[:, j] > 0) & (2 * r.visible[:, j] >= r.own[:, j])
                     & (r.visible[:, j] >= n_min_calibrated))
            nm_n += int(shown.sum())
            nm_ok += int((shown & nearest_own).sum())
        e = np.array(errs)
        med.append(float(np.median(e)) if len(e) else float("nan"))
        p90.append(float(np.percentile(e, 90)) if len(e) else float("nan"))
        ident.append(id_ok / id_n if id_n else float("nan"))
        r0.append(r0_ok / r0_n if r0_n else float("nan"))
        counts.append((len(e), id_n, r0_n))
        named.append(nm_ok / nm_n if nm_n else float("nan"))
    return Figures(tuple(med), tuple(p90), tuple(ident), tuple(r0), tuple(counts), tuple(named))

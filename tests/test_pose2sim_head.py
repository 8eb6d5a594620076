# SPDX-License-Identifier: MIT
"""The edge and the host's fusion on real video: the Pose2Sim demo's balancing trial (`../shared/data/pose2sim-demo`,
four portrait 1088×1920 cameras, a performer in a cyan swim cap in every frame), set up with the
tools a user has: the background from the occupied scene (`build_background_occupied`), colour
classes from rectangles drawn on one frame with the cap as the head's own class, the processing
size from the camera's aspect. The head blob is scored against the cap's centroid as a plain HSV
threshold on its cyan finds it (the largest such component in the frame); the fused 3-D head
against Pose2Sim's own `.trc` Head marker, whose frame is the calibration's with its axes
permuted to y up: (X, Y, Z)_trc = (y, z, x) (found by triangulating OpenPose's Head keypoints,
which Pose2Sim triangulated, with our fusion: 8.6 mm median between the two)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from edge.background import build_background_occupied
from edge.blobs import Perception, TrackerConfig, extract_blobs, resize_to
from edge.colour import learn, region_pixels
from edge.config import processing_size_for
from hal.calibration import Rig
from helpers import need_shared
from host.fusion import FusionConfig, Observations, RigCache, fuse_lsq, rays

TRIAL = "pose2sim-demo/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial"
VIDEOS = f"{TRIAL}/videos"
CAMERAS = ("01", "02", "03", "04")
# Rectangles a user draws on frame 0 (x, y, w, h px): inside the cap, per camera (its light
# differs between cameras), and the other classes once, on cam01: a hand, a bare foot (the
# feet's class), the bare chest (the torso's) and the black shorts.
CAP = {"01": (465, 351, 41, 43), "02": (519, 414, 34, 33), "03": (585, 440, 54, 44), "04": (231, 506, 54, 52)}
CAM01 = {"skin": (250, 750, 35, 35), "sock": (310, 1005, 30, 40), "shirt": (400, 520, 80, 80),
         "trousers": (350, 720, 120, 120)}
# Measured: share of the 100 frames with the head blob within 15 px of the cap's centroid, and
# the median distance (px); the largest is 5.6, 13.7, 3.9 and 4.3 px. The cap rectangles of
# cam01, cam03 and cam04 span little brightness (cam03's 70-76 DN), so the cap's class is the
# straight curve (`edge.colour`): with the paper's curve fitted to them, cam03's head (seen from
# behind, leaning away, the cap catching the light) drifted up to 36 px for 40 frames (61 %,
# median 7.6 px) and cam04's 11-17 px (94 %, 3.8 px).
MEASURED = {"01": (1.00, 1.3), "02": (1.00, 5.8), "03": (1.00, 2.5), "04": (1.00, 1.9)}


def _frames(camera: str) -> list[np.ndarray]:
    video = cv2.VideoCapture(str(need_shared(f"{VIDEOS}/cam{camera}.mp4")))
    out = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        out.append(frame)
    video.release()
    return out


def _cap_centroid(frame: np.ndarray) -> np.ndarray | None:
    mask = cv2.inRange(cv2.cvtColor(frame, cv2.COLOR_BGR2HSV), (80, 100, 60), (100, 255, 255))
    n, _, stats, centroids = cv2.connectedComponentsWithStats(mask)
    return centroids[1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))] if n > 1 else None


@pytest.fixture(scope="module")
def heads() -> dict[str, np.ndarray]:
    """Per camera, the head blob of every frame: N×3 (x px, y px, R) in the video's pixels."""
    first = _frames("01")[0]
    out = {}
    for camera in CAMERAS:
        frames = _frames(camera)
        assert len(frames) == 100
        model = learn({"cap": [region_pixels(frames[0], *CAP[camera])],
                       **{k: [region_pixels(first, *r)] for k, r in CAM01.items()}}, blobs={"cap": ("head",)})
        size = (frames[0].shape[1], frames[0].shape[0])
        background = build_background_occupied(frames[::3]).model
        assert background.unseen is not None and 0.02 < background.unseen.mean() < 0.08   # 3.9-6.4 %
        proc, warning = processing_size_for(size)
        assert warning is None and proc[1] > proc[0]                                      # portrait kept
        perception = Perception.prepare(background, model, TrackerConfig(), proc, size)
        state, rows = None, []
        for frame in frames:
            blobs, state = extract_blobs(resize_to(frame, proc), perception, state)
            rows.append((blobs[0].x_px, blobs[0].y_px, blobs[0].reliability, *_or_nan(_cap_centroid(frame))))
        out[camera] = np.array(rows)
    return out


def _or_nan(p):
    return (np.nan, np.nan) if p is None else (float(p[0]), float(p[1]))


@pytest.mark.parametrize("camera", CAMERAS)
def test_the_cap_makes_the_head_blob_on_the_pose2sim_videos(camera, heads):
    h = heads[camera]
    dist = np.where(h[:, 2] > 0, np.hypot(h[:, 0] - h[:, 3], h[:, 1] - h[:, 4]), np.inf)
    dist = np.where(np.isnan(dist), np.inf, dist)
    share, median = MEASURED[camera]
    assert (dist <= 15).mean() >= share - 0.03
    assert np.median(dist) <= median + 1.0


def _trc_head() -> np.ndarray:
    path = need_shared(f"{TRIAL}/pose-3d/S00_P00_T01_BalancingTrial_0-100.trc")
    names = [n for n in path.read_text().splitlines()[3].split("\t")[2:] if n]
    j = names.index("Head")
    return np.loadtxt(path, skiprows=5)[:, 2 + 3 * j:5 + 3 * j]                  # 100×3 m, y up


def _fuse_heads(rig: Rig, px_rel: list[np.ndarray], vl_3d_m: float = 0.1, follow: bool = True) -> np.ndarray:
    """100×3 fused head points (calibration frame, NaN where not fused) from per-camera N×3
    (x, y, R) in the rig's pixels, through the host's fusion. follow: each frame's rays weighed
    by their depth from the previous point, as live (else each frame alone, every depth 1 m)."""
    cache, prev, out = RigCache.of(rig), np.full((6, 3), np.nan), []
    for k in range(len(px_rel[0])):
        px, rel = np.zeros((len(rig), 6, 2)), np.zeros((len(rig), 6))
        for i, a in enumerate(px_rel):
            px[i, 0], rel[i, 0] = a[k, :2], a[k, 2]
        f = fuse_lsq(rays(cache, Observations(px, rel)), prev, FusionConfig(method="lsq", vl_3d_m=vl_3d_m))
        out.append(f.points_m[0] if f.valid[0] else np.full(3, np.nan))
        prev = f.points_m if follow else prev
    return np.array(out)


def _trc_frame(p: np.ndarray) -> np.ndarray:
    return np.column_stack([p[:, 1], p[:, 2], p[:, 0]])


def test_our_fusion_of_openpose_head_keypoints_gives_pose2sims_trc_head():
    """The same 2-D input Pose2Sim triangulated (OpenPose BODY_25B keypoint 18, Head, of the
    performer in each camera's JSON), fused by `host.fusion` with the Qualisys calibration:
    8.6 mm median from the `.trc`'s Head (measured)."""
    rig = Rig.load(need_shared("pose2sim-demo/S00_Calibration/Calib_qualisys.toml"))
    per_camera = []
    for c in CAMERAS:
        folder = need_shared(f"{TRIAL}/pose/cam{c}_json/cam{c}.0000.json").parent
        rows = []
        for f in sorted(folder.glob("*.json")):
            people = json.loads(f.read_text())["people"]
            # The performer, not the person behind: the one whose head keypoint is nearest where
            # the cap is in the first frame (the performer balances on the spot).
            x, y, w, h = CAP[c]
            best = min(people, key=lambda p: np.hypot(p["pose_keypoints_2d"][54] - (x + w / 2),
                                                      p["pose_keypoints_2d"][55] - (y + h / 2)))
            k = best["pose_keypoints_2d"]
            rows.append((k[54], k[55], 100.0 * k[56]))
        per_camera.append(np.array(rows))
    # Each frame alone, as Pose2Sim triangulates: 8.6 mm; following the previous point, 16.8 mm.
    fused = _fuse_heads(rig, per_camera, vl_3d_m=0.3, follow=False)
    d = np.linalg.norm(_trc_frame(fused) - _trc_head(), axis=1)
    assert np.isfinite(d).all() and np.median(d) < 0.012


def test_the_fused_cap_lies_a_few_cm_from_the_trc_head(heads):
    """The cap's head blobs of the four cameras, fused: 104 mm median from the `.trc` Head marker
    (measured), most of it a constant offset of (−39, −55, −70) mm (trc frame, y up: the cap's
    centroid sits 55 mm below the top of the head that marker is, and the cameras see mostly its
    near side); 37 mm median once that offset is taken out. The rays meet within 20-29 mm (10th-
    90th percentile). The cyan threshold's own centroids, fused alike, lie 100 mm from the marker,
    offset (−38, −45, −64) mm, 34 mm without it, rays within 18-26 mm."""
    rig = Rig.load(need_shared("pose2sim-demo/S00_Calibration/Calib_qualisys.toml"))
    per_camera = []
    for i, c in enumerate(CAMERAS):
        h = heads[c].copy()
        w_video = 1080 if c == "01" else 1088            # cam01's video is 1080 wide, its calibration 1088
        sx = rig[i].size[0] / w_video
        h[:, 0] = (h[:, 0] + 0.5) * sx - 0.5             # pixel centres as cv2.resize maps them
        per_camera.append(h[:, :3])
    fused = _trc_frame(_fuse_heads(rig, per_camera))
    off = fused - _trc_head()
    assert np.isfinite(off).all()
    assert np.median(np.linalg.norm(off, axis=1)) < 0.11
    mean = off.mean(axis=0)
    assert -0.06 < mean[1] < -0.035                        # below the head's top, by about the cap's half-height
    assert np.median(np.linalg.norm(off - mean, axis=1)) < 0.05


def test_the_fused_cap_blob_lies_on_the_fused_cyan_centroid_and_that_is_not_the_trc_head(heads):
    """What the 3-D head target can be held to. The cyan threshold's own centroids (the 2-D
    reference above), fused alike, are themselves 103 mm median from the `.trc` Head marker
    (offset about (−38, −45, −64) mm: the marker is the top of the head, the cap's visible
    centroid is not): no head made from the cap's centroid can be within 50 mm of that marker.
    Our fused head blob lies 15.5 mm median (90th percentile 19.7 mm) from the fused cyan
    centroid (measured)."""
    rig = Rig.load(need_shared("pose2sim-demo/S00_Calibration/Calib_qualisys.toml"))
    blobs, cyan = [], []
    for c in CAMERAS:
        h = heads[c]
        blobs.append(h[:, :3])
        ok = np.isfinite(h[:, 3])
        cyan.append(np.column_stack([np.where(ok, h[:, 3], 0), np.where(ok, h[:, 4], 0), np.where(ok, 1000.0, 0)]))
    ours, reference = _trc_frame(_fuse_heads(rig, blobs)), _trc_frame(_fuse_heads(rig, cyan))
    to_marker = np.linalg.norm(reference - _trc_head(), axis=1)
    assert np.median(to_marker[np.isfinite(to_marker)]) > 0.09
    apart = np.linalg.norm(ours - reference, axis=1)
    assert np.isfinite(apart).mean() > 0.95
    assert np.nanmedian(apart) < 0.025

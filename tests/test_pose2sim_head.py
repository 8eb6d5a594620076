# SPDX-License-Identifier: MIT
"""The edge on real video: the Pose2Sim demo's balancing trial (`../shared/data/pose2sim-demo`,
four portrait 1088×1920 cameras, a performer in a cyan swim cap in every frame), set up with the
tools a user has: the background from the occupied scene (`build_background_occupied`), colour
classes from rectangles drawn on one frame with the cap as the head's own class, the processing
size from the camera's aspect. The head blob is scored against the cap's centroid as a plain HSV
threshold on its cyan finds it (the largest such component in the frame)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.background import build_background_occupied
from edge.blobs import Perception, TrackerConfig, extract_blobs, resize_to
from edge.colour import learn, region_pixels
from edge.config import processing_size_for
from helpers import need_shared

VIDEOS = "pose2sim-demo/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial/videos"
# Rectangles a user draws on frame 0 (x, y, w, h px): inside the cap, per camera (its light
# differs between cameras), and the other classes once, on cam01: a hand, a bare foot (the
# feet's class), the bare chest (the torso's) and the black shorts.
CAP = {"01": (465, 351, 41, 43), "02": (519, 414, 34, 33), "03": (585, 440, 54, 44), "04": (231, 506, 54, 52)}
CAM01 = {"skin": (250, 750, 35, 35), "sock": (310, 1005, 30, 40), "shirt": (400, 520, 80, 80),
         "trousers": (350, 720, 120, 120)}
# Measured: share of the 100 frames with the head blob within 15 px of the cap's centroid, and
# the median distance (px). cam03 sees the performer from behind and leaning away: its head
# blob drifts up to 36 px from the cyan's centroid for 40 frames; cam04's leans are 11-17 px.
MEASURED = {"01": (1.00, 2.5), "02": (1.00, 5.8), "03": (0.61, 7.6), "04": (0.94, 3.8)}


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


@pytest.mark.parametrize("camera", ["01", "02", "03", "04"])
def test_the_cap_makes_the_head_blob_on_the_pose2sim_videos(camera):
    first = _frames("01")[0]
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
    state, dist = None, []
    for frame in frames:
        blobs, state = extract_blobs(resize_to(frame, proc), perception, state)
        ref, head = _cap_centroid(frame), blobs[0]
        dist.append(np.hypot(head.x_px - ref[0], head.y_px - ref[1]) if ref is not None and head.reliability > 0
                    else np.inf)
    dist = np.array(dist)
    share, median = MEASURED[camera]
    assert (dist <= 15).mean() >= share - 0.03
    assert np.median(dist) <= median + 1.0

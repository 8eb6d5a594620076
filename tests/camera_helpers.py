# SPDX-License-Identifier: MIT
"""Sources for the camera, take and record tests: image folders, takes, a sim-like camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hal.calibration import arc_rig
from hal.camera import CameraBase, Frame
from hal.clock import FakeClock
from hal.sim.truth import BLOB_NAMES, JOINT_NAMES, Truth



def write_png_folder(path: Path, n: int = 5, size: tuple[int, int] = (64, 48), seed: int = 0) -> list[np.ndarray]:
    """`n` random BGR images as f0.png ... in `path`; returns them in order."""
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8) for _ in range(n)]
    for i, image in enumerate(images):
        assert cv2.imwrite(str(path / f"f{i}.png"), image)
    return images


def make_truth(i: int, size: tuple[int, int], camera: int = 1, labels: bool = True) -> Truth:
    rng = np.random.default_rng(100 + i)
    w, h = size
    centroid = rng.uniform(0, min(w, h), (len(BLOB_NAMES), 2))
    centroid[2] = np.nan  # one blob hidden: NaN must survive the round trip
    return Truth(t_s=i / 30.0, camera=camera, blob_centres_m=rng.normal(size=(len(BLOB_NAMES), 3)),
                 joints_m=rng.normal(size=(len(JOINT_NAMES), 3)), visible_px=rng.integers(0, 500, len(BLOB_NAMES)),
                 own_px=rng.integers(500, 900, len(BLOB_NAMES)), centroid_px=centroid,
                 labels=rng.integers(0, 16, (h, w), dtype=np.uint8) if labels else None)


class FakeSimCamera(CameraBase):
    """Looks like the sim backend to the recorder: ``rig``, ``camera_index``, meta["truth"].

    Frames are random images; seq skips 3 (a lost frame) so that gaps are tested too.
    """

    def __init__(self, size: tuple[int, int] = (64, 48), fps: float = 30.0, labels: bool = True,
                 clock: FakeClock | None = None) -> None:
        self.url = "sim://?camera=1&rate=max"
        self.size = size
        self.fps = fps
        self.rig = arc_rig(3, size=size)
        self.camera_index = 1
        self.labels = labels
        self.clock = clock or FakeClock(5_000_000_000)
        self.index = 0
        self.sent: list[Frame] = []

    def read(self) -> Frame:
        i = self.index
        self.index += 1
        seq = i if i < 3 else i + 1
        rng = np.random.default_rng(i)
        image = rng.integers(0, 256, (self.size[1], self.size[0], 3), dtype=np.uint8)
        self.clock.advance(round(1e9 / self.fps))
        frame = Frame(image=image, seq=seq, t_capture_ns=self.clock.now_ns() + 123,
                      meta={"truth": make_truth(i, self.size, labels=self.labels)})
        self.sent.append(frame)
        return frame


def truth_equal(a: Truth, b: Truth) -> bool:
    same = (a.t_s == b.t_s and a.camera == b.camera
            and all(np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True)
                    for k in ("blob_centres_m", "joints_m", "visible_px", "own_px", "centroid_px")))
    if a.labels is None or b.labels is None:
        return same and a.labels is None and b.labels is None
    return same and np.array_equal(a.labels, b.labels)

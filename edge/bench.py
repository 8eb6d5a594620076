# SPDX-License-Identifier: MIT
"""How fast 2DPM runs: ``python -m edge.bench [--frames N] [--json]`` (``blobcap-edge bench``).

`run()` renders a simulator scene first (camera 1 of the default rig, the ``exercise`` motion,
640×480; rendering is not timed), learns a colour model from the simulator's label images of
other frames and a background model from the empty room, then times every stage of every frame
with `time.perf_counter_ns` on this thread (OpenCV limited to one thread, so the figure is one
core's) and reports medians over the frames:

* ``resize``: the ICM's resize of the 640×480 capture to the processing size (0 when the
  processing size is the capture size: no resize);
* ``background``: background subtraction and the subject's rectangle (`find_subject`);
* ``colour``: the lookup-table classification of the rectangle and the torso (`classify_subject`,
  `torso_blob`: the paper's "colour classification and torso centroid at low resolution");
* ``kmeans``: the skin and sock tracking and the six blobs with the new state;
* ``2dpm``: the whole `extract_blobs` call, timed on its own pass (so it is not the sum of the
  stage medians, and does not include the resize). ``2dpm_fps`` is 1000 / that median.

Result::

    {"320x240": {"2dpm_fps": float, "stages_ms": {"resize": ms, "background": ms, "colour": ms,
                                                  "kmeans": ms, "2dpm": ms}},
     "640x480": {...}}
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence

import cv2
import numpy as np

from edge.background import BackgroundModel, build_background
from edge.blobs import (Perception, TrackerConfig, colour_stage, extract_blobs, find_subject, initial_state,
                        kmeans_stage, resize_to)
from edge.colour import ColourModel, label_samples, learn

__all__ = ["run", "format_table", "main"]

STAGES = ("resize", "background", "colour", "kmeans", "2dpm")
CAMERA = 1
MOTION = "exercise"


def _scene(frames: int) -> tuple[list[np.ndarray], BackgroundModel, ColourModel]:
    """(frames 640×480 BGR, background model, colour model) of the benchmark scene."""
    from hal.camera.simulated import SimCamera
    from hal.url import build

    cam = SimCamera.from_url(build("sim", camera=CAMERA, motion=MOTION, rate="max", t0_ns=0))
    images = [cam.read().image for _ in range(frames)]
    samples: dict[str, list[np.ndarray]] = {}
    # Colours from frames of another time range than the timed ones.
    for seq in range(frames + 30, frames + 90, 15):
        frame = cam.render(seq)
        for name, px in label_samples(frame.image, frame.meta["truth"].labels).items():
            samples.setdefault(name, []).append(px)
    cam.close()
    empty = SimCamera.from_url(build("sim", camera=CAMERA, performer="off", rate="max", t0_ns=0))
    background = build_background([empty.read().image for _ in range(20)], camera=empty.url)
    empty.close()
    return images, background, learn(samples)


def _ms(ns: list[int]) -> float:
    return statistics.median(ns) / 1e6 if ns else 0.0


def _time_size(images: list[np.ndarray], background: BackgroundModel, colours: ColourModel,
               size: tuple[int, int]) -> dict:
    perception = Perception.prepare(background, colours, TrackerConfig(), size, images[0].shape[1::-1])
    small = [resize_to(im, size) for im in images]
    t: dict[str, list[int]] = {k: [] for k in STAGES}
    clock = time.perf_counter_ns
    # Pass 1: the whole call, as the agent makes it (a warm-up frame first).
    state = None
    extract_blobs(small[0], perception, None)
    for image in small:
        t0 = clock()
        _, state = extract_blobs(image, perception, state)
        t["2dpm"].append(clock() - t0)
    # Pass 2: stage by stage, on the same frames, from the capture size.
    state = initial_state()
    same = images[0].shape[1] == size[0] and images[0].shape[0] == size[1]
    for full in images:
        t0 = clock()
        image = resize_to(full, size)
        t1 = clock()
        fg, rect = find_subject(image, perception)
        t2 = clock()
        colour = colour_stage(image, fg, rect, perception, state)
        t3 = clock()
        _, state = kmeans_stage(colour, fg, rect, perception, state)
        t4 = clock()
        t["resize"].append(0 if same else t1 - t0)
        t["background"].append(t2 - t1)
        t["colour"].append(t3 - t2)
        t["kmeans"].append(t4 - t3)
    stages = {k: _ms(v) for k, v in t.items()}
    return {"2dpm_fps": 1000.0 / stages["2dpm"] if stages["2dpm"] > 0 else float("inf"), "stages_ms": stages}


def run(frames: int = 300, sizes: Sequence[tuple[int, int]] = ((320, 240), (640, 480))) -> dict:
    """Median per-frame times of 2DPM at each processing size (module docstring for the keys)."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, not {frames}")
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)          # one core: the figure a camera PC's share of the machine gives
    try:
        images, background, colours = _scene(frames)
        return {f"{w}x{h}": _time_size(images, background, colours, (int(w), int(h))) for w, h in sizes}
    finally:
        cv2.setNumThreads(threads)


def format_table(result: dict) -> str:
    """The result as a small table for humans."""
    sizes = list(result)
    head = f"{'2DPM stage (median ms)':24s}" + "".join(f"{s:>12s}" for s in sizes)
    lines = [head, "-" * len(head)]
    for stage in STAGES:
        lines.append(f"{stage:24s}" + "".join(f"{result[s]['stages_ms'][stage]:12.3f}" for s in sizes))
    lines.append(f"{'2DPM frames/s':24s}" + "".join(f"{result[s]['2dpm_fps']:12.0f}" for s in sizes))
    lines.append(f"(sim camera {CAMERA}, motion {MOTION}, one OpenCV thread; '2dpm' excludes the resize)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m edge.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames timed per processing size")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    result = run(args.frames)
    print(json.dumps(result, indent=2) if args.json else format_table(result))


if __name__ == "__main__":
    main()

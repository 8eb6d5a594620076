# SPDX-License-Identifier: MIT
"""How fast the simulator renders: ``python -m hal.sim.bench [--cameras 4] [--motion exercise]``.

Times `SimCamera.read()` with ``rate=max`` (pose, solids, ray casting, shading, blur, noise and
ground truth: everything a frame costs) for every camera of the rig, each camera with its own
world as in one edge process per camera, and prints the median and 90th percentile in ms per
frame, plus the share spent on the performer's pose and solids.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from hal.camera.simulated import SimCamera
from hal.url import build


def bench(cameras: int = 4, motion: str = "exercise", frames: int = 150, warmup: int = 5,
          extra: dict | None = None) -> dict:
    """Per-frame read() times (ms) of each camera: {'all': [...], 'per_camera': [[...], ...], 'pose': [...]}."""
    all_ms: list[float] = []
    per_camera: list[list[float]] = []
    pose_ms: list[float] = []
    for cam in range(cameras):
        url = build("sim", camera=cam, cameras=cameras, motion=motion, rate="max", t0_ns=0, **(extra or {}))
        sim = SimCamera.from_url(url)
        for _ in range(warmup):
            sim.read()
        times = []
        for _ in range(frames):
            t0 = time.perf_counter()
            sim.read()
            times.append((time.perf_counter() - t0) * 1e3)
        # The pose alone, at the same instants (on a fresh motion: no cache).
        for seq in range(warmup, warmup + frames, 5):
            t0 = time.perf_counter()
            sim.world.motion.pose_and_solids(seq / sim.fps)
            pose_ms.append((time.perf_counter() - t0) * 1e3)
        per_camera.append(times)
        all_ms += times
        sim.close()
    return {"all": all_ms, "per_camera": per_camera, "pose": pose_ms}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m hal.sim.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--motion", default="exercise")
    ap.add_argument("--frames", type=int, default=150, help="frames timed per camera")
    ap.add_argument("--noise", type=float, default=None, help="sensor noise sigma (DN)")
    ap.add_argument("--flicker", type=float, default=None)
    args = ap.parse_args(argv)
    extra = {"noise": args.noise, "flicker": args.flicker}
    res = bench(args.cameras, args.motion, args.frames, extra={k: v for k, v in extra.items() if v is not None})
    ms = np.array(res["all"])
    size = SimCamera.from_url(build("sim", cameras=args.cameras, motion=args.motion, rate="max")).size
    print(f"sim:// {size[0]}×{size[1]}, {args.cameras} cameras, motion={args.motion}, {len(ms)} frames")
    print(f"  read(): median {np.median(ms):.2f} ms, p90 {np.percentile(ms, 90):.2f} ms, "
          f"max {ms.max():.2f} ms per frame")
    for i, t in enumerate(res["per_camera"]):
        print(f"  camera {i}: median {statistics.median(t):.2f} ms, p90 {np.percentile(t, 90):.2f} ms")
    print(f"  of which pose + solids: median {statistics.median(res['pose']):.2f} ms")


if __name__ == "__main__":
    main()

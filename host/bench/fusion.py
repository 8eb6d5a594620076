# SPDX-License-Identifier: MIT
"""What `host.fusion` costs per frame: rays, each estimator, and the packets-to-arrays step (median µs).

``python -m host.bench.fusion`` prints `bench` as JSON; `blobcap-host bench` times the whole
pipeline (`host.bench.pipeline`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from hal.wire import Blob, BlobPacket, Status
from host.fusion import N_BLOBS, FusionConfig, FusionState, Observations, RigCache, fuse, fuse_methods, observations, rays


def _bench_input(cameras: int, frames: int, seed: int, noise_px: float, distinct_lenses: bool = False):
    from dataclasses import replace

    from hal.calibration import Rig, arc_rig

    rng = np.random.default_rng(seed)
    rig = arc_rig(cameras)
    if distinct_lenses:  # as calibrated real cameras are: one cv2 undistortion call per camera
        rig = Rig.of([replace(c, dist=c.dist + [0.001 * i, 0, 0, 0, 0], form=None) for i, c in enumerate(rig)])
    cache = RigCache.of(rig)
    body = np.array([[0.0, 0.0, 1.65], [0.35, 0.1, 1.0], [-0.35, 0.1, 1.0], [0.12, 0.05, 0.07],
                     [-0.12, 0.05, 0.07], [0.0, 0.0, 1.2]])
    obs = []
    for _ in range(frames):
        pts = body + rng.normal(0.0, 0.05, body.shape)
        px = np.stack([cam.project(pts) for cam in rig]) + rng.normal(0.0, noise_px, (cameras, N_BLOBS, 2))
        rel = rng.integers(50, 2000, (cameras, N_BLOBS)).astype(np.float64)
        rel[rng.random((cameras, N_BLOBS)) < 0.15] = 0.0  # some occlusions
        obs.append(Observations(px, rel))
    return cache, obs


def bench(frames: int = 2000, cameras: int = 8, seed: int = 0, noise_px: float = 0.5,
          distinct_lenses: bool = False) -> dict[str, Any]:
    """Median µs per frame (6 blobs × `cameras` views, an arc rig with lens distortion, pixel noise,
    ~15 % of the views occluded) of: rays (undistortion and back-projection), paper and lsq
    (each including rays), both (rays once, both methods), and from_group (a group's BlobPackets
    to the arrays, which the others start from). One thread, perf_counter_ns.
    The arc rig's cameras share one lens (one cv2 call undistorts all of them);
    `distinct_lenses` gives each its own, as a calibrated real rig has (one call per camera)."""
    cache, obs = _bench_input(cameras, frames, seed, noise_px, distinct_lenses)
    cfg_p, cfg_l = FusionConfig(method="paper"), FusionConfig(method="lsq")
    timings: dict[str, list[int]] = {"rays_us": [], "paper_us": [], "lsq_us": [], "both_us": [], "from_group_us": []}
    packets = [{c: BlobPacket(camera_id=c, seq=0, counter=0, t_capture_ns=0, t_processed_ns=0, t_sent_ns=0,
                              width=cache.sizes[c][0], height=cache.sizes[c][1],
                              blobs=tuple(Blob(b, Status.TRACKED, float(o.px[c, b, 0]), float(o.px[c, b, 1]),
                                               int(o.reliability[c, b]), int(o.reliability[c, b]))
                                          for b in range(N_BLOBS)))
                for c in range(cameras)} for o in obs]
    clock = time.perf_counter_ns
    sp = sl = FusionState.initial()
    states = None
    for o in obs[:20]:  # warm-up
        fuse(cache, o, sp, cfg_p)
        fuse(cache, o, sl, cfg_l)
    for o, pk in zip(obs, packets):
        tg = clock()
        observations(cache, pk)
        t0 = clock()
        rays(cache, o)
        t1 = clock()
        _, sp = fuse(cache, o, sp, cfg_p)
        t2 = clock()
        _, sl = fuse(cache, o, sl, cfg_l)
        t3 = clock()
        res = fuse_methods(cache, o, states, cfg_p)
        t4 = clock()
        states = {m: v[1] for m, v in res.items()}
        for k, dt in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t0 - tg)):
            timings[k].append(dt)
    out: dict[str, Any] = {k: statistics.median(v) / 1e3 for k, v in timings.items()}
    out.update(cameras=cameras, blobs=N_BLOBS, frames=frames, distinct_lenses=distinct_lenses)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m host.bench.fusion [--frames N] [--cameras C] [--distinct-lenses]``: `bench` as JSON."""
    ap = argparse.ArgumentParser(prog="python -m host.bench.fusion", description=bench.__doc__)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--distinct-lenses", action="store_true", help="one lens per camera, as in a real rig")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # one core's figure, as the real-time loop runs it
    print(json.dumps(bench(frames=args.frames, cameras=args.cameras, distinct_lenses=args.distinct_lenses),
                     indent=2))


if __name__ == "__main__":
    main()

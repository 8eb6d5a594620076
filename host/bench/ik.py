# SPDX-License-Identifier: MIT
"""What `host.ik` costs per call: the whole solve and the bare 4-limb solver (``python -m host.bench.ik``)."""

from __future__ import annotations

import time

import numpy as np

from host.body import J_ROOTS, BodyDims, Pose, forward_kinematics
from host.ik import IKConfig, solve, solve_limbs


def bench(repeats: int = 3000, seed: int = 0) -> dict[str, float]:
    """Median and p95 wall time of `solve` and of the bare 4-limb solver, in microseconds.

    Blobs are the default body's rest blobs plus 5 cm noise, a new set each call (reachable and
    unreachable goals mixed), timed one call at a time with perf_counter_ns after a warm-up.
    """
    dims, config = BodyDims.from_height(1.75), IKConfig()
    rng = np.random.default_rng(seed)
    rest = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), dims)
    blobs = rest.blobs_m + rng.normal(0.0, 0.05, (repeats, 6, 3))
    roots = rest.joints_m[J_ROOTS]
    refs, senses = config.anchor_u, config.senses

    def timed(fn) -> np.ndarray:
        for i in range(min(200, repeats)):
            fn(i)
        out = np.empty(repeats)
        for i in range(repeats):
            t0 = time.perf_counter_ns()
            fn(i)
            out[i] = time.perf_counter_ns() - t0
        return out / 1e3

    solve_us = timed(lambda i: solve(blobs[i], dims, config))
    limbs_us = timed(lambda i: solve_limbs(roots, blobs[i, 1:5], dims.link1_m, dims.link2_m, config.swivels, refs,
                                           senses=senses, end_angle_rad=dims.end_angle_rad))
    return {"solve_median_us": float(np.median(solve_us)), "solve_p95_us": float(np.percentile(solve_us, 95)),
            "solve_limbs_median_us": float(np.median(limbs_us)),
            "solve_limbs_p95_us": float(np.percentile(limbs_us, 95)), "repeats": repeats}


if __name__ == "__main__":
    print(bench())

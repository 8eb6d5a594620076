# SPDX-License-Identifier: MIT
"""`blobcap-host bench`: what the host spends per frame, fusion plus IK, from a group of packets.

The input is what a live host gets: one BlobPacket per camera of an arc rig (8 cameras by
default) for each instant of the simulator's `exercise`, its six blob centres projected into
every camera with pixel noise and R from the simulated visibility (so occluded views carry R = 0
as they would). Timed per frame with perf_counter_ns, one thread: the whole `Pipeline.process`
(packets → observations → rays → fusion → identity, 3-D tracking, heading → IK), with only the
driving estimator, with every estimator side by side, and with `lsq` but none of the body stages
(the pipeline before them: their cost, read off the same run). Figures are medians; machines here
are shared and noisy, so compare ratios and repeat runs rather than trusting one number.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from hal.calibration import arc_rig
from hal.wire import Blob, BlobPacket, Status
from host.fusion import FusionConfig
from host.loop import PipelineConfig, Pipeline
from host.receiver import Group


_TORSO_COV_M2 = np.diag([0.09 ** 2, 0.055 ** 2, 0.12 ** 2])   # across, through, up: `exercise` faces +y
_FOOT_COV_M2 = np.diag([0.025 ** 2, 0.075 ** 2, 0.025 ** 2])  # a sock: long along the toes (+y)
_DISC_400 = 400.0 / (4.0 * np.pi)                             # σ² of a 400 px disc: ρ²/4, ρ² = 400/π


def projected_moments(cam, point_m: np.ndarray, cov_m2: np.ndarray) -> tuple[float, float, float]:
    """(sxx, sxy, syy) px² of a 3-D spread `cov_m2` at `point_m` as `cam` sees it (J Σ Jᵀ)."""
    J = np.stack([(cam.project((point_m + d)[None])[0] - cam.project((point_m - d)[None])[0]) / 2e-5
                  for d in np.eye(3) * 1e-5], axis=1)
    m = J @ cov_m2 @ J.T
    return float(m[0, 0]), float(m[0, 1]), float(m[1, 1])


def synthetic_groups(cameras: int, frames: int, noise_px: float, seed: int) -> tuple[Any, list[Group]]:
    """An arc rig of `cameras` and `frames` complete groups of it (30 fps) seeing the simulator's
    `exercise`: each blob projected with `noise_px` of Gaussian pixel noise (seeded), 15 % of them
    lost. Each blob has second moments, as the edges send them: the torso's and the feet's their
    3-D spread (the torso wide across the body, a sock long along the toes) projected into the
    view, the others a disc of their pixel count, so the stages that read them (the torso's axis,
    the feet's, feet that touch) are timed too. What the host
    benches feed the pipeline."""
    from hal.sim.world import SimConfig, World

    rig = arc_rig(cameras)
    world = World(SimConfig(motion="exercise"), rig=rig)
    rng = np.random.default_rng(seed)
    times = np.arange(frames) / 30.0
    blobs, _ = world.truth_3d_at(times)
    groups = []
    for k, t in enumerate(times):
        packets, received, captured = {}, {}, {}
        for c, cam in enumerate(rig):
            px = cam.project(blobs[k]) + rng.normal(0, noise_px, (6, 2))
            visible = rng.random(6) > 0.15
            shapes = {5: projected_moments(cam, blobs[k, 5], _TORSO_COV_M2),
                      3: projected_moments(cam, blobs[k, 3], _FOOT_COV_M2),
                      4: projected_moments(cam, blobs[k, 4], _FOOT_COV_M2)}
            out = tuple(Blob(b, Status.TRACKED if visible[b] else Status.LOST, float(px[b, 0]), float(px[b, 1]),
                             400 if visible[b] else 0, 400 if visible[b] else 0,
                             *shapes.get(b, (_DISC_400, 0.0, _DISC_400))) for b in range(6))
            t_ns = int(t * 1e9)
            packets[c] = BlobPacket(camera_id=c, seq=k, counter=k, t_capture_ns=t_ns, t_processed_ns=t_ns,
                                    t_sent_ns=t_ns, width=cam.size[0], height=cam.size[1], blobs=out)
            received[c], captured[c] = t_ns, t_ns
        groups.append(Group(index=k, t_ref_ns=int(t * 1e9), packets=packets, t_received_ns=received,
                            t_capture_ns=captured, expected=tuple(range(cameras)), complete=True, reason="complete",
                            t_first_received_ns=int(t * 1e9), t_emitted_ns=int(t * 1e9)))
    return rig, groups


def _plain(config: PipelineConfig) -> PipelineConfig:
    """`config` without the body stages (identity, 3-D tracking, heading, learned swivel, the
    measured torso, the feet's axes): the pipeline as it was before them, so their cost is read
    off the same run."""
    from host.feet import FeetConfig
    from host.heading import HeadingConfig
    from host.identity import IdentityConfig
    from host.ik import IKConfig
    from host.subject import SubjectConfig
    from host.track3d import TrackConfig

    return replace(config, identity=IdentityConfig(enabled=False), track=TrackConfig(enabled=False),
                   heading=HeadingConfig(enabled=False), ik=IKConfig(swivel="constant"), subject=SubjectConfig(enabled=False),
                   feet=FeetConfig(enabled=False))


VARIANTS = (("paper", "paper (eq. 5-7)"), ("lsq", "lsq (weighted, robust)"),
            ("lsq_plain", "lsq, no body stages"), ("both", "both side by side"))


def run(cameras: int = 8, frames: int = 600, noise_px: float = 0.5, seed: int = 0) -> dict[str, Any]:
    """Median and p95 µs per frame of `Pipeline.process` for each estimator, alone and side by
    side, and for `lsq` without the body stages (`_plain`). The variants take turns frame by
    frame, so a busy spell on the machine falls on all of them alike."""
    rig, groups = synthetic_groups(cameras, frames, noise_px, seed)
    clock = time.perf_counter_ns
    configs = {"paper": PipelineConfig(fusion=FusionConfig(method="paper"), compare=False),
               "lsq": PipelineConfig(fusion=FusionConfig(method="lsq"), compare=False),
               "both": PipelineConfig(fusion=FusionConfig(method="lsq"), compare=True)}
    configs["lsq_plain"] = _plain(configs["lsq"])
    for config in configs.values():                  # warm-up: caches, the swivel model's load
        pipeline = Pipeline(rig, config)
        for g in groups[:30]:
            pipeline.process(g, clock)
    pipelines = {label: Pipeline(rig, config) for label, config in configs.items()}
    total_us: dict[str, list[float]] = {label: [] for label in configs}
    fuse_us: dict[str, list[float]] = {label: [] for label in configs}
    for g in groups:
        for label, pipeline in pipelines.items():
            t0 = clock()
            pose = pipeline.process(g, clock)
            t1 = clock()
            total_us[label].append((t1 - t0) / 1e3)
            fuse_us[label].append((pose.t_fused_ns - t0) / 1e3)
    out: dict[str, Any] = {"cameras": cameras, "blobs": 6, "frames": frames}
    for label in configs:
        t, f = total_us[label], fuse_us[label]
        out[label] = {"fusion_plus_ik_us": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))},
                      "fusion_us": {"median": float(np.median(f))},
                      "ik_us": {"median": float(np.median(np.subtract(t, f)))}}
    out["body_stages_ratio"] = out["lsq"]["fusion_plus_ik_us"]["median"] / out["lsq_plain"]["fusion_plus_ik_us"]["median"]
    # The mean too: a stage that runs on some frames only (the torso's axis, every third) shows there.
    out["body_stages_ratio_mean"] = float(np.mean(total_us["lsq"]) / np.mean(total_us["lsq_plain"]))
    return out


def format_table(result: dict[str, Any]) -> str:
    lines = [f"host per frame, {result['blobs']} blobs × {result['cameras']} cameras, {result['frames']} frames "
             f"(median µs; target: fusion + IK ≤ 300 µs)",
             f"{'estimator':<22}{'fusion+IK':>10}{'p95':>8}{'fusion':>8}{'IK':>8}"]
    for label, text in VARIANTS:
        r = result[label]
        lines.append(f"{text:<22}{r['fusion_plus_ik_us']['median']:>10.0f}{r['fusion_plus_ik_us']['p95']:>8.0f}"
                     f"{r['fusion_us']['median']:>8.0f}{r['ik_us']['median']:>8.0f}")
    extra = result["lsq"]["fusion_plus_ik_us"]["median"] - result["lsq_plain"]["fusion_plus_ik_us"]["median"]
    lines.append(f"body stages (identity, 3-D tracking, heading, learned swivel, measured torso and arms, feet): lsq "
                 f"+{extra:.0f} µs, {result['body_stages_ratio']:.2f}× its time without them (mean: "
                 f"{result['body_stages_ratio_mean']:.2f}×)")
    return "\n".join(lines)

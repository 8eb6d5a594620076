# SPDX-License-Identifier: MIT
"""The host's accuracy targets on simulated takes: sim -> edge 2DPM -> packets -> fusion -> IK.

Timing targets (latency, fusion speed) are benchmarks (`blobcap-host demo`, `blobcap-host bench`),
not tests: machines here are shared. These are the figures that do not depend on the clock.
"""

from __future__ import annotations

import numpy as np
import pytest

from hal.wire import BLOB_NAMES
from host.fusion import FusionConfig
from host.loop import PipelineConfig, Pipeline, subset_name
from pipeline_scenes import packet_take


def fused_errors_mm(take, config: PipelineConfig) -> dict[str, np.ndarray]:
    """Per estimator / subset name: T×6 Euclidean errors (mm) against the truth."""
    pipeline = Pipeline(take.rig, config)
    tick = iter(range(10**9))
    poses = [pipeline.process(g, lambda: next(tick)) for g in take.groups]
    out = {config.fusion.method: np.array([p.blobs_m for p in poses])}
    for name in poses[0].alternatives:
        out[name] = np.array([p.alternatives[name].points_m for p in poses])
    return {k: np.linalg.norm(v - take.truth_blobs_m, axis=2) * 1000.0 for k, v in out.items()}


def table(errors: dict[str, np.ndarray]) -> str:
    lines = []
    for name, e in errors.items():
        lines.append(f"{name:>10}: " + "  ".join(
            f"{b} {np.nanmedian(e[:, i]):.1f}/{np.nanpercentile(e[:, i], 95):.1f}/{np.nanpercentile(e[:, i], 99):.1f}/"
            f"{np.nanmax(e[:, i]):.1f}" for i, b in enumerate(BLOB_NAMES)) + "  (median/p95/p99/max mm)")
    return "\n".join(lines)


@pytest.mark.slow
def test_default_demo_meets_the_3d_targets_and_lsq_is_measured_beside_the_paper():
    take = packet_take(4, "exercise", 300)
    errors = fused_errors_mm(take, PipelineConfig(fusion=FusionConfig(method="lsq"), compare=True))
    print("\n4 cameras, exercise, 300 frames\n" + table(errors))
    e = errors["lsq"]
    for i, blob in enumerate(BLOB_NAMES):
        median, p95 = np.nanmedian(e[:, i]), np.nanpercentile(e[:, i], 95)
        limit = (25.0, 60.0) if blob == "torso" else (15.0, 40.0)
        assert median <= limit[0] and p95 <= limit[1], f"{blob}: median {median:.1f} mm, p95 {p95:.1f} mm"
    assert np.isfinite(errors["paper"]).all()


@pytest.mark.slow
def test_five_views_halve_the_hand_spikes_of_cameras_1_and_2():
    """The paper's 5.2: with both arms stretched alternately left and right, its cameras 1 and 2
    alone (the paper counts from 1: rig cameras 0 and 1, at one end of the arc) see the far hand
    occluded; the fused hand is held and spikes. All five views keep both hands."""
    # 300 frames hold both stretches of each arm: on 600 the ratios are the same (p99 0.05 and
    # 0.32-0.33, max 0.06 and 0.41-0.42), at twice the rendering.
    take = packet_take(5, "exercise", 300)
    errors = fused_errors_mm(take, PipelineConfig(fusion=FusionConfig(method="lsq"), compare=False, subsets=((0, 1),)))
    print("\n5 cameras against the paper's cameras 1 and 2 (rig 0, 1), exercise, 300 frames\n" + table(errors))
    five, two = errors["lsq"], errors[subset_name((0, 1))]
    for i in (1, 2):
        for stat in (lambda x: np.nanpercentile(x, 99), np.nanmax):
            assert stat(five[:, i]) <= 0.5 * stat(two[:, i]), (BLOB_NAMES[i], stat(five[:, i]), stat(two[:, i]))


@pytest.mark.slow
@pytest.mark.parametrize("motion", ["exercise", "kick"])
def test_free_running_cameras_fused_at_one_instant_are_nearly_as_accurate_as_triggered_ones(motion):
    """Random phases over the whole frame period: grouped around the reference camera's instants
    and each view moved to the instant along its own track, the hands' median error stays within
    1.3x of genlocked cameras (without the move it is up to 1.7x: test_align's figures)."""
    from host.align import AlignConfig
    from pipeline_scenes import camera_packets, grouped

    def hand_medians(take: tuple, align: bool = True) -> tuple[np.ndarray, list]:
        per_camera, world = take
        groups = grouped(per_camera)
        pipeline = Pipeline(take_rig(4), PipelineConfig(compare=False, align=AlignConfig(enabled=align)))
        poses = [pipeline.process(g, lambda: 0) for g in groups]
        truth, _ = world.truth_3d_at(np.array([p.t_capture_ns / 1e9 for p in poses]))
        err = np.linalg.norm(np.array([p.blobs_m for p in poses]) - truth, axis=2) * 1000.0
        return np.nanmedian(err[:, 1:3], axis=0), groups

    triggered, _ = hand_medians(camera_packets(4, motion, 150, "0", seed=1))
    free_take = camera_packets(4, motion, 150, "random", seed=1)     # the same packets with and without the move
    free, groups = hand_medians(free_take)
    unaligned, _ = hand_medians(free_take, align=False)
    print(f"\n{motion}: hands median mm triggered {triggered}, free-running {free} (unaligned {unaligned})")
    assert np.mean([len(g.packets) for g in groups]) > 3.9          # one frame of every camera per group
    assert (free <= 1.3 * triggered).all(), (free, triggered)
    assert free.mean() < unaligned.mean()


def take_rig(cameras: int):
    from hal.calibration import arc_rig

    return arc_rig(cameras)


@pytest.mark.slow
def test_the_ankles_sit_behind_the_feet_the_way_their_blobs_point():
    """`host.feet`: each foot's direction from its blob's moments in every view places its ankle.
    Along the heading instead (the paper's flat foot) the ankles are ~1.7× as far off (8/13 →
    14/30 mm median/p95 when this was written)."""
    from hal.sim.truth import JOINT_NAMES as SIM_JOINTS
    from host.feet import FeetConfig

    take = packet_take(4, "exercise", 300)
    errors = {}
    for on in (True, False):
        pipeline = Pipeline(take.rig, PipelineConfig(compare=False, feet=FeetConfig(enabled=on)))
        tick = iter(range(10**9))
        poses = [pipeline.process(g, lambda: next(tick)) for g in take.groups]
        e = [np.linalg.norm(p.ik.joint(f"{s}_ankle") - take.truth_joints_m[k, SIM_JOINTS.index(f"{s}_ankle")]) * 1000
             for k, p in enumerate(poses) if p.ik is not None for s in ("left", "right")]
        errors[on] = (float(np.median(e)), float(np.percentile(e, 95)), len(e))
    print(f"\nankles, median/p95 mm: own axis {errors[True][:2]}, along the heading {errors[False][:2]}")
    assert errors[True][2] >= 2 * 290
    assert errors[True][0] <= 11.0 and errors[True][1] <= 20.0, errors
    assert errors[False][0] >= 1.4 * errors[True][0], errors

# SPDX-License-Identifier: MIT
"""`blobcap-host bench --oracle`: how close the elbows and knees can come from six blobs at all.

Per clip of the motion suite (`host.bench.suite.CLIPS`; the CMU and karate clips from the shared data
folder, skipped where it is absent), the IK (`host.ik.solve`, learned swivel) is given what no
camera can do better than: the simulator's own blob centres, and the performer's true heading
(from its hips and shoulders). It is solved twice:

* ``model``: with the body model's proportions for the performer's stature
  (`BodyDims.from_height`), as the live host does;
* ``measured``: with what the live host measures on the subject from the blobs themselves
  (`host.subject`: the torso blob's place below the head, the arms' reach), run over the whole
  clip;
* ``true dims``: with the performer's own bone lengths, shoulder and hip widths and trunk
  offsets, measured from the simulator's skeleton (medians over the clip), as a tape measure
  on the subject would give them.

Printed: elbow and knee error median / p95 (mm) of both. What is left in the second row is the
swivel itself (where the elbow is for a given hand and shoulder is the performer's choice) and a
trunk that bends, which a six-blob body cannot see; issue 11's target (≤ 40 / 80 mm) sits below
it on most real clips. No rendering: a few seconds per clip.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from host.body import JOINT_NAMES as BODY_JOINTS
from host.body import BodyDims, Measurements
from host.ik import IKConfig, solve

JOINTS = ("left_elbow", "right_elbow", "left_knee", "right_knee")


def true_heading_rad(joints_m: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """K: the performer's facing from its skeleton (hips and shoulders: the body's right is +x at
    heading 0, `host.ik`'s convention)."""
    j = {n: joints_m[:, names.index(n)] for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder")}
    right = j["right_hip"] - j["left_hip"] + j["right_shoulder"] - j["left_shoulder"]
    return np.arctan2(right[:, 1], right[:, 0])


def skeleton_measurements(blobs_m: np.ndarray, joints_m: np.ndarray, names: Sequence[str],
                          sides: Sequence[str] = ("left", "right")) -> Measurements:
    """What a tape measure gives on a skeleton (`host.body.Measurements`): medians over the K
    frames (K×6×3 blobs, K×J×3 joints named `names`) of its joint distances, each limb's averaged
    over `sides`; the hand from the wrist to the hand blob's centre."""
    j = {n: joints_m[:, names.index(n)] for n in names}

    def length(a: str, b: str) -> float:
        return float(np.median(np.linalg.norm(j[a] - j[b], axis=1)))

    def limb(a: str, b: str) -> float:
        return sum(length(f"{s}_{a}", f"{s}_{b}") for s in sides) / len(sides)

    hand_blob = {"left": 1, "right": 2}
    hand = np.concatenate([np.linalg.norm(j[f"{s}_wrist"] - blobs_m[:, hand_blob[s]], axis=1) for s in sides])
    return Measurements(shoulder_width_m=length("left_shoulder", "right_shoulder"), hip_width_m=length("left_hip", "right_hip"),
                        upper_arm_m=limb("shoulder", "elbow"), forearm_m=limb("elbow", "wrist"),
                        hand_m=float(np.median(hand)), thigh_m=limb("hip", "knee"), shin_m=limb("knee", "ankle"))


def measured_dims(blobs_m: np.ndarray, joints_m: np.ndarray, names: Sequence[str], height_m: float) -> BodyDims:
    """The model's dims with the performer's own proportions (medians over the frames; the left
    limbs) and trunk offsets from its torso blob."""
    j = {n: joints_m[:, names.index(n)] for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")}
    shoulders = (j["left_shoulder"] + j["right_shoulder"]) / 2
    hips = (j["left_hip"] + j["right_hip"]) / 2
    axis = shoulders - hips
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    torso = blobs_m[:, 5]
    tape = skeleton_measurements(blobs_m, joints_m, names, sides=("left",)).given
    # Not Measurements.apply: this sets the trunk's offsets itself, where apply moves the hips
    # with the legs.
    return dataclasses.replace(
        BodyDims.from_height(height_m),
        shoulder_half_width_m=tape["shoulder_width_m"] / 2, hip_half_width_m=tape["hip_width_m"] / 2,
        upper_arm_m=tape["upper_arm_m"], forearm_m=tape["forearm_m"], hand_m=tape["hand_m"],
        thigh_m=tape["thigh_m"], shin_m=tape["shin_m"],
        torso_up_m=float(np.median(((shoulders - torso) * axis).sum(1))),
        torso_down_m=float(np.median(((torso - hips) * axis).sum(1))))


def subject_dims(blobs_m: np.ndarray, heading: np.ndarray, height_m: float, step_s: float) -> BodyDims:
    """The dims `host.subject` arrives at over the frames (K×6×3 blobs, all fused, `step_s`
    apart): the torso blob's median distance below the head, then the arms' reach from the
    shoulders solved with it (its sample counts, which are 30 fps frames live, scaled to the step)."""
    from host.subject import ArmReach, SubjectConfig, adjust, arm_reach_m, scale_arms

    model = BodyDims.from_height(height_m)
    dims = adjust(model, float(np.median(np.linalg.norm(blobs_m[:, 0] - blobs_m[:, 5], axis=1))))
    live = SubjectConfig()
    per_frame = 1.0 / (30.0 * step_s)
    config = dataclasses.replace(live, arm_samples=max(1, round(live.arm_samples * per_frame)),
                                 arm_update_every=max(1, round(live.arm_update_every * per_frame)))
    reach = ArmReach(config, arm_reach_m(model))
    fused = [True] * 6
    for k in range(len(blobs_m)):
        ik = solve(blobs_m[k], dims, IKConfig(swivel="learned"), heading_rad=float(heading[k]))
        reach.add(blobs_m[k].tolist(), ik.joints_m[3:5].tolist(), fused)
    return dims if reach.value_m is None else scale_arms(dims, reach.value_m)


def _errors(blobs_m, joints_m, names, heading, dims) -> dict[str, dict[str, float]]:
    config = IKConfig(swivel="learned")
    got = {n: [] for n in JOINTS}
    for k in range(len(blobs_m)):
        ik = solve(blobs_m[k], dims, config, heading_rad=float(heading[k]))
        for n in JOINTS:
            got[n].append(np.linalg.norm(ik.joints_m[BODY_JOINTS.index(n)] - joints_m[k, names.index(n)]) * 1000)
    return {n: {"median": float(np.median(e)), "p95": float(np.percentile(e, 95))} for n, e in got.items()}


def study(*, clips: Sequence[str] | None = None, data: Path | None = None, step_s: float = 0.1,
          say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    from hal.sim.truth import JOINT_NAMES as SIM_JOINTS
    from hal.sim.world import SimConfig, World
    from host.bench.suite import CLIPS, _clip_seconds
    from host.bench.swivel import default_data_dir

    data = Path(data) if data is not None else default_data_dir()
    rows: dict[str, Any] = {}
    for clip in CLIPS:
        if clips is not None and clip.name not in clips:
            continue
        if clip.is_file and not (data / clip.motion).is_file():
            say(f"oracle: {clip.name}: {data / clip.motion} is not there, skipped")
            continue
        say(f"oracle: {clip.name} ...")
        world = World(SimConfig(motion=str(data / clip.motion) if clip.is_file else clip.motion))
        times = np.arange(0.0, _clip_seconds(clip, data, None), step_s)
        blobs, joints = world.truth_3d_at(times)
        heading = true_heading_rad(joints, SIM_JOINTS)
        height = float(world.body.height_m)
        rows[clip.name] = {
            "frames": len(times),
            "model": _errors(blobs, joints, SIM_JOINTS, heading, BodyDims.from_height(height)),
            "measured": _errors(blobs, joints, SIM_JOINTS, heading, subject_dims(blobs, heading, height, step_s)),
            "true dims": _errors(blobs, joints, SIM_JOINTS, heading, measured_dims(blobs, joints, SIM_JOINTS, height))}
    return rows


def format_table(rows: dict[str, Any]) -> str:
    def pair(r: dict, a: str, b: str) -> str:
        return f"{r[a]['median']:.0f}/{r[a]['p95']:.0f} {r[b]['median']:.0f}/{r[b]['p95']:.0f}"

    lines = ["perfect blobs, true heading; elbows L R and knees L R, median/p95 mm",
             f"{'clip':<14}{'model: elbows':>18}{'knees':>16}{'measured: elbows':>21}{'knees':>16}"
             f"{'true dims: elbows':>22}{'knees':>16}"]
    for name, r in rows.items():
        m, s, t = r["model"], r["measured"], r["true dims"]
        lines.append(f"{name:<14}{pair(m, 'left_elbow', 'right_elbow'):>18}{pair(m, 'left_knee', 'right_knee'):>16}"
                     f"{pair(s, 'left_elbow', 'right_elbow'):>21}{pair(s, 'left_knee', 'right_knee'):>16}"
                     f"{pair(t, 'left_elbow', 'right_elbow'):>22}{pair(t, 'left_knee', 'right_knee'):>16}")
    return "\n".join(lines)

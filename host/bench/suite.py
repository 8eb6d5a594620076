# SPDX-License-Identifier: MIT
"""`blobcap-host bench --suite`: the accuracy benchmark, every motion on two rigs.

The demo's figures hold for its own motion seen from the front; this is what the system is
measured by instead. Each clip is played by the simulated performer and recorded by four
simulated cameras, each camera's take processed by its own ``blobcap-edge`` (`host.recording.process`:
every frame, deterministic), and the poses are scored against the simulator's truth:

clips  exercise, kick, walk, idle, turn (the built-in motions; `turn` is a full turn on the spot
       while the arms move) and the real motion capture in ../shared/data: CMU 14_14 (jumping
       jacks, jog, squats, twists, stretches), CMU 131_01 (start, walk, stop), and the karate
       front kick, roundhouse kick and punch. The clips that travel more than a metre (131_01 and
       the karate clips walk 2.6–3.8 m) are played in place (`hal.sim.clip`: the root's low-passed
       horizontal path is removed, steps and sway stay), so they stay in every camera's view.
rigs   ``arc``: the default arc of 4 cameras in front of the subject (`arc_rig(4)`, 120°);
       ``ring``: 4 cameras around the subject (`ring_rig(4)`: two diagonally in front, two behind).

A row per clip and rig:

* blob error median / p95 (mm) for the head, hands (both), feet (both) and torso, over the frames
  where at least two cameras see the blob (its visible pixels ≥ `SEEN_PX` in the take's truth);
* identity: the share of frames (both blobs of the pair seen by two cameras) in which the fused
  left and right hands (feet) are the right way round: the straight assignment to the true left
  and right is nearer than the crossed one; and the share of camera frames whose 2-D labels were
  crossed (what the edges sent);
* elbows, knees and ankles median / p95 (mm), the body's joints against the performer's (the
  ankles show where the IK put the feet's roots: along each foot's own axis, `host.feet`);
* the share of frames with a solved pose;
* ``<2 views``: the share of frames in which fewer than two cameras see a hand or foot (the
  largest of the four) and the worst of their p95 errors there, where the position is bridged,
  held or put on one ray: not a target, but what an avatar or robot is given meanwhile.

With ``live`` (``--live``) each clip is also run live (`run_live`: `blobcap-host demo` on the
rig, the edges as processes on sim cameras at 30 fps, UDP, the host's renames and views going
back to them), scored in a row of its own against the same truth: offline, the edges never hear
from the host (its renames are applied to their packets at the host), so only the live row has
the closed loop, and frames a live host drops.

Each edge's config is what an operator deploys from the rig (`host.demo.run.edge_configs`:
``[tracker] view_deg`` for a subject facing +y), and the host is given the performer's stature as
its ``--height`` (1.75 m for the built-in motions, 1.54–1.79 m for the clips' skeletons), as an
operator enters the subject's. Clips may be cut to `max_seconds`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hal.calibration import Rig, arc_rig, ring_rig
from hal.take import TRUTH
from hal.wire import BLOB_NAMES
from host.body import Measurements
from host.demo.edges import EdgeStep, run_steps
from host.loop import PipelineConfig, PoseFrame
from host.recording.process import CameraTake, ProcessConfig, process

__all__ = ["Clip", "CLIPS", "RIGS", "SEEN_PX", "score", "run", "format_table"]

logger = logging.getLogger(__name__)

SEEN_PX = 32
"""Visible pixels (calibrated 640×480 image) from which a camera counts as seeing a blob: the
edge's Nmin of 8 pixels at its 320×240 processing size."""

FPS = 30.0
PAIRS = {"hands": (1, 2), "feet": (3, 4)}
JOINTS = ("left_elbow", "right_elbow", "left_knee", "right_knee", "left_ankle", "right_ankle")


@dataclass(frozen=True)
class Clip:
    """name: the table's; motion: a built-in motion or a path under the shared data folder;
    seconds: how much of it (None: all of a BVH clip)."""

    name: str
    motion: str
    seconds: float | None = None

    @property
    def is_file(self) -> bool:
        return self.motion.endswith(".bvh")


CLIPS: tuple[Clip, ...] = (
    Clip("exercise", "exercise", 12.0), Clip("kick", "kick", 10.0), Clip("walk", "walk", 10.0),
    Clip("idle", "idle", 6.0), Clip("turn", "turn", 13.0),
    Clip("cmu 14_14", "cmu-bvh/14_14.bvh"), Clip("cmu 131_01", "cmu-bvh/131_01.bvh"),
    Clip("front kick", "cmu-karate-bvh/frontkick001.bvh"), Clip("mawashi-geri", "cmu-karate-bvh/mawashigeri.bvh"),
    Clip("oi-zuki", "cmu-karate-bvh/oiduki001.bvh"),
)
RIGS: dict[str, Callable[[], Rig]] = {"arc": lambda: arc_rig(4), "ring": lambda: ring_rig(4)}


def _clip_seconds(clip: Clip, data: Path, max_seconds: float | None) -> float:
    if clip.seconds is not None:
        seconds = clip.seconds
    else:
        from hal.sim.bvh import load_bvh

        c = load_bvh(data / clip.motion)
        seconds = c.frames * c.frame_time_s
    return min(seconds, max_seconds) if max_seconds else seconds


# -- scoring --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TakeTruth:
    """The sim truth of a set of takes recorded together: per frame index k (frame k at k / fps).

    blobs_m: K×6×3, joints_m: K×12×3 (hal.sim.truth.JOINT_NAMES), seen: K×C×6 bool (camera c sees
    blob b), centroid_px: K×C×6×2 visible-mask centroids (NaN: nothing visible)."""

    blobs_m: np.ndarray
    joints_m: np.ndarray
    seen: np.ndarray
    centroid_px: np.ndarray

    @classmethod
    def load(cls, takes: Sequence[Path]) -> "TakeTruth":
        arrays = []
        for path in takes:
            with np.load(Path(path) / TRUTH) as npz:
                arrays.append({k: npz[k] for k in ("blob_centres_m", "joints_m", "visible_px", "centroid_px")})
        k = min(len(a["blob_centres_m"]) for a in arrays)
        return cls(blobs_m=arrays[0]["blob_centres_m"][:k], joints_m=arrays[0]["joints_m"][:k],
                   seen=np.stack([a["visible_px"][:k] >= SEEN_PX for a in arrays], axis=1),
                   centroid_px=np.stack([a["centroid_px"][:k] for a in arrays], axis=1))


def _stats(errors_mm: np.ndarray) -> dict[str, float]:
    e = np.asarray(errors_mm, dtype=np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "n": 0}
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "n": int(e.size)}


def score(poses: Sequence[PoseFrame], truth: TakeTruth, frames: int, t0_ns: int = 0) -> dict[str, Any]:
    """The suite's row for one clip and rig (module docstring). t0_ns: the instant of frame 0 on
    the poses' clock (0 for takes; a live run's start)."""
    from hal.sim.truth import JOINT_NAMES as SIM_JOINTS
    from host.body import JOINT_NAMES as BODY_JOINTS

    period_ns = 1e9 / FPS
    index = np.array([int(round((p.t_capture_ns - t0_ns) / period_ns)) for p in poses], dtype=np.int64)
    keep = (index >= 0) & (index < len(truth.blobs_m))
    poses = [p for p, k in zip(poses, keep) if k]
    index = index[keep]
    est = np.array([p.blobs_m for p in poses]).reshape(-1, 6, 3)
    ref = truth.blobs_m[index]
    seen2 = truth.seen[index].sum(axis=1) >= 2                     # P×6
    err = np.linalg.norm(est - ref, axis=2) * 1000.0
    row: dict[str, Any] = {"frames": int(frames), "poses": len(poses),
                           "pose_share": float(sum(p.ik is not None for p in poses) / max(1, frames))}
    row["blobs"] = {name: _stats(np.where(seen2[:, b], err[:, b], np.nan)) for b, name in enumerate(BLOB_NAMES)}
    # Where fewer than two cameras see a blob its position is a guess (bridged, held, one ray):
    # not a target, but shown, since a wrong guess there (a ghost of two rays, a hand held 1 m
    # off) is what an avatar or a robot is given.
    row["hidden"] = {name: dict(_stats(np.where(seen2[:, b], np.nan, err[:, b])), share=float(1 - seen2[:, b].mean())
                                if len(seen2) else 0.0) for b, name in enumerate(BLOB_NAMES)}
    identity = {}
    for pair, (a, b) in PAIRS.items():
        both = seen2[:, a] & seen2[:, b] & np.isfinite(est[:, a]).all(axis=1) & np.isfinite(est[:, b]).all(axis=1)
        straight = np.linalg.norm(est[:, a] - ref[:, a], axis=1) + np.linalg.norm(est[:, b] - ref[:, b], axis=1)
        crossed = np.linalg.norm(est[:, a] - ref[:, b], axis=1) + np.linalg.norm(est[:, b] - ref[:, a], axis=1)
        ok = straight[both] <= crossed[both]
        identity[pair] = float(ok.mean()) if ok.size else float("nan")
        # What the edges sent: a camera frame is crossed when its left blob lies nearer the true
        # right centroid than the true left one (both visible, both reported).
        crossed_2d = total_2d = 0
        for p, k in zip(poses, index):
            for cam, packet in p.packets.items():
                if cam >= truth.centroid_px.shape[1]:
                    continue
                got = {bl.id: bl for bl in packet.blobs if bl.reliability > 0}
                ca, cb = truth.centroid_px[k, cam, a], truth.centroid_px[k, cam, b]
                if a in got and b in got and np.isfinite(ca).all() and np.isfinite(cb).all() \
                        and truth.seen[k, cam, a] and truth.seen[k, cam, b]:
                    la, lb = np.array([got[a].x_px, got[a].y_px]), np.array([got[b].x_px, got[b].y_px])
                    total_2d += 1
                    crossed_2d += np.hypot(*(la - ca)) + np.hypot(*(lb - cb)) > np.hypot(*(la - cb)) + np.hypot(*(lb - ca))
        identity[f"{pair}_2d_crossed"] = crossed_2d / total_2d if total_2d else float("nan")
    row["identity"] = identity
    solved = [i for i, p in enumerate(poses) if p.ik is not None]
    joints = {}
    for name in JOINTS:
        if not solved:
            joints[name] = _stats(np.array([]))
            continue
        got = np.array([poses[i].ik.joints_m[BODY_JOINTS.index(name)] for i in solved])
        want = truth.joints_m[index[solved], SIM_JOINTS.index(name)]
        joints[name] = _stats(np.linalg.norm(got - want, axis=1) * 1000.0)
    row["joints"] = joints
    return row


# -- running --------------------------------------------------------------------------------------


def _sim(rig_path: Path, camera: int, **options: Any) -> str:
    from hal.url import build

    return build("sim", "", rig=str(rig_path), camera=camera, rate="max", t0_ns=0, **options)


def _prepare_rig(name: str, work: Path, parallel: int) -> tuple[Rig, Path, list[Path]]:
    """The rig's file, each camera's background and colour model (through blobcap-edge, as the
    demo does) and edge config. Returns (rig, rig.toml, edge configs)."""
    from host.demo.run import DemoConfig, deployed_edge_configs, setup_steps

    rig = RIGS[name]()
    work.mkdir(parents=True, exist_ok=True)
    rig_path = work / "rig.toml"
    rig.dump(rig_path)
    first, second = setup_steps(DemoConfig(cameras=len(rig), render=None), rig_path, len(rig), work)
    run_steps(first, parallel=parallel)
    run_steps(second, parallel=parallel)
    return rig, rig_path, deployed_edge_configs(rig, work)


def tape_measurements(truth: TakeTruth) -> Measurements:
    """The performer's proportions as a tape measure would give them (`host.body.Measurements`,
    `host.bench.oracle.skeleton_measurements`) over the take's frames with the whole skeleton."""
    from hal.sim.truth import JOINT_NAMES as SIM_JOINTS
    from host.bench.oracle import skeleton_measurements

    ok = np.isfinite(truth.joints_m).all(axis=(1, 2)) & np.isfinite(truth.blobs_m[:, 1:3]).all(axis=(1, 2))
    if not ok.any():
        raise ValueError("tape_measurements: no frame of the take has the whole skeleton")
    return skeleton_measurements(truth.blobs_m[ok], truth.joints_m[ok], SIM_JOINTS)


def run_one(clip: Clip, rig: Rig, rig_path: Path, configs: Sequence[Path], work: Path, data: Path,
            max_seconds: float | None, host: PipelineConfig, parallel: int,
            variants: dict[str, PipelineConfig] | None = None, live: bool = False, tape: bool = False) -> dict[str, Any]:
    """Record the clip's takes, process them, score: one row (and one per variant, fused from the
    same packets, under "variants"; with `live`, the clip run live too, under "live"; with `tape`,
    a variant "tape" with the performer's own proportions, `tape_measurements`)."""
    seconds = _clip_seconds(clip, data, max_seconds)
    frames = int(seconds * FPS)
    motion = str(data / clip.motion) if clip.is_file else clip.motion
    takes_dir = work / clip.name.replace(" ", "_")
    steps = [EdgeStep(("record", "--camera", _sim(rig_path, k, motion=motion), "--frames", str(frames), "--out",
                       str(takes_dir / f"take_{k}"), "--force"), takes_dir / f"record_{k}.log",
                      f"{clip.name}, camera {k}: blobcap-edge record") for k in range(len(rig))]
    takes_dir.mkdir(parents=True, exist_ok=True)
    run_steps(steps, parallel=parallel)
    cameras = [CameraTake(takes_dir / f"take_{k}", configs[k]) for k in range(len(rig))]
    # The subject's height, as an operator enters it (--height): the performer's stature.
    height_m = round(_performer_height(motion), 2)
    host = dataclasses.replace(host, height_m=height_m)
    truth = TakeTruth.load([c.take for c in cameras])
    variants = dict(variants or {})
    measured = tape_measurements(truth) if tape else None
    if measured is not None:
        variants["tape"] = dataclasses.replace(host, body=measured)
    names = list(variants)
    others = tuple(dataclasses.replace(v, height_m=height_m) for v in variants.values())
    result = process(cameras, rig, ProcessConfig(host=host, keep_poses=True, jobs=parallel, variants=others))
    row = score(result.poses, truth, frames)
    row.update(clip=clip.name, seconds=seconds, height_m=height_m)
    if measured is not None:
        row["tape"] = {k: round(v, 4) for k, v in measured.given.items()}
    if names:
        row["variants"] = {n: score(p, truth, frames) for n, p in zip(names, result.variant_poses)}
    if live:
        row["live"] = run_live(clip, rig_path, takes_dir / "live", motion, seconds, host, truth, frames)
    return row


def run_live(clip: Clip, rig_path: Path, work: Path, motion: str, seconds: float, host: PipelineConfig,
             truth: TakeTruth, frames: int) -> dict[str, Any]:
    """The clip live (`blobcap-host demo` on the rig: edge processes on sim cameras at 30 fps,
    UDP, the host's corrections going back to the edges), scored like the offline row against
    the truth of the takes (the same scene, frame for frame). Offline the host applies the renames
    it would tell the edges but never sends them views; live both reach the edges' trackers, so
    this row is the closed loop the offline one leaves out (the roundhouse kick's left hand was
    lost live for 1.1 s and never offline: `host.identity.suspect`)."""
    from host.demo.run import DemoConfig, run_demo

    # The rig's set-up (`_prepare_rig`, beside its rig.toml) is the demo's own: made once, not per clip.
    result = run_demo(DemoConfig(rig=rig_path, motion=motion, seconds=seconds, host=host, render=None, workdir=work,
                                 setup=rig_path.parent))
    if result.t0_ns is None:
        raise RuntimeError(f"suite: {clip.name} live: the demo stopped before it ran")
    row = score(result.poses, truth, frames, t0_ns=result.t0_ns)
    feedback = result.report.get("feedback", {})
    row.update(clip=clip.name, seconds=seconds, height_m=host.height_m, feedback=feedback,
               latency_ms=result.report.get("latency_ms"))
    return row


def _performer_height(motion: str) -> float:
    from hal.sim.world import SimConfig, World

    return float(World(SimConfig(motion=motion)).body.height_m)


def run(*, clips: Sequence[str] | None = None, rigs: Sequence[str] = ("arc", "ring"), data: Path | None = None,
        max_seconds: float | None = None, host: PipelineConfig | None = None, workdir: Path | None = None,
        say: Callable[[str], None] = lambda _: None, variants: dict[str, PipelineConfig] | None = None,
        live: bool = False, tape: bool = False) -> dict[str, Any]:
    """Every clip on every rig (module docstring). clips: names from CLIPS (None: all); clips
    from the shared data are skipped, and listed, when it is absent. variants: named host
    configurations also scored on the same packets (each row's "variants"). live: each clip also
    run live (`run_live`, each row's "live"; as long as the clip, plus the set-up). tape: each
    clip also fused with the performer's own proportions (`tape_measurements`: what entering a
    tape measure's figures in `[pipeline.body]` gives), a "tape" row under each. Returns
    {"rows": [...], "skipped": [...]}."""
    import shutil
    import tempfile

    from host.bench.swivel import default_data_dir

    data = Path(data) if data is not None else default_data_dir()
    host = host or PipelineConfig(compare=False)
    wanted = [c for c in CLIPS if clips is None or c.name in clips]
    unknown = set(clips or ()) - {c.name for c in CLIPS}
    if unknown:
        from hal.errors import ConfigError

        raise ConfigError(f"suite clips {sorted(unknown)}: unknown; the suite has {', '.join(c.name for c in CLIPS)}")
    skipped = [c.name for c in wanted if c.is_file and not (data / c.motion).is_file()]
    wanted = [c for c in wanted if c.name not in skipped]
    parallel = max(1, os.cpu_count() or 1)
    own = workdir is None
    work = Path(tempfile.mkdtemp(prefix="blobcap-suite-")) if own else Path(workdir)
    rows = []
    try:
        for rig_name in rigs:
            say(f"suite: preparing the {rig_name} rig (backgrounds and colour models through blobcap-edge) ...")
            rig, rig_path, configs = _prepare_rig(rig_name, work / rig_name, parallel)
            for clip in wanted:
                say(f"suite: {clip.name} on the {rig_name} rig ...")
                row = run_one(clip, rig, rig_path, configs, work / rig_name, data, max_seconds, host, parallel, variants,
                              live, tape)
                row["rig"] = rig_name
                rows.append(row)
                say("  " + format_row(row))
                if live:
                    row["live"]["rig"] = rig_name
                    say("  " + format_row(row["live"], live=True))
                if tape:
                    say("  " + format_row(dict(row["variants"]["tape"], rig=rig_name), label="  tape"))
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)
    return {"rows": rows, "skipped": skipped, "data": str(data)}


# -- the table ------------------------------------------------------------------------------------


def _mp(s: dict[str, float]) -> str:
    return "–" if not s.get("n") else f"{s['median']:.0f}/{s['p95']:.0f}"


def _pair(row: dict[str, Any], names: tuple[str, str], key: str = "blobs") -> str:
    return " ".join(_mp(row[key][n]) for n in names)


HEADER = (f"{'clip':<13}{'rig':<5}{'head':>8}{'hands':>16}{'feet':>16}{'torso':>8}{'id h/f %':>14}"
          f"{'crossed 2-D %':>15}{'elbows':>16}{'knees':>16}{'ankles':>16}{'pose %':>8}{'<2 views':>14}")


def _hidden(row: dict[str, Any]) -> str:
    """The hands' and feet's frames seen by fewer than two cameras: their share (%, the largest
    of the four) / the worst p95 there (mm)."""
    limbs = [row.get("hidden", {}).get(n) for n in ("left_hand", "right_hand", "left_foot", "right_foot")]
    limbs = [h for h in limbs if h]
    if not limbs:
        return "–"
    share = max(h["share"] for h in limbs)
    p95 = [h["p95"] for h in limbs if h["n"]]
    return f"{100 * share:.0f}/" + (f"{max(p95):.0f}" if p95 else "–")


def format_row(row: dict[str, Any], live: bool = False, label: str | None = None) -> str:
    """One line of the table; `live`: a row's live run, under it; label: the name shown instead
    of the clip's (a variant's row)."""
    ident = row["identity"]
    pct = lambda v: "–" if v != v else f"{100 * v:.1f}"  # noqa: E731
    name = label if label is not None else "  live" if live else row["clip"]
    return (f"{name:<13}{row['rig']:<5}{_mp(row['blobs']['head']):>8}"
            f"{_pair(row, ('left_hand', 'right_hand')):>16}{_pair(row, ('left_foot', 'right_foot')):>16}"
            f"{_mp(row['blobs']['torso']):>8}{pct(ident['hands']) + '/' + pct(ident['feet']):>14}"
            f"{pct(ident['hands_2d_crossed']) + '/' + pct(ident['feet_2d_crossed']):>15}"
            f"{_pair(row, ('left_elbow', 'right_elbow'), 'joints'):>16}"
            f"{_pair(row, ('left_knee', 'right_knee'), 'joints'):>16}"
            f"{_pair(row, ('left_ankle', 'right_ankle'), 'joints'):>16}"
            f"{100 * row['pose_share']:>8.1f}{_hidden(row):>14}")


def format_table(result: dict[str, Any]) -> str:
    lines = ["median/p95 mm (blobs over frames two cameras see them); identity: fused left/right the right way "
             "round, % of frames; 2-D crossed: camera frames whose labels were crossed, %; <2 views: the hands' "
             "and feet's frames fewer than two cameras see, % (largest) / worst p95 mm there", HEADER]
    for r in result["rows"]:
        lines.append(format_row(r))
        if "live" in r:
            lines.append(format_row(r["live"], live=True))
        if "tape" in r.get("variants", {}):
            lines.append(format_row(dict(r["variants"]["tape"], rig=r["rig"]), label="  tape"))
    if result.get("skipped"):
        lines.append(f"skipped (no {result['data']}): {', '.join(result['skipped'])}")
    return "\n".join(lines)


def rows_by_key(result: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["clip"], r["rig"]): r for r in result["rows"]}


def with_host(config: PipelineConfig, **changes: Any) -> PipelineConfig:
    return dataclasses.replace(config, **changes)


def ablations(base: PipelineConfig | None = None) -> dict[str, PipelineConfig]:
    """The host's body stages turned off one at a time, and all of them: what each one moves."""
    from host.feet import FeetConfig
    from host.heading import HeadingConfig
    from host.identity import IdentityConfig
    from host.ik import IKConfig
    from host.subject import SubjectConfig
    from host.track3d import TrackConfig

    base = base or PipelineConfig(compare=False)
    return {
        "no identity": dataclasses.replace(base, identity=IdentityConfig(enabled=False)),
        "no tracking": dataclasses.replace(base, track=TrackConfig(enabled=False)),
        "no heading": dataclasses.replace(base, heading=HeadingConfig(enabled=False)),
        "constant swivel": dataclasses.replace(base, ik=IKConfig(swivel="constant")),
        "model torso": dataclasses.replace(base, subject=SubjectConfig(enabled=False)),
        "feet along the heading": dataclasses.replace(base, feet=FeetConfig(enabled=False)),
        "none of them": dataclasses.replace(base, identity=IdentityConfig(enabled=False), track=TrackConfig(enabled=False),
                                            heading=HeadingConfig(enabled=False), ik=IKConfig(swivel="constant"),
                                            subject=SubjectConfig(enabled=False), feet=FeetConfig(enabled=False)),
    }

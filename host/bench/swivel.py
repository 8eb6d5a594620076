# SPDX-License-Identifier: MIT
"""The swivel study (paper §5.1(b)): how well the two-link IK rebuilds real elbows (and knees), and
how constant the swivel of real motion is.

For each real limb (root, middle joint, end per frame: shoulder, elbow, wrist or hip, knee,
ankle) the goal is the end relative to the root, solved by `host.ik.solve_limbs` with the clip's
own constant segment lengths (the medians over the clip). Three swivels are compared:

* searched: per frame, the swivel that brings the model elbow closest to the real one. Closed
  form, not a 1-D search: the model elbow lies on a circle centred on the root → end axis, so its
  point nearest to the real elbow is along the real elbow's offset from that axis, whose angle
  from the swivel zero is `host.ik.measure_swivels`. On an exact skeleton (the BVH clips) what is
  left is rounding; on skin markers it is the segment-length variation (real-data.md §B's floor).
* the default constant (`IKConfig().swivels_rad` of that limb);
* the best single constant for the clip (minimising the mean error: a 0.5° grid refined to 0.01°
  on the closed-form error E(φ)² = |q|² + r² − 2r(q·u cos φ + q·w sin φ), q = elbow − circle
  centre, r = circle radius, u, w the swivel's 0° and 90° directions).

Continuity of the searched swivel: frame-to-frame steps (wrapped to ±180°, only between
consecutive clip frames), with blobcap's swivel zero and, for comparison, with the classic "down"
zero (the middle joint's angle from the torso's −z projected across the limb axis), which is
singular when the limb hangs straight down or points straight up.

The swivel zero is defined in a torso frame (x subject's right, y forward, z up). BVH clips: the
chest joint's orientation, with its axes read from the rest pose (shoulder line, hips → head).
The Vicon markers: a thorax frame, up from mid(XIPH, T10) to mid(STER, T1), forward from T1 to
STER made ⟂ up. This is the data's own torso, not the blobcap pipeline's (which knows only the
head − torso axis and a fixed pan).

Data (under the shared data folder; a missing file is skipped and listed):
  cmu-bvh/14_14.bvh, cmu-bvh/131_01.bvh    cgspeed CMU: Right/LeftShoulder, …Elbow, …Wrist and
                                           …Hip, …Knee, …Ankle; Chest2; 1 unit = 1/0.45 inch
  cmu-karate-bvh/oiduki001.bvh (punches),  ASF names: r/lhumerus, r/lradius, r/lhand and r/lfemur,
  cmu-karate-bvh/frontkick001.bvh (legs)   r/ltibia, r/lfoot; thorax; inches
  upper-limb-c3d/markers.csv               Vicon Nexus CSV, right arm: ACRO_tip, mid(EPICl, EPICm),
                                           mid(STYLr, STYLu), mm; frames with a missing marker skipped
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.errors import ConfigError
from host.body import LIMB_NAMES
from host.ik import IKConfig, measure_swivels, solve_limbs, swivel_zero

CMU_UNIT_M = 0.0254 / 0.45     # cgspeed CMU BVH: 1 unit = 1/0.45 inch (cmu-bvh/SOURCE.md)
INCH_M = 0.0254                # the karate clips are in inches (cmu-karate-bvh/SOURCE.md)

ARMS = ("left_arm", "right_arm")
LEGS = ("left_leg", "right_leg")

# (relative path, label, joint naming scheme, metres per file unit, limbs studied)
BVH_CLIPS: tuple[tuple[str, str, str, float, tuple[str, ...]], ...] = (
    ("cmu-bvh/14_14.bvh", "CMU 14_14", "cgspeed", CMU_UNIT_M, ARMS + LEGS),
    ("cmu-bvh/131_01.bvh", "CMU 131_01", "cgspeed", CMU_UNIT_M, ARMS + LEGS),
    ("cmu-karate-bvh/oiduki001.bvh", "karate oiduki", "asf", INCH_M, ARMS),
    ("cmu-karate-bvh/frontkick001.bvh", "karate frontkick", "asf", INCH_M, LEGS),
)
VICON_CSV = ("upper-limb-c3d/markers.csv", "Vicon upper limb")

_SCHEMES = {
    # root, chest, head, {limb: (root, middle joint, end)}
    "cgspeed": ("Hips", "Chest2", "Head", {
        "left_arm": ("LeftShoulder", "LeftElbow", "LeftWrist"), "right_arm": ("RightShoulder", "RightElbow", "RightWrist"),
        "left_leg": ("LeftHip", "LeftKnee", "LeftAnkle"), "right_leg": ("RightHip", "RightKnee", "RightAnkle")}),
    "asf": ("pelvis", "thorax", "head", {
        "left_arm": ("lhumerus", "lradius", "lhand"), "right_arm": ("rhumerus", "rradius", "rhand"),
        "left_leg": ("lfemur", "ltibia", "lfoot"), "right_leg": ("rfemur", "rtibia", "rfoot")}),
}

JUMP_DEG = 20.0   # a frame-to-frame swivel step above this counts as a jump
DEFINED_MM = 10.0  # the swivel is only defined when the real elbow / knee is this far off the limb axis


@dataclass(frozen=True, eq=False)
class LimbTrack:
    """One real limb. root_m, mid_m, end_m: F×3 metres in the clip's own world axes (shoulder,
    elbow, wrist or hip, knee, ankle); torso_frames: F×3×3 world ← torso (x subject's right,
    y forward, z up); frame_index: F, the clip frame of each row (frames with missing markers are
    left out); rate_hz: the clip's frame rate."""

    clip: str
    limb: str
    root_m: np.ndarray
    mid_m: np.ndarray
    end_m: np.ndarray
    torso_frames: np.ndarray
    frame_index: np.ndarray
    rate_hz: float

    @property
    def limb_index(self) -> int:
        """Index of the limb in LIMB_NAMES."""
        return LIMB_NAMES.index(self.limb)


def _frame_from(right: np.ndarray, up: np.ndarray) -> np.ndarray:
    """…×3×3 frames (columns x right, y forward, z up) from rough right and up vectors."""
    z = up / np.linalg.norm(up, axis=-1, keepdims=True)
    y = np.cross(z, right)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([np.cross(y, z), y, z], axis=-1)


def load_bvh_limbs(path: Path, label: str, scheme: str, unit_m: float,
                   limbs: tuple[str, ...] = ARMS) -> list[LimbTrack]:
    """Limbs of a BVH clip, read with hal.sim.bvh (which only parses the file and runs its FK)."""
    from hal.sim.bvh import BvhClip, forward_kinematics, load_bvh

    clip = load_bvh(path)
    root, chest, head, chains = _SCHEMES[scheme]
    try:
        ix = {n: clip.index(n) for n in (root, chest, head, *(j for c in chains.values() for j in c))}
    except KeyError as exc:
        raise ConfigError(f"BVH file {path}: {exc.args[0]} (expected the {scheme} joint names)") from None
    pos, rot = forward_kinematics(clip)
    rest, _ = forward_kinematics(BvhClip(clip.source, clip.joints, clip.frame_time_s, np.zeros((1, clip.motion.shape[1]))))
    rest = rest[0]
    # The torso axes in the chest joint's own frame: at rest every global rotation is the identity.
    rest_frame = _frame_from(rest[ix[chains["right_arm"][0]]] - rest[ix[chains["left_arm"][0]]], rest[ix[head]] - rest[ix[root]])
    frames = rot[:, ix[chest]] @ rest_frame
    return [LimbTrack(label, limb, *(pos[:, ix[j]] * unit_m for j in chains[limb]), frames,
                      np.arange(clip.frames), 1.0 / clip.frame_time_s) for limb in limbs]


def read_vicon_csv(path: Path) -> tuple[float, dict[str, np.ndarray]]:
    """A Vicon Nexus "Trajectories" CSV: (rate Hz, {marker: F×3 mm, NaN where a cell is empty}).

    Marker names lose their "Subject:" prefix. Layout: "Trajectories", the rate, the names (one
    every 3 columns from column 3), axis labels, units, then one row per frame.
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise ConfigError(f"Vicon CSV {path}: cannot read it ({exc.strerror})") from exc
    if len(rows) < 6 or not rows[0] or rows[0][0].strip() != "Trajectories":
        raise ConfigError(f"Vicon CSV {path}: not a Vicon Nexus 'Trajectories' export")
    try:
        rate = float(rows[1][0])
    except (ValueError, IndexError):
        raise ConfigError(f"Vicon CSV {path}: line 2 should hold the frame rate") from None
    names = {c: n.split(":")[-1].strip() for c, n in enumerate(rows[2]) if n.strip()}
    data = [r for r in rows[5:] if r and r[0].strip()]
    if not names or not data:
        raise ConfigError(f"Vicon CSV {path}: no marker names or no frames")
    table = np.full((len(data), max(max(names) + 3, max(len(r) for r in data))), np.nan)
    for i, r in enumerate(data):
        for j, cell in enumerate(r):
            if cell.strip():
                try:
                    table[i, j] = float(cell)
                except ValueError:
                    raise ConfigError(f"Vicon CSV {path}: line {i + 6}, column {j + 1}: {cell!r} is not a number") from None
    return rate, {n: table[:, c:c + 3] for c, n in names.items()}


def load_vicon_arm(path: Path, label: str = VICON_CSV[1]) -> LimbTrack:
    """The right arm of upper-limb-c3d/markers.csv (metres), frames with every needed marker present."""
    rate, m = read_vicon_csv(path)
    need = ("ACRO_tip", "EPICl", "EPICm", "STYLr", "STYLu", "STER", "T1", "XIPH", "T10")
    missing = [n for n in need if n not in m]
    if missing:
        raise ConfigError(f"Vicon CSV {path}: no marker(s) {', '.join(missing)}")
    ok = np.all([np.isfinite(m[n]).all(axis=1) for n in need], axis=0)
    g = {n: m[n][ok] / 1000.0 for n in need}
    up = 0.5 * (g["STER"] + g["T1"]) - 0.5 * (g["XIPH"] + g["T10"])
    # right = forward × up, for x right, y forward, z up.
    frames = _frame_from(np.cross(g["STER"] - g["T1"], up), up)
    return LimbTrack(label, "right_arm", g["ACRO_tip"], 0.5 * (g["EPICl"] + g["EPICm"]),
                     0.5 * (g["STYLr"] + g["STYLu"]), frames, np.flatnonzero(ok), rate)


def _stats_mm(err_m: np.ndarray) -> dict[str, float]:
    return {"mean_mm": float(np.mean(err_m) * 1e3), "median_mm": float(np.median(err_m) * 1e3),
            "p95_mm": float(np.percentile(err_m, 95) * 1e3), "max_mm": float(np.max(err_m) * 1e3)}


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _swivel_stats(phi: np.ndarray, frame_index: np.ndarray, defined: np.ndarray) -> dict[str, float]:
    """Circular mean, 5–95 % range around it, and frame-to-frame steps of φ, degrees, over the
    frames where φ is defined (a nearly straight limb has its elbow on the axis: any φ fits)."""
    phi, frame_index = phi[defined], frame_index[defined]
    if phi.size == 0:
        phi, frame_index = np.zeros(1), np.zeros(1, dtype=int)
    mean = math.atan2(float(np.mean(np.sin(phi))), float(np.mean(np.cos(phi))))
    rel = _wrap(phi - mean)
    steps = np.degrees(np.abs(_wrap(np.diff(phi))))[np.diff(frame_index) == 1]
    if steps.size == 0:
        steps = np.zeros(1)
    return {"mean_deg": math.degrees(mean), "p5_deg": math.degrees(mean + np.percentile(rel, 5)),
            "p95_deg": math.degrees(mean + np.percentile(rel, 95)),
            "step_median_deg": float(np.median(steps)), "step_p95_deg": float(np.percentile(steps, 95)),
            "step_max_deg": float(steps.max()), "jumps": int(np.sum(steps > JUMP_DEG))}


def study_limb(track: LimbTrack, config: IKConfig = IKConfig()) -> dict:
    """Middle-joint errors with the searched, default and best constant swivels; swivel continuity."""
    limb = track.limb_index
    S, E, W, R = track.root_m, track.mid_m, track.end_m, track.torso_frames
    l1 = float(np.median(np.linalg.norm(E - S, axis=1)))
    l2 = float(np.median(np.linalg.norm(W - E, axis=1)))
    dist = np.linalg.norm(W - S, axis=1)
    phi = measure_swivels(S, E, W, config, frames=R, limb=limb)
    d_root = np.einsum("fji,fj->fi", R, W - S) / np.maximum(dist, 1e-12)[:, None]
    u, w = swivel_zero(d_root, config, limb)
    sense = config.senses[limb]

    def solved(swivels: np.ndarray | float):
        return solve_limbs(S, W, l1, l2, np.broadcast_to(swivels, dist.shape), u, senses=sense, frames=R)

    def errors(swivels: np.ndarray | float) -> np.ndarray:
        return np.linalg.norm(solved(swivels).mids_m - E, axis=1)

    searched = errors(phi)
    default_phi = float(config.swivels[limb])

    # Best constant: the closed-form mean error on a grid, refined around the grid's best.
    sol = solved(0.0)
    lift = sol.angles_rad[:, 3]
    q = np.einsum("fji,fj->fi", R, E - (S + (l1 * np.cos(lift))[:, None] * sol.directions))
    r = l1 * np.sin(lift)
    qq, qu, qw = np.sum(q * q, axis=1), np.sum(q * u, axis=1), np.sum(q * w, axis=1)

    def mean_error(grid: np.ndarray) -> np.ndarray:
        e2 = (qq + r * r)[:, None] - 2 * r[:, None] * (np.outer(qu, np.cos(grid)) + np.outer(qw, np.sin(grid)))
        return np.sqrt(np.maximum(e2, 0.0)).mean(axis=0)

    grid = np.radians(np.arange(-180.0, 180.0, 0.5))
    fine = grid[np.argmin(mean_error(grid))] + np.radians(np.arange(-0.5, 0.505, 0.01))
    best = float(_wrap(fine[np.argmin(mean_error(fine))]))

    # The classic zero for comparison: the torso's −z across the limb axis (same sense of φ).
    down = np.array([0.0, 0.0, -1.0]) - (-d_root[:, 2])[:, None] * d_root
    p = np.einsum("fji,fj->fi", R, E - S)
    phi_down = np.arctan2(sense * np.sum(p * np.cross(d_root, down), axis=1), np.sum(p * down, axis=1))

    offset = p - np.sum(p * d_root, axis=1, keepdims=True) * d_root
    defined = np.linalg.norm(offset, axis=1) >= DEFINED_MM / 1e3

    a, b = S - E, W - E
    interior = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)),
                                            -1.0, 1.0)))
    return {
        "clip": track.clip, "limb": track.limb, "frames": int(len(S)), "rate_hz": float(track.rate_hz),
        "link1_m": l1, "link2_m": l2,
        "link1_std_mm": float(np.std(np.linalg.norm(E - S, axis=1)) * 1e3),
        "link2_std_mm": float(np.std(np.linalg.norm(W - E, axis=1)) * 1e3),
        "beyond_reach_frames": int(np.sum(dist > l1 + l2)),
        "interior_deg": {"min": float(interior.min()), "max": float(interior.max())},
        "searched": _stats_mm(searched),
        "default_constant": {"swivel_deg": math.degrees(default_phi), **_stats_mm(errors(default_phi))},
        "best_constant": {"swivel_deg": math.degrees(best), **_stats_mm(errors(best))},
        "swivel_defined_frames": int(np.sum(defined)),
        "searched_swivel": _swivel_stats(phi, track.frame_index, defined),
        "down_reference_swivel": _swivel_stats(phi_down, track.frame_index, defined),
    }


def default_data_dir() -> Path:
    """BLOBCAP_SHARED_DATA, else the first shared/data found from the current folder upwards (a
    checkout's ../shared/data when run in it). Not the installed package's location: an
    installed blobcap has no checkout beside it."""
    env = os.environ.get("BLOBCAP_SHARED_DATA")
    if env:
        return Path(env)
    here = Path.cwd().resolve()
    for folder in (here, *here.parents):
        if (folder / "shared" / "data").is_dir():
            return folder / "shared" / "data"
    return here.parent / "shared" / "data"


def load_tracks(data_dir: Path) -> tuple[list[LimbTrack], list[str]]:
    """Every limb the study uses that is found under `data_dir`, and the files that are not."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ConfigError(f"real data folder {data_dir} not found (give --data DIR or set BLOBCAP_SHARED_DATA)")
    tracks: list[LimbTrack] = []
    missing: list[str] = []
    for rel, label, scheme, unit, limbs in BVH_CLIPS:
        if (data_dir / rel).is_file():
            tracks += load_bvh_limbs(data_dir / rel, label, scheme, unit, limbs)
        else:
            missing.append(rel)
    if (data_dir / VICON_CSV[0]).is_file():
        tracks.append(load_vicon_arm(data_dir / VICON_CSV[0]))
    else:
        missing.append(VICON_CSV[0])
    return tracks, missing


def run_study(data_dir: Path, config: IKConfig = IKConfig()) -> dict:
    """The study on every clip found under `data_dir`: {"data", "limbs": [...], "missing": [...]}."""
    tracks, missing = load_tracks(data_dir)
    return {"data": str(data_dir), "limbs": [study_limb(t, config) for t in tracks], "missing": missing,
            "jump_deg": JUMP_DEG, "defined_mm": DEFINED_MM}


def format_table(result: dict) -> str:
    """The study as a plain-text table: errors of the elbow / knee in mm, swivels in degrees."""
    def tri(x: dict) -> str:
        return f"{x['mean_mm']:.1f}/{x['median_mm']:.1f}/{x['p95_mm']:.1f}"

    head = (f"{'clip':<16} {'limb':<9} {'frames':>6} {'L1 m':>5} {'L2 m':>5} | {'searched':>16} | "
            f"{'default const':>21} | {'best const':>21} | {'searched φ p5..p95':>18} {'step med/p95/max':>16} "
            f"{'jumps':>5} | {'down-zero φ p5..p95':>19} {'max step':>8} {'jumps':>5}")
    lines = ["elbow / knee error mean/median/p95 mm with each swivel; φ in degrees (+ = outward)", head,
             "-" * len(head)]
    for a in result["limbs"]:
        s, dc, bc = a["searched"], a["default_constant"], a["best_constant"]
        sw, dn = a["searched_swivel"], a["down_reference_swivel"]
        lines.append(
            f"{a['clip']:<16} {a['limb']:<9} {a['frames']:>6} {a['link1_m']:>5.3f} {a['link2_m']:>5.3f} | "
            f"{tri(s):>16} | {dc['swivel_deg']:>4.0f}° {tri(dc):>15} | {bc['swivel_deg']:>4.0f}° {tri(bc):>15} | "
            f"{sw['p5_deg']:>8.0f}..{sw['p95_deg']:<8.0f} "
            f"{sw['step_median_deg']:>4.1f}/{sw['step_p95_deg']:.1f}/{sw['step_max_deg']:<5.1f} {sw['jumps']:>5} | "
            f"{dn['p5_deg']:>9.0f}..{dn['p95_deg']:<8.0f} {dn['step_max_deg']:>8.1f} {dn['jumps']:>5}")
    if result["missing"]:
        lines.append("missing (skipped): " + ", ".join(result["missing"]))
    lines.append(f"data: {result['data']}. Segment lengths: per-clip medians; legs are hip → ankle. Swivel "
                 f"statistics over the frames whose real elbow / knee is ≥ {result['defined_mm']:.0f} mm off the limb "
                 f"axis; steps are frame to frame (100–120 Hz), a jump is a step > {result['jump_deg']:.0f}°. "
                 "down-zero: the same swivel measured from the torso's −z (singular along ±z).")
    return "\n".join(lines)

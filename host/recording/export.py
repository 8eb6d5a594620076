# SPDX-License-Identifier: MIT
"""Exporting the pose stream: BVH (the skeleton's motion), CSV, TRC and C3D (blobs and joints), MP4 (the view).

Each exporter is a plain writer (`BvhWriter`, `CsvWriter`, `host.recording.trc.TrcWriter`,
`host.recording.c3d.C3dWriter`, `VideoWriter`: ``write(pose)``,
``flush()``, ``close()``). As pose sinks of `host.loop.run` they are wrapped in a `BackgroundSink`,
which hands poses to a thread through a queue so the real-time loop never waits on the disk
(live: a full queue drops the pose and counts it; offline export: it waits). `exporting` opens the
ones asked for and closes them.

BVH conventions
---------------
* The hierarchy is the body model's (`host.body`) with the subject's segment lengths (`BodyDims`),
  rooted at the torso centroid: ``torso`` (ROOT: Xposition Yposition Zposition, then rotations),
  ``neck`` → End Site at the head centre; per arm ``*_shoulder`` → ``*_elbow`` → ``*_wrist`` →
  End Site at the hand centre; per leg ``*_hip`` → ``*_knee`` → ``*_ankle`` → End Site at the foot
  centre. Each joint is named after the `host.body.JOINT_NAMES` point it sits at and rotates the
  part that starts there (shoulder: upper arm; elbow: forearm; wrist: hand; neck: head; hip:
  thigh; knee: shin; ankle: foot). `BVH_POINTS` lists the 19 nodes (joints and end sites) in file
  order as JOINT_NAMES points, so a reader's node positions map onto ``IKResult.joints_m``.
* OFFSETs are the rest pose's (every angle 0: upright, facing forward, arms hanging), from
  `forward_kinematics` of `Pose.rest` with the subject's `BodyDims`.
* Every joint has three rotation channels, ``Zrotation Xrotation Yrotation``, degrees, intrinsic:
  local = Rz·Rx·Ry (the usual BVH reading, Blender's and pybvh's too). A local rotation is the
  part's frame relative to its parent part's, from the FK's part frames; joints the model keeps
  rigid (neck, wrists) always read 0, the knees and elbows only turn about X (the model's hinge),
  the ankles carry the flat foot's turn off the shin.
* Axes and units: **Y-up, metres**, the usual BVH orientation. A world point (x, y, z) (blobcap:
  z up, `DESIGN.md` §3) is written as (x, z, −y): the file's X is the world's x, Y the world's z
  (up), Z the world's −y. Blender's BVH import with its defaults (forward −Z, up Y, scale 1) maps
  that back onto the world exactly: Blender's x, y, z are blobcap's. Rotations are converted the
  same way (C·R·Cᵀ).
* MOTION: one line per frame at the capture rate, ``Frame Time`` = 1 / fps. Frames follow the
  capture times: a frame lost on the way (no pose for an instant) repeats the previous line, so
  the file's clock stays the capture clock (gaps longer than `max_fill_s` are not filled); the
  file starts at the first solved pose; later poses without a body (IK not solved) hold the last
  body. The ``Frames:`` count is rewritten after every batch, so a file cut short by a crash
  still reads.

CSV columns
-----------
One header row, then one row per pose::

    index, seq, t_capture_ns, t_solved_ns, complete, n_cameras,
    blob_<b>_x_m, blob_<b>_y_m, blob_<b>_z_m, blob_<b>_fused      for b in BLOB_NAMES (6)
    joint_<j>_x_m, joint_<j>_y_m, joint_<j>_z_m                   for j in JOINT_NAMES (19)

World frame (z up), metres; times host CLOCK_MONOTONIC ns; ``complete`` and ``*_fused`` are 0/1
(fused: the blob was fused this frame, else held from an earlier one). Floats are written with
``repr``, so they read back bit-identical; a blob never fused yet, or a pose without a body
(joints), has empty cells.

TRC and C3D: the six blobs and the 19 joints as markers, for OpenSim and Pose2Sim, in OpenSim's
Y-up frame ((X, Y, Z) = (y, z, x) of the world); gaps where a blob was not fused or the body not
solved. Their conventions are in `host.recording.trc` and `host.recording.c3d`.

MP4: each pose drawn by the renderer (`host.space.render`: the avatar, the pitch, the rig's cameras, the
ball that `host.space.scene` moves with the feet at the capture times), written with OpenCV's ``mp4v``
codec at the capture rate, one video frame per pose.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, TextIO

import numpy as np

from hal.errors import ConfigError, NotSupported
from host.sinks import BLOCK, DROP_NEW, BackgroundSink
from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES, PART_NAMES, BodyDims, Pose, forward_kinematics, torso_rotation
from host.loop import PipelineConfig, PoseFrame

__all__ = ["BVH_JOINTS", "BVH_POINTS", "BVH_CHANNEL_ORDER", "Z_UP_TO_BVH", "CSV_COLUMNS", "BvhWriter", "CsvWriter",
           "VideoWriter", "BackgroundSink", "ExportPaths", "exporting", "euler_zxy_deg", "require_video",
           "video_renderer"]

logger = logging.getLogger(__name__)

# (joint name = the JOINT_NAMES point it sits at, the PART_NAMES part it rotates, parent joint,
#  End Site point or None), depth-first in file order.
BVH_JOINTS: tuple[tuple[str, str, str | None, str | None], ...] = (
    ("torso", "torso", None, None),
    ("neck", "head", "torso", "head"),
    ("left_shoulder", "left_upper_arm", "torso", None),
    ("left_elbow", "left_forearm", "left_shoulder", None),
    ("left_wrist", "left_hand", "left_elbow", "left_hand"),
    ("right_shoulder", "right_upper_arm", "torso", None),
    ("right_elbow", "right_forearm", "right_shoulder", None),
    ("right_wrist", "right_hand", "right_elbow", "right_hand"),
    ("left_hip", "left_thigh", "torso", None),
    ("left_knee", "left_shin", "left_hip", None),
    ("left_ankle", "left_foot", "left_knee", "left_foot"),
    ("right_hip", "right_thigh", "torso", None),
    ("right_knee", "right_shin", "right_hip", None),
    ("right_ankle", "right_foot", "right_knee", "right_foot"),
)

BVH_POINTS: tuple[str, ...] = tuple(p for name, _, _, end in BVH_JOINTS for p in ((name, end) if end else (name,)))
"""The file's nodes (joints, then each End Site after its joint) as JOINT_NAMES points, in order."""

BVH_CHANNEL_ORDER = "ZXY"

Z_UP_TO_BVH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""3×3: world (z up) -> the file's axes (y up): (x, y, z) -> (x, z, −y). A proper rotation."""

assert sorted(BVH_POINTS) == sorted(JOINT_NAMES)

_PART = {name: i for i, name in enumerate(PART_NAMES)}
_JOINT = {name: i for i, name in enumerate(JOINT_NAMES)}
_BY_NAME = {j[0]: j for j in BVH_JOINTS}


def euler_zxy_deg(r: np.ndarray) -> tuple[float, float, float]:
    """3×3 rotation -> (z, x, y) degrees with r = Rz(z)·Rx(x)·Ry(y) (intrinsic ZXY).

    At the gimbal lock (x = ±90°) y is set to 0 and z takes the whole turn, so the angles still
    rebuild `r` exactly (only interpolating between such frames is ambiguous).
    """
    cx = math.hypot(float(r[0, 1]), float(r[1, 1]))
    x = math.atan2(float(r[2, 1]), cx)
    if cx > 1e-9:
        z = math.atan2(-float(r[0, 1]), float(r[1, 1]))
        y = math.atan2(-float(r[2, 0]), float(r[2, 2]))
    else:
        z = math.atan2(float(r[1, 0]), float(r[0, 0]))
        y = 0.0
    return math.degrees(z), math.degrees(x), math.degrees(y)


def _offsets_m(dims: BodyDims) -> dict[str, np.ndarray]:
    """Rest-pose offset of every node (joint or End Site point) from its parent, file axes, m."""
    rest = forward_kinematics(Pose.rest((0.0, 0.0, 0.0)), dims)
    out = {}
    for name, part, parent, end in BVH_JOINTS:
        if parent is not None:
            frame = rest.part_frames[_PART[_BY_NAME[parent][1]]]
            out[name] = Z_UP_TO_BVH @ frame.T @ (rest.joints_m[_JOINT[name]] - rest.joints_m[_JOINT[parent]])
        else:
            out[name] = np.zeros(3)
        if end is not None:
            frame = rest.part_frames[_PART[part]]
            out["end:" + name] = Z_UP_TO_BVH @ frame.T @ (rest.joints_m[_JOINT[end]] - rest.joints_m[_JOINT[name]])
    return out


def bvh_hierarchy(dims: BodyDims, fps: float) -> tuple[str, str]:
    """The HIERARCHY section, and the MOTION header up to the ``Frames:`` line's value."""
    off = _offsets_m(dims)
    lines = ["HIERARCHY"]
    children: dict[str | None, list[str]] = {}
    for name, _, parent, _ in BVH_JOINTS:
        children.setdefault(parent, []).append(name)
    rot = "Zrotation Xrotation Yrotation"

    def emit(name: str, depth: int) -> None:
        pad = "\t" * depth
        kind = "ROOT" if depth == 0 else "JOINT"
        lines.append(f"{pad}{kind} {name}")
        lines.append(pad + "{")
        o = off[name]
        lines.append(f"{pad}\tOFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        channels = f"6 Xposition Yposition Zposition {rot}" if depth == 0 else f"3 {rot}"
        lines.append(f"{pad}\tCHANNELS {channels}")
        for child in children.get(name, []):
            emit(child, depth + 1)
        end = _BY_NAME[name][3]
        if end is not None:
            e = off["end:" + name]
            lines.extend([f"{pad}\tEnd Site", pad + "\t{", f"{pad}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}",
                          pad + "\t}"])
        lines.append(pad + "}")

    emit("torso", 0)
    return "\n".join(lines) + "\n", "MOTION\nFrames: "


def bvh_frame(pose: Pose, dims: BodyDims) -> list[float]:
    """One MOTION line's values for `pose`: root position (m, file axes), then (z, x, y) degrees
    per joint in BVH_JOINTS order."""
    fk = forward_kinematics(pose, dims)
    frames = fk.part_frames
    c = Z_UP_TO_BVH
    values = list(c @ fk.joints_m[_JOINT["torso"]])
    for name, part, parent, _ in BVH_JOINTS:
        r = frames[_PART[part]]
        if parent is not None:
            r = frames[_PART[_BY_NAME[parent][1]]].T @ r
        values.extend(euler_zxy_deg(c @ r @ c.T))
    return values


_FRAMES_WIDTH = 12   # the Frames: value is padded to this, so it can be rewritten in place


class BvhWriter:
    """Streams poses into a BVH file (module docstring: conventions). stream: binary, seekable,
    at its start. dims: the subject's. fps: the capture rate. max_fill_s: longest gap filled."""

    def __init__(self, stream: BinaryIO, dims: BodyDims, fps: float, *, max_fill_s: float = 60.0) -> None:
        self.stream = stream
        self.dims = dims
        self.fps = float(fps)
        self.period_ns = round(1e9 / self.fps)
        self.max_fill = round(max_fill_s * self.fps)
        self.frames = 0
        self.filled = 0
        self._t0_ns: int | None = None
        self._last_k = -1
        self._last_line: bytes | None = None
        hierarchy, motion = bvh_hierarchy(dims, fps)
        stream.write((hierarchy + motion).encode("ascii"))
        self._count_at = stream.tell()
        stream.write(f"{0:<{_FRAMES_WIDTH}d}\nFrame Time: {1.0 / self.fps:.9f}\n".encode("ascii"))
        self._patched = 0

    def _on_skeleton(self, ik) -> Pose:
        """The pose on this file's skeleton. The host measures where the subject's torso blob sits
        on the trunk (`host.subject`) after the header is written; that moves the blob along the
        trunk against the joints, not the joints against each other, so the root (this file's
        torso) is put where the skeleton's torso is, and every other joint lands where the pose
        stream has it."""
        used = ik.dims
        if used is None:
            return ik.pose
        shift = (used.neck_m + used.head_m) - (self.dims.neck_m + self.dims.head_m)
        if abs(shift) < 1e-12:
            return ik.pose
        p = ik.pose
        axis = torso_rotation(p.torso_rad)[:, 2]
        return Pose.trusted(p.translation_m + shift * axis, p.torso_rad, p.limbs_rad)

    def write(self, pose: PoseFrame) -> None:
        if pose.ik is None and self._last_line is None:
            return  # the file starts at the first body
        if self._t0_ns is None:
            self._t0_ns = pose.t_capture_ns
        k = round((pose.t_capture_ns - self._t0_ns) / self.period_ns)
        if k <= self._last_k:
            return  # an instant already written (a second group for it): keep the first
        line = self._last_line if pose.ik is None else (
            " ".join(f"{v:.6f}" for v in bvh_frame(self._on_skeleton(pose.ik), self.dims)) + "\n").encode("ascii")
        gap = k - self._last_k - 1
        if self._last_line is not None and 0 < gap <= self.max_fill:
            self.stream.write(self._last_line * gap)
            self.frames += gap
            self.filled += gap
        self.stream.write(line)
        self.frames += 1
        self._last_k = k
        self._last_line = line

    def flush(self) -> None:
        if self.frames != self._patched:
            end = self.stream.tell()
            self.stream.seek(self._count_at)
            self.stream.write(f"{self.frames:<{_FRAMES_WIDTH}d}".encode("ascii"))
            self.stream.seek(end)
            self._patched = self.frames
        self.stream.flush()

    def close(self) -> None:
        self.flush()
        if self.frames == 0:
            logger.warning("BVH export: no pose had a body; the file has no frames")
        self.stream.close()


CSV_COLUMNS: tuple[str, ...] = (
    ("index", "seq", "t_capture_ns", "t_solved_ns", "complete", "n_cameras")
    + tuple(f"blob_{b}_{k}" for b in BLOB_NAMES for k in ("x_m", "y_m", "z_m", "fused"))
    + tuple(f"joint_{j}_{a}_m" for j in JOINT_NAMES for a in "xyz"))


def _num(v: float) -> str:
    v = float(v)
    return repr(v) if math.isfinite(v) else ""


class CsvWriter:
    """Streams poses into a CSV file (module docstring: columns). stream: text, newline=""."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self._csv = csv.writer(stream)
        self._csv.writerow(CSV_COLUMNS)
        self.rows = 0

    def write(self, pose: PoseFrame) -> None:
        row: list[Any] = [pose.index, pose.seq, pose.t_capture_ns, pose.t_solved_ns, int(pose.complete),
                          len(pose.cameras)]
        # The tracked blobs (what the body is solved from: a prediction where fusion had none);
        # the flag says whether fusion itself had the blob this frame.
        pts, valid = pose.blobs_m, pose.fused.valid
        for b in range(len(BLOB_NAMES)):
            row += [_num(pts[b, 0]), _num(pts[b, 1]), _num(pts[b, 2]), int(bool(valid[b]))]
        if pose.ik is None:
            row += [""] * (3 * len(JOINT_NAMES))
        else:
            row += [_num(v) for v in pose.ik.joints_m.reshape(-1)]
        self._csv.writerow(row)
        self.rows += 1

    def flush(self) -> None:
        self.stream.flush()

    def close(self) -> None:
        self.stream.close()


class VideoWriter:
    """Streams rendered poses into an MP4 (OpenCV ``mp4v``). draw: pose -> H×W×3 uint8 BGR image;
    the first image's size is the video's (later ones are resized to it)."""

    def __init__(self, path: Path, fps: float, draw: Callable[[PoseFrame], np.ndarray]) -> None:
        self.path = Path(path)
        self.fps = float(fps)
        self.draw = draw
        self.frames = 0
        self._writer: Any = None
        self._size: tuple[int, int] | None = None

    def write(self, pose: PoseFrame) -> None:
        import cv2

        image = np.asarray(self.draw(pose))
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if self._writer is None:
            h, w = image.shape[:2]
            self._size = (w, h)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self._writer.isOpened():
                self._writer = None
                raise ConfigError(f"video {self.path}: OpenCV cannot write an mp4v file there")
        elif image.shape[1::-1] != self._size:
            image = cv2.resize(image, self._size)
        self._writer.write(np.ascontiguousarray(image, dtype=np.uint8))
        self.frames += 1

    def flush(self) -> None:
        pass  # OpenCV's writer has no flush; the file is complete at close

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


@dataclass(frozen=True)
class ExportPaths:
    """Which exports to write (None: not that one)."""

    bvh: Path | None = None
    csv: Path | None = None
    video: Path | None = None
    trc: Path | None = None
    c3d: Path | None = None
    rrd: Path | None = None

    def __bool__(self) -> bool:
        return any(p is not None for p in (self.bvh, self.csv, self.video, self.trc, self.c3d, self.rrd))


def _render_modules() -> tuple[Any, Any]:
    """host.space.render and host.space.scene, or NotSupported while the renderer is not there yet."""
    try:
        from host.space import render
        from host.space import scene
    except ImportError as exc:
        raise NotSupported("--video: the renderer (host/space/render.py) is not available yet; use --bvh or --csv") from exc
    needed = [(render, "Renderer"), (render, "render_pose"), (render, "Hud"), (scene, "SceneConfig"),
              (scene, "SceneState"), (scene, "step"), (scene, "feet_of")]
    missing = [f"{m.__name__}.{n}" for m, n in needed if not hasattr(m, n)]
    if missing:
        raise NotSupported(f"--video: the renderer is not available yet (no {', '.join(missing)}); use --bvh or --csv")
    return render, scene


def require_video() -> None:
    """Raise NotSupported now if --video cannot work (before a long set-up)."""
    _render_modules()


def video_renderer(rig: Any, config: PipelineConfig, dims: BodyDims | None = None
                   ) -> Callable[[PoseFrame], np.ndarray]:
    """A pose -> frame function for the video: the renderer's view (`host.space.render`, with the rig's
    frusta) of the avatar and the ball, the ball driven by the poses' feet through `host.space.scene`
    at their capture times, as live. Stateful (the scene), so one per video and one thread."""
    render, scene = _render_modules()
    dims = dims or BodyDims.from_height(config.height_m)
    renderer = render.Renderer(rig=rig, dims=dims)
    scene_config = scene.SceneConfig()
    state = [scene.SceneState.initial(scene_config)]

    def draw(pose: PoseFrame) -> np.ndarray:
        ik = pose.ik
        feet = scene.feet_of(ik.joints_m) if ik is not None else None
        state[0], _events = scene.step(state[0], feet, pose.t_capture_ns / 1e9, scene_config)
        hud = render.Hud(latency_ms=pose.latency_ns / 1e6, pose=pose.index)
        return render.render_pose(ik.pose if ik is not None else None, dims, state[0], hud, renderer=renderer)

    return draw


def _open(path: Path, mode: str, what: str, **kwargs: Any) -> Any:
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        return open(path, mode, **kwargs)
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot write it ({exc.strerror or exc})") from exc


@contextlib.contextmanager
def exporting(paths: ExportPaths, config: PipelineConfig, rig: Any = None, *, block: bool = False,
              dims: BodyDims | None = None) -> Iterator[list[BackgroundSink]]:
    """The pose sinks for `paths` while the block runs; closed (files completed) at its end.
    config: the host's (the subject's height, the capture rate). rig: for the video's renderer.
    block: offline, a full queue waits for its file (`host.sinks.BLOCK`); live (False) the newest
    pose is dropped and counted instead (`DROP_NEW`). dims: the skeleton the files are
    written with (the pipeline's model; default: from the config's height)."""
    fps = config.receiver.fps
    dims = dims or BodyDims.from_height(config.height_m)
    policy = BLOCK if block else DROP_NEW
    sinks: list[BackgroundSink] = []
    with contextlib.ExitStack() as stack:
        draw = video_renderer(rig, config, dims) if paths.video is not None else None  # fail before any file

        def add(sink: BackgroundSink) -> None:
            sinks.append(sink)
            stack.callback(sink.close)   # closed in reverse order, also when a later one fails to open

        if paths.bvh is not None:
            writer = BvhWriter(_open(paths.bvh, "w+b", "BVH file"), dims, fps)
            add(BackgroundSink(writer, "BVH", policy=policy))
        if paths.csv is not None:
            add(BackgroundSink(CsvWriter(_open(paths.csv, "w", "CSV file", newline="", encoding="utf-8")), "CSV",
                               policy=policy))
        if paths.trc is not None:
            from host.recording.trc import TrcWriter

            writer = TrcWriter(_open(paths.trc, "w+b", "TRC file"), fps, name=Path(paths.trc).name)
            add(BackgroundSink(writer, "TRC", policy=policy))
        if paths.c3d is not None:
            from host.recording.c3d import C3dWriter

            add(BackgroundSink(C3dWriter(_open(paths.c3d, "w+b", "C3D file"), fps), "C3D", policy=policy))
        if paths.rrd is not None:
            from host.stream.rerunlog import RerunWriter, load_rerun

            rr = load_rerun()                              # without rerun-sdk: say so before making a file
            _open(paths.rrd, "wb", "Rerun file").close()   # fail now on an unwritable path
            add(BackgroundSink(RerunWriter(rr, str(paths.rrd), rig), "Rerun", policy=policy))
        if draw is not None:
            _open(paths.video, "wb", "video").close()  # fail now on an unwritable path
            add(BackgroundSink(VideoWriter(paths.video, fps, draw), "video", policy=policy, depth=64))
        yield sinks

# SPDX-License-Identifier: MIT
"""`blobcap-host process`: every frame of recorded takes, offline and deterministically, into poses.

The live path drops frames by design (the newest frame wins); this is the offline path, which
uses every one. Two stages:

1. **Edge workers.** One ``blobcap-edge run`` process per camera, as `host.demo.edges` starts them
   (parent-death signal, a log file each), on ``replay://TAKE?rate=max`` (every frame, never
   sleeping, stamped with its recorded instant) sending to ``file://CAM.bclog`` (every datagram
   appended to a packet log: `hal.link`). At most `ProcessConfig.jobs` run at a time; each
   camera's take is processed start to end by one worker, because the 2-D tracker carries state
   from frame to frame. So the packets, and everything after them, cannot depend on the core
   count or the scheduling. Progress is the blob packets counted in the logs as they grow.
2. **Host fusion.** Every camera's datagrams, merged in capture-time order (ties by camera id,
   then the log's own order), are handed to a real `host.receiver.Receiver` on a
   `hal.clock.FakeClock`, each at its capture instant as its arrival time, and the groups it
   emits go through the same `host.loop.Pipeline` as live. At the end a poll one second later
   emits whatever is still open. Since the receiver sees only these calls, ``record`` (a
   `host.recording.record.Recorder` tap on it) gives a recording that ``blobcap-host replay`` turns into
   the same poses, bit for bit.

Time. A take's frames are instants on its ``timeline`` (`hal.take`): takes of one timeline were
recorded on one clock and are grouped as recorded. Takes of different timelines (several PCs
recorded without ``--sync``) are aligned by their first frames, with a warning: the receiver gets
a constant clock offset per camera (kept in a recording's host.toml), so the packets themselves
stay as the edge sent them. The poses' instants are on the timeline of the lowest camera id.

Camera ids are rig indices: the edge config's ``camera_id``, else the take's ``camera_index``
(sim takes), else the camera's position in the list.

The result (`ProcessResult.report`): poses, frames per camera against the take's frame count,
groups complete or not, wall time, frames/s overall and per stage (workers: their start-up, the
agents' own per-stage medians; host: fusion), and when every take has ground truth (sim takes)
the 3-D blob errors against it: a pose is scored against the truth of the frame its group's
reference camera (the one whose packet opened the group) captured.

`host.bench.process` makes simulated takes and times `process` on them (`blobcap-host bench
--process`).
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import os
import re
import shutil
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hal import tomlw, wire
from hal.calibration import Rig
from hal.clock import FakeClock
from hal.errors import ConfigError, DeviceError, WireError
from hal.packetlog import HEADER_SIZE, Datagram, iter_records, read_log, record_size
from hal.take import TRUTH, Take
from hal.url import build
from host.demo.edges import EdgeProcesses, EdgeStep, tail
from host.recording.export import ExportPaths
from host.loop import PipelineConfig, PoseFrame
from host.receiver import Group, Receiver
from host.recording.record import LOG_NAME, NoLink

__all__ = ["CameraTake", "ProcessConfig", "ProcessResult", "process", "rig_from_takes", "format_report"]

logger = logging.getLogger(__name__)

_POLL_S = 0.05          # how often the worker loop looks at the children, their logs and `stop`
_END_POLL_NS = 1_000_000_000  # the last poll, this long after the last capture: every group is out
_TAIL_LINES = 3         # lines of a failed worker's log in its error
_RATE_TOLERANCE = 1e-3  # takes whose nominal rates differ by more than this (relative) disagree
# The agent's final summary line (edge.agent.AgentStats.summary): per-stage medians, ms.
_SUMMARY = re.compile(r"median ms: wait ([-+\w.]+), resize ([-+\w.]+), 2dpm ([-+\w.]+), send ([-+\w.]+)")


# -- configuration ------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraTake:
    """One camera's input: a take directory (`hal.take`) and the edge config that processes it
    (``background``, ``colours``, ``processing_size``, ``[tracker]``, ...; the worker is given
    the take as its camera, its packet log as its host and the camera's rig index as its id)."""

    take: Path
    edge_config: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "take", Path(self.take))
        object.__setattr__(self, "edge_config", Path(self.edge_config))


@dataclass(frozen=True)
class ProcessConfig:
    """How takes are processed.

    host: grouping, fusion and IK (`PipelineConfig`; only the estimator that drives the body runs
    unless ``compare``). fps: the grouping period's rate; None: the takes' nominal rate (they
    must agree). jobs: edge workers at once; None: ``os.cpu_count()``. workdir: where the
    workers' logs and packet logs go (kept); None: a temporary folder, removed at the end.
    record: also write a host recording there (for ``blobcap-host replay``). export: BVH / CSV /
    MP4 files of the poses. keep_poses: return every `PoseFrame` (memory: a few kB each).
    variants: other host configurations to fuse the same packets with, for comparisons (their
    poses in `ProcessResult.variant_poses`, in order; nothing is exported or recorded for them).
    renames: the host applies to each camera's packets the renames it would have told a live edge
    (`PipelineConfig.renames`), so the poses are the live system's; False: the edges' labels as
    recorded, every crossing left for the host to find anew each frame.
    """

    host: PipelineConfig = field(default_factory=lambda: PipelineConfig(compare=False))
    fps: float | None = None
    jobs: int | None = None
    workdir: Path | None = None
    record: Path | None = None
    export: ExportPaths = field(default_factory=ExportPaths)
    keep_poses: bool = False
    variants: tuple[PipelineConfig, ...] = ()
    renames: bool = True

    def __post_init__(self) -> None:
        if self.jobs is not None and (isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1):
            raise ValueError(f"jobs must be a whole number >= 1 (or None for one per core), not {self.jobs!r}")
        if self.fps is not None and not 0 < self.fps <= 10_000:
            raise ValueError(f"fps must be a frame rate in (0, 10000] (or None for the takes'), not {self.fps!r}")

    @property
    def workers(self) -> int:
        return self.jobs if self.jobs is not None else max(1, os.cpu_count() or 1)


@dataclass(frozen=True, eq=False)
class ProcessResult:
    """report: the figures (module docstring; `format_report` prints them). poses: every pose
    when `ProcessConfig.keep_poses`, else empty."""

    report: dict[str, Any]
    poses: tuple[PoseFrame, ...] = ()
    variant_poses: tuple[tuple[PoseFrame, ...], ...] = ()


# -- the cameras, resolved ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Camera:
    """One camera as processed: its id, its take (opened) and config, its worker's files."""

    camera_id: int
    source: CameraTake
    take: Take
    log: Path         # the worker's stdout and stderr
    packets: Path     # the worker's packet log (file:// link)

    @property
    def frames(self) -> int:
        return len(self.take)

    @property
    def first_ns(self) -> int:
        return int(self.take.recorded_ns[0])


def _edge_config_keys(path: Path) -> dict[str, Any]:
    """The keys of an edge config this side needs to check before starting anything.

    The host never imports `edge` (DESIGN.md §2): the worker parses the file in full and names
    anything else wrong with it; this only reads the camera id and checks the models are there.
    """
    data = tomlw.load_file(path, "edge config", "give each take's edge TOML (background, colours, [tracker] "
                                                "view_deg; example: deploy/edge/edge-sim0.toml)")
    commands = {"background": "blobcap-edge background capture --camera URL --out FILE",
                "colours": "blobcap-edge colours learn ... --out FILE"}
    for key, command in commands.items():
        value = data.get(key)
        if not isinstance(value, str) or not value:
            raise ConfigError(f"edge config {path}: no {key} = FILE; add the camera's model (made by: {command})")
        model = path.parent / Path(value).expanduser()  # relative to the config, as the edge reads it
        if not model.is_file():
            raise ConfigError(f"edge config {path}: {key} {model} not found; make it with: {command}")
    camera_id = data.get("camera_id")
    if camera_id is not None and (isinstance(camera_id, bool) or not isinstance(camera_id, int)):
        raise ConfigError(f"edge config {path}: camera_id = {camera_id!r} is not an integer (the camera's rig index)")
    return data


def _open_take(path: Path) -> Take:
    take = Take(path)   # ConfigError naming the take and what is wrong with it
    if len(take) == 0:
        raise ConfigError(f"take {path}: holds no frames; record it again")
    return take


def _resolve(cameras: Sequence[CameraTake], rig: Rig, work: Path) -> list[_Camera]:
    """The cameras with their ids (module docstring), in id order. Raises ConfigError."""
    if not cameras:
        raise ConfigError("process: no takes; give one take and its edge config per camera")
    out: list[_Camera] = []
    seen: dict[int, Path] = {}
    for position, cam in enumerate(cameras):
        keys = _edge_config_keys(cam.edge_config)
        take = _open_take(cam.take)
        if keys.get("camera_id") is not None:
            cid, why = int(keys["camera_id"]), f"camera_id in {cam.edge_config}"
        elif take.info.camera_index is not None:
            cid, why = int(take.info.camera_index), f"camera_index of take {cam.take}"
        else:
            cid, why = position, f"position {position} on the command line"
        if not 0 <= cid < len(rig):
            raise ConfigError(f"take {cam.take}: camera id {cid} ({why}) is not a camera of the rig, which has "
                              f"{len(rig)} (0-{len(rig) - 1}); set camera_id in {cam.edge_config}")
        if cid in seen:
            raise ConfigError(f"takes {seen[cid]} and {cam.take} are both camera {cid}; set each edge config's "
                              f"camera_id to its camera's rig index")
        seen[cid] = cam.take
        out.append(_Camera(cid, cam, take, work / f"edge_{cid}.log", work / f"edge_{cid}.bclog"))
    return sorted(out, key=lambda c: c.camera_id)


def _frame_rate(cams: Sequence[_Camera], fps: float | None) -> float:
    if fps is not None:
        return float(fps)
    rates = {c.camera_id: c.take.fps for c in cams}
    first = next(iter(rates.values()))
    if not first > 0 or any(abs(r - first) > _RATE_TOLERANCE * first for r in rates.values()):
        listed = ", ".join(f"camera {c} {r:g} fps" for c, r in rates.items())
        raise ConfigError(f"takes: their frame rates differ ({listed}); give the rate to group by (--fps)")
    return float(first)


def _offsets(cams: Sequence[_Camera]) -> dict[int, int]:
    """Per camera, ns added to its recorded instants: 0 on the reference timeline (the lowest
    camera id's); other timelines' first frames are moved onto the reference's first frame."""
    firsts: dict[str, int] = {}
    members: dict[str, list[int]] = {}
    for c in cams:
        firsts[c.take.timeline] = min(firsts.get(c.take.timeline, c.first_ns), c.first_ns)
        members.setdefault(c.take.timeline, []).append(c.camera_id)
    reference = cams[0].take.timeline
    if len(firsts) > 1:
        listed = "; ".join(f"{name}: cameras {', '.join(map(str, ids))}" for name, ids in members.items())
        logger.warning("the takes were recorded on %d different clocks (%s): aligned by their first frames only; "
                       "record with blobcap-edge record --sync to put them on one timeline", len(firsts), listed)
    return {c.camera_id: firsts[reference] - firsts[c.take.timeline] for c in cams}


def rig_from_takes(takes: Sequence[Path]) -> Rig:
    """The rig a sim take carries (its rig.toml), the same for all; ConfigError when none has one."""
    for path in takes:
        take = _open_take(Path(path))
        if take.rig is not None:
            return take.rig
    raise ConfigError("takes: none holds a rig.toml (only sim:// takes do); give the rig calibration (--rig FILE)")


# -- stage 1: the edge workers -------------------------------------------------------------------


class _LogCounter:
    """Counts the blob packets in a packet log while its writer appends to it (progress).

    Reads only what was added since the last call; a record still being written is read next time.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = HEADER_SIZE
        self.packets = 0

    def update(self) -> int:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return self.packets     # not created yet
        used = 0
        try:
            for record in iter_records(io.BytesIO(data)):
                used += record_size(record)
                if isinstance(record, Datagram):
                    self.packets += wire.peek_type(record.data) == wire.MSG_BLOBS
        except WireError:
            pass                    # a damaged log: read_log names it at the end
        self.offset += used
        return self.packets


@dataclass
class _Worker:
    """One running (or finished) worker's bookkeeping."""

    cam: _Camera
    step: EdgeStep
    counter: _LogCounter
    proc: Any = None
    t_start_ns: int = 0
    t_end_ns: int = 0


def _worker_step(cam: _Camera) -> EdgeStep:
    # rate=max: every frame, at its recorded instant; labels=0: 2DPM never looks at them.
    take_url = build("replay", urllib.parse.quote(str(cam.source.take.resolve())), rate="max", labels=False)
    link_url = build("file", urllib.parse.quote(str(cam.packets.resolve())))
    return EdgeStep(("run", "--config", str(cam.source.edge_config), "--camera", take_url,
                     "--camera-id", str(cam.camera_id), "--host", link_url), cam.log,
                    f"camera {cam.camera_id} (take {cam.source.take}): blobcap-edge run")


def _run_workers(workers: Sequence[_Worker], jobs: int, stop: threading.Event, total: int,
                 progress: Callable[[int, int], None] | None, keep_logs: bool) -> bool:
    """Run every worker, `jobs` at a time, in camera order. True when all finished; False when
    `stop` was set (every child is stopped and reaped either way). A worker that fails raises
    DeviceError naming its camera, its take and the tail of its log."""
    pending = list(workers)
    running: list[_Worker] = []
    reported = -1
    with EdgeProcesses() as edges:   # leaving the block stops and reaps whatever still runs
        while pending or running:
            if stop.is_set():
                return False
            while pending and len(running) < jobs:
                w = pending.pop(0)
                # A log left by an earlier run in the same workdir would be counted before the
                # worker truncates it.
                w.cam.packets.unlink(missing_ok=True)
                w.t_start_ns = time.monotonic_ns()
                w.proc = edges.start(w.step)
                running.append(w)
            for w in list(running):
                rc = w.proc.poll()
                w.counter.update()
                if rc is None:
                    continue
                w.t_end_ns = time.monotonic_ns()
                w.counter.update()
                running.remove(w)
                if rc != 0:
                    if stop.is_set():   # Ctrl-C reaches the children too: they stopped, not failed
                        return False
                    where = f" (log: {w.step.log})" if keep_logs else ""
                    raise DeviceError(f"{w.step.what} failed (exit {rc}): {tail(w.step.log, _TAIL_LINES)}{where}")
            done = sum(w.counter.packets for w in workers)
            if progress is not None and done != reported:
                progress(done, total)
                reported = done
            if running:
                stop.wait(_POLL_S)
    return True


def _agent_stages_ms(log: Path) -> dict[str, float]:
    """The agent's own per-stage medians (ms) from its final summary line; {} if it has none."""
    try:
        found = _SUMMARY.findall(log.read_text(errors="replace"))
    except OSError:
        return {}
    if not found:
        return {}
    values = []
    for text in found[-1]:
        try:
            values.append(float(text))
        except ValueError:
            values.append(math.nan)
    return dict(zip(("wait", "resize", "2dpm", "send"), values))


# -- stage 2: the host ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Stream:
    """One camera's worker output: its datagrams at their instants, and what it says it did.

    records: (instant on the reference timeline, datagram), in the log's order. packets: blob
    packets. end: its end of stream (None: it sent none). t_first_ns, t_last_ns: when the worker
    sent its first and last datagram (its CLOCK_MONOTONIC: this machine's).
    """

    camera_id: int
    records: tuple[tuple[int, bytes], ...]
    packets: int
    end: wire.EndOfStream | None
    t_first_ns: int
    t_last_ns: int


def _read_stream(cam: _Camera, offset_ns: int) -> _Stream:
    """The worker's packet log, each datagram placed at its capture instant (+ the camera's
    offset), an end of stream at the camera's last instant. Raises DeviceError naming the log."""
    log = read_log(cam.packets)
    datagrams = [r for r in log.records if isinstance(r, Datagram)]
    records: list[tuple[int, bytes]] = []
    packets = 0
    end = None
    t_last = None
    for r in datagrams:
        try:
            message = wire.decode_message(r.data)
        except WireError as exc:
            raise DeviceError(f"camera {cam.camera_id}: its worker logged a datagram that does not decode ({exc}) "
                              f"in {cam.packets}") from exc
        if isinstance(message, wire.BlobPacket):
            if message.camera_id != cam.camera_id:
                raise DeviceError(f"camera {cam.camera_id}: its worker sent packets of camera {message.camera_id} "
                                  f"({cam.packets})")
            t_last = message.t_capture_ns + offset_ns
            packets += 1
        elif isinstance(message, wire.EndOfStream):
            end = message
        if t_last is not None:   # before the first packet nothing has an instant (and nothing comes)
            records.append((t_last, r.data))
    return _Stream(cam.camera_id, tuple(records), packets, end, datagrams[0].t_ns if datagrams else 0,
                   datagrams[-1].t_ns if datagrams else 0)


def _merged(streams: Sequence[_Stream]) -> list[tuple[int, int, int, bytes]]:
    """Every datagram as (instant, camera id, position in its log, bytes), in that order."""
    out = [(t, s.camera_id, k, data) for s in streams for k, (t, data) in enumerate(s.records)]
    out.sort(key=lambda r: r[:3])
    return out


class _Truth:
    """The sim truth of a pose: the frame its group's reference camera captured."""

    def __init__(self, cams: Sequence[_Camera], offsets: dict[int, int]) -> None:
        self.offsets = offsets
        self.blobs: dict[int, np.ndarray] = {}
        self.index: dict[int, dict[int, int]] = {}
        for c in cams:
            with np.load(c.take.path / TRUTH) as npz:
                self.blobs[c.camera_id] = np.asarray(npz["blob_centres_m"], dtype=np.float64)   # N×6×3
            self.index[c.camera_id] = {int(s) & 0xFFFFFFFF: i for i, s in enumerate(c.take.seq)}

    def of(self, pose: PoseFrame) -> np.ndarray:
        """6×3 metres (NaN when the frame has no truth)."""
        for cid in pose.cameras:
            packet = pose.packets[cid]
            if packet.t_capture_ns + self.offsets[cid] == pose.t_capture_ns:
                i = self.index[cid].get(packet.seq)
                if i is not None and i < len(self.blobs[cid]):
                    return self.blobs[cid][i]
        return np.full((6, 3), np.nan)


class _Tally:
    """A pose sink keeping what the report needs of each pose (a few numbers, not the pose)."""

    def __init__(self, n_cameras: int, truth: _Truth | None) -> None:
        self.n_cameras = n_cameras
        self.truth = truth
        self.poses = self.complete = self.all_cameras = 0
        self.points_m: list[np.ndarray] = []
        self.truth_m: list[np.ndarray] = []

    def __call__(self, pose: PoseFrame) -> None:
        self.poses += 1
        self.complete += pose.complete
        self.all_cameras += len(pose.cameras) == self.n_cameras
        if self.truth is not None:
            self.points_m.append(pose.blobs_m)
            self.truth_m.append(self.truth.of(pose))


def _fuse(streams: Sequence[_Stream], rig: Rig, host: PipelineConfig, offsets: dict[int, int], config: ProcessConfig,
          sinks: Sequence[Callable[[PoseFrame], None]], stop: threading.Event) -> dict[str, Any]:
    """Stage 2 (module docstring): every pose to `sinks` (and the exports, the recording).
    Returns the receiver's grouping figures."""
    merged = _merged(streams)
    clock = FakeClock(merged[0][0] if merged else 0)
    ids = [s.camera_id for s in streams]
    from host.compose import assemble

    receiver = Receiver(NoLink(), ids, host.receiver, clock, offsets_ns={c: offsets[c] for c in ids})
    with assemble(rig, host, clock=clock, receiver=receiver, record=config.record, export=config.export,
                  feedback=False, offline=True) as built:
        all_sinks = built.sinks(*sinks)

        def emit(groups: list[Group]) -> None:
            for group in groups:
                pose = built.pipeline.process(group, clock.now_ns)
                for sink in all_sinks:
                    sink(pose)

        for n, (t_ns, cid, _, data) in enumerate(merged):
            if n % 256 == 0 and stop.is_set():
                break
            clock.sleep_until(t_ns)   # a FakeClock: it jumps there
            emit(receiver.handle(data, t_ns, f"edge {cid}"))
        else:
            t_end = clock.now_ns() + _END_POLL_NS
            clock.sleep_until(t_end)
            emit(receiver.poll(t_end))
    stats = receiver.stats()
    return {"by_reason": dict(stats.groups_by_reason), "late": sum(c.late for c in stats.cameras),
            "superseded": sum(c.superseded for c in stats.cameras), "bad_time": sum(c.bad_time for c in stats.cameras)}


# -- the whole ----------------------------------------------------------------------------------


def _check_outputs(config: ProcessConfig) -> None:
    """Fail before hours of work on an output that cannot be written."""
    if config.record is not None and (Path(config.record) / LOG_NAME).exists():
        raise ConfigError(f"recording folder {config.record}: it already holds a recording ({LOG_NAME}); "
                          f"choose a new folder")
    for what, path in (("BVH file", config.export.bvh), ("CSV file", config.export.csv),
                       ("TRC file", config.export.trc), ("C3D file", config.export.c3d),
                       ("video", config.export.video)):
        if path is not None and not Path(path).resolve().parent.is_dir():
            raise ConfigError(f"{what} {path}: its folder does not exist; create it or choose another path")


def _rate(count: float, seconds: float) -> float:
    return count / seconds if seconds > 0 else math.nan


def process(cameras: Sequence[CameraTake], rig: Rig, config: ProcessConfig | None = None, *,
            stop: threading.Event | None = None, progress: Callable[[int, int], None] | None = None,
            sinks: Sequence[Callable[[PoseFrame], None]] = ()) -> ProcessResult:
    """Process every frame of every take into poses (module docstring).

    cameras: one take and edge config per camera. rig: the calibration (camera ids are its
    indices). progress(done, total): frames the workers have processed so far over all cameras,
    about 20 times a second. sinks: also handed every pose, in order. stop: ends it cleanly (the
    workers are stopped and reaped; the report says ``stopped``). Raises ConfigError for a bad
    take, edge config or output, DeviceError for a worker that fails.
    """
    from host.demo.run import blob_errors

    config = config or ProcessConfig()
    stop = stop or threading.Event()
    t0 = time.perf_counter()
    own_work = config.workdir is None
    work = Path(tempfile.mkdtemp(prefix="blobcap-process-")) if own_work else Path(config.workdir)
    try:
        work.mkdir(parents=True, exist_ok=True)
        cams = _resolve(cameras, rig, work)
        _check_outputs(config)
        fps = _frame_rate(cams, config.fps)
        host = dataclasses.replace(config.host, receiver=dataclasses.replace(config.host.receiver, fps=fps),
                                   renames=config.host.renames or config.renames)
        offsets = _offsets(cams)
        total = sum(c.frames for c in cams)
        jobs = min(config.workers, len(cams))
        workers = [_Worker(c, _worker_step(c), _LogCounter(c.packets)) for c in cams]
        logger.info("processing %d takes (%d frames), %d edge workers at a time; logs in %s", len(cams), total, jobs,
                    work)

        t_edge = time.perf_counter()
        finished = _run_workers(workers, jobs, stop, total, progress, keep_logs=not own_work)
        edge_s = time.perf_counter() - t_edge
        report: dict[str, Any] = {"cameras": len(cams), "fps": fps, "jobs": jobs, "take_frames": total}
        if not finished:
            report.update(_camera_report(workers, offsets, None), stopped=True, poses=0,
                          wall_s=time.perf_counter() - t0)
            return ProcessResult(report)

        t_host = time.perf_counter()
        streams = {c.camera_id: _read_stream(c, offsets[c.camera_id]) for c in cams}
        has_truth = all(c.take.info.truth and (c.take.path / TRUTH).is_file() for c in cams)
        tally = _Tally(len(cams), _Truth(cams, offsets) if has_truth else None)
        kept: list[PoseFrame] = []
        groups = _fuse(list(streams.values()), rig, host, offsets, config,
                       [tally, *([kept.append] if config.keep_poses else []), *sinks], stop)
        host_s = time.perf_counter() - t_host
        wall_s = time.perf_counter() - t0
        report.update(_camera_report(workers, offsets, streams))
        frames = report["frames"]
        report.update(
            stopped=stop.is_set(), poses=tally.poses, wall_s=wall_s, frames_per_s=_rate(frames, wall_s),
            realtime_factor=_rate(frames, wall_s) / (len(cams) * fps),
            groups={"complete": tally.complete, "incomplete": tally.poses - tally.complete,
                    "all_cameras": tally.all_cameras, **groups},
            stages={"edge": {"wall_s": edge_s, "frames_per_s": _rate(frames, edge_s), "workers_at_once": jobs},
                    "host": {"wall_s": host_s, "frames_per_s": _rate(frames, host_s),
                             "poses_per_s": _rate(tally.poses, host_s),
                             "ms_per_pose": 1e3 * host_s / tally.poses if tally.poses else math.nan}})
        if tally.points_m:
            report["error_mm"] = blob_errors(np.array(tally.points_m), np.array(tally.truth_m))
        variant_poses = []
        bare = dataclasses.replace(config, record=None, export=ExportPaths())
        for variant in config.variants:
            other = dataclasses.replace(variant, receiver=dataclasses.replace(variant.receiver, fps=fps),
                                        renames=variant.renames or config.renames)
            got: list[PoseFrame] = []
            _fuse(list(streams.values()), rig, other, offsets, bare, [got.append], stop)
            variant_poses.append(tuple(got))
        return ProcessResult(report, tuple(kept), tuple(variant_poses))
    finally:
        if own_work:
            shutil.rmtree(work, ignore_errors=True)


def _camera_report(workers: Sequence[_Worker], offsets: dict[int, int],
                   streams: dict[int, _Stream] | None) -> dict[str, Any]:
    """Per camera: frames processed against the take's, its timeline, its worker's figures.
    streams: the workers' packet logs, read (None when stopped: then the counts seen so far)."""
    per_camera = []
    for w in workers:
        cam = w.cam
        stream = streams[cam.camera_id] if streams is not None else None
        done = stream.packets if stream is not None else w.counter.packets
        entry: dict[str, Any] = {"camera_id": cam.camera_id, "take": str(cam.source.take), "take_frames": cam.frames,
                                 "frames": done, "all_frames": done == cam.frames, "timeline": cam.take.timeline,
                                 "offset_ns": offsets[cam.camera_id]}
        if stream is not None:
            entry["end_of_stream"] = stream.end.reason.name.lower() if stream.end is not None else None
            wall_s = (w.t_end_ns - w.t_start_ns) / 1e9
            # Start-up: spawn to the first packet (imports, models, the take opened); steady: after it.
            span_s = (stream.t_last_ns - stream.t_first_ns) / 1e9
            entry["worker"] = {"wall_s": wall_s, "frames_per_s": _rate(done, wall_s),
                               "startup_s": (stream.t_first_ns - w.t_start_ns) / 1e9,
                               "steady_frames_per_s": _rate(done - 1, span_s) if done > 1 else math.nan,
                               "stages_ms": _agent_stages_ms(cam.log)}
            if done != cam.frames:
                logger.warning("camera %d: %d of the %d frames of take %s were processed", cam.camera_id, done,
                               cam.frames, cam.source.take)
        per_camera.append(entry)
    return {"per_camera": per_camera, "frames": sum(c["frames"] for c in per_camera),
            "all_frames": streams is not None and all(c["all_frames"] for c in per_camera)}


def format_report(report: dict[str, Any]) -> str:
    """The summary `blobcap-host process` prints."""
    n, frames, total = report["cameras"], report["frames"], report["take_frames"]
    if report.get("stopped") and not report.get("poses"):
        return f"blobcap process: stopped after {frames} of {total} frames; no poses"
    every = "every frame processed" if report["all_frames"] else f"{frames} of {total} frames processed"
    g = report["groups"]
    lines = [f"blobcap process: {n} cameras, {frames} frames ({every}) -> {report['poses']} poses "
             f"({g['complete']} complete, {g['incomplete']} incomplete, {g['all_cameras']} with all {n} cameras)"
             + ("; STOPPED early" if report.get("stopped") else ""),
             f"{report['wall_s']:.1f} s: {report['frames_per_s']:.0f} frames/s = {report['realtime_factor']:.2f}× "
             f"real time ({n} cameras × {report['fps']:g} fps)"]
    edge, host = report["stages"]["edge"], report["stages"]["host"]
    workers = [c["worker"] for c in report["per_camera"] if "worker" in c]
    startup = [w["startup_s"] for w in workers if "startup_s" in w]
    stage_ms = {k: float(np.nanmedian([w["stages_ms"].get(k, math.nan) for w in workers]))
                for k in ("wait", "resize", "2dpm")} if workers and all(w["stages_ms"] for w in workers) else {}
    line = (f"  edge workers ({edge['workers_at_once']} at a time): {edge['wall_s']:.1f} s, "
            f"{edge['frames_per_s']:.0f} frames/s")
    if startup:
        line += f"; start-up {np.mean(startup):.2f} s per worker"
    if stage_ms:
        line += "; per frame ms: " + ", ".join(f"{k} {v:.2f}" for k, v in stage_ms.items()) + \
                " (wait: for the take's next decoded frame)"
    lines.append(line)
    lines.append(f"  host fusion: {host['wall_s']:.2f} s, {host['frames_per_s']:.0f} frames/s, "
                 f"{host['ms_per_pose']:.2f} ms per pose")
    short = [c for c in report["per_camera"] if not c["all_frames"]]
    for c in short:
        lines.append(f"  camera {c['camera_id']}: only {c['frames']} of the {c['take_frames']} frames of {c['take']}")
    if "error_mm" in report:
        lines += ["", f"{'3-D error mm':<14}{'median':>8}{'p95':>8}{'max':>8}"]
        for name, s in report["error_mm"].items():
            lines.append(f"{name:<14}{s['median']:>8.1f}{s['p95']:>8.1f}{s['max']:>8.1f}")
    return "\n".join(lines)

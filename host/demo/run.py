# SPDX-License-Identifier: MIT
"""`blobcap-host demo`: the whole system on one machine, simulated, scored against ground truth.

What it does, in the order an operator would (DESIGN.md: the demo orchestrates like a user):

1. builds the rig: the simulator's default arc of N cameras (or `rig`), written to rig.toml;
2. per camera, the edges' set-up commands, as separate `blobcap-edge` processes: a background
   model from the empty studio (``performer=off``), a short take of the performer standing
   (``motion=idle``, with the simulator's label images) and a colour model learned from it
   (``colours learn --take``): the same fitting code an operator's clicked regions go through;
3. one ``blobcap-edge run`` process per camera on ``sim://`` in real time, all sharing one start
   instant on this host's clock, which the host sets once every edge is up (``start=host``:
   `_wait_ready`), so their frames are synchronous, like genlocked cameras, unless `phases`
   makes them free-running, and none joins mid-motion for having started slowly; sending real UDP datagrams to this process
   on loopback and syncing their clocks with it (`hal.clocksync`); with `isolate` each edge runs
   on its own simulated PC (`hal.netns`: its own network stack behind a veth pair, its own
   CLOCK_MONOTONIC hours away), so the edges map the shared start through the clock sync and the
   host converts their capture times, as on a rig of several PCs;
4. the host loop in real time: receive, group, fuse, solve; every pose is scored against the
   simulator's ground truth at its capture instant; with `record` every datagram is logged for
   `blobcap-host replay` (`host.recording.record`), with `export` the poses go to BVH / CSV / MP4 files
   (`host.recording.export`) as they come, with `robot` they drive a (simulated) robot (`host.robot.link`);
5. a summary table, and with `report` a JSON file; it includes each camera's clock offset as
   the host estimated it against the true one (0 on one machine; the namespace's with `isolate`),
   2 s after the camera's first sync exchange and at the end.

Ctrl-C (or SIGTERM) stops everything cleanly: the edges are stopped and reaped (and die with
this process in any case, see `host.demo.edges`).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import shutil
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hal import auth, tomlw
from hal.impair import ImpairConfig, RelayProcess, parse_spec
from hal.calibration import Rig, arc_rig, view_deg
from hal.clock import Clock, SystemClock
from hal.errors import ConfigError, DeviceError
from hal.url import build
from hal.wire import BLOB_NAMES
from hal.netns import Namespaces, check_available
from host.demo.edges import EdgeProcesses, EdgeStep, run_steps
from host.recording.export import ExportPaths
from host.compose import assemble
from host.config import HostConfig, StreamOptions
from host.loop import PipelineConfig, Pipeline, PoseFrame, run
from host.receiver import Group, Receiver
from host.space.worker import WorkerConfig
from host.robot.link import RelayConfig, format_relay

if TYPE_CHECKING:
    from host.space.console import StatusBoard

logger = logging.getLogger(__name__)

SCORED_JOINTS = ("left_elbow", "right_elbow", "left_knee", "right_knee")


@dataclass(frozen=True)
class DemoConfig:
    """The demo's settings. cameras: size of the default arc rig (ignored with `rig`). motion:
    exercise | kick | walk | idle or a .bvh path. seconds: how long the live run lasts. workdir:
    where set-up files and logs go (a temporary folder, removed afterwards, when None). startup_s:
    the scene starts once every edge is up (`_wait_ready`), or this long after the first one was,
    without the rest (None: 10 s plus 2 s per camera; waiting costs nothing when they are all up).
    record: a folder to record the live run's datagrams in (None: no recording). export: pose
    files to write while live. stream: the live streams (VMC, plain OSC, LSL, a Rerun viewer:
    `host.config.StreamOptions`, `host.stream.open_streams`). render: the live view (`host.space.worker`: the avatar kicking
    the ball, drawn in its own process, on the board's video); None: no view. robot: relay the
    poses to a robot (`host.robot.link.relaying`; port "sim" starts the profile's simulated robot).
    isolate: run each edge in its own network and time namespace (`hal.netns`; needs root).
    phases: per-camera capture phase for the sim cameras (``sim://?phase=``): "0" triggered,
    "random" free-running, or a fraction of the period. impair: a lossy network between the
    edges and the host (`hal.impair`: loss, duplicates, reordering, delay, corruption; not with
    isolate), None: straight there. setup: a folder holding the set-up of an earlier run on the
    same rig and seed (``background_K.npz``, ``colours_K.toml``, as `setup_steps` writes them),
    used instead of making them again (the suite's live rows, one set-up per rig); None: made."""

    cameras: int = 4
    motion: str = "exercise"
    seconds: float = 20.0
    fps: float = 30.0
    seed: int = 0
    rig: Path | None = None
    processing_size: tuple[int, int] = (320, 240)
    background_frames: int = 20
    training_frames: int = 20
    startup_s: float | None = None
    workdir: Path | None = None
    host: PipelineConfig = field(default_factory=PipelineConfig)
    record: Path | None = None
    export: ExportPaths = field(default_factory=ExportPaths)
    stream: StreamOptions = field(default_factory=StreamOptions)
    render: WorkerConfig | None = field(default_factory=WorkerConfig)
    robot: RelayConfig | None = None
    isolate: bool = False
    phases: str = "0"
    impair: ImpairConfig | None = None
    setup: Path | None = None

    def __post_init__(self) -> None:
        if self.rig is None and not 1 <= self.cameras <= 16:
            raise ValueError(f"cameras must be 1 to 16, not {self.cameras}")
        if not self.seconds > 0:
            raise ValueError(f"seconds must be > 0, not {self.seconds}")
        if not 1 <= self.fps <= 240:
            raise ValueError(f"fps must be 1 to 240, not {self.fps}")
        if self.impair is not None and self.isolate:
            raise ValueError("impair and isolate do not go together: the relay listens on this machine's loopback")


def demo_config(config: HostConfig) -> DemoConfig:
    """The demo's settings from a host configuration: its ``[demo]`` table, its pipeline (with
    every estimator compared side by side afterwards: that costs the live run nothing), its
    console's render choice, outputs and robot. Raises ConfigError for a bad combination."""
    from host.compose import check, export_paths

    check(config, need_rig=False)
    d = config.demo
    try:
        return DemoConfig(cameras=d.cameras, motion=d.motion, seconds=d.seconds, fps=config.pipeline.receiver.fps,
                          rig=config.rig, workdir=d.workdir,
                          host=replace(config.pipeline, compare=True,
                                       subsets=(d.compare_cameras,) if d.compare_cameras else ()),
                          record=config.output.record,
                          export=export_paths(config), stream=config.stream,
                          render=config.render if config.console.render else None, robot=config.robot.relay(),
                          isolate=d.isolate, phases=d.phases,
                          impair=parse_spec(d.impair) if d.impair is not None else None)
    except ValueError as exc:
        raise ConfigError(f"demo: {exc}") from None


@dataclass
class DemoResult:
    """report: the figures (`format_report`); poses: every live pose; t0_ns: the scene's start
    on the host's clock (frame k was captured at t0_ns + k / fps; None when stopped in set-up)."""

    report: dict[str, Any]
    poses: list[PoseFrame]
    t0_ns: int | None = None


def sim_url(config: DemoConfig, rig_path: Path, camera: int, **options: Any) -> str:
    base = {"rig": str(rig_path), "camera": camera, "motion": config.motion, "seed": config.seed, "fps": config.fps}
    base.update(options)
    return build("sim", "", **base)


def setup_steps(config: DemoConfig, rig_path: Path, n: int, work: Path) -> tuple[list[EdgeStep], list[EdgeStep]]:
    """The edges' set-up commands: (backgrounds and training takes, then colour models)."""
    first, second = [], []
    for i in range(n):
        bg_url = sim_url(config, rig_path, i, performer=False, rate="max")
        first.append(EdgeStep(("background", "capture", "--camera", bg_url, "--frames", str(config.background_frames),
                               "--out", str(work / f"background_{i}.npz")), work / f"setup_background_{i}.log",
                              f"camera {i}: blobcap-edge background capture"))
        train_url = sim_url(config, rig_path, i, motion="idle", rate="max", seed=config.seed + 1000)
        first.append(EdgeStep(("record", "--camera", train_url, "--frames", str(config.training_frames), "--out",
                               str(work / f"training_{i}"), "--force"), work / f"setup_record_{i}.log",
                              f"camera {i}: blobcap-edge record (colour training take)"))
        second.append(EdgeStep(("colours", "learn", "--take", str(work / f"training_{i}"), "--out",
                                str(work / f"colours_{i}.toml")), work / f"setup_colours_{i}.log",
                               f"camera {i}: blobcap-edge colours learn"))
    return first, second


def setup_files(n: int) -> list[str]:
    """The names `setup_steps` leaves for the edges' run: each camera's background and colour model."""
    return [name for i in range(n) for name in (f"background_{i}.npz", f"colours_{i}.toml")]


def reuse_setup(source: Path, n: int, work: Path) -> None:
    """Copy an earlier set-up's files (`setup_files`) into `work`; ConfigError naming the first
    one missing."""
    for name in setup_files(n):
        if not (source / name).is_file():
            raise ConfigError(f"demo set-up {source}: no {name}; give the folder an earlier run's set-up went "
                              f"to (its workdir), or leave the set-up out to make it")
    if source.resolve() == work.resolve():
        return
    for name in setup_files(n):
        shutil.copy2(source / name, work / name)


def _edge_table(cam: Any, i: int) -> dict[str, Any]:
    # The camera's view of the subject (`[tracker] view_deg`, from the rig) is what the 2DPM's
    # start-up naming needs.
    return {"camera_id": i, "tracker": {"view_deg": round(view_deg(cam), 3)}}


def edge_configs(rig: Rig, work: Path) -> list[Path]:
    """One edge config per camera, as an operator would deploy them (`_edge_table`)."""
    paths = []
    for i, cam in enumerate(rig):
        path = work / f"edge_{i}.toml"
        path.write_text(tomlw.dumps(_edge_table(cam, i)), encoding="utf-8")
        paths.append(path)
    return paths


def deployed_edge_configs(rig: Rig, work: Path) -> list[Path]:
    """`edge_configs` that also name each camera's background and colour model
    (``background_K.npz``, ``colours_K.toml`` beside the config, as `setup_steps` writes them),
    so a config alone runs its camera: what ``blobcap-host process`` and the benches hand on."""
    out = []
    for k, cam in enumerate(rig):
        path = work / f"edge_{k}.toml"
        # Paths relative to the config, as an operator keeps a camera's files together.
        data = {**_edge_table(cam, k), "background": f"background_{k}.npz", "colours": f"colours_{k}.toml"}
        path.write_text(tomlw.dumps(data), encoding="utf-8")
        out.append(path)
    return out


def run_steps_for(config: DemoConfig, rig_path: Path, n: int, work: Path, port: int,
                  hosts: Sequence[str] | None = None, key: Path | None = None) -> list[EdgeStep]:
    """The edges' run commands; `hosts`: the address each edge sends to (default loopback);
    `key`: the rig key file they sign with. Their cameras start the scene where the host's
    timeline places it (``start=host``: once every edge is ready, `_wait_ready`)."""
    w, h = config.processing_size
    configs = edge_configs(Rig.load(rig_path), work)
    hosts = list(hosts) if hosts is not None else ["127.0.0.1"] * n
    phase = {} if config.phases in ("", "0") else {"phase": config.phases}
    return [EdgeStep(("run", "--config", str(configs[i]), "--camera",
                      sim_url(config, rig_path, i, start="host", **phase),
                      "--camera-id", str(i), "--host", f"udp://{hosts[i]}:{port}",
                      "--background", str(work / f"background_{i}.npz"), "--colours", str(work / f"colours_{i}.toml"),
                      "--processing-size", f"{w}x{h}", "--stats-interval", "5",
                      *(("--key", str(key)) if key is not None else ())),
                     work / f"edge_{i}.log", f"camera {i}: blobcap-edge run")
            for i in range(n)]


# -- scoring -------------------------------------------------------------------------------------


def _stats_mm(errors_m: np.ndarray) -> dict[str, float | int]:
    e = np.asarray(errors_m, dtype=np.float64)
    e = e[np.isfinite(e)] * 1000.0
    if e.size == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "n": 0}
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "p99": float(np.percentile(e, 99)),
            "max": float(e.max()), "n": int(e.size)}


def blob_errors(points_m: np.ndarray, truth_m: np.ndarray) -> dict[str, dict[str, float | int]]:
    """points_m, truth_m: F×6×3 -> per blob and "all": median, p95, p99, max (mm), n frames."""
    err = np.linalg.norm(points_m - truth_m, axis=2)  # F×6
    out = {name: _stats_mm(err[:, b]) for b, name in enumerate(BLOB_NAMES)}
    out["all"] = _stats_mm(err.ravel())
    return out


def score(poses: Sequence[PoseFrame], truth_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
          fps: float, joint_names: Sequence[str], sim_joint_names: Sequence[str], t0_ns: int | None = None
          ) -> dict[str, Any]:
    """Accuracy and latency of a pose stream against the simulator's truth (`World.truth_3d_at`).

    Each pose is scored against the truth at its capture instant: ``(t_capture_ns − t0_ns)``
    when the scene's start `t0_ns` (host clock) is given, else its frame's ``seq / fps``."""
    if not poses:
        return {"frames": 0}
    if t0_ns is None:
        t_s = np.array([p.seq / fps for p in poses])
    else:
        t_s = np.array([(p.t_capture_ns - t0_ns) / 1e9 for p in poses])
    truth_blobs, truth_joints = truth_at(t_s)
    report: dict[str, Any] = {}
    report["error_mm"] = blob_errors(np.array([p.blobs_m for p in poses]), truth_blobs)
    methods = {p_name for p in poses for p_name in p.alternatives}
    report["alternatives"] = {name: {"error_mm": blob_errors(
        np.array([p.alternatives[name].points_m for p in poses]), truth_blobs)} for name in sorted(methods)
        if all(name in p.alternatives for p in poses)}
    joints = {}
    solved = [k for k, p in enumerate(poses) if p.ik is not None]
    for name in SCORED_JOINTS:
        est = np.array([poses[k].ik.joints_m[joint_names.index(name)] for k in solved]).reshape(-1, 3)
        ref = truth_joints[solved, sim_joint_names.index(name)] if solved else np.zeros((0, 3))
        joints[name] = _stats_mm(np.linalg.norm(est - ref, axis=1))
    report["joint_error_mm"] = joints
    lat = np.array([p.latency_ns for p in poses]) / 1e6
    report["latency_ms"] = {"p50": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                            "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
    # Every pose's capture instant (host clock, CLOCK_MONOTONIC ns) and latency: what a part of
    # the run cost (bench --watch compares the same run before and after a viewer came).
    report["latency_trace"] = {"t_capture_ns": [int(p.t_capture_ns) for p in poses],
                               "latency_ms": [round(float(v), 3) for v in lat]}
    stages = {k: np.median([p.stages_ms()[k] for p in poses]) for k in poses[0].stages_ms()}
    report["stages_ms_p50"] = {k: float(v) for k, v in stages.items()}
    span_s = (poses[-1].t_capture_ns - poses[0].t_capture_ns) / 1e9
    report["frames"] = len(poses)
    report["pose_fps"] = float((len(poses) - 1) / span_s) if span_s > 0 else 0.0
    report["complete_groups"] = float(np.mean([p.complete for p in poses]))
    return report


# -- the run -------------------------------------------------------------------------------------


class _Supervisor:
    """What the demo does when an edge process dies mid-run (killed, crashed): say so in one line,
    go on with the views left, and start it again after `backoff_s` (at most `max_restarts`
    times per camera), as a camera PC's service manager would; the host takes it back when
    its packets come (a new edge start: `host.receiver`)."""

    def __init__(self, edges: EdgeProcesses, say: Callable[[str], None], backoff_s: float = 1.0,
                 max_restarts: int = 3) -> None:
        self.edges, self.say = edges, say
        self.backoff_ns, self.max_restarts = round(backoff_s * 1e9), max_restarts
        self.exits: list[Any] = []
        self.restarted: list[tuple[int, int]] = []
        self._due: dict[int, int] = {}

    def tick(self, now_ns: int) -> None:
        for e in self.edges.exits(now_ns):
            self.exits.append(e)
            again = sum(1 for k, _ in self.restarted if k == e.index) < self.max_restarts
            how = f"a signal ({-e.code})" if e.code < 0 else f"exit {e.code}"
            self.say(f"camera {e.index}: its edge process ended ({how}): going on with the other views"
                     + (f"; starting it again in {self.backoff_ns / 1e9:g} s" if again else "") + f" ({e.tail})")
            if again:
                self._due[e.index] = now_ns + self.backoff_ns
        for k, due in list(self._due.items()):
            if now_ns >= due:
                del self._due[k]
                self.edges.restart(k)
                self.restarted.append((k, now_ns))
                self.say(f"camera {k}: its edge process started again")

    def report(self, t0_ns: int) -> list[dict[str, Any]]:
        return [{"camera": e.index, "exit": e.code, "at_s": (e.t_ns - t0_ns) / 1e9,
                 "restarted_at_s": next(((t - t0_ns) / 1e9 for k, t in self.restarted if k == e.index and t >= e.t_ns),
                                        None)} for e in self.exits]


def _wait_ready(steps: Sequence[EdgeStep], edges: EdgeProcesses, clock: Clock, wait_s: float,
                stop: threading.Event, receiver: Receiver) -> int | None:
    """The scene's start instant (host clock, ns), once the host's timeline has placed it; None
    if `stop` was set first. Answers the edges' clock-sync requests meanwhile: each edge's camera
    (``start=host``) asks where the scene starts once the edge is up (camera open, models loaded,
    clock synced), and the host sets it when every camera has asked, or `wait_s` after the first
    did (`host.receiver.Timelines`).

    A start instant guessed ahead (2 s plus 0.75 s a camera) had every edge of a 4-camera demo
    on a loaded two-core PC join 2-4 s late, mid-motion, one after another. An edge that still
    joins late (not up within `wait_s` of the first) misses the first frames and the host fuses
    without it meanwhile, which the report shows; say so rather than let it pass unnoticed.
    Raises DeviceError when no edge is up within `wait_s` plus a minute (their logs say why).
    """
    from hal.camera.simulated import SIM_TIMELINE

    timelines = receiver.assembler.timelines
    give_up_ns = clock.now_ns() + round((wait_s + 60.0) * 1e9)
    while not stop.is_set():
        edges.check()
        anchor, asked = timelines.anchor_of(SIM_TIMELINE)
        if anchor is not None:
            for i, step in enumerate(steps):              # run_steps_for: camera i's edge is step i
                if i not in asked:
                    logger.warning("%s was not ready %.0f s after the first edge; it joins late", step.what, wait_s)
            return anchor.live_host_ns(0)
        if not asked and clock.now_ns() > give_up_ns:
            raise DeviceError(f"demo: no edge was ready {wait_s + 60.0:.0f} s after they were started; see their "
                              f"logs ({', '.join(str(s.log) for s in steps)})")
        # No frame is captured before the start, which is set at least the timeline's lead
        # ahead, so no group can come out of this: it only answers.
        receiver.next_groups(0.1)
    return None


class _KeepingPipeline(Pipeline):
    """A Pipeline that keeps every group it processed, for `side_by_side`."""

    def __init__(self, rig: Rig, config: PipelineConfig) -> None:
        super().__init__(rig, config)
        self.groups: list[Group] = []

    def process(self, group: Group, now_ns: Callable[[], int]) -> PoseFrame:
        self.groups.append(group)
        return super().process(group, now_ns)


def side_by_side(rig: Rig, config: PipelineConfig, groups: Sequence[Group], poses: Sequence[PoseFrame]) -> list[PoseFrame]:
    """`poses` (a subset of what `groups` gave, by index) with the `alternatives` that `config`
    asks for (its other estimators, its camera subsets): the groups fused again, in order, by a
    Pipeline of `config`. Fusion is deterministic, so its driving estimator must give the same
    points as the live one did: a difference is a bug, and raises."""
    offline = Pipeline(rig, config)
    by_index = {p.index: p for p in poses}
    out = []
    for group in groups:
        again = offline.process(group, lambda: 0)
        live = by_index.get(again.index)
        if live is None:
            continue
        if not np.array_equal(live.fused.points_m, again.fused.points_m, equal_nan=True):
            raise RuntimeError(f"pose {again.index}: fusing the group again gave other points than live")
        out.append(replace(live, alternatives=again.alternatives))
    return out


def run_demo(config: DemoConfig, *, clock: Clock | None = None, stop: threading.Event | None = None,
             sinks: Sequence[Callable[[PoseFrame], None]] = (), progress: Callable[[str], None] | None = None,
             board: StatusBoard | None = None) -> DemoResult:
    """Run the demo end to end (module docstring). Raises DeviceError if an edge step fails.
    board: the live console's, fed the receiver's statistics and the poses while live."""
    from hal.sim.truth import JOINT_NAMES as SIM_JOINTS
    from hal.sim.world import World
    from host.body import JOINT_NAMES as BODY_JOINTS

    clock = clock or SystemClock()
    stop = stop or threading.Event()
    say = progress or (lambda text: logger.info("%s", text))
    if config.isolate:   # before anything is made: a missing privilege is one line, not a half-run demo
        check_available("--isolate")
    own_work = config.workdir is None
    work = Path(tempfile.mkdtemp(prefix="blobcap-demo-")) if own_work else Path(config.workdir)
    work.mkdir(parents=True, exist_ok=True)
    try:
        rig = Rig.load(config.rig) if config.rig else arc_rig(config.cameras)
        rig_path = work / "rig.toml"
        rig.dump(rig_path)
        n = len(rig)
        if board is not None:
            board.attach(camera_names=rig.names)   # the page lists the cameras during the set-up too
        if config.setup is not None:
            say(f"set-up: {n} cameras, background and colour models from {config.setup}")
            reuse_setup(Path(config.setup), n, work)
        else:
            say(f"set-up: {n} cameras, background and colour models through blobcap-edge (logs in {work})")
            first, second = setup_steps(config, rig_path, n, work)
            run_steps(first)
            if stop.is_set():
                return DemoResult({"stopped": True}, [])
            run_steps(second)
        world = World.from_url(sim_url(config, rig_path, 0))
        host_config = config.host
        # A key per run: the demo's edges and host speak authenticated, as a deployed rig does.
        key_path = work / "rig.key"
        rig_key = auth.make(key_path, overwrite=True)
        poses: list[PoseFrame] = []
        # The host starts the scene once every edge is up, or this long after the first was.
        startup_s = config.startup_s if config.startup_s is not None else 10.0 + 2.0 * n
        live_config = replace(host_config, compare=False, subsets=(),
                              receiver=replace(host_config.receiver, timeline_gather_s=startup_s))
        with assemble(rig, live_config, clock=clock,
                      listen="udp://0.0.0.0:0" if config.isolate else "udp://127.0.0.1:0", key=rig_key,
                      relay=config.robot, render=config.render, record=config.record, export=config.export,
                      board=board, say=say, pipeline_class=_KeepingPipeline, stream=config.stream) as host, \
                (Namespaces(n) if config.isolate else contextlib.nullcontext(None)) as pcs, \
                (RelayProcess(f"udp://127.0.0.1:{host.receiver.address[1]}", config.impair) if config.impair
                 else contextlib.nullcontext(None)) as relay_net, \
                EdgeProcesses() as edges:
            receiver, relay, view, pipeline = host.receiver, host.relay, host.view, host.pipeline
            # The edges send to the impairment relay when there is one, which forwards to the host.
            port = relay_net.port if relay_net is not None else receiver.address[1]
            hosts = [pc.host_ip for pc in pcs] if pcs else None
            true_offsets = [-pc.monotonic_offset_ns for pc in pcs] if pcs else [0] * n
            steps = run_steps_for(config, rig_path, n, work, port, hosts, key=key_path)
            for i, step in enumerate(steps):
                edges.start(step, pcs[i] if pcs else None)
            sampler = _ClockSampler(receiver, clock, true_offsets).start()
            t0_ns = _wait_ready(steps, edges, clock, startup_s, stop, receiver)
            if t0_ns is None:
                t0_ns = clock.now_ns()   # stopped while the edges started: nothing is scored
            where = (f"each on its own simulated PC (network and time namespaces; clocks "
                     f"{', '.join(f'{o / 3.6e12:+.2f} h' for o in true_offsets)} from this one)" if pcs
                     else f"→ udp://127.0.0.1:{port}" + (f" (through an impairment relay: {config.impair.describe()}"
                                                         f" → :{receiver.address[1]})" if relay_net else ""))
            say(f"live: {n} edge processes on sim:// {where}, {config.motion}, {config.seconds:g} s from t0")
            # Live, only the driving estimator runs, as in `blobcap-host run`: the side-by-side
            # estimators and camera subsets are fused afterwards from the same groups (the same
            # numbers, `side_by_side`), so they do not add to the latency being measured.
            end_ns = t0_ns + round(config.seconds * 1e9)

            def keep(pose: PoseFrame) -> None:
                if pose.t_capture_ns < end_ns:
                    poses.append(pose)

            supervisor = _Supervisor(edges, say)

            def watch() -> str:
                return receiver.stats().summary()

            feedback = host.feedback
            live_sinks = host.sinks(keep, *sinks)
            run(receiver, pipeline, clock=clock, stop=stop, until_ns=end_ns + round(0.5e9),
                sinks=live_sinks, status=watch, tick=supervisor.tick)
            supervisor.tick(clock.now_ns())
            rstats = receiver.stats()
            clock_figures = sampler.stop()
            codes = edges.close()
            impaired = relay_net.stop() if relay_net is not None else None
            render_state = view.state() if view is not None else None
            robot_live = relay.summary() if relay is not None else None   # while it still follows
        if relay is not None:   # parked now: the whole state history
            robot_live.update(states=relay.summary()["states"], parked=relay.link.parked.is_set())
        if host_config.compare or host_config.subsets:
            poses = side_by_side(rig, host_config, pipeline.groups, poses)
        report = score(poses, world.truth_3d_at, config.fps, BODY_JOINTS, SIM_JOINTS, t0_ns=t0_ns)
        cams = rstats.cameras
        report.update({
            "cameras": n, "motion": config.motion, "seconds": config.seconds, "fusion": host_config.fusion.method,
            "isolate": config.isolate, "phases": config.phases, "clock": clock_figures,
            "packets": {"received": sum(c.received for c in cams), "lost": sum(c.lost for c in cams),
                        "malformed": rstats.malformed, "late": sum(c.late for c in cams),
                        "bad_time": sum(c.bad_time for c in cams), "deaths": sum(c.deaths for c in cams),
                        "auth_failed": sum(rstats.auth_failed.values()),
                        "stale_epoch": sum(c.stale_epoch for c in cams), "datagrams": rstats.datagrams,
                        "key_id": rig_key.key_id},
            "edge_exit_codes": codes, "edge_exits": supervisor.report(t0_ns),
            "impairment": None if config.impair is None else {"config": config.impair.describe(), "relay": impaired},
            "views_per_pose": {str(k): v for k, v in sorted(collections.Counter(len(p.cameras) for p in poses).items())},
            "stopped": stop.is_set(), "render": render_state, "robot": robot_live,
            "feedback": feedback.summary(),
            # After the host closed them: every pose each stream and file took, dropped and cost.
            "sinks": [s.stats().as_dict() for s in [*host.stream_sinks, *host.export_sinks]],
        })
        return DemoResult(report, poses, t0_ns)
    finally:
        if own_work:
            shutil.rmtree(work, ignore_errors=True)


def nothing_solved(report: dict[str, Any]) -> str | None:
    """One line saying why the run gave no result worth its exit code 0, or None: no pose came,
    or not one of them had a solved body (no blob fused the whole run: edges that joined too
    late, cameras that saw no performer)."""
    if not report.get("frames"):
        return "no pose was solved: no group of packets reached the host (see the edges' logs above)"
    median = report.get("error_mm", {}).get("all", {}).get("median")
    if median is None or not math.isfinite(median):
        return (f"no pose was solved in {report['frames']} groups: no blob was fused from two views (edges that "
                f"joined late on a loaded PC, or cameras that do not see the performer); try a longer --seconds")
    return None


def format_report(report: dict[str, Any]) -> str:
    """The summary table printed at the end of the demo."""
    if not report.get("frames"):
        return "no poses: nothing to report"
    lines = [f"blobcap demo: {report['cameras']} cameras, {report['motion']}, {report['frames']} poses at "
             f"{report['pose_fps']:.1f} poses/s; fusion {report['fusion']}",
             f"latency capture→solved: p50 {report['latency_ms']['p50']:.1f} ms, p95 {report['latency_ms']['p95']:.1f} "
             f"ms, p99 {report['latency_ms']['p99']:.1f} ms  (stages p50: " +
             ", ".join(f"{k} {v:.2f}" for k, v in report["stages_ms_p50"].items()) + " ms)",
             "", f"{'3-D error mm':<14}{'median':>8}{'p95':>8}{'max':>8}"]
    for name, s in report["error_mm"].items():
        lines.append(f"{name:<14}{s['median']:>8.1f}{s['p95']:>8.1f}{s['max']:>8.1f}")
    for alt, data in report.get("alternatives", {}).items():
        e = data["error_mm"]
        lines.append(f"  {alt:<12}" + "  ".join(f"{b} {e[b]['median']:.1f}/{e[b]['p95']:.1f}/{e[b]['max']:.1f}"
                                                for b in ("left_hand", "right_hand", "all")) + "  (median/p95/max)")
    lines.append("")
    lines.append("IK joints (no target: measures the swivel and pan assumptions), median / p95 mm: " + ", ".join(
        f"{k} {v['median']:.0f}/{v['p95']:.0f}" for k, v in report["joint_error_mm"].items()))
    p = report["packets"]
    lines.append(f"packets: {p['received']} received, {p['lost']} lost, {p['malformed']} malformed, {p['late']} late"
                 + (f"; signed with the run's rig key (id {p['key_id']}), {p.get('auth_failed', 0)} refused"
                    if p.get("key_id") else ""))
    exits = report.get("edge_exits") or []
    if exits:
        lines.append("edges lost mid-run: " + "; ".join(
            f"camera {e['camera']} at {e['at_s']:.1f} s (exit {e['exit']})"
            + (f", back at {e['restarted_at_s']:.1f} s" if e.get("restarted_at_s") is not None else ", not restarted")
            for e in exits) + "; views per pose: " + ", ".join(
            f"{k}: {v}" for k, v in sorted(report.get("views_per_pose", {}).items(), reverse=True)))
    clock = report.get("clock") or {}
    if clock:
        lines.append("clock sync, host − edge offset estimated vs true (error at 2 s after the first exchange / "
                     "at the end, ± the stated bound): " + "; ".join(
                         f"camera {c}: {v['true_offset_ns'] / 1e9:+.6f} s, error {_us(v.get('error_at_2s_ns'))} / "
                         f"{_us(v.get('error_ns'))} ± {_us(v.get('uncertainty_ns'))}" for c, v in clock.items()))
    r = report.get("render")
    if r:
        lines.append(f"virtual space: {r.get('kicks', 0)} kicks of the ball; {r.get('frames', 0)} frames drawn (at the "
                     f"full rate while the console's view is watched, else one a second), "
                     f"{r.get('poses_dropped', 0)} poses superseded before the scene took them")
    if report.get("robot"):
        lines.append(format_relay(report["robot"]))
    return "\n".join(lines)


def _us(value_ns: float | None) -> str:
    return "–" if value_ns is None else f"{value_ns / 1e3:.0f} µs"


class _ClockSampler:
    """Watches the host's view of each camera's clock during the run (a thread reading the
    receiver's statistics every 50 ms): the estimate 2 s after the camera's first sync exchange,
    and the last one, each against the true offset (host − edge) the demo knows."""

    def __init__(self, receiver: Receiver, clock: Clock, true_offsets_ns: Sequence[int]) -> None:
        self.receiver, self.clock, self.true = receiver, clock, list(true_offsets_ns)
        self.first_ns: dict[int, int] = {}
        self.at_2s: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clock sampler", daemon=True)

    def start(self) -> "_ClockSampler":
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            now = self.clock.now_ns()
            for c in self.receiver.stats().cameras:
                if c.sync_requests and c.camera_id not in self.first_ns:
                    self.first_ns[c.camera_id] = now
                t = self.first_ns.get(c.camera_id)
                if t is not None and c.camera_id not in self.at_2s and now - t >= 2_000_000_000 and c.clock.synced:
                    self.at_2s[c.camera_id] = c.offset_ns

    def stop(self) -> dict[str, dict[str, Any]]:
        self._stop.set()
        self._thread.join(2.0)
        out = {}
        for c in self.receiver.stats().cameras:
            true = self.true[c.camera_id] if c.camera_id < len(self.true) else 0
            at_2s = self.at_2s.get(c.camera_id)
            out[str(c.camera_id)] = {
                "true_offset_ns": int(true), "offset_ns": int(c.offset_ns), "synced": c.clock.synced,
                "error_ns": int(c.offset_ns - true) if c.clock.synced else None,
                "error_at_2s_ns": None if at_2s is None else int(at_2s - true),
                "uncertainty_ns": int(c.clock.uncertainty_ns), "rtt_ns": int(c.clock.rtt_ns),
                "drift_ppm": float(c.clock.drift_ppm), "sync_requests": int(c.sync_requests)}
        return out


def write_report(report: dict[str, Any], path: Path) -> None:
    try:
        Path(path).write_text(json.dumps(report, indent=2, sort_keys=True, default=float) + "\n")
    except OSError as exc:
        raise ConfigError(f"report file {path}: cannot write it ({exc.strerror})") from exc

# SPDX-License-Identifier: MIT
"""The one place the host is built: receiver, pipeline, robot relay, live view, recorder,
exporters and console, from a `host.config.HostConfig`; `blobcap-host run`, `demo`, `replay`
and `process` are adapters over it.

    with assemble(rig, pipeline_config, listen=..., key=..., relay=..., render=..., record=...,
                  export=..., clock=clock, board=board, say=say) as host:
        stats = loop.run(host.receiver, host.pipeline, clock=clock, sinks=host.sinks(keep), stop=stop)

What is built, in the order it starts (and the reverse it stops in):

1. the robot relay (`host.robot.link.relaying`): its port is opened first, so a missing robot
   is one line before anything else runs; at the end the robot parks;
2. the live view (`host.space.worker.rendering`), when asked for;
3. the receiver (`host.receiver.Receiver`), bound to `listen` with the rig key, unless one is
   given (the demo's edges need its port before they start);
4. the recorder (`host.recording.record.recording`) on the receiver, before its first poll;
5. the exporters (`host.recording.export.exporting`): BVH, CSV, TRC, C3D, Rerun file, MP4 sinks;
   the live streams (`host.stream.open_streams`): VMC and plain OSC over UDP, a Lab Streaming Layer
   outlet, a Rerun viewer; each sink on its own thread (`host.sinks`), its counts on the console;
6. the pipeline (`host.loop.Pipeline`) and the edge feedback (`host.feedback.EdgeFeedback`).

`run_host` is all of `blobcap-host run`: the console around `assemble`, the loop, the summary.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hal.calibration import Rig
from hal.clock import Clock, SystemClock
from hal.errors import ConfigError
from host.config import HostConfig, StreamOptions
from host.feedback import EdgeFeedback
from host.loop import LoopStats, Pipeline, PipelineConfig, PoseFrame
from host.loop import run as run_loop
from host.recording.export import ExportPaths, exporting
from host.recording.record import recording
from host.receiver import Receiver, ReceiverStats, camera_ids_of, listen_key
from host.robot.link import RelayConfig, relaying
from host.space.worker import WorkerConfig, rendering
from host.stream import open_streams

__all__ = ["Host", "assemble", "run_host", "RunResult", "replay", "summary", "write_report", "export_paths",
           "check"]

logger = logging.getLogger("blobcap-host")


@dataclass
class Host:
    """A built host: what `assemble` started, for the loop to move data through."""

    rig: Rig
    config: PipelineConfig
    receiver: Any
    pipeline: Pipeline
    feedback: EdgeFeedback | None
    relay: Any = None
    view: Any = None
    recorder: Any = None
    export_sinks: list = field(default_factory=list)
    board: Any = None
    stream_sinks: list = field(default_factory=list)

    def sinks(self, *first: Callable[[PoseFrame], None]) -> list[Callable[[PoseFrame], None]]:
        """The pose sinks in the order a pose goes to them: `first` (the caller's), the console,
        the edges' feedback, the view, the live streams, the exporters, the robot (the one that
        moves last)."""
        out = list(first)
        if self.board is not None:
            out.append(self.board.on_pose)
        if self.feedback is not None:
            out.append(self.feedback)
        if self.view is not None:
            out.append(self.view.submit)
        out.extend(self.stream_sinks)
        out.extend(self.export_sinks)
        if self.relay is not None:
            out.append(self.relay.submit)
        return out


def export_paths(config: HostConfig) -> ExportPaths:
    out = config.output
    return ExportPaths(bvh=out.bvh, csv=out.csv, video=out.video, trc=out.trc, c3d=out.c3d, rrd=out.rrd)


@contextlib.contextmanager
def assemble(rig: Rig, pipeline: PipelineConfig, *, clock: Clock, listen: str | None = None, key: Any = None,
             receiver: Any = None, relay: RelayConfig | None = None, render: WorkerConfig | None = None,
             record: Path | None = None, export: ExportPaths = ExportPaths(), board: Any = None,
             say: Callable[[str], None] | None = None, pipeline_class: type[Pipeline] = Pipeline,
             feedback: bool = True, offline: bool = False,
             stream: StreamOptions = StreamOptions()) -> Iterator[Host]:
    """Start the host's parts (module docstring) for the block and stop them after it.
    `receiver`: one already open, or fed by the caller (a replayed log, offline takes; then
    `listen` and `key` are not used); else a Receiver bound to `listen`, verifying with `key` (a
    `hal.auth.RigKey` or None). `pipeline_class`: the demo's keeps every group it processed.
    `feedback`: tell the edges their corrections (live only). `offline`: the exporters wait for
    their files instead of dropping poses (nothing is live to be kept waiting). `stream`: the
    VMC / plain OSC destinations, the LSL stream, the Rerun viewer (`host.stream`)."""
    say = say or (lambda text: logger.info("%s", text))
    pipe = pipeline_class(rig, pipeline)      # its body dimensions are the view's too
    with contextlib.ExitStack() as stack:
        robot = stack.enter_context(relaying(relay, clock=clock, board=board, say=say))
        view = stack.enter_context(rendering(render, pipe.dims, rig, board=board))
        if receiver is None:
            if listen is None:
                raise ValueError("assemble: give listen or an open receiver")
            receiver = stack.enter_context(Receiver.open(listen, camera_ids_of(rig), pipeline.receiver, clock, key=key))
        recorder = stack.enter_context(recording(record, receiver, rig, pipeline, clock=clock))
        export_sinks = stack.enter_context(exporting(export, pipeline, rig, block=offline, dims=pipe.model_dims))
        stream_sinks = stack.enter_context(open_streams(stream, fps=pipeline.receiver.fps, rig=rig, say=say))
        edge_feedback = EdgeFeedback(rig, receiver.send_to_camera, receiver.sync_epoch) if feedback else None
        if board is not None:
            every_sink = [*stream_sinks, *export_sinks]
            board.attach(stats=receiver.stats, sinks=lambda: [s.stats() for s in every_sink],
                         scene_info=_scene_info(rig, pipe, render))
            if feedback and hasattr(receiver, "send_to_camera"):
                # The console's set-up of the edges (host.setup): live only, like the feedback.
                from host.setup import SetupHub

                hub = SetupHub(receiver.send_to_camera, receiver.sync_epoch, rig.names, clock)
                receiver.setup = hub
                board.attach(setup=hub)
        yield Host(rig=rig, config=pipeline, receiver=receiver, pipeline=pipe,
                   feedback=edge_feedback, relay=robot, view=view, recorder=recorder, export_sinks=list(export_sinks),
                   board=board, stream_sinks=list(stream_sinks))


def _scene_info(rig: Rig, pipe: Pipeline, render: WorkerConfig | None) -> dict[str, Any]:
    """What the console's 3-D view draws once: the rig, the pitch, the avatar's parts."""
    from host.space.console.view import scene_description
    from host.space.scene import SceneConfig

    return scene_description(rig, pipe.dims, render.scene if render is not None else SceneConfig())


def check(config: HostConfig, *, need_rig: bool = True) -> None:
    """What a run needs, checked before anything starts (ConfigError, one line): the rig, the
    robot profile, that --video can work and that the output files' folders exist (not found
    out after an hour's capture)."""
    if need_rig and config.rig is None:
        raise ConfigError("no rig: give --rig FILE (the rig calibration TOML) or rig = \"FILE\" in the host config")
    if config.rig is not None:
        Rig.load(config.rig)
    if config.robot.port is not None:
        from host.robot.retarget import load_profile

        load_profile(config.robot.profile)
    out = config.output
    if out.video is not None:
        from host.recording.export import require_video

        require_video()
    for what, path in (("report file", out.report), ("BVH file", out.bvh), ("CSV file", out.csv),
                       ("video", out.video), ("TRC file", out.trc), ("C3D file", out.c3d), ("Rerun file", out.rrd)):
        if path is not None and not Path(path).absolute().parent.is_dir():
            raise ConfigError(f"{what} {path}: its folder does not exist; create it or choose another path")


@dataclass
class RunResult:
    stats: LoopStats
    latencies_ns: list[int]
    receiver: ReceiverStats
    robot: dict[str, Any] | None = None
    sinks: list[dict[str, Any]] = field(default_factory=list)   # each stream's and file's counts, closed


def run_host(config: HostConfig, *, stop: threading.Event, clock: Clock | None = None,
             notify: Any = None) -> RunResult:
    """All of `blobcap-host run`: the rig, the key, the console, `assemble`, the loop until
    `stop` (or the frames, or every stream's end). `notify`: a `hal.sdnotify.Notifier` told
    when the host is listening and pinged from the loop (systemd's readiness and watchdog)."""
    from host.space.console import StatusBoard, console_session

    check(config)
    relay_cfg = config.robot.relay()
    rig_key = listen_key(config.listen, config.key, config.insecure)
    rig = Rig.load(config.rig)
    clock = clock or SystemClock()
    latencies: list[int] = []
    board = StatusBoard(rig.names)
    console = config.console
    with console_session(board, address=console.address, serve=console.serve, table=console.table,
                         token=console.token) as session, \
            assemble(rig, config.pipeline, clock=clock, listen=config.listen, key=rig_key, relay=relay_cfg,
                     render=config.render if console.render and session.server is not None else None,
                     record=config.output.record, export=export_paths(config), board=board,
                     say=session.say, stream=config.stream) as host:
        line = (f"listening on {config.listen} for {len(rig)} cameras ({', '.join(rig.names)}); "
                + (f"rig key {config.key} (id {rig_key.key_id})" if rig_key else "no rig key: unauthenticated"))
        logger.info("%s", line)
        tick = None
        if notify is not None:
            notify.ready(line)
            status_every_ns = round(config.pipeline.stats_interval_s * 1e9)
            next_status = [0]

            def tick(now_ns: int) -> None:      # the loop's idle hook: it must not block
                notify.watchdog(now_ns)
                if now_ns >= next_status[0]:    # `systemctl status` shows the last stats line
                    next_status[0] = now_ns + status_every_ns
                    notify.status(host.receiver.stats().summary())
        stats = run_loop(host.receiver, host.pipeline, clock=clock, frames=config.frames, until_end=config.until_end,
                         stop=stop, sinks=host.sinks(lambda pose: latencies.append(pose.latency_ns)), tick=tick)
        rstats = host.receiver.stats()
        if notify is not None:
            notify.stopping()
    return RunResult(stats, latencies, rstats, None if host.relay is None else host.relay.summary(),
                     [s.stats().as_dict() for s in [*host.stream_sinks, *host.export_sinks]])


def replay(rec: Any, *, rate: str, export: ExportPaths = ExportPaths(), stop: threading.Event | None = None,
           frames: int | None = None) -> Any:
    """`blobcap-host replay` and `export`: a recording (`host.recording.record.Recording`)
    through the same pipeline as live, its poses to the exporters (waited for: offline).
    Returns the `ReplayResult`."""
    from host.recording.record import replay as replay_log

    with exporting(export, rec.config, rec.rig, block=True) as sinks:     # the pipeline's dims: from the height
        return replay_log(rec, rate=rate, sinks=sinks, stop=stop, frames=frames)


def summary(stats: LoopStats, latencies_ns: Sequence[int], rstats: ReceiverStats,
            extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The end-of-run figures `run` and `replay` share (what --report writes)."""
    from host.loop import run_summary

    out = run_summary(stats, latencies_ns, rstats)
    out.update(extra or {})
    return out


def write_report(data: dict[str, Any], path: Path) -> None:
    try:
        path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    except OSError as exc:
        raise ConfigError(f"report file {path}: cannot write it ({exc.strerror})") from exc

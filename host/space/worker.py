# SPDX-License-Identifier: MIT
"""The render worker: the latest pose in, the scene stepped and drawn at a steady rate, JPEGs out.

    with RenderWorker(dims, rig=rig) as worker:               # starts its own process
        run(receiver, pipeline, clock=clock, sinks=[worker.submit])   # or: with rendering(...) as worker
        worker.latest_jpeg()   # any thread: (frame counter, JPEG bytes) | None
        worker.state()         # any thread: dict, JSON-ready (kicks, ball, render fps, drops, ...)
        worker.reset_ball()    # put the ball back in front of the subject

Contract (DESIGN.md §5: fusion never waits on rendering):

* `submit(pose)` is a pose sink for `host.loop.run`. It never blocks and never allocates per
  frame beyond packing 30 numbers: it writes the pose's body (`ik.pose`, 26 floats) and times
  into a **latest-value slot** and returns. A pose the worker has not taken before the next one
  arrives is overwritten and counted as dropped; nothing queues. One producer thread.
* The worker, on its own (default: a separate **process**, so that its numpy and OpenCV work
  does not compete with the fusion loop for Python's GIL, at a lower scheduling priority, so that
  on a loaded machine the fusion loop and the edges win the CPU), draws a frame as soon as a
  new pose is there (so in the idle part of the camera period), at most one per 3/4 of its
  period (`fps`: the camera rate gives one frame per pose) and at least one per 5/4 (`_serve`),
  takes the newest pose, steps the scene's physics to the pose's capture time with the feet from
  forward kinematics (`host.space.scene.step`), draws the frame (`host.space.render.Renderer`), hands it to
  `on_frame` if given (e.g. an MP4 writer) and JPEG-encodes it into a second latest-value slot.
  When poses stop coming (the subject lost, the run over) the ball goes on moving at the render
  rate, against the last feet seen.
* `latest_jpeg()` and `state()` copy from their slots (a few µs for a frame of ~100 KB); they
  never wait for the worker either.

The slots are seqlocks over shared memory (`_Slot`): the writer makes the sequence number odd,
writes the payload and a CRC-32 of it, and makes it even again; a reader retries while the number
is odd or changed under it, or the CRC does not match, which also protects against torn reads on
CPUs that reorder stores. Mode "thread" runs the same loop on a thread over a local buffer
(`on_frame` may then be any callable; in a process it must be picklable and runs there).

Auto reset: a ball at rest out of the subject's reach (`WorkerConfig.reach_m`) for
`auto_reset_s` is put back in front of them, so a live session needs nobody at the keyboard.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import mmap
import os
import pickle
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hal.calibration import Rig
from hal.clock import Clock, SystemClock
from host.body import BodyDims, BodyPositions, Pose, forward_kinematics
from host.space.render import Hud, RenderConfig, Renderer
from host.space.scene import SceneConfig, SceneState, feet_of, in_front_of, reset_ball, step

logger = logging.getLogger(__name__)

MODES = ("process", "thread")


@dataclass(frozen=True)
class WorkerConfig:
    """fps: the render rate. jpeg_quality: 1-100. mode: "process" (default: no GIL shared with
    fusion) or "thread". nice: how much to lower the render process's scheduling priority (0-19;
    process mode). sched_idle: also put the render process in Linux's SCHED_IDLE class, so it
    only gets CPU time the edges and the host leave (process mode). idle_after_s: when nobody
    has asked for a frame (`RenderWorker.latest_jpeg`) this long and there is no `on_frame`,
    draw one frame a second only (the scene still steps with every pose: kicks are counted);
    0: always draw at the full rate. opencv_threads: OpenCV's threads in the render process (1:
    one core; process mode). auto_reset_s: reset a ball resting out of reach this long (0: never); reach_m: the
    reach, from the torso on the floor. hold_s: after this long without a pose the scene runs on
    against the last feet seen. render, scene: the renderer's and the physics' configuration."""

    fps: float = 30.0
    jpeg_quality: int = 80
    mode: str = "process"
    nice: int = 10
    sched_idle: bool = True
    idle_after_s: float = 1.5
    opencv_threads: int = 1
    auto_reset_s: float = 2.0
    reach_m: float = 1.2
    hold_s: float = 0.1
    render: RenderConfig = field(default_factory=RenderConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        if not 1.0 <= self.fps <= 240.0:
            raise ValueError(f"WorkerConfig.fps must be 1-240, not {self.fps!r}")
        if not (isinstance(self.jpeg_quality, int) and 1 <= self.jpeg_quality <= 100):
            raise ValueError(f"WorkerConfig.jpeg_quality must be an integer 1-100, not {self.jpeg_quality!r}")
        if self.mode not in MODES:
            raise ValueError(f"WorkerConfig.mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if not (isinstance(self.nice, int) and 0 <= self.nice <= 19):
            raise ValueError(f"WorkerConfig.nice must be an integer 0-19, not {self.nice!r}")
        if not (isinstance(self.opencv_threads, int) and 0 <= self.opencv_threads <= 64):
            raise ValueError(f"WorkerConfig.opencv_threads must be an integer 0-64, not {self.opencv_threads!r}")
        for name in ("auto_reset_s", "reach_m", "hold_s", "idle_after_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"WorkerConfig.{name} must be a finite number ≥ 0, not {v!r}")


# -- latest-value slots -----------------------------------------------------------------------------

_HEADER = 32            # seq u64, length u64, crc32 u64, spare u64
_ALIGN = 64


class _Slot:
    """One writer's latest payload (bytes) for any readers; nobody waits (module docstring).
    `version` counts the writes: a reader that saw version v and then sees v + k missed k − 1."""

    def __init__(self, buf: memoryview, capacity: int) -> None:
        self.capacity = capacity
        self._hdr = np.ndarray((4,), dtype=np.uint64, buffer=buf, offset=0)
        self._data = np.ndarray((capacity,), dtype=np.uint8, buffer=buf, offset=_HEADER)

    @staticmethod
    def size(capacity: int) -> int:
        return -(-(_HEADER + capacity) // _ALIGN) * _ALIGN

    def write(self, payload: bytes) -> bool:
        """Publish `payload`; False (nothing written) if it exceeds the capacity."""
        n = len(payload)
        if n > self.capacity:
            return False
        seq = int(self._hdr[0])
        self._hdr[0] = seq + 1                       # odd: being written
        self._data[:n] = np.frombuffer(payload, dtype=np.uint8)
        self._hdr[1] = n
        self._hdr[2] = zlib.crc32(payload)
        self._hdr[0] = seq + 2                       # even: complete
        return True

    @property
    def version(self) -> int:
        return int(self._hdr[0]) // 2

    def read(self, after: int = 0, tries: int = 100) -> tuple[int, bytes] | None:
        """(version, payload) if a version newer than `after` is there, else None."""
        for attempt in range(tries):
            seq = int(self._hdr[0])
            if seq // 2 <= after:
                return None
            if seq & 1:
                time.sleep(0 if attempt < 10 else 0.0005)   # the writer is mid-copy: let it finish
                continue
            n = int(self._hdr[1])
            crc = int(self._hdr[2])
            if n > self.capacity:
                continue
            payload = self._data[:n].tobytes()
            if int(self._hdr[0]) == seq and zlib.crc32(payload) == crc:
                return seq // 2, payload
        return None


_POSE = struct.Struct("<qqqq26d")      # index, t_capture_ns, latency_ns, has body; Pose.as_vector()
_STATE_CAPACITY = 4096
_CONTROL_WORDS = 8                      # stop, reset requests, last viewer's ns (CLOCK_MONOTONIC), spare
_WANTED = 2


@dataclass(frozen=True)
class _Layout:
    """Where the control words and the three slots lie in one buffer (bytes)."""

    frame_capacity: int

    @property
    def pose_at(self) -> int:
        return _ALIGN

    @property
    def state_at(self) -> int:
        return self.pose_at + _Slot.size(_POSE.size)

    @property
    def frame_at(self) -> int:
        return self.state_at + _Slot.size(_STATE_CAPACITY)

    @property
    def total(self) -> int:
        return self.frame_at + _Slot.size(self.frame_capacity)


class _Shared:
    """The control words and slots over one buffer, the same in the host and the render side."""

    def __init__(self, buf: memoryview, layout: _Layout) -> None:
        self.control = np.ndarray((_CONTROL_WORDS,), dtype=np.uint64, buffer=buf, offset=0)
        self.pose = _Slot(buf[layout.pose_at:layout.state_at], _POSE.size)
        self.state = _Slot(buf[layout.state_at:layout.frame_at], _STATE_CAPACITY)
        self.frame = _Slot(buf[layout.frame_at:layout.total], layout.frame_capacity)

    @property
    def stopping(self) -> bool:
        return bool(self.control[0])


# -- the render side ---------------------------------------------------------------------------------

class _FpsMeter:
    """Frames per second over the last second of frame times (ns)."""

    def __init__(self) -> None:
        self._times: list[int] = []

    def tick(self, t_ns: int) -> float:
        self._times.append(t_ns)
        cut = t_ns - 1_000_000_000
        while self._times and self._times[0] < cut:
            self._times.pop(0)
        if len(self._times) < 2:
            return 0.0
        return (len(self._times) - 1) / ((self._times[-1] - self._times[0]) / 1e9)


class _Session:
    """The render side's state between frames: the scene, the latest body, the counters."""

    def __init__(self, shared: _Shared, dims: BodyDims, rig: Rig | None, config: WorkerConfig) -> None:
        self.shared, self.dims, self.config = shared, dims, config
        self.renderer = Renderer(config.render, rig=rig, scene=config.scene, dims=dims)
        self.image = np.empty_like(self.renderer.background)
        self.scene = SceneState.initial(config.scene)
        self.body: BodyPositions | None = None
        self.feet: np.ndarray | None = None
        self.hud = Hud(fps=0.0)
        self.seen = self.received = self.dropped = self.drawn = self.sink_errors = 0
        self.resets_seen = int(shared.control[1])
        self.lag_ns = 0                        # arrival − capture of the latest pose: now → pose time
        self.last_arrival_ns: int | None = None
        self.rest_since: float | None = None
        self.draw_ms = 0.0
        self.fps = _FpsMeter()
        self.watched = True

    def take_pose(self, now_ns: int) -> None:
        """Step the scene to the newest pose's capture time with its feet; without a new pose for
        `hold_s`, on in pose time against the last feet."""
        got = self.shared.pose.read(after=self.seen)
        cfg = self.config.scene
        if got is None:
            if self.last_arrival_ns is not None and now_ns - self.last_arrival_ns > self.config.hold_s * 1e9:
                self.scene, _ = step(self.scene, self.feet, (now_ns - self.lag_ns) / 1e9, cfg)
            return
        version, payload = got
        self.received += 1
        self.dropped += version - self.seen - 1
        self.seen = version
        index, t_capture, latency_ns, has_body, *vector = _POSE.unpack(payload)
        self.hud = Hud(fps=self.hud.fps, latency_ms=latency_ns / 1e6, pose=index)
        self.lag_ns, self.last_arrival_ns = now_ns - t_capture, now_ns
        if has_body:
            self.body = forward_kinematics(Pose.from_vector(np.array(vector)), self.dims)
            self.feet = feet_of(self.body.joints_m)
        self.scene, _ = step(self.scene, self.feet, t_capture / 1e9, cfg)

    def resets(self) -> None:
        """The host's reset requests, and the auto reset of a ball resting out of reach."""
        requests = int(self.shared.control[1])
        if requests != self.resets_seen:
            self.resets_seen = requests
            self._reset()
        elif self.config.auto_reset_s > 0 and self.scene.t_s is not None:
            if not self._resting_out_of_reach():
                self.rest_since = None
            elif self.rest_since is None:
                self.rest_since = self.scene.t_s
            elif self.scene.t_s - self.rest_since >= self.config.auto_reset_s:
                self._reset()

    def _resting_out_of_reach(self) -> bool:
        sc, r = self.scene, self.config.scene.ball_radius_m
        if sc.speed_mps > 0.01 or sc.ball_m[2] > r + 1e-6:
            return False
        centre = self.body.joints_m[0] if self.body is not None else np.zeros(3)
        return math.hypot(sc.ball_m[0] - centre[0], sc.ball_m[1] - centre[1]) > self.config.reach_m

    def _reset(self) -> None:
        cfg, body = self.config.scene, self.body
        at = in_front_of(body.joints_m[0], body.part_frames[0][:, 1], cfg) if body is not None else None
        self.scene = reset_ball(self.scene, cfg, at)
        self.rest_since = None

    def draw(self, on_frame: Callable[[np.ndarray], None] | None, now_ns: int) -> None:
        """Draw, hand the image to on_frame, publish the JPEG and the state."""
        import cv2

        t0 = time.perf_counter_ns()
        self.renderer.draw(self.body, self.scene, self.hud, out=self.image)
        self.draw_ms = (time.perf_counter_ns() - t0) / 1e6
        if on_frame is not None:
            try:
                on_frame(self.image)
            except Exception:  # noqa: BLE001 - a broken video sink must not stop the view
                self.sink_errors += 1
                if self.sink_errors == 1:
                    logger.exception("render worker: on_frame failed (further failures are counted)")
        ok, jpeg = cv2.imencode(".jpg", self.image, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        if ok:
            self.shared.frame.write(jpeg.tobytes())
        self.drawn += 1
        self.hud = Hud(fps=self.fps.tick(now_ns), latency_ms=self.hud.latency_ms, pose=self.hud.pose)
        self.publish_state()

    def publish_state(self) -> None:
        """The scene's and the counters' state, for `RenderWorker.state` (also between frames)."""
        self.shared.state.write(json.dumps(self.status()).encode())

    def status(self) -> dict[str, Any]:
        sc = self.scene
        return {"kicks": sc.kicks, "last_kick_speed_mps": sc.last_kick_speed_mps, "ball_m": list(sc.ball_m),
                "ball_velocity_mps": list(sc.velocity_mps), "ball_speed_mps": sc.speed_mps,
                "render_fps": self.hud.fps, "frames": self.drawn, "poses_received": self.received,
                "poses_dropped": self.dropped, "draw_ms": self.draw_ms, "frame_sink_errors": self.sink_errors,
                "subject": self.body is not None, "watched": self.watched}


def _serve(shared: _Shared, dims: BodyDims, rig: Rig | None, config: WorkerConfig,
           on_frame: Callable[[np.ndarray], None] | None, clock: Clock, frames: int | None = None) -> None:
    """The worker's loop (module docstring), until the stop word is set or after `frames` frames.
    At the end it calls `on_frame.close()` if there is one (e.g. to finish a video file)."""
    session = _Session(shared, dims, rig, config)
    period_ns = round(1e9 / config.fps)
    # Poses pace the drawing: a frame is drawn as soon as a new pose is there, but no sooner than
    # 3/4 of a period after the last one, and at the latest 5/4 of a period after it (no poses:
    # the ball rolls on at the render rate). Drawn right after a pose is solved, the ~10 ms of a
    # frame fall in the idle part of the camera period, not on the next capture instant, when the
    # edges and fusion need the CPU (on one machine, the demo's case, a free-running render clock
    # overlapped their work in almost half the frames and added 2-3 ms to the median latency).
    # Unwatched (no viewer asked for a frame lately, no on_frame sink) it steps the scene as poses
    # come but draws one frame a second: the CPU is the edges' and fusion's when nobody looks.
    min_gap_ns, max_gap_ns, poll_ns = period_ns * 3 // 4, period_ns * 5 // 4, 1_000_000
    idle_ns, unwatched_gap_ns = round(config.idle_after_s * 1e9), 1_000_000_000
    last_ns = last_drawn_ns = clock.now_ns() - unwatched_gap_ns
    try:
        while not shared.stopping and (frames is None or session.drawn < frames):
            clock.sleep_until(last_ns + min_gap_ns)
            while (shared.pose.version == session.seen and clock.now_ns() < last_ns + max_gap_ns
                   and not shared.stopping):
                clock.sleep_until(min(clock.now_ns() + poll_ns, last_ns + max_gap_ns))
            last_ns = now = clock.now_ns()
            session.take_pose(now)
            session.resets()
            watched = (on_frame is not None or idle_ns == 0
                       or time.monotonic_ns() - int(shared.control[_WANTED]) < idle_ns)
            session.watched = watched
            if watched or now - last_drawn_ns >= unwatched_gap_ns:
                session.draw(on_frame, clock.now_ns())
                last_drawn_ns = now
            else:
                session.publish_state()
    finally:
        close = getattr(on_frame, "close", None)
        if callable(close):
            close()


@dataclass(frozen=True)
class _ChildArgs:
    """What the render process is started with (pickled through its stdin)."""

    path: str
    layout: _Layout
    dims: BodyDims
    rig: Rig | None
    config: WorkerConfig
    on_frame: Callable[[np.ndarray], None] | None


def _child_main() -> None:
    """The render process (`python -m host.space.worker`, started by `RenderWorker.start`).

    It reads its arguments from stdin, maps the shared file, lowers its priority and serves until
    the stop word is set or its stdin closes (the host is gone, however it died)."""
    import cv2

    logging.basicConfig(level=logging.WARNING, format="blobcap-render: %(message)s")
    stdin = sys.stdin.buffer
    (n,) = struct.unpack("<Q", stdin.read(8))
    args: _ChildArgs = pickle.loads(stdin.read(n))
    with open(args.path, "r+b") as f:
        mapped = mmap.mmap(f.fileno(), args.layout.total)
    shared = _Shared(memoryview(mapped), args.layout)
    if args.config.nice and hasattr(os, "nice"):
        os.nice(args.config.nice)       # per thread on Linux: before any other thread starts
    if args.config.sched_idle and hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError as exc:  # a container may refuse it: nice alone still applies
            logger.warning("render process: SCHED_IDLE refused (%s); running at nice %d", exc, args.config.nice)
    cv2.setNumThreads(args.config.opencv_threads)
    threading.Thread(target=_watch_host, args=(stdin.fileno(), shared), daemon=True).start()
    _serve(shared, args.dims, args.rig, args.config, args.on_frame, SystemClock())


def _watch_host(fd: int, shared: _Shared) -> None:
    """Set the stop word when stdin closes: the host stopped us, or died without doing so."""
    # The raw descriptor, not sys.stdin: a daemon thread blocked inside a buffered reader holds
    # its lock, and the interpreter aborts at exit when it cannot take it.
    try:
        while os.read(fd, 4096):
            pass
    except OSError:
        pass
    shared.control[0] = 1


# -- the host side -----------------------------------------------------------------------------------

class RenderWorker:
    """The host's handle on the render worker (module docstring). Start it (or use `with`), pass
    `submit` as a pose sink, read `latest_jpeg()` / `state()` from anywhere, `stop()` at the end.

    dims: the subject's body (as the pipeline's, `BodyDims.from_height(config.height_m)`). rig:
    drawn as frusta. on_frame: called with each frame (H×W×3 BGR uint8, valid during the call
    only) on the worker's side. clock: the thread mode's (the process uses the system clock).
    """

    def __init__(self, dims: BodyDims, *, rig: Rig | None = None, config: WorkerConfig = WorkerConfig(),
                 on_frame: Callable[[np.ndarray], None] | None = None, clock: Clock | None = None) -> None:
        self.dims = dims
        self.rig = rig
        self.config = config
        self.on_frame = on_frame
        self.clock = clock or SystemClock()
        w, h = config.render.view.size
        self._layout = _Layout(frame_capacity=w * h * 3 + 4096)   # a JPEG is never larger than raw
        self._path: str | None = None
        self._mapped: mmap.mmap | None = None
        self._shared: _Shared | None = None
        self._state_cache: tuple[int, dict[str, Any]] | None = None   # (version, state) of this _shared
        self._runner: Any = None
        self._frame: tuple[int, bytes] | None = None
        self._frame_lock = threading.Lock()
        self._submitted = 0
        self._last_state: dict[str, Any] | None = None

    # -- life cycle --

    def start(self) -> "RenderWorker":
        if self._runner is not None:
            return self
        self._state_cache = None               # a new buffer: its versions count from 0 again
        if self.config.mode == "process":
            # A file in /dev/shm (RAM) mapped by both processes. A plain interpreter runs the
            # worker (python -m host.space.worker), not multiprocessing: no fork of a host that
            # has threads, no re-import of the host's __main__, no resource tracker.
            folder = "/dev/shm" if os.path.isdir("/dev/shm") else None
            fd, self._path = tempfile.mkstemp(prefix="blobcap-render-", dir=folder)
            with os.fdopen(fd, "r+b") as f:
                f.truncate(self._layout.total)
                self._mapped = mmap.mmap(f.fileno(), self._layout.total)
            self._shared = _Shared(memoryview(self._mapped), self._layout)
            args = pickle.dumps(_ChildArgs(self._path, self._layout, self.dims, self.rig, self.config, self.on_frame))
            # Its own session: a Ctrl-C at the terminal goes to the host, which stops the worker
            # in order (the stop word, else its stdin closing when the host exits).
            # One BLAS thread: numpy's OpenBLAS starts its thread pool at import, before the child
            # lowers its priority (per thread on Linux), so a pool would run the renderer's big
            # products at full priority on every core, against the edges and fusion.
            env = {**os.environ, **{k: "1" for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}}
            self._runner = subprocess.Popen([sys.executable, "-m", "host.space.worker"], stdin=subprocess.PIPE,
                                            close_fds=True, start_new_session=True, env=env)
            self._runner.stdin.write(struct.pack("<Q", len(args)) + args)
            self._runner.stdin.flush()
        else:
            self._shared = _Shared(memoryview(bytearray(self._layout.total)), self._layout)
            self._runner = threading.Thread(target=self._thread_main, name="blobcap-render", daemon=True)
            self._runner.start()
        logger.info("render worker: %s, %g fps, %d×%d", self.config.mode, self.config.fps,
                    *self.config.render.view.size)
        return self

    def _thread_main(self) -> None:
        try:
            _serve(self._shared, self.dims, self.rig, self.config, self.on_frame, self.clock)
        except Exception:  # noqa: BLE001 - logged; the host goes on without a view
            logger.exception("render worker failed")

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the worker and wait for it (at most `timeout_s`, then a process is killed)."""
        if self._runner is None:
            return
        assert self._shared is not None
        self._shared.control[0] = 1
        if isinstance(self._runner, threading.Thread):
            self._runner.join(timeout_s)
            if self._runner.is_alive():
                logger.warning("render worker thread did not stop within %.1f s", timeout_s)
        else:
            try:
                self._runner.wait(timeout_s)
            except subprocess.TimeoutExpired:
                logger.warning("render process did not stop within %.1f s: killing it", timeout_s)
                self._runner.kill()
                self._runner.wait()
            self._runner.stdin.close()
        # Keep the last frame and state readable after the stop.
        self._last_state = self._read_state()
        self.latest_jpeg()
        self._shared = None
        self._runner = None
        if self._mapped is not None:
            try:
                self._mapped.close()
            except BufferError:
                pass   # a reader thread's view is still alive: the mapping goes with it
            self._mapped = None
        if self._path is not None:
            os.unlink(self._path)
            self._path = None

    def __enter__(self) -> "RenderWorker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        if isinstance(self._runner, threading.Thread):
            return self._runner.is_alive()
        return self._runner is not None and self._runner.poll() is None

    # -- the host's calls --

    def submit(self, pose: Any) -> None:
        """Pose sink (`host.loop.PoseFrame`): publish it as the latest; never blocks."""
        shared = self._shared
        if shared is None:
            return
        ik = pose.ik
        vec = ik.pose.as_vector() if ik is not None else _NO_BODY
        shared.pose.write(_POSE.pack(pose.index, pose.t_capture_ns, pose.latency_ns, ik is not None, *vec))
        self._submitted += 1

    __call__ = submit

    def reset_ball(self) -> None:
        """Ask for the ball to be put back in front of the subject (at the next frame)."""
        if self._shared is not None:
            self._shared.control[1] += 1

    def latest_jpeg(self) -> tuple[int, bytes] | None:
        """(frame counter, JPEG bytes) of the newest frame, None before the first. Calling it is
        what asks for frames: without a call for `WorkerConfig.idle_after_s` (nobody watching the
        console's view), the worker only steps the scene and draws one frame a second."""
        with self._frame_lock:
            shared = self._shared
            if shared is not None:
                shared.control[_WANTED] = time.monotonic_ns()
                got = shared.frame.read(after=self._frame[0] if self._frame else 0)
                if got is not None:
                    self._frame = got
            return self._frame

    def frame_counter(self) -> int | None:
        """The newest frame's counter (None before the first) without asking for frames: what
        the console's status shows whether or not anyone watches the rendered view."""
        shared = self._shared
        if shared is None:
            return self._frame[0] if self._frame else None
        return shared.frame.version or None

    def state(self) -> dict[str, Any]:
        """The worker's figures (JSON-ready): kicks, last_kick_speed_mps, ball_m, ball_velocity_mps,
        ball_speed_mps, render_fps, frames (drawn), poses_submitted, poses_received, poses_dropped
        (overwritten before the worker took them), draw_ms (the last frame's), frame_sink_errors,
        subject (a body has been seen), running, mode."""
        state = self._read_state() if self._shared is not None else self._last_state
        out = dict(state or {"kicks": 0, "frames": 0, "poses_received": 0, "poses_dropped": 0, "render_fps": 0.0})
        out.update(poses_submitted=self._submitted, running=self.running, mode=self.config.mode)
        return out

    def _read_state(self) -> dict[str, Any] | None:
        """The worker's latest state, decoded once per version it publishes (the console's pose
        events ask for it at every pose)."""
        shared = self._shared
        if shared is None:
            return None
        cached = self._state_cache
        got = shared.state.read(after=cached[0] if cached else 0)
        if got is not None:
            cached = self._state_cache = (got[0], json.loads(got[1]))
        return cached[1] if cached else None


_NO_BODY = (0.0,) * 26


@contextlib.contextmanager
def rendering(config: WorkerConfig | None, dims: BodyDims, rig: Rig | None = None, *, board: Any = None,
              on_frame: Callable[[np.ndarray], None] | None = None) -> Iterator[RenderWorker | None]:
    """A started `RenderWorker` for the block (None when `config` is None: no rendering), stopped
    at its end. board: a `host.space.console.StatusBoard` to publish its frames and state on."""
    if config is None:
        yield None
        return
    worker = RenderWorker(dims, rig=rig, config=config, on_frame=on_frame).start()
    try:
        if board is not None:
            board.attach(frames=worker.latest_jpeg, scene=worker.state, frame_counter=worker.frame_counter)
        yield worker
    finally:
        worker.stop()


if __name__ == "__main__":
    # The render process. Run the module's own copy (not this __main__ one), so that what the
    # host pickled resolves to the same classes and functions.
    from host.space.worker import _child_main as main

    main()

# SPDX-License-Identifier: MIT
"""The status board: the latest values of a live run, published for the console and the terminal.

    board = StatusBoard(rig.names)
    board.attach(stats=receiver.stats, frames=renderer.latest_jpeg, scene=renderer.state)
    run(receiver, pipeline, clock=clock, sinks=[board.on_pose])   # the loop thread
    board.snapshot()                                              # any other thread: a JSON-ready dict

Two sides, never waiting on each other (DESIGN.md section 5, latest value wins):

* the writer, `on_pose`, runs on the fusion loop's thread. It is O(1) per pose (O(cameras) to
  remember each camera's latest packet): it stores references to the pose and its (frozen)
  packets and appends six integers to a bounded window; it never calls a provider, formats or
  allocates per reader. Its lock is held for a few attribute stores. Then it calls the functions
  `subscribe`d (the 3-D view's event stream, `host.space.console.stream.Fanout.notify`: nothing
  with no viewer; with viewers the pose's event encoded once and sent without blocking, ~40 µs).
* readers (HTTP threads, the terminal table) call `snapshot()`, which copies those references
  under the same lock and does all the work outside it. The providers (receiver statistics,
  scene / renderer state, robot link state) are called from the reader, at most once per
  `provider_max_age_s` however many readers there are, so ten browsers cost the receiver's lock
  what one does. A provider that raises is logged once and shows as absent.

Providers, each optional and replaceable at any time with `attach`:

* ``stats() -> host.receiver.ReceiverStats``: per-camera link statistics;
* ``frames() -> tuple[int, bytes] | None``: the latest rendered view (frame counter, JPEG bytes);
* ``scene() -> Mapping``: the virtual space's state (the renderer's ``state()``, with ``kicks``);
* ``robot() -> Mapping | None``: the robot link's state; the ``robot`` section appears only when
  this is attached and returns a mapping;
* ``sinks() -> [host.sinks.SinkStats]``: the exporters' and live streams' counts.

`snapshot()` schema (version 1; every float finite or null, so it is valid JSON for browsers)::

    {"schema": 1, "t_ns": int, "uptime_s": float, "note": str,
     "poses": int,                          # poses seen since start
     "pose_rate_hz": float | null,          # over the window
     "pose": null | {"index": int, "seq": int, "age_ms": float, "cameras": [int], "complete": bool,
                     "heading_deg": float, "heading_known": bool,   # the body's facing (host.heading)
                     "fusion": str, "solved": bool},
     "latency_ms": {"window_s": float, "n": int,          # poses in the window (the last ~1 s)
                    "stages_p50": {"edge", "send", "network", "fuse", "ik": float | null},
                    "total_p50": float | null, "total_p99": float | null},   # capture -> solved
     "blobs": [6 × {"name": str, "position_m": [x, y, z] | null,   # tracked (host.track3d)
                    "status": "fused" | "one_view" | "predicted" | "held" | "none", "fused": bool,
                    "n_rays": int, "n_candidates": int, "residual_mm": float | null}],   # BLOB_NAMES order
     "joints": null | {"names": [str], "position_m": [[x, y, z]]},       # the IK's body
     "cameras": [{"id": int, "name": str, "alive": bool | null, "packets_per_s": float | null,
                  "loss_ratio": float | null, "lost": int | null, "received": int | null,
                  "latency_ms": float | null, "silent_s": float | null, "seq": int | null,
                  "ended": bool | null, "bad_time": int | null,
                  "clock": null | {"synced": bool, "offset_ms": float, "uncertainty_us": float | null,
                                   "rtt_us": float | null, "drift_ppm": float, "samples": int,
                                   "state": "none" | "offset" | "drift", "requests": int},
                  "blobs": [6 × {"name": str, "status": "lost" | "tracked" | "reinitialised" | "missing",
                                 "reliability": int, "x_px": float | null, "y_px": float | null}]}],
     "receiver": null | {"groups": int, "malformed": int, "late": int, "handoff_dropped": int,
                         "mean_cameras_per_group": float, "summary": str},
     "scene": null | {...},                 # the scene provider's mapping, as JSON
     "kicks": int | null,                   # scene["kicks"]
     "video": {"available": bool, "frame": int | null},
     "sinks": [{"name": str, "poses": int, "written": int, "dropped": int, "errors": int,
                "waiting": int, "cost_ms": float | null,   # CPU per pose on the sink's thread
                "detail": null | {...}}],   # the sink's own counts (a stream's per destination)
     "robot": {...}}                        # only when a robot provider returned a mapping

The HTTP server adds its own counters to "video" (`host.space.console.server`).
"""

from __future__ import annotations

import collections
import enum
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from hal.wire import BLOB_NAMES
from host.space.console.view import pose_event as view_event

__all__ = ["STAGES", "SCHEMA_VERSION", "StatusBoard", "jsonable"]

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
STAGES: tuple[str, ...] = ("edge", "send", "network", "fuse", "ik")
"""The latency stages, as `host.loop.PoseFrame.stages_ms` names them: capture→processed→sent→
received→fused→solved."""

_MAX_WINDOW = 2048   # poses kept for the latency window: 1 s at up to ~2 kHz, a bounded cost


def jsonable(value: Any) -> Any:
    """`value` as plain JSON types: numpy scalars and arrays, tuples, mappings, enums; NaN and ±inf
    become None (browsers' JSON.parse rejects NaN)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        return value.name.lower()
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset, collections.deque)):
        return [jsonable(v) for v in value]
    return str(value)


def _num(value: Any, scale: float = 1.0) -> float | None:
    if value is None:
        return None
    v = float(value) * scale
    return v if math.isfinite(v) else None


class _Cached:
    """A provider called at most once per `max_age_s`; its last good value kept meanwhile."""

    def __init__(self, name: str, fn: Callable[[], Any] | None, max_age_s: float) -> None:
        self.name = name
        self.fn = fn
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._value: Any = None
        self._t = -math.inf
        self._warned = False

    def get(self) -> Any:
        fn = self.fn
        if fn is None:
            return None
        with self._lock:  # one reader refreshes; the others wait for its value, not call again
            now = time.monotonic()
            if now - self._t >= self.max_age_s:
                self._t = now
                try:
                    self._value = fn()
                except Exception:  # noqa: BLE001 - a broken provider must not break the console
                    if not self._warned:
                        self._warned = True
                        logger.exception("console: the %s provider failed (shown as absent)", self.name)
                    self._value = None
            return self._value


class StatusBoard:
    """The latest state of a live run (module docstring). camera_names: the rig's, in id order.
    window_s: the latency window. provider_max_age_s: how stale a provider's value may be."""

    def __init__(self, camera_names: Sequence[str] = (), *, window_s: float = 1.0,
                 provider_max_age_s: float = 0.1) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, not {window_s!r}")
        if not provider_max_age_s >= 0:
            raise ValueError(f"provider_max_age_s must be >= 0, not {provider_max_age_s!r}")
        self.window_s = float(window_s)
        self._max_age_s = float(provider_max_age_s)
        self._camera_names: tuple[str, ...] = tuple(camera_names)
        self._lock = threading.Lock()
        self._pose: Any = None
        self._poses = 0
        # (t_capture, t_processed, t_sent, t_received, t_fused, t_solved) per pose, newest last.
        self._window: collections.deque[tuple[int, int, int, int, int, int]] = collections.deque(maxlen=_MAX_WINDOW)
        self._packets: dict[int, Any] = {}
        self._note = ""
        self._t0 = time.monotonic()
        self._stats = _Cached("receiver statistics", None, self._max_age_s)
        self._scene = _Cached("scene", None, self._max_age_s)
        self._robot = _Cached("robot", None, self._max_age_s)
        self._sinks = _Cached("sinks", None, self._max_age_s)
        self._scene_json: bytes | None = None
        self._event: tuple[int, bytes] | None = None
        self._event_warned = False
        self._listeners: tuple[Callable[[], None], ...] = ()
        self._listener_warned = False
        self._frames: Callable[[], tuple[int, bytes] | None] | None = None
        self._frames_warned = False
        self._frame_counter: Callable[[], int | None] | None = None
        self.setup: Any = None      # host.setup.SetupHub: the cameras' set-up (None: not offered)

    # -- wiring ------------------------------------------------------------------------------------

    def attach(self, *, stats: Callable[[], Any] | None = None,
               frames: Callable[[], tuple[int, bytes] | None] | None = None,
               scene: Callable[[], Mapping[str, Any]] | None = None,
               robot: Callable[[], Mapping[str, Any] | None] | None = None,
               camera_names: Sequence[str] | None = None, setup: Any = None,
               sinks: Callable[[], Sequence[Any]] | None = None,
               scene_info: Mapping[str, Any] | None = None,
               frame_counter: Callable[[], int | None] | None = None) -> "StatusBoard":
        """Set the providers given (the others stay as they are). Safe while readers run.
        setup: the `host.setup.SetupHub` the console's set-up panel talks to. sinks: the pose
        sinks' `host.sinks.SinkStats`, for their counts. scene_info: the static scene the page
        draws (`host.space.console.view.scene_description`). frame_counter: the newest frame's
        counter without asking for frames (the render worker's), for the status: the status polls
        must not make the host render when nobody watches the rendered view."""
        if setup is not None:
            self.setup = setup
        if sinks is not None:
            self._sinks.fn = sinks
        if frame_counter is not None:
            self._frame_counter = frame_counter
        if scene_info is not None:
            self._scene_json = json.dumps(jsonable(dict(scene_info)), separators=(",", ":"), allow_nan=False).encode()
        if stats is not None:
            self._stats.fn = stats
        if scene is not None:
            self._scene.fn = scene
        if robot is not None:
            self._robot.fn = robot
        if frames is not None:
            self._frames = frames
        if camera_names is not None:
            self._camera_names = tuple(camera_names)
        return self

    def note(self, text: str) -> None:
        """The run's latest progress message ("set-up: ...", "live: ..."), shown by the console."""
        self._note = str(text)

    # -- the writer (the fusion loop's thread) -------------------------------------------------------

    def on_pose(self, pose: Any) -> None:
        """A pose sink: remember `pose` (a `host.loop.PoseFrame`). O(1), never waits on a reader
        for more than a few attribute stores."""
        times = (pose.t_capture_ns, pose.t_processed_ns, pose.t_sent_ns, pose.t_received_ns, pose.t_fused_ns,
                 pose.t_solved_ns)
        packets = getattr(pose, "packets", None) or {}
        with self._lock:
            self._pose = pose
            self._poses += 1
            self._window.append(times)
            for cid, packet in packets.items():
                self._packets[cid] = packet
        for fn in self._listeners:
            try:
                fn()
            except Exception:  # noqa: BLE001 - a listener's bug must not stop the fusion loop
                if not self._listener_warned:
                    self._listener_warned = True
                    logger.exception("console: a pose listener failed (it is still called)")

    def subscribe(self, fn: Callable[[], None]) -> None:
        """Call `fn()` on the fusion loop's thread after each pose (it must never block: read
        the pose from the board; `unsubscribe` to stop)."""
        self._listeners = (*self._listeners, fn)

    def unsubscribe(self, fn: Callable[[], None]) -> None:
        self._listeners = tuple(f for f in self._listeners if f != fn)

    # -- readers -------------------------------------------------------------------------------------

    def latest_frame(self) -> tuple[int, bytes] | None:
        """The frame provider's latest (counter, JPEG), or None (none attached, none yet, or it failed)."""
        fn = self._frames
        if fn is None:
            return None
        try:
            got = fn()
        except Exception:  # noqa: BLE001 - a broken renderer must not break the console
            if not self._frames_warned:
                self._frames_warned = True
                logger.exception("console: the frame provider failed (no video)")
            return None
        if got is None:
            return None
        counter, jpeg = got
        return int(counter), (jpeg if isinstance(jpeg, bytes) else bytes(jpeg))

    def _peek_frame(self) -> int | None:
        """The newest frame's counter: from `frame_counter` when attached (asks for nothing),
        else from the frame provider."""
        fn = self._frame_counter
        if fn is None:
            got = self.latest_frame()
            return None if got is None else got[0]
        try:
            n = fn()
        except Exception:  # noqa: BLE001 - a broken renderer must not break the console
            return None
        return None if n is None else int(n)

    def scene_json(self) -> bytes | None:
        """The static scene as JSON (``/scene.json``), None until attached."""
        return self._scene_json

    def pose_event(self) -> tuple[int, bytes] | None:
        """(pose counter, the latest pose as the page's event JSON) or None before the first
        (`host.space.console.view.pose_event`): built once per pose, whoever asks; called by
        the event stream (`Fanout.notify` on the fusion loop's thread, the stream thread for a
        new viewer), one at a time."""
        with self._lock:
            pose, n = self._pose, self._poses
        if pose is None:
            return None
        cached = self._event
        if cached is not None and cached[0] == n:
            return cached
        fn = self._scene.fn
        state = None
        try:
            state = fn() if fn is not None else None
            data = view_event(pose, state, n)
        except Exception:  # noqa: BLE001 - a bad pose or scene must not end the stream
            if not self._event_warned:
                self._event_warned = True
                logger.exception("console: a pose could not be encoded for the 3-D view")
            return cached
        self._event = (n, data)
        return self._event

    def snapshot(self) -> dict[str, Any]:
        """The board as JSON-ready data (schema in the module docstring). Any thread."""
        with self._lock:
            pose, poses, window, packets = self._pose, self._poses, list(self._window), dict(self._packets)
        now_ns = time.monotonic_ns()
        stats = self._stats.get()
        scene = self._scene.get()
        robot = self._robot.get()
        frame = self._peek_frame()
        out: dict[str, Any] = {
            "schema": SCHEMA_VERSION, "t_ns": now_ns, "uptime_s": time.monotonic() - self._t0, "note": self._note,
            "poses": poses,
        }
        out.update(self._latency(window))
        out["pose"] = None if pose is None else {
            "index": int(pose.index), "seq": int(pose.seq), "age_ms": (now_ns - pose.t_solved_ns) / 1e6,
            "cameras": [int(c) for c in pose.cameras], "complete": bool(pose.complete),
            "heading_deg": float(np.degrees(getattr(pose, "heading_rad", 0.0))),
            "heading_known": bool(getattr(pose, "heading_known", False)),
            "fusion": str(pose.fused.method), "solved": pose.ik is not None}
        out["blobs"] = self._blobs(pose)
        out["joints"] = self._joints(pose)
        out["cameras"] = self._cameras(stats, packets)
        out["receiver"] = None if stats is None else {
            "groups": int(stats.groups), "malformed": int(stats.malformed),
            "late": int(sum(c.late for c in stats.cameras)), "handoff_dropped": int(stats.handoff_dropped),
            "mean_cameras_per_group": float(stats.mean_cameras_per_group), "summary": stats.summary()}
        scene_json = None if scene is None else jsonable(dict(scene))
        out["scene"] = scene_json
        kicks = None if scene_json is None else scene_json.get("kicks")
        out["kicks"] = kicks if isinstance(kicks, int) and not isinstance(kicks, bool) else None
        out["video"] = {"available": frame is not None, "frame": frame}
        if robot is not None:
            out["robot"] = jsonable(dict(robot))
        sinks = self._sinks.get()
        out["sinks"] = [] if not sinks else [_sink(s) for s in sinks]
        # Everything else was built from plain, finite values already (a walk over the whole dict
        # would be most of the snapshot's cost, and it runs beside the fusion loop under the GIL).
        return out

    # -- the parts -----------------------------------------------------------------------------------

    def _latency(self, window: list[tuple[int, ...]]) -> dict[str, Any]:
        empty = {"pose_rate_hz": None, "latency_ms": {"window_s": self.window_s, "n": 0,
                                                      "stages_p50": dict.fromkeys(STAGES),
                                                      "total_p50": None, "total_p99": None}}
        if not window:
            return empty
        t = np.array(window, dtype=np.int64)
        # The window is the last window_s of poses, by their own solve times: the figures stay
        # meaningful in a replay, and a stalled run keeps showing its last second.
        t = t[t[:, 5] >= t[-1, 5] - round(self.window_s * 1e9)]
        stages = np.median(np.diff(t, axis=1), axis=0) / 1e6
        total = (t[:, 5] - t[:, 0]) / 1e6
        span_s = (t[-1, 5] - t[0, 5]) / 1e9
        return {"pose_rate_hz": _num((len(t) - 1) / span_s) if span_s > 0 else None,
                "latency_ms": {"window_s": self.window_s, "n": int(len(t)),
                               "stages_p50": {name: _num(v) for name, v in zip(STAGES, stages)},
                               "total_p50": _num(np.median(total)), "total_p99": _num(np.percentile(total, 99))}}

    @staticmethod
    def _blobs(pose: Any) -> list[dict[str, Any]]:
        out = []
        for b, name in enumerate(BLOB_NAMES):
            if pose is None:
                out.append({"name": name, "position_m": None, "fused": False, "n_rays": 0, "n_candidates": 0,
                            "residual_mm": None})
                continue
            f = pose.fused
            p = pose.blobs_m[b]
            track = getattr(pose, "track", None)
            out.append({"name": name, "position_m": [float(v) for v in p] if np.isfinite(p).all() else None,
                        "status": track.names[b] if track is not None else ("fused" if f.valid[b] else "held"),
                        "fused": bool(f.valid[b]), "n_rays": int(f.n_rays[b]), "n_candidates": int(f.n_candidates[b]),
                        "residual_mm": _num(f.residual_m[b], 1000.0)})
        return out

    @staticmethod
    def _joints(pose: Any) -> dict[str, Any] | None:
        if pose is None or pose.ik is None:
            return None
        from host.body import JOINT_NAMES

        return {"names": list(JOINT_NAMES), "position_m": jsonable(pose.ik.joints_m)}

    def _cameras(self, stats: Any, packets: Mapping[int, Any]) -> list[dict[str, Any]]:
        by_id = {} if stats is None else {c.camera_id: c for c in stats.cameras}
        ids = sorted(set(by_id) | set(packets) | set(range(len(self._camera_names))))
        out = []
        for cid in ids:
            c = by_id.get(cid)
            packet = packets.get(cid)
            name = self._camera_names[cid] if 0 <= cid < len(self._camera_names) else f"camera {cid}"
            out.append({
                "id": int(cid), "name": name, "alive": None if c is None else bool(c.alive),
                "packets_per_s": None if c is None else _num(c.packets_per_s),
                "loss_ratio": None if c is None else _num(c.loss_ratio),
                "lost": None if c is None else int(c.lost), "received": None if c is None else int(c.received),
                "latency_ms": None if c is None else _num(c.latency_ms),
                "silent_s": None if c is None else _num(c.silent_s),
                "seq": None if packet is None else int(packet.seq),
                "ended": None if c is None else bool(c.ended), "bad_time": None if c is None else int(c.bad_time),
                "clock": None if c is None else _clock(c),
                "blobs": _camera_blobs(packet)})
        return out


def _sink(s: Any) -> dict[str, Any]:
    """A `host.sinks.SinkStats` as the console shows it."""
    return {"name": str(s.name), "poses": int(s.poses), "written": int(s.written), "dropped": int(s.dropped),
            "errors": int(s.errors), "waiting": int(s.waiting), "cost_ms": _num(s.cost_ms),
            "detail": None if s.detail is None else jsonable(s.detail)}


def _clock(c: Any) -> dict[str, Any]:
    """A camera's clock sync for the page: offset host − edge, its bound, round trip and drift."""
    m = c.clock
    return {"synced": bool(m.synced), "offset_ms": _num(c.offset_ns, 1e-6),
            "uncertainty_us": _num(m.uncertainty_ns, 1e-3) if m.uncertainty_ns >= 0 else None,
            "rtt_us": _num(m.rtt_ns, 1e-3) if m.rtt_ns >= 0 else None, "drift_ppm": _num(m.drift_ppm),
            "samples": int(m.samples), "state": ("none", "offset", "drift")[int(m.state)],
            "requests": int(c.sync_requests)}


def _camera_blobs(packet: Any) -> list[dict[str, Any]]:
    seen = {} if packet is None else {b.id: b for b in packet.blobs}
    out = []
    for b, name in enumerate(BLOB_NAMES):
        blob = seen.get(b)
        if blob is None:
            out.append({"name": name, "status": "missing", "reliability": 0, "x_px": None, "y_px": None})
        else:
            out.append({"name": name, "status": blob.status.name.lower(), "reliability": int(blob.reliability),
                        "x_px": _num(blob.x_px), "y_px": _num(blob.y_px)})
    return out

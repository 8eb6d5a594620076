# SPDX-License-Identifier: MIT
"""The edge agent: ICM (capture) and the loop around 2DPM, sending one blob packet per frame.

Two threads, one latest-value slot between them::

    capture thread   camera.read() ─► FrameSlot (one frame, lock + event; overwriting = a drop)
    run()'s thread   slot ─► resize_to(processing size) ─► extract_blobs ─► wire.encode ─► send

Capture never waits for processing: the capture thread reads the camera as fast as the camera
delivers and only ever replaces the frame in the slot, so a slow 2DPM costs dropped frames
(counted) and never latency; the processing loop always takes the newest frame. The exception is
a source that is not a real-time camera (``camera.paced`` false: a replay or simulation at
``rate=max``): there nothing is lost by waiting, so the slot holds the capture thread until the
frame is taken and every frame is processed. Processing never waits on the network: the sender
never blocks, a failed send (unreachable host, full buffer) is counted and the loop goes on.

Clock sync (`hal.clocksync.SyncClient`, started by the caller on a two-way link) runs beside
the loop; its figures are in the stats line. When the run ends the agent sends an end of stream
(`hal.wire.EndOfStream`, three times: UDP may lose one) so the host stops waiting for it.

Timestamps, all from the injected clock (CLOCK_MONOTONIC ns in production): ``t_capture_ns`` is
the frame's, stamped once by the camera; ``t_processed_ns`` when extract_blobs returns;
``t_sent_ns`` just before the datagram is handed to the socket (so encoding, ~10 µs, counts as
sending). Packet ``counter`` is the process's epoch (high 32 bits: `hal.auth.new_epoch`, the
clock sync's) and, below it, one more per packet sent or attempted; ``seq`` is the
camera's (it restarts when a camera is reopened, the counter does not). Flags:
FLAG_FRAMES_LOST when the camera itself lost frames since the previous packet (a gap in its seq,
V4L2's ``meta["lost"]``, or a reopen); frames the agent dropped are visible to the host as seq
gaps without the flag. FLAG_ARRIVAL_TIME when the camera stamped arrival, not exposure
(``meta["t_source"] == "arrival"``); FLAG_DAMAGED_FRAME when ``meta["damaged"]`` says so.

A failing camera (DeviceError, DeviceTimeout, any HalError or OSError from read) is closed and
reopened through the ``open_camera`` factory after ``reopen_initial_s``, the wait doubling per
failed attempt up to ``reopen_max_s``, reset by the next good frame; every failure is logged
with the URL and the error. `EndOfStream` (a replayed take ran out) ends the run.

Every ``stats_interval_s`` one INFO line (also while no frames come, so a dead camera shows):
fps and per-stage medians (wait for a frame, resize, 2dpm, send) over the interval, latency
capture->sent, and the running totals of drops, camera losses, send errors, camera failures and
reopens; frames that reached the agent more than two frame periods after their capture instant
("late": this PC, or the source, is slower than real time) and the clock sync. At the end one
summary line of the whole run, which `run` also returns (`AgentStats`).

Under systemd (``Type=notify``, `hal.sdnotify.Notifier`; a no-op elsewhere) the loop says READY=1
once the first frame was processed and its packet handed to the sender, a short STATUS= with each
stats line, and STOPPING=1 when the run ends cleanly. It pings the watchdog after every frame and,
while no frames come, as long as the capture thread is not stuck inside one camera call for over
`_HUNG_S`: a camera being reopened with backoff is the agent recovering by itself, a read or open
that never returns (a wedged driver) is what only a restart by systemd can cure.
"""

from __future__ import annotations

import collections
import logging
import statistics
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from edge.background import BackgroundModel
from edge.blobs import Perception, TrackState, extract_blobs, resize_to, swap_names
from edge.colour import ColourModel
from edge.config import EdgeConfig, processing_size_for
from hal import auth, wire
from hal.camera import Camera, Frame
from hal.clock import Clock
from hal.errors import ConfigError, EndOfStream, HalError
from hal.sdnotify import Notifier

__all__ = ["run", "AgentStats", "FrameSlot", "prepare_perception", "STAGES"]

logger = logging.getLogger(__name__)

STAGES = ("wait", "resize", "2dpm", "send")
_SAMPLES = 10_000        # stage timings kept for the final summary: the last this many frames
_POLL_S = 0.1            # how often a waiting loop looks at the stop event
_JOIN_S = 5.0            # a camera read returns within a frame period or its own timeout
_ENDINGS = {"frames": "done", "stopped": "stopped", "camera ended": "the camera ended"}
_END_REASONS = {"frames": wire.EndReason.FRAMES, "stopped": wire.EndReason.STOPPED,
                "camera ended": wire.EndReason.SOURCE_ENDED}
_LATE_PERIODS = 2        # a frame this many periods past its capture instant is "late"
_END_COPIES = 3          # end-of-stream messages sent (UDP may lose one)
# A camera call (read, open) running this long is stuck: OpenCV's V4L2 read gives up by itself
# after 10 s (CAP_PROP_READ_TIMEOUT_MSEC), so past that only a restart helps.
_HUNG_S = 15.0


class Sender(Protocol):
    """What the agent needs of a `hal.link` sender."""

    def send(self, data: bytes) -> bool: ...


def prepare_perception(background: BackgroundModel, colours: ColourModel, config: EdgeConfig,
                       camera_size: tuple[int, int], camera_url: str = "") -> Perception:
    """2DPM's precomputed models for a camera giving `camera_size` frames (width, height px).

    The background must have been captured at the camera's frame size: a model from another
    size (or another camera mode) would subtract the wrong pixels, so a mismatch is a
    ConfigError naming the file and the command that makes a new one.
    """
    if tuple(background.size) != tuple(camera_size):
        bw, bh = background.size
        cw, ch = camera_size
        url = camera_url or config.camera or "URL"
        raise ConfigError(f"background {config.background}: captured at {bw}×{bh}, but camera {url} gives "
                          f"{cw}×{ch} frames; capture it again: blobcap-edge background capture "
                          f"--camera '{url}' --frames 30 --out {config.background}")
    calibrated = config.calibrated_size or tuple(camera_size)
    size, warning = processing_size_for(camera_size, config.processing_size)
    if warning is not None:
        logger.warning("camera %s: %s", camera_url or config.camera, warning)
    try:
        return Perception.prepare(background, colours, config.tracker, size, calibrated)
    except ValueError as exc:  # a colour model without a class the tracker needs
        raise ConfigError(f"colours {config.colours}: {exc}; learn it again with every class: "
                          f"blobcap-edge colours learn ... --out {config.colours}") from exc


class FrameSlot:
    """A latest-value hand-off of one frame, with the camera's losses since the last take.

    `put` never blocks and replaces an untaken frame (counted in `overwritten`); `take` waits for
    a frame, for `close`, or for its timeout. With ``block=True`` (a source that is not a real-time
    camera) `put` instead waits until the previous frame was taken, or `halt` is set: nothing is
    dropped.
    """

    def __init__(self, block: bool = False) -> None:
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._taken = threading.Condition(self._lock)
        self._frame: Frame | None = None
        self._lost = 0
        self._closed = False
        self.block = block
        self.overwritten = 0

    def put(self, frame: Frame, lost: int = 0, halt: threading.Event | None = None) -> None:
        with self._lock:
            while self.block and self._frame is not None and not self._closed and not (halt and halt.is_set()):
                self._taken.wait(_POLL_S)
            if self._frame is not None:
                self.overwritten += 1
            self._frame = frame
            # Losses accumulate until a frame is taken, so a loss is flagged even when the frame
            # right after it was overwritten.
            self._lost += lost
            self._ready.set()

    def take(self, timeout_s: float) -> tuple[Frame, int] | None:
        """(newest frame, frames the camera lost before it) or None (timeout, or closed and empty)."""
        if not self._ready.wait(timeout_s):
            return None
        with self._lock:
            frame, lost = self._frame, self._lost
            self._frame, self._lost = None, 0
            if not self._closed:
                self._ready.clear()
            self._taken.notify_all()
        return None if frame is None else (frame, lost)

    def close(self) -> None:
        """No more frames will come: wake the taker for good."""
        with self._lock:
            self._closed = True
            self._ready.set()
            self._taken.notify_all()

    @property
    def closed(self) -> bool:
        with self._lock:
            return self._closed and self._frame is None


@dataclass(frozen=True)
class AgentStats:
    """What a run did. Counts are totals; stage_ms are medians in ms over the last frames.

    frames: frames processed (one packet each). captured: frames read from the camera. drops:
    frames overwritten before processing. lost: frames the camera lost (seq gaps). sent /
    send_errors: packets the sender took / refused. camera_failures: failed reads or reopen
    attempts; reopens: successful reopens. late: frames that reached the agent more than two
    frame periods after their capture instant. behind: frames the source skipped because their
    instant had passed (a replay decoding slower than real time; part of `lost`). ended:
    "frames", "stopped" or "camera ended".
    sync: the clock sync's one-line state ("" without it). renamed: the host's corrections
    applied (hands or feet renamed); view_deg: the view of the subject the host last gave (None:
    the config's).
    """

    frames: int = 0
    captured: int = 0
    drops: int = 0
    lost: int = 0
    sent: int = 0
    send_errors: int = 0
    camera_failures: int = 0
    reopens: int = 0
    elapsed_s: float = 0.0
    stage_ms: Mapping[str, float] = field(default_factory=dict)
    latency_ms: float = float("nan")
    ended: str = ""
    late: int = 0
    sync: str = ""
    behind: int = 0
    renamed: int = 0
    view_deg: float | None = None

    @property
    def fps(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def summary(self) -> str:
        """One line: frames, fps, median ms per stage, the counts."""
        return (f"{self.frames} frames in {self.elapsed_s:.1f} s ({self.fps:.1f} fps); "
                f"{_format_stages(self.stage_ms, self.latency_ms)}; {self.counts()}")

    def counts(self) -> str:
        text = (f"drops {self.drops}, camera lost {self.lost}, send errors {self.send_errors}, "
                f"camera failures {self.camera_failures}, reopens {self.reopens}")
        if self.behind:
            text += (f"; the source is slower than real time: {self.behind} frames skipped (decode a take "
                     f"offline with blobcap-host process to use every frame)")
        if self.late:
            text += (f"; {self.late} frames late (over {_LATE_PERIODS} frame periods after capture: this PC or "
                     f"the source is slower than real time)")
        if self.renamed:
            text += f"; {self.renamed} renamed by the host"
        if self.view_deg is not None:
            text += f"; view {self.view_deg:+.0f}° (from the host)"
        if self.sync:
            text += f"; {self.sync}"
        return text


def _format_stages(stage_ms: Mapping[str, float], latency_ms: float) -> str:
    parts = ", ".join(f"{k} {stage_ms.get(k, float('nan')):.2f}" for k in STAGES)
    return f"median ms: {parts}, latency {latency_ms:.1f}"


def _median_ms(samples: Any) -> float:
    return statistics.median(samples) / 1e6 if samples else float("nan")


class _Timings:
    """Per-stage durations (ns), bounded: the current stats interval and the last _SAMPLES frames."""

    def __init__(self) -> None:
        keys = (*STAGES, "latency")
        self.interval = {k: collections.deque(maxlen=_SAMPLES) for k in keys}
        self.run = {k: collections.deque(maxlen=_SAMPLES) for k in keys}

    def add(self, **durations_ns: int) -> None:
        for k, v in durations_ns.items():
            self.interval[k].append(v)
            self.run[k].append(v)

    def medians(self, which: Mapping[str, Any]) -> tuple[dict[str, float], float]:
        return {k: _median_ms(which[k]) for k in STAGES}, _median_ms(which["latency"])

    def reset_interval(self) -> None:
        for v in self.interval.values():
            v.clear()


class _Capture(threading.Thread):
    """Reads the camera into the slot until halted; reopens it with backoff when it fails.

    Owns the camera it reads, closes it when done. Counters are written here only and read by the
    processing thread as plain ints (a slightly stale read is harmless).
    """

    def __init__(self, camera: Camera, open_camera: Callable[[], Camera], slot: FrameSlot,
                 config: EdgeConfig, clock: Clock, url: str) -> None:
        super().__init__(name=f"capture {url}", daemon=True)
        self.camera: Camera | None = camera
        self.open_camera = open_camera
        self.slot = slot
        self.config = config
        self.clock = clock
        self.url = url
        self.size = tuple(camera.size)
        self.halt = threading.Event()
        self.captured = 0
        self.lost = 0
        self.failures = 0
        self.reopens = 0
        self.late = 0
        self.behind = 0
        self.ended = False
        self.error: BaseException | None = None
        self.in_call_since_ns: int | None = None   # when the camera call now running began (None: none)
        self.paced = bool(getattr(camera, "paced", True))
        fps = float(getattr(camera, "fps", 0.0) or 0.0)
        self._late_ns = round(_LATE_PERIODS * 1e9 / fps) if fps > 0 else None

    def run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # handed to the processing thread, which re-raises it
            self.error = exc
        finally:
            self._close()
            self.slot.close()

    def _close(self) -> None:
        camera, self.camera = self.camera, None
        if camera is not None:
            try:
                camera.close()
            except (HalError, OSError) as exc:
                logger.warning("%s: closing the camera failed: %s", self.url, exc)

    def _loop(self) -> None:
        delay_s = self.config.reopen_initial_s
        previous_seq: int | None = None
        pending_lost = 0
        while not self.halt.is_set():
            if self.camera is None:
                if not self.clock.sleep_until(self.clock.now_ns() + round(delay_s * 1e9), self.halt):
                    return
                delay_s = self._reopen(delay_s)
                if self.camera is None:
                    continue
                previous_seq, pending_lost = None, pending_lost + 1  # the outage lost frames, how many unknown
            try:
                self.in_call_since_ns = self.clock.now_ns()
                frame = self.camera.read()
            except EndOfStream:
                logger.info("camera %s: its stream ended", self.url)
                self.ended = True
                return
            except (HalError, OSError) as exc:
                self.failures += 1
                logger.warning("camera %s failed: %s; reopening in %.1f s", self.url, _one_line(exc), delay_s)
                self._close()
                continue
            finally:
                self.in_call_since_ns = None
            delay_s = self.config.reopen_initial_s  # a good frame: the camera works again
            lost = max(0, int(frame.meta.get("lost", 0) or 0))
            if previous_seq is not None and frame.seq != previous_seq + 1 and not lost:
                # A gap (or a restart) in seq that the backend did not explain itself.
                lost = max(1, frame.seq - previous_seq - 1)
            previous_seq = frame.seq
            self.lost += lost
            self.captured += 1
            if self.paced and self._late_ns is not None and self.clock.now_ns() - frame.t_capture_ns > self._late_ns:
                self.late += 1
            self.behind = int(getattr(self.camera, "skipped", 0) or 0)
            self.slot.put(frame, lost + pending_lost, self.halt)
            pending_lost = 0

    def responsive(self, now_ns: int) -> bool:
        """Alive and not stuck in one camera call for `_HUNG_S` (waiting out a backoff is fine)."""
        since = self.in_call_since_ns
        return self.is_alive() and (since is None or now_ns - since < _HUNG_S * 1e9)

    def _reopen(self, delay_s: float) -> float:
        """Try once to reopen; returns the wait before the next attempt."""
        next_s = min(2 * delay_s, self.config.reopen_max_s)
        try:
            self.in_call_since_ns = self.clock.now_ns()
            camera = self.open_camera()
        except (HalError, OSError) as exc:
            self.failures += 1
            logger.warning("camera %s: cannot reopen it: %s; retrying in %.1f s", self.url, _one_line(exc), next_s)
            return next_s
        finally:
            self.in_call_since_ns = None
        if tuple(camera.size) != self.size:
            camera.close()
            self.failures += 1
            logger.error("camera %s: reopened with %d×%d frames, the background and calibration are for "
                         "%d×%d; fix the camera's mode; retrying in %.1f s", self.url, *camera.size, *self.size, next_s)
            return next_s
        self.camera = camera
        self.reopens += 1
        logger.info("camera %s: reopened", self.url)
        return next_s


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _flags(frame: Frame, lost: int) -> int:
    flags = wire.FLAG_FRAMES_LOST if lost else 0
    if frame.meta.get("t_source") == "arrival":
        flags |= wire.FLAG_ARRIVAL_TIME
    if frame.meta.get("damaged"):
        flags |= wire.FLAG_DAMAGED_FRAME
    return flags


def run(open_camera: Callable[[], Camera], sender: Sender, perception: Perception, config: EdgeConfig, *,
        clock: Clock, camera: Camera | None = None, frames: int | None = None,
        stop: threading.Event | None = None, sync: Any = None, notifier: Notifier | None = None,
        setup: Any = None) -> AgentStats:
    """Capture, extract and send until `frames` packets went out, `stop` is set or the camera ends.

    open_camera: makes a new camera (the first, unless `camera` is given, and every reopen).
    camera: an already opened camera to start with (the CLI opens one to check the background
    size against it). The agent owns the cameras: it closes every one it read from. The sender
    stays open (the caller's). perception: `prepare_perception` for the camera's frame size.
    Errors opening the first camera propagate; later camera failures are logged and retried.
    sync: the `hal.clocksync.SyncClient` running on the sender's link (the caller starts and
    closes it), for the stats line and the end-of-stream's epoch, and the host's corrections:
    before each frame the newest one is applied (the tracker's hands or feet renamed, its view of
    the subject updated), so the 2-D tracking continues under the names every view agrees on;
    None without clock sync. notifier: systemd's (`hal.sdnotify`): READY, STATUS, WATCHDOG and
    STOPPING as the module docstring says; None: none. setup: the console's set-up of this edge
    (`edge.setup.EdgeSetup`, started by the caller): it is offered every frame and its blobs, and
    a perception it made from new models is used from the next frame on; None: none.
    Returns the run's statistics (also logged as the final summary line).
    """
    if frames is not None and frames < 0:
        raise ValueError(f"frames must be >= 0, not {frames}")
    stop = stop if stop is not None else threading.Event()
    notifier = notifier if notifier is not None else Notifier({})   # {}: no socket, every call a no-op
    camera = camera if camera is not None else open_camera()
    url = getattr(camera, "url", "") or config.camera
    width, height = config.calibrated_size or tuple(camera.size)
    camera_id = config.camera_id if config.camera_id is not None else 0
    slot = FrameSlot(block=not getattr(camera, "paced", True))
    capture = _Capture(camera, open_camera, slot, config, clock, url)
    timings = _Timings()
    interval_ns = round(config.stats_interval_s * 1e9)
    processed = sent = send_errors = corrected = 0
    # The counter's high half: this process's epoch (hal.wire), so a restarted edge's packets are
    # newer than its last run's and a replay of those is refused (host.receiver).
    epoch = getattr(sync, "epoch", None)
    epoch = auth.new_epoch() if epoch is None else epoch
    host_view: float | None = None
    last_seq, last_capture_ns = 0, 0
    state: TrackState | None = None
    ended = "frames"
    t_start_ns = t_report_ns = clock.now_ns()
    processed_at_report = 0

    def snapshot(stage_ms: Mapping[str, float], latency_ms: float) -> AgentStats:
        return AgentStats(frames=processed, captured=capture.captured, drops=slot.overwritten, lost=capture.lost,
                          sent=sent, send_errors=send_errors, camera_failures=capture.failures,
                          reopens=capture.reopens, elapsed_s=(clock.now_ns() - t_start_ns) / 1e9,
                          stage_ms=stage_ms, latency_ms=latency_ms, ended=ended, late=capture.late, behind=capture.behind,
                          renamed=corrected, view_deg=host_view,
                          sync=sync.stats().summary() if sync is not None else "")

    def report_if_due(now_ns: int) -> None:
        # Also called while waiting for frames, so a dead camera still shows in the log (0 fps).
        nonlocal t_report_ns, processed_at_report
        if now_ns - t_report_ns < interval_ns:
            return
        fps = (processed - processed_at_report) * 1e9 / (now_ns - t_report_ns)
        stages, latency = timings.medians(timings.interval)
        logger.info("camera %d: %.1f fps; %s; %s", camera_id, fps, _format_stages(stages, latency),
                    snapshot(stages, latency).counts())
        # systemctl status shows one line: the figures an operator looks at first.
        notifier.status(f"{fps:.1f} fps, latency {latency:.1f} ms, drops {slot.overwritten}, send errors "
                        f"{send_errors}, camera failures {capture.failures}, reopens {capture.reopens}")
        timings.reset_interval()
        t_report_ns, processed_at_report = now_ns, processed

    logger.info("camera %d %s: %d×%d frames -> 2DPM at %d×%d -> %s (centroids in %d×%d px)", camera_id, url,
                *camera.size, *perception.processing_size, config.host or getattr(sender, "url", "sender"), width, height)
    capture.start()
    completed = False
    try:
        while frames is None or processed < frames:
            t_wait_ns = clock.now_ns()
            got = None
            while got is None and not stop.is_set() and not slot.closed:
                got = slot.take(_POLL_S)
                if got is None:
                    now_ns = clock.now_ns()
                    report_if_due(now_ns)
                    if capture.responsive(now_ns):
                        notifier.watchdog(now_ns)
            if got is None:
                ended = "stopped" if stop.is_set() else "camera ended"
                break
            frame, lost = got
            correction = sync.take_correction() if sync is not None else None
            if correction is not None:
                if state is not None and (correction.swap_hands or correction.swap_feet):
                    state = swap_names(state, correction.swap_hands, correction.swap_feet)
                    corrected += 1
                if correction.view_deg is not None:
                    perception = perception.with_view(correction.view_deg)
                    host_view = correction.view_deg
            if setup is not None:
                fresh = setup.take_perception()
                if fresh is not None:    # new models from the console: this frame on, the view kept
                    perception = fresh if host_view is None else fresh.with_view(host_view)
            t_got_ns = clock.now_ns()
            image = resize_to(frame.image, perception.processing_size)
            t_resized_ns = clock.now_ns()
            blobs, state = extract_blobs(image, perception, state)
            t_processed_ns = clock.now_ns()
            t_sent_ns = clock.now_ns()
            data = wire.encode(wire.BlobPacket(
                camera_id=camera_id, seq=frame.seq & 0xFFFFFFFF, counter=(epoch << 32) | (processed & 0xFFFFFFFF),
                t_capture_ns=frame.t_capture_ns,
                t_processed_ns=t_processed_ns, t_sent_ns=t_sent_ns, width=width, height=height, blobs=tuple(blobs),
                flags=_flags(frame, lost)))
            if sender.send(data):
                sent += 1
            else:
                send_errors += 1
            t_done_ns = clock.now_ns()
            if setup is not None:
                setup.offer(frame.image, frame.t_capture_ns, tuple(blobs), t_done_ns, frame.seq)
            processed += 1
            if processed == 1:
                # Camera open, models right, first packet out: the service is doing its job.
                notifier.ready(f"camera {camera_id}: {url} -> {config.host or getattr(sender, 'url', 'sender')}")
            notifier.watchdog(t_done_ns)
            last_seq, last_capture_ns = frame.seq, frame.t_capture_ns
            timings.add(wait=t_got_ns - t_wait_ns, resize=t_resized_ns - t_got_ns, **{"2dpm": t_processed_ns - t_resized_ns},
                        send=t_done_ns - t_sent_ns, latency=t_sent_ns - frame.t_capture_ns)
            report_if_due(t_done_ns)
        completed = True
    finally:
        if completed:
            notifier.stopping()
        capture.halt.set()
        capture.join(_JOIN_S)
        if capture.is_alive():
            logger.warning("camera %s: the capture thread did not stop within %.0f s", url, _JOIN_S)
        reason = _END_REASONS[ended] if completed and capture.error is None else wire.EndReason.FAILED
        end = wire.encode_message(wire.EndOfStream(
            camera_id=camera_id, epoch=epoch, counter=(epoch << 32) | (processed & 0xFFFFFFFF),
            last_seq=last_seq & 0xFFFFFFFF, frames=processed, t_last_capture_ns=last_capture_ns, reason=reason))
        for _ in range(_END_COPIES):
            sender.send(end)
    if capture.error is not None:
        raise capture.error
    stats = snapshot(*timings.medians(timings.run))
    logger.info("camera %d %s: %s: %s", camera_id, url, _ENDINGS[ended], stats.summary())
    return stats

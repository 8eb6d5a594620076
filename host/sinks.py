# SPDX-License-Identifier: MIT
"""Pose sinks off the capture→pose path: each consumer (a file exporter, a live stream) on its
own thread, so a slow disk or receiver never delays a pose, with counts the console shows.

    sink = BackgroundSink(writer, "VMC", policy=LATEST, depth=2)   # writer: write/flush/close
    loop.run(..., sinks=[sink, ...])                               # sink(pose): O(1), never waits
    sink.stats()        # SinkStats: poses in, written, dropped, errors, CPU ms per pose
    sink.close()        # the waiting poses are written, then writer.close()

What a full queue does (`policy`):

* ``DROP_NEW`` (live files: BVH, CSV, TRC, C3D, video; LSL): the new pose is dropped and counted,
  the ones waiting are kept, so a file's frames stay contiguous runs;
* ``LATEST`` (live streams to an avatar or a robot-like receiver: VMC, OSC): the oldest waiting
  pose is dropped and counted, so the receiver always gets the newest (latest value wins);
* ``BLOCK`` (offline export: nothing is live to be kept waiting): the caller waits, nothing is lost.

The cost a sink reports is its thread's own CPU time per pose written (``time.thread_time_ns``
around ``write``), the median of the last `COST_WINDOW`: what the sink takes from the cores the
fusion shares, not its wall time, which a busy machine inflates.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from hal.errors import ConfigError

__all__ = ["BackgroundSink", "SinkStats", "PoseWriter", "DROP_NEW", "LATEST", "BLOCK", "COST_WINDOW"]

logger = logging.getLogger("blobcap-host")

DROP_NEW = "drop-new"
LATEST = "latest"
BLOCK = "block"
_POLICIES = (DROP_NEW, LATEST, BLOCK)
COST_WINDOW = 256


class PoseWriter(Protocol):
    def write(self, pose: Any) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SinkStats:
    """One sink's counts. poses: handed to it; written: the writer took them; dropped: lost to a
    full queue (policy); errors: the writer failed (it stops at the first); cost_ms: the median
    CPU time of a write (None before the first); waiting: poses in the queue now; detail: the
    writer's own `stats()` where it has one (a stream's per-destination datagram counts)."""

    name: str
    poses: int
    written: int
    dropped: int
    errors: int
    cost_ms: float | None
    waiting: int
    detail: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class BackgroundSink:
    """A pose sink that hands each pose to `writer` on its own thread (module docstring).
    name: shown in the console and the log ("BVH", "VMC"). policy: DROP_NEW, LATEST or BLOCK.
    depth: poses that may wait. The writer
    is flushed about every `flush_interval_s` and closed by `close`."""

    _END = object()

    def __init__(self, writer: PoseWriter, name: str, *, policy: str = DROP_NEW, depth: int = 1024,
                 flush_interval_s: float = 1.0) -> None:
        if policy not in _POLICIES:
            raise ValueError(f"policy must be one of {', '.join(_POLICIES)}, not {policy!r}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1, not {depth}")
        self.writer = writer
        self.name = name
        self.policy = policy
        self.depth = depth
        self.poses = 0
        self.written = 0
        self.dropped = 0
        self.errors = 0
        self._costs: collections.deque[int] = collections.deque(maxlen=COST_WINDOW)
        self._waiting: collections.deque[Any] = collections.deque()
        self._cond = threading.Condition()
        self._ending = False
        self._flush_s = flush_interval_s
        self._thread = threading.Thread(target=self._run, name=f"blobcap-sink-{name}", daemon=True)
        self._thread.start()

    def __call__(self, pose: Any) -> None:
        with self._cond:
            if self._ending:
                return
            self.poses += 1
            if len(self._waiting) >= self.depth:
                if self.policy == BLOCK:
                    while len(self._waiting) >= self.depth and not self._ending:
                        self._cond.wait()
                else:
                    if self.dropped == 0:
                        logger.warning("%s sink is not keeping up: poses are dropped", self.name)
                    self.dropped += 1
                    if self.policy == DROP_NEW:
                        return
                    self._waiting.popleft()       # LATEST: the newest replaces the oldest
            self._waiting.append(pose)
            self._cond.notify_all()

    def _take(self) -> tuple[bool, Any]:
        """(ending, pose or None): the next pose, waiting at most the flush interval."""
        with self._cond:
            if not self._waiting and not self._ending:
                self._cond.wait(self._flush_s)
            if self._waiting:
                pose = self._waiting.popleft()
                self._cond.notify_all()            # a BLOCK caller may go on
                return False, pose
            return self._ending, None

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_s
        while True:
            ending, pose = self._take()
            if ending:
                return
            if pose is not None and self.errors == 0:
                t0 = time.thread_time_ns()
                try:
                    self.writer.write(pose)
                    self.written += 1
                except Exception:  # noqa: BLE001 - a failing sink must not stop the capture
                    self.errors += 1
                    logger.exception("%s sink failed; it stops here", self.name)
                self._costs.append(time.thread_time_ns() - t0)
            if time.monotonic() >= next_flush and self.errors == 0:
                next_flush = time.monotonic() + self._flush_s
                try:
                    self.writer.flush()
                except Exception:  # noqa: BLE001
                    self.errors += 1
                    logger.exception("%s sink failed; it stops here", self.name)

    def stats(self) -> SinkStats:
        """The counts now (any thread)."""
        costs = list(self._costs)
        own = getattr(self.writer, "stats", None)
        detail = own() if callable(own) else None
        return SinkStats(name=self.name, poses=self.poses, written=self.written, dropped=self.dropped,
                         errors=self.errors, cost_ms=float(np.median(costs)) / 1e6 if costs else None,
                         waiting=len(self._waiting), detail=detail if isinstance(detail, dict) else None)

    def close(self) -> None:
        """Write what waits, stop the thread, close the writer (ConfigError if a file cannot be finished)."""
        with self._cond:
            self._ending = True
            self._cond.notify_all()
        self._thread.join()
        try:
            self.writer.close()
        except ConfigError:
            raise
        except OSError as exc:
            raise ConfigError(f"{self.name} sink: cannot finish the file ({exc.strerror or exc})") from exc
        except Exception as exc:  # noqa: BLE001 - one sink's bug must not lose the run's summary and report
            self.errors += 1
            logger.error("%s sink: closing it failed (%s: %s); what it wrote may be incomplete", self.name,
                         type(exc).__name__, exc)
            return
        if self.dropped:
            logger.warning("%s sink: %d of %d poses dropped (it did not keep up)", self.name, self.dropped, self.poses)
        elif self.poses:
            cost = self.stats().cost_ms
            logger.info("%s sink: %d poses written%s", self.name, self.written,
                        "" if cost is None else f", {cost:.2f} ms CPU a pose")

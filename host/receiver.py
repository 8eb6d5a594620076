# SPDX-License-Identifier: MIT
"""Receiving blob packets: decoding, per-camera link statistics, and grouping the views of one instant.

Two layers:

* `Assembler`, pure and clock-driven: `push(packet, t_received_ns)` and `poll(now_ns)` return the
  groups that became ready. Time is only what the caller passes in, so tests drive it with a
  FakeClock and synthetic packets.
* `Receiver`, thin: owns a `hal.link` receiver (``udp://0.0.0.0:5005``), decodes datagrams with
  `hal.wire.decode`, counts the bad ones and feeds the Assembler. Either call `next_groups(timeout_s)`
  from the loop, or `start()` a thread and `get(timeout_s)` groups from a bounded hand-off (oldest
  dropped and counted when fusion falls behind: DESIGN.md section 5, nothing blocks fusion).
  An optional `ReceiverTap` sees every datagram `handle` lets past the rig key (raw bytes,
  before decoding) and every `poll` between datagrams, in order: `host.recording.record` logs them so a
  replay repeats the grouping exactly.

Grouping rule (DESIGN.md section 5, hal.md section 3.3):

* A packet's instant is its capture time on the host clock: the edge's clock model
  (`hal.clock.ClockModel`, from the edge's clock-sync requests, `hal.clocksync`) applied to
  ``t_capture_ns``. Until an edge has reported a model its clock is taken to be the host's (one
  machine); `Assembler.set_offset` fixes a constant offset instead (tests, old recordings).
* A packet joins the open group whose reference time is nearest, if that is within half a frame
  period; otherwise it opens a new group. A group's reference time, the instant it is fused at,
  lies on the frame grid of the *reference camera* (the lowest id alive): its newest frame's
  capture time plus whole periods; the reference's own frames (and every frame before any
  reference has reported) are their own instant. For triggered cameras that is every member's
  capture time; free-running cameras, up to a period apart, are grouped one frame each around
  the reference's instants, and fusion moves each view to that instant (`host.align`). At most one
  packet per camera per group: a second one keeps whichever is nearer the reference time and the
  other is counted as ``superseded``.
* A group is emitted when every live camera has reported ("complete"); or, with
  ``emit_overtaken``, when every live camera missing from it has already sent a later frame, beyond
  the group's window, so nothing more can come for it ("overtaken"); or when its deadline passes
  ("deadline"): each missing camera's frame for the group's instant is expected at that camera's
  own frame grid (its newest frame plus whole periods, nearest the instant) plus its usual
  latency (median of its recent packets), and the group waits for the latest of those plus
  ``deadline_ns`` (default half a frame period). For triggered cameras that is half a period
  after the first packet arrived; a free-running camera that captures later in the period is
  waited for as much later as it captures, no longer. Groups are emitted
  in capture-time order: emitting a group first emits every older open group ("flushed"), and more
  than ``max_open`` open groups emit the oldest ("overflow").
* A camera silent for more than ``dead_after_ns`` (1 s) is dead and not waited for: a dead camera
  costs each group at most one deadline, for one second, and then nothing. It is alive again as
  soon as it reports. Cameras never heard from count as alive from the assembler's first call, so
  a camera that never starts is given the same second. An edge that syncs its clock but has not
  sent a frame yet is starting (its camera opening, a replay waiting for its timeline, a shared
  start instant still ahead): its camera counts as alive while it syncs, for up to
  ``start_grace_ns`` (10 s) after its first sync request, so that the first instants of a run
  wait for every starting camera instead of being emitted with whichever camera's frame came
  first.
* A packet whose instant was already emitted (no open group matches it and it is not later than
  half a period after the last emitted reference time) is ``late``: counted, dropped, never used.
* A packet whose host-clock capture time is more than ``max_clock_error_ns`` from its arrival
  time (default 1 s, ahead or behind) is counted as ``bad_time`` and dropped: an edge on another
  machine without clock sync would otherwise open a group of its own for every frame. The
  warning names the likely cause: no clock sync from that edge, capture times falling behind (the
  edge or its source is slower than real time), or ahead (a replay at rate=max).
* An end-of-stream message (`hal.wire.EndOfStream`) marks its camera ended: not waited for from
  then on, and `all_ended` once every camera has ended (``blobcap-host run --until-end``). A
  blob packet from it later (a restarted edge) makes it live again.

Clock sync (`hal.clocksync`): a sync request carries the edge's clock model, which the camera's
capture times are converted with from then on, and is answered at once (t1 = its arrival
stamp, t2 = just before the reply leaves). A request may also ask where a replayed take plays
(`Timelines`): the host places every take of one recorded clock ("domain") on one timeline,
starting it once every camera of the rig has asked, or `timeline_gather_ns` after the first
did, a lead of `timeline_lead_ns` ahead, the earliest first frame of the domain at its start.
A camera that asks later, while the timeline still plays, joins it; once every camera that
played it has ended or died, the next request starts a new one.

Link statistics per camera come from the packet ``counter``, strictly increasing per sender (the
frame ``seq`` restarts when an edge reopens its camera). Its high 32 bits are the edge process's
epoch (`hal.auth.new_epoch`): a newer epoch is the edge restarting (``restarts``; the window starts
again), an older one a replay of an earlier run (``stale_epoch``, dropped). Within an epoch the
counter runs through a window of the last 1024 (RFC 6479's replay window): a forward gap counts as
lost (a gap of more than `MAX_GAP` is a counter jump, not loss: ``counter_jumps``), a counter below
the highest seen and not seen before is reordered (and no longer lost), one seen before, or older
than the window, is a duplicate (dropped). (Epoch 0, senders before the rig key: a counter going
back with a newer capture time is the sender restarting.) Only packets that are authentic (with a
rig key), from a rig camera and timely (not ``bad_time``) touch a camera's counters, loss, restart
detection or liveness, so a forged, replayed or mistimed packet cannot move them. Packets from camera
ids not in the rig are counted per id and dropped; datagrams that do not decode are counted per
camera when their source address has sent that camera's packets before, else per source address;
datagrams the rig key refuses (`Receiver` with `key`) are counted per source and cause
(``auth_failed``) before anything else looks at them. Warnings about any of these are rate-limited:
one line per camera (or source) per cause every `WARN_EVERY_NS`, saying how many were not logged.
"""

from __future__ import annotations

import collections
import itertools
import logging
import statistics
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Protocol

from hal import auth, wire
from hal.clock import IDENTITY, Anchor, Clock, ClockModel, SystemClock, clock_id, domain_id
from hal.link import open_receiver
from hal.wire import FLAG_DAMAGED_FRAME, FLAG_FRAMES_LOST, BlobPacket, decode_message

__all__ = ["REASONS", "Group", "CameraStats", "ReceiverStats", "Assembler", "ReceiverConfig", "Receiver",
           "ReceiverTap", "camera_ids_of", "listen_key", "is_loopback"]

logger = logging.getLogger(__name__)

REASONS = ("complete", "overtaken", "deadline", "flushed", "overflow")

_RATE_WINDOW_NS = 1_000_000_000   # packets/s over the last second
_MAX_KEYS = 64                    # distinct unknown ids / bad sources remembered (the rest pooled)
_OTHER = "other"
_DRAIN = 255                      # datagrams handled per poll when they queue up
MAX_GAP = 1 << 16                 # a larger forward jump of the counter is not loss (36 min at 30 fps)
WARN_EVERY_NS = 5_000_000_000     # one warning line per camera/source per cause this often


def _count_capped(table: dict, key: Any, pooled: Any) -> Any:
    """Count one more for `key` in `table`, pooling new keys under `pooled` once `_MAX_KEYS` are
    held (a flood of new ids or addresses must not grow it without bound) -> the key counted."""
    if key not in table and len(table) >= _MAX_KEYS:
        key = pooled
    table[key] = table.get(key, 0) + 1
    return key


class _Warnings:
    """Rate-limited logging: one line per key every `every_ns`, the next line saying how many
    were held back. Time is the caller's (arrival stamps), so replays log alike."""

    def __init__(self, every_ns: int = WARN_EVERY_NS) -> None:
        self.every_ns = every_ns
        self._last: dict[Any, int] = {}
        self._held: dict[Any, int] = {}

    def __call__(self, key: Any, now_ns: int, level: int, message: str, *args: Any) -> None:
        if key not in self._last and len(self._last) >= 4 * _MAX_KEYS:
            key = _OTHER   # a flood of new keys must not grow this without bound
        last = self._last.get(key)
        if last is not None and now_ns - last < self.every_ns:
            self._held[key] = self._held.get(key, 0) + 1
            return
        held = self._held.pop(key, 0)
        self._last[key] = now_ns
        if held:
            message += f" ({held} more like it not logged)"
        logger.log(level, message, *args)


@dataclass(frozen=True, eq=False)
class Group:
    """The views of one instant, as emitted.

    index: emission number (0, 1, ...). t_ref_ns: the instant, host clock: the capture time of
    the packet that opened the group. packets, t_received_ns, t_capture_ns: by camera id, the
    packet, its arrival time and its host-clock capture time. t_processed_ns, t_sent_ns: by
    camera id, the packet's edge stage times on the host clock (its clock model applied). expected: the cameras alive when it
    was emitted. complete: every one of them is in it. reason: one of REASONS.
    t_first_received_ns: arrival of its first packet. t_emitted_ns: when it was emitted.
    """

    index: int
    t_ref_ns: int
    packets: Mapping[int, BlobPacket]
    t_received_ns: Mapping[int, int]
    t_capture_ns: Mapping[int, int]
    expected: tuple[int, ...]
    complete: bool
    reason: str
    t_first_received_ns: int
    t_emitted_ns: int
    t_processed_ns: Mapping[int, int] = field(default_factory=lambda: MappingProxyType({}))
    t_sent_ns: Mapping[int, int] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def cameras(self) -> tuple[int, ...]:
        return tuple(sorted(self.packets))

    @property
    def missing(self) -> tuple[int, ...]:
        """Cameras alive at emission that are not in the group."""
        return tuple(c for c in self.expected if c not in self.packets)

    @property
    def skew_ns(self) -> int:
        """Spread of the member capture times (host clock)."""
        t = self.t_capture_ns.values()
        return max(t) - min(t)

    @property
    def wait_ns(self) -> int:
        """How long the group waited: emission minus its first packet's arrival."""
        return self.t_emitted_ns - self.t_first_received_ns


@dataclass(frozen=True)
class CameraStats:
    """One camera's link, at a snapshot. Counts are since start; rates over the last second.

    received: packets accepted (not duplicates). lost: counter gaps not filled by reordered
    packets. loss_ratio: lost / (received + lost). late: arrived after their group was emitted.
    superseded: a second packet for a group that already had one from this camera. bad_time:
    capture time too far from arrival (clock offset). malformed: datagrams from this camera's
    address that did not decode. edge_lost_frames, damaged_frames: packets whose flags say the
    edge lost frames before, or the frame was damaged. latency_ms: median arrival minus capture
    (host clock) over recent packets. silent_s: since the last packet (None: never heard).
    offset_ns: the clock offset now (host − edge). clock: the edge's clock model (state 0: none
    reported; then this camera's capture times are taken as host times). deaths: times it went
    silent for dead_after after it had been heard (not counting one never heard yet). sync_requests: clock-sync
    requests answered. ended: the edge said its stream ended. stale_epoch: authentic packets of
    an earlier edge start (a replay), dropped. counter_jumps: forward counter gaps beyond MAX_GAP
    (not counted as loss).
    """

    camera_id: int
    alive: bool
    received: int
    lost: int
    loss_ratio: float
    reordered: int
    duplicates: int
    late: int
    superseded: int
    bad_time: int
    malformed: int
    restarts: int
    deaths: int
    edge_lost_frames: int
    damaged_frames: int
    packets_per_s: float
    latency_ms: float | None
    last_seen_ns: int | None
    silent_s: float | None
    last_seq: int | None
    last_counter: int | None
    offset_ns: int
    clock: ClockModel = IDENTITY
    sync_requests: int = 0
    ended: bool = False
    stale_epoch: int = 0
    counter_jumps: int = 0

    @property
    def clock_synced(self) -> bool:
        return self.clock.synced


@dataclass(frozen=True)
class ReceiverStats:
    """A snapshot for the console and the run report (frozen: safe to hand to another thread)."""

    t_ns: int
    cameras: tuple[CameraStats, ...]
    groups: int
    groups_by_reason: Mapping[str, int]
    mean_cameras_per_group: float
    open_groups: int
    unknown_cameras: Mapping[int, int]
    malformed: int
    malformed_by_source: Mapping[str, int]
    datagrams: int = 0
    handoff_dropped: int = 0
    kernel_dropped: int | None = None
    auth_failed: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))
    auth_failed_by_source: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))

    def camera(self, camera_id: int) -> CameraStats:
        for c in self.cameras:
            if c.camera_id == camera_id:
                return c
        raise KeyError(f"camera {camera_id} is not in the rig's camera list")

    @property
    def alive(self) -> tuple[int, ...]:
        return tuple(c.camera_id for c in self.cameras if c.alive)

    def summary(self) -> str:
        """One line: cameras alive, rates, loss, groups, the bad things."""
        n = len(self.cameras)
        pps = sum(c.packets_per_s for c in self.cameras)
        rec = sum(c.received for c in self.cameras)
        lost = sum(c.lost for c in self.cameras)
        complete = self.groups_by_reason.get("complete", 0)
        late = sum(c.late for c in self.cameras)
        dup = sum(c.duplicates for c in self.cameras)
        parts = [f"cameras {len(self.alive)}/{n} alive", f"{pps:.1f} pkt/s",
                 f"loss {100.0 * lost / max(1, rec + lost):.1f}%",
                 f"groups {self.groups} ({100.0 * complete / max(1, self.groups):.0f}% complete, "
                 f"{self.mean_cameras_per_group:.1f} views)"]
        for name, value in (("late", late), ("duplicates", dup), ("malformed", self.malformed),
                            ("unknown camera", sum(self.unknown_cameras.values())),
                            ("auth failed", sum(self.auth_failed.values())),
                            ("stale epoch", sum(c.stale_epoch for c in self.cameras)),
                            ("hand-off dropped", self.handoff_dropped),
                            ("dropped by the kernel (not blobcap, or buffer full)", self.kernel_dropped or 0)):
            if value:
                parts.append(f"{name} {value}")
        dead = [c.camera_id for c in self.cameras if not c.alive and not c.ended]
        if dead:
            parts.append("dead: " + ", ".join(map(str, dead)))
        ended = [c.camera_id for c in self.cameras if c.ended]
        if ended:
            parts.append("ended: " + ", ".join(map(str, ended)))
        synced = [c for c in self.cameras if c.clock.synced]
        if synced:
            worst = max(synced, key=lambda c: c.clock.uncertainty_ns)
            parts.append(f"clock sync {len(synced)}/{n} (worst ±{worst.clock.uncertainty_ns / 1e3:.0f} µs)")
        bad_time = sum(c.bad_time for c in self.cameras)
        if bad_time:
            parts.append(f"bad time {bad_time}")
        return "; ".join(parts)


class _Camera:
    """One camera's mutable bookkeeping inside the Assembler."""

    def __init__(self, camera_id: int, offset_ns: int, window: int) -> None:
        self.id = camera_id
        self.clock = ClockModel(offset_ns=offset_ns) if offset_ns else IDENTITY
        self.sync_epoch: int | None = None
        self.sync_requests = 0
        self.first_sync_ns: int | None = None
        self.last_sync_ns: int | None = None
        self.source: str | None = None   # where its accepted packets come from (host → edge replies)
        self.ended = False
        self.alive = True
        self.last_seen_ns: int | None = None
        self.last_counter: int | None = None
        self.epoch: int | None = None          # the high half of the counter (the edge start)
        self.sync_exchange: int | None = None  # the newest sync exchange taken in sync_epoch
        self.last_seq: int | None = None
        self.newest_capture_ns: int | None = None     # edge clock
        self.seen: set[int] = set()
        self.seen_order: collections.deque[int] = collections.deque()
        self.window = window
        self.arrivals: collections.deque[int] = collections.deque(maxlen=1024)
        self.latencies: collections.deque[int] = collections.deque(maxlen=64)
        self.latency_ns: int | None = None   # median of the last few: when its next frame is due
        self.margin_ns: int | None = None    # how long past that to wait for it (adaptive deadline)
        self.counts = dict.fromkeys(("received", "lost", "reordered", "duplicates", "late", "superseded",
                                     "bad_time", "malformed", "restarts", "deaths", "edge_lost_frames",
                                     "damaged_frames", "stale_epoch", "counter_jumps"), 0)

    def remember(self, counter: int) -> None:
        self.seen.add(counter)
        self.seen_order.append(counter)
        if len(self.seen_order) > self.window:
            self.seen.discard(self.seen_order.popleft())

    def _forget_counters(self, last: int | None) -> None:
        """A restarted sender: its counter window starts again (from `last`)."""
        self.seen.clear()
        self.seen_order.clear()
        self.last_counter = last

    def sequence(self, packet: BlobPacket, warn: "_Warnings", now_ns: int) -> bool:
        """Account for the packet's counter; False for a duplicate, a replay or an earlier edge
        start's packet (to be dropped). Called only for authentic, timely packets."""
        c, n = packet.counter, self.counts
        epoch = c >> 32
        if self.epoch is not None and epoch != self.epoch:
            if self.epoch and not (epoch and auth.epoch_newer(epoch, self.epoch)):
                n["stale_epoch"] += 1
                warn((self.id, "stale epoch"), now_ns, logging.WARNING,
                     "camera %d: packets of an earlier edge start (epoch %08x, now %08x): a replay, dropped; "
                     "if that edge's wall clock was set back, restart it once more", self.id, epoch, self.epoch)
                return False
            n["restarts"] += 1
            warn((self.id, "restart"), now_ns, logging.INFO, "camera %d: a new edge start (epoch %08x after %08x)",
                 self.id, epoch, self.epoch)
            self._forget_counters(None)
        self.epoch = epoch
        if self.last_counter is None or c > self.last_counter:
            if self.last_counter is not None:
                gap = c - self.last_counter - 1
                if gap > MAX_GAP:
                    n["counter_jumps"] += 1
                    warn((self.id, "jump"), now_ns, logging.WARNING, "camera %d: its packet counter jumped by "
                         "%d: not counted as loss", self.id, gap)
                else:
                    n["lost"] += gap
            self.last_counter = c
        elif not epoch and self.newest_capture_ns is not None and packet.t_capture_ns > self.newest_capture_ns:
            # An epoch-0 sender (before the rig key) restarted from 0: the counter went back but the
            # frame is newer than any seen. (Checked before duplicates: a duplicate repeats an old
            # capture time.)
            n["restarts"] += 1
            warn((self.id, "restart"), now_ns, logging.INFO, "camera %d: packet counter restarted (%d after %d): "
                 "the edge restarted", self.id, c, self.last_counter)
            self._forget_counters(c)
        elif c in self.seen:
            n["duplicates"] += 1
            return False
        elif c > self.last_counter - self.window:
            n["reordered"] += 1
            n["lost"] = max(0, n["lost"] - 1)  # it was counted lost when the gap opened
        else:
            n["duplicates"] += 1  # older than the window: cannot tell, so never used
            return False
        self.remember(c)
        return True

    @property
    def offset_ns(self) -> int:
        """host − edge now (at the newest capture time seen)."""
        return self.clock.offset_at(self.newest_capture_ns if self.newest_capture_ns is not None else self.clock.t_ref_ns)

    def newest_host_ns(self) -> int | None:
        return None if self.newest_capture_ns is None else self.clock.to_host(self.newest_capture_ns)


@dataclass
class _Open:
    t_ref_ns: int
    t_first_received_ns: int
    t_first_capture_ns: int
    entries: dict[int, tuple[BlobPacket, int, int, int, int]] = field(default_factory=dict)
    # cid -> (packet, t_rx, t_cap, t_processed, t_sent), times on the host clock


class Assembler:
    """Groups packets of one instant (see the module docstring for the rule). Pure: no clock, no I/O.

    camera_ids: the rig's camera ids (rig indices). period_ns: the frame period. deadline_ns: how
    long after its first packet arrived a group waits at most (None: half a period).
    dead_after_ns: silence after which a camera is not waited for. offsets_ns: per-camera clock
    offsets added to t_capture_ns (edge clock -> host clock), zero when absent.
    emit_overtaken: emit a group as soon as every missing live camera has sent a later frame.
    max_open: open groups kept before the oldest is emitted. counter_window: counters remembered
    per camera for duplicates and reordering. max_clock_error_ns: packets whose host-clock capture
    time is farther than this from their arrival are dropped (None: never). t_start_ns: when the
    cameras that have not reported yet started being waited for (None: the first push or poll).
    timeline_gather_ns, timeline_lead_ns: how long the host waits for the rig's cameras to ask
    for a replay timeline, and how far ahead it starts it (module docstring). start_grace_ns: how
    long an edge that syncs but sends no frames yet counts as starting (alive).
    adaptive_deadline: wait for each missing camera only as long as its own arrivals vary (three
    times the spread p90 − p50 of its last 64 latencies plus 1 ms; at least `min_margin_ns`, at
    most `deadline_ns`) past its expected arrival, instead of `deadline_ns` for every camera: a
    lost view then costs the group a few ms, not half a period. Off by default: a frame that a
    busy PC delays past that margin (a spike above the camera's usual spread) loses its view,
    which the fixed half period would have waited for.
    """

    def __init__(self, camera_ids: Iterable[int], period_ns: int, *, deadline_ns: int | None = None,
                 adaptive_deadline: bool = False, min_margin_ns: int = 2_000_000,
                 dead_after_ns: int = 1_000_000_000, offsets_ns: Mapping[int, int] | None = None,
                 emit_overtaken: bool = True, max_open: int = 16, counter_window: int = 1024,
                 max_clock_error_ns: int | None = 1_000_000_000, t_start_ns: int | None = None,
                 timeline_gather_ns: int = 3_000_000_000, timeline_lead_ns: int = 500_000_000,
                 start_grace_ns: int = 10_000_000_000) -> None:
        ids = [int(c) for c in camera_ids]
        if not ids:
            raise ValueError("an assembler needs at least one camera id")
        if len(set(ids)) != len(ids) or any(not 0 <= c <= 0xFFFF for c in ids):
            raise ValueError(f"camera ids must be distinct integers 0..65535, not {ids}")
        if int(period_ns) <= 0:
            raise ValueError(f"period_ns must be > 0, not {period_ns}")
        deadline_ns = int(period_ns) // 2 if deadline_ns is None else int(deadline_ns)
        if deadline_ns < 0:
            raise ValueError(f"deadline_ns must be >= 0, not {deadline_ns}")
        if int(dead_after_ns) <= 0:
            raise ValueError(f"dead_after_ns must be > 0, not {dead_after_ns}")
        if max_open < 1 or counter_window < 1:
            raise ValueError("max_open and counter_window must be >= 1")
        if max_clock_error_ns is not None and max_clock_error_ns <= 0:
            raise ValueError(f"max_clock_error_ns must be > 0 or None, not {max_clock_error_ns}")
        offsets = dict(offsets_ns or {})
        unknown = set(offsets) - set(ids)
        if unknown:
            raise ValueError(f"clock offsets for cameras not in the list: {sorted(unknown)}")
        self.camera_ids = tuple(ids)
        self.period_ns = int(period_ns)
        self.deadline_ns = deadline_ns
        self.adaptive_deadline = bool(adaptive_deadline)
        self.min_margin_ns = int(min_margin_ns)
        self.dead_after_ns = int(dead_after_ns)
        self.emit_overtaken = bool(emit_overtaken)
        self.max_open = int(max_open)
        self.start_grace_ns = int(start_grace_ns)
        self.max_clock_error_ns = None if max_clock_error_ns is None else int(max_clock_error_ns)
        self._cams = {c: _Camera(c, int(offsets.get(c, 0)), int(counter_window)) for c in ids}
        self._open: list[_Open] = []
        self._t_start_ns = t_start_ns
        self._now_ns: int | None = None
        self._last_emitted_ref: int | None = None
        self._emitted = 0
        self._views = 0
        self._reasons = dict.fromkeys(REASONS, 0)
        self._unknown: dict[int, int] = {}
        self._bad_sources: dict[str, int] = {}
        self._source_camera: dict[str, int] = {}
        self._malformed = 0
        self._auth_failed: dict[str, int] = {}
        self._auth_sources: dict[str, int] = {}
        self._warn = _Warnings()
        self.timelines = Timelines(self, timeline_gather_ns, timeline_lead_ns)

    # -- configuration hooks --------------------------------------------------------------------

    def set_offset(self, camera_id: int, offset_ns: int) -> None:
        """A constant edge->host clock offset for one camera (host = edge + offset)."""
        self._cams[camera_id].clock = ClockModel(offset_ns=int(offset_ns))

    def set_clock(self, camera_id: int, model: ClockModel) -> None:
        """The edge's clock model for one camera (what its sync requests report)."""
        self._cams[camera_id].clock = model

    def offset_ns(self, camera_id: int) -> int:
        return self._cams[camera_id].offset_ns

    def clock(self, camera_id: int) -> ClockModel:
        return self._cams[camera_id].clock

    # -- clock sync and end of stream -------------------------------------------------------------

    def sync_request(self, request: wire.SyncRequest,
                     t_received_ns: int) -> tuple[wire.TimelineState, Anchor | None] | None:
        """Take an edge's sync request (its clock model, its timeline question) -> the timeline's
        state and anchor for the reply. Requests from ids not in the rig still get their answer
        (a recorder syncing to this host is not one of its cameras) but change nothing here.
        None (no answer, nothing changed): a replayed request, of an earlier edge start or an
        exchange already taken, which would put an old clock model back."""
        self._advance(t_received_ns)
        cam = self._cams.get(request.camera_id)
        if cam is not None and not self._fresh_sync(cam, request):
            return None
        if cam is not None:
            cam.sync_requests += 1
            now = self._now_ns
            if cam.first_sync_ns is None or (cam.sync_epoch is not None and cam.sync_epoch != request.epoch):
                cam.first_sync_ns = now
            cam.last_sync_ns = now
            if not cam.alive and cam.last_seen_ns is None and not cam.ended:
                cam.alive = True
                logger.info("camera %d: its edge is up (clock sync); waiting for its frames", cam.id)
            if cam.sync_epoch is not None and cam.sync_epoch != request.epoch:
                logger.info("camera %d: a new edge process (sync epoch %08x)", cam.id, request.epoch)
            cam.sync_epoch = request.epoch
            if request.model.synced:
                cam.clock = request.model
        if not request.timeline_domain:
            return wire.TimelineState.NONE, None
        return self.timelines.request(request.timeline_domain, request.camera_id, request.epoch,
                                      request.timeline_first_ns, self._now_ns)

    def _fresh_sync(self, cam: _Camera, request: wire.SyncRequest) -> bool:
        e, last = request.epoch, cam.sync_epoch
        if last is not None and e != last and last and e and not auth.epoch_newer(e, last):
            cam.counts["stale_epoch"] += 1
            return False
        if last is not None and e == last and cam.sync_exchange is not None and request.exchange <= cam.sync_exchange:
            cam.counts["duplicates"] += 1
            return False
        cam.sync_exchange = request.exchange
        return True

    def end_of_stream(self, message: wire.EndOfStream, t_received_ns: int) -> list[Group]:
        """An edge's end of stream: its camera is not waited for from now -> groups now ready."""
        self._advance(t_received_ns)
        cam = self._cams.get(message.camera_id)
        if cam is not None and not cam.ended:
            cam.ended = True
            logger.info("camera %d: its stream ended (%s) after %d frames", cam.id,
                        message.reason.name.lower().replace("_", " "), message.frames)
        return self._collect(self._now_ns)

    def all_ended(self) -> bool:
        """Every camera's edge has sent its end of stream."""
        return all(c.ended for c in self._cams.values())

    def source_of(self, camera_id: int) -> str | None:
        """The address camera `camera_id`'s accepted packets come from (None: none yet)."""
        cam = self._cams.get(camera_id)
        return None if cam is None else cam.source

    def sync_epoch(self, camera_id: int) -> int | None:
        """The sync epoch (edge process) camera `camera_id` last reported (None: no clock sync)."""
        cam = self._cams.get(camera_id)
        return None if cam is None else cam.sync_epoch

    def ended(self, camera_id: int) -> bool:
        return self._cams[camera_id].ended

    # -- input ----------------------------------------------------------------------------------

    def push(self, packet: BlobPacket, t_received_ns: int, source: str | None = None) -> list[Group]:
        """One decoded packet that arrived at `t_received_ns` (host clock) -> the groups now ready.

        `source` (the sender's "host:port") lets malformed datagrams be attributed to a camera.
        """
        out = self.poll(t_received_ns)
        now = self._now_ns
        cam = self._cams.get(packet.camera_id)
        if cam is None:
            key = _count_capped(self._unknown, packet.camera_id, -1)
            self._warn(("unknown", key), now, logging.WARNING, "packets from camera id %d, which is not in the rig "
                       "(%s): dropped", packet.camera_id, ", ".join(map(str, self.camera_ids)))
            return out
        n = cam.counts
        t_cap = cam.clock.to_host(packet.t_capture_ns)
        if self.max_clock_error_ns is not None and abs(now - t_cap) > self.max_clock_error_ns:
            # Dropped before its counter is looked at: a mistimed packet is no sign of life (a
            # camera whose frames can never join a group must not be waited for, so it goes dead
            # after dead_after_ns like a silent one) and must not move the loss figures.
            n["bad_time"] += 1
            self._warn((cam.id, "bad time"), now, logging.WARNING, "camera %d: %s; its packets are dropped",
                       cam.id, _bad_time_cause(cam, t_cap, now))
            return out
        if not cam.sequence(packet, self._warn, now):
            return out
        if source is not None and len(self._source_camera) < _MAX_KEYS:
            self._source_camera[source] = cam.id
        n["received"] += 1
        n["edge_lost_frames"] += bool(packet.flags & FLAG_FRAMES_LOST)
        n["damaged_frames"] += bool(packet.flags & FLAG_DAMAGED_FRAME)
        cam.last_seq = packet.seq
        cam.arrivals.append(now)
        if cam.ended:
            cam.ended = False
            logger.info("camera %d: packets again after its end of stream (a restarted edge)", cam.id)
        if source is not None:
            cam.source = source
        if not cam.alive:
            cam.alive = True
            logger.info("camera %d is back" if cam.last_seen_ns is not None else "camera %d is up", cam.id)
        cam.last_seen_ns = now
        cam.latencies.append(now - t_cap)
        recent = sorted(itertools.islice(reversed(cam.latencies), 15))
        cam.latency_ns = recent[len(recent) // 2]
        if self.adaptive_deadline and len(cam.latencies) >= 8:
            every = sorted(cam.latencies)
            spread = every[(9 * (len(every) - 1)) // 10] - every[len(every) // 2]
            cam.margin_ns = min(self.deadline_ns, max(self.min_margin_ns, 3 * spread + 1_000_000))
        if cam.newest_capture_ns is None or packet.t_capture_ns > cam.newest_capture_ns:
            cam.newest_capture_ns = packet.t_capture_ns
        self._place(cam, packet, now, t_cap, out)
        out.extend(self._collect(now))
        return out

    def _place(self, cam: _Camera, packet: BlobPacket, now: int, t_cap: int, out: list[Group]) -> None:
        best: _Open | None = None
        for g in self._open:
            if 2 * abs(t_cap - g.t_ref_ns) < self.period_ns and (
                    best is None or abs(t_cap - g.t_ref_ns) < abs(t_cap - best.t_ref_ns)):
                best = g
        if best is not None:
            old = best.entries.get(cam.id)
            if old is not None:
                cam.counts["superseded"] += 1
                if abs(t_cap - best.t_ref_ns) >= abs(old[2] - best.t_ref_ns):
                    return
            best.entries[cam.id] = (packet, now, t_cap, *self._stages(cam, packet))
            return
        if len(self._open) >= self.max_open:
            out.extend(self._emit(1, now, "overflow"))
        t_ref = self._grid_ns(cam, t_cap)
        # Late (checked after an overflow, which may have just emitted a later instant): its
        # instant, or an earlier one, was already emitted, so a group for it would run time back.
        if self._last_emitted_ref is not None and 2 * (t_ref - self._last_emitted_ref) < self.period_ns:
            cam.counts["late"] += 1
            return
        g = _Open(t_ref, now, t_cap, {cam.id: (packet, now, t_cap, *self._stages(cam, packet))})
        k = 0
        while k < len(self._open) and self._open[k].t_ref_ns < t_ref:
            k += 1
        self._open.insert(k, g)

    def _grid_ns(self, cam: _Camera, t_cap: int) -> int:
        """The instant a new group for a frame captured at `t_cap` is fused at: the nearest point of
        the reference camera's frame grid (its newest frame ± whole periods), so that free-running
        cameras, whose frames fall anywhere in the period, are grouped one frame each around the
        same instants whatever order they arrive in; the reference's own frames, and any frame
        before a reference has reported, are their own instant."""
        ref = self.reference_camera()
        if ref is None or ref == cam.id:
            return t_cap
        t_grid = self._cams[ref].newest_host_ns()
        return t_grid + round((t_cap - t_grid) / self.period_ns) * self.period_ns

    def reference_camera(self) -> int | None:
        """The camera whose frames set the fusion instants: the lowest id alive and reporting."""
        for c in self.camera_ids:
            cam = self._cams[c]
            if cam.alive and not cam.ended and cam.newest_capture_ns is not None:
                return c
        return None

    @staticmethod
    def _stages(cam: _Camera, packet: BlobPacket) -> tuple[int, int]:
        return cam.clock.to_host(packet.t_processed_ns), cam.clock.to_host(packet.t_sent_ns)

    def note_malformed(self, source: str) -> None:
        """Count a datagram from `source` that did not decode: against the camera known to send
        from that address, else against the address."""
        self._malformed += 1
        cid = self._source_camera.get(source)
        if cid is not None:
            self._cams[cid].counts["malformed"] += 1
            return
        _count_capped(self._bad_sources, source, _OTHER)

    def note_auth_failed(self, source: str, cause: str, t_received_ns: int) -> None:
        """Count a datagram the rig key refused, per cause and per source address. Touches no
        camera: a forgery under a camera's id must not move that camera's figures."""
        self._auth_failed[cause] = self._auth_failed.get(cause, 0) + 1
        key = _count_capped(self._auth_sources, source, _OTHER)
        self._warn(("auth", key, cause), t_received_ns, logging.WARNING,
                   "datagram from %s refused by the rig key (%s)", source, cause)

    # -- time -----------------------------------------------------------------------------------

    def poll(self, now_ns: int) -> list[Group]:
        """Advance to `now_ns` (host clock): mark silent cameras dead, emit the groups now ready."""
        self._advance(now_ns)
        return self._collect(self._now_ns)

    def flush(self, now_ns: int) -> list[Group]:
        """Emit every open group now (end of a stream)."""
        self._advance(now_ns)
        return self._emit(len(self._open), self._now_ns, "flushed")

    def next_deadline_ns(self) -> int | None:
        """The earliest time a poll could emit something without new packets (None: nothing open)."""
        alive = self.alive()
        times = [self._deadline_ns(g, [c for c in alive if c not in g.entries]) for g in self._open]
        return min(times) if times else None

    def _deadline_ns(self, g: _Open, missing: Sequence[int]) -> int:
        """When `g` stops waiting for its `missing` cameras (module docstring): the latest expected
        arrival of their frames for its instant (no earlier than its first packet), plus
        `deadline_ns`, or, with `adaptive_deadline`, plus each camera's own margin."""
        first_latency = g.t_first_received_ns - g.t_first_capture_ns
        latest = g.t_first_received_ns + (0 if self.adaptive_deadline else self.deadline_ns)
        for c in missing:
            cam = self._cams[c]
            newest = cam.newest_host_ns()
            due = g.t_ref_ns if newest is None else newest + round((g.t_ref_ns - newest) / self.period_ns) * self.period_ns
            expected = max(g.t_first_received_ns,
                           due + (cam.latency_ns if cam.latency_ns is not None else first_latency))
            margin = cam.margin_ns if self.adaptive_deadline and cam.margin_ns is not None else self.deadline_ns
            latest = max(latest, expected + margin)
        return latest

    def alive(self) -> tuple[int, ...]:
        return tuple(c for c in self.camera_ids if self._cams[c].alive)

    def _advance(self, now_ns: int) -> None:
        now = int(now_ns)
        if self._now_ns is not None and now < self._now_ns:
            now = self._now_ns  # time never runs backwards here, whatever the caller's clock did
        if self._t_start_ns is None:
            self._t_start_ns = now
        self._now_ns = now
        for cam in self._cams.values():
            ref = cam.last_seen_ns if cam.last_seen_ns is not None else self._t_start_ns
            starting = (cam.last_seen_ns is None and cam.first_sync_ns is not None
                        and now - cam.first_sync_ns <= self.start_grace_ns)
            if starting:
                ref = cam.last_sync_ns
            if cam.alive and cam.ended:
                cam.alive = False   # said goodbye: neither waited for nor a death
            elif cam.alive and now - ref > self.dead_after_ns:
                cam.alive = False
                # A death is a camera that was heard (frames, or an edge syncing) and went silent;
                # one never heard yet is still starting, not dead.
                cam.counts["deaths"] += cam.last_seen_ns is not None or cam.first_sync_ns is not None
                if cam.last_seen_ns is None and cam.first_sync_ns is not None:
                    logger.warning("camera %d: its edge syncs its clock but has sent no frames in %.0f s: not "
                                   "waited for (is its camera failing? see that edge's log)", cam.id,
                                   (now - cam.first_sync_ns) / 1e9)
                elif cam.last_seen_ns is None:  # never heard yet (still starting): not worth a warning
                    logger.info("camera %d not heard from in %.1f s: not waited for until it reports", cam.id,
                                (now - ref) / 1e9)
                else:
                    logger.warning("camera %d silent for %.1f s: dead, no longer waited for", cam.id, (now - ref) / 1e9)

    def _reason(self, g: _Open, now: int, alive: Sequence[int]) -> str | None:
        """Why `g` is ready now ("complete", "deadline", "overtaken"), or None if it is not."""
        missing = [c for c in alive if c not in g.entries]
        if not missing:
            return "complete"
        if now >= self._deadline_ns(g, missing):
            return "deadline"
        if self.emit_overtaken:
            # Every missing camera's newest frame lies beyond the window: t >= t_ref + T/2.
            edge2 = 2 * g.t_ref_ns + self.period_ns
            newest = [self._cams[c].newest_host_ns() for c in missing]
            if all(t is not None and 2 * t >= edge2 for t in newest):
                return "overtaken"
        return None

    def _collect(self, now: int) -> list[Group]:
        alive = self.alive()
        k = 0
        for i, g in enumerate(self._open):
            if self._reason(g, now, alive) is not None:
                k = i + 1
        return self._emit(k, now, "flushed") if k else []

    def _emit(self, k: int, now: int, forced: str) -> list[Group]:
        """Emit the k oldest open groups; `forced` names why for those not ready by themselves."""
        out = []
        alive = self.alive()
        for g in self._open[:k]:
            reason = self._reason(g, now, alive) or forced
            entries = dict(sorted(g.entries.items()))
            out.append(Group(index=self._emitted, t_ref_ns=g.t_ref_ns,
                             packets=MappingProxyType({c: e[0] for c, e in entries.items()}),
                             t_received_ns=MappingProxyType({c: e[1] for c, e in entries.items()}),
                             t_capture_ns=MappingProxyType({c: e[2] for c, e in entries.items()}),
                             expected=alive, complete=reason == "complete", reason=reason,
                             t_first_received_ns=g.t_first_received_ns, t_emitted_ns=now,
                             t_processed_ns=MappingProxyType({c: e[3] for c, e in entries.items()}),
                             t_sent_ns=MappingProxyType({c: e[4] for c, e in entries.items()})))
            self._emitted += 1
            self._views += len(entries)
            self._reasons[reason] += 1
            self._last_emitted_ref = g.t_ref_ns if self._last_emitted_ref is None else max(
                self._last_emitted_ref, g.t_ref_ns)
        del self._open[:k]
        return out

    # -- statistics -----------------------------------------------------------------------------

    def stats(self, now_ns: int | None = None) -> ReceiverStats:
        """A frozen snapshot at `now_ns` (default: the last time seen). Does not advance time."""
        now = self._now_ns if now_ns is None else max(int(now_ns), self._now_ns or int(now_ns))
        now = 0 if now is None else now
        cams = []
        for cid in self.camera_ids:
            c = self._cams[cid]
            n = c.counts
            rate = _rate(c.arrivals, now)
            lat = statistics.median(c.latencies) / 1e6 if c.latencies else None
            cams.append(CameraStats(
                camera_id=cid, alive=c.alive, received=n["received"], lost=n["lost"],
                loss_ratio=n["lost"] / max(1, n["received"] + n["lost"]), reordered=n["reordered"],
                duplicates=n["duplicates"], late=n["late"], superseded=n["superseded"], bad_time=n["bad_time"],
                malformed=n["malformed"], restarts=n["restarts"], deaths=n["deaths"],
                edge_lost_frames=n["edge_lost_frames"], damaged_frames=n["damaged_frames"], packets_per_s=rate,
                latency_ms=lat, last_seen_ns=c.last_seen_ns,
                silent_s=None if c.last_seen_ns is None else (now - c.last_seen_ns) / 1e9,
                last_seq=c.last_seq, last_counter=c.last_counter, offset_ns=c.offset_ns, clock=c.clock,
                sync_requests=c.sync_requests, ended=c.ended, stale_epoch=n["stale_epoch"],
                counter_jumps=n["counter_jumps"]))
        return ReceiverStats(t_ns=now, cameras=tuple(cams), groups=self._emitted,
                             groups_by_reason=MappingProxyType(dict(self._reasons)),
                             mean_cameras_per_group=self._views / self._emitted if self._emitted else 0.0,
                             open_groups=len(self._open), unknown_cameras=MappingProxyType(dict(self._unknown)),
                             malformed=self._malformed, malformed_by_source=MappingProxyType(dict(self._bad_sources)),
                             auth_failed=MappingProxyType(dict(self._auth_failed)),
                             auth_failed_by_source=MappingProxyType(dict(self._auth_sources)))


def _bad_time_cause(cam: _Camera, t_cap: int, now: int) -> str:
    """The likely reason a camera's capture times are far from the host clock, for its warning."""
    lag_s = (now - t_cap) / 1e9
    if not cam.clock.synced:
        return (f"capture time {-lag_s:+.3f} s from the host clock and no clock sync from its edge: an edge on "
                f"another PC needs the host's clock-sync replies (is UDP from the host to the edge blocked?)")
    if lag_s > 0:
        return (f"frames arrive {lag_s:.2f} s after their capture instant: the edge (or its source: a replay "
                f"decoding slower than real time, a busy PC) has fallen behind real time")
    return (f"capture time {-lag_s:.2f} s ahead of the host clock although the clock is synced: a replay at "
            f"rate=max (use blobcap-host process for offline takes), or a wrong clock model")


class Timelines:
    """Where replayed takes play on the host clock, one timeline per recorded clock ("domain").

    Pure bookkeeping inside the Assembler (module docstring): `request` -> (state, anchor).
    """

    def __init__(self, assembler: "Assembler", gather_ns: int, lead_ns: int) -> None:
        if gather_ns < 0 or lead_ns < 0:
            raise ValueError("timeline gather and lead times must be >= 0")
        self._asm = assembler
        self.gather_ns = int(gather_ns)
        self.lead_ns = int(lead_ns)
        self._domains: dict[int, dict[str, Any]] = {}
        self._warned_domains = False

    def request(self, domain: int, camera_id: int, epoch: int, first_ns: int, now: int
                ) -> tuple[wire.TimelineState, Anchor | None]:
        d = self._domains.get(domain)
        if d is not None and d["anchor"] is not None and not self._playing(d) and (camera_id, epoch) not in d["epochs"]:
            d = None   # everyone who played it is gone: a new session of these takes
        if d is None:
            d = {"since": now, "firsts": {}, "epochs": set(), "anchor": None}
            self._domains[domain] = d
            others = [k for k, v in self._domains.items() if k != domain and self._playing(v)]
            if others and not self._warned_domains:
                self._warned_domains = True
                logger.warning("cameras replay takes recorded on different clocks (different PCs without clock "
                               "sync when recording): each clock's takes are aligned by their first frames only")
        d["epochs"].add((camera_id, epoch))
        if d["anchor"] is None:
            d["firsts"][camera_id] = int(first_ns)
            asked = {c for v in self._domains.values() for c in v["firsts"]}
            if set(self._asm.camera_ids) <= asked or now - d["since"] >= self.gather_ns:
                d["anchor"] = Anchor(min(d["firsts"].values()), now + self.lead_ns)
                logger.info("timeline starts in %.1f s for cameras %s", self.lead_ns / 1e9,
                            ", ".join(map(str, sorted(d["firsts"]))))
            else:
                return wire.TimelineState.PENDING, None
        return wire.TimelineState.SET, d["anchor"]

    def anchor_of(self, domain: str) -> tuple[Anchor | None, tuple[int, ...]]:
        """(where timeline `domain` plays, None while it gathers or before anyone asked; the
        cameras that asked before it was set)."""
        d = self._domains.get(domain_id(domain))
        if d is None:
            return None, ()
        return d["anchor"], tuple(sorted(d["firsts"]))

    def _playing(self, d: Mapping[str, Any]) -> bool:
        """Some camera of the timeline is still alive and has not ended (or it is still gathering)."""
        if d["anchor"] is None:
            return True
        cams = self._asm._cams
        return any(c in cams and cams[c].alive and not cams[c].ended for c, _ in d["epochs"])


def _rate(arrivals: Sequence[int], now: int) -> float:
    """Packets/s: arrivals in the last second, or over the span seen so far when shorter."""
    recent = [t for t in arrivals if now - t <= _RATE_WINDOW_NS]
    if not recent:
        return 0.0
    if now - arrivals[0] >= _RATE_WINDOW_NS and len(arrivals) > len(recent):
        return len(recent) * 1e9 / _RATE_WINDOW_NS
    span = recent[-1] - recent[0]
    return (len(recent) - 1) * 1e9 / span if span > 0 else 0.0


# -- the socket side ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ReceiverConfig:
    """How the host receives. fps: the cameras' frame rate (the grouping period is 1/fps).
    deadline_ms: a group's longest wait after its first packet (None: half a period).
    adaptive_deadline: wait for a missing view only as long as that camera's arrivals vary
    (`Assembler`), at most deadline_ms; off by default (a busy PC's late frames lose their view).
    dead_after_s: silence before a camera is not waited for. max_clock_error_s: capture times
    farther than this from arrival are dropped (None: never). emit_overtaken, max_open_groups:
    see `Assembler`. handoff_depth: groups kept for a slow consumer in threaded mode (the oldest
    dropped and counted). poll_s: the thread's longest wait per receive call.
    timeline_gather_s, timeline_lead_s: replayed takes share a timeline that starts once every
    camera has asked for it or gather_s after the first, lead_s ahead (`Timelines`)."""

    fps: float = 30.0
    deadline_ms: float | None = None
    adaptive_deadline: bool = False
    dead_after_s: float = 1.0
    max_clock_error_s: float | None = 1.0
    emit_overtaken: bool = True
    max_open_groups: int = 16
    handoff_depth: int = 2
    poll_s: float = 0.05
    timeline_gather_s: float = 3.0
    timeline_lead_s: float = 0.5

    def __post_init__(self) -> None:
        if not (isinstance(self.fps, (int, float)) and 0 < self.fps <= 10_000):
            raise ValueError(f"fps must be a frame rate in (0, 10000], not {self.fps!r}")
        if self.deadline_ms is not None and not self.deadline_ms >= 0:
            raise ValueError(f"deadline_ms must be >= 0 (or None for half a frame period), not {self.deadline_ms!r}")
        if not self.dead_after_s > 0:
            raise ValueError(f"dead_after_s must be > 0, not {self.dead_after_s!r}")
        if self.max_clock_error_s is not None and not self.max_clock_error_s > 0:
            raise ValueError(f"max_clock_error_s must be > 0 or None, not {self.max_clock_error_s!r}")
        if self.max_open_groups < 1 or self.handoff_depth < 1:
            raise ValueError("max_open_groups and handoff_depth must be >= 1")
        if not self.poll_s > 0:
            raise ValueError(f"poll_s must be > 0, not {self.poll_s!r}")
        if not (self.timeline_gather_s >= 0 and self.timeline_lead_s >= 0):
            raise ValueError("timeline_gather_s and timeline_lead_s must be >= 0")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.fps)

    def assembler(self, camera_ids: Iterable[int], offsets_ns: Mapping[int, int] | None = None,
                  t_start_ns: int | None = None) -> Assembler:
        clock_error = None if self.max_clock_error_s is None else round(self.max_clock_error_s * 1e9)
        return Assembler(camera_ids, self.period_ns,
                         deadline_ns=None if self.deadline_ms is None else round(self.deadline_ms * 1e6),
                         adaptive_deadline=self.adaptive_deadline,
                         dead_after_ns=round(self.dead_after_s * 1e9), offsets_ns=offsets_ns,
                         emit_overtaken=self.emit_overtaken, max_open=self.max_open_groups,
                         max_clock_error_ns=clock_error, t_start_ns=t_start_ns,
                         timeline_gather_ns=round(self.timeline_gather_s * 1e9),
                         timeline_lead_ns=round(self.timeline_lead_s * 1e9))


class ReceiverTap(Protocol):
    """Sees what drives a Receiver's assembler, in order (called under the receiver's lock, so it
    must only buffer: `host.recording.record.Recorder`). datagram: every datagram `handle` lets past the rig
    key (a recording then replays without the key what was let in live), raw, with
    its arrival stamp and source. tick: every `poll` between datagrams, with its time."""

    def datagram(self, data: bytes, t_received_ns: int, source: str) -> None: ...

    def tick(self, now_ns: int) -> None: ...


class Receiver:
    """A link receiver + decoding + an Assembler. Never raises for what arrives on the wire.

    link: a `hal.link` receiver (its clock stamps arrivals and should be `clock`). camera_ids: the
    rig's camera ids (indices 0..C-1). Use `next_groups` from one loop, or `start()` a thread and
    `get()` from another; not both. tap: an optional `ReceiverTap` (settable later, before the
    first call), e.g. a recorder. key: the rig key (`hal.auth`): every datagram must be signed with
    it, what is not is counted (``auth_failed``) and dropped before it is decoded, and every
    answer (clock sync, corrections) is signed; None: nothing is checked or signed (a replay of a
    recording, whose datagrams were checked when they were recorded; a loopback-only host).
    """

    def __init__(self, link: Any, camera_ids: Iterable[int], config: ReceiverConfig | None = None,
                 clock: Clock | None = None, offsets_ns: Mapping[int, int] | None = None,
                 tap: ReceiverTap | None = None, key: auth.RigKey | None = None) -> None:
        self.link = link
        self.tap = tap
        self.key = key
        # host.setup.SetupHub: takes the edges' set-up replies and previews (None: counted as strays).
        self.setup: Any = None
        self.config = config or ReceiverConfig()
        self.clock = clock or getattr(link, "clock", None) or SystemClock()
        self.assembler = self.config.assembler(camera_ids, offsets_ns)
        self._lock = threading.Lock()
        self._datagrams = 0
        self._queue: collections.deque[Group] = collections.deque()
        self._cond = threading.Condition()
        self._dropped = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.host_clock_id = clock_id()
        self.replies = 0
        self.reply_errors = 0

    @classmethod
    def open(cls, url: str, camera_ids: Iterable[int], config: ReceiverConfig | None = None,
             clock: Clock | None = None, offsets_ns: Mapping[int, int] | None = None,
             key: auth.RigKey | None = None) -> "Receiver":
        """Bind ``udp://HOST:PORT`` (or ``mem://NAME``). Raises BadURL or DeviceError."""
        clock = clock or SystemClock()
        return cls(open_receiver(url, clock=clock), camera_ids, config, clock, offsets_ns, key=key)

    @property
    def address(self) -> Any:
        return getattr(self.link, "address", None)

    # -- one loop -------------------------------------------------------------------------------

    def handle(self, data: bytes, t_received_ns: int, source: str = "?") -> list[Group]:
        """One datagram -> the groups it made ready. Bad bytes are counted, never raised.

        The cheapest checks come first, so a flood of garbage costs little per datagram: with a
        key, its tag (size, magic, key id, MAC: a few µs) before anything else; then decoding.
        A refused datagram advances no time (the next poll does) and reaches no camera state."""
        with self._lock:
            self._datagrams += 1
            if self.key is not None:
                try:
                    wire.verify(data, self.key)
                except wire.AuthError as exc:
                    self.assembler.note_auth_failed(source, exc.cause, t_received_ns)
                    return []
            if self.tap is not None:   # after the key: a recording holds what was let in
                self.tap.datagram(data, t_received_ns, source)
            try:
                message = decode_message(data)
            except ValueError as exc:  # WireError is a ValueError; decode raises nothing else on purpose
                logger.debug("malformed datagram from %s: %s", source, exc)
                self.assembler.note_malformed(source)
                return []
            except Exception as exc:  # noqa: BLE001 - bytes from the network must never stop the host
                logger.warning("undecodable datagram from %s (%s: %s)", source, type(exc).__name__, exc)
                self.assembler.note_malformed(source)
                return []
            if isinstance(message, BlobPacket):
                return self.assembler.push(message, t_received_ns, source)
            if isinstance(message, wire.SyncRequest):
                self._answer(message, t_received_ns, source)
            elif isinstance(message, wire.EndOfStream):
                return self.assembler.end_of_stream(message, t_received_ns)
            elif self.setup is not None and self.setup.on_message(message, t_received_ns):
                pass       # an edge's set-up reply or preview slice, for the console
            else:  # a reply is the host's own kind of message: nothing sends one to a host
                self.assembler.note_malformed(source)
            return self.assembler.poll(t_received_ns)

    def _seal(self, data: bytes) -> bytes:
        return data if self.key is None else wire.sign(data, self.key)

    def _answer(self, request: wire.SyncRequest, t1_ns: int, source: str) -> None:
        """Take a clock-sync request and answer it at once (t2 stamped just before sending)."""
        taken = self.assembler.sync_request(request, t1_ns)
        send_to = getattr(self.link, "send_to", None)
        if taken is None or send_to is None:   # a replayed request; a replayed log: nobody to answer
            return
        state, anchor = taken
        # t2 as late as it can be: what happens after it (encoding, a few µs) counts as the
        # return leg's delay, which the edge's minimum filter sees.
        reply = wire.SyncReply(request.camera_id, request.epoch, request.exchange, self.host_clock_id, request.t0_ns,
                               t1_ns, self.clock.now_ns(), request.timeline_domain,
                               anchor.rec_ns if anchor else 0, anchor.host_ns if anchor else 0, state)
        if send_to(self._seal(wire.encode_message(reply)), source):
            self.replies += 1
        else:
            self.reply_errors += 1

    def poll(self, now_ns: int) -> list[Group]:
        """Advance the assembler to `now_ns` without a datagram -> the groups that became ready
        (deadlines). What `next_groups` does between datagrams; a replay calls it at the logged
        ticks."""
        with self._lock:
            if self.tap is not None:
                self.tap.tick(now_ns)
            return self.assembler.poll(now_ns)

    def _recv(self, timeout_s: float) -> tuple[bytes, int, str] | None:
        recv_from = getattr(self.link, "recv_from", None)
        if recv_from is not None:
            return recv_from(timeout_s)
        got = self.link.recv(timeout_s)
        return None if got is None else (got[0], got[1], "?")

    def next_groups(self, timeout_s: float) -> list[Group]:
        """Receive until at least one group is ready, or `timeout_s` passes (then maybe []).

        Waits no longer than the next group deadline, so a deadline is honoured to the scheduler's
        precision. A receive that times out ends the call, which also bounds it under a FakeClock.
        """
        t_end = self.clock.now_ns() + round(max(0.0, timeout_s) * 1e9)
        while True:
            now = self.clock.now_ns()
            out = self.poll(now)
            if out:
                return out
            with self._lock:
                nd = self.assembler.next_deadline_ns()
            wait_ns = t_end - now if nd is None else min(t_end - now, nd - now)
            got = self._recv(max(0, wait_ns) / 1e9)
            if got is None:
                return self.poll(self.clock.now_ns())
            out = self.handle(*got)
            # Drain what has queued up before the next poll: under a flood the time goes into
            # rejecting datagrams, not into polling between each two of them.
            for _ in range(_DRAIN):
                got = self._recv(0.0)
                if got is None:
                    break
                out += self.handle(*got)
            if out or self.clock.now_ns() >= t_end:
                return out

    # -- a thread and a bounded hand-off ----------------------------------------------------------

    def start(self) -> "Receiver":
        """Receive on a daemon thread; groups wait in a bounded queue for `get`."""
        if self._thread is not None:
            raise RuntimeError("the receiver thread is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="blobcap-receiver", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                groups = self.next_groups(self.config.poll_s)
            except OSError as exc:  # the socket itself failed (closed under us): stop, say why
                if not self._stop.is_set():
                    logger.error("receiver on %s stopped: %s", getattr(self.link, "url", "?"), exc)
                break
            if groups:
                with self._cond:
                    for g in groups:
                        if len(self._queue) >= self.config.handoff_depth:
                            self._queue.popleft()
                            self._dropped += 1
                        self._queue.append(g)
                    self._cond.notify_all()

    def get(self, timeout_s: float) -> Group | None:
        """The oldest waiting group, or None after `timeout_s` (threaded mode)."""
        with self._cond:
            if not self._queue:
                self._cond.wait(max(0.0, timeout_s))
            return self._queue.popleft() if self._queue else None

    def drain(self) -> list[Group]:
        """Every waiting group, oldest first (threaded mode)."""
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            return out

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("the receiver thread did not stop within %.1f s", timeout_s)
            self._thread = None

    # -- the rest -------------------------------------------------------------------------------

    def set_offset(self, camera_id: int, offset_ns: int) -> None:
        with self._lock:
            self.assembler.set_offset(camera_id, offset_ns)

    def all_ended(self) -> bool:
        """Every camera's edge has sent its end of stream."""
        with self._lock:
            return self.assembler.all_ended()

    def send_to_camera(self, camera_id: int, data: bytes) -> bool:
        """Send `data` to camera `camera_id`'s edge (where its packets come from); False when
        unknown or the link cannot answer (a replay)."""
        send_to = getattr(self.link, "send_to", None)
        with self._lock:
            source = self.assembler.source_of(camera_id)
        return bool(send_to is not None and source is not None and send_to(self._seal(data), source))

    def sync_epoch(self, camera_id: int) -> int | None:
        with self._lock:
            return self.assembler.sync_epoch(camera_id)

    def stats(self) -> ReceiverStats:
        """A frozen snapshot (safe from any thread)."""
        now = self.clock.now_ns()
        with self._lock:
            s = self.assembler.stats(now)
            datagrams = self._datagrams
        with self._cond:
            dropped = self._dropped
        return replace(s, datagrams=datagrams, handoff_dropped=dropped,
                       kernel_dropped=getattr(self.link, "kernel_dropped", None))

    def close(self) -> None:
        self.stop()
        self.link.close()

    def __enter__(self) -> "Receiver":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_loopback(url: str) -> bool:
    """Whether a receiver URL listens only on this machine (127.0.0.0/8, ::1, localhost, mem://)."""
    import ipaddress

    from hal.url import split

    scheme, target, _ = split(url)
    if scheme == "mem":
        return True
    host = target.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen_key(url: str, key_path: Any, insecure: bool) -> auth.RigKey | None:
    """The rig key a host listening on `url` uses: loaded from `key_path`; None without one,
    which is allowed on loopback, or anywhere with `insecure` (logged as a warning). Raises
    ConfigError for a listener beyond loopback with neither, or a bad key file."""
    from hal.errors import ConfigError

    if key_path is not None:
        return auth.load(key_path)
    if is_loopback(url):
        return None
    if not insecure:
        raise ConfigError(f"--listen {url}: beyond loopback the host needs the rig key, or anyone on the network "
                          f"can move the avatar and the robot; make one with `blobcap-host key new rig.key`, give "
                          f"it with --key rig.key (and to every edge), or say --insecure")
    logger.warning("listening on %s without a rig key (--insecure): any sender on the network is believed", url)
    return None


def camera_ids_of(rig: Sequence[Any] | Any) -> tuple[int, ...]:
    """The camera ids of a rig: its indices (an edge's camera_id is its index in the rig)."""
    return tuple(range(len(rig)))

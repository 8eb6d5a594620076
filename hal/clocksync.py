# SPDX-License-Identifier: MIT
"""Clock sync in band: each edge estimates how its CLOCK_MONOTONIC maps onto the host's.

Each PC's CLOCK_MONOTONIC has its own epoch (its boot) and its own rate (its crystal, tens of
ppm), so capture times from different PCs can only be grouped once they are on one clock. The
edge runs NTP's exchange over the link it already sends blob packets on (hal.md §3.2)::

    edge                           host
    t0 ── SyncRequest ───────────► t1        offset θ = ((t1 − t0) + (t2 − t3)) / 2
    t3 ◄─────────── SyncReply ──── t2        round trip δ = (t3 − t0) − (t2 − t1)

θ is exact when the two legs take equally long; otherwise it is off by half their difference,
at most δ/2. So the estimate keeps, per short bin of time, only the exchange with the smallest δ
(queueing only ever adds delay, and the quickest exchange is the most symmetric one: NTP's
minimum filter), drops bins much slower than the best, and fits ``θ(t) = offset + drift · (t −
t_ref)`` through the rest by weighted least squares, the reference at the newest bin (so an
error in the drift barely matters over the next fraction of a second). `OffsetEstimator` is that
estimate, pure: exchanges in, a `hal.clock.ClockModel` out; time only what it is given.

`SyncClient` is the edge's side, a thread over a two-way link (`hal.link`'s sender, whose
`recv` returns the host's replies): an exchange every 50 ms for the first two seconds (and
while it has no estimate, or waits for a timeline), then every 200 ms; each request carries the
current model, which is what the host converts this camera's capture times with
(`host.receiver`). It is also the edge's `hal.clock.Timeline`: it maps host instants onto the
edge clock (a simulated camera's shared start, `to_local`) and asks the host where a replayed
take plays (`anchor`). With no reply for `no_host_s` it says so once and plays on its own clock.

The host keeps no sync state of its own beyond the models the edges report: its reply is a pure
function of the request and its clock, so a recording of the datagrams replays the same
conversion exactly.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from hal import auth, setupwire, wire
from hal.clock import Anchor, Clock, ClockModel, IDENTITY, SyncState, SystemClock, domain_id
from hal.errors import WireError

__all__ = ["Exchange", "EstimatorConfig", "OffsetEstimator", "SyncConfig", "SyncClient", "SyncStats", "merge_corrections"]

logger = logging.getLogger(__name__)

_CRYSTAL_PPM = 100.0   # the drift the bound allows for before one is fitted (cheap crystals: tens of ppm)


@dataclass(frozen=True, slots=True)
class Exchange:
    """One request/reply: t0, t3 on the edge clock, t1, t2 on the host clock (ns)."""

    t0_ns: int
    t1_ns: int
    t2_ns: int
    t3_ns: int

    @property
    def offset_ns(self) -> int:
        """θ: host minus edge, exact if both legs took equally long."""
        return ((self.t1_ns - self.t0_ns) + (self.t2_ns - self.t3_ns)) // 2

    @property
    def rtt_ns(self) -> int:
        """δ: time on the network (the host's own time between t1 and t2 excluded)."""
        return (self.t3_ns - self.t0_ns) - (self.t2_ns - self.t1_ns)

    @property
    def t_edge_ns(self) -> int:
        """The edge instant the offset belongs to: the middle of the exchange."""
        return (self.t0_ns + self.t3_ns) // 2


@dataclass(frozen=True)
class EstimatorConfig:
    """window_s: exchanges older than this (behind the newest) are forgotten; long enough to fit
    a crystal's drift well, short enough to follow its temperature. bin_s: the minimum filter
    keeps one exchange per bin. congested_factor, congested_floor_us: a bin whose best round
    trip exceeds factor × the window's best + floor is dropped (a burst of queueing). drift_after_s:
    the kept bins must span this before a drift is fitted (before, offset only, from the newest
    bins). max_rtt_ms: exchanges slower than this carry no information worth keeping."""

    window_s: float = 60.0
    bin_s: float = 0.5
    congested_factor: float = 2.0
    congested_floor_us: float = 200.0
    drift_after_s: float = 1.5
    recent_bins: int = 2
    max_rtt_ms: float = 200.0

    def __post_init__(self) -> None:
        if not (self.window_s > 0 and self.bin_s > 0 and self.window_s >= 2 * self.bin_s):
            raise ValueError(f"window_s ({self.window_s}) must be at least two bins of bin_s ({self.bin_s})")
        if not (self.congested_factor >= 1 and self.congested_floor_us >= 0):
            raise ValueError("congested_factor must be >= 1 and congested_floor_us >= 0")
        if not (self.drift_after_s > 0 and self.recent_bins >= 1 and self.max_rtt_ms > 0):
            raise ValueError("drift_after_s, recent_bins and max_rtt_ms must be positive")


class OffsetEstimator:
    """The edge→host clock model from exchanges (module docstring). Pure: no clock, no I/O."""

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self._bin_ns = round(self.config.bin_s * 1e9)
        self._bins: dict[int, Exchange] = {}
        self.added = 0
        self.rejected = 0
        self._model: ClockModel | None = IDENTITY

    def reset(self) -> None:
        """Forget everything (the other side is another clock now)."""
        self._bins.clear()
        self._model = IDENTITY

    def add(self, exchange: Exchange) -> bool:
        """Take one exchange; False if it is unusable (negative or huge round trip)."""
        rtt = exchange.rtt_ns
        if rtt < 0 or rtt > self.config.max_rtt_ms * 1e6 or exchange.t3_ns < exchange.t0_ns:
            self.rejected += 1
            return False
        self.added += 1
        key = exchange.t_edge_ns // self._bin_ns
        best = self._bins.get(key)
        if best is None or rtt < best.rtt_ns:
            self._bins[key] = exchange
            self._model = None
        newest = max(self._bins)
        horizon = newest - math.ceil(self.config.window_s / self.config.bin_s)
        for k in [k for k in self._bins if k < horizon]:
            del self._bins[k]
            self._model = None
        return True

    def model(self) -> ClockModel:
        """The current model (cached until an exchange changes the bins)."""
        if self._model is None:
            self._model = self._fit()
        return self._model

    def _fit(self) -> ClockModel:
        if not self._bins:
            return IDENTITY
        cfg = self.config
        bins = [self._bins[k] for k in sorted(self._bins)]
        best = min(b.rtt_ns for b in bins)
        limit = cfg.congested_factor * best + cfg.congested_floor_us * 1e3
        good = [b for b in bins if b.rtt_ns <= limit]
        span_ns = good[-1].t_edge_ns - good[0].t_edge_ns
        if len(good) < 3 or span_ns < cfg.drift_after_s * 1e9:
            pick = min(good[-cfg.recent_bins:], key=lambda b: b.rtt_ns)
            # No drift known yet: the sample may be up to `recent_bins` bins old, and a crystal
            # may be 100 ppm off; the bound says so.
            age_ns = cfg.recent_bins * self._bin_ns
            return ClockModel(offset_ns=pick.offset_ns, t_ref_ns=pick.t_edge_ns, drift=0.0,
                              uncertainty_ns=(pick.rtt_ns + 1) // 2 + round(_CRYSTAL_PPM * 1e-6 * age_ns),
                              rtt_ns=best, samples=len(good), state=SyncState.OFFSET)
        t_ref = good[-1].t_edge_ns
        # Relative to the newest bin's sample: small numbers, and the offset is the fit there.
        x = [(b.t_edge_ns - t_ref) / 1e9 for b in good]                     # s
        y = [float(b.offset_ns - good[-1].offset_ns) for b in good]         # ns
        # A sample's error bound is half its round trip: weigh by its inverse square (with a
        # floor, so that one lucky exchange does not take the whole fit).
        w = [1.0 / (b.rtt_ns / 2 + 10_000.0) ** 2 for b in good]
        sw = sum(w)
        mx = sum(wi * xi for wi, xi in zip(w, x)) / sw
        my = sum(wi * yi for wi, yi in zip(w, y)) / sw
        sxx = sum(wi * (xi - mx) ** 2 for wi, xi in zip(w, x))
        sxy = sum(wi * (xi - mx) * (yi - my) for wi, xi, yi in zip(w, x, y))
        slope_ns_per_s = sxy / sxx if sxx > 0 else 0.0
        at_ref = my - slope_ns_per_s * mx                                    # fitted y at x = 0
        resid = math.sqrt(sum(wi * (yi - (at_ref + slope_ns_per_s * xi)) ** 2 for wi, xi, yi in zip(w, x, y)) / sw)
        recent = min(b.rtt_ns for b in good[-cfg.recent_bins:])
        return ClockModel(offset_ns=good[-1].offset_ns + round(at_ref), t_ref_ns=t_ref, drift=slope_ns_per_s / 1e9,
                          uncertainty_ns=round(recent / 2 + resid), rtt_ns=best, samples=len(good),
                          state=SyncState.DRIFT)


# -- the edge's side ------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyncConfig:
    """fast_interval_s for the first fast_for_s (and while there is no estimate or a timeline is
    awaited), then interval_s between exchanges. no_host_s: with no reply for this long the
    client says so and a timeline request gives up (the take plays on this PC's clock).
    estimator: the `OffsetEstimator`'s settings."""

    interval_s: float = 0.2
    fast_interval_s: float = 0.05
    fast_for_s: float = 2.0
    no_host_s: float = 3.0
    estimator: EstimatorConfig = EstimatorConfig()

    def __post_init__(self) -> None:
        if not (self.interval_s > 0 and self.fast_interval_s > 0 and self.fast_for_s >= 0 and self.no_host_s > 0):
            raise ValueError("sync intervals must be positive")


@dataclass(frozen=True)
class SyncStats:
    """requests sent, replies used, stale (late or unmatched) replies, seconds since the last
    reply (None: never), whether the host answers, and the model."""

    requests: int
    replies: int
    stale: int
    since_reply_s: float | None
    host_answers: bool
    model: ClockModel

    def summary(self) -> str:
        m = self.model
        if not m.synced:
            return "clock sync: no reply from the host yet" if self.requests else "clock sync: off"
        unc = f" ± {m.uncertainty_ns / 1e3:.0f} µs" if m.uncertainty_ns >= 0 else ""
        text = (f"clock offset {m.offset_ns / 1e6:+.3f} ms{unc}, rtt {m.rtt_ns / 1e3:.0f} µs, "
                f"drift {m.drift_ppm:+.1f} ppm")
        if not self.host_answers:
            text += f" (no reply for {self.since_reply_s:.0f} s)"
        return text


class SyncClient:
    """The edge's clock-sync thread and its `hal.clock.Timeline` (module docstring).

    link: a two-way sender (`send(bytes)`, `recv(timeout_s) -> (bytes, t_ns) | None`, stamping
    arrivals with `clock`). camera_id: this edge's. epoch: this edge start's (`hal.auth.new_epoch`)
    unless given; the agent's packet counters carry the same.
    """

    shared = True

    def __init__(self, link, camera_id: int, *, clock: Clock | None = None, config: SyncConfig | None = None,
                 epoch: int | None = None) -> None:
        self.link = link
        self.camera_id = int(camera_id)
        self.clock = clock or SystemClock()
        self.config = config or SyncConfig()
        self.epoch = auth.new_epoch() if epoch is None else int(epoch) & 0xFFFFFFFF
        self.estimator = OffsetEstimator(self.config.estimator)
        self._lock = threading.Condition()
        self._model: ClockModel = IDENTITY
        self._pending: dict[int, int] = {}
        self._exchange = 0
        self._host_clock: int | None = None
        self._requests = self._replies = self._stale = 0
        self._t_start_ns: int | None = None
        self._last_reply_ns: int | None = None
        self._timeline_request: tuple[int, int] | None = None   # (domain id, first_ns) asked for
        self._anchor: dict[tuple[int, int], Anchor] = {}
        self._warned_silent = False
        self._carried_model: set[int] = set()   # exchanges whose request carried an estimate
        self._host_has_model = False            # the host answered one of those: it converts with it
        self._send_now = False
        self._correction: wire.Correction | None = None   # the host's newest, not yet taken
        # The console's set-up requests (hal.setupwire) go to this (edge.setup.EdgeSetup.handle);
        # None: they are ignored.
        self.on_setup: Callable[[Any], None] | None = None
        self.corrections = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- the thread ----------------------------------------------------------------------------

    def start(self) -> "SyncClient":
        if self._thread is None:
            self._t_start_ns = self.clock.now_ns()
            self._thread = threading.Thread(target=self._run, name=f"clock sync camera {self.camera_id}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> "SyncClient":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _interval_ns(self, now: int) -> int:
        cfg = self.config
        with self._lock:
            fast = (not self._model.synced or self._timeline_request is not None and not self._has_anchor()
                    or self._t_start_ns is None or now - self._t_start_ns < cfg.fast_for_s * 1e9)
        return round((cfg.fast_interval_s if fast else cfg.interval_s) * 1e9)

    def _has_anchor(self) -> bool:
        return self._timeline_request is not None and self._timeline_request in self._anchor

    def _run(self) -> None:
        next_send = self.clock.now_ns()
        while not self._stop.is_set():
            now = self.clock.now_ns()
            if now >= next_send:
                self._send()
                next_send = now + self._interval_ns(now)
                self._check_silence(now)
            try:
                got = self.link.recv(max(0.0, (next_send - self.clock.now_ns()) / 1e9))
            except OSError as exc:   # the link was closed under us: the agent is stopping
                if not self._stop.is_set():
                    logger.debug("clock sync camera %d: link failed: %s", self.camera_id, exc)
                    self._stop.wait(0.1)
                continue
            if got is not None:
                self.handle(*got)
                if self._send_now:   # the first estimate: tell the host now, not an interval later
                    self._send_now = False
                    self._send()
                    next_send = self.clock.now_ns() + self._interval_ns(self.clock.now_ns())

    def _send(self) -> None:
        with self._lock:
            k = self._exchange
            self._exchange = (k + 1) & 0xFFFFFFFF
            domain, first = self._timeline_request or (0, 0)
            if domain and (domain, first) in self._anchor:
                domain, first = 0, 0   # answered: no need to ask again
            model = self._model
            t0 = self.clock.now_ns()
            self._pending[k] = t0
            if model.synced:
                self._carried_model.add(k)
            for old in [e for e in self._pending if (k - e) & 0xFFFFFFFF > 64]:
                del self._pending[old]
                self._carried_model.discard(old)
            self._requests += 1
        request = wire.SyncRequest(self.camera_id, self.epoch, k, t0, model, domain, first)
        self.link.send(wire.encode_message(request))

    def handle(self, data: bytes, t3_ns: int) -> None:
        """One datagram from the host (the thread calls it; public for tests)."""
        try:
            reply = wire.decode_message(data)
        except WireError as exc:
            logger.debug("clock sync camera %d: bad datagram from the host: %s", self.camera_id, exc)
            return
        if isinstance(reply, setupwire.SetupRequest):
            if self.on_setup is not None:
                self.on_setup(reply)
            return
        if isinstance(reply, wire.Correction):
            with self._lock:
                pending = self._correction
                if reply.camera_id == self.camera_id and reply.epoch == self.epoch and (
                        pending is None or reply.sequence != pending.sequence):
                    self._correction = reply if pending is None else merge_corrections(pending, reply)
                    self.corrections += 1
            return
        if not isinstance(reply, wire.SyncReply):
            return
        with self._lock:
            t0 = self._pending.pop(reply.exchange, None)
            if reply.epoch != self.epoch or reply.camera_id != self.camera_id or t0 is None or t0 != reply.t0_ns:
                self._stale += 1
                return
            if self._host_clock is not None and reply.host_clock_id != self._host_clock:
                logger.warning("camera %d: the host's clock changed (another host, or it rebooted): "
                               "estimating the offset again", self.camera_id)
                self.estimator.reset()
                self._anchor.clear()
                self._host_has_model = False
            self._host_clock = reply.host_clock_id
            self._replies += 1
            if reply.exchange in self._carried_model:
                self._carried_model.discard(reply.exchange)
                self._host_has_model = True
            was_synced = self._model.synced
            self._last_reply_ns = t3_ns
            if self._warned_silent:
                logger.info("camera %d: the host answers clock sync again", self.camera_id)
                self._warned_silent = False
            self.estimator.add(Exchange(t0, reply.t1_ns, reply.t2_ns, t3_ns))
            self._model = self.estimator.model()
            if self._model.synced and not was_synced:
                self._send_now = True
            if reply.timeline == wire.TimelineState.SET and self._timeline_request is not None \
                    and reply.timeline_domain == self._timeline_request[0]:
                self._anchor[self._timeline_request] = Anchor(reply.anchor_rec_ns, reply.anchor_host_ns)
            self._lock.notify_all()

    def _check_silence(self, now: int) -> None:
        with self._lock:
            last = self._last_reply_ns if self._last_reply_ns is not None else self._t_start_ns
            silent = last is not None and now - last > self.config.no_host_s * 1e9
            warn = silent and not self._warned_silent
            if warn:
                self._warned_silent = True
        if warn:
            logger.warning("camera %d: no clock-sync reply from %s for %.0f s: is the host running, and do its "
                           "replies reach this PC (a firewall must let UDP back in)? Capture times stay on this "
                           "PC's clock", self.camera_id, getattr(self.link, "url", "the host"), self.config.no_host_s)

    # -- what the edge reads -------------------------------------------------------------------

    def model(self) -> ClockModel:
        with self._lock:
            return self._model

    def stats(self) -> SyncStats:
        now = self.clock.now_ns()
        with self._lock:
            last = self._last_reply_ns
            since = None if last is None else (now - last) / 1e9
            answers = since is not None and since <= self.config.no_host_s
            return SyncStats(self._requests, self._replies, self._stale, since, answers, self._model)

    def take_correction(self) -> wire.Correction | None:
        """The host's corrections for this edge (`hal.wire.Correction`) since the last call, as
        one, or None: the agent applies it before its next frame. A rename is kept until taken
        and the newest view wins: the host sends a rename and the views as separate messages,
        and a view arriving in the same frame interval must not drop the rename (the host only
        tells a camera again after its cooldown, half a second of crossed names)."""
        with self._lock:
            c, self._correction = self._correction, None
            return c

    def host_timeline(self) -> str:
        """The name of the host's clock as a take's timeline ("host:<clock id>"; "" before a reply)."""
        with self._lock:
            return "" if self._host_clock is None else f"host:{self._host_clock:016x}"

    def wait_synced(self, timeout_s: float) -> bool:
        """Block until the host converts with this edge's estimate (it answered a request that
        carried one), or `timeout_s`; True if it does. Two exchanges: ~1 ms on a LAN."""
        end = self.clock.now_ns() + round(timeout_s * 1e9)
        with self._lock:
            while not self._host_has_model and not self._stop.is_set():
                left = (end - self.clock.now_ns()) / 1e9
                if left <= 0:
                    break
                self._lock.wait(min(left, 0.1))
            return self._host_has_model

    # -- the Timeline protocol -----------------------------------------------------------------

    def to_local(self, t_host_ns: int) -> int:
        return self.model().to_edge(t_host_ns)

    def to_host(self, t_local_ns: int) -> int:
        return self.model().to_host(t_local_ns)

    def anchor(self, domain: str, first_ns: int, stop: threading.Event | None = None) -> Anchor | None:
        """Ask the host where recorded instant `first_ns` of `domain` plays, and wait for its answer.

        The host waits until every camera of its rig has asked (or a few seconds), so takes
        replayed by edges started at different moments share one timeline. Without replies for
        `no_host_s` the take plays on this PC's clock from now (logged). None if `stop` is set.
        """
        key = (domain_id(domain), int(first_ns))
        with self._lock:
            self._timeline_request = key
            self._lock.notify_all()
            waited_since = self.clock.now_ns()
            while key not in self._anchor:
                if self._stop.is_set() or (stop is not None and stop.is_set()):
                    return None
                now = self.clock.now_ns()
                last = self._last_reply_ns if self._last_reply_ns is not None else waited_since
                if now - max(last, waited_since) > self.config.no_host_s * 1e9:
                    logger.warning("camera %d: the host does not answer; the take plays on this PC's clock, "
                                   "on no shared timeline", self.camera_id)
                    return Anchor(int(first_ns), self._model.to_host(now))
                self._lock.wait(0.05)
            return self._anchor[key]


def models_summary(models: Mapping[int, ClockModel]) -> str:
    """One line per camera's model, for logs."""
    return "; ".join(f"camera {c}: offset {m.offset_ns / 1e6:+.3f} ms ± {m.uncertainty_ns / 1e3:.0f} µs"
                     for c, m in sorted(models.items()) if m.synced) or "no clock models"


def merge_corrections(pending: wire.Correction, newer: wire.Correction) -> wire.Correction:
    """Two corrections not yet taken, as one: either's renames, the newer view (if it has one)."""
    return dataclasses.replace(newer, swap_hands=pending.swap_hands or newer.swap_hands,
                               swap_feet=pending.swap_feet or newer.swap_feet,
                               view_deg=newer.view_deg if newer.view_deg is not None else pending.view_deg,
                               t_capture_ns=newer.t_capture_ns if newer.swap_hands or newer.swap_feet
                               else pending.t_capture_ns)

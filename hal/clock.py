# SPDX-License-Identifier: MIT
"""Clocks, passed into loops and backends so that time is an argument, not a global.

All times are integer nanoseconds on CLOCK_MONOTONIC (``time.monotonic_ns``), the clock V4L2 stamps
buffers with. `SystemClock` is the real one; `FakeClock` advances only when slept on, so a test
runs a real-time loop for N frames instantly and deterministically.

Clocks of different machines (or time namespaces) are related by a `ClockModel`, which
`hal.clocksync` estimates over the network: ``host = edge + offset + drift · (edge − t_ref)``.
`clock_id` names this process's CLOCK_MONOTONIC, so two processes can tell whether they share one.
`Timeline` is how a camera whose frame instants are set by the rig rather than by its device
(a simulated camera given a shared start, a replayed take) maps those instants onto its own
clock: `LocalTimeline` when the edge has no host, `hal.clocksync.SyncClient` when it has one.
"""

from __future__ import annotations

import enum
import hashlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int:
        """The current time, ns on CLOCK_MONOTONIC."""

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        """Block until `t_ns` (or until `stop` is set). Returns False if stopped early."""


class SystemClock:
    """CLOCK_MONOTONIC: never steps, shared by every process on one machine."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        while True:
            remaining_s = (t_ns - time.monotonic_ns()) / 1e9
            if remaining_s <= 0:
                return True
            if stop is not None:
                # Event.wait returns True when set: stop early.
                if stop.wait(min(remaining_s, 0.1)):
                    return False
            else:
                time.sleep(min(remaining_s, 0.1))


class FakeClock:
    """A clock that only moves when told to, or when a caller sleeps on it."""

    def __init__(self, start_ns: int = 0) -> None:
        self._t_ns = int(start_ns)
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._t_ns

    def advance(self, dt_ns: int) -> None:
        with self._lock:
            self._t_ns += int(dt_ns)

    def sleep_until(self, t_ns: int, stop: threading.Event | None = None) -> bool:
        if stop is not None and stop.is_set():
            return False
        with self._lock:
            self._t_ns = max(self._t_ns, int(t_ns))
        return True


class SyncState(enum.IntEnum):
    """How much a ClockModel knows."""

    NONE = 0     # nothing measured yet: the identity
    OFFSET = 1   # an offset from recent exchanges; drift assumed 0
    DRIFT = 2    # offset and drift fitted over a longer window


@dataclass(frozen=True)
class ClockModel:
    """How an edge's CLOCK_MONOTONIC maps onto the host's (all ns, int).

    ``host = edge + offset_ns + drift · (edge − t_ref_ns)``: offset_ns is host minus edge at the
    edge instant t_ref_ns, drift the dimensionless rate difference (1e-6 = 1 ppm: the edge's clock
    runs slow by that much). uncertainty_ns: the estimate's error bound (half the best round
    trip plus the fit's scatter; -1: unknown). rtt_ns: the best round trip the estimate used (-1:
    none). samples: exchanges it was fitted to. state: a `SyncState`.
    """

    offset_ns: int = 0
    t_ref_ns: int = 0
    drift: float = 0.0
    uncertainty_ns: int = -1
    rtt_ns: int = -1
    samples: int = 0
    state: int = SyncState.NONE

    @property
    def synced(self) -> bool:
        return self.state != SyncState.NONE

    @property
    def drift_ppm(self) -> float:
        return self.drift * 1e6

    def offset_at(self, t_edge_ns: int) -> int:
        """host − edge at edge instant `t_edge_ns`."""
        return self.offset_ns + round(self.drift * (int(t_edge_ns) - self.t_ref_ns))

    def to_host(self, t_edge_ns: int) -> int:
        """An edge-clock instant on the host clock."""
        return int(t_edge_ns) + self.offset_at(t_edge_ns)

    def to_edge(self, t_host_ns: int) -> int:
        """A host-clock instant on the edge clock (the inverse of `to_host`, to the nanosecond)."""
        x = int(t_host_ns) - self.offset_ns - self.t_ref_ns
        return self.t_ref_ns + round(x / (1.0 + self.drift))


IDENTITY = ClockModel()


def clock_id() -> int:
    """A 64-bit name for this process's CLOCK_MONOTONIC: the same for every process of one boot
    in one time namespace (the kernel's boot id and the namespace's offsets), different otherwise.
    Two takes recorded with the same clock id share a timeline; 0 is never returned."""
    parts = []
    for path in ("/proc/sys/kernel/random/boot_id", "/proc/self/timens_offsets"):
        try:
            parts.append(Path(path).read_bytes())
        except OSError:
            parts.append(b"?")
    value = int.from_bytes(hashlib.blake2b(b"\0".join(parts), digest_size=8).digest(), "little")
    return value or 1


def domain_id(name: str) -> int:
    """A timeline domain's 64-bit id on the wire, from its name (e.g. "monotonic:1a2b..."); never 0."""
    value = int.from_bytes(hashlib.blake2b(name.encode("utf-8"), digest_size=8).digest(), "little")
    return value or 1


@dataclass(frozen=True)
class Anchor:
    """Where a recorded timeline plays: recorded instant `rec_ns` (on the take's own clock) is
    live at `host_ns` on the host clock; every other instant keeps its distance from it."""

    rec_ns: int
    host_ns: int

    def live_host_ns(self, t_rec_ns: int) -> int:
        return self.host_ns + (int(t_rec_ns) - self.rec_ns)


class Timeline(Protocol):
    """Maps instants the rig shares (host clock) onto this process's clock, for cameras whose
    frame instants are set by the rig: `to_local` (host -> here), `to_host` (here -> host), and
    `anchor`, which places a recorded take on the shared timeline (None if `stop` is set first)."""

    shared: bool  # True when instants are the host's (an edge synced to a host)

    def to_local(self, t_host_ns: int) -> int: ...

    def to_host(self, t_local_ns: int) -> int: ...

    def anchor(self, domain: str, first_ns: int, stop: threading.Event | None = None) -> Anchor | None: ...


class LocalTimeline:
    """No host: the shared instants are this machine's, and a take starts when it is first asked
    for (its first recorded instant plays now)."""

    shared = False

    def __init__(self, clock: Clock | None = None) -> None:
        self.clock = clock or SystemClock()

    def to_local(self, t_host_ns: int) -> int:
        return int(t_host_ns)

    def to_host(self, t_local_ns: int) -> int:
        return int(t_local_ns)

    def anchor(self, domain: str, first_ns: int, stop: threading.Event | None = None) -> Anchor | None:
        return Anchor(int(first_ns), self.clock.now_ns())

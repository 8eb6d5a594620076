# SPDX-License-Identifier: MIT
"""Moving each camera's view to the instant its group is fused at (free-running cameras).

Untriggered cameras capture whenever their own crystal says: up to half a frame period from the
instant a group is fused at (`host.receiver`: the reference camera's frame grid). At 30 fps that
is up to 16.7 ms, in which a hand at 2 m/s moves 33 mm, far more than fusion's error; rays of
different instants also disagree, so the outlier rejection throws good views away. So before
fusion each view's blobs are moved along that camera's own 2-D track (hal.md §3.4): with the
camera's previous frame at t_p and this one at t_c,

    x(t) = x_c + (t − t_c) / (t_c − t_p) · (x_c − x_p)

linear interpolation when the instant lies between the two frames (t_p ≤ t < t_c), a short
extrapolation (at most half a period) when it lies after t_c. No frame waits for a later one:
the cost is accuracy where motion curves within a period, not latency.

A blob is moved only where its track is trustworthy: found in both frames (reliability > 0), not
re-found in this one (a re-found blob may have changed identity), the previous frame at most
`max_gap_periods` old, and the implied image speed below `max_speed_px_s` (a jump is a tracking
error, not motion). Views already within `min_shift_ns` of the instant (triggered cameras, clock
sync jitter) are used as they are, so a triggered rig is fused exactly as before.

Pure: the caller keeps each camera's previous packet (`History`) and passes it in.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from types import MappingProxyType

from hal.wire import Blob, BlobPacket, Status
from host.receiver import Group

__all__ = ["AlignConfig", "History", "align_group"]

History = Mapping[int, tuple[BlobPacket, int]]
"""By camera id: its previous packet and that packet's capture time on the host clock (ns)."""


@dataclass(frozen=True)
class AlignConfig:
    """min_shift_ns: a view closer than this to the group's instant is used as it is.
    max_gap_periods: a previous frame older than this many frame periods gives no velocity.
    max_speed_px_s: a blob moving faster than this across the image between two frames is
    taken as a tracking jump and not moved. enabled: False uses every view as captured."""

    min_shift_ns: int = 200_000
    max_gap_periods: float = 2.5
    max_speed_px_s: float = 4000.0
    enabled: bool = True

    def __post_init__(self) -> None:
        if self.min_shift_ns < 0 or not self.max_gap_periods > 0 or not self.max_speed_px_s > 0:
            raise ValueError("min_shift_ns must be >= 0, max_gap_periods and max_speed_px_s > 0")


def _move(blob: Blob, previous: Blob | None, fraction: float, dt_s: float, config: AlignConfig) -> Blob:
    """`blob` moved by `fraction` of its displacement since `previous` (fraction = (t − t_c)/(t_c − t_p))."""
    if (previous is None or blob.reliability <= 0 or previous.reliability <= 0 or blob.status != Status.TRACKED
            or previous.status == Status.LOST):
        return blob
    dx, dy = blob.x_px - previous.x_px, blob.y_px - previous.y_px
    if (dx * dx + dy * dy) ** 0.5 > config.max_speed_px_s * dt_s:
        return blob
    return replace(blob, x_px=blob.x_px + fraction * dx, y_px=blob.y_px + fraction * dy)


def align_group(group: Group, history: History, period_ns: int, config: AlignConfig = AlignConfig()
                ) -> tuple[Group, dict[int, tuple[BlobPacket, int]]]:
    """`group` with every view moved to its instant ``group.t_ref_ns`` (module docstring), and the
    history updated with this group's packets (as captured, not as moved)."""
    new_history = dict(history)
    moved: dict[int, BlobPacket] = {}
    for cam, packet in group.packets.items():
        t_c = group.t_capture_ns[cam]
        new_history[cam] = (packet, t_c)
        shift_ns = group.t_ref_ns - t_c
        previous = history.get(cam)
        if not config.enabled or abs(shift_ns) < config.min_shift_ns or previous is None:
            continue
        prev_packet, t_p = previous
        span_ns = t_c - t_p
        if span_ns <= 0 or span_ns > config.max_gap_periods * period_ns:
            continue
        before = {b.id: b for b in prev_packet.blobs}
        fraction = shift_ns / span_ns
        blobs = tuple(_move(b, before.get(b.id), fraction, span_ns / 1e9, config) for b in packet.blobs)
        moved[cam] = replace(packet, blobs=blobs)
    if not moved:
        return group, new_history
    packets = dict(group.packets)
    packets.update(moved)
    return replace(group, packets=MappingProxyType(dict(sorted(packets.items())))), new_history

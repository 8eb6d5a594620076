# SPDX-License-Identifier: MIT
"""The host's corrections to its edges: the one deliberate back edge of the data flow.

The host decides each view's left/right labels from every camera (`host.identity`) and the
body's facing from the 3-D blobs (`host.heading`); an edge knows only its own view. So the host
tells each edge (`hal.wire.Correction`, on the link the edge sends from):

* swap: a camera whose hands (feet) the host found crossed in `streak` consecutive poses is told
  to rename them, once, then not again for `cooldown_s` (its next frames show whether it took);
  its 2-D tracker then goes on under the names every view agrees on, and its own occlusion and
  recovery rules (which depend on which hand is the near one) work again;
* view: every `view_interval_s`, while the heading is known and settled, where each camera now
  stands as the subject faces it (`view_deg`: 0 in front, positive towards the subject's right),
  so an edge whose performer has turned uses the right side for its start-up naming and depth
  order; a rig's `[tracker] view_deg` becomes only the starting value. Settled: the heading has
  turned less than `view_settle_rad` over the last `view_interval_s`: a heading that is swinging
  is behind the body (a roundhouse kick turns it ~100° in 0.7 s), and a view from it would give
  an edge the wrong near side. A performer turning on the spot (`turn`, ~14° in 0.5 s) still
  gets every view. (The live roundhouse kick's left hand, lost for 1.1 s in most runs, was first
  put down to the views; it was the host's identity search not being asked, `host.identity.suspect`.
  Replayed in closed loop, edges and host in lockstep on the suite's takes, the views once cost
  the ring's `exercise` its hands (p95 39 and 34 mm against 13 and 19 without views): a rear
  camera named a hand that came back from behind the body by the front's rule, which the rig's
  own view hid by how a cosine rounded (`edge.blobs`). Since then, on every clip and both rigs,
  views with the gate, without it, or none at all differ by at most 0.3 mm in a blob's median
  and 5 mm in its p95 (the ring's roundhouse kick's right hand: 17 with the gate, 22 without, 18
  with none), and not in left/right: on the simulator the host's renames already keep a turned
  performer's names, so the views are a safeguard measured to do no harm, not a gain.)

The edge keeps a rename it has not applied yet when a view arrives (`hal.clocksync.SyncClient.take_correction`).

A pose sink (`__call__(pose)`): decisions are pure functions of the poses (their capture times
as the clock); sending is `send(camera_id, bytes)`, which never blocks (UDP).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal import wire
from hal.calibration import Rig
from host.heading import view_deg, wrap_rad

__all__ = ["FeedbackConfig", "EdgeFeedback", "Renames", "renamed"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FeedbackConfig:
    """streak: poses in a row a camera's pair must be found crossed before it is told. cooldown_s:
    after telling, how long before telling it again. view_interval_s: how often the views are
    sent. view_settle_rad: the most the heading may have turned over the last view_interval_s
    for views to be sent (module docstring; π sends them however it turns). enabled: False
    sends nothing."""

    streak: int = 3
    cooldown_s: float = 0.5
    view_interval_s: float = 0.5
    view_settle_rad: float = math.radians(20.0)
    enabled: bool = True

    def __post_init__(self) -> None:
        if self.streak < 1 or not (self.cooldown_s >= 0 and self.view_interval_s > 0):
            raise ValueError("streak >= 1, cooldown_s >= 0 and view_interval_s > 0")
        if not 0 < self.view_settle_rad <= math.pi:
            raise ValueError(f"view_settle_rad must be in (0, π], got {self.view_settle_rad!r}")


class EdgeFeedback:
    """Decides and sends the corrections (module docstring). send(camera_id, data) -> bool;
    epoch_of(camera_id): the edge's sync epoch, None when it does not sync (it cannot receive)."""

    def __init__(self, rig: Rig, send: Callable[[int, bytes], bool], epoch_of: Callable[[int], int | None],
                 config: FeedbackConfig = FeedbackConfig()) -> None:
        self.rig = rig
        self.send = send
        self.epoch_of = epoch_of
        self.config = config
        C = len(rig)
        self._centres = np.array([c.centre for c in rig])
        self._streak = np.zeros((C, 2), dtype=np.int64)
        self._told_ns = np.full((C, 2), np.iinfo(np.int64).min // 2, dtype=np.int64)
        self._view_ns: int | None = None
        self._recent: collections.deque[tuple[int, float]] = collections.deque()   # (t_ns, heading) over an interval
        self._sequence = [0] * C
        self.swaps_sent = 0
        self.views_sent = 0
        self.failed = 0

    def _send(self, correction: wire.Correction) -> None:
        if self.send(correction.camera_id, wire.encode_message(correction)):
            return
        self.failed += 1

    def _next(self, camera: int) -> int:
        self._sequence[camera] = (self._sequence[camera] + 1) & 0xFFFFFFFF
        return self._sequence[camera]

    def __call__(self, pose) -> None:
        if not self.config.enabled or pose.relabel is None:
            return
        t = int(pose.t_capture_ns)
        cooldown = round(self.config.cooldown_s * 1e9)
        crossed = pose.relabel.crossed
        for c in range(min(len(self.rig), crossed.shape[0])):
            if c not in pose.packets:
                continue
            self._streak[c] = np.where(crossed[c], self._streak[c] + 1, 0)
            due = (self._streak[c] >= self.config.streak) & (t - self._told_ns[c] >= cooldown)
            if not due.any():
                continue
            epoch = self.epoch_of(c)
            if epoch is None:
                continue
            packet = pose.packets[c]
            self._send(wire.Correction(c, epoch, self._next(c), swap_hands=bool(due[0]), swap_feet=bool(due[1]),
                                       t_capture_ns=int(packet.t_capture_ns)))
            self._told_ns[c][due] = t
            self._streak[c][due] = 0
            self.swaps_sent += 1
        interval = round(self.config.view_interval_s * 1e9)
        if not getattr(pose, "heading_known", False):
            return
        heading = float(pose.heading_rad)
        recent = self._recent
        recent.append((t, heading))
        while t - recent[0][0] > interval:
            recent.popleft()
        turned = max(abs(wrap_rad(h - heading)) for _, h in recent)
        if turned <= self.config.view_settle_rad and (self._view_ns is None or t - self._view_ns >= interval):
            self._view_ns = t
            subject = pose.blobs_m[5]
            if not np.isfinite(subject).all():
                return
            for c in range(len(self.rig)):
                epoch = self.epoch_of(c)
                if epoch is None:
                    continue
                deg = view_deg(self._centres[c], subject, pose.heading_rad)
                self._send(wire.Correction(c, epoch, self._next(c), view_deg=float(deg)))
                self.views_sent += 1

    def summary(self) -> dict:
        return {"swaps_sent": self.swaps_sent, "views_sent": self.views_sent, "send_failed": self.failed}


# -- offline: the renames applied at the host ------------------------------------------------------

_SWAPS = ((1, 2), (3, 4))      # (left, right) blob ids: hands, feet


def renamed(packet: wire.BlobPacket, hands: bool, feet: bool) -> wire.BlobPacket:
    """The packet with its left and right hands' (feet's) names exchanged, as an edge that was
    told to swap them would have sent it."""
    swap = {}
    for on, (a, b) in zip((hands, feet), _SWAPS):
        if on:
            swap[a], swap[b] = b, a
    if not swap:
        return packet
    blobs = tuple(sorted((dataclasses.replace(bl, id=swap.get(bl.id, bl.id)) for bl in packet.blobs), key=lambda bl: bl.id))
    return dataclasses.replace(packet, blobs=blobs)


class Renames:
    """What `EdgeFeedback` would have told recorded edges, applied by the host to their packets.

    Offline (`blobcap-host process`) the edges ran before the host, so they cannot be told; but
    a live edge renames its pair when told, and every later packet comes under the new names, so
    without this the offline host would face an edge's crossed labels for the whole take where a
    live one faces them for three poses, and its figures would not be the live system's. The
    edges' 2-D trackers do not get the renames (their occlusion rules go on under the old
    names), and the view angles are not applied. `send` is the `EdgeFeedback` transport;
    `apply` renames a group's packets."""

    def __init__(self, rig: Rig, config: FeedbackConfig = FeedbackConfig()) -> None:
        self.state: dict[int, list[bool]] = {}
        self.feedback = EdgeFeedback(rig, self.send, lambda camera: 0, config)

    def send(self, camera: int, data: bytes) -> bool:
        message = wire.decode_message(data)
        if isinstance(message, wire.Correction):
            flags = self.state.setdefault(camera, [False, False])
            flags[0] ^= bool(message.swap_hands)
            flags[1] ^= bool(message.swap_feet)
        return True

    def apply(self, group):
        if not any(any(f) for f in self.state.values()):
            return group
        packets = {c: renamed(p, *self.state.get(c, (False, False))) for c, p in group.packets.items()}
        return dataclasses.replace(group, packets=packets)

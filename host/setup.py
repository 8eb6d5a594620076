# SPDX-License-Identifier: MIT
"""The host's side of setting the edges up from the console (`edge.setup` is the edge's).

`SetupHub` sends the console's requests to an edge (`hal.setupwire`, on the link its packets
come from, signed with the rig key as everything the host sends) and keeps what comes back:
each request's replies, and each camera's newest complete preview JPEG, joined from its slices.
A preview is asked for only while someone looks (`preview` renews the edge's hold at most once
every `renew_s`); a preview whose slices did not all arrive is dropped and counted when a newer
one starts (UDP may lose one: the next preview is a few hundred ms away).

Thread-safe: the receiver's thread calls `on_message`, the console's request threads the rest.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hal import auth, setupwire
from hal.clock import Clock
from hal.errors import WireError

__all__ = ["SetupHub", "SetupError", "Preview"]


class SetupError(Exception):
    """A request the hub cannot send (the camera is unknown or cannot be reached); one line."""


@dataclass(frozen=True)
class Preview:
    """A camera's newest complete preview: JPEG bytes, mode, size px, capture instant (edge clock),
    number (per edge process: a learn request names the preview its regions were drawn on), the
    host instant it was completed, and the frame's seq."""

    jpeg: bytes
    mode: str
    size: tuple[int, int]
    t_capture_ns: int
    number: int
    t_received_ns: int
    seq: int = 0


class SetupHub:
    """send_to_camera(camera_id, bytes) -> bool (`host.receiver.Receiver.send_to_camera`: it
    signs); epoch_of(camera_id) -> the edge's sync epoch or None (`Receiver.sync_epoch`).
    camera_names: the rig's, by camera id. first_id: the first request id (newer than any an
    earlier host run sent: the wall clock's 10 ms ticks, as an edge's epoch)."""

    def __init__(self, send_to_camera: Callable[[int, bytes], bool], epoch_of: Callable[[int], int | None],
                 camera_names: Sequence[str], clock: Clock, *, first_id: int | None = None,
                 renew_s: float = 1.0, hold_s: float = 3.0, history: int = 256) -> None:
        self._send, self._epoch_of, self.clock = send_to_camera, epoch_of, clock
        self.camera_names = tuple(camera_names)
        self._next_id = (auth.new_epoch() if first_id is None else int(first_id)) & 0xFFFFFFFF
        self.renew_ns, self.hold_s = round(renew_s * 1e9), float(hold_s)
        self._lock = threading.Lock()
        self._replies: collections.OrderedDict[int, dict[str, Any]] = collections.OrderedDict()
        self._history = history
        self._status: dict[int, Mapping[str, Any]] = {}
        self._latest: dict[int, Preview] = {}
        self._parts: dict[tuple[int, int, int], dict[int, bytes]] = {}
        self._asked: dict[int, tuple[str, int, int]] = {}       # camera -> (mode, width, host ns asked)
        self.slices = self.previews = self.incomplete = self.refused = 0

    # -- the receiver's thread ---------------------------------------------------------------------

    def on_message(self, message: Any, t_received_ns: int) -> bool:
        """A set-up reply or preview slice from an edge; False for any other message."""
        if isinstance(message, setupwire.SetupReply):
            with self._lock:
                entry = self._replies.get(message.request_id)
                if entry is None or entry["camera_id"] != message.camera_id:
                    self.refused += 1          # not a request of ours (another host's, or stale)
                    return True
                entry.update(state=message.state, t_ns=t_received_ns)
                if message.text:
                    entry["lines"].append(message.text)
                if message.status is not None:
                    self._status[message.camera_id] = dict(message.status)
            return True
        if isinstance(message, setupwire.PreviewSlice):
            self._slice(message, t_received_ns)
            return True
        return False

    def _slice(self, s: setupwire.PreviewSlice, t_ns: int) -> None:
        with self._lock:
            self.slices += 1
            key = (s.camera_id, s.epoch, s.number)
            stale = [k for k in self._parts if k[0] == s.camera_id and k != key]
            for k in stale:     # a newer preview has started: the older one will not complete
                if k[1] != s.epoch or (k[2] - s.number) & 0xFFFFFFFF > 0x7FFFFFFF:
                    del self._parts[k]
                    self.incomplete += 1
            parts = self._parts.setdefault(key, {})
            parts[s.index] = s.data
            if len(parts) == s.count and all(i in parts for i in range(s.count)):
                del self._parts[key]
                self._latest[s.camera_id] = Preview(b"".join(parts[i] for i in range(s.count)), s.mode,
                                                    (s.width, s.height), s.t_capture_ns, s.number, t_ns, s.seq)
                self.previews += 1

    # -- the console ---------------------------------------------------------------------------------

    def _camera(self, camera_id: int) -> int:
        if not 0 <= camera_id < len(self.camera_names):
            raise SetupError(f"camera {camera_id}: the rig has cameras 0..{len(self.camera_names) - 1}")
        return camera_id

    def request(self, camera_id: int, op: str, args: Mapping[str, Any] | None = None) -> int:
        """Send a request to camera `camera_id`'s edge -> its id (for `reply`). SetupError (one
        line) when its arguments are bad or the edge cannot be reached."""
        name = self.camera_names[self._camera(camera_id)]
        epoch = self._epoch_of(camera_id)
        if epoch is None:
            raise SetupError(f"camera {camera_id} ({name}): its edge has not synced with this host yet (is it "
                             f"running, with clock sync on its link?)")
        with self._lock:
            rid = self._next_id
            self._next_id = (rid + 1) & 0xFFFFFFFF
        try:
            data = setupwire.encode(setupwire.SetupRequest(camera_id, epoch, rid, op, dict(args or {})))
        except WireError as exc:
            raise SetupError(str(exc)) from None
        with self._lock:
            self._replies[rid] = {"id": rid, "camera_id": camera_id, "op": op, "state": "sent", "lines": [],
                                  "t_ns": self.clock.now_ns()}
            while len(self._replies) > self._history:
                self._replies.popitem(last=False)
        if not self._send(camera_id, data):
            with self._lock:
                self._replies[rid]["state"] = "failed"
                self._replies[rid]["lines"].append("the request could not be sent (no address for the edge yet)")
            raise SetupError(f"camera {camera_id} ({name}): the request could not be sent to its edge")
        return rid

    def reply(self, request_id: int) -> dict[str, Any] | None:
        """What request `request_id` got: {"id", "camera_id", "op", "state" (sent, working, done,
        failed), "lines" (the replies' texts, oldest first)}; None when unknown."""
        with self._lock:
            entry = self._replies.get(request_id)
            return None if entry is None else {**entry, "lines": list(entry["lines"])}

    def preview(self, camera_id: int, mode: str, width: int = 320, fps: float = 2.0) -> Preview | None:
        """Camera `camera_id`'s newest preview in `mode` (None until one came), asking its edge for
        previews (again) when the last ask is older than renew_s or was for another mode."""
        self._camera(camera_id)
        now = self.clock.now_ns()
        with self._lock:
            asked = self._asked.get(camera_id)
            due = asked is None or asked[:2] != (mode, width) or now - asked[2] >= self.renew_ns
            if due:
                self._asked[camera_id] = (mode, width, now)
        if due:
            try:
                self.request(camera_id, "preview", {"mode": mode, "width": width, "fps": fps, "hold_s": self.hold_s})
            except SetupError:
                with self._lock:
                    self._asked.pop(camera_id, None)
                raise
        with self._lock:
            p = self._latest.get(camera_id)
            return p if p is not None and p.mode == mode else None

    def cameras(self) -> list[dict[str, Any]]:
        """Per camera: id, name, reachable (its edge synced: it can take requests) and the status
        its edge last replied (sizes, classes, unsaved models; None before a reply)."""
        with self._lock:
            status = dict(self._status)
        return [{"id": k, "name": n, "reachable": self._epoch_of(k) is not None, "status": status.get(k)}
                for k, n in enumerate(self.camera_names)]

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"slices": self.slices, "previews": self.previews, "incomplete": self.incomplete,
                    "stray_replies": self.refused, "requests": len(self._replies)}

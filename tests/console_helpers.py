# SPDX-License-Identifier: MIT
"""Test helpers for the console: synthetic blob packets, a live host run over mem://, and a
frame source that draws the avatar from the latest pose (standing in for the renderer).

`LiveRun` is the real data path minus the edge processes: a sender thread paces the projected
ground truth of a simulated performer (`hal.sim`) at 30 fps into ``mem://``, and `host.loop.run`
receives, groups, fuses and solves it on its own thread, feeding the given sinks.
"""

from __future__ import annotations

import json
import selectors
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from hal.calibration import arc_rig
from hal.clock import SystemClock
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import Blob, BlobPacket, Status, encode
from host.loop import PipelineConfig, Pipeline, PoseFrame, run
from host.receiver import Receiver, ReceiverConfig, camera_ids_of

FPS = 30.0


def synthetic_packets(rig, seq: int, t_ns: int, world: World, lost: Sequence[tuple[int, int]] = ()) -> list[BlobPacket]:
    """Every camera's packet for scene time seq/FPS: the truth's blob centres projected. lost:
    (camera, blob) pairs reported lost (R = 0)."""
    blobs_m = world.truth_3d(seq / FPS).blob_centres_m
    out = []
    for c, cam in enumerate(rig):
        px = cam.project(blobs_m)
        blobs = tuple(Blob(b, Status.LOST if (c, b) in lost else Status.TRACKED, float(px[b, 0]), float(px[b, 1]),
                           300 + 10 * c + b, 0 if (c, b) in lost else 300 + 10 * c + b) for b in range(6))
        out.append(BlobPacket(camera_id=c, seq=seq, counter=seq, t_capture_ns=t_ns, t_processed_ns=t_ns + 2_000_000,
                              t_sent_ns=t_ns + 2_100_000, width=640, height=480, blobs=blobs))
    return out


# -- the avatar, drawn -------------------------------------------------------------------------------

# Joint chains of host.body.JOINT_NAMES drawn as lines (torso→neck→head, arms, legs).
_CHAINS = ((0, 1, 2), (1, 3, 7, 11, 15), (1, 4, 8, 12, 16), (0, 5, 9, 13, 17), (0, 6, 10, 14, 18))
_BLOB_BGR = ((60, 200, 255), (80, 80, 255), (255, 120, 80), (80, 220, 80), (220, 200, 60), (200, 90, 200))


def draw_avatar(pose: PoseFrame | None, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """A front view (looking along +y) of the solved body and the six fused blobs, BGR."""
    w, h = size
    img = np.full((h, w, 3), (40, 34, 30), np.uint8)
    scale = h / 2.2
    cv2.line(img, (0, int(h * 0.93)), (w, int(h * 0.93)), (90, 90, 90), 1)

    def uv(p: np.ndarray) -> tuple[int, int]:
        return int(w / 2 + p[0] * scale), int(h * 0.93 - p[2] * scale)

    if pose is not None and pose.ik is not None:
        joints = pose.ik.joints_m
        for chain in _CHAINS:
            pts = np.array([uv(joints[j]) for j in chain], np.int32)
            cv2.polylines(img, [pts], False, (220, 220, 220), 3, cv2.LINE_AA)
    if pose is not None:
        for b, p in enumerate(pose.blobs_m):
            if np.isfinite(p).all():
                cv2.circle(img, uv(p), 9, _BLOB_BGR[b], -1, cv2.LINE_AA)
    return img


class AvatarFrames:
    """A frame source like the render worker's: `on_pose` keeps the latest pose (a sink, O(1));
    a thread draws it at `fps` into a latest-value slot; `latest_jpeg()` -> (counter, JPEG) or None.
    draw: pose -> BGR image (default `draw_avatar`)."""

    def __init__(self, fps: float = 20.0, size: tuple[int, int] = (320, 240),
                 draw: Callable[[PoseFrame], np.ndarray] | None = None) -> None:
        self.fps, self.size = fps, size
        self.draw = draw or (lambda pose: draw_avatar(pose, self.size))
        self._pose: PoseFrame | None = None
        self._latest: tuple[int, bytes] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-avatar-frames", daemon=True)

    def on_pose(self, pose: PoseFrame) -> None:
        self._pose = pose

    def latest_jpeg(self) -> tuple[int, bytes] | None:
        return self._latest

    def _run(self) -> None:
        counter, drawn = 0, None
        while not self._stop.wait(1 / self.fps):
            pose = self._pose
            if pose is None or pose is drawn:
                continue
            ok, jpeg = cv2.imencode(".jpg", self.draw(pose), [cv2.IMWRITE_JPEG_QUALITY, 85])
            if ok:
                counter += 1
                drawn, self._latest = pose, (counter, jpeg.tobytes())

    def __enter__(self) -> "AvatarFrames":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)


# -- a live host run -----------------------------------------------------------------------------------


class LiveRun:
    """Synthetic packets paced in real time through mem:// into `host.loop.run` on a thread.

    `receiver` is available once entered (for `board.attach(stats=receiver.stats)`); the sinks
    are called by the loop. `seconds` bounds the run; leaving the block stops it."""

    def __init__(self, sinks: Sequence[Callable[[PoseFrame], None]], *, cameras: int = 3, seconds: float = 30.0,
                 motion: str = "exercise", name: str = "console-live") -> None:
        self.rig = arc_rig(cameras)
        self.world = World(SimConfig(motion=motion), rig=self.rig)
        self.sinks = list(sinks)
        self.seconds = seconds
        self.url = f"mem://{name}-{id(self)}"
        self.clock = SystemClock()
        self.stop = threading.Event()
        self.receiver: Receiver | None = None
        self.errors: list[BaseException] = []
        self.sent = 0                # frames (one packet per camera each) sent so far
        self._threads: list[threading.Thread] = []

    def _send(self) -> None:
        try:
            with open_sender(self.url) as tx:
                t0 = time.monotonic()
                k = 0
                while not self.stop.is_set() and k < self.seconds * FPS:
                    # Camera 2 loses sight of the right foot for a while: statuses change too.
                    lost = ((2, 4),) if (k // 30) % 2 else ()
                    # Captured 3 ms ago: processing took 2 ms, sending 0.1 ms (see synthetic_packets).
                    for p in synthetic_packets(self.rig, k, self.clock.now_ns() - 3_000_000, self.world, lost):
                        tx.send(encode(p))
                    k += 1
                    self.sent = k
                    self.stop.wait(max(0.0, t0 + k / FPS - time.monotonic()))
        except BaseException as exc:  # noqa: BLE001 - surfaced by the test
            self.errors.append(exc)

    def _loop(self) -> None:
        try:
            run(self.receiver, Pipeline(self.rig, PipelineConfig(compare=False, receiver=ReceiverConfig(fps=FPS))),
                clock=self.clock, stop=self.stop, sinks=self.sinks)
        except BaseException as exc:  # noqa: BLE001
            self.errors.append(exc)

    def __enter__(self) -> "LiveRun":
        self.receiver = Receiver.open(self.url, camera_ids_of(self.rig), ReceiverConfig(fps=FPS), self.clock)
        self._threads = [threading.Thread(target=self._loop, daemon=True, name="test-host-loop"),
                         threading.Thread(target=self._send, daemon=True, name="test-sender")]
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(5.0)
        if self.receiver is not None:
            self.receiver.close()


# -- many stream clients ---------------------------------------------------------------------------------


class _StreamReader:
    """One ``/stream.mjpg`` client's parser: the response head, then the multipart parts, counted
    whole (closing boundary read) and checked to be JPEGs."""

    def __init__(self, boundary: bytes) -> None:
        self.boundary = b"--" + boundary + b"\r\n"
        self.buf = bytearray()
        self.status: int | None = None
        self.state = "head"
        self.length = 0
        self.frames = 0
        self.bad = 0
        self.body = b""          # a refusal's body
        self.first_s: float | None = None   # when its first whole frame came, from the burst's start

    def feed(self, data: bytes) -> None:
        self.buf += data
        while True:
            if self.state == "head":
                end = self.buf.find(b"\r\n\r\n")
                if end < 0:
                    return
                self.status = int(self.buf[:end].split(b" ", 2)[1])
                del self.buf[:end + 4]
                self.state = "boundary" if self.status == 200 else "refused"
            elif self.state == "refused":
                self.body += bytes(self.buf)
                self.buf.clear()
                return
            elif self.state == "boundary":
                if len(self.buf) < len(self.boundary):
                    return
                self.bad += self.buf[:len(self.boundary)] != self.boundary
                del self.buf[:len(self.boundary)]
                self.state = "part"
            elif self.state == "part":
                end = self.buf.find(b"\r\n\r\n")
                if end < 0:
                    return
                headers = dict(line.split(b":", 1) for line in bytes(self.buf[:end]).split(b"\r\n"))
                self.length = int(headers[b"Content-Length"])
                del self.buf[:end + 4]
                self.state = "body"
            elif self.state == "body":
                if len(self.buf) < self.length + 2:
                    return
                jpeg = self.buf[:self.length]
                self.bad += not (jpeg[:2] == b"\xff\xd8" and jpeg[-2:] == b"\xff\xd9" and
                                 self.buf[self.length:self.length + 2] == b"\r\n")
                del self.buf[:self.length + 2]
                self.frames += 1
                if self.first_s is None:
                    self.first_s = time.monotonic()
                self.state = "boundary"


def stream_clients(address: tuple[str, int], n: int, want: int, *, boundary: str = "blobcapframe",
                   path: str = "/stream.mjpg", deadline_s: float = 60.0, stop: threading.Event | None = None,
                   on_ready: Callable[[list[int | None]], None] | None = None) -> list[dict]:
    """`n` clients of ``path`` read by one selector: every connection opened at once (the burst
    that a listen backlog of 5 could not take), then read until each streaming one has `want`
    frames, every refused one its body, or `stop` is set, or `deadline_s` passes (a failure bound,
    not a measure). on_ready(statuses): once every client has its response status and every
    refused one its body. Per client:
    status, frames, bad (malformed parts), body, first_s (seconds from the burst to its first
    whole frame, None without one)."""
    sel = selectors.DefaultSelector()
    t0 = time.monotonic()
    readers: dict[socket.socket, _StreamReader] = {}
    for _ in range(n):
        sock = socket.socket(socket.AF_INET6 if ":" in address[0] else socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        sock.connect_ex(address)
        readers[sock] = _StreamReader(boundary.encode())
        sel.register(sock, selectors.EVENT_WRITE)
    request = f"GET {path} HTTP/1.1\r\nHost: {address[0]}\r\n\r\n".encode()
    open_ = set(readers)
    ready = False
    deadline = time.monotonic() + deadline_s
    try:
        while open_ and time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            for key, mask in sel.select(0.1):
                sock, r = key.fileobj, readers[key.fileobj]
                if mask & selectors.EVENT_WRITE:           # connected: send the request, then only read
                    try:
                        sock.sendall(request)
                    except OSError:
                        r.status = r.status or -1
                        open_.discard(sock)
                        sel.unregister(sock)
                        continue
                    sel.modify(sock, selectors.EVENT_READ)
                    continue
                try:
                    data = sock.recv(1 << 16)
                except BlockingIOError:
                    continue
                except OSError:
                    data = b""
                if data:
                    r.feed(data)
                if not data or (r.status == 200 and r.frames >= want):
                    r.status = r.status or -1
                    open_.discard(sock)
                    sel.unregister(sock)
            # Ready once every client has its status and every refused one its whole body (the
            # server closes it after the body): a refusal's status can come a read before its body.
            if not ready and all(r.status is not None and (r.status == 200 or sock not in open_)
                                 for sock, r in readers.items()):
                ready = True
                if on_ready is not None:
                    on_ready([r.status for r in readers.values()])
    finally:
        for sock in readers:
            sock.close()
        sel.close()
    return [{"status": r.status, "frames": r.frames, "bad": r.bad, "body": r.body.decode("latin-1"),
             "first_s": None if r.first_s is None else r.first_s - t0} for r in readers.values()]


def _main_stream_clients(argv: list[str]) -> None:
    """``python tests/console_helpers.py HOST PORT N WANT``: `stream_clients` in a process of its
    own (so the readers' Python does not share the served process's GIL). Prints one line
    ``ready [statuses]`` once every client has its status, then the per-client JSON; stops early
    when stdin closes."""
    host, port, n, want = argv[0], int(argv[1]), int(argv[2]), int(argv[3])
    stop = threading.Event()

    def watch_stdin() -> None:
        sys.stdin.read()
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()

    def ready(statuses: list[int | None]) -> None:
        print("ready", json.dumps(statuses), flush=True)

    print(json.dumps(stream_clients((host, port), n, want, stop=stop, on_ready=ready)), flush=True)


if __name__ == "__main__":
    _main_stream_clients(sys.argv[1:])

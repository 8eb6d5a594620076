# SPDX-License-Identifier: MIT
"""The console's MJPEG stream under many clients: 50 viewers connecting in one burst are all
served while the host keeps its pose rate; clients beyond the bound get a clear 503; a stalled
client is dropped at its send timeout.

Everything is waited for on conditions (frames counted, counters reached), never slept for; the
deadlines are failure bounds only, so a busy 2-core machine makes these slower, not red.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
from console_helpers import AvatarFrames, LiveRun, stream_clients
from helpers import wait_until

from host.space.console import ConsoleConfig, ConsoleServer, StatusBoard

HELPERS = Path(__file__).resolve().parent / "console_helpers.py"


class Watched:
    """A frame provider wrapper that counts its calls and remembers which threads made them."""

    def __init__(self, frames):
        self.frames = frames
        self.calls = 0
        self.threads: set[str] = set()

    def __call__(self):
        self.calls += 1
        self.threads.add(threading.current_thread().name)
        return self.frames()


class Counted:
    """A pose sink remembering the frames (seq) solved (read without the board's snapshot, which
    asks for a frame too)."""

    def __init__(self):
        self.seqs: list[int] = []

    @property
    def n(self) -> int:
        return len(self.seqs)

    def __call__(self, pose):
        self.seqs.append(int(pose.seq))

    def missing(self, first: int, end: int) -> list[int]:
        """The frames in [first, end) the loop has not solved, once it has solved a later one."""
        wait_until(lambda: self.seqs and self.seqs[-1] >= end, f"the loop to solve frame {end}")
        return sorted(set(range(first, end)) - set(self.seqs))


class NoiseFrames:
    """A new noisy JPEG every call (counter, bytes): large when big."""

    def __init__(self, size=(160, 120), quality=80):
        self.size, self.quality, self.counter = size, quality, 0
        self.rng = np.random.default_rng(0)
        self._lock = threading.Lock()

    def __call__(self):
        with self._lock:
            self.counter += 1
            w, h = self.size
            img = self.rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            return self.counter, cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])[1].tobytes()


def test_fifty_stream_clients_are_all_served_and_the_host_keeps_its_pose_rate():
    """50 clients of /stream.mjpg in one burst (a process of their own, so their reading does not
    share our GIL), on a live host run (30 poses a second, a drawn avatar at up to 30 fps): every
    one gets 200 and 45 whole JPEG parts, the host solves the frames sent meanwhile as it does
    without viewers, and the frame provider is called by the stream thread alone (its cost does not grow with
    the viewers)."""
    want, n = 45, 50
    board, poses, live = StatusBoard(), Counted(), LiveRun([], cameras=3, seconds=300, name="console-clients")
    with AvatarFrames(fps=30) as avatar:
        frames = Watched(avatar.latest_jpeg)
        board.attach(frames=frames)
        live.sinks[:] = [board.on_pose, avatar.on_pose, poses]
        with live, ConsoleServer(board, ConsoleConfig(port=0)).start() as server:
            board.attach(stats=live.receiver.stats, camera_names=live.rig.names)

            # Without viewers: the reference pose count per frame sent, over 60 frames.
            wait_until(lambda: poses.n >= 30 and avatar.latest_jpeg() is not None, "the run to produce poses and frames")
            sent_0, poses_0, t_0, drawn_0 = live.sent, poses.n, time.monotonic(), avatar.latest_jpeg()[0]
            wait_until(lambda: live.sent >= sent_0 + 60, "60 more frames sent")
            sent_1, poses_1, t_1, drawn_1 = live.sent, poses.n, time.monotonic(), avatar.latest_jpeg()[0]
            assert frames.calls == 0                # nobody watching: the provider is not asked

            proc = subprocess.Popen([sys.executable, str(HELPERS), *map(str, server.address), str(n), str(want)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            try:
                ready = proc.stdout.readline()
                # From every client having its answer until every one has its frames.
                sent_2, poses_2, t_2, drawn_2 = live.sent, poses.n, time.monotonic(), avatar.latest_jpeg()[0]
                threads_ready = set(frames.threads)
                result = proc.stdout.readline()
                sent_3, poses_3, t_3, drawn_3 = live.sent, poses.n, time.monotonic(), avatar.latest_jpeg()[0]
                counters = server.fanout.counters()
            finally:
                proc.stdin.close()
                proc.wait(30)
            missing_0, missing_50 = poses.missing(sent_0, sent_1), poses.missing(sent_2, sent_3)
            dropped = live.receiver.stats().handoff_dropped
    assert not live.errors
    assert ready.startswith("ready ") and json.loads(ready[6:]) == [200] * n, ready
    clients = json.loads(result)
    frames_each = sorted(c["frames"] for c in clients)
    assert all(c["status"] == 200 and c["bad"] == 0 for c in clients), clients
    assert frames_each[0] >= want, frames_each
    assert counters.refused == 0 and counters.dropped == 0

    # The host kept pace: it solved the frames sent while the 50 streamed as it did without
    # them. Counted by frame (seq), not timed: a loaded machine solves them later. An overloaded
    # one loses a few frames with no viewer at all (a loop starved past the hand-off depth), so
    # the bar is "no worse than without viewers", with 5% of the frames as the margin.
    frames_0, frames_50 = sent_1 - sent_0, sent_3 - sent_2
    span_0, span_50 = t_1 - t_0, t_3 - t_2
    figures = (f"0 clients: {poses_1 - poses_0} poses for {frames_0} frames sent ({len(missing_0)} not solved), "
               f"{(drawn_1 - drawn_0) / span_0:.1f} frames drawn/s, {(poses_1 - poses_0) / span_0:.1f} poses/s; "
               f"{n} clients: {poses_3 - poses_2} poses for {frames_50} frames sent ({len(missing_50)} not solved), "
               f"{(drawn_3 - drawn_2) / span_50:.1f} frames drawn/s, {(poses_3 - poses_2) / span_50:.1f} poses/s; "
               f"frames per client {frames_each[0]}-{frames_each[-1]}; parts sent {counters.frames_sent}, skipped "
               f"{counters.frames_skipped}; provider calls {frames.calls}; hand-off dropped {dropped}")
    print(figures)
    assert frames_50 >= want // 2, figures                  # the window is long enough to mean something
    assert len(missing_50) / frames_50 <= len(missing_0) / frames_0 + 0.05, (missing_0, missing_50, figures)
    # One thread asks for frames, whatever the number of viewers (it was one per client).
    assert threads_ready <= {"blobcap-console-stream"} and frames.threads == {"blobcap-console-stream"}, frames.threads


def test_clients_beyond_the_bound_get_a_clear_503_and_a_freed_slot_is_reused():
    board = StatusBoard().attach(frames=NoiseFrames())
    with ConsoleServer(board, ConsoleConfig(port=0, max_streams=3)).start() as server:
        stop = threading.Event()
        clients = stream_clients(server.address, 5, 10**9, stop=stop, on_ready=lambda statuses: stop.set())
        assert sorted(c["status"] for c in clients) == [200, 200, 200, 503, 503], clients
        refusal = next(c["body"] for c in clients if c["status"] == 503)
        assert "max_streams" in refusal and refusal.count("\n") == 1, refusal
        wait_until(lambda: server.fanout.counters().streams == 0, "the closed streams to end")
        again = stream_clients(server.address, 3, 2)
        assert [c["status"] for c in again] == [200] * 3 and all(c["frames"] >= 2 for c in again), again
        status = server.status()["video"]
    assert status["streams_refused"] == 2 and status["max_streams"] == 3


def test_a_stalled_client_is_dropped_at_its_send_timeout_and_the_others_stream_on():
    frames = NoiseFrames(size=(640, 480), quality=95)     # ~0.4 MB a frame: a stalled socket fills at once
    board = StatusBoard().attach(frames=frames)
    with ConsoleServer(board, ConsoleConfig(port=0, send_timeout_s=0.5)).start() as server:
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(server.address)
        stalled.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: x\r\n\r\n")   # ... and never reads
        try:
            wait_until(lambda: server.fanout.counters().streams == 1, "the stalled client's stream")
            healthy = stream_clients(server.address, 2, 5)
            assert [c["status"] for c in healthy] == [200, 200] and min(c["frames"] for c in healthy) >= 5
            wait_until(lambda: server.fanout.counters().dropped == 1, "the stalled client to be dropped")
            wait_until(lambda: server.fanout.counters().streams == 0, "no stream left")
        finally:
            stalled.close()

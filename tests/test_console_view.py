# SPDX-License-Identifier: MIT
"""The console's 3-D view, drawn by the browser: the scene it is given once (scene.json), each pose
as a server-sent event (pose.events, a few hundred bytes), three.js served from the package, and
status.json gzipped. The page itself in a real browser: test_console_browser.py."""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import socket
import threading
import urllib.request

import numpy as np
import pytest
from helpers import wait_until

from hal.calibration import arc_rig
from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES, BodyDims
from host.space.console import ConsoleConfig, ConsoleServer, StatusBoard
from host.space.console.stream import SSE_OPENING, Fanout, FanoutConfig, sse_event
from host.space.console.view import STATUS_CODES, pose_event, scene_description
from host.space.scene import SceneConfig
from test_console import fed  # noqa: F401 - the fixture

# tests pin the vendored file (host/space/console/vendor/README.md says how to refresh it).
THREE_SHA256 = "58adf53c787d8d845399ebf57a977fe6bc7d8b3c6b05cc09a02d373999be1e38"


def test_the_scene_holds_the_rig_the_pitch_and_the_avatar():
    rig = arc_rig(4)
    dims = BodyDims.from_height(1.75)
    desc = scene_description(rig, dims, SceneConfig())
    json.dumps(desc, allow_nan=False)
    assert [c["name"] for c in desc["cameras"]] == rig.names
    for c, cam in zip(desc["cameras"], rig.cameras):
        assert np.allclose(c["centre"], cam.centre, atol=1e-5) and np.allclose(c["R"], cam.R, atol=1e-6)
        fx, fy, cx, cy = c["K"]
        # A pixel the camera sees a world point at is back on that point's ray: the page's
        # pixelPoint (C + d·Rᵀ·K⁻¹·[u, v, 1]) inverts the projection.
        p = np.array([0.3, -0.2, 1.1])
        u, v = cam.project(p[None])[0]
        d = float((cam.R @ (p - cam.centre))[2])
        back = np.asarray(c["centre"]) + d * np.asarray(c["R"]).T @ [(u - cx) / fx, (v - cy) / fy, 1.0]
        assert np.allclose(back, p, atol=1e-3)
    assert desc["pitch"] == {"size_m": [4.0, 6.0], "wall_height_m": 0.25, "ball_radius_m": 0.11}
    parts = desc["avatar"]["parts"]
    assert len(parts) == 16 and desc["joint_names"] == list(JOINT_NAMES) and desc["blob_names"] == list(BLOB_NAMES)
    for p in parts:
        assert all(0 <= i < len(JOINT_NAMES) for i in p["a"] + p["b"]) and 0.01 < p["r"] < 0.2
        assert len(p["colour"]) == 7 and p["colour"].startswith("#")
    left = next(p for p in parts if p["a"] == [JOINT_NAMES.index("left_hip")] and p["b"] == [JOINT_NAMES.index("left_knee")])
    right = next(p for p in parts if p["a"] == [JOINT_NAMES.index("right_hip")])
    assert left["colour"] != right["colour"]               # left tinted blue, right red


def test_a_pose_event_is_the_pose_in_millimetres_in_well_under_a_kilobyte(fed):  # noqa: F811
    board, poses, _ = fed
    pose = next(p for p in poses if p.ik is not None)
    data = pose_event(pose, {"kicks": 2, "ball_m": [0.12, 0.35, 0.11]}, 7)
    assert b"\n" not in data and len(data) < 1024
    e = json.loads(data)
    assert (e["n"], e["i"], e["k"], e["ball"]) == (7, pose.index, 2, [120, 350, 110])
    assert np.abs(np.array(e["j"]) / 1000 - pose.ik.joints_m).max() <= 0.0005
    for i, b in enumerate(e["b"]):
        if np.isfinite(pose.blobs_m[i]).all():
            assert np.abs(np.array(b) / 1000 - pose.blobs_m[i]).max() <= 0.0005
    names = pose.track.names if pose.track is not None else None
    assert len(e["s"]) == 6 and set(e["s"]) <= set(STATUS_CODES.values())
    if names is not None:
        assert e["s"] == "".join(STATUS_CODES[n] for n in names)
    bare = json.loads(pose_event(dataclasses.replace(poses[0], ik=None), None, 1))
    assert bare["j"] is None and bare["ball"] is None and bare["k"] is None


def test_an_event_is_one_data_line():
    assert sse_event(b'{"a":1}') == b'data: {"a":1}\n\n'
    with pytest.raises(ValueError):
        sse_event(b"two\nlines")


def _read_events(sock: socket.socket, n: int) -> tuple[bytes, list[dict]]:
    buf = b""
    while buf.count(b"\n\n") < n + 1:          # the retry line, then n events
        chunk = sock.recv(65536)
        assert chunk, "the event stream ended"
        buf += chunk
    head, _, body = buf.partition(b"\r\n\r\n")
    events = [json.loads(block[len(b"data: "):]) for block in body.split(b"\n\n") if block.startswith(b"data: ")]
    return head, events


def test_the_server_streams_each_new_pose_once_and_serves_the_scene_and_three_js(fed):  # noqa: F811
    board_fed, poses, _ = fed
    rig = arc_rig(3)
    board = StatusBoard(rig.names)
    board.attach(scene_info=scene_description(rig, BodyDims.from_height(1.75), SceneConfig()),
                 scene=lambda: {"kicks": 1, "ball_m": [0.0, 0.5, 0.11]})
    with ConsoleServer(board, ConsoleConfig(port=0)).start() as server:
        host, port = server.address
        with urllib.request.urlopen(server.url + "scene.json", timeout=5) as r:
            assert json.loads(r.read())["cameras"][0]["name"] == rig.names[0]
        with urllib.request.urlopen(server.url + "three.min.js", timeout=5) as r:
            body = r.read()
            assert r.headers["Content-Type"].startswith("text/javascript") and "max-age" in r.headers["Cache-Control"]
        assert hashlib.sha256(body).hexdigest() == THREE_SHA256 and b'REVISION="111"' in body
        with urllib.request.urlopen(server.url, timeout=5) as r:
            csp = r.headers["Content-Security-Policy"]
            page = r.read()
        assert "script-src 'self'" in csp and b'<script src="three.min.js">' in page

        sock = socket.create_connection((host, port), timeout=10)
        try:
            sock.sendall(b"GET /pose.events HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n\r\n")
            wait_until(lambda: server.events.counters().streams == 1, "the event stream to be adopted", 10, 0.01)
            for p in poses[:5]:
                board.on_pose(p)
                wait_until(lambda: server.events.counters().frames_sent >= board._poses, "the event to go out", 10,
                           0.005)
            head, events = _read_events(sock, 5)
        finally:
            sock.close()
        assert b"200 OK" in head and b"Content-Type: text/event-stream" in head
        assert [e["n"] for e in events] == [1, 2, 3, 4, 5]             # each pose once, in order
        assert [e["i"] for e in events] == [p.index for p in poses[:5]]
        assert all(e["k"] == 1 and e["ball"] == [0, 500, 110] for e in events)
        c = server.events.counters()
        assert c.bytes_sent / c.frames_sent < 1024
        status = server.status()
        assert status["view3d"]["events_sent"] == 5


def test_status_json_is_gzipped_for_browsers_that_take_it(fed):  # noqa: F811
    board, _, _ = fed
    with ConsoleServer(board, ConsoleConfig(port=0)).start() as server:
        req = urllib.request.Request(server.url + "status.json", headers={"Accept-Encoding": "gzip, deflate"})
        with urllib.request.urlopen(req, timeout=5) as r:
            assert r.headers["Content-Encoding"] == "gzip" and r.headers["Vary"] == "Accept-Encoding"
            zipped = r.read()
        with urllib.request.urlopen(server.url + "status.json", timeout=5) as r:
            assert r.headers.get("Content-Encoding") is None
            plain = r.read()
    a, b = json.loads(gzip.decompress(zipped)), json.loads(plain)
    assert a["poses"] == b["poses"] and a["blobs"] == b["blobs"]
    assert len(zipped) < 0.5 * len(plain)


def test_a_run_without_a_scene_says_so():
    """The page then shows the host's rendering, with this reason."""
    with ConsoleServer(StatusBoard(["a"]), ConsoleConfig(port=0)).start() as server:
        with urllib.request.urlopen(server.url + "scene.json", timeout=5) as r:
            assert json.loads(r.read()) == {"available": False, "reason": "this run has no scene to draw"}


def test_the_watch_bench_counts_the_hosts_processes_and_not_the_edges():
    """bench --watch's CPU split, on a real process tree: a parent with a busy child counted as
    the host's and a busy child named like an edge agent counted apart."""
    import subprocess
    import sys

    from host.bench.watch import cpu_split

    spin = "import time, sys\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\nprint('ok', flush=True)\nsys.stdin.read()"
    parent = subprocess.Popen([sys.executable, "-c", f"""
import subprocess, sys
a = subprocess.Popen([sys.executable, "-c", {spin!r}], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
b = subprocess.Popen([sys.executable, "-c", {spin!r}, "edge.cli"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
a.stdout.readline(); b.stdout.readline()
print("ready", flush=True)
sys.stdin.read()
"""], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert parent.stdout.readline().strip() == b"ready"
        split = cpu_split(parent.pid, None)
    finally:
        parent.stdin.close()
        parent.wait(timeout=30)
    assert split["host"] >= 0.25 and split["edges"] >= 0.25 and split["browser"] == 0.0


class _Events:
    """A pose-event provider for the fan-out in push mode: (counter, one line of `size` bytes),
    counting its calls."""

    def __init__(self, size: int = 300) -> None:
        self.counter, self.size, self.calls = 0, size, 0

    def __call__(self):
        self.calls += 1
        if self.counter == 0:
            return None
        return self.counter, (b'{"n":%d,"pad":"' % self.counter) + b"x" * self.size + b'"}'


def _reader(sock: socket.socket, got: list[int]) -> threading.Thread:
    def read() -> None:
        buf = b""
        while chunk := sock.recv(65536):
            buf += chunk
            *blocks, buf = buf.split(b"\n\n")
            got.extend(json.loads(b[len(b"data: "):])["n"] for b in blocks if b.startswith(b"data: "))
    t = threading.Thread(target=read, daemon=True)
    t.start()
    return t


def test_pushed_events_never_hold_the_producer_and_a_stalled_viewer_is_dropped():
    events = _Events(size=20_000)             # big events: a viewer that does not read fills its buffers at once
    fan = Fanout(events, FanoutConfig(max_fps=1000, poll_s=None, send_timeout_s=0.5, stream_buffer_bytes=4096),
                 part=sse_event).start()
    try:
        for _ in range(3):
            fan.notify()                      # nobody watching: the provider is not even asked
        assert events.calls == 0
        stalled, stalled_peer = socket.socketpair()
        reading, reading_peer = socket.socketpair()
        stalled_peer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        events.counter = 1
        assert fan.adopt(stalled, SSE_OPENING, "stalled") and fan.adopt(reading, SSE_OPENING, "reading")
        got: list[int] = []
        reader = _reader(reading_peer, got)
        # The stream thread takes new viewers in and sends each the newest event: from then on a
        # notify reaches them (before it, one that came under load found nobody and was no skip).
        wait_until(lambda: got == [1], "the viewers to be taken in (the newest event at once)", 20, 0.01)

        def produce() -> None:
            for n in range(2, 202):
                events.counter = n
                fan.notify()
        producer = threading.Thread(target=produce, daemon=True)
        producer.start()
        producer.join(60)
        assert not producer.is_alive(), "the producer is stuck behind a viewer that does not read"
        # The reading viewer ends on the newest event, each one at most once and in order; the
        # stalled one is ended by the stream thread once it has taken nothing for 0.5 s.
        wait_until(lambda: got and got[-1] == 201, "the reading viewer to get the newest event", 20, 0.01)
        assert got == sorted(set(got))
        wait_until(lambda: fan.counters().dropped == 1, "the stalled viewer to be dropped", 20, 0.01)
        # The counters follow the bytes (a reader may see an event before its send is counted).
        wait_until(lambda: fan.counters().frames_sent >= len(got), "the events read to be counted", 20, 0.01)
        c = fan.counters()
        assert c.streams == 1 and c.frames_skipped >= 200 - (len(got) - 1) - 1
        assert events.calls <= 200 + 2        # once per pose (and once per new viewer), however many watch
    finally:
        fan.close()
    reader.join(10)
    assert not reader.is_alive()              # closing ended the stream
    for s in (stalled_peer, reading_peer):
        s.close()


def test_a_new_viewer_gets_the_newest_event_at_once_and_one_not_yet_due_gets_it_later():
    events = _Events()
    events.counter = 5
    fan = Fanout(events, FanoutConfig(max_fps=1, poll_s=None), part=sse_event).start()
    try:
        sock, peer = socket.socketpair()
        got: list[int] = []
        reader = _reader(peer, got)
        assert fan.adopt(sock, SSE_OPENING, "viewer")
        wait_until(lambda: got == [5], "the newest event without a new pose", 10, 0.005)  # no notify needed
        events.counter = 6
        fan.notify()                          # not due yet (1 a second): the stream thread sends it when due
        events.counter = 7
        fan.notify()
        wait_until(lambda: got[-1] == 7 and fan.counters().frames_sent == len(got),
                   "the newest event once the viewer is due, counted", 10, 0.005)
        # [5, 6, 7] only if this thread was held up for a second between the two (a loaded machine)
        assert got in ([5, 7], [5, 6, 7]) and fan.counters().frames_skipped == 3 - len(got)
    finally:
        fan.close()
    reader.join(10)
    peer.close()


def test_the_watch_bench_takes_each_windows_latency_from_the_demos_trace():
    from host.bench.watch import _window

    trace = {"t_capture_ns": [10, 20, 30, 40, 50], "latency_ms": [1.0, 2.0, 9.0, 4.0, 100.0]}
    w = _window(trace, 20, 50)                 # [20, 50): the 3 poses captured in it, not the 100 ms one after
    assert w["n"] == 3 and w["p50"] == 4.0 and 4.0 < w["p99"] <= 9.0
    assert _window(trace, 60, 70)["n"] == 0

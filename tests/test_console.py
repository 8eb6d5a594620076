# SPDX-License-Identifier: MIT
"""host.space.console: the status board's JSON, the HTTP endpoints (page, status, MJPEG), slow and
stalled clients, the access token beyond loopback, --no-console, and the terminal table.
(Many stream clients at once: test_console_clients.py.)"""

from __future__ import annotations

import http.client
import io
import json
import logging
import re
import socket
import sys
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
from console_helpers import AvatarFrames, LiveRun, synthetic_packets
from helpers import Child, free_tcp_port, free_udp_port, wait_until

from hal.calibration import arc_rig
from hal.clock import SystemClock
from hal.errors import ConfigError, DeviceError
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import BLOB_NAMES, encode
from host.space.console import (STAGES, ConsoleConfig, ConsoleServer, StatusBoard, TerminalStatus, console_session,
                          format_table)
from host.space.console.server import _STATUS_MAX_AGE_S, BOUNDARY, Access, check_token, page_html
from host.loop import PipelineConfig, Pipeline
from host.receiver import ReceiverConfig

PERIOD_NS = round(1e9 / 30)


def strict_json(body: bytes) -> dict:
    """What a browser's JSON.parse accepts: no NaN or Infinity."""
    def reject(name: str):
        raise ValueError(f"{name} in JSON")
    return json.loads(body, parse_constant=reject)


@pytest.fixture(scope="module")
def fed():
    """A board fed 40 poses of a 3-camera rig through the real Assembler and Pipeline, with a
    fake time base: camera 2 lost packet 10 and sent nothing after frame 29 (dead by the end), and
    reports the right foot lost on even frames."""
    rig = arc_rig(3)
    world = World(SimConfig(motion="exercise"), rig=rig)
    asm = ReceiverConfig(fps=30).assembler(range(3), t_start_ns=1_000_000_000)
    pipeline = Pipeline(rig, PipelineConfig(compare=False))
    board = StatusBoard(rig.names)
    now = [0]
    ticks = iter(range(10**9))

    def fake_now() -> int:   # fusion and IK each take 0.25 ms of fake time
        return now[0] + 250_000 * (next(ticks) % 2 + 1)

    poses = []
    for k in range(40):
        t = 1_000_000_000 + k * PERIOD_NS
        lost = ((2, 4),) if k % 2 == 0 else ()
        for p in synthetic_packets(rig, k, t, world, lost):
            if p.camera_id == 2 and (k == 10 or k >= 30):
                continue
            now[0] = t + 3_000_000                       # arrives 0.9 ms after it was sent
            for g in asm.push(p, now[0], f"cam{p.camera_id}"):
                poses.append(pipeline.process(g, fake_now))
        now[0] = t + 3_000_000 + PERIOD_NS // 2 + 1
        for g in asm.poll(now[0]):
            poses.append(pipeline.process(g, fake_now))
    for pose in poses:
        board.on_pose(pose)
    end = now[0] + 800_000_000     # 0.8 s on: camera 2, silent for 1.1 s, is dead; 0 and 1 are not
    asm.poll(end)
    board.attach(stats=lambda: asm.stats(end), scene=lambda: {"kicks": 3, "ball_m": np.array([0.5, 0.0, np.nan])})
    return board, poses, world


def test_snapshot_schema_and_values(fed):
    board, poses, world = fed
    s = strict_json(json.dumps(board.snapshot(), allow_nan=False).encode())
    assert s["schema"] == 1 and s["poses"] == len(poses) >= 39
    assert set(s) >= {"t_ns", "uptime_s", "note", "pose_rate_hz", "pose", "latency_ms", "blobs", "joints", "cameras",
                      "receiver", "scene", "kicks", "video"}
    assert "robot" not in s                          # no robot link attached: no section
    assert s["pose_rate_hz"] == pytest.approx(30, rel=0.05)
    lat = s["latency_ms"]
    assert list(lat["stages_p50"]) == list(STAGES) == list(poses[-1].stages_ms())
    assert lat["stages_p50"]["edge"] == pytest.approx(2.0) and lat["stages_p50"]["send"] == pytest.approx(0.1)
    assert lat["stages_p50"]["network"] == pytest.approx(0.9)
    assert lat["window_s"] == 1.0 and 29 <= lat["n"] <= 31    # the last second of poses only
    totals = [p.latency_ns / 1e6 for p in poses[-lat["n"]:]]
    assert lat["total_p50"] == pytest.approx(np.median(totals)) and lat["total_p99"] >= lat["total_p50"]
    assert s["pose"]["index"] == poses[-1].index and s["pose"]["fusion"] == "lsq" and s["pose"]["solved"]

    truth = world.truth_3d(poses[-1].seq / 30).blob_centres_m
    assert [b["name"] for b in s["blobs"]] == list(BLOB_NAMES)
    for b, blob in enumerate(s["blobs"]):
        assert blob["fused"] and blob["n_rays"] == 2      # camera 2 is gone by the last pose
        assert np.allclose(blob["position_m"], truth[b], atol=1e-3)
    assert len(s["joints"]["names"]) == len(s["joints"]["position_m"]) == 19

    cams = s["cameras"]
    assert [c["name"] for c in cams] == arc_rig(3).names and [c["alive"] for c in cams] == [True, True, False]
    assert cams[0]["packets_per_s"] > 0 and cams[2]["packets_per_s"] == 0.0
    assert cams[2]["lost"] == 1 and cams[2]["loss_ratio"] == pytest.approx(1 / 30)
    assert cams[0]["loss_ratio"] == 0.0 and cams[0]["received"] == 40 and cams[0]["seq"] == 39
    assert cams[2]["seq"] == 29
    assert [b["status"] for b in cams[2]["blobs"]][3:5] == ["tracked", "tracked"]   # frame 29 is odd
    assert cams[1]["blobs"][0] == {"name": "head", "status": "tracked", "reliability": 310,
                                   "x_px": pytest.approx(cams[1]["blobs"][0]["x_px"]),
                                   "y_px": pytest.approx(cams[1]["blobs"][0]["y_px"])}
    assert s["receiver"]["groups"] >= 39 and "cameras 2/3 alive" in s["receiver"]["summary"]
    assert s["kicks"] == 3 and s["scene"]["ball_m"] == [0.5, 0.0, None]
    assert s["video"] == {"available": False, "frame": None}


def test_lost_blob_status_and_robot_section():
    rig = arc_rig(2)
    world = World(SimConfig(motion="exercise"), rig=rig)
    asm = ReceiverConfig(fps=30).assembler(range(2), t_start_ns=1_000_000_000)
    pipeline = Pipeline(rig, PipelineConfig(compare=False))
    board = StatusBoard(rig.names)
    for p in synthetic_packets(rig, 0, 1_000_000_000, world, lost=((1, 4),)):
        for g in asm.push(p, 1_003_000_000, "x"):
            board.on_pose(pipeline.process(g, lambda: 1_004_000_000))
    board.attach(robot=lambda: {"link": "connected", "port": "/dev/ttyUSB0", "sent": 12})
    s = board.snapshot()
    assert s["cameras"][1]["blobs"][4] == {"name": "right_foot", "status": "lost", "reliability": 0,
                                           "x_px": pytest.approx(s["cameras"][1]["blobs"][4]["x_px"]),
                                           "y_px": pytest.approx(s["cameras"][1]["blobs"][4]["y_px"])}
    assert s["blobs"][4]["n_rays"] == 1 or not s["blobs"][4]["fused"]    # one ray cannot fuse a point
    assert s["robot"] == {"link": "connected", "port": "/dev/ttyUSB0", "sent": 12}
    assert s["cameras"][0]["alive"] is None             # no receiver statistics attached


def test_empty_board_and_failing_providers(caplog):
    board = StatusBoard(["a", "b"])

    def broken():
        raise RuntimeError("renderer crashed")

    board.attach(scene=broken, frames=broken, stats=broken)
    with caplog.at_level(logging.ERROR, logger="host.space.console.board"):
        s = strict_json(json.dumps(board.snapshot(), allow_nan=False).encode())
        board.snapshot()
    assert s["poses"] == 0 and s["pose"] is None and s["pose_rate_hz"] is None
    assert s["latency_ms"]["stages_p50"] == dict.fromkeys(STAGES) and s["latency_ms"]["n"] == 0
    assert all(b["position_m"] is None and not b["fused"] for b in s["blobs"])
    assert [c["name"] for c in s["cameras"]] == ["a", "b"] and s["scene"] is None and s["kicks"] is None
    assert s["video"]["available"] is False
    assert len([r for r in caplog.records if "provider failed" in r.getMessage()]) == 3   # once each, not per call


def test_on_pose_is_cheap_and_providers_are_rate_limited(fed):
    board, poses, _ = fed
    calls = []
    board2 = StatusBoard(provider_max_age_s=0.5).attach(stats=lambda: calls.append(1) or None)
    for _ in range(20):
        for p in poses:
            board2.on_pose(p)
    assert calls == []                                   # cheap: a pose asks no provider (readers do)
    for _ in range(20):
        board2.snapshot()
    assert len(calls) == 1                               # 20 readers in 0.5 s: one receiver call


# -- the HTTP side -------------------------------------------------------------------------------------


class NoiseFrames:
    """A frame source: a new JPEG every call (counter, bytes), noisy so it is large when big."""

    def __init__(self, size=(160, 120), quality=80):
        self.size, self.quality, self.counter = size, quality, 0
        self._lock = threading.Lock()
        self.rng = np.random.default_rng(0)

    def __call__(self):
        with self._lock:
            self.counter += 1
            w, h = self.size
            img = self.rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            cv2.putText(img, str(self.counter), (5, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 1, (255, 255, 255), 2)
            return self.counter, cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])[1].tobytes()


def read_part(resp) -> tuple[dict[str, str], bytes]:
    """The next part of a multipart/x-mixed-replace body (after its opening boundary), and the
    boundary that closes it."""
    headers = {}
    while (line := resp.readline()) not in (b"\r\n", b""):
        k, _, v = line.decode().partition(":")
        headers[k.strip().lower()] = v.strip()
    body = resp.read(int(headers["content-length"]))
    assert resp.readline() == b"\r\n" and resp.readline() == f"--{BOUNDARY}\r\n".encode()
    return headers, body


def read_parts(resp, n: int) -> list[tuple[dict[str, str], bytes]]:
    """The opening boundary of an http.client response's multipart body, then n parts."""
    line = resp.readline()
    assert line == f"--{BOUNDARY}\r\n".encode(), line
    return [read_part(resp) for _ in range(n)]


@pytest.fixture
def served():
    board = StatusBoard(["cam_a"])
    frames = NoiseFrames()
    board.attach(frames=frames)
    with ConsoleServer(board, ConsoleConfig(port=0, max_fps=60, send_timeout_s=3.0)).start() as server:
        yield board, server, frames


def test_page_status_and_single_frame_endpoints(served):
    board, server, _ = served
    with urllib.request.urlopen(server.url, timeout=5) as r:
        assert r.headers["Content-Type"].startswith("text/html")
        assert "default-src 'self'" in r.headers["Content-Security-Policy"]
        page = r.read()
    assert page == page_html() and b'"stream.mjpg"' in page and b"status.json" in page
    with urllib.request.urlopen(server.url + "status.json", timeout=5) as r:
        assert r.headers["Content-Type"] == "application/json" and r.headers["Cache-Control"] == "no-store"
        s = strict_json(r.read())
    assert s["schema"] == 1 and s["video"]["available"]
    assert {"streams", "frames_sent", "frames_skipped"} <= set(s["video"])
    with urllib.request.urlopen(server.url + "frame.jpg", timeout=5) as r:
        assert cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR).shape == (120, 160, 3)
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(server.url + "nothing-here", timeout=5)
    assert err.value.code == 404


def test_status_polls_reuse_one_keep_alive_connection(served):
    _, server, _ = served
    conn = http.client.HTTPConnection(*server.address, timeout=5)
    for _ in range(5):
        conn.request("GET", "/status.json")
        resp = conn.getresponse()
        assert resp.status == 200 and strict_json(resp.read())["schema"] == 1
    conn.close()


def test_mjpeg_streams_multipart_jpeg_parts(served):
    _, server, _ = served
    conn = http.client.HTTPConnection(*server.address, timeout=5)
    conn.request("GET", "/stream.mjpg")
    resp = conn.getresponse()
    assert resp.status == 200
    assert resp.getheader("Content-Type") == f"multipart/x-mixed-replace; boundary={BOUNDARY}"
    parts = read_parts(resp, 2)
    images = []
    for headers, body in parts:
        assert headers["content-type"] == "image/jpeg" and len(body) == int(headers["content-length"])
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (120, 160, 3)
        images.append(img)
    assert not np.array_equal(images[0], images[1])      # two different frames, not one sent twice
    conn.close()


def test_a_stalled_client_blocks_nothing(served):
    board, server, frames = served
    frames.size, frames.quality = (640, 480), 95         # ~0.4 MB a frame: socket buffers fill fast
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(server.address)
    stalled.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: x\r\n\r\n")   # ... and never reads
    # Its first ~0.4 MB part cannot fit the socket buffers: once the stream thread has fetched 20
    # newer frames meanwhile, that part has been pending on a full socket all along.
    wait_until(lambda: server.fanout.counters().streams > 0, "the stalled client's stream to start")
    first = frames.counter
    wait_until(lambda: frames.counter >= first + 20, "20 newer frames fetched for the stalled stream")
    status = strict_json(urllib.request.urlopen(server.url + "status.json", timeout=5).read())
    assert status["video"]["streams"] == 1 and status["video"]["frames_sent"] == 0

    # The board's writer is as fast as ever ...
    rig = arc_rig(2)
    pipeline = Pipeline(rig, PipelineConfig(compare=False))
    asm = ReceiverConfig(fps=30).assembler(range(2), t_start_ns=0)
    world = World(SimConfig(motion="exercise"), rig=rig)
    groups = []
    for k in range(10):
        for p in synthetic_packets(rig, k, k * PERIOD_NS, world):
            groups += asm.push(p, k * PERIOD_NS + 1000, "x")
    poses = [pipeline.process(g, lambda: 0) for g in groups]

    def write() -> None:
        for _ in range(100):
            for p in poses:
                board.on_pose(p)

    # Not blocked by the stuck client: it finishes (a thread, so a hang fails instead of hanging).
    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    writer.join(60)
    assert not writer.is_alive(), "the board's writer is stuck behind the stalled client"

    # ... and another client still gets fresh frames (its socket's timeout bounds the wait), and
    # the numbers (once the shared status snapshot taken above has aged out).
    conn = http.client.HTTPConnection(*server.address, timeout=30)
    conn.request("GET", "/stream.mjpg")
    resp = conn.getresponse()
    (h1, b1), (h2, b2) = read_parts(resp, 2)
    assert b1 != b2
    conn.close()
    wait_until(lambda: strict_json(urllib.request.urlopen(server.url + "status.json", timeout=5).read())["poses"]
               == 1000, "the status to count all 1000 poses", interval_s=_STATUS_MAX_AGE_S / 2)
    closer = threading.Thread(target=server.close, daemon=True)   # does not wait for the stuck client
    closer.start()
    closer.join(60)
    assert not closer.is_alive(), "closing the console waited for the stalled client"
    stalled.close()


class ClockFrames:
    """A renderer at `fps` of its own: the frame of now, ~50 kB of noise with a band whose grey
    level is the frame counter (mod 250)."""

    def __init__(self, fps: float = 50.0):
        self.fps = fps
        self._last: tuple[int, bytes] | None = None
        self._noise = np.random.default_rng(1).integers(0, 255, (120, 160), dtype=np.uint8)

    def __call__(self):
        counter = int(time.monotonic() * self.fps)
        if self._last is None or self._last[0] != counter:
            img = self._noise.copy()
            img[:40] = counter % 250
            self._last = (counter, cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes())
        return self._last


def test_a_slow_client_gets_the_latest_frame_not_a_backlog():
    board = StatusBoard().attach(frames=ClockFrames(50.0))
    with ConsoleServer(board, ConsoleConfig(port=0, max_fps=60)).start() as server:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)   # a client slow to take bytes
        sock.connect(server.address)
        sock.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: x\r\n\r\n")
        resp = http.client.HTTPResponse(sock)
        resp.begin()
        assert resp.readline() == f"--{BOUNDARY}\r\n".encode()
        levels, ages = [], []
        for _ in range(10):
            _, body = read_part(resp)
            band = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_GRAYSCALE)[5:35]
            levels.append(int(round(float(np.median(band)))))
            ages.append((int(time.monotonic() * 50) - levels[-1]) % 250)   # frames behind the newest
            time.sleep(0.2)                              # 10 frames go by meanwhile
        sock.close()
        status = strict_json(urllib.request.urlopen(server.url + "status.json", timeout=5).read())
    # The first reads drain what the (small) socket buffers held; after that the frames read stay
    # a few behind the newest, what the client's own buffer holds (~20 here; a backlog would leave
    # the 10th read ~90 frames behind, deep server buffers ~50).
    assert max(ages[-3:]) <= 30 and (levels[-1] - levels[0]) % 250 >= 40, (levels, ages)
    assert status["video"]["frames_skipped"] >= 30


def test_binding_beyond_loopback_prints_a_token_url_in_one_warning(caplog):
    board = StatusBoard()
    with caplog.at_level(logging.INFO, logger="host.space.console.server"):
        with ConsoleServer(board, ConsoleConfig(host="127.0.0.1", port=0)).start() as server:
            assert server.token is None and server.open_url == server.url
            url = server.url
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert [r.getMessage() for r in caplog.records] == [f"console: {url}"]
        caplog.clear()
        with ConsoleServer(board, ConsoleConfig(host="0.0.0.0", port=0)).start() as server:
            assert server.url.startswith("http://0.0.0.0:") and len(server.token) >= 32
            assert server.open_url == f"{server.url}?token={server.token}"
            url = server.open_url
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and caplog.records[0].levelno == logging.WARNING and "\n" not in lines[0]
    assert lines[0].startswith(f"console: {url} ") and "other machines" in lines[0]
    other = ConsoleServer(board, ConsoleConfig(host="0.0.0.0", port=0))
    assert other.token != server.token                   # made per server, not fixed


def _get(url: str, **headers: str) -> tuple[int, dict[str, str], bytes]:
    """Status, headers and body of a GET (an HTTP error status too); opens no stream."""
    req = urllib.request.Request(url, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, dict(r.headers), (r.read() if "mixed-replace" not in r.headers["Content-Type"] else b"")
    except urllib.error.HTTPError as err:
        return err.code, dict(err.headers), err.read()


def test_beyond_loopback_every_endpoint_needs_the_token():
    board = StatusBoard(["cam_a"]).attach(frames=NoiseFrames())
    with ConsoleServer(board, ConsoleConfig(host="0.0.0.0", port=0)).start() as server:
        token, port = server.token, server.address[1]
        base = f"http://127.0.0.1:{port}/"
        for path in ("", "status.json", "stream.mjpg", "frame.jpg", "index.html", "nothing-here"):
            status, headers, body = _get(base + path)
            assert status == 401 and headers["WWW-Authenticate"].startswith("Bearer"), (path, status)
            assert body.startswith(b"console: a token is needed") and body.count(b"\n") == 1
            assert token.encode() not in body
            status, _, body = _get(base + path + "?token=wrong-token-1234")
            assert status == 403 and body.startswith(b"console: wrong token") and token.encode() not in body

        # In the URL: let in, and the cookie set for the page's own requests (which carry no query).
        status, headers, page = _get(f"{base}?token={token}")
        assert status == 200 and page == page_html()
        cookie = headers["Set-Cookie"]
        assert cookie.startswith(f"blobcap_console_{port}={token};") and "HttpOnly" in cookie
        assert "SameSite=Strict" in cookie and "Path=/" in cookie and headers["Referrer-Policy"] == "no-referrer"
        jar = f"blobcap_console_{port}={token}"
        status, headers, body = _get(base + "status.json", Cookie=f"other=1; {jar}")
        assert status == 200 and strict_json(body)["schema"] == 1 and "Set-Cookie" not in headers
        # The stream, with the cookie as a browser's <img> sends it.
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        conn.request("GET", "/stream.mjpg?t=123", headers={"Cookie": jar})
        resp = conn.getresponse()
        assert resp.status == 200 and len(read_parts(resp, 2)) == 2
        conn.close()
        # A script's header; a stale cookie beside a fresh link; the wrong cookie alone.
        assert _get(base + "frame.jpg", Authorization=f"Bearer {token}")[0] == 200
        assert _get(f"{base}status.json?token={token}", Cookie=f"blobcap_console_{port}=stale-token-0000")[0] == 200
        assert _get(base + "status.json", Cookie=f"blobcap_console_{port}=stale-token-0000")[0] == 403
        assert _get(base + "status.json", Cookie=f"blobcap_console_{port + 1}={token}")[0] == 401   # another console's


def test_an_explicit_token_is_used_and_needed_on_loopback_too(monkeypatch):
    board = StatusBoard()
    with ConsoleServer(board, ConsoleConfig(port=0, token="fixed-token-1234")).start() as server:
        assert server.token == "fixed-token-1234" and server.open_url.endswith("/?token=fixed-token-1234")
        assert _get(server.url + "status.json")[0] == 401
        assert _get(server.url + "status.json?token=fixed-token-1234")[0] == 200
    assert "fixed-token" not in repr(ConsoleConfig(token="fixed-token-1234"))        # kept out of logs
    for bad in ("short", "has space in it", "semi;colon-1234", "ünïcode-token-1234", ""):
        with pytest.raises(ConfigError, match="console token must be") as err:
            ConsoleConfig(token=bad)
        assert bad not in str(err.value) or not bad
    with pytest.raises(ConfigError, match="console token"):     # about the token, not the address
        ConsoleConfig.parse("0.0.0.0:9000", token="bad")
    # The deployments' way in: console_session's parameter, else the environment.
    monkeypatch.setenv("BLOBCAP_CONSOLE_TOKEN", "from-the-environment")
    with console_session(board, address="127.0.0.1:0", table=False) as session:
        assert session.server.token == "from-the-environment" and session.url.endswith("?token=from-the-environment")
    with console_session(board, address="127.0.0.1:0", table=False, token="from-the-caller-1") as session:
        assert session.server.token == "from-the-caller-1"
    monkeypatch.delenv("BLOBCAP_CONSOLE_TOKEN")
    with console_session(board, address="127.0.0.1:0", table=False) as session:
        assert session.server.token is None and session.url == session.server.url


def test_check_token_is_pure_and_names_where_the_token_was():
    t = "right-token-1234"
    name = "blobcap_console_8080"
    assert check_token(None, query="token=whatever") is Access.OPEN
    assert check_token(t) is Access.MISSING
    assert check_token(t, query="t=1&token=" + t) is Access.QUERY
    assert check_token(t, cookie=f"{name}={t}", cookie_name=name) is Access.COOKIE
    assert check_token(t, authorization=f"Bearer {t}") is Access.HEADER
    assert check_token(t, authorization=f"Basic {t}") is Access.MISSING
    assert check_token(t, query="token=nope") is Access.WRONG
    assert check_token(t, query="token=%C3%BC") is Access.WRONG                     # non-ASCII: no TypeError
    assert check_token(t, cookie="garbage;;==\x00", cookie_name=name) is Access.MISSING
    assert check_token(t, query="token=nope", cookie=f"{name}={t}", cookie_name=name) is Access.COOKIE
    assert not Access.WRONG.allowed and not Access.MISSING.allowed and Access.OPEN.allowed


def test_console_address_parsing():
    c = ConsoleConfig.parse("0.0.0.0:9000")
    assert (c.host, c.port) == ("0.0.0.0", 9000)
    assert (ConsoleConfig.parse(":9001").host, ConsoleConfig.parse(":9001").port) == ("127.0.0.1", 9001)
    assert ConsoleConfig.parse("9002").port == 9002 and ConsoleConfig.parse("9002").host == "127.0.0.1"
    assert (ConsoleConfig.parse("[::1]:9003").host, ConsoleConfig.parse("[::1]:9003").port) == ("::1", 9003)
    assert ConsoleConfig.parse("localhost:8080").host == "localhost"
    for bad in ("nonsense", "host:port", "127.0.0.1:70000", ""):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            ConsoleConfig.parse(bad)


def _busy_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s


def test_session_off_busy_default_and_busy_explicit(caplog):
    board = StatusBoard()
    with console_session(board, serve=False, table=False) as session:
        assert session.server is None and session.url is None
    with _busy_port() as busy:
        port = busy.getsockname()[1]
        with caplog.at_level(logging.WARNING, logger="host.space.console"):
            with console_session(board, table=False, config=ConsoleConfig(port=port)) as session:
                assert session.server is None          # the default was taken: carry on without
        assert any("running without it" in r.getMessage() for r in caplog.records)
        with pytest.raises(DeviceError, match="--console"):
            with console_session(board, address=f"127.0.0.1:{port}", table=False):
                pass


def test_page_needs_nothing_from_the_network():
    page = page_html().decode()
    # The SVG namespace (createElementNS) is a name, never fetched; it is the only URL allowed.
    assert page.count('"http://www.w3.org/2000/svg"') == 1
    assert not re.search(r"(?i)\b(?:https?|wss?|ftp):", page.replace('"http://www.w3.org/2000/svg"', '""'))
    assert not re.search(r"""(?i)(?:src|href|action)\s*=\s*["']?//""", page)
    # CSS url(...) (not a script's URL.createObjectURL / revokeObjectURL of a fetched preview)
    assert not re.search(r"(?i)@import|(?<![.\w])url\(", page)
    # Two scripts: three.js, served by the host itself (a relative URL), and the page's own.
    assert page.count("<script") == 2 and re.findall(r"<script src=\"([^\"]*)\"", page) == ["three.min.js"]
    assert "<link" not in page
    assert "fetch(\"status.json\"" in page and '"stream.mjpg' in page and 'new EventSource("pose.events")' in page


# -- the CLI ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("serve", [True, False], ids=["console", "no-console"])
def test_run_command_serves_the_console_or_nothing(tmp_path, serve):
    rig = arc_rig(2)
    world = World(SimConfig(motion="exercise"), rig=rig)
    rig_path = tmp_path / "rig.toml"
    rig.dump(rig_path)
    udp, http_port = free_udp_port(), free_tcp_port()
    args = [sys.executable, "-m", "host.cli", "run", "--rig", str(rig_path), "--listen", f"udp://127.0.0.1:{udp}",
            "--console", f"127.0.0.1:{http_port}", "--frames", "45"] + ([] if serve else ["--no-console"])
    clock, got, refused, k = SystemClock(), None, 0, 0

    def frame_then_status() -> bool:
        """Send a frame, ask for the status until one counts poses; whether the run has ended."""
        nonlocal got, refused, k
        for p in synthetic_packets(rig, k, clock.now_ns(), world):
            tx.send(encode(p))
        k += 1
        if got is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/status.json", timeout=1) as r:
                    s = strict_json(r.read())
                    got = s if s["poses"] > 0 else None
            except (urllib.error.URLError, ConnectionError):
                refused += 1
        time.sleep(1 / 30)                              # the behaviour: a camera's frame rate
        return child.proc.poll() is not None

    with Child(args) as child, open_sender(f"udp://127.0.0.1:{udp}") as tx:
        child.wait_for("listening on")                  # bound: the frames from here on are received
        wait_until(frame_then_status, "the run to end after its 45 frames", interval_s=0)
        code = child.wait()
        err = child.err.text
    assert code == 0, err
    assert "Traceback" not in err
    if serve:
        assert got is not None and [c["name"] for c in got["cameras"]] == rig.names
        assert f"console: http://127.0.0.1:{http_port}/" in err
    else:
        assert got is None and refused > 0 and "console:" not in err


# -- the terminal table -------------------------------------------------------------------------------------


def test_format_table(fed):
    board, poses, _ = fed
    text = format_table(board.snapshot())
    lines = text.split("\n")
    assert all(len(line) <= 80 for line in lines), max(lines, key=len)
    assert lines[0].startswith(f"blobcap  {len(poses)} poses at 30.0/s") and "kicks 3" in lines[0]
    assert "edge 2.00" in lines[1] and "send 0.10" in lines[1] and "network 0.90" in lines[1]
    assert "(lsq, " in lines[1] and " old)" in lines[1]
    cam_lines = [line for line in lines if line.startswith(("0 ", "1 ", "2 "))]
    assert len(cam_lines) == 3
    assert "alive" in cam_lines[0] and "0.0%" in cam_lines[0] and "300T" in cam_lines[0]
    assert "DEAD" in cam_lines[2] and "3.3%" in cam_lines[2]
    for name in BLOB_NAMES:
        assert any(line.startswith(name) and "yes" in line for line in lines)
    assert "\x1b" not in text
    empty = format_table(StatusBoard(["a"]).snapshot())
    assert "0 poses" in empty and "no pose yet" in empty and "held" in empty


def test_format_table_shows_a_robot_section_and_big_reliabilities(fed):
    board, _, _ = fed
    s = board.snapshot()
    s["robot"] = {"link": "up", "sent": 10}
    s["cameras"][0]["blobs"][0]["reliability"] = 31234
    s["cameras"][0]["blobs"][1]["reliability"] = 3140
    text = format_table(s)
    assert "robot  link up  sent 10" in text and " 31kT" in text and "3.1kT" in text


def test_the_sinks_counts_reach_the_snapshot_and_the_table(fed):
    """Every stream and file out, with what it wrote, dropped and costs, in the console: the real
    BackgroundSink counts of a sink that stalls (dropping) and one that works."""
    import json
    import threading

    from host.sinks import LATEST, BackgroundSink

    board, poses, _ = fed
    release = threading.Event()

    class Writer:
        def __init__(self, stall):
            self.stall, self.n = stall, 0

        def write(self, pose):
            if self.stall:
                assert release.wait(60)
            self.n += 1

        def flush(self):
            pass

        def close(self):
            pass

        def stats(self):
            return {"destinations": {"127.0.0.1:39539": {"sent": self.n}}}

    vmc = BackgroundSink(Writer(True), "VMC", policy=LATEST, depth=1)
    csv = BackgroundSink(Writer(False), "CSV")
    for p in poses[:6]:
        vmc(p), csv(p)
    csv.close()
    board.attach(sinks=lambda: [vmc.stats(), csv.stats()])
    board._sinks.max_age_s = 0.0
    snap = board.snapshot()
    json.dumps(snap, allow_nan=False)
    by_name = {k["name"]: k for k in snap["sinks"]}
    assert by_name["CSV"]["written"] == 6 and by_name["CSV"]["dropped"] == 0 and by_name["CSV"]["cost_ms"] >= 0
    assert by_name["VMC"]["poses"] == 6 and by_name["VMC"]["dropped"] >= 4      # stalled: latest wins
    assert by_name["VMC"]["detail"] == {"destinations": {"127.0.0.1:39539": {"sent": 0}}}
    text = format_table(snap)
    line = next(x for x in text.split("\n") if x.startswith("out    "))
    assert f"VMC 0 -{by_name['VMC']['dropped']}" in line and "CSV 6" in line and "FAILED" not in line
    release.set()
    vmc.close()


def test_the_out_line_wraps_at_80_columns_with_what_went_wrong_first(fed):
    board, _, _ = fed
    names = ["VMC", "OSC", "LSL", "Rerun", "BVH", "CSV", "TRC", "C3D"]
    sinks = [{"name": n, "poses": 123456, "written": 123456 - 7 * (n == "TRC"), "dropped": 7 * (n == "TRC"),
              "errors": int(n == "C3D"), "waiting": 0, "cost_ms": 0.1, "detail": None} for n in names]
    snap = dict(board.snapshot(), sinks=sinks)
    rows = [x for x in format_table(snap).split("\n") if x.startswith("out    ") or x.startswith("       ") and "123" in x]
    assert len(rows) >= 2 and all(len(x) <= 80 for x in rows)
    assert rows[0].startswith("out    C3D 123456 FAILED  TRC 123449 -7")
    assert all(any(n + " " in x for x in rows) for n in names)


def test_terminal_status_redraws_in_place_and_prints_log_lines_above():
    board = StatusBoard(["a"])
    out = io.StringIO()
    term = TerminalStatus(board, out, interval_s=10)
    term.refresh()
    n = out.getvalue().count("\n")
    term.refresh()
    second = out.getvalue()[len(out.getvalue()) // 2:]
    assert f"\x1b[{n}F\x1b[J" in out.getvalue() and second
    out.seek(0), out.truncate()
    term.write("camera 2 silent for 1.0 s: dead")           # a partial line waits for its newline
    assert out.getvalue() == ""
    term.write("\n")
    assert out.getvalue() == f"\x1b[{n}F\x1b[Jcamera 2 silent for 1.0 s: dead\n"
    term.close()                                             # the last table stays on screen
    assert out.getvalue().endswith("\x1b[K\n") and "blobcap" in out.getvalue()


def test_log_lines_go_through_the_table(monkeypatch):
    from hal.cli import log_to

    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        term = TerminalStatus(StatusBoard(), stream, interval_s=10)
        term.refresh()
        with log_to(term, stream):
            assert handler.stream is term
            logging.getLogger("host.test").warning("a warning above the table")
        assert handler.stream is stream
    finally:
        root.removeHandler(handler)
    text = stream.getvalue()
    assert "\x1b[J" + "a warning above the table\n" in text


def test_live_run_feeds_the_console_end_to_end():
    """A short real-time run (synthetic packets over mem:// through host.loop.run) to the HTTP side."""
    board = StatusBoard()
    # seconds: the run's length in frames sent (x 30), a bound the waits below never reach; the
    # block's end stops it.
    with AvatarFrames() as frames, LiveRun([board.on_pose, frames.on_pose], seconds=120, name="console-e2e") as live:
        board.attach(stats=live.receiver.stats, frames=frames.latest_jpeg, camera_names=live.rig.names)
        with ConsoleServer(board, ConsoleConfig(port=0)).start() as server:
            seen = []

            def three_snapshots() -> bool:
                s = strict_json(urllib.request.urlopen(server.url + "status.json", timeout=5).read())
                if s["video"]["available"] and (not seen or s["poses"] > seen[-1]["poses"]):
                    seen.append(s)
                return len(seen) >= 3

            # Polled every 0.25 s: each poll is an HTTP request, and new poses come between them.
            wait_until(three_snapshots, "3 status snapshots with a frame and new poses", interval_s=0.25)
    assert not live.errors
    last = seen[-1]
    # Every camera is alive and its packet rate reported; how high it is depends on the machine
    # (the sender is paced at 30 Hz), so only that packets arrive.
    assert all(c["alive"] and c["packets_per_s"] > 0 for c in last["cameras"]), last["cameras"]
    assert all(b["fused"] and b["n_rays"] == 3 for b in last["blobs"])
    assert last["latency_ms"]["total_p50"] is not None and last["latency_ms"]["total_p50"] > 0   # speed: bench demo
    assert last["video"]["available"] and last["video"]["frame"] > seen[0]["video"]["frame"]
    assert seen[0]["blobs"][1]["position_m"] != last["blobs"][1]["position_m"]   # the performer moves

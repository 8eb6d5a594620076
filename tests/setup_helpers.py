# SPDX-License-Identifier: MIT
"""A live edge set up from the console, for the set-up tests: a real `blobcap-edge run` process on
a simulated camera sending UDP to a host receiver on loopback, the receiver's `SetupHub`, and the
console server over it. The edge starts with a colour model whose shirt was learned from the
empty room's wall, so its torso is lost until the console teaches it the shirt."""

from __future__ import annotations

import contextlib
import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from edge_scenes import background, training_samples
from helpers import Child, wait_until

from edge.background import save_background
from edge.colour import learn, save_colours
from hal.camera.simulated import SimCamera
from hal.clock import SystemClock
from hal.wire import BLOB_NAMES
from host.demo.edges import edge_command
from host.receiver import Receiver
from host.setup import SetupHub
from host.space.console import ConsoleConfig, ConsoleServer, StatusBoard

TORSO = BLOB_NAMES.index("torso")
EDGE_URL = "sim://?camera=0&motion=exercise"


def bad_shirt_colours():
    samples = dict(training_samples(0))
    samples["shirt"] = [background(0).mean_u8()[20:60, 20:60].reshape(-1, 3)]
    return learn(samples)


@dataclass
class LiveEdge:
    child: Child
    receiver: Receiver
    hub: SetupHub
    server: ConsoleServer
    files: tuple[Path, Path]

    @property
    def url(self) -> str:
        return self.server.url

    def get(self, path: str) -> tuple[int, bytes, Any]:
        try:
            with urllib.request.urlopen(self.url + path, timeout=10) as r:
                return r.status, r.read(), r.headers
        except urllib.error.HTTPError as e:
            return e.code, e.read(), e.headers

    def post(self, body: dict, headers: dict | None = None) -> tuple[int, bytes]:
        h = {"Content-Type": "application/json", "X-Blobcap-Console": "1"} if headers is None else headers
        req = urllib.request.Request(self.url + "setup/request", data=json.dumps(body).encode(), headers=h,
                                     method="POST")
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def newest_packet(self):
        """The newest blob packet that arrived (groups drained)."""
        def got():
            groups = self.receiver.drain()
            return groups[-1].packets.get(0) if groups else None
        return wait_until(got, "a blob packet from the edge")

    def torso_error_px(self, packets: int = 20) -> tuple[float, float]:
        """(median torso error px against the simulator's truth, share of those packets with the
        torso tracked) over the next `packets` packets."""
        cam = SimCamera.from_url(EDGE_URL + "&rate=max&t0_ns=0")
        errors, tracked = [], 0
        try:
            for _ in range(packets):
                p = self.newest_packet()
                t = cam.render(p.seq).meta["truth"].centroid_px[TORSO]
                b = p.blobs[TORSO]
                tracked += b.status != 0
                errors.append(float(np.hypot(b.x_px - t[0], b.y_px - t[1])))
        finally:
            cam.close()
        return float(np.median(errors)), tracked / packets

    def torso_box(self, seq: int | None = None, size_px: int = 20) -> tuple[int, int]:
        """The top-left corner (calibrated px) of a size_px square that holds only shirt in frame
        `seq` (None: the newest packet's), nearest the torso's centroid: where an operator drags."""
        seq = self.newest_packet().seq if seq is None else seq
        cam = SimCamera.from_url(EDGE_URL + "&rate=max&t0_ns=0")
        try:
            truth = cam.render(seq).meta["truth"]
        finally:
            cam.close()
        inside = cv2.erode(truth.mask("torso").astype(np.uint8), np.ones((size_px + 1, size_px + 1), np.uint8))
        ys, xs = np.nonzero(inside)
        assert len(xs), f"frame {seq}: no {size_px}-px square of shirt in view"
        cx, cy = truth.centroid_px[TORSO]
        k = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
        return int(xs[k]) - size_px // 2, int(ys[k]) - size_px // 2


@contextlib.contextmanager
def live_edge(tmp_path: Path) -> Iterator[LiveEdge]:
    bg, col = tmp_path / "bg.npz", tmp_path / "colours.toml"
    save_background(background(0), bg)
    save_colours(bad_shirt_colours(), col)
    clock = SystemClock()
    with Receiver.open("udp://127.0.0.1:0", (0,), clock=clock) as receiver:
        hub = SetupHub(receiver.send_to_camera, receiver.sync_epoch, ["cam0"], clock)
        receiver.setup = hub
        receiver.start()
        port = receiver.address[1]
        board = StatusBoard(["cam0"]).attach(stats=receiver.stats, setup=hub)
        with ConsoleServer(board, ConsoleConfig.parse("127.0.0.1:0")).start() as server, \
                Child(edge_command() + ["run", "--camera", EDGE_URL, "--camera-id", "0", "--host",
                                        f"udp://127.0.0.1:{port}", "--background", str(bg), "--colours", str(col),
                                        "--stats-interval", "1"]) as child:
            wait_until(lambda: hub.cameras()[0]["reachable"] or child.proc.poll() is not None,
                       "the edge to sync with the host", timeout_s=120)
            assert child.proc.poll() is None, child.err.text
            yield LiveEdge(child, receiver, hub, server, (bg, col))

# SPDX-License-Identifier: MIT
"""A running edge set up through the console's HTTP endpoints, end to end: a real `blobcap-edge run`
process (simulated camera, real UDP on loopback), the host's receiver and `SetupHub`, the console
server. Its preview comes only while asked; a shirt class learned from a region drawn on it makes
the tracker find the torso it had lost, without restarting the edge; the models are saved on the
edge; a request from another site's page is refused."""

from __future__ import annotations

import json

import cv2
import numpy as np
from helpers import wait_until
from setup_helpers import TORSO, live_edge

from edge.colour import load_colours


def _reply(edge, rid, timeout_s=120.0):
    def final():
        status, body, _ = edge.get(f"setup/reply.json?id={rid}")
        got = json.loads(body) if status == 200 else None
        return got if got and got["state"] in ("done", "failed") else None
    return wait_until(final, f"set-up request {rid}'s final reply", timeout_s=timeout_s)


def test_a_running_edge_is_previewed_and_taught_a_class_from_the_console_without_a_restart(tmp_path):
    with live_edge(tmp_path) as edge:
        status, body, _ = edge.get("setup/cameras.json")
        assert status == 200 and json.loads(body)["cameras"][0]["reachable"] is True
        # The preview: 204 until the edge's first one has come, then a JPEG of the frame
        got = wait_until(lambda: (lambda r: r if r[0] == 200 else None)(
            edge.get("setup/preview.jpg?camera=0&mode=frame&width=320")), "the edge's first preview")
        image = cv2.imdecode(np.frombuffer(got[1], np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (240, 320, 3) and got[2]["X-Preview-Size"] == "320x240"
        assert edge.hub.stats()["previews"] >= 1

        before, tracked_before = edge.torso_error_px()
        # Measured: the wall-trained shirt never finds the torso (0 % tracked or tens of px off).
        assert tracked_before < 0.5 or before > 20

        # Another site's page cannot send one: no custom header, or a form's content type.
        # Drawn on the newest preview, as an operator does: the edge learns from that very frame.
        shown = edge.hub.preview(0, "frame")
        x, y = edge.torso_box(shown.seq)
        learn = {"camera": 0, "op": "learn", "args": {"class": "shirt", "blobs": ["torso"], "preview": shown.number,
                                                      "regions": [[x, y, 20, 20]]}}
        assert edge.post(learn, headers={"Content-Type": "application/json"})[0] == 403
        assert edge.post(learn, headers={"Content-Type": "text/plain", "X-Blobcap-Console": "1"})[0] == 403
        assert edge.post({"camera": 0, "op": "learn", "args": {"class": "shirt"}})[0] == 409   # no region
        status, body = edge.post(learn)
        assert status == 200, body
        reply = _reply(edge, json.loads(body)["id"])
        assert reply["state"] == "done", reply["lines"]
        assert any("threshold" in line for line in reply["lines"])

        # The reply comes as the edge queues the new model; the frame or two already on their
        # way were made with the old one. From the first packet that has the torso on:
        wait_until(lambda: edge.newest_packet().blobs[TORSO].status != 0, "the new model's first packet")
        after, tracked_after = edge.torso_error_px()
        # Measured: 1–2 px median, tracked in every packet from then on.
        assert tracked_after == 1.0 and after < 5.0
        assert edge.hub.cameras()[0]["status"]["unsaved"] == ["colours"]

        status, body = edge.post({"camera": 0, "op": "save", "args": {}})
        saved = _reply(edge, json.loads(body)["id"])
        assert saved["state"] == "done"
        bg, col = edge.files
        assert "shirt" in load_colours(col).names and col.with_name("colours.prev.toml").exists()
        assert edge.child.proc.poll() is None            # the same edge process all along


def test_the_console_names_what_it_cannot_set_up(tmp_path):
    with live_edge(tmp_path) as edge:
        status, body, _ = edge.get("setup/preview.jpg?camera=3&mode=frame")
        assert status == 409 and b"the rig has cameras 0..0" in body
        status, body, _ = edge.get("setup/preview.jpg?camera=0&mode=xray")
        assert status == 409 and b"mode 'xray'" in body
        status, body, _ = edge.get("setup/reply.json?id=12")
        assert status == 404
        status, body = edge.post({"camera": 0, "op": "reboot"})
        assert status == 409 and b"not one of" in body

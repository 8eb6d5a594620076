# SPDX-License-Identifier: MIT
"""Setting a running edge up from the console: the set-up messages' bytes (`hal.setupwire`), the
host's hub (`host.setup`), and the edge's side (`edge.setup`) on simulator frames: previews only
while asked, a colour class learned from a region at full resolution that makes the tracker find
a blob it lost, a refused model that leaves the edge's own in place, a background captured from
the running camera, and the models saved with the previous files kept."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from edge_scenes import background, camera, colours, perception, tracker_config
from helpers import wait_until

from edge.blobs import Perception, extract_blobs, resize_to
from edge.colour import learn, load_colours
from edge.background import load_background
from edge.setup import EdgeSetup, render_preview, to_frame_px
from hal import setupwire, wire
from hal.auth import RigKey
from hal.clock import FakeClock
from hal.errors import WireError
from host.setup import SetupError, SetupHub

TORSO, HEAD = wire.BLOB_NAMES.index("torso"), wire.BLOB_NAMES.index("head")


# -- the bytes ---------------------------------------------------------------------------------------

GOLDEN_LEARN = bytes.fromhex(
    "424c424301060000020000000403020107000000030061007b22636c617373223a22636170222c22626c6f6273223a5b2268656164"
    "225d2c22726567696f6e73223a5b5b31302c32302c33302c34305d5d2c22706f696e7473223a5b5d2c22616464223a66616c73652c"
    "2270726576696577223a6e756c6c7d")


def test_golden_bytes_of_a_learn_request_and_its_round_trip():
    r = setupwire.SetupRequest(2, 0x01020304, 7, "learn", {"class": "cap", "blobs": ["head"],
                                                           "regions": [[10, 20, 30, 40]]})
    data = setupwire.encode(r)
    assert data[:-4] == GOLDEN_LEARN
    assert len(data) == 24 + 97 + 4
    back = wire.decode_message(data)
    assert back == setupwire.SetupRequest(2, 0x01020304, 7, "learn", {"class": "cap", "blobs": ["head"],
                                                                      "regions": [[10, 20, 30, 40]], "points": [],
                                                                      "add": False, "preview": None})


def test_a_reply_and_a_preview_round_trip_and_a_long_reply_is_cut_to_fit():
    rep = setupwire.SetupReply(1, 9, 7, "learn", "done", "x" * 3000, {"classes": []})
    data = setupwire.encode(rep)
    assert len(data) <= wire.MAX_DATAGRAM - wire.MAX_AUTH_TAG
    back = wire.decode_message(data)
    assert back.state == "done" and back.status == {"classes": []} and back.text.endswith("…")
    jpeg = bytes(range(256)) * 12
    parts = setupwire.slices(jpeg, 1, 9, 4, "mask", (160, 120), 123)
    assert len(parts) == 3 and all(len(setupwire.encode(p)) <= wire.MAX_DATAGRAM - wire.MAX_AUTH_TAG for p in parts)
    decoded = [wire.decode_message(setupwire.encode(p)) for p in parts]
    assert b"".join(d.data for d in decoded) == jpeg and {d.count for d in decoded} == {3}


def test_signed_set_up_messages_verify_and_a_forged_one_does_not():
    key = RigKey(bytes(range(32)))
    data = wire.sign(setupwire.encode(setupwire.SetupRequest(0, 1, 2, "save")), key)
    wire.verify(data, key)
    assert wire.decode_message(data).op == "save"
    forged = bytearray(data)
    forged[20] = 1          # save -> preview
    with pytest.raises(wire.AuthError):
        wire.verify(bytes(forged), key)


@pytest.mark.parametrize("op, args, words", [
    ("preview", {"mode": "xray"}, "mode 'xray'"),
    ("preview", {"fps": 100}, "fps must be"),
    ("background", {"frames": 1}, "frames must be"),
    ("learn", {"class": "a b", "regions": [[0, 0, 2, 2]]}, "class must be a name"),
    ("learn", {"class": "cap"}, "at least one region or point"),
    ("learn", {"class": "cap", "blobs": ["tail"], "points": [[1, 2]]}, "blobs must be"),
    ("learn", {"class": "cap", "regions": [[0, 0, 0, 5]]}, "a region is empty"),
    ("save", {"now": True}, "unknown argument 'now'"),
    ("reboot", {}, "not one of"),
])
def test_bad_arguments_are_refused_at_the_sender_naming_the_argument(op, args, words):
    with pytest.raises(WireError, match=words):
        setupwire.encode(setupwire.SetupRequest(0, 1, 2, op, args))


def test_damaged_set_up_datagrams_are_refused_naming_what_is_wrong():
    data = setupwire.encode(setupwire.SetupRequest(0, 1, 2, "background", {"frames": 10}))
    with pytest.raises(WireError, match="truncated"):
        wire.decode_message(data[:-1])
    bad = bytearray(data)
    bad[30] ^= 1
    with pytest.raises(WireError, match="checksum"):
        wire.decode_message(bytes(bad))
    body = data[:24] + b'{"frames":"ten"}'
    body = body[:22] + len(b'{"frames":"ten"}').to_bytes(2, "little") + body[24:]
    import zlib
    with pytest.raises(WireError, match="frames must be an integer"):
        wire.decode_message(body + zlib.crc32(body).to_bytes(4, "little"))


# -- the host's hub ------------------------------------------------------------------------------------

class _Sent:
    def __init__(self):
        self.data: list[tuple[int, bytes]] = []

    def __call__(self, camera_id, data):
        self.data.append((camera_id, data))
        return True


def test_the_hub_joins_slices_in_any_order_and_counts_a_preview_that_lost_one():
    clock = FakeClock(0)
    hub = SetupHub(_Sent(), lambda cam: 5, ["cam0", "cam1"], clock, first_id=100)
    a = setupwire.slices(b"A" * 2500, 1, 5, 0, "frame", (64, 48), 10)
    b = setupwire.slices(b"B" * 1500, 1, 5, 1, "frame", (64, 48), 20)
    for s in (a[2], a[0]):              # a[1] lost
        hub.on_message(s, 1)
    for s in reversed(b):
        hub.on_message(s, 2)
    assert hub.preview(1, "frame").jpeg == b"B" * 1500
    assert hub.stats()["incomplete"] == 1 and hub.stats()["previews"] == 1
    assert hub.preview(1, "mask") is None             # another mode's preview is not shown as this one


def test_the_hub_renews_a_preview_only_while_polled_and_names_an_unreachable_edge():
    clock, sent = FakeClock(0), _Sent()
    hub = SetupHub(sent, lambda cam: None if cam == 1 else 7, ["a", "b"], clock, first_id=5, renew_s=1.0)
    for _ in range(5):
        hub.preview(0, "frame")
    assert len(sent.data) == 1                         # one ask for many polls within renew_s
    clock.advance(1_000_000_000)
    hub.preview(0, "frame")
    hub.preview(0, "classes")                          # another mode asks at once
    ops = [wire.decode_message(d) for _, d in sent.data]
    assert [o.args["mode"] for o in ops] == ["frame", "frame", "classes"]
    assert [o.request_id for o in ops] == [5, 6, 7] and {o.epoch for o in ops} == {7}
    with pytest.raises(SetupError, match="camera 1 .b.: its edge has not synced"):
        hub.request(1, "save")
    with pytest.raises(SetupError, match="cameras 0..1"):
        hub.request(4, "save")
    rid = hub.request(0, "save")
    hub.on_message(setupwire.SetupReply(0, 7, rid, "save", "done", "written x", {"unsaved": []}), 9)
    hub.on_message(setupwire.SetupReply(0, 7, 999, "save", "done", "stray"), 9)
    assert hub.reply(rid)["state"] == "done" and hub.reply(rid)["lines"] == ["written x"]
    assert hub.stats()["stray_replies"] == 1 and hub.cameras()[0]["status"] == {"unsaved": []}


# -- the edge's side ---------------------------------------------------------------------------------

CAM = 0


def _bad_shirt_model():
    """The simulator's classes with the shirt learned from a patch of the empty room's wall:
    the torso cannot be found with it."""
    samples = {k: v for k, v in _samples().items()}
    wall = background(CAM).mean_u8()[20:60, 20:60].reshape(-1, 3)
    samples["shirt"] = [wall]
    return learn(samples)


def _samples():
    from edge_scenes import training_samples
    return training_samples(CAM)


class _Edge:
    """An EdgeSetup on a FakeClock with its sent datagrams decoded, fed simulator frames the way
    the agent feeds it (extract, then offer), swapping in the perceptions it makes."""

    def __init__(self, colour_model, tmp_path=None):
        self.clock = FakeClock(0)
        self.sent: list = []
        self.lock = threading.Lock()
        self.colours = colour_model
        cfg = tracker_config(CAM)
        self.perception = Perception.prepare(background(CAM), colour_model, cfg, (320, 240), (640, 480))
        prepare = lambda bg, col: Perception.prepare(bg, col, cfg, (320, 240), (640, 480))  # noqa: E731
        paths = (tmp_path / "bg.npz", tmp_path / "colours.toml") if tmp_path is not None else (None, None)
        self.setup = EdgeSetup(self._send, CAM, 77, background(CAM), colour_model, self.perception, (640, 480),
                               prepare, self.clock, paths=paths).start()
        self.cam = camera(CAM, "exercise")
        self.state = None
        self.seq = 0
        self.rid = 1

    def _send(self, data):
        with self.lock:
            self.sent.append(wire.decode_message(data))
        return True

    def ask(self, op, **args):
        self.rid += 1
        self.setup.handle(setupwire.SetupRequest(CAM, 77, self.rid, op, setupwire.check_args(op, args)))
        return self.rid

    def frame(self):
        f = self.cam.render(self.seq)
        self.seq += 1
        fresh = self.setup.take_perception()
        if fresh is not None:
            self.perception = fresh
        blobs, self.state = extract_blobs(resize_to(f.image, self.perception.processing_size), self.perception,
                                          self.state)
        self.setup.offer(f.image, f.t_capture_ns, tuple(blobs), self.clock.now_ns())
        self.clock.advance(33_333_333)
        return f, blobs

    def replies(self, rid):
        with self.lock:
            return [m for m in self.sent if isinstance(m, setupwire.SetupReply) and m.request_id == rid]

    def final(self, rid):
        """Feed frames until request `rid` has a final reply; that reply."""
        def done():
            got = [m for m in self.replies(rid) if m.state != "working"]
            if not got:
                self.frame()
            return got[-1] if got else None
        return wait_until(done, f"set-up request {rid}'s reply")

    def previews(self):
        with self.lock:
            return [m for m in self.sent if isinstance(m, setupwire.PreviewSlice)]

    def close(self):
        self.setup.close()
        self.cam.close()


def test_previews_come_while_asked_at_their_rate_and_stop_after_the_hold():
    edge = _Edge(colours(CAM))
    try:
        edge.final(edge.ask("preview", mode="mask", width=160, fps=5, hold_s=2))
        for _ in range(60):             # 2 s of frames at 30 fps
            edge.frame()
        wait_until(lambda: len({p.number for p in edge.previews()}) >= 9, "nine previews")
        first = edge.previews()
        numbers = sorted({p.number for p in first})
        assert 9 <= len(numbers) <= 11                  # 5 a second for the 2 s held, not one per frame
        for _ in range(60):                               # the hold is over: nothing more is sent
            edge.frame()
        assert len(edge.previews()) == len(first)
        jpeg = b"".join(p.data for p in sorted(first, key=lambda p: p.index) if p.number == numbers[-1])
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (120, 160, 3)
        white = np.mean(image.min(axis=2) > 200)
        assert 0.02 < white < 0.4                         # the performer's foreground, not all or nothing
    finally:
        edge.close()


def test_a_class_learned_from_a_region_finds_the_torso_the_old_model_lost(tmp_path):
    edge = _Edge(_bad_shirt_model(), tmp_path)
    try:
        for _ in range(10):
            f, blobs = edge.frame()
        truth = f.meta["truth"].centroid_px[TORSO]
        before = np.hypot(blobs[TORSO].x_px - truth[0], blobs[TORSO].y_px - truth[1])
        assert blobs[TORSO].status == wire.Status.LOST or before > 20
        x, y = (int(v) for v in truth)
        reply = edge.final(edge.ask("learn", **{"class": "shirt", "blobs": ["torso"], "regions": [[x - 8, y - 8, 16, 16]]}))
        assert reply.state == "done", reply.text
        assert "shirt" in reply.text and "threshold" in reply.text and "(not saved)" in reply.text
        assert reply.status["unsaved"] == ["colours"]
        errors = []
        for _ in range(30):
            f, blobs = edge.frame()
            t = f.meta["truth"].centroid_px[TORSO]
            errors.append(np.hypot(blobs[TORSO].x_px - t[0], blobs[TORSO].y_px - t[1]))
        # Measured: median 1.1 px over the 30 frames after, where the wall-trained shirt was lost.
        assert np.median(errors[5:]) < 4.0
        saved = edge.final(edge.ask("save"))
        assert saved.state == "done" and "colours.toml" in saved.text and saved.status["unsaved"] == []
        assert load_colours(tmp_path / "colours.toml").names == edge.setup.colours.names
        assert not (tmp_path / "bg.npz").exists()          # the background was not changed: not written
    finally:
        edge.close()


def test_a_model_that_leaves_a_blob_unmade_is_refused_and_the_edge_keeps_its_own():
    edge = _Edge(colours(CAM))
    try:
        edge.frame()
        before = edge.setup.colours
        reply = edge.final(edge.ask("learn", **{"class": "skin", "blobs": ["torso"], "regions": [[300, 100, 10, 10]]}))
        assert reply.state == "failed" and "no class of the colour model makes the head" in reply.text
        assert "keeps its colour model" in reply.text
        assert edge.setup.colours is before and edge.setup.take_perception() is None
    finally:
        edge.close()


def test_a_background_captured_with_the_performer_in_view_warns_and_is_used(tmp_path):
    edge = _Edge(colours(CAM), tmp_path)
    try:
        rid = edge.ask("background", frames=12, every=10, occupied=True)
        reply = edge.final(rid)
        assert reply.state == "done", reply.text
        assert "background of 12 frames 640×480 in use" in reply.text
        assert edge.replies(rid)[0].state == "working"
        assert edge.setup.background.frames == 12 and edge.setup.background is not background(CAM)
        # 4 s of the exercise: the trunk and head never moved off some pixels, and it says so
        assert "never seen empty" in reply.text and "stood still" in reply.text
        edge.frame()
        assert edge.perception.forced is not None     # the loop runs on it from the next frame
        assert reply.status["unsaved"] == ["background"] and reply.status["background_frames"] == 12
        (tmp_path / "bg.npz").write_bytes(b"old")
        saved = edge.final(edge.ask("save"))
        assert saved.state == "done"
        assert (tmp_path / "bg.prev.npz").read_bytes() == b"old"
        assert load_background(tmp_path / "bg.npz").frames == 12
    finally:
        edge.close()


def test_a_plain_background_captured_while_the_performer_moves_says_the_scene_changed():
    edge = _Edge(colours(CAM))
    try:
        reply = edge.final(edge.ask("background", frames=8, every=5))
        assert reply.state == "done" and "the scene changed while it was captured" in reply.text
    finally:
        edge.close()


def test_a_replayed_or_older_request_and_another_process_s_request_do_nothing():
    edge = _Edge(colours(CAM))
    try:
        rid = edge.ask("save")
        edge.final(rid)
        edge.setup.handle(setupwire.SetupRequest(CAM, 77, rid, "save", {}))       # the same datagram again
        edge.setup.handle(setupwire.SetupRequest(CAM, 78, rid + 5, "save", {}))   # another epoch
        edge.setup.handle(setupwire.SetupRequest(CAM + 1, 77, rid + 6, "save", {}))
        for _ in range(3):
            edge.frame()
        assert len(edge.replies(rid)) == 1 and not edge.replies(rid + 5) and not edge.replies(rid + 6)
        assert edge.setup.refused == 1
    finally:
        edge.close()


def test_render_preview_paints_each_class_and_maps_calibrated_regions_to_frame_pixels():
    cam = camera(CAM, "exercise")
    try:
        f = cam.render(0)
    finally:
        cam.close()
    p = perception(CAM)
    view = render_preview(f.image, p, colours(CAM), (), "classes", 320)
    assert view.shape == (240, 320, 3)
    from edge.setup import PALETTE
    truth = f.meta["truth"].mask("torso")
    painted = np.all(view == PALETTE[colours(CAM).index("shirt") - 1], axis=2)
    small_truth = cv2.resize(truth.astype(np.uint8), (320, 240), interpolation=cv2.INTER_NEAREST) > 0
    assert painted[small_truth].mean() > 0.6 and painted[~small_truth].mean() < 0.01
    assert to_frame_px([100, 50, 20, 10], (640, 480), (1280, 960)) == [200, 100, 40, 20]

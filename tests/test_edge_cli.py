# SPDX-License-Identifier: MIT
"""blobcap-edge run, background capture, colours learn and bench, driven as an operator would.

The end-to-end cases run the agent as its own process on sim://, with a background captured from
the empty room and colours learned from a recorded sim take, both through the CLI, and receive
its real UDP datagrams on loopback.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from camera_helpers import write_png_folder
from helpers import REPO
from edge.cli import app
from edge.colour import load_colours
from hal import wire
from host.receiver import Receiver

runner = CliRunner()
CAMERA = "sim://?camera=0&motion=exercise"
EDGE = [sys.executable, "-c", "from edge.cli import main; main()"]


def blobcap_edge(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """The installed command, through its real entry point (hal.cli.run_app's error boundary)."""
    return subprocess.run([*EDGE, *args], capture_output=True, text=True, timeout=timeout)


def start_edge(*args: str) -> subprocess.Popen:
    return subprocess.Popen([*EDGE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> tuple[Path, Path]:
    """(background, colours) for sim camera 0, made with blobcap-edge as the demo makes them."""
    d = tmp_path_factory.mktemp("models")
    bg = blobcap_edge("background", "capture", "--camera", "sim://?camera=0&performer=off&rate=max",
                      "--frames", "5", "--out", str(d / "bg.npz"))
    assert bg.returncode == 0, bg.stderr
    assert "5/5 frames" in bg.stderr and "background of 5 frames 640×480 from sim://" in bg.stderr
    rec = blobcap_edge("record", "--camera", f"{CAMERA}&rate=max", "--frames", "8", "--out", str(d / "take"))
    assert rec.returncode == 0, rec.stderr
    col = blobcap_edge("colours", "learn", "--take", str(d / "take"), "--out", str(d / "colours.toml"))
    assert col.returncode == 0, col.stderr
    assert f"written to {d / 'colours.toml'}" in col.stderr
    return d / "bg.npz", d / "colours.toml"


class _Tap:
    """Every datagram a host receiver gets, raw, with its arrival time."""

    def __init__(self) -> None:
        self.items: queue.Queue = queue.Queue()

    def datagram(self, data: bytes, t_received_ns: int, source: str) -> None:
        self.items.put((data, t_received_ns))

    def tick(self, now_ns: int) -> None:
        pass


@pytest.fixture
def receiver():
    """A host receiver (it answers the agent's clock sync) whose raw datagrams the test reads."""
    tap = _Tap()
    with Receiver.open("udp://127.0.0.1:0", range(8)) as rx:
        rx.tap = tap
        rx.start()
        yield rx


def receive(rx, n: int, proc: subprocess.Popen, timeout_s: float = 60) -> list[tuple[wire.BlobPacket, int]]:
    """n decoded blob packets with their arrival times, failing early if the agent died."""
    got = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        try:
            data, t_ns = rx.tap.items.get(timeout=0.2)
        except queue.Empty:
            if proc.poll() is not None and rx.tap.items.empty():
                break
            continue
        message = wire.decode_message(data)
        if isinstance(message, wire.BlobPacket):
            got.append((message, t_ns))
    if len(got) < n:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"received {len(got)} of {n} packets; agent stderr:\n{err}")
    return got


def check_packets(got: list[tuple[wire.BlobPacket, int]], camera_id: int) -> None:
    packets = [p for p, _ in got]
    counters, seqs = [p.counter for p in packets], [p.seq for p in packets]
    # The edge start's epoch above, the packets from 0 below (hal.wire).
    assert all(b > a for a, b in zip(counters, counters[1:])) and counters[0] & 0xFFFFFFFF == 0
    assert len({c >> 32 for c in counters}) == 1 and counters[0] >> 32 > 0
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    for p, t_received_ns in got:
        assert p.camera_id == camera_id and (p.width, p.height) == (640, 480)
        # One machine, one CLOCK_MONOTONIC: the stages are in order and the packet is fresh.
        assert 0 < p.t_capture_ns <= p.t_processed_ns <= p.t_sent_ns <= t_received_ns
        assert t_received_ns - p.t_capture_ns < 1e9
        assert [b.id for b in p.blobs] == list(range(6))
    found = [b for p in packets for b in p.blobs if b.reliability > 0]
    assert len(found) >= 3 * len(packets), "the agent found almost no blobs in the simulated studio"


def test_the_agent_process_sends_blob_packets_over_udp(models, receiver, tmp_path):
    from hal import auth

    bg, colours = models
    port = receiver.address[1]
    key = auth.make(tmp_path / "rig.key")
    # The sim deploy example, with the host, models and key of this test given as options (options win).
    proc = start_edge("run", "--config", str(REPO / "deploy/edge/edge-sim0.toml"), "--camera-id", "3",
                      "--host", f"udp://127.0.0.1:{port}", "--background", str(bg), "--colours", str(colours),
                      "--frames", "15", "--key", str(tmp_path / "rig.key"))
    got = receive(receiver, 15, proc)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    check_packets(got, camera_id=3)
    assert all(p.key_id == key.key_id and len(p.auth_tag) == auth.TAG_SIZE for p, _ in got)   # signed
    assert out == ""
    assert "camera 3 sim://?camera=0&motion=exercise: done: 15 frames in " in err
    assert "Traceback" not in err


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 0), (signal.SIGINT, 130)])
def test_sigterm_and_sigint_stop_cleanly_with_a_summary(models, receiver, signum, code):
    bg, colours = models
    proc = start_edge("run", "--camera", CAMERA, "--camera-id", "1", "--host", f"udp://127.0.0.1:{receiver.address[1]}",
                      "--background", str(bg), "--colours", str(colours), "--stats-interval", "0.2")
    got = receive(receiver, 10, proc)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    check_packets(got, camera_id=1)
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert any(" fps; median ms: wait " in line for line in lines), err  # the periodic stats line
    assert f"camera 1 {CAMERA}: stopped: " in lines[-1] and " fps); median ms: wait " in lines[-1], err


@pytest.fixture(scope="module")
def bad_models(models, tmp_path_factory) -> dict[str, Path]:
    bg, colours = models
    d = tmp_path_factory.mktemp("bad")
    (d / "garbage.npz").write_bytes(b"PK\x03\x04 not really a zip")
    (d / "garbage.toml").write_text("kind = [[[\n")
    write_png_folder(d / "small", n=3, size=(64, 48))
    small = blobcap_edge("background", "capture", "--camera", f"replay://{d / 'small'}?rate=max", "--frames", "3",
                         "--out", str(d / "small-bg.npz"))
    assert small.returncode == 0, small.stderr
    return {"good_bg": bg, "good_colours": colours, "missing": d / "missing.npz", "garbage_npz": d / "garbage.npz",
            "garbage_toml": d / "garbage.toml", "small_bg": d / "small-bg.npz"}


@pytest.mark.parametrize("background, colours, bad, words", [
    ("missing", "good_colours", "background", ["background file", "not found", "background capture"]),
    ("garbage_npz", "good_colours", "background", ["background file", "not a readable .npz"]),
    ("good_colours", "good_colours", "background", ["background file"]),  # wrong kind: a colour model
    ("small_bg", "good_colours", "background", [
        "captured at 64×48", "gives 640×480 frames",
        "capture it again: blobcap-edge background capture --camera 'sim://?camera=0&motion=exercise'"]),
    ("good_bg", "missing", "colours", ["colours file", "not found", "colours learn"]),
    ("good_bg", "garbage_toml", "colours", ["colours file", "not valid TOML"]),
    ("good_bg", "good_bg", "colours", ["colours file", "not a text file"]),  # wrong kind: a background
])
def test_bad_model_files_are_one_line_naming_the_file(bad_models, background, colours, bad, words):
    paths = {"background": bad_models[background], "colours": bad_models[colours]}
    result = blobcap_edge("run", "--camera", CAMERA, "--camera-id", "0", "--host", "udp://127.0.0.1:9",
                          "--background", str(paths["background"]), "--colours", str(paths["colours"]),
                          "--frames", "1")
    assert result.returncode == 1, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("blobcap-edge: error: ") and str(paths[bad]) in lines[0], lines[0]
    for word in words:
        assert word in lines[0]


def test_config_errors_are_one_line(tmp_path, models):
    bad = tmp_path / "edge.toml"
    bad.write_text('camera = "sim://?camera=0"\nstats_intervall_s = 1.0\n')
    result = blobcap_edge("run", "--config", str(bad))
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [
        f"blobcap-edge: error: edge config {bad}: unknown key 'stats_intervall_s' (did you mean 'stats_interval_s'?)"]
    result = blobcap_edge("run", "--camera", CAMERA)
    assert result.returncode == 1 and len(result.stderr.strip().splitlines()) == 1
    assert "missing --camera-id N (camera_id in the config file), --host URL" in result.stderr
    bg, colours = models
    result = blobcap_edge("run", "--camera", CAMERA, "--camera-id", "0", "--host", "udp://127.0.0.1:9",
                          "--background", str(bg), "--colours", str(colours), "--processing-size", "320by240")
    assert result.returncode == 1 and "processing_size = '320by240' is not WIDTHxHEIGHT" in result.stderr
    result = blobcap_edge("run", "--camera", "sim://?camera=0&colour=red", "--camera-id", "0", "--host",
                          "udp://127.0.0.1:9", "--background", str(bg), "--colours", str(colours))
    assert result.returncode == 1 and len(result.stderr.strip().splitlines()) == 1
    assert "unknown option 'colour'" in result.stderr


def test_background_capture_ctrl_c_writes_nothing(tmp_path):
    out = tmp_path / "bg.npz"
    proc = start_edge("background", "capture", "--camera", "sim://?camera=0&performer=off", "--frames", "300",
                      "--out", str(out))
    # The first progress line: frame 1 is captured, inside the block that turns Ctrl-C into "nothing
    # written". (It used to run to 300/300 when the suite was started with SIGINT ignored, which the
    # child inherited: conftest.py restores it, as a terminal gives it.)
    first = proc.stderr.readline()
    assert "capturing background" in first, first
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert f"stopped by Ctrl-C; nothing written to {out}" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def shaded_patches(seed: int, gain: float) -> np.ndarray:
    """A 60×120 BGR image: a skin-like patch left, a blue shirt patch right, both shaded left to right."""
    rng = np.random.default_rng(seed)
    shade = np.linspace(0.45, 1.0, 60, dtype=np.float64)[None, :, None] * gain
    image = np.zeros((60, 120, 3), np.float64)
    image[:, :60] = np.array([90.0, 130.0, 210.0]) * shade
    image[:, 60:] = np.array([180.0, 60.0, 30.0]) * shade
    image += rng.normal(0, 1.5, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def test_colours_learn_from_image_regions(tmp_path):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), shaded_patches(0, 1.0))
    cv2.imwrite(str(b), shaded_patches(1, 0.8))
    c = tmp_path / "c.png"
    cv2.imwrite(str(c), socks_patch())
    out = tmp_path / "colours.toml"
    result = runner.invoke(app, ["colours", "learn", "--image", str(a), "--image", str(b), "--image", str(c),
                                 "--region", "skin=0,0,60,60@0", "--region", "shirt=60,0,60,60@0",
                                 "--region", "shirt=60,0,60,60@1", "--region", "skin=10,10,40,40@1",
                                 "--region", "sock=0,0,40,40@2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    model = load_colours(out)
    assert model.names == ("skin", "shirt", "sock")
    # skin: 3600 px from a.png and 1600 from b.png; shirt: 3600 from each; sock 1600 from c.png.
    assert "skin 5200 px, shirt 7200 px, sock 1600 px" in result.stderr
    # Each class's figures, and no warning: three colours apart, each kept whole.
    rows = {line.split()[0]: line.split() for line in result.stderr.splitlines() if line.split()[:1] in
            (["skin"], ["shirt"], ["sock"])}
    assert rows["skin"][1] == "5200" and rows["skin"][6] == "100.0%"
    assert "warning" not in result.stderr


def socks_patch() -> np.ndarray:
    shade = np.linspace(0.45, 1.0, 40, dtype=np.float64)[None, :, None]
    image = np.array([60.0, 160.0, 70.0]) * shade * np.ones((40, 40, 3))
    image += np.random.default_rng(5).normal(0, 1.5, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def test_colours_learn_refuses_a_model_the_tracker_cannot_use_and_warns_of_two_colours_in_a_class(tmp_path):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), shaded_patches(0, 1.0))
    only_skin = blobcap_edge("colours", "learn", "--image", str(img), "--region", "skin=0,0,60,60",
                             "--out", str(tmp_path / "c.toml"))
    assert only_skin.returncode == 1 and not (tmp_path / "c.toml").exists()
    assert "no class of the colour model makes the feet, torso" in only_skin.stderr
    assert "--region sock=x,y,w,h --region shirt=x,y,w,h" in only_skin.stderr
    socks = tmp_path / "s.png"
    cv2.imwrite(str(socks), socks_patch())
    # "skin" trained on both patches: an orange and a blue, as a cap and hands might be.
    two = blobcap_edge("colours", "learn", "--image", str(img), "--image", str(socks), "--region", "skin=0,0,120,60@0",
                       "--region", "shirt=70,10,40,40@0", "--region", "sock=0,0,40,40@1",
                       "--out", str(tmp_path / "c.toml"))
    assert two.returncode == 0, two.stderr
    assert "warning: class skin holds two colours (50% of its pixels" in two.stderr


@pytest.mark.parametrize("args, code, words", [
    (["--region", "skin=1,2,3"], 2, ["CLASS=x,y,w,h"]),
    (["--region", "skin=1,2,3,4@1"], 2, ["@1 names no image", "@0 to @0"]),
    (["--region", "=1,2,3,4"], 2, ["CLASS=x,y,w,h"]),
    (["--region", "skin=100,50,30,30"], 1, ["outside image", "120×60"]),
    ([], 2, ["--image needs at least one --region"]),
])
def test_colours_learn_rejects_bad_regions(tmp_path, args, code, words):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), shaded_patches(0, 1.0))
    result = blobcap_edge("colours", "learn", "--image", str(img), *args, "--out", str(tmp_path / "c.toml"))
    assert result.returncode == code, result.stderr
    for word in words:
        assert word in result.stderr
    assert not (tmp_path / "c.toml").exists()


def test_colours_learn_needs_a_source_and_readable_images(tmp_path):
    result = blobcap_edge("colours", "learn", "--out", str(tmp_path / "c.toml"))
    assert result.returncode == 2 and "give --take DIR, or --image IMG" in result.stderr
    result = blobcap_edge("colours", "learn", "--image", str(tmp_path / "nope.png"), "--region", "skin=0,0,4,4",
                          "--out", str(tmp_path / "c.toml"))
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [f"blobcap-edge: error: image {tmp_path / 'nope.png'}: not found"]


def test_bench_json_prints_one_object():
    result = blobcap_edge("bench", "--json", "--frames", "3")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)  # the whole of stdout is one JSON document
    assert set(data) >= {"320x240", "640x480"}
    for size in ("320x240", "640x480"):
        assert data[size]["2dpm_fps"] > 0 and isinstance(data[size]["stages_ms"], dict)


@pytest.mark.parametrize("command, words", [
    (["run"], ["--config", "--camera", "--camera-id", "--host", "--background", "--colours", "--processing-size",
               "SIGTERM"]),
    (["background", "capture"], ["--frames", "empty scene", "performer=off"]),
    (["colours", "learn"], ["--take", "--region", "CLASS=x,y,w,h[@N]", "from 0"]),
    (["bench"], ["--json", "--frames"]),
    ([], ["run", "background", "colours", "bench", "record", "devices"]),
])
def test_help_is_meaningful(command, words):
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0, result.output
    for word in words:
        assert word in result.output, (word, result.output)


def test_background_capture_says_when_the_scene_was_not_empty_and_what_an_occupied_one_never_saw(tmp_path):
    busy = blobcap_edge("background", "capture", "--camera", "sim://?camera=1&motion=exercise&rate=max",
                        "--frames", "30", "--out", str(tmp_path / "plain.npz"))
    assert busy.returncode == 0, busy.stderr
    assert "warning: the scene changed while it was captured" in busy.stderr and "--occupied" in busy.stderr
    occ = blobcap_edge("background", "capture", "--camera", "sim://?camera=1&motion=exercise&rate=max",
                       "--occupied", "--frames", "12", "--every", "20", "--out", str(tmp_path / "occ.npz"))
    assert occ.returncode == 0, occ.stderr
    assert "of the image was never seen empty (within x" in occ.stderr
    from edge.background import load_background

    assert load_background(tmp_path / "occ.npz").unseen is not None
    wrong = blobcap_edge("background", "capture", "--camera", "sim://?camera=1&rate=max", "--colours", "c.toml",
                         "--out", str(tmp_path / "x.npz"))
    assert wrong.returncode == 2 and "--colours checks an --occupied background" in wrong.stderr


def test_colours_learn_from_clicks(tmp_path):
    img, socks = tmp_path / "a.png", tmp_path / "s.png"
    cv2.imwrite(str(img), shaded_patches(0, 1.0))
    cv2.imwrite(str(socks), socks_patch())
    out = tmp_path / "c.toml"
    result = blobcap_edge("colours", "learn", "--image", str(img), "--image", str(socks), "--point", "skin=30,30@0",
                          "--point", "shirt=90,30@0", "--point", "sock=20,20@1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "warning" not in result.stderr
    model = load_colours(out)
    assert model.names == ("skin", "shirt", "sock")
    bad = blobcap_edge("colours", "learn", "--image", str(img), "--point", "skin=30", "--out", str(out))
    assert bad.returncode == 2 and "is not CLASS=x,y" in bad.stderr

# SPDX-License-Identifier: MIT
"""The edge agent end to end on usb:// cameras: the simulated PS3 Eye and USB3 Vision camera behind
pyusb (`hal.usbfake`), through the real commands: `blobcap-edge background capture` of the empty
room through the device, then `blobcap-edge run` sending UDP to a host receiver. The blobs in the
packets are those 2DPM finds on the simulator's own frame of the same seq (as the device shows it:
the USB3 Vision camera's 1280×1024 sensor covers the scene's 640×480 scaled up), to a pixel."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from edge_scenes import colours
from helpers import Child, wait_until

from edge.background import load_background
from edge.blobs import Perception, TrackerConfig, extract_blobs, resize_to
from edge.colour import save_colours
from edge.config import processing_size_for
from hal.camera.simulated import SimCamera
from hal.clock import SystemClock
from hal.url import build
from host.demo.edges import edge_command
from host.receiver import Receiver, ReceiverConfig

DEVICES = {
    "ps3eye": ("usb://1415:2000?backend=sim&camera=0&mode=640x480&fps=30", 30.0, None),
    "u3v": ("usb://1209:0001?backend=sim&camera=0&pixel_format=bgr8", None, "sensor"),
}


def _reference(kind: str, seq: int, fps: float | None) -> np.ndarray:
    """The simulator's frame `seq` as the device shows it."""
    options = {"fps": fps} if fps else {}
    cam = SimCamera.from_url(build("sim", camera=0, motion="exercise", rate="max", t0_ns=0, **options))
    try:
        image = cam.render(seq).image
    finally:
        cam.close()
    if kind == "u3v":
        from hal.camera.u3v_sim import sensor_image
        image = sensor_image(image, (1280, 1024))
    return image


@pytest.mark.parametrize("kind", list(DEVICES))
def test_the_edge_agent_runs_on_a_usb_camera_and_finds_the_blobs_the_simulator_shows(kind, tmp_path):
    url, fps, _ = DEVICES[kind]
    bg, col = tmp_path / "bg.npz", tmp_path / "colours.toml"
    save_colours(colours(0), col)
    made = subprocess.run(edge_command() + ["background", "capture", "--camera", url + "&performer=off", "--frames",
                                            "4", "--out", str(bg)], capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stderr
    # Every group kept for the test (a live host keeps the newest two), however the test is scheduled.
    with Receiver.open("udp://127.0.0.1:0", (0,), ReceiverConfig(handoff_depth=64), clock=SystemClock()) as receiver:
        receiver.start()
        with Child(edge_command() + ["run", "--camera", url, "--camera-id", "0", "--host",
                                     f"udp://127.0.0.1:{receiver.address[1]}", "--background", str(bg),
                                     "--colours", str(col), "--frames", "12"]) as child:
            packets: list = []

            wait_until(lambda: child.proc.poll() is not None, f"the edge on {url} to send its 12 frames", timeout_s=240)
            assert child.wait(60) == 0, child.err.text
            wait_until(receiver.all_ended, "the edge's end of stream at the host", timeout_s=30)
            packets = [g.packets[0] for g in receiver.drain() if 0 in g.packets]
    assert len(packets) >= 10, len(packets)          # 12 sent; the first may come after its group's deadline
    model = load_background(bg)
    size = model.size
    proc, _ = processing_size_for(size)
    perception = Perception.prepare(model, colours(0), TrackerConfig(), proc, size)
    state, worst, compared = None, 0.0, 0
    for p in packets:
        assert (p.width, p.height) == size
        ref, state = extract_blobs(resize_to(_reference(kind, p.seq, fps), proc), perception, state)
        for a, b in zip(p.blobs, ref):
            if a.reliability > 0 and b.reliability > 0:
                worst = max(worst, float(np.hypot(a.x_px - b.x_px, a.y_px - b.y_px)))
                compared += 1
    assert compared >= 5 * len(packets), compared       # most of the six blobs in every packet
    assert worst < 1.5, worst


def test_the_usb_bench_prints_both_drivers_costs():
    from typer.testing import CliRunner

    from edge.cli import app

    result = CliRunner().invoke(app, ["bench", "--usb", "--frames", "3", "--json"])
    assert result.exit_code == 0, result.output
    import json
    got = json.loads(result.stdout)
    assert got["ps3eye_320x240"]["core_ms"] > 0 and got["u3v_1280x1024_mono8"]["driver_ms_median"] > 0
    assert got["u3v_1280x1024_mono8"]["incomplete"] == 0

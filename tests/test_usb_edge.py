# SPDX-License-Identifier: MIT
"""The edge agent end to end on usb:// cameras: the simulated PS3 Eye, USB3 Vision and bulk UVC cameras behind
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
from hal.url import build
from host.demo.edges import edge_command

DEVICES = {
    "ps3eye": ("usb://1415:2000?backend=sim&camera=0&mode=640x480&fps=30", 30.0, None),
    "u3v": ("usb://1209:0001?backend=sim&camera=0&pixel_format=bgr8", None, "sensor"),
    "uvc": ("usb://1209:0002?backend=sim&camera=0&mode=640x480&fps=30", 30.0, None),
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
    # Every packet the edge sends, straight off the socket: no host grouping (whose deadlines a
    # busy machine may miss), so each packet is compared. Nobody answers the edge's clock sync:
    # it waits 3 s for it, says so, and sends on its own clock.
    from hal import wire
    from hal.link import open_receiver

    with open_receiver("udp://127.0.0.1:0") as link:
        with Child(edge_command() + ["run", "--camera", url, "--camera-id", "0", "--host",
                                     f"udp://127.0.0.1:{link.address[1]}", "--background", str(bg),
                                     "--colours", str(col), "--frames", "12"]) as child:
            messages: list = []

            def ended():
                got = link.recv(0.2)
                if got is not None:
                    messages.append(wire.decode_message(got[0]))
                return any(isinstance(m, wire.EndOfStream) for m in messages)

            wait_until(ended, f"the edge on {url} to send its 12 frames and end", timeout_s=240)
            assert child.wait(60) == 0, child.err.text
    packets = [m for m in messages if isinstance(m, wire.BlobPacket)]
    assert len(packets) == 12, len(packets)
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


def test_a_usb_camera_unplugged_mid_stream_is_reopened_by_the_agent(monkeypatch, tmp_path, caplog):
    """The PS3 Eye unplugged halfway through frame 3: the agent says so, waits its backoff, opens
    the camera again (a new device on the bus) and goes on: every frame asked for is sent."""
    import logging

    from edge import agent
    from edge.config import EdgeConfig
    from edge_scenes import background
    from hal.camera import open_camera
    from hal.camera.ps3eye_sim import SimPS3Eye
    from hal.clock import FakeClock
    from hal.link import open_receiver, open_sender

    made: list = []
    original = SimPS3Eye.from_url.__func__

    def from_url(cls, url):
        dev = original(cls, url)
        if not made:
            dev.unplug_at = 3
        made.append(dev)
        return dev

    monkeypatch.setattr(SimPS3Eye, "from_url", classmethod(from_url))
    url = DEVICES["ps3eye"][0]
    clock = FakeClock(10_000_000_000)
    cfg = EdgeConfig(camera=url, camera_id=0, host="mem://usb-unplug", background=tmp_path / "bg.npz",
                     colours=tmp_path / "c.toml", reopen_initial_s=0.5)
    perception = agent.prepare_perception(background(0), colours(0), cfg, (640, 480))
    caplog.set_level(logging.INFO, logger="edge.agent")
    with open_sender(cfg.host) as sender, open_receiver(cfg.host):
        stats = agent.run(lambda: open_camera(url, clock=clock), sender, perception, cfg, clock=clock, frames=8)
    assert stats.frames == 8 and stats.camera_failures >= 1 and stats.reopens == 1
    assert len(made) == 2 and made[0].unplugged
    assert "unplugged" in caplog.text and f"camera {url}: reopened" in caplog.text


def _fake(kind: str):
    from hal.usbfake import ConfigDesc, DeviceDesc, EndpointDesc, FakeDevice, InterfaceDesc

    class Device(FakeDevice):
        descriptor = DeviceDesc(0x046D, 0x0825)
        configuration = ConfigDesc([InterfaceDesc(0, 0x0E, 0x01), InterfaceDesc(1, 0x0E, 0x02,
                                                                                endpoints=[EndpointDesc(0x81, 0x05)])]
                                   if kind == "uvc" else [InterfaceDesc(0, 0xFF, endpoints=[EndpointDesc(0x81)])])

    dev = Device()
    dev.denied = kind.startswith("denied")
    return dev


@pytest.mark.parametrize("kind, url, words", [
    ("uvc", "usb://046d:0825", "is a UVC webcam: it streams isochronously.*v4l2:///dev/videoN"),
    ("other", "usb://046d:0825", "no driver for USB device 046d:0825"),
    ("denied", "usb://046d:0825?serial=X1", "1 such device.s. whose serial could not be read: if that is "
                                            "permission, install the udev rule deploy/udev/60-blobcap-usb.rules"),
])
def test_usb_devices_blobcap_cannot_drive_are_one_line_errors_naming_the_fix(kind, url, words):
    from hal.camera.usb import UsbCamera
    from hal.clock import SystemClock
    from hal.errors import HalError
    from hal.url import parse
    from hal.usbfake import FakeBackend

    with pytest.raises(HalError, match=words):
        UsbCamera.open_with(parse(url, {"usb": UsbCamera.SCHEME}, kind="camera"), SystemClock(),
                            FakeBackend([_fake(kind)]))


def test_this_machine_has_a_libusb_for_pyusb():
    from hal.camera.usb import UsbCamera, usb_backend
    from hal.url import parse

    assert usb_backend(parse("usb://1415:2000", {"usb": UsbCamera.SCHEME}, kind="camera")) is not None


@pytest.mark.parametrize("url", ["usb://1415:2000?backend=sim&camera=0", "usb://1209:0001?backend=sim&camera=0"])
def test_a_camera_this_user_may_not_open_names_the_udev_rule(url):
    import importlib

    from hal.camera.usb import SIM_DEVICES, UsbCamera, parse_target
    from hal.clock import SystemClock
    from hal.errors import DeviceError
    from hal.url import parse
    from hal.usbfake import FakeBackend

    u = parse(url, {"usb": UsbCamera.SCHEME}, kind="camera")
    module, _, cls = SIM_DEVICES[parse_target(u)].partition(":")
    dev = getattr(importlib.import_module(module), cls).from_url(u)
    dev.denied = True
    with pytest.raises(DeviceError, match="permission denied.*60-blobcap-usb.rules"):
        UsbCamera.open_with(u, SystemClock(), FakeBackend([dev]))

# SPDX-License-Identifier: MIT
"""The PS3 Eye driver (`hal.camera.ps3eye`) against its simulated device (`hal.camera.ps3eye_sim`)
through pyusb's real `usb.core` API, and a real camera when BLOBCAP_TEST_USB names one."""

from __future__ import annotations

import functools
import itertools
import os

import numpy as np
import pytest

from hal.camera import open_camera
from hal.camera.ps3eye import (
    MODES,
    PAYLOAD_BYTES,
    Reassembler,
    exposure_lines,
    gain_register,
    parse_payload_header,
    select_mode,
)
from hal.camera.ps3eye_sim import SimPS3Eye, bgr_to_yuyv, packetize
from hal.camera.simulated import SimCamera
from hal.errors import BadURL, DeviceError, DeviceTimeout
from hal.url import build

URL = "usb://1415:2000?backend=sim&camera=0&mode=320x240"


def sim_of(cam) -> SimPS3Eye:
    """The simulated device behind an opened camera (its pyusb backend's only device)."""
    return cam.device._ctx.backend.devices[0]


@functools.cache
def reference(fps: float, camera: int = 0, motion: str = "exercise") -> SimCamera:
    return SimCamera.from_url(build("sim", camera=camera, motion=motion, rate="max", t0_ns=0, fps=fps))


def expected(seq: int, size: tuple[int, int], fps: float) -> np.ndarray:
    from edge.blobs import resize_to

    return resize_to(reference(fps).render(seq).image, size)


@pytest.fixture
def cam():
    camera = open_camera(URL)
    yield camera
    camera.close()


# -- pure functions -------------------------------------------------------------------------------


def test_header_parsing():
    good = bytes([12, 0x8D]) + (1234).to_bytes(4, "little") + bytes(6) + b"x"
    h = parse_payload_header(good)
    assert (h.fid, h.eof, h.pts, h.error) == (1, False, 1234, False)
    assert parse_payload_header(bytes([2, 0x80])) is None          # the PS3 Eye always sends 12
    assert parse_payload_header(good[:8]) is None
    assert parse_payload_header(bytes([12, 0xC6]) + bytes(10)).error


def test_reassembly_drops_short_frames_and_counts_them():
    mode = MODES["320x240"]
    data = bytes(range(256)) * (mode.frame_bytes // 256)
    stream = []
    for seq in range(4):
        stream += packetize(data, fid=seq & 1, pts=100 * seq, lose=(seq == 1))
    r = Reassembler(mode.frame_bytes)
    got = []
    for p in stream:
        got += r.feed(p, 0)
    assert [c.index for c in got] == [0, 2, 3]
    assert (r.frames, r.dropped) == (3, 1)
    assert bytes(got[0].data) == data


def test_settings_conversions():
    from hal.camera import parse_camera_url

    def url(query: str):
        return parse_camera_url(URL + query)
    mode, rate = select_mode(url(""))
    assert (mode.name, rate.fps) == ("320x240", 187)
    assert select_mode(url("&fps=60"))[1].fps == 60
    with pytest.raises(BadURL, match="187"):
        select_mode(url("&fps=200"))
    assert gain_register(0) == 0x00 and gain_register(20) == 0x34 and gain_register(63) == 0xFF
    with pytest.raises(BadURL):
        gain_register(64)
    assert exposure_lines(2000, mode, 187) == round(2000 / (1e6 / 187 / 278))
    with pytest.raises(BadURL, match="frame period"):
        exposure_lines(10000, mode, 187)


def test_yuyv_round_trip_is_close():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (8, 16, 3), dtype=np.uint8)
    img[:, 1::2] = img[:, 0::2]                                   # no chroma detail lost to 4:2:2
    from hal.camera.ps3eye import yuyv_to_bgr

    back = yuyv_to_bgr(bgr_to_yuyv(img), 16, 8)
    assert np.abs(back.astype(int) - img).mean() < 2.0


# -- through pyusb and the simulated device -----------------------------------------------------


def test_qvga_frames_equal_the_simulators(cam):
    assert cam.size == (320, 240) and cam.fps == 187 and cam.paced is False
    for want_seq in range(3):
        f = cam.read()
        assert f.image.shape == (240, 320, 3) and f.image.dtype == np.uint8
        assert f.seq == want_seq
        diff = np.abs(f.image.astype(int) - expected(f.seq, (320, 240), 187)).mean()
        assert diff < 3.0, diff
    assert f.meta["frames"] == 3 and f.meta["dropped"] == 0 and f.meta["bad_payloads"] == 0


def test_vga_frames_equal_the_simulators():
    with open_camera("usb://1415:2000?backend=sim&camera=1&mode=640x480&fps=30") as cam:
        sim = sim_of(cam)
        assert sim.frame_size == (640, 480) and sim.programmed_fps == 30
        assert sim.frame_bytes_programmed == 640 * 480 * 2 and sim.payload_bytes == PAYLOAD_BYTES
        f = cam.read()
        ref = SimCamera.from_url(build("sim", camera=1, motion="exercise", rate="max", t0_ns=0, fps=30))
        assert f.image.shape == (480, 640, 3)
        assert np.abs(f.image.astype(int) - ref.render(f.seq).image).mean() < 3.0


def test_settings_read_back_and_auto_off():
    url = URL + "&fps=100&exposure=3000&gain=40&wb=150,120,90"
    with open_camera(url) as cam:
        sim = sim_of(cam)
        line_us = 1e6 / (100 * 278)
        assert sim.exposure_lines == round(3000 / line_us)
        assert sim.gain == gain_register(40)
        assert sim.wb == (150, 120, 90)
        assert sim.programmed_fps == 100
        assert sim.sensor[0x13] & 0x07 == 0          # COM8: AEC, AWB, AGC off
        assert sim.sensor[0x0E] & 0x80 == 0          # COM5: auto frame rate off
        f = cam.read()
        assert f.meta["wb"] == (150, 120, 90) and abs(f.meta["exposure_us"] - 3000) < line_us


def test_gain_brightens_the_simulated_image():
    with open_camera(URL + "&gain=36") as bright:          # 4.0x against the default 2.5x
        img = bright.read().image.astype(float)
    base = expected(0, (320, 240), 187).astype(float)
    assert img.mean() > 1.3 * base.mean()


def test_a_setting_the_sensor_does_not_take_is_a_device_error(monkeypatch):
    real = SimPS3Eye._sensor_write

    def stuck_gain(self, reg, value):
        real(self, reg, 0x11 if reg == 0x00 else value)
    monkeypatch.setattr(SimPS3Eye, "_sensor_write", stuck_gain)
    with pytest.raises(DeviceError, match=r"0x00 \(GAIN\)"):
        open_camera(URL)


def test_kernel_driver_detached_on_open_and_reattached_on_close(cam):
    sim = sim_of(cam)
    assert 0 not in sim.kernel_driver and {1, 2} <= sim.kernel_driver   # the microphones are left alone
    assert sim.claimed == {0}
    cam.close()
    assert 0 in sim.kernel_driver and not sim.claimed and not sim.streaming


def test_lost_payload_drops_that_frame_only(cam):
    sim_of(cam).lose_payload.add(2)
    seqs = [cam.read().seq for _ in range(4)]
    assert seqs == [0, 1, 3, 4]
    assert cam.dropped == 1


def test_error_payload_drops_that_frame_only(cam):
    sim_of(cam).error_payload.add(1)
    assert [cam.read().seq for _ in range(3)] == [0, 2, 3]
    assert cam.bad_payloads == 1 and cam.dropped == 1


def test_stalled_endpoint_recovers(cam):
    cam.read()
    sim_of(cam).stalled.add(0x81)                           # halted until cleared
    f = cam.read()
    assert f.seq == 1
    sim_of(cam).stall_at = 3                                # mid-stream, before frame 3
    assert [cam.read().seq for _ in range(3)] == [2, 3, 4]


def test_endpoint_that_keeps_stalling_is_a_device_error(cam):
    cam.read()
    sim_of(cam).stall_always = True
    with pytest.raises(DeviceError, match="stalls again"):
        cam.read()


def test_unplug_mid_stream_is_a_device_error(cam):
    cam.read()
    sim_of(cam).unplug_at = 2
    cam.read()
    with pytest.raises(DeviceError, match="unplugged"):
        cam.read()
    cam.close()                                             # closing a gone camera does not raise


def test_no_data_is_a_timeout(cam, monkeypatch):
    from hal.camera import ps3eye

    monkeypatch.setattr(ps3eye, "READ_DEADLINE_S", 0.1)
    sim_of(cam).frozen = True
    with pytest.raises(DeviceTimeout):
        cam.read()


def test_threaded_reader_delivers_newest_frames():
    import usb.core

    from hal.camera import parse_camera_url
    from hal.camera.ps3eye import PS3EyeCamera
    from hal.usbfake import FakeBackend

    url = parse_camera_url(URL)
    dev = usb.core.find(idVendor=0x1415, idProduct=0x2000, backend=FakeBackend([SimPS3Eye.from_url(url)]))
    cam = PS3EyeCamera.open_device(dev, url, threaded=True)
    try:
        seqs = [cam.read().seq for _ in range(3)]
        assert seqs == sorted(seqs) and len(set(seqs)) == 3
        sim_of(cam).unplugged = True
        with pytest.raises(DeviceError, match="unplugged"):
            for _ in range(5):
                cam.read()
    finally:
        cam.close()


def test_bad_urls_name_the_fix():
    with pytest.raises(BadURL, match="320x240"):
        open_camera("usb://1415:2000?backend=sim&mode=800x600")
    with pytest.raises(BadURL, match="0-63"):
        open_camera(URL + "&gain=70")
    with pytest.raises(BadURL, match="R,G,B"):
        open_camera(URL + "&wb=1,2")


def test_blobs_match_the_sim_camera():
    """The edge end to end: blobs on usb:// frames vs sim:// frames of the same camera and seq."""
    from edge.blobs import extract_blobs, resize_to
    from tests.edge_scenes import PROCESSING, perception

    per = perception(0)
    with open_camera("usb://1415:2000?backend=sim&camera=0&mode=640x480&fps=30") as cam:
        ref = SimCamera.from_url(build("sim", camera=0, motion="exercise", rate="max", t0_ns=0, fps=30))
        s_usb = s_sim = None
        worst, compared = 0.0, 0
        for _ in range(5):
            f = cam.read()
            b_usb, s_usb = extract_blobs(resize_to(f.image, PROCESSING), per, s_usb)
            b_sim, s_sim = extract_blobs(resize_to(ref.render(f.seq).image, PROCESSING), per, s_sim)
            for a, b in zip(b_usb, b_sim):
                if a.reliability > 0 and b.reliability > 0:
                    worst = max(worst, float(np.hypot(a.x_px - b.x_px, a.y_px - b.y_px)))
                    compared += 1
        assert compared >= 15, compared                     # most of the six blobs, in every frame
        assert worst < 1.0, worst


# -- a real camera --------------------------------------------------------------------------------


@pytest.mark.skipif(not os.environ.get("BLOBCAP_TEST_USB", "").startswith("usb://1415:2000"),
                    reason="no PS3 Eye: set BLOBCAP_TEST_USB=usb://1415:2000 to test a real one")
def test_real_ps3eye():
    import time

    url = os.environ["BLOBCAP_TEST_USB"]
    url += ("&" if "?" in url else "?") + "mode=320x240&fps=187" if "mode=" not in url else ""
    with open_camera(url) as cam:
        first = cam.read()
        t0 = time.monotonic()
        frames = [cam.read() for _ in range(187)]
        elapsed = time.monotonic() - t0
    assert first.image.shape == (240, 320, 3)
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs))
    assert all(b.t_capture_ns > a.t_capture_ns for a, b in itertools.pairwise(frames))
    assert 187 / elapsed > 150, f"{187 / elapsed:.0f} fps"

# SPDX-License-Identifier: MIT
"""The bulk UVC driver (`hal.camera.uvcbulk`) against its simulated device (`hal.camera.uvcbulk_sim`)
through pyusb's real `usb.core` API, and the isochronous refusal that stays."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hal.camera import open_camera, parse_camera_url
from hal.camera.simulated import SimCamera
from hal.camera.uvcbulk import (
    UvcBulkCamera,
    UvcReassembler,
    pack_probe,
    parse_vc,
    parse_vs,
    probe_length,
    select_format,
    unpack_probe,
)
from hal.camera.uvcbulk_sim import SimUvcBulk, descriptors
from hal.errors import BadURL, DeviceError, DeviceTimeout, HalError, NotSupported
from hal.url import build

URL = "usb://1209:0002?backend=sim&camera=0&mode=320x240"


def sim_of(cam) -> SimUvcBulk:
    return cam.device._ctx.backend.devices[0]


@functools.cache
def reference(fps: float, camera: int = 0) -> SimCamera:
    return SimCamera.from_url(build("sim", camera=camera, motion="exercise", rate="max", t0_ns=0, fps=fps))


def expected(seq: int, size: tuple[int, int], fps: float = 30.0, camera: int = 0) -> np.ndarray:
    from edge.blobs import resize_to

    return resize_to(reference(fps, camera).render(seq).image, size)


def diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b.astype(int)).mean())


def open_sim(url: str = URL, **device):
    """A camera on a SimUvcBulk built with `device` options (formats=, payload_bytes=, ...)."""

    from hal.camera.usb import UsbCamera, sim_source
    from hal.clock import SystemClock
    from hal.usbfake import FakeBackend

    u = parse_camera_url(url)
    sim = SimUvcBulk(sim_source(u, fps=u["fps"] or 30.0), **device)
    return UsbCamera.open_with(u, SystemClock(), FakeBackend([sim])), sim


@pytest.fixture
def cam():
    camera = open_camera(URL)
    yield camera
    camera.close()


# -- pure functions -------------------------------------------------------------------------------


def test_descriptors_parse():
    vc_blob, vs_blob = descriptors()
    vc = parse_vc(0, vc_blob)
    assert (vc.bcd_uvc, vc.clock_hz, vc.camera_terminal) == (0x0150, 48_000_000, 1)
    assert vc.camera_controls & 0x0A == 0x0A
    vs = parse_vs(1, vs_blob)
    assert vs.endpoint == 0x81 and [f.kind for f in vs.formats] == ["yuyv", "mjpeg"]
    frames = vs.formats[0].frames
    assert [(f.index, f.name) for f in frames] == [(1, "640x480"), (2, "320x240")]
    assert frames[0].intervals == (333333, 666666) and frames[0].max_buffer_bytes == 640 * 480 * 2
    mjpeg_only = parse_vs(1, descriptors(("mjpeg",))[1])
    assert [(f.index, f.kind) for f in mjpeg_only.formats] == [(1, "mjpeg")]


def test_format_selection():
    vs = parse_vs(1, descriptors()[1])

    def pick(query: str):
        fmt, frame, iv = select_format(vs, parse_camera_url("usb://1209:0002" + query))
        return fmt.kind, frame.name, iv
    assert pick("") == ("yuyv", "640x480", 333333)               # the largest uncompressed, fastest
    assert pick("?mode=320x240&fps=15") == ("yuyv", "320x240", 666666)
    with pytest.raises(BadURL, match="640x480, 320x240"):
        pick("?mode=800x600")
    with pytest.raises(BadURL, match="30, 15"):
        pick("?fps=60")
    mjpeg = parse_vs(1, descriptors(("mjpeg",))[1])
    assert select_format(mjpeg, parse_camera_url("usb://1209:0002"))[0].kind == "mjpeg"


def test_probe_layout_and_lengths():
    assert [probe_length(v) for v in (0x0100, 0x0110, 0x0150)] == [26, 34, 48]
    p = pack_probe(34, format_index=2, frame_index=3, interval=333333)
    assert len(p) == 34 and p[:8] == bytes([1, 0, 2, 3]) + (333333).to_bytes(4, "little")
    got = unpack_probe(p[:18] + (1000).to_bytes(4, "little") + (512).to_bytes(4, "little") + bytes(8))
    assert (got["max_video_frame_size"], got["max_payload_transfer_size"]) == (1000, 512)


def _payload(fid: int, body: bytes, *, eof: bool = False, err: bool = False, hle: int = 2) -> bytes:
    info = 0x80 | fid | (0x02 if eof else 0) | (0x40 if err else 0)
    return bytes([hle, info]) + bytes(hle - 2) + body


def test_reassembly_by_fid_and_eof():
    r = UvcReassembler("yuyv", 8)
    got = []
    for p in [_payload(0, b"abcd"), _payload(0, b"efgh", eof=True),        # frame 0: kept
              _payload(1, b"abcd"), _payload(0, b"abcd"),                   # 1: FID toggles early, short
              _payload(0, b"efgh", err=True, eof=True),                     # 2 goes on: ERR drops it
              b"", _payload(1, b"ABCD", hle=12), _payload(1, b"EFGH"),     # 3: exact size, no EOF needed
              _payload(1, b"", eof=True)]:                                  # a header-only EOF after it
        got += r.feed(p, 7)
    assert [(c.index, c.data) for c in got] == [(0, b"abcdefgh"), (3, b"ABCDEFGH")]
    assert (r.frames, r.dropped, r.bad_payloads) == (2, 2, 1)
    r2 = UvcReassembler("mjpeg", 100)
    assert [c.data for c in r2.feed(_payload(0, b"\xff\xd8xx\xff\xd9", eof=True), 0)] == [b"\xff\xd8xx\xff\xd9"]
    assert r2.feed(bytes([20, 0x80]), 0) == [] and r2.bad_payloads == 1           # HLE beyond the payload


# -- through pyusb and the simulated device -----------------------------------------------------


def test_qvga_frames_equal_the_simulators(cam):
    assert cam.size == (320, 240) and cam.fps == 30 and cam.paced is False
    assert isinstance(cam, UvcBulkCamera)
    for want in range(3):
        f = cam.read()
        assert f.seq == want and f.image.shape == (240, 320, 3)
        assert diff(f.image, expected(f.seq, (320, 240))) < 3.0
        assert f.meta["pts"] == round(want * 1e6 / 30) and f.meta["format"] == "yuyv"
    assert (f.meta["frames"], f.meta["dropped"], f.meta["bad_payloads"]) == (3, 0, 0)
    assert sim_of(cam).frame_size == (320, 240) and sim_of(cam).kind == "yuyv"


def test_vga_is_the_default_and_payloads_are_read_whole():
    with open_camera("usb://1209:0002?backend=sim&camera=1&fps=15") as cam:
        sim = sim_of(cam)
        assert cam.size == (640, 480) and cam.fps == 15 and round(sim.fps, 3) == 15
        assert cam.settings.payload_bytes == sim.payload_bytes == 16384
        f = cam.read()
        assert diff(f.image, expected(f.seq, (640, 480), 15, camera=1)) < 3.0


def test_mjpeg_when_the_camera_has_no_uncompressed_format():
    cam, sim = open_sim(formats=("mjpeg",))
    try:
        assert sim.kind == "mjpeg" and cam.settings.format.kind == "mjpeg"
        f = cam.read()
        assert f.meta["format"] == "mjpeg" and f.image.shape == (240, 320, 3)
        assert diff(f.image, expected(f.seq, (320, 240))) < 4.0
        sim.corrupt_jpeg.add(2)
        assert [cam.read().seq for _ in range(2)] == [1, 3]
        assert cam.dropped == 1
    finally:
        cam.close()


def test_probe_is_retried_at_another_length_and_committed(cam):
    sim = sim_of(cam)
    assert sim.probe_requests == [("set", 48), ("set", 34), ("get", 34), ("commit", 34)]
    assert cam.settings.extra["probe_stalled"] == [48] and cam.settings.extra["probe_bytes"] == 34
    assert sim.committed["frame_index"] == 2 and sim.committed["interval"] == 333333


def test_a_camera_stalling_every_probe_length_is_a_device_error():
    from hal.camera.usb import UsbCamera
    from hal.clock import SystemClock
    from hal.usbfake import FakeBackend

    u = parse_camera_url(URL)
    sim = SimUvcBulk.from_url(u)
    sim.stall_lengths = {26, 34, 48}
    with pytest.raises(DeviceError, match="stalls the stream probe at every length"):
        UsbCamera.open_with(u, SystemClock(), FakeBackend([sim]))
    assert not sim.claimed and sim.kernel_driver == {0, 1}      # given back to uvcvideo


def test_a_camera_that_changes_the_frame_is_a_device_error():
    from hal.camera.usb import UsbCamera
    from hal.clock import SystemClock
    from hal.usbfake import FakeBackend

    u = parse_camera_url(URL)
    sim = SimUvcBulk.from_url(u)
    sim.override_frame = 1
    with pytest.raises(DeviceError, match="with format 1 frame 1; choose another mode="):
        UsbCamera.open_with(u, SystemClock(), FakeBackend([sim]))


def test_exposure_is_manual_and_read_back():
    with open_camera(URL + "&exposure=20000") as cam:
        sim = sim_of(cam)
        assert sim.ae_mode == 1 and sim.exposure == 200
        f = cam.read()
        assert f.meta["exposure_us"] == 20000.0
        assert f.image.mean() > 1.5 * expected(f.seq, (320, 240)).mean()     # twice the default 10 ms
    with pytest.raises(BadURL, match="outside the camera's 100-333300 µs"):
        open_camera(URL + "&exposure=500000")
    with pytest.raises(BadURL, match="gain= is not an option"):
        open_camera(URL + "&gain=3")


def test_kernel_driver_detached_and_reattached_and_stream_stopped_by_clear_halt(cam):
    sim = sim_of(cam)
    assert sim.kernel_driver == set() and sim.claimed == {0, 1}
    cam.read()
    cam.close()
    assert sim.kernel_driver == {0, 1} and not sim.claimed
    assert sim.halts_cleared == 1 and not sim.streaming


def test_error_payload_drops_that_frame_only(cam):
    sim_of(cam).error_payload.add(1)
    assert [cam.read().seq for _ in range(3)] == [0, 2, 3]
    assert cam.dropped == 1 and cam.bad_payloads == 1


def test_lost_payload_drops_that_frame_only(cam):
    sim_of(cam).lose_payload.add(2)
    assert [cam.read().seq for _ in range(4)] == [0, 1, 3, 4]
    assert cam.dropped == 1


def test_stalled_endpoint_is_cleared_and_the_stream_restarted(cam):
    cam.read()
    sim = sim_of(cam)
    sim.stall_at = 2
    seqs = [cam.read().seq for _ in range(3)]
    assert seqs == sorted(seqs) and seqs[0] == 1
    assert cam.stalls == 1 and sim.halts_cleared == 1 and sim.streaming
    assert sim.probe_requests[-1] == ("commit", 34)


def test_unplug_mid_stream_is_a_device_error(cam):
    cam.read()
    sim_of(cam).unplug_at = 2
    cam.read()
    with pytest.raises(DeviceError, match="unplugged"):
        cam.read()
    cam.close()


def test_no_data_is_a_timeout(cam, monkeypatch):
    sim_of(cam).frozen = True
    monkeypatch.setattr(cam, "_read_timeout_ms", 50)
    with pytest.raises(DeviceTimeout):
        cam.read()


def test_threaded_reader_delivers_newest_frames():
    import usb.core

    from hal.usbfake import FakeBackend

    url = parse_camera_url(URL)
    dev = usb.core.find(idVendor=0x1209, idProduct=0x0002, backend=FakeBackend([SimUvcBulk.from_url(url)]))
    cam = UvcBulkCamera.open_device(dev, url, threaded=True)
    try:
        seqs = [cam.read().seq for _ in range(3)]
        assert seqs == sorted(seqs) and len(set(seqs)) == 3
        sim_of(cam).unplugged = True
        with pytest.raises(DeviceError, match="unplugged"):
            for _ in range(5):
                cam.read()
    finally:
        cam.close()


def test_an_isochronous_uvc_camera_is_still_refused_with_the_v4l2_pointer():
    from hal.camera.usb import UsbCamera
    from hal.clock import SystemClock
    from hal.usbfake import (
        ConfigDesc,
        DeviceDesc,
        EndpointDesc,
        FakeBackend,
        FakeDevice,
        InterfaceDesc,
    )

    vc, vs = descriptors()

    class Webcam(FakeDevice):
        descriptor = DeviceDesc(0x046D, 0x0825, bDeviceClass=0xEF, bDeviceSubClass=2, bDeviceProtocol=1)
        configuration = ConfigDesc([
            InterfaceDesc(0, 0x0E, 0x01, extra_descriptors=list(vc)),
            InterfaceDesc(1, 0x0E, 0x02, extra_descriptors=list(vs)),                     # alt 0: no bandwidth
            InterfaceDesc(1, 0x0E, 0x02, bAlternateSetting=1, endpoints=[EndpointDesc(0x81, 0x05, 0x1400)]),
        ])

    url = parse_camera_url("usb://046d:0825")
    with pytest.raises(NotSupported, match="streams isochronously.*v4l2:///dev/videoN"):
        UsbCamera.open_with(url, SystemClock(), FakeBackend([Webcam()]))
    with pytest.raises(HalError):
        UsbCamera.open_with(url, SystemClock(), FakeBackend([Webcam()]))

# SPDX-License-Identifier: MIT
"""USB3 Vision (`hal.camera.u3v`) against the simulated camera (`hal.camera.u3v_sim`) through pyusb's
real `usb.core` over `hal.usbfake`, plus one test on a real camera when BLOBCAP_TEST_USB names one."""

from __future__ import annotations

import itertools
import os
import struct
import time

import cv2
import numpy as np
import pytest

pytest.importorskip("usb.core")

import usb.core

from hal.camera import (
    open_camera,
    u3v,
)
from hal.camera.simulated import SimCamera
from hal.camera.u3v import (
    ClockMap,
    DeviceInfo,
    Leader,
    ManifestEntry,
    Trailer,
    U3VCamera,
    decode_leader,
    decode_manifest_entry,
    decode_packet,
    decode_trailer,
    encode_device_info,
    encode_leader,
    encode_manifest_entry,
    encode_trailer,
    parse_device_info,
    readmem_cmd,
    writemem_cmd,
)
from hal.camera.u3v_sim import EP_CTRL_OUT, FEATURES_ADDR, XML, F, SimU3V, encode_pixels
from hal.camera.usb import UsbCamera
from hal.clock import SystemClock
from hal.errors import BadURL, DeviceError, DeviceTimeout
from hal.genicam import NodeMap, evaluate
from hal.url import parse
from hal.usbfake import FakeBackend

BASE = "usb://1209:0001?backend=sim&camera=0"


@pytest.fixture(scope="module")
def source() -> SimCamera:
    """One simulated camera shared by the tests' devices (building the world takes a second)."""
    return SimCamera.from_url("sim://?camera=0&motion=exercise&rate=max")


def open_sim(source: SimCamera, query: str = "", setup=None, **sim_kwargs) -> tuple[U3VCamera, SimU3V]:
    """The driver on a simulated device the test holds (to set faults), as `hal.camera.usb` opens it."""
    url = parse(BASE + query, {"usb": UsbCamera.SCHEME}, kind="camera")
    sim = SimU3V(source, **sim_kwargs)
    if setup:
        setup(sim)
    dev = usb.core.find(idVendor=0x1209, idProduct=0x0001, backend=FakeBackend([sim]))
    return U3VCamera.open_device(dev, url, SystemClock()), sim


def device_of(cam: U3VCamera) -> SimU3V:
    return cam.device._ctx.backend.devices[0]          # the FakeBackend's device behind pyusb


# -- byte formats -----------------------------------------------------------------------------------

def test_gencp_bytes_are_the_standard_layout():
    cmd = readmem_cmd(7, 0x1D0, 8)
    assert cmd == b"U3VC" + bytes.fromhex("0040 0008 0c00 0700") + (0x1D0).to_bytes(8, "little") + bytes(2) + \
        (8).to_bytes(2, "little")
    p = decode_packet(writemem_cmd(0xFFFF, 0x10000, b"\x01\x02\x03\x04"))
    assert (p.word, p.command, p.request_id) == (0x4000, 0x0802, 0xFFFF)
    assert p.scd == (0x10000).to_bytes(8, "little") + b"\x01\x02\x03\x04"
    assert decode_packet(b"U3VX" + cmd[4:]) is None and decode_packet(cmd[:10]) is None
    assert u3v.next_request_id(0xFFFF) == 1


def test_leader_trailer_descriptor_manifest_round_trip():
    lead = Leader(block_id=2**40 + 3, timestamp_ticks=123456789012, pixel_format=0x01080009, width=640, height=480,
                  offset_x=320, offset_y=272)
    raw = encode_leader(lead)
    assert len(raw) == 52 and raw[:4] == b"U3VL" and struct.unpack_from("<H", raw, 6)[0] == 52
    assert decode_leader(raw) == lead and decode_leader(encode_trailer(Trailer(1, 0, 5, 4))) is None
    tr = Trailer(block_id=9, status=0xA100, valid_payload_bytes=307200, height=480)
    raw = encode_trailer(tr)
    assert len(raw) == 32 and raw[:4] == b"U3VT" and decode_trailer(raw) == tr
    info = DeviceInfo(0x10000, 0x10000, 4, 1, 2, 5, 6, 7, 3, 8, 0x0C)
    extra = bytes([5, 0x24, 0x02, 0, 0]) + encode_device_info(info)      # another class descriptor first
    assert parse_device_info(extra) == info and len(encode_device_info(info)) == 20
    entry = ManifestEntry((1, 2, 3), 1, 0x100000, 4321)
    assert len(encode_manifest_entry(entry)) == 64 and decode_manifest_entry(encode_manifest_entry(entry)) == entry


def test_genicam_formulas_and_nodes_on_the_simulators_xml():
    assert evaluate("FROM * 10", {"FROM": 6.5}) == 65.0
    assert evaluate("(A >= 3) ? A << 2 : -1", {"A": 4}, integer=True) == 16
    assert evaluate("7 / 2", {}, integer=True) == 3 and evaluate("2 ** 3 ** 2", {}) == 512
    mem = bytearray(0x200000)

    class Port:
        def read(self, address, length):
            return bytes(mem[address:address + length])

        def write(self, address, data):
            mem[address:address + len(data)] = data

    nodes = NodeMap(XML.encode(), Port())
    nodes.set("Gain", 6.5)
    assert struct.unpack_from("<I", mem, FEATURES_ADDR + F["GainRaw"])[0] == 65 and nodes.get("Gain") == 6.5
    nodes.set("PixelFormat", "BayerGB8")
    assert nodes.get("PixelFormat") == "BayerGB8" and "Mono8" in nodes.entries("PixelFormat")
    nodes.set("AcquisitionFrameRateEnable", True)
    assert nodes.get("AcquisitionFrameRateEnable") is True
    nodes.set("ExposureTime", 1234.5)
    assert nodes.get("ExposureTime") == 1234.5 and nodes.limits("ExposureTime")[:2] == (10, 1000000)


def test_bayer_names_follow_pfnc_not_opencvs_short_names():
    red = np.zeros((8, 8, 3), np.uint8)
    red[:, :, 2] = 200
    for url_name, (pfnc, code, _) in u3v.PIXEL_FORMATS.items():
        if pfnc.startswith("Bayer"):
            payload = np.frombuffer(encode_pixels(red, pfnc), np.uint8)
            assert tuple(u3v.to_bgr(payload, code, 8, 8)[3, 3]) == (0, 0, 200), url_name


# -- through open_camera ----------------------------------------------------------------------------

def test_bayer_frames_are_bgr_of_the_region_and_close_to_the_simulators():
    cam = open_camera("usb://1209:0001?backend=sim&camera=0&pixel_format=bayer_rg8")
    try:
        sim = device_of(cam)
        assert isinstance(cam, U3VCamera) and cam.size == (1280, 1024) and cam.feature("PixelFormat") == "BayerRG8"
        assert cam.info is not None and cam.serial == "SIMU3V0001" and cam.model == "SimU3V"
        for _ in range(2):
            frame = cam.read()
            assert frame.image.shape == (1024, 1280, 3) and frame.image.dtype == np.uint8
            truth = sim.sent[frame.seq]
            diff = np.abs(frame.image.astype(int) - truth.astype(int))[2:-2, 2:-2]
            assert diff.mean() < 4.0, diff.mean()
        assert cam.stats["incomplete"] == 0 and cam.stats["frames"] == 2
    finally:
        cam.close()


@pytest.mark.parametrize("fmt", ["mono8", "bgr8", "rgb8"])
def test_mono_and_colour_formats_are_exact(source, fmt):
    cam, sim = open_sim(source, f"&pixel_format={fmt}&mode=320x240")
    with cam:
        frame = cam.read()
        truth = sim.sent[frame.seq]
        if fmt == "mono8":
            truth = cv2.cvtColor(cv2.cvtColor(truth, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        assert frame.size == (320, 240) and np.array_equal(frame.image, truth)


def test_full_sensor_by_default_and_features_read_back(source):
    cam, sim = open_sim(source, "&exposure=5000&gain=6.5&fps=25")
    with cam:
        assert cam.size == (1280, 1024) and cam.feature("PixelFormat") == "BayerRG8"   # the camera's own
        assert cam.feature("Width") == 1280 and cam.feature("Height") == 1024
        assert cam.feature("ExposureTime") == 5000.0 and cam.feature("ExposureAuto") == "Off"
        assert cam.feature("Gain") == 6.5 and sim.reg("GainRaw") == 65 and cam.feature("GainAuto") == "Off"
        assert cam.fps == 25.0 and cam.feature("AcquisitionFrameRateEnable") is True
        assert cam.feature("TriggerMode") == "Off"
        assert cam.read().image.shape == (1024, 1280, 3)


def test_region_is_centred_and_a_bad_mode_names_the_fix(source):
    cam, _ = open_sim(source, "&mode=640x480&pixel_format=mono8")
    with cam:
        assert (cam.feature("OffsetX"), cam.feature("OffsetY")) == (320, 272)
    with pytest.raises(BadURL, match=r"mode=641x480 .*steps of 8.*mode=1280x1024"):
        open_sim(source, "&mode=641x480")


def test_request_ids_increment_and_pending_ack_extends_the_deadline(source):
    cam, sim = open_sim(source, "&mode=320x240", zipped=False)      # the plain-XML manifest
    with cam:
        ids = sim.request_ids
        assert len(ids) > 20 and all(b == a + 1 for a, b in itertools.pairwise(ids))
        sim.pending, before = 1, cam.ctrl.pending_acks
        t0 = time.monotonic()
        assert cam.feature("Width") == 320
        took_ms = (time.monotonic() - t0) * 1000
        # the real ack came 150 ms later, past the 50 ms response time: only the pending ack's 500 ms allowed it
        assert cam.ctrl.pending_acks == before + 1 and took_ms >= 140
        sim.silent = 1                            # one lost answer: the command is sent again, with a new id
        assert cam.feature("Height") == 240 and sim.request_ids[-1] == sim.request_ids[-2] + 1
        sim.silent = 5
        with pytest.raises(DeviceTimeout, match=r"usb://1209:0001.*no answer"):
            cam.feature("Height")
        sim.silent = 0


def test_a_refused_write_names_the_feature_and_the_url(source):
    def refuse_exposure(sim):
        sim.refuse[FEATURES_ADDR + F["ExposureTime"]] = 0x8002
    with pytest.raises(DeviceError, match=r"usb://1209:0001.*refused ExposureTime=500.0 \(0x8002 INVALID_PARAMETER\)"
                                          r".*10\.\.1000000"):
        open_sim(source, "&exposure=500", setup=refuse_exposure)


def test_a_lost_payload_transfer_drops_that_block(source):
    cam, sim = open_sim(source, "&mode=320x240&pixel_format=mono8")
    with cam:
        sim.drop_payload = {1}
        seqs = [cam.read().seq for _ in range(3)]
        assert seqs == [0, 2, 3] and cam.stats["incomplete"] == 1


def test_a_gap_in_block_ids_counts_lost_blocks(source):
    cam, sim = open_sim(source, "&mode=320x240&pixel_format=mono8")
    with cam:
        cam.read()
        sim.block_id += 2                        # the device sent two blocks the host never saw
        assert cam.read().seq == 3 and cam.stats["lost"] == 2 and cam.stats["incomplete"] == 0


def test_a_large_block_in_several_transfers(source):
    cam, sim = open_sim(source, "&pixel_format=rgb8")          # 1280×1024×3: 3 MiB + 0.75 MiB
    with cam:
        assert cam._transfers == [1 << 20] * 3 + [(1280 * 1024 * 3) - 3 * (1 << 20)]
        frame = cam.read()
        assert np.array_equal(frame.image, sim.sent[frame.seq])


def test_stalled_endpoints_are_cleared_and_retried(source):
    cam, sim = open_sim(source, "&mode=320x240&pixel_format=mono8")
    with cam:
        sim.stalled.add(EP_CTRL_OUT)
        assert cam.feature("Width") == 320 and cam.transport.stalls_cleared == 1
        sim.stall_at_block = 1
        seqs = [cam.read().seq for _ in range(3)]
        # block 1 dies with the halt; the leader the retry reads is block 2's, kept for the next frame
        assert seqs == [0, 2, 3] and cam.stats["stalls"] == 1 and cam.stats["incomplete"] == 1


def test_unplug_mid_stream_is_a_device_error(source):
    cam, sim = open_sim(source, "&mode=320x240&pixel_format=mono8")
    sim.unplug_at_block = 1
    cam.read()
    with pytest.raises(DeviceError, match=r"usb://1209:0001.*unplugged.*check the cable"):
        cam.read()
    cam.close()                                  # closing a vanished camera does not raise


def test_software_trigger_gives_one_frame_per_read(source):
    cam, sim = open_sim(source, "&mode=320x240&pixel_format=mono8&trigger=software")
    with cam:
        assert cam.feature("TriggerMode") == "On" and cam.feature("TriggerSource") == "Software"
        assert [cam.read().seq for _ in range(3)] == [0, 1, 2] and sim.triggers == 0


@pytest.mark.parametrize("tick_ns", [1, 8])
def test_camera_timestamps_map_to_host_ns_monotonically(source, tick_ns):
    cam, sim = open_sim(source, "&mode=320x240&pixel_format=mono8", tick_ns=tick_ns)
    with cam:
        frames = [cam.read() for _ in range(8)]
    t = [f.t_capture_ns for f in frames]
    assert all(b > a for a, b in itertools.pairwise(t))
    for f in frames:
        assert f.t_capture_ns <= f.meta["arrival_ns"]
        assert abs(f.t_capture_ns - sim.captured_host_ns[f.seq]) < 1_000_000       # the latch: within 1 ms


def test_clock_map_without_latches_is_causal_and_follows_drift():
    m = ClockMap(tick_ns=1)                            # camera clock 50 ppm slow: the leak lets the offset rise
    arrivals = [k * 33_333_333 + 500_000 for k in range(3000)]
    mapped = [m.to_host(int(k * 33_333_333 * (1 - 50e-6)), a) for k, a in enumerate(arrivals)]
    assert all(b > a for a, b in itertools.pairwise(mapped)) and all(h <= a for h, a in zip(mapped, arrivals))
    assert all(a - h < 1_000_000 for a, h in zip(arrivals[-100:], mapped[-100:]))


def test_clock_map_fits_latches_through_drift():
    m = ClockMap(tick_ns=8)                            # 125 MHz ticks, camera 200 ppm fast, 7 s from the host
    rng = np.random.default_rng(1)

    def ticks(host_ns):
        return int((host_ns - 7_000_000_000) * (1 + 200e-6)) // 8

    for k in range(20):                                # one latch a second, brackets of 50..150 µs
        h = 10_000_000_000 + k * 1_000_000_000
        half = int(rng.integers(25_000, 75_000))
        m.latch(ticks(h + int(rng.integers(-half, half))), h - half, h + half)
    for h in (29_000_000_000, 29_500_000_000):
        assert abs(m.to_host(ticks(h), h + 5_000_000) - h) < 60_000     # within the latch jitter
    assert m.to_host(ticks(30_000_000_000), 29_999_000_000) == 29_999_000_000   # never after the arrival


def test_bench_runs():
    result = u3v.bench(frames=3)
    assert result["frames"] == 3 and result["driver_ms_median"] > 0 and result["incomplete"] == 0


def test_a_real_camera():
    url = os.environ.get("BLOBCAP_TEST_USB")
    if not url:
        pytest.skip("no real USB3 Vision camera: set BLOBCAP_TEST_USB=usb://VID:PID to test one")
    cam = open_camera(url)
    with cam:
        if not isinstance(cam, U3VCamera):
            pytest.skip(f"{url} is not a USB3 Vision camera")
        frames = [cam.read() for _ in range(5)]
        assert all(f.image.shape == (cam.size[1], cam.size[0], 3) for f in frames)
        assert all(b.t_capture_ns > a.t_capture_ns for a, b in itertools.pairwise(frames))

# SPDX-License-Identifier: MIT
"""Every registered camera scheme keeps the Camera protocol (gpiozero's test_real_pins pattern).

One case per scheme in hal.camera.BACKENDS: sim:// runs as soon as hal/camera/simulated.py exists,
replay:// plays a tiny take made here, v4l2:// needs a real camera named by BLOBCAP_TEST_V4L2,
usb:// opens a device that is there and names the URL of one that is not.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from camera_helpers import write_png_folder
from hal import take as takes
from hal.camera import BACKENDS, Camera, open_camera, parse_camera_url
from hal.camera import _backend as backend_class
from hal.errors import DeviceError

N_FRAMES = 5


@pytest.fixture
def sample_url(request, tmp_path):
    """An openable URL of the scheme under test, or a skip saying what is missing."""
    scheme = request.param
    if scheme == "sim":
        return "sim://?rate=max"
    if scheme == "replay":
        write_png_folder(tmp_path / "imgs", n=N_FRAMES)
        with open_camera(f"replay://{tmp_path / 'imgs'}?rate=max") as src:
            takes.record(src, tmp_path / "take", N_FRAMES)
        return f"replay://{tmp_path / 'take'}?rate=max"
    if scheme == "v4l2":
        url = os.environ.get("BLOBCAP_TEST_V4L2")
        if not url:
            pytest.skip("no camera: set BLOBCAP_TEST_V4L2 to a URL such as v4l2:///dev/video0")
        return url
    if scheme == "usb":            # a PS3 Eye: the simulated device behind pyusb (hal.usbfake)
        return "usb://1415:2000?backend=sim&camera=0"
    if scheme == "usb-u3v":        # a USB3 Vision camera, simulated alike
        return "usb://1209:0001?backend=sim&camera=0&pixel_format=bayer_rg8"
    if scheme == "usb-uvc":        # a bulk-streaming UVC camera, simulated alike
        return "usb://1209:0002?backend=sim&camera=0&mode=320x240"
    pytest.fail(f"no sample URL for the scheme {scheme}://: add one to this test")


OPENS = list(BACKENDS) + ["usb-u3v", "usb-uvc"]


@pytest.mark.parametrize("sample_url", OPENS, indirect=True)
def test_frames_follow_the_protocol(sample_url):
    cam = open_camera(sample_url)
    assert isinstance(cam, Camera)
    assert cam.url == sample_url and cam.fps > 0
    with cam as entered:
        assert entered is cam
        frames = [cam.read() for _ in range(N_FRAMES)]
    w, h = cam.size
    for f in frames:
        assert f.image.shape == (h, w, 3) and f.image.dtype == np.uint8
        assert isinstance(f.seq, int) and isinstance(f.t_capture_ns, int)
    assert all(b.seq > a.seq for a, b in zip(frames, frames[1:]))
    assert all(b.t_capture_ns > a.t_capture_ns for a, b in zip(frames, frames[1:]))
    cam.close()  # closing again after the with block is harmless


@pytest.mark.parametrize("sample_url", OPENS, indirect=True)
def test_close_without_reading(sample_url):
    open_camera(sample_url).close()


def test_a_usb_camera_that_is_not_there_names_its_url():
    assert parse_camera_url("usb://1415:2000?serial=ABC&index=1").options["serial"] == "ABC"
    with pytest.raises(DeviceError, match=r"usb://1415:2001: no USB device 1415:2001 .index 0: 0 found.*lsusb"):
        open_camera("usb://1415:2001")


@pytest.mark.parametrize("scheme", list(BACKENDS))
def test_discovered_urls_are_valid_camera_urls(scheme):
    cls = backend_class(scheme)
    assert cls.SCHEME.name == scheme and cls.SCHEME.summary
    for url, description in cls.discover():
        assert parse_camera_url(url).scheme == scheme
        assert description and "\n" not in description


@pytest.mark.parametrize("scheme", list(BACKENDS))
def test_discovered_urls_open(scheme, tmp_path, monkeypatch):
    """What `devices list` prints must open, or fail only for lack of hardware (v4l2 here)."""
    if scheme == "replay":  # give discovery a take to find
        write_png_folder(tmp_path / "imgs", n=2)
        with open_camera(f"replay://{tmp_path / 'imgs'}?rate=max") as src:
            takes.record(src, tmp_path / "take", 2)
        monkeypatch.chdir(tmp_path)
    found = backend_class(scheme).discover()
    if scheme == "replay":
        assert found
    for url, _ in found:
        with open_camera(url) as cam:
            assert cam.read().image.ndim == 3

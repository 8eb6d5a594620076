# SPDX-License-Identifier: MIT
"""USB cameras driven directly over libusb (pyusb): ``usb://VID:PID[?serial=TEXT&index=INT&...]``.

VID and PID are the vendor and product id in hex, as ``lsusb`` prints them. ``serial`` picks the
camera with that iSerialNumber, ``index`` the n-th of several matching ones (0-based). Which
driver runs is decided by the device:

* ``usb://1415:2000``: the PS3 Eye (OV534 bridge, OV7725 sensor), `hal.camera.ps3eye`;
* a device with a USB3 Vision interface (class 0xEF, subclass 0x05), `hal.camera.u3v`;
* a UVC camera (video class 0x0E) whose streaming interface is bulk (one alternate setting, a
  bulk IN endpoint: some machine-vision cameras, UVC gadgets), `hal.camera.uvcbulk`;
* a UVC webcam streaming isochronously, which pyusb cannot do at video rates
  (`../shared/reference/hal.md` §2.4): the error names its ``v4l2://`` URL instead.

``backend=sim`` opens a simulated device of that id instead of libusb (`hal.usbfake`: the same
pyusb calls, answered byte for byte by `hal.camera.ps3eye_sim` / `hal.camera.u3v_sim`), serving
the simulator's frames of ``camera`` and ``motion``: ``usb://1415:2000?backend=sim&camera=0``
is a PS3 Eye watching simulated camera 0; ``usb://1209:0001?backend=sim`` a USB3 Vision camera,
``usb://1209:0002?backend=sim`` a bulk UVC camera.

Access: a user needs the udev rule ``deploy/udev/60-blobcap-usb.rules``; without it opening is a
one-line error saying so. A kernel driver holding the camera (gspca_ov534) is detached while
blobcap has it and reattached on close.
"""

from __future__ import annotations

import errno
import importlib
import re
from typing import Any

from hal.camera import CameraBase
from hal.clock import Clock
from hal.errors import BadURL, DeviceError, NotSupported
from hal.url import DeviceURL, Opt, Scheme

__all__ = ["UsbCamera", "parse_target", "find_device", "usb_backend", "sim_source", "usb_failure", "usb_errno", "NewestReader", "UDEV_RULE", "PS3EYE", "SIM_U3V"]

_VID_PID = re.compile(r"^([0-9A-Fa-f]{4}):([0-9A-Fa-f]{4})$")
PS3EYE = (0x1415, 0x2000)
SIM_U3V = (0x1209, 0x0001)            # pid.codes' ids for private testing: the simulated USB3 Vision camera,
SIM_UVC = (0x1209, 0x0002)            # and the simulated bulk-streaming UVC camera
U3V_CLASS = (0xEF, 0x05)
UVC_CLASS = 0x0E
UDEV_RULE = "deploy/udev/60-blobcap-usb.rules"
# The simulated devices by id (backend=sim): "module:Class", each with from_url(url) -> FakeDevice.
SIM_DEVICES = {PS3EYE: "hal.camera.ps3eye_sim:SimPS3Eye", SIM_U3V: "hal.camera.u3v_sim:SimU3V",
               SIM_UVC: "hal.camera.uvcbulk_sim:SimUvcBulk"}


def parse_target(url: DeviceURL) -> tuple[int, int]:
    """(idVendor, idProduct) from the target ``VID:PID``; BadURL if it is not two 4-digit hex ids."""
    match = _VID_PID.match(url.target)
    if not match:
        raise BadURL(f"bad camera URL {url.text!r}: the target must be VID:PID in hex as lsusb prints it, "
                     f"e.g. usb://1415:2000; expected {UsbCamera.SCHEME.form()}")
    return int(match.group(1), 16), int(match.group(2), 16)


def usb_backend(url: DeviceURL) -> Any:
    """The pyusb backend for `url`: a simulated device (backend=sim), else libusb 1.0 (the
    system's, or the `libusb-package` wheel's). DeviceError naming the fix when there is none."""
    if url["backend"] == "sim":
        from hal.usbfake import FakeBackend

        ids = parse_target(url)
        if ids not in SIM_DEVICES:
            known = ", ".join(f"{v:04x}:{p:04x}" for v, p in SIM_DEVICES)
            raise BadURL(f"camera URL {url.text!r}: no simulated USB device {ids[0]:04x}:{ids[1]:04x}; "
                         f"backend=sim has {known}")
        module, _, cls = SIM_DEVICES[ids].partition(":")
        return FakeBackend([getattr(importlib.import_module(module), cls).from_url(url)])
    import usb.backend.libusb1

    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        try:
            import libusb_package

            backend = usb.backend.libusb1.get_backend(find_library=libusb_package.find_library)
        except ImportError:
            backend = None
    if backend is None:
        raise DeviceError(f"camera {url.text}: no libusb 1.0 on this machine; install it (apt install libusb-1.0-0, "
                          f"or pip install libusb-package)")
    return backend


def sim_source(url: DeviceURL, **options: Any) -> Any:
    """The `SimCamera` a simulated USB device (backend=sim) serves frames of: the URL's camera,
    motion and performer, read as fast as the device asks (it paces itself), plus `options`."""
    from hal.camera.simulated import SimCamera
    from hal.url import build

    return SimCamera.from_url(build("sim", camera=url["camera"], motion=url["motion"], performer=url["performer"],
                                    rate="max", t0_ns=0, **options))


def find_device(url: DeviceURL, backend: Any) -> Any:
    """The `usb.core.Device` the URL names (VID:PID, then serial, then index). DeviceError naming
    the URL when it is not there, or when it cannot be read for want of permission."""
    import usb.core
    import usb.util

    vid, pid = parse_target(url)
    found = list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid, backend=backend))
    unreadable = 0
    if url["serial"] is not None:
        def serial(dev: Any) -> str | None:
            nonlocal unreadable
            try:
                return usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else None
            except (usb.core.USBError, ValueError):
                # pyusb says "no langid" both for a device without strings and for one it may
                # not open: which, only the error below can suggest.
                unreadable += 1
                return None
        found = [d for d in found if serial(d) == url["serial"]]
    if url["index"] >= len(found):
        which = f" with serial {url['serial']!r}" if url["serial"] is not None else ""
        hint = (f"; {unreadable} such device(s) whose serial could not be read: if that is permission, install "
                f"the udev rule {UDEV_RULE} and replug") if unreadable else ""
        raise DeviceError(f"camera {url.text}: no USB device {vid:04x}:{pid:04x}{which} (index {url['index']}: "
                          f"{len(found)} found{hint}); check the cable and `lsusb`, or blobcap-edge devices list")
    return found[url["index"]]


def usb_errno(exc: BaseException) -> int | None:
    """The errno of a pyusb error (libusb's code where pyusb gives no errno)."""
    return getattr(exc, "errno", None) or getattr(exc, "backend_error_code", None)


def usb_failure(url: str, exc: BaseException, doing: str, kernel_driver: str | None = None,
                more: dict[int, str] | None = None) -> DeviceError:
    """The one-line DeviceError (DeviceTimeout for a timeout) for a pyusb error `exc` while
    `doing` ("reading a frame"), as every usb:// driver reports it: unplugged, permission (the
    udev rule), busy (another program, or the kernel's `kernel_driver`), or the error itself.
    more: errno -> the sentence a driver has for a case of its own."""
    import usb.core

    from hal.errors import DeviceTimeout

    code = usb_errno(exc)
    if isinstance(exc, usb.core.USBTimeoutError) or code == errno.ETIMEDOUT:
        return DeviceTimeout(f"camera {url}: timed out {doing}; check the cable and that no other program streams "
                             f"from it")
    if code == errno.ENODEV:
        return DeviceError(f"camera {url}: the camera was unplugged ({doing}); check the cable: the agent opens it "
                           f"again when it is back")
    if code == errno.EACCES:
        return DeviceError(f"camera {url}: permission denied {doing}; install the udev rule {UDEV_RULE} (see "
                           f"hal.camera.usb) and replug the camera, or run as root")
    if code == errno.EBUSY:
        unload = f", or `sudo modprobe -r {kernel_driver}` if its kernel driver would not let go" if kernel_driver else ""
        return DeviceError(f"camera {url}: busy {doing}: another program has it (close it{unload})")
    if more and code in more:
        return DeviceError(f"camera {url}: {more[code]} ({doing})")
    return DeviceError(f"camera {url}: USB error {doing}: {exc}; replug the camera")


class NewestReader:
    """A thread that keeps reading a USB camera (a bridge's FIFO is small: a consumer busy for a
    few ms would otherwise lose data) and keeps only the newest frame; older unread ones are
    skipped (the frames' seq shows it). produce() -> the next item (blocks; raises the driver's
    DeviceError / DeviceTimeout); `take` hands out each item once and re-raises a failure."""

    def __init__(self, produce: Any, name: str, url: str, deadline_s: float) -> None:
        import threading

        self._produce, self.url, self.deadline_s = produce, url, deadline_s
        self._cond = threading.Condition()
        self._item: Any = None
        self._failure: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "NewestReader":
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._closed:
                item = self._produce()
                with self._cond:
                    self._item = item
                    self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - handed to take()
            with self._cond:
                if not self._closed:
                    self._failure = exc
                self._cond.notify_all()

    def take(self) -> Any:
        """The newest item not taken yet; waits up to deadline_s (DeviceTimeout)."""
        import time

        from hal.errors import DeviceTimeout

        deadline = time.monotonic() + self.deadline_s
        with self._cond:
            while True:
                if self._item is not None:
                    item, self._item = self._item, None
                    return item
                if self._failure is not None:
                    raise self._failure
                if self._closed:
                    raise DeviceError(f"camera {self.url}: camera is closed")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceTimeout(f"camera {self.url}: no frame in {self.deadline_s:g} s; check the cable")
                self._cond.wait(left)

    def close(self, join_s: float) -> None:
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=join_s)


def _no_access(url: DeviceURL) -> str:
    return (f"camera {url.text}: permission denied opening the USB device; install the udev rule "
            f"(sudo cp {UDEV_RULE} /etc/udev/rules.d/ && sudo udevadm control --reload && sudo udevadm trigger) "
            f"and replug the camera, or run as root")


def _interface_classes(dev: Any) -> set[tuple[int, int]]:
    out = set()
    for cfg in dev:
        for intf in cfg:
            out.add((intf.bInterfaceClass, intf.bInterfaceSubClass))
    return out


class UsbCamera(CameraBase):
    """Opens ``usb://`` URLs: finds the device and hands it to the driver its kind needs."""

    SCHEME = Scheme(
        "usb", target="VID:PID", target_required=True,
        summary="a USB camera over libusb: the PS3 Eye (1415:2000), USB3 Vision cameras, bulk UVC cameras",
        options={
            "serial": Opt(str, None, "the camera's serial number (iSerialNumber)"),
            "index": Opt(int, 0, "which of several matching cameras, 0-based", min=0),
            "backend": Opt(str, "libusb", "libusb, or sim: a simulated device of this id serving the simulator's "
                                          "frames", choices=("libusb", "sim")),
            "camera": Opt(int, 0, "backend=sim: the simulated camera whose frames it serves", min=0),
            "motion": Opt(str, "exercise", "backend=sim: the simulated performer's motion"),
            "performer": Opt(str, "on", "backend=sim: off renders the empty room (for background models)",
                             choices=("on", "off")),
            "mode": Opt(str, None, "frame size WxH (PS3 Eye: 320x240 or 640x480; USB3 Vision: the sensor's "
                                   "region; UVC: one of its frame sizes) [default: the largest]"),
            "fps": Opt(float, None, "frame rate [default: the mode's highest]", min=0.1),
            "pixel_format": Opt(str, None, "USB3 Vision: mono8, bayer_rg8, bayer_gr8, bayer_gb8, bayer_bg8, rgb8 "
                                           "or bgr8 [default: the camera's]"),
            "exposure": Opt(float, None, "exposure time in µs (auto exposure off) [default: the camera's]", min=0.0),
            "gain": Opt(float, None, "analogue gain (PS3 Eye 0-63; USB3 Vision dB) (auto gain off)", min=0.0),
            "wb": Opt(str, None, "PS3 Eye: white balance R,G,B gains 0-255 (auto white balance off)"),
            "trigger": Opt(str, "off", "USB3 Vision: off (free-running), line0 (hardware), software",
                           choices=("off", "line0", "software")),
        },
    )

    @classmethod
    def open(cls, url: DeviceURL, clock: Clock) -> Any:
        return cls.open_with(url, clock, usb_backend(url))

    @classmethod
    def open_with(cls, url: DeviceURL, clock: Clock, backend: Any) -> Any:
        """`open` on a given pyusb backend (libusb's, or `hal.usbfake`'s)."""
        import usb.core

        dev = find_device(url, backend)
        try:
            classes = _interface_classes(dev)
        except usb.core.USBError as exc:
            if exc.errno == errno.EACCES:
                raise DeviceError(_no_access(url)) from None
            raise DeviceError(f"camera {url.text}: reading its descriptors failed: {exc}") from None
        ids = (dev.idVendor, dev.idProduct)
        if ids == PS3EYE:
            from hal.camera.ps3eye import PS3EyeCamera

            return PS3EyeCamera.open_device(dev, url, clock)
        if U3V_CLASS in classes:
            from hal.camera.u3v import U3VCamera

            return U3VCamera.open_device(dev, url, clock)
        if any(c == UVC_CLASS for c, _ in classes):
            from hal.camera.uvcbulk import UvcBulkCamera, bulk_streaming_interface

            if bulk_streaming_interface(dev) is not None:      # one altsetting with a bulk IN endpoint
                return UvcBulkCamera.open_device(dev, url, clock)
            raise NotSupported(f"camera {url.text} is a UVC webcam: it streams isochronously, which pyusb cannot do "
                               f"at video rates; open it through the kernel's driver, v4l2:///dev/videoN (see "
                               f"blobcap-edge devices list)")
        raise NotSupported(f"camera {url.text}: no driver for USB device {ids[0]:04x}:{ids[1]:04x} (not a PS3 Eye "
                           f"nor a USB3 Vision camera); for a webcam use v4l2:///dev/videoN")

    @classmethod
    def discover(cls) -> list[tuple[str, str]]:
        """The PS3 Eyes and USB3 Vision cameras on this machine's buses ([] without libusb)."""
        try:
            import usb.backend.libusb1
            import usb.core

            backend = usb.backend.libusb1.get_backend()
            if backend is None:
                return []
            out = []
            for dev in usb.core.find(find_all=True, backend=backend):
                ids = (dev.idVendor, dev.idProduct)
                try:
                    classes = _interface_classes(dev)
                    if ids == PS3EYE:
                        kind, what = "PS3 Eye", "320x240 up to 187 fps, 640x480 up to 60 fps"
                    elif U3V_CLASS in classes:
                        kind, what = "USB3 Vision", "its features are in its GenICam XML, read when opened"
                    elif any(c == UVC_CLASS for c, _ in classes):
                        from hal.camera.uvcbulk import bulk_streaming_interface

                        bulk = bulk_streaming_interface(dev) is not None
                        kind, what = ("UVC (bulk)", "its formats are read when opened") if bulk else (None, "")
                    else:
                        kind, what = None, ""
                except usb.core.USBError:
                    kind = None
                if kind:
                    out.append((f"usb://{ids[0]:04x}:{ids[1]:04x}",
                                f"{kind} on bus {dev.bus} address {dev.address}: {what}"))
            return out
        except Exception:  # noqa: BLE001 - discovery must never fail a listing
            return []

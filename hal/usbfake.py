# SPDX-License-Identifier: MIT
"""Simulated USB devices behind pyusb: a `usb.backend.IBackend` that the real `usb.core` API drives.

    backend = FakeBackend([MyCamera(...)])            # each a FakeDevice
    dev = usb.core.find(idVendor=0x1415, idProduct=0x2000, backend=backend)

The drivers (`hal.camera.ps3eye`, `hal.camera.u3v`) are written against `usb.core` only; given this
backend instead of libusb's, every control request, bulk read and write, claim and kernel-driver
detach goes through the same pyusb code a real device's does, and arrives at the device's own
methods here, which speak its protocol byte for byte (`../shared/reference/hal.md` §2.6: the
seam pyusb's own tests use). No libusb is needed.

A `FakeDevice` subclass gives its descriptors (`DeviceDesc`, `ConfigDesc`, `InterfaceDesc`,
`EndpointDesc`; the fields pyusb copies) and answers `control_in` / `control_out` (vendor and
class requests; the standard GET_DESCRIPTOR for strings is answered here from `strings`),
`bulk_in` / `bulk_out`. Faults a test sets: `unplugged` (every call then fails as a removed device
does, errno ENODEV), `denied` (opening fails for want of permission, errno EACCES), `stalled`
(endpoint addresses that answer with a STALL, errno EPIPE, until
`clear_halt`), and `kernel_driver` (interfaces a kernel driver holds until detached).
"""

from __future__ import annotations

import errno
import threading
from dataclasses import dataclass, field

import usb.backend
import usb.core

__all__ = ["DeviceDesc", "ConfigDesc", "InterfaceDesc", "EndpointDesc", "FakeDevice", "FakeBackend", "usb_error",
           "timeout_error"]


@dataclass
class EndpointDesc:
    bEndpointAddress: int
    bmAttributes: int = 0x02                  # bulk
    wMaxPacketSize: int = 512
    bInterval: int = 0
    bLength: int = 7
    bDescriptorType: int = 0x05
    bRefresh: int = 0
    bSynchAddress: int = 0
    extra_descriptors: list = field(default_factory=list)


@dataclass
class InterfaceDesc:
    bInterfaceNumber: int
    bInterfaceClass: int
    bInterfaceSubClass: int = 0
    bInterfaceProtocol: int = 0
    endpoints: list[EndpointDesc] = field(default_factory=list)
    bAlternateSetting: int = 0
    iInterface: int = 0
    bLength: int = 9
    bDescriptorType: int = 0x04
    extra_descriptors: list = field(default_factory=list)

    @property
    def bNumEndpoints(self) -> int:
        return len(self.endpoints)


@dataclass
class ConfigDesc:
    interfaces: list[InterfaceDesc]
    bConfigurationValue: int = 1
    iConfiguration: int = 0
    bmAttributes: int = 0x80
    bMaxPower: int = 250
    bLength: int = 9
    bDescriptorType: int = 0x02
    wTotalLength: int = 0
    extra_descriptors: list = field(default_factory=list)

    @property
    def bNumInterfaces(self) -> int:
        return len({i.bInterfaceNumber for i in self.interfaces})


@dataclass
class DeviceDesc:
    idVendor: int
    idProduct: int
    bcdUSB: int = 0x0200
    bDeviceClass: int = 0
    bDeviceSubClass: int = 0
    bDeviceProtocol: int = 0
    bMaxPacketSize0: int = 64
    bcdDevice: int = 0x0100
    iManufacturer: int = 1
    iProduct: int = 2
    iSerialNumber: int = 3
    bNumConfigurations: int = 1
    bLength: int = 18
    bDescriptorType: int = 0x01
    address: int = 1
    bus: int = 1
    port_number: int = 1
    port_numbers: tuple = (1,)
    speed: int = 3                              # usb.util.SPEED_HIGH


def usb_error(code: int, text: str) -> usb.core.USBError:
    return usb.core.USBError(text, errno=code)


def timeout_error() -> usb.core.USBTimeoutError:
    return usb.core.USBTimeoutError("Operation timed out", errno=errno.ETIMEDOUT)


class FakeDevice:
    """One simulated USB device (module docstring). Subclasses set `descriptor`, `configuration`
    and `strings` (index -> text; 1 manufacturer, 2 product, 3 serial by default) and override
    the transfer methods they use."""

    descriptor: DeviceDesc
    configuration: ConfigDesc

    def __init__(self) -> None:
        self.strings: dict[int, str] = {1: "blobcap", 2: "simulated device", 3: "SIM0001"}
        self.unplugged = False
        self.denied = False            # opening fails as libusb's does without permission (EACCES)
        self.stalled: set[int] = set()
        self.kernel_driver: set[int] = set()
        self.claimed: set[int] = set()
        self.opened = 0
        self.lock = threading.RLock()

    # -- what a subclass answers -------------------------------------------------------------------

    def control_in(self, request_type: int, request: int, value: int, index: int, length: int) -> bytes:
        raise usb_error(errno.EPIPE, "Pipe error")          # an unknown request: the device stalls it

    def control_out(self, request_type: int, request: int, value: int, index: int, data: bytes) -> int:
        raise usb_error(errno.EPIPE, "Pipe error")

    def bulk_in(self, endpoint: int, length: int, timeout_ms: int) -> bytes:
        raise timeout_error()

    def bulk_out(self, endpoint: int, data: bytes, timeout_ms: int) -> int:
        raise usb_error(errno.EPIPE, "Pipe error")

    # -- the standard requests ------------------------------------------------------------------------

    def _string(self, index: int, length: int) -> bytes:
        if index == 0:
            body = (0x0409).to_bytes(2, "little")         # English (US): the language ids
        elif index in self.strings:
            body = self.strings[index].encode("utf-16-le")
        else:
            raise usb_error(errno.EPIPE, "Pipe error")
        return (bytes([2 + len(body), 0x03]) + body)[:length]


class FakeBackend(usb.backend.IBackend):
    """A pyusb backend of `FakeDevice`s (module docstring)."""

    def __init__(self, devices: list[FakeDevice]) -> None:
        self.devices = list(devices)

    def _alive(self, dev: FakeDevice) -> FakeDevice:
        if dev.unplugged:
            raise usb_error(errno.ENODEV, "No such device (it may have been disconnected)")
        return dev

    def enumerate_devices(self):
        return iter([d for d in self.devices if not d.unplugged])

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return dev.descriptor

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(config)
        return dev.configuration

    def _interface(self, dev, intf, alt):
        for i in dev.configuration.interfaces:
            if i.bInterfaceNumber == intf and i.bAlternateSetting == alt:
                return i
        raise IndexError((intf, alt))

    def get_interface_descriptor(self, dev, intf, alt, config):
        # pyusb walks interfaces by position, then alternate settings until IndexError
        interfaces = dev.configuration.interfaces
        numbers = sorted({i.bInterfaceNumber for i in interfaces})
        if intf >= len(numbers):
            raise IndexError(intf)
        return self._interface(dev, numbers[intf], alt)

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        desc = self.get_interface_descriptor(dev, intf, alt, config)
        if ep >= len(desc.endpoints):
            raise IndexError(ep)
        return desc.endpoints[ep]

    def open_device(self, dev):
        if self._alive(dev).denied:
            raise usb_error(errno.EACCES, "Access denied (insufficient permissions)")
        dev.opened += 1
        return dev

    def close_device(self, dev_handle):
        dev_handle.opened = max(0, dev_handle.opened - 1)

    def set_configuration(self, dev_handle, config_value):
        self._alive(dev_handle)

    def get_configuration(self, dev_handle):
        return self._alive(dev_handle).configuration.bConfigurationValue

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        self._alive(dev_handle)

    def claim_interface(self, dev_handle, intf):
        d = self._alive(dev_handle)
        if intf in d.kernel_driver:
            raise usb_error(errno.EBUSY, "Resource busy")
        d.claimed.add(intf)

    def release_interface(self, dev_handle, intf):
        dev_handle.claimed.discard(intf)

    def is_kernel_driver_active(self, dev_handle, intf):
        return intf in self._alive(dev_handle).kernel_driver

    def detach_kernel_driver(self, dev_handle, intf):
        self._alive(dev_handle).kernel_driver.discard(intf)

    def attach_kernel_driver(self, dev_handle, intf):
        self._alive(dev_handle).kernel_driver.add(intf)

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        d = self._alive(dev_handle)
        with d.lock:
            if bmRequestType & 0x80:                          # device to host: fill `data`
                if bmRequestType == 0x80 and bRequest == 0x06 and wValue >> 8 == 0x03:
                    got = d._string(wValue & 0xFF, len(data))
                else:
                    got = bytes(d.control_in(bmRequestType, bRequest, wValue, wIndex, len(data)))
                n = min(len(got), len(data))
                data[:n] = type(data)(data.typecode, got[:n]) if hasattr(data, "typecode") else got[:n]
                return n
            return d.control_out(bmRequestType, bRequest, wValue, wIndex, bytes(data))

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        d = self._alive(dev_handle)
        if ep in d.stalled:
            raise usb_error(errno.EPIPE, "Pipe error")
        got = bytes(d.bulk_in(ep, len(buff), timeout))
        n = min(len(got), len(buff))
        buff[:n] = type(buff)(buff.typecode, got[:n]) if hasattr(buff, "typecode") else got[:n]
        return n

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        d = self._alive(dev_handle)
        if ep in d.stalled:
            raise usb_error(errno.EPIPE, "Pipe error")
        return d.bulk_out(ep, bytes(data), timeout)

    def clear_halt(self, dev_handle, ep):
        self._alive(dev_handle).stalled.discard(ep)

    def reset_device(self, dev_handle):
        self._alive(dev_handle)

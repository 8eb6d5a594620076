# SPDX-License-Identifier: MIT
"""hal.serial: pyserial's URLs, and its failures translated into hal errors naming the port."""

from __future__ import annotations

import os
import socket

import pytest
import serial

from hal.errors import BadURL, DeviceError, DeviceNotFound, DeviceTimeout
from hal.serial import open_serial, port_error
from hal.servo import open_bus
from hal.servo.simulated import PtyServoDevice, SimBusConfig


def test_loop_url_is_a_loopback():
    port = open_serial("loop://", 1_000_000, timeout_s=0.1)
    try:
        port.write(b"\x84\x00\x70\x2e")
        assert port.read(4) == b"\x84\x00\x70\x2e"
        assert port.baudrate == 1_000_000
    finally:
        port.close()


def test_missing_port_is_device_not_found_with_a_one_line_message():
    with pytest.raises(DeviceNotFound) as info:
        open_serial("/dev/ttyUSB9", 57_600)
    assert str(info.value) == "serial port /dev/ttyUSB9: not found; plug the adapter in, or name the port it is on (ls /dev/serial/by-id)"
    assert isinstance(info.value.__cause__, serial.SerialException)
    assert isinstance(info.value, LookupError)


@pytest.mark.parametrize("url", ["nosuch://x", "loop://?logging=loud", ""])
def test_bad_url_is_bad_url(url):
    with pytest.raises(BadURL, match="serial port"):
        open_serial(url, 9600)


def test_a_file_that_is_not_a_tty():
    with pytest.raises(DeviceError, match="not a serial device"):
        open_serial("/etc/hostname" if os.path.exists("/etc/hostname") else "/etc/passwd", 9600)


def test_nothing_listening_on_a_socket_url():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    with pytest.raises(DeviceNotFound, match=f"socket://127.0.0.1:{free}: connection refused"):
        open_serial(f"socket://127.0.0.1:{free}", 9600)


def test_a_port_open_elsewhere_is_busy():
    with PtyServoDevice(SimBusConfig("dynamixel2", (1,))) as device:
        first = open_serial(device.port, 57_600)
        try:
            with pytest.raises(DeviceError, match=f"serial port {device.port}: busy"):
                open_serial(device.port, 57_600)
        finally:
            first.close()


def test_spy_url_dumps_the_traffic_to_a_file(tmp_path):
    log = tmp_path / "spy.txt"
    with PtyServoDevice(SimBusConfig("dynamixel2", (1,))) as device:
        with open_bus("dynamixel2", f"spy://{device.port}?file={log}", baudrate=1_000_000) as bus:
            assert bus.ping(1).model == "XL430-W250"
    text = log.read_text()
    assert "TX" in text and "FF FF FD 00 01 03 00 01" in text and "RX" in text


def test_port_error_translation():
    e = port_error("/dev/ttyUSB0", serial.SerialException("write failed: [Errno 5] Input/output error"), "write")
    assert isinstance(e, DeviceError)
    assert str(e) == ("serial port /dev/ttyUSB0: write failed ([Errno 5] Input/output error); "
                      "is the adapter still plugged in?")
    e = port_error("/dev/pts/3", serial.SerialException("device reports readiness to read but returned no data "
                                                        "(device disconnected or multiple access on port?)"), "read")
    assert str(e) == "serial port /dev/pts/3: read failed (the device disconnected); is the adapter still plugged in?"
    assert isinstance(port_error("p", serial.SerialTimeoutException("Write timeout"), "write"), DeviceTimeout)

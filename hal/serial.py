# SPDX-License-Identifier: MIT
"""Serial ports: pyserial's ``serial_for_url`` with blobcap's errors, nothing more.

    port = open_serial("/dev/ttyUSB0", 1_000_000, timeout_s=0.05)

What `open_serial` accepts is exactly what pyserial accepts (we invent no serial schemes):

==============================  ===========================================================
``/dev/ttyUSB0``, ``/dev/pts/7``  a device path (a USB adapter, or the simulated robot's
                                  pseudo-terminal, `hal.servo.simulated.PtyServoDevice.port`)
``loop://``                       an in-memory loopback: what you write, you read (tests)
``spy:///dev/ttyUSB0``            a device path whose traffic pyserial hex-dumps to stderr
                                  (``?file=PATH`` to a file); debugging the robot link
``socket://HOST:PORT``            raw TCP (a serial server, a robot simulator elsewhere)
``rfc2217://HOST:PORT``           a remote port through an RFC 2217 server (ser2net)
==============================  ===========================================================

`timeout_s` is the read timeout of each ``read()`` call (None blocks forever, 0 never blocks).
Failures are translated at this boundary, the original kept as ``__cause__``: a missing port is
`DeviceNotFound`, a port that cannot be opened (permission, busy, refused setting) `DeviceError`, a
malformed URL `BadURL`; each message is one line naming the port. `port_error` does the same for
failures of an opened port (the adapter unplugged mid-write), so every driver reports them alike.
"""

from __future__ import annotations

import errno
import logging

import serial

from hal.errors import BadURL, DeviceError, DeviceNotFound, DeviceTimeout, HalError

__all__ = ["open_serial", "port_error", "DEFAULT_TIMEOUT_S"]

logger = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 0.1

_FORMS = ("a device path (/dev/ttyUSB0) or a pyserial URL "
          "(loop://, spy:///dev/ttyUSB0, socket://HOST:PORT, rfc2217://HOST:PORT)")


def open_serial(url: str, baudrate: int = 115_200, *, timeout_s: float | None = DEFAULT_TIMEOUT_S,
                write_timeout_s: float | None = None, exclusive: bool = True) -> serial.SerialBase:
    """Open the serial port `url` names at `baudrate`, 8N1, and return the open pyserial port.

    `exclusive` takes an advisory lock on device paths so that a second program (a second relay,
    a terminal left open) cannot write to the same robot at the same time.

    Raises DeviceNotFound (no such port; nothing listening on a socket), DeviceError (permission,
    busy, a setting the device refuses), BadURL (a URL pyserial cannot parse).
    """
    if not isinstance(url, str) or not url:
        raise BadURL(f"bad serial port {url!r}: expected {_FORMS}")
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s, write_timeout=write_timeout_s,
                                     exclusive=exclusive)
    except (ValueError, KeyError) as exc:
        # pyserial raises ValueError for an unknown scheme or a bad setting, and KeyError for an
        # unknown option value in some handlers (loop://?logging=...).
        raise BadURL(f"bad serial port {url!r} at {baudrate} baud: {_text(exc)}; expected {_FORMS}") from exc
    except (serial.SerialException, OSError) as exc:
        raise _open_error(url, exc) from exc


def port_error(port: str, exc: BaseException, doing: str) -> HalError:
    """The hal error for a failure of the open port `port` while `doing` ("write", "read").

    A write timeout is `DeviceTimeout`; everything else (the device vanished, an I/O error) is
    `DeviceError`. Raise it ``from exc``.
    """
    if isinstance(exc, serial.SerialTimeoutException):
        return DeviceTimeout(f"serial port {port}: {doing} timed out; is the device still reading?")
    text = _text(exc)
    for prefix in ("write failed: ", "read failed: "):
        text = text.removeprefix(prefix)
    if "returned no data" in text:  # pyserial's words for a tty that hung up under us
        text = "the device disconnected"
    return DeviceError(f"serial port {port}: {doing} failed ({text}); is the adapter still plugged in?")


def _open_error(url: str, exc: BaseException) -> HalError:
    code = _errno(exc)
    if code == errno.ENOENT or code == errno.ENODEV or code == errno.ENXIO:
        return DeviceNotFound(f"serial port {url}: not found; plug the adapter in, or name the port it is on (ls /dev/serial/by-id)")
    if code == errno.ECONNREFUSED:
        return DeviceNotFound(f"serial port {url}: connection refused; is the server running, or is it another port?")
    if code in (errno.EACCES, errno.EPERM):
        return DeviceError(f"serial port {url}: permission denied; add your user to the dialout group "
                           f"(or a udev rule) and log in again")
    if code in (errno.EAGAIN, errno.EBUSY):
        return DeviceError(f"serial port {url}: busy; another program has it open (close it, or stop the "
                           f"other relay)")
    if code == errno.ENOTTY:
        return DeviceError(f"serial port {url}: not a serial device; give the adapter's /dev/tty* path")
    return DeviceError(f"serial port {url}: cannot open ({_text(exc)})")


def _errno(exc: BaseException) -> int | None:
    """The OS error number behind a pyserial exception, looking through its chain."""
    seen = 0
    while exc is not None and seen < 5:
        code = getattr(exc, "errno", None)
        if isinstance(code, int):
            return code
        if exc.args and isinstance(exc.args[0], int):
            return exc.args[0]
        # pyserial's "Could not configure port: (25, ...)" keeps the errno only in the text.
        text = str(exc)
        for num in (errno.ENOTTY, errno.EACCES):
            if f"({num}," in text or f"[Errno {num}]" in text:
                return num
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


def _text(exc: BaseException) -> str:
    """One line of an exception's text, without pyserial's repeated port names."""
    if len(exc.args) == 2 and isinstance(exc.args[0], int) and isinstance(exc.args[1], str):
        return f"[Errno {exc.args[0]}] {exc.args[1]}"  # termios.error and friends: (errno, text)
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text.strip("'\"")

# SPDX-License-Identifier: MIT
"""Servo buses: bytes to and from a robot's servos, one module per protocol. No angles here.

    bus = open_bus("dynamixel2", "/dev/ttyUSB0", baudrate=1_000_000, timeout_s=0.05)
    with bus:
        info = bus.ping(1)                     # ServoInfo(id=1, model="XM430-W210", ...)
        bus.set_torque([1, 2, 3], True)
        bus.write_goals({1: 2048, 2: 1024, 3: 3072})   # raw units, ONE packet
        bus.read_positions([1, 2, 3])          # {1: 2047, ...}, or None without feedback

===========  ===========================  ===========  ==========  ==========================
protocol     module                       goal unit    feedback    one-packet goal write
===========  ===========================  ===========  ==========  ==========================
dynamixel2   `hal.servo.dynamixel2`       pulse        measured    SYNC WRITE (116, 4 bytes)
dynamixel1   `hal.servo.dynamixel1`       unit (AX)    measured    SYNC WRITE (30, 2 bytes)
maestro      `hal.servo.maestro`          quarter-µs   commanded   Set Multiple Targets (Mini)
ssc32        `hal.servo.ssc32`            µs           commanded   one group-move line with T
===========  ===========================  ===========  ==========  ==========================

Every bus offers the `ServoBus` verbs. ``feedback`` says what `read_positions` can report:
"measured" (the encoder) or "commanded" (the controller knows only the pulse it outputs; then
`read_positions` returns None and `read_commanded` reports that pulse). ``torque`` says what
`set_torque` does: "register" (Torque Enable, both ways) or "pulses" (off stops the pulses, the
servo goes limp; on is a no-op: pulses resume with the next `write_goals`). `set_speed` sets the
protocol's own speed limit (Dynamixel Profile Velocity / Moving Speed, Maestro Set Speed, SSC-32
S), raw units. Units per radian and centre values for the retargeting layer are in
`hal.servo.units` (re-exported here). `hal.servo.simulated` is the simulated robot, on a pseudo-terminal.

`port` is a device path or pyserial URL (`hal.serial.open_serial`; the bus then owns and closes
it) or an already open pyserial port. Errors: `DeviceNotFound` (no port), `DeviceTimeout` (a servo
does not answer; the message names it), `ServoError` (it answered with an error), `DeviceError`
(the port failed), `WireError` (malformed reply), `ConfigError` (unknown protocol or option).
"""

from __future__ import annotations

import importlib
import inspect
import logging

import serial

from hal.errors import ConfigError
from hal.serial import open_serial
from hal.servo.bus import SerialServoBus, ServoBus, ServoError, ServoInfo
from hal.servo.units import (CENTER, DYNAMIXEL_MODELS, MODEL_KEYS, MODEL_UNITS, PROTOCOL_UNITS, UNITS_PER_RAD,
                             ServoUnits, units_for)

__all__ = ["PROTOCOLS", "BUSES", "DEFAULT_BAUDRATE", "open_bus", "ServoBus", "ServoInfo", "ServoError",
           "ServoUnits", "MODEL_UNITS", "PROTOCOL_UNITS", "UNITS_PER_RAD", "CENTER", "DYNAMIXEL_MODELS",
           "MODEL_KEYS", "units_for", "SerialServoBus"]

logger = logging.getLogger(__name__)

PROTOCOLS: tuple[str, ...] = ("dynamixel2", "dynamixel1", "maestro", "ssc32")

# protocol -> "module:Class", imported on first use.
BUSES: dict[str, str] = {
    "dynamixel2": "hal.servo.dynamixel2:Dynamixel2Bus",
    "dynamixel1": "hal.servo.dynamixel1:Dynamixel1Bus",
    "maestro": "hal.servo.maestro:MaestroBus",
    "ssc32": "hal.servo.ssc32:SSC32Bus",
}

# Factory settings: what a servo or controller speaks out of the box.
DEFAULT_BAUDRATE: dict[str, int] = {"dynamixel2": 57_600, "dynamixel1": 1_000_000, "maestro": 115_200,
                                    "ssc32": 9600}


def bus_class(protocol: str) -> type:
    """The bus class of `protocol`, or ConfigError listing the protocols."""
    if protocol not in BUSES:
        raise ConfigError(f"unknown servo protocol {protocol!r}; known: {', '.join(PROTOCOLS)}")
    module_name, _, cls_name = BUSES[protocol].partition(":")
    return getattr(importlib.import_module(module_name), cls_name)


def bus_options(protocol: str) -> list[str]:
    """The protocol-specific keyword options `open_bus` accepts for `protocol`."""
    params = inspect.signature(bus_class(protocol).__init__).parameters
    return [n for n in params if n not in ("self", "port", "timeout_s", "owns_port")]


def open_bus(protocol: str, port: str | serial.SerialBase, *, baudrate: int | None = None, timeout_s: float = 0.1,
             **options) -> ServoBus:
    """Open a servo bus of `protocol` (one of `PROTOCOLS`) on `port`.

    baudrate: for a port given by name (default: the protocol's factory setting,
    `DEFAULT_BAUDRATE`). timeout_s: how long a reply may take. options: per protocol —
    maestro ``device`` (Pololu protocol device number), ``crc``, ``mini``; ssc32 ``move_time_ms``.
    """
    cls = bus_class(protocol)
    allowed = bus_options(protocol)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ConfigError(f"servo protocol {protocol}: unknown option {', '.join(unknown)}; "
                          f"options: {', '.join(allowed) or 'none'}")
    if isinstance(port, str):
        opened = open_serial(port, baudrate or DEFAULT_BAUDRATE[protocol], timeout_s=min(timeout_s, 0.02))
        try:
            return cls(opened, timeout_s=timeout_s, owns_port=True, **options)
        except BaseException:
            opened.close()  # leave nothing half-open
            raise
    return cls(port, timeout_s=timeout_s, owns_port=False, **options)

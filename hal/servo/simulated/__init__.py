# SPDX-License-Identifier: MIT
"""The simulated robot: a servo bus that decodes each protocol strictly and moves its servos.

    device = PtyServoDevice(SimBusConfig("dynamixel2", ids=(1, 2, 3), speed_limit=2000.0))  # real time
    bus = open_bus("dynamixel2", device.port, baudrate=1_000_000)   # e.g. /dev/pts/7
    ...
    device.snapshot()    # {1: ServoState(id=1, goal=2048, present=2048, torque=False, ...), ...}
    device.close()       # the port vanishes, as when the adapter is unplugged

`ServoSim` is the device itself: `receive(bytes) -> bytes` takes what the host sent and returns
what the bus answers; `step(dt_s)` moves every servo with torque towards its goal, at most
``speed_limit`` raw units per second (the servo's physical maximum), further limited by the
protocol's own speed setting; or pass a `hal.clock.Clock` and it steps itself by the clock's time
before each packet and snapshot. `PtyServoDevice` runs a `ServoSim` on a pseudo-terminal
(``os.openpty``, raw mode, a daemon thread on the master side) and exposes ``port``, the slave
path pyserial opens like a USB adapter; `close` makes that path disappear.

Each protocol's device is its own module (`dynamixel1`, `dynamixel2`, `maestro`, `ssc32`, each
saying what its servos do, from the manuals); `common` holds the configuration and the joint
they share.

Every servo starts with torque off (Dynamixel Torque Enable 0; no pulses on the PWM boards)
unless ``torque=True``, and at ``initial`` (default: the protocol's centre). Acceleration
(Profile Acceleration, Maestro Set Acceleration), return delays and the bus watchdog are not
simulated.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import threading
import tty

from hal.clock import Clock, SystemClock
from hal.servo.simulated.common import (
    DEFAULT_SPEED_LIMIT,
    ServoState,
    SimBusConfig,
    SimStats,
)
from hal.servo.simulated.dynamixel1 import Dxl1Device
from hal.servo.simulated.dynamixel2 import Dxl2Device
from hal.servo.simulated.maestro import MaestroDevice
from hal.servo.simulated.ssc32 import SSC32_VERSION, Ssc32Device

__all__ = ["SimBusConfig", "ServoState", "SimStats", "ServoSim", "PtyServoDevice", "DEFAULT_SPEED_LIMIT",
           "SSC32_VERSION"]

logger = logging.getLogger(__name__)

_DEVICES = {"dynamixel2": Dxl2Device, "dynamixel1": Dxl1Device, "maestro": MaestroDevice,
            "ssc32": Ssc32Device}


class ServoSim:
    """A simulated servo bus: bytes in, bytes out, servos that move.

    Thread-safe: `receive` (the port's reader), `step` and `snapshot` (a display) may be called from
    different threads. With a `clock`, time advances by the clock; without, only by `step`.
    """

    def __init__(self, config: SimBusConfig, *, clock: Clock | None = None) -> None:
        self.config = config
        self.protocol = config.protocol
        self.ids = config.ids
        self.stats = SimStats()
        self._device = _DEVICES[config.protocol](config, self.stats)
        self._lock = threading.Lock()
        self.clock = clock
        self._t_ns = clock.now_ns() if clock is not None else 0
        self.time_s = 0.0  # simulated time stepped so far

    def _advance(self) -> None:
        if self.clock is not None:
            now = self.clock.now_ns()
            if now > self._t_ns:
                self._step((now - self._t_ns) / 1e9)
            self._t_ns = max(self._t_ns, now)

    def _step(self, dt_s: float) -> None:
        self._device.step(dt_s)
        self.time_s += dt_s

    def receive(self, data: bytes) -> bytes:
        """Feed bytes the host wrote; return the bytes the bus answers (possibly none)."""
        with self._lock:
            self._advance()
            self.stats.bytes_in += len(data)
            return self._device.receive(bytes(data))

    def step(self, dt_s: float) -> None:
        """Move every powered servo for `dt_s` seconds."""
        if dt_s < 0:
            raise ValueError(f"dt_s={dt_s} must be >= 0")
        with self._lock:
            self._step(dt_s)

    def snapshot(self) -> dict[int, ServoState]:
        """Per servo id: goal, present, torque, moving, errors."""
        with self._lock:
            self._advance()
            return self._device.states()

    def set_hardware_error(self, servo_id: int, bits: int) -> None:
        """Dynamixel only: latch a hardware error (as an overload would); statuses carry the alert."""
        if not hasattr(self._device, "set_hardware_error"):
            raise ValueError(f"{self.protocol} servos have no hardware error status")
        with self._lock:
            self._device.set_hardware_error(servo_id, bits)


class PtyServoDevice:
    """A `ServoSim` behind a pseudo-terminal: ``port`` is the path to open with pyserial.

    Give it a `SimBusConfig` (it builds the `ServoSim`, driven by `clock`: real time,
    `hal.clock.SystemClock`, unless told otherwise) or a ready `ServoSim` (its own clock, or
    `step` only). The baud rate the host sets is
    accepted and ignored, as a pty does. `close` stops the reader and closes the master side:
    the slave path disappears and the host's next read or write fails, as with an unplugged
    adapter.
    """

    def __init__(self, sim: ServoSim | SimBusConfig, *, clock: Clock | None = None) -> None:
        self.sim = sim if isinstance(sim, ServoSim) else ServoSim(sim, clock=clock or SystemClock())
        self._master, self._slave = os.openpty()
        try:
            # Raw: no echo of our replies back to us, no CR/LF translation, no line discipline.
            tty.setraw(self._slave)
            self.port = os.ttyname(self._slave)
            self._wake_r, self._wake_w = os.pipe()
        except BaseException:
            os.close(self._master)
            os.close(self._slave)
            raise
        self._stop = threading.Event()
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name=f"servo-sim {self.port}", daemon=True)
        self._thread.start()
        logger.info("simulated %s bus with servos %s on %s", self.sim.protocol, list(self.sim.ids), self.port)

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
                if self._master not in ready:
                    continue
                data = os.read(self._master, 4096)
            except OSError as exc:
                if exc.errno == errno.EIO:  # nobody has the slave open: wait for the next opener
                    self._stop.wait(0.01)
                    continue
                if self._stop.is_set():
                    return
                raise
            if not data:
                continue
            try:
                reply = self.sim.receive(data)
            except Exception:  # a bug in the sim must not kill the port the host is testing with
                self.errors += 1
                logger.exception("servo sim on %s failed on %d bytes", self.port, len(data))
                continue
            view = memoryview(reply)
            while view and not self._stop.is_set():
                try:
                    n = os.write(self._master, view)
                except OSError as exc:
                    logger.debug("servo sim on %s: reply dropped: %s", self.port, exc)
                    break
                view = view[n:]

    def snapshot(self) -> dict[int, ServoState]:
        return self.sim.snapshot()

    def step(self, dt_s: float) -> None:
        self.sim.step(dt_s)

    def close(self) -> None:
        """Stop and make the port vanish. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        logger.info("simulated bus on %s closed", self.port)

    def __enter__(self) -> "PtyServoDevice":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"<PtyServoDevice {self.sim.protocol} {list(self.sim.ids)} on {self.port} ({state})>"

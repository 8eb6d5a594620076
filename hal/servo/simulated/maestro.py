# SPDX-License-Identifier: MIT
"""The simulated Pololu Maestro: one `MaestroDevice`, a channel per servo.

What its servos do (what the real devices do, from the manuals):

Compact, Pololu (device number, default 12) and Mini SSC framings, optional CRC-7.
A bad CRC latches bit 3, a malformed packet bit 4 (Get Errors reads and clears them);
like the real board, any error sends every channel "home" (``home_mode``: "off" =
pulses stop, the factory default; "home" = the initial position; "ignore"). Targets
are clamped to ``pulse_range`` (default 992–2000 µs, the factory range); Set Speed
limits the ramp; target 0 stops the pulses. Get Position answers the output pulse
(0 when off). Set Multiple Targets only with more than 6 channels (Mini).
"""

from __future__ import annotations

import logging

from hal.servo import maestro as mae
from hal.servo.simulated.common import Joint, ServoState, SimBusConfig, SimStats

__all__ = ["MaestroDevice"]

logger = logging.getLogger(__name__)


class MaestroDevice:
    def __init__(self, config: SimBusConfig, stats: SimStats) -> None:
        self.config = config
        self.stats = stats
        self.parser = mae.Parser(crc=config.crc, device_number=config.device_number, mini=config.channels > 6)
        self.lo, self.hi = config.pulse_range or (3968, 8000)
        self.joints = {i: Joint(config.initial_of(i), config.speed_of(i), config.torque) for i in config.ids}
        self.speed = {i: 0 for i in config.ids}
        self.errors = 0

    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        for item in self.parser.feed(data):
            if isinstance(item, mae.ParseError):
                if item.kind == "crc":
                    self.stats.bad_checksum += 1
                else:
                    self.stats.protocol_errors += 1
                logger.debug("maestro sim: %s", item.detail)
                self._error(item.bit)
                continue
            self.stats.packets += 1
            out += self._handle(item)
        if out:
            self.stats.replies += 1
        return bytes(out)

    def _error(self, bit: int) -> None:
        """Latch the error and send the channels home, as the Maestro does on any error."""
        self.errors |= bit
        self._go_home()

    def _go_home(self) -> None:
        mode = self.config.home_mode
        for i, j in self.joints.items():
            if mode == "off":
                j.torque = False
            elif mode == "home":
                self._target(i, self.config.initial_of(i))

    def _target(self, channel: int, target_qus: int) -> None:
        j = self.joints.get(channel)
        if j is None:
            return  # a channel with nothing plugged in
        if target_qus == 0:
            j.torque = False
            return
        target = max(self.lo, min(self.hi, target_qus))
        if not j.torque:
            # Pulses start at the target at once: the servo gets there at its own top speed.
            j.torque = True
            j.rate = j.limit
        else:
            s = self.speed[channel]
            j.rate = min(j.limit, s * mae.SPEED_QUS_PER_S) if s else j.limit
        j.goal = float(target)

    def _channel_ok(self, channel: int) -> bool:
        if channel < self.config.channels:
            return True
        self.stats.protocol_errors += 1
        self._error(mae.SERIAL_PROTOCOL_ERROR)
        return False

    def _handle(self, c: mae.Command) -> bytes:
        d = c.data
        if c.command == mae.SET_TARGET:
            if self._channel_ok(d[0]):
                self._target(d[0], d[1] | d[2] << 7)
        elif c.command == mae.SET_MULTIPLE_TARGETS:
            count, first = d[0], d[1]
            if self._channel_ok(first + count - 1):
                for k in range(count):
                    self._target(first + k, d[2 + 2 * k] | d[3 + 2 * k] << 7)
        elif c.command == mae.SET_SPEED:
            if self._channel_ok(d[0]) and d[0] in self.speed:
                self.speed[d[0]] = d[1] | d[2] << 7
                j = self.joints[d[0]]
                s = self.speed[d[0]]
                j.rate = min(j.limit, s * mae.SPEED_QUS_PER_S) if s else j.limit
        elif c.command == mae.GET_POSITION:
            if self._channel_ok(d[0]):
                j = self.joints.get(d[0])
                return mae.encode_position(round(j.present) if j is not None and j.torque else 0)
        elif c.command == mae.GET_MOVING_STATE:
            return bytes([1 if any(j.moving for j in self.joints.values()) else 0])
        elif c.command == mae.GET_ERRORS:
            bits, self.errors = self.errors, 0
            return bits.to_bytes(2, "little")
        elif c.command == mae.GO_HOME:
            self._go_home()
        elif c.command == mae.MINI_SSC:
            channel, target8 = d[0], d[1]
            if self._channel_ok(channel):
                self._target(channel, round(mae.mini_ssc_us(target8) * 4))
        elif c.command == mae.GET_SCRIPT_STATUS:
            return b"\x01"  # no script running
        # SET_ACCELERATION, SET_PWM and the script commands are accepted and not simulated.
        return b""

    def step(self, dt_s: float) -> None:
        for j in self.joints.values():
            j.step(dt_s)

    def states(self) -> dict[int, ServoState]:
        names = tuple(mae.error_names(self.errors))
        return {i: ServoState(i, round(j.goal), round(j.present), j.torque, j.moving, names)
                for i, j in self.joints.items()}

# SPDX-License-Identifier: MIT
"""The simulated Lynxmotion SSC-32: one `Ssc32Device`, a channel per servo.

What its servos do (what the real devices do, from the manuals):

One line per CR, ESC cancels; no checksum, so a corrupted digit is obeyed; a line
that does not parse is ignored. Group moves honour T and S together (all finish
together, none faster than its S); a channel's first move after power-up ignores S
and T (full speed); P0 stops its pulses; QP answers pulse/10, Q ``.``/``+``, VER.
"""

from __future__ import annotations

import logging

from hal.errors import WireError
from hal.servo import ssc32
from hal.servo.simulated.common import Joint, ServoState, SimBusConfig, SimStats

__all__ = ["Ssc32Device", "SSC32_VERSION"]

logger = logging.getLogger(__name__)


SSC32_VERSION = b"SSC32-V2.50USB"  # what VER answers


class Ssc32Device:
    def __init__(self, config: SimBusConfig, stats: SimStats) -> None:
        self.config = config
        self.stats = stats
        self.lo, self.hi = config.pulse_range or (ssc32.MIN_PULSE_US, ssc32.MAX_PULSE_US)
        self.joints = {i: Joint(config.initial_of(i), config.speed_of(i), config.torque) for i in config.ids}
        self.commanded = {i: config.torque for i in config.ids}  # has the channel had a command?
        self.offset = {i: 0 for i in config.ids}
        self.line = bytearray()

    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        for b in data:
            if b == ssc32.ESC:
                self.line.clear()
            elif b == 0x0D:
                line, self.line = bytes(self.line), bytearray()
                if line.strip(b" \t\n"):
                    out += self._line(line)
            else:
                self.line.append(b)
                if len(self.line) > 4096:  # a line that never ends: the controller's buffer overflows
                    self.line.clear()
                    self.stats.protocol_errors += 1
        return bytes(out)

    def _line(self, line: bytes) -> bytes:
        try:
            commands = ssc32.parse_line(line)
        except WireError as exc:
            self.stats.protocol_errors += 1
            logger.debug("ssc32 sim: ignored a line: %s", exc)
            return b""
        self.stats.packets += 1
        out = bytearray()
        for c in commands:
            if isinstance(c, ssc32.GroupMove):
                self._move(c)
            elif isinstance(c, ssc32.QueryPulse):
                out += ssc32.encode_pulses([self._pulse(ch) for ch in c.channels])
            elif isinstance(c, ssc32.QueryMovement):
                out += ssc32.MOVING if any(j.moving for j in self.joints.values()) else ssc32.DONE
            elif isinstance(c, ssc32.Stop):
                j = self.joints.get(c.channel)
                if j is not None:
                    j.goal = j.present
            elif isinstance(c, ssc32.Version):
                out += SSC32_VERSION + b"\r"
        if out:
            self.stats.replies += 1
        return bytes(out)

    def _pulse(self, channel: int) -> int:
        j = self.joints.get(channel)
        return round(j.present) if j is not None and j.torque else 0

    def _move(self, group: ssc32.GroupMove) -> None:
        plan = []
        for mv in group.moves:
            j = self.joints.get(mv.channel)
            if j is None:
                continue
            if mv.offset_us is not None:
                self.offset[mv.channel] = max(-100, min(100, mv.offset_us))
            if mv.pulse_us is None:
                continue
            if mv.pulse_us == 0:
                j.torque = False
                continue
            target = max(self.lo, min(self.hi, mv.pulse_us)) + self.offset[mv.channel]
            first = not self.commanded[mv.channel] or not j.torque
            plan.append((mv, j, float(target), first))
        # All servos of a group start and end together; the move takes at least T and no servo
        # exceeds its S. A channel's first command jumps (the controller does not know where it is).
        duration = (group.time_ms or 0) / 1000.0
        for mv, j, target, first in plan:
            if mv.speed and not first:
                duration = max(duration, abs(target - j.present) / mv.speed)
        for mv, j, target, first in plan:
            self.commanded[mv.channel] = True
            j.torque = True
            if first or duration <= 0:
                j.rate = j.limit
            else:
                j.rate = abs(target - j.present) / duration or j.limit
            j.goal = target

    def step(self, dt_s: float) -> None:
        for j in self.joints.values():
            j.step(dt_s)

    def states(self) -> dict[int, ServoState]:
        return {i: ServoState(i, round(j.goal), round(j.present), j.torque, j.moving)
                for i, j in self.joints.items()}

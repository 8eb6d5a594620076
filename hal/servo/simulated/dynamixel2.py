# SPDX-License-Identifier: MIT
"""The simulated Dynamixel Protocol 2.0 bus: X-series servos behind one `Dxl2Device`.

What its servos do (what the real devices do, from the manuals):

X-series control table (model number, firmware, ID, limits, Torque Enable 64,
Status Return Level 68, Hardware Error Status 70, Profile Velocity 112, Goal
Position 116, Moving 122, Present Velocity 128, Present Position 132; indirect
addresses 168–251 as plain memory). PING, READ, WRITE, REG WRITE, ACTION, FACTORY
RESET, REBOOT, CLEAR, SYNC READ/WRITE, BULK READ/WRITE; broadcast PING answered by
every servo in id order, other broadcasts silently. A packet addressed to a servo
whose CRC fails gets a status with error 3 (CRC error) (at Status Return Level 2, the
default) and is not executed; the bytes are rescanned for a header. Unknown instruction → 2; a bad parameter count → 5; goal
outside the Min/Max Position Limit → 6 (not applied); writing a read-only or EEPROM
address while torque is on → 7. Profile Velocity (0.229 rpm units) limits the speed;
Drive Mode bit 2 makes it a move time in ms. Torque off: the servo does not move.
"""

from __future__ import annotations

import math

from hal.servo import dynamixel2 as dxl2
from hal.servo.simulated.common import Joint, ServoState, SimBusConfig, SimStats

__all__ = ["Dxl2Device"]


_DXL2_PULSES_PER_S = dxl2.PROFILE_VELOCITY_RPM * 4096 / 60   # one Profile Velocity unit
_X_TABLE_SIZE = 252
_X_RO = set(range(0, 7)) | {69, 70} | set(range(71, 76)) | set(range(120, 168))
_X_EEPROM = set(range(7, 64))


class Dxl2Servo:
    def __init__(self, servo_id: int, config: SimBusConfig) -> None:
        self.config = config
        self.joint = Joint(config.initial_of(servo_id), config.speed_of(servo_id), False)
        self.factory(servo_id, keep_id=False)
        self.last_error = 0
        self.registered: tuple[int, bytes] | None = None
        if config.torque:
            self.mem[dxl2.ADDR_TORQUE_ENABLE] = 1
            self.joint.torque = True

    def factory(self, servo_id: int, keep_id: bool = True, keep_baud: bool = True) -> None:
        old = getattr(self, "mem", None)
        m = bytearray(_X_TABLE_SIZE)
        m[0:2] = (self.config.model_number() or 1060).to_bytes(2, "little")
        m[6] = 45                           # firmware version
        m[7] = old[7] if (old and keep_id) else servo_id
        m[8] = old[8] if (old and keep_baud) else 1
        m[9] = 250                          # return delay, 2 µs units
        m[11] = 3                           # position control mode
        m[13] = 2                           # protocol 2.0
        m[24:28] = (10).to_bytes(4, "little")     # moving threshold
        m[31] = 72
        m[32:34] = (140).to_bytes(2, "little")
        m[34:36] = (60).to_bytes(2, "little")
        m[36:38] = (885).to_bytes(2, "little")
        m[44:48] = (265).to_bytes(4, "little")
        m[48:52] = (4095).to_bytes(4, "little")
        m[52:56] = (0).to_bytes(4, "little")
        m[63] = 0x34
        m[68] = 2                           # Status Return Level: all
        m[144:146] = (120).to_bytes(2, "little")  # 12.0 V
        m[146] = 30                         # °C
        # At power-up Goal Position holds the present position, so enabling torque holds still.
        m[116:120] = (round(self.joint.present) & 0xFFFFFFFF).to_bytes(4, "little")
        self.mem = m
        self.joint.torque = False
        self.joint.goal = self.joint.present
        self._sync_out()

    @property
    def id(self) -> int:
        return self.mem[dxl2.ADDR_ID]

    def _i32(self, address: int) -> int:
        return int.from_bytes(self.mem[address:address + 4], "little", signed=True)

    def status_byte(self, error: int) -> int:
        return error | (dxl2.ALERT if self.mem[dxl2.ADDR_HARDWARE_ERROR_STATUS] else 0)

    def check_write(self, address: int, data: bytes) -> int:
        """The error number writing `data` at `address` would get (0: fine)."""
        if not data or address + len(data) > _X_TABLE_SIZE:
            return dxl2.ACCESS_ERROR
        span = range(address, address + len(data))
        if any(a in _X_RO for a in span):
            return dxl2.ACCESS_ERROR
        if self.mem[dxl2.ADDR_TORQUE_ENABLE] and any(a in _X_EEPROM for a in span):
            return dxl2.ACCESS_ERROR
        new = bytearray(self.mem)
        new[address:address + len(data)] = data
        if dxl2.ADDR_TORQUE_ENABLE in span and new[dxl2.ADDR_TORQUE_ENABLE] > 1:
            return dxl2.DATA_RANGE_ERROR
        if dxl2.ADDR_STATUS_RETURN_LEVEL in span and new[dxl2.ADDR_STATUS_RETURN_LEVEL] > 2:
            return dxl2.DATA_RANGE_ERROR
        if dxl2.ADDR_ID in span and new[dxl2.ADDR_ID] > dxl2.MAX_ID:
            return dxl2.DATA_RANGE_ERROR
        if any(a in span for a in range(dxl2.ADDR_GOAL_POSITION, dxl2.ADDR_GOAL_POSITION + 4)):
            goal = int.from_bytes(new[116:120], "little", signed=True)
            mode = new[dxl2.ADDR_OPERATING_MODE]
            if mode == 3:  # position mode: the Min/Max Position Limit registers
                lo = int.from_bytes(new[52:56], "little", signed=True)
                hi = int.from_bytes(new[48:52], "little", signed=True)
            else:          # extended position modes
                lo, hi = -1_048_575, 1_048_575
            if not lo <= goal <= hi:
                return dxl2.DATA_LIMIT_ERROR
        return 0

    def write(self, address: int, data: bytes) -> int:
        error = self.check_write(address, data)
        if error:
            return error
        self.mem[address:address + len(data)] = data
        self._sync_in(goal_written=address < 120 and address + len(data) > 116)
        return 0

    def _sync_in(self, goal_written: bool) -> None:
        """Registers → the joint."""
        j = self.joint
        j.torque = bool(self.mem[dxl2.ADDR_TORQUE_ENABLE])
        if self.mem[dxl2.ADDR_OPERATING_MODE] in (3, 4, 5):
            j.goal = float(self._i32(dxl2.ADDR_GOAL_POSITION))
        pv = int.from_bytes(self.mem[112:116], "little")
        if self.mem[dxl2.ADDR_DRIVE_MODE] & 0x04:  # time-based profile: pv is the move time, ms
            if goal_written and pv:
                j.rate = abs(j.goal - j.present) / (pv / 1000.0) or j.limit
            elif not pv:
                j.rate = j.limit
        else:
            j.rate = min(j.limit, pv * _DXL2_PULSES_PER_S) if pv else j.limit
        self._sync_out()

    def _sync_out(self) -> None:
        """The joint → registers."""
        j = self.joint
        present = round(j.present)
        self.mem[132:136] = (present & 0xFFFFFFFF).to_bytes(4, "little")
        self.mem[dxl2.ADDR_MOVING] = 1 if j.moving else 0
        velocity = round(math.copysign(min(j.rate, j.limit), j.goal - j.present) / _DXL2_PULSES_PER_S) \
            if j.moving else 0
        self.mem[128:132] = (velocity & 0xFFFFFFFF).to_bytes(4, "little")

    def errors(self) -> tuple[str, ...]:
        names = [dxl2.ERROR_NAMES[self.last_error]] if self.last_error in dxl2.ERROR_NAMES else []
        names += dxl2.hardware_error_names(self.mem[dxl2.ADDR_HARDWARE_ERROR_STATUS])
        return tuple(names)


class Dxl2Device:
    def __init__(self, config: SimBusConfig, stats: SimStats) -> None:
        self.config = config
        self.stats = stats
        self.servos = [Dxl2Servo(i, config) for i in config.ids]
        self.deframer = dxl2.Deframer()

    def by_id(self, servo_id: int) -> Dxl2Servo | None:
        for s in self.servos:
            if s.id == servo_id:
                return s
        return None

    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        before = self.deframer.dropped
        for item in self.deframer.feed(data):
            if isinstance(item, dxl2.BadFrame):
                self.stats.bad_checksum += 1
                servo = self.by_id(item.id)
                # The servo read a header with its id and a length, then the CRC did not match:
                # it answers "CRC error" and does nothing (a broadcast has no one to answer).
                if servo is not None and servo.mem[dxl2.ADDR_STATUS_RETURN_LEVEL] == 2:
                    servo.last_error = dxl2.CRC_ERROR
                    out += self._status(servo, dxl2.CRC_ERROR)
                continue
            if item.is_status:
                continue  # another device's reply on the bus
            self.stats.packets += 1
            out += self._handle(item)
        self.stats.dropped_bytes += self.deframer.dropped - before
        return bytes(out)

    def _status(self, servo: Dxl2Servo, error: int, data: bytes = b"") -> bytes:
        self.stats.replies += 1
        return dxl2.encode_status(servo.id, servo.status_byte(error), data)

    def _reply(self, servo: Dxl2Servo, instruction: int, error: int, data: bytes = b"") -> bytes:
        servo.last_error = error
        level = servo.mem[dxl2.ADDR_STATUS_RETURN_LEVEL]
        if instruction == dxl2.PING or (instruction in (dxl2.READ, dxl2.SYNC_READ, dxl2.BULK_READ) and level >= 1) \
                or level >= 2:
            return self._status(servo, error, data)
        return b""

    def _handle(self, p: dxl2.Packet) -> bytes:
        ins, prm = p.instruction, p.params
        if ins in (dxl2.SYNC_READ, dxl2.SYNC_WRITE, dxl2.BULK_READ, dxl2.BULK_WRITE):
            return self._multi(p)
        targets = self.servos if p.id == dxl2.BROADCAST_ID else [s for s in [self.by_id(p.id)] if s]
        out = bytearray()
        for servo in sorted(targets, key=lambda s: s.id):
            error, data = self._single(servo, ins, prm)
            if p.id != dxl2.BROADCAST_ID or ins == dxl2.PING:
                out += self._reply(servo, ins, error, data)
            else:
                servo.last_error = error
            if ins == dxl2.REBOOT and not error:
                servo.mem[dxl2.ADDR_HARDWARE_ERROR_STATUS] = 0
                servo.mem[dxl2.ADDR_TORQUE_ENABLE] = 0
                servo.mem[116:120] = servo.mem[132:136]
                servo._sync_in(goal_written=True)
            elif ins == dxl2.FACTORY_RESET and not error:
                servo.factory(servo.id, keep_id=prm[:1] != b"\xff", keep_baud=prm[:1] == b"\x02")
        return bytes(out)

    def _single(self, servo: Dxl2Servo, ins: int, prm: bytes) -> tuple[int, bytes]:
        if ins == dxl2.PING:
            return 0, bytes(servo.mem[0:2]) + bytes([servo.mem[dxl2.ADDR_FIRMWARE_VERSION]])
        if ins == dxl2.READ:
            if len(prm) != 4:
                return dxl2.DATA_LENGTH_ERROR, b""
            address, length = prm[0] | prm[1] << 8, prm[2] | prm[3] << 8
            if address + length > _X_TABLE_SIZE or length == 0:
                return dxl2.ACCESS_ERROR, b""
            return 0, bytes(servo.mem[address:address + length])
        if ins in (dxl2.WRITE, dxl2.REG_WRITE):
            if len(prm) < 3:
                return dxl2.DATA_LENGTH_ERROR, b""
            address, data = prm[0] | prm[1] << 8, prm[2:]
            if ins == dxl2.WRITE:
                return servo.write(address, data), b""
            error = servo.check_write(address, data)
            if not error:
                servo.registered = (address, data)
                servo.mem[dxl2.ADDR_REGISTERED_INSTRUCTION] = 1
            return error, b""
        if ins == dxl2.ACTION:
            if servo.registered is None:
                return 0, b""
            address, data = servo.registered
            servo.registered = None
            servo.mem[dxl2.ADDR_REGISTERED_INSTRUCTION] = 0
            return servo.write(address, data), b""
        if ins == dxl2.FACTORY_RESET:
            return (0 if prm in (b"\x01", b"\x02", b"\xff") else dxl2.DATA_RANGE_ERROR), b""
        if ins == dxl2.REBOOT:
            return (0 if not prm else dxl2.DATA_LENGTH_ERROR), b""
        if ins == dxl2.CLEAR:
            return (0 if prm == b"\x01\x44\x58\x4c\x22" else dxl2.DATA_RANGE_ERROR), b""
        self.stats.protocol_errors += 1
        return dxl2.INSTRUCTION_ERROR, b""

    def _multi(self, p: dxl2.Packet) -> bytes:
        """SYNC/BULK READ/WRITE: only ever broadcast; each listed servo acts (and answers) in turn."""
        ins, prm = p.instruction, p.params
        if p.id != dxl2.BROADCAST_ID:
            servo = self.by_id(p.id)
            return self._reply(servo, ins, dxl2.INSTRUCTION_ERROR) if servo else b""
        out = bytearray()
        if ins in (dxl2.SYNC_READ, dxl2.SYNC_WRITE):
            if len(prm) < 4:
                self.stats.protocol_errors += 1
                return b""
            address, length = prm[0] | prm[1] << 8, prm[2] | prm[3] << 8
            if ins == dxl2.SYNC_READ:
                for servo_id in prm[4:]:
                    servo = self.by_id(servo_id)
                    if servo is not None:
                        error, data = self._single(servo, dxl2.READ, prm[:4])
                        out += self._reply(servo, dxl2.SYNC_READ, error, data)
                return bytes(out)
            body = prm[4:]
            if length == 0 or len(body) % (length + 1):
                self.stats.protocol_errors += 1  # no one can tell which bytes are whose: ignored
                return b""
            for k in range(0, len(body), length + 1):
                servo = self.by_id(body[k])
                if servo is not None:
                    servo.last_error = servo.write(address, body[k + 1:k + 1 + length])
            return b""
        pos = 0
        while pos < len(prm):
            if ins == dxl2.BULK_READ:
                if pos + 5 > len(prm):
                    self.stats.protocol_errors += 1
                    break
                servo = self.by_id(prm[pos])
                if servo is not None:
                    error, data = self._single(servo, dxl2.READ, prm[pos + 1:pos + 5])
                    out += self._reply(servo, dxl2.BULK_READ, error, data)
                pos += 5
            else:
                if pos + 5 > len(prm):
                    self.stats.protocol_errors += 1
                    break
                address, length = prm[pos + 1] | prm[pos + 2] << 8, prm[pos + 3] | prm[pos + 4] << 8
                servo = self.by_id(prm[pos])
                if servo is not None:
                    servo.last_error = servo.write(address, prm[pos + 5:pos + 5 + length])
                pos += 5 + length
        return bytes(out)

    def step(self, dt_s: float) -> None:
        for s in self.servos:
            s.joint.step(dt_s)
            s._sync_out()

    def states(self) -> dict[int, ServoState]:
        return {s.id: ServoState(s.id, s._i32(dxl2.ADDR_GOAL_POSITION), round(s.joint.present), s.joint.torque,
                                 s.joint.moving, s.errors()) for s in self.servos}

    def set_hardware_error(self, servo_id: int, bits: int) -> None:
        servo = self.by_id(servo_id)
        if servo is None:
            raise KeyError(f"no servo {servo_id} on the simulated bus")
        servo.mem[dxl2.ADDR_HARDWARE_ERROR_STATUS] = bits
        if bits & servo.mem[63]:  # a Shutdown condition turns torque off
            servo.mem[dxl2.ADDR_TORQUE_ENABLE] = 0
            servo._sync_in(goal_written=False)

# SPDX-License-Identifier: MIT
"""The simulated Dynamixel Protocol 1.0 bus: AX-12A servos behind one `Dxl1Device`.

What its servos do (what the real devices do, from the manuals):

AX-12A table (model 12, CW/CCW Angle Limit 6/8, Torque Enable 24, Goal 30, Moving
Speed 32, Present Position 36, Moving 46). A bad checksum to a servo gets a status with
the checksum bit (0x10) (at Status Return Level 2); unknown instruction or ACTION without REG WRITE → 0x40; goal
outside the angle limits → 0x02 (not applied); read-only or out-of-table → 0x08.
"""

from __future__ import annotations

from hal.servo import dynamixel1 as dxl1
from hal.servo.simulated.common import Joint, ServoState, SimBusConfig, SimStats

__all__ = ["Dxl1Device"]


_DXL1_UNITS_PER_S = dxl1.MOVING_SPEED_RPM * 6 / (300 / 1023)  # one Moving Speed unit
_AX_TABLE_SIZE = 50
_AX_RO = {0, 1, 2} | set(range(36, 47))  # model, firmware; present values, registered, moving
_AX_RW_RAM = set(range(24, 36)) | {47, 48, 49}


class Dxl1Servo:
    def __init__(self, servo_id: int, config: SimBusConfig) -> None:
        self.config = config
        self.joint = Joint(config.initial_of(servo_id), config.speed_of(servo_id), False)
        self.last_error = 0
        self.hardware = 0
        self.registered: tuple[int, bytes] | None = None
        self.factory(servo_id)
        if config.torque:
            self.mem[dxl1.ADDR_TORQUE_ENABLE] = 1
            self.joint.torque = True

    def factory(self, servo_id: int) -> None:
        m = bytearray(_AX_TABLE_SIZE)
        m[0:2] = (self.config.model_number() or 12).to_bytes(2, "little")
        m[2] = 24
        m[3] = servo_id
        m[4] = 1
        m[5] = 250
        m[8:10] = (1023).to_bytes(2, "little")
        m[11] = 70
        m[12] = 60
        m[13] = 140
        m[14:16] = (1023).to_bytes(2, "little")
        m[16] = 2
        m[17] = 36
        m[18] = 36
        m[26], m[27], m[28], m[29] = 1, 1, 32, 32
        m[34:36] = (1023).to_bytes(2, "little")
        m[42] = 120
        m[43] = 30
        m[48] = 32
        self.mem = m
        self.joint.torque = False
        self.joint.goal = self.joint.present
        self.mem[30:32] = (round(self.joint.present) & 0xFFFF).to_bytes(2, "little")
        self._sync_out()

    @property
    def id(self) -> int:
        return self.mem[dxl1.ADDR_ID]

    def _u16(self, address: int) -> int:
        return self.mem[address] | self.mem[address + 1] << 8

    def check_write(self, address: int, data: bytes) -> int:
        if not data or address + len(data) > _AX_TABLE_SIZE:
            return dxl1.RANGE_ERROR
        span = range(address, address + len(data))
        if any(a in _AX_RO for a in span):
            return dxl1.RANGE_ERROR
        new = bytearray(self.mem)
        new[address:address + len(data)] = data
        if any(a in span for a in (30, 31)):
            goal = new[30] | new[31] << 8
            cw, ccw = new[6] | new[7] << 8, new[8] | new[9] << 8
            if goal > 1023:
                return dxl1.RANGE_ERROR
            if (cw or ccw) and not cw <= goal <= ccw:
                return dxl1.ANGLE_LIMIT_ERROR
        if dxl1.ADDR_TORQUE_ENABLE in span and new[dxl1.ADDR_TORQUE_ENABLE] > 1:
            return dxl1.RANGE_ERROR
        if dxl1.ADDR_ID in span and new[dxl1.ADDR_ID] > dxl1.MAX_ID:
            return dxl1.RANGE_ERROR
        return 0

    def write(self, address: int, data: bytes) -> int:
        error = self.check_write(address, data)
        if not error:
            self.mem[address:address + len(data)] = data
            self._sync_in()
        return error

    def _sync_in(self) -> None:
        j = self.joint
        j.torque = bool(self.mem[dxl1.ADDR_TORQUE_ENABLE])
        j.goal = float(self._u16(dxl1.ADDR_GOAL_POSITION))
        speed = self._u16(dxl1.ADDR_MOVING_SPEED) & 0x3FF
        j.rate = min(j.limit, speed * _DXL1_UNITS_PER_S) if speed else j.limit
        self._sync_out()

    def _sync_out(self) -> None:
        j = self.joint
        self.mem[36:38] = (max(0, min(1023, round(j.present)))).to_bytes(2, "little")
        self.mem[dxl1.ADDR_MOVING] = 1 if j.moving else 0

    def errors(self) -> tuple[str, ...]:
        return tuple(dxl1.error_names(self.last_error | self.hardware))


class Dxl1Device:
    def __init__(self, config: SimBusConfig, stats: SimStats) -> None:
        self.config = config
        self.stats = stats
        self.servos = [Dxl1Servo(i, config) for i in config.ids]
        self.deframer = dxl1.Deframer()
        # Our own replies are never fed back, but another servo's status would parse as an
        # instruction; Protocol 1.0 cannot tell them apart (nor can a real AX-12).

    def by_id(self, servo_id: int) -> Dxl1Servo | None:
        for s in self.servos:
            if s.id == servo_id:
                return s
        return None

    def _status(self, servo: Dxl1Servo, error: int, data: bytes = b"") -> bytes:
        self.stats.replies += 1
        servo.last_error = error
        return dxl1.encode_status(servo.id, error | servo.hardware, data)

    def receive(self, data: bytes) -> bytes:
        out = bytearray()
        before = self.deframer.dropped
        for item in self.deframer.feed(data):
            if isinstance(item, dxl1.BadFrame):
                self.stats.bad_checksum += 1
                servo = self.by_id(item.id)
                if servo is not None and servo.mem[dxl1.ADDR_STATUS_RETURN_LEVEL] == 2:
                    out += self._status(servo, dxl1.CHECKSUM_ERROR)
                continue
            self.stats.packets += 1
            out += self._handle(item)
        self.stats.dropped_bytes += self.deframer.dropped - before
        return bytes(out)

    def _reply(self, servo: Dxl1Servo, ins: int, error: int, data: bytes = b"") -> bytes:
        level = servo.mem[dxl1.ADDR_STATUS_RETURN_LEVEL]
        if ins == dxl1.PING or (ins == dxl1.READ and level >= 1) or level >= 2:
            return self._status(servo, error, data)
        servo.last_error = error
        return b""

    def _handle(self, p: dxl1.Packet) -> bytes:
        ins, prm = p.instruction, p.params
        if ins == dxl1.SYNC_WRITE:
            if p.id != dxl1.BROADCAST_ID or len(prm) < 2 or prm[1] == 0 or (len(prm) - 2) % (prm[1] + 1):
                self.stats.protocol_errors += 1
                return b""
            address, length = prm[0], prm[1]
            for k in range(2, len(prm), length + 1):
                servo = self.by_id(prm[k])
                if servo is not None:
                    servo.last_error = servo.write(address, prm[k + 1:k + 1 + length])
            return b""
        targets = self.servos if p.id == dxl1.BROADCAST_ID else [s for s in [self.by_id(p.id)] if s]
        out = bytearray()
        for servo in targets:
            error, data = self._single(servo, ins, prm)
            if p.id != dxl1.BROADCAST_ID:
                out += self._reply(servo, ins, error, data)
            else:
                servo.last_error = error
        return bytes(out)

    def _single(self, servo: Dxl1Servo, ins: int, prm: bytes) -> tuple[int, bytes]:
        if ins == dxl1.PING:
            return 0, b""
        if ins == dxl1.READ:
            if len(prm) != 2 or prm[1] == 0 or prm[0] + prm[1] > _AX_TABLE_SIZE:
                return dxl1.RANGE_ERROR, b""
            return 0, bytes(servo.mem[prm[0]:prm[0] + prm[1]])
        if ins == dxl1.WRITE:
            if len(prm) < 2:
                return dxl1.RANGE_ERROR, b""
            return servo.write(prm[0], prm[1:]), b""
        if ins == dxl1.REG_WRITE:
            if len(prm) < 2:
                return dxl1.RANGE_ERROR, b""
            error = servo.check_write(prm[0], prm[1:])
            if not error:
                servo.registered = (prm[0], prm[1:])
                servo.mem[dxl1.ADDR_REGISTERED] = 1
            return error, b""
        if ins == dxl1.ACTION:
            if servo.registered is None:
                return dxl1.INSTRUCTION_ERROR, b""
            address, data = servo.registered
            servo.registered = None
            servo.mem[dxl1.ADDR_REGISTERED] = 0
            return servo.write(address, data), b""
        if ins == dxl1.FACTORY_RESET:
            servo.factory(1)
            return 0, b""
        self.stats.protocol_errors += 1
        return dxl1.INSTRUCTION_ERROR, b""

    def step(self, dt_s: float) -> None:
        for s in self.servos:
            s.joint.step(dt_s)
            s._sync_out()

    def states(self) -> dict[int, ServoState]:
        return {s.id: ServoState(s.id, s._u16(dxl1.ADDR_GOAL_POSITION), round(s.joint.present), s.joint.torque,
                                 s.joint.moving, s.errors()) for s in self.servos}

    def set_hardware_error(self, servo_id: int, bits: int) -> None:
        servo = self.by_id(servo_id)
        if servo is None:
            raise KeyError(f"no servo {servo_id} on the simulated bus")
        servo.hardware = bits & ~dxl1.COMMAND_ERRORS
        if servo.hardware & servo.mem[18]:  # Alarm Shutdown
            servo.mem[dxl1.ADDR_TORQUE_ENABLE] = 0
            servo._sync_in()

# SPDX-License-Identifier: MIT
"""The simulated robot, over a real pseudo-terminal opened by pyserial like a USB adapter: pings,
motion at the speed limit under a controlled clock, each protocol's reaction to corrupted bytes,
torque, and the port vanishing."""

from __future__ import annotations

import contextlib
import os
import time

import pytest

from hal.clock import FakeClock
from hal.errors import ConfigError, DeviceError, DeviceNotFound, DeviceTimeout
from hal.serial import open_serial
from hal.servo import PROTOCOLS, ServoBus, ServoError, open_bus
from hal.servo import dynamixel1 as dxl1
from hal.servo import dynamixel2 as dxl2
from hal.servo import maestro as mae
from hal.servo.simulated import PtyServoDevice, ServoSim, SimBusConfig

CENTRE = {"dynamixel2": 2048, "dynamixel1": 512, "maestro": 6000, "ssc32": 1500}
IDS = {"dynamixel2": (1, 2, 3), "dynamixel1": (1, 2, 4), "maestro": (0, 1, 2), "ssc32": (0, 5, 31)}
MS = 1_000_000


@pytest.fixture
def clock():
    return FakeClock()


@pytest.fixture
def rig(clock):
    """rig(protocol, **config) -> (device, bus); both closed after the test."""
    opened = []

    def make(protocol, ids=None, *, bus_options=None, **config):
        device = PtyServoDevice(SimBusConfig(protocol, ids or IDS[protocol], **config), clock=clock)
        opened.append(device)
        # A generous reply timeout: the machine may be busy; only silent servos ever wait it out.
        bus = open_bus(protocol, device.port, baudrate=1_000_000, timeout_s=2.0, **(bus_options or {}))
        opened.append(bus)
        return device, bus

    yield make
    for thing in reversed(opened):
        thing.close()


def positions(bus, ids):
    """What the bus can tell about where the servos are (measured, or the output pulse)."""
    got = bus.read_positions(ids)
    return got if got is not None else bus.read_commanded(ids)


def settle(bus, ids):
    """A round trip: everything written before has been decoded by the sim when this returns."""
    positions(bus, ids)


def raw_exchange(port, data, expect):
    """Write `data`, read `expect` bytes (0: check that nothing comes within 0.1 s)."""
    port.reset_input_buffer()
    port.write(data)
    deadline = time.monotonic() + (2.0 if expect else 0.1)
    got = b""
    while time.monotonic() < deadline and (not expect or len(got) < expect):
        got += port.read(256)
    return got


@contextlib.contextmanager
def short_timeout(bus, timeout_s=0.05):
    """For requests that must go unanswered: don't wait the generous timeout out."""
    saved, bus.timeout_s = bus.timeout_s, timeout_s
    try:
        yield
    finally:
        bus.timeout_s = saved


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_ping_each_id(rig, protocol):
    device, bus = rig(protocol)
    assert isinstance(bus, ServoBus) and bus.protocol == protocol
    for i in IDS[protocol]:
        info = bus.ping(i)
        assert info.id == i and info.protocol == protocol
    if protocol == "dynamixel2":
        assert (info.model_number, info.model, info.firmware) == (1060, "XL430-W250", 45)
    elif protocol == "dynamixel1":
        assert (info.model_number, info.model) == (12, "AX-12A")
    assert device.port.startswith("/dev/pts/")


@pytest.mark.parametrize("protocol", ["dynamixel2", "dynamixel1"])
def test_a_silent_servo_is_a_timeout_naming_it(rig, protocol):
    device, bus = rig(protocol)
    with short_timeout(bus), pytest.raises(DeviceTimeout, match=f"servo 9 on {device.port} \\({protocol}\\): "
                                                               f"no answer to ping within 50 ms"):
        bus.ping(9)
    bus.ping(1)  # the bus is fine afterwards


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_goals_approach_at_the_speed_limit(rig, clock, protocol):
    ids = IDS[protocol]
    c = CENTRE[protocol]
    device, bus = rig(protocol, speed_limit=1000.0)
    bus.set_torque(ids, True)
    goals = {ids[0]: c + 400, ids[1]: c - 200, ids[2]: c}
    bus.write_goals(goals)
    settle(bus, ids)
    clock.advance(100 * MS)
    assert positions(bus, ids) == {ids[0]: c + 100, ids[1]: c - 100, ids[2]: c}
    snap = device.snapshot()
    assert snap[ids[0]].goal == c + 400 and snap[ids[0]].moving and snap[ids[0]].torque
    assert not snap[ids[2]].moving
    clock.advance(150 * MS)
    assert positions(bus, ids) == {ids[0]: c + 250, ids[1]: c - 200, ids[2]: c}
    clock.advance(500 * MS)
    assert positions(bus, ids) == goals
    assert not any(s.moving for s in device.snapshot().values())


def test_explicit_steps_without_a_clock():
    sim = ServoSim(SimBusConfig("dynamixel2", (1,), speed_limit=500.0, torque=True))
    assert dxl2.decode_status(sim.receive(dxl2.goal_position(1, 2548))).error == 0
    sim.step(0.5)
    assert sim.snapshot()[1].present == 2298
    sim.step(10)
    assert sim.snapshot()[1].present == 2548 and sim.time_s == 10.5
    reply = dxl2.decode_status(sim.receive(dxl2.read(1, dxl2.ADDR_PRESENT_POSITION, 4)))
    assert int.from_bytes(reply.data, "little", signed=True) == 2548


def test_dynamixel_profile_velocity_and_time_based_profile(rig, clock):
    device, bus = rig("dynamixel2", (1, 2), speed_limit=3000.0)
    bus.set_speed({1: 64})                       # 64 × 0.229 rpm = 1000.5 pulses/s
    bus.write(2, dxl2.ADDR_DRIVE_MODE, b"\x04")  # time-based profile (EEPROM: torque still off)
    bus.set_speed({2: 500})                      # ... Profile Velocity = the move time, 500 ms
    bus.set_torque([1, 2], True)
    bus.write_goals({1: 3048, 2: 2048 + 250})
    settle(bus, [1, 2])
    clock.advance(200 * MS)
    got = bus.read_positions([1, 2])
    assert abs(got[1] - (2048 + 200)) <= 1 and got[2] == 2048 + 100
    clock.advance(300 * MS)
    assert bus.read_positions([2]) == {2: 2298}


def test_maestro_set_speed_and_pulse_range(rig, clock):
    device, bus = rig("maestro", speed_limit=20_000.0)
    bus.write_goals({0: 6000, 1: 6000, 2: 9000})  # pulses start: servos jump to the targets
    settle(bus, [0])
    clock.advance(1000 * MS)
    assert bus.read_commanded([0, 1, 2]) == {0: 6000, 1: 6000, 2: 8000}  # clamped to 2000 µs
    bus.set_speed({0: 5})                            # 5 × 0.25 µs / 10 ms = 500 quarter-µs/s
    bus.write_goals({0: 7000, 1: 7000})
    settle(bus, [0])
    clock.advance(200 * MS)
    assert bus.read_commanded([0, 1]) == {0: 6100, 1: 7000}
    assert bus.is_moving()


def test_ssc32_group_move_with_s_and_t_and_the_first_move_jump(rig, clock):
    device, bus = rig("ssc32", (0, 1), speed_limit=10_000.0, bus_options={"move_time_ms": 1000})
    bus.write_goals({0: 1500, 1: 1500})   # first command: T ignored, full speed
    settle(bus, [0])
    clock.advance(50 * MS)
    assert bus.read_commanded([0, 1]) == {0: 1500, 1: 1500}
    bus.write_goals({0: 1700, 1: 1600})   # T1000: both finish together
    settle(bus, [0])
    clock.advance(500 * MS)
    assert bus.read_commanded([0, 1]) == {0: 1600, 1: 1550}
    assert bus.is_moving()
    clock.advance(500 * MS)
    assert bus.read_commanded([0, 1]) == {0: 1700, 1: 1600}
    assert not bus.is_moving()
    bus.set_speed({0: 100})               # S100 on channel 0 stretches the group to 2 s
    bus.write_goals({0: 1900, 1: 1700})
    settle(bus, [0])
    clock.advance(1000 * MS)
    assert bus.read_commanded([0, 1]) == {0: 1800, 1: 1650}
    assert bus.version() == "SSC32-V2.50USB"


def test_dynamixel2_crc_error_gets_a_crc_error_status_and_is_not_executed(rig, clock):
    device, bus = rig("dynamixel2", torque=True)
    port = open_serial(device.port, 1_000_000, timeout_s=0.02, exclusive=False)
    try:
        bad = bytearray(dxl2.goal_position(1, 3000))
        bad[-2] ^= 0x5A
        reply = raw_exchange(port, bytes(bad), 11)
        status = dxl2.decode_status(reply)
        assert (status.id, status.error_number, status.error_name) == (1, 3, "CRC error")
        assert device.snapshot()[1].goal == 2048 and "CRC error" in device.snapshot()[1].errors
        bad = bytearray(dxl2.torque_enable(dxl2.BROADCAST_ID, False))
        bad[-1] ^= 0x01
        assert raw_exchange(port, bytes(bad), 0) == b""   # broadcast: nobody answers
        assert device.snapshot()[1].torque
        # Garbage, then a good packet: the servo resynchronises on the header.
        reply = raw_exchange(port, b"\x00\xff\xff\x13\xff\xff\xfd\xfd" + dxl2.ping(2), 14)
        assert dxl2.decode_status(reply).id == 2
        assert device.sim.stats.bad_checksum == 2
    finally:
        port.close()
    assert bus.ping(1).id == 1


def test_dynamixel1_checksum_error_sets_the_checksum_bit(rig):
    device, bus = rig("dynamixel1")
    port = open_serial(device.port, 1_000_000, timeout_s=0.02, exclusive=False)
    try:
        bad = bytearray(dxl1.goal_position(1, 700))
        bad[-1] ^= 0x01
        status = dxl1.decode_status(raw_exchange(port, bytes(bad), 6))
        assert status.id == 1 and status.error == dxl1.CHECKSUM_ERROR
        assert status.error_names == ["checksum error"]
        assert device.snapshot()[1].goal == 512
        # ACTION without a REG WRITE is an instruction error.
        status = dxl1.decode_status(raw_exchange(port, dxl1.action(1), 6))
        assert status.error_names == ["instruction error"]
    finally:
        port.close()


def test_maestro_latches_crc_and_protocol_errors(rig, clock):
    device, bus = rig("maestro", crc=True, bus_options={"crc": True})
    bus.write_goals({0: 6000, 1: 6000})
    assert bus.read_commanded([0, 1]) == {0: 6000, 1: 6000}
    assert bus.get_errors() == 0
    bad = bytearray(mae.with_crc(mae.set_target(0, 7000)))
    bad[-1] ^= 0x01
    bus._send(bytes(bad))                 # a corrupted packet: the Maestro stays silent
    errors = bus.get_errors()
    assert errors == mae.SERIAL_CRC_ERROR and mae.error_names(errors) == ["serial CRC error"]
    assert bus.get_errors() == 0          # Get Errors clears the register
    snap = device.snapshot()
    assert snap[0].goal == 6000 and not snap[0].torque  # ignored; the error sent the servos home (off)
    assert bus.read_commanded([0]) == {0: 0}
    bus._send(b"\x05")                    # a data byte where a command was due
    assert mae.error_names(bus.get_errors()) == ["serial protocol error"]


def test_maestro_micro_rejects_set_multiple_targets_and_home_mode(rig, clock):
    device, bus = rig("maestro", (0, 1), channels=6, home_mode="home", torque=True)
    bus._send(mae.set_multiple_targets(0, [7000, 7000]))
    assert mae.error_names(bus.get_errors()) == ["serial protocol error"]
    micro = open_bus("maestro", bus._serial, mini=False)
    micro.write_goals({0: 7000, 1: 5000})
    assert bus.read_commanded([0, 1]) == {0: 6000, 1: 6000}
    clock.advance(1000 * MS)
    assert bus.read_commanded([0, 1]) == {0: 7000, 1: 5000}
    bus.go_home()                         # home_mode="home": back to the initial positions
    settle(bus, [0])
    clock.advance(1000 * MS)
    assert bus.read_commanded([0, 1]) == {0: 6000, 1: 6000}
    bus._send(mae.mini_ssc(1, 254))       # Mini SSC: 254 = neutral + 476.25 µs
    settle(bus, [0])
    clock.advance(1000 * MS)
    assert bus.read_commanded([1]) == {1: 7905}


def test_ssc32_has_no_checksum_so_a_corrupted_digit_is_obeyed(rig, clock):
    device, bus = rig("ssc32", (0,), torque=True, bus_options={"move_time_ms": None})
    bus._send(b"#0P1300\r")               # meant 1800: the SSC-32 cannot tell
    settle(bus, [0])
    assert device.snapshot()[0].goal == 1300
    bus._send(b"#0P18X0\r")               # unreadable: the line is ignored
    settle(bus, [0])
    assert device.snapshot()[0].goal == 1300 and device.sim.stats.protocol_errors == 1
    bus._send(b"#0P2000\x1b\r")           # ESC cancels the line
    settle(bus, [0])
    assert device.snapshot()[0].goal == 1300


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_torque_off_stops_motion(rig, clock, protocol):
    ids = IDS[protocol]
    c = CENTRE[protocol]
    device, bus = rig(protocol, speed_limit=1000.0, torque=True)
    bus.write_goals({ids[0]: c + 300})
    settle(bus, ids)
    clock.advance(100 * MS)
    settle(bus, ids)
    bus.set_torque([ids[0]], False)
    settle(bus, ids)
    clock.advance(1000 * MS)
    state = device.snapshot()[ids[0]]
    assert state.present == c + 100 and not state.torque and not state.moving
    if bus.feedback == "measured":
        assert bus.read_positions([ids[0]]) == {ids[0]: c + 100}
    else:
        assert bus.read_commanded([ids[0]]) == {ids[0]: 0}  # no pulses
    if bus.torque == "register":
        bus.set_torque([ids[0]], True)   # the goal register kept its value: it moves on
        settle(bus, ids)
        clock.advance(100 * MS)
        assert bus.read_positions([ids[0]]) == {ids[0]: c + 200}


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_the_port_vanishing_is_a_device_error_naming_it(rig, protocol):
    device, bus = rig(protocol)
    ids = IDS[protocol]
    bus.ping(ids[0])
    device.close()
    assert not os.path.exists(device.port)
    with pytest.raises(DeviceError, match=f"serial port {device.port}: write failed"):
        bus.write_goals({ids[0]: CENTRE[protocol]})
    with pytest.raises(DeviceError, match=f"serial port {device.port}"):
        bus.ping(ids[0])
    if not os.path.exists(device.port):  # (another test may have been given the same pts number)
        with pytest.raises(DeviceNotFound, match=f"serial port {device.port}: not found"):
            open_serial(device.port, 57_600)


def test_dynamixel2_protocol_details(rig, clock):
    device, bus = rig("dynamixel2", (1, 2, 3))
    assert [i.id for i in bus.broadcast_ping(timeout_s=0.2)] == [1, 2, 3]
    # Byte stuffing both ways: the write's params and the read's status contain FF FF FD.
    bus.write(1, 224, b"\xff\xff\xfd")
    assert bus.read(1, 224, 3) == b"\xff\xff\xfd"
    with pytest.raises(ServoError, match="servo 1 on .*: data limit error in reply to write"):
        bus.write(1, dxl2.ADDR_GOAL_POSITION, dxl2.value_bytes(5000, 4))
    bus.set_torque([1], True)
    assert bus.read(1, dxl2.ADDR_TORQUE_ENABLE, 1) == b"\x01"
    with pytest.raises(ServoError, match="access error"):
        bus.write(1, dxl2.ADDR_OPERATING_MODE, b"\x04")   # EEPROM while torque is on
    with pytest.raises(ServoError, match="access error"):
        bus.write(1, dxl2.ADDR_PRESENT_POSITION, b"\x00\x00\x00\x00")
    # REG WRITE waits for ACTION.
    bus.reg_write(1, dxl2.ADDR_GOAL_POSITION, dxl2.value_bytes(2148, 4))
    assert bus.read_commanded([1]) == {1: 2048}
    bus.action()
    assert bus.read_commanded([1]) == {1: 2148}
    # A sync read names the servo that does not answer.
    with short_timeout(bus), pytest.raises(DeviceTimeout, match="servo 9 on"):
        bus.read_positions([1, 9])
    # Status Return Level 1: reads answer, writes do not.
    bus.sync_write(dxl2.ADDR_STATUS_RETURN_LEVEL, 1, {2: b"\x01"})
    with short_timeout(bus), pytest.raises(DeviceTimeout):
        bus.write(2, dxl2.ADDR_LED, b"\x01")
    assert bus.read(2, dxl2.ADDR_LED, 1) == b"\x01"


def test_dynamixel2_hardware_alert(rig, clock):
    device, bus = rig("dynamixel2", (1,), torque=True)
    device.sim.set_hardware_error(1, 0x20)       # overload: a Shutdown condition
    info = bus.ping(1)
    assert info.alert and "Hardware Error Status" in bus.alerts[1]
    assert bus.hardware_errors(1) == ["overload"]
    state = device.snapshot()[1]
    assert not state.torque and "overload" in state.errors
    bus.reboot(1)
    assert not bus.ping(1).alert and device.snapshot()[1].errors == ()


def test_dynamixel1_angle_limit(rig):
    device, bus = rig("dynamixel1", (1,))
    bus.write(1, dxl1.ADDR_CW_ANGLE_LIMIT, dxl1.u16(200) + dxl1.u16(800))
    with pytest.raises(ServoError, match="angle limit error"):
        bus.write(1, dxl1.ADDR_GOAL_POSITION, dxl1.u16(900))
    bus.write(1, dxl1.ADDR_GOAL_POSITION, dxl1.u16(700))
    assert bus.read_commanded([1]) == {1: 700}


def test_open_bus_rejects_unknown_protocols_and_options(rig):
    with pytest.raises(ConfigError, match="unknown servo protocol 'feetech'; known: dynamixel2, dynamixel1"):
        open_bus("feetech", "loop://")
    with pytest.raises(ConfigError, match="unknown option crc; options: none"):
        open_bus("dynamixel2", "loop://", crc=True)
    with pytest.raises(DeviceNotFound):
        open_bus("maestro", "/dev/ttyUSB9")


def test_sim_config_is_validated():
    with pytest.raises(ValueError, match="ids must be 0..31"):
        SimBusConfig("ssc32", (32,))
    with pytest.raises(ValueError, match="speed_limit of servo 1"):
        SimBusConfig("dynamixel2", (1,), speed_limit={1: -5.0})
    with pytest.raises(ValueError, match="not on the bus"):
        SimBusConfig("dynamixel2", (1,), initial={2: 100})
    with pytest.raises(ValueError, match="unknown Dynamixel model"):
        SimBusConfig("dynamixel2", (1,), model="XQ999")
    cfg = SimBusConfig("dynamixel2", (3, 1, 1), initial={1: 1000}, model="XM430-W210")
    assert cfg.ids == (1, 3) and cfg.initial_of(1) == 1000 and cfg.initial_of(3) == 2048
    assert ServoSim(cfg).snapshot()[1].present == 1000
    assert dxl2.decode_status(ServoSim(cfg).receive(dxl2.ping(1))).data == bytes([0x06, 0x04, 45])


def test_each_protocol_device_is_its_own_module_and_the_old_name_is_gone():
    """Issue 13: one module per simulated protocol under `hal.servo.simulated`; `hal.sim` (the
    world) is the only module named `sim`."""
    import importlib

    import hal.servo.simulated as simulated

    devices = {"dynamixel1": "Dxl1Device", "dynamixel2": "Dxl2Device", "maestro": "MaestroDevice",
               "ssc32": "Ssc32Device"}
    for protocol, name in devices.items():
        module = importlib.import_module(f"hal.servo.simulated.{protocol}")
        assert getattr(module, name) is simulated._DEVICES[protocol]
    assert set(simulated._DEVICES) == set(PROTOCOLS)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("hal.servo.sim")

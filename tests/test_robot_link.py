# SPDX-License-Identifier: MIT
"""host.robot.link: the link's tick on a fake bus (FakeClock), faults, dry run, e-stop plumbing."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

import numpy as np
import pytest

from helpers import REPO, wait_until
from hal.clock import FakeClock
from hal.errors import DeviceError, DeviceNotFound
from host.robot.retarget import SafetyState, load_profile
from host.robot.link import (
    ControlServer,
    DryRunPort,
    RobotLink,
    dry_run_bus,
    estop_on_signal,
    open_robot_bus,
    send_control,
    speed_units,
)
from robot_helpers import FakeBus, arm_pose, pose_frame

OP3 = load_profile(REPO / "deploy" / "robots" / "op3-xm430.toml")
RC17 = load_profile(REPO / "deploy" / "robots" / "rc17-maestro.toml")
MS = 1_000_000
TICK = 20 * MS


class Rig:
    """A link on a FakeBus, stepped by hand on a FakeClock at 50 Hz."""

    def __init__(self, profile=OP3, bus=None, opener=None, **kw):
        self.clock = FakeClock(10_000 * MS)
        self.bus = bus or FakeBus()
        self.opened = 0

        def open_():
            self.opened += 1
            return self.bus

        self.link = RobotLink(profile, opener or open_, clock=self.clock, port="fake://", **kw)
        self.index = 0

    def pose(self, pose=None, valid=True):
        self.index += 1
        self.link.submit(pose_frame(self.index, self.clock.now_ns(), pose, valid))

    def run(self, seconds, pose=None, feed=True):
        cmds = []
        for _ in range(round(seconds * 50)):
            self.clock.advance(TICK)
            if feed:
                self.pose(pose)
            cmds.append(self.link.step(self.clock.now_ns()))
        return cmds


def test_startup_reads_back_holds_there_then_ramps():
    bus = FakeBus(positions={i: 2048 + 300 for i in OP3.ids})
    r = Rig(bus=bus)
    r.run(0.02, feed=False)
    kinds = [c[0] for c in bus.calls]
    # ping every servo → read back → goal = where it is → speed limits → torque on, in that order.
    assert kinds[:20] == ["ping"] * 20
    assert kinds[20:24] == ["read", "goals", "speed", "torque"]
    assert bus.goals()[0] == {i: 2048 + 300 for i in OP3.ids}
    assert bus.torque_calls() == [("torque", OP3.ids, True)]
    assert r.link.governor.state is SafetyState.HOLD
    r.run(6.0, pose=arm_pose(60))
    assert r.link.governor.state is SafetyState.ENGAGED
    goals = np.array([[g[i] for i in OP3.ids] for g in bus.goals()])
    step_deg = np.degrees(np.abs(np.diff(goals, axis=0)) / OP3.units_per_rad).max(axis=1)
    assert step_deg[:100].max() <= 30 * 0.02 + 0.1      # ramp speed, plus a unit of rounding
    pitch = OP3.index("r_sho_pitch")
    assert np.degrees(OP3.from_units(goals[-1])[pitch]) == pytest.approx(-60, abs=3)   # sign −1
    st = r.link.state()
    assert st["link"] == "connected" and st["safety"] == "engaged" and st["commands"] == len(bus.goals()) - 1
    assert st["servos"]["r_sho_pitch"]["id"] == 1 and st["errors"] == 0 and st["torque"] == "on"


def test_maestro_starts_from_the_safe_pose():
    bus = FakeBus(protocol="maestro", feedback="commanded", torque="pulses")
    r = Rig(profile=RC17, bus=bus)
    r.run(0.1, feed=False)
    assert ("read", tuple(RC17.ids)) not in bus.calls
    safe = dict(zip(RC17.ids, (int(u) for u in RC17.to_units(RC17.safe_rad))))
    assert all(g == safe for g in bus.goals())
    speeds = [c[1] for c in bus.calls if c[0] == "speed"][0]
    # 120 °/s at 1000 µs per 90° is 1333 µs/s = 5333 quarter-µs/s = 54 Maestro units (100 q-µs/s each).
    assert speeds[RC17.ids[RC17.index("r_sho_pitch")]] == 54


def test_speed_units():
    assert speed_units("dynamixel2", np.radians([180.0]), np.array([651.9]))[0] == 132   # 30 rpm / 0.229
    assert speed_units("ssc32", np.radians([90.0]), np.array([1000 / (np.pi / 2)]))[0] == 1000
    assert speed_units("nothing", np.radians([90.0]), np.array([1.0])) is None


def test_a_silent_servo_is_reported_by_id(caplog):
    bus = FakeBus(silent={7})
    r = Rig(bus=bus)
    with caplog.at_level(logging.WARNING):
        r.run(0.1, feed=False)
    st = r.link.state()
    assert st["missing_ids"] == [7] and st["silent_ids"] == [7] and st["link"] == "connected"
    assert "servo 7" in caplog.text
    # It starts answering: the next health read notices.
    bus.silent.clear()
    r.run(1.1, feed=False)
    assert r.link.state()["silent_ids"] == []
    # Another stops answering mid-run: named in the report.
    bus.silent.add(12)
    r.run(1.1, feed=False)
    st = r.link.state()
    assert st["silent_ids"] == [12] and "servo 12" in st["last_error"] and st["errors"] == 1


def test_no_servo_answers_is_a_fault_with_backoff():
    bus = FakeBus(silent=set(OP3.ids))
    r = Rig(bus=bus)
    r.run(0.02, feed=False)
    st = r.link.state()
    assert st["link"] == "connecting" and "no servo" in st["last_error"] and "ids 1, 2, 3" in st["last_error"]
    assert bus.closed


def test_write_failure_reconnects_with_backoff_and_capture_goes_on():
    bus = FakeBus()
    attempts = []
    fail = {"open": False}

    def opener():
        attempts.append(r.clock.now_ns())
        if fail["open"]:
            raise DeviceNotFound("serial port /dev/pts/99: not found; plug the adapter in, or name the port it is on (ls /dev/serial/by-id)")
        bus.fail_writes = False
        return bus

    r = Rig(bus=bus, opener=opener)
    r.run(2.0, pose=arm_pose(30))
    bus.fail_writes, fail["open"] = True, True        # the pty closes under us
    t_fault = r.clock.now_ns() + TICK
    r.run(8.0, pose=arm_pose(30))                      # poses keep coming: submit never fails
    st = r.link.state()
    assert st["link"] == "reconnecting" and "not found" in st["last_error"] and st["errors"] >= 3
    assert r.link.governor.state is SafetyState.DISARMED
    gaps = np.diff([t_fault] + attempts[1:]) / 1e9
    assert gaps[0] == pytest.approx(0.5, abs=0.03) and gaps[1] == pytest.approx(1.0, abs=0.03)
    assert gaps[2] == pytest.approx(2.0, abs=0.03) and gaps[3] == pytest.approx(4.0, abs=0.03)
    fail["open"] = False                               # the device is back (next try: 5 s after the last)
    r.run(10.0, pose=arm_pose(30))
    st = r.link.state()
    assert st["link"] == "connected" and st["reconnects"] == 1
    assert r.link.governor.state is SafetyState.ENGAGED   # re-armed from the read-back, ramped back in


def test_estop_survives_a_reconnect():
    bus = FakeBus()
    r = Rig(bus=bus)
    r.run(1.0, pose=arm_pose(30))
    r.link.estop()
    r.run(0.1)
    assert r.link.governor.state is SafetyState.ESTOP
    bus.fail_writes = True
    r.run(0.1)
    bus.fail_writes = False
    r.run(1.0)
    assert r.link.governor.state is SafetyState.ESTOP and r.link.state()["estop"]
    r.link.release()
    r.run(0.1)
    assert r.link.governor.state in (SafetyState.HOLD, SafetyState.RAMPING)


def test_untracked_poses_do_not_feed_the_watchdog():
    r = Rig()
    r.run(3.0, pose=arm_pose(30))
    assert r.link.governor.state is SafetyState.ENGAGED
    for _ in range(30):          # hands held by fusion, not seen: not fresh
        r.clock.advance(TICK)
        r.pose(arm_pose(30), valid=False)
        r.link.step(r.clock.now_ns())
    assert r.link.governor.state is SafetyState.HOLD


def test_close_never_drops_torque_and_shutdown_parks_first():
    bus = FakeBus()
    r = Rig(bus=bus)
    r.run(4.0, pose=arm_pose(80))
    r.link.close()
    assert [c for c in bus.torque_calls() if c[2] is False] == []
    bus2 = FakeBus()
    r2 = Rig(bus=bus2)
    r2.run(4.0, pose=arm_pose(80))
    r2.link.request_shutdown(torque_off=True)
    cmds = r2.run(15.0, feed=False)
    off = [k for k, c in enumerate(bus2.calls) if c[:1] == ("torque",) and c[2] is False]
    assert len(off) == 1
    last_goal = [c for c in bus2.calls[:off[0]] if c[0] == "goals"][-1][1]
    safe = dict(zip(OP3.ids, (int(u) for u in OP3.to_units(OP3.safe_rad))))
    assert max(abs(last_goal[i] - safe[i]) for i in OP3.ids) <= 12   # within settle_deg (1° = 11 pulses)
    assert r2.link.parked.is_set() and r2.link.state()["torque"] == "off"
    assert SafetyState.PARKING in [c.state for c in cmds if c is not None]


def test_dry_run_opens_nothing_and_logs_hex(monkeypatch):
    import serial

    def refuse(*a, **k):
        raise AssertionError("a dry run opened a port")

    monkeypatch.setattr(serial, "serial_for_url", refuse)
    monkeypatch.setattr(serial, "Serial", refuse)
    lines: list[str] = []
    bus = dry_run_bus(OP3, log=lines.append)
    r = Rig(bus=bus, dry_run=True)
    r.run(0.2, pose=arm_pose(30))
    assert r.link.state()["link"] == "dry-run"
    assert isinstance(bus.dry_port, DryRunPort) and len(bus.dry_port.sent) >= 10
    sync = [ln for ln in lines if ln.split(": ", 1)[1].startswith("ff ff fd 00 fe")]
    assert sync and all(len(bytes.fromhex(ln.split(": ", 1)[1])) in (114, 34, 94) for ln in sync[:1])
    # The first frame is the safe pose (no read-back in a dry run), as a Sync Write of 20 goals.
    first = bytes.fromhex(sync[0].split(": ", 1)[1])
    assert first[7] == 0x83 and first[8:10] == bytes([116, 0])


def test_missing_port_is_one_line_naming_it():
    with pytest.raises(DeviceNotFound) as info:
        open_robot_bus(OP3, "/dev/ttyUSB-blobcap-nope")
    assert "/dev/ttyUSB-blobcap-nope" in str(info.value) and "\n" not in str(info.value)


def test_submit_never_blocks_on_a_slow_bus():
    """A bus stuck in a write: a thousand poses are submitted while it stays stuck, so none of
    them waited for it (a causal check, not a stopwatch: it holds on any machine)."""
    writing, release = threading.Event(), threading.Event()

    class StuckBus(FakeBus):
        def write_goals(self, goals):
            writing.set()
            release.wait(30)
            super().write_goals(goals)

    link = RobotLink(OP3, StuckBus, port="slow://")
    link.start()
    try:
        link.submit(pose_frame(0, time.monotonic_ns()))
        assert writing.wait(30), "the link never wrote to the bus"
        for k in range(1, 1000):
            link.submit(pose_frame(k, time.monotonic_ns()))
        assert not release.is_set()     # every submit returned while the bus was still stuck
    finally:
        release.set()
        link.close()


def test_control_socket_estop_and_release(tmp_path):
    r = Rig()
    r.run(1.0, pose=arm_pose(30))
    path = tmp_path / "robot.sock"
    with ControlServer(r.link, path):
        reply = send_control("estop", path)
        assert reply["ok"] and reply["command"] == "estop"
        r.run(0.04)
        assert r.link.governor.state is SafetyState.ESTOP
        assert send_control("state", path)["state"]["safety"] == "estop"
        assert send_control("release", path)["ok"]
        r.run(0.04)
        assert r.link.governor.state is not SafetyState.ESTOP
        assert not send_control("dance", path)["ok"]
        with pytest.raises(DeviceError, match="another robot link"):
            ControlServer(r.link, path).start()
    assert not path.exists()
    with pytest.raises(DeviceNotFound, match="no robot link is running"):
        send_control("estop", path)


def test_sigusr1_estops():
    r = Rig()
    r.run(1.0, pose=arm_pose(30))
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals need the main thread")
    with estop_on_signal(r.link):
        # Sent to this process from its main thread: the handler has run when os.kill returns
        # (the kernel delivers it to the sender, and os.kill runs pending Python handlers).
        os.kill(os.getpid(), signal.SIGUSR1)
        r.run(0.04)
    assert r.link.governor.state is SafetyState.ESTOP


def test_relaying_feeds_the_console_board_and_parks_at_the_end(tmp_path):
    from host.space.console.board import StatusBoard
    from host.robot.link import RelayConfig, relaying

    board = StatusBoard(provider_max_age_s=0)
    said: list[str] = []
    cfg = RelayConfig(port="/dev/ttyUSB-not-opened", profile=REPO / "deploy/robots/op3-xm430.toml", dry_run=True,
                      control=tmp_path / "c.sock", park_timeout_s=10)
    with relaying(cfg, board=board, say=said.append) as relay:
        assert (tmp_path / "c.sock").exists()
        k = 0

        def relayed() -> dict | None:
            nonlocal k
            k += 1
            relay.submit(pose_frame(k, time.monotonic_ns(), arm_pose(20)))
            time.sleep(0.02)                     # the behaviour: poses at 50 Hz
            snap = board.snapshot()
            return snap if (snap.get("robot") or {}).get("commands", 0) > 10 else None

        # Until the board shows more than 10 command frames (waited for, not a count in 0.5 s).
        snap = wait_until(relayed, "more than 10 command frames on the board", interval_s=0)
    robot = snap["robot"]
    assert robot["link"] == "dry-run" and robot["port"] == "dry-run" and robot["commands"] > 10
    assert set(robot["servos"]) == set(OP3.names) and isinstance(robot["servos"]["r_sho_pitch"], float)
    figure = robot["figure"]   # the console's stick figure, from what was commanded (a dry run)
    assert figure["from"] == "commanded positions" and len(figure["front"]) == len(figure["side"]) == 7
    assert np.isfinite([p for line in figure["front"] + figure["side"] for p in line]).all()
    assert relay.link.parked.is_set() and not (tmp_path / "c.sock").exists()
    assert any("parking slowly" in s for s in said) and "e-stop: kill -USR1" in said[0]
    summary = relay.summary()
    assert summary["states"][-1] == "parked" and summary["link"] == "closed"

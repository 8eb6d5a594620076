# SPDX-License-Identifier: MIT
"""The robot relay end to end, on the pty-simulated robot (`hal.servo.simulated`), in real time:
the host pipeline drives it; the pty vanishes and comes back; the CLI commands."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from helpers import REPO, Child, free_udp_port, wait_until
from hal.calibration import arc_rig
from hal.clock import SystemClock
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import encode
from host.loop import PipelineConfig, Pipeline, run
from host.receiver import Receiver, ReceiverConfig, camera_ids_of
from host.robot.retarget import SOURCE_NAMES, SafetyState, body_angles, load_profile
from host.robot.link import RobotLink, open_robot_bus
from host.robot.simulated import start_sim
from robot_helpers import arm_pose, pose_frame
from test_host_loop import synthetic_packets

OP3 = load_profile(REPO / "deploy" / "robots" / "op3-xm430.toml")
RC17 = load_profile(REPO / "deploy" / "robots" / "rc17-maestro.toml")


def _present_deg(profile, device) -> np.ndarray:
    snap = device.snapshot()
    units = np.array([snap[i].present for i in profile.ids], dtype=np.float64)
    return np.degrees(profile.from_units(units))


@pytest.mark.slow
def test_the_host_pipeline_drives_the_simulated_robot():
    """Synthetic blob packets of the exercise motion → receiver → fusion → IK → the link → the pty
    → the simulated XM430s: once engaged, every following servo tracks its retargeted angle."""
    rig = arc_rig(4)
    world = World(SimConfig(motion="exercise"), rig=rig)
    clock = SystemClock()
    device = start_sim(OP3, initial_units={i: 2048 for i in OP3.ids})   # not in the safe pose: ramps from here
    link = RobotLink(OP3, lambda: open_robot_bus(OP3, device.port), clock=clock, port=device.port)
    samples: list[tuple[str, np.ndarray, np.ndarray]] = []
    stop = threading.Event()

    def send(tx) -> None:
        t0 = clock.now_ns()
        k = 0
        while not stop.is_set():
            t = t0 + round(k * 1e9 / 30)
            clock.sleep_until(t, stop)
            for p in synthetic_packets(rig, k, clock.now_ns(), world):
                tx.send(encode(p))
            k += 1

    def watch() -> None:
        while not stop.wait(0.1):
            target = link.governor.target
            if target is not None:
                clamped = np.degrees(np.clip(target, OP3.min_rad, OP3.max_rad))
                samples.append((link.governor.state.value, clamped, _present_deg(OP3, device)))

    with device, link, Receiver.open("mem://robot-e2e", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://robot-e2e") as tx:
        threads = [threading.Thread(target=send, args=(tx,), daemon=True), threading.Thread(target=watch, daemon=True)]
        for t in threads:
            t.start()
        start = _present_deg(OP3, device)
        stats = run(receiver, Pipeline(rig, PipelineConfig(compare=False)), clock=clock,
                    until_ns=clock.now_ns() + 9_000_000_000, sinks=[link.submit])
        stop.set()
        for t in threads:
            t.join(2.0)
        st = link.state()
        lag = link.summary()["follow_lag_deg"]
    assert lag is not None and lag["reads"] >= 2 and lag["median"] < 5   # the link's own read-back figure
    # The link streams at the profile's rate and never faster; how close to it a loaded machine
    # keeps up is the robot bench's figure, not this test's.
    assert stats.poses > 0 and st["errors"] == 0 and 0 < st["commands_per_s"] <= OP3.rate_hz * 1.1
    assert device.sim.stats.bad_checksum == 0 and device.sim.stats.protocol_errors == 0
    engaged = [(t, p) for s, t, p in samples if s == "engaged"]
    assert len(engaged) > 20, [s for s, _, _ in samples][-10:]
    follow = [k for k, s in enumerate(OP3.servos) if s.part == "arm"]
    err = np.array([np.abs(t - p)[follow] for t, p in engaged])
    spread = np.ptp(np.array([t for t, _ in engaged])[:, follow], axis=0)
    moved = np.abs(np.array([p for _, p in engaged])[-1] - start)
    assert spread.max() > 20                     # the arms really moved (exercise)
    assert np.median(err) < 6 and np.percentile(err, 90) < 20, (np.median(err), np.percentile(err, 90))
    assert moved[follow].max() > 10
    # Legs held their stance (follow_legs = false) and the head its safe angle.
    held = [k for k, s in enumerate(OP3.servos) if s.part != "arm"]
    assert np.allclose(engaged[-1][1][held], np.degrees(OP3.safe_rad[held]), atol=0.1)


@pytest.mark.slow
def test_pty_closed_mid_run_is_reported_and_the_link_reconnects(tmp_path):
    """The adapter's path is a symlink (as /dev/serial/by-id/... is); the device vanishes and a new
    one appears behind the same path: the link reports, backs off, reconnects, ramps from the new
    device's read-back position."""
    path = tmp_path / "ttyROBOT"
    a = start_sim(OP3)
    os.symlink(a.port, path)
    link = RobotLink(OP3, lambda: open_robot_bus(OP3, str(path)), port=str(path), backoff_s=(0.2, 0.8))
    k = [0]

    def feed() -> None:
        k[0] += 1
        link.submit(pose_frame(k[0], time.monotonic_ns(), arm_pose(40)))

    def fed(predicate):                             # poses keep coming while we wait
        return lambda: (feed(), predicate())[1]

    b = None
    try:
        link.start()
        wait_until(fed(lambda: link.governor.state is SafetyState.ENGAGED), "the link to engage")
        a.close()                                   # unplugged
        wait_until(fed(lambda: link.state()["link"] == "reconnecting"), "the link to report the lost device")
        st = link.state()
        assert st["errors"] >= 1 and st["last_error"]
        # Poses keep coming; the link keeps trying to open the vanished device, and fails: wait
        # for a failed reopen that says the device is gone. (On a loaded machine the first
        # reopen can come while the simulator's thread still holds the old pty's lock, and
        # "busy" is then the true answer; the next ones say it is gone.)
        def gone() -> bool:
            text = link.state()["last_error"] or ""
            return link.state()["errors"] > st["errors"] and ("not found" in text or "failed" in text)

        wait_until(fed(gone), "a failed attempt to reopen the device that says it is gone")
        assert link.state()["link"] == "reconnecting"
        b = start_sim(OP3, initial_units={i: 2048 for i in OP3.ids})
        path.unlink()
        os.symlink(b.port, path)                    # plugged back in
        wait_until(fed(lambda: link.state()["link"] == "connected"), "the link to reconnect")
        assert link.state()["reconnects"] == 1
        wait_until(fed(lambda: link.governor.state is SafetyState.ENGAGED), "the link to engage again")
        pitch = OP3.index("r_sho_pitch")
        wait_until(fed(lambda: abs(_present_deg(OP3, b)[pitch] + 38.4) < 3),
                   "the new device's r_sho_pitch to reach the retargeted -38.4 deg")
    finally:
        link.close()
        a.close()
        if b is not None:
            b.close()


def test_a_servo_missing_from_the_bus_is_reported_by_id():
    """The simulated bus lacks servo 7: the link names it and drives the other 19."""
    from hal.servo.simulated import PtyServoDevice, SimBusConfig

    ids = tuple(i for i in OP3.ids if i != 7)
    with PtyServoDevice(SimBusConfig("dynamixel2", ids=ids, initial=2048)) as device:
        link = RobotLink(OP3, lambda: open_robot_bus(OP3, device.port, timeout_s=0.02), port=device.port)
        with link:
            wait_until(lambda: link.state()["link"] == "connected", "the link to connect")
            st = link.state()
        assert st["missing_ids"] == [7] and st["silent_ids"] == [7]
        assert device.snapshot()[1].torque            # the others were switched on


def test_maestro_profile_on_the_simulated_maestro():
    device = start_sim(RC17)
    link = RobotLink(RC17, lambda: open_robot_bus(RC17, device.port), port=device.port)
    try:
        link.start()
        k = [0]

        def feed():
            k[0] += 1
            link.submit(pose_frame(k[0], time.monotonic_ns(), arm_pose(60)))
            return link.governor.state is SafetyState.ENGAGED

        wait_until(feed, "the link to engage")
        pitch = RC17.index("r_sho_pitch")
        a = dict(zip(SOURCE_NAMES, body_angles(arm_pose(60))))
        want = -math.degrees(a["right_shoulder_flexion"])

        def present_deg() -> np.ndarray:
            return np.degrees(RC17.from_units(np.array([device.snapshot()[i].present for i in RC17.ids])))

        # Engaged follows at the servos' max speed: wait (feeding) for the output to get there.
        wait_until(lambda: (feed(), abs(present_deg()[pitch] - want) <= 2)[1],
                   "the Maestro's r_sho_pitch output to reach the retargeted angle")
        assert link.state()["errors"] == 0 and device.sim.stats.protocol_errors == 0
        # sign −1, quarter-µs at 1000 µs per 90°: the Maestro's output pulse is the retargeted angle.
        assert present_deg()[pitch] == pytest.approx(want, abs=2)
    finally:
        link.close()
        device.close()


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


def test_ping_command_names_missing_servos():
    from hal.servo.simulated import PtyServoDevice, SimBusConfig

    ids = tuple(i for i in OP3.ids if i not in (7, 13))
    with PtyServoDevice(SimBusConfig("dynamixel2", ids=ids)) as device:
        r = _cli("robot", "ping", "--robot", device.port, "--robot-profile", str(REPO / "deploy/robots/op3-xm430.toml"))
    assert r.returncode == 1
    lines = r.stdout.splitlines()
    assert len(lines) == 20 and "servo   7 r_hip_yaw      no answer" in lines
    assert r.stderr.strip().splitlines()[-1].startswith("blobcap-host: error: servo 7, 13 of ")
    r = _cli("robot", "ping", "--robot", "/dev/ttyUSB-nope", "--robot-profile", str(REPO / "deploy/robots/op3-xm430.toml"))
    assert r.returncode == 1 and "/dev/ttyUSB-nope: not found" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_invalid_profile_from_the_command_line(tmp_path):
    bad = tmp_path / "x.toml"
    bad.write_text((REPO / "deploy/robots/op3-xm430.toml").read_text().replace("max_deg = 45", "max_deg = -300", 1))
    r = _cli("robot", "ping", "--robot", "loop://", "--robot-profile", str(bad))
    assert r.returncode == 1
    assert r.stderr.strip() == (f"blobcap-host: error: robot profile {bad}: servos[0].max_deg: must be > min_deg "
                                f"(-300 <= -170)")


def test_pose_command_ramps_and_holds():
    device = start_sim(OP3)
    try:
        r = _cli("robot", "pose", "--robot", device.port, "--robot-profile", str(REPO / "deploy/robots/op3-xm430.toml"),
                 "--joint", "r_sho_pitch=-30", "--joint", "l_el=-45", "--seconds", "0.3")
        assert r.returncode == 0, r.stderr
        snap = device.snapshot()
    finally:
        device.close()
    assert snap[1].goal == 2048 - round(30 * 4096 / 360) and abs(snap[1].present - snap[1].goal) <= 2
    assert snap[6].goal == 2048 - 512 and snap[1].torque


def test_run_command_dry_run_relays_hex(tmp_path):
    """`run --robot X --dry-run`: the relay logs its Sync Write frames; no port is opened."""
    port = free_udp_port()
    rig = tmp_path / "rig.toml"
    arc_rig(4).dump(rig)
    env = dict(os.environ, XDG_RUNTIME_DIR=str(tmp_path))
    from host.robot.link import send_control

    with Child([sys.executable, "-m", "host.cli", "run", "--rig", str(rig), "--listen", f"udp://127.0.0.1:{port}",
                "--robot", "/dev/ttyUSB-never-opened", "--dry-run", "--no-console", "--no-render", "--no-table",
                "--report", str(tmp_path / "r.json")], env=env) as child:
        sock = tmp_path / f"blobcap-robot-{os.getuid()}.sock"
        wait_until(lambda: sock.exists() or child.proc.poll() is not None, "the robot control socket")
        assert sock.exists(), child.err.text
        assert send_control("estop", sock)["ok"]
        # The e-stop is queued for the link's next tick: wait for its state to say so.
        wait_until(lambda: send_control("state", sock)["state"]["safety"] == "estop", "the link to e-stop")
        child.proc.send_signal(2)
        child.wait()
        err = child.err.text
    assert "dry-run dry-run:dynamixel2: ff ff fd 00 fe 6b 00 83 74 00 04 00 01" in err   # 20 goals: LEN 107, 114 B
    assert "robot e-stop: holding position" in err and "e-stopped; left holding" in err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["robot"]["dry_run"] and report["robot"]["link"] == "closed"


def test_bench_command_prints_one_json_object():
    r = _cli("robot", "bench", "--json", "--frames", "200", timeout=120)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    s, p = result["sync_write"], result["pose_to_bytes"]
    assert s["packet_bytes"] == 114 and s["wire_ms_per_frame"] == pytest.approx(1.14)
    assert s["software_frames_per_s"] > 0 and p["engaged"] and p["servos"] == 20 and p["calls"] == 200


def test_demo_report_shows_the_robot_figures():
    from host.demo.run import format_report
    from host.robot.link import format_relay

    robot = {"profile": "OP3", "port": "/dev/pts/3", "commands": 500, "commands_per_s": 50.0, "errors": 0,
             "reconnects": 0, "states": ["hold", "ramping", "engaged", "stopping", "parking", "parked"],
             "state_share": {"engaged": 0.8, "ramping": 0.2}, "missing_ids": [], "last_error": None,
             "follow_lag_deg": {"median": 1.5, "p95": 4.0, "max": 6.0, "reads": 12},
             "sim": {"packets": 520, "bad_checksum": 0, "protocol_errors": 0, "lag_deg_median": 0.4, "lag_deg_max": 2.0}}
    text = format_relay(robot)
    assert "500 command frames at 50.0/s" in text and "engaged 80%" in text and "0 bad checksums" in text
    assert "1.5° median, 4.0° p95" in text
    report = {"frames": 0, "robot": robot}
    assert format_report(report) == "no poses: nothing to report"   # the robot line needs a run

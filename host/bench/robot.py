# SPDX-License-Identifier: MIT
"""`blobcap-host robot bench`: how fast the relay turns poses into bytes on the wire.

Two figures (robot.md §8 for the wire arithmetic):

1. **Command frames per second**, 20 Dynamixel X servos, one Sync Write of Goal Position per frame
   (no read-back): the software side is timed, encoding the packet (`hal.servo.dynamixel2`) and
   writing it with the bus driver to a pseudo-terminal whose other side a thread drains, so every
   frame costs a real write(2). A pty moves bytes as fast as the kernel copies them: the baud rate
   is not simulated, so the wire time is computed, bytes × 10 bits / baud (8N1), and the rate the
   bus sustains is the smaller of the two.
2. **Pose to bytes written**, per pose: `RobotLink.step` with a new pose each call, i.e. retarget
   (the 46 body angles, the profile's mapping) + 1€ filter + the governor's limits + encode +
   `write_goals` to the pty, on the OP3 profile while ENGAGED. Poses are the IK's fits to a
   simulated take (the exercise motion's true blob centres), so every call does the real work.
   Median, p99 and max over `frames` calls, timed with perf_counter_ns (wall) and thread_time_ns
   (this thread's CPU time: the work without the preemption a busy machine adds), after a warm-up.
"""

from __future__ import annotations

import os
import threading
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np

from hal.clock import FakeClock
from host.robot.retarget import DEFAULT_PROFILE

__all__ = ["run", "format_table"]



class _DrainedPty:
    """A raw pseudo-terminal; a thread reads (and discards) everything written to the slave."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, name="bench-pty", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.1)
            if ready:
                try:
                    self.bytes += len(os.read(self.master, 65536))
                except OSError:
                    return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def _poses(n: int) -> list[Any]:
    from hal.sim.world import SimConfig, World
    from host.body import BodyDims
    from host.ik import solve

    world = World(SimConfig(motion="exercise"))
    dims = BodyDims.from_height(1.75)
    blobs = world.truth_3d_at(np.arange(n) / 30.0)[0]
    return [solve(b, dims).pose for b in blobs]


def _pct(a_ns: list[int]) -> dict[str, float]:
    a = np.array(a_ns) / 1e3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max())}


def run(frames: int = 2000, servos: int = 20, baudrate: int = 1_000_000, profile_path: Path | None = None
        ) -> dict[str, Any]:
    """Both figures (module docstring) as a dict."""
    from types import SimpleNamespace

    from hal.servo import dynamixel2 as dxl2
    from hal.servo import open_bus
    from host.robot.retarget import SafetyState, load_profile
    from host.robot.link import RobotLink

    out: dict[str, Any] = {"servos": servos, "baudrate": baudrate, "frames": frames}
    pty = _DrainedPty()
    try:
        bus = open_bus("dynamixel2", pty.port, baudrate=baudrate, timeout_s=0.05)
        goals = [{i: 2048 + (k * 7 + i * 13) % 1000 for i in range(1, servos + 1)} for k in range(64)]
        packet = dxl2.sync_write_goals(goals[0])
        for k in range(200):   # warm-up
            bus.write_goals(goals[k % 64])
        t0 = time.perf_counter_ns()
        for k in range(frames):
            bus.write_goals(goals[k % 64])
        dt_s = (time.perf_counter_ns() - t0) / 1e9
        t0 = time.perf_counter_ns()
        for k in range(frames):
            dxl2.sync_write_goals(goals[k % 64])
        enc_s = (time.perf_counter_ns() - t0) / 1e9
        wire_s = len(packet) * 10 / baudrate
        out["sync_write"] = {
            "packet_bytes": len(packet), "software_frames_per_s": frames / dt_s, "software_us_per_frame": dt_s / frames * 1e6,
            "encode_us_per_frame": enc_s / frames * 1e6, "wire_ms_per_frame": wire_s * 1e3,
            "wire_frames_per_s": 1 / wire_s, "sustained_frames_per_s": min(frames / dt_s, 1 / wire_s)}
        bus.close()

        profile = load_profile(profile_path or DEFAULT_PROFILE)
        poses = _poses(min(frames, 600))
        clock = FakeClock(1_000_000_000)
        link = RobotLink(profile, lambda: open_bus(profile.protocol, pty.port, baudrate=profile.baudrate,
                                                   timeout_s=0.05), clock=clock, port=pty.port, ping=False,
                         health_interval_s=0)
        # The pty has no servos behind it: skip the ping and read-back, start from the safe pose.
        link._prepare = lambda bus: None   # noqa: SLF001 - a benchmark harness, not an API
        times: list[int] = []
        cpu: list[int] = []
        period = link.period_ns
        for k in range(frames + 300):
            clock.advance(period)
            link.submit(SimpleNamespace(index=k, t_capture_ns=clock.now_ns(), ik=SimpleNamespace(pose=poses[k % len(poses)]),
                                        fused=SimpleNamespace(valid=np.ones(6, dtype=bool))))
            t, c = time.perf_counter_ns(), time.thread_time_ns()
            link.step(clock.now_ns())
            if k >= 300:   # warmed up, and past the start-up ramp
                times.append(time.perf_counter_ns() - t)
                cpu.append(time.thread_time_ns() - c)
        engaged = link.governor.state is SafetyState.ENGAGED
        link.close()
        out["pose_to_bytes"] = {**_pct(times), "cpu": _pct(cpu), "calls": len(times), "servos": len(profile.servos),
                                "engaged": engaged, "profile": profile.name,
                                "load_average": list(os.getloadavg()), "cpus": os.cpu_count()}
    finally:
        pty.close()
    return out


def format_table(r: dict[str, Any]) -> str:
    s, p = r["sync_write"], r["pose_to_bytes"]
    return "\n".join([
        f"robot relay bench: {r['servos']} Dynamixel X servos, Sync Write of Goal Position, {r['baudrate']} baud",
        f"  packet {s['packet_bytes']} B; software (encode + write to a pty) {s['software_us_per_frame']:.1f} µs "
        f"= {s['software_frames_per_s']:.0f} frames/s (encode alone {s['encode_us_per_frame']:.1f} µs)",
        f"  wire (computed, 10 bits/byte) {s['wire_ms_per_frame']:.2f} ms = {s['wire_frames_per_s']:.0f} frames/s; "
        f"sustained {s['sustained_frames_per_s']:.0f} frames/s",
        f"pose → bytes written ({p['servos']} servos: retarget + 1€ filter + limits + encode + write), "
        f"{p['calls']} calls: median {p['median_us']:.0f} µs, p99 {p['p99_us']:.0f} µs, max {p['max_us']:.0f} µs",
        f"  CPU time of the same calls (this thread's, without preemption): median {p['cpu']['median_us']:.0f} µs, "
        f"p99 {p['cpu']['p99_us']:.0f} µs; load average {p['load_average'][0]:.1f} on {p['cpus']} CPUs",
    ])

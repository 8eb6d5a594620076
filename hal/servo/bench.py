# SPDX-License-Identifier: MIT
"""How many goal frames per second a servo bus carries: encode time and wire time of one frame.

    python -m hal.servo.bench                       # 20 Dynamixel 2.0 servos at 1 Mbit/s
    python -m hal.servo.bench --servos 23 --baud 57600
    python -m hal.servo.bench --pty                 # also stream frames to the simulated robot

One frame is one SYNC WRITE of 4-byte Goal Positions (no read-back), 14 + 5·n bytes. On the wire
each byte costs 10 bits (8N1), so the bus carries at most ``baud / (10 · bytes)`` frames per second;
encoding in Python costs the median measured here, on one core. The issue's target: at least 100
frames/s for 20 servos at 1 Mbit/s. ``--pty`` also times `write_goals` end to end into the
simulated robot on a pseudo-terminal (no baud limit there: it measures our Python, both sides).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass

from hal.servo import dynamixel2

BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop
TARGET_FRAMES_PER_S = 100.0


@dataclass(frozen=True)
class BenchResult:
    servos: int
    baudrate: int
    frame_bytes: int
    encode_median_us: float
    encode_p90_us: float
    wire_ms: float

    @property
    def bus_frames_per_s(self) -> float:
        """What the wire allows."""
        return 1000.0 / self.wire_ms

    @property
    def encode_frames_per_s(self) -> float:
        """What encoding alone allows on one core."""
        return 1e6 / self.encode_median_us

    @property
    def frames_per_s(self) -> float:
        """Encoding and sending one after the other (the relay's worst case)."""
        return 1e6 / (self.encode_median_us + self.wire_ms * 1000.0)


def bench_sync_write(servos: int = 20, baudrate: int = 1_000_000, repeats: int = 2000) -> BenchResult:
    """Time `repeats` encodings of a `servos`-servo goal SYNC WRITE with changing goals."""
    ids = list(range(1, servos + 1))
    times_ns = []
    frame = b""
    for k in range(repeats):
        goals = {i: 2048 + ((k * 7 + i * 13) % 1024) - 512 for i in ids}
        t0 = time.perf_counter_ns()
        frame = dynamixel2.sync_write_goals(goals)
        times_ns.append(time.perf_counter_ns() - t0)
    times_us = sorted(t / 1000 for t in times_ns)
    return BenchResult(servos=servos, baudrate=baudrate, frame_bytes=len(frame),
                       encode_median_us=statistics.median(times_us),
                       encode_p90_us=times_us[int(0.9 * (len(times_us) - 1))],
                       wire_ms=len(frame) * BITS_PER_BYTE / baudrate * 1000.0)


def bench_pty(servos: int = 20, frames: int = 500) -> float:
    """Frames per second `write_goals` delivers to a `PtyServoDevice` that decodes every one."""
    from hal.servo import open_bus
    from hal.servo.simulated import PtyServoDevice, SimBusConfig

    ids = list(range(1, servos + 1))
    with PtyServoDevice(SimBusConfig("dynamixel2", tuple(ids))) as device, \
            open_bus("dynamixel2", device.port, baudrate=1_000_000) as bus:
        t0 = time.perf_counter()
        for k in range(frames):
            bus.write_goals({i: 1024 + (k + i) % 2048 for i in ids})
        while device.sim.stats.packets < frames and time.perf_counter() - t0 < 30:
            time.sleep(0.001)
        elapsed = time.perf_counter() - t0
        if device.sim.stats.packets < frames:
            raise RuntimeError(f"the simulated bus decoded {device.sim.stats.packets} of {frames} frames")
    return frames / elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--servos", type=int, default=20)
    parser.add_argument("--baud", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--pty", action="store_true", help="also stream frames into the simulated robot")
    args = parser.parse_args(argv)
    r = bench_sync_write(args.servos, args.baud, args.repeats)
    verdict = "meets" if min(r.bus_frames_per_s, r.frames_per_s) >= TARGET_FRAMES_PER_S else "MISSES"
    print(f"Dynamixel 2.0 SYNC WRITE, {r.servos} servos, 4-byte goals: {r.frame_bytes} bytes per frame")
    print(f"  encode: median {r.encode_median_us:.1f} µs, p90 {r.encode_p90_us:.1f} µs "
          f"({r.encode_frames_per_s:,.0f} frames/s on one core)")
    print(f"  wire at {r.baudrate:,} baud (8N1): {r.wire_ms:.3f} ms per frame -> at most "
          f"{r.bus_frames_per_s:,.0f} frames/s")
    print(f"  encode + send back to back: {r.frames_per_s:,.0f} frames/s; "
          f"{verdict} the target of {TARGET_FRAMES_PER_S:.0f} frames/s")
    if args.pty:
        print(f"  write_goals into the simulated robot over a pty (decoded there): "
              f"{bench_pty(args.servos):,.0f} frames/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

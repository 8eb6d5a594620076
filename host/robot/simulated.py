# SPDX-License-Identifier: MIT
"""The simulated robot of a profile: `hal.servo.sim.PtyServoDevice` built from it, and its table.

    device = start_sim(profile)           # device.port: the /dev/pts/N path to give --robot
    print(format_sim_table(profile, device.snapshot()))

The device is built from the profile as plain data (`sim_config`): its protocol and servo ids,
each servo's physical speed limit (its ``max_speed_dps`` × 1.5 in raw units per second, so the
servo is faster than the relay ever asks and follows the stream like a real one with headroom),
its power-up position (the safe pose's raw units: the robot sits in its safe pose, or `initial`),
the Maestro's / SSC-32's pulse range widened to the profile's raw range. It runs on the system
clock (real time).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from hal.clock import Clock, SystemClock
from host.robot.retarget import RobotProfile

__all__ = ["format_sim_table", "sim_config", "sim_lag_deg", "start_sim"]

SPEED_HEADROOM = 1.5


def sim_config(profile: RobotProfile, initial_units: Mapping[int, int] | None = None):
    """The `hal.servo.sim.SimBusConfig` of `profile` (module docstring)."""
    from hal.servo.simulated import SimBusConfig

    speed = profile.max_speed_rad_s * profile.units_per_rad * SPEED_HEADROOM
    initial = dict(initial_units) if initial_units is not None else \
        {i: int(u) for i, u in zip(profile.ids, profile.to_units(profile.safe_rad))}
    options: dict[str, Any] = {}
    if profile.protocol == "dynamixel2":
        from hal.servo.units import DYNAMIXEL_MODELS

        model = profile.units.model.upper().removesuffix("-R").removesuffix("-T")
        if model in {m.upper() for m in DYNAMIXEL_MODELS.values()}:
            options["model"] = model   # so a ping reports the profile's servo
    if profile.protocol in ("maestro", "ssc32"):
        options["pulse_range"] = (profile.units.raw_min, profile.units.raw_max)
    if profile.protocol == "maestro":
        options["channels"] = 24 if max(profile.ids) >= 18 else 18 if max(profile.ids) >= 12 else 12
    return SimBusConfig(profile.protocol, tuple(profile.ids), speed_limit={i: float(s) for i, s in
                                                                          zip(profile.ids, speed)},
                        initial=initial, **options)


def start_sim(profile: RobotProfile, *, clock: Clock | None = None, initial_units: Mapping[int, int] | None = None):
    """A running `PtyServoDevice` for `profile` (close it when done)."""
    from hal.servo.simulated import PtyServoDevice

    return PtyServoDevice(sim_config(profile, initial_units), clock=clock or SystemClock())


def _deg(profile: RobotProfile, k: int, units: float) -> float:
    return math.degrees((units - float(profile.centre_units[k])) / float(profile.units_per_rad[k]))


def sim_lag_deg(profile: RobotProfile, snapshot: Mapping[int, Any]) -> np.ndarray:
    """Per servo (profile order): |present − goal| in degrees (NaN for a servo with no pulses)."""
    out = np.full(len(profile.servos), np.nan)
    for k, s in enumerate(profile.servos):
        st = snapshot.get(s.id)
        if st is not None and st.goal:
            out[k] = abs(_deg(profile, k, st.present) - _deg(profile, k, st.goal))
    return out


def format_sim_table(profile: RobotProfile, snapshot: Mapping[int, Any], header: str = "") -> str:
    """The robot's joint state as a text table: one line per servo (no trailing newline)."""
    lines = [header] if header else []
    lines.append(f"{'servo':<14}{'id':>3}  {'goal':>6} {'present':>7}  {'angle °':>8}  {'torque':<7}{'moving':<7}"
                 f"errors")
    for k, s in enumerate(profile.servos):
        st = snapshot.get(s.id)
        if st is None:
            lines.append(f"{s.name:<14}{s.id:>3}  (not on the bus)")
            continue
        angle = "off" if profile.protocol in ("maestro", "ssc32") and not st.present else \
            f"{_deg(profile, k, st.present):8.1f}"
        lines.append(f"{s.name:<14}{s.id:>3}  {st.goal:>6} {st.present:>7}  {angle:>8}  "
                     f"{'on' if st.torque else 'off':<7}{'yes' if st.moving else '':<7}{', '.join(st.errors)}")
    return "\n".join(lines)

# SPDX-License-Identifier: MIT
"""What every simulated protocol device shares: the bus's configuration, the joint, the reports.

`SimBusConfig` is the bus as plain data; `Joint` is the physical servo (a position that follows
its goal at a bounded speed while powered), which each protocol module (`dynamixel1`,
`dynamixel2`, `maestro`, `ssc32`) drives from its own registers or commands; `ServoState` and
`SimStats` are what `hal.servo.simulated.ServoSim` reports.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from hal.servo import dynamixel1 as dxl1
from hal.servo import dynamixel2 as dxl2
from hal.servo import maestro as mae
from hal.servo import ssc32
from hal.servo.units import DYNAMIXEL_MODELS, PROTOCOL_UNITS

__all__ = ["SimBusConfig", "ServoState", "SimStats", "Joint", "DEFAULT_SPEED_LIMIT", "DEFAULT_MODEL", "MAX_IDS",
           "HOME_MODES"]


# Physical top speed of a typical servo of each kind, raw units per second: XL430-W250 57 rpm
# no-load; AX-12A 59 rpm; an RC servo at 0.15 s per 60° (≈ 4444 µs/s at 1000 µs per 90°).
DEFAULT_SPEED_LIMIT: dict[str, float] = {"dynamixel2": 57 / 60 * 4096, "dynamixel1": 59 / 60 * 360 / (300 / 1023),
                                         "maestro": 4 * 4444.0, "ssc32": 4444.0}
DEFAULT_MODEL = {"dynamixel2": "XL430-W250", "dynamixel1": "AX-12A"}
MAX_IDS = {"dynamixel2": dxl2.MAX_ID, "dynamixel1": dxl1.MAX_ID, "maestro": 23, "ssc32": ssc32.MAX_CHANNEL}
HOME_MODES = ("off", "home", "ignore")


@dataclass(frozen=True)
class SimBusConfig:
    """A simulated bus, as plain data.

    protocol: one of `hal.servo.PROTOCOLS`. ids: servo ids (Dynamixel) or channels (Maestro,
    SSC-32). speed_limit: raw units per second, one value or per id (default
    `DEFAULT_SPEED_LIMIT`). initial: raw position at power-up, one value or per id (default: the
    protocol's centre). model: Dynamixel model name (default XL430-W250 / AX-12A). torque: start
    with torque on. Maestro: crc, device_number, channels (6 = Micro, no Set Multiple Targets;
    default 24), home_mode ("off" | "home" | "ignore"). pulse_range: Maestro (quarter-µs) or SSC-32
    (µs) clamp range.
    """

    protocol: str
    ids: tuple[int, ...]
    speed_limit: float | Mapping[int, float] | None = None
    initial: int | Mapping[int, int] | None = None
    model: str | None = None
    torque: bool = False
    crc: bool = False
    device_number: int = mae.DEFAULT_DEVICE_NUMBER
    channels: int = 24
    home_mode: str = "off"
    pulse_range: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.protocol not in MAX_IDS:
            raise ValueError(f"protocol {self.protocol!r} is not one of {', '.join(MAX_IDS)}")
        ids = tuple(sorted(set(int(i) for i in self.ids)))
        if not ids:
            raise ValueError("a simulated bus needs at least one servo id")
        hi = MAX_IDS[self.protocol] if self.protocol != "maestro" else self.channels - 1
        bad = [i for i in ids if not 0 <= i <= hi]
        if bad:
            raise ValueError(f"{self.protocol} ids must be 0..{hi}, got {bad}")
        object.__setattr__(self, "ids", ids)
        for name in ("speed_limit", "initial"):
            value = getattr(self, name)
            if isinstance(value, Mapping):
                extra = set(value) - set(ids)
                if extra:
                    raise ValueError(f"{name} names ids {sorted(extra)} that are not on the bus {list(ids)}")
                object.__setattr__(self, name, dict(value))
        for i in ids:
            if not self.speed_of(i) > 0 or not math.isfinite(self.speed_of(i)):
                raise ValueError(f"speed_limit of servo {i} must be a positive number, got {self.speed_of(i)}")
        if self.model is not None and self.protocol in DEFAULT_MODEL and self.model_number() is None:
            raise ValueError(f"unknown Dynamixel model {self.model!r}; known: "
                             f"{', '.join(DYNAMIXEL_MODELS.values())}")
        if self.home_mode not in HOME_MODES:
            raise ValueError(f"home_mode {self.home_mode!r} is not one of {', '.join(HOME_MODES)}")
        if self.protocol == "maestro" and self.channels not in (6, 12, 18, 24):
            raise ValueError(f"channels={self.channels}: a Maestro has 6, 12, 18 or 24")

    def speed_of(self, servo_id: int) -> float:
        v = self.speed_limit
        if isinstance(v, Mapping):
            v = v.get(servo_id)
        return float(DEFAULT_SPEED_LIMIT[self.protocol] if v is None else v)

    def initial_of(self, servo_id: int) -> int:
        v = self.initial
        if isinstance(v, Mapping):
            v = v.get(servo_id)
        return int(PROTOCOL_UNITS[self.protocol].centre if v is None else v)

    def model_number(self) -> int | None:
        name = (self.model or DEFAULT_MODEL.get(self.protocol, "")).upper()
        for number, known in DYNAMIXEL_MODELS.items():
            if known.upper() == name:
                return number
        return None


@dataclass(frozen=True)
class ServoState:
    """One servo as the simulator sees it. goal/present: raw units. errors: names of the error
    conditions it reports now (the last status error, latched hardware or controller errors)."""

    id: int
    goal: int
    present: int
    torque: bool
    moving: bool
    errors: tuple[str, ...] = ()


@dataclass
class SimStats:
    """What crossed the simulated bus."""

    bytes_in: int = 0
    packets: int = 0        # well-formed packets (lines, for SSC-32) decoded
    replies: int = 0        # status packets / reply messages sent
    bad_checksum: int = 0   # frames rejected for their CRC or checksum
    protocol_errors: int = 0  # malformed packets, unknown instructions, unparsable lines
    dropped_bytes: int = 0  # bytes discarded while looking for a header


class Joint:
    """The physical servo: a position that follows the goal at a bounded speed while powered."""

    def __init__(self, present: float, limit: float, torque: bool) -> None:
        self.present = float(present)
        self.goal = float(present)
        self.limit = float(limit)
        self.rate = float(limit)  # the speed of the current move, ≤ limit
        self.torque = torque

    @property
    def moving(self) -> bool:
        return self.torque and self.present != self.goal

    def step(self, dt_s: float) -> None:
        if not self.torque or self.present == self.goal:
            return
        d = self.goal - self.present
        reach = min(self.rate, self.limit) * dt_s
        self.present = self.goal if abs(d) <= reach else self.present + math.copysign(reach, d)

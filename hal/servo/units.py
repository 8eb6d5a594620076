# SPDX-License-Identifier: MIT
"""Raw servo units per protocol and servo model: the constants the retargeting layer scales by.

Every driver in `hal.servo` speaks raw units (no angles): Dynamixel X pulses, AX-12 units,
Maestro quarter-microseconds, SSC-32 microseconds. A retargeting layer turns a joint angle q
(radians, 0 at the servo's centre) into ``round(centre + sign · q · units_per_rad)`` and clamps it
to ``raw_min``..``raw_max`` (robot.md §7.2). The figures:

================  =========  ======================  ======  ===========  ===========================
model             protocol   units_per_rad           centre  raw_min..max source
================  =========  ======================  ======  ===========  ===========================
x-series          dynamixel2 4096 / 2π  ≈ 651.90     2048    0..4095      e-Manual: 0.088°/pulse;
                                                                          SDK models: 2048 = 0 rad
xl-320            dynamixel2 1023 / 300° ≈ 195.38    512     0..1023      e-Manual: 0–300°
ax-12a            dynamixel1 1023 / 300° ≈ 195.38    512     0..1023      e-Manual: 0.29°/unit
rc-quarter-us     maestro    4000 / (π/2) ≈ 2546.48  6000    3968..8000   ≈ 1000 µs per 90° (verify
                                                                          per servo); Maestro default
                                                                          range 992–2000 µs
rc-us             ssc32      1000 / (π/2) ≈ 636.62   1500    500..2500    ≈ 1000 µs per 90°; SSC-32
                                                                          accepts 500–2500 µs
================  =========  ======================  ======  ===========  ===========================

X-series raw_min..raw_max is Position Control Mode (3); in Extended Position Mode (4) goals may range
±1 048 575. `PROTOCOL_UNITS` gives each protocol's default entry, `MODEL_UNITS` every entry by
model key, `DYNAMIXEL_MODELS` model numbers (as PING reports them) to names, `MODEL_KEYS` names to keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.errors import ConfigError

__all__ = ["ServoUnits", "MODEL_UNITS", "PROTOCOL_UNITS", "DYNAMIXEL_MODELS", "MODEL_KEYS", "UNITS_PER_RAD",
           "CENTER", "units_for"]


@dataclass(frozen=True)
class ServoUnits:
    """How one kind of servo counts: ``centre`` raw units at q = 0, ``units_per_rad`` (> 0), the
    raw range ``raw_min``..``raw_max``; validated, ConfigError naming the field.

    model: the servo model or family (a profile's "XM430-W350-R", or a `MODEL_UNITS` key such as
    "x-series"). The field names are a robot profile's ``[units]`` keys (`host.robot.retarget`
    builds this class from that table), so the hal's table and a profile's are one type.
    """

    model: str
    centre: float
    units_per_rad: float
    raw_min: int
    raw_max: int

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or not self.model.strip():
            raise ConfigError(f"model: must be a non-empty string, not {self.model!r}")
        for key in ("centre", "units_per_rad"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{key}: must be a finite number, not {v!r}")
        if not self.units_per_rad > 0:
            raise ConfigError(f"units_per_rad: must be > 0, not {self.units_per_rad!r}")
        for key in ("raw_min", "raw_max"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{key}: must be an integer, not {v!r}")
            if not -(2 ** 31) <= v <= 2 ** 31 - 1:  # what a Dynamixel 4-byte register holds
                raise ConfigError(f"{key}: must be {-(2 ** 31)}..{2 ** 31 - 1}, not {v}")
        if not self.raw_max > self.raw_min:
            raise ConfigError(f"raw_max: must be > raw_min ({self.raw_max} <= {self.raw_min})")
        if not self.raw_min <= self.centre <= self.raw_max:
            raise ConfigError(f"centre: must lie in raw_min..raw_max ({self.raw_min}..{self.raw_max}), "
                              f"not {self.centre}")


# model, centre, units_per_rad, raw_min, raw_max (the table above)
_X = ServoUnits("x-series", 2048, 4096 / (2 * math.pi), 0, 4095)
_XL320 = ServoUnits("xl-320", 512, 1023 / math.radians(300), 0, 1023)
_AX = ServoUnits("ax-12a", 512, 1023 / math.radians(300), 0, 1023)
_MAESTRO = ServoUnits("rc-quarter-us", 6000, 4000 / (math.pi / 2), 3968, 8000)
_SSC32 = ServoUnits("rc-us", 1500, 1000 / (math.pi / 2), 500, 2500)

MODEL_UNITS: dict[str, ServoUnits] = {u.model: u for u in (_X, _XL320, _AX, _MAESTRO, _SSC32)}

PROTOCOL_UNITS: dict[str, ServoUnits] = {"dynamixel2": _X, "dynamixel1": _AX, "maestro": _MAESTRO, "ssc32": _SSC32}

# The same figures flat, by protocol, for code that only needs the default servo.
UNITS_PER_RAD: dict[str, float] = {p: u.units_per_rad for p, u in PROTOCOL_UNITS.items()}
CENTER: dict[str, int] = {p: int(u.centre) for p, u in PROTOCOL_UNITS.items()}

# Model numbers at control-table address 0 (PING reports them in Protocol 2.0).
DYNAMIXEL_MODELS: dict[int, str] = {
    12: "AX-12A",
    18: "AX-18A",
    350: "XL-320",
    1020: "XM430-W350",
    1030: "XM430-W210",
    1060: "XL430-W250",
}

# Model name -> units key.
MODEL_KEYS: dict[str, str] = {
    "AX-12A": "ax-12a",
    "AX-18A": "ax-12a",
    "XL-320": "xl-320",
    "XM430-W350": "x-series",
    "XM430-W210": "x-series",
    "XL430-W250": "x-series",
}


def units_for(protocol: str, model: str | int | None = None) -> ServoUnits:
    """The units of `model` (a name, a Dynamixel model number, or a `MODEL_UNITS` key) on `protocol`,
    or the protocol's default when `model` is None. KeyError names what is known."""
    if model is None:
        if protocol not in PROTOCOL_UNITS:
            raise KeyError(f"no units for protocol {protocol!r}; known: {', '.join(PROTOCOL_UNITS)}")
        return PROTOCOL_UNITS[protocol]
    name = DYNAMIXEL_MODELS.get(model, str(model)) if isinstance(model, int) else model
    key = MODEL_KEYS.get(name.upper(), name.lower())
    if key not in MODEL_UNITS:
        raise KeyError(f"no units for servo model {model!r}; known: {', '.join(sorted(MODEL_KEYS))}, "
                       f"{', '.join(MODEL_UNITS)}")
    return MODEL_UNITS[key]

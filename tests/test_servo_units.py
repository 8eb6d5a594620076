# SPDX-License-Identifier: MIT
"""hal.servo.units.ServoUnits: the one type for a servo's raw units, the hal's tables and a robot
profile's ``[units]`` table alike (issue 13), validated with one-line errors naming the field."""

from __future__ import annotations

import math
import tomllib

import pytest

from conftest import REPO
from hal.errors import ConfigError
from hal.servo.units import CENTER, MODEL_UNITS, PROTOCOL_UNITS, UNITS_PER_RAD, ServoUnits, units_for

OP3 = REPO / "deploy" / "robots" / "op3-xm430.toml"


def test_the_profile_and_the_hal_share_one_servo_units_type():
    import host.robot.retarget as retarget

    assert retarget.ServoUnits is ServoUnits
    profile = retarget.profile_from_mapping(tomllib.loads(OP3.read_text()), str(OP3))
    assert type(profile.units) is ServoUnits
    assert (profile.units.centre, profile.units.raw_min, profile.units.raw_max) == (2048, 0, 4095)


def test_the_hal_tables_keep_their_figures():
    x = units_for("dynamixel2", "XM430-W350")
    assert x is MODEL_UNITS["x-series"] is PROTOCOL_UNITS["dynamixel2"]
    assert (x.model, x.centre, x.raw_min, x.raw_max) == ("x-series", 2048, 0, 4095)
    assert x.units_per_rad == pytest.approx(4096 / (2 * math.pi))
    assert units_for("dynamixel1", 12).model == "ax-12a"
    assert CENTER == {"dynamixel2": 2048, "dynamixel1": 512, "maestro": 6000, "ssc32": 1500}
    assert UNITS_PER_RAD["ssc32"] == pytest.approx(1000 / (math.pi / 2))
    assert all(key == u.model for key, u in MODEL_UNITS.items())


@pytest.mark.parametrize("fields, message", [
    ({"model": " "}, "model: must be a non-empty string, not ' '"),
    ({"centre": "middle"}, "centre: must be a finite number, not 'middle'"),
    ({"units_per_rad": math.nan}, "units_per_rad: must be a finite number, not nan"),
    ({"units_per_rad": 0}, "units_per_rad: must be > 0, not 0"),
    ({"raw_min": 0.5}, "raw_min: must be an integer, not 0.5"),
    ({"raw_max": True}, "raw_max: must be an integer, not True"),
    ({"raw_max": 2 ** 31}, "raw_max: must be -2147483648..2147483647, not 2147483648"),
    ({"raw_max": 0}, "raw_max: must be > raw_min (0 <= 0)"),
    ({"centre": 5000}, "centre: must lie in raw_min..raw_max (0..4095), not 5000"),
])
def test_bad_units_are_one_line_naming_the_field(fields, message):
    good = {"model": "XM430-W350", "centre": 2048, "units_per_rad": 651.9, "raw_min": 0, "raw_max": 4095}
    with pytest.raises(ConfigError) as info:
        ServoUnits(**{**good, **fields})
    assert str(info.value) == message


def test_a_profile_names_the_units_table_in_its_error():
    from host.robot.retarget import profile_from_mapping

    data = tomllib.loads(OP3.read_text())
    data["units"]["raw_max"] = -1
    with pytest.raises(ConfigError) as info:
        profile_from_mapping(data, "deploy/robots/x.toml")
    assert str(info.value) == "robot profile deploy/robots/x.toml: units.raw_max: must be > raw_min (-1 <= 0)"

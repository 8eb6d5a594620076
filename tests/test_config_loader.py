# SPDX-License-Identifier: MIT
"""hal.config: TOML tables to frozen dataclasses: every wrong key named with its file, and back."""

from __future__ import annotations

import enum
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from hal import tomlw
from hal.config import from_table, to_table
from hal.errors import ConfigError


class Colour(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclass(frozen=True)
class Inner:
    method: Literal["paper", "lsq"] = "lsq"
    gain: float = 1.0
    sizes: tuple[int, ...] = (1, 2)

    def __post_init__(self) -> None:
        if self.gain <= 0:
            raise ValueError(f"gain must be > 0, not {self.gain!r}")


@dataclass(frozen=True)
class Outer:
    rig: Path = field(metadata={"doc": "the rig calibration TOML"})
    name: str = "studio"
    count: int = 3
    on: bool = True
    colour: Colour = Colour.RED
    limit: float | None = None
    size: tuple[int, int] = (640, 480)
    inner: Inner = field(default_factory=Inner)
    extra: dict[str, int] = field(default_factory=dict)


def load(text: str, base: Path | None = None) -> Outer:
    return from_table(Outer, tomllib.loads(text), "host config h.toml", base=base)


def test_a_full_table_becomes_the_dataclass_with_paths_from_the_files_folder(tmp_path):
    cfg = load('rig = "rigs/r.toml"\nname = "x"\ncount = 4\non = false\ncolour = "blue"\nlimit = 2\n'
               'size = [320, 240]\nextra = {a = 1}\n[inner]\nmethod = "paper"\ngain = 3\nsizes = [5]\n', base=tmp_path)
    assert cfg == Outer(rig=tmp_path / "rigs/r.toml", name="x", count=4, on=False, colour=Colour.BLUE, limit=2.0,
                        size=(320, 240), inner=Inner(method="paper", gain=3.0, sizes=(5,)), extra={"a": 1})
    assert isinstance(cfg.limit, float) and isinstance(cfg.inner.gain, float)


def test_absent_keys_take_the_defaults_and_absolute_paths_stay():
    assert load('rig = "/etc/blobcap/rig.toml"', base=Path("/elsewhere")) == Outer(rig=Path("/etc/blobcap/rig.toml"))


@pytest.mark.parametrize("text, message", [
    ('rig = "r"\nnmae = "x"', "host config h.toml: unknown key 'nmae' (did you mean 'name'?)"),
    ('rig = "r"\n[inner]\nmethd = "lsq"', "host config h.toml: inner: unknown key 'methd' (did you mean 'method'?)"),
    ('name = "x"', "host config h.toml: rig: missing (the rig calibration TOML)"),
    ('rig = "r"\ncount = "3"', "host config h.toml: count: expected an integer, got '3'"),
    ('rig = "r"\ncount = true', "host config h.toml: count: expected an integer, got True"),
    ('rig = "r"\non = 1', "host config h.toml: on: expected true or false, got 1"),
    ('rig = "r"\ncolour = "green"', "host config h.toml: colour: 'green' is not one of red, blue"),
    ('rig = "r"\n[inner]\nmethod = "foo"', "host config h.toml: inner.method: 'foo' is not one of paper, lsq"),
    ('rig = "r"\nsize = [1, 2, 3]', "host config h.toml: size: expected an array of 2, got 3 items"),
    ('rig = "r"\n[inner]\nsizes = [1, "a"]', "host config h.toml: inner.sizes[1]: expected an integer, got 'a'"),
    ('rig = "r"\ninner = 3', "host config h.toml: inner: expected a table, got 3"),
    ('rig = "r"\n[inner]\ngain = -1', "host config h.toml: inner: gain must be > 0, not -1.0"),
    ('rig = "r"\nlimit = "x"', "host config h.toml: limit: expected a number, got 'x'"),
])
def test_every_mistake_is_one_line_naming_the_file_and_the_dotted_key(text, message):
    with pytest.raises(ConfigError) as info:
        load(text)
    assert str(info.value) == message


def test_to_table_round_trips_through_toml_text(tmp_path):
    cfg = Outer(rig=tmp_path / "r.toml", colour=Colour.BLUE, limit=0.5, inner=Inner(method="paper", sizes=(3, 4)),
                extra={"k": 2})
    text = tomlw.dumps(to_table(cfg))
    assert "limit = 0.5" in text and 'colour = "blue"' in text
    assert from_table(Outer, tomllib.loads(text), "again") == cfg
    assert "limit" not in to_table(Outer(rig=Path("r")))       # None is left out: TOML has no null


@dataclass(frozen=True)
class Waits:
    deadline_ms: float | None = 10.0
    limit: float | None = None


def test_none_where_the_default_is_a_value_is_listed_and_read_back():
    table = to_table(Waits(deadline_ms=None))
    assert table == {"none": ["deadline_ms"]}
    assert from_table(Waits, tomllib.loads(tomlw.dumps(table)), "w") == Waits(deadline_ms=None)
    assert from_table(Waits, {"none": ["limit"]}, "w") == Waits()        # old files list every None
    with pytest.raises(ConfigError, match=r"^w: none: 'gain' is not a key that can be none$"):
        from_table(Waits, {"none": ["gain"]}, "w")
    with pytest.raises(ConfigError, match=r"^w: deadline_ms: both given and listed in none$"):
        from_table(Waits, {"none": ["deadline_ms"], "deadline_ms": 3.0}, "w")

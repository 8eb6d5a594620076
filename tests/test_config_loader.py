# SPDX-License-Identifier: MIT
"""hal.config: TOML tables to frozen dataclasses: every wrong key named with its file, and back."""

from __future__ import annotations

import enum
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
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
    ('rig = "~nobody-blobcap/r"', "host config h.toml: rig: '~nobody-blobcap/r': no such user's home directory; "
                                  "give a full path"),
    ('rig = "r\\u0000"', "host config h.toml: rig: 'r\\x00' holds a NUL byte; give a file path"),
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


# -- what a field's metadata adds: numpy arrays, another key, a reader, a rest table -------------

@dataclass(frozen=True)
class Camera:
    matrix: "np.ndarray" = field(metadata={"shape": (3, 3)})
    dist: "np.ndarray" = field(default_factory=lambda: np.zeros(5), metadata={"key": "distortions", "shape": (None,)})
    size: tuple[int, int] = field(default=(640, 480), metadata={"read": lambda v: _size(v)})
    extra: dict[str, object] = field(default_factory=dict, metadata={"rest": True})
    name: str = ""

    def __post_init__(self) -> None:
        if self.matrix[0, 0] <= 0:
            raise ValueError("matrix: fx must be > 0")


def _size(value: object) -> tuple[int, int]:
    if isinstance(value, str) and "x" in value:
        w, h = value.split("x")
        return int(w), int(h)
    if isinstance(value, list) and len(value) == 2:
        return int(value[0]), int(value[1])
    raise ValueError(f"expected [WIDTH, HEIGHT] or 'WIDTHxHEIGHT', got {value!r}")


def test_arrays_keys_readers_and_rest_tables():
    cam = from_table(Camera, tomllib.loads('matrix = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ndistortions = [0.1, 0]\n'
                                           'size = "320x240"\nport = 3\n[charuco]\nrows = 4\n'), "rig r.toml", path="c0")
    assert cam.matrix.dtype == np.float64 and cam.matrix.shape == (3, 3) and cam.dist.tolist() == [0.1, 0.0]
    assert cam.size == (320, 240) and cam.extra == {"port": 3, "charuco": {"rows": 4}}
    back = to_table(cam)
    assert back["distortions"] == [0.1, 0.0] and back["port"] == 3 and "extra" not in back and "dist" not in back
    assert from_table(Camera, back, "again").size == (320, 240)


@pytest.mark.parametrize("text, message", [
    ('matrix = [[1, 0], [0, 1]]', "rig r.toml: c0.matrix: expected an array 3×3 of numbers, got [[1, 0], [0, 1]]"),
    ('matrix = [[1, 0, 0], [0, 1]]', "rig r.toml: c0.matrix: expected a rectangular array of numbers, got [[1, 0, 0], [0, 1]]"),
    ('matrix = [[1, 0, 0], [0, 1, 0], [0, 0, true]]', "rig r.toml: c0.matrix: expected an array of numbers, got [[1, 0, 0], [0, 1, 0], [0, 0, True]]"),
    ('matrix = 3', "rig r.toml: c0.matrix: expected an array of numbers, got 3"),
    ('matrix = [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]', "rig r.toml: c0.matrix: fx must be > 0"),
    ('matrix = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ndistortions = [[1]]', "rig r.toml: c0.distortions: expected a list of numbers, got [[1]]"),
    ('matrix = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\nsize = 3', "rig r.toml: c0.size: expected [WIDTH, HEIGHT] or 'WIDTHxHEIGHT', got 3"),
    ('distortions = [1]', "rig r.toml: c0.matrix: missing"),
])
def test_array_reader_and_check_errors_name_the_dotted_key(text, message):
    with pytest.raises(ConfigError) as info:
        from_table(Camera, tomllib.loads(text), "rig r.toml", path="c0")
    assert str(info.value) == message


def test_source_path_and_base_may_also_be_field_names():
    @dataclass(frozen=True)
    class Named:
        source: str
        path: str = ""

    assert from_table(Named, {"path": "p"}, "f.toml", source="given") == Named("given", "p")


def test_an_integer_or_a_number_is_a_number():
    @dataclass(frozen=True)
    class Sized:
        size: tuple[int | float, int | float] = (640, 480)

    assert from_table(Sized, {"size": [1088.0, 1920]}, "f.toml").size == (1088.0, 1920)
    assert isinstance(from_table(Sized, {"size": [1, 2]}, "f.toml").size[0], int)
    with pytest.raises(ConfigError, match=r"^f.toml: size\[1\]: expected a number, got True$"):
        from_table(Sized, {"size": [1, True]}, "f.toml")

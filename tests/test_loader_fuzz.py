# SPDX-License-Identifier: MIT
"""Every loader turns bad input into one error line naming the file (issue 12: faults cost views,
not the run).

Property-based: each loader gets a valid example file, mutated by hypothesis, either structurally
(a value replaced by one of another type or shape, a key dropped, a key added; the TOML or .npz
written again) or as bytes (cut short, bytes flipped, bytes inserted, a tail of NUL bytes); and a
sweep tries each key dropped and replaced by each of a list of archetypes. The property, for every
mutation: the loader returns a valid object, or raises `ConfigError` (the project's error for a bad
file) whose message is one line and names the file. Any other exception (KeyError, TypeError,
IndexError, struct.error, zipfile's, numpy's, UnicodeDecodeError, ...) is a traceback the operator
would see instead of a sentence, and fails the test.

Deterministic (derandomize, no example database) and short: the same examples every run.
"""

from __future__ import annotations

import copy
import io
import math
import shutil
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, currently_in_test_context, event, given, settings
from hypothesis import strategies as st

from helpers import REPO
from edge.background import BackgroundModel, load_background, save_background
from edge.colour import ColourClass, ColourModel, load_colours, save_colours
from edge.config import EdgeConfig, load_config
from hal import tomlw
from hal.calibration import Rig
from hal.errors import ConfigError
from hal.packetlog import PacketLog, read_log
from hal.take import Take
from host.robot.retarget import RobotProfile, load_profile

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# -- mutations ------------------------------------------------------------------------------------

# Values of other types and shapes than the ones a file holds, including the ones issue 12 saw.
SHAPES = st.sampled_from([
    [], {}, [[1, 2, 3], [4, 5, 6]], [1, 2], [1, 2, 3], [[1, 2, 3]] * 3, [[0, 0, 0]] * 3, [[1, 0, 0], [0, 1, 0]],
    ["a", "b"], [True, False], [[]], [{}], [[[1]]], {"a": 1}, -1, 0, 1, 2 ** 40, -(2 ** 63), 2 ** 63 - 1,
    0.5, -0.5, 1e308, -1e308, 1e-320, math.inf, -math.inf, math.nan, "", "x", "~nobody-blobcap/x", "\n", True,
    False, [math.nan, 1, 2], [math.inf, 0, 0], "²x240", "9" * 5000 + "x1",
])
SCALARS = st.one_of(st.booleans(), st.integers(min_value=-(2 ** 63), max_value=2 ** 63 - 1), st.floats(),
                    st.text(max_size=6))
KEYS = st.text("abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=8)
VALUES = st.one_of(SHAPES, st.recursive(SCALARS, lambda kids: st.lists(kids, max_size=4)
                                        | st.dictionaries(KEYS, kids, max_size=3), max_leaves=8))


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


def _get(obj: Any, path: tuple) -> Any:
    for k in path:
        obj = obj[k]
    return obj


def _keys(obj: Any) -> set[str]:
    return {p[-1] for p in _paths(obj) if p and isinstance(p[-1], str)}


@st.composite
def mutated(draw, base: dict, values=VALUES) -> dict:
    """`base` (parsed file data) with one to three replaced, dropped or added keys or items."""
    data = copy.deepcopy(base)
    known = sorted(_keys(base))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        op = draw(st.sampled_from(["replace", "drop", "add"]))
        inner = [p for p in paths if p]
        if op == "add" or not inner:
            table = _get(data, draw(st.sampled_from([p for p in paths if isinstance(_get(data, p), dict)])))
            table[draw(st.one_of(st.sampled_from(known), KEYS))] = copy.deepcopy(draw(values))
            continue
        path = draw(st.sampled_from(inner))
        parent = _get(data, path[:-1])
        if op == "drop":
            del parent[path[-1]]
        else:
            parent[path[-1]] = copy.deepcopy(draw(values))   # SHAPES' lists are shared: never mutate them
    return data


@st.composite
def damaged(draw, raw: bytes) -> bytes:
    """`raw` cut short, with bytes flipped, with bytes inserted, or ending in NUL bytes (what a
    crash can leave where the file system had allocated blocks the data never reached)."""
    op = draw(st.sampled_from(["truncate", "flip", "insert", "zeros"]))
    if op == "truncate":
        return raw[:draw(st.integers(0, max(0, len(raw) - 1)))]
    if op == "zeros":
        at = draw(st.integers(0, len(raw)))
        return raw[:at] + b"\0" * draw(st.sampled_from([1, 16, 4096, 140_000]))
    buf = bytearray(raw)
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(buf)))
        if op == "flip" and at < len(buf):
            buf[at] ^= draw(st.integers(1, 255))
        else:
            buf[at:at] = draw(st.binary(min_size=1, max_size=8))
    return bytes(buf)


def one_line_or_valid(load: Callable[[Path], Any], path: Path, names: Path | None = None) -> Any:
    """`load(path)`: its object, or None when it raised a one-line ConfigError naming the file.
    Any other exception propagates, and the example fails."""
    try:
        obj = load(path)
    except ConfigError as exc:
        msg = str(exc)
        assert "\n" not in msg and "\r" not in msg, f"a multi-line error: {msg!r}"
        assert str(names or path) in msg, f"the error does not name the file: {msg!r}"
        _outcome("refused")
        return None
    _outcome("loaded")
    return obj


def _outcome(what: str) -> None:
    """Counted by --hypothesis-show-statistics, to see that mutations both load and fail."""
    if currently_in_test_context():
        event(what)


def write_toml(path: Path, data: dict) -> None:
    path.write_text(tomlw.dumps(data), encoding="utf-8")


# Random mutations find what nobody thought of; this sweep makes sure of what one can think of:
# every key (of the first item of each list) dropped, and replaced by each of these in turn.
ARCHETYPES = ([], {}, [[1, 2, 3], [4, 5, 6]], [1, 2, 3], -1, 0, 2 ** 63 - 1, 1e308, math.inf, -math.inf, math.nan,
              "x", "~nobody-blobcap/x", "²x240", "9" * 5000 + "x1", True, [math.nan, 0, 0])


def sweep(base: dict) -> list[dict]:
    """Every single-key mutation of `base`: dropped, replaced by each archetype, plus an unknown key."""
    out = []
    for path in _paths(base):
        if any(isinstance(k, int) and k > 0 for k in path):
            continue
        if path:
            dropped = copy.deepcopy(base)
            del _get(dropped, path[:-1])[path[-1]]
            out.append(dropped)
            for value in ARCHETYPES:
                replaced = copy.deepcopy(base)
                _get(replaced, path[:-1])[path[-1]] = copy.deepcopy(value)
                out.append(replaced)
        if isinstance(_get(base, path), dict):
            added = copy.deepcopy(base)
            _get(added, path)["no_such_key"] = 1
            out.append(added)
    return out


def check_sweep(base: dict, path: Path, load: Callable[[Path], Any], check: Callable[[Any], None],
                names: Path | None = None) -> None:
    for data in sweep(base):
        write_toml(path, data)
        try:
            check(one_line_or_valid(load, path, names))
        except BaseException as exc:
            exc.add_note(f"mutated file: {tomlw.dumps(data)[:600]}")
            raise


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# -- the rig ------------------------------------------------------------------------------------

RIG_TEXT = (REPO / "deploy" / "rigs" / "sim-4cam.toml").read_text(encoding="utf-8")
RIG = tomllib.loads(RIG_TEXT)


def _check_rig(rig: Rig | None) -> None:
    if rig is not None:
        assert isinstance(rig, Rig) and len(rig) >= 1
        for cam in rig:
            assert cam.matrix.shape == (3, 3) and cam.rvec.shape == (3,) and cam.tvec.shape == (3,)
            cam.project(np.zeros((1, 3)))
            Rig.loads(rig.dumps())     # what loaded writes back and loads again


@pytest.mark.parametrize("text", ["size = [[1,2,3],[4,5,6]]", "translation = {}", "matrix = -1",
                                  "rotation = [[1,2,3],[4,5,6]]", "distortions = \"x\"", "size = [1e400, 2]"])
def test_rig_seen_in_issue_12(work, text):
    key = text.split(" =")[0]
    lines = [text if line.startswith(f"{key} =") else line for line in RIG_TEXT.splitlines()]
    (work / "issue.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=rf"^rig file .*issue\.toml: cam_00\.{key}(\[\d\])?: [^\n]+$"):
        Rig.load(work / "issue.toml")


def test_rig_sweep(work):
    check_sweep({"cam_00": RIG["cam_00"]}, work / "rig.toml", Rig.load, _check_rig)   # each camera is alike


@FUZZ
@given(data=mutated(RIG))
def test_rig_structure(work, data):
    write_toml(work / "rig.toml", data)
    _check_rig(one_line_or_valid(Rig.load, work / "rig.toml"))


@FUZZ
@given(raw=damaged(RIG_TEXT.encode()))
def test_rig_bytes(work, raw):
    (work / "rig.toml").write_bytes(raw)
    _check_rig(one_line_or_valid(Rig.load, work / "rig.toml"))


# -- the edge config -------------------------------------------------------------------------------

EDGE = tomllib.loads((REPO / "deploy" / "edge" / "edge-cam0.toml").read_text(encoding="utf-8"))
EDGE["calibrated_size"] = [640, 480]
EDGE["tracker"] = {"n_min": 8, "background_k_sigma": 4.0, "lut_bits": 8, "predict": True, "view_deg": 60.0}


def _check_edge(config: EdgeConfig | None) -> None:
    assert config is None or isinstance(config, EdgeConfig)


def test_edge_config_sweep(work):
    check_sweep(EDGE, work / "edge.toml", load_config, _check_edge)


@FUZZ
@given(data=mutated(EDGE))
def test_edge_config_structure(work, data):
    write_toml(work / "edge.toml", data)
    _check_edge(one_line_or_valid(load_config, work / "edge.toml"))


@FUZZ
@given(raw=damaged(tomlw.dumps(EDGE).encode()))
def test_edge_config_bytes(work, raw):
    (work / "edge.toml").write_bytes(raw)
    _check_edge(one_line_or_valid(load_config, work / "edge.toml"))


# -- the robot profile ----------------------------------------------------------------------------

PROFILES = {name: tomllib.loads((REPO / "deploy" / "robots" / name).read_text(encoding="utf-8"))
            for name in ("op3-xm430.toml", "rc17-maestro.toml")}


def _check_profile(profile: RobotProfile | None) -> None:
    if profile is not None:
        assert isinstance(profile, RobotProfile) and profile.units_per_rad.shape == (len(profile.servos),)


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_robot_profile_sweep(work, name):
    check_sweep(PROFILES[name], work / "robot.toml", load_profile, _check_profile)


@FUZZ
@given(data=st.sampled_from(sorted(PROFILES)).flatmap(lambda name: mutated(PROFILES[name])))
def test_robot_profile_structure(work, data):
    write_toml(work / "robot.toml", data)
    _check_profile(one_line_or_valid(load_profile, work / "robot.toml"))


@FUZZ
@given(raw=damaged((REPO / "deploy" / "robots" / "rc17-maestro.toml").read_bytes()))
def test_robot_profile_bytes(work, raw):
    (work / "robot.toml").write_bytes(raw)
    _check_profile(one_line_or_valid(load_profile, work / "robot.toml"))


# -- colours ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def colours_text(work) -> str:
    model = ColourModel((ColourClass("skin", ((0.001, 0.0, -0.001), (1.2, 0.9, 0.7)), 400.0, 20.0, 250.0),
                         ColourClass("shirt", ((0.0, 0.0, 0.0), (0.5, 0.6, 1.4)), 300.0)))
    save_colours(model, work / "colours.toml")
    return (work / "colours.toml").read_text(encoding="utf-8")


def _check_colours(model: ColourModel | None) -> None:
    assert model is None or (isinstance(model, ColourModel) and len(model.classes) >= 1)


def test_colours_sweep(work, colours_text):
    check_sweep(tomllib.loads(colours_text), work / "colours.toml", load_colours, _check_colours)


@FUZZ
@given(data=st.data())
def test_colours_structure(work, colours_text, data):
    write_toml(work / "colours.toml", data.draw(mutated(tomllib.loads(colours_text))))
    _check_colours(one_line_or_valid(load_colours, work / "colours.toml"))


@FUZZ
@given(data=st.data())
def test_colours_bytes(work, colours_text, data):
    (work / "colours.toml").write_bytes(data.draw(damaged(colours_text.encode())))
    _check_colours(one_line_or_valid(load_colours, work / "colours.toml"))


# -- the background (.npz) -------------------------------------------------------------------------

# Arrays of other shapes, dtypes and kinds than a model's, for its members.
ARRAY_ARCHETYPES = (
    np.zeros((4, 5, 3), np.float32), np.zeros((5, 4, 3), np.float32), np.zeros((4, 5), np.float32),
    np.zeros((4, 5, 3), np.float64), np.zeros((4, 5, 3), np.uint8), np.full((4, 5, 3), np.nan, np.float32),
    np.zeros((0, 5, 3), np.float32), np.zeros(3), np.array("text"), np.array(["a", "b"]), np.array(b"bytes"),
    np.int64(-1), np.int64(0), np.int64(2 ** 40), np.float64(np.nan), np.float64(np.inf), np.array([1, 2]),
    np.array(True), np.array(3 + 4j), np.zeros((2, 2), [("a", "<i4"), ("b", "<f8")]),
    np.array("blobcap-background"),
)
ARRAYS = st.one_of(st.sampled_from(ARRAY_ARCHETYPES), st.integers(-(2 ** 63), 2 ** 63 - 1).map(np.int64),
                   st.text(max_size=8).map(np.array))


@pytest.fixture(scope="module")
def background(work) -> tuple[Path, bytes, dict[str, np.ndarray]]:
    rng = np.random.default_rng(1)
    model = BackgroundModel(rng.uniform(0, 255, (4, 5, 3)).astype(np.float32),
                            rng.uniform(0, 9, (4, 5, 3)).astype(np.float32), 7, "sim://?camera=0")
    path = work / "background.npz"
    save_background(model, path)
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return path, path.read_bytes(), arrays


def _check_background(model: BackgroundModel | None) -> None:
    if model is not None:
        assert isinstance(model, BackgroundModel) and model.mean.shape == model.spread.shape
        assert model.mean.ndim == 3 and model.frames >= 1


@FUZZ
@given(data=st.data())
def test_background_structure(background, data):
    path, _, arrays = background
    arrays = dict(arrays)
    for _ in range(data.draw(st.integers(1, 3))):
        op = data.draw(st.sampled_from(["replace", "drop", "add"]))
        if op == "add" or not arrays:
            arrays[data.draw(st.one_of(st.sampled_from(["kind", "version", "width", "height", "frames", "camera",
                                                       "mean", "spread"]), KEYS))] = data.draw(ARRAYS)
        elif op == "drop":
            del arrays[data.draw(st.sampled_from(sorted(arrays)))]
        else:
            arrays[data.draw(st.sampled_from(sorted(arrays)))] = data.draw(ARRAYS)
    save = np.savez_compressed if data.draw(st.booleans()) else np.savez
    with open(path, "wb") as f:
        save(f, **arrays)
    _check_background(one_line_or_valid(load_background, path))


def test_background_sweep(background):
    path, _, arrays = background
    for key in [*arrays, "no_such_key"]:
        for value in [None, *ARRAY_ARCHETYPES]:
            mutated_arrays = {k: v for k, v in arrays.items() if k != key}
            if value is not None:
                mutated_arrays[key] = value
            with open(path, "wb") as f:
                np.savez(f, **mutated_arrays)
            _check_background(one_line_or_valid(load_background, path))


@FUZZ
@given(data=st.data())
def test_background_bytes(background, data):
    path, raw, _ = background
    path.write_bytes(data.draw(damaged(raw)))
    _check_background(one_line_or_valid(load_background, path))


def test_background_that_is_not_an_npz(work):
    np.save(work / "bare.npy", np.zeros(3))
    shutil.copy(work / "bare.npy", work / "bare.npz")
    with pytest.raises(ConfigError, match="bare array"):
        load_background(work / "bare.npz")
    np.savez(work / "pickled.npz", kind=np.array([{"a": 1}], dtype=object))
    assert one_line_or_valid(load_background, work / "pickled.npz") is None


# -- packet-log recordings -------------------------------------------------------------------------

GOLDEN_LOG = bytes.fromhex("".join((REPO / "tests" / "fixtures" / "packet_log_v1.hex").read_text().split()))


def _check_log(log: PacketLog | None) -> None:
    assert log is None or isinstance(log, PacketLog)


@FUZZ
@given(raw=damaged(GOLDEN_LOG))
def test_packet_log_bytes(work, raw):
    (work / "packets.bclog").write_bytes(raw)
    _check_log(one_line_or_valid(read_log, work / "packets.bclog"))


# -- takes ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def take(work) -> tuple[Path, dict[str, bytes]]:
    from camera_helpers import FakeSimCamera
    from hal import take as takes

    path = work / "take"
    takes.record(FakeSimCamera(), path, 3)
    files = {name: (path / name).read_bytes() for name in ("take.toml", "timestamps.csv", "truth.npz", "rig.toml")}
    return path, files


def _check_take(take: Take | None) -> None:
    if take is not None:
        assert isinstance(take, Take) and len(take.t_capture_ns) == len(take.seq) == len(take)
        assert take.info.size[0] >= 1 and take.info.size[1] >= 1 and take.info.fps > 0
        for i in range(len(take)):
            take.truth(i, labels=False)


def test_take_manifest_sweep(take):
    path, files = take
    try:
        check_sweep(tomllib.loads(files["take.toml"].decode()), path / "take.toml", lambda p: Take(p.parent),
                    _check_take, names=path)
    finally:
        (path / "take.toml").write_bytes(files["take.toml"])


@FUZZ
@given(data=st.data())
def test_take_manifest_structure(take, data):
    path, files = take
    manifest = tomllib.loads(files["take.toml"].decode())
    try:
        write_toml(path / "take.toml", data.draw(mutated(manifest)))
        _check_take(one_line_or_valid(Take, path))
    finally:
        (path / "take.toml").write_bytes(files["take.toml"])


@FUZZ
@given(data=st.data())
def test_take_bytes(take, data):
    path, files = take
    name = data.draw(st.sampled_from(sorted(files)))
    try:
        (path / name).write_bytes(data.draw(damaged(files[name])))
        _check_take(one_line_or_valid(Take, path))
    finally:
        (path / name).write_bytes(files[name])


def test_take_truth_sweep(take):
    path, files = take
    with np.load(io.BytesIO(files["truth.npz"])) as npz:
        arrays = {k: npz[k] for k in npz.files}
    try:
        for key, right in arrays.items():
            for value in [None, *ARRAY_ARCHETYPES, right[:1], right[..., :1], right[0], right[:0]]:
                mutated_arrays = {k: v for k, v in arrays.items() if k != key}
                if value is not None:
                    mutated_arrays[key] = value
                with open(path / "truth.npz", "wb") as f:
                    np.savez(f, **mutated_arrays)
                _check_take(one_line_or_valid(Take, path))
    finally:
        (path / "truth.npz").write_bytes(files["truth.npz"])


@FUZZ
@given(data=st.data())
def test_take_truth_structure(take, data):
    path, files = take
    with np.load(io.BytesIO(files["truth.npz"])) as npz:
        arrays = {k: npz[k] for k in npz.files}
    original = dict(arrays)
    for _ in range(data.draw(st.integers(1, 2))):
        key = data.draw(st.sampled_from(sorted(arrays)))
        if data.draw(st.booleans()):
            del arrays[key]
        else:
            right = original[key]     # the right array cut to other lengths or shapes
            arrays[key] = data.draw(st.one_of(ARRAYS, st.sampled_from([right[:1], right[..., :1], right[0],
                                                                        right.astype(np.float32), right[:0]])))
        if not arrays:
            break
    try:
        with open(path / "truth.npz", "wb") as f:
            np.savez(f, **arrays)
        _check_take(one_line_or_valid(Take, path))
    finally:
        (path / "truth.npz").write_bytes(files["truth.npz"])


@pytest.mark.parametrize("line, says", [("width = inf", "width: inf is not an integer >= 1"),
                                        ("closed = \"false\"", "closed: expected true or false, got 'false'"),
                                        ("fps = -30.0", "fps: -30.0 is not a frame rate above 0"),
                                        ("frames = -1", "frames: -1 is not an integer >= 0")])
def test_take_manifest_values_are_checked(take, line, says):
    path, files = take
    key = line.split(" =")[0]
    text = "\n".join(line if row.startswith(f"{key} =") else row for row in files["take.toml"].decode().splitlines())
    try:
        (path / "take.toml").write_text(text + "\n", encoding="utf-8")
        with pytest.raises(ConfigError, match=f"take {path}: take.toml: {says}"):
            Take(path)
    finally:
        (path / "take.toml").write_bytes(files["take.toml"])


def test_take_timestamps_ending_in_nul_bytes(take):
    """A crash can leave a file's tail as NUL bytes; 128 KiB of them were csv.Error, not this."""
    path, files = take
    try:
        (path / "timestamps.csv").write_bytes(files["timestamps.csv"] + b"\0" * 140_000)
        with pytest.raises(ConfigError, match=f"take {path}: cannot read timestamps.csv"):
            Take(path)
    finally:
        (path / "timestamps.csv").write_bytes(files["timestamps.csv"])

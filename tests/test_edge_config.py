# SPDX-License-Identifier: MIT
"""EdgeConfig: the deploy examples load, values are validated, errors name the key and the file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from helpers import REPO
from edge.blobs import TrackerConfig
from edge.config import EdgeConfig, load_config, override, parse_size, processing_size_for
from hal.camera import parse_camera_url
from hal.errors import BadURL, ConfigError

DEPLOY = REPO / "deploy"


def write(tmp_path: Path, text: str, name: str = "edge.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_the_deploy_examples_load_and_differ_only_in_the_camera():
    cam = load_config(DEPLOY / "edge" / "edge-cam0.toml").require()
    sim = load_config(DEPLOY / "edge" / "edge-sim0.toml").require()
    assert parse_camera_url(cam.camera).scheme == "v4l2"
    assert parse_camera_url(sim.camera).scheme == "sim"
    assert dataclasses.replace(sim, camera=cam.camera) == cam
    assert cam.camera_id == 0 and cam.processing_size is None and cam.calibrated_size is None
    assert cam.host.startswith("udp://") and cam.background.is_absolute() and cam.colours.is_absolute()
    assert cam.tracker == TrackerConfig()


def test_the_examples_commented_tracker_keys_are_real_and_show_the_defaults(tmp_path):
    """Uncommenting a [tracker] line of the example must load and change nothing (no drift)."""
    text = (DEPLOY / "edge" / "edge-cam0.toml").read_text()
    head, _, tracker = text.partition("\n[tracker]\n")
    lines = [line[2:] for line in tracker.splitlines() if line.startswith("# ") and " = " in line.split("#")[1]]
    assert len(lines) >= 3
    path = write(tmp_path, head + "\n[tracker]\n" + "\n".join(lines) + "\n")
    assert load_config(path).tracker == TrackerConfig()


def test_the_systemd_unit_runs_the_instance_config():
    unit = (DEPLOY / "systemd" / "blobcap-edge@.service").read_text()
    exec_start = [line for line in unit.splitlines() if line.startswith("ExecStart=")]
    assert len(exec_start) == 1
    assert exec_start[0].endswith("/blobcap-edge run --config /etc/blobcap/edge-%i.toml")
    assert "KillSignal=SIGTERM" in unit and "[Install]" in unit


def test_defaults_and_a_full_file(tmp_path):
    path = write(tmp_path, """
camera = "sim://?camera=1"
camera_id = 1
host = "udp://127.0.0.1:5005"
background = "models/bg.npz"
colours = "/abs/colours.toml"
processing_size = [160, 120]
calibrated_size = [1280, 960]
stats_interval_s = 2
reopen_initial_s = 0.25
reopen_max_s = 4.0
""")
    cfg = load_config(path)
    assert cfg.camera == "sim://?camera=1" and cfg.camera_id == 1 and cfg.host == "udp://127.0.0.1:5005"
    # Relative paths in a file are relative to the file, so a config and its models move together.
    assert cfg.background == tmp_path / "models" / "bg.npz"
    assert cfg.colours == Path("/abs/colours.toml")
    assert cfg.processing_size == (160, 120) and cfg.calibrated_size == (1280, 960)
    assert cfg.stats_interval_s == 2.0 and isinstance(cfg.stats_interval_s, float)
    assert (cfg.reopen_initial_s, cfg.reopen_max_s) == (0.25, 4.0)
    empty = load_config(write(tmp_path, "", "empty.toml"))
    assert empty == EdgeConfig()
    assert EdgeConfig().processing_size is None and EdgeConfig().stats_interval_s > 0


def test_the_tracker_table_fills_tracker_config(tmp_path):
    field = dataclasses.fields(TrackerConfig)[0]
    value = getattr(TrackerConfig(), field.name)
    text = f"[tracker]\n{field.name} = {str(value).lower() if isinstance(value, bool) else repr(value)}\n"
    assert load_config(write(tmp_path, text)).tracker == TrackerConfig(**{field.name: value})


def test_unknown_keys_are_one_line_naming_the_key_and_the_file(tmp_path):
    path = write(tmp_path, 'camera = "sim://"\nprocesing_size = [320, 240]\n')
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    text = one_line(exc)
    assert str(path) in text and "'procesing_size'" in text and "processing_size" in text
    path = write(tmp_path, "[tracker]\nno_such_knob = 3\n", "t.toml")
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    text = one_line(exc)
    assert text.startswith(f"edge config {path}: tracker: unknown key 'no_such_knob'")


@pytest.mark.parametrize("text, words", [
    ("camera_id = -1", ["camera_id", "0..65535"]),
    ("camera_id = true", ["camera_id"]),
    ("processing_size = [0, 240]", ["processing_size", "1..65535"]),
    ("processing_size = [320]", ["processing_size: expected [WIDTH, HEIGHT]"]),
    ("processing_size = '320x240x3'", ["processing_size: '320x240x3' is not WIDTHxHEIGHT"]),
    ("calibrated_size = 'big'", ["big", "WIDTHxHEIGHT"]),
    ("stats_interval_s = 0", ["stats_interval_s", "above 0"]),
    ("stats_interval_s = 'often'", ["stats_interval_s: expected a number, got 'often'"]),
    ("stats_interval_s = nan", ["stats_interval_s", "not a number"]),
    ("reopen_initial_s = 2.0\nreopen_max_s = 1.0", ["reopen_max_s", "below reopen_initial_s"]),
    ("host = 'tcp://10.0.0.1:5005'", ["tcp://", "udp://"]),
    ("camera = 'dev/video0'", ["dev/video0", "scheme://"]),
    ("background = 3", ["background: expected a path"]),
    ("background = '~nobody-blobcap/bg.npz'", ["background:", "no such user"]),
    ("camera_id = 'x'", ["camera_id: expected an integer"]),
    ("tracker = 3", ["tracker: expected a table"]),
    ("[tracker]\nn_min = 0", ["tracker", "n_min"]),
    ("camera = [", ["not valid TOML"]),
])
def test_bad_values_are_one_line_naming_the_file(tmp_path, text, words):
    path = write(tmp_path, text + "\n")
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    line = one_line(exc)
    assert line.startswith(f"edge config {path}: ")
    for word in words:
        assert word in line


def test_a_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found") as exc:
        load_config(tmp_path / "nope.toml")
    assert str(tmp_path / "nope.toml") in one_line(exc)


def test_options_override_the_file(tmp_path):
    cfg = load_config(write(tmp_path, 'camera = "sim://?camera=0"\ncamera_id = 0\nprocessing_size = [160, 120]\n'))
    over = override(cfg, camera="sim://?camera=2", camera_id=2, host=None, processing_size=parse_size("640x480"))
    assert over.camera == "sim://?camera=2" and over.camera_id == 2 and over.host == ""
    assert over.processing_size == (640, 480)
    assert override(cfg) is cfg and override(cfg, host=None) is cfg
    with pytest.raises(BadURL):
        override(cfg, host="serial:///dev/ttyUSB0")
    with pytest.raises(TypeError):
        override(cfg, cameras=3)


def test_require_says_what_is_missing_and_how_to_give_it():
    with pytest.raises(ConfigError) as exc:
        EdgeConfig(camera="sim://", host="udp://127.0.0.1:5005").require()
    text = one_line(exc)
    assert "--camera-id N" in text and "--background FILE" in text and "--colours FILE" in text
    assert "--camera URL" not in text and "--config" in text
    full = EdgeConfig(camera="sim://", camera_id=0, host="mem://x", background=Path("b"), colours=Path("c"))
    assert full.require() is full


@pytest.mark.parametrize("text, size", [("320x240", (320, 240)), ("640×480", (640, 480)), (" 64 X 48 ", (64, 48))])
def test_parse_size(text, size):
    assert parse_size(text) == size


@pytest.mark.parametrize("text", ["320", "320x", "x240", "0x240", "320x240x3", "-1x5", "axb"])
def test_parse_size_rejects(text):
    with pytest.raises(ConfigError):
        parse_size(text)


@pytest.mark.parametrize("camera, expected", [((640, 480), (320, 240)), ((1088, 1920), (208, 368)),
                                              ((1920, 1080), (370, 208)), ((160, 120), (160, 120))])
def test_the_default_processing_size_keeps_the_cameras_aspect_at_the_papers_area(camera, expected):
    size, warning = processing_size_for(camera)
    assert size == expected and warning is None
    assert abs((size[0] / size[1]) / (camera[0] / camera[1]) - 1) < 0.02
    assert size[0] * size[1] <= max(320 * 240 * 1.02, camera[0] * camera[1])


def test_a_processing_size_that_squeezes_the_camera_is_used_with_a_warning_naming_the_aspect_kept_one():
    size, warning = processing_size_for((1088, 1920), (320, 240))
    assert size == (320, 240)
    assert "2.35:1" in warning and "208x368" in warning
    assert processing_size_for((640, 480), (160, 120)) == ((160, 120), None)

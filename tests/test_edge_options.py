# SPDX-License-Identifier: MIT
"""blobcap-edge's options checked before anything starts, in one format (issue 13): a mistyped
camera option is one line naming the URL, the option and the nearest known one, for every camera
backend, when the URL is parsed (the command line, an edge config); --frames counts from 1."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.config import EdgeConfig
from hal.camera import parse_camera_url
from hal.errors import BadURL

EDGE = [sys.executable, "-c", "from edge.cli import main; main()"]

MISTYPED = [
    ("sim://?camra=0", "camera sim://?camra=0: unknown option 'camra' (did you mean 'camera'?)"),
    ("v4l2:///dev/video0?fsp=30", "camera v4l2:///dev/video0?fsp=30: unknown option 'fsp' (did you mean 'fps'?)"),
    ("usb://1415:2000?serail=A1", "camera usb://1415:2000?serail=A1: unknown option 'serail' (did you mean 'serial'?)"),
    ("replay://take/cam0?rat=max", "camera replay://take/cam0?rat=max: unknown option 'rat' (did you mean 'rate'?)"),
]


@pytest.mark.parametrize("url, line", MISTYPED)
def test_a_mistyped_camera_option_is_one_line_naming_the_nearest(url, line):
    with pytest.raises(BadURL) as info:
        parse_camera_url(url)
    assert str(info.value) == line


def test_an_option_like_none_lists_the_known_ones():
    with pytest.raises(BadURL) as info:
        parse_camera_url("usb://1415:2000?zzz=1")
    assert str(info.value) == ("camera usb://1415:2000?zzz=1: unknown option 'zzz' (known: serial, index, backend, "
                               "camera, motion, performer, mode, fps, pixel_format, exposure, gain, wb, trigger)")


@pytest.mark.parametrize("url, line", MISTYPED)
def test_the_edge_config_checks_the_camera_options_when_made(url, line):
    with pytest.raises(BadURL) as info:
        EdgeConfig(camera=url)
    assert str(info.value) == line


def test_the_edge_config_file_names_itself_and_the_mistyped_option(tmp_path):
    from edge.config import load_config
    from hal.errors import ConfigError

    path = tmp_path / "edge.toml"
    path.write_text('camera = "sim://?camra=0"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == f"edge config {path}: {MISTYPED[0][1]}"


def _edge(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*EDGE, *args], capture_output=True, text=True, timeout=120)


def test_run_names_the_mistyped_option_before_the_missing_models():
    """It used to say the background was missing, and suggest capturing one with the typo."""
    result = _edge("run", "--camera", "sim://?camra=0")
    assert result.returncode == 1
    assert result.stderr.splitlines() == [f"blobcap-edge: error: {MISTYPED[0][1]}"]


def test_record_names_the_mistyped_option_before_it_opens_the_clock_sync(tmp_path):
    # Port 9 (discard) never answers: were the sync opened first, this would wait 5 s and fail on it.
    result = _edge("record", "--camera", "sim://?camra=0", "--out", str(tmp_path / "take"),
                   "--sync", "udp://127.0.0.1:9")
    assert result.returncode == 1
    assert result.stderr.splitlines() == [f"blobcap-edge: error: {MISTYPED[0][1]}"]
    assert not (tmp_path / "take").exists()


@pytest.mark.parametrize("command", [["run"], ["record", "--camera", "sim://?camera=0", "--out", "t"]])
def test_frames_counts_from_one(command):
    result = CliRunner().invoke(app, [*command, "--frames", "0"])
    assert result.exit_code == 2
    assert result.output.strip().splitlines()[-1] == \
        "Error: Invalid value for '--frames' / '-n': Input should be greater than or equal to 1"

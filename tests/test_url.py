# SPDX-License-Identifier: MIT
"""The one URL grammar: parsing, defaults, and errors that say what to write instead."""

from __future__ import annotations

import pytest

from hal.errors import BadURL
from hal.url import Opt, Scheme, build, parse, split

CAM = Scheme(
    name="cam",
    target="/dev/videoN",
    target_required=True,
    options={
        "width": Opt(int, 640, "image width px", min=1),
        "fps": Opt(float, 30.0, "frames per second", min=0.1),
        "rate": Opt(str, "realtime", "pacing", choices=("realtime", "max")),
        "loop": Opt(bool, False, "start again at the end"),
    },
)
SIM = Scheme(name="sim", options={"camera": Opt(int, 0, "index in the rig", min=0)})
SCHEMES = {"cam": CAM, "sim": SIM}


def test_parse_fills_defaults_and_converts_types():
    url = parse("cam:///dev/video0?width=320&loop=1", SCHEMES)
    assert url.scheme == "cam" and url.target == "/dev/video0"
    assert url["width"] == 320 and url["fps"] == 30.0 and url["loop"] is True and url["rate"] == "realtime"
    assert url.given == {"width", "loop"}


def test_netloc_and_path_join_into_the_target():
    assert split("replay://take/cam0?rate=max") == ("replay", "take/cam0", [("rate", "max")])
    assert split("udp://10.0.0.2:5005")[1] == "10.0.0.2:5005"
    assert split("sim://?camera=2")[1] == ""


@pytest.mark.parametrize("bool_text, value", [("on", True), ("off", False), ("true", True), ("0", False)])
def test_bool_spellings(bool_text, value):
    assert parse(f"cam:///dev/video0?loop={bool_text}", SCHEMES)["loop"] is value


def test_unknown_scheme_lists_known_schemes():
    with pytest.raises(BadURL, match=r"unknown scheme nope://; known: cam://, sim://"):
        parse("nope://x", SCHEMES)


def test_unknown_option_names_the_url_and_the_nearest_known_option():
    # One line with the one word to fix; the whole form would bury it (issue 13).
    with pytest.raises(BadURL) as exc:
        parse("cam:///dev/video0?widht=3", SCHEMES, kind="camera")
    assert str(exc.value) == "camera cam:///dev/video0?widht=3: unknown option 'widht' (did you mean 'width'?)"
    with pytest.raises(BadURL) as exc:
        parse("sim://?zzz=3", SCHEMES)
    assert str(exc.value) == "device sim://?zzz=3: unknown option 'zzz' (known: camera)"


def test_a_bad_value_gives_form_and_options():
    with pytest.raises(BadURL) as exc:
        parse("cam:///dev/video0?width=abc", SCHEMES)
    msg = str(exc.value)
    assert "expected cam:///dev/videoN[?width=INT&fps=NUM&rate=realtime|max&loop=0|1]" in msg
    assert "width (image width px, default 640)" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("text, why", [
    ("cam:///dev/video0?width=abc", "width='abc' is not an integer"),
    ("cam:///dev/video0?width=0", "below the minimum 1"),
    ("cam:///dev/video0?fps=nan", "not a finite number"),
    ("cam:///dev/video0?rate=fast", "rate='fast' is not one of realtime|max"),
    ("cam:///dev/video0?loop=maybe", "not one of 0|1|on|off"),
    ("cam:///dev/video0?width=1&width=2", "given twice"),
    ("cam:///dev/video0?width", "has no value"),
    ("cam://?width=3", "needs a target"),
    ("sim://somewhere", "takes no target"),
    ("no-scheme-here", "expected the form scheme://"),
])
def test_bad_values_are_named(text, why):
    with pytest.raises(BadURL, match=why.replace("?", r"\?").replace("|", r"\|")):
        parse(text, SCHEMES)


def test_bad_url_is_also_a_value_error():
    with pytest.raises(ValueError):
        parse("cam://", SCHEMES)


def test_build_round_trips_through_parse():
    text = build("cam", "/dev/video0", width=320, loop=True, fps=None)
    assert text == "cam:///dev/video0?width=320&loop=1"
    assert parse(text, SCHEMES)["width"] == 320
    assert build("replay", "", rig="deploy/rigs/a.toml") == "replay://?rig=deploy/rigs/a.toml"

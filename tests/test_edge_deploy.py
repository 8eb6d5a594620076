# SPDX-License-Identifier: MIT
"""Deploying edges: `blobcap-edge config from-rig` (edge.deploy) and the agent under systemd.

The configs are made from both rigs in deploy/rigs/ and must load as `run --config` loads them;
the agent runs as its own process with $NOTIFY_SOCKET pointing at a datagram socket in tmp, the
way systemd starts a Type=notify unit.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tomllib
from pathlib import Path, PurePosixPath

import pytest
from typer.testing import CliRunner

from helpers import REPO

from edge.cli import app
from edge.config import load_config
from edge.deploy import PLACEHOLDER_CAMERA, edge_configs
from hal.calibration import Rig
from hal.errors import ConfigError

runner = CliRunner()
RIGS = sorted((REPO / "deploy/rigs").glob("*.toml"))
HOST = "udp://192.168.1.10:5005"


def from_rig(*args: str):
    return runner.invoke(app, ["config", "from-rig", *args])


@pytest.mark.parametrize("rig_path", RIGS, ids=lambda p: p.stem)
def test_one_loadable_config_per_rig_camera(rig_path, tmp_path):
    rig = Rig.load(rig_path)
    result = from_rig(str(rig_path), "--host", HOST, "--out", str(tmp_path / "edges"),
                      "--camera", f"{rig.names[1]}=sim://?camera=1")
    assert result.exit_code == 0, result.output
    written = sorted(p.name for p in (tmp_path / "edges").iterdir())
    assert written == sorted(f"edge-{name}.toml" for name in rig.names)   # nothing else (no .part left)
    for camera_id, cam in enumerate(rig):
        path = tmp_path / "edges" / f"edge-{cam.name}.toml"
        config = load_config(path)
        assert config.camera_id == camera_id                 # the rig's order is the host's camera ids
        assert config.host == HOST and config.key == Path("/etc/blobcap/rig.key")
        assert config.background == Path(f"/var/lib/blobcap/{cam.name}/background.npz")
        assert config.colours == Path(f"/var/lib/blobcap/{cam.name}/colours.toml")
        assert config.calibrated_size == tuple(cam.size)
        text = path.read_text()
        if camera_id == 1:
            assert config.camera == "sim://?camera=1" and "PLACEHOLDER" not in text
        else:
            assert config.camera == PLACEHOLDER_CAMERA
            # Marked in the file, right above the line to edit.
            assert "# PLACEHOLDER: edit this to the camera's URL" in text.split("camera = ")[0]
        assert f"blobcap-edge@{cam.name}" in text and config.require() is config
    lines = result.stdout.splitlines()
    assert len(lines) == len(rig) and sum("placeholder" in line for line in lines) == len(rig) - 1


def test_the_files_say_how_they_were_made(tmp_path):
    rig_path = RIGS[0]
    assert from_rig(str(rig_path), "--host", HOST, "--out", str(tmp_path), "--key", "/srv/k.key").exit_code == 0
    text = (tmp_path / "edge-cam_00.toml").read_text()
    assert (f"# Made by: blobcap-edge config from-rig {rig_path} --host {HOST} --out {tmp_path} --key /srv/k.key"
            in text)
    assert tomllib.loads(text)["key"] == "/srv/k.key"


def test_existing_files_are_kept_without_force(tmp_path):
    rig_path = REPO / "deploy/rigs/sim-4cam.toml"
    assert from_rig(str(rig_path), "--host", HOST, "--out", str(tmp_path)).exit_code == 0
    edited = tmp_path / "edge-cam_02.toml"
    edited.write_text(edited.read_text().replace(PLACEHOLDER_CAMERA, "sim://?camera=2"))
    before = {p.name: p.read_text() for p in tmp_path.iterdir()}
    refused = from_rig(str(rig_path), "--host", "udp://10.0.0.1:5005", "--out", str(tmp_path))
    assert refused.exit_code == 1
    assert str(refused.exception) == (f"--out {tmp_path}: edge-cam_00.toml, edge-cam_01.toml, edge-cam_02.toml, "
                                      f"edge-cam_03.toml already there; give --force to replace them")
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == before        # nothing written
    forced = from_rig(str(rig_path), "--host", "udp://10.0.0.1:5005", "--out", str(tmp_path), "--force")
    assert forced.exit_code == 0, forced.output
    assert load_config(edited).host == "udp://10.0.0.1:5005" and load_config(edited).camera == PLACEHOLDER_CAMERA


@pytest.mark.parametrize("args, words", [
    (["--host", "tcp://h:1"], "--host: bad host link URL 'tcp://h:1'"),
    (["--host", HOST, "--camera", "cam_9=sim://"], "no camera 'cam_9' in the rig; its cameras: cam_00, cam_01"),
    (["--host", HOST, "--camera", "cam_00"], "--camera 'cam_00' is not NAME=URL"),
    (["--host", HOST, "--camera", "cam_00=bogus"], "--camera cam_00=...: bad device URL 'bogus'"),
    (["--host", HOST, "--camera", "cam_00=sim://", "--camera", "cam_00=sim://?camera=1"], "given twice"),
])
def test_bad_options_are_one_line_and_write_nothing(tmp_path, args, words):
    result = from_rig(str(RIGS[0]), "--out", str(tmp_path / "out"), *args)
    assert result.exit_code == 1 and words in str(result.exception), result.exception
    assert not (tmp_path / "out").exists()


def test_a_rig_camera_name_that_is_no_unit_instance_is_refused():
    rig = Rig.load(RIGS[0])
    bad = Rig.of([rig[0].__class__(**{**rig[0].__dict__, "name": "left wall"})])
    with pytest.raises(ConfigError, match="rig camera 'left wall': the name is also its config file"):
        edge_configs(bad, host=HOST)


def test_without_a_key_the_files_have_none(tmp_path):
    files = edge_configs(Rig.load(RIGS[0]), host=HOST, key=None, state_dir=PurePosixPath("/srv/models"))
    path = tmp_path / files[0].file_name
    path.write_text(files[0].text)
    config = load_config(path)
    assert config.key is None and config.background == Path("/srv/models/cam_00/background.npz")


# -- the agent under systemd ------------------------------------------------------------------

@pytest.fixture(scope="module")
def models(tmp_path_factory) -> tuple[Path, Path]:
    """(background, colours) files for sim camera 0, made with the library as the CLI makes them."""
    from edge.background import build_background, save_background
    from edge.colour import learn, save_colours, take_samples
    from hal import take as takes
    from hal.camera import open_camera

    d = tmp_path_factory.mktemp("models")
    with open_camera("sim://?camera=0&performer=off&rate=max") as cam:
        save_background(build_background((cam.read().image for _ in range(4)), camera="sim://"), d / "bg.npz")
    with open_camera("sim://?camera=0&motion=exercise&rate=max") as cam:
        takes.record(cam, d / "take", 6)
    save_colours(learn(take_samples(d / "take")), d / "colours.toml")
    return d / "bg.npz", d / "colours.toml"


def test_the_agent_process_tells_systemd_ready_watchdog_and_stopping(models, tmp_path):
    bg, colours = models
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(0.5)
    files = edge_configs(Rig.load(REPO / "deploy/rigs/sim-4cam.toml"), host="udp://127.0.0.1:9", key=None,
                         cameras={"cam_00": "sim://?camera=0&motion=exercise"})
    config = tmp_path / files[0].file_name
    config.write_text(files[0].text)
    # As systemd starts a Type=notify unit with WatchdogSec=1 (a ping every 0.5 s at most).
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1000000"}
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.run([sys.executable, "-c", "from edge.cli import main; main()", "run", "--config", str(config),
                           "--background", str(bg), "--colours", str(colours), "--frames", "45",
                           "--stats-interval", "0.5"], env=env, capture_output=True, text=True, timeout=120)
    got = []
    while True:
        try:
            got.append(notify.recv(4096))
        except TimeoutError:
            break
    notify.close()
    assert proc.returncode == 0, proc.stderr
    assert got[0] == b"READY=1\nSTATUS=camera 0: sim://?camera=0&motion=exercise -> udp://127.0.0.1:9", got
    assert got[-1] == b"STOPPING=1"
    # 45 frames at 30 fps: 1.5 s, a ping per 0.5 s at most.
    assert 1 <= got.count(b"WATCHDOG=1") <= 5, got
    assert any(m.startswith(b"STATUS=") and b" fps, latency " in m for m in got), got

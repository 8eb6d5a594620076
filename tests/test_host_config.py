# SPDX-License-Identifier: MIT
"""host.config and `blobcap-host run --config`: one configuration tree, the file overridden by
the options, printed and read back; mistakes named before anything starts; run from a file."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from console_helpers import synthetic_packets
from hal.calibration import Rig
from hal.clock import SystemClock
from hal.errors import ConfigError
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import encode
from helpers import REPO, Child, free_udp_port
from host import config as host_config
from host.config import HostConfig

HOST_CONFIGS = sorted((REPO / "deploy" / "host").glob("*.toml"))


def cli(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


@pytest.mark.parametrize("path", HOST_CONFIGS, ids=lambda p: p.name)
def test_every_example_host_config_loads_and_prints_back_to_the_same_tree(path, tmp_path):
    cfg = host_config.load(path)
    assert cfg.rig is not None and cfg.rig.is_absolute()     # relative to the file, not the working folder
    printed = cli("run", "--config", str(path), "--print-config", cwd=tmp_path)
    assert printed.returncode == 0, printed.stderr
    again = tmp_path / "effective.toml"
    again.write_text(printed.stdout)
    assert host_config.load(again) == cfg


def test_options_override_the_file_and_the_rest_of_the_file_holds(tmp_path):
    path = REPO / "deploy" / "host" / "sim-4cam.toml"
    out = cli("run", "--config", str(path), "--fps", "60", "--fusion", "paper", "--no-console", "--print-config")
    assert out.returncode == 0, out.stderr
    data = tomllib.loads(out.stdout)
    assert data["pipeline"]["receiver"]["fps"] == 60.0 and data["pipeline"]["fusion"]["method"] == "paper"
    assert data["console"]["serve"] is False
    assert data["listen"] == "udp://127.0.0.1:5005"               # from the file
    assert data["pipeline"]["identity"]["enabled"] is True        # a default, printed too
    # The defaults alone, without a file: every key, the demo's included.
    bare = tomllib.loads(cli("demo", "--print-config").stdout)
    assert bare["demo"]["motion"] == "exercise" and bare["robot"]["profile"] == "op3-xm430"


def test_a_wrong_key_in_the_file_is_one_line_naming_the_file_and_the_key(tmp_path):
    bad = tmp_path / "host.toml"
    bad.write_text('rig = "r.toml"\n[pipeline.receiver]\nfsp = 60\n')
    out = cli("run", "--config", str(bad))
    assert out.returncode == 1
    assert out.stderr.strip() == (f"blobcap-host: error: host config {bad}: pipeline.receiver: unknown key 'fsp' "
                                  f"(did you mean 'fps'?)")
    with pytest.raises(ConfigError, match=r"^host config .*host.toml: listen 'tcp://x': give udp://HOST:PORT"):
        bad.write_text('listen = "tcp://x"\n')
        host_config.load(bad)
    missing = cli("run", "--config", str(tmp_path / "none.toml"))
    assert missing.returncode == 1 and "none.toml: not found; deploy/host/ has examples" in missing.stderr


@pytest.mark.parametrize("args, option, text", [
    (["demo", "--motion", "dance"], "--motion", "motion 'dance' is not one of exercise, kick, walk, idle, turn"),
    (["demo", "--phases", "2"], "--phases", "phases '2': give 0"),
    (["demo", "--impair", "los=0.1"], "--impair", "impairment 'los=0.1'"),
    (["run", "--fusion", "foo", "--rig", "r.toml"], "--fusion", "'foo' is not one of 'paper', 'lsq'"),
    (["replay", "nowhere", "--rate", "fast"], "--rate", "'fast' is not one of 'realtime', 'max'"),
    (["run", "--listen", "tcp://0.0.0.0:1", "--rig", "r.toml"], "--listen", "give udp://HOST:PORT"),
    (["run", "--frames", "0", "--rig", "r.toml"], "--frames", "greater than or equal to 1"),
])
def test_a_bad_option_is_refused_in_the_usage_format_before_anything_starts(args, option, text, tmp_path):
    out = cli(*args, "--no-console" if args[0] != "replay" else "--frames=1", cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert f"Invalid value for '{option}'" in out.stderr and text in out.stderr, out.stderr
    assert list(tmp_path.iterdir()) == []                         # no work folder, no file, no edge started


def test_dry_run_needs_a_robot():
    out = cli("run", "--rig", "r.toml", "--dry-run")
    assert out.returncode == 2 and "--dry-run needs --robot URL" in out.stderr


def test_run_from_the_example_config_receives_and_reports(tmp_path):
    """`blobcap-host run --config deploy/host/sim-4cam.toml`: the rig comes from the file (relative
    to it), only the port and the stop are given here."""
    cfg = host_config.load(REPO / "deploy" / "host" / "sim-4cam.toml")
    rig = Rig.load(cfg.rig)
    world = World(SimConfig(motion="exercise"), rig=rig)
    port = free_udp_port()
    report = tmp_path / "run.json"
    with Child([sys.executable, "-m", "host.cli", "run", "--config", str(REPO / "deploy/host/sim-4cam.toml"),
                "--listen", f"udp://127.0.0.1:{port}", "--frames", "20", "--no-console", "--no-table",
                "--report", str(report)]) as child:
        child.wait_for("listening on")
        clock = SystemClock()
        with open_sender(f"udp://127.0.0.1:{port}") as tx:
            k = 0
            while child.proc.poll() is None and k < 3000:      # until it has its 20 frames
                for p in synthetic_packets(rig, k, clock.now_ns(), world):
                    tx.send(encode(p))
                k += 1
                clock.sleep_until(clock.now_ns() + 33_000_000)   # pacing the sender at 30 Hz
        assert child.wait() == 0, child.err.text
    data = json.loads(report.read_text())
    assert 10 <= data["poses"] <= 20 and data["packets"]["received"] >= 40
    assert f"for {len(rig)} cameras" in child.err.text


def test_host_config_defaults_are_the_live_ones():
    cfg = HostConfig()
    assert cfg.pipeline.compare is False and cfg.pipeline.fusion.method == "lsq"   # live: one estimator
    assert cfg.key is None and cfg.console.serve and cfg.robot.relay() is None


def test_a_pipeline_table_that_sets_one_key_keeps_the_live_defaults_for_the_rest(tmp_path):
    """A host.toml with ``[pipeline] height_m`` once got PipelineConfig's own defaults for every
    other key, which fuse every estimator side by side on every live pose."""
    path = tmp_path / "host.toml"
    path.write_text("[pipeline]\nheight_m = 1.62\n\n[pipeline.track]\ngate_m = 0.2\n")
    cfg = host_config.load(path)
    live = HostConfig().pipeline
    assert cfg.pipeline.height_m == 1.62 and cfg.pipeline.track.gate_m == 0.2
    assert cfg.pipeline.compare is False and cfg.pipeline.fusion == live.fusion
    assert cfg.pipeline.track.reach == live.track.reach and cfg.pipeline.identity == live.identity


@pytest.mark.parametrize("args, line", [
    (["demo", "--report", "/nonexistent-dir/r.json"], "report file /nonexistent-dir/r.json: its folder does not exist"),
    (["run", "--rig", str(REPO / "deploy/rigs/sim-4cam.toml"), "--robot", "sim", "--robot-profile", "nope"],
     "robot profile nope: not found; give a profile TOML or a built-in one's name (op3-xm430, rc17-maestro)"),
    (["demo", "--rig", "nope.toml"], "nope.toml: not found"),
    (["run", "--rig", str(REPO / "deploy/rigs/sim-4cam.toml"), "--bvh", "/nonexistent-dir/a.bvh"],
     "BVH file /nonexistent-dir/a.bvh: its folder does not exist"),
])
def test_files_a_run_needs_are_checked_before_it_starts(args, line, tmp_path):
    out = cli(*args, "--no-console", cwd=tmp_path)
    assert out.returncode == 1 and line in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert list(tmp_path.iterdir()) == []


def test_the_console_address_may_be_given_as_the_url_a_browser_opens():
    from host.space.console.server import ConsoleConfig

    cfg = ConsoleConfig.parse("http://0.0.0.0:8081/")
    assert (cfg.host, cfg.port) == ("0.0.0.0", 8081)
    assert (ConsoleConfig.parse("0.0.0.0:8081").host, ConsoleConfig.parse("0.0.0.0:8081").port) == ("0.0.0.0", 8081)

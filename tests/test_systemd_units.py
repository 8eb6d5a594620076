# SPDX-License-Identifier: MIT
"""deploy/systemd/*: every unit passes `systemd-analyze verify` cleanly, and its ExecStart is a
command line the real CLI takes.

verify checks that ExecStart's program exists and is executable, so the units are copied to a
tmp folder with /opt/blobcap/venv/bin/ rewritten to this environment's scripts. systemd 252's
verify prints nothing at all for a clean unit (and exits 0 even for unknown keys, which it only
warns about), so the check is that it says nothing. It does not look up User= or Group=: a
unit naming the not yet created user blobcap verifies cleanly, which is why no message is
excused here; should a later systemd start warning about that, the warning will show in the
failure, to be excused by its exact text.
"""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import REPO

UNITS = sorted((REPO / "deploy/systemd").iterdir())
INSTALLED_BIN = "/opt/blobcap/venv/bin/"


def venv_bin() -> Path:
    """This environment's scripts folder (where pip put blobcap-edge and blobcap-host)."""
    return Path(sys.prefix) / "bin"


def unit_values(path: Path, section: str, key: str) -> list[str]:
    """Every value of `key` in `section` (systemd allows repeats; configparser alone would refuse them)."""
    values, current = [], None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = line.strip("[]")
        elif current == section and line.split("=", 1)[0].strip() == key:
            values.append(line.split("=", 1)[1].strip())
    return values


def exec_start(path: Path) -> list[str]:
    (line,) = unit_values(path, "Service", "ExecStart")
    return shlex.split(line.replace("%i", "cam_00"))


def test_there_are_the_host_and_the_edge_units():
    assert {p.name for p in UNITS} == {"blobcap-host.service", "blobcap-edge@.service"}


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_every_unit_verifies_without_a_message(tmp_path):
    for name in ("blobcap-edge", "blobcap-host"):
        assert (venv_bin() / name).is_file(), f"{name} is not installed in {venv_bin()}: pip install -e ."
    copies = []
    for unit in UNITS:
        text = unit.read_text()
        assert INSTALLED_BIN in text, f"{unit.name}: ExecStart does not start with {INSTALLED_BIN}"
        copy = tmp_path / unit.name
        copy.write_text(text.replace(INSTALLED_BIN, f"{venv_bin()}/"))
        copies.append(copy)
    # A template is verified as the instance "i"; verify one instance by name too, as systemctl
    # would start it (found through the template beside it).
    targets = [str(c) for c in copies] + [str(tmp_path / "blobcap-edge@cam_00.service")]
    done = subprocess.run(["systemd-analyze", "verify", *targets], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout == "" and done.stderr == "", done.stdout + done.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_verify_would_catch_a_broken_unit(tmp_path):
    """The check above is not vacuous: a mistyped key and a missing program are reported."""
    text = (REPO / "deploy/systemd/blobcap-host.service").read_text()
    broken = tmp_path / "blobcap-host.service"
    broken.write_text(text.replace("Restart=on-failure", "Restart=on-failur").replace(INSTALLED_BIN, "/nonexistent/"))
    done = subprocess.run(["systemd-analyze", "verify", str(broken)], capture_output=True, text=True, timeout=120)
    output = done.stdout + done.stderr
    assert "on-failur" in output and "/nonexistent/blobcap-host" in output and done.returncode != 0


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_exec_start_is_a_command_line_the_cli_takes(unit):
    argv = exec_start(unit)
    program = Path(argv[0])
    assert str(program.parent) + "/" == INSTALLED_BIN and program.name in ("blobcap-edge", "blobcap-host")
    assert argv[1] == "run"
    installed = venv_bin() / program.name
    done = subprocess.run([str(installed), "run", "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    options = [a.split("=", 1)[0] for a in argv[2:] if a.startswith("--")]
    assert options, f"{unit.name}: ExecStart names no options"
    for option in options:
        assert f" {option} " in done.stdout or f" {option}\n" in done.stdout, \
            f"{unit.name}: ExecStart's {option} is not an option of `{program.name} run`"


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_the_units_are_notify_services_with_a_watchdog_and_their_device_groups(unit):
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string(unit.read_text())
    service = parser["Service"]
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert int(service["WatchdogSec"]) > 0 and service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGTERM" and service["User"] == service["Group"] == "blobcap"
    groups = set(service["SupplementaryGroups"].split())
    if unit.name.startswith("blobcap-edge@"):
        assert groups == {"video", "plugdev"} and exec_start(unit)[2:] == ["--config", "/etc/blobcap/edge-cam_00.toml"]
    else:
        assert groups == {"dialout"} and exec_start(unit)[2:] == ["--config", "/etc/blobcap/host.toml"]

# SPDX-License-Identifier: MIT
"""The rig key from the command line: making one, and a host that will not listen beyond
loopback without one."""

from __future__ import annotations

import stat
import subprocess
import sys

from helpers import REPO, free_udp_port
from hal import auth
from hal.calibration import arc_rig


def host(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout)


def test_key_new_writes_an_owner_only_key_and_refuses_to_overwrite(tmp_path):
    path = tmp_path / "rig.key"
    made = host("key", "new", str(path))
    assert made.returncode == 0, made.stderr
    key = auth.load(path)
    assert f"id {key.key_id}" in made.stdout and stat.S_IMODE(path.stat().st_mode) == 0o600
    again = host("key", "new", str(path))
    assert again.returncode == 1 and again.stderr.strip().count("\n") == 0 and "already exists" in again.stderr
    assert auth.load(path).secret == key.secret
    forced = host("key", "new", str(path), "--force")
    assert forced.returncode == 0 and auth.load(path).secret != key.secret


def test_run_beyond_loopback_without_a_key_is_one_line_naming_the_fix(tmp_path):
    rig = tmp_path / "rig.toml"
    arc_rig(2).dump(rig)
    result = host("run", "--rig", str(rig), "--listen", f"udp://0.0.0.0:{free_udp_port()}", "--no-console")
    assert result.returncode == 1
    (line,) = result.stderr.strip().splitlines()
    assert "beyond loopback the host needs the rig key" in line and "key new" in line and "--insecure" in line

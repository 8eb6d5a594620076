# SPDX-License-Identifier: MIT
"""Shared test fixtures.

Real data written by others lives in ../shared/data beside the repository (CI puts it there);
BLOBCAP_SHARED_DATA overrides the location. Tests that need it skip with a reason when it is absent.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    """A loopback UDP port nobody listens on now (for a process the test starts to bind)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def shared_data_dir() -> Path | None:
    env = os.environ.get("BLOBCAP_SHARED_DATA")
    path = Path(env) if env else REPO.parent / "shared" / "data"
    return path if path.is_dir() else None


@pytest.fixture
def shared_data() -> Path:
    """The ../shared/data folder, or skip the test."""
    path = shared_data_dir()
    if path is None:
        pytest.skip("real data folder ../shared/data is absent (set BLOBCAP_SHARED_DATA to point at it)")
    return path


UNPRIVILEGED = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all"]


def unprivileged_argv() -> list[str]:
    """The prefix that runs a command as nobody without capabilities, or skip the test: no
    setpriv, or this checkout (and its interpreter) cannot be read by nobody (a CI clone in a
    private temporary folder)."""
    import shutil
    import subprocess
    import sys

    if shutil.which("setpriv") is None:
        pytest.skip("no setpriv (util-linux) to drop to an unprivileged user")
    probe = subprocess.run([*UNPRIVILEGED, sys.executable, "-c", "import hal"], capture_output=True, text=True,
                           cwd="/", env={"PATH": os.environ.get("PATH", ""), "PYTHONPATH": str(REPO)})
    if probe.returncode != 0:
        pytest.skip(f"an unprivileged user cannot run this checkout's Python here ({REPO} is not readable to it: "
                    f"{probe.stderr.strip().splitlines()[-1][:120] if probe.stderr.strip() else probe.returncode})")
    return list(UNPRIVILEGED)

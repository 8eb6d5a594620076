# SPDX-License-Identifier: MIT
"""Shared test fixtures (the helpers they use, and that tests import, are in helpers.py).

Real data written by others lives in ../shared/data beside the repository (CI puts it there);
BLOBCAP_SHARED_DATA overrides the location. Tests that need it skip with a reason when it is absent.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from helpers import REPO, free_udp_port, shared_data_dir, unprivileged_argv  # noqa: F401 (older imports from here)


def pytest_configure(config) -> None:
    """Children get Ctrl-C as a terminal gives it, however this run was started.

    A test suite started in the background without job control (`pytest &` in a script, some CI
    runners) inherits SIGINT ignored, every child it starts inherits that too, and a Python child
    then never turns SIGINT into KeyboardInterrupt: a test that sends SIGINT to a CLI to check its
    Ctrl-C path saw it run to the end instead. A handled SIGINT here is reset to the default in
    every child at exec."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def shared_data() -> Path:
    """The ../shared/data folder, or skip the test."""
    path = shared_data_dir()
    if path is None:
        pytest.skip("real data folder ../shared/data is absent (set BLOBCAP_SHARED_DATA to point at it)")
    return path

# SPDX-License-Identifier: MIT
"""What many test files need: the checkout, free ports, the shared data folder, waiting for a
condition or for a child process's line instead of sleeping, and dropping privileges.

Waits here are for a real signal (a line a process printed, a predicate that holds) with a
generous deadline that only bounds a hang: on a loaded machine they take longer, never fail
sooner. (Fixtures are in conftest.py.)
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

REPO = Path(__file__).resolve().parents[1]
T = TypeVar("T")


# -- ports ----------------------------------------------------------------------------------------

def free_udp_port() -> int:
    """A loopback UDP port nobody listens on now (for a process the test starts to bind)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A loopback TCP port nobody listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- the shared data set --------------------------------------------------------------------------

def shared_data_dir() -> Path | None:
    """../shared/data beside the repository (BLOBCAP_SHARED_DATA overrides), or None if absent."""
    env = os.environ.get("BLOBCAP_SHARED_DATA")
    path = Path(env) if env else REPO.parent / "shared" / "data"
    return path if path.is_dir() else None


def need_shared(relative: str) -> Path:
    """The file `relative` in the shared data folder, or skip the test saying why."""
    root = shared_data_dir()
    path = (root if root is not None else REPO.parent / "shared" / "data") / relative
    if not path.is_file():
        pytest.skip(f"{path} is absent (the shared data set is not beside the repository; set BLOBCAP_SHARED_DATA)")
    return path


# -- waiting ----------------------------------------------------------------------------------------

def wait_until(predicate: Callable[[], T], what: str, timeout_s: float = 60.0, interval_s: float = 0.01) -> T:
    """Poll `predicate` until it returns something true, and return that; fail naming `what` after
    `timeout_s` (a bound on a hang, not on the machine's speed)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)   # the polling interval, not a guess at readiness


class Lines:
    """Every line of a child's text stream, read on a daemon thread (so the child never blocks on
    a full pipe), with a wait for the first line matching a pattern."""

    def __init__(self, stream, name: str = "stderr") -> None:
        self.lines: list[str] = []
        self.name = name
        self.ended = threading.Event()
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True, name=f"test-{name}-reader")
        self._thread.start()

    def _read(self, stream) -> None:
        try:
            for line in stream:
                with self._changed:
                    self.lines.append(line)
                    self._changed.notify_all()
        finally:
            with self._changed:
                self.ended.set()
                self._changed.notify_all()

    def wait_for(self, pattern: str, timeout_s: float = 120.0) -> str:
        """The first line (already read or still to come) in which regex `pattern` is found; fails
        with what was read if the stream ends or `timeout_s` passes first."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._changed:
            while True:
                for line in self.lines[seen:]:
                    if rx.search(line):
                        return line
                seen = len(self.lines)
                if self.ended.is_set():
                    pytest.fail(f"{self.name} ended without a line matching {pattern!r}:\n{self.text}")
                left = deadline - time.monotonic()
                if left <= 0:
                    pytest.fail(f"no line matching {pattern!r} on {self.name} in {timeout_s:g} s:\n{self.text}")
                self._changed.wait(left)

    def join(self, timeout_s: float = 60.0) -> str:
        """Wait until the stream ended (the child closed it), and return all of it."""
        self._thread.join(timeout_s)
        return self.text

    @property
    def text(self) -> str:
        return "".join(self.lines)


class Child:
    """A CLI run as its own process (cwd: the checkout), its stderr (and stdout unless given)
    read on threads. `wait_for(pattern)` waits for a line on stderr."""

    def __init__(self, argv: list[str], stdout=subprocess.PIPE, **kwargs) -> None:
        kwargs.setdefault("cwd", REPO)
        self.proc = subprocess.Popen(argv, stdout=stdout, stderr=subprocess.PIPE, text=True, **kwargs)
        self.err = Lines(self.proc.stderr, "stderr")
        self.out = Lines(self.proc.stdout, "stdout") if stdout is subprocess.PIPE else None

    def wait_for(self, pattern: str, timeout_s: float = 120.0) -> str:
        return self.err.wait_for(pattern, timeout_s)

    def wait(self, timeout_s: float = 60.0) -> int:
        """The exit code, once the process ended and its streams were read to the end."""
        code = self.proc.wait(timeout=timeout_s)
        self.err.join()
        if self.out is not None:
            self.out.join()
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.wait()

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc) -> None:
        self.kill()


# -- privileges -------------------------------------------------------------------------------------

UNPRIVILEGED = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all"]


def unprivileged_argv() -> list[str]:
    """The prefix that runs a command as nobody without capabilities, or skip the test: no
    setpriv, or this checkout (and its interpreter) cannot be read by nobody (a CI clone in a
    private temporary folder)."""
    import shutil

    if shutil.which("setpriv") is None:
        pytest.skip("no setpriv (util-linux) to drop to an unprivileged user")
    probe = subprocess.run([*UNPRIVILEGED, sys.executable, "-c", "import hal"], capture_output=True, text=True,
                           cwd="/", env={"PATH": os.environ.get("PATH", ""), "PYTHONPATH": str(REPO)})
    if probe.returncode != 0:
        pytest.skip(f"an unprivileged user cannot run this checkout's Python here ({REPO} is not readable to it: "
                    f"{probe.stderr.strip().splitlines()[-1][:120] if probe.stderr.strip() else probe.returncode})")
    return list(UNPRIVILEGED)

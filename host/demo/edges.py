# SPDX-License-Identifier: MIT
"""Edge agents as child processes: how the demo (and a single-PC studio) runs `blobcap-edge`.

The demo orchestrates like an operator: it runs the edges' set-up commands (background capture,
colour learning) and then one ``blobcap-edge run`` per camera, each its own process, exactly as
they would run on the camera PCs. This keeps the one dependency rule (host never imports edge)
and exercises the real paths.

No child outlives its parent, whatever happens: every child is started with the kernel's
parent-death signal set (Linux ``PR_SET_PDEATHSIG``: SIGTERM when the parent dies, even by
SIGKILL), and `EdgeProcesses` terminates, then kills, what is left when it closes.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hal.errors import DeviceError

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def edge_command() -> list[str]:
    """How to start `blobcap-edge`: the console script beside this Python, else ``python -m edge.cli``."""
    script = shutil.which("blobcap-edge", path=os.path.dirname(sys.executable))
    return [script] if script else [sys.executable, "-m", "edge.cli"]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: EdgeProcesses.close() still cleans up
        pass


def tail(path: Path, lines: int = 6) -> str:
    """The last `lines` non-empty lines of a log, on one line (for a one-line error)."""
    try:
        text = [line.strip() for line in path.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "(no log)"
    return " | ".join(text[-lines:]) or "(nothing logged)"


@dataclass(frozen=True)
class EdgeStep:
    """One `blobcap-edge` invocation: its arguments and the log file its output goes to."""

    args: tuple[str, ...]
    log: Path
    what: str


def run_steps(steps: Sequence[EdgeStep], *, parallel: int = 2, timeout_s: float = 300.0) -> None:
    """Run set-up commands, `parallel` at a time; raise DeviceError naming the first that fails."""

    def one(step: EdgeStep) -> None:
        with open(step.log, "w") as log:
            proc = subprocess.Popen([*edge_command(), *step.args], stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
            try:
                rc = proc.wait(timeout=timeout_s)
            except BaseException:
                proc.kill()
                proc.wait()
                raise
        if rc != 0:
            raise DeviceError(f"{step.what} failed (exit {rc}): {tail(step.log)} (log: {step.log})")

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, parallel)) as pool:
        for future in [pool.submit(one, s) for s in steps]:
            future.result()


@dataclass(frozen=True)
class EdgeExit:
    """An edge child that ended on its own: which (its index in start order), its exit code (a
    negative one: the signal that killed it), when (the caller's clock), and its log's tail."""

    index: int
    what: str
    code: int
    t_ns: int
    tail: str


class EdgeProcesses:
    """Long-running `blobcap-edge run` children, stopped (and reaped) on close, whatever happens.

    A child that dies is not the end of the run: `exits` reports it once, and `restart` starts
    its step again (as systemd's Restart=on-failure would on a camera PC), so a rig loses that
    view for a while instead of the run."""

    def __init__(self) -> None:
        self.procs: list[tuple[subprocess.Popen, EdgeStep]] = []
        self._isolated: list[Any] = []
        self._reported: set[int] = set()
        self.restarts = 0

    def start(self, step: EdgeStep, isolated: Any = None) -> subprocess.Popen:
        """Start `step`; with `isolated` (a `hal.netns.Isolated`), inside that simulated PC's
        network and time namespaces."""
        proc = self._spawn(step, isolated, "w")
        self.procs.append((proc, step))
        self._isolated.append(isolated)
        return proc

    def _spawn(self, step: EdgeStep, isolated: Any, mode: str) -> subprocess.Popen:
        log = open(step.log, mode)
        kwargs = isolated.popen_kwargs(_die_with_parent) if isolated is not None else {"preexec_fn": _die_with_parent}
        try:
            proc = subprocess.Popen([*edge_command(), *step.args], stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, **kwargs)
        finally:
            log.close()  # the child holds its own copy
        return proc

    def exits(self, now_ns: int) -> list[EdgeExit]:
        """The children that have ended since the last call (each reported once per run of it)."""
        out = []
        for k, (proc, step) in enumerate(self.procs):
            rc = proc.poll()
            if rc is not None and id(proc) not in self._reported:
                self._reported.add(id(proc))
                out.append(EdgeExit(k, step.what, rc, now_ns, tail(step.log, 3)))
        return out

    def restart(self, index: int) -> None:
        """Start child `index`'s step again (its log appended to), if it has ended."""
        proc, step = self.procs[index]
        if proc.poll() is None:
            return
        self.procs[index] = (self._spawn(step, self._isolated[index], "a"), step)
        self.restarts += 1

    def check(self, ending: bool = False) -> None:
        """Raise DeviceError if a child has exited on its own; with `ending` (children that end
        when their stream does: replays), only if one failed (a non-zero exit)."""
        for proc, step in self.procs:
            rc = proc.poll()
            if rc is not None and not (ending and rc == 0):
                raise DeviceError(f"{step.what} exited early (exit {rc}): {tail(step.log)} (log: {step.log})")

    def close(self, grace_s: float = 5.0) -> list[int | None]:
        """SIGTERM every child, wait up to `grace_s`, SIGKILL the rest. Returns the exit codes."""
        for proc, _ in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes: list[int | None] = []
        for proc, step in self.procs:
            try:
                codes.append(proc.wait(timeout=max(0.0, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                logger.warning("%s did not stop within %.0f s; killing it", step.what, grace_s)
                proc.kill()
                codes.append(proc.wait())
        self.procs.clear()
        return codes

    def __enter__(self) -> "EdgeProcesses":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

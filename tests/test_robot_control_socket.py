# SPDX-License-Identifier: MIT
"""host.robot.link.ControlServer and the socket file a dead link leaves behind (issue 12).

A link killed with SIGKILL runs no clean-up: its socket file stays with nobody listening. A new
link must take that path over; a path a live process listens on must stay its own."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import pytest

from hal.errors import DeviceError
from host.robot.link import ControlServer, send_control

# A child that listens on argv[1] and says so on stdout, then waits to be killed.
LISTENER = """
import socket, sys, time
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.bind(sys.argv[1])
s.listen(1)
print("listening", flush=True)
sys.stdin.read()          # until the parent closes stdin or kills us
"""


class StubLink:
    """What ControlServer asks of a link, and nothing more."""

    def __init__(self) -> None:
        self.estopped = False

    def estop(self) -> None:
        self.estopped = True

    def release(self) -> None:
        self.estopped = False

    def summary(self) -> dict:
        return {"safety": "estop" if self.estopped else "hold"}


def start_listener(path):
    child = subprocess.Popen([sys.executable, "-c", LISTENER, str(path)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "listening"   # ready: the socket listens
    return child


def test_a_socket_left_by_a_sigkilled_link_is_taken_over(tmp_path):
    path = tmp_path / "robot.sock"
    child = start_listener(path)
    child.kill()                      # SIGKILL: no clean-up, the file stays
    assert child.wait() == -signal.SIGKILL
    child.stdin.close()
    child.stdout.close()
    assert path.exists()
    link = StubLink()
    with ControlServer(link, path):
        assert send_control("estop", path)["ok"]
        assert link.estopped
    assert not path.exists()


def test_a_socket_bound_and_closed_without_unlink_is_taken_over(tmp_path):
    path = tmp_path / "robot.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.listen(1)
    s.close()
    assert path.exists()
    with ControlServer(StubLink(), path):
        assert send_control("state", path)["state"]["safety"] == "hold"


def test_a_live_listener_keeps_its_socket_and_the_error_is_one_line(tmp_path):
    path = tmp_path / "robot.sock"
    child = start_listener(path)
    try:
        with pytest.raises(DeviceError, match="another robot link is running") as err:
            ControlServer(StubLink(), path).start()
        assert "\n" not in str(err.value) and str(path) in str(err.value)
        assert path.exists()
    finally:
        child.stdin.close()
        child.wait()
        child.stdout.close()


def test_a_live_control_server_is_not_displaced(tmp_path):
    path = tmp_path / "robot.sock"
    with ControlServer(StubLink(), path):
        with pytest.raises(DeviceError, match="another robot link is running"):
            ControlServer(StubLink(), path).start()
        assert send_control("state", path)["ok"]      # the first one still serves


def test_a_file_that_is_not_a_socket_is_left_alone(tmp_path):
    path = tmp_path / "robot.sock"
    path.write_text("not mine to delete\n")
    with pytest.raises(DeviceError, match="not a socket.*--control PATH") as err:
        ControlServer(StubLink(), path).start()
    assert "\n" not in str(err.value)
    assert path.read_text() == "not mine to delete\n"
    assert os.path.isfile(path)

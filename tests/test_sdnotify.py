# SPDX-License-Identifier: MIT
"""hal.sdnotify: the exact datagrams systemd receives, the watchdog's rate limit, the no-op cases.

A real AF_UNIX datagram socket stands in for systemd's notify socket (a path in tmp, or a name in
the abstract namespace), so the bytes checked are the bytes sent.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid

import pytest

from hal.sdnotify import Notifier, encode

SEC = 1_000_000_000


@pytest.fixture
def listener(tmp_path):
    """(NOTIFY_SOCKET value, receive()) for a datagram socket bound to a path in tmp."""
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(1.0)
    yield str(path), lambda: sock.recv(4096)
    sock.close()


def pending(recv) -> list[bytes]:
    """Every datagram waiting now."""
    got = []
    while True:
        try:
            got.append(recv())
        except TimeoutError:
            return got


def test_ready_status_stopping_are_the_exact_bytes(listener):
    address, recv = listener
    with Notifier({"NOTIFY_SOCKET": address}) as notifier:
        assert notifier.enabled
        assert notifier.ready("camera 0: sending to udp://192.168.1.10:5005")
        assert recv() == b"READY=1\nSTATUS=camera 0: sending to udp://192.168.1.10:5005"
        assert notifier.ready()
        assert recv() == b"READY=1"
        assert notifier.status("30.0 fps, drops 0")
        assert recv() == b"STATUS=30.0 fps, drops 0"
        assert notifier.stopping()
        assert recv() == b"STOPPING=1"


def test_a_status_is_one_short_line():
    # A newline would start a new assignment (a STATUS holding "\nREADY=1" must not say ready).
    assert encode(STATUS="bad\nREADY=1") == b"STATUS=bad READY=1"
    long = encode(STATUS="x" * 500)
    assert long.startswith(b"STATUS=x") and long.endswith(b"...") and len(long) == len("STATUS=") + 200
    assert encode(STATUS="22 °C") == "STATUS=22 °C".encode()


def test_the_watchdog_pings_at_most_every_half_interval(listener):
    address, recv = listener
    env = {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}
    with Notifier(env) as notifier:
        assert notifier.watchdog_interval_ns == 10 * SEC
        sent = [t for t in (0, 1, 4.999, 5, 6, 9.9, 10.0, 30) if notifier.watchdog(round(100 * SEC + t * SEC))]
        # Pings at 0, 5, 10 and 30 s; the ones between are within half the 10 s interval of the last.
        assert sent == [0, 5, 10.0, 30]
        assert [recv() for _ in sent] == [b"WATCHDOG=1"] * 4


def test_no_watchdog_without_watchdog_usec_or_for_another_pid(listener):
    address, recv = listener
    for env in ({"NOTIFY_SOCKET": address},
                # A child that inherited its parent's environment must not ping for the parent.
                {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)},
                {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "soon"}):
        with Notifier(env) as notifier:
            assert notifier.watchdog_interval_ns is None
            assert not notifier.watchdog(0) and not notifier.watchdog(100 * SEC)
    assert Notifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "2000000"}, pid=1).watchdog_interval_ns == 2 * SEC
    assert pending(recv) == []


def test_without_notify_socket_everything_is_a_no_op():
    notifier = Notifier({"WATCHDOG_USEC": "1000000"})
    assert not notifier.enabled
    assert not notifier.ready("up") and not notifier.status("x") and not notifier.stopping()
    assert not notifier.watchdog(0) and not notifier.watchdog(10 * SEC)
    assert notifier._sock is None   # not even a socket made
    notifier.close()


def test_the_environment_is_read_once(listener, monkeypatch):
    address, recv = listener
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    notifier = Notifier()
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert notifier.ready() and recv() == b"READY=1"
    notifier.close()


def test_an_abstract_socket_name():
    name = f"blobcap-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)   # the abstract namespace: no file, '@name' in $NOTIFY_SOCKET
    sock.settimeout(1.0)
    try:
        with Notifier({"NOTIFY_SOCKET": "@" + name}) as notifier:
            assert notifier.ready("up")
            assert sock.recv(4096) == b"READY=1\nSTATUS=up"
    finally:
        sock.close()


def test_a_missing_socket_is_logged_once_and_ignored(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="hal.sdnotify")
    with Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone")}) as notifier:
        assert not notifier.ready("up")
        assert not notifier.status("still")
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and warnings[0].startswith(f"cannot notify systemd at {tmp_path / 'gone'}: ")


def test_a_notify_socket_that_is_not_an_address_is_refused(caplog):
    caplog.set_level(logging.WARNING, logger="hal.sdnotify")
    notifier = Notifier({"NOTIFY_SOCKET": "relative/path"})
    assert not notifier.enabled and not notifier.ready()
    assert "NOTIFY_SOCKET='relative/path' is neither a path nor an @name" in caplog.text


def test_a_reader_that_stalls_never_blocks_the_sender(listener, caplog):
    """A unix datagram queue holds only net.unix.max_dgram_qlen messages (10 here): with nobody
    reading, the notifier drops what does not fit, counts it and says so once; it never blocks
    (a blocking send hung the agent's capture loop under a loaded machine)."""
    address, recv = listener
    n = Notifier({"NOTIFY_SOCKET": address})
    with caplog.at_level(logging.WARNING):
        results = [n.status(f"line {k}") for k in range(200)]   # returns: it did not block
    assert results[0] is True and results.count(False) == n.dropped > 0
    assert sum("not reading its notify socket" in r.getMessage() for r in caplog.records) == 1
    got = pending(recv)
    assert len(got) == results.count(True) and got[0] == b"STATUS=line 0"
    assert n.status("after") is True                              # read again: sent again
    n.close()

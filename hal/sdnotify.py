# SPDX-License-Identifier: MIT
"""systemd's readiness and watchdog protocol (sd_notify), with the standard library.

A unit with ``Type=notify`` gives its main process ``$NOTIFY_SOCKET``: the path of an AF_UNIX
datagram socket (``@name`` for one in the abstract namespace, which has no file). Each datagram
is newline-separated ``KEY=value`` lines::

    READY=1\\nSTATUS=camera 0: sending to udp://192.168.1.10:5005
    STATUS=30.0 fps, drops 0, send errors 0, reopens 0
    WATCHDOG=1
    STOPPING=1

With ``WatchdogSec=`` systemd also sets ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, the process
meant to ping) and kills and restarts the service when no ``WATCHDOG=1`` came for that long;
systemd's advice is to ping at half that interval, which `Notifier.watchdog` enforces as a rate
limit so that a loop can call it every frame. Without ``$NOTIFY_SOCKET`` (a terminal, a test, a
plain ``Type=exec`` unit) every call is a no-op, so the agents need no "am I under systemd" flag.

The environment is read once, when the `Notifier` is made (the CLI passes ``os.environ``); the
loops pass their time in. A datagram that cannot be sent (systemd restarted, the socket gone) is
logged once and otherwise ignored: the data path must not stop because its supervisor is away,
and if the supervisor is there and misses pings it will restart us, which is the point.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier", "encode"]

logger = logging.getLogger(__name__)

_STATUS_MAX = 200   # systemctl status shows one line; a longer STATUS only wraps there


def encode(**fields: str) -> bytes:
    """One sd_notify datagram: ``KEY=value`` lines in the order given, UTF-8.

    Values are made one line (a newline would start a new assignment) and STATUS is cut to
    `_STATUS_MAX` characters."""
    lines = []
    for key, value in fields.items():
        text = " ".join(str(value).split())
        if key == "STATUS" and len(text) > _STATUS_MAX:
            text = text[:_STATUS_MAX - 3] + "..."
        lines.append(f"{key}={text}")
    return "\n".join(lines).encode("utf-8")


def _address(text: str) -> str | None:
    """$NOTIFY_SOCKET as a socket address: a path, or '\\0name' for '@name' (abstract); None if unusable."""
    if text.startswith("@"):
        return "\0" + text[1:]
    if text.startswith("/"):
        return text
    return None   # systemd only ever hands out absolute paths or @names (vsock is for VMs, not here)


def _watchdog_ns(environ: Mapping[str, str], pid: int) -> int | None:
    """The watchdog interval systemd set for this process, in ns; None when there is none."""
    usec = environ.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    owner = environ.get("WATCHDOG_PID", "")
    # WATCHDOG_PID names the process meant to ping; a child that inherited the environment
    # (the demo's edges under a host unit) must not keep its parent alive.
    if owner and owner.strip() != str(pid):
        return None
    try:
        value = int(usec)
    except ValueError:
        value = 0
    if value <= 0:
        logger.warning("WATCHDOG_USEC=%r is not a positive number of microseconds; not pinging the watchdog", usec)
        return None
    return value * 1000


class Notifier:
    """Tells systemd how the service is doing; a no-op outside a ``Type=notify`` unit.

    environ: the environment to read $NOTIFY_SOCKET, $WATCHDOG_USEC and $WATCHDOG_PID from (default
    ``os.environ``), read here once. pid: this process's id, compared with $WATCHDOG_PID (default
    ``os.getpid()``). Not thread-safe: call it from one loop.
    """

    def __init__(self, environ: Mapping[str, str] | None = None, pid: int | None = None) -> None:
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET", "")
        self.address = _address(raw) if raw else None
        if raw and self.address is None:
            logger.warning("NOTIFY_SOCKET=%r is neither a path nor an @name; not notifying systemd", raw)
        self.watchdog_interval_ns = _watchdog_ns(env, os.getpid() if pid is None else pid)
        # systemd recommends pinging at half WatchdogSec: one late ping then still arrives in time.
        self._ping_every_ns = None if self.watchdog_interval_ns is None else self.watchdog_interval_ns // 2
        self._last_ping_ns: int | None = None
        self._sock: socket.socket | None = None
        self._warned = False
        self.dropped = 0                # notifications the socket's queue had no room for

    @property
    def enabled(self) -> bool:
        """Whether anything is sent at all (a systemd notify socket was given)."""
        return self.address is not None

    def notify(self, **fields: str) -> bool:
        """Send one datagram of `fields` (see `encode`). True if it was sent; False if disabled or it failed."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                # Non-blocking: a unix datagram queue holds only net.unix.max_dgram_qlen (often 10)
                # messages, and a blocking send to a reader that has stalled would stop the
                # capture loop with it. A message that does not fit is dropped and counted.
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
            self._sock.sendto(encode(**fields), self.address)
        except BlockingIOError:
            self.dropped += 1
            if self.dropped == 1:
                logger.warning("systemd is not reading its notify socket; notifications are dropped until it does")
            return False
        except OSError as exc:
            if not self._warned:
                self._warned = True
                shown = "@" + self.address[1:] if self.address.startswith("\0") else self.address
                logger.warning("cannot notify systemd at %s: %s; going on without it", shown,
                               exc.strerror or exc)
            return False
        return True

    def ready(self, status: str = "") -> bool:
        """READY=1 (with STATUS=`status` if given): the service is doing its job; systemd's start ends."""
        return self.notify(READY="1", **({"STATUS": status} if status else {}))

    def status(self, text: str) -> bool:
        """STATUS=`text`: one line that ``systemctl status`` shows."""
        return self.notify(STATUS=text)

    def stopping(self) -> bool:
        """STOPPING=1: a clean shutdown has begun (systemd then expects the exit, not pings)."""
        return self.notify(STOPPING="1")

    def watchdog(self, now_ns: int) -> bool:
        """WATCHDOG=1, at most once per half the watchdog interval; `now_ns` is the caller's clock
        (monotonic ns). True if a ping was sent now; False when rate-limited, disabled or failed."""
        if self._ping_every_ns is None or self.address is None:
            return False
        if self._last_ping_ns is not None and now_ns - self._last_ping_ns < self._ping_every_ns:
            return False
        self._last_ping_ns = now_ns   # also after a failed send: retrying every frame would only spam
        return self.notify(WATCHDOG="1")

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

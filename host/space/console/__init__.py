# SPDX-License-Identifier: MIT
"""The operator's live console: a web page served by the host, and a status table on the terminal.

    board = StatusBoard(rig.names)
    with console_session(board, address="127.0.0.1:8080") as session:
        board.attach(stats=receiver.stats, frames=renderer.latest_jpeg, scene=renderer.state)
        run(receiver, pipeline, clock=clock, sinks=[board.on_pose])

* `host.space.console.board`: `StatusBoard`, the pose sink the loop feeds and everything else reads
  (its `snapshot()` is the JSON of ``/status.json``; schema there).
* `host.space.console.server`: `ConsoleServer`, the HTTP server (endpoints ``/``, ``/status.json``,
  ``/stream.mjpg``, ``/frame.jpg``; contract and access token there), standard library only.
* `host.space.console.stream`: `Fanout`, the one thread serving every MJPEG client from one frame.
* `host.space.console.terminal`: `format_table` and `TerminalStatus`, the in-place table.
* `console_session`: what `blobcap-host run` and `demo` use: the server (unless turned off) and,
  on a terminal, the table, with the log lines routed above it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Iterator
from typing import Any, TextIO

from hal.errors import DeviceError
from host.space.console.board import SCHEMA_VERSION, STAGES, StatusBoard
from host.space.console.server import DEFAULT_ADDRESS, ConsoleConfig, ConsoleServer
from host.space.console.terminal import TerminalStatus, format_table, terminal_stream

__all__ = ["SCHEMA_VERSION", "STAGES", "DEFAULT_ADDRESS", "TOKEN_ENV", "StatusBoard", "ConsoleConfig", "ConsoleServer",
           "TerminalStatus", "format_table", "terminal_stream", "Session", "console_session"]

logger = logging.getLogger(__name__)

TOKEN_ENV = "BLOBCAP_CONSOLE_TOKEN"


class Session:
    """A running console: `server` (None when off or not bound), `terminal` (None when not drawn)."""

    def __init__(self, board: StatusBoard, server: ConsoleServer | None, terminal: TerminalStatus | None,
                 out: TextIO) -> None:
        self.board = board
        self.server = server
        self.terminal = terminal
        self._out = out

    @property
    def url(self) -> str | None:
        """The URL for an operator to open (with ``?token=`` when one is needed), None when not served."""
        return None if self.server is None else self.server.open_url

    def say(self, text: str) -> None:
        """A progress message: on the page's header, and printed (above the table if one is drawn)."""
        self.board.note(text)
        target: Any = self.terminal if self.terminal is not None else self._out
        target.write(f"{text}\n")
        target.flush()


@contextlib.contextmanager
def console_session(board: StatusBoard, *, address: str | None = None, serve: bool = True, table: bool = True,
                    config: ConsoleConfig | None = None, token: str | None = None) -> Iterator[Session]:
    """Serve the console for `board` at `address` (None: DEFAULT_ADDRESS) unless `serve` is off, and
    draw the terminal table when `table` and stderr or stdout is a terminal.

    token: the console's access token (`host.space.console.server`); None: ``$BLOBCAP_CONSOLE_TOKEN``
    when set (a deployment's fixed token, kept out of the command line and so out of ``ps``),
    else none on loopback and a fresh one printed in the start line anywhere else. Ignored
    with `config` (its own token holds).

    An explicit `address` that cannot be bound raises DeviceError (the operator asked for it); when
    the default port is taken (another host running, a test) the run goes on without the page and
    says so in one line: the capture matters more than its display.
    """
    server = None
    if serve:
        if token is None:
            token = os.environ.get(TOKEN_ENV) or None
        cfg = config or ConsoleConfig.parse(address or DEFAULT_ADDRESS, token=token)
        try:
            server = ConsoleServer(board, cfg).start()
        except DeviceError as exc:
            if address is not None:
                raise
            logger.warning("%s; running without it", exc)
    stream = terminal_stream() if table else None
    terminal = TerminalStatus(board, stream) if stream is not None else None
    try:
        with contextlib.ExitStack() as stack:
            if terminal is not None:
                from hal.cli import log_to

                stack.enter_context(terminal)
                stack.enter_context(log_to(terminal, stream))
            yield Session(board, server, terminal, sys.stderr)
    finally:
        if server is not None:
            server.close()

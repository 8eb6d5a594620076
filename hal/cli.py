# SPDX-License-Identifier: MIT
"""What both command-line apps share: the app factory, the error boundary, the `devices` sub-app.

The CLIs are thin: each command parses options, opens devices through `hal`, calls one library
function and lets known errors (`HalError`) come up here, where they become one line on stderr
and exit code 1. ``--debug`` anywhere on the command line (or ``BLOBCAP_DEBUG=1``) shows the
traceback instead. Only Typer's public API is used.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, NoReturn, TextIO

import typer

from hal.errors import HalError

_debug = False

DebugOpt = Annotated[bool, typer.Option("--debug", help="Show tracebacks and debug logging.")]


def make_app(help: str) -> typer.Typer:
    """A Typer app with blobcap's settings: plain output, help on no arguments."""
    app = typer.Typer(help=help, no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
                      rich_markup_mode=None)

    @app.callback()
    def _root(debug: DebugOpt = False) -> None:
        # --debug is taken off the command line by run_app() so it works anywhere; declaring it
        # here only puts it in --help.
        pass

    return app


def run_app(app: typer.Typer, prog: str, argv: list[str] | None = None) -> NoReturn:
    """Run `app` as the program `prog`: known errors are one line and exit code 1."""
    global _debug
    args = list(sys.argv[1:] if argv is None else argv)
    _debug = "--debug" in args or os.environ.get("BLOBCAP_DEBUG", "") not in ("", "0")
    args = [a for a in args if a != "--debug"]
    logging.basicConfig(level=logging.DEBUG if _debug else logging.INFO, stream=sys.stderr,
                        format=f"{prog}: %(message)s" if not _debug else f"{prog} %(name)s: %(message)s")
    try:
        app(args=args, prog_name=prog)
    except HalError as exc:
        if _debug:
            traceback.print_exc()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(0)


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event, *signums: int) -> Iterator[list[int]]:
    """The first of `signums` sets `stop` (the loop ends between frames); a second one acts as usual.

    Yields the list of signals caught, so the caller can tell Ctrl-C (SIGINT) from a service
    manager's stop (SIGTERM).
    """
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    previous = {s: signal.getsignal(s) for s in signums}

    def on_signal(signum: int, frame: object) -> None:
        caught.append(signum)
        stop.set()
        for s, handler in previous.items():
            signal.signal(s, handler)

    for s in signums:
        signal.signal(s, on_signal)
    try:
        yield caught
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def log_to(target: TextIO, stream: TextIO | None = None) -> Iterator[None]:
    """Send the log lines that go to `stream` (default stderr) through `target` meanwhile: a live
    display (the host's terminal status table) prints them above itself instead of being drawn
    over. The handlers themselves are this module's (`run_app`), so they are swapped here."""
    stream = sys.stderr if stream is None else stream
    swapped = [h for h in logging.getLogger().handlers
               if isinstance(h, logging.StreamHandler) and getattr(h, "stream", None) is stream]
    for h in swapped:
        h.setStream(target)
    try:
        yield
    finally:
        for h in swapped:
            h.setStream(stream)


def stop_on_ctrl_c(stop: threading.Event) -> contextlib.AbstractContextManager[list[int]]:
    """The first Ctrl-C sets `stop`; a second one interrupts."""
    return stop_on_signals(stop, signal.SIGINT)


class Progress:
    """A refreshing "recording OUT: 12/90 frames" line on stderr; a line each 10 % when not a terminal."""

    def __init__(self, out: Path, what: str = "recording") -> None:
        self.out = out
        self.what = what
        self.tty = sys.stderr.isatty()
        self._shown_s = 0.0
        self._decile = -1

    def __call__(self, done: int, total: int | None) -> None:
        text = f"{self.what} {self.out}: {done}/{total} frames" if total else f"{self.what} {self.out}: {done} frames"
        if self.tty:
            now_s = time.monotonic()
            if now_s - self._shown_s >= 0.1 or done == total:  # ~10 updates a second are plenty
                self._shown_s = now_s
                typer.echo(f"\r{text}", err=True, nl=False)
        else:
            decile = 10 * done // total if total else done // 100
            if decile != self._decile or done == total:
                self._decile = decile
                typer.echo(text, err=True)

    def end(self) -> None:
        if self.tty:
            typer.echo("", err=True)


devices = typer.Typer(help="Find cameras: list the URLs this machine offers.", no_args_is_help=True,
                      add_completion=False, rich_markup_mode=None)


@devices.command("list")
def devices_list() -> None:
    """Print one camera URL per line with a description (simulated and replay examples included).

    Every URL printed is valid input to --camera.
    """
    from hal.camera import discover, schemes

    found = discover()
    width = max((len(url) for url, _ in found), default=0)
    for url, description in found:
        typer.echo(f"{url:<{width}}  {description}")
    # The forms of the schemes that found nothing go to stderr, so stdout stays one URL a line.
    listed = {url.partition("://")[0] for url, _ in found}
    for name, scheme in schemes().items():
        if name not in listed:
            typer.echo(f"no {name}:// devices found; {scheme.form()} is {scheme.summary}", err=True)

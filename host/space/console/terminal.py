# SPDX-License-Identifier: MIT
"""The terminal status table: the console's numbers, refreshed in place on a terminal.

* `format_table(snapshot) -> str`: pure; a `StatusBoard.snapshot()` in, a compact table out
  (the run line with pose rate, capture→solved p50/p99 and kicks; the stage latencies; one line
  per camera with rate, loss, latency and alive; the six blobs with position, fused and rays).
  No colour and no escape codes, so it reads the same in a log or a test.
* `TerminalStatus(board, stream)`: a daemon thread that redraws the table a few times a second
  with ANSI cursor movement (up to the table's first line, clear to the end of the screen, draw).
  Other output must go through it (`write`, or `hal.cli.log_to` for the logging handlers), so a log
  line is printed above the table instead of being overdrawn by it.
* `terminal_stream()`: the stream to draw on, stderr or else stdout when a terminal, or None:
  then nothing is drawn and the loop's periodic one-line status log is what the operator sees.
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
from collections.abc import Mapping
from typing import Any, TextIO

__all__ = ["format_table", "TerminalStatus", "terminal_stream"]

_SHORT = {"head": "head", "left_hand": "lhand", "right_hand": "rhand", "left_foot": "lfoot",
          "right_foot": "rfoot", "torso": "torso"}
_STATUS = {"tracked": "T", "reinitialised": "I", "lost": "-", "missing": "?"}
_CELL = 5   # a blob's cell on a camera line: R in at most 4 characters and its status letter


def _r(n: int) -> str:
    """A reliability (the blob's pixel count) in at most 4 characters: 812, 3.1k, 25k."""
    if n < 1000:
        return str(n)
    return f"{n / 1000:.1f}k" if n < 9950 else f"{min(999, round(n / 1000))}k"


def _f(value: Any, fmt: str, none: str = "-") -> str:
    return none if value is None else format(value, fmt)


def _ms(v: float | None) -> str:
    """Milliseconds in about 4 characters: 0.42, 12.3, 154."""
    if v is None:
        return "-"
    return f"{v:.2f}" if abs(v) < 10 else f"{v:.1f}" if abs(v) < 100 else f"{v:.0f}"


def _age(ms: float | None) -> str:
    if ms is None:
        return "?"
    if ms < 1000:
        return f"{ms:.0f} ms"
    return f"{ms / 1000:.1f} s" if ms < 60_000 else f"{ms / 60_000:.0f} min"


def _sink_cell(k: Mapping[str, Any]) -> str:
    """One sink: name, poses written, and only what went wrong (dropped, errors)."""
    cell = f"{k['name']} {k['written']}"
    if k.get("dropped"):
        cell += f" -{k['dropped']}"
    if k.get("errors"):
        cell += " FAILED"
    return cell


def format_table(snapshot: Mapping[str, Any]) -> str:
    """A `StatusBoard.snapshot()` as a compact text table (no trailing newline), at most 80 columns."""
    s = snapshot
    lat = s.get("latency_ms") or {}
    kicks = s.get("kicks")
    pose = s.get("pose") or {}
    lines = [f"blobcap  {s.get('poses', 0)} poses at {_f(s.get('pose_rate_hz'), '.1f')}/s  capture→solved "
             f"p50 {_f(lat.get('total_p50'), '.1f')} p99 {_f(lat.get('total_p99'), '.1f')} ms  "
             f"kicks {'-' if kicks is None else kicks}"]
    stages = lat.get("stages_p50") or {}
    lines.append("p50 ms: " + " ".join(f"{k} {_ms(v)}" for k, v in stages.items())
                 + (f"  ({pose['fusion']}, {_age(pose['age_ms'])} old)" if pose else "  (no pose yet)"))
    robot = s.get("robot")
    if isinstance(robot, Mapping):
        lines.append("robot  " + "  ".join(f"{k} {v}" for k, v in robot.items()))
    sinks = s.get("sinks") or []
    if sinks:
        # What went wrong first, and wrapped: the redraw cuts lines at the terminal's width.
        cells = [_sink_cell(k) for k in sorted(sinks, key=lambda k: (not k.get("errors"), not k.get("dropped")))]
        row = "out  "
        for cell in cells:
            if len(row) + 2 + len(cell) > 80 and row.strip() != "out":
                lines.append(row)
                row = "     "
            row += "  " + cell
        lines.append(row)
    lines.append("")
    cams = s.get("cameras") or []
    names = [_SHORT.get(b["name"], b["name"][:_CELL]) for b in (cams[0]["blobs"] if cams else [])]
    lines.append(f"{'camera':<12}{'state':<6}{'pkt/s':>6}{'loss':>7}{'lat ms':>7}  "
                 + " ".join(f"{n:>{_CELL}}" for n in names))
    for c in cams:
        state = "?" if c.get("alive") is None else ("ended" if c.get("ended") else "alive" if c["alive"] else "DEAD")
        loss = "-" if c.get("loss_ratio") is None else f"{100 * c['loss_ratio']:.1f}%"
        rel = " ".join(f"{_r(b['reliability']):>{_CELL - 1}}{_STATUS.get(b['status'], '?')}" for b in c["blobs"])
        label = f"{c['id']} {c['name']}"[:11]
        lines.append(f"{label:<12}{state:<6}{_f(c.get('packets_per_s'), '.1f'):>6}{loss:>7}"
                     f"{_f(c.get('latency_ms'), '.1f'):>7}  {rel}")
    if cams:
        lines.append(f"{'':33}R per blob: T tracked, I re-found, - lost")
        clocks = [(c, c.get("clock")) for c in cams if (c.get("clock") or {}).get("synced")]
        if clocks:
            lines.append("")
            lines.append(f"{'clock sync':<12}{'offset ms':>16}{'± µs':>7}{'rtt µs':>8}{'drift ppm':>10}")
            for c, k in clocks:
                label = f"{c['id']} {c['name']}"[:11]
                lines.append(f"{label:<12}{_f(k.get('offset_ms'), '+.3f'):>16}{_f(k.get('uncertainty_us'), '.0f'):>7}"
                             f"{_f(k.get('rtt_us'), '.0f'):>8}{_f(k.get('drift_ppm'), '+.1f'):>10}")
    lines.append("")
    lines.append(f"{'blob':<12}{'x m':>8}{'y m':>8}{'z m':>8}  {'fused':<6}{'rays':>4}")
    for b in s.get("blobs") or []:
        p = b.get("position_m") or (None, None, None)
        lines.append(f"{b['name']:<12}{_f(p[0], '.3f'):>8}{_f(p[1], '.3f'):>8}{_f(p[2], '.3f'):>8}  "
                     f"{'yes' if b['fused'] else 'held':<6}{b['n_rays']:>4}")
    if s.get("note"):
        lines.append("")
        lines.append(str(s["note"]))
    return "\n".join(lines)


def terminal_stream() -> TextIO | None:
    """stderr if it is a terminal, else stdout if it is one, else None (and None for TERM=dumb)."""
    if os.environ.get("TERM") == "dumb":
        return None
    for stream in (sys.stderr, sys.stdout):
        try:
            if stream is not None and stream.isatty():
                return stream
        except (AttributeError, ValueError):  # closed or replaced by something without isatty
            continue
    return None


def _size(stream: TextIO) -> tuple[int, int]:
    """The terminal's (columns, lines) behind `stream`; $COLUMNS/$LINES or 80×24 when unknown."""
    try:
        size = os.get_terminal_size(stream.fileno())
    except (AttributeError, ValueError, OSError):
        size = None
    if size is None or size.columns <= 0 or size.lines <= 0:   # a pty nobody sized reports 0×0
        size = shutil.get_terminal_size()
    return size.columns, size.lines


class TerminalStatus:
    """Redraws `format_table(board.snapshot())` in place on `stream` every `interval_s`.

    Use as a context manager (or `start` / `close`). `write(text)` prints text above the table
    (it is a file-like object for a logging handler). The last table stays on screen at the end.
    """

    def __init__(self, board: Any, stream: TextIO, interval_s: float = 0.25) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, not {interval_s!r}")
        self.board = board
        self.stream = stream
        self.interval_s = interval_s
        self._lock = threading.Lock()
        self._drawn = 0          # lines of the table now on screen, the cursor just below them
        self._pending = ""       # a partial line written without its newline yet
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    # -- drawing ----------------------------------------------------------------------------------

    def _erase(self) -> str:
        # Cursor to the start of the table's first line, clear from there to the end of the screen.
        return f"\x1b[{self._drawn}F\x1b[J" if self._drawn else "\r\x1b[J"

    def refresh(self) -> None:
        """Draw the table now (the thread calls this every `interval_s`)."""
        try:
            text = format_table(self.board.snapshot())
        except Exception as exc:  # noqa: BLE001 - a display problem must not end the run
            text = f"status unavailable: {type(exc).__name__}: {exc}"
        width, height = _size(self.stream)
        # A wrapped or scrolled-off line would break the cursor arithmetic: cut to the screen.
        lines = [line[:max(20, width - 1)] for line in text.split("\n")][:max(3, height - 2)]
        with self._lock:
            try:
                self.stream.write(self._erase() + "\n".join(f"{line}\x1b[K" for line in lines) + "\n")
                self.stream.flush()
            except (OSError, ValueError):
                return
            self._drawn = len(lines)

    def write(self, text: str) -> int:
        """Print `text` above the table (whole lines; a partial one waits for its newline)."""
        with self._lock:
            self._pending += text
            if "\n" not in self._pending:
                return len(text)
            done, _, self._pending = self._pending.rpartition("\n")
            try:
                self.stream.write(self._erase() + done + "\n")
                self.stream.flush()
            except (OSError, ValueError):
                return len(text)
            self._drawn = 0
        # Redrawn by the thread, not here: `write` may be called from inside a snapshot (a provider
        # logging), and a snapshot must not recurse into itself.
        self._wake.set()
        return len(text)

    def flush(self) -> None:
        try:
            self.stream.flush()
        except (OSError, ValueError):
            pass

    def isatty(self) -> bool:
        return True

    # -- the thread -------------------------------------------------------------------------------

    def start(self) -> "TerminalStatus":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="blobcap-terminal-status", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.refresh()
            self._wake.wait(self.interval_s)
            self._wake.clear()

    def close(self) -> None:
        """Stop refreshing; the last table stays on screen."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.refresh()
        with self._lock:
            if self._pending:
                self.stream.write(self._pending + "\n")
                self._pending = ""
            self._drawn = 0   # what follows goes below the table

    def __enter__(self) -> "TerminalStatus":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

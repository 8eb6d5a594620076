# SPDX-License-Identifier: MIT
"""`blobcap-host bench --watch`: what watching the console costs the host, with a real browser.

Runs of `blobcap-host demo` (4 simulated cameras, the console on loopback), each with a live
phase of 2 × `seconds`: nobody watches the first half; in the second,

1. **unwatched**: still nobody (the two halves' ratio is the measurement's noise floor);
2. **client**: a viewer without a browser, asking what the 3-D view asks (the pose events,
   ``status.json`` once a second): the host's side of a viewer alone;
3. **3-D view**: headless Chromium opens the page, which draws the scene itself with WebGL
   (software: SwiftShader, as on a machine without a GPU) from the pose events;
4. **rendered view**: the page's "rendered by the host" view (``#rendered``), the host drawing
   and JPEG-encoding frames for it (the console as it was before the 3-D view).

Why one run for both: the host's CPU from one demo run to the next varied by more (7.5–9.9 % of
a core unwatched, on this shared machine) than a viewer costs; within a run the two halves
differ by the viewer, and by what the machine's other load did meanwhile (the unwatched runs
show how much). Each half is measured over its middle (from a third to five sixths of it),
from ``/proc``: the CPU time of the host's own processes (the demo's process and its children
other than the edge agents: the render worker) and of the browser's (every Chromium process);
from the page's ``status.json`` counters: poses, and the bytes sent to the viewer (events,
status polls, MJPEG); latency capture→solved p50 / p99 of the poses captured in the window
(the demo report's trace). With `repeat`, the modes' runs are interleaved and the table gives
medians. On this 2-core machine the browser's software WebGL shares the cores with the edges
and fusion: its cost shows in the latency. Needs ``chromium`` (Debian's); without it only the
first two.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

_TICK = os.sysconf("SC_CLK_TCK")
BROWSER_FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-dev-shm-usage", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1280,1000")


def _procs() -> dict[int, tuple[int, float, str]]:
    """pid -> (ppid, CPU seconds (user + system), cmdline) of every process now."""
    out = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
            cmd = Path(entry.path, "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        out[int(entry.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / _TICK, cmd)
    return out


def _tree(procs: dict[int, tuple[int, float, str]], root: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in procs.items():
        kids.setdefault(ppid, []).append(pid)
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        if pid in procs:
            out.append(pid)
            todo += kids.get(pid, [])
    return out


def _is_edge(cmd: str) -> bool:
    return "edge.cli" in cmd or "blobcap-edge" in cmd


def cpu_split(root: int, browser: int | None) -> dict[str, float]:
    """CPU seconds so far: the host's own processes under `root` (edges excluded), the edges,
    and the browser's tree."""
    procs = _procs()
    host = edges = 0.0
    for pid in _tree(procs, root):
        if _is_edge(procs[pid][2]):
            edges += procs[pid][1]
        else:
            host += procs[pid][1]
    web = sum(procs[p][1] for p in _tree(procs, browser)) if browser is not None else 0.0
    return {"host": host, "edges": edges, "browser": web}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _status(port: int) -> dict[str, Any] | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/status.json", timeout=2) as r:
            return json.loads(r.read())
    except (OSError, ValueError):
        return None


def _sent(status: dict[str, Any]) -> int:
    return int(status["view3d"]["bytes_sent"]) + int(status["http"]["bytes_sent"]) + int(status["video"]["bytes_sent"])


# A viewer without a browser: what the page asks of the host in its 3-D view (the pose events,
# status.json gzipped once a second on one kept-alive connection), so the host's side of a viewer is measured apart from
# the browser's drawing, which on this 2-core machine competes with the host for the cores.
_CLIENT = """
import http.client, socket, sys, threading, time
port = int(sys.argv[1])
def events():
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"GET /pose.events HTTP/1.1\\r\\nHost: x\\r\\n\\r\\n")
    while s.recv(65536):
        pass
threading.Thread(target=events, daemon=True).start()
conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)     # kept alive, as a browser does
while True:
    t = time.monotonic()
    conn.request("GET", "/status.json", headers={"Accept-Encoding": "gzip"})
    conn.getresponse().read()
    time.sleep(max(0.0, 1.0 - (time.monotonic() - t)))
"""


def _window(trace: dict[str, list], t0_ns: int, t1_ns: int) -> dict[str, float]:
    """Latency p50 / p99 (ms) of the poses captured in [t0_ns, t1_ns) (the report's trace)."""
    t = np.asarray(trace["t_capture_ns"], dtype=np.int64)
    lat = np.asarray(trace["latency_ms"], dtype=float)[(t >= t0_ns) & (t < t1_ns)]
    if not len(lat):
        return {"p50": float("nan"), "p99": float("nan"), "n": 0}
    return {"p50": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "n": int(len(lat))}


def _measure(port: int, demo: int, browser: int | None) -> tuple[dict[str, Any] | None, dict[str, float], int]:
    return _status(port), cpu_split(demo, browser), time.monotonic_ns()


def run_once(mode: str, seconds: float, work: Path, say: Callable[[str], None],
             demo_args: Sequence[str] = ()) -> dict[str, Any]:
    """One demo run with a live phase of 2 × `seconds`: nobody watches its first half; `mode`
    ("unwatched", "client", "3d", "rendered") watches the second (module docstring). Each half
    is measured over its middle, from a third to five sixths of it. demo_args: more of the
    demo's options (another motion, rig, --isolate)."""
    port = _free_port()
    report = work / f"report-{mode}.json"
    log = open(work / f"demo-{mode}.log", "wb")
    demo = subprocess.Popen([sys.executable, "-m", "host.cli", "demo", "--seconds", str(2 * seconds), "--console",
                             f"127.0.0.1:{port}", "--no-table", "--report", str(report), "--workdir",
                             str(work / f"demo-{mode}"), *demo_args], stdout=log, stderr=subprocess.STDOUT)
    browser = None
    windows: list[tuple[Any, ...]] = []
    try:
        deadline = time.monotonic() + 120
        while (s := _status(port)) is None or s.get("poses", 0) < 30:   # the live phase has begun
            if demo.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the demo did not start its live phase (log: {log.name})")
            time.sleep(0.2)
        live_t0 = time.monotonic()
        for half in (0, 1):
            h0 = live_t0 + half * seconds
            if half and mode == "client":
                browser = subprocess.Popen([sys.executable, "-c", _CLIENT, str(port)], stdout=subprocess.DEVNULL,
                                           stderr=subprocess.DEVNULL, start_new_session=True)
            elif half and mode != "unwatched":
                chromium = shutil.which("chromium")
                url = f"http://127.0.0.1:{port}/" + ("#rendered" if mode == "rendered" else "")
                browser = subprocess.Popen([chromium, *BROWSER_FLAGS, f"--user-data-dir={work / ('profile-' + mode)}",
                                            url], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                           start_new_session=True)
            time.sleep(max(0.0, h0 + seconds / 3 - time.monotonic()))
            if half and mode != "unwatched" and not _watched(_status(port) or {}):
                raise RuntimeError(f"the {mode} viewer was not streaming a third of the way into its half; "
                                   f"raise --seconds (log: {log.name})")
            first = _measure(port, demo.pid, browser.pid if browser else None)
            time.sleep(max(0.0, h0 + seconds * 5 / 6 - time.monotonic()))
            windows.append((first, _measure(port, demo.pid, browser.pid if browser else None)))
        demo.wait(timeout=2 * seconds + 120)
    finally:
        if browser is not None:
            os.killpg(browser.pid, signal.SIGTERM)
            browser.wait(timeout=30)
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            demo.wait(timeout=60)
        log.close()
    figures = json.loads(report.read_text())
    halves = []
    for (s0, c0, t0), (s1, c1, t1) in windows:
        if s0 is None or s1 is None:
            raise RuntimeError(f"the console stopped answering during the {mode} run")
        span = (t1 - t0) / 1e9
        poses = s1["poses"] - s0["poses"]
        halves.append({"window_s": span, "poses": poses,
                       "host_cpu_s_per_s": (c1["host"] - c0["host"]) / span,
                       "edges_cpu_s_per_s": (c1["edges"] - c0["edges"]) / span,
                       "browser_cpu_s_per_s": (c1["browser"] - c0["browser"]) / span,
                       "bytes_per_pose": (_sent(s1) - _sent(s0)) / max(1, poses),
                       "event_streams": s1["view3d"]["streams"], "mjpeg_streams": s1["video"]["streams"],
                       "latency_ms": _window(figures["latency_trace"], t0, t1)})
    before, after = halves
    say(f"{mode}: {before['host_cpu_s_per_s']:.1%} of a core unwatched, {after['host_cpu_s_per_s']:.1%} in the "
        f"second half ({after['poses']} poses)")
    ratio = after["host_cpu_s_per_s"] / before["host_cpu_s_per_s"] if before["host_cpu_s_per_s"] > 0 else None
    return {"mode": mode, "before": before, "after": after, "host_cpu_ratio": ratio}


def _watched(status: dict[str, Any]) -> bool:
    return status.get("view3d", {}).get("streams", 0) > 0 or status.get("video", {}).get("streams", 0) > 0


MODES = ("unwatched", "client", "3d", "rendered")


def watch(seconds: float = 30.0, repeat: int = 1, say: Callable[[str], None] = lambda _: None,
          demo_args: Sequence[str] = (), views: Sequence[str] = MODES) -> dict[str, Any]:
    """The runs (module docstring), `repeat` times each, interleaved; per mode the median ratio
    of the host's CPU watched to unwatched in the same run (and the spread). views: the modes
    to run ("unwatched", the control, always)."""
    unknown = set(views) - set(MODES)
    if unknown:
        raise ValueError(f"--views: {', '.join(sorted(unknown))} unknown; choose from {', '.join(MODES)}")
    modes = [m for m in MODES if m == "unwatched" or m in views]
    if shutil.which("chromium") is None and {"3d", "rendered"} & set(modes):
        say("chromium is not installed (apt-get install chromium): no browser runs")
        modes = [m for m in modes if m not in ("3d", "rendered")]
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix="blobcap-bench-watch-") as tmp:
        for k in range(repeat):
            for mode in modes:
                say(f"demo, {mode} ({2 * seconds:g} s, run {k + 1} of {repeat}) ...")
                work = Path(tmp) / f"{mode}-{k}"
                work.mkdir()
                runs[mode].append(run_once(mode, seconds, work, say, demo_args))
    summary = {}
    for mode, rs in runs.items():
        ratios = [r["host_cpu_ratio"] for r in rs if r["host_cpu_ratio"] is not None]
        summary[mode] = {"host_cpu_ratio_median": float(np.median(ratios)) if ratios else None,
                         "host_cpu_ratio_range": [min(ratios), max(ratios)] if ratios else None}
    # What the viewer alone costs: its runs' second-half ratio over the unwatched runs' (whatever
    # the demo's second half does differently, and the machine's drift, cancel).
    control = summary["unwatched"]["host_cpu_ratio_median"]
    for mode in modes:
        m = summary[mode]["host_cpu_ratio_median"]
        summary[mode]["host_cpu_net_ratio"] = m / control if m is not None and control else None
    return {"seconds": seconds, "repeat": repeat, "demo_args": list(demo_args), "runs": runs, "summary": summary}


def format_table(r: dict[str, Any]) -> str:
    def med(halves: list[dict[str, Any]], key: str) -> float:
        return float(np.median([x[key] for x in halves]))

    lines = [f"watching the console: the demo on 4 simulated cameras, each run unwatched for {r['seconds']:g} s then "
             f"watched for {r['seconds']:g} s ({r['repeat']} run(s) a view; medians)"
             + (f"; demo {' '.join(r['demo_args'])}" if r.get("demo_args") else ""),
             f"{'view':<11}{'host CPU':>9}{'watched':>9}{'×':>6}{'range':>12}{'net ×':>7}{'browser':>9}"
             f"{'B/pose':>8}{'p50/p99 ms before':>19}{'watched':>13}"]
    for mode in sorted(r["runs"], key=MODES.index):     # (a --json round trip sorts the keys)
        rs = r["runs"][mode]
        b, a = [x["before"] for x in rs], [x["after"] for x in rs]
        sm = r["summary"][mode]
        ratio = "–" if sm["host_cpu_ratio_median"] is None else f"{sm['host_cpu_ratio_median']:.2f}"
        span = "–" if sm["host_cpu_ratio_range"] is None else "{:.2f}–{:.2f}".format(*sm["host_cpu_ratio_range"])
        lb = np.median([x["latency_ms"]["p50"] for x in b]), np.median([x["latency_ms"]["p99"] for x in b])
        la = np.median([x["latency_ms"]["p50"] for x in a]), np.median([x["latency_ms"]["p99"] for x in a])
        net = "–" if sm["host_cpu_net_ratio"] is None else f"{sm['host_cpu_net_ratio']:.2f}"
        lines.append(f"{mode:<11}{100 * med(b, 'host_cpu_s_per_s'):>8.1f}%{100 * med(a, 'host_cpu_s_per_s'):>8.1f}%"
                     f"{ratio:>6}{span:>12}{net:>7}{100 * med(a, 'browser_cpu_s_per_s'):>8.1f}%"
                     f"{med(a, 'bytes_per_pose'):>8.0f}"
                     f"{lb[0]:>11.1f} / {lb[1]:<5.1f}{la[0]:>7.1f} / {la[1]:<5.1f}")
    lines.append("CPU: % of one core; host = the demo's process and its render worker (the edges apart), in the same "
                 "run before and while watched; 'unwatched' is nobody in both halves (the noise floor); net ×: the "
                 "view's × over the unwatched runs' (what the viewer alone costs); B/pose: bytes sent to the viewer "
                 "per pose")
    return "\n".join(lines)

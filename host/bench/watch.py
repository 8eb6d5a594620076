# SPDX-License-Identifier: MIT
"""`blobcap-host bench --watch`: what watching the console costs the host, with a real browser.

Four runs of `blobcap-host demo` (4 simulated cameras, the console on loopback), each
`seconds` long:

1. **unwatched**: nobody opens the console;
2. **client**: a viewer without a browser, asking what the 3-D view asks (the pose events,
   ``status.json`` once a second): the host's side of a viewer alone;
3. **3-D view**: headless Chromium opens the page, which draws the scene itself with WebGL
   (software: SwiftShader, as on a machine without a GPU) from the pose events;
4. **rendered view**: the page's "rendered by the host" view (``#rendered``), the host drawing
   and JPEG-encoding frames for it (the console as it was before the 3-D view).

Measured in the middle of each run's live phase (from a third to five sixths of it), from
``/proc``: the CPU time of the host's own processes (the demo's process and its children other
than the edge agents: the render worker) and of the browser's (every Chromium process);
from the page's ``status.json`` counters: poses, and the bytes sent to the viewer (events,
status polls, MJPEG). Latency capture→solved p50 / p99 from the demo's report (its whole live
phase). On this 2-core machine the browser's software WebGL shares the cores with the edges and
fusion: its cost shows in the latency. Needs ``chromium`` (Debian's); without it only the first
run is made.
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
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
# status.json gzipped once a second), so the host's side of a viewer is measured apart from
# the browser's drawing, which on this 2-core machine competes with the host for the cores.
_CLIENT = """
import socket, sys, threading, time, urllib.request
port = int(sys.argv[1])
def events():
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"GET /pose.events HTTP/1.1\\r\\nHost: x\\r\\n\\r\\n")
    while s.recv(65536):
        pass
threading.Thread(target=events, daemon=True).start()
while True:
    t = time.monotonic()
    req = urllib.request.Request(f"http://127.0.0.1:{port}/status.json", headers={"Accept-Encoding": "gzip"})
    urllib.request.urlopen(req, timeout=5).read()
    time.sleep(max(0.0, 1.0 - (time.monotonic() - t)))
"""


def run_once(mode: str, seconds: float, work: Path, say: Callable[[str], None]) -> dict[str, Any]:
    """One demo run, `mode` "unwatched", "client", "3d" or "rendered" (module docstring)."""
    port = _free_port()
    report = work / f"report-{mode}.json"
    log = open(work / f"demo-{mode}.log", "wb")
    demo = subprocess.Popen([sys.executable, "-m", "host.cli", "demo", "--seconds", str(seconds), "--console",
                             f"127.0.0.1:{port}", "--no-table", "--report", str(report), "--workdir",
                             str(work / f"demo-{mode}")], stdout=log, stderr=subprocess.STDOUT)
    browser = None
    try:
        deadline = time.monotonic() + 120
        while (s := _status(port)) is None or s.get("poses", 0) < 30:   # the live phase has begun
            if demo.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the demo did not start its live phase (log: {log.name})")
            time.sleep(0.2)
        live_t0 = time.monotonic()
        if mode == "client":
            browser = subprocess.Popen([sys.executable, "-c", _CLIENT, str(port)], stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL, start_new_session=True)
        elif mode != "unwatched":
            chromium = shutil.which("chromium")
            url = f"http://127.0.0.1:{port}/" + ("#rendered" if mode == "rendered" else "")
            browser = subprocess.Popen([chromium, *BROWSER_FLAGS, f"--user-data-dir={work / ('profile-' + mode)}", url],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(max(0.0, live_t0 + seconds / 3 - time.monotonic()))
        s0, c0, t0 = _status(port), cpu_split(demo.pid, browser.pid if browser else None), time.monotonic()
        time.sleep(max(0.0, live_t0 + seconds * 5 / 6 - time.monotonic()))
        s1, c1, t1 = _status(port), cpu_split(demo.pid, browser.pid if browser else None), time.monotonic()
        demo.wait(timeout=seconds + 120)
    finally:
        if browser is not None:
            os.killpg(browser.pid, signal.SIGTERM)
            browser.wait(timeout=30)
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            demo.wait(timeout=60)
        log.close()
    if s0 is None or s1 is None:
        raise RuntimeError(f"the console stopped answering during the {mode} run")
    poses = s1["poses"] - s0["poses"]
    span = t1 - t0
    figures = json.loads(report.read_text())
    say(f"{mode}: {poses} poses in {span:.1f} s")
    return {"mode": mode, "window_s": span, "poses": poses,
            "host_cpu_s_per_s": (c1["host"] - c0["host"]) / span, "edges_cpu_s_per_s": (c1["edges"] - c0["edges"]) / span,
            "browser_cpu_s_per_s": (c1["browser"] - c0["browser"]) / span,
            "bytes_per_pose": (_sent(s1) - _sent(s0)) / max(1, poses),
            "event_streams": s1["view3d"]["streams"], "mjpeg_streams": s1["video"]["streams"],
            "latency_ms": {k: figures["latency_ms"][k] for k in ("p50", "p95", "p99")}}


def watch(seconds: float = 30.0, say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """The runs (module docstring) and the ratios against the unwatched one."""
    modes = ["unwatched", "client"] + (["3d", "rendered"] if shutil.which("chromium") else [])
    if len(modes) == 1:
        say("chromium is not installed (apt-get install chromium): only the unwatched run")
    with tempfile.TemporaryDirectory(prefix="blobcap-bench-watch-") as tmp:
        runs = {}
        for mode in modes:
            say(f"demo, {mode} ({seconds:g} s) ...")
            runs[mode] = run_once(mode, seconds, Path(tmp), say)
    base = runs["unwatched"]["host_cpu_s_per_s"]
    for r in runs.values():
        r["host_cpu_ratio"] = r["host_cpu_s_per_s"] / base if base > 0 else None
    return {"seconds": seconds, "runs": runs}


def format_table(r: dict[str, Any]) -> str:
    lines = [f"watching the console, demo of {r['seconds']:g} s on 4 simulated cameras (CPU in the middle of the "
             "live phase)",
             f"{'view':<11}{'host CPU':>10}{'× unw.':>8}{'browser':>9}{'edges':>7}{'B/pose':>8}{'p50 ms':>8}"
             f"{'p99 ms':>8}"]
    for mode, x in r["runs"].items():
        ratio = "–" if x["host_cpu_ratio"] is None else f"{x['host_cpu_ratio']:.2f}"
        lines.append(f"{mode:<11}{100 * x['host_cpu_s_per_s']:>9.1f}%{ratio:>8}{100 * x['browser_cpu_s_per_s']:>8.1f}%"
                     f"{100 * x['edges_cpu_s_per_s']:>6.0f}%{x['bytes_per_pose']:>8.0f}{x['latency_ms']['p50']:>8.1f}"
                     f"{x['latency_ms']['p99']:>8.1f}")
    lines.append("CPU: % of one core; host = the demo's process and its render worker (the edges apart); "
                 "B/pose: bytes sent to the viewer per pose")
    return "\n".join(lines)

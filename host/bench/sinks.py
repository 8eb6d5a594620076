# SPDX-License-Identifier: MIT
"""`blobcap-host bench --sinks`: what each stream and file out costs per pose, and the pose rate
with every one of them on.

The poses are the host's own: `Pipeline.process` over the pipeline bench's groups (4 cameras of
an arc rig, the simulator's `exercise`, pixel noise, occlusions). Each sink runs as it does live,
on its own thread behind `host.sinks.BackgroundSink`: VMC and plain OSC to a UDP socket on this
machine that reads nothing (the kernel drops what overflows, as a receiver that went away), LSL
with no inlet (liblsl still encodes and buffers every sample), Rerun, BVH, CSV, TRC and C3D to
files in a temporary folder. Reported per sink: the median CPU time of a pose on the sink's thread
(`SinkStats.cost_ms`) and the median time the pose loop spent handing a pose over (what the
capture→pose path pays). Then the loop free-running (no pacing) with no sink and with every
sink: poses per second and the process's CPU seconds per pose (threads included), so the
sinks' share of the cores is read off one ratio. Medians; machines here are shared and noisy.
"""

from __future__ import annotations

import contextlib
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from host.bench.pipeline import synthetic_groups
from host.config import StreamOptions
from host.loop import Pipeline, PipelineConfig
from host.recording.export import ExportPaths, exporting
from host.stream import open_streams

SINKS = ("VMC", "OSC", "LSL", "Rerun", "BVH", "CSV", "TRC", "C3D")


def _has_rerun() -> bool:
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def _open(names: tuple[str, ...], folder: Path, port: int, config: PipelineConfig, rig: Any,
          say: Callable[[str], None]) -> Iterator[list[Any]]:
    dest = (f"127.0.0.1:{port}",)
    with contextlib.ExitStack() as stack:
        sinks = stack.enter_context(open_streams(StreamOptions(
            vmc=dest if "VMC" in names else (), osc=dest if "OSC" in names else (),
            lsl="blobcap-bench" if "LSL" in names else None), fps=30.0, rig=rig, say=say))
        paths = ExportPaths(**{k.lower(): folder / f"bench.{k.lower()}" for k in names if k in ("BVH", "CSV", "TRC",
                                                                                               "C3D")},
                            rrd=folder / "bench.rrd" if "Rerun" in names and _has_rerun() else None)
        sinks += stack.enter_context(exporting(paths, config, rig))
        yield sinks


def _run(groups: list, rig: Any, config: PipelineConfig, names: tuple[str, ...], folder: Path, port: int,
         say: Callable[[str], None]) -> dict[str, Any]:
    clock = time.perf_counter_ns
    pipeline = Pipeline(rig, config)
    handover_ns: list[int] = []
    with _open(names, folder, port, config, rig, say) as sinks:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for g in groups:
            pose = pipeline.process(g, clock)
            t0 = clock()
            for s in sinks:
                s(pose)
            handover_ns.append(clock() - t0)
        wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0          # after close: the sinks' last poses are in it
    stats = [s.stats() for s in sinks]
    return {"sinks": {k.name: {"cost_ms": k.cost_ms, "written": k.written, "dropped": k.dropped,
                               "errors": k.errors} for k in stats},
            "handover_us": float(np.median(handover_ns)) / 1e3, "poses_per_s": len(groups) / wall,
            "cpu_ms_per_pose": 1e3 * cpu / len(groups)}


def bench(frames: int = 900, cameras: int = 4, say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """Each sink alone, then none and all (module docstring)."""
    rig, groups = synthetic_groups(cameras, frames, 0.5, 0)
    config = PipelineConfig(compare=False)
    warm = Pipeline(rig, config)
    for g in groups[:30]:
        warm.process(g, time.perf_counter_ns)
    sink_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink_socket.bind(("127.0.0.1", 0))
    port = sink_socket.getsockname()[1]
    out: dict[str, Any] = {"frames": frames, "cameras": cameras, "each": {}}
    try:
        with tempfile.TemporaryDirectory(prefix="blobcap-bench-sinks-") as tmp:
            for name in SINKS:
                say(f"{name} ...")
                r = _run(groups, rig, config, (name,), Path(tmp), port, say)
                if name not in r["sinks"]:
                    out["each"][name] = None           # LSL without pylsl, Rerun without rerun-sdk
                    continue
                out["each"][name] = {**r["sinks"][name], "handover_us": r["handover_us"]}
            say("no sink, then every sink, free-running ...")
            out["none"] = _run(groups, rig, config, (), Path(tmp), port, say)
            out["all"] = _run(groups, rig, config, SINKS, Path(tmp), port, say)
    finally:
        sink_socket.close()
    out["cpu_ratio_all_vs_none"] = out["all"]["cpu_ms_per_pose"] / out["none"]["cpu_ms_per_pose"]
    return out


def format_table(r: dict[str, Any]) -> str:
    lines = [f"sinks, {r['frames']} poses from {r['cameras']} cameras (medians)",
             f"{'sink':<6}{'CPU ms/pose':>12}{'hand-over µs':>14}{'written':>9}{'dropped':>9}{'errors':>8}"]
    for name, s in r["each"].items():
        if s is None:
            lines.append(f"{name:<6}  (not available here)")
            continue
        cost = "–" if s["cost_ms"] is None else f"{s['cost_ms']:.3f}"
        lines.append(f"{name:<6}{cost:>12}{s['handover_us']:>14.1f}{s['written']:>9}{s['dropped']:>9}{s['errors']:>8}")
    for key, label in (("none", "no sink"), ("all", "every sink")):
        x = r[key]
        lines.append(f"{label:<11} {x['poses_per_s']:>7.0f} poses/s free-running, {x['cpu_ms_per_pose']:.2f} ms CPU a "
                     f"pose (all threads), hand-over {x['handover_us']:.1f} µs")
    extra = r["all"]["cpu_ms_per_pose"] - r["none"]["cpu_ms_per_pose"]
    lines.append(f"every sink adds {extra:.2f} ms CPU a pose ({r['cpu_ratio_all_vs_none']:.2f}× none): "
                 f"{100 * extra * 30 / 1e3:.1f} % of one core at 30 poses/s")
    return "\n".join(lines)

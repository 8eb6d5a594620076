# SPDX-License-Identifier: MIT
"""Benchmarks that run the whole simulated system twice and compare: `blobcap-host bench --isolate`
and `blobcap-host bench --phases`.

* ``--isolate``: the default demo on one machine, then the same with every edge on its own
  simulated PC (`hal.netns`: another network stack, a CLOCK_MONOTONIC hours away). Prints the 3-D
  error of both and their ratio, and each camera's clock offset as the host estimated it against
  the true one, 2 s after its first sync exchange and at the end.
* ``--phases``: triggered cameras (every camera captures at the same instant) against free-running
  ones (``sim://?phase=random``: a phase per camera over the whole frame period), on `exercise` and
  `kick`. Prints the hands' error of both, the ratio, and the latency capture → solved that
  fusing free-running views at one instant costs.

Each run is a real `host.demo.run.run_demo` (edge processes, UDP, the live host), so the figures
include everything a live run has; machines here are shared, so repeat runs and compare ratios.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

from host.demo.run import DemoConfig, run_demo

BLOBS = ("head", "left_hand", "right_hand", "left_foot", "right_foot", "torso")


def _quiet(config: DemoConfig) -> DemoConfig:
    return dataclasses.replace(config, render=None)


def _summary(report: dict[str, Any]) -> dict[str, Any]:
    e = report.get("error_mm", {})
    return {"frames": report.get("frames", 0),
            "error_mm": {b: {"median": e[b]["median"], "p95": e[b]["p95"]} for b in BLOBS if b in e},
            "latency_ms": report.get("latency_ms", {}), "clock": report.get("clock", {}),
            "packets": report.get("packets", {})}


def run_pair(a: DemoConfig, b: DemoConfig, say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """Run demo `a`, then `b`; their summaries and b's error medians over a's, per blob."""
    out = {}
    for name, config in (("a", a), ("b", b)):
        say(f"running the demo: {config.motion}, isolate={config.isolate}, phases={config.phases}, "
            f"{config.seconds:g} s ...")
        out[name] = _summary(run_demo(_quiet(config)).report)
    ea, eb = out["a"]["error_mm"], out["b"]["error_mm"]
    out["ratio"] = {blob: eb[blob]["median"] / ea[blob]["median"] for blob in ea if blob in eb and ea[blob]["median"]}
    return out


def isolate(seconds: float = 20.0, cameras: int = 4, say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    plain = DemoConfig(cameras=cameras, seconds=seconds)
    return {"isolate": run_pair(plain, dataclasses.replace(plain, isolate=True), say)}


def phases(seconds: float = 20.0, motions: Sequence[str] = ("exercise", "kick"), cameras: int = 4,
           say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    out = {}
    for motion in motions:
        triggered = DemoConfig(cameras=cameras, seconds=seconds, motion=motion)
        out[motion] = run_pair(triggered, dataclasses.replace(triggered, phases="random"), say)
    return {"phases": out}


def _errors(label: str, s: dict[str, Any]) -> str:
    e = s["error_mm"]
    lat = s["latency_ms"]
    return (f"  {label:<14}" + "  ".join(f"{b} {e[b]['median']:.1f}/{e[b]['p95']:.1f}" for b in BLOBS if b in e)
            + f"   latency p50 {lat.get('p50', float('nan')):.1f} p99 {lat.get('p99', float('nan')):.1f} ms"
            + f"   ({s['frames']} poses)")


def format_table(result: dict[str, Any]) -> str:
    lines = []
    if "isolate" in result:
        r = result["isolate"]
        lines.append("one machine vs every edge on its own simulated PC (network + time namespaces), "
                     "3-D error median/p95 mm:")
        lines.append(_errors("one machine", r["a"]))
        lines.append(_errors("isolated", r["b"]))
        lines.append("  ratio (isolated / one machine, medians): " +
                     ", ".join(f"{b} {v:.2f}" for b, v in r["ratio"].items()))
        lines.append("  clock offset host − edge, estimated vs true (error at 2 s after the first exchange / at the end):")
        for cam, c in r["b"]["clock"].items():
            at2 = c.get("error_at_2s_ns")
            end = c.get("error_ns")
            lines.append(f"    camera {cam}: true {c['true_offset_ns'] / 1e9:+.6f} s, error "
                         f"{'–' if at2 is None else f'{at2 / 1e3:+.0f} µs'} / {'–' if end is None else f'{end / 1e3:+.0f} µs'}"
                         f" (± {c['uncertainty_ns'] / 1e3:.0f} µs stated, rtt {c['rtt_ns'] / 1e3:.0f} µs, "
                         f"drift {c['drift_ppm']:+.1f} ppm)")
    for motion, r in result.get("phases", {}).items():
        lines.append(f"{motion}: triggered vs free-running (random phase per camera), 3-D error median/p95 mm:")
        lines.append(_errors("triggered", r["a"]))
        lines.append(_errors("free-running", r["b"]))
        la, lb = r["a"]["latency_ms"], r["b"]["latency_ms"]
        lines.append(f"  hands ratio {r['ratio'].get('left_hand', float('nan')):.2f} / "
                     f"{r['ratio'].get('right_hand', float('nan')):.2f} (target ≤ 1.3); latency cost p50 "
                     f"{lb.get('p50', 0) - la.get('p50', 0):+.1f} ms, p99 {lb.get('p99', 0) - la.get('p99', 0):+.1f} ms")
    return "\n".join(lines)

# SPDX-License-Identifier: MIT
"""`blobcap-host bench --impair`: the demo through a lossy network, against the same demo without.

Each row is a real `host.demo.run.run_demo` (edge processes, signed UDP, the live host) whose edges
send through a `hal.impair` relay (its own process) with the row's impairment: none; 10 % loss;
30 % loss with 5 % duplicates and 5 % reordered; 1 % corrupted (which the rig key refuses); and
the two loss rows again with the adaptive deadline (`ReceiverConfig.adaptive_deadline`).
Printed per row: poses per second and its ratio to the unimpaired row, the hands' median 3-D
error and its ratio, and the latency capture → solved (p50 / p99), which rises under loss by
however long the host waits for a view that never comes.
Targets (issue 12): 10 % loss: pose rate ≥ 0.9, hands ≤ 1.2×; 30 % + 5 % + 5 %: ≥ 0.7, ≤ 1.5×.
"""

from __future__ import annotations

from typing import Any, Callable

from hal.impair import ImpairConfig
from host.demo.run import DemoConfig, run_demo
from host.loop import PipelineConfig
from host.receiver import ReceiverConfig

ROWS: tuple[tuple[str, ImpairConfig | None, bool], ...] = (
    ("none", None, False),
    ("loss 10 %", ImpairConfig(loss=0.10), False),
    ("loss 30 %, dup 5 %, reorder 5 %", ImpairConfig(loss=0.30, duplicate=0.05, reorder=0.05), False),
    ("corrupt 1 %", ImpairConfig(corrupt=0.01), False),
    ("loss 10 %, adaptive deadline", ImpairConfig(loss=0.10), True),
    ("loss 30 %, dup, reorder, adaptive", ImpairConfig(loss=0.30, duplicate=0.05, reorder=0.05), True),
)


def _row(report: dict[str, Any]) -> dict[str, Any]:
    e = report.get("error_mm", {})
    hands = [e[b]["median"] for b in ("left_hand", "right_hand") if b in e]
    return {"poses": report.get("frames", 0), "pose_fps": report.get("pose_fps", 0.0),
            "hands_median_mm": sum(hands) / len(hands) if hands else float("nan"),
            "latency_ms": report.get("latency_ms", {}), "packets": report.get("packets", {}),
            "relay": (report.get("impairment") or {}).get("relay")}


def impair(seconds: float = 20.0, cameras: int = 4, rows=ROWS, say: Callable[[str], None] = lambda _: None
           ) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, config, adaptive in rows:
        say(f"impairment: {name}, {seconds:g} s demo ...")
        host = PipelineConfig(receiver=ReceiverConfig(adaptive_deadline=adaptive))
        out[name] = _row(run_demo(DemoConfig(cameras=cameras, seconds=seconds, render=None, impair=config,
                                             host=host)).report)
    base = out[rows[0][0]]
    for name, r in out.items():
        r["pose_rate_ratio"] = r["poses"] / base["poses"] if base["poses"] else float("nan")
        r["hands_ratio"] = r["hands_median_mm"] / base["hands_median_mm"] if base["hands_median_mm"] else float("nan")
    return out


def format_table(result: dict[str, Any]) -> str:
    lines = [f"{'impairment':<34}{'poses':>7}{'rate×':>7}{'hands mm':>10}{'×':>6}{'lat p50':>9}{'p99 ms':>8}"
             f"{'lost':>6}{'refused':>9}"]
    for name, r in result.items():
        lat, p = r["latency_ms"], r["packets"]
        lines.append(f"{name:<34}{r['poses']:>7}{r['pose_rate_ratio']:>7.2f}{r['hands_median_mm']:>10.1f}"
                     f"{r['hands_ratio']:>6.2f}{lat.get('p50', float('nan')):>9.1f}{lat.get('p99', float('nan')):>8.1f}"
                     f"{p.get('lost', 0):>6}{p.get('auth_failed', 0):>9}")
    return "\n".join(lines)

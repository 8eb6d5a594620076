# SPDX-License-Identifier: MIT
"""What the live view costs: drawing and encoding a frame (`draw_bench`), and what a render thread
or process adds to the fusion loop's time per pose (`loop_bench`); `blobcap-host bench --render`.
``python -m host.bench.render [--frames N] [--save PNG]`` prints the first.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import cv2
import numpy as np

from hal.clock import SystemClock
from host.body import BodyDims, Pose, forward_kinematics
from host.space.render import Hud, RenderConfig, Renderer, ViewCamera
from host.space.scene import SceneConfig, SceneState
from host.space.worker import RenderWorker, WorkerConfig


def _sample_pose(t_s: float, dims: BodyDims) -> Pose:
    """The benchmark's moving body at time t_s: arms waving, the right leg kicking, standing."""
    limbs = np.zeros((4, 5))
    limbs[:2, 0] = (0.0, math.pi)                             # arms out to each side ...
    limbs[:2, 1] = 0.9 + 0.4 * math.sin(t_s * 2.0)            # ... waving up and down
    limbs[:2, 4] = -0.6
    kick = max(0.0, math.sin(t_s * 2.5))
    limbs[3, 0] = -math.pi / 2                                # the right leg swings forward
    limbs[3, 1] = 0.9 * kick
    limbs[3, 4] = -0.9 * (1.0 - kick)
    ankle_m = 0.039 * (dims.height_m or 1.75)
    standing_m = ankle_m + dims.shin_m + dims.thigh_m + dims.torso_down_m
    return Pose(np.array([0.0, 0.0, standing_m]), np.array([0.0, 0.05, 0.0]), limbs)


def demo_frame(renderer: Renderer | None = None, t_s: float = 0.6) -> np.ndarray:
    """One frame of the benchmark's scene (the 4-camera arc rig, a kicking body, a rolling ball)."""
    from hal.calibration import arc_rig

    dims = BodyDims.from_height(1.75)
    renderer = renderer or Renderer(rig=arc_rig(4), dims=dims)
    r = renderer.scene.ball_radius_m
    state = SceneState(ball_m=(0.35, 0.55, r), velocity_mps=(1.0, 0.5, 0.0), orientation=_tilted(t_s), kicks=2,
                       last_kick_speed_mps=4.2, last_kick_t_s=0.0)
    body = forward_kinematics(_sample_pose(t_s, dims), dims)
    return renderer.draw(body, state, Hud(fps=30.0, latency_ms=12.3, pose=42))


def _tilted(angle: float) -> tuple[float, ...]:
    c, s = math.cos(angle), math.sin(angle)
    return (1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)


def draw_bench(frames: int = 300, *, size: tuple[int, int] = (1280, 720), jpeg_quality: int = 80, cameras: int = 4,
          threads: int = 1) -> dict[str, float]:
    """Time `Renderer.draw` and the JPEG encoding of its frames, one frame at a time.

    The scene is like the live demo's: the 4-camera arc rig, a body waving its arms and kicking
    with the right leg, the ball rolling and bouncing off the walls, the HUD. OpenCV runs on
    `threads` threads (1: what one core gives). Returns the median and p95 ms of the draw, of the
    JPEG encoding and of both, the frame rate the median allows, and the context (size, load).
    """
    from hal.calibration import arc_rig
    from host.space.scene import feet_of, step

    previous = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        dims = BodyDims.from_height(1.75)
        scene_cfg = SceneConfig()
        renderer = Renderer(RenderConfig(view=ViewCamera(size=size)), rig=arc_rig(cameras), scene=scene_cfg,
                            dims=dims)
        state = SceneState.initial(scene_cfg)
        out = np.empty_like(renderer.background)
        draw_ms, jpeg_ms = [], []
        for k in range(frames + 20):
            t = k / 30.0
            body = forward_kinematics(_sample_pose(t, dims), dims)
            if k % 90 == 0:      # keep the ball moving through the frame
                state = SceneState(ball_m=(0.3, 0.5, scene_cfg.ball_radius_m), velocity_mps=(1.2, 0.8, 0.0),
                                   t_s=state.t_s, kicks=state.kicks)
            state, _ = step(state, feet_of(body.joints_m), t, scene_cfg)
            t0 = time.perf_counter_ns()
            renderer.draw(body, state, Hud(fps=30.0, latency_ms=12.3, pose=k), out=out)
            t1 = time.perf_counter_ns()
            cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            t2 = time.perf_counter_ns()
            if k >= 20:                      # warm-up: caches, first allocations
                draw_ms.append((t1 - t0) / 1e6)
                jpeg_ms.append((t2 - t1) / 1e6)
        d, j = np.array(draw_ms), np.array(jpeg_ms)
        both = d + j
        return {"draw_median_ms": float(np.median(d)), "draw_p95_ms": float(np.percentile(d, 95)),
                "jpeg_median_ms": float(np.median(j)), "jpeg_p95_ms": float(np.percentile(j, 95)),
                "frame_median_ms": float(np.median(both)), "frame_p95_ms": float(np.percentile(both, 95)),
                "fps_at_median": float(1000.0 / np.median(both)), "frames": frames, "width": size[0],
                "height": size[1], "opencv_threads": threads, "load_1min": _load()}
    finally:
        cv2.setNumThreads(previous)


def _load() -> float:
    try:
        import os
        return float(os.getloadavg()[0])
    except OSError:
        return math.nan


def format_draw(result: dict[str, float]) -> str:
    return (f"render {result['width']}×{result['height']}, {result['frames']} frames, OpenCV threads "
            f"{result['opencv_threads']}, load {result['load_1min']:.2f}\n"
            f"  draw  median {result['draw_median_ms']:.2f} ms  p95 {result['draw_p95_ms']:.2f} ms\n"
            f"  jpeg  median {result['jpeg_median_ms']:.2f} ms  p95 {result['jpeg_p95_ms']:.2f} ms\n"
            f"  both  median {result['frame_median_ms']:.2f} ms  p95 {result['frame_p95_ms']:.2f} ms"
            f"  -> {result['fps_at_median']:.0f} fps at the median")


def loop_bench(seconds: float = 10.0, cameras: int = 4, modes: tuple[str, ...] = ("none", "thread", "process"),
          fps: float = 30.0) -> dict[str, Any]:
    """The fusion loop's time per pose with no worker, a render thread and a render process.

    A loop paced at `fps` runs `Pipeline.process` on `host.bench.pipeline`'s packet groups (the
    simulator's exercise seen by an arc of `cameras`) and submits each pose to the worker, as
    `host.loop.run` does. Per pose: `late_ms`, how late the loop woke for its tick (a render
    thread holding the GIL delays it), `step_ms`, process + submit, and `total_ms`, their sum
    (what the worker adds to every pose's latency). Median, p95, p99 and max per mode, with the
    worker's frames and render rate, and the 1-minute load average when each mode started.
    """
    from host.bench.pipeline import synthetic_groups
    from host.loop import PipelineConfig, Pipeline

    rig, groups = synthetic_groups(cameras, max(30, round(seconds * fps)), 0.5, 0)
    dims = BodyDims.from_height(1.75)
    clock = SystemClock()
    out: dict[str, Any] = {"seconds": seconds, "cameras": cameras, "fps": fps}
    for mode in modes:
        worker = None if mode == "none" else RenderWorker(dims, rig=rig, config=WorkerConfig(mode=mode)).start()
        try:
            if worker is not None:
                deadline = time.monotonic() + 60.0
                while worker.latest_jpeg() is None and time.monotonic() < deadline:
                    time.sleep(0.05)
            pipeline = Pipeline(rig, PipelineConfig())
            load = os.getloadavg()[0]
            late, steps = [], []
            period = round(1e9 / fps)
            tick = clock.now_ns() + period
            for group in groups:
                clock.sleep_until(tick)
                t0 = clock.now_ns()
                pose = pipeline.process(group, clock.now_ns)
                if worker is not None:
                    worker.submit(pose)
                t1 = clock.now_ns()
                if worker is not None:
                    worker.latest_jpeg()     # a viewer (untimed, as a console thread): drawn at the full rate
                late.append((t0 - tick) / 1e6)
                steps.append((t1 - t0) / 1e6)
                tick += period
            state = worker.state() if worker is not None else {}
        finally:
            if worker is not None:
                worker.stop()
        row: dict[str, Any] = {"load_1min": load}
        for name, values in (("late_ms", late), ("step_ms", steps), ("total_ms", np.add(late, steps))):
            v = np.asarray(values)
            row[name] = {"p50": float(np.median(v)), "p95": float(np.percentile(v, 95)),
                         "p99": float(np.percentile(v, 99)), "max": float(v.max())}
        row.update({k: state[k] for k in ("frames", "render_fps", "poses_dropped") if k in state})
        out[mode] = row
    return out


def format_loop(result: dict[str, Any]) -> str:
    lines = [f"fusion loop per pose at {result['fps']:g} Hz, {result['cameras']} cameras, {result['seconds']:g} s "
             "per mode (ms: p50 / p95 / p99 / max)"]
    for mode in ("none", "thread", "process"):
        if mode in result:
            r = result[mode]
            cells = "   ".join(f"{k[:-3]} " + "/".join(f"{r[k][q]:.2f}" for q in ("p50", "p95", "p99", "max"))
                               for k in ("late_ms", "step_ms", "total_ms"))
            extra = f"   render {r['render_fps']:.1f} fps, {r['frames']} frames" if "frames" in r else ""
            lines.append(f"  {mode:<8} load {r['load_1min']:.2f}   {cells}{extra}")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Benchmark the renderer (python -m host.bench.render).")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--save", metavar="PNG", help="also write one frame of the benchmark scene")
    args = parser.parse_args()
    for _ in range(args.repeats):
        print(format_draw(draw_bench(args.frames)))
    if args.save:
        cv2.imwrite(args.save, demo_frame())

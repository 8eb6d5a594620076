# SPDX-License-Identifier: MIT
"""`blobcap-host bench --process`: how fast `host.recording.process` turns recorded takes into poses.

It makes what a user would have: simulated 640×480 takes recorded together (one
``blobcap-edge record --camera 'sim://?rig=RIG&camera=K&motion=exercise&rate=max&t0_ns=0'`` per
camera: the shared start instant puts them on one timeline), each camera's background and colour
model (`host.demo.run.setup_steps`, the demo's own set-up through ``blobcap-edge``) and edge config;
then times `host.recording.process.process` on them. The target is real time: frames/s over all cameras at
least cameras × 30 fps. Alongside, what one frame costs the replay camera before 2DPM sees it
(decoding the frame, its label image), which is where a worker's time goes.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal.calibration import Rig
from hal.take import Take
from host.demo.edges import EdgeStep
from host.recording.process import CameraTake, ProcessConfig, format_report, process

__all__ = ["prepare_sim_takes", "bench", "format_bench"]

logger = logging.getLogger(__name__)

_PROFILE_FRAMES = 20


def prepare_sim_takes(work: Path, *, cameras: int = 4, frames: int = 300, motion: str = "exercise",
                      lossless: bool = True, model_frames: int = 20,
                      parallel: int | None = None) -> tuple[Rig, list[CameraTake]]:
    """Simulated takes recorded together, with their models and edge configs, in `work`.

    As an operator would, through ``blobcap-edge`` (`host.demo.run.setup_steps`): per camera a
    background (the empty room), a colour model (learned from a short idle take's labels) and a
    take of `frames` frames; an edge config per camera (`host.demo.run.edge_configs`: its view of the
    subject) naming its models. lossless: PNG takes (blobcap-edge record's default), else
    Motion-JPEG (``--lossy``). parallel: set-up commands at once (None: one per core). Returns
    the rig and the cameras to hand to `process`.
    """
    from hal.calibration import arc_rig
    from host.demo.run import DemoConfig, deployed_edge_configs, run_steps, setup_steps, sim_url

    work.mkdir(parents=True, exist_ok=True)
    demo = DemoConfig(cameras=cameras, motion=motion, background_frames=model_frames, training_frames=model_frames,
                      render=None)
    rig = arc_rig(cameras)
    rig_path = work / "rig.toml"
    rig.dump(rig_path)
    first, second = setup_steps(demo, rig_path, cameras, work)
    takes = [EdgeStep(("record", "--camera", sim_url(demo, rig_path, k, rate="max", t0_ns=0), "--frames", str(frames),
                       "--out", str(work / f"take_{k}"), "--force", *(() if lossless else ("--lossy",))),
                      work / f"record_take_{k}.log", f"camera {k}: blobcap-edge record (the take)")
             for k in range(cameras)]
    at_once = parallel or max(1, os.cpu_count() or 1)
    run_steps([*first, *takes], parallel=at_once)
    run_steps(second, parallel=at_once)
    return rig, [CameraTake(work / f"take_{k}", path) for k, path in enumerate(deployed_edge_configs(rig, work))]


def bench(*, frames: int = 300, cameras: int = 4, jobs: int | None = None, lossless: bool = True,
          workdir: Path | None = None, say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Make the takes (`prepare_sim_takes`, not timed) and time `process` on them.

    Returns `process`'s report plus ``setup_s`` (making the takes and models), ``take_format``
    and ``decode_ms``: median ms per frame, on one core, of what the replay camera does before
    2DPM sees a frame (``frame``: decoding the image; ``labels``: decoding its label image, which
    the replay reads with the truth). workdir: keep everything there (None: a temporary folder).
    """
    say = say or (lambda text: logger.info("%s", text))
    own = workdir is None
    work = Path(tempfile.mkdtemp(prefix="blobcap-bench-process-")) if own else Path(workdir)
    try:
        t0 = time.perf_counter()
        say(f"making {cameras} simulated {'PNG' if lossless else 'Motion-JPEG'} takes of {frames} frames and their "
            f"models with blobcap-edge (not timed) ...")
        rig, takes = prepare_sim_takes(work, cameras=cameras, frames=frames, lossless=lossless, parallel=jobs)
        setup_s = time.perf_counter() - t0
        say(f"processing them: {cameras * frames} frames ...")
        report = dict(process(takes, rig, ProcessConfig(jobs=jobs, workdir=work / "process")).report)
        report.update(setup_s=setup_s, take_format="png" if lossless else "mjpg",
                      decode_ms=_decode_profile(Take(takes[0].take)))
        return report
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


def _decode_profile(take: Take) -> dict[str, float]:
    """Median ms per frame to decode a take's image and its label image; for a PNG take also
    what its frames would cost stored without compression and filtering (PNG level 0), the
    change that would make the workers' reading cheap (see `format_bench`)."""
    frame_ms, labels_ms, raw_ms = [], [], []
    images = take.images()   # sequential: the only way into a Motion-JPEG take
    for i in range(min(_PROFILE_FRAMES, len(take))):
        t = time.perf_counter()
        image = next(images)
        frame_ms.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        take.labels(i)
        labels_ms.append((time.perf_counter() - t) * 1e3)
        if take.info.format == "png" and hasattr(cv2, "IMWRITE_PNG_FILTER"):
            ok, raw = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 0,
                                                   cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE])
            t = time.perf_counter()
            cv2.imdecode(raw, cv2.IMREAD_COLOR)
            raw_ms.append((time.perf_counter() - t) * 1e3)
    images.close()
    out = {"frame": float(np.median(frame_ms)), "labels": float(np.median(labels_ms))}
    if raw_ms:
        out["png_level0"] = float(np.median(raw_ms))
    return out


def format_bench(report: dict[str, Any]) -> str:
    """The table `blobcap-host bench --process` prints."""
    d = report["decode_ms"]
    kind = "PNG" if report["take_format"] == "png" else "Motion-JPEG"
    text = (f"per frame on one core, as replay:// reads it: {kind} decode {d['frame']:.2f} ms, its label image "
            f"{d['labels']:.2f} ms")
    if "png_level0" in d:
        text += f" (the same frame as an uncompressed PNG: {d['png_level0']:.2f} ms)"
    return (format_report(report) + "\n\n" + text +
            f"; making the takes and models took {report['setup_s']:.0f} s (not timed)")

# SPDX-License-Identifier: MIT
"""One timeline for replayed takes: edges started at different moments play recorded takes in step,
because the host places every take of one recorded clock on one timeline."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hal.calibration import arc_rig
from hal.clock import SystemClock
from hal.take import Take
from host.demo.run import DemoConfig, edge_configs, setup_steps
from host.demo.edges import EdgeProcesses, EdgeStep, run_steps
from host.loop import PipelineConfig, Pipeline, run
from host.receiver import Receiver, ReceiverConfig

CAMERAS = 4
FPS = 10.0          # a slow take: the test is about the timeline, not about keeping up on a busy machine
FRAMES = 25


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    """Four takes recorded together (one start instant, one clock) and each camera's models."""
    work = tmp_path_factory.mktemp("timeline")
    rig = arc_rig(CAMERAS)
    rig_path = work / "rig.toml"
    rig.dump(rig_path)
    first, second = setup_steps(DemoConfig(cameras=CAMERAS, fps=FPS), rig_path, CAMERAS, work)
    record = [EdgeStep(("record", "--camera", f"sim://?rig={rig_path}&camera={k}&motion=exercise&fps={FPS:g}"
                        f"&rate=max&t0_ns=0", "--frames", str(FRAMES), "--out", str(work / f"take_{k}")),
                       work / f"record_{k}.log", f"camera {k}: record") for k in range(CAMERAS)]
    run_steps(first + record)
    run_steps(second)
    return work, rig, edge_configs(rig, work)


def play(work: Path, rig, configs, stagger_s: float) -> list:
    """Start one replay edge per take, `stagger_s` apart, and run the host until every stream ends."""
    # A group waits up to 2 s for a late view: on a loaded machine a replay edge can be starved
    # for longer than half a period (it was, with ../shared/tools/busy and a second test run
    # sharing the two cores: a group without camera 1), and this test is about which instants
    # are grouped, not how soon.
    config = PipelineConfig(receiver=ReceiverConfig(fps=FPS, deadline_ms=2000.0), compare=False)
    poses: list = []
    with Receiver.open("udp://127.0.0.1:0", range(CAMERAS), config.receiver) as receiver, EdgeProcesses() as edges:
        port = receiver.address[1]
        done = threading.Event()

        def host() -> None:
            try:
                run(receiver, Pipeline(rig, config), clock=SystemClock(), until_end=True, sinks=[poses.append],
                    stop=stop)
            finally:
                done.set()

        stop = threading.Event()
        thread = threading.Thread(target=host, daemon=True)
        thread.start()
        for k in range(CAMERAS):
            if k and stagger_s:
                time.sleep(stagger_s)    # the experiment: edges started by hand, one after another
            edges.start(EdgeStep(("run", "--config", str(configs[k]), "--camera", f"replay://{work / f'take_{k}'}",
                                  "--camera-id", str(k), "--host", f"udp://127.0.0.1:{port}",
                                  "--background", str(work / f"background_{k}.npz"),
                                  "--colours", str(work / f"colours_{k}.toml"), "--stats-interval", "1"),
                                 work / f"play_{stagger_s}_{k}.log", f"camera {k}: replay"))
        while not done.wait(0.2):
            edges.check(ending=True)
        thread.join()
        stats = receiver.stats()
    assert all(c.ended for c in stats.cameras), stats.summary()
    return poses


def test_edges_started_a_second_apart_give_the_poses_of_edges_started_together(takes):
    work, rig, configs = takes
    together = play(work, rig, configs, 0.0)
    staggered = play(work, rig, configs, 1.0 / 3)    # 0, 0.33, 0.67, 1.0 s
    assert len(together) >= FRAMES - 1 and len(staggered) == len(together)
    for a, b in zip(together, staggered):
        assert a.cameras == b.cameras == tuple(range(CAMERAS))
        assert {c: p.seq for c, p in a.packets.items()} == {c: p.seq for c, p in b.packets.items()}
        assert np.array_equal(a.blobs_m, b.blobs_m, equal_nan=True)
    # And on the take's own timeline: every group is one recorded instant of all four takes.
    recorded = [Take(work / f"take_{k}").recorded_ns for k in range(CAMERAS)]
    for p in together:
        assert len({int(recorded[c][pk.seq]) for c, pk in p.packets.items()}) == 1

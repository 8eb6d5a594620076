# SPDX-License-Identifier: MIT
"""Faults cost views, not the run: an edge killed mid-demo is reported, restarted and used
again, and the demo writes its report."""

from __future__ import annotations

import os
import signal
import threading

import pytest

import host.demo.edges as edges_mod
from host.demo.run import DemoConfig, format_report, run_demo


@pytest.mark.slow
def test_an_edge_killed_mid_demo_costs_its_view_for_a_while_not_the_run(tmp_path, monkeypatch):
    """Also: camera 2's edge starts 4 s after the others (a slow PC, a loaded one), and the
    scene waits for it (``sim://?start=host``): every camera's first frame is the take's first."""
    started: list = []
    real_start = edges_mod.EdgeProcesses.start
    real_command = edges_mod.edge_command

    def start(self, step, isolated=None):
        slow = step.args[:1] == ("run",) and step.args[step.args.index("--camera-id") + 1] == "2"
        if slow:
            monkeypatch.setattr(edges_mod, "edge_command", lambda: ["sh", "-c", 'sleep 4; exec "$@"', "sh",
                                                                    *real_command()])
        proc = real_start(self, step, isolated)
        monkeypatch.setattr(edges_mod, "edge_command", real_command)
        started.append(proc)
        return proc

    monkeypatch.setattr(edges_mod.EdgeProcesses, "start", start)
    killed, stop = threading.Event(), threading.Event()
    poses_at_kill: list[int] = []
    seen: list = []

    def sink(pose):
        seen.append(pose)
        # Kill camera 1's edge once the run has made 30 poses with all three views: SIGKILL, as
        # a crash or the OOM killer would, not a polite stop.
        if not killed.is_set() and sum(len(p.cameras) == 3 for p in seen) >= 30:
            killed.set()
            poses_at_kill.append(len(seen))
            os.kill(started[1].pid, signal.SIGKILL)
        # End the run once camera 1 is back and has been in 15 poses: however long its restart
        # takes on a busy machine (the 60 s of the demo only bound it).
        elif killed.is_set() and sum(1 in p.cameras for p in seen[poses_at_kill[0]:]) >= 15:
            stop.set()

    result = run_demo(DemoConfig(cameras=3, seconds=60, render=None, workdir=tmp_path / "work"), sinks=[sink],
                      stop=stop)
    r = result.report
    assert seen[0].seq == 0 and seen[0].cameras == (0, 1, 2), (seen[0].seq, seen[0].cameras)
    assert killed.is_set() and stop.is_set(), "camera 1 never came back after its restart"
    (exit_,) = r["edge_exits"]
    assert exit_["camera"] == 1 and exit_["exit"] == -signal.SIGKILL and exit_["restarted_at_s"] is not None
    views = {int(k): v for k, v in r["views_per_pose"].items()}
    assert views.get(3, 0) >= 30 and sum(views.values()) == r["frames"]
    # While it was gone the others were fused on their own: poses without camera 1.
    gone = [p for p in seen[poses_at_kill[0]:] if 1 not in p.cameras]
    assert gone and r["error_mm"]["head"]["median"] < 30
    text = format_report(r)
    assert "edges lost mid-run: camera 1" in text and "back at" in text


def test_a_setup_folder_missing_a_cameras_file_is_one_line_naming_it(tmp_path):
    """`DemoConfig.setup` (an earlier run's set-up, reused): a folder without one camera's colour
    model stops the demo before any edge starts, naming the file and what to give instead."""
    from hal.errors import ConfigError

    setup = tmp_path / "setup"
    setup.mkdir()
    for name in ("background_0.npz", "colours_0.toml", "background_1.npz"):
        (setup / name).write_bytes(b"x")
    with pytest.raises(ConfigError) as caught:
        run_demo(DemoConfig(cameras=2, seconds=1.0, render=None, workdir=tmp_path / "work", setup=setup))
    message = str(caught.value)
    assert "\n" not in message and f"demo set-up {setup}: no colours_1.toml" in message and "workdir" in message
    assert not (tmp_path / "work" / "edge_0.log").exists()

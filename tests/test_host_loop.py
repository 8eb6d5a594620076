# SPDX-License-Identifier: MIT
"""The host loop: receive → group → fuse → IK → pose stream, over real links and the CLI."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import REPO, Child, free_udp_port, wait_until
from hal.calibration import arc_rig
from hal.clock import SystemClock
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import Blob, BlobPacket, Status, encode
from host.loop import PipelineConfig, Pipeline, run
from host.receiver import Receiver, ReceiverConfig, camera_ids_of



def synthetic_packets(rig, seq: int, t_ns: int, world: World) -> list[BlobPacket]:
    """Every camera's packet for scene time seq/30: the truth's blob centres projected."""
    blobs_m = world.truth_3d(seq / 30).blob_centres_m
    out = []
    for c, cam in enumerate(rig):
        px = cam.project(blobs_m)
        blobs = tuple(Blob(b, Status.TRACKED, float(px[b, 0]), float(px[b, 1]), 300, 300) for b in range(6))
        out.append(BlobPacket(camera_id=c, seq=seq, counter=seq, t_capture_ns=t_ns, t_processed_ns=t_ns + 1000,
                              t_sent_ns=t_ns + 2000, width=640, height=480, blobs=blobs))
    return out


@pytest.fixture(scope="module")
def scene():
    rig = arc_rig(4)
    return rig, World(SimConfig(motion="exercise"), rig=rig)


def test_pipeline_fuses_solves_and_stamps_every_stage(scene):
    rig, world = scene
    clock = SystemClock()
    with Receiver.open("mem://loop-a", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://loop-a") as tx:
        t0 = clock.now_ns() - 20 * 33_333_333          # captured in the last 0.7 s
        for k in range(20):
            for p in synthetic_packets(rig, k, t0 + k * 33_333_333, world):
                tx.send(encode(p))
        poses = []
        stats = run(receiver, Pipeline(rig, PipelineConfig()), clock=clock, poses=20, sinks=[poses.append])
    assert stats.poses == 20 and [p.seq for p in poses] == list(range(20))
    for p in poses:
        truth = world.truth_3d(p.seq / 30).blob_centres_m
        assert np.abs(p.blobs_m - truth).max() < 2e-4          # float32 pixels on the wire
        assert p.ik is not None and np.isfinite(p.ik.joints_m).all()
        assert set(p.alternatives) == {"paper"}
        t = [p.t_capture_ns, p.t_processed_ns, p.t_sent_ns, p.t_received_ns, p.t_fused_ns, p.t_solved_ns]
        assert t == sorted(t) and p.latency_ns == t[-1] - t[0]
        assert set(p.stages_ms()) == {"edge", "send", "network", "fuse", "ik"}


def test_a_failing_sink_is_counted_and_the_loop_goes_on(scene):
    rig, world = scene
    clock = SystemClock()
    good = []

    def broken(pose):
        raise RuntimeError("display unplugged")

    with Receiver.open("mem://loop-b", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://loop-b") as tx:
        t0 = clock.now_ns()
        for k in range(5):
            for p in synthetic_packets(rig, k, t0 + k * 33_333_333, world):
                tx.send(encode(p))
        stats = run(receiver, Pipeline(rig, PipelineConfig()), clock=clock, poses=5, sinks=[broken, good.append])
    assert stats.poses == 5 and stats.sink_errors == 5 and len(good) == 5


def test_camera_subsets_are_fused_beside_the_rig(scene):
    rig, world = scene
    clock = SystemClock()
    with Receiver.open("mem://loop-c", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://loop-c") as tx:
        t0 = clock.now_ns()
        for p in synthetic_packets(rig, 0, t0, world):
            tx.send(encode(p))
        poses = []
        run(receiver, Pipeline(rig, PipelineConfig(subsets=((1, 2),))), clock=clock, poses=1, sinks=[poses.append])
    sub = poses[0].alternatives["cams 1,2"]
    assert sub.used[:, [0, 3]].sum() == 0 and sub.used[:, [1, 2]].all()
    with pytest.raises(ValueError, match="at least 2"):
        Pipeline(rig, PipelineConfig(subsets=((1,),)))


def test_side_by_side_gives_the_alternatives_the_live_pipeline_would_have():
    """The demo fuses only the driving estimator live; fusing its groups again afterwards with
    the full config gives the very alternatives a compare=True pipeline gives live."""
    from host.bench.pipeline import synthetic_groups
    from host.demo.run import side_by_side

    rig, groups = synthetic_groups(4, 40, 0.5, 0)     # noisy views, some lost: rejection paths run too
    full = PipelineConfig(compare=True, subsets=((1, 2),))
    live = Pipeline(rig, dataclasses.replace(full, compare=False, subsets=()))
    poses = [live.process(g, time.monotonic_ns) for g in groups]
    assert all(not p.alternatives for p in poses)
    reference = Pipeline(rig, full)
    want = [reference.process(g, time.monotonic_ns) for g in groups]
    got = side_by_side(rig, full, groups, poses[5:])          # a subset, as the demo keeps
    assert [p.index for p in got] == [p.index for p in poses[5:]]
    for a, b in zip(got, want[5:]):
        assert set(a.alternatives) == {"paper", "cams 1,2"}
        for name in a.alternatives:
            assert np.array_equal(a.alternatives[name].points_m, b.alternatives[name].points_m, equal_nan=True)
        assert a.t_solved_ns == poses[a.index].t_solved_ns   # the live pose's timing is kept


def test_run_command_receives_real_udp_and_writes_a_report(tmp_path, scene):
    rig, world = scene
    rig_path = tmp_path / "rig.toml"
    rig.dump(rig_path)
    port = free_udp_port()
    report = tmp_path / "run.json"
    host = Child([sys.executable, "-m", "host.cli", "run", "--rig", str(rig_path), "--listen",
                  f"udp://127.0.0.1:{port}", "--frames", "30", "--report", str(report),
                  "--csv", str(tmp_path / "run.csv")])
    proc = host.proc
    clock = SystemClock()
    with host, open_sender(f"udp://127.0.0.1:{port}") as tx:
        host.wait_for("listening on")                          # the host has imported and bound
        for k in range(60):
            if proc.poll() is not None:
                break
            for p in synthetic_packets(rig, k, clock.now_ns(), world):
                tx.send(encode(p))
            tx.send(b"BLBC\x01 garbage that is not a packet")   # past the kernel filter: counted as malformed
            time.sleep(1 / 30)                                 # the behaviour: a camera's frame rate
        host.wait(60)                                          # ... and every line the host wrote
    err = host.err.text
    assert proc.returncode == 0, err
    data = json.loads(report.read_text())
    # --frames 30: the poses of the first 30 frame periods (a sender paced by a busy machine's
    # sleeps leaves some periods without a frame, never two poses in one).
    assert 0 < data["poses"] <= 30
    assert data["packets"]["malformed"] >= 1 and data["packets"]["received"] >= 4 * data["poses"]
    # What each file out took: every pose, none dropped (the report's sinks, after they closed).
    (csv_sink,) = data["sinks"]
    assert csv_sink["name"] == "CSV" and csv_sink["written"] == data["poses"] and csv_sink["dropped"] == 0
    assert len((tmp_path / "run.csv").read_text().splitlines()) == data["poses"] + 1
    # The latency is reported (how fast is host/bench's business: `blobcap-host bench demo` prints p50/p99).
    assert 0 < data["latency_ms"]["p50"] <= data["latency_ms"]["p99"]
    assert "listening on" in err and "Traceback" not in err


def test_bench_prints_one_json_object():
    proc = subprocess.run([sys.executable, "-m", "host.cli", "bench", "--json", "--frames", "20", "--cameras", "4"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    for method in ("paper", "lsq", "both"):
        assert data[method]["fusion_plus_ik_us"]["median"] > 0
    assert data["cameras"] == 4 and data["blobs"] == 6


def _edge_processes(marker: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd and "run" in cmd:
                pids.append(int(d.name))
    return pids


@pytest.mark.slow
def test_demo_end_to_end_report_and_ctrl_c_leaves_no_edge_behind(tmp_path):
    report = tmp_path / "demo.json"
    work = tmp_path / "work"
    proc = subprocess.run([sys.executable, "-m", "host.cli", "demo", "--cameras", "2", "--seconds", "3",
                           "--report", str(report), "--workdir", str(work)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(report.read_text())
    for key in ("cameras", "frames", "pose_fps", "latency_ms", "error_mm", "joint_error_mm", "packets"):
        assert key in data
    # Poses, not a pose rate (a 3 s demo gives ~90 frames on a quiet machine, fewer on a loaded one).
    assert data["cameras"] == 2 and data["frames"] > 0
    assert set(data["error_mm"]) >= {"head", "left_hand", "right_hand", "left_foot", "right_foot", "torso", "all"}
    assert data["error_mm"]["head"]["median"] < 30
    assert {"p50", "p95", "p99"} <= set(data["latency_ms"])
    assert {"received", "lost", "malformed", "late"} <= set(data["packets"])
    # the paper's estimator beside the driving one, fused after the live run from the same groups
    # (n counts fused values: a blob the paper's estimator has not fused yet is not scored; with two
    # cameras it needs the blob in both, which a busy machine's dropped edge frames make rarer:
    # 534-540 of 540 quiet, 325-384 with both cores loaded, before and after the clock-sync change)
    assert data["alternatives"]["paper"]["error_mm"]["all"]["n"] >= 3 * data["frames"]
    assert "3-D error mm" in proc.stdout
    assert not _edge_processes(str(work))

    # Ctrl-C while live: everything stops, exit 130, no edge outlives the demo.
    work2 = tmp_path / "work2"
    with Child([sys.executable, "-m", "host.cli", "demo", "--cameras", "2", "--seconds", "60",
                "--workdir", str(work2)]) as demo:
        demo.wait_for(r"live: 2 edge processes", timeout_s=240)    # set up, both edges sending
        assert len(_edge_processes(str(work2))) == 2
        demo.proc.send_signal(signal.SIGINT)
        code = demo.wait(60)
    err = demo.err.text
    assert code == 130, err[-2000:]
    assert "Traceback" not in err
    wait_until(lambda: not _edge_processes(str(work2)), "the demo's edge processes to be gone")


def test_the_loop_ends_when_every_stream_has_ended_and_frames_count_frame_periods(scene):
    from hal import wire

    rig, world = scene
    clock = SystemClock()
    with Receiver.open("mem://loop-end", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://loop-end") as tx:
        t0 = clock.now_ns()
        for k in range(10):
            for p in synthetic_packets(rig, k, t0 + k * 33_333_333, world):
                tx.send(encode(p))
        for c in range(len(rig)):
            tx.send(wire.encode_message(wire.EndOfStream(c, 1, 10, 9, 10, t0, wire.EndReason.SOURCE_ENDED)))
        poses: list = []
        stats = run(receiver, Pipeline(rig, PipelineConfig(compare=False)), clock=clock, until_end=True,
                    sinks=[poses.append])
    assert stats.poses == 10 and [p.seq for p in poses] == list(range(10))
    with Receiver.open("mem://loop-frames", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://loop-frames") as tx:
        t0 = clock.now_ns()
        for k in list(range(3)) + list(range(5, 12)):          # frames 3 and 4 were lost
            for p in synthetic_packets(rig, k, t0 + k * 33_333_333, world):
                tx.send(encode(p))
        poses = []
        run(receiver, Pipeline(rig, PipelineConfig(compare=False)), clock=clock, frames=8, sinks=[poses.append])
    assert [p.seq for p in poses] == [0, 1, 2, 5, 6, 7]          # the first 8 frame periods, not 8 poses


def test_run_goes_on_without_a_dead_edge_and_takes_it_back_when_it_restarts(tmp_path, scene):
    """`blobcap-host run --key`: camera 0's edge goes silent (killed) for 1.5 s, the host fuses
    the other views meanwhile, and its restarted process (a newer epoch) is used again."""
    from hal import auth
    from hal.link import SignedSender
    from tests.console_helpers import synthetic_packets

    rig, world = scene
    rig_path = tmp_path / "rig.toml"
    rig.dump(rig_path)
    key = auth.make(tmp_path / "rig.key")
    port = free_udp_port()
    report = tmp_path / "run.json"
    host = Child([sys.executable, "-m", "host.cli", "run", "--rig", str(rig_path), "--listen",
                  f"udp://127.0.0.1:{port}", "--key", str(tmp_path / "rig.key"), "--report", str(report),
                  "--no-console"])
    proc = host.proc
    host.wait_for("listening on")
    clock = SystemClock()
    epochs = {0: 0x100, 1: 0x100, 2: 0x100, 3: 0x100}
    with SignedSender(open_sender(f"udp://127.0.0.1:{port}"), key) as tx:
        for k in range(150):
            if proc.poll() is not None:
                break
            for p in synthetic_packets(rig, k, clock.now_ns(), world):
                c = p.camera_id
                if c == 0 and 30 <= k < 75:          # killed: nothing from camera 0 for 1.5 s
                    continue
                if c == 0 and k == 75:
                    epochs[0] = 0x200                 # its restart: a new edge start
                tx.send(encode(dataclasses.replace(p, counter=(epochs[c] << 32) | k)))
            time.sleep(1 / 30)                        # the behaviour: frames at a camera's rate, a 1.5 s silence
    proc.send_signal(signal.SIGINT)
    with host:
        host.wait(60)
    lines = host.err.lines
    data = json.loads(report.read_text())
    cam0 = data["cameras"]["0"]
    assert cam0["deaths"] == 1 and cam0["restarts"] == 1 and cam0["alive"], "".join(lines)
    views = {int(k): v for k, v in data["views_per_pose"].items()}
    n = len(rig)
    assert views.get(n, 0) >= 60 and views.get(n - 1, 0) >= 20          # all views, and the others alone
    assert data["packets"]["auth_failed"] == {} and "Traceback" not in "".join(lines)


def test_a_demo_that_solved_no_pose_says_why_instead_of_passing():
    """`blobcap-host demo` exits 1 with this line when nothing was solved (once seen with edges
    joining late on two overloaded cores: six seconds of poses, not one with a fused blob)."""
    from host.demo.run import nothing_solved

    nan = float("nan")
    assert "no group of packets reached the host" in nothing_solved({"frames": 0})
    line = nothing_solved({"frames": 180, "error_mm": {"all": {"median": nan, "p95": nan}}})
    assert line.startswith("no pose was solved in 180 groups") and "--seconds" in line
    assert nothing_solved({"frames": 180, "error_mm": {"all": {"median": 7.4}}}) is None


def _ghost_take(rig, frames=20):
    """A still performer; from frame 5 cameras 0 and 3 report the left hand where their rays
    meet in a ghost 0.8 m away (CMU 14_14's hand trackers on the face and on the arm) and
    camera 2 loses it; from frame 8 camera 2 sees it again. Groups, lockstep at 30 fps."""
    from pipeline_scenes import _group

    blobs = np.array([[0.0, 0.0, 1.62], [-0.35, 0.15, 1.1], [0.30, 0.25, 1.2], [-0.12, 0.0, 0.05],
                      [0.14, 0.05, 0.05], [0.0, 0.0, 1.25]])
    ghost = blobs[1] + [0.35, -0.55, 0.45]
    groups = []
    for k in range(frames):
        packets = {}
        for c, cam in enumerate(rig):
            px = cam.project(blobs)
            if k >= 5 and c in (0, 3):
                px[1] = cam.project(ghost[None])[0]
            lost = 5 <= k < 8 and c == 2
            found = tuple(Blob(b, Status.LOST if lost and b == 1 else Status.TRACKED, float(px[b, 0]), float(px[b, 1]),
                               300, 0 if lost and b == 1 else 300) for b in range(6))
            t = k * 33_333_333
            packets[c] = BlobPacket(camera_id=c, seq=k, counter=k, t_capture_ns=t, t_processed_ns=t, t_sent_ns=t,
                                    width=640, height=480, blobs=found)
        groups.append(_group(k, k * 33_333_333, packets, len(rig)))
    return blobs, ghost, groups


def test_once_two_views_see_a_hand_again_fusion_leaves_the_ghost_the_tracking_refused():
    rig = arc_rig(4)
    blobs, ghost, groups = _ghost_take(rig)
    pipe = Pipeline(rig, PipelineConfig(compare=False))
    poses = [pipe.process(g, time.monotonic_ns) for g in groups]
    for p in poses[5:8]:         # the ghost pair outvotes the one good view: fused there, refused
        assert np.linalg.norm(p.fused.points_m[1] - ghost) < 1e-3
        assert p.track.names[1] == "one_view" and np.linalg.norm(p.blobs_m[1] - blobs[1]) < 1e-3
    for p in poses[8:]:          # a tie of two pairs: the one where the body's hand was wins
        assert np.linalg.norm(p.fused.points_m[1] - blobs[1]) < 1e-3
        assert p.track.names[1] == "fused" and np.linalg.norm(p.blobs_m[1] - blobs[1]) < 1e-3

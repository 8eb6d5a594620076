# SPDX-License-Identifier: MIT
"""host.recording.process: every frame of recorded takes through blobcap-edge workers and the host, offline.

One session of simulated takes (4 cameras × 60 frames of `exercise`, recorded together on one
timeline) and their models, made in this process as `blobcap-edge` makes them; each test runs
`process` on them, which starts real `blobcap-edge run` workers. No wall-clock asserts: the
figures that depend on the machine are the benchmark's (`host.recording.process.bench`).
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from edge.background import build_background, save_background
from edge.colour import learn, save_colours, take_samples
from hal import take as takes
from hal import tomlw
from hal.calibration import Rig, arc_rig, view_deg
from hal.camera import open_camera
from hal.errors import ConfigError, DeviceError
from host.recording.export import ExportPaths, exporting
from host.recording.process import CameraTake, ProcessConfig, format_report, process, rig_from_takes
from host.recording.record import Recording, replay

CAMERAS = 4
FRAMES = 60


def sim(rig_path: Path, camera: int, **options: object) -> str:
    query = "&".join(f"{k}={v}" for k, v in {"rig": rig_path, "camera": camera, "rate": "max", **options}.items())
    return f"sim://?{query}"


@pytest.fixture(scope="session")
def studio(tmp_path_factory) -> tuple[Rig, list[CameraTake]]:
    """The rig and, per camera, a take and an edge config naming its background and colours."""
    work = tmp_path_factory.mktemp("process")
    rig = arc_rig(CAMERAS)
    rig_path = work / "rig.toml"
    rig.dump(rig_path)

    def one(k: int) -> CameraTake:
        empty = sim(rig_path, k, performer="off")
        with open_camera(empty) as cam:
            save_background(build_background((cam.read().image for _ in range(4)), camera=empty),
                            work / f"background_{k}.npz")
        with open_camera(sim(rig_path, k, motion="idle", seed=1000)) as cam:
            takes.record(cam, work / f"training_{k}", 6)
        save_colours(learn(take_samples(work / f"training_{k}")), work / f"colours_{k}.toml")
        with open_camera(sim(rig_path, k, motion="exercise", t0_ns=0)) as cam:
            takes.record(cam, work / f"take_{k}", FRAMES)
        config = work / f"edge_{k}.toml"
        config.write_text(tomlw.dumps({"camera_id": k, "background": f"background_{k}.npz",
                                       "colours": f"colours_{k}.toml",
                                       "tracker": {"view_deg": round(view_deg(rig[k]), 3)}}))
        return CameraTake(work / f"take_{k}", config)

    # A thread per core: rendering and PNG encoding run mostly outside the GIL (10.7 s instead of 17 s).
    with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        cameras = list(pool.map(one, range(CAMERAS)))
    return rig, cameras


@pytest.fixture(scope="session")
def recorded(studio, tmp_path_factory) -> tuple[dict, Path, Path]:
    """One run with two workers at a time, exporting CSV and recording: (report, csv, recording)."""
    rig, cameras = studio
    out = tmp_path_factory.mktemp("recorded")
    seen: list[tuple[int, int]] = []
    result = process(cameras, rig, ProcessConfig(jobs=2, record=out / "rec", export=ExportPaths(csv=out / "poses.csv")),
                     progress=lambda done, total: seen.append((done, total)))
    result.report["progress"] = seen
    return result.report, out / "poses.csv", out / "rec"


def test_every_frame_of_every_take_becomes_part_of_a_pose(recorded):
    report, csv, _ = recorded
    assert report["all_frames"] and not report["stopped"]
    assert report["frames"] == report["take_frames"] == CAMERAS * FRAMES
    for cam in report["per_camera"]:
        assert cam["frames"] == cam["take_frames"] == FRAMES, cam
        assert cam["end_of_stream"] == "source_ended", cam
    # Synchronous cameras: one pose per instant, every one with all four views.
    assert report["poses"] == FRAMES
    assert report["groups"]["all_cameras"] == report["groups"]["complete"] == FRAMES
    assert len(csv.read_text().splitlines()) == 1 + FRAMES
    done, total = report["progress"][-1]
    assert (done, total) == (CAMERAS * FRAMES, CAMERAS * FRAMES)
    assert all(a[0] <= b[0] for a, b in zip(report["progress"], report["progress"][1:]))
    text = format_report(report)
    assert "every frame processed" in text and "frames/s" in text and "host fusion" in text


def test_accuracy_against_the_takes_truth_is_the_live_demos(recorded):
    """The demo's medians: head ~3.4 mm, hands ~5, feet ~8, torso ~12 (README)."""
    errors = recorded[0]["error_mm"]
    limits_mm = {"head": 8, "left_hand": 10, "right_hand": 10, "left_foot": 15, "right_foot": 15, "torso": 20}
    for blob, limit in limits_mm.items():
        assert errors[blob]["n"] == FRAMES
        assert errors[blob]["median"] <= limit, (blob, errors[blob])
        assert errors[blob]["p95"] <= 3 * limit, (blob, errors[blob])


def test_one_worker_at_a_time_gives_byte_identical_poses(studio, recorded, tmp_path):
    rig, cameras = studio
    csv = tmp_path / "poses.csv"
    result = process(cameras, rig, ProcessConfig(jobs=1, export=ExportPaths(csv=csv)))
    assert result.report["all_frames"] and result.report["stages"]["edge"]["workers_at_once"] == 1
    assert csv.read_bytes() == recorded[1].read_bytes()


def test_the_recording_replays_to_the_same_poses(studio, recorded, tmp_path):
    rig, _ = studio
    _, csv, rec_dir = recorded
    rec = Recording.load(rec_dir)
    again = tmp_path / "replayed.csv"
    with exporting(ExportPaths(csv=again), rec.config, rec.rig, block=True) as sinks:
        result = replay(rec, rate="max", sinks=sinks)
    assert result.loop.poses == FRAMES
    assert again.read_bytes() == csv.read_bytes()


def shifted_take(source: Path, out: Path, shift_ns: int, timeline: str) -> Path:
    """A copy of take `source` recorded on another clock: its instants moved by `shift_ns`."""
    out.mkdir()
    for name in ("frames", "labels", "truth.npz", "rig.toml"):
        (out / name).symlink_to(source / name)
    manifest = (source / takes.MANIFEST).read_text()
    old = takes.Take(source).timeline
    (out / takes.MANIFEST).write_text(manifest.replace(old, timeline))
    rows = (source / "timestamps.csv").read_text().splitlines()
    shifted = [rows[0]] + [f"{seq},{int(t) + shift_ns}" for seq, t in (row.split(",") for row in rows[1:])]
    (out / "timestamps.csv").write_text("\n".join(shifted) + "\n")
    return out


def test_takes_of_different_clocks_are_aligned_by_their_first_frames(studio, recorded, tmp_path, caplog):
    rig, cameras = studio
    moved = [CameraTake(shifted_take(c.take, tmp_path / f"take_{k}", 7_123_456_789, "monotonic:0123456789abcdef"),
                        c.edge_config) if k >= 2 else c for k, c in enumerate(cameras)]
    csv = tmp_path / "poses.csv"
    with caplog.at_level(logging.WARNING, logger="host.recording.process"):
        result = process(moved, rig, ProcessConfig(jobs=2, export=ExportPaths(csv=csv)))
    assert "different clocks" in caplog.text and "aligned by their first frames" in caplog.text
    assert [c["offset_ns"] for c in result.report["per_camera"]] == [0, 0, -7_123_456_789, -7_123_456_789]
    assert csv.read_bytes() == recorded[1].read_bytes()


def test_a_stop_event_ends_it_and_leaves_no_worker_running(studio):
    rig, cameras = studio
    stop = threading.Event()

    def progress(done: int, total: int) -> None:
        if done > 0:   # the workers are running and have sent packets: stop now
            stop.set()

    result = process(cameras, rig, ProcessConfig(jobs=2), stop=stop, progress=progress)
    assert result.report["stopped"] and result.report["poses"] == 0
    assert result.report["frames"] < CAMERAS * FRAMES
    assert "stopped" in format_report(result.report)
    assert children(os.getpid()) == []


def children(pid: int) -> list[int]:
    """Processes whose parent is `pid` (zombies too: an unreaped child counts)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def test_a_failing_worker_is_one_line_naming_its_camera_its_take_and_its_log(studio, tmp_path):
    rig, cameras = studio
    broken = tmp_path / "edge_1.toml"
    (tmp_path / "background_1.npz").write_bytes(b"not a background model")
    (tmp_path / "colours_1.toml").write_text(cameras[1].edge_config.with_name("colours_1.toml").read_text())
    broken.write_text(tomlw.dumps({"camera_id": 1, "background": "background_1.npz", "colours": "colours_1.toml"}))
    bad = [cameras[0], CameraTake(cameras[1].take, broken)]
    with pytest.raises(DeviceError) as caught:
        process(bad, rig, ProcessConfig(jobs=2))
    text = str(caught.value)
    assert "\n" not in text
    assert "camera 1" in text and str(cameras[1].take) in text and "background" in text, text
    assert children(os.getpid()) == []


def test_a_missing_edge_config_is_one_line_naming_it(studio, tmp_path):
    rig, cameras = studio
    missing = tmp_path / "nowhere.toml"
    with pytest.raises(ConfigError, match=f"edge config {missing}: not found") as caught:
        process([CameraTake(cameras[0].take, missing)], rig)
    assert "\n" not in str(caught.value)


def test_a_folder_that_is_not_a_take_is_one_line_naming_it(studio, tmp_path):
    rig, cameras = studio
    with pytest.raises(ConfigError, match=f"take {tmp_path}: no take.toml") as caught:
        process([CameraTake(tmp_path, cameras[0].edge_config)], rig)
    assert "\n" not in str(caught.value)


def test_camera_ids_must_be_distinct_rig_indices(studio, tmp_path):
    rig, cameras = studio
    with pytest.raises(ConfigError, match="both camera 0"):
        process([cameras[0], CameraTake(cameras[1].take, cameras[0].edge_config)], rig)
    far = tmp_path / "edge_9.toml"
    far.write_text(cameras[0].edge_config.read_text().replace("camera_id = 0", "camera_id = 9"))
    for name in ("background_0.npz", "colours_0.toml"):
        (tmp_path / name).symlink_to(cameras[0].edge_config.with_name(name))
    with pytest.raises(ConfigError, match="camera id 9 .* not a camera of the rig"):
        process([CameraTake(cameras[0].take, far)], rig)


def test_the_rig_of_sim_takes(studio, tmp_path):
    rig, cameras = studio
    assert rig_from_takes([c.take for c in cameras]).names == rig.names
    with pytest.raises(ConfigError, match="--rig"):
        rig_from_takes([shifted_take_without_rig(cameras[0].take, tmp_path / "t")])


def shifted_take_without_rig(source: Path, out: Path) -> Path:
    out.mkdir()
    for name in ("frames", takes.MANIFEST, "timestamps.csv"):
        (out / name).symlink_to(source / name)
    return out


def test_bad_settings_are_refused_before_any_work():
    with pytest.raises(ValueError, match="jobs"):
        ProcessConfig(jobs=0)
    with pytest.raises(ValueError, match="fps"):
        ProcessConfig(fps=-1.0)
    assert np.isfinite(ProcessConfig().workers)


def test_the_benchmark_table_says_where_the_time_goes(recorded):
    from host.bench.process import format_bench

    report = dict(recorded[0], setup_s=12.0, take_format="png",
                  decode_ms={"frame": 11.5, "labels": 0.8, "png_level0": 1.5})
    text = format_bench(report)
    assert "real time" in text and "edge workers" in text and "start-up" in text
    assert "PNG decode 11.50 ms" in text and "uncompressed PNG: 1.50 ms" in text


def test_the_process_command_writes_what_the_library_call_does(studio, recorded, tmp_path):
    """`blobcap-host process TAKE... --edge-config FILE...` is a thin adapter: the same CSV."""
    from typer.testing import CliRunner

    from host.cli import app

    rig, cameras = studio
    rig_path = tmp_path / "rig.toml"
    rig.dump(rig_path)
    out = tmp_path / "cli.csv"
    args = ["process", *[str(c.take) for c in cameras], "--rig", str(rig_path), "--csv", str(out), "-j", "2"]
    for c in cameras:
        args += ["--edge-config", str(c.edge_config)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    _, csv_path, _ = recorded
    assert out.read_bytes() == csv_path.read_bytes()
    # Without --edge-config, each take's edge.toml; none there is one line naming them.
    bad = CliRunner().invoke(app, ["process", str(cameras[0].take), "--rig", str(rig_path)])
    assert bad.exit_code != 0 and "no edge config for" in str(bad.exception or bad.output)

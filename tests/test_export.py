# SPDX-License-Identifier: MIT
"""Exports of the pose stream: BVH read back by an independent reader, CSV, MP4, the sinks."""

from __future__ import annotations

import csv
import math
import sys
import threading
from types import MappingProxyType

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.calibration import arc_rig
from hal.errors import NotSupported
from hal.sim.world import SimConfig, World
from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES, BodyDims, rot_x, rot_y, rot_z, torso_rotation
from host.recording.export import (BVH_POINTS, CSV_COLUMNS, Z_UP_TO_BVH, BackgroundSink, BvhWriter, CsvWriter, ExportPaths,
                         VideoWriter, euler_zxy_deg, exporting, video_renderer)
from host.loop import PipelineConfig, Pipeline
from host.receiver import Group
from host.sinks import BLOCK
from test_host_loop import synthetic_packets

PERIOD_NS = 33_333_333
FPS = 30.0


def _groups(rig, world, frames: int, step: int = 1, skip=(), start: int = 0):
    """Groups for capture instants start..start+frames-1 (those in `skip` lost), showing the
    scene at every `step`-th simulator frame (fast motion in few poses)."""
    out = []
    for i in range(frames):
        if i in skip:
            continue
        t = (start + i) * PERIOD_NS
        packets = {p.camera_id: p for p in synthetic_packets(rig, i * step, t, world)}
        times = MappingProxyType({c: t for c in packets})
        out.append(Group(index=len(out), t_ref_ns=t, packets=MappingProxyType(packets), t_received_ns=times,
                         t_capture_ns=times, expected=tuple(packets), complete=True, reason="complete",
                         t_first_received_ns=t, t_emitted_ns=t))
    return out


def _poses(motion: str, frames: int, height_m: float = 1.75, pipeline: Pipeline | None = None, **kw):
    rig = arc_rig(4)
    world = World(SimConfig(motion=motion), rig=rig)
    pipeline = pipeline or Pipeline(rig, PipelineConfig(height_m=height_m))
    clock = iter(range(10**18, 2 * 10**18, 1000))
    return rig, [pipeline.process(g, lambda: next(clock)) for g in _groups(rig, world, frames, **kw)]


@pytest.fixture(scope="module")
def poses():
    """Poses of two motions (arms over the head, kicks: far from the rest pose), 1.68 m subject."""
    rig = arc_rig(4)
    pipeline = Pipeline(rig, PipelineConfig(height_m=1.68))
    _, a = _poses("exercise", 45, pipeline=pipeline, step=4)
    _, b = _poses("kick", 45, pipeline=pipeline, step=4, start=45)
    return a + b


# -- BVH ------------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-math.pi / 2, math.pi / 2), st.floats(-math.pi, math.pi),
       st.sampled_from([None, math.pi / 2, -math.pi / 2]))
def test_euler_zxy_rebuilds_any_rotation(z, x, y, lock):
    x = x if lock is None else lock                   # include the gimbal lock exactly
    r = rot_z(z) @ rot_x(x) @ rot_y(y)
    zd, xd, yd = euler_zxy_deg(r)
    back = rot_z(math.radians(zd)) @ rot_x(math.radians(xd)) @ rot_y(math.radians(yd))
    assert np.abs(back - r).max() < 1e-9


def _write_bvh(path, poses, dims, fps=FPS):
    with open(path, "w+b") as f:
        w = BvhWriter(f, dims, fps)
        for p in poses:
            w.write(p)
        w.close()
    return w


def test_bvh_read_by_pybvh_matches_the_pose_stream_to_1mm(tmp_path, poses):
    """An independent BVH reader (pybvh, its own parser and forward kinematics) gives every joint
    where the pose stream has it, after the documented axis change (file Y-up -> world Z-up)."""
    pybvh = pytest.importorskip("pybvh")
    dims = BodyDims.from_height(1.68)
    path = tmp_path / "take.bvh"
    _write_bvh(path, poses, dims)
    bvh = pybvh.read_bvh_file(str(path))
    assert bvh.frame_count == len(poses)
    assert bvh.frame_time == pytest.approx(1 / FPS)
    assert bvh.joint_names == [p for p in BVH_POINTS if p not in ("head", "left_hand", "right_hand", "left_foot",
                                                                  "right_foot")]
    assert set(bvh.euler_orders) == {"ZXY"}
    positions = bvh.node_positions()                          # F×19×3, the file's axes
    assert positions.shape == (len(poses), len(BVH_POINTS), 3)
    world = positions @ Z_UP_TO_BVH                           # rows: p_world = Cᵀ·p_file
    rows = [JOINT_NAMES.index(p) for p in BVH_POINTS]
    expected = np.array([p.ik.joints_m[rows] for p in poses])
    # The root is the skeleton's torso: where the subject's measured torso blob (host.subject)
    # sits on the trunk moves the blob, not the joints, so the root is the blob moved along the
    # trunk by that shift (0 until it is measured) and every other joint is the pose stream's.
    torso = BVH_POINTS.index("torso")
    shift = np.array([(p.ik.dims.neck_m + p.ik.dims.head_m) - (dims.neck_m + dims.head_m) for p in poses])
    axis = np.array([torso_rotation(p.ik.pose.torso_rad)[:, 2] for p in poses])
    expected[:, torso] += shift[:, None] * axis
    assert np.abs(shift).max() > 0.005                        # the take's blob was measured, and moved
    err_m = np.linalg.norm(world - expected, axis=2)
    assert err_m.max() < 1e-3, f"worst {err_m.max() * 1000:.3f} mm at {BVH_POINTS[err_m.max(axis=0).argmax()]}"
    # The rest offsets are the subject's segment lengths.
    offsets = {n.name: np.asarray(n.offset) for n in bvh.nodes}
    assert offsets["left_elbow"] == pytest.approx([0.0, -dims.upper_arm_m, 0.0], abs=1e-6)
    assert offsets["left_knee"] == pytest.approx([0.0, -dims.thigh_m, 0.0], abs=1e-6)
    # Really off the rest pose: arms raised, knees bent somewhere in the take.
    assert np.ptp(bvh.joint_angles, axis=0).max() > math.radians(60)


def test_bvh_text_is_standard(tmp_path, poses):
    dims = BodyDims.from_height(1.68)
    path = tmp_path / "take.bvh"
    _write_bvh(path, poses[:5], dims)
    text = path.read_text()
    lines = text.splitlines()
    assert lines[0] == "HIERARCHY" and lines[1] == "ROOT torso"
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" in text
    assert text.count("End Site") == 5 and text.count("JOINT ") == 13
    motion = lines.index("MOTION")
    assert lines[motion + 1].split() == ["Frames:", "5"] and lines[motion + 2].startswith("Frame Time: 0.0333333")
    data = lines[motion + 3:]
    assert len(data) == 5 and all(len(line.split()) == 6 + 3 * 13 for line in data)
    # The root's position is the torso blob in the file's axes (x, z, -y).
    x, y, z = (float(v) for v in data[0].split()[:3])
    t = poses[0].ik.pose.translation_m
    assert (x, y, z) == pytest.approx((t[0], t[2], -t[1]), abs=1e-6)


def test_bvh_keeps_the_capture_clock_over_lost_frames(tmp_path):
    """Frames follow capture time: a lost instant repeats the previous line; a pose without a
    body holds the last one; the file starts at the first body."""
    _, poses = _poses("walk", 12, skip={4, 5, 9})
    dims = BodyDims.from_height(1.75)
    no_body = [type("P", (), {"ik": None, "t_capture_ns": -PERIOD_NS})()]   # before any body: skipped
    w = _write_bvh(tmp_path / "gaps.bvh", no_body + poses, dims)
    assert w.frames == 12 and w.filled == 3
    lines = (tmp_path / "gaps.bvh").read_text().splitlines()
    data = lines[lines.index("MOTION") + 3:]
    assert len(data) == 12
    assert data[4] == data[5] == data[3] and data[9] == data[8] and data[3] != data[6]
    pybvh = pytest.importorskip("pybvh")
    assert pybvh.read_bvh_file(str(tmp_path / "gaps.bvh")).frame_count == 12


def test_a_bvh_cut_short_still_reads(tmp_path, poses):
    """The Frames: count is rewritten at each flush, so a crash leaves a readable file."""
    pybvh = pytest.importorskip("pybvh")
    path = tmp_path / "live.bvh"
    f = open(path, "w+b")
    w = BvhWriter(f, BodyDims.from_height(1.68), FPS)
    for p in poses[:7]:
        w.write(p)
    w.flush()                      # what the background sink does every second; then "crash"
    assert pybvh.read_bvh_file(str(path)).frame_count == 7
    f.close()


_BLENDER_SCRIPT = r"""
import builtins, json, sys
import io_anim_bvh.import_bvh as importer
_open = builtins.open
importer.open = lambda f, mode="r", *a, **k: _open(f, mode.replace("U", ""), *a, **k)  # Debian 3.4: 'rU'
import bpy
bvh, out = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=bvh)                  # Blender's defaults: forward -Z, up Y, scale 1
arm = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"][0]
frames = []
for k in range(int(arm.animation_data.action.frame_range[1])):
    bpy.context.scene.frame_set(1 + k)
    frames.append({b.name: [list(arm.matrix_world @ b.head), list(arm.matrix_world @ b.tail)]
                   for b in arm.pose.bones})
_open(out, "w").write(json.dumps(frames))
"""


def test_bvh_loads_in_blender(tmp_path, poses):
    """Where Blender is installed (Debian's `blender`): its BVH importer, with its default axes,
    puts every bone head and end where the pose stream has the joints, in the world frame."""
    import json
    import shutil
    import subprocess

    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("Blender is not installed (apt-get install blender to run this check)")
    path, script, out = tmp_path / "take.bvh", tmp_path / "check.py", tmp_path / "bones.json"
    _write_bvh(path, poses[:20], BodyDims.from_height(1.68))
    script.write_text(_BLENDER_SCRIPT)
    proc = subprocess.run([blender, "-b", "--factory-startup", "--python", str(script), "--", str(path), str(out)],
                          capture_output=True, text=True, timeout=300)
    assert out.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    frames = json.loads(out.read_text())
    assert len(frames) >= 20
    ends = {"neck": "head", "left_wrist": "left_hand", "right_wrist": "right_hand", "left_ankle": "left_foot",
            "right_ankle": "right_foot"}
    for pose, bones in zip(poses[:20], frames):
        j = pose.ik.joints_m
        for name, (head, tail) in bones.items():
            assert np.linalg.norm(np.array(head) - j[JOINT_NAMES.index(name)]) < 1e-3
            if name in ends:
                assert np.linalg.norm(np.array(tail) - j[JOINT_NAMES.index(ends[name])]) < 1e-3


# -- CSV ------------------------------------------------------------------------------------------


def test_csv_holds_every_pose_exactly(tmp_path, poses):
    path = tmp_path / "take.csv"
    with open(path, "w", newline="") as f:
        w = CsvWriter(f)
        for p in poses:
            w.write(p)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == CSV_COLUMNS and len(CSV_COLUMNS) == 6 + 4 * 6 + 3 * 19
    assert len(rows) == len(poses) + 1
    col = {name: i for i, name in enumerate(CSV_COLUMNS)}
    for p, row in zip(poses, rows[1:]):
        assert int(row[col["index"]]) == p.index and int(row[col["seq"]]) == p.seq
        assert int(row[col["t_capture_ns"]]) == p.t_capture_ns and int(row[col["t_solved_ns"]]) == p.t_solved_ns
        assert row[col["complete"]] == "1" and int(row[col["n_cameras"]]) == 4
        for b, name in enumerate(BLOB_NAMES):
            got = [float(row[col[f"blob_{name}_{a}_m"]]) for a in "xyz"]
            assert got == p.blobs_m[b].tolist()                         # bit-identical through repr
            assert row[col[f"blob_{name}_fused"]] == str(int(p.fused.valid[b]))
        joints = [float(row[col[f"joint_{j}_{a}_m"]]) for j in JOINT_NAMES for a in "xyz"]
        assert joints == p.ik.joints_m.reshape(-1).tolist()


def test_csv_leaves_unknown_values_empty(tmp_path, poses):
    import dataclasses

    p = poses[0]
    pts = p.blobs_m.copy()
    pts[2] = np.nan
    odd = dataclasses.replace(p, ik=None, track=dataclasses.replace(p.track, points_m=pts))
    path = tmp_path / "odd.csv"
    with open(path, "w", newline="") as f:
        CsvWriter(f).write(odd)
    with open(path, newline="") as f:
        row = list(csv.DictReader(f))[0]
    assert row["blob_right_hand_x_m"] == "" and row["joint_left_knee_z_m"] == ""
    assert float(row["blob_head_z_m"]) == p.blobs_m[0, 2]


# -- the sinks ------------------------------------------------------------------------------------


class _SlowWriter:
    def __init__(self):
        self.written = []
        self.closed = False
        self.release = threading.Event()
        self.writing = threading.Event()

    def write(self, pose):
        self.writing.set()
        assert self.release.wait(60), "the test never released the stalled writer"
        self.written.append(pose)

    def flush(self):
        pass

    def close(self):
        self.closed = True


def test_a_live_sink_never_blocks_the_loop_and_counts_what_it_drops():
    writer = _SlowWriter()
    sink = BackgroundSink(writer, "slow", depth=4)
    sink(0)
    assert writer.writing.wait(60), "the sink never handed a pose to its writer"
    for k in range(1, 50):
        sink(k)
    # Every call returned while the disk was still stalled (nothing written yet): the loop never
    # waited for it (a causal check, not a stopwatch). What did not fit the queue was dropped.
    assert writer.written == [] and not writer.release.is_set()
    assert sink.dropped == 50 - 1 - 4                     # one in the writer, a queue of 4 waiting
    writer.release.set()
    sink.close()
    assert writer.closed and len(writer.written) == 50 - sink.dropped
    assert writer.written == sorted(writer.written)


def test_an_offline_sink_waits_and_loses_nothing():
    writer = _SlowWriter()
    writer.release.set()
    sink = BackgroundSink(writer, "offline", policy=BLOCK, depth=2)
    for k in range(200):
        sink(k)
    sink.close()
    assert sink.dropped == 0 and writer.written == list(range(200))


def test_exporting_writes_complete_files(tmp_path, poses):
    pybvh = pytest.importorskip("pybvh")
    paths = ExportPaths(bvh=tmp_path / "a" / "x.bvh", csv=tmp_path / "a" / "x.csv")
    with exporting(paths, PipelineConfig(height_m=1.68)) as sinks:
        assert len(sinks) == 2
        for p in poses:
            for s in sinks:
                s(p)
    assert pybvh.read_bvh_file(str(paths.bvh)).frame_count == len(poses)
    assert len(paths.csv.read_text().splitlines()) == len(poses) + 1
    assert not ExportPaths()


def test_an_unwritable_export_is_a_config_error(tmp_path):
    from hal.errors import ConfigError

    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="CSV file"):
        with exporting(ExportPaths(bvh=tmp_path / "ok.bvh", csv=tmp_path / "file" / "x.csv"), PipelineConfig()):
            pass


# -- MP4 ------------------------------------------------------------------------------------------


def test_video_export_reads_back(tmp_path):
    import cv2

    rig, poses = _poses("kick", 8)
    path = tmp_path / "view.mp4"
    try:
        draw = video_renderer(rig, PipelineConfig())
    except NotSupported as exc:
        pytest.skip(str(exc))
    writer = VideoWriter(path, FPS, draw)
    for p in poses:
        writer.write(p)
    writer.close()
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(FPS, rel=0.01)
    frames = 0
    while True:
        ok, image = cap.read()
        if not ok:
            break
        frames += 1
        size = image.shape
    cap.release()
    assert frames == len(poses) == 8
    assert size[:2] == (720, 1280)


def test_video_writer_with_any_draw_function(tmp_path):
    import cv2

    _, poses = _poses("idle", 5)
    images = [np.full((120, 160, 3), 40 * k, np.uint8) for k in range(5)]
    writer = VideoWriter(tmp_path / "plain.mp4", FPS, lambda pose: images[pose.index])
    for p in poses:
        writer.write(p)
    writer.close()
    cap = cv2.VideoCapture(str(tmp_path / "plain.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (160, 120)
    cap.release()


def test_video_without_a_renderer_is_not_supported(monkeypatch):
    monkeypatch.setitem(sys.modules, "host.space.render", None)      # as if host/space/render.py did not exist
    import host.space

    monkeypatch.delattr(host.space, "render", raising=False)
    with pytest.raises(NotSupported, match="not available yet"):
        video_renderer(arc_rig(2), PipelineConfig())

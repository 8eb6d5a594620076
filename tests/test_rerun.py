# SPDX-License-Identifier: MIT
"""host.stream.rerunlog: the rig, the 2-D and 3-D blobs and the skeleton in a Rerun recording,
read back by rerun-sdk's own RRD reader (entities, timelines, values); --rerun and export --rrd."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from hal.errors import ConfigError
from hal.wire import BLOB_NAMES, Status
from host.loop import PipelineConfig
from host.recording.export import ExportPaths, exporting
from host.stream.rerunlog import SKELETON, RerunWriter, is_file_target, load_rerun
from test_export import _poses

rr = pytest.importorskip("rerun", reason="rerun-sdk is a test extra (pip install -e '.[test]')")
RrdReader = pytest.importorskip("rerun.chunk", reason="rerun-sdk >= 0.47 reads .rrd files").RrdReader
pa = pytest.importorskip("pyarrow")


@pytest.fixture(scope="module")
def take():
    rig, poses = _poses("kick", 24, step=3)
    return rig, poses


def _columns(path):
    """entity path -> list of record batches (its chunks), from rerun-sdk's reader."""
    out = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _rows(batches, column):
    values = []
    for rb in batches:
        col = rb.column(rb.schema.get_field_index(column))
        if pa.types.is_duration(col.type):          # the capture timeline: ns
            col = col.cast(pa.int64())
        values += col.to_pylist()
    return values


def test_a_recording_reads_back_with_the_rig_the_blobs_and_the_skeleton_on_the_capture_timeline(tmp_path, take):
    rig, poses = take
    path = tmp_path / "take.rrd"
    writer = RerunWriter(rr, str(path), rig)
    for p in poses:
        writer.write(p)
    writer.close()
    got = _columns(path)
    for cam in rig.cameras:
        base = f"/world/cameras/{cam.name}"
        assert {base, base + "/image", base + "/image/blobs"} <= set(got)
        t = _rows(got[base], "Transform3D:translation")[0]
        assert np.allclose(t, cam.centre, atol=1e-5)
        k = np.array(_rows(got[base + "/image"], "Pinhole:image_from_camera")[0]).reshape(3, 3)
        # Rerun stores the matrix column-major: either way it is K.
        assert np.allclose(k.T, cam.matrix, atol=1e-3) or np.allclose(k, cam.matrix, atol=1e-3)
    # One row per pose on both timelines, at the capture instants (ns durations) and the indices.
    blobs = got["/world/blobs"]
    times = sorted(_rows(blobs, "capture_time"))
    assert times == sorted(p.t_capture_ns for p in poses)
    assert sorted(_rows(blobs, "pose")) == sorted(p.index for p in poses)
    by_time = dict(zip(_rows(blobs, "capture_time"), zip(_rows(blobs, "Points3D:positions"),
                                                         _rows(blobs, "Points3D:labels"))))
    for p in poses:
        positions, labels = by_time[p.t_capture_ns]
        for xyz, label in zip(positions, labels):
            assert np.allclose(xyz, p.blobs_m[BLOB_NAMES.index(label)], atol=1e-5)
    solved = [p for p in poses if p.ik is not None]
    joints = _rows(got["/world/joints"], "Points3D:positions")
    strips = _rows(got["/world/skeleton"], "LineStrips3D:strips")
    assert len([j for j in joints if j]) == len(solved)
    assert len(strips[-1]) == len(SKELETON)
    assert np.allclose(strips[-1][0], solved[-1].ik.joints_m[list(SKELETON[0])], atol=1e-5)
    # Each camera's 2-D blobs: what it tracked, at its pixels.
    cam0 = rig.cameras[0]
    image = got[f"/world/cameras/{cam0.name}/image/blobs"]
    seen = dict(zip(_rows(image, "capture_time"), zip(_rows(image, "Points2D:positions"), _rows(image, "Points2D:labels"))))
    checked = 0
    for p in poses:
        if 0 not in p.packets:
            continue
        tracked = [b for b in p.packets[0].blobs if b.status in (Status.TRACKED, Status.REINITIALISED)]
        xy, labels = seen[p.t_capture_ns]
        assert labels == [BLOB_NAMES[b.id] for b in tracked]
        assert np.allclose(np.reshape(xy, (-1, 2)), [[b.x_px, b.y_px] for b in tracked] or np.zeros((0, 2)), atol=1e-3)
        checked += 1
    assert checked == len(poses)


def test_export_writes_a_rerun_file_beside_the_others(tmp_path, take):
    rig, poses = take
    paths = ExportPaths(rrd=tmp_path / "out" / "take.rrd", csv=tmp_path / "out" / "take.csv")
    with exporting(paths, PipelineConfig(), rig, block=True) as sinks:
        assert [s.name for s in sinks] == ["CSV", "Rerun"]
        for p in poses:
            for s in sinks:
                s(p)
    got = _columns(paths.rrd)
    assert len(_rows(got["/world/blobs"], "pose")) == len(poses)


def test_targets_and_the_command_line(monkeypatch):
    from host.cli import app

    assert is_file_target("take.rrd") and is_file_target("/data/A.RRD")
    assert not is_file_target("rerun+http://127.0.0.1:9876/proxy") and not is_file_target("rerun+http://h/x.rrd")
    out = CliRunner().invoke(app, ["demo", "--rerun", "x/take.rrd", "--print-config"])
    assert out.exit_code == 0, out.output
    assert 'rrd = "' in out.output and 'x/take.rrd"' in out.output
    out = CliRunner().invoke(app, ["demo", "--rerun", "rerun+http://10.0.0.9:9876/proxy", "--print-config"])
    assert out.exit_code == 0 and 'rerun = "rerun+http://10.0.0.9:9876/proxy"' in out.output
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(ConfigError, match=r"--rerun needs rerun-sdk: pip install 'blobcap\[rerun\]'"):
        load_rerun()


def test_a_viewer_that_is_not_running_ends_the_run_with_one_warning_not_a_traceback(take, caplog):
    import socket

    rig, poses = take
    with socket.socket() as s:                # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    from host.sinks import BackgroundSink

    with caplog.at_level("WARNING"):
        sink = BackgroundSink(RerunWriter(rr, f"rerun+http://127.0.0.1:{port}/proxy", rig, flush_timeout_s=0.5),
                              "Rerun")
        for p in poses[:3]:
            sink(p)
        sink.close()                          # rerun-sdk's flush raises here: the sink says it in a line
    lines = [r.getMessage() for r in caplog.records if "did not take the recording" in r.getMessage()]
    assert [r.getMessage() for r in caplog.records if "nothing listens at" in r.getMessage()]   # said at the start too
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "start `rerun` first" in lines[0]
    assert sink.stats().errors == 0 and sink.stats().written == 3

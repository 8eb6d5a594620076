# SPDX-License-Identifier: MIT
"""host.stream.lsl: the pose as a Lab Streaming Layer stream, received by a real pylsl inlet
(liblsl's own resolver, TCP data connection and metadata) with the capture instants as its
timestamps; and the host without pylsl (one line, the rest runs)."""

from __future__ import annotations

import dataclasses
import logging
import sys

import numpy as np
import pytest

from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES
from host.stream.lsl import CHANNELS, LslSink, channel_labels, clock_offset_s, load_pylsl, lsl_streaming, sample_of
from test_export import _poses


@pytest.fixture(scope="module")
def poses():
    _, got = _poses("kick", 30, step=3)
    return got


def test_a_sample_is_blobs_then_joints_in_metres_with_gaps_as_nan(poses):
    labels = channel_labels()
    assert len(labels) == len(CHANNELS) == 3 * (len(BLOB_NAMES) + len(JOINT_NAMES)) == 75
    assert labels[:3] == ["blob_head_x", "blob_head_y", "blob_head_z"]
    assert labels[-1] == f"joint_{JOINT_NAMES[-1]}_z"
    pose = next(p for p in poses if p.ik is not None)
    x = sample_of(pose)
    assert x.dtype == np.float32 and x.shape == (75,)
    for i, name in enumerate(BLOB_NAMES):
        got = x[3 * i:3 * i + 3]
        if pose.fused.valid[i]:
            assert np.allclose(got, pose.blobs_m[i], atol=1e-6)
        else:
            assert np.isnan(got).all()
    assert np.allclose(x[18:].reshape(19, 3), pose.ik.joints_m, atol=1e-6)
    gap = dataclasses.replace(pose, ik=None)
    assert np.isnan(sample_of(gap)[18:]).all()          # no body: the joints are gaps, not zeros


def test_the_clock_offset_is_read_against_the_tightest_bracket():
    mono = iter([0, 5_000_000, 10_000_000, 10_000_100, 20_000_000, 20_500_000])
    lsl = iter([100.004, 200.01000005, 300.0])
    # The second read's bracket is 100 ns wide: LSL 200.01000005 s at monotonic 10.00005 ms.
    assert clock_offset_s(lambda: next(lsl), lambda: next(mono), reads=3) == pytest.approx(200.0, abs=1e-6)



def test_a_capture_instant_of_zero_is_not_sent_as_lsls_now(poses):
    """LSL reads a timestamp of 0.0 as "now": a take's first pose (t = 0) with a measured clock
    offset of exactly 0.0 (it happens: CLOCK_MONOTONIC on both sides) was stamped with the
    sending instant, 13.5 hours off on this machine."""
    sink = LslSink.__new__(LslSink)               # only the timestamp: no outlet needed
    sink.offset_s = 0.0
    first = dataclasses.replace(poses[0], t_capture_ns=0)
    ts = sink.timestamp_s(first)
    assert ts != 0.0 and abs(ts) < 1e-300
    sink.offset_s = 2.5
    assert sink.timestamp_s(first) == 2.5 and sink.timestamp_s(dataclasses.replace(first, t_capture_ns=10**9)) == 3.5

def test_an_inlet_receives_every_pose_at_its_capture_instant_with_labels_and_units(poses):
    pylsl = pytest.importorskip("pylsl", reason="pylsl is a test extra (pip install -e '.[test]')")
    if load_pylsl() is None:
        pytest.skip("pylsl cannot load liblsl here")
    name = f"blobcap-test-{id(poses)}"
    writer = LslSink(pylsl, name, fps=30.0, cameras=(("cam0", np.array([0.0, -3.0, 1.5])),))
    try:
        found = pylsl.resolve_byprop("source_id", f"blobcap-{name}", 1, 30.0)
        assert found, "the stream was not found on this machine"
        inlet = pylsl.StreamInlet(found[0], max_buflen=60)
        inlet.open_stream(30.0)
        assert writer.outlet.wait_for_consumers(30.0)
        info = inlet.info(30.0)
        assert (info.type(), info.channel_count(), info.nominal_srate()) == ("MoCap", 75, 30.0)
        ch = info.desc().child("channels").child("channel")
        got_labels = []
        while not ch.empty():
            got_labels.append((ch.child_value("label"), ch.child_value("marker"), ch.child_value("type"),
                               ch.child_value("unit")))
            ch = ch.next_sibling()
        assert got_labels == [(label, marker, kind, "meters") for label, marker, kind in CHANNELS]
        cam = info.desc().child("setup").child("cameras").child("camera")
        assert cam.child_value("name") == "cam0" and float(cam.child_value("position_y_m")) == -3.0

        for pose in poses:
            writer.write(pose)
        for pose in poses:
            sample, ts = inlet.pull_sample(timeout=30.0)
            assert sample is not None, "a pose never arrived"
            # The sender's timestamp, on LSL's clock: the capture instant, not the sending one.
            assert abs(ts - (pose.t_capture_ns / 1e9 + writer.offset_s)) < 1e-3
            assert np.array_equal(np.asarray(sample, dtype=np.float32), sample_of(pose), equal_nan=True)
        # LSL's clock is CLOCK_MONOTONIC on Linux: the capture instants are the host's own.
        if sys.platform == "linux":
            assert abs(writer.offset_s) < 1e-3
        inlet.close_stream()
    finally:
        writer.close()


def test_without_pylsl_one_line_says_so_and_nothing_else_changes(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "pylsl", None)       # import pylsl → ImportError
    said = []
    assert load_pylsl(said.append) is None
    assert len(said) == 1 and "LSL stream left out" in said[0] and "pip install" in said[0]
    with caplog.at_level(logging.WARNING, logger="blobcap-host"):
        with lsl_streaming("blobcap", fps=30.0) as sinks:
            assert sinks == []
    assert [r.getMessage() for r in caplog.records if "LSL" in r.getMessage()][0].startswith("LSL stream left out")
    with lsl_streaming(None, fps=30.0) as sinks:
        assert sinks == []


def test_a_library_that_will_not_load_is_one_line_too(monkeypatch):
    class Broken:
        @staticmethod
        def local_clock():
            raise RuntimeError("LSL binary library file was not found")

    monkeypatch.setitem(sys.modules, "pylsl", Broken)
    said = []
    assert load_pylsl(said.append) is None
    assert len(said) == 1 and "cannot load liblsl" in said[0] and "PYLSL_LIB" in said[0]


def test_lsl_from_the_config_and_the_command_line():
    from typer.testing import CliRunner

    from host import config as host_config
    from host.cli import app

    with pytest.raises(ValueError, match="lsl: give the stream's name"):
        host_config.StreamOptions(lsl=" ")
    result = CliRunner().invoke(app, ["demo", "--lsl", "mocap", "--print-config"])
    assert result.exit_code == 0, result.output
    assert 'lsl = "mocap"' in result.output


def test_the_sinks_bench_runs_every_sink_and_accounts_for_every_pose():
    """`blobcap-host bench --sinks`, short: each sink alone writes (or, a live stream, drops and
    counts) every pose without an error, and the table prints its cost."""
    from host.bench import sinks as sinks_bench

    r = sinks_bench.bench(frames=40, cameras=3)
    for name, s in r["each"].items():
        if s is None:
            assert name in ("LSL", "Rerun")              # only when pylsl / rerun-sdk cannot load here
            continue
        assert s["errors"] == 0 and s["written"] + s["dropped"] == 40 and s["written"] >= 1, name
        assert s["cost_ms"] is not None and s["cost_ms"] >= 0
    assert r["each"]["BVH"]["written"] == 40           # a file keeps every pose
    table = sinks_bench.format_table(r)
    assert "VMC" in table and "every sink adds" in table

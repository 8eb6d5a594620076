# SPDX-License-Identifier: MIT
"""TRC and C3D exports of the blobs and joints: exact text and bytes, axes, gaps, our readers and
independent ones (OpenSim's TRC tokenizing rules, the `c3d` and `ezc3d` packages), live and from a
recording."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import signal
import struct
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from hal.calibration import arc_rig
from hal.clock import SystemClock
from hal.errors import ConfigError
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import BLOB_NAMES, encode
from helpers import REPO, Child, free_udp_port, need_shared
from host.body import JOINT_NAMES, BodyDims, Pose, forward_kinematics
from host.loop import PipelineConfig
from host.recording.c3d import (BLOCK, C3dWriter, c3d_bytes, c3d_frames, parse_c3d, read_c3d)
from host.recording.export import ExportPaths, exporting
from host.recording.trc import (MARKER_NAMES, OPENSIM_FROM_WORLD, FrameClock, TrcWriter, parse_trc, pose_markers,
                                read_trc, rows_of, to_file_axes, to_world_axes, trc_header, trc_row)
from test_export import PERIOD_NS, _poses
from test_host_loop import synthetic_packets

FPS = 30.0


@pytest.fixture(scope="module")
def poses():
    """A take far from the rest pose (arms over the head, then kicks), with instants lost on the
    way (3, 4, 11), blobs fusion did not have (some frames) and poses without a body."""
    _, a = _poses("exercise", 24, step=4, skip={3, 4, 11})
    out = []
    for i, p in enumerate(a):
        if i in (5, 6):            # fusion lost the right hand, then the head and the left foot
            valid = p.fused.valid.copy()
            valid[[2] if i == 5 else [0, 3]] = False
            p = dataclasses.replace(p, fused=dataclasses.replace(p.fused, valid=valid))
        if i == 9:                 # no body this frame
            p = dataclasses.replace(p, ik=None)
        out.append(p)
    return out


def _expected(poses, fps=FPS):
    """(frame numbers, times, F×25×3 world m with NaN gaps) the exports must hold."""
    rows = rows_of(poses, fps)
    return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))


def _write(writer_class, path, poses, **kw):
    f = open(path, "w+b")
    w = writer_class(f, FPS, **kw)
    for p in poses:
        w.write(p)
    w.close()
    return w


def _same_gaps(a, b):
    assert np.array_equal(np.isnan(a), np.isnan(b))


# -- the markers and the axes -------------------------------------------------------------------


def test_markers_are_the_blobs_then_the_joints():
    assert MARKER_NAMES[:6] == tuple(f"blob_{b}" for b in BLOB_NAMES)
    assert MARKER_NAMES[6:] == tuple(f"joint_{j}" for j in JOINT_NAMES) and len(MARKER_NAMES) == 25
    assert len(set(MARKER_NAMES)) == 25


def test_the_files_axes_are_opensims_y_up_and_right_handed():
    c = OPENSIM_FROM_WORLD
    assert np.allclose(c @ c.T, np.eye(3)) and np.linalg.det(c) == pytest.approx(1.0)   # a proper rotation
    assert c @ np.array([1.0, 2.0, 3.0]) == pytest.approx([2.0, 3.0, 1.0])               # (X, Y, Z) = (y, z, x)
    # The subject at rest (facing +y, z up) stands as OpenSim's models do: up +Y, facing +X, right +Z.
    rest = forward_kinematics(Pose.rest((0.3, -0.2, 1.0)), BodyDims.from_height(1.75)).joints_m
    j = {n: to_file_axes(rest[i]) for i, n in enumerate(JOINT_NAMES)}
    assert j["head"][1] > j["torso"][1] > j["left_knee"][1] > j["left_ankle"][1]
    assert j["right_shoulder"][2] - j["left_shoulder"][2] > 0.2                            # right side: +Z
    assert j["left_foot"][0] - j["left_ankle"][0] > 0.03                                   # feet point +X
    assert np.allclose(to_world_axes(to_file_axes(rest)), rest)


def test_pose_markers_leave_what_is_missing_as_gaps(poses):
    m = pose_markers(poses[5])
    assert np.isnan(m[2]).all() and np.isfinite(np.delete(m, 2, axis=0)).all()
    assert np.array_equal(m[:6][[0, 1, 3, 4, 5]], poses[5].blobs_m[[0, 1, 3, 4, 5]])
    assert np.array_equal(m[6:], poses[5].ik.joints_m)
    m = pose_markers(poses[9])
    assert np.isnan(m[6:]).all() and np.isfinite(m[:6]).all()


def test_the_frame_clock_fills_lost_instants_and_skips_repeats():
    clock = FrameClock(FPS, max_fill_s=1.0)
    t0 = 5_000_000_000
    got = [clock.place(t0 + k * PERIOD_NS) for k in (0, 1, 1, 4, 3, 5, 5 + 40)]
    assert got == [0, 0, None, 2, None, 0, 0]             # a gap of 39 > 30 frames: not filled
    assert clock.k == 45 and clock.time_s(45) == pytest.approx(1.5)


# -- TRC ------------------------------------------------------------------------------------------


TINY_TRC = (
    "PathFileType\t4\t(X/Y/Z)\ttiny.trc\n"
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
    "30\t30\t         3\t2\tm\t30\t1\t         3\n"
    "Frame#\tTime\tblob_head\t\t\tjoint_neck\t\t\t\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\t\n"
    "\n"
    "1\t0.000000\t0.100000\t1.700000\t-0.250000\t0.110000\t1.500000\t-0.240000\t\n"
    "2\t0.033333\t\t\t\t0.120000\t1.510000\t-0.230000\t\n"
    "3\t0.066667\t0.300000\t1.600000\t0.000000\t\t\t\t\n"
)


def test_a_tiny_trc_is_exactly_this_text():
    pts = np.array([[[0.1, 1.7, -0.25], [0.11, 1.5, -0.24]],
                    [[np.nan, np.nan, np.nan], [0.12, 1.51, -0.23]],
                    [[0.3, 1.6, 0.0], [np.nan, 0.0, 0.0]]])          # any non-finite coordinate: a gap
    text = trc_header("tiny.trc", 30.0, ["blob_head", "joint_neck"], 3) + "".join(
        trc_row(k + 1, k / 30, pts[k]) for k in range(3))
    assert text == TINY_TRC
    back = parse_trc(text)
    assert back.labels == ("blob_head", "joint_neck") and back.rate == 30 and back.units == "m"
    assert back.num_frames == 3 and list(back.frame_numbers) == [1, 2, 3]
    assert back.times_s == pytest.approx([0, 1 / 30, 2 / 30], abs=1e-6)
    expected = pts.copy()
    expected[2, 1] = np.nan
    assert np.allclose(back.points, expected, equal_nan=True)


def _opensim_tokens(line: str) -> list[str]:
    """OpenSim's FileAdapter::tokenize(line, "\\t\\r") (OpenSim 4.x): every delimiter ends a field,
    empty ones kept; what follows the last delimiter only if not empty."""
    tokens, start = [], 0
    for i, ch in enumerate(line):
        if ch in "\t\r":
            tokens.append(line[start:i].strip())
            start = i + 1
    if len(line) > start:
        tokens.append(line[start:].strip())
    return tokens


def _read_as_opensim(text: str) -> tuple[dict, list[str], np.ndarray]:
    """The checks and the reading of OpenSim's TRCFileAdapter::extendRead, step by step."""
    lines = text.split("\n")
    assert _opensim_tokens(lines[0])[0] == "PathFileType"
    keys = [k for k in _opensim_tokens(lines[1]) if k]
    values = [v for v in _opensim_tokens(lines[2]) if v]
    assert keys == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                    "OrigDataStartFrame", "OrigNumFrames"] and len(values) == len(keys)
    meta = dict(zip(keys, values))
    n = int(meta["NumMarkers"])
    labels = [c for c in _opensim_tokens(lines[3]) if c]
    assert labels[:2] == ["Frame#", "Time"] and len(labels) == n + 2
    xyz = [c for c in _opensim_tokens(lines[4]) if c]
    assert xyz == [f"{a}{i}" for i in range(1, n + 1) for a in "XYZ"]
    rows = [_opensim_tokens(line) for line in lines[5:]]
    while rows and (not rows[0] or not rows[0][0]):
        rows.pop(0)                                        # blank lines before the data
    data = []
    for row in rows:
        if not row:
            break                                          # an empty line ends the data
        assert len(row) == 3 * n + 2, f"row length {len(row)} != {3 * n + 2}"   # RowLengthMismatch
        data.append([[float(row[c + k]) for k in range(3)] if all(row[c + k] for k in range(3)) else [math.nan] * 3
                     for c in range(2, 3 * n + 2, 3)])
    return meta, labels[2:], np.array(data)


def test_opensims_reading_rules_accept_the_gaps_even_in_the_last_marker():
    meta, labels, data = _read_as_opensim(TINY_TRC)
    assert meta["NumFrames"] == "3" and labels == ["blob_head", "joint_neck"]
    assert np.isnan(data[1, 0]).all() and np.isnan(data[2, 1]).all() and data[0, 1] == pytest.approx([0.11, 1.5, -0.24])


def test_trc_round_trip_of_the_pose_stream(tmp_path, poses):
    path = tmp_path / "take.trc"
    w = _write(TrcWriter, path, poses)
    frames, times, world = _expected(poses)
    assert w.frames == len(frames) == len(poses) + 3 and w.filled == 3
    back = read_trc(path)
    assert back.name == "take.trc" and back.labels == MARKER_NAMES and back.rate == FPS and back.units == "m"
    assert back.num_frames == w.frames and int(back.header["OrigNumFrames"]) == w.frames
    assert back.header["OrigDataStartFrame"] == "1" and back.header["CameraRate"] == "30"
    assert np.array_equal(back.frame_numbers, frames) and np.allclose(back.times_s, times, atol=1e-6)
    got = to_world_axes(back.points)
    _same_gaps(got, world)
    assert np.nanmax(np.abs(got - world)) < 1e-6                         # 6 decimals of a metre
    # The gaps: lost instants are rows of gaps; the right hand, then the head and left foot; no body.
    # (rows are capture instants: pose i is instant i, +2 from the fourth, +3 from the tenth)
    assert all(np.isnan(back.points[k]).all() for k in (3, 4, 11))
    assert np.isnan(back.marker("blob_right_hand")[7]).all() and np.isfinite(back.points[7, 3:]).all()
    assert np.isnan(back.marker("blob_head")[8]).all() and np.isnan(back.marker("blob_left_foot")[8]).all()
    assert np.isnan(back.points[12, 6:]).all() and np.isfinite(back.points[12, :6]).all()
    # OpenSim's own rules read every row (gaps included) at the right length.
    meta, labels, data = _read_as_opensim(path.read_text())
    assert int(meta["NumFrames"]) == w.frames and labels == list(MARKER_NAMES)
    assert np.allclose(data, back.points, equal_nan=True)
    # Pose2Sim's trc_to_c3d reads the names as line 4's every third field from the third.
    assert path.read_text().splitlines()[3].strip().split("\t")[2::3] == list(MARKER_NAMES)


def test_trc_values_are_in_opensims_frame(tmp_path, poses):
    path = tmp_path / "axes.trc"
    _write(TrcWriter, path, poses[:3])
    back = read_trc(path)
    p = poses[0]
    head = p.ik.joints_m[JOINT_NAMES.index("head")]
    assert back.marker("joint_head")[0] == pytest.approx([head[1], head[2], head[0]], abs=1e-6)   # (y, z, x)
    assert back.marker("blob_torso")[0] == pytest.approx(p.blobs_m[5][[1, 2, 0]], abs=1e-6)
    assert back.marker("joint_head")[0][1] > back.marker("joint_left_ankle")[0][1] + 1.0          # Y up, metres


def test_a_trc_cut_short_still_reads(tmp_path, poses):
    """NumFrames is rewritten at every flush (what the background sink does each second)."""
    path = tmp_path / "live.trc"
    f = open(path, "w+b")
    w = TrcWriter(f, FPS)
    for p in poses[:6]:
        w.write(p)
    w.flush()
    assert read_trc(path).num_frames == w.frames == 8 and len(read_trc(path).points) == 8
    for p in poses[6:9]:
        w.write(p)                  # written, not yet flushed: the file has more rows than it says
    f.flush()
    back = read_trc(path)
    assert back.num_frames == 8 and len(back.points) == 11
    f.close()


def test_our_trc_reader_reads_opensims_and_pose2sims_files():
    walk = read_trc(need_shared("opensim-gait-trc/subject01_walk1.trc"))
    assert walk.num_frames == len(walk.points) == 151 and walk.rate == 60 and walk.units == "mm"
    assert len(walk.labels) == 41 and walk.labels[0] == "R.ASIS" and walk.labels[-1] == "Top.Head"
    assert walk.marker("Top.Head")[:, 1].min() > 1500                   # Y up, mm
    p2s = read_trc(need_shared("pose2sim-demo/S00_P00_SingleParticipant/S00_P00_T00_StaticTrial/pose-3d/"
                               "S00_P00_T00_StaticTrial_0-12.trc"))
    assert p2s.num_frames == len(p2s.points) == 12 and p2s.units == "m" and p2s.labels[0] == "RHip"
    assert np.isfinite(p2s.points).all()


# -- C3D ------------------------------------------------------------------------------------------


def _spec_item(name: bytes, gid: int, body: bytes, last: bool = False) -> bytes:
    """A parameter-section item as the C3D user guide draws it."""
    return struct.pack("<bb", len(name), gid) + name + struct.pack("<h", 0 if last else 2 + len(body)) + body


def _spec_group(gid: int, name: bytes, desc: bytes) -> bytes:
    return _spec_item(name, -gid, bytes([len(desc)]) + desc)


def _spec_param(gid: int, name: bytes, ptype: int, dims: tuple, data: bytes, desc: bytes, last=False) -> bytes:
    return _spec_item(name, gid, struct.pack("<bB", ptype, len(dims)) + bytes(dims) + data + bytes([len(desc)]) + desc,
                      last)


def _tiny_c3d_by_the_spec() -> bytes:
    """Two frames, two points ("head", "hand"), 30 Hz, the second point invalid in frame 1,
    written out from the format's description, field by field."""
    i16, f32 = (lambda *v: struct.pack(f"<{len(v)}h", *v)), (lambda v: struct.pack("<f", v))
    items = [
        _spec_group(1, b"POINT", b"3-D point parameters"),
        _spec_param(1, b"USED", 2, (), i16(2), b"points per frame"),
        _spec_param(1, b"SCALE", 4, (), f32(-1.0), b"negative: float data, residuals in mm"),
        _spec_param(1, b"RATE", 4, (), f32(30.0), b"frames per second"),
        _spec_param(1, b"DATA_START", 2, (), i16(4), b"first block of the data"),
        _spec_param(1, b"FRAMES", 2, (), i16(2), b"frames (see TRIAL:ACTUAL_END_FIELD)"),
        _spec_param(1, b"UNITS", -1, (2,), b"mm", b"point units"),
        _spec_param(1, b"LABELS", -1, (4, 2), b"headhand", b"point labels"),
        _spec_param(1, b"DESCRIPTIONS", -1, (1, 2), b"  ", b"point descriptions"),
        _spec_param(1, b"X_SCREEN", -1, (2,), b"+X", b"screen right"),
        _spec_param(1, b"Y_SCREEN", -1, (2,), b"+Y", b"screen up"),
        _spec_param(1, b"LONG_FRAMES", 4, (), f32(2.0), b"frames, as a float"),
        _spec_group(2, b"ANALOG", b"analog data parameters"),
        _spec_param(2, b"USED", 2, (), i16(0), b"analog channels"),
        _spec_param(2, b"RATE", 4, (), f32(0.0), b"analog samples per second"),
        _spec_group(3, b"TRIAL", b"trial parameters"),
        _spec_param(3, b"ACTUAL_START_FIELD", 2, (2,), i16(1, 0), b"first frame, two 16-bit words"),
        _spec_param(3, b"ACTUAL_END_FIELD", 2, (2,), i16(2, 0), b"last frame, two 16-bit words"),
        _spec_param(3, b"CAMERA_RATE", 4, (), f32(30.0), b"capture rate"),
        _spec_group(4, b"MANUFACTURER", b"what wrote this file"),
        _spec_param(4, b"COMPANY", -1, (7,), b"blobcap", b""),
        _spec_param(4, b"SOFTWARE", -1, (12,), b"blobcap-host", b"", last=True),
    ]
    section = bytes([1, 0x50, 2, 84]) + b"".join(items)
    assert len(section) <= 2 * BLOCK
    header = struct.pack("<BBHHHHHfHHf", 2, 0x50, 2, 0, 1, 2, 0, -1.0, 4, 0, 30.0)
    data = struct.pack("<8f", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0, -1.0) + struct.pack(
        "<8f", 4.0, 5.0, 6.0, 0.0, 7.5, 8.0, 9.0, 0.0)
    return (header.ljust(BLOCK, b"\0") + section.ljust(2 * BLOCK, b"\0") + data.ljust(BLOCK, b"\0"))


TINY_POINTS_MM = np.array([[[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan]], [[4.0, 5.0, 6.0], [7.5, 8.0, 9.0]]])
TINY_SHA256 = "7199ce615481dd67ace148026434b418a6da6712a0d1b83c48ef9435ad7b974b"   # the bytes below, pinned


def test_a_tiny_c3d_is_exactly_these_bytes(tmp_path):
    got = c3d_bytes(["head", "hand"], 30.0, TINY_POINTS_MM)
    expected = _tiny_c3d_by_the_spec()
    assert len(got) == 4 * BLOCK
    if got != expected:
        at = next(i for i, (a, b) in enumerate(zip(got, expected)) if a != b)
        pytest.fail(f"first difference at byte {at}: {got[at - 8:at + 8].hex()} != {expected[at - 8:at + 8].hex()}")
    assert hashlib.sha256(got).hexdigest() == TINY_SHA256
    # Our reader, and both independent ones, agree on it.
    back = parse_c3d(got)
    assert back.labels == ("head", "hand") and back.rate == 30.0 and back.units == "mm" and back.first_frame == 1
    assert np.array_equal(back.points, TINY_POINTS_MM, equal_nan=True)
    assert back.residuals.tolist() == [[0.0, -1.0], [0.0, 0.0]]
    path = tmp_path / "tiny.c3d"
    path.write_bytes(got)
    frames = _read_with_c3d(path)
    assert frames["labels"] == ["head", "hand"] and frames["rate"] == 30.0
    assert frames["points"][0, 1, 3] == -1 and frames["points"][1, 1, :3].tolist() == [7.5, 8.0, 9.0]
    e = _read_with_ezc3d(path)
    assert np.array_equal(e["points"], TINY_POINTS_MM, equal_nan=True)



def test_c3d_frames_encode_gaps_as_invalid_points():
    raw = c3d_frames(np.array([[[1.5, -2.0, 3.0], [np.nan, 1.0, 1.0]]]))
    assert struct.unpack("<8f", raw) == (1.5, -2.0, 3.0, 0.0, 0.0, 0.0, 0.0, -1.0)


def _read_with_c3d(path, also_ignore: str | None = None) -> dict:
    c3d = pytest.importorskip("c3d")
    with open(path, "rb") as f, warnings.catch_warnings():
        warnings.simplefilter("error")                      # anything it complains about fails the test ...
        warnings.filterwarnings("ignore", message="No analog data found in file.")   # ... but there is none
        if also_ignore:
            warnings.filterwarnings("ignore", message=also_ignore)
        reader = c3d.Reader(f)
        frames = [points.copy() for _, points, _ in reader.read_frames()]
        return {"labels": [s.strip() for s in reader.point_labels], "rate": reader.point_rate,
                "units": reader.get("POINT:UNITS").string_value.strip(), "points": np.array(frames),
                "first": reader.first_frame, "last": reader.last_frame}


def _read_with_ezc3d(path) -> dict:
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(path))
    pts = c["data"]["points"]                                       # 4×M×F, NaN where invalid
    return {"labels": list(c["parameters"]["POINT"]["LABELS"]["value"]),
            "rate": float(c["parameters"]["POINT"]["RATE"]["value"][0]),
            "units": c["parameters"]["POINT"]["UNITS"]["value"][0],
            "points": np.transpose(pts[:3], (2, 1, 0)), "residuals": c["data"]["meta_points"]["residuals"][0].T}


def test_c3d_of_the_pose_stream_read_by_ours_c3d_and_ezc3d(tmp_path, poses):
    path = tmp_path / "take.c3d"
    w = _write(C3dWriter, path, poses)
    _, _, world = _expected(poses)
    mm = to_file_axes(world) * 1000.0
    assert w.frames == len(mm) == len(poses) + 3
    assert path.stat().st_size % BLOCK == 0
    ours = read_c3d(path)
    assert ours.labels == MARKER_NAMES and ours.rate == FPS and ours.units == "mm" and ours.first_frame == 1
    assert ours.params["POINT"]["X_SCREEN"] == "+X" and ours.params["POINT"]["Y_SCREEN"] == "+Y"
    _same_gaps(ours.points, mm)
    assert np.nanmax(np.abs(ours.points - mm)) < 1e-3                 # float32 of millimetres
    assert np.array_equal(ours.residuals < 0, np.isnan(mm).any(axis=2))

    c = _read_with_c3d(path)
    assert c["labels"] == list(MARKER_NAMES) and c["rate"] == FPS and c["units"] == "mm"
    assert (c["first"], c["last"]) == (1, w.frames)
    gaps = np.isnan(mm).any(axis=2)
    assert np.array_equal(c["points"][..., 3] == -1, gaps)           # gaps: residual -1
    assert np.abs(c["points"][..., :3][~gaps] - mm[~gaps]).max() < 0.1

    e = _read_with_ezc3d(path)
    assert e["labels"] == list(MARKER_NAMES) and e["rate"] == FPS and e["units"] == "mm"
    _same_gaps(e["points"], mm)                                        # gaps: NaN
    assert np.nanmax(np.abs(e["points"] - mm)) < 0.1
    assert np.array_equal(e["residuals"] < 0, gaps)
    # The same points as the TRC (metres there, millimetres here).
    trc = tmp_path / "take.trc"
    _write(TrcWriter, trc, poses)
    assert np.nanmax(np.abs(read_trc(trc).points * 1000.0 - ours.points)) < 1e-2


def test_a_c3d_cut_short_still_reads(tmp_path, poses):
    path = tmp_path / "live.c3d"
    f = open(path, "w+b")
    w = C3dWriter(f, FPS)
    for p in poses[:6]:
        w.write(p)
    w.flush()                     # what the background sink does each second; then "crash"
    for p in poses[6:8]:
        w.write(p)                # not flushed: beyond what the file says
    f.flush()
    assert len(read_c3d(path).points) == 8
    # (the frames written after the last flush are data the header does not count yet)
    assert _read_with_c3d(path, also_ignore="incomplete reading of data blocks")["points"].shape[0] == 8
    assert _read_with_ezc3d(path)["points"].shape[0] == 8
    f.close()


def test_over_65535_frames_the_count_is_in_the_trial_fields(tmp_path):
    n = 65_540
    pts = np.zeros((n, 1, 3))
    pts[:, 0, 0] = np.arange(n)
    pts[n - 1, 0] = np.nan
    data = c3d_bytes(["p"], 100.0, pts)
    header_last, = struct.unpack_from("<H", data, 8)
    assert header_last == 65535
    back = parse_c3d(data)
    assert len(back.points) == n and back.points[n - 2, 0, 0] == n - 2 and np.isnan(back.points[-1]).all()
    path = tmp_path / "long.c3d"
    path.write_bytes(data)
    c = _read_with_c3d(path)
    assert c["last"] == n and len(c["points"]) == n


def test_our_c3d_reader_matches_ezc3d_on_a_lab_file():
    path = need_shared("upper-limb-c3d/markers_analogs.c3d")       # Vicon: float, 51 points, analogs
    ours = read_c3d(path)
    e = _read_with_ezc3d(path)
    assert list(ours.labels) == [s.strip() for s in e["labels"]] and ours.rate == e["rate"] == 100
    assert ours.points.shape == e["points"].shape == (580, 51, 3)
    _same_gaps(ours.points, e["points"])
    assert np.nanmax(np.abs(ours.points - e["points"])) < 1e-3


# -- wiring: exporting, the config, the commands ----------------------------------------------------


def test_exporting_writes_trc_and_c3d(tmp_path, poses):
    paths = ExportPaths(trc=tmp_path / "a" / "x.trc", c3d=tmp_path / "a" / "x.c3d")
    assert paths and not ExportPaths()
    with exporting(paths, PipelineConfig()) as sinks:
        assert [s.name for s in sinks] == ["TRC", "C3D"]
        for p in poses:
            for s in sinks:
                s(p)
    assert read_trc(paths.trc).num_frames == len(read_c3d(paths.c3d).points) == len(poses) + 3


def test_an_unwritable_trc_or_c3d_is_a_config_error(tmp_path):
    (tmp_path / "file").write_text("")
    for what, paths in (("TRC file", ExportPaths(trc=tmp_path / "file" / "x.trc")),
                        ("C3D file", ExportPaths(c3d=tmp_path / "file" / "x.c3d"))):
        with pytest.raises(ConfigError, match=what):
            with exporting(paths, PipelineConfig()):
                pass


def test_the_host_configs_output_table_takes_trc_and_c3d(tmp_path):
    from host import config as host_config
    from host.compose import check, export_paths

    path = tmp_path / "host.toml"
    path.write_text('[output]\ntrc = "out/take.trc"\nc3d = "out/take.c3d"\nbvh = "out/take.bvh"\n')
    cfg = host_config.load(path)
    assert cfg.output.trc == tmp_path / "out/take.trc" and cfg.output.c3d == tmp_path / "out/take.c3d"
    paths = export_paths(cfg)
    assert (paths.trc, paths.c3d, paths.bvh) == (cfg.output.trc, cfg.output.c3d, cfg.output.bvh)
    printed = host_config.dumps(cfg)
    assert 'trc = "' in printed and 'c3d = "' in printed
    with pytest.raises(ConfigError, match="TRC file .*: its folder does not exist"):
        check(dataclasses.replace(cfg, output=dataclasses.replace(cfg.output, bvh=None)), need_rig=False)
    cfg = host_config.override(host_config.HostConfig(), {"output.c3d": tmp_path / "nowhere" / "x.c3d"})
    with pytest.raises(ConfigError, match="C3D file .*: its folder does not exist"):
        check(cfg, need_rig=False)


def _cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout)


def test_a_live_run_stopped_by_ctrl_c_leaves_complete_trc_and_c3d(tmp_path):
    """`run --trc --c3d` over real UDP; Ctrl-C; both files read, by ours and the independent readers."""
    rig = arc_rig(4)
    world = World(SimConfig(motion="exercise"), rig=rig)
    rig_path = tmp_path / "rig.toml"
    rig.dump(rig_path)
    port = free_udp_port()
    trc, c3d_path = tmp_path / "live.trc", tmp_path / "live.c3d"
    host = Child([sys.executable, "-m", "host.cli", "run", "--rig", str(rig_path), "--listen",
                  f"udp://127.0.0.1:{port}", "--no-console", "--trc", str(trc), "--c3d", str(c3d_path)])
    clock = SystemClock()
    with host, open_sender(f"udp://127.0.0.1:{port}") as tx:
        host.wait_for("listening on")
        for k in range(45):
            for p in synthetic_packets(rig, k, clock.now_ns(), world):
                tx.send(encode(p))
            time.sleep(1 / 30)
        time.sleep(0.3)
        host.proc.send_signal(signal.SIGINT)
        code = host.wait(60)
    assert code == 130, host.err.text
    back = read_trc(trc)
    assert 10 <= back.num_frames == len(back.points) <= 80, host.err.text
    assert back.labels == MARKER_NAMES and back.rate == FPS
    solved = np.isfinite(back.points[:, 6:]).all(axis=(1, 2))
    assert solved.sum() >= 10
    ours = read_c3d(c3d_path)
    assert len(ours.points) == back.num_frames
    assert np.nanmax(np.abs(ours.points - back.points * 1000.0)) < 1e-2
    _same_gaps(ours.points, back.points)
    assert _read_with_c3d(c3d_path)["points"].shape[0] == back.num_frames
    e = _read_with_ezc3d(c3d_path)
    assert np.nanmax(np.abs(e["points"] - back.points * 1000.0)) < 0.1


def test_export_of_a_recording_writes_trc_and_c3d(tmp_path):
    from host.recording.record import Recording, replay
    from test_record import _live_run

    rig = arc_rig(4)
    world = World(SimConfig(motion="exercise"), rig=rig)
    directory = tmp_path / "take"
    _live_run(directory, rig, world, seconds=1.5)
    replayed: list = []
    replay(Recording.load(directory), rate="max", sinks=[replayed.append])
    trc, c3d_path = tmp_path / "out.trc", tmp_path / "out.c3d"
    proc = _cli("export", str(directory), "--trc", str(trc), "--c3d", str(c3d_path))
    assert proc.returncode == 0, proc.stderr
    assert f"exported {len(replayed)} poses" in proc.stdout and str(trc) in proc.stdout
    frames, times, world_m = _expected(replayed)
    back = read_trc(trc)
    assert back.num_frames == len(frames) >= len(replayed) > 20
    assert np.array_equal(back.frame_numbers, frames)
    got = to_world_axes(back.points)
    _same_gaps(got, world_m)
    assert np.nanmax(np.abs(got - world_m)) < 1e-6
    mm = to_file_axes(world_m) * 1000.0
    e = _read_with_ezc3d(c3d_path)
    _same_gaps(e["points"], mm)
    assert np.nanmax(np.abs(e["points"] - mm)) < 0.1
    assert np.nanmax(np.abs(read_c3d(c3d_path).points - mm)) < 1e-3


def test_export_without_an_output_says_which_options_there_are(tmp_path):
    proc = _cli("export", str(tmp_path))
    assert proc.returncode == 2 and "--trc, --c3d" in proc.stderr

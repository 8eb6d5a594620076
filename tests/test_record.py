# SPDX-License-Identifier: MIT
"""Recording and replay: the packet log's bytes, its crash safety, and bit-identical replays."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import threading
import tomllib
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers import REPO, Child, free_udp_port, wait_until
from hal import tomlw
from hal.calibration import arc_rig
from hal.clock import FakeClock, SystemClock
from hal.errors import ConfigError, WireError
from hal.link import open_sender
from hal.sim.world import SimConfig, World
from hal.wire import encode
from host.fusion import FusionConfig
from host.loop import PipelineConfig, Pipeline, run
from hal.packetlog import (HEADER_SIZE, Datagram, Header, PacketLogWriter, Tick, decode_log, encode_datagram,
                            encode_header, encode_tick, read_log)
from host.receiver import Receiver, ReceiverConfig, camera_ids_of
from host.recording.record import LOG_NAME, Recorder, Recording, host_config_from, recording, replay, settings_dict
from test_host_loop import synthetic_packets

GOLDEN = Path(__file__).parent / "fixtures" / "packet_log_v1.hex"
BLOB_PACKET = Path(__file__).parent / "fixtures" / "blob_packet_v1.hex"
PERIOD_NS = 33_333_333


def _hex(path: Path) -> bytes:
    return bytes.fromhex("".join(path.read_text().split()))


def golden_records() -> tuple[Header, list]:
    packet = _hex(BLOB_PACKET)
    return Header(1_000_000_000_000, 1_700_000_000_123_456_789), [
        Tick(1_000_000_500_000),
        Datagram(1_000_033_333_333, "127.0.0.1:40000", packet),
        Datagram(1_000_040_000_000, "10.0.0.7:5006", b"not a packet"),
        Tick(1_000_050_000_000),
    ]


def _encode(header: Header, records) -> bytes:
    out = [encode_header(header.t_start_ns, header.t_start_unix_ns)]
    for r in records:
        out.append(encode_tick(r.t_ns) if isinstance(r, Tick) else encode_datagram(r.t_ns, r.source, r.data))
    return b"".join(out)


# -- the byte format ----------------------------------------------------------------------------


def test_golden_bytes():
    header, records = golden_records()
    expected = _hex(GOLDEN)
    assert _encode(header, records) == expected
    log = decode_log(expected)
    assert log.header == header and list(log.records) == records and log.torn_bytes == 0


def test_layout_matches_the_documented_offsets():
    data = _hex(GOLDEN)
    assert data[:4] == b"BCLG" and struct.unpack_from("<HH", data, 4) == (1, 32)
    assert struct.unpack_from("<qq", data, 8) == (1_000_000_000_000, 1_700_000_000_123_456_789)
    assert struct.unpack_from("<I", data, 28)[0] == zlib.crc32(data[:28])
    tick = data[HEADER_SIZE:HEADER_SIZE + 20]                     # a tick is 20 bytes
    assert struct.unpack_from("<IBBHq", tick, 0) == (12, 2, 0, 0, 1_000_000_500_000)
    assert struct.unpack_from("<I", tick, 16)[0] == zlib.crc32(tick[:16])
    rec = data[HEADER_SIZE + 20:]
    n, kind, s, _, t = struct.unpack_from("<IBBHq", rec, 0)
    assert (kind, s, t) == (1, 15, 1_000_033_333_333) and n == 12 + 15 + 252
    assert rec[16:31] == b"127.0.0.1:40000" and rec[31:31 + 252] == _hex(BLOB_PACKET)
    assert struct.unpack_from("<I", rec, 4 + n)[0] == zlib.crc32(rec[:4 + n])
    assert len(rec[:8 + n]) == 287                                # the docstring's six-blob record


records_st = st.lists(st.one_of(
    st.builds(Tick, st.integers(-2**63, 2**63 - 1)),
    st.builds(Datagram, st.integers(-2**63, 2**63 - 1), st.text(max_size=40).filter(lambda s: len(s.encode()) < 256),
              st.binary(max_size=1500))), max_size=12)


@settings(max_examples=150, deadline=None)
@given(records_st, st.integers(0, 2**62), st.integers(0, 2**62))
def test_round_trip(records, t0, unix):
    header = Header(t0, unix)
    records = [Datagram(r.t_ns, r.source.encode("utf-8", "replace").decode("utf-8"), r.data)
               if isinstance(r, Datagram) else r for r in records]
    log = decode_log(_encode(header, records))
    assert log.header == header and list(log.records) == records and log.torn_bytes == 0


def test_a_torn_last_record_is_dropped_and_counted():
    header, records = golden_records()
    whole = _encode(header, records)
    last = len(encode_tick(0))
    for cut in range(1, last):                            # every way the last record can be cut short
        log = decode_log(whole[:-cut])
        assert list(log.records) == records[:-1] and log.torn_bytes == last - cut
    # Complete in length, its bytes never written (zeros after a crash): torn too.
    zeroed = whole[:-last] + whole[-last:-last + 4] + bytes(last - 4)
    log = decode_log(zeroed)
    assert list(log.records) == records[:-1] and log.torn_bytes == last
    # Only the header: a log with no records yet.
    assert decode_log(whole[:HEADER_SIZE]).records == ()


def test_damage_before_the_end_is_an_error_never_a_half_parse():
    header, records = golden_records()
    whole = bytearray(_encode(header, records))
    bad = bytearray(whole)
    bad[HEADER_SIZE + 20 + 40] ^= 0xFF                    # inside the second record's datagram
    with pytest.raises(WireError, match=f"byte {HEADER_SIZE + 20}"):
        decode_log(bytes(bad))
    bad = bytearray(whole)
    bad[HEADER_SIZE + 4] = 9                              # unknown type (and so a bad CRC)
    with pytest.raises(WireError):
        decode_log(bytes(bad))
    for i, what in ((0, "magic"), (4, "version"), (12, "checksum")):
        bad = bytearray(whole)
        bad[i] ^= 0x01
        with pytest.raises(WireError, match=what):
            decode_log(bytes(bad))
    with pytest.raises(WireError, match="shorter"):
        decode_log(bytes(whole[:10]))


def test_read_log_names_the_file(tmp_path):
    with pytest.raises(ConfigError, match=r"packets\.bclog: not found"):
        read_log(tmp_path / "packets.bclog")
    (tmp_path / "x.bclog").write_bytes(b"garbage, not a log at all, long enough for a header")
    with pytest.raises(ConfigError, match=r"x\.bclog: .*bad magic"):
        read_log(tmp_path / "x.bclog")


# -- the flush policy (crash safety) ------------------------------------------------------------


def test_records_reach_the_file_within_the_flush_interval(tmp_path):
    """Driven by a FakeClock: nothing is written by append, everything by the next due flush."""
    clock = FakeClock(5_000_000_000)
    path = tmp_path / "log.bclog"
    writer = PacketLogWriter(open(path, "wb"), clock.now_ns(), 0, flush_interval_ns=500_000_000)
    assert path.stat().st_size == HEADER_SIZE                   # the header at once
    written = []
    for k in range(40):                                         # 2 s of datagrams at 20 Hz
        clock.advance(50_000_000)
        writer.append_datagram(clock.now_ns(), "127.0.0.1:1", bytes([k]) * 10)
        written.append(clock.now_ns())
        flushed = writer.flush_if_due(clock.now_ns())
        assert flushed == (k % 10 == 9)                         # every 0.5 s of the clock
        on_disk = {r.t_ns for r in read_log(path).records}
        # Whatever was appended half a second ago or more is on disk: a crash now loses less.
        assert {t for t in written if t <= clock.now_ns() - 500_000_000} <= on_disk
        assert on_disk <= set(written)
    writer.close()
    assert [r.t_ns for r in read_log(path).records] == written


def test_appending_never_writes_and_a_full_buffer_drops(tmp_path):
    class Refuse:
        def write(self, data):
            raise AssertionError("append must not write")

        def flush(self):
            raise AssertionError("append must not flush")

    w = PacketLogWriter(open(tmp_path / "a", "wb"), 0, 0, max_buffer_bytes=1000)
    w.stream = Refuse()                                       # after the header, nothing may touch it
    for k in range(10):
        w.append_datagram(k, "x", bytes(200))
    assert w.records == 4 and w.dropped == 6                  # 4 records of 8 + 12 + 1 + 200 bytes fit in 1000
    assert w.pending_bytes == 4 * 221


@pytest.fixture(scope="module")
def scene():
    rig = arc_rig(4)
    return rig, World(SimConfig(motion="exercise"), rig=rig)


def test_a_killed_recording_loses_at_most_the_last_second(tmp_path, scene):
    """kill -9 a recording `blobcap-host run`: every datagram sent more than 1 s before is in the log."""
    rig, world = scene
    rig_path = tmp_path / "rig.toml"
    rig.dump(rig_path)
    port, out = free_udp_port(), tmp_path / "rec"
    host = Child([sys.executable, "-m", "host.cli", "run", "--rig", str(rig_path), "--listen",
                  f"udp://127.0.0.1:{port}", "--record", str(out), "--no-console", "--no-table"],
                 stdout=subprocess.DEVNULL)
    proc = host.proc
    try:
        host.wait_for("listening on")                         # bound: nothing sent from here on is lost
        wait_until(lambda: (out / LOG_NAME).exists() or proc.poll() is not None, "the recording's log file")
        assert (out / LOG_NAME).exists(), host.err.text
        clock = SystemClock()
        sent: list[tuple[int, int]] = []          # (send time, counter)
        with open_sender(f"udp://127.0.0.1:{port}") as tx:
            t0 = clock.now_ns()
            for k in range(75):                   # 2.5 s
                clock.sleep_until(t0 + k * PERIOD_NS)
                p = synthetic_packets(rig, k, clock.now_ns(), world)[0]
                tx.send(encode(p))
                sent.append((clock.now_ns(), p.counter))
        t_kill = clock.now_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        host.kill()
    from hal.wire import decode

    logged = {decode(r.data).counter for r in read_log(out / LOG_NAME).records if isinstance(r, Datagram)}
    must = [c for t, c in sent if t <= t_kill - 1_000_000_000]
    assert must and set(must) <= logged, f"lost {sorted(set(must) - logged)}"
    assert (out / "rig.toml").exists() and (out / "host.toml").exists()


# -- settings -----------------------------------------------------------------------------------


def test_host_settings_round_trip_exactly():
    config = PipelineConfig(fusion=FusionConfig(method="paper", vl_3d_m=0.123456789), compare=False,
                            subsets=((1, 2), (0, 3)), height_m=1.6180339887,
                            receiver=ReceiverConfig(fps=29.97, deadline_ms=None, max_clock_error_s=None, dead_after_s=0.7))
    text = tomlw.dumps(settings_dict(config, (0, 1, 2, 3), (0, 5, -7, 0)))
    data = tomllib.loads(text)
    assert host_config_from(data["host"]) == config
    assert data["camera_ids"] == [0, 1, 2, 3] and data["clock_offsets_ns"] == [0, 5, -7, 0]
    assert host_config_from(settings_dict(PipelineConfig(), (0,))["host"]) == PipelineConfig()
    with pytest.raises(ConfigError, match=r"^host settings: host: unknown key 'colour' \(known: fusion, "):
        host_config_from({"colour": "red"})
    with pytest.raises(ConfigError, match="height_m"):
        host_config_from({"height_m": 9.0})


# -- a live run, recorded, replayed -------------------------------------------------------------


def _live_run(directory: Path, rig, world, seconds: float = 2.5):
    """A live host over real UDP with `recording`: 4 cameras at 30 fps, camera 2 skipping frames
    (deadline emissions on polls between datagrams), junk datagrams, camera 3 silent at the end."""
    clock = SystemClock()
    config = PipelineConfig()
    poses = []
    with Receiver.open("udp://127.0.0.1:0", camera_ids_of(rig), config.receiver, clock) as receiver, \
            recording(directory, receiver, rig, config, clock=clock):
        port = receiver.address[1]
        frames = round(seconds * 30) - 8

        def send() -> None:
            with open_sender(f"udp://127.0.0.1:{port}") as tx:
                t0 = clock.now_ns() + 100_000_000
                for k in range(frames):
                    clock.sleep_until(t0 + k * PERIOD_NS)
                    for p in synthetic_packets(rig, k, clock.now_ns(), world):
                        if (p.camera_id == 2 and k % 6 == 3) or (p.camera_id == 3 and k > frames - 10):
                            continue
                        tx.send(encode(p))
                    if k % 15 == 7:
                        tx.send(b"BLBC\x01junk that is not a blob packet")   # past the kernel filter

        sender = threading.Thread(target=send)
        sender.start()
        run(receiver, Pipeline(rig, config), clock=clock, until_ns=clock.now_ns() + round(seconds * 1e9),
            sinks=[poses.append])
        sender.join()
        rstats = receiver.stats()
    return poses, rstats


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, scene):
    rig, world = scene
    directory = tmp_path_factory.mktemp("recorded") / "take"
    poses, rstats = _live_run(directory, rig, world)
    return directory, poses, rstats


def _assert_same_poses(live, replayed):
    assert len(live) == len(replayed) > 50
    for a, b in zip(live, replayed):
        assert (a.index, a.seq, a.cameras, a.complete, a.t_capture_ns, a.t_received_ns) == \
               (b.index, b.seq, b.cameras, b.complete, b.t_capture_ns, b.t_received_ns)
        assert np.array_equal(a.blobs_m, b.blobs_m, equal_nan=True)      # ==, not a tolerance
        assert np.array_equal(a.fused.valid, b.fused.valid) and np.array_equal(a.fused.used, b.fused.used)
        assert set(a.alternatives) == set(b.alternatives)
        for name in a.alternatives:
            assert np.array_equal(a.alternatives[name].points_m, b.alternatives[name].points_m, equal_nan=True)
        assert (a.ik is None) == (b.ik is None)
        if a.ik is not None:
            assert np.array_equal(a.ik.joints_m, b.ik.joints_m)
            assert np.array_equal(a.ik.pose.angles_rad(), b.ik.pose.angles_rad())
            assert np.array_equal(a.ik.pose.translation_m, b.ik.pose.translation_m)


def test_replay_at_max_rate_reproduces_the_live_poses_bit_identically(recorded):
    directory, live, live_stats = recorded
    assert live_stats.groups_by_reason["deadline"] > 0          # some groups came from polls, not datagrams
    assert live_stats.malformed > 0
    rec = Recording.load(directory)
    assert rec.config == PipelineConfig() and rec.rig.names == arc_rig(4).names and rec.camera_ids == (0, 1, 2, 3)
    assert rec.datagrams == live_stats.datagrams
    first, second = [], []
    r1 = replay(rec, rate="max", sinks=[first.append])
    r2 = replay(Recording.load(directory), rate="max", sinks=[second.append])
    assert r1.exhausted and r1.records_played == r1.records
    _assert_same_poses(live, first)
    _assert_same_poses(first, second)
    for r in (r1, r2):                                           # the receiver saw the same, too
        s = r.receiver
        assert dict(s.groups_by_reason) == dict(live_stats.groups_by_reason)
        assert (s.malformed, s.groups, s.datagrams) == (live_stats.malformed, live_stats.groups, live_stats.datagrams)
        assert [(c.received, c.lost, c.late, c.deaths, c.alive) for c in s.cameras] == \
               [(c.received, c.lost, c.late, c.deaths, c.alive) for c in live_stats.cameras]
    assert r1.wall_s < rec.duration_ns / 1e9                     # faster than it was recorded


def test_replay_at_realtime_rate_takes_the_recorded_time(recorded):
    directory, live, _ = recorded
    rec = Recording.load(directory)
    poses = []
    result = replay(rec, rate="realtime", sinks=[poses.append])
    recorded_s = rec.duration_ns / 1e9
    assert recorded_s > 2.0
    assert recorded_s - 0.05 <= result.wall_s <= recorded_s + 0.5
    _assert_same_poses(live, poses)


def test_replay_stops_when_asked(recorded):
    directory, _, _ = recorded
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    result = replay(Recording.load(directory), rate="realtime", stop=stop)
    assert not result.exhausted and result.wall_s < 1.5


def test_a_folder_is_never_recorded_over(recorded, scene):
    directory, _, _ = recorded
    with pytest.raises(ConfigError, match="already holds a recording"):
        Recorder.create(directory, scene[0], PipelineConfig(), clock=SystemClock())


def test_recording_a_mem_link_and_frames_limit(tmp_path, scene):
    """`frames` on the replay; a recording of a mem:// link (source "?")."""
    rig, world = scene
    clock = SystemClock()
    live = []
    with Receiver.open("mem://record-frames", camera_ids_of(rig), ReceiverConfig(), clock) as receiver, \
            open_sender("mem://record-frames") as tx, recording(tmp_path / "r", receiver, rig, PipelineConfig(),
                                                                clock=clock):
        t0 = clock.now_ns() - 20 * PERIOD_NS
        for k in range(20):
            for p in synthetic_packets(rig, k, t0 + k * PERIOD_NS, world):
                tx.send(encode(p))
        run(receiver, Pipeline(rig, PipelineConfig()), clock=clock, poses=20, sinks=[live.append])
    replayed = []
    result = replay(Recording.load(tmp_path / "r"), poses=12, sinks=[replayed.append])
    assert result.loop.poses == 12
    assert len(replayed) == 12
    for a, b in zip(live, replayed):
        assert np.array_equal(a.blobs_m, b.blobs_m) and np.array_equal(a.ik.joints_m, b.ik.joints_m)


# -- the commands -------------------------------------------------------------------------------


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout)


def test_replay_and_export_commands(recorded, tmp_path):
    directory, live, _ = recorded
    report = tmp_path / "replay.json"
    proc = _cli("replay", str(directory), "--rate", "max", "--report", str(report))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(report.read_text())
    assert data["poses"] == len(live) and data["packets"]["malformed"] > 0
    assert {"p50", "p95", "p99"} <= set(data["latency_ms"]) and data["replay"]["rate"] == "max"
    assert f"{len(live)} poses; latency p50" in proc.stderr and "cameras 4/4 alive" in proc.stderr
    csv_path, bvh_path = tmp_path / "out.csv", tmp_path / "out.bvh"
    proc = _cli("export", str(directory), "--csv", str(csv_path), "--bvh", str(bvh_path))
    assert proc.returncode == 0, proc.stderr
    assert f"exported {len(live)} poses" in proc.stdout
    assert len(csv_path.read_text().splitlines()) == len(live) + 1
    assert "HIERARCHY" in bvh_path.read_text()


@pytest.mark.parametrize("command", ["replay", "export"])
def test_a_missing_or_corrupt_recording_is_a_one_line_error(tmp_path, recorded, command):
    extra = ["--csv", str(tmp_path / "x.csv")] if command == "export" else []
    proc = _cli(command, str(tmp_path / "nowhere"), *extra)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nowhere" in lines[0], proc.stderr
    # A corrupt log: the recording's files with the log's middle overwritten.
    directory, _, _ = recorded
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("rig.toml", "host.toml"):
        (broken / name).write_bytes((directory / name).read_bytes())
    data = bytearray((directory / LOG_NAME).read_bytes())
    data[len(data) // 2: len(data) // 2 + 8] = b"\xff" * 8
    (broken / LOG_NAME).write_bytes(bytes(data))
    proc = _cli(command, str(broken), *extra)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and str(broken / LOG_NAME) in lines[0], proc.stderr


@pytest.mark.slow
def test_demo_record_then_replay_gives_the_live_poses(tmp_path):
    """A 2-camera, 3-s `blobcap-host demo --record --csv`; `export --csv` of the recording writes
    the same rows (every column but t_solved_ns, which is the live clock's)."""
    rec, live_csv, replay_csv = tmp_path / "rec", tmp_path / "live.csv", tmp_path / "replay.csv"
    proc = _cli("demo", "--cameras", "2", "--seconds", "3", "--record", str(rec), "--csv", str(live_csv),
                "--no-console", "--no-table", "--workdir", str(tmp_path / "work"), timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    proc = _cli("export", str(rec), "--csv", str(replay_csv))
    assert proc.returncode == 0, proc.stderr[-2000:]
    import csv

    def rows(path):
        with open(path, newline="") as f:
            table = list(csv.DictReader(f))
        for row in table:
            row.pop("t_solved_ns")
        return table

    live, replayed = rows(live_csv), rows(replay_csv)
    # What the test is about: the replay gives the live poses, row for row. How many a 3 s demo
    # gives depends on the machine (~90 quiet, 43 seen with both cores loaded); some there must be.
    assert live, "the live demo wrote no poses"
    assert replayed == live

# SPDX-License-Identifier: MIT
"""edge.agent.run in process: exact frame counts, latest-value hand-off, reopening, send failures.

The cameras are sim:// (or wrappers around it), the links mem:// or real UDP on loopback, the
models learned from the simulator once per session, exactly as the CLI makes them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge import agent
from edge.agent import AgentStats, FrameSlot, prepare_perception
from edge.background import build_background
from edge.colour import learn, take_samples
from edge.config import EdgeConfig
from hal import take as takes
from hal import wire
from hal.camera import CameraBase, Frame, open_camera
from hal.clock import FakeClock, SystemClock
from hal.errors import ConfigError, DeviceError, DeviceNotFound
from hal.link import open_receiver, open_sender
from helpers import wait_until

CAMERA = "sim://?camera=0&motion=exercise"
T0_NS = 10_000_000_000


@pytest.fixture(scope="session")
def models(tmp_path_factory):
    """(background, colours) of sim camera 0: the empty room, and colours from a short take's labels."""
    with open_camera("sim://?camera=0&performer=off&rate=max") as cam:
        background = build_background((cam.read().image for _ in range(4)), camera="sim://?camera=0&performer=off")
    take_dir = tmp_path_factory.mktemp("colours") / "take"
    with open_camera("sim://?camera=0&motion=exercise&rate=max") as cam:
        takes.record(cam, take_dir, 6)
    return background, learn(take_samples(take_dir))


def config(**changes) -> EdgeConfig:
    base = EdgeConfig(camera=CAMERA, camera_id=7, host="mem://agent", background=Path("bg.npz"),
                      colours=Path("colours.toml"), stats_interval_s=1.0)
    return dataclasses.replace(base, **changes)


def perception(models, cfg: EdgeConfig, size=(640, 480)):
    return prepare_perception(*models, cfg, size)


def drain(receiver, n: int | None = None, timeout_s: float = 0.2, ends: list | None = None) -> list[wire.BlobPacket]:
    """The blob packets waiting (the end-of-stream messages go to `ends`)."""
    packets = []
    while n is None or len(packets) < n:
        got = receiver.recv(timeout_s)
        if got is None:
            break
        message = wire.decode_message(got[0])
        if isinstance(message, wire.BlobPacket):
            packets.append(message)
        elif ends is not None:
            ends.append(message)
    return packets


def test_runs_exactly_n_frames_with_a_fake_clock(models):
    clock = FakeClock(T0_NS)
    cfg = config(host="mem://agent-exact")
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        # realtime pacing on a FakeClock: the camera "sleeps" to each frame's instant, instantly.
        stats = agent.run(lambda: open_camera(f"{CAMERA}&rate=realtime", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock, frames=12)
        packets = drain(receiver)
    assert isinstance(stats, AgentStats)
    assert stats.frames == 12 and stats.sent == 12 and stats.send_errors == 0 and stats.ended == "frames"
    assert len(packets) == 12
    # One epoch (this edge start's) in the high half, the packets counted from 0 below it.
    assert len({p.counter >> 32 for p in packets}) == 1 and packets[0].counter >> 32 > 0
    assert [p.counter & 0xFFFFFFFF for p in packets] == list(range(12))
    seqs = [p.seq for p in packets]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    for p in packets:
        assert p.camera_id == 7 and (p.width, p.height) == (640, 480)
        assert T0_NS <= p.t_capture_ns <= p.t_processed_ns <= p.t_sent_ns <= clock.now_ns()
        assert [b.id for b in p.blobs] == list(range(6))
    assert stats.captured - stats.frames - stats.drops in (0, 1)  # at most one frame left in the slot


def test_blobs_are_sent_in_calibrated_pixels(models):
    """Processing at 320×240 must not halve the coordinates: the host expects calibrated pixels."""
    clock = FakeClock(T0_NS)
    for size in ((320, 240), (640, 480)):
        cfg = config(host=f"mem://agent-calibrated-{size[0]}", processing_size=size)
        cam = open_camera(f"{CAMERA}&rate=max", clock=clock)
        with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
            agent.run(lambda: pytest.fail("no reopen expected"), sender, perception(models, cfg), cfg, clock=clock,
                      camera=cam, frames=6)
            packets = drain(receiver)
        truth_cam = open_camera(f"{CAMERA}&rate=max")
        torso = wire.BLOB_NAMES.index("torso")
        errors = []
        for p in packets:
            truth = truth_cam.render(p.seq).meta["truth"]
            blob = p.blobs[torso]
            if blob.reliability > 0 and np.isfinite(truth.centroid_px[torso]).all():
                errors.append(np.hypot(blob.x_px - truth.centroid_px[torso][0], blob.y_px - truth.centroid_px[torso][1]))
        assert errors, f"torso never found at {size}"
        assert np.median(errors) < 25, (size, errors)


def test_calibrated_size_from_the_config(models):
    clock = FakeClock(T0_NS)
    cfg = config(host="mem://agent-cal", calibrated_size=(1280, 960))
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        agent.run(lambda: open_camera(f"{CAMERA}&rate=max", clock=clock), sender,
                  perception(models, cfg), cfg, clock=clock, frames=2)
        packets = drain(receiver)
    assert {(p.width, p.height) for p in packets} == {(1280, 960)}


def test_frame_slot_keeps_the_newest_and_counts_overwrites():
    slot = FrameSlot()
    frames = [Frame(np.zeros((2, 2, 3), np.uint8), seq, seq) for seq in range(4)]
    assert slot.take(0.0) is None
    slot.put(frames[0])
    slot.put(frames[1], lost=2)  # the camera lost 2 frames before seq 1 ...
    slot.put(frames[2])          # ... and that frame was overwritten: the loss must still be told
    frame, lost = slot.take(0.0)
    assert frame is frames[2] and lost == 2 and slot.overwritten == 2
    assert slot.take(0.0) is None
    slot.put(frames[3])
    slot.close()
    assert not slot.closed  # closed, but a frame is still in it: the taker drains it first
    assert slot.take(0.0)[0] is frames[3]
    assert slot.closed and slot.take(1.0) is None  # returns at once: closed


class SlowSender:
    """A sender whose send takes `delay_s` of real time: a processing step slower than the camera."""

    def __init__(self, inner, delay_s: float) -> None:
        self.inner, self.delay_s = inner, delay_s

    def send(self, data: bytes) -> bool:
        time.sleep(self.delay_s)   # the behaviour: a processing step slower than the camera
        return self.inner.send(data)


def test_capture_never_waits_for_processing(models):
    """With processing at 10 fps and the camera at 60, frames are dropped, counted, and the ones
    processed are the newest: latency stays about one processing step instead of growing."""
    clock = SystemClock()
    cfg = config(host="mem://agent-slow")
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        stats = agent.run(lambda: open_camera(f"{CAMERA}&fps=60", clock=clock), SlowSender(sender, 0.1),
                          perception(models, cfg), cfg, clock=clock, frames=12)
        packets = drain(receiver)
    assert stats.frames == 12 and len(packets) == 12
    # ~6 camera frames per processed frame when the simulator keeps up; a loaded machine makes it
    # late (those are counted as lost), so only that frames were dropped, and every one counted.
    assert stats.drops >= stats.frames, stats
    assert stats.captured - stats.frames - stats.drops in (0, 1)  # at most one left in the slot
    gaps = np.diff([p.seq for p in packets])
    assert np.median(gaps) >= 4, gaps
    # The newest frame, not the next in line: each frame processed was captured after the previous
    # one had been handed to the (100 ms) send, so it never waited behind another. A queue would
    # hand over frames captured long before (its wait growing ~90 ms a frame); ordering of the
    # packets' own stamps, not a stopwatch, so it holds on a loaded machine.
    behind = [(a.seq, b.seq) for a, b in zip(packets, packets[1:]) if b.t_capture_ns <= a.t_sent_ns]
    assert not behind, behind
    # Drops are not camera losses: only frames the camera itself skipped (a busy machine can make
    # the simulator late, counted in stats.lost; none on a quiet one) may raise the flag.
    flagged = sum(1 for p in packets if p.flags & wire.FLAG_FRAMES_LOST)
    assert flagged <= stats.lost, (flagged, stats)


def test_an_unreachable_host_only_counts_send_errors(models):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again below: nobody listens there
    clock = FakeClock(T0_NS)
    cfg = config(host=f"udp://127.0.0.1:{port}")
    with open_sender(cfg.host) as sender:
        stats = agent.run(lambda: open_camera(f"{CAMERA}&rate=realtime", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock, frames=10)
    assert stats.frames == 10 and stats.ended == "frames"
    assert stats.sent + stats.send_errors == 10
    # Loopback answers each datagram with "port unreachable", which fails the send after it.
    assert stats.send_errors >= 3, stats


class FlakyCamera(CameraBase):
    """Wraps a camera; read number k (from 1) raises `errors[k]` if there is one.

    Each read takes `period_s` of real time, so that processing keeps up and sees every camera.
    """

    def __init__(self, inner, errors: dict[int, BaseException], period_s: float = 0.0) -> None:
        self.inner, self.errors, self.period_s = inner, errors, period_s
        self.url, self.size, self.fps = inner.url, inner.size, inner.fps
        self.reads = 0
        self.closed = False

    def read(self) -> Frame:
        self.reads += 1
        time.sleep(self.period_s)  # the behaviour: a camera read taking its frame period
        if self.reads in self.errors:
            raise self.errors[self.reads]
        return self.inner.read()

    def close(self) -> None:
        self.closed = True
        self.inner.close()


def test_a_failing_camera_is_reopened_with_backoff_and_reported(models, caplog):
    clock = FakeClock(T0_NS)
    opened: list[FlakyCamera] = []
    attempts = []

    def open_flaky():
        attempts.append(clock.now_ns())
        if len(attempts) == 2:  # the first reopen fails too: the wait must double
            raise DeviceNotFound("sim://flaky: no such camera (unplugged?)")
        errors = {3: DeviceError("sim://flaky: USB transfer failed")} if not opened else {}
        cam = FlakyCamera(open_camera(f"{CAMERA}&rate=max", clock=clock), errors, period_s=0.02)
        opened.append(cam)
        return cam

    cfg = config(host="mem://agent-flaky", reopen_initial_s=0.5, reopen_max_s=5.0)
    caplog.set_level(logging.INFO, logger="edge.agent")
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        stats = agent.run(open_flaky, sender, perception(models, cfg), cfg, clock=clock, frames=8)
        packets = drain(receiver)
    assert stats.frames == 8 and stats.camera_failures == 2 and stats.reopens == 1
    assert len(attempts) == 3 and all(cam.closed for cam in opened)
    # Backoff on the injected clock: 0.5 s before the first reopen attempt, 1.0 s before the second.
    assert attempts[1] - attempts[0] >= 0.5e9 and attempts[2] - attempts[1] >= 1.0e9
    text = caplog.text
    assert f"camera {CAMERA}&rate=max failed: sim://flaky: USB transfer failed; reopening in 0.5 s" in text
    assert "cannot reopen it: sim://flaky: no such camera (unplugged?); retrying in 1.0 s" in text
    assert f"camera {CAMERA}&rate=max: reopened" in text
    # The counter goes on across the reopen; the seq restarts with the new camera, flagged.
    assert [p.counter & 0xFFFFFFFF for p in packets] == list(range(8))
    restarted = [i + 1 for i, (a, b) in enumerate(zip(packets, packets[1:])) if b.seq <= a.seq]
    assert len(restarted) == 1, [p.seq for p in packets]
    assert [bool(p.flags & wire.FLAG_FRAMES_LOST) for p in packets] == [i == restarted[0] for i in range(8)]


def test_a_dead_camera_keeps_the_agent_alive_and_reporting(models, caplog):
    clock = SystemClock()
    first = FlakyCamera(open_camera(f"{CAMERA}&rate=max", clock=clock), {2: DeviceError("sim://dead: gone")})

    def reopen():
        raise DeviceNotFound("sim://dead: no such camera")

    cfg = config(host="mem://agent-dead", reopen_initial_s=0.05, reopen_max_s=0.1, stats_interval_s=0.2)
    caplog.set_level(logging.INFO, logger="edge.agent")
    stop = threading.Event()
    threading.Timer(0.8, stop.set).start()
    with open_sender(cfg.host) as sender:
        stats = agent.run(reopen, sender, perception(models, cfg), cfg, clock=clock, camera=first, stop=stop)
    assert stats.ended == "stopped" and stats.frames == 1 and stats.reopens == 0
    assert stats.camera_failures >= 1 + 5  # the failed read, then attempts 0.05, 0.1, 0.1, ... s apart
    lines = [r.getMessage() for r in caplog.records if r.name == "edge.agent"]
    assert any(line.startswith("camera 7: 0.0 fps; ") and "camera failures" in line for line in lines), lines
    assert "retrying in 0.1 s" in caplog.text


def test_an_unexpected_camera_error_propagates(models):
    clock = FakeClock(T0_NS)
    cfg = config(host="mem://agent-bug")
    cam = FlakyCamera(open_camera(f"{CAMERA}&rate=max", clock=clock), {2: RuntimeError("a bug in a backend")})
    with open_sender(cfg.host) as sender, pytest.raises(RuntimeError, match="a bug in a backend"):
        agent.run(lambda: pytest.fail("a bug is not retried"), sender, perception(models, cfg), cfg, clock=clock,
                  camera=cam, frames=None)
    assert cam.closed
    assert not [t for t in threading.enumerate() if t.name.startswith("capture ")]


def test_the_run_ends_with_the_stream_and_on_stop(models, tmp_path):
    clock = FakeClock(T0_NS)
    with open_camera(f"{CAMERA}&rate=max") as cam:
        takes.record(cam, tmp_path / "take", 5)
    cfg = config(host="mem://agent-end")
    with open_sender(cfg.host) as sender:
        stats = agent.run(lambda: open_camera(f"replay://{tmp_path / 'take'}?rate=max", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock)
        assert stats.ended == "camera ended" and 1 <= stats.frames <= 5 and stats.captured == 5
        stop = threading.Event()
        stop.set()
        stats = agent.run(lambda: open_camera(f"{CAMERA}&rate=max", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock, stop=stop)
    assert stats.ended == "stopped" and stats.frames == 0
    assert not [t for t in threading.enumerate() if t.name.startswith("capture ")]


def test_stats_lines_and_the_final_summary(models, caplog):
    clock = FakeClock(T0_NS)
    cfg = config(host="mem://agent-stats", stats_interval_s=0.2)
    caplog.set_level(logging.INFO, logger="edge.agent")
    with open_sender(cfg.host) as sender:
        stats = agent.run(lambda: open_camera(f"{CAMERA}&rate=realtime", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock, frames=20)
    lines = [r.getMessage() for r in caplog.records if r.name == "edge.agent"]
    periodic = [line for line in lines if " fps; median ms: wait " in line]
    assert len(periodic) >= 2, lines
    for line in periodic:
        for word in ("resize", "2dpm", "send", "latency", "drops", "send errors", "reopens"):
            assert word in line
    assert lines[-1].startswith(f"camera 7 {CAMERA}&rate=realtime: done: 20 frames in ")
    assert lines[-1].endswith(stats.summary())
    assert set(stats.stage_ms) == {"wait", "resize", "2dpm", "send"}


def test_a_background_of_another_size_is_refused(models):
    cfg = config(background=Path("/models/cam0-bg.npz"))
    with pytest.raises(ConfigError) as exc:
        prepare_perception(*models, cfg, (1280, 720), CAMERA)
    text = str(exc.value)
    assert "\n" not in text and "/models/cam0-bg.npz" in text and "640×480" in text and "1280×720" in text
    assert f"blobcap-edge background capture --camera '{CAMERA}'" in text


def test_the_run_ends_with_an_end_of_stream_the_host_can_act_on(models):
    clock = FakeClock(T0_NS)
    cfg = config(host="mem://agent-eos")
    ends: list = []
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        agent.run(lambda: open_camera(f"{CAMERA}&rate=realtime", clock=clock), sender, perception(models, cfg), cfg,
                  clock=clock, frames=5)
        packets = drain(receiver, ends=ends)
    assert len(packets) == 5 and len(ends) == 3
    assert len(set(ends)) == 1                      # three copies of one message
    end = ends[0]
    assert isinstance(end, wire.EndOfStream) and end.reason == wire.EndReason.FRAMES
    assert (end.camera_id, end.counter & 0xFFFFFFFF, end.frames) == (7, 5, 5) and end.counter >> 32 == end.epoch
    assert (end.last_seq, end.t_last_capture_ns) == (packets[-1].seq, packets[-1].t_capture_ns)


def test_a_source_that_is_not_real_time_is_processed_frame_by_frame(models, tmp_path):
    """replay://...?rate=max is not a camera: nothing is gained by dropping, so every frame of the
    take is processed once, in order, however slow the processing, and the run ends with the take."""
    from hal import take as takes

    with open_camera(f"{CAMERA}&rate=max") as cam:
        takes.record(cam, tmp_path / "take", 15)
    clock = SystemClock()
    cfg = config(host="mem://agent-every-frame")
    ends: list = []
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        stats = agent.run(lambda: open_camera(f"replay://{tmp_path / 'take'}?rate=max", clock=clock),
                          SlowSender(sender, 0.02), perception(models, cfg), cfg, clock=clock)
        packets = drain(receiver, ends=ends)
    assert stats.ended == "camera ended" and stats.drops == 0
    assert [p.seq for p in packets] == list(range(15))
    recorded = takes.Take(tmp_path / "take").t_capture_ns.tolist()
    assert [p.t_capture_ns for p in packets] == recorded          # the recorded instants
    assert ends and ends[0].reason == wire.EndReason.SOURCE_ENDED and ends[0].frames == 15


def test_a_replay_slower_than_real_time_says_so_in_the_stats(models, tmp_path, monkeypatch):
    """A take whose frames take 80 ms each to decode, replayed at its 30 fps: the replay skips the
    frames whose instant passed (it stays on time), and the agent's summary says the source is
    slower than real time."""
    from hal import take as takes

    with open_camera(f"{CAMERA}&rate=max") as cam:
        takes.record(cam, tmp_path / "take", 30)
    decode = takes.Take.image

    def slow_decode(self, index):
        time.sleep(0.08)       # the stand-in for a slow disk or a big PNG, not a wait for readiness
        return decode(self, index)

    monkeypatch.setattr(takes.Take, "image", slow_decode)
    clock = SystemClock()
    cfg = config(host="mem://agent-behind")
    with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
        stats = agent.run(lambda: open_camera(f"replay://{tmp_path / 'take'}", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock)
        packets = drain(receiver)
    assert stats.ended == "camera ended" and stats.behind > 0 and stats.lost >= stats.behind
    assert "the source is slower than real time" in stats.summary()
    assert len(packets) < 30
    seqs = [p.seq for p in packets]
    assert all(p.flags & wire.FLAG_FRAMES_LOST for p, prev in zip(packets[1:], seqs) if p.seq != prev + 1)


def test_the_agent_applies_the_hosts_correction_before_its_next_frame(models):
    """A correction from the host (through the agent's clock-sync client) renames the tracker's
    hands for the frames after it, and gives it the view the host knows."""
    from hal.clock import IDENTITY
    from hal.clocksync import SyncStats

    class Sync:
        """Stands in for the SyncClient: the host's correction arrives before the 7th frame."""

        epoch = 5

        def __init__(self):
            self.calls = 0

        def take_correction(self):
            self.calls += 1
            return wire.Correction(7, 5, 1, swap_hands=True, view_deg=20.0) if self.calls == 7 else None

        def stats(self):
            return SyncStats(0, 0, 0, None, False, IDENTITY)

    def run_12(sync, name):
        clock = FakeClock(T0_NS)
        cfg = config(host=f"mem://agent-correct-{name}")
        with open_sender(cfg.host) as sender, open_receiver(cfg.host) as receiver:
            # rate=max: every frame in turn, however loaded the machine (at the camera's own
            # rate a busy machine drops frames, and across a gap the tracker may swap the hands
            # by itself: that is the host's identity stage's to mend, not this test's).
            stats = agent.run(lambda: open_camera(f"{CAMERA}&rate=max", clock=clock), sender,
                              perception(models, cfg), cfg, clock=clock, frames=12, sync=sync)
            return stats, drain(receiver)

    plain_stats, plain = run_12(None, "plain")
    stats, corrected = run_12(Sync(), "corrected")
    assert plain_stats.renamed == 0 and stats.renamed == 1 and stats.view_deg == 20.0
    assert "1 renamed by the host" in stats.summary() and "view +20°" in stats.summary()
    # Which hand each packet calls "left", judged against the simulator's truth for its frame
    # (by sequence number: on a busy machine each run drops its own frames, the newest frame
    # winning, so the two runs are not compared with each other).
    from hal.camera.simulated import SimCamera

    truth_cam = SimCamera.from_url(CAMERA + "&rate=max")
    try:
        def named_right(p) -> bool:
            t = truth_cam.render(p.seq).meta["truth"].centroid_px
            left, right = (p.blobs[1].x_px, p.blobs[1].y_px), (p.blobs[2].x_px, p.blobs[2].y_px)
            return math.dist(left, t[1]) + math.dist(right, t[2]) < math.dist(left, t[2]) + math.dist(right, t[1])

        plain_names = [named_right(p) for p in plain]
        names = [named_right(p) for p in corrected]
    finally:
        truth_cam.close()
    # The correction came with the 7th frame the agent took: that frame's names are the other
    # way round from the 6th's; without one, the same two frames keep theirs.
    assert len(corrected) == len(plain) == 12
    assert [p.seq for p in corrected] == [p.seq for p in plain] == list(range(corrected[0].seq, corrected[0].seq + 12))
    assert names[6] != names[5], names
    assert plain_names[6] == plain_names[5], plain_names


# -- systemd: readiness, status, watchdog ------------------------------------------------------

class NotifySocket:
    """A datagram socket standing in for systemd's $NOTIFY_SOCKET, collecting what arrives."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        # Read as systemd does, all along: the socket's queue holds only ~10 datagrams.
        self._got: list[bytes] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                self._got.append(self.sock.recv(4096))
            except TimeoutError:
                continue
            except OSError:
                return

    def notifier(self, watchdog_usec: int = 100_000):
        from hal.sdnotify import Notifier

        return Notifier({"NOTIFY_SOCKET": self.path, "WATCHDOG_USEC": str(watchdog_usec)})

    def messages(self) -> list[bytes]:
        """Everything sent before this call: a marker sent now arrives after all of it (the
        queue is first in, first out), so once the reader has it, nothing earlier is missing."""
        marker = b"--marker--"
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(marker, self.path)
        wait_until(lambda: marker in self._got, "the notify socket's reader to catch up")
        got = list(self._got)
        return got[:got.index(marker)]

    def close(self) -> None:
        self.sock.close()
        self._reader.join(5)


def watch_pings(notifier, on_ping=None) -> list[int]:
    """Wrap `notifier.watchdog` to note the agent-clock time (ns) of every WATCHDOG=1 it sent
    (`on_ping(now_ns)` after each): the rate limit is then seen on the agent's own clock, not
    guessed from the test's stopwatch."""
    sent: list[int] = []
    real = notifier.watchdog

    def watchdog(now_ns: int) -> bool:
        ok = real(now_ns)
        if ok:
            sent.append(now_ns)
            if on_ping is not None:
                on_ping(now_ns)
        return ok

    notifier.watchdog = watchdog
    return sent


def assert_rate_limited(sent: list[int], watchdog_usec: int = 100_000) -> None:
    """Pings at most once per half the watchdog interval (systemd's advice, as configured)."""
    gaps = np.diff(sent)
    assert (gaps >= watchdog_usec * 1000 // 2).all(), gaps


@pytest.fixture
def notify_socket(tmp_path):
    sock = NotifySocket(tmp_path / "notify")
    yield sock
    sock.close()


def test_the_agent_says_ready_after_its_first_packet_pings_and_says_stopping(models, notify_socket):
    clock = FakeClock(T0_NS)
    cfg = config(host="mem://agent-notify", stats_interval_s=0.2)
    with open_sender(cfg.host) as sender, open_receiver(cfg.host), notify_socket.notifier() as notifier:
        # 30 fps on the fake clock: 12 frames span at least 11/30 s of it, the watchdog (100 ms)
        # wants a ping per 50 ms.
        sent = watch_pings(notifier)
        stats = agent.run(lambda: open_camera(f"{CAMERA}&rate=realtime", clock=clock), sender,
                          perception(models, cfg), cfg, clock=clock, frames=12, notifier=notifier)
    span_ns = clock.now_ns() - T0_NS
    messages = notify_socket.messages()
    assert stats.frames == 12
    assert messages[0] == f"READY=1\nSTATUS=camera 7: {CAMERA}&rate=realtime -> mem://agent-notify".encode()
    assert messages[-1] == b"STOPPING=1"
    pings = messages.count(b"WATCHDOG=1")
    assert pings == len(sent) >= 2, (sent, messages)     # it pings (11 frame periods are > 50 ms) ...
    assert_rate_limited(sent)                           # ... at most once per 50 ms of its clock
    assert pings <= 1 + span_ns // 50_000_000, (pings, span_ns)
    statuses = [m for m in messages if m.startswith(b"STATUS=") and b"fps" in m]
    assert statuses and statuses[0].startswith(b"STATUS=") and b"send errors 0" in statuses[0], messages


def test_a_camera_being_reopened_keeps_the_watchdog_fed(models, notify_socket):
    """Backoff between reopen attempts is the agent recovering by itself: no restart wanted."""
    clock = SystemClock()
    first = FlakyCamera(open_camera(f"{CAMERA}&rate=max", clock=clock), {2: DeviceError("sim://dead: gone")})

    def reopen():
        raise DeviceNotFound("sim://dead: no such camera")

    cfg = config(host="mem://agent-notify-dead", reopen_initial_s=0.05, reopen_max_s=0.1)
    stop = threading.Event()
    dead: list[int] = []                 # the pings sent once the camera's read had failed

    def on_ping(now_ns: int) -> None:
        if first.reads >= 2:
            dead.append(now_ns)
            if len(dead) >= 4:           # enough to show the pings go on: stop the run
                stop.set()

    hang = threading.Timer(60.0, stop.set)   # only a bound on a hang: the pings stop the run
    hang.start()
    t0 = time.monotonic_ns()
    try:
        with open_sender(cfg.host) as sender, notify_socket.notifier() as notifier:
            sent = watch_pings(notifier, on_ping)
            stats = agent.run(reopen, sender, perception(models, cfg), cfg, clock=clock, camera=first, stop=stop,
                              notifier=notifier)
    finally:
        hang.cancel()
    elapsed_ns = time.monotonic_ns() - t0
    assert stats.frames == 1 and stats.camera_failures >= 1, stats
    # The dead camera's reopening kept the watchdog fed: 4 pings while it was down (waited for,
    # not counted in a fixed time), at most one per 50 ms.
    assert len(dead) >= 4, (dead, sent)
    assert notify_socket.messages().count(b"WATCHDOG=1") == len(sent)
    assert_rate_limited(sent)
    assert len(sent) <= 1 + elapsed_ns // 50_000_000


def test_a_camera_stuck_in_read_stops_the_watchdog(models, notify_socket, monkeypatch):
    """A read that never returns is what systemd's restart is for: the pings stop."""

    class Stuck(FlakyCamera):
        def __init__(self, inner, release: threading.Event) -> None:
            super().__init__(inner, {})
            self.release = release

        def read(self) -> Frame:
            if self.reads >= 2:
                stuck.set()
                self.release.wait()  # the third read hangs (a wedged driver) until the test ends
                raise DeviceError("sim://stuck: released")
            return super().read()

    monkeypatch.setattr(agent, "_HUNG_S", 0.0)  # any camera call in progress counts as stuck
    clock, release, stop, stuck = SystemClock(), threading.Event(), threading.Event(), threading.Event()
    cam = Stuck(open_camera(f"{CAMERA}&rate=max", clock=clock), release)
    # A status line every 0.2 s, also while waiting for frames: each one while stuck is a moment
    # a ping (one per 50 ms) would have been due had the watchdog still been fed. The first one
    # once the read hangs may still be the second frame's (its ping comes just before it, the
    # frame's own); from it on, the agent only waits, and a ping would be the wait loop's.
    cfg = config(host="mem://agent-notify-stuck", stats_interval_s=0.2)
    stuck_pings: list[int] = []
    stuck_reports = 0

    def end() -> None:
        stop.set()
        release.set()

    hang = threading.Timer(60.0, end)   # only a bound on a hang: the status reports end the run
    hang.start()
    try:
        with open_sender(cfg.host) as sender, notify_socket.notifier() as notifier:
            # (Not once released: the read returns, and the agent may ping again at once.)
            watch_pings(notifier, lambda now_ns: stuck_pings.append(now_ns)
                        if stuck_reports and not release.is_set() else None)
            status = notifier.status

            def counted_status(text: str) -> bool:
                nonlocal stuck_reports
                if stuck.is_set():
                    stuck_reports += 1
                    if stuck_reports >= 4:   # 0.6 s and more of the hang: long enough to see no ping
                        end()
                return status(text)

            notifier.status = counted_status
            stats = agent.run(lambda: pytest.fail("no reopen expected"), sender, perception(models, cfg), cfg,
                              clock=clock, camera=cam, stop=stop, notifier=notifier)
    finally:
        hang.cancel()
        release.set()
    assert stats.frames == 2
    assert stuck_reports >= 4, stuck_reports
    # None during the hang, while the loop went on reporting (it pings for the frames before it).
    assert stuck_pings == [], stuck_pings
    assert notify_socket.messages().count(b"WATCHDOG=1") >= 1


def test_responsive_is_alive_and_no_camera_call_older_than_hung_s():
    with open_camera(f"{CAMERA}&rate=max") as cam:
        capture = agent._Capture(cam, lambda: cam, FrameSlot(), config(), FakeClock(T0_NS), CAMERA)
        assert not capture.responsive(0)                    # not started: not alive
        capture.is_alive = lambda: True
        assert capture.responsive(0)                        # between calls (a backoff, say)
        capture.in_call_since_ns = T0_NS
        assert capture.responsive(T0_NS + round((agent._HUNG_S - 0.1) * 1e9))
        assert not capture.responsive(T0_NS + round(agent._HUNG_S * 1e9))

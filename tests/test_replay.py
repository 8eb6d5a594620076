# SPDX-License-Identifier: MIT
"""replay://: takes, video files and image folders played back with paced, current timestamps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from camera_helpers import FakeSimCamera, truth_equal, write_png_folder
from hal import take as takes
from hal.camera import open_camera
from hal.camera.replay import ReplayCamera
from hal.clock import FakeClock
from hal.errors import BadURL, DeviceError, DeviceNotFound, EndOfStream


def read_all(cam, limit=1000):
    frames = []
    with pytest.raises(EndOfStream):
        for _ in range(limit):
            frames.append(cam.read())
    return frames


@pytest.fixture
def sim_take(tmp_path):
    """A 6-frame take of a sim-like camera (seq 0 1 2 4 5 6, truth, rig) and the frames sent."""
    cam = FakeSimCamera()
    takes.record(cam, tmp_path / "take", 6)
    return tmp_path / "take", cam.sent


def test_a_lossless_take_replays_bit_exact_with_seq_timestamps_and_truth(sim_take):
    path, sent = sim_take
    clock = FakeClock(77_000_000_000)
    cam = open_camera(f"replay://{path}?rate=max", clock=clock)
    assert cam.size == (64, 48) and cam.fps == 30.0
    assert cam.camera_index == 1 and cam.rig.names == ["cam_00", "cam_01", "cam_02"]
    frames = read_all(cam)
    assert len(frames) == len(sent) == 6
    for got, want in zip(frames, sent):
        assert np.array_equal(got.image, want.image)
        assert got.seq == want.seq
        assert got.meta["t_recorded_ns"] == want.t_capture_ns
        # rate=max: every frame at its recorded instant (offline processing groups by them).
        assert got.t_capture_ns == want.t_capture_ns
        assert truth_equal(got.meta["truth"], want.meta["truth"])
    assert clock.now_ns() == 77_000_000_000 and not cam.paced   # never slept
    cam.close()


def test_record_of_a_replay_replays_bit_exact(tmp_path):
    images = write_png_folder(tmp_path / "imgs", n=4)
    with open_camera(f"replay://{tmp_path / 'imgs'}?rate=max") as src:
        takes.record(src, tmp_path / "t", None)
    with open_camera(f"replay://{tmp_path / 't'}?rate=max") as cam:
        frames = read_all(cam)
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert all(np.array_equal(f.image, img) for f, img in zip(frames, images))


def test_loop_continues_seq_and_time_upward(sim_take):
    path, sent = sim_take
    clock = FakeClock(0)
    cam = open_camera(f"replay://{path}?rate=max&loop=1", clock=clock)
    frames = [cam.read() for _ in range(14)]
    seqs = [f.seq for f in frames]
    assert seqs[:6] == [0, 1, 2, 4, 5, 6]
    assert seqs[6:12] == [7, 8, 9, 11, 12, 13]  # the gap is kept, the numbering goes on
    assert seqs[12:] == [14, 15]
    t = [f.t_capture_ns for f in frames]
    assert all(b > a for a, b in zip(t, t[1:]))
    period = round(1e9 / 30)
    assert t[6] - t[5] == pytest.approx(period, abs=2)  # one period between passes
    assert [f.meta["loop"] for f in frames] == [0] * 6 + [1] * 6 + [2] * 2
    assert np.array_equal(frames[6].image, frames[0].image)
    assert clock.now_ns() == 0  # rate=max never sleeps


def test_realtime_paces_by_the_recorded_timestamps(sim_take):
    path, sent = sim_take
    clock = FakeClock(1_000_000_000)
    cam = open_camera(f"replay://{path}", clock=clock)  # rate=realtime is the default
    for want in sent:
        frame = cam.read()
        # FakeClock.sleep_until jumps to the deadline: the frame is delivered at its capture time.
        assert clock.now_ns() == frame.t_capture_ns
        assert frame.t_capture_ns - 1_000_000_000 == want.t_capture_ns - sent[0].t_capture_ns
    with pytest.raises(EndOfStream):
        cam.read()


def test_realtime_skips_the_frames_whose_instant_passed_and_says_they_were_lost(sim_take):
    path, sent = sim_take
    clock = FakeClock(0)
    cam = open_camera(f"replay://{path}", clock=clock)
    first = cam.read()
    period = round(1e9 / 30)
    clock.advance(3 * period + period // 2)   # the consumer was busy for 3.5 periods
    frame = cam.read()
    # Frames 1 and 2 (seq 1, 2) are more than a period past: skipped undecoded; the next (seq 4),
    # half a period past, is delivered at once, stamped with its own instant.
    assert frame.seq == 4 and frame.meta["lost"] == 2 and cam.skipped == 2
    assert frame.t_capture_ns == first.t_capture_ns + sent[3].t_capture_ns - sent[0].t_capture_ns
    assert clock.now_ns() - frame.t_capture_ns == period // 2
    frame = cam.read()                        # the next one is in the future: slept for
    assert frame.seq == 5 and "lost" not in frame.meta and clock.now_ns() == frame.t_capture_ns
    clock.advance(10_000_000_000)             # and far behind: the rest has passed, the take is over
    with pytest.raises(EndOfStream):
        cam.read()
    assert cam.skipped == 3


def test_end_of_stream_names_the_url(sim_take):
    path, _ = sim_take
    cam = open_camera(f"replay://{path}?rate=max")
    for _ in range(6):
        cam.read()
    with pytest.raises(EndOfStream, match=r"replay://.*end of the recording after 6 frames.*loop=1"):
        cam.read()
    with pytest.raises(EndOfStream):  # and stays ended
        cam.read()


def test_missing_path_is_device_not_found_naming_the_url(tmp_path):
    url = f"replay://{tmp_path / 'no-such-take'}?rate=max"
    with pytest.raises(DeviceNotFound) as info:
        open_camera(url)
    message = str(info.value)
    assert message.startswith(url + ":") and "\n" not in message


def test_unreadable_sources_are_device_not_found(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DeviceNotFound, match="holds no images"):
        open_camera(f"replay://{tmp_path / 'empty'}")
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(DeviceNotFound, match=r"replay://.*junk.mp4.*cannot open"):
        open_camera(f"replay://{tmp_path / 'junk.mp4'}")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "take.toml").write_text("take_format = 1\n")
    with pytest.raises(DeviceNotFound, match=r"replay://.*broken: take .*broken: take.toml: width: missing"):
        open_camera(f"replay://{tmp_path / 'broken'}")


def test_a_frame_lost_mid_take_is_a_device_error(sim_take):
    path, _ = sim_take
    (path / "frames" / "000002.png").unlink()
    cam = open_camera(f"replay://{path}?rate=max")
    cam.read(), cam.read()
    with pytest.raises(DeviceError, match=r"replay://.*000002.png is missing"):
        cam.read()


def test_image_folder_natural_order_and_fps_option(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in (10, 2, 1):
        cv2.imwrite(str(folder / f"img{i}.png"), np.full((8, 10, 3), i, np.uint8))
    cam = open_camera(f"replay://{folder}?rate=max&fps=4", clock=FakeClock(0))
    frames = read_all(cam)
    assert [int(f.image[0, 0, 0]) for f in frames] == [1, 2, 10]
    assert [f.t_capture_ns for f in frames] == [0, 250_000_000, 500_000_000]
    assert [f.meta["t_recorded_ns"] for f in frames] == [0, 250_000_000, 500_000_000]
    assert cam.fps == 4.0 and cam.size == (10, 8)


def test_grey_images_become_bgr(tmp_path):
    folder = tmp_path / "grey"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.full((6, 7), 42, np.uint8))
    frame = open_camera(f"replay://{folder}?rate=max").read()
    assert frame.image.shape == (6, 7, 3) and frame.image.dtype == np.uint8 and (frame.image == 42).all()


def test_folder_images_must_share_a_size(tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((6, 7, 3), np.uint8))
    cv2.imwrite(str(folder / "b.png"), np.zeros((7, 7, 3), np.uint8))
    cam = open_camera(f"replay://{folder}?rate=max")
    cam.read()
    with pytest.raises(DeviceError, match="must share a size"):
        cam.read()


def test_video_file_uses_its_own_frame_rate_and_loops(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    for i in range(3):
        writer.write(np.full((24, 32, 3), 60 * i + 20, np.uint8))
    writer.release()
    cam = open_camera(f"replay://{path}?rate=max&fps=5&loop=1", clock=FakeClock(0))
    assert cam.fps == 25.0 and cam.size == (32, 24)  # the file's rate wins over fps=
    frames = [cam.read() for _ in range(5)]
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert [f.t_capture_ns for f in frames] == [0, 40_000_000, 80_000_000, 120_000_000, 160_000_000]
    assert [round(float(f.image.mean()) / 10) * 10 for f in frames] == [20, 80, 140, 20, 80]
    cam.close()
    cam.close()  # twice is fine


def test_lossy_take_replays(tmp_path):
    src = FakeSimCamera()
    takes.record(src, tmp_path / "t", 4, lossless=False)
    frames = read_all(open_camera(f"replay://{tmp_path / 't'}?rate=max"))
    assert [f.seq for f in frames] == [f.seq for f in src.sent]
    assert all(f.image.shape == (48, 64, 3) for f in frames)


def test_read_after_close_is_an_error(sim_take):
    cam = open_camera(f"replay://{sim_take[0]}?rate=max")
    cam.close()
    with pytest.raises(DeviceError, match="after close"):
        cam.read()


def test_options_are_validated():
    with pytest.raises(BadURL, match=r"rate='slow' is not one of realtime\|max"):
        open_camera("replay://x?rate=slow")
    with pytest.raises(BadURL, match="needs a target"):
        open_camera("replay://")
    with pytest.raises(BadURL, match="unknown option 'speed'"):
        open_camera("replay://x?speed=2")


def test_discover_lists_the_takes_in_the_working_directory(sim_take, monkeypatch):
    path, _ = sim_take
    (path.parent / "not-a-take").mkdir()
    monkeypatch.chdir(path.parent)
    found = ReplayCamera.discover()
    assert [url for url, _ in found] == ["replay://take"]
    assert "6 frames" in found[0][1] and "sim://" in found[0][1]
    assert open_camera(found[0][0]).read().seq == 0
    monkeypatch.chdir(path)
    assert [url for url, _ in ReplayCamera.discover()] == ["replay://."]


class SharedTimeline:
    """A host's timeline as a SyncClient gives it: this PC's clock is `offset_ns` behind the host's,
    and the host has placed recorded instant `rec_ns` at host instant `host_ns`."""

    shared = True

    def __init__(self, offset_ns: int, rec_ns: int, host_ns: int) -> None:
        self.offset_ns, self.rec_ns, self.host_ns = offset_ns, rec_ns, host_ns
        self.asked = []

    def to_local(self, t_host_ns):
        return t_host_ns - self.offset_ns

    def to_host(self, t_local_ns):
        return t_local_ns + self.offset_ns

    def anchor(self, domain, first_ns, stop=None):
        from hal.clock import Anchor

        self.asked.append((domain, first_ns))
        return Anchor(self.rec_ns, self.host_ns)


def test_realtime_plays_on_the_hosts_timeline_mapped_onto_this_clock(sim_take):
    path, sent = sim_take
    take = takes.Take(path)
    assert take.timeline.startswith("monotonic:") and take.t_host_ns is None
    clock = FakeClock(1_000)
    shared = SharedTimeline(offset_ns=7 * 3_600_000_000_000, rec_ns=int(take.t_capture_ns[0]) - 40_000_000,
                            host_ns=9 * 3_600_000_000_000)
    cam = open_camera(f"replay://{path}", clock=clock, timeline=shared)
    frames = read_all(cam)
    assert shared.asked == [(take.timeline, int(take.t_capture_ns[0]))]
    for got, want in zip(frames, sent):
        host_instant = shared.host_ns + want.t_capture_ns - shared.rec_ns
        assert got.t_capture_ns == host_instant - shared.offset_ns   # on this PC's clock


def test_folders_and_videos_play_on_the_index_timeline(tmp_path):
    write_png_folder(tmp_path / "imgs", n=3)
    shared = SharedTimeline(offset_ns=-5_000, rec_ns=0, host_ns=2_000_000_000)
    cam = open_camera(f"replay://{tmp_path / 'imgs'}?fps=10", clock=FakeClock(0), timeline=shared)
    frames = read_all(cam)
    assert shared.asked == [("index", 0)]
    assert [f.t_capture_ns for f in frames] == [2_000_005_000, 2_100_005_000, 2_200_005_000]


def test_a_take_recorded_in_sync_with_a_host_replays_by_the_hosts_clock(tmp_path):
    src = FakeSimCamera()
    takes.record(src, tmp_path / "t", 4, host_time=lambda t: t + 1_000_000_000_000, host_timeline="host:00ff")
    take = takes.Take(tmp_path / "t")
    assert take.timeline == "host:00ff"
    assert (take.t_host_ns - take.t_capture_ns).tolist() == [1_000_000_000_000] * 4
    assert (tmp_path / "t" / "timestamps.csv").read_text().splitlines()[0] == "seq,t_capture_ns,t_host_ns"
    frames = read_all(open_camera(f"replay://{tmp_path / 't'}?rate=max"))
    assert [f.t_capture_ns for f in frames] == take.t_host_ns.tolist()   # the timeline's instants


def test_a_replay_waiting_for_the_host_is_ended_by_close(sim_take):
    import threading

    from hal.errors import DeviceError

    class Waiting:
        shared = True

        def __init__(self):
            self.waiting = threading.Event()

        def to_local(self, t):
            return t

        def to_host(self, t):
            return t

        def anchor(self, domain, first_ns, stop=None):
            self.waiting.set()
            stop.wait()
            return None

    timeline = Waiting()
    cam = open_camera(f"replay://{sim_take[0]}", timeline=timeline)
    errors = []

    def reader():
        try:
            cam.read()
        except DeviceError as exc:
            errors.append(str(exc))

    t = threading.Thread(target=reader)
    t.start()
    assert timeline.waiting.wait(10)
    cam.close()
    t.join(10)
    assert errors and "waiting for the host's replay timeline" in errors[0]

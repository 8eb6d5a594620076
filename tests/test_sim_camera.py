# SPDX-License-Identifier: MIT
"""sim:// as a camera: URL options, determinism across processes, pacing, the empty room."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from hal.camera import Frame, open_camera
from hal.camera.simulated import SimCamera
from hal.clock import FakeClock
from hal.errors import BadURL, ConfigError, DeviceError
from hal.sim.truth import BLOB_NAMES, JOINT_NAMES, Truth, centroids_from_labels
from hal.url import parse
from hal.sim.world import SIM_SCHEME

URL = "sim://?camera=1&motion=exercise&rate=max&t0_ns=0&seed=7&noise=3&flicker=0.05"


def _digest(frame: Frame) -> dict:
    tr = frame.meta["truth"]
    h = hashlib.sha256()
    h.update(frame.image.tobytes())
    h.update(tr.labels.tobytes())
    return {"seq": frame.seq, "t": frame.t_capture_ns, "image": h.hexdigest(),
            "truth": [np.asarray(v).round(12).tolist() for v in (tr.blob_centres_m, tr.joints_m, tr.visible_px,
                                                                  tr.own_px, np.nan_to_num(tr.centroid_px, nan=-1))]}


_CHILD = """
import json, sys
sys.path.insert(0, {tests!r})
from test_sim_camera import _digest
from hal.camera import open_camera
cam = open_camera({url!r})
print(json.dumps([_digest(cam.read()) for _ in range(3)]))
"""


def test_same_url_gives_identical_frames_in_another_process(tmp_path):
    cam = open_camera(URL)
    here = [_digest(cam.read()) for _ in range(3)]
    code = _CHILD.format(tests=str(__import__("pathlib").Path(__file__).parent), url=URL)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    there = json.loads(out.stdout)
    assert here == there
    # ... and the frames really differ from each other (noise and motion are per frame).
    assert len({d["image"] for d in here}) == 3


def test_frames_and_truth_shapes():
    cam = open_camera(URL)
    assert isinstance(cam, SimCamera)
    assert cam.size == (640, 480) and cam.fps == 30.0
    f = cam.read()
    assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
    assert (f.seq, f.t_capture_ns) == (0, 0)
    tr = f.meta["truth"]
    assert isinstance(tr, Truth) and tr.camera == 1 and tr.t_s == 0.0
    assert tr.blob_centres_m.shape == (len(BLOB_NAMES), 3) and tr.joints_m.shape == (len(JOINT_NAMES), 3)
    assert tr.labels.shape == (480, 640)
    f2 = cam.read()
    assert (f2.seq, f2.t_capture_ns, f2.meta["t_s"]) == (1, 33_333_333, 1 / 30)
    # The 3-D truth without rendering agrees with the frame's.
    t3 = cam.truth_3d(f2.meta["t_s"])
    np.testing.assert_array_equal(t3.blob_centres_m, f2.meta["truth"].blob_centres_m)
    np.testing.assert_array_equal(t3.joints_m, f2.meta["truth"].joints_m)


def test_cameras_of_one_rig_see_one_instant_and_differ():
    a = open_camera("sim://?camera=0&rate=max&t0_ns=5&noise=0").read()
    b = open_camera("sim://?camera=3&rate=max&t0_ns=5&noise=0").read()
    np.testing.assert_array_equal(a.meta["truth"].blob_centres_m, b.meta["truth"].blob_centres_m)
    assert a.t_capture_ns == b.t_capture_ns == 5
    assert not np.array_equal(a.image, b.image)


def test_performer_off_is_the_empty_room():
    off = open_camera("sim://?camera=2&performer=off&rate=max&noise=0").read()
    on = open_camera("sim://?camera=2&rate=max&noise=0").read()
    tr = off.meta["truth"]
    assert not tr.labels.any() and tr.visible_px.sum() == 0 and tr.own_px.sum() == 0
    assert np.isnan(tr.blob_centres_m).all() and np.isnan(tr.centroid_px).all()
    # The two differ only where the body is (plus the lens blur's reach around it).
    body = on.meta["truth"].labels > 0
    import cv2
    near = cv2.dilate(body.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    diff = np.any(off.image != on.image, axis=2)
    assert diff[body].mean() > 0.9 and not diff[~near].any()
    # The room is not a flat colour: it is textured.
    assert off.image.reshape(-1, 3).std(axis=0).min() > 15
    assert len(np.unique(off.image.reshape(-1, 3), axis=0)) > 2000


def test_noise_is_per_seed_and_per_frame_and_zero_mean():
    base = open_camera("sim://?camera=0&rate=max&noise=0&performer=off").read().image.astype(int)
    cam = open_camera("sim://?camera=0&rate=max&noise=4&performer=off&seed=1")
    n1, n2 = (cam.read().image.astype(int) - base for _ in range(2))
    other = open_camera("sim://?camera=0&rate=max&noise=4&performer=off&seed=2").read().image.astype(int) - base
    for n in (n1, n2, other):
        assert abs(n.mean()) < 0.2 and 3.5 < n.std() < 4.5
    assert not np.array_equal(n1, n2) and not np.array_equal(n1, other)
    assert abs(np.corrcoef(n1.ravel(), n2.ravel())[0, 1]) < 0.05


def test_flicker_changes_global_brightness():
    cam = open_camera("sim://?camera=0&rate=max&noise=0&flicker=0.2&performer=off")
    means = [cam.read().image.mean() for _ in range(6)]
    assert np.ptp(means) > 3.0


def test_realtime_pacing_on_a_fake_clock():
    clock = FakeClock(start_ns=1_000)
    t0 = 2_000_000_000
    cam = open_camera(f"sim://?camera=0&t0_ns={t0}&fps=25", clock=clock)
    frames = [cam.read() for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.t_capture_ns for f in frames] == [t0, t0 + 40_000_000, t0 + 80_000_000]
    assert clock.now_ns() == t0 + 80_000_000        # slept until each capture instant
    # A caller 3.5 periods late gets the next frame still to come: seq jumps.
    clock.advance(140_000_000)
    late = cam.read()
    assert late.seq == 6 and late.t_capture_ns == t0 + 6 * 40_000_000 >= t0 + 80_000_000 + 140_000_000
    assert cam.read().seq == 7


class _HostTimeline:
    """An edge's timeline (`hal.clock.Timeline`, as `hal.clocksync.SyncClient` is one) whose
    host gathers its rig for 3 s, then starts the scene at host instant 9 s; the host's clock
    runs `offset_ns` ahead of this PC's."""

    shared = True

    def __init__(self, clock, offset_ns: int) -> None:
        self.clock, self.offset_ns, self.asked = clock, offset_ns, []

    def to_local(self, t_host_ns: int) -> int:
        return t_host_ns - self.offset_ns

    def to_host(self, t_local_ns: int) -> int:
        return t_local_ns + self.offset_ns

    def anchor(self, domain, first_ns, stop=None):
        from hal.clock import Anchor

        self.asked.append((domain, first_ns))
        self.clock.advance(3_000_000_000)       # the host gathers its rig; the camera waits
        return Anchor(0, 9_000_000_000)


def test_start_host_waits_for_the_hosts_timeline_and_starts_the_scene_at_its_frame_0():
    """``start=host``: a camera opened long before the scene starts asks the host once, on its
    first read, and delivers frame 0 at the start the host set (its own clock's instant of the
    host's), not a frame of the performance already under way."""
    clock = FakeClock(start_ns=1_000)
    timeline = _HostTimeline(clock, offset_ns=5_000_000_000)
    cam = open_camera("sim://?camera=1&start=host&fps=25&noise=0", clock=clock, timeline=timeline)
    frames = [cam.read() for _ in range(2)]
    assert timeline.asked == [("sim:scene", 0)]
    assert [f.seq for f in frames] == [0, 1] and frames[0].meta["t_s"] == 0.0
    assert [f.t_capture_ns for f in frames] == [4_000_000_000, 4_040_000_000]    # host 9 s - 5 s offset
    assert clock.now_ns() == 4_040_000_000
    with pytest.raises(BadURL, match="t0_ns or start=host"):
        open_camera("sim://?start=host&t0_ns=5")


def test_start_host_without_a_host_starts_the_scene_when_first_read():
    """No host to ask (``blobcap-edge record`` on such a URL): this PC's timeline answers at once,
    and the scene starts at the first read, as a camera with no ``t0_ns`` does."""
    clock = FakeClock(start_ns=7_000_000_000)
    cam = open_camera("sim://?start=host&fps=25&noise=0", clock=clock)
    clock.advance(2_000_000_000)
    first, second = cam.read(), cam.read()
    assert (first.seq, second.seq) == (0, 1) and first.t_capture_ns == 9_000_000_000
    assert second.t_capture_ns == 9_040_000_000


def test_a_frame_rendered_after_its_instant_is_counted_late_and_reported(caplog):
    """A busy machine that renders a frame after its capture instant: the frame is delivered at
    once (never held back), counted, and the count is logged when the camera closes, since those
    frames' latency includes the simulator's delay."""
    clock = FakeClock(start_ns=0)
    cam = open_camera("sim://?camera=0&t0_ns=1000000000&fps=25", clock=clock)
    slow = cam.render

    def render_slowly(seq):
        frame = slow(seq)
        if seq == 1:
            clock.advance(30_000_000)      # rendering frame 1 took until 10 ms past its instant
        return frame

    cam.render = render_slowly
    frames = [cam.read() for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert cam.late_frames == 1 and cam.late_max_ns == 10_000_000 and cam.delivered == 3
    with caplog.at_level("WARNING", logger="hal.camera.simulated"):
        cam.close()
    assert "1 of 3 frames were rendered late, up to 10.0 ms" in caplog.text


def test_realtime_default_t0_is_the_open_instant():
    clock = FakeClock(start_ns=123_456_789)
    cam = open_camera("sim://?camera=0", clock=clock)
    assert cam.t0_ns == 123_456_789
    assert cam.read().t_capture_ns == 123_456_789


def test_closed_camera_raises():
    cam = open_camera("sim://?rate=max")
    cam.close()
    with pytest.raises(DeviceError):
        cam.read()


@pytest.mark.parametrize("url, option", [
    ("sim://?camera=4", "camera"),
    ("sim://?cameras=17", "cameras"),
    ("sim://?cameras=0", "cameras"),
    ("sim://?motion=dance", "motion"),
    ("sim://?fps=fast", "fps"),
    ("sim://?rate=slow", "rate"),
    ("sim://?noise=-1", "noise"),
    ("sim://?flicker=2", "flicker"),
    ("sim://?height=3", "height"),
    ("sim://?performer=maybe", "performer"),
    ("sim://?seed=x", "seed"),
    ("sim://?t0_ns=soon", "t0_ns"),
    ("sim://?rig=a.toml&cameras=2", "rig"),
    ("sim://?zoom=2", "zoom"),
    ("sim://here", "target"),
])
def test_bad_options_are_badurl_naming_the_option(url, option):
    with pytest.raises(BadURL, match=option):
        open_camera(url)


def test_missing_files_are_config_errors_naming_them(tmp_path):
    with pytest.raises(ConfigError, match="nope.bvh"):
        open_camera(f"sim://?motion={tmp_path}/nope.bvh")
    with pytest.raises(ConfigError, match="rig.toml"):
        open_camera(f"sim://?rig={tmp_path}/rig.toml")


def test_rig_file_is_used(tmp_path):
    from hal.calibration import arc_rig
    rig = arc_rig(2, radius_m=3.0, size=(320, 240))
    rig.dump(tmp_path / "rig.toml")
    cam = open_camera(f"sim://?rig={tmp_path}/rig.toml&camera=1&rate=max")
    f = cam.read()
    assert cam.size == (320, 240) and f.image.shape == (240, 320, 3)
    assert f.meta["truth"].visible_px[0] > 50


def test_scheme_declares_every_option_with_help():
    for name, opt in SIM_SCHEME.options.items():
        assert opt.help, name
    assert parse("sim://?camera=2&motion=walk", {"sim": SIM_SCHEME})["camera"] == 2


def test_discover_gives_openable_urls():
    found = SimCamera.discover()
    assert found and all(url.startswith("sim://") and text for url, text in found)
    for url, _ in found[:2]:
        assert open_camera(url + "&rate=max").read().image.shape == (480, 640, 3)


def test_labels_agree_with_centroids():
    tr = open_camera("sim://?camera=2&motion=kick&rate=max").read().meta["truth"]
    n, c = centroids_from_labels(tr.labels)
    np.testing.assert_array_equal(n, tr.visible_px)
    np.testing.assert_allclose(c, tr.centroid_px, atol=1e-9)


def test_the_sim_backend_is_hal_camera_simulated_and_keeps_the_sim_scheme():
    """Issue 13: the module is `hal.camera.simulated` (`hal.sim` is the only module named sim);
    the URL scheme is still sim://."""
    import importlib

    from hal.camera import BACKENDS

    assert BACKENDS["sim"] == "hal.camera.simulated:SimCamera"
    assert SIM_SCHEME.name == "sim"
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("hal.camera.sim")

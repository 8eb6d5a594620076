# SPDX-License-Identifier: MIT
"""blobcap-edge record and devices list, driven like a user would drive them.

The sources are replays of PNGs made here and the sim:// camera.
"""

from __future__ import annotations

import signal
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from camera_helpers import write_png_folder
from edge.cli import app
from helpers import free_udp_port, wait_until
from hal import take as takes
from hal.camera import open_camera, parse_camera_url

runner = CliRunner()


def blobcap_edge(*args: str, **kwargs) -> subprocess.CompletedProcess:
    """The installed command, through its real entry point (hal.cli.run_app's error boundary)."""
    return subprocess.run([sys.executable, "-c", "from edge.cli import main; main()", *args],
                          capture_output=True, text=True, timeout=120, **kwargs)


@pytest.fixture
def pngs(tmp_path):
    images = write_png_folder(tmp_path / "imgs", n=6)
    return f"replay://{tmp_path / 'imgs'}?rate=max", images


def test_record_writes_a_take_that_replays_bit_exact(tmp_path, pngs):
    url, images = pngs
    out = tmp_path / "take"
    result = runner.invoke(app, ["record", "--camera", url, "--frames", "4", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "4/4 frames" in result.stderr  # progress
    assert f"recorded 4 frames 64×48 to {out}" in result.stderr
    with open_camera(f"replay://{out}?rate=max") as cam:
        frames = [cam.read() for _ in range(4)]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert all(np.array_equal(f.image, img) for f, img in zip(frames, images))
    assert takes.Take(out).info.camera == url


def test_record_until_the_source_ends(tmp_path, pngs):
    url, _ = pngs
    result = runner.invoke(app, ["record", "-c", url, "-o", str(tmp_path / "t")])
    assert result.exit_code == 0, result.output
    assert "recorded 6 frames" in result.stderr and "the source ended" in result.stderr


def test_lossy(tmp_path, pngs):
    url, _ = pngs
    result = runner.invoke(app, ["record", "--camera", url, "--frames", "3", "--out", str(tmp_path / "t"), "--lossy"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "t" / "frames.avi").is_file() and takes.Take(tmp_path / "t").info.format == "mjpg"


def test_refuses_a_non_empty_out_unless_forced(tmp_path, pngs):
    url, _ = pngs
    out = tmp_path / "t"
    assert blobcap_edge("record", "--camera", url, "--frames", "2", "--out", str(out)).returncode == 0
    again = blobcap_edge("record", "--camera", url, "--frames", "3", "--out", str(out))
    assert again.returncode == 1
    assert again.stderr.strip().splitlines() == [
        f"blobcap-edge: error: take {out}: directory is not empty; choose another output directory "
        f"or use --force to replace the take in it"]
    assert len(takes.Take(out)) == 2
    forced = blobcap_edge("record", "--camera", url, "--frames", "3", "--out", str(out), "--force")
    assert forced.returncode == 0, forced.stderr
    assert len(takes.Take(out)) == 3


@pytest.mark.parametrize("url, fragment", [
    ("replay:///no/such/take", "replay:///no/such/take: no such take"),
    ("nope://x", "unknown scheme nope://"),
    ("replay://x?speed=3", "unknown option 'speed'"),
    ("v4l2:///dev/video93", "v4l2:///dev/video93: no such device /dev/video93; run `blobcap-edge devices list`"),
    ("usb://1415:2001", "usb://1415:2001: no USB device 1415:2001"),
])
def test_a_bad_camera_is_one_line_and_exit_1(tmp_path, url, fragment):
    result = blobcap_edge("record", "--camera", url, "--frames", "1", "--out", str(tmp_path / "t"))
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blobcap-edge: error: ") and fragment in lines[0]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "t").exists()  # nothing written for a camera that did not open


def test_debug_shows_the_traceback(tmp_path):
    result = blobcap_edge("--debug", "record", "--camera", "replay:///no/such", "--out", str(tmp_path / "t"))
    assert result.returncode == 1 and "Traceback" in result.stderr


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT delivery to a child is POSIX")
def test_ctrl_c_stops_cleanly_with_a_valid_take(tmp_path):
    write_png_folder(tmp_path / "imgs", n=3)
    out = tmp_path / "t"
    proc = subprocess.Popen([sys.executable, "-c", "from edge.cli import main; main()", "record",
                             "--camera", f"replay://{tmp_path / 'imgs'}?loop=1&fps=50", "--out", str(out)],
                            stderr=subprocess.PIPE, text=True)
    csv = out / "timestamps.csv"   # some frames are on disk: recording (and its Ctrl-C handler) runs
    wait_until(lambda: proc.poll() is not None or (csv.exists() and len(csv.read_text().splitlines()) > 5),
               "the recorder to write 5 frames' timestamps")
    assert proc.poll() is None, proc.communicate()[1]
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "stopped by Ctrl-C after" in stderr and "is a valid take" in stderr and "Traceback" not in stderr
    take = takes.Take(out)
    assert take.info.closed and take.info.ended == "stopped" and take.info.frames == len(take) >= 5
    assert len(list(take.images())) == len(take)


def test_devices_list_prints_urls_that_parse(tmp_path, pngs, monkeypatch):
    url, _ = pngs
    assert runner.invoke(app, ["record", "-c", url, "-n", "2", "-o", str(tmp_path / "take1")]).exit_code == 0
    result = blobcap_edge("devices", "list", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines, result.stderr
    for line in lines:
        found_url, _, description = line.partition("  ")
        assert parse_camera_url(found_url) and description.strip()
    assert any(line.startswith("replay://take1 ") for line in lines)
    assert any(line.startswith("sim://") for line in lines)
    monkeypatch.chdir(tmp_path)  # replay URLs are relative to where devices list ran
    for line in lines:
        found_url = line.split("  ", 1)[0]
        if not found_url.startswith("v4l2://"):  # v4l2 needs hardware this machine may lack
            with open_camera(found_url) as cam:
                cam.read()
    assert "no usb:// devices found" in result.stderr  # the forms of what was not found, on stderr


def test_record_a_sim_camera_keeps_rig_and_truth(tmp_path):
    out = tmp_path / "take"
    result = runner.invoke(app, ["record", "--camera", "sim://?camera=0&rate=max", "--frames", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    take = takes.Take(out)
    assert (out / "rig.toml").is_file() and take.rig is not None and take.info.camera_index == 0
    assert take.info.truth and take.truth(2) is not None
    with open_camera(f"replay://{out}?rate=max") as cam:
        frame = cam.read()
        assert cam.rig is not None and frame.meta["truth"].camera == 0


def test_sim_record_replays_bit_exact(tmp_path):
    with open_camera("sim://?camera=0&rate=max") as sim:
        sent = [sim.read() for _ in range(3)]
    result = runner.invoke(app, ["record", "-c", "sim://?camera=0&rate=max", "-n", "3", "-o", str(tmp_path / "t")])
    assert result.exit_code == 0, result.output
    with open_camera(f"replay://{tmp_path / 't'}?rate=max") as cam:
        got = [cam.read() for _ in range(3)]
    # A fresh sim camera with the same URL renders the same frames (the simulator is deterministic).
    assert all(np.array_equal(a.image, b.image) for a, b in zip(got, sent))
    assert [f.seq for f in got] == [f.seq for f in sent]


def test_record_synced_to_a_host_stamps_every_frame_on_the_hosts_clock(tmp_path, monkeypatch):
    from hal import clocksync
    from host.receiver import Receiver

    # The bound the recorder's clock estimate stated when it stamped each frame (its ± is half
    # the best round trip: a loaded machine's is milliseconds, an idle one's tens of µs).
    stated: dict[int, int] = {}

    def to_host(self, t_local_ns):
        model = self.model()
        stated[int(t_local_ns)] = model.uncertainty_ns
        return model.to_host(t_local_ns)

    monkeypatch.setattr(clocksync.SyncClient, "to_host", to_host)
    with Receiver.open("udp://127.0.0.1:0", (0,)) as host:
        host.start()
        out = tmp_path / "take"
        result = runner.invoke(app, ["record", "-c", "sim://?camera=0&rate=max", "-n", "4", "-o", str(out),
                                     "--sync", f"udp://127.0.0.1:{host.address[1]}", "--camera-id", "0"])
        assert result.exit_code == 0, result.output
        assert host.stats().camera(0).sync_requests >= 2
    take = takes.Take(out)
    assert take.timeline == f"host:{host.host_clock_id:016x}"
    # One machine: the host's clock is this one, to the bound the estimate stated for each frame.
    assert take.t_host_ns is not None
    for t_capture, t_host in zip(take.t_capture_ns.tolist(), take.t_host_ns.tolist()):
        assert 0 <= stated[t_capture] and abs(t_host - t_capture) <= stated[t_capture], (t_host - t_capture, stated)


def test_record_synced_to_no_host_is_one_line_saying_what_to_start(tmp_path):

    result = runner.invoke(app, ["record", "-c", "sim://?camera=0&rate=max", "-n", "2", "-o", str(tmp_path / "t"),
                                 "--sync", f"udp://127.0.0.1:{free_udp_port()}"])
    assert result.exit_code == 1   # the app's error boundary (run_app) prints it as one line
    assert "no clock-sync reply in 5 s; start blobcap-host there first" in str(result.exception)

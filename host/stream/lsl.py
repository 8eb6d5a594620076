# SPDX-License-Identifier: MIT
"""The pose as a Lab Streaming Layer stream (pylsl), for labs that record every stream on one clock.

    with lsl_streaming("blobcap", fps=30.0, rig=rig) as sinks:   # [] when pylsl cannot load
        loop.run(..., sinks=[*sinks, ...])

The stream (what LabRecorder lists and records into an XDF file):

* name ``blobcap`` (configurable), type ``MoCap``, ``float32``, nominal rate the capture rate,
  source_id ``blobcap-<name>`` so a recorder finds the stream again after the host restarts;
* one sample per pose, 75 channels: ``blob_<b>_x``, ``_y``, ``_z`` for the six blobs
  (`hal.wire.BLOB_NAMES`), then ``joint_<j>_x``, ``_y``, ``_z`` for the 19 joints
  (`host.body.JOINT_NAMES`); metres, blobcap's world frame (right-handed, z up, floor z = 0);
  **NaN** where a blob was not fused this frame or the body not solved (a gap, never a zero);
* the sample's timestamp is the pose's **capture instant** on LSL's clock, not the instant it
  is sent: ``PoseFrame.t_capture_ns`` is this host's CLOCK_MONOTONIC (the edges' clocks mapped
  onto it, DESIGN.md §3); LSL's ``local_clock`` is the C++ steady clock, CLOCK_MONOTONIC on
  Linux too, but the offset between the two is measured when the stream opens (the tightest of
  a few bracketed reads) and added, so a platform where they differ still gets capture instants;
* metadata in the stream's ``desc`` (the XDF MoCap conventions): ``channels/channel`` with
  ``label``, ``marker`` (the blob or joint), ``type`` (PositionX/Y/Z) and ``unit`` (meters);
  ``setup/cameras/camera`` (name, position in metres) for each camera of the rig;
  ``acquisition`` (manufacturer blobcap, the frame's description) and ``reference``.

pylsl brings liblsl in its wheel on common platforms. Where it cannot load its library, the
stream is left out with one line saying why and what to install, and the rest of the host runs.
The outlet's ``push_sample`` never blocks (LSL buffers for each inlet, dropping the oldest
after ``max_buffered_s``); it runs on the sink's own thread (`host.sinks.BackgroundSink`) anyway.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES
from host.loop import PoseFrame
from host.sinks import BackgroundSink

__all__ = ["CHANNELS", "channel_labels", "sample_of", "load_pylsl", "clock_offset_s", "LslSink", "lsl_streaming",
           "STREAM_TYPE"]

logger = logging.getLogger("blobcap-host")

STREAM_TYPE = "MoCap"


def _channels() -> list[tuple[str, str, str]]:
    out = []
    for prefix, names in (("blob", BLOB_NAMES), ("joint", JOINT_NAMES)):
        for name in names:
            for axis in "xyz":
                out.append((f"{prefix}_{name}_{axis}", name, f"Position{axis.upper()}"))
    return out


CHANNELS: tuple[tuple[str, str, str], ...] = tuple(_channels())   # (label, marker, type), in sample order


def channel_labels() -> list[str]:
    """The 75 channel labels in sample order."""
    return [label for label, _, _ in CHANNELS]


def sample_of(pose: PoseFrame) -> np.ndarray:
    """One pose → its sample, float32 (75,): blobs then joints, metres; NaN for gaps."""
    out = np.full(len(CHANNELS), np.nan, dtype=np.float32)
    n_blob = 3 * len(BLOB_NAMES)
    valid = np.asarray(pose.fused.valid, dtype=bool)
    blobs = np.asarray(pose.blobs_m, dtype=np.float64).reshape(len(BLOB_NAMES), 3)
    out[:n_blob] = np.where(valid[:, None], blobs, np.nan).reshape(-1)
    if pose.ik is not None:
        out[n_blob:] = np.asarray(pose.ik.joints_m, dtype=np.float64).reshape(-1)
    return out


def load_pylsl(say: Callable[[str], None] | None = None) -> Any:
    """pylsl, or None with one line (through `say`, else the log) when it is not installed or
    cannot load liblsl on this platform."""
    try:
        import pylsl
        pylsl.local_clock()                   # loads liblsl: a missing library fails here
        return pylsl
    except ImportError:
        why = "pylsl is not installed: pip install 'blobcap[lsl]' (or pylsl)"
    except (RuntimeError, OSError) as exc:
        why = (f"pylsl cannot load liblsl on this platform ({exc}); install liblsl (github.com/sccn/liblsl "
               "releases) or set PYLSL_LIB to it")
    line = f"LSL stream left out: {why}; the rest runs"
    (say or logger.warning)(line)
    return None


_TINY_S = 5e-324          # the smallest positive double: not LSL's "now" (0.0)


def clock_offset_s(lsl_clock: Callable[[], float], monotonic_ns: Callable[[], int] = time.monotonic_ns,
                   reads: int = 9) -> float:
    """LSL's clock minus CLOCK_MONOTONIC, seconds: of `reads` bracketed reads (monotonic, LSL,
    monotonic), the one with the tightest bracket, its LSL reading against the bracket's middle."""
    best: tuple[int, float] | None = None
    for _ in range(reads):
        a = monotonic_ns()
        t = lsl_clock()
        b = monotonic_ns()
        if best is None or b - a < best[0]:
            best = (b - a, t - (a + b) / 2e9)
    assert best is not None
    return best[1]


class LslSink:
    """A pose writer pushing each pose to an LSL outlet (module docstring). `pylsl`: the module
    (`load_pylsl`). fps: the nominal rate. cameras: (name, position (3,) m) for the metadata."""

    def __init__(self, pylsl: Any, name: str = "blobcap", *, fps: float = 30.0,
                 cameras: tuple[tuple[str, np.ndarray], ...] = (), max_buffered_s: int = 360) -> None:
        if not name.strip():
            raise ValueError("the LSL stream needs a name")
        self.pylsl = pylsl
        self.name = name
        info = pylsl.StreamInfo(name, STREAM_TYPE, len(CHANNELS), float(fps), pylsl.cf_float32, f"blobcap-{name}")
        desc = info.desc()
        channels = desc.append_child("channels")
        for label, marker, kind in CHANNELS:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("marker", marker)
            ch.append_child_value("type", kind)
            ch.append_child_value("unit", "meters")
        setup = desc.append_child("setup").append_child("cameras")
        for cam_name, position in cameras:
            cam = setup.append_child("camera")
            cam.append_child_value("name", str(cam_name))
            for axis, v in zip("xyz", np.asarray(position, dtype=float).reshape(3)):
                cam.append_child_value(f"position_{axis}_m", repr(float(v)))
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "blobcap")
        acq.append_child_value("model", "marker-less colour-blob motion capture")
        ref = desc.append_child("reference")
        ref.append_child_value("frame", "world: right-handed, z up, metres, floor at z = 0")
        ref.append_child_value("timestamps", "capture instants")
        self.outlet = pylsl.StreamOutlet(info, 0, max_buffered_s)
        self.offset_s = clock_offset_s(pylsl.local_clock)
        self.pushed = 0

    def timestamp_s(self, pose: PoseFrame) -> float:
        """The pose's capture instant on LSL's clock, seconds. LSL reads a timestamp of 0.0 as
        "now": an instant of exactly 0 (a take's first frame, when the clocks' offset measures
        0.0) is sent as the smallest positive double instead, which is 0 to any reader."""
        t = pose.t_capture_ns / 1e9 + self.offset_s
        return t if t != 0.0 else _TINY_S

    def write(self, pose: PoseFrame) -> None:
        self.outlet.push_sample(sample_of(pose), self.timestamp_s(pose))
        self.pushed += 1

    def flush(self) -> None:
        """LSL sends as it goes."""

    def stats(self) -> dict[str, object]:
        outlet = self.outlet
        return {"pushed": self.pushed, "consumers": outlet is not None and bool(outlet.have_consumers())}

    def close(self) -> None:
        outlet, self.outlet = self.outlet, None
        if outlet is not None:
            del outlet                      # the outlet's destructor unregisters the stream


@contextlib.contextmanager
def lsl_streaming(name: str | None, *, fps: float, rig: Any = None, say: Callable[[str], None] | None = None,
                  pylsl: Any = None) -> Iterator[list[BackgroundSink]]:
    """The LSL sink while the block runs ([] without a name, or when pylsl cannot load: one line
    says so). rig: its cameras go into the metadata."""
    if not name:
        yield []
        return
    pylsl = pylsl or load_pylsl(say)
    if pylsl is None:
        yield []
        return
    cameras = () if rig is None else tuple((c.name, c.centre) for c in rig.cameras)
    sink = BackgroundSink(LslSink(pylsl, name, fps=fps, cameras=cameras), "LSL")
    try:
        yield [sink]
    finally:
        sink.close()

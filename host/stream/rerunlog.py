# SPDX-License-Identifier: MIT
"""The rig, the 2-D and 3-D blobs and the skeleton logged to Rerun (rerun-sdk), live to a viewer or
into an ``.rrd`` file, on the capture timeline.

    with rerun_logging("out.rrd", rig) as sinks:                       # or "rerun+http://127.0.0.1:9876/proxy"
        loop.run(..., sinks=[*sinks, ...])

What is logged (entity paths; blobcap's world frame, right-handed, z up, metres):

* static: ``world`` (its view coordinates: right-handed, z up); per camera ``world/cameras/<name>``,
  a `Transform3D` from the camera's frame to the world (translation = its centre, rotation
  Rᵀ), and under it ``.../image``, a `Pinhole` (K and the resolution, OpenCV's camera axes:
  x right, y down, z forward);
* per pose, at ``capture_time`` (the capture instant, seconds of the host's CLOCK_MONOTONIC) and
  ``pose`` (the pose index): ``world/blobs`` (`Points3D`, the blobs fused or tracked this frame,
  labelled, coloured by status), ``world/joints`` (`Points3D`, the 19 joints) and
  ``world/skeleton`` (`LineStrips3D`: the spine and head, each arm and each leg), and each
  camera's 2-D blobs in its image, ``world/cameras/<name>/image/blobs`` (`Points2D`, the ones
  it tracked), so the viewer shows every camera's view with the rays into the 3-D scene.

Live (a viewer URL) or to a file, the logging runs on the sink's thread
(`host.sinks.BackgroundSink`); rerun-sdk batches and sends on its own threads. A viewer that is
not running (``rerun`` starts it, listening on ``rerun+http://127.0.0.1:9876/proxy``) is not
reported by the SDK until the end: the run then ends with one warning line saying how many poses
were not shown, its summary and report intact. Without rerun-sdk installed the option says to
install it.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hal.errors import ConfigError
from hal.wire import BLOB_NAMES, Status
from host.body import JOINT_NAMES
from host.loop import PoseFrame
from host.sinks import BackgroundSink

__all__ = ["RerunWriter", "rerun_logging", "load_rerun", "SKELETON", "is_file_target", "DEFAULT_VIEWER"]

logger = logging.getLogger("blobcap-host")

DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"

_J = {name: i for i, name in enumerate(JOINT_NAMES)}
# The skeleton's polylines (joint indices): spine to head, then each arm and leg from its root.
SKELETON: tuple[tuple[int, ...], ...] = (
    (_J["torso"], _J["neck"], _J["head"]),
    (_J["left_shoulder"], _J["right_shoulder"]),
    (_J["left_hip"], _J["right_hip"]),
    *((_J[f"{side}_shoulder"], _J[f"{side}_elbow"], _J[f"{side}_wrist"], _J[f"{side}_hand"]) for side in ("left", "right")),
    *((_J[f"{side}_hip"], _J[f"{side}_knee"], _J[f"{side}_ankle"], _J[f"{side}_foot"]) for side in ("left", "right")),
)
_STATUS_RGB = {"fused": (76, 195, 138), "one_view": (224, 179, 65), "held": (139, 150, 165), "predicted": (90, 162, 255)}
_TRACKED = (Status.TRACKED, Status.REINITIALISED)


def is_file_target(target: str) -> bool:
    """A target naming a file (``*.rrd``) rather than a viewer's URL."""
    return not target.startswith(("rerun://", "rerun+http://", "rerun+https://", "http://", "https://")) \
        and target.lower().endswith(".rrd")


def load_rerun() -> Any:
    """rerun-sdk, or ConfigError saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise ConfigError("--rerun needs rerun-sdk: pip install 'blobcap[rerun]' (or rerun-sdk)") from None
    return rerun


class RerunWriter:
    """A pose writer logging to Rerun (module docstring). rr: the rerun module. target: an
    ``.rrd`` path or a viewer URL. rig: its cameras are logged once. name: the recording's
    application id."""

    def __init__(self, rr: Any, target: str, rig: Any = None, *, name: str = "blobcap",
                 flush_timeout_s: float = 5.0) -> None:
        self.rr = rr
        self.target = target
        self.flush_timeout_s = flush_timeout_s
        self.rec = rr.RecordingStream(name)
        try:
            if is_file_target(target):
                Path(target).parent.mkdir(parents=True, exist_ok=True)
                self.rec.save(str(target))
            else:
                _say_if_nobody_listens(target)
                self.rec.connect_grpc(target)
        except Exception as exc:  # noqa: BLE001 - the SDK's errors are its own classes
            raise ConfigError(f"--rerun {target}: cannot open it ({exc}); for a viewer start `rerun` first "
                              f"(it listens on {DEFAULT_VIEWER})") from None
        self.cameras = {int(i): cam for i, cam in enumerate(rig.cameras)} if rig is not None else {}
        self._log_static()
        self.logged = 0

    def _log_static(self) -> None:
        rr, rec = self.rr, self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for cam in self.cameras.values():
            path = f"world/cameras/{cam.name}"
            rec.log(path, rr.Transform3D(translation=np.asarray(cam.centre, dtype=float),
                                         mat3x3=np.asarray(cam.R, dtype=float).T), static=True)
            rec.log(f"{path}/image", rr.Pinhole(image_from_camera=np.asarray(cam.matrix, dtype=float),
                                                resolution=[int(cam.size[0]), int(cam.size[1])],
                                                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.4),
                    static=True)

    def write(self, pose: PoseFrame) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("capture_time", duration=pose.t_capture_ns / 1e9)
        rec.set_time("pose", sequence=int(pose.index))
        points = np.asarray(pose.blobs_m, dtype=float)
        track = pose.track
        shown = [b for b in range(len(BLOB_NAMES)) if np.isfinite(points[b]).all()
                 and (track is not None and track.names[b] != "none" or track is None and pose.fused.valid[b])]
        status = [track.names[b] if track is not None else "fused" for b in shown]
        rec.log("world/blobs", rr.Points3D(points[shown], radii=0.03, labels=[BLOB_NAMES[b] for b in shown],
                                           colors=[_STATUS_RGB.get(s, (200, 200, 200)) for s in status]))
        if pose.ik is not None:
            joints = np.asarray(pose.ik.joints_m, dtype=float)
            rec.log("world/joints", rr.Points3D(joints, radii=0.015))
            rec.log("world/skeleton", rr.LineStrips3D([joints[list(chain)] for chain in SKELETON], radii=0.01,
                                                      colors=(230, 230, 240)))
        else:
            rec.log("world/joints", rr.Clear(recursive=False))
            rec.log("world/skeleton", rr.Clear(recursive=False))
        for cid, packet in pose.packets.items():
            cam = self.cameras.get(int(cid))
            if cam is None:
                continue
            seen = [b for b in packet.blobs if b.status in _TRACKED]
            rec.log(f"world/cameras/{cam.name}/image/blobs",
                    rr.Points2D([[b.x_px, b.y_px] for b in seen] or np.zeros((0, 2)), radii=4.0,
                                labels=[BLOB_NAMES[b.id] for b in seen]))
        self.logged += 1

    def flush(self) -> None:
        """rerun-sdk sends on its own; nothing waits here."""

    def stats(self) -> dict[str, object]:
        return {"target": self.target, "logged": self.logged}

    def close(self) -> None:
        """Finish the file, or send what is left to the viewer. ConfigError when the file cannot
        be finished; a viewer that never answered is one warning line (the run is not lost for it)."""
        rec, self.rec = self.rec, None
        if rec is None:
            return
        try:
            # A file: wait for all of it. A viewer: at most flush_timeout_s (rerun-sdk would wait
            # for ever for one that is slow, and the run's end, Ctrl-C too, with it).
            rec.flush(**({} if is_file_target(self.target) else {"timeout_sec": self.flush_timeout_s}))
        except Exception as exc:  # noqa: BLE001 - the SDK's errors are its own classes
            if is_file_target(self.target):
                raise ConfigError(f"Rerun file {self.target}: cannot finish it ({exc})") from None
            logger.warning("rerun: the viewer at %s did not take the recording within %g s (%s); up to %d poses were "
                           "not shown: start `rerun` first (it listens on %s)", self.target, self.flush_timeout_s,
                           exc, self.logged, DEFAULT_VIEWER)
        finally:
            with contextlib.suppress(Exception):   # noqa: BLE001 - nothing more to tell the user
                rec.disconnect()


def _say_if_nobody_listens(url: str) -> None:
    """One warning line when nothing accepts connections at the viewer URL's address (rerun-sdk
    says nothing, waits 5 s in `connect_grpc` and again at the end, then drops what it held)."""
    import socket
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url.replace("rerun+", "", 1))
        address = (parts.hostname or "127.0.0.1", parts.port or 9876)
    except ValueError:
        return                                 # the SDK's own error will say what is wrong with it
    try:
        socket.create_connection(address, timeout=0.5).close()
    except OSError as exc:
        logger.warning("rerun: nothing listens at %s:%d (%s): start the viewer (`rerun`) first to see the run",
                       address[0], address[1], exc.strerror or exc)


@contextlib.contextmanager
def rerun_logging(target: str | None, rig: Any = None) -> Iterator[list[BackgroundSink]]:
    """The Rerun sink while the block runs ([] without a target); its file complete after it."""
    if not target:
        yield []
        return
    sink = BackgroundSink(RerunWriter(load_rerun(), target, rig), "Rerun")
    try:
        yield [sink]
    finally:
        sink.close()

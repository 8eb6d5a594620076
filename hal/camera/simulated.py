# SPDX-License-Identifier: MIT
"""``sim://`` cameras: one camera of the simulated studio (`hal.sim`), paced like real hardware.

    sim://?camera=0&motion=exercise            camera 0 of the default 4-camera arc
    sim://?camera=2&cameras=5&motion=kick      camera 2 of a 5-camera arc
    sim://?rig=studio.toml&camera=1&motion=walk
    sim://?motion=/data/14_14.bvh&seed=3&noise=4&flicker=0.05
    sim://?performer=off                       the empty room, for background models
    sim://?t0_ns=123456789000&rate=max         a shared start instant; no pacing (tests)
    sim://?camera=1&phase=0.4                  a free-running camera, 0.4 of a period late
    sim://?camera=2&phase=random&seed=3        a random phase, fixed by seed and camera
    sim://?camera=1&start=host                 the scene starts once every camera of the rig is ready

The options are declared once, in `hal.sim.world.SIM_SCHEME` (``blobcap-edge devices list``
prints examples; a bad option raises BadURL naming it).

Timing. Frame ``seq`` is captured at ``t0_ns + (seq + phase) / fps`` and shows the scene at that
instant, scene time ``(seq + phase) / fps`` (``phase`` 0 unless given: triggered cameras; a
fraction of the period for a free-running one). ``t0_ns`` defaults to the instant the camera is
opened, on this PC's CLOCK_MONOTONIC. Given, it is on the host's clock when the camera has an
edge's `hal.clocksync.SyncClient` for timeline, and each instant is mapped onto this PC's clock
through the clock sync, so edges on other PCs (other clocks) still show the same instant of the
performance; without a host it is this PC's clock. Processes given the same ``t0_ns`` agree on
every instant. With ``start=host`` the first `read()` asks the host where the scene starts (the
edge's `hal.clocksync.SyncClient.anchor`, timeline ``SIM_TIMELINE``) and waits for the answer:
the host sets it once every camera of its rig has asked, half a second ahead (`host.receiver`'s
`Timelines`), so edges that take different times to start (a loaded PC, a slow one) all show
the performance from its first frame; a fixed ``t0_ns`` guessed ahead makes the slow ones join
mid-motion. Without a host it starts when first read. With ``rate=realtime`` `read()` picks the next frame
whose instant has not passed (a late caller sees a gap in ``seq``, as when a real camera drops
frames), renders it in the half frame period before its instant ("exposure"), sleeps on the
injected clock until the instant and returns it stamped with that instant; latency measured downstream is then blobcap's, not the renderer's.
With ``rate=max`` it renders consecutive frames as fast as it can, stamped with the same
synthetic instants, without sleeping.

Each frame's ``meta`` holds ``"truth"`` (`hal.sim.truth.Truth`, with the label image) and
``"t_s"``; `truth_3d(t_s)` gives the 3-D truth at any instant without rendering; ``rig`` and
``camera_index`` say which calibrated camera this is.
"""

from __future__ import annotations

import logging
import threading

from hal.calibration import Rig
from hal.camera import CameraBase, Frame
from hal.clock import Clock, LocalTimeline, SystemClock, Timeline
from hal.errors import DeviceError
from hal.sim.truth import Truth3D
from hal.sim.world import (SIM_SCHEME, SimConfig, World, bad_url, capture_phase, first_seq_at_or_after,
                           frame_instant_ns)
from hal.url import DeviceURL, build, parse

logger = logging.getLogger(__name__)

SIM_TIMELINE = "sim:scene"
"""The timeline every ``start=host`` camera asks the host for: one scene, one start."""
LATE_NS = 1_000_000
"""A realtime frame rendered more than this after its capture instant is counted late."""


class SimCamera(CameraBase):
    """One camera of a simulated `World`."""

    SCHEME = SIM_SCHEME
    TIMELINE = True   # open_camera hands it the edge's timeline

    def __init__(self, world: World, camera: int = 0, *, rate: str = "realtime", t0_ns: int | None = None,
                 clock: Clock | None = None, url: str = "", phase: float = 0.0,
                 timeline: Timeline | None = None, start_on_host: bool = False) -> None:
        if rate not in ("realtime", "max"):
            raise ValueError(f"rate={rate!r} is not realtime or max")
        if start_on_host and t0_ns is not None:
            raise ValueError("give t0_ns or start=host, not both: the host's timeline decides the start instant")
        if not 0 <= camera < len(world.rig):
            raise ValueError(f"camera={camera} is not in the rig (0–{len(world.rig) - 1})")
        self.world = world
        self.camera = int(camera)
        self.rate = rate
        self.clock = clock or SystemClock()
        self.url = url or build("sim", camera=camera, rate=rate)
        self.renderer = world.renderer(self.camera)
        self.size = self.renderer.size
        self.fps = float(world.config.fps)
        if not 0.0 <= phase < 1.0:
            raise ValueError(f"phase={phase} is not in [0, 1)")
        self.phase = float(phase)
        self._phase_ns = round(self.phase * 1e9 / self.fps)
        self.timeline = timeline or LocalTimeline(self.clock)
        # A given start instant is the rig's (the host's clock, through the sync); an own one is ours.
        self.shared = (t0_ns is not None or start_on_host) and bool(getattr(self.timeline, "shared", False))
        self.t0_ns = int(self.clock.now_ns() if t0_ns is None else t0_ns)
        self._await_start = bool(start_on_host)   # t0_ns is the timeline's, asked on the first read
        self.paced = rate == "realtime"
        self._next_seq = 0
        self._lead_ns = int(0.5e9 / self.fps)
        self._stop = threading.Event()
        self.late_frames = 0
        """Realtime frames delivered more than LATE_NS after their instant (the machine could
        not render them in time): their latency includes the simulator's delay, not only blobcap's."""
        self.late_max_ns = 0
        self.delivered = 0

    @classmethod
    def open(cls, url: DeviceURL, clock: Clock, timeline: Timeline | None = None) -> "SimCamera":
        config = SimConfig.from_url(url)
        cam = url["camera"]
        phase = capture_phase(url["phase"], config.seed, cam, url.text)
        world = World(config)
        if cam >= len(world.rig):
            n = len(world.rig)
            raise bad_url(url.text, f"camera={cam} is not in the rig, which has {n} cameras (0–{n - 1})")
        if url["start"] == "host" and url["t0_ns"] is not None:
            raise bad_url(url.text, "give t0_ns or start=host, not both: with start=host the host's timeline "
                                    "decides the start instant")
        return cls(world, cam, rate=url["rate"], t0_ns=url["t0_ns"], clock=clock, url=url.text, phase=phase,
                   timeline=timeline, start_on_host=url["start"] == "host")

    @classmethod
    def from_url(cls, url: str, clock: Clock | None = None) -> "SimCamera":
        """Open from URL text (same as ``open_camera(url)`` but typed)."""
        return cls.open(parse(url, {"sim": SIM_SCHEME}, kind="camera"), clock or SystemClock())

    @classmethod
    def discover(cls) -> list[tuple[str, str]]:
        return [
            ("sim://?camera=0&motion=exercise", "simulated studio: camera 0 of 4, arms stretched left and right"),
            ("sim://?camera=1&motion=kick", "simulated studio: camera 1 of 4, front kicks with the right foot"),
            ("sim://?camera=2&motion=walk", "simulated studio: camera 2 of 4, walking in place"),
            ("sim://?camera=3&motion=idle", "simulated studio: camera 3 of 4, standing"),
            ("sim://?camera=0&performer=off", "simulated studio: camera 0, the empty room (background)"),
        ]

    # -- reading ------------------------------------------------------------------------------

    def shared_instant_ns(self, seq: int) -> int:
        """Capture instant of frame `seq` on the shared clock (the host's when synced), ns."""
        return frame_instant_ns(self.t0_ns, seq, self.fps) + self._phase_ns

    def instant_ns(self, seq: int) -> int:
        """Capture instant of frame `seq` on this process's CLOCK_MONOTONIC, ns."""
        t = self.shared_instant_ns(seq)
        return self.timeline.to_local(t) if self.shared else t

    def scene_time_s(self, seq: int) -> float:
        """The performance's time in frame `seq`: its capture instant after t0, s."""
        return (seq + self.phase) / self.fps

    def render(self, seq: int) -> Frame:
        """Frame `seq`, rendered now, without pacing (stamped with its capture instant)."""
        t_s = self.scene_time_s(seq)
        image, truth = self.renderer.render(self.world.solids(t_s), t_s, seq, board=self.world.board_at(t_s))
        return Frame(image=image, seq=seq, t_capture_ns=self.instant_ns(seq), meta={"truth": truth, "t_s": t_s})

    def read(self) -> Frame:
        if self._stop.is_set():
            raise DeviceError(f"{self.url}: camera is closed")
        if self._await_start:
            anchor = self.timeline.anchor(SIM_TIMELINE, 0, self._stop)
            if anchor is None:
                raise DeviceError(f"{self.url}: camera closed while waiting for the host to start the scene")
            self.t0_ns = anchor.live_host_ns(0)
            self._await_start = False
        seq = self._next_seq
        if self.rate == "realtime":
            now = self.clock.now_ns()
            now_shared = self.timeline.to_host(now) if self.shared else now
            seq = max(seq, first_seq_at_or_after(self.t0_ns + self._phase_ns, now_shared, self.fps))
            # Expose, then deliver: render in the half period before the instant, as a camera
            # integrates light before it hands the frame over. Rendering earlier would compete for
            # the CPU (and the GIL) with the caller's processing of the previous frame, and the
            # latency figures would measure the renderer instead of blobcap.
            if not self.clock.sleep_until(self.instant_ns(seq) - self._lead_ns, self._stop):
                raise DeviceError(f"{self.url}: camera closed while waiting for frame {seq}")
        frame = self.render(seq)
        self._next_seq = seq + 1
        if self.rate == "realtime":
            late_ns = self.clock.now_ns() - frame.t_capture_ns
            if late_ns > LATE_NS:
                self.late_frames += 1
                self.late_max_ns = max(self.late_max_ns, late_ns)
            elif not self.clock.sleep_until(frame.t_capture_ns, self._stop):
                raise DeviceError(f"{self.url}: camera closed while waiting for frame {seq}")
        self.delivered += 1
        return frame

    @property
    def rig(self) -> Rig:
        """The simulated rig this camera belongs to (what a take records as its calibration)."""
        return self.world.rig

    @property
    def camera_index(self) -> int:
        """This camera's index in `rig`."""
        return self.camera

    def truth_3d(self, t_s: float) -> Truth3D:
        """3-D ground truth at scene time `t_s`, without rendering."""
        return self.world.truth_3d(t_s)

    def close(self) -> None:
        if self.late_frames and not self._stop.is_set():
            logger.warning("%s: %d of %d frames were rendered late, up to %.1f ms after their capture instant "
                           "(the machine is busy): their latency includes the simulator's delay", self.url,
                           self.late_frames, self.delivered, self.late_max_ns / 1e6)
        self._stop.set()

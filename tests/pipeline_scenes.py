# SPDX-License-Identifier: MIT
"""Simulated takes run through the real edge 2DPM and into host fusion, without the network.

For the accuracy targets that are not timings: every camera of a simulated rig renders the same
take (`hal.sim`, deterministic), its own edge pipeline (background from the empty room, colours
learned from the simulator's masks of a standing performer, `edge.blobs.extract_blobs` at 320×240)
turns each frame into the BlobPacket the agent would send, and the host's `Pipeline` fuses the
group of one instant. The 3-D truth of every frame comes with it. Takes are cached per test
session (lru_cache: the test process's memo).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from edge.background import build_background
from edge.blobs import Perception, TrackerConfig, extract_blobs, resize_to
from edge.colour import label_samples, learn
from hal.calibration import arc_rig, view_deg
from hal.camera.simulated import SimCamera
from hal.url import build
from hal.wire import BlobPacket
from host.receiver import Group

PROCESSING = (320, 240)


@dataclass(frozen=True, eq=False)
class PacketTake:
    """groups: one receiver Group per instant (every camera's packet). truth_blobs_m: T×6×3;
    truth_joints_m: T×12×3 (hal.sim.truth.JOINT_NAMES)."""

    rig: object
    groups: list[Group]
    truth_blobs_m: np.ndarray
    truth_joints_m: np.ndarray


def _url(cameras: int, index: int, **options) -> str:
    return build("sim", camera=index, cameras=cameras, rate="max", t0_ns=0, **options)


def _perception(cameras: int, index: int) -> Perception:
    view = view_deg(arc_rig(cameras)[index])   # as the demo's edge configs set it
    bg_cam = SimCamera.from_url(_url(cameras, index, performer="off"))
    background = build_background([bg_cam.read().image for _ in range(20)])
    train = SimCamera.from_url(_url(cameras, index, motion="idle", seed=1000))
    samples: dict[str, list[np.ndarray]] = {}
    for _ in range(20):
        frame = train.read()
        for name, px in label_samples(frame.image, frame.meta["truth"].labels).items():
            samples.setdefault(name, []).append(px)
    return Perception.prepare(background, learn(samples), TrackerConfig(view_deg=view), PROCESSING, (640, 480))


@functools.lru_cache(maxsize=None)
def packet_take(cameras: int, motion: str, frames: int) -> PacketTake:
    rig = arc_rig(cameras)
    period_ns = round(1e9 / 30)
    per_camera: list[list[BlobPacket]] = []
    truth3d = None
    for c in range(cameras):
        cam = SimCamera.from_url(_url(cameras, c, motion=motion))
        perception, state, packets = _perception(cameras, c), None, []
        for k in range(frames):
            frame = cam.read()
            blobs, state = extract_blobs(resize_to(frame.image, PROCESSING), perception, state)
            t = k * period_ns
            packets.append(BlobPacket(camera_id=c, seq=k, counter=k, t_capture_ns=t, t_processed_ns=t, t_sent_ns=t,
                                      width=640, height=480, blobs=blobs))
        per_camera.append(packets)
        if truth3d is None:
            truth3d = cam.world.truth_3d_at(np.arange(frames) / 30.0)
    groups = [_group(k, k * period_ns, {c: per_camera[c][k] for c in range(cameras)}, cameras) for k in range(frames)]
    return PacketTake(rig, groups, truth3d[0], truth3d[1])


def _group(index: int, t_ns: int, packets: dict[int, BlobPacket], cameras: int) -> Group:
    """The receiver's group of one instant, every packet captured and received at t_ns (lockstep);
    complete when every camera is in it."""
    times = {c: t_ns for c in packets}
    complete = len(packets) == cameras
    return Group(index=index, t_ref_ns=t_ns, packets=packets, t_received_ns=times, t_capture_ns=times,
                 expected=tuple(range(cameras)), complete=complete, reason="complete" if complete else "deadline",
                 t_first_received_ns=t_ns, t_emitted_ns=t_ns)


@functools.lru_cache(maxsize=None)
def camera_packets(cameras: int, motion: str, frames: int, phase: str = "0", seed: int = 0
                   ) -> tuple[tuple[tuple[BlobPacket, ...], ...], object]:
    """Each camera's packets of a take whose cameras capture at their own ``phase`` (sim://'s
    option: "0" triggered, "random" free-running), stamped with their capture instants (t0 = 0),
    and the simulated world (for the truth at any instant)."""
    per_camera, world = [], None
    for c in range(cameras):
        cam = SimCamera.from_url(_url(cameras, c, motion=motion, phase=phase, seed=seed))
        perception, state, packets = _perception(cameras, c), None, []
        for k in range(frames):
            frame = cam.read()
            blobs, state = extract_blobs(resize_to(frame.image, PROCESSING), perception, state)
            t = frame.t_capture_ns
            packets.append(BlobPacket(camera_id=c, seq=k, counter=k, t_capture_ns=t, t_processed_ns=t, t_sent_ns=t,
                                      width=640, height=480, blobs=blobs))
        per_camera.append(tuple(packets))
        world = cam.world
    return tuple(per_camera), world


def grouped(per_camera, latency_ns: int = 4_000_000) -> list[Group]:
    """The packets through a real Assembler, arriving `latency_ns` (+0.2 ms per camera id) after
    their capture, in arrival order, with the deadlines polled as a live receiver would."""
    from host.receiver import Assembler

    asm = Assembler(range(len(per_camera)), round(1e9 / 30))
    arrivals = sorted((p.t_capture_ns + latency_ns + 200_000 * p.camera_id, p.camera_id, p)
                      for packets in per_camera for p in packets)
    groups: list[Group] = []
    for t, _, p in arrivals:
        while (nd := asm.next_deadline_ns()) is not None and nd <= t:
            groups += asm.poll(nd)
        groups += asm.push(p, t)
    return groups + asm.flush(arrivals[-1][0] + 1_000_000_000)


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """poses: the host's poses, frame by frame (None before any camera started); truth_blobs_m: T×6×3; views: (frame, camera,
    view_deg) as applied at the edges; renames: (frame, camera, hands, feet) as applied."""

    poses: list
    truth_blobs_m: np.ndarray
    views: list
    renames: list


def closed_loop(motion: str, frames: int, cameras: int = 4, feedback_from: int = 0, feedback=None,
                host=None, starts: tuple[int, ...] | None = None) -> ClosedLoop:
    """The live loop in lockstep, deterministically: every camera's edge pipeline (as
    `_perception` makes it) and the host's `Pipeline` frame by frame, the host's corrections
    (`host.feedback.EdgeFeedback`: renames, views) going back to the edges and applied before
    their next frame, as the agent applies what its clock-sync client kept
    (`hal.clocksync.SyncClient.take_correction`). feedback_from: the first frame whose pose is
    handed to the feedback (where the half-second view interval falls, as a live run's start
    does). starts: each camera's first frame (an edge that joins late, as on a loaded PC; the
    groups before it go without it). Not cached: each call runs the loop."""
    from edge.blobs import swap_names
    from hal import wire
    from hal.clocksync import merge_corrections
    from host.feedback import EdgeFeedback, FeedbackConfig
    from host.loop import Pipeline, PipelineConfig

    rig = arc_rig(cameras)
    period_ns = round(1e9 / 30)
    cams = [SimCamera.from_url(_url(cameras, c, motion=motion)) for c in range(cameras)]
    perceptions = [_perception(cameras, c) for c in range(cameras)]
    states: list = [None] * cameras
    pending: dict[int, wire.Correction] = {}

    def send(camera: int, data: bytes) -> bool:
        message = wire.decode_message(data)
        pending[camera] = message if camera not in pending else merge_corrections(pending[camera], message)
        return True

    pipeline = Pipeline(rig, host or PipelineConfig(compare=False))
    tell = EdgeFeedback(rig, send, lambda camera: 1, feedback or FeedbackConfig())
    poses, views, renames = [], [], []
    for k in range(frames):
        packets, t = {}, k * period_ns
        for c in range(cameras):
            frame = cams[c].read()
            if starts is not None and k < starts[c]:
                continue
            correction = pending.pop(c, None)
            if correction is not None:
                if states[c] is not None and (correction.swap_hands or correction.swap_feet):
                    states[c] = swap_names(states[c], correction.swap_hands, correction.swap_feet)
                    renames.append((k, c, correction.swap_hands, correction.swap_feet))
                if correction.view_deg is not None:
                    perceptions[c] = perceptions[c].with_view(correction.view_deg)
                    views.append((k, c, correction.view_deg))
            blobs, states[c] = extract_blobs(resize_to(frame.image, PROCESSING), perceptions[c], states[c])
            packets[c] = BlobPacket(camera_id=c, seq=k, counter=k, t_capture_ns=t, t_processed_ns=t, t_sent_ns=t,
                                    width=640, height=480, blobs=blobs)
        if not packets:             # a receiver emits no empty group
            poses.append(None)
            continue
        pose = pipeline.process(_group(k, t, packets, cameras), lambda: t)
        poses.append(pose)
        if k >= feedback_from:
            tell(pose)
    truth = cams[0].world.truth_3d_at(np.arange(frames) / 30.0)[0]
    for cam in cams:
        cam.close()
    return ClosedLoop(poses, truth, views, renames)

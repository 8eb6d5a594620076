# SPDX-License-Identifier: MIT
"""The host's real-time loop: groups of blob packets -> 3-D blobs -> body -> pose stream.

    pipeline = Pipeline(rig, PipelineConfig())
    with Receiver.open("udp://0.0.0.0:5005", camera_ids_of(rig), clock=clock) as receiver:
        stats = run(receiver, pipeline, clock=clock, stop=stop, sinks=[on_pose])

`Pipeline.process` is the step: one `host.receiver.Group` in, one `PoseFrame` out (fusion by the
configured estimator, the other estimators beside it on the same rays when asked, then the IK).
`run` only moves data: it takes the groups the receiver emits, processes them in capture order
and hands each pose to the sinks. Sinks must not block (the renderer, console and robot relay
take the latest pose through their own slots): fusion never waits on them.

Every pose carries the stage timestamps of DESIGN.md §5, host CLOCK_MONOTONIC ns (the edges'
stamps converted with their clock models): capture (the group's instant), processed and sent
(the latest among its packets: the slowest edge decides), received (its last packet's arrival),
fused, solved.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import numpy as np

from hal.calibration import Rig
from hal.clock import Clock
from hal.wire import BlobPacket
from host import heading as heading_mod
from host import identity, track3d
from host.align import AlignConfig, align_group
from host.body import BodyDims, Measurements
from host.fusion import (METHODS, Fused3D, FusionConfig, FusionState, RigCache, follow, found_blob, fuse_methods,
                         image_scale, observations, rays)
from host.feet import FeetConfig, foot_axis_of
from host.heading import HeadingConfig, HeadingState
from host.identity import IdentityConfig, Relabel
from host.ik import IKConfig, IKResult, solve
from host.feedback import Renames
from host.subject import ArmReach, HeadTorso, StatureCheck, SubjectConfig, adjust, arm_reach_m, scale_arms
from host.track3d import TrackConfig, TrackResult, TrackState
from host.receiver import Group, ReceiverConfig, ReceiverStats

logger = logging.getLogger(__name__)
_FUSED, _PREDICTED = int(track3d.Status.FUSED), int(track3d.Status.PREDICTED)


@dataclass(frozen=True)
class PipelineConfig:
    """How the host processes. fusion: the estimator that drives the body (and its thresholds).
    compare: also run every other estimator on the same rays, for side-by-side figures.
    subsets: extra camera subsets to fuse beside the full rig (e.g. ((1, 2),) reproduces the
    paper's 5.2 comparison live). height_m: the subject's height, for the body's segment
    lengths. body: the subject's own proportions where measured (`host.body.Measurements`), in
    place of the stature's. ik: the IK's free parameters. receiver: grouping. align: moving each view to its
    group's instant (free-running cameras, `host.align`). identity: the left/right labels of every
    view decided jointly (`host.identity`). track: per-blob 3-D tracking after fusion
    (`host.track3d`). heading: the body's facing from the blobs over time (`host.heading`), used
    by the IK. subject: where the subject's torso blob sits on the trunk, measured from the
    head–torso distance, and how far its arms reach (`host.subject`). feet: each ankle placed along
    its foot's direction, measured from the foot blob's shape (`host.feet`). renames: apply to the
    edges' packets the renames the host would tell them (`host.feedback.Renames`): for offline
    processing, whose edges ran before the host and could not be told; live edges are told
    instead. stats_interval_s: the status line."""

    fusion: FusionConfig = field(default_factory=lambda: FusionConfig(method="lsq"))
    compare: bool = True
    subsets: tuple[tuple[int, ...], ...] = ()
    height_m: float = 1.75
    body: Measurements = field(default_factory=Measurements)
    ik: IKConfig = field(default_factory=lambda: IKConfig(swivel="learned"))
    receiver: ReceiverConfig = field(default_factory=ReceiverConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    heading: HeadingConfig = field(default_factory=HeadingConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    feet: FeetConfig = field(default_factory=FeetConfig)
    renames: bool = False
    stats_interval_s: float = 5.0

    def __post_init__(self) -> None:
        if not 0.5 <= self.height_m <= 2.5:
            raise ValueError(f"height_m must be a human height in metres (0.5-2.5), not {self.height_m!r}")
        if not self.stats_interval_s > 0:
            raise ValueError(f"stats_interval_s must be > 0, not {self.stats_interval_s!r}")
        object.__setattr__(self, "subsets", tuple(tuple(int(c) for c in s) for s in self.subsets))


@dataclass(frozen=True, eq=False)
class PoseFrame:
    """One solved instant.

    index: pose number. seq: the frame sequence number of the group's first packet. cameras: the
    cameras in the group. fused: the driving estimator's 3-D blobs. alternatives: the other
    estimators' (by method name) and the camera subsets' ("cams 1,2"). ik: the body, None until
    every blob has been fused once. t_*_ns: the stage timestamps (module docstring). packets: the
    group's packets by camera id (frozen), so a display can show each camera's 2-D blobs (R, status).
    """

    index: int
    seq: int
    cameras: tuple[int, ...]
    complete: bool
    fused: Fused3D
    alternatives: dict[str, Fused3D]
    ik: IKResult | None
    t_capture_ns: int
    t_processed_ns: int
    t_sent_ns: int
    t_received_ns: int
    t_fused_ns: int
    t_solved_ns: int
    packets: Mapping[int, BlobPacket] = field(default_factory=lambda: MappingProxyType({}))
    track: TrackResult | None = None
    heading_rad: float = 0.0
    heading_known: bool = False
    relabel: Relabel | None = None

    @property
    def blobs_m(self) -> np.ndarray:
        """6×3 world metres (BLOB_NAMES order): the tracked blobs the body is solved from
        (fusion's own where tracking is off)."""
        return self.track.points_m if self.track is not None else self.fused.points_m

    @property
    def latency_ns(self) -> int:
        """Capture to solved."""
        return self.t_solved_ns - self.t_capture_ns

    def stages_ms(self) -> dict[str, float]:
        """Where the latency went: each stage's share, milliseconds."""
        t = [self.t_capture_ns, self.t_processed_ns, self.t_sent_ns, self.t_received_ns, self.t_fused_ns,
             self.t_solved_ns]
        names = ("edge", "send", "network", "fuse", "ik")
        return {n: (b - a) / 1e6 for n, a, b in zip(names, t, t[1:])}


def subset_name(cameras: Sequence[int]) -> str:
    return "cams " + ",".join(str(c) for c in cameras)


class Pipeline:
    """The host's processing step with its memory (fusion's held positions per estimator)."""

    def __init__(self, rig: Rig, config: PipelineConfig) -> None:
        self.rig = rig
        self.config = config
        self.cache = RigCache.of(rig)
        self.model_dims = config.body.apply(BodyDims.from_height(config.height_m))
        self.dims = self.model_dims
        self._head_torso = HeadTorso(config.subject, config.height_m)
        self._arm_reach = ArmReach(config.subject, arm_reach_m(self.model_dims))
        self._stature = StatureCheck(config.subject, config.height_m)
        self._feet: tuple | None = None                         # the last measured toe directions, held
        self._toes: list = [None, None]                         # each foot's last direction, for its sign
        self._torso: tuple[float, float] | None = None        # the last measured axis, held between
        # The torso axis's per-camera constants, once: rotations, centres, (fx, fy).
        self._axis_geometry = (self.cache.R, np.ascontiguousarray(self.cache.o.T), 1.0 / self.cache.invf2[:, 0, :])
        self.renames = Renames(rig) if config.renames else None
        for subset in config.subsets:
            bad = [c for c in subset if not 0 <= c < len(rig)]
            if bad or len(subset) < 2:
                raise ValueError(f"camera subset {subset} must name at least 2 of the rig's cameras 0-{len(rig) - 1}")
        self._methods = METHODS if config.compare else (config.fusion.method,)
        self._states: dict[str, FusionState] = {}
        self._subset_states: dict[tuple[int, ...], FusionState] = {}
        self._history: dict[int, tuple[BlobPacket, int]] = {}
        self._track = TrackState.initial()
        self._heading = HeadingState()
        self._index = 0

    def _shapes(self, group: Group, relabel: identity.Relabel, shared: np.ndarray | None, status: list,
                points_m: np.ndarray, torso: bool, feet: bool) -> tuple:
        """The torso's and the feet's 3-D spreads from their blobs' moments in the group's views
        (`host.heading.covariances_3d`, in one go), for those asked for and fused this frame: the
        torso's (`torso`), the feet's under the labels `relabel` gave them (`feet`; a view where
        the two feet touch, fusion's `shared`, is left out: neither has its own shape there).
        Moments are in the calibrated image's pixels, as `host.fusion.observations` rescales
        centroids. Returns (torso fit, left fit, right fit), each (fit, views) or None."""
        sizes = self.cache.sizes
        C = len(sizes)
        wanted = []
        if torso and status[5] == _FUSED:
            wanted.append((0, 5))
        if feet:
            wanted += [(1 + side, blob) for side, blob in enumerate((3, 4)) if status[blob] == _FUSED]
        if not wanted:
            return None, None, None
        renamed = relabel.any
        touch = shared[:, 3].tolist() if shared is not None else [False] * C
        # Flat lists, one array each at the end: per-element numpy writes cost more than the fit.
        moments = [[0.0] * (3 * C) for _ in wanted]
        seen = [[False] * C for _ in wanted]
        for cid, pkt in group.packets.items():
            if not 0 <= cid < C:
                continue
            scale = image_scale(pkt, sizes[cid])
            for row, (slot, blob) in enumerate(wanted):
                src = blob
                if slot:                      # a foot: the blob that carries its label now
                    if touch[cid]:
                        continue
                    src = relabel.source(cid, blob) if renamed else blob
                    if src is None:
                        continue
                b = found_blob(pkt.blobs, src)
                if b is None or b.sxx <= 0 or b.syy <= 0:
                    continue
                m, k = moments[row], 3 * cid
                if scale is None:
                    m[k], m[k + 1], m[k + 2] = b.sxx, b.sxy, b.syy
                else:
                    sx, sy = scale
                    m[k], m[k + 1], m[k + 2] = b.sxx * sx * sx, b.sxy * sx * sy, b.syy * sy * sy
                seen[row][cid] = True
        views = [sum(v) for v in seen]
        need = [3 if slot == 0 else self.config.feet.min_views for slot, _ in wanted]
        keep = [row for row in range(len(wanted)) if views[row] >= need[row]]
        out: list = [None, None, None]
        if keep:
            R, o, f = self._axis_geometry
            fits = heading_mod.covariances_3d(points_m[[wanted[row][1] for row in keep]],
                                              np.array([moments[row] for row in keep]).reshape(len(keep), C, 3),
                                              np.array([seen[row] for row in keep]), R, o, f)
            for row, fit in zip(keep, fits):
                out[wanted[row][0]] = (fit, views[row])
        return out[0], out[1], out[2]

    def _foot_axes(self, fits: tuple, heading_rad: float) -> tuple | None:
        """(left, right) toe directions (`host.feet.foot_axis_of`, None where not measured) from
        the feet's fits (`_shapes`); None when neither foot has one."""
        out: list = [None, None]
        for side, got in enumerate(fits):
            if got is not None:
                out[side] = foot_axis_of(got[0], got[1], heading_rad, self.config.feet, self._toes[side])
                if out[side] is not None:
                    self._toes[side] = out[side]
        return None if out[0] is None and out[1] is None else (out[0], out[1])

    def _remake_dims(self) -> None:
        """The model's dims with what has been measured on the subject so far."""
        dims = self.model_dims
        if self._head_torso.value_m is not None:
            dims = adjust(dims, self._head_torso.value_m)
        if self._arm_reach.value_m is not None:
            dims = scale_arms(dims, self._arm_reach.value_m)
        self.dims = dims

    def process(self, group: Group, now_ns: Callable[[], int]) -> PoseFrame:
        if self.renames is not None:
            group = self.renames.apply(group)
        captured = group
        group, self._history = align_group(group, self._history, self.config.receiver.period_ns, self.config.align)
        cfg = self.config
        obs = observations(self.cache, group)
        r = rays(self.cache, obs)
        results = fuse_methods(self.cache, r, self._states, self.config.fusion, self._methods)
        relabel = identity.Relabel.none(len(self.rig))
        predicted = None
        if cfg.identity.enabled:
            predicted = self._track.predict_lists(group.t_ref_ns, cfg.track.max_bridge_s) if cfg.track.enabled else None
            if identity.suspect(results[cfg.fusion.method][0], predicted, cfg.identity, r):
                facing = self._heading.heading_rad if cfg.heading.enabled else None
                facing = cfg.heading.initial_rad if facing is None else facing
                obs, relabel = identity.resolve(self.cache, obs, None if predicted is None else np.array(predicted),
                                                cfg.identity, r, facing)
                if relabel.any:   # fuse again under the names every view agrees on
                    r = rays(self.cache, obs)
                    results = fuse_methods(self.cache, r, self._states, self.config.fusion, self._methods)
        self._states = {m: st for m, (_, st) in results.items()}
        fused = results[self.config.fusion.method][0]
        alternatives = {m: f for m, (f, _) in results.items() if m != self.config.fusion.method}
        for subset in self.config.subsets:
            keep = np.zeros(len(self.rig), dtype=bool)
            keep[list(subset)] = True
            sub = replace(obs, reliability=np.where(keep[:, None], obs.reliability, 0.0))
            method = self.config.fusion.method
            previous = {method: self._subset_states[subset]} if subset in self._subset_states else None
            f, st = fuse_methods(self.cache, sub, previous, self.config.fusion, (method,))[method]
            self._subset_states[subset] = st
            alternatives[subset_name(subset)] = f
        tracked, self._track = track3d.update(self._track, fused, r, group.t_ref_ns, cfg.height_m, cfg.track, predicted)
        if cfg.track.enabled:
            # Fusion's "previous position" is where the body was, not fusion's own last point:
            # a ghost the tracking refused would otherwise win the next frame's tie (`follow`).
            method = self.config.fusion.method
            self._states[method] = follow(self._states[method], tracked.points_m)
        t_fused = now_ns()
        points = tracked.points_m
        status = tracked.status.tolist()                    # scalar code below: lists, once
        if cfg.heading.enabled or cfg.subject.enabled:
            listed = points.tolist()
        finite = bool(np.isfinite(points).all())
        torso_due = cfg.heading.enabled and cfg.heading.torso_weight > 0 and self._index % cfg.heading.torso_every == 0
        feet_due = cfg.feet.enabled and finite and self._index % cfg.feet.every == 0
        foot_fits = None
        if torso_due or feet_due:
            torso_fit, *foot_fits = self._shapes(group, relabel, obs.shared, status, points, torso_due, feet_due)
            if torso_due:
                self._torso = None if torso_fit is None else heading_mod.torso_axis_of(*torso_fit)
        if cfg.heading.enabled:
            good = [s <= _PREDICTED for s in status]
            torso = self._torso
            heading, self._heading = heading_mod.estimate(listed, good, self._heading, group.t_ref_ns, cfg.heading, torso)
        else:
            heading = cfg.heading.initial_rad
        if cfg.subject.enabled:
            fused_flags = [s == _FUSED for s in status]
            warning = self._stature.add(listed[0], fused_flags[0])
            if warning:
                logger.warning(warning)
            before = self._head_torso.value_m
            if self._head_torso.add(listed, fused_flags):
                self._remake_dims()
                if before is None:
                    h = cfg.height_m
                    logger.info("subject: torso blob %.3f m below the head (%.3f H; the model's %.3f H): shoulders and "
                                "hips placed from it", self._head_torso.value_m, self._head_torso.value_m / h,
                                (self.model_dims.neck_m + self.model_dims.head_m) / h)
        feet = None
        if cfg.feet.enabled and finite:
            if feet_due:
                self._feet = self._foot_axes(foot_fits, heading)
            feet = self._feet
        ik = solve(points, self.dims, cfg.ik, heading_rad=heading, feet_dirs=feet) if finite else None
        if ik is not None and cfg.subject.enabled and cfg.subject.arms and not cfg.body.arms and \
                self._arm_reach.add(listed, ik.joints_m[3:5].tolist(), fused_flags):
            kept_before = self.dims.upper_arm_m == self.model_dims.upper_arm_m
            self._remake_dims()      # from the next pose on: this one is solved
            a = self._arm_reach
            # A line when the arms first change and when they go back to the model's; a finer step is debug.
            log = logger.info if kept_before or a.value_m is None else logger.debug
            log("subject: the hands reach %.3f m from the shoulders (p%g; the model's arm %.3f m): %s",
                a.measured_m, cfg.subject.percentile, a.model_reach_m, "the model's arms kept" if a.value_m is None
                else f"arms scaled to {a.value_m:.3f} m")
        t_solved = now_ns()
        packets = group.packets.values()
        first = group.packets[group.cameras[0]]
        pose = PoseFrame(index=self._index, seq=first.seq, cameras=group.cameras, complete=group.complete,
                         fused=fused, alternatives=alternatives, ik=ik, t_capture_ns=group.t_ref_ns,
                         t_processed_ns=max(group.t_processed_ns.values()) if group.t_processed_ns
                         else max(p.t_processed_ns for p in packets),
                         t_sent_ns=max(group.t_sent_ns.values()) if group.t_sent_ns else max(p.t_sent_ns for p in packets),
                         t_received_ns=max(group.t_received_ns.values()), t_fused_ns=t_fused, t_solved_ns=t_solved,
                         packets=captured.packets, track=tracked, heading_rad=heading,
                         heading_known=self._heading.heading_rad is not None, relabel=relabel)
        self._index += 1
        if self.renames is not None:
            self.renames.feedback(pose)
        return pose


@dataclass
class LoopStats:
    poses: int = 0
    groups_incomplete: int = 0
    sink_errors: int = 0
    views: dict[int, int] = field(default_factory=dict)   # poses by how many cameras they were fused from


def run(receiver, pipeline: Pipeline, *, clock: Clock, poses: int | None = None, frames: int | None = None,
        until_end: bool = False, stop: threading.Event | None = None, until_ns: int | None = None,
        sinks: Sequence[Callable[[PoseFrame], None]] = (), status: Callable[[], str] | None = None,
        tick: Callable[[int], None] | None = None) -> LoopStats:
    """Receive, group, fuse, solve; hand each pose to `sinks`. Ends after `poses` poses; after
    the first `frames` frames (the poses whose capture instant lies within `frames` frame periods
    of the first pose's: a lost or split instant does not change where that is); once every
    camera has sent its end of stream (`until_end`, its last groups processed first); at
    `until_ns`; or when `stop` is set. A stats line is logged every `stats_interval_s`. `tick`,
    if given, is called with the time between receives (at least every 50 ms): a supervisor's
    hook (the demo restarts edges that died there); it must not block."""
    stats = LoopStats()
    stop = stop or threading.Event()
    interval_ns = round(pipeline.config.stats_interval_s * 1e9)
    period_ns = pipeline.config.receiver.period_ns
    next_stats = clock.now_ns() + interval_ns
    latencies: list[int] = []
    frames_end_ns: int | None = None
    while not stop.is_set():
        now = clock.now_ns()
        if until_ns is not None and now >= until_ns:
            break
        for group in receiver.next_groups(0.05):
            if frames is not None:
                if frames_end_ns is None:
                    frames_end_ns = group.t_ref_ns + frames * period_ns - period_ns // 2
                if group.t_ref_ns >= frames_end_ns:
                    stop.set()
                    break
            pose = pipeline.process(group, clock.now_ns)
            stats.poses += 1
            stats.groups_incomplete += not group.complete
            stats.views[len(group.packets)] = stats.views.get(len(group.packets), 0) + 1
            latencies.append(pose.latency_ns)
            for sink in sinks:
                try:
                    sink(pose)
                except Exception:  # noqa: BLE001 - a broken display must not stop the capture
                    stats.sink_errors += 1
                    logger.exception("pose sink %r failed", sink)
            if poses is not None and stats.poses >= poses:
                stop.set()
                break
        if tick is not None:
            tick(clock.now_ns())
        if until_end and not stop.is_set() and receiver.all_ended():
            logger.info("every camera's stream has ended")
            break
        now = clock.now_ns()
        if now >= next_stats:
            next_stats = now + interval_ns
            lat = np.array(latencies[-300:]) / 1e6 if latencies else np.array([np.nan])
            line = (f"{stats.poses} poses, latency p50 {np.median(lat):.1f} ms p99 {np.percentile(lat, 99):.1f} ms, "
                    f"{stats.groups_incomplete} incomplete groups")
            logger.info("%s; %s", line, status() if status else receiver.stats().summary())
    return stats


def run_summary(stats: LoopStats, latencies_ns: Sequence[int], rstats: ReceiverStats) -> dict:
    """The figures a run reports (`blobcap-host run --report`, `replay --report`): poses, latency
    capture → solved percentiles (ms) and the packet counts."""
    lat = np.array(latencies_ns) / 1e6 if len(latencies_ns) else np.array([np.nan])
    cams = rstats.cameras
    return {"poses": stats.poses, "latency_ms": {"p50": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                                                 "p99": float(np.percentile(lat, 99))},
            "packets": {"received": sum(c.received for c in cams), "lost": sum(c.lost for c in cams),
                        "malformed": rstats.malformed, "late": sum(c.late for c in cams),
                        "bad_time": sum(c.bad_time for c in cams), "auth_failed": dict(rstats.auth_failed),
                        "kernel_dropped": rstats.kernel_dropped,
                        "stale_epoch": sum(c.stale_epoch for c in cams)},
            "cameras": {str(c.camera_id): {"received": c.received, "lost": c.lost, "deaths": c.deaths,
                                           "restarts": c.restarts, "alive": c.alive} for c in cams},
            "views_per_pose": {str(k): v for k, v in sorted(stats.views.items())},
            "clock": clock_report(rstats)}


def clock_report(rstats: ReceiverStats) -> dict[str, dict]:
    """Per camera (by id, as a string for JSON): its clock sync as the host last heard it."""
    out = {}
    for c in rstats.cameras:
        m = c.clock
        out[str(c.camera_id)] = {"synced": m.synced, "offset_ns": int(c.offset_ns), "uncertainty_ns": int(m.uncertainty_ns),
                                 "rtt_ns": int(m.rtt_ns), "drift_ppm": float(m.drift_ppm), "samples": int(m.samples),
                                 "sync_requests": int(c.sync_requests), "ended": bool(c.ended)}
    return out

# SPDX-License-Identifier: MIT
"""A rig's calibration from takes recorded together: a board waved through the volume, and a
board lying on the floor.

    report = calibrate_takes(wave_takes, board, intrinsics, floor_takes=floor, floor_board=fb)
    report.rig.dump("rig.toml")

This is the loop around `hal.extrinsics`: it reads the takes (`hal.take`), finds the board in
their frames (`hal.intrinsics.detect`), groups frames of different cameras taken at one instant,
and calls the solver. Frames are grouped by their recorded instants: every frame of the take with
the most frames starts a group, and each other take contributes its nearest frame within half a
frame period. Cameras that are not triggered together capture up to half a period apart, and a
moving board moves between their instants: a camera's view is used only when the board, at the
speed it moved in that camera between its previous frame and this one, moved less than
`max_motion_px` in the time between the two instants (triggered cameras, and takes of one
simulator, are 0 ns apart and always pass). Recorded on several PCs, the takes must share one
timeline (`blobcap-edge record --sync`), or their instants are not comparable: refused.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from hal.calibration import CameraModel, Rig
from hal.errors import ConfigError
from hal.extrinsics import BoardView, RigSolution, SolvePolicy, board_pose, on_floor, solve_rig
from hal.intrinsics import Board, Detection, calibrate, detect
from hal.take import Take

__all__ = ["TakeBoards", "RigReport", "find_boards", "group_frames", "calibrate_takes"]

Progress = Callable[[str], None]


@dataclass(frozen=True, eq=False)
class TakeBoards:
    """The board found in one take: frame index → Detection, and the take's frame instants (ns)."""

    take: Take
    found: dict[int, Detection]
    times_ns: np.ndarray
    examined: int


@dataclass(frozen=True, eq=False)
class RigReport:
    """rig: the calibrated rig (floor world when a floor take was given). solution: the solver's
    figures. floor_rms_px: the floor board's corners' RMS, NaN without one. groups: frame groups
    examined; moving: views left out because the board moved between the cameras' instants."""

    rig: Rig
    solution: RigSolution
    floor_rms_px: float
    groups: int
    moving: int
    intrinsics_rms_px: tuple[float, ...]


def find_boards(takes: Sequence[Take], board: Board, *, every: int = 1, progress: Progress | None = None,
                stop: threading.Event | None = None) -> list[TakeBoards]:
    """Detect `board` in every `every`-th frame of each of `takes`, reading them side by side
    (any format: frames are read in order), so that `stop`, set, ends every take at the same
    frame and the instants found so far still pair up. `progress` gets a line every 30 frames."""
    found: list[dict[int, Detection]] = [{} for _ in takes]
    examined = 0
    longest = max(len(t) for t in takes)
    for i, images in enumerate(itertools.zip_longest(*(t.images() for t in takes))):
        if stop is not None and stop.is_set():
            break
        if i % every:
            continue
        examined += 1
        for j, image in enumerate(images):
            if image is not None:
                det = detect(image, board)
                if det is not None:
                    found[j][i] = det
        if progress is not None and (examined % 30 == 0 or i + every >= longest):
            counts = " ".join(str(len(f)) for f in found)
            progress(f"frame {i + 1}/{longest}: the board found in {counts} frames (per camera)")
    return [TakeBoards(t, f, t.recorded_ns.astype(np.int64), examined) for t, f in zip(takes, found)]


def group_frames(times_ns: Sequence[np.ndarray], period_ns: float) -> list[list[int]]:
    """Groups of frames taken at one instant: per group, one frame index per take (−1: none
    within half a period). The take with the most frames starts the groups."""
    ref = int(np.argmax([len(t) for t in times_ns]))
    groups = []
    for i, t in enumerate(times_ns[ref]):
        row = []
        for j, tj in enumerate(times_ns):
            if j == ref:
                row.append(i)
                continue
            k = int(np.searchsorted(tj, t))
            near = [m for m in (k - 1, k) if 0 <= m < len(tj)]
            best = min(near, key=lambda m: abs(int(tj[m]) - int(t))) if near else -1
            row.append(best if best >= 0 and abs(int(tj[best]) - int(t)) <= period_ns / 2 else -1)
        groups.append(row)
    return groups


def _motion_px(tb: TakeBoards, index: int, dt_ns: int) -> float:
    """How far (px) the board moved in this take's view during `dt_ns`, at the speed it had from
    the previous examined frame; 0 when dt is 0, inf when the speed is unknown."""
    if dt_ns == 0:
        return 0.0
    prev = [i for i in tb.found if i < index]
    if not prev:
        return math.inf
    p = max(prev)
    a, b = tb.found[p], tb.found[index]
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) == 0:
        return math.inf
    moved = np.linalg.norm(b.image_px[ib] - a.image_px[ia], axis=1).max()
    span = int(tb.times_ns[index]) - int(tb.times_ns[p])
    return float(moved * abs(dt_ns) / span) if span > 0 else math.inf


def _views(boards: Sequence[TakeBoards], max_motion_px: float) -> tuple[list[BoardView], int, int]:
    period = 1e9 / max(tb.take.fps for tb in boards)
    groups = group_frames([tb.times_ns for tb in boards], period)
    views, moving = [], 0
    for g, row in enumerate(groups):
        present = [(j, i) for j, i in enumerate(row) if i >= 0 and i in boards[j].found]
        if len(present) < 2:
            continue
        t_ref = int(np.median([int(boards[j].times_ns[i]) for j, i in present]))
        for j, i in present:
            if _motion_px(boards[j], i, int(boards[j].times_ns[i]) - t_ref) > max_motion_px:
                moving += 1
                continue
            d = boards[j].found[i]
            views.append(BoardView(j, g, d.ids, d.image_px.astype(np.float64), d.object_m.astype(np.float64)))
    return views, len(groups), moving


def _same_timeline(takes: Sequence[Take], what: str) -> None:
    lines = {t.timeline for t in takes}
    if len(lines) > 1:
        raise ConfigError(f"{what} takes were recorded on different clocks ({', '.join(sorted(lines))}); record them "
                          "on one PC, or with blobcap-edge record --sync udp://HOST:PORT so they share the host's")


def calibrate_takes(takes: Sequence[Take], board: Board, intrinsics: Sequence[CameraModel | None], *,
                    floor_takes: Sequence[Take] = (), floor_board: Board | None = None,
                    keep: Rig | None = None, moved: Sequence[int] = (), every: int = 1,
                    max_motion_px: float = 0.3, policy: SolvePolicy = SolvePolicy(),
                    progress: Progress | None = None, stop: threading.Event | None = None) -> RigReport:
    """The rig of the cameras that recorded `takes` (take i = camera i).

    intrinsics: per take, its camera's intrinsics, or None to calibrate them from that take's own
    views of the board. floor_takes: takes (any of the cameras, same order; fewer allowed) of the
    board lying still on the floor, which sets the world; without them the world is camera 0's
    frame (or, with `keep`, that rig's). keep, moved: a calibrated rig and the cameras in it that
    moved: the others keep their poses, and their world. `stop` set while the boards are being
    found: the rig is solved from the frames read so far.
    """
    if len(takes) < 2:
        raise ConfigError(f"{len(takes)} take given: a rig's extrinsics need takes from two or more cameras")
    if len(intrinsics) != len(takes):
        raise ValueError("one intrinsics entry per take")
    if keep is not None and len(keep) != len(takes):
        raise ConfigError(f"the rig to keep has {len(keep)} cameras and {len(takes)} takes were given: give one take "
                          "per camera of the rig, in its order")
    _same_timeline(takes, "the")
    boards = find_boards(takes, board, every=every, progress=progress, stop=stop)
    cams, int_rms = [], []
    for j, (tb, k) in enumerate(zip(boards, intrinsics)):
        if k is None:
            if keep is not None:
                k = keep[j]
            else:
                got = calibrate(_spread(list(tb.found.values()), 40), tb.take.size)
                k = CameraModel(name=f"cam_{j:02d}", size=tb.take.size, matrix=got.matrix, dist=got.dist)
                int_rms.append(got.rms_px)
                if progress is not None:
                    progress(f"camera {j}: intrinsics from {got.views} views of the take, RMS {got.rms_px:.3f} px")
        if tuple(k.size) != tuple(tb.take.size):
            raise ConfigError(f"camera {j}: its intrinsics are for {k.size[0]}x{k.size[1]} and the take "
                              f"{tb.take.path} is {tb.take.size[0]}x{tb.take.size[1]}; calibrate at the take's size")
        cams.append(k)
    views, n_groups, moving = _views(boards, max_motion_px)
    if progress is not None:
        progress(f"{len(views)} views in {n_groups} instants ({moving} left out: the board moved between the "
                 f"cameras' instants); solving")
    fixed: list[int] = []
    if keep is not None:
        cams = [replace(c, rvec=keep[j].rvec, tvec=keep[j].tvec) for j, c in enumerate(cams)]
        fixed = [j for j in range(len(cams)) if j not in set(moved)]
    try:
        solution = solve_rig(cams, views, fixed=fixed, board=board, policy=policy)
    except ConfigError as exc:
        if moving:      # the likeliest cause: free-running cameras and a board that never stood still
            raise ConfigError(f"{exc}; {moving} views were left out because the board moved more than "
                              f"{max_motion_px:g} px between the cameras' capture instants (free-running cameras): "
                              f"hold the board still for a moment at each pose") from None
        raise
    solved = list(solution.cameras)
    floor_rms = math.nan
    if floor_takes:
        _same_timeline(floor_takes, "the floor")
        fb = floor_board or board
        fviews = []
        every_floor = max(1, max(len(t) for t in floor_takes) // 30)   # it lies still: 30 frames average the noise
        for j, found in enumerate(find_boards(floor_takes, fb, every=every_floor)):
            for i, d in found.found.items():
                fviews.append(BoardView(j, i, d.ids, d.image_px.astype(np.float64), d.object_m.astype(np.float64)))
        rvec, tvec, floor_rms = board_pose(solved, fviews, policy)
        solved = on_floor(solved, rvec, tvec, fb)
    metadata = {"calibrated_by": "blobcap-host calibrate rig", "board": board.text,
                "rms_px": round(solution.rms_px, 4)}
    if floor_takes:
        metadata["floor_rms_px"] = round(floor_rms, 4)
    names = [c.name for c in solved]
    if len(set(names)) < len(names):
        solved = [replace(c, name=f"cam_{j:02d}") for j, c in enumerate(solved)]
    rig = Rig.of(solved, **metadata)
    return RigReport(rig, solution, floor_rms, n_groups, moving, tuple(int_rms))


def _spread(views: list[Detection], n: int) -> list[Detection]:
    """At most `n` views, evenly through the take (consecutive frames of a waved board are near
    copies: a calibration of all of them is slower and no better)."""
    if len(views) <= n:
        return views
    idx = np.linspace(0, len(views) - 1, n).round().astype(int)
    return [views[i] for i in idx]

# SPDX-License-Identifier: MIT
"""The rig's extrinsics from views of a board that several cameras see at once, and its world
from a board lying on the floor.

    views = [BoardView(camera=c, frame=f, ids=..., image_px=..., object_m=...), ...]
    solved = solve_rig(intrinsics, views)                 # camera 0's frame is the world
    floor = board_pose(solved.cameras, floor_views)       # the board on the floor, that frame
    rig = Rig.of(on_floor(solved.cameras, floor, board))  # z up, origin at the board's centre

Every function here is a function of its inputs (no clock, no camera, no file).

* `view_pose`: one camera's view of the board → the board's pose in that camera (IPPE, the
  planar PnP solution, refined by Levenberg–Marquardt), with the view's own reprojection RMS; a
  view the board's geometry cannot explain (a misdetection) is left out.
* `solve_rig`: initial camera poses by chaining, along the cameras that share the most frames,
  the relative poses those frames give (each camera's estimate is the medoid of its candidates,
  so one bad frame cannot pull it), then a bundle adjustment: Levenberg–Marquardt over every
  free camera's pose (6) and every frame's board pose (6), minimising the corners' reprojection
  error in pixels with a Huber loss, solved through the Schur complement on the board poses
  (their blocks are independent, so the system to factor is 6 × cameras wide however many frames
  there are). Derivatives are analytic: `cv2.projectPoints` gives the pixel's with respect to
  the board→camera pose, `cv2.composeRT` that pose's with respect to the camera's and the
  board's. Cameras named in `fixed` keep their poses (recalibrating one moved camera keeps the
  others and their world); without any, camera 0 is the reference. Intrinsics are not changed:
  they come from each camera's own calibration (`hal.intrinsics`), where the board fills the
  image and the distortion is well determined.
* `board_pose`: the board's pose from calibrated cameras (the same adjustment, cameras fixed).
* `on_floor`: the cameras re-expressed in the world of a board lying on the floor: origin at the
  board's centre, x along its columns, z up (out of the printed face), y = z × x; metres.

Only a ChArUco board can be used across cameras: its corners carry ids. A chessboard's corners
are ordered by each view's detector, which numbers them from either end depending on where the
camera stands (checked on the simulator: 180° off in 6 of 41 views), so two cameras may disagree
about which corner is which; `solve_rig` refuses a chessboard with one line saying so.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from hal.calibration import CameraModel
from hal.errors import ConfigError
from hal.intrinsics import Board

__all__ = ["BoardView", "SolvePolicy", "RigSolution", "view_pose", "solve_rig", "board_pose", "on_floor",
           "floor_transform", "reframe", "in_frame_of", "pose_difference"]


@dataclass(frozen=True, eq=False)
class BoardView:
    """One camera's detection of the board in one frame (a set of images taken at one instant).
    camera: index into the cameras; frame: the frame's number; ids N corner ids; image_px N×2
    distorted pixels; object_m N×3 board coordinates (m, z = 0)."""

    camera: int
    frame: int
    ids: np.ndarray
    image_px: np.ndarray
    object_m: np.ndarray


@dataclass(frozen=True)
class SolvePolicy:
    """min_corners: fewer corners in a view and it is not used (its pose is poorly determined).
    max_view_rms_px: a view whose own best pose leaves more than this is a misdetection.
    huber_px: the loss is quadratic up to this residual, linear beyond (a corner the detector
    misplaced weighs like a few pixels, not like its square). outlier_px: after a first
    adjustment, views whose RMS is above this are dropped and the rig solved again.
    iterations: Levenberg–Marquardt iterations at most."""

    min_corners: int = 6
    max_view_rms_px: float = 2.0
    huber_px: float = 1.0
    outlier_px: float = 3.0
    iterations: int = 60


@dataclass(frozen=True, eq=False)
class RigSolution:
    """cameras: the input cameras with their solved poses (world → camera). boards: frame →
    (rvec, tvec) board → world. per_camera_rms_px / per_camera_views: each camera's corners'
    RMS reprojection error and views used. rms_px: over all corners. dropped: views left out
    (too few corners, misdetections, outliers), frames: frames used."""

    cameras: tuple[CameraModel, ...]
    boards: dict[int, tuple[np.ndarray, np.ndarray]]
    per_camera_rms_px: np.ndarray
    per_camera_views: np.ndarray
    rms_px: float
    dropped: int
    frames: int


# -- one view ---------------------------------------------------------------------------------

def view_pose(camera: CameraModel, view: BoardView) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The board → camera pose (rvec, tvec) of one view and its reprojection RMS (px), or None
    when PnP finds no pose."""
    obj = np.ascontiguousarray(view.object_m, np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(view.image_px, np.float64).reshape(-1, 2)
    if len(obj) < 4:
        return None
    try:
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, camera.matrix, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return None
    if not n:
        return None
    best = int(np.argmin(np.asarray(errs).ravel()))
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.matrix, camera.dist, rvecs[best].copy(), tvecs[best].copy())
    rvec, tvec = rvec.reshape(3), tvec.reshape(3)
    if (obj @ cv2.Rodrigues(rvec)[0].T + tvec)[:, 2].min() <= 0:
        return None
    return rvec, tvec, float(np.sqrt(np.mean(_sq_px(camera, view, rvec, tvec))))


def _sq_px(camera: CameraModel, view: BoardView, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """N squared reprojection errors (px²) of a view's corners for a board → camera pose."""
    px, _ = cv2.projectPoints(np.asarray(view.object_m, np.float64), rvec, tvec, camera.matrix, camera.dist)
    return np.sum((px.reshape(-1, 2) - view.image_px) ** 2, axis=1)


# -- poses as 4×4 ------------------------------------------------------------------------------

def _T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def _rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(T[:3, :3])[0].reshape(3), T[:3, 3].copy()


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _medoid(candidates: Sequence[np.ndarray], scale_m: float) -> np.ndarray:
    """The candidate pose nearest the others (rotation in degrees plus translation in units of
    `scale_m`, summed): a robust average that a few wrong frames cannot move."""
    if len(candidates) == 1:
        return candidates[0]
    cost = [sum(_angle_deg(a[:3, :3], b[:3, :3]) + np.linalg.norm(a[:3, 3] - b[:3, 3]) / scale_m
                for b in candidates) for a in candidates]
    return candidates[int(np.argmin(cost))]


# -- the rig ----------------------------------------------------------------------------------

def solve_rig(cameras: Sequence[CameraModel], views: Sequence[BoardView], *, fixed: Collection[int] = (),
              board: Board | None = None, policy: SolvePolicy = SolvePolicy()) -> RigSolution:
    """Solve the poses of `cameras` (their intrinsics used as they are) from `views`.

    fixed: cameras whose poses (as given) are kept; empty: camera 0 is the reference (identity).
    board: refused if a chessboard (see the module's docstring). ConfigError names the camera
    that cannot be placed and what to do.
    """
    if board is not None and board.kind != "charuco":
        raise ConfigError(f"board {board.kind}:{board.cols}x{board.rows}: a rig's extrinsics need a ChArUco board "
                          "(its corners carry ids; a chessboard's are numbered from either end depending on the "
                          "view); e.g. --board charuco:5x7:0.15:0.11")
    n = len(cameras)
    fixed = set(int(c) for c in fixed)
    if any(not 0 <= c < n for c in fixed):
        raise ValueError(f"fixed cameras {sorted(fixed)} are not all among the {n} cameras")
    scale = _board_scale(views)
    poses, dropped = _single_views(cameras, views, policy)
    known: dict[int, np.ndarray] = {c: _T(cameras[c].rvec, cameras[c].tvec) for c in fixed}
    if not known:
        if not any(p[0] == 0 for p in poses):
            raise ConfigError(f"camera {cameras[0].name!r} (the reference) has no usable view of the board; "
                              "wave the board where it sees it")
        known[0] = np.eye(4)
    _chain(cameras, poses, known, scale)
    cams = {c: T for c, T in known.items()}
    boards = _initial_boards(poses, cams)
    # Frames seen by one camera say nothing about where the cameras are: left out.
    count = _frame_counts(poses)
    use = [(c, f, v) for (c, f), v in poses.items() if count[f] >= 2 and f in boards]
    dropped += len(poses) - len(use)
    free = [c for c in range(n) if c not in fixed and not (not fixed and c == 0)]
    cams, boards = _adjust(cameras, use, cams, boards, free, policy)
    # One more pass without the views the first one could not fit (a swapped id, a reflection).
    errs = {(c, f): _view_rms(cameras[c], cams[c], boards[f], v) for c, f, v in use}
    keep = [(c, f, v) for c, f, v in use if errs[(c, f)] <= policy.outlier_px]
    if len(keep) < len(use):
        dropped += len(use) - len(keep)
        count = _frame_counts({(c, f): v for c, f, v in keep})
        keep = [(c, f, v) for c, f, v in keep if count[f] >= 2]
        boards = {f: T for f, T in boards.items() if count.get(f, 0) >= 2}
        cams, boards = _adjust(cameras, keep, cams, boards, free, policy)
        use = keep
    return _solution(cameras, use, cams, boards, dropped, fixed)


def board_pose(cameras: Sequence[CameraModel], views: Sequence[BoardView],
               policy: SolvePolicy = SolvePolicy()) -> tuple[np.ndarray, np.ndarray, float]:
    """The board → world pose (rvec, tvec) of a board that stood still while `views` were taken
    (any cameras, any frames: all are one pose), seen by calibrated `cameras`, with the corners'
    RMS (px). ConfigError when no camera has a usable view."""
    one = [replace(v, frame=0) for v in views]
    poses, _ = _single_views(cameras, one, policy)
    if not poses:
        raise ConfigError("no camera has a usable view of the floor board (at least "
                          f"{policy.min_corners} corners): use a larger board, or raise it into view")
    cams = {c: _T(cameras[c].rvec, cameras[c].tvec) for c in range(len(cameras))}
    boards = _initial_boards(poses, cams)
    use = [(c, f, v) for (c, f), v in poses.items()]
    cams, boards = _adjust(cameras, use, cams, boards, [], policy)
    sol = _solution(cameras, use, cams, boards, 0)
    rvec, tvec = _rt(boards[0])
    return rvec, tvec, sol.rms_px


def floor_transform(board_rvec: np.ndarray, board_tvec: np.ndarray, board: Board) -> np.ndarray:
    """4×4 old world → floor world, for a board lying on the floor at pose (board → old world):
    origin at the board's centre, x along its columns, z out of its printed face (up), y = z × x."""
    centre = board.object_points().astype(np.float64).mean(axis=0)
    F = np.diag([1.0, -1.0, -1.0])            # board x, −y, −z: the printed face looks along −z_board
    Tb = _T(board_rvec, board_tvec)
    out = np.eye(4)
    out[:3, :3] = F @ Tb[:3, :3].T
    out[:3, 3] = -F @ (Tb[:3, :3].T @ Tb[:3, 3] + centre)
    return out


def on_floor(cameras: Sequence[CameraModel], board_rvec: np.ndarray, board_tvec: np.ndarray,
             board: Board) -> list[CameraModel]:
    """`cameras` re-expressed in the floor world of a board at (board_rvec, board_tvec).
    ConfigError when most cameras would stand below the floor (the board was read from beneath)."""
    out = reframe(cameras, _inv(floor_transform(board_rvec, board_tvec, board)))
    heights = np.array([c.centre[2] for c in out])
    if np.median(heights) < 0:
        raise ConfigError("the floor board puts the cameras below the floor: it must lie printed face up")
    return out


def reframe(cameras: Sequence[CameraModel], new_to_old: np.ndarray) -> list[CameraModel]:
    """`cameras` re-expressed in another world: `new_to_old` (4×4) takes a point of the new
    world to the old one (the cameras' poses are world → camera)."""
    out = []
    for cam in cameras:
        rvec, tvec = _rt(_T(cam.rvec, cam.tvec) @ new_to_old)
        out.append(replace(cam, rvec=rvec, tvec=tvec))
    return out


def in_frame_of(cameras: Sequence[CameraModel], reference: int) -> list[CameraModel]:
    """`cameras` with camera `reference`'s own frame as the world (its pose the identity): how a
    rig solved without a floor is expressed, so two rigs can be compared camera by camera."""
    return reframe(cameras, _inv(_T(cameras[reference].rvec, cameras[reference].tvec)))


def pose_difference(a: CameraModel, b: CameraModel) -> tuple[float, float]:
    """(camera centre distance mm, rotation angle °) between two cameras' poses."""
    return (float(np.linalg.norm(a.centre - b.centre) * 1000.0), _angle_deg(a.R, b.R))


# -- steps ------------------------------------------------------------------------------------

def _board_scale(views: Sequence[BoardView]) -> float:
    spans = [np.ptp(np.asarray(v.object_m)[:, :2], axis=0).max() for v in views if len(v.object_m) >= 2]
    return float(np.median(spans)) if spans else 0.1


def _single_views(cameras: Sequence[CameraModel], views: Sequence[BoardView], policy: SolvePolicy
                  ) -> tuple[dict[tuple[int, int], tuple[BoardView, np.ndarray]], int]:
    """(camera, frame) → (view, board → camera 4×4) for the views good enough to use; dropped count."""
    out: dict[tuple[int, int], tuple[BoardView, np.ndarray]] = {}
    dropped = 0
    for v in views:
        if not 0 <= v.camera < len(cameras):
            raise ValueError(f"view of camera {v.camera}: there are {len(cameras)} cameras")
        if len(v.ids) < policy.min_corners:
            dropped += 1
            continue
        got = view_pose(cameras[v.camera], v)
        if got is None or got[2] > policy.max_view_rms_px:
            dropped += 1
            continue
        out[(v.camera, v.frame)] = (v, _T(got[0], got[1]))
    return out, dropped


def _frame_counts(poses) -> dict[int, int]:
    count: dict[int, int] = {}
    for (_c, f) in poses:
        count[f] = count.get(f, 0) + 1
    return count


def _chain(cameras, poses, known: dict[int, np.ndarray], scale: float) -> None:
    """Place the cameras not yet in `known` (world → camera 4×4), most-shared first."""
    by_frame: dict[int, dict[int, np.ndarray]] = {}
    for (c, f), (_v, T) in poses.items():
        by_frame.setdefault(f, {})[c] = T
    todo = set(range(len(cameras))) - set(known)
    while todo:
        best, cands = None, []
        for u in sorted(todo):
            cu = []
            for seen in by_frame.values():
                if u not in seen:
                    continue
                for k in seen:
                    if k in known:
                        # world → u = (board → u) · (board → k)⁻¹ · (world → k)
                        cu.append(seen[u] @ _inv(seen[k]) @ known[k])
            if len(cu) > len(cands):
                best, cands = u, cu
        if best is None:
            names = ", ".join(repr(cameras[u].name) for u in sorted(todo))
            raise ConfigError(f"camera {names} never saw the board in the same frame as a placed camera: wave the "
                              "board where it and a neighbour both see it")
        known[best] = _medoid(cands, scale)
        todo.discard(best)


def _initial_boards(poses, cams: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """frame → board → world 4×4, from the view of that frame with the most corners."""
    best: dict[int, tuple[int, np.ndarray]] = {}
    for (c, f), (v, T) in poses.items():
        if c in cams and (f not in best or len(v.ids) > best[f][0]):
            best[f] = (len(v.ids), _inv(cams[c]) @ T)
    return {f: T for f, (_n, T) in best.items()}


def _view_rms(camera: CameraModel, T_cam: np.ndarray, T_board: np.ndarray, pv) -> float:
    return float(np.sqrt(np.mean(_sq_px(camera, pv[0], *_rt(T_cam @ T_board)))))


def _residuals(camera: CameraModel, rc, tc, rb, tb, v: BoardView, jac: bool):
    """Residuals (2N) of one view, and (when jac) their derivatives w.r.t. the board's pose
    (2N×6: rvec, tvec) and the camera's (2N×6)."""
    r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(rb, tb, rc, tc)
    px, J = cv2.projectPoints(np.asarray(v.object_m, np.float64), r3, t3, camera.matrix, camera.dist)
    e = (px.reshape(-1, 2) - v.image_px).reshape(-1)
    if not jac:
        return e, None, None
    Jp = J[:, :6]
    D1 = np.block([[dr3dr1, dr3dt1], [dt3dr1, dt3dt1]])
    D2 = np.block([[dr3dr2, dr3dt2], [dt3dr2, dt3dt2]])
    return e, Jp @ D1, Jp @ D2


def _huber(e: np.ndarray, k: float) -> tuple[float, np.ndarray]:
    """(cost, per-residual weights) of the Huber loss over corner residuals (pairs of e)."""
    r = np.sqrt(e[0::2] ** 2 + e[1::2] ** 2)
    w = np.where(r <= k, 1.0, k / np.maximum(r, 1e-12))
    cost = np.where(r <= k, 0.5 * r ** 2, k * (r - 0.5 * k)).sum()
    return float(cost), np.repeat(w, 2)


def _adjust(cameras, use, cams: dict[int, np.ndarray], boards: dict[int, np.ndarray], free: Sequence[int],
            policy: SolvePolicy) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """Levenberg–Marquardt over the free cameras' and all boards' poses (Schur complement)."""
    cam_p = {c: [*_rt(T)] for c, T in cams.items()}
    board_p = {f: [*_rt(T)] for f, T in boards.items()}
    col = {c: i for i, c in enumerate(free)}
    nc = 6 * len(free)

    def cost_of(cp, bp) -> float:
        total = 0.0
        for c, f, pv in use:
            e, _, _ = _residuals(cameras[c], cp[c][0], cp[c][1], bp[f][0], bp[f][1], pv[0], False)
            total += _huber(e, policy.huber_px)[0]
        return total

    lam = 1e-3
    cost = cost_of(cam_p, board_p)
    for _ in range(policy.iterations):
        U = np.zeros((nc, nc))
        gc = np.zeros(nc)
        V: dict[int, np.ndarray] = {f: np.zeros((6, 6)) for f in board_p}
        gb: dict[int, np.ndarray] = {f: np.zeros(6) for f in board_p}
        Wcf: dict[tuple[int, int], np.ndarray] = {}
        for c, f, pv in use:
            e, Jb, Jc = _residuals(cameras[c], cam_p[c][0], cam_p[c][1], board_p[f][0], board_p[f][1], pv[0], True)
            _, w = _huber(e, policy.huber_px)
            JbW = Jb.T * w
            V[f] += JbW @ Jb
            gb[f] += JbW @ e
            if c in col:
                i = 6 * col[c]
                JcW = Jc.T * w
                U[i:i + 6, i:i + 6] += JcW @ Jc
                gc[i:i + 6] += JcW @ e
                Wcf[(c, f)] = JcW @ Jb
        improved = False
        for _try in range(8):
            S = U + lam * np.diag(np.diag(U) + 1e-9)
            rhs = gc.copy()
            Vinv = {f: np.linalg.inv(Vf + lam * np.diag(np.diag(Vf) + 1e-9)) for f, Vf in V.items()}
            per_frame: dict[int, list[int]] = {}
            for (c, f) in Wcf:
                per_frame.setdefault(f, []).append(c)
            for f, cs in per_frame.items():
                for c1 in cs:
                    i = 6 * col[c1]
                    WV = Wcf[(c1, f)] @ Vinv[f]
                    rhs[i:i + 6] -= WV @ gb[f]
                    for c2 in cs:
                        j = 6 * col[c2]
                        S[i:i + 6, j:j + 6] -= WV @ Wcf[(c2, f)].T
            dc = np.linalg.solve(S, rhs) if nc else np.zeros(0)
            new_c = {c: [p[0].copy(), p[1].copy()] for c, p in cam_p.items()}
            for c, i in col.items():
                new_c[c][0] = cam_p[c][0] - dc[6 * i:6 * i + 3]
                new_c[c][1] = cam_p[c][1] - dc[6 * i + 3:6 * i + 6]
            new_b = {}
            for f, (rb, tb) in board_p.items():
                g = gb[f].copy()
                for c in per_frame.get(f, ()):
                    g -= Wcf[(c, f)].T @ dc[6 * col[c]:6 * col[c] + 6]
                db = Vinv[f] @ g
                new_b[f] = [rb - db[:3], tb - db[3:]]
            new_cost = cost_of(new_c, new_b)
            if new_cost < cost:
                step = cost - new_cost
                cam_p, board_p, cost = new_c, new_b, new_cost
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 8.0
        if not improved or step < 1e-10 * max(cost, 1e-12):
            break
    return ({c: _T(*p) for c, p in cam_p.items()}, {f: _T(*p) for f, p in board_p.items()})


def _solution(cameras, use, cams, boards, dropped, fixed: Collection[int] = ()) -> RigSolution:
    n = len(cameras)
    sq = np.zeros(n)
    cnt = np.zeros(n)
    views = np.zeros(n, dtype=np.int64)
    for c, f, pv in use:
        d2 = _sq_px(cameras[c], pv[0], *_rt(cams[c] @ boards[f]))
        sq[c] += d2.sum()
        cnt[c] += len(d2)
        views[c] += 1
    with np.errstate(invalid="ignore"):
        per = np.sqrt(sq / cnt)
    solved = []
    for i, cam in enumerate(cameras):
        if i in cams and i not in fixed:            # a fixed camera keeps its pose to the bit
            rvec, tvec = _rt(cams[i])
            solved.append(replace(cam, rvec=rvec, tvec=tvec))
        else:
            solved.append(cam)
    total = float(np.sqrt(sq.sum() / cnt.sum())) if cnt.sum() else math.nan
    return RigSolution(tuple(solved), {f: _rt(T) for f, T in boards.items()}, per, views, total, dropped,
                       len(boards))

# SPDX-License-Identifier: MIT
"""A calibration board in the simulated studio: its printed face, where it is, and how it is drawn.

    board = Board.parse("charuco:5x7:0.15:0.11")
    path = BoardPath.for_rig(rig, "wave")        # waved through the volume the cameras share
    pose = path.pose(t_s)                        # board → world at scene time t_s
    BoardPrint(board).draw(sharp, rays, centre, pose)   # into a camera's sharp image

The board is a flat rectangle of paper in the board's own frame (`hal.intrinsics.Board`: x along
the columns, y along the rows, z = x × y into the board, away from whoever reads its printed face;
origin at the first outer corner for a ChArUco board, the first inner corner for a chessboard).
`draw` ray-casts it: each pixel's ray meets the board's plane, the hit's board coordinates index
the printed image (bilinear, from a print of 40 texels per square, so the corners' sub-pixel
positions are exact where the print's are), and only the printed face is drawn (seen from behind,
the board is plain card). Paths:

* ``wave``: someone walks the board through the volume every camera looks at, turning it so each
  camera sees the printed face at times, tilted up to ±20° and rolled up to ±25° (the views a
  multi-camera calibration needs: several cameras at once, at many poses). Cameras all round the
  volume (a ring) get a full turn every 24 s; cameras on one side, a sweep across them.
* ``near``: held in front of one camera (the URL's ``camera``), near enough to span about half
  its image, moved across it towards the corners and tilted up to ±30° each way: the views that
  camera's intrinsic calibration needs (`blobcap-edge calibrate intrinsics`).
* ``poses``: the ``wave`` path held still: the board stands at each pose for 1.5 s, then is
  carried to the next in 0.5 s (one pose per 2 s of the wave: the same volume and turns). What
  an operator does for free-running cameras, whose frames of one instant are up to a frame
  period apart: only views of a board standing still can be paired.
* ``floor``: lying flat on the floor, its centre at the world origin, its x along world x, printed
  face up: the view that puts a calibrated rig's world where the simulator's is.

Time is passed in; nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hal.calibration import Rig
from hal.intrinsics import Board

__all__ = ["BoardPose", "BoardPath", "BoardPrint", "PATHS", "volume_centre"]

PATHS = ("wave", "poses", "floor", "near")
_HOLD_S, _MOVE_S = 1.5, 0.5           # poses: still, then carried to the next

_TEXELS_PER_SQUARE = 40
_CARD_BGR = (205, 205, 205)        # the back of the board: plain grey card


@dataclass(frozen=True, eq=False)
class BoardPose:
    """Board → world: a board point b (m, board frame) is at R_bw @ b + t_m in the world."""

    R_bw: np.ndarray
    t_m: np.ndarray


def volume_centre(rig: Rig) -> np.ndarray:
    """The world point (m) nearest all the cameras' optical axes (least squares): where they look."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in rig:
        d = cam.forward
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cam.centre
    if len(rig) < 2 or np.linalg.cond(A) > 1e8:
        cam = rig[0]
        return cam.centre + 3.0 * cam.forward
    return np.linalg.solve(A, b)


def _frame(face: np.ndarray, roll_rad: float) -> np.ndarray:
    """Board → world rotation for a board whose printed face looks along `face` (unit, world)
    rolled by `roll_rad` about that direction; the board's x is horizontal before the roll."""
    z = -face / np.linalg.norm(face)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:           # face straight up or down: x along world x
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    return np.column_stack([x, y, z])


@dataclass(frozen=True)
class BoardPath:
    """Where the board is over time. kind: one of PATHS. centre_m: the volume's centre (wave),
    azimuths_rad: the cameras' bearings from it, size_m: the board's (width, height) and its
    centre in the board frame (m)."""

    kind: str
    centre_m: tuple[float, float, float]
    azimuths_rad: tuple[float, ...]
    elevation_rad: float
    board_centre_m: tuple[float, float]
    camera: tuple[tuple[float, ...], ...] = ()      # near: that camera's centre, then its R rows

    @classmethod
    def for_rig(cls, rig: Rig, kind: str, board: Board, camera: int = 0) -> "BoardPath":
        if kind not in PATHS:
            raise ValueError(f"board path {kind!r}: give {' or '.join(PATHS)}")
        c = volume_centre(rig)
        az, el = [], []
        for cam in rig:
            v = cam.centre - c
            az.append(math.atan2(v[1], v[0]))
            el.append(math.atan2(v[2], math.hypot(v[0], v[1])))
        w, h = BoardPrint.extent_m(board)
        ox, oy = BoardPrint.origin_m(board)
        cam = rig[camera if 0 <= camera < len(rig) else 0]   # a wrong index is the camera backend's error
        half = (math.atan(cam.size[0] / 2 / cam.matrix[0, 0]), math.atan(cam.size[1] / 2 / cam.matrix[1, 1]))
        # Near enough that the board spans about half the image's height.
        near_m = max(w, h) / (0.5 * 2.0 * math.tan(half[1]))
        near = (tuple(cam.centre.tolist()), *(tuple(r) for r in cam.R.tolist()), half, (near_m,))
        return cls(kind, (float(c[0]), float(c[1]), float(c[2])), tuple(az), float(np.mean(el)),
                   (w / 2.0 - ox, h / 2.0 - oy), near)

    def _sweep(self, t_s: float) -> float:
        """The face's azimuth at t_s: a full turn every 24 s for cameras all round, else a sweep."""
        a = np.sort(np.mod(np.array(self.azimuths_rad), 2 * math.pi))
        gaps = np.diff(np.concatenate([a, [a[0] + 2 * math.pi]]))
        if len(a) < 2 or gaps.max() < math.pi:     # no side without cameras: turn
            return a[0] + 2 * math.pi * t_s / 24.0
        i = int(np.argmax(gaps))                   # the arc runs from a[i+1] round to a[i]
        start, span = a[(i + 1) % len(a)], 2 * math.pi - gaps[i]
        return start + span * 0.5 * (1.0 - math.cos(2 * math.pi * t_s / 16.0))

    def pose(self, t_s: float) -> BoardPose:
        """The board's pose at scene time `t_s` (s)."""
        bc = np.array([self.board_centre_m[0], self.board_centre_m[1], 0.0])
        if self.kind == "floor":
            R = _frame(np.array([0.0, 0.0, 1.0]), 0.0)
            return BoardPose(R, -R @ bc)
        t = float(t_s)
        if self.kind == "near":
            return self._near(t, bc)
        if self.kind == "poses":
            # Wave time in steps: constant while held, a smooth ramp to the next pose while carried.
            period = _HOLD_S + _MOVE_S
            k, into = divmod(t, period)
            u = min(1.0, max(0.0, (into - _HOLD_S) / _MOVE_S))
            t = period * (k + 0.5 * (1.0 - math.cos(math.pi * u)))
        az = self._sweep(t)
        el = self.elevation_rad + math.radians(20.0) * math.sin(2 * math.pi * t / 7.0)
        face = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R = _frame(face, math.radians(25.0) * math.sin(2 * math.pi * t / 5.0 + 1.0))
        centre = np.array(self.centre_m) + np.array([0.6 * math.sin(2 * math.pi * t / 9.0),
                                                     0.6 * math.sin(2 * math.pi * t / 11.0 + 0.7),
                                                     0.35 * math.sin(2 * math.pi * t / 6.0 + 0.3)])
        return BoardPose(R, centre - R @ bc)


    def _near(self, t: float, bc: np.ndarray) -> BoardPose:
        centre, R_wc = np.array(self.camera[0]), np.array(self.camera[1:4])   # R_wc: world → camera rows
        half_x, half_y = self.camera[4]
        dist = self.camera[5][0] * (1.0 + 0.3 * math.sin(2 * math.pi * t / 13.0))
        # Across the image (a slow raster), its centre reaching 60 % of the half field of view.
        ax = 0.6 * half_x * math.sin(2 * math.pi * t / 8.0)
        ay = 0.6 * half_y * math.sin(2 * math.pi * t / 5.3 + 0.5)
        p_cam = dist * np.array([math.tan(ax), math.tan(ay), 1.0])
        yaw = math.radians(30.0) * math.sin(2 * math.pi * t / 6.1 + 1.3)
        pitch = math.radians(30.0) * math.sin(2 * math.pi * t / 4.7)
        roll = math.radians(20.0) * math.sin(2 * math.pi * t / 9.3 + 2.0)
        # Camera-frame board axes: printed face towards the camera, tilted by yaw and pitch.
        Ry = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
        Rx = cv2.Rodrigues(np.array([pitch, 0.0, 0.0]))[0]
        Rz = cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
        R_cb = Ry @ Rx @ Rz                       # board x, y, z along the camera's at zero tilt
        R = R_wc.T @ R_cb
        p_world = R_wc.T @ p_cam + centre
        return BoardPose(R, p_world - R @ bc)


class BoardPrint:
    """The board's printed face as a grey texture, drawn by ray-casting."""

    def __init__(self, board: Board) -> None:
        self.board = board
        s = _TEXELS_PER_SQUARE
        self.texels_per_m = s / board.square_m
        self.margin_tx = s // 2                       # white paper round the pattern
        if board.kind == "charuco":
            w, h = board.cols * s + 2 * self.margin_tx, board.rows * s + 2 * self.margin_tx
            tex = board.charuco().generateImage((w, h), marginSize=self.margin_tx, borderBits=1)
        else:                                       # cols × rows inner corners: one more square each way
            sq = np.indices((board.rows + 1, board.cols + 1)).sum(axis=0) % 2 == 0
            pattern = np.where(np.kron(sq, np.ones((s, s), bool)), 0, 255).astype(np.uint8)
            tex = cv2.copyMakeBorder(pattern, self.margin_tx, self.margin_tx, self.margin_tx, self.margin_tx,
                                     cv2.BORDER_CONSTANT, value=255)
        # A little texture blur, so that bilinear reads of a print seen from afar do not alias.
        self.texture = cv2.GaussianBlur(tex, (0, 0), 0.7).astype(np.float32)

    @staticmethod
    def origin_m(board: Board) -> tuple[float, float]:
        """Where the board frame's origin sits on the pattern, from its outer top-left corner (m)."""
        return (0.0, 0.0) if board.kind == "charuco" else (board.square_m, board.square_m)

    @staticmethod
    def extent_m(board: Board) -> tuple[float, float]:
        """The pattern's (width, height), m (the white margin not counted)."""
        if board.kind == "charuco":
            return board.cols * board.square_m, board.rows * board.square_m
        return (board.cols + 1) * board.square_m, (board.rows + 1) * board.square_m

    def draw(self, image: np.ndarray, rays: np.ndarray, centre_m: np.ndarray, pose: BoardPose,
             ) -> tuple[int, int, int, int] | None:
        """Draw the board into H×W×3 BGR `image` (in place) for a camera at `centre_m` whose unit
        world rays are the H×W×3 `rays`; returns the drawn box (x0, y0, x1, y1), None when no
        pixel sees it."""
        R, t = pose.R_bw, pose.t_m
        normal = R[:, 2]
        c = np.asarray(centre_m, np.float64)
        ox, oy = self.origin_m(self.board)
        margin_m = self.margin_tx / self.texels_per_m
        w, h = self.extent_m(self.board)
        # Only the box the board's outline projects into is ray-cast.
        corners_b = np.array([[-ox - margin_m, -oy - margin_m, 0], [w - ox + margin_m, -oy - margin_m, 0],
                              [w - ox + margin_m, h - oy + margin_m, 0], [-ox - margin_m, h - oy + margin_m, 0]])
        corners_w = corners_b @ R.T + t
        dirs = corners_w - c
        depth = dirs @ np.asarray(rays[rays.shape[0] // 2, rays.shape[1] // 2], np.float64)
        if np.any(depth <= 0.05):
            return None
        box = _ray_box(rays, c, corners_w)
        if box is None:
            return None
        x0, y0, x1, y1 = box
        r = rays[y0:y1, x0:x1].astype(np.float64)
        denom = r @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = ((t - c) @ normal) / denom
        hit = c + r * dist[..., None] - t
        bx, by = hit @ R[:, 0], hit @ R[:, 1]
        u = ((bx + ox) * self.texels_per_m + self.margin_tx - 0.5).astype(np.float32)
        v = ((by + oy) * self.texels_per_m + self.margin_tx - 0.5).astype(np.float32)
        th, tw = self.texture.shape
        # Printed face only: the camera must be on the face's side (−z of the board).
        front = (c - t) @ normal < 0
        inside = (dist > 0) & (u >= -0.5) & (v >= -0.5) & (u <= tw - 0.5) & (v <= th - 0.5) & np.isfinite(u)
        if not inside.any():
            return None
        if front:
            grey = cv2.remap(self.texture, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            patch = np.repeat(np.clip(grey, 0, 255)[..., None], 3, axis=2).astype(np.uint8)
        else:
            patch = np.empty((y1 - y0, x1 - x0, 3), np.uint8)
            patch[:] = _CARD_BGR
        region = image[y0:y1, x0:x1]
        region[inside] = patch[inside]
        return box


def _ray_box(rays: np.ndarray, centre: np.ndarray, points_w: np.ndarray) -> tuple[int, int, int, int] | None:
    """The pixel box the directions to `points_w` fall in, padded: each point's nearest pixel by
    ray angle on a coarse grid (right under lens distortion too); the whole frame when a point
    lies outside the image, since the board may then cross it anywhere."""
    H, W = rays.shape[:2]
    d = points_w - centre
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    step = 8
    grid = rays[::step, ::step]
    coarse = grid.reshape(-1, 3)
    idx = np.argmax(coarse @ d.T, axis=0)
    if np.any((coarse[idx] * d).sum(axis=1) < math.cos(math.radians(1.0))):
        return 0, 0, W, H
    gy, gx = np.divmod(idx, grid.shape[1])
    x0, x1 = max(0, int(gx.min() - 2) * step), min(W, int(gx.max() + 2) * step)
    y0, y1 = max(0, int(gy.min() - 2) * step), min(H, int(gy.max() + 2) * step)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None

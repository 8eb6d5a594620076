# SPDX-License-Identifier: MIT
"""One camera's intrinsics from views of a calibration board: chessboard or ChArUco.

    board = Board.parse("chessboard:9x6:0.025")          # inner corners, square side in metres
    views = Views(board, (640, 480))
    for image in frames:
        verdict = views.offer(image)                      # "used", "no board", "blurred", "duplicate"
    result = calibrate(views.used, (640, 480))            # K, distortion, RMS, per-view errors

Every step is a function of its inputs (no clock, no camera): `detect` finds the board's corners
in one grey image (sub-pixel: `findChessboardCorners` and `cornerSubPix` with a window sized
from the corners' spacing for a chessboard, OpenCV's `CharucoDetector` and `matchImagePoints`
for a ChArUco board); `Views.offer` keeps a view only
when it is sharp enough (`sharpness`: 1 / the blur of the board's edges, measured across its
squares' sides and judged as if the view were shrunk until the squares are at most 30 px: motion
blur and defocus drag it down, big squares do not) and not a near copy of one already kept (the mean
corner distance to every kept view is above `min_new_px`: a board held still gives the same view
30 times a second, which weighs that pose 30 times and says nothing new); `coverage` is the
fraction of the image's cells (8 × 6) some kept corner fell in (calibrations whose corners cover
only the centre extrapolate distortion to the edges); `calibrate` is `cv2.calibrateCamera` with
the per-view reprojection errors. The result is written as a one-camera rig TOML
(`hal.calibration`, pose at the origin), which the rig's extrinsic calibration starts from.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from hal.calibration import CameraModel, Rig
from hal.errors import ConfigError

__all__ = ["Board", "Detection", "ViewPolicy", "Views", "Intrinsics", "detect", "sharpness", "coverage",
           "calibrate", "intrinsics_rig"]


@dataclass(frozen=True)
class Board:
    """A calibration board. kind: "chessboard" (cols × rows inner corners) or "charuco" (cols ×
    rows squares, markers of `marker_m` from `dictionary`; `legacy`: the layout boards printed
    with OpenCV < 4.6 have). square_m: a square's side, metres (the unit of the extrinsics)."""

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str = "DICT_4X4_50"
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.kind not in ("chessboard", "charuco"):
            raise ValueError(f"board kind {self.kind!r}: give chessboard or charuco")
        if not (2 <= self.cols <= 100 and 2 <= self.rows <= 100):
            raise ValueError(f"board {self.cols}x{self.rows}: give 2 to 100 corners (squares) each way")
        if not self.square_m > 0:
            raise ValueError(f"board square {self.square_m!r} m: must be > 0")
        if self.kind == "charuco":
            if self.marker_m is None or not 0 < self.marker_m < self.square_m:
                raise ValueError(f"ChArUco marker {self.marker_m!r} m: must be > 0 and smaller than the square")
            if not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f"ArUco dictionary {self.dictionary!r}: not one of OpenCV's (e.g. DICT_4X4_50)")

    @classmethod
    def parse(cls, text: str) -> "Board":
        """``chessboard:COLSxROWS:SQUARE_M`` or ``charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT][:legacy]``;
        ConfigError naming the form when it is not one."""
        form = "chessboard:9x6:0.025 (inner corners, square in m) or charuco:5x7:0.04:0.03[:DICT_4X4_50]"
        parts = text.split(":")
        try:
            kind, dims, square = parts[0], parts[1], float(parts[2])
            cols, rows = (int(v) for v in dims.lower().split("x"))
            rest = parts[3:]
            if kind == "chessboard":
                if rest:
                    raise ValueError
                return cls(kind, cols, rows, square)
            if kind == "charuco":
                marker = float(rest[0])
                legacy = "legacy" in rest[1:]
                names = [r for r in rest[1:] if r != "legacy"]
                return cls(kind, cols, rows, square, marker, names[0] if names else "DICT_4X4_50", legacy)
            raise ValueError
        except (ValueError, IndexError) as exc:
            detail = f": {exc}" if str(exc) else ""
            raise ConfigError(f"board {text!r}{detail}; give {form}") from None

    @property
    def text(self) -> str:
        """The board in `parse`'s form (``parse(board.text) == board``)."""
        text = f"{self.kind}:{self.cols}x{self.rows}:{self.square_m:g}"
        if self.kind == "charuco":
            text += f":{self.marker_m:g}:{self.dictionary}" + (":legacy" if self.legacy else "")
        return text

    def charuco(self):
        """The cv2.aruco.CharucoBoard (charuco boards only)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, d)
        board.setLegacyPattern(self.legacy)
        return board

    def object_points(self) -> np.ndarray:
        """All the board's corners, N×3 float32 metres (z = 0), in detection order."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), np.float32).reshape(-1, 3)
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        return np.hstack([grid * self.square_m, np.zeros((len(grid), 1))]).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Detection:
    """A board found in one image: image_px N×2 and object_m N×3 (float32, matching rows),
    ids N corner indices into `Board.object_points` (all of them for a chessboard), sharpness
    (1 / the edges' blur, px⁻¹, at a scale of at most 30 px between corners: see `sharpness`)."""

    image_px: np.ndarray
    object_m: np.ndarray
    ids: np.ndarray
    sharpness: float


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


# The scale at which a view's blur is judged: boards whose corners are further apart than this
# (px) are judged as if their image had been shrunk until they are not (see `sharpness`).
SHARPNESS_SPACING_PX = 30.0
_ALONG = np.array([0.35, 0.425, 0.5, 0.575, 0.65])    # where along a square's side it is profiled
_STEP_PX = 0.25                                         # the profiles' step, at that scale


def sharpness(grey: np.ndarray, corners_px: np.ndarray, ids: np.ndarray, per_row: int) -> float:
    """1 / the blur of the board's edges (px⁻¹), judged at a scale where the corners are at most
    30 px apart: high for a crisp board, low for motion blur or defocus, and the same for a board
    near (big squares) as far. 0 when no side of a square could be profiled.

    `ids` place the corners on a grid `per_row` wide (a chessboard's cols, a ChArUco board's
    cols − 1). Across the middle of each square's side between two found corners, five grey-level
    profiles are averaged (reaching half-way across the square, and not as far as its slanted
    sides); a step of height A blurred by a Gaussian of σ is at most A / (√(2π) σ) steep, so
    σ = rise / (√(2π) × steepest slope), in px, whatever the contrast or the lighting. The median
    σ of the sides along the rows and that of the sides along the columns are taken, and the
    worse (motion smears only the edges across it). When the corners are further apart than
    30 px, that σ is scaled by 30 / their median spacing, as if the view had been shrunk until
    they are not (cv2.resize, INTER_AREA): a blur of 1.5 px on 140 px squares is 1 % of a square
    and leaves the corners as well found as on a crisp view, while on 30 px squares it is 5 % and
    the view is a blurred one. Measured on crisp views: OpenCV's 640×480 samples (squares of
    31-46 px) 0.95-1.8, Pose2Sim's 1088×1920 stills (72-167 px) 1.7-3.7, the simulator's boards
    (8-46 px) 1.0-1.4. Blurred by σ 1.5 px: 0.56-0.79 with squares of 9-43 px, 0.79-0.89 with
    39-46 px (a σ of ~1 px at the 30 px scale), 1.3-1.9 with Pose2Sim's; by 9 px of motion:
    0.29-0.61 with squares of up to 50 px.

    (The variance of the Laplacian over the board, which this replaces, fell with the squares'
    size, there being fewer edges in the region: 13-36 for Pose2Sim's crisp stills with squares
    of 124-167 px, 190-860 with 72-77 px ones; and it rose with contrast and noise, so that even
    with the board resized to 30 px squares no one threshold told crisp views from blurred ones:
    crisp 131-5700, σ 1.5 px 65-1000, 9 px of motion 57-1250.)"""
    sides = _square_sides(np.asarray(corners_px, np.float64).reshape(-1, 2),
                          np.asarray(ids).reshape(-1).astype(int), int(per_row))
    if sides is None:
        return 0.0
    start, edge, other, family = sides
    spacing = float(np.median(np.linalg.norm(edge, axis=1)))
    shrink = min(1.0, SHARPNESS_SPACING_PX / spacing)
    sigma = _edge_blur_px(grey, start, edge, other, _STEP_PX / shrink)
    ok = np.isfinite(sigma)
    worst = [float(np.median(sigma[ok & (family == f)])) for f in (0, 1) if (ok & (family == f)).sum() >= 3]
    if not worst and ok.any():
        worst = [float(np.median(sigma[ok]))]
    if not worst:
        return 0.0
    return 1.0 / max(max(worst) * shrink, 0.05)


def _square_sides(px: np.ndarray, ids: np.ndarray, per_row: int):
    """The sides between found neighbouring corners: start, edge (start → the neighbour), other
    (an adjacent side of the same square, start → the corner across), each N×2 px, and family
    (0 along the rows, 1 along the columns); None when there are none."""
    if len(ids) < 2:
        return None
    rows = int(ids.max()) // per_row + 1
    grid = np.full((rows, per_row, 2), np.nan)
    grid[ids // per_row, ids % per_row] = px
    right, down = np.diff(grid, axis=1), np.diff(grid, axis=0)
    gap_row, gap_col = np.full((1, per_row, 2), np.nan), np.full((rows, 1, 2), np.nan)
    # A row side's square reaches the next row, or the previous one; a column side's, the next
    # column or the previous one.
    row_other = _first_known(np.concatenate([down, gap_row]), np.concatenate([gap_row, -down]))[:, :-1]
    col_other = _first_known(np.concatenate([right, gap_col], axis=1),
                             np.concatenate([gap_col, -right], axis=1))[:-1]
    start = np.concatenate([grid[:, :-1].reshape(-1, 2), grid[:-1].reshape(-1, 2)])
    edge = np.concatenate([right.reshape(-1, 2), down.reshape(-1, 2)])
    other = np.concatenate([row_other.reshape(-1, 2), col_other.reshape(-1, 2)])
    family = np.repeat([0, 1], [right[..., 0].size, down[..., 0].size])
    ok = ~(np.isnan(edge).any(axis=1) | np.isnan(other).any(axis=1))
    ok[ok] = np.linalg.norm(edge[ok], axis=1) > 2.0
    if not ok.any():
        return None
    return start[ok], edge[ok], other[ok], family[ok]


def _first_known(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(a), b, a)


def _edge_blur_px(grey: np.ndarray, start: np.ndarray, edge: np.ndarray, other: np.ndarray,
                  step: float) -> np.ndarray:
    """Each side's blur σ (px) from its profiles sampled every `step` px, NaN where they could not
    be taken (they leave the image, the square is too thin) or met no edge (far less rise than
    the others': glare, a finger)."""
    length = np.linalg.norm(edge, axis=1)
    normal = np.stack([-edge[:, 1], edge[:, 0]], axis=1) / length[:, None]
    height = np.abs((other * normal).sum(axis=1))             # the square's extent across the side
    lean = np.abs((other * edge).sum(axis=1)) / length          # how far its slanted sides lean
    reach = np.minimum(0.45 * height, 0.9 * _ALONG[0] * length * height / np.maximum(lean, 1e-9))
    if not reach.max() >= 2.0:
        return np.full(len(start), np.nan)
    half = math.ceil(float(reach.max()) / step)
    t = (np.arange(-half, half + 1) * step).astype(np.float32)
    h, w = grey.shape[:2]
    ends = np.concatenate([start, start + edge])
    lo = np.clip(np.floor(ends.min(axis=0) - reach.max()).astype(int) - 2, 0, (w, h))
    hi = np.clip(np.ceil(ends.max(axis=0) + reach.max()).astype(int) + 3, 0, (w, h))
    if (hi - lo < 2).any():
        return np.full(len(start), np.nan)
    crop = grey[lo[1]:hi[1], lo[0]:hi[0]].astype(np.float32)
    mid = (start - lo)[:, None] + _ALONG[None, :, None] * edge[:, None]           # side × along × xy
    pts = mid[:, :, None].astype(np.float32) + t[None, None, :, None] * normal[:, None, None].astype(np.float32)
    n = len(start)
    profile = cv2.remap(crop, pts[..., 0].reshape(n, -1), pts[..., 1].reshape(n, -1), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=math.nan).reshape(pts.shape[:3]).mean(axis=1)
    within = np.abs(t)[None, :] <= reach[:, None]
    good = ~(np.isnan(profile) & within).any(axis=1) & (reach >= 2.0)      # inside the image
    rise = np.where(within, profile, -np.inf).max(axis=1) - np.where(within, profile, np.inf).min(axis=1)
    slope = np.where(within[:, 1:] & within[:, :-1], np.abs(np.diff(profile, axis=1)), 0.0).max(axis=1) / step
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = rise / (math.sqrt(2 * math.pi) * slope)
    good &= np.isfinite(sigma)
    if good.any():
        good &= rise >= max(10.0, 0.5 * float(np.median(rise[good])))
    return np.where(good, sigma, np.nan)


def detect(image: np.ndarray, board: Board, min_corners: int = 6) -> Detection | None:
    """The board's corners in `image` (BGR or grey), sub-pixel, or None when it is not there (or
    fewer than `min_corners` ChArUco corners are: too few to constrain a view)."""
    grey = _grey(image)
    if board.kind == "chessboard":
        px = _chessboard(grey, board)
        if px is None:
            return None
        ids = np.arange(len(px))
        obj = board.object_points()
    else:
        charuco = board.charuco()
        corners, ids, _, _ = cv2.aruco.CharucoDetector(charuco).detectBoard(grey)
        if corners is None or ids is None or len(ids) < min_corners:
            return None
        obj, px = charuco.matchImagePoints(corners, ids)
        obj, px = obj.reshape(-1, 3).astype(np.float32), px.reshape(-1, 2).astype(np.float32)
        ids = ids.reshape(-1)
    per_row = board.cols if board.kind == "chessboard" else board.cols - 1
    return Detection(px, obj, ids, sharpness(grey, px, ids, per_row))


def _chessboard(grey: np.ndarray, board: Board) -> np.ndarray | None:
    """A chessboard's inner corners, N×2 float32 px, row by row, or None.

    The classic detector, then `cornerSubPix` with a window sized from the corners' own spacing:
    its half-width is 0.35 of the nearest two corners' distance (at most 11 px), so the window
    never reaches a neighbouring corner, which would pull the estimate towards it (a fixed 11 px
    half-width, OpenCV's sample's, does that on boards whose squares are under ~30 px). When the
    classic detector fails (low contrast, a corner near the border) the sector-based
    `findChessboardCornersSB`, sub-pixel itself, is tried."""
    pattern = (board.cols, board.rows)
    found, corners = cv2.findChessboardCorners(grey, pattern, cv2.CALIB_CB_ADAPTIVE_THRESH |
                                               cv2.CALIB_CB_NORMALIZE_IMAGE)
    if found:
        grid = corners.reshape(board.rows, board.cols, 2)
        spacing = min(float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
                      float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()))
        half = int(max(2, min(11, 0.35 * spacing)))
        corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001))
        return corners.reshape(-1, 2).astype(np.float32)
    found, corners = cv2.findChessboardCornersSB(grey, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE |
                                                 cv2.CALIB_CB_EXHAUSTIVE)
    return corners.reshape(-1, 2).astype(np.float32) if found else None


@dataclass(frozen=True)
class ViewPolicy:
    """Which views are kept. min_sharpness: the `sharpness` below which a view is "blurred"
    (px⁻¹; 0.8: the edges may be blurred by a σ of up to 1.25 px where the corners are 30 px
    apart, 4 % of a square. Crisp views, near or far, measured 0.95 and up; σ 1.5 px of blur on
    squares of up to ~40 px, or 9 px of motion on squares of up to 50 px, under 0.8; on bigger
    squares the same blur is a smaller part of a square and is let through). min_new_px: the
    mean corner distance a view must have from every kept one (a near copy adds weight, not
    information). max_views: stop keeping beyond this many."""

    min_sharpness: float = 0.8
    min_new_px: float = 15.0
    max_views: int = 40


class Views:
    """The views kept so far for one camera, and why each offered one was or was not."""

    def __init__(self, board: Board, size: tuple[int, int], policy: ViewPolicy = ViewPolicy()) -> None:
        self.board, self.size, self.policy = board, (int(size[0]), int(size[1])), policy
        self.used: list[Detection] = []
        self.counts: dict[str, int] = {"used": 0, "no board": 0, "blurred": 0, "duplicate": 0, "full": 0}

    def offer(self, image: np.ndarray) -> str:
        """Detect the board in `image` and keep the view if it is new and sharp; returns the
        verdict: "used", "no board", "blurred", "duplicate" or "full"."""
        h, w = image.shape[:2]
        if (w, h) != self.size:
            raise ConfigError(f"image of {w}×{h} px among views of {self.size[0]}×{self.size[1]}: one camera's "
                              f"views must share their size")
        verdict = self._judge(detect(image, self.board))
        self.counts[verdict] += 1
        return verdict

    def _judge(self, det: Detection | None) -> str:
        if det is None:
            return "no board"
        if len(self.used) >= self.policy.max_views:
            return "full"
        if det.sharpness < self.policy.min_sharpness:
            return "blurred"
        if any(_distance_px(det, kept) < self.policy.min_new_px for kept in self.used):
            return "duplicate"
        self.used.append(det)
        return "used"

    def coverage(self) -> float:
        return coverage(self.used, self.size)


def _distance_px(a: Detection, b: Detection) -> float:
    """Mean distance of the corners both views saw (inf when they share fewer than 4)."""
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 4:
        return math.inf
    return float(np.linalg.norm(a.image_px[ia] - b.image_px[ib], axis=1).mean())


def coverage(views: Sequence[Detection], size: tuple[int, int], cells: tuple[int, int] = (8, 6)) -> float:
    """The fraction of the image's `cells` (columns × rows) that a kept corner fell in."""
    if not views:
        return 0.0
    px = np.vstack([v.image_px for v in views])
    cx = np.clip((px[:, 0] / size[0] * cells[0]).astype(int), 0, cells[0] - 1)
    cy = np.clip((px[:, 1] / size[1] * cells[1]).astype(int), 0, cells[1] - 1)
    return len(set(zip(cx.tolist(), cy.tolist()))) / (cells[0] * cells[1])


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """A calibration's result. matrix 3×3 px, dist (k1, k2, p1, p2, k3), rms_px (over all
    corners), per_view_px (each view's RMS), size (w, h), views, coverage (0-1)."""

    matrix: np.ndarray
    dist: np.ndarray
    rms_px: float
    per_view_px: np.ndarray
    size: tuple[int, int]
    views: int
    coverage: float = field(default=0.0)


def calibrate(views: Sequence[Detection], size: tuple[int, int], *, fix_aspect: bool = False,
              min_views: int = 4) -> Intrinsics:
    """`cv2.calibrateCamera` over `views` (5 distortion coefficients). fix_aspect: fx = fy (square
    pixels; what OpenCV's sample calibration does with aspectRatio 1). ConfigError with fewer
    than `min_views` views (too few poses to separate focal length from distance)."""
    if len(views) < min_views:
        raise ConfigError(f"{len(views)} usable views of the board; at least {min_views} are needed (tilt the board "
                          f"in different directions, near the image's corners too)")
    obj = [v.object_m for v in views]
    img = [v.image_px for v in views]
    flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect else 0
    K0 = np.eye(3) if fix_aspect else None
    rms, K, dist, _rvecs, _tvecs, _sd_i, _sd_e, per_view = cv2.calibrateCameraExtended(
        obj, img, (int(size[0]), int(size[1])), K0, None, flags=flags)
    return Intrinsics(np.asarray(K, np.float64), np.asarray(dist, np.float64).reshape(-1), float(rms),
                      np.asarray(per_view, np.float64).reshape(-1), (int(size[0]), int(size[1])), len(views),
                      coverage(views, size))


def intrinsics_rig(result: Intrinsics, name: str) -> Rig:
    """A one-camera rig (pose at the origin) holding `result`, with its figures as metadata: what
    `blobcap-edge calibrate intrinsics` writes and the rig's extrinsic calibration reads."""
    cam = CameraModel(name=name, size=result.size, matrix=result.matrix, dist=result.dist)
    return Rig.of([cam], intrinsics_rms_px=round(result.rms_px, 4), intrinsics_views=result.views,
                  intrinsics_coverage=round(result.coverage, 3))

# SPDX-License-Identifier: MIT
"""Camera model and rig files.

`CameraModel` is a pinhole camera with OpenCV's distortion model (k1 k2 p1 p2 [k3 ...]) and a
world→camera pose: ``x_cam = R · X_world + t`` (R from the Rodrigues vector ``rvec``), OpenCV's
camera frame (x right, y down, z forward). The world frame is right-handed, z up, metres, floor at
z = 0 (DESIGN.md section 3). Pixel coordinates follow OpenCV: (0, 0) is the centre of the top-left
pixel.

A `Rig` is the cameras of one set-up, read from and written to the anipose/Pose2Sim calibration
TOML schema, so rigs calibrated with anipose, Pose2Sim, FreeMoCap or Caliscope load as they are::

    [cam_00]
    name = "cam_00"
    size = [640, 480]                          # width, height px
    matrix = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    distortions = [k1, k2, p1, p2, k3]         # 4 or 5 (or OpenCV's 8/12/14) values
    rotation = [rx, ry, rz]                    # Rodrigues, world -> camera (a 3×3 matrix also read)
    translation = [tx, ty, tz]                 # metres, world -> camera

Tables without any of ``matrix``, ``distortions``, ``rotation``, ``translation`` (``[metadata]``,
Caliscope's ``[charuco]``), unknown keys inside camera tables (``fisheye``, Caliscope's ``port``),
the form of the rotation (vector or matrix), the number of distortion values and whether sizes
were written as floats are all kept, so a loaded file writes back without loss. New rigs get
zero-padded keys (``cam_00``, ``cam_01``, ...) because anipose sorts table names as strings.

A camera table is read by `hal.config.from_table` (its file form is `_CameraTable`), so what is
wrong is one line naming the file and the dotted key, as for every other blobcap file::

    rig file studio.toml: cam_00.rotation: missing (a Rodrigues vector or a 3×3 matrix, world -> camera)
    rig file studio.toml: cam_00.matrix: must be a 3×3 camera matrix with fx, fy > 0
"""

from __future__ import annotations

import math
import numbers
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal import tomlw
from hal.config import from_table
from hal.errors import ConfigError

# Iterate undistortion to convergence: OpenCV's default is a fixed 5 iterations, which leaves
# pixel-level errors towards the corners of strongly distorted webcams.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class TableForm:
    """How a rig file wrote one camera table, so that writing it back loses nothing."""

    order: tuple[str, ...]                    # the table's keys in file order
    rotation_matrix: tuple | None = None      # the file's 3×3 rotation, when it held a matrix
    size_as_float: bool = False               # Pose2Sim writes sizes as 1088.0


# A table holding any of these is a camera; [metadata], [charuco] and the like are kept as they are.
_CAMERA_KEYS = {"matrix", "distortions", "rotation", "translation"}


def _shown(value: Any, limit: int = 60) -> str:
    """`value`'s repr, on one line and short enough to sit in a one-line error."""
    text = " ".join(repr(value.tolist() if isinstance(value, np.ndarray) else value).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


class _Invalid(ValueError):
    """A `CameraModel` check that failed: "camera NAME: KEY PROBLEM", with the rig file's key
    (``matrix``, ``distortions``, ``size``, ``rotation``, ``translation``) and the problem kept
    apart, so that a rig file's error can put the problem at its dotted key."""

    def __init__(self, camera: str, key: str, problem: str) -> None:
        super().__init__(f"camera {camera!r}: {key} {problem}")
        self.key, self.problem = key, problem


def _numbers(value: Any, camera: str, key: str, expected: str) -> np.ndarray:
    """`value` as a float64 array, or `_Invalid` "`key` must be `expected`, got ...". Code can
    pass anything where numbers belong (a string, a table, a ragged or nested list, an integer
    beyond 64 bits), and numpy's own errors for those neither name the key nor say what was
    wanted."""
    try:
        raw = np.asarray(value) if not isinstance(value, Mapping) else None
    except (TypeError, ValueError, OverflowError):   # ragged lists
        raw = None
    if raw is None or raw.dtype.kind not in "iuf":
        raise _Invalid(camera, key, f"must be {expected}, got {_shown(value)}")
    return raw.astype(np.float64, copy=False)


def _vec(value: Any, n: int, camera: str, key: str) -> np.ndarray:
    arr = _numbers(value, camera, key, f"{n} finite numbers").reshape(-1)
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise _Invalid(camera, key, f"must be {n} finite numbers, got {_shown(value)}")
    return arr


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One calibrated camera.

    name: camera name. size: (width, height) px of the calibrated image. matrix: 3×3 K in px.
    dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, ...]]). rvec: Rodrigues vector and
    tvec: translation (m), both world→camera. key: the TOML table key. extra: the camera table's
    other keys, kept for writing back. form: how the file wrote the table, None for a new camera.
    """

    name: str
    size: tuple[int, int]
    matrix: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    key: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)
    form: TableForm | None = None

    def __post_init__(self) -> None:
        name = self.name
        K = _numbers(self.matrix, name, "matrix", "a 3×3 camera matrix")
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise _Invalid(name, "matrix", "must be a 3×3 camera matrix with fx, fy > 0")
        dist = _numbers(self.dist, name, "distortions", "a list of numbers").reshape(-1)
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise _Invalid(name, "distortions", "must have 4, 5, 8, 12 or 14 values")
        size = tuple(self.size) if isinstance(self.size, (tuple, list, np.ndarray)) else ()
        if (len(size) != 2 or not all(isinstance(s, numbers.Real) and not isinstance(s, bool)
                                      and math.isfinite(s) for s in size)):
            raise _Invalid(name, "size", f"must be [width, height] in pixels, got {_shown(self.size)}")
        w, h = (int(round(float(s))) for s in size)
        if w <= 0 or h <= 0:
            raise _Invalid(name, "size", "must be [width, height] > 0")
        object.__setattr__(self, "matrix", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "rvec", _vec(self.rvec, 3, name, "rotation"))
        object.__setattr__(self, "tvec", _vec(self.tvec, 3, name, "translation"))
        object.__setattr__(self, "size", (w, h))
        object.__setattr__(self, "key", self.key or self.name)
        for arr in (self.matrix, self.dist, self.rvec, self.tvec):
            arr.setflags(write=False)

    # -- pose ---------------------------------------------------------------------------------

    @property
    def R(self) -> np.ndarray:
        """3×3 world→camera rotation."""
        return cv2.Rodrigues(self.rvec)[0]

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates (m): −Rᵀt."""
        return -self.R.T @ self.tvec

    @property
    def forward(self) -> np.ndarray:
        """Unit optical axis (camera +z) in world coordinates."""
        return self.R[2].copy()

    def to_camera(self, points_w: np.ndarray) -> np.ndarray:
        """N×3 world points (m) -> N×3 camera-frame points (m)."""
        pts = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
        return pts @ self.R.T + self.tvec

    # -- projection ---------------------------------------------------------------------------

    def project(self, points_w: np.ndarray) -> np.ndarray:
        """N×3 world points (m) -> N×2 distorted pixel coordinates.

        Points behind the camera have no meaningful projection; check `to_camera(...)[:, 2] > 0`.
        """
        pts = np.ascontiguousarray(np.asarray(points_w, dtype=np.float64).reshape(-1, 3))
        if len(pts) == 0:
            return np.zeros((0, 2))
        px, _ = cv2.projectPoints(pts, self.rvec, self.tvec, self.matrix, self.dist)
        return px.reshape(-1, 2)

    def undistort(self, px: np.ndarray) -> np.ndarray:
        """N×2 distorted pixels -> N×2 normalised image coordinates (x/z, y/z), to convergence."""
        pts = np.ascontiguousarray(np.asarray(px, dtype=np.float64).reshape(-1, 1, 2))
        if len(pts) == 0:
            return np.zeros((0, 2))
        out = cv2.undistortPoints(pts, self.matrix, self.dist, None, None, None, _UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def rays(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """N×2 distorted pixels -> (origin 3, directions N×3): unit world-frame rays through them."""
        xy = self.undistort(px)
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        return self.centre, d_cam @ self.R

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same camera for images resized to (width, height) px.

        Pixel centres map as x' = (x + 0.5)·sx − 0.5, which is what cv2.resize does.
        """
        sx, sy = width / self.size[0], height / self.size[1]
        K = self.matrix.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return replace(self, matrix=K, size=(width, height))

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def looking_at(cls, name: str, size: tuple[int, int], focal_px: float, position_m: Sequence[float],
                   target_m: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0),
                   dist: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0), key: str = "") -> "CameraModel":
        """A camera at `position_m` whose optical axis points at `target_m`, image up along `up`."""
        pos = np.asarray(position_m, dtype=np.float64)
        z = np.asarray(target_m, dtype=np.float64) - pos
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))
        if np.linalg.norm(x) < 1e-9:
            raise ValueError(f"camera {name!r}: looking along 'up'; choose another up vector")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.vstack([x, y, z])
        w, h = size
        K = np.array([[focal_px, 0.0, (w - 1) / 2.0], [0.0, focal_px, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(name=name, size=(w, h), matrix=K, dist=np.asarray(dist, dtype=np.float64),
                   rvec=cv2.Rodrigues(R)[0].reshape(3), tvec=-R @ pos, key=key or name)

    # -- TOML ---------------------------------------------------------------------------------

    def to_table(self) -> dict[str, Any]:
        """The camera's TOML table (anipose/Pose2Sim schema), in the file's form when loaded."""
        form = self.form or TableForm(order=("name", "size", "matrix", "distortions", "rotation", "translation"))
        w, h = self.size
        if form.rotation_matrix is None:
            rotation: Any = self.rvec.tolist()
        elif np.allclose(np.asarray(form.rotation_matrix), self.R, atol=1e-12):
            rotation = [list(row) for row in form.rotation_matrix]  # Rodrigues twice is not bit-exact
        else:
            rotation = self.R.tolist()
        known = {
            "name": self.name,
            "size": [float(w), float(h)] if form.size_as_float else [w, h],
            "matrix": self.matrix.tolist(),
            "distortions": self.dist.tolist(),
            "rotation": rotation,
            "translation": self.tvec.tolist(),
        }
        if self.form is not None and "name" not in form.order and self.name == self.key:
            del known["name"]  # Caliscope writes no name: the table key is the name
        table = {k: known.pop(k) if k in known else self.extra[k] for k in form.order
                 if k in known or k in self.extra}
        table.update(known)
        table.update({k: v for k, v in self.extra.items() if k not in table})
        return table

    @classmethod
    def from_table(cls, key: str, table: Mapping[str, Any], source: str = "rig file <table>") -> "CameraModel":
        """Build from the camera table `key` of a rig file (`source`, as errors name it); raises
        ConfigError "`source`: `key`.KEY: problem" (`hal.config.from_table`)."""
        return from_table(_CameraTable, table, source, path=key, key=key, order=tuple(table)).camera


@dataclass(frozen=True, eq=False)
class _CameraTable:
    """One camera table as a rig file holds it (the anipose/Pose2Sim schema, module docstring),
    read by `hal.config.from_table`; `camera` is the `CameraModel` it makes. rotation and
    translation have no default here, though a CameraModel's do: a camera without its pose is a
    broken file, not a camera at the origin. The table's other keys are kept in `extra`; `key`
    (the table's name) and `order` (its keys in file order) are given by the loader."""

    size: tuple[int | float, int | float] = field(metadata={"doc": "[width, height] px"})
    matrix: np.ndarray = field(metadata={"shape": (3, 3), "doc": "the 3×3 camera matrix"})
    rotation: np.ndarray = field(metadata={"doc": "a Rodrigues vector or a 3×3 matrix, world -> camera"})
    translation: np.ndarray = field(metadata={"doc": "[tx, ty, tz] m, world -> camera"})
    name: str | None = None                   # the table's key when absent (Caliscope)
    distortions: np.ndarray = field(default_factory=lambda: np.zeros(5))
    extra: dict[str, Any] = field(default_factory=dict, metadata={"rest": True})
    key: str = ""
    order: tuple[str, ...] = ()
    camera: CameraModel = field(init=False)

    def __post_init__(self) -> None:
        rotation, raw_matrix = self.rotation, None
        if rotation.shape == (3, 3):
            if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
                raise ValueError("rotation: a 3×3 matrix but not a rotation (not orthonormal, or a mirror)")
            rvec = cv2.Rodrigues(rotation)[0].reshape(3)
            raw_matrix = tuple(tuple(float(x) for x in row) for row in rotation)
        elif rotation.size == 3:
            rvec = rotation.reshape(3)
        else:
            raise ValueError(f"rotation: must be a Rodrigues vector or a 3×3 matrix, got {_shown(rotation)}")
        form = TableForm(order=self.order, rotation_matrix=raw_matrix,
                         size_as_float=any(isinstance(s, float) for s in self.size))
        try:
            camera = CameraModel(name=self.key if self.name is None else self.name, size=self.size,
                                 matrix=self.matrix, dist=self.distortions, rvec=rvec, tvec=self.translation,
                                 key=self.key, extra=self.extra, form=form)
        except _Invalid as exc:             # the camera's own check, at the file's key
            raise ValueError(f"{exc.key}: {exc.problem}") from None
        object.__setattr__(self, "camera", camera)


@dataclass(frozen=True, eq=False)
class Rig:
    """The calibrated cameras of one set-up, in file order, plus the file's other tables.

    extra: the file's non-camera keys and tables ([metadata], [charuco], ...). order: the file's
    top-level keys in order, so that writing back keeps it.
    """

    cameras: tuple[CameraModel, ...]
    extra: Mapping[str, Any] = field(default_factory=dict)
    order: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"rig has duplicate camera names: {names}")

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[CameraModel]:
        return iter(self.cameras)

    def __getitem__(self, which: int | str) -> CameraModel:
        if isinstance(which, int):
            return self.cameras[which]
        for cam in self.cameras:
            if cam.name == which or cam.key == which:
                return cam
        raise KeyError(f"no camera {which!r} in the rig (cameras: {', '.join(c.name for c in self.cameras)})")

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    # -- files --------------------------------------------------------------------------------

    @classmethod
    def loads(cls, text: str, source: str = "<string>") -> "Rig":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"rig file {source}: not valid TOML ({' '.join(str(exc).split())}); "
                              f"fix the file or re-export it") from exc
        return cls.from_dict(data, source)

    @classmethod
    def load(cls, path: str | Path) -> "Rig":
        """Read a rig TOML. Raises ConfigError naming the file and the bad key."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"rig file {p}: not found; give the path of a calibration TOML") from None
        except UnicodeDecodeError:
            raise ConfigError(f"rig file {p}: not UTF-8 text, so not a calibration TOML; "
                              f"fix the file or re-export it") from None
        except OSError as exc:
            raise ConfigError(f"rig file {p}: cannot read it ({exc.strerror})") from exc
        return cls.loads(text, str(p))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> "Rig":
        cameras: list[CameraModel] = []
        extra: dict[str, Any] = {}
        order: list[str] = []
        for key, value in data.items():
            order.append(key)
            if isinstance(value, Mapping) and _CAMERA_KEYS & value.keys():
                cameras.append(CameraModel.from_table(key, value, f"rig file {source}"))
            else:
                extra[key] = value
        if not cameras:
            raise ConfigError(f"rig file {source}: no camera tables (tables with matrix, rotation, translation)")
        try:
            return cls(tuple(cameras), extra, tuple(order))
        except ValueError as exc:
            raise ConfigError(f"rig file {source}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """The rig as TOML data: tables in file order, plain keys first (TOML requires it)."""
        items = {cam.key: cam.to_table() for cam in self.cameras}
        order = [k for k in self.order if k in items or k in self.extra]
        out = {k: items[k] if k in items else self.extra[k] for k in order}
        out.update({k: v for k, v in items.items() if k not in out})
        out.update({k: v for k, v in self.extra.items() if k not in out})
        plain = {k: v for k, v in out.items() if not isinstance(v, Mapping)}
        return {**plain, **{k: v for k, v in out.items() if isinstance(v, Mapping)}}

    def dumps(self) -> str:
        return tomlw.dumps(self.to_dict())

    def dump(self, path: str | Path) -> None:
        Path(path).write_text(self.dumps(), encoding="utf-8")

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def of(cls, cameras: Sequence[CameraModel], **metadata: Any) -> "Rig":
        """A new rig; cameras get zero-padded keys cam_00, cam_01, ... in the given order."""
        width = max(2, len(str(len(cameras) - 1)))
        keyed = [replace(c, key=f"cam_{i:0{width}d}") for i, c in enumerate(cameras)]
        extra = {"metadata": dict(metadata)} if metadata else {}
        return cls(tuple(keyed), extra)


def arc_rig(n: int, *, radius_m: float = 3.5, height_m: float = 1.6, target_m: Sequence[float] = (0.0, 0.0, 0.9),
            arc_deg: float = 120.0, size: tuple[int, int] = (640, 480), hfov_deg: float = 60.0,
            facing_deg: float = 90.0, dist: Sequence[float] = (-0.08, 0.03, 0.0, 0.0, 0.0)) -> Rig:
    """`n` cameras on a horizontal arc in front of the subject, all looking at `target_m`.

    The subject stands at the origin facing `facing_deg` (90° = +y); the arc spans `arc_deg`
    centred on that direction, like the paper's 5-view set-up. Cameras run counter-clockwise seen
    from above, so camera 0 is on the subject's right and the last camera on their left.

    With the defaults (the simulator's default rig) a 1.75 m performer fills about half the image
    height, and the whole body stays at least 20 px inside every image, for 1 to 16 cameras,
    through every built-in motion (the walk's ±0.5 m drift included) and the CMU clips played in
    place (checked by tests/test_sim_motion.py and tests/test_sim_bvh.py).

    `dist` defaults to a mild barrel distortion, like a webcam's, so that everything downstream
    (blob centroids, rays, fusion) has to undistort as it must with real cameras.
    """
    if not 1 <= n <= 16:
        raise ValueError(f"a simulated rig has 1 to 16 cameras, not {n}")
    focal = size[0] / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
    cams = []
    for i in range(n):
        frac = 0.5 if n == 1 else i / (n - 1)
        az = math.radians(facing_deg + (frac - 0.5) * arc_deg)
        pos = (target_m[0] + radius_m * math.cos(az), target_m[1] + radius_m * math.sin(az), height_m)
        cams.append(CameraModel.looking_at(f"cam_{i:02d}", size, focal, pos, target_m, dist=dist))
    return Rig.of(cams)


def ring_rig(n: int, **kwargs: object) -> Rig:
    """`n` cameras evenly around the subject (`arc_rig` with the arc closed: 360°·(n−1)/n), all
    looking at the subject; with 4, two diagonally in front and two diagonally behind."""
    return arc_rig(n, arc_deg=360.0 * (n - 1) / n if n > 1 else 0.0, **kwargs)


def view_deg(camera: CameraModel, subject_m: Sequence[float] = (0.0, 0.0), facing_deg: float = 90.0) -> float:
    """Where `camera` stands as the subject sees it: its horizontal bearing from the subject at
    `subject_m` (x, y, m; z is ignored) relative to the way the subject faces (`facing_deg`, as
    in `arc_rig`: 90° = +y), in degrees in (−180, 180]. 0 = straight in front, positive = towards
    the subject's right, ±180 = behind. This is the [tracker] `view_deg` of the camera's edge
    (`edge.blobs.TrackerConfig`), which the 2DPM's start-up and occlusion rules use.

    For the default rig, `arc_rig(4)` gives 60, 20, −20, −60: camera 0 on the subject's right.
    """
    c = camera.centre
    bearing = math.degrees(math.atan2(float(c[1]) - float(subject_m[1]), float(c[0]) - float(subject_m[0])))
    d = (facing_deg - bearing) % 360.0          # the subject's right is clockwise from its facing
    return d - 360.0 if d > 180.0 else d

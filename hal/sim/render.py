# SPDX-License-Identifier: MIT
"""Rendering one camera's view: the performer's solids ray-cast over the precomputed room.

``CameraRenderer(camera, ...).render(solids, t_s, seq) -> (image H×W×3 BGR uint8, Truth)`` is a pure
function of its arguments (the renderer only holds per-camera tables computed at construction:
the world ray of every pixel, the room image, the noise bank).

How, and why this way (the budget is a few milliseconds per 640×480 frame in numpy):

* Every pixel's unit world ray is precomputed (through the lens model, so distorted rigs render
  correctly). For each part only the pixels of its projected bounding box are intersected, in a
  dozen or two of whole-array numpy operations: the ray is mapped into the part's scaled local
  frame with one small matrix product, where the part is a unit-radius capsule (cylinder, then
  the one end cap the cylinder hit points to) or a unit sphere.
* A depth buffer keeps the nearest hit per pixel and a label buffer its part, so occlusion is
  exact per pixel, between parts and by the body itself.
* Shading is done once, over the pixels the body covers: each pixel gathers its part's
  parameters by label, gets the exact surface normal from the closest point of the part's axis,
  and is lit by the key, fill and ambient lights (`hal.sim.light`).
* The body is composited onto a copy of the sharp room image and the lens blur is applied around
  it (exactly what blurring the whole frame would give, at a fraction of the cost), over the
  precomputed blurred room. Sensor noise (a per-camera bank of Gaussian noise sliced at a
  per-frame offset) and flicker (a global gain) are then applied in one saturating OpenCV call.

A renderer keeps scratch buffers (the depth buffer): use one per thread.

Ground truth (`hal.sim.truth.Truth`) comes from the same buffers: labels, visible pixel counts and
centroids of the blob parts, and ``own_px``, the pixels each blob part covers with nothing else in
the scene (its own hits inside the image, counted before the depth test).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from hal.calibration import CameraModel
from hal.sim.board import BoardPose, BoardPrint
from hal.sim.light import Lighting, Wardrobe
from hal.sim.performer import BLOB_PART_INDEX, PART_CLOTH, Solids
from hal.sim.room import Room, room_radiance
from hal.sim.truth import BLOB_NAMES, JOINT_NAMES, PART_NAMES, Truth

_N_PARTS = len(PART_NAMES)
_BLOB_SLOT = {k: i for i, k in enumerate(BLOB_PART_INDEX)}
_MASK64 = (1 << 64) - 1


def mix64(*values: int) -> int:
    """A 64-bit hash of integers (splitmix64 steps): deterministic in every process."""
    h = 0x9E3779B97F4A7C15
    for v in values:
        h = (h ^ (int(v) & _MASK64)) * 0xBF58476D1CE4E5B9 & _MASK64
        h ^= h >> 31
        h = h * 0x94D049BB133111EB & _MASK64
        h ^= h >> 29
    return h


@dataclass(frozen=True)
class Sensor:
    """The camera's optics and sensor. noise_dn: Gaussian noise sigma (8-bit DN); flicker:
    amplitude of a global gain modulation (0.05 = ±5 %), part slow (1.3 Hz) and part random per
    frame; blur_px: sigma of the lens blur (px), which also softens the body's edges as real
    optics do (0 = off)."""

    noise_dn: float = 2.0
    flicker: float = 0.0
    blur_px: float = 0.7

    def __post_init__(self) -> None:
        if not (0.0 <= self.noise_dn <= 50.0):
            raise ValueError(f"noise sigma {self.noise_dn} DN is outside 0–50")
        if not (0.0 <= self.flicker <= 0.5):
            raise ValueError(f"flicker amplitude {self.flicker} is outside 0–0.5")
        if not (0.0 <= self.blur_px <= 3.0):
            raise ValueError(f"blur sigma {self.blur_px} px is outside 0–3")

    @property
    def blur_radius_px(self) -> int:
        """Half the blur kernel's size (0 = no blur)."""
        return int(math.ceil(2.0 * self.blur_px)) if self.blur_px > 0 else 0

    def blur(self, image: np.ndarray) -> np.ndarray:
        r = self.blur_radius_px
        if r == 0:
            return image
        return cv2.GaussianBlur(image, (2 * r + 1, 2 * r + 1), self.blur_px, borderType=cv2.BORDER_REFLECT_101)


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """H×W×3 float64 unit world-frame ray directions through every pixel centre."""
    w, h = camera.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    px = np.column_stack([u.ravel(), v.ravel()])
    if np.any(camera.dist != 0):
        xy = camera.undistort(px)
    else:
        K = camera.matrix
        y = (px[:, 1] - K[1, 2]) / K[1, 1]
        x = (px[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        xy = np.column_stack([x, y])
    d = np.column_stack([xy, np.ones(len(xy))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d @ camera.R).reshape(h, w, 3)


_TABLES: OrderedDict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
_TABLES_BYTES = 80 << 20       # about nine 640×480 cameras


def _camera_tables(camera: CameraModel, room: Room, lighting: Lighting) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H×W×3 float32 rays, 3×(H·W) ray planes, H×W×3 sharp room image), read-only.

    Kept for the last few camera geometries, rooms and lightings: ray-casting the room is the
    slow part of making a renderer, and tests and tools open the same cameras again and again.
    """
    key = (_camera_key(camera), room, lighting)
    hit = _TABLES.get(key)
    if hit is not None:
        _TABLES.move_to_end(key)
        return hit
    w, h = camera.size
    rays = pixel_rays(camera)
    room_img = lighting.to_pixels(room_radiance(room, lighting, camera.centre, rays.reshape(-1, 3))).reshape(h, w, 3)
    rays32 = np.ascontiguousarray(rays, dtype=np.float32)
    planes = np.ascontiguousarray(rays32.reshape(-1, 3).T)
    for arr in (rays32, planes, room_img):
        arr.setflags(write=False)
    _TABLES[key] = (rays32, planes, room_img)
    while len(_TABLES) > 1 and sum(a.nbytes for v in _TABLES.values() for a in v) > _TABLES_BYTES:
        _TABLES.popitem(last=False)
    return rays32, planes, room_img


def _camera_key(camera: CameraModel) -> tuple:
    return (camera.size, camera.matrix.tobytes(), camera.dist.tobytes(), camera.rvec.tobytes(), camera.tvec.tobytes())


class CameraRenderer:
    """Renders one camera of the simulated studio.

    camera: the camera model (size, intrinsics, distortion, pose). index: the camera's number in
    its rig, which together with `seed` selects its noise. Construction ray-casts the room
    (about a quarter of a second at 640×480).
    """

    def __init__(self, camera: CameraModel, *, index: int = 0, seed: int = 0, room: Room = Room(),
                 lighting: Lighting = Lighting(), wardrobe: Wardrobe = Wardrobe(), sensor: Sensor = Sensor()) -> None:
        self.camera = camera
        self.index = int(index)
        self.seed = int(seed)
        self.sensor = sensor
        w, h = camera.size
        self.size = (w, h)
        self.centre = camera.centre.astype(np.float64)
        self._rays, self._ray_planes, self._room_sharp = _camera_tables(camera, room, lighting)
        self.room_bgr = sensor.blur(self._room_sharp)          # the empty room as the camera sees it
        self.room_bgr.setflags(write=False)
        dirs, cols, amb = lighting.directional()
        self._light_dirs = dirs.T.astype(np.float32)          # 3×2
        self._albedo = wardrobe.part_albedo(PART_CLOTH).astype(np.float32)  # 15×3
        self._lut = lighting.response_lut()
        # Irradiance pre-scaled to LUT indices, so shading ends in one truncation.
        self._light_cols_scaled = (cols * (len(self._lut) - 1)).astype(np.float32)   # 2×3
        self._ambient_scaled = (amb * (len(self._lut) - 1)).astype(np.float32)
        self._zbuf = np.full((h, w), np.inf, dtype=np.float32)
        self._R = camera.R
        self._t = camera.tvec
        self._K = camera.matrix
        self._pinhole = not np.any(camera.dist != 0)
        pad = 24
        self._pad = pad
        if sensor.noise_dn > 0:
            rng = np.random.default_rng([self.seed, self.index, 0x5EED])
            self._noise = np.round(rng.normal(0.0, sensor.noise_dn, (h + 2 * pad, w + 2 * pad, 3))).astype(np.int16)
        else:
            self._noise = None

    # -- projection -------------------------------------------------------------------------

    def _project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """N×3 world points -> (N×2 pixels, N camera depths)."""
        cam = pts @ self._R.T + self._t
        z = cam[:, 2]
        if self._pinhole:
            K = self._K
            zs = np.where(z > 1e-6, z, 1e-6)
            u = K[0, 0] * cam[:, 0] / zs + K[0, 1] * cam[:, 1] / zs + K[0, 2]
            v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
            return np.column_stack([u, v]), z
        return self.camera.project(pts), z

    def _bboxes(self, solids: Solids) -> tuple[np.ndarray, np.ndarray]:
        """15×4 int pixel boxes (x0, y0, x1, y1; half-open, clipped) and 15 bool 'crosses the camera plane'."""
        F, r, half = solids.frame, solids.radii_m, solids.half_m
        ext = np.sqrt(((F * r[:, None, :]) ** 2).sum(axis=2))           # 15×3 world half-extents of a cap
        ax = F[:, :, 2] * half[:, None]
        ends = np.stack([solids.centre_m - ax, solids.centre_m + ax], axis=1)  # 15×2×3
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        corners = ends[:, :, None, :] + signs[None, None, :, :] * ext[:, None, None, :]   # 15×2×8×3
        px, z = self._project(corners.reshape(-1, 3))
        px = px.reshape(_N_PARTS, 16, 2)
        z = z.reshape(_N_PARTS, 16)
        w, h = self.size
        # The corners' hull bounds a pinhole projection exactly; lens distortion can bend an
        # outline a little past it, hence the wider margin then.
        margin = 1 if self._pinhole else 4
        lo = np.floor(px.min(axis=1)) - margin
        hi = np.ceil(px.max(axis=1)) + 1 + margin
        behind = (z < 0.02).any(axis=1)
        lo[behind] = (0, 0)
        hi[behind] = (w, h)
        lo = np.clip(lo, 0, [w, h]).astype(np.int64)
        hi = np.clip(hi, 0, [w, h]).astype(np.int64)
        out = np.concatenate([lo, hi], axis=1)
        out[(z <= 0).all(axis=1)] = 0  # entirely behind the camera
        return out, behind

    # -- drawing ----------------------------------------------------------------------------

    def _draw(self, solids: Solids, image: np.ndarray, labels: np.ndarray) -> tuple:
        """Ray-cast the parts into labels/zbuf, shade into `image`.

        Returns (own_px 6, union box or None, per-label (count, sum x, sum y) or None).
        """
        o = self.centre
        F, r, m, half = solids.frame, solids.radii_m, solids.centre_m, solids.half_m
        A = F.transpose(0, 2, 1) / r[:, :, None]                     # world -> scaled local (rows)
        o_loc = np.einsum("kij,kj->ki", A, o[None, :] - m)           # camera centre, local, 15×3
        hz = half / r[:, 2]
        boxes, behind = self._bboxes(solids)
        own = np.zeros(len(BLOB_NAMES), dtype=np.int64)
        rays = self._rays
        zbuf = self._zbuf
        M = np.empty((4, 3), dtype=np.float32)
        ux0 = uy0 = 1 << 30
        ux1 = uy1 = -1
        for k in range(_N_PARTS):
            x0, y0, x1, y1 = (int(v) for v in boxes[k])
            if x1 <= x0 or y1 <= y0:
                continue
            ux0, uy0, ux1, uy1 = min(ux0, x0), min(uy0, y0), max(ux1, x1), max(uy1, y1)
            d = rays[y0:y1, x0:x1].reshape(-1, 3)
            Ak, ol, hk = A[k], o_loc[k], float(hz[k])
            M[:3] = Ak
            if hk > 0.0:
                M[3] = -(ol[0] * Ak[0] + ol[1] * Ak[1])
                dx, dy, dz, nb = M @ d.T
                # Infinite cylinder x² + y² = 1 in local coordinates: a t² − 2 nb t + c = 0.
                a = dx * dx
                a += dy * dy
                h = nb * nb
                h -= a * float(ol[0] * ol[0] + ol[1] * ol[1] - 1.0)
                np.sqrt(h, out=h)
                t = nb - h
                t /= a
                zc = t * dz
                zc += float(ol[2])
                body = np.abs(zc) <= hk
                # Outside the segment the nearest hit is on the end cap the cylinder hit lies beyond.
                cz = np.copysign(np.float32(hk), zc)
                a2 = dz * dz
                a2 += a
                nb2 = nb - float(ol[2]) * dz
                nb2 += cz * dz
                c2 = cz * float(-2.0 * ol[2])
                c2 += float(ol @ ol + hk * hk - 1.0)
                h2 = nb2 * nb2
                h2 -= a2 * c2
                np.sqrt(h2, out=h2)
                t2 = nb2 - h2
                t2 /= a2
                np.copyto(t2, t, where=body)
            else:
                M[3] = -(ol @ Ak)
                dx, dy, dz, nb2 = M @ d.T
                a2 = dx * dx
                a2 += dy * dy
                a2 += dz * dz
                h2 = nb2 * nb2
                h2 -= a2 * float(ol @ ol - 1.0)
                np.sqrt(h2, out=h2)
                t2 = nb2 - h2
                t2 /= a2
            t2 = t2.reshape(y1 - y0, x1 - x0)
            if behind[k]:
                t2[t2 <= 0] = np.nan
            slot = _BLOB_SLOT.get(k)
            if slot is not None:
                own[slot] = np.count_nonzero(t2 > 0)
            zb = zbuf[y0:y1, x0:x1]
            closer = t2 < zb
            np.copyto(zb, t2, where=closer)
            np.copyto(labels[y0:y1, x0:x1], k + 1, where=closer)
        if ux1 < 0:
            return own, None, None
        union = (ux0, uy0, ux1, uy1)
        stats = self._shade(solids, A, hz, image, labels, union)
        return own, union, stats

    def _shade(self, solids: Solids, A: np.ndarray, hz: np.ndarray, image: np.ndarray, labels: np.ndarray,
               union: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Shade the body's pixels into `image`. Returns per-label (count, sum x, sum y), 16 each."""
        x0, y0, x1, y1 = union
        w = self.size[0]
        local = np.flatnonzero(labels[y0:y1, x0:x1] != 0)
        if len(local) == 0:
            z = np.zeros(_N_PARTS + 1)
            return z, z, z
        ly, lx = np.divmod(local, x1 - x0)
        lx += x0
        ly += y0
        flat = ly * w + lx
        lab1 = np.take(labels.ravel(), flat).astype(np.intp)
        counts = np.bincount(lab1, minlength=_N_PARTS + 1)
        sum_x = np.bincount(lab1, weights=lx, minlength=_N_PARTS + 1)
        sum_y = np.bincount(lab1, weights=ly, minlength=_N_PARTS + 1)
        # Structure of arrays: one contiguous row per quantity keeps every numpy call cheap.
        table = self._part_table(solids, A, hz)                 # 19×16 (column 0 = background)
        P = np.take(table, lab1, axis=1)
        t = np.take(self._zbuf.ravel(), flat)
        qx = np.take(self._ray_planes[0], flat)
        qy = np.take(self._ray_planes[1], flat)
        qz = np.take(self._ray_planes[2], flat)
        qx *= t
        qx += P[0]
        qy *= t
        qy += P[1]
        qz *= t
        qz += P[2]
        gx, gy, gz = P[3], P[4], P[5]
        zl = qx * gx
        zl += qy * gy
        zl += qz * gz
        np.minimum(zl, P[15], out=zl)
        np.maximum(zl, -P[15], out=zl)
        # Normal: Aᵀ·(local point − closest axis point) = AᵀA·q − z_axis·Aᵀe_z.
        nx = P[6] * qx
        nx += P[7] * qy
        nx += P[8] * qz
        nx -= zl * gx
        ny = P[9] * qx
        ny += P[10] * qy
        ny += P[11] * qz
        ny -= zl * gy
        nz = P[12] * qx
        nz += P[13] * qy
        nz += P[14] * qz
        nz -= zl * gz
        inv = nx * nx
        inv += ny * ny
        inv += nz * nz
        np.sqrt(inv, out=inv)
        np.divide(1.0, inv, out=inv)
        L = self._light_dirs
        lam = []
        for j in range(L.shape[1]):
            c = nx * L[0, j]
            c += ny * L[1, j]
            c += nz * L[2, j]
            c *= inv
            np.maximum(c, 0.0, out=c)
            lam.append(c)
        out = np.empty((len(flat), 3), dtype=np.uint8)
        lut, top = self._lut, len(self._lut) - 1
        cols, amb = self._light_cols_scaled, self._ambient_scaled
        for ch in range(3):
            v = lam[0] * cols[0, ch]
            for j in range(1, len(lam)):
                v += lam[j] * cols[j, ch]
            v += amb[ch]
            v *= P[16 + ch]
            idx = v.astype(np.int32)
            np.minimum(idx, top, out=idx)
            out[:, ch] = np.take(lut, idx)
        image.reshape(-1, 3)[flat] = out
        return counts, sum_x, sum_y

    def _part_table(self, solids: Solids, A: np.ndarray, hz: np.ndarray) -> np.ndarray:
        """19×16 float32 per-label shading parameters (label 0 unused): camera − centre (3),
        axial row of A (3), AᵀA (9), half-length in local units (1), albedo (3)."""
        T = np.zeros((19, _N_PARTS + 1), dtype=np.float32)
        T[0:3, 1:] = (self.centre[None, :] - solids.centre_m).T
        T[3:6, 1:] = A[:, 2, :].T
        T[6:15, 1:] = np.einsum("kji,kjl->kil", A, A).reshape(_N_PARTS, 9).T
        T[15, 1:] = hz
        T[16:19, 1:] = self._albedo.T
        return T

    # -- sensor -----------------------------------------------------------------------------

    def _sensor(self, image: np.ndarray, seq: int, t_s: float) -> np.ndarray:
        s = self.sensor
        if s.noise_dn <= 0 and s.flicker <= 0:
            return image
        hsh = mix64(self.seed, self.index, seq)
        gain = 1.0
        if s.flicker > 0:
            u = ((hsh >> 11) / float(1 << 53)) * 2.0 - 1.0
            gain = 1.0 + s.flicker * (0.6 * math.sin(2 * math.pi * 1.3 * t_s) + 0.4 * u)
        if self._noise is None:
            return cv2.convertScaleAbs(image, alpha=gain)
        w, h = self.size
        span = 2 * self._pad + 1
        oy, ox = (hsh & 0xFFFF) % span, ((hsh >> 16) & 0xFFFF) % span
        noise = self._noise[oy:oy + h, ox:ox + w]
        return cv2.addWeighted(image, gain, noise, 1.0, 0.0, dtype=cv2.CV_8U)

    def _blur_into(self, image: np.ndarray, sharp: np.ndarray, box: tuple[int, int, int, int]) -> None:
        """image[box] = blur(sharp)[box], exactly as a whole-frame blur would give it there."""
        r = self.sensor.blur_radius_px
        w, h = self.size
        x0, y0, x1, y1 = box
        # Pixels up to r outside the box see the body too: blur a margin of r, keep a margin of r.
        bx0, by0, bx1, by1 = max(0, x0 - r), max(0, y0 - r), min(w, x1 + r), min(h, y1 + r)
        ex0, ey0, ex1, ey1 = max(0, bx0 - r), max(0, by0 - r), min(w, bx1 + r), min(h, by1 + r)
        blurred = self.sensor.blur(np.ascontiguousarray(sharp[ey0:ey1, ex0:ex1]))
        image[by0:by1, bx0:bx1] = blurred[by0 - ey0:by1 - ey0, bx0 - ex0:bx1 - ex0]

    # -- the frame --------------------------------------------------------------------------

    def render(self, solids: Solids | None, t_s: float, seq: int,
               board: tuple[BoardPrint, BoardPose] | None = None) -> tuple[np.ndarray, Truth]:
        """The frame `seq` at scene time `t_s`: (H×W×3 BGR uint8 image, ground truth).

        `solids` None renders the empty room (truth then has NaN 3-D positions and no pixels).
        `board`: a calibration board's print and pose, drawn over the room and the performer
        (`hal.sim.board`).
        """
        w, h = self.size
        image = self.room_bgr.copy()
        sharp = self._room_sharp.copy() if solids is not None and self.sensor.blur_px > 0 else image
        labels = np.zeros((h, w), dtype=np.uint8)
        visible = np.zeros(len(BLOB_NAMES), dtype=np.int64)
        centroid = np.full((len(BLOB_NAMES), 2), np.nan)
        if solids is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                own, union, stats = self._draw(solids, sharp, labels)
            if union is not None:
                x0, y0, x1, y1 = union
                if sharp is not image:
                    self._blur_into(image, sharp, union)
                self._zbuf[y0:y1, x0:x1] = np.inf
                counts, sum_x, sum_y = stats
                idx = np.array(BLOB_PART_INDEX) + 1
                visible = counts[idx].astype(np.int64)
                seen = visible > 0
                centroid[seen, 0] = sum_x[idx][seen] / visible[seen]
                centroid[seen, 1] = sum_y[idx][seen] / visible[seen]
            blobs, joints = solids.blob_centres_m, solids.joints_m
        else:
            own = np.zeros(len(BLOB_NAMES), dtype=np.int64)
            blobs = np.full((len(BLOB_NAMES), 3), np.nan)
            joints = np.full((len(JOINT_NAMES), 3), np.nan)
        if board is not None:
            if sharp is image and self.sensor.blur_px > 0:
                sharp = self._room_sharp.copy()
            box = board[0].draw(sharp, self._rays, self.centre, board[1])
            if box is not None and sharp is not image:
                self._blur_into(image, sharp, box)
        image = self._sensor(image, seq, t_s)
        truth = Truth(t_s=float(t_s), camera=self.index, blob_centres_m=blobs.copy(), joints_m=joints.copy(),
                      visible_px=visible, own_px=own, centroid_px=centroid, labels=labels)
        return image, truth

# SPDX-License-Identifier: MIT
"""Drawing the virtual space (paper's RRM): the avatar, the ball, the pitch and the rig, headless.

    renderer = Renderer(RenderConfig(), rig=rig, scene=SceneConfig(), dims=BodyDims.from_height(1.75))
    image = renderer.draw(body, scene_state, Hud(fps=30.0, latency_ms=12.5))   # H×W×3 BGR uint8

`body` is a `host.body.BodyPositions` (`forward_kinematics(ik.pose, dims)`, or `body_of`), or None
(no subject yet); `scene_state` a `host.space.scene.SceneState` or None. `draw` is a pure function of its
arguments and the renderer's construction (it reads no clock); it returns a new image unless
`out` is given. `renderer.labels` then holds which part each pixel shows (`PART_NAMES` index,
`LABEL_BALL`, or `LABEL_NONE`), for tests and picking. A renderer keeps scratch buffers: use one
per thread. `render_pose(pose, dims, scene_state)` draws one frame from a `Pose` (for exporters).

The view is a virtual pinhole camera (`ViewCamera`, built with `CameraModel.looking_at`), by
default framing the whole pitch and the subject from their left and a little behind, from above.

How, and why this way (the budget: 30 fps at 1280×720 on one core, in numpy and OpenCV):

* Everything that does not move is drawn once, at construction, by casting every pixel's ray at
  the floor and the pitch's boards: the floor (the pitch's turf with mowing stripes, the studio
  floor around it, a grid and the pitch lines), the boards, the rig's cameras as frusta with
  their names, the HUD's panel. The same pass leaves a depth image (distance along each pixel's
  ray to the floor or a board, inf for the backdrop).
* Per frame: copy the backdrop and its depth, darken the soft floor shadows (ball, feet, body),
  then ray-cast each of the avatar's solids and the ball within its projected bounding box,
  against a per-pixel depth buffer that starts as the static depth. Occlusion is exact per
  pixel: between parts, by the boards, and by the floor (a foot through the floor is hidden).
* The avatar's 14 parts are capsules between their joints (the torso, the head and the feet with
  an elliptical cross-section in their part frame; the head gets a neck and a nose, the torso a
  pelvis, so that the figure reads). Each pixel is shaded from its exact surface normal by a
  fixed key light (Lambert, plus ambient and a small specular highlight), so the solids look
  round; the head's top and back are hair-coloured, so its facing shows.
* The ball is a white sphere with black pentagons at the 12 vertices of an icosahedron in the
  ball's own frame (`SceneState.orientation`), so its roll is visible.

Colours are BGR (OpenCV's order). Units: metres, pixels (OpenCV convention: (0, 0) is the centre
of the top-left pixel).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from hal.calibration import CameraModel, Rig
from host.body import (
    J_ENDS,
    J_HEAD,
    J_MIDS,
    J_NECK,
    J_ROOTS,
    J_TORSO,
    J_WRISTS,
    PART_NAMES,
    BodyDims,
    BodyPositions,
    Pose,
    forward_kinematics,
)
from host.space.scene import SceneConfig, SceneState

logger = logging.getLogger(__name__)

LABEL_NONE = -1
"""`Renderer.labels` value of a pixel showing no part and no ball (the backdrop)."""
LABEL_BALL = len(PART_NAMES)
"""`Renderer.labels` value of a pixel showing the ball (parts are 0..13, PART_NAMES order)."""

BGR = tuple[int, int, int]


def _colour(name: str, value: object) -> BGR:
    c = tuple(int(v) for v in value)  # type: ignore[union-attr]
    if len(c) != 3 or not all(0 <= v <= 255 for v in c):
        raise ValueError(f"{name} must be a BGR triple of 0-255, not {value!r}")
    return c  # type: ignore[return-value]


@dataclass(frozen=True)
class ViewCamera:
    """The virtual viewpoint: an undistorted pinhole camera of `size` (width, height px) at
    `position_m` looking at `target_m` (world m, z up) with horizontal field of view `hfov_deg`.
    The default frames the whole pitch (SceneConfig's 4 × 6 m) and the subject at the origin from
    their left and a little behind, 3.8 m up: a kick (towards +y) crosses the picture, and the
    rig's cameras (the arc in front of the subject) stand beyond the pitch, never between the view
    and the subject."""

    size: tuple[int, int] = (1280, 720)
    position_m: tuple[float, float, float] = (-6.4, -3.0, 3.8)
    target_m: tuple[float, float, float] = (0.0, 0.3, 0.2)
    hfov_deg: float = 55.0

    def __post_init__(self) -> None:
        w, h = (int(v) for v in self.size)
        if not (16 <= w <= 8192 and 16 <= h <= 8192):
            raise ValueError(f"ViewCamera.size must be (width, height) of 16-8192 px, not {self.size!r}")
        if not 5.0 <= self.hfov_deg <= 150.0:
            raise ValueError(f"ViewCamera.hfov_deg must be 5-150 degrees, not {self.hfov_deg!r}")
        pos, tgt = (tuple(float(v) for v in p) for p in (self.position_m, self.target_m))
        if len(pos) != 3 or len(tgt) != 3 or math.dist(pos, tgt) < 1e-3:
            raise ValueError("ViewCamera.position_m and target_m must be distinct 3-D points (m)")
        object.__setattr__(self, "size", (w, h))
        object.__setattr__(self, "position_m", pos)
        object.__setattr__(self, "target_m", tgt)

    @property
    def focal_px(self) -> float:
        return self.size[0] / 2.0 / math.tan(math.radians(self.hfov_deg) / 2.0)

    def model(self) -> CameraModel:
        """The view as a `hal.calibration.CameraModel` (no distortion)."""
        # Straight down has no "up" direction on the image: tilt the up vector for it.
        up = (0.0, 0.0, 1.0)
        d = np.subtract(self.target_m, self.position_m)
        if np.linalg.norm(np.cross(d / np.linalg.norm(d), up)) < 1e-6:
            up = (0.0, 1.0, 0.0)
        return CameraModel.looking_at("view", self.size, self.focal_px, self.position_m, self.target_m, up=up)


@dataclass(frozen=True)
class Palette:
    """Surface colours (BGR 0-255). Left limbs are tinted slightly blue and right limbs slightly
    red (`side_tint`), the mocap viewers' convention, so the operator can tell them apart."""

    shirt: BGR = (178, 112, 38)
    trousers: BGR = (82, 56, 44)
    skin: BGR = (128, 166, 222)
    hands: BGR = (112, 150, 232)
    hair: BGR = (32, 44, 62)
    shoes: BGR = (40, 70, 236)
    ball: BGR = (236, 238, 240)
    ball_patch: BGR = (34, 34, 38)
    turf: BGR = (64, 142, 74)
    turf_stripe: BGR = (56, 130, 66)
    studio_floor: BGR = (92, 96, 100)
    line: BGR = (236, 240, 240)
    grid: BGR = (124, 128, 132)
    board: BGR = (210, 214, 218)
    sky_top: BGR = (64, 50, 40)
    sky_bottom: BGR = (120, 108, 98)
    frustum: BGR = (40, 200, 255)
    hud_text: BGR = (245, 245, 245)
    hud_accent: BGR = (90, 230, 255)
    side_tint: float = 0.12

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            if name != "side_tint":
                object.__setattr__(self, name, _colour(f"Palette.{name}", getattr(self, name)))
        if not 0.0 <= self.side_tint <= 1.0:
            raise ValueError(f"Palette.side_tint must be in [0, 1], not {self.side_tint!r}")


@dataclass(frozen=True)
class RenderConfig:
    """How to draw. view: the virtual camera. grid_step_m: the floor grid's spacing (0: none).
    floor_extent_m: half-size of the studio floor drawn around the pitch. frusta: draw the rig's
    cameras; frustum_depth_m: how deep their pyramids reach. light_m: direction towards the key
    light (world, any length). ambient: the unlit share of brightness. shadows: soft floor
    shadows under the ball and the body. hud: draw the text panel. palette: the colours."""

    view: ViewCamera = field(default_factory=ViewCamera)
    grid_step_m: float = 0.5
    floor_extent_m: float = 9.0
    frusta: bool = True
    frustum_depth_m: float = 0.45
    light_m: tuple[float, float, float] = (-0.5, -0.8, 1.2)
    ambient: float = 0.38
    shadows: bool = True
    hud: bool = True
    palette: Palette = field(default_factory=Palette)

    def __post_init__(self) -> None:
        if not (self.grid_step_m == 0 or 0.05 <= self.grid_step_m <= 10):
            raise ValueError(f"RenderConfig.grid_step_m must be 0 (no grid) or 0.05-10 m, not {self.grid_step_m!r}")
        if not 1.0 <= self.floor_extent_m <= 100.0:
            raise ValueError(f"RenderConfig.floor_extent_m must be 1-100 m, not {self.floor_extent_m!r}")
        if not 0.05 <= self.frustum_depth_m <= 5.0:
            raise ValueError(f"RenderConfig.frustum_depth_m must be 0.05-5 m, not {self.frustum_depth_m!r}")
        light = np.asarray(self.light_m, dtype=np.float64)
        if light.shape != (3,) or not np.isfinite(light).all() or np.linalg.norm(light) < 1e-6:
            raise ValueError(f"RenderConfig.light_m must be a non-zero 3-vector, not {self.light_m!r}")
        if not 0.0 <= self.ambient <= 1.0:
            raise ValueError(f"RenderConfig.ambient must be in [0, 1], not {self.ambient!r}")
        object.__setattr__(self, "light_m", tuple(float(v) for v in light))


@dataclass(frozen=True)
class Hud:
    """The text panel's live figures: fps (the render rate), latency_ms (capture → solved of the
    pose drawn), pose (its index), note (one more line, e.g. "waiting for the subject")."""

    fps: float | None = None
    latency_ms: float | None = None
    pose: int | None = None
    note: str = ""


# -- the avatar's solids ---------------------------------------------------------------------------

@dataclass(frozen=True)
class _Solid:
    """A capsule: axis a → b (world m), cross-section radii ru, rv along the unit vectors u, v
    (⟂ the axis), end caps of axial radius rc. Drawn with `colour`; where the surface normal has
    a component above `tone_cut` along `tone_dir`, with `tone` instead (hair, shoe soles)."""

    a: np.ndarray
    b: np.ndarray
    u: np.ndarray
    v: np.ndarray
    ru: float
    rv: float
    rc: float
    colour: np.ndarray
    label: int
    tone: np.ndarray | None = None
    tone_dir: np.ndarray | None = None
    tone_cut: float = 0.0


def _perp(w: np.ndarray, hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit u ⟂ w, closest to `hint`, and v = w × u."""
    u = hint - w * float(hint @ w)
    n = float(np.linalg.norm(u))
    if n < 1e-6:
        alt = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = alt - w * float(alt @ w)
        n = float(np.linalg.norm(u))
    u = u / n
    return u, np.cross(w, u)


def _tinted(base: BGR, side: int, amount: float) -> np.ndarray:
    """`base` tinted towards blue (left, side −1) or red (right, +1) by `amount`; side 0 as is."""
    c = np.array(base, dtype=np.float32)
    if side:
        target = np.array((255.0, 90.0, 40.0) if side < 0 else (40.0, 60.0, 255.0), dtype=np.float32)
        c = c * (1.0 - amount) + target * amount
    return c


class _Avatar:
    """Builds the solids of one body from its joints and part frames, for a subject of `dims`."""

    def __init__(self, dims: BodyDims, palette: Palette) -> None:
        h = dims.height_m or (dims.torso_up_m + dims.torso_down_m) / 0.288
        self.h = h
        self.dims = dims
        p = palette
        t = p.side_tint
        self.c_shirt = [_tinted(p.shirt, s, t) for s in (0, -1, 1)]
        self.c_trousers = [_tinted(p.trousers, s, t) for s in (0, -1, 1)]
        self.c_skin = np.array(p.skin, dtype=np.float32)
        self.c_hands = [_tinted(p.hands, s, t * 0.6) for s in (0, -1, 1)]
        self.c_hair = np.array(p.hair, dtype=np.float32)
        self.c_shoes = [_tinted(p.shoes, s, t * 2.0) for s in (0, -1, 1)]

    def solids(self, body: BodyPositions) -> list[_Solid]:
        j, f, h = body.joints_m, body.part_frames, self.h
        d = self.dims
        out: list[_Solid] = []
        tx, ty, tz = f[0][:, 0], f[0][:, 1], f[0][:, 2]
        torso = j[J_TORSO]
        # Torso: an elliptical capsule from the hip line to just above the shoulders; a pelvis
        # across the hips in the trousers' colour.
        rc = 0.05 * h
        out.append(_Solid(torso - tz * (d.torso_down_m - rc), torso + tz * (d.torso_up_m + 0.012 * h - rc),
                          tx, ty, 0.088 * h, 0.058 * h, rc, self.c_shirt[0], 0))
        hips = j[J_ROOTS][2:4]
        out.append(_Solid(hips[0], hips[1], ty, tz, 0.05 * h, 0.045 * h, 0.045 * h, self.c_trousers[0], 0))
        # Head: a neck, the head (a little longer front to back, hair on top and back), a nose.
        hy, hz = f[1][:, 1], f[1][:, 2]
        neck, head = j[J_NECK], j[J_HEAD]
        out.append(_Solid(neck, neck + hz * 0.07 * h, tx, ty, 0.03 * h, 0.03 * h, 0.03 * h, self.c_skin, 1))
        hair_dir = 0.72 * hz - 0.69 * hy
        out.append(_Solid(head - hz * 0.012 * h, head + hz * 0.012 * h, f[1][:, 0], hy, 0.047 * h, 0.053 * h,
                          0.055 * h, self.c_skin, 1, tone=self.c_hair, tone_dir=hair_dir, tone_cut=0.05))
        nose = head + hy * 0.05 * h - hz * 0.004 * h
        out.append(_Solid(nose, nose + hy * 0.004 * h, tx, tz, 0.011 * h, 0.011 * h, 0.011 * h, self.c_skin, 1))
        roots, mids, wrists, ends = j[J_ROOTS], j[J_MIDS], j[J_WRISTS], j[J_ENDS]
        for limb in range(4):
            side = 1 if limb % 2 == 0 else 2        # colour index: 1 left, 2 right (LIMB_NAMES order)
            part = 2 + 3 * limb
            w1, w2, we = f[part], f[part + 1], f[part + 2]
            if limb < 2:  # arms: sleeves, then the hand along the forearm's axis
                out.append(self._limb(roots[limb], mids[limb], w1[:, 0], 0.031 * h, self.c_shirt[side], part))
                out.append(self._limb(mids[limb], wrists[limb], w2[:, 0], 0.025 * h, self.c_shirt[side], part + 1))
                axis = ends[limb] - wrists[limb]
                length = float(np.linalg.norm(axis))
                aw = axis / length if length > 1e-9 else -w2[:, 2]
                hu, hv = _perp(aw, we[:, 0])
                out.append(_Solid(wrists[limb] + aw * 0.02 * h, wrists[limb] + aw * 0.085 * h, hu, hv,
                                  0.026 * h, 0.014 * h, 0.02 * h, self.c_hands[side], part + 2))
            else:  # legs: trousers, then a flat foot from heel to toe in the foot's own frame
                out.append(self._limb(roots[limb], mids[limb], w1[:, 0], 0.047 * h, self.c_trousers[side], part))
                out.append(self._limb(mids[limb], wrists[limb], w2[:, 0], 0.034 * h, self.c_trousers[side], part + 1))
                fy, fz = we[:, 1], we[:, 2]
                foot = ends[limb]
                out.append(_Solid(foot - fy * 0.035 * h, foot + fy * 0.06 * h, we[:, 0], fz, 0.03 * h, 0.02 * h,
                                  0.024 * h, self.c_shoes[side], part + 2))
        return out

    @staticmethod
    def _limb(a: np.ndarray, b: np.ndarray, hint: np.ndarray, r: float, colour: np.ndarray, label: int) -> _Solid:
        axis = b - a
        n = float(np.linalg.norm(axis))
        w = axis / n if n > 1e-9 else np.array([0.0, 0.0, -1.0])
        u, v = _perp(w, hint)
        return _Solid(a, b, u, v, r, r, r, colour, label)


# -- the ball's pattern: black pentagons at an icosahedron's vertices -------------------------------

def _icosahedron() -> np.ndarray:
    """12×3 unit vertices of a regular icosahedron (the pentagon centres of a football)."""
    phi = (1.0 + math.sqrt(5.0)) / 2.0
    v = []
    for a in (-1.0, 1.0):
        for b in (-phi, phi):
            v += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    arr = np.array(v)
    return (arr / np.linalg.norm(arr, axis=1, keepdims=True)).astype(np.float32)


_PENTAGONS = _icosahedron()
# A truncated icosahedron's pentagon spans about 20° around its vertex (a third of the 63.4°
# between neighbouring vertices): a disc of that radius reads as a football.
_PATCH_COS = math.cos(math.radians(19.0))


# -- the renderer ------------------------------------------------------------------------------------

class Renderer:
    """Draws frames of the virtual space (module docstring). Construction precomputes the backdrop
    (about 0.1-0.3 s at 1280×720); `draw` is then cheap."""

    def __init__(self, config: RenderConfig = RenderConfig(), *, rig: Rig | None = None,
                 scene: SceneConfig = SceneConfig(), dims: BodyDims | None = None) -> None:
        self.config = config
        self.scene = scene
        self.dims = dims or BodyDims.from_height(1.75)
        self.camera = config.view.model()
        self.width, self.height = self.camera.size
        cam = self.camera
        self._R = cam.R
        self._t = cam.tvec.copy()
        self._K = cam.matrix.copy()
        self._origin = cam.centre
        self._light = np.asarray(config.light_m) / np.linalg.norm(config.light_m)
        self._avatar = _Avatar(self.dims, config.palette)
        self._rays = self._pixel_rays()                     # H×W×3 float32, unit world directions
        # The HUD panel: top right (the default view has the rig's cameras at the top left).
        bw, bh = min(440, self.width), min(100, self.height)
        self._hud_box = (max(0, self.width - bw - 12), min(12, self.height - bh), bw, bh)
        self.background, self._static_depth, self._floor = self._backdrop(rig)
        self._depth = np.empty_like(self._static_depth)
        self.labels = np.full((self.height, self.width), LABEL_NONE, dtype=np.int8)

    # -- geometry ------------------------------------------------------------------------------

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """N×3 world points (m) -> N×2 pixels of the view (NaN for points behind it)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        cam = pts @ self._R.T + self._t
        with np.errstate(divide="ignore", invalid="ignore"):
            px = (cam @ self._K.T)[:, :2] / cam[:, 2:3]
        px[cam[:, 2] <= 1e-6] = np.nan
        return px

    def _pixel_rays(self) -> np.ndarray:
        w, h = self.width, self.height
        xs = (np.arange(w, dtype=np.float64) - self._K[0, 2]) / self._K[0, 0]
        ys = (np.arange(h, dtype=np.float64) - self._K[1, 2]) / self._K[1, 1]
        d = np.empty((h, w, 3))
        d[..., 0] = xs[None, :]
        d[..., 1] = ys[:, None]
        d[..., 2] = 1.0
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        return (d @ self._R).astype(np.float32)           # camera -> world: Rᵀ·d, row form d·R

    def _segment(self, img: np.ndarray, p0: np.ndarray, p1: np.ndarray, colour: BGR, thickness: int = 1) -> None:
        """A 3-D segment (world m) as an anti-aliased line, clipped to the space in front of the view."""
        c0, c1 = (np.asarray(p, dtype=np.float64) @ self._R.T + self._t for p in (p0, p1))
        near = 0.05
        if c0[2] < near and c1[2] < near:
            return
        if c0[2] < near or c1[2] < near:
            k = (near - c0[2]) / (c1[2] - c0[2])
            cut = c0 + (c1 - c0) * k
            c0, c1 = (cut, c1) if c0[2] < near else (c0, cut)
        q0, q1 = ((self._K @ c)[:2] / c[2] for c in (c0, c1))
        lim = 1e5
        if np.abs(np.concatenate([q0, q1])).max() > lim:
            return
        shift = 4   # sub-pixel precision for cv2.line
        a = tuple(int(round(v * (1 << shift))) for v in q0)
        b = tuple(int(round(v * (1 << shift))) for v in q1)
        cv2.line(img, a, b, colour, thickness, cv2.LINE_AA, shift)

    # -- the static backdrop ---------------------------------------------------------------------

    def _backdrop(self, rig: Rig | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image H×W×3 uint8, depth H×W float32 m along each ray, floor H×W float32: 1 where the
        floor is the visible static surface, which is where shadows fall)."""
        cfg, pal, sc = self.config, self.config.palette, self.scene
        h, w = self.height, self.width
        d = self._rays.astype(np.float64)
        o = self._origin
        rows = np.linspace(0.0, 1.0, h)[:, None, None]
        sky = np.array(pal.sky_top) * (1 - rows) + np.array(pal.sky_bottom) * rows
        img = np.broadcast_to(sky, (h, w, 3)).copy()
        depth = np.full((h, w), np.inf)
        # Floor: z = 0, within the studio's extent.
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(d[..., 2] < -1e-9, -o[2] / d[..., 2], np.inf)
        fx, fy = o[0] + t_floor * d[..., 0], o[1] + t_floor * d[..., 1]
        ext = cfg.floor_extent_m
        floor = np.isfinite(t_floor) & (np.abs(fx) <= ext) & (np.abs(fy) <= ext)
        half_x, half_y = sc.pitch_m[0] / 2, sc.pitch_m[1] / 2
        pitch = floor & (np.abs(fx) <= half_x) & (np.abs(fy) <= half_y)
        stripe = pitch & (np.floor((np.where(pitch, fy, 0.0) + half_y) / 0.75) % 2 == 1)
        img[floor] = pal.studio_floor
        img[pitch] = pal.turf
        img[stripe] = pal.turf_stripe
        # Fade the far floor into the backdrop, as haze would, so the horizon is not a hard edge.
        fade = np.clip((t_floor - 12.0) / 10.0, 0.0, 1.0)[..., None]
        img = np.where(floor[..., None], img * (1 - fade) + sky * fade, img)
        depth[floor] = t_floor[floor]
        img = np.clip(img, 0, 255).astype(np.uint8)
        # Grid and pitch lines on the floor (drawn before the boards, which may hide them).
        if cfg.grid_step_m > 0:
            n = int(ext // cfg.grid_step_m)
            for k in range(-n, n + 1):
                v = k * cfg.grid_step_m
                for p0, p1 in (((v, -ext, 0.0), (v, ext, 0.0)), ((-ext, v, 0.0), (ext, v, 0.0))):
                    self._segment(img, np.array(p0), np.array(p1), pal.grid, 1)
        corners = np.array([(-half_x, -half_y, 0.0), (half_x, -half_y, 0.0), (half_x, half_y, 0.0),
                            (-half_x, half_y, 0.0)])
        for i in range(4):
            self._segment(img, corners[i], corners[(i + 1) % 4], pal.line, 2)
        self._segment(img, np.array((-half_x, 0.0, 0.0)), np.array((half_x, 0.0, 0.0)), pal.line, 2)
        circle = [np.array((0.6 * math.cos(a), 0.6 * math.sin(a), 0.0)) for a in np.linspace(0, 2 * math.pi, 49)]
        for p0, p1 in zip(circle, circle[1:]):
            self._segment(img, p0, p1, pal.line, 2)
        floor_mask = floor.copy()
        # Boards: the pitch's four walls, vertical rectangles wall_height_m high.
        wall_h = sc.wall_height_m
        board = np.array(pal.board, dtype=np.float64)
        walls = ((0, half_x, 1, half_y), (0, -half_x, 1, half_y), (1, half_y, 0, half_x), (1, -half_y, 0, half_x))
        for axis, pos, other, extent in walls:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (pos - o[axis]) / d[..., axis]
            z = o[2] + t * d[..., 2]
            q = o[other] + t * d[..., other]
            hit = (t > 0) & (z >= 0) & (z <= wall_h) & (np.abs(q) <= extent) & (t < depth)
            normal = np.zeros(3)
            normal[axis] = 1.0 if o[axis] > pos else -1.0     # the face the view sees
            lit = cfg.ambient + (1 - cfg.ambient) * max(0.0, float(normal @ self._light))
            top = z > wall_h - 0.03                   # a lighter capping rail
            shade = np.where(top, min(1.0, lit + 0.25), lit)
            img[hit] = np.clip(board[None, :] * shade[hit][:, None], 0, 255).astype(np.uint8)
            depth[hit] = t[hit]
            floor_mask &= ~hit
        if cfg.frusta and rig is not None:
            self._frusta(img, rig)
        if cfg.hud:
            x, y, bw, bh = self._hud_box
            roi = img[y:y + bh, x:x + bw]
            roi[:] = (roi.astype(np.uint16) * 2 // 5).astype(np.uint8)
        return img, depth.astype(np.float32), floor_mask.astype(np.float32)

    def _frusta(self, img: np.ndarray, rig: Rig) -> None:
        pal, depth_m = self.config.palette, self.config.frustum_depth_m
        for cam in rig:
            w, h = cam.size
            corners_px = np.array([(0.0, 0.0), (w - 1.0, 0.0), (w - 1.0, h - 1.0), (0.0, h - 1.0)])
            centre, dirs = cam.rays(corners_px)
            fwd = cam.forward
            far = centre + dirs * (depth_m / (dirs @ fwd))[:, None]   # a rectangle at depth_m
            for i in range(4):
                self._segment(img, centre, far[i], pal.frustum, 1)
                self._segment(img, far[i], far[(i + 1) % 4], pal.frustum, 2)
            # Image "up" marker: a small triangle on the top edge, so the camera's roll shows.
            top_mid = (far[0] + far[1]) / 2
            up = top_mid + (far[0] - far[3]) * 0.25
            self._segment(img, far[0] * 0.7 + far[1] * 0.3, up, pal.frustum, 1)
            self._segment(img, up, far[0] * 0.3 + far[1] * 0.7, pal.frustum, 1)
            px = self.project(centre[None])[0]
            if np.isfinite(px).all():
                org = (int(px[0]) + 6, int(px[1]) - 6)
                cv2.putText(img, cam.name, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
                cv2.putText(img, cam.name, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, pal.frustum, 1, cv2.LINE_AA)

    # -- per frame -------------------------------------------------------------------------------

    def draw(self, body: BodyPositions | None, scene: SceneState | None = None, hud: Hud | None = None,
             out: np.ndarray | None = None) -> np.ndarray:
        """One frame: H×W×3 BGR uint8 (into `out` when given, else a new array). Pure given the
        renderer (module docstring); `self.labels` holds the frame's per-pixel labels after."""
        img = out if out is not None else np.empty_like(self.background)
        np.copyto(img, self.background)
        np.copyto(self._depth, self._static_depth)
        self.labels.fill(LABEL_NONE)
        solids = self._avatar.solids(body) if body is not None else []
        if self.config.shadows:
            self._shadows(img, body, scene)
        if solids:
            boxes = self._boxes(solids)
            for solid, box in zip(solids, boxes):
                if box is not None:
                    self._cast_solid(img, solid, box)
        if scene is not None:
            self._cast_ball(img, scene)
        if self.config.hud:
            self._hud(img, body, scene, hud)
        return img

    def _boxes(self, solids: list[_Solid]) -> list[tuple[int, int, int, int] | None]:
        """Each solid's pixel bounding box (x0, y0, x1, y1, exclusive), None when off-screen."""
        corners = []
        for s in solids:
            w = s.b - s.a
            n = float(np.linalg.norm(w))
            w = w / n if n > 1e-12 else np.cross(s.u, s.v)
            ends = (s.a - w * s.rc, s.b + w * s.rc)
            corners.append([e + s.u * (i * s.ru) + s.v * (j * s.rv) for e in ends for i in (-1, 1) for j in (-1, 1)])
        pts = np.array(corners).reshape(-1, 3)
        cam = (pts @ self._R.T + self._t).reshape(len(solids), 8, 3)
        out: list[tuple[int, int, int, int] | None] = []
        for c in cam:
            if (c[:, 2] <= 0.05).any():
                out.append((0, 0, self.width, self.height))   # straddles the view: cast it everywhere
                continue
            px = (c @ self._K.T)[:, :2] / c[:, 2:3]
            x0, y0 = np.floor(px.min(axis=0)).astype(int)
            x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 1
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, self.width), min(y1, self.height)
            out.append((x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None)
        return out

    def _cast_solid(self, img: np.ndarray, s: _Solid, box: tuple[int, int, int, int]) -> None:
        """Ray-cast one capsule within `box` against the depth buffer and shade its visible pixels."""
        x0, y0, x1, y1 = box
        axis = s.b - s.a
        length = float(np.linalg.norm(axis))
        w = axis / length if length > 1e-12 else np.cross(s.u, s.v)
        # World -> capsule space, where the solid is the unit-radius capsule around z in [0, hz].
        M = np.stack([s.u / s.ru, s.v / s.rv, w / s.rc]).astype(np.float32)
        hz = length / s.rc
        o = (M @ (self._origin - s.a)).astype(np.float32)
        rays = self._rays[y0:y1, x0:x1].reshape(-1, 3)
        d = rays @ M.T
        dx, dy = d[:, 0], d[:, 1]
        a = dx * dx + dy * dy
        b = o[0] * dx + o[1] * dy
        c = o[0] * o[0] + o[1] * o[1] - 1.0
        disc = b * b - a * c
        idx = np.flatnonzero(disc > 0.0)
        if idx.size == 0:
            return
        d = d[idx]
        a, b, disc = a[idx], b[idx], disc[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        z = o[2] + t * d[:, 2]
        # Outside the cylinder's span the entry point is on the end cap that side points to.
        cap = ~((z >= 0.0) & (z <= hz))
        if cap.any():
            zc = np.where(z[cap] > hz, np.float32(hz), np.float32(0.0))
            dc = d[cap]
            oc_z = o[2] - zc
            bb = dc[:, 0] * o[0] + dc[:, 1] * o[1] + dc[:, 2] * oc_z
            aa = (dc * dc).sum(axis=1)
            cc = o[0] * o[0] + o[1] * o[1] + oc_z * oc_z - 1.0
            dd = bb * bb - aa * cc
            tc = np.where(dd > 0.0, (-bb - np.sqrt(np.maximum(dd, 0.0))) / aa, np.inf)
            t[cap] = tc
        else:
            zc = None
        win = (t > 0.0) & (t < self._depth[y0:y1, x0:x1].reshape(-1)[idx])
        if not win.any():
            return
        sel = idx[win]
        t = t[win]
        # Surface normal in capsule space (from the axis point, or the cap centre), then world.
        p = o[None, :] + t[:, None] * d[win]
        if zc is not None:
            pz = np.clip(p[:, 2], 0.0, hz)
            p[:, 2] -= pz
        else:
            p[:, 2] = 0.0
        n = p @ M
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        colour = self._shade(n, rays[sel], s.colour, s.tone, s.tone_dir, s.tone_cut)
        self._write(box, sel, t, colour, s.label, img)

    def _write(self, box: tuple[int, int, int, int], sel: np.ndarray, t: np.ndarray, colour: np.ndarray, label: int,
               img: np.ndarray) -> None:
        """Store depth, colour and label of the box's pixels `sel` (ascending flat indices)."""
        x0, y0, x1, y1 = box
        # A box is a strided view of the buffers (a reshape of it would copy): write through a
        # boolean mask, whose row-major order is the order of the ascending indices.
        mask = np.zeros((y1 - y0) * (x1 - x0), dtype=bool)
        mask[sel] = True
        mask = mask.reshape(y1 - y0, x1 - x0)
        self._depth[y0:y1, x0:x1][mask] = t
        img[y0:y1, x0:x1][mask] = colour
        self.labels[y0:y1, x0:x1][mask] = label

    def _shade(self, n: np.ndarray, view: np.ndarray, colour: np.ndarray, tone: np.ndarray | None = None,
               tone_dir: np.ndarray | None = None, tone_cut: float = 0.0) -> np.ndarray:
        """N×3 unit normals, N×3 unit view rays -> N×3 uint8 BGR: ambient + Lambert + highlight."""
        light = self._light.astype(np.float32)
        amb = self.config.ambient
        lam = np.maximum(n @ light, 0.0)
        half = light[None, :] - view
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = np.maximum((n * half).sum(axis=1), 0.0) ** 24 * 70.0
        k = amb + (1.0 - amb) * lam
        if tone is not None and tone_dir is not None:
            mask = (n @ tone_dir.astype(np.float32)) > tone_cut
            base = np.where(mask[:, None], tone[None, :], colour[None, :])
        else:
            base = colour[None, :]
        out = base * k[:, None] + spec[:, None]
        return np.clip(out, 0, 255).astype(np.uint8)

    def _cast_ball(self, img: np.ndarray, scene: SceneState) -> None:
        r = self.scene.ball_radius_m
        centre = np.asarray(scene.ball_m, dtype=np.float64)
        cam = self._R @ centre + self._t
        if cam[2] <= r + 0.05:
            return
        px = self._K @ cam
        cx, cy = px[0] / px[2], px[1] / px[2]
        rad = self._K[0, 0] * r / math.sqrt(max(cam[2] ** 2 - r * r, 1e-9)) + 2
        x0, y0 = max(int(cx - rad), 0), max(int(cy - rad), 0)
        x1, y1 = min(int(cx + rad) + 2, self.width), min(int(cy + rad) + 2, self.height)
        if x1 <= x0 or y1 <= y0:
            return
        rays = self._rays[y0:y1, x0:x1].reshape(-1, 3)
        oc = (self._origin - centre).astype(np.float32)
        b = rays @ oc
        c = float(oc @ oc) - r * r
        disc = b * b - c
        idx = np.flatnonzero(disc > 0.0)
        if idx.size == 0:
            return
        t = -b[idx] - np.sqrt(disc[idx])
        win = (t > 0.0) & (t < self._depth[y0:y1, x0:x1].reshape(-1)[idx])
        if not win.any():
            return
        sel, t = idx[win], t[win]
        n = (oc[None, :] + t[:, None] * rays[sel]) / np.float32(r)
        local = n @ scene.orientation_matrix.astype(np.float32)   # ball frame: Oᵀ·n, row form n·O
        patch = (local @ _PENTAGONS.T).max(axis=1) > _PATCH_COS
        pal = self.config.palette
        base = np.where(patch[:, None], np.array(pal.ball_patch, np.float32), np.array(pal.ball, np.float32))
        amb = self.config.ambient
        lam = np.maximum(n @ self._light.astype(np.float32), 0.0)
        out = base * (amb + (1 - amb) * lam)[:, None]
        self._write((x0, y0, x1, y1), sel, t, np.clip(out, 0, 255).astype(np.uint8), LABEL_BALL, img)

    def _shadows(self, img: np.ndarray, body: BodyPositions | None, scene: SceneState | None) -> None:
        """Soft floor shadows: discs below the ball, the feet and the body, lighter with height."""
        blobs: list[tuple[float, float, float, float, float]] = []   # x, y, radius, height, strength
        if scene is not None:
            x, y, z = scene.ball_m
            blobs.append((x, y, self.scene.ball_radius_m * 0.95, z - self.scene.ball_radius_m, 0.5))
        if body is not None:
            j = body.joints_m
            t = j[J_TORSO]
            blobs.append((t[0], t[1], 0.2 * self._avatar.h, max(0.0, t[2] - 1.0), 0.28))
            for foot in j[J_ENDS][2:4]:
                blobs.append((foot[0], foot[1], 0.06 * self._avatar.h, max(0.0, foot[2] - 0.03), 0.45))
        for x, y, radius, height, strength in blobs:
            spread = radius * (1.0 + 0.6 * height)
            k = strength / (1.0 + 2.5 * height)
            if k < 0.03:
                continue
            ring = np.array([(x + spread * math.cos(a), y + spread * math.sin(a), 0.0)
                             for a in np.linspace(0, 2 * math.pi, 24, endpoint=False)])
            px = self.project(ring)
            if not np.isfinite(px).all():
                continue
            x0, y0 = np.floor(px.min(axis=0)).astype(int) - 2
            x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 3
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, self.width), min(y1, self.height)
            if x1 <= x0 or y1 <= y0:
                continue
            mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
            pts = np.round((px - (x0, y0)) * 16).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_AA, 4)
            mask = cv2.blur(mask, (5, 5))
            roi = img[y0:y1, x0:x1]
            keep = 1.0 - (mask.astype(np.float32) * (k / 255.0)) * self._floor[y0:y1, x0:x1]
            roi[:] = (roi * keep[..., None]).astype(np.uint8)

    def _hud(self, img: np.ndarray, body: BodyPositions | None, scene: SceneState | None, hud: Hud | None) -> None:
        pal = self.config.palette
        hud = hud or Hud()
        kicks = scene.kicks if scene is not None else 0
        lines = [(f"kicks {kicks}" + (f"   last {scene.last_kick_speed_mps:.1f} m/s"
                                      if scene is not None and scene.last_kick_t_s is not None else ""),
                  pal.hud_accent, 0.8)]
        figures = []
        if hud.fps is not None:
            figures.append(f"render {hud.fps:.1f} fps")
        if hud.latency_ms is not None:
            figures.append(f"latency {hud.latency_ms:.1f} ms")
        if hud.pose is not None:
            figures.append(f"pose {hud.pose}")
        if scene is not None:
            figures.append(f"ball {scene.speed_mps:.1f} m/s")
        lines.append(("   ".join(figures), pal.hud_text, 0.55))
        note = hud.note or ("waiting for the subject" if body is None else "")
        if note:
            lines.append((note, pal.hud_text, 0.55))
        x, y = self._hud_box[0] + 14, self._hud_box[1] + 32
        for text, colour, scale in lines:
            cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 2 if scale > 0.6 else 1,
                        cv2.LINE_AA)
            y += 28


def body_of(pose: Pose, dims: BodyDims) -> BodyPositions:
    """The joints and part frames to draw for `pose` (forward kinematics)."""
    return forward_kinematics(pose, dims)


def render_pose(pose: Pose | None, dims: BodyDims, scene: SceneState | None = None, hud: Hud | None = None, *,
                renderer: Renderer | None = None) -> np.ndarray:
    """One frame for `pose` (None: no subject) and `scene` (H×W×3 BGR uint8). For a sequence pass
    one `renderer` (built with the same `dims`): constructing one costs a fraction of a second."""
    renderer = renderer or Renderer(dims=dims)
    return renderer.draw(body_of(pose, dims) if pose is not None else None, scene, hud)

# SPDX-License-Identifier: MIT
"""The simulated world behind ``sim://``: rig, room, lights, performer and motion, from URL options.

    world = World.from_url("sim://?motion=walk&cameras=5")
    truth = world.truth_3d(1.25)                  # 3-D blob centres and joints at t = 1.25 s
    renderer = world.renderer(2)                  # camera 2 of the rig
    image, truth2d = renderer.render(world.solids(1.25), 1.25, seq=0)

Scene time: frame ``seq`` of every camera shows the instant ``t_s = seq / fps`` after the start
instant ``t0_ns`` (CLOCK_MONOTONIC), so processes given the same ``t0_ns`` agree. Everything here
is deterministic: the same options give the same frames, bit for bit, in any process (of one
build of numpy and OpenCV).

URL options (`SIM_SCHEME`, the one declaration; `hal.camera.simulated` serves it):

camera, cameras, rig        which camera; the default rig is `hal.calibration.arc_rig(cameras)`
                            (640×480, a front arc); ``rig=PATH`` loads a calibration TOML instead
motion                      exercise | kick | walk | idle (`hal.sim.motions`) or a BVH file path
                            (`hal.sim.clip`; relative paths from the working directory)
height                      performer stature (m): 1.75 for built-in motions, the clip's own for
                            BVH clips (given, it scales the clip)
in_place, bvh_up, bvh_unit  BVH conversion: remove travel (auto: when it exceeds 1 m), the file's
                            up axis and metres per unit (auto: from the joint naming scheme)
performer                   off renders the empty room (for background models)
cap                         the performer wears a cyan cap over the whole head
board, board_path           a calibration board (`hal.intrinsics.Board` form) drawn in the room,
                            waved through the cameras' volume, lying on the floor at the origin, or
                            held near this camera (`hal.sim.board`); with a board the performer is
                            off unless given
seed, noise, flicker        sensor noise seed and sigma (DN), global flicker amplitude
fps, rate, t0_ns            frame rate, pacing (realtime | max) and start instant (camera only)
start                       t0 (at t0_ns) or host: the scene starts once every camera is ready
phase                       when in the frame period this camera captures (camera only): 0 for
                            triggered cameras, a fraction or "random" for free-running ones
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hal.calibration import Rig, arc_rig
from hal.errors import BadURL, ConfigError
from hal.intrinsics import Board
from hal.sim.board import BoardPath, BoardPose, BoardPrint
from hal.sim.clip import ClipMotion
from hal.sim.light import CAP, Lighting, Wardrobe
from hal.sim.motions import PROCEDURAL, ProceduralMotion
from hal.sim.performer import Body, Pose, Solids
from hal.sim.render import CameraRenderer, Sensor
from hal.sim.room import Room
from hal.sim.truth import BLOB_NAMES, JOINT_NAMES, Truth3D
from hal.url import DeviceURL, Opt, Scheme, parse

SIM_SCHEME = Scheme(
    name="sim",
    summary="the simulated studio: a performer in a textured room, with exact ground truth",
    options={
        "camera": Opt(int, 0, "index of this camera in the rig", min=0, max=255),
        "cameras": Opt(int, 4, "cameras in the default arc rig", min=1, max=16),
        "rig": Opt(str, "", "rig calibration TOML instead of the default arc"),
        "motion": Opt(str, "exercise", "exercise|kick|walk|idle or a .bvh file"),
        "height": Opt(float, None, "performer stature m; 1.75, or a BVH clip's own", min=0.5, max=2.5),
        "performer": Opt(bool, True, "off renders the empty room (default off when a board is drawn)"),
        "cap": Opt(bool, False, "the performer wears a cyan cap over the whole head (a head class of its own)"),
        "board": Opt(str, "", "a calibration board to draw, e.g. charuco:5x7:0.15:0.11 or chessboard:9x6:0.1"),
        "board_path": Opt(str, "wave", "the board waved through the cameras' volume (poses: held still at "
                                       "each pose, for free-running cameras), or lying on the floor at the "
                                       "origin, or held near this camera (its intrinsics)",
                          choices=("wave", "poses", "floor", "near")),
        "seed": Opt(int, 0, "sensor noise seed", min=0),
        "noise": Opt(float, 2.0, "sensor noise sigma DN", min=0.0, max=50.0),
        "flicker": Opt(float, 0.0, "global gain flicker amplitude", min=0.0, max=0.5),
        "fps": Opt(float, 30.0, "frames per second", min=1.0, max=240.0),
        "rate": Opt(str, "realtime", "realtime paces like a camera; max renders as fast as it can",
                    choices=("realtime", "max")),
        "t0_ns": Opt(int, None, "start instant, CLOCK_MONOTONIC ns (the host's, when the edge syncs with one); "
                                "default: when opened", min=0),
        "start": Opt(str, "t0", "t0: the scene starts at t0_ns; host: where the host's timeline places it, once "
                                "every camera of its rig is ready (the edge's clock sync; t0_ns is then not given)",
                     choices=("t0", "host")),
        "phase": Opt(str, "0", "capture phase, a fraction of the frame period in [0, 1) (free-running cameras), "
                               "or random (from seed and camera)"),
        "in_place": Opt(str, "auto", "BVH: remove horizontal travel", choices=("auto", "on", "off")),
        "bvh_up": Opt(str, "auto", "BVH file's up axis", choices=("auto", "x", "y", "z")),
        "bvh_unit": Opt(float, 0.0, "BVH metres per file unit; 0 = from the naming scheme", min=0.0, max=10.0),
    },
)


@dataclass(frozen=True)
class SimConfig:
    """What a sim:// URL says about the world (the camera's pacing options aside).

    motion: a PROCEDURAL name or a BVH path. height_m: None = 1.75 m for procedural motions, the
    clip's own for BVH. rig: "" = `arc_rig(cameras)`. in_place: None = auto. bvh_up: None = auto.
    bvh_unit_m: None = from the naming scheme.
    """

    motion: str = "exercise"
    height_m: float | None = None
    performer: bool = True
    seed: int = 0
    noise_dn: float = 2.0
    flicker: float = 0.0
    fps: float = 30.0
    cameras: int = 4
    rig: str = ""
    in_place: bool | None = None
    bvh_up: str | None = None
    bvh_unit_m: float | None = None
    board: str = ""
    board_path: str = "wave"
    board_camera: int = 0
    cap: bool = False

    def __post_init__(self) -> None:
        if not self.is_clip and self.motion not in PROCEDURAL:
            raise ValueError(f"motion={self.motion!r} is not one of {'|'.join(PROCEDURAL)} or a .bvh file path")
        if self.height_m is not None and not 0.5 <= self.height_m <= 2.5:
            raise ValueError(f"height={self.height_m} is outside 0.5–2.5 m")
        if not 1 <= self.cameras <= 16:
            raise ValueError(f"cameras={self.cameras} is outside 1–16")
        if not 1.0 <= self.fps <= 240.0:
            raise ValueError(f"fps={self.fps} is outside 1–240")
        if self.bvh_up not in (None, "x", "y", "z"):
            raise ValueError(f"bvh_up={self.bvh_up!r} is not x, y or z")
        if self.bvh_unit_m is not None and not self.bvh_unit_m > 0:
            raise ValueError(f"bvh_unit={self.bvh_unit_m} must be positive")
        Sensor(self.noise_dn, self.flicker)  # validates
        if self.board:
            try:
                Board.parse(self.board)
            except ConfigError as exc:
                raise ValueError(str(exc)) from None

    @property
    def is_clip(self) -> bool:
        return self.motion.lower().endswith(".bvh")

    @classmethod
    def from_url(cls, url: DeviceURL) -> "SimConfig":
        """From a parsed sim:// URL; cross-option errors raise BadURL naming the option."""
        o = url.options
        if o["rig"] and "cameras" in url.given:
            raise bad_url(url.text, "give either rig=PATH or cameras=N, not both")
        auto = {"auto": None, "on": True, "off": False}
        try:
            performer = o["performer"] if (not o["board"] or "performer" in url.given) else False
            return cls(motion=o["motion"], height_m=o["height"], performer=performer, seed=o["seed"],
                       noise_dn=o["noise"], flicker=o["flicker"], fps=o["fps"], cameras=o["cameras"], rig=o["rig"],
                       in_place=auto[o["in_place"]], bvh_up=None if o["bvh_up"] == "auto" else o["bvh_up"],
                       bvh_unit_m=o["bvh_unit"] or None, board=o["board"], board_path=o["board_path"],
                       board_camera=o["camera"], cap=o["cap"])
        except ValueError as exc:
            raise bad_url(url.text, str(exc)) from None


def bad_url(text: str, why: str) -> BadURL:
    """A BadURL in hal.url's format for a sim:// URL."""
    return BadURL(f"bad camera URL {text!r}: {why}; expected {SIM_SCHEME.form()}")


class World:
    """Rig, room, lights and the performer's motion. Cheap to query; renderers are made per camera.

    motion: a `ProceduralMotion` or a `ClipMotion` (both give ``pose_and_solids(t_s)``); with
    ``performer=off`` nothing is drawn and the 3-D truth is NaN. The room is the default one,
    grown if a rig camera stands outside it.
    """

    def __init__(self, config: SimConfig = SimConfig(), *, rig: Rig | None = None, room: Room = Room(),
                 lighting: Lighting = Lighting(), wardrobe: Wardrobe = Wardrobe()) -> None:
        self.config = config
        self.lighting = lighting
        self.wardrobe = replace(wardrobe, cap=CAP) if config.cap and wardrobe.cap is None else wardrobe
        if rig is None:
            rig = Rig.load(config.rig) if config.rig else arc_rig(config.cameras)
        self.rig = rig
        self.room = room.enclosing(np.array([c.centre for c in rig]))
        self._motion = self._load_motion(config)
        self._cache_t: float | None = None
        self._cache: tuple[Pose, Solids] | None = None
        self.board: Board | None = Board.parse(config.board) if config.board else None
        self._board_print = BoardPrint(self.board) if self.board else None
        self.board_path = (BoardPath.for_rig(rig, config.board_path, self.board, config.board_camera)
                           if self.board else None)

    @staticmethod
    def _load_motion(config: SimConfig) -> ProceduralMotion | ClipMotion:
        if config.is_clip:
            path = Path(config.motion).expanduser()
            if not path.is_file():
                raise ConfigError(f"BVH file {path}: not found; give motion=PATH of an existing .bvh file "
                                  f"(relative paths start at {Path.cwd()})")
            return ClipMotion.load(path, up=config.bvh_up, unit_m=config.bvh_unit_m, in_place=config.in_place,
                                   height_m=config.height_m)
        return ProceduralMotion(config.motion, Body(config.height_m or 1.75))

    @classmethod
    def from_url(cls, url: str | DeviceURL) -> "World":
        """The world a sim:// URL describes (its camera and pacing options are not used here)."""
        parsed = url if isinstance(url, DeviceURL) else parse(url, {"sim": SIM_SCHEME}, kind="camera")
        return cls(SimConfig.from_url(parsed))

    @property
    def motion(self) -> ProceduralMotion | ClipMotion:
        return self._motion

    @property
    def body(self) -> Body:
        return self._motion.body

    def scene_time_s(self, seq: int) -> float:
        """Scene time of frame `seq`: seq / fps."""
        return seq / self.config.fps

    def pose_and_solids(self, t_s: float) -> tuple[Pose, Solids]:
        """The performer's skeleton and solids at `t_s` (the last instant asked for is cached)."""
        t_s = float(t_s)
        if self._cache_t != t_s or self._cache is None:
            self._cache = self._motion.pose_and_solids(t_s)
            self._cache_t = t_s
        return self._cache

    def solids(self, t_s: float) -> Solids | None:
        """The solids to render at `t_s`, None with performer=off."""
        return self.pose_and_solids(t_s)[1] if self.config.performer else None

    def board_at(self, t_s: float) -> tuple[BoardPrint, BoardPose] | None:
        """The board's print and its pose at `t_s` (for `CameraRenderer.render`), None without one."""
        if self._board_print is None or self.board_path is None:
            return None
        return self._board_print, self.board_path.pose(t_s)

    def truth_3d(self, t_s: float) -> Truth3D:
        """3-D ground truth at scene time `t_s` without rendering (NaN with performer=off)."""
        if not self.config.performer:
            return Truth3D(float(t_s), np.full((len(BLOB_NAMES), 3), np.nan), np.full((len(JOINT_NAMES), 3), np.nan))
        solids = self.pose_and_solids(t_s)[1]
        return Truth3D(float(t_s), solids.blob_centres_m.copy(), solids.joints_m.copy())

    def truth_3d_at(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T×6×3 blob centres, T×12×3 joints) at each of `times_s`."""
        out = [self.truth_3d(t) for t in np.asarray(times_s, dtype=np.float64).ravel()]
        return np.array([o.blob_centres_m for o in out]), np.array([o.joints_m for o in out])

    def renderer(self, camera: int) -> CameraRenderer:
        """A renderer for rig camera `camera` (ray-casts the room: about 0.3 s at 640×480)."""
        cam = self.rig[camera]
        if cam.centre[2] <= 0:
            raise ConfigError(f"rig camera {cam.name!r} is at z = {cam.centre[2]:.2f} m, below the floor; the "
                              "simulator's world has z up and the floor at z = 0")
        return CameraRenderer(cam, index=camera, seed=self.config.seed, room=self.room, lighting=self.lighting,
                              wardrobe=self.wardrobe, sensor=Sensor(self.config.noise_dn, self.config.flicker))


def frame_instant_ns(t0_ns: int, seq: int, fps: float) -> int:
    """Capture instant of frame `seq`: t0_ns + seq / fps seconds, rounded to the nanosecond."""
    return int(t0_ns) + int(round(seq * 1e9 / fps))


def first_seq_at_or_after(t0_ns: int, now_ns: int, fps: float) -> int:
    """The smallest seq ≥ 0 whose capture instant is at or after `now_ns`."""
    if now_ns <= t0_ns:
        return 0
    seq = max(0, math.ceil((now_ns - t0_ns) * fps / 1e9))
    while seq > 0 and frame_instant_ns(t0_ns, seq - 1, fps) >= now_ns:
        seq -= 1
    while frame_instant_ns(t0_ns, seq, fps) < now_ns:
        seq += 1
    return seq


def capture_phase(text: str, seed: int, camera: int, url: str = "") -> float:
    """The ``phase`` option as a fraction of the frame period in [0, 1): a number, or "random",
    which is drawn from `seed` and `camera` (the same in every process, different per camera)."""
    if text.strip().lower() == "random":
        digest = hashlib.blake2b(f"phase:{seed}:{camera}".encode(), digest_size=8).digest()
        return int.from_bytes(digest, "little") / 2.0**64
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value < 1.0:
        raise bad_url(url or f"sim://?phase={text}", f"phase={text!r} is not a fraction of the frame period in "
                                                     f"[0, 1) or random")
    return value

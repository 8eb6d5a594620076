# SPDX-License-Identifier: MIT
"""An edge agent's configuration: `EdgeConfig`, read from TOML, overridden from the command line.

One file per camera PC (``deploy/edge/edge-cam0.toml`` is the example; the systemd unit reads
``/etc/blobcap/edge-<instance>.toml``)::

    camera = "v4l2:///dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_ABC-video-index0?fourcc=MJPG&width=640&height=480&fps=30"
    camera_id = 0                          # this camera's index in the rig: the packets' camera id
    host = "udp://192.168.1.10:5005"       # where the blob packets go (file://PATH: into a packet log)
    background = "cam0-background.npz"     # `blobcap-edge background capture` wrote it
    colours = "colours.toml"               # `blobcap-edge colours learn` wrote it
    key = "rig.key"                        # the rig key (`blobcap-host key new`; mode 0600)
    # processing_size = [320, 240]         # px, what 2DPM works at; default: the camera's aspect at
                                           # about 320×240's area (the paper's size), e.g. 208×368 portrait
    # calibrated_size = [640, 480]         # px of the blob centroids; default: the camera's frame size
    stats_interval_s = 5.0                 # a stats line this often
    reopen_initial_s = 0.5                 # a failed camera is reopened after this,
    reopen_max_s = 5.0                     # doubling up to this between attempts

    [tracker]                              # edge.blobs.TrackerConfig, field by field
    # ...

Every key is optional in the file; what it leaves out the command line gives (``--camera``,
``--host``, ...), and command-line options override file values (`override`, which is
``dataclasses.replace``). `EdgeConfig.require` then says what is still missing. Relative paths in
a file are relative to the file's directory, so a config and its models can move together;
relative paths on the command line are relative to the working directory. The file is read by
`hal.config.from_table` (the fields and their types are the format): unknown keys, wrong types
and bad values raise `ConfigError` naming the file and the key, on one line.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge.blobs import TrackerConfig
from hal import link, tomlw
from hal.config import from_table
from hal.errors import ConfigError
from hal.camera import parse_camera_url
from hal.url import parse

__all__ = ["EdgeConfig", "load_config", "override", "parse_size", "DEFAULT_PROCESSING_SIZE"]

DEFAULT_PROCESSING_SIZE = (320, 240)
_MAX_PX = 65535  # the wire's image size fields are uint16


# ASCII digits only, and few: str.isdigit() also passes "²" (which int() refuses) and 5000-digit
# numbers (beyond int()'s limit for strings); either was a ValueError traceback, not this line.
_SIZE_TEXT = re.compile(r"\s*([0-9]{1,9})\s*x\s*([0-9]{1,9})\s*", re.ASCII)


def parse_size(text: str, name: str = "size") -> tuple[int, int]:
    """``"320x240"`` (or ``320×240``) -> (320, 240). Raises ConfigError naming `name`."""
    m = _SIZE_TEXT.fullmatch(str(text).lower().replace("×", "x"))
    if m is None:
        raise ConfigError(f"{name} = {_shown(text)} is not WIDTHxHEIGHT in pixels, e.g. 320x240")
    return _size(name, (int(m[1]), int(m[2])))


def _shown(value: Any, limit: int = 60) -> str:
    """`value`'s repr cut to fit an error line (a file may hold a 5000-digit number)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _size(name: str, value: Any) -> tuple[int, int]:
    if isinstance(value, str):
        return parse_size(value, name)
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{name} = {_shown(value)} is not [WIDTH, HEIGHT] in pixels, e.g. [320, 240]")
    w, h = value
    if not (1 <= w <= _MAX_PX and 1 <= h <= _MAX_PX):
        raise ConfigError(f"{name} = {list(value)} is out of range: width and height must be 1..{_MAX_PX} px")
    return int(w), int(h)


def _file_size(value: Any) -> tuple[int, int]:
    """A size as a config file gives it: [WIDTH, HEIGHT], or "WIDTHxHEIGHT" as on the command
    line; the range is `__post_init__`'s check, for both."""
    if isinstance(value, str):
        m = _SIZE_TEXT.fullmatch(value.lower().replace("×", "x"))
        if m is None:
            raise ValueError(f"{_shown(value)} is not WIDTHxHEIGHT in pixels, e.g. 320x240")
        return int(m[1]), int(m[2])
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise ValueError(f"expected [WIDTH, HEIGHT] in pixels, e.g. [320, 240], got {_shown(value)}")
    return value[0], value[1]


_SIZE_FIELD = {"read": _file_size}


def processing_size_for(camera_size: tuple[int, int], given: tuple[int, int] | None = None,
                        ) -> tuple[tuple[int, int], str | None]:
    """The size (width, height px) 2DPM works at for a camera of `camera_size`, and a warning
    or None. `given` None: the camera's own aspect ratio at about the area of 320×240 (the
    paper's processing size; a 640×480 camera gets exactly that, a portrait 1088×1920 one
    208×368), even numbers, never larger than the camera. A `given` size whose aspect differs
    from the camera's by more than 2 % squeezes every blob (a round head becomes an ellipse and
    k-means' distances stretch one way): it is used, with a warning naming the size that keeps
    the aspect."""
    cw, ch = (int(v) for v in camera_size)
    area = DEFAULT_PROCESSING_SIZE[0] * DEFAULT_PROCESSING_SIZE[1]
    scale = min(1.0, math.sqrt(area / (cw * ch)))
    auto = (max(2, 2 * round(cw * scale / 2)), max(2, 2 * round(ch * scale / 2)))
    if given is None:
        return auto, None
    gw, gh = (int(v) for v in given)
    squeeze = (gw / gh) / (cw / ch)
    if abs(squeeze - 1.0) > 0.02:
        return (gw, gh), (f"processing_size {gw}x{gh} changes the camera's {cw}x{ch} aspect by "
                          f"{max(squeeze, 1 / squeeze):.2f}:1, squeezing every blob; leave it out for {auto[0]}x{auto[1]} "
                          f"(the camera's aspect), or give a size of the camera's aspect")
    return (gw, gh), None


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise ConfigError(f"{name} = {value!r} is not a number")
    return float(value)


@dataclass(frozen=True)
class EdgeConfig:
    """How one edge agent runs. Sizes are (width, height) px; times are seconds.

    camera: camera URL (which device). camera_id: the camera's index in the rig, sent in every
    packet (0..65535). host: link URL the packets go to (``udp://HOST:PORT``; ``mem://NAME`` in
    tests). background, colours: model files. key: the rig key file the agent signs with (None:
    unsigned, which a host with a key refuses). processing_size: what 2DPM works at; None = the
    camera's own aspect at about the paper's 320×240 area (`processing_size_for`).
    calibrated_size: the image size the rig calibration refers to, i.e. the pixel frame of the
    centroids on the wire; None = the camera's frame size. stats_interval_s: how often a stats line
    is logged. reopen_initial_s, reopen_max_s: a failed camera is reopened after reopen_initial_s,
    the wait doubling per failed attempt up to reopen_max_s. tracker: 2DPM's parameters.

    Empty strings and None mean "not given": a file or the command line fills them in, and
    `require` checks that nothing the agent needs is missing.
    """

    camera: str = ""
    camera_id: int | None = None
    host: str = ""
    background: Path | None = None
    colours: Path | None = None
    key: Path | None = None
    processing_size: tuple[int, int] | None = field(default=None, metadata=_SIZE_FIELD)
    calibrated_size: tuple[int, int] | None = field(default=None, metadata=_SIZE_FIELD)
    stats_interval_s: float = 5.0
    reopen_initial_s: float = 0.5
    reopen_max_s: float = 5.0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    def __post_init__(self) -> None:
        # Normalise what TOML and the command line hand us (lists, strings), so that equal
        # configurations compare equal; frozen, hence object.__setattr__.
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        for name in ("camera", "host"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"{name} = {getattr(self, name)!r} is not a URL string")
        if self.camera:
            parse_camera_url(self.camera)  # its options too: a typo is named before anything loads
        if self.host:
            parse(self.host, link.SENDER_SCHEMES, kind="host link")
        if self.camera_id is not None and (isinstance(self.camera_id, bool) or not isinstance(self.camera_id, int)
                                           or not 0 <= self.camera_id <= 65535):
            raise ConfigError(f"camera_id = {self.camera_id!r} is not an integer 0..65535 (the camera's index in the rig)")
        for name in ("background", "colours", "key"):
            value = getattr(self, name)
            if value is not None:
                if not isinstance(value, (str, Path)) or not str(value):
                    raise ConfigError(f"{name} = {value!r} is not a file path")
                put(name, Path(value))
        if self.processing_size is not None:
            put("processing_size", _size("processing_size", self.processing_size))
        if self.calibrated_size is not None:
            put("calibrated_size", _size("calibrated_size", self.calibrated_size))
        for name in ("stats_interval_s", "reopen_initial_s", "reopen_max_s"):
            value = _number(name, getattr(self, name))
            if value <= 0:
                raise ConfigError(f"{name} = {value:g} must be above 0 s")
            put(name, value)
        if self.reopen_max_s < self.reopen_initial_s:
            raise ConfigError(f"reopen_max_s = {self.reopen_max_s:g} is below reopen_initial_s = "
                              f"{self.reopen_initial_s:g}")
        if not isinstance(self.tracker, TrackerConfig):
            raise ConfigError(f"tracker = {self.tracker!r} is not a TrackerConfig")

    def require(self) -> "EdgeConfig":
        """Self, if it says everything `blobcap-edge run` needs; else ConfigError naming what is missing."""
        missing = [f"{option} ({key} in the config file)" for key, option in _REQUIRED.items()
                   if getattr(self, key) in ("", None)]
        if missing:
            raise ConfigError(f"edge config: missing {', '.join(missing)}; give them as options or in --config FILE")
        return self


# What `run` cannot do without, and the option that gives it.
_REQUIRED = {"camera": "--camera URL", "camera_id": "--camera-id N", "host": "--host URL",
             "background": "--background FILE", "colours": "--colours FILE"}
_KEYS = tuple(f.name for f in dataclasses.fields(EdgeConfig))


def load_config(path: str | Path) -> EdgeConfig:
    """Read an edge config TOML (see the module docstring). Raises ConfigError naming the file."""
    p = Path(path)
    data = tomlw.load_file(p, "edge config", "give the path of an edge TOML (example: deploy/edge/edge-cam0.toml)")
    return from_table(EdgeConfig, data, f"edge config {p}", base=p.parent)


def override(config: EdgeConfig, **options: Any) -> EdgeConfig:
    """`config` with every option that is not None replacing its field (command line over file)."""
    given = {k: v for k, v in options.items() if v is not None}
    unknown = sorted(set(given) - set(_KEYS))
    if unknown:
        raise TypeError(f"override: unknown EdgeConfig fields {unknown}")
    return dataclasses.replace(config, **given) if given else config

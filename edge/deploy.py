# SPDX-License-Identifier: MIT
"""The edge configs of a rig: one ``edge-<camera name>.toml`` per camera of a calibration file.

A rig file (`hal.calibration.Rig`) already says which cameras there are, in which order (a
camera's index is its ``camera_id``, the id the host expects from it) and at which image size
each was calibrated. What it cannot know is where the fusion host listens, where the rig key
lives and which device each camera is on its PC; `edge_configs` takes those and writes the rest,
so the ids and sizes of a deployment cannot drift from its calibration::

    camera = "v4l2:///dev/video0"       # PLACEHOLDER unless given: edit it on that camera's PC
    camera_id = 2                       # the camera's index in the rig
    host = "udp://192.168.1.10:5005"
    key = "/etc/blobcap/rig.key"
    background = "/var/lib/blobcap/cam_02/background.npz"
    colours = "/var/lib/blobcap/cam_02/colours.toml"
    calibrated_size = [640, 480]        # the rig's size for the camera: the centroids' pixel frame

The camera's name is also the systemd instance (``blobcap-edge@cam_02`` reads
``/etc/blobcap/edge-cam_02.toml``, and ``StateDirectory=blobcap/%i`` makes its model folder), so
names must be usable in a file name and a unit name. Pure: text in, text out; the CLI writes.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import PurePosixPath

from edge.config import EdgeConfig
from hal import tomlw
from hal.calibration import Rig
from hal.errors import ConfigError, HalError

__all__ = ["EdgeFile", "edge_configs", "parse_camera_option", "PLACEHOLDER_CAMERA", "DEFAULT_KEY",
           "DEFAULT_STATE_DIR"]

# A URL that parses (so the file loads) and names the usual first camera; every file that has it
# says so in a comment, and the command's output lists them.
PLACEHOLDER_CAMERA = "v4l2:///dev/video0"
DEFAULT_KEY = PurePosixPath("/etc/blobcap/rig.key")
DEFAULT_STATE_DIR = PurePosixPath("/var/lib/blobcap")

# What a file name and a systemd instance name both take without escaping.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class EdgeFile:
    """One camera's config: its file name, its TOML text, and whether its camera URL is a placeholder."""

    name: str               # the camera's name in the rig (the systemd instance)
    file_name: str          # edge-<name>.toml
    text: str
    placeholder: bool


def parse_camera_option(text: str) -> tuple[str, str]:
    """``NAME=URL`` (a --camera option) -> (NAME, URL). Raises ConfigError naming the option."""
    name, sep, url = text.partition("=")
    if not sep or not name.strip() or not url.strip():
        raise ConfigError(f"--camera {text!r} is not NAME=URL, e.g. cam_00='v4l2:///dev/v4l/by-id/...'")
    return name.strip(), url.strip()


def edge_configs(rig: Rig, *, host: str, key: PurePosixPath | None = DEFAULT_KEY,
                 cameras: Mapping[str, str] | None = None, state_dir: PurePosixPath = DEFAULT_STATE_DIR,
                 made_by: str = "") -> list[EdgeFile]:
    """One `EdgeFile` per camera of `rig`, in rig order.

    host: the link URL the edges send to (udp://HOST:PORT). key: the rig key's path on the edge
    PCs (None: unsigned, which a host with a key refuses). cameras: camera name -> URL; a camera
    not in it gets `PLACEHOLDER_CAMERA`. state_dir: where each camera's models go, in a folder
    named after it. made_by: the command line, quoted in each file's header.
    Raises ConfigError for a camera name that is not in the rig or not usable as a unit instance,
    and for a URL the agent's config refuses, naming the command's option (--host, --camera).
    """
    given = dict(cameras or {})
    try:
        EdgeConfig(host=host)
    except HalError as exc:
        raise ConfigError(f"--host: {exc}; give udp://HOST:PORT of the fusion host") from None
    unknown = sorted(set(given) - set(rig.names))
    if unknown:
        raise ConfigError(f"--camera {unknown[0]}=...: no camera {unknown[0]!r} in the rig; its cameras: "
                          f"{', '.join(rig.names)}")
    files = []
    for camera_id, cam in enumerate(rig):
        if not _NAME.fullmatch(cam.name):
            raise ConfigError(f"rig camera {cam.name!r}: the name is also its config file and systemd instance "
                              f"(blobcap-edge@NAME), so only letters, digits, '_', '.' and '-'; rename it in the rig")
        models = state_dir / cam.name
        values = {"camera": given.get(cam.name, PLACEHOLDER_CAMERA), "camera_id": camera_id, "host": host,
                  "key": None if key is None else str(key),
                  "background": str(models / "background.npz"), "colours": str(models / "colours.toml"),
                  "calibrated_size": list(cam.size)}
        try:
            EdgeConfig(**{k: v for k, v in values.items() if v is not None})  # refuse what the agent would
        except HalError as exc:  # the host was checked above: the camera URL
            raise ConfigError(f"--camera {cam.name}=...: {exc}") from None
        placeholder = cam.name not in given
        files.append(EdgeFile(cam.name, f"edge-{cam.name}.toml",
                              _render(cam.name, camera_id, values, placeholder, made_by), placeholder))
    return files


def _render(name: str, camera_id: int, values: Mapping, placeholder: bool, made_by: str) -> str:
    """The TOML text, commented: tomlw writes the values, the comments say what to do with them."""
    def toml(*keys: str) -> str:
        return tomlw.dumps({k: values[k] for k in keys if values[k] is not None})

    lines = [f"# blobcap edge agent for rig camera {name} (camera_id {camera_id}).",
             *([f"# Made by: {made_by}"] if made_by else []),
             f"# On that camera's PC: /etc/blobcap/edge-{name}.toml, run by systemctl enable --now blobcap-edge@{name}",
             "# (deploy/systemd/blobcap-edge@.service). Other keys: deploy/edge/edge-cam0.toml.",
             ""]
    if placeholder:
        lines += ["# PLACEHOLDER: edit this to the camera's URL before starting the agent; on that PC",
                  "# `blobcap-edge devices list` prints it (prefer a /dev/v4l/by-id/ path: /dev/videoN numbers",
                  "# change across reboots)."]
    else:
        lines += ["# The camera (given with --camera)."]
    lines += [toml("camera").rstrip("\n"), "",
              "# The camera's index in the rig: the id the host expects in its packets.",
              toml("camera_id").rstrip("\n"), "",
              "# The fusion host, and the rig key (the host's file, copied here with mode 0600).",
              toml("host", "key").rstrip("\n"), "",
              "# Models, made on this PC before a session (the unit's StateDirectory makes the folder):",
              f"#   blobcap-edge background capture --camera URL --frames 30 --out {values['background']}",
              f"#   blobcap-edge colours learn --image IMG --region skin=x,y,w,h ... --out {values['colours']}",
              toml("background", "colours").rstrip("\n"), "",
              "# The image size the rig calibrated this camera at: the pixel frame of the centroids sent.",
              toml("calibrated_size")]
    return "\n".join(lines)

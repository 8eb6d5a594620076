# SPDX-License-Identifier: MIT
"""Cameras: one small protocol, backends chosen by URL.

    camera = open_camera("sim://?camera=0&motion=exercise")
    with camera:
        frame = camera.read()          # Frame: image H×W×3 BGR uint8, seq, t_capture_ns

Schemes (each module's docstring gives its options; `blobcap-edge devices list` prints examples):

=========  ==================================  ==============================================
scheme     example                             backend
=========  ==================================  ==============================================
sim        ``sim://?camera=0&motion=walk``     `hal.camera.simulated`: the synthetic world, ground truth
replay     ``replay://take?rate=max``          `hal.camera.replay`: a take, video file or image folder
v4l2       ``v4l2:///dev/video0?fps=30``       `hal.camera.v4l2`: Linux V4L2 through OpenCV
usb        ``usb://1415:2000``                 `hal.camera.usb`: reserved (not supported yet)
=========  ==================================  ==============================================

A backend module defines one class with ``SCHEME`` (a `hal.url.Scheme`), ``open(url, clock)`` and
``discover()``. Backends are imported lazily, so a missing native library only matters when its
scheme is used.

`read()` blocks until the next frame, stamps ``t_capture_ns`` on CLOCK_MONOTONIC once (at exposure
where the device tells, else at arrival), and raises `DeviceError`/`DeviceTimeout` when the device
fails, `EndOfStream` when a finite source ends. A camera's ``paced`` attribute (default true) says
whether it delivers in real time; a source that does not (``rate=max``) may be read without
dropping anything.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hal.clock import Clock, SystemClock, Timeline
from hal.errors import BadURL
from hal.url import DeviceURL, Scheme, parse, split

__all__ = ["Frame", "Camera", "open_camera", "discover", "schemes", "BACKENDS"]

logger = logging.getLogger(__name__)

# scheme -> "module:Class"; imported on first use.
BACKENDS: dict[str, str] = {
    "sim": "hal.camera.simulated:SimCamera",
    "replay": "hal.camera.replay:ReplayCamera",
    "v4l2": "hal.camera.v4l2:V4L2Camera",
    "usb": "hal.camera.usb:UsbCamera",
}


@dataclass(frozen=True, eq=False)
class Frame:
    """One captured image.

    image: H×W×3 BGR uint8. seq: the frame's sequence number at the source (gaps mean lost
    frames). t_capture_ns: capture instant on CLOCK_MONOTONIC. meta: backend extras (the
    simulator's ground truth, V4L2 buffer flags).
    """

    image: np.ndarray
    seq: int
    t_capture_ns: int
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        img = self.image
        if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
            raise ValueError(f"Frame.image must be H×W×3 uint8, got {getattr(img, 'shape', None)} "
                             f"{getattr(img, 'dtype', type(img))}")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.image.shape[1], self.image.shape[0]


@runtime_checkable
class Camera(Protocol):
    """What every backend offers: a few verbs, nothing else."""

    url: str
    size: tuple[int, int]  # (width, height) px of the frames read() returns
    fps: float             # nominal frame rate

    def read(self) -> Frame: ...

    def close(self) -> None: ...

    def __enter__(self) -> "Camera": ...

    def __exit__(self, *exc: object) -> None: ...


class CameraBase:
    """Shared plumbing for backends: context manager and repr."""

    url: str = ""
    size: tuple[int, int] = (0, 0)
    fps: float = 0.0

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - overridden
        pass

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}>"


def _backend(scheme: str) -> type:
    module_name, _, cls_name = BACKENDS[scheme].partition(":")
    return getattr(importlib.import_module(module_name), cls_name)


_warned: set[str] = set()


def _available() -> dict[str, type]:
    """The backend classes that import on this machine, by scheme."""
    found = {}
    for name in BACKENDS:
        try:
            found[name] = _backend(name)
        except ImportError as exc:  # BackendUnavailable too: offer what this machine can open
            if name not in _warned:
                logger.warning("camera backend %s:// is unavailable: %s", name, exc)
                _warned.add(name)
    return found


def schemes() -> dict[str, Scheme]:
    """Every available camera scheme's declaration, by name."""
    return {name: backend.SCHEME for name, backend in _available().items()}


def parse_camera_url(url: str) -> DeviceURL:
    """Validate a camera URL (raises BadURL with the expected form and options)."""
    scheme, _, _ = split(url)
    if scheme not in BACKENDS:
        known = ", ".join(f"{s}://" for s in BACKENDS)
        raise BadURL(f"bad camera URL {url!r}: unknown scheme {scheme}://; known: {known}")
    return parse(url, {scheme: _backend(scheme).SCHEME}, kind="camera")


def open_camera(url: str, *, clock: Clock | None = None, timeline: Timeline | None = None) -> Camera:
    """Open the camera `url` names. Raises BadURL, DeviceNotFound, BackendUnavailable, NotSupported.

    timeline: for backends whose frame instants the rig sets rather than the device (``sim://``
    with a shared start, ``replay://``; they declare ``TIMELINE = True``): the edge's
    `hal.clocksync.SyncClient`, which maps the host's instants onto this PC's clock. Default:
    `hal.clock.LocalTimeline`, this PC alone. Real cameras stamp their own instants and ignore it.
    """
    parsed = parse_camera_url(url)
    backend = _backend(parsed.scheme)
    if timeline is not None and getattr(backend, "TIMELINE", False):
        return backend.open(parsed, clock or SystemClock(), timeline=timeline)
    return backend.open(parsed, clock or SystemClock())


def discover() -> list[tuple[str, str]]:
    """(url, description) for every camera this machine offers, plus simulated examples.

    Every URL returned is valid input to `open_camera`.
    """
    found: list[tuple[str, str]] = []
    for backend in _available().values():
        found.extend(backend.discover())
    return found

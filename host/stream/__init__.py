# SPDX-License-Identifier: MIT
"""Streaming the pose out live: every stream the host's configuration asks for.

    with open_streams(StreamOptions(vmc=("127.0.0.1:39539",), lsl="blobcap"), fps=30.0, rig=rig) as sinks:
        ...                     # each a host.sinks.BackgroundSink: a pose sink on its own thread

`host.stream.osc`: Open Sound Control 1.0 bytes, both directions (pure functions).
`host.stream.vmc`: the VMC protocol (Virtual Motion Capture, VSeeFace, Warudo, Unity's EVMC4U)
and plain OSC messages (TouchDesigner, Max) as pose sinks sending UDP (`VmcSink`, `OscSink`).
`host.stream.lsl`: a Lab Streaming Layer outlet on the capture clock (`LslSink`).
`host.stream.rerunlog`: the rig, the blobs and the skeleton logged to a Rerun viewer or file
(`RerunWriter`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["open_streams"]


@contextlib.contextmanager
def open_streams(options: Any, *, fps: float, rig: Any = None,
                 say: Callable[[str], None] | None = None) -> Iterator[list[Any]]:
    """The streams `options` (a `host.config.StreamOptions`) asks for while the block runs, as one
    new list of sinks (VMC, OSC, LSL, Rerun, in that order); each closed after it, the last first.
    fps: the capture rate (LSL's nominal rate). rig: its cameras go into LSL's metadata and
    Rerun's scene."""
    from host.stream.lsl import lsl_streaming
    from host.stream.rerunlog import rerun_logging
    from host.stream.vmc import streaming

    with contextlib.ExitStack() as stack:
        sinks = list(stack.enter_context(streaming(vmc=options.vmc, osc=options.osc)))
        sinks += stack.enter_context(lsl_streaming(options.lsl, fps=fps, rig=rig, say=say))
        sinks += stack.enter_context(rerun_logging(options.rerun, rig))
        yield sinks

# SPDX-License-Identifier: MIT
"""Streaming the pose out live over the network.

`host.stream.osc`: Open Sound Control 1.0 bytes, both directions (pure functions).
`host.stream.vmc`: the VMC protocol (Virtual Motion Capture, VSeeFace, Warudo, Unity's EVMC4U)
and plain OSC messages (TouchDesigner, Max) as pose sinks sending UDP (`VmcSink`, `OscSink`,
`streaming`: what `blobcap-host run --vmc / --osc` starts).
"""

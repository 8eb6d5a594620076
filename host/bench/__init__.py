# SPDX-License-Identifier: MIT
"""Benchmarks and studies: figures printed by `blobcap-host bench` and `swivel`, never asserted on.

Each module times or measures one thing; none is imported by the real-time path.
`pipeline` (fusion + IK per frame), `fusion`, `ik`, `render` (draw, and the render worker's cost
to the loop), `demo` (isolated and free-running rigs), `flood`, `impair`, `process` (offline
processing), `robot` (the relay's bytes), `suite` (every motion on two rigs), `oracle` (the
elbows' floor from perfect blobs), `swivel` (the paper's 5.1(b) on real mocap).
"""

# SPDX-License-Identifier: MIT
"""blobcap's host: receives blob packets, fuses them in 3-D, solves the body, renders, relays.

Laid out by what flows through it. The real-time pipeline is the top level, in data-flow order:

* `receiver`: UDP datagrams in (verified, decoded, per-camera statistics), groups of one
  instant's views out; `align` moves free-running cameras' views to the group's instant.
* `identity` → `fusion` → `track3d` → `heading` → `subject`: the six 3-D blobs, labelled,
  tracked, the body's facing and the subject's proportions.
* `body`, `ik`, `swivel_model`, `filters`: the 14-part body solved from them.
* `loop`: `Pipeline` (one group in, one `PoseFrame` out) and `run`, the loop that only moves data.
* `feedback`: the one back edge, corrections told to the edges.
* `config` (the `HostConfig` tree, from TOML and the options) and `compose` (the one place that
  builds a host from it), `cli` (the `blobcap-host` commands, thin adapters over `compose`).

The pose stream's consumers are subpackages: `robot` (the servo relay), `space` (the ball,
the rendered view, the operator's console), `recording` (recordings, replay, exports, offline
processing of takes). `demo` runs the whole system simulated; `bench` holds the benchmarks and
studies, which nothing on the real-time path imports.
"""

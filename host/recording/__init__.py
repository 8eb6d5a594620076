# SPDX-License-Identifier: MIT
"""Recordings and exports: what the host received, kept and played again; poses written to files.

* `host.recording.record`: every datagram logged with the rig and the settings (`--record`), and
  `replay`, the same pipeline over a log (bit-identical poses).
* `host.recording.export`: the pose stream as BVH, CSV and MP4 (`--bvh`, `--csv`, `--video`), and
  as TRC and C3D markers for OpenSim and Pose2Sim (`host.recording.trc`, `host.recording.c3d`:
  `--trc`, `--c3d`).
* `host.recording.process`: recorded camera takes, every frame, offline, into poses (`process`).
"""

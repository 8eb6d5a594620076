# SPDX-License-Identifier: MIT
"""The demo: the whole system simulated on one machine, run like an operator would, and scored.

* `host.demo.run`: `run_demo`, the rig, the edges' set-up steps, the edge processes, the host
  loop scored against the simulator's ground truth, the report.
* `host.demo.edges`: edge agents as child processes (also the offline processing's workers).
"""

# SPDX-License-Identifier: MIT
"""The robot relay: poses in, servo commands out over a serial bus (the pipeline's last consumer).

* `host.robot.retarget`: robot profiles (TOML), retargeting the body's angles onto servos, limits,
  the safety state machine: pure functions of a pose and a time.
* `host.robot.link`: the link thread streaming the latest pose to the bus at a fixed rate
  (watchdog, e-stop, parking), and `relaying`, what `run` and `demo` wrap around the loop.
* `host.robot.simulated`: a profile's simulated robot on a pseudo-terminal (`--robot sim`).
* `host.robot.figure`: the robot's posture as a stick figure, for the console.
* `host.robot.cli`: ``blobcap-host robot ping|pose|sim|estop|bench``.
* `host.robot.profiles`: the built-in profiles (package data; `deploy/robots` links to them).
"""

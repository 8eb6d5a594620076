# SPDX-License-Identifier: MIT
"""The virtual space and the operator's console: poses in, the ball's physics, frames and pages out.

* `host.space.scene`: the ball the avatar kicks (paper 5.3), pure functions of time.
* `host.space.render`: drawing the avatar, the ball, the pitch and the rig (headless, BGR frames).
* `host.space.worker`: the render worker (a thread or a process): the latest pose in, JPEGs out.
* `host.space.console`: the live console: the status board, its web server and the terminal table.
"""

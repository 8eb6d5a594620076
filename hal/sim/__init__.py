# SPDX-License-Identifier: MIT
"""The simulated world behind ``sim://``: the ground truth of every accuracy figure blobcap publishes.

A performer dressed as the paper assumes (skin head and hands, one shirt colour on torso and arms
with a high collar, trousers, socks) moves in a textured, fixed-lit room in front of a rig of
cameras; each camera's frame comes with exact ground truth. It imports nothing from `edge` or
`host`: the simulator has its own body, motions and renderer, so that estimate and truth share no
code and no errors.

Modules:

* `world`: `World` (rig + room + lights + motion, from URL options), `SimConfig`, `SIM_SCHEME`
  (the sim:// options), `World.truth_3d(t_s)` (3-D truth at any instant, without rendering).
* `performer`: `Body` (stature → segment lengths and solid sizes), `Pose`, `Solids` (the 15 parts
  of `truth.PART_NAMES`), the procedural skeleton's `forward_kinematics`.
* `motions`: the built-in motions ``exercise``, ``kick``, ``walk``, ``idle``.
* `bvh`, `clip`: BVH parsing and forward kinematics; playing a CMU clip in the world.
* `render`: `CameraRenderer` (one camera: room image, ray-cast solids, shading, sensor, `Truth`).
* `room`, `light`: the studio's surfaces, lights, clothing colours and camera response.
* `truth`: the ground-truth contract (`Truth`, `Truth3D`, names and label values).
* `bench`: ``python -m hal.sim.bench`` times a frame.

The camera backend serving it is `hal.camera.simulated`.
"""

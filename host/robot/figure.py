# SPDX-License-Identifier: MIT
"""The robot's posture as a stick figure, from its servo angles (for the console).

    sources = servo_sources(profile, q_rad)        # servo angles → the anatomical angles they mean
    fig = stick_figure(sources)                    # {"front": [...], "side": [...], "head": {...}}

`servo_sources` inverts the profile's retargeting formula (`host.robot.retarget`: q = offset + sign ·
scale · (θ − human_zero)) for every servo that has a source, whether or not it follows the pose
(legs that hold a stance still show where they are). `stick_figure` builds a human-proportioned
figure in the torso frame (x the robot's right, y forward, z up, metres; the torso upright)
from the derived anatomical angles with exactly the decompositions `host.robot.retarget.body_angles` takes
apart, so a figure drawn from a pose's own angles has the pose's limb directions:

* arm: upper arm d1 = Rx(flexion)·Ry(−s·abduction)·(0, 0, −1), forearm d2 = Rx(flexion)·
  Ry(−s·abduction)·(−sin e·sin(s·rot), sin e·cos(s·rot), −cos e), e the elbow flexion;
* leg: thigh d1 = Ry(−s·abduction)·Rx(flexion)·(0, 0, −1), shin d2 = Ry(−s·abduction)·
  Rx(flexion)·(sin k·sin(s·rot), −sin k·cos(s·rot), −cos k), k the knee flexion;
* foot: forward, pitched up by the ankle's flexion beyond the flat-sole value (knee − hip);

s = −1 left, +1 right. Angles no servo gives are 0 (arms hanging, legs straight). Raw model
angles (``left_arm.aim_z`` …) and the torso's lean are not drawn: the figure shows the limbs.

Two orthographic views, in metres: ``front`` (seen from in front of the robot: screen x = −x, so
its right hand is on the viewer's left; screen y = z) and ``side`` (seen from its right: screen
x = y, forward to the right). Each view is a list of polylines (lists of [x, y] points).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from host.body import LIMB_SIDE, BodyDims, rot_x, rot_y
from host.robot.retarget import FIXED, RobotProfile, _mirrored

__all__ = ["servo_sources", "stick_figure", "limb_points"]

_FIGURE_DIMS = BodyDims.from_height(1.0)   # proportions only: the views are scaled to fit


def servo_sources(profile: RobotProfile, q_rad: np.ndarray) -> dict[str, float]:
    """N servo angles (profile order, radians) → {source name: angle rad} for the servos with a
    source (the inverse of the retargeting formula; a NaN angle, a servo never commanded, is left
    out). With ``mirror`` the source is the one the servo follows (the operator's other side)."""
    q = np.asarray(q_rad, dtype=np.float64)
    out: dict[str, float] = {}
    for k, s in enumerate(profile.servos):
        if s.source == FIXED or not math.isfinite(q[k]):
            continue
        name, factor = _mirrored(s.source) if profile.mirror else (s.source, 1.0)
        gain = factor * s.sign * s.scale
        out.setdefault(name, math.radians(s.human_zero_deg) + (float(q[k]) - math.radians(s.offset_deg)) / gain)
    return out


def limb_points(sources: Mapping[str, float], dims: BodyDims = _FIGURE_DIMS) -> dict[str, np.ndarray]:
    """The figure's joints in the torso frame (module docstring), metres: per limb name
    (left_arm … right_leg) a k×3 array root → middle joint → wrist / ankle (→ toe for legs), and
    ``spine``: hip centre, neck, head centre."""
    g = lambda name: float(sources.get(name, 0.0))  # noqa: E731
    down = np.array([0.0, 0.0, -1.0])
    out: dict[str, np.ndarray] = {}
    for i, limb in enumerate(("left_arm", "right_arm", "left_leg", "right_leg")):
        side = LIMB_SIDE[i]
        name = "left" if side < 0 else "right"
        if i < 2:
            root = np.array([side * dims.shoulder_half_width_m, 0.0, dims.torso_up_m])
            p, a, r, e = (g(f"{name}_shoulder_flexion"), g(f"{name}_shoulder_abduction"),
                          g(f"{name}_shoulder_rotation"), g(f"{name}_elbow_flexion"))
            frame = rot_x(p) @ rot_y(-side * a)
            fore = np.array([-math.sin(e) * math.sin(side * r), math.sin(e) * math.cos(side * r), -math.cos(e)])
            mid = root + frame @ down * dims.upper_arm_m
            end = mid + frame @ fore * (dims.forearm_m + dims.hand_m)
            out[limb] = np.array([root, mid, end])
        else:
            root = np.array([side * dims.hip_half_width_m, 0.0, -dims.torso_down_m])
            p, a, r, k = (g(f"{name}_hip_flexion"), g(f"{name}_hip_abduction"), g(f"{name}_hip_rotation"),
                          g(f"{name}_knee_flexion"))
            frame = rot_y(-side * a) @ rot_x(p)
            shin = np.array([math.sin(k) * math.sin(side * r), -math.sin(k) * math.cos(side * r), -math.cos(k)])
            mid = root + frame @ down * dims.thigh_m
            ankle = mid + frame @ shin * dims.shin_m
            lift = g(f"{name}_ankle_flexion") - (k - p) if f"{name}_ankle_flexion" in sources else 0.0
            toe = ankle + np.array([0.0, math.cos(lift), math.sin(lift)]) * 4.0 * dims.foot_forward_m
            out[limb] = np.array([root, mid, ankle, toe])
    out["spine"] = np.array([[0.0, 0.0, -dims.torso_down_m], [0.0, 0.0, dims.neck_m],
                             [0.0, 0.0, dims.neck_m + dims.head_m]])
    return out


def stick_figure(sources: Mapping[str, float], dims: BodyDims = _FIGURE_DIMS) -> dict[str, object]:
    """The two views of the figure (module docstring), points rounded to 0.1 mm, plus the head
    circle per view ({"front": [x, y], "side": [x, y], "radius": r}), for JSON."""
    pts = limb_points(sources, dims)
    spine = pts["spine"]
    shoulders = np.array([pts["left_arm"][0], pts["right_arm"][0]])
    hips = np.array([pts["left_leg"][0], pts["right_leg"][0]])
    lines = [spine[:2], shoulders, hips, *(pts[n] for n in ("left_arm", "right_arm", "left_leg", "right_leg"))]

    def view(p: np.ndarray, which: str) -> list[list[float]]:
        xy = np.stack([-p[:, 0], p[:, 2]], 1) if which == "front" else p[:, 1:3]
        return np.round(xy, 4).tolist()

    head = spine[2]
    return {"front": [view(p, "front") for p in lines], "side": [view(p, "side") for p in lines],
            "head": {"front": view(head[None], "front")[0], "side": view(head[None], "side")[0],
                     "radius": round(0.5 * dims.head_m, 4)},
            "names": ["spine", "shoulders", "hips", "left_arm", "right_arm", "left_leg", "right_leg"]}


# SPDX-License-Identifier: MIT
"""What the console page needs to draw the virtual space itself (WebGL, three.js): the scene once,
then a few hundred bytes per pose.

    scene = scene_description(rig, dims, SceneConfig())   # /scene.json: cameras, pitch, the avatar's parts
    data = pose_event(pose, scene_state, counter)        # /pose.events: one server-sent event's JSON

Why the browser draws: the host's renderer takes 13-16 ms of a core per 1280×720 frame and ~107 KB
of JPEG per viewer per frame, on the cores fusion runs on (the operator's console is usually the
host). Sent as numbers, a pose is ~0.6 KB whatever the window's size, however many watch, and the
viewer's own machine (its GPU, or its CPU with software WebGL) draws it. The server-side renderer
stays for ``--video`` and for the page's "rendered" view.

`scene_description` (JSON-ready, metres, blobcap's world frame: right-handed, z up):

* ``cameras``: per rig camera its ``name``, ``centre`` (3), ``R`` (3×3, world → camera rows),
  ``K`` ([fx, fy, cx, cy], pixels) and ``size`` ([w, h]); the page draws each as a frustum and,
  on demand, its 2-D blobs (from ``status.json``) on its image plane, at the pixel they were seen;
* ``pitch``: ``size_m`` ([x, y], centred on the origin), ``wall_height_m``, ``ball_radius_m``;
* ``avatar``: ``parts``, each a capsule ``{"a": [i...], "b": [i...], "r": radius_m, "colour":
  "#rrggbb"}`` between the mean of joints ``a`` and the mean of joints ``b`` (indices into
  ``joint_names``); the head a sphere ``{"a": [2], "b": [2], ...}``; the same shapes and colours
  as the host's renderer, left limbs tinted blue, right limbs red;
* ``blob_names``, ``joint_names``: the orders used below.

`pose_event` (compact JSON, one line; integers in millimetres so it stays small):

    {"n": counter, "i": pose index, "t": capture time (ms, host clock), "lat": capture→solved ms,
     "j": [x, y, z] × 19 | null,         # the solved body's joints (JOINT_NAMES), mm
     "b": [[x, y, z] | null] × 6,        # the tracked 3-D blobs (BLOB_NAMES), mm
     "s": "ffohpn",                      # each blob's status: fused, one view, held, predicted, none
     "ball": [x, y, z] | null, "k": kicks | null}    # the scene's ball (mm) and its kick count
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES, BodyDims

__all__ = ["scene_description", "pose_event", "STATUS_CODES", "avatar_parts"]

# One letter per 3-D blob status (host.track3d's names; "held": fused earlier, not this frame).
STATUS_CODES = {"fused": "f", "one_view": "o", "held": "h", "predicted": "p", "none": "n"}


def _hex(bgr: tuple[int, int, int], side: int = 0, amount: float = 0.0) -> str:
    """A BGR colour as "#rrggbb", tinted towards blue (side −1) or red (+1) as the renderer does."""
    c = np.array(bgr, dtype=float)
    if side:
        target = np.array((255.0, 90.0, 40.0) if side < 0 else (40.0, 60.0, 255.0))
        c = c * (1.0 - amount) + target * amount
    b, g, r = (int(round(v)) for v in c)
    return f"#{r:02x}{g:02x}{b:02x}"


def avatar_parts(dims: BodyDims) -> list[dict[str, Any]]:
    """The avatar's capsules for a subject of `dims` (module docstring), in drawing order."""
    from host.space.render import Palette

    p = Palette()
    h = dims.height_m or (dims.torso_up_m + dims.torso_down_m) / 0.288
    t = p.side_tint
    j = {name: i for i, name in enumerate(JOINT_NAMES)}

    def part(a: list[str], b: list[str], r: float, colour: str) -> dict[str, Any]:
        return {"a": [j[n] for n in a], "b": [j[n] for n in b], "r": round(r, 4), "colour": colour}

    out = [part(["left_hip", "right_hip"], ["neck"], 0.075 * h, _hex(p.shirt)),
           part(["left_hip"], ["right_hip"], 0.048 * h, _hex(p.trousers)),
           part(["neck"], ["head"], 0.03 * h, _hex(p.skin)),
           part(["head"], ["head"], 0.055 * h, _hex(p.skin))]
    for side_name, side in (("left", -1), ("right", 1)):
        shirt, trousers = _hex(p.shirt, side, t), _hex(p.trousers, side, t)
        out += [part([f"{side_name}_shoulder"], [f"{side_name}_elbow"], 0.031 * h, shirt),
                part([f"{side_name}_elbow"], [f"{side_name}_wrist"], 0.025 * h, shirt),
                part([f"{side_name}_wrist"], [f"{side_name}_hand"], 0.024 * h, _hex(p.hands, side, t * 0.6)),
                part([f"{side_name}_hip"], [f"{side_name}_knee"], 0.047 * h, trousers),
                part([f"{side_name}_knee"], [f"{side_name}_ankle"], 0.034 * h, trousers),
                part([f"{side_name}_ankle"], [f"{side_name}_foot"], 0.028 * h, _hex(p.shoes, side, t * 2.0))]
    return out


def scene_description(rig: Any, dims: BodyDims, scene: Any) -> dict[str, Any]:
    """The static scene for the page (module docstring). rig: a `hal.calibration.Rig` or None.
    scene: a `host.space.scene.SceneConfig`."""
    cameras = []
    for cam in (rig.cameras if rig is not None else ()):
        k = np.asarray(cam.matrix, dtype=float)
        cameras.append({"name": cam.name, "centre": [round(float(v), 5) for v in cam.centre],
                        "R": [[round(float(v), 6) for v in row] for row in np.asarray(cam.R, dtype=float)],
                        "K": [float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])],
                        "size": [int(cam.size[0]), int(cam.size[1])]})
    return {"cameras": cameras,
            "pitch": {"size_m": [float(v) for v in scene.pitch_m], "wall_height_m": float(scene.wall_height_m),
                      "ball_radius_m": float(scene.ball_radius_m)},
            "avatar": {"height_m": float(dims.height_m or 0.0), "parts": avatar_parts(dims)},
            "blob_names": list(BLOB_NAMES), "joint_names": list(JOINT_NAMES)}


def pose_event(pose: Any, scene_state: Mapping[str, Any] | None, counter: int) -> bytes:
    """One pose (a `host.loop.PoseFrame`) and the scene's state (the render worker's `state()`:
    ``ball_m``, ``kicks``), as the event's JSON (module docstring). The blobs, the joints and the
    ball go through one numpy pass: this runs on the fusion loop for every pose a viewer watches."""
    track = getattr(pose, "track", None)
    ball_m = scene_state.get("ball_m") if scene_state else None
    parts = [np.asarray(pose.blobs_m, dtype=float).reshape(-1, 3)]
    if pose.ik is not None:
        parts.append(np.asarray(pose.ik.joints_m, dtype=float).reshape(-1, 3))
    if ball_m is not None:
        parts.append(np.asarray(ball_m, dtype=float).reshape(1, 3))
    p = np.concatenate(parts) if len(parts) > 1 else parts[0]
    finite = np.isfinite(p).all(axis=1)
    mm = np.rint(np.where(finite[:, None], p, 0.0) * 1000.0).astype(np.int64).tolist()
    ok = finite.tolist()
    rows = [f"[{r[0]},{r[1]},{r[2]}]" if good else "null" for r, good in zip(mm, ok)]
    nb = len(parts[0])
    valid = pose.fused.valid
    names = track.names if track is not None else tuple("fused" if v else "held" for v in valid.tolist())
    codes = "".join(STATUS_CODES.get(status, "n") if s else "n" for status, s in zip(names, ok[:nb]))
    joints = "null"
    if pose.ik is not None:
        nj = len(parts[1])
        joints = "[" + ",".join(rows[nb:nb + nj]) + "]" if all(ok[nb:nb + nj]) else "null"
    ball = rows[-1] if ball_m is not None else "null"
    kicks = scene_state.get("kicks") if scene_state else None
    kicks = kicks if isinstance(kicks, int) and not isinstance(kicks, bool) else None
    lat = (pose.t_solved_ns - pose.t_capture_ns) / 1e6
    head = {"n": int(counter), "i": int(pose.index), "t": int(pose.t_capture_ns // 1_000_000),
            "lat": round(lat, 1) if math.isfinite(lat) else None, "s": codes}
    text = json.dumps(head, separators=(",", ":"), allow_nan=False)
    return (text[:-1] + f',"ball":{ball},"k":{"null" if kicks is None else kicks},"j":{joints},'
            f'"b":[{",".join(rows[:nb])}]}}').encode()

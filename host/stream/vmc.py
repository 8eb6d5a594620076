# SPDX-License-Identifier: MIT
"""The body streamed live as VMC protocol OSC messages (and as plain OSC), over UDP.

    with streaming(vmc=("127.0.0.1:39539",), osc=("10.0.0.5:7000",)) as sinks:
        loop.run(..., sinks=[*sinks, ...])        # each pose: one bundle to each destination

VMC (protocol.vmc.info, the "Performer → Marionette" direction; receivers listen on 39539 by
default): per pose one OSC bundle (time tag "immediately") holding

    /VMC/Ext/Root/Pos  "root"  p.x p.y p.z  q.x q.y q.z q.w     the avatar's root: the origin, no turn
    /VMC/Ext/Bone/Pos  NAME    p.x p.y p.z  q.x q.y q.z q.w     per bone (VMC_BONES), local to its parent
    /VMC/Ext/Tra/Pos   SERIAL  p.x p.y p.z  q.x q.y q.z q.w     per fused blob: "blob_head", "blob_left_hand", ...
    /VMC/Ext/OK        loaded                                   1 with a body, 0 before the first
    /VMC/Ext/T         time                                     s since the stream's first pose (capture clock)

(strings, float32, int32). Bone names are Unity's HumanBodyBones; a bone's p and q are its
``Transform.localPosition`` and ``localRotation`` in its parent's frame (the Hips' parent is the
root) for a VRM-style normalised avatar: every bone's rest rotation is the identity, the rest
pose a T-pose facing Unity's +z. So q is the bone's turn away from the T-pose relative to its
parent's, and p the subject's own segment from the parent's joint (the Hips': its place in the
room, floor at y = 0). A receiver that drives its own avatar uses the rotations (and the Hips'
position); the positions let anyone rebuild blobcap's joints exactly by chaining
``position = parent.position + parent.rotation · p`` and ``rotation = parent.rotation · q``
from the root (tests/test_vmc.py does, to float32 precision).

The frames (derived here; tests/test_vmc.py checks both ways)
-------------------------------------------------------------
blobcap's world: right-handed, z up, metres, the subject at pan 0 facing +y with its right
along +x (`host.body`). Unity: LEFT-handed, y up, metres, x right, z forward (a humanoid faces
+z, its right hand at +x). The same physical directions are right = x → x, up = z → y,
forward = y → z, so

    p_unity = C · p_world,   C = [[1, 0, 0], [0, 0, 1], [0, 1, 0]]   i.e. (x, y, z) → (x, z, y)

C swaps two axes (det −1), which is exactly the change of handedness; C = Cᵀ = C⁻¹, so the same
map converts back. A rotation matrix converts as R_unity = C · R_world · C. Unity's quaternion
(x, y, z, w) turns a vector with the same arithmetic as everyone's (v' = q v q*, the usual
quaternion → matrix formula), so the quaternion of C·R·C is wanted: R turns by θ about the unit
axis a; C·R·C turns by θ about det(C)·C·a = −C·a (a reflection reverses the sense of turns).
With q = (w, a sin θ/2):

    q_unity = (x, y, z, w)_unity = (−q_x, −q_z, −q_y, q_w)_world        (its own inverse too)

The bones (VMC_BONES): the model's trunk is rigid, so Hips (the hip joints' midpoint), Spine
(the torso centroid), Chest (midway from there to the neck) all turn with the torso, Neck (the
neck's base) and Head (placed at the head centre) with the head (rigid on the torso: local
rotation identity). Arms: UpperArm at the shoulder, LowerArm at the elbow, Hand at the wrist
(the hand is rigid on the forearm). Legs: UpperLeg at the hip, LowerLeg at the knee, Foot at
the ankle, Toes at the foot centre (the blob point; identity local rotation). The T-pose
the rotations are measured from: the model's rest (`host.body.Pose.rest`: upright facing +y,
arms hanging) with each arm raised sideways to horizontal, a turn of the part frame by
Ry(+90°) for the left arm, Ry(−90°) for the right (their −z, the segment's direction, onto the
subject's left −x / right +x; the elbow's hinge then points down, palms down as in a T-pose):
a bone's world rotation is W = R_part · Tᵀ and its local one W_parentᵀ · W. The hand centres
are no bone (no HumanBodyBones point matches them); the trackers carry them.

Trackers: each blob fused this frame, its position in Unity's frame, its rotation the world
rotation W of its bone (Head, LeftHand, ..., Spine for the torso), the identity without a body.

Plain OSC (`osc_messages`, `OscSink`; for TouchDesigner, Max, Pure Data): per pose a bundle of

    /blobcap/pose          index time_s
    /blobcap/blob/<name>   x y z          per blob fused this frame (BLOB_NAMES)
    /blobcap/joint/<name>  x y z          per joint with a body (host.body.JOINT_NAMES)

in blobcap's world frame (z up, metres), float32.

Sending (`UdpStreamSink`): one non-blocking UDP socket per destination, connected (so a closed
port's ICMP "unreachable" is seen and counted); the pose path never waits: a full socket
buffer drops the datagram (counted as dropped), any other failure is counted as an error;
nothing raises into the loop; `streaming` runs each sink on its own thread (latest pose wins), so
the pose loop only hands the pose over. A bundle larger than `max_datagram` is split into several with
the same time tag (VMC's ~2 kB never is with the default).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from hal.errors import ConfigError
from hal.wire import BLOB_NAMES
from host.body import JOINT_NAMES, PART_NAMES, rot_y
from host.loop import PoseFrame
from host.sinks import LATEST, BackgroundSink
from host.stream.osc import IMMEDIATELY, Message, encode_bundle, encode_message, osc_string

__all__ = ["UNITY_FROM_WORLD", "VMC_BONES", "VMC_PORT", "TRACKER_SERIALS", "to_unity", "to_world",
           "unity_rotation", "unity_quat", "quat_from_matrix", "matrix_from_quat",
           "vmc_messages", "osc_messages", "parse_destination", "UdpStreamSink", "VmcSink", "OscSink", "streaming"]

logger = logging.getLogger(__name__)

VMC_PORT = 39539
"""The port VMC receivers (Marionettes) listen on by default."""

UNITY_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
"""3×3: blobcap world (z up, right-handed) → Unity (y up, left-handed): (x, y, z) → (x, z, y).
Its own inverse."""
UNITY_FROM_WORLD.setflags(write=False)

_C = UNITY_FROM_WORLD
_LEFT_T = rot_y(math.pi / 2)       # the left arm's part frame in the T-pose (its −z onto −x)
_RIGHT_T = rot_y(-math.pi / 2)
_I = np.eye(3)

# (HumanBodyBones name, parent bone or None (the root), the point it sits at, the PART_NAMES part
#  it turns with, that part's frame in the T-pose). Parents before children.
VMC_BONES: tuple[tuple[str, str | None, str, str, np.ndarray], ...] = (
    ("Hips", None, "hips", "torso", _I),
    ("Spine", "Hips", "torso", "torso", _I),
    ("Chest", "Spine", "chest", "torso", _I),
    ("Neck", "Chest", "neck", "head", _I),
    ("Head", "Neck", "head", "head", _I),
    ("LeftUpperArm", "Chest", "left_shoulder", "left_upper_arm", _LEFT_T),
    ("LeftLowerArm", "LeftUpperArm", "left_elbow", "left_forearm", _LEFT_T),
    ("LeftHand", "LeftLowerArm", "left_wrist", "left_hand", _LEFT_T),
    ("RightUpperArm", "Chest", "right_shoulder", "right_upper_arm", _RIGHT_T),
    ("RightLowerArm", "RightUpperArm", "right_elbow", "right_forearm", _RIGHT_T),
    ("RightHand", "RightLowerArm", "right_wrist", "right_hand", _RIGHT_T),
    ("LeftUpperLeg", "Hips", "left_hip", "left_thigh", _I),
    ("LeftLowerLeg", "LeftUpperLeg", "left_knee", "left_shin", _I),
    ("LeftFoot", "LeftLowerLeg", "left_ankle", "left_foot", _I),
    ("LeftToes", "LeftFoot", "left_foot", "left_foot", _I),
    ("RightUpperLeg", "Hips", "right_hip", "right_thigh", _I),
    ("RightLowerLeg", "RightUpperLeg", "right_knee", "right_shin", _I),
    ("RightFoot", "RightLowerLeg", "right_ankle", "right_foot", _I),
    ("RightToes", "RightFoot", "right_foot", "right_foot", _I),
)

TRACKER_SERIALS: tuple[str, ...] = tuple(f"blob_{b}" for b in BLOB_NAMES)
"""The virtual trackers' serials, in BLOB_NAMES order."""

_TRACKER_BONE = {"head": "Head", "left_hand": "LeftHand", "right_hand": "RightHand", "left_foot": "LeftFoot",
                 "right_foot": "RightFoot", "torso": "Spine"}
_J = {n: i for i, n in enumerate(JOINT_NAMES)}
_P = {n: i for i, n in enumerate(PART_NAMES)}


# -- frames and rotations -----------------------------------------------------------------------


def to_unity(p_world) -> np.ndarray:
    """A point or vector (3, or N×3) from blobcap's world into Unity's frame."""
    return np.asarray(p_world, dtype=np.float64) @ _C.T


def to_world(p_unity) -> np.ndarray:
    """A point or vector (3, or N×3) from Unity's frame into blobcap's world (the same map)."""
    return np.asarray(p_unity, dtype=np.float64) @ _C.T


def unity_rotation(r: np.ndarray) -> np.ndarray:
    """3×3 rotation in one frame → the same turn in the other (C·R·C; either way)."""
    return _C @ r @ _C


def unity_quat(q) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a turn in one frame → the same turn's in the other: (−x, −z, −y, w)
    (module docstring; either way)."""
    x, y, z, w = q
    return (-x, -z, -y, w)


def quat_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w), unit, w ≥ 0, of a 3×3 rotation (standard formula: v' = R v = q v q*)."""
    m00, m01, m02 = float(r[0, 0]), float(r[0, 1]), float(r[0, 2])
    m10, m11, m12 = float(r[1, 0]), float(r[1, 1]), float(r[1, 2])
    m20, m21, m22 = float(r[2, 0]), float(r[2, 1]), float(r[2, 2])
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        n = -n
    return (x / n, y / n, z / n, w / n)


def matrix_from_quat(q) -> np.ndarray:
    """3×3 rotation of a quaternion (x, y, z, w) (normalised first)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# -- the mapping ----------------------------------------------------------------------------------


def _batch(axis: int, a: np.ndarray) -> np.ndarray:
    """N×3×3 right-handed rotations by the angles `a` (N) about x, y or z (0, 1, 2)."""
    c, s = np.cos(a), np.sin(a)
    m = np.zeros((len(a), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[:, axis, axis] = 1.0
    m[:, i, i] = c
    m[:, j, j] = c
    m[:, i, j] = -s
    m[:, j, i] = s
    return m


def part_frames(pose) -> np.ndarray:
    """14×3×3 world ← part rotations of a `host.body.Pose` (PART_NAMES order): the same as
    `host.body.forward_kinematics`' part_frames, batched (a fraction of its cost)."""
    limbs = np.asarray(pose.limbs_rad)
    torso = np.asarray(pose.torso_rad)
    tor = _batch(1, torso[0:1]) @ _batch(0, torso[1:2]) @ _batch(2, torso[2:3])
    w1 = tor @ _batch(2, limbs[:, 0]) @ _batch(1, limbs[:, 1]) @ _batch(2, limbs[:, 2]) @ _batch(0, limbs[:, 3])
    w2 = w1 @ _batch(0, limbs[:, 4])
    frames = np.empty((len(PART_NAMES), 3, 3))
    frames[0] = frames[1] = tor[0]
    frames[2::3] = w1
    frames[3::3] = w2
    frames[4::3] = w2
    frames[[10, 13]] = _batch(2, torso[2:3])[0]      # the flat feet: the heading
    return frames


_BONE_PARTS = [_P[b[3]] for b in VMC_BONES]
_BONE_PARENTS = [0 if b[1] is None else [c[0] for c in VMC_BONES].index(b[1]) for b in VMC_BONES]
_BONE_POINTS = [b[2] for b in VMC_BONES]
_BONE_TS = np.stack([b[4].T for b in VMC_BONES])
_HAS_PARENT = np.array([b[1] is not None for b in VMC_BONES])


def bone_arrays(ik) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The VMC bones of a solved body (`host.ik.IKResult`), VMC_BONES order, blobcap's world frame:
    positions (N×3 m, from its joints_m), world rotations W (N×3×3), local positions (N×3, in the
    parent's frame; the Hips': the world position) and local rotations (N×3×3)."""
    joints = ik.joints_m
    extra = {"hips": 0.5 * (joints[_J["left_hip"]] + joints[_J["right_hip"]]),
             "chest": 0.5 * (joints[_J["torso"]] + joints[_J["neck"]])}
    pos = np.array([extra[n] if n in extra else joints[_J[n]] for n in _BONE_POINTS])
    w = part_frames(ik.pose)[_BONE_PARTS] @ _BONE_TS
    wp = w[_BONE_PARENTS]
    wp[~_HAS_PARENT] = _I
    pp = pos[_BONE_PARENTS]
    pp[~_HAS_PARENT] = 0.0
    wpt = np.swapaxes(wp, 1, 2)
    local_p = (wpt @ (pos - pp)[:, :, None])[:, :, 0]
    local_r = wpt @ w
    return pos, w, local_p, local_r


def quats_from_matrices(r: np.ndarray) -> np.ndarray:
    """N×4 (x, y, z, w), unit, w ≥ 0, of N×3×3 rotations (`quat_from_matrix`, batched)."""
    m00, m11, m22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    # Four candidate solutions; each row takes the one with the largest divisor (stable).
    t = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    k = np.argmax(t, axis=1)
    d21, d02, d10 = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]
    s10, s02, s21 = r[:, 1, 0] + r[:, 0, 1], r[:, 0, 2] + r[:, 2, 0], r[:, 2, 1] + r[:, 1, 2]
    tk = t[np.arange(len(r)), k]
    cand = np.stack([np.stack([d21, d02, d10, tk], 1), np.stack([tk, s10, s02, d21], 1),
                     np.stack([s10, tk, s21, d02], 1), np.stack([s02, s21, tk, d10], 1)], axis=1)
    q = cand[np.arange(len(r)), k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def _unity_quats(r_world: np.ndarray) -> np.ndarray:
    q = quats_from_matrices(r_world)
    return np.stack([-q[:, 0], -q[:, 2], -q[:, 1], q[:, 3]], axis=1)


def _tracker_rows(pose: PoseFrame, w: np.ndarray | None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    points, valid = pose.blobs_m, _valid(pose)
    idx = [i for i in range(len(BLOB_NAMES)) if valid[i]]
    if not idx:
        return []
    rot = (np.stack([w[_BONE_INDEX[_TRACKER_BONE[BLOB_NAMES[i]]]] for i in idx]) if w is not None
           else np.broadcast_to(_I, (len(idx), 3, 3)))
    return [(TRACKER_SERIALS[i], p, q) for i, p, q in zip(idx, points[idx] @ _C.T, _unity_quats(rot))]


_BONE_INDEX = {b[0]: i for i, b in enumerate(VMC_BONES)}
_ROOT_ARGS = ("root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def vmc_messages(pose: PoseFrame, t_s: float) -> list[Message]:
    """The VMC messages of one pose (module docstring), in sending order. t_s: the /VMC/Ext/T time."""
    out: list[Message] = []
    w = None
    if pose.ik is not None:
        _, w, lp, lr = bone_arrays(pose.ik)
        out.append(Message("/VMC/Ext/Root/Pos", _ROOT_ARGS))
        for b, p, q in zip(VMC_BONES, lp @ _C.T, _unity_quats(lr)):
            out.append(Message("/VMC/Ext/Bone/Pos", (b[0], *map(float, p), *map(float, q))))
    for serial, p, q in _tracker_rows(pose, w):
        out.append(Message("/VMC/Ext/Tra/Pos", (serial, *map(float, p), *map(float, q))))
    out.append(Message("/VMC/Ext/OK", (1 if pose.ik is not None else 0,)))
    out.append(Message("/VMC/Ext/T", (float(t_s),)))
    return out


_F7 = struct.Struct(">7f")


def _prefix(address: str, name: str) -> bytes:
    """The encoded address, type tags ",sfffffff" and name of a 7-float pose message."""
    return osc_string(address) + osc_string(",sfffffff") + osc_string(name)


_BONE_HEAD = [_prefix("/VMC/Ext/Bone/Pos", b[0]) for b in VMC_BONES]
_TRACKER_HEAD = {s: _prefix("/VMC/Ext/Tra/Pos", s) for s in TRACKER_SERIALS}
_ROOT_BYTES = encode_message("/VMC/Ext/Root/Pos", _ROOT_ARGS)
_OK_BYTES = (encode_message("/VMC/Ext/OK", (0,)), encode_message("/VMC/Ext/OK", (1,)))
_T_HEAD = osc_string("/VMC/Ext/T") + osc_string(",f")


def vmc_encoded(pose: PoseFrame, t_s: float) -> list[bytes]:
    """`vmc_messages` already encoded, byte for byte the same, by a fast path (the sink's)."""
    out: list[bytes] = []
    w = None
    if pose.ik is not None:
        _, w, lp, lr = bone_arrays(pose.ik)
        rows = np.concatenate([lp @ _C.T, _unity_quats(lr)], axis=1).tolist()
        out.append(_ROOT_BYTES)
        out.extend(head + _F7.pack(*row) for head, row in zip(_BONE_HEAD, rows))
    for serial, p, q in _tracker_rows(pose, w):
        out.append(_TRACKER_HEAD[serial] + _F7.pack(*p.tolist(), *q.tolist()))
    out.append(_OK_BYTES[pose.ik is not None])
    out.append(_T_HEAD + struct.pack(">f", t_s))
    return out


def _valid(pose: PoseFrame) -> np.ndarray:
    """B bool: the blobs fused this frame with a finite position."""
    points = pose.blobs_m
    return np.asarray(pose.fused.valid, dtype=bool) & np.isfinite(points).all(axis=1)


def osc_messages(pose: PoseFrame, t_s: float) -> list[Message]:
    """The plain OSC messages of one pose (module docstring), blobcap's world frame."""
    out = [Message("/blobcap/pose", (int(pose.index) % 2**31, float(t_s)))]
    points, valid = pose.blobs_m, _valid(pose)
    for i, blob in enumerate(BLOB_NAMES):
        if valid[i]:
            x, y, z = (float(v) for v in points[i])
            out.append(Message(f"/blobcap/blob/{blob}", (x, y, z)))
    if pose.ik is not None:
        for j, name in enumerate(JOINT_NAMES):
            x, y, z = (float(v) for v in pose.ik.joints_m[j])
            out.append(Message(f"/blobcap/joint/{name}", (x, y, z)))
    return out


def osc_encoded(pose: PoseFrame, t_s: float) -> list[bytes]:
    """`osc_messages`, encoded."""
    return [encode_message(m.address, m.args) for m in osc_messages(pose, t_s)]


def pack_bundles(messages: Sequence[bytes], max_datagram: int, timetag: int = IMMEDIATELY) -> list[bytes]:
    """Encoded messages in as few bundles of at most `max_datagram` bytes as their order allows
    (one message too big alone still gets a bundle of its own)."""
    out, group, size = [], [], 16
    for m in messages:
        if group and size + 4 + len(m) > max_datagram:
            out.append(encode_bundle(group, timetag))
            group, size = [], 16
        group.append(m)
        size += 4 + len(m)
    if group:
        out.append(encode_bundle(group, timetag))
    return out


# -- sending --------------------------------------------------------------------------------------


def parse_destination(text: str) -> tuple[str, int]:
    """"HOST:PORT" (or "[IPv6]:PORT") → (host, port); ValueError naming what is wrong."""
    host, sep, port = text.strip().rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host:
        raise ValueError(f"destination {text!r}: give HOST:PORT, e.g. 127.0.0.1:9000 (VMC apps listen on {VMC_PORT})")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 1 <= number <= 65535:
        raise ValueError(f"destination {text!r}: the port must be 1 to 65535")
    return host, number


def _open_socket(text: str) -> socket.socket:
    host, port = parse_destination(text)
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    except socket.gaierror as exc:
        raise ConfigError(f"stream destination {text}: cannot resolve {host!r} ({exc.strerror})") from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.setblocking(False)
        sock.connect(address)      # UDP: no packet is sent; ICMP errors then reach send()
    except OSError as exc:
        sock.close()
        raise ConfigError(f"stream destination {text}: {exc.strerror or exc}") from None
    return sock


class UdpStreamSink:
    """A pose sink sending each pose's bundle(s) to every destination (module docstring:
    Sending). build: pose, t_s → the encoded messages. Counts: `sent` datagrams, `dropped` (socket buffer
    full), `errors` (refused, unreachable, too big; a pose that failed to build). Thread-safe
    to call `stats` from anywhere; `close` ends it (later poses are ignored)."""

    kind = "OSC"

    def __init__(self, destinations: Sequence[str], build: Callable[[PoseFrame, float], list[bytes]], *,
                 max_datagram: int = 8192) -> None:
        if not destinations:
            raise ValueError("a stream needs at least one destination")
        if not 64 <= max_datagram <= 65507:
            raise ValueError(f"max_datagram must be 64 to 65507 bytes, not {max_datagram}")
        self.destinations = tuple(destinations)
        self.build = build
        self.max_datagram = max_datagram
        n = len(self.destinations)
        self.sent, self.dropped, self.errors = [0] * n, [0] * n, [0] * n
        self.poses = 0
        self.build_errors = 0
        self._t0_ns: int | None = None
        self._closed = False
        self._sockets: list[socket.socket] = []
        try:
            for d in self.destinations:
                self._sockets.append(_open_socket(d))
        except BaseException:
            self.close()
            raise

    def packets(self, pose: PoseFrame) -> list[bytes]:
        """The datagrams of one pose (each a bundle)."""
        if self._t0_ns is None:
            self._t0_ns = pose.t_capture_ns
        t_s = (pose.t_capture_ns - self._t0_ns) / 1e9
        return pack_bundles(self.build(pose, t_s), self.max_datagram)

    def write(self, pose: PoseFrame) -> None:
        """Send one pose (on the sink's thread, `streaming`); never raises, never waits."""
        if self._closed:
            return
        try:
            datagrams = self.packets(pose)
        except Exception:       # a bug here must not stop the capture: counted, logged once
            self.build_errors += 1
            if self.build_errors == 1:
                logger.exception("%s stream: a pose could not be encoded", self.kind)
            return
        self.poses += 1
        for i, sock in enumerate(self._sockets):
            for data in datagrams:
                try:
                    sock.send(data)
                    self.sent[i] += 1
                except BlockingIOError:
                    self.dropped[i] += 1
                except OSError:
                    self.errors[i] += 1

    __call__ = write

    def flush(self) -> None:
        """Nothing waits here (a BackgroundSink's writer)."""

    def stats(self) -> dict[str, object]:
        """Per destination: datagrams sent, dropped, errors; and the poses streamed."""
        return {"poses": self.poses, "build_errors": self.build_errors,
                "destinations": {d: {"sent": s, "dropped": x, "errors": e}
                                 for d, s, x, e in zip(self.destinations, self.sent, self.dropped, self.errors)}}

    def close(self) -> None:
        """Close the sockets: after the last `write` (a BackgroundSink closes its writer on its
        thread's end)."""
        self._closed = True
        for sock in self._sockets:
            sock.close()
        if self.poses:
            for d, s, x, e in zip(self.destinations, self.sent, self.dropped, self.errors):
                logger.info("%s stream to %s: %d datagrams sent, %d dropped, %d errors", self.kind, d, s, x, e)


class VmcSink(UdpStreamSink):
    """VMC protocol bundles (module docstring) to `destinations` ("HOST:PORT"), each body with
    its own skeleton (its joints exactly)."""

    kind = "VMC"

    def __init__(self, destinations: Sequence[str], *, max_datagram: int = 8192) -> None:
        super().__init__(destinations, vmc_encoded, max_datagram=max_datagram)


class OscSink(UdpStreamSink):
    """Plain OSC bundles of blobs and joints (module docstring) to `destinations`."""

    kind = "OSC"

    def __init__(self, destinations: Sequence[str], *, max_datagram: int = 8192) -> None:
        super().__init__(destinations, osc_encoded, max_datagram=max_datagram)


@contextlib.contextmanager
def streaming(vmc: Sequence[str] = (), osc: Sequence[str] = ()) -> Iterator[list[BackgroundSink]]:
    """The stream sinks asked for (none, VMC, plain OSC) while the block runs; closed after it.
    Each runs on its own thread (`host.sinks.BackgroundSink`, latest pose wins: a receiver that
    falls behind gets the newest pose, never a backlog), so encoding and sending cost the pose
    loop nothing but a hand-over. ConfigError for a destination that cannot be resolved or opened."""
    sinks: list[BackgroundSink] = []
    try:
        if vmc:
            sinks.append(BackgroundSink(VmcSink(vmc), "VMC", policy=LATEST, depth=2))
        if osc:
            sinks.append(BackgroundSink(OscSink(osc), "OSC", policy=LATEST, depth=2))
        yield sinks
    finally:
        for s in reversed(sinks):
            s.close()

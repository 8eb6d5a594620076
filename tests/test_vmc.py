# SPDX-License-Identifier: MIT
"""Streaming out (host.stream): OSC bytes (golden, our decoder, python-osc's), the VMC mapping
(Unity's frame both ways; the bones rebuild the body's joints by forward kinematics), the UDP
sinks (never blocking, counting), the config and the command line."""

from __future__ import annotations

import math
import queue
import socket
import struct
import threading
import time

import numpy as np
import pytest
from pythonosc import osc_bundle, osc_message, osc_message_builder
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

from hal.errors import ConfigError
from hal.wire import BLOB_NAMES
from host import config as host_config
from host.body import JOINT_NAMES, rot_x, rot_y, rot_z
from host.stream import osc
from host.stream.vmc import (TRACKER_SERIALS, UNITY_FROM_WORLD, OscSink, UdpStreamSink, VmcSink,
                             matrix_from_quat, osc_encoded, osc_messages, pack_bundles, parse_destination,
                             quat_from_matrix, quats_from_matrices, streaming, to_unity, to_world, unity_quat,
                             unity_rotation, vmc_encoded, vmc_messages)
from test_export import _poses

# -- OSC bytes --------------------------------------------------------------------------------------

GOLDEN_MESSAGE = (b"/a/b\x00\x00\x00\x00"            # address, NUL-padded to 8
                  b",ifsb\x00\x00\x00"               # type tags: 5 chars + NUL, padded to 8
                  b"\xff\xff\xff\xfe"                # int32 -2
                  b"\x3f\xc0\x00\x00"                # float32 1.5
                  b"hip\x00"                         # "hip": exactly 4 with its NUL
                  b"\x00\x00\x00\x05\x01\x02\x03\x04\x05\x00\x00\x00")   # blob of 5, padded to 8


def test_a_message_encodes_to_the_golden_bytes_and_back():
    data = osc.encode_message("/a/b", [-2, 1.5, "hip", b"\x01\x02\x03\x04\x05"])
    assert data == GOLDEN_MESSAGE
    assert osc.decode(data) == osc.Message("/a/b", (-2, 1.5, "hip", b"\x01\x02\x03\x04\x05"))


def test_a_bundle_encodes_to_the_golden_bytes_and_back():
    t = osc.ntp_timetag(1.25)            # 1970-01-01 00:00:01.25 UTC
    assert t == ((osc.NTP_UNIX_OFFSET_S + 1) << 32) | (1 << 30)
    inner = osc.encode_message("/T", [0.5])
    assert inner == b"/T\x00\x00,f\x00\x00\x3f\x00\x00\x00"
    data = osc.encode_bundle([inner, osc.Message("/ok", (1,))], timetag=t)
    assert data == (b"#bundle\x00" + struct.pack(">Q", t)
                    + b"\x00\x00\x00\x0c" + inner
                    + b"\x00\x00\x00\x0c" + b"/ok\x00,i\x00\x00\x00\x00\x00\x01")
    assert osc.decode(data) == osc.Bundle(t, (osc.Message("/T", (0.5,)), osc.Message("/ok", (1,))))
    assert osc.timetag_unix_s(t) == 1.25
    immediate = osc.encode_bundle([inner])
    assert immediate[8:16] == b"\x00" * 7 + b"\x01"


@pytest.mark.parametrize("args", [(), ("",), ("abc",), ("abcd",), (b"",), (b"abcd",), (0, 2**31 - 1, -2**31),
                                  (1e-3, -7.25, float("inf")), ("x", 3, 0.25, b"\x00\xff", "y" * 9)])
def test_our_decoder_reads_back_what_we_encode(args):
    data = osc.encode_message("/x", args)
    assert len(data) % 4 == 0
    back = osc.decode_message(data)
    assert back.address == "/x"
    assert len(back.args) == len(args)
    for a, b in zip(args, back.args):
        assert b == (struct.unpack(">f", struct.pack(">f", a))[0] if isinstance(a, float) else a)
    nested = osc.encode_bundle([data, osc.encode_bundle([data], 7)], 9)
    assert osc.decode(nested) == osc.Bundle(9, (back, osc.Bundle(7, (back,))))


@pytest.mark.parametrize("data", [b"", b"/a\x00", b"/a\x00\x00", b"a\x00\x00\x00,\x00\x00\x00",
                                  b"/a\x00\x00,i\x00\x00", b"/a\x00\x00,q\x00\x00", b"/a\x00\x00,\x00\x00\x00xxxx",
                                  b"/a\x00x,\x00\x00\x00", b"#bundle\x00", b"#bundle\x00" + b"\x00" * 8 + b"\x00\x00\x00\x08"])
def test_malformed_bytes_are_an_osc_error(data):
    with pytest.raises(osc.OscError):
        osc.decode(data)


def test_bad_arguments_are_refused():
    for bad in (True, None, 2**31, [1]):
        with pytest.raises((TypeError, ValueError)):
            osc.encode_message("/a", [bad])
    with pytest.raises(ValueError):
        osc.encode_message("a", [])


def test_python_osc_reads_our_bytes_and_we_read_its():
    msg = osc_message.OscMessage(GOLDEN_MESSAGE)
    assert msg.address == "/a/b"
    assert list(msg.params) == [-2, 1.5, "hip", b"\x01\x02\x03\x04\x05"]
    t = osc.ntp_timetag(1_700_000_000.5)
    bundle = osc_bundle.OscBundle(osc.encode_bundle([GOLDEN_MESSAGE, osc.encode_message("/T", [2.0])], t))
    assert bundle.num_contents == 2
    assert [m.address for m in bundle] == ["/a/b", "/T"]
    assert bundle.timestamp == pytest.approx(1_700_000_000.5, abs=1e-6)
    builder = osc_message_builder.OscMessageBuilder("/VMC/Ext/Bone/Pos")
    for a in ("Hips", 0.5, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0):
        builder.add_arg(a, "s" if isinstance(a, str) else "f")
    assert osc.decode(builder.build().dgram) == osc.Message("/VMC/Ext/Bone/Pos", ("Hips", 0.5, -1.0, 2.0, 0.0, 0.0,
                                                                                   0.0, 1.0))


# -- Unity's frame ----------------------------------------------------------------------------------


def _unity_matrix(q):
    """Unity's Quaternion → rotation matrix (the standard formula, written out again here)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_the_frame_mapping_on_known_vectors_both_ways():
    right, forward, up = (1, 0, 0), (0, 1, 0), (0, 0, 1)          # blobcap: the subject at pan 0
    assert to_unity(right).tolist() == [1, 0, 0]                   # Unity: x right
    assert to_unity(up).tolist() == [0, 1, 0]                      # y up
    assert to_unity(forward).tolist() == [0, 0, 1]                 # z forward
    assert to_unity((1.0, 2.0, 3.0)).tolist() == [1.0, 3.0, 2.0]
    assert to_world((1.0, 3.0, 2.0)).tolist() == [1.0, 2.0, 3.0]
    assert np.linalg.det(UNITY_FROM_WORLD) == -1.0                 # right-handed → left-handed
    pts = np.random.default_rng(1).normal(size=(20, 3))
    assert np.array_equal(to_world(to_unity(pts)), pts)


def test_the_frame_mapping_on_known_rotations_both_ways():
    # Turning left by 90° (world: +90° about z, facing +y → facing −x) is Unity's
    # Quaternion.Euler(0, −90, 0) = (0, −sin 45°, 0, cos 45°): Unity's +y turns are clockwise from above.
    h = math.sqrt(0.5)
    q_world = quat_from_matrix(rot_z(math.pi / 2))
    assert np.allclose(q_world, (0, 0, h, h))
    q_u = unity_quat(q_world)
    assert np.allclose(q_u, (0, -h, 0, h))
    assert np.allclose(_unity_matrix(q_u) @ (0, 0, 1), (-1, 0, 0))       # Unity forward → Unity left
    # Bowing forward (world: +90° about x turns up +z into forward... that is −y; so −90° about x
    # turns the head forward): Unity's +90° about x (Euler(90, 0, 0)) tips its +y forward to +z.
    q_u = unity_quat(quat_from_matrix(rot_x(-math.pi / 2)))
    assert np.allclose(q_u, (h, 0, 0, h))
    assert np.allclose(_unity_matrix(q_u) @ (0, 1, 0), (0, 0, 1))
    rng = np.random.default_rng(2)
    for _ in range(200):
        r = rot_z(rng.uniform(-4, 4)) @ rot_y(rng.uniform(-4, 4)) @ rot_x(rng.uniform(-4, 4))
        q = quat_from_matrix(r)
        assert np.allclose(matrix_from_quat(q), r, atol=1e-12)
        assert np.allclose(_unity_matrix(unity_quat(q)), unity_rotation(r), atol=1e-12)   # the quaternion and C·R·C agree
        assert np.allclose(unity_quat(unity_quat(q)), q)                                  # back again
        v = rng.normal(size=3)
        # The same physical turn: rotate in one frame, or convert, rotate, convert back.
        assert np.allclose(to_world(_unity_matrix(unity_quat(q)) @ to_unity(v)), r @ v, atol=1e-12)
    rs = np.stack([rot_z(a) @ rot_x(b) for a, b in rng.uniform(-4, 4, size=(50, 2))] + [np.diag([1.0, -1, -1]),
                  np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)])
    for r, q in zip(rs, quats_from_matrices(rs)):
        assert np.allclose(q, quat_from_matrix(r), atol=1e-12) or np.allclose(q, -np.array(quat_from_matrix(r)))
        assert np.allclose(matrix_from_quat(q), r, atol=1e-12)


# -- the VMC messages: received by python-osc, rebuilt by forward kinematics -----------------------------

# HumanBodyBones' hierarchy and the body point each bone sits at, written out again here.
PARENT = {"Hips": None, "Spine": "Hips", "Chest": "Spine", "Neck": "Chest", "Head": "Neck",
          "LeftUpperArm": "Chest", "LeftLowerArm": "LeftUpperArm", "LeftHand": "LeftLowerArm",
          "RightUpperArm": "Chest", "RightLowerArm": "RightUpperArm", "RightHand": "RightLowerArm",
          "LeftUpperLeg": "Hips", "LeftLowerLeg": "LeftUpperLeg", "LeftFoot": "LeftLowerLeg", "LeftToes": "LeftFoot",
          "RightUpperLeg": "Hips", "RightLowerLeg": "RightUpperLeg", "RightFoot": "RightLowerLeg",
          "RightToes": "RightFoot"}
AT_JOINT = {"Spine": "torso", "Neck": "neck", "Head": "head", "LeftUpperArm": "left_shoulder",
            "LeftLowerArm": "left_elbow", "LeftHand": "left_wrist", "RightUpperArm": "right_shoulder",
            "RightLowerArm": "right_elbow", "RightHand": "right_wrist", "LeftUpperLeg": "left_hip",
            "LeftLowerLeg": "left_knee", "LeftFoot": "left_ankle", "LeftToes": "left_foot",
            "RightUpperLeg": "right_hip", "RightLowerLeg": "right_knee", "RightFoot": "right_ankle",
            "RightToes": "right_foot"}


def _joint(ik, name):
    return ik.joints_m[JOINT_NAMES.index(name)]


def _expected_points(ik):
    out = {b: _joint(ik, j) for b, j in AT_JOINT.items()}
    out["Hips"] = 0.5 * (_joint(ik, "left_hip") + _joint(ik, "right_hip"))
    out["Chest"] = 0.5 * (_joint(ik, "torso") + _joint(ik, "neck"))
    return out


@pytest.fixture(scope="module")
def poses():
    """A short simulated run: arms over the head, then kicks (far from the rest pose)."""
    _, a = _poses("exercise", 24, step=5)
    _, b = _poses("kick", 24, step=5, start=24)
    return [p for p in a + b if p.ik is not None]


class Receiver:
    """python-osc's UDP server and dispatcher on a free loopback port, collecting every message."""

    def __init__(self):
        self.messages: queue.Queue = queue.Queue()
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(lambda address, *args: self.messages.put((address, args)))
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def until(self, address, timeout=5.0):
        """Every message up to and including the next one at `address`."""
        out = []
        while True:
            m = self.messages.get(timeout=timeout)
            out.append(m)
            if m[0] == address:
                return out

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def _chain(bones, offsets=None):
    """Forward kinematics in Unity's frame from the decoded Root and Bone values; world joints back
    in blobcap's frame. offsets: local positions to use instead of the streamed ones."""
    root_p, root_q = bones["root"]
    world = {}
    for name in PARENT:                       # parents first (dict order)
        lp, lq = bones[name]
        if offsets is not None and PARENT[name] is not None:
            lp = offsets[name]
        pp, pr = (root_p, _unity_matrix(root_q)) if PARENT[name] is None else world[PARENT[name]]
        world[name] = (pp + pr @ lp, pr @ _unity_matrix(lq))
    return {n: to_world(p) for n, (p, _) in world.items()}, {n: r for n, (_, r) in world.items()}


def _decoded_bones(messages):
    bones = {}
    for address, args in messages:
        if address in ("/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos"):
            bones[args[0]] = (np.array(args[1:4], dtype=float), np.array(args[4:8], dtype=float))
    return bones


def test_vmc_bundles_received_by_python_osc_rebuild_the_joints_to_1mm(receiver, poses):
    sink = VmcSink([f"127.0.0.1:{receiver.port}"])
    errors_mm, rigid_mm, offsets = [], [], None
    try:
        for pose in poses:
            sink(pose)
            got = receiver.until("/VMC/Ext/T")
            addresses = [a for a, _ in got]
            assert addresses[0] == "/VMC/Ext/Root/Pos" and addresses[-2:] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
            assert addresses.count("/VMC/Ext/Bone/Pos") == len(PARENT)
            assert dict(got)["/VMC/Ext/OK"] == (1,)
            assert got[0][1][0] == "root"
            bones = _decoded_bones(got)
            assert set(bones) == set(PARENT) | {"root"}
            for _, q in bones.values():
                assert abs(np.linalg.norm(q) - 1) < 1e-6
            joints, _ = _chain(bones)
            want = _expected_points(pose.ik)
            errors_mm.extend(1000 * np.linalg.norm(joints[b] - want[b]) for b in PARENT)
            # A receiver driving its own rigid avatar uses only the rotations: the bone offsets
            # are the skeleton's, the same in every pose, so the first pose's do for all.
            if offsets is None:
                offsets = {n: bones[n][0] for n in PARENT}
            rebuilt, _ = _chain(bones, offsets)
            rigid_mm.extend(1000 * np.linalg.norm(rebuilt[b] - want[b]) for b in PARENT)
            trackers = {args[0]: np.array(args[1:4]) for a, args in got if a == "/VMC/Ext/Tra/Pos"}
            valid = pose.fused.valid
            assert set(trackers) == {TRACKER_SERIALS[i] for i in range(len(BLOB_NAMES)) if valid[i]}
            for i, serial in enumerate(TRACKER_SERIALS):
                if serial in trackers:
                    assert np.allclose(to_world(trackers[serial]), pose.blobs_m[i], atol=1e-6)
    finally:
        sink.close()
    print(f"\nVMC bones → joints by FK over {len(poses)} poses: median {np.median(errors_mm):.4f} mm, "
          f"max {np.max(errors_mm):.4f} mm; rotations only (fixed offsets): max {np.max(rigid_mm):.4f} mm")
    assert len(poses) >= 30
    assert max(errors_mm) <= 1.0
    assert max(rigid_mm) <= 1.0
    assert sink.stats()["destinations"][f"127.0.0.1:{receiver.port}"]["errors"] == 0


def test_the_rest_pose_streams_as_a_t_pose_turned_down(poses):
    """At the rest pose (arms hanging) the trunk, legs and feet are at the identity and each upper
    arm is the T-pose's arm turned down by 90° about Unity's z (left: −90°, right: +90° in
    Unity's sense, which turns +y towards −x)."""
    import dataclasses

    from host.body import BodyDims, Pose, forward_kinematics
    from host.ik import IKResult

    dims = BodyDims.from_height(1.75)
    pose = Pose.rest((0.0, 0.0, 1.0))
    fk = forward_kinematics(pose, dims)
    ik = IKResult(pose=pose, joints_m=fk.joints_m, reached=np.ones(4, bool), goal_distances_m=np.zeros(4),
                  swivels_rad=np.zeros(4), dims=dims)
    frame = dataclasses.replace(poses[0], ik=ik)
    local = {m.args[0]: m.args[4:8] for m in vmc_messages(frame, 0.0) if m.address == "/VMC/Ext/Bone/Pos"}
    h = math.sqrt(0.5)
    for name, q in local.items():
        if "Arm" not in name or "Lower" in name:
            assert np.allclose(q, (0, 0, 0, 1), atol=1e-12), name
    left, right = local["LeftUpperArm"], local["RightUpperArm"]
    assert np.allclose(_unity_matrix(left) @ (-1, 0, 0), (0, -1, 0))     # the T-pose's left arm → down
    assert np.allclose(_unity_matrix(right) @ (1, 0, 0), (0, -1, 0))
    assert np.allclose(np.abs(left), (0, 0, h, h)) and np.allclose(np.abs(right), (0, 0, h, h))


def test_the_fast_encoder_is_byte_identical_to_the_messages(poses):
    for pose in poses[:10]:
        assert vmc_encoded(pose, 1.25) == [osc.encode_message(m.address, m.args) for m in vmc_messages(pose, 1.25)]
    import dataclasses
    bare = dataclasses.replace(poses[0], ik=None)
    msgs = vmc_messages(bare, 0.0)
    assert [m.address for m in msgs if m.address != "/VMC/Ext/Tra/Pos"] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
    assert msgs[-2].args == (0,)           # no body: not "loaded"
    for m in msgs:
        if m.address == "/VMC/Ext/Tra/Pos":
            assert m.args[4:] == (0.0, 0.0, 0.0, 1.0)
    assert vmc_encoded(bare, 0.0) == [osc.encode_message(m.address, m.args) for m in msgs]


def test_each_pose_is_one_bundle_and_large_ones_split():
    msgs = [osc.encode_message("/m", ["x" * 40]) for _ in range(30)]
    one = pack_bundles(msgs, 8192)
    assert len(one) == 1 and len(osc.decode(one[0]).elements) == 30
    parts = pack_bundles(msgs, 500)
    assert all(len(p) <= 500 for p in parts) and len(parts) > 1
    assert sum(len(osc.decode(p).elements) for p in parts) == 30


# -- plain OSC -----------------------------------------------------------------------------------------


def test_plain_osc_received_by_python_osc(receiver, poses):
    sink = OscSink([f"127.0.0.1:{receiver.port}"])
    try:
        for pose in poses[:5]:
            sink(pose)
            got = receiver.until("/blobcap/joint/right_foot")
            assert got[0][0] == "/blobcap/pose" and got[0][1][0] == pose.index
            values = dict(got)
            for i, blob in enumerate(BLOB_NAMES):
                if pose.fused.valid[i]:
                    assert np.allclose(values[f"/blobcap/blob/{blob}"], pose.blobs_m[i], atol=1e-6)
            for j, name in enumerate(JOINT_NAMES):
                assert np.allclose(values[f"/blobcap/joint/{name}"], pose.ik.joints_m[j], atol=1e-6)
    finally:
        sink.close()
    assert osc_encoded(poses[0], 0.0) == [osc.encode_message(m.address, m.args) for m in osc_messages(poses[0], 0.0)]


# -- never blocking ------------------------------------------------------------------------------------


def _closed_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _cost_us(sink, pose, n=200):
    times = []
    for _ in range(n):
        t = time.perf_counter_ns()
        sink(pose)
        times.append(time.perf_counter_ns() - t)
    return float(np.median(times)) / 1e3


def test_an_absent_receiver_never_blocks_and_is_counted(poses):
    port = _closed_port()
    with streaming(vmc=[f"127.0.0.1:{port}", f"localhost:{port}"], osc=[f"127.0.0.1:{port}"]) as sinks:
        vmc, plain = sinks
        for pose in poses * 3:
            for s in sinks:
                s(pose)                                     # no exception
    stats = vmc.stats()                                     # after close: every pose accounted for
    assert stats.poses == 3 * len(poses) and stats.written + stats.dropped == stats.poses
    assert stats.errors == 0 and stats.written >= 1 and stats.cost_ms is not None
    for d in stats.detail["destinations"].values():
        assert d["errors"] > 0                              # refused (ICMP), counted
        assert d["sent"] + d["dropped"] + d["errors"] == stats.written
    assert plain.stats().detail["destinations"][f"127.0.0.1:{port}"]["errors"] > 0


def test_a_stalled_stream_keeps_the_newest_pose_and_never_holds_the_loop(poses):
    """LATEST policy: while the sender is stuck, each new pose replaces the oldest waiting one
    (counted as dropped), and the loop's call returns at once (a causal check: the sender is
    still stalled when the last pose is handed over)."""
    from host.sinks import LATEST, BackgroundSink

    release, started, sent = threading.Event(), threading.Event(), []

    class Stuck:
        def write(self, pose):
            started.set()
            assert release.wait(60), "the test never released the stalled sender"
            sent.append(pose.index)

        def flush(self):
            pass

        def close(self):
            pass

    sink = BackgroundSink(Stuck(), "VMC", policy=LATEST, depth=2)
    sink(poses[0])
    assert started.wait(60)
    for pose in poses[1:]:
        sink(pose)
    assert not release.is_set() and sent == []
    release.set()
    sink.close()
    assert sent == [poses[0].index, poses[-2].index, poses[-1].index]
    assert sink.stats().dropped == len(poses) - 3


def test_a_full_socket_buffer_drops_and_counts(poses):
    class Full:
        def send(self, data):
            raise BlockingIOError

        def close(self):
            pass

    sink = VmcSink(["127.0.0.1:9"])
    sink._sockets[0].close()
    sink._sockets = [Full()]
    for pose in poses[:7]:
        sink(pose)
    assert sink.stats()["destinations"]["127.0.0.1:9"] == {"sent": 0, "dropped": 7, "errors": 0}
    sink.close()
    sink(poses[0])                                          # closed: ignored
    assert sink.poses == 7


def test_a_slow_receiver_never_blocks(poses):
    """A receiver that never reads: its socket buffer fills, the sender's sends still return at once."""
    slow = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.bind(("127.0.0.1", 0))
    try:
        sink = VmcSink([f"127.0.0.1:{slow.getsockname()[1]}"])
        t0 = time.monotonic()
        for pose in poses * 10:
            sink(pose)
        assert time.monotonic() - t0 < 10.0
        d = next(iter(sink.stats()["destinations"].values()))
        assert d["sent"] + d["dropped"] + d["errors"] == 10 * len(poses)
        sink.close()
    finally:
        slow.close()


def test_cost_per_pose(poses, receiver):
    out = {}
    for cls in (VmcSink, OscSink):
        sink = cls([f"127.0.0.1:{receiver.port}"])
        out[cls.__name__] = _cost_us(sink, poses[-1])
        sink.close()
    print(f"\nbuild + encode + send one pose, median: VMC {out['VmcSink']:.0f} µs, plain OSC {out['OscSink']:.0f} µs")
    assert all(v < 20_000 for v in out.values())


def test_a_pose_that_fails_to_build_is_counted_not_raised(poses):
    def broken(pose, t_s):
        raise RuntimeError("bug")

    sink = UdpStreamSink(["127.0.0.1:9"], broken)
    sink(poses[0])
    assert sink.build_errors == 1 and sink.poses == 0
    sink.close()


# -- config and command line ------------------------------------------------------------------------


def test_destinations_are_checked():
    assert parse_destination("127.0.0.1:39539") == ("127.0.0.1", 39539)
    assert parse_destination("[::1]:9000") == ("::1", 9000)
    for bad in ("nohost", ":9000", "h:0", "h:70000", "h:x"):
        with pytest.raises(ValueError):
            parse_destination(bad)
    with pytest.raises(ConfigError):
        VmcSink(["no-such-host.invalid:39539"])


def test_the_stream_table_in_a_host_config(tmp_path):
    path = tmp_path / "host.toml"
    path.write_text('[stream]\nvmc = ["127.0.0.1:39539", "10.0.0.2:39539"]\nosc = ["127.0.0.1:7000"]\n')
    cfg = host_config.load(path)
    assert cfg.stream.vmc == ("127.0.0.1:39539", "10.0.0.2:39539")
    assert cfg.stream.osc == ("127.0.0.1:7000",)
    text = host_config.dumps(cfg)
    assert '[stream]\nvmc = ["127.0.0.1:39539", "10.0.0.2:39539"]\nosc = ["127.0.0.1:7000"]' in text
    path.write_text('[stream]\nvmc = ["nope"]\n')
    with pytest.raises(ConfigError, match="vmc"):
        host_config.load(path)
    assert host_config.override(cfg, {"stream.osc": ("h:1",)}).stream.osc == ("h:1",)


@pytest.mark.parametrize("command", ["run", "demo"])
def test_vmc_and_osc_options_reach_the_config(command):
    from typer.testing import CliRunner

    from host.cli import app

    result = CliRunner().invoke(app, [command, "--vmc", "127.0.0.1:39539,127.0.0.1:39540", "--osc",
                                      "127.0.0.1:7000", "--print-config"])
    assert result.exit_code == 0, result.output
    assert '[stream]\nvmc = ["127.0.0.1:39539", "127.0.0.1:39540"]\nosc = ["127.0.0.1:7000"]' in result.output
    bad = CliRunner().invoke(app, [command, "--vmc", "127.0.0.1", "--print-config"])
    assert bad.exit_code != 0 and "--vmc" in bad.output


def test_assemble_puts_the_streams_among_the_sinks(receiver, poses):
    from hal.calibration import arc_rig
    from hal.clock import FakeClock
    from host.compose import assemble
    from host.loop import PipelineConfig
    from host.receiver import Receiver as BlobReceiver
    from host.recording.record import NoLink

    rig = arc_rig(2)
    config = PipelineConfig()
    clock = FakeClock(0)
    blob_receiver = BlobReceiver(NoLink(), [0, 1], config.receiver, clock)
    with assemble(rig, config, clock=clock, receiver=blob_receiver, feedback=False, offline=True,
                  stream=host_config.StreamOptions(vmc=(f"127.0.0.1:{receiver.port}",))) as host:
        sinks = host.sinks()
        assert host.stream_sinks and host.stream_sinks[0] in sinks
        for s in sinks:
            s(poses[0])
        assert receiver.until("/VMC/Ext/T")[0][0] == "/VMC/Ext/Root/Pos"
    assert host.stream_sinks[0].writer._closed

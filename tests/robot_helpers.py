# SPDX-License-Identifier: MIT
"""Test doubles for the robot link: a recording servo bus and synthetic poses."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from hal.errors import DeviceError, DeviceTimeout
from hal.servo.bus import ServoInfo
from host.body import BodyDims, Pose, forward_kinematics
from host.ik import solve


@dataclass
class FakeBus:
    """A `hal.servo` bus that records every call. positions: what read_positions reports (raw);
    silent: ids that never answer; fail_writes: raise DeviceError on write_goals while True."""

    protocol: str = "dynamixel2"
    feedback: str = "measured"
    torque: str = "register"
    port: str = "fake://"
    positions: dict[int, int] = field(default_factory=dict)
    silent: set[int] = field(default_factory=set)
    fail_writes: bool = False
    calls: list[tuple] = field(default_factory=list)
    closed: bool = False

    def ping(self, servo_id: int) -> ServoInfo:
        self.calls.append(("ping", servo_id))
        if servo_id in self.silent:
            raise DeviceTimeout(f"servo {servo_id} on {self.port} (dynamixel2): no answer to ping within 50 ms")
        return ServoInfo(servo_id, self.protocol, 1020, "XM430-W350", 46)

    def write_goals(self, goals: Mapping[int, int]) -> None:
        if self.fail_writes:
            raise DeviceError(f"serial port {self.port}: write failed (Input/output error); is the adapter "
                              f"still plugged in?")
        self.calls.append(("goals", dict(goals)))

    def set_torque(self, ids: Iterable[int], on: bool) -> None:
        self.calls.append(("torque", tuple(ids), on))

    def set_speed(self, speeds: Mapping[int, int]) -> None:
        self.calls.append(("speed", dict(speeds)))

    def read_positions(self, ids: Iterable[int]):
        ids = list(ids)
        self.calls.append(("read", tuple(ids)))
        if self.feedback != "measured":
            return None
        silent = [i for i in ids if i in self.silent]
        if silent:
            raise DeviceTimeout(f"servo {', '.join(map(str, silent))} on {self.port} (dynamixel2): no answer to "
                                f"sync read within 50 ms")
        return {i: self.positions.get(i, 2048) for i in ids}

    def read_commanded(self, ids):
        return {}

    def close(self) -> None:
        self.closed = True
        self.calls.append(("close",))

    # -- what was sent ---------------------------------------------------------------------------
    def goals(self) -> list[dict[int, int]]:
        return [c[1] for c in self.calls if c[0] == "goals"]

    def torque_calls(self) -> list[tuple]:
        return [c for c in self.calls if c[0] == "torque"]


def pose_frame(index: int, t_capture_ns: int, pose: Pose | None = None, valid: bool = True):
    """A minimal stand-in for `host.loop.PoseFrame`: what the link reads of it."""
    pose = pose or Pose.rest()
    ik = SimpleNamespace(pose=pose)
    fused = SimpleNamespace(valid=np.full(6, valid))
    return SimpleNamespace(index=index, t_capture_ns=t_capture_ns, ik=ik, fused=fused)


def arm_pose(flexion_deg: float, side: str = "right") -> Pose:
    """The IK's body with one arm raised forward by `flexion_deg` (straight), the rest at rest."""
    dims = BodyDims.from_height(1.75)
    fk = forward_kinematics(Pose.rest((0.0, 0.0, 1.0)), dims)
    blobs = fk.blobs_m.copy()
    reach = 0.9995 * (dims.upper_arm_m + dims.forearm_m + dims.hand_m)
    a = math.radians(flexion_deg)
    blob = 2 if side == "right" else 1
    blobs[blob] = fk.joint(f"{side}_shoulder") + reach * np.array([0.0, math.sin(a), -math.cos(a)])
    return solve(blobs, dims).pose

# SPDX-License-Identifier: MIT
"""Free-running cameras: grouping around the reference camera's frame grid, and each view moved
to its group's instant along its own 2-D track."""

from __future__ import annotations

import random

import pytest

from hal.wire import Blob, BlobPacket, Status
from host.align import AlignConfig, align_group
from host.receiver import Assembler

P = 33_333_333
T0 = 1_000_000_000_000
LATENCY = 4_000_000


def moving_packet(cam: int, k: int, t_ns: int, *, status=Status.TRACKED, reliability=300, jump=0.0) -> BlobPacket:
    """A blob moving at 600 px/s in x and -300 px/s in y: its position is a function of time."""
    t_s = (t_ns - T0) / 1e9
    blob = Blob(1, status, 100.0 + 600.0 * t_s + jump, 200.0 - 300.0 * t_s, reliability, reliability)
    still = Blob(0, Status.TRACKED, 50.0, 60.0, 400, 400)
    return BlobPacket(camera_id=cam, seq=k, counter=k, t_capture_ns=t_ns, t_processed_ns=t_ns, t_sent_ns=t_ns,
                      width=640, height=480, blobs=(still, blob))


def group_through_assembler(phases, frames, cams=(0, 1, 2, 3), make=moving_packet, seed=0):
    """Every camera's frames (capture T0 + (k + phase)·P) through an Assembler, arriving in capture
    order with a little jitter; returns the groups and the arrival time of each."""
    rng = random.Random(seed)
    asm = Assembler(cams, P)
    todo = []
    for c in cams:
        for k in range(frames):
            t = T0 + k * P + round(phases[c] * P)
            todo.append((t + LATENCY + rng.randint(0, 1_000_000), c, k, t))
    todo.sort()
    groups = []
    for arrive, c, k, t in todo:
        groups += asm.poll(arrive) if (nd := asm.next_deadline_ns()) is not None and nd <= arrive else []
        groups += asm.push(make(c, k, t), arrive)
    groups += asm.flush(todo[-1][0] + 10 * P)
    return groups, asm


@pytest.mark.parametrize("seed", range(5))
def test_free_running_cameras_are_grouped_one_frame_each_around_the_reference_cameras_instants(seed):
    rng = random.Random(seed)
    phases = {c: rng.random() for c in range(4)}
    groups, asm = group_through_assembler(phases, 60, seed=seed)
    inner = groups[2:-2]
    assert all(len(g.packets) == 4 and g.complete for g in inner), [len(g.packets) for g in inner]
    ref = asm.reference_camera()
    assert ref == 0
    for g in inner:
        assert g.t_ref_ns == g.t_capture_ns[0]                  # fused at the reference's capture
        assert all(abs(t - g.t_ref_ns) <= P // 2 for t in g.t_capture_ns.values())
    # The group waits for its latest camera's frame, not for a deadline.
    assert sum(g.reason == "deadline" for g in inner) == 0


def test_a_lost_frame_of_a_late_phase_camera_costs_its_expected_arrival_plus_the_slack():
    phases = {0: 0.0, 1: 0.1, 2: 0.25, 3: 0.45}                 # camera 3 captures 0.45 P after camera 0
    lost = (3, 30)

    def make(c, k, t):
        return moving_packet(c, k, t)

    rng = random.Random(1)
    asm = Assembler((0, 1, 2, 3), P)
    todo = sorted((T0 + k * P + round(phases[c] * P) + LATENCY + rng.randint(0, 500_000), c, k)
                  for c in range(4) for k in range(40) if (c, k) != lost)
    groups = []
    for arrive, c, k in todo:
        while (nd := asm.next_deadline_ns()) is not None and nd <= arrive:
            groups += asm.poll(nd)
        groups += asm.push(make(c, k, T0 + k * P + round(phases[c] * P)), arrive)
    (g,) = [g for g in groups if g.packets.get(0) is not None and g.packets[0].seq == 30]
    assert g.reason == "deadline" and g.cameras == (0, 1, 2)
    expected_arrival = T0 + 30 * P + round(0.45 * P) + LATENCY
    assert expected_arrival <= g.t_emitted_ns <= expected_arrival + 1_000_000 + P // 2 + 1


def test_views_are_moved_to_the_groups_instant_along_their_own_track():
    phases = {0: 0.0, 1: 0.3, 2: 0.6, 3: 0.9}
    groups, _ = group_through_assembler(phases, 20)
    history: dict = {}
    for g in groups:
        aligned, history = align_group(g, history, P)
        if g.index < 2:
            continue
        t_s = (g.t_ref_ns - T0) / 1e9
        for cam, packet in aligned.packets.items():
            blob = {b.id: b for b in packet.blobs}[1]
            # Linear motion: moved exactly to where the blob is at the group's instant.
            assert blob.x_px == pytest.approx(100.0 + 600.0 * t_s, abs=1e-3)
            assert blob.y_px == pytest.approx(200.0 - 300.0 * t_s, abs=1e-3)
            still = {b.id: b for b in packet.blobs}[0]
            assert (still.x_px, still.y_px) == (50.0, 60.0)
        # The captured packets are what the history keeps (not the moved ones).
        assert all(history[c][0] is g.packets[c] for c in g.packets)


def test_triggered_views_and_untrustworthy_tracks_are_left_as_they_are():
    t = T0 + 10 * P
    prev = {1: (moving_packet(1, 9, t - P), t - P)}
    from host.receiver import Group
    from types import MappingProxyType

    def group(packet, t_cap, t_ref):
        return Group(index=0, t_ref_ns=t_ref, packets=MappingProxyType({1: packet}),
                     t_received_ns=MappingProxyType({1: t_cap}), t_capture_ns=MappingProxyType({1: t_cap}),
                     expected=(1,), complete=True, reason="complete", t_first_received_ns=t_cap, t_emitted_ns=t_cap)

    same = group(moving_packet(1, 10, t), t, t + 50_000)          # 50 µs: a triggered camera's jitter
    assert align_group(same, prev, P)[0] is same
    for packet in (moving_packet(1, 10, t, status=Status.REINITIALISED), moving_packet(1, 10, t, reliability=0),
                   moving_packet(1, 10, t, jump=400.0)):
        out, _ = align_group(group(packet, t, t + P // 3), prev, P)
        assert out.packets[1].blobs[1] == packet.blobs[1]
    stale = {1: (moving_packet(1, 5, t - 5 * P), t - 5 * P)}         # five periods old: no velocity
    g = group(moving_packet(1, 10, t), t, t + P // 3)
    assert align_group(g, stale, P)[0].packets[1] is g.packets[1]
    off = align_group(g, prev, P, AlignConfig(enabled=False))[0]
    assert off.packets[1] is g.packets[1]
    moved = align_group(g, prev, P)[0].packets[1].blobs[1]
    assert moved.x_px == pytest.approx(g.packets[1].blobs[1].x_px + 600.0 * (P // 3) / 1e9, abs=1e-3)

# SPDX-License-Identifier: MIT
"""The host receiver: grouping views of one instant (pure Assembler, FakeClock) and the UDP side."""

from __future__ import annotations

import itertools

import dataclasses
import os
import socket
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.clock import FakeClock, SystemClock
from hal.link import open_sender
from hal.wire import FLAG_FRAMES_LOST, Blob, BlobPacket, Status, encode
from host.receiver import REASONS, Assembler, Group, Receiver, ReceiverConfig
from helpers import wait_until

P = 33_333_333           # 30 fps frame period, ns
HALF = P // 2
T0 = 1_000_000_000_000   # a monotonic clock reading, ns
LATENCY = 3_000_000      # capture -> host arrival, ns
CAMS = (0, 1, 2)
PHASE = {0: 0, 1: 4_000_000, 2: -5_000_000}  # free-running cameras: arbitrary phases within ±T/2


def pkt(cam: int, k: int, counter: int | None = None, dt_ns: int = 0, seq: int | None = None,
        flags: int = 0) -> BlobPacket:
    """Camera `cam`'s packet for frame k (capture at T0 + k·P + phase + dt)."""
    blobs = (Blob(0, Status.TRACKED, 100.0 + k, 50.0, 300, 300),)
    t = T0 + k * P + PHASE.get(cam, 0) + dt_ns
    return BlobPacket(camera_id=cam, seq=k if seq is None else seq, counter=k if counter is None else counter,
                      t_capture_ns=t, t_processed_ns=t + 1_000_000, t_sent_ns=t + 1_500_000, width=640,
                      height=480, blobs=blobs, flags=flags)


def arrival(p: BlobPacket, extra_ns: int = 0) -> int:
    return p.t_capture_ns + LATENCY + p.camera_id * 500_000 + extra_ns


class Driver:
    """Feeds an Assembler the way the Receiver does, on a FakeClock: between arrivals it sleeps
    until the next group deadline and polls there."""

    def __init__(self, asm: Assembler, start_ns: int = T0 - P) -> None:
        self.asm = asm
        self.clock = FakeClock(start_ns)
        self.groups: list[Group] = []
        self.groups += asm.poll(self.clock.now_ns())

    def until(self, t_ns: int) -> None:
        while (nd := self.asm.next_deadline_ns()) is not None and nd <= t_ns:
            self.clock.sleep_until(nd)
            self.groups += self.asm.poll(self.clock.now_ns())
        self.clock.sleep_until(t_ns)
        self.groups += self.asm.poll(self.clock.now_ns())

    def push(self, p: BlobPacket, t_ns: int | None = None) -> list[Group]:
        t_ns = arrival(p) if t_ns is None else t_ns
        self.until(t_ns)
        got = self.asm.push(p, self.clock.now_ns())
        self.groups += got
        return got

    def frames(self, ks, cams=CAMS, skip=()) -> None:
        """Every camera's packet for every frame in ks, in arrival order, except (cam, k) in skip."""
        todo = sorted(((arrival(pkt(c, k)), c, k) for k in ks for c in cams if (c, k) not in skip))
        for t, c, k in todo:
            self.push(pkt(c, k), t)


def test_complete_groups_are_emitted_as_the_last_camera_arrives():
    d = Driver(Assembler(CAMS, P))
    d.frames(range(10))
    assert [g.index for g in d.groups] == list(range(10))
    for k, g in enumerate(d.groups):
        assert g.complete and g.reason == "complete"
        assert g.cameras == CAMS and g.expected == CAMS and g.missing == ()
        assert set(g.packets) == set(g.t_received_ns) == set(g.t_capture_ns) == set(CAMS)
        last = max(g.t_received_ns.values())
        assert g.t_emitted_ns == last                      # no waiting once everyone reported
        assert g.t_first_received_ns == min(g.t_received_ns.values())
        assert abs(g.t_ref_ns - (T0 + k * P)) < HALF
        assert all(p.seq == k for p in g.packets.values())
        assert g.skew_ns == max(PHASE.values()) - min(PHASE.values())
    s = d.asm.stats()
    assert s.groups == 10 and s.groups_by_reason["complete"] == 10 and s.mean_cameras_per_group == 3.0
    assert all(c.lost == c.late == c.duplicates == 0 and c.received == 10 for c in s.cameras)


def test_a_missing_view_is_given_up_at_the_deadline():
    d = Driver(Assembler(CAMS, P, emit_overtaken=False))
    d.frames(range(6), skip={(2, 3)})
    g3 = [g for g in d.groups if g.packets[0].seq == 3]
    assert len(g3) == 1
    g = g3[0]
    assert not g.complete and g.reason == "deadline" and g.missing == (2,) and g.cameras == (0, 1)
    assert g.t_emitted_ns == g.t_first_received_ns + HALF  # exactly one deadline (the default: T/2)
    assert [x.index for x in d.groups] == list(range(6))
    assert [x.reason for x in d.groups].count("complete") == 5


def test_deadline_is_configurable_and_not_emitted_before():
    asm = Assembler(CAMS, P, deadline_ns=10_000_000, emit_overtaken=False)
    first = pkt(0, 0)
    assert asm.push(first, arrival(first)) == []
    assert asm.next_deadline_ns() == arrival(first) + 10_000_000
    assert asm.poll(arrival(first) + 10_000_000 - 1) == []
    (g,) = asm.poll(arrival(first) + 10_000_000)
    assert g.reason == "deadline" and g.cameras == (0,) and g.wait_ns == 10_000_000


def test_a_group_is_emitted_early_once_every_missing_camera_has_moved_on():
    # With a long deadline (a slow edge tolerated), a lost view still costs no more than the
    # missing camera's next frame: emit_overtaken defaults to True.
    d = Driver(Assembler(CAMS, P, deadline_ns=P))
    d.frames(range(6), skip={(2, 3)})
    (g,) = [g for g in d.groups if g.packets[0].seq == 3]
    assert g.reason == "overtaken" and not g.complete and g.missing == (2,)
    assert g.t_emitted_ns == arrival(pkt(2, 4))  # camera 2's next frame says frame 3 will not come
    assert g.wait_ns < P


def test_a_dead_camera_costs_one_deadline_per_group_for_one_second_then_nothing():
    d = Driver(Assembler(CAMS, P))
    d.frames(range(10))
    d.frames(range(10, 80), cams=(0, 1))          # camera 2 falls silent after frame 9
    silent_from = arrival(pkt(2, 9))
    during = [g for g in d.groups if 10 <= g.packets[0].seq and g.t_emitted_ns - silent_from <= 1_000_000_000]
    after = [g for g in d.groups if g.packets[0].seq >= 10 and g.t_emitted_ns - silent_from > 1_000_000_000 + HALF]
    assert during and after
    for g in during:  # still waited for: each group waits exactly one deadline, no more (no stall)
        assert g.reason == "deadline" and g.missing == (2,) and g.wait_ns == HALF
    for g in after:   # dead: not waited for at all, emitted as camera 1's view arrives
        assert g.reason == "complete" and g.expected == (0, 1)
        assert g.t_emitted_ns == max(g.t_received_ns.values())
    # No frame was skipped or emitted twice on the way.
    assert [g.packets[0].seq for g in d.groups] == list(range(80))
    s = d.asm.stats()
    assert s.camera(2).alive is False and s.camera(2).deaths == 1
    assert s.alive == (0, 1) and "dead: 2" in s.summary()
    # Camera 2 comes back: alive at once, waited for again.
    d.frames(range(80, 90))
    back = [g for g in d.groups if g.packets[0].seq >= 80]
    assert all(g.complete and g.cameras == CAMS and g.expected == CAMS for g in back)
    s = d.asm.stats()
    assert s.camera(2).alive and s.camera(2).deaths == 1
    assert s.camera(2).lost == 70  # counters 10..79 never arrived


def test_a_camera_that_never_reports_is_given_one_second():
    d = Driver(Assembler(CAMS, P), start_ns=T0)
    d.frames(range(60), cams=(0, 1))
    waited = [g for g in d.groups if g.reason == "deadline"]
    assert waited and all(g.t_emitted_ns - T0 <= 1_000_000_000 + HALF for g in waited)
    assert d.groups[-1].reason == "complete" and d.groups[-1].expected == (0, 1)
    assert d.asm.stats().camera(2).last_seen_ns is None


def test_late_packets_are_counted_and_never_used_twice():
    d = Driver(Assembler(CAMS, P))
    d.frames(range(3))
    d.frames([3], cams=(0, 1))
    d.until(arrival(pkt(0, 3)) + P)                    # frame 3 emitted by its deadline
    g3 = d.groups[-1]
    assert g3.packets[0].seq == 3 and g3.missing == (2,)
    late = pkt(2, 3)
    assert d.push(late, arrival(late) + P) == []       # arrives after its group went
    assert d.asm.stats().camera(2).late == 1
    # The same packet again is a duplicate (by its counter), not a second late use.
    d.push(late, arrival(late) + P + 1000)
    s = d.asm.stats().camera(2)
    assert s.late == 1 and s.duplicates == 1
    d.frames(range(4, 8))
    # A packet from long ago (older than what was emitted) is late as well.
    d.push(pkt(2, -5, counter=1000), d.clock.now_ns() + 1000)
    assert d.asm.stats().camera(2).late == 2
    used = [(c, p.counter) for g in d.groups for c, p in g.packets.items()]
    assert len(used) == len(set(used))
    assert all(p.seq != 3 for g in d.groups for c, p in g.packets.items() if c == 2)


def test_duplicates_are_dropped_and_counted():
    d = Driver(Assembler(CAMS, P))
    p = pkt(0, 0)
    d.push(p)
    d.push(p, arrival(p) + 100)
    d.frames([0], cams=(1, 2))
    (g,) = d.groups
    assert g.complete and g.packets[0] is p
    s = d.asm.stats().camera(0)
    assert s.duplicates == 1 and s.received == 1 and s.superseded == 0


def test_loss_from_counter_gaps_not_frame_seq():
    d = Driver(Assembler(CAMS, P))
    for k, counter in enumerate([0, 1, 2, 5, 6]):
        d.push(pkt(0, k, counter=counter, seq=1000 + k % 2))  # seq restarts/jumps: ignored for loss
    s = d.asm.stats().camera(0)
    assert s.lost == 2 and s.received == 5 and s.loss_ratio == pytest.approx(2 / 7)
    assert s.last_counter == 6 and s.last_seq == 1000


def test_reordering_fills_a_gap():
    asm = Assembler(CAMS, P, emit_overtaken=False, deadline_ns=3 * P)
    d = Driver(asm)
    d.frames([0])
    d.frames([1], cams=(1, 2))
    d.push(pkt(0, 2, counter=2))
    assert asm.stats().camera(0).lost == 1
    d.push(pkt(0, 1, counter=1), arrival(pkt(0, 2)) + 100)   # counter 1 overtaken on the way
    s = asm.stats().camera(0)
    assert s.lost == 0 and s.reordered == 1 and s.duplicates == 0
    # Without early emission the reordered view still joins its own instant.
    g1 = [g for g in d.groups if g.packets[1].seq == 1]
    assert len(g1) == 1 and g1[0].complete and g1[0].packets[0].seq == 1


def test_reordered_after_an_overtaken_emission_is_late_not_misplaced():
    d = Driver(Assembler(CAMS, P, deadline_ns=3 * P))
    d.frames([0], cams=CAMS)
    d.frames([1], cams=(1, 2))
    d.push(pkt(0, 2, counter=2))           # camera 0's frame 2 first: frame 1 is overtaken
    assert d.groups[-1].packets[1].seq == 1 and d.groups[-1].reason == "overtaken"
    d.push(pkt(0, 1, counter=1), arrival(pkt(0, 2)) + 100)
    s = d.asm.stats().camera(0)
    assert s.reordered == 1 and s.late == 1 and s.lost == 0


def test_sender_restart_resets_the_counter_window():
    d = Driver(Assembler(CAMS, P))
    for k in range(5):
        d.push(pkt(0, k))
    d.push(pkt(0, 5, counter=0, seq=0))     # the edge restarted: counter and seq from 0, newer frame
    s = d.asm.stats().camera(0)
    assert s.restarts == 1 and s.duplicates == 0 and s.received == 6 and s.lost == 0
    d.push(pkt(0, 6, counter=1, seq=1))
    assert d.asm.stats().camera(0).lost == 0


def test_unknown_camera_is_counted_and_dropped():
    d = Driver(Assembler(CAMS, P))
    assert d.push(pkt(7, 0)) == []
    d.push(pkt(7, 1))
    d.push(pkt(300, 1))
    s = d.asm.stats()
    assert s.unknown_cameras == {7: 2, 300: 1} and s.open_groups == 0
    d.frames([0])
    assert d.groups[0].cameras == CAMS


def test_at_most_one_packet_per_camera_per_group_the_nearer_kept():
    d = Driver(Assembler(CAMS, P))
    far = pkt(0, 0, counter=0, dt_ns=12_000_000)
    near = pkt(0, 0, counter=1, dt_ns=1_000_000)
    d.push(pkt(1, 0))           # opens the group at camera 1's instant (T0 + 4 ms)
    d.push(far, arrival(pkt(1, 0)) + 10)
    d.push(near, arrival(pkt(1, 0)) + 20)
    d.push(pkt(2, 0), arrival(pkt(1, 0)) + 30)
    (g,) = d.groups
    assert g.packets[0] is near and g.complete
    assert d.asm.stats().camera(0).superseded == 1


def test_capture_times_far_from_the_host_clock_are_dropped():
    d = Driver(Assembler(CAMS, P))
    for k in range(70):   # camera 2's edge clock is 5 s off (another machine, no offset yet)
        d.frames([k], cams=(0, 1))
        d.push(pkt(2, k, dt_ns=5_000_000_000), arrival(pkt(2, k)))
    s = d.asm.stats()
    assert s.camera(2).bad_time == 70 and not s.camera(2).alive   # not waited for after 1 s
    assert d.groups[-1].reason == "complete" and d.groups[-1].expected == (0, 1)


def test_clock_offset_hook_shifts_capture_times():
    skew = 7_000_000_000  # camera 1's edge clock runs 7 s behind the host's
    asm = Assembler(CAMS, P, offsets_ns={1: skew})
    d = Driver(asm)
    for k in range(3):
        for c in CAMS:
            p = pkt(c, k, dt_ns=-skew if c == 1 else 0)
            d.push(p, arrival(pkt(c, k)))
    assert [g.complete for g in d.groups] == [True] * 3
    assert d.groups[0].t_capture_ns[1] == T0 + PHASE[1]
    assert asm.offset_ns(1) == skew
    asm.set_offset(1, 0)
    assert asm.stats().camera(1).offset_ns == 0


def test_too_many_open_groups_emit_the_oldest():
    asm = Assembler(CAMS, P, max_open=3, deadline_ns=10 * P, emit_overtaken=False)
    out = []
    for k in range(5):
        p = pkt(0, k)
        out += asm.push(p, arrival(p))
    assert [g.reason for g in out] == ["overflow", "overflow"]
    assert [g.packets[0].seq for g in out] == [0, 1]
    assert asm.stats().open_groups == 3
    rest = asm.flush(arrival(pkt(0, 5)))
    assert [g.packets[0].seq for g in rest] == [2, 3, 4] and all(g.reason == "flushed" for g in rest)


def test_stats_snapshot_is_frozen_and_measures_rates():
    d = Driver(Assembler(CAMS, P))
    d.frames(range(60), skip={(1, 10)})
    s = d.asm.stats()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.groups = 0
    with pytest.raises(TypeError):
        s.groups_by_reason["complete"] = 0
    c0 = s.camera(0)
    assert c0.packets_per_s == pytest.approx(30.0, rel=0.05)
    assert c0.latency_ms == pytest.approx(LATENCY / 1e6)
    assert s.camera(1).lost == 1 and s.camera(1).received == 59
    assert set(s.groups_by_reason) == set(REASONS)
    assert "cameras 3/3 alive" in s.summary()
    with pytest.raises(KeyError):
        s.camera(9)


def test_edge_flags_are_counted():
    d = Driver(Assembler(CAMS, P))
    d.push(pkt(0, 0, flags=FLAG_FRAMES_LOST))
    d.push(pkt(0, 1, flags=0x1))
    s = d.asm.stats().camera(0)
    assert s.edge_lost_frames == 1 and s.damaged_frames == 1


@pytest.mark.parametrize("kwargs, match", [
    (dict(camera_ids=[]), "at least one"),
    (dict(camera_ids=[0, 0]), "distinct"),
    (dict(camera_ids=[0], period_ns=0), "period_ns"),
    (dict(camera_ids=[0], deadline_ns=-1), "deadline_ns"),
    (dict(camera_ids=[0], dead_after_ns=0), "dead_after_ns"),
    (dict(camera_ids=[0], offsets_ns={3: 1}), "not in the list"),
])
def test_assembler_validates(kwargs, match):
    args = dict(camera_ids=CAMS, period_ns=P) | kwargs
    with pytest.raises(ValueError, match=match):
        Assembler(args.pop("camera_ids"), args.pop("period_ns"), **args)


@pytest.mark.parametrize("kwargs", [dict(fps=0), dict(fps=-30), dict(deadline_ms=-1), dict(dead_after_s=0),
                                    dict(handoff_depth=0), dict(max_clock_error_s=0), dict(poll_s=0)])
def test_receiver_config_validates(kwargs):
    with pytest.raises(ValueError):
        ReceiverConfig(**kwargs)


def test_receiver_config_builds_the_assembler():
    asm = ReceiverConfig(fps=60, deadline_ms=5, dead_after_s=2).assembler([0, 1])
    assert asm.period_ns == 16_666_667 and asm.deadline_ns == 5_000_000 and asm.dead_after_ns == 2_000_000_000


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 40), st.integers(-20, 20),
                          st.integers(0, 60), st.integers(0, 3)), max_size=120),
       st.booleans(), st.integers(1, 16))
def test_grouping_invariants_under_any_arrival_order(events, overtaken, max_open):
    """Whatever arrives in whatever order: a packet is used at most once, at most one per camera
    per group, members within half a period of the reference, emission in capture-time order."""
    asm = Assembler(CAMS, P, emit_overtaken=overtaken, max_open=max_open)
    clock = FakeClock(T0)
    groups: list[Group] = []
    for cam, k, jitter_ms, delay_ms, counter_jump in events:
        counter = k * 4 + counter_jump
        p = pkt(cam, k, counter=counter, dt_ns=jitter_ms * 1_000_000)
        clock.advance(delay_ms * 1_000_000 // 4)
        groups += asm.push(p, max(clock.now_ns(), p.t_capture_ns))
        groups += asm.poll(clock.now_ns())
    groups += asm.flush(clock.now_ns() + 10 * P)
    # The same packet (camera, counter, capture time) is never in two groups; after a sender
    # restart a counter may legitimately come again with another frame.
    used = [(c, p.counter, p.t_capture_ns) for g in groups for c, p in g.packets.items()]
    assert len(used) == len(set(used))
    refs = [g.t_ref_ns for g in groups]
    assert refs == sorted(refs)
    for g in groups:
        assert g.reason in REASONS
        assert all(2 * abs(t - g.t_ref_ns) < P for t in g.t_capture_ns.values())
        assert g.complete == (not g.missing)
    assert [g.index for g in groups] == list(range(len(groups)))


# -- the socket side ------------------------------------------------------------------------------


def _udp(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    return s


def _collect(rx: Receiver, n: int, timeout_s: float = 60.0) -> list[Group]:
    got: list[Group] = []
    t_end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < t_end:
        got += rx.next_groups(0.2)
    return got


def test_receiver_over_udp_survives_garbage_and_counts_it():
    clock = SystemClock()
    with Receiver.open("udp://127.0.0.1:0", [0, 1], ReceiverConfig(fps=30), clock=clock) as rx:
        port = rx.address[1]
        cam0, cam1, stranger = _udp(port), _udp(port), _udp(port)
        t = clock.now_ns()
        good = [encode(dataclasses.replace(pkt(c, k), t_capture_ns=t + k * P + c)) for k in range(3) for c in (0, 1)]
        # Interleave valid packets with every kind of bad datagram.
        sent = 0
        for i, data in enumerate(good):
            (cam0 if data[8] == 0 else cam1).send(data)
            sent += 1
            if i == 1:
                cam0.send(data[:-3])                                    # truncated, from camera 0's socket
                cam0.send(b"")                                          # empty
                sent += 2
            if i == 2:
                stranger.send(os.urandom(100).replace(b"BLBC", b"xxxx"))  # random bytes: the kernel's filter drops them
                stranger.send(b"BLBC" + bytes(60))                      # right magic, wrong everything
                bad_crc = bytearray(data)
                bad_crc[60] ^= 0xFF
                stranger.send(bytes(bad_crc))                           # corrupted in flight
                sent += 3
            if i == 3:
                stranger.send(encode(dataclasses.replace(pkt(9, 0), t_capture_ns=t)))  # unknown camera
                sent += 1
        groups = _collect(rx, 3)
        s = rx.stats()
        for sock in (cam0, cam1, stranger):
            sock.close()
    assert [g.complete for g in groups] == [True, True, True]
    assert [g.packets[0].seq for g in groups] == [0, 1, 2]
    # The random bytes, the empty datagram and the one of version 0 never start like a blobcap
    # message: the socket's kernel filter drops them (counted there), the rest are counted here.
    assert s.datagrams == sent - 3 and s.kernel_dropped == 3
    assert s.malformed == 2
    assert s.camera(0).malformed == 1                       # its socket's bad datagrams are its own
    assert sum(s.malformed_by_source.values()) == 1         # the stranger's, by "host:port"
    (src,) = s.malformed_by_source
    assert src.startswith("127.0.0.1:")
    assert s.unknown_cameras == {9: 1}


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_handle_never_raises_on_arbitrary_bytes(data):
    rx = Receiver(_NullLink(), [0, 1], ReceiverConfig(), clock=FakeClock(T0))
    assert rx.handle(data, T0, "10.0.0.9:1234") == []
    assert rx.stats().malformed == 1


class _NullLink:
    clock = None

    def recv(self, timeout_s: float):
        return None

    def close(self) -> None:
        pass


def test_receiver_thread_hands_off_through_a_bounded_queue():
    clock = SystemClock()
    cfg = ReceiverConfig(fps=30, handoff_depth=2)
    with Receiver.open("mem://receiver-thread", [0], cfg, clock=clock) as rx, \
            open_sender("mem://receiver-thread") as tx:
        rx.start()
        t = clock.now_ns() - 5 * P
        for k in range(5):   # a one-camera rig: every packet completes its group at once
            tx.send(encode(dataclasses.replace(pkt(0, k), t_capture_ns=t + k * P)))
        wait_until(lambda: rx.stats().groups >= 5, "the receiver thread to assemble 5 groups")
        got = rx.drain()
        s = rx.stats()
        rx.stop()
    # Nobody consumed while five groups came: the two newest wait, the three oldest were dropped.
    assert s.groups == 5
    assert [g.packets[0].seq for g in got] == [3, 4] and s.handoff_dropped == 3


def test_receiver_thread_get_returns_groups_in_order():
    clock = SystemClock()
    with Receiver.open("mem://receiver-get", [0, 1], ReceiverConfig(fps=30, handoff_depth=8), clock=clock) as rx, \
            open_sender("mem://receiver-get") as tx:
        rx.start()
        t = clock.now_ns() - 3 * P
        for k in range(3):
            for c in (0, 1):
                tx.send(encode(dataclasses.replace(pkt(c, k), t_capture_ns=t + k * P + c)))
        got = [rx.get(2.0) for _ in range(3)]
        assert rx.get(0.05) is None
    assert [g.packets[0].seq for g in got] == [0, 1, 2] and all(g.complete for g in got)


class _WaitingLink(_NullLink):
    """Nothing ever arrives; each receive lets the time it was asked to wait pass on a FakeClock."""

    def __init__(self, clock: FakeClock) -> None:
        self.fake, self.waits = clock, []

    def recv(self, timeout_s: float):
        self.waits.append(timeout_s)
        self.fake.advance(round(timeout_s * 1e9))
        return None


def test_next_groups_honours_a_deadline_without_new_packets():
    clock = FakeClock(T0)
    link = _WaitingLink(clock)
    rx = Receiver(link, [0, 1], ReceiverConfig(fps=30, deadline_ms=30), clock=clock)
    rx.handle(encode(dataclasses.replace(pkt(0, 0), t_capture_ns=T0)), T0)
    got = rx.next_groups(10.0)
    (g,) = got
    assert g.reason == "deadline" and g.cameras == (0,)
    # One receive, as long as the group's deadline, not the whole 10 s timeout (the wait it asked
    # for, not a stopwatch: it holds on a loaded machine).
    (wait_s,) = link.waits
    assert 0.02 <= wait_s < 0.5


def test_receiver_lock_allows_stats_from_another_thread():
    rx = Receiver(_NullLink(), [0], ReceiverConfig(), clock=FakeClock(T0))
    errors = []

    def reader():
        try:
            for _ in range(200):
                rx.stats()
        except Exception as exc:  # pragma: no cover - the failure being tested for
            errors.append(exc)

    th = threading.Thread(target=reader)
    th.start()
    for k in range(200):
        rx.handle(encode(pkt(0, k)), T0 + k * P + LATENCY)
    th.join()
    assert not errors


# -- clock sync, end of stream, replay timelines -------------------------------------------------------

from hal import wire  # noqa: E402
from hal.clock import ClockModel, SyncState  # noqa: E402

HOUR = 3_600_000_000_000


_EXCHANGES = itertools.count()


def sync_request(cam: int, model: ClockModel, *, epoch: int = 1, exchange: int | None = None, t0: int = 0,
                 domain: int = 0, first_ns: int = 0) -> wire.SyncRequest:
    # Each request a new exchange, as an edge's are (the host refuses one it has taken: a replay).
    exchange = next(_EXCHANGES) if exchange is None else exchange
    return wire.SyncRequest(cam, epoch, exchange, t0, model, domain, first_ns)


def test_a_cameras_reported_clock_model_converts_its_capture_times_drift_included():
    asm = Assembler(CAMS, P)
    d = Driver(asm)
    # Camera 1's PC: its clock is 3 h ahead of the host's and runs 80 ppm fast.
    model = ClockModel(offset_ns=-3 * HOUR, t_ref_ns=T0 + 3 * HOUR, drift=-80e-6, uncertainty_ns=50_000,
                       rtt_ns=90_000, samples=9, state=SyncState.DRIFT)
    asm.sync_request(sync_request(1, model), T0 - P)
    for k in range(60):
        for c in CAMS:
            host_t = pkt(c, k).t_capture_ns
            p = pkt(c, k)
            if c == 1:
                p = dataclasses.replace(p, t_capture_ns=model.to_edge(host_t))
            d.push(p, arrival(pkt(c, k)))
    assert all(g.complete for g in d.groups) and len(d.groups) == 60
    assert max(abs(g.t_capture_ns[1] - (T0 + k * P + PHASE[1])) for k, g in enumerate(d.groups)) <= 1
    stats = asm.stats().camera(1)
    assert stats.clock == model and stats.sync_requests == 1
    assert stats.offset_ns == model.offset_at(model.to_edge(T0 + 59 * P + PHASE[1]))


def test_a_request_without_a_model_changes_nothing_and_an_unknown_camera_is_still_answered():
    asm = Assembler(CAMS, P)
    asm.set_offset(2, 5)
    assert asm.sync_request(sync_request(2, ClockModel()), T0) == (wire.TimelineState.NONE, None)
    assert asm.clock(2).offset_ns == 5            # state NONE: the edge knows nothing yet
    assert asm.sync_request(sync_request(99, ClockModel(offset_ns=1, state=1)), T0)[0] == wire.TimelineState.NONE


def test_the_receiver_answers_sync_requests_on_its_link_at_once():
    sent = []

    class Link:
        url = "test"

        def send_to(self, data, source):
            sent.append((data, source))
            return True

        def close(self):
            pass

    clock = FakeClock(T0)
    receiver = Receiver(Link(), CAMS, clock=clock)
    request = sync_request(0, ClockModel(), epoch=77, exchange=5, t0=123)
    receiver.handle(wire.encode_message(request), T0 - 1_000, "10.0.0.2:4000")
    (data, source), = sent
    reply = wire.decode_message(data)
    assert source == "10.0.0.2:4000"
    assert isinstance(reply, wire.SyncReply)
    assert (reply.epoch, reply.exchange, reply.t0_ns, reply.t1_ns, reply.t2_ns) == (77, 5, 123, T0 - 1_000, T0)
    assert reply.host_clock_id == receiver.host_clock_id != 0
    assert receiver.replies == 1 and receiver.stats().camera(0).sync_requests == 1


def test_bad_time_names_the_likely_cause(caplog):
    import logging

    asm = Assembler(CAMS, P)
    synced = ClockModel(state=SyncState.OFFSET, uncertainty_ns=10_000)
    asm.sync_request(sync_request(1, synced), T0 - P)
    with caplog.at_level(logging.WARNING):
        p0 = pkt(0, 0, dt_ns=-5 * HOUR)                  # no clock sync from camera 0's edge
        asm.push(p0, arrival(pkt(0, 0)))
        p1 = pkt(1, 0, dt_ns=-3_000_000_000)             # synced, but 3 s behind: slower than real time
        asm.push(p1, arrival(pkt(1, 0)))
        asm.sync_request(sync_request(2, synced), T0)
        p2 = pkt(2, 0, dt_ns=+4_000_000_000)             # synced, 4 s ahead: a replay at rate=max
        asm.push(p2, arrival(pkt(2, 0)))
    text = caplog.text
    assert "no clock sync from its edge" in text
    assert "fallen behind real time" in text and "slower than real time" in text
    assert "ahead of the host clock although the clock is synced" in text and "rate=max" in text
    assert [asm.stats().camera(c).bad_time for c in CAMS] == [1, 1, 1]


def test_end_of_stream_stops_the_waiting_and_a_restarted_edge_is_used_again():
    asm = Assembler(CAMS, P)
    d = Driver(asm)
    d.frames(range(3))
    end = wire.EndOfStream(2, 1, 3, 2, 3, pkt(2, 2).t_capture_ns, wire.EndReason.SOURCE_ENDED)
    d.until(arrival(pkt(2, 2)) + 1_000)
    d.groups += asm.end_of_stream(end, d.clock.now_ns())
    d.frames(range(3, 6), cams=(0, 1))
    # Camera 2 ended: later groups are complete without it, at once, not after a deadline.
    assert [g.reason for g in d.groups[3:]] == ["complete"] * 3 and d.groups[-1].expected == (0, 1)
    assert asm.stats().camera(2).ended and not asm.all_ended() and asm.stats().camera(2).deaths == 0
    d.push(pkt(2, 6, counter=0))                                  # a new edge process on camera 2
    assert not asm.stats().camera(2).ended
    for cam in (0, 1, 2):
        asm.end_of_stream(dataclasses.replace(end, camera_id=cam), d.clock.now_ns())
    assert asm.all_ended()


def _ask(asm, cam, first_ns, now, domain=11, epoch=None):
    return asm.sync_request(sync_request(cam, ClockModel(), epoch=epoch or cam + 1, domain=domain, first_ns=first_ns),
                            now)


def test_a_replay_timeline_starts_once_every_camera_asked_at_the_earliest_first_frame():
    asm = Assembler(CAMS, P, timeline_gather_ns=3_000_000_000, timeline_lead_ns=500_000_000)
    assert _ask(asm, 1, 5_300_000_000, T0) == (wire.TimelineState.PENDING, None)
    assert _ask(asm, 0, 5_000_000_000, T0 + 400_000_000)[0] == wire.TimelineState.PENDING
    state, anchor = _ask(asm, 2, 5_100_000_000, T0 + 900_000_000)      # the last camera asks: it starts
    assert state == wire.TimelineState.SET
    assert anchor.rec_ns == 5_000_000_000 and anchor.host_ns == T0 + 900_000_000 + 500_000_000
    assert _ask(asm, 1, 5_300_000_000, T0 + 1_000_000_000) == (state, anchor)   # the same for everyone


def test_a_replay_timeline_starts_after_the_gather_time_without_the_missing_camera_who_joins_later():
    asm = Assembler(CAMS, P, timeline_gather_ns=2_000_000_000, timeline_lead_ns=0)
    assert _ask(asm, 0, 0, T0)[0] == wire.TimelineState.PENDING
    state, anchor = _ask(asm, 0, 0, T0 + 2_000_000_000)
    assert state == wire.TimelineState.SET and anchor.host_ns == T0 + 2_000_000_000
    asm.push(pkt(0, 0, dt_ns=2_000_000_000), T0 + 2_010_000_000)       # camera 0 plays
    assert _ask(asm, 2, 0, T0 + 2_500_000_000) == (state, anchor)       # camera 2 joins the running timeline


def test_the_timeline_a_demo_waits_for_is_told_with_the_cameras_that_asked():
    """`Timelines.anchor_of` (the demo's start, `host.demo.run._wait_ready`): nothing while it
    gathers, then the anchor and who asked in time."""
    from hal.clock import domain_id

    asm = Assembler(CAMS, P, timeline_gather_ns=2_000_000_000, timeline_lead_ns=500_000_000)
    assert asm.timelines.anchor_of("sim:scene") == (None, ())
    _ask(asm, 2, 0, T0, domain=domain_id("sim:scene"))
    assert asm.timelines.anchor_of("sim:scene") == (None, (2,))
    _, anchor = _ask(asm, 0, 0, T0 + 2_000_000_000, domain=domain_id("sim:scene"))   # camera 1 never came
    assert asm.timelines.anchor_of("sim:scene") == (anchor, (0, 2))
    assert anchor.host_ns == T0 + 2_500_000_000 and asm.timelines.anchor_of("other") == (None, ())


def test_a_new_replay_session_gets_a_new_timeline_once_the_old_one_has_ended():
    asm = Assembler(CAMS, P, timeline_gather_ns=0, timeline_lead_ns=0)
    _, first = _ask(asm, 0, 0, T0)
    asm.push(pkt(0, 0), arrival(pkt(0, 0)))
    asm.end_of_stream(wire.EndOfStream(0, 1, 1, 0, 1, 0, wire.EndReason.SOURCE_ENDED), T0 + 10 * P)
    _, second = _ask(asm, 0, 0, T0 + 60 * P, epoch=9)                   # the take replayed again
    assert second.host_ns == T0 + 60 * P != first.host_ns


def test_an_edge_that_syncs_before_its_first_frame_is_waited_for_so_the_first_instant_is_whole(caplog):
    import logging

    asm = Assembler(CAMS, P, start_grace_ns=10_000_000_000)
    d = Driver(asm, start_ns=T0 - 5_000_000_000)            # the host started 5 s before the frames
    for c in CAMS:                                          # the edges are up and syncing meanwhile
        for k in range(20):
            t = T0 - 4_000_000_000 + k * 200_000_000
            d.until(t)
            asm.sync_request(sync_request(c, ClockModel(state=SyncState.OFFSET), exchange=k), t + c)
    d.frames(range(3))
    assert [g.cameras for g in d.groups] == [CAMS] * 3 and all(g.complete for g in d.groups)
    # One edge syncs but never sends a frame: waited for only until its grace ends, and said.
    asm = Assembler(CAMS, P, start_grace_ns=2_000_000_000)
    d = Driver(asm)
    with caplog.at_level(logging.WARNING):
        for k in range(90):
            t = T0 + k * P
            asm.sync_request(sync_request(2, ClockModel(state=SyncState.OFFSET), exchange=k), t)
            d.frames([k], cams=(0, 1))
    assert "syncs its clock but has sent no frames" in caplog.text
    assert not asm.stats().camera(2).alive and d.groups[-1].reason == "complete"


def test_the_adaptive_deadline_waits_for_a_lost_view_only_as_long_as_that_camera_varies():
    """Steady arrivals: a missing view is given up 2 ms after it was due, not half a period.
    Jittery arrivals (±4 ms): the wait grows with the spread, never beyond half a period."""
    fixed = Driver(Assembler(CAMS, P, emit_overtaken=False))
    adaptive = Driver(Assembler(CAMS, P, emit_overtaken=False, adaptive_deadline=True))
    for d in (fixed, adaptive):
        d.frames(range(20), skip={(2, 15)})
    got = {}
    for name, d in (("fixed", fixed), ("adaptive", adaptive)):
        (g,) = [g for g in d.groups if g.packets[0].seq == 15]
        assert g.reason == "deadline" and g.missing == (2,)
        got[name] = g
    g = got["fixed"]
    assert g.t_emitted_ns == g.t_first_received_ns + HALF
    g = got["adaptive"]
    due = max(g.t_first_received_ns, arrival(pkt(2, 15)))     # camera 2's frame was due then
    assert g.t_emitted_ns == max(max(g.t_received_ns.values()), due + 2_000_000)   # its floor: a steady camera
    assert g.t_emitted_ns < got["fixed"].t_emitted_ns - 10_000_000

    rng = __import__("random").Random(3)
    jitter = {(c, k): rng.randint(-4_000_000, 4_000_000) for c in CAMS for k in range(40)}
    d = Driver(Assembler(CAMS, P, emit_overtaken=False, adaptive_deadline=True))
    todo = sorted((arrival(pkt(c, k)) + LATENCY + jitter[c, k], c, k) for k in range(40) for c in CAMS if (c, k) != (2, 30))
    for t, c, k in todo:
        d.push(pkt(c, k), t)
    d.until(T0 + 45 * P)
    (g,) = [g for g in d.groups if g.packets[0].seq == 30]
    assert g.missing == (2,)
    margin = d.asm._cams[2].margin_ns
    assert 2_000_000 < margin <= HALF
    assert sum(1 for g in d.groups if g.complete) >= 38      # the jitter itself loses no view
